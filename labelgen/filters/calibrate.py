"""Thresholds from a build's own metric distribution, by percentile (``labelgen calibrate``).

Public: :data:`DEFAULT_DROPS`, :data:`METRIC_BOUNDS`, :func:`parse_drop`, :func:`load_build_metrics`,
:func:`propose_thresholds`, :func:`rejection_table`, :func:`format_table`, :func:`calibrated_config`,
:func:`calibrate_build`.

DVGT chose its per-dataset thresholds by looking at where each metric's distribution has its tail.
``--drop METRIC=P%`` asks for the threshold that rejects the worst ``P`` percent of the images on
that metric alone:

* upper-bounded metric (``abs_rel``): ``abs_rel_max = percentile(abs_rel, 100 - P)``;
* lower-bounded metrics (``delta1``, ``overlap``, ``lidar_points``, ``uv_spread``):
  ``<metric>_min = percentile(values, P)``;
* two-sided (``scale``, ``shift``): ``P / 2`` percent in each tail,
  ``min = percentile(P / 2)``, ``max = percentile(100 - P / 2)``.

Percentiles are numpy's default (linear interpolation between order statistics, ``method="linear"``).
Only rows without an error enter, and only their finite values (``scale``/``shift`` of degenerate
alignments are left out). ``P = 0`` puts the bound at the extreme value (rejects nothing on that
metric); ``METRIC=keep`` keeps the current threshold. The attribution thresholds (``exposure_max``,
``sharpness_min``) are kept. Because the rules combine, the images rejected overall are at most the
sum of the per-rule drops; the printed table shows both.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from labelgen.errors import BuildFolderError, ConfigError
from labelgen.filters.rules import RULE_INPUTS, evaluate, thresholds_for
from labelgen.manifests.shards import META_KEY

__all__ = [
    "DEFAULT_DROPS",
    "METRIC_BOUNDS",
    "parse_drop",
    "load_build_metrics",
    "propose_thresholds",
    "rejection_table",
    "format_table",
    "calibrated_config",
    "calibrate_build",
    "BuildMetrics",
]

# Percent of images each metric's rule may reject when the user gives no --drop for it.
DEFAULT_DROPS: dict[str, float] = {
    "abs_rel": 5.0,
    "delta1": 5.0,
    "overlap": 5.0,
    "lidar_points": 2.0,
    "uv_spread": 2.0,
    "scale": 2.0,
    "shift": 2.0,
}
# metric -> (lower-bound key or None, upper-bound key or None, rule id)
METRIC_BOUNDS: dict[str, tuple[str | None, str | None, str]] = {
    "abs_rel": (None, "abs_rel_max", "high_abs_rel"),
    "delta1": ("delta1_min", None, "low_delta1"),
    "overlap": ("overlap_min", None, "low_overlap"),
    "lidar_points": ("lidar_points_min", None, "few_lidar_points"),
    "uv_spread": ("uv_spread_min", None, "low_uv_spread"),
    "scale": ("scale_min", "scale_max", "scale_out_of_bounds"),
    "shift": ("shift_min", "shift_max", "shift_out_of_bounds"),
}
KEEP = "keep"


def parse_drop(items: list[str] | tuple[str, ...]) -> dict[str, float | str]:
    """``["abs_rel=5%", "scale=2", "shift=keep"]`` -> ``{"abs_rel": 5.0, "scale": 2.0, "shift": "keep"}``."""
    out: dict[str, float | str] = {}
    for item in items:
        m = re.fullmatch(r"\s*([A-Za-z_0-9]+)\s*=\s*(.+?)\s*", item)
        if not m:
            raise ConfigError(f"--drop {item!r}: expected METRIC=PERCENT, e.g. abs_rel=5%")
        name, value = m.group(1), m.group(2)
        if name not in METRIC_BOUNDS:
            raise ConfigError(f"--drop {item!r}: unknown metric {name!r}; calibratable: {', '.join(METRIC_BOUNDS)}")
        if value.lower() == KEEP:
            out[name] = KEEP
            continue
        try:
            p = float(value.rstrip("%"))
        except ValueError:
            raise ConfigError(f"--drop {item!r}: {value!r} is not a percentage (e.g. 5% or 2.5) or 'keep'") from None
        if not 0.0 <= p <= 100.0:
            raise ConfigError(f"--drop {item!r}: the percentage must be between 0 and 100")
        out[name] = p
    return out


@dataclass
class BuildMetrics:
    """The metric columns of a build's error-free rows (float arrays, NaN = missing) and its metadata."""

    columns: dict[str, np.ndarray]
    dataset: str | None
    config: dict[str, Any]
    rows: int


def load_build_metrics(out: Path) -> BuildMetrics:
    """Read the metric columns (only those; no depth blobs) of every shard in ``OUT/shards``."""
    out = Path(out)
    shards = sorted((out / "shards").glob("*.parquet"))
    if not shards:
        raise FileNotFoundError(f"{out / 'shards'}: no shards; run `labelgen build --out {out}` first")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in RULE_INPUTS}
    dataset, config = None, {}
    for path in shards:
        pf = pq.ParquetFile(path)
        raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
        if raw is None:
            raise BuildFolderError(f"{path}: not a labelgen shard (no 'labelgen' key in the Parquet metadata)")
        meta = json.loads(raw)
        if dataset is None:
            dataset, config = meta.get("dataset"), meta.get("config") or {}
        elif meta.get("dataset") != dataset:
            raise BuildFolderError(f"{path}: shard of dataset {meta.get('dataset')!r} in a build of {dataset!r}")
        table = pq.read_table(path, columns=[*RULE_INPUTS, "error"])
        ok = np.asarray([e is None for e in table.column("error").to_pylist()], dtype=bool)
        for k in RULE_INPUTS:
            parts[k].append(np.asarray(table.column(k).to_pylist(), dtype=np.float64)[ok])
    cols = {k: np.concatenate(v) for k, v in parts.items()}
    return BuildMetrics(columns=cols, dataset=dataset, config=config, rows=int(cols["overlap"].size))


