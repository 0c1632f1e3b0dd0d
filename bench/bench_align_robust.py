"""Benchmark: which alignment resists model-depth outliers without hiding real model errors.

Compares, on the same points, DVGT's plain ROE (``roe``), the certified truncated ROE (``roe`` with
``trunc=tau``) and labelgen's ``roe_robust`` (truncated objective, cheap seeded search + descent) at
several ``tau``, on three kinds of data:

(a) **constructed far-depth outliers**: LiDAR depths log-uniform in 3-60 m, model depth
    ``d = (l - 1) / 1.3 * (1 + N(0, 2 %))``; a share of the points gets model depth U(100, 300) m
    and LiDAR depth U(5, 9) m (a near object the model puts far away: the leverage points that pull
    plain ROE to a flat plane). Score: AbsRel of the fit against the true line on the inliers.
(b) **the synthetic world** (``labelgen.synthetic``, nuScenes layout, ``sim`` model): every image as
    generated (clean or with one injected failure (a)-(e)), and every clean image once more with
    far-depth outliers injected into the model output: the fit pixels nearest (in the image) to a
    seeded random LiDAR pixel, ``--far-share`` of them (default 5 %), get model depth 150-300 m.
    When the world's ``truth/injections.json`` has pattern ``collapse`` images, they are scored too.
    Per method: AbsRel of the dense aligned label against the true depth (outside the outlier
    region; ``clean`` rows: every valid pixel), how many far-outlier images collapse
    (``structure_ratio < 0.2``), and -- the other side of robustness -- how many injected (b)-(d)
    images the depth rules would no longer reject (in-sample ``abs_rel <= abs_rel_max`` and
    ``delta1 >= delta1_min``, nuScenes thresholds): a fit that chases the largest consistent subset
    can make a structurally wrong label look good.
(c) **real samples** (nuScenes, KITTI, DDAD under ``LABELGEN_REAL_SAMPLES``;
    skipped when absent): the real projected LiDAR pixels of every camera. Model depth: the LiDAR
    itself densified from a seeded third of its pixels (nearest neighbour: real depth edges, real
    see-through and mixed pixels), times a smooth 3 % error field, under an affine ``(d - 1.3) / 1.7``;
    once as is and once with 5 % far-depth outliers. The other two thirds are the fit pixels: fit on a
    seeded half, AbsRel on the other half (held out), mean over 8 halves.

Usage: ``.venv/bin/python bench/bench_align_robust.py [--quick] [--world DIR] [--out DIR]``
(``--world`` reuses a generated world, e.g. ``bench/filter_quality.py --out DIR --keep``'s).
"""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth)

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from labelgen import align
from labelgen.filters.metrics import fit_metrics, fit_pixels, split_halves

REAL = Path(os.environ.get("LABELGEN_REAL_SAMPLES", ""))
COLLAPSE = 0.2  # structure_ratio below this: the fit lost the LiDAR's structure


def methods(full: bool) -> dict[str, Callable[[np.ndarray, np.ndarray], align.AlignResult]]:
    out: dict[str, Callable] = {"roe (plain)": align.roe}
    for tau in (0.2, 0.5, 1.0):
        if full:
            out[f"roe trunc={tau:g} (certified)"] = lambda d, l, tau=tau: align.roe(d, l, trunc=tau)
        out[f"roe_robust tau={tau:g}"] = lambda d, l, tau=tau: align.roe_robust(d, l, tau=tau)
    return out


def timed(fn: Callable, d: np.ndarray, l: np.ndarray) -> tuple[align.AlignResult, float]:
    t0 = time.perf_counter()
    r = fn(d, l)
    return r, time.perf_counter() - t0


def structure(r: align.AlignResult, d: np.ndarray, l: np.ndarray) -> float:
    if r.degenerate:
        return float("nan")
    qa = np.percentile(r.scale * d + r.shift, [25, 75])
    ql = np.percentile(l, [25, 75])
    return float((qa[1] - qa[0]) / max(ql[1] - ql[0], 1e-9))


# --- (a) constructed -------------------------------------------------------------------------------


