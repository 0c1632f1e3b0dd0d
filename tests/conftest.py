"""Shared fixtures: one small injected synthetic build for the audit/verify/inspect tests."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner


@pytest.fixture(scope="session", autouse=True)
def _private_cache_dir(tmp_path_factory):
    """Adapters' on-disk caches (e.g. the OpenScene scene index) go to a temporary folder."""
    old = os.environ.get("LABELGEN_CACHE_DIR")
    os.environ["LABELGEN_CACHE_DIR"] = str(tmp_path_factory.mktemp("labelgen-cache"))
    yield
    if old is None:
        os.environ.pop("LABELGEN_CACHE_DIR", None)
    else:
        os.environ["LABELGEN_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def injected_demo_build(tmp_path_factory) -> Path:
    """A 1-scene x 3-sample injected synthetic world labelled with the sim model (do not modify:
    use :func:`demo_build_copy`)."""
    from labelgen.cli import cli
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("demo")
    root = generate_world(base, scenes=1, samples=3, seed=0, inject=True).root
    out = base / "labels"
    args = ["build", "--dataset", "nuscenes", "--root", str(root), "--dataset-version", "v1.0-mini", "--model", "sim"]
    result = CliRunner().invoke(cli, [*args, "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def copy_build(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def build_with_tiny_model(tmp_path: Path, dataset: str, root: Path, *extra: str) -> tuple[Path, dict[str, list[dict]]]:
    """`labelgen build` of ``root`` with a tiny ONNX depth model; asserts success and returns
    ``(OUT, {shard file name: rows})`` for the adapters' end-to-end tests."""
    import pyarrow.parquet as pq
    from tiny_models import make_onnx_depth_model

    from labelgen.cli import cli

    model = make_onnx_depth_model(tmp_path / "tiny.onnx")
    out = tmp_path / "out"
    args = ["build", "--dataset", dataset, "--root", str(root), "--model", str(model), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(cli, [*args, *extra])
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert (out / "manifest.json").is_file()
    return out, {p.name: pq.read_table(p).to_pylist() for p in sorted((out / "shards").glob("*.parquet"))}
