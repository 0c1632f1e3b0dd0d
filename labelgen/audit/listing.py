"""``labelgen ls``: the scenes of a build folder with their row and verdict counts.

Public: :func:`scene_counts`, :func:`format_scene_table`, :class:`SceneCounts`.

The counts come from the per-scene records (``OUT/records/*.json``, which carry each scene's rows
and current verdict counts), or, for a folder without records, from ``OUT/manifest.json``: no
shard or verdict table is opened, so listing costs a few kilobytes whatever the size of the build.
``out`` may be a local folder or an object-store URI (``s3://bucket/prefix``, :mod:`labelgen.storage`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from labelgen import storage
from labelgen.errors import BuildFolderError
from labelgen.manifests.store import RECORDS_DIR, check_schema, iter_records, record_path

__all__ = ["SceneCounts", "scene_counts", "format_scene_table"]


@dataclass(frozen=True)
class SceneCounts:
    """One scene of a build: its label rows (images) and how many of them are accepted, rejected
    and errors under the current verdicts. A scene whose build failed has ``failed`` set to the
    recorded error and no counts."""

    scene: str
    rows: int = 0
    accepted: int = 0
    rejected: int = 0
    errors: int = 0
    failed: str | None = None


def _not_a_build(out: storage.Location) -> BuildFolderError:
    hint = "give the --out folder of a `labelgen build`"
    labels = storage.join(out, "labels")
    if storage.exists(storage.join(labels, "manifest.json")) or storage.is_dir(storage.join(labels, RECORDS_DIR)):
        hint = f"did you mean {labels} (the labels of a `labelgen demo`)?"
    return BuildFolderError(f"{out}: not a labelgen build folder (no {RECORDS_DIR}/ or manifest.json); {hint}")


def _from_record(rec: dict[str, Any]) -> SceneCounts:
    if rec.get("status") != "built":
        return SceneCounts(rec["scene"], failed=str(rec.get("error") or "failed"))
    verdicts = rec.get("verdicts") or {}
    return SceneCounts(
        rec["scene"],
        rows=int(rec["shard"]["rows"]),
        accepted=int(verdicts.get("accepted", 0)),
        rejected=int(verdicts.get("rejected", 0)),
        errors=int(verdicts.get("errors", rec["shard"].get("errors", 0))),
    )


def scene_counts(out: storage.Location) -> list[SceneCounts]:
    """Every scene of the build folder ``out`` (records first, else the manifest), sorted by scene id.

    A folder with neither ``records/`` nor ``manifest.json`` is a :class:`BuildFolderError`; records or a
    manifest of a schema this labelgen does not read are a
    :class:`~labelgen.manifests.store.FolderSchemaError` naming ``labelgen upgrade``."""
    out = storage.location(out)
    if not storage.is_dir(out):
        reason = storage.missing_reason(out) or "no such folder"
        raise BuildFolderError(f"{out}: {reason}; give the --out folder of a `labelgen build`")
    path = storage.join(out, "manifest.json")
    if storage.is_dir(storage.join(out, RECORDS_DIR)):
        scenes = []
        for rec in iter_records(out):
            check_schema(rec, record_path(out, rec["scene"]), out)
            scenes.append(_from_record(rec))
        if scenes or not storage.exists(path):
            return sorted(scenes, key=lambda s: s.scene)
    try:
        manifest = json.loads(storage.read_bytes(path))
    except FileNotFoundError:
        raise _not_a_build(out) from None
    except ValueError as exc:
        raise BuildFolderError(f"{path}: not valid JSON ({exc}); rewrite it with `labelgen manifest {out}`") from None
    if not isinstance(manifest, dict) or "totals" not in manifest:
        raise _not_a_build(out)
    check_schema(manifest, path, out)
    scenes = [
        SceneCounts(
            v["scene"],
            rows=int(v["rows"]),
            accepted=int(v["accepted"]),
            rejected=int(v["rejected"]),
            errors=int(v["errors"]),
        )
        for v in manifest.get("verdicts") or []
    ]
    scenes += [
        SceneCounts(f["scene"], failed=str(f.get("error") or "failed")) for f in manifest.get("failed_scenes") or []
    ]
    return sorted(scenes, key=lambda s: s.scene)


def format_scene_table(scenes: list[SceneCounts]) -> str:
    """One line per scene (scene, rows, accepted, rejected, errors; a failed scene's error) and a
    total line."""
    width = max([len("scene"), len("total"), *(len(s.scene) for s in scenes)])
    head = f"{'scene':<{width}}  {'rows':>7}  {'accepted':>8}  {'rejected':>8}  {'errors':>6}"
    lines = [head]
    for s in scenes:
        if s.failed is not None:
            lines.append(f"{s.scene:<{width}}  {'-':>7}  {'-':>8}  {'-':>8}  {'-':>6}  failed: {s.failed}")
        else:
            lines.append(f"{s.scene:<{width}}  {s.rows:>7}  {s.accepted:>8}  {s.rejected:>8}  {s.errors:>6}")
    built = [s for s in scenes if s.failed is None]
    failed = len(scenes) - len(built)
    rows, acc, rej, err = (sum(getattr(s, k) for s in built) for k in ("rows", "accepted", "rejected", "errors"))
    note = f"{len(scenes)} scene{'s' if len(scenes) != 1 else ''}" + (f", {failed} failed" if failed else "")
    lines.append(f"{'total':<{width}}  {rows:>7}  {acc:>8}  {rej:>8}  {err:>6}  ({note})")
    return "\n".join(lines)
