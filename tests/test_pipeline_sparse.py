"""The pipeline on the sparse LiDAR form: alignment and metrics read the kernel's pixels only and
give exactly what the dense formulation gives (random data, the synthetic world, the real nuScenes
sample); no dense LiDAR image is made (it is stored as its pixels, sparse-u16); config is resolved
once per scene; every model call goes through the one boundary (predict_checked)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from labelgen import align
from labelgen.config import Config, ProjectionConfig
from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput, predict_checked
from labelgen.filters import metrics as M
from labelgen.geometry import SparseDepth, lidar_depth_image, lidar_depth_sparse
from labelgen.manifests.codec import encode_depth_png16
from labelgen.manifests.sparse_codec import encode_sparse_dense
from labelgen.pipeline import PendingImage, SceneSettings, _prepare, align_depth, iter_scene_rows, label_image

NUSCENES = Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "nuscenes"


# --- the dense formulation, written out here as the reference --------------------------------------


def dense_metrics(image, lidar_dense, mask, aligned) -> dict:
    """The metric definitions on the dense (H, W) LiDAR image (every pixel scanned)."""
    abs_rel, delta1 = M.depth_errors(aligned, lidar_dense)
    return {
        "overlap": M.overlap(mask, lidar_dense),
        "abs_rel": abs_rel,
        "delta1": delta1,
        "lidar_points": int(np.count_nonzero(lidar_dense > 0)),
        "uv_spread": M.uv_spread(lidar_dense),
        "exposure": M.exposure(image),
        "sharpness": M.sharpness(image),
    }


def dense_align(model_depth, mask, lidar_dense, cfg: Config):
    """Alignment with a dense boolean selector over the whole image."""
    sel = (lidar_dense > 0) & mask & np.isfinite(model_depth)
    d, lid = model_depth[sel], lidar_dense[sel]
    return align.fit(d, lid, cfg.align.method, cfg.align.trunc or None, cfg.align.min_points), sel


def dense_label(image, lidar_dense, out: DepthOutput, cfg: Config):
    """(depth blob, lidar blob, alignment result, metrics) the dense way."""
    res, _ = dense_align(out.depth, out.mask, lidar_dense, cfg)
    aligned, depth_blob = None, None
    if not res.degenerate:
        aligned = np.where(out.mask, res.scale * out.depth + res.shift, 0.0).astype(np.float32)
        aligned[aligned <= 0] = 0.0
        depth_blob = encode_depth_png16(aligned)
    return (
        depth_blob,
        encode_sparse_dense(lidar_dense),
        res,
        dense_metrics(image, lidar_dense, out.mask, aligned),
    )


def same_result(a: align.AlignResult, b: align.AlignResult) -> bool:
    def eq(x, y):
        return (x != x and y != y) or x == y  # NaN-safe

    return all(eq(getattr(a, f), getattr(b, f)) for f in ("scale", "shift", "points", "residual", "degenerate"))


# --- random data ---------------------------------------------------------------------------------------


def random_case(seed: int, h: int = 45, w: int = 80):
    rng = np.random.default_rng(seed)
    density = rng.choice([0.0, 0.001, 0.01, 0.05, 0.3])
    lidar = np.where(rng.random((h, w)) < density, rng.uniform(1.0, 80.0, (h, w)), 0.0).astype(np.float32)
    mask = rng.random((h, w)) < rng.choice([0.0, 0.5, 0.95, 1.0])
    model = (rng.uniform(0.5, 2.0) * lidar + rng.normal(0, 0.3, (h, w))).astype(np.float32)
    model[rng.random((h, w)) < 0.02] = np.nan  # non-finite model depth: never used
    aligned = np.where(rng.random((h, w)) < 0.9, lidar * rng.uniform(0.8, 1.3, (h, w)), 0.0).astype(np.float32)
    aligned[rng.random((h, w)) < 0.02] = np.inf
    aligned[rng.random((h, w)) < 0.02] = -1.0
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return lidar, mask, model, aligned, image


@pytest.mark.parametrize("seed", range(40))
def test_sparse_metrics_equal_dense_metrics_exactly_on_random_data(seed):
    lidar, mask, _, aligned, image = random_case(seed)
    sparse = SparseDepth.from_dense(lidar)
    for a in (aligned, None):
        got = M.compute_metrics(image, sparse, mask, a)
        assert got == dense_metrics(image, lidar, mask, a)  # exact: same pixels, same order
        assert got == M.compute_metrics(image, lidar, mask, a)  # the dense input path


@pytest.mark.parametrize("method", ["roe", "scale_only", "least_squares"])
@pytest.mark.parametrize("seed", range(15))
def test_sparse_alignment_equals_dense_alignment_exactly(seed, method):
    lidar, mask, model, _, _ = random_case(seed)
    cfg = Config()
    cfg.align.method = method
    if seed % 3 == 0:
        cfg.align.trunc = 0.5
    res, used = align_depth(model, mask, SparseDepth.from_dense(lidar), SceneSettings.from_config(cfg))
    ref, sel = dense_align(model, mask, lidar, cfg)
    assert same_result(res, ref)
    np.testing.assert_array_equal(used, np.flatnonzero(sel))
    res_dense_input, _ = align_depth(model, mask, lidar, cfg)  # a dense LiDAR image is still accepted
    assert same_result(res_dense_input, ref)


# --- the synthetic world through the pipeline ------------------------------------------------------


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from labelgen.adapters import open_adapter
    from labelgen.depth.sim import SimModel
    from labelgen.synthetic import generate_world

    info = generate_world(tmp_path_factory.mktemp("sparse-world"), scenes=1, samples=2, seed=3, width=240, height=135)
    adapter = open_adapter("nuscenes", info.root, version=info.version)
    return adapter, adapter.scenes()[0], SimModel(info.root, batch_size=4)


def test_pipeline_rows_equal_the_dense_formulation_byte_for_byte(world):
    adapter, scene, model = world
    cfg = Config()
    rows = list(iter_scene_rows(adapter, scene, model, cfg))
    by_key = {r.key: r for r in rows}
    n = 0
    for frame in adapter.frames(scene.id):
        points = np.asarray(frame.load_points(), np.float64)
        for cam in frame.cameras:
            rec = by_key[(scene.id, int(frame.index), cam.name)]
            assert rec.error is None, rec.error
            pend = _prepare(scene, frame, cam, points, None, cfg)
            lidar_dense = lidar_depth_image(
                points, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion, cfg.projection.params()
            )
            (out,) = predict_checked(model, [pend.model_input()])
            depth_blob, lidar_blob, res, metrics = dense_label(pend.image, lidar_dense, out, cfg)
            assert rec.lidar_depth == lidar_blob
            assert rec.depth == depth_blob
            assert (rec.alignment.scale, rec.alignment.shift) == (res.scale, res.shift)
            assert rec.alignment.points == res.points and rec.alignment.degenerate == res.degenerate
            got, want = rec.metrics.columns(), type(rec.metrics).from_mapping(metrics).columns()
            assert {k: got[k] for k in metrics} == {k: want[k] for k in metrics}  # the dense reference's
            n += 1
    assert n == len(rows) == 12


def test_pending_image_carries_the_sparse_lidar_and_no_dense_image_is_made(world, monkeypatch):
    adapter, scene, model = world
    frame = next(iter(adapter.frames(scene.id)))
    points = np.asarray(frame.load_points(), np.float64)
    cam = frame.cameras[0]
    pend = _prepare(scene, frame, cam, points, None, Config())
    assert isinstance(pend, PendingImage) and isinstance(pend.lidar, SparseDepth)
    expected = lidar_depth_sparse(points, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
    np.testing.assert_array_equal(pend.lidar.lin, expected.lin)
    np.testing.assert_array_equal(pend.lidar.depth, expected.depth)

    calls = {"to_dense": 0, "dense_scratch": 0, "params": 0}
    to_dense, dense_scratch, params = SparseDepth.to_dense, SparseDepth.dense_scratch, ProjectionConfig.params

    def counting(name, fn):
        def wrapper(self):
            calls[name] += 1
            return fn(self)

        return wrapper

    monkeypatch.setattr(SparseDepth, "to_dense", counting("to_dense", to_dense))
    monkeypatch.setattr(SparseDepth, "dense_scratch", counting("dense_scratch", dense_scratch))
    monkeypatch.setattr(ProjectionConfig, "params", counting("params", params))
    rows = list(iter_scene_rows(adapter, scene, model, Config()))
    assert all(r.error is None for r in rows)
    # never: lidar_depth is stored as its pixels (sparse-u16), alignment and metrics read them
    assert calls["dense_scratch"] == 0 and calls["to_dense"] == 0
    assert calls["params"] == 1  # projection parameters resolved once per scene


def test_label_image_needs_no_dense_lidar(world, monkeypatch):
    adapter, scene, model = world
    frame = next(iter(adapter.frames(scene.id)))
    pend = _prepare(scene, frame, frame.cameras[2], np.asarray(frame.load_points(), np.float64), None, Config())
    (out,) = predict_checked(model, [pend.model_input()])

    def no_dense(self):
        raise AssertionError("alignment and metrics must not make the dense LiDAR image")

    monkeypatch.setattr(SparseDepth, "to_dense", no_dense)
    monkeypatch.setattr(SparseDepth, "dense_scratch", no_dense)
    rec = label_image(pend, out, SceneSettings.from_config(Config()))
    assert rec.depth is not None and rec.metrics.lidar_points == len(pend.lidar) > 0


# --- the model boundary, seen from the pipeline -----------------------------------------------------


class Misbehaving:
    """A python: model around the sim model; ``how`` picks what goes wrong for camera ``target``."""

    def __init__(self, inner, how: str, target: str = "/CAM_BACK/") -> None:
        self.inner, self.how, self.target = inner, how, target
        self.batch_size = 3
        self.identity = {"backend": "python", "name": f"misbehaving-{how}"}

    def predict(self, inputs):
        outs = self.inner.predict(inputs)
        hit = [self.target in i.image_path for i in inputs]
        if self.how == "exit" and any(hit):
            raise SystemExit(1)  # a python: model that calls sys.exit
        if self.how == "float16":
            return [DepthOutput(o.depth.astype(np.float16), o.mask) for o in outs]
        if self.how == "int":
            return [DepthOutput(np.rint(o.depth).astype(np.int32), o.mask.astype(np.uint8)) for o in outs]
        if self.how == "object":
            return [DepthOutput(o.depth.astype(object), o.mask) if h else o for o, h in zip(outs, hit)]
        return outs


@pytest.mark.parametrize("how", ["exit", "object"])
def test_a_model_failing_on_one_image_costs_that_row_only(world, how):
    adapter, scene, model = world
    rows = list(iter_scene_rows(adapter, scene, Misbehaving(model, how), Config()))
    bad = [r for r in rows if r.identity.camera == "CAM_BACK"]
    assert len(bad) == 2 and all(r.error is not None and r.identity.image_path in r.error for r in bad)
    assert ("SystemExit" if how == "exit" else "dtype object") in bad[0].error
    good = [r for r in rows if r not in bad]
    assert len(good) == 10 and all(r.error is None and r.depth is not None for r in good)


@pytest.mark.parametrize("how", ["float16", "int"])
def test_model_output_of_another_dtype_is_converted_not_a_scene_failure(world, how):
    adapter, scene, model = world
    rows = list(iter_scene_rows(adapter, scene, Misbehaving(model, how), Config()))
    assert len(rows) == 12 and all(r.error is None for r in rows)
    assert sum(r.depth is not None for r in rows) >= 10


def test_error_items_of_the_boundary_become_row_errors(world):
    adapter, scene, model = world

    class Broken:
        batch_size = 2
        identity = {"backend": "python"}

        def predict(self, inputs):
            return [DepthModelError("no weights for this camera") for _ in inputs]

    rows = list(iter_scene_rows(adapter, scene, Broken(), Config()))
    assert all(r.error == f"{r.identity.image_path}: no weights for this camera" for r in rows)


# --- the real nuScenes sample ---------------------------------------------------------------------


def test_sparse_and_dense_agree_on_the_real_nuscenes_sample():
    if not (NUSCENES / "v1.0-mini").is_dir():
        pytest.skip(f"real nuScenes sample not found at {NUSCENES.resolve()}")
    from labelgen.adapters.nuscenes import NuScenesAdapter

    adapter = NuScenesAdapter(NUSCENES.resolve())
    scene = adapter.scenes()[0]
    frame = next(adapter.frames(scene.id))
    points = np.asarray(frame.load_points(), np.float64)
    cfg = Config()
    total = 0
    for cam in frame.cameras:
        pend = _prepare(scene, frame, cam, points, None, cfg)
        assert isinstance(pend, PendingImage), pend
        grey = pend.image.astype(np.float32).mean(-1)
        out = DepthOutput(depth=(3.0 + grey / 16.0).astype(np.float32), mask=grey > 10)  # depth from brightness
        (out,) = predict_checked(_Fixed(out), [pend.model_input()])
        lidar_dense = lidar_depth_image(points, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
        np.testing.assert_array_equal(pend.lidar.to_dense(), lidar_dense)
        depth_blob, lidar_blob, res, metrics = dense_label(pend.image, lidar_dense, out, cfg)
        rec = label_image(pend, out, cfg)
        assert rec.lidar_depth == lidar_blob and rec.depth == depth_blob, cam.name
        got, want = rec.metrics.columns(), type(rec.metrics).from_mapping(metrics).columns()
        assert {k: got[k] for k in metrics} == {k: want[k] for k in metrics}, cam.name  # the dense reference's
        assert (rec.alignment.scale, rec.alignment.shift, rec.alignment.points) == (res.scale, res.shift, res.points)
        total += len(pend.lidar)
    assert total > 20_000


class _Fixed:
    batch_size = 1
    identity = {"backend": "fixed"}

    def __init__(self, out: DepthOutput) -> None:
        self.out = out

    def predict(self, inputs: list[DepthInput]):
        return [self.out for _ in inputs]
