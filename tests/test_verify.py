"""`labelgen verify`: a good build passes; flipped bytes, truncation, missing and unknown files,
stale verdicts, key mismatches and wrong totals fail by name (schema version 2 folders)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.audit.cli import verify as verify_cmd
from labelgen.audit.verify import verify_build
from labelgen.manifests import store
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.shards import META_KEY, file_sha256, read_shard_info


@pytest.fixture(scope="module")
def build(injected_demo_build, tmp_path_factory) -> Path:
    """This module's own copy of the shared demo build (tests here may write into it)."""
    return copy_build(injected_demo_build, tmp_path_factory.mktemp("build") / "labels")


@pytest.fixture
def copy(build, tmp_path) -> Path:
    dst = tmp_path / "labels"
    shutil.copytree(build, dst)
    return dst


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _scene(out: Path) -> str:
    return _manifest(out)["shards"][0]["scenes"][0]


def _shard(out: Path) -> Path:
    return out / _manifest(out)["shards"][0]["path"]


def _verdicts(out: Path) -> Path:
    return out / _manifest(out)["verdicts"][0]["path"]


def _run(out: Path):
    return CliRunner().invoke(verify_cmd, [str(out), "--quiet"])


def _rewrite(out: Path, path: Path, table: pa.Table) -> None:
    """Overwrite a shard or verdict table (as another writer would), then its record and the
    manifest, so that sizes and checksums match the new bytes."""
    pq.write_table(table, path)
    scene = _scene(out)
    rec = store.read_record(out, scene)
    part = "shard" if path.parent.name == "shards" else "verdicts"
    st = path.stat()
    rec[part] = {**rec[part], "bytes": st.st_size, "sha256": file_sha256(path), "mtime_ns": st.st_mtime_ns}
    rec[part]["rows"] = table.num_rows
    store.write_record(out, rec)
    write_manifest(out, build_manifest(out))


def test_good_build_verifies_and_decodes_every_blob(build):
    report = verify_build(build)
    assert report.ok, report.lines()
    manifest = _manifest(build)
    assert report.shards == report.verdict_tables == len(manifest["shards"]) == len(manifest["verdicts"])
    assert report.rows == manifest["totals"]["images"]
    table = pq.read_table(_shard(build), columns=["depth", "lidar_depth"])
    n_blobs = sum(v is not None for c in ("depth", "lidar_depth") for v in table.column(c).to_pylist())
    assert report.blobs == n_blobs > 0
    result = _run(build)
    assert result.exit_code == 0, result.output
    assert "OK" in result.output and "1 shard, 1 verdict table, " in result.output


@pytest.mark.parametrize("which", ["shard", "verdicts"])
@pytest.mark.parametrize("where", [0.0, 0.37, 0.5, 0.999])
def test_flipped_byte_anywhere_is_detected_by_sha256(copy, where, which):
    path = _shard(copy) if which == "shard" else _verdicts(copy)
    data = bytearray(path.read_bytes())
    pos = min(int(where * len(data)), len(data) - 1)
    data[pos] ^= 0x01
    path.write_bytes(bytes(data))
    report = verify_build(copy)
    assert not report.ok
    rel = f"{path.parent.name}/{path.name}"
    assert any(p.path == rel and "sha256" in p.message for p in report.problems)
    result = _run(copy)
    assert result.exit_code == 1
    assert rel in result.output and "sha256" in result.output


def test_truncated_shard_fails_naming_size_and_parquet(copy):
    shard = _shard(copy)
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    report = verify_build(copy)
    msgs = [p.message for p in report.problems if shard.name in p.path]
    assert any("size is" in m and "truncated" in m for m in msgs)
    assert any("does not open as Parquet" in m for m in msgs)
    assert _run(copy).exit_code == 1


@pytest.mark.parametrize("which", ["shards", "verdicts"])
def test_missing_file_fails_naming_it(copy, which):
    path = _shard(copy) if which == "shards" else _verdicts(copy)
    path.unlink()
    report = verify_build(copy)
    assert [str(p) for p in report.problems] == [
        f"{which}/{path.name}: missing: named in the manifest but not on disk (re-run the build to resume it)"
    ]
    result = _run(copy)
    assert result.exit_code == 1 and path.name in result.output


def test_unknown_extra_shard_fails_naming_it(copy):
    shutil.copy(_shard(copy), copy / "shards" / "stray-scene.parquet")
    report = verify_build(copy)
    assert [p.path for p in report.problems] == ["shards/stray-scene.parquet"]
    assert "unknown shard" in report.problems[0].message and "second file of a scene" in report.problems[0].message
    result = _run(copy)
    assert result.exit_code == 1 and "stray-scene.parquet" in result.output


