"""KITTI raw adapter, on a generated drive (``tests/kitti_fixture.py``) and on the real sample drive.

References are computed independently here: the calibration is parsed with a few lines of our own,
the devkit chain ``P_rect_0X · R_rect_00 · Tr_velo_to_cam`` is applied to the raw Velodyne file,
and the OXTS Mercator pose is computed by hand with ``math``. Tests on the real sample
(``../shared/data/real/kitti_raw``) are skipped when it is absent; everything else runs anywhere.
"""

from __future__ import annotations

import calendar
import json
import math
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from conftest import build_with_tiny_model  # noqa: E402
from kitti_fixture import DATE, DRIVE, HEIGHT, WIDTH, oxts_pose_by_hand, write_kitti_fixture  # noqa: E402

from labelgen.adapters import DatasetError, get_adapter, has_option, make_options, open_adapter  # noqa: E402
from labelgen.adapters.kitti import KittiAdapter, parse_timestamp_ns, read_calib_file  # noqa: E402
from labelgen.geometry import project_world_points  # noqa: E402

REAL = (Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "kitti_raw").resolve()
REAL_DRIVE = "2011_09_26_drive_0901_sync"
real = pytest.mark.skipif(
    not (REAL / DATE / REAL_DRIVE).is_dir(), reason=f"real KITTI sample not found at {REAL} (shared/data/real)"
)


def _my_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, val = line.partition(":")
        try:
            out[key] = np.array(val.split(), dtype=float)
        except ValueError:
            pass
    return out


