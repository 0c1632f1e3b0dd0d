"""Benchmark: the image metrics' resize (sharpness's area reduction to 512 px), OpenCV vs labelgen.

Usage::

    .venv/bin/python bench/image_metrics.py [--repeat 50] [--quick]

For the camera sizes of the five datasets, one core (OpenCV limited to one thread, as
``bench/pipeline.py --one-core``), on a random grey image of that size:

* ``cv2.resize INTER_AREA``: the reference, what ``sharpness`` called before;
* ``resize_area_u8``: labelgen's compiled kernel (``labelgen/_kernels.py``), what it calls now;
* ``sharpness`` as a whole (grey -> resize -> Laplacian -> variance), with each resize.

Every row first checks that the kernel's pixels are identical to OpenCV's and that the two sharpness
values are the same float; a mismatch stops the run. Medians of ``--repeat`` rounds after a warm-up
(the warm-up compiles or loads the kernel); each round calls the four in turn, so a slow spell of a
shared machine slows all four alike. ``--quick``: 3 rounds (the CI smoke run).
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

from labelgen._kernels import resize_area_u8
from labelgen.filters import metrics as M
from labelgen.synthetic.selfcheck import sharpness_reference

SIZES = [  # (name, width, height)
    ("nuScenes", 1600, 900),
    ("KITTI", 1242, 375),
    ("Waymo front", 1920, 1280),
    ("Waymo side", 1920, 886),
    ("DDAD", 1936, 1216),
    ("OpenScene", 1920, 1080),
]


def _medians_ms(fns, repeat: int) -> list[float]:
    """Median ms of each function over ``repeat`` rounds, the functions called in turn within a
    round (so a slow spell of the shared machine hits all of them alike)."""
    for fn in fns:
        fn()  # warm-up: compile or load the kernel, fill the table caches
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeat):
        for fn, out in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return [1e3 * statistics.median(t) for t in times]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="3 repeats (smoke run)")
    args = ap.parse_args()
    repeat = 3 if args.quick else args.repeat
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    print(f"one core, medians of {repeat} interleaved rounds, ms per image")
    print("| camera | size | cv2 INTER_AREA | resize_area_u8 | speedup | sharpness, cv2 | sharpness, now |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name, w, h in SIZES:
        image = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 1.0)
        g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        size = (M.REFERENCE_WIDTH, max(1, round(h * M.REFERENCE_WIDTH / w)))
        want = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
        if not np.array_equal(resize_area_u8(g, *size), want):
            raise SystemExit(f"{name} {w}x{h}: resize_area_u8 differs from cv2.INTER_AREA")
        if M.sharpness(image) != sharpness_reference(image):
            raise SystemExit(f"{name} {w}x{h}: sharpness differs from the OpenCV definition")
        ref, now, s_ref, s_now = _medians_ms(
            [
                lambda g=g, size=size: cv2.resize(g, size, interpolation=cv2.INTER_AREA),
                lambda g=g, size=size: resize_area_u8(g, *size),
                lambda image=image: sharpness_reference(image),
                lambda image=image: M.sharpness(image),
            ],
            repeat,
        )
        print(f"| {name} | {w}x{h} | {ref:.2f} | {now:.2f} | {ref / now:.2f}x | {s_ref:.2f} | {s_now:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
