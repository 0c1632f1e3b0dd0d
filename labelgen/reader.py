"""Trainer-side reader of a labelgen build: rows, depth labels and point maps, with pushdown.

Public: :class:`LabelSet` (``scenes``, ``rows``, ``decode_depth``, ``decode_lidar``, ``read_image``,
``point_map``, ``reference_pose``, ``frame_poses``, ``stats``), :class:`Row`, :class:`ReadStats`,
:class:`ReaderError`, :class:`SchemaVersionError`, ``SUPPORTED_SCHEMA_VERSIONS``, ``BLOB_COLUMNS``,
:func:`row_K`, :func:`row_T`.

``LabelSet(OUT)`` trusts nothing it has not checked: the manifest must exist and carry a supported
``schema_version``, every shard it lists must exist with the recorded size, and every shard's own
Parquet metadata (key ``labelgen``) must carry a supported ``schema_version`` (only footers are
read for this). Rows come back as :class:`Row` mappings keyed by the shard's column names; the
blob columns (``depth``, ``lidar_depth``, ``image``) are fetched from Parquet only when a row's
blob is accessed, one row group's column chunk at a time (cached), so listing or filtering rows
never reads label bytes.

Selection (``rows(scene=..., dataset=..., split=..., accepted_only=True, cameras=[...], ...)``) is
pushed down twice: the scene picks shard files from the manifest (other shards are not opened),
and every other predicate is checked against the row-group min/max/null statistics the writer
stores, so row groups that cannot match are not read at all; the rows of the surviving groups are
then filtered exactly. :attr:`LabelSet.stats` counts row groups and bytes actually read.

Geometry (docs/schema.md states the same): pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)``;
:meth:`LabelSet.point_map` unprojects every pixel at its centre ``(i + 0.5, j + 0.5)`` with the
row's ``K`` and distortion (``labelgen.geometry.unproject_depth``), the exact inverse of the
projection that made the labels. Frames: ``camera`` (OpenCV), ``ego`` (``T_ego_cam``), ``world``
(``T_world_ego`` at the camera timestamp) and ``reference``: the ego frame of the scene's first
frame, i.e. the frame pose (column ``frame_T_world_ego``, the keyframe/LiDAR ego pose) of the
smallest ``frame_index``. Shards without that pose (column absent or null, e.g. an adapter that does
not provide it) fall back to ``T_world_ego`` of the frame's first camera row in shard order.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from labelgen.errors import LabelgenError
from labelgen.geometry import inv_T, unproject_depth
from labelgen.manifests.codec import CodecError, decode_depth_png16
from labelgen.manifests.manifest import load_manifest
from labelgen.manifests.schema import COLUMNS, SCHEMA_VERSION
from labelgen.manifests.shards import META_KEY, file_sha256

__all__ = [
    "LabelSet",
    "Row",
    "ReadStats",
    "ReaderError",
    "SchemaVersionError",
    "SUPPORTED_SCHEMA_VERSIONS",
    "BLOB_COLUMNS",
    "row_K",
    "row_T",
]

SUPPORTED_SCHEMA_VERSIONS: tuple[int, ...] = (SCHEMA_VERSION,)
BLOB_COLUMNS: tuple[str, ...] = ("depth", "lidar_depth", "image")
POINT_FRAMES = ("camera", "ego", "world", "reference")
# Columns every reader feature relies on; a shard missing one is not a labelgen shard we can read.
_REQUIRED = ("scene", "frame_index", "camera", "image_path", "width", "height", "K", "T_ego_cam", "T_world_ego")
_SCHEMA_COLUMNS = frozenset(COLUMNS)
_FILTER_ALIASES = {"cameras": "camera", "scenes": "scene"}
_BLOB_CACHE_ENTRIES = 8  # (shard, row group, column) chunks kept; a clip touches a few groups


class ReaderError(LabelgenError, ValueError):
    """A build folder, shard or row cannot be read as asked; the message names the file and the fix."""


class SchemaVersionError(ReaderError):
    """A manifest or shard was written with a schema version this labelgen does not read."""


@dataclass
class ReadStats:
    """What a :class:`LabelSet` actually read (counts since creation or :meth:`reset`).

    ``row_groups_read``: row groups whose non-blob columns were read to select rows;
    ``row_groups_pruned``: row groups skipped from their statistics alone; ``blob_chunks_read``:
    (row group, blob column) chunks read; ``parquet_bytes``: compressed bytes of every column
    chunk read; ``image_file_bytes``: bytes of images read from the dataset root.
    """

    row_groups_read: int = 0
    row_groups_pruned: int = 0
    blob_chunks_read: int = 0
    parquet_bytes: int = 0
    image_file_bytes: int = 0

    def reset(self) -> None:
        self.row_groups_read = self.row_groups_pruned = self.blob_chunks_read = 0
        self.parquet_bytes = self.image_file_bytes = 0

    @property
    def total_bytes(self) -> int:
        return self.parquet_bytes + self.image_file_bytes


class Row(Mapping[str, Any]):
    """One shard row as a read-only mapping; blob columns are read from the shard on first access.

    ``row.shard`` is the shard path, ``row.row_group`` / ``row.index`` its position in the file.
    Non-blob values are plain Python (lists for ``K``, ``T_*``, ``reasons``...; ``None`` for null).
    """

    __slots__ = ("_values", "_owner", "_shard", "_group", "_pos", "_blobs")

    def __init__(self, values: dict[str, Any], owner: LabelSet, shard: int, group: int, pos: int) -> None:
        self._values = values
        self._owner = owner
        self._shard = shard
        self._group = group
        self._pos = pos
        self._blobs: dict[str, Any] = {}

    @property
    def shard(self) -> Path:
        return self._owner._shards[self._shard].path

    @property
    def row_group(self) -> int:
        return self._group

    @property
    def index(self) -> int:
        """Row number within the shard file."""
        return self._owner._shards[self._shard].group_offsets[self._group] + self._pos

    def __getitem__(self, key: str) -> Any:
        if key in self._values:
            return self._values[key]
        if key in self._owner._shards[self._shard].blob_columns:
            if key not in self._blobs:
                self._blobs[key] = self._owner._blob(self._shard, self._group, self._pos, key)
            return self._blobs[key]
        if key in _SCHEMA_COLUMNS:
            return None  # a nullable column added after this shard was written reads as null
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        yield from self._values
        yield from self._owner._shards[self._shard].blob_columns

    def __len__(self) -> int:
        return len(self._values) + len(self._owner._shards[self._shard].blob_columns)

    def loaded_blobs(self) -> list[str]:
        """Blob columns already fetched for this row (for tests and debugging)."""
        return list(self._blobs)

    def __repr__(self) -> str:
        v = self._values
        return f"Row(scene={v.get('scene')!r}, frame_index={v.get('frame_index')}, camera={v.get('camera')!r})"


def row_K(row: Mapping[str, Any]) -> np.ndarray:
    """The row's intrinsics as a (3, 3) float64 array (stored row-major as 9 numbers)."""
    return np.asarray(row["K"], dtype=np.float64).reshape(3, 3)


