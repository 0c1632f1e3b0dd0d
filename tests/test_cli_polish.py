"""The command line as a user meets it: help for every option, validated --device and --workers,
build's --dataset-version (and its old --version spelling), progress bars on stderr that --quiet
silences, `labelgen ls`, `inspect` without --scene, and `demo --out EXISTING`.

One small demo (1 scene x 1 sample) is made per module and copied where a test changes it.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

import labelgen
import labelgen.cli as labelgen_cli
from labelgen.audit.listing import SceneCounts, format_scene_table, scene_counts
from labelgen.cli import DEVICE, WORKERS, cli
from labelgen.manifests.store import write_failure

ETA = re.compile(r"\d\d:\d\d<\d\d:\d\d")  # tqdm's "[elapsed<remaining, rate]"


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


# --- one demo per module ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> tuple[Path, click.testing.Result]:
    """``labelgen demo --out D --scenes 1 --samples 1`` (not quiet): the folder and the run's result."""
    out = tmp_path_factory.mktemp("polish") / "demo"
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--scenes", "1", "--samples", "1"])
    assert result.exit_code == 0, result.output
    return out, result


def _copy(demo_dir: Path, dst: Path) -> Path:
    shutil.copytree(demo_dir, dst)
    return dst


def _world_state(world: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(world)): (p.stat().st_size, p.stat().st_mtime_ns) for p in world.rglob("*")}


# --- help ------------------------------------------------------------------------------------


def _commands(group: click.Group, prefix: str = "labelgen"):
    yield prefix, group
    for name, cmd in sorted(group.commands.items()):
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{prefix} {name}")
        else:
            yield f"{prefix} {name}", cmd


def test_every_option_has_help_and_every_argument_is_named_in_its_command_docstring():
    missing = []
    commands = list(_commands(cli))
    assert {"labelgen build", "labelgen demo", "labelgen ls", "labelgen inspect"} <= {name for name, _ in commands}
    for name, cmd in commands:
        for param in cmd.params:
            if isinstance(param, click.Option):
                if not (param.help or "").strip():
                    missing.append(f"{name} {param.opts[0]}")
            elif isinstance(param, click.Argument):
                if param.human_readable_name not in (cmd.help or ""):
                    missing.append(f"{name} {param.human_readable_name} (not in the docstring)")
    assert not missing, f"options / arguments without help: {missing}"


@pytest.mark.parametrize(
    "command, expected",
    [
        ("demo", ["--seed", "Random seed of the world", "--workers", "--quiet", "No progress bars", "--overwrite"]),
        ("build", ["--executor", "Ray", "--device", "cuda:N", "--dataset-version"]),
        ("ls", ["OUT", "rows, accepted, rejected, errors"]),
        ("inspect", ["without --scene"]),
    ],
)
def test_help_of_each_command_shows_the_option_help(command, expected):
    result = CliRunner().invoke(cli, [command, "--help"])
    assert result.exit_code == 0, result.output
    for text in expected:
        assert text in result.output, (text, result.output)


def test_every_command_help_renders():
    for name, _cmd in _commands(cli):
        result = CliRunner().invoke(cli, [*name.split()[1:], "--help"])
        assert result.exit_code == 0 and "Usage:" in result.output, (name, result.output)


# --- --device and --workers ------------------------------------------------------------------


@pytest.mark.parametrize(
    "given, device", [("auto", "auto"), ("cpu", "cpu"), ("cuda", "cuda"), ("cuda:0", "cuda:0"), ("CUDA:3", "cuda:3")]
)
def test_device_accepts_auto_cpu_cuda_and_cuda_n(given, device):
    assert DEVICE.convert(given, None, None) == device


@pytest.mark.parametrize("given", ["gpu", "cuda:", "cuda:x", "cuda:-1", "mps", "", "cpu:0"])
def test_device_rejects_anything_else_naming_the_choices(given):
    with pytest.raises(click.BadParameter, match=r"choose one of auto, cpu, cuda, cuda:N"):
        DEVICE.convert(given, None, None)


def test_the_accepted_devices_are_the_ones_the_onnx_backend_accepts():
    from labelgen.depth.onnx_backend import default_providers
    from labelgen.depth.spec import ModelLoadError, ModelSpecError

    for device in ("auto", "cpu", "cuda", "cuda:1"):
        try:
            default_providers(DEVICE.convert(device, None, None))
        except ModelLoadError:  # no CUDA provider here: the device is understood, not available
            pass
    with pytest.raises(ModelSpecError):
        default_providers("gpu")


