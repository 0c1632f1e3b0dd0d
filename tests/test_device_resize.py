"""TorchScript outputs decoded and resized on the model's device (torch) give what the shared cv2
path gives. Forced on the CPU here (``resize_on_device=True``), so no GPU is needed to check it; on
CUDA it is the default."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput
from labelgen.depth.torchscript_backend import TorchScriptDepthModel

sys.path.insert(0, str(Path(__file__).parent))
from tiny_models import make_torchscript_depth_model, write_spec  # noqa: E402


def _inputs(*images):
    return [DepthInput(image=im, K=np.eye(3), image_path=f"cam/img{i}.jpg") for i, im in enumerate(images)]


def _pair(path: Path):
    host = TorchScriptDepthModel(path, resize_on_device=False)
    device = TorchScriptDepthModel(path, resize_on_device=True)
    assert TorchScriptDepthModel(path).resize_on_device is False  # default on the CPU: the cv2 path
    return host, device


def _images(seed: int = 0):
    rng = np.random.default_rng(seed)
    big = rng.integers(0, 256, (300, 530, 3), dtype=np.uint8)  # up from the model's 294 x 518... down
    small = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)  # up from 294 x 518's 1/3
    exact = rng.integers(0, 256, (294, 518, 3), dtype=np.uint8)  # the model's own size: no resize
    return big, small, exact


@pytest.mark.parametrize("mask_dtype", ["float", "bool"])
@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_device_decode_matches_the_cv2_path(tmp_path, kind, mask_dtype):
    path = make_torchscript_depth_model(tmp_path / "m.pt", kind=kind, dynamic=True, mask_dtype=mask_dtype)
    if kind == "disparity":
        write_spec(path.with_suffix(".toml"), 'output_kind = "disparity"\n')
    host, device = _pair(path)
    imgs = _images()
    a, b = host.predict(_inputs(*imgs)), device.predict(_inputs(*imgs))
    for x, y, im in zip(a, b, imgs):
        assert isinstance(x, DepthOutput) and isinstance(y, DepthOutput), (x, y)
        assert y.depth.shape == im.shape[:2] and y.depth.dtype == np.float32 and y.mask.dtype == bool
        assert x.mask_source == y.mask_source
        differ = x.mask != y.mask  # only where a bilinear mask sits on its threshold (float rounding)
        assert differ.mean() < 1e-3, differ.mean()
        both = x.mask & y.mask
        # cv2 and torch round the bilinear weights differently: <= 5e-4 relative (labels store 1/256 m)
        np.testing.assert_allclose(y.depth[both], x.depth[both], rtol=5e-4, atol=1e-5)
        assert (y.depth[~y.mask] == 0).all()


def test_device_decode_without_a_mask_output(tmp_path):
    path = make_torchscript_depth_model(tmp_path / "n.pt", dynamic=True, with_mask=False)
    host, device = _pair(path)
    imgs = _images(1)
    for x, y in zip(host.predict(_inputs(*imgs)), device.predict(_inputs(*imgs))):
        assert y.mask_source == x.mask_source == "none"
        np.testing.assert_array_equal(x.mask, y.mask)
        np.testing.assert_allclose(y.depth, x.depth, rtol=5e-4, atol=1e-5)


def test_device_decode_keeps_the_per_image_errors(tmp_path):
    path = make_torchscript_depth_model(tmp_path / "bad.pt", dynamic=True, nan=True)
    host, device = _pair(path)
    imgs = _images(2)
    for x, y in zip(host.predict(_inputs(*imgs)), device.predict(_inputs(*imgs))):
        assert type(x) is type(y)
        if isinstance(x, DepthModelError):
            assert str(x) == str(y)
