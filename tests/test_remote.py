"""Object storage in and out: builds into and from ``s3://`` against a local S3-compatible server
(moto's server mode over HTTP, started here), compared with local builds; kills resumed against
the bucket; tampered objects; readers, verify and audit on ``s3://``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from buildkit import cli_build, folder_files, tiny_world
from buildkit import nuscenes_build_args as _args
from click.testing import CliRunner
from s3kit import moto_bucket, objects

pytest.importorskip("moto.server", reason="moto[server] is not installed (pip install 'labelgen[test]')")
pytest.importorskip("s3fs", reason="s3fs is not installed (pip install 'labelgen[remote]')")
boto3 = pytest.importorskip("boto3")

from labelgen import storage  # noqa: E402
from labelgen.cli import cli  # noqa: E402

TESTS = Path(__file__).resolve().parent
BUCKET = "labelgen-test"


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on 127.0.0.1 (HTTP), the AWS_* variables pointing at it, and a bucket."""
    with moto_bucket(BUCKET) as client:
        yield client


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return tiny_world(tmp_path_factory, "s3world", scenes=3, seed=5)


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory) -> Path:
    """The same build into a local folder."""
    return cli_build(world, tmp_path_factory.mktemp("ref") / "labels")


def _keys(client, prefix: str) -> dict[str, bytes]:
    """Every object below ``prefix`` (relative key -> bytes)."""
    return objects(client, BUCKET, prefix)


def _remote_files(client, prefix: str) -> dict[str, bytes]:
    """Shards, verdict tables and the manifest of a remote build (as buildkit.folder_files)."""
    objs = _keys(client, prefix)
    return {k: v for k, v in objs.items() if k.startswith(("shards/", "verdicts/")) or k == "manifest.json"}


