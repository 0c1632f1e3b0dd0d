"""Bad geometry in every adapter's input becomes error rows naming the file, never NaN in a shard.

Each case starts from a generated dataset (the adapters' fixtures; the synthetic world for
nuScenes, whose images are real), corrupts one calibration or pose record (NaN or zero
quaternion, zero / negative / NaN focal length, NaN ego pose, infinite translation, a matrix that
is not a rotation) and runs ``labelgen build`` with a tiny ONNX model. Then:

* the rows the record belongs to are error rows whose message names the file (and record);
* a bad *camera* record fails only that camera's rows (the other cameras are labelled), and the
  row's geometry is the identity placeholder; a bad *frame* pose fails the frame's rows and its
  ``frame_T_world_ego`` is the identity placeholder;
* no written row of the build has a non-finite ``K``, ``T_ego_cam``, ``T_world_ego``,
  ``distortion`` or ``frame_T_world_ego``, and no scene fails;
* KITTI rotations rounded to 6 decimals are accepted (projected onto the nearest rotation).
"""

from __future__ import annotations

import json
import math
import pickle
import re
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))

from ddad_fixture import write_ddad_fixture  # noqa: E402
from kitti_fixture import DATE, DRIVE, write_kitti_fixture  # noqa: E402
from openscene_fixture import write_openscene_fixture  # noqa: E402
from tiny_models import make_onnx_depth_model  # noqa: E402
from waymo_fixture import write_waymo_fixture  # noqa: E402

from labelgen.cli import cli  # noqa: E402

GEOMETRY = ("K", "T_ego_cam", "T_world_ego", "distortion", "frame_T_world_ego")
I3, I4 = np.eye(3).ravel().tolist(), np.eye(4).ravel().tolist()
NAN, INF = float("nan"), float("inf")


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return make_onnx_depth_model(tmp_path_factory.mktemp("model") / "tiny.onnx")


