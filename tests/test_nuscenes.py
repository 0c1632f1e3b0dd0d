"""nuScenes adapter: enumeration, sweep aggregation, errors, and projection against the devkit.

The devkit comparison runs on the real keyframe in ``../shared/data/real/nuscenes`` and needs
``nuscenes-devkit`` (``pip install --no-deps nuscenes-devkit pyquaternion cachetools scikit-learn``);
it is skipped when either is missing. Everything else runs on a fixture written to ``tmp_path``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from labelgen.adapters import DatasetError, get_adapter, has_option, make_options, open_adapter
from labelgen.adapters.nuscenes import NuScenesAdapter
from labelgen.geometry import project_world_points

REAL = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "nuscenes").resolve()
DEVKIT_CAMS = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]


def _adapter(root: Path, **options) -> NuScenesAdapter:
    return open_adapter("nuscenes", root, options=options)


def _real_root() -> Path:
    if not (REAL / "v1.0-mini" / "sample_data.json").is_file():
        pytest.skip(f"real nuScenes sample not found at {REAL} (expected v1.0-mini/ and samples/)")
    return REAL


# --------------------------------------------------------------------------------------------
# Fixture: 3 keyframes (2 Hz), two LiDAR sweeps between keyframes, moving + turning ego.

T0 = 1_600_000_000_000_000
KEY_DT = 500_000  # 2 Hz
SWEEP_OFFSETS = (-100_000, -50_000)  # two non-key sweeps before each keyframe (after the first)


def _yaw_quat(theta: float) -> list[float]:
    return [math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]


def _ego(t_us: int) -> tuple[list[float], float]:
    """Hand-made trajectory: 10 m/s along x, drifting in y, yawing 0.2 rad/s."""
    s = (t_us - T0) * 1e-6
    return [100.0 + 10.0 * s, 50.0 + 0.5 * s, 0.0], 0.3 + 0.2 * s


LIDAR_CS = {"translation": [0.9, 0.0, 1.8], "yaw": math.pi / 2}  # lidar x right, y forward: yaw 90 deg
CAM_CS = {
    "CAM_FRONT": ([1.7, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5]),  # OpenCV camera looking along ego +x
    "CAM_BACK": ([-1.0, 0.0, 1.5], [0.5, 0.5, 0.5, 0.5]),
    "CAM_AUX": ([0.0, 0.5, 1.6], [0.5, -0.5, 0.5, -0.5]),
}


def _sweep_points(k: int) -> np.ndarray:
    """Points of LiDAR sweep k (sensor frame), incl. the ego's own returns near the sensor."""
    rng = np.random.default_rng(k)
    r, a = rng.uniform(3, 30, size=20), rng.uniform(-np.pi, np.pi, size=20)  # never inside the 1 m square
    far = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.5, 2.0, size=20)], axis=1)
    close = np.array(
        [
            [0.9, 0.9, 0.1],  # inside the 1 m square: removed from previous sweeps
            [-0.5, 0.2, 0.0],  # inside
            [0.9, 1.1, 0.0],  # |y| >= 1: kept (square, not circle: |p| = 1.42 m)
            [1.1, -0.5, 0.0],  # |x| >= 1: kept
        ]
    )
    return np.concatenate([far, close]).astype(np.float32)


