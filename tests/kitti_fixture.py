"""A tiny KITTI raw ("synced + rectified") drive in the real on-disk layout, from known geometry.

Public: :func:`write_kitti_fixture` -> :class:`KittiFixture`; :data:`DATE`, :data:`DRIVE`,
:data:`STREAMS`, :func:`oxts_pose_by_hand`.

Layout written (as the KITTI raw downloads)::

    root/2011_09_26/calib_cam_to_cam.txt      calib_time (colons in the value), corner_dist, and per
                                              camera 00..03: S, K, D, R, T, S_rect, R_rect, P_rect
    root/2011_09_26/calib_velo_to_cam.txt     calib_time, R, T (Velodyne -> unrectified cam 0), delta_f, delta_c
    root/2011_09_26/calib_imu_to_velo.txt     calib_time, R, T (IMU -> Velodyne)
    root/2011_09_26/2011_09_26_drive_0001_sync/
        image_02/, image_03/                  data/<10 digits>.png (WIDTH x HEIGHT) + timestamps.txt
        velodyne_points/                      data/<10 digits>.bin (N x 4 float32) + timestamps{,_start,_end}.txt
        oxts/                                 data/<10 digits>.txt (30 values) + timestamps.txt + dataformat.txt

Known geometry: every camera is ``P_rect_0X = K [I | t_X]`` with the module constants below, so a
test can apply the official devkit chain ``P_rect_0X · R_rect_00 · Tr_velo_to_cam`` itself. The
Velodyne sees a wall 12-16 m ahead and the ground, the car drives ~1 m per frame while turning
slowly. Calibration numbers are written with 7 digits as in the real files; tests parse the
written text, so their references are exact for what is on disk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

__all__ = ["write_kitti_fixture", "KittiFixture", "DATE", "DRIVE", "STREAMS", "oxts_pose_by_hand", "WIDTH", "HEIGHT"]

DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0001_sync"
STREAMS = {"image_02": ".png", "image_03": ".png", "velodyne_points": ".bin", "oxts": ".txt"}
WIDTH, HEIGHT = 96, 40
FOCAL, CX, CY = 60.0, 47.3, 19.6
# Optical centre of rectified camera X relative to rectified camera 0 (P_rect_0X = K [I | t_X]);
# like the real 2011_09_26 values, with non-zero y and z parts that pykitti drops.
T_RECT = {
    "00": (0.0, 0.0, 0.0),
    "01": (-0.537150, 0.0, 0.0),
    "02": (0.059896, -0.000357, 0.002746),
    "03": (-0.473197, 0.002401, 0.003343),
}
ORIGIN_LATLON = (49.011212804408, 8.4169687786203)
EARTH_RADIUS_M = 6378137.0
CALIB_TIME = "calib_time: 09-Jan-2012 13:57:47"


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _fmt(values: np.ndarray | list[float]) -> str:
    return " ".join(f"{v:.6e}" for v in np.asarray(values, dtype=np.float64).ravel())


def oxts_pose_by_hand(packet: list[float], origin: list[float]) -> np.ndarray:
    """pykitti's ``T_w_imu`` of one OXTS packet, written out with ``math`` (translation relative to
    ``origin``, Mercator scale from the origin's latitude)."""
    scale = math.cos(origin[0] * math.pi / 180.0)

    def mercator(lat: float, lon: float, alt: float) -> list[float]:
        return [
            scale * lon * math.pi * EARTH_RADIUS_M / 180.0,
            scale * EARTH_RADIUS_M * math.log(math.tan((90.0 + lat) * math.pi / 360.0)),
            alt,
        ]

    lat, lon, alt, roll, pitch, yaw = packet[:6]
    t, t0 = mercator(lat, lon, alt), mercator(*origin[:3])
    T = np.eye(4)
    T[:3, :3] = _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll)
    T[:3, 3] = [a - b for a, b in zip(t, t0, strict=True)]
    return T


@dataclass
class KittiFixture:
    """What was written: the root, the drive, the frame numbers present per stream, the OXTS
    packets and the Velodyne points (N, 3) of each frame (as stored, float32 -> float64)."""

    root: Path
    date: str = DATE
    drive: str = DRIVE
    frames: int = 0
    present: dict[str, list[int]] = field(default_factory=dict)
    oxts: dict[int, list[float]] = field(default_factory=dict)
    velodyne: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def drive_dir(self) -> Path:
        return self.root / self.date / self.drive


def _calibration(date_dir: Path) -> None:
    K = np.array([[FOCAL, 0.0, CX], [0.0, FOCAL, CY], [0.0, 0.0, 1.0]])
    R_rect = _rot("x", math.radians(0.4)) @ _rot("y", math.radians(-0.3)) @ _rot("z", math.radians(0.2))
    lines = [CALIB_TIME, "corner_dist: 9.950000e-02"]
    for cam, t in T_RECT.items():
        P = np.hstack([K, (K @ np.array(t))[:, None]])
        lines += [
            f"S_{cam}: 1.392000e+03 5.120000e+02",
            f"K_{cam}: {_fmt(K * 1.1)}",
            f"D_{cam}: {_fmt([-0.37, 0.2, 0.001, -0.0007, -0.07])}",
            f"R_{cam}: {_fmt(np.eye(3))}",
            f"T_{cam}: {_fmt(t)}",
            f"S_rect_{cam}: {WIDTH:.6e} {HEIGHT:.6e}",
            f"R_rect_{cam}: {_fmt(R_rect if cam == '00' else np.eye(3))}",
            f"P_rect_{cam}: {_fmt(P)}",
        ]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    # Velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd), slightly mis-aligned.
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R_v2c = axes @ _rot("z", math.radians(0.5)) @ _rot("y", math.radians(0.8))
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"{CALIB_TIME}\nR: {_fmt(R_v2c)}\nT: {_fmt([-0.004069766, -0.07631618, -0.2717806])}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n"
    )
    R_i2v = _rot("z", math.radians(0.05)) @ _rot("x", math.radians(0.85))
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"{CALIB_TIME}\nR: {_fmt(R_i2v)}\nT: {_fmt([-0.8086759, 0.3195559, -0.7997231])}\n"
    )


