"""A tiny DDAD dataset in TRI's DGP JSON layout, from known geometry.

Public: :func:`write_ddad_fixture` -> :class:`DdadFixture`; :data:`CAMERAS`, :func:`stem_to_rfc3339`.

Layout written (as the DDAD download and dgp's test scenes)::

    root/ddad.json                                   SceneDataset: scene_splits {"0": train, "1": val}
    root/<scene>/scene_<sha1>.json                   Scene: samples (10 Hz) and data (datums, linked lists)
    root/<scene>/calibration/<sha1>.json             names / intrinsics / extrinsics (parallel lists)
    root/<scene>/point_cloud/LIDAR/<stem>.npz        np.savez_compressed(data=(N, 4) float64 X Y Z INTENSITY)
    root/<scene>/rgb/CAMERA_0X/<stem>.png            WIDTH x HEIGHT PNG

Known geometry: the vehicle drives along x with a slow yaw (``vehicle_poses``); datum poses are
sensor -> world (``pose_WS = T_world_vehicle · T_vehicle_sensor``), calibration extrinsics are
sensor -> vehicle. Unlike real DDAD, the LiDAR extrinsic is *not* the identity (0.2 m forward,
1.9 m up, 1 degree yaw), so a test can tell the LiDAR pose from the vehicle pose. The LiDAR sees
a wall 15 m ahead and the ground. Timestamps follow DDAD's quirk: file stems count 1e-7 s, and
``id.timestamp`` is the RFC 3339 string of the stem read as microseconds (year 2463).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

__all__ = ["write_ddad_fixture", "DdadFixture", "CAMERAS", "stem_to_rfc3339", "WIDTH", "HEIGHT"]

CAMERAS = ("CAMERA_01", "CAMERA_05", "CAMERA_06")
WIDTH, HEIGHT = 64, 40
# name -> (yaw of the optical axis about vehicle z, translation in the vehicle frame, fx, cx, cy)
_CAMERA_MOUNTS = {
    "CAMERA_01": (math.radians(2.0), (1.65, 0.05, 1.35), 70.0, 31.7, 20.4),
    "CAMERA_05": (math.radians(50.0), (1.60, 0.40, 1.36), 35.0, 32.3, 19.1),
    "CAMERA_06": (math.radians(-52.0), (1.60, -0.45, 1.37), 36.0, 31.1, 20.8),
}
LIDAR_EXTRINSIC = (math.radians(1.0), (0.2, 0.0, 1.9))
_STEM0 = 15569195938203752  # 1e-7 s units (DDAD file stems)
_SAMPLE_STEP = 1_000_000  # 0.1 s in 1e-7 s units: 10 Hz
_CAMERA_DELAY = 211_478  # camera exposure ~21 ms after the LiDAR, in 1e-7 s units


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _T(R: np.ndarray, t: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _quat(R: np.ndarray) -> dict[str, float]:
    """Unit quaternion {qw, qx, qy, qz} of a rotation matrix (qw >= 0)."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0, R[1, 0] - R[0, 1])
    return {"qw": w, "qx": x, "qy": y, "qz": z}


def _pose(T: np.ndarray) -> dict:
    return {"rotation": _quat(T[:3, :3]), "translation": dict(zip("xyz", map(float, T[:3, 3]), strict=True))}


def pose_from_json(pose: dict) -> np.ndarray:
    """4x4 of a DGP pose dict (Hamilton quaternion written out by hand)."""
    q = pose["rotation"]
    w, x, y, z = q["qw"], q["qx"], q["qy"], q["qz"]
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    t = pose["translation"]
    return _T(R, (t["x"], t["y"], t["z"]))


def camera_to_vehicle(name: str) -> np.ndarray:
    """T_vehicle_cam of a fixture camera: OpenCV axes, looking along its yaw, pitched 1 deg down."""
    yaw, t, *_ = _CAMERA_MOUNTS[name]
    axes = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam z -> vehicle x, x -> -y, y -> -z
    c, s = math.cos(math.radians(-1.0)), math.sin(math.radians(-1.0))
    pitch = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return _T(_rot_z(yaw) @ axes @ pitch, t)


