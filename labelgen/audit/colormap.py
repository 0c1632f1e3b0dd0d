"""Depth and error colours shared by ``labelgen audit`` and ``labelgen inspect``.

Public: :func:`colorize_depth`, :func:`colorize_error`, :func:`depth_range`, :func:`colorbar_strip`,
:func:`add_colorbar`, :func:`lut`, ``NO_LABEL``, ``DEPTH_CMAP_RANGE``, ``FIXED_DEPTH_RANGE_M``,
``DEPTH_PERCENTILES``, ``MIN_NO_LABEL_DISTANCE``.

What the colours mean:

* **Depth** (``colorize_depth``): turbo restricted to its middle range (``DEPTH_CMAP_RANGE``: from
  the blue at 10 % to the dark red at 90 %, so neither end is near black or near the no-label
  colour), near = red, far = blue. Values are clipped to ``[vmin, vmax]``: anything nearer than
  ``vmin`` is drawn in the nearest colour, anything farther than ``vmax`` (a far sky, a wall the
  model put at 500 m) in the farthest blue -- never in the no-label colour.
* **No label**: ``NO_LABEL`` (magenta) where the depth is 0, negative or not finite. No colour of
  either map lies within ``MIN_NO_LABEL_DISTANCE`` (RGB Euclidean) of it; a ``no_label`` colour that
  does is refused with a ``ValueError``.
* **Relative error** (``colorize_error``): viridis from 0 (dark blue) to ``cap`` (yellow); errors
  above the cap are drawn in yellow; NaN (no label under the LiDAR point) in the no-label colour.

The range a row's pictures use (:func:`depth_range`): ``vmin`` / ``vmax`` = the 1st / 99th
percentile (``DEPTH_PERCENTILES``) of the first of the given depth maps that has a valid value --
the overlays pass the row's LiDAR depth first, so the LiDAR dots and the dense depth share one scale
fitted to the measured range -- or ``FIXED_DEPTH_RANGE_M`` (1-80 m) when none has.

Colour bars (:func:`colorbar_strip`, :func:`add_colorbar`) are a strip drawn *below* a panel (no
pixel of the picture is covered): the colour ramp with ticks in metres (or %), a triangle at each
end whose values are clipped into the end colour, and a swatch of the no-label colour.

All colours are RGB uint8.
"""

from __future__ import annotations

import math
from functools import cache

import cv2
import numpy as np

__all__ = [
    "NO_LABEL",
    "DEPTH_CMAP_RANGE",
    "DEPTH_PERCENTILES",
    "FIXED_DEPTH_RANGE_M",
    "MIN_NO_LABEL_DISTANCE",
    "lut",
    "colorize_depth",
    "colorize_error",
    "depth_range",
    "colorbar_strip",
    "add_colorbar",
]

NO_LABEL = (255, 0, 255)  # magenta: no label (depth 0 / NaN); no depth or error colour is near it
DEPTH_CMAP_RANGE = (0.10, 0.90)  # the part of turbo used for depth (its near-black ends are left out)
DEPTH_PERCENTILES = (1.0, 99.0)  # vmin, vmax of a row's pictures: percentiles of the valid depth
FIXED_DEPTH_RANGE_M = (1.0, 80.0)  # the range when there is no valid depth at all
MIN_NO_LABEL_DISTANCE = 100.0  # RGB Euclidean distance a no-label colour keeps from every map colour
_N = 256
_BAR_BG = (255, 255, 255)
_BAR_FG = (20, 20, 20)


@cache
def _lut(kind: str) -> np.ndarray:
    if kind == "depth":
        base = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
        lo, hi = DEPTH_CMAP_RANGE
        t = np.linspace(hi, lo, _N) * 255.0  # index 0 = near = the red end
        out = np.stack([np.interp(t, np.arange(256), base[:, c].astype(np.float64)) for c in range(3)], axis=1)
        table = np.rint(out).astype(np.uint8)
    elif kind == "error":
        table = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
    else:
        raise ValueError(f"colour map must be 'depth' or 'error', not {kind!r}")
    table = np.ascontiguousarray(table)
    table.setflags(write=False)
    return table


def lut(kind: str = "depth") -> np.ndarray:
    """The (256, 3) uint8 RGB table of a map: ``depth`` (index 0 = ``vmin`` = near) or ``error``."""
    return _lut(kind)


