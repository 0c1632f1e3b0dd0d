"""Re-judging: new verdicts from the stored metrics, without the model and without touching a blob.

Public: :func:`rejudge_scene`, :func:`refilter_build`, :func:`scene_columns`.

A scene's verdict table is rewritten from the metric, alignment and error columns of its label
shard (a few kilobytes read, a few kilobytes written: the depth blobs are neither read nor
rewritten). ``labelgen build`` does this on its own for scenes whose label hash matches but whose
verdict hash differs; ``labelgen build --out OUT --refilter [--config FILE]`` does it for every
scene of a folder, with no dataset, root or model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from labelgen import storage
from labelgen.config import Config, config_from_dict, dump_toml, verdict_hash
from labelgen.errors import LabelgenError
from labelgen.filters.rules import RULES_VERSION, thresholds_for
from labelgen.manifests.manifest import build_manifest, stale_audit_note, write_manifest
from labelgen.manifests.schema import KEY, METRIC_NAMES
from labelgen.manifests.shards import atomic_write_bytes, clean_stale_temporaries
from labelgen.manifests.store import file_matches, iter_records, write_record, write_scene_verdicts
from labelgen.scene_task import judge_columns, verdict_meta
from labelgen.text import plural

__all__ = ["rejudge_scene", "refilter_build", "scene_columns", "rules_identity"]

_COLUMNS = (*KEY, "error", "scale", "shift", "points", "residual", "degenerate", *METRIC_NAMES)


def rules_identity() -> dict[str, Any]:
    """What the verdict hash records about the rule set."""
    from labelgen.filters.rules import RULES

    return {"rules": list(RULES), "version": RULES_VERSION}


def scene_columns(shard: Path | str) -> dict[str, list[Any]]:
    """The key, error, alignment and metric columns of a label shard (no blob is read; on an object
    store only those column chunks are fetched)."""
    shard = storage.location(shard)
    if isinstance(shard, Path):
        table = pq.read_table(shard, columns=list(_COLUMNS))
    else:
        with storage.open_input(shard) as fh:
            table = pq.read_table(fh, columns=list(_COLUMNS))
    return {k: table.column(k).to_pylist() for k in _COLUMNS}


def rejudge_scene(
    out: Path | str, record: dict[str, Any], thresholds: dict[str, float], verdict_sha: str
) -> dict[str, Any]:
    """Rewrite one scene's verdicts under ``thresholds``; returns the updated record (also written)."""
    out = storage.location(out)
    shard = storage.join(out, record["shard"]["path"])
    cols = scene_columns(shard)
    rows = judge_columns(cols, thresholds)
    errors = [e is not None for e in cols["error"]]
    meta = verdict_meta(thresholds, verdict_sha, record.get("label_sha256"))
    record = {**record, "verdicts": write_scene_verdicts(out, record["scene"], rows, errors, meta)}
    write_record(out, record)
    return record


def _verdicts_current(out: Path | str, record: dict[str, Any], verdict_sha: str) -> bool:
    entry = record.get("verdicts") or {}
    return entry.get("verdict_sha256") == verdict_sha and file_matches(out, entry)


def refilter_build(out: Path | str, cfg: Config, show_progress: bool = False) -> str:
    """Re-judge every built scene of ``out`` under ``cfg.filter``; returns a one-line summary.

    Only ``[filter]`` is applied; other settings of ``cfg`` that differ from the build's are named
    in the summary and need a rebuild. The manifest and ``OUT/config.toml`` are rewritten.
    """
    from tqdm import tqdm

    out = storage.location(out)
    records = [r for r in iter_records(out) if r.get("status") == "built"]
    if not records:
        raise LabelgenError(f"{out}: no built scenes to re-judge; run `labelgen build` first (without --refilter)")
    clean_stale_temporaries(storage.join(out, "verdicts"))
    rejudged = changed = 0
    ident = rules_identity()
    for rec in tqdm(records, desc="re-judging", unit="scene", disable=not show_progress, dynamic_ncols=True):
        thresholds = thresholds_for(cfg.filter, rec.get("dataset"))
        vh = verdict_hash(thresholds, ident)
        if _verdicts_current(out, rec, vh):
            continue
        before = rec.get("verdicts") or {}
        new = rejudge_scene(out, rec, thresholds, vh)
        rejudged += 1
        after = new["verdicts"]
        changed += int(before.get("accepted") != after["accepted"] or before.get("rules") != after["rules"])
    manifest = build_manifest(out)
    path = write_manifest(out, manifest)
    differing = _update_config_toml(out, cfg)
    t = manifest["totals"]
    line = (
        f"re-judged {rejudged} of {len(records)} scenes from stored metrics, model not run: {t['accepted']} accepted, "
        f"{t['rejected']} rejected, {plural(t['errors'], 'error')} ({plural(changed, 'scene')} changed); manifest: {path}"
    )
    note = stale_audit_note(out, manifest)
    if note:
        line += f"\nnote: {note}"
    if differing:
        line += (
            f"\nnote: the config's [{'], ['.join(sorted(differing))}] settings differ from the build's and were "
            "NOT applied (re-judging changes only [filter]); rebuild with `labelgen build` to apply them"
        )
    return line


def _update_config_toml(out: Path | str, cfg: Config) -> set[str]:
    """Write the new [filter] into OUT/config.toml (keeping the build's other sections); returns the
    sections of ``cfg`` other than [filter] that differ from the build's."""
    import tomllib

    path = storage.join(out, "config.toml")
    try:
        built = config_from_dict(tomllib.loads(storage.read_bytes(path).decode()))
    except (FileNotFoundError, ValueError):
        built = Config()
    mine, theirs = cfg.to_dict(), built.to_dict()
    differing = {s for s in mine if s not in ("filter", "model") and mine[s] != theirs.get(s)}
    theirs["filter"] = cfg.filter
    atomic_write_bytes(path, dump_toml(theirs).encode())
    return differing
