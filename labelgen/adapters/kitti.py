"""KITTI raw ("synced + rectified") adapter.

Public: :class:`KittiAdapter` (registered as ``"kitti"``), :func:`read_calib_file`,
:func:`load_calibration` (-> :class:`KittiCalibration`), :func:`oxts_poses`,
:func:`parse_timestamp_ns`, :func:`load_velodyne`.

What it produces:

* One :class:`~labelgen.types.Scene` per drive folder ``<root>/<date>/<date>_drive_<n>_sync/``;
  ``id`` = the folder name (e.g. ``2011_09_26_drive_0901_sync``), ``split`` = the ``split``
  argument or ``"all"`` (KITTI raw has no official split). Listing scenes only lists folders and
  reads the small ``timestamps.txt`` files; no sensor data.
* Frames: the synchronised streams ``image_02``, ``image_03`` (the colour cameras; whichever the
  drive has), ``velodyne_points`` and ``oxts`` are **paired by the integer in the file name**,
  never by list position: some real drives lack Velodyne files (e.g. drive 0009, 177-180) and a
  positional pairing would silently misalign everything after the gap. A frame number missing
  from any stream (no data file, or an empty ``timestamps.txt`` line for a camera) is skipped.
  Subsampling: by default by time, ``rate_hz`` (2.0) on the first camera's timestamps of the paired
  frames (:mod:`labelgen.adapters.sampling`: every 5th frame at 10 Hz; a missing frame shifts the
  selection to the next one), ``Frame.index`` = 0, 1, 2, ...; with the legacy ``stride`` option,
  file numbers ``n`` with ``n % stride == 0`` (a missing grid frame is skipped, not replaced) and
  ``Frame.index = n // stride``. ``Frame.meta["frame_number"] = n``.
* Ego frame = the OXTS IMU frame. ``T_world_ego`` (of the frame and of its cameras: KITTI is
  synchronised at the trigger, so there is one pose per frame number) = pykitti's ``T_w_imu``: Mercator with earth
  radius 6378137 m and scale ``cos(lat0)``, translation relative to the origin packet, rotation
  ``Rz(yaw) Ry(pitch) Rx(roll)``. Scale and origin come from the **first OXTS file of the drive**
  (smallest file number), whatever frames are selected, so poses do not depend on ``stride`` or on
  missing frames (pykitti's ``frames=`` subsets change them; this adapter does not).
* Cameras: rectified images, no distortion. Camera convention (``convention="devkit"``, default):
  camera X = the pinhole camera exactly described by ``P_rect_0X``: ``P_rect_0X = K [I | t_X]``
  with ``K = P_rect_0X[:, :3]`` and ``t_X = K^-1 P_rect_0X[:, 3]``, orientation = rectified cam 0
  (``R_rect_00 · [R|T]_velo_to_cam``). Projection with ``K`` then reproduces the official devkit
  chain ``P_rect_0X · R_rect_00 · Tr_velo_to_cam`` to float precision, and depth = the devkit's
  homogeneous divisor = ``z_rect0 + t_X[2]`` (``t_2[2] = P_rect_02[2,3] = 2.7 mm`` on 2011_09_26).
  ``convention="pykitti"`` instead keeps only the x baseline ``P[0,3]/P[0,0]`` (pykitti's
  ``T_camX_velo``): depth = ``z_rect0`` exactly, but pixels differ from the devkit by up to
  ~0.8 px (measured on the 2011_09_26 sample at 4 m) because ``P[1,3]`` and ``P[2,3]`` are dropped.
  ``T_ego_cam = inv(T_camX_velo · T_velo_imu)``; ``width, height`` = ``S_rect_0X``.
* LiDAR: Velodyne ``.bin`` (N x 4 float32), world points = ``T_w_imu(n) · inv(T_velo_imu) · p``.
  KITTI is synchronised at the forward trigger and the camera uses the same ``T_w_imu(n)``, so the
  projection reduces to the static chain (no pose hop, no untwisting; the Velodyne scans are not
  motion-compensated, as in the devkit).
* Timestamps: ``timestamps.txt`` lines ``YYYY-MM-DD HH:MM:SS.fffffffff`` (ns, no time zone;
  read as UTC) -> integer µs (truncated). ``Frame.timestamp_us`` = the first camera's.

Options (:class:`KittiAdapter.Options`): ``stride``, ``cameras``, ``convention``, ``rate_hz``
(``stride`` and ``rate_hz`` exclude each other). Data identity:
the content of each date's three calibration files, of every drive's ``timestamps*.txt`` and OXTS
text files, and the names and sizes of the drives' image and Velodyne files.

Calibration rotations are given with 7 digits and are orthonormal only to ~1e-7 (largest
``max |R^T R - I|`` on the real 2011_09_26 calibration: 9.97e-08); they are projected onto the
nearest rotation (SVD) so that rigid inverses downstream are exact, which moves pixels by
< 1e-4 px -- but only within :data:`labelgen.adapters.validate.ROTATION_TOL` (1e-3): a matrix
further from a rotation (e.g. scaled), a reflection or a non-finite value is invalid. Invalid
calibration values are per-camera errors (``Camera.error``, naming the file and key): ``P_rect_0X``
affects camera X; ``R_rect_00``, ``calib_velo_to_cam.txt`` and ``calib_imu_to_velo.txt`` every
camera (the latter also the LiDAR: ``Frame.error``). A non-finite OXTS packet is its frame's error
(identity placeholder pose). Missing files or keys still fail the scene. A 0-byte Velodyne file
is an error naming it; non-finite points are dropped.
"""

