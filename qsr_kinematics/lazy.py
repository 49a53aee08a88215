"""Lazy package exports (PEP 562): a package names its public API without importing the modules behind it.

`import qsr_kinematics` used to import JAX, numpyro, optax and pandas (about 2 s) before a command could even
print its help. With `lazy_exports`, `from qsr_kinematics import fit` still works, but the module that
defines `fit` is imported on first use of the name, and only then. Standard library only, so it is cheap.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping


def lazy_exports(namespace: dict, exports: Mapping[str, str]) -> tuple[Callable[[str], object], Callable[[], list]]:
    """(__getattr__, __dir__) for the package whose `globals()` is `namespace`; exports: {name: ".module"}.

    Each name is imported from its module on first access and then cached in the package's namespace, so
    later lookups are plain attribute reads. Usage, in a package's __init__.py:
        __getattr__, __dir__ = lazy_exports(globals(), {"fit": ".pipeline", ...})
    """
    package = namespace["__name__"]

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
