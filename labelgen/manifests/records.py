"""The typed record of one labelled image, and its two rows (label shard, verdict table).

Public: :class:`ImageIdentity`, :class:`ImageGeometry`, :class:`Alignment`, :class:`Metrics`,
:class:`Verdict`, :class:`ImageRecord`, :class:`SchemaError`.

The pipeline builds one :class:`ImageRecord` per (scene, frame, camera); the shard writer takes
``record.label_row()`` and the verdict writer ``record.verdict_row()``. Both rows carry exactly the
columns of :mod:`labelgen.manifests.schema` (a test keeps the dataclasses and the schema in step),
and the writers refuse a row with an unknown or a missing field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labelgen.errors import LabelgenError
from labelgen.manifests.schema import KEY, LABEL_FIELDS, METRIC_NAMES, VERDICT_FIELDS

__all__ = [
    "ImageIdentity",
    "ImageGeometry",
    "LabelGeometry",
    "Alignment",
    "Metrics",
    "Verdict",
    "ImageRecord",
    "SchemaError",
    "check_row",
]


class SchemaError(LabelgenError, ValueError):
    """A row does not match the schema (unknown or missing field)."""


def _flat(a: Any, n: int | None) -> list[float] | None:
    if a is None:
        return None
    out = np.asarray(a, dtype=np.float64).ravel()
    if n is not None and out.size != n:
        raise SchemaError(f"expected {n} numbers, got {out.size}")
    return out.tolist()


def _finite_or_none(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class ImageIdentity:
    """Which image a row is about; ``(scene, frame_index, camera)`` is the key of every table."""

    dataset: str
    split: str
    scene: str
    frame_index: int
    timestamp_us: int
    camera: str
    image_path: str

    @property
    def key(self) -> tuple[str, int, str]:
        return (self.scene, self.frame_index, self.camera)


@dataclass(frozen=True)
class ImageGeometry:
    """Image size, intrinsics, distortion and poses (numpy arrays; stored row-major)."""

    width: int
    height: int
    K: np.ndarray
    T_ego_cam: np.ndarray
    T_world_ego: np.ndarray
    distortion: np.ndarray | None = None
    frame_T_world_ego: np.ndarray | None = None

    def columns(self) -> dict[str, Any]:
        return {
            "width": int(self.width),
            "height": int(self.height),
            "K": _flat(self.K, 9),
            "distortion": _flat(self.distortion, None),
            "T_ego_cam": _flat(self.T_ego_cam, 16),
            "T_world_ego": _flat(self.T_world_ego, 16),
            "frame_T_world_ego": _flat(self.frame_T_world_ego, 16),
        }


@dataclass(frozen=True)
class LabelGeometry:
    """Size and intrinsics of the stored labels (``[output] label_long_side``; see
    :mod:`labelgen.resample`); ``None`` = the image's own ``width``, ``height`` and ``K``."""

    label_width: int | None = None
    label_height: int | None = None
    K_label: np.ndarray | None = None

    def columns(self) -> dict[str, Any]:
        return {
            "label_width": None if self.label_width is None else int(self.label_width),
            "label_height": None if self.label_height is None else int(self.label_height),
            "K_label": _flat(self.K_label, 9),
        }


