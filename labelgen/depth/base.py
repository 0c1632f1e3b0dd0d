"""Depth model protocol shared by every backend.

Public: :class:`DepthInput`, :class:`DepthOutput`, :class:`DepthModel`, :class:`DepthModelError`,
:func:`validate_output`.

A backend turns a batch of RGB images into dense depth plus a validity mask at the image's own
resolution. Depth may be metric or affine (alignment follows). Backends never download weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from labelgen.errors import LabelgenError


class DepthModelError(LabelgenError, RuntimeError):
    """A model failed on one sample (bad output, wrong shape...). Recorded per row, never fatal."""


@dataclass
class DepthInput:
    """One image for the model: ``image`` (H, W, 3) uint8 RGB as stored, its intrinsics ``K``
    (3, 3), and ``image_path`` (relative to the dataset root, as in shard rows)."""

    image: np.ndarray
    K: np.ndarray
    image_path: str


@dataclass
class DepthOutput:
    """Dense ``depth`` (H, W) float32 (metres or affine) and ``mask`` (H, W) bool (True = valid)."""

    depth: np.ndarray
    mask: np.ndarray


class DepthModel(Protocol):
    """What the pipeline needs from a backend.

    ``identity`` goes into the manifest: at least ``backend``, ``file`` and ``sha256``.
    ``predict`` returns one item per input, in order: a :class:`DepthOutput`, or a
    :class:`DepthModelError` instance for a sample the model failed on.
    """

    identity: dict
    batch_size: int

    def predict(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]: ...


def validate_output(out: DepthOutput, height: int, width: int, image_path: str) -> DepthOutput:
    """Check a model output; raise :class:`DepthModelError` naming the image when it is unusable."""
    depth = np.asarray(out.depth)
    mask = np.asarray(out.mask)
    if depth.shape != (height, width) or mask.shape != (height, width):
        raise DepthModelError(
            f"{image_path}: model output has shape {depth.shape} (mask {mask.shape}), expected {(height, width)}"
        )
    valid = mask.astype(bool)
    vals = depth[valid]
    if not np.all(np.isfinite(vals)):
        raise DepthModelError(
            f"{image_path}: model returned NaN or infinite depth on {int(np.sum(~np.isfinite(vals)))} valid pixels"
        )
    if np.any(vals < 0):
        raise DepthModelError(f"{image_path}: model returned negative depth on {int(np.sum(vals < 0))} valid pixels")
    return DepthOutput(depth=depth.astype(np.float32, copy=False), mask=valid)
