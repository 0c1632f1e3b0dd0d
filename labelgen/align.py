"""Alignment of model depth onto LiDAR depth: ROE (robust weighted-L1 scale + shift), exact.

Public:

* :class:`AlignResult` -- scale, shift, number of points, mean weighted residual, degenerate flag.
* :func:`roe` -- ``min_{s,t} sum_i w_i |s d_i + t - l_i|`` (default ``w_i = 1 / l_i``), solved exactly on
  all points; with ``trunc=tau`` the truncated (robust) variant ``sum_i min(tau, w_i |s d_i + t - l_i|)``,
  exact up to ``TRUNC_EXACT_MAX`` points and certified within 1e-6 relative above (``AlignResult.gap``).
* :func:`scale_only` -- ``min_s sum_i w_i |s d_i - l_i|`` (exact weighted median).
* :func:`least_squares` -- ``min_{s,t} sum_i w_i (s d_i + t - l_i)^2`` (closed form).
* :func:`roe_objective` -- the (optionally truncated) objective at a given ``(s, t)``.
* :func:`roe_robust` -- labelgen's default: truncated ROE at ``tau = ROBUST_TAU`` solved by a cheap
  seeded global search (plain ROE and lines through sampled point pairs) and a majorise-minimise
  descent; resists model-depth outliers (leverage points) that make plain ROE collapse.
* :func:`fit` -- one entry point for every method of ``[align] method`` (:data:`METHODS`).

``d`` is the model depth and ``l`` the LiDAR depth at the same pixels (1-D arrays, the caller selects
the pixels; float32 is accepted, everything is computed in float64).

Speed: plain ROE's anchor descent (the first step of :func:`roe_robust`, the whole of plain
:func:`roe`, and every step of the robust descent) runs as the numba kernel
:func:`labelgen._kernels.roe_plain_kernel`, with O(N) weighted medians by selection instead of sorts;
``_roe_plain_numpy`` / ``_wmedian_index_numpy`` are the numpy reference it follows step by step
(``tests/test_cost_align.py``: the same results to rounding). :func:`fit`'s ``start`` warm-starts the
descent (the split fits of the metrics pass the image's scale): the same optimum in fewer steps.

Conventions of every result:

* ``residual`` is the mean weighted absolute residual ``sum_i w_i |s d_i + t - l_i| / points`` at the
  returned ``(s, t)`` (for the truncated variant the mean of ``min(tau, w_i |...|)``); with the
  default weights it is the mean relative error against LiDAR. It is NaN for degenerate results.
* ``points`` counts the points that entered the fit (finite, weight > 0).
* Degenerate input (fewer than ``min_points`` distinct points, constant model depth, all-zero
  weights, non-finite values, LiDAR depth <= 0 with the default weights, negative weights, or an
  optimum with ``s <= 0``) never raises: the result has ``degenerate=True``, a short ``reason``,
  ``scale=1.0`` and ``shift=0.0`` (the identity, so that an unchecked caller gets the unaligned
  model depth, never garbage). Only programming errors (arrays of different shapes, a
  non-positive ``trunc``) raise ``ValueError``.
"""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth: the notation of the DVGT paper and of the docs)

from __future__ import annotations

import functools
import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from labelgen import _kernels

__all__ = [
    "AlignResult",
    "METHODS",
    "ROBUST_TAU",
    "ROBUST_PAIRS",
    "fit",
    "roe",
    "roe_robust",
    "scale_only",
    "least_squares",
    "roe_objective",
    "quartiles",
    "median",
]

# Above this many points the truncated variant switches from the exact O(N^2 log N) all-anchor sweep
# to the certified branch and bound documented in :func:`roe` (module-level so tests can lower it).
TRUNC_EXACT_MAX = 1000
# Certificate of the branch and bound: T(result) - min T <= TRUNC_REL_TOL * T(result) + TRUNC_ABS_TOL * N * tau
# (the absolute term only matters for near-perfect fits; every bound also carries its rounding error).
TRUNC_REL_TOL = 1e-6
TRUNC_ABS_TOL = 1e-9
# Budget of the branch and bound: bounded boxes, and how far (doublings of the starting scale range)
# steep lines are examined. Exhausting either gives certified=False with the honest gap; typical
# problems need 200-400 boxes and no doubling.
TRUNC_MAX_NODES = 5000
TRUNC_TAIL_DOUBLINGS = 20

# Weighted medians of arrays longer than this are found by bracketing with a strided sample and
# sorting only the bracket (O(N) passes); shorter ones are sorted outright.
_WMEDIAN_SORT_MAX = 4096

# Relative tolerances for "this residual is zero" and "this directional derivative is < 0"; they
# only absorb float64 rounding (inputs are depths of order 1-1000 m).
_ZERO_REL = 1e-11
# roe_robust: the bound on the relative residual w |s d + t - l| beyond which a point costs a constant
# (1.0 = off by more than 100 %: gross outliers only; chosen in bench/bench_align_robust.py: 0.2 and 0.5
# let the fit trade structural model errors for inliers, 1.0 keeps plain ROE's fit on them and still
# resists far-depth outliers), the number of seeded point pairs whose lines are candidate starts, their seed.
ROBUST_TAU = 1.0
ROBUST_PAIRS = 64
ROBUST_SEED = 0
# The majorise-minimise descent of roe_robust takes at most this many steps; the seeded search runs
# unless plain ROE's line has every point within tau and is not flatter than this share of the
# LiDAR's spread (IQR of s d + t over IQR of l).
ROBUST_MAX_STEPS = 20
ROBUST_FLAT = 0.5
# What `[align] method` may name, the default first.
METHODS = ("roe_robust", "roe", "scale_only", "least_squares")
_DESCENT_REL = 1e-12
_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class AlignResult:
    """Result of one alignment; the aligned depth is ``scale * d + shift``.

    ``degenerate`` results carry ``scale=1.0``, ``shift=0.0``, ``residual=nan`` and a ``reason``.
    ``gap`` (in the units of ``residual``, a mean per point) is a certified bound on how far ``residual``
    is above the optimum of the objective :func:`roe` minimised: 0.0 where it is solved exactly, the
    branch-and-bound certificate for truncated ROE above ``TRUNC_EXACT_MAX`` points, ``None`` for the
    other solvers and for degenerate results.
    """

    scale: float
    shift: float
    points: int
    residual: float
    degenerate: bool = False
    reason: str | None = None
    gap: float | None = None


# --------------------------------------------------------------------------------------------------
# input handling


class _Degenerate(Exception):
    """Internal: carries the reason and point count of a degenerate problem to the public wrapper."""

    def __init__(self, reason: str, points: int) -> None:
        super().__init__(reason)
        self.reason = reason
        self.points = points


def _degenerate(reason: str, points: int) -> AlignResult:
    return AlignResult(scale=1.0, shift=0.0, points=int(points), residual=math.nan, degenerate=True, reason=reason)