def _write_fixture(root: Path, version: str = "v1.0-mini") -> dict:
    tables: dict[str, list] = {t: [] for t in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor")}
    tables["ego_pose"] = []
    tables["log"] = [{"token": "log0", "logfile": "fixture", "vehicle": "v", "date_captured": "", "location": "x"}]
    for ch, mod in [("LIDAR_TOP", "lidar"), ("CAM_AUX", "camera"), ("CAM_BACK", "camera"), ("CAM_FRONT", "camera")]:
        tables["sensor"].append({"token": f"sensor_{ch}", "channel": ch, "modality": mod})
    tables["calibrated_sensor"].append(
        {
            "token": "cs_LIDAR_TOP",
            "sensor_token": "sensor_LIDAR_TOP",
            "translation": LIDAR_CS["translation"],
            "rotation": _yaw_quat(LIDAR_CS["yaw"]),
            "camera_intrinsic": [],
        }
    )
    K = [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]]
    for ch, (t, q) in CAM_CS.items():
        tables["calibrated_sensor"].append(
            {
                "token": f"cs_{ch}",
                "sensor_token": f"sensor_{ch}",
                "translation": t,
                "rotation": q,
                "camera_intrinsic": K,
            }
        )

    def pose(tok: str, t_us: int) -> str:
        tr, yaw = _ego(t_us)
        tables["ego_pose"].append({"token": tok, "timestamp": t_us, "translation": tr, "rotation": _yaw_quat(yaw)})
        return tok

    n = 3
    sample_tokens = [f"sample{i}" for i in range(n)]
    lidar_chain: list[dict] = []  # time-ordered LiDAR sample_data
    sweep_id = 0
    points: dict[str, np.ndarray] = {}
    for i, st in enumerate(sample_tokens):
        t_key = T0 + i * KEY_DT
        offsets = SWEEP_OFFSETS if i > 0 else ()
        for off in offsets:
            tok = f"lidar_sweep{sweep_id}"
            lidar_chain.append({"token": tok, "t": t_key + off, "key": False, "sample": st})
            sweep_id += 1
        lidar_chain.append({"token": f"lidar_key{i}", "t": t_key, "key": True, "sample": st})
        tables["sample"].append(
            {
                "token": st,
                "timestamp": t_key,
                "scene_token": "scene0",
                "prev": sample_tokens[i - 1] if i > 0 else "",
                "next": sample_tokens[i + 1] if i < n - 1 else "",
            }
        )
        for j, ch in enumerate(CAM_CS):
            t_cam = t_key - 30_000 + 7_000 * j  # cameras fire before/around the LiDAR keyframe
            rel = f"samples/{ch}/fixture__{ch}__{t_cam}.jpg"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(b"\xff\xd8\xff fake jpeg " + ch.encode())
            tables["sample_data"].append(
                {
                    "token": f"{ch}_{i}",
                    "sample_token": st,
                    "ego_pose_token": pose(f"ep_{ch}_{i}", t_cam),
                    "calibrated_sensor_token": f"cs_{ch}",
                    "timestamp": t_cam,
                    "fileformat": "jpg",
                    "is_key_frame": True,
                    "height": 900,
                    "width": 1600,
                    "filename": rel,
                    "prev": "",
                    "next": "",
                }
            )
        # A non-keyframe camera image that must not show up among the frame's cameras.
        tables["sample_data"].append(
            {
                "token": f"CAM_FRONT_sweep_{i}",
                "sample_token": st,
                "ego_pose_token": pose(f"ep_CAM_FRONT_sweep_{i}", t_key + 80_000),
                "calibrated_sensor_token": "cs_CAM_FRONT",
                "timestamp": t_key + 80_000,
                "fileformat": "jpg",
                "is_key_frame": False,
                "height": 900,
                "width": 1600,
                "filename": f"sweeps/CAM_FRONT/fixture__CAM_FRONT__{t_key + 80_000}.jpg",
                "prev": "",
                "next": "",
            }
        )
    for k, rec in enumerate(lidar_chain):
        folder = "samples" if rec["key"] else "sweeps"
        rel = f"{folder}/LIDAR_TOP/fixture__LIDAR_TOP__{rec['t']}.pcd.bin"
        pts = _sweep_points(k)
        blob = np.concatenate([pts, np.zeros((len(pts), 2), np.float32)], axis=1)  # + intensity, ring
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        blob.astype("<f4").tofile(root / rel)
        points[rec["token"]] = pts
        tables["sample_data"].append(
            {
                "token": rec["token"],
                "sample_token": rec["sample"],
                "ego_pose_token": pose(f"ep_{rec['token']}", rec["t"]),
                "calibrated_sensor_token": "cs_LIDAR_TOP",
                "timestamp": rec["t"],
                "fileformat": "pcd",
                "is_key_frame": rec["key"],
                "height": 0,
                "width": 0,
                "filename": rel,
                "prev": lidar_chain[k - 1]["token"] if k > 0 else "",
                "next": lidar_chain[k + 1]["token"] if k + 1 < len(lidar_chain) else "",
            }
        )
    tables["scene"].append(
        {
            "token": "scene0",
            "log_token": "log0",
            "nbr_samples": n,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "name": "scene-0001",
            "description": "fixture",
        }
    )
    # Samples listed out of time order: enumeration must follow first_sample_token / next.
    tables["sample"] = tables["sample"][::-1]
    (root / version).mkdir(parents=True)
    for name, recs in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(recs))
    return {"points": points, "chain": lidar_chain}


