"""Audit, verify, reader-open and resume time of a large build: a demo build replicated to >= 10,000 rows.

Usage: .venv/bin/python bench/audit_scale.py [--rows 10000] [--rows-per-shard 120] [--work /tmp/audit-scale]

Without ``--work`` everything goes to a temporary folder removed at the end; with it, the demo
build is reused by later runs.

The demo build (synthetic world, sim model) is labelled once; its rows (label columns joined with
their verdicts) are then replicated into new scenes with new ids (metrics jittered by ~1% so
histograms are not spikes; verdicts, depth blobs and images unchanged), each written as the build
writes a scene (``labelgen.manifests.store.write_scene``: label shard, verdict table, record), and
the manifest is built from the records. Prints two tables of wall times:

* ``labelgen audit`` (with and without example images), ``labelgen verify``, opening a
  ``LabelSet`` (the default cheap checks: manifest, records listing, stat calls, footers; and
  ``verify=True``: every file re-hashed, records, footers, every page read) and a ``Clips`` index;
* a ``labelgen build`` resume of the folder (``labelgen.build.run_build`` with the demo's request,
  the adapter's scene list replaced by the replica ids, so the label and verdict hashes match every
  record): every scene current (the planner reads each record and stats both files), then every
  shard's mtime changed (``os.utime``: each shard is re-hashed once and its record rewritten), then
  current again. ``of which plan`` is the planner alone; the rest is opening the adapter, the model
  fingerprint, records read for the dataset check and the manifest, and writing the manifest.

Files are read through the page cache (a second read of the folder is not a cold read).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _current(out: Path) -> bool:
    """Whether ``out`` holds a finished build of this labelgen's schema (a reusable work folder)."""
    from labelgen.manifests.schema import SCHEMA_VERSION

    try:
        return json.loads((out / "manifest.json").read_text()).get("schema_version") == SCHEMA_VERSION
    except (OSError, ValueError, AttributeError):
        return False


def demo_request(work: Path, out: Path):
    """The ``BuildRequest`` of the demo build, writing into ``out``."""
    from labelgen.build import BuildRequest
    from labelgen.config import load_config

    root = next((work / "demo" / "world").rglob("v1.0-mini")).parent
    return BuildRequest(
        dataset="nuscenes", root=str(root), out=str(out), model="sim", config=load_config(None), version="v1.0-mini"
    )


def demo_build(work: Path) -> Path:
    from labelgen.build import run_build
    from labelgen.synthetic import generate_world

    out = work / "demo" / "labels"
    if _current(out):
        return out
    shutil.rmtree(work / "demo", ignore_errors=True)  # absent, or left by a labelgen of another schema
    generate_world(work / "demo" / "world", scenes=2, samples=4, seed=0, inject=True)
    run_build(demo_request(work, out), show_progress=False)
    return out


class _Renamed:
    """The demo's adapter listing the replica scenes (same dataset, split and options) instead of its own."""

    def __init__(self, adapter, ids: list[str]) -> None:
        template = adapter.scenes()[0]
        self._adapter = adapter
        self._scenes = [dataclasses.replace(template, id=i) for i in ids]

    def scenes(self):
        return list(self._scenes)

    def __getattr__(self, name):
        return getattr(self._adapter, name)


