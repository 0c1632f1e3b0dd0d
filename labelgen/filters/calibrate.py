"""Thresholds from a build's own metric distribution, by percentile (``labelgen calibrate``).

Public: :data:`KEEP`, :data:`ALL`, :data:`LOOSEN_MARGIN`, :class:`Bound`, :data:`BOUNDS`,
:data:`METRIC_BOUNDS`, :class:`CalibrateError`, :func:`parse_drop`, :func:`load_metrics`, :func:`build_metrics`,
:func:`load_build_metrics`, :func:`current_thresholds`, :class:`BuildMetrics`, :class:`Proposal`, :func:`propose_thresholds`,
:func:`rejection_table`, :func:`format_table`, :func:`calibrated_config`, :func:`write_atomic`,
:class:`CalibrationResult`, :func:`calibrate_build`.

DVGT chose its per-dataset thresholds by looking at where each metric's distribution has its tail.
``--drop METRIC=P%`` asks for the threshold that rejects the worst ``P`` percent of the images on
that metric alone (the metrics and their keys come from the rule table,
:data:`labelgen.filters.rules.RULES_TABLE`):

* upper-bounded metric (``abs_rel``): ``abs_rel_max = percentile(abs_rel, 100 - P)``;
* lower-bounded metrics (``delta1``, ``overlap``, ``lidar_points``, ``uv_spread``):
  ``<metric>_min = percentile(values, P)``;
* two-sided (``scale``, ``shift``): ``P / 2`` percent in each tail,
  ``min = percentile(P / 2)``, ``max = percentile(100 - P / 2)``.

Every drop is explicit. Only the metrics named get a proposal; ``all=P%`` names every metric
(a metric named on its own wins over ``all``); ``METRIC=keep`` keeps the current threshold; the
others keep their current thresholds too. Without any ``--drop`` nothing is proposed and the table
shows what the current thresholds reject. The attribution thresholds (``exposure_max``,
``sharpness_min``) are never calibrated.

Percentiles are numpy's default (linear interpolation between order statistics, ``method="linear"``).
Only rows without an error enter, and only those the rule applies to (finite values; ``scale`` and
``shift`` of degenerate alignments are left out, as the rules leave them out). ``P = 0`` puts the
bound at the extreme value (rejects nothing on that metric). A metric that is missing in every row,
or constant across the build, gets no proposal (a percentile cannot separate a tail there): its
threshold is kept and the table says why.

Safety: a proposal that *loosens* the packaged default of the build's dataset by more than
:data:`LOOSEN_MARGIN` (10 % of the default's magnitude: ``abs_rel_max`` above
``1.1 * 0.2915`` for nuScenes, ``overlap_min`` below ``0.9 * 97``) is reported as a warning on
stderr and as a ``# WARNING`` comment in the written config: images the default rejects would be
accepted. Because the rules combine, the images rejected overall are at most the sum of the
per-rule drops; the printed table shows both.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from labelgen.errors import BuildFolderError, LabelgenError
from labelgen.filters.rules import RULE_INPUTS, RULES_TABLE, evaluate
from labelgen.manifests.shards import META_KEY
from labelgen.thresholds import DEFAULT_TABLE, packaged_defaults, thresholds_for

__all__ = [
    "CalibrateError",
    "KEEP",
    "ALL",
    "LOOSEN_MARGIN",
    "Bound",
    "BOUNDS",
    "METRIC_BOUNDS",
    "parse_drop",
    "load_metrics",
    "build_metrics",
    "load_build_metrics",
    "current_thresholds",
    "BuildMetrics",
    "Proposal",
    "propose_thresholds",
    "rejection_table",
    "format_table",
    "calibrated_config",
    "write_atomic",
    "CalibrationResult",
    "calibrate_build",
]

KEEP = "keep"
ALL = "all"
# A proposal that moves a packaged default in the accepting direction by more than this share of
# the default's magnitude is warned about.
LOOSEN_MARGIN = 0.10


class CalibrateError(LabelgenError, ValueError):
    """A malformed ``--drop`` (names the item and what to write instead)."""


@dataclass(frozen=True)
class Bound:
    """What calibrate may propose for one metric: its rule and lower / upper threshold keys."""

    metric: str
    rule: str
    index: int  # column of the rule in Verdicts.fired
    lo_key: str | None
    hi_key: str | None

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(k for k in (self.lo_key, self.hi_key) if k)


def _bounds() -> dict[str, Bound]:
    out = {}
    for j, r in enumerate(RULES_TABLE):
        if r.kind == "flag":
            continue
        lo = r.threshold_keys[0] if r.kind in ("min", "bounds") else None
        hi = r.threshold_keys[-1] if r.kind in ("max", "bounds") else None
        out[r.metric] = Bound(r.metric, r.id, j, lo, hi)
    return out


BOUNDS: dict[str, Bound] = _bounds()
# metric -> (lower-bound key or None, upper-bound key or None, rule id)
METRIC_BOUNDS: dict[str, tuple[str | None, str | None, str]] = {
    m: (b.lo_key, b.hi_key, b.rule) for m, b in BOUNDS.items()
}


def parse_drop(items: list[str] | tuple[str, ...]) -> dict[str, float | str]:
    """``["abs_rel=5%", "scale=2", "shift=keep"]`` -> ``{"abs_rel": 5.0, "scale": 2.0, "shift": "keep"}``.

    ``all=P%`` applies to every calibratable metric not named on its own.
    """
    out: dict[str, float | str] = {}
    for item in items:
        m = re.fullmatch(r"\s*([A-Za-z_0-9]+)\s*=\s*(.+?)\s*", item)
        if not m:
            raise CalibrateError(f"--drop {item!r}: expected METRIC=PERCENT, e.g. abs_rel=5%")
        name, value = m.group(1), m.group(2)
        if name not in BOUNDS and name != ALL:
            raise CalibrateError(
                f"--drop {item!r}: unknown metric {name!r}; calibratable: {', '.join(BOUNDS)} (or {ALL})"
            )
        if value.lower() == KEEP:
            out[name] = KEEP
            continue
        try:
            p = float(value.rstrip("%"))
        except ValueError:
            raise CalibrateError(f"--drop {item!r}: {value!r} is not a percentage (e.g. 5% or 2.5) or 'keep'") from None
        if not 0.0 <= p <= 100.0:
            raise CalibrateError(f"--drop {item!r}: the percentage must be between 0 and 100")
        out[name] = p
    if ALL in out:
        every = out.pop(ALL)
        out = {**{m: every for m in BOUNDS}, **out}
    return out


# --- reading a build -----------------------------------------------------------------------------

_READ_COLUMNS = (*RULE_INPUTS, "dataset", "error")


def load_metrics(out: Path | str) -> pa.Table:
    """The rule inputs of every row of the build in ``out``: columns :data:`RULE_INPUTS`,
    ``dataset`` and ``error`` (float64 metrics; a column a shard lacks is null), no depth blobs.

    The table's schema metadata carries the labelgen metadata (``META_KEY``: dataset, config) of
    the first shard. This is the one place calibrate reads a build.
    """
    out = Path(out)
    shards = sorted((out / "shards").glob("*.parquet"))
    if not shards:
        raise BuildFolderError(f"{out / 'shards'}: no shards; run `labelgen build --out {out}` first")
    target = pa.schema(
        [pa.field(c, pa.float64()) for c in RULE_INPUTS]
        + [pa.field("dataset", pa.string()), pa.field("error", pa.string())]
    )
    tables, meta_raw = [], None
    for path in shards:
        pf = pq.ParquetFile(path)
        raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
        if raw is None:
            raise BuildFolderError(f"{path}: not a labelgen shard (no 'labelgen' key in the Parquet metadata)")
        meta_raw = meta_raw or raw
        names = set(pf.schema_arrow.names)
        t = pq.read_table(path, columns=[c for c in _READ_COLUMNS if c in names])
        cols = [t.column(f.name).cast(f.type) if f.name in names else pa.nulls(t.num_rows, f.type) for f in target]
        tables.append(pa.table(cols, schema=target))
    return pa.concat_tables(tables).replace_schema_metadata({META_KEY: meta_raw})


@dataclass
class BuildMetrics:
    """The metric columns of a build's error-free rows (float arrays, NaN = missing) and its metadata
    (``config``: the build's settings from the shard metadata)."""

    columns: dict[str, np.ndarray]
    dataset: str | None
    config: dict[str, Any]
    rows: int


def build_metrics(table: pa.Table) -> BuildMetrics:
    """:class:`BuildMetrics` of a :func:`load_metrics` table: error rows dropped, one dataset."""
    meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
    names = set(table.column_names)
    ds_values = sorted({d for d in table.column("dataset").to_pylist() if d is not None}) if "dataset" in names else []
    if len(ds_values) > 1:
        raise BuildFolderError(f"the build holds several datasets ({', '.join(ds_values)}); calibrate one at a time")
    dataset = ds_values[0] if ds_values else meta.get("dataset")
    ok = (
        np.asarray(table.column("error").is_null().to_numpy(zero_copy_only=False), bool)
        if "error" in names
        else np.ones(table.num_rows, bool)
    )
    cols = {}
    for k in RULE_INPUTS:
        if k in names:
            col = table.column(k).cast(pa.float64()).fill_null(np.nan)
            cols[k] = np.asarray(col.to_numpy(zero_copy_only=False), np.float64)[ok]
        else:
            cols[k] = np.full(int(ok.sum()), np.nan)
    return BuildMetrics(columns=cols, dataset=dataset, config=meta.get("config") or {}, rows=int(ok.sum()))


def load_build_metrics(out: Path | str) -> BuildMetrics:
    """:func:`build_metrics` of :func:`load_metrics` ``(out)``."""
    return build_metrics(load_metrics(out))


def current_thresholds(out: Path | str, bm: BuildMetrics) -> tuple[dict[str, float], str]:
    """The thresholds the build's verdicts were judged with, and where they came from.

    From ``OUT/manifest.json`` (``thresholds``, recorded with the verdicts), else from a ``[filter]``
    table in the shard metadata (older builds), else the packaged defaults of the dataset.
    """
    path = Path(out) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError):
        manifest = {}
    recorded = manifest.get("thresholds")
    if isinstance(recorded, dict) and recorded:
        name = bm.dataset or DEFAULT_TABLE
        return thresholds_for({**packaged_defaults(), name: recorded}, name), f"{path} (thresholds)"
    if isinstance((bm.config or {}).get("filter"), dict):
        return thresholds_for(bm.config["filter"], bm.dataset), "the shard metadata ([filter])"
    return thresholds_for({}, bm.dataset), f"the packaged defaults of {bm.dataset or DEFAULT_TABLE}"


