"""The ``labelgen`` command line.

Commands: ``build``, ``manifest``, ``clean``, ``upgrade``, ``demo``, ``datasets`` (and ``audit``,
``verify``, ``inspect``, ``ls`` from :mod:`labelgen.audit.cli`, ``calibrate`` from
:mod:`labelgen.filters.cli`).

Errors: a :class:`labelgen.errors.LabelgenError` or an ``OSError`` raised by any command is printed
as ``labelgen: error: <message>`` with exit status 2 (:mod:`labelgen.cli_errors`); anything else is
a bug and stays a traceback. So commands do not catch errors themselves.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from labelgen import __version__
from labelgen.cli_errors import LabelgenGroup
from labelgen.manifests.codec import CODECS
from labelgen.storage import is_uri, join, location
from labelgen.text import plural

EPILOG_BUILD = """\b
Examples:
  labelgen build --dataset nuscenes --root /data/nuscenes --dataset-version v1.0-mini \\
      --model /models/depth.onnx --out /labels/nuscenes-mini --workers 2
  labelgen build --dataset kitti --root /data/kitti_raw --model torchscript:/models/depth.pt --out out/kitti
  labelgen build --dataset nuscenes --out /labels/nuscenes-mini --config calibrated.toml --refilter
"""


@click.group(cls=LabelgenGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="labelgen")
def cli() -> None:
    """Dense, metric depth labels for driving datasets.

    Projects LiDAR into every camera, runs a monocular depth model, aligns it to the LiDAR with
    exact robust scale/shift (ROE), filters failure patterns (a)-(e) and writes Parquet shards
    plus a manifest. Start with `labelgen demo`.
    """


class _Workers(click.ParamType):
    name = "N|auto"

    def convert(self, value, param, ctx):
        if isinstance(value, str) and value.strip().lower() == "auto":
            return _cpu_cores()
        try:
            n = int(str(value).strip())
        except ValueError:
            self.fail(f"{value!r} is not a number of workers: give a whole number >= 1, or auto", param, ctx)
        if n < 1:
            self.fail(
                f"{value!r} is not a number of workers >= 1: at least one worker process is needed "
                f"(or auto: one per CPU core, {_cpu_cores()} here)",
                param,
                ctx,
            )
        return n


def _cpu_cores() -> int:
    import os

    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS / Windows
        return max(1, os.cpu_count() or 1)


DEVICES = ("auto", "cpu", "cuda", "cuda:N")


class _Device(click.ParamType):
    """What the depth backends accept: auto, cpu, cuda or cuda:N (N: the GPU index)."""

    name = "auto|cpu|cuda[:N]"

    def convert(self, value, param, ctx):
        device = str(value).strip().lower()
        if device in ("auto", "cpu", "cuda"):
            return device
        kind, _, index = device.partition(":")
        if kind == "cuda" and index.isdigit():
            return f"cuda:{int(index)}"
        self.fail(f"{value!r} is not a device; choose one of {', '.join(DEVICES)} (e.g. cuda:1)", param, ctx)


class _Part(click.ParamType):
    name = "I/N"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            i, n = (int(x) for x in str(value).split("/"))
        except ValueError:
            self.fail(f"{value!r} is not I/N (e.g. 2/4: the second of four parts)", param, ctx)
        if not 1 <= i <= n:
            self.fail(f"{value!r}: I must be between 1 and N", param, ctx)
        return (i, n)


class _Location(click.Path):
    """A folder path, or an object-store URI (s3://bucket/prefix) passed through unchanged."""

    def convert(self, value, param, ctx):
        return value if is_uri(value) else super().convert(value, param, ctx)


WORKERS = _Workers()
PART = _Part()
DEVICE = _Device()


def _parse_options(pairs: tuple[str, ...]) -> dict:
    import json

    opts = {}
    for pair in pairs:
        if "=" not in pair:
            raise click.BadParameter(f"{pair!r}: expected KEY=VALUE (e.g. stride=5)", param_hint="--option")
        key, value = pair.split("=", 1)
        try:
            opts[key] = json.loads(value)
        except ValueError:
            opts[key] = value
    return opts


def _deprecated_version(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value is not None:
        click.echo(
            "labelgen: warning: `build --version` is deprecated (it names the dataset's version, not labelgen's); "
            "use --dataset-version",
            err=True,
        )
    return value


@cli.command(epilog=EPILOG_BUILD)
@click.option("--dataset", default=None, help="Dataset adapter (see `labelgen datasets`; not needed with --refilter).")
@click.option(
    "--root", type=_Location(file_okay=False), help="Dataset root folder or s3:// URI (not needed with --refilter)."
)
@click.option(
    "--dataset-version",
    "version",
    default=None,
    metavar="NAME",
    help="The dataset's version / table folder (nuScenes: v1.0-mini, v1.0-trainval). Formerly --version.",
)
@click.option(
    "--version",
    "old_version",
    default=None,
    hidden=True,
    callback=_deprecated_version,
    help="Deprecated spelling of --dataset-version (kept so old command lines still work).",
)
@click.option(
    "--split",
    default=None,
    help="Dataset split (default: all scenes). nuScenes: all, train, val, test, mini_train, mini_val (the official "
    "scene lists); DDAD: train, val, ...; Waymo, OpenScene: a split folder; `labelgen datasets` lists each adapter's.",
)
@click.option(
    "--model", help="Depth model: PATH.onnx, onnx:PATH, torchscript:PATH, moge:PATH, python:MOD:FACTORY or sim."
)
@click.option(
    "--model-spec",
    default=None,
    type=click.Path(dir_okay=False),
    help="Model spec TOML (default: next to the weights).",
)
@click.option(
    "--device",
    type=DEVICE,
    default="auto",
    show_default=True,
    help="Where the depth model runs: auto (a CUDA GPU when the backend has one, else the CPU), cpu, cuda, "
    "or cuda:N (GPU number N).",
)
@click.option(
    "--out", required=True, type=_Location(file_okay=False), help="Output folder or s3:// URI (shards/, manifest.json)."
)
@click.option(
    "--config", "config_path", default=None, type=click.Path(dir_okay=False), help="Config TOML overriding defaults."
)
@click.option("--scenes", multiple=True, help="Only these scene ids (repeatable).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="At most N scenes (N >= 1).")
@click.option(
    "--workers",
    type=WORKERS,
    default="1",
    show_default=True,
    help="Scenes processed in parallel (processes): a number >= 1, or auto (one per CPU core).",
)
@click.option(
    "--part",
    type=PART,
    default=None,
    help="I/N: build only the I-th of N disjoint parts of the scene list (1-based), for splitting one build "
    "over N jobs writing into the same --out (see docs/scaling.md).",
)
@click.option(
    "--overwrite", is_flag=True, help="Rebuild every selected scene (default: resume, skipping finished scenes)."
)
@click.option("--embed-images", is_flag=True, help="Store the encoded images in the shards (`image` column).")
@click.option("--option", "options", multiple=True, help="Adapter option KEY=VALUE (e.g. stride=5).")
@click.option(
    "--executor",
    type=click.Choice(["local", "ray"]),
    default="local",
    show_default=True,
    help="Where scenes run: local (worker processes on this machine, see --workers) or ray (tasks on a Ray "
    "cluster; needs labelgen[ray], see --address).",
)
@click.option("--address", default=None, help="Ray cluster address (with --executor ray).")
@click.option(
    "--refilter", is_flag=True, help="Re-apply filter thresholds to existing shards without running the model."
)
@click.option("--quiet", is_flag=True, help="No progress bars (stderr).")
def build(
    dataset,
    root,
    version,
    old_version,
    split,
    model,
    model_spec,
    device,
    out,
    config_path,
    scenes,
    limit,
    workers,
    overwrite,
    embed_images,
    options,
    executor,
    address,
    refilter,
    quiet,
    part,
) -> None:
    """Build depth labels for a dataset into OUT (resumable)."""
    from labelgen.config import load_config

    if old_version is not None:
        if version is not None and version != old_version:
            raise click.UsageError(
                f"--dataset-version {version!r} and its old spelling --version {old_version!r} disagree; "
                "give --dataset-version only"
            )
        version = old_version

    cfg = load_config(config_path)
    if embed_images:
        cfg.output.embed_images = True
    if refilter:
        from labelgen.rejudge import refilter_build

        click.echo(refilter_build(location(out), cfg, show_progress=not quiet))
        return
    missing = [name for name, value in (("--dataset", dataset), ("--root", root), ("--model", model)) if not value]
    if missing:
        raise click.UsageError(f"missing option(s) {', '.join(missing)} (needed unless --refilter)")
    from labelgen.build import BuildRequest

    req = BuildRequest(
        dataset=dataset,
        root=root,
        out=out,
        model=model,
        config=cfg,
        version=version,
        split=split,
        model_spec=model_spec,
        device=device,
        scenes=list(scenes) or None,
        limit=limit,
        workers=workers,
        part=part,
        overwrite=overwrite,
        adapter_options=_parse_options(options),
    )
    summary = _run(req, executor, address, quiet)
    _report(summary)


def _run(req, executor: str, address: str | None, quiet: bool):
    from labelgen.build import run_build

    # Problems that stop the whole build before any scene (bad root, model, config) are
    # LabelgenErrors, printed as one line by the group; a failing scene is reported in the summary.
    return run_build(
        req,
        executor=executor,
        show_progress=not quiet,
        executor_options={"address": address} if executor == "ray" else None,
    )


def _report(summary) -> None:
    for r in summary.failed_scenes:
        click.echo(f"scene {r.scene} failed: {r.message}", err=True)
    for warning in summary.manifest.get("warnings", []):
        click.echo(f"warning: {warning}", err=True)
    for note in getattr(summary, "notes", []):
        click.echo(f"labelgen: {note}")
    click.echo(f"labelgen: {summary.line()}")
    click.echo(f"manifest: {join(location(summary.out), 'manifest.json')}")
    if not summary.ok:
        click.echo(
            "labelgen: some samples or scenes failed; their rows carry the error "
            "(see `labelgen audit`), fix the inputs and re-run to resume",
            err=True,
        )
        sys.exit(1)


@cli.command()
@click.argument("out", type=_Location(file_okay=False, exists=True))
def manifest(out) -> None:
    """Write OUT/manifest.json from every scene record (e.g. after N partitioned jobs).

    \b
    Every job writes the manifest when it ends; this rewrites it explicitly from all parts.
    Example: labelgen manifest /labels/nuscenes
    """
    from labelgen.manifests.manifest import build_manifest, write_manifest

    m = build_manifest(location(out))
    path = write_manifest(location(out), m)
    t = m["totals"]
    click.echo(
        f"labelgen: {plural(t['scenes'], 'scene')}, {plural(t['images'], 'image')}: {t['accepted']} accepted, "
        f"{t['rejected']} rejected, {plural(t['errors'], 'error')}, {plural(t['failed_scenes'], 'failed scene')}; "
        f"manifest: {path}"
    )
    if t["failed_scenes"] or t["errors"]:
        sys.exit(1)


@cli.command()
@click.argument("out", type=click.Path(file_okay=False, exists=True))
def clean(out) -> None:
    """Remove every temporary file and scene claim left in OUT by killed jobs.

    Builds remove their own temporaries and those of dead processes of the same host; files of
    writers on other hosts are removed only when older than a day. Run this when no job is
    writing into OUT. Example: labelgen clean /labels/nuscenes
    """
    from labelgen.manifests.shards import clean_stale_temporaries

    out = Path(out)
    n = sum(clean_stale_temporaries(out / sub, all_writers=True) for sub in ("shards", "verdicts", "records", "."))
    claims = list((out / "claims").glob("*.json")) if (out / "claims").is_dir() else []
    for path in claims:
        path.unlink(missing_ok=True)
    click.echo(f"labelgen: removed {n} temporary files and {len(claims)} scene claims from {out}")


@cli.command()
@click.argument("out", type=click.Path(file_okay=False, exists=True))
@click.option(
    "--depth-codec",
    type=click.Choice(CODECS),
    default=None,
    help="Also re-encode the dense depth labels in this codec (output.depth_codec; no model run).",
)
def upgrade(out, depth_codec) -> None:
    """Convert the build folder OUT written by an older labelgen to the current schema (no model run),
    and with --depth-codec transcode its dense depth labels.

    \b
    Example: labelgen upgrade /labels/nuscenes-mini
             labelgen upgrade /labels/nuscenes-mini --depth-codec jpegls
    """
    from labelgen.upgrade import upgrade_build

    click.echo(upgrade_build(Path(out), depth_codec=depth_codec))


@cli.command()
@click.option(
    "--out",
    default="labelgen-demo",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Folder for OUT/world and OUT/labels; an existing demo with the same world parameters is resumed.",
)
@click.option(
    "--scenes", "n_scenes", type=click.IntRange(min=1), default=2, show_default=True, help="Synthetic scenes."
)
@click.option("--samples", type=click.IntRange(min=1), default=4, show_default=True, help="2 Hz samples per scene.")
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Random seed of the world (same seed, same bytes)."
)
@click.option(
    "--workers",
    type=WORKERS,
    default="1",
    show_default=True,
    help="Scenes labelled in parallel (processes): a number >= 1, or auto (one per CPU core).",
)
@click.option("--no-inject", is_flag=True, help="No injected failure patterns (a clean world).")
@click.option(
    "--overwrite",
    is_flag=True,
    help="Regenerate OUT/world and rebuild every scene of OUT/labels (default: an identical world is reused and "
    "the build resumed; a world of other parameters is refused). Files labelgen did not write are never touched.",
)
@click.option("--quiet", is_flag=True, help="No progress bars (stderr) and no world line.")
def demo(out, n_scenes, samples, seed, workers, no_inject, overwrite, quiet) -> None:
    """Generate a small synthetic world (known truth) and build its labels with the sim model.

    \b
    Writes OUT/world (a nuScenes-layout dataset + truth) and OUT/labels (shards, manifest).
    Run again on the same OUT with the same world options, it reuses the world and resumes the
    build (finished scenes are skipped); other options need --overwrite. It never deletes files
    it did not write.
    Example: labelgen demo --out /tmp/demo && labelgen audit /tmp/demo/labels
    """
    import time

    from labelgen.build import BuildRequest
    from labelgen.config import load_config
    from labelgen.synthetic import generate_world

    t0 = time.perf_counter()
    out = Path(out)
    world_args = {"scenes": n_scenes, "samples": samples, "seed": seed, "inject": not no_inject}
    reuse = _demo_world_reusable(out, world_args, overwrite)
    if reuse:
        world = out / "world"
        if not quiet:
            click.echo(
                f"world: {world} (reused: same parameters; {plural(n_scenes, 'scene')} x {plural(samples, 'sample')})"
            )
    else:
        world = Path(generate_world(out, **world_args, progress=not quiet).root)
        if not quiet:
            click.echo(
                f"world: {world} ({plural(n_scenes, 'scene')} x {plural(samples, 'sample')}, {time.perf_counter() - t0:.1f} s)"
            )
    req = BuildRequest(
        dataset="nuscenes",
        root=str(world),
        out=str(out / "labels"),
        model="sim",
        config=load_config(None),
        version="v1.0-mini",
        workers=workers,
        overwrite=overwrite,
    )
    summary = _run(req, "local", None, quiet)
    click.echo(f"shards: {out / 'labels' / 'shards'}")
    _report(summary)


# What `labelgen demo` writes into OUT (world.partial: a world being generated, or left by a killed run).
_DEMO_ENTRIES = ("world", "labels", "world.partial")
# Entries of which one marks a folder as a labelgen build.
_BUILD_MARKS = ("records", "manifest.json", "shards", "config.toml")


def _demo_world_reusable(out: Path, world_args: dict, overwrite: bool) -> bool:
    """Whether OUT/world is the world ``world_args`` asks for (then it is reused, and the build
    resumes). Raises :class:`BuildFolderError` when OUT holds anything labelgen did not write, or
    (without ``overwrite``) a world of other parameters."""
    from labelgen.errors import BuildFolderError
    from labelgen.synthetic.generate import existing_world_parameters, world_parameters

    if not out.is_dir():
        return False
    foreign = sorted(p.name for p in out.iterdir() if p.name not in _DEMO_ENTRIES)
    if foreign:
        raise BuildFolderError(
            f"{out}: not a labelgen demo folder (it holds {_names(foreign)}); labelgen demo writes only "
            "OUT/world and OUT/labels and never deletes what it did not write: choose a new or empty --out"
        )
    labels = out / "labels"
    if labels.is_dir() and any(labels.iterdir()) and not any((labels / m).exists() for m in _BUILD_MARKS):
        raise BuildFolderError(
            f"{labels}: not a labelgen build folder (it holds {_names(sorted(p.name for p in labels.iterdir()))}); "
            "choose a new or empty --out"
        )
    world = out / "world"
    if not world.exists():
        return False
    existing = existing_world_parameters(out)
    if existing is None:
        raise BuildFolderError(
            f"{world}: not a world written by labelgen's generator (no readable truth/world.json); "
            "choose a new or empty --out"
        )
    wanted = world_parameters(**world_args)
    if existing == wanted:
        return not overwrite
    if overwrite:
        return False
    old = {"seed": existing.get("seed"), **(existing.get("parameters") or {})}
    new = {"seed": wanted["seed"], **wanted["parameters"]}
    diff = [d for k, v in new.items() if old.get(k) != v and (d := _world_difference(k, old.get(k), v))]
    raise BuildFolderError(
        f"{world}: holds a synthetic world of other parameters ({'; '.join(diff)}); run with --overwrite to "
        "regenerate it and rebuild OUT/labels, or choose another --out"
    )


# How the demo's options set the recorded world parameters (the rest are the generator's fixed values).
_DEMO_FLAGS = {"scenes": "--scenes", "samples": "--samples", "seed": "--seed"}


def _world_difference(key: str, old: object, new: object) -> str:
    """One recorded world parameter that differs, in the demo's own option names where it has one
    ("" for ``ego_body``, which follows ``--no-inject``)."""
    if key in _DEMO_FLAGS:
        return f"it was made with {_DEMO_FLAGS[key]} {old}, not {new}"
    if key == "inject":
        return "it was made with --no-inject" if not old else "it was made without --no-inject"
    if key == "ego_body":
        return ""
    return f"generator {key} {old!r}, not {new!r} (another labelgen version)"


def _names(names: list[str], at_most: int = 5) -> str:
    shown = ", ".join(names[:at_most])
    return shown + (f" and {len(names) - at_most} more" if len(names) > at_most else "")


@cli.command()
def datasets() -> None:
    """List the dataset adapters and what each needs."""
    import json

    from labelgen.adapters import dataset_names, describe_options, get_adapter

    for name in dataset_names():
        try:
            cls = get_adapter(name)
        except ImportError as exc:
            click.echo(f"{name:10s} (unavailable: {exc})")
            continue
        click.echo(f"{name:10s} {cls.description}")
        if cls.needs:
            click.echo(f"{'':10s} needs: {cls.needs}")
        for opt, type_str, default, help_text in describe_options(cls):
            click.echo(f"{'':10s} --option {opt}=...  [{type_str}; default {json.dumps(default)}] {help_text}")


from labelgen.audit.cli import audit, inspect_cmd, ls, verify  # noqa: E402 - commands of labelgen.audit
from labelgen.filters.cli import calibrate  # noqa: E402 - command of labelgen.filters

cli.add_command(audit)
cli.add_command(verify)
cli.add_command(inspect_cmd)
cli.add_command(ls)
cli.add_command(calibrate)


def main() -> None:  # pragma: no cover
    cli()


if __name__ == "__main__":  # pragma: no cover
    main()
