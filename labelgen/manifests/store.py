"""A build folder: per-scene records, label shards and verdict tables, read together.

Public: :func:`record_path`, :func:`write_record`, :func:`read_record`, :func:`iter_records`,
:func:`write_scene`, :func:`verdict_summary`, :func:`read_scene`, :func:`read_build`,
:func:`file_matches`, :func:`check_schema`, :class:`FolderSchemaError`, ``RECORDS_DIR``.

Layout (see ``docs/schema.md``)::

    OUT/shards/<name>.parquet    label rows of one scene (blobs, geometry, alignment, metrics)
    OUT/verdicts/<name>.parquet  the scene's verdicts: (scene, frame_index, camera) -> accepted, reasons, patterns
    OUT/records/<name>.json      what was written: sizes, sha256 and mtimes of both files, the label
                                 and verdict hashes, the counts; or the scene's failure
    OUT/manifest.json            written from the records, never by re-hashing files

A record is written last, after the files it describes are complete, so a scene is done exactly
when its record exists and matches its files. ``name`` is :func:`shard_name` of the scene id.

``out`` may be a local folder or an object-store URI (:mod:`labelgen.storage`); on a store, a
record's file entries carry the object's ETag, which stands in for the mtime when files are matched.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from labelgen import __version__, storage
from labelgen.errors import LabelgenError
from labelgen.manifests.records import SchemaError
from labelgen.manifests.schema import (
    KEY,
    LABEL_FIELDS,
    METRIC_NAMES,
    METRICS_VERSION,
    READABLE_SCHEMA_VERSIONS,
    SCHEMA_VERSION,
    VERDICT_FIELDS,
    column,
)
from labelgen.manifests.shards import (
    META_KEY,
    WrittenFile,
    atomic_write_bytes,
    shard_name,
    shard_path,
    verdict_path,
    write_shard,
    write_verdicts,
)

__all__ = [
    "RECORDS_DIR",
    "FolderSchemaError",
    "record_path",
    "write_record",
    "read_record",
    "iter_records",
    "write_scene",
    "write_failure",
    "write_scene_verdicts",
    "verdict_summary",
    "read_scene",
    "read_build",
    "file_matches",
    "check_schema",
]

RECORDS_DIR = "records"


class FolderSchemaError(LabelgenError, ValueError):
    """The folder was written by another schema version; the message names the upgrade command."""


def record_path(out: Path | str, scene: str) -> Path | str:
    return storage.join(storage.location(out), RECORDS_DIR, f"{shard_name(scene)}.json")


def write_record(out: Path | str, record: dict[str, Any]) -> Path | str:
    """Write a scene record atomically (``OUT/records/<name>.json``)."""
    path = record_path(out, record["scene"])
    atomic_write_bytes(path, (json.dumps(record, indent=1, sort_keys=True) + "\n").encode(), fault="record")
    return path


def read_record(out: Path | str, scene: str) -> dict[str, Any] | None:
    """The record of ``scene``, or ``None`` when there is none (or it is unreadable)."""
    try:
        rec = json.loads(storage.read_bytes(record_path(out, scene)))
    except (FileNotFoundError, NotADirectoryError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("scene") == scene else None


def iter_records(out: Path | str) -> Iterator[dict[str, Any]]:
    """Every readable record of the folder, sorted by file name. An unreadable record raises
    :class:`LabelgenError` naming it (it is never silently dropped)."""
    folder = storage.join(storage.location(out), RECORDS_DIR)
    for name in storage.list_names(folder, ".json"):
        path = storage.join(folder, name)
        try:
            rec = json.loads(storage.read_bytes(path))
        except FileNotFoundError:  # removed since the listing (e.g. by `labelgen clean`)
            continue
        except ValueError as exc:
            raise LabelgenError(
                f"{path}: scene record is not valid JSON ({exc}); delete it and re-run the build to redo the scene"
            ) from None
        if not isinstance(rec, dict) or "scene" not in rec:
            raise LabelgenError(f"{path}: not a labelgen scene record; delete it and re-run the build")
        yield rec


def file_matches(out: Path | str, entry: dict[str, Any] | None) -> bool:
    """Whether the file a record entry describes exists with the recorded size and mtime (on an
    object store: size and ETag, where the entry has one)."""
    if not entry:
        return False
    out = storage.location(out)
    if isinstance(out, Path):
        try:
            st = os.stat(out / entry["path"])
        except (OSError, KeyError):
            return False
        return st.st_size == entry.get("bytes") and st.st_mtime_ns == entry.get("mtime_ns")
    try:
        sst = storage.stat(storage.join(out, entry["path"]))
    except KeyError:
        return False
    if sst is None or sst.size != entry.get("bytes"):
        return False
    if entry.get("etag") is not None:
        return sst.etag == entry["etag"]
    return sst.mtime_ns == entry.get("mtime_ns")


def verdict_summary(rows: Iterable[dict[str, Any]], errors: Iterable[bool]) -> dict[str, Any]:
    """Counts of one scene's verdicts: accepted, rejected, errors, per pattern and per rule."""
    patterns: Counter[str] = Counter()
    rules: Counter[str] = Counter()
    n_acc = n_rej = n_err = 0
    for row, err in zip(rows, errors):
        if err:
            n_err += 1
        elif row["accepted"]:
            n_acc += 1
        else:
            n_rej += 1
            patterns.update(row["patterns"])
            rules.update(row["reasons"])
    return {
        "accepted": n_acc,
        "rejected": n_rej,
        "errors": n_err,
        "patterns": dict(sorted(patterns.items(), key=lambda kv: str(kv[0]))),
        "rules": dict(sorted(rules.items(), key=lambda kv: str(kv[0]))),
    }


