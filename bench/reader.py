"""Trainer-side reader throughput: DVGT clips and DVGT training batches per second from a demo build.

Builds a synthetic world with the ``sim`` model twice (images in the dataset root, and embedded
with ``--embed-images``), then iterates ``labelgen.torch.Clips`` through a torch DataLoader with
``num_workers`` 0 and 2 (and any other ``--workers``), for full-size and resized clips. Bytes per
clip are counted by the reader at ``num_workers=0`` (compressed Parquet column chunks actually read
+ image files read from the dataset root) in the sequential pass, where consecutive clips share
cached row-group blob chunks, and "cold" with the reader's cache emptied before every clip (random
access over a large build: each clip reads whole blob column chunks of its row groups).

Sampler part (``--only sampler``): ``labelgen.torch.DVGTBatches`` + ``DVGTSampler`` (views 2..6,
floor(48 / v) frames, resize to 518 and crop to 512 x 144..224) over a world of ``--sampler-world``
images, built once per ``--label-long-side`` (0: full-resolution labels, resampled by the sampler;
518: labels stored at the resized size, only cropped), through a DataLoader with 0 and 2 workers:
batches/s and images/s over ``--sampler-batches`` batches per epoch (one warm-up epoch first).

    .venv/bin/python bench/reader.py                         # 2 scenes x 4 samples, T=2, N=6
    .venv/bin/python bench/reader.py --frames 3 --views 3 --size 252x448 --epochs 3
    .venv/bin/python bench/reader.py --out /tmp/demo          # reuse OUT/world and OUT/labels*
    .venv/bin/python bench/reader.py --only sampler --sampler-world 960x540 --label-long-side 0,518
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from labelgen.build import BuildRequest, run_build
from labelgen.config import load_config
from labelgen.manifests.schema import SCHEMA_VERSION
from labelgen.torch import Clips, DVGTBatches, DVGTSampler, resized_size


def _build(world: Path, out: Path, embed: bool, label_long_side: int = 0) -> Path:
    try:  # reuse a finished build of this schema (--out); rebuild one of another labelgen
        if json.loads((out / "manifest.json").read_text()).get("schema_version") == SCHEMA_VERSION:
            return out
    except (OSError, ValueError, AttributeError):
        pass
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_config(None)
    cfg.output.embed_images = embed
    cfg.output.label_long_side = label_long_side
    req = BuildRequest(dataset="nuscenes", root=str(world), out=str(out), model="sim", config=cfg, version="v1.0-mini")
    summary = run_build(req, show_progress=False)
    if not summary.ok:
        raise SystemExit(f"demo build failed: {summary.line()}")
    return out


def _measure(clips: Clips, workers: int, epochs: int) -> tuple[float, float]:
    """(clips per second over ``epochs`` passes, bytes read per clip at this worker count or nan)."""
    loader = DataLoader(clips, batch_size=None, shuffle=False, num_workers=workers, persistent_workers=workers > 0)
    for _ in loader:  # warm-up pass: worker start, OS page cache
        break
    clips.labels.stats.reset()
    n = 0
    t0 = time.perf_counter()
    for _ in range(epochs):
        for item in loader:
            n += 1
            assert item["points"].dtype == torch.float32
    elapsed = time.perf_counter() - t0
    per_clip = clips.labels.stats.total_bytes / n if workers == 0 else float("nan")
    return n / elapsed, per_clip


def _cold_bytes(clips: Clips) -> float:
    """Bytes read per clip when nothing is cached (random access across a large build)."""
    total = 0
    for i in range(len(clips)):
        clips.labels._blob_cache.clear()
        clips.labels.stats.reset()
        clips[i]
        total += clips.labels.stats.total_bytes
    return total / len(clips)


def _measure_sampler(data: DVGTBatches, workers: int, batches: int, epochs: int, seed: int) -> tuple[float, float]:
    """(batches per second, images per second) over ``epochs`` timed epochs after a warm-up epoch."""
    sampler = DVGTSampler(data, batches=batches, seed=seed)
    loader = DataLoader(data, sampler=sampler, batch_size=None, num_workers=workers, persistent_workers=workers > 0)
    for _ in loader:  # warm-up epoch 0: worker start, numba compilation, OS page cache
        pass
    n = images = 0
    t0 = time.perf_counter()
    for epoch in range(1, epochs + 1):
        sampler.set_epoch(epoch)
        for batch in loader:
            n += 1
            images += batch["images"].shape[0] * batch["images"].shape[1]
    elapsed = time.perf_counter() - t0
    return n / elapsed, images / elapsed


def sampler_table(args: argparse.Namespace) -> None:
    width, height = (int(x) for x in args.sampler_world.lower().split("x"))
    # The demo world of the clips table (480x270) is reused; another size gets its own world.
    base = args.out if (width, height) == (480, 270) else args.out / f"sampler-{width}x{height}"
    world = base / "world"
    if not (world / "truth" / "world.json").is_file():
        from labelgen.synthetic import generate_world

        generate_world(base, scenes=args.scenes, samples=args.samples, width=width, height=height)
    workers = [int(w) for w in args.workers.split(",")]
    print(
        f"DVGT sampler: {args.scenes} scenes x {args.samples} frames x 6 cameras of {width}x{height}, "
        f"{args.sampler_batches} batches/epoch, {args.epochs} timed epochs, torch threads {torch.get_num_threads()}"
    )
    header = "| labels stored at | num_workers | batches/s | images/s | images/batch | resampled |"
    print(header)
    print("|" + "|".join("-" * len(c) for c in header.split("|")[1:-1]) + "|")
    for long_side in (int(x) for x in args.label_long_side.split(",")):
        out = _build(world, base / ("labels" if long_side == 0 else f"labels-{long_side}"), False, long_side)
        data = DVGTBatches([out])
        plans = list(DVGTSampler(data, batches=args.sampler_batches, seed=0))
        per_batch = sum(len(p.frames) * len(p.cameras) for p in plans) / len(plans)
        row = next(data.labels[0].rows())
        stored = f"{row['label_width'] or row['width']}x{row['label_height'] or row['height']}"
        resampled = (
            "no"
            if resized_size(row["width"], row["height"])
            == (
                row["label_width"] or row["width"],
                row["label_height"] or row["height"],
            )
            else "yes"
        )
        for nw in workers:
            rate, image_rate = _measure_sampler(data, nw, args.sampler_batches, args.epochs, seed=0)
            print(f"| {stored:16s} | {nw:11d} | {rate:9.2f} | {image_rate:8.1f} | {per_batch:12.1f} | {resampled:9s} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--frames", type=int, default=2, help="T")
    ap.add_argument("--views", type=int, default=6, help="N")
    ap.add_argument("--size", default="135x240", help="HxW of the resized runs ('' for none)")
    ap.add_argument("--workers", default="0,2", help="DataLoader num_workers values")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--only", choices=("clips", "sampler"), default=None, help="run one of the two tables")
    ap.add_argument("--sampler-world", default="480x270", help="WxH of the sampler's world images")
    ap.add_argument("--label-long-side", default="0", help="label_long_side values of the sampler's builds")
    ap.add_argument("--sampler-batches", type=int, default=8, help="DVGT batches per epoch")
    args = ap.parse_args()

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="labelgen-bench-reader-")
        args.out = Path(tmp.name)
    if args.only != "sampler":
        clips_table(args)
    if args.only != "clips":
        sampler_table(args)
    if tmp is not None:
        tmp.cleanup()


def clips_table(args: argparse.Namespace) -> None:
    world = args.out / "world"
    if not (world / "truth" / "world.json").is_file():
        from labelgen.synthetic import generate_world

        generate_world(args.out, scenes=args.scenes, samples=args.samples)
    builds = {
        "root": _build(world, args.out / "labels", False),
        "embedded": _build(world, args.out / "labels-embed", True),
    }
    sizes: list[tuple[int, int] | None] = [None]
    if args.size:
        h, w = (int(x) for x in args.size.lower().split("x"))
        sizes.append((h, w))
    workers = [int(w) for w in args.workers.split(",")]

    print(f"torch {torch.__version__}, torch threads {torch.get_num_threads()}, T={args.frames} N={args.views}")
    header = "| images   | size      | num_workers | clips | clips/s | MB read/clip | cold MB/clip | MB in item |"
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for source, out in builds.items():
        for size in sizes:
            clips = Clips(out, frames=args.frames, views=args.views, size=size)
            item = clips[0]
            item_mb = sum(v.numel() * v.element_size() for v in item.values() if torch.is_tensor(v)) / 1e6
            cold = f"{_cold_bytes(clips) / 1e6:.2f}"
            for nw in workers:
                rate, per_clip = _measure(clips, nw, args.epochs)
                size_s = "full" if size is None else f"{size[0]}x{size[1]}"
                mb = "" if per_clip != per_clip else f"{per_clip / 1e6:.2f}"
                print(
                    f"| {source:8s} | {size_s:9s} | {nw:11d} | {len(clips):5d} | {rate:7.2f} | {mb:>12s} | "
                    f"{cold if nw == 0 else '':>12s} | {item_mb:10.1f} |"
                )


if __name__ == "__main__":
    main()
