"""Writing and inspecting Parquet shards (one per scene), atomically.

Public: :func:`shard_path`, :func:`write_shard`, :func:`read_shard_info`, :func:`file_sha256`,
:func:`clean_stale_temporaries`, :class:`ShardInfo`.

A shard is written to a temporary name in the same folder, fsynced, and renamed: a shard that
exists is complete. Its Parquet key-value metadata (key ``labelgen``) records the schema version,
codec, units, labelgen version, config hash, dataset/split/scene and model identity, so the
manifest can be rebuilt from the shards alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from labelgen import __version__
from labelgen.errors import BuildFolderError
from labelgen.manifests.schema import CODEC, SCHEMA_VERSION, shard_schema

__all__ = [
    "ShardInfo",
    "shard_path",
    "write_shard",
    "write_parquet_atomic",
    "read_shard_info",
    "file_sha256",
    "clean_stale_temporaries",
    "META_KEY",
]

META_KEY = b"labelgen"
_SAFE = re.compile(r"[^A-Za-z0-9._+-]")
PARQUET_OPTIONS: dict[str, Any] = {
    "compression": "zstd",
    "use_dictionary": ["dataset", "split", "scene", "camera"],
    "write_statistics": True,
}
UNITS = {"depth": "m (png16: value/256)", "lidar_depth": "m (png16: value/256)", "timestamp_us": "us", "K": "px"}


def shard_path(out: Path, scene: str) -> Path:
    """``OUT/shards/<scene>.parquet`` (scene ids are made filesystem-safe)."""
    return Path(out) / "shards" / f"{_SAFE.sub('_', scene)}.parquet"


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_parquet_atomic(path: Path, schema: pa.Schema, tables: Iterable[pa.Table]) -> int:
    """Write ``tables`` (one row group each) to ``path`` via a temporary name, fsync, rename.

    Returns the row count. On any exception nothing is left behind: neither ``path`` (unless it
    existed before, untouched) nor the temporary. The shard writer and ``--refilter`` use it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    n = 0
    try:
        with pq.ParquetWriter(tmp, schema, **PARQUET_OPTIONS) as writer:
            for table in tables:
                writer.write_table(table.replace_schema_metadata(schema.metadata))
                n += table.num_rows
            if n == 0:
                writer.write_table(schema.empty_table())
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:  # make the rename durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:  # pragma: no cover - platforms without directory fsync
        pass
    return n


def write_shard(path: Path, rows: Iterable[dict[str, Any]], meta: dict[str, Any], row_group_rows: int = 24) -> int:
    """Stream ``rows`` (dicts keyed by column) into ``path`` atomically; returns the row count.

    Rows are written one row group at a time, so memory is bounded by ``row_group_rows`` rows.
    """
    full_meta = {
        "schema_version": SCHEMA_VERSION,
        "codec": CODEC,
        "units": UNITS,
        "labelgen_version": __version__,
        **meta,
    }
    schema = shard_schema().with_metadata({META_KEY: json.dumps(full_meta, sort_keys=True).encode()})

    def groups() -> Iterator[pa.Table]:
        group: list[dict[str, Any]] = []
        for row in rows:
            group.append(row)
            if len(group) >= row_group_rows:
                yield _table(group, schema)
                group = []
        if group:
            yield _table(group, schema)

    return write_parquet_atomic(path, schema, groups())


def _table(rows: list[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pydict({name: [row.get(name) for row in rows] for name in schema.names}, schema=schema)


@dataclass
class ShardInfo:
    path: Path
    meta: dict[str, Any]
    rows: int


def read_shard_info(path: Path) -> ShardInfo:
    """The labelgen metadata and row count of a shard (reads only the footer)."""
    pf = pq.ParquetFile(path)
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    if raw is None:
        raise BuildFolderError(f"{path}: not a labelgen shard (no 'labelgen' key in the Parquet metadata)")
    return ShardInfo(path=Path(path), meta=json.loads(raw), rows=pf.metadata.num_rows)


def clean_stale_temporaries(shards_dir: Path) -> int:
    """Remove temporaries left by a killed build; returns how many were removed."""
    n = 0
    if Path(shards_dir).is_dir():
        for tmp in Path(shards_dir).glob(".*.parquet.tmp-*"):
            tmp.unlink(missing_ok=True)
            n += 1
    return n
