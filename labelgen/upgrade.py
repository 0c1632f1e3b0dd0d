"""``labelgen upgrade OUT``: bring a build folder to the current schema from its stored files, no model.

Public: :func:`upgrade_build`, :func:`transcode_build`, :func:`folder_schema_version`.

* Schema version 1 (verdict columns inside the shards, no ``verdicts/`` or ``records/``): each
  shard is rewritten without its verdict columns (every other column, the depth blobs included,
  copied value for value), its verdicts move into ``OUT/verdicts/<name>.parquet`` unchanged, a
  record is written for it, and the manifest is rebuilt. A version-1 folder has no label hash, so
  a later ``labelgen build`` into it relabels its scenes; reading, auditing, verifying and
  re-judging (``labelgen build --out OUT --refilter``) work at once.
* Current schema: nothing to do (said so), unless a scene's metrics are older than
  ``METRICS_VERSION`` (:func:`upgrade_metrics`): the metrics added since are recomputed from the
  stored labels and the scene is re-judged, no model run (see the section at the end of this module
  for what is approximate). ``labelgen build`` does the same for such a scene instead of relabelling it.
* ``--depth-codec X`` (:func:`transcode_build`, after any schema upgrade): every shard whose
  ``depth`` column is in another codec is rewritten with its dense labels re-encoded in ``X``
  (``labelgen.manifests.codec``), every other column copied value for value, and its record and
  the manifest are updated; label and verdict hashes stay (the codec is an encoding, not part of
  the label hash) and no model runs. Between ``png16``, ``jpegls`` and ``jpegxl`` this is exact
  (the same uint16 values); into ``log16`` or ``lerc`` the labels move by at most that codec's
  bound (plus the source codec's, against the labels before their first encoding). An
  interrupted run leaves every shard readable in one codec or the other; re-running finishes it.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from labelgen import align
from labelgen.config import verdict_hash
from labelgen.errors import LabelgenError
from labelgen.filters.metrics import stored_fit_metrics
from labelgen.filters.rules import RULE_INPUTS, thresholds_for
from labelgen.manifests.codec import CodecError, check_codec, decode_depth, encode_depth
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.records import Metrics
from labelgen.manifests.schema import KEY, LABEL_FIELDS, METRIC_NAMES, METRICS_VERSION, SCHEMA_VERSION, VERDICT_FIELDS
from labelgen.manifests.shards import (
    META_KEY,
    clean_stale_temporaries,
    file_sha256,
    read_shard_info,
    shard_codecs,
    shard_path,
    write_shard,
)
from labelgen.manifests.store import file_matches, iter_records, write_record, write_scene_verdicts
from labelgen.rejudge import rules_identity
from labelgen.scene_task import judge_columns, verdict_meta
from labelgen.text import plural

__all__ = [
    "upgrade_build",
    "transcode_build",
    "folder_schema_version",
    "upgrade_metrics",
    "upgrade_scene_metrics",
    "metrics_outdated",
    "record_metrics_version",
]


def _meta(path: Path) -> dict[str, Any]:
    raw = (pq.ParquetFile(path).schema_arrow.metadata or {}).get(META_KEY)
    if raw is None:
        raise LabelgenError(f"{path}: not a labelgen shard (no 'labelgen' key in the Parquet metadata); move it away")
    return json.loads(raw)


def folder_schema_version(out: Path) -> int | None:
    """The schema version of the folder's shards (``None`` when it has none)."""
    shards = sorted((Path(out) / "shards").glob("*.parquet"))
    versions = {_meta(p).get("schema_version") for p in shards}
    if len(versions) > 1:
        raise LabelgenError(f"{out}: shards of several schema versions {sorted(versions)}; rebuild the folder")
    return versions.pop() if versions else None


