"""Model spec: how to feed a local ONNX / TorchScript depth model and read its outputs.

Public: :class:`ModelSpec`, :class:`ModelSpecError`, :class:`ModelLoadError`, :func:`load_spec`,
:func:`spec_from_dict`, :func:`find_spec_file`, :func:`resolve_spec`, :func:`sha256_file`,
:func:`onnx_external_data_locations`, :func:`onnx_external_data_hashes`, :data:`SPEC_KEYS`.

A spec is a small TOML file, by default ``<weights stem>.toml`` next to the weights
(``depth_anything.onnx`` -> ``depth_anything.toml``). Every key is optional::

    input_size = [518, 518]            # fixed model input (H, W); or, for dynamic models:
    long_side = 518                    #   resize the long image side to this ...
    multiple_of = 14                   #   ... and round both sides to a multiple of this
    mean = [0.485, 0.456, 0.406]       # normalisation, applied after /255: (rgb - mean) / std
    std = [0.229, 0.224, 0.225]
    input_name = "pixel_values"        # which model input takes the image (default: the only one)
    output_names = ["depth", "mask"]   # depth output [, mask output]; one name = ignore any mask
    output_kind = "depth"              # or "disparity": depth = 1 / disp where disp > disparity_eps
    disparity_eps = 1e-6
    mask_threshold = 0.5               # a float mask output is valid where > threshold
    batch_size = 8

Without a spec the default contract applies: one (N, 3, H, W) float32 RGB input in [0, 1], output 0
depth (N, 1, H, W) or (N, H, W), optional output 1 a mask or its probability.
"""

from __future__ import annotations

import math
import mmap
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 only
    import tomli as tomllib

from labelgen.errors import LabelgenError
from labelgen.storage import file_sha256

__all__ = [
    "SPEC_KEYS",
    "ModelLoadError",
    "ModelSpec",
    "ModelSpecError",
    "find_spec_file",
    "load_spec",
    "onnx_external_data_hashes",
    "onnx_external_data_locations",
    "resolve_spec",
    "sha256_file",
    "spec_from_dict",
]

SPEC_KEYS = (
    "input_size",
    "long_side",
    "multiple_of",
    "mean",
    "std",
    "input_name",
    "output_names",
    "output_kind",
    "disparity_eps",
    "mask_threshold",
    "batch_size",
)
OUTPUT_KINDS = ("depth", "disparity")


class ModelSpecError(LabelgenError, ValueError):
    """The model description (the ``--model`` string, ``--device``, the batch size, a spec TOML file
    or dict) has an unknown key, a wrong type or an impossible value; names it and what is accepted."""


class ModelLoadError(LabelgenError, RuntimeError):
    """Weights are missing, unreadable or do not fit the spec. Fatal: the build cannot start."""


