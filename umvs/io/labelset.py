"""Pseudo-label sets: Parquet files partitioned by scene, plus a JSON manifest.

A label set is a folder::

    _manifest.json                      what made it, and what is committed (a name
                                        that Parquet readers skip)
    scene=scan1/part-0.parquet          one row per reference view of scan1
    scene=scan2/part-0.parquet
    ...

Plain pyarrow + numpy. The labelling job (``labeling/``) writes it and
:mod:`umvs.data.labels` reads it; ``pyarrow.parquet.read_table(root)`` and
``pandas.read_parquet(root)`` read it too (maps are ``arrow.fixed_shape_tensor``,
row-major; all scenes must share ``(h, w)``).

Columns of a scene file (rows sorted by ``ref_view``; maps ``(h, w)`` at the depth
network's output resolution):

==================  ==========================  ==========================================
column              type                        meaning
==================  ==========================  ==========================================
scene               dictionary<int32, string>   the scene (scan) name
ref_view            int32                       the reference view id
src_views           fixed_size_list<int32>[S]   the source views the label was made with
height, width       int32                       ``(h, w)`` of the maps
depth               tensor<float32, (h, w)>     the pseudo label: mean of T MC samples
uncertainty         tensor<float32, (h, w)>     ``U`` of Eq. 10 (epistemic + aleatoric)
aleatoric_var       tensor<float32, (h, w)>     the mean aleatoric ``σ²`` over the samples
certain_mask        tensor<uint8, (h, w)>       1 where ``exp(-U) > ξ`` (Eq. 11), U in the
                                                manifest's ``config.label.uncertainty_unit``
                                                (squared depth units where it is absent);
                                                uint8 because Arrow bit-packs bools
xi                  float32                     the ``ξ`` of ``certain_mask``
mean_aleatoric_var  float32                     mean of ``aleatoric_var`` over the map
mean_uncertainty    float32                     mean of finite ``U`` over the map
certain_fraction    float32                     fraction of certain pixels
depth_min/max       float32                     the depth hypotheses' range
T                   int32                       MC-Dropout samples
seed                int64                       the label set's seed
view_seed           int64                       the seed of this view's dropout masks
checkpoint_hash     string                      SHA-256 of the model weights
==================  ==========================  ==========================================

A scene is *committed* when the manifest lists it and its file has the SHA-256 the
manifest records for it (label sets written before files had one: the recorded
content checksum); files are written atomically (:func:`umvs.io.storage.write_bytes`:
local files under ``.``-prefixed temp names, then renamed), and :func:`remove_partial`
deletes anything else. ``root`` is a local folder or a URI that pyarrow knows
(``s3://bucket/labels``: :mod:`umvs.io.storage`). The content checksum depends only on the
labels, not on which run, worker, batch or Parquet writer made them; :class:`LabelSet`
checks each file against the manifest before decoding it, and computes the set's
checksum from the files.
Example:
    >>> import tempfile
    >>> root = tempfile.mkdtemp()
    >>> manifest = open_label_set(root, {"checkpoint_hash": "ab12"}, config={"T": 2})
    >>> labels = SceneLabels.from_maps(
    ...     "scan1", ref_view=[1, 0], src_views=[[0], [1]], depth=np.full((2, 4, 6), 500.0),
    ...     uncertainty=np.ones((2, 4, 6)), aleatoric_var=np.ones((2, 4, 6)), xi=0.3,
    ...     depth_min=[425, 425], depth_max=[935, 935], T=2, seed=0, view_seed=[7, 8], checkpoint_hash="ab12")
    >>> manifest = commit_scene(root, manifest, labels)
    >>> back = LabelSet(root).read_scene("scan1")
    >>> back.ref_view.tolist(), back.depth.shape, bool(back.certain_mask.all())
    ([0, 1], (2, 4, 6), True)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Iterable, Mapping
from urllib.parse import quote, unquote

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from umvs.errors import DatasetFormatError, MissingFileError, ShapeError, UMVSError, first_line
from umvs.io import storage

__all__ = [
    "FORMAT_NAME",
    "MANIFEST_FILE",
    "PART_FILE",
    "SCHEMA_VERSION",
    "TENSOR_COLUMNS",
    "LabelSet",
    "LabelSetMismatchError",
    "SceneLabels",
    "add_missing_sha256",
    "certain_from_uncertainty",
    "check_committed",
    "commit_scene",
    "committed_scenes",
    "content_checksum",
    "file_sha256",
    "forget_scenes",
    "open_label_set",
    "read_manifest",
    "read_scene",
    "remove_partial",
    "scene_dir",
    "scene_file",
    "set_checksum",
    "write_manifest",
    "write_scene",
]

#: Bumped when the columns or the manifest change incompatibly.
SCHEMA_VERSION = 1
#: ``manifest["format"]``: tells a label set's manifest from other JSON files.
FORMAT_NAME = "umvs.labelset"
#: Starts with "_" so that Parquet readers (pyarrow, pandas, Spark) skip it when
#: reading the whole folder.
MANIFEST_FILE = "_manifest.json"
#: One file per scene folder (a scene is the unit of commit).
PART_FILE = "part-0.parquet"
#: Hive-style partition folders ``scene=<name>`` (name URI-encoded).
SCENE_PREFIX = "scene="
#: The 2-D maps and their dtypes (little-endian, as Parquet stores them).
TENSOR_COLUMNS: dict[str, np.dtype] = {
    "depth": np.dtype("<f4"),
    "uncertainty": np.dtype("<f4"),
    "aleatoric_var": np.dtype("<f4"),
    "certain_mask": np.dtype("u1"),
}
#: Scene files are zstd-compressed (masks and smooth maps shrink; floats barely do).
COMPRESSION = "zstd"
#: Key of the schema version in each Parquet file's metadata.
FILE_METADATA_KEY = b"umvs.labelset.schema_version"
#: Scenes :class:`LabelSet` keeps decoded (a DataLoader touches scenes at random).
DEFAULT_CACHED_SCENES = 8


class LabelSetMismatchError(DatasetFormatError):
    """An output folder holds a label set made differently (another checkpoint, T,
    seed, data ...): resuming into it would mix two label sets, so nothing is written."""


# --------------------------------------------------------------------------- one scene's rows


@dataclasses.dataclass
class SceneLabels:
    """The labels of one scene, ``N`` rows, maps ``(N, h, w)``.

    Build with :meth:`from_maps` (which derives the mask and the per-row statistics);
    :func:`read_scene` returns one with rows sorted by ``ref_view``.
    """

    scene: str
    ref_view: np.ndarray  # (N,) int
    src_views: np.ndarray  # (N, S) int
    depth: np.ndarray  # (N, h, w) float32
    uncertainty: np.ndarray  # (N, h, w) float32
    aleatoric_var: np.ndarray  # (N, h, w) float32
    certain_mask: np.ndarray  # (N, h, w) bool
    xi: float
    depth_min: np.ndarray  # (N,) float32
    depth_max: np.ndarray  # (N,) float32
    T: int
    seed: int
    view_seed: np.ndarray  # (N,) int64
    checkpoint_hash: str

    @classmethod
    def from_maps(
        cls,
        scene: str,
        *,
        ref_view,
        src_views,
        depth,
        uncertainty,
        aleatoric_var,
        xi: float,
        depth_min,
        depth_max,
        T: int,
        seed: int,
        view_seed,
        checkpoint_hash: str,
        certain_mask=None,
    ) -> "SceneLabels":
        """Rows from arrays; ``certain_mask`` defaults to ``exp(-U) > ξ`` on finite
        ``U`` (Eq. 11, as :func:`umvs.losses.self_training.uncertainty_mask`)."""
        uncertainty = np.asarray(uncertainty, dtype=np.float32)
        if certain_mask is None:
            certain_mask = certain_from_uncertainty(uncertainty, xi)
        labels = cls(
            scene=str(scene),
            ref_view=np.asarray(ref_view, dtype=np.int64).reshape(-1),
            src_views=np.asarray(src_views, dtype=np.int64).reshape(len(np.atleast_1d(ref_view)), -1),
            depth=np.asarray(depth, dtype=np.float32),
            uncertainty=uncertainty,
            aleatoric_var=np.asarray(aleatoric_var, dtype=np.float32),
            certain_mask=np.asarray(certain_mask, dtype=bool),
            xi=float(xi),
            depth_min=np.asarray(depth_min, dtype=np.float32).reshape(-1),
            depth_max=np.asarray(depth_max, dtype=np.float32).reshape(-1),
            T=int(T),
            seed=int(seed),
            view_seed=np.asarray(view_seed, dtype=np.int64).reshape(-1),
            checkpoint_hash=str(checkpoint_hash),
        )
        labels.check()
        return labels

    def __len__(self) -> int:
        return len(self.ref_view)

    @property
    def height(self) -> int:
        return int(self.depth.shape[1])

    @property
    def width(self) -> int:
        return int(self.depth.shape[2])

    def check(self) -> None:
        """Raise :class:`ShapeError` unless every column has ``N`` rows and the maps
        one ``(h, w)``; raise :class:`DatasetFormatError` on repeated views."""
        _check_scene_name(self.scene)
        n = len(self.ref_view)
        if self.depth.ndim != 3 or self.depth.shape[0] != n:
            raise ShapeError(f"{self.scene}: depth", f"({n}, h, w)", self.depth.shape)
        for name in ("uncertainty", "aleatoric_var", "certain_mask"):
            if getattr(self, name).shape != self.depth.shape:
                raise ShapeError(f"{self.scene}: {name}", str(self.depth.shape), getattr(self, name).shape)
        for name in ("depth_min", "depth_max", "view_seed"):
            if getattr(self, name).shape != (n,):
                raise ShapeError(f"{self.scene}: {name}", f"({n},)", getattr(self, name).shape)
        if self.src_views.shape[0] != n:
            raise ShapeError(f"{self.scene}: src_views", f"({n}, S)", self.src_views.shape)
        if len(np.unique(self.ref_view)) != n:
            raise DatasetFormatError(f"scene {self.scene}", "one row per reference view", found=f"views {sorted(self.ref_view.tolist())}")

    def sorted(self) -> "SceneLabels":
        """The same rows ordered by ``ref_view`` (the order files and checksums use)."""
        order = np.argsort(self.ref_view, kind="stable")
        changes = {name: getattr(self, name)[order] for name in _ROW_ARRAYS}
        return dataclasses.replace(self, **changes)

    def row(self, ref_view: int) -> dict[str, Any]:
        """The maps and scalars of one reference view, as numpy."""
        where = np.flatnonzero(self.ref_view == ref_view)
        if not len(where):
            raise MissingFileError(f"label set scene {self.scene}", f"a label for reference view {ref_view}")
        i = int(where[0])
        return {
            "scene": self.scene,
            "ref_view": int(self.ref_view[i]),
            "src_views": self.src_views[i],
            "depth": self.depth[i],
            "uncertainty": self.uncertainty[i],
            "aleatoric_var": self.aleatoric_var[i],
            "certain_mask": self.certain_mask[i],
            "depth_min": float(self.depth_min[i]),
            "depth_max": float(self.depth_max[i]),
            "view_seed": int(self.view_seed[i]),
        }

    def to_table(self) -> pa.Table:
        """The Arrow table of the scene file (rows sorted by ``ref_view``)."""
        labels = self.sorted()
        n = len(labels)
        finite = np.isfinite(labels.uncertainty)
        mean_u = np.where(finite, labels.uncertainty, 0).reshape(n, -1).sum(1) / np.maximum(finite.reshape(n, -1).sum(1), 1)
        columns = {
            "scene": pa.array([labels.scene] * n, pa.string()).dictionary_encode().cast(pa.dictionary(pa.int32(), pa.string())),
            "ref_view": pa.array(labels.ref_view, pa.int32()),
            "src_views": pa.FixedSizeListArray.from_arrays(pa.array(labels.src_views.reshape(-1), pa.int32()), labels.src_views.shape[1]),
            "height": pa.array(np.full(n, labels.height), pa.int32()),
            "width": pa.array(np.full(n, labels.width), pa.int32()),
            "depth": _tensor(labels.depth, "depth"),
            "uncertainty": _tensor(labels.uncertainty, "uncertainty"),
            "aleatoric_var": _tensor(labels.aleatoric_var, "aleatoric_var"),
            "certain_mask": _tensor(labels.certain_mask, "certain_mask"),
            "xi": pa.array(np.full(n, labels.xi), pa.float32()),
            "mean_aleatoric_var": pa.array(labels.aleatoric_var.reshape(n, -1).mean(1), pa.float32()),
            "mean_uncertainty": pa.array(mean_u, pa.float32()),
            "certain_fraction": pa.array(labels.certain_mask.reshape(n, -1).mean(1), pa.float32()),
            "depth_min": pa.array(labels.depth_min, pa.float32()),
            "depth_max": pa.array(labels.depth_max, pa.float32()),
            "T": pa.array(np.full(n, labels.T), pa.int32()),
            "seed": pa.array(np.full(n, labels.seed), pa.int64()),
            "view_seed": pa.array(labels.view_seed, pa.int64()),
            "checkpoint_hash": pa.array([labels.checkpoint_hash] * n, pa.string()),
        }
        table = pa.table(columns)
        return table.replace_schema_metadata({FILE_METADATA_KEY: str(SCHEMA_VERSION).encode()})


#: Per-row arrays that :meth:`SceneLabels.sorted` reorders.
_ROW_ARRAYS = ("ref_view", "src_views", "depth", "uncertainty", "aleatoric_var", "certain_mask", "depth_min", "depth_max", "view_seed")


def certain_from_uncertainty(uncertainty: np.ndarray, xi: float) -> np.ndarray:
    """Eq. 11 in numpy: ``exp(-U) > ξ`` where ``U`` is finite.

    Example:
        >>> certain_from_uncertainty(np.array([0.0, 1.0, 2.0, np.nan]), 0.3).tolist()
        [True, True, False, False]
    """
    uncertainty = np.asarray(uncertainty)
    finite = np.isfinite(uncertainty)
    with np.errstate(over="ignore"):
        return finite & (np.exp(-np.where(finite, uncertainty, 0.0)) > xi)


def content_checksum(labels: SceneLabels) -> str:
    """SHA-256 over each row's ``ref_view`` (int64) and map bytes (the dtypes of
    :data:`TENSOR_COLUMNS`, little-endian), rows sorted by ``ref_view``."""
    labels = labels.sorted()
    digest = hashlib.sha256()
    for i in range(len(labels)):
        digest.update(np.int64(labels.ref_view[i]).astype("<i8").tobytes())
        for name, dtype in TENSOR_COLUMNS.items():
            digest.update(np.ascontiguousarray(getattr(labels, name)[i], dtype=dtype).tobytes())
    return digest.hexdigest()


def set_checksum(manifest: Mapping[str, Any]) -> str:
    """One checksum of a whole label set, from the scene checksums its manifest records
    (:meth:`LabelSet.checksum` computes the same from the files)."""
    return _combined_checksum({scene: record["checksum"] for scene, record in manifest["scenes"].items()})


def _combined_checksum(checksums: Mapping[str, str]) -> str:
    """SHA-256 of ``scene -> content checksum`` in name order."""
    digest = hashlib.sha256()
    for scene in sorted(checksums):
        digest.update(f"{scene}\0{checksums[scene]}\n".encode())
    return digest.hexdigest()


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (a local path or a URI)."""
    return storage.sha256(path)


