"""Run every benchmark in bench/ and print their tables (`make bench`).

Usage::

    .venv/bin/python bench/run_all.py            # full runs (tens of minutes on 2 cores)
    .venv/bin/python bench/run_all.py --quick    # smoke runs with tiny sizes (what CI exercises)
    .venv/bin/python bench/run_all.py --only align projection

Each benchmark is a separate process, so one that fails does not stop the others; the exit
status is non-zero if any failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent

# name -> (script, full-run arguments, quick-run arguments)
BENCHMARKS: dict[str, tuple[str, list[str], list[str]]] = {
    "projection": ("bench_projection.py", [], ["--quick"]),
    "align": ("bench_align.py", [], ["--quick"]),
    "trunc_roe": ("bench_trunc_roe.py", [], ["--quick"]),
    "synthetic": ("bench_synthetic.py", [], ["--scenes", "1", "--samples", "1", "--width", "160", "--height", "96"]),
    "pipeline": (
        "pipeline.py",
        [],
        ["--scenes", "1", "--samples", "2", "--width", "160", "--height", "96", "--per-image-ms", "5", "--repeat", "1"]
        + ["--stages", "--stage-repeat", "1", "--one-core", "--label-long-side", "0,64"],
    ),
    "finish_scaling": (
        "pipeline.py",
        ["--width", "1600", "--height", "900", "--scenes", "1", "--samples", "4"]
        + ["--finish-scaling", "1,2,4,8", "--one-core", "--repeat", "3", "--label-long-side", "0,518"],
        ["--scenes", "1", "--samples", "2", "--width", "160", "--height", "96"]
        + ["--finish-scaling", "1,2", "--one-core", "--repeat", "1", "--label-long-side", "0,64"],
    ),
    "filter_quality": ("filter_quality.py", ["--workers", "2"], ["--quick"]),
    "reader": ("reader.py", ["--epochs", "5"], ["--scenes", "1", "--samples", "2", "--epochs", "1", "--workers", "0"]),
    "audit_scale": ("audit_scale.py", [], ["--rows", "240", "--rows-per-shard", "60"]),
    "codec": ("codec.py", [], ["--quick"]),
    "codec_518": ("codec.py", ["--label-long-side", "518"], ["--quick", "--label-long-side", "160"]),
    "image_metrics": ("image_metrics.py", [], ["--quick"]),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke runs with tiny sizes")
    ap.add_argument("--only", nargs="*", choices=sorted(BENCHMARKS), help="run only these")
    args = ap.parse_args()
    failed = []
    for name in args.only or BENCHMARKS:
        script, full, quick = BENCHMARKS[name]
        cmd = [sys.executable, str(BENCH / script), *(quick if args.quick else full)]
        print(f"\n=== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd)
        print(f"=== {name}: exit {rc} in {time.perf_counter() - t0:.1f} s", flush=True)
        if rc != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