def _subprocess(args: list[str], env_extra: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    env.update(env_extra or {})
    return subprocess.run(
        [sys.executable, "-m", "labelgen.cli", *args], env=env, capture_output=True, text=True, timeout=300
    )


def test_uri_helpers_keep_keys_and_local_paths_apart():
    assert storage.is_uri("s3://b/p") and not storage.is_uri("/data/x") and not storage.is_uri(Path("s3:/b"))
    assert storage.location("s3://b/p/") == "s3://b/p"
    assert storage.location("file:///tmp/x") == Path("/tmp/x")
    assert storage.join("s3://b/p", "shards", "a.parquet") == "s3://b/p/shards/a.parquet"
    assert storage.relative("s3://b/p/shards/a.parquet", "s3://b/p") == "shards/a.parquet"
    assert storage.join(Path("/x"), "shards", "a") == Path("/x/shards/a")


def test_a_build_into_s3_writes_what_a_local_build_writes(s3, world, reference):
    out = f"s3://{BUCKET}/run-same"
    result = CliRunner().invoke(cli, _args(world, out))
    assert result.exit_code == 0, result.output
    assert f"manifest: {out}/manifest.json" in result.output
    assert _remote_files(s3, "run-same") == folder_files(reference)
    objs = _keys(s3, "run-same")
    assert not [k for k in objs if ".tmp-" in k], "no temporary object is ever created in the store"
    assert not [k for k in objs if k.startswith("claims/")], "the build released its claims"
    rec = json.loads(objs["records/" + sorted(k for k in objs if k.startswith("records/"))[0].split("/", 1)[1]])
    assert rec["shard"]["etag"] and rec["verdicts"]["etag"]
    # a second run resumes every scene from the bucket
    again = CliRunner().invoke(cli, _args(world, out))
    assert again.exit_code == 0, again.output
    assert "0 built, 3 resumed" in again.output
    assert _remote_files(s3, "run-same") == folder_files(reference)


# One kill runs in the default suite, the others are marked slow (CI runs them: `pytest -m slow`).
@pytest.mark.parametrize(
    "point, workers",
    [
        pytest.param(p, w, id=f"{p}-w{w}", marks=() if (p, w) == ("rename", 1) else pytest.mark.slow)
        for p, w in [("row_group", 1), ("rename", 1), ("record_rename", 1), ("manifest_rename", 1), ("rename", 2)]
    ],
)
def test_a_killed_build_resumes_against_the_bucket_to_identical_files(s3, world, reference, point, workers):
    prefix = f"run-kill-{point}-w{workers}"
    out = f"s3://{BUCKET}/{prefix}"
    nth = 1 if point.startswith("manifest") else 2
    killed = _subprocess(_args(world, out, "--workers", str(workers)), {"LABELGEN_FAULT": f"{point}:{nth}"})
    # One worker: the build dies. Two: the dying worker's scene is retried and the build finishes.
    survived = workers > 1 and killed.returncode == 0 and "retried" in killed.stdout
    assert killed.returncode != 0 or survived, f"the fault point {point} was never reached: {killed.stdout}"
    partial = _keys(s3, prefix)
    assert survived or "manifest.json" not in partial, "the manifest is written last"
    for key, body in partial.items():  # whatever is visible is complete
        if key.endswith(".parquet"):
            assert body[-4:] == b"PAR1", key
    resumed = _subprocess(_args(world, out))
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert _remote_files(s3, prefix) == folder_files(reference)
    left = _keys(s3, prefix)
    assert not [k for k in left if ".tmp-" in k]
    # The killed writer's claims on scenes it had finished may stay; they are not live (its process is gone).
    from labelgen.manifests.claims import live_claim

    for key in (k for k in left if k.startswith("claims/")):
        assert live_claim(out, json.loads(left[key])["scene"]) is None


def _flip_object(client, key: str, offset: int) -> None:
    body = bytearray(client.get_object(Bucket=BUCKET, Key=key)["Body"].read())
    body[offset] ^= 0x5A
    client.put_object(Bucket=BUCKET, Key=key, Body=bytes(body))


def test_a_tampered_object_is_caught_by_verify_and_rebuilt_on_resume(s3, world, reference):
    out = f"s3://{BUCKET}/run-tamper"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    ok = CliRunner().invoke(cli, ["verify", out, "--quiet"])
    assert ok.exit_code == 0, ok.output
    shard = sorted(k for k in _keys(s3, "run-tamper") if k.startswith("shards/"))[0]
    size = len(_keys(s3, "run-tamper")[shard])
    _flip_object(s3, f"run-tamper/{shard}", size // 2)  # same size, new bytes (and a new ETag)
    bad = CliRunner().invoke(cli, ["verify", out, "--quiet"])
    assert bad.exit_code == 1
    assert f"{shard}: sha256 mismatch" in bad.output
    resumed = CliRunner().invoke(cli, _args(world, out))
    assert resumed.exit_code == 0, resumed.output
    assert "changed on disk since they were written and are rebuilt" in resumed.output
    assert "1 built, 2 resumed" in resumed.output
    assert _remote_files(s3, "run-tamper") == folder_files(reference)
    assert CliRunner().invoke(cli, ["verify", out, "--quiet"]).exit_code == 0


def test_a_manifest_claim_that_differs_from_the_bucket_is_caught_by_verify(s3, world):
    out = f"s3://{BUCKET}/run-verify"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    s3.put_object(Bucket=BUCKET, Key="run-verify/shards/foreign.parquet", Body=b"not parquet")
    rec_key = sorted(k for k in _keys(s3, "run-verify") if k.startswith("records/"))[0]
    s3.delete_object(Bucket=BUCKET, Key=f"run-verify/{rec_key}")
    bad = CliRunner().invoke(cli, ["verify", out, "--quiet"])
    assert bad.exit_code == 1
    assert "shards/foreign.parquet: unknown shard" in bad.output
    assert f"{rec_key}: missing" in bad.output


def test_refilter_rejudges_a_remote_build(s3, world, tmp_path):
    out = f"s3://{BUCKET}/run-refilter"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    cfg = tmp_path / "strict.toml"
    cfg.write_text("[filter]\nabs_rel_max = 0.0001\n")
    result = CliRunner().invoke(cli, ["build", "--out", out, "--refilter", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "re-judged 3 of 3 scenes" in result.output
    manifest = json.loads(_keys(s3, "run-refilter")["manifest.json"])
    assert manifest["thresholds"]["abs_rel_max"] == 0.0001
    assert CliRunner().invoke(cli, ["verify", out, "--quiet"]).exit_code == 0


def test_a_dataset_root_in_a_bucket_gives_the_labels_of_the_local_root(s3, world, reference, tmp_path, monkeypatch):
    for path in sorted(p for p in world.rglob("*") if p.is_file()):
        s3.upload_file(str(path), BUCKET, f"world/{path.relative_to(world).as_posix()}")
    cache = tmp_path / "cache"
    monkeypatch.setenv("LABELGEN_CACHE_DIR", str(cache))
    out = tmp_path / "labels"
    result = CliRunner().invoke(cli, _args(f"s3://{BUCKET}/world", out))  # type: ignore[arg-type]
    assert result.exit_code == 0, result.output
    ref = json.loads((reference / "manifest.json").read_text())
    got = json.loads((out / "manifest.json").read_text())
    # Same label hash (the data identity does not depend on where the mirror is) and the same rows.
    assert got["label_sha256"] == ref["label_sha256"]
    assert [s["rows"] for s in got["shards"]] == [s["rows"] for s in ref["shards"]]
    from labelgen.manifests.store import read_build

    cols = ["scene", "frame_index", "camera", "depth", "lidar_depth", "K", "abs_rel", "accepted"]
    assert read_build(out, cols).to_pylist() == read_build(reference, cols).to_pylist()
    # the shards record where the dataset came from
    from labelgen.manifests.shards import read_shard_info

    assert read_shard_info(sorted((out / "shards").glob("*.parquet"))[0]).meta["root"] == f"s3://{BUCKET}/world"
    # A second build re-uses the verified mirror and resumes; a changed object is fetched anew.
    (mirror,) = (cache / "roots").iterdir()
    index = json.loads((mirror / ".labelgen-mirror.json").read_text())
    assert index["uri"] == f"s3://{BUCKET}/world"
    assert len(index["files"]) == len([p for p in world.rglob("*") if p.is_file()])
    some = sorted(index["files"])[0]
    (mirror / some).write_bytes(b"damaged local copy")  # size no longer matches: downloaded again
    again = CliRunner().invoke(cli, _args(f"s3://{BUCKET}/world", out))  # type: ignore[arg-type]
    assert again.exit_code == 0, again.output
    assert "0 built, 3 resumed" in again.output
    assert (mirror / some).read_bytes() == (world / some).read_bytes()


def test_exclusive_create_on_the_bucket_has_exactly_one_winner(s3):
    target = f"s3://{BUCKET}/claims-race/claims/scene.json"
    wins: list[bool] = []
    barrier = threading.Barrier(6)

    def race(i: int) -> None:
        barrier.wait()
        wins.append(storage.create_if_absent(target, json.dumps({"writer": i}).encode()))

    threads = [threading.Thread(target=race, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(wins) == [False] * 5 + [True]
    assert storage.create_if_absent(target, b"{}") is False


def test_claims_on_the_bucket_refuse_a_job_with_another_label_hash(s3):
    from labelgen.manifests import claims

    out = f"s3://{BUCKET}/claims-jobs"
    other = f"{out}/claims/scene-1.json"
    body = {"scene": "scene-1", "writer": "otherhost-1-abcd1234", "label_sha256": "b" * 64, "since": 0}
    assert storage.create_if_absent(other, json.dumps(body).encode())
    assert claims.claim(out, "scene-1", "a" * 64) is False  # a live claim of another writer
    assert claims.live_claim(out, "scene-1")["label_sha256"] == "b" * 64
    assert claims.claim(out, "scene-2", "a" * 64) is True
    claims.release_all(out)
    assert storage.exists(other) and not storage.exists(f"{out}/claims/scene-2.json")


def test_a_store_without_conditional_writes_is_refused_clearly(monkeypatch, s3):
    fs, _ = storage.remote_fs(f"s3://{BUCKET}/x")

    def no_conditional(path, data, mode="overwrite", **kw):
        raise OSError("NotImplemented: A header you provided implies functionality that is not implemented")

    monkeypatch.setattr(fs, "pipe_file", no_conditional)
    with pytest.raises(storage.ConditionalWriteUnsupported, match="does not support conditional writes"):
        storage.create_if_absent(f"s3://{BUCKET}/x/claims/a.json", b"{}")


def test_a_filesystem_whose_writes_take_no_create_mode_is_refused_clearly(monkeypatch, s3):
    fs, _ = storage.remote_fs(f"s3://{BUCKET}/x")

    def no_mode(path, data, **kw):  # an fsspec filesystem predating mode="create"
        if "mode" in kw:
            raise TypeError("pipe_file() got an unexpected keyword argument 'mode'")

    monkeypatch.setattr(fs, "pipe_file", no_mode)
    with pytest.raises(storage.ConditionalWriteUnsupported, match="does not support conditional writes"):
        storage.create_if_absent(f"s3://{BUCKET}/x/claims/b.json", b"{}")


def test_object_storage_without_its_packages_names_the_extra(monkeypatch):
    import fsspec.core

    def missing(*a, **kw):
        raise ImportError("Install s3fs to access S3")

    monkeypatch.setattr(fsspec.core, "url_to_fs", missing)
    from labelgen.errors import MissingExtraError

    with pytest.raises(MissingExtraError, match=r"pip install 'labelgen\[remote\]'"):
        storage.read_bytes("s3://bucket/x/manifest.json")


def test_labelgen_manifest_rewrites_a_remote_manifest_from_its_records(s3, world):
    out = f"s3://{BUCKET}/run-manifest"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    before = _keys(s3, "run-manifest")["manifest.json"]
    s3.delete_object(Bucket=BUCKET, Key="run-manifest/manifest.json")
    result = CliRunner().invoke(cli, ["manifest", out])
    assert result.exit_code == 0, result.output
    assert _keys(s3, "run-manifest")["manifest.json"] == before


def test_two_partitioned_jobs_into_one_prefix_give_the_single_build(s3, world, reference):
    out = f"s3://{BUCKET}/run-parts"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    jobs = [
        subprocess.Popen(
            [sys.executable, "-m", "labelgen.cli", *_args(world, out, "--part", f"{i}/2")],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in (1, 2)
    ]
    for job in jobs:
        stdout, stderr = job.communicate(timeout=300)
        assert job.returncode == 0, stdout + stderr
    result = CliRunner().invoke(cli, ["manifest", out])
    assert result.exit_code == 0, result.output
    assert _remote_files(s3, "run-parts") == folder_files(reference)


def test_audit_of_a_remote_build_writes_its_report_locally(s3, world, tmp_path, monkeypatch):
    out = f"s3://{BUCKET}/run-audit"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    monkeypatch.setenv("LABELGEN_CACHE_DIR", str(tmp_path / "cache"))
    result = CliRunner().invoke(cli, ["audit", out, "--quiet", "--examples", "1"])
    assert result.exit_code == 0, result.output
    (mirror,) = (tmp_path / "cache" / "outs").iterdir()
    assert (mirror / "audit" / "index.html").is_file()
    assert str(mirror / "audit" / "index.html") in result.output
    assert not [k for k in _keys(s3, "run-audit") if k.startswith("audit/")], "the report is not uploaded"


_META = ["scene", "frame_index", "camera", "abs_rel", "delta1", "accepted", "reasons", "patterns"]


def test_labelset_reads_a_remote_build_like_the_local_folder(s3, world, reference):
    import numpy as np

    from labelgen.reader import IntegrityError, LabelSet

    out = f"s3://{BUCKET}/run-read"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    remote, local = LabelSet(out), LabelSet(reference)
    rows = [{k: r[k] for k in _META} for r in remote.rows()]
    assert rows == [{k: r[k] for k in _META} for r in local.rows()] and rows
    first_r, first_l = next(iter(remote.rows())), next(iter(local.rows()))
    np.testing.assert_array_equal(remote.decode_depth(first_r), local.decode_depth(first_l))
    assert len(LabelSet(out, verify=True).manifest["shards"]) == 3
    import pickle

    copy = pickle.loads(pickle.dumps(remote))  # as DataLoader workers get it: no open files carried
    assert [{k: r[k] for k in _META} for r in copy.rows()] == rows
    shard = remote.manifest["shards"][0]["path"]
    size = remote.manifest["shards"][0]["bytes"]
    _flip_object(s3, f"run-read/{shard}", size // 2)
    with pytest.raises(IntegrityError, match="sha256"):
        LabelSet(out, verify=True)


def test_clips_read_a_remote_build(s3, world, reference):
    torch = pytest.importorskip("torch")
    from labelgen.torch import Clips

    out = f"s3://{BUCKET}/run-clips"
    assert CliRunner().invoke(cli, _args(world, out)).exit_code == 0
    remote, local = Clips(out, frames=1, views=2, verify=True), Clips(reference, frames=1, views=2)
    assert len(remote) == len(local) > 0
    a, b = remote[0], local[0]
    for key in ("images", "points", "valid"):
        if key in b:
            assert torch.equal(a[key], b[key]), key


def test_reading_metric_rows_of_a_remote_build_does_not_download_its_blobs(s3, tmp_path, monkeypatch):
    import s3fs

    from labelgen.reader import LabelSet
    from labelgen.synthetic import generate_world

    root = Path(generate_world(tmp_path, scenes=1, samples=2, seed=3, width=640, height=384, inject=False).root)
    out = f"s3://{BUCKET}/run-stream"
    assert CliRunner().invoke(cli, _args(root, out)).exit_code == 0
    fetched: list[int] = []
    original = s3fs.core.S3File._fetch_range

    def counting(self, start, end):
        data = original(self, start, end)
        fetched.append(len(data))
        return data

    monkeypatch.setattr(s3fs.core.S3File, "_fetch_range", counting)
    labels = LabelSet(out)
    rows = [(r["camera"], r["abs_rel"], r["accepted"]) for r in labels.rows()]
    assert len(rows) == labels.manifest["totals"]["images"] > 0
    listed = sum(e["bytes"] for e in labels.manifest["shards"]) + sum(e["bytes"] for e in labels.manifest["verdicts"])
    assert 0 < sum(fetched) < listed / 4, (sum(fetched), listed)
    fetched.clear()
    labels.decode_depth(next(iter(labels.rows())))  # a blob is fetched when it is asked for
    assert sum(fetched) > 0


def test_a_local_build_copied_into_the_bucket_resumes_without_the_model(s3, world, reference):
    for path in sorted(p for p in reference.rglob("*") if p.is_file()):
        s3.upload_file(str(path), BUCKET, f"run-copied/{path.relative_to(reference).as_posix()}")
    out = f"s3://{BUCKET}/run-copied"
    result = CliRunner().invoke(cli, _args(world, out))
    assert result.exit_code == 0, result.output
    # Shards are re-hashed (their ETags were never recorded) and kept; verdict tables whose
    # size/ETag are unknown are re-judged from the stored metrics (as for a local copy): the model never runs.
    assert "0 built" in result.output and "rebuilt" not in result.output
    objs = _keys(s3, "run-copied")
    records = [json.loads(v) for k, v in objs.items() if k.startswith("records/")]
    assert all(r["shard"].get("etag") for r in records), "the re-hashed shards' ETags are recorded"
    assert _remote_files(s3, "run-copied") == folder_files(reference)
