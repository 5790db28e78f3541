"""File formats of the MVS ecosystem: plain numpy, no torch, no Ray."""

from __future__ import annotations

from umvs.lazy import lazy_exports

# Submodules load on first use (umvs.lazy explains why).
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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