def resume_timings(work: Path, big: Path) -> list[tuple[str, float, float, str]]:
    """(case, wall s, of which plan s, summary line) of ``run_build`` resumes of ``big``."""
    import labelgen.build as build
    from labelgen import scene_task

    ids = sorted(json.loads(p.read_text())["scene"] for p in (big / "records").glob("*.json"))
    req = demo_request(work, big)
    real_open, real_plan = scene_task.open_adapter, build.plan_build
    plan_s: list[float] = []

    def timed_plan(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return real_plan(*args, **kwargs)
        finally:
            plan_s.append(time.perf_counter() - t0)

    def run(case: str) -> tuple[str, float, float, str]:
        plan_s.clear()
        t0 = time.perf_counter()
        summary = build.run_build(req, show_progress=False)
        return case, time.perf_counter() - t0, sum(plan_s), summary.line().split(" (")[0]

    scene_task.open_adapter = lambda r: _Renamed(real_open(r), ids)
    build.plan_build = timed_plan
    try:
        results = [run("every scene current")]
        for path in (big / "shards").glob("*.parquet"):  # new mtimes, same bytes
            st = path.stat()
            os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        results.append(run("every shard's mtime changed (re-hash)"))
        results.append(run("current again (records updated)"))
    finally:
        scene_task.open_adapter, build.plan_build = real_open, real_plan
    return results


def replicate(src: Path, dst: Path, rows: int, rows_per_shard: int, seed: int = 0) -> tuple[int, int, int]:
    from labelgen.manifests import store
    from labelgen.manifests.manifest import build_manifest, write_manifest
    from labelgen.manifests.shards import read_shard_info, shard_path, verdict_path

    rng = np.random.default_rng(seed)
    if dst.exists():
        shutil.rmtree(dst)
    base = store.read_build(src).to_pylist()  # label columns + the current verdicts
    first = base[0]["scene"]
    label_meta = read_shard_info(shard_path(src, first)).meta
    verdict_meta = read_shard_info(verdict_path(src, first)).meta
    # Each replica scene holds the demo's frames one after the other (renumbered), so its keys
    # (scene, frame_index, camera) stay unique as in a real build.
    frames = {k: j for j, k in enumerate(dict.fromkeys((r["scene"], r["frame_index"]) for r in base))}
    block = [
        {**row, "frame_index": (i // len(base)) * len(frames) + frames[(row["scene"], row["frame_index"])]}
        for i, row in enumerate((base * -(-rows_per_shard // len(base)))[:rows_per_shard])
    ]
    jittered = ("overlap", "abs_rel", "delta1", "uv_spread", "sharpness", "residual")
    n_shards = -(-rows // rows_per_shard)
    total = 0
    for k in range(n_shards):
        scene = f"replica-{k:05d}"
        out_rows = []
        for row in block:
            new = {**row, "scene": scene}
            for name in jittered:
                v = row[name]
                if v is not None and np.isfinite(v):
                    v = float(v * np.exp(rng.normal(0, 0.01)))
                    new[name] = min(v, 100.0) if name == "overlap" else v
            out_rows.append(new)
        rec = store.write_scene(dst, scene, out_rows, label_meta, verdict_meta, row_group_rows=24)
        total += rec["shard"]["rows"]
    write_manifest(dst, build_manifest(dst))
    size = sum(p.stat().st_size for p in (dst / "shards").glob("*.parquet"))
    size += sum(p.stat().st_size for p in (dst / "verdicts").glob("*.parquet"))
    return total, n_shards, size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=10_000)
    ap.add_argument("--rows-per-shard", type=int, default=120)
    ap.add_argument(
        "--work", type=Path, default=None, help="work folder, reused across runs (default: a temporary one)"
    )
    args = ap.parse_args()
    from labelgen.audit.report import run_audit
    from labelgen.audit.verify import verify_build
    from labelgen.reader import LabelSet
    from labelgen.torch import Clips

    t0 = time.perf_counter()
    tmp = None
    if args.work is None:  # a private folder: concurrent runs must not share (and delete) one
        tmp = tempfile.TemporaryDirectory(prefix="labelgen-audit-scale-")
        args.work = Path(tmp.name)
    src = demo_build(args.work)
    t_demo = time.perf_counter() - t0
    t0 = time.perf_counter()
    big = args.work / "big"
    rows, shards, size = replicate(src, big, args.rows, args.rows_per_shard)
    t_rep = time.perf_counter() - t0
    results = []
    for label, fn in (
        ("audit --examples 3", lambda: run_audit(big, examples=3, progress=False)),
        ("audit --examples 0", lambda: run_audit(big, examples=0, progress=False)),
        ("verify (sha256 + decode every blob)", lambda: verify_build(big)),
        ("LabelSet open (cheap checks)", lambda: LabelSet(big)),
        ("LabelSet open, verify=True", lambda: LabelSet(big, verify=True)),
        ("Clips open (index, T=2 N=6)", lambda: Clips(big, frames=2, views=6)),
    ):
        t0 = time.perf_counter()
        res = fn()
        results.append((label, time.perf_counter() - t0, getattr(res, "ok", True)))
    print(
        f"build: {rows} rows in {shards} shards, {size / 2**20:.0f} MiB (demo {t_demo:.1f} s, replication {t_rep:.1f} s)"
    )
    print(f"{'command':40s} {'wall s':>8s} {'rows/s':>9s} {'ok':>4s}")
    for label, dt, ok in results:
        print(f"{label:40s} {dt:8.3f} {rows / dt:9.0f} {str(ok):>4s}")
    print()
    print(f"labelgen build resume of {rows} rows in {shards} scenes")
    print(f"{'case':40s} {'wall s':>8s} {'plan s':>8s}  summary")
    for case, dt, plan, line in resume_timings(args.work, big):
        print(f"{case:40s} {dt:8.3f} {plan:8.3f}  {line}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