def _hand_world(pts: np.ndarray, t_us: int) -> np.ndarray:
    """Sensor -> world by hand: yaw rotations written out with cos/sin (independent of geometry.py)."""

    def rz(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    p_ego = pts.astype(np.float64) @ rz(LIDAR_CS["yaw"]).T + np.array(LIDAR_CS["translation"])
    tr, yaw = _ego(t_us)
    return p_ego @ rz(yaw).T + np.array(tr)


@pytest.fixture
def fixture_root(tmp_path: Path) -> tuple[Path, dict]:
    info = _write_fixture(tmp_path)
    return tmp_path, info


# --------------------------------------------------------------------------------------------
# Enumeration


def test_registry_returns_the_nuscenes_adapter() -> None:
    cls = get_adapter("nuscenes")
    assert cls is NuScenesAdapter
    assert cls.name == "nuscenes" and cls.description and cls.needs


def test_scenes_list_name_version_and_counts(fixture_root) -> None:
    root, _ = fixture_root
    scenes = NuScenesAdapter(root).scenes()
    assert len(scenes) == 1
    s = scenes[0]
    assert (s.id, s.dataset, s.split, s.num_frames, s.num_images) == ("scene-0001", "nuscenes", "v1.0-mini", 3, 9)


def test_any_v1_table_folder_is_accepted_as_version(tmp_path: Path) -> None:
    _write_fixture(tmp_path, version="v1.0-trainval")
    scenes = NuScenesAdapter(tmp_path, version="v1.0-trainval").scenes()
    assert scenes[0].split == "v1.0-trainval"
    with pytest.raises(DatasetError, match="not a v1.0"):
        NuScenesAdapter(tmp_path, version="../v1.0-trainval")


def test_keyframes_are_enumerated_at_2hz_following_next(fixture_root) -> None:
    root, _ = fixture_root
    frames = list(NuScenesAdapter(root).frames("scene-0001"))
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.meta["sample_token"] for f in frames] == ["sample0", "sample1", "sample2"]
    assert np.all(np.diff([f.timestamp_us for f in frames]) == KEY_DT)
    assert [f.meta["lidar_token"] for f in frames] == ["lidar_key0", "lidar_key1", "lidar_key2"]


