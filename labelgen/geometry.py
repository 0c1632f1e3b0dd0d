"""Geometry: rotations, rigid transforms, LiDAR-to-camera projection, sparse depth images.

Public functions:

* :func:`quat_to_rot`, :func:`rot_to_quat`, :func:`make_T`, :func:`inv_T`, :func:`transform_points`
* :func:`distort_normalized`, :func:`undistort_normalized`
* :func:`project_points` (camera-frame points -> pixels), :func:`project_world_points`
* :func:`zbuffer`, :func:`remove_see_through`, :func:`sparse_depth_from_pixels`
* :func:`lidar_depth_sparse` (compiled kernel), :func:`lidar_depth_sparse_numpy` (its numpy reference),
  :func:`lidar_depth_image` (dense form), :class:`SparseDepth`
* :func:`pixel_rays`, :func:`unproject_depth`

Pixel convention (see :mod:`labelgen.types`): pixel ``(i, j)`` (column, row) covers
``[i, i+1) x [j, j+1)``; a projected point ``(u, v)`` lands in pixel ``(floor(u), floor(v))`` and
a pixel is unprojected through its centre ``(i + 0.5, j + 0.5)``. Intrinsics are applied as
``u = fx * x / z + cx`` with no half-pixel shift, exactly as the nuScenes devkit and OpenCV do.

Depth is camera-frame z in metres. All functions are vectorised over points.

Performance (``bench/bench_projection.py``): :func:`lidar_depth_sparse` runs the fused numba kernel of
:mod:`labelgen._kernels` (projection, counting-sort z-buffer, two-pointer see-through sweep in one
pass; ~5x faster than numpy). :func:`lidar_depth_sparse_numpy` is the numpy reference: its z-buffer
sorts one int64 key per point and the see-through rule gathers windows around the occupied pixels
only, bit-identical to the dense formulation (cv2.erode min filter + lexsort); it evaluates the
world -> camera transform elementwise in the kernel's order, so both give identical pixels and depths.
"""

from __future__ import annotations

import contextlib
import functools
import threading
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "ProjectionParams",
    "quat_to_rot",
    "rot_to_quat",
    "make_T",
    "inv_T",
    "transform_points",
    "distort_normalized",
    "undistort_normalized",
    "project_points",
    "project_world_points",
    "zbuffer",
    "remove_see_through",
    "lidar_depth_image",
    "lidar_depth_sparse",
    "lidar_depth_sparse_numpy",
    "sparse_depth_from_pixels",
    "SparseDepth",
    "pixel_rays",
    "unproject_depth",
]


@dataclass(frozen=True)
class ProjectionParams:
    """Parameters of LiDAR -> sparse depth image.

    min_depth_m: points with camera z <= this are dropped (nuScenes devkit default 1 m).
    see_through_window_px: side of the square window (odd) searched for a nearer return;
        0 or 1 disables see-through removal.
    see_through_rel: a point is "seen through" when its depth exceeds the nearest depth in its
        window by more than ``max(see_through_abs_m, see_through_rel * nearest)``.
    """

    min_depth_m: float = 1.0
    see_through_window_px: int = 7
    see_through_rel: float = 0.1
    see_through_abs_m: float = 0.5


def quat_to_rot(q: np.ndarray | list[float]) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion ``(w, x, y, z)`` (Hamilton); normalises ``q``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion ``(w, x, y, z)`` with w >= 0 of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def make_T(R: np.ndarray, t: np.ndarray | list[float]) -> np.ndarray:
    """4x4 rigid transform from rotation (3, 3) and translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (uses R^T, exact for rotations)."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (N, 3); returns float64 (N, 3)."""
    P = np.asarray(points, dtype=np.float64)
    # A C-contiguous R^T keeps matmul on the BLAS path (a transposed view is ~5x slower for (N,3)@(3,3)).
    out = P @ np.ascontiguousarray(T[:3, :3].T)
    out += T[:3, 3]
    return out


