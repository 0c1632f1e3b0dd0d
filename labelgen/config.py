"""Build configuration: TOML file + dataclass defaults, validated, hashed.

Public: :class:`Config`, :class:`ConfigError`, :func:`load_config`, :func:`label_hash`,
:func:`verdict_hash`, :func:`label_config`, :func:`dump_toml`.

Configuration is data. Every key has a default here; a user TOML file overrides any subset.
Unknown keys, wrong types and inconsistent values are errors naming the key. Two hashes decide
what a resumed build redoes: the *label hash* (projection, LiDAR, alignment, embedded images,
model fingerprint, dataset selection and input data) -- a shard built with another one is
rebuilt -- and the *verdict hash* (filter thresholds and rules) -- a scene with another one is
re-judged from its stored metrics without running the model.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from labelgen.adapters import dataset_names
from labelgen.errors import ConfigError
from labelgen.geometry import ProjectionParams
from labelgen.manifests.codec import CODECS, SPARSE_CODEC
from labelgen.thresholds import normalise_filter_config

# Codecs of the lidar_depth column ([output] lidar_codec).
LIDAR_CODECS = (SPARSE_CODEC, "png16")

__all__ = [
    "Config",
    "ConfigError",
    "load_config",
    "label_config",
    "label_hash",
    "verdict_hash",
    "sha256_json",
    "dump_toml",
]


@dataclass
class ProjectionConfig:
    min_depth_m: float = 1.0
    see_through_window_px: int = 7
    see_through_rel: float = 0.1
    see_through_abs_m: float = 0.5

    def params(self) -> ProjectionParams:
        return ProjectionParams(**dataclasses.asdict(self))


@dataclass
class LidarConfig:
    sweeps: int = 0  # previous sweeps aggregated with each keyframe (adapters that support it)


@dataclass
class AlignConfig:
    # roe_robust (default: truncated ROE at tau = trunc or 1.0, resists model-depth outliers) | roe (DVGT's
    # plain ROE) | scale_only | least_squares; see labelgen.align.fit
    method: str = "roe_robust"
    trunc: float = 0.0  # roe: > 0 = truncated ROE, sum of min(trunc, w|r|); roe_robust: its tau (0 = 1.0)
    min_points: int = 2


@dataclass
class ModelConfig:
    batch_size: int = 4


@dataclass
class OutputConfig:
    embed_images: bool = False
    row_group_rows: int = 24
    # Encoding of the dense `depth` blobs (labelgen.manifests.codec.CODECS). Not in the label hash:
    # it changes the stored bytes, not the labels beyond the codec's documented error bound;
    # `labelgen upgrade OUT --depth-codec X` converts an existing build.
    depth_codec: str = "png16"
    # Encoding of the `lidar_depth` blobs: "sparse-u16" (its pixels only, labelgen.manifests.sparse_codec)
    # or "png16" (the dense image, as before). Not in the label hash, like depth_codec.
    lidar_codec: str = "sparse-u16"
    # Long side in pixels of the stored `depth` / `lidar_depth` (labelgen.resample); 0 = the image's own
    # size. Alignment, metrics and verdicts stay at full resolution. In the label hash.
    label_long_side: int = 0


@dataclass
class SelfmaskConfig:
    # Ego-body (self-occlusion) masks (labelgen.selfmask): auto = a supplied mask file, else a known
    # body model (synthetic world), else from the scene's images where the dataset needs it (DDAD);
    # data | file | geometry force one source; off disables masking.
    mode: str = "auto"
    dir: str = ""  # folder of supplied masks: <dir>/<scene>/<camera>.png or <dir>/<camera>.png


@dataclass
class Config:
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    selfmask: SelfmaskConfig = field(default_factory=SelfmaskConfig)
    # Per-dataset filter thresholds; merged and validated by labelgen.thresholds (see there).
    filter: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def validate(self) -> None:
        p = self.projection
        for key in ("min_depth_m", "see_through_rel", "see_through_abs_m"):
            value = getattr(p, key)
            if not math.isfinite(value) or value < 0:
                raise ConfigError(f"projection.{key} must be a finite number >= 0, not {value!r}")
        if p.see_through_window_px < 0 or (p.see_through_window_px > 1 and p.see_through_window_px % 2 == 0):
            raise ConfigError("projection.see_through_window_px must be 0, 1 or an odd number of pixels")
        if self.lidar.sweeps < 0:
            raise ConfigError("lidar.sweeps must be >= 0")
        methods = ("roe_robust", "roe", "scale_only", "least_squares")  # labelgen.align.METHODS
        if self.align.method not in methods:
            raise ConfigError(f"align.method must be one of {', '.join(methods)}, not {self.align.method!r}")
        if self.align.trunc < 0 or not math.isfinite(self.align.trunc):
            raise ConfigError("align.trunc must be a finite number >= 0 (0 disables truncation)")
        from labelgen.selfmask import MODES

        if self.selfmask.mode not in MODES:
            raise ConfigError(f"selfmask.mode must be one of {', '.join(MODES)}, not {self.selfmask.mode!r}")
        if self.model.batch_size < 1:
            raise ConfigError("model.batch_size must be >= 1")
        if self.output.row_group_rows < 1:
            raise ConfigError("output.row_group_rows must be >= 1")
        if self.output.depth_codec not in CODECS:
            raise ConfigError(f"output.depth_codec must be one of {', '.join(CODECS)}, not {self.output.depth_codec!r}")
        if self.output.lidar_codec not in LIDAR_CODECS:
            raise ConfigError(
                f"output.lidar_codec must be one of {', '.join(LIDAR_CODECS)}, not {self.output.lidar_codec!r}"
            )
        if self.output.label_long_side < 0:
            raise ConfigError("output.label_long_side must be >= 0 (0 = full resolution)")


def _merge_section(obj: Any, values: dict[str, Any], prefix: str) -> None:
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in values.items():
        name = f"{prefix}.{key}"
        if key not in fields:
            raise ConfigError(f"unknown config key {name!r}; known keys in [{prefix}]: {', '.join(fields)}")
        current = getattr(obj, key)
        if isinstance(current, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"config key {name!r} must be true or false, not {value!r}")
        elif isinstance(current, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"config key {name!r} must be an integer, not {value!r}")
        elif isinstance(current, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"config key {name!r} must be a number, not {value!r}")
            value = float(value)
        elif isinstance(current, str) and not isinstance(value, str):
            raise ConfigError(f"config key {name!r} must be a string, not {value!r}")
        setattr(obj, key, value)


def config_from_dict(data: dict[str, Any]) -> Config:
    """A validated :class:`Config` from a (possibly partial) nested dict."""
    cfg = Config()
    for section, values in data.items():
        if section == "filter":
            if not isinstance(values, dict):
                raise ConfigError("[filter] must be a table")
            cfg.filter = values
            continue
        if section not in {f.name for f in dataclasses.fields(cfg)}:
            raise ConfigError(
                f"unknown config section [{section}]; known: projection, lidar, align, model, output, selfmask, filter"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"config section [{section}] must be a table")
        _merge_section(getattr(cfg, section), values, section)
    cfg.validate()
    _validate_filter(cfg)
    return cfg


def _validate_filter(cfg: Config) -> None:
    """Merge and validate ``cfg.filter`` (:mod:`labelgen.thresholds`); a ``[filter.<dataset>]`` table
    may name any registered adapter besides the datasets of the packaged defaults."""
    cfg.filter = normalise_filter_config(cfg.filter, datasets=dataset_names())


def load_config(path: str | Path | None = None) -> Config:
    """The effective config: defaults, overridden by the TOML file at ``path`` if given."""
    if path is None:
        return config_from_dict({})
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text (TOML) file") from None
    if not text.strip():
        raise ConfigError(
            f"{path}: config file is empty (a full disk or an interrupted copy leaves such files); restore it or "
            "drop --config to use the defaults"
        )
    if HEADER in text and END_MARKER not in text:
        raise ConfigError(
            f"{path}: config file written by labelgen is cut off (no {END_MARKER!r} line); write it again "
            "(e.g. re-run `labelgen calibrate`)"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


# Config sections that determine the label blobs (with the model, the dataset selection and the
# input data). [filter] only decides verdicts; [model] batch_size and output.row_group_rows change
# how the work is done or laid out, not what is stored; output.depth_codec changes the encoding of
# the stored labels, not their values beyond the codec's error bound (recorded per column in the
# shard metadata instead; output.lidar_codec likewise). output.label_long_side changes the stored
# labels' size, so it is hashed.
LABEL_SECTIONS = ("projection", "lidar", "align", "selfmask")
LABEL_OUTPUT_KEYS = ("embed_images", "label_long_side")


def label_config(cfg: Config) -> dict[str, Any]:
    """The part of ``cfg`` that determines the stored labels (hashed into the label hash)."""
    d = cfg.to_dict()
    out = {k: d[k] for k in LABEL_SECTIONS}
    out["output"] = {k: d["output"][k] for k in LABEL_OUTPUT_KEYS}
    return out


def sha256_json(obj: Any) -> str:
    """sha256 of the canonical JSON of ``obj``."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def label_hash(cfg: Config, model_fingerprint: dict, selection: dict) -> str:
    """sha256 over everything that determines the label blobs: the label part of the config, the
    model's fingerprint (weights and spec files) and the dataset selection (dataset, version,
    split, effective adapter options, identity of the input data)."""
    return sha256_json({"config": label_config(cfg), "model": model_fingerprint, "selection": selection})