# --- proposing -----------------------------------------------------------------------------------


@dataclass
class Proposal:
    """Calibrated thresholds and how they came about.

    ``thresholds``: the full set (proposed where a drop was asked, current elsewhere);
    ``drops``: metric -> percentage or ``"keep"`` (every calibratable metric); ``proposed``: the
    keys that got a proposal; ``skipped``: metric -> why a drop asked for it proposed nothing;
    ``warnings``: proposals that loosen a packaged default by more than :data:`LOOSEN_MARGIN`.
    """

    thresholds: dict[str, float]
    drops: dict[str, float | str]
    proposed: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return str(x)
    return f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"


def _loosening(key: str, proposed: float, default: float, is_lower: bool) -> float:
    """How far ``proposed`` moves ``default`` in the accepting direction, relative to |default|."""
    delta = (default - proposed) if is_lower else (proposed - default)
    if delta <= 0:
        return 0.0
    return math.inf if default == 0 else delta / abs(default)


def propose_thresholds(
    cols: Mapping[str, Any],
    current: Mapping[str, float],
    drops: Mapping[str, float | str] | None = None,
    dataset: str | None = None,
) -> Proposal:
    """Percentile thresholds for the metrics in ``drops`` (see the module docstring).

    ``cols``: metric columns (:data:`RULE_INPUTS`, NaN = missing) of the error-free rows;
    ``current``: the full threshold set, kept wherever nothing is proposed; ``dataset``: whose
    packaged defaults the loosening check compares with (``default`` when it has none).
    """
    drops = dict(drops or {})
    unknown = sorted(set(drops) - set(BOUNDS))
    if unknown:
        raise ValueError(f"propose_thresholds: not calibratable: {', '.join(unknown)}")
    packaged = packaged_defaults()
    reference = packaged.get(dataset or DEFAULT_TABLE, packaged[DEFAULT_TABLE])
    ref_name = dataset if dataset in packaged else DEFAULT_TABLE
    v = evaluate(dict(cols), current)
    result = Proposal(thresholds={k: float(x) for k, x in current.items()}, drops={m: KEEP for m in BOUNDS})
    for metric, b in BOUNDS.items():
        p = drops.get(metric, KEEP)
        if p == KEEP:
            continue
        raw = np.asarray(cols.get(metric, np.full(v.fired.shape[0], np.nan)), np.float64)
        values = raw[~v.not_applicable[:, b.index] & np.isfinite(raw)]
        if values.size == 0:
            result.skipped[metric] = f"no {metric} values in the build (column missing or null in every row)"
            continue
        if values.min() == values.max():
            result.skipped[metric] = (
                f"{metric} is constant across the build ({_fmt(float(values[0]))} in all {values.size} rows); "
                "a percentile cannot separate a tail"
            )
            continue
        p = float(p)
        result.drops[metric] = p
        if b.lo_key and b.hi_key:
            new = {b.lo_key: np.percentile(values, p / 2), b.hi_key: np.percentile(values, 100.0 - p / 2)}
        elif b.hi_key:
            new = {b.hi_key: np.percentile(values, 100.0 - p)}
        else:
            new = {b.lo_key: np.percentile(values, p)}
        for key, value in new.items():
            value = float(value)
            result.thresholds[key] = value
            result.proposed.append(key)
            rel = _loosening(key, value, reference[key], is_lower=key == b.lo_key)
            if rel > LOOSEN_MARGIN:
                result.warnings.append(
                    f"{key} = {_fmt(value)} loosens the packaged {ref_name} default {_fmt(reference[key])} by "
                    f"{'an unbounded amount' if math.isinf(rel) else f'{100 * rel:.0f}%'} (more than the "
                    f"{100 * LOOSEN_MARGIN:.0f}% margin): images that {b.rule} rejects by default would be "
                    f"accepted; check them (labelgen audit) before applying, or drop less on {metric}"
                )
    return result


