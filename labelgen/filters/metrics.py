"""Per-image label-quality metrics, computed on the LiDAR pixels after projection and z-buffering.

Public: :data:`REFERENCE_WIDTH`, :data:`EXPOSURE_LOW`, :data:`EXPOSURE_HIGH`, :data:`METRIC_NAMES`,
:data:`SPLITS`, :data:`SPLIT_SEED`, :data:`SPREAD_DEGENERATE`, :data:`FIT_METRICS`, :data:`FAR_FACTOR`,
:func:`overlap`,
:func:`depth_errors`, :func:`uv_spread`, :func:`exposure`, :func:`sharpness`, :func:`grey`,
:func:`split_halves`, :func:`fit_metrics`, :func:`stored_fit_metrics`, :func:`fit_pixels`,
:func:`compute_metrics`.

Definitions (the "LiDAR pixels" are the pixels with ``lidar_depth > 0``; one per pixel after the
z-buffer, so counts are pixels, not raw returns):

* ``overlap`` -- 100 * (LiDAR pixels where the model mask is valid) / (LiDAR pixels), in percent as
  DVGT reports it ("valid point overlap"); ``None`` when there is no LiDAR pixel, or when the model
  outputs no mask (``mask_source = "none"``: a mask derived from positive depth says nothing about
  sky or void, so the overlap rule cannot measure).
* ``abs_rel`` -- mean of ``|a - l| / l`` and ``delta1`` -- share (0..1) of ``max(a/l, l/a) < 1.25``,
  both over the LiDAR pixels where the aligned depth ``a`` is valid (``a > 0``); ``None`` when the
  alignment is degenerate or no such pixel exists.
* ``lidar_points`` -- number of LiDAR pixels.
* ``uv_spread`` -- mean of ``std(u)`` and ``std(v)`` of the LiDAR pixel centres ``(j + 0.5, i + 0.5)``
  (population std), multiplied by ``REFERENCE_WIDTH / W`` so the same threshold works at every
  resolution (DVGT measures at 512 px width); ``None`` when there is no LiDAR pixel.
* ``scale``, ``shift`` -- from the alignment (not recomputed here).

Unit-free checks of the fit, measured on the image's own *fit pixels* (LiDAR pixels where the model
mask is valid and the model depth finite: what the alignment used; ``d`` model depth, ``l`` LiDAR
depth there), all ``None`` for a degenerate alignment or fewer than 4 fit pixels. They do not change
when the model's output is multiplied by a constant (a disparity export inverted by labelgen, other
units), because they compare the fit with itself or with LiDAR, never with a fixed scale:

* ``scale_spread`` -- the fit repeated on ``SPLITS`` (8) seeded random halves of the fit pixels
  (:func:`split_halves`: half ``k`` is the first ``N // 2`` of ``default_rng(SPLIT_SEED + k).permutation(N)``),
  ``std(scales) / median(scales)`` (population std). ``SPREAD_DEGENERATE`` (1.0) when a half's fit is
  degenerate (the image does not determine its scale from half its LiDAR).
* ``shift_rel`` -- ``shift / median(l)``: the shift is in metres of the aligned output, so it does
  not depend on the model's units; relative to the scene's depths it is comparable across scenes.
* ``structure_ratio`` -- ``IQR(s d + t) / IQR(l)`` (numpy linear percentiles 25, 75): about 1 for
  a fit that follows the LiDAR, far below 1 when the fit collapsed to a flat plane; ``None`` when
  ``IQR(l) = 0``.
* ``far_share`` -- share of the fit pixels whose aligned depth ``s d + t`` is at least ``FAR_FACTOR``
  (10) times the LiDAR depth: far-depth model outliers (a region the model puts at 100+ m where the
  LiDAR sees a few metres). Plain ROE collapses on them; an alignment that resists them still leaves
  them in the label.
* ``abs_rel_holdout``, ``delta1_holdout`` -- honest accuracy: each half's fit scored on the other
  half (``abs_rel`` / ``delta1`` over its pixels with ``s d + t > 0``), mean over the halves whose fit
  is not degenerate. The in-sample ``abs_rel`` / ``delta1`` score the fit on the pixels it was fit
  on, so an over-fitted or outlier-driven fit looks better there than it is.
* ``exposure`` -- share (0..1) of image pixels whose grey value (OpenCV BT.601 RGB->grey, uint8)
  is ``<= EXPOSURE_LOW`` (5, crushed black) or ``>= EXPOSURE_HIGH`` (250, blown out).
* ``sharpness`` -- variance of the 3x3 Laplacian (``cv2.Laplacian``, ksize=1, float64) of the grey
  image resized to ``REFERENCE_WIDTH`` px width (area interpolation, OpenCV's ``INTER_AREA``, the same
  pixels computed by :func:`labelgen._kernels.resize_area_u8` in about half the time; aspect kept),
  in grey-level^2.
  Measuring at a fixed width makes the value independent of the sensor resolution; a blurred image
  has a much smaller value than a sharp one of the same content.

All functions are vectorised over pixels.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from labelgen import _kernels
from labelgen.align import AlignResult, median, quartiles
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
    "SPLITS",
    "SPLIT_SEED",
    "SPREAD_DEGENERATE",
    "FIT_METRICS",
    "FAR_FACTOR",
    "split_halves",
    "fit_metrics",
    "stored_fit_metrics",
    "fit_pixels",
    "compute_metrics",
]

REFERENCE_WIDTH = 512
EXPOSURE_LOW = 5
EXPOSURE_HIGH = 250
SPLITS = 8
SPLIT_SEED = 0
SPREAD_DEGENERATE = 1.0
# The metrics fit_metrics computes (None where undefined).
FIT_METRICS = ("scale_spread", "shift_rel", "structure_ratio", "far_share", "abs_rel_holdout", "delta1_holdout")
# far_share counts the fit pixels whose aligned depth is at least this many times the LiDAR's.
FAR_FACTOR = 10.0
_MIN_FIT_PIXELS = 4

FitFn = Callable[[np.ndarray, np.ndarray], Any]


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
    # Two SIMD compares + counts: 0.26 ms at 1600x900, against 3.3 ms for np.bincount (which widens
    # every pixel to intp first); the same integer counts.
    clipped = np.count_nonzero(g <= EXPOSURE_LOW) + np.count_nonzero(g >= EXPOSURE_HIGH)
    return int(clipped) / g.size


def sharpness(image: np.ndarray, reference_width: int = REFERENCE_WIDTH) -> float:
    """Variance of the Laplacian of the grey image resized to ``reference_width`` px width."""
    g = grey(image)
    h, w = g.shape
    if w != reference_width:
        new_h = max(1, int(round(h * reference_width / w)))
        if w > reference_width:  # bitwise cv2.INTER_AREA, ~2x faster (labelgen._kernels)
            g = _kernels.resize_area_u8(g, reference_width, new_h)
        else:
            g = cv2.resize(g, (reference_width, new_h), interpolation=cv2.INTER_LINEAR)
    lap = cv2.Laplacian(g.astype(np.float64), cv2.CV_64F)
    return float(lap.var())


def split_halves(n: int, splits: int = SPLITS) -> list[np.ndarray]:
    """The ``splits`` seeded random halves of ``n`` points (indices; half ``k`` is the first ``n // 2``
    of ``default_rng(SPLIT_SEED + k).permutation(n)``): a function of ``n`` only."""
    return [np.random.default_rng(SPLIT_SEED + k).permutation(n)[: n // 2] for k in range(splits)]


def _errors(a: np.ndarray, lid: np.ndarray) -> tuple[float | None, float | None]:
    sel = (a > 0) & np.isfinite(a)
    if not np.any(sel):
        return None, None
    a, lid = a[sel], lid[sel]
    return float(np.mean(np.abs(a - lid) / lid)), float(np.mean(np.maximum(a / lid, lid / a) < 1.25))


def _takes_start(fit: FitFn) -> bool:
    """Whether ``fit`` accepts ``start=`` (:func:`labelgen.align.fit` and its ``fitter`` partials,
    :func:`~labelgen.align.roe`, :func:`~labelgen.align.roe_robust`; any other callable is called as
    ``fit(d, l)``)."""
    try:
        params = inspect.signature(fit).parameters
    except (TypeError, ValueError):
        return False
    p = params.get("start")
    return p is not None and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)


def fit_metrics(
    model_depth: np.ndarray, lidar_depth: np.ndarray, alignment: Any, fit: FitFn, splits: int = SPLITS
) -> dict[str, float | None]:
    """The unit-free fit checks of one image (:data:`FIT_METRICS`, see the module docstring).

    ``model_depth``, ``lidar_depth``: 1-D, at the fit pixels in row-major order (what the alignment
    used); ``alignment``: its :class:`~labelgen.align.AlignResult` on all of them; ``fit(d, l)``: the
    same alignment method, called on each half."""
    out: dict[str, float | None] = dict.fromkeys(FIT_METRICS)
    d = np.ascontiguousarray(model_depth, dtype=np.float64)
    lid = np.ascontiguousarray(lidar_depth, dtype=np.float64)
    n = d.size
    if alignment is None or alignment.degenerate or n < _MIN_FIT_PIXELS:
        return out
    s, t = float(alignment.scale), float(alignment.shift)
    out["shift_rel"] = t / median(lid)  # median / quartiles: np.median / np.percentile, bitwise and faster
    a_fit = s * d + t
    q_l = quartiles(lid)
    if q_l[1] > q_l[0]:
        q_a = quartiles(a_fit)
        out["structure_ratio"] = float((q_a[1] - q_a[0]) / (q_l[1] - q_l[0]))
    out["far_share"] = float(np.count_nonzero(a_fit >= FAR_FACTOR * lid)) / n
    scales, abs_rels, delta1s, degenerate = [], [], [], False
    # the whole image's scale as a warm start of each half's fit (labelgen.align.fit's ``start``: the
    # same optimum in about half the steps), for fits that take one
    warm = {"start": s} if _takes_start(fit) else {}
    for half in split_halves(n, splits):
        res = fit(d[half], lid[half], **warm)
        if res.degenerate:
            degenerate = True
            continue
        scales.append(float(res.scale))
        # _errors of the other half, compiled (the same values; labelgen._kernels.holdout_errors)
        a_rel, d1, count = _kernels.holdout_errors(d, lid, half, float(res.scale), float(res.shift))
        if count:
            abs_rels.append(float(a_rel))
            delta1s.append(float(d1))
    if degenerate or not scales:
        out["scale_spread"] = SPREAD_DEGENERATE
    else:
        out["scale_spread"] = float(np.std(scales) / np.median(scales))
    if abs_rels:
        out["abs_rel_holdout"] = float(np.mean(abs_rels))
        out["delta1_holdout"] = float(np.mean(delta1s))
    return out


def stored_fit_metrics(
    aligned: np.ndarray, lidar_depth: np.ndarray, shift: float, fit: FitFn
) -> dict[str, float | None]:
    """:data:`FIT_METRICS` recomputed from a stored label, without the model (``labelgen upgrade``).

    ``aligned``: the decoded dense label (``scale * model + shift`` at the mask pixels, 0 elsewhere);
    ``lidar_depth``: the decoded LiDAR image; ``shift``: the stored alignment shift; ``fit``: the build's
    alignment method. The label is an affine map of the model depth, and every method fits lines, so
    fitting the label instead of the model depth gives the same lines (the halves' scales all divided
    by the build's scale: ``scale_spread`` is unchanged; the held-out scores, ``structure_ratio`` the
    same). Approximate: both images are quantised (PNG-16: 1/256 m), and the fit pixels are taken as
    the LiDAR pixels with a label > 0 (a mask pixel whose aligned depth was <= 0 is not stored).
    """
    a = np.asarray(aligned, dtype=np.float64)
    lid = np.asarray(lidar_depth, dtype=np.float64)
    sel = (lid > 0) & (a > 0)
    a, lid = a[sel], lid[sel]
    identity = AlignResult(scale=1.0, shift=0.0, points=int(a.size), residual=0.0)
    out = fit_metrics(a, lid, identity, fit)
    if out["shift_rel"] is not None:
        out["shift_rel"] = float(shift) / median(lid)
    return out


def fit_pixels(
    model_depth: np.ndarray, mask: np.ndarray, lidar: SparseDepth | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(d, l)`` at the fit pixels: the LiDAR pixels where ``mask`` is valid and the model depth finite,
    in row-major order (the selection :func:`labelgen.pipeline.align_depth` fits on)."""
    if not isinstance(lidar, SparseDepth):
        lidar = SparseDepth.from_dense(np.asarray(lidar))
    d_px = lidar.gather(model_depth)
    keep = lidar.gather(np.asarray(mask, dtype=bool)) & np.isfinite(d_px)
    return d_px[keep], lidar.depth[keep]


