"""Writing and inspecting Parquet tables atomically: label shards and verdict tables.

Public: :func:`shard_name`, :func:`shard_path`, :func:`verdict_path`, :func:`write_shard`,
:func:`write_verdicts`, :func:`write_parquet_atomic`, :func:`read_shard_info`, :func:`file_sha256`,
:func:`temp_name`, :func:`clean_stale_temporaries`, :func:`atomic_write_bytes`,
:class:`ShardInfo`, :class:`WrittenFile`, ``META_KEY``.

Every file is written to a temporary name in its folder that is unique per writer (host, process,
random id), fsynced, and renamed: a file that exists under its final name is complete. The
sha256 of a Parquet file is computed from the bytes as they are written (not by reading the file
back), so what a record says about a file is what the writer wrote.

A destination may also be an object-store URI (``s3://bucket/prefix/shards/x.parquet``, see
:mod:`labelgen.storage`): the file is then written the same way into a local staging folder
(``<cache>/staging``, same writer-unique temporary names, same fault points), and uploaded in one
PUT in place of the rename; an object becomes visible only complete, so no temporary object is ever
created in the store, and the staging file is removed once the upload succeeded.

Parquet key-value metadata (key ``labelgen``) records the schema version, the codec of each depth
blob column (``codecs``), units, labelgen version, the scene and the hash that decides resumes
(label hash for shards, verdict hash for verdict tables), so a folder can be understood from its
files alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import socket
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from labelgen import __version__, storage
from labelgen.errors import BuildFolderError
from labelgen.faults import fault_point
from labelgen.manifests.codec import CODEC_IDS, DEFAULT_CODEC, canonical_codec, codec_units
from labelgen.manifests.records import check_row
from labelgen.manifests.schema import (
    CODEC,
    LABEL_FIELDS,
    METRICS_VERSION,
    SCHEMA_VERSION,
    VERDICT_COLUMNS,
    shard_schema,
    verdict_schema,
)

__all__ = [
    "ShardInfo",
    "WrittenFile",
    "shard_name",
    "shard_codecs",
    "BLOB_CODEC_COLUMNS",
    "shard_path",
    "verdict_path",
    "write_shard",
    "write_verdicts",
    "write_parquet_atomic",
    "atomic_write_bytes",
    "read_shard_info",
    "file_sha256",
    "temp_name",
    "clean_stale_temporaries",
    "META_KEY",
    "PARQUET_OPTIONS",
    "STALE_TEMP_AGE_S",
]

META_KEY = b"labelgen"
_SAFE = re.compile(r"[^A-Za-z0-9._+-]")
PARQUET_OPTIONS: dict[str, Any] = {
    "compression": "zstd",
    "use_dictionary": ["dataset", "split", "scene", "camera"],
    "write_statistics": True,
}
UNITS = {"depth": "m (png16: value/256)", "lidar_depth": "m (png16: value/256)", "timestamp_us": "us", "K": "px"}
BLOB_CODEC_COLUMNS = ("depth", "lidar_depth")
# Temporary files of other writers older than this are taken as abandoned (a killed job).
STALE_TEMP_AGE_S = 24 * 3600.0
_WRITER = f"{re.sub(r'[^A-Za-z0-9-]', '-', socket.gethostname())[:32]}-{os.getpid()}"


def shard_name(scene: str) -> str:
    """File stem of a scene: the id with characters outside ``[A-Za-z0-9._+-]`` replaced by ``_``,
    plus ``-`` and 8 hex digits of the id's sha256 when that changed it, so two scene ids never
    share a file (``scene:1`` and ``scene/1`` differ)."""
    safe = _SAFE.sub("_", scene)
    if safe != scene or not safe or safe.startswith("."):
        safe = f"{safe.lstrip('.')}-{hashlib.sha256(scene.encode()).hexdigest()[:8]}"
    return safe


def shard_path(out: Path | str, scene: str) -> Path | str:
    """``OUT/shards/<shard_name(scene)>.parquet`` (a URI when ``out`` is one)."""
    return storage.join(storage.location(out), "shards", f"{shard_name(scene)}.parquet")


def verdict_path(out: Path | str, scene: str) -> Path | str:
    """``OUT/verdicts/<shard_name(scene)>.parquet`` (a URI when ``out`` is one)."""
    return storage.join(storage.location(out), "verdicts", f"{shard_name(scene)}.parquet")


file_sha256 = storage.file_sha256  # re-exported: the build, verify and the reader hash through it


def temp_name(path: Path | str) -> Path:
    """A temporary name beside ``path``, unique to this writer: ``.<name>.tmp-<host>-<pid>-<random>``.
    For a URI, the temporary is in the local staging folder (:func:`staging_dir`)."""
    if storage.is_uri(path):
        return staging_dir() / f".{storage.name_of(str(path))}.tmp-{_WRITER}-{secrets.token_hex(4)}"
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{_WRITER}-{secrets.token_hex(4)}")


def staging_dir() -> Path:
    """Where files bound for an object store are built before their upload: ``<cache>/staging``."""
    folder = storage.cache_dir() / "staging"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


@dataclass(frozen=True)
class WrittenFile:
    """What a writer knows about the file it just wrote (``etag``: the object's, on an object store)."""

    path: Path | str
    rows: int
    bytes: int
    sha256: str
    mtime_ns: int | None
    etag: str | None = None

    def record(self, out: Path | str) -> dict[str, Any]:
        entry = {
            "path": storage.relative(self.path, storage.location(out)),
            "rows": self.rows,
            "bytes": self.bytes,
            "sha256": self.sha256,
            "mtime_ns": self.mtime_ns,
        }
        if self.etag is not None:
            entry["etag"] = self.etag
        return entry


class _HashingFile:
    """A binary file that hashes what is written to it (Parquet writes sequentially)."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "wb")  # noqa: SIM115 - closed by close()
        self._h = hashlib.sha256()
        self.size = 0
        self.closed = False

    def write(self, data: Any) -> int:
        mv = memoryview(data)
        self._h.update(mv)
        self.size += mv.nbytes
        return self._fh.write(mv)

    def flush(self) -> None:
        self._fh.flush()

    def tell(self) -> int:
        return self.size

    def writable(self) -> bool:
        return True

    def readable(self) -> bool:
        return False

    def seekable(self) -> bool:
        return False

    def fsync_close(self) -> str:
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self.closed = True
        return self._h.hexdigest()

    def close(self) -> None:
        if not self.closed:
            self._fh.close()
            self.closed = True


def _finish(tmp: Path, path: Path | str, fault: str = "rename") -> storage.Stat:
    """Put the complete temporary in place: a rename (local) or one upload (object store)."""
    fault_point(fault)
    if storage.is_uri(path):
        return storage.upload(tmp, str(path))
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    st = os.stat(path)
    return storage.Stat(size=st.st_size, mtime_ns=st.st_mtime_ns)


def write_parquet_atomic(
    path: Path | str, schema: pa.Schema, tables: Iterable[pa.Table], fault: str = "rename"
) -> WrittenFile:
    """Write ``tables`` (one row group each) to ``path`` via a writer-unique temporary, fsync, rename
    (for a URI: upload of the complete temporary).

    Returns what was written (rows, bytes, sha256 of the bytes as written, mtime, ETag). On any
    exception (including ``KeyboardInterrupt``) nothing is left behind: neither ``path`` (unless it
    existed before, untouched) nor the temporary.
    """
    path = storage.location(path)
    if isinstance(path, Path):
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    n = 0
    sink = _HashingFile(tmp)
    try:
        if fault == "rename":
            fault_point("shard_temp")
        with pq.ParquetWriter(pa.PythonFile(sink, mode="w"), schema, **PARQUET_OPTIONS) as writer:
            for table in tables:
                writer.write_table(table.replace_schema_metadata(schema.metadata))
                n += table.num_rows
                if fault == "rename":
                    fault_point("row_group")
            if n == 0:
                writer.write_table(schema.empty_table())
        if fault == "rename":
            fault_point("fsync")
        digest = sink.fsync_close()
        size = sink.size
        st = _finish(tmp, path, fault)
    finally:
        sink.close()
        if tmp.exists():
            tmp.unlink()
    return WrittenFile(path=path, rows=n, bytes=size, sha256=digest, mtime_ns=st.mtime_ns, etag=st.etag)


def atomic_write_bytes(path: Path | str, data: bytes, fault: str | None = None) -> WrittenFile:
    """Write ``data`` to ``path`` atomically (writer-unique temporary, fsync, rename, dir fsync; for
    a URI one PUT of the complete bytes). ``fault`` names the fault points ``<fault>_temp`` and
    ``<fault>_rename`` (crash tests)."""
    path = storage.location(path)
    digest = hashlib.sha256(data).hexdigest()
    if not isinstance(path, Path):
        if fault:
            fault_point(f"{fault}_temp")
            fault_point(f"{fault}_rename")
        st = storage.put_bytes(path, data)
        return WrittenFile(path=path, rows=0, bytes=len(data), sha256=digest, mtime_ns=st.mtime_ns, etag=st.etag)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fault:
                fault_point(f"{fault}_temp")
            os.fsync(fh.fileno())
        st = _finish(tmp, path, f"{fault}_rename" if fault else "")
    finally:
        if tmp.exists():
            tmp.unlink()
    return WrittenFile(path=path, rows=0, bytes=len(data), sha256=digest, mtime_ns=st.mtime_ns)


def _with_meta(schema: pa.Schema, meta: dict[str, Any]) -> pa.Schema:
    return schema.with_metadata({META_KEY: json.dumps(meta, sort_keys=True).encode()})


def shard_codecs(meta: dict[str, Any]) -> dict[str, str]:
    """The codec of each depth blob column of a shard from its metadata: its ``codecs`` key, else
    (a shard written before codecs were selectable) PNG-16 for both."""
    codecs = meta.get("codecs") if isinstance(meta.get("codecs"), dict) else {}
    return {col: canonical_codec(codecs.get(col, DEFAULT_CODEC)) for col in BLOB_CODEC_COLUMNS}


def write_shard(
    path: Path | str,
    rows: Iterable[dict[str, Any]],
    meta: dict[str, Any],
    row_group_rows: int = 24,
    codecs: dict[str, str] | None = None,
) -> WrittenFile:
    """Stream label rows (``ImageRecord.label_row()`` dicts) into ``path`` atomically.

    Each row must have exactly the label columns of the schema (a misspelt or missing field is a
    :class:`~labelgen.manifests.records.SchemaError`, before anything is renamed into place).
    Rows are written one row group at a time, so memory is bounded by ``row_group_rows`` rows.

    ``codecs`` (column -> codec of ``labelgen.manifests.codec``) is recorded in the metadata;
    by default ``depth`` is in the ``output.depth_codec`` and ``lidar_depth`` in the
    ``output.lidar_codec`` of ``meta["config"]`` (the config the pipeline encoded with; PNG-16 where
    it has no such key: a config from before the key existed).
    """
    if codecs is None:
        output = (meta.get("config") or {}).get("output") or {}
        codecs = {
            "depth": output.get("depth_codec", DEFAULT_CODEC),
            "lidar_depth": output.get("lidar_codec", DEFAULT_CODEC),
        }
    codecs = {col: canonical_codec(codecs.get(col, DEFAULT_CODEC)) for col in BLOB_CODEC_COLUMNS}
    full_meta = {
        "schema_version": SCHEMA_VERSION,
        "metrics_version": METRICS_VERSION,
        "labelgen_version": __version__,
        "kind": "labels",
        **meta,
        # what the blobs are in: the legacy key names the depth column's codec
        "codec": CODEC if codecs["depth"] == DEFAULT_CODEC else CODEC_IDS[codecs["depth"]],
        "codecs": codecs,
        "units": {**UNITS, **{col: codec_units(c) for col, c in codecs.items()}},
    }
    schema = _with_meta(shard_schema(), full_meta)

    def groups() -> Iterator[pa.Table]:
        group: list[dict[str, Any]] = []
        for row in rows:
            check_row(row, LABEL_FIELDS, "label")
            group.append(row)
            if len(group) >= row_group_rows:
                yield _table(group, schema)
                group = []
        if group:
            yield _table(group, schema)

    return write_parquet_atomic(path, schema, groups())


_VERDICT_ROW_FIELDS = tuple(c.name for c in VERDICT_COLUMNS)


def write_verdicts(path: Path | str, rows: Iterable[dict[str, Any]], meta: dict[str, Any]) -> WrittenFile:
    """Write one scene's verdict table (key + accepted, reasons, patterns) atomically."""
    rows = list(rows)
    for row in rows:
        check_row(row, _VERDICT_ROW_FIELDS, "verdict")
    full_meta = {"schema_version": SCHEMA_VERSION, "labelgen_version": __version__, "kind": "verdicts", **meta}
    schema = _with_meta(verdict_schema(), full_meta)
    return write_parquet_atomic(path, schema, [_table(rows, schema)] if rows else [], fault="verdicts_rename")


def _table(rows: list[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pydict({name: [row[name] for row in rows] for name in schema.names}, schema=schema)


@dataclass
class ShardInfo:
    path: Path | str
    meta: dict[str, Any]
    rows: int


def read_shard_info(path: Path | str) -> ShardInfo:
    """The labelgen metadata and row count of a shard or verdict table (reads only the footer)."""
    path = storage.location(path)
    try:
        with storage.open_input(path) as fh:
            pf = pq.ParquetFile(fh)
            schema, num_rows = pf.schema_arrow, pf.metadata.num_rows
    except (OSError, pa.ArrowException) as exc:
        raise BuildFolderError(f"{path}: not a readable Parquet file ({exc})") from None
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise BuildFolderError(f"{path}: not a labelgen shard (no 'labelgen' key in the Parquet metadata)")
    return ShardInfo(path=path, meta=json.loads(raw), rows=num_rows)


def _writer_of(tmp: Path) -> str | None:
    m = re.search(r"\.tmp-(.+)-[0-9a-f]{8}$", tmp.name)
    return m.group(1) if m else None


def _dead_local_writer(writer: str | None) -> bool:
    """A writer of this host whose process is gone (a liveness test only ever on the same host)."""
    if writer is None:
        return False
    host, _, pid = writer.rpartition("-")
    if host != _WRITER.rpartition("-")[0] or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except OSError:  # exists but not ours
        return False
    return False


def clean_stale_temporaries(folder: Path | str, max_age_s: float = STALE_TEMP_AGE_S, all_writers: bool = False) -> int:
    """Remove temporaries of this writer (host and process), of dead processes of this host, and
    of other writers only when older than ``max_age_s`` (or all of them with ``all_writers``, as
    ``labelgen clean`` does); returns how many were removed. Writers on other hosts (a shared
    filesystem) are never tested for liveness: only their age counts. An object-store folder holds
    no temporaries (nothing is uploaded before it is complete): the local staging folder is cleaned
    by the same rules instead."""
    n = 0
    folder = staging_dir() if storage.is_uri(folder) else Path(folder)
    if not folder.is_dir():
        return 0
    now = time.time()
    for tmp in folder.glob(".*.tmp-*"):
        writer = _writer_of(tmp)
        mine = writer == _WRITER or _dead_local_writer(writer)
        try:
            old = now - tmp.stat().st_mtime > max_age_s
        except FileNotFoundError:
            continue
        if mine or old or all_writers:
            tmp.unlink(missing_ok=True)
            n += 1
    return n