def _upgrade_v1_shard(out: Path, path: Path) -> str:
    meta = _meta(path)
    scene = meta.get("scene")
    if not scene:
        raise LabelgenError(f"{path}: version-1 shard without a scene id in its metadata; rebuild it")
    table = pq.read_table(path)
    names = table.column_names
    label = {
        name: (table.column(name).to_pylist() if name in names else [None] * table.num_rows) for name in LABEL_FIELDS
    }
    rows = [{name: label[name][i] for name in LABEL_FIELDS} for i in range(table.num_rows)]
    dataset = meta.get("dataset")
    filt = (meta.get("config") or {}).get("filter") or {}
    thresholds = thresholds_for(filt, dataset)
    vh = verdict_hash(thresholds, rules_identity())
    label_meta = {k: v for k, v in meta.items() if k not in ("schema_version", "codec", "units", "labelgen_version")}
    label_sha = f"v1:{meta.get('config_sha256', '')}"
    label_meta.update(label_sha256=label_sha, upgraded_from_schema=1)
    new_path = shard_path(out, scene)
    written = write_shard(
        new_path,
        rows,
        label_meta,
        row_group_rows=max(1, (meta.get("config") or {}).get("output", {}).get("row_group_rows", 24)),
    )
    if new_path != path:
        path.unlink()
    verdict_rows = [
        {
            **{k: label[k][i] for k in KEY},
            **{k: (table.column(k)[i].as_py() if k in names else None) for k in VERDICT_FIELDS},
        }
        for i in range(table.num_rows)
    ]
    for row in verdict_rows:
        row["accepted"] = bool(row["accepted"])
        row["reasons"] = list(row["reasons"] or [])
        row["patterns"] = list(row["patterns"] or [])
    errors = [e is not None for e in label["error"]]
    verdicts = write_scene_verdicts(out, scene, verdict_rows, errors, verdict_meta(thresholds, vh, label_sha))
    write_record(
        out,
        {
            "scene": scene,
            "status": "built",
            "dataset": dataset,
            "split": meta.get("split"),
            "label_sha256": label_sha,
            "schema_version": SCHEMA_VERSION,
            "metrics_version": meta.get("metrics_version", 1),
            "upgraded_from_schema": 1,
            "shard": {**written.record(out), "errors": sum(errors)},
            "verdicts": verdicts,
        },
    )
    return scene


def upgrade_build(out: Path, depth_codec: str | None = None) -> str:
    """Upgrade ``out`` in place, then (``depth_codec``) transcode its dense labels; returns a
    one-line summary."""
    out = Path(out)
    if depth_codec is not None:
        check_codec(depth_codec)  # an unknown or unavailable codec fails before anything is written
    if not (out / "shards").is_dir():
        raise LabelgenError(f"{out}: no shards/ folder; is this a labelgen build folder?")
    version = folder_schema_version(out)
    if version is None:
        raise LabelgenError(f"{out}/shards: no shards to upgrade")
    if version == SCHEMA_VERSION:
        summary = f"{out}: already at schema version {SCHEMA_VERSION}"
        if any(metrics_outdated(r) for r in iter_records(out)):
            summary += "; " + upgrade_metrics(out)
        elif depth_codec is None:
            return summary + "; nothing to do"
        if depth_codec is not None:
            summary += "; " + transcode_build(out, depth_codec)
        return summary
    summary = _upgrade_schema(out, version)
    if depth_codec is not None:
        summary += "; " + transcode_build(out, depth_codec)
    return summary


