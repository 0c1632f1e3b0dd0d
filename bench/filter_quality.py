"""Filter quality benchmark: precision of the label filter per failure pattern, against known truth,
and the README's calibrate recipe measured against the same truth.

Builds an injected synthetic world (nuScenes layout, so the packaged nuScenes thresholds apply),
runs the full pipeline (projection, ``sim`` model, ROE, metrics, rules) and compares the verdicts
with ``truth/injections.json`` and the labels with the true depth ``truth/<stem>.npz``.

Printed per pattern:

* ``injected`` -- images with that injected failure;
* ``recall`` -- share of them rejected AND attributed to the pattern (the pattern is in ``patterns``);
* ``attrib`` -- among the rejected ones, share whose ``patterns`` contain that pattern;
* ``sole`` -- among the rejected ones, share whose ``patterns`` is exactly ``[that pattern]`` (no other
  pattern blamed as well); the attribution target is checked on this, the strict one;
* ``top rules`` -- the rules that fired most often on them.

Plus the false rejection rate on clean images (with the rules that rejected them) and the AbsRel
of the accepted labels against the synthetic truth (per image over the pixels where both the label
and the truth have depth, then the mean over images; pooled over pixels in brackets).

The two failure classes beyond (a)-(e) (``labelgen.synthetic``):

* ``collapse`` (far-depth model outliers that collapse plain ROE) is scored like (a)-(e) in the same
  table, attributed to the pattern of the rule ``alignment_collapse`` when the filter has that rule
  (picked up automatically); without it the row lists the rules that fire on those images and
  recall is ``n/a``.
* ``ego body`` (the vehicle's body in ``CAM_BACK``): the share of the stored LiDAR pixels of those
  images that lie inside the true body region, the share of the true body region that their dense
  labels cover, and how the images that show the body and have no other failure fare (accepted,
  their labels' AbsRel against the truth), for the default build (``[selfmask] mode = "auto"``: the
  synthetic world's known body) and for builds of the same world with other modes
  (``--selfmask-builds``, default ``off,data``: no masks, which shows the failure, and masks derived
  from the images, as on DDAD); with masks on, both shares must be 0. The per-class table of each
  extra build follows (the ego-body images count as clean where masks are on), and the data masks'
  IoU with the true body, false positives on the other cameras and cost.

Targets: recall >= 0.95 every pattern, attribution >= 0.9, false rejection <= 5 %, accepted-label
AbsRel <= 0.03; recipe: recall after >= recall before for every pattern; ego body: no stored LiDAR
pixel and no label inside the true body region once masked.

Usage::

    .venv/bin/python bench/filter_quality.py                 # 9 scenes x 8 samples x 6 cameras = 432 images
    .venv/bin/python bench/filter_quality.py --quick         # 3 x 3 x 6 = 54 images, smoke run
    .venv/bin/python bench/filter_quality.py --out /tmp/fq --keep   # keep the world and labels
    .venv/bin/python bench/filter_quality.py --recipe "--drop abs_rel=5% --drop delta1=5%"
    .venv/bin/python bench/filter_quality.py --out /tmp/fq --reuse  # re-measure an existing world and build
    .venv/bin/python bench/filter_quality.py --world /tmp/fq/world --out /tmp/fq2  # label an existing world again
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import shlex
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from click.testing import CliRunner

from labelgen.build import BuildRequest, run_build
from labelgen.cli import cli
from labelgen.config import load_config
from labelgen.filters.calibrate import current_thresholds, load_build_metrics, parse_drop, propose_thresholds
from labelgen.filters.rules import PATTERNS, RULE_INPUTS, RULE_PATTERNS, RULES, evaluate
from labelgen.manifests.store import read_build
from labelgen.synthetic import generate_world
from labelgen.thresholds import thresholds_for

try:  # every codec, by its magic bytes
    from labelgen.manifests.codec import decode_depth as decode_depth_blob
except ImportError:  # older labelgen: PNG-16 only
    from labelgen.manifests.codec import decode_depth_png16 as decode_depth_blob

TARGETS = {"recall": 0.95, "attribution": 0.9, "false_rejection": 0.05, "abs_rel": 0.03}
# What the README's calibrate section tells users to run.
README_RECIPE = "--drop abs_rel=5%"
DEFAULT_SWEEP = "abs_rel=1%,abs_rel=5%,abs_rel=10%,abs_rel=20%,delta1=5%,delta1=20%,all=5%"
# The failure classes beyond (a)-(e), as truth/injections.json names them.
COLLAPSE = "collapse"
EGO_BODY = "ego_body"
COLLAPSE_RULE = "alignment_collapse"


def collapse_key() -> str | None:
    """The pattern the filter blames a collapse on: that of its rule ``alignment_collapse``, or None
    while the filter has no such rule."""
    if COLLAPSE_RULE not in RULES:
        return None
    pats = RULE_PATTERNS[COLLAPSE_RULE]
    if isinstance(pats, str):  # a pattern name, or a string of one-letter patterns
        pats = [pats] if pats in PATTERNS else list(pats)
    new = [p for p in pats if p not in ("a", "b", "c", "d", "e")]
    return (new or list(pats) or [None])[0]


def failure_classes() -> list[tuple[str, str, str | None]]:
    """``(row label, injected pattern, attribution key)`` of every scored class: (a)-(e), then collapse."""
    return [(p, p, p) for p in ("a", "b", "c", "d", "e")] + [(COLLAPSE, COLLAPSE, collapse_key())]


def decode(blob: bytes) -> np.ndarray:
    return np.asarray(decode_depth_blob(blob), dtype=np.float64)


def truth_depth(world: Path, image_path: str) -> np.ndarray:
    with np.load(world / "truth" / f"{Path(image_path).name.rsplit('.', 1)[0]}.npz") as z:
        return np.asarray(z["depth"], dtype=np.float64)


def label_abs_rel(world: Path, row: dict) -> tuple[float, float, int]:
    """(per-image AbsRel, sum of |a - D| / D, pixel count) of one accepted label against the truth."""
    a = decode(row["depth"])
    D = truth_depth(world, row["image_path"])
    sel = (a > 0) & (D > 0)
    err = np.abs(a[sel] - D[sel]) / D[sel]
    return float(err.mean()) if err.size else float("nan"), float(err.sum()), int(err.size)


def score(
    by_path: dict[str, dict[str, Any]], injected: dict[str, str], clean_patterns: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Per failure class (recall, attribution, sole attribution, rules; :func:`failure_classes`) and on
    clean images (false rejection) of verdicts ``{image_path: {accepted, reasons, patterns, error}}``.
    Images injected with a pattern in ``clean_patterns`` count as clean (the ego body once masked).
    A class without an attribution key (collapse before the filter has its rule) has recall,
    attribution and sole ``nan``."""
    out: dict[str, Any] = {"patterns": {}}
    for label, pat, key in failure_classes():
        rs = [by_path[p] for p, q in injected.items() if q == pat and by_path[p]["error"] is None]
        rej = [r for r in rs if not r["accepted"]]
        nan = float("nan")
        hit = [r for r in rej if key in r["patterns"]] if key else []
        exact = [r for r in rej if list(r["patterns"]) == [key]] if key else []
        out["patterns"][label] = {
            "n": len(rs),
            "rejected": len(rej),
            "recall": len(hit) / len(rs) if rs and key else nan,
            "attrib": len(hit) / len(rej) if rej and key else nan,
            "sole": len(exact) / len(rej) if rej and key else nan,
            "rules": Counter(x for r in rs for x in r["reasons"]).most_common(3),
            "blamed": Counter("+".join(r["patterns"]) or "-" for r in rs).most_common(3),
            "scored": key is not None,
        }
    clean = [
        r for p, r in by_path.items() if (injected.get(p) in clean_patterns or p not in injected) and r["error"] is None
    ]
    clean_rej = [r for r in clean if not r["accepted"]]
    out["clean"] = len(clean)
    out["false_rejected"] = len(clean_rej)
    out["false_rejection"] = len(clean_rej) / len(clean) if clean else float("nan")
    out["false_rules"] = Counter(x for r in clean_rej for x in r["reasons"]).most_common(4)
    return out


