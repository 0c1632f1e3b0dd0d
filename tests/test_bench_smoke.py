"""Smoke runs of every benchmark with tiny sizes: each runs and prints its table.

No timing is asserted (benchmarks are measured by hand, see bench/README.md); this only keeps the
scripts from rotting.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
# The small real dataset samples next to the checkout; benchmarks find them via LABELGEN_REAL_SAMPLES.
REAL_SAMPLES = (BENCH.parent / ".." / "shared" / "data" / "real").resolve()
NEEDS_REAL = {"projection": "nuscenes"}
sys.path.insert(0, str(BENCH))
from run_all import BENCHMARKS  # noqa: E402

# filter_quality exits 1 when its quality targets are missed; at smoke size (54 images) the
# per-pattern counts are too small for the targets to mean anything, so only a crash fails here.
ALLOWED_EXIT = {"filter_quality": (0, 1)}
# a line the table of a benchmark must print (beyond "a header and a row")
EXPECT = {
    "finish_scaling": "| finish threads | images/s | speedup | efficiency | CPU ms/image |",
    "codec_518": "synthetic (sim model, aligned), stored at long side 160: 2 images 160x90,",
    "image_metrics": "| nuScenes | 1600x900 |",
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_benchmark_smoke_run_prints_its_table(name):
    script, _, quick = BENCHMARKS[name]
    if name in NEEDS_REAL and not (REAL_SAMPLES / NEEDS_REAL[name]).is_dir():
        pytest.skip(f"real {NEEDS_REAL[name]} sample not found at {REAL_SAMPLES / NEEDS_REAL[name]}")
    env = {**os.environ, "LABELGEN_REAL_SAMPLES": str(REAL_SAMPLES)}
    cmd = [sys.executable, str(BENCH / script), *quick]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode in ALLOWED_EXIT.get(name, (0,)), proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-4000:]
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) >= 2, proc.stdout[-2000:]  # a header and at least one row
    if name in EXPECT:
        assert EXPECT[name] in proc.stdout, proc.stdout[-2000:]


@pytest.mark.slow
def test_gpu_check_script_smoke_runs_on_the_cpu(tmp_path):
    """bench/gpu_check.sh --smoke: the GPU script's own steps (network built with torch, TorchScript
    through the pipeline, finish-pool scaling, stage table, the ONNX export run with its outputs resized
    on the device and on the host) with a tiny network on the CPU."""
    env = {**os.environ, "WORK": str(tmp_path / "gpu-check"), "PY": sys.executable}
    proc = subprocess.run(
        ["bash", str(BENCH / "gpu_check.sh"), "--smoke"], capture_output=True, text=True, timeout=900, env=env
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-4000:]
    for line in (
        "== finish-pool scaling",
        "LABELGEN_FINISH_THREADS=2",
        "| finish threads | images/s | speedup | efficiency | CPU ms/image |",
        "CPU per image without the model",
        "model: onnx batch 2, outputs resized on the device",
        "model: onnx batch 2, outputs resized on the host",
        "== done",
    ):
        assert line in proc.stdout, proc.stdout[-3000:]
