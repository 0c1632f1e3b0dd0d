"""Audit data: reading a build's rows and aggregating them into an :class:`AuditContext`.

Public: :func:`load_rows`, :func:`read_full_rows`, :func:`load_manifest`, :func:`find_thresholds`,
:func:`sensitivity`, :func:`build_context`, :class:`AuditContext`, :class:`Histogram`,
:class:`SensitivityPanel`, :class:`SensitivityPlot`, :class:`Example`, :func:`not_applicable_rows`,
``SCALAR_COLUMNS``, ``PATTERN_NAMES``.

Everything except the examples comes from small scalar columns, read through :func:`load_rows`
(the one function that reads rows); depth maps and images are decoded only for the N worst
examples per pattern, from the row groups that hold them (:func:`read_full_rows`). Metric columns
may be absent or null (older builds, error rows): they are treated as missing, never as zero. The
rule list, kinds, threshold keys and patterns come from :data:`labelgen.filters.rules.RULES_TABLE`.

"Worst" example of a pattern: the largest relative exceedance of a threshold among the rules
that fired and can lead to that pattern (``(thr - v) / |thr|`` for a lower bound, ``(v - thr) /
|thr|`` for an upper bound, distance outside ``[lo, hi]`` over its width for bounds, infinite for
a degenerate alignment); ties go to the larger residual.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labelgen.filters.rules import PATTERN_NAMES, RULES, RULES_TABLE, SIGNALS_TABLE, Rule, not_applicable_reason
from labelgen.manifests.schema import METRIC_NAMES

__all__ = [
    "load_rows",
    "read_full_rows",
    "load_manifest",
    "find_thresholds",
    "sensitivity",
    "build_context",
    "AuditContext",
    "Histogram",
    "SensitivityPanel",
    "SensitivityPlot",
    "Example",
    "PictureRef",
    "iter_pictures",
    "SCALAR_COLUMNS",
    "TABLE_COLUMNS",
    "PATTERN_NAMES",
    "not_applicable_rows",
]

METRICS = list(METRIC_NAMES)
SCALAR_COLUMNS = [
    "dataset", "split", "scene", "frame_index", "camera", "image_path",
    "scale", "shift", "points", "residual", "degenerate", "mask_source", *METRICS,
    "accepted", "reasons", "patterns", "error",
]  # fmt: skip
# The columns of the report's table of every row (``verdict``: accepted, rejected or error).
TABLE_COLUMNS = [
    "dataset", "scene", "camera", "frame", "verdict", "rules", "patterns", *METRICS,
    "scale", "shift", "points", "residual", "mask_source", "image_path", "error",
]  # fmt: skip
# Rows that get pictures by default: the worst rejected rows and evenly spaced accepted ones.
PICTURES_REJECTED = 100
PICTURES_ACCEPTED = 20
# Metrics drawn on a log axis when they span a wide range.
_LOG_METRICS = ("sharpness", "lidar_points", "abs_rel", "abs_rel_holdout")
ERROR_CAP = 0.5


# --- reading -------------------------------------------------------------------------------------


def load_manifest(out: Path) -> tuple[dict[str, Any], list[str]]:
    """The build's manifest (rebuilt from the shards when ``manifest.json`` is missing) and warnings."""
    from labelgen.manifests.manifest import build_manifest
    from labelgen.manifests.manifest import load_manifest as _load

    out = Path(out)
    if (out / "manifest.json").exists():
        return _load(out), []
    if not any((out / "shards").glob("*.parquet")):
        raise FileNotFoundError(f"{out}: no manifest.json and no shards; is this a labelgen build folder?")
    return build_manifest(out), [
        "manifest.json is missing; the counts come from the shards alone (re-run the build to write it)."
    ]


def _shard_files(out: Path, manifest: dict[str, Any]) -> list[Path]:
    entries = manifest.get("shards")
    if isinstance(entries, list) and entries:
        return [out / e["path"] for e in entries if isinstance(e, dict) and e.get("path")]
    return sorted((out / "shards").glob("*.parquet"))


