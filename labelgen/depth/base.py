"""Depth model protocol shared by every backend, and the one boundary through which labelgen calls a model.

Public: :class:`DepthInput`, :class:`DepthOutput`, :class:`DepthModel`, :class:`DepthModelError`,
:func:`validate_output`, :func:`check_input`, :func:`batch_key`, :func:`predict_checked`.

A backend turns a batch of RGB images into dense depth plus a validity mask at the image's own
resolution. Depth may be metric or affine (alignment follows). Backends never download weights.

:func:`predict_checked` is the model boundary: it checks the inputs, groups them into batches
(by :func:`batch_key`, at most ``model.batch_size`` each), runs the model, retries a batch that
fails as a whole one image at a time, and validates every output (:func:`validate_output`).
Whatever goes wrong inside model code becomes a :class:`DepthModelError` for the images it
concerns, never an exception out of this function. Backends only run their network.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from labelgen.errors import LabelgenError

__all__ = [
    "DepthInput",
    "DepthOutput",
    "DepthModel",
    "DepthModelError",
    "validate_output",
    "check_input",
    "batch_key",
    "predict_checked",
]

log = logging.getLogger(__name__)


class DepthModelError(LabelgenError, RuntimeError):
    """A model failed on one sample (bad output, wrong shape...). Recorded per row, never fatal."""


@dataclass
class DepthInput:
    """One image for the model: ``image`` (H, W, 3) uint8 RGB as stored, its intrinsics ``K``
    (3, 3), and ``image_path`` (relative to the dataset root, as in shard rows)."""

    image: np.ndarray
    K: np.ndarray
    image_path: str


@dataclass
class DepthOutput:
    """Dense ``depth`` (H, W) float32 (metres or affine) and ``mask`` (H, W) bool (True = valid).

    ``mask_source``: ``"model"`` when the model itself outputs the mask (sky / void invalid), ``"none"``
    when it outputs none and the mask only marks pixels with usable depth (the overlap metric then
    cannot measure and is left null)."""

    depth: np.ndarray
    mask: np.ndarray
    mask_source: str = "model"


class DepthModel(Protocol):
    """What the pipeline needs from a backend.

    ``identity`` goes into the manifest: at least ``backend``, ``file`` and ``sha256``.
    ``predict`` returns one item per input, in order: a :class:`DepthOutput`, or a
    :class:`DepthModelError` instance for a sample the model failed on; it may raise for the
    batch as a whole.

    labelgen calls a model only through :func:`predict_checked`, with at most ``batch_size``
    inputs that share one :func:`batch_key`. Two optional methods refine that:

    * ``batch_key(input) -> hashable``: inputs that can run in one batch share a key (default:
      the image shape; the array runners use their network input size, MoGe its virtual
      pinhole size);
    * ``predict_batch(inputs)``: the raw batch call, used instead of ``predict`` when present
      (the backends of this package define it and make ``predict`` itself go through
      :func:`predict_checked`, so a direct ``model.predict`` gets the same batching, retries and
      checks).
    """

    identity: dict
    batch_size: int

    def predict(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]: ...


_REAL_KINDS = "biuf"  # bool, signed / unsigned integer, float: what a depth or mask array may hold


def validate_output(out: Any, height: int, width: int, image_path: str) -> DepthOutput:
    """Check a model output; raise :class:`DepthModelError` naming the image when it is unusable.

    Returns depth as float32 (any real dtype is converted: float16, float64, integers; a value
    outside the float32 range becomes infinite and is refused) and the mask as bool (non-zero =
    valid). Depth must be finite and >= 0 where the mask is valid; elsewhere it is not looked at.
    """
    depth = getattr(out, "depth", None)
    mask = getattr(out, "mask", None)
    if depth is None or mask is None:
        raise DepthModelError(f"{image_path}: model returned a {type(out).__name__}, expected a DepthOutput")
    try:
        depth = np.asarray(depth)
        mask = np.asarray(mask)
    except Exception as exc:  # noqa: BLE001 - e.g. a CUDA tensor, a ragged list
        raise DepthModelError(
            f"{image_path}: model output is not an array ({type(exc).__name__}: {exc}); return numpy arrays"
        ) from exc
    if depth.shape != (height, width) or mask.shape != (height, width):
        raise DepthModelError(
            f"{image_path}: model output has shape {depth.shape} (mask {mask.shape}), expected {(height, width)}"
        )
    for what, arr in (("depth", depth), ("mask", mask)):
        if arr.dtype.kind not in _REAL_KINDS:
            raise DepthModelError(f"{image_path}: model {what} has dtype {arr.dtype}; expected real numbers or bool")
    with np.errstate(over="ignore", invalid="ignore"):  # out of float32 range -> inf, refused below
        depth = depth.astype(np.float32, copy=False)
    valid = mask if mask.dtype == bool else mask.astype(bool)
    source = getattr(out, "mask_source", "model")
    if source not in ("model", "none"):
        raise DepthModelError(f"{image_path}: model mask_source is {source!r}; expected 'model' or 'none'")
    # Fast path: the whole image is finite and non-negative (two passes, no gather).
    if depth.size and np.isfinite(depth).all() and depth.min() >= 0:
        return DepthOutput(depth=depth, mask=valid, mask_source=source)
    vals = depth[valid]
    n_bad = int(np.count_nonzero(~np.isfinite(vals)))
    if n_bad:
        raise DepthModelError(f"{image_path}: model returned NaN or infinite depth on {n_bad} valid pixels")
    n_neg = int(np.count_nonzero(vals < 0))
    if n_neg:
        raise DepthModelError(f"{image_path}: model returned negative depth on {n_neg} valid pixels")
    return DepthOutput(depth=depth, mask=valid, mask_source=source)


def check_input(inp: DepthInput) -> None:
    """Raise :class:`DepthModelError` unless ``inp.image`` is an (H, W, 3) uint8 RGB image."""
    image = np.asarray(inp.image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or 0 in image.shape:
        raise DepthModelError(
            f"{inp.image_path}: image must be (H, W, 3) uint8 RGB, got shape {image.shape} dtype {image.dtype}; "
            "convert grayscale/RGBA/float images in the adapter"
        )


def batch_key(model: Any, inp: DepthInput) -> Hashable:
    """Inputs with equal keys may run in one batch: ``model.batch_key(inp)`` where the model has
    one, else the image shape."""
    key_fn = getattr(model, "batch_key", None)
    if key_fn is not None:
        return key_fn(inp)
    return tuple(np.shape(inp.image))


def _batch_size(model: Any) -> int:
    try:
        return max(1, int(getattr(model, "batch_size", 1) or 1))
    except (TypeError, ValueError):
        return 1


def _propagates(exc: BaseException) -> bool:
    """A Ctrl-C of the user reaches the main thread; there it is never turned into a row. (On
    other threads, where the pipeline runs the model, a KeyboardInterrupt can only come from
    model code, like a SystemExit, and is one more way for the model to fail.)"""
    return isinstance(exc, KeyboardInterrupt) and threading.current_thread() is threading.main_thread()


def _brief(exc: BaseException, limit: int = 400) -> str:
    """``Type: message`` on one line; TorchScript errors carry a whole traceback whose last line is the cause."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[-1][:limit] if lines else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _as_error(exc: BaseException, image_path: str, model: Any) -> DepthModelError:
    """A DepthModelError for one image; messages name the image first."""
    if isinstance(exc, DepthModelError):
        if image_path in str(exc):
            return exc
        msg = str(exc) or "model failed"
    else:
        msg = f"model {_backend(model)} failed: {_brief(exc)}"
    return DepthModelError(msg if image_path in msg else f"{image_path}: {msg}")


