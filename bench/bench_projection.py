"""Benchmark: one nuScenes LiDAR sweep projected into six cameras, labelgen vs nuscenes-devkit.

Usage::

    .venv/bin/python bench/bench_projection.py [--root NUSCENES_ROOT] [--repeats 30] [--quick]
        [--geometry-module path/to/geometry.py]   # time another version of labelgen/geometry.py

Rows (median and min over repeats, same data, same process, BLAS limited to one thread):

* devkit: six ``NuScenesExplorer.map_pointcloud_to_image`` calls (its API reads the ``.pcd.bin``
  and opens the image header on every call; no z-buffer).
* devkit, cloud preloaded: the same six calls with ``LidarPointCloud.from_file`` patched to
  return a copy of a cloud read once (isolates its projection arithmetic).
* labelgen projection only: six ``project_world_points`` (the devkit's output, for reference).
* labelgen ``lidar_depth_sparse``: the same projection, z-buffer and see-through removal with
  the occupied pixels as output (like the devkit's point list), no dense image; the compiled
  numba kernel of ``labelgen/_kernels.py`` (the number the >= 10x target is about).
* labelgen ``lidar_depth_sparse_numpy``: its numpy reference (identical pixels and depths).
* labelgen ``lidar_depth_image``: six dense depth images with z-buffer and see-through removal,
  from world points already loaded (the kernel's output scattered into a fresh image).
* labelgen load + ``lidar_depth_image``: ``Frame.load_points()`` from disk once, then the six images.
* labelgen ``lidar_depth_image`` one at a time: each image dropped before the next (the
  pipeline's pattern), so its memory is reused instead of freshly page-faulted.
* floor: allocating six dense float32 images and writing the occupied pixels, nothing else; a
  lower bound for any implementation that returns the six images.

The kernel's one-off JIT compile (or, with numba's on-disk cache, the cache load) happens in the
warm-up call of every row and is reported separately; it is never in the timed repeats.

Requires nuscenes-devkit (``pip install --no-deps nuscenes-devkit pyquaternion cachetools scikit-learn``).
``--quick`` runs 2 repeats (CI smoke run); it still checks that labelgen and the devkit keep the
same points.
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread for both sides: the machine is shared, and the devkit's float64 x float32
# np.dot otherwise spreads over busy cores, which makes its timings swing by 5x between runs.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from labelgen import geometry  # noqa: E402
from labelgen.adapters.nuscenes import NuScenesAdapter  # noqa: E402


def _timeit(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()  # warm-up (imports, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, min(times) * 1e3


def _load_geometry(path: str | None):
    if path is None:
        return geometry
    spec = importlib.util.spec_from_file_location("geometry_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the module executes
    spec.loader.exec_module(mod)
    return mod


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    samples = os.environ.get("LABELGEN_REAL_SAMPLES")  # a folder of small real dataset samples
    ap.add_argument(
        "--root",
        default=str(Path(samples) / "nuscenes") if samples else None,
        help="a nuScenes v1.0-mini layout with one keyframe (default: $LABELGEN_REAL_SAMPLES/nuscenes)",
    )
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--quick", action="store_true", help="2 repeats: a smoke run for CI")
    ap.add_argument("--geometry-module", default=None, help="a geometry.py file to time instead of labelgen's")
    args = ap.parse_args()
    repeats = 2 if args.quick else args.repeats
    if args.root is None:
        print("no nuScenes sample: pass --root (a v1.0-mini layout) or set LABELGEN_REAL_SAMPLES", file=sys.stderr)
        return 2
    root = Path(args.root).resolve()
    if not (root / "v1.0-mini").is_dir():
        print(f"nuScenes sample not found at {root} (expected v1.0-mini/); pass --root", file=sys.stderr)
        return 2
    try:
        import nuscenes.nuscenes as nsmod
        from nuscenes.nuscenes import NuScenes
    except ImportError:
        print("nuscenes-devkit not installed: pip install --no-deps nuscenes-devkit pyquaternion cachetools "
              "scikit-learn", file=sys.stderr)  # fmt: skip
        return 2
    geo = _load_geometry(args.geometry_module)

    adapter = NuScenesAdapter(root)
    frame = next(adapter.frames(adapter.scenes()[0].id))
    points = frame.load_points()
    cams = frame.cameras
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    sample = nusc.get("sample", frame.meta["sample_token"])
    lidar_tok = sample["data"]["LIDAR_TOP"]
    cam_toks = [sample["data"][c.name] for c in cams]

    def devkit() -> list:
        return [nusc.explorer.map_pointcloud_to_image(lidar_tok, t) for t in cam_toks]

    original_from_file = nsmod.LidarPointCloud.from_file
    raw = np.fromfile(root / nusc.get("sample_data", lidar_tok)["filename"], dtype=np.float32)

    def cached_from_file(cls, file_name: str):
        # exactly what from_file builds (a (4, N) view of an (N, 5) array), minus the file read
        return cls(raw.copy().reshape(-1, 5)[:, :4].T)

    def devkit_preloaded() -> list:
        nsmod.LidarPointCloud.from_file = classmethod(cached_from_file)
        try:
            return devkit()
        finally:
            nsmod.LidarPointCloud.from_file = original_from_file

    def lg_project() -> list:
        return [geo.project_world_points(points, c.K, c.T_world_cam, c.width, c.height) for c in cams]

    def lg_depth() -> list:
        return [geo.lidar_depth_image(points, c.K, c.T_world_cam, c.width, c.height) for c in cams]

    def lg_depth_one_at_a_time() -> None:
        for c in cams:  # the pipeline's pattern: each image is consumed before the next is made
            geo.lidar_depth_image(points, c.K, c.T_world_cam, c.width, c.height)

    has_numpy_ref = hasattr(geo, "lidar_depth_sparse_numpy")  # older geometry.py (--geometry-module) lack it
    t_first = time.perf_counter()
    first = geo.lidar_depth_sparse(points, cams[0].K, cams[0].T_world_cam, cams[0].width, cams[0].height)
    t_first = time.perf_counter() - t_first

    def lg_sparse() -> list:
        return [geo.lidar_depth_sparse(points, c.K, c.T_world_cam, c.width, c.height) for c in cams]

    def lg_sparse_numpy() -> list:
        return [geo.lidar_depth_sparse_numpy(points, c.K, c.T_world_cam, c.width, c.height) for c in cams]

    lin = [np.flatnonzero(d) for d in lg_depth()]

    def floor_images() -> list:
        out = []
        for c, li in zip(cams, lin):
            img = np.zeros(c.width * c.height, np.float32)
            img[li] = 1.0
            out.append(img)
        return out

    def lg_load_depth() -> list:
        pts = frame.load_points()
        return [geo.lidar_depth_image(pts, c.K, c.T_world_cam, c.width, c.height) for c in cams]

    # Sanity: same kept points as the devkit (its rule: depth > 1, 1 < u < W-1, 1 < v < H-1).
    n_dev = sum(p.shape[1] for p, _, _ in devkit())
    n_lg = 0
    for u, v, z, _ in lg_project():
        n_lg += int(np.count_nonzero((z > 1) & (u > 1) & (u < cams[0].width - 1) & (v > 1) & (v < cams[0].height - 1)))
    n_px = sum(int(np.count_nonzero(d)) for d in lg_depth())
    if n_dev != n_lg:
        print(f"MISMATCH: devkit keeps {n_dev} points, labelgen {n_lg}", file=sys.stderr)
        return 1
    if has_numpy_ref:  # the kernel and its numpy reference must agree exactly before either is timed
        for a, b in zip(lg_sparse(), lg_sparse_numpy()):
            if not (np.array_equal(a.lin, b.lin) and np.array_equal(a.depth, b.depth)):
                print("MISMATCH: lidar_depth_sparse and lidar_depth_sparse_numpy differ", file=sys.stderr)
                return 1

    rows = [
        ("devkit map_pointcloud_to_image x6", devkit),
        ("devkit x6, cloud preloaded", devkit_preloaded),
        ("labelgen project_world_points x6", lg_project),
        ("labelgen lidar_depth_sparse x6 (sparse output)", lg_sparse),
        *([("labelgen lidar_depth_sparse_numpy x6 (reference)", lg_sparse_numpy)] if has_numpy_ref else []),
        ("labelgen lidar_depth_image x6", lg_depth),
        ("labelgen load_points + lidar_depth_image x6", lg_load_depth),
        ("labelgen lidar_depth_image x6, one at a time", lg_depth_one_at_a_time),
        ("floor: zeros + scatter of six 1600x900 float32", floor_images),
    ]
    results = [(name, *_timeit(fn, repeats)) for name, fn in rows]
    ref = results[0][1]
    print(
        f"nuScenes keyframe {frame.meta['sample_token']}: {len(points)} points, {len(cams)} cameras "
        f"{cams[0].width}x{cams[0].height}; devkit keeps {n_dev} points, labelgen depth images hold {n_px} pixels"
    )
    print(f"geometry: {args.geometry_module or 'labelgen/geometry.py'}; median of {repeats} repeats")
    print(
        f"first lidar_depth_sparse call (JIT compile or numba cache load; not in the table): {t_first * 1e3:.0f} ms"
        f" for {len(first.lin)} pixels"
    )
    print()
    print(f"| {'what':48s} | median ms | min ms | devkit / this |")
    print(f"|{'-' * 50}|----------:|-------:|--------------:|")
    for name, med, mn in results:
        print(f"| {name:48s} | {med:9.2f} | {mn:6.2f} | {ref / med:13.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
