"""Trainer-side reader of a labelgen build: rows, depth labels and point maps, with pushdown.

Public: :class:`LabelSet` (``scenes``, ``rows``, ``decode_depth``, ``decode_lidar``, ``read_image``,
``point_map``, ``reference_pose``, ``frame_poses``, ``scene_table``, ``scene_columns``, ``stats``), :class:`Row`,
:class:`ReadStats`, :class:`ReaderError`, :class:`ManifestError`, :class:`IntegrityError`,
:class:`SchemaVersionError`, ``SUPPORTED_SCHEMA_VERSIONS``, ``BLOB_COLUMNS``, :func:`row_K`, :func:`row_T`,
:func:`geometry_finite`, :func:`manifest_problems`, :func:`frame_poses_of`.

A build (schema version 2) keeps, per scene, a **label shard** ``OUT/shards/<name>.parquet``
(identity, geometry, depth blobs, alignment, metrics, error) and a small **verdict table**
``OUT/verdicts/<name>.parquet`` (``accepted``, ``reasons``, ``patterns`` keyed by
``(scene, frame_index, camera)``). A :class:`LabelSet` joins them: every row carries the label
columns of its shard plus the *current* verdict columns, so re-judging a build (new thresholds,
``labelgen build --refilter``) changes what ``accepted_only=True`` selects without touching a shard.

``LabelSet(OUT)`` trusts nothing it has not checked. By default it checks what is cheap (no file
is hashed, no data page read; stat calls, one listing of ``OUT/records`` and the shard footers):

* the manifest carries a supported ``schema_version`` and is consistent with itself
  (:func:`manifest_problems`: well-formed entries at their scene's file name, never a path outside
  ``OUT/shards`` / ``OUT/verdicts``; no scene listed twice; totals, patterns and rules equal the
  sums over the entries; hashes of some entry);
* its scenes are exactly those with a record in ``OUT/records`` (an entry dropped from the
  manifest, or a build still running, is refused);
* every shard and verdict table of the scenes opened exists with the listed size, and every
  shard's footer (key ``labelgen``) carries a supported ``schema_version``, its scene and the listed
  row count.

``verify=True`` (also ``Clips(verify=True)``) adds the expensive part: the sha256 of every shard
and verdict table opened, the manifest entries against the scenes' records, the label and verdict
hashes and the thresholds in the footers against the manifest, and the counts of every verdict
table against its entry. Every refusal is one line naming the file and the fix
(:class:`ManifestError`, :class:`IntegrityError`, :class:`SchemaVersionError`); a folder of an
older schema version is refused naming ``labelgen upgrade OUT``. ``labelgen verify OUT`` checks
everything (every blob decoded, all scenes) and lists every problem instead of the first.
Rows come back as :class:`Row` mappings; the blob columns
(``depth``, ``lidar_depth``, ``image``) are fetched from Parquet only when a row's blob is accessed,
one row group's column chunk at a time (cached), so listing or filtering rows never reads label
bytes. A scene's verdict table (a few kilobytes) is read once, when the scene's rows are first
needed, and aligned with its shard's rows on the key (cached).

Selection (``rows(scene=..., dataset=..., split=..., accepted_only=True, cameras=[...], ...)``, and
ranges and expressions: ``rows(where="abs_rel < 0.1 and camera == 'CAM_FRONT'")`` or
``rows(where=pc.field("abs_rel") < 0.1)``; the string form is :mod:`labelgen.rowfilter`'s small
language, never ``eval``) is pushed down three times: the scene picks shard files from the manifest
(other shards are not opened), label predicates (equality, ranges, ``in``, ``and``/``or``/``not``)
are checked against the row-group min/max/null statistics the writer stores, and verdict predicates
(``accepted``) against the scene's verdicts aligned to the row groups, so row groups that cannot
match are not read at all; the rows of the surviving groups are then filtered exactly. A keyword
that names no column, or a float equality (``abs_rel=0.1``, which matches only bit-identical values),
is an error naming the fix. :attr:`LabelSet.stats` counts row groups and bytes actually read.

Geometry (docs/schema.md states the same): pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)``;
:meth:`LabelSet.point_map` unprojects every pixel at its centre ``(i + 0.5, j + 0.5)`` with the
row's ``K`` and distortion (``labelgen.geometry.unproject_depth``), the exact inverse of the
projection that made the labels. Labels are stored at ``label_width x label_height`` with intrinsics
``K_label`` (``[output] label_long_side``, :mod:`labelgen.resample`; null columns: the image's own
``width``, ``height``, ``K``): :meth:`LabelSet.decode_depth` / :meth:`LabelSet.decode_lidar` return
that size and :meth:`LabelSet.point_map` unprojects with ``K_label`` (:func:`row_label_size`,
:func:`row_K_label`). ``decode_lidar(row, sparse=True)`` gives the LiDAR pixels themselves
(a :class:`~labelgen.geometry.SparseDepth`: ``rows``, ``cols``, ``depth``) without a dense image. Frames: ``camera`` (OpenCV), ``ego`` (``T_ego_cam``), ``world``
(``T_world_ego`` at the camera timestamp) and ``reference``: the ego frame of the scene's first
frame, i.e. the frame pose (column ``frame_T_world_ego``, the keyframe/LiDAR ego pose) of the
smallest ``frame_index``. Shards without that pose (column absent or null, e.g. an adapter that does
not provide it) fall back to ``T_world_ego`` of the frame's first camera row in shard order.
"""

from __future__ import annotations

import json
import stat
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from labelgen import rowfilter, storage
from labelgen.errors import LabelgenError
from labelgen.geometry import SparseDepth, inv_T, unproject_depth
from labelgen.manifests.codec import CodecError, CodecUnavailableError, decode_depth
from labelgen.manifests.manifest import MANIFEST_NAME, load_manifest
from labelgen.manifests.schema import (
    BLOB_COLUMNS,
    COLUMNS,
    KEY,
    READABLE_SCHEMA_VERSIONS,
    REQUIRED_COLUMNS,
    VERDICT_FIELDS,
    shard_schema,
    verdict_schema,
)
from labelgen.manifests.shards import META_KEY, file_sha256, shard_name
from labelgen.manifests.sparse_codec import decode_sparse, is_sparse_blob
from labelgen.manifests.store import RECORDS_DIR, FolderSchemaError, check_schema, verdict_summary
from labelgen.text import plural

__all__ = [
    "LabelSet",
    "Row",
    "ReadStats",
    "ReaderError",
    "ManifestError",
    "IntegrityError",
    "SchemaVersionError",
    "SUPPORTED_SCHEMA_VERSIONS",
    "BLOB_COLUMNS",
    "row_K",
    "row_T",
    "row_label_size",
    "row_K_label",
    "frame_poses_of",
    "geometry_finite",
    "manifest_problems",
]

SUPPORTED_SCHEMA_VERSIONS: tuple[int, ...] = READABLE_SCHEMA_VERSIONS
POINT_FRAMES = ("camera", "ego", "world", "reference")
_SCHEMA_COLUMNS = frozenset(COLUMNS)
_VERDICT_TYPES = {f.name: f.type for f in verdict_schema()}
_VERDICT_SET = frozenset(VERDICT_FIELDS)
# Every column a filter may name, with its type in the current schema (older shards lack some
# nullable columns: they read as null).
_COLUMN_TYPES: dict[str, pa.DataType] = {
    **{f.name: f.type for f in shard_schema()},
    **{f.name: f.type for f in verdict_schema() if f.name in VERDICT_FIELDS},
}
_FILTER_ALIASES = {"cameras": "camera", "scenes": "scene"}
_BLOB_CACHE_ENTRIES = 8  # (shard, row group, column) chunks kept; a clip touches a few groups


class ReaderError(LabelgenError, ValueError):
    """A build folder, shard or row cannot be read as asked; the message names the file and the fix."""


