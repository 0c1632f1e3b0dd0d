"""A restricted unpickler for dataset metadata (OpenScene / NAVSIM ``.pkl`` files).

Public: :func:`safe_load`, :func:`safe_loads`, :class:`UnsafePickleError`, :data:`ALLOWED_GLOBALS`.

``pickle.load`` runs whatever callable a pickle names (``os.system``, ``builtins.eval``, ...), so a
downloaded metadata file is code. These loaders resolve only the globals that pickled numpy
arrays, scalars and dtypes need, plus builtin containers; every other global is refused *before*
it is imported or called, with an error naming the file and the global.

Allowed (see :data:`ALLOWED_GLOBALS`):

* numpy, under both the numpy 1.x (``numpy.core``) and numpy 2.x (``numpy._core``) module names:
  ``multiarray._reconstruct`` (ndarray, protocols 0-4), ``multiarray.scalar`` (numpy scalars),
  ``numeric._frombuffer`` (ndarray, protocol 5), ``numpy.ndarray``, ``numpy.dtype``. The names are
  mapped straight to the installed numpy's objects, so numpy-1.x pickles load under numpy 2
  without importing the deprecated ``numpy.core`` shim.
* builtins: ``set``, ``frozenset``, ``bytearray``, ``complex``, ``slice``, ``range`` and the
  scalar types (``dict list tuple str int float bool bytes``; ``None``/``True``/``False`` and most
  containers need no global at all), under ``builtins`` and Python 2's ``__builtin__``;
  ``collections.OrderedDict``.
* ``_codecs.encode``, which protocol-2 pickles use to carry ``bytes`` (``encode(str, "latin1")``);
  it is wrapped so that only the latin-1 codec is accepted.

Object arrays are fine: their elements are themselves unpickled through the same filter.
Allowed Python functions are handed out as fresh wrappers, so a pickle that BUILDs (setattr) on
a global it names, e.g. to overwrite numpy's ``_frombuffer.__defaults__``, changes only its copy;
the allowed types and C functions refuse attribute writes themselves.
"""

from __future__ import annotations

import builtins
import collections
import io
import pickle
import types
from pathlib import Path
from typing import Any

import numpy as np

from labelgen.adapters import DatasetError

__all__ = ["safe_load", "safe_loads", "UnsafePickleError", "ALLOWED_GLOBALS"]


class UnsafePickleError(DatasetError, pickle.UnpicklingError):
    """The pickle names a global outside the allow-list; nothing it names was imported or called."""


def _numpy_attr(submodule: str, name: str) -> Any:
    # numpy 2 moved numpy.core to numpy._core; numpy 1.x only has numpy.core. Import whichever
    # exists (numpy._core first, which avoids numpy 2's DeprecationWarning for numpy.core).
    import importlib

    for base in ("numpy._core", "numpy.core"):
        try:
            return getattr(importlib.import_module(f"{base}.{submodule}"), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"this numpy ({np.__version__}) has no {submodule}.{name}")


_LATIN1 = {"latin1", "latin-1", "iso-8859-1", "iso8859-1", "l1"}


def _latin1_encode(obj: str, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    # Protocol-2 pickles store bytes as _codecs.encode(text, "latin1"); nothing else is needed,
    # and refusing other codecs keeps codec lookup (which may import encodings modules) out of reach.
    if not isinstance(obj, str) or not isinstance(encoding, str) or encoding.replace("_", "-").lower() not in _LATIN1:
        raise pickle.UnpicklingError(
            f"_codecs.encode({type(obj).__name__}, {encoding!r}): only str -> latin1 is allowed"
        )
    return obj.encode("latin1")


_BUILTIN_NAMES = ("set frozenset bytearray complex slice range dict list tuple str int float bool bytes object").split()


def _allowed() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {}
    for core in ("numpy.core", "numpy._core"):
        allowed[(f"{core}.multiarray", "_reconstruct")] = _numpy_attr("multiarray", "_reconstruct")
        allowed[(f"{core}.multiarray", "scalar")] = _numpy_attr("multiarray", "scalar")
        allowed[(f"{core}.numeric", "_frombuffer")] = _numpy_attr("numeric", "_frombuffer")
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    for mod in ("builtins", "__builtin__"):
        for name in _BUILTIN_NAMES:
            if name == "object":
                continue  # object() is harmless but no numpy/container pickle needs it
            allowed[(mod, name)] = getattr(builtins, name)
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    allowed[("_codecs", "encode")] = _latin1_encode
    return allowed


ALLOWED_GLOBALS: dict[tuple[str, str], Any] = _allowed()


def _fresh(fn: types.FunctionType) -> types.FunctionType:
    def call(*args: Any, **kwargs: Any) -> Any:
        return fn(*args, **kwargs)

    return call


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str) -> None:
        # fix_imports=False: we map Python 2 names ourselves and never let pickle import anything.
        super().__init__(file, fix_imports=False, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        obj = ALLOWED_GLOBALS.get((module, name))
        if obj is None:
            raise UnsafePickleError(
                f"{self._source}: refusing to unpickle global {module}.{name} (only numpy arrays/scalars/"
                "dtypes and builtin containers are allowed). The file is not plain dataset metadata; "
                "do not load it unless you trust its origin (and then convert it to plain containers)."
            )
        if isinstance(obj, types.FunctionType):
            # A pickle can BUILD (setattr) on any object it names, e.g. overwrite a Python function's
            # __defaults__ process-wide. Hand out a throwaway wrapper so that only the copy changes.
            return _fresh(obj)
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refusing persistent id {pid!r} (not plain dataset metadata)")


def safe_loads(data: bytes, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with the allow-list; ``source`` names the data in errors."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data), source).load()
    except UnsafePickleError:
        raise
    except DatasetError:
        raise
    except Exception as exc:  # noqa: BLE001 - any decode failure becomes one clear error naming the file
        raise DatasetError(
            f"{source}: not a readable pickle ({type(exc).__name__}: {exc}); the file is truncated, corrupt "
            "or not a pickle. Re-download it."
        ) from exc


def safe_load(path: str | Path) -> Any:
    """Unpickle the file at ``path`` with the allow-list.

    Raises :class:`UnsafePickleError` (a :class:`~labelgen.adapters.DatasetError`) naming the file
    and the refused global, or :class:`~labelgen.adapters.DatasetError` when the file is missing or
    is not a valid pickle.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read pickle ({exc.strerror or exc})") from exc
    return safe_loads(data, str(path))