from __future__ import annotations

import calendar
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from labelgen.adapters import Adapter, DatasetError, IdentityDigest, Licence, option, register
from labelgen.adapters import validate as check
from labelgen.adapters.sampling import rate_option, select_by_rate, stride_option
from labelgen.adapters.validate import GeometryError
from labelgen.geometry import inv_T, make_T, transform_points
from labelgen.types import Camera, Frame, Scene

__all__ = [
    "KittiAdapter",
    "KittiCalibration",
    "read_calib_file",
    "load_calibration",
    "oxts_poses",
    "parse_timestamp_ns",
    "load_velodyne",
    "EARTH_RADIUS_M",
]

EARTH_RADIUS_M = 6378137.0  # pykitti / OXTS Mercator earth radius
_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
_TS_RE = re.compile(r"^(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")
_CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
_LIDAR_STREAM = "velodyne_points"
_OXTS_STREAM = "oxts"
DEFAULT_CAMERAS = ("image_02", "image_03")
CAMERA_STREAMS = ("image_00", "image_01", "image_02", "image_03")


# ----------------------------------------------------------------------------------------------
# Parsing helpers
# ----------------------------------------------------------------------------------------------


def read_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI ``key: v1 v2 ...`` calibration file into float64 arrays.

    As pykitti: split each line at the **first** colon only (``calib_time: 09-Jan-2012 13:57:47``
    contains more colons) and skip lines whose values are not all numbers (``calib_time``).
    Raises :class:`DatasetError` naming the file when it is missing.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: KITTI calibration file missing; download the date's calibration zip") from e
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(x) for x in value.split()], dtype=np.float64)
        except ValueError:
            continue  # non-numeric value (calib_time): not needed
    return out


def _rotation(R: np.ndarray, path: Path, key: str) -> np.ndarray:
    """The nearest rotation (SVD) of a stored 3x3 rotation: KITTI's 7-digit rotations are off by
    ~1e-7; one further from a rotation than :data:`labelgen.adapters.validate.ROTATION_TOL` (or a
    reflection, or a non-finite one) is a :class:`GeometryError` naming the file and key."""
    return check.rotation(R, str(path), f"{key!r}", project=True)