# --------------------------------------------------------------------------- files


def _scene_folder_name(scene: str) -> str:
    """``scene=<name>`` (the name URI-encoded, as hive partitioning decodes it)."""
    _check_scene_name(scene)
    return f"{SCENE_PREFIX}{quote(scene, safe='')}"


def scene_dir(root: str | os.PathLike, scene: str) -> Path | str:
    """``root/scene=<name>``: a :class:`Path` under a local root, a URI under a URI."""
    return storage.join(root, _scene_folder_name(scene))


def scene_file(root: str | os.PathLike, scene: str) -> Path | str:
    return storage.join(root, _scene_folder_name(scene), PART_FILE)


def write_scene(root: str | os.PathLike, labels: SceneLabels) -> dict[str, Any]:
    """Write one scene's file atomically and return its manifest record (does not
    touch the manifest: see :func:`commit_scene`)."""
    labels.check()
    labels = labels.sorted()
    sink = pa.BufferOutputStream()
    pq.write_table(labels.to_table(), sink, compression=COMPRESSION)
    data = sink.getvalue().to_pybytes()
    storage.write_bytes(scene_file(root, labels.scene), data)
    return {
        "rows": len(labels),
        "checksum": content_checksum(labels),
        "sha256": hashlib.sha256(data).hexdigest(),
        "file": f"{_scene_folder_name(labels.scene)}/{PART_FILE}",
        "ref_views": labels.ref_view.tolist(),
        "height": labels.height,
        "width": labels.width,
        "bytes": len(data),
    }