def row_T(row: Mapping[str, Any], column: str) -> np.ndarray:
    """A (4, 4) float64 transform column of the row (``T_ego_cam``, ``T_world_ego``, ``frame_T_world_ego``)."""
    value = row[column]
    if value is None:
        raise ReaderError(f"row {row!r}: column {column!r} is null")
    return np.asarray(value, dtype=np.float64).reshape(4, 4)


def _distortion(row: Mapping[str, Any]) -> np.ndarray | None:
    d = row.get("distortion")
    return None if d is None or len(d) == 0 else np.asarray(d, dtype=np.float64)


@dataclass
class _Shard:
    path: Path
    rel: str
    meta: dict[str, Any]
    scene: str
    names: list[str]
    blob_columns: tuple[str, ...]
    meta_columns: list[str]
    group_offsets: list[int]


class LabelSet:
    """A finished labelgen build (``OUT`` with ``manifest.json`` and ``shards/``), read-only.

    Args:
        out: the build folder.
        image_root: where the dataset images live, overriding the ``root`` recorded in the shards
            (e.g. the dataset mounted at another path on a training cluster); unused for rows
            whose images were embedded (``labelgen build --embed-images``).
        verify: also check every shard's sha256 against the manifest (reads every shard fully).

    Raises :class:`ReaderError` (or :class:`SchemaVersionError`) naming the file and the fix.
    A LabelSet is picklable (open files are not carried), so it can go to DataLoader workers.
    """

    def __init__(self, out: str | Path, image_root: str | Path | None = None, verify: bool = False) -> None:
        self.out = Path(out)
        self.image_root = None if image_root is None else Path(image_root)
        try:
            self.manifest = load_manifest(self.out)
        except FileNotFoundError as exc:
            raise ReaderError(str(exc)) from None
        except ValueError as exc:
            raise ReaderError(f"{self.out / 'manifest.json'}: not valid JSON ({exc}); rebuild the manifest") from None
        version = self.manifest.get("schema_version")
        if version not in SUPPORTED_SCHEMA_VERSIONS:
            raise SchemaVersionError(
                f"{self.out / 'manifest.json'}: schema_version {version!r}, but this labelgen reads "
                f"{_versions()}; install the labelgen version that wrote the build or rebuild the labels"
            )
        self.stats = ReadStats()
        self._shards: list[_Shard] = []
        self._by_scene: dict[str, int] = {}
        for entry in self.manifest.get("shards", []):
            shard = self._open_shard(entry, verify)
            if shard.scene in self._by_scene:
                raise ReaderError(
                    f"{self.out / 'manifest.json'}: scene {shard.scene!r} appears in two shards "
                    f"({self._shards[self._by_scene[shard.scene]].rel}, {shard.rel}); rebuild the manifest"
                )
            self._by_scene[shard.scene] = len(self._shards)
            self._shards.append(shard)
        self._files: dict[int, pq.ParquetFile] = {}
        self._blob_cache: OrderedDict[tuple[int, int, str], pa.Array] = OrderedDict()
        self._scene_tables: dict[str, pa.Table] = {}
        self._frame_poses: dict[str, dict[int, np.ndarray]] = {}

    # -- opening and checking ---------------------------------------------------------------
    def _open_shard(self, entry: dict[str, Any], verify: bool) -> _Shard:
        rel = entry.get("path")
        if not isinstance(rel, str):
            raise ReaderError(f"{self.out / 'manifest.json'}: a shard entry has no 'path'; rebuild the manifest")
        path = self.out / rel
        if not path.is_file():
            raise ReaderError(
                f"{path}: listed in {self.out / 'manifest.json'} but missing; re-run `labelgen build` on this "
                f"folder (it resumes and rewrites the manifest)"
            )
        size = path.stat().st_size
        if entry.get("bytes") is not None and int(entry["bytes"]) != size:
            raise ReaderError(
                f"{path}: {size} bytes but the manifest records {entry['bytes']}; the shard changed after the "
                f"manifest was written (re-run `labelgen build` to rewrite it)"
            )
        if verify and entry.get("sha256") and file_sha256(path) != entry["sha256"]:
            raise ReaderError(f"{path}: sha256 differs from the manifest; the shard is corrupt, rebuild its scene")
        try:
            pf = pq.ParquetFile(path)
        except (OSError, pa.ArrowException) as exc:
            raise ReaderError(f"{path}: not a readable Parquet file ({exc}); rebuild its scene") from None
        import json

        raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
        if raw is None:
            raise ReaderError(f"{path}: no 'labelgen' key in the Parquet metadata; not a labelgen shard")
        try:
            meta = json.loads(raw)
        except ValueError:
            raise ReaderError(f"{path}: the 'labelgen' Parquet metadata is not JSON; not a labelgen shard") from None
        version = meta.get("schema_version")
        if version not in SUPPORTED_SCHEMA_VERSIONS:
            raise SchemaVersionError(
                f"{path}: shard schema_version {version!r}, but this labelgen reads {_versions()}; install the "
                f"labelgen version that wrote it or rebuild the labels with this one"
            )
        names = pf.schema_arrow.names
        missing = [c for c in _REQUIRED if c not in names]
        if missing:
            raise ReaderError(f"{path}: missing columns {missing}; not a labelgen shard of schema {version}")
        blobs = tuple(c for c in BLOB_COLUMNS if c in names)
        md = pf.metadata
        offsets, acc = [], 0
        for g in range(md.num_row_groups):
            offsets.append(acc)
            acc += md.row_group(g).num_rows
        scenes = entry.get("scenes") or [meta.get("scene")]
        return _Shard(
            path=path,
            rel=rel,
            meta=meta,
            scene=str(meta.get("scene", scenes[0])),
            names=names,
            blob_columns=blobs,
            meta_columns=[c for c in names if c not in blobs],
            group_offsets=offsets,
        )

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_files"] = {}
        state["_blob_cache"] = OrderedDict()
        return state

    def _file(self, shard: int) -> pq.ParquetFile:
        pf = self._files.get(shard)
        if pf is None:
            pf = self._files[shard] = pq.ParquetFile(self._shards[shard].path)
        return pf

    # -- listing ------------------------------------------------------------------------------
    def scenes(self) -> list[str]:
        """Scene ids of the build, in manifest order."""
        return [s.scene for s in self._shards]

    def shard_meta(self, scene: str) -> dict[str, Any]:
        """The ``labelgen`` Parquet metadata of a scene's shard (config, model, dataset root...)."""
        return self._shards[self._shard_of(scene)].meta

    def _shard_of(self, scene: str) -> int:
        try:
            return self._by_scene[scene]
        except KeyError:
            raise ReaderError(
                f"{self.out}: no scene {scene!r} in the build ({len(self._by_scene)} scenes, e.g. "
                f"{', '.join(list(self._by_scene)[:3])})"
            ) from None

    def __len__(self) -> int:
        return int(sum(int(e.get("rows", 0)) for e in self.manifest.get("shards", [])))

    # -- selection --------------------------------------------------------------------------
    def rows(self, scene: str | Iterable[str] | None = None, **filters: Any) -> Iterator[Row]:
        """Rows matching every predicate, in manifest then file order; blobs are not read.

        Predicates: ``accepted_only=True`` (accepted rows only), ``cameras=[...]`` (or ``camera=``),
        and ``column=value`` for any scalar column (``dataset``, ``split``, ``frame_index``,
        ``accepted``...): a list/tuple/set means "one of", ``None`` means null. Row groups whose
        statistics exclude a predicate are skipped without reading them.
        """
        preds = self._predicates(filters)
        if scene is None:
            shard_ids = list(range(len(self._shards)))
        else:
            wanted = [scene] if isinstance(scene, str) else list(scene)
            shard_ids = [self._shard_of(s) for s in wanted]
        for sid in shard_ids:
            yield from self._shard_rows(sid, preds)

    def _predicates(self, filters: dict[str, Any]) -> list[tuple[str, set[Any] | None]]:
        preds: list[tuple[str, set[Any] | None]] = []
        if filters.pop("accepted_only", False):
            preds.append(("accepted", {True}))
        for key, value in filters.items():
            column = _FILTER_ALIASES.get(key, key)
            if column in BLOB_COLUMNS or column not in self._filterable():
                raise ReaderError(
                    f"rows(): cannot filter on {key!r}; filterable columns: {', '.join(sorted(self._filterable()))} "
                    f"(plus accepted_only=True and cameras=[...])"
                )
            if value is None:
                preds.append((column, None))
            elif isinstance(value, (list, tuple, set, frozenset)):
                preds.append((column, set(value)))
            else:
                preds.append((column, {value}))
        return preds

    def _filterable(self) -> set[str]:
        if not self._shards:
            return set()
        pf = self._file(0)
        return {f.name for f in pf.schema_arrow if not pa.types.is_nested(f.type) and f.name not in BLOB_COLUMNS}

    def _shard_rows(self, sid: int, preds: list[tuple[str, set[Any] | None]]) -> Iterator[Row]:
        shard = self._shards[sid]
        pf = self._file(sid)
        md = pf.metadata
        groups = [g for g in range(md.num_row_groups) if _group_may_match(md, shard.names, g, preds)]
        self.stats.row_groups_pruned += md.num_row_groups - len(groups)
        for g in groups:
            table = pf.read_row_group(g, columns=shard.meta_columns)
            self.stats.row_groups_read += 1
            self.stats.parquet_bytes += _chunk_bytes(md, shard.names, g, shard.meta_columns)
            mask = _row_mask(table, preds)
            if mask is not None:
                positions = np.flatnonzero(mask)
            else:
                positions = np.arange(table.num_rows)
            if len(positions) == 0:
                continue
            columns = {name: table.column(name).to_pylist() for name in table.column_names}
            for pos in positions.tolist():
                yield Row({name: columns[name][pos] for name in columns}, self, sid, g, pos)

    def _blob(self, sid: int, group: int, pos: int, column: str) -> Any:
        key = (sid, group, column)
        arr = self._blob_cache.get(key)
        if arr is None:
            shard = self._shards[sid]
            pf = self._file(sid)
            arr = pf.read_row_group(group, columns=[column]).column(column).combine_chunks()
            self.stats.blob_chunks_read += 1
            self.stats.parquet_bytes += _chunk_bytes(pf.metadata, shard.names, group, [column])
            self._blob_cache[key] = arr
            while len(self._blob_cache) > _BLOB_CACHE_ENTRIES:
                self._blob_cache.popitem(last=False)
        else:
            self._blob_cache.move_to_end(key)
        return arr[pos].as_py()

    # -- decoding -----------------------------------------------------------------------------
    def decode_depth(self, row: Mapping[str, Any]) -> np.ndarray:
        """The dense label of ``row``: (H, W) float32 metres, 0 = none.

        Raises :class:`ReaderError` for a row without one (an ``error`` row or a degenerate
        alignment); use :meth:`decode_lidar` there, as DVGT falls back to LiDAR.
        """
        return self._decode(row, "depth")

    def decode_lidar(self, row: Mapping[str, Any]) -> np.ndarray:
        """The projected sparse LiDAR depth of ``row``: (H, W) float32 metres, 0 = none."""
        return self._decode(row, "lidar_depth")

    def _decode(self, row: Mapping[str, Any], column: str) -> np.ndarray:
        blob = row[column]
        where = f"{getattr(row, 'shard', self.out)}: scene {row['scene']} frame {row['frame_index']} {row['camera']}"
        if blob is None:
            why = f"the row has error {row.get('error')!r}" if row.get("error") else "the alignment was degenerate"
            raise ReaderError(f"{where} has no {column!r} ({why}); select accepted rows or fall back to lidar_depth")
        try:
            depth = decode_depth_png16(blob)
        except CodecError as exc:
            raise ReaderError(f"{where}: {column} does not decode ({exc}); rebuild the scene") from None
        if depth.shape != (row["height"], row["width"]):
            raise ReaderError(
                f"{where}: {column} is {depth.shape[::-1]} but the row says {row['width']}x{row['height']}"
            )
        return depth

    def read_image(self, row: Mapping[str, Any]) -> np.ndarray:
        """The row's camera image, (H, W, 3) uint8 RGB: the embedded bytes, else the dataset file."""
        data = row["image"] if "image" in self._shard_blob_columns(row) else None
        source = "embedded image"
        if data is None:
            path = self.image_path(row)
            try:
                data = path.read_bytes()
            except OSError as exc:
                raise ReaderError(
                    f"{path}: cannot read the image of scene {row['scene']} frame {row['frame_index']} "
                    f"({exc.strerror}); pass image_root= to LabelSet/Clips where the dataset lives, or build with "
                    f"--embed-images"
                ) from None
            self.stats.image_file_bytes += len(data)
            source = str(path)
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if arr is None:
            raise ReaderError(f"{source} ({row['image_path']}): image does not decode as JPEG/PNG")
        return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)

    def image_path(self, row: Mapping[str, Any]) -> Path:
        """Where the row's image file lives: ``image_root`` (or the shard's recorded ``root``) / image_path."""
        from labelgen.adapters import DatasetError, resolve_inside

        root = self.image_root
        if root is None:
            recorded = self.shard_meta(row["scene"]).get("root")
            if not recorded:
                raise ReaderError(
                    f"scene {row['scene']}: the shard records no dataset root; pass image_root= to LabelSet/Clips"
                )
            root = Path(recorded)
            if not root.is_absolute():
                root = (self.out / root) if (self.out / root).exists() else root
        try:
            return resolve_inside(root, row["image_path"], "image")
        except DatasetError as exc:
            raise ReaderError(str(exc)) from None

    def _shard_blob_columns(self, row: Mapping[str, Any]) -> tuple[str, ...]:
        if isinstance(row, Row):
            return self._shards[row._shard].blob_columns
        return tuple(c for c in BLOB_COLUMNS if c in row)

    # -- geometry -----------------------------------------------------------------------------
    def scene_table(self, scene: str) -> pa.Table:
        """All non-blob columns of a scene's shard as an Arrow table (cached; reads no blobs)."""
        table = self._scene_tables.get(scene)
        if table is None:
            sid = self._shard_of(scene)
            shard = self._shards[sid]
            pf = self._file(sid)
            table = pf.read(columns=shard.meta_columns)
            md = pf.metadata
            for g in range(md.num_row_groups):
                self.stats.parquet_bytes += _chunk_bytes(md, shard.names, g, shard.meta_columns)
            self.stats.row_groups_read += md.num_row_groups
            self._scene_tables[scene] = table
        return table

    def frame_poses(self, scene: str) -> dict[int, np.ndarray]:
        """``frame_index -> T_world_frame`` (4, 4) float64: each frame's ego pose.

        The frame pose is the ``frame_T_world_ego`` column (the keyframe/LiDAR ego pose) where it is
        set, else ``T_world_ego`` of the frame's first camera row in shard order.
        """
        poses = self._frame_poses.get(scene)
        if poses is None:
            table = self.scene_table(scene)
            frames = table.column("frame_index").to_numpy()
            cam_poses = table.column("T_world_ego").to_pylist()
            key_poses = (
                table.column("frame_T_world_ego").to_pylist()
                if "frame_T_world_ego" in table.column_names
                else [None] * len(frames)
            )
            keyframe: dict[int, Any] = {}
            first_camera: dict[int, Any] = {}
            for f, key_pose, cam_pose in zip(frames.tolist(), key_poses, cam_poses):
                if key_pose is not None and f not in keyframe:
                    keyframe[f] = key_pose
                if f not in first_camera:
                    first_camera[f] = cam_pose
            poses = {
                f: np.asarray(keyframe.get(f, first_camera[f]), dtype=np.float64).reshape(4, 4)
                for f in sorted(first_camera)
            }
            self._frame_poses[scene] = poses
        return poses

    def reference_pose(self, scene: str) -> np.ndarray:
        """``T_world_reference`` (4, 4) float64: the frame pose of the scene's first frame."""
        poses = self.frame_poses(scene)
        if not poses:
            raise ReaderError(f"scene {scene!r} has no rows; it has no reference frame")
        return poses[min(poses)]

    def T_frame_cam(self, row: Mapping[str, Any], frame: str = "reference") -> np.ndarray:
        """(4, 4) float64 transform taking the row's camera-frame points into ``frame``."""
        if frame not in POINT_FRAMES:
            raise ReaderError(f"point frame {frame!r} is not one of {', '.join(POINT_FRAMES)}")
        if frame == "camera":
            return np.eye(4)
        T_ego_cam = row_T(row, "T_ego_cam")
        if frame == "ego":
            return T_ego_cam
        T_world_cam = row_T(row, "T_world_ego") @ T_ego_cam
        if frame == "world":
            return T_world_cam
        return inv_T(self.reference_pose(row["scene"])) @ T_world_cam

    def point_map(
        self, row: Mapping[str, Any], frame: str = "camera", source: str = "depth", depth: np.ndarray | None = None
    ) -> np.ndarray:
        """(H, W, 3) float64 points of every pixel of the row's label in ``frame``; NaN where no depth.

        ``source`` is ``"depth"`` (the dense label) or ``"lidar_depth"``; ``depth`` overrides both
        (an (H, W) z-depth of this camera). Pixel centres and the row's distortion are used, so
        projecting the camera-frame points with ``K`` lands exactly on the pixel centres.
        """
        if depth is None:
            if source not in ("depth", "lidar_depth"):
                raise ReaderError(f"point_map source must be 'depth' or 'lidar_depth', not {source!r}")
            depth = self._decode(row, source)
        T = self.T_frame_cam(row, frame)
        pts = unproject_depth(depth, row_K(row), _distortion(row))
        if frame != "camera":
            # cv2.transform: one C pass over (N, 3) float64; numpy's thin matmul is several times slower.
            pts = cv2.transform(pts.reshape(-1, 1, 3), np.ascontiguousarray(T[:3, :4])).reshape(pts.shape)
        pts[~(depth > 0)] = np.nan
        return pts


