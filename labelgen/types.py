"""Core types shared by every stage.

Public: :class:`Camera`, :class:`Frame`, :class:`Scene`.

Conventions (the whole code base follows them):

* Transforms are 4x4 float64 arrays named ``T_<to>_<from>``: ``p_to = T_to_from @ p_from``.
* Camera frame: OpenCV (x right, y down, z forward). Adapters convert dataset conventions.
* Pixel convention: pixel ``(col, row) = (i, j)`` covers ``[i, i+1) x [j, j+1)`` in image
  coordinates; its centre is ``(i + 0.5, j + 0.5)``. A projected point ``(u, v)`` falls into
  pixel ``(floor(u), floor(v))``; unprojection of pixel ``(i, j)`` uses its centre.
* Depth is camera-frame z in metres (not Euclidean range); 0 means "no value".
* Timestamps are integer microseconds (``timestamp_us``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from labelgen.errors import DatasetError


@dataclass
class Camera:
    """One camera image of a frame, with everything needed to project into it.

    ``image_path`` is relative to the dataset root (or a stable pseudo-path for images that live
    inside tables, e.g. Waymo); it identifies the image in shard rows. ``read_bytes`` returns the
    encoded image (JPEG/PNG) and raises an error naming the file when it cannot.
    ``distortion`` is OpenCV's (k1, k2, p1, p2, k3) or ``None`` for an undistorted image.
    ``projector``, when set, replaces the global-shutter pinhole (+ distortion) projection of LiDAR
    into this image: ``projector(points_world, min_depth_m) -> (u, v, z, index)`` as
    :func:`labelgen.geometry.project_points` returns them (e.g. Waymo's rolling-shutter model,
    where each pixel row/column has its own capture time). Unprojection of labels keeps using
    ``K``, ``distortion`` and the single pose ``T_world_ego``.

    ``error``: why this camera cannot be labelled (a bad calibration or pose record: the message
    names the file and record; "the row's geometry columns are placeholders (identity)" is
    appended). The pipeline turns such a camera into an error row without reading
    its image. The geometry of an errored camera is a **placeholder**: ``K`` = identity (3x3),
    ``T_ego_cam`` = ``T_world_ego`` = identity (4x4), ``distortion`` = ``projector`` = ``None``, so no
    NaN/invalid matrix ever reaches a shard. As a safety net, a camera built with non-finite
    ``K``/``T_ego_cam``/``T_world_ego``/``distortion``, a ``K`` that is not 3x3 or has ``fx <= 0`` /
    ``fy <= 0``, or a transform that is not 4x4, gets such an ``error`` (and the placeholders) by
    itself; adapters validate earlier, with better messages (:mod:`labelgen.adapters.validate`).
    """

    name: str
    image_path: str
    width: int
    height: int
    K: np.ndarray
    T_ego_cam: np.ndarray
    T_world_ego: np.ndarray
    timestamp_us: int
    read_bytes: Callable[[], bytes]
    distortion: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    projector: Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None
    error: str | None = None

    def __post_init__(self) -> None:
        if self.error is None:
            problem = _camera_geometry_problem(self)
            if problem is not None:
                self.error = f"{self.image_path}: camera {self.name}: {problem}"
        if self.error is not None:
            if _PLACEHOLDER_NOTE not in self.error:
                self.error = f"{self.error}; {_PLACEHOLDER_NOTE}"
            self.K = np.eye(3)
            self.T_ego_cam = np.eye(4)
            self.T_world_ego = np.eye(4)
            self.distortion = None
            self.projector = None

    @property
    def T_world_cam(self) -> np.ndarray:
        return self.T_world_ego @ self.T_ego_cam


@dataclass
class Frame:
    """One 2 Hz frame of a scene: all cameras plus the (aggregated) LiDAR.

    ``load_points`` returns LiDAR points (N, 3) float64 in the world frame, after sweep
    aggregation and ego-motion compensation. It is lazy so that a broken LiDAR file becomes a
    per-frame error, not a failure to enumerate the scene; it raises an error naming the file.

    ``T_world_ego`` is the frame's own ego pose (4x4 float64, ego -> world) at the LiDAR/keyframe
    timestamp -- the reference pose of the frame, whereas each ``Camera.T_world_ego`` is the pose
    at that camera's timestamp. Datasets without a separate LiDAR pose use the pose of the
    keyframe/LiDAR timestamp they have. ``None`` only when the adapter cannot know it (e.g. broken
    pose records; ``warnings`` then says why and ``load_points`` raises). ``warnings`` lists
    per-frame oddities found while reading the metadata (one line each) that do not stop labelling.

    ``error``: why the frame's LiDAR/ego pose cannot be used (a bad pose record; the message names
    the file and record). Then ``T_world_ego`` is the identity (a finite placeholder) and
    ``load_points`` raises a :class:`~labelgen.errors.DatasetError` with that message, so every
    row of the frame carries it. A frame built with a non-finite ``T_world_ego`` gets such an
    ``error`` by itself (safety net; adapters validate earlier with better messages).
    """

    scene: str
    index: int
    timestamp_us: int
    cameras: list[Camera]
    load_points: Callable[[], np.ndarray]
    T_world_ego: np.ndarray | None
    warnings: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    error: str | None = None

    def __post_init__(self) -> None:
        if self.T_world_ego is not None:
            T = np.asarray(self.T_world_ego, dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"Frame.T_world_ego must be a 4x4 matrix, got shape {T.shape}")
            self.T_world_ego = T
            if self.error is None and not np.all(np.isfinite(T)):
                self.error = f"scene {self.scene} frame {self.index}: the frame's ego pose (T_world_ego) is not finite"
        if self.error is not None:
            self.T_world_ego = np.eye(4)
            self.load_points = functools.partial(_raise_frame_error, self.error)


@dataclass(frozen=True)
class Scene:
    """A scene id with its dataset and split; frames come from ``adapter.frames(scene.id)``.

    ``num_frames`` / ``num_images``: counts after subsampling, when cheap to know (else ``None``).
    ``skipped_frames``: native frames of the scene that the subsampling (``rate_hz`` / ``stride``)
    leaves out, when cheap to know (else ``None``); the build summary prints their sum.
    """

    id: str
    dataset: str
    split: str
    num_frames: int | None = None
    num_images: int | None = None
    skipped_frames: int | None = None


_PLACEHOLDER_NOTE = "the row's geometry columns are placeholders (identity)"


def _camera_geometry_problem(camera: Camera) -> str | None:
    """What makes a camera's geometry unusable (shape, finiteness, focal lengths), or None."""
    checks = (
        ("K", camera.K, (3, 3)),
        ("T_ego_cam", camera.T_ego_cam, (4, 4)),
        ("T_world_ego", camera.T_world_ego, (4, 4)),
    )
    for what, value, shape in checks:
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return f"{what} is not a numeric matrix"
        if a.shape != shape:
            return f"{what} has shape {a.shape}, expected {shape}"
        if not np.all(np.isfinite(a)):
            return f"{what} is not finite"
    K = np.asarray(camera.K, dtype=np.float64)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        return f"intrinsics have fx={K[0, 0]:g}, fy={K[1, 1]:g}; expected positive focal lengths"
    if camera.distortion is not None:
        try:
            d = np.asarray(camera.distortion, dtype=np.float64)
        except (TypeError, ValueError):
            return "distortion is not numeric"
        if not np.all(np.isfinite(d)):
            return "distortion is not finite"
    return None


def _raise_frame_error(message: str) -> np.ndarray:
    raise DatasetError(message)
