"""``--executor ray`` with ``--out s3://``: Ray actors write the shards, verdicts and records into a
local S3-compatible server (moto over HTTP, started here) exactly as the local executor writes a
folder, and a rerun resumes every scene from the bucket.

The moto server starts before the Ray cluster so that the actors inherit its ``AWS_*`` variables
(the raylet started by ``ray.init`` passes its environment to the workers), as a cluster configured
through the environment would.
"""

from __future__ import annotations

import io
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from buildkit import folder_files, tiny_world
from s3kit import moto_bucket, objects

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'labelgen[ray]')")
pytest.importorskip("moto.server", reason="moto[server] is not installed (pip install 'labelgen[test]')")
pytest.importorskip("s3fs", reason="s3fs is not installed (pip install 'labelgen[remote]')")

from test_ray import start_local_ray  # noqa: E402

from labelgen.build import BuildRequest, run_build  # noqa: E402

BUCKET = "labelgen-ray"
MODEL = "python:test_ray:make_model"
pytestmark = pytest.mark.slow  # a real Ray cluster: CI runs it (`pytest -m slow`)


@pytest.fixture(scope="module")
def cluster_and_bucket():
    """A moto bucket, then a Ray cluster whose workers see its AWS_* variables and tests/."""
    with moto_bucket(BUCKET) as client:
        start_local_ray()
        try:
            yield client
        finally:
            ray.shutdown()


def _request(world: Path, out: str) -> BuildRequest:
    return BuildRequest(dataset="nuscenes", root=str(world), out=out, model=MODEL, version="v1.0-mini", workers=1)


def test_a_ray_build_into_s3_gives_the_local_builds_rows_and_resumes_from_the_bucket(
    cluster_and_bucket, tmp_path_factory
):
    client = cluster_and_bucket
    world = tiny_world(tmp_path_factory, "rays3world", scenes=3, seed=7)
    local = tmp_path_factory.mktemp("raylocal") / "labels"
    assert run_build(_request(world, str(local)), executor="local", show_progress=False).ok

    out = f"s3://{BUCKET}/ray"
    summary = run_build(_request(world, out), executor="ray", show_progress=False, executor_options={"num_actors": 2})
    assert summary.ok, summary.line()
    assert [r.status for r in summary.results] == ["built"] * 3
    objs = objects(client, BUCKET, "ray")
    assert not [k for k in objs if ".tmp-" in k], "no temporary object is ever created in the store"
    assert not [k for k in objs if k.startswith("claims/")], "the build released its claims"
    want = folder_files(local)
    got = {k: v for k, v in objs.items() if k in want}
    assert sorted(got) == sorted(want)
    for key in want:
        if key.endswith(".parquet"):  # every column of every row, depth blobs included
            assert pq.read_table(io.BytesIO(got[key])).to_pylist() == pq.read_table(local / key).to_pylist(), key
    assert summary.manifest["totals"] == run_build(_request(world, str(local)), show_progress=False).manifest["totals"]

    again = run_build(_request(world, out), executor="ray", show_progress=False, executor_options={"num_actors": 2})
    assert again.ok and [r.status for r in again.results] == ["skipped"] * 3
    assert {k: v for k, v in objects(client, BUCKET, "ray").items() if k.startswith("shards/")} == {
        k: v for k, v in objs.items() if k.startswith("shards/")
    }