def rejection_table(cols: Mapping[str, Any], thresholds: Mapping[str, float]) -> dict[str, Any]:
    """Images each rule rejects (``rules``), images it does not apply to (``not_applicable``),
    and the total rejected under ``thresholds``."""
    v = evaluate(dict(cols), thresholds)
    return {
        "rules": v.rule_counts(),
        "not_applicable": v.not_applicable_counts(),
        "rejected": int((~v.accepted).sum()),
        "images": int(v.fired.shape[0]),
    }


def _drop_text(p: float | str | None) -> str:
    return KEEP if p == KEEP or p is None else f"{float(p):g}%"


def _pct(n: int, total: int) -> str:
    return f"{100.0 * n / total:.1f}%" if total else "-"


def format_table(
    current: Mapping[str, float],
    now: Mapping[str, Any],
    proposal: Proposal | None = None,
    new: Mapping[str, Any] | None = None,
) -> str:
    """The printed table, one line per rule threshold, then the totals.

    Without a ``proposal`` it shows the current thresholds and what each rule rejects; with one,
    also the proposed value, the drop and what each rule would reject.
    """
    n_img = int(now["images"])
    cols = f"{'rule':22s} {'threshold':18s} {'current':>10s}"
    if proposal is not None:
        cols += f" {'proposed':>10s} {'drop':>6s}"
    cols += f" {'rejects':>8s} {'%':>6s}"
    if proposal is not None:
        cols += f" {'rej new':>8s} {'%':>6s}"
    cols += f" {'n/a':>6s}"
    lines = [cols, "-" * len(cols)]
    for r in RULES_TABLE:
        keys = list(r.threshold_keys) or ["(flag)"]
        for i, key in enumerate(keys):
            first = i == 0
            cur = _fmt(current[key]) if key in current else ""
            line = f"{r.id if first else '':22s} {key:18s} {cur:>10s}"
            if proposal is not None:
                prop = _fmt(proposal.thresholds[key]) if key in proposal.proposed else "-"
                drop = _drop_text(proposal.drops.get(r.metric)) if first and r.metric in BOUNDS else ""
                line += f" {prop:>10s} {drop:>6s}"
            if first:
                k = now["rules"][r.id]
                line += f" {k:8d} {_pct(k, n_img):>6s}"
                if proposal is not None and new is not None:
                    k2 = new["rules"][r.id]
                    line += f" {k2:8d} {_pct(k2, n_img):>6s}"
                line += f" {now['not_applicable'][r.id]:6d}"
            lines.append(line.rstrip())
    lines.append("-" * len(cols))
    total = f"rejected overall: {now['rejected']} of {n_img} images ({_pct(now['rejected'], n_img)})"
    if proposal is not None and new is not None:
        total += f" now, {new['rejected']} ({_pct(new['rejected'], n_img)}) with the proposal"
    lines.append(total)
    lines.append("n/a: images the rule does not apply to (metric missing; scale/shift of a degenerate alignment)")
    return "\n".join(lines)


