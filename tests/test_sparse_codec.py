"""The sparse-u16 codec of lidar_depth: exact at the quantum (the same values PNG-16 stores), a
header that names the image, refusals of damaged blobs, the pipeline and the shard metadata using
it, and the reader's dense and sparse forms (old PNG-16 LiDAR blobs still decode)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from labelgen.config import Config, ConfigError, config_from_dict
from labelgen.geometry import SparseDepth
from labelgen.manifests import codec as C
from labelgen.manifests.shards import META_KEY
from labelgen.manifests.sparse_codec import (
    SPARSE_CODEC,
    SPARSE_HEADER_BYTES,
    decode_sparse,
    decode_sparse_dense,
    encode_sparse,
    encode_sparse_dense,
    is_sparse_blob,
    sparse_header,
)

NUSCENES = Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "nuscenes"


def random_lidar(seed: int, h: int = 90, w: int = 160) -> np.ndarray:
    rng = np.random.default_rng(seed)
    density = rng.choice([0.0, 0.003, 0.05, 0.5, 1.0])
    d = np.where(rng.random((h, w)) < density, rng.uniform(0.5, 120.0, (h, w)), 0.0).astype(np.float32)
    # values png16 cannot represent: dropped by both codecs
    d[rng.random((h, w)) < 0.01] = 1e-4
    d[rng.random((h, w)) < 0.01] = 300.0
    return d


def png_roundtrip(d: np.ndarray) -> np.ndarray:
    return C.decode_depth_png16(C.encode_depth_png16(d, sparse=True))


@pytest.mark.parametrize("seed", range(12))
def test_roundtrip_is_exact_at_the_quantum_and_equals_png16(seed):
    d = random_lidar(seed)
    sparse = SparseDepth.from_dense(d)
    blob = encode_sparse(sparse)
    got = decode_sparse(blob)
    ref = png_roundtrip(d)  # what the PNG-16 codec stores
    np.testing.assert_array_equal(got.to_dense(), ref)
    np.testing.assert_array_equal(decode_sparse_dense(blob), ref)
    np.testing.assert_array_equal(C.decode_depth(blob), ref)  # the dispatch by magic bytes
    np.testing.assert_array_equal(C.decode_depth(blob, SPARSE_CODEC), ref)
    # exact at the quantum: every kept value is round(d * 256) / 256 of the float32 input
    keep = (np.rint(d * 256) >= 1) & (np.rint(d * 256) <= 65535)
    np.testing.assert_array_equal(got.lin, np.flatnonzero(keep))
    np.testing.assert_array_equal(got.depth, (np.rint(d[keep] * np.float32(256)) / np.float32(256)).astype(np.float32))
    assert np.abs(got.depth - d[keep]).max(initial=0) <= 0.5 / 256
    assert (got.width, got.height) == (160, 90) and sparse_header(blob) == (160, 90, int(keep.sum()))
    assert encode_sparse_dense(d) == blob  # the dense entry point gives the same bytes
    assert C.encode_depth(d, SPARSE_CODEC) == blob


def test_rows_and_cols_of_the_sparse_form():
    d = np.zeros((4, 5), np.float32)
    d[0, 0], d[1, 4], d[3, 2] = 1.0, 2.5, 100.0
    got = decode_sparse(encode_sparse_dense(d))
    assert got.rows.tolist() == [0, 1, 3] and got.cols.tolist() == [0, 4, 2]
    assert got.depth.tolist() == [1.0, 2.5, 100.0]


def test_empty_image_and_header():
    blob = encode_sparse(SparseDepth(np.zeros(0, np.int64), np.zeros(0, np.float32), 1600, 900))
    assert len(blob) == SPARSE_HEADER_BYTES and is_sparse_blob(blob) and sparse_header(blob) == (1600, 900, 0)
    assert decode_sparse_dense(blob).shape == (900, 1600) and not decode_sparse_dense(blob).any()
    assert C.sniff_codec(blob) == SPARSE_CODEC
    assert C.canonical_codec(SPARSE_CODEC) == SPARSE_CODEC and C.max_error(SPARSE_CODEC) == (0.5 / 256, np.inf)


def test_damaged_blobs_are_codec_errors_never_wrong_images():
    blob = encode_sparse_dense(random_lidar(3))
    bad = [
        blob[:10],  # shorter than the header
        blob[:-5],  # truncated payload
        blob[:SPARSE_HEADER_BYTES] + bytes(len(blob) - SPARSE_HEADER_BYTES),  # zeroed payload
        blob[:8] + (0).to_bytes(4, "little") + blob[12:],  # width 0
        blob[:16] + (10**9).to_bytes(4, "little") + blob[20:],  # count beyond the image
        blob[:20] + b"\x07" + blob[21:],  # unknown compression
    ]
    for b in bad:
        with pytest.raises(C.CodecError):
            decode_sparse(b)
    with pytest.raises(C.CodecError, match="its shard says png16"):
        C.decode_depth(blob, "png16")
    with pytest.raises(C.CodecError):
        encode_sparse(SparseDepth(np.array([3, 1]), np.array([1.0, 2.0], np.float32), 4, 4))  # unsorted
    with pytest.raises(C.CodecError):
        encode_sparse(SparseDepth(np.array([16]), np.array([1.0], np.float32), 4, 4))  # outside the image


def test_lidar_codec_config():
    assert Config().output.lidar_codec == SPARSE_CODEC
    assert config_from_dict({"output": {"lidar_codec": "png16"}}).output.lidar_codec == "png16"
    with pytest.raises(ConfigError, match="lidar_codec"):
        config_from_dict({"output": {"lidar_codec": "jpegls"}})
    with pytest.raises(ConfigError, match="depth_codec"):
        config_from_dict({"output": {"depth_codec": SPARSE_CODEC}})  # not a dense codec


def test_real_nuscenes_lidar_is_smaller_and_exact():
    if not (NUSCENES / "v1.0-mini").is_dir():
        pytest.skip(f"real nuScenes sample not found at {NUSCENES.resolve()}")
    from labelgen.adapters.nuscenes import NuScenesAdapter
    from labelgen.pipeline import project_lidar

    adapter = NuScenesAdapter(NUSCENES.resolve())
    frame = next(adapter.frames(adapter.scenes()[0].id))
    points = np.asarray(frame.load_points(), np.float64)
    sparse_bytes = png_bytes = 0
    for cam in frame.cameras:
        lidar = project_lidar(points, cam, Config().projection.params())
        blob = encode_sparse(lidar)
        png = C.encode_depth_png16(lidar.to_dense(), sparse=True)
        np.testing.assert_array_equal(decode_sparse_dense(blob), C.decode_depth_png16(png))
        sparse_bytes += len(blob)
        png_bytes += len(png)
    assert sparse_bytes < 0.7 * png_bytes


# --- builds ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    return generate_world(tmp_path_factory.mktemp("sparse-codec"), scenes=1, samples=2, seed=1).root


def _build(world: Path, out: Path, config: str = "") -> Path:
    from labelgen.cli import cli

    args = ["build", "--dataset", "nuscenes", "--root", str(world), "--dataset-version", "v1.0-mini", "--model", "sim"]
    if config:
        (out.parent / f"{out.name}.toml").write_text(config)
        args += ["--config", str(out.parent / f"{out.name}.toml")]
    result = CliRunner().invoke(cli, [*args, "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


def _meta(out: Path) -> dict:
    path = sorted((out / "shards").glob("*.parquet"))[0]
    return json.loads(pq.read_schema(path).metadata[META_KEY])


def test_build_stores_lidar_sparse_and_the_reader_gives_both_forms(world, tmp_path):
    from labelgen.reader import LabelSet

    out = _build(world, tmp_path / "sparse")
    ref = _build(world, tmp_path / "png", '[output]\nlidar_codec = "png16"\n')
    assert _meta(out)["codecs"] == {"depth": "png16", "lidar_depth": SPARSE_CODEC}
    assert _meta(ref)["codecs"] == {"depth": "png16", "lidar_depth": "png16"}
    labels, old = LabelSet(out, verify=True), LabelSet(ref, verify=True)
    rows, ref_rows = list(labels.rows()), list(old.rows())
    assert len(rows) == len(ref_rows) == 12
    sparse_total = png_total = 0
    for row, ref_row in zip(rows, ref_rows):
        assert is_sparse_blob(row["lidar_depth"]) and ref_row["lidar_depth"].startswith(b"\x89PNG")
        dense = labels.decode_lidar(row)
        np.testing.assert_array_equal(dense, old.decode_lidar(ref_row))  # same values as the PNG-16 build
        px = labels.decode_lidar(row, sparse=True)
        assert isinstance(px, SparseDepth) and (px.height, px.width) == dense.shape
        np.testing.assert_array_equal(dense[px.rows, px.cols], px.depth)
        assert np.count_nonzero(dense) == len(px)
        old_px = old.decode_lidar(ref_row, sparse=True)  # a PNG-16 blob, sniffed
        np.testing.assert_array_equal(old_px.lin, px.lin)
        np.testing.assert_array_equal(old_px.depth, px.depth)
        # every other column is the same as with the PNG-16 LiDAR (the codec changes bytes only)
        for k in ("depth", "scale", "shift", "abs_rel", "lidar_points"):
            assert row[k] == ref_row[k], k
        sparse_total += len(row["lidar_depth"])
        png_total += len(ref_row["lidar_depth"])
    assert sparse_total < png_total


def test_old_shard_without_codecs_metadata_still_decodes(world, tmp_path):
    """A shard written before codecs were recorded holds PNG-16 LiDAR: sniffed by its magic."""
    from labelgen.audit.verify import verify_build
    from labelgen.reader import LabelSet

    out = _build(world, tmp_path / "old", '[output]\nlidar_codec = "png16"\n')
    labels = LabelSet(out)
    row = next(iter(labels.rows()))
    meta = labels.shard_meta(row["scene"])
    meta.pop("codecs", None)  # what an old reader would find
    assert labels._codec_of(row, "lidar_depth") is None  # so the reader sniffs the blob
    assert labels.decode_lidar(row).shape == (row["height"], row["width"])
    assert len(labels.decode_lidar(row, sparse=True)) == row["lidar_points"]
    assert verify_build(out).ok