def label_of(pat: str) -> str:
    return f"({pat})" if len(pat) == 1 else pat


def print_table(s: dict[str, Any], head: str) -> bool:
    """The per-class table and the clean line of a :func:`score`; returns whether the targets hold."""
    print(head)
    print("-" * 100)
    ok = True
    for pat, p in s["patterns"].items():
        if len(pat) == 1 or (p["scored"] and p["n"]):
            ok &= bool(p["n"]) and p["recall"] >= TARGETS["recall"] and p["sole"] >= TARGETS["attribution"]

        def num(v: float, p: dict = p) -> str:
            return f"{v:7.3f}" if p["scored"] else f"{'n/a':>7s}"

        print(
            f"{label_of(pat):8s} {p['n']:8d} {num(p['recall'])} {num(p['attrib'])} {num(p['sole'])} {p['rejected']:8d}  "
            f"{', '.join(f'{k} {v}' for k, v in p['rules'])} ({', '.join(f'{k}:{v}' for k, v in p['blamed'])})"
        )
    ok &= s["false_rejection"] <= TARGETS["false_rejection"]
    print("-" * 100)
    print(
        f"clean    {s['clean']:8d}  false rejection {s['false_rejection']:.3f} ({s['false_rejected']} images"
        + (f": {', '.join(f'{k} {v}' for k, v in s['false_rules'])}" if s["false_rules"] else "")
        + ")"
    )
    return ok


