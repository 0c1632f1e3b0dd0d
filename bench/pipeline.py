"""Pipeline throughput: model-only inference vs the full per-scene pipeline with the same model,
plus serial per-stage CPU costs (``--stages``: CPU ms per image of every stage, next to the JPEG
decode of the same run).

The point: when the model is the bottleneck (a GPU running MoGe-2), the rest of the pipeline
(decode, projection, alignment, encoding, writing) must hide behind it, so the full pipeline
should reach >= 90 % of model-only images/s. On CPU the model is made the bottleneck on purpose
with ``--model slow`` (a model that sleeps ``--per-image-ms`` per image, like a GPU kernel that
releases the GIL, around the sim / brightness model). The stage table times the inner model
without the sleep.

    .venv/bin/python bench/pipeline.py                          # demo world, slow model, 40 ms/img
    .venv/bin/python bench/pipeline.py --width 1600 --height 900 --scenes 1 --samples 4 --stages-only \\
        --one-core --label-long-side 0,518                      # CPU per stage, full size and 518
    .venv/bin/python bench/pipeline.py --root PATH/TO/nuscenes --stages-only --one-core --label-long-side 0,518
    .venv/bin/python bench/pipeline.py --model moge:/tmp/moge.pt --device cuda --fp16   # on a GPU
    .venv/bin/python bench/pipeline.py --finish-scaling 1,2,4,8 --one-core   # the finish pool alone

``--stages`` runs every stage serially on one thread with the pipeline's own functions and reports
CPU time (``time.process_time``: every thread of the process, so a library's helper threads count)
per image, the fastest of ``--stage-repeat`` passes per stage. ``--one-core`` also pins the
libraries to one thread (OPENBLAS/OMP/NUMBA threads 1, ``cv2.setNumThreads(1)``, torch 1 thread,
LABELGEN_FINISH_THREADS=1): CPU per image on one core. ``--label-long-side 0,518`` measures each
stored size in the same run (one column each; 0 = full resolution); ``--depth-codec`` picks
``[output] depth_codec``. The table ends with the CPU per
image without the model and its ratio to the JPEG decode of the same run, and the shard bytes per
image (dense depth and LiDAR blobs separately).

A ``--root`` that does not exist is reported and skipped (exit 0), so scripts can pass an
optional dataset.
"""

from __future__ import annotations

import os
import sys

if "--one-core" in sys.argv:  # before numpy / numba / cv2 read them
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[_var] = "1"
    os.environ["LABELGEN_FINISH_THREADS"] = "1"

import argparse  # noqa: E402
import functools  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from labelgen.build import select_scenes  # noqa: E402
from labelgen.config import Config  # noqa: E402
from labelgen.depth.base import DepthInput, DepthOutput  # noqa: E402
from labelgen.manifests.shards import shard_path, write_shard  # noqa: E402
from labelgen.pipeline import iter_scene_rows  # noqa: E402
from labelgen.scene_task import BuildRequest, judge_columns, open_adapter  # noqa: E402

# Stages in pipeline order; "of which" rows (timed on their own, not part of the total) are indented.
STAGES = (
    "read",
    "decode",
    "lidar_load",
    "projection",
    "encode_lidar",
    "model",
    "finish",
    "verdict",
    "shard_write",
)
OF_WHICH = {
    "encode_lidar": ("lidar_resample",),
    "finish": (
        "alignment",
        "aligned_image",
        "resample_depth",
        "encode_depth",
        "metrics",
        "metrics_image",
        "metrics_fit",
    ),
}
LABELS = {
    "read": "read (file bytes)",
    "decode": "JPEG decode (+ BGR->RGB)",
    "lidar_load": "LiDAR load (per frame)",
    "projection": "projection (z-buffer, see-through)",
    "encode_lidar": "encode LiDAR (resample + codec)",
    "lidar_resample": "of which re-projection to the label size",
    "model": "model (predict_checked; CPU stand-ins)",
    "finish": "finish (label_image)",
    "alignment": "of which alignment (align.fit)",
    "aligned_image": "of which aligned image",
    "resample_depth": "of which resample to the label size",
    "encode_depth": "of which encode depth (codec)",
    "metrics": "of which metrics (compute_metrics)",
    "metrics_image": "of which exposure + sharpness",
    "metrics_fit": "of which fit checks (8 split fits)",
    "verdict": "verdict (per scene)",
    "shard_write": "shard write (Parquet)",
}