def build(tmp_path: Path, model: Path, dataset: str, root: Path, *extra: str) -> tuple[list[dict], dict]:
    """``labelgen build`` (error rows make it exit 1); returns every written row and the manifest."""
    out = tmp_path / "out"
    args = ["build", "--dataset", dataset, "--root", str(root), "--model", str(model), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(cli, [*args, *extra])
    assert result.exit_code in (0, 1), result.output + repr(result.exception)
    manifest = json.loads((out / "manifest.json").read_text())
    rows = [r for p in sorted((out / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    return rows, manifest


def check(
    rows: list[dict],
    manifest: dict,
    bad: Callable[[dict], bool],
    names: list[str],
    kind: str,
    expect_good: bool = True,
) -> None:
    """The common assertions: ``bad`` rows are error rows naming every string of ``names``
    (``kind`` "camera": identity camera geometry; "frame": identity frame pose; "lidar": a broken
    LiDAR file with the geometry as it is), the others are
    not errors, nothing non-finite anywhere, no failed scene."""
    assert manifest["totals"]["failed_scenes"] == 0, manifest.get("failed_scenes")
    assert rows
    for r in rows:
        for col in GEOMETRY:
            if r[col] is not None:
                assert all(math.isfinite(v) for v in r[col]), (col, r[col], r["error"])
    bad_rows = [r for r in rows if bad(r)]
    good_rows = [r for r in rows if not bad(r)]
    assert bad_rows, "the corruption selected no row"
    for r in bad_rows:
        assert r["error"], r
        for name in names:
            assert name in r["error"], (name, r["error"])
        if kind == "camera":
            assert (r["K"], r["T_ego_cam"], r["T_world_ego"]) == (I3, I4, I4)
            assert "placeholders (identity)" in r["error"]
        elif kind == "frame":
            assert r["frame_T_world_ego"] == I4
        assert r["depth"] is None and r["lidar_depth"] is None
    if expect_good:
        assert good_rows and all(r["error"] is None for r in good_rows), [r["error"] for r in good_rows]


# ------------------------------------------------------------------------------------------------
# nuScenes (the synthetic world: real images, nuScenes tables)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    return Path(
        generate_world(
            tmp_path_factory.mktemp("world"), scenes=1, samples=2, width=96, height=64, inject=False, sweeps_between=0
        ).root
    )


def _tables(root: Path) -> dict[str, list[dict]]:
    return {
        t: json.loads((root / "v1.0-mini" / f"{t}.json").read_text())
        for t in ("sensor", "calibrated_sensor", "sample_data", "ego_pose", "sample")
    }


def _write(root: Path, table: str, records: list[dict]) -> None:
    (root / "v1.0-mini" / f"{table}.json").write_text(
        json.dumps(records)
    )  # NaN / Infinity as Python's json writes them


def _nuscenes_camera_cs(root: Path, channel: str) -> tuple[list[dict], dict]:
    t = _tables(root)
    sensor = next(s["token"] for s in t["sensor"] if s["channel"] == channel)
    return t["calibrated_sensor"], next(c for c in t["calibrated_sensor"] if c["sensor_token"] == sensor)


def _fx(K: list, value: float) -> list:
    K = [list(row) for row in K]
    K[0][0] = value
    return K


NUSCENES_CAMERA_CASES = {
    "nan_quaternion": lambda cs: cs.update(rotation=[NAN, 0.0, 0.0, 0.0]),
    "zero_quaternion": lambda cs: cs.update(rotation=[0.0, 0.0, 0.0, 0.0]),
    "K_all_zero": lambda cs: cs.update(camera_intrinsic=[[0.0] * 3] * 3),
    "fx_zero": lambda cs: cs.update(camera_intrinsic=_fx(cs["camera_intrinsic"], 0.0)),
    "negative_focal": lambda cs: cs.update(camera_intrinsic=_fx(cs["camera_intrinsic"], -500.0)),
    "K_nan": lambda cs: cs.update(camera_intrinsic=_fx(cs["camera_intrinsic"], NAN)),
    "inf_translation": lambda cs: cs.update(translation=[INF, 0.0, 0.0]),
}


@pytest.mark.parametrize("case", list(NUSCENES_CAMERA_CASES))
def test_nuscenes_bad_camera_calibration_fails_only_that_cameras_rows(tmp_path, model, world, case) -> None:
    import shutil

    root = Path(shutil.copytree(world, tmp_path / "world"))
    records, cs = _nuscenes_camera_cs(root, "CAM_FRONT")
    NUSCENES_CAMERA_CASES[case](cs)
    _write(root, "calibrated_sensor", records)
    rows, manifest = build(tmp_path, model, "nuscenes", root)
    path = str(root / "v1.0-mini" / "calibrated_sensor.json")
    check(rows, manifest, lambda r: r["camera"] == "CAM_FRONT", [path, cs["token"]], "camera")
    assert len({r["camera"] for r in rows}) == 6


@pytest.mark.parametrize("corrupt", ["nan_rotation", "zero_rotation", "inf_translation"])
def test_nuscenes_bad_keyframe_ego_pose_fails_that_frames_rows(tmp_path, model, world, corrupt) -> None:
    import shutil

    root = Path(shutil.copytree(world, tmp_path / "world"))
    t = _tables(root)
    lidar_cs = {c["token"] for c in t["calibrated_sensor"] if c["camera_intrinsic"] in ([], None)}
    samples = sorted(t["sample"], key=lambda s: s["timestamp"])
    sd = next(
        s
        for s in t["sample_data"]
        if s["sample_token"] == samples[1]["token"] and s["is_key_frame"] and s["calibrated_sensor_token"] in lidar_cs
    )
    ep = next(e for e in t["ego_pose"] if e["token"] == sd["ego_pose_token"])
    if corrupt == "nan_rotation":
        ep["rotation"] = [NAN, NAN, NAN, NAN]
    elif corrupt == "zero_rotation":
        ep["rotation"] = [0.0, 0.0, 0.0, 0.0]
    else:
        ep["translation"] = [0.0, INF, 0.0]
    _write(root, "ego_pose", t["ego_pose"])
    rows, manifest = build(tmp_path, model, "nuscenes", root)
    path = str(root / "v1.0-mini" / "ego_pose.json")
    check(rows, manifest, lambda r: r["frame_index"] == 1, [path, ep["token"]], "frame")


# ------------------------------------------------------------------------------------------------
# KITTI


def _kitti_edit(root: Path, name: str, key: str, edit: Callable[[np.ndarray], np.ndarray], fmt: str = ".6e") -> None:
    """Replace ``key: values`` in ``<date>/<name>`` by ``edit(values)`` written with ``fmt``."""
    path = root / DATE / name
    lines = []
    for line in path.read_text().splitlines():
        k, sep, v = line.partition(":")
        if sep and k.strip() == key:
            values = edit(np.array([float(x) for x in v.split()]))
            line = f"{k}: " + " ".join(format(float(x), fmt) for x in values)
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")


def _p_fx(value: float) -> Callable[[np.ndarray], np.ndarray]:
    def edit(P: np.ndarray) -> np.ndarray:
        P = P.copy()
        P[0] = value
        return P

    return edit


KITTI_CAMERA_CASES = {
    "K_all_zero": lambda P: np.concatenate([np.zeros(3), P[3:4], np.zeros(3), P[7:8], np.zeros(3), P[11:12]]),
    "fx_zero": _p_fx(0.0),
    "negative_focal": _p_fx(-60.0),
    "K_nan": _p_fx(NAN),
}


@pytest.mark.parametrize("case", list(KITTI_CAMERA_CASES))
def test_kitti_bad_p_rect_fails_only_that_cameras_rows(tmp_path, model, case) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6)
    _kitti_edit(fx.root, "calib_cam_to_cam.txt", "P_rect_02", KITTI_CAMERA_CASES[case])
    rows, manifest = build(tmp_path, model, "kitti", fx.root)
    names = [str(fx.root / DATE / "calib_cam_to_cam.txt"), "P_rect_02"]
    check(rows, manifest, lambda r: r["camera"] == "image_02", names, "camera")


@pytest.mark.parametrize(
    "name, key, edit, what",
    [
        ("calib_velo_to_cam.txt", "R", lambda R: R * 1.1, "not a rotation matrix"),  # non-rotation R
        ("calib_velo_to_cam.txt", "T", lambda T: np.array([INF, T[1], T[2]]), "not finite"),  # T = inf
        ("calib_imu_to_velo.txt", "R", lambda R: R * NAN, "not finite"),
        ("calib_cam_to_cam.txt", "R_rect_00", lambda R: -R, "not a rotation matrix"),  # a reflection
    ],
)
def test_kitti_bad_shared_calibration_fails_every_cameras_rows(tmp_path, model, name, key, edit, what) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6)
    _kitti_edit(fx.root, name, key, edit)
    rows, manifest = build(tmp_path, model, "kitti", fx.root)
    check(rows, manifest, lambda r: True, [str(fx.root / DATE / name), key, what], "camera", expect_good=False)


def test_kitti_nan_oxts_packet_fails_that_frames_rows(tmp_path, model) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6)
    oxts = fx.drive_dir / "oxts" / "data" / "0000000005.txt"
    values = oxts.read_text().split()
    values[3] = "nan"  # roll
    oxts.write_text(" ".join(values) + "\n")
    rows, manifest = build(tmp_path, model, "kitti", fx.root)
    check(rows, manifest, lambda r: r["frame_index"] == 1, [str(oxts), "OXTS pose"], "frame")


