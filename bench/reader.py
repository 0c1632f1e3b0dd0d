"""Trainer-side reader throughput: DVGT clips per second from a demo build, and bytes read per clip.

Builds a synthetic world with the ``sim`` model twice (images in the dataset root, and embedded
with ``--embed-images``), then iterates ``labelgen.torch.Clips`` through a torch DataLoader with
``num_workers`` 0 and 2 (and any other ``--workers``), for full-size and resized clips. Bytes per
clip are counted by the reader at ``num_workers=0`` (compressed Parquet column chunks actually read
+ image files read from the dataset root) in the sequential pass, where consecutive clips share
cached row-group blob chunks, and "cold" with the reader's cache emptied before every clip (random
access over a large build: each clip reads whole blob column chunks of its row groups).

    .venv/bin/python bench/reader.py                         # 2 scenes x 4 samples, T=2, N=6
    .venv/bin/python bench/reader.py --frames 3 --views 3 --size 252x448 --epochs 3
    .venv/bin/python bench/reader.py --out /tmp/demo          # reuse OUT/world and OUT/labels*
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
from labelgen.torch import Clips


def _build(world: Path, out: Path, embed: bool) -> Path:
    try:  # reuse a finished build of this schema (--out); rebuild one of another labelgen
        if json.loads((out / "manifest.json").read_text()).get("schema_version") == SCHEMA_VERSION:
            return out
    except (OSError, ValueError, AttributeError):
        pass
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_config(None)
    cfg.output.embed_images = embed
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
    args = ap.parse_args()

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="labelgen-bench-reader-")
        args.out = Path(tmp.name)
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
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