def test_foreign_and_broken_parquet_files_are_findings_not_crashes(copy):
    pq.write_table(pa.table({"x": [1, 2, 3]}), copy / "verdicts" / "foreign.parquet")
    (copy / "shards" / "broken.parquet").write_bytes(b"PAR1 not really")
    problems = {p.path: p.message for p in verify_build(copy).problems}
    assert set(problems) == {"verdicts/foreign.parquet", "shards/broken.parquet"}
    assert "unknown verdict table" in problems["verdicts/foreign.parquet"]
    assert "foreign Parquet file" in problems["verdicts/foreign.parquet"]
    assert "not a readable Parquet file" in problems["shards/broken.parquet"]
    assert _run(copy).exit_code == 1


def test_every_problem_is_reported_not_just_the_first(copy):
    shard = _shard(copy)
    shutil.copy(shard, copy / "shards" / "stray-scene.parquet")
    shard.unlink()
    paths = {p.path for p in verify_build(copy).problems}
    assert paths == {f"shards/{shard.name}", "shards/stray-scene.parquet"}


def test_undecodable_depth_blob_is_detected_even_with_a_matching_checksum(copy):
    shard = _shard(copy)
    pf = pq.ParquetFile(shard)
    table = pf.read()
    depth = table.column("depth").to_pylist()
    k = next(i for i, b in enumerate(depth) if b is not None)
    depth[k] = b"\x89PNG not really"
    table = table.set_column(table.schema.get_field_index("depth"), "depth", pa.array(depth, pa.binary()))
    _rewrite(copy, shard, table.replace_schema_metadata(pf.schema_arrow.metadata))  # checksums match
    report = verify_build(copy)
    assert len(report.problems) == 1, report.lines()
    assert report.problems[0].path == f"shards/{shard.name}"
    assert f"depth blob of row {k}" in report.problems[0].message and "does not decode" in report.problems[0].message
    assert ": FAILED (1 problem): " in report.lines()[-1], report.lines()[-1]


def test_wrong_schema_version_and_row_count_are_problems(copy):
    shard = _shard(copy)
    pf = pq.ParquetFile(shard)
    meta = json.loads(pf.schema_arrow.metadata[META_KEY])
    meta["schema_version"] = 99
    table = pf.read().replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    _rewrite(copy, shard, table.slice(0, table.num_rows - 1))
    manifest = build_manifest(copy)
    manifest["shards"][0]["rows"] += 1  # the manifest remembers one row more than the file has
    write_manifest(copy, manifest)
    msgs = [p.message for p in verify_build(copy).problems]
    assert any("schema version 99" in m and "upgrade labelgen" in m for m in msgs)
    assert any("rows, the manifest recorded" in m for m in msgs)
    assert any("no verdict for 0 rows" not in m and "verdicts of rows the shard does not hold" in m for m in msgs)


def test_a_schema_1_folder_is_one_problem_naming_labelgen_upgrade(copy):
    manifest = _manifest(copy)
    manifest["schema_version"] = 1
    (copy / "manifest.json").write_text(json.dumps(manifest))
    report = verify_build(copy)
    assert [p.path for p in report.problems] == ["manifest.json"]
    assert f"`labelgen upgrade {copy}`" in report.problems[0].message
    assert _run(copy).exit_code == 1


def test_verdict_columns_inside_a_shard_are_named(copy):
    shard = _shard(copy)
    joined = store.read_scene(copy, shard)
    _rewrite(copy, shard, joined.replace_schema_metadata(pq.ParquetFile(shard).schema_arrow.metadata))
    msgs = [p.message for p in verify_build(copy).problems if p.path == f"shards/{shard.name}"]
    assert any("verdict column(s) accepted, reasons, patterns" in m and "schema version 1" in m for m in msgs)


def test_stale_verdicts_of_other_thresholds_are_named(copy):
    """A second scene judged with another verdict hash than the manifest's (the first scene's)."""
    scene = _scene(copy)
    rows = store.read_scene(copy, _shard(copy)).to_pylist()
    label_meta = read_shard_info(_shard(copy)).meta
    verdict_meta = {**read_shard_info(_verdicts(copy)).meta, "verdict_sha256": "f" * 64}
    other = "zz-" + scene  # sorts after the first scene, whose record heads the manifest
    store.write_scene(copy, other, [{**r, "scene": other} for r in rows], label_meta, verdict_meta)
    write_manifest(copy, build_manifest(copy))
    report = verify_build(copy)
    assert [p.path for p in report.problems] == [f"verdicts/{other}.parquet"], report.lines()
    assert "stale verdicts" in report.problems[0].message and "--refilter" in report.problems[0].message


