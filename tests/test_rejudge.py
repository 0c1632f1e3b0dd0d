"""Labels and verdicts apart: re-judging from stored metrics, label vs verdict hash, schema upgrade."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import counting_model
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from buildkit import nuscenes_build_args
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.manifests.schema import KEY, LABEL_FIELDS, VERDICT_FIELDS
from labelgen.manifests.store import FolderSchemaError, read_build

MODEL = "python:counting_model:make"
VERDICT_COLS = [*KEY, *VERDICT_FIELDS]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    return Path(generate_world(tmp_path_factory.mktemp("world"), scenes=3, samples=3, seed=3, inject=True).root)


def _build(root: Path, out: Path, *extra: str, model: str = MODEL):
    return CliRunner().invoke(cli, nuscenes_build_args(root, out, *extra, model=model))


@pytest.fixture(scope="module")
def built(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("built") / "labels"
    result = _build(world, out)
    assert result.exit_code == 0, result.output
    return out


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()
    }


def _reset_counts() -> None:
    """Zero the counters and forget models cached in this process (so a load is a real load)."""
    import labelgen.scene_task as st

    st._MODELS.clear()
    counting_model.CALLS.update(load=0, predict=0)


def _tight(tmp_path: Path) -> Path:
    cfg = tmp_path / "tight.toml"
    cfg.write_text("[filter.nuscenes]\nabs_rel_max = 0.01\ndelta1_min = 0.99\n")
    return cfg


def test_threshold_change_rejudges_from_stored_metrics_without_loading_the_model(world, built, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    cfg = _tight(tmp_path)
    before = _snapshot(out)
    verdicts_before = read_build(out, VERDICT_COLS).to_pylist()
    _reset_counts()
    result = _build(world, out, "--config", str(cfg))
    assert result.exit_code == 0, result.output
    assert "thresholds changed: re-judged 3 scenes from stored metrics, model not run" in result.output
    assert counting_model.CALLS == {"load": 0, "predict": 0}
    after = _snapshot(out)
    # No depth blob is rewritten: every label shard is untouched.
    assert {k: v for k, v in after.items() if k.startswith("shards/")} == {
        k: v for k, v in before.items() if k.startswith("shards/")
    }
    written = sum(size for path, (size, mtime) in after.items() if before.get(path) != (size, mtime))
    total = sum(size for size, _ in after.values())
    assert written <= 0.01 * total, (written, total)
    verdicts_after = read_build(out, VERDICT_COLS).to_pylist()
    assert verdicts_after != verdicts_before  # the tighter thresholds reject more
    # ... and equal those of a clean build with the same thresholds.
    clean = tmp_path / "clean"
    _reset_counts()
    assert _build(world, clean, "--config", str(cfg)).exit_code == 0
    assert counting_model.CALLS["load"] == 1 and counting_model.CALLS["predict"] > 0
    assert read_build(clean, VERDICT_COLS).to_pylist() == verdicts_after
    blobs = ["scene", "frame_index", "camera", "depth", "lidar_depth"]
    assert read_build(clean, blobs).to_pylist() == read_build(out, blobs).to_pylist()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["thresholds"]["abs_rel_max"] == 0.01
    assert manifest["verdict_sha256"] == json.loads((clean / "manifest.json").read_text())["verdict_sha256"]
    # Resuming with the same thresholds now does nothing at all.
    _reset_counts()
    result = _build(world, out, "--config", str(cfg))
    assert "0 built, 3 resumed" in result.output and counting_model.CALLS["load"] == 0


def test_refilter_needs_no_dataset_root_or_model(built, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    cfg = _tight(tmp_path)
    _reset_counts()
    result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "re-judged 3 of 3 scenes from stored metrics, model not run" in result.output
    assert counting_model.CALLS == {"load": 0, "predict": 0}
    assert "abs_rel_max = 0.01" in (out / "config.toml").read_text()
    # Back to the packaged defaults: the original verdicts again.
    result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--quiet"])
    assert result.exit_code == 0, result.output
    assert read_build(out, VERDICT_COLS).to_pylist() == read_build(built, VERDICT_COLS).to_pylist()


@pytest.mark.parametrize("section", ["[align]\ntrunc = 1.0\n", "[projection]\nsee_through_rel = 0.2\n"])
def test_alignment_or_projection_change_relabels(world, built, tmp_path, section):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    cfg = tmp_path / "c.toml"
    cfg.write_text(section)
    _reset_counts()
    result = _build(world, out, "--config", str(cfg))
    assert result.exit_code == 0, result.output
    assert "3 built, 0 resumed" in result.output
    assert counting_model.CALLS["load"] == 1


def test_moving_the_dataset_root_keeps_the_labels(world, built, tmp_path):
    moved = tmp_path / "moved-world"
    shutil.copytree(world, moved)
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    _reset_counts()
    result = _build(moved, out)
    assert result.exit_code == 0, result.output
    assert "0 built, 3 resumed" in result.output
    assert counting_model.CALLS["load"] == 0


def _to_schema_v1(out: Path) -> None:
    """Rewrite a build folder the way labelgen schema 1 stored it: verdict columns in the shards."""
    for path in sorted((out / "shards").glob("*.parquet")):
        from labelgen.manifests.store import read_scene

        table = read_scene(out, path)
        meta = json.loads(pq.ParquetFile(path).schema_arrow.metadata[b"labelgen"])
        meta.update(schema_version=1, config_sha256="0" * 64)
        meta.pop("label_sha256", None)
        meta["config"] = {**meta["config"], "filter": {}}
        table = table.replace_schema_metadata({b"labelgen": json.dumps(meta).encode()})
        pq.write_table(table, path)
    shutil.rmtree(out / "verdicts")
    shutil.rmtree(out / "records")


def test_a_previous_schema_folder_is_refused_with_the_upgrade_command_then_upgraded(built, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    _to_schema_v1(out)
    with pytest.raises(FolderSchemaError, match=r"schema version 1.*labelgen upgrade"):
        read_build(out, ["scene", "accepted"])
    result = CliRunner().invoke(cli, ["upgrade", str(out)])
    assert result.exit_code == 0, result.output
    assert "upgraded 3 scenes from schema version 1 to 2" in result.output
    assert read_build(out).to_pylist() == read_build(built).to_pylist()  # blobs, metrics and verdicts kept
    assert "already at schema version 2" in CliRunner().invoke(cli, ["upgrade", str(out)]).output
    # Re-judging works on the upgraded folder.
    result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--quiet"])
    assert result.exit_code == 0, result.output


def test_the_label_shards_hold_one_schema_and_no_verdict(built):
    for path in (built / "shards").glob("*.parquet"):
        names = pq.ParquetFile(path).schema_arrow.names
        assert tuple(names) == LABEL_FIELDS
        assert not set(VERDICT_FIELDS) & set(names)
    for path in (built / "verdicts").glob("*.parquet"):
        assert pq.ParquetFile(path).schema_arrow.names == VERDICT_COLS
    # Generic readers join the two tables on the key with no labelgen code.
    import pyarrow.dataset as ds

    shards = ds.dataset(built / "shards", format="parquet").to_table(columns=[*KEY, "abs_rel", "depth"])
    verdicts = ds.dataset(built / "verdicts", format="parquet").to_table(columns=[*KEY, "accepted"])
    joined = shards.join(verdicts, keys=list(KEY))
    assert joined.num_rows == shards.num_rows == verdicts.num_rows
    assert joined.schema.field("accepted").type == pa.bool_()


def test_an_audit_report_made_for_other_verdicts_is_flagged_stale(built, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(built, out)
    assert CliRunner().invoke(cli, ["audit", str(out)]).exit_code == 0
    from labelgen.manifests.manifest import stale_audit_note

    assert stale_audit_note(out) is None
    cfg = _tight(tmp_path)
    result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "audit report" in result.output and "stale" in result.output
    assert "stale" in (stale_audit_note(out) or "")
    assert CliRunner().invoke(cli, ["audit", str(out)]).exit_code == 0
    assert stale_audit_note(out) is None