def read_scene(root: str | os.PathLike, scene: str, verify_checksum: str | None = None, *, verify_sha256: str | None = None) -> SceneLabels:
    """Read one scene file (rows sorted by ``ref_view``).

    Raises :class:`DatasetFormatError` when the file is not a label file of ``scene``,
    when ``verify_sha256`` is given and the file's bytes have another SHA-256 (checked
    before decoding), and when ``verify_checksum`` is given and the content has another
    checksum; :class:`MissingFileError` when there is no file.
    """
    path = scene_file(root, scene)
    data = _read_file(path, scene)
    if verify_sha256 is not None:
        _check_sha256(path, data, verify_sha256, "the SHA-256 the manifest records")
    labels = _decode_scene(path, scene, data)
    if verify_checksum is not None and content_checksum(labels) != verify_checksum:
        raise DatasetFormatError(path, f"content with checksum {verify_checksum} (the manifest's)", found=content_checksum(labels))
    return labels


def _read_file(path: Path | str, scene: str) -> bytes:
    try:
        return storage.read_bytes(path)
    except FileNotFoundError:
        raise MissingFileError(path, f"the label file of scene {scene}") from None
    except OSError as exc:
        raise DatasetFormatError(path, f"a readable label file of scene {scene}", found=exc.strerror or type(exc).__name__) from None


