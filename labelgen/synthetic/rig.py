"""The synthetic sensor rig: six nuScenes-like cameras, a 32-beam spinning LiDAR, and their timing.

Public: :data:`CAMERA_CHANNELS`, :data:`LIDAR_CHANNEL`, :class:`CameraSpec`, :class:`LidarSpec`,
:func:`make_cameras`, :func:`make_lidar`, :func:`lidar_ray_dirs`.

Values follow the real nuScenes calibration (of a v1.0-mini keyframe): camera yaws of
0, +-55, +-110 and 180 degrees, about 1.5 m high, intrinsics of the 1600x900 images scaled to the
generated size (fx ~ 0.79 W; CAM_BACK has nuScenes' shorter focal length, fx ~ 0.51 W), and the
LiDAR on the roof at 1.84 m with its x axis to the right and y forward (rotation -90 deg about z).
The cameras fire in sequence while the LiDAR spins, at the offsets of the real keyframe, so each
camera image has its own ego pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CAMERA_CHANNELS",
    "LIDAR_CHANNEL",
    "CameraSpec",
    "LidarSpec",
    "make_cameras",
    "make_lidar",
    "lidar_ray_dirs",
]

CAMERA_CHANNELS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
LIDAR_CHANNEL = "LIDAR_TOP"

# channel: (yaw deg, pitch-down deg, translation in ego (m), fx, cx, cy at 1600x900, trigger offset
# before the LiDAR sweep timestamp in microseconds), from the real nuScenes keyframe.
_NUSC = {
    "CAM_FRONT": (0.3, 0.3, (1.70, 0.016, 1.51), 1266.4, 816.3, 491.5, 35491),
    "CAM_FRONT_RIGHT": (-56.4, 0.8, (1.55, -0.493, 1.50), 1260.8, 808.0, 495.3, 27612),
    "CAM_FRONT_LEFT": (55.2, -0.1, (1.52, 0.495, 1.51), 1272.6, 826.6, 479.8, 43107),
    "CAM_BACK": (179.9, -1.0, (0.03, 0.003, 1.58), 809.2, 829.2, 481.8, 10426),
    "CAM_BACK_LEFT": (108.6, 0.9, (1.04, 0.485, 1.59), 1256.7, 792.1, 492.8, 528),
    "CAM_BACK_RIGHT": (-110.8, 0.9, (1.01, -0.481, 1.56), 1259.5, 807.3, 501.2, 20058),
}

# OpenCV camera axes expressed in the ego frame for a forward camera: x right = -y_ego,
# y down = -z_ego, z forward = +x_ego.
_R_EGO_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class CameraSpec:
    """One camera: channel, image size, ``K`` (3x3), ``T_ego_cam`` (4x4) and its trigger offset
    before the LiDAR sweep timestamp (µs)."""

    channel: str
    width: int
    height: int
    K: np.ndarray
    T_ego_cam: np.ndarray
    offset_us: int


@dataclass(frozen=True)
class LidarSpec:
    """The spinning LiDAR: ``T_ego_lidar``, beam elevations (deg, ring 0 = lowest), azimuth steps per
    sweep, range limits (m) and range noise (m, 1 sigma)."""

    T_ego_lidar: np.ndarray
    elevations_deg: np.ndarray
    azimuth_steps: int
    min_range_m: float
    max_range_m: float
    range_noise_m: float


def make_cameras(width: int, height: int, rng: np.random.Generator | None = None) -> list[CameraSpec]:
    """The six cameras at ``width`` x ``height``; ``rng`` adds small per-scene calibration jitter
    (about 0.3 deg, 1 cm, 0.3 % focal) as real vehicles differ."""
    sx, sy = width / 1600.0, height / 900.0
    cams = []
    for ch in CAMERA_CHANNELS:
        yaw, pitch, t, fx, cx, cy, off = _NUSC[ch]
        dyaw, dpitch, droll = rng.normal(0, 0.3, 3) if rng is not None else np.zeros(3)
        dt = rng.normal(0, 0.01, 3) if rng is not None else np.zeros(3)
        df = 1.0 + (rng.normal(0, 0.003) if rng is not None else 0.0)
        # Pitch down = rotate the optical axis towards camera +y (down), i.e. about camera x by -pitch.
        R = _rot_z(np.radians(yaw + dyaw)) @ _R_EGO_CAM_FORWARD @ _rot_x(-np.radians(pitch + dpitch))
        R = R @ np.array(
            [
                [np.cos(np.radians(droll)), -np.sin(np.radians(droll)), 0.0],
                [np.sin(np.radians(droll)), np.cos(np.radians(droll)), 0.0],
                [0.0, 0.0, 1.0],
            ]
        )
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.asarray(t) + dt
        K = np.array([[fx * sx * df, 0.0, cx * sx], [0.0, fx * sy * df, cy * sy], [0.0, 0.0, 1.0]])
        cams.append(CameraSpec(ch, int(width), int(height), K, T, off))
    return cams


def make_lidar(rng: np.random.Generator | None = None) -> LidarSpec:
    """A Velodyne HDL-32E-like LiDAR as on nuScenes: 32 beams from +10.67 to -30.67 deg (1.33 deg
    apart), 1084 azimuth steps per sweep (20 Hz), 80 m range, 1 cm range noise."""
    T = np.eye(4)
    yaw = -np.pi / 2 + (np.radians(rng.normal(0, 0.2)) if rng is not None else 0.0)
    T[:3, :3] = _rot_z(yaw)
    T[:3, 3] = (0.944, 0.0, 1.84)
    elevations = np.linspace(-30.67, 10.67, 32)
    return LidarSpec(T, elevations, 1084, 1.0, 80.0, 0.01)


def lidar_ray_dirs(spec: LidarSpec, azimuth_phase_rad: float) -> np.ndarray:
    """Unit ray directions (32 * steps, 3) in the LiDAR frame, ring-major (ring, azimuth)."""
    el = np.radians(spec.elevations_deg)[:, None]
    az = azimuth_phase_rad + 2.0 * np.pi * np.arange(spec.azimuth_steps)[None, :] / spec.azimuth_steps
    az = np.broadcast_to(az, (len(el), az.shape[1]))
    d = np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), (len(el), az.shape[1]))], axis=-1
    )
    return d.reshape(-1, 3)