def _body_truth(world: Path, inj_records: list[dict]) -> dict[str, np.ndarray]:
    """The true ego-body mask of every image that shows the body, by image path."""
    masks: dict[str, np.ndarray] = {}
    by_file: dict[str, np.ndarray] = {}
    for r in inj_records:
        eb = r.get("ego_body")
        if eb:
            if eb["mask_path"] not in by_file:
                by_file[eb["mask_path"]] = cv2.imread(str(world / eb["mask_path"]), cv2.IMREAD_GRAYSCALE) > 0
            masks[r["image_path"]] = by_file[eb["mask_path"]]
    return masks


def _inside(rows: list[dict], truth: dict[str, np.ndarray], masks: dict[str, Any] | None) -> tuple[float, int, float]:
    """(share of the rows' LiDAR pixels inside the true body, that pixel count, share of the true body
    covered by their dense labels), pooled over the rows, after applying ``masks`` (by image path)."""
    from labelgen.geometry import SparseDepth
    from labelgen.selfmask import apply_to_dense, apply_to_sparse

    lid_in = lid_all = cover = body_px = 0
    for r in rows:
        body = truth[r["image_path"]]
        m = masks.get(r["image_path"]) if masks else None
        if r.get("lidar_depth"):
            sp = apply_to_sparse(SparseDepth.from_dense(decode(r["lidar_depth"])), m)
            lid_in += int(body.reshape(-1)[sp.lin].sum())
            lid_all += len(sp)
        if r.get("depth"):
            label = apply_to_dense(decode(r["depth"]), m)
            cover += int(((label > 0) & body).sum())
            body_px += int(body.sum())
    return lid_in / max(1, lid_all), lid_in, cover / max(1, body_px)