def _check_sha256(path: Path | str, data: bytes, expected: str, source: str) -> None:
    actual = hashlib.sha256(data).hexdigest()
    if actual != expected:
        raise DatasetFormatError(path, f"{source}, {expected}", found=f"{actual} (the file was changed after it was committed)")


def _decode_scene(path: Path | str, scene: str, data: bytes) -> SceneLabels:
    """The labels in a scene file's bytes; :class:`UMVSError` for any bytes that are not
    a label file of ``scene``."""
    try:
        table = pq.ParquetFile(pa.BufferReader(data)).read()
    except (pa.ArrowException, OSError, ValueError) as exc:  # ValueError: e.g. column names not UTF-8
        raise DatasetFormatError(path, "a Parquet label file", found=first_line(exc)) from None
    _check_columns(path, table)
    try:
        labels = _labels_from_table(path, table)
    except pa.ArrowException as exc:
        raise DatasetFormatError(path, "label columns that decode", found=first_line(exc)) from None
    labels.check()
    if len(labels) and labels.scene != scene:
        raise DatasetFormatError(path, f"rows of scene {scene}", found=f"rows of scene {labels.scene}")
    return labels


def _check_columns(path: Path | str, table: pa.Table) -> None:
    """Every column :func:`read_scene` decodes is there, of its type, without nulls."""
    missing = [name for name in _FILE_COLUMNS if name not in table.column_names]
    if missing:
        raise DatasetFormatError(path, "the label-set columns " + ", ".join(_FILE_COLUMNS), found="no " + ", ".join(missing))
    shapes = set()
    for name in _FILE_COLUMNS:
        column = table[name]
        kind, fits = _COLUMN_TYPES[name]
        if not fits(column.type):
            raise DatasetFormatError(path, f"column {name} of type {kind}", found=str(column.type))
        if column.null_count or any(_nested_nulls(chunk) for chunk in column.chunks):
            raise DatasetFormatError(path, f"column {name} without nulls", found=f"{column.null_count} null rows or null values")
        if name in TENSOR_COLUMNS:
            shapes.add(tuple(column.type.shape))
    if len(shapes) > 1:
        raise DatasetFormatError(path, "maps of one (h, w)", found=", ".join(map(str, sorted(shapes))))


def _nested_nulls(chunk: pa.Array) -> int:
    if isinstance(chunk, pa.ExtensionArray):
        chunk = chunk.storage
    return chunk.flatten().null_count if isinstance(chunk, pa.FixedSizeListArray) else 0


def _labels_from_table(path: Path | str, table: pa.Table) -> SceneLabels:
    maps = {}
    for name, dtype in TENSOR_COLUMNS.items():
        column = table[name].combine_chunks()
        values = column.to_numpy_ndarray() if len(column) else np.zeros((0, *column.type.shape), dtype)
        maps[name] = values.astype(dtype, copy=False)
    scenes = set(table["scene"].to_pylist())
    if len(scenes) > 1:
        raise DatasetFormatError(path, "rows of one scene", found=", ".join(sorted(map(str, scenes))))
    src = table["src_views"].combine_chunks()
    width = src.type.list_size
    labels = SceneLabels(
        scene=scenes.pop() if scenes else unquote(str(path).rstrip("/").split("/")[-2][len(SCENE_PREFIX) :]),
        ref_view=table["ref_view"].to_numpy().astype(np.int64),
        src_views=src.flatten().to_numpy().astype(np.int64).reshape(len(src), width),
        depth=maps["depth"],
        uncertainty=maps["uncertainty"],
        aleatoric_var=maps["aleatoric_var"],
        certain_mask=maps["certain_mask"].astype(bool),
        xi=float(table["xi"][0].as_py()) if len(table) else 0.0,
        depth_min=table["depth_min"].to_numpy(),
        depth_max=table["depth_max"].to_numpy(),
        T=int(table["T"][0].as_py()) if len(table) else 0,
        seed=int(table["seed"][0].as_py()) if len(table) else 0,
        view_seed=table["view_seed"].to_numpy().astype(np.int64),
        checkpoint_hash=str(table["checkpoint_hash"][0].as_py()) if len(table) else "",
    )
    return labels.sorted()


