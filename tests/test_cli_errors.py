"""The command line's error contract: user-facing errors are one line with exit status 2, bugs are
tracebacks.

A ``LabelgenError`` (any subclass) or an ``OSError`` raised by a command prints
``labelgen: error: <message>`` on stderr and exits 2; every other exception propagates.
"""

from __future__ import annotations

import errno
import importlib
import inspect
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

import labelgen
from labelgen.cli import cli
from labelgen.cli_errors import EXIT_USER_ERROR, LabelgenCommand, reported_errors
from labelgen.errors import BuildFolderError, LabelgenError, StorageError, os_error_message


class _MadeUpError(LabelgenError):
    """A subclass the CLI has never heard of: it must be handled through the base class alone."""


def _with_command(monkeypatch, raise_: BaseException) -> None:
    """Register ``labelgen boom`` (raising ``raise_``) on the real ``labelgen`` group for one test."""

    @click.command("boom")
    def boom() -> None:
        raise raise_

    monkeypatch.setitem(cli.commands, "boom", boom)


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def test_a_labelgen_error_subclass_from_a_command_is_one_line_with_exit_status_2(monkeypatch):
    _with_command(monkeypatch, _MadeUpError("cfg.toml: key 'filter.x' is unknown; remove it"))
    result = CliRunner().invoke(cli, ["boom"])
    assert result.exit_code == EXIT_USER_ERROR == 2
    assert _lines(result.output) == ["labelgen: error: cfg.toml: key 'filter.x' is unknown; remove it"]
    assert "Traceback" not in result.output
    assert isinstance(result.exception, SystemExit)


def test_a_multi_line_message_is_printed_as_one_line(monkeypatch):
    _with_command(monkeypatch, BuildFolderError("out/shards/a.parquet: not a labelgen shard\n  run labelgen build\n"))
    result = CliRunner().invoke(cli, ["boom"])
    assert result.exit_code == 2
    assert _lines(result.output) == ["labelgen: error: out/shards/a.parquet: not a labelgen shard; run labelgen build"]


def test_a_missing_config_file_is_one_line_naming_it(tmp_path):
    missing = tmp_path / "nope.toml"
    args = ["build", "--dataset", "nuscenes", "--root", str(tmp_path), "--model", "sim", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(cli, [*args, "--config", str(missing), "--quiet"])
    assert result.exit_code == 2, result.output
    (line,) = _lines(result.output)
    assert line.startswith("labelgen: error: ") and str(missing) in line
    assert "Traceback" not in result.output


def test_a_disk_full_error_names_the_path_and_the_fix(monkeypatch):
    path = "/labels/out/shards/scene-0001.parquet"
    _with_command(monkeypatch, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path))
    result = CliRunner().invoke(cli, ["boom"])
    assert result.exit_code == 2
    assert _lines(result.output) == [
        f"labelgen: error: {path}: no space left on device; free space or choose another --out"
    ]


