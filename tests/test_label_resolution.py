"""[output] label_long_side: labels stored at the trainer's size.

* the size and intrinsics rule (sx = W'/W, sy = H'/H separately; pixel-centre convention);
* the dense rule: majority-valid footprint, nearest valid source pixel (never a blend, never 0
  mixed in); unprojecting the stored depth with K_label gives the full-resolution label's points
  within the documented tolerance;
* the LiDAR: the stored pixels are exactly a projection with K_label of the full-resolution pixel
  centres, z-buffered (nearest wins);
* alignment, metrics and verdicts do not change with N; N is part of the label hash;
* the reader and Clips use the stored size.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from labelgen.config import Config, ConfigError, config_from_dict, label_config
from labelgen.geometry import SparseDepth, pixel_rays, project_points, unproject_depth, zbuffer
from labelgen.manifests.shards import META_KEY
from labelgen.resample import label_size, resample_depth, resample_sparse, scale_K, target_index

NUSCENES = Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "nuscenes"
# 320x180 -> 130x73: sx = 0.40625, sy = 0.40556 (different), and no source pixel centre lies on a
# target pixel edge (13 (2c + 1) / 64 and 73 (2r + 1) / 360 are never integers).
W, H, N = 320, 180, 130


# --- size and intrinsics -------------------------------------------------------------------------------


def test_label_size_rule():
    assert label_size(1600, 900, 518) == (518, 291)  # 900 * 518 / 1600 = 291.375
    assert label_size(900, 1600, 518) == (291, 518)  # portrait: the long side is the height
    assert label_size(1936, 1216, 518) == (518, 325)  # DDAD: 325.36
    assert label_size(1242, 375, 518) == (518, 156)  # KITTI: 156.4
    assert label_size(1920, 886, 518) == (518, 239)  # Waymo side cameras: 239.03
    assert label_size(100, 50, 3) == (3, 2)  # 1.5 rounds half up
    for n in (0, 1600, 5000):  # 0, or at / above the long side: full resolution
        assert label_size(1600, 900, n) == (1600, 900)


def test_scale_K_maps_every_projection_by_sx_sy():
    K = np.array([[1266.4, 0.7, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    w2, h2 = label_size(1600, 900, 518)
    K2 = scale_K(K, 1600, 900, w2, h2)
    sx, sy = 518 / 1600, 291 / 900
    np.testing.assert_allclose(K2, np.diag([sx, sy, 1.0]) @ K)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-20, 20, 500), rng.uniform(-5, 5, 500), rng.uniform(2, 80, 500)]
    dist = np.array([-0.05, 0.01, 0.001, -0.0005, 0.0])
    u, v, _, idx = project_points(pts, K, 1600, 900, dist, 0.5)
    u2, v2, _, idx2 = project_points(pts, K2, w2, h2, dist, 0.5)
    common = np.intersect1d(idx, idx2)
    assert len(common) > 100
    a, b = np.searchsorted(idx, common), np.searchsorted(idx2, common)
    np.testing.assert_allclose(u2[b], sx * u[a], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v2[b], sy * v[a], rtol=0, atol=1e-9)


def test_target_index_is_the_pixel_holding_the_centre():
    for n_src, n_dst in ((1600, 518), (900, 291), (7, 3), (5, 5)):
        got = target_index(n_src, n_dst)
        want = np.floor((np.arange(n_src) + 0.5) * (n_dst / n_src)).astype(np.int64)
        np.testing.assert_array_equal(got, want)
        assert got[0] == 0 and got[-1] == n_dst - 1 and np.all(np.diff(got) >= 0)


def test_config_key():
    assert Config().output.label_long_side == 0
    cfg = config_from_dict({"output": {"label_long_side": 518}})
    assert cfg.output.label_long_side == 518
    assert label_config(cfg)["output"]["label_long_side"] == 518  # in the label hash
    with pytest.raises(ConfigError, match="label_long_side"):
        config_from_dict({"output": {"label_long_side": -1}})


# --- the dense rule --------------------------------------------------------------------------------------


def reference_resample(depth: np.ndarray, w2: int, h2: int) -> np.ndarray:
    """The documented rule, written out pixel by pixel."""
    h, w = depth.shape
    cols, rows = target_index(w, w2), target_index(h, h2)
    out = np.zeros((h2, w2), np.float32)
    for i2 in range(h2):
        rr = np.flatnonzero(rows == i2)
        for j2 in range(w2):
            cc = np.flatnonzero(cols == j2)
            block = depth[np.ix_(rr, cc)]
            valid = block > 0
            if 2 * valid.sum() < block.size:
                continue
            cy, cx = (i2 + 0.5) * h / h2, (j2 + 0.5) * w / w2
            d2 = ((rr[:, None] + 0.5 - cy) ** 2 + (cc[None, :] + 0.5 - cx) ** 2).astype(np.float64)
            d2[~valid] = np.inf
            k = int(np.argmin(d2))  # first minimum in row-major order
            out[i2, j2] = block.flat[k]
    return out


@pytest.mark.parametrize("seed", range(6))
def test_resample_depth_follows_the_rule_and_never_blends(seed):
    rng = np.random.default_rng(seed)
    h, w = rng.integers(20, 60), rng.integers(20, 90)
    w2, h2 = label_size(w, h, int(rng.integers(5, max(h, w))))
    depth = rng.uniform(1, 80, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < rng.choice([0.0, 0.3, 0.6])] = 0.0
    depth[rng.random((h, w)) < 0.02] = np.nan  # not valid either
    got = resample_depth(depth, w2, h2)
    np.testing.assert_array_equal(got, reference_resample(depth, w2, h2))
    vals = got[got > 0]
    assert np.isin(vals, depth[depth > 0]).all()  # every stored value is a source value
    assert not np.isnan(got).any()


def test_resample_depth_keeps_the_mask_boundary_and_edges_sharp():
    depth = np.zeros((90, 160), np.float32)
    depth[:, :80] = 5.0  # a near wall on the left
    depth[:, 80:] = 50.0  # far on the right
    depth[:30] = 0.0  # sky on top
    got = resample_depth(depth, 52, 29)  # sx = 0.325
    assert set(np.unique(got).tolist()) <= {0.0, 5.0, 50.0}  # no flying pixel, no blend with sky
    row_valid = (got > 0).any(axis=1)
    # sky boundary at source row 30 -> target row 30 * 29 / 90 = 9.67: rows 0..8 empty, 10.. valid
    assert not row_valid[:9].any() and row_valid[10:].all()
    assert resample_depth(depth, 160, 90) is depth  # unchanged size: the input itself


@pytest.mark.parametrize("seed", range(4))
def test_aligned_depth_is_bitwise_the_numpy_formula(seed):
    from labelgen.resample import aligned_depth

    rng = np.random.default_rng(seed)
    d = rng.uniform(-5, 80, (37, 53)).astype(np.float32)
    d[rng.random(d.shape) < 0.05] = np.nan
    mask = rng.random(d.shape) < 0.8
    s, t = float(rng.uniform(0.1, 3)), float(rng.uniform(-3, 3))
    ref = np.where(mask, s * d + t, 0.0).astype(np.float32)
    ref[ref <= 0] = 0.0
    got = aligned_depth(d, mask, s, t)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got.view(np.int32), ref.view(np.int32))


# --- builds at full resolution and at N --------------------------------------------------------------


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    return generate_world(tmp_path_factory.mktemp("labelres"), scenes=1, samples=2, seed=2, width=W, height=H).root


def _build(world: Path, out: Path, long_side: int) -> Path:
    from labelgen.cli import cli

    cfg = out.parent / f"{out.name}.toml"
    cfg.write_text(f"[output]\nlabel_long_side = {long_side}\n")
    args = ["build", "--dataset", "nuscenes", "--root", str(world), "--dataset-version", "v1.0-mini", "--model", "sim"]
    result = CliRunner().invoke(cli, [*args, "--config", str(cfg), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def builds(world, tmp_path_factory):
    base = tmp_path_factory.mktemp("labelres-builds")
    return _build(world, base / "full", 0), _build(world, base / "small", N)


def _rows(out: Path):
    from labelgen.reader import LabelSet

    labels = LabelSet(out, verify=True)
    return labels, list(labels.rows())


def test_rows_record_the_stored_size_and_intrinsics(builds):
    full, small = builds
    (_, rows_f), (ls, rows_s) = _rows(full), _rows(small)
    assert len(rows_f) == len(rows_s) == 12
    w2, h2 = label_size(W, H, N)
    assert (w2, h2) == (130, 73)
    for rf, rs in zip(rows_f, rows_s):
        assert (rf["label_width"], rf["label_height"]) == (W, H) and rf["K_label"] == rf["K"]
        assert (rs["label_width"], rs["label_height"]) == (w2, h2) and (rs["width"], rs["height"]) == (W, H)
        np.testing.assert_allclose(np.reshape(rs["K_label"], (3, 3)), scale_K(rs["K"], W, H, w2, h2))
        assert ls.decode_depth(rs).shape == (h2, w2) and ls.decode_lidar(rs).shape == (h2, w2)
        assert ls.point_map(rs).shape == (h2, w2, 3)
        # alignment, metrics and verdicts are computed at full resolution: identical
        for k in ("scale", "shift", "points", "residual", "abs_rel", "delta1", "overlap", "lidar_points"):
            assert rf[k] == rs[k], k
        assert (rf["accepted"], rf["reasons"]) == (rs["accepted"], rs["reasons"])


def test_label_long_side_is_in_the_label_hash(builds):
    def sha(out):
        path = sorted((out / "shards").glob("*.parquet"))[0]
        return json.loads(pq.read_schema(path).metadata[META_KEY])["label_sha256"]

    full, small = builds
    assert sha(full) != sha(small)


def test_stored_depth_unprojects_to_the_full_resolution_points(builds):
    """Every stored pixel's point (its centre, K_label) has the depth of a full-resolution pixel of
    its footprint and lies within z * (0.5 / sx / fx, 0.5 / sy / fy) of that pixel's point."""
    full, small = builds
    (lf, rows_f), (ls, rows_s) = _rows(full), _rows(small)
    checked = 0
    for rf, rs in zip(rows_f, rows_s):
        if rf["depth"] is None:
            continue
        dense_f, dense_s = lf.decode_depth(rf), ls.decode_depth(rs)
        pts_f = lf.point_map(rf)  # (H, W, 3), camera frame, NaN where none
        pts_s = ls.point_map(rs)
        K = np.reshape(rf["K"], (3, 3))
        w2, h2 = rs["label_width"], rs["label_height"]
        sx, sy = w2 / W, h2 / H
        tol_x, tol_y = 0.5 / sx / K[0, 0], 0.5 / sy / K[1, 1]
        cols, rows = target_index(W, w2), target_index(H, h2)
        for i2, j2 in zip(*np.nonzero(dense_s > 0)):
            z = dense_s[i2, j2]
            rr, cc = np.flatnonzero(rows == i2), np.flatnonzero(cols == j2)
            block = dense_f[np.ix_(rr, cc)]
            same = np.argwhere(block == z)  # the source pixel(s) it took its value from
            assert len(same), (i2, j2)
            src = pts_f[rr[same[:, 0]], cc[same[:, 1]]]
            gap = np.linalg.norm(src - pts_s[i2, j2], axis=1).min()
            assert gap <= z * np.hypot(tol_x, tol_y) * (1 + 1e-9) + 1e-9
            checked += 1
        # and the valid share is kept (majority rule): within a few percent of the full label's
        assert abs((dense_s > 0).mean() - (dense_f > 0).mean()) < 0.05
    assert checked > 10_000


