"""File formats of the MVS ecosystem: plain numpy, no torch, no Ray."""

from __future__ import annotations

import importlib
from typing import Any

# Submodules load on first use (PEP 562), as in umvs.models: importing the package
# imports none of them, so a submodule imported on its own (pytest collecting its
# doctests under --import-mode=importlib) is never executed twice, which would give
# two copies of its classes and functions.
_EXPORTS = {
    "Camera": "cams",
    "read_cam": "cams",
    "write_cam": "cams",
    "read_image": "images",
    "read_mask": "images",
    "write_image": "images",
    "write_mask": "images",
    "ViewPairs": "pairs",
    "read_pairs": "pairs",
    "write_pairs": "pairs",
    "read_pfm": "pfm",
    "write_pfm": "pfm",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
