"""The threshold schema of the label filter: keys, meaning, units, valid ranges and defaults.

Public: :class:`ThresholdKey`, :data:`THRESHOLDS`, :data:`THRESHOLD_SPECS`, :data:`THRESHOLD_KEYS`,
:data:`REJECT_KEYS`, :data:`ATTRIBUTION_KEYS`, :data:`PAIRS`, :data:`DEFAULT_TABLE`,
:class:`ConfigError`, :func:`packaged_defaults`, :func:`register_datasets`, :func:`known_datasets`,
:func:`check_value`, :func:`normalise_filter_config`, :func:`is_normalised`, :func:`thresholds_for`,
:func:`thresholds_markdown`.

This is a leaf module (it imports the standard library and :mod:`labelgen.errors` only), so the
config (:mod:`labelgen.config`) and the rules (:mod:`labelgen.filters.rules`) both import it and
not each other.

Keys. A *reject* key bounds one metric: a ``*_min`` key rejects an image whose metric is below
the value, a ``*_max`` key one whose metric is above it. The *attribution* keys
(``exposure_max``, ``sharpness_min``) never reject; they decide which failure pattern a rejection
is blamed on (see :mod:`labelgen.filters.rules`).

Values. Every value is a number (an int or a float; ``true`` or a string is not). NaN is
refused. ``-inf`` disables a ``*_min`` bound and ``inf`` a ``*_max`` bound (the bound then never
fires); the other infinity would fire on every image and is refused. A finite value must lie in
the key's range (e.g. ``delta1_min`` in [0, 1], ``overlap_min`` in [0, 100], counts and
spreads >= 0); ``shift_*`` are free. ``scale_min <= scale_max`` and ``shift_min <= shift_max``.
Every error is a :class:`ConfigError` naming the key (``filter.<key>`` or
``filter.<dataset>.<key>``).

Tables. The packaged ``labelgen/filters/defaults.toml`` holds one table per dataset (DVGT's
published values) and a ``default`` table for datasets without their own. A user's ``[filter]``
table may set keys directly (they apply to every dataset) and/or in per-dataset sub-tables
(``[filter.nuscenes]``, which win). The datasets a sub-table may name are those of the packaged
file, those given to :func:`register_datasets`, and those passed as ``datasets=`` (the config
passes the registered adapters). :func:`normalise_filter_config` returns the effective thresholds
of every known dataset and ``default``, ``{dataset: {key: float}}``; it is idempotent, so its output
is a valid input (this is what shard metadata and ``OUT/config.toml`` record).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any, Literal

from labelgen.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "ThresholdKey",
    "THRESHOLDS",
    "THRESHOLD_SPECS",
    "THRESHOLD_KEYS",
    "REJECT_KEYS",
    "ATTRIBUTION_KEYS",
    "PAIRS",
    "DEFAULT_TABLE",
    "SCALE_BOUNDS",
    "SCALE_BOUNDS_MODES",
    "DEFAULT_SCALE_BOUNDS",
    "ABSOLUTE_KEYS",
    "RELATIVE_KEYS",
    "SETTING_KEYS",
    "check_setting",
    "ConfigError",
    "packaged_defaults",
    "register_datasets",
    "known_datasets",
    "check_value",
    "normalise_filter_config",
    "is_normalised",
    "thresholds_for",
    "thresholds_markdown",
]

INF = math.inf


@dataclass(frozen=True)
class ThresholdKey:
    """One threshold key: which metric it bounds, on which side, in which unit, within which range.

    ``bound`` ``"min"``: the key is a lower bound of the metric (a rule fires when
    ``metric < value``); ``"max"``: an upper bound (fires when ``metric > value``). ``lo``/``hi``:
    the finite values that make sense (``hi = inf``: no upper limit); the disabling infinity
    (:attr:`disabled`) is accepted besides.
    """

    name: str
    metric: str
    bound: Literal["min", "max"]
    role: Literal["reject", "attribution"]
    unit: str
    lo: float
    hi: float
    meaning: str

    @property
    def disabled(self) -> float:
        """The value that switches the bound off: ``-inf`` for a lower bound, ``inf`` for an upper one."""
        return -INF if self.bound == "min" else INF

    def range_text(self) -> str:
        """The finite values that make sense, e.g. ``[0, 1]``, ``[0, inf)``, ``any finite number``."""
        if self.lo == -INF and self.hi == INF:
            return "any finite number"
        lo = "(-inf" if self.lo == -INF else f"[{self.lo:g}"
        hi = "inf)" if self.hi == INF else f"{self.hi:g}]"
        return f"{lo}, {hi}"


THRESHOLDS: tuple[ThresholdKey, ...] = (
    ThresholdKey(
        "abs_rel_max", "abs_rel", "max", "reject", "ratio", 0.0, INF,
        "mean abs(a - l) / l of the aligned depth a against the LiDAR depth l",
    ),
    ThresholdKey(
        "delta1_min", "delta1", "min", "reject", "share 0..1", 0.0, 1.0,
        "share of LiDAR pixels with max(a/l, l/a) < 1.25",
    ),
    ThresholdKey(
        "scale_min", "scale", "min", "reject", "factor", 0.0, INF,
        "scale of the alignment (not judged when it is degenerate)",
    ),
    ThresholdKey(
        "scale_max", "scale", "max", "reject", "factor", 0.0, INF,
        "scale of the alignment (not judged when it is degenerate)",
    ),
    ThresholdKey(
        "shift_min", "shift", "min", "reject", "m", -INF, INF,
        "shift of the alignment (not judged when it is degenerate)",
    ),
    ThresholdKey(
        "shift_max", "shift", "max", "reject", "m", -INF, INF,
        "shift of the alignment (not judged when it is degenerate)",
    ),
    ThresholdKey(
        "overlap_min", "overlap", "min", "reject", "percent 0..100", 0.0, 100.0,
        "percent of LiDAR pixels inside the model's valid mask",
    ),
    ThresholdKey(
        "lidar_points_min", "lidar_points", "min", "reject", "pixels", 0.0, INF,
        "number of LiDAR pixels (after the z-buffer)",
    ),
    ThresholdKey(
        "uv_spread_min", "uv_spread", "min", "reject", "px at 512 px width", 0.0, INF,
        "mean of std(u) and std(v) of the LiDAR pixel centres",
    ),
    ThresholdKey(
        "scale_spread_max", "scale_spread", "max", "reject", "ratio", 0.0, INF,
        "std / median of the fit's scale over seeded random halves of the fit pixels (unit-free)",
    ),
    ThresholdKey(
        "shift_rel_min", "shift_rel", "min", "reject", "ratio", -INF, INF,
        "shift / median LiDAR depth of the fit pixels (unit-free)",
    ),
    ThresholdKey(
        "shift_rel_max", "shift_rel", "max", "reject", "ratio", -INF, INF,
        "shift / median LiDAR depth of the fit pixels (unit-free)",
    ),
    ThresholdKey(
        "structure_ratio_min", "structure_ratio", "min", "reject", "ratio", 0.0, INF,
        "IQR of the aligned depth / IQR of the LiDAR depth over the fit pixels (unit-free)",
    ),
    ThresholdKey(
        "far_share_max", "far_share", "max", "reject", "share 0..1", 0.0, 1.0,
        "share of fit pixels whose aligned depth is >= 10 x the LiDAR depth (unit-free)",
    ),
    ThresholdKey(
        "exposure_max", "exposure", "max", "attribution", "share 0..1", 0.0, 1.0,
        "share of grey values <= 5 or >= 250; above the key: 'bad exposure' (never rejects)",
    ),
    ThresholdKey(
        "sharpness_min", "sharpness", "min", "attribution", "grey level^2 at 512 px width", 0.0, INF,
        "variance of the Laplacian; below the key: 'blurred' (never rejects)",
    ),
)  # fmt: skip
THRESHOLD_SPECS: dict[str, ThresholdKey] = {t.name: t for t in THRESHOLDS}
REJECT_KEYS: tuple[str, ...] = tuple(t.name for t in THRESHOLDS if t.role == "reject")
ATTRIBUTION_KEYS: tuple[str, ...] = tuple(t.name for t in THRESHOLDS if t.role == "attribution")
THRESHOLD_KEYS: tuple[str, ...] = REJECT_KEYS + ATTRIBUTION_KEYS
# (lower, upper) keys of one two-sided metric: lower must not exceed upper.
PAIRS: tuple[tuple[str, str], ...] = (
    ("scale_min", "scale_max"),
    ("shift_min", "shift_max"),
    ("shift_rel_min", "shift_rel_max"),
)
DEFAULT_TABLE = "default"

# The one string setting of [filter]: which alignment bounds are in force.
# "relative" (default): the unit-free per-image checks (scale_spread_max, shift_rel_min/max) with their
#   packaged values; DVGT's absolute scale/shift keys default to off (+-inf).
# "absolute": DVGT's absolute scale/shift bounds with their packaged per-dataset values; the relative
#   keys default to off. They assume a model whose raw output is metric (MoGe-2).
# A key the user sets explicitly applies in either mode; the mode only picks the defaults.
SCALE_BOUNDS = "scale_bounds"
SCALE_BOUNDS_MODES: tuple[str, ...] = ("relative", "absolute")
DEFAULT_SCALE_BOUNDS = "relative"
ABSOLUTE_KEYS: tuple[str, ...] = ("scale_min", "scale_max", "shift_min", "shift_max")
RELATIVE_KEYS: tuple[str, ...] = ("scale_spread_max", "shift_rel_min", "shift_rel_max")
SETTING_KEYS: tuple[str, ...] = (SCALE_BOUNDS,)

_registered: set[str] = set()


def check_value(key: str, value: Any, where: str | None = None) -> float:
    """``value`` as a float if it is a valid value of threshold ``key``; else :class:`ConfigError`.

    ``where`` is the name used in the message (default ``filter.<key>``).
    """
    name = where or f"filter.{key}"
    spec = THRESHOLD_SPECS.get(key)
    if spec is None:
        raise ConfigError(
            f"unknown filter key {name!r}; known keys: {', '.join(THRESHOLD_KEYS)} (and the setting {SCALE_BOUNDS})"
        )
    # bool is an int in Python; `true` is not a threshold.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"filter key {name!r} must be a number, not {value!r}")
    v = float(value)
    if math.isnan(v):
        raise ConfigError(f"filter key {name!r} is NaN; use a number ({_disable_text(spec)})")
    if v == spec.disabled:
        return v
    if math.isinf(v):
        raise ConfigError(
            f"filter key {name!r} = {v} would fire on every image; {_disable_text(spec)}, "
            f"or give a number in {spec.range_text()} ({spec.unit})"
        )
    if not spec.lo <= v <= spec.hi:
        raise ConfigError(
            f"filter key {name!r} = {value!r} is out of range: it must be in {spec.range_text()} "
            f"({spec.metric}, {spec.unit}); {_disable_text(spec)}"
        )
    return v


def check_setting(key: str, value: Any, where: str | None = None) -> str:
    """``value`` if it is a valid value of the string setting ``key`` (``scale_bounds``); else
    :class:`ConfigError` naming the key and the accepted values."""
    name = where or f"filter.{key}"
    if key != SCALE_BOUNDS:
        raise ConfigError(f"unknown filter setting {name!r}; settings: {', '.join(SETTING_KEYS)}")
    if not isinstance(value, str) or value not in SCALE_BOUNDS_MODES:
        raise ConfigError(
            f"filter key {name!r} must be one of {', '.join(repr(m) for m in SCALE_BOUNDS_MODES)}, not {value!r} "
            "(relative: unit-free per-image alignment checks; absolute: DVGT's absolute scale/shift bounds)"
        )
    return value


def _inactive_keys(mode: str) -> tuple[str, ...]:
    """The keys a ``scale_bounds`` mode switches off by default."""
    return ABSOLUTE_KEYS if mode == "relative" else RELATIVE_KEYS


def _disable_text(spec: ThresholdKey) -> str:
    return f"{'-inf' if spec.bound == 'min' else 'inf'} disables the bound"


@lru_cache(maxsize=1)
def _packaged() -> dict[str, dict[str, float]]:
    text = resources.files("labelgen.filters").joinpath("defaults.toml").read_text()
    data = tomllib.loads(text)
    out: dict[str, dict[str, float]] = {}
    for name, table in data.items():
        out[name] = {k: check_value(k, v, f"defaults.toml [{name}] {k}") for k, v in table.items()}
        missing = [k for k in THRESHOLD_KEYS if k not in out[name]]
        if missing:
            raise ConfigError(f"packaged defaults.toml [{name}]: no value for {', '.join(missing)}")
    if DEFAULT_TABLE not in out:
        raise ConfigError(f"packaged defaults.toml has no [{DEFAULT_TABLE}] table")
    return out


def packaged_defaults() -> dict[str, dict[str, float]]:
    """The packaged per-dataset thresholds (a copy): ``{dataset or 'default': {key: value}}``."""
    return {name: dict(t) for name, t in _packaged().items()}


def register_datasets(names: Iterable[str]) -> None:
    """Make ``names`` known: a ``[filter.<name>]`` table is accepted and gets the ``default`` values."""
    _registered.update(str(n) for n in names)


def known_datasets(extra: Iterable[str] = ()) -> list[str]:
    """Sorted dataset table names: packaged (incl. ``default``), registered and ``extra``."""
    return sorted(set(_packaged()) | _registered | {str(n) for n in extra})


def _check_table(prefix: str, table: Mapping[str, Any]) -> dict[str, float]:
    return {key: check_value(key, value, f"{prefix}.{key}") for key, value in table.items() if key not in SETTING_KEYS}


def _mode(prefix: str, table: Mapping[str, Any]) -> str | None:
    return (
        check_setting(SCALE_BOUNDS, table[SCALE_BOUNDS], f"{prefix}.{SCALE_BOUNDS}") if SCALE_BOUNDS in table else None
    )


def normalise_filter_config(d: Mapping[str, Any] | None, datasets: Iterable[str] = ()) -> dict[str, dict[str, float]]:
    """Merge the packaged per-dataset defaults with a user's ``[filter]`` table and validate.

    Returns ``{dataset: {threshold key: float}}`` for every known dataset (packaged, registered,
    ``datasets``) and ``default``. The string setting ``scale_bounds`` (flat, or per dataset where it
    wins) picks which alignment bounds default to their packaged values: ``relative`` (default) switches
    the absolute ``scale_*``/``shift_*`` keys off, ``absolute`` the unit-free ``scale_spread_max``,
    ``shift_rel_*``; keys set explicitly apply in either mode. The output holds numbers only (the mode is
    resolved into them), so it is a valid input that gives itself back. Raises :class:`ConfigError` naming the key for an unknown key or
    dataset, a non-numeric or NaN value, a value out of its key's range, or a lower bound above its
    upper bound (see the module docstring).
    """
    d = dict(d or {})
    known = known_datasets(datasets)
    flat: dict[str, Any] = {}
    tables: dict[str, Mapping[str, Any]] = {}
    for key, value in d.items():
        if isinstance(value, Mapping):
            if key not in known:
                raise ConfigError(
                    f"unknown filter table [filter.{key}]; per-dataset tables are: {', '.join(known)} "
                    f"(threshold keys: {', '.join(THRESHOLD_KEYS)})"
                )
            tables[key] = value
        else:
            flat[key] = value
    flat_checked = _check_table("filter", flat)
    flat_mode = _mode("filter", flat)
    packaged = _packaged()
    out: dict[str, dict[str, float]] = {}
    for name in known:
        merged = dict(packaged.get(name, packaged[DEFAULT_TABLE]))
        # where each value came from, so an inconsistency names the key the user wrote
        origin = {k: f"filter.{name}.{k} (packaged default)" for k in merged}
        mode = _mode(f"filter.{name}", tables.get(name, {})) or flat_mode or DEFAULT_SCALE_BOUNDS
        for k in _inactive_keys(mode):
            merged[k] = THRESHOLD_SPECS[k].disabled
            origin[k] = f"filter.{name}.{k} (off with {SCALE_BOUNDS} = {mode!r})"
        merged.update(flat_checked)
        origin.update({k: f"filter.{k}" for k in flat_checked})
        own = _check_table(f"filter.{name}", tables.get(name, {}))
        merged.update(own)
        origin.update({k: f"filter.{name}.{k}" for k in own})
        _check_pairs(merged, origin, name)
        out[name] = {k: merged[k] for k in THRESHOLD_KEYS}
    return out


def _check_pairs(values: Mapping[str, float], origin: Mapping[str, str], dataset: str) -> None:
    for lo_key, hi_key in PAIRS:
        if values[lo_key] > values[hi_key]:
            raise ConfigError(
                f"filter key {origin[lo_key]!r} = {values[lo_key]} is above {origin[hi_key]!r} = "
                f"{values[hi_key]} (dataset {dataset}); the lower bound must not exceed the upper bound"
            )


def is_normalised(filter_cfg: Mapping[str, Any]) -> bool:
    """Whether ``filter_cfg`` has the shape of :func:`normalise_filter_config`'s output."""
    return (
        DEFAULT_TABLE in filter_cfg
        and set(_packaged()) <= set(filter_cfg)
        and all(isinstance(v, Mapping) and set(v) == set(THRESHOLD_KEYS) for v in filter_cfg.values())
    )


