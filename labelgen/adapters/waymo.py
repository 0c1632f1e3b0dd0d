"""Waymo Open Dataset, Perception v2 (Parquet components) -> labelgen scenes and frames.

Public:

* :class:`WaymoAdapter` (registered as ``waymo``)
* :func:`beam_inclinations` -- per-row inclinations of a range image (row 0 = highest beam)
* :func:`pixel_pose_matrices` -- ``lidar_pose`` channels (roll, pitch, yaw, x, y, z) -> (..., 4, 4)
* :func:`range_image_to_vehicle_points` -- range image -> points in the frame's vehicle frame,
  exactly as Waymo's ``convert_range_image_to_cartesian``
* :func:`range_image_to_world_points` -- the same points in the world frame (what frames return)
* :func:`project_rolling_shutter` -- world points -> pixels of a Waymo camera with per-pixel
  capture times (the rolling-shutter model; the pipeline's default is the global approximation)
* :meth:`WaymoAdapter.vehicle_poses` -- a segment's 10 Hz frame timestamps and poses
* :data:`T_WAYMOCAM_OPENCV` -- OpenCV camera axes -> Waymo camera axes

Layout: ``<dataset_dir>/<component>/<segment>.parquet`` for the
components ``camera_image``, ``camera_calibration``, ``lidar``, ``lidar_calibration``,
``lidar_pose`` and ``vehicle_pose``. ``dataset_dir`` is the root, or ``root/<split>`` when a split
is given (the released bucket has ``training/``, ``validation/``, ``testing/`` above the tags).

Conventions turned into labelgen's here, so nothing downstream knows it reads Waymo:

* Waymo's camera frame is x forward, y left, z up; ``Camera.T_ego_cam = extrinsic @ T_WAYMOCAM_OPENCV``
  gives an OpenCV camera frame, in which Waymo's ``u_n = -y/x, v_n = -z/x`` become ``x/z, y/z``.
  Waymo's distortion (k1, k2, p1, p2, k3) is OpenCV's model with the same equations, and its
  pixel 0 is the left edge of the first pixel like labelgen's, so ``K`` is used as is.
* A camera's ``T_world_ego`` is the SDC pose of its ``camera_image`` row (at ``pose_timestamp``).
  Rolling shutter: by default LiDAR is projected with each pixel's readout time
  (``Camera.projector`` = :func:`project_rolling_shutter`, ``meta["rolling_shutter"] = "compensated"``),
  from the readout timing and velocities kept in ``meta``; with ``rolling_shutter=false``, or for
  global-shutter cameras, the single pose is used (``"global_approx"``). Labels are unprojected
  with the single pose (the sub-pixel-time motion is not modelled on the trainer side).
* LiDAR: all five range images (returns from the ``returns`` option) become world points; the TOP
  LiDAR's per-pixel poses remove the ego motion during the sweep.
* 10 Hz -> 2 Hz: ``rate_hz`` (default 2.0, :mod:`labelgen.adapters.sampling`: every 5th frame) on
  the segment's sorted frame timestamps, or every ``stride``-th frame with the legacy ``stride``
  option; ``Frame.index`` = 0, 1, 2, ... either way.
* Scenes = every segment with a file in any component folder: a segment missing a component is
  listed and fails in :meth:`WaymoAdapter.frames` (``vehicle_pose``, ``camera_image``,
  ``camera_calibration``) or per frame in ``load_points`` (the LiDAR components), naming the
  missing file; a 0-byte component file is an error naming it.
* Geometry is validated (:mod:`labelgen.adapters.validate`): an invalid camera calibration
  (intrinsics with f_u, f_v > 0, finite distortion, rigid extrinsic) or image pose is that camera's
  ``Camera.error``; an invalid vehicle pose is the frame's ``Frame.error`` (identity placeholder);
  an invalid LiDAR calibration fails ``load_points`` naming the file; non-finite points are dropped.
* ``Frame.T_world_ego`` = the frame's ``vehicle_pose`` (``world_from_vehicle``), also kept as
  ``Frame.meta["T_world_vehicle"]``.
* Options (:class:`WaymoAdapter.Options`): ``stride``, ``returns``, ``lasers``, ``cameras``,
  ``rolling_shutter``, ``rate_hz``. Data identity: names and sizes of the component Parquet files (a segment's
  files are written once; their bytes are never read for it).

Parquet is read by column and with a timestamp filter, so a segment's images are never loaded at
once: camera metadata (no image column) is read once per segment, and a frame's JPEG bytes are
read on the first ``read_bytes`` call of any of its cameras, together, in one filtered read.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labelgen.adapters import Adapter, DatasetError, IdentityDigest, Licence, option, register, resolve_inside
from labelgen.adapters import validate as check
from labelgen.adapters.sampling import rate_option, select_by_rate, stride_option
from labelgen.geometry import distort_normalized, project_points
from labelgen.types import Camera, Frame, Scene

__all__ = [
    "WaymoAdapter",
    "T_WAYMOCAM_OPENCV",
    "CAMERA_NAMES",
    "LASER_NAMES",
    "beam_inclinations",
    "pixel_pose_matrices",
    "range_image_to_vehicle_points",
    "range_image_to_world_points",
    "project_rolling_shutter",
]

CAMERA_NAMES: dict[int, str] = {1: "FRONT", 2: "FRONT_LEFT", 3: "FRONT_RIGHT", 4: "SIDE_LEFT", 5: "SIDE_RIGHT"}
LASER_NAMES: dict[int, str] = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
ROLLING_SHUTTER_DIRECTIONS: dict[int, str] = {
    0: "UNKNOWN",
    1: "TOP_TO_BOTTOM",
    2: "LEFT_TO_RIGHT",
    3: "BOTTOM_TO_TOP",
    4: "RIGHT_TO_LEFT",
    5: "GLOBAL_SHUTTER",
}

# Columns of p_waymo = R @ p_opencv: OpenCV x (right) = Waymo -y, OpenCV y (down) = Waymo -z,
# OpenCV z (forward) = Waymo x.
T_WAYMOCAM_OPENCV = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

COMPONENTS = ("camera_image", "camera_calibration", "lidar", "lidar_calibration", "lidar_pose", "vehicle_pose")
KNOWN_SPLITS = ("training", "validation", "testing")

_TS = "key.frame_timestamp_micros"
_SEG = "key.segment_context_name"
_CAM = "key.camera_name"
_LASER = "key.laser_name"
_IMG = "[CameraImageComponent]"
_CCAL = "[CameraCalibrationComponent]"
_LID = "[LiDARComponent]"
_LCAL = "[LiDARCalibrationComponent]"
_LPOSE = "[LiDARPoseComponent]"
_VPOSE = "[VehiclePoseComponent].world_from_vehicle.transform"

_CAMERA_META_COLUMNS = [
    _TS,
    _CAM,
    f"{_IMG}.pose.transform",
    f"{_IMG}.pose_timestamp",
    f"{_IMG}.rolling_shutter_params.shutter",
    f"{_IMG}.rolling_shutter_params.camera_trigger_time",
    f"{_IMG}.rolling_shutter_params.camera_readout_done_time",
    f"{_IMG}.velocity.linear_velocity.x",
    f"{_IMG}.velocity.linear_velocity.y",
    f"{_IMG}.velocity.linear_velocity.z",
    f"{_IMG}.velocity.angular_velocity.x",
    f"{_IMG}.velocity.angular_velocity.y",
    f"{_IMG}.velocity.angular_velocity.z",
]


# --------------------------------------------------------------------------------------------
# Range images -> points (pure functions)
# --------------------------------------------------------------------------------------------


def beam_inclinations(
    height: int, inclination_min: float, inclination_max: float, values: Sequence[float] | None
) -> np.ndarray:
    """Inclination (rad) of each range-image row, (height,) float64, row 0 = highest beam.

    Waymo stores explicit per-beam values for the TOP LiDAR (lowest beam first) and only min/max
    for the short-range LiDARs, whose beams are then uniform at bin centres
    ``min + (i + 0.5) / H * (max - min)``. Either way the array is reversed, because range-image
    row 0 is the top beam.
    """
    if values is not None and len(values) > 0:
        incl = np.asarray(values, dtype=np.float64)
        if incl.shape != (height,):
            raise ValueError(f"{incl.size} beam inclinations for a range image of {height} rows")
    else:
        incl = inclination_min + (np.arange(height, dtype=np.float64) + 0.5) / height * (
            inclination_max - inclination_min
        )
    return incl[::-1].copy()


def pixel_pose_matrices(pose_image: np.ndarray) -> np.ndarray:
    """``lidar_pose`` values (..., 6) of (roll, pitch, yaw, x, y, z) -> (..., 4, 4) vehicle->world.

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` as in Waymo's ``transform_utils.get_rotation_matrix``,
    written out in closed form to stay vectorised.
    """
    P = np.asarray(pose_image, dtype=np.float64)
    cr, sr = np.cos(P[..., 0]), np.sin(P[..., 0])
    cp, sp = np.cos(P[..., 1]), np.sin(P[..., 1])
    cy, sy = np.cos(P[..., 2]), np.sin(P[..., 2])
    T = np.zeros(P.shape[:-1] + (4, 4))
    T[..., 0, 0] = cy * cp
    T[..., 0, 1] = cy * sp * sr - sy * cr
    T[..., 0, 2] = cy * sp * cr + sy * sr
    T[..., 1, 0] = sy * cp
    T[..., 1, 1] = sy * sp * sr + cy * cr
    T[..., 1, 2] = sy * sp * cr - cy * sr
    T[..., 2, 0] = -sp
    T[..., 2, 1] = cp * sr
    T[..., 2, 2] = cp * cr
    T[..., :3, 3] = P[..., 3:6]
    T[..., 3, 3] = 1.0
    return T


def _sensor_points_in_vehicle(
    range_image: np.ndarray, extrinsic: np.ndarray, inclinations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Valid pixels' points in the vehicle frame (before per-pixel poses) and their (row, col) mask."""
    R_img = np.asarray(range_image, dtype=np.float64)
    rng = R_img[..., 0] if R_img.ndim == 3 else R_img
    height, width = rng.shape
    E = np.asarray(extrinsic, dtype=np.float64)
    if inclinations.shape != (height,):
        raise ValueError(f"{inclinations.size} inclinations for a range image of {height} rows")
    # Column 0 looks backwards (azimuth ~ +pi) and azimuth decreases to the right; the extrinsic's
    # yaw is subtracted so that the extrinsic rotation below does not apply it twice.
    az_correction = np.arctan2(E[1, 0], E[0, 0])
    azimuth = ((width - np.arange(width, dtype=np.float64) - 0.5) / width * 2.0 - 1.0) * np.pi - az_correction
    mask = rng > 0
    rows, cols = np.nonzero(mask)
    r = rng[rows, cols]
    incl = inclinations[rows]
    az = azimuth[cols]
    cos_incl = np.cos(incl)
    p_sensor = np.stack([np.cos(az) * cos_incl * r, np.sin(az) * cos_incl * r, np.sin(incl) * r], axis=-1)
    return p_sensor @ E[:3, :3].T + E[:3, 3], mask


def range_image_to_world_points(
    range_image: np.ndarray,
    extrinsic: np.ndarray,
    inclinations: np.ndarray,
    T_world_vehicle: np.ndarray,
    pixel_pose: np.ndarray | None = None,
) -> np.ndarray:
    """Range image (H, W) or (H, W, C) (channel 0 = range, m) -> world points (N, 3) float64.

    ``extrinsic``: LiDAR -> vehicle (4, 4); ``inclinations``: from :func:`beam_inclinations`;
    ``T_world_vehicle``: the frame's ``vehicle_pose``; ``pixel_pose``: for the TOP LiDAR, the
    (H, W, 6) ``lidar_pose`` image (or (H, W, 4, 4) matrices). Pixels with range <= 0 are dropped;
    points come in row-major pixel order.

    With per-pixel poses Waymo computes ``inv(T_world_vehicle) @ pixel_pose @ p`` (frame vehicle
    frame); going to the world frame afterwards cancels the frame pose, so it is skipped here:
    ``pixel_pose @ p`` is the same point without the round trip through a (float32-stored) pose.
    """
    p_vehicle, mask = _sensor_points_in_vehicle(range_image, extrinsic, inclinations)
    if pixel_pose is None:
        T = np.asarray(T_world_vehicle, dtype=np.float64)
        return p_vehicle @ T[:3, :3].T + T[:3, 3]
    poses = np.asarray(pixel_pose, dtype=np.float64)
    if poses.shape[:2] != mask.shape:
        raise ValueError(f"pixel pose image of shape {poses.shape[:2]} for a range image of shape {mask.shape}")
    T_px = poses[mask]
    if T_px.shape[-1] == 6:  # (roll, pitch, yaw, x, y, z): build matrices for valid pixels only
        T_px = pixel_pose_matrices(T_px)
    return np.einsum("nij,nj->ni", T_px[:, :3, :3], p_vehicle) + T_px[:, :3, 3]


def range_image_to_vehicle_points(
    range_image: np.ndarray,
    extrinsic: np.ndarray,
    inclinations: np.ndarray,
    pixel_pose: np.ndarray | None = None,
    T_world_vehicle: np.ndarray | None = None,
) -> np.ndarray:
    """Range image -> points (N, 3) in the frame's vehicle frame, as Waymo's converter returns them.

    Same arguments as :func:`range_image_to_world_points`; ``T_world_vehicle`` is required only
    with ``pixel_pose`` (to come back from the per-pixel world poses to the frame's vehicle frame).
    """
    if pixel_pose is None:
        return range_image_to_world_points(range_image, extrinsic, inclinations, np.eye(4))
    if T_world_vehicle is None:
        raise ValueError("per-pixel poses need the frame's T_world_vehicle to return to the vehicle frame")
    world = range_image_to_world_points(range_image, extrinsic, inclinations, np.eye(4), pixel_pose)
    T = np.linalg.inv(np.asarray(T_world_vehicle, dtype=np.float64))
    return world @ T[:3, :3].T + T[:3, 3]


# --------------------------------------------------------------------------------------------
# Rolling shutter
# --------------------------------------------------------------------------------------------


_ROLLING_DIRECTIONS = ("LEFT_TO_RIGHT", "RIGHT_TO_LEFT", "TOP_TO_BOTTOM", "BOTTOM_TO_TOP")


def _readout_fraction(direction: str, u: np.ndarray, v: np.ndarray, width: int, height: int) -> np.ndarray:
    """Share of the readout elapsed when pixel (u, v) is exposed."""
    if direction == "LEFT_TO_RIGHT":
        return u / width
    if direction == "RIGHT_TO_LEFT":
        return (width - u) / width
    if direction == "TOP_TO_BOTTOM":
        return v / height
    if direction == "BOTTOM_TO_TOP":
        return (height - v) / height
    raise ValueError(f"not a rolling-shutter direction: {direction}")


def _camera_from_world(points_world: np.ndarray, camera: Camera, dt_s: np.ndarray) -> np.ndarray:
    """OpenCV camera-frame points (N, 3) with the camera pose extrapolated by ``dt_s`` (N,) seconds.

    The SDC pose at ``pose_timestamp`` moves with the row's world-frame velocity: the vehicle
    origin by ``v * dt`` and the attitude by ``exp([w]x dt)`` (left-multiplied, w in world axes).
    """
    v = np.asarray(camera.meta.get("linear_velocity_world", np.zeros(3)), dtype=np.float64)
    w = np.asarray(camera.meta.get("angular_velocity_world", np.zeros(3)), dtype=np.float64)
    R0, t0 = camera.T_world_ego[:3, :3], camera.T_world_ego[:3, 3]
    speed = np.linalg.norm(w)
    if speed > 0:
        k = w / speed
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        theta = speed * dt_s
        dR = np.eye(3) + np.sin(theta)[:, None, None] * Kx + (1 - np.cos(theta))[:, None, None] * (Kx @ Kx)
    else:
        dR = np.broadcast_to(np.eye(3), (len(dt_s), 3, 3))
    R = dR @ R0  # (N, 3, 3) ego -> world at each point's time
    t = t0 + dt_s[:, None] * v
    p_ego = np.einsum("nji,nj->ni", R, points_world - t)  # R^T (p - t)
    T_cam_ego = np.linalg.inv(camera.T_ego_cam)
    return p_ego @ T_cam_ego[:3, :3].T + T_cam_ego[:3, 3]


def _project_camera_rolling(
    points_world: np.ndarray, min_depth_m: float, camera: Camera
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``Camera.projector`` of a rolling-shutter Waymo camera (picklable, unlike a lambda)."""
    return project_rolling_shutter(points_world, camera, min_depth_m)


def project_rolling_shutter(
    points_world: np.ndarray, camera: Camera, min_depth_m: float = 1.0, iterations: int = 10
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Project world points (N, 3) into a Waymo camera, each at the time its pixel was read out.

    Pixel time ``trigger + shutter / 2 + (readout_done - trigger - shutter) * fraction`` with the
    fraction along the readout direction (e.g. ``u / width`` for LEFT_TO_RIGHT); the pixel depends
    on the time and the time on the pixel, so this iterates the fixed point (the image moves a few
    pixels during a readout, so it contracts fast). Returns ``(u, v, z, index)`` like
    :func:`labelgen.geometry.project_points`. Cameras without rolling-shutter timing in ``meta``
    (or with a global shutter) fall back to the global-shutter projection.
    """
    P = np.asarray(points_world, dtype=np.float64)
    meta = camera.meta
    direction = meta.get("rolling_shutter_direction", "UNKNOWN")
    pose_t = meta.get("pose_timestamp_s")
    timing = [meta.get(k) for k in ("trigger_time_s", "readout_done_time_s", "shutter_s")]
    cam_pts = _camera_from_world(P, camera, np.zeros(len(P)))
    if pose_t is None or any(x is None for x in timing) or direction not in _ROLLING_DIRECTIONS:
        return project_points(cam_pts, camera.K, camera.width, camera.height, camera.distortion, min_depth_m)
    trigger, done, shutter = (float(x) for x in timing)
    for _ in range(iterations):
        # Unbounded pixel coordinates of the current estimate (points beyond the edges still get a
        # clipped readout time; the final projection applies the image bounds).
        z = cam_pts[:, 2]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            xd, yd = distort_normalized(cam_pts[:, 0] / z, cam_pts[:, 1] / z, camera.distortion)
        u = camera.K[0, 0] * xd + camera.K[0, 1] * yd + camera.K[0, 2]
        v = camera.K[1, 1] * yd + camera.K[1, 2]
        frac = _readout_fraction(direction, u, v, camera.width, camera.height)
        frac = np.clip(np.where((z > 0) & np.isfinite(frac), frac, 0.5), 0.0, 1.0)
        dt = trigger + shutter / 2 + (done - trigger - shutter) * frac - float(pose_t)
        cam_pts = _camera_from_world(P, camera, dt)
    uu, vv, z, idx = project_points(cam_pts, camera.K, camera.width, camera.height, camera.distortion, min_depth_m)
    return uu, vv, z, idx


# --------------------------------------------------------------------------------------------
# Parquet helpers
# --------------------------------------------------------------------------------------------


def _read(path: Path, columns: list[str], timestamp_us: int | None = None) -> pa.Table:
    """Read ``columns`` of one component file, optionally only the rows of one frame.

    The timestamp filter lets pyarrow skip row groups by their statistics, so a frame's rows are
    read without decoding the rest of the segment (one row group per frame in the released files'
    spirit; with larger row groups only the groups holding the frame are read).
    """
    if not path.is_file():
        raise DatasetError(f"{path}: missing Waymo v2 component file; download this component for the segment")
    check.require_nonempty(path, "Waymo v2 component file", "re-download it")
    try:
        schema = pq.read_schema(path)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise DatasetError(
                f"{path}: missing column(s) {', '.join(missing)}; is this a Waymo Open Dataset v2 component file?"
            )
        filters = None if timestamp_us is None else [(_TS, "=", int(timestamp_us))]
        return pq.read_table(path, columns=columns, filters=filters)
    except DatasetError:
        raise
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(f"{path}: cannot read Parquet ({exc}); re-download the file") from exc


def _transforms(table: pa.Table, column: str, path: Path) -> np.ndarray:
    """(N, 4, 4) float64 of a column of row-major 16-number transforms (float32 or float64)."""
    arr = table.column(column).combine_chunks()
    if arr.null_count:
        raise DatasetError(f"{path}: {arr.null_count} null value(s) in {column}")
    flat = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    if flat.size != 16 * len(arr):
        raise DatasetError(f"{path}: {column} must hold 16 numbers per row (a row-major 4x4 transform)")
    return flat.reshape(-1, 4, 4)


def _enum_names(table: pa.Table, column: str, names: dict[int, str], path: Path) -> list[str]:
    """Enum column as names; accepts integer codes (schema) and strings such as ``'FRONT'``."""
    values = table.column(column).to_pylist()
    known = set(names.values())
    out = []
    for value in values:
        if isinstance(value, str):
            name = value.strip().upper().rsplit(".", 1)[-1]  # 'FRONT' or 'CameraName.FRONT'
        elif value is not None and int(value) in names:
            name = names[int(value)]
        else:
            name = None
        if name not in known:
            raise DatasetError(f"{path}: unknown {column} value {value!r}; expected one of {sorted(known)}")
        out.append(name)
    return out


def _floats(table: pa.Table, column: str) -> np.ndarray:
    return table.column(column).to_numpy(zero_copy_only=False).astype(np.float64)


def _range_image(table: pa.Table, row: int, prefix: str, path: Path, what: str) -> np.ndarray | None:
    """One row's range image (H, W, C) float64 from its ``values``/``shape`` columns; None if null."""
    values = table.column(f"{prefix}.values")[row]
    shape = table.column(f"{prefix}.shape")[row]
    if not values.is_valid or not shape.is_valid:
        return None
    dims = [int(d) for d in shape.as_py()]
    flat = values.values.to_numpy(zero_copy_only=False).astype(np.float64)
    if len(dims) != 3 or int(np.prod(dims)) != flat.size:
        raise DatasetError(f"{path}: {what}: {flat.size} values do not fill the stated shape {dims}")
    return flat.reshape(dims)


# --------------------------------------------------------------------------------------------
# Adapter
# --------------------------------------------------------------------------------------------


class _FrameImages:
    """JPEG bytes of one frame's cameras, read together on first use (one filtered read)."""

    def __init__(self, path: Path, timestamp_us: int) -> None:
        self.path = path
        self.timestamp_us = timestamp_us
        self._images: dict[str, bytes] | None = None

    def get(self, camera: str) -> bytes:
        if self._images is None:
            table = _read(self.path, [_CAM, f"{_IMG}.image"], self.timestamp_us)
            names = _enum_names(table, _CAM, CAMERA_NAMES, self.path)
            self._images = dict(zip(names, table.column(f"{_IMG}.image").to_pylist(), strict=True))
        image = self._images.get(camera)
        if not image:
            raise DatasetError(
                f"{self.path}: no image bytes for camera {camera} at frame {self.timestamp_us}; re-download the file"
            )
        return image


@register
class WaymoAdapter(Adapter):
    """Waymo Open Dataset Perception v2: one Parquet per component per segment; scenes = segments.

    Options: :class:`WaymoAdapter.Options` (``rolling_shutter`` true: LiDAR is projected with the
    per-pixel readout time, :func:`project_rolling_shutter`; false: one pose per image).
    """

    name = "waymo"
    description = "Waymo Open Dataset Perception v2 (Parquet components; 5 cameras, 5 range-image LiDARs)"
    needs = (
        "ROOT (or ROOT/<split>) with camera_image/, camera_calibration/, lidar/, lidar_calibration/, "
        "lidar_pose/, vehicle_pose/ each holding <segment>.parquet"
    )
    licence = Licence(
        name="Waymo Dataset License Agreement for Non-Commercial Use",
        hf_id="other",
        url="https://waymo.com/open/terms/",
        data="Waymo Open Dataset (Waymo LLC)",
        terms="waymo-open-dataset-license",
    )

    @dataclass(frozen=True)
    class Options:
        stride: int | None = stride_option("every stride-th frame of the segment; 5 = 10 Hz -> 2 Hz")
        returns: tuple[int, ...] = option((1,), "range-image returns turned into points: [1] or [1, 2]", choices=(1, 2))
        lasers: tuple[str, ...] | None = option(
            None, "lasers to use (default: all)", choices=tuple(LASER_NAMES.values())
        )
        cameras: tuple[str, ...] | None = option(
            None, "cameras to use (default: all)", choices=tuple(CAMERA_NAMES.values())
        )
        rolling_shutter: bool = option(True, "project LiDAR with each pixel's readout time (false: one pose per image)")
        rate_hz: float = rate_option("on the 10 Hz frames 2.0 keeps every 5th")

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Options | None = None
    ) -> None:
        super().__init__(root, version, split, options)
        self.rolling_shutter: bool = self.options.rolling_shutter
        self.stride: int | None = self.options.stride
        self.rate_hz: float = self.options.rate_hz
        self.returns: tuple[int, ...] = tuple(sorted(set(self.options.returns)))
        self.lasers: frozenset[str] | None = None if self.options.lasers is None else frozenset(self.options.lasers)
        self.cameras: frozenset[str] | None = None if self.options.cameras is None else frozenset(self.options.cameras)
        self.dataset_dir = resolve_inside(self.root, split, "split") if split else self.root
        if not (self.dataset_dir / "vehicle_pose").is_dir():
            found = [s for s in KNOWN_SPLITS if (self.dataset_dir / s / "vehicle_pose").is_dir()]
            hint = f"; it has split folder(s) {', '.join(found)}: pass split=NAME" if found else ""
            raise DatasetError(
                f"{self.dataset_dir}: no vehicle_pose/ folder; the Waymo v2 root must contain the component "
                f"folders ({', '.join(COMPONENTS)}){hint}"
            )
        if split:
            self.split_name = split
        elif self.dataset_dir.name in KNOWN_SPLITS:
            self.split_name = self.dataset_dir.name
        else:
            self.split_name = "unknown"

    # ---- paths -------------------------------------------------------------------------------

    def _path(self, component: str, segment: str) -> Path:
        return resolve_inside(self.dataset_dir, f"{component}/{segment}.parquet", f"{component} file")

    def _identity_files(self, digest: IdentityDigest) -> None:
        """Names and sizes of every component Parquet file (relative to the root, split included)."""
        for component in COMPONENTS:
            folder = self.dataset_dir / component
            for path in sorted(folder.glob("*.parquet")) if folder.is_dir() else []:
                digest.add_listing(path)

    # ---- scenes ------------------------------------------------------------------------------

    def scenes(self) -> list[Scene]:
        """Every segment that has a file in any component folder (so a segment missing a component,
        e.g. its ``vehicle_pose``, is listed and fails in :meth:`frames` naming the missing file);
        reads only key columns (no sensor data)."""
        segments = sorted(
            {
                p.stem
                for c in COMPONENTS
                if (self.dataset_dir / c).is_dir()
                for p in (self.dataset_dir / c).glob("*.parquet")
            }
        )
        out = []
        for segment in segments:
            num_frames = num_images = skipped = None
            try:
                timestamps = self._frame_timestamps(segment)
                num_frames = len(self._selected(timestamps))
                skipped = len(timestamps) - num_frames
                calib = self._path("camera_calibration", segment)
                if calib.is_file():
                    names = _enum_names(_read(calib, [_CAM]), _CAM, CAMERA_NAMES, calib)
                    num_cams = sum(1 for n in names if self.cameras is None or n in self.cameras)
                    num_images = num_frames * num_cams
            except DatasetError:  # frames() reports it for this segment
                pass
            out.append(Scene(segment, self.name, self.split_name, num_frames, num_images, skipped))
        return out

    def _frame_timestamps(self, segment: str) -> np.ndarray:
        path = self._path("vehicle_pose", segment)
        table = _read(path, [_TS])
        return np.unique(table.column(_TS).to_numpy())

    def _selected(self, timestamps: np.ndarray) -> list[int]:
        """Positions (in the sorted frame timestamps) of the kept frames: ``rate_hz``, or every
        ``stride``-th frame."""
        if self.stride is not None:
            return list(range(0, len(timestamps), self.stride))
        return select_by_rate(timestamps, self.rate_hz)

    def vehicle_poses(self, segment: str) -> tuple[np.ndarray, np.ndarray]:
        """All 10 Hz frames of a segment: sorted ``key.frame_timestamp_micros`` (N,) int64 and
        ``world_from_vehicle`` (N, 4, 4) float64 (stored as float32 or float64)."""
        path = self._path("vehicle_pose", segment)
        if not path.is_file():
            others = [c for c in COMPONENTS if self._path(c, segment).is_file()]
            what = (
                f"segment {segment!r} has {', '.join(others)} but no vehicle_pose file"
                if others
                else (f"unknown Waymo segment {segment!r} (no vehicle_pose file)")
            )
            raise DatasetError(f"{path}: missing Waymo v2 component file: {what}; download the vehicle_pose component")
        table = _read(path, [_TS, _VPOSE])
        timestamps = table.column(_TS).to_numpy()
        poses = _transforms(table, _VPOSE, path)
        order = np.argsort(timestamps, kind="stable")
        timestamps, poses = timestamps[order], poses[order]
        if np.any(np.diff(timestamps) == 0):
            raise DatasetError(f"{path}: duplicate {_TS} values; the file must hold one row per frame")
        return timestamps, poses

    # ---- frames ------------------------------------------------------------------------------

    def frames(self, scene_id: str) -> Iterator[Frame]:
        """The 2 Hz frames of one segment, in time order; images and LiDAR are read lazily."""
        vp_ts, vp_T = self.vehicle_poses(scene_id)

        calibration = self._camera_calibration(scene_id)
        img_path = self._path("camera_image", scene_id)
        meta_table = _read(img_path, _CAMERA_META_COLUMNS)
        cam_rows = self._camera_rows(meta_table, img_path)

        vp_path = self._path("vehicle_pose", scene_id)
        for index, k in enumerate(self._selected(vp_ts)):
            ts = int(vp_ts[k])
            where = f"{vp_path}: frame {ts} world_from_vehicle"
            try:
                T_world_vehicle, frame_error = check.rigid(vp_T[k], where, "transform"), None
            except DatasetError as exc:
                T_world_vehicle, frame_error = np.eye(4), str(exc)
            images = _FrameImages(img_path, ts)
            cameras = []
            for cam_name, row in sorted(cam_rows.get(ts, {}).items(), key=lambda kv: _camera_order(kv[0])):
                if self.cameras is not None and cam_name not in self.cameras:
                    continue
                if cam_name not in calibration:
                    raise DatasetError(
                        f"{self._path('camera_calibration', scene_id)}: no calibration for camera {cam_name}, "
                        f"which has images in {img_path}"
                    )
                cameras.append(self._camera(scene_id, ts, cam_name, calibration[cam_name], row, images, img_path))
            yield Frame(
                scene=scene_id,
                index=index,
                timestamp_us=ts,
                cameras=cameras,
                load_points=self._points_loader(scene_id, ts, T_world_vehicle),
                T_world_ego=T_world_vehicle.copy(),
                meta={"frame_timestamp_micros": ts, "T_world_vehicle": T_world_vehicle, "dataset": self.name},
                error=frame_error,
            )

    def _camera_calibration(self, segment: str) -> dict[str, dict]:
        path = self._path("camera_calibration", segment)
        intr = [f"{_CCAL}.intrinsic.{k}" for k in ("f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3")]
        cols = [_CAM, *intr, f"{_CCAL}.extrinsic.transform", f"{_CCAL}.width", f"{_CCAL}.height"]
        schema_names = pq.read_schema(path).names if path.is_file() else []
        rs_col = f"{_CCAL}.rolling_shutter_direction"
        if rs_col in schema_names:
            cols.append(rs_col)
        table = _read(path, cols)
        names = _enum_names(table, _CAM, CAMERA_NAMES, path)
        extrinsics = _transforms(table, f"{_CCAL}.extrinsic.transform", path)
        values = {c: _floats(table, c) for c in intr}
        widths = table.column(f"{_CCAL}.width").to_pylist()
        heights = table.column(f"{_CCAL}.height").to_pylist()
        directions = table.column(rs_col).to_pylist() if rs_col in cols else [0] * len(names)
        out = {}
        for i, cam in enumerate(names):
            f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = (values[c][i] for c in intr)
            if not widths[i] or not heights[i]:
                raise DatasetError(f"{path}: camera {cam} has no image size; re-download the file")
            entry: dict = {
                "width": int(widths[i]),
                "height": int(heights[i]),
                "rolling_shutter_direction": ROLLING_SHUTTER_DIRECTIONS.get(int(directions[i] or 0), "UNKNOWN"),
                "error": None,
            }
            where = f"{path}: camera {cam}"
            try:  # an invalid record is this camera's error (its rows), not the segment's
                extrinsic = check.rigid(extrinsics[i], where, "extrinsic.transform")
                entry.update(
                    K=check.intrinsics([[f_u, 0.0, c_u], [0.0, f_v, c_v], [0.0, 0.0, 1.0]], where, "intrinsic"),
                    distortion=check.distortion([k1, k2, p1, p2, k3], where, what="intrinsic k1, k2, p1, p2, k3"),
                    T_ego_cam=extrinsic @ T_WAYMOCAM_OPENCV,
                    T_vehicle_waymocam=extrinsic,
                )
            except DatasetError as exc:
                entry.update(K=np.eye(3), distortion=None, T_ego_cam=np.eye(4), T_vehicle_waymocam=np.eye(4))
                entry["error"] = f"{exc}"
            out[cam] = entry
        return out

    @staticmethod
    def _camera_rows(table: pa.Table, path: Path) -> dict[int, dict[str, dict]]:
        """Per frame timestamp and camera: pose, pose time and shutter timing (no image bytes)."""
        names = _enum_names(table, _CAM, CAMERA_NAMES, path)
        ts = table.column(_TS).to_numpy()
        poses = _transforms(table, f"{_IMG}.pose.transform", path)
        pose_t = _floats(table, f"{_IMG}.pose_timestamp")
        cols = {c: _floats(table, c) for c in _CAMERA_META_COLUMNS[4:]}
        rows: dict[int, dict[str, dict]] = {}
        for i, cam in enumerate(names):
            if not np.isfinite(pose_t[i]):
                raise DatasetError(f"{path}: camera {cam} at frame {ts[i]} has no pose_timestamp")
            rows.setdefault(int(ts[i]), {})[cam] = {
                "T_world_ego": poses[i],
                "pose_timestamp": float(pose_t[i]),
                "shutter_s": float(cols[f"{_IMG}.rolling_shutter_params.shutter"][i]),
                "trigger_time_s": float(cols[f"{_IMG}.rolling_shutter_params.camera_trigger_time"][i]),
                "readout_done_time_s": float(cols[f"{_IMG}.rolling_shutter_params.camera_readout_done_time"][i]),
                "linear_velocity": np.array([cols[f"{_IMG}.velocity.linear_velocity.{a}"][i] for a in "xyz"]),
                "angular_velocity": np.array([cols[f"{_IMG}.velocity.angular_velocity.{a}"][i] for a in "xyz"]),
            }
        return rows

    def _camera(
        self, segment: str, ts: int, name: str, calib: dict, row: dict, images: _FrameImages, img_path: Path
    ) -> Camera:
        error = calib["error"]
        T_world_ego = np.eye(4)
        try:
            T_world_ego = check.rigid(row["T_world_ego"], f"{img_path}: camera {name} at frame {ts}", "pose.transform")
        except DatasetError as exc:
            error = error or f"{exc}"
        compensate = (
            error is None and self.rolling_shutter and calib["rolling_shutter_direction"] in _ROLLING_DIRECTIONS
        )
        camera = Camera(
            name=name,
            image_path=f"camera_image/{segment}.parquet#{ts}/{name}",
            width=calib["width"],
            height=calib["height"],
            K=calib["K"].copy(),
            T_ego_cam=calib["T_ego_cam"].copy(),
            T_world_ego=T_world_ego,
            timestamp_us=int(round(row["pose_timestamp"] * 1e6)),
            read_bytes=lambda: images.get(name),
            distortion=None if calib["distortion"] is None else calib["distortion"].copy(),
            error=error,
            meta={
                "rolling_shutter": "compensated" if compensate else "global_approx",
                "rolling_shutter_direction": calib["rolling_shutter_direction"],
                "pose_timestamp_s": row["pose_timestamp"],
                "shutter_s": row["shutter_s"],
                "trigger_time_s": row["trigger_time_s"],
                "readout_done_time_s": row["readout_done_time_s"],
                "linear_velocity_world": row["linear_velocity"],
                "angular_velocity_world": row["angular_velocity"],
                "frame_timestamp_micros": ts,
            },
        )
        if compensate:
            camera.projector = functools.partial(_project_camera_rolling, camera=camera)
        return camera

    # ---- LiDAR -------------------------------------------------------------------------------

    def _points_loader(self, segment: str, ts: int, T_world_vehicle: np.ndarray):
        def load() -> np.ndarray:
            return self.load_points(segment, ts, T_world_vehicle)

        return load

    def _lidar_calibration(self, segment: str) -> dict[str, dict]:
        path = self._path("lidar_calibration", segment)
        cols = [
            _LASER,
            f"{_LCAL}.extrinsic.transform",
            f"{_LCAL}.beam_inclination.min",
            f"{_LCAL}.beam_inclination.max",
            f"{_LCAL}.beam_inclination.values",
        ]
        table = _read(path, cols)
        names = _enum_names(table, _LASER, LASER_NAMES, path)
        extrinsics = _transforms(table, f"{_LCAL}.extrinsic.transform", path)
        lo = _floats(table, f"{_LCAL}.beam_inclination.min")
        hi = _floats(table, f"{_LCAL}.beam_inclination.max")
        vals = table.column(f"{_LCAL}.beam_inclination.values").to_pylist()
        out = {}
        for i, name in enumerate(names):
            where = f"{path}: laser {name}"
            incl = [lo[i], hi[i], *(vals[i] or [])]
            if not np.all(np.isfinite(np.asarray(incl, dtype=np.float64))):
                raise check.GeometryError(f"{where}: beam_inclination (min, max, values) is not finite")
            out[name] = {
                "extrinsic": check.rigid(extrinsics[i], where, "extrinsic.transform"),
                "min": lo[i],
                "max": hi[i],
                "values": vals[i],
            }
        return out

    def load_points(self, segment: str, timestamp_us: int, T_world_vehicle: np.ndarray) -> np.ndarray:
        """World-frame points (N, 3) of all selected lasers and returns of one frame."""
        calib_path = self._path("lidar_calibration", segment)
        calibration = self._lidar_calibration(segment)
        lidar_path = self._path("lidar", segment)
        ret_cols = [f"{_LID}.range_image_return{r}.{part}" for r in self.returns for part in ("values", "shape")]
        table = _read(lidar_path, [_LASER, *ret_cols], timestamp_us)
        if table.num_rows == 0:
            raise DatasetError(f"{lidar_path}: no LiDAR rows for frame {timestamp_us}; re-download the file")
        names = _enum_names(table, _LASER, LASER_NAMES, lidar_path)
        pose_images: dict[str, np.ndarray] = {}
        if "TOP" in names and (self.lasers is None or "TOP" in self.lasers):
            pose_images = self._pose_images(segment, timestamp_us)
        chunks = [np.zeros((0, 3))]
        for row, laser in enumerate(names):
            if self.lasers is not None and laser not in self.lasers:
                continue
            if laser not in calibration:
                raise DatasetError(f"{calib_path}: no calibration for laser {laser}, which has data in {lidar_path}")
            cal = calibration[laser]
            pixel_pose = None
            if laser == "TOP":
                if laser not in pose_images:
                    raise DatasetError(
                        f"{self._path('lidar_pose', segment)}: no TOP pixel poses for frame {timestamp_us}; "
                        "the TOP range image cannot be motion-compensated without them"
                    )
                pixel_pose = pose_images[laser]
            for r in self.returns:
                what = f"laser {laser} return {r} at frame {timestamp_us}"
                image = _range_image(table, row, f"{_LID}.range_image_return{r}", lidar_path, what)
                if image is None:
                    continue
                try:
                    incl = beam_inclinations(image.shape[0], cal["min"], cal["max"], cal["values"])
                    points = range_image_to_world_points(image, cal["extrinsic"], incl, T_world_vehicle, pixel_pose)
                except ValueError as exc:
                    raise DatasetError(f"{lidar_path}: {what}: {exc} (calibration {calib_path})") from exc
                chunks.append(points)
        return check.finite_points(np.concatenate(chunks, axis=0))

    def _pose_images(self, segment: str, timestamp_us: int) -> dict[str, np.ndarray]:
        path = self._path("lidar_pose", segment)
        prefix = f"{_LPOSE}.range_image_return1"
        table = _read(path, [_LASER, f"{prefix}.values", f"{prefix}.shape"], timestamp_us)
        names = _enum_names(table, _LASER, LASER_NAMES, path)
        out = {}
        for row, laser in enumerate(names):
            image = _range_image(table, row, prefix, path, f"pixel poses of laser {laser} at frame {timestamp_us}")
            if image is not None:
                if image.shape[2] != 6:
                    raise DatasetError(
                        f"{path}: pixel pose image of laser {laser} has {image.shape[2]} channels, not 6"
                    )
                out[laser] = image
        return out


def _camera_order(name: str) -> int:
    return {v: k for k, v in CAMERA_NAMES.items()}.get(name, 99)
