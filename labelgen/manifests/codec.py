"""Depth image codec: PNG-16 of round(depth_m * 256), 0 = no value.

Public: :func:`encode_depth_png16`, :func:`decode_depth_png16`, ``DEPTH_SCALE``, ``MAX_DEPTH_M``.

The resolution is 1/256 m (3.9 mm); the largest representable depth is 65535/256 = 255.996 m.
Deeper values are dropped (written as 0) rather than clipped, so a stored value is never wrong.
"""

from __future__ import annotations

import cv2
import numpy as np

from labelgen.errors import LabelgenError

__all__ = ["DEPTH_SCALE", "MAX_DEPTH_M", "encode_depth_png16", "decode_depth_png16", "CodecError"]

DEPTH_SCALE = 256.0
MAX_DEPTH_M = 65535.0 / DEPTH_SCALE


class CodecError(LabelgenError, ValueError):
    """A depth blob does not decode."""


def encode_depth_png16(depth_m: np.ndarray, sparse: bool = False) -> bytes:
    """(H, W) depth in metres (0 or NaN = none) -> PNG-16 bytes.

    ``sparse=True`` for mostly-empty images (projected LiDAR): PNG's per-row prediction filters
    buy nothing there, and skipping them is ~2.7x faster at the same size.
    """
    # float32 throughout: depth * 256 < 2**17 keeps 1/128 of a quantum of precision, and a
    # 1600x900 image takes a few ms instead of ~10 in float64. NaN fails both comparisons.
    q = np.asarray(depth_m, dtype=np.float32) * np.float32(DEPTH_SCALE)
    q = np.rint(q, out=q)
    q[~((q >= 0) & (q <= 65535))] = 0
    # zlib's RLE strategy at level 1: on real 1600x900 labels ~3.5x faster than the default
    # (level 6: 86 ms -> 25 ms) for ~2% more bytes; any PNG decoder reads it.
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if sparse and hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.8
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", q.astype(np.uint16), params)
    if not ok:  # pragma: no cover - cv2 fails only on impossible input
        raise CodecError("PNG encoding of a depth image failed")
    return buf.tobytes()


def decode_depth_png16(blob: bytes) -> np.ndarray:
    """PNG-16 bytes -> (H, W) float32 metres, 0 = none."""
    arr = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED) if blob else None
    if arr is None or arr.dtype != np.uint16 or arr.ndim != 2:
        raise CodecError("depth blob is not a single-channel 16-bit PNG")
    return arr.astype(np.float32) / np.float32(DEPTH_SCALE)