def _rigid(calib: dict[str, np.ndarray]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = calib["R"].reshape(3, 3)
    T[:3, 3] = calib["T"]
    return T


def _devkit(date_dir: Path, cam: str, velo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous image coordinates (N, 3) by the devkit chain, and rectified cam-0 points (N, 3)."""
    c2c = _my_calib(date_dir / "calib_cam_to_cam.txt")
    P = c2c[f"P_rect_{cam[-2:]}"].reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    Tr = _rigid(_my_calib(date_dir / "calib_velo_to_cam.txt"))
    X = np.c_[velo, np.ones(len(velo))].T
    return (P @ R_rect @ Tr @ X).T, (R_rect @ Tr @ X).T[:, :3]


def _raw_velo(drive_dir: Path, n: int) -> np.ndarray:
    path = drive_dir / "velodyne_points" / "data" / f"{n:010d}.bin"
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)


def _frames(root: Path, drive: str = DRIVE, **options) -> list:
    return list(open_adapter("kitti", root, options={"stride": 1, **options}).frames(drive))


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    """A read-only generated drive of 10 frames (make your own with write_kitti_fixture to edit one)."""
    return write_kitti_fixture(tmp_path_factory.mktemp("kitti") / "kitti", frames=10)


def _assert_matches_devkit(frame, date_dir: Path, drive_dir: Path, cam: str, n: int, width: int, height: int) -> None:
    camera = next(c for c in frame.cameras if c.name == cam)
    assert (camera.width, camera.height) == (width, height)
    u, v, z, idx = project_world_points(frame.load_points(), camera.K, camera.T_world_cam, width, height, None, 1.0)
    hom, rect0 = _devkit(date_dir, cam, _raw_velo(drive_dir, n))
    u_dev, v_dev = hom[:, 0] / hom[:, 2], hom[:, 1] / hom[:, 2]
    np.testing.assert_allclose(u, u_dev[idx], atol=1e-3, rtol=0)
    np.testing.assert_allclose(v, v_dev[idx], atol=1e-3, rtol=0)
    # labelgen depth = the devkit's homogeneous divisor = rectified cam-0 z + P_rect[2, 3]
    P23 = _my_calib(date_dir / "calib_cam_to_cam.txt")[f"P_rect_{cam[-2:]}"][11]
    assert 0.0027 < P23 < 0.0034
    np.testing.assert_allclose(z, hom[idx, 2], atol=1e-5, rtol=0)
    np.testing.assert_allclose(z - rect0[idx, 2], P23, atol=1e-5, rtol=0)
    # the same set of points as the devkit (depth > 1 m, inside the image), up to border round-off
    dev_keep = np.nonzero((hom[:, 2] > 1) & (u_dev >= 0) & (u_dev < width) & (v_dev >= 0) & (v_dev < height))[0]
    assert len(np.setxor1d(dev_keep, idx)) <= 2
    assert len(idx) > 0


# ---------------------------------------------------------------------------------------------
# Geometry on the generated drive


@pytest.mark.parametrize("cam", ["image_02", "image_03"])
def test_projection_matches_official_devkit_chain_on_the_generated_drive(gen, cam: str) -> None:
    frames = _frames(gen.root)
    for n in (0, 3, 7):
        frame = frames[n]
        assert frame.meta["frame_number"] == n
        _assert_matches_devkit(frame, gen.root / DATE, gen.drive_dir, cam, n, WIDTH, HEIGHT)


def test_pykitti_convention_gives_rectified_cam0_depth_and_drops_the_y_offset(gen) -> None:
    frame = _frames(gen.root, convention="pykitti")[2]
    camera = frame.cameras[0]
    u, v, z, idx = project_world_points(frame.load_points(), camera.K, camera.T_world_cam, WIDTH, HEIGHT, None, 1.0)
    hom, rect0 = _devkit(gen.root / DATE, "image_02", _raw_velo(gen.drive_dir, 2))
    np.testing.assert_allclose(z, rect0[idx, 2], atol=1e-5, rtol=0)
    # P_rect_02[1, 3] / f is the optical-centre y offset pykitti drops: v moves by f * ty / z
    dv = v - hom[idx, 1] / hom[idx, 2]
    assert 1e-3 < np.abs(dv).max() < 0.1


def test_frame_pose_is_the_hand_computed_oxts_mercator_pose(gen) -> None:
    frames = _frames(gen.root)
    i2v = _rigid(_my_calib(gen.root / DATE / "calib_imu_to_velo.txt"))
    for f in frames:
        n = f.meta["frame_number"]
        T = f.T_world_ego
        assert T.shape == (4, 4) and T.dtype == np.float64 and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0) and T[3].tolist() == [0, 0, 0, 1]
        np.testing.assert_allclose(T, oxts_pose_by_hand(gen.oxts[n], gen.oxts[0]), atol=1e-6)
        # KITTI is synchronised at the trigger: both cameras share the frame's pose
        for c in f.cameras:
            np.testing.assert_array_equal(c.T_world_ego, T)
        # the same pose drives the LiDAR: world = T_w_imu · inv(T_velo_imu) · p_velo
        p = gen.velodyne[n]
        expected = (T @ np.linalg.inv(i2v) @ np.c_[p, np.ones(len(p))].T).T[:, :3]
        np.testing.assert_allclose(f.load_points(), expected, atol=1e-6)
    np.testing.assert_allclose(frames[0].T_world_ego[:3, 3], 0.0, atol=1e-9)  # origin = first packet
    step = np.linalg.norm(frames[1].T_world_ego[:3, 3] - frames[0].T_world_ego[:3, 3])
    assert 0.8 < step < 1.5  # the fixture drives ~1 m per frame


# ---------------------------------------------------------------------------------------------
# Frames, pairing and sampling


def test_drive_with_missing_velodyne_file_pairs_remaining_frames_by_file_number(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6, drop={"velodyne_points": [3]})
    frames = _frames(fx.root)
    assert [f.meta["frame_number"] for f in frames] == [0, 1, 2, 4, 5]
    assert [f.index for f in frames] == [0, 1, 2, 4, 5]
    for f in frames:
        n = f.meta["frame_number"]
        assert len(f.load_points()) == len(fx.velodyne[n])
        np.testing.assert_allclose(f.T_world_ego, oxts_pose_by_hand(fx.oxts[n], fx.oxts[0]), atol=1e-6)
        for c in f.cameras:
            assert c.image_path == f"{DATE}/{DRIVE}/{c.name}/data/{n:010d}.png"
            assert c.timestamp_us - frames[0].timestamp_us == pytest.approx(103_600 * n, abs=1)
        assert f.cameras[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # 2 Hz-style grid: stride 2 keeps 0, 2, 4; stride 3 keeps 0 and skips the missing 3
    assert [f.meta["frame_number"] for f in _frames(fx.root, stride=2)] == [0, 2, 4]
    assert [f.index for f in _frames(fx.root, stride=2)] == [0, 1, 2]
    assert [f.meta["frame_number"] for f in _frames(fx.root, stride=3)] == [0]
    (scene,) = open_adapter("kitti", fx.root, options={"stride": 1}).scenes()
    assert (scene.id, scene.dataset, scene.num_frames, scene.num_images) == (DRIVE, "kitti", 5, 10)


def test_empty_camera_timestamp_line_drops_that_frame(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=4)
    ts = fx.drive_dir / "image_03" / "timestamps.txt"
    lines = ts.read_text().splitlines()
    lines[2] = ""
    ts.write_text("\n".join(lines) + "\n")
    assert [f.meta["frame_number"] for f in _frames(fx.root)] == [0, 1, 3]


def test_mercator_scale_and_origin_come_from_the_drives_first_oxts_file(tmp_path: Path) -> None:
    # frame 0 lacks its scan, so the first *selected* frame is 1; poses must not change
    fx = write_kitti_fixture(tmp_path / "kitti", frames=3, drop={"velodyne_points": [0]})
    f1 = _frames(fx.root)[0]
    assert f1.meta["frame_number"] == 1
    np.testing.assert_allclose(f1.T_world_ego, oxts_pose_by_hand(fx.oxts[1], fx.oxts[0]), atol=1e-6)
    assert np.linalg.norm(f1.T_world_ego[:3, 3]) > 0.5


def test_default_stride_samples_2hz_every_fifth_frame(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=12)
    frames = list(open_adapter("kitti", fx.root).frames(DRIVE))
    assert [f.meta["frame_number"] for f in frames] == [0, 5, 10]
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.timestamp_us - frames[0].timestamp_us for f in frames] == [0, 518_000, 1_036_000]


def test_camera_option_selects_streams_in_the_given_order(gen) -> None:
    (f0,) = _frames(gen.root, cameras="image_03", stride=20)
    assert [c.name for c in f0.cameras] == ["image_03"]
    (f0,) = _frames(gen.root, cameras=["image_03", "image_02"], stride=20)
    assert [c.name for c in f0.cameras] == ["image_03", "image_02"]


# ---------------------------------------------------------------------------------------------
# Parsing


def test_calib_time_line_with_colons_is_skipped_and_numbers_parse(gen, tmp_path: Path) -> None:
    calib = read_calib_file(gen.root / DATE / "calib_cam_to_cam.txt")
    assert "calib_time" not in calib
    assert calib["corner_dist"].tolist() == [0.0995]
    assert calib["P_rect_02"].shape == (12,)
    p = tmp_path / "calib.txt"
    p.write_text("calib_time: 09-Jan-2012 13:57:47\nS: 1.0 2.5e+00\nodd: 1 two 3\nT: -1e-3 0 1:\n\nnocolon 1 2\n")
    parsed = read_calib_file(p)
    assert set(parsed) == {"S"}
    assert parsed["S"].tolist() == [1.0, 2.5]


def test_timestamps_are_nanosecond_strings_truncated_to_microseconds(gen) -> None:
    base = calendar.timegm((2011, 9, 26, 13, 2, 25, 0, 0, 0)) * 1_000_000
    assert parse_timestamp_ns("2011-09-26 13:02:25.964389445") == base + 964389
    assert parse_timestamp_ns("2011-09-26 13:02:25.9") == base + 900000
    assert parse_timestamp_ns("   ") is None
    with pytest.raises(ValueError):
        parse_timestamp_ns("13:02:25 2011-09-26")
    f0, f1 = _frames(gen.root)[:2]
    assert f0.timestamp_us == base + 964389  # the fixture's first camera line
    assert f1.timestamp_us - f0.timestamp_us == 103_600


# ---------------------------------------------------------------------------------------------
# Errors


def test_truncated_velodyne_file_error_names_the_file(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=2)
    bad = fx.drive_dir / "velodyne_points" / "data" / "0000000001.bin"
    bad.write_bytes(bad.read_bytes()[:-6])
    f0, f1 = _frames(fx.root)  # enumeration does not read scans
    assert len(f0.load_points()) > 0
    with pytest.raises(DatasetError, match=r"0000000001\.bin.*multiple of 16"):
        f1.load_points()


def test_missing_image_and_calibration_errors_name_the_file(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=2)
    (f0, _) = _frames(fx.root)
    (fx.drive_dir / "image_03" / "data" / "0000000000.png").unlink()
    with pytest.raises(DatasetError, match=r"image_03/data/0000000000\.png"):
        f0.cameras[1].read_bytes()
    (fx.root / DATE / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(DatasetError, match="calib_imu_to_velo.txt"):
        _frames(fx.root)
    with pytest.raises(DatasetError, match="no such KITTI drive"):
        list(open_adapter("kitti", fx.root).frames("2011_09_26_drive_9999_sync"))


def test_root_without_drive_folders_says_where_to_point(tmp_path: Path) -> None:
    (tmp_path / DATE).mkdir()
    with pytest.raises(DatasetError, match="looks like a date folder"):
        open_adapter("kitti", tmp_path / DATE).scenes()
    with pytest.raises(DatasetError, match="no <date>/<date>_drive_<n>_sync folders"):
        open_adapter("kitti", tmp_path).scenes()


# ---------------------------------------------------------------------------------------------
# The adapter contract: registry, options, data identity


def test_registry_lists_kitti_with_description_and_needs() -> None:
    cls = get_adapter("kitti")
    assert cls is KittiAdapter
    assert cls.description and cls.needs and "cam_to_cam" in cls.needs


def test_unknown_option_is_refused_listing_the_known_ones(gen) -> None:
    assert not has_option("kitti", "sweeps") and has_option(KittiAdapter, "stride")
    with pytest.raises(
        DatasetError, match=r"kitti has no option 'sweeps'; known options: stride \(int >= 1 or none, default None\)"
    ):
        open_adapter("kitti", gen.root, options={"sweeps": 2})


@pytest.mark.parametrize(
    "key, value, expect",
    [
        ("stride", 0, "positive integer"),
        ("stride", -1, "positive integer"),
        ("stride", "abc", "positive integer"),
        ("stride", 2.5, "positive integer"),
        ("convention", "opencv", "one of 'devkit', 'pykitti'"),
        ("cameras", "image_09", "image_00, image_01, image_02, image_03"),
    ],
)
def test_bad_option_value_is_a_one_line_dataset_error(gen, key, value, expect) -> None:
    with pytest.raises(
        DatasetError, match=rf"^kitti option {key}={re.escape(repr(value))}: expected .*{expect}"
    ) as info:
        open_adapter("kitti", gen.root, options={key: value})
    assert "\n" not in str(info.value)
    with pytest.raises(DatasetError, match=rf"kitti option {key}="):  # Options built directly are checked too
        KittiAdapter(gen.root, options=KittiAdapter.Options(**{key: value}))


def test_options_convert_cli_strings_and_report_effective_values(gen) -> None:
    opts = make_options("kitti", {"stride": "2", "cameras": "IMAGE_03, image_02", "convention": "PyKitti"})
    assert opts == KittiAdapter.Options(stride=2, cameras=("image_03", "image_02"), convention="pykitti")
    adapter = open_adapter("kitti", gen.root, options={"stride": "2"})
    assert adapter.effective_options() == {
        "stride": 2,
        "cameras": ["image_02", "image_03"],
        "convention": "devkit",
        "rate_hz": 2.0,
    }
    json.dumps(adapter.effective_options())


def test_data_identity_survives_moving_the_root_and_changes_with_calibration_oxts_or_scans(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "a" / "kitti", frames=3)
    before = open_adapter("kitti", fx.root).data_identity()
    assert before["dataset"] == "kitti" and len(before["sha256"]) == 64 and before["files"] > 10
    moved = tmp_path / "b" / "elsewhere"
    shutil.move(str(tmp_path / "a" / "kitti"), moved)
    assert open_adapter("kitti", moved).data_identity() == before
    calib = moved / DATE / "calib_velo_to_cam.txt"
    calib.write_text(calib.read_text().replace("T: -4.069766e-03", "T: -4.069767e-03"))
    after_calib = open_adapter("kitti", moved).data_identity()
    assert after_calib["sha256"] != before["sha256"]
    oxts = moved / DATE / DRIVE / "oxts" / "data" / "0000000001.txt"
    oxts.write_text(oxts.read_text().replace(" ", "  ", 1))
    after_oxts = open_adapter("kitti", moved).data_identity()
    assert after_oxts["sha256"] != after_calib["sha256"]
    scan = moved / DATE / DRIVE / "velodyne_points" / "data" / "0000000002.bin"
    scan.write_bytes(scan.read_bytes()[:-16])  # one point less: a new size
    assert open_adapter("kitti", moved).data_identity()["sha256"] != after_oxts["sha256"]


def test_labelgen_build_on_the_generated_drive_writes_valid_shards(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=10)
    out, shards = build_with_tiny_model(tmp_path, "kitti", fx.root)
    rows = shards[f"{DRIVE}.parquet"]
    assert {(r["frame_index"], r["camera"]) for r in rows} == {(f, c) for f in (0, 1) for c in ("image_02", "image_03")}
    assert all(r["error"] is None and r["dataset"] == "kitti" and r["scene"] == DRIVE for r in rows)
    assert all(r["image_path"].startswith(f"{DATE}/{DRIVE}/{r['camera']}/data/") for r in rows)
    for r in rows:  # the frame pose (OXTS of frame number 5 * index) is written with every row
        n = 5 * r["frame_index"]
        np.testing.assert_allclose(
            np.reshape(r["frame_T_world_ego"], (4, 4)), oxts_pose_by_hand(fx.oxts[n], fx.oxts[0]), atol=1e-6
        )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["images"] == 4 and manifest["totals"]["errors"] == 0


def test_building_kitti_with_an_unknown_option_is_a_one_line_error(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from labelgen.cli import cli

    fx = write_kitti_fixture(tmp_path / "kitti", frames=2)
    args = ["build", "--dataset", "kitti", "--root", str(fx.root), "--model", "sim", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(cli, [*args, "--option", "strde=1", "--quiet"])
    assert result.exit_code != 0
    assert "kitti has no option 'strde'" in result.output and "Traceback" not in result.output


# ---------------------------------------------------------------------------------------------
# The real sample drive


@real
@pytest.mark.parametrize("cam", ["image_02", "image_03"])
def test_real_projection_matches_official_devkit_chain_to_a_thousandth_of_a_pixel(cam: str) -> None:
    frame = _frames(REAL, REAL_DRIVE)[0]
    _assert_matches_devkit(frame, REAL / DATE, REAL / DATE / REAL_DRIVE, cam, 0, 1242, 375)
    assert len(project_world_points(frame.load_points(), *_cam_args(frame, cam))[3]) > 10_000


def _cam_args(frame, cam: str) -> tuple:
    c = next(c for c in frame.cameras if c.name == cam)
    return c.K, c.T_world_cam, c.width, c.height, None, 1.0


@real
def test_real_pykitti_convention_gives_rectified_cam0_depth_and_subpixel_offset() -> None:
    frame = _frames(REAL, REAL_DRIVE, convention="pykitti")[0]
    u, v, z, idx = project_world_points(frame.load_points(), *_cam_args(frame, "image_02"))
    hom, rect0 = _devkit(REAL / DATE, "image_02", _raw_velo(REAL / DATE / REAL_DRIVE, 0))
    np.testing.assert_allclose(z, rect0[idx, 2], atol=1e-5, rtol=0)
    du = np.abs(u - hom[idx, 0] / hom[idx, 2])
    # dropping P[1,3], P[2,3] costs up to ~0.8 px on near points: documented, not hidden
    assert 0.1 < du.max() < 1.0


@real
def test_real_oxts_pose_of_frame_1_relative_to_frame_0_matches_hand_computed_mercator() -> None:
    f0, f1 = _frames(REAL, REAL_DRIVE)
    packets = [
        [float(x) for x in (REAL / DATE / REAL_DRIVE / "oxts" / "data" / f"{n:010d}.txt").read_text().split()]
        for n in (0, 1)
    ]
    T1 = oxts_pose_by_hand(packets[1], packets[0])
    np.testing.assert_allclose(f0.T_world_ego, oxts_pose_by_hand(packets[0], packets[0]), atol=1e-9)
    np.testing.assert_allclose(f0.T_world_ego[:3, 3], 0.0, atol=1e-9)  # translation relative, rotation absolute
    np.testing.assert_allclose(f1.T_world_ego, T1, atol=1e-6)
    np.testing.assert_array_equal(f1.cameras[0].T_world_ego, f1.T_world_ego)
    # ~10.7 m/s forward speed (vf) at 10 Hz: the car moved about 1.07 m
    assert 1.0 < np.linalg.norm(T1[:3, 3]) < 1.2
    scale = math.cos(packets[0][0] * math.pi / 180.0)
    assert 0.6 < scale < 0.7  # Karlsruhe, 49 degrees north
    i2v = _rigid(_my_calib(REAL / DATE / "calib_imu_to_velo.txt"))
    p = _raw_velo(REAL / DATE / REAL_DRIVE, 1)
    expected = (T1 @ np.linalg.inv(i2v) @ np.c_[p, np.ones(len(p))].T).T[:, :3]
    np.testing.assert_allclose(f1.load_points(), expected, atol=1e-5)  # 1e-7 rotation rounding at 80 m


@real
def test_real_calibration_file_parses_with_its_calib_time_line() -> None:
    calib = read_calib_file(REAL / DATE / "calib_cam_to_cam.txt")
    assert "calib_time" not in calib and calib["corner_dist"].tolist() == [0.0995]
    f0, f1 = _frames(REAL, REAL_DRIVE)
    assert f1.timestamp_us - f0.timestamp_us == 100_000


@real
def test_labelgen_build_on_the_sample_writes_valid_shards(tmp_path: Path) -> None:
    out, shards = build_with_tiny_model(tmp_path, "kitti", REAL, "--option", "stride=1")
    assert list(shards) == [f"{REAL_DRIVE}.parquet"]
    rows = shards[f"{REAL_DRIVE}.parquet"]
    assert {(r["frame_index"], r["camera"]) for r in rows} == {(f, c) for f in (0, 1) for c in ("image_02", "image_03")}
    assert all(r["error"] is None and r["dataset"] == "kitti" and r["scene"] == REAL_DRIVE for r in rows)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["images"] == 4 and manifest["totals"]["errors"] == 0


@real
def test_real_calibration_rotations_are_far_inside_the_validation_tolerance() -> None:
    """The 7-digit rotations of the real files deviate from orthonormal by < 1e-7 (measured max
    9.97e-08, R_01), four orders of magnitude inside ROTATION_TOL, which catches corruption."""
    from labelgen.adapters.validate import ROTATION_TOL

    worst = 0.0
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        calib = read_calib_file(REAL / DATE / name)
        for key, values in calib.items():
            if key == "R" or key.startswith(("R_rect_", "R_0")):
                R = values.reshape(3, 3)
                worst = max(worst, float(np.abs(R.T @ R - np.eye(3)).max()))
                assert np.linalg.det(R) > 0
    assert 1e-8 < worst < 2e-7 and worst < ROTATION_TOL / 1000
    assert all(c.error is None for f in _frames(REAL, REAL_DRIVE) for c in f.cameras)
