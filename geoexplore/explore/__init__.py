"""geoexplore.explore: the closed exploration loop and its run reports.

Importing this package is cheap; :func:`run_exploration` and :class:`Explorer`
load the simulator, mapping and planning layers on first use::

    from geoexplore.explore import ExploreConfig, run_exploration
    report = run_exploration(ExploreConfig(world="room", mode="oracle", max_time_s=60), out_dir="runs/x")
"""

from geoexplore._lazy import lazy_exports

_EXPORTS = {
    "ExploreConfig": "geoexplore.explore.config",
    "Explorer": "geoexplore.explore.loop",
    "StepInfo": "geoexplore.explore.loop",
    "ExploreReport": "geoexplore.explore.report",
    "run_exploration": "geoexplore.explore.run",
    "default_out_dir": "geoexplore.explore.run",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