def test_kitti_rotation_rounded_to_6_digits_is_accepted(tmp_path, model) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6)
    ref, _ = build(tmp_path / "ref", model, "kitti", fx.root)
    for name in ("calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        _kitti_edit(fx.root, name, "R", lambda R: np.round(R, 6), fmt=".6f")
    _kitti_edit(fx.root, "calib_cam_to_cam.txt", "R_rect_00", lambda R: np.round(R, 6), fmt=".6f")
    R = np.array([float(x) for x in (fx.root / DATE / "calib_velo_to_cam.txt").read_text().split("R:")[1].split()[:9]])
    assert 1e-7 < np.abs(R.reshape(3, 3).T @ R.reshape(3, 3) - np.eye(3)).max() < 1e-5  # really rounded
    rows, manifest = build(tmp_path / "rounded", model, "kitti", fx.root)
    assert manifest["totals"]["errors"] == 0 and all(r["error"] is None for r in rows)
    for a, b in zip(ref, rows, strict=True):
        np.testing.assert_allclose(a["T_ego_cam"], b["T_ego_cam"], atol=1e-5)
        T = np.array(b["T_ego_cam"]).reshape(4, 4)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)  # projected: exact rotation


# ------------------------------------------------------------------------------------------------
# DDAD


def _ddad_calibration(root: Path, scene: str = "000000") -> tuple[Path, dict]:
    (path,) = (root / scene / "calibration").glob("*.json")
    return path, json.loads(path.read_text())


