"""Audit HTML: renders an :class:`~labelgen.audit.data.AuditContext` and the figures' relative
paths into one self-contained page (inline CSS, no script, no network).

Public: :class:`Figures`, :class:`ExampleFigures`, :func:`render_html`.
"""

from __future__ import annotations

import html
import math
import time
from dataclasses import dataclass, field
from typing import Any

from labelgen.audit.data import METRICS, PATTERN_NAMES, AuditContext, not_applicable_rows
from labelgen.filters.rules import RULE_PATTERNS

__all__ = ["Figures", "ExampleFigures", "render_html"]

_MAX_TABLE_ROWS = 200
_MAX_ERROR_ROWS = 500


@dataclass
class ExampleFigures:
    """The panels of one example: kind -> relative src, the overlay legend, a note (e.g. no image)."""

    srcs: dict[str, str] = field(default_factory=dict)
    legend: dict[str, Any] = field(default_factory=dict)
    note: str | None = None


@dataclass
class Figures:
    """Relative ``src`` of every image of the report."""

    metrics: list[tuple[str, str]] = field(default_factory=list)  # (metric, src)
    sensitivity: list[tuple[str, str]] = field(default_factory=list)  # (rule, src)
    alignment: list[str] = field(default_factory=list)
    examples: dict[str, list[ExampleFigures]] = field(default_factory=dict)  # pattern -> per example


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:1.6em}h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:2em}
table{border-collapse:collapse;margin:8px 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}.warn{background:#fff3cd;padding:8px;border:1px solid #e0c060}
.grid{display:flex;flex-wrap:wrap;gap:12px}.grid img{max-width:100%}.card{border:1px solid #ddd;padding:8px;margin:8px 0}
.ex{display:grid;grid-template-columns:repeat(4,1fr);gap:6px}.ex figure{margin:0}.ex img{width:100%}
.scroll{overflow-x:auto;max-width:100%}figcaption{font-size:12px;color:#555}.big{font-size:1.3em;font-weight:bold}code{background:#f5f5f5;padding:0 3px}
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f}%" if b else "-"


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _group_table(title: str, rows: list[dict[str, Any]], rules: list[str]) -> str:
    head = "".join(f"<th>{_e(r)}</th>" for r in rules) + "".join(f"<th>({p})</th>" for p in PATTERN_NAMES)
    body = []
    for g in rows[:_MAX_TABLE_ROWS]:
        cells = "".join(f"<td>{_pct(g['rules'][r], g['images'])}</td>" for r in rules)
        cells += "".join(f"<td>{_pct(g['patterns'][p], g['images'])}</td>" for p in PATTERN_NAMES)
        body.append(
            f"<tr><td class=l>{_e(g['key'])}</td><td>{g['images']}</td><td>{g['accepted']}</td><td>{g['rejected']}</td>"
            f"<td>{g['errors']}</td><td>{_pct(g['rejected'], g['images'])}</td>{cells}</tr>"
        )
    more = (
        f"<p>{len(rows) - _MAX_TABLE_ROWS} more not shown (sorted by share rejected).</p>"
        if len(rows) > _MAX_TABLE_ROWS
        else ""
    )
    return (
        f"<h3>Per {_e(title)}</h3><p>Share of images rejected by each rule and pattern.</p><div class=scroll><table>"
        f"<tr><th class=l>{_e(title)}</th>"
        f"<th>images</th><th>accepted</th><th>rejected</th><th>errors</th><th>% rejected</th>{head}</tr>"
        + "".join(body)
        + f"</table></div>{more}"
    )


def _totals(ctx: AuditContext) -> list[str]:
    c = ctx.counts
    parts = ["<h2 id=totals>Totals</h2><table id=totals-table>"]
    for key in ("images", "accepted", "rejected", "errors"):
        parts.append(
            f"<tr data-total='{key}' data-count='{c[key]}'><th class=l>{key}</th><td>{c[key]}</td>"
            f"<td>{_pct(c[key], c['images'])}</td></tr>"
        )
    parts.append(f"<tr><th class=l>scenes</th><td>{ctx.n_scenes}</td><td></td></tr>")
    parts.append(f"<tr><th class=l>failed scenes</th><td>{len(ctx.failed_scenes)}</td><td></td></tr></table>")
    parts.append(
        "<h3>Failure patterns</h3><table id=patterns-table><tr><th class=l>pattern</th><th>rejected images</th>"
        "<th>% of images</th><th>% of rejected</th></tr>"
    )
    for p, name in PATTERN_NAMES.items():
        n = c["patterns"].get(p, 0)
        parts.append(
            f"<tr id='pattern-{p}' data-pattern='{p}' data-count='{n}'><td class=l>({p}) {_e(name)}</td>"
            f"<td>{n}</td><td>{_pct(n, c['images'])}</td><td>{_pct(n, c['rejected'])}</td></tr>"
        )
    parts.append(
        "</table><h3>Rules</h3><table id=rules-table><tr><th class=l>rule</th><th>rejected images</th>"
        "<th>% of images</th><th>patterns</th><th>not applicable</th><th class=l>why not applicable</th></tr>"
    )
    na = {x["rule"]: x for x in ctx.not_applicable}
    for rule in ctx.rules:
        n = c["rules"].get(rule, 0)
        pats = RULE_PATTERNS.get(rule, "")
        x = na.get(rule, {"count": 0, "reasons": []})
        why = "; ".join(f"{text} ({k})" for text, k in x["reasons"])
        parts.append(
            f"<tr data-rule='{_e(rule)}' data-count='{n}' data-not-applicable='{x['count']}'><td class=l>{_e(rule)}"
            f"</td><td>{n}</td><td>{_pct(n, c['images'])}</td><td>{_e(', '.join(pats))}</td><td>{x['count']}</td>"
            f"<td class=l>{_e(why)}</td></tr>"
        )
    parts.append(
        "</table><p>Not applicable: the rule could not judge the image (its metric is missing, or the "
        "alignment is degenerate); it never fires there.</p>"
    )
    for title, rows in ctx.groups:
        parts.append(_group_table(title, rows, ctx.rules))
    return parts


def _distributions(ctx: AuditContext, fig: Figures) -> list[str]:
    parts = [
        "<h2 id=metrics>Metric distributions</h2><p>Dashed lines: rejection thresholds; dotted: "
        "attribution thresholds (exposure, sharpness decide the pattern, never reject).</p><div class=grid>"
    ]
    parts += [f"<img src='{_e(src)}' alt='histogram of {_e(metric)}'>" for metric, src in fig.metrics]
    parts.append(
        "</div><h2 id=sensitivity>Threshold sensitivity</h2><p>Images each rule would reject as its threshold "
        "moves (solid: the rule alone; dashed: with every other rule as it is). The dot marks the active "
        "threshold.</p><div class=grid>"
    )
    parts += [f"<img src='{_e(src)}' alt='sensitivity of {_e(rule)}'>" for rule, src in fig.sensitivity]
    parts.append(
        "</div><table><tr><th class=l>rule</th><th class=l>dataset</th><th class=l>active threshold</th>"
        "<th>rejects alone</th><th class=l>if set at a quantile of the metric</th></tr>"
    )
    for r in ctx.sensitivity_rows:
        parts.append(
            f"<tr><td class=l>{_e(r['rule'])}</td><td class=l>{_e(r['dataset'])}</td><td class=l>"
            f"{_e(r['threshold'])}</td><td>{_e(r['rejects'])}</td><td class=l>{_e(r['detail'])}</td></tr>"
        )
    parts.append("</table>")
    return parts


def _examples(ctx: AuditContext, fig: Figures) -> list[str]:
    c = ctx.counts
    parts = [
        f"<h2 id=examples>Worst examples per pattern (up to {ctx.n_examples})</h2><p>Panels: image; LiDAR "
        "points coloured by depth (near = red, far = blue); aligned dense depth on the same scale (magenta = no "
        f"label, a colour the depth scale never uses); relative error |aligned - LiDAR| / LiDAR at the LiDAR "
        f"pixels (dark = 0, yellow &ge; {100 * ctx.error_cap:.0f}%, magenta = no label under the point). The colour "
        "bar under each panel gives the scale in metres (or %): it runs from the 1st to the 99th percentile of the "
        "example's LiDAR depth, and depth outside it (a triangle at that end) is drawn in the end colour.</p>"
    ]
    for p, name in PATTERN_NAMES.items():
        items = ctx.examples.get(p, [])
        figs = fig.examples.get(p, [])
        parts.append(f"<h3 id='examples-{p}'>({p}) {_e(name)}: {c['patterns'].get(p, 0)} rejected images</h3>")
        if not items:
            parts.append("<p>No image has this pattern.</p>")
        for k, ex in enumerate(items):
            row = ex.scalars
            ef = figs[k] if k < len(figs) else ExampleFigures()
            lg = ef.legend
            fired = ", ".join(row.get("reasons") or []) or "-"
            metrics = " ".join(f"{m}={_fmt(row.get(m))}" for m in METRICS)
            align = " ".join(f"{m}={_fmt(row.get(m))}" for m in ("scale", "shift", "points", "residual", "mask_source"))
            na_lines = not_applicable_rows(row)
            parts.append(
                f"<div class=card><div><b>{_e(row['scene'])}</b> frame {_e(row['frame_index'])} "
                f"<b>{_e(row['camera'])}</b> &middot; <code>{_e(row['image_path'])}</code></div>"
                f"<div>rules fired: <b>{_e(fired)}</b> &middot; patterns: {_e(', '.join(row.get('patterns') or []))}</div>"
                f"<div>metrics: {_e(metrics)}</div><div>alignment: {_e(align)}</div>"
                f"<div>accuracy: in-sample abs_rel={_fmt(row.get('abs_rel'))} delta1={_fmt(row.get('delta1'))}; "
                f"held out abs_rel={_fmt(row.get('abs_rel_holdout'))} delta1={_fmt(row.get('delta1_holdout'))}</div>"
                + "".join(f"<div class=na>{_e(t)}</div>" for t in na_lines)
            )
            note = ef.note or ex.image_note
            if note:
                parts.append(f"<div class=warn>{_e(note)}</div>")
            dr = lg.get("depth_range_m")
            caps = {
                "image": "image",
                "lidar": f"LiDAR ({lg.get('lidar_pixels', 0)} px)" + (f", {dr[0]:.1f}-{dr[1]:.1f} m" if dr else ""),
                "depth": "aligned depth" + (f", {lg.get('depth_pixels', 0)} px" if "depth_pixels" in lg else " (none)"),
                "error": "relative error"
                + (f", median {100 * lg['median_rel_error']:.1f}%" if "median_rel_error" in lg else ""),
            }
            parts.append("<div class=ex>")
            for kind, src in ef.srcs.items():
                parts.append(
                    f"<figure><img src='{_e(src)}' alt='{_e(kind)}'><figcaption>{_e(caps.get(kind, kind))}"
                    "</figcaption></figure>"
                )
            parts.append("</div></div>")
    return parts


def _errors(ctx: AuditContext) -> list[str]:
    c = ctx.counts
    parts = [f"<h2 id=errors>Errors ({c['errors']} samples, {len(ctx.failed_scenes)} scenes)</h2>"]
    if ctx.failed_scenes:
        parts.append("<table><tr><th class=l>failed scene</th><th class=l>message</th></tr>")
        for f in ctx.failed_scenes:
            parts.append(f"<tr><td class=l>{_e(f.get('scene'))}</td><td class=l>{_e(f.get('error'))}</td></tr>")
        parts.append("</table>")
    if ctx.error_rows:
        parts.append(
            "<table><tr><th class=l>scene</th><th>frame</th><th class=l>camera</th><th class=l>image</th>"
            "<th class=l>message</th></tr>"
        )
        for r in ctx.error_rows[:_MAX_ERROR_ROWS]:
            parts.append(
                f"<tr><td class=l>{_e(r['scene'])}</td><td>{_e(r['frame_index'])}</td><td class=l>"
                f"{_e(r['camera'])}</td><td class=l>{_e(r['image_path'])}</td><td class=l>{_e(r['error'])}</td></tr>"
            )
        parts.append("</table>")
        if len(ctx.error_rows) > _MAX_ERROR_ROWS:
            parts.append(f"<p>{len(ctx.error_rows) - _MAX_ERROR_ROWS} more in <code>errors.json</code>.</p>")
    if not ctx.failed_scenes and not ctx.error_rows:
        parts.append("<p>None.</p>")
    return parts


def render_html(ctx: AuditContext, fig: Figures) -> str:
    """The report page: header, warnings, totals and breakdowns, distributions and sensitivity,
    worst examples, alignment diagnostics, errors."""
    parts = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8>",
        f"<title>{_e(ctx.title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(ctx.title)}</h1>",
        f"<p>Build <code>{_e(ctx.out)}</code> &middot; dataset {_e(', '.join(ctx.datasets))} &middot; model "
        f"{_e(ctx.model)} &middot; labels {_e(ctx.config_sha256[:12])} &middot; verdicts "
        f"{_e(ctx.verdict_sha256[:12])} &middot; audited {_e(ctx.when)}</p>",
    ]
    parts += [f"<p class=warn>{_e(w)}</p>" for w in ctx.warnings]
    parts += _totals(ctx)
    parts += _distributions(ctx, fig)
    parts += _examples(ctx, fig)
    parts.append("<h2 id=alignment>Alignment diagnostics</h2><div class=grid>")
    parts += [f"<img src='{_e(s)}' alt='alignment'>" for s in fig.alignment]
    parts.append("</div>")
    parts += _errors(ctx)
    elapsed = time.perf_counter() - ctx.t0
    parts.append(f"<p style='color:#888'>labelgen audit, {elapsed:.1f} s.</p></body></html>")
    return "\n".join(parts)