def test_verdict_keys_must_equal_the_shard_keys(copy):
    vpath = _verdicts(copy)
    table = pq.read_table(vpath)
    rows = table.to_pylist()
    rows[0]["camera"] = "CAM_NOWHERE"
    store.write_verdicts(vpath, rows, read_shard_info(vpath).meta)
    _rewrite(copy, vpath, pq.read_table(vpath))
    problems = [p for p in verify_build(copy).problems if p.path == f"verdicts/{vpath.name}"]
    assert len(problems) == 1, problems
    msg = problems[0].message
    assert "stale verdicts" in msg and "no verdict for 1 rows" in msg and "CAM_NOWHERE" in msg


def test_manifest_totals_must_equal_the_sums_over_the_verdict_tables(copy):
    manifest = _manifest(copy)
    manifest["totals"]["accepted"] += 1
    manifest["rules"] = {**manifest["rules"], "low_overlap": manifest["rules"].get("low_overlap", 0) + 5}
    (copy / "manifest.json").write_text(json.dumps(manifest))
    msgs = [str(p) for p in verify_build(copy).problems]
    assert len(msgs) == 2, msgs
    assert any(m.startswith("manifest.json: totals.accepted is") for m in msgs)
    assert any(m.startswith("manifest.json: rules") and "sums over the verdict tables" in m for m in msgs)


def test_record_and_manifest_must_agree(copy):
    scene = _scene(copy)
    rec = store.read_record(copy, scene)
    rec["shard"]["sha256"] = "0" * 64
    store.write_record(copy, rec)  # the manifest was not rewritten from the records
    msgs = [str(p) for p in verify_build(copy).problems]
    assert len(msgs) == 1 and "differs from its record's" in msgs[0], msgs
    store.record_path(copy, scene).unlink()
    msgs = [str(p) for p in verify_build(copy).problems]
    assert any(m.startswith(f"records/{scene}.json: missing") for m in msgs), msgs


def test_a_scene_in_two_shards_is_a_problem(copy):
    shard = _shard(copy)
    dup = copy / "shards" / "dup.parquet"
    shutil.copy(shard, dup)
    manifest = _manifest(copy)
    manifest["shards"].append({**manifest["shards"][0], "path": "shards/dup.parquet"})
    (copy / "manifest.json").write_text(json.dumps(manifest))
    msgs = [str(p) for p in verify_build(copy).problems]
    assert any(m.startswith("shards/dup.parquet:") and "a scene in two shards" in m for m in msgs), msgs


def test_missing_manifest_is_a_problem_not_a_crash(tmp_path):
    report = verify_build(tmp_path)
    assert not report.ok and report.problems[0].path == "manifest.json"


def test_manifest_paths_outside_the_build_folders_are_refused(copy):
    manifest = _manifest(copy)
    manifest["shards"].append({"path": "../../etc/passwd", "scenes": ["x"], "rows": 1, "bytes": 1, "sha256": "0"})
    manifest["verdicts"].append({"path": "shards/" + _shard(copy).name, "scene": "x", "rows": 1})
    (copy / "manifest.json").write_text(json.dumps(manifest))
    problems = verify_build(copy).problems
    assert any(p.path == "../../etc/passwd" and "refusing" in p.message for p in problems)
    assert any(p.path.startswith("shards/") and "OUT/verdicts; refusing" in p.message for p in problems)


# --- everything the manifest claims, against the files --------------------------------------------


def _edit_manifest(out: Path, edit) -> None:
    manifest = _manifest(out)
    edit(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))


def test_an_edited_pattern_count_is_a_problem(copy):
    _edit_manifest(copy, lambda m: m["patterns"].update(a=m["patterns"].get("a", 0) + 1))
    msgs = [str(p) for p in verify_build(copy).problems]
    assert len(msgs) == 1 and msgs[0].startswith("manifest.json: patterns"), msgs
    assert "differ from the sums over the verdict tables" in msgs[0]


def test_edited_thresholds_are_a_problem_naming_the_threshold(copy):
    key = sorted(_manifest(copy)["thresholds"])[0]
    _edit_manifest(copy, lambda m: m["thresholds"].update({key: m["thresholds"][key] + 1}))
    msgs = [str(p) for p in verify_build(copy).problems]
    assert len(msgs) == 1, msgs
    assert msgs[0].startswith(f"manifest.json: thresholds {key} ") and "(judged: " in msgs[0]
    assert f"verdicts/{_verdicts(copy).name}" in msgs[0] and "`labelgen manifest" in msgs[0]