def _tensor_type(value_type: pa.DataType) -> Any:
    def fits(kind: pa.DataType) -> bool:
        return (
            isinstance(kind, pa.FixedShapeTensorType)
            and kind.value_type == value_type
            and len(kind.shape) == 2
            and list(kind.permutation or [0, 1]) == [0, 1]
        )

    return f"arrow.fixed_shape_tensor<{value_type}> of 2 dimensions", fits


def _exactly(kind: pa.DataType) -> Any:
    return str(kind), lambda found: found == kind


#: What each column :func:`read_scene` decodes must be: (description, test of the type).
_COLUMN_TYPES = {
    "scene": ("string or dictionary<int32, string>", lambda kind: kind in (pa.string(), pa.dictionary(pa.int32(), pa.string()))),
    "ref_view": _exactly(pa.int32()),
    "src_views": (
        "fixed_size_list<int32>",
        lambda kind: isinstance(kind, pa.FixedSizeListType) and kind.value_type == pa.int32(),
    ),
    **{name: _tensor_type(pa.from_numpy_dtype(dtype)) for name, dtype in TENSOR_COLUMNS.items()},
    "xi": _exactly(pa.float32()),
    "depth_min": _exactly(pa.float32()),
    "depth_max": _exactly(pa.float32()),
    "T": _exactly(pa.int32()),
    "seed": _exactly(pa.int64()),
    "view_seed": _exactly(pa.int64()),
    "checkpoint_hash": _exactly(pa.string()),
}
#: Columns :func:`read_scene` needs.
_FILE_COLUMNS = tuple(_COLUMN_TYPES)


# --------------------------------------------------------------------------- manifest


def read_manifest(root: str | os.PathLike) -> dict[str, Any]:
    """The manifest of the label set at ``root``; :class:`DatasetFormatError` unless it
    is one (JSON, this format and schema version, the fields readers use of their
    types), :class:`MissingFileError` when there is none."""
    path = storage.join(root, MANIFEST_FILE)
    try:
        data = storage.read_bytes(path)
    except FileNotFoundError:
        raise MissingFileError(path, f"a label set's {MANIFEST_FILE}") from None
    except IsADirectoryError:
        raise MissingFileError(path, f"a label set's {MANIFEST_FILE}", found="a folder") from None
    except OSError as exc:
        raise DatasetFormatError(path, f"a readable {MANIFEST_FILE}", found=exc.strerror or type(exc).__name__) from None
    try:
        manifest = json.loads(data.decode("utf-8"))
    except json.JSONDecodeError as exc:
        raise DatasetFormatError(path, "a JSON manifest", line=exc.lineno, found=exc.msg) from None
    except (ValueError, RecursionError) as exc:  # not UTF-8, an integer too long, nesting too deep
        raise DatasetFormatError(path, "a JSON manifest", found=first_line(exc)[:200]) from None
    _check_manifest(path, manifest)
    return manifest


def _check_manifest(path: Path | str, manifest: Any) -> None:
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise DatasetFormatError(path, f"a manifest with format {FORMAT_NAME!r}", found=_short(found))
    if not _is_int(manifest.get("schema_version")) or manifest["schema_version"] != SCHEMA_VERSION:
        raise DatasetFormatError(path, f"schema_version {SCHEMA_VERSION}", found=_short(manifest.get("schema_version", "<absent>")))
    _check_fields(path, manifest, _MANIFEST_FIELDS, "")
    for scene, record in manifest["scenes"].items():
        if not _is_scene_name(scene):
            raise DatasetFormatError(path, "scenes named by plain folder names", found=_short(scene))
        if not isinstance(record, dict):
            raise DatasetFormatError(path, f"scenes.{scene}: a record (an object)", found=_short(record))
        _check_fields(path, record, _RECORD_FIELDS, f"scenes.{scene}.")
        if record["rows"] != len(record["ref_views"]) or len(set(record["ref_views"])) != len(record["ref_views"]):
            found = f"{record['rows']} rows, views {_short(record['ref_views'])}"
            raise DatasetFormatError(path, f"scenes.{scene}: rows distinct ref_views", found=found)
    for scene, rows in (manifest.get("expected_scenes") or {}).items():
        if not _is_count(rows):
            raise DatasetFormatError(path, f"expected_scenes.{scene}: a view count", found=_short(rows))


def _check_fields(path: Path | str, content: Mapping[str, Any], fields: Mapping[str, tuple[bool, str, Any]], prefix: str) -> None:
    for name, (required, what, fits) in fields.items():
        if name not in content:
            if required:
                raise DatasetFormatError(path, f"{prefix}{name}: {what}", found="nothing")
        elif not fits(content[name]):
            raise DatasetFormatError(path, f"{prefix}{name}: {what}", found=_short(content[name]))


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_count(value: Any) -> bool:
    return _is_int(value) and value >= 0