def test_build_device_gpu_is_a_usage_error_naming_the_choices(tmp_path):
    args = ["build", "--dataset", "nuscenes", "--root", str(tmp_path), "--model", "sim", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(cli, [*args, "--device", "gpu"])
    assert result.exit_code == 2
    assert "Invalid value for '--device'" in result.output
    assert "'gpu' is not a device; choose one of auto, cpu, cuda, cuda:N" in result.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("command", ["demo", "build"])
@pytest.mark.parametrize(
    "given, message",
    [
        ("0", "'0' is not a number of workers >= 1: at least one worker process is needed"),
        ("-2", "'-2' is not a number of workers >= 1"),
        ("two", "'two' is not a number of workers: give a whole number >= 1, or auto"),
    ],
)
def test_workers_below_one_or_not_a_number_is_a_usage_error(command, given, message, tmp_path):
    result = CliRunner().invoke(cli, [command, "--out", str(tmp_path / "o"), "--workers", given])
    assert result.exit_code == 2, result.output
    assert "Invalid value for '--workers'" in result.output and message in result.output
    assert not (tmp_path / "o").exists()


def test_workers_takes_a_number_or_auto():
    import os

    assert WORKERS.convert("3", None, None) == 3
    assert WORKERS.convert(" 1 ", None, None) == 1
    assert WORKERS.convert("auto", None, None) == max(1, len(os.sched_getaffinity(0)))
    with pytest.raises(click.BadParameter, match="at least one worker process"):
        WORKERS.convert(0, None, None)  # a programmatic default is checked too


# --- --dataset-version and the old --version spelling ----------------------------------------


@pytest.fixture
def captured_request(monkeypatch):
    """Run `labelgen build` up to the build request, which is captured instead of run."""
    seen = []

    def fake_run(req, executor, address, quiet):
        seen.append(req)
        raise SystemExit(0)

    monkeypatch.setattr(labelgen_cli, "_run", fake_run)
    return seen


def _build_args(tmp_path: Path) -> list[str]:
    return ["build", "--dataset", "nuscenes", "--root", str(tmp_path), "--model", "sim", "--out", str(tmp_path / "o")]


def test_dataset_version_reaches_the_build_request(tmp_path, captured_request):
    result = CliRunner().invoke(cli, [*_build_args(tmp_path), "--dataset-version", "v1.0-trainval", "--quiet"])
    assert result.exit_code == 0, result.output
    assert captured_request[0].version == "v1.0-trainval"
    assert "deprecated" not in result.output


def test_the_old_version_spelling_still_works_and_says_it_is_deprecated(tmp_path, captured_request):
    result = CliRunner().invoke(cli, [*_build_args(tmp_path), "--version", "v1.0-trainval", "--quiet"])
    assert result.exit_code == 0, result.output
    assert captured_request[0].version == "v1.0-trainval"
    assert "`build --version` is deprecated" in result.stderr and "--dataset-version" in result.stderr
    assert result.stdout == ""


def test_both_spellings_must_agree(tmp_path, captured_request):
    args = [*_build_args(tmp_path), "--dataset-version", "v1.0-mini", "--version", "v1.0-trainval"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 2 and "disagree" in result.output and not captured_request
    same = [*_build_args(tmp_path), "--dataset-version", "v1.0-mini", "--version", "v1.0-mini", "--quiet"]
    assert CliRunner().invoke(cli, same).exit_code == 0 and captured_request[0].version == "v1.0-mini"


def test_build_help_shows_dataset_version_and_hides_the_old_spelling():
    out = CliRunner().invoke(cli, ["build", "--help"]).output
    assert "--dataset-version NAME" in out
    assert not re.search(r"^\s+--version\b", out, re.MULTILINE)


def test_labelgen_version_still_prints_labelgens_version():
    result = CliRunner().invoke(cli, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"labelgen, version {labelgen.__version__}"


def test_both_spellings_build_the_same_labels(demo, tmp_path):
    """A real build with --dataset-version, then the old spelling resumes it: the adapter got the same version."""
    demo_dir, _ = demo
    base = ["build", "--dataset", "nuscenes", "--root", str(demo_dir / "world"), "--model", "sim", "--quiet"]
    out = tmp_path / "labels"
    first = CliRunner().invoke(cli, [*base, "--out", str(out), "--dataset-version", "v1.0-mini"])
    assert first.exit_code == 0, first.output
    assert "1 built, 0 resumed" in first.output
    again = CliRunner().invoke(cli, [*base, "--out", str(out), "--version", "v1.0-mini"])
    assert again.exit_code == 0, again.output
    assert "0 built, 1 resumed" in again.output
    wrong = CliRunner().invoke(cli, [*base, "--out", str(tmp_path / "o2"), "--dataset-version", "v9.9"])
    assert wrong.exit_code == 2 and "v9.9" in wrong.output


# --- progress bars ---------------------------------------------------------------------------


def test_demo_shows_world_generation_and_labelling_progress_on_stderr(demo):
    _, result = demo
    err = result.stderr
    assert re.search(r"world: .*\d+/6 .*image", err), err  # 1 scene x 1 sample x 6 cameras
    assert "labelling" in err
    assert ETA.search(err), err
    assert "world: " in result.stdout and "image/s" not in result.stdout  # bars never go to stdout


def test_summaries_of_one_scene_say_scene_not_scenes(demo):
    out = demo[1].output
    assert "(1 scene x 1 sample," in out and "labelgen: 1 scene, 6 images:" in out
    assert not re.search(r"\b1 (scenes|samples|images|errors)\b", out), out


def test_refilter_shows_a_progress_bar_that_quiet_silences(demo, tmp_path):
    labels = _copy(demo[0] / "labels", tmp_path / "labels")
    cfg = tmp_path / "tight.toml"
    cfg.write_text("[filter]\nabs_rel_max = 0.01\n")
    loud = CliRunner().invoke(cli, ["build", "--out", str(labels), "--refilter", "--config", str(cfg)])
    assert loud.exit_code == 0, loud.output
    assert "re-judging" in loud.stderr and "1/1" in loud.stderr and ETA.search(loud.stderr), loud.stderr
    assert "re-judged 1 of 1 scenes" in loud.stdout
    quiet = CliRunner().invoke(cli, ["build", "--out", str(labels), "--refilter", "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert quiet.stderr == "" and "re-judged 1 of 1 scenes" in quiet.stdout


def test_ply_export_shows_a_progress_bar_that_quiet_silences(demo, tmp_path):
    labels = demo[0] / "labels"
    (scene,) = [s.scene for s in scene_counts(labels)]
    args = ["inspect", str(labels), "--scene", scene, "--all"]
    loud = CliRunner().invoke(cli, [*args, "--ply", str(tmp_path / "a.ply")])
    assert loud.exit_code == 0, loud.output
    assert f"ply {scene} frame 0" in loud.stderr and "6/6" in loud.stderr and ETA.search(loud.stderr)
    quiet = CliRunner().invoke(cli, [*args, "--ply", str(tmp_path / "b.ply"), "--quiet"])
    assert quiet.exit_code == 0, quiet.output
    assert quiet.stderr == ""
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


# --- labelgen ls -----------------------------------------------------------------------------


def _table(text: str) -> list[list[str]]:
    return [line.split() for line in _lines(text)]


def test_ls_prints_one_line_per_scene_and_a_total_matching_the_manifest(demo):
    labels = demo[0] / "labels"
    result = CliRunner().invoke(cli, ["ls", str(labels)])
    assert result.exit_code == 0, result.output
    manifest = json.loads((labels / "manifest.json").read_text())
    t = manifest["totals"]
    (entry,) = manifest["verdicts"]
    header, scene, total = _table(result.output)
    assert header == ["scene", "rows", "accepted", "rejected", "errors"]
    assert scene == [entry["scene"], *map(str, (entry["rows"], entry["accepted"], entry["rejected"], entry["errors"]))]
    assert total[:5] == ["total", *map(str, (t["images"], t["accepted"], t["rejected"], t["errors"]))]
    assert total[5:] == ["(1", "scene)"]
    assert t["images"] == 6 and t["accepted"] + t["rejected"] + t["errors"] == 6


def test_ls_reads_no_shard_or_verdict_table(demo, tmp_path):
    labels = _copy(demo[0] / "labels", tmp_path / "labels")
    expected = CliRunner().invoke(cli, ["ls", str(labels)]).output
    for sub in ("shards", "verdicts"):
        for path in (labels / sub).iterdir():
            path.write_bytes(b"not parquet")
    result = CliRunner().invoke(cli, ["ls", str(labels)])
    assert result.exit_code == 0, result.output
    assert result.output == expected


def test_ls_shows_a_failed_scene_with_its_error_and_counts_it_in_the_total(demo, tmp_path):
    labels = _copy(demo[0] / "labels", tmp_path / "labels")
    write_failure(labels, "synth-0009", "LiDAR file truncated", None, dataset="nuscenes")
    result = CliRunner().invoke(cli, ["ls", str(labels)])
    assert result.exit_code == 0, result.output
    lines = _lines(result.output)
    assert len(lines) == 4
    assert lines[2].split()[:5] == ["synth-0009", "-", "-", "-", "-"]
    assert lines[2].endswith("failed: LiDAR file truncated")
    assert lines[3].endswith("(2 scenes, 1 failed)") and lines[3].split()[1] == "6"


def test_ls_reads_the_manifest_of_a_folder_without_records(demo, tmp_path):
    labels = _copy(demo[0] / "labels", tmp_path / "labels")
    expected = CliRunner().invoke(cli, ["ls", str(labels)]).output
    shutil.rmtree(labels / "records")
    result = CliRunner().invoke(cli, ["ls", str(labels)])
    assert result.exit_code == 0, result.output
    assert result.output == expected


def test_ls_of_a_record_of_another_schema_names_the_upgrade_command(demo, tmp_path):
    labels = _copy(demo[0] / "labels", tmp_path / "labels")
    (path,) = (labels / "records").glob("*.json")
    rec = json.loads(path.read_text())
    path.write_text(json.dumps({**rec, "schema_version": 1}))
    result = CliRunner().invoke(cli, ["ls", str(labels)])
    assert result.exit_code == 2
    (line,) = _lines(result.output)
    assert line.startswith("labelgen: error: ") and f"labelgen upgrade {labels}" in line


def test_ls_of_a_folder_that_is_not_a_build_is_a_clear_error(demo, tmp_path):
    demo_dir, _ = demo
    result = CliRunner().invoke(cli, ["ls", str(demo_dir)])
    assert result.exit_code == 2
    (line,) = _lines(result.output)
    assert "not a labelgen build folder (no records/ or manifest.json)" in line
    assert f"did you mean {demo_dir / 'labels'}" in line
    empty = tmp_path / "empty"
    empty.mkdir()
    result = CliRunner().invoke(cli, ["ls", str(empty)])
    assert result.exit_code == 2 and "not a labelgen build folder" in result.output
    assert "give the --out folder of a `labelgen build`" in result.output


def test_the_scene_table_lines_up_long_scene_names():
    table = format_scene_table(
        [SceneCounts("a", 1, 1, 0, 0), SceneCounts("a-very-long-scene-name", 120, 100, 15, 5)]
    ).splitlines()
    # Every column ends in the same place on every line (right-aligned numbers).
    for field in range(1, 5):
        assert len({[m.end() for m in re.finditer(r"\S+", line)][field] for line in table}) == 1, table
    assert table[-1].split()[:5] == ["total", "121", "101", "15", "5"]


# --- inspect without --scene -----------------------------------------------------------------


def test_inspect_without_scene_lists_the_scenes(demo):
    labels = demo[0] / "labels"
    result = CliRunner().invoke(cli, ["inspect", str(labels)])
    assert result.exit_code == 0, result.output
    listed = CliRunner().invoke(cli, ["ls", str(labels)]).output
    assert result.output.startswith(listed)
    assert _lines(result.output)[-1] == f"inspect one with: labelgen inspect {labels} --scene SCENE"


def test_inspect_options_without_scene_are_a_usage_error(demo):
    labels = demo[0] / "labels"
    result = CliRunner().invoke(cli, ["inspect", str(labels), "--frame", "0", "--ply", "x.ply"])
    assert result.exit_code == 2
    assert "--frame, --ply need --scene" in result.output and f"labelgen ls {labels}" in result.output


# --- demo --out EXISTING ---------------------------------------------------------------------


def test_demo_on_its_own_folder_reuses_the_world_and_resumes_the_build(demo, tmp_path):
    out = _copy(demo[0], tmp_path / "demo")
    before = _world_state(out / "world")
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--scenes", "1", "--samples", "1"])
    assert result.exit_code == 0, result.output
    assert f"world: {out / 'world'} (reused: same parameters" in result.stdout
    assert "0 built, 1 resumed" in result.stdout
    assert "world: " not in result.stderr  # no generation bar: nothing was generated
    assert _world_state(out / "world") == before


def test_demo_refuses_a_world_of_other_parameters_naming_overwrite(demo, tmp_path):
    out = _copy(demo[0], tmp_path / "demo")
    before = _world_state(out / "world")
    labels_before = _world_state(out / "labels")
    for extra, what in (
        (["--samples", "2"], "it was made with --samples 1, not 2"),
        (["--seed", "7"], "it was made with --seed 0, not 7"),
    ):
        result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--scenes", "1", "--samples", "1", *extra])
        assert result.exit_code == 2, result.output
        (line,) = _lines(result.output)
        assert "holds a synthetic world of other parameters" in line and what in line and "--overwrite" in line
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--samples", "1", "--no-inject"])
    assert result.exit_code == 2 and "it was made without --no-inject" in result.output
    assert "ego_body" not in result.output  # follows --no-inject: not an option of its own
    assert _world_state(out / "world") == before and _world_state(out / "labels") == labels_before


def test_demo_overwrite_regenerates_a_different_world_and_rebuilds(demo, tmp_path):
    out = _copy(demo[0], tmp_path / "demo")
    old_world = json.loads((out / "world" / "truth" / "world.json").read_text())
    args = ["demo", "--out", str(out), "--scenes", "1", "--samples", "1", "--seed", "5", "--overwrite", "--quiet"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert result.stderr == ""  # --quiet: no generation or labelling bar
    world = json.loads((out / "world" / "truth" / "world.json").read_text())
    assert world["seed"] == 5 and old_world["seed"] == 0
    assert "1 built, 0 resumed" in result.stdout
    rec = json.loads(next((out / "labels" / "records").glob("*.json")).read_text())
    assert rec["status"] == "built"


@pytest.mark.parametrize("overwrite", [False, True])
def test_demo_never_writes_into_a_folder_it_did_not_make(tmp_path, overwrite):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "chapter1.tex").write_text("precious")
    (out / "figures").mkdir()
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), *(["--overwrite"] if overwrite else [])])
    assert result.exit_code == 2, result.output
    (line,) = _lines(result.output)
    assert "not a labelgen demo folder (it holds chapter1.tex, figures)" in line
    assert "choose a new or empty --out" in line
    assert sorted(p.name for p in out.iterdir()) == ["chapter1.tex", "figures"]
    assert (out / "chapter1.tex").read_text() == "precious"


@pytest.mark.parametrize("overwrite", [False, True])
def test_demo_refuses_a_world_folder_the_generator_did_not_write(tmp_path, overwrite):
    out = tmp_path / "demo"
    (out / "world").mkdir(parents=True)
    (out / "world" / "mine.txt").write_text("keep")
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), *(["--overwrite"] if overwrite else [])])
    assert result.exit_code == 2, result.output
    assert "not a world written by labelgen's generator" in result.output
    assert (out / "world" / "mine.txt").read_text() == "keep"


