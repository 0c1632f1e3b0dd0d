"""The build manifest ``OUT/manifest.json``, written from the per-scene records.

Public: :func:`build_manifest`, :func:`write_manifest`, :func:`load_manifest`, ``MANIFEST_NAME``.

The manifest copies what the records say (sizes, sha256 and hashes recorded by the writers when
they wrote the files); it never re-hashes a file on disk, so a file changed after it was written
can never become "valid" by rebuilding the manifest. ``labelgen verify`` re-hashes everything.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

from labelgen import __version__, storage
from labelgen.errors import LabelgenError
from labelgen.manifests.schema import SCHEMA_VERSION
from labelgen.manifests.shards import atomic_write_bytes, read_shard_info
from labelgen.manifests.store import iter_records

__all__ = [
    "build_manifest",
    "write_manifest",
    "load_manifest",
    "verdicts_fingerprint",
    "stale_audit_note",
    "write_verdicts_state",
    "MANIFEST_NAME",
    "VERDICTS_STATE_NAME",
]

MANIFEST_NAME = "manifest.json"
VERDICTS_STATE_NAME = "verdicts_state.js"  # under OUT/audit: the current verdicts, read by the report page


def build_manifest(out: Path | str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Manifest of every scene recorded in ``OUT/records`` (built and failed scenes)."""
    out = storage.location(out)
    shards: list[dict[str, Any]] = []
    verdicts: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    totals: Counter[str] = Counter()
    patterns: Counter[str] = Counter()
    rules: Counter[str] = Counter()
    label_hashes: set[str] = set()
    verdict_hashes: set[str] = set()
    retried: list[dict[str, Any]] = []
    head: dict[str, Any] = {}
    for rec in iter_records(out):
        if rec.get("attempts", 1) > 1:
            retried.append({"scene": rec["scene"], "attempts": rec["attempts"]})
        if rec.get("status") != "built":
            failed.append({"scene": rec["scene"], "error": rec.get("error") or ""})
            continue
        sh, vd = rec["shard"], rec["verdicts"]
        if not head:
            head = rec
        shards.append(
            {
                "path": sh["path"],
                "scenes": [rec["scene"]],
                "rows": sh["rows"],
                "bytes": sh["bytes"],
                "sha256": sh["sha256"],
                "label_sha256": rec.get("label_sha256"),
            }
        )
        verdicts.append(
            {
                "path": vd["path"],
                "scene": rec["scene"],
                "rows": vd["rows"],
                "bytes": vd["bytes"],
                "sha256": vd["sha256"],
                "verdict_sha256": vd.get("verdict_sha256"),
                # The scene's counts, so that totals, patterns and rules are sums over the entries
                # (readers check that without opening a file).
                "accepted": vd["accepted"],
                "rejected": vd["rejected"],
                "errors": vd["errors"],
                "patterns": dict(sorted((vd.get("patterns") or {}).items())),
                "rules": dict(sorted((vd.get("rules") or {}).items())),
            }
        )
        totals.update(rows=sh["rows"], accepted=vd["accepted"], rejected=vd["rejected"], errors=vd["errors"])
        patterns.update(vd.get("patterns") or {})
        rules.update(vd.get("rules") or {})
        label_hashes.add(rec.get("label_sha256") or "")
        verdict_hashes.add(vd.get("verdict_sha256") or "")
    meta: dict[str, Any] = {}
    if head:
        try:
            meta = read_shard_info(storage.join(out, head["shard"]["path"])).meta
        except (OSError, ValueError):
            meta = {}
    manifest: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "labelgen_version": __version__,
        "dataset": head.get("dataset"),
        "split": head.get("split"),
        "label_sha256": head.get("label_sha256"),
        "verdict_sha256": (head.get("verdicts") or {}).get("verdict_sha256"),
        "config": meta.get("config"),
        "model": meta.get("model"),
        "selection": meta.get("selection"),
        "licence": _licence(head.get("dataset"), meta),
        "thresholds": (head.get("verdicts") or {}).get("thresholds"),
        "totals": {
            "scenes": len(shards),
            "images": totals["rows"],
            "accepted": totals["accepted"],
            "rejected": totals["rejected"],
            "errors": totals["errors"],
            "failed_scenes": len(failed),
        },
        "patterns": dict(sorted(patterns.items())),
        "rules": dict(sorted(rules.items())),
        "failed_scenes": failed,
        "shards": shards,
        "verdicts": verdicts,
    }
    if retried:
        manifest["retried_scenes"] = retried
    warnings = []
    if len(label_hashes) > 1:
        warnings.append(
            f"shards were built with {len(label_hashes)} different label configs (label_sha256 "
            f"{', '.join(sorted(h[:12] for h in label_hashes))}); the top-level config is that of the first shard: "
            "rebuild with --overwrite for one consistent set"
        )
    if len(verdict_hashes) > 1:
        warnings.append(
            f"verdicts were judged with {len(verdict_hashes)} different thresholds; re-judge with "
            "`labelgen build --out OUT --refilter` for one consistent set"
        )
    if warnings:
        manifest["warnings"] = warnings
    if extra:
        manifest.update(extra)
    return manifest


