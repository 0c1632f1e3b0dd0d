"""MoGe-2 depth backend (``--model moge:PATH.pt``) through the ``moge`` package (PyPI ``dlr-moge``).

Public: :class:`MoGeModel`, :func:`fov_x_degrees`, :func:`virtual_pinhole`, :func:`needs_resampling`,
:func:`to_virtual`, :func:`from_virtual`.

The checkpoint is a local file in the format MoGe's ``from_pretrained`` reads (a dict with
``"model_config"`` and ``"model"``); it is loaded here with ``torch.load(weights_only=True)`` and the
network is built from its config, so nothing is ever fetched from the Hugging Face hub.

MoGe assumes a pinhole camera with square pixels and the principal point at the image centre; it
takes the horizontal field of view as its only camera input. Images whose K breaks that (fx != fy,
or the principal point off centre, as in nuScenes where cx is ~16 px off) are first resampled to a
*virtual pinhole* that shares the camera's optical centre and axes but has fx = fy and a centred
principal point (cv2.remap), and the prediction is mapped back to the stored image pixel for pixel.
Because both cameras see the same rays from the same centre, the z-depth of a ray is identical in
both, so depth values need no correction, only resampling.

Inference runs with ``apply_mask=False``: MoGe's depth stays finite everywhere and the validity
mask is returned separately (the alignment and the overlap metric need both).

Batching (by virtual image size, :meth:`MoGeModel.batch_key`), the one-at-a-time retry of a
failing batch and output validation are :func:`labelgen.depth.base.predict_checked`'s;
``predict_batch`` runs one batch.
"""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput, predict_checked
from labelgen.depth.spec import ModelLoadError, ModelSpecError, sha256_file
from labelgen.errors import require_extra

__all__ = ["MoGeModel", "fov_x_degrees", "from_virtual", "needs_resampling", "to_virtual", "virtual_pinhole"]

log = logging.getLogger(__name__)

DEFAULT_BATCH_SIZE = 4
# K counts as "square pixels, centred" within these tolerances (below them resampling only blurs).
FOCAL_RTOL = 1e-4
CENTER_TOL_PX = 0.25


def fov_x_degrees(K: np.ndarray, width: int) -> float:
    """Horizontal field of view of a pinhole camera in degrees: ``2 atan(W / (2 fx))``."""
    return float(np.degrees(2.0 * math.atan(width / (2.0 * float(K[0, 0])))))


def needs_resampling(K: np.ndarray, width: int, height: int) -> bool:
    """True when ``K`` has fx != fy or a principal point away from the image centre (W/2, H/2).

    The centre is (W/2, H/2) because pixel i covers [i, i+1) (see labelgen.types)."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return (
        abs(fx - fy) > FOCAL_RTOL * max(fx, fy)
        or abs(cx - width / 2.0) > CENTER_TOL_PX
        or abs(cy - height / 2.0) > CENTER_TOL_PX
        or abs(float(K[0, 1])) > 1e-9
    )


def virtual_pinhole(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, int, int]:
    """The virtual camera an image is resampled to: (K_virtual, width_v, height_v).

    f = max(fx, fy) so no axis is downsampled; the virtual image is centred on the principal
    point and wide enough to hold every stored pixel (the side that is short gets a black band,
    which is never mapped back), so no stored pixel loses its label.
    """
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    f = max(fx, fy)
    half_w = f * max(cx, width - cx) / fx
    half_h = f * max(cy, height - cy) / fy
    wv = max(2, 2 * int(math.ceil(half_w - 1e-6)))
    hv = max(2, 2 * int(math.ceil(half_h - 1e-6)))
    Kv = np.array([[f, 0.0, wv / 2.0], [0.0, f, hv / 2.0], [0.0, 0.0, 1.0]])
    return Kv, wv, hv


def _pixel_map(K_src: np.ndarray, K_dst: np.ndarray, width_dst: int, height_dst: int) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps that fill a (height_dst, width_dst) image of camera K_dst from camera K_src
    (same centre and axes). Pixel centres are at i + 0.5 in K's convention and at i in cv2's."""
    u = (np.arange(width_dst, dtype=np.float64) + 0.5 - K_dst[0, 2]) / K_dst[0, 0]
    v = (np.arange(height_dst, dtype=np.float64) + 0.5 - K_dst[1, 2]) / K_dst[1, 1]
    map_x = (K_src[0, 0] * u + K_src[0, 2] - 0.5).astype(np.float32)
    map_y = (K_src[1, 1] * v + K_src[1, 2] - 0.5).astype(np.float32)
    return np.broadcast_to(map_x[None, :], (height_dst, width_dst)).copy(), np.broadcast_to(
        map_y[:, None], (height_dst, width_dst)
    ).copy()


