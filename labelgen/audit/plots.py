"""Audit figures: matplotlib plots (PNG bytes) and example overlays of an
:class:`~labelgen.audit.data.AuditContext` (WebP or JPEG bytes for the report, PNG on request);
nothing is written here.

Public: :func:`histogram_png`, :func:`sensitivity_png`, :func:`alignment_pngs`, :func:`example_pictures`,
:func:`example_pngs`, :func:`encode_picture`, :func:`figure`, :func:`to_png`, ``PICTURE_EXT``,
``PICTURE_QUALITY``, ``THUMB_WIDTH``.

Histograms stack the accepted (blue) and rejected (red) rows' values on the same bins, with the
threshold lines on top. The report's pictures are lossy WebP (``PICTURE_EXT``, quality
``PICTURE_QUALITY``, about 15-30 KB a 480 px panel; PNG was ten times that); the PNG variant
(:func:`example_pngs`) keeps every pixel's colour exact for tests and ``labelgen inspect``.

matplotlib is used without pyplot (no global backend state): each figure gets its own Agg canvas.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from labelgen.audit.data import AuditContext, Example, Histogram, SensitivityPlot, disabled_text

__all__ = [
    "figure",
    "to_png",
    "histogram_png",
    "sensitivity_png",
    "alignment_pngs",
    "example_pictures",
    "example_pngs",
    "encode_picture",
    "PICTURE_EXT",
    "PICTURE_QUALITY",
    "THUMB_WIDTH",
]

THUMB_WIDTH = 480
PICTURE_EXT = ".webp"
PICTURE_QUALITY = 80
_ACCEPTED, _REJECTED = "#4c78a8", "#e45756"
_COLOURS = ["#111111", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def figure(w: float = 5.0, h: float = 3.2) -> Any:
    """A matplotlib ``Figure`` with its own Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)  # attaches itself to the figure
    return fig


def to_png(fig: Any) -> bytes:
    """The figure as PNG bytes (tight layout)."""
    import io

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _thr_lines(ax: Any, h: Histogram) -> None:
    datasets = sorted({ds for _, ds, _, _ in h.lines})
    for key, ds, value, style in h.lines:
        colour = _COLOURS[datasets.index(ds) % len(_COLOURS)]
        label = f"{key} = {value:g}" + (f" ({ds})" if h.several_datasets else "")
        ax.axvline(value, color=colour, ls=style, lw=1.5, label=label)


def _finite(values: np.ndarray, log: bool) -> np.ndarray:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return v[v > 0] if log else v


def _axis_range(v: np.ndarray, marks: list[float]) -> tuple[float, float]:
    """The x range of a linear histogram: the whole data, unless a few outliers would squeeze the
    rest into a couple of bins; then the 1st-99th percentile widened to the threshold marks."""
    lo, hi = float(v.min()), float(v.max())
    p_lo, p_hi = (float(x) for x in np.percentile(v, [1, 99]))
    fin = [m for m in marks if math.isfinite(m)]
    p_lo, p_hi = min([p_lo, *fin]), max([p_hi, *fin])
    pad = 0.05 * (p_hi - p_lo)
    if p_hi > p_lo and hi - lo > 3 * (p_hi - p_lo + 2 * pad):
        return max(lo, p_lo - pad), min(hi, p_hi + pad)
    return lo, hi


def _hist(
    ax: Any,
    values: np.ndarray,
    log: bool = False,
    split: tuple[np.ndarray, np.ndarray] | None = None,
    marks: list[float] | None = None,
) -> tuple[int, int]:
    """Histogram of ``values``; with ``split`` = (accepted, rejected) values, the two stacked on the
    same bins. A few far outliers are drawn in the end bins (:func:`_axis_range`, ``marks``: the
    threshold values that must stay on the axis). Returns (values drawn in the end bins, values
    not drawn: zero or negative on a log axis)."""
    v = _finite(values, log)
    allv = np.asarray(values, np.float64)
    not_drawn = int((np.isfinite(allv) & (allv <= 0)).sum()) if log else 0
    if v.size == 0:
        ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
        return 0, not_drawn
    lo, hi = float(v.min()), float(v.max())
    if log and v.max() / max(v.min(), 1e-12) > 50:
        bins: Any = np.geomspace(v.min(), v.max() * 1.0001, 50)
        ax.set_xscale("log")
    else:
        lo, hi = _axis_range(v, marks or [])
        bins = np.linspace(lo, hi if hi > lo else lo + 1e-9, 51)
    outside = int(((v < lo) | (v > hi)).sum())
    if split is None:
        ax.hist(np.clip(v, lo, hi), bins=bins, color=_ACCEPTED, alpha=0.85)
        return outside, not_drawn
    acc, rej = (np.clip(_finite(x, log), lo, hi) for x in split)
    ax.hist(
        [acc, rej],
        bins=bins,
        stacked=True,
        color=[_ACCEPTED, _REJECTED],
        alpha=0.9,
        label=[f"accepted ({acc.size})", f"rejected ({rej.size})"],
    )
    return outside, not_drawn


def histogram_png(h: Histogram, title: str | None = None) -> bytes:
    """A metric's histogram, accepted and rejected rows stacked, with its threshold lines (dashed:
    reject, dotted: attribution)."""
    fig = figure()
    ax = fig.add_subplot(111)
    split = (h.accepted, h.rejected) if h.accepted.size + h.rejected.size else None
    outside, not_drawn = _hist(ax, h.values, log=h.log, split=split, marks=[value for _, _, value, _ in h.lines])
    _thr_lines(ax, h)
    notes = [f"{h.missing} missing"] if h.missing else []
    if h.disabled:
        notes.append(disabled_text(h.disabled, h.several_datasets))
    if outside:
        notes.append(f"{outside} beyond the axis, in the end bins")
    if not_drawn:
        notes.append(f"{not_drawn} at or below 0, not drawn (log axis)")
    ax.set_title(title or h.metric, fontsize=11)
    if notes:
        ax.set_xlabel("; ".join(notes), fontsize=8)
    ax.set_ylabel("images")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    return to_png(fig)


