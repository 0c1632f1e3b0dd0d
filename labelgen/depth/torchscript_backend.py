"""TorchScript depth models (``torch.jit.save`` files) through ``torch.jit.load``.

Public: :class:`TorchScriptDepthModel`, :func:`resolve_torch_device`.

A TorchScript file records no input shape, so a fixed-size model needs ``input_size`` in its spec;
otherwise the dynamic long-side / multiple-of rule applies. The module may return a tensor (depth),
a tuple/list (depth[, mask]) or a dict (keys from ``output_names``, else "depth"/"mask", else the
first two values). The input dtype follows the module's first floating parameter (float16 models
get float16 input).

On a GPU the outputs are decoded and resized back to the image size on the model's device, with
torch (``resize_on_device``, default: on for CUDA devices; :func:`labelgen.depth.device_decode.decode_on_device`:
the same rules and resampling as the host path, within 5e-4 relative), so only the full-size depth
and mask cross to the host and no host CPU is spent on resizing. On the CPU the shared cv2 path of
:class:`~labelgen.depth.runner.BatchedDepthRunner` runs.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from labelgen.depth.runner import BatchedDepthRunner
from labelgen.depth.spec import ModelLoadError, ModelSpec, ModelSpecError
from labelgen.errors import require_extra

__all__ = ["TorchScriptDepthModel", "resolve_torch_device"]


def resolve_torch_device(device: str = "cpu") -> str:
    """ "auto" -> "cuda" when torch sees a GPU, else "cpu"; "cuda[:i]" is checked to exist.

    Raises :class:`labelgen.errors.MissingExtraError` (naming ``labelgen[torch]``) without torch."""
    torch = require_extra("torch", "torch", "a torch depth model (TorchScript or MoGe)")

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ModelLoadError(f"device {device!r} asked for, but torch sees no CUDA GPU; use --device cpu")
    if device != "cpu" and not device.startswith("cuda"):
        raise ModelSpecError(f"device must be 'auto', 'cpu' or 'cuda[:i]', got {device!r}")
    return device


class TorchScriptDepthModel(BatchedDepthRunner):
    """Run a local TorchScript depth model (see :mod:`labelgen.depth.spec` for the contract).

    ``batch_size``: explicit value, else the spec's, else 4.
    """

    backend = "torchscript"

    def __init__(
        self,
        path: str | Path,
        spec: ModelSpec | dict | str | Path | None = None,
        batch_size: int | None = None,
        device: str = "cpu",
        resize_on_device: bool | None = None,
    ) -> None:
        torch = require_extra("torch", "torch", "the TorchScript backend (--model torchscript:PATH)")
        self._setup(path, spec, batch_size)
        self.device = resolve_torch_device(device)
        self.resize_on_device = self.device != "cpu" if resize_on_device is None else bool(resize_on_device)
        try:
            with warnings.catch_warnings():
                # torch >= 2.9 marks torch.jit as deprecated; TorchScript files are still what users ship.
                warnings.simplefilter("ignore", DeprecationWarning)
                self.module = torch.jit.load(str(self.path), map_location=self.device)
        except Exception as e:  # torch raises RuntimeError / ValueError / zip errors for bad files
            raise ModelLoadError(
                f"{self.path}: torch.jit.load cannot read this file ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                "it must be a TorchScript archive saved with torch.jit.save (not a state_dict or a pickled nn.Module)"
            ) from e
        self.module.eval()
        self._dtype = next((p.dtype for p in self.module.parameters() if p.is_floating_point()), torch.float32)
        self._finish_setup(self.spec)

    def _forward(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        import torch

        with torch.inference_mode():
            t = torch.from_numpy(x).to(self.device, dtype=self._dtype)
            out = self.module(**{self.spec.input_name: t}) if self.spec.input_name else self.module(t)
            depth, mask = self._pick_outputs(out)
            if self.resize_on_device:  # stays on the device: _decode resizes it there
                return self._check_tensor(depth, "depth"), None if mask is None else self._check_tensor(mask, "mask")
            return self._to_numpy(depth, "depth"), None if mask is None else self._to_numpy(mask, "mask")

    @staticmethod
    def _check_tensor(t, what: str):
        import torch

        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{what} output is a {type(t).__name__}, expected a tensor")
        return t.detach()

    def _pick_outputs(self, out):
        names = self.spec.output_names
        if isinstance(out, dict):
            keys = list(out)
            if names is not None:
                missing = [n for n in names if n not in out]
                if missing:
                    raise KeyError(f"spec output_names {list(names)}: {missing} not among the model's outputs {keys}")
                return out[names[0]], out[names[1]] if len(names) > 1 else None
            depth_key = "depth" if "depth" in out else keys[0]
            rest = [k for k in keys if k != depth_key]
            mask_key = "mask" if "mask" in out else (rest[0] if rest else None)
            return out[depth_key], None if mask_key is None else out[mask_key]
        if isinstance(out, (tuple, list)):
            if names is not None:
                raise TypeError(
                    f"spec output_names {list(names)} needs a model that returns a dict; this one returns a {type(out).__name__}"
                )
            if not out:
                raise TypeError("model returned an empty tuple")
            return out[0], out[1] if len(out) > 1 else None
        return out, None

    @staticmethod
    def _to_numpy(t, what: str) -> np.ndarray:
        import torch

        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{what} output is a {type(t).__name__}, expected a tensor")
        t = t.detach()
        if t.dtype != torch.bool:
            t = t.float()
        return t.cpu().numpy()
