"""ONNX depth models through onnxruntime.

Public: :class:`OnnxDepthModel`, :func:`default_providers`.

The model's input shape decides the resize: a fixed (H, W) in the graph is used as is (a spec's
``input_size`` must agree), symbolic H/W use the spec's long-side / multiple-of rule. A fixed batch
dimension is honoured (short batches are padded). float16 models get float16 input.

Where the outputs are decoded and resized (``resize_on_device``):

* on the host (the default on the CPU): ``InferenceSession.run`` returns numpy arrays at the model's
  resolution and the shared cv2 path of :class:`~labelgen.depth.runner.BatchedDepthRunner` resizes
  them to the image size;
* on the model's device (the default on CUDA when torch with CUDA is installed): the outputs are
  bound to the session's device with onnxruntime's IO binding, handed to torch through DLPack (no
  copy) and decoded and resized there by :func:`labelgen.depth.device_decode.decode_on_device` (the
  TorchScript backend's path: the same rules, within 5e-4 relative of the host path); only the
  full-size depth and mask cross to the host. Without torch the host path runs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from labelgen.depth.runner import BatchedDepthRunner
from labelgen.depth.spec import ModelLoadError, ModelSpec, ModelSpecError, onnx_external_data_hashes
from labelgen.errors import require_extra

__all__ = ["OnnxDepthModel", "default_providers"]

_INPUT_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64}


def default_providers(device: str = "auto") -> list[str | tuple[str, dict[str, Any]]]:
    """Execution providers for ``device``: "auto" = CUDA when onnxruntime has it, else CPU; "cpu";
    "cuda" (the default GPU) or "cuda:N" (GPU N, passed to onnxruntime as the CUDA provider's
    ``device_id``)."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    if device == "cpu":
        return ["CPUExecutionProvider"]
    if device == "cuda" or device.startswith("cuda:"):
        if "CUDAExecutionProvider" not in available:
            raise ModelLoadError(
                f"device {device!r} asked for, but onnxruntime has no CUDAExecutionProvider (available: {available}); "
                "install onnxruntime-gpu or use --device cpu"
            )
        if device == "cuda":
            return ["CUDAExecutionProvider", "CPUExecutionProvider"]
        index = device.split(":", 1)[1]
        if not index.isdigit():
            raise ModelSpecError(f"device {device!r}: expected cuda:N with a GPU number N (e.g. cuda:1)")
        return [("CUDAExecutionProvider", {"device_id": int(index)}), "CPUExecutionProvider"]
    if device != "auto":
        raise ModelSpecError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    return (
        ["CUDAExecutionProvider", "CPUExecutionProvider"]
        if "CUDAExecutionProvider" in available
        else ["CPUExecutionProvider"]
    )


def _default_threads() -> int:
    # Several build workers may share the machine; more than 8 intra-op threads rarely helps a conv net.
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - macOS / Windows
        cores = os.cpu_count() or 1
    return max(1, min(8, cores))