def verdict_hash(thresholds: dict[str, float], rules: Any) -> str:
    """sha256 over what decides verdicts from stored metrics: the effective thresholds of the
    dataset and the rule set (ids and version)."""
    return sha256_json({"thresholds": {k: float(v) for k, v in sorted(thresholds.items())}, "rules": rules})


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


# First and last lines of every TOML file labelgen writes: a file with the first but not the last
# was cut off (full disk, killed copy) and is refused instead of silently mixing in defaults.
HEADER = "# labelgen config"
END_MARKER = "# end of labelgen config"


def dump_toml(data: dict[str, Any]) -> str:
    """Nested dict (tables of scalars/lists, nested tables) -> TOML text, between :data:`HEADER`
    and :data:`END_MARKER` lines."""
    lines: list[str] = [HEADER, ""]

    def emit(table: dict[str, Any], prefix: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in table.items() if isinstance(v, dict)}
        if prefix and (scalars or not tables):
            lines.append(f"[{prefix}]")
        for key, value in scalars.items():
            lines.append(f"{key} = {_toml_value(value)}")
        if scalars:
            lines.append("")
        for key, value in tables.items():
            emit(value, f"{prefix}.{key}" if prefix else key)

    emit(data, "")
    return "\n".join(lines).rstrip() + "\n\n" + END_MARKER + "\n"