def constructed(n: int, share: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    l = np.exp(rng.uniform(np.log(3), np.log(60), n))
    d = (l - 1.0) / 1.3 * (1 + rng.normal(0, 0.02, n))
    out = np.zeros(n, bool)
    out[rng.choice(n, int(round(share * n)), replace=False)] = True
    d[out] = rng.uniform(100, 300, out.sum())
    l[out] = rng.uniform(5, 9, out.sum())
    return d, l, ~out


def table_a(ms: dict, seeds: int) -> None:
    print("(a) constructed far-depth outliers: N = 4760, AbsRel of the fit on the inliers (mean of seeds), ms")
    names = list(ms)
    print(f"{'outliers':>8s} | " + " | ".join(f"{m:>26s}" for m in names))
    print("-" * (11 + 29 * len(names)))
    for share in (0.0, 0.02, 0.05, 0.10, 0.20, 0.40):
        cells = []
        for fn in ms.values():
            errs, times = [], []
            for seed in range(seeds):
                d, l, inl = constructed(4760, share, seed)
                r, dt = timed(fn, d, l)
                a = r.scale * d[inl] + r.shift
                errs.append(float(np.mean(np.abs(a - l[inl]) / l[inl])))
                times.append(dt)
            cells.append(f"{np.mean(errs):8.4f} {1e3 * np.median(times):7.1f} ms      ")
        print(f"{share:8.0%} | " + " | ".join(f"{c:>26s}" for c in cells))
    print()


# --- (b) synthetic world ---------------------------------------------------------------------------


def far_region(lin: np.ndarray, width: int, share: float, seed: int) -> np.ndarray:
    """Boolean over the fit pixels: the ``share`` nearest (in the image) to a seeded random one."""
    rng = np.random.default_rng(seed)
    v, u = np.divmod(lin, width)
    c = rng.integers(0, lin.size)
    dist = (u - u[c]) ** 2 + (v - v[c]) ** 2
    k = max(1, int(round(share * lin.size)))
    sel = np.zeros(lin.size, bool)
    sel[np.argsort(dist, kind="stable")[:k]] = True
    return sel


def world_images(world: Path, limit: int | None):
    """(image_path, pattern, model DepthOutput, SparseDepth lidar, truth depth) of every camera."""
    from labelgen.adapters import open_adapter
    from labelgen.config import load_config
    from labelgen.depth import load_model
    from labelgen.pipeline import PendingImage, SceneSettings, _prepare

    injected = {}
    inj_path = world / "truth" / "injections.json"
    if inj_path.is_file():
        injected = {r["image_path"]: r["pattern"] for r in json.loads(inj_path.read_text())}
    ad = open_adapter("nuscenes", str(world), version="v1.0-mini", split=None, options={})
    model = load_model("sim", dataset_root=str(world))
    settings = SceneSettings.from_config(load_config(None))
    n = 0
    for scene in ad.scenes():
        for frame in ad.frames(scene.id):
            points = np.asarray(frame.load_points(), dtype=np.float64)
            for cam in frame.cameras:
                p = _prepare(scene, frame, cam, points, None, settings)
                if not isinstance(p, PendingImage):
                    continue
                (out,) = model.predict([p.model_input()])
                with np.load(world / "truth" / f"{Path(cam.image_path).name.rsplit('.', 1)[0]}.npz") as z:
                    truth = np.asarray(z["depth"], np.float64)
                yield cam.image_path, injected.get(cam.image_path, "clean"), out, p.lidar, truth
                n += 1
                if limit and n >= limit:
                    return


def table_b(ms: dict, world: Path, limit: int | None, far_share: float, thr: dict) -> None:
    acc: dict[tuple[str, str], list] = defaultdict(list)
    counts: dict[str, int] = defaultdict(int)
    check_ms: dict[str, list[float]] = defaultdict(list)  # the 8-half fit checks, per image
    t0 = time.perf_counter()
    for k, (_path, pat, out, lidar, truth) in enumerate(world_images(world, limit)):
        d_full = out.depth.astype(np.float64)
        d, l = fit_pixels(out.depth, out.mask, lidar)
        d = d.astype(np.float64)
        l = l.astype(np.float64)
        keep = lidar.gather(out.mask) & np.isfinite(lidar.gather(out.depth))
        lin = lidar.lin[keep]
        variants = [(pat, d, None)]
        if pat == "clean":
            far = far_region(lin, lidar.width, far_share, k)
            d2 = d.copy()
            d2[far] = np.random.default_rng(k).uniform(150, 300, far.sum()) / 1.0
            variants.append(("far outliers", d2, lin[far]))
        valid = out.mask & (truth > 0)
        for vname, dv, far_lin in variants:
            counts[vname] += 1
            region = np.zeros(truth.shape, bool)
            if far_lin is not None:  # the label is wrong there for every method; scored elsewhere
                region.flat[far_lin] = True
            score = valid & ~region
            for name, fn in ms.items():
                r, dt = timed(fn, dv, l)
                if vname == "clean" and name in ("roe (plain)", "roe_robust tau=1"):
                    t1 = time.perf_counter()
                    fit_metrics(dv, l, r, fn)
                    check_ms[name].append(1e3 * (time.perf_counter() - t1))
                if r.degenerate:
                    acc[(vname, name)].append((np.nan, np.nan, False, dt, np.nan))
                    continue
                a_px = r.scale * dv + r.shift
                rel_in = np.abs(a_px - l) / l
                abs_rel_in = float(np.mean(rel_in[a_px > 0]))
                d1_in = float(np.mean(np.maximum(a_px / l, l / np.maximum(a_px, 1e-9))[a_px > 0] < 1.25))
                lab = r.scale * d_full[score] + r.shift
                ar_truth = float(np.mean(np.abs(lab - truth[score]) / truth[score]))
                passes = abs_rel_in <= thr["abs_rel_max"] and d1_in >= thr["delta1_min"]
                acc[(vname, name)].append((ar_truth, structure(r, dv, l), passes, dt, abs_rel_in))
    elapsed = time.perf_counter() - t0
    names = list(ms)
    print(
        f"(b) synthetic world {world}: {counts['clean']} clean images (+ each with {far_share:.0%} far-depth "
        f"outliers), injected: {', '.join(f'{k} {v}' for k, v in sorted(counts.items()) if k not in ('clean', 'far outliers'))}; "
        f"{elapsed:.0f} s"
    )
    print("AbsRel of the label vs the true depth (median over images) / collapsed images (structure_ratio < 0.2) /")
    print("images the depth rules pass (in-sample abs_rel and delta1 within the nuScenes thresholds) / median ms")
    print(f"{'images':14s} | " + " | ".join(f"{m:>34s}" for m in names))
    print("-" * (17 + 37 * len(names)))
    for vname in ["clean", "far outliers", "collapse", "a", "b", "c", "d", "e"]:
        if not counts.get(vname):
            continue
        cells = []
        for name in names:
            v = acc[(vname, name)]
            ar = np.nanmedian([x[0] for x in v])
            col = sum(1 for x in v if x[1] < COLLAPSE)
            ok = sum(1 for x in v if x[2])
            ms_ = 1e3 * np.median([x[3] for x in v])
            cells.append(f"{ar:7.4f} {col:4d} col {ok:4d}/{len(v):<4d}pass {ms_:6.1f}")
        print(f"{vname:14s} | " + " | ".join(f"{c:>34s}" for c in cells))
    for name, v in check_ms.items():
        print(
            f"fit checks (8 halves: scale_spread, held-out scores) with {name}: median {np.median(v):.1f} ms per image"
        )
    print()


# --- (c) real samples ------------------------------------------------------------------------------


def real_images():
    from labelgen.adapters import open_adapter
    from labelgen.config import load_config
    from labelgen.pipeline import PendingImage, SceneSettings, _prepare

    settings = SceneSettings.from_config(load_config(None))
    sets = [("nuscenes", REAL / "nuscenes", {"version": "v1.0-mini"}), ("kitti", REAL / "kitti_raw", {"stride": 1}),
            ("ddad", REAL / "ddad", {"stride": 1})]  # fmt: skip
    for name, root, kw in sets:
        if not root.is_dir():
            print(f"(c) {name}: no real sample at {root}; skipped")
            continue
        opts = {k: v for k, v in kw.items() if k != "version"}  # every frame (no rate subsampling)
        ad = open_adapter(name, str(root), version=kw.get("version"), split=None, options=opts)
        for scene in ad.scenes():
            for frame in ad.frames(scene.id):
                points = np.asarray(frame.load_points(), dtype=np.float64)
                for cam in frame.cameras:
                    p = _prepare(scene, frame, cam, points, None, settings)
                    if isinstance(p, PendingImage) and len(p.lidar) > 100:
                        yield name, cam.image_path, p.lidar


def densified_model(lidar, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo model depth at the LiDAR pixels not used to make it, and the mask of those pixels."""
    import cv2

    rng = np.random.default_rng(seed)
    n = len(lidar)
    src = rng.random(n) < 1 / 3
    h, w = lidar.height, lidar.width
    small = 4  # densify at 1/4 resolution (nearest source pixel), then upsample
    hs, ws = (h + small - 1) // small, (w + small - 1) // small
    v, u = np.divmod(lidar.lin, w)
    grid = np.zeros((hs, ws), np.float32)
    grid[v[src] // small, u[src] // small] = lidar.depth[src]
    have = grid > 0
    _, labels = cv2.distanceTransformWithLabels(
        (~have).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    vals = np.zeros(labels.max() + 1, np.float32)
    vals[labels[have]] = grid[have]
    dense = vals[labels]
    field = cv2.resize(rng.normal(0, 0.03, (4, 7)).astype(np.float32), (ws, hs), interpolation=cv2.INTER_CUBIC)
    model = (dense * (1 + field) - 1.3) / 1.7
    d = model[v // small, u // small].astype(np.float64)
    return d, ~src


def table_c(ms: dict) -> None:
    acc: dict[tuple[str, str, str], list] = defaultdict(list)
    n_img: dict[str, int] = defaultdict(int)
    checks: dict[str, list[float]] = defaultdict(list)  # the default's fit checks on the real LiDAR
    for k, (ds, _path, lidar) in enumerate(real_images()):
        d_all, fitpx = densified_model(lidar, k)
        l = lidar.depth[fitpx].astype(np.float64)
        d = d_all[fitpx]
        ok = d > 0
        d, l = d[ok], l[ok]
        n_img[ds] += 1
        lin = lidar.lin[fitpx][ok]
        far = far_region(lin, lidar.width, 0.05, k)
        d_far = d.copy()
        d_far[far] = np.random.default_rng(k).uniform(150, 300, far.sum())
        fitted = fit_metrics(d, l, align.fit(d, l), align.fit)
        for key in ("scale_spread", "shift_rel", "structure_ratio"):
            if fitted[key] is not None:
                checks[key].append(fitted[key])
        for vname, dv in (("as is", d), ("5% far", d_far)):
            for name, fn in ms.items():
                errs = []
                for half in split_halves(d.size, 8):
                    rest = np.ones(d.size, bool)
                    rest[half] = False
                    r = fn(dv[half], l[half])
                    score = rest & ~far  # the label is wrong on the far region for every method
                    if r.degenerate:
                        continue
                    a = r.scale * dv[score] + r.shift
                    errs.append(float(np.mean(np.abs(a - l[score]) / l[score])))
                acc[(ds, vname, name)].append(float(np.mean(errs)) if errs else None)
    if not n_img:
        return
    names = list(ms)
    print("(c) real LiDAR (densified-LiDAR pseudo model): held-out AbsRel (fit on a seeded half, scored on the")
    print("other half outside the far-outlier region; mean over 8 halves; mean over the images)")
    print(f"{'dataset':22s} | " + " | ".join(f"{m:>26s}" for m in names))
    print("-" * (25 + 29 * len(names)))
    for ds in n_img:
        for vname in ("as is", "5% far"):
            cells = [f"{np.nanmean([x for x in acc[(ds, vname, m)] if x is not None]):.4f}" for m in names]
            print(f"{ds + ' ' + vname + f' ({n_img[ds]})':22s} | " + " | ".join(f"{c:>26s}" for c in cells))
    for key, v in checks.items():
        q = np.percentile(v, [0, 50, 100])
        print(f"default fit on the real LiDAR ({len(v)} images): {key} min {q[0]:.4g} median {q[1]:.4g} max {q[2]:.4g}")
    print()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="few seeds, a small world, no certified solver")
    ap.add_argument("--world", type=Path, default=None, help="an existing synthetic world root (OUT/world)")
    ap.add_argument("--out", type=Path, default=None, help="where to generate the world (default: temporary)")
    ap.add_argument("--limit", type=int, default=None, help="at most this many world images")
    ap.add_argument("--far-share", type=float, default=0.05)
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: a,b,c")
    args = ap.parse_args()
    from labelgen.thresholds import thresholds_for

    skip = set(args.skip.split(",")) - {""}
    ms = methods(full=not args.quick)
    if "a" not in skip:
        table_a(ms, 2 if args.quick else 5)
    if "b" not in skip:
        world = args.world
        if world is None:
            from labelgen.synthetic import generate_world

            base = args.out or Path(tempfile.mkdtemp(prefix="labelgen-align-robust-"))
            world = generate_world(base, scenes=1 if args.quick else 3, samples=3, seed=0, inject=True).root
        table_b(ms, Path(world), args.limit, args.far_share, thresholds_for({}, "nuscenes"))
    if "c" not in skip:
        table_c(ms)
    return 0


if __name__ == "__main__":
    sys.exit(main())