def _check_no_label(no_label: tuple[int, int, int], kind: str) -> np.ndarray:
    c = np.asarray(no_label, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or np.any(c < 0) or np.any(c > 255):
        raise ValueError(f"no_label must be an (R, G, B) colour with values 0-255, not {no_label!r}")
    d = float(np.sqrt(((_lut(kind).astype(np.float64) - c) ** 2).sum(axis=1)).min())
    if d < MIN_NO_LABEL_DISTANCE:
        raise ValueError(
            f"no_label {tuple(int(v) for v in c)} is too close to a colour of the {kind} map (distance {d:.0f} < "
            f"{MIN_NO_LABEL_DISTANCE:.0f}): it would not be told apart from a labelled pixel"
        )
    return c.astype(np.uint8)


def _apply(values: np.ndarray, valid: np.ndarray, lo: float, hi: float, kind: str, no_label) -> np.ndarray:
    colour = _check_no_label(no_label, kind)
    v = np.asarray(values, dtype=np.float64)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"colour range must be finite, not [{lo}, {hi}]")
    span = max(hi - lo, 1e-12)
    t = np.clip((np.where(valid, v, lo) - lo) / span, 0.0, 1.0)
    out = _lut(kind)[np.rint(t * (_N - 1)).astype(np.intp)]
    out[~valid] = colour
    return out


def colorize_depth(
    depth: np.ndarray, vmin: float, vmax: float, no_label: tuple[int, int, int] = NO_LABEL
) -> np.ndarray:
    """Depth (any shape, metres) -> RGB uint8 of shape ``depth.shape + (3,)``.

    Valid depth (finite, > 0) is clipped to ``[vmin, vmax]`` and drawn near = red ... far = blue
    (see the module docstring); 0, negative and non-finite values are drawn in ``no_label``, a
    colour the map never uses (a ``ValueError`` if it is within ``MIN_NO_LABEL_DISTANCE`` of one).
    """
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    return _apply(d, valid, float(vmin), float(vmax), "depth", no_label)


def colorize_error(rel: np.ndarray, cap: float, no_label: tuple[int, int, int] = NO_LABEL) -> np.ndarray:
    """Relative error (any shape) -> RGB uint8: viridis over ``[0, cap]`` (above the cap: yellow);
    NaN / negative (no label to compare) in ``no_label``."""
    r = np.asarray(rel)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r >= 0)
    return _apply(r, valid, 0.0, float(cap), "error", no_label)


