"""Per-image label-quality metrics, computed on the LiDAR pixels after projection and z-buffering.

Public: :data:`REFERENCE_WIDTH`, :data:`EXPOSURE_LOW`, :data:`EXPOSURE_HIGH`, :data:`METRIC_NAMES`,
:func:`overlap`, :func:`depth_errors`, :func:`uv_spread`, :func:`exposure`, :func:`sharpness`,
:func:`grey`, :func:`compute_metrics`.

Definitions (the "LiDAR pixels" are the pixels with ``lidar_depth > 0``; one per pixel after the
z-buffer, so counts are pixels, not raw returns):

* ``overlap`` -- 100 * (LiDAR pixels where the model mask is valid) / (LiDAR pixels), in percent as
  DVGT reports it ("valid point overlap"); ``None`` when there is no LiDAR pixel.
* ``abs_rel`` -- mean of ``|a - l| / l`` and ``delta1`` -- share (0..1) of ``max(a/l, l/a) < 1.25``,
  both over the LiDAR pixels where the aligned depth ``a`` is valid (``a > 0``); ``None`` when the
  alignment is degenerate or no such pixel exists.
* ``lidar_points`` -- number of LiDAR pixels.
* ``uv_spread`` -- mean of ``std(u)`` and ``std(v)`` of the LiDAR pixel centres ``(j + 0.5, i + 0.5)``
  (population std), multiplied by ``REFERENCE_WIDTH / W`` so the same threshold works at every
  resolution (DVGT measures at 512 px width); ``None`` when there is no LiDAR pixel.
* ``scale``, ``shift`` -- from the alignment (not recomputed here).
* ``exposure`` -- share (0..1) of image pixels whose grey value (OpenCV BT.601 RGB->grey, uint8)
  is ``<= EXPOSURE_LOW`` (5, crushed black) or ``>= EXPOSURE_HIGH`` (250, blown out).
* ``sharpness`` -- variance of the 3x3 Laplacian (``cv2.Laplacian``, ksize=1, float64) of the grey
  image resized to ``REFERENCE_WIDTH`` px width (area interpolation; aspect kept), in grey-level^2.
  Measuring at a fixed width makes the value independent of the sensor resolution; a blurred image
  has a much smaller value than a sharp one of the same content.

All functions are vectorised over pixels.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from labelgen.geometry import SparseDepth
from labelgen.manifests.schema import METRIC_NAMES  # the metric columns, in schema order (one list)

__all__ = [
    "REFERENCE_WIDTH",
    "EXPOSURE_LOW",
    "EXPOSURE_HIGH",
    "METRIC_NAMES",
    "overlap",
    "depth_errors",
    "uv_spread",
    "exposure",
    "sharpness",
    "grey",
    "compute_metrics",
]

REFERENCE_WIDTH = 512
EXPOSURE_LOW = 5
EXPOSURE_HIGH = 250


def overlap(mask: np.ndarray, lidar_depth: np.ndarray | SparseDepth) -> float | None:
    """Percent of LiDAR pixels where the model mask is valid; ``None`` without LiDAR pixels.

    ``lidar_depth``: the occupied pixels (:class:`~labelgen.geometry.SparseDepth`, what the pipeline
    passes: a gather at those pixels) or the dense (H, W) image (a scan of every pixel); both give
    the same value."""
    if isinstance(lidar_depth, SparseDepth):
        n = len(lidar_depth)
        if n == 0:
            return None
        return 100.0 * int(np.count_nonzero(lidar_depth.gather(np.asarray(mask, dtype=bool)))) / n
    lid = lidar_depth > 0
    n = int(np.count_nonzero(lid))
    if n == 0:
        return None
    return 100.0 * int(np.count_nonzero(lid & np.asarray(mask, dtype=bool))) / n


def depth_errors(
    aligned: np.ndarray | None, lidar_depth: np.ndarray | SparseDepth
) -> tuple[float | None, float | None]:
    """``(abs_rel, delta1)`` of the aligned depth against LiDAR on pixels where both are > 0
    (``lidar_depth`` sparse or dense, as for :func:`overlap`; the pixels are taken in row-major
    order either way, so the sums and the values are the same)."""
    if aligned is None:
        return None, None
    if isinstance(lidar_depth, SparseDepth):
        a_px = lidar_depth.gather(aligned)
        l_px = lidar_depth.depth
        sel = (l_px > 0) & (a_px > 0) & np.isfinite(a_px)
        if not np.any(sel):
            return None, None
        a = a_px[sel].astype(np.float64)
        lid = l_px[sel].astype(np.float64)
    else:
        sel = (lidar_depth > 0) & (aligned > 0) & np.isfinite(aligned)
        if not np.any(sel):
            return None, None
        a = aligned[sel].astype(np.float64)
        lid = lidar_depth[sel].astype(np.float64)
    abs_rel = float(np.mean(np.abs(a - lid) / lid))
    delta1 = float(np.mean(np.maximum(a / lid, lid / a) < 1.25))
    return abs_rel, delta1


def uv_spread(lidar_depth: np.ndarray | SparseDepth, reference_width: int = REFERENCE_WIDTH) -> float | None:
    """Mean of std(u), std(v) of the LiDAR pixel centres, scaled to ``reference_width`` (sparse or
    dense ``lidar_depth``, as for :func:`overlap`)."""
    if isinstance(lidar_depth, SparseDepth):
        i = lidar_depth.lin // lidar_depth.width  # row-major, as np.nonzero of the dense image
        j = lidar_depth.lin - i * lidar_depth.width
        width = lidar_depth.width
    else:
        i, j = np.nonzero(lidar_depth > 0)
        width = lidar_depth.shape[1]
    if i.size == 0:
        return None
    # Pixel (i, j) covers [j, j+1) x [i, i+1); its centre is (j + 0.5, i + 0.5). The offset does
    # not change a standard deviation but states which coordinates are meant.
    su = float(np.std(j + 0.5))
    sv = float(np.std(i + 0.5))
    return 0.5 * (su + sv) * reference_width / width


def grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or an (H, W) grey image) -> (H, W) uint8 grey (BT.601 weights)."""
    image = np.asarray(image)
    if image.ndim == 2:
        return image.astype(np.uint8, copy=False)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
    return cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


