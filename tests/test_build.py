"""`labelgen build` end to end on the synthetic world: resume after SIGKILL, bad input, demo."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from buildkit import nuscenes_build_args as build_args
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.manifests.codec import decode_depth_png16

WORLD_KW = dict(scenes=3, samples=2, seed=7, inject=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    return Path(generate_world(tmp_path_factory.mktemp("world"), **WORLD_KW).root)


def read_rows(out: Path) -> dict[str, list[dict]]:
    """Rows per shard file: label columns joined with the current verdicts."""
    from labelgen.manifests.store import read_scene

    return {path.name: read_scene(out, path).to_pylist() for path in sorted((out / "shards").glob("*.parquet"))}


@pytest.fixture(scope="module")
def reference_build(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "labels"
    result = CliRunner().invoke(cli, build_args(world, out))
    assert result.exit_code == 0, result.output
    return out


def test_build_writes_one_shard_per_scene_and_a_manifest(reference_build):
    manifest = json.loads((reference_build / "manifest.json").read_text())
    assert manifest["totals"]["scenes"] == 3
    assert manifest["totals"]["images"] == 3 * 2 * 6
    assert manifest["totals"]["errors"] == 0
    assert manifest["model"]["backend"] == "sim"
    assert len(manifest["label_sha256"]) == 64 and len(manifest["verdict_sha256"]) == 64
    for entry in manifest["shards"]:
        path = reference_build / entry["path"]
        assert path.stat().st_size == entry["bytes"]
        assert pq.ParquetFile(path).metadata.num_rows == entry["rows"] == 12
    assert (reference_build / "config.toml").exists()


def test_rerun_skips_finished_scenes_and_overwrite_rebuilds(world, reference_build, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(reference_build, out)
    before = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.parquet")}
    result = CliRunner().invoke(cli, build_args(world, out))
    assert result.exit_code == 0, result.output
    assert "0 built, 3 resumed" in result.output
    assert before == {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.parquet")}
    result = CliRunner().invoke(cli, build_args(world, out, "--overwrite", "--scenes", "synth-0001"))
    assert "1 built" in result.output


def test_changed_config_rebuilds_on_resume(world, reference_build, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(reference_build, out)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[projection]\nmin_depth_m = 2.0\n")
    result = CliRunner().invoke(cli, build_args(world, out, "--config", str(cfg)))
    assert result.exit_code == 0, result.output
    assert "3 built, 0 resumed" in result.output


def test_build_killed_with_sigkill_resumes_to_identical_shards(world, reference_build, tmp_path):
    out = tmp_path / "labels"
    cmd = [sys.executable, "-m", "labelgen.cli", *build_args(world, out)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if list((out / "records").glob("*.json")):
            break
        time.sleep(0.01)
    killed_midway = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed_midway, "the build finished before it could be killed; make the world bigger"
    done = len(list((out / "records").glob("*.json")))
    assert 1 <= done < 3
    result = CliRunner().invoke(cli, build_args(world, out))
    assert result.exit_code == 0, result.output
    assert f"{3 - done} built, {done} resumed" in result.output
    assert read_rows(out) == read_rows(reference_build)
    assert not [p for sub in ("shards", "verdicts", "records") for p in (out / sub).glob(".*")]


class _NaNForOneImage:
    """Wraps a model; returns NaN depth for one image (a model failure on one sample)."""

    def __init__(self, inner, bad_path: str) -> None:
        self.inner, self.bad_path = inner, bad_path
        self.identity, self.batch_size = inner.identity, inner.batch_size

    def predict(self, inputs):
        outs = self.inner.predict(inputs)
        for inp, out in zip(inputs, outs):
            if inp.image_path == self.bad_path:
                out.depth[:] = np.nan
        return outs


def _table(root: Path, name: str) -> list[dict]:
    return json.loads((root / "v1.0-mini" / f"{name}.json").read_text())


def test_bad_inputs_become_error_rows_and_the_rest_is_labelled(world, tmp_path, monkeypatch):
    root = tmp_path / "world"
    shutil.copytree(world, root)
    sample_data = _table(root, "sample_data")
    keyframes = [sd for sd in sample_data if sd["is_key_frame"]]
    scene0 = _table(root, "scene")[0]
    samples0 = {s["token"] for s in _table(root, "sample") if s["scene_token"] == scene0["token"]}
    kf0 = [sd for sd in keyframes if sd["sample_token"] in samples0]
    lidar = sorted([sd for sd in kf0 if sd["filename"].endswith(".pcd.bin")], key=lambda sd: sd["timestamp"])
    cams = sorted(
        [sd for sd in kf0 if sd["filename"].endswith(".jpg") and sd["sample_token"] != lidar[1]["sample_token"]],
        key=lambda sd: sd["filename"],
    )
    truncated, missing, corrupt, nan_image = (
        lidar[1]["filename"],
        cams[0]["filename"],
        cams[1]["filename"],
        cams[2]["filename"],
    )
    blob = (root / truncated).read_bytes()
    (root / truncated).write_bytes(blob[: len(blob) - 7])
    (root / missing).unlink()
    (root / corrupt).write_bytes(b"\xff\xd8\xff garbage, not a JPEG")

    import labelgen.scene_task as st

    real_open_model = st.open_model
    monkeypatch.setattr(st, "open_model", lambda req: _NaNForOneImage(real_open_model(req), nan_image))
    out = tmp_path / "labels"
    result = CliRunner().invoke(cli, build_args(root, out))
    assert result.exit_code == 1, result.output
    assert "errors" in result.output and "failed" in result.output

    rows = [r for rs in read_rows(out).values() for r in rs]
    assert len(rows) == 36
    errors = {r["image_path"]: r["error"] for r in rows if r["error"]}
    lidar_rows = [r for r in rows if r["frame_index"] == 1 and r["scene"] == scene0["name"]]
    assert len(lidar_rows) == 6 and all(truncated in r["error"] for r in lidar_rows)
    assert missing in errors[missing]
    assert corrupt in errors[corrupt] and "corrupt" in errors[corrupt]
    assert nan_image in errors[nan_image] and "NaN" in errors[nan_image]
    assert len(errors) == 6 + 3
    good = [r for r in rows if not r["error"]]
    assert len(good) == 36 - 9 and all(r["depth"] is not None for r in good)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["errors"] == 9


def test_demo_builds_labels_that_match_the_synthetic_truth(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--no-inject", "--quiet"])
    assert result.exit_code == 0, result.output
    assert "shards:" in result.output
    rows = [r for rs in read_rows(out / "labels").values() for r in rs]
    assert len(rows) == 2 * 4 * 6
    checked = 0
    for row in rows[:12]:
        depth = decode_depth_png16(row["depth"])
        truth = np.load(out / "world" / "truth" / f"{Path(row['image_path']).name.rsplit('.', 1)[0]}.npz")["depth"]
        valid = (depth > 0) & (truth > 0)
        assert valid.mean() > 0.3
        abs_rel = float(np.mean(np.abs(depth[valid] - truth[valid]) / truth[valid]))
        assert abs_rel < 0.02, (row["image_path"], abs_rel)
        checked += 1
    assert checked == 12


@pytest.mark.parametrize(
    "model, expect",
    [("/nonexistent/depth.onnx", "weights file not found"), ("sim", "works only on dataset roots written by")],
)
def test_unusable_model_is_a_one_line_error_not_a_traceback(tmp_path, model, expect):
    real = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "nuscenes"
    if not real.is_dir():
        pytest.skip(f"real nuScenes sample not found at {real}")
    args = ["build", "--dataset", "nuscenes", "--root", str(real), "--model", model, "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(cli, [*args, "--quiet"])
    assert result.exit_code == 2
    assert expect in result.output and "Traceback" not in result.output
