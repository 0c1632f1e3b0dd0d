"""A restricted unpickler for dataset metadata (OpenScene / NAVSIM ``.pkl`` files).

Public: :func:`safe_load`, :func:`safe_loads`, :class:`UnsafePickleError`, :class:`PickleTooLargeError`,
:data:`ALLOWED_GLOBALS`, :func:`allocation_limit`.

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

**Allocation bound.** A few bytes of pickle can ask an allowed callable for gigabytes:
``bytearray(2**31 - 1)``, ``bytes(n)``, ``numpy.ndarray((10**10,))``, ``_reconstruct(ndarray,
(10**10,), ...)``, ``list(range(10**9))``, or the same large object copied by a constructor again
and again. Every allowed callable that can allocate is therefore wrapped (per load) and charges
the size it is about to allocate -- computed from its arguments *before* the call -- to a budget of
:func:`allocation_limit` bytes (16 MiB + 8 x the pickle's size: a real metadata pickle allocates
about its own size through them, mostly protocol-2 ``_codecs.encode`` bytes). Exceeding it raises
:class:`PickleTooLargeError` naming the file; nothing is allocated. Array data and strings that
are *in* the pickle need no callable and are bounded by the file itself; a counted opcode that
declares more bytes than the file holds (``BINBYTES8`` of 8 GiB in a 12-byte file) fails as
truncated without the memory being touched. ``numpy.ndarray`` is handed out as a callable guard
that only ``_reconstruct`` turns back into the real type (the only use in numpy's pickles).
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

__all__ = ["safe_load", "safe_loads", "UnsafePickleError", "PickleTooLargeError", "ALLOWED_GLOBALS", "allocation_limit"]

ALLOC_BASE_BYTES = 16 << 20  # what any pickle may allocate through allowed callables ...
ALLOC_PER_PICKLE_BYTE = 8  # ... plus this many bytes per byte of pickle


class UnsafePickleError(DatasetError, pickle.UnpicklingError):
    """The pickle names a global outside the allow-list; nothing it names was imported or called."""


class PickleTooLargeError(UnsafePickleError):
    """The pickle asks an allowed callable for more memory than its size allows (see the module docstring)."""


def allocation_limit(pickle_bytes: int) -> int:
    """Bytes a pickle of ``pickle_bytes`` bytes may allocate through the allowed callables."""
    return ALLOC_BASE_BYTES + ALLOC_PER_PICKLE_BYTE * int(pickle_bytes)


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
_RECONSTRUCT = _numpy_attr("multiarray", "_reconstruct")
_SCALAR = _numpy_attr("multiarray", "scalar")


def _fresh(fn: types.FunctionType) -> types.FunctionType:
    def call(*args: Any, **kwargs: Any) -> Any:
        return fn(*args, **kwargs)

    return call


class _Guarded:
    """An allowed callable behind the allocation budget; refuses attribute writes (BUILD)."""

    __slots__ = ("_fn", "_cost", "_budget", "_name")

    def __init__(self, fn: Any, cost: Any, budget: _Budget, name: str) -> None:
        object.__setattr__(self, "_fn", fn)
        object.__setattr__(self, "_cost", cost)
        object.__setattr__(self, "_budget", budget)
        object.__setattr__(self, "_name", name)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self._budget.charge(self._cost(*args, **kwargs), self._name)
        return self._fn(*args, **kwargs)

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError(f"cannot set {key!r} on the allowed global {self._name}")

    def __reduce__(self) -> Any:  # pragma: no cover - never pickled
        raise TypeError("not picklable")


class _Budget:
    def __init__(self, source: str, pickle_bytes: int) -> None:
        self.source = source
        self.pickle_bytes = pickle_bytes
        self.limit = allocation_limit(pickle_bytes)
        self.used = 0

    def charge(self, nbytes: int, what: str) -> None:
        self.used += int(nbytes)
        if self.used > self.limit:
            raise PickleTooLargeError(
                f"{self.source}: refusing to unpickle: {what}(...) would allocate {int(nbytes):,} bytes, "
                f"{self.used:,} in all, more than the {self.limit:,} bytes allowed for a {self.pickle_bytes:,}-byte "
                "pickle. The file is not plain dataset metadata (or is corrupt); re-download it."
            )


_HUGE = 1 << 62  # the cost of something whose size cannot even be computed


def _len(x: Any) -> int:
    """Length of a sized argument without materialising it (``len(range(10**20))`` overflows: huge)."""
    try:
        return len(x)
    except OverflowError:
        return _HUGE
    except TypeError:
        return 0  # an iterator or scalar: bounded by what the pickle itself holds


def _cost_bytes(x: Any = b"", *args: Any, **kwargs: Any) -> int:
    """``bytes(x)`` / ``bytearray(x)``: ``x`` zero bytes, or the length of a str (4 bytes per char
    at most) / buffer / iterable."""
    if isinstance(x, bool):
        return 1
    if isinstance(x, int):
        return max(int(x), 0)
    return 4 * _len(x) if isinstance(x, str) else _len(x)


def _cost_items(per_item: int) -> Any:
    def cost(x: Any = (), *args: Any, **kwargs: Any) -> int:
        n = _len(x) + len(kwargs)
        return per_item * n + (32 * n if isinstance(x, range) else 0)  # a range's ints are created too

    return cost


def _cost_str(x: Any = "", *args: Any, **kwargs: Any) -> int:
    if isinstance(x, (str, bytes, bytearray)):
        return 4 * len(x)
    if x is None or isinstance(x, (int, float, complex)):
        return 64
    return _HUGE  # str() of a container can be arbitrarily large; metadata pickles never do it


def _shape_count(shape: Any) -> int:
    """Elements of a numpy shape given as an int or a short tuple/list of ints; huge otherwise."""
    if isinstance(shape, bool):
        return _HUGE
    if isinstance(shape, int):
        return max(shape, 0)
    if isinstance(shape, (tuple, list)) and len(shape) <= 64 and all(isinstance(d, int) for d in shape):
        n = 1
        for d in shape:
            n *= max(d, 0)
        return n
    return _HUGE


def _itemsize(dtype: Any) -> int:
    try:
        return max(int(np.dtype(dtype).itemsize), 1)
    except Exception:  # noqa: BLE001 - numpy reports the bad dtype when the call runs
        return 1


def _cost_ndarray(shape: Any = (), dtype: Any = float, buffer: Any = None, *args: Any, **kwargs: Any) -> int:
    if buffer is not None or kwargs.get("buffer") is not None:
        return 0  # a view of a buffer the pickle already holds
    return _shape_count(kwargs.get("shape", shape)) * _itemsize(kwargs.get("dtype", dtype))


def _cost_scalar(dtype: Any = None, *args: Any, **kwargs: Any) -> int:
    return _itemsize(dtype)


def _cost_encode(obj: Any = "", *args: Any, **kwargs: Any) -> int:
    return _len(obj)


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, source: str, size: int) -> None:
        # fix_imports=False: we map Python 2 names ourselves and never let pickle import anything.
        super().__init__(file, fix_imports=False, encoding="latin1")
        self._source = source
        budget = _Budget(source, size)
        ndarray = _Guarded(np.ndarray, _cost_ndarray, budget, "numpy.ndarray")

        def reconstruct(subtype: Any, shape: Any, dtype: Any) -> Any:
            # numpy's ndarray pickles: _reconstruct(ndarray, (0,), b'b'), then BUILD with the data.
            return _RECONSTRUCT(np.ndarray if subtype is ndarray else subtype, shape, dtype)

        def cost_reconstruct(subtype: Any = None, shape: Any = (), dtype: Any = None, *a: Any, **k: Any) -> int:
            return _shape_count(shape) * _itemsize(dtype)

        guarded: dict[Any, Any] = {np.ndarray: ndarray}
        for fn, cost, name in (
            (bytes, _cost_bytes, "bytes"),
            (bytearray, _cost_bytes, "bytearray"),
            (list, _cost_items(8), "list"),
            (tuple, _cost_items(8), "tuple"),
            (set, _cost_items(32), "set"),
            (frozenset, _cost_items(32), "frozenset"),
            (dict, _cost_items(100), "dict"),
            (collections.OrderedDict, _cost_items(150), "collections.OrderedDict"),
            (str, _cost_str, "str"),
            (_latin1_encode, _cost_encode, "_codecs.encode"),
            (_RECONSTRUCT, cost_reconstruct, "numpy multiarray._reconstruct"),
            (_SCALAR, _cost_scalar, "numpy multiarray.scalar"),
        ):
            guarded[fn] = _Guarded(reconstruct if fn is _RECONSTRUCT else fn, cost, budget, name)
        self._guarded = guarded

    def find_class(self, module: str, name: str) -> Any:
        obj = ALLOWED_GLOBALS.get((module, name))
        if obj is None:
            raise UnsafePickleError(
                f"{self._source}: refusing to unpickle global {module}.{name} (only numpy arrays/scalars/"
                "dtypes and builtin containers are allowed). The file is not plain dataset metadata; "
                "do not load it unless you trust its origin (and then convert it to plain containers)."
            )
        if obj in self._guarded:  # may allocate: behind this load's budget (and refuses BUILD)
            return self._guarded[obj]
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
        return _RestrictedUnpickler(io.BytesIO(data), source, len(data)).load()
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
