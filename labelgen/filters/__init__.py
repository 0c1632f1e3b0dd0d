"""Label-quality filter: metrics, threshold rules and failure-pattern attribution.

Public: :func:`judge` (metrics and verdict of one image from its arrays, as the pipeline and the re-judging compute them; for tests and notebooks).

Submodules: :mod:`labelgen.filters.metrics` (metric definitions), :mod:`labelgen.filters.rules`
(the rule table, pattern mapping, evaluation), ``defaults.toml`` (packaged
per-dataset thresholds, read by :mod:`labelgen.thresholds`, which owns the ``[filter]`` schema),
:mod:`labelgen.filters.calibrate` (percentile thresholds from a build, ``labelgen calibrate``;
the command is :mod:`labelgen.filters.cli`). Re-judging a build from its stored metrics
(``labelgen build --refilter``) is :mod:`labelgen.rejudge`. ``docs/filters.md`` describes it all.

The filter is dataset-agnostic: it sees only the metrics and the thresholds of the row's dataset.
"""

from __future__ import annotations

from typing import Any

from labelgen import align
from labelgen.filters.metrics import compute_metrics
from labelgen.filters.rules import thresholds_for, verdict_row

__all__ = ["judge"]


def judge(pending: Any, output: Any, aligned: Any, result: Any, cfg: Any) -> dict[str, Any]:
    """Metric and verdict columns of one labelled image.

    ``pending``: :class:`labelgen.pipeline.PendingImage` (row, image, lidar_depth, camera);
    ``output``: the validated :class:`~labelgen.depth.base.DepthOutput`; ``aligned``: the aligned
    depth (``None`` when the alignment is degenerate); ``result``: the
    :class:`~labelgen.align.AlignResult`; ``cfg``: the build :class:`~labelgen.config.Config`.
    Returns the metric columns plus ``accepted``, ``reasons`` and ``patterns``.
    """

    align_cfg = getattr(cfg, "align", None)
    fit = align.fitter(
        getattr(align_cfg, "method", "roe_robust"),
        getattr(align_cfg, "trunc", None),
        getattr(align_cfg, "min_points", 2),
    )
    metrics = compute_metrics(
        pending.image,
        pending.lidar_depth,
        output.mask,
        aligned,
        model_depth=output.depth,
        alignment=result,
        fit=fit,
        mask_source=getattr(output, "mask_source", "model"),
    )
    thresholds = thresholds_for(getattr(cfg, "filter", None), pending.row.get("dataset"))
    verdict = verdict_row(
        {**metrics, "scale": result.scale, "shift": result.shift, "degenerate": bool(result.degenerate)},
        thresholds,
    )
    return {**metrics, **verdict}
