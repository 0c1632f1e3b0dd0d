"""Depth codecs (labelgen.manifests.codec): round trips within the documented bounds, decoding of
PNG-16 blobs and shards written before codecs were selectable, builds with ``output.depth_codec``,
and ``labelgen upgrade OUT --depth-codec X`` (no model).

Codecs that need imagecodecs skip when it is not installed (``pip install 'labelgen[codecs]'``).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.config import Config, ConfigError, config_from_dict, label_hash
from labelgen.manifests import codec as C
from labelgen.manifests.codec import (
    CODEC_IDS,
    CODECS,
    CodecError,
    CodecUnavailableError,
    decode_depth,
    encode_depth,
    max_error,
    quantise_depth256,
    sniff_codec,
)
from labelgen.text import plural

NUSCENES = Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "nuscenes"
LOSSLESS = ("png16", "jpegls", "jpegxl")  # the same uint16 round(d * 256)


def needs(codec: str):
    return pytest.mark.skipif(not C.codec_available(codec), reason=f"{codec} needs imagecodecs (labelgen[codecs])")


ALL = [pytest.param(c, marks=needs(c)) for c in CODECS]
OTHER = [pytest.param(c, marks=needs(c)) for c in CODECS if c != "png16"]


# --- label sets -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("codec-world")
    return Path(generate_world(base, scenes=1, samples=2, seed=3, inject=False, width=160, height=96).root)


@pytest.fixture(scope="module")
def synthetic_labels(world) -> list[np.ndarray]:
    """The synthetic truth depth of every image (sky = 0), and an aligned-looking noisy copy."""
    maps = []
    for path in sorted((world / "truth").glob("*.npz"))[:6]:
        d = np.load(path)["depth"].astype(np.float32)
        maps.append(d)
        noise = 1 + 0.01 * np.random.default_rng(len(maps)).standard_normal(d.shape).astype(np.float32)
        maps.append(np.where(d > 0, d * noise, 0).astype(np.float32))
    assert maps
    return maps


@pytest.fixture(scope="module")
def real_labels() -> list[np.ndarray]:
    """The real nuScenes sample's LiDAR of one camera and a dense label aligned to it (depth from
    brightness, as a model would give), as the pipeline makes them."""
    if not (NUSCENES / "v1.0-mini").is_dir():
        pytest.skip(f"real nuScenes sample not found at {NUSCENES.resolve()}")
    from labelgen.adapters.nuscenes import NuScenesAdapter
    from labelgen.pipeline import PendingImage, _prepare, align_depth

    adapter = NuScenesAdapter(NUSCENES.resolve())
    scene = adapter.scenes()[0]
    frame = next(adapter.frames(scene.id))
    points = np.asarray(frame.load_points(), np.float64)
    pend = _prepare(scene, frame, frame.cameras[0], points, None, Config())
    assert isinstance(pend, PendingImage)
    grey = pend.image.astype(np.float32).mean(-1)
    depth, mask = (3.0 + grey / 16.0).astype(np.float32), grey > 10
    res, _ = align_depth(depth, mask, pend.lidar, Config())
    aligned = np.where(mask, res.scale * depth + res.shift, 0).astype(np.float32)
    return [pend.lidar.to_dense(), np.maximum(aligned, 0)]


def edge_cases() -> np.ndarray:
    d = np.random.default_rng(0).uniform(0.5, 250.0, size=(37, 53)).astype(np.float32)
    d[::5, ::7] = 0
    d[0, :8] = [np.nan, -1.0, 300.0, np.inf, 1e-4, 0.0015, 0.002, 255.99]  # dropped x 6, kept x 2
    return d


# --- round trips ------------------------------------------------------------------------------------
def check_round_trip(d: np.ndarray, codec: str, sparse: bool = False) -> np.ndarray:
    blob = encode_depth(d, codec, sparse=sparse)
    assert sniff_codec(blob) == codec
    back = decode_depth(blob)
    assert back.dtype == np.float32 and back.shape == d.shape
    np.testing.assert_array_equal(decode_depth(blob, codec), back)
    np.testing.assert_array_equal(decode_depth(blob, CODEC_IDS[codec]), back)
    q = quantise_depth256(d)
    keep = q > 0
    np.testing.assert_array_equal(back > 0, keep)  # every codec stores exactly the pixels png16 keeps
    if codec in LOSSLESS:  # exact: the quantised values themselves
        np.testing.assert_array_equal(back, q.astype(np.float32) / 256)
    abs_bound, rel_bound = max_error(codec)
    ref = np.asarray(d, np.float64)[keep]
    err = np.abs(back[keep].astype(np.float64) - ref)
    assert np.all((err <= abs_bound + 1e-6) | (err <= rel_bound * ref)), (codec, err.max())
    return back


@pytest.mark.parametrize("codec", ALL)
def test_round_trip_on_edge_cases_within_the_documented_bound(codec):
    d = edge_cases()
    back = check_round_trip(d, codec)
    assert list(back[0, :6]) == [0.0] * 6 and back[0, 6] > 0 and back[0, 7] > 255
    check_round_trip(d, codec, sparse=True)
    check_round_trip(np.zeros((4, 5), np.float32), codec)  # nothing stored
    check_round_trip(np.full((4, 5), 7.25, np.float32), codec)  # one value (log16: near == far)


@pytest.mark.parametrize("codec", ALL)
def test_round_trip_on_synthetic_labels(codec, synthetic_labels):
    for d in synthetic_labels:
        check_round_trip(d, codec)


@pytest.mark.parametrize("codec", ALL)
def test_round_trip_on_real_sample_labels(codec, real_labels):
    lidar, dense = real_labels
    check_round_trip(lidar, codec, sparse=True)
    check_round_trip(dense, codec)


@pytest.mark.parametrize("codec", ["png16", pytest.param("jpegls", marks=needs("jpegls"))])
def test_lossless_codecs_convert_into_each_other_exactly(codec, synthetic_labels):
    for d in synthetic_labels[:2]:
        once = decode_depth(encode_depth(d, "png16"))
        np.testing.assert_array_equal(decode_depth(encode_depth(once, codec)), once)


def test_log16_layout_is_the_documented_one():
    d = np.array([[0.0, 2.0, 8.0, 32.0]], np.float32)
    blob = encode_depth(d, "log16")
    assert blob[:8] == C.LOG16_MAGIC
    near, far = np.frombuffer(blob[8:16], "<f4")
    assert (near, far) == (2.0, 32.0)
    q = cv2.imdecode(np.frombuffer(blob[16:], np.uint8), cv2.IMREAD_UNCHANGED)
    # q = round((ln d - ln near) / (ln far - ln near) * 65534) + 1, 0 = none
    assert q.tolist() == [[0, 1, 32768, 65535]]
    np.testing.assert_allclose(decode_depth(blob), d, rtol=1e-6)
    assert not blob.startswith(b"\x89PNG")  # a PNG-only reader refuses it instead of misreading it


def test_decode_refuses_garbage_and_mismatched_codecs():
    with pytest.raises(CodecError):
        decode_depth(b"not a depth blob")
    with pytest.raises(CodecError):
        decode_depth(b"")
    with pytest.raises(CodecError, match="png16 but its shard says log16"):
        decode_depth(encode_depth(edge_cases(), "png16"), "log16")
    with pytest.raises(CodecError, match="unknown depth codec"):
        encode_depth(edge_cases(), "webp")
    with pytest.raises(CodecError):
        decode_depth(C.LOG16_MAGIC + b"\x00" * 8 + b"\x89PNG")  # bad near/far


# --- the previous schema's blobs --------------------------------------------------------------------
def test_png16_blobs_of_the_previous_writer_decode_unchanged():
    d = edge_cases()
    q = quantise_depth256(d)
    for params in ([], [cv2.IMWRITE_PNG_COMPRESSION, 9], [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        ok, buf = cv2.imencode(".png", q, params)  # any PNG-16 of depth x 256, as written before
        assert ok
        blob = buf.tobytes()
        assert sniff_codec(blob) == "png16"
        np.testing.assert_array_equal(decode_depth(blob), q / np.float32(256))
        np.testing.assert_array_equal(C.decode_depth_png16(blob), decode_depth(blob))


def test_a_shard_without_codec_metadata_reads_as_png16(injected_demo_build, tmp_path):
    """A shard written before codecs were selectable has no ``codecs`` key: LabelSet decodes it."""
    from labelgen.manifests.manifest import build_manifest, write_manifest
    from labelgen.manifests.shards import META_KEY, shard_codecs
    from labelgen.manifests.store import read_record
    from labelgen.reader import LabelSet
    from labelgen.upgrade import _refresh_record

    out = tmp_path / "old"
    shutil.copytree(injected_demo_build, out)
    path = sorted((out / "shards").glob("*.parquet"))[0]
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[META_KEY])
    for key in ("codecs",):
        meta.pop(key)
    meta["codec"] = "png16-depth256"
    pq.write_table(table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()}), path, compression="zstd")
    _refresh_record(out, read_record(out, meta["scene"]), path)
    write_manifest(out, build_manifest(out))
    assert shard_codecs(meta) == {"depth": "png16", "lidar_depth": "png16"}
    labels = LabelSet(out, verify=True)
    rows = [r for r in labels.rows() if r["depth"] is not None]
    assert rows
    for row in rows[:3]:
        np.testing.assert_array_equal(labels.decode_depth(row), C.decode_depth_png16(row["depth"]))
        # lidar_depth is sparse-u16 since that codec exists; its magic bytes say so without metadata
        np.testing.assert_array_equal(labels.decode_lidar(row), C.decode_depth(row["lidar_depth"]))


# --- config -----------------------------------------------------------------------------------------
def test_depth_codec_is_validated_and_not_in_the_label_hash():
    assert Config().output.depth_codec == "png16"
    for codec in CODECS:
        assert config_from_dict({"output": {"depth_codec": codec}}).output.depth_codec == codec
    with pytest.raises(ConfigError, match="output.depth_codec must be one of png16, jpegls"):
        config_from_dict({"output": {"depth_codec": "png"}})
    png, jls = Config(), config_from_dict({"output": {"depth_codec": "jpegls"}})
    assert label_hash(png, {"m": 1}, {"s": 1}) == label_hash(jls, {"m": 1}, {"s": 1})


def test_missing_imagecodecs_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "imagecodecs", None)  # import fails as if not installed
    assert not C.codec_available("jpegls") and C.codec_available("png16") and C.codec_available("log16")
    with pytest.raises(CodecUnavailableError, match=r"pip install 'labelgen\[codecs\]'"):
        encode_depth(edge_cases(), "jpegls")
    with pytest.raises(CodecUnavailableError):
        decode_depth(b"\xff\xd8\xff\xf7 a JPEG-LS blob")
    root = tmp_path / "root"
    root.mkdir()
    from labelgen.upgrade import upgrade_build

    with pytest.raises(CodecUnavailableError):
        upgrade_build(root, depth_codec="lerc")


# --- builds and upgrade -----------------------------------------------------------------------------
def _build(world: Path, out: Path, codec: str) -> None:
    cfg = out.parent / f"{out.name}.toml"
    cfg.write_text(f'[output]\ndepth_codec = "{codec}"\n')
    args = ["build", "--dataset", "nuscenes", "--root", str(world), "--dataset-version", "v1.0-mini", "--model", "sim"]
    result = CliRunner().invoke(cli, [*args, "--out", str(out), "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output + repr(result.exception)


@pytest.fixture(scope="module")
def png16_build(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("codec-builds") / "png16"
    _build(world, out, "png16")
    return out


def _labels_by_key(out: Path, verify: bool = True) -> dict[tuple, tuple[np.ndarray | None, np.ndarray]]:
    from labelgen.reader import LabelSet

    labels = LabelSet(out, verify=verify)
    return {
        (r["scene"], r["frame_index"], r["camera"]): (
            labels.decode_depth(r) if r["depth"] is not None else None,
            labels.decode_lidar(r),
        )
        for r in labels.rows()
        if r["error"] is None
    }


def _check_against_png16(got: dict, ref: dict, codec: str, extra_rel: float = 0.0) -> None:
    """``got`` (labels in ``codec``) against the png16 build's: exact for the lossless codecs, else
    within the codec's bound (plus ``extra_rel``) and png16's quantisation (both are bounds against
    the same floats)."""
    assert got.keys() == ref.keys() and any(v[0] is not None for v in ref.values())
    abs_bound, rel_bound = max_error(codec)
    for key, (depth, lidar) in got.items():
        ref_depth, ref_lidar = ref[key]
        np.testing.assert_array_equal(lidar, ref_lidar)  # lidar_depth stays PNG-16
        assert (depth is None) == (ref_depth is None)
        if depth is None:
            continue
        np.testing.assert_array_equal(depth > 0, ref_depth > 0)
        if codec in LOSSLESS:
            np.testing.assert_array_equal(depth, ref_depth)
            continue
        keep = ref_depth > 0
        err = np.abs(depth[keep].astype(np.float64) - ref_depth[keep])
        rel = (rel_bound + extra_rel) * (1 + 1e-3)
        allowed = np.minimum(abs_bound, rel * ref_depth[keep]) + 0.5 / 256 + 1e-6
        assert np.all(err <= allowed), (codec, key, float(err.max()))


def _shard_metas(out: Path) -> list[dict]:
    from labelgen.manifests.shards import read_shard_info

    return [read_shard_info(p).meta for p in sorted((out / "shards").glob("*.parquet"))]


@pytest.mark.parametrize("codec", OTHER)
def test_a_build_with_depth_codec_reads_back_within_the_bound(codec, world, png16_build, tmp_path):
    from labelgen.audit.verify import verify_build

    out = tmp_path / codec
    _build(world, out, codec)
    metas = _shard_metas(out)
    assert metas and all(m["codecs"] == {"depth": codec, "lidar_depth": "sparse-u16"} for m in metas)
    assert all(m["codec"] == CODEC_IDS[codec] and m["config"]["output"]["depth_codec"] == codec for m in metas)
    # the codec is an encoding: same label hash as the png16 build of the same world
    assert {m["label_sha256"] for m in metas} == {m["label_sha256"] for m in _shard_metas(png16_build)}
    _check_against_png16(_labels_by_key(out), _labels_by_key(png16_build), codec)
    report = verify_build(out)
    assert not report.problems, report.problems


@needs("jpegls")
def test_upgrade_transcodes_to_jpegls_without_a_model(world, png16_build, tmp_path):
    from labelgen.audit.verify import verify_build
    from labelgen.manifests.store import read_record, record_path

    ref = _labels_by_key(png16_build)
    out = tmp_path / "labels"
    shutil.copytree(png16_build, out)
    moved = tmp_path / "truth-away"
    shutil.copytree(world / "truth", moved)
    shutil.rmtree(world / "truth")  # the sim model cannot run now
    try:
        result = CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", "jpegls"])
    finally:
        shutil.copytree(moved, world / "truth")
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert "transcoded the depth of" in result.output and "from png16 to jpegls" in result.output
    before = _shard_metas(png16_build)
    after = _shard_metas(out)
    assert all(m["codecs"] == {"depth": "jpegls", "lidar_depth": "sparse-u16"} for m in after)
    assert all(m["transcoded_from"] == {"depth": "png16"} for m in after)
    assert [m["label_sha256"] for m in after] == [m["label_sha256"] for m in before]
    _check_against_png16(_labels_by_key(out), ref, "jpegls")  # lossless: the same values
    assert not verify_build(out).problems
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["output"]["depth_codec"] == "jpegls"
    # verdicts untouched, and a second run has nothing to do
    for p in (png16_build / "verdicts").glob("*.parquet"):
        assert (out / "verdicts" / p.name).read_bytes() == p.read_bytes()
    again = CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", "jpegls"])
    assert again.exit_code == 0 and "nothing to transcode" in again.output
    n = len(list((out / "shards").glob("*.parquet")))
    assert f"({plural(n, 'scene')})" in again.output
    # an interrupted run (shard renamed, record not yet rewritten) is finished by re-running
    scene = after[0]["scene"]
    rec = read_record(out, scene)
    rec["shard"]["mtime_ns"] = 1
    record_path(out, scene).write_text(json.dumps(rec))
    CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", "jpegls"])
    _check_against_png16(_labels_by_key(out), ref, "jpegls")
    # resuming a build into it keeps every shard (the label hash did not change)
    shards = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.parquet")}
    _build(world, out, "png16")
    assert {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.parquet")} == shards


@needs("lerc")
def test_upgrade_through_lossy_codecs_stays_within_their_bounds(png16_build, tmp_path):
    ref = _labels_by_key(png16_build)
    out = tmp_path / "labels"
    shutil.copytree(png16_build, out)
    for codec in ("log16", "lerc", "png16"):
        result = CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", codec])
        assert result.exit_code == 0, result.output + repr(result.exception)
    # png16 -> log16 -> lerc -> png16: within log16's and lerc's bounds and a last quantisation
    _check_against_png16(_labels_by_key(out), ref, "lerc", extra_rel=max_error("log16")[1])


def test_upgrade_refuses_an_unknown_codec(png16_build):
    result = CliRunner().invoke(cli, ["upgrade", str(png16_build), "--depth-codec", "webp"])
    assert result.exit_code != 0 and "webp" in result.output


@needs("jpegxl-log")
def test_upgrade_transcodes_to_jpegxl_log_within_its_bound(png16_build, tmp_path):
    from labelgen.audit.verify import verify_build

    ref = _labels_by_key(png16_build)
    out = tmp_path / "labels"
    shutil.copytree(png16_build, out)
    result = CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", "jpegxl-log"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    assert "from png16 to jpegxl-log" in result.output
    after = _shard_metas(out)
    assert all(m["codecs"] == {"depth": "jpegxl-log", "lidar_depth": "sparse-u16"} for m in after)
    assert [m["label_sha256"] for m in after] == [m["label_sha256"] for m in _shard_metas(png16_build)]
    # labels within 0.1 % of the floats (and png16 within 1/512 m of them)
    _check_against_png16(_labels_by_key(out), ref, "jpegxl-log")
    assert not verify_build(out).problems
    # and back to png16: every pixel kept, within 0.1 % and two png16 quantisations (1/256 m)
    result = CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", "png16"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    for key, (depth, _) in _labels_by_key(out).items():
        if depth is not None:
            keep = ref[key][0] > 0
            np.testing.assert_array_equal(depth > 0, keep)
            err = np.abs(depth[keep].astype(np.float64) - ref[key][0][keep])
            assert np.all(err <= 1e-3 * ref[key][0][keep] + 1 / 256 + 1e-6)
