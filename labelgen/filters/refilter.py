"""``labelgen build --refilter``: re-apply filter thresholds to existing shards, no model run.

Public: :func:`refilter_build`, :func:`refilter_shard`.

Each shard is rewritten row group by row group (memory bounded by one row group): the verdict
columns ``accepted``, ``reasons`` and ``patterns`` are recomputed from the stored metric columns
with :func:`labelgen.filters.rules.evaluate`; every other column (depth blobs included) is copied
unchanged. The shard's metadata gets the new ``[filter]`` config and the matching config hash (so
a later ``labelgen build --config`` with the same config resumes instead of rebuilding), the new
shard replaces the old one atomically (temporary file, fsync, rename), and the manifest and
``OUT/config.toml`` are rewritten. Rows with an ``error`` keep their verdict (rejected, no reasons).
Only the ``[filter]`` part of ``cfg`` is applied; other settings need a rebuild.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labelgen.config import Config, config_from_dict, config_hash, dump_toml
from labelgen.errors import BuildFolderError
from labelgen.filters.rules import RULE_INPUTS, evaluate, thresholds_for
from labelgen.manifests.manifest import build_manifest, load_manifest, write_manifest
from labelgen.manifests.shards import META_KEY, clean_stale_temporaries, write_parquet_atomic

__all__ = ["refilter_build", "refilter_shard"]

_VERDICT = ("accepted", "reasons", "patterns")


def _verdict_columns(table: pa.Table, thresholds: dict[str, float], path: Path) -> tuple[pa.Table, int]:
    """``table`` with recomputed verdict columns; returns (table, number of rows whose verdict changed)."""
    n = table.num_rows
    errors = np.asarray([e is not None for e in table.column("error").to_pylist()], dtype=bool)
    metrics = {k: table.column(k).to_pylist() for k in RULE_INPUTS}
    missing = np.asarray([v is None for v in metrics["lidar_points"]], dtype=bool) & ~errors
    if missing.any():
        raise BuildFolderError(
            f"{path}: {int(missing.sum())} rows without an error have no metric columns (the shard was built "
            "before labelgen computed metrics); rebuild it with `labelgen build ... --overwrite`"
        )
    v = evaluate(metrics, thresholds)
    accepted = v.accepted & ~errors
    reasons = [[] if errors[i] else v.reasons(i) for i in range(n)]
    patterns = [[] if errors[i] else v.pattern_list(i) for i in range(n)]
    old = (
        table.column("accepted").to_pylist(),
        table.column("reasons").to_pylist(),
        table.column("patterns").to_pylist(),
    )
    changed = sum(
        (bool(a), list(r or []), list(p or [])) != (bool(accepted[i]), reasons[i], patterns[i])
        for i, (a, r, p) in enumerate(zip(*old))
    )
    schema = table.schema
    new = {
        "accepted": pa.array(accepted.tolist(), type=schema.field("accepted").type),
        "reasons": pa.array(reasons, type=schema.field("reasons").type),
        "patterns": pa.array(patterns, type=schema.field("patterns").type),
    }
    for name, arr in new.items():
        table = table.set_column(schema.get_field_index(name), schema.field(name), arr)
    return table, changed


def refilter_shard(path: Path, cfg: Config, dataset: str | None = None) -> dict[str, Any]:
    """Rewrite one shard's verdict columns under ``cfg.filter``; returns counts before/after."""
    path = Path(path)
    pf = pq.ParquetFile(path)
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
    if raw is None:
        raise BuildFolderError(f"{path}: not a labelgen shard (no 'labelgen' key in the Parquet metadata)")
    meta = json.loads(raw)
    shard_dataset = meta.get("dataset")
    if dataset is not None and shard_dataset is not None and dataset != shard_dataset:
        raise BuildFolderError(
            f"{path}: shard holds dataset {shard_dataset!r} but --dataset is {dataset!r}; "
            f"pass --dataset {shard_dataset}"
        )
    thresholds = thresholds_for(cfg.filter, shard_dataset or dataset)
    old_cfg = meta.get("config") or {}
    new_cfg_dict = {**old_cfg, "filter": cfg.filter}
    new_cfg = config_from_dict(new_cfg_dict)
    meta["config"] = new_cfg.to_dict()
    meta["config_sha256"] = config_hash(new_cfg, meta.get("model") or {}, meta.get("selection") or {})
    schema = pf.schema_arrow.with_metadata(
        {**(pf.schema_arrow.metadata or {}), META_KEY: json.dumps(meta, sort_keys=True).encode()}
    )
    counts = {"rows": 0, "changed": 0, "accepted_before": 0, "accepted_after": 0}

    def tables():
        for g in range(pf.num_row_groups):
            table = pf.read_row_group(g)
            counts["accepted_before"] += int(sum(bool(a) for a in table.column("accepted").to_pylist()))
            table, changed = _verdict_columns(table, thresholds, path)
            counts["rows"] += table.num_rows
            counts["changed"] += changed
            counts["accepted_after"] += int(sum(bool(a) for a in table.column("accepted").to_pylist()))
            yield table

    write_parquet_atomic(path, schema, tables())
    counts["config"] = meta["config"]
    return counts


def refilter_build(out: Path, cfg: Config, dataset: str | None = None) -> str:
    """Re-apply ``cfg.filter`` to every shard of the build in ``out``; returns a one-line summary.

    Raises ``FileNotFoundError`` when ``out`` has no shards and :class:`~labelgen.errors.BuildFolderError` (a ``ValueError``) for a shard of another
    dataset or one without metric columns (before anything is rewritten for that shard).
    """
    out = Path(out)
    shards = sorted((out / "shards").glob("*.parquet"))
    if not shards:
        raise FileNotFoundError(
            f"{out / 'shards'}: no shards to refilter; run `labelgen build` first (without --refilter)"
        )
    clean_stale_temporaries(out / "shards")
    totals = {"rows": 0, "changed": 0, "accepted_before": 0, "accepted_after": 0}
    differing: set[str] = set()
    effective: dict[str, Any] | None = None
    for path in shards:
        counts = refilter_shard(path, cfg, dataset)
        for k in totals:
            totals[k] += counts[k]
        effective = counts["config"]
        mine = cfg.to_dict()
        differing |= {s for s in mine if s != "filter" and mine[s] != effective.get(s)}
    try:
        old = load_manifest(out)
    except (FileNotFoundError, ValueError):
        old = {}
    extra = {k: old[k] for k in ("retried_scenes",) if k in old}
    manifest = build_manifest(out, failed_scenes=old.get("failed_scenes"), extra=extra or None)
    path = write_manifest(out, manifest)
    if effective is not None:
        (out / "config.toml").write_text(dump_toml(effective))
    t = manifest["totals"]
    line = (
        f"refiltered {len(shards)} shards, {totals['rows']} images: {t['accepted']} accepted "
        f"(was {totals['accepted_before']}), {t['rejected']} rejected, {t['errors']} errors; "
        f"{totals['changed']} verdicts changed; manifest: {path}"
    )
    if differing:
        line += (
            f"\nnote: the config's [{'], ['.join(sorted(differing))}] settings differ from the build's and were "
            "NOT applied (refilter changes only [filter]); rebuild with --overwrite to apply them"
        )
    return line
