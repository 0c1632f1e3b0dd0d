"""Self-occlusion masks (labelgen.selfmask): the data method on the synthetic world's ego body and on the
real DDAD sample, supplied mask files, the known-geometry source, the source choice and the cache, and
applying a mask to LiDAR pixels and dense labels."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from labelgen.adapters import open_adapter
from labelgen.depth.base import DepthInput
from labelgen.depth.sim import SimModel
from labelgen.geometry import SparseDepth, lidar_depth_sparse
from labelgen.selfmask import (
    SceneMaskCache,
    SelfMask,
    SelfMaskParams,
    apply_to_dense,
    apply_to_sparse,
    compute_scene_masks,
    file_masks,
    geometry_masks,
    load_mask_file,
    masks_from_images,
    resolve_mode,
    sample_frames,
    scene_masks,
    synthetic_ego_body,
)
from labelgen.synthetic import generate_world

W, H = 240, 135
# The data mask of the synthetic CAM_BACK against the true body region (margins included: the mask
# errs on the side of covering the body, measured 0.83 on this world, 0.87 at 480x270).
MIN_IOU = 0.8

REAL = (Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "ddad").resolve()
real = pytest.mark.skipif(
    not (REAL / "scene_dataset_v1.0.json").is_file(), reason=f"real DDAD sample not found at {REAL} (shared/data/real)"
)
# The ego body of the real CAMERA_06 (1936x1216), traced by eye on the sample's first image: the white
# wing at the left, the dark bonnet from x ~300 to ~1620 at the bottom.
CAMERA_06_BODY = [
    (0, 1062), (100, 1056), (200, 1072), (250, 1095), (290, 1130), (300, 1150), (350, 1135), (400, 1125),
    (450, 1115), (500, 1105), (550, 1097), (600, 1090), (650, 1082), (700, 1075), (750, 1070), (800, 1062),
    (850, 1058), (950, 1062), (1000, 1072), (1100, 1093), (1200, 1113), (1300, 1137), (1400, 1160), (1500, 1185),
    (1620, 1216), (0, 1216),
]  # fmt: skip
# Pixels (x, y) checked by eye: on the body (wing, bonnet, its reflections) and off it (road, cars, sky).
CAMERA_06_ON_BODY = [(150, 1150), (60, 1200), (600, 1180), (900, 1150), (1200, 1180)]
CAMERA_06_OFF_BODY = [(400, 1050), (1250, 1080), (1700, 1150), (968, 900), (300, 700), (1500, 200)]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """1 scene x 6 keyframes with the ego body in CAM_BACK and injected failures (two of them on CAM_BACK)."""
    return generate_world(tmp_path_factory.mktemp("selfmask"), scenes=1, samples=6, seed=2, width=W, height=H).root


@pytest.fixture(scope="module")
def frames(world: Path):
    return list(open_adapter("nuscenes", world, version="v1.0-mini").frames("synth-0000"))


@pytest.fixture(scope="module")
def data_masks(frames) -> dict[str, SelfMask]:
    return compute_scene_masks(frames)


def _truth(world: Path, camera: str) -> np.ndarray:
    path = world / "truth" / f"egomask_synth-0000_{camera}.png"
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0 if path.is_file() else np.zeros((H, W), bool)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


# --- the data method on the synthetic ego body ------------------------------------------------------


def test_the_data_mask_finds_the_synthetic_ego_body_and_nothing_on_the_other_cameras(world, data_masks) -> None:
    assert set(data_masks) == {
        "CAM_FRONT_LEFT",
        "CAM_FRONT",
        "CAM_FRONT_RIGHT",
        "CAM_BACK_LEFT",
        "CAM_BACK",
        "CAM_BACK_RIGHT",
    }
    back = data_masks["CAM_BACK"]
    truth = _truth(world, "CAM_BACK")
    assert back.source == "data" and back.mask.shape == (H, W) and back.stats["frames"] == 6
    assert back.stats["motion_share"] > 0.3
    assert _iou(back.mask, truth) >= MIN_IOU
    assert not (truth & ~back.mask).any()  # it covers the whole body (its margin errs outwards)
    assert not back.mask[: H // 2].any()
    for name, sm in data_masks.items():
        if name != "CAM_BACK":
            assert sm.source == "data" and sm.empty, (name, sm.share, sm.reason)


def test_no_lidar_pixel_and_no_label_is_left_on_the_true_body_after_masking(world, frames, data_masks) -> None:
    model = SimModel(world)
    truth = _truth(world, "CAM_BACK")
    painted = 0
    for frame in frames:
        cam = next(c for c in frame.cameras if c.name == "CAM_BACK")
        lidar = lidar_depth_sparse(np.asarray(frame.load_points()), cam.K, cam.T_world_cam, W, H, cam.distortion)
        on_body = truth.reshape(-1)[lidar.lin]
        painted += int(on_body.sum())
        # Before: ground returns painted onto the body, far behind its true depth.
        true_depth = np.load(world / "truth" / (Path(cam.image_path).name[:-4] + ".npz"))["depth"]
        assert on_body.sum() > 0.1 * len(lidar)
        assert np.all(lidar.depth[on_body] > 2.0 * lidar.gather(true_depth)[on_body])
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(cam.read_bytes(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        out = model.predict([DepthInput(rgb, cam.K, cam.image_path)])[0]
        assert np.all(out.depth[truth] > 0)  # the model sees the body: a dense label would cover it
        for mask in (
            data_masks["CAM_BACK"],
            geometry_masks(synthetic_ego_body(world, "synth-0000"), [cam])["CAM_BACK"],
        ):
            kept = apply_to_sparse(lidar, mask)
            assert not truth.reshape(-1)[kept.lin].any()
            assert set(kept.lin) == set(lidar.lin[~mask.mask.reshape(-1)[lidar.lin]])
            label = apply_to_dense(out.depth, mask)
            assert not label[truth].any() and np.array_equal(label[~mask.mask], out.depth[~mask.mask])
    assert painted > 0


def test_the_geometry_source_is_the_true_body_region(world, frames) -> None:
    body = synthetic_ego_body(world, "synth-0000")
    assert body is not None and synthetic_ego_body(world, "synth-9999") is None
    masks = geometry_masks(body, frames[0].cameras)
    assert masks["CAM_BACK"].source == "geometry"
    np.testing.assert_array_equal(masks["CAM_BACK"].mask, _truth(world, "CAM_BACK"))
    assert all(m.empty for n, m in masks.items() if n != "CAM_BACK")


def test_a_scene_that_does_not_move_or_has_too_few_frames_gets_no_mask(frames) -> None:
    still = [frames[0]] * 4  # the same images four times: nothing moves
    sm = compute_scene_masks(still, ["CAM_BACK"])["CAM_BACK"]
    assert sm.source == "none" and sm.empty and "barely moves" in sm.reason and sm.stats["motion_share"] == 0.0
    few = compute_scene_masks(frames[:2], ["CAM_BACK"])["CAM_BACK"]
    assert few.source == "none" and "at least 3" in few.reason
    assert compute_scene_masks(frames, ["NO_SUCH_CAMERA"])["NO_SUCH_CAMERA"].source == "none"


def _moving_texture(rng: np.random.Generator, n: int, h: int = 90, w: int = 160) -> list[np.ndarray]:
    """Frames of a smooth random texture that shifts by 7 px per frame (a moving world)."""
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 8 * n, 3)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 20, 235, cv2.NORM_MINMAX)
    return [base[:, 7 * k : 7 * k + w].astype(np.uint8).copy() for k in range(n)]


def test_sky_and_featureless_static_regions_are_not_taken_for_the_body() -> None:
    rng = np.random.default_rng(0)
    frames = _moving_texture(rng, 6)
    body = np.zeros((90, 160), bool)
    body[70:, 40:120] = True  # a textured part at the bottom that never changes
    stripes = np.where((np.arange(160) // 4) % 2 == 0, 60, 180).astype(np.uint8)
    for f in frames:
        f[:20] = (235, 200, 150)  # uniform sky at the top: static, featureless, touches the top
        f[70:, :30] = 90  # a featureless static patch at the bottom-left: no evidence
        f[70:, 40:120] = np.repeat(stripes[None, 40:120, None], 3, axis=2)
    mask, reason, stats = masks_from_images(frames)
    assert mask is not None, reason
    assert _iou(mask, body) > 0.8 and not mask[:20].any() and not mask[75:, :25].any()
    # An over-exposed frame (one in three may depart) does not stop the static test.
    frames[2] = np.full_like(frames[2], 255)
    mask2, _, stats2 = masks_from_images(frames)
    assert stats2["outlier_frames_allowed"] == 1 and _iou(mask2, body) > 0.8


def test_auto_exposure_is_compensated_by_a_gain_per_frame() -> None:
    rng = np.random.default_rng(1)
    frames = _moving_texture(rng, 5)
    stripes = np.where((np.arange(160) // 4) % 2 == 0, 60, 180).astype(np.float32)
    for k, f in enumerate(frames):
        band = np.repeat(stripes[None, :, None], 3, axis=2) * (1.0 + 0.06 * (k - 2))
        f[70:] = np.clip(band, 0, 255).astype(np.uint8)
    mask, reason, stats = masks_from_images(frames)
    assert mask is not None and mask[75:].mean() > 0.95, (reason, stats)
    assert max(stats["gains"]) / min(stats["gains"]) > 1.2


def test_sample_frames_spreads_over_the_scene() -> None:
    assert sample_frames(list(range(20)), 8) == [0, 3, 5, 8, 11, 14, 16, 19]
    assert sample_frames([1, 2, 3], 8) == [1, 2, 3]


# --- the real DDAD sample ---------------------------------------------------------------------------


@real
def test_real_ddad_sample_is_parked_so_the_data_method_declines() -> None:
    ad = open_adapter("ddad", REAL, options={"stride": 1})
    frames = list(ad.frames("scene_01"))
    masks = compute_scene_masks(frames)
    assert set(masks) == {"CAMERA_01", "CAMERA_05", "CAMERA_06"}
    for sm in masks.values():
        # The vehicle does not move over the sample's 2 s (its poses differ by micrometres), so the
        # body cannot be told from the world: no mask, and the reason says so.
        assert sm.source == "none" and sm.empty and sm.mask.shape == (1216, 1936)
        assert "barely moves" in sm.reason and sm.stats["motion_share"] < 0.05
    poses = [f.T_world_ego[:3, 3] for f in frames]
    assert max(np.linalg.norm(p - poses[0]) for p in poses) < 0.01


@real
def test_real_ddad_camera_06_body_is_masked_when_the_world_moves_behind_it() -> None:
    """The sample's vehicle is parked, so the world's motion is simulated: each frame is a real
    CAMERA_06 image, zoomed and shifted as by forward motion, except inside the body traced by eye,
    which keeps the real (unmoved) pixels of that frame. The real body's appearance (a dark,
    reflective bonnet and a white wing) must pass the evidence test, the real road, cars, building
    and sky around it must not."""
    paths = sorted((REAL / "scene_01" / "rgb" / "CAMERA_06").glob("*.jpg"))
    real_frames = [cv2.imread(str(p)) for p in paths]
    h, w = real_frames[0].shape[:2]
    traced = np.zeros((h, w), np.uint8)
    cv2.fillPoly(traced, [np.array(CAMERA_06_BODY, np.int32)], 1)
    traced = traced > 0
    frames = []
    for k in range(6):
        src = real_frames[k % len(real_frames)]
        z = 1.0 + 0.05 * k
        M = np.array([[z, 0, 0.3 * w * (1 - z) + 25 * k], [0, z, 0.45 * h * (1 - z)]], np.float32)
        moved = cv2.warpAffine(src, M, (w, h), borderMode=cv2.BORDER_REFLECT)
        frames.append(np.where(traced[..., None], src, moved))
    small = [cv2.resize(f, (242, 152), interpolation=cv2.INTER_AREA) for f in frames]
    mask, reason, stats = masks_from_images(small)
    assert mask is not None, reason
    from labelgen.selfmask import _upsample

    full = _upsample(mask, w, h, SelfMaskParams().full_margin_px)
    for x, y in CAMERA_06_ON_BODY:
        assert full[y, x], (x, y)
    for x, y in CAMERA_06_OFF_BODY:
        assert not full[y, x], (x, y)
    assert not full[: 2 * h // 3].any()
    assert _iou(full, traced) > 0.8
    assert 0.06 < full.mean() < 0.12


# --- supplied files ---------------------------------------------------------------------------------


def test_supplied_mask_files_load_and_resize_to_the_camera(tmp_path: Path) -> None:
    small = np.zeros((60, 100), np.uint8)
    small[45:, 20:80] = 255  # drawn at half size
    (tmp_path / "scene-7").mkdir()
    cv2.imwrite(str(tmp_path / "CAM_BACK.png"), small)
    rgba = np.zeros((120, 200, 4), np.uint8)
    rgba[:10, :, 2] = 1  # non-zero in one channel only
    cv2.imwrite(str(tmp_path / "scene-7" / "CAM_BACK.png"), rgba)
    cv2.imwrite(str(tmp_path / "CAM_16.png"), (small.astype(np.uint16) * 257))
    m = load_mask_file(tmp_path / "CAM_BACK.png", 200, 120)
    assert m.dtype == bool and m.shape == (120, 200)
    assert m[90:, 40:160].all() and not m[:90].any() and not m[:, :40].any() and not m[:, 160:].any()
    assert load_mask_file(tmp_path / "CAM_16.png", 200, 120).sum() == m.sum()
    got = file_masks(tmp_path, {"CAM_BACK": (200, 120), "CAM_FRONT": (200, 120)})
    assert got["CAM_BACK"].source == "file" and np.array_equal(got["CAM_BACK"].mask, m)
    assert got["CAM_FRONT"].source == "none" and "no mask file" in got["CAM_FRONT"].reason
    per_scene = file_masks(tmp_path, {"CAM_BACK": (200, 120)}, scene="scene-7")["CAM_BACK"]
    assert per_scene.mask[:10].all() and per_scene.mask.sum() == 10 * 200
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="broken.png"):
        load_mask_file(tmp_path / "broken.png", 10, 10)


# --- choosing the source, caching ---------------------------------------------------------------------


def test_modes_choose_the_sources_in_order() -> None:
    assert resolve_mode("off", "ddad") == []
    assert resolve_mode("auto", "ddad") == ["data"]
    assert resolve_mode("auto", "nuscenes") == []
    assert resolve_mode("auto", "nuscenes", body_known=True) == ["geometry"]
    assert resolve_mode("auto", "ddad", mask_dir="/m") == ["file", "data"]
    assert resolve_mode("data", "kitti") == ["data"]
    assert resolve_mode("file", "kitti", mask_dir="/m") == ["file"]
    with pytest.raises(ValueError, match="needs dir"):
        resolve_mode("file", "kitti")
    with pytest.raises(ValueError, match="must be one of"):
        resolve_mode("on", "kitti")


def test_scene_masks_picks_the_source_falls_through_and_caches(world, frames, tmp_path: Path) -> None:
    body = synthetic_ego_body(world, "synth-0000")
    cache = SceneMaskCache(disk_dir=tmp_path / "cache")
    auto = scene_masks(frames, scene_key="w|synth-0000", dataset="nuscenes", body=body, cache=cache)
    assert auto["CAM_BACK"].source == "geometry" and len(auto) == 6
    assert scene_masks(frames, scene_key="w|synth-0000", dataset="nuscenes", mode="off", cache=cache) == {}
    assert scene_masks(frames, scene_key="w|synth-0000", dataset="nuscenes", cache=cache) == {}
    # A supplied file for CAM_BACK only: the other cameras fall through to the data method.
    cv2.imwrite(str(tmp_path / "CAM_BACK.png"), np.full((H, W), 255, np.uint8))
    mixed = scene_masks(frames, scene_key="w|synth-0000", dataset="ddad", mask_dir=str(tmp_path), cache=cache)
    assert mixed["CAM_BACK"].source == "file" and mixed["CAM_BACK"].mask.all()
    assert mixed["CAM_FRONT"].source == "data"
    again = scene_masks(frames, scene_key="w|synth-0000", dataset="ddad", mask_dir=str(tmp_path), cache=cache)
    assert again["CAM_FRONT"] is mixed["CAM_FRONT"]  # from memory
    fresh = SceneMaskCache(disk_dir=tmp_path / "cache")  # a new process: from disk
    disk = scene_masks(frames, scene_key="w|synth-0000", dataset="ddad", mask_dir=str(tmp_path), cache=fresh)
    assert disk["CAM_FRONT"] is not mixed["CAM_FRONT"] and disk["CAM_BACK"].source == "file"
    assert all(np.array_equal(disk[n].mask, mixed[n].mask) and disk[n].reason == mixed[n].reason for n in mixed)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 6 + 6  # geometry masks + file/data masks


# --- applying a mask ------------------------------------------------------------------------------


def test_apply_to_sparse_and_dense_drop_exactly_the_pixels_inside() -> None:
    depth = np.zeros((4, 5), np.float32)
    depth.flat[[0, 3, 7, 12, 19]] = [1, 2, 3, 4, 5]
    sparse = SparseDepth.from_dense(depth)
    mask = np.zeros((4, 5), bool)
    mask[2:, :] = True  # flat indices 10..19
    out = apply_to_sparse(sparse, SelfMask("C", mask, "file"))
    assert out.lin.tolist() == [0, 3, 7] and out.depth.tolist() == [1, 2, 3] and out.shape == (4, 5)
    assert apply_to_sparse(sparse, None) is sparse and apply_to_sparse(sparse, np.zeros((4, 5), bool)) is sparse
    dense = apply_to_dense(depth, mask)
    assert dense[2:].sum() == 0 and np.array_equal(dense[:2], depth[:2]) and depth[3, 4] == 5  # a copy
    assert apply_to_dense(depth, SelfMask.none("C", 5, 4, "x")) is depth
    with pytest.raises(ValueError, match="shape"):
        apply_to_sparse(sparse, np.zeros((3, 5), bool))
    with pytest.raises(ValueError, match="bool"):
        SelfMask("C", np.zeros((4, 5), np.uint8), "file")
    with pytest.raises(ValueError, match="source"):
        SelfMask("C", mask, "guess")


def test_world_json_records_the_body_that_geometry_masks_render(world) -> None:
    wj = json.loads((world / "truth" / "world.json").read_text())
    assert wj["scenes"][0]["ego_body"]["cameras"]["CAM_BACK"]["image_share"] == pytest.approx(
        _truth(world, "CAM_BACK").mean()
    )
