"""Dataset adapters: one module per dataset, one registry, one explicit contract.

Public:

* :class:`Adapter` -- base class; subclasses define ``name``, ``description``, ``needs``, a frozen
  ``Options`` dataclass, :meth:`Adapter.scenes`, :meth:`Adapter.frames` and
  :meth:`Adapter._identity_files`; :meth:`Adapter.effective_options` and
  :meth:`Adapter.data_identity` come with the base class.
* :func:`open_adapter` -- the one way to construct an adapter from a name and raw options.
* :func:`make_options`, :func:`has_option`, :func:`describe_options`, :func:`option` -- typed
  adapter options (from CLI strings / JSON values to the ``Options`` dataclass, and back).
* :func:`register`, :func:`get_adapter`, :func:`available`, :func:`dataset_names` -- the registry.
* :class:`DatasetError`, :class:`IdentityDigest`, :func:`file_sha256`, :func:`cache_dir`,
  :func:`resolve_inside`, :func:`parse_stride`.

An adapter turns a dataset folder into :class:`labelgen.types.Scene` ids and
:class:`labelgen.types.Frame` objects subsampled to ``rate_hz`` (default 2 Hz, see
:mod:`labelgen.adapters.sampling`) in labelgen's conventions (OpenCV camera frame,
``Camera.T_world_ego`` at the camera timestamp, ``Frame.T_world_ego`` at the LiDAR/keyframe
timestamp, LiDAR in the world frame). Dataset quirks never leak past the adapter. Adapter modules
are imported lazily (the registry knows their module path) so ``labelgen datasets`` stays fast.
``docs/adding-a-dataset.md`` describes the contract for new adapters.

Options: each adapter class has ``Options``, a frozen dataclass whose fields are declared with
:func:`option` (type annotation, default, help text, optional ``min``/``choices``). Supported field
types: ``int``, ``float``, ``bool``, ``str``, ``Literal["a", "b"]``, ``tuple[int, ...]``,
``tuple[str, ...]`` and any of them ``| None``. :func:`make_options` converts raw values (CLI
strings such as ``"5"``, ``"true"``, ``"1,2"`` or JSON values) to those types and refuses unknown
keys and bad values with a one-line :class:`DatasetError`; ``stride`` and ``rate_hz`` given together are
refused too. Geometry read from the files is validated with :mod:`labelgen.adapters.validate`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
import types
import typing
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

from labelgen.errors import DatasetError
from labelgen.types import Frame, Scene

__all__ = [
    "Adapter",
    "DatasetError",
    "IdentityDigest",
    "open_adapter",
    "make_options",
    "has_option",
    "describe_options",
    "option",
    "register",
    "get_adapter",
    "available",
    "dataset_names",
    "resolve_inside",
    "parse_stride",
    "file_sha256",
    "cache_dir",
]


# ------------------------------------------------------------------------------------------------
# Options


def option(default: Any, help: str, *, min: float | None = None, choices: tuple | None = None) -> Any:
    """An ``Options`` field: ``default`` (immutable: use tuples, not lists), one line of ``help``,
    optional lower bound ``min`` (numbers) and ``choices`` (str values or tuple elements; matched
    case-insensitively and stored in the spelling given here)."""
    meta: dict[str, Any] = {"help": help}
    if min is not None:
        meta["min"] = min
    if choices is not None:
        meta["choices"] = tuple(choices)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class _NoOptions:
    """Options of an adapter that has none."""


_NONE_WORDS = ("none", "null")
_TRUE_WORDS = ("true", "1", "yes", "on")
_FALSE_WORDS = ("false", "0", "no", "off")


class _BadValue(ValueError):
    """A raw option value that does not convert; the message says what was expected."""


def _type_hints(options_cls: type) -> dict[str, Any]:
    return typing.get_type_hints(options_cls)


def _split_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"option type {tp} is not supported (only X | None unions)")
    return tp, False


def _describe_type(tp: Any, meta: Mapping[str, Any]) -> str:
    """Short type string for listings: ``int``, ``list[str]``, ``devkit|pykitti``, ``int | None``."""
    base, optional = _split_optional(tp)
    origin = typing.get_origin(base)
    if origin is Literal:
        text = "|".join(str(a) for a in typing.get_args(base))
    elif origin is tuple:
        (elem,) = [a for a in typing.get_args(base) if a is not Ellipsis]
        text = f"list[{elem.__name__}]"
        if "choices" in meta:
            text += f" of {'|'.join(str(c) for c in meta['choices'])}"
    else:
        text = base.__name__
        if "choices" in meta:
            text = "|".join(str(c) for c in meta["choices"])
        elif "min" in meta:
            text += f" >= {meta['min']:g}"
    return f"{text} or none" if optional else text


def _expected(tp: Any, meta: Mapping[str, Any]) -> str:
    """What a value of this option must be, for error messages."""
    base, optional = _split_optional(tp)
    origin = typing.get_origin(base)
    lo = meta.get("min")
    if origin is Literal or "choices" in meta and origin is not tuple:
        values = typing.get_args(base) if origin is Literal else meta["choices"]
        text = f"one of {', '.join(repr(v) for v in values)}"
    elif origin is tuple:
        (elem,) = [a for a in typing.get_args(base) if a is not Ellipsis]
        what = "integers" if elem is int else "names"
        text = f"a list of {what} (JSON list or comma-separated)"
        if "choices" in meta:
            text += f" from {', '.join(str(c) for c in meta['choices'])}"
    elif base is int:
        text = "a positive integer" if lo == 1 else "an integer" + (f" >= {lo:g}" if lo is not None else "")
    elif base is float:
        text = "a number" + (f" >= {lo:g}" if lo is not None else "")
    elif base is bool:
        text = "true or false"
    else:
        text = "a string"
    return f"{text} (or none)" if optional else text


def _scalar(elem: Any, raw: Any, meta: Mapping[str, Any]) -> Any:
    """One value of type ``elem`` (int/float/bool/str) from a raw CLI string or JSON value."""
    if elem is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, int) and raw in (0, 1):
            return bool(raw)
        if isinstance(raw, str) and raw.strip().lower() in _TRUE_WORDS + _FALSE_WORDS:
            return raw.strip().lower() in _TRUE_WORDS
        raise _BadValue
    if elem is int:
        if isinstance(raw, bool):
            raise _BadValue
        if isinstance(raw, int):
            value = raw
        elif isinstance(raw, str):
            try:
                value = int(raw.strip())
            except ValueError:
                raise _BadValue from None
        else:  # floats (2.5, and 5.0 too: a stride is a count, not a measurement)
            raise _BadValue
    elif elem is float:
        if isinstance(raw, bool):
            raise _BadValue
        if isinstance(raw, (int, float)):
            value = float(raw)
        elif isinstance(raw, str):
            try:
                value = float(raw.strip())
            except ValueError:
                raise _BadValue from None
        else:
            raise _BadValue
        if value != value:  # NaN
            raise _BadValue
    elif elem is str:
        if isinstance(raw, bool) or not isinstance(raw, (str, int, float)):
            raise _BadValue
        value = str(raw).strip()
    else:  # pragma: no cover - guarded by _check_options_class
        raise TypeError(f"unsupported option element type {elem}")
    if "min" in meta and value < meta["min"]:
        raise _BadValue
    if "choices" in meta:
        by_key = {str(c).lower(): c for c in meta["choices"]}
        key = str(value).lower()
        if key not in by_key:
            raise _BadValue
        value = by_key[key]
    return value


def _convert(tp: Any, meta: Mapping[str, Any], raw: Any) -> Any:
    """``raw`` converted to the option type ``tp`` (raises :class:`_BadValue`)."""
    base, optional = _split_optional(tp)
    if raw is None or (optional and isinstance(raw, str) and raw.strip().lower() in (*_NONE_WORDS, "")):
        if optional:
            return None
        raise _BadValue
    origin = typing.get_origin(base)
    if origin is Literal:
        allowed = typing.get_args(base)
        by_key = {str(a).lower(): a for a in allowed}
        if not isinstance(raw, str) or raw.strip().lower() not in by_key:
            raise _BadValue
        return by_key[raw.strip().lower()]
    if origin is tuple:
        (elem,) = [a for a in typing.get_args(base) if a is not Ellipsis]
        if isinstance(raw, str):
            text = raw.strip()
            if text.startswith("["):  # a JSON list that reached us as a string
                try:
                    raw = json.loads(text)
                except ValueError:
                    raise _BadValue from None
            else:
                raw = [part for part in (p.strip() for p in text.split(",")) if part]
        elif not isinstance(raw, (list, tuple)):
            raw = [raw]  # a single JSON scalar: returns=1
        items = tuple(_scalar(elem, item, meta) for item in raw)
        if not items:
            raise _BadValue
        return items
    return _scalar(base, raw, meta)


def _options_class(cls_or_name: type[Adapter] | str) -> tuple[str, type]:
    cls = get_adapter(cls_or_name) if isinstance(cls_or_name, str) else cls_or_name
    return cls.name, cls.Options


def _fields(options_cls: type) -> list[tuple[dataclasses.Field, Any]]:
    hints = _type_hints(options_cls)
    return [(f, hints[f.name]) for f in dataclasses.fields(options_cls)]


def _known_list(options_cls: type) -> str:
    parts = [
        f"{f.name} ({_describe_type(tp, f.metadata)}, default {_jsonable(f.default)!r})"
        for f, tp in _fields(options_cls)
    ]
    return "; ".join(parts) if parts else "none"


def make_options(cls_or_name: type[Adapter] | str, raw: Mapping[str, Any] | None = None) -> Any:
    """The adapter's ``Options`` from raw values (CLI strings or JSON values), defaults for the rest.

    Raises :class:`DatasetError` for an unknown key (listing the known options with their types and
    defaults) or a value that does not convert (``nuscenes option sweeps='abc': expected an
    integer >= 0``).
    """
    dataset, options_cls = _options_class(cls_or_name)
    raw = dict(raw or {})
    known = {f.name: (f, tp) for f, tp in _fields(options_cls)}
    unknown = sorted(k for k in raw if k not in known)
    if unknown:
        what = ", ".join(repr(k) for k in unknown)
        raise DatasetError(
            f"{dataset} has no option {what}; known options: {_known_list(options_cls)} (see `labelgen datasets`)"
        )
    values = {}
    for key, value in raw.items():
        f, tp = known[key]
        try:
            values[key] = _convert(tp, f.metadata, value)
        except _BadValue:
            raise DatasetError(f"{dataset} option {key}={value!r}: expected {_expected(tp, f.metadata)}") from None
    for a, b in _EXCLUSIVE_OPTIONS:
        if values.get(a) is not None and b in values:
            raise DatasetError(
                f"{dataset} options {a}={raw[a]!r} and {b}={raw[b]!r} exclude each other; give only one "
                f"(see `labelgen datasets`)"
            )
    return options_cls(**values)


# Pairs of options that must not both be given explicitly (the first one not None): ``stride``
# (every stride-th native frame, kept for compatibility) and ``rate_hz`` (subsampling by time).
_EXCLUSIVE_OPTIONS: tuple[tuple[str, str], ...] = (("stride", "rate_hz"),)
DEFAULT_RATE_HZ = 2.0  # DVGT's label rate (the rate_hz option's default, labelgen.adapters.sampling)


def check_exclusive(dataset: str, options: Any) -> None:
    """Refuse ``stride`` given together with a non-default ``rate_hz`` (an ``Options`` built directly;
    :func:`make_options` also refuses both keys given explicitly)."""
    stride = getattr(options, "stride", None)
    rate = getattr(options, "rate_hz", DEFAULT_RATE_HZ)
    if stride is not None and rate != DEFAULT_RATE_HZ:
        raise DatasetError(
            f"{dataset} options stride={stride} and rate_hz={rate:g} exclude each other; give one "
            "(rate_hz subsamples by time, stride keeps every stride-th native frame)"
        )


def _check_options(dataset: str, options: Any) -> None:
    """Re-validate an ``Options`` instance built directly (not through :func:`make_options`)."""
    for f, tp in _fields(type(options)):
        value = getattr(options, f.name)
        try:
            _convert(tp, f.metadata, value)
        except _BadValue:
            raise DatasetError(f"{dataset} option {f.name}={value!r}: expected {_expected(tp, f.metadata)}") from None


def has_option(cls_or_name: type[Adapter] | str, name: str) -> bool:
    """Whether the adapter has the option ``name`` (e.g. only nuScenes aggregates ``sweeps``)."""
    _, options_cls = _options_class(cls_or_name)
    return name in {f.name for f in dataclasses.fields(options_cls)}


def describe_options(cls_or_name: type[Adapter] | str) -> list[tuple[str, str, Any, str]]:
    """``(name, type, default, help)`` of each option, in declaration order; defaults JSON-able."""
    _, options_cls = _options_class(cls_or_name)
    return [
        (f.name, _describe_type(tp, f.metadata), _jsonable(f.default), str(f.metadata.get("help", "")))
        for f, tp in _fields(options_cls)
    ]


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    return value


def parse_stride(dataset: str, stride: object) -> int:
    """The ``stride`` option (keep every stride-th native frame; 5 turns 10 Hz into 2 Hz) as a
    positive int, or a :class:`DatasetError` saying what to pass (the rule of :func:`make_options`
    for ``option(5, ..., min=1)`` int fields)."""
    try:
        return _scalar(int, stride, {"min": 1})
    except _BadValue:
        raise DatasetError(
            f"{dataset} option stride={stride!r}: expected a positive integer (5 = 10 Hz -> 2 Hz)"
        ) from None


# ------------------------------------------------------------------------------------------------
# Data identity


class IdentityDigest:
    """sha256 over a dataset's index/table/calibration files, independent of where the root lies.

    Entries are keyed by the path relative to ``root`` (POSIX), so moving or copying the dataset
    keeps the digest; editing, adding or removing a hashed file changes it. ``add_content`` hashes
    a file's bytes (tables, calibration); ``add_listing`` records only name and size (sensor files,
    which are never read for this); ``add_value`` records any other JSON-able fact.

    The sha256 of files of at least ``cache_min_bytes`` is cached on disk
    (``cache_dir()/identity-sha256.json``, by absolute path, size and mtime), so large tables are
    hashed once per machine, not once per build; moving the root only costs one re-hash.
    """

    cache_min_bytes: ClassVar[int] = 1 << 20
    cache_name: ClassVar[str] = "identity-sha256.json"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._root_resolved = self.root.resolve()
        self._entries: dict[str, str] = {}
        self._cache: dict[str, dict[str, Any]] | None = None
        self._cache_dirty = False
        self.bytes_hashed = 0

    def _rel(self, path: str | Path) -> str:
        p = Path(path)
        for base, candidate in ((self._root_resolved, p.resolve()), (self.root, p)):
            try:
                return candidate.relative_to(base).as_posix()
            except ValueError:
                continue
        return f"<outside the root>/{p.name}"  # never an absolute path: the digest must survive a move

    def add_content(self, path: str | Path, sha256: str | None = None) -> None:
        """Hash the bytes of ``path`` (or use a known ``sha256``); a missing file is recorded as such."""
        self._entries[f"content:{self._rel(path)}"] = sha256 if sha256 is not None else self._sha256(Path(path))

    def add_listing(self, path: str | Path) -> None:
        """Record the name and size of ``path`` (not its bytes)."""
        try:
            size = str(Path(path).stat().st_size)
        except FileNotFoundError:
            size = "missing"
        self._entries[f"size:{self._rel(path)}"] = size

    def add_value(self, key: str, value: Any) -> None:
        """Record any JSON-able fact that identifies the data."""
        self._entries[f"value:{key}"] = json.dumps(value, sort_keys=True, default=str)

    @property
    def files(self) -> int:
        """Number of files recorded (by content or by listing)."""
        return len({k.split(":", 1)[1] for k in self._entries if not k.startswith("value:")})

    def hexdigest(self) -> str:
        """The digest of everything added (order-independent); saves the sha256 cache if it grew."""
        if self._cache_dirty:
            self._save_cache()
        h = hashlib.sha256()
        for key in sorted(self._entries):
            h.update(f"{key}\0{self._entries[key]}\n".encode())
        return h.hexdigest()

    # -- the on-disk sha256 cache ------------------------------------------------------------

    def _sha256(self, path: Path) -> str:
        try:
            st = path.stat()
        except FileNotFoundError:
            return "missing"
        if st.st_size < self.cache_min_bytes:
            self.bytes_hashed += st.st_size
            return file_sha256(path)
        cache = self._load_cache()
        key = str(path.resolve())
        hit = cache.get(key)
        if hit and hit.get("size") == st.st_size and hit.get("mtime_ns") == st.st_mtime_ns:
            return str(hit["sha256"])
        digest = file_sha256(path)
        self.bytes_hashed += st.st_size
        cache[key] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
        self._cache_dirty = True
        return digest

    def _load_cache(self) -> dict[str, dict[str, Any]]:
        if self._cache is None:
            try:
                data = json.loads((cache_dir() / self.cache_name).read_text())
                self._cache = data if isinstance(data, dict) else {}
            except (OSError, ValueError):
                self._cache = {}
        return self._cache

    def _save_cache(self) -> None:
        path = cache_dir() / self.cache_name
        try:  # merge with what other processes wrote meanwhile; last writer wins per file
            on_disk = json.loads(path.read_text())
        except (OSError, ValueError):
            on_disk = {}
        merged = {**(on_disk if isinstance(on_disk, dict) else {}), **(self._cache or {})}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            tmp.write_text(json.dumps(merged, sort_keys=True))
            os.replace(tmp, path)
        except OSError:  # a read-only home is not an error: the digests are recomputed next time
            pass
        self._cache_dirty = False


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def cache_dir() -> Path:
    """Folder for adapters' on-disk caches: ``LABELGEN_CACHE_DIR``, default ``~/.cache/labelgen``."""
    return Path(os.environ.get("LABELGEN_CACHE_DIR") or Path.home() / ".cache" / "labelgen")


