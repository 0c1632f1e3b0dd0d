"""Ray executor on a real local Ray cluster: same shards as the local executor, retry after an actor
dies mid-scene (the test model calls os._exit on a chosen image), bounded retries, resume.

The depth model is this module's ``make_model`` through ``--model python:test_ray:make_model``; Ray
workers import it because the fixture puts tests/ on their PYTHONPATH.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'labelgen[ray]')")

from labelgen.build import BuildRequest, run_build  # noqa: E402
from labelgen.depth.base import DepthOutput  # noqa: E402
from labelgen.scene_task import open_adapter  # noqa: E402

TESTS = Path(__file__).resolve().parent
# A real Ray cluster takes a while to start and its tests a minute or two: CI runs them (`pytest -m slow`).
pytestmark = pytest.mark.slow

MODEL = "python:test_ray:make_model"


# --- the test model (imported by Ray workers too) ---------------------------------------------


class ImageDepthModel:
    """Deterministic depth from the image (brightness ramp), mask = not too dark. With a spec
    {"crash_on": image_path, "marker": file}, the process exits hard on that image, once: the
    marker file remembers the crash across processes ({"always": true} crashes every time)."""

    batch_size = 3

    def __init__(self, spec: dict | None = None) -> None:
        self.spec = spec or {}
        self.identity = {"backend": "python-test", "file": "test_ray.ImageDepthModel", "sha256": ""}

    def predict(self, inputs):
        crash_on = self.spec.get("crash_on")
        if crash_on and any(inp.image_path == crash_on for inp in inputs):
            marker = Path(self.spec["marker"])
            if self.spec.get("always") or not marker.exists():
                marker.write_text(str(os.getpid()))
                os._exit(1)  # an actor (or node) dying mid-scene: no exception, no cleanup
        outs = []
        for inp in inputs:
            g = inp.image.astype(np.float32).mean(-1)
            outs.append(DepthOutput(depth=(3.0 + g / 16.0).astype(np.float32), mask=g > 10))
        return outs


def make_model(dataset_root=None, model_spec=None, batch_size=None, device="auto"):
    spec = json.loads(Path(model_spec).read_text()) if model_spec else None
    return ImageDepthModel(spec)


# --- fixtures ------------------------------------------------------------------------------------


def start_local_ray() -> None:
    """``ray.init`` of a local cluster whose workers import this module (``--model python:test_ray:...``).

    Workers inherit the environment of the raylet started by ray.init (the AWS_* variables too): put
    tests/ on their path for the start only."""
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(TESTS)] + ([old] if old else []))
    try:
        # 4 logical CPUs on a 2-core machine: 2 actors + the driver's progress actor (0 CPU) + spare
        # CPUs for Ray's own tasks.
        ray.init(num_cpus=4, include_dashboard=False, logging_level="ERROR", log_to_driver=False)
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old


@pytest.fixture(scope="module")
def ray_cluster():
    start_local_ray()
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    root = tmp_path_factory.mktemp("rayworld")
    info = generate_world(root, scenes=4, samples=2, seed=3, width=160, height=96, inject=False)
    return Path(info.root)


def request(world: Path, out: Path, **kw) -> BuildRequest:
    return BuildRequest(
        dataset="nuscenes", root=str(world), out=str(out), model=MODEL, version="v1.0-mini", workers=1, **kw
    )


def shard_rows(out: Path) -> dict[str, list[dict]]:
    return {p.name: pq.read_table(p).to_pylist() for p in sorted((out / "shards").glob("*.parquet"))}


@pytest.fixture(scope="module")
def local_build(world, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "labels"
    summary = run_build(request(world, out), executor="local", show_progress=False)
    assert summary.ok and len(summary.results) == 4
    return out


def image_of(world: Path, scene_index: int, frame_index: int, camera_index: int) -> tuple[str, str]:
    adapter = open_adapter(request(world, world / "unused"))
    scene = adapter.scenes()[scene_index]
    frame = list(adapter.frames(scene.id))[frame_index]
    return scene.id, frame.cameras[camera_index].image_path


# --- tests ---------------------------------------------------------------------------------------


def test_ray_build_writes_the_same_shards_as_the_local_executor(ray_cluster, world, local_build, tmp_path):
    out = tmp_path / "labels"
    summary = run_build(request(world, out), executor="ray", show_progress=False, executor_options={"num_actors": 2})
    assert summary.ok, summary.line()
    assert [r.status for r in summary.results] == ["built"] * 4
    assert all(r.attempts == 1 for r in summary.results)
    assert "retried_scenes" not in summary.manifest
    ref, got = shard_rows(local_build), shard_rows(out)
    assert list(got) == list(ref) and len(got) == 4
    for name in ref:
        assert got[name] == ref[name], name  # every column of every row, depth blobs included
    assert summary.manifest["totals"] == json.loads((local_build / "manifest.json").read_text())["totals"]


def test_actor_killed_mid_scene_is_retried_and_the_build_completes(ray_cluster, world, local_build, tmp_path):
    scene_id, image_path = image_of(world, scene_index=2, frame_index=1, camera_index=2)
    marker = tmp_path / "crashed-once"
    spec = tmp_path / "crash.json"
    spec.write_text(json.dumps({"crash_on": image_path, "marker": str(marker)}))
    out = tmp_path / "labels"
    summary = run_build(
        request(world, out, model_spec=str(spec)),
        executor="ray",
        show_progress=False,
        executor_options={"num_actors": 2},
    )
    assert marker.exists(), "the test model never reached its crash image"
    assert summary.ok, summary.line()
    attempts = {r.scene: r.attempts for r in summary.results}
    assert attempts[scene_id] == 2 and all(a == 1 for s, a in attempts.items() if s != scene_id)
    assert summary.manifest["retried_scenes"] == [{"scene": scene_id, "attempts": 2}]
    assert "; 1 scene retried" in summary.line()
    # Nothing half-written is left and the retried scene's rows equal the local build's.
    assert list((out / "shards").glob(".*tmp*")) == []
    ref, got = shard_rows(local_build), shard_rows(out)
    assert got == ref


def test_a_scene_that_keeps_killing_its_actor_fails_after_bounded_attempts(ray_cluster, world, tmp_path):
    scene_id, image_path = image_of(world, scene_index=0, frame_index=0, camera_index=0)
    spec = tmp_path / "crash.json"
    spec.write_text(json.dumps({"crash_on": image_path, "marker": str(tmp_path / "m"), "always": True}))
    out = tmp_path / "labels"
    summary = run_build(
        request(world, out, model_spec=str(spec)),
        executor="ray",
        show_progress=False,
        executor_options={"num_actors": 2, "max_attempts": 2},
    )
    failed = {r.scene: r for r in summary.failed_scenes}
    assert list(failed) == [scene_id]
    assert failed[scene_id].attempts == 2 and "worker died 2 times" in failed[scene_id].message
    assert sum(r.status == "built" for r in summary.results) == 3
    assert [f["scene"] for f in summary.manifest["failed_scenes"]] == [scene_id]
    assert not (out / "shards" / f"{scene_id}.parquet").exists()


def test_rerun_after_an_interrupted_ray_build_only_builds_missing_scenes(ray_cluster, world, local_build, tmp_path):
    out = tmp_path / "labels"
    first = run_build(request(world, out), executor="ray", show_progress=False, executor_options={"num_actors": 2})
    assert first.ok
    # A driver killed mid-build leaves some shards missing and a temporary behind.
    victim = sorted((out / "shards").glob("*.parquet"))[1]
    victim.unlink()
    from labelgen.manifests.shards import _WRITER

    dead_writer = _WRITER.rpartition("-")[0] + "-99999"  # this host, a process that is gone
    (out / "shards" / f".{victim.name}.tmp-{dead_writer}-0badf00d").write_bytes(b"partial")
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.parquet")}
    again = run_build(request(world, out), executor="ray", show_progress=False, executor_options={"num_actors": 2})
    assert again.ok
    status = {r.scene + ".parquet": r.status for r in again.results}
    assert status[victim.name] == "built" and sum(s == "skipped" for s in status.values()) == 3
    assert all((out / "shards" / n).stat().st_mtime_ns == t for n, t in mtimes.items())  # untouched
    assert list((out / "shards").glob(".*tmp*")) == []
    assert shard_rows(out) == shard_rows(local_build)
