"""The compiled alignment (labelgen._kernels' ROE kernels, the warm-started split fits, the fast
quartiles) against the numpy reference it replaced: the same results, to rounding."""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth)

from __future__ import annotations

import inspect

import numpy as np
import pytest

from labelgen import _kernels, align
from labelgen.filters import metrics as M


def problem(n: int, seed: int, outliers: float = 0.0, noise: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Model depth ``d`` (an affine map of the LiDAR depth plus relative noise) and LiDAR depth ``l``;
    a share ``outliers`` of the model depths far away (the leverage points roe_robust resists)."""
    rng = np.random.default_rng(seed)
    l = rng.uniform(2.0, 60.0, n)
    d = (l - 0.7) / 1.9 * (1 + noise * rng.standard_normal(n))
    k = int(outliers * n)
    d[:k] = rng.uniform(80.0, 300.0, k)
    return d.astype(np.float32).astype(np.float64), l.astype(np.float32).astype(np.float64)


PROBLEMS = [
    (500, 0, 0.0),
    (2000, 1, 0.0),
    (3500, 2, 0.05),
    (4500, 3, 0.2),  # above the old bracketing threshold of the numpy weighted median
    (6000, 4, 0.1),
]


def reference(monkeypatch) -> None:
    """Switch labelgen.align to the numpy reference as it was: numpy weighted medians, numpy anchor
    descent, no warm start."""
    monkeypatch.setattr(align, "_wmedian_index", align._wmedian_index_numpy)
    monkeypatch.setattr(align, "_roe_plain", lambda d, l, w, start=None: align._roe_plain_numpy(d, l, w))


@pytest.mark.parametrize("n", [1, 2, 3, 17, 100, 4097, 9000])
def test_weighted_median_kernel_is_the_numpy_reference(n):
    rng = np.random.default_rng(n)
    for trial in range(30):
        if trial % 3 == 0:
            x = rng.integers(0, 4, n).astype(np.float64)  # many ties: the index order decides
        else:
            x = rng.standard_normal(n) * 10
        w = rng.random(n) * (rng.random(n) > 0.3)  # zero weights too
        if not w.any():
            w[0] = 1.0
        if trial == 1:
            w[:] = 1.0  # equal weights: the lower median of an even count
        k = _kernels.wmedian_kernel(x, w)
        assert k == align._wmedian_index_numpy(x, w)
        assert k == align._wmedian_index(x, w)
    # all weights zero: the smallest value (the reference's first sorted element)
    x = rng.standard_normal(n)
    assert _kernels.wmedian_kernel(x, np.zeros(n)) == align._wmedian_index_numpy(x, np.zeros(n))


@pytest.mark.parametrize("n,seed,outliers", PROBLEMS)
def test_plain_roe_kernel_is_the_numpy_reference(n, seed, outliers):
    d, l = problem(n, seed, outliers)
    w = 1.0 / l
    s_ref, t_ref, _ = align._roe_plain_numpy(d, l, w)
    s, t, _ = align._roe_plain(d, l, w)
    assert s == pytest.approx(s_ref, rel=1e-12) and t == pytest.approx(t_ref, rel=1e-12, abs=1e-12)
    # the optimum is certified, so any start ends there: the image's scale, a wrong one, none
    for start in (s_ref, 0.5 * s_ref, 3.0, float("nan"), None):
        s2, t2, _ = align._roe_plain(d, l, w, start=start)
        assert s2 == pytest.approx(s_ref, rel=1e-12) and t2 == pytest.approx(t_ref, rel=1e-12, abs=1e-12)
        s3, t3, _ = align._roe_plain_numpy(d, l, w, start=start)
        assert s3 == pytest.approx(s_ref, rel=1e-12) and t3 == pytest.approx(t_ref, rel=1e-12, abs=1e-12)
    # the objective at the result is the exact optimum's (no line through two points does better)
    f = align.roe_objective(s, t, d, l)
    assert f <= align.roe_objective(s_ref, t_ref, d, l) * (1 + 1e-12)


def test_warm_start_takes_fewer_steps():
    d, l = problem(3000, 7)
    w = 1.0 / l
    s, _, cold = align._roe_plain(d, l, w)
    half = M.split_halves(d.size)[0]
    _, _, cold_half = align._roe_plain(d[half], l[half], w[half])
    _, _, warm_half = align._roe_plain(d[half], l[half], w[half], start=s)
    assert warm_half < cold_half


def _fit_results(problems) -> list[tuple]:
    fit = align.fitter()
    out = []
    for d, l in problems:
        res = fit(d, l)
        m = M.fit_metrics(d, l, res, fit)
        out.append((res.scale, res.shift, res.residual, res.degenerate, *(m[k] for k in M.FIT_METRICS)))
    return out


def test_alignment_and_fit_checks_equal_the_numpy_reference(monkeypatch):
    """The pipeline's alignment and the nine fits of the fit checks (warm-started halves) against the
    numpy reference without warm starts: the same scales, shifts, residuals and metrics to 1e-9."""
    problems = [problem(n, seed, outliers) for n, seed, outliers in PROBLEMS]
    problems.append(problem(3000, 11, 0.45))  # the robust path with a majority of leverage points
    got = _fit_results(problems)
    with monkeypatch.context() as m:
        reference(m)
        ref = _fit_results(problems)
    for a, b in zip(got, ref):
        for x, y in zip(a, b):
            if x is None or isinstance(x, bool):
                assert x == y
            else:
                assert x == pytest.approx(y, rel=1e-9, abs=1e-12)


def test_fit_metrics_warm_starts_only_fits_that_take_a_start():
    calls = []

    def plain_fit(d, l):  # a caller's own fit without ``start``
        calls.append(d.size)
        return align.roe(d, l)

    d, l = problem(800, 5)
    res = align.roe(d, l)
    a = M.fit_metrics(d, l, res, plain_fit)
    b = M.fit_metrics(d, l, res, align.roe)  # roe takes start=
    assert len(calls) == M.SPLITS
    assert a == pytest.approx(b, rel=1e-9)
    assert "start" in inspect.signature(align.fitter()).parameters


def test_quartiles_and_median_are_numpys_bitwise():
    rng = np.random.default_rng(0)
    for t in range(3000):
        n = int(rng.integers(1, 50)) if t % 2 else int(rng.integers(1, 5000))
        x = rng.standard_normal(n) * 30 if t % 3 else rng.integers(0, 5, n).astype(np.float64)
        q = np.percentile(x, [25.0, 75.0])
        assert align.quartiles(x) == (q[0], q[1])
        assert align.median(x) == np.median(x)
    with pytest.raises(ValueError):
        align.quartiles(np.array([]))


def test_pairwise_sum_is_numpys_sum_bitwise():
    rng = np.random.default_rng(3)
    for n in (1, 7, 8, 9, 127, 128, 129, 1000, 4097, 20011):
        a = rng.standard_normal(n) * rng.random(n) * 1e3
        assert _kernels._pairwise_sum(a, n) == np.sum(a)


def test_holdout_errors_are_the_numpy_formula():
    d, l = problem(3001, 9, 0.1)
    for half in M.split_halves(d.size)[:3]:
        for s, t in ((0.9, 0.5), (1.9, 0.7), (-1.0, 5.0), (-1.0, -1.0)):  # the last: no point qualifies
            rest = np.ones(d.size, bool)
            rest[half] = False
            want = M._errors(s * d[rest] + t, l[rest])
            a_rel, d1, count = _kernels.holdout_errors(d, l, half, s, t)
            if want[0] is None:
                assert count == 0
            else:
                assert (a_rel, d1) == want and count > 0


def test_weighted_median_bracket_falls_back_when_the_sample_misleads():
    """The strided sample (every ``n // 64``-th point) that brackets the median can be blind (zero
    weight) or wrong (the weight sits on points it skips): the answer is still the reference's."""
    rng = np.random.default_rng(5)
    n = 6400
    step = n // 64
    x = rng.standard_normal(n)
    w = np.ones(n)
    w[::step] = 0.0  # the sample sees no weight
    assert _kernels.wmedian_kernel(x, w) == align._wmedian_index_numpy(x, w)
    w = np.full(n, 1e-6)
    w[::step] = 1e-6
    low = np.argsort(x)[: n // 10]
    w[low[low % step != 0]] = 1.0  # nearly all weight on the smallest values, none of them sampled
    assert _kernels.wmedian_kernel(x, w) == align._wmedian_index_numpy(x, w)
