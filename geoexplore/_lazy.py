"""Lazy package exports: names load with their module on first access (PEP 562).

Packages whose modules pull in numba, fcl, OMPL or the GL stack use this, so that
``import geoexplore.<package>`` stays cheap.
"""

import importlib
import sys


def lazy_exports(package: str, exports: dict[str, str]):
    """Return ``(__getattr__, __dir__, __all__)`` for ``package``.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    exports : dict
        Exported name -> module that defines it, absolute (``geoexplore.mapping.occupancy``)
        or relative to the package (``occupancy``).
    """
    modules = {name: mod if "." in mod else f"{package}.{mod}" for name, mod in exports.items()}
    names = sorted(modules)

    def __getattr__(name):
        mod = modules.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(mod), name)
        setattr(sys.modules[package], name, value)  # later lookups skip __getattr__
        return value

    def __dir__():
        return names

    return __getattr__, __dir__, names
