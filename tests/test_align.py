"""Tests of labelgen.align: exact ROE, truncated ROE, scale-only, least squares, degenerate input.

References are independent of the solver: brute force over every candidate vertex (all point pairs
for the plain objective, all pairs of kink lines for the truncated one), scipy's LP solver (HiGHS)
for the L1 problem, and numpy's lstsq for least squares.
"""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth: the notation of the DVGT paper and of the docs)

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import linprog

import labelgen.align as align
from labelgen.align import AlignResult, least_squares, roe, roe_objective, scale_only


def _problem(rng: np.random.Generator, n: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Model depth d and LiDAR depth l (> 0) of one synthetic alignment problem."""
    d = rng.uniform(1.0, 60.0, n)
    if kind == "affine_noise":
        l = 1.7 * d + 2.0 + rng.normal(0.0, 1.5, n)
    elif kind == "outliers":
        l = 0.8 * d + 4.0 + rng.normal(0.0, 0.5, n)
        out = rng.random(n) < 0.25
        l[out] = rng.uniform(1.0, 90.0, out.sum())
    elif kind == "uniform":
        l = rng.uniform(1.0, 90.0, n)
    elif kind == "quantized":  # many exact ties and collinear points
        d = np.round(d / 5.0) * 5.0 + 1.0
        l = np.round(2.0 * d + rng.normal(0.0, 3.0, n))
    else:
        raise AssertionError(kind)
    return d, np.abs(l) + 0.5


def _brute_plain(d: np.ndarray, l: np.ndarray, w: np.ndarray) -> float:
    """Minimum of sum w|s d + t - l| over every line through two points with distinct d."""
    i, j = np.triu_indices(d.size, 1)
    ok = d[i] != d[j]
    i, j = i[ok], j[ok]
    s = (l[i] - l[j]) / (d[i] - d[j])
    t = l[i] - s * d[i]
    best = math.inf
    for k in range(0, s.size, 4000):
        F = np.abs(s[k : k + 4000, None] * d[None, :] + t[k : k + 4000, None] - l[None, :]) @ w
        best = min(best, float(F.min()))
    return best


def _brute_trunc(d: np.ndarray, l: np.ndarray, w: np.ndarray, tau: float) -> float:
    """Minimum of sum min(tau, w|s d + t - l|) over every vertex of the arrangement of all 3N kink
    lines (residual 0 and +-tau/w): the objective is linear on each cell, so this is the optimum."""
    n = d.size
    L = np.concatenate([l, l + tau / w, l - tau / w])
    D = np.tile(d, 3)
    i, j = np.triu_indices(3 * n, 1)
    ok = D[i] != D[j]
    i, j = i[ok], j[ok]
    s = (L[i] - L[j]) / (D[i] - D[j])
    t = L[i] - s * D[i]
    best = math.inf
    for k in range(0, s.size, 8000):
        e = np.abs(s[k : k + 8000, None] * d[None, :] + t[k : k + 8000, None] - l[None, :]) * w[None, :]
        best = min(best, float(np.minimum(tau, e).sum(axis=1).min()))
    return best


def _lp_l1(d: np.ndarray, l: np.ndarray, w: np.ndarray, with_shift: bool = True) -> float:
    """Optimal value of the weighted L1 fit as a linear program (HiGHS): min sum w u, |s d + t - l| <= u."""
    n = d.size
    nv = 2 + n
    c = np.concatenate([[0.0, 0.0], w])
    A_pos = np.zeros((n, nv))
    A_pos[:, 0], A_pos[:, 1] = d, 1.0
    A_pos[np.arange(n), 2 + np.arange(n)] = -1.0
    A_neg = -A_pos.copy()
    A_neg[np.arange(n), 2 + np.arange(n)] = -1.0
    bounds = [(None, None), (None, None) if with_shift else (0.0, 0.0)] + [(0.0, None)] * n
    res = linprog(c, A_ub=np.vstack([A_pos, A_neg]), b_ub=np.concatenate([l, -l]), bounds=bounds, method="highs")
    assert res.status == 0, res.message
    return float(res.fun)


# ------------------------------------------------------------------------------------------------
# plain ROE


@pytest.mark.parametrize("kind", ["affine_noise", "outliers", "uniform", "quantized"])
def test_roe_matches_brute_force_on_random_problems(kind: str) -> None:
    rng = np.random.default_rng({"affine_noise": 1, "outliers": 2, "uniform": 3, "quantized": 4}[kind])
    sizes = [2, 3, 4, 5, 7, 10, 20, 50, 100, 300] + list(rng.integers(2, 300, 10))
    for n in sizes:
        d, l = _problem(rng, int(n), kind)
        if np.all(d == d[0]):
            continue
        best = _brute_plain(d, l, 1.0 / l)
        s, t, _ = align._roe_plain(d, l, 1.0 / l)
        got = roe_objective(s, t, d, l)
        assert got <= best * (1 + 1e-9) + 1e-12, (kind, n, got, best)
        r = roe(d, l)
        if r.degenerate:  # only legitimate when the optimum has s <= 0 (possible for "uniform")
            assert s <= 0 and "<= 0" in r.reason, (kind, n, r)
            continue
        assert (r.scale, r.shift) == (s, t)
        assert r.points == n
        assert r.residual == pytest.approx(got / n, rel=1e-12)


def test_roe_matches_linear_program_on_two_thousand_points() -> None:
    rng = np.random.default_rng(7)
    d, l = _problem(rng, 2000, "outliers")
    r = roe(d, l)
    assert not r.degenerate
    assert roe_objective(r.scale, r.shift, d, l) == pytest.approx(_lp_l1(d, l, 1.0 / l), rel=1e-9)


def test_roe_returns_an_exact_vertex_through_two_points() -> None:
    rng = np.random.default_rng(8)
    d, l = _problem(rng, 500, "affine_noise")
    r = roe(d, l)
    rel = np.abs(r.scale * d + r.shift - l) / l
    assert np.sum(rel < 1e-12) >= 2


def test_roe_default_weights_are_inverse_lidar_depth() -> None:
    rng = np.random.default_rng(9)
    d, l = _problem(rng, 200, "outliers")
    default = roe(d, l)
    explicit = roe(d, l, weights=1.0 / l)
    assert (default.scale, default.shift) == (explicit.scale, explicit.shift)
    unweighted = roe(d, l, weights=np.ones_like(l))
    # unit weights solve a different problem: it is optimal there and not better under 1/l
    assert roe_objective(unweighted.scale, unweighted.shift, d, l) >= roe_objective(default.scale, default.shift, d, l)
    assert roe_objective(unweighted.scale, unweighted.shift, d, l, np.ones_like(l)) == pytest.approx(
        _brute_plain(d, l, np.ones_like(l)), rel=1e-9
    )
    assert default.scale != unweighted.scale


def test_roe_accepts_float32_and_computes_in_float64() -> None:
    rng = np.random.default_rng(10)
    d, l = _problem(rng, 300, "affine_noise")
    d32, l32 = d.astype(np.float32), l.astype(np.float32)
    r = roe(d32, l32)
    d64, l64 = d32.astype(np.float64), l32.astype(np.float64)
    assert isinstance(r.scale, float)
    assert roe_objective(r.scale, r.shift, d64, l64) == pytest.approx(_brute_plain(d64, l64, 1 / l64), rel=1e-9)


def test_zero_weight_points_are_ignored() -> None:
    rng = np.random.default_rng(11)
    d, l = _problem(rng, 200, "outliers")
    w = 1.0 / l
    w[::3] = 0.0
    r = roe(d, l, weights=w)
    keep = w > 0
    sub = roe(d[keep], l[keep])
    assert r.points == int(keep.sum())
    assert roe_objective(r.scale, r.shift, d, l, w) == pytest.approx(
        roe_objective(sub.scale, sub.shift, d[keep], l[keep]), rel=1e-12
    )


def test_roe_recovers_noise_free_affine_map_on_200k_points() -> None:
    rng = np.random.default_rng(12)
    d = rng.uniform(0.5, 80.0, 200_000)
    l = 2.5 * d - 1.2 + 3.0  # strictly positive
    r = roe(d.astype(np.float64), l)
    assert not r.degenerate
    assert r.scale == pytest.approx(2.5, rel=1e-12)
    assert r.shift == pytest.approx(1.8, abs=1e-10)
    assert r.residual < 1e-12
    assert r.points == 200_000


def test_roe_is_robust_to_a_minority_of_gross_outliers_on_200k_points() -> None:
    rng = np.random.default_rng(13)
    d = rng.uniform(2.0, 60.0, 200_000)
    l = 1.3 * d + 0.7
    out = rng.random(d.size) < 0.1
    l[out] = l[out] * rng.uniform(1.5, 3.0, out.sum())  # see-through: farther surfaces
    r = roe(d, l)
    # exact L1 with 10% one-sided outliers keeps the inlier line
    assert r.scale == pytest.approx(1.3, rel=1e-9)
    assert r.shift == pytest.approx(0.7, abs=1e-8)


# ------------------------------------------------------------------------------------------------
# degenerate input


@pytest.mark.parametrize(
    ("d", "l", "w", "min_points", "reason_part"),
    [
        ([], [], None, 2, "no points"),
        ([3.0], [4.0], None, 2, "fewer than min_points"),
        ([2.0, 2.0, 2.0], [5.0, 5.0, 5.0], None, 2, "identical"),
        ([2.0, 2.0, 2.0], [5.0, 6.0, 7.0], None, 2, "constant model depth"),
        ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0], 2, "no points with positive weight"),
        ([1.0, 2.0, 3.0], [1.0, np.nan, 3.0], None, 2, "non-finite"),
        ([1.0, np.inf, 3.0], [1.0, 2.0, 3.0], None, 2, "non-finite"),
        ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.0, np.nan, 1.0], 2, "non-finite weights"),
        ([1.0, 2.0, 3.0], [1.0, 0.0, 3.0], None, 2, "LiDAR depth <= 0"),
        ([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.0, -1.0, 1.0], 2, "negative weights"),
        ([1.0, 2.0, 1.0, 2.0], [1.0, 2.0, 1.0, 2.0], None, 3, "2 distinct points"),
        ([1.0, 2.0, 3.0, 4.0], [8.0, 6.0, 4.0, 2.0], None, 2, "<= 0"),
    ],
)
def test_degenerate_input_is_flagged_not_raised(d, l, w, min_points, reason_part) -> None:
    r = roe(
        np.asarray(d, float), np.asarray(l, float), None if w is None else np.asarray(w, float), min_points=min_points
    )
    assert r.degenerate
    assert reason_part in r.reason
    assert (r.scale, r.shift) == (1.0, 0.0)
    assert math.isnan(r.residual)


def test_negative_slope_data_is_degenerate_for_every_solver() -> None:
    rng = np.random.default_rng(14)
    d = rng.uniform(1.0, 50.0, 400)
    l = 80.0 - 1.2 * d + rng.normal(0.0, 0.3, d.size)
    for r in (roe(d, l), roe(d, l, trunc=0.1), least_squares(d, l), scale_only(-d, l)):
        assert r.degenerate and "<= 0" in r.reason


def test_truncated_degenerate_input_is_flagged() -> None:
    assert roe(np.array([2.0, 2.0]), np.array([3.0, 4.0]), trunc=0.1).degenerate
    assert roe(np.array([1.0, np.nan]), np.array([3.0, 4.0]), trunc=0.1).degenerate


def test_programming_errors_raise_with_a_clear_message() -> None:
    with pytest.raises(ValueError, match="equal length"):
        roe(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="1-D"):
        roe(np.ones((2, 2)), np.ones((2, 2)))
    with pytest.raises(ValueError, match="weights must have the shape"):
        roe(np.ones(3), np.ones(3), weights=np.ones(2))
    with pytest.raises(ValueError, match="trunc must be a positive"):
        roe(np.arange(1.0, 4.0), np.arange(1.0, 4.0), trunc=0.0)


# ------------------------------------------------------------------------------------------------
# scale-only and least squares


def test_scale_only_matches_brute_force_over_ratios_and_linear_program() -> None:
    rng = np.random.default_rng(15)
    for n in [1, 2, 3, 10, 101, 500, 6000]:
        d, l = _problem(rng, n, "outliers")
        w = rng.uniform(0.1, 2.0, n)
        r = scale_only(d, l, weights=w)
        cand = l / d
        F = np.abs(cand[:, None] * d[None, :] - l[None, :]) @ w if n <= 500 else None
        got = roe_objective(r.scale, 0.0, d, l, w)
        if F is not None:
            assert got == pytest.approx(float(F.min()), rel=1e-12)
        if n <= 500:
            assert got == pytest.approx(_lp_l1(d, l, w, with_shift=False), rel=1e-9)
        assert r.shift == 0.0 and r.points == n


def test_scale_only_default_weights_give_median_of_ratios_weighted_by_d_over_l() -> None:
    d = np.array([1.0, 2.0, 4.0])
    l = np.array([2.0, 2.0, 2.0])
    # ratios 2, 1, 0.5 with weights d/l = 0.5, 1, 2 (total 3.5): the weighted median is 0.5
    assert scale_only(d, l).scale == 0.5


def test_least_squares_matches_numpy_lstsq() -> None:
    rng = np.random.default_rng(16)
    for kind in ["affine_noise", "outliers"]:
        d, l = _problem(rng, 1000, kind)
        for w in (None, rng.uniform(0.1, 3.0, d.size)):
            r = least_squares(d, l, weights=w)
            ww = 1.0 / l if w is None else w
            sw = np.sqrt(ww)
            (s, t), *_ = np.linalg.lstsq(np.stack([d * sw, sw], axis=1), l * sw, rcond=None)
            assert r.scale == pytest.approx(s, rel=1e-10)
            assert r.shift == pytest.approx(t, rel=1e-8, abs=1e-9)
            assert r.residual == pytest.approx(roe_objective(s, t, d, l, ww) / d.size, rel=1e-8)


def test_roe_never_worse_than_least_squares_or_scale_only_under_its_objective() -> None:
    rng = np.random.default_rng(17)
    d, l = _problem(rng, 3000, "outliers")
    f = roe(d, l)
    for other in (least_squares(d, l), scale_only(d, l)):
        assert roe_objective(f.scale, f.shift, d, l) <= roe_objective(other.scale, other.shift, d, l)


# ------------------------------------------------------------------------------------------------
# truncated ROE


def _outlier_problem(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    d = rng.uniform(1.0, 50.0, n)
    l = 2.0 * d + 3.0 + rng.normal(0.0, 1.0, n)
    out = rng.random(n) < rng.uniform(0.0, 0.4)
    l[out] = l[out] * rng.uniform(1.3, 3.0, out.sum())
    return d, np.abs(l) + 0.5, float(rng.choice([0.02, 0.05, 0.1, 0.3]))


def test_truncated_roe_matches_brute_force_over_all_vertex_pairs() -> None:
    rng = np.random.default_rng(18)
    for n in [2, 3, 4, 6, 10, 25, 60, 120, 200] + list(rng.integers(2, 200, 6)):
        d, l, tau = _outlier_problem(rng, int(n))
        best = _brute_trunc(d, l, 1.0 / l, tau)
        # the solver itself (the public wrapper turns an optimum with s <= 0 into a degenerate result)
        s, t, gap = align._roe_trunc(d, l, 1.0 / l, tau)
        assert gap == 0.0
        got = roe_objective(s, t, d, l, trunc=tau)
        assert got <= best * (1 + 1e-9) + 1e-12, (n, tau, got, best)
        r = roe(d, l, trunc=tau)
        if r.degenerate:
            assert s <= 0 and "<= 0" in r.reason
        else:
            assert (r.scale, r.shift) == (s, t)
            assert r.residual == pytest.approx(got / n, rel=1e-12)


def test_certified_branch_and_bound_matches_brute_force_on_problems_with_outliers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # force the large-N path (branch and bound) on problems small enough for brute force
    monkeypatch.setattr(align, "TRUNC_EXACT_MAX", 0)
    rng = np.random.default_rng(19)
    for n in [5, 12, 40, 90, 150, 200] + list(rng.integers(20, 200, 4)):
        d, l, tau = _outlier_problem(rng, int(n))
        w = (1.0 if n % 2 else rng.uniform(0.5, 2.0, int(n))) / l  # default and arbitrary (relative) weights
        best = _brute_trunc(d, l, w, tau)
        s, t, st = align._roe_trunc_bnb(d, l, w, tau)
        got = roe_objective(s, t, d, l, w, trunc=tau)
        assert st.certified, (n, tau, st)
        assert got - best <= 1e-6 * best, (n, tau, got, best)
        assert st.lower <= best * (1 + 1e-12)  # the certificate's lower bound is a true lower bound
        assert got - best <= st.gap + 1e-12 * best
        assert st.upper == pytest.approx(got, rel=1e-12)
        r = roe(d, l, weights=w, trunc=tau)  # the public path reports the certificate per point
        if not r.degenerate:
            assert (r.scale, r.shift) == (s, t)
            assert r.gap == pytest.approx(st.gap / n, rel=1e-12)
            assert r.residual - best / n <= r.gap + 1e-12


def test_branch_and_bound_gap_is_honest_when_it_cannot_certify() -> None:
    # structureless data, tiny tau, exactly repeated model depths, and a starved node budget: the
    # solver may give up, but its lower bound must still be below the true optimum
    rng = np.random.default_rng(22)
    gave_up = 0
    for k in range(8):
        n = int(rng.integers(20, 90))
        d, l = _problem(rng, n, ["uniform", "quantized"][k % 2])
        if np.all(d == d[0]):
            continue
        w, tau = 1.0 / l, float(rng.choice([0.02, 0.1]))
        best = _brute_trunc(d, l, w, tau)
        s, t, st = align._roe_trunc_bnb(d, l, w, tau, max_nodes=60)
        got = roe_objective(s, t, d, l, w, trunc=tau)
        assert st.lower <= best * (1 + 1e-12)
        assert got - best <= st.gap + 1e-12 * best
        assert st.certified == (st.gap <= st.tolerance and st.nodes < 60)
        gave_up += not st.certified
    assert gave_up > 0  # the budget is small enough that the uncertified branch is exercised


def test_one_dimensional_bound_equals_direct_evaluation_at_every_breakpoint() -> None:
    rng = np.random.default_rng(23)
    n, tau = 300, 0.3
    p = rng.uniform(-5, 5, n)
    q = p + rng.uniform(0, 2, n) * (rng.random(n) < 0.7)  # some degenerate intervals p == q
    wt = rng.uniform(0.05, 3.0, n)
    xs, V, err = align._phi(p, q, wt, tau)
    direct = np.minimum(
        tau, wt[None, :] * np.maximum(np.maximum(p[None, :] - xs[:, None], xs[:, None] - q[None, :]), 0)
    )
    np.testing.assert_allclose(V, direct.sum(axis=1), rtol=0, atol=1e-10)
    assert 0 < err < 1e-9
    # between breakpoints the function is linear, so the minimum over a fine grid is not below min(V)
    grid = np.linspace(xs[0] - 1, xs[-1] + 1, 20001)
    on_grid = np.minimum(
        tau, wt[None, :] * np.maximum(np.maximum(p[None, :] - grid[:, None], grid[:, None] - q[None, :]), 0)
    )
    assert on_grid.sum(axis=1).min() >= V.min() - 1e-10


def test_certified_path_finds_negative_scale_optimum_and_roe_flags_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(align, "TRUNC_EXACT_MAX", 0)
    rng = np.random.default_rng(24)
    d = rng.uniform(1.0, 50.0, 120)
    l = 80.0 - 1.2 * d + rng.normal(0.0, 0.3, d.size)
    s, t, st = align._roe_trunc_bnb(d, l, 1.0 / l, 0.1)
    assert st.certified and s < 0
    assert roe_objective(s, t, d, l, trunc=0.1) <= _brute_trunc(d, l, 1.0 / l, 0.1) * (1 + 1e-6)
    r = roe(d, l, trunc=0.1)
    assert r.degenerate and "<= 0" in r.reason


def test_truncated_with_huge_threshold_equals_plain_roe() -> None:
    rng = np.random.default_rng(20)
    d, l = _problem(rng, 150, "outliers")
    plain = roe(d, l)
    tr = roe(d, l, trunc=1e6)
    assert roe_objective(tr.scale, tr.shift, d, l) == pytest.approx(
        roe_objective(plain.scale, plain.shift, d, l), rel=1e-9
    )


def test_truncated_roe_ignores_see_through_outliers_that_bias_plain_roe() -> None:
    rng = np.random.default_rng(21)
    n = 3000  # above TRUNC_EXACT_MAX: exercises the large-N path on realistic data
    d = rng.uniform(2.0, 40.0, n)
    l = 1.5 * d + 1.0 + rng.normal(0.0, 0.02, n) * d
    out = rng.random(n) < 0.45
    l[out] = 1.5 * d[out] + 1.0 + rng.uniform(10.0, 40.0, out.sum())  # background seen through gaps
    plain = roe(d, l)
    tr = roe(d, l, trunc=0.1)
    assert abs(tr.scale - 1.5) < 0.02 and abs(tr.shift - 1.0) < 0.2
    assert abs(plain.scale - 1.5) > abs(tr.scale - 1.5)
    assert isinstance(tr, AlignResult)
    # certified: within 1e-6 (relative) of the global optimum of the truncated objective
    assert 0.0 <= tr.gap <= 1e-6 * tr.residual + 1e-9 * 0.1
    assert plain.gap == 0.0 and least_squares(d, l).gap is None


def test_fit_dispatches_to_the_method_of_align_config() -> None:
    from labelgen.align import METHODS, fit, least_squares, roe_robust, scale_only

    rng = np.random.default_rng(3)
    l = rng.uniform(2, 40, 500)
    d = (l - 1) / 1.4 * (1 + rng.normal(0, 0.02, l.size))
    assert METHODS[0] == "roe_robust"
    assert fit(d, l) == roe_robust(d, l)
    assert fit(d, l, "roe", trunc=0.3) == roe(d, l, trunc=0.3)
    assert fit(d, l, "roe") == roe(d, l)
    assert fit(d, l, "scale_only") == scale_only(d, l) and fit(d, l, "least_squares") == least_squares(d, l)
    with pytest.raises(ValueError, match="unknown method"):
        fit(d, l, "ransac")


@pytest.mark.parametrize("share", [0.0, 0.05, 0.2])
def test_roe_robust_reaches_the_certified_truncated_optimum_and_never_exceeds_plain_roe(share: float) -> None:
    from labelgen.align import ROBUST_TAU, roe_objective, roe_robust

    for seed in range(4):
        rng = np.random.default_rng(seed)
        n = 3000
        l = np.exp(rng.uniform(np.log(3), np.log(60), n))
        d = (l - 1.0) / 1.3 * (1 + rng.normal(0, 0.03, n))
        k = int(share * n)
        d[:k] = rng.uniform(100, 300, k)  # far-depth model outliers (leverage points)
        l[:k] = rng.uniform(5, 9, k)
        rob = roe_robust(d, l)
        cert = roe(d, l, trunc=ROBUST_TAU)
        plain = roe(d, l)
        t_rob = roe_objective(rob.scale, rob.shift, d, l, trunc=ROBUST_TAU)
        t_cert = roe_objective(cert.scale, cert.shift, d, l, trunc=ROBUST_TAU)
        t_plain = roe_objective(plain.scale, plain.shift, d, l, trunc=ROBUST_TAU)
        assert t_rob <= t_plain * (1 + 1e-12)
        assert t_rob <= t_cert * (1 + 1e-6) + cert.gap * n  # within the certificate of the optimum
        assert rob.residual == pytest.approx(t_rob / n)