def calibrated_config(build_config: Mapping[str, Any], dataset: str | None, thresholds: Mapping[str, float]) -> dict:
    """A config for ``labelgen build --config``: the build's own settings, ``thresholds`` for its dataset."""
    cfg = {k: v for k, v in build_config.items() if k != "filter" and isinstance(v, dict)}
    cfg["filter"] = {dataset or DEFAULT_TABLE: dict(thresholds)}
    return cfg


def write_atomic(path: Path | str, text: str) -> Path:
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, fsync, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable (not possible on every platform / file system)
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)
    return path


@dataclass
class CalibrationResult:
    """What ``labelgen calibrate`` prints and wrote: ``path`` is None when nothing was proposed."""

    table: str
    path: Path | None
    thresholds: dict[str, float]
    proposal: Proposal | None
    notes: list[str] = field(default_factory=list)

    @property
    def warnings(self) -> list[str]:
        return list(self.proposal.warnings) if self.proposal else []


def calibrate_build(
    out: Path | str, drops: Mapping[str, float | str] | None = None, write: Path | str | None = None
) -> CalibrationResult:
    """Propose thresholds for the build in ``out`` and write the config (default
    ``OUT/calibrated.toml``). Without drops (or only ``keep``), nothing is proposed or written."""
    from labelgen.config import config_from_dict, dump_toml

    out = Path(out)
    bm = load_build_metrics(out)
    current, source = current_thresholds(out, bm)
    now = rejection_table(bm.columns, current)
    notes = [f"current thresholds ({bm.dataset or DEFAULT_TABLE}) from {source}"]
    asked = {m: p for m, p in (drops or {}).items() if p != KEEP}
    if not asked:
        notes.append("nothing proposed (no --drop METRIC=P% given); the table shows what the current thresholds reject")
        return CalibrationResult(format_table(current, now), None, current, None, notes)
    proposal = propose_thresholds(bm.columns, current, drops, bm.dataset)
    new = rejection_table(bm.columns, proposal.thresholds)
    text = format_table(current, now, proposal, new)
    notes += [f"no proposal for {m}: {why}; its threshold is kept" for m, why in proposal.skipped.items()]
    if not proposal.proposed:
        notes.append("nothing proposed; no config written")
        return CalibrationResult(text, None, current, proposal, notes)
    cfg = calibrated_config(bm.config, bm.dataset, proposal.thresholds)
    config_from_dict(cfg)  # what we write must load: fail here, not in the user's next build
    path = Path(write) if write is not None else out / "calibrated.toml"
    header = [
        f"labelgen calibrate {out}: thresholds by percentile of the build's metrics ({bm.rows} images, "
        f"dataset {bm.dataset})",
        "drops: " + ", ".join(f"{m}={_drop_text(p)}" for m, p in proposal.drops.items()),
        "proposed: "
        + ", ".join(f"{k} = {_fmt(proposal.thresholds[k])} (was {_fmt(current[k])})" for k in proposal.proposed),
        "the other thresholds are the build's current ones",
        *(f"note: {n}" for n in notes),
        *(f"WARNING: {w}" for w in proposal.warnings),
        f"apply: labelgen build --out {out} --config {path} --refilter   (or a fresh build with --config)",
    ]
    body = "".join(f"# {line}\n" for line in header) + dump_toml(cfg)
    write_atomic(path, body)
    return CalibrationResult(text, path, proposal.thresholds, proposal, notes)