def _is_digest(value: Any) -> bool:
    return isinstance(value, str) and re.fullmatch("[0-9a-f]{64}", value) is not None


def _is_scene_name(value: Any) -> bool:
    return isinstance(value, str) and bool(value) and not value.startswith(".") and "/" not in value and "\\" not in value


#: The manifest's fields that readers use: name -> (required, description, test).
_MANIFEST_FIELDS: dict[str, tuple[bool, str, Any]] = {
    "label_set_id": (True, "a string", lambda v: isinstance(v, str)),
    "identity": (False, "an object", lambda v: isinstance(v, dict)),
    "scenes": (True, "an object of scene records", lambda v: isinstance(v, dict)),
    "expected_scenes": (False, "an object of view counts", lambda v: isinstance(v, dict)),
    "complete": (False, "true or false", lambda v: isinstance(v, bool)),
    "num_rows": (False, "a row count", _is_count),
    "content_checksum": (False, "a SHA-256 hex digest", _is_digest),
}
#: The fields of a scene's record; ``sha256`` is absent from label sets written before
#: it was recorded (their files are checked by content checksum instead).
_RECORD_FIELDS: dict[str, tuple[bool, str, Any]] = {
    "rows": (True, "a row count", _is_count),
    "checksum": (True, "a SHA-256 hex digest", _is_digest),
    "sha256": (False, "a SHA-256 hex digest", _is_digest),
    "file": (True, "a path", lambda v: isinstance(v, str)),
    "ref_views": (True, "a list of view ids", lambda v: isinstance(v, list) and all(map(_is_int, v))),
    "height": (True, "a pixel count", _is_count),
    "width": (True, "a pixel count", _is_count),
    "bytes": (False, "a byte count", _is_count),
    "depth_scale": (False, "a positive number", lambda v: _is_number(v) and v > 0),
    "u_hist": (False, "a list of counts", lambda v: isinstance(v, list) and all(map(_is_count, v))),
}


def _is_number(value: Any) -> bool:
    return (isinstance(value, float) and np.isfinite(value)) or _is_int(value)


def write_manifest(root: str | os.PathLike, manifest: Mapping[str, Any]) -> Path | str:
    """Rewrite the manifest atomically (``updated`` set to now)."""
    content = dict(manifest)
    content["updated"] = time.time()
    content["num_rows"] = sum(record["rows"] for record in content["scenes"].values())
    content["content_checksum"] = set_checksum(content)
    return storage.write_bytes(storage.join(root, MANIFEST_FILE), (_dumps(content) + "\n").encode("utf-8"))


def open_label_set(
    root: str | os.PathLike, identity: Mapping[str, Any], config: Mapping[str, Any] | None = None, **info: Any
) -> dict[str, Any]:
    """The manifest of the label set at ``root``, created when there is none.

        root: must not exist, be empty, or hold a label set of the same ``identity``.
        identity: what makes two label sets the same (checkpoint hash, T, seed, ξ, data
            ...); compared on resume.
        config: the label set's full config (stored; not compared).
        info: further top-level manifest entries; on resume they update the stored ones.

    Raises:
        LabelSetMismatchError: ``root`` holds a label set of another identity.
        DatasetFormatError: ``root`` is a file, or a non-empty folder that is not a
            label set.
    """
    identity = json.loads(json.dumps(identity, sort_keys=True))
    if storage.is_file(root):
        raise DatasetFormatError(root, "a folder for the label set", found="a file")
    manifest_path = storage.join(root, MANIFEST_FILE)
    if storage.is_file(manifest_path):
        manifest = read_manifest(root)
        differences = _differences(manifest.get("identity", {}), identity)
        if differences:
            raise LabelSetMismatchError(
                manifest_path,
                "a label set made like this job's (choose another output folder, or delete this one)",
                found="; ".join(differences),
            )
        manifest.update(json.loads(json.dumps(info, default=str)))
        return manifest
    others = []
    for name, folder in storage.list_dir(root):
        if not folder and _is_temp(name):  # a first manifest never renamed into place: a job killed at its start
            storage.remove(storage.join(root, name))
        else:
            others.append(name)
    if others:
        raise DatasetFormatError(root, f"an empty folder or an existing label set (with {MANIFEST_FILE})", found="other files")
    if not storage.is_uri(root):  # an object store has no folders
        Path(root).mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "label_set_id": hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16],
        "identity": identity,
        "config": json.loads(json.dumps(config or {}, default=str)),
        "created": time.time(),
        "scenes": {},
        **json.loads(json.dumps(info, default=str)),
    }
    write_manifest(root, manifest)
    return read_manifest(root)


def commit_scene(root: str | os.PathLike, manifest: dict[str, Any], labels: SceneLabels, **extra: Any) -> dict[str, Any]:
    """Write ``labels``' file atomically, then record it in the manifest (rewritten
    atomically); ``extra`` goes into the scene's record (e.g. timing). Returns the
    updated manifest."""
    return record_scene(root, manifest, labels.scene, write_scene(root, labels), **extra)


def record_scene(
    root: str | os.PathLike, manifest: Mapping[str, Any], scene: str, record: Mapping[str, Any], **extra: Any
) -> dict[str, Any]:
    """Record a scene file already in place (``record`` from :func:`write_scene`, on
    any process) in the manifest, rewritten atomically; ``extra`` goes into the
    record. Returns the updated manifest."""
    record = {**record, **json.loads(json.dumps(extra, default=str))}
    manifest = dict(manifest)
    manifest["scenes"] = {**manifest["scenes"], scene: record}
    write_manifest(root, manifest)
    return read_manifest(root)