def _get(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib:
        raise DatasetError(f"{path}: key {key!r} missing; expected a line '{key}: <{size} numbers>'")
    v = calib[key]
    if v.size != size:
        raise DatasetError(f"{path}: {key!r} has {v.size} numbers, expected {size}")
    return v


def _rigid(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    R = _get(calib, "R", 9, path).reshape(3, 3)
    T = _get(calib, "T", 3, path)
    return make_T(_rotation(R, path, "R"), check.translation(T, str(path), "'T'"))


def _geometry(fallback: np.ndarray, fn: Callable[..., np.ndarray], *args: Any) -> tuple[np.ndarray, str | None]:
    """``(fn(*args), None)``, or ``(fallback, message)`` when ``fn`` raises a :class:`GeometryError`."""
    try:
        return fn(*args), None
    except GeometryError as exc:
        return fallback, str(exc)


@dataclass(frozen=True)
class KittiCalibration:
    """Calibration of one recording date.

    ``K[cam]`` (3x3), ``size[cam]`` = (width, height) from ``S_rect``, ``T_cam_velo[cam]`` (4x4,
    camera ``cam`` in the chosen convention), ``T_velo_imu`` (4x4); ``P_rect[cam]`` kept for
    reference. ``errors[cam]``: why camera ``cam``'s calibration is invalid (its geometry here is
    then an identity placeholder); ``velo_imu_error``: why ``T_velo_imu`` is (then the identity).
    """

    K: dict[str, np.ndarray]
    P_rect: dict[str, np.ndarray]
    size: dict[str, tuple[int, int] | None]
    T_cam_velo: dict[str, np.ndarray]
    T_velo_imu: np.ndarray
    errors: dict[str, str] = field(default_factory=dict)
    velo_imu_error: str | None = None

    def T_cam_imu(self, cam: str) -> np.ndarray:
        return self.T_cam_velo[cam] @ self.T_velo_imu


def load_calibration(
    date_dir: str | Path, cameras: tuple[str, ...] = DEFAULT_CAMERAS, convention: str = "devkit"
) -> KittiCalibration:
    """Read ``calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt`` of a date folder.

    ``cameras`` are stream names (``image_02``...); ``convention`` is ``"devkit"`` (camera = the
    pinhole camera of the full ``P_rect``, see the module docstring) or ``"pykitti"``.

    A missing file or key raises :class:`DatasetError`. Invalid values (a rotation further from
    orthonormal than :data:`labelgen.adapters.validate.ROTATION_TOL`, a non-finite number, a
    ``P_rect`` that is not ``K [I | t]`` with positive focal lengths) do not raise: they go into
    ``errors`` for the cameras they affect (``R``/``T`` of ``calib_velo_to_cam.txt`` and
    ``R_rect_00``: every camera; ``P_rect_0X``: camera X; ``calib_imu_to_velo.txt``: every camera
    and ``velo_imu_error``), each naming the file and key.
    """
    if convention not in ("devkit", "pykitti"):
        raise ValueError(f"convention must be 'devkit' or 'pykitti', got {convention!r}")
    date_dir = Path(date_dir)
    cam_path, velo_path, imu_path = (date_dir / f for f in _CALIB_FILES)
    c2c = read_calib_file(cam_path)
    velo, imu = read_calib_file(velo_path), read_calib_file(imu_path)
    for calib, path in ((velo, velo_path), (imu, imu_path)):  # structure first: a missing key fails the scene
        _get(calib, "R", 9, path), _get(calib, "T", 3, path)
    R_rect_raw = _get(c2c, "R_rect_00", 9, cam_path).reshape(3, 3)
    T_cam0unrect_velo, velo_error = _geometry(np.eye(4), _rigid, velo, velo_path)
    T_velo_imu, velo_imu_error = _geometry(np.eye(4), _rigid, imu, imu_path)
    R, rect_error = _geometry(np.eye(3), _rotation, R_rect_raw, cam_path, "R_rect_00")
    R_rect = make_T(R, np.zeros(3))
    shared_error = velo_imu_error or velo_error or rect_error
    T_rect0_velo = R_rect @ T_cam0unrect_velo
    K, P_rect, size, T_cam_velo, errors = {}, {}, {}, {}, {}
    for cam in cameras:
        num = cam[-2:]
        P = _get(c2c, f"P_rect_{num}", 12, cam_path).reshape(3, 4)
        Kc, error = _geometry(np.eye(3), _rectified_K, P, cam_path, num)
        error = shared_error or error
        T_X = np.eye(4)
        if error is None:
            if convention == "devkit":
                # P = K [I | t]  =>  t = K^-1 p4: the full optical-centre offset of camera X from rect cam 0.
                T_X[:3, 3] = np.linalg.solve(Kc, P[:, 3])
            else:
                T_X[0, 3] = P[0, 3] / P[0, 0]  # pykitti: x baseline only
            T_cam_velo[cam] = T_X @ T_rect0_velo
        else:
            errors[cam] = error
            T_cam_velo[cam] = np.eye(4)
        K[cam] = Kc
        P_rect[cam] = P
        s = c2c.get(f"S_rect_{num}")
        size[cam] = (int(round(s[0])), int(round(s[1]))) if s is not None and s.size == 2 else None
    return KittiCalibration(
        K=K,
        P_rect=P_rect,
        size=size,
        T_cam_velo=T_cam_velo,
        T_velo_imu=T_velo_imu,
        errors=errors,
        velo_imu_error=velo_imu_error,
    )


def _rectified_K(P: np.ndarray, path: Path, num: str) -> np.ndarray:
    """``K = P[:, :3]`` of a rectified projection ``P_rect = K [I | t]`` (validated: finite, positive
    focal lengths, ``K[1, 0] = 0``, last row ``(0, 0, 1)``)."""
    if not np.all(np.isfinite(P)):
        raise GeometryError(f"{path}: 'P_rect_{num}' is not finite: {P.ravel().tolist()}")
    K = check.intrinsics(P[:, :3], str(path), f"'P_rect_{num}' intrinsics")
    if K[1, 0] != 0:
        raise GeometryError(f"{path}: 'P_rect_{num}' is not a rectified projection [K | p] (K[1, 0] = {K[1, 0]:g})")
    return K.copy()


def parse_timestamp_ns(line: str) -> int | None:
    """``YYYY-MM-DD HH:MM:SS.fffffffff`` -> integer µs since 1970 (read as UTC, truncated).

    Returns ``None`` for an empty line (KITTI writes empty lines for lost frames); raises
    ``ValueError`` for anything else that does not match.
    """
    s = line.strip()
    if not s:
        return None
    m = _TS_RE.match(s)
    if not m:
        raise ValueError(f"not a KITTI timestamp: {s!r}")
    y, mo, d, h, mi, sec = (int(g) for g in m.groups()[:6])
    frac = (m.group(7) or "").ljust(9, "0")
    seconds = calendar.timegm((y, mo, d, h, mi, sec, 0, 0, 0))
    return seconds * 1_000_000 + int(frac) // 1000


def _read_timestamps(path: Path) -> list[int | None]:
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: timestamps file missing; re-extract the drive's sync zip") from e
    out = []
    for i, line in enumerate(lines):
        try:
            out.append(parse_timestamp_ns(line))
        except ValueError as e:
            raise DatasetError(f"{path}: line {i + 1}: {e}; expected 'YYYY-MM-DD HH:MM:SS.fffffffff'") from e
    return out


def _read_oxts(path: Path) -> np.ndarray:
    """lat, lon, alt, roll, pitch, yaw of one OXTS packet file."""
    try:
        text = path.read_text()
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: OXTS file missing") from e
    try:
        vals = np.array([float(x) for x in text.split()], dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"{path}: OXTS line is not numeric ({e}); expected 30 numbers") from e
    if vals.size < 6:
        raise DatasetError(f"{path}: OXTS line has {vals.size} values, expected 30 (lat lon alt roll pitch yaw ...)")
    return vals[:6]


def oxts_poses(packets: np.ndarray, origin_packet: np.ndarray) -> np.ndarray:
    """pykitti's ``T_w_imu`` (M, 4, 4) for OXTS packets (M, >=6: lat, lon, alt, roll, pitch, yaw).

    Mercator scale ``cos(lat0)`` and the translation origin both come from ``origin_packet``
    (the drive's first packet); the rotation is absolute (``Rz(yaw) Ry(pitch) Rx(roll)``).
    """
    P = np.atleast_2d(np.asarray(packets, dtype=np.float64))
    o = np.asarray(origin_packet, dtype=np.float64)
    scale = np.cos(np.deg2rad(o[0]))

    def mercator(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray) -> np.ndarray:
        tx = scale * lon * np.pi * EARTH_RADIUS_M / 180.0
        ty = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
        return np.stack([tx, ty, alt], axis=-1)

    t = mercator(P[:, 0], P[:, 1], P[:, 2]) - mercator(o[0:1], o[1:2], o[2:3])
    cr, sr = np.cos(P[:, 3]), np.sin(P[:, 3])
    cp, sp = np.cos(P[:, 4]), np.sin(P[:, 4])
    cy, sy = np.cos(P[:, 5]), np.sin(P[:, 5])
    T = np.tile(np.eye(4), (len(P), 1, 1))
    # Rz(yaw) @ Ry(pitch) @ Rx(roll), written out
    T[:, 0, 0] = cy * cp
    T[:, 0, 1] = cy * sp * sr - sy * cr
    T[:, 0, 2] = cy * sp * cr + sy * sr
    T[:, 1, 0] = sy * cp
    T[:, 1, 1] = sy * sp * sr + cy * cr
    T[:, 1, 2] = sy * sp * cr - cy * sr
    T[:, 2, 0] = -sp
    T[:, 2, 1] = cp * sr
    T[:, 2, 2] = cp * cr
    T[:, :3, 3] = t
    return T


def load_velodyne(path: str | Path) -> np.ndarray:
    """Velodyne scan (N, 3) float64 in the Velodyne frame; the file is N x 4 float32 (x, y, z, r)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: Velodyne file missing; re-extract the drive's sync zip") from e
    if not raw:
        raise DatasetError(f"{path}: Velodyne file is empty (0 bytes); re-extract the drive's sync zip")
    if len(raw) % 16:
        raise DatasetError(
            f"{path}: size {len(raw)} bytes is not a multiple of 16 (N x 4 float32); the file is truncated or "
            "not a KITTI Velodyne scan; re-download the drive"
        )
    return check.finite_points(np.frombuffer(raw, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64))


def _png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG header (only used when S_rect is absent)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: image missing") from e
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise DatasetError(f"{path}: not a PNG file (KITTI sync images are PNG)")
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _numbered_files(data_dir: Path) -> dict[int, Path]:
    """Frame number -> file for ``data/<10 digits>.<ext>`` (other names are ignored)."""
    out = {}
    if data_dir.is_dir():
        for p in data_dir.iterdir():
            if p.stem.isdigit():
                out[int(p.stem)] = p
    return out


def _reader(path: Path) -> Callable[[], bytes]:
    def read() -> bytes:
        try:
            return path.read_bytes()
        except FileNotFoundError as e:
            raise DatasetError(f"{path}: image missing; re-extract the drive's sync zip") from e

    return read


# ----------------------------------------------------------------------------------------------
# Adapter
# ----------------------------------------------------------------------------------------------


@dataclass
class _Drive:
    date: str
    path: Path
    cameras: list[str]
    files: dict[str, dict[int, Path]]  # stream -> number -> file
    cam_ts: dict[str, list[int | None]]
    numbers: list[int]  # paired frame numbers (all streams present), sorted


@register
class KittiAdapter(Adapter):
    """KITTI raw synced+rectified drives: colour cameras image_02/image_03, Velodyne, OXTS poses.

    Args:
        root: folder holding ``<date>/`` folders (each with the three calib files and drive folders).
        version: unused.
        split: label written into :class:`Scene` (default ``"all"``).
        options: :class:`KittiAdapter.Options`.
    """

    name: ClassVar[str] = "kitti"
    description: ClassVar[str] = (
        "KITTI raw synced+rectified: drives at 10 Hz, colour cameras image_02/03, Velodyne HDL-64, OXTS"
    )
    needs: ClassVar[str] = (
        "root with <date>/calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt and "
        "<date>/<date>_drive_<n>_sync/{image_02,image_03,velodyne_points,oxts}/{data/,timestamps.txt}"
    )
    # The raw data page: "licensed under the Creative Commons Attribution-NonCommercial-ShareAlike 3.0 License".
    licence: ClassVar[Licence] = Licence(
        name="CC BY-NC-SA 3.0",
        hf_id="cc-by-nc-sa-3.0",
        url="https://www.cvlibs.net/datasets/kitti/raw_data.php",
        data="KITTI raw data (Karlsruhe Institute of Technology and Toyota Technological Institute at Chicago)",
    )

    @dataclass(frozen=True)
    class Options:
        stride: int | None = stride_option("file numbers n with n % stride == 0; 5 = 10 Hz -> 2 Hz, 1 = every frame")
        cameras: tuple[str, ...] = option(
            DEFAULT_CAMERAS, "camera streams to use, in this order (missing ones are skipped)", choices=CAMERA_STREAMS
        )
        convention: Literal["devkit", "pykitti"] = option(
            "devkit", "camera model: devkit = the exact P_rect camera, pykitti = x baseline only"
        )
        rate_hz: float = rate_option("on the ~10 Hz synced frames 2.0 keeps every 5th")

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        super().__init__(root, version, split, options)
        self.stride: int | None = self.options.stride
        self.rate_hz: float = self.options.rate_hz
        self.cameras: tuple[str, ...] = self.options.cameras
        self.convention: str = self.options.convention
        self._calib: dict[str, KittiCalibration] = {}

    # -- discovery ---------------------------------------------------------------------------

    def _drive_dirs(self) -> list[Path]:
        out = []
        for date_dir in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for d in sorted(date_dir.iterdir()):
                m = _DRIVE_RE.match(d.name)
                if d.is_dir() and m and m.group(1) == date_dir.name:
                    out.append(d)
        return out

    def _drive(self, path: Path) -> _Drive:
        cams = [c for c in self.cameras if (path / c).is_dir()]
        missing = [s for s in (_LIDAR_STREAM, _OXTS_STREAM) if not (path / s / "data").is_dir()]
        if not cams:
            missing.append(" or ".join(self.cameras))
        if missing:
            raise DatasetError(
                f"{path}: stream folder(s) {', '.join(missing)} missing; re-extract the drive's sync zip"
            )
        files = {s: _numbered_files(path / s / "data") for s in [*cams, _LIDAR_STREAM, _OXTS_STREAM]}
        cam_ts = {c: _read_timestamps(path / c / "timestamps.txt") for c in cams}
        common = set.intersection(*(set(f) for f in files.values()))
        # a camera frame without a timestamp line is as good as missing
        for c in cams:
            ts = cam_ts[c]
            common = {n for n in common if n < len(ts) and ts[n] is not None}
        return _Drive(path.parent.name, path, cams, files, cam_ts, sorted(common))

    def _identity_files(self, digest: IdentityDigest) -> None:
        """Calibration, timestamps and OXTS by content; image and Velodyne files by name and size."""
        for drive in self._drive_dirs():
            for name in _CALIB_FILES:
                digest.add_content(drive.parent / name)
            for stream in sorted(p for p in drive.iterdir() if p.is_dir()):
                for ts in sorted(stream.glob("timestamps*.txt")):
                    digest.add_content(ts)
                for path in sorted((stream / "data").glob("*")) if (stream / "data").is_dir() else []:
                    if stream.name == _OXTS_STREAM:
                        digest.add_content(path)
                    else:
                        digest.add_listing(path)

    def _selected(self, drive: _Drive) -> list[tuple[int, int]]:
        """``(frame index, file number)`` of the kept frames: by ``rate_hz`` on the first camera's
        timestamps (index = 0, 1, 2, ...), or with ``stride`` numbers ``n % stride == 0`` (index
        ``n // stride``, as before)."""
        if self.stride is not None:
            return [(n // self.stride, n) for n in drive.numbers if n % self.stride == 0]
        ts = drive.cam_ts[drive.cameras[0]]
        kept = select_by_rate([ts[n] for n in drive.numbers], self.rate_hz)
        return [(i, drive.numbers[k]) for i, k in enumerate(kept)]

    def scenes(self) -> list[Scene]:
        drives = self._drive_dirs()
        if not drives:
            hint = (
                " (this looks like a date folder: use its parent)"
                if re.fullmatch(r"\d{4}_\d{2}_\d{2}", self.root.name)
                else ""
            )
            raise DatasetError(
                f"{self.root}: no <date>/<date>_drive_<n>_sync folders found{hint}; point --root at the folder "
                "holding the KITTI raw date folders"
            )
        out = []
        for d in drives:
            try:
                drive = self._drive(d)
                n = len(self._selected(drive))
                num_frames, num_images, skipped = n, n * len(drive.cameras), len(drive.numbers) - n
            except DatasetError:
                num_frames = num_images = skipped = None  # frames() raises the error for this drive
            out.append(Scene(d.name, self.name, self.split or "all", num_frames, num_images, skipped))
        return out

    def calibration(self, date: str) -> KittiCalibration:
        """Calibration of a date folder (cached), for the adapter's cameras and convention."""
        if date not in self._calib:
            self._calib[date] = load_calibration(self.root / date, self.cameras, self.convention)
        return self._calib[date]

    # -- frames ------------------------------------------------------------------------------

    def frames(self, scene_id: str) -> Iterator[Frame]:
        m = _DRIVE_RE.match(scene_id)
        path = self.root / (m.group(1) if m else "?") / scene_id
        if not m or not path.is_dir():
            raise DatasetError(
                f"{path}: no such KITTI drive folder; scene ids look like '2011_09_26_drive_0001_sync' "
                "and live in <root>/<date>/"
            )
        drive = self._drive(path)
        calib = self.calibration(drive.date)
        oxts_files = drive.files[_OXTS_STREAM]
        # Mercator scale and origin from the drive's first OXTS file, not the first selected frame.
        origin_path = oxts_files[min(oxts_files)]
        origin = _read_oxts(origin_path)
        selected = self._selected(drive)
        if not selected:
            return
        numbers = [n for _, n in selected]
        packets = np.stack([_read_oxts(oxts_files[n]) for n in numbers])
        poses = oxts_poses(packets, origin)
        T_imu_velo = inv_T(calib.T_velo_imu)
        sizes = {}
        for c in drive.cameras:
            sizes[c] = calib.size[c] or _png_size(drive.files[c][numbers[0]])
        for (index, n), T_w_imu in zip(selected, poses, strict=True):
            # A non-finite OXTS packet (or origin packet) is this frame's error, with an identity pose.
            where = f"{oxts_files[n]} (Mercator origin {origin_path.name})"
            T_w_imu, pose_error = _geometry(np.eye(4), check.rigid, T_w_imu, where, "OXTS pose")
            frame_error = pose_error or calib.velo_imu_error
            cameras = []
            for c in drive.cameras:
                img = drive.files[c][n]
                error = calib.errors.get(c) or pose_error
                cameras.append(
                    Camera(
                        name=c,
                        image_path=img.relative_to(self.root).as_posix(),
                        width=sizes[c][0],
                        height=sizes[c][1],
                        K=calib.K[c].copy(),
                        T_ego_cam=inv_T(calib.T_cam_imu(c)),
                        T_world_ego=T_w_imu.copy(),
                        timestamp_us=int(drive.cam_ts[c][n]),
                        read_bytes=_reader(img),
                        distortion=None,
                        meta={"frame_number": n},
                        error=None if error is None else f"{error} (camera {c}, frame {n})",
                    )
                )
            yield Frame(
                scene=scene_id,
                index=index,
                timestamp_us=cameras[0].timestamp_us,
                cameras=cameras,
                load_points=self._points_loader(drive.files[_LIDAR_STREAM][n], T_w_imu @ T_imu_velo),
                T_world_ego=T_w_imu.copy(),
                meta={"frame_number": n, "date": drive.date},
                error=frame_error,
            )

    @staticmethod
    def _points_loader(path: Path, T_world_velo: np.ndarray) -> Callable[[], np.ndarray]:
        def load() -> np.ndarray:
            return transform_points(T_world_velo, load_velodyne(path))

        return load