def sensitivity_png(sp: SensitivityPlot) -> bytes:
    """Images a rule rejects as its threshold moves: alone (solid) and with every other rule (dashed)."""
    n = len(sp.subplots)
    fig = figure(5.0 * n, 3.2)
    for j, (key, panels) in enumerate(sp.subplots):
        ax = fig.add_subplot(1, n, j + 1)
        notes: list[str] = []  # why a panel has no active-threshold line
        for pan in panels:
            suffix = f" ({pan.dataset})" if sp.several_datasets else ""
            ax.plot(pan.grid, pan.alone, label=f"{sp.rule} alone{suffix}")
            ax.plot(pan.grid, pan.total, ls="--", label=f"all rules{suffix}")
            if pan.active is not None and math.isfinite(pan.active) and pan.active_alone is not None:
                ax.axvline(pan.active, color="#d62728", lw=1)
                ax.plot([pan.active], [pan.active_alone], "o", color="#d62728")
            elif pan.active is not None and math.isinf(pan.active):
                notes.append(f"{key} = {pan.active:g}{suffix}: disabled (±inf), never fires")
            else:
                notes.append(f"{key}{suffix}: no threshold in the manifest")
        ax.set_xlabel(f"{key} ({sp.metric})" + "".join(f"\n{t}" for t in notes), fontsize=8 if notes else None)
        ax.set_ylabel("images rejected")
        ax.set_title(sp.rule if not sp.bounds else f"{sp.rule}: {'lower' if j == 0 else 'upper'} bound")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    return to_png(fig)


def alignment_pngs(ctx: AuditContext) -> dict[str, bytes]:
    """``align_scale``, ``align_shift`` histograms and ``align_residual_vs_points`` (name -> PNG)."""
    al = ctx.alignment
    out = {}
    for name in ("scale", "shift"):
        if name in al:
            out[f"align_{name}"] = histogram_png(al[name], title=f"alignment {name}")
    fig = figure(6.0, 3.6)
    ax = fig.add_subplot(111)
    pts, res = al["points"], al["residual"]
    ok = np.isfinite(pts) & np.isfinite(res) & (pts > 0)
    for m, colour, label in ((al["accepted"], _ACCEPTED, "accepted"), (al["rejected"], _REJECTED, "rejected")):
        sel = ok & m
        if sel.any():
            ax.scatter(pts[sel], res[sel], s=6, alpha=0.6, color=colour, label=f"{label} ({int(sel.sum())})")
    if ok.any() and pts[ok].max() / max(pts[ok].min(), 1) > 20:
        ax.set_xscale("log")
    ax.set_xlabel("LiDAR points used by the alignment")
    ax.set_ylabel("mean weighted residual")
    ax.set_title("residual vs number of LiDAR points")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    out["align_residual_vs_points"] = to_png(fig)
    return out


def encode_picture(rgb: np.ndarray, ext: str = PICTURE_EXT, quality: int = PICTURE_QUALITY) -> bytes:
    """An RGB uint8 picture as ``.webp`` / ``.jpg`` (lossy, ``quality`` 1-100) or ``.png`` bytes."""
    params = {".webp": [cv2.IMWRITE_WEBP_QUALITY, quality], ".jpg": [cv2.IMWRITE_JPEG_QUALITY, quality], ".png": []}
    if ext not in params:
        raise ValueError(f"picture format must be one of {', '.join(params)}, not {ext!r}")
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(np.asarray(rgb, np.uint8)[..., ::-1]), params[ext])
    if not ok:
        raise ValueError(f"cannot encode a {rgb.shape} picture as {ext}")
    return buf.tobytes()


def example_pictures(
    ex: Example, max_width: int = THUMB_WIDTH, ext: str = PICTURE_EXT, quality: int = PICTURE_QUALITY
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """The four overlay panels of an example (image, LiDAR, depth, error) encoded as ``ext``, and their legend.

    The panels are :func:`labelgen.audit.inspect.overlay_panels`: at most ``max_width`` wide, with
    a colour bar below the LiDAR and depth panels (metres, :mod:`labelgen.audit.colormap`; magenta =
    no label) and below the error panel (%).

    Raises :class:`labelgen.audit.inspect.InspectError` when a blob cannot be decoded.
    """
    from labelgen.audit.inspect import InspectError, overlay_panels, render_overlays

    w = int(ex.row.get("label_width") or ex.row["width"])  # overlays are drawn at the stored label size
    overlays, legend = render_overlays(ex.row, ex.image, dot_radius=max(1, round(1.5 * w / max_width)))
    out = {}
    for kind, img in overlay_panels(overlays, legend, max_width, pad_image=True).items():  # with colour bars
        try:
            out[kind] = encode_picture(img, ext, quality)
        except ValueError as exc:
            raise InspectError(f"the {kind} overlay of {ex.row.get('image_path')}: {exc}") from None
    return out, legend


def example_pngs(ex: Example, max_width: int = THUMB_WIDTH) -> tuple[dict[str, bytes], dict[str, Any]]:
    """:func:`example_pictures` as lossless PNGs (every pixel keeps its exact map colour)."""
    return example_pictures(ex, max_width, ".png")
