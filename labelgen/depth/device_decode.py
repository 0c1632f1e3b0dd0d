"""Decoding and resizing a model's raw output on the model's device, with torch.

Public: :func:`decode_on_device`, :func:`resize_mask_t`.

:func:`decode_on_device` is :meth:`labelgen.depth.runner.BatchedDepthRunner._decode` on torch tensors:
the same validity, disparity and NaN rules and the same resampling as :mod:`labelgen.depth.resize`
(bilinear normalised convolution for depth, nearest / bilinear-then-threshold for masks;
``F.interpolate`` with ``align_corners=False`` samples where ``cv2.resize`` does; values agree within
5e-4 relative, the two round the bilinear weights differently). Run on a GPU, only the full-size depth
and mask cross to the host and no host CPU is spent on resizing. The TorchScript backend and the ONNX
backend (through onnxruntime's IO binding and DLPack) call it; torch is imported on first use.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from labelgen.depth.base import DepthModelError, DepthOutput
from labelgen.depth.spec import ModelSpec

__all__ = ["decode_on_device", "resize_mask_t"]


def resize_mask_t(mask: Any, size: tuple[int, int], threshold: float = 0.5) -> Any:
    """:func:`labelgen.depth.resize.resize_mask` with torch: bool/integer nearest, float bilinear > threshold."""
    import torch
    import torch.nn.functional as F

    if mask.dtype == torch.bool or not mask.is_floating_point():
        m = mask != 0
        if tuple(m.shape) != size:
            m = F.interpolate(m[None, None].to(torch.uint8), size=size, mode="nearest")[0, 0] != 0
        return m
    prob = torch.nan_to_num(mask.float(), nan=-1e6, posinf=1e6, neginf=-1e6).clamp(-1e6, 1e6)
    if tuple(prob.shape) != size:
        prob = F.interpolate(prob[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
    return prob > threshold


def decode_on_device(spec: ModelSpec, depth_m: Any, mask_m: Any, inp: Any) -> DepthOutput:
    """:meth:`BatchedDepthRunner._decode` with torch on the tensors' device: one image's raw output
    (model resolution) -> :class:`~labelgen.depth.base.DepthOutput` at the image size (numpy)."""
    import torch
    import torch.nn.functional as F

    height, width = np.shape(inp.image)[:2]
    size = (int(height), int(width))
    depth_m = depth_m.float()
    if mask_m is None:
        valid = torch.ones_like(depth_m, dtype=torch.bool)
    elif mask_m.dtype == torch.bool or not mask_m.is_floating_point():
        valid = mask_m != 0
    else:
        valid = mask_m.float() > spec.mask_threshold  # NaN compares False: invalid
    if spec.output_kind == "disparity":
        n_bad = int((~torch.isfinite(depth_m) & valid).sum())
        if n_bad:
            raise DepthModelError(f"{inp.image_path}: model returned NaN or infinite disparity on {n_bad} valid pixels")
        positive = depth_m > spec.disparity_eps
        valid = valid & positive
        depth_m = torch.where(positive, 1.0 / torch.where(positive, depth_m, torch.ones_like(depth_m)), 0.0)
    else:
        vals = depth_m[valid]
        n_bad, n_neg = (int(x) for x in torch.stack([(~torch.isfinite(vals)).sum(), (vals < 0).sum()]).tolist())
        if n_bad:
            raise DepthModelError(f"{inp.image_path}: model returned NaN or infinite depth on {n_bad} valid pixels")
        if n_neg:
            raise DepthModelError(f"{inp.image_path}: model returned negative depth on {n_neg} valid pixels")
    zero = torch.zeros((), dtype=torch.float32, device=depth_m.device)
    num = torch.where(valid, depth_m, zero)
    all_valid = bool(valid.all())
    if tuple(depth_m.shape) == size:
        depth, support = num, valid
    else:
        num = F.interpolate(num[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
        if all_valid:
            depth, support = num, torch.ones(size, dtype=torch.bool, device=num.device)
        else:
            den = F.interpolate(valid.float()[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
            support = den > 1e-3  # as labelgen.depth.resize.resize_depth
            depth = torch.where(support, num / torch.where(support, den, torch.ones_like(den)), zero)
    mask = support
    if mask_m is not None:
        mask = mask & resize_mask_t(mask_m, size, spec.mask_threshold)
    if spec.output_kind == "disparity" and not all_valid:
        mask = mask & resize_mask_t(valid, size)
    depth = depth * mask
    return DepthOutput(
        depth=depth.cpu().numpy().astype(np.float32, copy=False),
        mask=mask.cpu().numpy(),
        mask_source="none" if mask_m is None else "model",
    )
