"""Many jobs, one folder: partitioned builds, claims, conflicting configurations, other datasets."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from buildkit import cli_build, tiny_world
from buildkit import folder_files as _files
from buildkit import nuscenes_build_args as _args
from click.testing import CliRunner

from labelgen.cli import cli

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return tiny_world(tmp_path_factory, "partsworld", scenes=4, seed=9)


@pytest.fixture(scope="module")
def single(world, tmp_path_factory) -> Path:
    return cli_build(world, tmp_path_factory.mktemp("single") / "labels")


def _spawn(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen(
        [sys.executable, "-m", "labelgen.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_four_concurrent_parts_give_the_same_folder_as_one_build(world, single, tmp_path):
    out = tmp_path / "labels"
    procs = [_spawn(_args(world, out, "--part", f"{i}/4")) for i in range(1, 5)]
    for p in procs:
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stdout + stderr
        assert "1 built" in stdout
    result = CliRunner().invoke(cli, ["manifest", str(out)])
    assert result.exit_code == 0, result.output
    assert _files(out) == _files(single)
    assert not list((out / "claims").glob("*"))


def test_a_failure_in_one_part_shows_in_the_final_manifest(world, tmp_path):
    root = tmp_path / "world"
    shutil.copytree(world, root)
    sample_data = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    jpg = next(sd["filename"] for sd in sample_data if sd["is_key_frame"] and sd["filename"].endswith(".jpg"))
    (root / jpg).write_bytes(b"not a jpeg")
    out = tmp_path / "labels"
    procs = [_spawn(_args(root, out, "--part", f"{i}/2")) for i in (1, 2)]
    codes = sorted(p.wait(timeout=300) for p in procs)
    assert codes == [0, 1]
    result = CliRunner().invoke(cli, ["manifest", str(out)])
    assert result.exit_code == 1
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["scenes"] == 4 and manifest["totals"]["errors"] == 1


def test_parts_are_disjoint_and_cover_the_scene_list(world, tmp_path):
    out = tmp_path / "labels"
    seen = []
    for i in (1, 2, 3):
        result = CliRunner().invoke(cli, _args(world, out, "--part", f"{i}/3"))
        assert result.exit_code == 0, result.output
        seen.append(len(json.loads((out / "manifest.json").read_text())["shards"]))
    assert seen == [2, 3, 4]  # 4 scenes in 3 parts: 2 + 1 + 1


def test_a_job_with_another_configuration_is_refused_while_a_live_job_holds_the_scenes(world, single, tmp_path):
    from labelgen.manifests.shards import _WRITER

    out = tmp_path / "labels"
    shutil.copytree(single, out)
    (out / "claims").mkdir(exist_ok=True)
    # A live writer on this host (this test's own process, another writer id) labels synth-0001.
    claim = {"scene": "synth-0001", "writer": f"{_WRITER}-0badf00d", "label_sha256": "f" * 64, "since": time.time()}
    (out / "claims" / "synth-0001.json").write_text(json.dumps(claim))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[projection]\nmin_depth_m = 1.5\n")
    result = CliRunner().invoke(cli, _args(world, out, "--config", str(cfg)))
    assert result.exit_code == 2, result.output
    assert "being labelled right now by another job" in result.output and "synth-0001" in result.output
    # Nothing was written, and its own claims are released.
    assert _files(out) == _files(single)
    assert [p.name for p in (out / "claims").iterdir()] == ["synth-0001.json"]
    # A claim of a process that is gone does not block.
    claim["writer"] = _WRITER.rpartition("-")[0] + "-99999-0badf00d"
    (out / "claims" / "synth-0001.json").write_text(json.dumps(claim))
    result = CliRunner().invoke(cli, _args(world, out, "--config", str(cfg)))
    assert result.exit_code == 0, result.output and "4 built" in result.output


def test_building_another_dataset_into_a_folder_is_refused(world, single, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(single, out)
    rec = next((out / "records").glob("*.json"))
    data = json.loads(rec.read_text())
    data["dataset"] = "kitti"  # as if a KITTI build had written this folder
    rec.write_text(json.dumps(data))
    result = CliRunner().invoke(cli, _args(world, out))
    assert result.exit_code == 2
    assert "holds labels of dataset 'kitti'" in result.output and "--overwrite" in result.output


@pytest.mark.parametrize(
    "args, expect",
    [
        (["--workers", "0"], "not a number of workers"),
        (["--workers", "-1"], "not a number of workers"),
        (["--limit", "-1"], "-1 is not in the range"),
        (["--part", "3/2"], "I must be between 1 and N"),
        (["--part", "x"], "is not I/N"),
    ],
)
def test_bad_cli_values_are_refused(world, tmp_path, args, expect):
    result = CliRunner().invoke(cli, _args(world, tmp_path / "o", *args))
    assert result.exit_code == 2 and expect in result.output, result.output


def test_repeated_scenes_are_built_once(world, tmp_path):
    out = tmp_path / "o"
    result = CliRunner().invoke(cli, _args(world, out, "--scenes", "synth-0000", "--scenes", "synth-0000"))
    assert result.exit_code == 0, result.output
    assert "1 built" in result.output and json.loads((out / "manifest.json").read_text())["totals"]["scenes"] == 1