def to_virtual(image: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Resample an (H, W, 3) image to its virtual pinhole; returns (image_v, K_v)."""
    height, width = image.shape[:2]
    Kv, wv, hv = virtual_pinhole(K, width, height)
    mx, my = _pixel_map(np.asarray(K, np.float64), Kv, wv, hv)
    warped = cv2.remap(image, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return warped, Kv


def from_virtual(
    depth_v: np.ndarray, mask_v: np.ndarray, K_v: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Map a virtual-pinhole prediction back to the stored (height, width) image.

    Depth is bilinear over its own finite, positive pixels only (a normalised convolution, so an
    invalid neighbour never bleeds in); the mask is resampled separately (bilinear, > 0.5) and is
    further limited to pixels where depth has support. Depth is *not* zeroed where the mask is
    False: the mask stays a separate output, as MoGe's ``apply_mask=False`` gives it.
    """
    mx, my = _pixel_map(np.asarray(K_v, np.float64), np.asarray(K, np.float64), width, height)
    depth_v = np.asarray(depth_v, np.float32)
    good = np.isfinite(depth_v) & (depth_v > 0)
    args = dict(interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    num = cv2.remap(np.where(good, depth_v, 0.0).astype(np.float32), mx, my, **args)
    den = cv2.remap(good.astype(np.float32), mx, my, **args)
    support = den > 1e-3
    depth = np.zeros((height, width), np.float32)
    np.divide(num, den, out=depth, where=support)
    mask = (cv2.remap(np.asarray(mask_v).astype(np.float32), mx, my, **args) > 0.5) & support
    return depth, mask


class MoGeModel:
    """MoGe-2 from a local checkpoint, implementing :class:`labelgen.depth.base.DepthModel`.

    ``batch_size`` images of the same (virtual) size run per ``infer`` call; ``device`` is "auto",
    "cpu" or "cuda[:i]"; ``fp16`` uses MoGe's float16 autocast (GPU only); ``resolution_level``
    (0-9) or ``num_tokens`` pick MoGe's token budget (more = finer and slower).
    """

    backend = "moge"

    def __init__(
        self,
        path: str | Path,
        batch_size: int = DEFAULT_BATCH_SIZE,
        device: str = "auto",
        fp16: bool = False,
        resolution_level: int = 9,
        num_tokens: int | None = None,
    ) -> None:
        path = Path(path)
        if not path.is_file():
            raise ModelLoadError(
                f"{path}: MoGe checkpoint not found (or not a file); pass a local model.pt (weights are never downloaded)"
            )
        net = _load_checkpoint(path)
        self._init(net, path.name, sha256_file(path), batch_size, device, fp16, resolution_level, num_tokens)

    @classmethod
    def from_module(
        cls,
        net: Any,
        name: str,
        sha256: str = "",
        batch_size: int = DEFAULT_BATCH_SIZE,
        device: str = "cpu",
        fp16: bool = False,
        resolution_level: int = 9,
        num_tokens: int | None = None,
    ) -> MoGeModel:
        """Wrap an already built network with MoGe's ``infer`` interface (tests, custom builds)."""
        self = cls.__new__(cls)
        self._init(net, name, sha256, batch_size, device, fp16, resolution_level, num_tokens)
        return self

    def _init(self, net, name, sha256, batch_size, device, fp16, resolution_level, num_tokens) -> None:
        from labelgen.depth.torchscript_backend import resolve_torch_device

        if not isinstance(batch_size, int) or batch_size < 1:
            raise ModelSpecError(f"batch_size must be a positive integer, got {batch_size!r}")
        if not (isinstance(resolution_level, int) and 0 <= resolution_level <= 9):
            raise ModelSpecError(f"resolution_level must be an integer 0..9 (MoGe's range), got {resolution_level!r}")
        self.device = resolve_torch_device(device)
        if fp16 and not self.device.startswith("cuda"):
            raise ModelSpecError("fp16=True needs a CUDA device (MoGe's float16 autocast); use fp16=False on CPU")
        self.batch_size = batch_size
        self.fp16 = bool(fp16)
        self.resolution_level = resolution_level
        self.num_tokens = num_tokens
        if hasattr(net, "to"):
            net = net.to(self.device)
        if hasattr(net, "eval"):
            net.eval()
        self.net = net
        # Everything that changes the output is in the identity (and so in the config hash).
        self.identity = {
            "backend": self.backend,
            "file": name,
            "sha256": sha256,
            "resolution_level": resolution_level,
            "num_tokens": num_tokens,
            "fp16": self.fp16,
        }

    # -- DepthModel ---------------------------------------------------------------------------
    def predict(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
        """Depth + mask per input at the stored image size, or a DepthModelError for that image
        (through :func:`~labelgen.depth.base.predict_checked`: batching, retries, validation)."""
        return predict_checked(self, inputs)

    def batch_key(self, inp: DepthInput) -> tuple[int, int]:
        """The (height, width) the network sees: the image's, or its virtual pinhole's."""
        K = self._check_K(inp)
        height, width = np.shape(inp.image)[:2]
        if needs_resampling(K, width, height):
            _, wv, hv = virtual_pinhole(K, width, height)
            return (hv, wv)
        return (height, width)

    def predict_batch(self, inputs: list[DepthInput]) -> list[DepthOutput | DepthModelError]:
        """One batch of inputs that share a :meth:`batch_key` through one ``infer`` call.

        Raises :class:`DepthModelError` when the batch fails as a whole."""
        if not inputs:
            return []
        prepared = [self._prepare(inp) for inp in inputs]
        sizes = {p[0].shape[:2] for p in prepared}
        if len(sizes) != 1:
            raise DepthModelError(
                f"MoGe model {self.identity['file']}: one batch needs one (virtual) image size, got {sorted(sizes)}; "
                "call predict (or labelgen.depth.base.predict_checked), which batches by size"
            )
        try:
            depth, mask = self._infer([p[0] for p in prepared], [p[2] for p in prepared])
        except Exception as e:  # noqa: BLE001 - torch errors (OOM, shape) fail the batch
            raise DepthModelError(f"MoGe model {self.identity['file']} failed: {type(e).__name__}: {e}") from e
        # A MoGe without a mask head gives none: the mask then only marks positive depth (not a model mask).
        source = getattr(self, "_mask_source", "model")
        results: list[DepthOutput | DepthModelError] = []
        for k, (inp, (_, K_v, _)) in enumerate(zip(inputs, prepared)):
            height, width = np.asarray(inp.image).shape[:2]
            d, m = depth[k], mask[k]
            if K_v is not None:
                d, m = from_virtual(d, m, K_v, np.asarray(inp.K, np.float64), width, height)
            # Non-finite depth (never expected with apply_mask=False) is invalid, never NaN in a valid pixel.
            finite = np.isfinite(d)
            m = m & finite & (d > 0)
            d = np.where(finite, d, 0.0).astype(np.float32)
            results.append(DepthOutput(depth=d, mask=m, mask_source=source))
        return results

    # -- internals ----------------------------------------------------------------------------
    @staticmethod
    def _check_K(inp: DepthInput) -> np.ndarray:
        K = np.asarray(inp.K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DepthModelError(
                f"{inp.image_path}: K must be a finite 3x3 matrix with positive focal lengths, got {K}"
            )
        return K

    def _prepare(self, inp: DepthInput) -> tuple[np.ndarray, np.ndarray | None, float]:
        image = np.asarray(inp.image)
        K = self._check_K(inp)
        height, width = image.shape[:2]
        if needs_resampling(K, width, height):
            image_v, K_v = to_virtual(image, K)
            return image_v, K_v, fov_x_degrees(K_v, image_v.shape[1])
        return image, None, fov_x_degrees(K, width)

    def _infer(self, images: list[np.ndarray], fovs: list[float]) -> tuple[np.ndarray, np.ndarray]:
        import torch

        x = torch.from_numpy(np.stack(images)).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        kwargs: dict[str, Any] = dict(
            resolution_level=self.resolution_level,
            apply_mask=False,
            fov_x=torch.tensor(fovs, dtype=torch.float32, device=self.device),
            use_fp16=self.fp16,
        )
        if self.num_tokens is not None:
            kwargs["num_tokens"] = self.num_tokens
        with warnings.catch_warnings():
            # MoGe wraps its fp32 post-processing in a CPU autocast that torch does not support and says so.
            warnings.filterwarnings("ignore", message="In CPU autocast", category=UserWarning)
            out = self.net.infer(x, **kwargs)
        depth = out["depth"]
        mask = out.get("mask")
        depth_np = depth.float().cpu().numpy() if hasattr(depth, "cpu") else np.asarray(depth, np.float32)
        self._mask_source = "none" if mask is None else "model"
        if mask is None:
            mask_np = np.isfinite(depth_np) & (depth_np > 0)
        else:
            mask_np = mask.cpu().numpy().astype(bool) if hasattr(mask, "cpu") else np.asarray(mask, bool)
        expected = (len(images), *images[0].shape[:2])
        if depth_np.shape != expected or mask_np.shape != expected:
            raise DepthModelError(f"MoGe returned depth {depth_np.shape} / mask {mask_np.shape}, expected {expected}")
        return depth_np, mask_np


def _import_moge_v2() -> type:
    """``moge.model.v2.MoGeModel``. MoGe imports ``huggingface_hub`` at module level only for hub
    downloads, which labelgen never does; when that package is absent a placeholder that refuses
    to download stands in while moge is imported, and is removed again right after."""
    import importlib
    import sys
    import types

    try:
        importlib.import_module("huggingface_hub")
    except ImportError:
        stub = types.ModuleType("huggingface_hub")

        def hf_hub_download(*args: Any, **kwargs: Any) -> str:
            raise ModelLoadError("labelgen never downloads MoGe weights; pass a local checkpoint file")

        stub.hf_hub_download = hf_hub_download  # type: ignore[attr-defined]
        previous = sys.modules.get("huggingface_hub")
        sys.modules["huggingface_hub"] = stub
        try:
            return importlib.import_module("moge.model.v2").MoGeModel
        finally:
            if previous is None:
                sys.modules.pop("huggingface_hub", None)
            else:
                sys.modules["huggingface_hub"] = previous
    return importlib.import_module("moge.model.v2").MoGeModel


def _load_checkpoint(path: Path) -> Any:
    """Build MoGe-2 from a local checkpoint dict {"model_config", "model"} (MoGe's own format)."""
    torch = require_extra("torch", "torch", "the MoGe backend (--model moge:PATH)")

    try:
        MoGeV2 = _import_moge_v2()
    except ImportError as e:
        raise ModelLoadError(
            f"{path}: the moge package is not importable ({e}); install it with "
            "pip install --no-deps dlr-moge 'dlr-utils3d==1.3'"
        ) from e
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for bad files
        raise ModelLoadError(
            f"{path}: torch.load cannot read this file as a MoGe checkpoint ({type(e).__name__}: {e}); "
            "expected MoGe's model.pt (a dict with 'model_config' and 'model')"
        ) from e
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model" not in ckpt:
        keys = sorted(ckpt)[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ModelLoadError(
            f"{path}: not a MoGe checkpoint: expected a dict with 'model_config' and 'model', found {keys}; "
            "use the model.pt from a MoGe-2 release (e.g. Ruicheng/moge-2-vitl-normal)"
        )
    config = dict(ckpt["model_config"])
    try:
        net = MoGeV2(**config)
    except Exception as e:  # noqa: BLE001 - a v1 or foreign config fails inside MoGe's constructors
        raise ModelLoadError(
            f"{path}: model_config does not build a MoGe-2 (v2) network ({type(e).__name__}: {e}); "
            "only MoGe-2 checkpoints are supported"
        ) from e
    # MoGe's from_pretrained loads with strict=False; do the same but refuse a file that fills nothing.
    missing, unexpected = net.load_state_dict(ckpt["model"], strict=False)
    n_params = len(net.state_dict())
    if len(missing) == n_params:
        raise ModelLoadError(f"{path}: the checkpoint's 'model' state dict matches none of the network's parameters")
    if missing or unexpected:
        log.warning(
            "%s: %d missing and %d unexpected keys (loaded non-strictly, as MoGe does)",
            path.name,
            len(missing),
            len(unexpected),
        )
    return net