def write_scene_verdicts(
    out: Path | str,
    scene: str,
    verdict_rows: list[dict[str, Any]],
    errors: list[bool],
    verdict_meta: dict[str, Any],
) -> dict[str, Any]:
    """Write ``OUT/verdicts/<name>.parquet``; returns the record's ``verdicts`` entry."""
    out = storage.location(out)
    written = write_verdicts(verdict_path(out, scene), verdict_rows, {**verdict_meta, "scene": scene})
    return {
        **written.record(out),
        "verdict_sha256": verdict_meta.get("verdict_sha256"),
        "thresholds": verdict_meta.get("thresholds"),
        **verdict_summary(verdict_rows, errors),
    }


# Columns a judge needs from a scene's label rows (collected while the shard streams out).
_JUDGE_COLUMNS = (*KEY, "error", "scale", "shift", "points", "residual", "degenerate", *METRIC_NAMES)


def write_scene(
    out: Path | str,
    scene: str,
    rows: Iterable[dict[str, Any]],
    label_meta: dict[str, Any],
    verdict_meta: dict[str, Any],
    judge: Callable[[dict[str, list[Any]]], list[dict[str, Any]]] | None = None,
    row_group_rows: int = 24,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write one scene: label shard, then verdict table, then its record (in that order, each atomic).

    ``rows`` are label rows (``ImageRecord.label_row()``), streamed so memory stays bounded by a
    row group. With ``judge``, verdicts come from ``judge(columns)`` over the scene's key, error,
    alignment and metric columns; without it, each row also carries ``accepted``, ``reasons`` and
    ``patterns`` (popped before the label row is written). Returns the record.
    """
    out = storage.location(out)
    columns: dict[str, list[Any]] = {k: [] for k in _JUDGE_COLUMNS}
    given: list[dict[str, Any]] = []

    def label_rows() -> Iterator[dict[str, Any]]:
        for row in rows:
            if judge is None:
                verdict = {k: row.pop(k) for k in VERDICT_FIELDS if k in row}
                missing = [k for k in VERDICT_FIELDS if k not in verdict]
                if missing:
                    raise SchemaError(f"row of scene {scene!r} has no {', '.join(missing)} (verdict fields)")
                given.append({**{k: row.get(k) for k in KEY}, **verdict})
            for k in _JUDGE_COLUMNS:
                columns[k].append(row.get(k))
            yield row

    shard: WrittenFile = write_shard(
        shard_path(out, scene), label_rows(), {**label_meta, "scene": scene}, row_group_rows=row_group_rows
    )
    verdict_rows = given if judge is None else judge(columns)
    errors = [e is not None for e in columns["error"]]
    verdicts = write_scene_verdicts(out, scene, verdict_rows, errors, verdict_meta)
    record = {
        "scene": scene,
        "status": "built",
        "dataset": label_meta.get("dataset"),
        "split": label_meta.get("split"),
        "label_sha256": label_meta.get("label_sha256"),
        "metrics_version": METRICS_VERSION,
        "schema_version": SCHEMA_VERSION,
        "labelgen_version": __version__,
        "shard": {**shard.record(out), "errors": sum(errors)},
        "verdicts": verdicts,
        **(extra or {}),
    }
    write_record(out, record)
    return record


def write_failure(out: Path | str, scene: str, message: str, label_sha256: str | None, **extra: Any) -> dict[str, Any]:
    """Record that ``scene`` failed (durably, so every job's failures reach the final manifest).
    Files of an earlier successful build of the scene are left as they are but no longer count."""
    record = {
        "scene": scene,
        "status": "failed",
        "error": message,
        "label_sha256": label_sha256,
        "schema_version": SCHEMA_VERSION,
        "labelgen_version": __version__,
        **extra,
    }
    write_record(out, record)
    return record


# --- reading ---------------------------------------------------------------------------------


def check_schema(meta: dict[str, Any], path: Path | str, out: Path | str | None = None) -> None:
    """Refuse a file of another schema version with a message naming the upgrade command.

    ``out`` is the build folder the message names; by default the folder above ``path``'s
    (right for ``OUT/shards/*`` and ``OUT/verdicts/*``; pass it for ``OUT/manifest.json``)."""
    version = meta.get("schema_version")
    if version in READABLE_SCHEMA_VERSIONS:
        return
    path = storage.location(path)
    out = storage.parent_of(storage.parent_of(path)) if out is None else storage.location(out)
    if isinstance(version, int) and version < SCHEMA_VERSION:
        raise FolderSchemaError(
            f"{path}: written with labelgen schema version {version}, this labelgen reads version {SCHEMA_VERSION}; "
            f"run `labelgen upgrade {out}` (no model needed) to convert the folder"
        )
    raise FolderSchemaError(
        f"{path}: schema version {version!r} is not one this labelgen ({__version__}) reads "
        f"({', '.join(map(str, READABLE_SCHEMA_VERSIONS))}); upgrade labelgen"
    )


def _verdict_columns_for(label: pa.Table, vpath: Path | str) -> dict[str, pa.Array]:
    """The verdict columns of one scene, aligned row by row with its label table."""
    if isinstance(vpath, Path):
        vt = pq.read_table(vpath)
    else:
        with storage.open_input(vpath) as fh:
            vt = pq.read_table(fh)
    n = label.num_rows
    if vt.num_rows != n:
        raise LabelgenError(
            f"{vpath}: {vt.num_rows} verdict rows for {n} label rows; re-judge with `labelgen build --refilter`"
        )
    same = all(label.column(k).equals(vt.column(k)) for k in KEY if k in label.column_names)
    if same:
        return {k: vt.column(k) for k in VERDICT_FIELDS}
    # Same rows in another order: join on the key.
    index = {key: i for i, key in enumerate(zip(*(vt.column(k).to_pylist() for k in KEY)))}
    try:
        take = [index[key] for key in zip(*(label.column(k).to_pylist() for k in KEY))]
    except KeyError as exc:
        raise LabelgenError(
            f"{vpath}: no verdict for row {exc.args[0]}; re-judge with `labelgen build --refilter`"
        ) from None
    return {k: vt.column(k).take(pa.array(take)) for k in VERDICT_FIELDS}


def read_scene(out: Path | str, shard: Path | str, columns: Iterable[str] | None = None) -> pa.Table:
    """One scene's rows: the requested label columns plus any of ``accepted``, ``reasons``,
    ``patterns`` (joined from its verdict table). ``columns=None`` reads everything."""
    shard = storage.location(shard)
    if not isinstance(shard, Path):
        with storage.open_input(shard) as fh:
            return _read_scene(storage.location(out), shard, pq.ParquetFile(fh), columns)
    return _read_scene(storage.location(out), shard, pq.ParquetFile(shard), columns)


def _read_scene(out: Path | str, shard: Path | str, pf: pq.ParquetFile, columns: Iterable[str] | None) -> pa.Table:
    cols = list(LABEL_FIELDS + VERDICT_FIELDS) if columns is None else list(columns)
    unknown = [c for c in cols if c not in LABEL_FIELDS and c not in VERDICT_FIELDS]
    if unknown:
        raise KeyError(f"unknown column(s) {', '.join(unknown)}; columns: {', '.join(LABEL_FIELDS + VERDICT_FIELDS)}")
    want_verdict = [c for c in cols if c in VERDICT_FIELDS]
    label_cols = [c for c in cols if c in LABEL_FIELDS]
    read_cols = list(dict.fromkeys(label_cols + (list(KEY) if want_verdict else [])))
    meta = json.loads((pf.schema_arrow.metadata or {}).get(META_KEY, b"{}"))
    check_schema(meta, shard)
    table = pf.read(columns=[c for c in read_cols if c in pf.schema_arrow.names])
    for name in read_cols:
        if name not in table.column_names:
            # A nullable column added after the shard was written (no schema bump) reads as null.
            col = column(name)
            if col.required:
                raise LabelgenError(f"{shard}: required column {name!r} is missing; not a labelgen shard")
            table = table.append_column(pa.field(name, col.type), pa.nulls(table.num_rows, col.type))
    if want_verdict:
        vpath = storage.join(out, "verdicts", storage.name_of(shard))
        if not storage.exists(vpath):
            raise LabelgenError(
                f"{vpath}: missing verdict table for {shard.name}; re-judge with `labelgen build --out {out} --refilter`"
            )
        verdicts = _verdict_columns_for(table, vpath)
        for name in want_verdict:
            table = table.append_column(name, verdicts[name])
    return table.select(cols)


def read_build(
    out: Path | str, columns: Iterable[str] | None = None, shards: Iterable[Path | str] | None = None
) -> pa.Table:
    """All rows of a build folder (label columns joined with the current verdicts), shard by shard."""
    out = storage.location(out)
    if shards is None:
        paths = [storage.join(out, "shards", n) for n in storage.list_names(storage.join(out, "shards"), ".parquet")]
    else:
        paths = list(shards)
    cols = None if columns is None else list(columns)
    tables = [read_scene(out, p, cols) for p in paths]
    if not tables:
        from labelgen.manifests.schema import shard_schema, verdict_schema

        fields = [*shard_schema(), *[f for f in verdict_schema() if f.name in VERDICT_FIELDS]]
        schema = pa.schema(fields if cols is None else [f for f in fields if f.name in cols])
        return schema.empty_table() if cols is None else schema.empty_table().select(cols)
    return pa.concat_tables(tables)
