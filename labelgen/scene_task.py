"""The unit of work of a build: label one scene and write it (shard, verdicts, record).

Public: :class:`BuildRequest`, :class:`SceneJob`, :class:`SceneResult`, :func:`build_scene_task`,
:func:`open_adapter`, :func:`open_model`, :func:`judge_columns`, :func:`verdict_meta`.

Runs in a worker process (local executor), a Ray actor, or in-process. Each process opens the
adapter and the depth model once (cached per process) and then labels whole scenes. Verdicts are
decided from the scene's stored metric columns by :func:`judge_columns`, the same function that
re-judges a finished build, so a build and a re-judged build give identical verdicts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from labelgen import adapters, storage
from labelgen.adapters import Adapter, has_option
from labelgen.config import Config
from labelgen.filters.rules import RULE_INPUTS, RULES, RULES_VERSION, evaluate
from labelgen.manifests.schema import KEY
from labelgen.manifests.store import write_failure, write_scene
from labelgen.types import Scene

__all__ = [
    "BuildRequest",
    "SceneJob",
    "SceneResult",
    "build_scene_task",
    "open_adapter",
    "open_model",
    "judge_columns",
    "verdict_meta",
    "RULES_VERSION",
]


@dataclass
class BuildRequest:
    """Everything a build needs; plain data so it can travel to worker processes."""

    dataset: str
    root: str
    out: str
    model: str
    config: Config = field(default_factory=Config)
    version: str | None = None
    split: str | None = None
    model_spec: str | None = None
    device: str = "auto"
    scenes: list[str] | None = None
    limit: int | None = None
    workers: int = 1
    overwrite: bool = False
    adapter_options: dict[str, Any] = field(default_factory=dict)
    part: tuple[int, int] | None = None  # (i, n): the i-th of n disjoint parts of the scene list, 1-based

    def adapter_key(self) -> tuple:
        # JSON, not a tuple of items: option values may be lists (e.g. returns=[1,2]).
        opts = json.dumps(self.options(), sort_keys=True, default=str)
        return (self.dataset, str(self.root), self.version, self.split, opts)

    def model_key(self) -> tuple:
        return (self.model, self.model_spec, self.device, self.config.model.batch_size, str(self.root))

    def options(self) -> dict[str, Any]:
        """The adapter options of the request, with ``sweeps`` from ``[lidar]`` where the adapter has it."""
        opts = dict(self.adapter_options)
        if has_option(self.dataset, "sweeps"):
            opts.setdefault("sweeps", self.config.lidar.sweeps)
        return opts


@dataclass
class SceneJob:
    """One scene to label, with the hashes and metadata its files carry."""

    scene: Scene
    label_meta: dict[str, Any]
    verdict_meta: dict[str, Any]
    thresholds: dict[str, float]


@dataclass
class SceneResult:
    scene: str
    status: str  # built | skipped | rejudged | upgraded | failed
    rows: int = 0
    errors: int = 0
    message: str | None = None
    attempts: int = 1


# --- per-process caches (one adapter and one model load per worker process) -----------------

_ADAPTERS: dict[tuple, Adapter] = {}
_MODELS: dict[tuple, Any] = {}


def open_adapter(req: BuildRequest) -> Adapter:
    key = req.adapter_key()
    if key not in _ADAPTERS:
        _ADAPTERS[key] = adapters.open_adapter(
            req.dataset, req.root, version=req.version, split=req.split, options=req.options()
        )
    return _ADAPTERS[key]


def open_model(req: BuildRequest) -> Any:
    key = req.model_key()
    if key not in _MODELS:
        from labelgen.depth import load_model

        _MODELS[key] = load_model(
            req.model,
            dataset_root=req.root,
            model_spec=req.model_spec,
            batch_size=req.config.model.batch_size,
            device=req.device,
        )
    return _MODELS[key]


def verdict_meta(thresholds: dict[str, float], verdict_sha256: str, label_sha256: str | None) -> dict[str, Any]:
    """Key-value metadata of a verdict table."""
    return {
        "verdict_sha256": verdict_sha256,
        "label_sha256": label_sha256,
        "thresholds": dict(thresholds),
        "rules": list(RULES),
        "rules_version": RULES_VERSION,
    }


def judge_columns(columns: dict[str, list[Any]], thresholds: dict[str, float]) -> list[dict[str, Any]]:
    """Verdict rows (key + accepted, reasons, patterns) of one scene from its stored columns
    (the key, the rule inputs and ``error``). Error rows are rejected with no reasons."""
    n = len(columns["scene"])
    if n == 0:
        return []
    v = evaluate({k: columns[k] for k in RULE_INPUTS}, thresholds)
    accepted = v.accepted
    rows = []
    for i in range(n):
        err = columns["error"][i] is not None
        rows.append(
            {
                **{k: columns[k][i] for k in KEY},
                "accepted": bool(accepted[i]) and not err,
                "reasons": [] if err else v.reasons(i),
                "patterns": [] if err else v.pattern_list(i),
            }
        )
    return rows


def _mask_meta(sm: Any) -> dict[str, Any]:
    """A self mask for the shard metadata: source, reason, share and the mask as a base64 PNG."""
    import base64

    import cv2
    import numpy as np

    meta: dict[str, Any] = {"source": sm.source, "reason": sm.reason, "share": round(sm.share, 6)}
    if not sm.empty:
        ok, png = cv2.imencode(".png", sm.mask.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_BILEVEL, 1])
        if ok:
            meta["png_base64"] = base64.b64encode(png.tobytes()).decode()
    return meta


def build_scene_task(req: BuildRequest, job: SceneJob, progress: Any = None) -> SceneResult:
    """Label one scene and write its shard, verdict table and record. Runs in a worker."""
    from labelgen.pipeline import iter_scene_rows, scene_self_masks

    scene = job.scene
    counter = {"rows": 0, "errors": 0}

    def tick(n: int) -> None:
        if progress is not None:
            progress.put(n)

    try:
        adapter = open_adapter(req)
        model = open_model(req)
        masks = scene_self_masks(adapter, scene, req.config)

        def rows():
            for rec in iter_scene_rows(adapter, scene, model, req.config, tick, self_masks=masks):
                counter["rows"] += 1
                counter["errors"] += rec.error is not None
                yield rec.label_row()

        label_meta = {
            **job.label_meta,
            "dataset": scene.dataset,
            "split": scene.split,
            "model": model.identity,
            # per camera: where its ego-body mask came from, its share of the image, the mask itself
            "self_masks": {name: _mask_meta(sm) for name, sm in masks.items()},
        }
        write_scene(
            storage.location(req.out),
            scene.id,
            rows(),
            label_meta,
            job.verdict_meta,
            judge=lambda cols: judge_columns(cols, job.thresholds),
            row_group_rows=req.config.output.row_group_rows,
        )
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - a failing scene is reported, the build goes on
        # SystemExit too: sys.exit() in adapter or model code must not end a worker or the build.
        message = f"{type(exc).__name__}: {exc}"
        try:
            write_failure(storage.location(req.out), scene.id, message, job.label_meta.get("label_sha256"))
        except OSError:
            pass
        return SceneResult(scene.id, "failed", message=message)
    return SceneResult(scene.id, "built", rows=counter["rows"], errors=counter["errors"])