@dataclass(frozen=True)
class Alignment:
    """The stored part of an alignment result (``depth = scale * model + shift``)."""

    scale: float | None = None
    shift: float | None = None
    points: int | None = None
    residual: float | None = None
    degenerate: bool | None = None

    @classmethod
    def from_result(cls, res: Any) -> Alignment:
        """From a :class:`labelgen.align.AlignResult` (non-finite values become null)."""
        return cls(
            scale=_finite_or_none(res.scale),
            shift=_finite_or_none(res.shift),
            points=int(res.points),
            residual=_finite_or_none(res.residual),
            degenerate=bool(res.degenerate),
        )

    def columns(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Metrics:
    """Per-image label-quality metrics (definitions in :mod:`labelgen.filters.metrics`); null = not
    computed or not applicable."""

    overlap: float | None = None
    abs_rel: float | None = None
    abs_rel_holdout: float | None = None
    delta1: float | None = None
    delta1_holdout: float | None = None
    lidar_points: int | None = None
    uv_spread: float | None = None
    scale_spread: float | None = None
    shift_rel: float | None = None
    structure_ratio: float | None = None
    far_share: float | None = None
    exposure: float | None = None
    sharpness: float | None = None

    @classmethod
    def from_mapping(cls, values: Any) -> Metrics:
        """From a mapping of metric name -> value; unknown names are an error."""
        unknown = set(values) - set(METRIC_NAMES)
        if unknown:
            raise SchemaError(f"unknown metric(s) {', '.join(sorted(unknown))}; metrics: {', '.join(METRIC_NAMES)}")
        return cls(**{k: values[k] for k in values})

    def columns(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["lidar_points"] = None if self.lidar_points is None else int(self.lidar_points)
        for k, v in out.items():
            if k != "lidar_points":
                out[k] = _finite_or_none(v)
        return out


@dataclass(frozen=True)
class Verdict:
    """The filter's decision on one image."""

    accepted: bool = False
    reasons: tuple[str, ...] = ()
    patterns: tuple[str, ...] = ()

    def columns(self) -> dict[str, Any]:
        return {"accepted": bool(self.accepted), "reasons": list(self.reasons), "patterns": list(self.patterns)}


@dataclass
class ImageRecord:
    """Everything labelgen stores about one image. ``error`` set means no labels (a row that
    names the failing file); ``verdict`` is then the rejecting default. ``mask_source``: where the
    model's valid mask came from (``model``, ``none``: the model outputs no mask; ``unknown``: a build
    upgraded from before this column)."""

    identity: ImageIdentity
    geometry: ImageGeometry
    depth: bytes | None = None
    lidar_depth: bytes | None = None
    mask_source: str | None = None
    label_geometry: LabelGeometry = field(default_factory=LabelGeometry)
    image: bytes | None = None
    alignment: Alignment = field(default_factory=Alignment)
    metrics: Metrics = field(default_factory=Metrics)
    verdict: Verdict = field(default_factory=Verdict)
    error: str | None = None

    @property
    def key(self) -> tuple[str, int, str]:
        return self.identity.key

    def label_row(self) -> dict[str, Any]:
        """The label-shard row: exactly the columns of ``schema.LABEL_COLUMNS``."""
        row: dict[str, Any] = {
            **dataclasses.asdict(self.identity),
            **self.geometry.columns(),
            "depth": self.depth,
            "lidar_depth": self.lidar_depth,
            "mask_source": self.mask_source,
            **self.label_geometry.columns(),
            **self.alignment.columns(),
            **self.metrics.columns(),
            "error": self.error,
            "image": self.image,
        }
        row["frame_index"] = int(row["frame_index"])
        row["timestamp_us"] = int(row["timestamp_us"])
        return row

    def verdict_row(self) -> dict[str, Any]:
        """The verdict-table row: the key plus ``accepted``, ``reasons``, ``patterns``."""
        v = Verdict() if self.error is not None else self.verdict
        return {**dict(zip(KEY, self.key)), **v.columns()}


def check_row(row: dict[str, Any], fields: tuple[str, ...], what: str) -> None:
    """Raise :class:`SchemaError` unless ``row`` has exactly ``fields`` (names the odd ones)."""
    keys = set(row)
    want = set(fields)
    if keys != want:
        unknown = sorted(keys - want)
        missing = sorted(want - keys)
        parts = []
        if unknown:
            parts.append(f"unknown field(s) {', '.join(unknown)}")
        if missing:
            parts.append(f"missing field(s) {', '.join(missing)}")
        raise SchemaError(f"{what} row {'; '.join(parts)}; the schema's fields are: {', '.join(fields)}")


# The dataclasses above and the schema must list the same columns (checked at import, cheaply).
_RECORD_FIELDS = (
    tuple(f.name for f in dataclasses.fields(ImageIdentity))
    + tuple(f.name for f in dataclasses.fields(ImageGeometry))
    + ("depth", "lidar_depth", "mask_source")
    + tuple(f.name for f in dataclasses.fields(LabelGeometry))
    + tuple(f.name for f in dataclasses.fields(Alignment))
    + tuple(f.name for f in dataclasses.fields(Metrics))
    + ("error", "image")
)
assert set(_RECORD_FIELDS) == set(LABEL_FIELDS), sorted(set(_RECORD_FIELDS) ^ set(LABEL_FIELDS))
assert tuple(f.name for f in dataclasses.fields(Verdict)) == VERDICT_FIELDS
assert tuple(f.name for f in dataclasses.fields(Metrics)) == METRIC_NAMES