def test_an_out_folder_under_a_file_is_one_line_naming_the_path(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    out = a_file / "demo"
    result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--scenes", "1", "--samples", "1", "--quiet"])
    assert result.exit_code == 2, result.output
    (line,) = _lines(result.output)
    assert line.startswith("labelgen: error: ") and str(a_file) in line
    assert "Traceback" not in result.output


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root ignores folder permissions")
def test_an_out_folder_in_a_read_only_folder_is_one_line_naming_the_path(tmp_path):
    ro = tmp_path / "read_only"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        out = ro / "demo"
        result = CliRunner().invoke(cli, ["demo", "--out", str(out), "--scenes", "1", "--samples", "1", "--quiet"])
    finally:
        ro.chmod(0o700)
    assert result.exit_code == 2, result.output
    (line,) = _lines(result.output)
    assert str(ro) in line and "permission denied" in line


def test_a_plain_bug_stays_a_traceback_not_a_one_liner(monkeypatch, tmp_path):
    import labelgen.config

    def broken(path=None):
        raise KeyError("projection")

    monkeypatch.setattr(labelgen.config, "load_config", broken)
    args = ["build", "--dataset", "nuscenes", "--root", str(tmp_path), "--model", "sim", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code != 2
    assert isinstance(result.exception, KeyError)
    assert "labelgen: error:" not in result.output


def test_value_and_runtime_errors_are_bugs_too(monkeypatch):
    for exc in (ValueError("internal"), RuntimeError("internal")):
        _with_command(monkeypatch, exc)
        result = CliRunner().invoke(cli, ["boom"])
        assert result.exit_code == 1 and result.exception is exc


def test_a_command_invoked_on_its_own_reports_the_same_way():
    @click.command(cls=LabelgenCommand)
    def alone() -> None:
        raise _MadeUpError("x.parquet: unreadable; rebuild it")

    result = CliRunner().invoke(alone, [])
    assert result.exit_code == 2
    assert _lines(result.output) == ["labelgen: error: x.parquet: unreadable; rebuild it"]


def test_the_real_program_prints_the_error_on_stderr_only(tmp_path):
    missing = tmp_path / "nope.toml"
    args = ["build", "--dataset", "nuscenes", "--root", str(tmp_path), "--model", "sim", "--out", str(tmp_path / "o")]
    proc = subprocess.run(
        [sys.executable, "-m", "labelgen.cli", *args, "--config", str(missing), "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(Path(labelgen.__file__).parents[1])},
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    (line,) = _lines(proc.stderr)
    assert line.startswith("labelgen: error: ") and str(missing) in line


def test_a_broken_pipe_is_left_to_click():
    with pytest.raises(BrokenPipeError):
        with reported_errors():
            raise BrokenPipeError(errno.EPIPE, "Broken pipe")


@pytest.mark.parametrize(
    "exc, expected",
    [
        (OSError(errno.ENOSPC, "No space left on device", "/o/x"), "/o/x: no space left on device; free space"),
        (PermissionError(errno.EACCES, "Permission denied", "/o"), "/o: permission denied; check the permissions"),
        (OSError(errno.EROFS, "Read-only file system", "/o"), "/o: read-only file system; choose a writable"),
        (NotADirectoryError(errno.ENOTDIR, "Not a directory", "/f/o"), "/f/o: a part of this path is a file"),
        (OSError(errno.EXDEV, "Invalid cross-device link", "/a", None, "/b"), "/a -> /b: Invalid cross-device link"),
        (FileNotFoundError("OUT/shards: no shards; run labelgen build"), "OUT/shards: no shards; run labelgen build"),
    ],
)
def test_os_error_message_names_the_path_and_what_to_do(exc, expected):
    assert os_error_message(exc).startswith(expected)


def test_os_error_message_takes_an_explicit_path():
    exc = OSError(errno.ENOSPC, "No space left on device")
    assert (
        os_error_message(exc, Path("/labels")) == "/labels: no space left on device; free space or choose another --out"
    )


def test_storage_error_is_both_a_labelgen_error_and_an_os_error():
    exc = StorageError.from_os_error(OSError(errno.ENOSPC, "No space left on device", "/o/x"))
    assert isinstance(exc, LabelgenError) and isinstance(exc, OSError)
    assert exc.errno == errno.ENOSPC and exc.path == "/o/x"
    assert str(exc) == "/o/x: no space left on device; free space or choose another --out"


def _public_exception_classes() -> list[type[BaseException]]:
    found = []
    for info in pkgutil.walk_packages(labelgen.__path__, "labelgen."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if (
                inspect.isclass(obj)
                and issubclass(obj, BaseException)
                and obj.__module__ == info.name
                and not name.startswith("_")
            ):
                found.append(obj)
    return found


def test_every_public_labelgen_error_class_derives_from_labelgen_error():
    classes = _public_exception_classes()
    assert len(classes) >= 5
    # CliError is click's printing vehicle for LabelgenError, not an error raised by labelgen code.
    offenders = [
        f"{c.__module__}.{c.__qualname__}"
        for c in classes
        if not issubclass(c, LabelgenError) and not issubclass(c, click.ClickException)
    ]
    assert not offenders, f"derive these from labelgen.errors.LabelgenError: {offenders}"


@pytest.mark.parametrize(
    "module, name, builtin",
    [
        ("labelgen.config", "ConfigError", ValueError),
        ("labelgen.adapters", "DatasetError", RuntimeError),
        ("labelgen.depth.base", "DepthModelError", RuntimeError),
        ("labelgen.depth.spec", "ModelSpecError", ValueError),
        ("labelgen.depth.spec", "ModelLoadError", RuntimeError),
        ("labelgen.manifests.codec", "CodecError", ValueError),
        ("labelgen.reader", "ReaderError", ValueError),
        ("labelgen.audit.inspect", "InspectError", ValueError),
        ("labelgen.errors", "BuildFolderError", ValueError),
        ("labelgen.errors", "StorageError", OSError),
        ("labelgen.ray_executor", "RayExecutorError", RuntimeError),
    ],
)
def test_error_classes_keep_their_builtin_base(module, name, builtin):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, LabelgenError) and issubclass(cls, builtin)