def test_stored_lidar_is_a_projection_with_the_scaled_K(builds):
    """The stored LiDAR pixels are exactly the full-resolution pixel centres, unprojected with K and
    projected with K_label, z-buffered (nearest return wins)."""
    full, small = builds
    (lf, rows_f), (ls, rows_s) = _rows(full), _rows(small)
    total = 0
    for rf, rs in zip(rows_f, rows_s):
        px = lf.decode_lidar(rf, sparse=True)
        K, K2 = np.reshape(rf["K"], (3, 3)), np.reshape(rs["K_label"], (3, 3))
        w2, h2 = rs["label_width"], rs["label_height"]
        dense = px.to_dense()
        cam = unproject_depth(dense, K)[px.rows, px.cols]  # the pixel centres' points
        u, v, z, _ = project_points(cam, K2, w2, h2, None, 0.0)
        assert len(u) == len(px)  # every LiDAR pixel stays inside the image
        want = zbuffer(u, v, z, w2, h2)
        got = ls.decode_lidar(rs)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(resample_sparse(px, w2, h2).to_dense(), want)  # the module's own path
        total += len(ls.decode_lidar(rs, sparse=True))
    assert total > 1000


def test_reader_and_clips_use_the_stored_size(builds):
    from labelgen.torch import Clips

    _, small = builds
    w2, h2 = label_size(W, H, N)
    clips = Clips(small, frames=2, views=3)
    item = clips[0]
    assert item["images"].shape[-2:] == (h2, w2) and item["points"].shape[2:4] == (h2, w2)
    labels = clips.labels
    row = next(r for r in labels.rows() if r["camera"] == item["cameras"][0] and r["frame_index"] == 0)
    np.testing.assert_allclose(item["intrinsics"][0, 0].numpy(), np.reshape(row["K_label"], (3, 3)))
    if item["dense"][0, 0]:
        depth = labels.decode_depth(row)
        np.testing.assert_array_equal(item["valid"][0, 0].numpy(), depth > 0)
        pts = labels.point_map(row, frame="reference")
        ok = depth > 0
        np.testing.assert_allclose(item["points"][0, 0].numpy()[ok], pts[ok], rtol=0, atol=1e-3)
    same = Clips(small, frames=2, views=3, size=(h2, w2))[0]  # the stored size asked for: no resampling
    assert np.array_equal(same["points"].numpy(), item["points"].numpy())
    other = Clips(small, frames=2, views=3, size=(36, 65))[0]
    np.testing.assert_allclose(
        other["intrinsics"][0, 0].numpy(), scale_K(np.reshape(row["K_label"], (3, 3)), w2, h2, 65, 36)
    )