def stem_to_rfc3339(stem: int) -> str:
    """DDAD's ``id.timestamp``: the 1e-7 s file stem written as if it counted microseconds."""
    seconds, micros = divmod(stem, 1_000_000)
    days, rest = divmod(seconds, 86400)
    date = dt.date.fromordinal(dt.date(1970, 1, 1).toordinal() + days)
    h, rest = divmod(rest, 3600)
    m, s = divmod(rest, 60)
    return f"{date.isoformat()}T{h:02d}:{m:02d}:{s:02d}.{micros:06d}Z"


def _sha1(text: str) -> str:
    return hashlib.sha1(text.encode()).hexdigest()


@dataclass
class DdadFixture:
    """What was written: root, scene folders, their scene JSON paths (relative to root), and the
    known geometry (vehicle pose per scene and sample, extrinsics, LiDAR points in the sensor frame)."""

    root: Path
    scenes: list[str]
    scene_json: dict[str, str] = field(default_factory=dict)  # scene -> root-relative scene JSON path
    vehicle_poses: dict[str, list[np.ndarray]] = field(default_factory=dict)  # T_world_vehicle per sample
    T_vehicle_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_vehicle_cam: dict[str, np.ndarray] = field(default_factory=dict)
    K: dict[str, np.ndarray] = field(default_factory=dict)
    lidar_points: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # (scene, sample) -> (N, 3) sensor