def compute_metrics(
    image: np.ndarray,
    lidar: SparseDepth | np.ndarray,
    mask: np.ndarray,
    aligned: np.ndarray | None,
    *,
    model_depth: np.ndarray | None = None,
    alignment: Any = None,
    fit: FitFn | None = None,
    mask_source: str = "model",
) -> dict[str, Any]:
    """All metric columns of one image (see the module docstring); ``None`` where undefined.

    ``lidar``: the LiDAR pixels as :class:`~labelgen.geometry.SparseDepth` (the pipeline's form:
    the four LiDAR metrics then read only those pixels) or the dense (H, W) depth image (scanned;
    the same values). The fit checks (:data:`FIT_METRICS`) need ``model_depth`` (the model's (H, W)
    depth), ``alignment`` (its result) and ``fit`` (the method, for the halves); without them they are
    left out of the result (``None`` in a record). ``mask_source = "none"`` (the model has no mask output) makes ``overlap`` ``None``."""
    if not isinstance(lidar, SparseDepth):
        lidar = np.asarray(lidar)
    abs_rel, delta1 = depth_errors(aligned, lidar)
    g = grey(image)  # once for both image metrics (each takes a grey image as is)
    out = {
        "overlap": None if mask_source == "none" else overlap(mask, lidar),
        "abs_rel": abs_rel,
        "delta1": delta1,
        "lidar_points": len(lidar) if isinstance(lidar, SparseDepth) else int(np.count_nonzero(lidar > 0)),
        "uv_spread": uv_spread(lidar),
        "exposure": exposure(g),
        "sharpness": sharpness(g),
    }
    if model_depth is not None and alignment is not None and fit is not None:
        d, lid = fit_pixels(model_depth, mask, lidar)
        out.update(fit_metrics(d, lid, alignment, fit))
    return out