def test_thresholds_of_a_verdict_table_must_equal_its_record(copy):
    rec = store.read_record(copy, _scene(copy))
    rec["verdicts"]["thresholds"] = {**rec["verdicts"]["thresholds"], "abs_rel_max": 9.0}
    store.write_record(copy, rec)
    msgs = [str(p) for p in verify_build(copy).problems]
    assert any(m.startswith(f"verdicts/{_verdicts(copy).name}: judged with thresholds") for m in msgs), msgs


@pytest.mark.parametrize("version", [99, "2", None])
def test_an_edited_schema_version_is_one_problem(copy, version):
    _edit_manifest(copy, lambda m: m.update(schema_version=version))
    report = verify_build(copy)
    assert [p.path for p in report.problems] == ["manifest.json"], report.lines()
    assert f"schema version {version!r}" in report.problems[0].message
    assert _run(copy).exit_code == 1


@pytest.mark.parametrize("key", ["label_sha256", "verdict_sha256"])
def test_an_edited_label_or_verdict_hash_is_a_problem(copy, key):
    _edit_manifest(copy, lambda m: m.update({key: "0" * 64}))
    msgs = [str(p) for p in verify_build(copy).problems]
    assert any(m.startswith(f"manifest.json: {key} 000000000000... is the") for m in msgs), msgs


def test_edited_verdict_entry_counts_are_a_problem(copy):
    def edit(m):
        m["verdicts"][0]["accepted"] -= 1
        m["verdicts"][0]["rejected"] += 1

    _edit_manifest(copy, edit)
    msgs = [str(p) for p in verify_build(copy).problems]
    assert any("manifest accepted" in m and "differs from its record's" in m for m in msgs), msgs


def test_a_corrupt_data_page_under_an_intact_footer_is_named_not_a_traceback(copy):
    """The page header of a column chunk is garbage; sizes and sha256 are re-recorded so only
    reading the pages can tell. verify names the file; the reader refuses it in one line."""
    from labelgen.reader import IntegrityError, LabelSet

    shard = _shard(copy)
    md = pq.ParquetFile(shard).metadata
    chunk = md.row_group(0).column(md.schema.to_arrow_schema().get_field_index("abs_rel"))
    data = bytearray(shard.read_bytes())
    data[chunk.data_page_offset : chunk.data_page_offset + 6] = b"\xff" * 6
    shard.write_bytes(bytes(data))
    assert pq.ParquetFile(shard).metadata.num_rows > 0  # the footer still reads
    rec = store.read_record(copy, _scene(copy))
    st = shard.stat()
    rec["shard"] = {**rec["shard"], "sha256": file_sha256(shard), "mtime_ns": st.st_mtime_ns}
    store.write_record(copy, rec)
    write_manifest(copy, build_manifest(copy))
    report = verify_build(copy)
    assert [p.path for p in report.problems] == [f"shards/{shard.name}"], report.lines()
    assert report.problems[0].message.startswith("data pages do not read (OSError: ")
    assert "\n" not in report.problems[0].message
    result = _run(copy)
    assert result.exit_code == 1 and shard.name in result.output and "Traceback" not in result.output
    labels = LabelSet(copy)  # the footer is intact: the cheap open passes...
    with pytest.raises(IntegrityError, match=rf"{shard}: data pages do not read") as exc:
        list(labels.rows())  # ... reading the pages does not
    assert "\n" not in str(exc.value)
    with pytest.raises(IntegrityError, match="data pages do not read"):
        LabelSet(copy, verify=True)  # verify=True reads every page


def test_a_foreign_parquet_file_in_shards_is_a_problem(copy):
    pq.write_table(pa.table({"x": [1.0]}), copy / "shards" / "foreign.parquet")
    report = verify_build(copy)
    assert [p.path for p in report.problems] == ["shards/foreign.parquet"]
    assert "unknown shard" in report.problems[0].message and "foreign Parquet file" in report.problems[0].message


def test_rows_with_non_finite_geometry_are_a_problem(copy):
    shard = _shard(copy)
    pf = pq.ParquetFile(shard)
    table = pf.read()
    poses = table.column("T_world_ego").to_pylist()
    poses[2] = [float("nan")] * 16
    col = table.schema.get_field_index("T_world_ego")
    table = table.set_column(col, "T_world_ego", pa.array(poses, table.schema.field(col).type))
    _rewrite(copy, shard, table.replace_schema_metadata(pf.schema_arrow.metadata))
    report = verify_build(copy)
    assert len(report.problems) == 1, report.lines()
    assert "1 rows have non-finite or impossible geometry" in report.problems[0].message
    assert "row 2 " in report.problems[0].message
