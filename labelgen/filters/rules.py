"""Threshold rules and failure-pattern attribution, driven by one table (:data:`RULES_TABLE`).

Public: :class:`Rule`, :data:`RULES_TABLE`, :data:`SIGNALS_TABLE`, :data:`RULES`, :data:`PATTERNS`,
:data:`PATTERN_NAMES`, :data:`RULE_PATTERNS`, :data:`RULE_INPUTS`, :func:`rule`,
:func:`evaluate`, :class:`Verdicts`, :func:`verdict_row`, :func:`not_applicable_reason`, :func:`rules_markdown`; re-exported from :mod:`labelgen.thresholds`: :data:`THRESHOLD_KEYS`,
:data:`REJECT_KEYS`, :data:`ATTRIBUTION_KEYS`, :func:`packaged_defaults`,
:func:`normalise_filter_config`, :func:`thresholds_for`.

:data:`RULES_TABLE` is the one description of the rules: :func:`evaluate` applies it,
``labelgen calibrate`` (:mod:`labelgen.filters.calibrate`) derives the bounds it proposes from it,
``labelgen audit`` lists, plots and ranks by it, and ``docs/filters.md`` holds its Markdown
(:func:`rules_markdown`). Each rule fires on one metric (``kind`` ``min``: ``metric < key``;
``max``: ``metric > key``; ``bounds``: outside ``[lo, hi]``; ``flag``: the column is true). A
missing metric (null/NaN) never fires its rule: the rule is *not applicable* to that image
(:attr:`Verdicts.not_applicable`); so are the scale and shift rules for a degenerate alignment,
whose identity result (1, 0) says nothing, and so are the other alignment rules.
A missing ``overlap`` (the model outputs no mask: ``mask_source = none``) makes ``low_overlap``
not applicable. ``accepted`` is false exactly when at least one rule
fired. Rule ids are stable (they are stored in the shards' ``reasons``).

Pattern mapping (the image-quality signals of :data:`SIGNALS_TABLE` only attribute, they never
reject): ``bad_exposure = exposure > exposure_max``, ``blurred = sharpness < sharpness_min``, and
``bad_depth = (high_abs_rel or low_delta1) and not (alignment_collapse or far_depth_outliers)``:

* (a) semantic misinterpretation: ``low_overlap and not bad_exposure``
* (b) photometric instability: ``bad_exposure and (low_overlap or bad_depth)``
* (c) structural ambiguity: ``bad_depth and not bad_exposure and not blurred``
* (d) motion artifacts: ``bad_depth and not bad_exposure and blurred``
* (e) alignment ill-conditioning: any of ``few_lidar_points``, ``low_uv_spread``,
  ``scale_out_of_bounds``, ``shift_out_of_bounds``, ``degenerate_alignment``, ``ill_conditioned_fit``,
  ``shift_rel_out_of_bounds``
* ``collapse`` (labelgen's, not DVGT's): ``alignment_collapse`` or ``far_depth_outliers``:
  far-depth model outliers (a region the model puts at 10x the LiDAR's depth or more). They collapse
  plain ROE (the aligned depth much flatter than the LiDAR); the default alignment resists them, but
  the label still holds them. Either way the depth rules fire too and then measure the outliers, not
  the model's reading of the scene, so such an image is never (b)-(d).

Which alignment bounds are in force is the ``[filter] scale_bounds`` setting
(:mod:`labelgen.thresholds`): ``relative`` (default) keeps the unit-free checks
(``ill_conditioned_fit``, ``shift_rel_out_of_bounds``) and switches DVGT's absolute
``scale_out_of_bounds`` / ``shift_out_of_bounds`` off (their keys default to +-inf); ``absolute``
does the opposite with DVGT's packaged values. ``alignment_collapse`` is unit-free and on in both.

(d) requires normal exposure because a clipped image also loses its Laplacian energy: it would
look blurred, and the exposure is the better explanation. An image can carry several patterns.
A rule's ``patterns`` lists the patterns it can lead to; the tests check it against
:func:`evaluate`.

The ``[filter]`` config (keys, ranges, packaged per-dataset defaults) is :mod:`labelgen.thresholds`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from labelgen.manifests.schema import METRIC_NAMES
from labelgen.thresholds import (
    ATTRIBUTION_KEYS,
    REJECT_KEYS,
    THRESHOLD_KEYS,
    THRESHOLD_SPECS,
    normalise_filter_config,
    packaged_defaults,
    thresholds_for,
)

__all__ = [
    "RULES_VERSION",
    "Rule",
    "RULES_TABLE",
    "SIGNALS_TABLE",
    "RULES",
    "PATTERNS",
    "PATTERN_NAMES",
    "RULE_PATTERNS",
    "RULE_INPUTS",
    "THRESHOLD_KEYS",
    "REJECT_KEYS",
    "ATTRIBUTION_KEYS",
    "rule",
    "packaged_defaults",
    "normalise_filter_config",
    "thresholds_for",
    "evaluate",
    "Verdicts",
    "verdict_row",
    "not_applicable_reason",
    "rules_markdown",
]

RuleKind = Literal["min", "max", "bounds", "flag"]


@dataclass(frozen=True)
class Rule:
    """One rule (or, in :data:`SIGNALS_TABLE`, one attribution signal).

    ``metric``: the column it reads; ``kind``: ``min`` (fires when ``metric < threshold_keys[0]``),
    ``max`` (``metric > threshold_keys[0]``), ``bounds`` (``metric < threshold_keys[0]`` or
    ``metric > threshold_keys[1]``) or ``flag`` (the boolean column is true; no key);
    ``patterns``: the failure patterns it can lead to; ``doc``: one line for reports and docs;
    ``judged_when_degenerate``: false for rules on the alignment's own result.
    """

    id: str
    metric: str
    kind: RuleKind
    threshold_keys: tuple[str, ...]
    patterns: tuple[str, ...]
    doc: str
    judged_when_degenerate: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.patterns, str):
            raise ValueError(f"rule {self.id}: patterns is a tuple of pattern ids, e.g. ('b', 'c'), not a string")
        n_keys = {"min": 1, "max": 1, "bounds": 2, "flag": 0}[self.kind]
        if len(self.threshold_keys) != n_keys:
            raise ValueError(f"rule {self.id}: kind {self.kind!r} takes {n_keys} threshold keys")
        for key in self.threshold_keys:
            if THRESHOLD_SPECS[key].metric != self.metric:
                raise ValueError(f"rule {self.id}: {key} bounds {THRESHOLD_SPECS[key].metric}, not {self.metric}")

    def fires(self, values: np.ndarray, thresholds: Mapping[str, float]) -> np.ndarray:
        """Where the rule fires on ``values`` (float, NaN = missing; a flag fires on 1.0)."""
        with np.errstate(invalid="ignore"):
            if self.kind == "flag":
                return values == 1.0
            if self.kind == "min":
                return values < thresholds[self.threshold_keys[0]]
            if self.kind == "max":
                return values > thresholds[self.threshold_keys[0]]
            lo, hi = self.threshold_keys
            return (values < thresholds[lo]) | (values > thresholds[hi])

    def condition(self) -> str:
        """The firing condition as text, e.g. ``abs_rel > abs_rel_max``."""
        k = self.threshold_keys
        if self.kind == "flag":
            return f"{self.metric} is true"
        if self.kind == "min":
            return f"{self.metric} < {k[0]}"
        if self.kind == "max":
            return f"{self.metric} > {k[0]}"
        return f"{self.metric} < {k[0]} or {self.metric} > {k[1]}"


# Bumped when a rule's logic changes, so verdicts judged by older rules are re-judged on resume.
# 2: ill_conditioned_fit, shift_rel_out_of_bounds, alignment_collapse, far_depth_outliers; the collapse pattern.
RULES_VERSION = 2

RULES_TABLE: tuple[Rule, ...] = (
    Rule("low_overlap", "overlap", "min", ("overlap_min",), ("a", "b"),
         "the model's valid mask misses LiDAR pixels (sky or void where there is a surface)"),
    Rule("high_abs_rel", "abs_rel", "max", ("abs_rel_max",), ("b", "c", "d"),
         "the aligned depth disagrees with LiDAR on average"),
    Rule("low_delta1", "delta1", "min", ("delta1_min",), ("b", "c", "d"),
         "too few LiDAR pixels within 25 % of the aligned depth"),
    Rule("scale_out_of_bounds", "scale", "bounds", ("scale_min", "scale_max"), ("e",),
         "the alignment's scale is implausible (absolute: assumes metric model output)",
         judged_when_degenerate=False),
    Rule("shift_out_of_bounds", "shift", "bounds", ("shift_min", "shift_max"), ("e",),
         "the alignment's shift is implausible (absolute, in metres)", judged_when_degenerate=False),
    Rule("few_lidar_points", "lidar_points", "min", ("lidar_points_min",), ("e",),
         "too few LiDAR pixels to trust the alignment"),
    Rule("low_uv_spread", "uv_spread", "min", ("uv_spread_min",), ("e",),
         "the LiDAR pixels cover too small a part of the image"),
    Rule("degenerate_alignment", "degenerate", "flag", (), ("e",),
         "the alignment could not determine scale and shift"),
    Rule("ill_conditioned_fit", "scale_spread", "max", ("scale_spread_max",), ("e",),
         "the image's own LiDAR pixels do not pin the scale down: it moves between random halves",
         judged_when_degenerate=False),
    Rule("shift_rel_out_of_bounds", "shift_rel", "bounds", ("shift_rel_min", "shift_rel_max"), ("e",),
         "the shift is large for the scene's depths (shift / median LiDAR depth)", judged_when_degenerate=False),
    Rule("alignment_collapse", "structure_ratio", "min", ("structure_ratio_min",), ("collapse",),
         "the fit lost the LiDAR's structure (aligned depth far flatter than the LiDAR)",
         judged_when_degenerate=False),
    Rule("far_depth_outliers", "far_share", "max", ("far_share_max",), ("collapse",),
         "the label puts a region at 10x or more the LiDAR's depth (far-depth model outliers)",
         judged_when_degenerate=False),
)  # fmt: skip
# Attribution signals: evaluated like rules, they never reject; they pick the pattern.
SIGNALS_TABLE: tuple[Rule, ...] = (
    Rule("bad_exposure", "exposure", "max", ("exposure_max",), (), "a large share of clipped grey values"),
    Rule("blurred", "sharpness", "min", ("sharpness_min",), (), "little Laplacian energy (blur)"),
)
RULES: tuple[str, ...] = tuple(r.id for r in RULES_TABLE)
PATTERNS = ("a", "b", "c", "d", "e", "collapse")
PATTERN_NAMES: dict[str, str] = {
    "a": "semantic misinterpretation",
    "b": "photometric instability",
    "c": "structural ambiguity",
    "d": "motion artifacts",
    "e": "alignment ill-conditioning",
    "collapse": "far-depth outliers / alignment collapse",
}
# Which patterns each rule can lead to (for documentation and reports; `evaluate` is the truth).
RULE_PATTERNS: dict[str, tuple[str, ...]] = {r.id: r.patterns for r in RULES_TABLE}
# Columns the rules and signals read (shard columns; also what calibrate and re-judging load).
RULE_INPUTS: tuple[str, ...] = (*METRIC_NAMES, "scale", "shift", "degenerate")
_BY_ID = {r.id: r for r in RULES_TABLE + SIGNALS_TABLE}


def rule(rule_id: str) -> Rule:
    """The :class:`Rule` (or signal) with id ``rule_id``; ``KeyError`` for an unknown id."""
    return _BY_ID[rule_id]


@dataclass
class Verdicts:
    """Vectorised verdicts of N images, booleans: ``fired`` (N, len(RULES)), ``patterns`` (N, len(PATTERNS)),
    ``not_applicable`` (N, len(RULES): the rule could not judge the image, its metric is missing or,
    for scale/shift, the alignment is degenerate; such a rule never fires)."""

    fired: np.ndarray
    patterns: np.ndarray
    not_applicable: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.not_applicable is None:
            self.not_applicable = np.zeros_like(self.fired, dtype=bool)

    @property
    def accepted(self) -> np.ndarray:
        return ~self.fired.any(axis=1)

    def reasons(self, i: int) -> list[str]:
        return [r for r, f in zip(RULES, self.fired[i]) if f]

    def pattern_list(self, i: int) -> list[str]:
        return [p for p, f in zip(PATTERNS, self.patterns[i]) if f]

    def not_applicable_list(self, i: int) -> list[str]:
        return [r for r, f in zip(RULES, self.not_applicable[i]) if f]

    def rule_counts(self) -> dict[str, int]:
        return {r: int(n) for r, n in zip(RULES, self.fired.sum(axis=0))}

    def not_applicable_counts(self) -> dict[str, int]:
        return {r: int(n) for r, n in zip(RULES, self.not_applicable.sum(axis=0))}


def _col(metrics: Mapping[str, Any], name: str, n: int) -> np.ndarray:
    value = metrics.get(name)
    if value is None:
        return np.full(n, np.nan)
    # None entries become NaN, so missing metrics never fire (comparisons with NaN are False).
    arr = np.asarray(value if np.ndim(value) else [value], dtype=np.float64)
    return np.broadcast_to(arr, (n,))


def evaluate(metrics: Mapping[str, Any], thresholds: Mapping[str, float]) -> Verdicts:
    """Apply the rules and the pattern mapping to N images at once.

    ``metrics`` maps the :data:`RULE_INPUTS` (the metric columns, ``scale``, ``shift``,
    ``degenerate``) to scalars or length-N sequences (``None`` or
    NaN = missing; an absent ``degenerate`` means not degenerate); other keys (e.g. the rest of a
    shard row) are ignored. ``thresholds``: every key of :data:`THRESHOLD_KEYS`.
    """
    lengths = {np.size(metrics[k]) for k in RULE_INPUTS if metrics.get(k) is not None and np.ndim(metrics[k])}
    if len(lengths) > 1:
        raise ValueError(f"evaluate: metric columns have different lengths {sorted(lengths)}")
    n = lengths.pop() if lengths else 1
    cols = {k: _col(metrics, k, n) for k in RULE_INPUTS}
    if metrics.get("degenerate") is None:
        cols["degenerate"] = np.zeros(n)
    deg = cols["degenerate"] == 1.0
    fired = np.zeros((n, len(RULES_TABLE)), bool)
    na = np.zeros((n, len(RULES_TABLE)), bool)
    for j, r in enumerate(RULES_TABLE):
        values = cols[r.metric]
        fired[:, j] = r.fires(values, thresholds)
        na[:, j] = np.isnan(values)
        if not r.judged_when_degenerate:
            fired[:, j] &= ~deg
            na[:, j] |= deg
    f = {r.id: fired[:, j] for j, r in enumerate(RULES_TABLE)}
    bad_exposure, blurred = (s.fires(cols[s.metric], thresholds) for s in SIGNALS_TABLE)
    collapse = f["alignment_collapse"] | f["far_depth_outliers"]
    # Far-depth outliers (a collapsed fit, or a resisted one whose label holds them) make the depth
    # metrics measure them, not the model's reading of the scene: not (b)-(d).
    bad_depth = (f["high_abs_rel"] | f["low_delta1"]) & ~collapse
    alignment = np.zeros(n, bool)
    for r in RULES_TABLE:
        if r.patterns == ("e",):
            alignment |= f[r.id]
    pat = np.stack(
        [
            f["low_overlap"] & ~bad_exposure,
            bad_exposure & (f["low_overlap"] | bad_depth),
            bad_depth & ~bad_exposure & ~blurred,
            bad_depth & ~bad_exposure & blurred,
            alignment,
            collapse,
        ],
        axis=1,
    )
    return Verdicts(fired=fired, patterns=pat, not_applicable=na)


def verdict_row(metrics: Mapping[str, Any], thresholds: Mapping[str, float]) -> dict[str, Any]:
    """``{accepted, reasons, patterns}`` of one image (scalar metrics)."""
    v = evaluate(metrics, thresholds)
    return {"accepted": bool(v.accepted[0]), "reasons": v.reasons(0), "patterns": v.pattern_list(0)}


def not_applicable_reason(rule_id: str, row: Mapping[str, Any]) -> str | None:
    """Why rule ``rule_id`` could not judge ``row`` (a mapping with its shard columns), as one line
    such as ``overlap not applicable: the model outputs no mask``; ``None`` when the rule could judge it."""
    r = rule(rule_id)
    if not r.judged_when_degenerate and row.get("degenerate"):
        return f"{r.metric} not applicable: the alignment is degenerate"
    value = row.get(r.metric)
    if r.kind == "flag" or (value is not None and not (isinstance(value, float) and math.isnan(value))):
        return None
    if r.metric == "overlap" and row.get("mask_source") == "none":
        return "overlap not applicable: the model outputs no mask"
    if row.get("lidar_points") == 0:
        return f"{r.metric} not applicable: the image has no LiDAR pixel"
    if row.get("degenerate") and r.metric in _FIT_DERIVED:
        return f"{r.metric} not applicable: the alignment is degenerate"
    if row.get("mask_source") is None and r.metric in _NEW_METRICS:
        return f"{r.metric} not applicable: the build is older than this metric (run `labelgen upgrade OUT`)"
    if r.metric in _FIT_DERIVED:
        return f"{r.metric} not applicable: too few LiDAR pixels with a label to fit or score"
    return f"{r.metric} not applicable: the metric is missing"


# Metrics that need a (non-degenerate) fit.
_FIT_DERIVED = (
    "abs_rel",
    "delta1",
    "abs_rel_holdout",
    "delta1_holdout",
    "scale_spread",
    "shift_rel",
    "structure_ratio",
)
# Metrics added with METRICS_VERSION 2 (null in builds from before it until `labelgen upgrade`).
_NEW_METRICS = ("scale_spread", "shift_rel", "structure_ratio", "far_share", "abs_rel_holdout", "delta1_holdout")


def rules_markdown() -> str:
    """The Markdown table of :data:`RULES_TABLE` and :data:`SIGNALS_TABLE` (as in ``docs/filters.md``)."""
    lines = [
        "| rule id | fires when | threshold keys | patterns | meaning |",
        "|---|---|---|---|---|",
    ]
    for r in RULES_TABLE:
        cond = f"`{r.condition()}`" + ("" if r.judged_when_degenerate else " (not judged when `degenerate`)")
        keys = ", ".join(f"`{k}`" for k in r.threshold_keys) or "-"
        lines.append(f"| `{r.id}` | {cond} | {keys} | {', '.join(r.patterns)} | {r.doc} |")
    for s in SIGNALS_TABLE:
        keys = ", ".join(f"`{k}`" for k in s.threshold_keys)
        lines.append(f"| `{s.id}` (signal, never rejects) | `{s.condition()}` | {keys} | - | {s.doc} |")
    return "\n".join(lines) + "\n"