class BrightnessModel:
    """Deterministic stand-in for real data: depth from brightness, mask = not too dark."""

    batch_size = 4
    identity = {"backend": "bench-brightness", "file": "", "sha256": ""}

    def predict(self, inputs):
        return [
            DepthOutput(depth=(3.0 + g / 16.0).astype(np.float32), mask=g > 10)
            for g in (inp.image.astype(np.float32).mean(-1) for inp in inputs)
        ]


class SlowModel:
    """Wraps a model and sleeps ``per_image_s`` per image (GIL released, as in GPU inference)."""

    def __init__(self, inner, per_image_s: float, batch_size: int) -> None:
        self.inner = inner
        self.per_image_s = per_image_s
        self.batch_size = batch_size
        self.identity = {"backend": "bench-slow", "inner": inner.identity, "per_image_s": per_image_s}

    def predict(self, inputs):
        t_end = time.perf_counter() + self.per_image_s * len(inputs)
        out = self.inner.predict(inputs)
        time.sleep(max(0.0, t_end - time.perf_counter()))
        return out


def open_world(args) -> tuple[Path, str, str]:
    if args.root:
        root = Path(args.root)
        version = args.version or next(p.name for p in sorted(root.iterdir()) if p.name.startswith("v1.0"))
        return root, version, f"root {root}"
    from labelgen.synthetic import generate_world

    tmp = Path(args.world_dir) if args.world_dir else Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    world = tmp / "world"
    if args.world_dir and (world / "truth").is_dir():  # reuse a world generated by an earlier run
        version = next(p.name for p in sorted(world.iterdir()) if p.name.startswith("v1.0"))
        return world, version, f"demo world (reused from {tmp})"
    info = generate_world(
        tmp, scenes=args.scenes, samples=args.samples, seed=0, inject=True, width=args.width, height=args.height
    )
    return Path(info.root), info.version, f"demo world ({args.scenes} scenes x {args.samples} samples x 6 cams)"


def make_model(args, root: Path):
    synthetic = (root / "truth").is_dir()
    if args.model == "slow":
        if synthetic:
            from labelgen.depth.sim import SimModel

            inner = SimModel(str(root))
        else:
            inner = BrightnessModel()
        return SlowModel(inner, args.per_image_ms / 1000.0, args.batch_size)
    from labelgen.depth import load_model

    if args.model.startswith("moge:"):
        from labelgen.depth.moge import MoGeModel

        return MoGeModel(args.model[5:], batch_size=args.batch_size, device=args.device, fp16=args.fp16)
    model = load_model(args.model, dataset_root=str(root), batch_size=args.batch_size, device=args.device)
    if args.resize_on != "default":  # ONNX / TorchScript: where outputs are decoded and resized
        if not hasattr(model, "resize_on_device"):
            raise SystemExit(f"--resize-on {args.resize_on}: the {model.identity.get('backend')} backend has no choice")
        model.resize_on_device = args.resize_on == "device"
    return model


