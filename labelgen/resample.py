"""Labels at the resolution trainers use: the stored size, its intrinsics, and the two resamplers.

Public: :func:`label_size`, :func:`scale_K`, :func:`target_index`, :func:`resample_depth`,
:func:`resample_sparse`, :func:`aligned_depth`.

``[output] label_long_side = N`` stores ``depth`` and ``lidar_depth`` with the image's long side at
``N`` pixels (0, the default, or ``N`` at or above the long side: the image's own size). Alignment,
metrics and verdicts are computed at full resolution before anything is resampled, so they do not
depend on ``N``; only what is stored is. Every row records the stored size and intrinsics
(``label_width``, ``label_height``, ``K_label``).

Size (:func:`label_size`): landscape ``W' = N, H' = round(H N / W)``, portrait ``H' = N,
W' = round(W N / H)`` (round half up, at least 1). nuScenes 1600x900 at N = 518: 518x291.

Intrinsics (:func:`scale_K`): with the pixel convention of :mod:`labelgen.geometry` (pixel ``j``
covers ``[j, j+1)``, centre ``j + 0.5``), resizing maps a continuous coordinate ``u`` to ``u sx`` with
``sx = W'/W`` and ``v`` to ``v sy`` with ``sy = H'/H`` -- two factors, since ``H'`` is rounded
(``900 * 518 / 1600 = 291.375``). So ``K_label = diag(sx, sy, 1) K``: ``fx sx``, ``skew sx``,
``cx sx``, ``fy sy``, ``cy sy``, no half-pixel term. Distortion coefficients act on normalised
coordinates and are unchanged. ``project(K_label, X) = diag(sx, sy) project(K, X)`` for every point.

Which source pixels belong to a target pixel (:func:`target_index`): source pixel ``j`` belongs to
target pixel ``floor((j + 0.5) sx)``, the one containing its centre (integer arithmetic:
``((2 j + 1) W') // (2 W)``). Every source pixel belongs to exactly one target pixel; its footprint
is a block of ``1/sx x 1/sy`` source pixels (3 or 4 per axis at 1600 -> 518).

Dense depth (:func:`resample_depth`), the rule:

1. a target pixel is valid when at least half of the source pixels of its footprint are valid
   (``depth > 0``), so the mask boundary stays where it was, within one target pixel;
2. its depth is the depth of the valid source pixel of its footprint whose centre is nearest the
   target pixel's centre (ties: the first in row-major order).

So a stored value is always one of the full-resolution label's own values: never a blend with 0
(the "no depth" of sky / void), and never a blend of two depths either (a mean across a depth edge
would put a "flying pixel" between the foreground and the background). Tolerance: a stored pixel's
point (unprojected at its centre with ``K_label``) has the same depth as the full-resolution pixel
it came from and lies within ``(0.5 / sx, 0.5 / sy)`` source pixels of that pixel's ray, i.e.
within ``z * 0.5 / (sx fx)`` sideways and ``z * 0.5 / (sy fy)`` up or down (``tests/test_label_resolution.py``).

Sparse LiDAR (:func:`resample_sparse`): every LiDAR pixel is re-projected through its centre with
``K_label`` -- by the identity above, ``(u', v') = ((col + 0.5) sx, (row + 0.5) sy)``, computed
exactly in integers -- and z-buffered at the small size: where several land in one target pixel the
nearest return wins, as in the full-resolution projection. No LiDAR return is blended; see-through
removal has already run at full resolution.
"""

from __future__ import annotations

import numba
import numpy as np

from labelgen.geometry import SparseDepth, zbuffer_linear

__all__ = ["label_size", "scale_K", "target_index", "resample_depth", "resample_sparse", "aligned_depth"]