def _licence(dataset: str | None, meta: dict[str, Any]) -> dict[str, str] | None:
    """The licence the labels inherit: as the build recorded it in the shard metadata, else (shards
    written before it was recorded) the adapter's for the recorded dataset and root."""
    if isinstance(meta.get("licence"), dict):
        return meta["licence"]
    from labelgen.adapters import licence_of

    root = meta.get("root")
    found = licence_of(dataset, root if isinstance(root, str) and not storage.is_uri(root) else None)
    return found.to_dict() if found is not None else None


def write_manifest(out: Path | str, manifest: dict[str, Any]) -> Path | str:
    """Write ``OUT/manifest.json`` atomically (temporary, fsync, rename; on an object store one PUT),
    after the dataset card ``OUT/README.md`` (:func:`labelgen.manifests.card.write_card`: only a
    card labelgen wrote is replaced)."""
    from labelgen.manifests.card import write_card

    path = storage.join(storage.location(out), MANIFEST_NAME)
    write_card(out, manifest)
    atomic_write_bytes(path, (json.dumps(manifest, indent=2, sort_keys=False) + "\n").encode(), fault="manifest")
    # An audit report exists: tell its page which verdicts are current (reports of remote builds are local).
    if isinstance(path, Path) and (Path(out) / "audit").is_dir():
        write_verdicts_state(out, manifest)
    return path


def write_verdicts_state(out: Path, manifest: dict[str, Any]) -> Path:
    """Write ``OUT/audit/verdicts_state.js``: the current verdicts' fingerprint and totals as a
    script the audit page loads with ``<script src>`` (works from ``file://``, where a page may not
    fetch local files), so a report opened after a re-judge shows that it is stale. With the
    thresholds' hash (``verdict_sha256``) and the rule and pattern counts, the page can say what
    changed when the totals did not."""
    state = {
        "verdicts_fingerprint": verdicts_fingerprint(manifest),
        "totals": manifest.get("totals") or {},
        "verdict_sha256": manifest.get("verdict_sha256"),
        "rules": manifest.get("rules") or {},
        "patterns": manifest.get("patterns") or {},
    }
    text = f"window.labelgenVerdicts = {json.dumps(state, sort_keys=True)};\n"
    path = Path(out) / "audit" / VERDICTS_STATE_NAME
    atomic_write_bytes(path, text.encode())
    return path


def load_manifest(out: Path | str) -> dict[str, Any]:
    path = storage.join(storage.location(out), MANIFEST_NAME)
    try:
        data = json.loads(storage.read_bytes(path))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path}: no manifest; is this a labelgen build folder (run `labelgen build` first)?"
        ) from None
    except ValueError as exc:
        raise LabelgenError(f"{path}: manifest is not valid JSON ({exc}); rebuild it with `labelgen build`") from None
    if not isinstance(data, dict):
        raise LabelgenError(f"{path}: manifest is not a JSON object; rebuild it with `labelgen build`")
    return data


def verdicts_fingerprint(manifest: dict[str, Any]) -> str:
    """A digest of every verdict table a manifest lists (path and sha256): it changes whenever
    any scene is re-judged, so a report made from other verdicts can tell it is stale."""
    import hashlib

    items = sorted((v.get("path", ""), v.get("sha256", "")) for v in manifest.get("verdicts") or [])
    return hashlib.sha256(json.dumps(items).encode()).hexdigest()


def stale_audit_note(out: Path, manifest: dict[str, Any] | None = None) -> str | None:
    """A one-line note when ``OUT/audit`` holds a report made for other verdicts than the current
    ones (``None`` when there is no report or it is current)."""
    if storage.is_uri(out):  # audit reports of a remote build are written locally (docs/storage.md)
        return None
    summary = Path(out) / "audit" / "summary.json"
    try:
        made_for = json.loads(summary.read_text()).get("verdicts_fingerprint")
    except (FileNotFoundError, ValueError, AttributeError):
        return None
    current = verdicts_fingerprint(manifest if manifest is not None else load_manifest(out))
    if made_for == current:
        return None
    return (
        f"the audit report {Path(out) / 'audit' / 'index.html'} was made for other verdicts than the current ones "
        f"(stale); re-run `labelgen audit {out}`"
    )
