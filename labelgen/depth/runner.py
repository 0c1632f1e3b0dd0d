"""Backend-independent part of the array-model runners: preprocess, run one batch, decode, resize back.

Public: :class:`BatchedDepthRunner` (base of the ONNX and TorchScript backends), :data:`DEFAULT_BATCH_SIZE`.

A backend only implements ``_forward(x) -> (depth_out, mask_out | None)`` on one normalised
(N, 3, h, w) float32 batch. Everything else is here, so both backends behave identically:

1. each image gets a model input size (fixed from the model/spec, or the dynamic long-side rule):
   that is the runner's :meth:`~BatchedDepthRunner.batch_key`;
2. images are resized (INTER_AREA down / INTER_LINEAR up), scaled to [0, 1] and normalised;
3. the batch runs (a fixed-batch ONNX model is fed padded batches of its size); a failure or a
   malformed output raises a :class:`~labelgen.depth.base.DepthModelError` for the batch;
4. per image: mask -> validity, disparity -> depth, NaN/inf/negative checks at model resolution
   (before the resize could blur a bad value into its neighbours), resize back to the image size.

Batching by key and size, the one-at-a-time retry of a failing batch and the validation of every
output are :func:`labelgen.depth.base.predict_checked`'s, not the runner's; ``predict`` goes
through it, ``predict_batch`` is the raw batch call it makes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np

from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput, _brief, predict_checked
from labelgen.depth.device_decode import decode_on_device
from labelgen.depth.resize import dynamic_input_size, resize_depth, resize_image, resize_mask
from labelgen.depth.spec import ModelLoadError, ModelSpec, ModelSpecError, resolve_spec, sha256_file

__all__ = ["DEFAULT_BATCH_SIZE", "BatchedDepthRunner"]

DEFAULT_BATCH_SIZE = 4


class _BatchOutputError(Exception):
    """The model's raw output for a whole batch does not fit the contract."""


def _check_weights_file(path: Path, backend: str) -> Path:
    if not path.exists():
        raise ModelLoadError(
            f"{path}: {backend} weights file not found; check the --model path (weights are never downloaded)"
        )
    if not path.is_file():
        raise ModelLoadError(f"{path}: expected a {backend} weights file, found a directory")
    return path


