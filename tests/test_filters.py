"""Label-quality filter: metrics against brute force, rules and pattern mapping (table-driven),
packaged defaults, [filter] config validation, judge, and the filter on a small injected world."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy import ndimage

from labelgen.align import AlignResult
from labelgen.config import ConfigError, config_from_dict
from labelgen.depth.base import DepthOutput
from labelgen.filters import judge
from labelgen.filters import metrics as M
from labelgen.filters.rules import (
    RULES,
    THRESHOLD_KEYS,
    evaluate,
    normalise_filter_config,
    packaged_defaults,
    thresholds_for,
    verdict_row,
)
from labelgen.geometry import SparseDepth

# --------------------------------------------------------------------------------------------------
# metrics vs brute force


def _random_case(seed: int, h: int = 40, w: int = 64):
    rng = np.random.default_rng(seed)
    lidar = np.where(rng.random((h, w)) < 0.2, rng.uniform(2, 60, (h, w)), 0.0).astype(np.float32)
    mask = rng.random((h, w)) < 0.9
    aligned = np.where(rng.random((h, w)) < 0.95, lidar * rng.uniform(0.7, 1.4, (h, w)) + 0.3, 0.0)
    aligned = aligned.astype(np.float32)
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return lidar, mask, aligned, image


def test_depth_metrics_match_a_per_pixel_loop():
    for seed in range(5):
        lidar, mask, aligned, _ = _random_case(seed)
        n = n_mask = 0
        err, good, used = 0.0, 0, 0
        us, vs = [], []
        for i in range(lidar.shape[0]):
            for j in range(lidar.shape[1]):
                if lidar[i, j] <= 0:
                    continue
                n += 1
                n_mask += bool(mask[i, j])
                us.append(j + 0.5)
                vs.append(i + 0.5)
                a, li = float(aligned[i, j]), float(lidar[i, j])
                if a > 0:
                    used += 1
                    err += abs(a - li) / li
                    good += max(a / li, li / a) < 1.25
        assert M.overlap(mask, lidar) == pytest.approx(100.0 * n_mask / n, rel=1e-12)
        abs_rel, delta1 = M.depth_errors(aligned, lidar)
        assert abs_rel == pytest.approx(err / used, rel=1e-9)
        assert delta1 == pytest.approx(good / used, rel=1e-12)
        spread = 0.5 * (np.std(us) + np.std(vs)) * 512 / lidar.shape[1]
        assert M.uv_spread(lidar) == pytest.approx(spread, rel=1e-12)
        # the sparse form (what the pipeline passes) gives exactly the dense values
        sparse = SparseDepth.from_dense(lidar)
        assert M.overlap(mask, sparse) == M.overlap(mask, lidar)
        assert M.depth_errors(aligned, sparse) == (abs_rel, delta1)
        assert M.uv_spread(sparse) == M.uv_spread(lidar)


def test_metrics_are_none_without_lidar_or_alignment():
    lidar = np.zeros((8, 8), np.float32)
    assert M.overlap(np.ones((8, 8), bool), lidar) is None
    assert M.uv_spread(lidar) is None
    assert M.depth_errors(None, lidar) == (None, None)
    assert M.depth_errors(np.ones((8, 8), np.float32), lidar) == (None, None)
    empty = SparseDepth.from_dense(lidar)
    assert M.overlap(np.ones((8, 8), bool), empty) is None and M.uv_spread(empty) is None
    assert M.depth_errors(np.ones((8, 8), np.float32), empty) == (None, None)
    assert M.compute_metrics(np.zeros((8, 8, 3), np.uint8), empty, np.ones((8, 8), bool), None)["lidar_points"] == 0


def test_uv_spread_is_measured_at_the_512_px_reference_width():
    # The same relative point layout at 1024 and 256 px wide gives the same spread (pixel-centre
    # quantisation aside); at 512 px a uniform grid over the image has std = W / sqrt(12).
    def layout(w: int) -> np.ndarray:
        h = w // 2
        img = np.zeros((h, w), np.float32)
        img[:: h // 16, :: w // 32] = 10.0
        return img

    s1024, s256 = M.uv_spread(layout(1024)), M.uv_spread(layout(256))
    assert s1024 == pytest.approx(s256, rel=0.02)
    full = np.ones((256, 512), np.float32)
    expected = 0.5 * (np.sqrt((512**2 - 1) / 12) + np.sqrt((256**2 - 1) / 12))
    assert M.uv_spread(full) == pytest.approx(expected, rel=1e-9)


def test_exposure_counts_grey_values_at_or_beyond_5_and_250():
    img = np.zeros((10, 10, 3), np.uint8)
    img[:] = 128
    img[0, :] = 5  # grey 5 -> clipped
    img[1, :] = 6  # not clipped
    img[2, :] = 250  # clipped
    img[3, :] = 249  # not clipped
    img[4, :5] = (255, 255, 255)
    assert M.exposure(img) == pytest.approx(25 / 100)
    g = M.grey(img)
    assert M.exposure(img) == pytest.approx(np.mean((g <= 5) | (g >= 250)))


def test_sharpness_is_laplacian_variance_at_512_px_and_drops_with_blur():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (100, 512, 3), dtype=np.uint8)
    g = M.grey(img).astype(np.float64)
    # independent Laplacian: 4-neighbour kernel with OpenCV's default reflect-101 border ('mirror')
    lap = ndimage.convolve(g, np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], float), mode="mirror")
    assert M.sharpness(img) == pytest.approx(lap.var(), rel=1e-9)
    # resolution independence: a 2x upscale of a smooth image measures like the original
    smooth = cv2.GaussianBlur(img, (0, 0), 3)
    big = cv2.resize(smooth, (1024, 200), interpolation=cv2.INTER_CUBIC)
    assert M.sharpness(big) == pytest.approx(M.sharpness(smooth), rel=0.1)
    assert M.sharpness(cv2.blur(img, (15, 1))) < 0.1 * M.sharpness(img)


# Image sizes of the five datasets (nuScenes, KITTI, Waymo front / side, DDAD, OpenScene), odd sizes,
# an integer factor on one axis only (OpenCV's general path), integer factors on both (OpenCV's own
# path, handed to it) and an enlargement on one axis (handed to OpenCV).
AREA_CASES = [
    ((900, 1600), (288, 512)),
    ((375, 1242), (155, 512)),
    ((1280, 1920), (341, 512)),
    ((886, 1920), (236, 512)),
    ((1216, 1936), (322, 512)),
    ((1080, 1920), (288, 512)),
    ((901, 1601), (288, 512)),
    ((37, 1531), (13, 512)),
    ((300, 1536), (100, 512)),
    ((900, 1536), (288, 512)),
    ((1, 700), (1, 512)),
    ((1024, 2048), (256, 512)),
    ((100, 1600), (200, 512)),
]


@pytest.mark.parametrize(("src", "dst"), AREA_CASES)
def test_resize_area_is_bitwise_opencv_inter_area(src, dst) -> None:
    from labelgen._kernels import resize_area_u8

    rng = np.random.default_rng(src[0] * 7 + src[1])
    noise = rng.integers(0, 256, src, dtype=np.uint8)
    # hard edges of 0 and 255: the sums that round exactly at x.5 and clip at both ends
    edges = ((rng.random(src) < 0.5) * 255).astype(np.uint8)
    ramp = (np.add.outer(np.arange(src[0]), np.arange(src[1])) % 256).astype(np.uint8)
    for g in (noise, edges, ramp, np.full(src, 255, np.uint8)):
        want = cv2.resize(g, dst[::-1], interpolation=cv2.INTER_AREA)
        got = resize_area_u8(g, dst[1], dst[0])
        assert got.dtype == np.uint8 and got.shape == dst
        np.testing.assert_array_equal(got, want)


def test_sharpness_equals_the_opencv_definition_on_real_camera_images() -> None:
    """``sharpness`` with the compiled resize gives the same float as cv2's grey -> INTER_AREA ->
    Laplacian -> var on real images of every sample set beside the checkout (skipped without them)."""
    from labelgen.synthetic.selfcheck import sharpness_reference

    real = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
    paths = sorted(real.glob("*/**/*.jpg")) + sorted(real.glob("kitti_raw/**/image_02/data/*.png"))[:2]
    if not paths:
        pytest.skip(f"no real sample images under {real}")
    for p in paths:
        rgb = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
        assert M.sharpness(rgb) == sharpness_reference(rgb), p


# --------------------------------------------------------------------------------------------------
# rules and patterns, table-driven

NUS = thresholds_for(normalise_filter_config({}), "nuscenes")  # scale_bounds = "relative" (default)
NUS_ABS = thresholds_for(normalise_filter_config({"scale_bounds": "absolute"}), "nuscenes")
GOOD = {
    "overlap": 99.5,
    "abs_rel": 0.05,
    "abs_rel_holdout": 0.051,
    "delta1": 0.97,
    "delta1_holdout": 0.969,
    "lidar_points": 5000,
    "uv_spread": 110.0,
    "scale_spread": 0.002,
    "shift_rel": 0.01,
    "structure_ratio": 0.98,
    "far_share": 0.0,
    "exposure": 0.02,
    "sharpness": 800.0,
    "scale": 1.0,
    "shift": 0.2,
    "degenerate": False,
}
BAD_EXPOSURE = {"exposure": 0.6, "sharpness": 20.0}  # clipped images also lose Laplacian energy
BLURRED = {"sharpness": 40.0}

# (case, metric changes, fired rules, patterns)
RULE_TABLE = [
    ("clean", {}, [], []),
    ("low overlap, normal exposure -> a", {"overlap": 80.0}, ["low_overlap"], ["a"]),
    ("low overlap on a blurred image is still a", {"overlap": 80.0, **BLURRED}, ["low_overlap"], ["a"]),
    ("low overlap with bad exposure -> b", {"overlap": 80.0, **BAD_EXPOSURE}, ["low_overlap"], ["b"]),
    ("bad abs_rel with bad exposure -> b", {"abs_rel": 0.5, **BAD_EXPOSURE}, ["high_abs_rel"], ["b"]),
    ("bad delta1 with bad exposure -> b", {"delta1": 0.3, **BAD_EXPOSURE}, ["low_delta1"], ["b"]),
    ("bad exposure alone rejects nothing", BAD_EXPOSURE, [], []),
    ("bad abs_rel, sharp, well exposed -> c", {"abs_rel": 0.5}, ["high_abs_rel"], ["c"]),
    ("bad delta1, sharp, well exposed -> c", {"delta1": 0.3}, ["low_delta1"], ["c"]),
    ("both depth rules -> c", {"abs_rel": 0.5, "delta1": 0.3}, ["high_abs_rel", "low_delta1"], ["c"]),
    ("bad abs_rel, blurred -> d", {"abs_rel": 0.5, **BLURRED}, ["high_abs_rel"], ["d"]),
    ("bad delta1, blurred -> d", {"delta1": 0.3, **BLURRED}, ["low_delta1"], ["d"]),
    ("blur alone rejects nothing", BLURRED, [], []),
    ("absolute mode: scale below -> e", {"scale": 0.5}, ["scale_out_of_bounds"], ["e"]),
    ("absolute mode: scale above -> e", {"scale": 1.4}, ["scale_out_of_bounds"], ["e"]),
    ("absolute mode: shift below -> e", {"shift": -4.0}, ["shift_out_of_bounds"], ["e"]),
    ("absolute mode: shift above -> e", {"shift": 3.5}, ["shift_out_of_bounds"], ["e"]),
    ("a disparity model's scale 5.3 is not judged by default", {"scale": 5.3, "shift": 0.2}, [], []),
    ("ill-conditioned fit -> e", {"scale_spread": 0.5}, ["ill_conditioned_fit"], ["e"]),
    ("shift large for the scene's depths -> e", {"shift_rel": 0.9}, ["shift_rel_out_of_bounds"], ["e"]),
    ("shift very negative for the scene's depths -> e", {"shift_rel": -0.9}, ["shift_rel_out_of_bounds"], ["e"]),
    (
        "collapse: a flat fit -> collapse, never c (its depth rules measure the alignment)",
        {"structure_ratio": 0.01, "abs_rel": 0.57, "delta1": 0.2},
        ["high_abs_rel", "low_delta1", "alignment_collapse"],
        ["collapse"],
    ),
    (
        "collapse on a blurred, clipped image: still neither b nor d",
        {"structure_ratio": 0.05, "abs_rel": 0.6, **BAD_EXPOSURE},
        ["high_abs_rel", "alignment_collapse"],
        ["collapse"],
    ),
    (
        "collapse with low overlap: (a) stands (the mask is not the alignment's)",
        {"structure_ratio": 0.05, "overlap": 80.0},
        ["low_overlap", "alignment_collapse"],
        ["a", "collapse"],
    ),
    ("no model mask: overlap is null, low_overlap not applicable", {"overlap": None}, [], []),
    (
        "far-depth outliers the default alignment resisted: collapse, never c",
        {"far_share": 0.05, "abs_rel": 0.6},
        ["high_abs_rel", "far_depth_outliers"],
        ["collapse"],
    ),
    ("few points -> e", {"lidar_points": 100}, ["few_lidar_points"], ["e"]),
    ("low spread -> e", {"uv_spread": 20.0}, ["low_uv_spread"], ["e"]),
    (
        "degenerate alignment -> e; its identity scale is not judged",
        {"degenerate": True, "abs_rel": None, "delta1": None, "scale": 1.0, "shift": 0.0},
        ["degenerate_alignment"],
        ["e"],
    ),
    (
        "degenerate with out-of-bounds scale fires only degenerate",
        {"degenerate": True, "scale": 5.0, "shift": 10.0},
        ["degenerate_alignment"],
        ["e"],
    ),
    ("missing depth metrics never fire", {"abs_rel": None, "delta1": None}, [], []),
    (
        "exactly at the thresholds passes",
        {"overlap": 97.0, "abs_rel": 0.2915, "delta1": 0.5771, "scale": 1.3, "shift": -3.56, "lidar_points": 645},
        [],
        [],
    ),
    (
        "exactly at the relative thresholds passes",
        {
            "scale_spread": NUS["scale_spread_max"],
            "shift_rel": NUS["shift_rel_min"],
            "structure_ratio": NUS["structure_ratio_min"],
        },
        [],
        [],
    ),
    (
        "sparse patch: few points and low spread -> e only",
        {"lidar_points": 200, "uv_spread": 15.0},
        ["few_lidar_points", "low_uv_spread"],
        ["e"],
    ),
    (
        "absolute mode: two patterns at once: low overlap (a) and bad scale (e)",
        {"overlap": 60.0, "scale": 1.6},
        ["low_overlap", "scale_out_of_bounds"],
        ["a", "e"],
    ),
    (
        "blurred and clipped: exposure wins over blur",
        {"abs_rel": 0.6, **BAD_EXPOSURE},
        ["high_abs_rel"],
        ["b"],
    ),
]


@pytest.mark.parametrize("case,changes,rules,patterns", RULE_TABLE, ids=[r[0] for r in RULE_TABLE])
def test_each_rule_and_pattern_mapping_on_constructed_rows(case, changes, rules, patterns):
    row = {**GOOD, **changes}
    v = verdict_row(row, NUS_ABS if case.startswith("absolute mode") else NUS)
    assert v["reasons"] == rules
    assert v["patterns"] == patterns
    assert v["accepted"] == (not rules)


def test_vectorised_evaluation_equals_row_by_row():
    for thresholds, absolute in ((NUS, False), (NUS_ABS, True)):
        table = [r for r in RULE_TABLE if r[0].startswith("absolute mode") == absolute]
        rows = [{**GOOD, **ch} for _, ch, _, _ in table]
        cols = {k: [r[k] for r in rows] for k in GOOD}
        v = evaluate(cols, thresholds)
        for i, (_, _, rules, patterns) in enumerate(table):
            assert v.reasons(i) == rules and v.pattern_list(i) == patterns
        assert list(v.accepted) == [not r[2] for r in table]
        assert set(v.rule_counts()) == set(RULES)


def test_the_absolute_rules_are_off_by_default_and_the_relative_ones_off_in_absolute_mode():
    from labelgen.thresholds import ABSOLUTE_KEYS, RELATIVE_KEYS

    assert all(math.isinf(NUS[k]) for k in ABSOLUTE_KEYS)
    assert all(math.isinf(NUS_ABS[k]) for k in RELATIVE_KEYS)
    assert (NUS_ABS["scale_min"], NUS_ABS["scale_max"], NUS_ABS["shift_min"], NUS_ABS["shift_max"]) == (
        0.7,
        1.3,
        -3.56,
        3.28,
    )
    assert NUS["structure_ratio_min"] == NUS_ABS["structure_ratio_min"] > 0  # unit-free: on in both modes
    # per dataset wins over flat; explicit keys apply in either mode
    cfg = normalise_filter_config({"scale_bounds": "absolute", "kitti": {"scale_bounds": "relative", "scale_min": 0.1}})
    assert cfg["nuscenes"]["scale_min"] == 0.7 and cfg["kitti"]["scale_min"] == 0.1
    assert cfg["kitti"]["scale_max"] == math.inf and cfg["kitti"]["scale_spread_max"] == NUS["scale_spread_max"]
    assert normalise_filter_config(cfg) == cfg  # the mode is resolved into numbers: idempotent
    with pytest.raises(ConfigError, match=r"filter\.scale_bounds.*'relative', 'absolute'"):
        normalise_filter_config({"scale_bounds": "metric"})
    with pytest.raises(ConfigError, match=r"filter\.ddad\.scale_bounds"):
        config_from_dict({"filter": {"ddad": {"scale_bounds": 1}}})


# --------------------------------------------------------------------------------------------------
# the rule table


def test_rule_table_ids_metrics_and_keys():
    from labelgen.filters.metrics import METRIC_NAMES
    from labelgen.filters.rules import RULE_INPUTS, RULES_TABLE, SIGNALS_TABLE
    from labelgen.thresholds import ATTRIBUTION_KEYS, REJECT_KEYS, THRESHOLD_SPECS

    # stable ids, in the order of the Verdicts columns
    assert RULES == (
        "low_overlap",
        "high_abs_rel",
        "low_delta1",
        "scale_out_of_bounds",
        "shift_out_of_bounds",
        "few_lidar_points",
        "low_uv_spread",
        "degenerate_alignment",
        "ill_conditioned_fit",
        "shift_rel_out_of_bounds",
        "alignment_collapse",
        "far_depth_outliers",
    )
    assert RULE_INPUTS == (*METRIC_NAMES, "scale", "shift", "degenerate")
    for r in RULES_TABLE + SIGNALS_TABLE:
        assert r.metric in RULE_INPUTS
        assert all(THRESHOLD_SPECS[k].metric == r.metric for k in r.threshold_keys)
    # every threshold key is read by exactly one rule (reject) or signal (attribution)
    assert sorted(k for r in RULES_TABLE for k in r.threshold_keys) == sorted(REJECT_KEYS)
    assert sorted(k for s in SIGNALS_TABLE for k in s.threshold_keys) == sorted(ATTRIBUTION_KEYS)
    for r in RULES_TABLE:
        if r.kind in ("min", "max"):
            assert THRESHOLD_SPECS[r.threshold_keys[0]].bound == r.kind
        if r.kind == "bounds":
            assert [THRESHOLD_SPECS[k].bound for k in r.threshold_keys] == ["min", "max"]


def _firing_row(rule) -> dict:
    """GOOD changed so that exactly ``rule`` fires."""
    change = {
        "low_overlap": {"overlap": 50.0},
        "high_abs_rel": {"abs_rel": 0.9},
        "low_delta1": {"delta1": 0.1},
        "scale_out_of_bounds": {"scale": 5.0},
        "shift_out_of_bounds": {"shift": 50.0},
        "few_lidar_points": {"lidar_points": 10},
        "low_uv_spread": {"uv_spread": 5.0},
        "degenerate_alignment": {"degenerate": True},
        "ill_conditioned_fit": {"scale_spread": 0.9},
        "shift_rel_out_of_bounds": {"shift_rel": 3.0},
        "alignment_collapse": {"structure_ratio": 0.01},
        "far_depth_outliers": {"far_share": 0.05},
    }[rule.id]
    return {**GOOD, **change}


def test_each_rules_patterns_are_those_evaluate_can_give_it():
    from labelgen.filters.rules import RULES_TABLE

    for r in RULES_TABLE:
        seen = set()
        for signals in ({}, BAD_EXPOSURE, BLURRED):
            v = verdict_row(
                {**_firing_row(r), **signals},
                NUS_ABS if r.id in ("scale_out_of_bounds", "shift_out_of_bounds") else NUS,
            )
            assert v["reasons"] == [r.id], (r.id, signals, v)
            seen |= set(v["patterns"])
        assert seen == set(r.patterns), (r.id, seen)


def test_not_applicable_marks_missing_metrics_and_degenerate_bounds():
    rows = [
        GOOD,
        {**GOOD, "abs_rel": None, "delta1": math.nan},
        {**GOOD, "degenerate": True, "scale": 1.0, "shift": 0.0, "abs_rel": None, "delta1": None},
        {**GOOD, "overlap": None, "uv_spread": None, "degenerate": None},
    ]
    cols = {k: [r[k] for r in rows] for k in GOOD}
    v = evaluate(cols, NUS)
    assert v.not_applicable.shape == v.fired.shape
    assert v.not_applicable_list(0) == []
    assert v.not_applicable_list(1) == ["high_abs_rel", "low_delta1"]
    assert v.not_applicable_list(2) == [
        "high_abs_rel",
        "low_delta1",
        "scale_out_of_bounds",
        "shift_out_of_bounds",
        "ill_conditioned_fit",
        "shift_rel_out_of_bounds",
        "alignment_collapse",
        "far_depth_outliers",
    ]
    assert v.not_applicable_list(3) == ["low_overlap", "low_uv_spread", "degenerate_alignment"]
    assert not (v.fired & v.not_applicable).any()  # a rule that does not apply never fires
    assert v.reasons(2) == ["degenerate_alignment"]
    assert v.not_applicable_counts()["high_abs_rel"] == 2


def test_docs_filters_md_holds_the_generated_tables():
    from labelgen.filters.rules import rules_markdown
    from labelgen.thresholds import thresholds_markdown

    doc = (Path(__file__).resolve().parents[1] / "docs" / "filters.md").read_text()
    assert rules_markdown() in doc, "docs/filters.md: paste labelgen.filters.rules.rules_markdown()"
    assert thresholds_markdown() in doc, "docs/filters.md: paste labelgen.thresholds.thresholds_markdown()"


# --------------------------------------------------------------------------------------------------
# packaged defaults and config

# DVGT's published values: abs_rel / delta1 / scale / shift / overlap / points / uv spread.
DVGT = {
    "nuscenes": (0.2915, 0.5771, (0.7, 1.3), (-3.56, 3.28), 97.0, 645, 75.775),
    "kitti": (0.1740, 0.7465, (0.3949, 1.6221), (-6.0920, 4.0332), 99.54, 3371, 60),
    "ddad": (0.2701, 0.5907, (0.3949, 1.6221), (-7.76, 4.0332), 98.52, 4136, 71),
    "waymo": (0.2632, 0.4235, (0.5, 1.94), (-12, 12), 97.39, 2731, 85.10),
    "openscene": (0.2571, 0.6007, (0.73, 1.28), (-2.22, 2.37), 98.95, 2645, 84.15),
}


@pytest.mark.parametrize("dataset", sorted(DVGT))
def test_packaged_defaults_are_dvgts_published_values(dataset):
    a, d1, (s0, s1), (t0, t1), ov, pts, uv = DVGT[dataset]
    t = thresholds_for(normalise_filter_config({"scale_bounds": "absolute"}), dataset)
    assert (t["abs_rel_max"], t["delta1_min"], t["scale_min"], t["scale_max"]) == (a, d1, s0, s1)
    assert (t["shift_min"], t["shift_max"], t["overlap_min"], t["lidar_points_min"], t["uv_spread_min"]) == (
        t0,
        t1,
        ov,
        pts,
        uv,
    )
    assert set(packaged_defaults()[dataset]) == set(THRESHOLD_KEYS)


def test_user_filter_overrides_all_datasets_then_one():
    cfg = config_from_dict({"filter": {"abs_rel_max": 0.1, "kitti": {"abs_rel_max": 0.05, "overlap_min": 90}}})
    assert thresholds_for(cfg.filter, "nuscenes")["abs_rel_max"] == 0.1
    assert thresholds_for(cfg.filter, "nuscenes")["overlap_min"] == 97.0
    assert thresholds_for(cfg.filter, "kitti")["abs_rel_max"] == 0.05
    assert thresholds_for(cfg.filter, "kitti")["overlap_min"] == 90.0
    # unknown datasets fall back to the `default` table
    assert thresholds_for(cfg.filter, "somewhere_else")["abs_rel_max"] == 0.1
    # normalised output is a valid input and maps to itself (shard metadata round trip)
    assert normalise_filter_config(cfg.filter) == cfg.filter
    assert config_from_dict(json.loads(json.dumps(cfg.to_dict()))).filter == cfg.filter


@pytest.mark.parametrize(
    "filter_table,needle",
    [
        ({"abs_rel_mx": 0.2}, "filter.abs_rel_mx"),
        ({"nuscenes": {"overlapmin": 90}}, "filter.nuscenes.overlapmin"),
        ({"nuscene": {"overlap_min": 90}}, "filter.nuscene"),
        ({"scale_bounds": "absolute", "scale_min": 1.5}, "'filter.scale_min'"),  # above the packaged scale_max 1.3
        ({"shift_rel_min": 0.6}, "'filter.shift_rel_min'"),  # above the packaged shift_rel_max
        ({"scale_spread_max": -0.1}, "filter.scale_spread_max"),
        ({"scale_bounds": "absolutely"}, "filter.scale_bounds"),
        ({"waymo": {"shift_min": 5.0, "shift_max": 1.0}}, "filter.waymo.shift_min"),
        ({"abs_rel_max": "0.3"}, "filter.abs_rel_max"),
        ({"kitti": {"delta1_min": True}}, "filter.kitti.delta1_min"),
        ({"overlap_min": math.nan}, "filter.overlap_min"),
        ({"delta1_min": 1.5}, "delta1_min"),
        ({"overlap_min": 101}, "overlap_min"),
        ({"abs_rel_max": -0.5}, "'filter.abs_rel_max' = -0.5"),
        ({"lidar_points_min": -3}, "'filter.lidar_points_min' = -3"),
        ({"kitti": {"uv_spread_min": -1.0}}, "filter.kitti.uv_spread_min"),
        ({"scale_min": -0.1}, "filter.scale_min"),
        ({"nuscenes": {"abs_rel_max": math.nan}}, "filter.nuscenes.abs_rel_max"),
        ({"overlap_min": math.inf}, "filter.overlap_min"),  # inf would reject every image
        ({"abs_rel_max": -math.inf}, "filter.abs_rel_max"),
        ({"exposure_max": 1.5}, "filter.exposure_max"),
    ],
)
def test_filter_config_errors_name_the_key(filter_table, needle):
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"filter": filter_table})
    assert needle in str(exc.value)


def test_load_config_reports_the_file_and_the_key(tmp_path):
    from labelgen.config import load_config

    p = tmp_path / "c.toml"
    p.write_text("[filter.ddad]\nscale_min = 2.0\nscale_max = 1.0\n")  # explicit: judged in either mode
    with pytest.raises(ConfigError, match=r"c\.toml.*filter\.ddad\.scale_min"):
        load_config(p)
    p.write_text("[filter]\nabs_rel_max = inf\n")  # inf disables a bound
    assert thresholds_for(load_config(p).filter, "nuscenes")["abs_rel_max"] == math.inf


@pytest.mark.parametrize(
    "key,value",
    [
        ("overlap_min", -math.inf),
        ("delta1_min", -math.inf),
        ("lidar_points_min", -math.inf),
        ("scale_min", -math.inf),
        ("scale_max", math.inf),
        ("shift_min", -math.inf),
        ("shift_max", math.inf),
        ("exposure_max", math.inf),
        ("sharpness_min", -math.inf),
        ("shift_min", -20.0),  # shifts may be negative
        ("lidar_points_min", 0),
    ],
)
def test_infinities_disable_a_bound_and_valid_values_are_accepted(key, value):
    t = thresholds_for(config_from_dict({"filter": {key: value}}).filter, "nuscenes")
    assert t[key] == value
    row = {**GOOD, "overlap": 0.0, "delta1": 0.0, "lidar_points": 0, "scale": 1e9, "shift": -1e9, "sharpness": 0.0}
    if math.isinf(value):
        rule = {"overlap_min": "low_overlap", "delta1_min": "low_delta1", "lidar_points_min": "few_lidar_points"}
        if key in rule:  # the disabled bound never fires, even on the most extreme value
            assert rule[key] not in verdict_row(row, t)["reasons"]


def test_config_error_is_one_class_a_labelgen_error_and_a_value_error():
    import labelgen.config
    import labelgen.errors
    import labelgen.thresholds

    assert labelgen.config.ConfigError is labelgen.errors.ConfigError is labelgen.thresholds.ConfigError
    assert issubclass(ConfigError, labelgen.errors.LabelgenError) and issubclass(ConfigError, ValueError)


def test_thresholds_is_a_leaf_and_config_validates_without_an_import_guard():
    import ast
    import inspect
    import sys

    import labelgen.config
    import labelgen.thresholds

    tree = ast.parse(inspect.getsource(labelgen.thresholds))
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    labelgen_mods = {m for m in imported if m.split(".")[0] == "labelgen"}
    assert labelgen_mods == {"labelgen.errors"}, labelgen_mods
    allowed = sys.stdlib_module_names | {"numpy", "labelgen", "__future__", "tomli"}  # tomli: Python < 3.11
    assert all(m.split(".")[0] in allowed for m in imported), imported
    src = inspect.getsource(labelgen.config._validate_filter)
    assert "ImportError" not in src and "import" not in src


def test_dataset_tables_may_name_registered_datasets(monkeypatch):
    import labelgen.thresholds
    from labelgen.thresholds import known_datasets, normalise_filter_config, register_datasets

    monkeypatch.setattr(labelgen.thresholds, "_registered", set())  # registrations must not leak

    with pytest.raises(ConfigError, match="filter.argo_test"):
        normalise_filter_config({"argo_test": {"overlap_min": 90}})
    cfg = normalise_filter_config({"argo_test": {"overlap_min": 90}}, datasets=["argo_test"])
    assert cfg["argo_test"]["overlap_min"] == 90 and cfg["argo_test"]["abs_rel_max"] == cfg["default"]["abs_rel_max"]
    register_datasets(["argo_test2"])
    assert "argo_test2" in known_datasets()
    assert normalise_filter_config({"argo_test2": {"overlap_min": 91}})["argo_test2"]["overlap_min"] == 91
    # every registered adapter may have a table (the config passes the adapter registry)
    from labelgen.adapters import dataset_names

    for name in dataset_names():
        assert config_from_dict({"filter": {name: {"overlap_min": 50}}}).filter[name]["overlap_min"] == 50


def test_a_normalised_table_is_still_checked():
    cfg = normalise_filter_config({})
    cfg["nuscenes"] = {**cfg["nuscenes"], "abs_rel_max": math.nan}
    with pytest.raises(ConfigError, match="filter.nuscenes.abs_rel_max"):
        thresholds_for(cfg, "nuscenes")


# --------------------------------------------------------------------------------------------------
# judge


def test_judge_fills_metric_and_verdict_columns_from_the_images():
    h, w = 60, 100
    rng = np.random.default_rng(0)
    lidar = np.zeros((h, w), np.float32)
    lidar[5:55:2, 3:97:2] = rng.uniform(5, 40, (25, 47))  # 1175 points spread over the image
    depth = (lidar - 0.5) / 1.1
    mask = np.ones((h, w), bool)
    image = rng.integers(30, 220, (h, w, 3), dtype=np.uint8)
    pending = SimpleNamespace(row={"dataset": "nuscenes"}, image=image, lidar_depth=lidar, camera=None)
    res = AlignResult(scale=1.1, shift=0.5, points=1175, residual=0.0)
    aligned = np.where(mask, 1.1 * depth + 0.5, 0).astype(np.float32)
    cfg = config_from_dict({})
    out = judge(pending, DepthOutput(depth, mask), aligned, res, cfg)
    assert out["accepted"] and out["reasons"] == [] and out["patterns"] == []
    assert out["lidar_points"] == 1175 and out["overlap"] == 100.0
    assert out["abs_rel"] < 1e-6 and out["delta1"] == 1.0
    # the model masks the left half as sky -> overlap ~50 % -> (a)
    mask2 = mask.copy()
    mask2[:, :50] = False
    out = judge(pending, DepthOutput(depth, mask2), np.where(mask2, aligned, 0), res, cfg)
    assert out["reasons"] == ["low_overlap"] and out["patterns"] == ["a"]
    assert out["overlap"] == pytest.approx(100.0 * np.count_nonzero(lidar[:, 50:]) / 1175)
    # a degenerate alignment: no aligned depth, identity scale
    deg = AlignResult(scale=1.0, shift=0.0, points=1, residual=math.nan, degenerate=True, reason="x")
    out = judge(pending, DepthOutput(depth, mask), None, deg, cfg)
    assert out["reasons"] == ["degenerate_alignment"] and out["patterns"] == ["e"] and out["abs_rel"] is None


# --------------------------------------------------------------------------------------------------
# the filter on a small injected synthetic world


@pytest.fixture(scope="module")
def injected_build(tmp_path_factory):
    from labelgen.build import BuildRequest, run_build
    from labelgen.config import load_config
    from labelgen.manifests.store import read_build
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("inj")
    world = generate_world(base, scenes=2, samples=3, seed=11, inject=True, inject_share=0.5).root
    req = BuildRequest(
        dataset="nuscenes",
        root=str(world),
        out=str(base / "labels"),
        model="sim",
        config=load_config(None),
        version="v1.0-mini",
    )
    run_build(req, show_progress=False)
    rows = read_build(base / "labels").to_pylist()  # label columns joined with the verdicts
    injections = {i["image_path"]: i["pattern"] for i in json.loads((world / "truth" / "injections.json").read_text())}
    return base, rows, injections


def test_injected_a_and_e_images_are_rejected_with_their_pattern_and_clean_images_accepted(injected_build):
    _, rows, injections = injected_build
    assert all(r["error"] is None for r in rows)
    by_path = {r["image_path"]: r for r in rows}
    assert set(injections) <= set(by_path), "injections.json paths must match the shard rows' image_path"
    for pat in ("a", "e"):
        hits = [p for p, q in injections.items() if q == pat]
        assert hits, f"the test world has no injected ({pat}) image; change its seed or share"
        for p in hits:
            r = by_path[p]
            assert not r["accepted"] and pat in r["patterns"], (p, r["reasons"], r["patterns"])
    clean = [r for p, r in by_path.items() if p not in injections]
    assert clean
    rejected = [(r["image_path"], r["reasons"]) for r in clean if not r["accepted"]]
    assert not rejected, rejected


def test_build_manifest_records_the_effective_thresholds(injected_build):
    base, _, _ = injected_build
    manifest = json.loads((base / "labels" / "manifest.json").read_text())
    assert manifest["thresholds"] == thresholds_for(normalise_filter_config({}), "nuscenes")
    assert set(manifest["patterns"]) <= {"a", "b", "c", "d", "e", "collapse"}
    assert manifest["totals"]["rejected"] == sum(manifest["patterns"].values()) - _multi(base)


def test_every_stored_row_matches_the_rules_applied_to_its_metric_columns(injected_build):
    _, rows, _ = injected_build
    for r in rows:
        v = verdict_row(r, NUS)
        assert (r["accepted"], r["reasons"], r["patterns"]) == (v["accepted"], v["reasons"], v["patterns"])


def _multi(base: Path) -> int:
    """Extra pattern counts from rejected rows that carry more than one pattern."""
    from labelgen.manifests.store import read_build

    rows = read_build(base / "labels").to_pylist()
    return sum(max(0, len(r["patterns"]) - 1) for r in rows if not r["accepted"] and r["error"] is None)
