"""``labelgen audit OUT``: a self-contained HTML failure-pattern report with matplotlib plots.

Public: :func:`run_audit`, :class:`AuditResult`; re-exported from :mod:`labelgen.audit.data`:
:func:`find_thresholds`, :func:`sensitivity`, :func:`load_rows`, ``PATTERN_NAMES``.

The report (``OUT/audit/index.html``, pictures beside it under ``OUT/audit/img/``, no network
or server needed to view it) shows totals; the share rejected per rule and pattern, per camera
and per scene (or dataset); a sortable, filterable table of every row, each linking to its view
(every field, its pictures) and to its scene's view; histograms of each metric, accepted and
rejected stacked, with the active thresholds; a threshold sensitivity view; the N worst examples
of each pattern (image, LiDAR dots, aligned dense depth, relative error, colour bars in metres);
alignment diagnostics; and every error. A banner says when the verdicts changed after the report
was made (``OUT/audit/verdicts_state.js``, rewritten with every manifest, see
:func:`labelgen.manifests.manifest.write_verdicts_state`).

Pictures (WebP, :data:`labelgen.audit.plots.PICTURE_EXT`) are drawn for the worst examples, the
``pictures_rejected`` most severe rejected rows and ``pictures_accepted`` accepted rows spread over
the build; other rows' views say how to draw theirs with ``labelgen inspect``.

Three steps: :func:`labelgen.audit.data.build_context` reads the build and aggregates it (an
:class:`~labelgen.audit.data.AuditContext`), :mod:`labelgen.audit.plots` draws it (PNG bytes), and
:func:`labelgen.audit.html.render_html` writes the page. This module runs them and writes the files.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labelgen.audit import plots
from labelgen.audit.data import (
    PATTERN_NAMES,
    PICTURES_ACCEPTED,
    PICTURES_REJECTED,
    AuditContext,
    Example,
    build_context,
    find_thresholds,
    iter_pictures,
    load_rows,
    sensitivity,
)
from labelgen.audit.html import ExampleFigures, Figures, render_html
from labelgen.text import plural

__all__ = ["run_audit", "AuditResult", "find_thresholds", "sensitivity", "load_rows", "PATTERN_NAMES"]


@dataclass
class AuditResult:
    """Where the report went and what it counted."""

    index: Path
    summary: str
    counts: dict[str, Any]
    elapsed_s: float
    warnings: list[str] = field(default_factory=list)


_OLD_PICTURES = (".png", ".webp", ".jpg")


def _write_figures(ctx: AuditContext, img_dir: Path, progress: bool = False) -> Figures:
    from tqdm import tqdm

    from labelgen.audit.inspect import InspectError

    img_dir.mkdir(parents=True, exist_ok=True)
    for old in img_dir.iterdir():  # a previous audit's pictures must not linger
        if old.suffix in _OLD_PICTURES and old.is_file():
            old.unlink()

    def put(name: str, data: bytes, ext: str = ".png") -> str:
        (img_dir / f"{name}{ext}").write_bytes(data)
        return f"img/{name}{ext}"

    def draw(ex: Example) -> ExampleFigures:
        try:
            pics, legend = plots.example_pictures(ex)
        except InspectError as exc:
            return ExampleFigures(note=str(exc))
        srcs = {k: put(f"row{ex.index}_{k}", v, plots.PICTURE_EXT) for k, v in pics.items()}
        return ExampleFigures(srcs, legend, note=ex.image_note)

    fig = Figures()
    fig.metrics = [(h.metric, put(f"hist_{h.metric}", plots.histogram_png(h))) for h in ctx.histograms]
    fig.sensitivity = [(sp.rule, put(f"sens_{sp.rule}", plots.sensitivity_png(sp))) for sp in ctx.sensitivities]
    fig.alignment = [put(name, data) for name, data in plots.alignment_pngs(ctx).items()]
    for p, items in ctx.examples.items():
        for ex in items:
            if ex.index not in fig.rows:
                fig.rows[ex.index] = draw(ex)
            fig.examples.setdefault(p, []).append(fig.rows[ex.index])
    todo = [ref for ref in ctx.pictures if ref.index not in fig.rows]
    drawn: Iterable[Example] = tqdm(
        iter_pictures(ctx, todo), total=len(todo), desc="audit: pictures", unit="row", disable=not progress
    )
    for ex in drawn:
        fig.rows[ex.index] = draw(ex)
    return fig


def _verdicts_state(out: Path) -> str | None:
    """Write ``OUT/audit/verdicts_state.js`` for the current manifest; its verdicts fingerprint
    (None without a readable manifest: the page then shows no banner)."""
    from labelgen.errors import LabelgenError
    from labelgen.manifests.manifest import load_manifest, verdicts_fingerprint, write_verdicts_state

    try:
        manifest = load_manifest(out)
    except (FileNotFoundError, ValueError, LabelgenError):
        return None
    write_verdicts_state(out, manifest)
    return verdicts_fingerprint(manifest)


def run_audit(
    out: Path | str,
    examples: int = 3,
    by: str = "camera",
    progress: bool = True,
    pictures_rejected: int = PICTURES_REJECTED,
    pictures_accepted: int = PICTURES_ACCEPTED,
) -> AuditResult:
    """Write ``OUT/audit/index.html`` (+ ``img/``, ``summary.json``, ``errors.json``,
    ``verdicts_state.js``); returns the result.

    ``by`` (``camera``, ``scene`` or ``dataset``) picks the breakdown shown first and in the text
    summary; per-camera and per-scene tables are always in the report. ``examples``: worst examples
    per pattern; ``pictures_rejected`` / ``pictures_accepted``: how many more rejected (most severe
    first) and accepted (spread over the build) rows get pictures.
    """
    t0 = time.perf_counter()
    out = Path(out)
    ctx = build_context(
        out,
        examples=examples,
        by=by,
        progress=progress,
        pictures_rejected=pictures_rejected,
        pictures_accepted=pictures_accepted,
    )
    audit_dir = out / "audit"
    fig = _write_figures(ctx, audit_dir / "img", progress=progress)
    made_for = _verdicts_state(out)
    index = audit_dir / "index.html"
    index.write_text(render_html(ctx, fig, made_for=made_for), encoding="utf-8")
    (audit_dir / "summary.json").write_text(
        json.dumps(
            {
                "counts": ctx.counts,
                "thresholds": ctx.thresholds,
                f"by_{by}": ctx.by_rows,
                "warnings": ctx.warnings,
                "not_applicable": ctx.not_applicable,
                # what `stale_audit_note` compares: the verdict tables this report was made from
                "verdicts_fingerprint": made_for,
                "pictures": {"rows": len(fig.rows), **ctx.picture_policy},
            },
            indent=1,
            default=str,
        )
        + "\n"
    )
    (audit_dir / "errors.json").write_text(
        json.dumps({"failed_scenes": ctx.failed_scenes, "rows": ctx.error_rows}, indent=1) + "\n"
    )
    summary = _summary_text(ctx, index)
    return AuditResult(
        index=index, summary=summary, counts=ctx.counts, elapsed_s=time.perf_counter() - t0, warnings=ctx.warnings
    )


def _pct(a: int, b: int) -> str:
    return f"{100.0 * a / b:.1f}%" if b else "-"


def _summary_text(ctx: AuditContext, index: Path) -> str:
    counts, by = ctx.counts, ctx.by
    n = counts["images"]
    n_failed = len(ctx.failed_scenes)
    lines = [
        f"{ctx.out}: {plural(n, 'image')}: {counts['accepted']} accepted, {counts['rejected']} rejected "
        f"({_pct(counts['rejected'], n)}), {plural(counts['errors'], 'error')}"
        + (f", {plural(n_failed, 'failed scene')}" if n_failed else ""),
    ]
    if counts["patterns"]:
        lines.append(
            "patterns: " + ", ".join(f"({p}) {PATTERN_NAMES.get(p, p)} {k}" for p, k in counts["patterns"].items())
        )
    if counts["rules"]:
        top = sorted(counts["rules"].items(), key=lambda kv: -kv[1])
        lines.append("rules: " + ", ".join(f"{r} {k}" for r, k in top))
    for x in ctx.not_applicable:
        for text, k in x["reasons"]:
            lines.append(f"{x['rule']}: {text} ({plural(k, 'image')})")
    worst = [g for g in ctx.by_rows if g["rejected"]][:5]
    if worst:
        lines.append(
            f"most rejected by {by}: " + ", ".join(f"{g['key']} {_pct(g['rejected'], g['images'])}" for g in worst)
        )
    lines += [f"warning: {w}" for w in ctx.warnings]
    lines.append(f"report: {index}")
    return "\n".join(lines)