def _versions() -> str:
    return ", ".join(str(v) for v in SUPPORTED_SCHEMA_VERSIONS)


def _chunk_bytes(md: pq.FileMetaData, names: list[str], group: int, columns: Iterable[str]) -> int:
    rg = md.row_group(group)
    return int(sum(rg.column(names.index(c)).total_compressed_size for c in columns))


def _group_may_match(md: pq.FileMetaData, names: list[str], group: int, preds: list[tuple[str, set | None]]) -> bool:
    """False when the row group's statistics prove that some predicate matches none of its rows."""
    rg = md.row_group(group)
    for column, allowed in preds:
        stats = rg.column(names.index(column)).statistics
        if stats is None:
            continue
        if allowed is None:
            if stats.has_null_count and stats.null_count == 0:
                return False
            continue
        if stats.has_null_count and stats.null_count == rg.num_rows:
            return False
        if not stats.has_min_max:
            continue
        lo, hi = stats.min, stats.max
        if not any(_within(v, lo, hi) for v in allowed):
            return False
    return True


def _within(value: Any, lo: Any, hi: Any) -> bool:
    try:
        if isinstance(value, float) and math.isnan(value):
            return True
        return bool(lo <= value <= hi)
    except TypeError:  # value of another type than the column (e.g. str for an int column): keep the group
        return True


def _row_mask(table: pa.Table, preds: list[tuple[str, set | None]]) -> np.ndarray | None:
    mask = None
    for column, allowed in preds:
        col = table.column(column)
        if allowed is None:
            m = pc.is_null(col)
        else:
            try:
                values = pa.array(sorted(allowed, key=repr), type=col.type)
            except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError):
                raise ReaderError(
                    f"rows(): {column}={sorted(allowed, key=repr)!r} does not match the column type {col.type}"
                ) from None
            m = pc.fill_null(pc.is_in(col, value_set=values), False)
        arr = m.to_numpy(zero_copy_only=False)
        mask = arr if mask is None else mask & arr
    return mask