# --- the real nuScenes sample ----------------------------------------------------------------------------


REAL_SAMPLES = {  # adapter -> folder under shared/data/real, and the size 518 px gives
    "nuscenes": ("nuscenes", (518, 291)),  # 1600x900
    "kitti": ("kitti_raw", (518, 156)),  # 1242x375: source rows 62, 187, 312 land on target edges
    "ddad": ("ddad", (518, 325)),  # 1936x1216
}


@pytest.mark.parametrize("dataset", sorted(REAL_SAMPLES))
def test_real_sample_at_518(dataset):
    """One real frame of each sample at 518 px: metrics and alignment as at full size, the dense
    label at the stored size, and the stored LiDAR exactly the full-resolution pixels placed by the
    integer centre rule, which a float projection with ``K_label`` agrees with to 1e-6 px."""
    folder, size = REAL_SAMPLES[dataset]
    root = (NUSCENES.parent / folder).resolve()
    if not root.is_dir():
        pytest.skip(f"real {dataset} sample not found at {root}")
    from labelgen.adapters import open_adapter
    from labelgen.depth.base import DepthOutput, predict_checked
    from labelgen.manifests.codec import decode_depth
    from labelgen.pipeline import SceneSettings, _prepare, label_image

    class Brightness:
        batch_size = 1
        identity = {"backend": "brightness"}

        def predict(self, inputs):
            grey = [i.image.astype(np.float32).mean(-1) for i in inputs]
            return [DepthOutput(depth=(3.0 + g / 16.0).astype(np.float32), mask=g > 10) for g in grey]

    adapter = open_adapter(dataset, root)
    scene = adapter.scenes()[0]
    frame = next(iter(adapter.frames(scene.id)))
    points = np.asarray(frame.load_points(), np.float64)
    full, small = Config(), config_from_dict({"output": {"label_long_side": 518}})
    dense = 0
    for cam in frame.cameras:
        pf = _prepare(scene, frame, cam, points, None, full)
        ps = _prepare(scene, frame, cam, points, None, small)
        (out,) = predict_checked(Brightness(), [pf.model_input()])
        rf, rs = label_image(pf, out, SceneSettings.from_config(full)), label_image(ps, out, small)
        g = rs.label_geometry
        assert (g.label_width, g.label_height) == size
        assert rf.metrics.columns() == rs.metrics.columns() and rf.alignment.columns() == rs.alignment.columns()
        if rf.depth is not None:  # a degenerate fit stores no dense label, at any size
            assert decode_depth(rs.depth).shape == size[::-1]
            assert len(rs.depth) < 0.3 * len(rf.depth)  # 518 px holds 10.5 % (nuScenes) to 17.3 % (KITTI) of the pixels
            dense += 1
        px = SparseDepth.from_dense(decode_depth(rf.lidar_depth))
        assert px.lin.size > 1000
        row, col = np.divmod(px.lin, cam.width)
        # the float projection of each pixel's point with K_label: the scaled centre, to 1e-6 px
        rays = pixel_rays(np.asarray(cam.K), cam.width, cam.height).reshape(-1, 3)[px.lin] * px.depth[:, None]
        u, v, z, keep = project_points(rays, g.K_label, g.label_width, g.label_height, None, 0.0)
        np.testing.assert_array_equal(keep, np.arange(px.lin.size))  # every pixel lands inside
        np.testing.assert_allclose(u, (col + 0.5) * g.label_width / cam.width, rtol=0, atol=1e-6)
        np.testing.assert_allclose(v, (row + 0.5) * g.label_height / cam.height, rtol=0, atol=1e-6)
        # ... and the stored image: those points z-buffered at the integer rule's pixels
        tu = target_index(cam.width, g.label_width)[col] + 0.5
        tv = target_index(cam.height, g.label_height)[row] + 0.5
        np.testing.assert_array_equal(decode_depth(rs.lidar_depth), zbuffer(tu, tv, z, g.label_width, g.label_height))
    assert dense >= 1


def test_verify_and_inspect_read_the_stored_size(builds):
    from labelgen.audit.inspect import frame_points, read_rows, render_overlays
    from labelgen.audit.verify import verify_build

    _, small = builds
    report = verify_build(small)
    assert report.ok, report.problems
    assert report.blobs > 12  # every depth and lidar_depth blob decoded at label_width x label_height
    w2, h2 = label_size(W, H, N)
    (row,) = read_rows(small, _first_scene(small), frame=0, camera="CAM_FRONT")
    overlays, _ = render_overlays(row, np.zeros((H, W, 3), np.uint8))  # a full-size image is resized
    assert all(img.shape[:2] == (h2, w2) for img in overlays.values())
    points = frame_points(small, _first_scene(small), frame=0)
    assert len(points.xyz) == sum(points.counts) > 0


def _first_scene(out: Path) -> str:
    from labelgen.reader import LabelSet

    return LabelSet(out).scenes[0]