def load_rows(
    out: Path | str,
    columns: list[str] | None = None,
    manifest: dict[str, Any] | None = None,
    progress: bool = False,
) -> tuple[pa.Table, list[dict[str, Any]]]:
    """The ``columns`` (default :data:`SCALAR_COLUMNS`) of every row of the build in ``out`` as
    one table, plus ``_shard`` (index into the returned metadata list) and ``_row`` (row number in
    that shard), and each shard's metadata (``_path`` added; ``_missing`` for a shard the manifest
    names but that is gone).

    Label columns come from ``OUT/shards``, the verdict columns (``accepted``, ``reasons``,
    ``patterns``) from ``OUT/verdicts`` (joined by :func:`labelgen.manifests.store.read_scene`).
    Label columns a shard lacks become nulls, so builds from before a column existed still audit.
    This is the one place the audit reads rows.
    """
    from tqdm import tqdm

    from labelgen.manifests.schema import VERDICT_FIELDS, shard_schema, verdict_schema
    from labelgen.manifests.shards import read_shard_info
    from labelgen.manifests.store import read_scene

    out = Path(out)
    columns = list(SCALAR_COLUMNS if columns is None else columns)
    known = {f.name: f for f in [*shard_schema(), *verdict_schema()]}
    target = pa.schema([known[c] for c in columns])
    full = target.append(pa.field("_shard", pa.int32())).append(pa.field("_row", pa.int64()))
    paths = _shard_files(out, manifest if manifest is not None else {})
    tables, metas = [], []
    for k, path in enumerate(tqdm(paths, desc="audit: reading", unit="shard", disable=not progress)):
        if not path.is_file():
            metas.append({"_missing": True, "_path": str(path)})
            continue
        meta = read_shard_info(path).meta
        meta["_path"] = str(path)
        metas.append(meta)
        names = set(pq.ParquetFile(path).schema_arrow.names) | set(VERDICT_FIELDS)
        t = read_scene(out, path, [c for c in columns if c in names])
        cols = [
            t.column(f.name).cast(f.type) if f.name in t.column_names else pa.nulls(t.num_rows, f.type) for f in target
        ]
        cols += [pa.array(np.full(t.num_rows, k, np.int32)), pa.array(np.arange(t.num_rows, dtype=np.int64))]
        tables.append(pa.table(cols, schema=full))
    if not tables:
        return full.empty_table(), metas
    return pa.concat_tables(tables), metas


def read_full_rows(path: Path | str, row_ids: list[int]) -> dict[int, dict[str, Any]]:
    """Full label rows (with blobs) of a shard by row number, reading only the row groups that hold
    them (the verdict columns are not in label shards: take them from :func:`load_rows`)."""
    pf = pq.ParquetFile(path)
    starts = np.cumsum([0] + [pf.metadata.row_group(g).num_rows for g in range(pf.num_row_groups)])
    out = {}
    for g in sorted({int(np.searchsorted(starts, r, side="right") - 1) for r in row_ids}):
        t = pf.read_row_group(g)
        for r in row_ids:
            if starts[g] <= r < starts[g + 1]:
                out[r] = t.slice(r - int(starts[g]), 1).to_pylist()[0]
    return out


def _num(table: pa.Table, name: str) -> np.ndarray:
    """A numeric column as float64 with NaN for nulls."""
    col = table.column(name)
    arr = col.to_numpy(zero_copy_only=False)
    if arr.dtype == object:
        arr = np.array([np.nan if v is None else v for v in arr], dtype=np.float64)
    return arr.astype(np.float64, copy=False)


def _lists(table: pa.Table, name: str) -> list[list[str]]:
    return [v or [] for v in table.column(name).to_pylist()]


def find_thresholds(manifest: dict[str, Any], dataset: str | None) -> dict[str, float]:
    """The active thresholds of ``dataset`` from a manifest (defensively: absent keys are absent).

    Looks at ``manifest["thresholds"]`` then ``manifest["config"]["filter"]``; either may be flat
    ``{key: value}`` or per dataset ``{dataset: {key: value}}`` with a ``default`` table.
    """
    out: dict[str, float] = {}
    cfg = manifest.get("config") if isinstance(manifest.get("config"), dict) else {}
    for source in (cfg.get("filter"), manifest.get("thresholds")):  # later wins
        if not isinstance(source, dict):
            continue
        flat = {k: v for k, v in source.items() if not isinstance(v, dict)}
        table = source.get(dataset) if isinstance(source.get(dataset), dict) else source.get("default")
        for k, v in {**flat, **(table if isinstance(table, dict) else {})}.items():
            try:
                out[str(k)] = float(v)
            except (TypeError, ValueError):
                continue
    return out


# --- counting ------------------------------------------------------------------------------------


def _fired_matrix(reasons: list[list[str]], names: list[str] | tuple[str, ...]) -> np.ndarray:
    idx = {r: i for i, r in enumerate(names)}
    m = np.zeros((len(reasons), len(names)), bool)
    for i, rs in enumerate(reasons):
        for r in rs:
            if r in idx:
                m[i, idx[r]] = True
    return m