def distort_normalized(x: np.ndarray, y: np.ndarray, dist: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV five-coefficient model (k1, k2, p1, p2, k3) on normalised coordinates."""
    if dist is None:
        return x, y
    k1, k2, p1, p2, k3 = (list(np.asarray(dist, dtype=np.float64).ravel()) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, dist: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`distort_normalized` (OpenCV's iterative solver, normalised in/out)."""
    if dist is None or not np.any(np.asarray(dist)):
        return xd, yd
    pts = np.stack([np.ravel(xd), np.ravel(yd)], axis=-1).astype(np.float64).reshape(-1, 1, 2)
    d = np.zeros(5)
    d[: len(np.ravel(dist))] = np.ravel(dist)[:5]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):
        und = cv2.undistortPointsIter(pts, np.eye(3), d, None, None, criteria).reshape(-1, 2)
    else:  # OpenCV 5 folded undistortPointsIter into undistortPoints(..., criteria=...)
        und = cv2.undistortPoints(pts, np.eye(3), d, R=None, P=None, criteria=criteria).reshape(-1, 2)
    return und[:, 0].reshape(np.shape(xd)), und[:, 1].reshape(np.shape(yd))


def _max_valid_radius(K: np.ndarray, width: int, height: int, dist: np.ndarray) -> float:
    """Largest undistorted normalised radius that still maps into the image.

    The polynomial distortion model folds back outside the calibrated field of view, so points
    far outside it can land inside the image; they are rejected by this radius (with 5% slack).
    """
    border = np.array(
        [
            [0, 0],
            [width, 0],
            [0, height],
            [width, height],
            [width / 2, 0],
            [width / 2, height],
            [0, height / 2],
            [width, height / 2],
        ],
        dtype=np.float64,
    )
    xd = (border[:, 0] - K[0, 2]) / K[0, 0]
    yd = (border[:, 1] - K[1, 2]) / K[1, 1]
    x, y = undistort_normalized(xd, yd, dist)
    return float(np.max(np.hypot(x, y))) * 1.05


