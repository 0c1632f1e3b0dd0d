"""Synthetic Waymo Open Dataset v2 segment with known geometry, written with the released v2 column names and types.

Public: :func:`write_waymo_fixture` -> :class:`WaymoFixture`.

The world is a closed box (ground z = 0, walls at x = +-WALL_M, y = +-WALL_M, no ceiling needed
because every beam points below the horizon or hits a wall first). The ego drives along a gentle
curve with small roll and pitch. For each LiDAR pixel the fixture casts the pixel's ray with its
own scalar code (``math``, explicit matrix products -- deliberately not the adapter's code),
intersects it with the box, stores the range as float32 (as Waymo does) and records the true world
point recomputed from that stored range. The TOP LiDAR has per-pixel poses sampled along the sweep
(the ego moves while it spins) and explicit beam inclinations; the FRONT LiDAR has null
``beam_inclination.values`` (uniform fallback) and no pixel poses. Every stored number (poses,
extrinsics, pixel poses) is rounded to its on-disk type before the truth is computed from it, so the
truth is exact for what is on disk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

WALL_M = 30.0
CAMERA_IDS = {"FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
LASER_IDS = {"TOP": 1, "FRONT": 2}
# Camera yaw (rad, about vehicle z) and small pitch down; mounted like Waymo's ring.
CAMERA_MOUNTS = {
    "FRONT": (0.0, 0.02, (1.54, -0.02, 2.12)),
    "FRONT_LEFT": (math.radians(45), 0.03, (1.50, 0.10, 2.10)),
    "FRONT_RIGHT": (math.radians(-45), 0.01, (1.50, -0.10, 2.10)),
    "SIDE_LEFT": (math.radians(90), 0.0, (1.40, 0.15, 2.05)),
    "SIDE_RIGHT": (math.radians(-90), 0.04, (1.40, -0.15, 2.05)),
}
CAMERA_SIZE = {
    "FRONT": (96, 64),
    "FRONT_LEFT": (96, 64),
    "FRONT_RIGHT": (96, 64),
    "SIDE_LEFT": (96, 48),
    "SIDE_RIGHT": (96, 48),
}
TOP_SHAPE = (6, 20)  # rows (beams), columns (azimuth bins)
FRONT_SHAPE = (4, 10)
TOP_INCLINATIONS = [-0.30, -0.22, -0.15, -0.09, -0.04, 0.0]  # lowest beam first, as Waymo stores them
FRONT_INCLINATION_RANGE = (-1.2, 0.1)
SWEEP_S = 0.1


@dataclass
class WaymoFixture:
    root: Path
    segment: str
    frame_timestamps: list[int]
    # (frame_timestamp, laser, return) -> true world points (N, 3), row-major pixel order
    points_world: dict[tuple[int, str, int], np.ndarray] = field(default_factory=dict)
    # camera -> Waymo-native calibration (f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3, extrinsic 4x4, w, h)
    camera_calibration: dict[str, dict] = field(default_factory=dict)
    # (frame_timestamp, camera) -> (pose 4x4 vehicle->world as stored, pose_timestamp s, JPEG bytes)
    camera_rows: dict[tuple[int, str], tuple[np.ndarray, float, bytes]] = field(default_factory=dict)
    vehicle_poses: dict[int, np.ndarray] = field(default_factory=dict)


# ---- independent scalar geometry ------------------------------------------------------------


def _matmul(A: list[list[float]], B: list[list[float]]) -> list[list[float]]:
    return [[sum(A[i][k] * B[k][j] for k in range(len(B))) for j in range(len(B[0]))] for i in range(len(A))]


def _rot_rpy(roll: float, pitch: float, yaw: float) -> list[list[float]]:
    Rx = [[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]]
    Ry = [[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]]
    Rz = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    return _matmul(Rz, _matmul(Ry, Rx))


def _T(R: list[list[float]], t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.array(R, dtype=np.float64)
    T[:3, 3] = t
    return T


def _ego_state(t_s: float) -> tuple[float, float, float, float, float, float]:
    """roll, pitch, yaw, x, y, z of the ego at time t (s since segment start): 8 m/s on a slow curve."""
    yaw = 0.3 + 0.2 * t_s
    x = -5.0 + 8.0 * t_s
    y = 2.0 + 0.8 * t_s * t_s
    return 0.01 + 0.02 * t_s, -0.015 + 0.01 * t_s, yaw, x, y, 0.05 * t_s


def _box_hit(origin: np.ndarray, direction: np.ndarray) -> float:
    """Distance along a unit ray from inside the box to its first wall or the ground."""
    best = math.inf
    for axis, value in ((0, WALL_M), (0, -WALL_M), (1, WALL_M), (1, -WALL_M), (2, 0.0)):
        d = direction[axis]
        if abs(d) < 1e-12:
            continue
        t = (value - origin[axis]) / d
        if 1e-6 < t < best:
            best = t
    return best


def _rounded(T: np.ndarray, float32: bool) -> np.ndarray:
    return T.astype(np.float32).astype(np.float64) if float32 else T.copy()


# ---- writer -------------------------------------------------------------------------------------


def write_waymo_fixture(
    root: str | Path,
    segment: str = "1234567890123456789_1000_000_1020_000",
    frames: int = 10,
    float32_transforms: bool = False,
    string_enums: bool = False,
    camera_rows_per_group: int | None = None,
    start_us: int = 1_552_440_195_362_591,
) -> WaymoFixture:
    """Write every component of one segment under ``root/<component>/<segment>.parquet``.

    ``float32_transforms`` stores every transform as ``fixed_size_list<float>[16]`` (as the real
    vehicle_pose file does); ``string_enums`` stores camera/laser names as strings ('FRONT');
    ``camera_rows_per_group`` sets the camera_image row-group size (default: one frame per group).
    """
    root = Path(root)
    fx = WaymoFixture(root=root, segment=segment, frame_timestamps=[])
    tf_type = pa.list_(pa.float32() if float32_transforms else pa.float64(), 16)
    cam_type = pa.string() if string_enums else pa.int8()

    def enum(name: str, ids: dict[str, int]):
        return name if string_enums else ids[name]

    timestamps = [start_us + 100_000 * k + (k * 37) % 23 for k in range(frames)]  # ~10 Hz with jitter
    fx.frame_timestamps = timestamps

    def pose_at(t_us: float) -> np.ndarray:
        roll, pitch, yaw, x, y, z = _ego_state((t_us - start_us) * 1e-6)
        return _T(_rot_rpy(roll, pitch, yaw), (x, y, z))

    # vehicle_pose: the frame pose is mid-sweep, as in Waymo.
    vp_rows = []
    for ts in timestamps:
        T = _rounded(pose_at(ts + 0.5 * SWEEP_S * 1e6), float32_transforms)
        fx.vehicle_poses[ts] = T
        vp_rows.append(T.ravel().tolist())
    # Rows written out of time order on purpose: the adapter must sort.
    perm = list(range(frames))[::-1]
    _write(
        root / "vehicle_pose" / f"{segment}.parquet",
        {
            "key.segment_context_name": (pa.string(), [segment] * frames),
            "key.frame_timestamp_micros": (pa.int64(), [timestamps[i] for i in perm]),
            "[VehiclePoseComponent].world_from_vehicle.transform": (tf_type, [vp_rows[i] for i in perm]),
        },
    )

    _write_cameras(
        root, segment, fx, timestamps, pose_at, float32_transforms, tf_type, cam_type, enum, camera_rows_per_group
    )
    _write_lidars(root, segment, fx, timestamps, pose_at, start_us, float32_transforms, tf_type, cam_type, enum)
    return fx


def _write(path: Path, columns: dict[str, tuple[pa.DataType, list]], row_group_size: int | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    table = pa.table({name: pa.array(values, type=typ) for name, (typ, values) in columns.items()})
    pq.write_table(table, path, row_group_size=row_group_size)


def _write_cameras(root, segment, fx, timestamps, pose_at, f32, tf_type, cam_type, enum, rows_per_group) -> None:
    names = list(CAMERA_IDS)
    calib: dict[str, list] = {
        k: [] for k in ("name", "f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3", "ext", "w", "h")
    }
    for i, name in enumerate(names):
        yaw, pitch, t = CAMERA_MOUNTS[name]
        E = _rounded(_T(_rot_rpy(0.005 * i, pitch, yaw), t), f32)
        w, h = CAMERA_SIZE[name]
        c = {
            "f_u": 70.0 + 3 * i,
            "f_v": 70.5 + 3 * i,
            "c_u": w / 2 + 0.37,
            "c_v": h / 2 - 0.21,
            "k1": -0.06 + 0.01 * i,
            "k2": 0.012,
            "p1": 0.0011,
            "p2": -0.0007,
            "k3": -0.002,
            "ext": E,
            "w": w,
            "h": h,
        }
        fx.camera_calibration[name] = c
        calib["name"].append(enum(name, CAMERA_IDS))
        for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3", "w", "h"):
            calib[k].append(c[k])
        calib["ext"].append(E.ravel().tolist())
    C = "[CameraCalibrationComponent]"
    _write(
        root / "camera_calibration" / f"{segment}.parquet",
        {
            "key.segment_context_name": (pa.string(), [segment] * len(names)),
            "key.camera_name": (cam_type, calib["name"]),
            **{
                f"{C}.intrinsic.{k}": (pa.float64(), calib[k])
                for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")
            },
            f"{C}.extrinsic.transform": (tf_type, calib["ext"]),
            f"{C}.width": (pa.int32(), calib["w"]),
            f"{C}.height": (pa.int32(), calib["h"]),
            f"{C}.rolling_shutter_direction": (pa.int8(), [2] * len(names)),
        },
    )

    IMG = "[CameraImageComponent]"
    cols: dict[str, list] = {k: [] for k in ("seg", "ts", "cam", "img", "pose", "pt", "sh", "trig", "done")}
    for ts in timestamps:
        for i, name in enumerate(names):
            pose_t_s = ts * 1e-6 + 0.03 + 0.011 * i
            pose = _rounded(pose_at(pose_t_s * 1e6), f32)
            w, h = CAMERA_SIZE[name]
            img = np.zeros((h, w, 3), np.uint8)
            img[..., 0] = np.arange(w, dtype=np.uint8)[None, :] * 2
            img[..., 1] = np.arange(h, dtype=np.uint8)[:, None] * 3
            img[..., 2] = (40 * i + (ts // 100_000) % 50) % 256
            ok, enc = cv2.imencode(".jpg", img)
            jpeg = enc.tobytes()
            fx.camera_rows[(ts, name)] = (pose, pose_t_s, jpeg)
            cols["seg"].append(segment)
            cols["ts"].append(ts)
            cols["cam"].append(enum(name, CAMERA_IDS))
            cols["img"].append(jpeg)
            cols["pose"].append(pose.ravel().tolist())
            cols["pt"].append(pose_t_s)
            cols["sh"].append(0.004)
            cols["trig"].append(pose_t_s - 0.012)
            cols["done"].append(pose_t_s + 0.012)
    n = len(cols["ts"])
    _write(
        root / "camera_image" / f"{segment}.parquet",
        {
            "key.segment_context_name": (pa.string(), cols["seg"]),
            "key.frame_timestamp_micros": (pa.int64(), cols["ts"]),
            "key.camera_name": (cam_type, cols["cam"]),
            f"{IMG}.image": (pa.binary(), cols["img"]),
            f"{IMG}.pose.transform": (tf_type, cols["pose"]),
            **{f"{IMG}.velocity.linear_velocity.{a}": (pa.float32(), [8.0 * (a == "x")] * n) for a in "xyz"},
            **{f"{IMG}.velocity.angular_velocity.{a}": (pa.float64(), [0.2 * (a == "z")] * n) for a in "xyz"},
            f"{IMG}.pose_timestamp": (pa.float64(), cols["pt"]),
            f"{IMG}.rolling_shutter_params.shutter": (pa.float64(), cols["sh"]),
            f"{IMG}.rolling_shutter_params.camera_trigger_time": (pa.float64(), cols["trig"]),
            f"{IMG}.rolling_shutter_params.camera_readout_done_time": (pa.float64(), cols["done"]),
        },
        row_group_size=rows_per_group or len(names),
    )


def _laser_setup(f32: bool) -> dict[str, dict]:
    top_E = _rounded(_T(_rot_rpy(0.004, -0.006, 0.12), (1.43, 0.0, 2.18)), f32)
    front_E = _rounded(_T(_rot_rpy(0.0, 0.35, 0.05), (4.07, 0.01, 0.69)), f32)
    lo, hi = FRONT_INCLINATION_RANGE
    front_incl = [lo + (i + 0.5) / FRONT_SHAPE[0] * (hi - lo) for i in range(FRONT_SHAPE[0])]
    return {
        "TOP": {
            "E": top_E,
            "shape": TOP_SHAPE,
            "incl": TOP_INCLINATIONS,
            "min": TOP_INCLINATIONS[0],
            "max": TOP_INCLINATIONS[-1],
            "stored": TOP_INCLINATIONS,
        },
        "FRONT": {"E": front_E, "shape": FRONT_SHAPE, "incl": front_incl, "min": lo, "max": hi, "stored": None},
    }


def _write_lidars(root, segment, fx, timestamps, pose_at, start_us, f32, tf_type, cam_type, enum) -> None:
    lasers = _laser_setup(f32)
    L = "[LiDARCalibrationComponent]"
    _write(
        root / "lidar_calibration" / f"{segment}.parquet",
        {
            "key.segment_context_name": (pa.string(), [segment] * len(lasers)),
            "key.laser_name": (cam_type, [enum(n, LASER_IDS) for n in lasers]),
            f"{L}.extrinsic.transform": (tf_type, [lasers[n]["E"].ravel().tolist() for n in lasers]),
            f"{L}.beam_inclination.min": (pa.float64(), [lasers[n]["min"] for n in lasers]),
            f"{L}.beam_inclination.max": (pa.float64(), [lasers[n]["max"] for n in lasers]),
            f"{L}.beam_inclination.values": (pa.list_(pa.float64()), [lasers[n]["stored"] for n in lasers]),
        },
    )
    shape_type = pa.list_(pa.int32(), 3)
    lid: dict[str, list] = {k: [] for k in ("seg", "ts", "laser", "v1", "s1", "v2", "s2")}
    pose_rows: dict[str, list] = {k: [] for k in ("seg", "ts", "laser", "v", "s")}
    for ts in timestamps:
        frame_pose = fx.vehicle_poses[ts]
        for name, cfg in lasers.items():
            H, W = cfg["shape"]
            E = cfg["E"]
            az_corr = math.atan2(E[1, 0], E[0, 0])
            incl_rows = list(reversed(cfg["incl"]))  # row 0 = highest beam
            pose_img = np.zeros((H, W, 6), np.float32)
            ret1 = np.zeros((H, W, 4), np.float32)
            ret2 = np.zeros((H, W, 4), np.float32)
            pts1, pts2 = [], []
            for row in range(H):
                for col in range(W):
                    if name == "TOP":
                        # The TOP LiDAR spins clockwise from the back over the sweep; each column
                        # is fired at its own time, so its vehicle pose differs.
                        t_px = ts + SWEEP_S * 1e6 * (col + 0.5) / W
                        state = _ego_state((t_px - start_us) * 1e-6)
                        pose_img[row, col] = state
                        st = [float(v) for v in pose_img[row, col]]  # as stored (float32)
                        T_world_vehicle_px = _T(_rot_rpy(st[0], st[1], st[2]), (st[3], st[4], st[5]))
                    else:
                        T_world_vehicle_px = frame_pose
                    incl = incl_rows[row]
                    az = ((W - col - 0.5) / W * 2.0 - 1.0) * math.pi - az_corr
                    d_sensor = np.array([math.cos(az) * math.cos(incl), math.sin(az) * math.cos(incl), math.sin(incl)])
                    T_world_sensor = T_world_vehicle_px @ E
                    origin = T_world_sensor[:3, 3]
                    d_world = T_world_sensor[:3, :3] @ d_sensor
                    # The stored range is along the sensor-frame unit ray; with float32-stored
                    # (not exactly orthonormal) rotations d_world is unit only to ~1e-7, and the
                    # truth point uses d_world unnormalised, exactly like the sensor maths does.
                    if (row * W + col) % 7 == 3:
                        continue  # no return
                    r_true = _box_hit(origin, d_world / np.linalg.norm(d_world))
                    r1 = float(np.float32(r_true))
                    ret1[row, col] = (r1, 0.5, 0.1, 0.0)
                    pts1.append(origin + d_world * r1)
                    if (row + col) % 3 == 0 and r1 > 3.0:
                        r2 = float(np.float32(r1 * 0.61))  # e.g. a semi-transparent object in front
                        ret2[row, col] = (r2, 0.2, 0.3, 0.0)
                        pts2.append(origin + d_world * r2)
            fx.points_world[(ts, name, 1)] = np.array(pts1).reshape(-1, 3)
            fx.points_world[(ts, name, 2)] = np.array(pts2).reshape(-1, 3)
            lid["seg"].append(segment)
            lid["ts"].append(ts)
            lid["laser"].append(enum(name, LASER_IDS))
            lid["v1"].append(ret1.ravel().tolist())
            lid["s1"].append([H, W, 4])
            lid["v2"].append(ret2.ravel().tolist())
            lid["s2"].append([H, W, 4])
            if name == "TOP":
                pose_rows["seg"].append(segment)
                pose_rows["ts"].append(ts)
                pose_rows["laser"].append(enum(name, LASER_IDS))
                pose_rows["v"].append(pose_img.ravel().tolist())
                pose_rows["s"].append([H, W, 6])
    D = "[LiDARComponent]"
    _write(
        root / "lidar" / f"{segment}.parquet",
        {
            "key.segment_context_name": (pa.string(), lid["seg"]),
            "key.frame_timestamp_micros": (pa.int64(), lid["ts"]),
            "key.laser_name": (cam_type, lid["laser"]),
            f"{D}.range_image_return1.values": (pa.list_(pa.float32()), lid["v1"]),
            f"{D}.range_image_return1.shape": (shape_type, lid["s1"]),
            f"{D}.range_image_return2.values": (pa.list_(pa.float32()), lid["v2"]),
            f"{D}.range_image_return2.shape": (shape_type, lid["s2"]),
        },
        row_group_size=len(lasers),
    )
    P = "[LiDARPoseComponent]"
    _write(
        root / "lidar_pose" / f"{segment}.parquet",
        {
            "key.segment_context_name": (pa.string(), pose_rows["seg"]),
            "key.frame_timestamp_micros": (pa.int64(), pose_rows["ts"]),
            "key.laser_name": (cam_type, pose_rows["laser"]),
            f"{P}.range_image_return1.values": (pa.list_(pa.float32()), pose_rows["v"]),
            f"{P}.range_image_return1.shape": (shape_type, pose_rows["s"]),
        },
        row_group_size=1,
    )