def _upgrade_schema(out: Path, version: Any) -> str:
    if version != 1:
        raise LabelgenError(f"{out}: schema version {version!r} cannot be upgraded by this labelgen; rebuild it")
    for sub in ("shards", "verdicts", "records"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(out / sub)
    scenes = [
        _upgrade_v1_shard(out, p)
        for p in sorted((out / "shards").glob("*.parquet"))
        if _meta(p).get("schema_version") == 1
    ]
    write_manifest(out, build_manifest(out))
    return (
        f"upgraded {plural(len(scenes), 'scene')} from schema version 1 to {SCHEMA_VERSION} (blobs copied, verdicts kept, "
        "no model run); a later `labelgen build` into this folder relabels its scenes (version 1 had no label hash)"
    )


# -- transcoding the dense labels ------------------------------------------------------------------
_WRITER_KEYS = ("codec", "codecs", "units")  # write_shard records these from the codecs it is given


def _label_rows(path: Path, batch_rows: int) -> Iterator[dict[str, Any]]:
    """A shard's rows with every current label field (a column the shard predates reads as null),
    a batch of ``batch_rows`` at a time."""
    pf = pq.ParquetFile(path)
    names = pf.schema_arrow.names
    for batch in pf.iter_batches(batch_size=batch_rows):
        cols = {name: batch.column(name).to_pylist() for name in batch.schema.names}
        for i in range(batch.num_rows):
            yield {name: (cols[name][i] if name in names else None) for name in LABEL_FIELDS}


def _transcoded_rows(path: Path, target: str, source: str, batch_rows: int) -> Iterator[dict[str, Any]]:
    for row in _label_rows(path, batch_rows):
        blob = row["depth"]
        if blob is not None:
            try:
                row["depth"] = encode_depth(decode_depth(blob, source), target)
            except CodecError as exc:
                where = f"scene {row['scene']} frame {row['frame_index']} {row['camera']}"
                raise LabelgenError(f"{path}: depth of {where} does not decode ({exc}); rebuild the scene") from None
        yield row


def _refresh_record(out: Path, rec: dict[str, Any], path: Path) -> None:
    """Point the record's shard entry at the file as it is now (a shard already transcoded by an
    interrupted run whose record was not rewritten)."""
    st = os.stat(path)
    rec["shard"] = {
        **rec["shard"],
        "bytes": st.st_size,
        "sha256": file_sha256(path),
        "mtime_ns": st.st_mtime_ns,
    }
    write_record(out, rec)


def transcode_build(out: Path, depth_codec: str) -> str:
    """Re-encode the ``depth`` blobs of every built scene of ``out`` in ``depth_codec`` (no model);
    returns a one-line summary. See the module docstring."""
    out = Path(out)
    target = check_codec(depth_codec)
    clean_stale_temporaries(out / "shards")
    clean_stale_temporaries(out / "records")
    done = already = 0
    sources: set[str] = set()
    for rec in list(iter_records(out)):
        if rec.get("status") != "built" or not rec.get("shard"):
            continue
        path = out / rec["shard"]["path"]
        meta = read_shard_info(path).meta
        source = shard_codecs(meta)["depth"]
        if source == target:
            if not file_matches(out, rec["shard"]):
                _refresh_record(out, rec, path)
            already += 1
            continue
        new_meta = copy.deepcopy({k: v for k, v in meta.items() if k not in _WRITER_KEYS})
        output = (new_meta.get("config") or {}).get("output")
        if isinstance(output, dict):
            output["depth_codec"] = target
        new_meta["transcoded_from"] = {"depth": source}
        rows_per_group = ((meta.get("config") or {}).get("output") or {}).get("row_group_rows", 24)
        codecs = {**shard_codecs(meta), "depth": target}
        written = write_shard(
            path,
            _transcoded_rows(path, target, source, max(1, rows_per_group)),
            new_meta,
            row_group_rows=max(1, rows_per_group),
            codecs=codecs,
        )
        rec["shard"] = {**rec["shard"], **written.record(out)}
        write_record(out, rec)
        sources.add(source)
        done += 1
    write_manifest(out, build_manifest(out))
    if not done:
        return f"{out}: every scene's depth is already in {target} ({plural(already, 'scene')}); nothing to transcode"
    return (
        f"transcoded the depth of {plural(done, 'scene')} from {', '.join(sorted(sources))} to {target} "
        f"({already} already in {target}; no model run, label and verdict hashes unchanged)"
    )


# -- metrics of an older labelgen ---------------------------------------------------------------------
# A build whose records carry an older metrics_version lacks the metrics added since. They are
# recomputed from its stored blobs (labelgen.filters.metrics.stored_fit_metrics: the stored depth is
# scale * model + shift at the mask pixels, so the model depth is known up to that affine map, which
# is all the fit checks need), the shard is rewritten with every other column copied value for value,
# and the scene is re-judged. No model runs; label hashes are unchanged.
_OLD_WRITER_KEYS = ("schema_version", "metrics_version", "labelgen_version", "kind", "codec", "codecs", "units")


def record_metrics_version(rec: dict[str, Any]) -> int:
    """The metrics version a built scene's record was written with (1 before the key existed)."""
    version = rec.get("metrics_version")
    return version if isinstance(version, int) else 1


def metrics_outdated(rec: dict[str, Any]) -> bool:
    """Whether a built scene's metrics are older than this labelgen's (``labelgen upgrade`` brings them up)."""
    return rec.get("status") == "built" and record_metrics_version(rec) < METRICS_VERSION


def stored_long_side(meta: dict[str, Any]) -> int:
    """The ``[output] label_long_side`` a shard was written with (0: labels at full resolution)."""
    value = (((meta.get("config") or {}).get("output")) or {}).get("label_long_side") or 0
    return int(value)


def _fit_of(meta: dict[str, Any]) -> Any:
    """The build's alignment method as a ``fit(d, l)`` (an old shard without one: plain ROE, the
    default of the labelgen that wrote it)."""
    cfg = ((meta.get("config") or {}).get("align")) or {}
    return align.fitter(cfg.get("method", "roe"), cfg.get("trunc"), cfg.get("min_points", 2))


def _upgraded_rows(path: Path, meta: dict[str, Any], batch_rows: int) -> Iterator[dict[str, Any]]:
    codecs = shard_codecs(meta)
    fit = _fit_of(meta)
    for row in _label_rows(path, batch_rows):
        row["mask_source"] = row.get("mask_source") or "unknown"
        if row["error"] is None and row["depth"] is not None and row["lidar_depth"] is not None:
            where = f"scene {row['scene']} frame {row['frame_index']} {row['camera']}"
            try:
                aligned = decode_depth(row["depth"], codecs["depth"])
                lidar = decode_depth(row["lidar_depth"], codecs["lidar_depth"])
            except CodecError as exc:
                raise LabelgenError(f"{path}: a blob of {where} does not decode ({exc}); rebuild the scene") from None
            values = stored_fit_metrics(aligned, lidar, row["shift"] or 0.0, fit)
            row.update(Metrics.from_mapping({**{k: row[k] for k in METRIC_NAMES}, **values}).columns())
        yield row


def upgrade_scene_metrics(out: Path, rec: dict[str, Any], thresholds: dict[str, float] | None = None) -> dict[str, Any]:
    """Recompute one scene's new metrics from its stored blobs, rewrite its shard (other columns
    copied), re-judge it under ``thresholds`` (default: those its verdicts were judged with, the keys
    added since at their packaged defaults) and write its record. Returns the new record."""
    if isinstance(out, str) and "://" in out:
        raise LabelgenError(
            f"{out}: scene {rec.get('scene')!r} has metrics of an older labelgen; upgrading them in an object store "
            "is not supported: copy the build to a local folder, run `labelgen upgrade` there and upload it back"
        )
    out = Path(out)
    path = out / rec["shard"]["path"]
    meta = read_shard_info(path).meta
    long_side = stored_long_side(meta)
    if long_side:
        # the metrics are defined at full resolution (what a fresh build computes them at); labels
        # stored at a reduced size no longer hold those pixels, so recomputing would change them
        raise LabelgenError(
            f"{path}: scene {rec.get('scene')!r} has metrics of an older labelgen and its labels are stored at "
            f"label_long_side = {long_side}, not at full resolution, so they cannot be recomputed from the "
            "stored labels; run `labelgen build` with the build's options on this folder (it relabels these "
            "scenes with the model)"
        )
    dataset = rec.get("dataset") or meta.get("dataset")
    if thresholds is None:
        recorded = (rec.get("verdicts") or {}).get("thresholds")
        name = dataset or "default"
        thresholds = thresholds_for({name: recorded} if isinstance(recorded, dict) else {}, name, datasets=[name])
    vh = verdict_hash(thresholds, rules_identity())
    rows_per_group = max(1, ((meta.get("config") or {}).get("output") or {}).get("row_group_rows", 24))
    new_meta = copy.deepcopy({k: v for k, v in meta.items() if k not in _OLD_WRITER_KEYS})
    new_meta["upgraded_from_metrics"] = record_metrics_version(rec)
    columns: dict[str, list[Any]] = {k: [] for k in (*KEY, "error", *RULE_INPUTS)}

    def rows() -> Iterator[dict[str, Any]]:
        for row in _upgraded_rows(path, meta, rows_per_group):
            for k in columns:
                columns[k].append(row.get(k))
            yield row

    written = write_shard(path, rows(), new_meta, row_group_rows=rows_per_group, codecs=shard_codecs(meta))
    verdict_rows = judge_columns(columns, thresholds)
    errors = [e is not None for e in columns["error"]]
    verdicts = write_scene_verdicts(
        out, rec["scene"], verdict_rows, errors, verdict_meta(thresholds, vh, rec.get("label_sha256"))
    )
    rec = {
        **rec,
        "metrics_version": METRICS_VERSION,
        "upgraded_from_metrics": record_metrics_version(rec),
        "shard": {**rec["shard"], **written.record(out), "errors": sum(errors)},
        "verdicts": verdicts,
    }
    write_record(out, rec)
    return rec


def upgrade_metrics(out: Path) -> str:
    """Bring every built scene of ``out`` whose metrics are older to ``METRICS_VERSION`` (no model);
    returns a one-line summary (see :func:`upgrade_scene_metrics`)."""
    out = Path(out)
    for sub in ("shards", "verdicts", "records"):
        clean_stale_temporaries(out / sub)
    todo = [r for r in iter_records(out) if metrics_outdated(r)]
    if not todo:
        return f"metrics already at version {METRICS_VERSION}"
    versions = sorted({record_metrics_version(r) for r in todo})
    for rec in todo:
        upgrade_scene_metrics(out, rec)
    write_manifest(out, build_manifest(out))
    return (
        f"recomputed the metrics of {plural(len(todo), 'scene')} from their stored labels (metrics version "
        f"{', '.join(map(str, versions))} -> {METRICS_VERSION}; no model run, labels unchanged, mask_source "
        "'unknown') and re-judged them with their thresholds plus the new rules' defaults; "
        "`labelgen build --out OUT --refilter` applies the current default thresholds"
    )
