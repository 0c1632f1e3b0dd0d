"""The on-disk schema of a build: the single source of column names, types, units and roles.

Public: ``SCHEMA_VERSION``, :class:`Column`, ``LABEL_COLUMNS``, ``VERDICT_COLUMNS``, ``KEY``,
``COLUMNS``, ``METRIC_NAMES``, ``METRIC_COLUMNS``, ``BLOB_COLUMNS``, ``REQUIRED_COLUMNS``,
``VERDICT_FIELDS``, :func:`shard_schema`, :func:`verdict_schema`, ``CODEC``, ``METRICS_VERSION``.

A build keeps two kinds of tables, keyed alike by ``KEY = (scene, frame_index, camera)``:

* **label shards** ``OUT/shards/<scene>.parquet`` -- one row per image: identity, geometry, the
  depth blobs, the alignment, the metrics and the error. They depend only on the *label hash*
  (dataset, options, input data, projection, model, alignment).
* **verdict tables** ``OUT/verdicts/<scene>.parquet`` -- the key plus ``accepted``, ``reasons``
  and ``patterns``. They depend on the *verdict hash* (filter thresholds and rules), so a new
  threshold rewrites only these small tables.

See ``docs/schema.md`` for units, frames and encodings. Bump ``SCHEMA_VERSION`` when a column is
removed, renamed, changes type, unit, frame or encoding; adding a nullable column does not bump
it. ``METRICS_VERSION`` is bumped when a metric is added or its definition changes: such a build
is upgraded from its stored blobs (``labelgen upgrade OUT``) instead of re-running the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

__all__ = [
    "SCHEMA_VERSION",
    "READABLE_SCHEMA_VERSIONS",
    "METRICS_VERSION",
    "CODEC",
    "Column",
    "LABEL_COLUMNS",
    "VERDICT_COLUMNS",
    "KEY",
    "COLUMNS",
    "LABEL_FIELDS",
    "VERDICT_FIELDS",
    "METRIC_NAMES",
    "METRIC_COLUMNS",
    "BLOB_COLUMNS",
    "REQUIRED_COLUMNS",
    "column",
    "shard_schema",
    "verdict_schema",
]

SCHEMA_VERSION = 2
# Versions whose folders labelgen can still read after `labelgen upgrade` (1: verdicts inside shards).
READABLE_SCHEMA_VERSIONS = (2,)
# 2: scale_spread, shift_rel, structure_ratio, far_share, abs_rel_holdout, delta1_holdout (and mask_source).
METRICS_VERSION = 2
CODEC = "png16-depth256"


@dataclass(frozen=True)
class Column:
    """One column: ``role`` is one of key, identity, geometry, label, alignment, metric, error,
    payload, verdict; ``required`` columns are never null (except on error rows where noted)."""

    name: str
    type: pa.DataType
    role: str
    unit: str = ""
    doc: str = ""
    required: bool = False


_F64 = pa.float64()
_POSE = pa.list_(pa.float64(), 16)

LABEL_COLUMNS: tuple[Column, ...] = (
    # identity (scene, frame_index, camera is the key shared with the verdict tables)
    Column("dataset", pa.string(), "identity", doc="adapter name", required=True),
    Column(
        "split",
        pa.string(),
        "identity",
        doc="the split built (nuScenes with the default split all: the table folder, e.g. v1.0-mini)",
        required=True,
    ),
    Column("scene", pa.string(), "key", doc="scene id (unique within the build)", required=True),
    Column("frame_index", pa.int32(), "key", doc="index of the kept frame in the scene, from 0", required=True),
    Column("timestamp_us", pa.int64(), "identity", "us", "the camera's timestamp", required=True),
    Column("camera", pa.string(), "key", doc="camera / channel name", required=True),
    Column("image_path", pa.string(), "identity", doc="image path relative to the dataset root", required=True),
    # geometry
    Column("width", pa.int32(), "geometry", "px", "image width", required=True),
    Column("height", pa.int32(), "geometry", "px", "image height", required=True),
    Column("K", pa.list_(pa.float64(), 9), "geometry", "px", "intrinsics, row-major 3x3", required=True),
    Column("distortion", pa.list_(pa.float64()), "geometry", doc="OpenCV (k1, k2, p1, p2, k3); null = none"),
    Column("T_ego_cam", _POSE, "geometry", "m", "camera -> ego, row-major 4x4", required=True),
    Column("T_world_ego", _POSE, "geometry", "m", "ego -> world at the camera timestamp", required=True),
    Column("frame_T_world_ego", _POSE, "geometry", "m", "ego -> world at the frame's (LiDAR) timestamp"),
    # labels
    Column("depth", pa.binary(), "label", "m (png16: value/256)", "aligned dense depth, 0 = none"),
    Column(
        "lidar_depth", pa.binary(), "label", "m (sparse-u16: value/256)", "projected LiDAR: its pixels (sparse-u16)"
    ),
    # the size and intrinsics of the stored depth / lidar_depth ([output] label_long_side; null: width,
    # height and K, i.e. full resolution)
    Column("label_width", pa.int32(), "label", "px", "width of the stored depth and lidar_depth"),
    Column("label_height", pa.int32(), "label", "px", "height of the stored depth and lidar_depth"),
    Column("K_label", pa.list_(pa.float64(), 9), "label", "px", "intrinsics of the stored labels: diag(sx, sy, 1) K"),
    Column(
        "mask_source", pa.string(), "label", doc="where the valid mask came from: model, none (no mask output), unknown"
    ),
    # alignment
    Column("scale", _F64, "alignment", "1", "alignment scale: depth = scale * model + shift"),
    Column("shift", _F64, "alignment", "m", "alignment shift"),
    Column("points", pa.int32(), "alignment", doc="LiDAR pixels that entered the alignment"),
    Column("residual", _F64, "alignment", "1", "mean weighted absolute residual"),
    Column("degenerate", pa.bool_(), "alignment", doc="the alignment was degenerate"),
    # metrics (labelgen.filters.metrics defines them)
    Column("overlap", _F64, "metric", "percent", "LiDAR pixels inside the model mask"),
    Column("abs_rel", _F64, "metric", "1", "mean |a - l| / l over LiDAR pixels"),
    Column("abs_rel_holdout", _F64, "metric", "1", "abs_rel of fits on random halves, on the other halves"),
    Column("delta1", _F64, "metric", "0..1", "share of LiDAR pixels with max(a/l, l/a) < 1.25"),
    Column("delta1_holdout", _F64, "metric", "0..1", "delta1 of fits on random halves, on the other halves"),
    Column("lidar_points", pa.int32(), "metric", doc="LiDAR pixels after the z-buffer"),
    Column("uv_spread", _F64, "metric", "px at 512 px width", "mean std of the LiDAR pixel coordinates"),
    Column("scale_spread", _F64, "metric", "1", "std / median of the fit's scale over random halves"),
    Column("shift_rel", _F64, "metric", "1", "shift / median LiDAR depth of the fit pixels"),
    Column("structure_ratio", _F64, "metric", "1", "IQR of the aligned depth / IQR of the LiDAR depth"),
    Column("far_share", _F64, "metric", "0..1", "share of fit pixels whose aligned depth is >= 10 x the LiDAR's"),
    Column("exposure", _F64, "metric", "0..1", "share of clipped grey pixels"),
    Column("sharpness", _F64, "metric", "grey level^2", "variance of the Laplacian at 512 px width"),
    # error
    Column("error", pa.string(), "error", doc="null, or why this sample could not be processed"),
    # payload
    Column("image", pa.binary(), "payload", doc="the encoded image bytes (output.embed_images)"),
)

KEY: tuple[str, ...] = ("scene", "frame_index", "camera")

VERDICT_COLUMNS: tuple[Column, ...] = (
    Column("scene", pa.string(), "key", required=True),
    Column("frame_index", pa.int32(), "key", required=True),
    Column("camera", pa.string(), "key", required=True),
    Column("accepted", pa.bool_(), "verdict", doc="the label passed every rule (false for error rows)", required=True),
    Column("reasons", pa.list_(pa.string()), "verdict", doc="rule ids that fired", required=True),
    Column(
        "patterns",
        pa.list_(pa.string()),
        "verdict",
        doc="attributed failure patterns (a)-(e) and collapse",
        required=True,
    ),
)

LABEL_FIELDS: tuple[str, ...] = tuple(c.name for c in LABEL_COLUMNS)
VERDICT_FIELDS: tuple[str, ...] = tuple(c.name for c in VERDICT_COLUMNS if c.role == "verdict")
# Every column a reader can ask for: the label columns plus the verdict columns (joined on KEY).
COLUMNS: tuple[str, ...] = LABEL_FIELDS + VERDICT_FIELDS
METRIC_NAMES: tuple[str, ...] = tuple(c.name for c in LABEL_COLUMNS if c.role == "metric")
METRIC_COLUMNS: list[tuple[str, pa.DataType]] = [(c.name, c.type) for c in LABEL_COLUMNS if c.role == "metric"]
BLOB_COLUMNS: tuple[str, ...] = tuple(c.name for c in LABEL_COLUMNS if c.type == pa.binary())
REQUIRED_COLUMNS: tuple[str, ...] = tuple(c.name for c in LABEL_COLUMNS if c.required)

_BY_NAME = {c.name: c for c in LABEL_COLUMNS + VERDICT_COLUMNS}


def column(name: str) -> Column:
    """The :class:`Column` called ``name`` (label or verdict column); ``KeyError`` names the known ones."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown column {name!r}; columns: {', '.join(COLUMNS)}") from None


def shard_schema() -> pa.Schema:
    """The Arrow schema of a label shard (without key-value metadata)."""
    return pa.schema([pa.field(c.name, c.type) for c in LABEL_COLUMNS])


def verdict_schema() -> pa.Schema:
    """The Arrow schema of a verdict table (without key-value metadata)."""
    return pa.schema([pa.field(c.name, c.type) for c in VERDICT_COLUMNS])
