"""The build driver: plan every scene (keep, re-judge or label), run the labelling on an executor,
write the manifest.

Public: :func:`run_build`, :class:`BuildSummary`, :func:`plan_build`, :class:`BuildPlan`,
:func:`selection`, and re-exports :class:`BuildRequest`, :class:`SceneResult`.

Per scene, from its record (``OUT/records/<scene>.json``) and the two hashes:

* label hash differs, no record, a failed record, or the shard's size/mtime differ from the
  record and its bytes differ too -> **label** it (the model runs);
* label hash matches, verdict hash differs (thresholds or rules changed) -> **re-judge** it from
  the stored metrics (the model is not loaded when no scene needs labelling);
* label hash matches but the shard's metrics are older than ``METRICS_VERSION`` -> **upgrade** it:
  the new metrics are recomputed from the stored labels and it is re-judged
  (:func:`labelgen.upgrade.upgrade_scene_metrics`; no model). Labels stored at a reduced
  ``[output] label_long_side`` are **labelled** again instead: the metrics are defined at full size;
* both match -> **keep** it (resumed).

The model is identified from its files (:func:`labelgen.depth.model_fingerprint`), so deciding
what to redo never constructs the model runtime.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from labelgen import __version__, scene_task, storage
from labelgen.config import dump_toml, label_config, label_hash, verdict_hash
from labelgen.errors import LabelgenError
from labelgen.filters.rules import thresholds_for
from labelgen.manifests.claims import claim, live_claim, release_all
from labelgen.manifests.codec import check_codec
from labelgen.manifests.manifest import build_manifest, stale_audit_note, write_manifest
from labelgen.manifests.shards import atomic_write_bytes, clean_stale_temporaries, file_sha256
from labelgen.manifests.store import file_matches, iter_records, read_record, write_failure, write_record
from labelgen.rejudge import rejudge_scene, rules_identity
from labelgen.scene_task import BuildRequest, SceneJob, SceneResult, verdict_meta
from labelgen.text import plural
from labelgen.types import Scene
from labelgen.upgrade import metrics_outdated, upgrade_scene_metrics

__all__ = ["run_build", "BuildSummary", "BuildPlan", "plan_build", "selection", "BuildRequest", "SceneResult"]


@dataclass
class BuildSummary:
    out: Path | str
    manifest: dict[str, Any]
    results: list[SceneResult]
    label_sha256: str
    verdict_sha256: str
    elapsed_s: float
    notes: list[str] = field(default_factory=list)
    skipped_frames: int | None = None  # native frames the adapter's subsampling left out (scenes that know it)

    @property
    def failed_scenes(self) -> list[SceneResult]:
        return [r for r in self.results if r.status == "failed"]

    @property
    def ok(self) -> bool:
        """No scene of this build (built, resumed or re-judged) failed or holds an error row."""
        return not self.failed_scenes and not any(r.errors for r in self.results)

    def line(self) -> str:
        t = self.manifest["totals"]
        built = sum(r.status == "built" for r in self.results)
        skipped = sum(r.status == "skipped" for r in self.results)
        rejudged = sum(r.status == "rejudged" for r in self.results)
        upgraded = sum(r.status == "upgraded" for r in self.results)
        retried = sum(r.attempts > 1 for r in self.results)
        parts = [
            f"{plural(t['scenes'], 'scene')}, {plural(t['images'], 'image')}: {t['accepted']} accepted, "
            f"{t['rejected']} rejected, {plural(t['errors'], 'error')}",
            f"{built} built, {skipped} resumed"
            + (f", {rejudged} re-judged" if rejudged else "")
            + (f", {upgraded} metrics upgraded" if upgraded else ""),
        ]
        if retried:
            parts.append(f"{plural(retried, 'scene')} retried")
        if self.skipped_frames:
            parts.append(f"{plural(self.skipped_frames, 'frame')} skipped by subsampling")
        if self.failed_scenes:
            parts.append(f"{plural(len(self.failed_scenes), 'scene')} FAILED")
        return "; ".join(parts) + f" ({self.elapsed_s:.1f} s)"


def selection(req: BuildRequest, adapter: Any) -> dict[str, Any]:
    """The dataset part of the label hash: dataset, version, split, the adapter's effective options
    (defaults included) and an identity of its input files (survives moving the root)."""
    return {
        "dataset": req.dataset,
        "version": _version_identity(req, adapter),
        "split": _split_identity(req, adapter),
        "options": adapter.effective_options(),
        "data": adapter.data_identity(),
    }


def _version_identity(req: BuildRequest, adapter: Any) -> str | None:
    """The dataset version as it enters the label hash: the one the adapter reads (its default when
    none was given), so ``--dataset-version v1.0-mini`` and leaving out that default are one build."""
    effective = getattr(adapter, "version", None)
    return req.version if effective is None else str(effective)


def _split_identity(req: BuildRequest, adapter: Any) -> str | None:
    """The split as it enters the label hash: the adapter's canonical name where it has one
    (``--split VAL`` and ``--split val`` are one split), and ``None`` for "every scene", whether
    that was asked for by name (``--split all``) or by leaving the option out."""
    canonical = getattr(adapter, "split_name", None)
    if canonical is None:
        return req.split
    return None if canonical == "all" else canonical


def select_scenes(
    adapter: Any, names: list[str] | None, limit: int | None, part: tuple[int, int] | None = None
) -> list[Scene]:
    """The scenes of a build: ``names`` (de-duplicated, in the given order) or all, then part ``i``
    of ``n`` (every n-th scene from the i-th, 1-based: the parts of one list are disjoint and cover
    it), then at most ``limit``."""
    from labelgen.adapters import DatasetError

    scenes = adapter.scenes()
    ids = [s.id for s in scenes]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise DatasetError(f"the dataset lists scene id(s) {', '.join(dup[:5])} more than once; fix its index files")
    if names:
        names = list(dict.fromkeys(names))  # a scene named twice is built once
        by_id = {s.id: s for s in scenes}
        unknown = [n for n in names if n not in by_id]
        if unknown:
            raise DatasetError(
                f"unknown scene(s) {', '.join(unknown)}; the dataset has {len(scenes)} scenes, e.g. "
                + ", ".join(s.id for s in scenes[:5])
            )
        scenes = [by_id[n] for n in names]
    if part is not None:
        i, n = part
        scenes = scenes[i - 1 :: n]
    if limit is not None:
        scenes = scenes[: max(0, limit)]
    return scenes


@dataclass
class BuildPlan:
    label_sha256: str
    label_meta: dict[str, Any]
    keep: list[tuple[Scene, dict[str, Any]]] = field(default_factory=list)
    rejudge: list[tuple[Scene, dict[str, Any]]] = field(default_factory=list)
    upgrade: list[tuple[Scene, dict[str, Any]]] = field(default_factory=list)  # older metrics_version
    label: list[Scene] = field(default_factory=list)
    tampered: list[str] = field(default_factory=list)
    order: list[str] = field(default_factory=list)


def _shard_intact(out: Path | str, rec: dict[str, Any]) -> tuple[bool, bool]:
    """(intact, tampered): the shard matches its record by size+mtime (object store: size+ETag),
    or else by its bytes."""
    entry = rec.get("shard") or {}
    if file_matches(out, entry):
        return True, False
    path = storage.join(out, entry.get("path", ""))
    st = storage.stat(path)
    if st is None or st.size != entry.get("bytes"):
        return False, st is not None
    if file_sha256(path) == entry.get("sha256"):
        # Same bytes (e.g. copied with a new mtime): keep, and record the new mtime (and ETag).
        rec["shard"] = {**entry, "mtime_ns": st.mtime_ns, **({"etag": st.etag} if st.etag else {})}
        write_record(out, rec)
        return True, False
    return False, True


def plan_build(req: BuildRequest, scenes: list[Scene], label_sha: str, label_meta: dict[str, Any]) -> BuildPlan:
    out = storage.location(req.out)
    plan = BuildPlan(label_sha256=label_sha, label_meta=label_meta, order=[s.id for s in scenes])
    for scene in scenes:
        rec = None if req.overwrite else read_record(out, scene.id)
        if rec is None or rec.get("status") != "built" or rec.get("label_sha256") != label_sha:
            plan.label.append(scene)
            continue
        intact, tampered = _shard_intact(out, rec)
        if not intact:
            if tampered:
                plan.tampered.append(scene.id)
            plan.label.append(scene)
            continue
        if metrics_outdated(rec):
            if req.config.output.label_long_side:
                # labels stored at a reduced size: the full-resolution metrics need the model again
                plan.label.append(scene)
            else:  # same labels, older metrics: recomputed from the stored labels
                plan.upgrade.append((scene, rec))
            continue
        thresholds = thresholds_for(req.config.filter, scene.dataset)
        vh = verdict_hash(thresholds, rules_identity())
        entry = rec.get("verdicts") or {}
        if entry.get("verdict_sha256") == vh and file_matches(out, entry):
            plan.keep.append((scene, rec))
        else:
            plan.rejudge.append((scene, rec))
    return plan


def run_build(
    req: BuildRequest,
    executor: str = "local",
    show_progress: bool = True,
    executor_options: dict[str, Any] | None = None,
) -> BuildSummary:
    """Build (or resume, or re-judge) the labels of ``req`` into ``req.out``; returns the summary."""

    from labelgen.depth import model_fingerprint

    t0 = time.perf_counter()
    out = storage.location(req.out)
    root_uri = str(req.root)
    if storage.is_uri(req.root):
        # Adapters read local files: a dataset in a bucket is mirrored into the local cache first
        # (resumable, verified by size and ETag; docs/storage.md). The label hash does not depend on
        # where the mirror is (data_identity hashes the index files' contents).
        req = replace(req, root=str(storage.mirror(str(req.root), progress=show_progress)))
    adapter = scene_task.open_adapter(req)
    scenes = select_scenes(adapter, req.scenes, req.limit, req.part)
    _refuse_other_dataset(out, req, scenes)
    fingerprint = model_fingerprint(
        req.model, dataset_root=req.root, model_spec=req.model_spec, load=lambda: scene_task.open_model(req)
    )
    sel = selection(req, adapter)
    label_sha = label_hash(req.config, fingerprint, sel)
    label_meta = {
        "label_sha256": label_sha,
        "config": {k: v for k, v in req.config.to_dict().items() if k != "filter"},
        "label_config": label_config(req.config),
        "model_fingerprint": fingerprint,
        "selection": sel,
        "root": root_uri,
        "licence": adapter.licence_for(req.root).to_dict(),  # what the labels inherit (not in the label hash)
    }
    for sub in ("shards", "verdicts", "records"):
        if isinstance(out, Path):
            (out / sub).mkdir(parents=True, exist_ok=True)
        clean_stale_temporaries(storage.join(out, sub))
    clean_stale_temporaries(out)
    atomic_write_bytes(storage.join(out, "config.toml"), dump_toml(req.config.to_dict()).encode())

    plan = plan_build(req, scenes, label_sha, label_meta)
    results: list[SceneResult] = [
        SceneResult(s.id, "skipped", rows=r["shard"]["rows"], errors=r["shard"].get("errors", 0)) for s, r in plan.keep
    ]
    notes: list[str] = list(adapter.notes())  # e.g. scenes outside the selected split
    try:
        elsewhere = _claim_scenes(out, plan, label_sha)
        if elsewhere:
            notes.append(
                f"{len(elsewhere)} scene(s) are being labelled by another job with the same configuration and were "
                "left to it: " + ", ".join(elsewhere[:10])
            )
        summary = _run_planned(
            req, executor, show_progress, executor_options, out, plan, results, notes, t0, label_meta
        )
        known = [s.skipped_frames for s in scenes if s.skipped_frames is not None]
        summary.skipped_frames = sum(known) if known else None
        return summary
    finally:
        release_all(out)


def _claim_scenes(out: Path | str, plan: BuildPlan, label_sha: str) -> list[str]:
    """Claim every scene to label; returns the scenes another job is labelling with the same label
    hash (dropped from the plan). A scene claimed with another label hash refuses the build."""
    conflicts, elsewhere, mine = [], [], []
    for scene in plan.label:
        if claim(out, scene.id, label_sha):
            mine.append(scene)
            continue
        other = live_claim(out, scene.id) or {}
        (elsewhere if other.get("label_sha256") == label_sha else conflicts).append((scene.id, other))
    if conflicts:
        release_all(out)
        sid, other = conflicts[0]
        raise LabelgenError(
            f"{out}: {len(conflicts)} scene(s) (e.g. {sid}) are being labelled right now by another job "
            f"({other.get('writer', '?')}) with a different configuration (label hash "
            f"{str(other.get('label_sha256', '?'))[:12]}); wait for it to finish, or write into another --out"
        )
    plan.label = mine
    return [sid for sid, _ in elsewhere]


def _refuse_other_dataset(out: Path | str, req: BuildRequest, scenes: list[Scene]) -> None:
    """Refuse to write into a folder that holds labels of another dataset, or of another split of
    this one (a train folder with val scenes in it is a leak nobody sees later)."""
    if req.overwrite:
        return
    splits = {s.split for s in scenes if s.split is not None}
    for rec in iter_records(out):
        if rec.get("dataset") not in (None, req.dataset):
            raise LabelgenError(
                f"{out}: holds labels of dataset {rec['dataset']!r} (scene {rec['scene']}), not {req.dataset!r}; "
                "use another --out (or --overwrite to write into it anyway)"
            )
        if splits and rec.get("split") is not None and rec["split"] not in splits:
            raise LabelgenError(
                f"{out}: holds labels of split {rec['split']!r} (scene {rec['scene']}), not "
                f"{', '.join(sorted(map(repr, splits)))}; use another --out per split "
                "(or --overwrite to write into it anyway)"
            )


def _run_planned(
    req: BuildRequest,
    executor: str,
    show_progress: bool,
    executor_options: dict[str, Any] | None,
    out: Path | str,
    plan: BuildPlan,
    results: list[SceneResult],
    notes: list[str],
    t0: float,
    label_meta: dict[str, Any],
) -> BuildSummary:
    from tqdm import tqdm

    label_sha = plan.label_sha256
    if plan.tampered:
        notes.append(
            f"{len(plan.tampered)} shard(s) changed on disk since they were written and are rebuilt: "
            + ", ".join(plan.tampered[:10])
        )
    for scene, rec in plan.rejudge:
        thresholds = thresholds_for(req.config.filter, scene.dataset)
        rejudge_scene(out, rec, thresholds, verdict_hash(thresholds, rules_identity()))
        results.append(
            SceneResult(scene.id, "rejudged", rows=rec["shard"]["rows"], errors=rec["shard"].get("errors", 0))
        )
    if plan.rejudge:
        how = "model not run" if not plan.label else "model run only for the scenes to label"
        notes.append(f"thresholds changed: re-judged {plural(len(plan.rejudge), 'scene')} from stored metrics, {how}")
    for scene, rec in plan.upgrade:
        thresholds = thresholds_for(req.config.filter, scene.dataset)
        upgrade_scene_metrics(out, rec, thresholds)
        results.append(
            SceneResult(scene.id, "upgraded", rows=rec["shard"]["rows"], errors=rec["shard"].get("errors", 0))
        )
    if plan.upgrade:
        notes.append(
            f"metrics of {plural(len(plan.upgrade), 'scene')} were older than this labelgen's: recomputed from the stored "
            "labels and re-judged, model not run"
        )

    if plan.label:
        # The depth codec's optional package, and the model, are checked here once, so either
        # is one clear error before any scene runs (in-process builds reuse this model instance;
        # worker processes load their own).
        check_codec(req.config.output.depth_codec)
        scene_task.open_model(req)
    jobs = [_job(req, s, label_meta) for s in plan.label]
    total = sum((s.num_images or 0) for s in plan.label) or None
    bar = tqdm(total=total, unit="img", desc="labelling", disable=not show_progress or not jobs, dynamic_ncols=True)
    try:
        if not jobs:
            pass
        elif executor == "ray":
            from labelgen.ray_executor import run_scenes_ray

            results.extend(run_scenes_ray(req, jobs, bar, **(executor_options or {})))
        else:
            from labelgen.executors import run_scenes_local

            results.extend(run_scenes_local(req, jobs, bar))
    finally:
        bar.close()
        for sub in ("shards", "verdicts", "records", "."):  # what dead workers of this host left behind
            clean_stale_temporaries(storage.join(out, sub))

    for r in results:  # every executor's failures are recorded durably (the manifest reads records)
        if r.status == "failed":
            rec = read_record(out, r.scene)
            if rec is None or rec.get("status") != "failed" or rec.get("error") != r.message:
                write_failure(out, r.scene, r.message or "failed", label_sha, attempts=r.attempts)
    retried = [{"scene": r.scene, "attempts": r.attempts} for r in results if r.attempts > 1]
    manifest = build_manifest(out, extra={"retried_scenes": retried} if retried else None)
    manifest["labelgen_version"] = __version__
    write_manifest(out, manifest)
    note = stale_audit_note(out, manifest)
    if note:
        notes.append(note)
    order = {sid: i for i, sid in enumerate(plan.order)}
    results.sort(key=lambda r: order.get(r.scene, len(order)))
    return BuildSummary(
        out=out,
        manifest=manifest,
        results=results,
        label_sha256=label_sha,
        verdict_sha256=manifest.get("verdict_sha256") or "",
        elapsed_s=time.perf_counter() - t0,
        notes=notes,
    )


def _job(req: BuildRequest, scene: Scene, label_meta: dict[str, Any]) -> SceneJob:
    thresholds = thresholds_for(req.config.filter, scene.dataset)
    vh = verdict_hash(thresholds, rules_identity())
    return SceneJob(
        scene=scene,
        label_meta=label_meta,
        verdict_meta=verdict_meta(thresholds, vh, label_meta["label_sha256"]),
        thresholds=thresholds,
    )


def require_build_folder(out: Path | str) -> None:
    if not storage.is_dir(storage.join(storage.location(out), "records")):
        raise LabelgenError(f"{out}: not a labelgen build folder (no records/); run `labelgen build` first")
