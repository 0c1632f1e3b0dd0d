"""`labelgen ls s3://bucket/prefix`: the scene table of a build in object storage, read from its
records alone, against a local S3-compatible server (moto's server mode over HTTP, started here)."""

from __future__ import annotations

from pathlib import Path

import pytest
from buildkit import nuscenes_build_args
from click.testing import CliRunner
from s3kit import moto_bucket

pytest.importorskip("moto.server", reason="moto[server] is not installed (pip install 'labelgen[test]')")
pytest.importorskip("s3fs", reason="s3fs is not installed (pip install 'labelgen[remote]')")
boto3 = pytest.importorskip("boto3")

from labelgen.cli import cli  # noqa: E402

BUCKET = "labelgen-ls"


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on 127.0.0.1 (HTTP), the AWS_* variables pointing at it, and a bucket."""
    with moto_bucket(BUCKET) as client:
        yield client


@pytest.fixture(scope="module")
def local_build(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("lsworld")
    root = generate_world(base, scenes=2, samples=1, seed=3, width=160, height=96, inject=False).root
    out = base / "labels"
    result = CliRunner().invoke(cli, nuscenes_build_args(root, out))
    assert result.exit_code == 0, result.output
    return out


def _upload(client, folder: Path, prefix: str, only: tuple[str, ...]) -> None:
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if path.is_file() and rel.startswith(only):
            client.put_object(Bucket=BUCKET, Key=f"{prefix}/{rel}", Body=path.read_bytes())


def test_ls_of_a_build_in_a_bucket_matches_the_local_listing_without_its_shards(s3, local_build):
    expected = CliRunner().invoke(cli, ["ls", str(local_build)])
    assert expected.exit_code == 0, expected.output
    assert len(expected.output.splitlines()) == 4  # header, two scenes, total
    _upload(s3, local_build, "with-records", ("records/", "manifest.json"))  # no shard, no verdict table
    result = CliRunner().invoke(cli, ["ls", f"s3://{BUCKET}/with-records"])
    assert result.exit_code == 0, result.output
    assert result.output == expected.output
    _upload(s3, local_build, "manifest-only", ("manifest.json",))
    result = CliRunner().invoke(cli, ["ls", f"s3://{BUCKET}/manifest-only/"])
    assert result.exit_code == 0, result.output
    assert result.output == expected.output


def test_ls_of_a_prefix_that_holds_no_build_is_a_clear_error(s3):
    s3.put_object(Bucket=BUCKET, Key="other/readme.txt", Body=b"hello")
    for uri in (f"s3://{BUCKET}/other", f"s3://{BUCKET}/nothing-here"):
        result = CliRunner().invoke(cli, ["ls", uri])
        assert result.exit_code == 2, result.output
        assert result.output.startswith(f"labelgen: error: {uri}: ")
        assert "give the --out folder of a `labelgen build`" in result.output