def exposure(image: np.ndarray) -> float:
    """Share (0..1) of pixels whose grey value is <= EXPOSURE_LOW or >= EXPOSURE_HIGH."""
    g = grey(image)
    # A 256-bin histogram is one pass and avoids two boolean images of the full frame.
    hist = np.bincount(g.ravel(), minlength=256)
    clipped = int(hist[: EXPOSURE_LOW + 1].sum() + hist[EXPOSURE_HIGH:].sum())
    return clipped / g.size


def sharpness(image: np.ndarray, reference_width: int = REFERENCE_WIDTH) -> float:
    """Variance of the Laplacian of the grey image resized to ``reference_width`` px width."""
    g = grey(image)
    h, w = g.shape
    if w != reference_width:
        new_h = max(1, int(round(h * reference_width / w)))
        interp = cv2.INTER_AREA if w > reference_width else cv2.INTER_LINEAR
        g = cv2.resize(g, (reference_width, new_h), interpolation=interp)
    lap = cv2.Laplacian(g.astype(np.float64), cv2.CV_64F)
    return float(lap.var())


def compute_metrics(
    image: np.ndarray, lidar: SparseDepth | np.ndarray, mask: np.ndarray, aligned: np.ndarray | None
) -> dict[str, Any]:
    """All metric columns of one image (see the module docstring); ``None`` where undefined.

    ``lidar``: the LiDAR pixels as :class:`~labelgen.geometry.SparseDepth` (the pipeline's form:
    the four LiDAR metrics then read only those pixels) or the dense (H, W) depth image (scanned;
    the same values)."""
    if not isinstance(lidar, SparseDepth):
        lidar = np.asarray(lidar)
    abs_rel, delta1 = depth_errors(aligned, lidar)
    return {
        "overlap": overlap(mask, lidar),
        "abs_rel": abs_rel,
        "delta1": delta1,
        "lidar_points": len(lidar) if isinstance(lidar, SparseDepth) else int(np.count_nonzero(lidar > 0)),
        "uv_spread": uv_spread(lidar),
        "exposure": exposure(image),
        "sharpness": sharpness(image),
    }