class BatchedDepthRunner(ABC):
    """Shared ``predict_batch`` for backends that map an (N, 3, h, w) float batch to raw output arrays.

    Subclasses call :meth:`_setup` first, then load the model, then :meth:`_finish_setup` with the
    spec completed from the model (fixed input size, resolved names).
    """

    backend: str = ""
    # decode and resize the outputs on the model's device (labelgen.depth.device_decode: the backend's
    # forward then returns torch tensors there) instead of the host cv2 path below
    resize_on_device: bool = False

    path: Path
    spec: ModelSpec
    batch_size: int
    identity: dict
    fixed_batch: int | None

    def _setup(self, path: str | Path, spec: ModelSpec | dict | str | Path | None, batch_size: int | None) -> None:
        self.path = _check_weights_file(Path(path), self.backend)
        self.spec = resolve_spec(self.path, spec)
        if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
            raise ModelSpecError(f"batch_size must be a positive integer, got {batch_size!r}")
        self.batch_size = batch_size or self.spec.batch_size or DEFAULT_BATCH_SIZE
        self.fixed_batch = None

    def _finish_setup(self, spec: ModelSpec) -> None:
        self.spec = spec
        if self.fixed_batch is not None:
            # A model exported with a fixed batch dimension takes exactly that many images per run.
            self.batch_size = self.fixed_batch
        self.identity = {
            "backend": self.backend,
            "file": self.path.name,
            "sha256": sha256_file(self.path),
            "spec": spec.to_dict(),
        }

    # -- backend hook ------------------------------------------------------------------------
    @abstractmethod
    def _forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Run the network on a normalised batch (N, 3, h, w); returns (depth, mask or None) at model size."""

    # -- public ------------------------------------------------------------------------------
    def input_size_for(self, height: int, width: int) -> tuple[int, int]:
        """Model input (h, w) used for an image of ``height`` x ``width``."""
        if self.spec.input_size is not None:
            return self.spec.input_size
        return dynamic_input_size(height, width, self.spec.long_side, self.spec.multiple_of)

    def batch_key(self, inp: DepthInput) -> tuple[int, int]:
        """Images with the same model input size run in one batch."""
        height, width = np.shape(inp.image)[:2]
        return self.input_size_for(height, width)

    def predict(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
        """Dense depth + mask per input at the image's own size, or a :class:`DepthModelError` for that
        sample (through :func:`~labelgen.depth.base.predict_checked`: batching, retries, validation)."""
        return predict_checked(self, inputs)

    def predict_batch(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
        """One batch of inputs that share a :meth:`batch_key`: run the network, decode each image.

        Raises :class:`DepthModelError` when the batch as a whole fails; an image whose own output
        is unusable is a :class:`DepthModelError` item."""
        if not inputs:
            return []
        sizes = {self.batch_key(inp) for inp in inputs}
        if len(sizes) != 1:
            raise DepthModelError(
                f"{self.backend} model {self.path.name}: one batch needs one input size, got {sorted(sizes)}; "
                "call predict (or labelgen.depth.base.predict_checked), which batches by size"
            )
        size = sizes.pop()
        x = self._prepare([inp.image for inp in inputs], size)
        try:
            depth, mask = self._run_batch(x)
        except Exception as e:  # the backend's own errors (onnxruntime Fail, torch RuntimeError) or bad output
            hint = "" if self.spec.input_size is not None else " (a fixed-size model needs input_size in its spec)"
            raise DepthModelError(
                f"{self.backend} model {self.path.name} failed at input size {size[0]}x{size[1]}{hint}: {_brief(e)}"
            ) from e
        results: list[DepthOutput | DepthModelError] = []
        for k, inp in enumerate(inputs):
            try:
                results.append(self._decode(depth[k], None if mask is None else mask[k], inp))
            except DepthModelError as e:
                results.append(e)
        return results

    # -- internals ---------------------------------------------------------------------------
    def _prepare(self, images: list[np.ndarray], size: tuple[int, int]) -> np.ndarray:
        batch = np.stack([resize_image(np.asarray(im), size) for im in images]).astype(np.float32)
        batch *= np.float32(1.0 / 255.0)
        spec = self.spec
        if spec.mean != (0.0, 0.0, 0.0) or spec.std != (1.0, 1.0, 1.0):
            batch -= np.asarray(spec.mean, dtype=np.float32)
            batch /= np.asarray(spec.std, dtype=np.float32)
        return np.ascontiguousarray(batch.transpose(0, 3, 1, 2))

    def _run_batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        n = len(x)
        if self.fixed_batch is not None and n > self.fixed_batch:  # the graph takes exactly that many
            parts = [self._run_batch(x[s : s + self.fixed_batch]) for s in range(0, n, self.fixed_batch)]
            masks = [m for _, m in parts]
            return _concat([d for d, _ in parts]), None if masks[0] is None else _concat(masks)
        if self.fixed_batch is not None and n < self.fixed_batch:
            # Pad with copies of the last image; their outputs are dropped below.
            x = np.concatenate([x, np.repeat(x[-1:], self.fixed_batch - n, axis=0)])
        depth, mask = self._forward(x)
        depth = self._as_batch(depth, len(x), "depth")
        if mask is not None:
            mask = self._as_batch(mask, len(x), "mask")
            if mask.shape[1:] != depth.shape[1:]:
                raise _BatchOutputError(f"mask output is {mask.shape[1:]} per image but depth is {depth.shape[1:]}")
        return depth[:n], None if mask is None else mask[:n]

    @staticmethod
    def _as_batch(arr: np.ndarray, n: int, what: str) -> np.ndarray:
        if not (hasattr(arr, "ndim") and hasattr(arr, "shape")):  # device tensors stay where they are
            arr = np.asarray(arr)
        if arr.ndim == 4 and arr.shape[1] == 1:
            arr = arr[:, 0]
        elif arr.ndim != 3:
            raise _BatchOutputError(f"{what} output has shape {arr.shape}; expected (N, 1, H, W) or (N, H, W)")
        if arr.shape[0] != n:
            raise _BatchOutputError(f"{what} output has {arr.shape[0]} images for a batch of {n} (shape {arr.shape})")
        if min(arr.shape[1:]) < 1:
            raise _BatchOutputError(f"{what} output is empty (shape {arr.shape})")
        return arr

    def _decode(self, depth_m: Any, mask_m: Any, inp: DepthInput) -> DepthOutput:
        """One image's raw model output (model resolution) -> output at image resolution (validated
        afterwards by :func:`~labelgen.depth.base.predict_checked`): on the model's device with
        :func:`~labelgen.depth.device_decode.decode_on_device` when :attr:`resize_on_device`, else here
        with cv2."""
        if self.resize_on_device:
            return decode_on_device(self.spec, depth_m, mask_m, inp)
        spec = self.spec
        height, width = inp.image.shape[:2]
        depth_m = depth_m.astype(np.float32, copy=False)
        if mask_m is None:
            valid_m = np.ones(depth_m.shape, dtype=bool)
        elif mask_m.dtype == bool or np.issubdtype(mask_m.dtype, np.integer):
            valid_m = mask_m.astype(bool)
        else:
            valid_m = mask_m > spec.mask_threshold  # NaN compares False: invalid
        if spec.output_kind == "disparity":
            bad = ~np.isfinite(depth_m) & valid_m
            if bad.any():
                raise DepthModelError(
                    f"{inp.image_path}: model returned NaN or infinite disparity on {int(bad.sum())} valid pixels"
                )
            positive = depth_m > spec.disparity_eps
            valid_m = valid_m & positive
            depth_m = np.divide(1.0, depth_m, out=np.zeros_like(depth_m), where=positive)
        else:
            vals = depth_m[valid_m]
            n_bad = int(np.count_nonzero(~np.isfinite(vals)))
            if n_bad:
                raise DepthModelError(f"{inp.image_path}: model returned NaN or infinite depth on {n_bad} valid pixels")
            n_neg = int(np.count_nonzero(vals < 0))
            if n_neg:
                raise DepthModelError(f"{inp.image_path}: model returned negative depth on {n_neg} valid pixels")

        size = (height, width)
        depth, support = resize_depth(depth_m, valid_m, size)
        mask = support
        if mask_m is not None:
            mask = mask & resize_mask(mask_m, size, spec.mask_threshold)
        if spec.output_kind == "disparity" and not valid_m.all():
            mask = mask & resize_mask(valid_m, size)
        depth *= mask  # zero outside the mask (0 = no depth); cheaper than boolean-index assignment
        # Without a mask output the mask only marks usable depth: not a model mask (overlap cannot measure).
        return DepthOutput(depth=depth, mask=mask, mask_source="none" if mask_m is None else "model")


def _concat(parts: list[Any]) -> Any:
    """Concatenate batch outputs: numpy arrays on the host, torch tensors where they are (device paths)."""
    if isinstance(parts[0], np.ndarray):
        return np.concatenate(parts)
    import torch

    return torch.cat(parts)
