"""Audit HTML: renders an :class:`~labelgen.audit.data.AuditContext` and the figures' relative
paths into one self-contained page (inline CSS and script, pictures beside it, no network, no server).

Public: :class:`Figures`, :class:`ExampleFigures`, :func:`render_html`, :func:`picture_captions`.

The page embeds every row as JSON (``<script type=application/json id=audit-data>``) and a small
script renders from it: the table of every row (click a header to sort, numbers numerically,
missing values last; a filter box, a verdict and a pattern selector, "with pictures"; 200 rows at
a time), the row view (``#row=N``: every field and the row's pictures, or how to draw them) and
the scene view (``#scene=NAME``: counts and the scene's rows). ``verdicts_state.js`` beside the page
(rewritten with every manifest) tells the script whether the verdicts changed since the report
was made; then a banner says the report is stale. Everything else is static HTML.
"""

from __future__ import annotations

import html
import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

from labelgen.audit.data import METRICS, PATTERN_NAMES, AuditContext, not_applicable_rows
from labelgen.filters.rules import RULE_PATTERNS, RULES_TABLE
from labelgen.text import plural

__all__ = ["Figures", "ExampleFigures", "render_html", "picture_captions"]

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
    rows: dict[int, ExampleFigures] = field(default_factory=dict)  # table index -> the row's pictures


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#222}
main{padding:8px 24px 24px;max-width:1400px;box-sizing:border-box}
nav.top{position:sticky;top:0;z-index:5;background:#fafafa;border-bottom:1px solid #ddd;padding:6px 24px;font-size:14px}
nav.top a{margin-right:14px}
h1{font-size:1.6em}h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:2em}
table{border-collapse:collapse;margin:8px 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}td.l,th.l{text-align:left}.warn{background:#fff3cd;padding:8px;border:1px solid #e0c060}
.stale{background:#f8d7da;border:2px solid #c0392b;color:#611;padding:10px 24px;font-weight:bold;margin:0}
.grid{display:flex;flex-wrap:wrap;gap:12px}.grid img{max-width:100%}.card{border:1px solid #ddd;padding:8px;margin:8px 0}
.ex{display:grid;grid-template-columns:repeat(4,minmax(0,1fr));gap:6px}.ex figure{margin:0}.ex img{width:100%;height:auto}
.scroll{overflow-x:auto;max-width:100%}figcaption{font-size:12px;color:#555}.big{font-size:1.3em;font-weight:bold}
code{background:#f5f5f5;padding:0 3px;overflow-wrap:anywhere}img{max-width:100%;height:auto}
.controls{display:flex;flex-wrap:wrap;gap:10px;align-items:center;margin:8px 0}.controls input[type=search]{width:380px;max-width:90vw}
#rows-wrap{max-height:75vh;overflow:auto;border:1px solid #ddd}table.rows{margin:0;font-size:12px}
table.rows th{position:sticky;top:0;cursor:pointer;white-space:nowrap;user-select:none}
table.rows th[aria-sort=ascending]::after{content:" \\25B2"}table.rows th[aria-sort=descending]::after{content:" \\25BC"}
table.rows td{white-space:nowrap}.bad{background:#fde2e1}.v-rejected{color:#b52a1f;font-weight:bold}
.v-error{color:#8a5a00;font-weight:bold}.v-accepted{color:#1c6b2a}
.view{position:fixed;top:0;right:0;bottom:0;width:min(1100px,96vw);overflow:auto;background:#fff;z-index:10;
box-shadow:-4px 0 18px rgba(0,0,0,.3);padding:12px 20px;box-sizing:border-box}
.view .ex{grid-template-columns:repeat(2,minmax(0,1fr))}.close{float:right;font-size:16px}
.scroll td.l:first-child{white-space:nowrap}.no-pictures,.note{background:#eef;padding:8px;border:1px solid #99c}table.fields td{white-space:normal;overflow-wrap:anywhere}
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f}%" if b else "-"


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _scene_link(key: Any) -> str:
    return f"<a class=scene-link href='#scene={html.escape(_quote(str(key)), quote=True)}'>{_e(key)}</a>"


def _quote(s: str) -> str:
    from urllib.parse import quote

    return quote(s, safe="")


def _group_table(title: str, rows: list[dict[str, Any]], rules: list[str]) -> str:
    head = "".join(f"<th>{_e(r)}</th>" for r in rules) + "".join(f"<th>({p})</th>" for p in PATTERN_NAMES)
    body = []
    for g in rows[:_MAX_TABLE_ROWS]:
        cells = "".join(f"<td>{_pct(g['rules'][r], g['images'])}</td>" for r in rules)
        cells += "".join(f"<td>{_pct(g['patterns'][p], g['images'])}</td>" for p in PATTERN_NAMES)
        body.append(
            f"<tr><td class=l>{_scene_link(g['key']) if title == 'scene' else _e(g['key'])}</td><td>{g['images']}</td><td>{g['accepted']}</td><td>{g['rejected']}</td>"
            f"<td>{g['errors']}</td><td>{_pct(g['rejected'], g['images'])}</td>{cells}</tr>"
        )
    more = (
        f"<p>{len(rows) - _MAX_TABLE_ROWS} more not shown (sorted by share rejected).</p>"
        if len(rows) > _MAX_TABLE_ROWS
        else ""
    )
    return (
        f"<h3 id='per-{_e(title)}'>Per {_e(title)}</h3><p>Share of images rejected by each rule and pattern"
        + (" (a scene's name opens its view: counts and every row)" if title == "scene" else "")
        + ".</p><div class=scroll><table>"
        f"<tr><th class=l>{_e(title)}</th>"
        f"<th>images</th><th>accepted</th><th>rejected</th><th>errors</th><th>% rejected</th>{head}</tr>"
        + "".join(body)
        + f"</table></div>{more}"
    )


def _totals(ctx: AuditContext) -> list[str]:
    c = ctx.counts
    parts = ["<h2 id=totals>Totals</h2><div class=scroll><table id=totals-table>"]
    for key in ("images", "accepted", "rejected", "errors"):
        parts.append(
            f"<tr data-total='{key}' data-count='{c[key]}'><th class=l>{key}</th><td>{c[key]}</td>"
            f"<td>{_pct(c[key], c['images'])}</td></tr>"
        )
    parts.append(f"<tr><th class=l>scenes</th><td>{ctx.n_scenes}</td><td></td></tr>")
    parts.append(f"<tr><th class=l>failed scenes</th><td>{len(ctx.failed_scenes)}</td><td></td></tr></table></div>")
    parts.append(
        "<h3>Failure patterns</h3><div class=scroll><table id=patterns-table><tr><th class=l>pattern</th>"
        "<th>rejected images</th>"
        "<th>% of images</th><th>% of rejected</th></tr>"
    )
    for p, name in PATTERN_NAMES.items():
        n = c["patterns"].get(p, 0)
        parts.append(
            f"<tr id='pattern-{p}' data-pattern='{p}' data-count='{n}'><td class=l>({p}) {_e(name)}</td>"
            f"<td>{n}</td><td>{_pct(n, c['images'])}</td><td>{_pct(n, c['rejected'])}</td></tr>"
        )
    parts.append(
        "</table></div><h3>Rules</h3><div class=scroll><table id=rules-table><tr><th class=l>rule</th>"
        "<th>rejected images</th>"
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
        "</table></div><p>Not applicable: the rule could not judge the image (its metric is missing, or the "
        "alignment is degenerate); it never fires there.</p>"
    )
    for title, rows in ctx.groups:
        parts.append(_group_table(title, rows, ctx.rules))
    return parts


def _distributions(ctx: AuditContext, fig: Figures) -> list[str]:
    parts = [
        "<h2 id=metrics>Metric distributions</h2><p>Accepted (blue) and rejected (red) images stacked on the "
        "same bins. Dashed lines: rejection thresholds; dotted: attribution thresholds (exposure, sharpness decide "
        "the pattern, never reject).</p><div class=grid>"
    ]
    parts += [f"<img src='{_e(src)}' alt='histogram of {_e(metric)}'>" for metric, src in fig.metrics]
    parts.append(
        "</div><h2 id=sensitivity>Threshold sensitivity</h2><p>Images each rule would reject as its threshold "
        "moves (solid: the rule alone; dashed: with every other rule as it is). The dot marks the active "
        "threshold; a threshold set to &plusmn;inf is disabled (off: it never fires), its plot has no dot and says "
        "so.</p><div class=grid>"
    )
    parts += [f"<img src='{_e(src)}' alt='sensitivity of {_e(rule)}'>" for rule, src in fig.sensitivity]
    parts.append(
        "</div><div class=scroll><table><tr><th class=l>rule</th><th class=l>dataset</th><th class=l>active threshold</th>"
        "<th>rejects alone</th><th class=l>if set at a quantile of the metric</th></tr>"
    )
    for r in ctx.sensitivity_rows:
        parts.append(
            f"<tr><td class=l>{_e(r['rule'])}</td><td class=l>{_e(r['dataset'])}</td><td class=l>"
            f"{_e(r['threshold'])}</td><td>{_e(r['rejects'])}</td><td class=l>{_e(r['detail'])}</td></tr>"
        )
    parts.append("</table></div>")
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
        parts.append(
            f"<h3 id='examples-{p}'>({p}) {_e(name)}: {plural(c['patterns'].get(p, 0), 'rejected image')}</h3>"
        )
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
            caps = picture_captions(lg)
            if ex.index >= 0:
                parts.append(
                    f"<div><a class=row-link href='#row={ex.index}'>open row {ex.index}</a> &middot; scene "
                    f"{_scene_link(row['scene'])}</div>"
                )
            parts.append("<div class=ex>")
            for kind, src in ef.srcs.items():
                parts.append(
                    f"<figure><img loading=lazy src='{_e(src)}' alt='{_e(kind)}'><figcaption>"
                    f"{_e(caps.get(kind, kind))}</figcaption></figure>"
                )
            parts.append("</div></div>")
    return parts


def picture_captions(legend: dict[str, Any]) -> dict[str, str]:
    """The caption of each panel (image, lidar, depth, error) from an overlay legend."""
    dr = legend.get("depth_range_m")
    return {
        "image": "image",
        "lidar": f"LiDAR ({legend.get('lidar_pixels', 0)} px)" + (f", {dr[0]:.1f}-{dr[1]:.1f} m" if dr else ""),
        "depth": "aligned depth (m)"
        + (f", {legend.get('depth_pixels', 0)} px" if "depth_pixels" in legend else " (none)"),
        "error": "relative error"
        + (f", median {100 * legend['median_rel_error']:.1f}%" if "median_rel_error" in legend else ""),
    }


_SHOWN = ["#", "scene", "camera", "frame", "verdict", "rules", "patterns", *METRICS, "scale", "shift", "points",
          "residual", "pictures"]  # fmt: skip
_SCENE_SHOWN = ["#", "camera", "frame", "verdict", "rules", "patterns", "abs_rel", "delta1", "overlap", "pictures"]
_TEXT = ["dataset", "scene", "camera", "frame", "verdict", "rules", "patterns", "mask_source", "image_path", "error"]


def _page_data(ctx: AuditContext, fig: Figures, made_for: str | None) -> str:
    """The JSON the page's script renders from (``</`` escaped so it cannot close the script element)."""
    pictures = {}
    for i, ef in fig.rows.items():
        pictures[str(i)] = {"srcs": ef.srcs, "captions": picture_captions(ef.legend), "note": ef.note}
    pol = ctx.picture_policy
    n_pic = len(fig.rows)
    data = {
        "columns": ctx.table_columns,
        "rows": ctx.table_rows,
        "shown": [c for c in _SHOWN if c in ctx.table_columns or c in ("#", "pictures")],
        "scene_columns": [c for c in _SCENE_SHOWN if c in ctx.table_columns or c in ("#", "pictures")],
        "text_columns": [c for c in _TEXT if c in ctx.table_columns],
        "numeric": [c for c in [*METRICS, "scale", "shift", "points", "residual"] if c in ctx.table_columns],
        "rule_metric": {r.id: r.metric for r in RULES_TABLE},
        "patterns": dict(PATTERN_NAMES),
        "pictures": pictures,
        "no_pictures": (
            f"No pictures for this row: the report draws {plural(n_pic, 'row')} (the worst {ctx.n_examples} per "
            f"pattern, the {plural(pol.get('rejected', 0), 'most severe rejected row')}, "
            f"{plural(pol.get('accepted', 0), 'accepted row')} spread "
            f"over the build). Draw this one with: labelgen inspect {ctx.out} --scene {{scene}} --frame {{frame}} "
            "--camera {camera} --save DIR"
        ),
        "made_for": made_for,
        "totals": {k: ctx.counts[k] for k in ("images", "accepted", "rejected", "errors")},
        "out": str(ctx.out),
        # what the stale banner compares with verdicts_state.js to say what changed
        "verdict_sha256": ctx.verdict_sha256 if ctx.verdict_sha256 != "-" else None,
        "rules": ctx.counts.get("rules") or {},
        "pattern_counts": ctx.counts.get("patterns") or {},
    }
    text = json.dumps(data, separators=(",", ":"), default=str, allow_nan=False)
    return text.replace("</", "<\\/")


def _rows_section(ctx: AuditContext) -> list[str]:
    verdicts = "".join(f"<option value={v}>{v}</option>" for v in ("accepted", "rejected", "error"))
    patterns = "".join(f"<option value='{_e(p)}'>({_e(p)}) {_e(n)}</option>" for p, n in PATTERN_NAMES.items())
    return [
        f"<h2 id=rows>Every row ({len(ctx.table_rows)})</h2><p>Click a header to sort (again: reverse). The filter "
        "keeps rows whose text contains every word; <code>abs_rel&gt;0.2</code>, <code>frame&lt;=3</code>, "
        "<code>camera=cam_front</code> compare a column. A row's number opens its view (every field and its "
        "pictures); a scene's name opens the scene view. Red cells: the metric of a rule that fired.</p>",
        "<div class=controls><input type=search id=row-filter placeholder='filter: words, abs_rel>0.2, ...' "
        "aria-label='filter rows'><select id=verdict-filter aria-label=verdict><option value=''>any verdict"
        f"</option>{verdicts}</select><select id=pattern-filter aria-label=pattern><option value=''>any pattern"
        f"</option>{patterns}</select><label><input type=checkbox id=pictures-only> with pictures</label>"
        "<span id=row-count></span></div>",
        "<div id=rows-wrap><table id=rows-table class=rows><thead></thead><tbody></tbody></table></div>",
        "<p><button id=rows-more hidden>show more</button></p>",
        "<noscript><p class=note>The table of every row, the row and scene views need JavaScript.</p></noscript>",
    ]


def _errors(ctx: AuditContext) -> list[str]:
    c = ctx.counts
    parts = [f"<h2 id=errors>Errors ({plural(c['errors'], 'sample')}, {plural(len(ctx.failed_scenes), 'scene')})</h2>"]
    if ctx.failed_scenes:
        parts.append("<div class=scroll><table><tr><th class=l>failed scene</th><th class=l>message</th></tr>")
        for f in ctx.failed_scenes:
            parts.append(f"<tr><td class=l>{_e(f.get('scene'))}</td><td class=l>{_e(f.get('error'))}</td></tr>")
        parts.append("</table></div>")
    if ctx.error_rows:
        parts.append(
            "<div class=scroll><table><tr><th class=l>scene</th><th>frame</th><th class=l>camera</th><th class=l>image</th>"
            "<th class=l>message</th></tr>"
        )
        for r in ctx.error_rows[:_MAX_ERROR_ROWS]:
            parts.append(
                f"<tr><td class=l>{_e(r['scene'])}</td><td>{_e(r['frame_index'])}</td><td class=l>"
                f"{_e(r['camera'])}</td><td class=l>{_e(r['image_path'])}</td><td class=l>{_e(r['error'])}</td></tr>"
            )
        parts.append("</table></div>")
        if len(ctx.error_rows) > _MAX_ERROR_ROWS:
            parts.append(f"<p>{len(ctx.error_rows) - _MAX_ERROR_ROWS} more in <code>errors.json</code>.</p>")
    if not ctx.failed_scenes and not ctx.error_rows:
        parts.append("<p>None.</p>")
    return parts


_NAV = [
    ("totals", "Totals"),
    ("rows", "Every row"),
    ("per-scene", "Scenes"),
    ("metrics", "Metrics"),
    ("sensitivity", "Sensitivity"),
    ("examples", "Examples"),
    ("alignment", "Alignment"),
    ("errors", "Errors"),
]


def render_html(ctx: AuditContext, fig: Figures, made_for: str | None = None) -> str:
    """The report page: stale banner, header, warnings, totals and breakdowns, the table of every
    row, distributions and sensitivity, worst examples, alignment diagnostics, errors; the row and
    scene views. ``made_for``: the verdicts fingerprint the report was made from (the page compares
    it with ``verdicts_state.js`` when opened)."""
    parts = [
        "<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
        "<meta name=viewport content='width=device-width,initial-scale=1'>",
        f"<title>{_e(ctx.title)}</title><style>{_CSS}</style></head><body>",
        "<p id=stale-banner class=stale role=alert hidden></p>",
        "<nav class=top>" + "".join(f"<a href='#{a}'>{t}</a>" for a, t in _NAV) + "</nav><main>",
        f"<h1>{_e(ctx.title)}</h1>",
        f"<p>Build <code>{_e(ctx.out)}</code> &middot; dataset {_e(', '.join(ctx.datasets))} &middot; model "
        f"{_e(ctx.model)} &middot; labels {_e(ctx.config_sha256[:12])} &middot; verdicts "
        f"{_e(ctx.verdict_sha256[:12])} &middot; audited {_e(ctx.when)}</p>",
    ]
    parts += [f"<p class=warn>{_e(w)}</p>" for w in ctx.warnings]
    parts += _totals(ctx)
    parts += _rows_section(ctx)
    parts += _distributions(ctx, fig)
    parts += _examples(ctx, fig)
    parts.append("<h2 id=alignment>Alignment diagnostics</h2><div class=grid>")
    parts += [f"<img src='{_e(s)}' alt='alignment'>" for s in fig.alignment]
    parts.append("</div>")
    parts += _errors(ctx)
    elapsed = time.perf_counter() - ctx.t0
    parts.append(f"<p style='color:#888'>labelgen audit, {elapsed:.1f} s.</p></main>")
    parts.append("<section id=row-view class=view hidden aria-label='row view'></section>")
    parts.append("<section id=scene-view class=view hidden aria-label='scene view'></section>")
    parts.append("<script src=verdicts_state.js></script>")  # absent or unreadable: the page says so
    parts.append(f"<script type=application/json id=audit-data>{_page_data(ctx, fig, made_for)}</script>")
    parts.append(f"<script>{_SCRIPT}</script></body></html>")
    return "\n".join(parts)


_SCRIPT = r"""
(function () {
  "use strict";
  const D = JSON.parse(document.getElementById("audit-data").textContent);
  const C = D.columns, COL = {};
  C.forEach((c, i) => { COL[c] = i; });
  const NUM = new Set(D.numeric);
  const PAGE = 200;
  const ROWS = D.rows.map((r, i) => ({ i: i, r: r }));
  const fmt = (v) => v === null || v === undefined ? "-" : (Array.isArray(v) ? v.join(", ") : (typeof v === "number" ? String(Number.isInteger(v) ? v : +v.toPrecision(4)) : String(v)));
  function el(tag, attrs, ...kids) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) { if (v !== null && v !== undefined) e.setAttribute(k, v); }
    for (const k of kids) { if (k !== null && k !== undefined) e.append(k instanceof Node ? k : String(k)); }
    return e;
  }
  const sceneHref = (s) => "#scene=" + encodeURIComponent(s);
  const rowHref = (i) => "#row=" + i;
  const val = (row, c) => c === "pictures" ? (D.pictures[row.i] ? 1 : 0) : c === "#" ? row.i : row.r[COL[c]];
  // --- the table of every row ---
  const table = document.getElementById("rows-table");
  const shown = D.shown;
  const state = { key: null, dir: 1, limit: PAGE, list: ROWS };
  function cell(row, c) {
    const v = val(row, c);
    if (c === "#") return el("td", {}, el("a", { href: rowHref(row.i), class: "row-link" }, row.i));
    if (c === "scene") return el("td", { class: "l" }, el("a", { href: sceneHref(v), class: "scene-link" }, v));
    if (c === "verdict") return el("td", { class: "l v-" + v }, v);
    if (c === "pictures") return el("td", {}, v ? el("a", { href: rowHref(row.i) }, "yes") : "-");
    const bad = NUM.has(c) && (row.r[COL.rules] || []).some((r) => D.rule_metric[r] === c);
    return el("td", { class: (NUM.has(c) ? "" : "l") + (bad ? " bad" : "") }, fmt(v));
  }
  function rowTr(row, cols) {
    return el("tr", { "data-index": row.i }, ...cols.map((c) => cell(row, c)));
  }
  function header(cols, tbl, sortable) {
    const tr = el("tr");
    for (const c of cols) {
      const th = el("th", { "data-key": c, "data-type": NUM.has(c) || c === "#" || c === "frame" || c === "pictures" ? "num" : "str",
        class: NUM.has(c) || c === "#" || c === "frame" ? "" : "l", title: sortable ? "click to sort" : null }, c);
      if (sortable) th.addEventListener("click", () => sortBy(c));
      tr.append(th);
    }
    tbl.querySelector("thead").replaceChildren(tr);
  }
  function compare(c, dir) {
    const num = NUM.has(c) || c === "#" || c === "frame" || c === "pictures";
    return (a, b) => {
      let x = val(a, c), y = val(b, c);
      if (Array.isArray(x)) x = x.join(", ");
      if (Array.isArray(y)) y = y.join(", ");
      const nx = x === null || x === undefined || x === "", ny = y === null || y === undefined || y === "";
      if (nx || ny) return nx === ny ? a.i - b.i : (nx ? 1 : -1); // missing values last either way
      const d = num ? Number(x) - Number(y) : String(x).localeCompare(String(y), undefined, { numeric: true });
      return d ? dir * d : a.i - b.i;
    };
  }
  function sortBy(c) {
    state.dir = state.key === c ? -state.dir : 1;
    state.key = c;
    apply();
  }
  const OPS = { "<": (a, b) => a < b, "<=": (a, b) => a <= b, ">": (a, b) => a > b, ">=": (a, b) => a >= b };
  const text = (row) => row.t === undefined ? (row.t = D.text_columns.map((c) => fmt(row.r[COL[c]]).toLowerCase()).join("\u0001")) : row.t;
  function matcher(query) {
    const tests = [];
    for (const tok of query.trim().toLowerCase().split(/\s+/).filter(Boolean)) {
      const m = tok.match(/^([a-z_0-9#]+)(<=|>=|<|>|=)(.*)$/);
      if (m && (m[1] in COL || m[1] === "pictures")) {
        const [, c, op, want] = m;
        if (op === "=") {
          tests.push((row) => { const v = val(row, c); return Array.isArray(v) ? v.some((x) => String(x).toLowerCase() === want) : String(v).toLowerCase() === want; });
        } else {
          const w = Number(want);
          tests.push((row) => { const v = val(row, c); return v !== null && v !== undefined && !isNaN(w) && OPS[op](Number(v), w); });
        }
      } else {
        tests.push((row) => text(row).includes(tok));
      }
    }
    return (row) => tests.every((t) => t(row));
  }
  function apply() {
    const text = document.getElementById("row-filter").value;
    const verdict = document.getElementById("verdict-filter").value;
    const pattern = document.getElementById("pattern-filter").value;
    const pics = document.getElementById("pictures-only").checked;
    const ok = matcher(text);
    let list = ROWS.filter((row) => (!verdict || row.r[COL.verdict] === verdict)
      && (!pattern || (row.r[COL.patterns] || []).includes(pattern)) && (!pics || D.pictures[row.i]) && ok(row));
    if (state.key) list = list.slice().sort(compare(state.key, state.dir));
    state.list = list;
    for (const th of table.querySelectorAll("th")) {
      th.removeAttribute("aria-sort");
      if (th.dataset.key === state.key) th.setAttribute("aria-sort", state.dir > 0 ? "ascending" : "descending");
    }
    render();
  }
  function render() {
    const list = state.list;
    const body = table.querySelector("tbody");
    body.replaceChildren(...list.slice(0, state.limit).map((row) => rowTr(row, shown)));
    const n = Math.min(list.length, state.limit);
    const count = document.getElementById("row-count");
    count.dataset.matching = list.length;
    count.dataset.shown = n;
    count.textContent = `${list.length} of ${ROWS.length} rows match` + (n < list.length ? `; showing the first ${n}` : "");
    const more = document.getElementById("rows-more");
    more.hidden = n >= list.length;
    more.textContent = `show ${Math.min(PAGE, list.length - n)} more`;
  }
  header(shown, table, true);
  for (const id of ["row-filter", "verdict-filter", "pattern-filter", "pictures-only"]) {
    let timer = null;  // typing: re-filter once the keys pause (a large build has many rows)
    const now = () => { state.limit = PAGE; apply(); };
    const later = ROWS.length > 20000 ? () => { clearTimeout(timer); timer = setTimeout(now, 150); } : now;
    for (const ev of ["input", "change"]) document.getElementById(id).addEventListener(ev, id === "row-filter" ? later : now);
  }
  document.getElementById("rows-more").addEventListener("click", () => { state.limit += PAGE; render(); });
  apply();
  // --- row and scene views (opened by #row=N and #scene=NAME) ---
  const rowView = document.getElementById("row-view"), sceneView = document.getElementById("scene-view");
  const close = () => el("a", { href: "#rows", class: "close", title: "close" }, "\u00d7 close");
  function showRow(i) {
    const row = ROWS[i];
    if (!row) return false;
    const r = row.r, p = D.pictures[i];
    const kids = [close(), el("h2", {}, `row ${i}: ${r[COL.scene]} frame ${r[COL.frame]} ${r[COL.camera]}`),
      el("p", {}, el("span", { class: "v-" + r[COL.verdict] }, r[COL.verdict]), " \u00b7 scene ",
        el("a", { href: sceneHref(r[COL.scene]), class: "scene-link" }, r[COL.scene]), " \u00b7 ", el("code", {}, fmt(r[COL.image_path])))];
    if (p) {
      if (p.note) kids.push(el("p", { class: "note" }, p.note));
      kids.push(el("div", { class: "ex pics" }, ...Object.entries(p.srcs).map(([kind, src]) =>
        el("figure", {}, el("img", { src: src, alt: kind, "data-kind": kind }), el("figcaption", {}, p.captions[kind] || kind)))));
    } else {
      kids.push(el("p", { class: "no-pictures" }, D.no_pictures.replace("{scene}", r[COL.scene]).replace("{frame}", r[COL.frame]).replace("{camera}", r[COL.camera])));
    }
    const t = el("table", { class: "fields" });
    C.forEach((c, k) => t.append(el("tr", {}, el("th", { class: "l" }, c), el("td", { class: "l" + ((r[COL.rules] || []).some((x) => D.rule_metric[x] === c) ? " bad" : "") }, fmt(r[k])))));
    kids.push(el("div", { class: "scroll" }, t));
    rowView.replaceChildren(...kids);
    return true;
  }
  function showScene(name) {
    const rows = ROWS.filter((row) => row.r[COL.scene] === name);
    if (!rows.length) return false;
    const n = { accepted: 0, rejected: 0, error: 0 }, pats = {};
    for (const row of rows) {
      n[row.r[COL.verdict]] += 1;
      if (row.r[COL.verdict] === "rejected") for (const q of row.r[COL.patterns] || []) pats[q] = (pats[q] || 0) + 1;
    }
    const pct = (k) => rows.length ? (100 * k / rows.length).toFixed(1) + "%" : "-";
    const counts = el("table", { class: "scene-counts" },
      el("tr", {}, ...["images", "accepted", "rejected", "errors", "% accepted"].map((h) => el("th", {}, h))),
      el("tr", {}, el("td", { "data-count": "images" }, rows.length), el("td", { "data-count": "accepted" }, n.accepted),
        el("td", { "data-count": "rejected" }, n.rejected), el("td", { "data-count": "errors" }, n.error), el("td", {}, pct(n.accepted))));
    const pl = Object.keys(pats).sort().map((q) => `(${q}) ${D.patterns[q] || q}: ${pats[q]}`).join("; ") || "none";
    const cols = D.scene_columns;
    const t = el("table", { id: "scene-rows", class: "rows" }, el("thead"), el("tbody", {}, ...rows.map((row) => rowTr(row, cols))));
    header(cols, t, false);
    sceneView.replaceChildren(close(), el("h2", {}, `scene ${name}`), el("div", { class: "scroll" }, counts),
      el("p", {}, "patterns among the rejected rows: " + pl), el("div", { class: "scroll" }, t));
    return true;
  }
  function route() {
    let h = location.hash.slice(1);
    try { h = decodeURIComponent(h); } catch (e) { /* a malformed address: use it as it is */ }
    let which = null;
    if (h.startsWith("row=") && showRow(Number(h.slice(4)))) which = rowView;
    else if (h.startsWith("scene=") && showScene(h.slice(6))) which = sceneView;
    rowView.hidden = which !== rowView;
    sceneView.hidden = which !== sceneView;
    if (which) which.scrollTop = 0;
  }
  window.addEventListener("hashchange", route);
  document.addEventListener("keydown", (e) => { if (e.key === "Escape" && (!rowView.hidden || !sceneView.hidden)) location.hash = "#rows"; });
  route();
  // --- stale banner: OUT/audit/verdicts_state.js is rewritten with every manifest ---
  function countsText(t) { return `${t.accepted} accepted, ${t.rejected} rejected, ${t.errors} errors`; }
  function changes(was, now) {  // "rule: 3 -> 5" for every id whose count differs
    const ids = [...new Set([...Object.keys(was || {}), ...Object.keys(now || {})])].sort();
    return ids.filter((k) => ((was || {})[k] || 0) !== ((now || {})[k] || 0))
      .map((k) => `${k}: ${(was || {})[k] || 0} \u2192 ${(now || {})[k] || 0}`);
  }
  function staleText(st) {
    const t = st.totals || {}, m = D.totals;
    const same = ["accepted", "rejected", "errors"].every((k) => t[k] === m[k]);
    let what;
    if (!same) {
      what = `now ${countsText(t)}; this report shows ${countsText(m)}`;
    } else {
      const parts = [];
      if (st.rules) {
        const r = changes(D.rules, st.rules), p = changes(D.pattern_counts, st.patterns);
        if (r.length) parts.push(`the rules that fired changed (${r.join(", ")})`);
        if (p.length) parts.push(`the patterns changed (${p.join(", ")})`);
      }
      what = `the same counts (${countsText(m)})` + (parts.length ? ", but " + parts.join("; ") : "");
    }
    const h = st.verdict_sha256;
    const newThr = h && D.verdict_sha256 && h !== D.verdict_sha256;
    const thr = newThr
      ? ` The thresholds changed (verdict hash ${D.verdict_sha256.slice(0, 12)} \u2192 ${h.slice(0, 12)}).` : "";
    if (same && !newThr && what.indexOf(", but ") < 0) what += ", but the verdict files were rewritten";
    return `This report is stale: the build was re-judged after it was made: ${what}.${thr} ` +
      `Re-run: labelgen audit ${D.out}`;
  }
  const banner = document.getElementById("stale-banner");
  const st = window.labelgenVerdicts;
  if (D.made_for) {
    if (!st) {
      banner.dataset.state = "unknown";
      banner.textContent = "Cannot tell whether this report is current: verdicts_state.js (written with the manifest) is missing.";
      banner.hidden = false;
    } else if (st.verdicts_fingerprint !== D.made_for) {
      banner.dataset.state = "stale";
      banner.textContent = staleText(st);
      banner.hidden = false;
    } else {
      banner.dataset.state = "current";
    }
  }
})();
"""