def thresholds_for(
    filter_cfg: Mapping[str, Any] | None, dataset: str | None, datasets: Iterable[str] = ()
) -> dict[str, float]:
    """The effective, validated thresholds of ``dataset`` from a raw or normalised ``[filter]`` table.

    A dataset without a table of its own gets the ``default`` table. A normalised table (what every
    :class:`labelgen.config.Config` holds) is not merged again, but its values are still checked.
    """
    cfg = dict(filter_cfg or {})
    if not is_normalised(cfg):
        cfg = normalise_filter_config(cfg, datasets)
    name = dataset if dataset in cfg else DEFAULT_TABLE
    table = cfg[name]
    values = {k: check_value(k, table[k], f"filter.{name}.{k}") for k in THRESHOLD_KEYS}
    _check_pairs(values, {k: f"filter.{name}.{k}" for k in values}, name)
    return values


def _md_number(v: float) -> str:
    return "inf" if v == INF else "-inf" if v == -INF else f"{v:g}"


def thresholds_markdown() -> str:
    """Markdown tables of the keys (meaning, unit, valid range) and of the packaged defaults."""
    lines = [
        "| key | role | fires when | metric | unit | valid values |",
        "|---|---|---|---|---|---|",
    ]
    for t in THRESHOLDS:
        op = "<" if t.bound == "min" else ">"
        mode = (
            ' (default on with `scale_bounds = "absolute"`)'
            if t.name in ABSOLUTE_KEYS
            else ' (default on with `scale_bounds = "relative"`)'
            if t.name in RELATIVE_KEYS
            else ""
        )
        lines.append(
            f"| `{t.name}` | {t.role} | `{t.metric} {op} {t.name}` | {t.meaning}{mode} | {t.unit} | "
            f"{t.range_text()}, or `{_md_number(t.disabled)}` (off) |"
        )
    modes = " or ".join(f'`"{m}"`' for m in SCALE_BOUNDS_MODES)
    lines.append(
        f"| `{SCALE_BOUNDS}` | setting | - | which alignment bounds default to their packaged values (the others "
        f'default to off) | - | {modes}; default `"{DEFAULT_SCALE_BOUNDS}"` |'
    )
    packaged = _packaged()
    names = [DEFAULT_TABLE] + sorted(n for n in packaged if n != DEFAULT_TABLE)
    lines += ["", "| key | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in THRESHOLD_KEYS:
        lines.append(f"| `{key}` | " + " | ".join(_md_number(packaged[n][key]) for n in names) + " |")
    return "\n".join(lines) + "\n"
