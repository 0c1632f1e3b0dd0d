"""``labelgen audit OUT``: a self-contained HTML failure-pattern report with matplotlib plots.

Public: :func:`run_audit`, :class:`AuditResult`; re-exported from :mod:`labelgen.audit.data`:
:func:`find_thresholds`, :func:`sensitivity`, :func:`load_rows`, ``PATTERN_NAMES``.

The report (``OUT/audit/index.html``, images beside it under ``OUT/audit/img/``, no network
needed to view it) shows totals; the share rejected per rule and pattern, per camera and per
scene (or dataset); histograms of each metric with the active thresholds; a threshold
sensitivity view; the N worst examples of each pattern (image, LiDAR dots, aligned dense depth,
relative error, with the rules and metrics that fired); alignment diagnostics; and every error.

Three steps: :func:`labelgen.audit.data.build_context` reads the build and aggregates it (an
:class:`~labelgen.audit.data.AuditContext`), :mod:`labelgen.audit.plots` draws it (PNG bytes), and
:func:`labelgen.audit.html.render_html` writes the page. This module runs them and writes the files.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labelgen.audit import plots
from labelgen.audit.data import PATTERN_NAMES, AuditContext, build_context, find_thresholds, load_rows, sensitivity
from labelgen.audit.html import ExampleFigures, Figures, render_html

__all__ = ["run_audit", "AuditResult", "find_thresholds", "sensitivity", "load_rows", "PATTERN_NAMES"]


@dataclass
class AuditResult:
    """Where the report went and what it counted."""

    index: Path
    summary: str
    counts: dict[str, Any]
    elapsed_s: float
    warnings: list[str] = field(default_factory=list)


def _write_figures(ctx: AuditContext, img_dir: Path) -> Figures:
    from labelgen.audit.inspect import InspectError

    img_dir.mkdir(parents=True, exist_ok=True)
    for old in img_dir.glob("*.png"):  # a previous audit's examples must not linger
        old.unlink()

    def put(name: str, data: bytes) -> str:
        (img_dir / f"{name}.png").write_bytes(data)
        return f"img/{name}.png"

    fig = Figures()
    fig.metrics = [(h.metric, put(f"hist_{h.metric}", plots.histogram_png(h))) for h in ctx.histograms]
    fig.sensitivity = [(sp.rule, put(f"sens_{sp.rule}", plots.sensitivity_png(sp))) for sp in ctx.sensitivities]
    fig.alignment = [put(name, data) for name, data in plots.alignment_pngs(ctx).items()]
    for p, items in ctx.examples.items():
        for ex in items:
            try:
                pngs, legend = plots.example_pngs(ex)
                ef = ExampleFigures({k: put(f"ex_{p}_{ex.rank}_{k}", v) for k, v in pngs.items()}, legend)
            except InspectError as exc:
                ef = ExampleFigures(note=str(exc))
            fig.examples.setdefault(p, []).append(ef)
    return fig


def _fingerprint(out: Path) -> str | None:
    from labelgen.manifests.manifest import load_manifest, verdicts_fingerprint

    try:
        return verdicts_fingerprint(load_manifest(out))
    except (FileNotFoundError, ValueError):
        return None


def run_audit(out: Path | str, examples: int = 3, by: str = "camera", progress: bool = True) -> AuditResult:
    """Write ``OUT/audit/index.html`` (+ ``img/``, ``summary.json``, ``errors.json``); returns the result.

    ``by`` (``camera``, ``scene`` or ``dataset``) picks the breakdown shown first and in the text
    summary; per-camera and per-scene tables are always in the report.
    """
    t0 = time.perf_counter()
    out = Path(out)
    ctx = build_context(out, examples=examples, by=by, progress=progress)
    audit_dir = out / "audit"
    fig = _write_figures(ctx, audit_dir / "img")
    index = audit_dir / "index.html"
    index.write_text(render_html(ctx, fig), encoding="utf-8")
    (audit_dir / "summary.json").write_text(
        json.dumps(
            {
                "counts": ctx.counts,
                "thresholds": ctx.thresholds,
                f"by_{by}": ctx.by_rows,
                "warnings": ctx.warnings,
                "not_applicable": ctx.not_applicable,
                # what `stale_audit_note` compares: the verdict tables this report was made from
                "verdicts_fingerprint": _fingerprint(out),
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
        f"{ctx.out}: {n} images: {counts['accepted']} accepted, {counts['rejected']} rejected "
        f"({_pct(counts['rejected'], n)}), {counts['errors']} errors"
        + (f", {n_failed} failed scenes" if n_failed else ""),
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
            lines.append(f"{x['rule']}: {text} ({k} images)")
    worst = [g for g in ctx.by_rows if g["rejected"]][:5]
    if worst:
        lines.append(
            f"most rejected by {by}: " + ", ".join(f"{g['key']} {_pct(g['rejected'], g['images'])}" for g in worst)
        )
    lines += [f"warning: {w}" for w in ctx.warnings]
    lines.append(f"report: {index}")
    return "\n".join(lines)
