"""Shard writing, depth codec, manifest rebuild."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from labelgen.manifests.codec import CodecError, decode_depth_png16, encode_depth_png16
from labelgen.manifests.manifest import build_manifest
from labelgen.manifests.records import ImageGeometry, ImageIdentity, ImageRecord, SchemaError
from labelgen.manifests.schema import LABEL_FIELDS, SCHEMA_VERSION
from labelgen.manifests.shards import clean_stale_temporaries, file_sha256, read_shard_info, shard_path, write_shard
from labelgen.manifests.store import write_failure, write_scene


@pytest.mark.parametrize("sparse", [False, True])
def test_png16_round_trip_keeps_depth_to_the_quantum(sparse):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 200.0, size=(37, 53)).astype(np.float32)
    depth[::5, ::7] = 0
    back = decode_depth_png16(encode_depth_png16(depth, sparse=sparse))
    assert back.dtype == np.float32 and back.shape == depth.shape
    assert np.all((back == 0) == (depth == 0))
    assert np.max(np.abs(back - depth)) <= 0.5 / 256 + 1e-6


def test_png16_drops_unrepresentable_depth_instead_of_clipping():
    depth = np.array([[10.0, 300.0, np.nan, -1.0]], dtype=np.float32)
    back = decode_depth_png16(encode_depth_png16(depth))
    assert back[0, 0] == pytest.approx(10.0)
    assert list(back[0, 1:]) == [0.0, 0.0, 0.0]


def test_png16_decode_rejects_garbage():
    with pytest.raises(CodecError):
        decode_depth_png16(b"not a png")


def _row(i: int, accepted=True, error=None, scene="sc"):
    """A full row: the label fields of a typed record plus its verdict fields."""
    rec = ImageRecord(
        identity=ImageIdentity("d", "s", scene, i, i, "C", f"img{i}.jpg"),
        geometry=ImageGeometry(4, 3, np.eye(3), np.eye(4), np.eye(4)),
        error=error,
    )
    return {
        **rec.label_row(),
        "accepted": accepted,
        "reasons": [] if accepted else ["low_overlap"],
        "patterns": [] if accepted else ["a"],
    }


def _label(row):
    return {k: v for k, v in row.items() if k in LABEL_FIELDS}


def test_shard_is_written_atomically_with_metadata_row_groups_and_its_hash(tmp_path):
    path = shard_path(tmp_path, "scene_01")
    written = write_shard(
        path, iter([_label(_row(i)) for i in range(10)]), {"scene": "scene_01", "label_sha256": "h"}, row_group_rows=4
    )
    assert written.rows == 10
    assert written.sha256 == file_sha256(path) and written.bytes == path.stat().st_size
    assert written.mtime_ns == path.stat().st_mtime_ns
    pf = pq.ParquetFile(path)
    assert pf.metadata.num_row_groups == 3
    assert tuple(pf.schema_arrow.names) == LABEL_FIELDS
    info = read_shard_info(path)
    assert info.rows == 10 and info.meta["label_sha256"] == "h" and info.meta["schema_version"] == SCHEMA_VERSION
    assert not list(path.parent.glob(".*tmp*"))


def test_shard_names_are_one_to_one_with_scene_ids(tmp_path):
    ids = ["scene:1", "scene/1", "scene_1", "scene 1", ".hidden", "a" * 40]
    names = [shard_path(tmp_path, s).name for s in ids]
    assert len(set(names)) == len(ids)
    assert shard_path(tmp_path, "scene_1").name == "scene_1.parquet"  # safe ids keep their name
    assert all(not n.startswith(".") for n in names)


def test_the_writer_refuses_a_row_with_an_unknown_or_a_missing_field(tmp_path):
    path = shard_path(tmp_path, "s")
    bad = _label(_row(0))
    bad["abs_rell"] = 0.1  # misspelt
    with pytest.raises(SchemaError, match="unknown field.*abs_rell"):
        write_shard(path, [bad], {"scene": "s"})
    missing = _label(_row(0))
    del missing["sharpness"]
    with pytest.raises(SchemaError, match="missing field.*sharpness"):
        write_shard(path, [missing], {"scene": "s"})
    with pytest.raises(SchemaError, match="unknown field.*accepted"):
        write_shard(path, [{**_label(_row(0)), "accepted": True}], {"scene": "s"})
    assert not path.exists() and not list(path.parent.glob(".*"))


def test_failed_write_leaves_no_shard_and_no_temporary(tmp_path):
    path = shard_path(tmp_path, "s")

    def rows():
        yield _label(_row(0))
        raise RuntimeError("adapter broke")

    with pytest.raises(RuntimeError):
        write_shard(path, rows(), {"scene": "s"}, row_group_rows=1)
    assert not path.exists()
    assert not list(path.parent.glob(".*"))


def test_temporaries_are_removed_only_when_ours_dead_or_stale(tmp_path):
    import os
    import time

    from labelgen.manifests.shards import temp_name

    d = tmp_path / "shards"
    d.mkdir()
    mine = temp_name(d / "a.parquet")
    mine.write_bytes(b"partial")
    other_host = d / ".b.parquet.tmp-otherhost-123-0123abcd"
    other_host.write_bytes(b"partial")
    old = d / ".c.parquet.tmp-otherhost-456-0123abcd"
    old.write_bytes(b"partial")
    past = time.time() - 2 * 24 * 3600
    os.utime(old, (past, past))
    (d / "b.parquet").write_bytes(b"x")
    assert clean_stale_temporaries(d) == 2
    assert other_host.exists() and not mine.exists() and not old.exists()
    assert (d / "b.parquet").exists()
    assert clean_stale_temporaries(d, all_writers=True) == 1


def test_manifest_is_written_from_the_records_not_by_rehashing(tmp_path):
    write_scene(tmp_path, "a", [_row(0), _row(1, accepted=False)], {"dataset": "d", "label_sha256": "h"}, {})
    write_scene(
        tmp_path,
        "b",
        [_row(0, error="x.jpg: corrupt", accepted=False, scene="b")],
        {"dataset": "d", "label_sha256": "h"},
        {},
    )
    m = build_manifest(tmp_path)
    assert m["totals"] == {"scenes": 2, "images": 3, "accepted": 1, "rejected": 1, "errors": 1, "failed_scenes": 0}
    assert m["patterns"] == {"a": 1} and m["rules"] == {"low_overlap": 1}
    assert m["dataset"] == "d" and m["label_sha256"] == "h"
    entry = m["shards"][0]
    assert entry["path"] == "shards/a.parquet" and entry["rows"] == 2 and entry["scenes"] == ["a"]
    assert entry["sha256"] == file_sha256(tmp_path / "shards" / "a.parquet")
    assert entry["bytes"] == (tmp_path / "shards" / "a.parquet").stat().st_size
    # A byte flipped on disk after the write never becomes "valid" by rebuilding the manifest.
    path = tmp_path / "shards" / "a.parquet"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert build_manifest(tmp_path)["shards"][0]["sha256"] == entry["sha256"] != file_sha256(path)


def test_manifest_warns_when_shards_come_from_different_label_configs(tmp_path):
    write_scene(tmp_path, "a", [_row(0, scene="a")], {"label_sha256": "h1"}, {})
    write_scene(tmp_path, "b", [_row(0, scene="b")], {"label_sha256": "h2"}, {})
    m = build_manifest(tmp_path)
    assert "2 different label configs" in m["warnings"][0]
    write_scene(tmp_path, "b", [_row(0, scene="b")], {"label_sha256": "h1"}, {})
    assert "warnings" not in build_manifest(tmp_path)


def test_failed_scenes_are_recorded_durably_and_reach_the_manifest(tmp_path):
    write_scene(tmp_path, "a", [_row(0, scene="a")], {"label_sha256": "h"}, {})
    write_failure(tmp_path, "b", "DatasetError: x.json missing", "h")
    m = build_manifest(tmp_path)
    assert m["totals"]["failed_scenes"] == 1 and m["failed_scenes"] == [
        {"scene": "b", "error": "DatasetError: x.json missing"}
    ]
