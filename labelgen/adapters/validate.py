"""Validation of calibration and pose records where they enter labelgen (shared by every adapter).

Public: :class:`GeometryError`, :func:`intrinsics`, :func:`quaternion`, :func:`quat_rotation`,
:func:`rotation`, :func:`translation`, :func:`rigid`, :func:`distortion`, :func:`finite_points`,
:func:`require_nonempty`, :data:`ROTATION_TOL`, :data:`QUATERNION_NORM_TOL`, :data:`K_LAST_ROW_TOL`.

Every check raises :class:`GeometryError` (a :class:`~labelgen.adapters.DatasetError`) whose one-line
message starts with ``where`` -- the caller names the file and record there, e.g.
``"/data/v1.0-mini/ego_pose.json record 3f2a..."`` -- and says what is wrong. What the checks
accept:

* **Intrinsics** ``K``: a finite 3x3 matrix with ``fx = K[0, 0] > 0``, ``fy = K[1, 1] > 0`` and last
  row ``(0, 0, 1)`` (within :data:`K_LAST_ROW_TOL`). Validate *camera* records only: a DDAD LiDAR
  datum legitimately carries all-zero intrinsics.
* **Quaternions** (w, x, y, z): four finite numbers whose norm is within
  :data:`QUATERNION_NORM_TOL` (1e-3) of 1; they are then normalised. A zero or NaN norm is an error
  (never silently the identity).
* **Rotation matrices**: finite 3x3 with ``max |R^T R - I| <= ROTATION_TOL`` (1e-3) and
  ``det(R) > 0``; with ``project=True`` the matrix is replaced by the nearest rotation (SVD, polar
  decomposition) -- for files that store rotations rounded to a few digits. KITTI's calibration
  files store 7 significant digits: on the 2011_09_26 calibration the largest deviation
  ``max |R^T R - I|`` of any of its rotations is 9.97e-08 (``R_01``; ``|det - 1| <= 6.4e-08``), so
  1e-3 leaves four orders of magnitude for rounding (a rotation rounded to 3 decimals stays
  inside it) and catches any real corruption (a scaled matrix: ``R * 1.1`` deviates by 0.21;
  a reflection has ``det < 0``). Waymo's float32 transforms deviate by ~8e-08.
* **Translations** and **4x4 transforms**: finite; a 4x4 rigid transform also has last row
  ``(0, 0, 0, 1)`` and a rotation block passing :func:`rotation`.
* :func:`finite_points` drops LiDAR points with a non-finite coordinate (PCL/nuPlan mark invalid
  returns with NaN), so no NaN point is ever projected; :func:`require_nonempty` refuses a 0-byte
  sensor file (an empty LiDAR file is a broken download, not "a frame without points").

Adapters turn a failing *camera* record into ``Camera.error`` (that camera's rows become error
rows; the other cameras are labelled) and a failing *frame* pose into ``Frame.error`` (every row of
the frame carries it); see ``docs/adding-a-dataset.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from labelgen.adapters import DatasetError
from labelgen.geometry import quat_to_rot

__all__ = [
    "GeometryError",
    "ROTATION_TOL",
    "QUATERNION_NORM_TOL",
    "K_LAST_ROW_TOL",
    "intrinsics",
    "quaternion",
    "quat_rotation",
    "rotation",
    "translation",
    "rigid",
    "distortion",
    "finite_points",
    "require_nonempty",
]

ROTATION_TOL = 1e-3  # max |R^T R - I| (see the module docstring for the measured KITTI deviation)
QUATERNION_NORM_TOL = 1e-3  # | |q| - 1 |
K_LAST_ROW_TOL = 1e-6  # |K[2] - (0, 0, 1)|
_LAST_ROW_TOL = 1e-6  # |T[3] - (0, 0, 0, 1)|


class GeometryError(DatasetError):
    """A calibration or pose record is not valid geometry (non-finite, not a rotation, zero focal...)."""


def _array(value: Any, shape: tuple[int, ...], where: str, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GeometryError(f"{where}: {what} must be {_shape(shape)} numbers, got {value!r}") from None
    if a.size != int(np.prod(shape)):
        raise GeometryError(f"{where}: {what} must be {_shape(shape)} numbers, got {a.size}: {_short(value)}")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise GeometryError(f"{where}: {what} is not finite: {_short(a.tolist())}")
    return a


def _shape(shape: tuple[int, ...]) -> str:
    return "x".join(map(str, shape))


def _short(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def intrinsics(K: Any, where: str, what: str = "camera intrinsics") -> np.ndarray:
    """``K`` as a validated 3x3 float64 pinhole matrix (finite, fx > 0, fy > 0, last row 0 0 1)."""
    K = _array(K, (3, 3), where, what)
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        raise GeometryError(f"{where}: {what}: fx={fx:g}, fy={fy:g}; expected positive focal lengths")
    if np.abs(K[2] - (0.0, 0.0, 1.0)).max() > K_LAST_ROW_TOL:
        raise GeometryError(f"{where}: {what} last row is {K[2].tolist()}, expected [0, 0, 1] (a pinhole K)")
    return K


def quaternion(q: Any, where: str, what: str = "rotation quaternion") -> np.ndarray:
    """A unit quaternion (w, x, y, z): four finite numbers of norm 1 +- QUATERNION_NORM_TOL, normalised."""
    q = _array(q, (4,), where, what)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise GeometryError(
            f"{where}: {what} {q.tolist()} has norm {norm:.6g}, expected a unit quaternion (w, x, y, z) "
            f"(tolerance {QUATERNION_NORM_TOL:g})"
        )
    return q / norm


def quat_rotation(q: Any, where: str, what: str = "rotation quaternion") -> np.ndarray:
    """3x3 rotation (Hamilton, :func:`labelgen.geometry.quat_to_rot`) of a validated (w, x, y, z) quaternion."""
    quaternion(q, where, what)
    return quat_to_rot(np.asarray(q, dtype=np.float64).reshape(4))


def rotation(R: Any, where: str, what: str = "rotation", project: bool = False) -> np.ndarray:
    """A validated 3x3 rotation: finite, ``max |R^T R - I| <= ROTATION_TOL``, ``det > 0``.

    ``project=True`` returns the nearest rotation (SVD) instead of ``R`` itself (rounded files)."""
    R = _array(R, (3, 3), where, what)
    dev = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if dev > ROTATION_TOL or det <= 0:
        raise GeometryError(
            f"{where}: {what} is not a rotation matrix (max |R^T R - I| = {dev:.3g}, det = {det:.6g}; "
            f"tolerance {ROTATION_TOL:g})"
        )
    if project:
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
    return R


def translation(t: Any, where: str, what: str = "translation") -> np.ndarray:
    """Three finite numbers."""
    return _array(t, (3,), where, what)


def rigid(T: Any, where: str, what: str = "transform", project: bool = False) -> np.ndarray:
    """A validated 4x4 rigid transform (finite, rotation block, last row 0 0 0 1)."""
    T = _array(T, (4, 4), where, what).copy()
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > _LAST_ROW_TOL:
        raise GeometryError(f"{where}: {what} last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    T[:3, :3] = rotation(T[:3, :3], where, f"{what} rotation", project=project)
    return T


def distortion(d: Any, where: str, size: int = 5, what: str = "distortion") -> np.ndarray:
    """``size`` finite distortion coefficients."""
    return _array(d, (size,), where, what)


def finite_points(points: np.ndarray) -> np.ndarray:
    """``points`` (N, >=3) without the rows that have a non-finite x, y or z."""
    keep = np.isfinite(points[:, :3]).all(axis=1)
    return points if keep.all() else points[keep]


def require_nonempty(path: str | Path, what: str = "LiDAR file", fix: str = "re-download or re-extract it") -> None:
    """Raise :class:`~labelgen.adapters.DatasetError` naming ``path`` if it is a 0-byte file.

    A missing file is left to the caller's reader (which says "not found")."""
    try:
        size = Path(path).stat().st_size
    except OSError:
        return
    if size == 0:
        raise DatasetError(f"{path}: {what} is empty (0 bytes); {fix}")