def _backend(model: Any) -> str:
    identity = getattr(model, "identity", None)
    return str(identity.get("backend")) if isinstance(identity, dict) else type(model).__name__


def _checked(out: Any, inp: DepthInput, model: Any) -> DepthOutput | DepthModelError:
    if isinstance(out, BaseException):
        return _as_error(out, inp.image_path, model)
    height, width = np.shape(inp.image)[:2]
    try:
        return validate_output(out, height, width, inp.image_path)
    except BaseException as exc:  # noqa: BLE001 - an unusable output costs its row only
        if _propagates(exc):
            raise
        return _as_error(exc, inp.image_path, model)


def _run_chunk(
    model: Any,
    run: Any,
    inputs: list[DepthInput],
    chunk: list[int],
    results: list[DepthOutput | DepthModelError | None],
) -> None:
    try:
        outs = list(run([inputs[i] for i in chunk]))
        if len(outs) != len(chunk):
            raise DepthModelError(f"model returned {len(outs)} outputs for a batch of {len(chunk)} images")
    except BaseException as exc:  # noqa: BLE001 - model code may raise anything (SystemExit included)
        if _propagates(exc):
            raise
        if len(chunk) > 1:
            log.warning(
                "%s: batch of %d failed (%s); retrying one image at a time", _backend(model), len(chunk), _brief(exc)
            )
            for i in chunk:
                _run_chunk(model, run, inputs, [i], results)
            return
        results[chunk[0]] = _as_error(exc, inputs[chunk[0]].image_path, model)
        return
    for i, out in zip(chunk, outs):
        results[i] = _checked(out, inputs[i], model)


def predict_checked(model: Any, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
    """One validated :class:`DepthOutput` or one :class:`DepthModelError` per input, in input order.

    1. every input is checked (:func:`check_input`) and keyed (:func:`batch_key`); a bad input
       is an error item at once;
    2. inputs with the same key are batched in input order, ``model.batch_size`` at a time, and
       run through ``model.predict_batch`` (when the model has it) or ``model.predict``;
    3. a batch that fails as a whole (raises, or returns the wrong number of items) is retried one
       image at a time, so a single poisonous image only costs its own row;
    4. every output goes through :func:`validate_output` (shape, dtype converted to float32,
       finite and non-negative where valid).

    Anything model code raises, ``BaseException`` included (a ``SystemExit`` in a ``python:``
    model), becomes the error item of the images concerned; only a KeyboardInterrupt on the main
    thread (the user's Ctrl-C) propagates.
    """
    results: list[DepthOutput | DepthModelError | None] = [None] * len(inputs)
    groups: dict[Hashable, list[int]] = {}
    for i, inp in enumerate(inputs):
        try:
            check_input(inp)
            key = batch_key(model, inp)
            hash(key)
        except BaseException as exc:  # noqa: BLE001 - a bad input (or a failing key) costs its row only
            if _propagates(exc):
                raise
            results[i] = _as_error(exc, inp.image_path, model)
            continue
        groups.setdefault(key, []).append(i)
    run = getattr(model, "predict_batch", None) or model.predict
    size = _batch_size(model)
    for idxs in groups.values():
        for start in range(0, len(idxs), size):
            _run_chunk(model, run, inputs, idxs[start : start + size], results)
    return results  # type: ignore[return-value]
