"""Lazy package exports (PEP 562), shared by the packages whose ``__init__`` would
otherwise import every submodule.

An eager ``__init__`` lets a submodule run twice when pytest imports it on its own to
collect its doctests (``--import-mode=importlib``): two copies of its classes, and
``isinstance`` checks that fail across them. With :func:`lazy_exports` importing the
package imports nothing; each name loads its submodule on first use.

Example:
    >>> getattr_, dir_ = lazy_exports("umvs.io", {"read_pfm": "pfm"}, {})
    >>> getattr_("read_pfm").__module__, dir_()
    ('umvs.io.pfm', ['read_pfm'])
"""

from __future__ import annotations

import importlib
from typing import Any, Callable


def lazy_exports(package: str, exports: dict[str, str], namespace: dict[str, Any]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The module-level ``__getattr__`` and ``__dir__`` of ``package``.

    Args:
        package: the package's ``__name__``.
        exports: public name → the submodule (relative to ``package``) defining it.
        namespace: the package's ``globals()``; a loaded name is cached there.
    """

    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{exports[name]}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