# ------------------------------------------------------------------------------------------------
# The adapter base class


class Adapter(ABC):
    """Base class of dataset adapters.

    Subclasses set ``name`` (registry key), ``description`` (one line: what the dataset is),
    ``needs`` (one line: which folders/files the root must contain) and ``Options`` (a frozen
    dataclass of :func:`option` fields), take ``root`` plus optional ``version``/``split`` and an
    ``Options`` instance (build them with :func:`open_adapter` / :func:`make_options`), list scenes
    cheaply (never reading sensor data) and name the files that identify the data in
    :meth:`_identity_files`.
    """

    name: ClassVar[str]
    description: ClassVar[str] = ""
    needs: ClassVar[str] = ""
    Options: ClassVar[type] = _NoOptions

    def __init__(
        self, root: str | Path, version: str | None = None, split: str | None = None, options: Any = None
    ) -> None:
        self.root = Path(root)
        self.version = version
        self.split = split
        if options is None:
            options = self.Options()
        elif not isinstance(options, self.Options):
            raise TypeError(
                f"{type(self).__name__} takes options={type(self).__name__}.Options(...), got "
                f"{type(options).__name__}; use labelgen.adapters.open_adapter(name, root, options={{...}}) "
                "for raw values"
            )
        _check_options(self.name, options)
        check_exclusive(self.name, options)
        self.options = options
        self._identity: dict[str, Any] | None = None
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset root does not exist or is not a folder")

    @abstractmethod
    def scenes(self) -> list[Scene]:
        """All scenes of the dataset (version/split), in a stable order."""

    @abstractmethod
    def frames(self, scene_id: str) -> Iterator[Frame]:
        """The 2 Hz frames of one scene, in time order."""

    def effective_options(self) -> dict[str, Any]:
        """Every option with defaults applied, as JSON-able values (tuples become lists)."""
        return {f.name: _jsonable(getattr(self.options, f.name)) for f in dataclasses.fields(self.options)}

    def data_identity(self) -> dict[str, Any]:
        """What identifies the data: ``{"dataset", "sha256", "files"}``, where ``sha256`` digests the
        dataset's index/table/calibration files (content) and sensor file listings (names and
        sizes) relative to the root, so it survives moving the root and changes when those files
        change. Computed once per adapter instance."""
        if self._identity is None:
            digest = IdentityDigest(self.root)
            self._identity_files(digest)
            self._identity = {"dataset": self.name, "sha256": digest.hexdigest(), "files": digest.files}
        return dict(self._identity)

    @abstractmethod
    def _identity_files(self, digest: IdentityDigest) -> None:
        """Add the files that identify the data to ``digest`` (cheap: tables and calibration by
        content, sensor files by name and size; never all sensor data)."""


