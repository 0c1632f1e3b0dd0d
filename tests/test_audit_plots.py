"""Audit figures and the choice of pictured rows: stacked accepted/rejected histograms, the axis
that keeps far outliers from squeezing the rest, and which rows get pictures."""

from __future__ import annotations

import numpy as np
from conftest import copy_build

from labelgen.audit import plots
from labelgen.audit.data import Histogram, build_context


def _bars(ax) -> list[np.ndarray]:
    """Heights of each bar container drawn on ``ax`` (stacked: the top one's heights are its own)."""
    return [np.array([b.get_height() for b in c]) for c in ax.containers]


def test_histogram_stacks_accepted_and_rejected_on_the_same_bins():
    rng = np.random.default_rng(0)
    acc, rej = rng.normal(0.0, 1.0, 300), rng.normal(2.5, 0.5, 40)
    ax = plots.figure().add_subplot(111)
    outside, not_drawn = plots._hist(ax, np.concatenate([acc, rej]), split=(acc, rej))
    assert (outside, not_drawn) == (0, 0)
    lower, upper = _bars(ax)
    assert lower.sum() == acc.size and upper.sum() == rej.size  # each row counted once, in its own colour
    edges = np.linspace(min(acc.min(), rej.min()), max(acc.max(), rej.max()), 51)
    np.testing.assert_array_equal(upper, np.histogram(rej, edges)[0])
    labels = ax.get_legend_handles_labels()[1]
    assert labels == ["accepted (300)", "rejected (40)"]


def test_far_outliers_go_to_the_end_bins_and_thresholds_stay_on_the_axis():
    v = np.concatenate([np.linspace(0.0, 1.0, 500), [1000.0, 2000.0]])
    lo, hi = plots._axis_range(v, marks=[1.5])
    assert lo <= 0.0 + 0.1 and 1.5 <= hi < 10  # the bulk and the threshold, not the outliers
    ax = plots.figure().add_subplot(111)
    outside, _ = plots._hist(ax, v, split=(v[:-2], v[-2:]), marks=[1.5])
    assert outside == 2
    lower, upper = _bars(ax)
    assert upper[-1] == 2 and upper.sum() == 2 and lower.sum() == 500  # drawn, in the last bin
    # no outliers: the whole range
    assert plots._axis_range(np.linspace(0, 1, 100), marks=[]) == (0.0, 1.0)


def test_log_histogram_says_what_it_cannot_draw():
    v = np.array([0.0, 0.0, 0.01, 0.1, 1.0, 10.0])
    ax = plots.figure().add_subplot(111)
    assert plots._hist(ax, v, log=True, split=(v, np.zeros(0)))[1] == 2
    h = Histogram("abs_rel", v, 0, True, [("abs_rel_max", "nuscenes", 0.3, "--")], False, v, np.zeros(0))
    png = plots.histogram_png(h)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_pictures_go_to_the_most_severe_rejected_rows_and_spread_accepted_ones(injected_demo_build, tmp_path):
    from labelgen.audit import data

    out = copy_build(injected_demo_build, tmp_path / "labels")
    ctx = build_context(out, examples=0, pictures_rejected=2, pictures_accepted=3)
    verdict = [r[ctx.table_columns.index("verdict")] for r in ctx.table_rows]
    picked = {p.index: p.why for p in ctx.pictures}
    assert sorted(picked.values()) == ["accepted"] * 3 + ["rejected"] * 2
    assert all(verdict[i] == why for i, why in picked.items())
    table, metas = data.load_rows(out)
    sev = data._severity(table, ctx.thresholds)
    worst = np.nanmax(np.stack([np.where(np.isnan(v), -np.inf, v) for v in sev.values()]), axis=0)
    chosen = [i for i, w in picked.items() if w == "rejected"]
    others = [i for i, v in enumerate(verdict) if v == "rejected" and i not in chosen]
    assert others and min(worst[chosen]) >= max(worst[others])
    accepted = [i for i, v in enumerate(verdict) if v == "accepted"]
    got = [i for i, w in picked.items() if w == "accepted"]
    assert got[0] == accepted[0] and got[-1] == accepted[-1]  # spread over the build, first to last
    # the rows each picture reference points at are the table's rows
    for ref in ctx.pictures:
        assert str(ref.shard) == metas[table.column("_shard")[ref.index].as_py()]["_path"]
        assert ref.row == table.column("_row")[ref.index].as_py()
    # small builds: every rejected row (default caps are larger than the build)
    ctx = build_context(out, examples=0)
    assert {p.index for p in ctx.pictures} >= {i for i, v in enumerate(verdict) if v == "rejected"}