class OnnxDepthModel(BatchedDepthRunner):
    """Run a local ``.onnx`` depth model (see :mod:`labelgen.depth.spec` for the contract).

    ``batch_size``: explicit value, else the spec's, else 4. ``providers`` overrides ``device``.
    ``intra_op_threads``: onnxruntime CPU threads per session (default min(8, cores)).
    ``resize_on_device``: decode and resize the outputs on the session's device with torch (module
    docstring); default: on when the session runs on CUDA and torch sees a CUDA GPU. ``True`` on the
    CPU runs the same torch path there (needs torch).
    """

    backend = "onnx"

    def __init__(
        self,
        path: str | Path,
        spec: ModelSpec | dict | str | Path | None = None,
        batch_size: int | None = None,
        providers: list | None = None,
        *,
        device: str = "auto",
        intra_op_threads: int | None = None,
        resize_on_device: bool | None = None,
    ) -> None:
        import onnxruntime as ort

        self._setup(path, spec, batch_size)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads or _default_threads()
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3  # errors only: ORT's shape-inference warnings are noise in a build log
        providers = providers or default_providers(device)  # a device error is not the file's fault
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=providers)
        except Exception as e:  # onnxruntime raises its own pybind error types (InvalidProtobuf, Fail, ...)
            raise ModelLoadError(
                f"{self.path}: onnxruntime cannot load this model ({type(e).__name__}: {e}); "
                "the file may be truncated or not ONNX: re-export or re-copy it"
            ) from e
        self.providers = self.session.get_providers()
        self._out_device, self._out_device_id = _session_device(self.session)
        if resize_on_device is None:
            resize_on_device = self._out_device == "cuda" and _torch_sees_cuda() and _has_dlpack()
        elif resize_on_device:
            require_extra("torch", "torch", "resizing ONNX outputs on the device (resize_on_device=True)")
            if not _has_dlpack():
                raise ModelLoadError(
                    f"{self.path}: resize_on_device=True needs an onnxruntime with DLPack (OrtValue.to_dlpack); "
                    f"onnxruntime {ort.__version__} has none: upgrade it or leave resize_on_device off"
                )
        self.resize_on_device = bool(resize_on_device)
        self._finish_setup(self._complete_spec())
        external = onnx_external_data_hashes(self.path)
        if external:
            self.identity["external_data"] = external

    def _complete_spec(self) -> ModelSpec:
        spec, path = self.spec, self.path
        where = spec.source or f"(no spec file; default contract for {path.name})"
        inputs = self.session.get_inputs()
        if spec.input_name is not None:
            matches = [i for i in inputs if i.name == spec.input_name]
            if not matches:
                raise ModelSpecError(
                    f"model spec {where}: key 'input_name' = {spec.input_name!r} is not an input of {path}; "
                    f"inputs are {[i.name for i in inputs]}"
                )
            inp = matches[0]
        elif len(inputs) == 1:
            inp = inputs[0]
        else:
            raise ModelSpecError(
                f"{path}: model has {len(inputs)} inputs {[i.name for i in inputs]}; set 'input_name' in the spec {where}"
            )
        if inp.type not in _INPUT_DTYPES:
            raise ModelLoadError(
                f"{path}: input {inp.name!r} has type {inp.type}; expected a float tensor (N, 3, H, W)"
            )
        self._input_name, self._input_dtype = inp.name, _INPUT_DTYPES[inp.type]
        shape = list(inp.shape)
        if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
            raise ModelLoadError(f"{path}: input {inp.name!r} has shape {shape}; expected (N, 3, H, W) RGB")
        if isinstance(shape[0], int) and shape[0] > 0:
            self.fixed_batch = shape[0]
        fixed_hw = [isinstance(d, int) and d > 0 for d in shape[2:]]
        updates: dict = {"input_name": inp.name}
        if all(fixed_hw):
            model_hw = (shape[2], shape[3])
            if spec.input_size is not None and tuple(spec.input_size) != model_hw:
                raise ModelSpecError(
                    f"model spec {where}: key 'input_size' = {list(spec.input_size)} but {path} has a fixed input "
                    f"size {list(model_hw)}; fix or remove input_size"
                )
            updates["input_size"] = model_hw
        elif any(fixed_hw) and spec.input_size is None:
            raise ModelSpecError(
                f"{path}: input {inp.name!r} has a partly fixed shape {shape}; set 'input_size' in the spec {where}"
            )

        outputs = [o.name for o in self.session.get_outputs()]
        if spec.output_names is not None:
            missing = [n for n in spec.output_names if n not in outputs]
            if missing:
                raise ModelSpecError(
                    f"model spec {where}: key 'output_names' names {missing}, which {path} does not have; "
                    f"its outputs are {outputs}"
                )
            names = tuple(spec.output_names)
        else:
            names = tuple(outputs[:2])
        self._output_names = list(names)
        updates["output_names"] = names
        return spec.with_updates(**updates)

    def _forward(self, x: np.ndarray) -> tuple[Any, Any]:
        x = x.astype(self._input_dtype, copy=False)
        if self.resize_on_device:
            outs = self._run_bound(x)
        else:
            outs = self.session.run(self._output_names, {self._input_name: x})
        return outs[0], outs[1] if len(outs) > 1 else None

    def _run_bound(self, x: np.ndarray) -> list[Any]:
        """Run with the outputs left on the session's device; returns them as torch tensors (DLPack)."""
        import torch

        io = self.session.io_binding()
        io.bind_cpu_input(self._input_name, x)
        for name in self._output_names:
            io.bind_output(name, self._out_device, self._out_device_id)
        self.session.run_with_iobinding(io)
        # OrtValue.to_dlpack lives on the binding's value (public wrappers keep it in ``_ortvalue``)
        return [torch.from_dlpack(getattr(v, "_ortvalue", v).to_dlpack()) for v in io.get_outputs()]


def _session_device(session: Any) -> tuple[str, int]:
    """``("cuda", device_id)`` when the session's first provider is CUDA, else ``("cpu", 0)``."""
    if session.get_providers()[0] != "CUDAExecutionProvider":
        return "cpu", 0
    options = session.get_provider_options().get("CUDAExecutionProvider", {})
    return "cuda", int(options.get("device_id", 0) or 0)


def _has_dlpack() -> bool:
    """Whether this onnxruntime can hand its values to torch without a copy (OrtValue.to_dlpack)."""
    from onnxruntime.capi import onnxruntime_pybind11_state as C

    return hasattr(C.OrtValue, "to_dlpack")


def _torch_sees_cuda() -> bool:
    try:
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())
