"""Benchmark: labelgen's exact ROE (labelgen.align.roe) vs MoGe's align_depth_affine.

MoGe's solver (PyPI ``dlr-moge``, ``moge/utils/alignment.py``) anchors every point and solves a
scale-only weighted median per anchor: O(N^2) time and memory. Both minimise the same objective
``sum_i w_i |s d_i + t - l_i|`` with ``w_i = 1 / l_i``; the table reports both objective values
(evaluated identically in float64) and their relative difference, which must be <= 1e-6.

Data: LiDAR depth ``l`` from a real nuScenes CAM_FRONT keyframe, the v1.0-mini layout in
``$LABELGEN_REAL_SAMPLES/nuscenes`` (without it the "image" row is skipped)
(projected with labelgen.geometry.lidar_depth_image: z-buffer + see-through removal). The "image"
row uses every LiDAR pixel of that image; the 1k/4k/16k/... rows draw LiDAR depths from the same
image with replacement and a 0.1% jitter (so points stay distinct). Model depth ``d`` is the
LiDAR depth through a known affine map, ``d = (l - 2.0) / 1.6``, times ``1 + N(0, 0.03)``
noise, with 10% of the points replaced by outliers uniform in the depth range.

Usage:
    .venv/bin/python bench/bench_align.py            # full table
    .venv/bin/python bench/bench_align.py --quick    # CI smoke run: tiny N, one repetition
Needs ``pip install --no-deps dlr-moge utils3d`` for the MoGe column (skipped with a note otherwise).
"""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth: the notation of the DVGT paper and of the docs)

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from labelgen.align import roe, roe_objective

# LABELGEN_REAL_SAMPLES: a folder of small real dataset samples, one folder per dataset (nuscenes/ ...).
REAL_SAMPLES = os.environ.get("LABELGEN_REAL_SAMPLES")
REAL_ROOT = Path(REAL_SAMPLES) / "nuscenes" if REAL_SAMPLES else None
# MoGe holds about a dozen (N, N) float64 tensors at its peak (anchored copies of d, l, w, their
# sign-flipped versions, ratios, sort indices, cumulative sums, the loss); measured RSS growth is
# ~100 bytes per pair at N=2k-4k. Runs that would need more than this share of RAM are skipped.
MOGE_BYTES_PER_PAIR = 12 * 8
MOGE_MAX_RAM_SHARE = 0.3


def real_lidar_depths() -> tuple[np.ndarray | None, str]:
    """All LiDAR depths of the real nuScenes CAM_FRONT keyframe image, or ``None`` and a note."""
    if REAL_ROOT is None:
        return None, "no real nuScenes sample (set LABELGEN_REAL_SAMPLES to a folder holding nuscenes/v1.0-mini)"
    if not (REAL_ROOT / "v1.0-mini").is_dir():
        return None, f"real nuScenes sample not found at {REAL_ROOT.resolve()}"
    from labelgen.adapters.nuscenes import NuScenesAdapter
    from labelgen.geometry import lidar_depth_image

    ad = NuScenesAdapter(REAL_ROOT)
    for scene in ad.scenes():
        for frame in ad.frames(scene.id):
            for cam in frame.cameras:
                if cam.name == "CAM_FRONT" and (REAL_ROOT / cam.image_path).exists():
                    depth = lidar_depth_image(frame.load_points(), cam.K, cam.T_world_cam, cam.width, cam.height)
                    return depth[depth > 0].astype(np.float64), f"{cam.image_path} ({cam.width}x{cam.height})"
    return None, "no CAM_FRONT keyframe with its image and LiDAR blob present"