DDAD_CAMERA_CASES = {
    "nan_quaternion": lambda c, i: c["extrinsics"][i]["rotation"].update(qw=NAN),
    "zero_quaternion": lambda c, i: c["extrinsics"][i].update(rotation={"qw": 0.0, "qx": 0.0, "qy": 0.0, "qz": 0.0}),
    "K_all_zero": lambda c, i: c["intrinsics"][i].update(fx=0.0, fy=0.0, cx=0.0, cy=0.0),
    "fx_zero": lambda c, i: c["intrinsics"][i].update(fx=0.0),
    "negative_focal": lambda c, i: c["intrinsics"][i].update(fy=-1000.0),
    "K_nan": lambda c, i: c["intrinsics"][i].update(fx=NAN),
    "inf_translation": lambda c, i: c["extrinsics"][i]["translation"].update(z=INF),
}


@pytest.mark.parametrize("case", list(DDAD_CAMERA_CASES))
def test_ddad_bad_camera_calibration_fails_only_that_cameras_rows(tmp_path, model, case) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=6)
    path, calib = _ddad_calibration(fx.root)
    DDAD_CAMERA_CASES[case](calib, calib["names"].index("CAMERA_05"))
    path.write_text(json.dumps(calib))
    assert calib["intrinsics"][calib["names"].index("LIDAR")]["fx"] == 0.0  # LiDAR intrinsics stay zero: fine
    rows, manifest = build(tmp_path, model, "ddad", fx.root)
    check(rows, manifest, lambda r: r["camera"] == "CAMERA_05", [str(path), "CAMERA_05"], "camera")


@pytest.mark.parametrize("datum", ["LIDAR", "CAMERA_06"])
def test_ddad_nan_datum_pose_fails_the_frame_or_the_camera(tmp_path, model, datum) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=6)
    path = fx.root / fx.scene_json["000000"]
    scene = json.loads(path.read_text())
    d = next(d for d in scene["data"] if d["id"]["name"] == datum and d["id"]["index"] == "5")
    next(iter(d["datum"].values()))["pose"]["rotation"]["qx"] = NAN
    path.write_text(json.dumps(scene))
    rows, manifest = build(tmp_path, model, "ddad", fx.root)
    if datum == "LIDAR":
        check(rows, manifest, lambda r: r["frame_index"] == 1, [str(path), "sample 5", "LIDAR"], "frame")
    else:
        bad = lambda r: r["frame_index"] == 1 and r["camera"] == datum  # noqa: E731
        check(rows, manifest, bad, [str(path), "sample 5", datum], "camera")


# ------------------------------------------------------------------------------------------------
# Waymo


def _set_cells(path: Path, column: str, select: Callable[[dict], bool], value: Callable[[object], object]) -> int:
    table = pq.read_table(path)
    rows = table.to_pylist()
    n = 0
    for r in rows:
        if select(r):
            r[column] = value(r[column])
            n += 1
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), path)
    return n


def _is_front(r: dict) -> bool:
    return r["key.camera_name"] in (1, "FRONT")


WAYMO_CALIBRATION_CASES = {
    "fx_zero": ("[CameraCalibrationComponent].intrinsic.f_u", lambda v: 0.0),
    "negative_focal": ("[CameraCalibrationComponent].intrinsic.f_v", lambda v: -v),
    "K_nan": ("[CameraCalibrationComponent].intrinsic.f_u", lambda v: NAN),
    "distortion_nan": ("[CameraCalibrationComponent].intrinsic.k1", lambda v: NAN),
    "nan_extrinsic": ("[CameraCalibrationComponent].extrinsic.transform", lambda v: [NAN] * 16),
    "non_rotation_extrinsic": (
        "[CameraCalibrationComponent].extrinsic.transform",
        lambda v: [x * 1.1 if i in (0, 1, 2, 4, 5, 6, 8, 9, 10) else x for i, x in enumerate(v)],
    ),
}