class ManifestError(ReaderError):
    """``manifest.json`` contradicts itself or ``OUT/records``: a malformed or duplicated entry, a
    path outside ``OUT/shards`` / ``OUT/verdicts``, totals, patterns or rules that are not the sums
    over the entries, a scene dropped from the entries. The message names the field and the fix
    (usually ``labelgen manifest OUT``, which rewrites it from the records)."""


class IntegrityError(ReaderError):
    """A listed file is not what the manifest says: missing, another size, another row count or
    scene, another sha256 or hashes in its metadata (``verify=True``). The message names the file
    and how to rebuild it."""


class SchemaVersionError(ReaderError, FolderSchemaError):
    """A manifest, shard or verdict table was written with a schema version this labelgen does not
    read; the message names the file and ``labelgen upgrade OUT`` (older versions) or says to
    upgrade labelgen (newer ones)."""


@dataclass
class ReadStats:
    """What a :class:`LabelSet` actually read (counts since creation or :meth:`reset`).

    ``row_groups_read``: row groups whose non-blob columns were read to select rows;
    ``row_groups_pruned``: row groups skipped from their statistics (or the scene's verdicts)
    alone; ``blob_chunks_read``: (row group, blob column) chunks read; ``verdict_tables_read``:
    scenes whose verdict table was read (once per scene, then cached); ``parquet_bytes``:
    compressed bytes of every column chunk read (shards and verdict tables);
    ``image_file_bytes``: bytes of images read from the dataset root.
    """

    row_groups_read: int = 0
    row_groups_pruned: int = 0
    blob_chunks_read: int = 0
    verdict_tables_read: int = 0
    parquet_bytes: int = 0
    image_file_bytes: int = 0

    def reset(self) -> None:
        self.row_groups_read = self.row_groups_pruned = self.blob_chunks_read = 0
        self.verdict_tables_read = 0
        self.parquet_bytes = self.image_file_bytes = 0

    @property
    def total_bytes(self) -> int:
        return self.parquet_bytes + self.image_file_bytes


class Row(Mapping[str, Any]):
    """One image's row as a read-only mapping: the label columns of its shard plus its current
    verdict (``accepted``, ``reasons``, ``patterns``); blob columns are read from the shard on
    first access.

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


def row_label_size(row: Mapping[str, Any]) -> tuple[int, int]:
    """``(width, height)`` of the row's stored ``depth`` / ``lidar_depth``: ``label_width`` x
    ``label_height``, or the image's size where those are null (full-resolution labels)."""
    width, height = row.get("label_width"), row.get("label_height")
    if width is None or height is None:
        return int(row["width"]), int(row["height"])
    return int(width), int(height)


def row_K_label(row: Mapping[str, Any]) -> np.ndarray:
    """(3, 3) float64 intrinsics of the row's stored labels: ``K_label``, else ``K``."""
    K = row.get("K_label")
    return row_K(row) if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)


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
    group_rows: list[int]
    rows: int
    verdict_path: Path
    verdict_rel: str
    entry: dict[str, Any]
    verdict_entry: dict[str, Any]


@dataclass
class _Verdicts:
    """A scene's verdict columns, aligned with its shard's rows (index = row number in the file)."""

    columns: dict[str, list[Any]]
    meta: dict[str, Any]

    def table(self) -> pa.Table:
        return pa.table({k: pa.array(v, type=_VERDICT_TYPES[k]) for k, v in self.columns.items()})


