"""TorchScript and ONNX outputs decoded and resized on the model's device (torch; ONNX through IO
binding and DLPack) give what the shared cv2 path gives. Forced on the CPU here
(``resize_on_device=True``), so no GPU is needed to check it; on CUDA it is the default."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput
from labelgen.depth.onnx_backend import OnnxDepthModel
from labelgen.depth.torchscript_backend import TorchScriptDepthModel

sys.path.insert(0, str(Path(__file__).parent))
from tiny_models import make_onnx_depth_model, make_torchscript_depth_model, write_spec  # noqa: E402

# backend -> (file suffix, model maker, runner class, keyword arguments of a CPU runner)
BACKENDS = {
    "torchscript": (".pt", make_torchscript_depth_model, TorchScriptDepthModel, {}),
    "onnx": (".onnx", make_onnx_depth_model, OnnxDepthModel, {"device": "cpu"}),
}


@pytest.fixture(params=sorted(BACKENDS))
def backend(request):
    return request.param


def _make(backend: str, path: Path, **kw) -> Path:
    suffix, maker, _, _ = BACKENDS[backend]
    return maker(path.with_suffix(suffix), **kw)


def _inputs(*images):
    return [DepthInput(image=im, K=np.eye(3), image_path=f"cam/img{i}.jpg") for i, im in enumerate(images)]


def _pair(backend: str, path: Path):
    _, _, cls, kw = BACKENDS[backend]
    host = cls(path, resize_on_device=False, **kw)
    device = cls(path, resize_on_device=True, **kw)
    assert cls(path, **kw).resize_on_device is False  # default on the CPU: the cv2 path
    return host, device


def _images(seed: int = 0):
    rng = np.random.default_rng(seed)
    big = rng.integers(0, 256, (300, 530, 3), dtype=np.uint8)  # up from the model's 294 x 518... down
    small = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)  # up from 294 x 518's 1/3
    exact = rng.integers(0, 256, (294, 518, 3), dtype=np.uint8)  # the model's own size: no resize
    return big, small, exact


@pytest.mark.parametrize("mask_dtype", ["float", "bool"])
@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_device_decode_matches_the_cv2_path(tmp_path, backend, kind, mask_dtype):
    path = _make(backend, tmp_path / "m", kind=kind, dynamic=True, mask_dtype=mask_dtype)
    if kind == "disparity":
        write_spec(path.with_suffix(".toml"), 'output_kind = "disparity"\n')
    host, device = _pair(backend, path)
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


def test_device_decode_without_a_mask_output(tmp_path, backend):
    path = _make(backend, tmp_path / "n", dynamic=True, with_mask=False)
    host, device = _pair(backend, path)
    imgs = _images(1)
    for x, y in zip(host.predict(_inputs(*imgs)), device.predict(_inputs(*imgs))):
        assert y.mask_source == x.mask_source == "none"
        np.testing.assert_array_equal(x.mask, y.mask)
        np.testing.assert_allclose(y.depth, x.depth, rtol=5e-4, atol=1e-5)


def test_device_decode_keeps_the_per_image_errors(tmp_path, backend):
    path = _make(backend, tmp_path / "bad", dynamic=True, nan=True)
    host, device = _pair(backend, path)
    imgs = _images(2)
    for x, y in zip(host.predict(_inputs(*imgs)), device.predict(_inputs(*imgs))):
        assert type(x) is type(y)
        if isinstance(x, DepthModelError):
            assert str(x) == str(y)


def test_onnx_device_outputs_of_a_fixed_batch_graph_split_and_padded(tmp_path):
    """A graph with a fixed batch of 2 gets 3 images: two runs (the second padded), their device
    outputs concatenated where they are; the same depths as the host path."""
    path = make_onnx_depth_model(tmp_path / "fixed.onnx", size=(32, 48), fixed_batch=2, squeeze=True)
    host, device = _pair("onnx", path)
    assert device.fixed_batch == 2
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, (64, 96, 3), dtype=np.uint8) for _ in range(3)]
    a = host.predict_batch(_inputs(*imgs))
    b = device.predict_batch(_inputs(*imgs))
    assert len(a) == len(b) == 3
    for x, y in zip(a, b):
        assert isinstance(y, DepthOutput), y
        assert (x.mask != y.mask).mean() < 1e-3  # a bilinear mask on its threshold (float rounding)
        both = x.mask & y.mask
        np.testing.assert_allclose(y.depth[both], x.depth[both], rtol=5e-4, atol=1e-5)
    # the three images differ, so a wrong concatenation or a padded copy would show
    assert not np.allclose(b[0].depth, b[2].depth)


def test_onnx_device_outputs_are_bound_not_copied_through_run(tmp_path, monkeypatch):
    """resize_on_device=True runs the session through IO binding (outputs stay on its device), never
    through InferenceSession.run (which copies them to host arrays)."""
    path = make_onnx_depth_model(tmp_path / "b.onnx", dynamic=True)
    device = OnnxDepthModel(path, device="cpu", resize_on_device=True)

    def refuse(*a, **k):
        raise AssertionError("InferenceSession.run called on the device path")

    monkeypatch.setattr(device.session, "run", refuse)
    out = device.predict(_inputs(*_images(4)))
    assert all(isinstance(o, DepthOutput) for o in out), out


def test_onnx_resize_on_device_default_needs_cuda_torch_and_dlpack(tmp_path, monkeypatch):
    """The default turns the device path on only for a CUDA session with torch seeing a GPU and an
    onnxruntime that has DLPack; asking for it without DLPack is a one-line load error."""
    import labelgen.depth.onnx_backend as ob
    from labelgen.depth.spec import ModelLoadError

    path = make_onnx_depth_model(tmp_path / "d.onnx", dynamic=True)
    monkeypatch.setattr(ob, "_session_device", lambda session: ("cuda", 0))
    monkeypatch.setattr(ob, "_torch_sees_cuda", lambda: True)
    assert OnnxDepthModel(path, device="cpu").resize_on_device is True
    monkeypatch.setattr(ob, "_has_dlpack", lambda: False)
    assert OnnxDepthModel(path, device="cpu").resize_on_device is False  # the host path instead
    with pytest.raises(ModelLoadError, match="DLPack"):
        OnnxDepthModel(path, device="cpu", resize_on_device=True)
    monkeypatch.setattr(ob, "_has_dlpack", lambda: True)
    monkeypatch.setattr(ob, "_torch_sees_cuda", lambda: False)
    assert OnnxDepthModel(path, device="cpu").resize_on_device is False
