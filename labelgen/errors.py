"""The error base class of labelgen (a leaf module: nothing of labelgen is imported here).

Public: :class:`LabelgenError`, :class:`ConfigError`, :class:`BuildFolderError`,
:class:`StorageError`, :class:`MissingExtraError`, :func:`os_error_message`, :func:`require_extra`.

Every user-facing error derives from :class:`LabelgenError`; its message is one line that names
the file or key at fault and the fix. The command line catches exactly this class (and
``OSError``, worded by :func:`os_error_message`) and prints ``labelgen: error: <message>`` with
exit status 2; any other exception is a bug and stays a traceback.

Each part of labelgen has its own subclass, which also keeps the builtin base it had before so
``except ValueError`` / ``except RuntimeError`` callers keep working: ``ConfigError``
(ValueError), ``DatasetError`` (RuntimeError), ``ModelSpecError`` (ValueError),
``ModelLoadError`` and ``DepthModelError`` (RuntimeError), ``CodecError`` and ``ReaderError``
(ValueError), ``RayExecutorError`` (RuntimeError), ... The ones shared by several parts live here.
"""

from __future__ import annotations

import errno as _errno
import importlib
import os
from types import ModuleType

__all__ = [
    "CodecError",
    "DatasetError",
    "LabelgenError",
    "BuildFolderError",
    "MissingExtraError",
    "StorageError",
    "os_error_message",
    "require_extra",
]


class LabelgenError(Exception):
    """A user-facing error: one line naming the file/key and the fix."""


class BuildFolderError(LabelgenError, ValueError):
    """A build folder (``OUT``) or one of its files is not what a labelgen build holds: a foreign
    Parquet file, a shard of another dataset, a shard without the columns a command needs."""


# errno -> (what happened, what to do). Writes go under --out, so that is the usual fix.
_OS_ERRORS: dict[int, tuple[str, str]] = {
    _errno.ENOSPC: ("no space left on device", "free space or choose another --out"),
    _errno.EROFS: ("read-only file system", "choose a writable folder (another --out)"),
    _errno.EACCES: ("permission denied", "check the permissions of this path or choose another one"),
    _errno.EPERM: ("operation not permitted", "check the permissions of this path or choose another one"),
    _errno.ENOENT: ("no such file or folder", "check the path"),
    _errno.ENOTDIR: ("a part of this path is a file, not a folder", "choose a path whose parents are folders"),
    _errno.EISDIR: ("is a folder, not a file", "pass the path of a file"),
    _errno.EEXIST: ("already exists", "remove it or choose another path"),
    _errno.ENOTEMPTY: ("folder is not empty", "remove its contents or choose another path"),
    _errno.ENAMETOOLONG: ("file name too long", "choose a shorter path"),
    _errno.EMFILE: ("too many open files", "raise the limit (ulimit -n) or use fewer --workers"),
    _errno.ENFILE: ("too many open files in the system", "close other programs or use fewer --workers"),
    _errno.EIO: ("input/output error", "check the disk and its connection, then re-run"),
}
if hasattr(_errno, "EDQUOT"):
    _OS_ERRORS[_errno.EDQUOT] = ("disk quota exceeded", "free space or choose another --out")


def os_error_message(exc: OSError, path: str | os.PathLike[str] | None = None) -> str:
    """One line for a failed file operation: the path, what happened and what to do.

    ``path`` defaults to the path the error carries (``exc.filename``, and ``filename2`` for a
    rename). An ``OSError`` without an errno (one raised with a message of its own, as labelgen and
    pyarrow do) is returned as its message. Example: ``OSError(errno.ENOSPC, ..., "/out/x")`` ->
    ``"/out/x: no space left on device; free space or choose another --out"``.
    """
    if exc.errno is None:
        return str(exc)
    if path is not None:
        where = str(os.fspath(path))
    elif exc.filename is not None:
        where = str(exc.filename) + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
    else:
        where = None
    what, fix = _OS_ERRORS.get(exc.errno, (exc.strerror or os.strerror(exc.errno), ""))
    text = f"{what}; {fix}" if fix else what
    return f"{where}: {text}" if where is not None else text


class StorageError(LabelgenError, OSError):
    """Reading or writing a file failed (disk full, permission denied, read-only, a file where a
    folder should be); the message names the path and what to do. Use :meth:`from_os_error`."""

    def __init__(self, message: str, *, errno: int | None = None, path: str | os.PathLike[str] | None = None):
        super().__init__(message)
        self.errno = errno
        self.path = path

    def __str__(self) -> str:  # OSError's own __str__ would print "[Errno N] None: 'path'"
        return str(self.args[0]) if self.args else ""

    @classmethod
    def from_os_error(cls, exc: OSError, path: str | os.PathLike[str] | None = None) -> StorageError:
        """The :class:`StorageError` for ``exc`` (raise it ``from exc``), worded by :func:`os_error_message`."""
        return cls(os_error_message(exc, path), errno=exc.errno, path=path if path is not None else exc.filename)


class ConfigError(LabelgenError, ValueError):
    """A configuration value is unknown, of the wrong type or inconsistent; names the key.

    Raised by :mod:`labelgen.config` and :mod:`labelgen.thresholds` (re-exported as
    ``labelgen.config.ConfigError``); a ``ValueError`` too, for callers that catch that.
    """


class CodecError(LabelgenError, ValueError):
    """A depth blob does not decode, or a codec name is not known."""


class DatasetError(LabelgenError, RuntimeError):
    """A dataset file is missing or malformed, or an adapter option is wrong; the message names the
    file (or option) and the fix. A :class:`LabelgenError` (one line for the command line), still a
    ``RuntimeError`` for callers that catch that. Re-exported by :mod:`labelgen.adapters`."""


class MissingExtraError(LabelgenError, ImportError):
    """An optional package that a feature needs is not installed; the message names the package, the
    feature and the extra that installs it (``pip install 'labelgen[torch]'``). An ``ImportError``
    too, so ``except ImportError`` callers keep working."""


def require_extra(module: str, extra: str, feature: str) -> ModuleType:
    """Import ``module`` (an optional dependency) or raise :class:`MissingExtraError` naming ``extra``.

    Example: ``torch = require_extra("torch", "torch", "the TorchScript backend")`` raises
    ``the TorchScript backend needs torch, which is not installed (No module named 'torch');
    install it with: pip install 'labelgen[torch]'`` when torch is absent.
    """
    try:
        return importlib.import_module(module)
    except ImportError as e:
        package = module.partition(".")[0]
        raise MissingExtraError(
            f"{feature} needs {package}, which is not installed ({e}); install it with: pip install 'labelgen[{extra}]'"
        ) from e
