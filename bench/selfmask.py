"""Benchmark of the self-occlusion masks (labelgen.selfmask): cost per scene and per image, and quality.

Rows:

* synthetic world (ego body in ``CAM_BACK``, :mod:`labelgen.synthetic.egobody`): per scene, the data
  method on all six cameras (``compute_scene_masks``: read + reduced JPEG decode of up to 8 frames per
  camera + the static/evidence analysis), its IoU with the true body region, the share of the true
  body it misses, and the share of the image it masks on the cameras that see no body (false
  positives); the geometry source (the known body model rendered per camera) for reference.
* decode cost at ``--size`` (default DDAD's 1936x1216, from a synthetic image resized and
  JPEG-encoded): reduced decode (libjpeg DCT scaling, 1/8 at that size) vs a full decode, and the
  analysis alone on 8 frames of simulated motion (the image zoomed as by forward motion, so every
  stage runs).
* real DDAD sample (``--ddad``, default ``$LABELGEN_REAL_SAMPLES/ddad``): the data method on its three
  cameras (the sample's vehicle is parked, so it declines, and the reason is printed), and the same
  decode-cost row on its real images.

Times are CPU time of the process (median over ``--repeats``), not wall time: on a shared machine
wall time swings with the other jobs. "ms per image" is the cost of a scene's masks divided by the
images of that scene that get labelled (every camera of every frame): what the masks add to a build. Masks are computed once per scene and
camera and cached (memory, and ``LABELGEN_CACHE_DIR/selfmask`` when that is set).

Usage::

    .venv/bin/python bench/selfmask.py                        # 3 scenes x 8 samples at 480x270
    .venv/bin/python bench/selfmask.py --quick                # 1 scene x 4 samples
    .venv/bin/python bench/selfmask.py --world OUT/world      # an existing synthetic world
    .venv/bin/python bench/selfmask.py --ddad /data/ddad      # a DDAD root with scene_01
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from labelgen.adapters import open_adapter
from labelgen.selfmask import (
    SelfMaskParams,
    compute_scene_masks,
    geometry_masks,
    masks_from_images,
    sample_frames,
    synthetic_ego_body,
)
from labelgen.synthetic import generate_world


def _timed(fn, repeats: int):
    """``(result, ms)``: the median over ``repeats`` calls of the CPU time of this process (thread
    pools included), which a machine shared with other jobs inflates far less than wall time."""
    out, times = None, []
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return out, 1000.0 * statistics.median(times)


def synthetic(world: Path, repeats: int) -> None:
    adapter = open_adapter("nuscenes", world, version="v1.0-mini")
    print(f"synthetic world {world} (ego body in CAM_BACK)")
    head = (
        f"{'scene':12s} {'frames':>6s} {'images':>6s} {'data ms':>8s} {'ms/img':>7s} {'geom ms':>8s} "
        f"{'IoU':>6s} {'missed':>7s} {'other cams':>10s}  source / reason"
    )
    print(head)
    print("-" * len(head))
    ious, per_img = [], []
    for scene in adapter.scenes():
        frames = list(adapter.frames(scene.id))
        n_img = sum(len(f.cameras) for f in frames)
        masks, ms = _timed(lambda frames=frames: compute_scene_masks(frames), repeats)
        body = synthetic_ego_body(world, scene.id)
        geo, ms_geo = _timed(lambda body=body, frames=frames: geometry_masks(body, frames[0].cameras), repeats)
        truth = {n: g.mask for n, g in geo.items() if not g.empty}
        for name, t in truth.items():
            m = masks[name].mask
            iou = float((m & t).sum() / max(1, (m | t).sum()))
            ious.append(iou)
            missed = float((t & ~m).sum() / t.sum())
            others = np.mean([masks[n].share for n in masks if n not in truth])
            per_img.append(ms / n_img)
            print(
                f"{scene.id:12s} {len(sample_frames(frames)):6d} {n_img:6d} {ms:8.1f} {ms / n_img:7.2f} {ms_geo:8.1f} "
                f"{iou:6.3f} {missed:7.4f} {others:10.4f}  {masks[name].source}: {masks[name].reason}"
            )
    if ious:
        print(
            f"mean IoU {np.mean(ious):.3f} (min {np.min(ious):.3f}); {np.mean(per_img):.2f} ms per labelled image "
            f"(median of {repeats} runs per scene)"
        )


def _simulated_motion(image: np.ndarray, n: int) -> list[np.ndarray]:
    """``n`` frames of ``image`` zoomed and shifted as by forward motion (the whole image moves)."""
    h, w = image.shape[:2]
    frames = []
    for k in range(n):
        z = 1.0 + 0.05 * k
        M = np.array([[z, 0, 0.3 * w * (1 - z) + 25 * k], [0, z, 0.45 * h * (1 - z)]], np.float32)
        frames.append(cv2.warpAffine(image, M, (w, h), borderMode=cv2.BORDER_REFLECT))
    return frames


def decode_cost(image: np.ndarray, size: tuple[int, int], repeats: int, what: str) -> None:
    """Reduced vs full decode of a JPEG of ``size`` (from ``image``, resized), and the analysis of 8
    frames of simulated motion at the working size."""
    w, h = size
    big = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR) if image.shape[:2] != (h, w) else image
    ok, buf = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    data = np.frombuffer(buf.tobytes(), np.uint8)
    params = SelfMaskParams()
    r = next(r for r in (8, 4, 2, 1) if w / r >= params.work_width or r == 1)
    flags = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}
    flag = flags.get(r, cv2.IMREAD_REDUCED_COLOR_8)
    reps = max(repeats, 5)
    small, ms_small = _timed(lambda: cv2.imdecode(data, flag), reps)
    _, ms_full = _timed(lambda: cv2.imdecode(data, cv2.IMREAD_COLOR), reps)
    frames = _simulated_motion(small, 8)
    _, ms_core = _timed(lambda: masks_from_images(frames, params), reps)
    per_cam = 8 * ms_small + ms_core
    print(
        f"  {what} {w}x{h}: decode {ms_small:.1f} ms at 1/{r} (DCT scaling) vs {ms_full:.1f} ms at full size; "
        f"analysis of 8 frames at {small.shape[1]}x{small.shape[0]}: {ms_core:.1f} ms"
    )
    print(
        f"    one camera of a scene: ~{per_cam:.0f} ms (8 reduced decodes + analysis), ~{per_cam / 20:.1f} ms per "
        "labelled image of a 20-frame scene"
    )


def ddad(root: Path, repeats: int) -> None:
    adapter = open_adapter("ddad", root, options={"stride": 1})
    scene = adapter.scenes()[0]
    frames = list(adapter.frames(scene.id))
    cams = [c for f in frames for c in f.cameras]
    print(f"\nreal DDAD sample {root} ({scene.id}: {len(frames)} frames x {len(frames[0].cameras)} cameras, "
          f"{cams[0].width}x{cams[0].height})")  # fmt: skip
    masks, ms = _timed(lambda: compute_scene_masks(frames), repeats)
    for name, sm in masks.items():
        print(f"  {name}: {sm.source}, motion {sm.stats.get('motion_share', 0):.1%}: {sm.reason}")
    n = len(cams)
    print(f"  whole scene ({n} images; the method stops at the motion gate): {ms:.1f} ms, {ms / n:.1f} ms per image")
    big = cv2.imdecode(np.frombuffer(cams[0].read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    decode_cost(big, (big.shape[1], big.shape[0]), repeats, "real image")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", type=Path, default=None, help="an existing synthetic world (OUT/world)")
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="1 scene x 4 samples, 1 repeat")
    ap.add_argument("--ddad", type=Path, default=None, help="DDAD root (default: $LABELGEN_REAL_SAMPLES/ddad)")
    ap.add_argument("--size", default="1936x1216", help="image size of the decode-cost row (default DDAD's)")
    args = ap.parse_args()
    if args.quick:
        args.scenes, args.samples, args.repeats = 1, 4, 1
    tmp = None
    world = args.world
    if world is None:
        tmp = Path(tempfile.mkdtemp(prefix="labelgen-selfmask-"))
        t0 = time.perf_counter()
        world = generate_world(tmp, scenes=args.scenes, samples=args.samples, seed=args.seed).root
        print(f"generated {args.scenes} scenes x {args.samples} samples in {time.perf_counter() - t0:.0f} s")
    try:
        synthetic(world, args.repeats)
        first = next(world.glob("samples/CAM_BACK/*.jpg"))
        print()
        size = tuple(int(v) for v in args.size.split("x"))
        decode_cost(cv2.imread(str(first)), size, args.repeats, "synthetic image resized to")
        root = args.ddad or (
            Path(os.environ["LABELGEN_REAL_SAMPLES"]) / "ddad" if os.environ.get("LABELGEN_REAL_SAMPLES") else None
        )
        if root is not None and (root / "scene_dataset_v1.0.json").is_file():
            ddad(root, args.repeats)
        else:
            print("\nreal DDAD: skipped (pass --ddad or set LABELGEN_REAL_SAMPLES)")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