# ------------------------------------------------------------------------------------------------
# The registry: one entry per dataset name, the module imported on first use


@dataclass
class _Entry:
    module: str  # where the class is defined (decorated with @register)
    cls: type[Adapter] | None = None  # set when the module is imported


_REGISTRY: dict[str, _Entry] = {
    "nuscenes": _Entry("labelgen.adapters.nuscenes"),
    "kitti": _Entry("labelgen.adapters.kitti"),
    "ddad": _Entry("labelgen.adapters.ddad"),
    "waymo": _Entry("labelgen.adapters.waymo"),
    "openscene": _Entry("labelgen.adapters.openscene"),
}


def _check_options_class(cls: type[Adapter]) -> None:
    options_cls = cls.Options
    if not (dataclasses.is_dataclass(options_cls) and options_cls.__dataclass_params__.frozen):  # type: ignore[attr-defined]
        raise TypeError(f"{cls.__name__}.Options must be a frozen dataclass")
    for f, tp in _fields(options_cls):
        if f.default is dataclasses.MISSING or "help" not in f.metadata:
            raise TypeError(f"{cls.__name__}.Options.{f.name} needs a default and help: use option(default, help)")
        base, _ = _split_optional(tp)
        origin = typing.get_origin(base)
        if origin is tuple:
            elems = [a for a in typing.get_args(base) if a is not Ellipsis]
            ok = len(elems) == 1 and elems[0] in (int, str)
        else:
            ok = origin is Literal or base in (int, float, bool, str)
        if not ok:
            raise TypeError(f"{cls.__name__}.Options.{f.name}: type {tp} is not a supported option type")