@pytest.mark.parametrize("case", list(WAYMO_CALIBRATION_CASES))
def test_waymo_bad_camera_calibration_fails_only_that_cameras_rows(tmp_path, model, case) -> None:
    fx = write_waymo_fixture(tmp_path / "waymo", frames=6)
    path = fx.root / "camera_calibration" / f"{fx.segment}.parquet"
    column, value = WAYMO_CALIBRATION_CASES[case]
    assert _set_cells(path, column, _is_front, value) == 1
    rows, manifest = build(tmp_path, model, "waymo", fx.root)
    check(rows, manifest, lambda r: r["camera"] == "FRONT", [str(path), "camera FRONT"], "camera")


def test_waymo_nan_vehicle_pose_fails_that_frames_rows(tmp_path, model) -> None:
    fx = write_waymo_fixture(tmp_path / "waymo", frames=6)
    path = fx.root / "vehicle_pose" / f"{fx.segment}.parquet"
    ts = sorted(fx.frame_timestamps)[5]
    column = "[VehiclePoseComponent].world_from_vehicle.transform"
    assert _set_cells(path, column, lambda r: r["key.frame_timestamp_micros"] == ts, lambda v: [NAN] * 16) == 1
    rows, manifest = build(tmp_path, model, "waymo", fx.root)
    check(rows, manifest, lambda r: r["frame_index"] == 1, [str(path), f"frame {ts}"], "frame")


def test_waymo_inf_camera_pose_fails_that_image_row(tmp_path, model) -> None:
    fx = write_waymo_fixture(tmp_path / "waymo", frames=6)
    path = fx.root / "camera_image" / f"{fx.segment}.parquet"
    ts = sorted(fx.frame_timestamps)[0]
    column = "[CameraImageComponent].pose.transform"

    def pose(v):
        return [INF if i == 3 else x for i, x in enumerate(v)]

    assert _set_cells(path, column, lambda r: _is_front(r) and r["key.frame_timestamp_micros"] == ts, pose) == 1
    rows, manifest = build(tmp_path, model, "waymo", fx.root)
    bad = lambda r: r["camera"] == "FRONT" and r["frame_index"] == 0  # noqa: E731
    check(rows, manifest, bad, [str(path), f"camera FRONT at frame {ts}"], "camera")


# ------------------------------------------------------------------------------------------------
# OpenScene


def _openscene(tmp_path: Path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, scenes_per_log=1, ground_points=200)
    (log,) = fx.logs
    return fx, fx.root / "meta_datas" / "mini" / f"{log}.pkl", fx.infos[log]


OPENSCENE_CAMERA_CASES = {
    "K_all_zero": lambda c: c.update(cam_intrinsic=np.zeros((3, 3))),
    "fx_zero": lambda c: c["cam_intrinsic"].__setitem__((0, 0), 0.0),
    "negative_focal": lambda c: c["cam_intrinsic"].__setitem__((1, 1), -100.0),
    "K_nan": lambda c: c["cam_intrinsic"].__setitem__((0, 0), NAN),
    "non_rotation": lambda c: c.update(sensor2lidar_rotation=c["sensor2lidar_rotation"] * 1.1),
    "inf_translation": lambda c: c.update(sensor2lidar_translation=np.array([INF, 0.0, 0.0])),
}


@pytest.mark.parametrize("case", list(OPENSCENE_CAMERA_CASES))
def test_openscene_bad_camera_record_fails_only_that_row(tmp_path, model, case) -> None:
    fx, pkl, infos = _openscene(tmp_path)
    cam = infos[0]["cams"]["CAM_L1"]
    cam["cam_intrinsic"] = np.array(cam["cam_intrinsic"], dtype=np.float64)
    OPENSCENE_CAMERA_CASES[case](cam)
    pkl.write_bytes(pickle.dumps(infos, protocol=pickle.HIGHEST_PROTOCOL))
    rows, manifest = build(tmp_path, model, "openscene", fx.root)
    bad = lambda r: r["camera"] == "CAM_L1" and r["frame_index"] == 0  # noqa: E731
    check(rows, manifest, bad, [str(pkl), f"frame {infos[0]['token']} camera CAM_L1"], "camera")


