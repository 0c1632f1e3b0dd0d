"""Independent reference metrics used to check that the synthetic world behaves as designed.

Public: :func:`roe_reference`, :func:`image_metrics`, :func:`sharpness_reference`,
:data:`DVGT_NUSCENES_THRESHOLDS`, :func:`failed_rules`.

These are deliberately simple, slow-but-exact re-implementations (the ROE optimum by exhaustive
search over the optimum's vertices, numpy only) so that the generator's tests and benchmark do not
depend on the production alignment and filter code they are meant to validate.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["roe_reference", "image_metrics", "sharpness_reference", "DVGT_NUSCENES_THRESHOLDS", "failed_rules"]

# DVGT's nuScenes defaults (reject when outside).
DVGT_NUSCENES_THRESHOLDS = {
    "overlap_min": 0.97,
    "abs_rel_max": 0.2915,
    "delta1_min": 0.5771,
    "scale": (0.7, 1.3),
    "shift": (-3.56, 3.28),
    "lidar_points_min": 645,
    "uv_spread_min": 75.775,
}


_ANCHOR_BLOCK = 256  # anchors solved at once (a block x n matrix of slopes)


def roe_reference(model_depth: np.ndarray, lidar_depth: np.ndarray) -> tuple[float, float]:
    """argmin over (s, t) of sum_i |s d_i + t - l_i| / l_i, exactly.

    The objective is convex and piecewise linear in (s, t), so a minimum lies on a vertex of the
    lines ``s d_i + t = l_i``: some residual j is zero there. Fixing j (``t = l_j - s d_j``) leaves
    ``sum_i w_i |d_i - d_j| |s - k_ij|`` with slopes ``k_ij = (l_i - l_j) / (d_i - d_j)``, minimised
    by the weighted median of the slopes. Every j is tried (O(n^2 log n), vectorised in blocks) and
    the best kept. With all d_i equal the scale is not determined: s = 0 and t = the weighted
    median of l.
    """
    d = np.asarray(model_depth, np.float64).ravel()
    l_ = np.asarray(lidar_depth, np.float64).ravel()
    if d.shape != l_.shape or len(d) == 0:
        raise ValueError(f"model and LiDAR depth must be equal-length, non-empty, got {d.shape} and {l_.shape}")
    w = 1.0 / l_
    if np.all(d == d[0]):
        return 0.0, float(_weighted_median(l_[None, :], w[None, :])[0])
    best = (np.inf, 0.0, 0.0)
    for j0 in range(0, len(d), _ANCHOR_BLOCK):
        j = np.arange(j0, min(j0 + _ANCHOR_BLOCK, len(d)))
        dd = d[None, :] - d[j, None]
        v = w[None, :] * np.abs(dd)
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.where(dd != 0, (l_[None, :] - l_[j, None]) / np.where(dd != 0, dd, 1.0), 0.0)
        s = _weighted_median(k, v)
        t = l_[j] - s * d[j]
        obj = np.sum(w[None, :] * np.abs(s[:, None] * d[None, :] + t[:, None] - l_[None, :]), axis=1)
        i = int(np.argmin(obj))
        if obj[i] < best[0]:
            best = (float(obj[i]), float(s[i]), float(t[i]))
    return best[1], best[2]


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per row, a minimiser of sum_i weights_i |x - values_i| (the first value where the sorted
    cumulative weight reaches half the total). Rows of zero total weight give 0."""
    order = np.argsort(values, axis=1, kind="stable")
    vs = np.take_along_axis(values, order, axis=1)
    cw = np.cumsum(np.take_along_axis(weights, order, axis=1), axis=1)
    half = cw[:, -1:] / 2.0
    idx = np.minimum(np.argmax(cw >= half, axis=1), values.shape[1] - 1)
    out = vs[np.arange(len(vs)), idx]
    return np.where(cw[:, -1] > 0, out, 0.0)


def image_metrics(
    model_depth: np.ndarray,
    model_mask: np.ndarray,
    lidar_depth: np.ndarray,
    rgb: np.ndarray,
    max_points: int = 1500,
    seed: int = 0,
) -> dict:
    """DVGT's per-image metrics on the LiDAR pixels, plus exposure and sharpness (at 512 px width).

    The alignment uses at most ``max_points`` LiDAR pixels (a seeded sample) to keep the LP small.
    """
    h, w = lidar_depth.shape
    lid = lidar_depth > 0
    rows, cols = np.nonzero(lid)
    ref = 512.0 / w
    out = {"lidar_points": int(lid.sum())}
    out["uv_spread"] = float((np.std((cols + 0.5) * ref) + np.std((rows + 0.5) * ref)) / 2) if len(rows) else 0.0
    both = lid & model_mask
    out["overlap"] = float(both.sum() / max(1, lid.sum()))
    dm, dl = model_depth[both].astype(np.float64), lidar_depth[both].astype(np.float64)
    if len(dm) >= 10:
        pick = np.random.default_rng(seed).permutation(len(dm))[:max_points]
        s, t = roe_reference(dm[pick], dl[pick])
        aligned = s * dm + t
        ratio = np.maximum(aligned / dl, dl / np.maximum(aligned, 1e-6))
        out.update(
            scale=s,
            shift=t,
            abs_rel=float(np.mean(np.abs(aligned - dl) / dl)),
            delta1=float(np.mean((aligned > 0) & (ratio < 1.25))),
        )
    else:
        out.update(scale=float("nan"), shift=float("nan"), abs_rel=float("nan"), delta1=float("nan"))
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    out["sharpness"] = sharpness_reference(rgb)
    out["exposure"] = float(np.mean((gray <= 5) | (gray >= 250)))
    return out


def sharpness_reference(rgb: np.ndarray) -> float:
    """The sharpness metric with OpenCV alone: the variance of the 3x3 Laplacian of the grey image
    reduced to 512 px width by ``cv2.INTER_AREA`` (``labelgen.filters.metrics.sharpness`` computes the
    resize with its own kernel)."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    small = cv2.resize(gray, (512, max(1, round(h * 512 / w))), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(small.astype(np.float64), cv2.CV_64F).var())


def failed_rules(m: dict, th: dict = DVGT_NUSCENES_THRESHOLDS) -> list[str]:
    """Names of the DVGT rules an image's metrics break."""
    bad = []
    if m["overlap"] < th["overlap_min"]:
        bad.append("overlap")
    if not m["abs_rel"] <= th["abs_rel_max"]:
        bad.append("abs_rel")
    if not m["delta1"] >= th["delta1_min"]:
        bad.append("delta1")
    if not th["scale"][0] <= m["scale"] <= th["scale"][1]:
        bad.append("scale")
    if not th["shift"][0] <= m["shift"] <= th["shift"][1]:
        bad.append("shift")
    if m["lidar_points"] < th["lidar_points_min"]:
        bad.append("lidar_points")
    if m["uv_spread"] < th["uv_spread_min"]:
        bad.append("uv_spread")
    return bad