def _prepare(
    model_depth: np.ndarray, lidar_depth: np.ndarray, weights: np.ndarray | None, min_points: int, need_affine: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate and convert inputs; returns float64 ``(d, l, w)`` restricted to points with ``w > 0``.

    Raises ``ValueError`` for shape mismatches (a caller bug) and :class:`_Degenerate` for bad data.
    """
    d = np.asarray(model_depth, dtype=np.float64)
    l = np.asarray(lidar_depth, dtype=np.float64)
    if d.ndim != 1 or l.shape != d.shape:
        raise ValueError(
            f"align: model_depth and lidar_depth must be 1-D arrays of equal length, got shapes {d.shape} and "
            f"{l.shape}; pass the depths at the selected LiDAR pixels, e.g. model[mask], lidar[mask]"
        )
    n_in = d.size
    bad = ~(np.isfinite(d) & np.isfinite(l))
    if np.any(bad):
        raise _Degenerate(f"non-finite model or LiDAR depth at {int(bad.sum())} of {n_in} points", n_in)
    if weights is None:
        if np.any(l <= 0):
            raise _Degenerate(
                f"LiDAR depth <= 0 at {int(np.sum(l <= 0))} of {n_in} points (default weights are 1/l)", n_in
            )
        w = 1.0 / l
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != d.shape:
            raise ValueError(f"align: weights must have the shape of the depths {d.shape}, got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise _Degenerate(f"non-finite weights at {int(np.sum(~np.isfinite(w)))} of {n_in} points", n_in)
        if np.any(w < 0):
            raise _Degenerate(f"negative weights at {int(np.sum(w < 0))} of {n_in} points", n_in)
        keep = w > 0
        if not np.all(keep):
            d, l, w = d[keep], l[keep], w[keep]
    n = d.size
    if n == 0:
        raise _Degenerate("no points with positive weight", 0)
    if n < min_points:
        raise _Degenerate(f"{n} points with positive weight, fewer than min_points={min_points}", n)
    if need_affine and np.all(d == d[0]):
        kind = "all points identical" if np.all(l == l[0]) else "constant model depth"
        raise _Degenerate(f"{kind}: scale and shift are not determined", n)
    if min_points > 2:
        # distinct (d, l) pairs; only computed when a caller asks for more than the two that a
        # non-constant d already guarantees
        distinct = np.unique(np.stack([d, l], axis=1), axis=0).shape[0]
        if distinct < min_points:
            raise _Degenerate(f"{distinct} distinct points, fewer than min_points={min_points}", n)
    return d, l, w


def _finish(
    s: float, t: float, d: np.ndarray, l: np.ndarray, w: np.ndarray, trunc: float | None, gap: float | None = None
) -> AlignResult:
    n = d.size
    if not (np.isfinite(s) and np.isfinite(t)):
        return _degenerate(f"alignment produced non-finite scale {s} / shift {t}", n)
    if s <= 0:
        return _degenerate(f"optimal scale {s:.6g} <= 0 (model depth does not increase with LiDAR depth)", n)
    return AlignResult(scale=float(s), shift=float(t), points=n, residual=_objective(s, t, d, l, w, trunc) / n, gap=gap)


def _objective(s: float, t: float, d: np.ndarray, l: np.ndarray, w: np.ndarray, trunc: float | None) -> float:
    e = w * np.abs(s * d + t - l)
    if trunc is not None:
        np.minimum(e, trunc, out=e)
    return float(np.sum(e))


def roe_objective(
    scale: float,
    shift: float,
    model_depth: np.ndarray,
    lidar_depth: np.ndarray,
    weights: np.ndarray | None = None,
    trunc: float | None = None,
) -> float:
    """``sum_i w_i |scale d_i + shift - l_i|`` (or ``sum_i min(trunc, ...)``), default ``w = 1 / l``, in float64."""
    d = np.asarray(model_depth, dtype=np.float64)
    l = np.asarray(lidar_depth, dtype=np.float64)
    w = 1.0 / l if weights is None else np.asarray(weights, dtype=np.float64)
    return _objective(float(scale), float(shift), d, l, w, trunc)


# --------------------------------------------------------------------------------------------------
# weighted median


def _wmedian_index(x: np.ndarray, w: np.ndarray) -> int:
    """Index ``k`` such that ``x[k]`` minimises ``sum_i w_i |x_i - t|`` (the lower weighted median, as
    :func:`_wmedian_index_numpy` defines it), by the compiled selection
    :func:`labelgen._kernels.wmedian_kernel` (O(N), no sort)."""
    return int(_kernels.wmedian_kernel(_f64(x), _f64(w)))


def _f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def _wmedian_index_numpy(x: np.ndarray, w: np.ndarray) -> int:
    """Index ``k`` such that ``x[k]`` minimises ``sum_i w_i |x_i - t|`` over ``t`` (w >= 0, sum > 0).

    The lower weighted median: the first value in sorted order whose cumulative weight reaches half
    the total. Exact (it is a minimiser, ties included). For long arrays the median is bracketed
    with a strided sample and only the bracket is sorted; if the bracket misses (it cannot be
    wrong, only unlucky) the whole array is sorted.
    """
    n = x.size
    if n > _WMEDIAN_SORT_MAX:
        step = n // 1024
        xs, ws = x[::step], w[::step]
        so = np.argsort(xs, kind="stable")
        cs = np.cumsum(ws[so])
        if cs[-1] > 0:
            cs /= cs[-1]
            lo_v = xs[so[min(np.searchsorted(cs, 0.44), xs.size - 1)]]
            hi_v = xs[so[min(np.searchsorted(cs, 0.56), xs.size - 1)]]
            below = x < lo_v
            inside = ~below & (x <= hi_v)
            half = 0.5 * float(np.sum(w))
            w_below = float(np.sum(w[below]))
            idx = np.flatnonzero(inside)
            wi = w[idx]
            if w_below < half <= w_below + float(np.sum(wi)):
                o = np.argsort(x[idx], kind="stable")
                c = w_below + np.cumsum(wi[o])
                k = min(int(np.searchsorted(c, half)), idx.size - 1)
                return int(idx[o[k]])
    order = np.argsort(x, kind="stable")
    c = np.cumsum(w[order])
    k = min(int(np.searchsorted(c, 0.5 * c[-1])), n - 1)
    return int(order[k])


# --------------------------------------------------------------------------------------------------
# plain ROE


def _rotate(
    d: np.ndarray, l: np.ndarray, w: np.ndarray, m: int, wmedian: Callable[..., int] | None = None
) -> tuple[float, int]:
    """Best line through point ``m``: ``min_s sum_j w_j |(d_j - d_m) s - (l_j - l_m)|``.

    A weighted median of the slopes ``(l_j - l_m) / (d_j - d_m)`` with weights ``w_j |d_j - d_m|``;
    points with ``d_j = d_m`` add a constant and get weight 0. Returns ``(s, k)``: the line passes
    through ``m`` and ``k``.
    """
    a = d - d[m]
    b = l - l[m]
    c = w * np.abs(a)
    q = np.divide(b, a, out=np.zeros_like(b), where=a != 0)
    k = (wmedian or _wmedian_index)(q, c)
    return float(q[k]), k


def _vertex_descent(d: np.ndarray, l: np.ndarray, w: np.ndarray, s: float, t: float) -> int | None:
    """Optimality test of ``F(s, t) = sum_i w_i |s d_i + t - l_i|`` at ``(s, t)``.

    Returns ``None`` when no direction decreases ``F`` (then ``(s, t)`` is the global optimum since
    ``F`` is convex), else the index ``j`` of a point whose zero-residual line is a descent ray:
    rotating about ``j`` then strictly improves.

    The directional derivative in direction ``sigma * (1, tau)`` is
    ``sigma (A + B tau) + sum_{i in Z} w_i |d_i + tau|`` with ``Z`` the points on the line and
    ``(A, B) = sum_{i not in Z} w_i sign(rho_i) (d_i, 1)``. It is positively homogeneous and linear
    between the rays along the lines of ``Z`` (``tau = -d_j``) and the vertical rays, so it is
    non-negative everywhere iff it is non-negative on those rays; the sums over ``Z`` for all rays
    come from one sort with prefix sums (O(|Z| log |Z|), not O(|Z|^2)).
    """
    rho = s * d + t - l
    tol = _ZERO_REL * (np.abs(s * d) + abs(t) + np.abs(l))
    on = np.abs(rho) <= tol
    sg = np.where(on, 0.0, np.sign(rho)) * w
    A = float(np.sum(sg * d))
    B = float(np.sum(sg))
    ref = float(np.sum(w * (np.abs(d) + 1.0)))
    zi = np.flatnonzero(on)
    if zi.size == 0:
        # F is differentiable here: optimal iff the gradient vanishes; t is a weighted median so
        # this only happens in exact ties; rotate about the nearest point otherwise
        if abs(A) <= _DESCENT_REL * ref and abs(B) <= _DESCENT_REL * ref:
            return None
        return int(np.argmin(np.abs(rho)))
    order = np.argsort(d[zi], kind="stable")
    dz, wz = d[zi][order], w[zi][order]
    cw, cwd = np.cumsum(wz), np.cumsum(wz * dz)
    W, WD = cw[-1], cwd[-1]
    # h_j = sum_{i in Z} w_i |d_i - d_j|
    h = dz * cw - cwd + (WD - cwd) - dz * (W - cw)
    lin = A - B * dz
    d_plus, d_minus = lin + h, -lin + h
    worst = min(float(d_plus.min()), float(d_minus.min()), W - abs(B))
    if worst >= -_DESCENT_REL * ref:
        return None
    jp, jm = int(np.argmin(d_plus)), int(np.argmin(d_minus))
    j = jp if d_plus[jp] <= d_minus[jm] else jm
    return int(zi[order[j]])


def _start_scale(start: float | None) -> float:
    """A warm start's scale, NaN (no warm start) when none or not a finite number."""
    return float(start) if start is not None and math.isfinite(start) else math.nan


def _roe_plain(d: np.ndarray, l: np.ndarray, w: np.ndarray, start: float | None = None) -> tuple[float, float, int]:
    """Exact ROE by anchor descent; returns ``(s, t, iterations)``. See :func:`roe`.

    The compiled kernel :func:`labelgen._kernels.roe_plain_kernel`: the steps of
    :func:`_roe_plain_numpy` (its reference) with O(N) weighted medians and one pass per step.
    ``start``: a scale to start from instead of the scale-only fit (a warm start, e.g. the scale of
    a fit on a superset of the points). ``F`` is convex and the descent ends only at a certified
    optimum, so the result is the same optimum from any start (the same line through the same two
    points where the optimum is unique, as it is for real-valued data); only the steps are fewer."""
    s, t, it = _kernels.roe_plain_kernel(_f64(d), _f64(l), _f64(w), _ZERO_REL, _DESCENT_REL, _start_scale(start))
    return float(s), float(t), int(it)


def _roe_plain_numpy(
    d: np.ndarray, l: np.ndarray, w: np.ndarray, start: float | None = None
) -> tuple[float, float, int]:
    """Exact ROE by anchor descent in numpy (the reference of :func:`_roe_plain`)."""
    # start: the exact scale-only fit, then its best shift; the shift's weighted median is a point
    # with zero residual, the first anchor
    q = np.divide(l, d, out=np.zeros_like(l), where=d != 0)
    c = w * np.abs(d)
    s0 = _start_scale(start)
    if math.isnan(s0):
        s0 = float(q[_wmedian_index_numpy(q, c)]) if np.any(c > 0) else 1.0
    r = l - s0 * d
    anchor = _wmedian_index_numpy(r, w)
    best_f, best_s, best_t = math.inf, s0, float(r[anchor])
    # every step strictly lowers F, and the value after a rotation about a point is the best over all
    # lines through it, so no anchor repeats: at most n steps, in practice a handful
    for it in range(1, d.size + 2):
        s, _ = _rotate(d, l, w, anchor, _wmedian_index_numpy)
        t = float(l[anchor] - s * d[anchor])
        f = _objective(s, t, d, l, w, None)
        if not f < best_f:
            break  # no strict progress: only float rounding is left
        best_f, best_s, best_t = f, s, t
        if f <= 0.0:
            break
        # shift re-optimised at this scale: if it moves, its median point is a better anchor
        r = l - s * d
        m2 = _wmedian_index_numpy(r, w)
        f2 = _objective(s, float(r[m2]), d, l, w, None)
        if f2 < f * (1.0 - 1e-13):
            anchor = m2
            continue
        j = _vertex_descent(d, l, w, s, t)
        if j is None:
            return best_s, best_t, it
        anchor = j
    return best_s, best_t, it


# --------------------------------------------------------------------------------------------------
# truncated ROE


def _trunc_sweep(
    d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float, anchors: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each anchor ``m``: exact ``min_s T_m(s)``, ``T_m(s) = sum_j min(tau, w_j |(d_j-d_m) s - (l_j-l_m)|)``.

    ``T_m`` is piecewise linear with breakpoints at each point's zero ``z_j`` and its kinks
    ``z_j -+ tau / c_j`` (``c_j = w_j |d_j - d_m|``), so its minimum is at a breakpoint. All
    breakpoints are sorted and the function is evaluated at each as ``I_k + S_k x_k`` from prefix
    sums of intercept and slope changes. The intercept changes are bounded by ``w_j |l_j - l_m| +
    tau`` (``c_j z_j = +-w_j (l_j - l_m)``), so no large terms cancel. Returns ``(values, slopes)``
    per anchor; O(N log N) time and O(N) memory per anchor, anchors processed in chunks.
    """
    n = d.size
    vals = np.empty(anchors.size)
    slopes = np.empty(anchors.size)
    chunk = max(1, 400_000 // (3 * n))
    for c0 in range(0, anchors.size, chunk):
        M = anchors[c0 : c0 + chunk]
        a = d[None, :] - d[M][:, None]
        b = l[None, :] - l[M][:, None]
        c = w[None, :] * np.abs(a)
        nz = c > 0
        const = np.sum(np.where(nz, 0.0, np.minimum(tau, w[None, :] * np.abs(b))), axis=1)
        z = np.divide(b, a, out=np.zeros_like(b), where=nz)
        h = np.divide(tau, c, out=np.zeros_like(c), where=nz)
        cz = np.where(nz, w[None, :] * b * np.sign(a), 0.0)
        ctau = np.where(nz, tau, 0.0)
        X = np.concatenate([z - h, z, z + h], axis=1)
        dI = np.concatenate([cz - ctau, -2.0 * cz, ctau + cz], axis=1)
        dS = np.concatenate([-c, 2.0 * c, -c], axis=1)
        o = np.argsort(X, axis=1, kind="stable")
        Xs = np.take_along_axis(X, o, axis=1)
        I0 = const + tau * np.sum(nz, axis=1)
        V = I0[:, None] + np.cumsum(np.take_along_axis(dI, o, axis=1), axis=1)
        V += np.cumsum(np.take_along_axis(dS, o, axis=1), axis=1) * Xs
        k = np.argmin(V, axis=1)
        rows = np.arange(M.size)
        vals[c0 : c0 + M.size] = V[rows, k]
        slopes[c0 : c0 + M.size] = Xs[rows, k]
    return vals, slopes


def _trunc_best_of(
    d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float, anchors: np.ndarray, n_check: int = 8
) -> tuple[float, float, float]:
    """Best ``(T, s, t)`` over all lines through the given anchors; the few best sweep values are
    re-evaluated directly so that sweep rounding cannot pick the wrong line."""
    vals, slopes = _trunc_sweep(d, l, w, tau, anchors)
    cand = np.argsort(vals)[:n_check]
    best = (math.inf, 1.0, 0.0)
    for i in cand:
        s = float(slopes[i])
        t = float(l[anchors[i]] - s * d[anchors[i]])
        f = _objective(s, t, d, l, w, tau)
        if f < best[0]:
            best = (f, s, t)
    return best


def _trunc_local(
    d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float, s: float, t: float, max_steps: int = 50
) -> tuple[float, float, float]:
    """Descent for the truncated objective from ``(s, t)``; returns ``(T, s, t)``, never worse.

    Alternates (1) majorise-minimise: with ``S`` the current inliers (``w |rho| < tau``),
    ``G_S = sum_S w |rho| + tau |not S|`` is >= T everywhere and = T here, so the exact plain ROE
    on ``S`` lowers T; its optimum is the line through two points m, k; (2) exact best line
    through m and through k (:func:`_trunc_sweep`). Stops when a round gains nothing.
    """
    f = _objective(s, t, d, l, w, tau)
    for _ in range(max_steps):
        inl = w * np.abs(s * d + t - l) < tau
        cand = [(f, s, t)]
        anchors = []
        if np.sum(inl) >= 2 and not np.all(d[inl] == d[inl][0]):
            di, li, wi = d[inl], l[inl], w[inl]
            s1, t1, _ = _roe_plain(di, li, wi)
            cand.append((_objective(s1, t1, d, l, w, tau), s1, t1))
            rho = np.abs(s1 * di + t1 - li)
            two = np.flatnonzero(inl)[np.argsort(rho, kind="stable")[:2]]
            anchors.extend(int(i) for i in two)
        else:
            anchors.append(int(np.argmin(w * np.abs(s * d + t - l))))
        cand.append(_trunc_best_of(d, l, w, tau, np.asarray(anchors, dtype=np.int64)))
        fb, sb, tb = min(cand, key=lambda x: x[0])
        if not fb < f * (1.0 - 1e-14):
            break
        f, s, t = fb, sb, tb
    return f, s, t


def _roe_trunc(d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float) -> tuple[float, float, float]:
    """Truncated ROE; returns ``(s, t, gap)`` with ``gap`` the certified bound on ``T(s, t) - min T``.

    Exact all-anchor sweep for ``n <= TRUNC_EXACT_MAX`` (gap 0), certified branch and bound above."""
    n = d.size
    if n <= TRUNC_EXACT_MAX:
        _, s, t = _trunc_best_of(d, l, w, tau, np.arange(n))
        return s, t, 0.0
    s, t, stats = _roe_trunc_bnb(d, l, w, tau)
    return s, t, stats.gap


# --------------------------------------------------------------------------------------------------
# truncated ROE, large N: certified branch and bound over the scale


@dataclass
class TruncStats:
    """Diagnostics of one certified truncated solve (:func:`_roe_trunc_bnb`); totals, not means.

    ``lower`` is the certified lower bound on ``min T`` and ``upper`` the objective of the returned
    ``(s, t)``; ``gap = upper - lower``; ``certified`` is true when ``gap <= tolerance`` (the node or
    scale-range budget was not exhausted).
    """

    upper: float
    lower: float
    gap: float
    tolerance: float
    certified: bool
    nodes: int


def _dot(x: np.ndarray, y: np.ndarray) -> float:
    """``sum x * y`` without BLAS: on a busy machine OpenBLAS' threaded dot costs ~0.5 ms at 20k elements."""
    return float(np.einsum("i,i->", x, y))


def _phi(p: np.ndarray, q: np.ndarray, wt: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``Phi(u) = sum_i min(tau, wt_i dist(u, [p_i, q_i]))`` at every breakpoint, sorted by position.

    Each term is ``tau`` far away, falls with slope ``-wt_i`` from ``p_i - tau/wt_i`` to ``p_i``, is 0 on
    ``[p_i, q_i]`` and rises back to ``tau`` at ``q_i + tau/wt_i``: ``Phi`` is continuous and piecewise
    linear with these 4n breakpoints, so its minimum is at one of them. One sort of the breakpoints and
    a running sum of slope x step give ``Phi`` at all of them (the order of tied breakpoints does not
    matter: a zero step adds nothing). Returns ``(xs, V, err)``: positions, values and a bound on the
    rounding error of the values (not counting the rounding of ``p``, ``q``, which callers add); O(n log n).
    """
    n = p.size
    if n == 0:
        return np.zeros(1), np.zeros(1), 0.0
    h = tau / wt
    x = np.concatenate([p - h, p, q, q + h])
    ds = np.concatenate([-wt, wt, wt, -wt])
    o = np.argsort(x)
    xs = x[o]
    slope = np.cumsum(ds[o])  # slope of Phi just right of each breakpoint
    steps = slope[:-1] * np.diff(xs)
    V = np.empty(xs.size)
    V[0] = n * tau  # left of every breakpoint every term is tau
    np.cumsum(steps, out=V[1:])
    V[1:] += n * tau
    # worst-case rounding of the running sums (4n terms, each of relative error <= ~2 eps)
    err = 4.0 * xs.size * _EPS * (float(np.sum(np.abs(steps))) + n * tau)
    return xs, V, err


def _roe_trunc_bnb(
    d: np.ndarray,
    l: np.ndarray,
    w: np.ndarray,
    tau: float,
    rel_tol: float | None = None,
    max_nodes: int | None = None,
) -> tuple[float, float, TruncStats]:
    """Truncated ROE by branch and bound over boxes of (scale, shift), certified; returns ``(s, t, stats)``.

    The argument is in :func:`roe`. Internally a line is ``r_i = s a_i + u - l_i`` with ``a_i = d_i - c``
    (``c`` the weighted median of ``d``, so that a scale interval moves the residuals least) and
    ``u = t + s c``; boxes are ``[s1, s2] x [u1, u2]``.
    """
    rel_tol = TRUNC_REL_TOL if rel_tol is None else rel_tol
    max_nodes = TRUNC_MAX_NODES if max_nodes is None else max_nodes
    n = d.size
    abs_tol = TRUNC_ABS_TOL * n * tau
    c = float(d[_wmedian_index(d, w)])
    a = d - c
    a_typ = float(np.mean(np.abs(a)))  # > 0 (d is not constant); turns a scale width into a shift width
    abs_a, abs_l = np.abs(a), np.abs(l)

    def stop_eps() -> float:
        # 0.9: the reported tolerance rel_tol * T + abs_tol then holds with a margin
        return 0.9 * (rel_tol * best[0] + abs_tol)

    def improve(s: float, t: float) -> None:
        """Offer ``(s, t)``; if clearly better it is polished to a vertex and becomes the incumbent."""
        if _objective(s, t, d, l, w, tau) < best[0] - stop_eps():
            best[:] = list(_trunc_local(d, l, w, tau, s, t))

    def best_shift(s: float) -> None:
        """Offer the exact best shift at scale ``s`` (the 1-D truncated problem, by :func:`_phi`)."""
        r0 = l - s * a
        xs, V, _ = _phi(r0, r0, w, tau)
        improve(s, float(xs[int(np.argmin(V))]) - s * c)

    # incumbent: local descent from the plain ROE optimum (usually already the global optimum)
    s0, t0, _ = _roe_plain(d, l, w)
    best = list(_trunc_local(d, l, w, tau, s0, t0))
    best_shift(s0)
    S0 = 4.0 * max(abs(s0), float(np.median(abs_l)) / a_typ)
    S_cap = S0 * 2.0**TRUNC_TAIL_DOUBLINGS

    heap: list[tuple[float, int, float, float, float, float, np.ndarray, float]] = []
    tails: list[tuple[float, float, float]] = []  # (bound, sign, S): regions sign * s >= S
    lb_floor = math.inf  # smallest bound of the regions dropped as pruned
    count = [0, 0]  # nodes bounded, heap insertions
    certified = True

    def bound_box(s1: float, s2: float, u1: float, u2: float, act: np.ndarray, base: float) -> None:
        """Bound the box; ``act`` are the points not yet known to be outliers on it, ``base`` = tau x the rest."""
        nonlocal lb_floor
        count[0] += 1
        aa, ll, ww = a[act], l[act], w[act]
        sa_lo, sa_hi = np.minimum(s1 * aa, s2 * aa), np.maximum(s1 * aa, s2 * aa)
        cap = best[0] - stop_eps()
        smax = max(abs(s1), abs(s2))
        if not (np.isfinite(u1) and np.isfinite(u2)):
            # unbounded shift (first boxes of a scale range): the exact min over u of the per-point
            # relaxation over s; the u where it is still below the incumbent give a finite shift range
            xs, V, err = _phi(ll - sa_hi, ll - sa_lo, ww, tau)
            V += base - err - 4.0 * _EPS * _dot(ww, (abs_l[act] + smax * abs_a[act]))
            below = np.flatnonzero(V < cap)
            if below.size == 0:
                lb_floor = min(lb_floor, float(V.min()))
                return
            # V is linear between breakpoints; the ends are n tau > cap, unless rounding says otherwise
            u1 = float(xs[max(int(below[0]) - 1, 0)])
            u2 = float(xs[min(int(below[-1]) + 1, xs.size - 1)])
        lo = sa_lo + u1 - ll  # range of each residual over the box
        hi = sa_hi + u2 - ll
        e = ww * np.maximum(np.maximum(lo, -hi), 0.0)
        # rounding of lo, hi, e and of the sums below (worst case, a few eps per operation)
        slack = 8.0 * _EPS * (_dot(ww, (abs_l[act] + smax * abs_a[act])) + ww.sum() * max(abs(u1), abs(u2)))
        slack += 4.0 * act.size * _EPS * n * tau
        far = e >= tau  # outlier everywhere on the box (and on every sub-box): tau
        if np.any(far):
            base += tau * int(np.sum(far))
            act, lo, hi, e, ww = act[~far], lo[~far], hi[~far], e[~far], ww[~far]
        e = np.minimum(e, tau)
        inl = ww * np.maximum(-lo, hi) <= tau  # inlier everywhere on the box: its term is w |r|
        per_point = float(np.sum(e))  # bound 1: every term >= min(tau, w dist(0, R_i))
        # bound 2: a convex part. Its members are the sure inliers and the undecided points that are
        # inliers at a reference point (the incumbent if the box holds it, else the centre); for an
        # undecided member min(tau, w|r|) >= w|r| - X_i, X_i = (w max|R_i| - tau)+ (small near the fit).
        sb, ub_ = best[1], best[2] + best[1] * c
        holds_best = s1 <= sb <= s2 and u1 <= ub_ <= u2
        sr, ur = (sb, ub_) if holds_best else (0.5 * (s1 + s2), 0.5 * (u1 + u2))
        r_ref = sr * a[act] + ur - l[act]
        member = inl | (ww * np.abs(r_ref) < tau)
        convex_lb = math.inf
        if holds_best and np.any(member):
            # at the incumbent (a vertex from the descent) the convex part is often exactly minimal:
            # the exact directional-derivative test of plain ROE says so, and then its value is its min
            mi = act[member]
            if mi.size >= 2 and _vertex_descent(d[mi], l[mi], w[mi], sb, best[2]) is None:
                convex_lb = _dot(w[mi], np.abs(r_ref[member]))
        if convex_lb == math.inf and np.any(member):
            # >= its linearisation at the centre (a subgradient), minimised over the box
            mi = act[member]
            sc, uc = 0.5 * (s1 + s2), 0.5 * (u1 + u2)
            r = sc * a[mi] + uc - l[mi]
            g = w[mi] * np.sign(r)
            convex_lb = _dot(w[mi], np.abs(r)) - 0.5 * (
                abs(_dot(g, a[mi])) * (s2 - s1) + abs(float(np.sum(g))) * (u2 - u1)
            )
        excess = float(np.sum(np.maximum(ww[member & ~inl] * np.maximum(-lo, hi)[member & ~inl] - tau, 0.0)))
        convex = (0.0 if convex_lb == math.inf else convex_lb) - excess + float(np.sum(e[~member]))
        lb = base + max(per_point, convex)
        # min with cap: parts of the parent region cut off by a shift range were >= an earlier cap >= cap
        lb = min(lb - slack, cap)
        if lb >= best[0] - stop_eps():
            lb_floor = min(lb_floor, lb)
        else:
            count[1] += 1
            heapq.heappush(heap, (lb, count[1], s1, s2, u1, u2, act, base))

    def bound_tail(sign: float, S: float) -> None:
        """Region ``sign * s >= S``. With ``v = 1/s`` and ``y = u/s``, ``|r_i| = |a_i + y - v l_i| / |v|``
        ``>= S dist(y, {v l_i - a_i : v between 0 and sign/S})``: a :func:`_phi` problem with weights S w."""
        nonlocal lb_floor
        count[0] += 1
        e = sign * l / S
        _, V, err = _phi(np.minimum(0.0, e) - a, np.maximum(0.0, e) - a, S * w, tau)
        lb = float(V.min()) - err - 4.0 * _EPS * _dot(w, (abs_l + S * abs_a))
        if lb >= best[0] - stop_eps():
            lb_floor = min(lb_floor, lb)
        else:
            tails.append((lb, sign, S))

    everyone = np.arange(n)
    bound_box(-S0, 0.0, -math.inf, math.inf, everyone, 0.0)
    bound_box(0.0, S0, -math.inf, math.inf, everyone, 0.0)
    bound_tail(1.0, S0)
    bound_tail(-1.0, S0)

    # The finite boxes go first, best first; a tail (steep lines) is opened only when they are done:
    # with many equal model depths a tail's bound can stay below the optimum, and best-first order
    # would then descend into ever steeper lines before looking at the likely optimum.
    while True:
        if count[0] >= max_nodes:
            certified = False
            break
        if heap and heap[0][0] < best[0] - stop_eps():
            lb, _, s1, s2, u1, u2, act, base = heapq.heappop(heap)
            sm, um = 0.5 * (s1 + s2), 0.5 * (u1 + u2)
            improve(sm, um - sm * c)
            wide_s = (s2 - s1) * a_typ >= u2 - u1  # split the longer side, widths compared in shift units
            if not (s1 < sm < s2 if wide_s else u1 < um < u2):  # float resolution: the bound cannot improve
                certified, lb_floor = False, min(lb_floor, lb)
                continue
            if wide_s:
                bound_box(s1, sm, u1, u2, act, base)
                bound_box(sm, s2, u1, u2, act, base)
            else:
                bound_box(s1, s2, u1, um, act, base)
                bound_box(s1, s2, um, u2, act, base)
            continue
        for x in [x for x in tails if x[0] >= best[0] - stop_eps()]:  # pruned by a better incumbent
            lb_floor = min(lb_floor, x[0])
            tails.remove(x)
        if not tails:
            break
        lb, sign, S = min(tails)
        tails.remove((lb, sign, S))
        if 2.0 * S > S_cap:  # lines steeper than ~1e6 x the data's scale: leave the tail uncertified
            certified, lb_floor = False, min(lb_floor, lb)
            continue
        best_shift(1.5 * sign * S)
        bound_box(min(sign * S, 2 * sign * S), max(sign * S, 2 * sign * S), -math.inf, math.inf, everyone, 0.0)
        bound_tail(sign, 2.0 * S)

    f, s, t = best
    open_lb = [heap[0][0]] if heap else []
    lower = float(min([lb_floor, f, *open_lb, *(x[0] for x in tails)]))
    gap = f - lower
    tol = rel_tol * f + abs_tol
    stats = TruncStats(upper=f, lower=lower, gap=gap, tolerance=tol, certified=certified and gap <= tol, nodes=count[0])
    return s, t, stats


# --------------------------------------------------------------------------------------------------
# public API


def roe(
    model_depth: np.ndarray,
    lidar_depth: np.ndarray,
    weights: np.ndarray | None = None,
    trunc: float | None = None,
    min_points: int = 2,
    start: float | None = None,
) -> AlignResult:
    """Robust scale + shift of model depth ``d`` onto LiDAR depth ``l`` (DVGT's ROE), exact.

    Objective: ``F(s, t) = sum_i w_i |s d_i + t - l_i|`` with ``w_i = 1 / l_i`` by default, on all the
    points given (no subsampling).

    Algorithm (plain, ``trunc=None``): ``F`` is convex and piecewise linear, so its minimum is attained
    at a vertex, a line through two data points. For a fixed point ``m`` the best line through it is a
    weighted median of the slopes ``(l_j - l_m) / (d_j - d_m)`` (weights ``w_j |d_j - d_m|``), and for
    a fixed ``s`` the best shift is a weighted median of ``l_i - s d_i``, which is again a line through
    a data point. Anchor descent: start from the exact scale-only slope, take its best shift's point as
    anchor, rotate about it to the best line (through ``m`` and ``k``), re-optimise the shift (if it
    moves, its point is the next anchor), else test optimality at the vertex with the exact
    directional derivatives (see ``_vertex_descent``): if some ray along the line of a point ``j`` on
    the fit descends, rotate about ``j``. Every step strictly lowers ``F`` and the value after
    rotating about a point is the best over all lines through it, so no anchor repeats and the loop
    ends, on the exact vertex, when no direction descends, which for a convex function is the global
    optimum. Each step is O(N) expected / O(N log N) worst case (weighted medians), O(N) memory;
    measured: 1-12 steps on random and real problems up to 200k points.

    Truncated (``trunc=tau``): ``T(s, t) = sum_i min(tau, w_i |s d_i + t - l_i|)``, non-convex. If
    ``S`` is the inlier set at a global optimum ``p*``, then ``G_S = sum_S w |rho| + tau |not S| >= T``
    everywhere with equality at ``p*``, so ``p*`` minimises the convex ``G_S``, and every minimiser of
    ``G_S`` minimises ``T``; ``G_S`` attains its minimum on a line through two data points. Hence
    ``min T = min over anchors m of min_s T_m(s)`` (lines through ``m``), and each ``T_m`` is a 1-D
    piecewise-linear function minimised exactly by sorting its 3N breakpoints. For
    ``N <= TRUNC_EXACT_MAX`` (1000) every point is an anchor: exact, O(N^2 log N) time, O(N) memory
    per anchor (``gap = 0``).

    Above ``TRUNC_EXACT_MAX`` points: branch and bound over boxes of (scale, shift), certified
    ``T(result) - min T <= TRUNC_REL_TOL * T(result) + TRUNC_ABS_TOL * N * tau`` (1e-6 relative; the
    absolute term, 1e-9 of the all-outlier cost, only matters for near-perfect fits). The certificate
    is returned as ``gap`` (per point). Lines are ``r_i = s a_i + u - l_i``, ``a_i = d_i - c`` (``c`` the
    weighted median of ``d``). The argument, every step a lower or an upper bound:

    * Upper bounds are objective values at actual lines: a local descent from the plain ROE optimum
      (majorise-minimise with exact plain ROE on the current inliers, exact rotations about its two
      defining points), the exact best shift at chosen scales, and the centre of every box split; any
      clear improvement is polished by the same descent, so the incumbent is a line through two points.
    * Regions: ``s`` in ``[-S0, 0]``, ``[0, S0]`` (``S0`` a few times the plain scale and the depth
      ratio) and the two tails ``|s| >= S0``, so every line is in some region.
    * Box ``[s1, s2] x [u1, u2]``: each residual lies in an interval ``R_i``. A point with
      ``w_i dist(0, R_i) >= tau`` costs tau on the box (and on sub-boxes: dropped, counted once); a point
      with ``w_i max |R_i| <= tau`` costs exactly ``w_i |r_i|``, and the sum of those is convex, so it is
      at least its linearisation at the box centre (a subgradient) minimised over the box; every other
      point costs at least ``min(tau, w_i dist(0, R_i))``. The sum is a lower bound; its loss is second
      order in the box size near the optimum, so few splits reach 1e-6.
    * A scale interval with unbounded shift: ``|r_i| >= dist(u, [l_i - max s a_i, l_i - min s a_i])``, so
      ``T >= min_u sum_i min(tau, w_i dist(u, .))``, a 1-D piecewise-linear function minimised exactly by
      sorting its 4N breakpoints; the ``u`` where it is below the incumbent bound the box's shift range.
    * Tail ``sign * s >= S``: with ``v = 1/s``, ``y = u/s``, ``|r_i| = |a_i + y - v l_i| / |v| >= S dist(y,
      {v l_i - a_i : v between 0 and sign/S})``: the same 1-D bound with weights ``S w_i``; an unpruned tail
      is split into ``[S, 2S]`` (a box) and ``s >= 2S``. Tails are opened only after the finite boxes.
    * Best-first: split the box with the lowest bound (its longer side, scale widths times the mean
      ``|a|``) until every bound is >= incumbent - 0.9 x tolerance. Every bound subtracts a worst-case
      bound on its own float rounding.

    Measured: 200-600 boxes, 0.1-0.6 s at N = 20k on random and synthetic image problems
    (``bench/bench_trunc_roe.py``). Not always certifiable within ``TRUNC_MAX_NODES`` boxes or
    ``TRUNC_TAIL_DOUBLINGS`` tail doublings: structureless data (nearly all points outliers, so that
    many lines through two points cost almost the same) or many exactly equal model depths (steep lines
    through such a group are hard to exclude). The result is then the best line found, never worse than
    the local descent, and ``gap`` is the honest (larger) bound.

    ``start`` (plain ROE only): a scale to start the descent from (see :func:`fit`); the same optimum.

    Returns an :class:`AlignResult`; see the module docstring for degenerate results.
    """
    try:
        d, l, w = _prepare(model_depth, lidar_depth, weights, min_points, need_affine=True)
    except _Degenerate as e:
        return _degenerate(e.reason, e.points)
    if trunc is not None:
        tau = float(trunc)
        if not (np.isfinite(tau) and tau > 0):
            raise ValueError(f"roe: trunc must be a positive finite number, got {trunc!r}")
        s, t, gap = _roe_trunc(d, l, w, tau)
        return _finish(s, t, d, l, w, tau, gap=gap / d.size)
    s, t, _ = _roe_plain(d, l, w, start=start)
    return _finish(s, t, d, l, w, None, gap=0.0)


def scale_only(
    model_depth: np.ndarray, lidar_depth: np.ndarray, weights: np.ndarray | None = None, min_points: int = 1
) -> AlignResult:
    """``min_s sum_i w_i |s d_i - l_i|`` exactly: the weighted median of ``l_i / d_i`` with weights ``w_i |d_i|``.

    Shift is 0. Degenerate when every ``d_i = 0`` or the optimum has ``s <= 0``.
    """
    try:
        d, l, w = _prepare(model_depth, lidar_depth, weights, min_points, need_affine=False)
    except _Degenerate as e:
        return _degenerate(e.reason, e.points)
    c = w * np.abs(d)
    if not np.any(c > 0):
        return _degenerate("model depth is 0 at every point: scale is not determined", d.size)
    q = np.divide(l, d, out=np.zeros_like(l), where=d != 0)
    s = float(q[_wmedian_index(q, c)])
    return _finish(s, 0.0, d, l, w, None)


def least_squares(
    model_depth: np.ndarray, lidar_depth: np.ndarray, weights: np.ndarray | None = None, min_points: int = 2
) -> AlignResult:
    """Weighted least squares ``min_{s,t} sum_i w_i (s d_i + t - l_i)^2`` (default ``w = 1 / l``), closed form.

    Centred normal equations (weighted means first) avoid the cancellation of the raw 2x2 system.
    ``residual`` is the mean weighted *absolute* residual, as for :func:`roe`, so results compare.
    """
    try:
        d, l, w = _prepare(model_depth, lidar_depth, weights, min_points, need_affine=True)
    except _Degenerate as e:
        return _degenerate(e.reason, e.points)
    W = float(np.sum(w))
    dm = float(np.sum(w * d)) / W
    lm = float(np.sum(w * l)) / W
    dc = d - dm
    var = float(np.sum(w * dc * dc))
    if not var > 0:
        return _degenerate("constant model depth: scale and shift are not determined", d.size)
    s = float(np.sum(w * dc * (l - lm))) / var
    t = lm - s * dm
    return _finish(s, t, d, l, w, None)


@functools.lru_cache(maxsize=16)
def _pair_indices(n: int, pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The seeded point pairs of :func:`_pair_lines` for ``n`` points (cached: the eight split fits of
    an image all have the same ``n``, and seeding a generator costs more than the draws)."""
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, pairs)
    j = rng.integers(0, n, pairs)
    i.flags.writeable = False
    j.flags.writeable = False
    return i, j


def _pair_lines(d: np.ndarray, l: np.ndarray, pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Lines ``(s, t)`` with ``s > 0`` through ``pairs`` seeded random point pairs (a function of ``N`` only)."""
    i, j = _pair_indices(d.size, int(pairs), int(seed))
    dd = d[j] - d[i]
    ok = dd != 0
    s = np.divide(l[j] - l[i], dd, out=np.zeros_like(dd), where=ok)
    keep = ok & (s > 0) & np.isfinite(s)
    s = s[keep]
    return s, l[i][keep] - s * d[i][keep]


def _trunc_objectives(
    s: np.ndarray, t: np.ndarray, d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float
) -> np.ndarray:
    """``T(s_k, t_k)`` for many lines at once, in float32 (a search for a start: the caller re-evaluates
    the one it picks in float64), chunked so memory stays ~ 2 MB."""
    out = np.empty(s.size)
    dw = (w * d).astype(np.float32)[None, :]
    ww = w.astype(np.float32)[None, :]
    lw = (w * l).astype(np.float32)[None, :]
    chunk = max(1, 500_000 // max(d.size, 1))
    for c0 in range(0, s.size, chunk):
        sk = s[c0 : c0 + chunk, None].astype(np.float32)
        tk = t[c0 : c0 + chunk, None].astype(np.float32)
        e = sk * dw
        e += tk * ww
        e -= lw
        np.abs(e, out=e)
        np.minimum(e, np.float32(tau), out=e)
        out[c0 : c0 + sk.shape[0]] = e.sum(axis=1, dtype=np.float64)
    return out


def quartiles(x: np.ndarray) -> tuple[float, float]:
    """``np.percentile(x, [25, 75])`` of a 1-D float64 array without NaN, bitwise (the same order
    statistics by one ``np.partition`` and numpy's linear-interpolation formula), in a tenth of the
    time (numpy's general path costs ~100-200 us per call on a few thousand points)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.size
    if n == 0:
        raise ValueError("quartiles of an empty array")
    if n == 1:
        return float(x[0]), float(x[0])
    out = []
    idx = []
    for q in (0.25, 0.75):
        v = n * q + (1.0 - q) - 1.0  # numpy's virtual index for method "linear" (alpha = beta = 1)
        lo = int(math.floor(v))
        idx.append((lo, min(lo + 1, n - 1), v - lo))
    part = np.partition(x, sorted({k for i in idx for k in i[:2]}))
    for lo, hi, g in idx:
        a, b = part[lo], part[hi]
        diff = b - a
        out.append(float(b - diff * (1.0 - g)) if g >= 0.5 else float(a + diff * g))
    return out[0], out[1]


def median(x: np.ndarray) -> float:
    """``np.median(x)`` of a 1-D float64 array without NaN, bitwise, by one ``np.partition``."""
    x = np.asarray(x, dtype=np.float64)
    n = x.size
    if n == 0:
        raise ValueError("median of an empty array")
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, [k - 1, k])
    return float((part[k - 1] + part[k]) / 2.0)


def _flat(s: float, t: float, d: np.ndarray, l: np.ndarray) -> bool:
    """Whether the line ``s d + t`` is much flatter than the LiDAR over the points (IQR ratio below
    ``ROBUST_FLAT``): the signature of a fit pulled by leverage points."""
    ql = quartiles(l)
    qd = quartiles(d)
    return bool(abs(s) * (qd[1] - qd[0]) < ROBUST_FLAT * (ql[1] - ql[0]))


def _mm_descent(
    d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float, s: float, t: float, f: float, min_points: int
) -> tuple[float, float]:
    """Majorise-minimise for ``T`` from ``(s, t)`` (value ``f``): exact plain ROE on the inliers
    ``w |r| < tau`` lowers ``T`` (``G_S >= T``, equal at the current line); stops when the inlier set
    repeats, ``T`` stops falling, or fewer than ``min_points`` (or constant model depths) remain."""
    seen: set[bytes] = set()
    for _ in range(ROBUST_MAX_STEPS):
        inl = w * np.abs(s * d + t - l) < tau
        key = np.packbits(inl).tobytes()
        if key in seen or np.count_nonzero(inl) < max(2, min_points):
            break
        seen.add(key)
        di = d[inl]
        if np.all(di == di[0]):
            break
        s1, t1, _ = _roe_plain(di, l[inl], w[inl], start=s)  # warm start: the same optimum
        f1 = _objective(s1, t1, d, l, w, tau)
        if not f1 < f * (1.0 - 1e-14):
            break
        f, s, t = f1, s1, t1
    return s, t


def roe_robust(
    model_depth: np.ndarray,
    lidar_depth: np.ndarray,
    weights: np.ndarray | None = None,
    tau: float = ROBUST_TAU,
    min_points: int = 2,
    pairs: int = ROBUST_PAIRS,
    start: float | None = None,
) -> AlignResult:
    """Scale + shift that resists gross model-depth outliers: truncated ROE at ``tau``, solved cheaply.

    Objective: ``T(s, t) = sum_i min(tau, w_i |s d_i + t - l_i|)`` (``w = 1 / l`` by default, so ``tau`` bounds
    the relative residual; ``ROBUST_TAU = 1.0``), the same as :func:`roe` with ``trunc=tau``. Why: plain
    ROE is robust to wrong LiDAR depths but not to wrong *model* depths far out in ``d`` (leverage
    points): 5 % of the pixels with model depth > 100 m pull the weighted-L1 optimum to a flat plane
    (scale ~0.01). Each such point costs at most ``tau`` here, so the fit follows the other 95 %.
    ``tau = 1`` caps only points off by more than 100 %: below it the objective is plain ROE's, so a
    structural model error (a region wrong by 20-80 %) is not traded for inliers and still shows in the
    depth metrics, as with plain ROE (smaller ``tau`` let the fit chase the largest consistent subset:
    measured in ``bench/bench_align_robust.py``). Up to ~30 % far-depth outliers are resisted; with
    more, the flat plane is the optimum of ``T`` too (and ``alignment_collapse`` rejects it).

    Solver (deterministic, not certified; :func:`roe` with ``trunc`` is the certified one):

    1. the exact plain ROE optimum. If no point lies beyond ``tau`` there and its line is not flat
       against the LiDAR (IQR of ``s d + t`` at least ``ROBUST_FLAT`` = 0.5 of the LiDAR's IQR: a
       leverage collapse can keep every residual below 100 % when the LiDAR depths span a few x), it
       is the result, a fixed point of step 3: the common case costs one plain solve.
    2. else candidates: the lines through ``pairs`` (64) seeded random point pairs (seed fixed: the
       pairs depend only on N), ``T`` evaluated in float32; the best, if below plain ROE's ``T``
       (re-evaluated in float64), starts;
    3. majorise-minimise descent: exact plain ROE on the current inliers ``w |r| < tau`` lowers ``T``
       (``sum_S w |r| + tau |not S| >= T`` with equality at the current line), until the inlier set
       repeats or ``T`` stops falling (at most ``ROBUST_MAX_STEPS``).

    With 95 % inliers a random pair is two inliers with probability 0.9, so a start in the right basin
    is all but certain (with 50 %: 0.25 per pair, 1 - 1e-8 over 64). Measured
    (``bench/bench_align_robust.py``): equal to the certified truncated optimum on the constructed
    outlier cases; on clean images it returns plain ROE's optimum at the cost of one plain solve and
    64 x N residuals.

    ``residual`` is the mean truncated residual ``T / points`` (as for :func:`roe` with ``trunc``);
    ``gap`` is ``None`` (no certificate). Degenerate input as for :func:`roe`; an optimum with
    ``s <= 0`` is degenerate.
    """
    try:
        d, l, w = _prepare(model_depth, lidar_depth, weights, min_points, need_affine=True)
    except _Degenerate as e:
        return _degenerate(e.reason, e.points)
    tau = float(tau)
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"roe_robust: tau must be a positive finite number, got {tau!r}")
    s, t, _ = _roe_plain(d, l, w, start=start)
    e = w * np.abs(s * d + t - l)
    if not np.any(e >= tau) and not _flat(s, t, d, l):
        # Every point within tau of plain ROE's line (a fixed point of the descent below) and the line
        # follows the LiDAR's structure (no leverage collapse): plain ROE's optimum is the result.
        return _finish(s, t, d, l, w, tau)
    f = float(np.sum(np.minimum(e, tau)))
    ps, pt = _pair_lines(d, l, int(pairs), ROBUST_SEED)
    if ps.size:
        vals = _trunc_objectives(ps, pt, d, l, w, tau)
        k = int(np.argmin(vals))
        if vals[k] < f:
            # the search ran in float32: re-evaluate the chosen start exactly
            f1 = _objective(float(ps[k]), float(pt[k]), d, l, w, tau)
            if f1 < f:
                f, s, t = f1, float(ps[k]), float(pt[k])
    s, t = _mm_descent(d, l, w, tau, s, t, f, min_points)
    return _finish(s, t, d, l, w, tau)


def fitter(method: str = "roe_robust", trunc: float | None = None, min_points: int = 2) -> Callable[..., AlignResult]:
    """:func:`fit` with the ``[align]`` settings bound: ``fitter(...)(model_depth, lidar_depth)``
    (what the pipeline, the metrics' split fits, ``labelgen upgrade`` and the benchmarks call)."""
    return functools.partial(fit, method=method, trunc=trunc or None, min_points=int(min_points))


def fit(
    model_depth: np.ndarray,
    lidar_depth: np.ndarray,
    method: str = "roe_robust",
    trunc: float | None = None,
    min_points: int = 2,
    start: float | None = None,
) -> AlignResult:
    """The alignment ``[align] method`` names, on the given points (what the pipeline, the per-image
    split fits of :mod:`labelgen.filters.metrics` and ``labelgen upgrade`` all call).

    * ``roe_robust`` (default): :func:`roe_robust` with ``tau = trunc`` (``None``/0: ``ROBUST_TAU``);
    * ``roe``: :func:`roe` (DVGT's plain ROE; ``trunc`` > 0: the certified truncated variant);
    * ``scale_only``: :func:`scale_only`; ``least_squares``: :func:`least_squares`.

    ``start``: a scale near the optimum (e.g. the fit on a superset of the points, as the split fits
    pass) to start plain ROE's exact descent from: the same result in fewer steps (``roe_robust`` and
    plain ``roe``; the other methods and truncated ``roe`` ignore it).
    """
    if method == "roe_robust":
        return roe_robust(model_depth, lidar_depth, tau=trunc or ROBUST_TAU, min_points=min_points, start=start)
    if method == "roe":
        return roe(model_depth, lidar_depth, trunc=trunc or None, min_points=min_points, start=start)
    if method == "scale_only":
        return scale_only(model_depth, lidar_depth)
    if method == "least_squares":
        return least_squares(model_depth, lidar_depth)
    raise ValueError(f"align: unknown method {method!r}; methods: {', '.join(METHODS)}")