def check_committed(root: str | os.PathLike, manifest: Mapping[str, Any]) -> dict[str, str]:
    """The scenes the manifest lists whose file is not the one it recorded, each with
    what is wrong: missing, other bytes than its SHA-256 (records without one: other
    content than its checksum, or other rows)."""
    problems = {}
    for scene, record in sorted(manifest["scenes"].items()):
        path = scene_file(root, scene)
        try:
            if "sha256" in record:
                actual = file_sha256(path)
                if actual != record["sha256"]:
                    problems[scene] = f"its file's SHA-256 is {actual}, the manifest records {record['sha256']}"
                continue
            labels = read_scene(root, scene, verify_checksum=record["checksum"])
            if labels.ref_view.tolist() != sorted(record["ref_views"]):
                problems[scene] = f"its file holds views {labels.ref_view.tolist()}, the manifest records {sorted(record['ref_views'])}"
        except FileNotFoundError:
            problems[scene] = f"its file {path} is missing"
        except (UMVSError, OSError) as exc:
            problems[scene] = str(exc)
    return problems


def committed_scenes(root: str | os.PathLike, manifest: Mapping[str, Any]) -> set[str]:
    """Scenes the manifest lists whose file is the one it recorded (see
    :func:`check_committed`)."""
    return set(manifest["scenes"]) - set(check_committed(root, manifest))


def add_missing_sha256(root: str | os.PathLike, manifest: Mapping[str, Any], scenes: Iterable[str]) -> dict[str, Any]:
    """The manifest with the files' SHA-256 added to the records of ``scenes`` that
    have none (call it for files just verified by content checksum)."""
    records = dict(manifest["scenes"])
    for scene in scenes:
        if "sha256" not in records[scene]:
            records[scene] = {**records[scene], "sha256": file_sha256(scene_file(root, scene))}
    return {**manifest, "scenes": records}


def remove_partial(root: str | os.PathLike, manifest: Mapping[str, Any], committed: Iterable[str] | None = None) -> list[Path | str]:
    """Delete what a killed job left: ``scene=`` folders not committed (``committed``,
    default :func:`committed_scenes`), and temp files (``.*.tmp*``, as
    :func:`umvs.io.atomic.atomic_path` names them) at the top and inside committed
    scenes. Returns what was removed. Nothing else is touched."""
    committed = committed_scenes(root, manifest) if committed is None else set(committed)
    removed: list[Path | str] = []
    for name, folder in storage.list_dir(root):
        entry = storage.join(root, name)
        if _is_temp(name) and not folder:
            removed.append(entry)
            storage.remove(entry)
            continue
        if not (folder and name.startswith(SCENE_PREFIX)):
            continue
        if unquote(name[len(SCENE_PREFIX) :]) not in committed:
            removed.append(entry)
            storage.remove(entry)
            continue
        for inner, _ in storage.list_dir(entry):
            if _is_temp(inner):
                removed.append(storage.join(entry, inner))
                storage.remove(storage.join(entry, inner))
    return removed


def forget_scenes(manifest: Mapping[str, Any], scenes: Iterable[str]) -> dict[str, Any]:
    """The manifest without ``scenes`` (records whose files turned out partial)."""
    drop = set(scenes)
    return {**manifest, "scenes": {k: v for k, v in manifest["scenes"].items() if k not in drop}}


# --------------------------------------------------------------------------- reader