def _verdict_masks(table: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    err = table.column("error").is_valid().to_numpy(zero_copy_only=False)
    acc = table.column("accepted").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
    # Same precedence as labelgen.manifests.manifest.shard_summary: error, then accepted, else rejected.
    return err, acc & ~err, ~acc & ~err


def _count(table: pa.Table) -> dict[str, Any]:
    err, acc, rej = _verdict_masks(table)
    patterns: Counter[str] = Counter()
    rules: Counter[str] = Counter()
    for is_rej, pats, reas in zip(rej, _lists(table, "patterns"), _lists(table, "reasons")):
        if is_rej:
            patterns.update(pats)
            rules.update(reas)
    return {
        "images": table.num_rows,
        "accepted": int(acc.sum()),
        "rejected": int(rej.sum()),
        "errors": int(err.sum()),
        "patterns": dict(sorted(patterns.items())),
        "rules": dict(sorted(rules.items())),
    }


def _group_rows(table: pa.Table, by: str, rules: list[str]) -> list[dict[str, Any]]:
    keys = [str(k) for k in table.column(by).to_pylist()]
    err, acc, rej = _verdict_masks(table)
    fired = _fired_matrix(_lists(table, "reasons"), rules) & rej[:, None]
    pats = _fired_matrix(_lists(table, "patterns"), list(PATTERN_NAMES)) & rej[:, None]
    uniq, inv = np.unique(np.array(keys, dtype=object), return_inverse=True) if keys else ([], np.zeros(0, int))
    out = []
    for g, key in enumerate(uniq):
        m = inv == g
        out.append(
            {
                "key": key,
                "images": int(m.sum()),
                "accepted": int(acc[m].sum()),
                "rejected": int(rej[m].sum()),
                "errors": int(err[m].sum()),
                "rules": {r: int(fired[m, i].sum()) for i, r in enumerate(rules)},
                "patterns": {p: int(pats[m, i].sum()) for i, p in enumerate(PATTERN_NAMES)},
            }
        )
    out.sort(key=lambda r: (-r["rejected"] / max(r["images"], 1), r["key"]))
    return out


# --- sensitivity ---------------------------------------------------------------------------------


def sensitivity(
    values: np.ndarray,
    kind: str,
    grid: np.ndarray,
    other: float | None = None,
    rejected_by_others: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Images a rule would reject at each threshold in ``grid``: (by the rule alone, in total).

    ``kind``: ``min`` (rejects ``v < thr``), ``max`` (``v > thr``), ``range_lo`` / ``range_hi``
    (the lower / upper bound of a ``bounds`` rule moves, the other bound fixed at ``other``).
    ``rejected_by_others`` marks images another rule (or an error) rejects anyway; the total counts
    their union. Missing values (NaN) never fire, as in the filter. Vectorised with a sorted search.
    """
    values = np.asarray(values, np.float64)
    others = np.zeros(values.shape, bool) if rejected_by_others is None else np.asarray(rejected_by_others, bool)
    ok = np.isfinite(values)

    def count(v: np.ndarray) -> np.ndarray:
        s = np.sort(v[np.isfinite(v)])
        if kind == "min":
            return np.searchsorted(s, grid, side="left")  # v < thr
        if kind == "max":
            return s.size - np.searchsorted(s, grid, side="right")  # v > thr
        if kind == "range_lo":
            fixed = s.size - np.searchsorted(s, other, side="right")  # v > hi
            return np.searchsorted(s, np.minimum(grid, other), side="left") + fixed
        if kind == "range_hi":
            fixed = np.searchsorted(s, other, side="left")  # v < lo
            return s.size - np.searchsorted(s, np.maximum(grid, other), side="right") + fixed
        raise ValueError(f"sensitivity: unknown kind {kind!r}")

    alone = count(np.where(ok, values, np.nan))
    total = count(np.where(ok & ~others, values, np.nan)) + int(others.sum())
    return alone, total


def _sweeps(r: Rule) -> list[tuple[str, int]]:
    """(sensitivity kind, index of the moving key) of each panel of a rule's sensitivity plot."""
    if r.kind == "bounds":
        return [("range_lo", 0), ("range_hi", 1)]
    return [(r.kind, 0)]


def _quantile_detail(values: np.ndarray, kind: str, other: float | None) -> str:
    """How many images the rule alone rejects if its threshold sat at the 1/5/10% quantile of the metric."""
    fin = values[np.isfinite(values)]
    if fin.size == 0:
        return ""
    parts = []
    for q in (1, 5, 10):
        qq = q if kind in ("min", "range_lo") else 100 - q
        t = float(np.percentile(fin, qq))
        alone, _ = sensitivity(values, kind, np.array([t]), other)
        parts.append(f"p{qq:g}={t:.4g}: {int(alone[0])}")
    return "; ".join(parts)


# --- context -------------------------------------------------------------------------------------


@dataclass
class Histogram:
    """One metric's histogram: finite values, how many are missing, and the threshold lines.

    ``lines``: (key, dataset, value, style), style ``"--"`` for a rejection threshold and ``":"``
    for an attribution threshold.
    """

    metric: str
    values: np.ndarray
    missing: int
    log: bool
    lines: list[tuple[str, str, float, str]]
    several_datasets: bool
    # the finite values of the accepted and of the rejected rows (error rows are in neither)
    accepted: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rejected: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # the thresholds set to +-inf (disabled: they never fire), as (key, dataset, value): no line is drawn
    disabled: list[tuple[str, str, float]] = field(default_factory=list)


@dataclass
class SensitivityPanel:
    """One dataset's curve of one moving key: rejects alone / in total over ``grid``; the active
    threshold and what it rejects (None when unknown)."""

    dataset: str
    key: str
    grid: np.ndarray
    alone: np.ndarray
    total: np.ndarray
    active: float | None
    active_alone: int | None


@dataclass
class SensitivityPlot:
    """The sensitivity figure of one rule: one subplot per moving key (``bounds``: lower, upper)."""

    rule: str
    metric: str
    subplots: list[tuple[str, list[SensitivityPanel]]]  # (moving key, panels per dataset)
    bounds: bool
    several_datasets: bool


@dataclass
class Example:
    """One worst example: the full row (blobs included), its image or why there is none."""

    pattern: str
    rank: int
    row: dict[str, Any]
    severity: float
    image: np.ndarray | None
    image_note: str | None
    index: int = -1  # the row's position in the report's table (AuditContext.table_rows)

    @property
    def scalars(self) -> dict[str, Any]:
        return {k: self.row.get(k) for k in SCALAR_COLUMNS}


@dataclass
class PictureRef:
    """A row that gets pictures: its position in the table, its label shard and row number there,
    the dataset root (for the camera image) and why it was picked (``worst``, ``rejected``, ``accepted``)."""

    index: int
    shard: Path
    row: int
    root: str | None
    why: str


@dataclass
class AuditContext:
    """Everything the report shows, computed from the build (no figures, no HTML)."""

    out: Path
    title: str
    datasets: list[str]
    model: str
    config_sha256: str  # the label hash (config_sha256 of older builds)
    verdict_sha256: str
    when: str
    by: str
    warnings: list[str]
    counts: dict[str, Any]  # images, accepted, rejected, errors, patterns {p: n}, rules {id: n}
    n_scenes: int
    failed_scenes: list[dict[str, Any]]
    rules: list[str]  # RULES, then unknown ids found in the build
    thresholds: dict[str, dict[str, float]]  # per dataset
    groups: list[tuple[str, list[dict[str, Any]]]]  # (camera|scene|dataset, per-group counts)
    histograms: list[Histogram]
    sensitivities: list[SensitivityPlot]
    sensitivity_rows: list[dict[str, Any]]
    alignment: dict[str, Any]  # scale, shift (Histogram), points, residual, accepted, rejected
    examples: dict[str, list[Example]]
    n_examples: int
    error_rows: list[dict[str, Any]]
    # per rule: {"rule", "count", "reasons": [(why, images)]}: images the rule could not judge and why
    not_applicable: list[dict[str, Any]] = field(default_factory=list)
    error_cap: float = ERROR_CAP
    t0: float = field(default_factory=time.perf_counter)
    # every row of the build, one list per row in TABLE_COLUMNS order (JSON-ready: NaN -> None)
    table_columns: list[str] = field(default_factory=lambda: list(TABLE_COLUMNS))
    table_rows: list[list[Any]] = field(default_factory=list)
    pictures: list[PictureRef] = field(default_factory=list)  # the rows that get pictures, in table order
    picture_policy: dict[str, int] = field(default_factory=dict)  # rejected, accepted: the caps used

    @property
    def by_rows(self) -> list[dict[str, Any]]:
        return self.groups[0][1]


def _dataset_masks(table: pa.Table, thr_by_ds: dict[str, dict[str, float]]) -> dict[str, np.ndarray]:
    datasets = np.array([str(d) for d in table.column("dataset").to_pylist()], dtype=object)
    if len(thr_by_ds) <= 1:
        return {ds: np.ones(table.num_rows, bool) for ds in thr_by_ds}
    return {ds: datasets == ds for ds in thr_by_ds}


def _threshold_lines(keys: tuple[str, ...], thr_by_ds: dict[str, dict[str, float]], style: str) -> list:
    return [
        (key, ds, float(thr[key]), style)
        for ds, thr in sorted(thr_by_ds.items())
        for key in keys
        if key in thr and math.isfinite(thr[key])
    ]


def _disabled(keys: tuple[str, ...], thr_by_ds: dict[str, dict[str, float]]) -> list[tuple[str, str, float]]:
    """The thresholds among ``keys`` set to +-inf (disabled), as (key, dataset, value)."""
    return [
        (key, ds, float(thr[key]))
        for ds, thr in sorted(thr_by_ds.items())
        for key in keys
        if key in thr and math.isinf(thr[key])
    ]


def disabled_text(items: list[tuple[str, str, float]], several_datasets: bool) -> str:
    """``scale_min = -inf, scale_max = inf: disabled (never fire)`` for a plot's note ("" for none)."""
    if not items:
        return ""
    names = ", ".join(f"{k} = {v:g}" + (f" ({ds})" if several_datasets else "") for k, ds, v in items)
    return f"{names}: disabled (never fire{'s' if len(items) == 1 else ''})"


def _histograms(table: pa.Table, thr_by_ds: dict[str, dict[str, float]]) -> list[Histogram]:
    keys_of: dict[str, tuple[tuple[str, ...], str]] = {}
    for r in RULES_TABLE:
        if r.kind != "flag":
            keys_of[r.metric] = (r.threshold_keys, "--")
    for s in SIGNALS_TABLE:
        keys_of[s.metric] = (s.threshold_keys, ":")
    _, acc, rej = _verdict_masks(table)
    out = []
    for name in METRICS:
        values = _num(table, name)
        keys, style = keys_of.get(name, ((), "--"))
        fin = np.isfinite(values)
        out.append(
            Histogram(
                metric=name,
                values=values[fin],
                missing=int((~fin).sum()),
                log=name in _LOG_METRICS,
                lines=_threshold_lines(keys, thr_by_ds, style),
                several_datasets=len(thr_by_ds) > 1,
                accepted=values[fin & acc],
                rejected=values[fin & rej],
                disabled=_disabled(keys, thr_by_ds),
            )
        )
    return out


def _sensitivities(
    table: pa.Table, thr_by_ds: dict[str, dict[str, float]]
) -> tuple[list[SensitivityPlot], list[dict[str, Any]]]:
    """One plot per threshold rule (all datasets); rows of a table: rejections at the active
    threshold and at quantiles."""
    err, _, rej = _verdict_masks(table)
    reasons = _lists(table, "reasons")
    masks = _dataset_masks(table, thr_by_ds)
    plots, rows = [], []
    for r in RULES_TABLE:
        if r.kind == "flag":
            n = int(np.sum(table.column(r.metric).fill_null(False).to_numpy(zero_copy_only=False)))
            rows.append({"rule": r.id, "dataset": "all", "threshold": "(flag)", "rejects": n, "detail": ""})
            continue
        keys = r.threshold_keys
        values_all = _num(table, r.metric)
        if not r.judged_when_degenerate:  # the filter ignores the bounds of a degenerate alignment
            deg = table.column("degenerate").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
            values_all = np.where(deg, np.nan, values_all)
        others_all = err | (rej & np.array([any(x != r.id for x in rs) for rs in reasons], bool))
        subplots = []
        for sk, key_i in _sweeps(r):
            key = keys[key_i]
            panels = []
            for ds, thr in sorted(thr_by_ds.items()):
                m = masks[ds]
                values, others = values_all[m], others_all[m]
                fin = values[np.isfinite(values)]
                active = thr.get(key)
                if fin.size == 0:
                    rows.append(
                        {
                            "rule": r.id,
                            "dataset": ds,
                            "threshold": key,
                            "rejects": "-",
                            "detail": "no values (metric column missing or null)",
                        }
                    )
                    continue
                lo, hi = np.percentile(fin, [0.5, 99.5])
                if active is not None and math.isfinite(active):
                    lo, hi = min(lo, active), max(hi, active)
                pad = 0.05 * max(hi - lo, 1e-6)
                grid = np.linspace(lo - pad, hi + pad, 200)
                other = None
                if sk.startswith("range"):
                    other = thr.get(keys[1 - key_i], np.inf if sk == "range_lo" else -np.inf)
                alone, total = sensitivity(values, sk, grid, other, others)
                a_now = None
                if active is not None and not math.isnan(active):
                    # a +-inf bound is off: what the rule alone rejects then (a range's other bound may still fire)
                    a_now = int(sensitivity(values, sk, np.array([active]), other, others)[0][0])
                    off = math.isinf(active)
                    rows.append(
                        {
                            "rule": r.id,
                            "dataset": ds,
                            "threshold": f"{key} = {active:g}" + (": disabled (±inf)" if off else ""),
                            "rejects": a_now,
                            "detail": ("off: this bound never fires; " if off else "")
                            + _quantile_detail(values, sk, other),
                        }
                    )
                else:
                    rows.append(
                        {
                            "rule": r.id,
                            "dataset": ds,
                            "threshold": f"{key} unknown",
                            "rejects": "-",
                            "detail": "the manifest's config sets no value for it",
                        }
                    )
                panels.append(SensitivityPanel(ds, key, grid, alone, total, active, a_now))
            subplots.append((key, panels))
        plots.append(SensitivityPlot(r.id, r.metric, subplots, r.kind == "bounds", len(thr_by_ds) > 1))
    return plots, rows


def not_applicable_rows(row: dict[str, Any]) -> list[str]:
    """One line per rule that could not judge ``row`` (its stored columns), e.g.
    ``overlap not applicable: the model outputs no mask`` (error rows: none)."""
    if row.get("error") is not None:
        return []
    lines = []
    for r in RULES_TABLE:
        why = not_applicable_reason(r.id, row)
        if why is not None and why not in lines:
            lines.append(why)
    return lines


def _not_applicable(table: pa.Table) -> list[dict[str, Any]]:
    """Per rule: how many error-free images it could not judge and why (grouped by the few columns
    the reason depends on, so the cost does not grow with the rows)."""
    err = table.column("error").is_valid().to_numpy(zero_copy_only=False)
    deg = table.column("degenerate").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
    ms = np.array([str(v) if v is not None else "" for v in table.column("mask_source").to_pylist()], dtype=object)
    lp0 = _num(table, "lidar_points") == 0
    out = []
    for r in RULES_TABLE:
        if r.kind == "flag":
            continue
        missing = ~np.isfinite(_num(table, r.metric))
        na = (missing | (deg & (not r.judged_when_degenerate))) & ~err
        reasons: Counter[str] = Counter()
        if na.any():
            keys = Counter(zip(deg[na], ms[na], lp0[na], missing[na]))
            for (d, m, z, miss), n in keys.items():
                row = {
                    r.metric: None if miss else 1.0,
                    "degenerate": bool(d),
                    "mask_source": m or None,
                    "lidar_points": 0 if z else 1,
                }
                reasons[not_applicable_reason(r.id, row) or f"{r.metric} not applicable"] += n
        out.append({"rule": r.id, "count": int(na.sum()), "reasons": reasons.most_common()})
    return out


def _alignment(table: pa.Table, thr_by_ds: dict[str, dict[str, float]]) -> dict[str, Any]:
    _, acc, rej = _verdict_masks(table)
    out: dict[str, Any] = {}
    for r in RULES_TABLE:
        if r.metric in ("scale", "shift"):
            values = _num(table, r.metric)
            fin = np.isfinite(values)
            out[r.metric] = Histogram(
                metric=r.metric,
                values=values[fin],
                missing=int((~fin).sum()),
                log=False,
                lines=_threshold_lines(r.threshold_keys, thr_by_ds, "--"),
                several_datasets=len(thr_by_ds) > 1,
                accepted=values[fin & acc],
                rejected=values[fin & rej],
                disabled=_disabled(r.threshold_keys, thr_by_ds),
            )
    out.update(points=_num(table, "points"), residual=_num(table, "residual"), accepted=acc, rejected=rej)
    return out


def _exceedance(values: np.ndarray, kind: str, thr: list[float]) -> np.ndarray:
    """Relative distance beyond the threshold (NaN where the value is missing or thresholds are unknown)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        if kind == "min" and len(thr) == 1:
            return (thr[0] - values) / max(abs(thr[0]), 1e-9)
        if kind == "max" and len(thr) == 1:
            return (values - thr[0]) / max(abs(thr[0]), 1e-9)
        if kind == "bounds" and len(thr) == 2:
            width = max(thr[1] - thr[0], 1e-9) if math.isfinite(thr[1] - thr[0]) else 1.0
            return np.maximum(thr[0] - values, values - thr[1]) / width
    return np.full(values.shape, np.nan)


def _severity(table: pa.Table, thr_by_ds: dict[str, dict[str, float]]) -> dict[str, np.ndarray]:
    """Per pattern: severity of each row (NaN where the row does not carry the pattern)."""
    _, _, rej = _verdict_masks(table)
    fired = _fired_matrix(_lists(table, "reasons"), RULES)
    pats = _fired_matrix(_lists(table, "patterns"), list(PATTERN_NAMES)) & rej[:, None]
    masks = _dataset_masks(table, thr_by_ds)
    exceed = np.full((table.num_rows, len(RULES_TABLE)), np.nan)
    for i, r in enumerate(RULES_TABLE):
        if r.kind == "flag":
            exceed[:, i] = np.where(fired[:, i], np.inf, np.nan)
            continue
        values = _num(table, r.metric)
        for ds, thr in thr_by_ds.items():
            m = masks[ds]
            exceed[m, i] = _exceedance(values[m], r.kind, [thr[k] for k in r.threshold_keys if k in thr])
        # Rules that fired but whose threshold is unknown still rank above those that did not.
        exceed[:, i] = np.where(fired[:, i], np.nan_to_num(exceed[:, i], nan=0.0), np.nan)
    out = {}
    for j, p in enumerate(PATTERN_NAMES):
        relevant = [i for i, r in enumerate(RULES_TABLE) if p in r.patterns]
        sev = np.full(table.num_rows, -np.inf)
        if relevant:
            sub = exceed[:, relevant]
            has = np.isfinite(sub) | np.isinf(sub)
            sev = np.where(has.any(axis=1), np.nanmax(np.where(has, sub, -np.inf), axis=1), -np.inf)
        out[p] = np.where(pats[:, j], sev, np.nan)
    return out


def _worst(table: pa.Table, sev: np.ndarray, n: int) -> list[int]:
    idx = np.nonzero(~np.isnan(sev))[0]
    if idx.size == 0:
        return []
    res = np.nan_to_num(_num(table, "residual")[idx], nan=-np.inf)
    order = np.lexsort((-res, -sev[idx]))  # primary: severity desc; ties: residual desc
    return [int(i) for i in idx[order[:n]]]


def _examples(
    table: pa.Table, metas: list[dict[str, Any]], sev: dict[str, np.ndarray], n: int, progress: bool
) -> dict[str, list[Example]]:
    from tqdm import tqdm

    from labelgen.audit.inspect import row_image

    picks = {p: _worst(table, sev[p], n) for p in PATTERN_NAMES}
    shard_ids = table.column("_shard").to_numpy()
    row_ids = table.column("_row").to_numpy()
    need: dict[int, set[int]] = {}
    for idx in (i for ids in picks.values() for i in ids):
        need.setdefault(int(shard_ids[idx]), set()).add(int(row_ids[idx]))
    full: dict[tuple[int, int], dict[str, Any]] = {}
    for s, rows in need.items():
        for r, row in read_full_rows(Path(metas[s]["_path"]), sorted(rows)).items():
            full[(s, r)] = row
    result: dict[str, list[Example]] = {}
    todo = [(p, rank, idx) for p, ids in picks.items() for rank, idx in enumerate(ids)]
    for p, rank, idx in tqdm(todo, desc="audit: examples", unit="img", disable=not progress):
        s, r = int(shard_ids[idx]), int(row_ids[idx])
        # the label shard's full row (blobs) with the scalar and verdict columns read by load_rows
        scalars = {k: v for k, v in table.slice(idx, 1).to_pylist()[0].items() if not k.startswith("_")}
        row = {**full[(s, r)], **scalars}
        image, why = row_image(row, metas[s].get("root"))
        result.setdefault(p, []).append(Example(p, rank, row, float(sev[p][idx]), image, why, index=idx))
    return result


def _table_rows(table: pa.Table) -> list[list[Any]]:
    """Every row in :data:`TABLE_COLUMNS` order, JSON-ready (floats to 5 significant digits, NaN -> None)."""
    err, acc, _ = _verdict_masks(table)
    verdict = np.where(err, "error", np.where(acc, "accepted", "rejected")).tolist()
    source = {"frame": "frame_index", "rules": "reasons"}

    def floats(name: str) -> list[Any]:
        return [float(f"{v:.5g}") if math.isfinite(v) else None for v in _num(table, name).tolist()]

    numeric = {*METRICS, "scale", "shift", "points", "residual"}
    cols = []
    for c in TABLE_COLUMNS:
        if c == "verdict":
            cols.append(verdict)
        elif c in ("rules", "patterns"):
            cols.append(_lists(table, source.get(c, c)))
        elif c in numeric:
            cols.append(floats(c))
        else:
            cols.append(table.column(source.get(c, c)).to_pylist())
    return [list(r) for r in zip(*cols)] if table.num_rows else []


def _picture_rows(
    table: pa.Table,
    metas: list[dict[str, Any]],
    sev: dict[str, np.ndarray],
    examples: dict[str, list[Example]],
    rejected: int,
    accepted: int,
) -> list[PictureRef]:
    """The rows that get pictures: every worst example, the ``rejected`` most severe rejected rows
    (all of them when there are fewer), ``accepted`` accepted rows evenly spaced over the build."""
    _, acc, rej = _verdict_masks(table)
    why: dict[int, str] = {ex.index: "worst" for items in examples.values() for ex in items}
    worst = np.full(table.num_rows, -np.inf)
    for v in sev.values():
        worst = np.fmax(worst, np.where(np.isnan(v), -np.inf, v))
    rej_idx = np.nonzero(rej)[0]
    if rej_idx.size and rejected > 0:
        res = np.nan_to_num(_num(table, "residual")[rej_idx], nan=-np.inf)
        for i in rej_idx[np.lexsort((rej_idx, -res, -worst[rej_idx]))[:rejected]]:
            why.setdefault(int(i), "rejected")
    acc_idx = np.nonzero(acc)[0]
    if acc_idx.size and accepted > 0:
        take = np.unique(np.rint(np.linspace(0, acc_idx.size - 1, min(accepted, acc_idx.size))).astype(int))
        for i in acc_idx[take]:
            why.setdefault(int(i), "accepted")
    shard_ids = table.column("_shard").to_numpy()
    row_ids = table.column("_row").to_numpy()
    return [
        PictureRef(i, Path(metas[shard_ids[i]]["_path"]), int(row_ids[i]), metas[shard_ids[i]].get("root"), w)
        for i, w in sorted(why.items())
    ]


def iter_pictures(ctx: AuditContext, refs: list[PictureRef] | None = None) -> Iterator[Example]:
    """Yield an :class:`Example` (full row with blobs, camera image) for each picture row of
    ``ctx`` (or ``refs``), reading one shard's row groups at a time."""
    from labelgen.audit.inspect import row_image

    refs = ctx.pictures if refs is None else refs
    cols = ctx.table_columns
    by_shard: dict[Path, list[PictureRef]] = {}
    for ref in refs:
        by_shard.setdefault(ref.shard, []).append(ref)
    for shard, items in by_shard.items():
        full = read_full_rows(shard, [r.row for r in items])
        for ref in items:
            scalars = dict(zip(cols, ctx.table_rows[ref.index]))
            row = {**full[ref.row], "reasons": scalars["rules"], "patterns": scalars["patterns"]}
            row["accepted"] = scalars["verdict"] == "accepted"
            image, note = row_image(row, ref.root)
            yield Example(ref.why, 0, row, math.nan, image, note, index=ref.index)


def build_context(
    out: Path | str,
    examples: int = 3,
    by: str = "camera",
    progress: bool = False,
    pictures_rejected: int = PICTURES_REJECTED,
    pictures_accepted: int = PICTURES_ACCEPTED,
) -> AuditContext:
    """Read the build in ``out`` and aggregate everything the report shows.

    ``by`` (``camera``, ``scene`` or ``dataset``) picks the breakdown shown first; per-camera and
    per-scene tables are always computed. ``examples``: worst examples per pattern (0: none, and no
    depth blob is decoded here). ``pictures_rejected`` / ``pictures_accepted``: how many of the
    most severe rejected rows and of the (evenly spaced) accepted rows get pictures besides the
    examples (:attr:`AuditContext.pictures`; nothing is decoded for them here).
    """
    if by not in ("camera", "scene", "dataset"):
        raise ValueError(f"--by must be camera, scene or dataset, not {by!r}")
    t0 = time.perf_counter()
    out = Path(out).resolve()  # absolute: the page's header, banner and commands work from any folder
    manifest, warnings = load_manifest(out)
    table, metas = load_rows(out, SCALAR_COLUMNS, manifest=manifest, progress=progress)
    for m in metas:
        if m.get("_missing"):
            warnings.append(f"{m['_path']}: shard named in the manifest is missing (run `labelgen verify`).")
    metas_ok = [m for m in metas if not m.get("_missing")]
    counts = _count(table)
    mt = manifest.get("totals") or {}
    for key in ("images", "accepted", "rejected", "errors"):
        if key in mt and mt[key] != counts[key]:
            warnings.append(
                f"manifest totals.{key} = {mt[key]} but the shards hold {counts[key]} (run `labelgen verify`)."
            )
    if isinstance(manifest.get("patterns"), dict) and manifest["patterns"] != counts["patterns"]:
        warnings.append(f"manifest patterns {manifest['patterns']} differ from the shards' {counts['patterns']}.")

    datasets = sorted({str(d) for d in table.column("dataset").to_pylist()}) or [str(manifest.get("dataset"))]
    thr_by_ds = {ds: find_thresholds(manifest, ds) for ds in datasets}
    if not any(thr_by_ds.values()):
        warnings.append("no filter thresholds in the manifest config: histograms are drawn without threshold lines.")
    rules = list(RULES) + sorted(set(counts["rules"]) - set(RULES))
    order = [by] + [g for g in ("camera", "scene") if g != by]
    groups = [(g, _group_rows(table, g, rules)) for g in order]
    sens_plots, sens_rows = _sensitivities(table, thr_by_ds)
    sev = _severity(table, thr_by_ds)
    ex = _examples(table, metas, sev, max(0, int(examples)), progress) if examples > 0 else {}
    n_rej, n_acc = max(0, int(pictures_rejected)), max(0, int(pictures_accepted))
    err_mask = table.column("error").is_valid().to_numpy(zero_copy_only=False)
    error_rows = (
        table.filter(pa.array(err_mask)).select(["scene", "frame_index", "camera", "image_path", "error"]).to_pylist()
    )
    model = manifest.get("model") or {}
    return AuditContext(
        out=out,
        title=f"labelgen audit: {out.parent.name}/{out.name}" if out.parent.name else f"labelgen audit: {out}",
        datasets=datasets,
        model=" ".join(str(model.get(k)) for k in ("backend", "name", "file") if model.get(k)) or "-",
        config_sha256=str(manifest.get("label_sha256") or manifest.get("config_sha256") or "-"),
        verdict_sha256=str(manifest.get("verdict_sha256") or "-"),
        when=time.strftime("%Y-%m-%d %H:%M"),
        by=by,
        warnings=warnings,
        counts=counts,
        n_scenes=len({m.get("scene") for m in metas_ok}),
        failed_scenes=[f for f in manifest.get("failed_scenes") or [] if isinstance(f, dict)],
        rules=rules,
        thresholds=thr_by_ds,
        groups=groups,
        histograms=_histograms(table, thr_by_ds),
        sensitivities=sens_plots,
        sensitivity_rows=sens_rows,
        alignment=_alignment(table, thr_by_ds),
        examples=ex,
        n_examples=int(examples),
        error_rows=error_rows,
        not_applicable=_not_applicable(table),
        t0=t0,
        table_rows=_table_rows(table),
        pictures=_picture_rows(table, metas, sev, ex, n_rej, n_acc),
        picture_policy={"rejected": n_rej, "accepted": n_acc},
    )