def scene_self_masks(world: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Self masks of every image of the world by image path: (data, geometry, stats). ``stats`` has the
    data masks' IoU with the truth on the body cameras, their share on the other cameras and their cost."""
    from labelgen.adapters import open_adapter
    from labelgen.selfmask import compute_scene_masks, geometry_masks, synthetic_ego_body

    adapter = open_adapter("nuscenes", world, version="v1.0-mini")
    data: dict[str, Any] = {}
    geometry: dict[str, Any] = {}
    ious: list[float] = []
    others: list[float] = []
    refused: list[str] = []
    t_data = 0.0
    n_img = 0
    for scene in adapter.scenes():
        frames = list(adapter.frames(scene.id))
        t0 = time.perf_counter()
        dm = compute_scene_masks(frames)
        t_data += time.perf_counter() - t0
        n_img += sum(len(f.cameras) for f in frames)
        body = synthetic_ego_body(world, scene.id)
        gm = geometry_masks(body, frames[0].cameras) if body is not None else {}
        for name, sm in dm.items():
            g = gm.get(name)
            if g is not None and not g.empty:
                ious.append(float((sm.mask & g.mask).sum() / max(1, (sm.mask | g.mask).sum())))
                if sm.empty:
                    refused.append(f"{scene.id}/{name} ({sm.stats.get('frames', 0)} frames): {sm.reason}")
            else:
                others.append(sm.share)
        for fr in frames:
            for cam in fr.cameras:
                data[cam.image_path] = dm.get(cam.name)
                geometry[cam.image_path] = gm.get(cam.name)
    n_scenes = len(adapter.scenes())
    stats = {
        "iou": ious,
        "other_share": float(np.mean(others)) if others else 0.0,
        "refused": refused,
        "ms_per_scene": 1000.0 * t_data / max(1, n_scenes),
        "ms_per_image": 1000.0 * t_data / max(1, n_img),
    }
    return data, geometry, stats


def build_with_selfmask(req: BuildRequest, mode: str, out: Path, reuse: bool) -> float:
    """The same build with ``[selfmask] mode = mode`` into ``out``; returns its wall time."""
    cfg = copy.deepcopy(req.config)
    cfg.selfmask.mode = mode
    sub = dataclasses.replace(req, out=str(out), config=cfg, overwrite=not (reuse and (out / "manifest.json").exists()))
    t0 = time.perf_counter()
    run_build(sub, show_progress=False)
    return time.perf_counter() - t0


def _body_rows(out: Path, truth: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    cols = ["image_path", "depth", "lidar_depth", "accepted", "reasons", "patterns", "error"]
    return [r for r in read_build(out, columns=cols).to_pylist() if r["image_path"] in truth]


def _body_line(label: str, world: Path, rows: list[dict], truth: dict, injected: dict[str, str]) -> None:
    """One row of the ego-body table: LiDAR and labels inside the true body, and how the images that
    show the body and have no other failure fared (accepted, and their labels' AbsRel vs the truth)."""
    lid, n_px, cover = _inside(rows, truth, None)
    only = [r for r in rows if injected.get(r["image_path"]) == EGO_BODY and r["error"] is None]
    acc = [r for r in only if r["accepted"]]
    errs = [label_abs_rel(world, r)[0] for r in acc]
    err = f"{np.nanmean(errs):.4f}" if errs else "-"
    rules = Counter(x for r in only if not r["accepted"] for x in r["reasons"]).most_common(2)
    print(
        f"{label:24s} {lid:9.4f} {n_px:8d} {cover:9.4f}   {len(acc):3d}/{len(only):<3d} {err:>8s}  "
        + (", ".join(f"{k} {v}" for k, v in rules) or "-")
    )


def report_ego_body(
    world: Path,
    base: Path,
    out: Path,
    inj_records: list[dict],
    modes: list[str],
    head: str,
    injected: dict[str, str],
    req: BuildRequest,
    reuse: bool,
) -> bool:
    """The ego-body section: LiDAR pixels and labels inside the true body region in this build (its
    ``[selfmask]`` config) and in builds with ``modes`` (e.g. ``off``, ``data``), the per-class table of
    each of those builds (the ego-body images count as clean where masks are on), the data masks'
    quality and cost. Returns whether every masked build left no LiDAR pixel and no label on the body
    and met the targets."""
    truth = _body_truth(world, inj_records)
    rows = _body_rows(out, truth)
    n_only = sum(injected.get(r["image_path"]) == EGO_BODY for r in rows)
    print()
    print(f"ego body: {len(rows)} images show it (CAM_BACK), {n_only} with no other failure")
    data, _geometry, st = scene_self_masks(world)
    iou = st["iou"]
    if iou:
        print(
            f"data masks: IoU with the true body {np.mean(iou):.3f} (min {np.min(iou):.3f}, {len(iou)} scene cameras); "
            f"share of the image masked on cameras without a body {st['other_share']:.4f}; cost "
            f"{st['ms_per_scene']:.0f} ms per scene, {st['ms_per_image']:.1f} ms per image (wall)"
        )
    for line in st["refused"]:
        print(f"  no data mask for {line}")
    print()
    print(f"{'[selfmask] mode':24s} {'LiDAR px on body':>18s} {'label':>9s}   {'body-only images':>16s}")
    print(f"{'':24s} {'share':>9s} {'pixels':>8s} {'covers':>9s}   {'accepted':>7s} {'AbsRel':>8s}  rejected by")
    print("-" * 96)
    mode_here = getattr(getattr(req.config, "selfmask", None), "mode", "off")
    _body_line(f"{mode_here} (this build)", world, rows, truth, injected)
    ok = True
    if mode_here != "off":
        ok &= _inside(rows, truth, None)[1] == 0 and _inside(rows, truth, None)[2] == 0.0
    tables = []
    for mode in modes:
        sub = base / f"labels-selfmask-{mode}"
        wall = build_with_selfmask(req, mode, sub, reuse)
        sub_rows = _body_rows(sub, truth)
        _body_line(f"{mode} ({wall:.0f} s)", world, sub_rows, truth, injected)
        if mode != "off":
            lid, n_px, cover = _inside(sub_rows, truth, None)
            ok &= n_px == 0 and cover == 0.0
        cols = ["image_path", "accepted", "reasons", "patterns", "error"]
        tables.append((mode, {r["image_path"]: r for r in read_build(sub, columns=cols).to_pylist()}))
    print("-" * 96)
    print(f"ego body masked (no LiDAR pixel, no label on the true body where masks are on): {'PASS' if ok else 'FAIL'}")
    for mode, by_path in tables:
        print()
        clean = () if mode == "off" else (EGO_BODY,)
        print(f"[selfmask] mode = {mode!r}" + ("; ego-body images count as clean:" if clean else ":"))
        good = print_table(score(by_path, injected, clean_patterns=clean), head)
        if mode != "off":
            ok &= good
    return ok


def run_recipe(out: Path, base: Path, recipe: str, rows: list[dict[str, Any]]) -> tuple[dict, dict, str, str]:
    """Run ``labelgen calibrate OUT <recipe>`` and re-judge ``rows`` with the calibrated thresholds.

    Returns (verdicts by image path, calibrated thresholds, calibrate's stdout, its stderr).
    """
    target = base / "calibrated.toml"
    args = ["calibrate", str(out), *shlex.split(recipe), "--out", str(target)]
    res = CliRunner().invoke(cli, args)
    if res.exit_code != 0:
        raise SystemExit(f"labelgen {' '.join(args)} failed ({res.exit_code}): {res.output}")
    if not target.exists():
        raise SystemExit(f"labelgen {' '.join(args)} proposed nothing:\n{res.stdout}")
    thresholds = thresholds_for(load_config(target).filter, "nuscenes")
    cols = {k: [r[k] for r in rows] for k in RULE_INPUTS}
    v = evaluate(cols, thresholds)
    judged = {}
    for i, r in enumerate(rows):
        err = r["error"] is not None
        judged[r["image_path"]] = {
            "accepted": bool(v.accepted[i]) and not err,
            "reasons": [] if err else v.reasons(i),
            "patterns": [] if err else v.pattern_list(i),
            "error": r["error"],
        }
    return judged, thresholds, res.stdout, res.stderr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=9)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--share", type=float, default=0.3, help="share of images with an injected failure")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="3 scenes x 3 samples (54 images)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--recipe", default=README_RECIPE, help=f"calibrate options to measure (default {README_RECIPE!r})")
    ap.add_argument(
        "--sweep",
        default=DEFAULT_SWEEP,
        help="comma-separated METRIC=P%% drops to measure one by one ('' for none)",
    )
    ap.add_argument("--reuse", action="store_true", help="reuse the world and labels under --out if present")
    ap.add_argument(
        "--world", type=Path, default=None, help="label this synthetic world (OUT/world) instead of one generated"
    )
    ap.add_argument("--collapse-share", type=float, default=0.05, help="share of images with far-depth outliers")
    ap.add_argument("--no-ego-body", action="store_true", help="a world without the ego body in CAM_BACK")
    ap.add_argument(
        "--selfmask-builds",
        default="off,data",
        help="comma-separated [selfmask] modes to build the world again with, next to the default build "
        "(auto: the known body of the synthetic world); '' for none",
    )
    args = ap.parse_args()
    if args.quick:
        args.scenes, args.samples = 3, 3

    base = args.out or Path(tempfile.mkdtemp(prefix="labelgen-filter-quality-"))
    t0 = time.perf_counter()
    out = base / "labels"
    reuse = args.reuse and (out / "manifest.json").exists() and any(base.glob("*/truth/injections.json"))
    if args.world is not None:
        world = args.world  # labelled afresh (unless --reuse finds labels under --out)
        if not (world / "truth" / "injections.json").is_file():
            raise SystemExit(f"--world {world}: not a synthetic world (no truth/injections.json)")
        wj = json.loads((world / "truth" / "world.json").read_text())
        args.scenes, args.samples = len(wj["scenes"]), wj["parameters"]["samples"]
        args.seed, args.share = wj["seed"], wj["parameters"]["inject_share"]
    elif reuse:
        world = next(base.glob("*/truth/injections.json")).parent.parent
    else:
        world = generate_world(
            base,
            scenes=args.scenes,
            samples=args.samples,
            seed=args.seed,
            inject_share=args.share,
            ego_body=not args.no_ego_body,
            collapse_share=args.collapse_share,
        ).root
    t_world = time.perf_counter() - t0
    req = BuildRequest(
        dataset="nuscenes",
        root=str(world),
        out=str(out),
        model="sim",
        config=load_config(None),
        version="v1.0-mini",
        workers=args.workers,
        overwrite=True,
    )
    t1 = time.perf_counter()
    req.overwrite = not reuse
    summary = run_build(req, show_progress=False)  # with --reuse: resumes, every scene is kept
    t_build = time.perf_counter() - t1

    cols = ["image_path", "accepted", "reasons", "patterns", "error", *RULE_INPUTS]
    rows = read_build(out, columns=cols).to_pylist()  # label columns joined with the verdicts
    inj_records = json.loads((world / "truth" / "injections.json").read_text())
    injected = {r["image_path"]: r["pattern"] for r in inj_records}
    by_path = {r["image_path"]: r for r in rows}
    missing = sorted(set(injected) - set(by_path))
    if missing:
        print(f"error: {len(missing)} injected images have no shard row, e.g. {missing[0]}", file=sys.stderr)
        return 2
    errors = [r for r in rows if r["error"] is not None]

    n_class = Counter(injected.values())
    print(
        f"world: {args.scenes} scenes x {args.samples} samples x 6 cameras = {len(rows)} images, seed {args.seed}, "
        f"{sum(n_class[p] for p in 'abcde')} with (a)-(e) ({args.share:.0%}), {n_class[COLLAPSE]} collapse, "
        f"{sum(bool(r.get('ego_body')) for r in inj_records)} showing the ego body; generate {t_world:.1f} s, "
        f"build {t_build:.1f} s ({args.workers} workers); {len(errors)} error rows"
    )
    if collapse_key() is None:
        print(f"(the filter has no rule {COLLAPSE_RULE!r} yet: the collapse row lists the rules that fire, recall n/a)")
    print()
    head = (
        f"{'pattern':8s} {'injected':>8s} {'recall':>7s} {'attrib':>7s} {'sole':>7s} {'rejected':>8s}  "
        "top rules (patterns blamed)"
    )
    ok = True
    s = score(by_path, injected)
    ok &= print_table(s, head)

    accepted = [r["image_path"] for r in rows if r["accepted"] and r["error"] is None]
    full = {r["image_path"]: r for r in read_build(out, columns=["image_path", "depth"]).to_pylist()}
    per_img, tot, npx = [], 0.0, 0
    leaked: Counter[str] = Counter()
    for path in accepted:
        m, s_, n = label_abs_rel(world, full[path])
        per_img.append(m)
        tot += s_
        npx += n
        if path in injected:
            leaked[injected[path]] += 1
    mean_abs_rel = float(np.nanmean(per_img)) if per_img else float("nan")
    worst = float(np.nanmax(per_img)) if per_img else float("nan")
    ok &= mean_abs_rel <= TARGETS["abs_rel"]
    ok_main = ok
    print(
        f"accepted {len(accepted):8d}  AbsRel vs truth {mean_abs_rel:.4f} per image (pooled {tot / max(npx, 1):.4f}, "
        f"worst image {worst:.4f}); injected images accepted: {dict(leaked) or 'none'}"
    )
    print()
    print(
        f"targets: recall >= {TARGETS['recall']}, sole attribution >= {TARGETS['attribution']}, false rejection <= "
        f"{TARGETS['false_rejection']}, accepted AbsRel <= {TARGETS['abs_rel']}: {'PASS' if ok_main else 'FAIL'}"
    )

    # --- the ego body: stored LiDAR and labels inside the true body region, then masked --------------
    if any(r.get("ego_body") for r in inj_records):
        modes = [x.strip() for x in args.selfmask_builds.split(",") if x.strip()]
        from labelgen.selfmask import MODES

        if set(modes) - set(MODES):
            raise SystemExit(f"--selfmask-builds takes modes of {MODES}, not {args.selfmask_builds!r}")
        ok &= report_ego_body(world, base, out, inj_records, modes, head, injected, req, reuse)

    # --- the calibrate recipe ---------------------------------------------------------------------
    judged, cal, cal_out, cal_err = run_recipe(out, base, args.recipe, rows)
    before = thresholds_for(load_config(None).filter, "nuscenes")
    changed = {k: (before[k], cal[k]) for k in before if cal[k] != before[k]}
    s2 = score(judged, injected)
    print()
    print(f"recipe: labelgen calibrate OUT {args.recipe} --out calibrated.toml, then re-judged with evaluate()")
    print("changed: " + (", ".join(f"{k} {a:.4g} -> {b:.4g}" for k, (a, b) in changed.items()) or "nothing"))
    for line in cal_err.splitlines():
        print(f"  calibrate said: {line}")
    print(f"{'pattern':8s} {'injected':>8s} {'recall before':>14s} {'recall after':>13s} {'sole after':>11s}")
    print("-" * 60)
    kept = True
    for pat in s["patterns"]:
        a, b = s["patterns"][pat], s2["patterns"][pat]
        kept &= not (b["recall"] < a["recall"])
        print(f"{label_of(pat):8s} {a['n']:8d} {a['recall']:14.3f} {b['recall']:13.3f} {b['sole']:11.3f}")
    print("-" * 60)
    print(
        f"clean    {s['clean']:8d}  false rejections before {s['false_rejected']} ({s['false_rejection']:.3f}), "
        f"after {s2['false_rejected']} ({s2['false_rejection']:.3f})"
        + (f": {', '.join(f'{k} {v}' for k, v in s2['false_rules'])}" if s2["false_rules"] else "")
    )
    print(f"recipe keeps the recall of every pattern: {'PASS' if kept else 'FAIL'}")
    ok &= kept

    # --- drop sweep: where a percentile drop starts to lose recall (same code path as calibrate) ----
    if args.sweep:
        print()
        print("drop sweep (propose_thresholds on the build's metrics, re-judged with evaluate):")
        print(f"{'drop':16s} {'proposed':34s} {'warned':>6s} {'min recall':>10s} {'lost':>12s} {'false rej':>9s}")
        print("-" * 92)
        bm = load_build_metrics(out)
        current, _ = current_thresholds(out, bm)
        cols_np = {k: np.array([np.nan if r[k] is None else float(r[k]) for r in rows]) for k in RULE_INPUTS}
        errs = np.array([r["error"] is not None for r in rows])
        for item in args.sweep.split(","):
            prop = propose_thresholds(bm.columns, current, parse_drop([item]), "nuscenes")
            v = evaluate(cols_np, prop.thresholds)
            sw = score(
                {
                    r["image_path"]: {
                        "accepted": bool(v.accepted[i]) and not errs[i],
                        "reasons": v.reasons(i),
                        "patterns": v.pattern_list(i),
                        "error": r["error"],
                    }
                    for i, r in enumerate(rows)
                },
                injected,
            )
            rec = {q: d["recall"] for q, d in sw["patterns"].items() if d["scored"] and d["n"]}
            lost = ", ".join(f"{q} {rec[q]:.2f}" for q in rec if rec[q] < s["patterns"][q]["recall"]) or "-"
            keys = ", ".join(f"{k} {prop.thresholds[k]:.4g}" for k in prop.proposed)
            if len(prop.proposed) > 2:
                keys = f"{len(prop.proposed)} thresholds"
            print(
                f"{item:16s} {keys:34s} {'yes' if prop.warnings else 'no':>6s} {min(rec.values()):10.3f} "
                f"{lost:>12s} {sw['false_rejected']:9d}"
            )

    print(f"manifest: {summary.manifest['totals']}")
    if args.keep or args.out is not None:
        print(f"kept: {base}")
    else:
        shutil.rmtree(base, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