def all_inputs(adapter, scenes) -> list[DepthInput]:
    import cv2

    inputs = []
    for scene in scenes:
        for frame in adapter.frames(scene.id):
            for cam in frame.cameras:
                img = cv2.cvtColor(
                    cv2.imdecode(np.frombuffer(cam.read_bytes(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
                )
                inputs.append(DepthInput(image=img, K=np.asarray(cam.K), image_path=cam.image_path))
    return inputs


def model_only(model, inputs: list[DepthInput], repeat: int) -> tuple[int, float, float]:
    bs = model.batch_size
    for _ in range(3):  # warm-up (cuDNN autotune, lazy init, TorchScript's profiling runs)
        model.predict(inputs[:bs])
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for _ in range(repeat):
        for i in range(0, len(inputs), bs):
            model.predict(inputs[i : i + bs])
            n += len(inputs[i : i + bs])
    return n, time.perf_counter() - t0, time.process_time() - c0


def full_pipeline(out: Path, adapter, scenes, model, cfg, repeat: int, write: bool) -> tuple[int, float, float]:
    """(images, wall seconds, host CPU seconds of the process) of ``repeat`` passes over the scenes."""
    (out / "shards").mkdir(parents=True, exist_ok=True)
    next(iter(iter_scene_rows(adapter, scenes[0], model, cfg)))  # warm-up
    meta = {"config": cfg.to_dict()}  # the codecs recorded are the config's
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for _ in range(repeat):
        for scene in scenes:
            rows = iter_scene_rows(adapter, scene, model, cfg)
            if write:
                path = shard_path(out, scene.id)
                n += write_shard(path, (r.label_row() for r in rows), {**meta, "scene": scene.id}).rows
            else:
                n += sum(1 for _ in rows)
    return n, time.perf_counter() - t0, time.process_time() - c0


@functools.lru_cache(maxsize=1)
def _warm_kernels() -> None:
    """Compile / load the numba kernels once (their first call is seconds, not part of any stage)."""
    from labelgen.resample import aligned_depth, resample_depth

    d = np.ones((8, 8), np.float32)
    resample_depth(aligned_depth(d, d > 0, 1.0, 0.0), 4, 4)


def stage_costs(adapter, scenes, model, cfg, out: Path, repeat: int = 3) -> tuple[dict[str, float], int, dict]:
    """Serial per-stage CPU ms per image with the pipeline's own functions, on one thread.

    One untimed pass over the first frame first (numba, cv2 and fit warm-up), then ``repeat``
    passes over every image; each stage reports its fastest pass (the least disturbed by other
    jobs on a shared machine). Returns (ms per image by stage, images, bytes per image)."""
    _warm_kernels()
    first = next(iter(adapter.frames(scenes[0].id)))
    _stage_pass(scenes[0], [first], model, cfg)
    best: dict[str, float] = {}
    sizes: dict = {}
    n_img = 0
    for _ in range(max(1, repeat)):
        t, n_img, sizes = _stage_pass_all(adapter, scenes, model, cfg, out)
        best = {k: min(v, best.get(k, v)) for k, v in t.items()}
    return {k: 1000.0 * v / max(1, n_img) for k, v in best.items()}, n_img, sizes


def _stage_pass_all(adapter, scenes, model, cfg, out: Path):
    total: dict[str, float] = {}
    n_img = 0
    rows: list = []
    for scene in scenes:
        t, n, scene_rows = _stage_pass(scene, list(adapter.frames(scene.id)), model, cfg)
        for k, v in t.items():
            total[k] = total.get(k, 0.0) + v
        n_img += n
        rows.extend(scene_rows)
    path = out / "stage-bench.parquet"
    depth_bytes = sum(len(r["depth"]) for r in rows if r["depth"] is not None)
    lidar_bytes = sum(len(r["lidar_depth"]) for r in rows if r["lidar_depth"] is not None)
    t0 = time.process_time()
    write_shard(path, rows, {"bench": True, "config": cfg.to_dict()})
    total["shard_write"] = time.process_time() - t0
    n = max(1, n_img)
    sizes = {"shard": path.stat().st_size / n, "depth": depth_bytes / n, "lidar": lidar_bytes / n}
    return total, n_img, sizes


def finish_scaling(adapter, scenes, model, cfg, threads: list[int], repeat: int) -> list[tuple[int, float, float]]:
    """The finish pool alone: :func:`label_image` (align, metrics, resample, encode) over the
    prepared images and their model outputs, in a ``ThreadPoolExecutor`` of ``k`` threads as the
    pipeline's finish pool runs it, without the model or the prepare thread. How far it scales with
    ``k`` is what the GIL leaves (cv2, numba's kernels and most of numpy release it). Returns
    ``(k, images/s, CPU ms per image)`` for every ``k``."""
    from concurrent.futures import ThreadPoolExecutor

    from labelgen.depth.base import predict_checked
    from labelgen.pipeline import PendingImage, SceneSettings, _prepare, label_image

    settings = SceneSettings.from_config(cfg)
    inner = getattr(model, "inner", model)  # no sleep: the outputs are computed once, before timing
    work = []
    for scene in scenes:
        for frame in adapter.frames(scene.id):
            points = np.asarray(frame.load_points(), np.float64)
            pend = [_prepare(scene, frame, cam, points, None, settings) for cam in frame.cameras]
            pend = [p for p in pend if isinstance(p, PendingImage)]
            work += zip(pend, predict_checked(inner, [p.model_input() for p in pend]))
    for p, o in work[:2]:  # compile the kernels before the clock runs
        label_image(p, o, settings)
    items = work * max(1, repeat)
    rows = []
    for k in threads:
        with ThreadPoolExecutor(max_workers=k, thread_name_prefix="bench-finish") as pool:
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in pool.map(lambda po: label_image(po[0], po[1], settings), items):
                pass
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rows.append((k, len(items) / wall, 1000.0 * cpu / len(items)))
    return rows


def _print_finish_scaling(rows: list[tuple[int, float, float]], caption: str) -> None:
    base = rows[0][1] / rows[0][0]  # images/s per thread of the first (smallest) count
    print(f"| {'finish threads':>14} | {'images/s':>8} | {'speedup':>7} | {'efficiency':>10} | {'CPU ms/image':>12} |")
    print(f"|{'-' * 16}|{'-' * 10}|{'-' * 9}|{'-' * 12}|{'-' * 14}|")
    for k, rate, cpu in rows:
        print(f"| {k:>14} | {rate:>8.1f} | {rate / base:>6.2f}x | {100 * rate / (base * k):>9.1f}% | {cpu:>12.2f} |")
    cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()) or 1
    inside = [r for r in rows if 1 < r[0] <= cores]  # more threads than cores only share them
    if inside:
        k, rate, _ = inside[-1]
        speedup = rate / base
        serial = max(0.0, (k / speedup - 1.0) / (k - 1.0))  # Amdahl: speedup = 1 / (f + (1 - f) / k)
        print(f"serial share (Amdahl, from {k} threads): {100 * serial:.1f} %, so at most {1 / max(serial, 1e-9):.0f}x")
    print(caption + f"; {cores} CPU cores available")


def _stage_pass(scene, frames, model, cfg):
    """Stages of one scene's ``frames``; returns (CPU seconds per stage, images, label rows)."""
    from labelgen.depth.base import predict_checked
    from labelgen.filters import metrics as M
    from labelgen.manifests.codec import encode_depth
    from labelgen.pipeline import (
        PendingImage,
        SceneSettings,
        _base_record,
        align_depth,
        decode_image,
        encode_lidar,
        label_image,
        project_lidar,
    )
    from labelgen.resample import aligned_depth, resample_depth, resample_sparse
    from labelgen.thresholds import thresholds_for

    inner = getattr(model, "inner", model)  # the stage table times the model without the bench's sleep
    t: dict[str, float] = dict.fromkeys((*STAGES, *(k for v in OF_WHICH.values() for k in v)), 0.0)
    n_img = 0
    records = []
    clock = time.process_time
    settings = SceneSettings.from_config(cfg)
    fit = settings.fit

    def timed(name, fn, *a, **k):
        t0 = clock()
        out = fn(*a, **k)
        t[name] += clock() - t0
        return out

    for frame in frames:
        points = timed("lidar_load", lambda f=frame: np.asarray(f.load_points(), np.float64))
        pend = []
        for cam in frame.cameras:
            data = timed("read", cam.read_bytes)
            img = timed("decode", decode_image, data, cam)
            lid = timed("projection", project_lidar, points, cam, settings.projection)  # full resolution
            rec = _base_record(scene, frame, cam, settings.label_long_side)
            lg = rec.label_geometry
            rec.lidar_depth = timed("encode_lidar", encode_lidar, lid, lg, settings.lidar_codec)
            timed("lidar_resample", resample_sparse, lid, lg.label_width, lg.label_height)
            pend.append(PendingImage(record=rec, image=img, lidar=lid, camera=cam))
        # the pipeline's model boundary: batching, retries, output validation
        outs = timed("model", predict_checked, inner, [p.model_input() for p in pend])
        for p, o in zip(pend, outs):
            records.append(timed("finish", label_image, p, o, settings))  # what the finish threads run
            # "of which": the parts of label_image, again, each on its own
            res, _ = timed("alignment", align_depth, o.depth, o.mask, p.lidar, settings)
            aligned = None
            if not res.degenerate:
                aligned = timed("aligned_image", aligned_depth, o.depth, o.mask, res.scale, res.shift)
                lg = p.record.label_geometry
                stored = timed("resample_depth", resample_depth, aligned, lg.label_width, lg.label_height)
                timed("encode_depth", encode_depth, stored, settings.depth_codec)
            timed(
                "metrics",
                lambda p=p, o=o, res=res, aligned=aligned: M.compute_metrics(
                    M.grey(p.image),  # as label_image: one grey image for exposure and sharpness
                    p.lidar,
                    o.mask,
                    aligned,
                    model_depth=o.depth,
                    alignment=res,
                    fit=fit,
                    mask_source=o.mask_source,
                ),
            )
            timed("metrics_image", lambda img=p.image: (lambda g: (M.exposure(g), M.sharpness(g)))(M.grey(img)))
            d, lid = M.fit_pixels(o.depth, o.mask, p.lidar)
            timed("metrics_fit", M.fit_metrics, d, lid, res, fit)
        n_img += len(pend)
    rows = [r.label_row() for r in records]
    t0 = clock()
    columns = {k: [r[k] for r in rows] for k in rows[0]}
    judge_columns(columns, thresholds_for(cfg.filter, scene.dataset))
    t["verdict"] = clock() - t0
    return t, n_img, rows


def _print_stages(results: dict[int, tuple[dict[str, float], int, dict]], w: int, h: int, what: str) -> None:
    sides = list(results)
    heads = [f"{'full' if n == 0 else n} ({_size(w, h, n)})" for n in sides]
    print(f"| {'stage (CPU ms / image)':<44} | " + " | ".join(f"{x:>18}" for x in heads) + " |")
    print(f"|{'-' * 46}|" + "|".join("-" * 19 + ":" for _ in sides) + "|")

    def row(label: str, values: list[str]) -> None:
        print(f"| {label:<44} | " + " | ".join(f"{v:>18}" for v in values) + " |")

    for name in STAGES:
        row(LABELS[name], [f"{results[n][0][name]:.2f}" for n in sides])
        for sub in OF_WHICH.get(name, ()):
            indent = "    " if sub.startswith("metrics_") else "  "
            row(indent + LABELS[sub], [f"{results[n][0][sub]:.2f}" for n in sides])
    totals = [sum(v for k, v in results[n][0].items() if k in STAGES and k != "model") for n in sides]
    decode = [results[n][0]["decode"] for n in sides]
    row("**CPU per image without the model**", [f"**{x:.2f}**" for x in totals])
    row("**... / JPEG decode of this run**", [f"**{x / d:.2f}x**" for x, d in zip(totals, decode)])
    fit = [results[n][0]["metrics_fit"] for n in sides]
    row("... without the fit checks / JPEG decode", [f"{(x - f) / d:.2f}x" for x, f, d in zip(totals, fit, decode)])
    metrics = [results[n][0]["metrics"] for n in sides]
    # the floor the metrics' definitions do not set: every other stage at today's cost
    row("... without any metrics / JPEG decode", [f"{(x - m) / d:.2f}x" for x, m, d in zip(totals, metrics, decode)])
    row("shard bytes / image (KiB)", [f"{results[n][2]['shard'] / 1024:.1f}" for n in sides])
    row(
        "  of which depth / lidar_depth blobs (KiB)",
        [f"{results[n][2]['depth'] / 1024:.1f} / {results[n][2]['lidar'] / 1024:.1f}" for n in sides],
    )
    print(f"\n{what}")


def _size(w: int, h: int, n: int) -> str:
    from labelgen.resample import label_size

    lw, lh = label_size(w, h, n)
    return f"{lw}x{lh}"


def _config(label_long_side: int, depth_codec: str) -> Config:
    """The default config with ``[output] label_long_side`` and ``depth_codec`` set (one per measurement)."""
    cfg = Config()
    cfg.output.label_long_side = label_long_side
    cfg.output.depth_codec = depth_codec
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", help="nuScenes-layout root (default: generate the demo world)")
    ap.add_argument("--version", help="nuScenes version folder (default: the first v1.0-*)")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--samples", type=int, default=10, help="2 Hz samples per scene (real scenes have 40)")
    ap.add_argument("--width", type=int, default=480, help="demo world image width")
    ap.add_argument("--height", type=int, default=270, help="demo world image height")
    ap.add_argument("--world-dir", help="generate the demo world here, or reuse the one an earlier run left there")
    ap.add_argument(
        "--model", default="slow", help="'slow' (sleeping wrapper), or a --model spec (moge:PATH, onnx:...)"
    )
    ap.add_argument(
        "--resize-on",
        choices=("default", "host", "device"),
        default="default",
        help="ONNX / TorchScript models: decode and resize outputs on the host (cv2) or the model's device (torch)",
    )
    ap.add_argument("--per-image-ms", type=float, default=40.0, help="sleep per image of the slow model")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--fp16", action="store_true")
    ap.add_argument("--repeat", type=int, default=2, help="passes over the images per measurement")
    ap.add_argument("--stages", action="store_true", help="also print serial per-stage CPU costs")
    ap.add_argument("--stage-repeat", type=int, default=3, help="passes of --stages (each stage: its fastest)")
    ap.add_argument("--stages-only", action="store_true", help="only the per-stage costs (no throughput runs)")
    ap.add_argument(
        "--label-long-side",
        default="0",
        help="[output] label_long_side; comma-separated values are measured one after another (stage table)",
    )
    ap.add_argument("--one-core", action="store_true", help="one thread in every library (CPU per image on one core)")
    ap.add_argument(
        "--finish-scaling",
        help="thread counts, e.g. 1,2,4,8: the finish pool alone (label_image in k threads, no model), images/s; "
        "instead of the throughput runs",
    )
    ap.add_argument("--depth-codec", default="png16", help="[output] depth_codec of every measurement (default png16)")
    args = ap.parse_args()
    if args.root and not Path(args.root).is_dir():
        print(f"skipped: --root {args.root} does not exist")
        return
    if args.one_core:
        import cv2

        cv2.setNumThreads(1)
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover
            pass
    sides = [int(x) for x in str(args.label_long_side).split(",") if x.strip()]

    root, version, what = open_world(args)
    out = Path(tempfile.mkdtemp(prefix="bench-pipeline-out-"))
    cfg = _config(sides[0], args.depth_codec)
    req = BuildRequest(dataset="nuscenes", root=str(root), out=str(out), model=args.model, version=version, config=cfg)
    adapter = open_adapter(req)
    scenes = select_scenes(adapter, None, None)
    model = make_model(args, root)
    inputs = all_inputs(adapter, scenes)
    h, w = inputs[0].image.shape[:2]
    print(
        f"data: {what}, {len(inputs)} images of {w}x{h}; model: {model.identity.get('backend')} batch {model.batch_size}"
        + (
            f", outputs resized on the {'device' if model.resize_on_device else 'host'}"
            if hasattr(model, "resize_on_device")
            else ""
        )
    )

    if not (args.stages_only or args.finish_scaling):
        n_m, s_m, c_m = model_only(model, inputs, args.repeat)
        n_p, s_p, c_p = full_pipeline(out, adapter, scenes, model, cfg, args.repeat, write=False)
        n_b, s_b, c_b = full_pipeline(out, adapter, scenes, model, cfg, args.repeat, write=True)
        base = n_m / s_m
        print()
        print(
            f"| {'measurement':<38} | {'images':>6} | {'seconds':>8} | {'images/s':>8} | {'vs model-only':>13} "
            f"| {'host CPU ms/image':>17} |"
        )
        print(f"|{'-' * 40}|{'-' * 8}|{'-' * 10}|{'-' * 10}|{'-' * 15}|{'-' * 19}|")
        for name, n, s, c in (
            ("model only (predict on decoded images)", n_m, s_m, c_m),
            ("pipeline rows (iter_scene_rows)", n_p, s_p, c_p),
            ("pipeline + shard write", n_b, s_b, c_b),
        ):
            print(
                f"| {name:<38} | {n:>6} | {s:>8.2f} | {n / s:>8.1f} | {100 * (n / s) / base:>12.1f}% "
                f"| {1000 * c / n:>17.1f} |"
            )

    if args.finish_scaling:
        counts = sorted({int(x) for x in str(args.finish_scaling).split(",") if x.strip()})
        for n in sides:
            rows = finish_scaling(adapter, scenes, model, _config(n, args.depth_codec), counts, args.repeat)
            libs = (
                "libraries one thread each (--one-core)" if args.one_core else "library thread pools at their defaults"
            )
            print()
            _print_finish_scaling(
                rows,
                f"finish pool alone: label_image over {len(inputs)} images x {args.repeat}, labels at "
                f"{_size(w, h, n)}, depth codec {args.depth_codec}, {libs}, wall-clock images/s",
            )

    if args.stages or args.stages_only:
        results = {}
        for n in sides:
            results[n] = stage_costs(adapter, scenes, model, _config(n, args.depth_codec), out, args.stage_repeat)
        n_img = next(iter(results.values()))[1]
        inner = getattr(model, "inner", model).identity.get("backend")
        threads = "one core (--one-core)" if args.one_core else "library thread pools at their defaults"
        print()
        _print_stages(
            results,
            w,
            h,
            f"stages: serial, {threads}, {n_img} images of {w}x{h}, model {inner}, depth codec {args.depth_codec}, "
            f"CPU time, fastest of {args.stage_repeat} passes",
        )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
