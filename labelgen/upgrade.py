"""``labelgen upgrade OUT``: bring a build folder to the current schema from its stored files, no model.

Public: :func:`upgrade_build`, :func:`folder_schema_version`.

* Schema version 1 (verdict columns inside the shards, no ``verdicts/`` or ``records/``): each
  shard is rewritten without its verdict columns (every other column, the depth blobs included,
  copied value for value), its verdicts move into ``OUT/verdicts/<name>.parquet`` unchanged, a
  record is written for it, and the manifest is rebuilt. A version-1 folder has no label hash, so
  a later ``labelgen build`` into it relabels its scenes; reading, auditing, verifying and
  re-judging (``labelgen build --out OUT --refilter``) work at once.
* Current schema: nothing to do (said so).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from labelgen.config import verdict_hash
from labelgen.errors import LabelgenError
from labelgen.filters.rules import thresholds_for
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.schema import KEY, LABEL_FIELDS, SCHEMA_VERSION, VERDICT_FIELDS
from labelgen.manifests.shards import META_KEY, clean_stale_temporaries, shard_path, write_shard
from labelgen.manifests.store import write_record, write_scene_verdicts
from labelgen.rejudge import rules_identity
from labelgen.scene_task import verdict_meta

__all__ = ["upgrade_build", "folder_schema_version"]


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
            "upgraded_from_schema": 1,
            "shard": {**written.record(out), "errors": sum(errors)},
            "verdicts": verdicts,
        },
    )
    return scene


def upgrade_build(out: Path) -> str:
    """Upgrade ``out`` in place; returns a one-line summary."""
    out = Path(out)
    if not (out / "shards").is_dir():
        raise LabelgenError(f"{out}: no shards/ folder; is this a labelgen build folder?")
    version = folder_schema_version(out)
    if version is None:
        raise LabelgenError(f"{out}/shards: no shards to upgrade")
    if version == SCHEMA_VERSION:
        return f"{out}: already at schema version {SCHEMA_VERSION}; nothing to do"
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
        f"upgraded {len(scenes)} scenes from schema version 1 to {SCHEMA_VERSION} (blobs copied, verdicts kept, "
        "no model run); a later `labelgen build` into this folder relabels its scenes (version 1 had no label hash)"
    )
