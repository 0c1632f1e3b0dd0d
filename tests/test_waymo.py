"""Waymo Open Dataset v2 adapter: range images, cameras, sampling, dtype drift, lazy reads, build."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from conftest import build_with_tiny_model  # noqa: E402
from waymo_fixture import WALL_M, write_waymo_fixture  # noqa: E402

from labelgen.adapters import DatasetError, get_adapter, has_option, make_options, open_adapter  # noqa: E402
from labelgen.adapters import waymo as waymo_mod  # noqa: E402
from labelgen.adapters.waymo import (  # noqa: E402
    T_WAYMOCAM_OPENCV,
    beam_inclinations,
    pixel_pose_matrices,
    project_rolling_shutter,
    range_image_to_vehicle_points,
    range_image_to_world_points,
)
from labelgen.geometry import project_world_points  # noqa: E402

REAL = (Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "waymo_v2").resolve()
REAL_SEGMENT = "10023947602400723454_1120_000_1140_000"


@pytest.fixture(scope="module")
def fixture64(tmp_path_factory):
    return write_waymo_fixture(tmp_path_factory.mktemp("waymo64"), frames=10)


def _adapter(root, split=None, **options):
    return open_adapter("waymo", root, split=split, options=options)


def _frames(fx, **options):
    return list(_adapter(fx.root, **options).frames(fx.segment))


def _on_box(points: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest of the fixture box's planes (ground and 4 walls)."""
    d = np.stack([np.abs(points[:, 2]), np.abs(np.abs(points[:, 0]) - WALL_M), np.abs(np.abs(points[:, 1]) - WALL_M)])
    return d.min(axis=0)


# ---- range images ----------------------------------------------------------------------------