def write_ddad_fixture(
    root: str | Path,
    scenes: tuple[str, ...] = ("000000",),
    samples: int = 6,
    cameras: tuple[str, ...] = CAMERAS,
    lowercase_datums: bool = False,
    points: int = 400,
    seed: int = 0,
    sample_step: int = _SAMPLE_STEP,
) -> DdadFixture:
    """Write ``scenes`` (all in the train split; the last one also in val when there are several)
    of ``samples`` 10 Hz samples each under ``root`` and return what was written.

    ``sample_step``: time between samples in DDAD's 1e-7 s units (default 0.1 s = 10 Hz;
    ``10 * _SAMPLE_STEP`` writes a 1 Hz scene)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    fx = DdadFixture(root=root, scenes=list(scenes))
    yaw_l, t_l = LIDAR_EXTRINSIC
    fx.T_vehicle_lidar = _T(_rot_z(yaw_l), t_l)
    for name in cameras:
        _, _, f, cx, cy = _CAMERA_MOUNTS[name]
        fx.T_vehicle_cam[name] = camera_to_vehicle(name)
        fx.K[name] = np.array([[f, 0.0, cx], [0.0, f * 1.002, cy], [0.0, 0.0, 1.0]])
    names = ["LIDAR", *cameras]
    calibration = {
        "names": names,
        "intrinsics": [{"cx": 0.0, "cy": 0.0, "fx": 0.0, "fy": 0.0, "skew": 0.0}]
        + [
            {"cx": fx.K[c][0, 2], "cy": fx.K[c][1, 2], "fx": fx.K[c][0, 0], "fy": fx.K[c][1, 1], "skew": 0.0}
            for c in cameras
        ],
        "extrinsics": [_pose(fx.T_vehicle_lidar)] + [_pose(fx.T_vehicle_cam[c]) for c in cameras],
    }
    calib_text = json.dumps(calibration, indent=1)
    calib_key = _sha1(calib_text)
    for si, scene in enumerate(scenes):
        scene_dir = root / scene
        (scene_dir / "calibration").mkdir(parents=True, exist_ok=True)
        (scene_dir / "calibration" / f"{calib_key}.json").write_text(calib_text)
        data: list[dict] = []
        sample_records: list[dict] = []
        keys: dict[str, list[str]] = {n: [] for n in names}
        fx.vehicle_poses[scene] = []
        for k in range(samples):
            stem_l = _STEM0 + 600_000_000 * si + sample_step * k
            T_wv = _T(_rot_z(0.4 + 0.02 * k), (400.0 + 1.2 * k, -259.0 + 0.3 * k, 12.5))
            fx.vehicle_poses[scene].append(T_wv)
            # LiDAR: a wall 15 m ahead of the vehicle and the ground, in the LiDAR sensor frame.
            n = points // 2
            wall_v = np.column_stack([np.full(n, 15.0), rng.uniform(-12, 12, n), rng.uniform(0.0, 4.0, n)])
            ground_v = np.column_stack([rng.uniform(3, 30, n), rng.uniform(-15, 15, n), np.zeros(n)])
            pts_v = np.concatenate([wall_v, ground_v])
            T_lv = np.linalg.inv(fx.T_vehicle_lidar)
            pts_s = pts_v @ T_lv[:3, :3].T + T_lv[:3, 3]
            fx.lidar_points[(scene, k)] = pts_s
            npz_rel = f"point_cloud/LIDAR/{stem_l}.npz"
            (scene_dir / npz_rel).parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(scene_dir / npz_rel, data=np.column_stack([pts_s, rng.uniform(0, 1, len(pts_s))]))
            datum_keys = []
            for name in names:
                key = _sha1(f"{scene}/{name}/{k}")
                keys[name].append(key)
                datum_keys.append(key)
                if name == "LIDAR":
                    stem = stem_l
                    payload = {
                        "point_cloud": {
                            "annotations": {},
                            "filename": npz_rel,
                            "metadata": {},
                            "point_fields": [],
                            "point_format": ["X", "Y", "Z", "INTENSITY"],
                            "pose": _pose(T_wv @ fx.T_vehicle_lidar),
                        }
                    }
                else:
                    stem = stem_l + _CAMERA_DELAY + 10 * names.index(name)
                    rel = f"rgb/{name}/{stem}.png"
                    (scene_dir / rel).parent.mkdir(parents=True, exist_ok=True)
                    img = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
                    img[:, :, 1] = (np.arange(WIDTH)[None, :] * 3 + 20 * k) % 256
                    img[:, :, 2] = 40 * names.index(name)
                    (scene_dir / rel).write_bytes(cv2.imencode(".png", img)[1].tobytes())
                    # DDAD encodes no ego motion between LiDAR and camera times: pose = vehicle pose · extrinsic
                    payload = {
                        "image": {
                            "annotations": {},
                            "channels": 3,
                            "filename": rel,
                            "height": HEIGHT,
                            "metadata": {},
                            "pose": _pose(T_wv @ fx.T_vehicle_cam[name]),
                            "width": WIDTH,
                        }
                    }
                datum_name = name.lower() if lowercase_datums else name
                data.append(
                    {
                        "datum": payload,
                        "id": {
                            "index": str(k),
                            "log": "FIXTURE_LOG",
                            "name": datum_name,
                            "timestamp": stem_to_rfc3339(stem),
                        },
                        "key": key,
                    }
                )
            sample_records.append(
                {
                    "calibration_key": calib_key,
                    "datum_keys": datum_keys,
                    "id": {"index": str(k), "log": "FIXTURE_LOG", "name": "", "timestamp": stem_to_rfc3339(stem_l)},
                    "metadata": {},
                }
            )
        by_key = {d["key"]: d for d in data}
        for name in names:  # per-sensor linked lists
            for i, key in enumerate(keys[name]):
                by_key[key]["prev_key"] = keys[name][i - 1] if i > 0 else ""
                by_key[key]["next_key"] = keys[name][i + 1] if i + 1 < len(keys[name]) else ""
        scene_doc = {
            "data": data,
            "description": "labelgen test scene",
            "log": "FIXTURE_LOG",
            "metadata": {},
            "name": scene,
            "ontologies": {},
            "samples": sample_records,
        }
        text = json.dumps(scene_doc)
        rel_json = f"{scene}/scene_{_sha1(text)}.json"
        (root / rel_json).write_text(text)
        fx.scene_json[scene] = rel_json
    splits = {"0": {"filenames": [fx.scene_json[s] for s in scenes]}}
    if len(scenes) > 1:
        splits["1"] = {"filenames": [fx.scene_json[scenes[-1]]]}
    dataset = {
        "metadata": {"name": "labelgen_ddad_fixture", "version": "1", "description": "tiny DDAD-layout fixture"},
        "scene_splits": splits,
    }
    (root / "ddad.json").write_text(json.dumps(dataset, indent=1))
    return fx