def _scan(rng: np.random.Generator, n_wall: int, n_ground: int) -> np.ndarray:
    """Velodyne points (N, 4) float32: a wall 12-16 m ahead, the ground 1.73 m below, a few behind."""
    wall = np.column_stack(
        [rng.uniform(12.0, 16.0, n_wall), rng.uniform(-9.0, 9.0, n_wall), rng.uniform(-1.6, 2.5, n_wall)]
    )
    ground = np.column_stack(
        [rng.uniform(4.0, 30.0, n_ground), rng.uniform(-10.0, 10.0, n_ground), np.full(n_ground, -1.73)]
    )
    behind = np.column_stack([rng.uniform(-20, -5, 20), rng.uniform(-5, 5, 20), rng.uniform(-1.5, 1.0, 20)])
    xyz = np.concatenate([wall, ground, behind])
    return np.column_stack([xyz, rng.uniform(0, 1, len(xyz))]).astype(np.float32)


def _timestamp(seconds: float) -> str:
    """KITTI timestamp line (ns digits) ``seconds`` after 13:02:25.964389445 on the drive's date."""
    ns = 13 * 3_600_000_000_000 + 2 * 60_000_000_000 + 25_964_389_445 + int(round(seconds * 1e9))
    h, rest = divmod(ns, 3_600_000_000_000)
    m, rest = divmod(rest, 60_000_000_000)
    s, frac = divmod(rest, 1_000_000_000)
    return f"2011-09-26 {h:02d}:{m:02d}:{s:02d}.{frac:09d}"


def _image(n: int, cam: str) -> bytes:
    img = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    img[:, :, 0] = (np.arange(WIDTH)[None, :] * 2 + 10 * n) % 256
    img[:, :, 1] = (np.arange(HEIGHT)[:, None] * 5) % 256
    img[:, :, 2] = 80 if cam == "image_02" else 160
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("cannot encode PNG")
    return buf.tobytes()


def write_kitti_fixture(
    root: str | Path,
    frames: int = 10,
    drop: dict[str, list[int]] | None = None,
    points: int = 600,
    seed: int = 0,
) -> KittiFixture:
    """Write one drive of ``frames`` frames (10 Hz) under ``root`` and return what was written.

    ``drop[stream]`` lists frame numbers whose data file is not written (and whose
    ``timestamps.txt`` line is empty), like the real drives with lost frames.
    """
    drop = drop or {}
    root = Path(root)
    fx = KittiFixture(root=root, frames=frames)
    date_dir = root / DATE
    date_dir.mkdir(parents=True, exist_ok=True)
    _calibration(date_dir)
    rng = np.random.default_rng(seed)
    for stream in STREAMS:
        (fx.drive_dir / stream / "data").mkdir(parents=True, exist_ok=True)
        fx.present[stream] = [n for n in range(frames) if n not in drop.get(stream, [])]
    lat0, lon0 = ORIGIN_LATLON
    lines: dict[str, list[str]] = {s: [] for s in [*STREAMS, "velodyne_start", "velodyne_end"]}
    for n in range(frames):
        t = 0.1036 * n  # ~10 Hz with the real drives' slight excess
        # ~1 m per frame heading north-east, turning left 0.01 rad per frame, slight roll and pitch.
        yaw = 0.6 + 0.01 * n
        packet = [
            lat0 + 6.0e-6 * n,
            lon0 + 1.1e-5 * n,
            112.9 + 0.02 * n,
            0.012 - 0.001 * n,
            -0.004 + 0.0005 * n,
            yaw,
            *[round(float(v), 6) for v in rng.normal(0, 1, 17)],
            0.05,
            0.02,
            4,
            10,
            4,
            4,
            4,
        ]
        fx.oxts[n] = [float(f"{v:.12g}") for v in packet]
        scan = _scan(rng, points // 2, points // 2)
        fx.velodyne[n] = scan[:, :3].astype(np.float64)
        for stream, ext in STREAMS.items():
            path = fx.drive_dir / stream / "data" / f"{n:010d}{ext}"
            if n in drop.get(stream, []):
                lines[stream].append("")
                continue
            if stream == "oxts":
                path.write_text(" ".join(f"{v:.12g}" if isinstance(v, float) else str(v) for v in packet) + "\n")
            elif stream == "velodyne_points":
                path.write_bytes(scan.tobytes())
            else:
                path.write_bytes(_image(n, stream))
            offset = {"image_02": 0.0, "image_03": 0.0, "velodyne_points": -0.002, "oxts": -0.0035}[stream]
            lines[stream].append(_timestamp(t + offset))
        lines["velodyne_start"].append(_timestamp(t - 0.052))
        lines["velodyne_end"].append(_timestamp(t + 0.051))
    for stream in STREAMS:
        (fx.drive_dir / stream / "timestamps.txt").write_text("\n".join(lines[stream]) + "\n")
    velo = fx.drive_dir / "velodyne_points"
    (velo / "timestamps_start.txt").write_text("\n".join(lines["velodyne_start"]) + "\n")
    (velo / "timestamps_end.txt").write_text("\n".join(lines["velodyne_end"]) + "\n")
    (fx.drive_dir / "oxts" / "dataformat.txt").write_text(
        "lat:   latitude of the oxts-unit (deg)\nlon:   longitude of the oxts-unit (deg)\n"
    )
    return fx
