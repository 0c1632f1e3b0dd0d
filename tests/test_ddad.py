"""DDAD adapter, on a generated DGP dataset (``tests/ddad_fixture.py``) and on the real DGP sample.

The reference depth is computed independently, the dgp way: JSON read here, quaternions through
scipy, ``X_W = pose_WS · X_S``, ``X_C = inv(pose_WC) · X_W``, K only, our own z-buffer. Tests on the
real sample (``../shared/data/real/ddad``) are skipped when it is absent; the rest runs anywhere.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from conftest import build_with_tiny_model  # noqa: E402
from ddad_fixture import CAMERAS, HEIGHT, WIDTH, write_ddad_fixture  # noqa: E402

from labelgen.adapters import DatasetError, get_adapter, has_option, open_adapter  # noqa: E402
from labelgen.adapters.ddad import DdadAdapter, load_point_cloud_npz, parse_dgp_timestamp  # noqa: E402
from labelgen.geometry import ProjectionParams, lidar_depth_image  # noqa: E402

REAL = (Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "ddad").resolve()
REAL_SCENE_JSON = "scene_01/scene_a8dc5ed1da0923563f85ea129f0e0a83e7fe1867.json"
real = pytest.mark.skipif(
    not (REAL / REAL_SCENE_JSON).is_file(), reason=f"real DDAD sample not found at {REAL} (shared/data/real)"
)


def _pose(p: dict) -> tuple[np.ndarray, np.ndarray]:
    r, t = p["rotation"], p["translation"]
    R = Rotation.from_quat([r["qx"], r["qy"], r["qz"], r["qw"]]).as_matrix()  # scipy: scalar last
    return R, np.array([t["x"], t["y"], t["z"]])


def _T(p: dict) -> np.ndarray:
    R, t = _pose(p)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _scene_json(root: Path, rel: str) -> tuple[dict, dict, dict]:
    scene = json.loads((root / rel).read_text())
    data = {d["key"]: d for d in scene["data"]}
    key = scene["samples"][0]["calibration_key"]
    calib = json.loads((root / Path(rel).parent / "calibration" / f"{key}.json").read_text())
    return scene, data, calib


def _reference_depth(
    scene_dir: Path, sample: dict, data: dict, calib: dict, cam: str, min_depth: float = 1.0
) -> np.ndarray:
    """dgp-style sparse depth of one camera, nearest return per pixel (labelgen's z-buffer rule)."""
    datums = [data[k] for k in sample["datum_keys"]]
    lidar = next(d for d in datums if "point_cloud" in d["datum"])
    image = next(d for d in datums if d["id"]["name"] == cam)["datum"]["image"]
    X_S = np.load(scene_dir / lidar["datum"]["point_cloud"]["filename"])["data"][:, :3]
    R_WS, t_WS = _pose(lidar["datum"]["point_cloud"]["pose"])
    R_WC, t_WC = _pose(image["pose"])
    X_C = ((X_S @ R_WS.T + t_WS) - t_WC) @ R_WC  # R^T (X_W - t), row-vector form
    intr = calib["intrinsics"][[n.lower() for n in calib["names"]].index(cam.lower())]
    W, H = image["width"], image["height"]
    z = X_C[:, 2]
    ok = z > min_depth
    u = intr["fx"] * X_C[ok, 0] / z[ok] + intr["cx"]
    v = intr["fy"] * X_C[ok, 1] / z[ok] + intr["cy"]
    z = z[ok]
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z = u[inside].astype(int), v[inside].astype(int), z[inside]  # truncation, as dgp
    depth = np.zeros((H, W))
    order = np.argsort(-z)  # write far to near: the nearest return wins
    depth[v[order], u[order]] = z[order]
    return depth


def _frames(root: Path, scene: str, **options) -> list:
    return list(open_adapter("ddad", root, options={"stride": 1, **options}).frames(scene))


def _assert_depth_matches_dgp(root: Path, scene_rel: str, frames: list, min_support: int) -> int:
    scene, data, calib = _scene_json(root, scene_rel)
    checked = 0
    for frame, sample in zip(frames, scene["samples"], strict=True):
        pts = frame.load_points()
        for cam in frame.cameras:
            assert cam.distortion is None
            ref = _reference_depth(root / Path(scene_rel).parent, sample, data, calib, cam.name)
            plain = ProjectionParams(see_through_window_px=1)  # z-buffer only
            got = lidar_depth_image(pts, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion, plain)
            assert ((got > 0) != (ref > 0)).sum() <= 2  # identical support (a border pixel may flip)
            common = (got > 0) & (ref > 0)
            assert common.sum() >= min_support
            np.testing.assert_allclose(got[common], ref[common], atol=1e-3, rtol=0)
            # with see-through removal the label is a subset of the reference, same values
            st = lidar_depth_image(pts, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
            assert np.all(ref[st > 0] > 0)
            np.testing.assert_allclose(st[st > 0], ref[st > 0], atol=1e-3, rtol=0)
            checked += 1
    return checked


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    """A read-only generated dataset: 2 scenes x 6 samples, cameras 01, 05, 06 (write your own to edit)."""
    return write_ddad_fixture(tmp_path_factory.mktemp("ddad") / "ddad", scenes=("000000", "000001"), samples=6)


# ---------------------------------------------------------------------------------------------
# Geometry on the generated dataset


def test_sparse_depth_of_every_camera_equals_independent_world_pose_projection(gen) -> None:
    frames = _frames(gen.root, "000000")
    assert len(frames) == 6
    assert [c.name for c in frames[0].cameras] == list(CAMERAS)
    assert all((c.width, c.height) == (WIDTH, HEIGHT) for f in frames for c in f.cameras)
    assert _assert_depth_matches_dgp(gen.root, gen.scene_json["000000"], frames, min_support=20) == 18


def test_camera_and_frame_poses_are_the_known_vehicle_pose(gen) -> None:
    for k, frame in enumerate(_frames(gen.root, "000000")):
        T_wv = gen.vehicle_poses["000000"][k]
        T = frame.T_world_ego
        assert T.shape == (4, 4) and T.dtype == np.float64 and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0) and T[3].tolist() == [0, 0, 0, 1]
        # frame pose = LiDAR datum pose · inv(LiDAR extrinsic): the vehicle pose, not the LiDAR's
        np.testing.assert_allclose(T, T_wv, atol=1e-9)
        assert np.abs(T - T_wv @ gen.T_vehicle_lidar).max() > 0.1
        assert frame.warnings == []
        for cam in frame.cameras:
            np.testing.assert_allclose(cam.T_ego_cam, gen.T_vehicle_cam[cam.name], atol=1e-9)
            np.testing.assert_allclose(cam.T_world_ego, T_wv, atol=1e-9)
            np.testing.assert_allclose(cam.K, gen.K[cam.name], atol=1e-12)
        # LiDAR world points = T_world_vehicle · T_vehicle_lidar · p_sensor
        p = gen.lidar_points[("000000", k)]
        expected = p @ (T_wv @ gen.T_vehicle_lidar)[:3, :3].T + (T_wv @ gen.T_vehicle_lidar)[:3, 3]
        np.testing.assert_allclose(frame.load_points(), expected, atol=1e-9)


def test_sample_without_lidar_takes_the_frame_pose_from_a_camera_and_warns(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=2)
    path = fx.root / fx.scene_json["000000"]
    scene = json.loads(path.read_text())
    lidar_keys = {d["key"] for d in scene["data"] if "point_cloud" in d["datum"]}
    for s in scene["samples"]:
        s["datum_keys"] = [k for k in s["datum_keys"] if k not in lidar_keys]
    path.write_text(json.dumps(scene))
    f0, _ = _frames(fx.root, "000000")
    np.testing.assert_allclose(f0.T_world_ego, fx.vehicle_poses["000000"][0], atol=1e-9)
    assert f0.warnings == ["no point_cloud datum: frame pose taken from camera CAMERA_01"]
    with pytest.raises(DatasetError, match="no point_cloud datum"):
        f0.load_points()


def test_datum_names_match_calibration_names_case_insensitively(tmp_path: Path) -> None:
    lower = write_ddad_fixture(tmp_path / "lower", lowercase_datums=True)
    upper = write_ddad_fixture(tmp_path / "upper")
    a_frames, b_frames = _frames(lower.root, "000000"), _frames(upper.root, "000000")
    assert [c.name for c in a_frames[0].cameras] == ["camera_01", "camera_05", "camera_06"]
    for a, b in zip(a_frames, b_frames, strict=True):
        np.testing.assert_array_equal(a.load_points(), b.load_points())
        for ca, cb in zip(a.cameras, b.cameras, strict=True):
            np.testing.assert_array_equal(ca.T_world_cam, cb.T_world_cam)
            np.testing.assert_array_equal(ca.K, cb.K)
    # camera selection is case-insensitive too
    (sel,) = _frames(lower.root, "000000", cameras=["CAMERA_06", "Camera_01"], stride=6)
    assert [c.name for c in sel.cameras] == ["camera_06", "camera_01"]


def test_1e7_second_timestamps_give_10hz_samples_in_microseconds(gen) -> None:
    frames = _frames(gen.root, "000000")
    dt = np.diff([f.timestamp_us for f in frames])
    assert np.all(dt == 100_000), dt  # 0.1 s apart, not 1 s (µs reading) or 0.01 s
    for f in frames:
        for c in f.cameras:
            # camera datum id.timestamp equals its file stem (1e-7 s units) // 10
            assert c.timestamp_us == int(Path(c.image_path).stem) // 10
            assert 0 < c.timestamp_us - f.timestamp_us < 50_000
    assert 2019 == 1970 + frames[0].timestamp_us // 1_000_000 // 31_556_952  # May 2019, not 2463
    assert parse_dgp_timestamp("2463-05-15T00:38:58.203752Z") == 15569195938203752 // 10
    assert parse_dgp_timestamp("2463-05-15T01:38:58.203752+01:00") == 15569195938203752 // 10
    assert parse_dgp_timestamp("2463-05-15T00:38:58.2037529Z") == 15569195938203752 // 10
    assert parse_dgp_timestamp({"seconds": 15569195938, "nanos": 203752000}) == 15569195938203752 // 10
    with pytest.raises(ValueError):
        parse_dgp_timestamp("yesterday")


def test_stride_samples_every_kth_sample_and_default_is_2hz(gen) -> None:
    default = list(open_adapter("ddad", gen.root).frames("000000"))
    assert [(f.index, f.meta["sample_index"]) for f in default] == [(0, 0), (1, 5)]
    two = _frames(gen.root, "000000", stride=2)
    assert [(f.index, f.meta["sample_index"]) for f in two] == [(0, 0), (1, 2), (2, 4)]


# ---------------------------------------------------------------------------------------------
# Errors and dataset JSON


def test_missing_datum_file_names_the_file_while_other_scenes_enumerate(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", scenes=("000000", "000001", "000002"), samples=3)
    scene = json.loads((fx.root / fx.scene_json["000001"]).read_text())
    npz = next(d for d in scene["data"] if "point_cloud" in d["datum"] and d["id"]["index"] == "1")
    img = next(d for d in scene["data"] if d["id"]["name"] == "CAMERA_05" and d["id"]["index"] == "0")
    npz_path = fx.root / "000001" / npz["datum"]["point_cloud"]["filename"]
    img_path = fx.root / "000001" / img["datum"]["image"]["filename"]
    npz_path.unlink()
    img_path.unlink()
    (fx.root / fx.scene_json["000002"]).unlink()
    ad = open_adapter("ddad", fx.root, options={"stride": 1})
    assert [s.id for s in ad.scenes()] == ["000000", "000001", "000002"]
    f0, f1, f2 = ad.frames("000001")
    assert len(f0.load_points()) > 0 and len(f2.load_points()) > 0
    with pytest.raises(DatasetError, match=rf"000001/point_cloud/LIDAR/{npz_path.name}"):
        f1.load_points()
    assert f0.cameras[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(DatasetError, match=rf"000001/rgb/CAMERA_05/{img_path.name}"):
        f0.cameras[1].read_bytes()
    with pytest.raises(DatasetError, match=r"000002/scene_.*\.json"):
        list(ad.frames("000002"))
    assert all(len(f.load_points()) > 0 for f in ad.frames("000000"))


def test_splits_select_scene_splits_ids_and_default_lists_each_scene_once(gen, tmp_path: Path) -> None:
    scenes = open_adapter("ddad", gen.root).scenes()
    assert [(s.id, s.dataset, s.split) for s in scenes] == [("000000", "ddad", "train"), ("000001", "ddad", "train")]
    assert [(x.id, x.split) for x in open_adapter("ddad", gen.root, split="val").scenes()] == [("000001", "val")]
    with pytest.raises(DatasetError, match="split 'test' not in scene_splits"):
        open_adapter("ddad", gen.root, split="test").scenes()
    root = tmp_path / "versioned"
    shutil.copytree(gen.root, root)
    (root / "ddad.json").rename(root / "scene_dataset_v1.0.json")
    assert open_adapter("ddad", root, version="1.0").dataset_json.name == "scene_dataset_v1.0.json"
    assert open_adapter("ddad", root).dataset_json.name == "scene_dataset_v1.0.json"  # the only one
    with pytest.raises(DatasetError, match="scene_dataset_v2.0.json"):
        open_adapter("ddad", root, version="v2.0")


def test_point_cloud_npz_plain_structured_and_reordered_columns(tmp_path: Path) -> None:
    xyz = np.random.default_rng(0).normal(size=(50, 3))
    np.savez_compressed(tmp_path / "plain3.npz", data=xyz.astype(np.float32))
    np.testing.assert_allclose(load_point_cloud_npz(tmp_path / "plain3.npz"), xyz, rtol=1e-6)
    rec = np.zeros(50, dtype=[("INTENSITY", "f4"), ("X", "f8"), ("Y", "f8"), ("Z", "f8")])
    rec["X"], rec["Y"], rec["Z"] = xyz.T
    np.savez(tmp_path / "struct.npz", data=rec)
    np.testing.assert_array_equal(load_point_cloud_npz(tmp_path / "struct.npz"), xyz)
    np.savez(tmp_path / "ixyz.npz", data=np.c_[np.ones(50), xyz])
    np.testing.assert_array_equal(load_point_cloud_npz(tmp_path / "ixyz.npz", ["INTENSITY", "X", "Y", "Z"]), xyz)
    np.savez(tmp_path / "nokey.npz", points=xyz)
    with pytest.raises(DatasetError, match=r"nokey\.npz.*'data'"):
        load_point_cloud_npz(tmp_path / "nokey.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match=r"junk\.npz"):
        load_point_cloud_npz(tmp_path / "junk.npz")


def test_datum_path_escaping_the_root_is_refused_as_that_cameras_error(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=1)
    path = fx.root / fx.scene_json["000000"]
    scene = json.loads(path.read_text())
    for d in scene["data"]:
        if "image" in d["datum"]:
            d["datum"]["image"]["filename"] = "../../../../etc/passwd"
    path.write_text(json.dumps(scene))
    (frame,) = open_adapter("ddad", fx.root).frames("000000")  # a per-camera error, not a failed scene
    assert frame.cameras and all("escapes the dataset root" in c.error for c in frame.cameras)
    assert frame.error is None and len(frame.load_points()) > 0
    with pytest.raises(DatasetError):
        frame.cameras[0].read_bytes()  # never read


# ---------------------------------------------------------------------------------------------
# The adapter contract: registry, options, data identity


def test_registry_lists_ddad_with_description_and_needs() -> None:
    cls = get_adapter("ddad")
    assert cls is DdadAdapter
    assert cls.description and "ddad.json" in cls.needs


def test_unknown_option_is_refused_listing_the_known_ones(gen) -> None:
    assert not has_option("ddad", "sweeps")
    with pytest.raises(DatasetError, match=r"ddad has no option 'sweeps'; known options: stride .*cameras .*lidar"):
        open_adapter("ddad", gen.root, options={"sweeps": 1})


@pytest.mark.parametrize(
    "key, value, expect",
    [("stride", 0, "a positive integer"), ("stride", "x", "a positive integer"), ("cameras", [], "a list of names")],
)
def test_bad_option_value_is_a_one_line_dataset_error(gen, key, value, expect) -> None:
    with pytest.raises(DatasetError, match=rf"^ddad option {key}={re.escape(repr(value))}: expected {expect}"):
        open_adapter("ddad", gen.root, options={key: value})


def test_data_identity_survives_moving_the_root_and_changes_with_scene_or_calibration_json(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "a" / "ddad", scenes=("000000", "000001"), samples=2)
    before = open_adapter("ddad", fx.root).data_identity()
    assert before["files"] == 1 + 2 * 2  # dataset JSON + per scene: scene JSON and calibration JSON
    moved = tmp_path / "b" / "moved"
    shutil.move(str(fx.root), moved)
    assert open_adapter("ddad", moved).data_identity() == before
    calib = next((moved / "000001" / "calibration").glob("*.json"))
    calib.write_text(calib.read_text().replace('"skew": 0.0', '"skew": 0.5', 1))
    changed = open_adapter("ddad", moved).data_identity()
    assert changed["sha256"] != before["sha256"]
    scene = moved / fx.scene_json["000000"]
    scene.write_text(scene.read_text().replace("labelgen test scene", "edited"))
    assert open_adapter("ddad", moved).data_identity()["sha256"] != changed["sha256"]


def test_labelgen_build_on_the_generated_dataset_writes_valid_shards(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=6)
    out, shards = build_with_tiny_model(tmp_path, "ddad", fx.root)
    assert list(shards) == ["000000.parquet"]
    rows = shards["000000.parquet"]
    assert {(r["frame_index"], r["camera"]) for r in rows} == {(f, c) for f in (0, 1) for c in CAMERAS}
    assert all(r["error"] is None and r["dataset"] == "ddad" and r["split"] == "train" for r in rows)
    assert all(r["image_path"].startswith(f"000000/rgb/{r['camera']}/") for r in rows)
    for r in rows:
        T = np.reshape(r["frame_T_world_ego"], (4, 4))
        np.testing.assert_allclose(T, fx.vehicle_poses["000000"][5 * r["frame_index"]], atol=1e-9)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["images"] == 6 and manifest["totals"]["errors"] == 0


# ---------------------------------------------------------------------------------------------
# The real sample


@real
def test_real_sparse_depth_of_every_camera_equals_independent_world_pose_projection() -> None:
    frames = _frames(REAL, "scene_01")
    assert len(frames) == 3
    assert [c.name for c in frames[0].cameras] == ["CAMERA_01", "CAMERA_05", "CAMERA_06"]
    assert all((c.width, c.height) == (1936, 1216) for c in frames[0].cameras)
    assert _assert_depth_matches_dgp(REAL, REAL_SCENE_JSON, frames, min_support=500) == 9


@real
def test_real_camera_ego_pose_is_camera_pose_times_inverse_extrinsic_and_matches_lidar_pose() -> None:
    scene, data, calib = _scene_json(REAL, REAL_SCENE_JSON)
    (frame,) = open_adapter("ddad", REAL).frames("scene_01")
    lidar = next(data[k] for k in scene["samples"][0]["datum_keys"] if "point_cloud" in data[k]["datum"])
    T_WS = _T(lidar["datum"]["point_cloud"]["pose"])
    # DDAD's LiDAR extrinsic is the identity: the frame pose is the LiDAR datum pose
    np.testing.assert_allclose(frame.T_world_ego, T_WS, atol=1e-9)
    for cam in frame.cameras:
        ext = calib["extrinsics"][calib["names"].index(cam.name)]
        np.testing.assert_allclose(cam.T_ego_cam, _T(ext), atol=1e-12)
        # camera poses are the LiDAR pose times the extrinsic: the recovered vehicle pose agrees
        np.testing.assert_allclose(cam.T_world_ego, T_WS, atol=1e-5)


@real
def test_real_timestamps_are_10hz_in_2019() -> None:
    frames = _frames(REAL, "scene_01")
    dt = np.diff([f.timestamp_us for f in frames])
    assert np.all(np.abs(dt - 100_000) < 1_000), dt
    assert 2019 == 1970 + frames[0].timestamp_us // 1_000_000 // 31_556_952
    for f in frames:
        for c in f.cameras:
            assert c.timestamp_us == int(Path(c.image_path).stem) // 10
            assert 0 < c.timestamp_us - f.timestamp_us < 50_000


@real
def test_labelgen_build_on_the_sample_writes_valid_shards(tmp_path: Path) -> None:
    out, shards = build_with_tiny_model(tmp_path, "ddad", REAL, "--option", "stride=1")
    assert list(shards) == ["scene_01.parquet"]
    rows = shards["scene_01.parquet"]
    cams = ("CAMERA_01", "CAMERA_05", "CAMERA_06")
    assert {(r["frame_index"], r["camera"]) for r in rows} == {(f, c) for f in (0, 1, 2) for c in cams}
    assert all(r["error"] is None and r["dataset"] == "ddad" and r["split"] == "train" for r in rows)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["images"] == 9 and manifest["totals"]["errors"] == 0


def test_scene_ids_are_unique_or_an_error_naming_the_dataset_json(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", scenes=("000000", "000001"), samples=1)
    ds_path = fx.root / "ddad.json"
    ds = json.loads(ds_path.read_text())
    rel = fx.scene_json["000000"]
    ds["scene_splits"]["0"]["filenames"].append("./" + rel)  # the same file spelled differently: listed once
    ds_path.write_text(json.dumps(ds))
    assert [s.id for s in open_adapter("ddad", fx.root).scenes()] == ["000000", "000001"]
    # a second scene JSON in folder 000000 gets a suffixed id; a folder named like that suffix collides
    other = fx.root / "000000" / "scene_other.json"
    other.write_text((fx.root / rel).read_text())
    clash = fx.root / "000000_scene_other" / "scene_x.json"
    clash.parent.mkdir()
    clash.write_text((fx.root / rel).read_text())
    ds["scene_splits"]["0"]["filenames"] += ["000000_scene_other/scene_x.json", "000000/scene_other.json"]
    ds_path.write_text(json.dumps(ds))
    with pytest.raises(
        DatasetError, match=r"ddad\.json: scene_splits list .* both give the scene id '000000_scene_other'"
    ):
        open_adapter("ddad", fx.root).scenes()
