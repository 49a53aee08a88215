"""Lazy package exports (PEP 562): a package names its public API without importing the modules behind it.

`import qsr_kinematics` used to import JAX, numpyro, optax and pandas (about 2 s) before a command could even
print its help. With `lazy_exports`, `from qsr_kinematics import fit` still works, but the module that
defines `fit` is imported on first use of the name, and only then. Standard library only, so it is cheap.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable, Iterable, Mapping


def lazy_exports(namespace: dict, modules: Mapping[str, Iterable[str]]) -> tuple[Callable[[str], object],
                                                                                 Callable[[], list]]:
    """(__getattr__, __dir__) for the package whose `globals()` is `namespace`; modules: {".module": names}.

    Each name is imported from its module on first access and then cached in the package's namespace, so
    later lookups are plain attribute reads. Usage, in a package's __init__.py:
        __getattr__, __dir__ = lazy_exports(globals(), {".pipeline": ("fit", "predict"), ...})
    """
    package = namespace["__name__"]
    exports = {name: module for module, names in modules.items() for name in names}
    shadowed = {name for name, module in exports.items() if module == f".{name}"}
    if shadowed:  # e.g. perception.perceive, the function, defined in the submodule perception/perceive.py
        sys.modules[package].__class__ = _keep_exports_over_submodules(package, shadowed)

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        namespace[name] = value
        return value

    def __dir__() -> list:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__


def _keep_exports_over_submodules(package: str, names: set[str]) -> type:
    """A module class for a package whose public `name` lives in its submodule of the same name.

    Importing that submodule makes Python set `package.name = <the submodule>`, hiding the public name (an eager
    `from .name import name` used to overwrite it again). This class keeps the public name instead.
    """

    class LazyPackage(types.ModuleType):
        def __setattr__(self, attr, value):
            if attr in names and isinstance(value, types.ModuleType) and value.__name__ == f"{package}.{attr}":
                value = getattr(value, attr)
            super().__setattr__(attr, value)

    return LazyPackage
