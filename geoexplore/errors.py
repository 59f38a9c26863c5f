"""One exception root, one subclass per layer.

Every error the library raises on bad input or degenerate math derives from
:class:`GeoexploreError`, so the CLI can print it as one line and exit 1.
"""


class GeoexploreError(Exception):
    """Root of every error geoexplore raises on purpose."""


class GeometryError(GeoexploreError, ValueError):
    """Degenerate or malformed geometric input (e.g. collinear points for Umeyama)."""


class InputFormatError(GeoexploreError, ValueError):
    """A file or argument that cannot be read as what it claims to be.

    The message names the file (and line, where there is one) and what was wrong.
    """


class EvaluationError(GeoexploreError, ValueError):
    """Evaluation cannot proceed, e.g. no matching stamps within max_diff."""


class SlamError(GeoexploreError):
    """SLAM cannot run on the given input (e.g. fewer than 2 usable frames)."""


class SlamConfigError(SlamError, ValueError):
    """A SLAM configuration field out of its range; the message names the field and its value."""


class SimError(GeoexploreError):
    """Simulator configuration or input error (unknown world, start outside Omega, ...)."""


class MappingError(GeoexploreError, ValueError):
    """Occupancy map, alignment or frontier error."""


class PlanningError(GeoexploreError):
    """Planner configuration error (not a failure to find a path: that is a result)."""


class ExploreError(GeoexploreError):
    """Exploration loop configuration error."""


class MissingDependencyError(GeoexploreError, ImportError):
    """An optional heavy dependency is not installed; the message names the package."""


def require(module_name: str, package: str):
    """Import ``module_name`` lazily, re-raising a clear error naming the pip package.

    Parameters
    ----------
    module_name : str
        The module to import, e.g. ``"gtsam"``.
    package : str
        The pip distribution that provides it, e.g. ``"gtsam"``.
    """
    import importlib

    try:
        return importlib.import_module(module_name)
    except ImportError as exc:  # keep the original as the cause
        raise MissingDependencyError(
            f"{module_name} is required for this feature: pip install {package}"
        ) from exc