class LabelSet:
    """Read access to a label set: the manifest, and scenes decoded on first use
    (an LRU of ``max_cached_scenes``), each file checked against the manifest before
    it is decoded. Pickles without its cache, so DataLoader workers each decode what
    they use."""

    def __init__(self, root: str | os.PathLike, max_cached_scenes: int = DEFAULT_CACHED_SCENES):
        self.root = storage.location(root)
        self.manifest = read_manifest(self.root)
        self.max_cached_scenes = max(1, int(max_cached_scenes))
        self._cache: OrderedDict[str, SceneLabels] = OrderedDict()

    @property
    def scenes(self) -> list[str]:
        return sorted(self.manifest["scenes"])

    def ref_views(self, scene: str) -> list[int]:
        """The reference views labelled in ``scene`` (from the manifest)."""
        return list(self._record(scene)["ref_views"])

    def shape(self, scene: str) -> tuple[int, int]:
        """``(h, w)`` of ``scene``'s maps (from the manifest)."""
        record = self._record(scene)
        return int(record["height"]), int(record["width"])

    def has(self, scene: str, ref_view: int) -> bool:
        return scene in self.manifest["scenes"] and int(ref_view) in self.manifest["scenes"][scene]["ref_views"]

    def read_scene(self, scene: str) -> SceneLabels:
        """One scene's labels (cached), read from a file with the SHA-256 the manifest
        records (sets without one: content with the recorded checksum) and the views
        it lists; else :class:`DatasetFormatError` naming the file and the manifest."""
        if scene in self._cache:
            self._cache.move_to_end(scene)
            return self._cache[scene]
        labels = self._read_verified(scene, content="sha256" not in self._record(scene))
        self._cache[scene] = labels
        while len(self._cache) > self.max_cached_scenes:
            self._cache.popitem(last=False)
        return labels

    def get(self, scene: str, ref_view: int) -> dict[str, Any]:
        """The label of one ``(scene, ref_view)`` as numpy (see :meth:`SceneLabels.row`)."""
        if not self.has(scene, ref_view):
            raise MissingFileError(self.manifest_path, f"a label for scene {scene}, reference view {ref_view}")
        return self.read_scene(scene).row(int(ref_view))

    def verify(self) -> dict[str, str]:
        """Re-read every scene and check its file's SHA-256 and its content checksum
        against the manifest; returns scene → content checksum computed from the file."""
        return {scene: content_checksum(self._read_verified(scene, content=True)) for scene in self.scenes}

    def verify_files(self, scenes: Iterable[str] | None = None) -> list[str]:
        """Check the SHA-256 of ``scenes``' files (default: all) against the manifest,
        without decoding them; returns those whose record has none (a set written
        before SHA-256s were recorded: :meth:`read_scene` checks their content)."""
        unhashed = []
        for scene in sorted(self.scenes if scenes is None else set(scenes)):
            record = self._record(scene)
            if "sha256" not in record:
                unhashed.append(scene)
                continue
            path = scene_file(self.root, scene)
            try:
                actual = file_sha256(path)
            except FileNotFoundError:
                raise MissingFileError(path, f"the label file of scene {scene} that {self.manifest_path} lists") from None
            except OSError as exc:
                raise DatasetFormatError(path, f"a readable label file of scene {scene}", found=exc.strerror) from None
            if actual != record["sha256"]:
                raise DatasetFormatError(
                    path, f"the SHA-256 {self.manifest_path} records, {record['sha256']}", found=f"{actual} (the file was changed)"
                )
        return unhashed

    def checksum(self) -> str:
        """The set's content checksum computed from its files (every scene verified as
        in :meth:`verify`); equals the manifest's ``content_checksum`` for a whole set."""
        return _combined_checksum(self.verify())

    @property
    def manifest_path(self) -> Path | str:
        return storage.join(self.root, MANIFEST_FILE)

    def _read_verified(self, scene: str, content: bool) -> SceneLabels:
        """Decode ``scene``'s file after checking its bytes' SHA-256 (where recorded),
        then, with ``content``, its content checksum, and its views."""
        record = self._record(scene)
        path = scene_file(self.root, scene)
        data = _read_file(path, scene)
        if "sha256" in record:
            _check_sha256(path, data, record["sha256"], f"the SHA-256 {self.manifest_path} records")
        labels = _decode_scene(path, scene, data)
        if labels.ref_view.tolist() != sorted(record["ref_views"]):
            expected = f"the views {self.manifest_path} lists, {sorted(record['ref_views'])}"
            raise DatasetFormatError(path, expected, found=str(labels.ref_view.tolist()))
        if content and content_checksum(labels) != record["checksum"]:
            raise DatasetFormatError(
                path, f"content with the checksum {self.manifest_path} records, {record['checksum']}", found=content_checksum(labels)
            )
        return labels

    def _record(self, scene: str) -> dict[str, Any]:
        if scene not in self.manifest["scenes"]:
            raise MissingFileError(self.manifest_path, f"scene {scene} in the label set", found="scenes " + ", ".join(self.scenes))
        return self.manifest["scenes"][scene]

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        return state


# --------------------------------------------------------------------------- helpers


def _is_temp(name: str) -> bool:
    """A temp name of :func:`umvs.io.atomic.atomic_path`: ``.<stem>.<random>.tmp<suffix>``."""
    return name.startswith(".") and ".tmp" in name


def _tensor(values: np.ndarray, name: str) -> pa.Array:
    array = np.ascontiguousarray(values, dtype=TENSOR_COLUMNS[name])
    if array.shape[0] == 0:
        storage = pa.array([], pa.list_(pa.from_numpy_dtype(array.dtype), int(np.prod(array.shape[1:]))))
        return pa.ExtensionArray.from_storage(pa.fixed_shape_tensor(pa.from_numpy_dtype(array.dtype), array.shape[1:]), storage)
    return pa.FixedShapeTensorArray.from_numpy_ndarray(array)


def _check_scene_name(scene: str) -> None:
    if not isinstance(scene, str) or not scene or scene.startswith(".") or "/" in scene or "\\" in scene:
        raise DatasetFormatError(f"scene {scene!r}", "a scene name that is a plain folder name (not empty, no '/', not starting with '.')")


def _differences(stored: Any, wanted: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON values differ, with both values."""
    if isinstance(stored, dict) and isinstance(wanted, dict):
        out = []
        for key in sorted(set(stored) | set(wanted)):
            out += _differences(stored.get(key, "<absent>"), wanted.get(key, "<absent>"), f"{prefix}{key}.")
        return out
    if stored != wanted:
        return [f"{prefix.rstrip('.')}: {_short(stored)} in the label set, {_short(wanted)} in this job"]
    return []


#: A JSON list of numbers spread over lines by ``indent`` (collapsed back to one line).
_NUMBER = r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"
_NUMBER_LIST = re.compile(r"\[\s*((?:" + _NUMBER + r",\s*)*" + _NUMBER + r")\s*\]")


def _dumps(content: Mapping[str, Any]) -> str:
    """Indented JSON with lists of numbers (views, histograms) on one line."""
    text = json.dumps(content, indent=2, sort_keys=True)
    return _NUMBER_LIST.sub(lambda match: "[" + re.sub(r",\s+", ", ", match.group(1)) + "]", text)


def _short(value: Any) -> str:
    try:
        text = json.dumps(value, default=str)
    except (ValueError, RecursionError):
        text = f"<a {type(value).__name__}>"
    return text if len(text) <= 80 else text[:77] + "..."