def project_points(
    points_cam: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None = None,
    min_depth_m: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Project camera-frame points (N, 3) into an image.

    Returns ``(u, v, z, index)``: float64 pixel coordinates, camera z (m), and the indices of the
    kept points in the input. Kept: ``z > min_depth_m`` and ``0 <= u < width``,
    ``0 <= v < height`` (see the module's pixel convention).
    """
    P = np.asarray(points_cam, dtype=np.float64)
    return _project_xyz(P[:, 0], P[:, 1], P[:, 2], K, width, height, distortion, min_depth_m)


def _project_xyz(
    X: np.ndarray,
    Y: np.ndarray,
    Z: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None,
    min_depth_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`project_points` on camera-frame coordinates given as three arrays."""
    front = np.flatnonzero(Z > min_depth_m)
    # np.take is several times faster than fancy indexing for gathers (numpy 2.x).
    zf = np.take(Z, front)
    x = np.take(X, front) / zf
    y = np.take(Y, front) / zf
    if distortion is not None and np.any(np.asarray(distortion)):
        ok = np.hypot(x, y) <= _max_valid_radius(K, width, height, distortion)
        front, x, y, zf = front[ok], x[ok], y[ok], zf[ok]
        x, y = distort_normalized(x, y, distortion)
    u = K[0, 0] * x
    if K[0, 1] != 0:
        u += K[0, 1] * y
    u += K[0, 2]
    v = K[1, 1] * y
    v += K[1, 2]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    keep = np.flatnonzero(inside)
    return np.take(u, keep), np.take(v, keep), np.take(zf, keep), np.take(front, keep)


def project_world_points(
    points_world: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None = None,
    min_depth_m: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`project_points` for world-frame points; ``T_world_cam`` is at the camera's timestamp."""
    P = np.asarray(points_world, dtype=np.float64)
    T_cam_world = inv_T(T_world_cam)
    # Pre-cull on depth alone (one mat-vec; ~60% of a 360-degree sweep is behind any one camera),
    # with a slack so that the exact test in _project_xyz, on the full transform, decides.
    z = P @ T_cam_world[2, :3]
    z += T_cam_world[2, 3]
    cand = np.flatnonzero(z > min_depth_m - 1e-6 * (1.0 + abs(min_depth_m)))
    # (3,3) @ (3,n) is ~2x faster than (n,3) @ (3,3) and leaves X, Y, Z contiguous.
    cam = T_cam_world[:3, :3] @ np.take(P, cand, axis=0).T
    cam += T_cam_world[:3, 3:4]
    u, v, zc, idx = _project_xyz(cam[0], cam[1], cam[2], K, width, height, distortion, min_depth_m)
    return u, v, zc, np.take(cand, idx)


def _zbuffer_sparse(
    u: np.ndarray, v: np.ndarray, z: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Occupied pixels of the z-buffer: sorted linear indices ``row * width + col`` and depths (float32).

    The nearest return per pixel wins. The depth is stored as float32, and rounding to float32
    is monotone, so the minimum of the float32 depths is the float32 of the minimum. Positive
    float32 values order like their bit patterns, so one sort of the int64 key
    ``pixel << 31 | bits(depth)`` orders by pixel, then depth; the first key of each pixel is its
    nearest return. (A lexsort of two arrays is ~4x slower.)
    """
    col = np.floor(u).astype(np.int64)
    row = np.floor(v).astype(np.int64)
    if len(col) and (col.min() < 0 or row.min() < 0 or col.max() >= width or row.max() >= height):
        raise ValueError(f"zbuffer: pixel coordinates outside the {width}x{height} image")
    z32 = np.asarray(z, dtype=np.float32)
    if len(z32) and not z32.min() > 0:
        raise ValueError("zbuffer: depths must be > 0 (0 means no value)")
    return zbuffer_linear(row * width + col, z32)


def zbuffer_linear(lin: np.ndarray, z32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest return per linear pixel index: sorted unique ``lin`` and their float32 depths
    (``z32`` > 0). One sort of the int64 key ``pixel << 31 | bits(depth)`` (see :func:`_zbuffer_sparse`)."""
    key = np.asarray(lin, dtype=np.int64) << 31
    key |= np.asarray(z32, dtype=np.float32).view(np.int32).astype(np.int64)
    key.sort()
    pix = key >> 31
    first = np.empty(len(key), dtype=bool)
    first[:1] = True
    np.not_equal(pix[1:], pix[:-1], out=first[1:])
    key = key[first]
    return key >> 31, (key & 0x7FFFFFFF).astype(np.int32).view(np.float32)


def zbuffer(u: np.ndarray, v: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """Sparse depth image (height, width) float32; the nearest return per pixel wins, 0 = none.

    ``(u, v)`` must lie inside the image and ``z > 0`` (as :func:`project_points` returns them).
    """
    lin, d = _zbuffer_sparse(u, v, z, width, height)
    depth = np.zeros(width * height, dtype=np.float32)
    depth[lin] = d
    return depth.reshape(height, width)


_SCRATCH = threading.local()
_SCRATCH_ELEMENTS = 1 << 18  # per scratch array: 2 MiB of int64 indices, 1 MiB of gathered depths


def _scratch(name: str, n: int, dtype: type) -> np.ndarray:
    """A per-thread reusable 1-D buffer of at least ``n`` elements (contents undefined)."""
    buf = getattr(_SCRATCH, name, None)
    if buf is None or buf.size < n:
        buf = np.empty(max(n, 1 << 12), dtype=dtype)
        setattr(_SCRATCH, name, buf)
    return buf[:n]


def _see_through_drop(
    depth_flat: np.ndarray,
    lin: np.ndarray,
    d: np.ndarray,
    width: int,
    height: int,
    window_px: int,
    rel: float,
    abs_m: float,
) -> np.ndarray:
    """Boolean mask over the occupied pixels ``lin`` (depths ``d``) of those seen through.

    Sparse equivalent of a ``window_px`` x ``window_px`` min filter (cv2.erode, border ignored)
    evaluated at the occupied pixels only: LiDAR fills ~0.3% of a nuScenes image, so gathering
    the window of each occupied pixel is ~20x cheaper than filtering the whole image.
    ``depth_flat`` is the dense z-buffer (0 = none). Windows are centred as cv2's default anchor
    (offsets ``-(k//2) .. k-1-k//2``).
    """
    offsets = np.arange(-(window_px // 2), window_px - window_px // 2)
    rows = lin // width
    cols = lin - rows * width
    h_lo, h_hi = -offsets[0], offsets[-1]
    interior = (rows >= h_lo) & (rows < height - h_hi) & (cols >= h_lo) & (cols < width - h_hi)
    # Zero (no value) must not win the minimum: on the uint32 bit patterns, ``bits - 1`` maps 0 to
    # the largest value and keeps the order of positive floats.
    bits = depth_flat.view(np.uint32)
    nearest_bits = np.empty(len(lin), dtype=np.uint32)
    # Interior pixels: flat offsets, laid out (window^2, N) so the reduction runs over contiguous
    # rows. The (window^2, chunk) temporaries live in per-thread scratch buffers: fresh ~MB arrays
    # come from mmap and cost a page fault per 4 KiB on every call (measured 2-3x slower).
    flat_off = (offsets[:, None] * width + offsets[None, :]).reshape(-1, 1)
    li = np.take(lin, np.flatnonzero(interior))
    near_in = np.empty(len(li), dtype=np.uint32)
    w2 = len(flat_off)
    chunk = max(256, _SCRATCH_ELEMENTS // w2)
    for s in range(0, len(li), chunk):
        part = li[s : s + chunk]
        idx = _scratch("idx", w2 * len(part), np.int64).reshape(w2, len(part))
        np.add(flat_off, part, out=idx)
        g = _scratch("gather", w2 * len(part), np.uint32).reshape(w2, len(part))
        np.take(bits, idx, out=g, mode="clip")  # indices are in range; "clip" avoids a buffered copy
        g -= np.uint32(1)
        np.min(g, axis=0, out=near_in[s : s + len(part)])
    nearest_bits[interior] = near_in
    # Pixels near the image border: clip the window to the image (clipping only repeats pixels
    # that are already inside the window, which does not change a minimum).
    if not interior.all():
        rb, cb = rows[~interior], cols[~interior]
        rr = np.clip(rb[None, :] + offsets[:, None], 0, height - 1)
        cc = np.clip(cb[None, :] + offsets[:, None], 0, width - 1)
        gb = bits[(rr[:, None, :] * width + cc[None, :, :]).reshape(len(offsets) ** 2, -1)]
        gb -= np.uint32(1)
        nearest_bits[~interior] = gb.min(axis=0)
    nearest_bits += np.uint32(1)
    nearest = nearest_bits.view(np.float32)
    margin = np.maximum(np.float32(abs_m), np.float32(rel) * nearest)
    return (d - nearest) > margin


def remove_see_through(depth: np.ndarray, window_px: int = 7, rel: float = 0.1, abs_m: float = 0.5) -> np.ndarray:
    """Drop LiDAR pixels seen through gaps of a nearer surface.

    LiDAR sits above and behind the cameras, so returns from a far surface leak between the
    returns of a near object. A pixel with depth ``d`` is dropped when the nearest depth ``m``
    among valid pixels in the ``window_px x window_px`` window centred on it (clipped to the
    image) satisfies ``d - m > max(abs_m, rel * m)`` (float32 arithmetic). Returns a new float32
    image; 0 = none.
    """
    out = np.array(depth, dtype=np.float32, copy=True)
    if window_px <= 1:
        return out
    height, width = out.shape
    flat = out.reshape(-1)
    lin = np.flatnonzero(flat > 0)
    drop = _see_through_drop(flat, lin, flat[lin], width, height, window_px, rel, abs_m)
    flat[lin[drop]] = 0
    return out


@dataclass(frozen=True)
class SparseDepth:
    """The occupied pixels of a LiDAR depth image.

    ``lin``: sorted int64 flat indices ``row * width + col``; ``depth``: float32 metres (> 0).
    This is what projection, z-buffer and see-through removal produce; alignment and metrics need
    only these pixels (:meth:`gather` reads another image there, in the same row-major order as
    a boolean mask of the dense image would), and :meth:`to_dense` makes the (height, width)
    image (0 = none), which only the PNG encoder needs.
    """

    lin: np.ndarray
    depth: np.ndarray
    width: int
    height: int

    @classmethod
    def from_dense(cls, depth: np.ndarray) -> SparseDepth:
        """The occupied (``> 0``) pixels of a (height, width) depth image, in row-major order."""
        dense = np.asarray(depth)
        if dense.ndim != 2:
            raise ValueError(f"expected an (H, W) depth image, got shape {dense.shape}")
        flat = dense.reshape(-1)
        lin = np.flatnonzero(flat > 0)
        return cls(
            lin=lin,
            depth=np.take(flat, lin).astype(np.float32, copy=False),
            width=dense.shape[1],
            height=dense.shape[0],
        )

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)`` of the image the pixels belong to."""
        return (self.height, self.width)

    def __len__(self) -> int:
        return int(self.lin.size)

    @property
    def rows(self) -> np.ndarray:
        return self.lin // self.width

    @property
    def cols(self) -> np.ndarray:
        return self.lin % self.width

    def gather(self, image: np.ndarray) -> np.ndarray:
        """Values of a (height, width) image at the occupied pixels, in the order of ``lin``."""
        image = np.asarray(image)
        if image.shape[:2] != (self.height, self.width):
            raise ValueError(f"image has shape {image.shape}, expected ({self.height}, {self.width})")
        return np.take(image.reshape(self.width * self.height, *image.shape[2:]), self.lin, axis=0)

    def to_dense(self) -> np.ndarray:
        """A new (height, width) float32 image, 0 = none."""
        flat = np.zeros(self.width * self.height, dtype=np.float32)
        flat[self.lin] = self.depth
        return flat.reshape(self.height, self.width)

    @contextlib.contextmanager
    def dense_scratch(self) -> Iterator[np.ndarray]:
        """The dense image (as :meth:`to_dense`) in a per-thread buffer, valid inside the ``with``
        block only (read it, never keep it): for a consumer that reads the image once, such as
        the PNG encoder. A fresh multi-MB array per image costs page faults and allocator churn
        that, measured at 1600x900, exceed the cost of filling it; the buffer is zeroed again at
        the same pixels on exit. Nested use on one thread falls back to :meth:`to_dense`."""
        busy = getattr(_SCRATCH, "dense_busy", None)
        if busy is None:
            busy = _SCRATCH.dense_busy = set()
        key = (self.width, self.height)
        if key in busy:
            yield self.to_dense()
            return
        flat = _lookup_image(self.width, self.height, "dense")
        busy.add(key)
        try:
            flat[self.lin] = self.depth
            yield flat.reshape(self.height, self.width)
        finally:
            flat[self.lin] = 0
            busy.discard(key)


def _lookup_image(width: int, height: int, purpose: str = "lookup") -> np.ndarray:
    """A per-thread, all-zero flat float32 image of this size, reused across calls.

    See-through removal needs random access to the z-buffer by pixel. A fresh multi-MB array
    costs a page fault per 4 KiB on first touch, which is most of the time of this stage; the
    callers restore the zeros after use, so the buffer is clean between calls. ``purpose``
    keeps users that may overlap (see-through removal, :meth:`SparseDepth.dense_scratch`) apart.
    """
    key = (purpose, width, height)
    bufs = getattr(_SCRATCH, "lookup", None)
    if bufs is None:
        bufs = _SCRATCH.lookup = {}
    buf = bufs.get(key)
    if buf is None:
        if len(bufs) >= 8:  # a few camera sizes per dataset and purpose; never grow without bound
            bufs.clear()
        buf = bufs[key] = np.zeros(width * height, dtype=np.float32)
    return buf


def sparse_depth_from_pixels(
    u: np.ndarray, v: np.ndarray, z: np.ndarray, width: int, height: int, params: ProjectionParams = ProjectionParams()
) -> SparseDepth:
    """Projected LiDAR ``(u, v, z)`` -> occupied pixels: z-buffer (nearest wins), then see-through removal."""
    lin, d = _zbuffer_sparse(u, v, z, width, height)
    if params.see_through_window_px > 1 and len(lin):
        flat = _lookup_image(width, height)
        flat[lin] = d
        try:
            drop = _see_through_drop(
                flat,
                lin,
                d,
                width,
                height,
                params.see_through_window_px,
                params.see_through_rel,
                params.see_through_abs_m,
            )
        finally:
            flat[lin] = 0
        keep = ~drop
        lin, d = lin[keep], d[keep]
    return SparseDepth(lin=lin, depth=d, width=width, height=height)


def _project_world_points_elementwise(
    points_world: np.ndarray,
    T_cam_world: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None,
    min_depth_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`project_world_points` with the transform written out per coordinate.

    ``Z = ((R20 x + R21 y) + R22 z) + t2`` and so on, the exact operation order of the compiled
    kernel: a BLAS matmul may use FMA and other summation orders, which moves points by ~1e-13 px
    and so, rarely, across a pixel border. Slower than the BLAS path; used by the reference.
    """
    P = np.asarray(points_world, dtype=np.float64)
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    T = T_cam_world
    Z = T[2, 0] * x
    Z += T[2, 1] * y
    Z += T[2, 2] * z
    Z += T[2, 3]
    cand = np.flatnonzero(Z > min_depth_m)
    xc, yc, zc = np.take(x, cand), np.take(y, cand), np.take(z, cand)
    X = T[0, 0] * xc
    X += T[0, 1] * yc
    X += T[0, 2] * zc
    X += T[0, 3]
    Y = T[1, 0] * xc
    Y += T[1, 1] * yc
    Y += T[1, 2] * zc
    Y += T[1, 3]
    u, v, zk, idx = _project_xyz(X, Y, np.take(Z, cand), K, width, height, distortion, min_depth_m)
    return u, v, zk, np.take(cand, idx)


def lidar_depth_sparse_numpy(
    points_world: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None = None,
    params: ProjectionParams = ProjectionParams(),
) -> SparseDepth:
    """Numpy reference of :func:`lidar_depth_sparse` (same pixels and float32 depths, ~5x slower).

    Projection (elementwise, in the kernel's operation order), :func:`sparse_depth_from_pixels`.
    """
    u, v, z, _ = _project_world_points_elementwise(
        points_world, inv_T(T_world_cam), K, width, height, distortion, params.min_depth_m
    )
    return sparse_depth_from_pixels(u, v, z, width, height, params)


@functools.lru_cache(maxsize=64)
def _max_valid_radius_cached(K_bytes: bytes, width: int, height: int, dist_bytes: bytes) -> float:
    """:func:`_max_valid_radius` memoised per camera model (it runs cv2's iterative undistortion)."""
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    return _max_valid_radius(K, width, height, np.frombuffer(dist_bytes, dtype=np.float64))


_NO_KERNEL_WARNED = False


def _sparse_kernel():
    """The compiled kernel, or None (with one warning) when numba is not installed."""
    global _NO_KERNEL_WARNED
    try:
        from labelgen._kernels import sparse_depth_kernel
    except ImportError as exc:  # numba missing or broken: keep working on the numpy path, loudly
        if not _NO_KERNEL_WARNED:
            _NO_KERNEL_WARNED = True
            warnings.warn(
                f"labelgen: numba kernel unavailable ({exc}); LiDAR projection uses the ~5x slower numpy "
                "path. Fix: pip install 'numba>=0.60'",
                RuntimeWarning,
                stacklevel=3,
            )
        return None
    return sparse_depth_kernel


def lidar_depth_sparse(
    points_world: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None = None,
    params: ProjectionParams = ProjectionParams(),
) -> SparseDepth:
    """World-frame LiDAR -> occupied pixels of one camera (projection, z-buffer, see-through).

    Same pixels and depths as :func:`lidar_depth_image`, without materialising the dense image.
    Runs the compiled kernel of :mod:`labelgen._kernels` (identical output to
    :func:`lidar_depth_sparse_numpy`); thread-safe and releases the GIL.
    """
    kernel = _sparse_kernel()
    if kernel is None:
        return lidar_depth_sparse_numpy(points_world, K, T_world_cam, width, height, distortion, params)
    K = np.asarray(K, dtype=np.float64)
    has_dist = distortion is not None and bool(np.any(np.asarray(distortion)))
    max_radius = np.inf
    if has_dist:
        d5 = np.zeros(5)
        flat = np.asarray(distortion, dtype=np.float64).ravel()[:5]
        d5[: len(flat)] = flat
        max_radius = _max_valid_radius_cached(np.ascontiguousarray(K).tobytes(), int(width), int(height), d5.tobytes())
    lin, depth, n_nonpositive = kernel(
        points_world,
        inv_T(T_world_cam),
        K,
        width,
        height,
        distortion if has_dist else None,
        max_radius,
        params.min_depth_m,
        params.see_through_window_px,
        params.see_through_rel,
        params.see_through_abs_m,
    )
    if n_nonpositive:
        raise ValueError(
            f"zbuffer: depths must be > 0 (0 means no value): {n_nonpositive} points have a camera depth that "
            f"rounds to 0 in float32; use min_depth_m > 0 (got {params.min_depth_m})"
        )
    return SparseDepth(lin=lin, depth=depth, width=width, height=height)


def lidar_depth_image(
    points_world: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    width: int,
    height: int,
    distortion: np.ndarray | None = None,
    params: ProjectionParams = ProjectionParams(),
) -> np.ndarray:
    """World-frame LiDAR -> sparse depth image (height, width) float32 of one camera, 0 = none.

    Projection, z-buffer (nearest return per pixel) and see-through removal; the dense form of
    :func:`lidar_depth_sparse`.
    """
    return lidar_depth_sparse(points_world, K, T_world_cam, width, height, distortion, params).to_dense()


def pixel_rays(K: np.ndarray, width: int, height: int, distortion: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame rays (height, width, 3) with z = 1 through every pixel centre."""
    cols = np.arange(width, dtype=np.float64) + 0.5
    rows = np.arange(height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(cols, rows)
    y = (vv - K[1, 2]) / K[1, 1]
    x = (uu - K[0, 2] - K[0, 1] * y) / K[0, 0]
    x, y = undistort_normalized(x, y, distortion)
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def unproject_depth(depth: np.ndarray, K: np.ndarray, distortion: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (H, W, 3) float64 of a z-depth image; pixels with depth 0 give 0."""
    height, width = depth.shape
    return pixel_rays(K, width, height, distortion) * depth[..., None].astype(np.float64)