def _values(cols: Mapping[str, np.ndarray], metric: str) -> np.ndarray:
    v = np.asarray(cols[metric], dtype=np.float64)
    keep = np.isfinite(v)
    if metric in ("scale", "shift") and "degenerate" in cols:
        keep &= ~(np.asarray(cols["degenerate"], dtype=np.float64) == 1.0)
    return v[keep]


def propose_thresholds(
    cols: Mapping[str, np.ndarray], current: Mapping[str, float], drops: Mapping[str, float | str] | None = None
) -> tuple[dict[str, float], dict[str, float | str]]:
    """Percentile thresholds (see the module docstring); returns (thresholds, effective drops).

    ``current`` is the full threshold set (kept for metrics dropped with ``keep``, metrics without
    any value, and the attribution keys); ``drops`` overrides :data:`DEFAULT_DROPS` per metric.
    """
    eff: dict[str, float | str] = {**DEFAULT_DROPS, **(drops or {})}
    proposal = {k: float(v) for k, v in current.items()}
    for metric, (lo_key, hi_key, _) in METRIC_BOUNDS.items():
        p = eff[metric]
        values = _values(cols, metric)
        if p == KEEP or values.size == 0:
            eff[metric] = KEEP
            continue
        p = float(p)
        if lo_key and hi_key:
            proposal[lo_key] = float(np.percentile(values, p / 2))
            proposal[hi_key] = float(np.percentile(values, 100.0 - p / 2))
        elif hi_key:
            proposal[hi_key] = float(np.percentile(values, 100.0 - p))
        else:
            proposal[lo_key] = float(np.percentile(values, p))
    return proposal, eff


def rejection_table(cols: Mapping[str, np.ndarray], thresholds: Mapping[str, float]) -> dict[str, Any]:
    """Images each rule rejects and the total under ``thresholds``."""
    v = evaluate(dict(cols), thresholds)
    return {"rules": v.rule_counts(), "rejected": int((~v.accepted).sum()), "images": int(v.fired.shape[0])}


def _drop_text(p: float | str | None) -> str:
    return KEEP if p == KEEP or p is None else f"{float(p):g}%"


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return str(x)
    return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"


def format_table(
    current: Mapping[str, float],
    proposal: Mapping[str, float],
    drops: Mapping[str, float | str],
    now: Mapping[str, Any],
    new: Mapping[str, Any],
) -> str:
    """The printed proposal: one line per rule, then the totals."""
    head = f"{'rule':22s} {'threshold':18s} {'current':>10s} {'proposed':>10s} {'drop':>6s} {'rej now':>8s} {'rej new':>8s}"
    lines = [head, "-" * len(head)]
    for metric, (lo_key, hi_key, rule) in METRIC_BOUNDS.items():
        keys = [k for k in (lo_key, hi_key) if k]
        d = drops.get(metric)
        dtxt = _drop_text(d)
        for i, key in enumerate(keys):
            counts = (f"{now['rules'][rule]:8d} {new['rules'][rule]:8d}") if i == 0 else ""
            lines.append(
                f"{rule if i == 0 else '':22s} {key:18s} {_fmt(current[key]):>10s} {_fmt(proposal[key]):>10s} "
                f"{dtxt if i == 0 else '':>6s} {counts}".rstrip()
            )
    rule = "degenerate_alignment"
    lines.append(
        f"{rule:22s} {'(always on)':18s} {'':>10s} {'':>10s} {'':>6s} {now['rules'][rule]:8d} {new['rules'][rule]:8d}"
    )
    n = max(1, new["images"])
    lines.append(
        f"rejected overall: {now['rejected']} now, {new['rejected']} proposed of {new['images']} images "
        f"({100.0 * new['rejected'] / n:.1f}%)"
    )
    return "\n".join(lines)


def calibrated_config(build_config: Mapping[str, Any], dataset: str | None, proposal: Mapping[str, float]) -> dict:
    """A config for ``labelgen build --config``: the build's own settings, the proposed thresholds."""
    cfg = {k: v for k, v in build_config.items() if k != "filter" and isinstance(v, dict)}
    cfg["filter"] = {dataset or "default": dict(proposal)}
    return cfg


def calibrate_build(
    out: Path, drops: Mapping[str, float | str] | None = None, write: Path | None = None
) -> tuple[str, Path, dict[str, float]]:
    """Propose thresholds for the build in ``out``, write the config; returns (table, path, thresholds)."""
    from labelgen.config import config_from_dict, dump_toml

    bm = load_build_metrics(Path(out))
    current = thresholds_for((bm.config or {}).get("filter"), bm.dataset)
    proposal, eff = propose_thresholds(bm.columns, current, drops)
    text = format_table(
        current, proposal, eff, rejection_table(bm.columns, current), rejection_table(bm.columns, proposal)
    )
    cfg = calibrated_config(bm.config, bm.dataset, proposal)
    config_from_dict(cfg)  # what we write must load: fail here, not in the user's next build
    path = Path(write) if write is not None else Path(out) / "calibrated.toml"
    header = (
        f"# labelgen calibrate {out}: thresholds by percentile of the build's metrics ({bm.rows} images)\n"
        f"# drops: {', '.join(f'{k}={_drop_text(v)}' for k, v in eff.items())}\n"
        f"# apply: labelgen build ... --config {path} --refilter   (or a fresh build with --config)\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + dump_toml(cfg))
    return text, path, proposal