@dataclass(frozen=True)
class ModelSpec:
    """Effective preprocessing / output contract of one model (defaults = the default contract).

    ``input_size`` is (H, W) for fixed-size models; ``None`` means dynamic, sized by ``long_side``
    and ``multiple_of``. ``output_names`` is ``None`` (output 0 = depth, output 1 = mask if present)
    or a tuple ``(depth,)`` / ``(depth, mask)``. ``source`` only names the file in messages.
    """

    input_size: tuple[int, int] | None = None
    long_side: int = 518
    multiple_of: int = 14
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    input_name: str | None = None
    output_names: tuple[str, ...] | None = None
    output_kind: str = "depth"
    disparity_eps: float = 1e-6
    mask_threshold: float = 0.5
    batch_size: int | None = None
    source: str | None = field(default=None, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON dict of everything that changes the model's output (not ``batch_size``/``source``).

        Batch size is left out on purpose: batching gives the same labels, so it must not change
        the config hash of a build.
        """
        d = asdict(self)
        d.pop("source")
        d.pop("batch_size")
        for key in ("input_size", "mean", "std", "output_names"):
            if d[key] is not None:
                d[key] = list(d[key])
        return d

    def with_updates(self, **changes: Any) -> ModelSpec:
        """Copy with some fields replaced (used to record values resolved from the model)."""
        return replace(self, **changes)


def _where(source: str, key: str) -> str:
    return f"model spec {source}: key '{key}'"


def _is_number(v: Any) -> bool:
    # bool is an int subclass in Python; `mean = [true, ...]` is a typo, not a number.
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _positive_int(v: Any, source: str, key: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ModelSpecError(f"{_where(source, key)} must be a positive integer, got {v!r}")
    return int(v)


def _float(v: Any, source: str, key: str) -> float:
    if not _is_number(v) or not math.isfinite(float(v)):
        raise ModelSpecError(f"{_where(source, key)} must be a finite number, got {v!r}")
    return float(v)


def _triple(v: Any, source: str, key: str) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3 or not all(_is_number(x) for x in v):
        raise ModelSpecError(f"{_where(source, key)} must be a list of 3 numbers (R, G, B), got {v!r}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise ModelSpecError(f"{_where(source, key)} must be finite, got {v!r}")
    return out  # type: ignore[return-value]


def _name(v: Any, source: str, key: str) -> str:
    if not isinstance(v, str) or not v:
        raise ModelSpecError(f"{_where(source, key)} must be a non-empty string, got {v!r}")
    return v


def _output_names(v: Any, source: str) -> tuple[str, ...]:
    key = "output_names"
    if isinstance(v, dict):
        extra = set(v) - {"depth", "mask"}
        if extra or "depth" not in v:
            raise ModelSpecError(
                f"{_where(source, key)} as a table needs 'depth' and optionally 'mask', got keys {sorted(v)}"
            )
        names = [v["depth"]] + ([v["mask"]] if "mask" in v else [])
    elif isinstance(v, (list, tuple)) and 1 <= len(v) <= 2:
        names = list(v)
    else:
        raise ModelSpecError(
            f'{_where(source, key)} must be ["depth_output"] or ["depth_output", "mask_output"], got {v!r}'
        )
    return tuple(_name(n, source, key) for n in names)


def spec_from_dict(data: dict[str, Any], source: str = "<dict>") -> ModelSpec:
    """Validate a parsed spec (``source`` names the file in errors) and return a :class:`ModelSpec`."""
    if not isinstance(data, dict):
        raise ModelSpecError(f"model spec {source}: expected a table of keys, got {type(data).__name__}")
    unknown = sorted(set(data) - set(SPEC_KEYS))
    if unknown:
        raise ModelSpecError(
            f"model spec {source}: unknown key(s) {', '.join(repr(k) for k in unknown)}; known keys: {', '.join(SPEC_KEYS)}"
        )
    kw: dict[str, Any] = {"source": source}
    if "input_size" in data:
        v = data["input_size"]
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            raise ModelSpecError(f"{_where(source, 'input_size')} must be [H, W], got {v!r}")
        kw["input_size"] = (_positive_int(v[0], source, "input_size"), _positive_int(v[1], source, "input_size"))
        clash = [k for k in ("long_side", "multiple_of") if k in data]
        if clash:
            raise ModelSpecError(
                f"model spec {source}: give either 'input_size' (fixed) or 'long_side'/'multiple_of' (dynamic), "
                f"not both (found {', '.join(clash)})"
            )
    for key in ("long_side", "multiple_of", "batch_size"):
        if key in data:
            kw[key] = _positive_int(data[key], source, key)
    if kw.get("long_side", 518) < kw.get("multiple_of", 14):
        raise ModelSpecError(
            f"{_where(source, 'long_side')} ({kw.get('long_side', 518)}) must be >= multiple_of ({kw.get('multiple_of', 14)})"
        )
    for key in ("mean", "std"):
        if key in data:
            kw[key] = _triple(data[key], source, key)
    if "std" in kw and min(kw["std"]) <= 0:
        raise ModelSpecError(f"{_where(source, 'std')} must be > 0 in every channel, got {list(kw['std'])}")
    if "input_name" in data:
        kw["input_name"] = _name(data["input_name"], source, "input_name")
    if "output_names" in data:
        kw["output_names"] = _output_names(data["output_names"], source)
    if "output_kind" in data:
        v = data["output_kind"]
        if v not in OUTPUT_KINDS:
            raise ModelSpecError(f"{_where(source, 'output_kind')} must be one of {list(OUTPUT_KINDS)}, got {v!r}")
        kw["output_kind"] = v
    if "disparity_eps" in data:
        kw["disparity_eps"] = _float(data["disparity_eps"], source, "disparity_eps")
        if kw["disparity_eps"] < 0:
            raise ModelSpecError(f"{_where(source, 'disparity_eps')} must be >= 0, got {kw['disparity_eps']}")
    if "mask_threshold" in data:
        kw["mask_threshold"] = _float(data["mask_threshold"], source, "mask_threshold")
    return ModelSpec(**kw)


def load_spec(path: str | Path) -> ModelSpec:
    """Read and validate a TOML spec file."""
    path = Path(path)
    if not path.is_file():
        raise ModelSpecError(f"model spec {path} does not exist; pass an existing TOML file or no spec")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ModelSpecError(f"model spec {path} is not valid TOML: {e}") from e
    return spec_from_dict(data, source=str(path))


def find_spec_file(weights: str | Path) -> Path | None:
    """The default spec of a weights file: ``<stem>.toml`` in the same folder, if it exists."""
    candidate = Path(weights).with_suffix(".toml")
    return candidate if candidate.is_file() else None


def resolve_spec(weights: str | Path, spec: ModelSpec | dict | str | Path | None) -> ModelSpec:
    """The spec to use for ``weights``: an explicit one (object, dict or TOML path), else the sibling
    ``<stem>.toml``, else the default contract."""
    if isinstance(spec, ModelSpec):
        return spec
    if isinstance(spec, dict):
        return spec_from_dict(spec)
    if spec is not None:
        return load_spec(spec)
    found = find_spec_file(weights)
    return load_spec(found) if found is not None else ModelSpec()


sha256_file = file_sha256  # weights can be GBs: streamed in chunks


# --- ONNX external data, read without the onnx package ---------------------------------------------
#
# Models over 2 GB keep their weights in files beside the .onnx (TensorProto.external_data, key
# "location"), so the .onnx hash alone does not identify them. The model identity must not depend on
# whether the optional ``onnx`` package is installed, so the references are read here from the
# protobuf wire format directly. Only the messages that can hold a tensor are walked (field numbers
# from onnx.proto); every other field is skipped by its length without being decoded.

_LEN, _VARINT, _I64, _I32 = 2, 0, 1, 5
_EXTERNAL = 1  # TensorProto.DataLocation.EXTERNAL
# message -> {field number: message type of that (length-delimited) field} for the fields walked.
_ONNX_CHILDREN: dict[str, dict[int, str]] = {
    "model": {7: "graph", 20: "training", 25: "function"},  # graph, training_info, functions
    "training": {1: "graph", 2: "graph"},  # initialization, algorithm
    "graph": {1: "node", 5: "tensor", 15: "sparse"},  # node, initializer, sparse_initializer
    "node": {5: "attribute"},
    "function": {7: "node", 11: "attribute"},  # node, attribute_proto
    "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {1: "tensor", 2: "tensor"},  # values, indices
    "tensor": {13: "entry"},  # external_data (StringStringEntryProto)
    "entry": {},
}
_MAX_NESTING = 64


class _ProtoError(ValueError):
    pass


def _varint(buf: Any, pos: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _ProtoError("truncated or overlong varint")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def _walk(buf: Any, pos: int, end: int, kind: str, depth: int, found: set[str]) -> None:
    """Walk one message of ``kind`` in ``buf[pos:end]``, adding the external-data locations of its tensors."""
    if depth > _MAX_NESTING:
        raise _ProtoError("messages nested too deeply")
    children = _ONNX_CHILDREN[kind]
    location: str | None = None
    key = value = None
    data_location = 0
    while pos < end:
        tag, pos = _varint(buf, pos, end)
        field, wire = tag >> 3, tag & 7
        if wire == _VARINT:
            number, pos = _varint(buf, pos, end)
            if kind == "tensor" and field == 14:
                data_location = number
        elif wire == _I64:
            pos += 8
        elif wire == _I32:
            pos += 4
        elif wire == _LEN:
            size, pos = _varint(buf, pos, end)
            stop = pos + size
            if stop > end:
                raise _ProtoError("a field runs past the end of its message")
            if kind == "entry" and field in (1, 2):
                text = bytes(buf[pos:stop]).decode("utf-8", errors="strict")
                key, value = (text, value) if field == 1 else (key, text)
            elif field in children:
                if children[field] == "entry":
                    entry: set[str] = set()
                    _walk(buf, pos, stop, "entry", depth + 1, entry)
                    location = next(iter(entry), location)
                else:
                    _walk(buf, pos, stop, children[field], depth + 1, found)
            pos = stop
        else:  # groups (3, 4) are not used by ONNX; 6, 7 do not exist
            raise _ProtoError(f"unsupported wire type {wire} in field {field}")
        if pos > end:
            raise _ProtoError("a field runs past the end of its message")
    if kind == "entry" and key == "location" and value is not None:
        found.add(value)
    if kind == "tensor" and data_location == _EXTERNAL and location is not None:
        found.add(location)


def onnx_external_data_locations(path: str | Path) -> list[str]:
    """The external-data files (``location`` entries, relative to the model's folder) that the
    tensors of an ONNX model reference, sorted; ``[]`` for a model with all weights inline.

    Reads the protobuf wire format directly (graph and function initializers, sparse initializers,
    tensor attributes of nodes and every subgraph), so the answer is the same with or without the
    ``onnx`` package. The file is memory-mapped: inline weights are skipped, not read.
    """
    path = Path(path)
    found: set[str] = set()
    try:
        with open(path, "rb") as f:
            if f.seek(0, 2) == 0:
                raise _ProtoError("the file is empty")
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                _walk(buf, 0, len(buf), "model", 0, found)
    except (_ProtoError, UnicodeDecodeError) as e:
        raise ModelLoadError(
            f"{path}: not a readable ONNX model ({e}); the file may be truncated or not ONNX: re-export or re-copy it"
        ) from e
    return sorted(found)


def onnx_external_data_hashes(path: str | Path) -> dict[str, str]:
    """sha256 of every external-data file an ONNX model references (:func:`onnx_external_data_locations`)
    that exists beside it, keyed by its location; ``{}`` for a model with all weights inline."""
    path = Path(path)
    return {
        loc: sha256_file(path.parent / loc)
        for loc in onnx_external_data_locations(path)
        if (path.parent / loc).is_file()
    }