def register(cls: type[Adapter]) -> type[Adapter]:
    """Class decorator adding an adapter to the registry under ``cls.name`` (checks its Options)."""
    _check_options_class(cls)
    entry = _REGISTRY.setdefault(cls.name, _Entry(cls.__module__))
    entry.cls = cls
    return cls


def get_adapter(name: str) -> type[Adapter]:
    """The adapter class registered as ``name`` (importing its module on first use)."""
    entry = _REGISTRY.get(name)
    if entry is None:
        raise DatasetError(f"unknown dataset {name!r}; known: {', '.join(dataset_names())}")
    if entry.cls is None:
        importlib.import_module(entry.module)
        if entry.cls is None:
            raise DatasetError(f"module {entry.module} does not register an adapter named {name!r}")
    return entry.cls


def dataset_names() -> list[str]:
    """Names of all registered adapters, without importing their modules."""
    return list(_REGISTRY)


def available() -> list[str]:
    """Names of all adapters that can be imported (their dependencies are installed)."""
    names = []
    for name in _REGISTRY:
        try:
            get_adapter(name)
        except ImportError:
            continue
        names.append(name)
    return names


def open_adapter(
    name: str,
    root: str | Path,
    version: str | None = None,
    split: str | None = None,
    options: Mapping[str, Any] | Any | None = None,
) -> Adapter:
    """Construct the adapter ``name`` on ``root``: raw ``options`` (CLI strings / JSON values) are
    converted with :func:`make_options`; an ``Options`` instance is used as is."""
    cls = get_adapter(name)
    opts = options if isinstance(options, cls.Options) else make_options(cls, options or {})
    return cls(root, version=version, split=split, options=opts)


def resolve_inside(root: Path, relative: str, what: str = "file") -> Path:
    """``root / relative`` resolved, refusing paths that escape ``root`` (e.g. ``../../etc``)."""
    root_r = root.resolve()
    path = (root_r / relative).resolve()
    if path != root_r and root_r not in path.parents:
        raise DatasetError(f"{what} path {relative!r} escapes the dataset root {root}; refusing to read it")
    return path