def test_range_image_column_and_row_match_hand_computed_point():
    # W = 8: column 3 has azimuth ((8 - 3 - 0.5) / 8 * 2 - 1) * pi = pi / 8; row 1 of the reversed
    # inclinations [0.2, 0.0, -0.1] is 0.0 (horizontal).
    image = np.zeros((3, 8))
    image[1, 3] = 10.0
    incl = beam_inclinations(3, 0.0, 0.0, [-0.1, 0.0, 0.2])
    np.testing.assert_allclose(incl, [0.2, 0.0, -0.1])
    pts = range_image_to_vehicle_points(image, np.eye(4), incl)
    np.testing.assert_allclose(pts, [[10 * math.cos(math.pi / 8), 10 * math.sin(math.pi / 8), 0.0]], atol=1e-12)
    # A yawed extrinsic: the azimuth correction cancels the yaw, so the ray keeps pointing the
    # same way in the vehicle frame and only the translation is added.
    yaw = 0.4
    E = np.eye(4)
    E[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    E[:3, 3] = [1.0, 2.0, 3.0]
    pts_yawed = range_image_to_vehicle_points(image, E, incl)
    np.testing.assert_allclose(pts_yawed, pts + [1.0, 2.0, 3.0], atol=1e-12)


def test_uniform_inclination_fallback_uses_bin_centres_reversed():
    incl = beam_inclinations(4, -1.0, 1.0, None)
    np.testing.assert_allclose(incl, [0.75, 0.25, -0.25, -0.75])
    np.testing.assert_allclose(beam_inclinations(4, -1.0, 1.0, []), incl)
    with pytest.raises(ValueError):
        beam_inclinations(4, -1.0, 1.0, [0.1, 0.2])


def test_pixel_pose_rotation_is_rz_ry_rx():
    roll, pitch, yaw = 0.3, -0.2, 1.1

    def rot(axis, a):
        c, s = math.cos(a), math.sin(a)
        return {
            "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
        }[axis]

    T = pixel_pose_matrices(np.array([[[roll, pitch, yaw, 4.0, 5.0, 6.0]]]))[0, 0]
    np.testing.assert_allclose(T[:3, :3], rot("z", yaw) @ rot("y", pitch) @ rot("x", roll), atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [4.0, 5.0, 6.0])


@pytest.mark.parametrize("laser", ["TOP", "FRONT"])
@pytest.mark.parametrize("returns", [(1,), (1, 2)])
def test_adapter_recovers_known_world_points(fixture64, laser, returns):
    frames = _frames(fixture64, lasers=[laser], returns=returns)
    assert len(frames) == 2
    for frame in frames:
        points = frame.load_points()
        expected = np.concatenate([fixture64.points_world[(frame.timestamp_us, laser, r)] for r in returns])
        assert points.shape == expected.shape and points.dtype == np.float64
        np.testing.assert_allclose(points, expected, rtol=0, atol=1e-6)
        if returns == (1,):
            assert _on_box(points).max() < 1e-5  # returns land on the fixture's known planes


def test_top_pixel_poses_are_not_the_frame_pose_and_matter(fixture64):
    """The TOP sweep is ego-motion compensated per pixel; using the frame pose instead is off by decimetres."""
    ts = fixture64.frame_timestamps[0]
    lidar = pq.read_table(
        fixture64.root / "lidar" / f"{fixture64.segment}.parquet", filters=[("key.frame_timestamp_micros", "=", ts)]
    )
    top = lidar.to_pylist()[0]
    assert top["key.laser_name"] == 1
    image = np.array(top["[LiDARComponent].range_image_return1.values"]).reshape(
        top["[LiDARComponent].range_image_return1.shape"]
    )
    pose_tab = pq.read_table(
        fixture64.root / "lidar_pose" / f"{fixture64.segment}.parquet",
        filters=[("key.frame_timestamp_micros", "=", ts)],
    )
    pose_row = pose_tab.to_pylist()[0]
    pose_img = np.array(pose_row["[LiDARPoseComponent].range_image_return1.values"]).reshape(
        image.shape[0], image.shape[1], 6
    )
    calib = pq.read_table(fixture64.root / "lidar_calibration" / f"{fixture64.segment}.parquet").to_pylist()[0]
    E = np.array(calib["[LiDARCalibrationComponent].extrinsic.transform"]).reshape(4, 4)
    incl = beam_inclinations(image.shape[0], 0, 0, calib["[LiDARCalibrationComponent].beam_inclination.values"])
    T_frame = fixture64.vehicle_poses[ts]

    px_T = pixel_pose_matrices(pose_img)
    spread = np.linalg.norm(px_T[..., :3, 3] - T_frame[:3, 3], axis=-1)
    assert spread.max() > 0.3  # the ego moves ~0.8 m during the fixture's sweep

    truth = fixture64.points_world[(ts, "TOP", 1)]
    compensated = range_image_to_world_points(image, E, incl, T_frame, pose_img)
    naive = range_image_to_world_points(image, E, incl, T_frame)
    np.testing.assert_allclose(compensated, truth, atol=1e-6)
    assert np.abs(naive - truth).max() > 0.1
    # Waymo's own output frame (vehicle at the frame pose) is consistent with the world points.
    vehicle = range_image_to_vehicle_points(image, E, incl, pose_img, T_frame)
    np.testing.assert_allclose(vehicle @ T_frame[:3, :3].T + T_frame[:3, 3], truth, atol=1e-9)
    with pytest.raises(ValueError):
        range_image_to_vehicle_points(image, E, incl, pose_img)


# ---- cameras ---------------------------------------------------------------------------------


def _waymo_camera_model(p_world, pose, extrinsic, c):
    """Hand-written Waymo global-shutter camera model, x-forward camera frame."""
    p_cam = (np.linalg.inv(pose @ extrinsic) @ np.append(p_world, 1.0))[:3]
    x, y, z = p_cam
    u_n, v_n = -y / x, -z / x
    r2 = u_n**2 + v_n**2
    r_d = 1 + c["k1"] * r2 + c["k2"] * r2**2 + c["k3"] * r2**3
    u_nd = u_n * r_d + 2 * c["p1"] * u_n * v_n + c["p2"] * (r2 + 2 * u_n**2)
    v_nd = v_n * r_d + c["p1"] * (r2 + 2 * v_n**2) + 2 * c["p2"] * u_n * v_n
    return c["f_u"] * u_nd + c["c_u"], c["f_v"] * v_nd + c["c_v"], x


def test_camera_projection_matches_hand_computed_waymo_model(fixture64):
    frame = _frames(fixture64)[1]
    rng = np.random.default_rng(0)
    checked = 0
    for cam in frame.cameras:
        c = fixture64.camera_calibration[cam.name]
        pose, pose_t, _ = fixture64.camera_rows[(frame.timestamp_us, cam.name)]
        assert cam.timestamp_us == round(pose_t * 1e6)
        assert cam.meta["rolling_shutter"] == "compensated"  # the fixture's cameras read out left to right
        np.testing.assert_array_equal(cam.T_world_ego, pose)
        np.testing.assert_allclose(cam.K, [[c["f_u"], 0, c["c_u"]], [0, c["f_v"], c["c_v"]], [0, 0, 1]])
        np.testing.assert_allclose(cam.distortion, [c["k1"], c["k2"], c["p1"], c["p2"], c["k3"]])
        # Points in front of the lens, in Waymo camera axes (x forward), spread over the image.
        p_wcam = np.column_stack([rng.uniform(4, 20, 20), rng.uniform(-0.4, 0.4, 20), rng.uniform(-0.3, 0.3, 20)])
        p_wcam[:, 1:] *= p_wcam[:, :1]
        p_world = (np.column_stack([p_wcam, np.ones(20)]) @ (pose @ c["ext"]).T)[:, :3]
        u, v, z, idx = project_world_points(p_world, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
        assert len(idx) >= 10
        for ui, vi, zi, i in zip(u, v, z, idx, strict=True):
            u_ref, v_ref, depth_ref = _waymo_camera_model(p_world[i], pose, c["ext"], c)
            assert abs(ui - u_ref) < 1e-6 and abs(vi - v_ref) < 1e-6
            assert abs(zi - depth_ref) < 1e-9  # labelgen depth = Waymo camera-frame x
            checked += 1
    assert checked >= 50


def test_opencv_axes_map_to_waymo_camera_axes():
    # OpenCV z (forward) -> Waymo x, OpenCV x (right) -> Waymo -y, OpenCV y (down) -> Waymo -z.
    R = T_WAYMOCAM_OPENCV[:3, :3]
    np.testing.assert_array_equal(R @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(R @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_array_equal(R @ [0, 1, 0], [0, 0, -1])
    assert np.isclose(np.linalg.det(R), 1.0)


def test_cameras_carry_jpeg_bytes_and_pseudo_paths(fixture64):
    frame = _frames(fixture64)[0]
    assert [c.name for c in frame.cameras] == ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"]
    for cam in frame.cameras:
        data = cam.read_bytes()
        assert data == fixture64.camera_rows[(frame.timestamp_us, cam.name)][2]
        assert data[:2] == b"\xff\xd8"  # JPEG SOI
        assert cam.image_path == f"camera_image/{fixture64.segment}.parquet#{frame.timestamp_us}/{cam.name}"
        assert (cam.width, cam.height) == (
            fixture64.camera_calibration[cam.name]["w"],
            fixture64.camera_calibration[cam.name]["h"],
        )


def _pose_at(pose, v, w, dt):
    """Hand-written constant-velocity pose extrapolation (world-frame v and w) with scipy's Rodrigues."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(w) * dt).as_matrix() @ pose[:3, :3]
    T[:3, 3] = pose[:3, 3] + np.asarray(v) * dt
    return T


def test_rolling_shutter_projection_solves_the_pixel_time_fixed_point(fixture64):
    frame = _frames(fixture64)[0]
    cam = frame.cameras[1]  # FRONT_LEFT, LEFT_TO_RIGHT readout
    c = fixture64.camera_calibration[cam.name]
    m = cam.meta
    assert m["rolling_shutter_direction"] == "LEFT_TO_RIGHT"
    rng = np.random.default_rng(3)
    p_wcam = np.column_stack([rng.uniform(4, 12, 30), rng.uniform(-0.45, 0.45, 30), rng.uniform(-0.3, 0.3, 30)])
    p_wcam[:, 1:] *= p_wcam[:, :1]
    pose0 = cam.T_world_ego
    p_world = (np.column_stack([p_wcam, np.ones(30)]) @ (pose0 @ c["ext"]).T)[:, :3]
    u, v, z, idx = project_rolling_shutter(p_world, cam)
    ug, vg, _, idx_g = project_world_points(p_world, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
    assert len(idx) >= 15
    common = np.intersect1d(idx, idx_g)
    du = u[np.searchsorted(idx, common)] - ug[np.searchsorted(idx_g, common)]
    assert np.abs(du).max() > 0.05  # 8 m/s over a 20 ms readout moves the image visibly

    readout = m["readout_done_time_s"] - m["trigger_time_s"] - m["shutter_s"]
    v_lin, w_ang = m["linear_velocity_world"], m["angular_velocity_world"]

    def residual(i, dt):  # pixel time of the projection at time dt, minus dt
        u_ref, _, _ = _waymo_camera_model(p_world[i], _pose_at(pose0, v_lin, w_ang, dt), c["ext"], c)
        return m["trigger_time_s"] + m["shutter_s"] / 2 + readout * u_ref / cam.width - m["pose_timestamp_s"] - dt

    for k, i in enumerate(idx):
        lo, hi = -0.05, 0.05  # bisection: the residual decreases with dt (the image moves slowly)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if residual(i, mid) > 0 else (lo, mid)
        u_ref, v_ref, x_ref = _waymo_camera_model(p_world[i], _pose_at(pose0, v_lin, w_ang, lo), c["ext"], c)
        assert abs(u[k] - u_ref) < 1e-6 and abs(v[k] - v_ref) < 1e-6 and abs(z[k] - x_ref) < 1e-6


def test_rolling_shutter_without_motion_or_timing_is_the_global_projection(fixture64):
    cam = _frames(fixture64)[0].cameras[0]
    p_world = (cam.T_world_cam @ np.array([[0.5, -0.3, 8.0, 1.0], [-1.0, 0.2, 5.0, 1.0], [0.0, 0.0, 0.5, 1.0]]).T).T[
        :, :3
    ]
    ug, vg, zg, ig = project_world_points(p_world, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
    still = replace(cam, meta={**cam.meta, "linear_velocity_world": np.zeros(3), "angular_velocity_world": np.zeros(3)})
    no_timing = replace(cam, meta={"rolling_shutter": "global_approx"})
    for camera in (still, no_timing):
        u, v, z, idx = project_rolling_shutter(p_world, camera)
        np.testing.assert_array_equal(idx, ig)
        np.testing.assert_allclose(np.c_[u, v, z], np.c_[ug, vg, zg], atol=1e-9)


# ---- dtype drift -----------------------------------------------------------------------------


def test_float32_transforms_and_string_enums_are_accepted(tmp_path):
    fx = write_waymo_fixture(tmp_path, frames=6, float32_transforms=True, string_enums=True)
    schema = pq.read_schema(tmp_path / "vehicle_pose" / f"{fx.segment}.parquet")
    assert str(schema.field("[VehiclePoseComponent].world_from_vehicle.transform").type.value_type) == "float"
    assert (
        str(pq.read_schema(tmp_path / "camera_image" / f"{fx.segment}.parquet").field("key.camera_name").type)
        == "string"
    )
    frames = _frames(fx, returns=(1, 2))
    assert len(frames) == 2
    for frame in frames:
        expected = np.concatenate(
            [fx.points_world[(frame.timestamp_us, laser, r)] for laser in ("TOP", "FRONT") for r in (1, 2)]
        )
        np.testing.assert_allclose(frame.load_points(), expected, rtol=0, atol=1e-6)
        assert [c.name for c in frame.cameras][0] == "FRONT"
        cam = frame.cameras[2]
        assert cam.T_world_ego.dtype == np.float64 and cam.T_ego_cam.dtype == np.float64
        np.testing.assert_array_equal(cam.T_world_ego, fx.camera_rows[(frame.timestamp_us, cam.name)][0])
        assert cam.read_bytes() == fx.camera_rows[(frame.timestamp_us, cam.name)][2]


def test_real_vehicle_pose_file_reads_float32_transforms_and_samples_to_2hz():
    if not (REAL / "vehicle_pose").is_dir():
        pytest.skip(f"real Waymo sample not found at {REAL} (expected ../shared/data/real/waymo_v2)")
    adapter = _adapter(REAL)
    timestamps, poses = adapter.vehicle_poses(REAL_SEGMENT)
    assert len(timestamps) == 199 and poses.shape == (199, 4, 4) and poses.dtype == np.float64
    assert np.all(np.diff(timestamps) > 90_000) and np.all(np.diff(timestamps) < 110_000)  # 10 Hz
    raw = pq.read_table(REAL / "vehicle_pose" / f"{REAL_SEGMENT}.parquet").to_pylist()[0]
    np.testing.assert_array_equal(
        poses[0].ravel(), np.float32(raw["[VehiclePoseComponent].world_from_vehicle.transform"])
    )
    assert abs(poses[0, 1, 3] - 15568.675) < 1e-3  # translation at row-major index 7
    R = poses[:, :3, :3]
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-6
    (scene,) = adapter.scenes()
    assert (scene.id, scene.dataset, scene.num_frames) == (REAL_SEGMENT, "waymo", 40)
    # The sample has no sensor components: enumerating frames names the missing file.
    with pytest.raises(DatasetError, match="camera_calibration"):
        next(adapter.frames(REAL_SEGMENT))


# ---- sampling and layout ---------------------------------------------------------------------


def test_two_hz_sampling_takes_every_fifth_sorted_frame(tmp_path):
    fx = write_waymo_fixture(tmp_path, frames=23)  # vehicle_pose rows are written newest first
    frames = _frames(fx)
    assert [f.timestamp_us for f in frames] == sorted(fx.frame_timestamps)[::5]
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert len(_frames(fx, stride=1)) == 23
    (scene,) = _adapter(fx.root).scenes()
    assert (scene.num_frames, scene.num_images) == (5, 25)
    with pytest.raises(DatasetError, match="waymo option stride=0: expected a positive integer"):
        _adapter(fx.root, stride=0)


def test_split_folder_is_found_by_option_and_suggested_when_missing(tmp_path):
    fx = write_waymo_fixture(tmp_path / "training", frames=5)
    with pytest.raises(DatasetError, match="split=NAME"):
        _adapter(tmp_path)
    adapter = _adapter(tmp_path, split="training")
    (scene,) = adapter.scenes()
    assert (scene.id, scene.split) == (fx.segment, "training")
    assert _adapter(tmp_path / "training").scenes()[0].split == "training"
    with pytest.raises(DatasetError, match="escapes"):
        adapter.frames("../../etc/passwd").__next__()


def test_missing_and_malformed_files_raise_errors_naming_the_file(tmp_path):
    fx = write_waymo_fixture(tmp_path, frames=5)
    frame = _frames(fx)[0]
    (tmp_path / "lidar" / f"{fx.segment}.parquet").unlink()
    with pytest.raises(DatasetError, match=r"lidar/.*\.parquet: missing"):
        frame.load_points()

    write_waymo_fixture(tmp_path, frames=5)
    (tmp_path / "lidar_pose" / f"{fx.segment}.parquet").write_bytes(b"not parquet")
    with pytest.raises(DatasetError, match=r"lidar_pose/.*cannot read Parquet"):
        _frames(fx)[0].load_points()

    write_waymo_fixture(tmp_path, frames=5)
    table = pq.read_table(tmp_path / "lidar" / f"{fx.segment}.parquet")
    shapes = table.column("[LiDARComponent].range_image_return1.shape").to_pylist()
    shapes[1] = [5, 10, 4]  # FRONT's values hold 4 x 10 x 4 numbers
    idx = table.schema.get_field_index("[LiDARComponent].range_image_return1.shape")
    table = table.set_column(idx, table.field(idx), pa.array(shapes, table.field(idx).type))
    pq.write_table(table, tmp_path / "lidar" / f"{fx.segment}.parquet")
    with pytest.raises(DatasetError, match=r"lidar/.*laser FRONT return 1 .*do not fill the stated shape"):
        _frames(fx)[0].load_points()

    (tmp_path / "camera_image" / f"{fx.segment}.parquet").unlink()
    with pytest.raises(DatasetError, match="camera_image"):
        _frames(fx)


def test_frame_images_are_read_one_frame_at_a_time(tmp_path, monkeypatch):
    """Iterating frames never reads the image column of a whole segment; each frame reads its own rows once."""
    fx = write_waymo_fixture(tmp_path, frames=15, camera_rows_per_group=1)
    assert pq.ParquetFile(tmp_path / "camera_image" / f"{fx.segment}.parquet").num_row_groups == 75
    calls = []
    real_read_table = pq.read_table

    def spy(path, columns=None, filters=None, **kw):
        table = real_read_table(path, columns=columns, filters=filters, **kw)
        calls.append((Path(path).parent.name, list(columns or []), filters, table.num_rows))
        return table

    monkeypatch.setattr(waymo_mod.pq, "read_table", spy)
    frames = list(_adapter(fx.root).frames(fx.segment))
    assert not any("[CameraImageComponent].image" in cols for _, cols, _, _ in calls)  # nothing read yet
    for frame in frames:
        for cam in frame.cameras:
            assert cam.read_bytes() == fx.camera_rows[(frame.timestamp_us, cam.name)][2]
    image_reads = [c for c in calls if "[CameraImageComponent].image" in c[1]]
    assert len(image_reads) == len(frames) == 3  # one read per frame, shared by its 5 cameras
    for _, _, filters, rows in image_reads:
        assert filters is not None and filters[0][0] == "key.frame_timestamp_micros"
        assert rows == 5
    lidar_reads = [c for c in calls if c[0] in ("lidar", "lidar_pose")]
    assert lidar_reads == []  # LiDAR is lazy too
    frames[0].load_points()
    assert all(c[2] is not None for c in calls if c[0] in ("lidar", "lidar_pose"))


def test_frame_pose_is_the_frames_vehicle_pose(fixture64):
    for frame in _frames(fixture64):
        T = frame.T_world_ego
        assert T.shape == (4, 4) and T.dtype == np.float64 and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0) and T[3].tolist() == [0, 0, 0, 1]
        np.testing.assert_array_equal(T, fixture64.vehicle_poses[frame.timestamp_us])
        np.testing.assert_array_equal(T, frame.meta["T_world_vehicle"])
        assert frame.warnings == []


def test_unknown_option_is_refused_and_sweeps_is_not_a_waymo_option(fixture64):
    assert not has_option("waymo", "sweeps")
    with pytest.raises(DatasetError, match=r"waymo has no option 'sweeps'; known options: stride .* rolling_shutter"):
        _adapter(fixture64.root, sweeps=0)


@pytest.mark.parametrize(
    "key, value, expect",
    [
        ("returns", 3, "waymo option returns=3: expected a list of integers (JSON list or comma-separated) from 1, 2"),
        ("returns", "1,x", "waymo option returns='1,x': expected a list of integers"),
        ("lasers", ["TOP", "BOTTOM"], "waymo option lasers=['TOP', 'BOTTOM']: expected a list of names"),
        ("cameras", "REAR", "waymo option cameras='REAR': expected a list of names"),
        ("rolling_shutter", "maybe", "waymo option rolling_shutter='maybe': expected true or false"),
    ],
)
def test_bad_option_value_is_a_one_line_dataset_error(fixture64, key, value, expect):
    with pytest.raises(DatasetError) as info:
        _adapter(fixture64.root, **{key: value})
    assert str(info.value).startswith(expect) and "\n" not in str(info.value)


def test_options_accept_cli_strings_and_json_values(fixture64):
    opts = make_options("waymo", {"returns": "2,1", "lasers": "top", "cameras": ["front", "SIDE_LEFT"], "stride": "1"})
    assert (opts.returns, opts.lasers, opts.cameras, opts.stride) == ((2, 1), ("TOP",), ("FRONT", "SIDE_LEFT"), 1)
    assert make_options("waymo", {"rolling_shutter": "false", "returns": 1}).returns == (1,)
    adapter = _adapter(fixture64.root, returns=[2, 1], cameras="FRONT")
    assert adapter.returns == (1, 2)
    assert adapter.effective_options() == {
        "stride": None,
        "returns": [2, 1],
        "lasers": None,
        "cameras": ["FRONT"],
        "rolling_shutter": True,
        "rate_hz": 2.0,
    }
    assert [c.name for c in next(adapter.frames(fixture64.segment)).cameras] == ["FRONT"]


def test_data_identity_survives_moving_the_root_and_changes_with_a_component_file(tmp_path):
    fx = write_waymo_fixture(tmp_path / "a" / "training", frames=5)
    before = _adapter(tmp_path / "a", split="training").data_identity()
    assert before["dataset"] == "waymo" and before["files"] == 6  # one file per component
    (tmp_path / "a").rename(tmp_path / "b")
    assert _adapter(tmp_path / "b", split="training").data_identity() == before
    path = tmp_path / "b" / "training" / "vehicle_pose" / f"{fx.segment}.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)  # a frame less
    assert _adapter(tmp_path / "b", split="training").data_identity()["sha256"] != before["sha256"]


def test_datasets_listing_describes_the_adapter():
    cls = get_adapter("waymo")
    assert cls.name == "waymo" and "Waymo" in cls.description and "vehicle_pose" in cls.needs


# ---- end to end ------------------------------------------------------------------------------


def test_labelgen_build_on_the_fixture_writes_valid_shards(tmp_path):
    fx = write_waymo_fixture(tmp_path / "waymo", frames=10)
    out, shards = build_with_tiny_model(tmp_path, "waymo", fx.root, "--option", "returns=1,2")
    assert list(shards) == [f"{fx.segment}.parquet"]
    rows = shards[f"{fx.segment}.parquet"]
    assert len(rows) == 2 * 5  # 2 frames at 2 Hz x 5 cameras
    assert {(r["frame_index"], r["camera"]) for r in rows} == {(f, c) for f in (0, 1) for c in fx.camera_calibration}
    assert all(r["error"] is None for r in rows)
    assert all(
        r["dataset"] == "waymo" and r["image_path"].startswith(f"camera_image/{fx.segment}.parquet#") for r in rows
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["images"] == 10 and manifest["totals"]["errors"] == 0


def test_rolling_shutter_is_what_the_build_projects_and_can_be_turned_off(fixture64):
    from labelgen.config import load_config
    from labelgen.geometry import lidar_depth_image, sparse_depth_from_pixels
    from labelgen.pipeline import _prepare

    cfg = load_config(None)
    params = cfg.projection.params()
    scene = _adapter(fixture64.root).scenes()[0]
    frame = _frames(fixture64)[0]
    points = frame.load_points()
    cam = frame.cameras[1]
    assert cam.projector is not None
    u, v, z, _ = project_rolling_shutter(points, cam, params.min_depth_m)
    expected = sparse_depth_from_pixels(u, v, z, cam.width, cam.height, params).to_dense()
    np.testing.assert_array_equal(_prepare(scene, frame, cam, points, None, cfg).lidar_depth, expected)
    global_only = lidar_depth_image(points, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion, params)
    assert not np.array_equal(expected, global_only)  # the ego moves during the readout

    off = _frames(fixture64, rolling_shutter=False)[0].cameras[1]
    assert off.projector is None and off.meta["rolling_shutter"] == "global_approx"
    np.testing.assert_array_equal(_prepare(scene, frame, off, points, None, cfg).lidar_depth, global_only)


def test_segment_missing_its_vehicle_pose_is_a_failed_scene_in_the_manifest(tmp_path):
    from click.testing import CliRunner
    from tiny_models import make_onnx_depth_model

    from labelgen.cli import cli

    root = tmp_path / "waymo"
    good = write_waymo_fixture(root, segment="1111111111111111111_1000_000_1020_000", frames=3)
    bad = write_waymo_fixture(root, segment="2222222222222222222_1000_000_1020_000", frames=3)
    missing = root / "vehicle_pose" / f"{bad.segment}.parquet"
    missing.unlink()
    adapter = _adapter(root)
    assert [s.id for s in adapter.scenes()] == [good.segment, bad.segment]  # listed, not skipped
    with pytest.raises(DatasetError, match=rf"{missing}: missing Waymo v2 component file: segment .* no vehicle_pose"):
        next(adapter.frames(bad.segment))
    model = make_onnx_depth_model(tmp_path / "tiny.onnx")
    out = tmp_path / "out"
    args = ["build", "--dataset", "waymo", "--root", str(root), "--model", str(model), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 1, result.output
    assert f"scene {bad.segment} failed: DatasetError: {missing}" in result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["failed_scenes"] == 1 and manifest["totals"]["scenes"] == 1
    (failed,) = manifest["failed_scenes"]
    assert failed["scene"] == bad.segment and str(missing) in failed["error"]