def test_demo_refuses_a_labels_folder_that_is_not_a_build(demo, tmp_path):
    out = _copy(demo[0], tmp_path / "demo")
    shutil.rmtree(out / "labels")
    (out / "labels").mkdir()
    (out / "labels" / "notes.md").write_text("mine")
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--scenes", "1", "--samples", "1", "--overwrite"])
    assert result.exit_code == 2, result.output
    assert f"{out / 'labels'}: not a labelgen build folder (it holds notes.md)" in result.output
    assert (out / "labels" / "notes.md").read_text() == "mine"


def test_the_world_records_the_generator_parameters_the_demo_compares(demo):
    from labelgen.synthetic.generate import existing_world_parameters, world_parameters

    recorded = existing_world_parameters(demo[0])
    assert recorded == world_parameters(scenes=1, samples=1, seed=0, inject=True)
    assert recorded != world_parameters(scenes=1, samples=1, seed=0, inject=False)
    assert recorded["parameters"]["ego_body"] is True  # the default follows inject


def test_onnx_cuda_n_passes_the_gpu_number_to_onnxruntime(monkeypatch):
    import onnxruntime as ort

    from labelgen.depth.onnx_backend import default_providers
    from labelgen.depth.spec import ModelSpecError

    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CUDAExecutionProvider", "CPUExecutionProvider"])
    assert default_providers("cuda:1") == [("CUDAExecutionProvider", {"device_id": 1}), "CPUExecutionProvider"]
    assert default_providers("cuda") == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert default_providers("auto") == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    with pytest.raises(ModelSpecError, match="cuda:N"):
        default_providers("cuda:x")


def test_onnx_device_without_cuda_is_not_blamed_on_the_model_file(tmp_path, monkeypatch):
    import onnxruntime as ort

    from labelgen.depth.onnx_backend import OnnxDepthModel
    from labelgen.depth.spec import ModelLoadError

    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    path = tmp_path / "m.onnx"
    path.write_bytes(b"not even onnx")
    with pytest.raises(ModelLoadError) as err:
        OnnxDepthModel(path, device="cuda")
    assert "no CUDAExecutionProvider" in str(err.value) and "truncated" not in str(err.value)
