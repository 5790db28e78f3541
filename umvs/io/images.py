"""Images: read as float32 RGB in [0, 1], write as 8-bit PNG/JPEG (atomically)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io.atomic import atomic_write_bytes

_DECODABLE = "an image that OpenCV can decode (png, jpg, ...)"


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as float32 RGB ``(H, W, 3)`` in ``[0, 1]``."""
    image = load_image(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def load_image(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED, what: str = "an image file") -> np.ndarray:
    """OpenCV's array of an image file (``cv2.imread`` with ``flags``): a missing file
    raises :class:`MissingFileError` expecting ``what``; an empty, undecodable or
    oversized one :class:`DatasetFormatError` naming it."""
    path = _check_file(Path(path), what)
    try:
        image = cv2.imread(str(path), flags)
    except cv2.error as exc:  # e.g. a header claiming more than CV_IO_MAX_IMAGE_PIXELS
        raise DatasetFormatError(path, _DECODABLE, found=f"OpenCV error: {exc.err}") from None
    if image is None:
        raise DatasetFormatError(path, _DECODABLE, found="undecodable data")
    return image


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(height, width)`` of an image file."""
    height, width = read_image(path).shape[:2]
    return height, width


def header_size(path: str | os.PathLike) -> tuple[int, int]:
    """``(height, width)`` from the file's header alone (Pillow), for checking a whole
    dataset before training; a format Pillow cannot identify is decoded instead. An
    empty or unidentifiable file raises like :func:`load_image`."""
    from PIL import Image, UnidentifiedImageError

    path = _check_file(Path(path), "an image file")
    try:
        with Image.open(path) as image:
            width, height = image.size
        return height, width
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError):
        height, width = load_image(path).shape[:2]
        return height, width


#: The end of a whole file, by suffix: JPEG's EOI marker, PNG's IEND chunk. OpenCV
#: decodes a truncated file of either into an image with a grey or black bottom.
_TRAILERS = {".jpg": b"\xff\xd9", ".jpeg": b"\xff\xd9", ".png": b"IEND"}


def _check_file(path: Path, what: str) -> Path:
    """``path`` if it is a non-empty file that ends as its format says (no decoding)."""
    if not path.is_file():
        raise MissingFileError(path, what)
    if path.stat().st_size == 0:
        raise DatasetFormatError(path, _DECODABLE, found="an empty file")
    trailer = _TRAILERS.get(path.suffix.lower())
    if trailer is None:
        return path
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 4096))
        tail = f.read()
    if trailer not in tail:
        raise DatasetFormatError(path, f"a whole {path.suffix} file", found=f"no end marker {trailer!r} (a truncated file?)")
    return path


def write_image(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write RGB ``(H, W, 3)`` (float in [0, 1] or uint8) or grey ``(H, W)``."""
    image = np.asarray(image)
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise DatasetFormatError(path, "an (H, W) grey or (H, W, 3) RGB image to write", found=f"shape {image.shape}")
    if image.dtype != np.uint8:
        image = (np.clip(np.nan_to_num(image), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    try:
        encoded, data = cv2.imencode(Path(path).suffix, image)
    except cv2.error:
        encoded = False
    if not encoded:
        raise DatasetFormatError(path, "an image extension OpenCV can write (.png, .jpg)")
    return atomic_write_bytes(path, data.tobytes())  # a full disk names the image, not a temp file


def write_mask(path: str | os.PathLike, mask: np.ndarray) -> Path:
    """Write a boolean mask as a 0/255 PNG (DTU's ``depth_visual`` convention)."""
    return write_image(path, (np.asarray(mask) > 0).astype(np.uint8) * 255)


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a mask PNG as bool ``(H, W)``: true where the pixel is brighter than 10/255."""
    return read_image(path).max(axis=-1) > 10.0 / 255.0