def label_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    """``(width', height')`` of the stored labels of a ``width x height`` image (see the module docstring)."""
    width, height, n = int(width), int(height), int(long_side)
    if n <= 0 or n >= max(width, height) or width < 1 or height < 1:
        return width, height
    if width >= height:
        return n, max(1, (2 * height * n + width) // (2 * width))
    return max(1, (2 * width * n + height) // (2 * height)), n


def scale_K(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """(3, 3) float64 ``diag(W'/W, H'/H, 1) @ K``: the intrinsics of the resized image (``K`` itself
    for an unchanged or an empty size, e.g. an error row's placeholder geometry)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if (new_width, new_height) == (width, height) or width <= 0 or height <= 0:
        return K.copy()
    return np.diag([new_width / width, new_height / height, 1.0]) @ K


def target_index(n_src: int, n_dst: int) -> np.ndarray:
    """For each source index ``0..n_src-1`` the target index containing its centre:
    ``floor((i + 0.5) n_dst / n_src)`` (int64, exact)."""
    i = np.arange(n_src, dtype=np.int64)
    return ((2 * i + 1) * n_dst) // (2 * n_src)


@numba.njit(cache=True, nogil=True)
def _resample_kernel(depth, col_dst, row_dst, dx2, dy2, n_cols, out):  # pragma: no cover - compiled
    height, width = depth.shape
    out_h, out_w = out.shape
    n_valid = np.zeros(out_w, np.int64)
    best = np.empty(out_w, np.float64)
    value = np.zeros(out_w, np.float32)
    r = 0
    for i2 in range(out_h):
        n_valid[:] = 0
        best[:] = np.inf
        value[:] = 0.0
        r0 = r
        while r < height and row_dst[r] == i2:
            ey = dy2[r]
            row = depth[r]
            for j in range(width):
                d = row[j]
                if d > 0.0:  # NaN is not valid
                    j2 = col_dst[j]
                    n_valid[j2] += 1
                    e = dx2[j] + ey
                    if e < best[j2]:
                        best[j2] = e
                        value[j2] = d
            r += 1
        n_rows = r - r0
        for j2 in range(out_w):
            # valid when at least half of the footprint (n_rows x n_cols source pixels) is
            out[i2, j2] = value[j2] if 2 * n_valid[j2] >= n_rows * n_cols[j2] else 0.0


def _centre_offsets2(n_src: int, n_dst: int, dst: np.ndarray) -> np.ndarray:
    """Squared distance (in source pixels) of each source pixel centre to its target pixel's centre."""
    centre = (dst.astype(np.float64) + 0.5) * (n_src / n_dst)
    return (np.arange(n_src, dtype=np.float64) + 0.5 - centre) ** 2


def resample_depth(depth: np.ndarray, new_width: int, new_height: int) -> np.ndarray:
    """Dense depth (H, W) (``> 0`` valid; 0 / NaN none) at ``new_width x new_height`` by the rule of the
    module docstring (majority-valid footprint, nearest valid source pixel). float32; the input itself
    when the size is unchanged. For reductions only (``new_width <= W``, ``new_height <= H``)."""
    d = np.asarray(depth)
    height, width = d.shape
    if (new_width, new_height) == (width, height):
        return d
    if not (1 <= new_width <= width and 1 <= new_height <= height):
        raise ValueError(f"resample_depth reduces only: {width}x{height} -> {new_width}x{new_height}")
    d = np.ascontiguousarray(d, dtype=np.float32)
    col_dst = target_index(width, new_width)
    row_dst = target_index(height, new_height)
    out = np.empty((new_height, new_width), np.float32)
    _resample_kernel(
        d,
        col_dst,
        row_dst,
        _centre_offsets2(width, new_width, col_dst),
        _centre_offsets2(height, new_height, row_dst),
        np.bincount(col_dst, minlength=new_width).astype(np.int64),
        out,
    )
    return out


def resample_sparse(lidar: SparseDepth, new_width: int, new_height: int) -> SparseDepth:
    """LiDAR pixels at ``new_width x new_height``: each re-projected through its centre with the
    scaled intrinsics, nearest return per target pixel (see the module docstring). The input itself
    when the size is unchanged."""
    width, height = int(lidar.width), int(lidar.height)
    if (new_width, new_height) == (width, height):
        return lidar
    lin = np.asarray(lidar.lin, dtype=np.int64)
    rows = lin // width
    cols = lin - rows * width
    r2 = ((2 * rows + 1) * new_height) // (2 * height)
    c2 = ((2 * cols + 1) * new_width) // (2 * width)
    lin2, depth = zbuffer_linear(r2 * new_width + c2, lidar.depth)  # nearest return per target pixel
    return SparseDepth(
        lin=lin2,
        depth=depth,
        width=int(new_width),
        height=int(new_height),
    )


@numba.njit(cache=True, nogil=True)
def _aligned_kernel(depth, mask, scale, shift, out):  # pragma: no cover - compiled
    flat_d = depth.reshape(-1)
    flat_m = mask.reshape(-1)
    flat_o = out.reshape(-1)
    for i in range(flat_d.size):
        v = np.float32(0.0)
        if flat_m[i]:
            v = flat_d[i] * scale + shift  # float32 ops, each rounded (no FMA without fastmath)
            if v <= 0.0:
                v = np.float32(0.0)
        flat_o[i] = v


def aligned_depth(depth: np.ndarray, mask: np.ndarray, scale: float, shift: float) -> np.ndarray:
    """The aligned label at full resolution: ``scale * depth + shift`` (float32 arithmetic) where
    ``mask``, 0 elsewhere and where it is ``<= 0``. Bitwise the same as
    ``np.where(mask, scale * depth + shift, 0).astype(np.float32)`` followed by ``a[a <= 0] = 0``
    (NaN stays NaN), in one pass instead of five (~1 ms instead of ~4 at 1600x900)."""
    d = np.ascontiguousarray(depth, dtype=np.float32)
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    if d.shape != m.shape:
        raise ValueError(f"depth {d.shape} and mask {m.shape} differ")
    out = np.empty(d.shape, np.float32)
    _aligned_kernel(d, m, np.float32(scale), np.float32(shift), out)
    return out
