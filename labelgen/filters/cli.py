"""Click command ``calibrate`` (registered on ``labelgen.cli.cli``).

Public: :data:`calibrate` (click command).

User errors are :class:`labelgen.errors.LabelgenError` subclasses; the ``labelgen`` group prints
them as one line (exit status 2), and so does the command invoked on its own (``LabelgenCommand``).
"""

from __future__ import annotations

from pathlib import Path

import click

from labelgen.cli_errors import LabelgenCommand, LocalFolder

__all__ = ["calibrate"]


@click.command(
    cls=LabelgenCommand,
    epilog="""\b
Examples:
  labelgen calibrate /labels/nuscenes                      # what each rule rejects now
  labelgen calibrate /labels/nuscenes --drop abs_rel=5% --drop scale=2% --out calibrated.toml
  labelgen calibrate /labels/nuscenes --drop all=3%        # every metric
  labelgen build --out /labels/nuscenes --config calibrated.toml --refilter
""",
)
@click.argument("out", type=LocalFolder("calibrate"))
@click.option(
    "--drop",
    "drops",
    multiple=True,
    metavar="METRIC=P%",
    help="Propose the threshold that rejects the worst P percent on METRIC alone (abs_rel, delta1, overlap, "
    "lidar_points, uv_spread, scale, shift; two-sided metrics split P over both tails; all=P% for every "
    "metric not named on its own; METRIC=keep keeps it). Repeatable. Metrics not named keep their "
    "current threshold; without --drop nothing is proposed.",
)
@click.option(
    "--out",
    "--write",
    "write",
    default=None,
    type=click.Path(dir_okay=False),
    help="Config file to write (default: OUT/calibrated.toml); written only when something is proposed.",
)
def calibrate(out: str, drops: tuple[str, ...], write: str | None) -> None:
    """Propose filter thresholds from the metric distribution of the build folder OUT (by percentile).

    \b
    Prints each rule's current threshold and how many images it rejects; with --drop also the
    proposed threshold and what it would reject, and writes a config that `labelgen build
    --config` accepts. A proposal that loosens a packaged default by more than 10 % is warned
    about on stderr and in the written file.
    """
    from labelgen.filters.calibrate import calibrate_build, parse_drop

    result = calibrate_build(Path(out), parse_drop(drops), Path(write) if write else None)
    click.echo(result.table)
    for note in result.notes:
        click.echo(f"note: {note}")
    for warning in result.warnings:
        click.echo(f"warning: {warning}", err=True)
    if result.path is not None:
        click.echo(f"wrote {result.path}; apply with: labelgen build --out {out} --config {result.path} --refilter")
