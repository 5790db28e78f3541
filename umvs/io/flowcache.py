"""The flow cache: RGB2Flow's forward and backward flows of every (reference, source)
training pair, computed once after stage 0 and read by stage 1.

Layout::

    {root}/manifest.json                          # scale, dtype, model hash, pair count
    {root}/{scene}/{ref:08d}_{src:08d}.npz        # fw, bw: (2, h, w) float16

``root`` is a folder or a URI (``s3://bucket/flow_cache``: :mod:`umvs.io.storage`).
Flows are stored at the depth map's resolution (``scale`` of the image, 1/4 for
MVSNet) in pixels of that resolution, as float16 (half the size of float32; the
error, < 0.01 px for flows under 16 px, is far below the flow's own accuracy).

Example:
    >>> import numpy as np, tempfile
    >>> cache = FlowCache(tempfile.mkdtemp())
    >>> fw = np.full((2, 4, 5), 1.5, np.float32)
    >>> _ = cache.write("scan1", 0, 1, fw, -fw)
    >>> float(cache.read("scan1", 0, 1)[1][0, 0, 0])
    -1.5
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from umvs.errors import DatasetFormatError, MissingFileError
from umvs.io import storage

#: Bumped when the cache's layout changes.
FLOW_CACHE_VERSION = 1
MANIFEST = "manifest.json"


class FlowCache:
    """Read and write cached flows under ``root``."""

    def __init__(self, root: str | os.PathLike):
        self.root = storage.location(root)

    @property
    def manifest_path(self) -> Path | str:
        return storage.join(self.root, MANIFEST)

    def path(self, scene: str, ref: int, src: int) -> Path | str:
        return storage.join(self.root, scene, f"{ref:08d}_{src:08d}.npz")

    def has(self, scene: str, ref: int, src: int) -> bool:
        return storage.is_file(self.path(scene, ref, src))

    def write(self, scene: str, ref: int, src: int, flow_fw: np.ndarray, flow_bw: np.ndarray) -> Path | str:
        """Store one pair's flows ``(2, h, w)`` as float16, atomically."""
        buffer = io.BytesIO()
        np.savez(buffer, fw=np.asarray(flow_fw, dtype=np.float16), bw=np.asarray(flow_bw, dtype=np.float16))
        return storage.write_bytes(self.path(scene, ref, src), buffer.getvalue())

    def read(self, scene: str, ref: int, src: int) -> tuple[np.ndarray, np.ndarray]:
        """One pair's ``(flow_fw, flow_bw)``, each float32 ``(2, h, w)``."""
        path = self.path(scene, ref, src)
        try:
            data_bytes = storage.read_bytes(path)
        except (FileNotFoundError, IsADirectoryError):
            raise MissingFileError(path, f"cached flows of scene {scene} pair ({ref}, {src}); rebuild the flow cache") from None
        except OSError as exc:
            raise DatasetFormatError(path, "a readable .npz of cached flows", found=f"{type(exc).__name__}: {exc}") from None
        try:  # the zip's CRC-32 finds a flipped byte
            with np.load(io.BytesIO(data_bytes), allow_pickle=False) as data:
                return data["fw"].astype(np.float32), data["bw"].astype(np.float32)
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise DatasetFormatError(path, "an .npz holding 'fw' and 'bw' flows", found=f"{type(exc).__name__}: {exc}") from None

    def write_manifest(self, **fields) -> Path | str:
        content = {"version": FLOW_CACHE_VERSION, **fields}
        return storage.write_bytes(self.manifest_path, json.dumps(content, indent=2, sort_keys=True).encode("utf-8"))

    def manifest(self) -> dict:
        path = self.manifest_path
        try:
            raw = storage.read_bytes(path)
        except (FileNotFoundError, IsADirectoryError):
            raise MissingFileError(path, "a flow cache manifest (is this folder a flow cache?)") from None
        try:
            content = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetFormatError(path, "a flow cache manifest in JSON", found=f"{type(exc).__name__}: {exc}") from None
        if not isinstance(content, dict) or content.get("version") != FLOW_CACHE_VERSION:
            found = str(content.get("version")) if isinstance(content, dict) else type(content).__name__
            raise DatasetFormatError(path, f"flow cache version {FLOW_CACHE_VERSION}", found=found)
        return content
