"""geoexplore.explore: the closed exploration loop and its run reports.

Importing this package is cheap; :func:`run_exploration` and :class:`Explorer`
load the simulator, mapping and planning layers on first use::

    from geoexplore.explore import ExploreConfig, run_exploration
    report = run_exploration(ExploreConfig(world="room", mode="oracle", max_time_s=60), out_dir="runs/x")
"""

import importlib

_EXPORTS = {
    "ExploreConfig": "geoexplore.explore.config",
    "Explorer": "geoexplore.explore.loop",
    "StepInfo": "geoexplore.explore.loop",
    "ExploreReport": "geoexplore.explore.report",
    "run_exploration": "geoexplore.explore.run",
    "default_out_dir": "geoexplore.explore.run",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'geoexplore.explore' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
