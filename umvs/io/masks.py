"""Object masks of the test layout (:meth:`umvs.io.layouts.TestLayout.object_mask`):
one 8-bit single-channel PNG per view, 255 on the object and 0 on the background, at
the resolution of the view's image.

Source masks (IDR/NeuS ``mask/``: grey, RGB or RGBA, 8 or 16 bit, anti-aliased at the
silhouette) are made binary by :func:`binarize_mask` when imported, so that every
reader of the layout sees the same pixels.

Example:
    >>> import numpy as np
    >>> binarize_mask(np.array([[0, 127, 128, 255]], dtype=np.uint8)).tolist()
    [[False, False, True, True]]
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from umvs.errors import DatasetFormatError
from umvs.io.atomic import atomic_write_bytes
from umvs.io.images import load_image

__all__ = ["MASK_THRESHOLD", "binarize_mask", "encode_object_mask", "read_object_mask", "read_source_mask", "write_object_mask"]

#: A source mask pixel is on the object above this share of its format's maximum
#: (IDR's ``alpha > 127.5`` for 8-bit masks).
MASK_THRESHOLD = 0.5


def binarize_mask(values: np.ndarray) -> np.ndarray:
    """``(H, W)`` bool from a mask image ``(H, W)`` or ``(H, W, C)``: the brightest colour
    channel (the alpha channel where there are 4) above :data:`MASK_THRESHOLD` of the
    dtype's maximum (1.0 for floats)."""
    values = np.asarray(values)
    if values.ndim == 3:
        values = values[..., 3] if values.shape[2] == 4 else values.max(axis=2)
    if values.ndim != 2:
        raise DatasetFormatError("mask", "an (H, W) or (H, W, C) mask image", found=f"shape {values.shape}")
    top = float(np.iinfo(values.dtype).max) if np.issubdtype(values.dtype, np.integer) else 1.0
    return values > MASK_THRESHOLD * top


def read_source_mask(path: str | os.PathLike, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A source data set's mask file as ``(H, W)`` bool (:func:`binarize_mask`).

    Args:
        shape: ``(H, W)`` the mask must have (its image's), or None.

    Raises:
        MissingFileError, DatasetFormatError: naming ``path`` (missing, empty,
            undecodable, or of another size than ``shape``).
    """
    mask = binarize_mask(load_image(path, cv2.IMREAD_UNCHANGED, "an object mask"))
    _check_shape(path, mask, shape)
    return mask


def read_object_mask(path: str | os.PathLike, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A test-layout mask (0/255 PNG) as ``(H, W)`` bool; errors as :func:`read_source_mask`."""
    mask = load_image(path, cv2.IMREAD_GRAYSCALE, "an object mask (test layout masks/)") > 127
    _check_shape(path, mask, shape)
    return mask


def encode_object_mask(mask: np.ndarray) -> bytes:
    """The PNG bytes of a bool ``(H, W)`` mask in the layout's 0/255 format."""
    ok, data = cv2.imencode(".png", np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8))
    if not ok:
        raise DatasetFormatError("mask", "a mask OpenCV can encode as PNG", found=f"shape {np.shape(mask)}")
    return data.tobytes()


def write_object_mask(path: str | os.PathLike, mask: np.ndarray) -> Path:
    """Write a bool ``(H, W)`` mask in the layout's format (atomically)."""
    return atomic_write_bytes(path, encode_object_mask(mask))


def _check_shape(path: str | os.PathLike, mask: np.ndarray, shape: tuple[int, int] | None) -> None:
    if shape is not None and tuple(mask.shape) != tuple(shape):
        height, width = shape
        raise DatasetFormatError(path, f"a {width}x{height} (W x H) mask, the size of its image", found=f"{mask.shape[1]}x{mask.shape[0]}")
