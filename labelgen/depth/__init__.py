"""Depth model runners. Use :func:`load_model` to open a model from a spec string.

Public: :func:`load_model`, :func:`model_fingerprint`, :func:`model_identity_key`, :data:`MODEL_FORMS`, and re-exports
:class:`DepthInput`, :class:`DepthOutput`, :class:`DepthModel`, :class:`DepthModelError`,
:class:`ModelSpec`, :class:`ModelSpecError`, :class:`ModelLoadError`.

Backends are imported lazily, so ``import labelgen.depth`` stays cheap (no torch / onnxruntime).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from labelgen.depth.base import DepthInput, DepthModel, DepthModelError, DepthOutput
from labelgen.depth.spec import ModelLoadError, ModelSpec, ModelSpecError

__all__ = [
    "MODEL_FORMS",
    "DepthInput",
    "DepthModel",
    "DepthModelError",
    "DepthOutput",
    "ModelLoadError",
    "ModelSpec",
    "ModelSpecError",
    "load_model",
    "model_fingerprint",
    "model_identity_key",
]

MODEL_FORMS = (
    "sim  (simulated model for the synthetic world; needs dataset_root)",
    "onnx:PATH  or  PATH.onnx",
    "torchscript:PATH  or  PATH.pt / .pth / .ts / .torchscript",
    "moge:PATH  (MoGe-2 checkpoint; needs the moge package)",
    "python:package.module:factory  (a Python DepthModel factory)",
)
_TORCHSCRIPT_SUFFIXES = (".pt", ".pth", ".ts", ".torchscript")


def _forms() -> str:
    return "; ".join(MODEL_FORMS)


def load_model(
    model: str,
    *,
    dataset_root: str | None = None,
    model_spec: str | None = None,
    batch_size: int | None = None,
    device: str = "auto",
) -> DepthModel:
    """Open the depth model named by ``model`` (see :data:`MODEL_FORMS`).

    ``model_spec``: TOML spec path for onnx/torchscript (default: ``<weights stem>.toml`` if present).
    ``batch_size``: overrides the spec's / backend's default. ``device``: "auto" (GPU if available),
    "cpu" or "cuda". ``moge:PATH`` calls ``labelgen.depth.moge.MoGeModel(PATH, device=..., [batch_size=...])``.
    """
    if not isinstance(model, str) or not model.strip():
        raise ModelSpecError(f"--model must be a non-empty string; accepted forms: {_forms()}")
    model = model.strip()
    prefix, sep, rest = model.partition(":")
    # Only a word of 2+ letters before ':' is a scheme; "C:\\x.onnx" and "/data/a:b/x.onnx" are paths.
    scheme = prefix.lower() if sep and re.fullmatch(r"[A-Za-z][A-Za-z0-9_+-]+", prefix) else ""

    if model.lower() == "sim":
        if model_spec is not None:
            raise ModelSpecError("model 'sim' takes no model spec; drop --model-spec")
        if dataset_root is None:
            raise ModelSpecError(
                "model 'sim' needs the dataset root (it reads the synthetic world's ground truth); pass --root"
            )
        try:
            from labelgen.depth.sim import SimModel
        except ImportError as e:
            raise ModelLoadError(f"model 'sim' is not available in this install ({e})") from e

        return SimModel(dataset_root) if batch_size is None else SimModel(dataset_root, batch_size=batch_size)

    if scheme == "python":
        return _load_python_model(
            rest, model, dataset_root=dataset_root, model_spec=model_spec, batch_size=batch_size, device=device
        )

    if scheme in ("onnx", "torchscript", "moge"):
        if not rest:
            raise ModelSpecError(f"--model {model!r} is missing the path after '{scheme}:'; accepted forms: {_forms()}")
        path = rest
    elif scheme == "":  # a plain path: dispatch on the suffix
        path = model
        suffix = Path(path).suffix.lower()
        if suffix == ".onnx":
            scheme = "onnx"
        elif suffix in _TORCHSCRIPT_SUFFIXES:
            scheme = "torchscript"
        else:
            raise ModelSpecError(
                f"--model {model!r}: cannot tell the backend from the name; accepted forms: {_forms()}"
            )
    else:
        raise ModelSpecError(f"--model {model!r}: unknown scheme '{scheme}:'; accepted forms: {_forms()}")

    if scheme == "onnx":
        from labelgen.depth.onnx_backend import OnnxDepthModel

        return OnnxDepthModel(path, spec=model_spec, batch_size=batch_size, device=device)
    if scheme == "torchscript":
        from labelgen.depth.torchscript_backend import TorchScriptDepthModel

        return TorchScriptDepthModel(path, spec=model_spec, batch_size=batch_size, device=device)

    if model_spec is not None:
        raise ModelSpecError("moge models take no model spec (MoGe's preprocessing is fixed); drop --model-spec")
    try:
        from labelgen.depth.moge import MoGeModel
    except ImportError as e:
        raise ModelLoadError(
            f"--model {model!r}: the MoGe backend is not available ({e}); it needs labelgen.depth.moge and the "
            "moge package (pip install dlr-moge). Use an onnx:/torchscript: export of the model instead."
        ) from e
    kwargs: dict[str, Any] = {"device": device}
    if batch_size is not None:
        kwargs["batch_size"] = batch_size
    return MoGeModel(path, **kwargs)


def _parse(model: str) -> tuple[str, str]:
    """(scheme, path-or-target) of a model string, as :func:`load_model` reads it."""
    model = model.strip()
    if model.lower() == "sim":
        return "sim", ""
    prefix, sep, rest = model.partition(":")
    scheme = prefix.lower() if sep and re.fullmatch(r"[A-Za-z][A-Za-z0-9_+-]+", prefix) else ""
    if scheme:
        return scheme, rest
    suffix = Path(model).suffix.lower()
    if suffix == ".onnx":
        return "onnx", model
    if suffix in _TORCHSCRIPT_SUFFIXES:
        return "torchscript", model
    return "", model


def model_fingerprint(
    model: str, *, dataset_root: str | None = None, model_spec: str | None = None, load: Any = None
) -> dict[str, Any]:
    """What identifies a model's outputs, computed from its files without constructing the runtime.

    * onnx / torchscript / moge: backend, weights file name and sha256, the spec as written (the
      explicit ``model_spec`` or the sibling ``<stem>.toml``), and the sha256 of ONNX external-data
      files (read from the model's protobuf, so the same whether or not ``onnx`` is installed);
    * sim: backend, seed and a digest of the synthetic world's truth listing;
    * ``python:module:factory``: ``factory.identity(dataset_root=, model_spec=)`` when the factory
      has an ``identity`` attribute (a callable that must not load the model), otherwise the
      identity of the loaded model (``load()`` is called, e.g. ``lambda: load_model(...)``).

    Used for the label hash, so changing the weights or the spec rebuilds and moving them does not.
    """
    import hashlib

    from labelgen.depth.spec import onnx_external_data_hashes, resolve_spec, sha256_file

    scheme, rest = _parse(model)
    if scheme == "sim":
        truth = Path(dataset_root or ".") / "truth"
        listing = sorted((p.name, p.stat().st_size) for p in truth.glob("*")) if truth.is_dir() else []
        digest = hashlib.sha256(json.dumps(listing).encode()).hexdigest()
        return {"backend": "sim", "seed": 0, "truth": digest}
    if scheme == "python":
        module_name, _, attr = rest.rpartition(":")
        import importlib

        try:
            factory = getattr(importlib.import_module(module_name), attr, None)
        except ImportError as e:
            raise ModelLoadError(f"--model {model!r}: cannot import module {module_name!r} ({e})") from e
        ident = getattr(factory, "identity", None)
        if callable(ident):
            out = ident(dataset_root=dataset_root, model_spec=model_spec)
        else:
            if load is None:
                raise ModelLoadError(f"--model {model!r}: no identity() on the factory and no loader given")
            out = load().identity
        return json.loads(model_identity_key(dict(out)))
    if scheme not in ("onnx", "torchscript", "moge"):
        raise ValueError(f"--model {model!r}: cannot tell the backend from the name; accepted forms: {_forms()}")
    path = Path(rest)
    if not path.is_file():
        raise ModelLoadError(f"{path}: {scheme} weights file not found; check the --model path")
    out: dict[str, Any] = {"backend": scheme, "file": path.name, "sha256": sha256_file(path)}
    if scheme != "moge":
        out["spec"] = resolve_spec(path, model_spec).to_dict()
        out["spec"].pop("source", None)
    if scheme == "onnx":
        ext = onnx_external_data_hashes(path)
        if ext:
            out["external_data"] = ext
    return out


def _load_python_model(target: str, model: str, **kwargs: Any) -> DepthModel:
    """``python:package.module:factory``: import the module and call ``factory(dataset_root=,
    model_spec=, batch_size=, device=)``; it must return an object with ``predict`` and an
    ``identity`` dict (a user-supplied DepthModel, e.g. a test model or an in-house network)."""
    import importlib

    module_name, sep, attr = target.rpartition(":")
    if not sep or not module_name or not attr:
        raise ModelSpecError(
            f"--model {model!r}: expected python:package.module:factory (a callable returning a DepthModel)"
        )
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ModelLoadError(
            f"--model {model!r}: cannot import module {module_name!r} ({e}); is it on PYTHONPATH?"
        ) from e
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ModelLoadError(f"--model {model!r}: module {module_name!r} has no callable {attr!r}")
    obj = factory(**kwargs)
    identity = getattr(obj, "identity", None)
    if not callable(getattr(obj, "predict", None)) or not isinstance(identity, dict) or "backend" not in identity:
        raise ModelLoadError(
            f"--model {model!r}: {module_name}.{attr}() must return an object with predict(inputs) and an identity "
            f"dict holding at least 'backend' (got {type(obj).__name__})"
        )
    return obj


def _jsonable(value: Any) -> Any:
    # numpy scalars / arrays and Paths sneak into identities; make them plain JSON.
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"model identity holds a {type(value).__name__} ({value!r}), which has no stable text form")


def model_identity_key(identity: dict) -> str:
    """Stable text of a model identity for config hashing: canonical JSON (sorted keys, no spaces).

    Equal identities give equal keys regardless of key order or tuple-vs-list.
    """
    if not isinstance(identity, dict) or "backend" not in identity:
        raise ValueError(f"model identity must be a dict with at least 'backend', got {identity!r}")
    return json.dumps(
        identity, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=_jsonable, allow_nan=False
    )
