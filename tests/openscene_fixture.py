"""A small OpenScene v1.1 dataset in the released on-disk layout, from known geometry.

Public: :func:`write_openscene_fixture`, :class:`OpenSceneFixture`, :data:`CAMERAS`,
:data:`DEFAULT_PCD_FIELDS`, :func:`write_pcd`, :func:`camera_to_ego`.

Layout written (``layout="openscene"``; ``"navsim"`` writes ``navsim_logs/<split>`` instead of
``meta_datas/<split>``)::

    root/meta_datas/<split>/<log>.pkl                   list of frame dicts (OpenScene keys), highest protocol
    root/sensor_blobs/<split>/<log>/CAM_XX/<hex>.jpg    width x height JPEG, markers drawn as white dots
    root/sensor_blobs/<split>/<log>/MergedPointCloud/<hex>.pcd   binary PCD, ego frame, mixed field types

Known geometry (so tests can check every convention independently of the adapter):

* ``markers``: fixed world points on a ring (radius 25 m) around the trajectory. Each image shows
  every marker that projects into it as an anti-aliased white dot, drawn where OpenCV's
  ``cv2.projectPoints`` (an independent implementation of the pinhole + k1,k2,p1,p2,k3 model) puts
  it, shifted by half a pixel to labelgen's convention (pixel (i, j) covers [i, i+1) x [j, j+1)).
* the LiDAR of each frame = markers + seeded random ground points, written in the EGO frame
  (``p_ego = inv(T_world_ego) p_world``), as OpenScene does.
* cameras: camera -> ego extrinsics (``sensor2lidar_*``, despite the name) from a yaw per camera
  plus a small pitch; ego poses with UTM-sized translations and roll/pitch/yaw.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from labelgen.geometry import inv_T, make_T, rot_to_quat, transform_points

__all__ = ["write_openscene_fixture", "OpenSceneFixture", "CAMERAS", "DEFAULT_PCD_FIELDS", "write_pcd", "camera_to_ego"]

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
_YAW_DEG = {
    "CAM_F0": 0,
    "CAM_L0": 45,
    "CAM_L1": 90,
    "CAM_L2": 135,
    "CAM_R0": -45,
    "CAM_R1": -90,
    "CAM_R2": -135,
    "CAM_B0": 180,
}

# (name, TYPE, SIZE): mixed sizes so that records are packed and fields unaligned (ring at offset 13).
DEFAULT_PCD_FIELDS: tuple[tuple[str, str, int], ...] = (
    ("x", "F", 4),
    ("y", "F", 4),
    ("z", "F", 4),
    ("intensity", "U", 1),
    ("ring", "U", 2),
    ("lidar_info", "I", 1),
)


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def camera_to_ego(name: str) -> np.ndarray:
    """T_ego_cam of a fixture camera: OpenCV camera looking along ego yaw ``_YAW_DEG[name]``, pitched down."""
    # Columns = camera axes in the ego frame (x fwd, y left, z up): cam x -> -y, cam y -> -z, cam z -> +x.
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    yaw = np.deg2rad(_YAW_DEG[name])
    k = CAMERAS.index(name)
    R = _rot("z", yaw) @ base @ _rot("x", -np.deg2rad(2.0 + 0.5 * k))  # small, camera-specific pitch
    t = [1.5 + 0.6 * np.cos(yaw), 0.6 * np.sin(yaw), 1.8 + 0.02 * k]
    return make_T(R, t)


def _intrinsics(width: int, height: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    f = width / 2.0  # 90 degree horizontal field of view: the 8 cameras cover the full circle
    K = np.array([[f + k, 0.0, width / 2.0 + 0.3], [0.0, f + k, height / 2.0 - 0.3], [0.0, 0.0, 1.0]])
    dist = np.array([-0.05 - 0.005 * k, 0.01, 0.0005, -0.0003, 0.001])
    return K, dist


def write_pcd(
    path: Path,
    columns: dict[str, np.ndarray],
    fields: tuple[tuple[str, str, int], ...],
    data: str = "binary",
    points: int | None = None,
    count: list[int] | None = None,
) -> None:
    """Binary PCD with packed little-endian records; ``points``/``count``/``data`` can be faked for error tests."""
    n = len(next(iter(columns.values())))
    kind = {"I": "i", "U": "u", "F": "f"}
    dtype = np.dtype({"names": [f[0] for f in fields], "formats": [f"<{kind[f[1]]}{f[2]}" for f in fields]})
    rec = np.zeros(n, dtype=dtype)
    for name, _, _ in fields:
        rec[name] = columns[name]
    npts = n if points is None else points
    header = "\n".join(
        [
            "# .PCD v0.7 - Point Cloud Data file format",
            "VERSION 0.7",
            "FIELDS " + " ".join(f[0] for f in fields),
            "SIZE " + " ".join(str(f[2]) for f in fields),
            "TYPE " + " ".join(f[1] for f in fields),
            "COUNT " + " ".join(str(c) for c in (count or [1] * len(fields))),
            f"WIDTH {npts}",
            "HEIGHT 1",
            "VIEWPOINT 0 0 0 1 0 0 0",
            f"POINTS {npts}",
            f"DATA {data}",
        ]
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header.encode("ascii") + b"\n" + rec.tobytes())


@dataclass
class OpenSceneFixture:
    """What was written: root, split, log names, the pickled frame dicts per log and the known geometry."""

    root: Path
    split: str
    logs: list[str]
    infos: dict[str, list[dict]]  # log -> the frame dicts exactly as pickled
    markers: np.ndarray  # (M, 3) world points drawn into the images and present in every LiDAR cloud
    lidar_world: dict[str, np.ndarray] = field(default_factory=dict)  # frame token -> (N, 3) world points in the pcd
    lidar_columns: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # frame token -> pcd columns
    width: int = 320
    height: int = 180

    def frames(self) -> list[dict]:
        return [f for log in self.logs for f in self.infos[log]]


def _hex(rng: np.random.Generator) -> str:
    return "".join(rng.choice(list("0123456789abcdef"), 16))


def write_openscene_fixture(
    root: str | Path,
    split: str = "mini",
    logs: int = 1,
    frames: int = 4,
    scenes_per_log: int = 2,
    width: int = 320,
    height: int = 180,
    layout: str = "openscene",
    pcd_fields: tuple[tuple[str, str, int], ...] = DEFAULT_PCD_FIELDS,
    lidar_none: tuple[int, ...] = (),
    lidar2ego_translation: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ground_points: int = 3000,
    seed: int = 0,
) -> OpenSceneFixture:
    """Write the fixture under ``root`` (the ``openscene-v1.1`` folder) and return what was written.

    ``frames`` frames per log, cut into ``scenes_per_log`` scenes (distinct ``scene_token``,
    ``frame_idx`` restarting at 0). ``lidar_none`` = positions within each log whose ``lidar_path``
    is None. ``lidar2ego_translation`` != 0 makes ``lidar2ego`` non-identity (the adapter warns).
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    meta_dir = root / ("meta_datas" if layout == "openscene" else "navsim_logs") / split
    blobs = root / "sensor_blobs" / split
    meta_dir.mkdir(parents=True, exist_ok=True)

    origin = np.array([664400.0, 3997100.0, 606.0])  # UTM-sized, as nuPlan's map frame
    ang = np.deg2rad(np.arange(0, 360, 6.0))
    ring = np.stack([25 * np.cos(ang), 25 * np.sin(ang)], axis=1)
    markers = (
        np.concatenate([np.column_stack([ring, np.full(len(ring), h)]) for h in (0.2, 1.9, 3.6)], axis=0)
        + origin
        + np.array([4.5, 0.6, 0.0])
    )  # centred on the middle of the trajectory

    fx = OpenSceneFixture(root=root, split=split, logs=[], infos={}, markers=markers, width=width, height=height)
    cams_T = {c: camera_to_ego(c) for c in CAMERAS}
    cams_K = {c: _intrinsics(width, height, k) for k, c in enumerate(CAMERAS)}
    per_scene = max(1, -(-frames // scenes_per_log))
    for li in range(logs):
        log = f"2021.05.12.22.00.{38 + li:02d}_veh-35_{1008 + 600 * li:05d}_{1518 + 600 * li:05d}"
        log_token = _hex(rng)
        fx.logs.append(log)
        scene_tokens = [_hex(rng) for _ in range(scenes_per_log)]
        tokens = [_hex(rng) for _ in range(frames)]
        infos = []
        for fi in range(frames):
            si = min(fi // per_scene, scenes_per_log - 1)
            yaw, pitch, roll = 0.3 + 0.05 * fi, 0.01, -0.008
            R_we = _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll)
            t_we = origin + np.array([3.0 * fi, 0.4 * fi, 0.05 * fi])
            T_we = make_T(R_we, t_we)
            q_we = rot_to_quat(R_we)
            T_le = make_T(np.eye(3), lidar2ego_translation)
            timestamp = 1620857238000000 + 600_000_000 * li + 500_000 * fi

            # LiDAR: markers + ground, stored in the ego frame with mixed field types.
            g = rng.uniform(-30, 30, size=(ground_points, 2))
            ground_ego = np.column_stack([g, np.full(ground_points, -0.3)])  # ground plane in the ego frame
            world = np.concatenate([markers, transform_points(T_we, ground_ego)], axis=0)
            ego = transform_points(inv_T(T_we), world)
            n = len(ego)
            cols = {
                "x": ego[:, 0],
                "y": ego[:, 1],
                "z": ego[:, 2],
                "intensity": rng.integers(0, 256, n),
                "ring": rng.integers(0, 64, n) * 997 % 65536,
                "lidar_info": rng.integers(0, 5, n),
            }
            pcd_name = _hex(rng)
            lidar_rel = f"{log}/MergedPointCloud/{pcd_name}.pcd"
            write_pcd(blobs / lidar_rel, cols, pcd_fields)
            # The world points the file really holds (after rounding to the PCD's x/y/z dtype).
            size = {f[0]: f[2] for f in pcd_fields}
            xyz_stored = np.column_stack([np.asarray(cols[a]).astype(f"<f{size[a]}") for a in "xyz"])
            fx.lidar_world[tokens[fi]] = transform_points(T_we, xyz_stored.astype(np.float64))
            fx.lidar_columns[tokens[fi]] = cols

            cams = {}
            for c in CAMERAS:
                T_ec = cams_T[c]
                K, dist = cams_K[c]
                rel = f"{log}/{c}/{_hex(rng)}.jpg"
                _render(blobs / rel, markers, T_we @ T_ec, K, dist, width, height, fi)
                cams[c] = {
                    "data_path": rel,
                    "sensor2lidar_rotation": T_ec[:3, :3].copy(),
                    "sensor2lidar_translation": T_ec[:3, 3].copy(),
                    "cam_intrinsic": K.copy(),
                    "distortion": dist.copy(),
                }
            can_bus = np.zeros(18)
            can_bus[:3], can_bus[3:7] = t_we, q_we
            can_bus[7:10] = [0.2, 0.0, 9.8]
            can_bus[10:13] = [6.0, 0.8, 0.0]
            infos.append(
                {
                    "token": tokens[fi],
                    "frame_idx": fi - si * per_scene,
                    "timestamp": timestamp,
                    "log_name": log,
                    "log_token": log_token,
                    "scene_name": f"log-{li:04d}-scene-{si:04d}",
                    "scene_token": scene_tokens[si],
                    "map_location": "us-nv-las-vegas-strip",
                    "roadblock_ids": ["51387", "51388"],
                    "vehicle_name": "veh-35",
                    "can_bus": can_bus,
                    "lidar_path": None if fi in lidar_none else lidar_rel,
                    "lidar2ego_translation": np.asarray(lidar2ego_translation, dtype=np.float64),
                    "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
                    "ego2global_translation": can_bus[:3].copy(),
                    "ego2global_rotation": can_bus[3:7].copy(),
                    "ego_dynamic_state": [6.0, 0.8, 0.2, 0.0],
                    "traffic_lights": [(1234, False), (1235, True)],
                    "driving_command": np.array([0, 1, 0, 0]),
                    "cams": cams,
                    "sample_prev": tokens[fi - 1] if fi > 0 else None,
                    "sample_next": tokens[fi + 1] if fi + 1 < frames else None,
                    "ego2global": T_we,
                    "lidar2ego": T_le,
                    "lidar2global": T_we @ T_le,
                    "anns": {
                        "gt_boxes": np.zeros((0, 7)),
                        "gt_names": np.array([], dtype="<U10"),
                        "gt_velocity_3d": np.zeros((0, 3)),
                        "instance_tokens": [],
                        "track_tokens": [],
                    },
                }
            )
        with (meta_dir / f"{log}.pkl").open("wb") as fh:
            pickle.dump(infos, fh, protocol=pickle.HIGHEST_PROTOCOL)
        fx.infos[log] = infos
    return fx


def _render(
    path: Path,
    markers: np.ndarray,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    width: int,
    height: int,
    frame_index: int,
) -> None:
    """JPEG with every marker in front of the camera drawn as a white dot where OpenCV projects it."""
    T_cw = inv_T(T_world_cam)
    cam = transform_points(T_cw, markers)
    front = cam[:, 2] > 1.0
    # Points far outside the field of view can fold back into the image under polynomial distortion;
    # only draw points whose undistorted normalised coordinates are inside a generous frustum.
    nx, ny = cam[:, 0] / np.where(front, cam[:, 2], 1), cam[:, 1] / np.where(front, cam[:, 2], 1)
    ok = front & (np.abs(nx) < 1.3) & (np.abs(ny) < 1.0)
    img = np.full((height, width, 3), (40, 45, 50), np.uint8)
    img[:, :, 1] = np.clip(40 + 10 * frame_index + np.arange(width)[None, :] // 32, 0, 255).astype(np.uint8)
    if ok.any():
        uv, _ = cv2.projectPoints(cam[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
        for u, v in uv.reshape(-1, 2):
            # OpenCV draws with pixel centres at integers; labelgen's centres are at +0.5.
            cx, cy = u - 0.5, v - 0.5
            if -5 < cx < width + 5 and -5 < cy < height + 5:
                cv2.circle(img, (int(round(cx * 16)), int(round(cy * 16))), 2 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok_enc, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 98])
    if not ok_enc:
        raise RuntimeError(f"cannot encode {path}")
    path.write_bytes(buf.tobytes())