def test_cameras_are_keyframes_in_devkit_order_then_extras(fixture_root) -> None:
    root, _ = fixture_root
    frame = list(NuScenesAdapter(root).frames("scene-0001"))[1]
    # devkit channels first (CAM_FRONT before CAM_BACK), extra channels after, sorted; no sweep images
    assert [c.name for c in frame.cameras] == ["CAM_FRONT", "CAM_BACK", "CAM_AUX"]
    for j, cam in enumerate(frame.cameras):
        t_cam = T0 + KEY_DT - 30_000 + 7_000 * j
        assert cam.timestamp_us == t_cam
        assert (cam.width, cam.height) == (1600, 900)
        assert cam.image_path == f"samples/{cam.name}/fixture__{cam.name}__{t_cam}.jpg"
        assert cam.read_bytes().endswith(cam.name.encode())
        assert cam.distortion is None
        np.testing.assert_array_equal(cam.K, [[1000, 0, 800], [0, 1000, 450], [0, 0, 1]])
        # T_world_ego is the pose at the camera's own timestamp, not at the LiDAR's
        tr, yaw = _ego(t_cam)
        np.testing.assert_allclose(cam.T_world_ego[:3, 3], tr, atol=1e-12)
        assert math.isclose(math.atan2(cam.T_world_ego[1, 0], cam.T_world_ego[0, 0]), yaw, abs_tol=1e-12)
        np.testing.assert_allclose(cam.T_ego_cam[:3, 3], CAM_CS[cam.name][0], atol=1e-12)
    # CAM_FRONT rotation (0.5,-0.5,0.5,-0.5) maps the OpenCV optical axis (z) to ego +x
    np.testing.assert_allclose(frame.cameras[0].T_ego_cam[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_keyframe_points_are_world_frame_without_close_point_removal(fixture_root) -> None:
    root, info = fixture_root
    frame = list(NuScenesAdapter(root).frames("scene-0001"))[1]
    pts = frame.load_points()
    raw = info["points"]["lidar_key1"]
    assert pts.dtype == np.float64 and pts.shape == (len(raw), 3)
    np.testing.assert_allclose(pts, _hand_world(raw, T0 + KEY_DT), atol=1e-9)


def test_two_previous_sweeps_are_ego_motion_compensated_through_the_world(fixture_root) -> None:
    root, info = fixture_root
    adapter = _adapter(root, sweeps=2)
    frame = list(adapter.frames("scene-0001"))[2]
    pts = frame.load_points()
    t_key = T0 + 2 * KEY_DT
    expected, lags = [], []
    # keyframe first (all points), then the previous sweeps newest first, close points removed
    for tok, t in [("lidar_key2", t_key), ("lidar_sweep3", t_key - 50_000), ("lidar_sweep2", t_key - 100_000)]:
        raw = info["points"][tok].astype(np.float64)
        if tok != "lidar_key2":
            raw = raw[~((np.abs(raw[:, 0]) < 1.0) & (np.abs(raw[:, 1]) < 1.0))]
            assert len(raw) == len(info["points"][tok]) - 2  # exactly the two points inside the square
        expected.append(_hand_world(raw, t))
        lags.append(np.full(len(raw), t_key - t))
    np.testing.assert_allclose(pts, np.concatenate(expected), atol=1e-9)
    pts2, lag = adapter.lidar_points("lidar_key2")
    np.testing.assert_array_equal(pts2, pts)
    np.testing.assert_array_equal(lag, np.concatenate(lags))
    # The ego moved 1 m between the sweeps: using the keyframe pose for every sweep would be wrong.
    wrong = _hand_world(info["points"]["lidar_sweep2"][:20], t_key)
    assert np.abs(pts[-22:-2] - wrong).max() > 0.5


def test_sweep_aggregation_stops_at_the_start_of_the_chain(fixture_root) -> None:
    root, info = fixture_root
    pts, lag = _adapter(root, sweeps=10).lidar_points("lidar_key1")
    # key1 <- sweep1 <- sweep0 <- key0, then prev is empty
    n_prev = 3 * (len(info["points"]["lidar_key0"]) - 2)
    assert len(pts) == len(info["points"]["lidar_key1"]) + n_prev
    assert lag.max() == KEY_DT


def test_remove_close_zero_keeps_every_point(fixture_root) -> None:
    root, info = fixture_root
    pts, _ = _adapter(root, sweeps=2, remove_close_m=0.0).lidar_points("lidar_key1")
    assert len(pts) == 3 * len(info["points"]["lidar_key1"])


def test_frame_pose_is_the_ego_pose_of_the_keyframe_lidar(fixture_root) -> None:
    root, _ = fixture_root
    for i, frame in enumerate(NuScenesAdapter(root).frames("scene-0001")):
        T = frame.T_world_ego
        assert T.shape == (4, 4) and T.dtype == np.float64 and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0) and T[3].tolist() == [0, 0, 0, 1]
        tr, yaw = _ego(T0 + i * KEY_DT)  # the LiDAR keyframe's timestamp, not a camera's
        np.testing.assert_allclose(T[:3, 3], tr, atol=1e-12)
        assert math.isclose(math.atan2(T[1, 0], T[0, 0]), yaw, abs_tol=1e-12)
        assert all(np.abs(c.T_world_ego - T).max() > 1e-3 for c in frame.cameras)
        assert frame.warnings == []


def test_broken_keyframe_ego_pose_is_a_frame_error_with_an_identity_placeholder_pose(fixture_root) -> None:
    root, _ = fixture_root
    path = root / "v1.0-mini" / "sample_data.json"
    records = json.loads(path.read_text())
    for rec in records:
        if rec["token"] == "lidar_key1":
            rec["ego_pose_token"] = "no-such-pose"
    path.write_text(json.dumps(records))
    f0, f1, _ = NuScenesAdapter(root).frames("scene-0001")
    assert f0.T_world_ego is not None and f0.error is None
    np.testing.assert_array_equal(f1.T_world_ego, np.eye(4))  # finite placeholder, never None/NaN
    assert "ego_pose.json: no record with token 'no-such-pose'" in f1.error and "lidar_key1" in f1.error
    with pytest.raises(DatasetError, match="no-such-pose"):
        f1.load_points()


# --------------------------------------------------------------------------------------------
# Options and data identity


def test_unknown_option_is_refused_listing_the_known_ones(fixture_root) -> None:
    root, _ = fixture_root
    with pytest.raises(DatasetError, match=r"nuscenes has no option 'stride'; known options: sweeps \(int >= 0"):
        open_adapter("nuscenes", root, options={"stride": 5})
    assert has_option("nuscenes", "sweeps") and has_option(NuScenesAdapter, "remove_close_m")


@pytest.mark.parametrize(
    "key, value, expect",
    [
        ("sweeps", "abc", "nuscenes option sweeps='abc': expected an integer"),
        ("sweeps", -1, "nuscenes option sweeps=-1: expected an integer >= 0"),
        ("sweeps", 1.5, "nuscenes option sweeps=1.5: expected an integer"),
        ("remove_close_m", "near", "nuscenes option remove_close_m='near': expected a number >= 0"),
        ("remove_close_m", -0.5, "nuscenes option remove_close_m=-0.5: expected a number >= 0"),
    ],
)
def test_bad_option_value_is_a_one_line_dataset_error(fixture_root, key, value, expect) -> None:
    root, _ = fixture_root
    with pytest.raises(DatasetError) as info:
        open_adapter("nuscenes", root, options={key: value})
    assert str(info.value).startswith(expect) and "\n" not in str(info.value)


def test_options_from_cli_strings_and_effective_options(fixture_root) -> None:
    root, _ = fixture_root
    assert make_options("nuscenes", {"sweeps": "3", "remove_close_m": "0.5"}) == NuScenesAdapter.Options(3, 0.5)
    adapter = _adapter(root, sweeps="2")
    assert adapter.sweeps == 2
    assert adapter.effective_options() == {"sweeps": 2, "remove_close_m": 1.0, "rate_hz": 2.0}
    assert NuScenesAdapter(root).effective_options() == {"sweeps": 0, "remove_close_m": 1.0, "rate_hz": 2.0}
    with pytest.raises(TypeError, match="open_adapter"):
        NuScenesAdapter(root, options={"sweeps": 2})


def test_data_identity_survives_moving_the_root_and_changes_with_a_table(tmp_path: Path) -> None:
    _write_fixture(tmp_path / "a")
    before = NuScenesAdapter(tmp_path / "a").data_identity()
    assert before["dataset"] == "nuscenes" and before["files"] == 7 and len(before["sha256"]) == 64
    (tmp_path / "a").rename(tmp_path / "b")
    assert NuScenesAdapter(tmp_path / "b").data_identity() == before
    # sensor blobs are not part of it; tables are
    blob = next((tmp_path / "b" / "samples" / "CAM_FRONT").glob("*.jpg"))
    blob.write_bytes(b"\xff\xd8\xff other")
    assert NuScenesAdapter(tmp_path / "b").data_identity() == before
    ego = tmp_path / "b" / "v1.0-mini" / "ego_pose.json"
    ego.write_text(ego.read_text().replace('"translation": [100.0', '"translation": [100.5', 1))
    assert NuScenesAdapter(tmp_path / "b").data_identity()["sha256"] != before["sha256"]


# --------------------------------------------------------------------------------------------
# Errors


def test_missing_table_names_the_file_and_the_root(fixture_root) -> None:
    root, _ = fixture_root
    (root / "v1.0-mini" / "sample_data.json").unlink()
    with pytest.raises(DatasetError, match=r"v1\.0-mini/sample_data\.json not found: is --root the nuScenes root"):
        NuScenesAdapter(root)


def test_wrong_version_folder_is_a_missing_table(fixture_root) -> None:
    root, _ = fixture_root
    with pytest.raises(DatasetError, match=r"v1\.0-trainval/.*\.json not found.*containing v1\.0-trainval/"):
        NuScenesAdapter(root, version="v1.0-trainval")


def test_malformed_json_names_the_file(fixture_root) -> None:
    root, _ = fixture_root
    path = root / "v1.0-mini" / "sample.json"
    path.write_text('[{"token": "sample0", ')
    adapter = NuScenesAdapter(root)
    with pytest.raises(DatasetError, match=r"sample\.json: malformed JSON"):
        list(adapter.frames("scene-0001"))


def test_record_without_required_field_names_table_and_field(fixture_root) -> None:
    root, _ = fixture_root
    path = root / "v1.0-mini" / "ego_pose.json"
    recs = json.loads(path.read_text())
    del recs[3]["rotation"]
    path.write_text(json.dumps(recs))
    with pytest.raises(DatasetError, match=r"ego_pose\.json: record 3 lacks field\(s\) \['rotation'\]"):
        list(NuScenesAdapter(root).frames("scene-0001"))


def test_missing_lidar_blob_is_a_lazy_per_frame_error_naming_the_path(fixture_root) -> None:
    root, _ = fixture_root
    blob = next((root / "samples" / "LIDAR_TOP").glob(f"*__{T0 + KEY_DT}.pcd.bin"))
    blob.unlink()
    frames = list(NuScenesAdapter(root).frames("scene-0001"))  # enumeration still works
    assert len(frames) == 3
    frames[0].load_points()
    with pytest.raises(DatasetError, match=str(blob.resolve()).replace("+", r"\+") + ": LiDAR file not found"):
        frames[1].load_points()


def test_missing_image_is_a_lazy_per_image_error(fixture_root) -> None:
    root, _ = fixture_root
    frame = next(NuScenesAdapter(root).frames("scene-0001"))
    (root / frame.cameras[0].image_path).unlink()
    with pytest.raises(DatasetError, match="image not found"):
        frame.cameras[0].read_bytes()
    frame.cameras[1].read_bytes()


def test_truncated_lidar_blob_says_five_float32_per_point(fixture_root) -> None:
    root, _ = fixture_root
    blob = next((root / "samples" / "LIDAR_TOP").glob(f"*__{T0}.pcd.bin"))
    blob.write_bytes(blob.read_bytes()[:-8])  # a multiple of 4 but not of 20
    frame = next(NuScenesAdapter(root).frames("scene-0001"))
    with pytest.raises(DatasetError, match=r"not a multiple of 20; a nuScenes \.pcd\.bin holds 5 float32 per point"):
        frame.load_points()


def test_filename_escaping_the_root_is_refused(fixture_root) -> None:
    root, _ = fixture_root
    secret = root.parent / "secret.pcd.bin"
    np.zeros((4, 5), np.float32).tofile(secret)
    path = root / "v1.0-mini" / "sample_data.json"
    recs = json.loads(path.read_text())
    for r in recs:
        if r["token"] in ("lidar_key0", "CAM_FRONT_0"):
            r["filename"] = f"../{root.name}/../secret.pcd.bin"
    path.write_text(json.dumps(recs))
    frame = next(NuScenesAdapter(root).frames("scene-0001"))
    with pytest.raises(DatasetError, match="escapes the dataset root"):
        frame.load_points()
    with pytest.raises(DatasetError, match="escapes the dataset root"):
        frame.cameras[0].read_bytes()


def test_unknown_scene_lists_known_ones(fixture_root) -> None:
    root, _ = fixture_root
    with pytest.raises(DatasetError, match=r"scene 'scene-9999' not in .*scene-0001"):
        list(NuScenesAdapter(root).frames("scene-9999"))


# --------------------------------------------------------------------------------------------
# Real data and the devkit


def test_real_keyframe_has_six_1600x900_cameras_in_devkit_order() -> None:
    adapter = NuScenesAdapter(_real_root())
    (scene,) = adapter.scenes()
    frames = list(adapter.frames(scene.id))
    assert (scene.num_frames, scene.num_images, len(frames)) == (1, 6, 1)
    cams = frames[0].cameras
    assert [c.name for c in cams] == DEVKIT_CAMS
    assert all((c.width, c.height) == (1600, 900) for c in cams)
    assert all(c.read_bytes()[:3] == b"\xff\xd8\xff" for c in cams)
    pts = frames[0].load_points()
    assert pts.shape == (34688, 3)  # 693760 bytes / 20
    # the frame pose is the ego_pose record of the keyframe LIDAR_TOP sample_data, read by hand
    tables = {t: json.loads((REAL / "v1.0-mini" / f"{t}.json").read_text()) for t in ("sample_data", "ego_pose")}
    sd = next(r for r in tables["sample_data"] if r["token"] == frames[0].meta["lidar_token"])
    ep = next(r for r in tables["ego_pose"] if r["token"] == sd["ego_pose_token"])
    w, x, y, z = ep["rotation"]
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(frames[0].T_world_ego[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(frames[0].T_world_ego[:3, 3], ep["translation"], atol=1e-12)


def _devkit_projection(monkeypatch, nusc, sample: dict, channel: str, as_float64: bool):
    """Run the devkit's map_pointcloud_to_image, recovering which raw points it kept.

    The devkit loads the cloud with ``LidarPointCloud.from_file`` and transforms it in place; we
    wrap that loader to write each point's index into the intensity row (untouched by the
    transforms) and to keep a handle on the object. Optionally the cloud is cast to float64, which
    runs the devkit's exact algorithm without its float32 rounding after every step.
    """
    import nuscenes.nuscenes as nsmod
    from nuscenes.utils.geometry_utils import view_points

    captured = []
    original = nsmod.LidarPointCloud.from_file

    def from_file(file_name: str):
        pc = original(file_name)
        pc.points[3] = np.arange(pc.points.shape[1])
        if as_float64:
            pc.points = pc.points.astype(np.float64)
        captured.append(pc)
        return pc

    monkeypatch.setattr(nsmod.LidarPointCloud, "from_file", from_file)
    points, coloring, im = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"][channel])
    monkeypatch.setattr(nsmod.LidarPointCloud, "from_file", original)
    (pc,) = captured
    # Rebuild the devkit's mask on its own camera-frame points, and check it reproduces its output.
    cs = nusc.get("calibrated_sensor", nusc.get("sample_data", sample["data"][channel])["calibrated_sensor_token"])
    uv = view_points(pc.points[:3], np.array(cs["camera_intrinsic"]), normalize=True)
    depth = pc.points[2]
    W, H = im.size
    mask = (depth > 1.0) & (uv[0] > 1) & (uv[0] < W - 1) & (uv[1] > 1) & (uv[1] < H - 1)
    np.testing.assert_array_equal(uv[:2, mask], points[:2])
    np.testing.assert_array_equal(depth[mask], coloring)
    return pc.points[3, mask].astype(np.int64), points[0], points[1], coloring


@pytest.mark.parametrize(
    "as_float64, px_tol, m_tol",
    [
        # The devkit's algorithm in float64: labelgen must agree to 1e-3 px / 1e-4 m (it does to ~1e-10).
        (True, 1e-3, 1e-4),
        # The devkit as shipped rounds to float32 after each step, at world coordinates of ~1200 m
        # (float32 spacing 1.2e-4 m): a ~6e-5 m error seen from 1-2 m away is ~0.02 px at f = 1266.
        (False, 0.05, 1e-4),
    ],
    ids=["devkit-float64", "devkit-native-float32"],
)
def test_projection_matches_devkit_map_pointcloud_to_image(monkeypatch, as_float64, px_tol, m_tol) -> None:
    root = _real_root()
    pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed (pip install --no-deps nuscenes-devkit)")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)
    sample = nusc.sample[0]
    frame = next(NuScenesAdapter(root).frames(NuScenesAdapter(root).scenes()[0].id))
    assert frame.meta["sample_token"] == sample["token"]
    points = frame.load_points()
    for cam in frame.cameras:
        idx_dev, u_dev, v_dev, z_dev = _devkit_projection(monkeypatch, nusc, sample, cam.name, as_float64)
        assert len(idx_dev) > 2000, cam.name
        u, v, z, idx = project_world_points(points, cam.K, cam.T_world_cam, cam.width, cam.height, None, 1.0)
        row_of = np.full(len(points), -1)
        row_of[idx] = np.arange(len(idx))
        rows = row_of[idx_dev]
        assert np.all(rows >= 0), f"{cam.name}: devkit keeps points labelgen drops"
        np.testing.assert_allclose(u[rows], u_dev, rtol=0, atol=px_tol, err_msg=cam.name)
        np.testing.assert_allclose(v[rows], v_dev, rtol=0, atol=px_tol, err_msg=cam.name)
        np.testing.assert_allclose(z[rows], z_dev, rtol=0, atol=m_tol, err_msg=cam.name)
        # Same point set under the devkit's rule (strict 1-px margin, depth > 1 m), up to points
        # within the tolerance of that border.
        ours = (z > 1) & (u > 1) & (u < cam.width - 1) & (v > 1) & (v < cam.height - 1)
        differ = np.setxor1d(idx[ours], idx_dev)
        if len(differ):
            r = row_of[differ]
            edge = np.minimum.reduce([np.abs(u[r] - 1), np.abs(u[r] - cam.width + 1), np.abs(v[r] - 1)])
            edge = np.minimum(edge, np.abs(v[r] - cam.height + 1))
            assert np.all(edge < px_tol), f"{cam.name}: point sets differ away from the border"


def test_two_scenes_with_the_same_name_are_an_error_naming_the_table(fixture_root) -> None:
    root, _ = fixture_root
    path = root / "v1.0-mini" / "scene.json"
    scenes = json.loads(path.read_text())
    path.write_text(json.dumps([*scenes, {**scenes[0], "token": "scene_dup"}]))
    with pytest.raises(
        DatasetError, match=r"scene\.json: two scene records are named 'scene-0001' \(tokens scene0 and scene_dup\)"
    ):
        NuScenesAdapter(root).scenes()
