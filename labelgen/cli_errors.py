"""How the command line reports errors: one line for what the user can fix, a traceback for bugs.

Public: :class:`CliError`, :class:`LabelgenGroup`, :class:`LabelgenCommand`, :class:`LocalFolder`,
:func:`reported_errors`, :data:`EXIT_USER_ERROR`.

:class:`labelgen.errors.LabelgenError` (every error whose message names the file or key and the
fix) and ``OSError`` (a path that cannot be read or written: disk full, permission denied, a file
where a folder should be; worded by :func:`labelgen.errors.os_error_message`) become a
:class:`CliError`: ``labelgen: error: <message>`` on stderr and exit status 2. Any other exception
is a bug and propagates as a traceback. :func:`reported_errors` is the one place that decides;
the ``labelgen`` group (:class:`LabelgenGroup`) applies it around every subcommand, and
:class:`LabelgenCommand` applies it to a command invoked on its own (tests, embedding).
"""

from __future__ import annotations

import errno
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, Any

import click

from labelgen.errors import LabelgenError, os_error_message

__all__ = ["EXIT_USER_ERROR", "CliError", "LabelgenCommand", "LabelgenGroup", "LocalFolder", "reported_errors"]

EXIT_USER_ERROR = 2


class CliError(click.ClickException):
    """A user-facing error as click prints it: ``labelgen: error: <message>`` on stderr, exit 2."""

    exit_code = EXIT_USER_ERROR

    def show(self, file: IO[Any] | None = None) -> None:
        click.echo(f"labelgen: error: {self.format_message()}", file=file, err=True)


def _one_line(message: str) -> str:
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    return "; ".join(lines) or "(no message)"


@contextmanager
def reported_errors() -> Iterator[None]:
    """Turn :class:`~labelgen.errors.LabelgenError` and ``OSError`` raised inside into :class:`CliError`."""
    try:
        yield
    except LabelgenError as exc:
        raise CliError(_one_line(str(exc))) from exc
    except OSError as exc:
        if exc.errno == errno.EPIPE:  # output piped into `head`: click's own handler exits quietly
            raise
        raise CliError(_one_line(os_error_message(exc))) from exc


class LabelgenCommand(click.Command):
    """A click command whose user-facing errors are one line (see :func:`reported_errors`)."""

    def invoke(self, ctx: click.Context) -> Any:
        with reported_errors():
            return super().invoke(ctx)


class LabelgenGroup(click.Group):
    """The ``labelgen`` group: :func:`reported_errors` around every subcommand it runs."""

    command_class = LabelgenCommand

    def invoke(self, ctx: click.Context) -> Any:
        with reported_errors():
            return super().invoke(ctx)


_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class LocalFolder(click.Path):
    """An existing local folder (``click.Path(file_okay=False, exists=True)``) for a command that
    reads only local builds: an object-store URI (``s3://...``) is one line saying so and how to
    copy the build, not click's ``Directory ... does not exist``."""

    def __init__(self, command: str) -> None:
        super().__init__(file_okay=False, exists=True)
        self.command = command

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, str) and _URI.match(value) and not value.startswith("file://"):
            local = "./" + (value.rstrip("/").rsplit("/", 1)[-1] or "build")
            raise CliError(
                f"{value}: `labelgen {self.command}` reads a local build folder, not object storage; copy the build "
                f"first (e.g. `aws s3 sync {value} {local}`) and run `labelgen {self.command} {local}` "
                f"(`labelgen ls`, `verify` and `audit` read {value} as it is)"
            )
        return super().convert(value, param, ctx)
