"""Click commands ``audit``, ``verify``, ``inspect`` and ``ls`` (registered on ``labelgen.cli.cli``).

Public: :data:`audit`, :data:`verify`, :data:`inspect_cmd`, :data:`ls` (click commands).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from labelgen.cli_errors import LabelgenCommand, LocalFolder
from labelgen.storage import is_uri, location

__all__ = ["audit", "verify", "inspect_cmd", "ls"]


class _Location(click.Path):
    """A folder path, or an object-store URI (s3://bucket/prefix) passed through unchanged."""

    def convert(self, value, param, ctx):
        return value if is_uri(value) else super().convert(value, param, ctx)


@click.command(
    cls=LabelgenCommand,
    epilog="""\b
Examples:
  labelgen audit /labels/nuscenes-mini
  labelgen audit /labels/nuscenes-mini --examples 6 --by scene
  labelgen audit /labels/nuscenes-mini --pictures 500 --accepted-pictures 50
""",
)
@click.argument("out", type=_Location(file_okay=False, exists=True))
@click.option(
    "--examples", type=click.IntRange(0, 100), default=3, show_default=True, help="Worst examples per pattern."
)
@click.option(
    "--by",
    type=click.Choice(["camera", "scene", "dataset"]),
    default="camera",
    show_default=True,
    help="Breakdown shown first and in the summary.",
)
@click.option(
    "--pictures",
    type=click.IntRange(0, None),
    default=100,
    show_default=True,
    help="Rejected rows (most severe first) whose pictures the report draws, besides the worst examples.",
)
@click.option(
    "--accepted-pictures",
    type=click.IntRange(0, None),
    default=20,
    show_default=True,
    help="Accepted rows, spread over the build, whose pictures the report draws.",
)
@click.option("--quiet", is_flag=True, help="No progress bars.")
def audit(out: str, examples: int, by: str, pictures: int, accepted_pictures: int, quiet: bool) -> None:
    """Write a failure-pattern report to OUT/audit/index.html and print a summary (OUT: a build folder)."""
    from labelgen.audit.report import run_audit

    if is_uri(out):
        # The audit reads local files: a build in a bucket is mirrored into the cache first (resumable,
        # by size and ETag) and the report is written there (docs/storage.md).
        from labelgen.storage import mirror

        out = mirror(out, progress=not quiet, kind="outs")
    result = run_audit(
        Path(out),
        examples=examples,
        by=by,
        progress=not quiet,
        pictures_rejected=pictures,
        pictures_accepted=accepted_pictures,
    )
    click.echo(result.summary)


@click.command(
    cls=LabelgenCommand,
    epilog="""\b
Example:
  labelgen verify /labels/nuscenes-mini && echo intact
""",
)
@click.argument("out", type=_Location(file_okay=False, exists=True))
@click.option("--quiet", is_flag=True, help="No progress bar.")
def verify(out: str, quiet: bool) -> None:
    """Check every shard and verdict table of the build folder OUT against its manifest and scene records.

    Re-hashes every file (size, sha256), reads every data page, checks rows, schema, depth blobs,
    geometry, verdict keys against the shard's, stale verdicts, and everything the manifest claims
    (totals, pattern and rule counts, thresholds, label and verdict hashes, schema version,
    duplicate scenes) against the files and records. Exits 1 naming each problem; unknown files in
    OUT/shards or OUT/verdicts (e.g. a foreign Parquet file) are problems too.
    """
    from labelgen.audit.verify import verify_build

    report = verify_build(location(out), progress=not quiet)
    for line in report.lines():
        click.echo(line, err=line.startswith(("PROBLEM", "warning")))
    if not report.ok:
        sys.exit(1)


@click.command(
    "inspect",
    cls=LabelgenCommand,
    epilog="""\b
Examples:
  labelgen inspect /labels/mini                   # list the scenes
  labelgen inspect /labels/mini --scene scene-0061 --frame 3 --camera CAM_FRONT --save /tmp/look
  labelgen inspect /labels/mini --scene scene-0061 --frame 3 --ply /tmp/frame3.ply [--all] [--view]
  labelgen inspect /labels/mini --scene scene-0061 --verdict rejected --save /tmp/look
""",
)
@click.argument("out", type=LocalFolder("inspect"))
@click.option("--scene", default=None, help="Scene id (as in the shard rows; without it the scenes are listed).")
@click.option("--frame", type=int, default=None, help="Frame index (default: the scene's first frame).")
@click.option("--camera", default=None, help="Camera name (default: every camera of the frame).")
@click.option(
    "--verdict",
    type=click.Choice(["accepted", "rejected", "error"]),
    default=None,
    help="Only rows with this current verdict (without --frame: the first frame that has one).",
)
@click.option(
    "--save",
    "save",
    type=click.Path(file_okay=False),
    default=None,
    help="Write the overlay PNGs (image, lidar, depth, error) of each row here, with colour bars "
    "(metres; magenta = no label).",
)
@click.option(
    "--ply",
    type=click.Path(dir_okay=False),
    default=None,
    help="Export the labelled points of the frame's accepted images (all cameras, ego frame of the scene's "
    "first frame) as a binary PLY (float32 x y z, uchar rgb).",
)
@click.option(
    "--all",
    "include_rejected",
    is_flag=True,
    help="--ply/--view: include the frame's rejected images too (default: accepted images only).",
)
@click.option("--view", is_flag=True, help="Open the points in the open3d viewer (needs labelgen[viz] and a display).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def inspect_cmd(
    out: str,
    scene: str,
    frame: int | None,
    camera: str | None,
    verdict: str | None,
    save: str | None,
    ply: str | None,
    include_rejected: bool,
    view: bool,
    quiet: bool,
) -> None:
    """Print a row's metadata and current verdict, write its overlays, export the frame as a point cloud.

    OUT is a build folder; without --scene, its scenes are listed (as `labelgen ls OUT`).
    """
    from labelgen.audit import inspect as ins

    if scene is None:
        given = [
            name
            for name, value in (
                ("--frame", frame),
                ("--camera", camera),
                ("--verdict", verdict),
                ("--save", save),
                ("--ply", ply),
                ("--view", view or None),
                ("--all", include_rejected or None),
            )
            if value is not None
        ]
        if given:
            raise click.UsageError(
                f"{', '.join(given)} {'needs' if len(given) == 1 else 'need'} --scene "
                f"(list the scenes with `labelgen inspect {out}` or `labelgen ls {out}`)"
            )
        _list_scenes(out, hint=f"inspect one with: labelgen inspect {out} --scene SCENE")
        return

    labels = ins.open_scene(out, scene)
    path = labels.shard_file(scene)
    root = labels.shard_meta(scene).get("root")
    if frame is None:
        frame = ins.first_frame(labels, scene, verdict=verdict)
    # Blobs are read only when overlays are written (describing a row needs none).
    columns = None if save else list(ins.META_COLUMNS)
    rows = ins.read_rows(labels, scene, frame=frame, camera=camera, columns=columns, verdict=verdict)
    if not rows:
        what = (f"{verdict} row in " if verdict else "") + f"frame {frame}" + (f" camera {camera!r}" if camera else "")
        cams = sorted({r["camera"] for r in ins.read_rows(labels, scene, frame=frame, columns=["camera"])})
        raise ins.InspectError(
            f"{path}: scene {scene!r} has no {what}; frames: {ins.frames_of(labels, scene)}"
            + (f"; cameras of frame {frame}: {', '.join(cams)}" if cams else "")
        )
    for row in rows:
        click.echo(ins.describe_row(row))
        if save:
            image, why = ins.row_image(row, root)
            if why:
                click.echo(f"  note: {why}", err=True)
            overlays, legend = ins.render_overlays(row, image)
            stem = f"{scene}_{frame:04d}_{row['camera']}".replace("/", "_")
            paths = ins.save_overlays(overlays, save, stem, legend=legend)
            click.echo("  overlays: " + ", ".join(str(p) for p in paths.values()))
    if ply or view:
        pts = ins.frame_points(labels, scene, frame, root, include_rejected=include_rejected, progress=not quiet)
        if ply:
            size = ins.write_ply(ply, pts.xyz, pts.rgb)
            click.echo(ins.ply_summary(ply, pts, size, include_rejected))
        if view:
            ins.view_points(pts.xyz, pts.rgb, title=f"{scene} frame {frame}")


def _list_scenes(out: str, hint: str | None = None) -> None:
    from labelgen.audit.listing import format_scene_table, scene_counts

    scenes = scene_counts(location(out))
    click.echo(format_scene_table(scenes))
    if hint and scenes:
        click.echo(hint)


@click.command(
    cls=LabelgenCommand,
    epilog="""\b
Example:
  labelgen ls /labels/nuscenes-mini
""",
)
@click.argument("out", type=_Location(file_okay=False, exists=True))
def ls(out: str) -> None:
    """List the scenes of OUT: rows, accepted, rejected, errors.

    One line per scene of the build folder OUT and a total line (a failed scene shows its error).
    Read from the scene records (or the manifest): no shard is opened, so it is quick on any build,
    local or in object storage (s3://bucket/prefix).
    """
    _list_scenes(out)