def depth_range(
    *depths: np.ndarray | None, percentiles: tuple[float, float] = DEPTH_PERCENTILES
) -> tuple[float, float]:
    """``(vmin, vmax)``: the ``percentiles`` of the valid (finite, > 0) values of the first given
    map that has any, else ``FIXED_DEPTH_RANGE_M``; ``vmax > vmin`` always."""
    for d in depths:
        if d is None:
            continue
        v = np.asarray(d, dtype=np.float64)
        v = v[np.isfinite(v) & (v > 0)]
        if v.size:
            lo, hi = np.percentile(v, percentiles)
            return float(lo), float(max(hi, lo * 1.001 + 1e-3))
    return FIXED_DEPTH_RANGE_M


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values inside ``[lo, hi]`` (about ``n`` of them)."""
    span = hi - lo
    if not (span > 0 and math.isfinite(span)):
        return [lo]
    raw = span / max(n, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    k = 0
    while first + k * step <= hi * (1 + 1e-9) + 1e-12:
        ticks.append(first + k * step)
        k += 1
    return ticks


def _fmt_tick(v: float, unit: str) -> str:
    """A tick label with just the digits the (round) tick value has: 5, 7.5, 12.5, 0.25."""
    if unit == "%":
        return f"{round(100 * v, 4):g}%"
    return f"{round(v, 6):g}" + (f" {unit}" if unit else "")


def colorbar_strip(
    width: int,
    vmin: float,
    vmax: float,
    kind: str = "depth",
    unit: str = "m",
    no_label: tuple[int, int, int] | None = NO_LABEL,
    title: str | None = None,
) -> np.ndarray:
    """A (H, ``width``, 3) uint8 RGB colour-bar strip for a panel ``width`` px wide.

    The ramp of ``kind`` (``depth``: ``vmin`` = near on the left; ``error``: 0 ... ``vmax`` = the
    cap) with round ticks labelled in ``unit`` (``m`` or ``%``), a triangle at each clipped end, an
    optional ``title`` on the left and, when ``no_label`` is given, its swatch labelled "no label".
    Sizes scale with ``width`` (480 px wide: a strip about 45 px high).
    """
    width = int(width)
    s = max(width / 480.0, 0.4)
    font, fs, th = cv2.FONT_HERSHEY_SIMPLEX, 0.5 * s, max(1, round(s))
    (_, text_h), _ = cv2.getTextSize("0", font, fs, th)
    pad, tri = max(2, round(6 * s)), max(3, round(7 * s))
    y0, y1 = pad, pad + max(5, round(14 * s))  # the ramp's rows
    h = y1 + round(5 * s) + text_h + pad + round(2 * s)
    strip = np.full((h, width, 3), _BAR_BG, np.uint8)
    ym = (y0 + y1 - 1) // 2
    text_y = ym + text_h // 2  # baseline of text centred on the ramp
    x0, x1 = pad + tri, width - pad - tri
    if title:
        (tw, _), _ = cv2.getTextSize(title, font, fs, th)
        cv2.putText(strip, title, (pad, text_y), font, fs, _BAR_FG, th, cv2.LINE_AA)
        x0 = max(x0, pad + tw + pad + tri)
    if no_label is not None:
        colour = tuple(int(c) for c in _check_no_label(no_label, kind))
        text = "no label"
        (tw, _), _ = cv2.getTextSize(text, font, fs, th)
        right = width - pad
        cv2.putText(strip, text, (right - tw, text_y), font, fs, _BAR_FG, th, cv2.LINE_AA)
        sx1 = right - tw - max(2, round(4 * s))
        sx0 = sx1 - (y1 - y0)
        cv2.rectangle(strip, (sx0, y0), (sx1, y1 - 1), colour, -1)
        cv2.rectangle(strip, (sx0, y0), (sx1, y1 - 1), _BAR_FG, 1)
        x1 = min(x1, sx0 - pad - tri)
    if x1 - x0 < 8:  # too narrow for a ramp: only the strip background (and the swatch)
        return strip
    table = _lut(kind)
    idx = np.rint(np.linspace(0, _N - 1, x1 - x0)).astype(np.intp)
    strip[y0:y1, x0:x1] = table[idx][None, :, :]
    cv2.rectangle(strip, (x0, y0), (x1 - 1, y1 - 1), _BAR_FG, 1)
    # Triangles: values below vmin / above vmax are drawn in the end colours (clipped).
    ends = [(x0 - 1, -1, table[0]), (x1, 1, table[-1])] if kind == "depth" else [(x1, 1, table[-1])]
    for x, sign, c in ends:
        pts = np.array([[x, y0], [x + sign * tri, ym], [x, y1 - 1]], np.int32)
        cv2.fillConvexPoly(strip, pts, tuple(int(v) for v in c), cv2.LINE_AA)
        cv2.polylines(strip, [pts], False, _BAR_FG, 1, cv2.LINE_AA)
    ticks = _nice_ticks(vmin, vmax, n=max(2, min(6, (x1 - x0) // max(1, round(60 * s)))))
    last_right = -(10**9)
    for k, v in enumerate(ticks):
        x = x0 + round((v - vmin) / max(vmax - vmin, 1e-12) * (x1 - x0 - 1))
        label = _fmt_tick(v, unit if k == len(ticks) - 1 or unit == "%" else "")
        (tw, _), _ = cv2.getTextSize(label, font, fs, th)
        tx = int(np.clip(x - tw // 2, 0, width - tw))
        if tx <= last_right + round(4 * s):
            continue
        cv2.line(strip, (x, y1), (x, y1 + max(2, round(3 * s))), _BAR_FG, 1)
        cv2.putText(strip, label, (tx, y1 + round(5 * s) + text_h), font, fs, _BAR_FG, th, cv2.LINE_AA)
        last_right = tx + tw
    return strip


def add_colorbar(img: np.ndarray, vmin: float, vmax: float, **kwargs) -> np.ndarray:
    """``img`` (H, W, 3) with :func:`colorbar_strip` (same keyword arguments) stacked below it."""
    strip = colorbar_strip(img.shape[1], vmin, vmax, **kwargs)
    return np.concatenate([np.asarray(img, np.uint8), strip], axis=0)
