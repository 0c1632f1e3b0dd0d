"""Integrity under faults: kills at named points of the write path, dying workers, misbehaving models."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from buildkit import cli_build, tiny_world
from buildkit import folder_files as _files
from buildkit import nuscenes_build_args as _args
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.faults import POINTS

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return tiny_world(tmp_path_factory, "faultworld", scenes=3, seed=5)


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory) -> Path:
    return cli_build(world, tmp_path_factory.mktemp("ref") / "labels")


def _subprocess_build(args: list[str], env_extra: dict[str, str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]), **env_extra}
    return subprocess.run(
        [sys.executable, "-m", "labelgen.cli", *args], env=env, capture_output=True, text=True, timeout=300
    )


# Three kills (mid-shard, before the rename, in the manifest) run in the default suite; the other
# points and the two-worker cases are marked slow (CI runs them: `pytest -m slow`).
_FAST = {("row_group", 1), ("rename", 1), ("manifest_rename", 1)}
_CASES = [
    pytest.param(p, w, id=f"{p}-w{w}", marks=() if (p, w) in _FAST else pytest.mark.slow)
    for p, w in [(p, 1) for p in POINTS] + [(p, 2) for p in ("row_group", "rename", "record_rename", "manifest_rename")]
]


@pytest.mark.parametrize("point, workers", _CASES)
def test_a_kill_at_any_write_point_resumes_to_identical_files(world, reference, tmp_path, point, workers):
    out = tmp_path / "labels"
    args = _args(world, out, "--workers", str(workers))
    # The 2nd time a scene's point is reached: one scene is complete, the next is not. The
    # manifest is written once per build.
    nth = 1 if point.startswith("manifest") else 2
    killed = _subprocess_build(args, {"LABELGEN_FAULT": f"{point}:{nth}"})
    # One worker: the build dies. Two: a dying worker is survived (its scene is retried), unless
    # the point is in the driver (the manifest).
    survived = killed.returncode == 0 and "retried" in killed.stdout
    assert killed.returncode != 0 or survived, f"the fault point {point} was never reached: {killed.stdout}"
    resumed = _subprocess_build(args, {})
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert _files(out) == _files(reference)
    assert not [p for sub in ("shards", "verdicts", "records") for p in (out / sub).glob(".*")]
    assert not list(out.glob(".*tmp*"))


def _spec(tmp_path: Path, world: Path, **spec) -> Path:
    sample = json.loads((world / "v1.0-mini" / "sample_data.json").read_text())
    image = next(sd["filename"] for sd in sample if sd["is_key_frame"] and sd["filename"].endswith(".jpg"))
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"on": image, "marker": str(tmp_path / "marker"), **spec}))
    return path


def test_a_worker_that_dies_once_is_retried_and_the_build_completes(world, reference, tmp_path):
    out = tmp_path / "labels"
    spec = _spec(tmp_path, world, do="exit")
    args = _args(world, out, "--workers", "2", "--model-spec", str(spec), model="python:crashing_model:make")
    result = _subprocess_build(args, {})
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "marker").exists(), "the model never reached its crash image"
    assert "retried" in result.stdout
    ref = {k: v for k, v in _files(reference).items() if k != "manifest.json"}
    got = {k: v for k, v in _files(out).items() if k != "manifest.json"}
    assert got.keys() == ref.keys()


def test_a_scene_that_always_kills_its_worker_fails_alone(world, tmp_path):
    out = tmp_path / "labels"
    spec = _spec(tmp_path, world, do="exit", always=True)
    args = _args(world, out, "--workers", "2", "--model-spec", str(spec), model="python:crashing_model:make")
    result = _subprocess_build(args, {})
    assert result.returncode == 1, result.stdout + result.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["failed_scenes"] == 1 and manifest["totals"]["scenes"] == 2
    failed = manifest["failed_scenes"][0]
    assert "worker died 3 times" in failed["error"]
    assert f"scene {failed['scene']} failed" in result.stderr


def test_sys_exit_in_model_code_is_an_error_row_not_the_end_of_the_build(world, tmp_path):
    out = tmp_path / "labels"
    spec = _spec(tmp_path, world, do="sys_exit", always=True)
    result = CliRunner().invoke(cli, _args(world, out, "--model-spec", str(spec), model="python:crashing_model:make"))
    assert result.exit_code == 1, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["scenes"] == 3 and manifest["totals"]["failed_scenes"] == 0
    assert manifest["totals"]["errors"] == 1


@pytest.mark.parametrize("dtype", ["float16", "int"])
def test_a_model_output_of_the_wrong_dtype_costs_at_most_its_row(world, tmp_path, dtype):
    out = tmp_path / "labels"
    spec = _spec(tmp_path, world, do=dtype)
    result = CliRunner().invoke(cli, _args(world, out, "--model-spec", str(spec), model="python:crashing_model:make"))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["failed_scenes"] == 0, result.output
    assert manifest["totals"]["errors"] <= 1


def test_ctrl_c_stops_the_build_and_leaves_a_folder_that_resumes(world, reference, tmp_path):
    import signal
    import time

    out = tmp_path / "labels"
    spec = tmp_path / "slow.json"
    spec.write_text("{}")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-m", "labelgen.cli", *_args(world, out, "--workers", "2")],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "shards").is_dir():
        time.sleep(0.02)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    t0 = time.time()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the build did not stop within 20 s of Ctrl-C")
    assert time.time() - t0 < 20
    resumed = _subprocess_build(_args(world, out), {})
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert _files(out) == _files(reference)


def test_disk_full_is_a_one_line_error_naming_the_path(world, tmp_path, monkeypatch):
    import errno

    import labelgen.manifests.shards as shards

    real = shards._HashingFile.write

    def full(self, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(self._fh.name))

    monkeypatch.setattr(shards._HashingFile, "write", full)
    out = tmp_path / "labels"
    result = CliRunner().invoke(cli, _args(world, out))
    monkeypatch.setattr(shards._HashingFile, "write", real)
    assert result.exit_code != 0
    assert "Traceback" not in result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["failed_scenes"] == 3
    assert "No space left on device" in manifest["failed_scenes"][0]["error"]
    assert not [p for sub in ("shards", "verdicts") for p in (out / sub).glob(".*")]
    shutil.rmtree(out)