@pytest.mark.parametrize(
    "key, value",
    [
        ("ego2global_rotation", np.array([NAN, 0.0, 0.0, 0.0])),
        ("ego2global_rotation", np.zeros(4)),
        ("ego2global_translation", np.array([0.0, INF, 0.0])),
    ],
)
def test_openscene_bad_ego_pose_fails_that_frames_rows(tmp_path, model, key, value) -> None:
    fx, pkl, infos = _openscene(tmp_path)
    infos[1][key] = value
    infos[1].pop("ego2global", None)
    pkl.write_bytes(pickle.dumps(infos, protocol=pickle.HIGHEST_PROTOCOL))
    rows, manifest = build(tmp_path, model, "openscene", fx.root)
    check(rows, manifest, lambda r: r["frame_index"] == 1, [str(pkl), f"frame {infos[1]['token']}", key], "frame")


# ------------------------------------------------------------------------------------------------
# The validation helpers themselves


def test_validate_helpers_state_their_tolerances() -> None:
    from labelgen.adapters import validate as v

    assert v.ROTATION_TOL == 1e-3 and v.QUATERNION_NORM_TOL == 1e-3
    c, s = math.cos(0.3), math.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(v.rotation(np.round(R, 4), "f", project=True), R, atol=1e-4)
    for bad, what in [(R * 1.1, "not a rotation"), (-R, "det"), (R * NAN, "not finite")]:
        with pytest.raises(v.GeometryError, match=re.escape("f: rotation ") + f".*{what}"):
            v.rotation(bad, "f")
    np.testing.assert_allclose(np.linalg.norm(v.quaternion([1.0005, 0, 0, 0], "f")), 1.0)
    for q in ([0, 0, 0, 0], [NAN, 0, 0, 0], [1.01, 0, 0, 0]):
        with pytest.raises(v.GeometryError, match="f: rotation quaternion"):
            v.quaternion(q, "f")
    for K in (np.zeros((3, 3)), np.diag([0.0, 1.0, 1.0]), np.diag([1.0, -1.0, 1.0]), np.diag([NAN, 1.0, 1.0])):
        with pytest.raises(v.GeometryError, match="f: camera intrinsics"):
            v.intrinsics(K, "f")
    with pytest.raises(v.GeometryError, match="last row"):
        v.intrinsics([[1, 0, 0], [0, 1, 0], [0, 0, 2]], "f")


def test_camera_and_frame_refuse_non_finite_geometry_by_themselves() -> None:
    """The safety net in labelgen.types for adapters that do not validate."""
    from labelgen.adapters import DatasetError
    from labelgen.types import Camera, Frame

    cam = Camera("c", "img.png", 10, 10, np.diag([NAN, 1.0, 1.0]), np.eye(4), np.eye(4), 0, lambda: b"")
    assert "K is not finite" in cam.error and np.array_equal(cam.K, np.eye(3))
    cam = Camera("c", "img.png", 10, 10, np.eye(3), np.eye(4), np.full((4, 4), INF), 0, lambda: b"")
    assert "T_world_ego is not finite" in cam.error and np.array_equal(cam.T_world_ego, np.eye(4))
    frame = Frame("s", 3, 0, [], lambda: np.zeros((0, 3)), np.full((4, 4), NAN))
    assert "not finite" in frame.error and np.array_equal(frame.T_world_ego, np.eye(4))
    with pytest.raises(DatasetError, match="frame 3"):
        frame.load_points()


def test_kitti_drive_unchanged_build_has_no_error_rows(tmp_path, model) -> None:
    """The reference for the KITTI cases: the untouched fixture labels every row."""
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6)
    rows, manifest = build(tmp_path, model, "kitti", fx.root)
    assert manifest["totals"]["errors"] == 0 and {r["camera"] for r in rows} == {"image_02", "image_03"}
    assert all(r["scene"] == DRIVE for r in rows)


def test_zero_byte_lidar_file_is_an_error_row_naming_it_not_few_lidar_points(tmp_path, model) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=6)
    empty = fx.drive_dir / "velodyne_points" / "data" / "0000000005.bin"
    empty.write_bytes(b"")
    rows, manifest = build(tmp_path, model, "kitti", fx.root)
    check(rows, manifest, lambda r: r["frame_index"] == 1, [str(empty), "empty (0 bytes)"], "lidar")
