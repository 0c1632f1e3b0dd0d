"""Resume never trusts what it cannot check: a changed shard is rebuilt and named, never laundered."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from buildkit import cli_build, flip_in_column, tiny_world
from buildkit import nuscenes_build_args as _args
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.manifests.shards import file_sha256


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return tiny_world(tmp_path_factory, "tamperworld", scenes=2, seed=4)


@pytest.fixture(scope="module")
def built(world, tmp_path_factory) -> Path:
    return cli_build(world, tmp_path_factory.mktemp("built") / "labels")


@pytest.mark.parametrize("column", ["K", "abs_rel", "depth", "patterns_footer"])
def test_a_changed_shard_is_rebuilt_on_resume_and_named(world, built, tmp_path, column):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    path = sorted((out / "shards").glob("*.parquet"))[0]
    original = path.read_bytes()
    if column == "patterns_footer":  # the footer (metadata) instead of a column chunk
        data = bytearray(original)
        data[-20] ^= 0x5A
        path.write_bytes(bytes(data))
    else:
        flip_in_column(path, column, where="end")
    assert path.read_bytes() != original and len(path.read_bytes()) == len(original)
    result = CliRunner().invoke(cli, _args(world, out))
    assert result.exit_code == 0, result.output
    assert "changed on disk since they were written and are rebuilt" in result.output
    assert path.stem in result.output
    assert "1 built, 1 resumed" in result.output
    assert path.read_bytes() == original  # rebuilt to the original rows
    manifest = json.loads((out / "manifest.json").read_text())
    assert {e["sha256"] for e in manifest["shards"]} == {file_sha256(p) for p in (out / "shards").glob("*.parquet")}


def test_a_byte_flip_that_keeps_size_and_mtime_is_never_written_into_the_manifest(world, built, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    path = sorted((out / "shards").glob("*.parquet"))[0]
    recorded = json.loads((out / "manifest.json").read_text())["shards"][0]["sha256"]
    st = path.stat()
    flip_in_column(path, "K", where="end")
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    result = CliRunner().invoke(cli, _args(world, out))
    assert result.exit_code == 0 and "0 built, 2 resumed" in result.output  # cheap checks pass...
    # ... but the manifest keeps the checksum the writer recorded, so `labelgen verify` catches it.
    assert json.loads((out / "manifest.json").read_text())["shards"][0]["sha256"] == recorded != file_sha256(path)