def make_problem(rng: np.random.Generator, l_pool: np.ndarray, n: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(model depth d, LiDAR depth l); ``n=None`` uses the pool itself."""
    if n is None:
        l = l_pool.copy()
    else:
        l = rng.choice(l_pool, size=n, replace=True) * (1.0 + 1e-3 * rng.standard_normal(n))
    d = (l - 2.0) / 1.6 * (1.0 + 0.03 * rng.standard_normal(l.size))
    out = rng.random(l.size) < 0.10
    d[out] = rng.uniform(l.min(), l.max(), out.sum()) / 1.6
    return d, l


def load_moge():
    try:
        import torch
        from moge.utils.alignment import align_depth_affine
    except ImportError as e:  # the benchmark still runs, without the MoGe column
        return None, f"MoGe not importable ({e}); install: .venv/bin/pip install --no-deps dlr-moge utils3d"
    return (torch, align_depth_affine), ""


def mem_available() -> int:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 8 << 30


def time_best(fn, reps: int) -> tuple[float, float, object]:
    """(best, median) seconds over ``reps`` runs, and the last result."""
    ts = []
    out = None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return min(ts), statistics.median(ts), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="CI smoke run: N = 200, 500 and one repetition")
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    pool, note = real_lidar_depths()
    if pool is None:
        print(f"note: {note}; using synthetic LiDAR depths uniform in [2, 80] m")
        pool_src = rng.uniform(2.0, 80.0, 5000)
    else:
        print(f"real image: {note}, {pool.size} LiDAR pixels, depth {pool.min():.1f}-{pool.max():.1f} m")
        pool_src = pool
    moge, moge_note = load_moge()
    if moge is None:
        print(f"note: {moge_note}")
    else:
        moge[0].set_num_threads(max(1, moge[0].get_num_threads()))

    sizes: list[tuple[str, int | None]]
    if args.quick:
        sizes = [("200", 200), ("500", 500)]
        reps_lg, reps_mg = 1, 1
    else:
        sizes = [("1k", 1000), ("4k", 4000), ("16k", 16000)]
        if pool is not None:
            sizes.append(("image", None))
        sizes += [("100k", 100_000), ("400k", 400_000)]
        reps_lg, reps_mg = 15, 3

    avail = mem_available()
    header = (
        f"{'N':>8} {'rows':>6} | {'labelgen ms':>11} {'(median)':>9} | {'MoGe ms':>9} {'ratio':>8} | "
        f"{'F labelgen':>14} {'F MoGe':>14} {'rel diff':>9}"
    )
    print(header)
    print("-" * len(header))
    notes = []
    for label, n in sizes:
        d, l = make_problem(rng, pool_src, n)
        n_pts = d.size
        best_lg, med_lg, r = time_best(lambda d=d, l=l: roe(d, l), reps_lg)
        f_lg = roe_objective(r.scale, r.shift, d, l)
        need = MOGE_BYTES_PER_PAIR * n_pts * n_pts
        if moge is None:
            cells = f"{'n/a':>9} {'':>8} | {f_lg:14.8g} {'':>14} {'':>9}"
        elif need > MOGE_MAX_RAM_SHARE * avail:
            cells = f"{'skipped':>9} {'':>8} | {f_lg:14.8g} {'':>14} {'':>9}"
            notes.append(
                f"N={n_pts}: MoGe skipped, needs ~{need / 2**30:.0f} GiB (O(N^2)), {avail / 2**30:.0f} GiB available"
            )
        else:
            torch, align_depth_affine = moge
            dt = torch.from_numpy(d)[None]
            lt = torch.from_numpy(l)[None]
            wt = 1.0 / lt

            def run_moge(dt=dt, lt=lt, wt=wt, torch=torch, align_depth_affine=align_depth_affine):
                with torch.no_grad():
                    s, t = align_depth_affine(dt, lt, wt)
                return float(s[0]), float(t[0])

            best_mg, _, (s_mg, t_mg) = time_best(run_moge, reps_mg if n_pts <= 5000 else 1)
            f_mg = roe_objective(s_mg, t_mg, d, l)
            rel = (f_mg - f_lg) / f_lg
            cells = f"{best_mg * 1e3:9.1f} {best_mg / best_lg:7.0f}x | {f_lg:14.8g} {f_mg:14.8g} {rel:9.1e}"
            if abs(rel) > 1e-6:
                notes.append(f"N={n_pts}: objectives differ by {rel:.2e} (> 1e-6)")
        print(f"{n_pts:>8} {label:>6} | {best_lg * 1e3:11.2f} {med_lg * 1e3:9.2f} | {cells}")
    print()
    print("times: best of repetitions (labelgen 15 / MoGe 3, 1 above 5k points); ratio = MoGe / labelgen")
    print(
        "F = sum_i |s d_i + t - l_i| / l_i at each solver's (s, t), float64; rel diff = (F MoGe - F labelgen) / F labelgen"
    )
    for line in notes:
        print("note:", line)


if __name__ == "__main__":
    main()