class LabelSet:
    """A finished labelgen build (``OUT`` with ``manifest.json``, ``shards/`` and ``verdicts/``), read-only.

    Args:
        out: the build folder.
        image_root: where the dataset images live, overriding the ``root`` recorded in the shards
            (e.g. the dataset mounted at another path on a training cluster); unused for rows
            whose images were embedded (``labelgen build --embed-images``).
        verify: also check the sha256 of every shard and verdict table opened, their records, the
            hashes and thresholds in their footers and the verdict counts (reads every file fully;
            the default checks read only footers and stat the files).
        scenes: open only these scenes (their shards and verdict tables); others are not touched.

    Raises :class:`ReaderError` (:class:`ManifestError`, :class:`IntegrityError`,
    :class:`SchemaVersionError`) naming the file and the fix. Rows with non-finite geometry give no
    points (:func:`geometry_finite`).
    A LabelSet is picklable (open files are not carried), so it can go to DataLoader workers.
    """

    def __init__(
        self,
        out: str | Path,
        image_root: str | Path | None = None,
        verify: bool = False,
        scenes: Iterable[str] | None = None,
    ) -> None:
        self.out = storage.location(out)  # a folder, or an s3:// URI (docs/storage.md)
        self.image_root = None if image_root is None else storage.location(image_root)
        manifest_path = storage.join(self.out, MANIFEST_NAME)
        try:
            self.manifest = load_manifest(self.out)
        except FileNotFoundError as exc:
            reason = storage.missing_reason(self.out) if storage.is_uri(self.out) else None
            raise ReaderError(f"{manifest_path}: no manifest; {reason}" if reason else str(exc)) from None
        except ValueError as exc:
            raise ReaderError(f"{manifest_path}: not valid JSON ({exc}); rebuild the manifest") from None
        try:
            check_schema(self.manifest, manifest_path, out=self.out)
        except FolderSchemaError as exc:
            raise SchemaVersionError(str(exc)) from None
        self.stats = ReadStats()
        self.verified = bool(verify)
        # 1. The manifest against itself (no file is opened): entries, paths, duplicates, sums.
        problems = manifest_problems(self.manifest, self.out)
        if problems:
            more = (
                f" (and {len(problems) - 1} more; `labelgen verify {self.out}` lists them)" if len(problems) > 1 else ""
            )
            raise ManifestError(f"{manifest_path}: {problems[0]}{more}")
        entries: list[dict[str, Any]] = self.manifest["shards"]
        verdict_entries = {e["scene"]: e for e in self.manifest["verdicts"]}
        wanted = None if scenes is None else list(dict.fromkeys([scenes] if isinstance(scenes, str) else scenes))
        if wanted is not None:
            known = [e["scenes"][0] for e in entries]
            unknown = [s for s in wanted if s not in set(known)]
            if unknown:
                raise ReaderError(
                    f"{self.out}: no scene {', '.join(map(repr, unknown))} in the build ({len(known)} scenes, e.g. "
                    f"{', '.join(map(str, known[:3]))})"
                )
        # 2. Every file of the scenes opened: present with its listed size (a stat), the shard's
        #    footer (schema version, kind, scene, row count); with verify, every byte (sha256).
        self._shards: list[_Shard] = []
        self._by_scene: dict[str, int] = {}
        for entry in entries:
            if wanted is not None and entry["scenes"][0] not in wanted:
                continue
            shard = self._open_shard(entry, verdict_entries, verify)
            self._by_scene[shard.scene] = len(self._shards)
            self._shards.append(shard)
        # 3. The manifest against OUT/records (one directory listing): no scene dropped or added.
        self._check_records()
        self._files: dict[int, pq.ParquetFile] = {}
        self._blob_cache: OrderedDict[tuple[int, int, str], pa.Array] = OrderedDict()
        self._verdicts: dict[int, _Verdicts] = {}
        self._scene_tables: dict[str, pa.Table] = {}
        self._frame_poses: dict[str, dict[int, np.ndarray]] = {}
        if verify:
            for sid in range(len(self._shards)):
                self._verify_scene(sid)

    # -- opening and checking ---------------------------------------------------------------
    def _check_file(self, path: Path | str, entry: dict[str, Any], what: str, verify: bool) -> None:
        """A listed file: present with the listed size (one stat); with ``verify``, its sha256."""
        size = _file_size(path)
        if size is None:
            raise IntegrityError(
                f"{path}: listed in {storage.join(self.out, MANIFEST_NAME)} but missing; re-run `labelgen build` on "
                f"this folder (it resumes and rewrites the manifest)"
            )
        if size != entry["bytes"]:
            raise IntegrityError(
                f"{path}: {size} bytes but the manifest records {entry['bytes']}; the {what} changed after the "
                f"manifest was written (re-run `labelgen build` to rebuild its scene and rewrite the manifest)"
            )
        if verify and file_sha256(path) != entry["sha256"]:
            raise IntegrityError(
                f"{path}: sha256 differs from the manifest's (same size: bytes changed in place); the {what} is "
                f"corrupt: delete it and re-run `labelgen build` to rebuild its scene"
            )

    def _open_shard(self, entry: dict[str, Any], verdicts: dict[str, dict[str, Any]], verify: bool) -> _Shard:
        rel = entry["path"]
        scene = entry["scenes"][0]
        path = storage.join(self.out, rel)
        self._check_file(path, entry, "shard", verify)
        try:
            pf = _parquet_file(path)
        except (OSError, pa.ArrowException) as exc:
            raise IntegrityError(
                f"{path}: not a readable Parquet file ({exc}); delete it and re-run `labelgen build`"
            ) from None
        meta = _labelgen_meta(pf, path)
        try:
            check_schema(meta, path)
        except FolderSchemaError as exc:
            raise SchemaVersionError(str(exc)) from None
        rebuild = f"delete it and re-run `labelgen build` to rebuild scene {scene!r}"
        if meta.get("kind", "labels") != "labels" or meta.get("scene", scene) != scene:
            raise IntegrityError(
                f"{path}: not the label shard of scene {scene!r} (metadata kind {meta.get('kind')!r}, scene "
                f"{meta.get('scene')!r}); {rebuild}"
            )
        names = pf.schema_arrow.names
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise ReaderError(
                f"{path}: missing columns {missing}; not a labelgen shard of schema {meta.get('schema_version')}"
            )
        blobs = tuple(c for c in BLOB_COLUMNS if c in names)
        md = pf.metadata
        offsets, sizes, acc = [], [], 0
        for g in range(md.num_row_groups):
            offsets.append(acc)
            n = md.row_group(g).num_rows
            sizes.append(n)
            acc += n
        if acc != md.num_rows or acc != entry["rows"]:
            raise IntegrityError(
                f"{path}: {md.num_rows} rows but the manifest records {entry['rows']}; the manifest does not describe "
                f"this file: rewrite it with `labelgen manifest {self.out}` (if the shard itself changed, {rebuild})"
            )
        ventry = verdicts[scene]
        vpath = storage.join(self.out, ventry["path"])
        self._check_file(vpath, ventry, "verdict table", verify)
        return _Shard(
            path=path,
            rel=rel,
            meta=meta,
            scene=scene,
            names=names,
            blob_columns=blobs,
            meta_columns=[c for c in names if c not in blobs],
            group_offsets=offsets,
            group_rows=sizes,
            rows=acc,
            verdict_path=vpath,
            verdict_rel=ventry["path"],
            entry=entry,
            verdict_entry=ventry,
        )

    def _check_records(self) -> None:
        """The scenes of the manifest (built and failed) are exactly those with a record in
        ``OUT/records``: one directory listing, no record is read."""
        manifest_path = storage.join(self.out, MANIFEST_NAME)
        folder = storage.join(self.out, RECORDS_DIR)
        listing = storage.list_names(folder, ".json", hidden=True)
        if not listing and not storage.is_dir(folder):
            raise ManifestError(
                f"{folder}: missing; a build folder of schema version 2 has a record per scene next to "
                f"{MANIFEST_NAME} (an incomplete copy?): copy OUT/records too, or re-run `labelgen build`"
            )
        names = {n[: -len(".json")] for n in listing}
        built = {shard_name(e["scenes"][0]): e["scenes"][0] for e in self.manifest["shards"]}
        failed = {shard_name(f["scene"]): f["scene"] for f in self.manifest.get("failed_scenes") or []}
        listed = {**built, **failed}
        unlisted = sorted(names - set(listed))
        if unlisted:
            raise ManifestError(
                f"{manifest_path}: {len(unlisted)} scene record(s) in {RECORDS_DIR}/ are not in the manifest (e.g. "
                f"{RECORDS_DIR}/{unlisted[0]}.json): an entry was dropped, or a build is still running; once every "
                f"job has finished, rewrite it with `labelgen manifest {self.out}`"
            )
        unrecorded = sorted(set(listed) - names)
        if unrecorded:
            raise ManifestError(
                f"{manifest_path}: lists scene {listed[unrecorded[0]]!r} but {RECORDS_DIR}/{unrecorded[0]}.json is "
                f"missing ({len(unrecorded)} scene(s) without a record); re-run `labelgen build` on this folder (it "
                "rebuilds them and rewrites the manifest)"
            )

    def _verify_scene(self, sid: int) -> None:
        """``verify=True``, after both files of the scene were re-hashed: the record, the footers'
        hashes and thresholds, and the counts of the verdict table agree with the manifest."""
        shard = self._shards[sid]
        entry, ventry = shard.entry, shard.verdict_entry
        rpath = storage.join(self.out, RECORDS_DIR, f"{shard_name(shard.scene)}.json")
        redo = f"re-run `labelgen build` on {self.out} (it rebuilds the scene and rewrites the manifest)"
        rewrite = f"rewrite the manifest from the records with `labelgen manifest {self.out}`"
        try:
            rec = json.loads(storage.read_bytes(rpath))
        except (OSError, ValueError) as exc:
            raise IntegrityError(f"{rpath}: unreadable scene record ({exc}); delete it and {redo}") from None
        if not isinstance(rec, dict) or rec.get("scene") != shard.scene or rec.get("status") != "built":
            raise IntegrityError(f"{rpath}: not the record of built scene {shard.scene!r}; delete it and {redo}")
        for what, listed, recorded in (
            ("shard", entry, {**(rec.get("shard") or {}), "label_sha256": rec.get("label_sha256")}),
            ("verdicts", ventry, rec.get("verdicts") or {}),
        ):
            for key in _RECORDED_KEYS[what]:
                value = listed.get(key)
                if key in listed and recorded.get(key) != value:
                    raise ManifestError(
                        f"{storage.join(self.out, MANIFEST_NAME)}: {what} entry of scene {shard.scene!r} has {key} "
                        f"{_short(value)}, its record ({RECORDS_DIR}/{storage.name_of(rpath)}) says {_short(recorded.get(key))}; "
                        f"{rewrite}"
                    )
        label_sha = shard.meta.get("label_sha256")
        if label_sha != entry.get("label_sha256"):
            raise IntegrityError(
                f"{shard.path}: label_sha256 {_short(label_sha)} in its metadata, the manifest lists "
                f"{_short(entry.get('label_sha256'))}; {redo}"
            )
        verdicts = self._scene_verdicts(sid)  # checks the verdict footer's schema, kind, scene, keys
        vmeta = verdicts.meta
        fix = f"re-judge with `labelgen build --out {self.out} --refilter`"
        if vmeta.get("verdict_sha256") != ventry.get("verdict_sha256"):
            raise IntegrityError(
                f"{shard.verdict_path}: judged with verdict_sha256 {_short(vmeta.get('verdict_sha256'))}, the "
                f"manifest lists {_short(ventry.get('verdict_sha256'))}; {fix}"
            )
        if vmeta.get("label_sha256", label_sha) != label_sha:
            raise IntegrityError(
                f"{shard.verdict_path}: judged labels of label_sha256 {_short(vmeta.get('label_sha256'))}, its shard "
                f"has {_short(label_sha)} (stale verdicts); {fix}"
            )
        listed, judged = self.manifest.get("thresholds"), vmeta.get("thresholds")
        if vmeta.get("verdict_sha256") == self.manifest.get("verdict_sha256") and judged != listed:
            raise ManifestError(
                f"{storage.join(self.out, MANIFEST_NAME)}: thresholds {_threshold_diff(listed, judged)} differ from those "
                f"verdicts/{storage.name_of(shard.verdict_path)} was judged with under the same verdict_sha256; "
                f"{rewrite}"
            )
        errors: list[bool] = []
        with self._reading(shard.path):
            # Every page of every column is decompressed and decoded (blobs are not PNG-decoded).
            for batch in self._file(sid).iter_batches(batch_size=256):
                errors.extend(batch.column(batch.schema.get_field_index("error")).is_valid().to_pylist())
        rows = ({k: verdicts.columns[k][i] for k in VERDICT_FIELDS} for i in range(len(errors)))
        counts = verdict_summary(rows, errors)
        for key, value in counts.items():
            if key in ventry and ventry[key] != value:
                raise ManifestError(
                    f"{storage.join(self.out, MANIFEST_NAME)}: verdict entry of scene {shard.scene!r} says {key} "
                    f"{ventry[key]}, {storage.name_of(shard.verdict_path)} holds {value}; {redo}"
                )

    @contextmanager
    def _reading(self, path: Path) -> Iterator[None]:
        """Turn a failure to read a listed file's pages into one line naming the file and the fix."""
        try:
            yield
        except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
            raise IntegrityError(
                f"{path}: data pages do not read ({_one_line(exc)}); the file is "
                f"corrupt: `labelgen verify {self.out}` lists every such file; delete it and re-run `labelgen build`"
            ) from None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_files"] = {}
        state["_blob_cache"] = OrderedDict()
        return state

    def _file(self, shard: int) -> pq.ParquetFile:
        pf = self._files.get(shard)
        if pf is None:
            pf = self._files[shard] = _parquet_file(self._shards[shard].path)
        return pf

    def _scene_verdicts(self, sid: int, keys: pa.Table | None = None) -> _Verdicts:
        """The scene's verdicts aligned with its shard rows: read once (a few kB), then cached.

        ``keys``: the shard's key columns for every row, when the caller has them already."""
        cached = self._verdicts.get(sid)
        if cached is not None:
            return cached
        shard = self._shards[sid]
        vpath = shard.verdict_path
        fix = f"re-judge with `labelgen build --out {self.out} --refilter`"
        try:
            vf = _parquet_file(vpath)
        except (OSError, pa.ArrowException) as exc:
            raise ReaderError(f"{vpath}: not a readable Parquet file ({exc}); {fix}") from None
        meta = _labelgen_meta(vf, vpath)
        try:
            check_schema(meta, vpath)
        except FolderSchemaError as exc:
            raise SchemaVersionError(str(exc)) from None
        if meta.get("kind", "verdicts") != "verdicts" or meta.get("scene", shard.scene) != shard.scene:
            raise ReaderError(
                f"{vpath}: not the verdict table of scene {shard.scene!r} (metadata kind {meta.get('kind')!r}, "
                f"scene {meta.get('scene')!r}); {fix}"
            )
        missing = [c for c in (*KEY, *VERDICT_FIELDS) if c not in vf.schema_arrow.names]
        if missing:
            raise ReaderError(f"{vpath}: missing columns {missing}; not a labelgen verdict table; {fix}")
        with self._reading(vpath):
            vt = vf.read(columns=[*KEY, *VERDICT_FIELDS])
        self.stats.verdict_tables_read += 1
        vmd = vf.metadata
        vnames = vf.schema_arrow.names
        for g in range(vmd.num_row_groups):
            self.stats.parquet_bytes += _chunk_bytes(vmd, vnames, g, [*KEY, *VERDICT_FIELDS])
        if keys is None:
            pf = self._file(sid)
            with self._reading(shard.path):
                keys = pf.read(columns=list(KEY))
            for g in range(pf.metadata.num_row_groups):
                self.stats.parquet_bytes += _chunk_bytes(pf.metadata, shard.names, g, KEY)
        columns = {k: vt.column(k).to_pylist() for k in VERDICT_FIELDS}
        if vt.num_rows == keys.num_rows and all(keys.column(k).equals(vt.column(k)) for k in KEY):
            aligned = columns  # the usual case: written in shard row order
        else:
            vkeys = list(zip(*(vt.column(k).to_pylist() for k in KEY)))
            index = {key: i for i, key in enumerate(vkeys)}
            if len(index) != len(vkeys):
                raise ReaderError(f"{vpath}: the verdict table has duplicate keys; {fix}")
            skeys = list(zip(*(keys.column(k).to_pylist() for k in KEY)))
            take = []
            for key in skeys:
                i = index.get(key)
                if i is None:
                    raise ReaderError(
                        f"{vpath}: no verdict for scene {key[0]} frame {key[1]} camera {key[2]} of {shard.rel}; "
                        f"the verdict table is stale, {fix}"
                    )
                take.append(i)
            if len(set(take)) != len(vkeys):
                raise ReaderError(
                    f"{vpath}: {len(vkeys)} verdicts for {len(skeys)} rows of {shard.rel} (verdicts of rows the "
                    f"shard does not hold); the verdict table is stale, {fix}"
                )
            aligned = {k: [v[i] for i in take] for k, v in columns.items()}
        verdicts = self._verdicts[sid] = _Verdicts(aligned, meta)
        return verdicts

    # -- listing ------------------------------------------------------------------------------
    @property
    def scenes(self) -> list[str]:
        """Scene ids of the build (or of ``scenes=``), in manifest order (a new list each time)."""
        return [s.scene for s in self._shards]

    def shard_meta(self, scene: str) -> dict[str, Any]:
        """The ``labelgen`` Parquet metadata of a scene's shard (config, model, dataset root...)."""
        return self._shards[self._shard_of(scene)].meta

    def shard_file(self, scene: str) -> Path:
        """The path of a scene's label shard."""
        return self._shards[self._shard_of(scene)].path

    def verdict_file(self, scene: str) -> Path:
        """The path of a scene's verdict table."""
        return self._shards[self._shard_of(scene)].verdict_path

    def _shard_of(self, scene: str) -> int:
        try:
            return self._by_scene[scene]
        except KeyError:
            raise ReaderError(
                f"{self.out}: no scene {scene!r} in the build ({len(self._by_scene)} scenes, e.g. "
                f"{', '.join(list(self._by_scene)[:3])})"
            ) from None

    def __len__(self) -> int:
        return int(sum(s.rows for s in self._shards))

    def __repr__(self) -> str:
        return f"LabelSet({str(self.out)!r}: {plural(len(self.scenes), 'scene')}, {plural(len(self), 'row')})"

    # -- selection --------------------------------------------------------------------------
    def rows(
        self,
        scene: str | Iterable[str] | None = None,
        where: str | pc.Expression | None = None,
        **filters: Any,
    ) -> Iterator[Row]:
        """Rows matching every predicate, in manifest then file order; blobs are not read.

        Predicates (all combined with "and"):

        * ``where="abs_rel < 0.1 and camera == 'CAM_FRONT'"``: a filter string over column names
          (label columns and the verdict columns ``accepted``, ``reasons``, ``patterns``) with
          ``== != < <= > >=`` (chains such as ``0.05 < abs_rel <= 0.1``), ``and``/``or``/``not``,
          parentheses, ``in (...)`` / ``not in (...)``, ``is null`` / ``is not null``,
          ``'sky' in patterns`` for the list columns, and a bare bool column (``accepted``); parsed
          by :mod:`labelgen.rowfilter`, never evaluated as Python.
        * ``where=pc.field("abs_rel") < 0.1``: a ``pyarrow.compute`` / ``pyarrow.dataset``
          expression, evaluated by Arrow on each row group's non-blob and verdict columns.
        * ``accepted_only=True`` (accepted rows only), ``cameras=[...]`` (or ``camera=``), and
          ``column=value`` equality for any scalar column (``dataset``, ``split``,
          ``frame_index``, ``accepted``...): a list/tuple/set means "one of", ``None`` means null.
          Equality on a float column (``abs_rel=0.1``) is refused: it matches only bit-identical
          values; use a range in ``where=``.

        A name that is not a column is an error listing the filterable columns. Row groups are
        pruned before they are read: from the min/max/null statistics of the label columns
        (equality, ranges, ``in``, ``and``/``or``/``not``; for an Arrow expression, Arrow's own
        statistics pruning when it names only label columns) and from the scene's verdicts (for
        filters on ``accepted``).
        """
        node = self._predicates(filters)
        expr = None
        if isinstance(where, str):
            try:
                parsed = rowfilter.parse(where, self._where_columns())
            except rowfilter.WhereError as exc:
                raise ReaderError(str(exc)) from None
            _check_verdict_values(parsed, where)
            node = _and(node, parsed)
        elif isinstance(where, pc.Expression):
            expr = where
            self._check_expression(expr)
        elif where is not None:
            raise ReaderError(
                f'rows(where={where!r}): where= takes a string ("abs_rel < 0.1") or a pyarrow.compute '
                f"Expression (pc.field('abs_rel') < 0.1), not {type(where).__name__}"
            )
        if scene is None:
            shard_ids = list(range(len(self._shards)))
        else:
            wanted = [scene] if isinstance(scene, str) else list(scene)
            shard_ids = [self._shard_of(s) for s in wanted]
        for sid in shard_ids:
            yield from self._shard_rows(sid, node, expr)

    def _where_columns(self) -> dict[str, pa.DataType]:
        """Columns a filter may name, with their Arrow types: every non-blob label column and the
        verdict columns (the list columns ``reasons`` / ``patterns`` only for ``'x' in column``)."""
        return {
            name: t
            for name, t in _COLUMN_TYPES.items()
            if name not in BLOB_COLUMNS and (not pa.types.is_nested(t) or name in VERDICT_FIELDS)
        }

    def _filterable(self) -> set[str]:
        """Columns a keyword filter may name: the scalar ones."""
        return {n for n, t in self._where_columns().items() if not pa.types.is_nested(t)}

    def _filter_help(self) -> str:
        lists = sorted(n for n, t in self._where_columns().items() if pa.types.is_nested(t) and n in VERDICT_FIELDS)
        return (
            f"filterable columns: {', '.join(sorted(self._filterable()))} (plus accepted_only=True, cameras=[...], "
            f"and in where=, \"'x' in <list column>\" for {', '.join(lists)})"
        )

    def _predicates(self, filters: dict[str, Any]) -> rowfilter.Node | None:
        parts: list[rowfilter.Node] = []
        if filters.pop("accepted_only", False):
            parts.append(rowfilter.Compare("accepted", "==", True))
        filterable = self._filterable()
        types = self._where_columns()
        for key, value in filters.items():
            column = _FILTER_ALIASES.get(key, key)
            if column in BLOB_COLUMNS or column not in filterable:
                raise ReaderError(f"rows(): cannot filter on {key!r}; {self._filter_help()}")
            if value is None:
                parts.append(rowfilter.IsNull(column))
                continue
            values = tuple(value) if isinstance(value, (list, tuple, set, frozenset)) else (value,)
            if pa.types.is_floating(types[column]) and any(v is not None for v in values):
                raise ReaderError(
                    f"rows({key}={value!r}): {column} is a float column and a keyword filter is an equality test, "
                    f'which matches only bit-identical values; use a range, e.g. rows(where="{column} < '
                    f'{values[0]!r}") or rows(where="{values[0]!r} <= {column} < ...")'
                )
            node = rowfilter.is_in(column, sorted(values, key=repr))
            try:
                rowfilter.check_types(node, types, f"rows({key}={value!r})")
            except rowfilter.WhereError as exc:
                raise ReaderError(str(exc)) from None
            parts.append(node)
        return _and(None, *parts)

    def _check_expression(self, expr: pc.Expression) -> None:
        """An Arrow expression names only filterable columns and evaluates to booleans."""
        schema = pa.schema([pa.field(n, t) for n, t in self._where_columns().items()])
        try:
            result = schema.empty_table().filter(expr)
        except rowfilter.ARROW_FILTER_ERRORS as exc:
            msg = _one_line(exc)
            if "No match for FieldRef" in msg:
                name = msg.split("FieldRef.Name(", 1)[-1].split(")", 1)[0]
                raise ReaderError(f"rows(where={expr}): {name!r} is not a column; {self._filter_help()}") from None
            raise ReaderError(f"rows(where={expr}): the expression does not apply to the columns ({msg})") from None
        del result

    def _group_stats(
        self, sid: int, group: int, verdicts: _Verdicts | None
    ) -> Callable[[str], rowfilter.ColumnStats | None]:
        """Statistics of one row group, per column: the shard's Parquet statistics for label columns,
        exact ones computed from the scene's verdicts (when read) for verdict columns."""
        shard = self._shards[sid]
        rg = self._file(sid).metadata.row_group(group)

        def stats(column: str) -> rowfilter.ColumnStats | None:
            floating = pa.types.is_floating(_COLUMN_TYPES.get(column, pa.null()))
            if column in VERDICT_FIELDS:
                if verdicts is None:
                    return None
                return rowfilter.ColumnStats.of_values(verdicts.columns[column][_group_slice(shard, group)], floating)
            if column not in shard.names:  # a nullable column this shard predates: all null
                return rowfilter.ColumnStats(rg.num_rows, rg.num_rows)
            s = rg.column(shard.names.index(column)).statistics
            if s is None:
                return None
            has = bool(s.has_min_max)
            return rowfilter.ColumnStats(
                num_rows=rg.num_rows,
                null_count=s.null_count if s.has_null_count else None,
                min=s.min if has else None,
                max=s.max if has else None,
                has_min_max=has,
                floating=floating,
            )

        return stats

    def _expression_groups(self, sid: int, expr: pc.Expression) -> set[int] | None:
        """Row groups Arrow's statistics pruning keeps for ``expr``; None when it cannot tell (the
        expression names a verdict column, which the shard does not hold)."""
        import pyarrow.dataset as ds

        shard = self._shards[sid]
        try:
            filesystem, where = storage.arrow_filesystem(shard.path)
            fragment = ds.ParquetFileFormat().make_fragment(where, filesystem=filesystem)
            pieces = fragment.split_by_row_group(expr, schema=fragment.physical_schema)
        except rowfilter.ARROW_FILTER_ERRORS:
            return None  # Arrow cannot prune by this expression here: read every group, filter rows after
        return {g.id for piece in pieces for g in piece.row_groups}

    def _shard_rows(self, sid: int, node: rowfilter.Node | None, expr: pc.Expression | None) -> Iterator[Row]:
        shard = self._shards[sid]
        pf = self._file(sid)
        md = pf.metadata
        groups = list(range(md.num_row_groups))
        needs_verdicts = expr is not None or (node is not None and bool(rowfilter.columns_of(node) & _VERDICT_SET))
        verdicts: _Verdicts | None = None
        if node is not None:
            groups = [g for g in groups if rowfilter.may_match(node, self._group_stats(sid, g, None))]
            if groups and needs_verdicts and rowfilter.columns_of(node) & _VERDICT_SET:
                verdicts = self._scene_verdicts(sid)
                groups = [g for g in groups if rowfilter.may_match(node, self._group_stats(sid, g, verdicts))]
        if expr is not None and groups:
            kept = self._expression_groups(sid, expr)
            if kept is not None:
                groups = [g for g in groups if g in kept]
        self.stats.row_groups_pruned += md.num_row_groups - len(groups)
        for g in groups:
            with self._reading(shard.path):
                table = pf.read_row_group(g, columns=shard.meta_columns)
            self.stats.row_groups_read += 1
            self.stats.parquet_bytes += _chunk_bytes(md, shard.names, g, shard.meta_columns)
            off = shard.group_offsets[g]
            if needs_verdicts:
                if verdicts is None:
                    verdicts = self._scene_verdicts(sid)
                for name in VERDICT_FIELDS:
                    values = verdicts.columns[name][off : off + table.num_rows]
                    table = table.append_column(name, pa.array(values, type=_VERDICT_TYPES[name]))
            try:
                keep = rowfilter.mask(node, table, _COLUMN_TYPES)
            except rowfilter.WhereError as exc:
                raise ReaderError(f"rows(): {exc}") from None
            if expr is not None:
                keep &= self._expression_mask(table, expr)
            positions = np.flatnonzero(keep)
            if len(positions) == 0:
                continue
            if verdicts is None:
                verdicts = self._scene_verdicts(sid)
            with self._reading(shard.path):
                columns = {name: table.column(name).to_pylist() for name in shard.meta_columns}
            for name in VERDICT_FIELDS:
                columns[name] = verdicts.columns[name][off : off + table.num_rows]
            for pos in positions.tolist():
                yield Row({name: columns[name][pos] for name in columns}, self, sid, g, pos)

    def _expression_mask(self, table: pa.Table, expr: pc.Expression) -> np.ndarray:
        """Where an Arrow expression is true on ``table`` (columns the shard predates read as null)."""
        for name, t in _COLUMN_TYPES.items():
            if name not in table.column_names and name not in BLOB_COLUMNS:
                table = table.append_column(name, pa.nulls(table.num_rows, type=t))
        keep = np.zeros(table.num_rows, dtype=bool)
        indexed = table.append_column("__labelgen_row", pa.array(np.arange(table.num_rows)))
        try:
            hits = indexed.filter(expr).column("__labelgen_row").to_numpy()
        except rowfilter.ARROW_FILTER_ERRORS as exc:
            raise ReaderError(f"rows(where={expr}): {_one_line(exc)}") from None
        keep[hits] = True
        return keep

    def _blob(self, sid: int, group: int, pos: int, column: str) -> Any:
        key = (sid, group, column)
        arr = self._blob_cache.get(key)
        if arr is None:
            shard = self._shards[sid]
            pf = self._file(sid)
            with self._reading(shard.path):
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

    def decode_lidar(self, row: Mapping[str, Any], sparse: bool = False) -> np.ndarray | SparseDepth:
        """The projected LiDAR depth of ``row`` at the stored size (:func:`row_label_size`): (H, W)
        float32 metres, 0 = none; with ``sparse=True`` its pixels instead, a
        :class:`~labelgen.geometry.SparseDepth` (``rows``, ``cols``: int64 pixel coordinates, ``depth``:
        float32 metres, ``lin``: flat indices ``row * W + col``, sorted), made without the dense image.
        Both forms read ``sparse-u16`` blobs and the PNG-16 LiDAR images of older builds."""
        if not sparse:
            return self._decode(row, "lidar_depth")
        blob = row["lidar_depth"]
        if blob is not None and is_sparse_blob(blob):
            where = (
                f"{getattr(row, 'shard', self.out)}: scene {row['scene']} frame {row['frame_index']} {row['camera']}"
            )
            try:
                pixels = decode_sparse(blob)
            except CodecError as exc:
                raise ReaderError(f"{where}: lidar_depth does not decode ({exc}); rebuild the scene") from None
            width, height = row_label_size(row)
            if (pixels.width, pixels.height) != (width, height):
                raise ReaderError(
                    f"{where}: lidar_depth is {pixels.width}x{pixels.height} but the row says {width}x{height}"
                )
            return pixels
        return SparseDepth.from_dense(self._decode(row, "lidar_depth"))

    def _decode(self, row: Mapping[str, Any], column: str) -> np.ndarray:
        blob = row[column]
        where = f"{getattr(row, 'shard', self.out)}: scene {row['scene']} frame {row['frame_index']} {row['camera']}"
        if blob is None:
            why = f"the row has error {row.get('error')!r}" if row.get("error") else "the alignment was degenerate"
            raise ReaderError(f"{where} has no {column!r} ({why}); select accepted rows or fall back to lidar_depth")
        try:
            depth = decode_depth(blob, self._codec_of(row, column))
        except CodecUnavailableError as exc:
            raise ReaderError(f"{where}: {exc}") from None
        except CodecError as exc:
            raise ReaderError(f"{where}: {column} does not decode ({exc}); rebuild the scene") from None
        width, height = row_label_size(row)
        if depth.shape != (height, width):
            raise ReaderError(
                f"{where}: {column} is {depth.shape[1]}x{depth.shape[0]} but the row says {width}x{height}"
            )
        return depth

    def _codec_of(self, row: Mapping[str, Any], column: str) -> str | None:
        """The codec the row's shard records for ``column`` (None: unknown, sniffed from the blob;
        shards written before codecs were selectable record none and hold PNG-16)."""
        try:
            codecs = self.shard_meta(row["scene"]).get("codecs")
        except (ReaderError, KeyError):
            return None
        return codecs.get(column) if isinstance(codecs, dict) else None

    def read_image(self, row: Mapping[str, Any]) -> np.ndarray:
        """The row's camera image, (H, W, 3) uint8 RGB: the embedded bytes, else the dataset file."""
        data = row["image"] if "image" in self._shard_blob_columns(row) else None
        source = "embedded image"
        if data is None:
            path = self.image_path(row)
            try:
                data = storage.read_bytes(path)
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
            root = storage.location(recorded)
            if isinstance(root, Path) and not root.is_absolute() and isinstance(self.out, Path):
                root = (self.out / root) if (self.out / root).exists() else root
        if not isinstance(root, Path):  # a dataset root in an object store
            rel = str(row["image_path"])
            if rel.startswith("/") or ".." in rel.split("/"):
                raise ReaderError(f"{root}: image path {rel!r} leaves the dataset root")
            return storage.join(root, rel)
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
        """All non-blob columns of a scene's shard, plus its current verdict columns, as an Arrow
        table in shard row order (cached; reads no blobs)."""
        table = self._scene_tables.get(scene)
        if table is None:
            sid = self._shard_of(scene)
            shard = self._shards[sid]
            pf = self._file(sid)
            with self._reading(shard.path):
                table = pf.read(columns=shard.meta_columns)
            md = pf.metadata
            for g in range(md.num_row_groups):
                self.stats.parquet_bytes += _chunk_bytes(md, shard.names, g, shard.meta_columns)
            self.stats.row_groups_read += md.num_row_groups
            verdicts = self._scene_verdicts(sid, keys=table.select(list(KEY)))
            for name, column in zip(VERDICT_FIELDS, verdicts.table().columns):
                table = table.append_column(name, column)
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
            key = "frame_T_world_ego" in table.column_names
            poses = frame_poses_of(
                {"frame_index": f, "T_world_ego": c, "frame_T_world_ego": k}
                for f, c, k in zip(
                    table.column("frame_index").to_pylist(),
                    table.column("T_world_ego").to_pylist(),
                    table.column("frame_T_world_ego").to_pylist() if key else [None] * table.num_rows,
                )
            )
            self._frame_poses[scene] = poses
        return poses

    def scene_columns(self, scene: str, columns: Iterable[str]) -> pa.Table:
        """Some label columns of a scene's shard, in shard row order, read now and not cached (a
        column the shard predates comes back as nulls). For indexes over many scenes, where
        :meth:`scene_table` (every non-blob column, cached) would hold them all in memory."""
        sid = self._shard_of(scene)
        shard = self._shards[sid]
        wanted = list(dict.fromkeys(columns))
        bad = [c for c in wanted if c in BLOB_COLUMNS or c not in _COLUMN_TYPES or c in VERDICT_FIELDS]
        if bad:
            raise ReaderError(f"scene_columns(): {bad} are not non-blob label columns")
        present = [c for c in wanted if c in shard.names]
        pf = self._file(sid)
        with self._reading(shard.path):
            table = pf.read(columns=present)
        md = pf.metadata
        for g in range(md.num_row_groups):
            self.stats.parquet_bytes += _chunk_bytes(md, shard.names, g, present)
        self.stats.row_groups_read += md.num_row_groups
        return pa.table(
            {c: table.column(c) if c in present else pa.nulls(md.num_rows, type=_COLUMN_TYPES[c]) for c in wanted}
        )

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
        (H, W) is the stored label size (:func:`row_label_size`), unprojected with ``K_label``.

        A row whose geometry is not finite (:func:`geometry_finite`: ``K``, ``T_ego_cam``,
        ``T_world_ego``, ``frame_T_world_ego``, distortion) gives NaN everywhere, and so does any
        pixel whose point is not finite (a non-finite reference pose): NaN means "no point".

        ``source`` is ``"depth"`` (the dense label) or ``"lidar_depth"``; ``depth`` overrides both
        (a z-depth of this camera at the label size, or at the image size: then ``K``). Pixel centres and the row's distortion are used, so
        projecting the camera-frame points with ``K`` lands exactly on the pixel centres.
        """
        if depth is None:
            if source not in ("depth", "lidar_depth"):
                raise ReaderError(f"point_map source must be 'depth' or 'lidar_depth', not {source!r}")
            depth = self._decode(row, source)
        if frame not in POINT_FRAMES:
            raise ReaderError(f"point frame {frame!r} is not one of {', '.join(POINT_FRAMES)}")
        if not geometry_finite(row):
            # A non-finite K or pose places no point anywhere: every pixel is "no depth".
            return np.full((*depth.shape, 3), np.nan)
        T = self.T_frame_cam(row, frame)
        width, height = row_label_size(row)
        K = row_K_label(row) if depth.shape == (height, width) else row_K(row)
        pts = unproject_depth(depth, K, _distortion(row))
        if frame != "camera":
            # cv2.transform: one C pass over (N, 3) float64; numpy's thin matmul is several times slower.
            pts = cv2.transform(pts.reshape(-1, 1, 3), np.ascontiguousarray(T[:3, :4])).reshape(pts.shape)
        # No depth, or a point that is not finite (e.g. a non-finite reference pose of the scene).
        pts[~((depth > 0) & np.isfinite(pts).all(axis=-1))] = np.nan
        return pts


def frame_poses_of(rows: Iterable[Mapping[str, Any]]) -> dict[int, np.ndarray]:
    """``frame_index -> T_world_frame`` of rows given in shard order (every camera row of the
    frames wanted): ``frame_T_world_ego`` of the frame's first row that has it, else ``T_world_ego``
    of its first row (the rule of :meth:`LabelSet.frame_poses`)."""
    keyframe: dict[int, Any] = {}
    first_camera: dict[int, Any] = {}
    for row in rows:
        f, key_pose = row["frame_index"], row.get("frame_T_world_ego")
        if key_pose is not None and f not in keyframe:
            keyframe[f] = key_pose
        if f not in first_camera:
            first_camera[f] = row["T_world_ego"]
    return {
        f: np.asarray(keyframe.get(f, first_camera[f]), dtype=np.float64).reshape(4, 4) for f in sorted(first_camera)
    }


def _file_size(path: Path | str) -> int | None:
    """Size of a regular file (local or an object); None when there is none."""
    if isinstance(path, Path):
        try:
            st = path.stat()
        except FileNotFoundError:
            return None
        return st.st_size if stat.S_ISREG(st.st_mode) else None
    st = storage.stat(path)
    return None if st is None else st.size


def _parquet_file(path: Path | str) -> pq.ParquetFile:
    """A Parquet file, local or an object (ranged reads of the footer and the column chunks asked for)."""
    return pq.ParquetFile(path if isinstance(path, Path) else storage.open_input(path))


def _check_verdict_values(node: rowfilter.Node, where: str) -> None:
    """Refuse ``'x' in patterns`` / ``'x' in reasons`` for an ``x`` no build can hold (a typo would
    otherwise select no row without a word)."""
    from labelgen.filters.rules import PATTERNS, RULES

    known = {"patterns": PATTERNS, "reasons": RULES}
    if isinstance(node, (rowfilter.And, rowfilter.Or)):
        for part in node.parts:
            _check_verdict_values(part, where)
    elif isinstance(node, rowfilter.Not):
        _check_verdict_values(node.part, where)
    elif isinstance(node, rowfilter.Contains) and node.column in known and node.value not in known[node.column]:
        raise ReaderError(
            f"rows(where={where!r}): {node.value!r} is never in {node.column}; "
            f"{node.column} holds {', '.join(known[node.column])}"
        )


def _labelgen_meta(pf: pq.ParquetFile, path: Path | str) -> dict[str, Any]:
    import json

    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    if raw is None:
        raise ReaderError(f"{path}: no 'labelgen' key in the Parquet metadata; not a labelgen file")
    try:
        meta = json.loads(raw)
    except ValueError:
        raise ReaderError(f"{path}: the 'labelgen' Parquet metadata is not JSON; not a labelgen file") from None
    if not isinstance(meta, dict):
        raise ReaderError(f"{path}: the 'labelgen' Parquet metadata is not a JSON object; not a labelgen file")
    return meta


def _group_slice(shard: _Shard, group: int) -> slice:
    off = shard.group_offsets[group]
    return slice(off, off + shard.group_rows[group])


def _chunk_bytes(md: pq.FileMetaData, names: list[str], group: int, columns: Iterable[str]) -> int:
    rg = md.row_group(group)
    return int(sum(rg.column(names.index(c)).total_compressed_size for c in columns))


# --- the manifest against itself ------------------------------------------------------------------

_COUNT_KEYS = ("accepted", "rejected", "errors")
_TOTAL_KEYS = ("scenes", "images", *_COUNT_KEYS, "failed_scenes")
# What a manifest entry copies from its scene's record (checked with verify=True).
_RECORDED_KEYS = {
    "shard": ("path", "rows", "bytes", "sha256", "label_sha256"),
    "verdicts": ("path", "rows", "bytes", "sha256", "verdict_sha256", *_COUNT_KEYS, "patterns", "rules"),
}


def _count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _counter(value: Any) -> bool:
    return isinstance(value, dict) and all(isinstance(k, str) and _count(v) for k, v in value.items())


def _one_line(exc: BaseException) -> str:
    """An exception as one printable line (pyarrow's messages span several)."""
    text = "".join(c if c.isprintable() else " " for c in str(exc))
    return f"{type(exc).__name__}: {' '.join(text.split())}"


def _threshold_diff(listed: Any, judged: Any) -> str:
    """``key listed (judged: x), ...`` for the thresholds that differ (or both tables, if not dicts)."""
    if not isinstance(listed, dict) or not isinstance(judged, dict):
        return f"{listed!r} (judged: {judged!r})"
    keys = sorted(k for k in set(listed) | set(judged) if listed.get(k) != judged.get(k))
    return ", ".join(f"{k} {listed.get(k)!r} (judged: {judged.get(k)!r})" for k in keys)


def _short(value: Any) -> str:
    return f"{value[:12]}..." if isinstance(value, str) and len(value) > 16 else repr(value)


def _entry_path_problem(rel: Any, folder: str) -> str | None:
    """Why ``rel`` is not a plain ``<folder>/<name>.parquet`` inside OUT (lexically: no file is touched)."""
    if not isinstance(rel, str) or not rel:
        return "has no 'path'"
    parts = rel.split("/")
    if rel.startswith("/") or "\\" in rel or (len(rel) > 1 and rel[1] == ":"):
        return f"path {rel!r} is absolute; entries name files inside OUT/{folder} (refusing to read outside OUT)"
    if len(parts) != 2 or parts[0] != folder or parts[1] in ("", ".", "..") or not parts[1].endswith(".parquet"):
        return f"path {rel!r} is not a file in OUT/{folder} (refusing to read outside it)"
    return None


def manifest_problems(manifest: Mapping[str, Any], out: str | Path = "OUT") -> list[str]:
    """Why ``manifest`` (a parsed ``manifest.json``) contradicts itself, opening no file; empty for
    a manifest that :func:`labelgen.manifests.manifest.build_manifest` wrote.

    Checked: ``shards`` and ``verdicts`` are lists of well-formed entries (a path ``shards/<name>``
    / ``verdicts/<name>`` at the scene's file name, never absolute or with ``..``; integer rows and
    bytes; a sha256); no scene and no path listed twice; every shard has a verdict entry with as
    many rows and every verdict entry a shard; no failed scene also listed as built; ``totals``
    equal the sums over the entries (scenes, images, accepted, rejected, errors, failed scenes);
    ``patterns`` and ``rules`` equal the sums of the verdict entries' (bounded by ``rejected`` for
    entries without counts); the top-level label and verdict hashes are those of some entry.
    Each problem is one phrase ending with the fix; the first comes first.
    """
    rewrite = f"rewrite it from the scene records with `labelgen manifest {out}`"
    problems: list[str] = []
    shards = manifest.get("shards")
    if not isinstance(shards, list):
        return [f"has no 'shards' list; {rewrite}"]
    verdicts = manifest.get("verdicts")
    if not isinstance(verdicts, list):
        problems.append(f"has no 'verdicts' list; {rewrite}")
        verdicts = []

    def entry_problems(i: int, entry: Any, folder: str) -> str | None:
        what = f"{folder}[{i}]"
        if not isinstance(entry, dict):
            return f"{what} is not an object ({entry!r})"
        why = _entry_path_problem(entry.get("path"), folder)
        if why:
            return f"{what} {why}"
        if folder == "shards":
            scenes = entry.get("scenes")
            ok = isinstance(scenes, list) and len(scenes) == 1 and isinstance(scenes[0], str)
            scene = scenes[0] if ok else None
        else:
            scene = entry.get("scene") if isinstance(entry.get("scene"), str) else None
        if scene is None:
            return f"{what} ({entry['path']}) names no scene"
        expected = f"{folder}/{shard_name(scene)}.parquet"
        if entry["path"] != expected:
            return f"{what}: scene {scene!r} is listed at {entry['path']}, its file is {expected}"
        for key in ("rows", "bytes"):
            if not _count(entry.get(key)):
                return f"{what} ({entry['path']}): {key} {entry.get(key)!r} is not a count"
        if not isinstance(entry.get("sha256"), str) or not entry["sha256"]:
            return f"{what} ({entry['path']}) has no sha256"
        return None

    by_scene: dict[str, dict[str, Any]] = {}
    for i, entry in enumerate(shards):
        why = entry_problems(i, entry, "shards")
        if why:
            problems.append(f"{why}; {rewrite}")
            continue
        scene = entry["scenes"][0]
        if scene in by_scene:
            problems.append(f"scene {scene!r} is listed in two shard entries (a duplicated entry); {rewrite}")
            continue
        by_scene[scene] = entry
    v_by_scene: dict[str, dict[str, Any]] = {}
    for i, entry in enumerate(verdicts):
        why = entry_problems(i, entry, "verdicts")
        if why:
            problems.append(f"{why}; {rewrite}")
            continue
        scene = entry["scene"]
        if scene in v_by_scene:
            problems.append(f"scene {scene!r} has two verdict entries (a duplicated entry); {rewrite}")
            continue
        v_by_scene[scene] = entry
    if problems:
        return problems  # the sums below mean nothing over malformed entries
    for scene, entry in by_scene.items():
        ventry = v_by_scene.get(scene)
        if ventry is None:
            problems.append(
                f"no verdict table listed for scene {scene!r} ({entry['path']}); re-judge with "
                f"`labelgen build --out {out} --refilter` (it rewrites the manifest)"
            )
        elif ventry["rows"] != entry["rows"]:
            problems.append(
                f"{ventry['path']} is listed with {ventry['rows']} rows for the {entry['rows']} rows of "
                f"{entry['path']}; {rewrite}"
            )
    for scene, ventry in v_by_scene.items():
        if scene not in by_scene:
            problems.append(
                f"{ventry['path']}: a verdict table of scene {scene!r}, which has no shard entry; {rewrite}"
            )
    failed = manifest.get("failed_scenes", [])
    if not isinstance(failed, list) or not all(isinstance(f, dict) and isinstance(f.get("scene"), str) for f in failed):
        problems.append(f"'failed_scenes' is not a list of {{scene, error}}; {rewrite}")
        failed = []
    failed_ids = [f["scene"] for f in failed]
    for scene in sorted({s for s in failed_ids if failed_ids.count(s) > 1 or s in by_scene}):
        problems.append(f"scene {scene!r} is listed twice (as failed and built, or failed twice); {rewrite}")

    totals = manifest.get("totals")
    if not isinstance(totals, dict):
        return [*problems, f"has no 'totals'; {rewrite}"]
    for key in _TOTAL_KEYS:
        if not _count(totals.get(key)):
            problems.append(f"totals.{key} {totals.get(key)!r} is not a count; {rewrite}")
    if problems:
        return problems
    images = sum(e["rows"] for e in by_scene.values())
    expected = {"scenes": len(by_scene), "images": images, "failed_scenes": len(failed)}
    ventries = list(v_by_scene.values())
    with_counts = all(all(_count(e.get(k)) for k in _COUNT_KEYS) for e in ventries)
    if with_counts:
        for key in _COUNT_KEYS:
            expected[key] = sum(e[key] for e in ventries)
        for e in ventries:
            if sum(e[k] for k in _COUNT_KEYS) != e["rows"]:
                problems.append(
                    f"{e['path']}: accepted + rejected + errors ({e['accepted']} + {e['rejected']} + {e['errors']}) "
                    f"is not its {e['rows']} rows; {rewrite}"
                )
    for key, value in expected.items():
        if totals[key] != value:
            over = "the entries" if key in ("scenes", "images", "failed_scenes") else "the verdict entries"
            problems.append(f"totals.{key} is {totals[key]} but {over} sum to {value}; {rewrite}")
    if sum(totals[k] for k in _COUNT_KEYS) != totals["images"]:
        problems.append(
            f"totals: accepted + rejected + errors ({totals['accepted']} + {totals['rejected']} + "
            f"{totals['errors']}) is not images ({totals['images']}); {rewrite}"
        )
    for key in ("patterns", "rules"):
        got = manifest.get(key, {})
        if not _counter(got):
            problems.append(f"{key} {got!r} is not a table of counts; {rewrite}")
            continue
        got = {k: v for k, v in got.items() if v}
        if with_counts and all(_counter(e.get(key)) for e in ventries):
            sums: Counter[str] = Counter()
            for e in ventries:
                sums.update(e[key])
            want = {k: v for k, v in sums.items() if v}
            if got != want:
                diff = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
                problems.append(
                    f"{key} differ from the sums over the verdict entries ("
                    + ", ".join(f"{k}: {got.get(k, 0)} vs {want.get(k, 0)}" for k in diff[:5])
                    + f"); {rewrite}"
                )
        else:
            over = {k: v for k, v in got.items() if v > totals["rejected"]}
            if over:
                problems.append(f"{key} {over} count more images than the {totals['rejected']} rejected; {rewrite}")
    for key, entries, field in (
        ("label_sha256", list(by_scene.values()), "label_sha256"),
        ("verdict_sha256", ventries, "verdict_sha256"),
    ):
        hashes = {e.get(field) for e in entries}
        if entries and manifest.get(key) not in hashes:
            problems.append(f"{key} {_short(manifest.get(key))} is the hash of none of its entries; {rewrite}")
    return problems


def geometry_finite(row: Mapping[str, Any]) -> bool:
    """Whether the row's geometry can place points: ``K`` (positive focal lengths), ``distortion``,
    ``T_ego_cam``, ``T_world_ego``, ``frame_T_world_ego`` and ``K_label`` (where set; positive focal
    lengths) are all finite numbers of
    the schema's lengths. Readers give no valid point for a row where this is False."""
    for name, n in (
        ("K", 9),
        ("K_label", 9),
        ("T_ego_cam", 16),
        ("T_world_ego", 16),
        ("frame_T_world_ego", 16),
        ("distortion", 0),
    ):
        value = row.get(name)
        if value is None:
            if name in ("K_label", "frame_T_world_ego", "distortion"):
                continue
            return False
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return False
        if (n and a.size != n) or not np.isfinite(a).all():
            return False
    K = np.asarray(row["K"], dtype=np.float64)
    K_label = row.get("K_label")
    if K_label is not None:
        K_label = np.asarray(K_label, dtype=np.float64)
        if not (K_label[0] > 0 and K_label[4] > 0):
            return False
    return bool(K[0] > 0 and K[4] > 0)


def _and(node: rowfilter.Node | None, *more: rowfilter.Node | None) -> rowfilter.Node | None:
    """The conjunction of the filters given (None: no filter)."""
    parts = [n for n in (node, *more) if n is not None]
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else rowfilter.And(tuple(parts))
