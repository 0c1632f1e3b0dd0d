"""ONNX / TorchScript depth runners, model spec and load_model, checked against analytic tiny models."""

from __future__ import annotations

import hashlib
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from labelgen.depth import (
    DepthInput,
    DepthModelError,
    DepthOutput,
    ModelLoadError,
    ModelSpecError,
    load_model,
    model_identity_key,
)
from labelgen.depth.base import batch_key, predict_checked, validate_output
from labelgen.depth.onnx_backend import OnnxDepthModel
from labelgen.depth.resize import dynamic_input_size
from labelgen.depth.spec import SPEC_KEYS, load_spec
from labelgen.depth.torchscript_backend import TorchScriptDepthModel

sys.path.insert(0, str(Path(__file__).parent))
from tiny_models import (  # noqa: E402
    make_onnx_depth_model,
    make_torchscript_depth_model,
    reference_outputs,
    write_spec,
)

REAL = Path(__file__).parents[1] / ".." / "shared" / "data" / "real"
BACKENDS = ["onnx", "torchscript"]
STATIC_HW = (32, 48)


def build(backend: str, folder: Path, name: str, *, spec: str | None = None, **kw) -> Path:
    """Tiny model file for ``backend``; ``spec`` (TOML text) is written next to it as <name>.toml."""
    kw.setdefault("dynamic", True)
    if backend == "onnx":
        path = make_onnx_depth_model(folder / f"{name}.onnx", **kw)
    else:
        kw.pop("fixed_batch", None)
        kw.pop("output_names", None)
        path = make_torchscript_depth_model(folder / f"{name}.pt", **kw)
        if not kw["dynamic"]:
            # TorchScript files carry no input shape: a fixed-size model states it in its spec.
            spec = f"input_size = [{kw.get('size', STATIC_HW)[0]}, {kw.get('size', STATIC_HW)[1]}]\n" + (spec or "")
    if spec is not None:
        write_spec(path.with_suffix(".toml"), spec)
    return path


def open_model(backend: str, path: Path, **kw):
    cls = OnnxDepthModel if backend == "onnx" else TorchScriptDepthModel
    return cls(path, **kw)


def inputs_of(*images: np.ndarray) -> list[DepthInput]:
    return [DepthInput(image=im, K=np.eye(3), image_path=f"cam/img{i}.jpg") for i, im in enumerate(images)]


def random_image(rng: np.random.Generator, h: int, w: int, lo: int = 140, hi: int = 250) -> np.ndarray:
    # red >= 140 keeps the tiny model's mask probability (= red) above 0.5 everywhere; < 250 avoids bad triggers
    return rng.integers(lo, hi, size=(h, w, 3), dtype=np.uint8)


def expected_depth(image: np.ndarray, model_hw: tuple[int, int], static: bool, kind: str = "depth") -> np.ndarray:
    """Resize the image as documented, evaluate the numpy twin of the model, resize the depth back."""
    h, w = image.shape[:2]
    mh, mw = model_hw
    interp = cv2.INTER_AREA if (mh <= h and mw <= w) else cv2.INTER_LINEAR
    small = cv2.resize(image, (mw, mh), interpolation=interp).astype(np.float64) / 255.0
    raw, _ = reference_outputs(small.transpose(2, 0, 1)[None], kind=kind, static=static)
    depth_m = raw[0] if kind == "depth" else 1.0 / raw[0]
    return cv2.resize(depth_m.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def ok(result) -> DepthOutput:
    assert isinstance(result, DepthOutput), f"expected a DepthOutput, got {result!r}"
    return result


# --- resize rule ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "hw, expected",
    [
        ((900, 1600), (294, 518)),
        ((1280, 1920), (350, 518)),
        ((375, 1242), (154, 518)),
        ((1216, 1936), (322, 518)),
        ((1600, 900), (518, 294)),
        ((60, 100), (308, 518)),
        ((518, 518), (518, 518)),
    ],
)
def test_dynamic_input_size_scales_long_side_to_518_and_rounds_to_multiples_of_14(hw, expected):
    # hand-computed: 900 * 518 / 1600 = 291.4 -> 20.8 * 14 -> 21 * 14 = 294
    assert dynamic_input_size(*hw) == expected
    assert dynamic_input_size(900, 1600, long_side=256, multiple_of=32) == (160, 256)  # 144 / 32 = 4.5 rounds up to 5


# --- analytic correctness ------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_static_model_output_is_at_image_size_and_matches_analytic_function(backend, tmp_path):
    path = build(backend, tmp_path, "static", dynamic=False, size=STATIC_HW)
    model = open_model(backend, path)
    assert model.spec.input_size == STATIC_HW
    rng = np.random.default_rng(1)
    images = [random_image(rng, 90, 160), random_image(rng, 20, 30)]  # one shrinks (INTER_AREA), one grows
    out = model.predict(inputs_of(*images))
    for image, res in zip(images, out):
        res = ok(res)
        assert res.depth.shape == image.shape[:2] and res.mask.shape == image.shape[:2]
        assert res.depth.dtype == np.float32 and res.mask.dtype == bool
        assert res.mask.all()
        np.testing.assert_allclose(res.depth, expected_depth(image, STATIC_HW, static=True), atol=2e-4)
    # the ramp bias (0 at the left edge, 2 m at the right) survives the resize un-flipped
    left, right = out[0].depth[:, :8].mean(), out[0].depth[:, -8:].mean()
    assert 1.5 < right - left < 2.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_dynamic_model_gets_long_side_518_input_and_matches_analytic_function(backend, tmp_path):
    model = open_model(backend, build(backend, tmp_path, "dyn", dynamic=True))
    rng = np.random.default_rng(2)
    images = [random_image(rng, 600, 1000), random_image(rng, 60, 100)]
    out = model.predict(inputs_of(*images))
    for image, res in zip(images, out):
        hw = model.input_size_for(*image.shape[:2])
        assert hw == dynamic_input_size(*image.shape[:2])
        np.testing.assert_allclose(ok(res).depth, expected_depth(image, hw, static=False), atol=2e-4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_constant_image_gives_exact_affine_depth_whatever_the_resize(backend, tmp_path):
    # Independent of any interpolation detail: a constant image stays constant through every resize.
    model = open_model(backend, build(backend, tmp_path, "dyn", dynamic=True))
    image = np.empty((77, 131, 3), dtype=np.uint8)
    image[:] = (200, 100, 30)
    res = ok(model.predict(inputs_of(image))[0])
    np.testing.assert_allclose(res.depth, 5.0 + 10.0 * (330 / 3 / 255), rtol=1e-6)


def test_real_nuscenes_image_runs_at_full_resolution(tmp_path):
    jpgs = sorted((REAL / "nuscenes" / "samples").glob("CAM_*/*.jpg"))
    if not jpgs:
        pytest.skip(f"real nuScenes samples not found under {REAL.resolve()}")
    image = cv2.cvtColor(cv2.imread(str(jpgs[0])), cv2.COLOR_BGR2RGB)
    model = open_model("onnx", build("onnx", tmp_path, "dyn", dynamic=True))
    res = ok(model.predict(inputs_of(image))[0])
    assert res.depth.shape == image.shape[:2] == (900, 1600)
    assert model.input_size_for(900, 1600) == (294, 518)
    # where every model pixel that the bilinear upsampling touches is valid (red > 0.5 at model size),
    # the masked (normalised) upsampling must equal plain bilinear upsampling of the analytic depth
    small_red = cv2.resize(image[..., 0], (518, 294), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    coverage = cv2.resize((small_red > 0.5).astype(np.float32), (1600, 900), interpolation=cv2.INTER_LINEAR)
    interior = coverage > 1 - 1e-6
    assert interior.mean() > 0.1 and res.mask[interior].all()
    expected = expected_depth(image, (294, 518), static=False)
    np.testing.assert_allclose(res.depth[interior], expected[interior], atol=2e-4)
    assert (res.depth[~res.mask] == 0).all()
    red = image[..., 0].astype(np.float32) / 255
    # mask = red channel > 0.5, up to the blur of a 3x down / up resize at red edges
    agree = np.mean(res.mask == (red > 0.5))
    assert agree > 0.95


# --- batching --------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_batching_gives_the_same_result_as_one_by_one_and_keeps_order(backend, tmp_path):
    path = build(backend, tmp_path, "dyn", dynamic=True)
    rng = np.random.default_rng(3)
    # two image sizes interleaved: grouped by model input size, returned in input order
    images = [random_image(rng, *((40, 60) if i % 2 else (50, 90))) for i in range(7)]
    batched = open_model(backend, path, batch_size=3).predict(inputs_of(*images))
    single = open_model(backend, path, batch_size=1).predict(inputs_of(*images))
    for image, a, b in zip(images, batched, single):
        assert ok(a).depth.shape == image.shape[:2]
        np.testing.assert_allclose(a.depth, ok(b).depth, rtol=1e-6)
        np.testing.assert_array_equal(a.mask, b.mask)


def test_fixed_batch_onnx_model_is_fed_padded_batches(tmp_path):
    rng = np.random.default_rng(4)
    images = [random_image(rng, 40, 60) for _ in range(3)]
    fixed = OnnxDepthModel(make_onnx_depth_model(tmp_path / "fb2.onnx", size=STATIC_HW, fixed_batch=2), batch_size=8)
    assert fixed.batch_size == 2
    free = OnnxDepthModel(make_onnx_depth_model(tmp_path / "free.onnx", size=STATIC_HW))
    for a, b in zip(fixed.predict(inputs_of(*images)), free.predict(inputs_of(*images))):
        np.testing.assert_allclose(ok(a).depth, ok(b).depth, rtol=1e-6)


def test_empty_input_list_gives_empty_result(tmp_path):
    assert open_model("onnx", build("onnx", tmp_path, "dyn")).predict([]) == []


# --- spec: disparity, normalisation, masks, names ------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_disparity_spec_inverts_to_depth_and_masks_non_positive_disparity(backend, tmp_path):
    rng = np.random.default_rng(5)
    image = random_image(rng, 50, 80)
    depth_model = open_model(backend, build(backend, tmp_path, "depth", dynamic=True))
    disp_model = open_model(
        backend, build(backend, tmp_path, "disp", dynamic=True, kind="disparity", spec='output_kind = "disparity"\n')
    )
    assert disp_model.identity["spec"]["output_kind"] == "disparity"
    a, b = ok(depth_model.predict(inputs_of(image))[0]), ok(disp_model.predict(inputs_of(image))[0])
    np.testing.assert_allclose(b.depth, a.depth, rtol=1e-4)

    # offset -5: depth = -5 + 10 * mean < 0 on the dark half -> disparity < 0 -> invalid, not an error
    neg = open_model(
        backend,
        build(
            backend,
            tmp_path,
            "negdisp",
            dynamic=True,
            kind="disparity",
            offset=-5.0,
            spec='output_kind = "disparity"\n',
        ),
    )
    half = np.full((56, 98, 3), 200, dtype=np.uint8)
    half[:, :49] = (200, 20, 20)  # mean 80/255 -> depth -1.9 (red kept > 0.5 so the mask output stays valid)
    res = ok(neg.predict(inputs_of(half))[0])
    assert not res.mask[:, :45].any() and res.mask[:, 53:].all()
    np.testing.assert_allclose(res.depth[:, 53:], -5 + 10 * 200 / 255, rtol=1e-5)
    assert (res.depth[:, :45] == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_mean_std_normalisation_is_applied_after_dividing_by_255(backend, tmp_path):
    spec = "mean = [0.5, 0.4, 0.3]\nstd = [0.2, 0.25, 0.5]\n"
    model = open_model(backend, build(backend, tmp_path, "norm", dynamic=True, offset=20.0, with_mask=False, spec=spec))
    color = np.array([200, 100, 30])
    image = np.empty((40, 64, 3), dtype=np.uint8)
    image[:] = color
    normed = (color / 255 - np.array([0.5, 0.4, 0.3])) / np.array([0.2, 0.25, 0.5])
    res = ok(model.predict(inputs_of(image))[0])
    np.testing.assert_allclose(res.depth, 20.0 + 10.0 * normed.mean(), rtol=1e-5)
    assert model.identity["spec"]["std"] == [0.2, 0.25, 0.5]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mask_dtype", ["float", "bool"])
def test_mask_output_is_thresholded_at_half_and_depth_is_zero_where_invalid(backend, mask_dtype, tmp_path):
    model = open_model(backend, build(backend, tmp_path, "m", dynamic=True, mask_dtype=mask_dtype))
    # image already at its model input size (294 x 518): no resize, so the mask is exactly red > 0.5
    red = np.tile(np.linspace(0, 255, 518).round().astype(np.uint8), (294, 1))
    image = np.stack([red, np.full_like(red, 90), np.full_like(red, 90)], axis=-1)
    assert model.input_size_for(294, 518) == (294, 518)
    res = ok(model.predict(inputs_of(image))[0])
    np.testing.assert_array_equal(res.mask, red.astype(np.float32) / 255 > 0.5)
    assert (res.depth[~res.mask] == 0).all() and (res.depth[res.mask] > 5).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_mask_threshold_from_spec_and_probability_mask_resized_bilinearly(backend, tmp_path):
    model = open_model(backend, build(backend, tmp_path, "mt", dynamic=True, spec="mask_threshold = 0.8\n"))
    red = np.tile(np.linspace(0, 255, 1036).round().astype(np.uint8), (588, 1))  # 2x the model size
    image = np.stack([red, np.full_like(red, 90), np.full_like(red, 90)], axis=-1)
    res = ok(model.predict(inputs_of(image))[0])
    expected = red.astype(np.float32) / 255 > 0.8
    # a smooth ramp survives down + up resampling: only pixels within ~5 columns of the threshold may differ
    near_threshold = np.abs(red.astype(np.float32) / 255 - 0.8) < 0.005
    assert not (res.mask != expected)[~near_threshold].any()
    assert res.mask[:, -100:].all() and not res.mask[:, :700].any()


def test_onnx_output_names_from_spec_pick_outputs_in_any_order(tmp_path):
    path = make_onnx_depth_model(tmp_path / "swap.onnx", dynamic=True, mask_first=True, output_names=("d", "m"))
    rng = np.random.default_rng(6)
    image = random_image(rng, 40, 60)
    wrong = OnnxDepthModel(path)  # default contract: output 0 is taken as depth -> here it is the mask
    named = OnnxDepthModel(path, spec={"output_names": ["d", "m"]})
    assert named.identity["spec"]["output_names"] == ["d", "m"]
    good = ok(named.predict(inputs_of(image))[0])
    np.testing.assert_allclose(good.depth, expected_depth(image, named.input_size_for(40, 60), static=False), atol=2e-4)
    assert not np.allclose(ok(wrong.predict(inputs_of(image))[0]).depth, good.depth)
    with pytest.raises(ModelSpecError, match=r"output_names.*\['x'\].*\['m', 'd'\]"):
        OnnxDepthModel(path, spec={"output_names": ["x"]})


def test_torchscript_dict_outputs_and_squeezed_depth(tmp_path):
    rng = np.random.default_rng(7)
    image = random_image(rng, 40, 60)
    ref = ok(TorchScriptDepthModel(make_torchscript_depth_model(tmp_path / "t.pt")).predict(inputs_of(image))[0])
    d = TorchScriptDepthModel(make_torchscript_depth_model(tmp_path / "d.pt", output_dict=True, squeeze=True))
    np.testing.assert_allclose(ok(d.predict(inputs_of(image))[0]).depth, ref.depth, rtol=1e-6)
    write_spec(tmp_path / "d2.toml", 'output_names = {depth = "depth"}\n')  # depth only: mask ignored
    d2 = TorchScriptDepthModel(make_torchscript_depth_model(tmp_path / "d2.pt", output_dict=True))
    half = image.copy()
    half[:, :30, 0] = 10  # red < 0.5: the mask output would say invalid
    assert ok(d2.predict(inputs_of(half))[0]).mask.all()


def test_onnx_squeezed_depth_output_is_accepted(tmp_path):
    rng = np.random.default_rng(8)
    image = random_image(rng, 40, 60)
    a = OnnxDepthModel(make_onnx_depth_model(tmp_path / "a.onnx", dynamic=True))
    b = OnnxDepthModel(make_onnx_depth_model(tmp_path / "b.onnx", dynamic=True, squeeze=True))
    np.testing.assert_allclose(ok(b.predict(inputs_of(image))[0]).depth, ok(a.predict(inputs_of(image))[0]).depth)


# --- per-sample failures -----------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "bad, message", [("nan", "NaN or infinite"), ("inf", "NaN or infinite"), ("negative", "negative")]
)
def test_bad_values_in_one_image_fail_only_that_sample(backend, bad, message, tmp_path):
    clean = open_model(backend, build(backend, tmp_path, "clean", dynamic=True))
    faulty = open_model(backend, build(backend, tmp_path, f"bad_{bad}", dynamic=True, bad=bad), batch_size=4)
    rng = np.random.default_rng(9)
    images = [random_image(rng, 40, 60) for _ in range(3)]
    images[1][5:25, 10:40] = 255  # pure red (and white) patch: the tiny model's trigger
    out = faulty.predict(inputs_of(*images))
    assert isinstance(out[1], DepthModelError)
    assert "cam/img1.jpg" in str(out[1]) and message in str(out[1])
    for i in (0, 2):
        np.testing.assert_allclose(ok(out[i]).depth, ok(clean.predict(inputs_of(images[i]))[0]).depth)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nan_where_the_mask_is_invalid_is_ignored(backend, tmp_path):
    model = open_model(
        backend, build(backend, tmp_path, "nanm", dynamic=True, bad="nan", spec="mask_threshold = 1.5\n")
    )
    image = np.full((40, 60, 3), 255, dtype=np.uint8)  # NaN everywhere, but every pixel is masked out
    res = ok(model.predict(inputs_of(image))[0])
    assert not res.mask.any() and (res.depth == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_wrong_output_shape_is_a_per_sample_error_naming_the_image(backend, tmp_path):
    model = open_model(backend, build(backend, tmp_path, "chan", dynamic=True, bad="channels"), batch_size=2)
    rng = np.random.default_rng(10)
    out = model.predict(inputs_of(*[random_image(rng, 40, 60) for _ in range(3)]))
    assert all(isinstance(o, DepthModelError) for o in out)
    assert "cam/img2.jpg" in str(out[2]) and "(1, 2, " in str(out[2])


@pytest.mark.parametrize("backend", BACKENDS)
def test_failed_batch_is_retried_one_image_at_a_time(backend, tmp_path):
    # A model that only returns the first image of a batch is wrong at batch size > 1 but right alone.
    clean = open_model(backend, build(backend, tmp_path, "clean", dynamic=True))
    first_only = open_model(backend, build(backend, tmp_path, "first", dynamic=True, bad="batch"), batch_size=3)
    rng = np.random.default_rng(11)
    images = [random_image(rng, 40, 60) for _ in range(3)]
    # the backend only runs the batch (and says it failed); the retry is the boundary's
    with pytest.raises(DepthModelError, match="3 images|1 images"):
        first_only.predict_batch(inputs_of(*images))
    for a, b in zip(predict_checked(first_only, inputs_of(*images)), clean.predict(inputs_of(*images))):
        np.testing.assert_allclose(ok(a).depth, ok(b).depth)
    # model.predict of a backend is the same boundary
    for a, b in zip(first_only.predict(inputs_of(*images)), clean.predict(inputs_of(*images))):
        np.testing.assert_allclose(ok(a).depth, ok(b).depth)


def test_backend_batch_call_refuses_mixed_input_sizes(tmp_path):
    model = open_model("onnx", build("onnx", tmp_path, "dyn", dynamic=True))
    rng = np.random.default_rng(13)
    mixed = inputs_of(random_image(rng, 40, 60), random_image(rng, 60, 40))
    assert batch_key(model, mixed[0]) != batch_key(model, mixed[1])
    with pytest.raises(DepthModelError, match="one input size"):
        model.predict_batch(mixed)
    assert all(isinstance(o, DepthOutput) for o in model.predict(mixed))


def test_static_torchscript_without_input_size_fails_per_sample_with_a_hint(tmp_path):
    # ONNX graphs carry their input size; TorchScript files do not, so the spec must give it.
    path = make_torchscript_depth_model(tmp_path / "static.pt", dynamic=False, size=STATIC_HW)
    out = TorchScriptDepthModel(path).predict(inputs_of(np.full((40, 60, 3), 200, np.uint8)))
    assert isinstance(out[0], DepthModelError) and "input_size" in str(out[0]) and "must match" in str(out[0])


def test_malformed_image_is_a_per_sample_error(tmp_path):
    model = open_model("onnx", build("onnx", tmp_path, "dyn"))
    rng = np.random.default_rng(12)
    out = model.predict(inputs_of(random_image(rng, 40, 60), np.zeros((40, 60), np.uint8), np.zeros((40, 60, 3))))
    ok(out[0])
    assert isinstance(out[1], DepthModelError) and "cam/img1.jpg" in str(out[1]) and "(40, 60)" in str(out[1])
    assert isinstance(out[2], DepthModelError) and "float64" in str(out[2])


# --- spec validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, key",
    [
        ("mena = [0.5, 0.5, 0.5]\n", "mena"),
        ('mean = "imagenet"\n', "mean"),
        ("std = [0.2, 0.0, 0.2]\n", "std"),
        ("input_size = [0, 518]\n", "input_size"),
        ("input_size = 518\n", "input_size"),
        ("input_size = [518, 518]\nmultiple_of = 14\n", "input_size"),
        ('output_kind = "points"\n', "output_kind"),
        ("batch_size = true\n", "batch_size"),
        ('mask_threshold = "high"\n', "mask_threshold"),
        ("output_names = []\n", "output_names"),
        ("long_side = 7\n", "long_side"),
        ("input_name = 3\n", "input_name"),
    ],
)
def test_spec_validation_errors_name_the_key_and_the_file(text, key, tmp_path):
    path = write_spec(tmp_path / "bad_spec.toml", text)
    with pytest.raises(ModelSpecError) as info:
        load_spec(path)
    assert f"'{key}'" in str(info.value) and str(path) in str(info.value)


def test_spec_round_trip_and_known_keys(tmp_path):
    path = write_spec(
        tmp_path / "s.toml",
        'input_size = [256, 384]\nmean = [0.485, 0.456, 0.406]\nstd = [0.229, 0.224, 0.225]\ninput_name = "x"\n'
        'output_names = ["d", "m"]\noutput_kind = "disparity"\ndisparity_eps = 0.001\nmask_threshold = 0.3\nbatch_size = 2\n',
    )
    spec = load_spec(path)
    assert spec.input_size == (256, 384) and spec.output_names == ("d", "m") and spec.batch_size == 2
    assert set(spec.to_dict()) == set(SPEC_KEYS) - {"batch_size"}  # batch size never changes labels
    with pytest.raises(ModelSpecError, match="not valid TOML"):
        load_spec(write_spec(tmp_path / "broken.toml", "mean = [1, 2\n"))
    with pytest.raises(ModelSpecError, match="does not exist"):
        load_spec(tmp_path / "nope.toml")


def test_spec_input_size_must_agree_with_a_fixed_onnx_model(tmp_path):
    path = make_onnx_depth_model(tmp_path / "s.onnx", size=STATIC_HW)
    with pytest.raises(ModelSpecError, match=r"'input_size' = \[64, 64\].*\[32, 48\]"):
        OnnxDepthModel(path, spec={"input_size": [64, 64]})


def test_sibling_spec_is_found_and_explicit_spec_wins(tmp_path):
    path = make_onnx_depth_model(tmp_path / "model.onnx", dynamic=True)
    write_spec(tmp_path / "model.toml", "long_side = 256\nmultiple_of = 32\nbatch_size = 2\n")
    model = OnnxDepthModel(path)
    assert model.input_size_for(900, 1600) == (160, 256) and model.batch_size == 2
    explicit = OnnxDepthModel(path, spec=write_spec(tmp_path / "other.toml", "long_side = 518\n"), batch_size=5)
    assert explicit.input_size_for(900, 1600) == (294, 518) and explicit.batch_size == 5


# --- identity, loading errors, dispatch --------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_identity_has_backend_file_and_hashlib_sha256(backend, tmp_path):
    path = build(backend, tmp_path, "ident", dynamic=True)
    model = open_model(backend, path)
    ident = model.identity
    assert ident["backend"] == backend and ident["file"] == path.name
    assert ident["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert ident["spec"]["long_side"] == 518
    # batch size does not change the labels, so it does not change the identity key
    assert model_identity_key(open_model(backend, path, batch_size=1).identity) == model_identity_key(ident)


def test_model_identity_key_is_order_independent_and_sensitive_to_spec():
    a = {"backend": "onnx", "file": "m.onnx", "sha256": "ab", "spec": {"mean": (0.5, 0.5, 0.5), "std": [1, 1, 1]}}
    b = {"spec": {"std": [1, 1, 1], "mean": [0.5, 0.5, 0.5]}, "sha256": "ab", "file": "m.onnx", "backend": "onnx"}
    assert model_identity_key(a) == model_identity_key(b)
    c = dict(a, spec={"mean": [0.5, 0.5, 0.4], "std": [1, 1, 1]})
    assert model_identity_key(c) != model_identity_key(a)
    assert model_identity_key({"backend": "sim", "seed": np.int64(3)}) == '{"backend":"sim","seed":3}'


@pytest.mark.parametrize("backend", BACKENDS)
def test_missing_or_corrupt_weights_raise_errors_naming_the_path(backend, tmp_path):
    cls = OnnxDepthModel if backend == "onnx" else TorchScriptDepthModel
    missing = tmp_path / "nowhere" / "model.bin"
    with pytest.raises(ModelLoadError, match="not found") as info:
        cls(missing)
    assert str(missing) in str(info.value)
    corrupt = tmp_path / "corrupt.weights"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ModelLoadError) as info:
        cls(corrupt)
    assert str(corrupt) in str(info.value)


def test_load_model_dispatches_on_scheme_and_suffix(tmp_path):
    onnx_path = make_onnx_depth_model(tmp_path / "m.onnx", dynamic=True)
    ts_path = make_torchscript_depth_model(tmp_path / "m.ts")
    write_spec(tmp_path / "spec.toml", "batch_size = 3\n")
    assert isinstance(load_model(str(onnx_path), device="cpu"), OnnxDepthModel)
    assert isinstance(load_model(f"onnx:{onnx_path}", device="cpu"), OnnxDepthModel)
    assert isinstance(load_model(str(ts_path), device="cpu"), TorchScriptDepthModel)
    m = load_model(f"torchscript:{ts_path}", model_spec=str(tmp_path / "spec.toml"), device="cpu")
    assert isinstance(m, TorchScriptDepthModel) and m.batch_size == 3
    assert load_model(f"onnx:{onnx_path}", batch_size=7, device="cpu").batch_size == 7
    for bad in ("foo:bar.onnx", str(tmp_path / "model.bin"), "onnx:"):
        with pytest.raises(ValueError, match="accepted forms") as info:
            load_model(bad)
        assert "torchscript:PATH" in str(info.value)
    with pytest.raises(ModelLoadError, match="not found"):
        load_model(str(tmp_path / "absent.pth"))


def test_load_model_sim_and_moge_are_imported_lazily(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="dataset root"):
        load_model("sim")
    calls = {}

    class FakeSim:
        def __init__(self, dataset_root, seed=0, batch_size=8):
            calls["sim"] = (dataset_root, batch_size)

    class FakeMoGe:
        def __init__(self, path, **kwargs):
            calls["moge"] = (path, kwargs)

    monkeypatch.setitem(sys.modules, "labelgen.depth.sim", types.SimpleNamespace(SimModel=FakeSim))
    monkeypatch.setitem(sys.modules, "labelgen.depth.moge", types.SimpleNamespace(MoGeModel=FakeMoGe))
    load_model("sim", dataset_root=str(tmp_path), batch_size=2)
    load_model("moge:/weights/moge2.pt", device="cpu")
    assert calls == {"sim": (str(tmp_path), 2), "moge": ("/weights/moge2.pt", {"device": "cpu"})}


def test_load_model_moge_without_backend_module_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "labelgen.depth.moge", None)  # import of it raises ImportError
    with pytest.raises(ModelLoadError, match="MoGe backend is not available"):
        load_model("moge:/weights/moge2.pt")


def test_onnx_identity_hashes_external_weight_files(tmp_path):
    onnx = pytest.importorskip("onnx")
    src = make_onnx_depth_model(tmp_path / "inline.onnx", size=STATIC_HW)
    proto = onnx.load(str(src))
    out = tmp_path / "ext.onnx"
    onnx.save_model(proto, str(out), save_as_external_data=True, location="ext.onnx.data", size_threshold=0)
    model = OnnxDepthModel(out)
    data = (tmp_path / "ext.onnx.data").read_bytes()
    assert model.identity["external_data"] == {"ext.onnx.data": hashlib.sha256(data).hexdigest()}
    assert "external_data" not in OnnxDepthModel(src).identity
    ok(model.predict(inputs_of(np.full((40, 60, 3), 200, np.uint8)))[0])


# --- the model boundary: predict_checked ------------------------------------------------------------


class FakeModel:
    """A python-style model: predict(inputs) only; ``behave(inputs)`` decides what a call does."""

    def __init__(self, behave=None, batch_size: int = 4) -> None:
        self.batch_size = batch_size
        self.identity = {"backend": "fake"}
        self.calls: list[list[str]] = []
        self.behave = behave

    def predict(self, inputs):
        self.calls.append([i.image_path for i in inputs])
        if self.behave is not None:
            return self.behave(inputs)
        return [good_output(i) for i in inputs]


def good_output(inp, dtype=np.float32) -> DepthOutput:
    h, w = inp.image.shape[:2]
    return DepthOutput(depth=np.full((h, w), 7, dtype=dtype), mask=np.ones((h, w), bool))


def sized_inputs(*shapes) -> list[DepthInput]:
    return [DepthInput(np.zeros((*hw, 3), np.uint8), np.eye(3), f"cam/img{i}.jpg") for i, hw in enumerate(shapes)]


def test_predict_checked_batches_by_size_and_batch_size_and_keeps_input_order():
    model = FakeModel(batch_size=2)
    inputs = sized_inputs((4, 6), (5, 6), (4, 6), (4, 6), (5, 6))
    out = predict_checked(model, inputs)
    assert [o.depth.shape for o in out] == [(4, 6), (5, 6), (4, 6), (4, 6), (5, 6)]
    assert model.calls == [["cam/img0.jpg", "cam/img2.jpg"], ["cam/img3.jpg"], ["cam/img1.jpg", "cam/img4.jpg"]]
    assert predict_checked(model, []) == []


def test_predict_checked_retries_a_failing_batch_one_image_at_a_time():
    def poisoned(inputs):
        if any(i.image_path == "cam/img1.jpg" for i in inputs):
            raise RuntimeError("CUDA error: an illegal memory access")
        return [good_output(i) for i in inputs]

    model = FakeModel(poisoned, batch_size=3)
    out = predict_checked(model, sized_inputs((4, 6), (4, 6), (4, 6)))
    assert isinstance(out[1], DepthModelError)
    assert str(out[1]).startswith("cam/img1.jpg: model fake failed: RuntimeError: CUDA error")
    assert isinstance(out[0], DepthOutput) and isinstance(out[2], DepthOutput)
    assert model.calls == [
        ["cam/img0.jpg", "cam/img1.jpg", "cam/img2.jpg"],
        ["cam/img0.jpg"],
        ["cam/img1.jpg"],
        ["cam/img2.jpg"],
    ]


@pytest.mark.parametrize(
    "result",
    [
        lambda inputs: [good_output(i) for i in inputs][:-1],  # one output short
        lambda inputs: None,  # not a list at all
        lambda inputs: [good_output(inputs[0])] * (len(inputs) + 1),
    ],
)
def test_wrong_number_of_outputs_is_a_batch_failure_retried_per_image(result):
    def behave(inputs):
        return result(inputs) if len(inputs) > 1 else [good_output(i) for i in inputs]

    out = predict_checked(FakeModel(behave, batch_size=2), sized_inputs((4, 6), (4, 6)))
    assert all(isinstance(o, DepthOutput) for o in out)


@pytest.mark.parametrize("exc", [SystemExit(3), KeyboardInterrupt(), GeneratorExit(), MemoryError()])
def test_base_exceptions_of_model_code_are_per_image_errors_off_the_main_thread(exc):
    # The pipeline calls the model on a worker thread: whatever model code raises there is a row error.
    import concurrent.futures

    def raising(inputs):
        raise exc

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        out = pool.submit(predict_checked, FakeModel(raising, batch_size=2), sized_inputs((4, 6), (4, 6))).result()
    assert all(isinstance(o, DepthModelError) for o in out)
    assert type(exc).__name__ in str(out[0]) and "cam/img0.jpg" in str(out[0])


def test_system_exit_in_a_model_is_a_row_error_and_ctrl_c_on_the_main_thread_propagates():
    def exits(inputs):
        raise SystemExit("model code called sys.exit")

    out = predict_checked(FakeModel(exits), sized_inputs((4, 6)))
    assert isinstance(out[0], DepthModelError) and "SystemExit: model code called sys.exit" in str(out[0])

    def interrupted(inputs):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        predict_checked(FakeModel(interrupted), sized_inputs((4, 6)))


@pytest.mark.parametrize("dtype", [np.float16, np.float64, np.int32, np.uint16, np.int64, bool])
def test_output_of_another_real_dtype_is_converted_to_float32(dtype):
    model = FakeModel(lambda inputs: [good_output(i, dtype) for i in inputs])
    (out,) = predict_checked(model, sized_inputs((4, 6)))
    assert isinstance(out, DepthOutput) and out.depth.dtype == np.float32 and out.mask.dtype == bool
    assert out.depth[0, 0] == (1.0 if dtype is bool else 7.0)


@pytest.mark.parametrize(
    "bad, message",
    [
        (lambda o: DepthOutput(o.depth.astype(object), o.mask), "dtype object"),
        (lambda o: DepthOutput(o.depth.astype(np.complex64), o.mask), "dtype complex64"),
        (lambda o: DepthOutput(o.depth, o.mask.astype("U1")), "mask has dtype <U1"),
        (lambda o: DepthOutput(o.depth[:-1], o.mask), "shape (3, 6)"),
        (lambda o: (o.depth, o.mask), "tuple, expected a DepthOutput"),
        (lambda o: None, "NoneType, expected a DepthOutput"),
        (lambda o: DepthOutput(np.full_like(o.depth, 1e300, dtype=np.float64), o.mask), "NaN or infinite"),
        (lambda o: DepthOutput(-o.depth, o.mask), "negative depth on 24"),
        (lambda o: DepthOutput([[1.0, 2.0], [3.0]], o.mask), "not an array"),
    ],
)
def test_unusable_output_is_a_row_error_never_an_exception(bad, message):
    def behave(inputs):
        outs = [good_output(i) for i in inputs]
        outs[1] = bad(outs[1])
        return outs

    out = predict_checked(FakeModel(behave), sized_inputs((4, 6), (4, 6), (4, 6)))
    assert isinstance(out[0], DepthOutput) and isinstance(out[2], DepthOutput)
    assert isinstance(out[1], DepthModelError) and "cam/img1.jpg" in str(out[1]) and message in str(out[1])


def test_invalid_pixels_may_hold_anything_and_error_items_pass_through():
    def behave(inputs):
        o = good_output(inputs[0])
        o.depth[0, :] = np.nan
        o.depth[1, :] = -5
        o.mask[:2, :] = False
        return [o, DepthModelError("cam/img1.jpg: no truth file"), DepthModelError("decoder says no")]

    out = predict_checked(FakeModel(behave), sized_inputs((4, 6), (4, 6), (4, 6)))
    assert isinstance(out[0], DepthOutput) and not out[0].mask[:2].any()
    assert str(out[1]) == "cam/img1.jpg: no truth file"
    assert str(out[2]) == "cam/img2.jpg: decoder says no"


def test_bad_input_or_failing_batch_key_is_a_row_error_before_the_model_runs():
    class Keyed(FakeModel):
        def batch_key(self, inp):
            if inp.image_path == "cam/img2.jpg":
                raise ValueError("K is singular")
            return "one"

    model = Keyed()
    inputs = sized_inputs((4, 6), (4, 6), (4, 6))
    inputs[0] = DepthInput(np.zeros((4, 6), np.uint8), np.eye(3), "cam/gray.jpg")
    out = predict_checked(model, inputs)
    assert isinstance(out[0], DepthModelError) and "cam/gray.jpg: image must be (H, W, 3) uint8" in str(out[0])
    assert isinstance(out[2], DepthModelError) and "K is singular" in str(out[2])
    assert isinstance(out[1], DepthOutput) and model.calls == [["cam/img1.jpg"]]


def test_validate_output_fast_path_and_slow_path_agree():
    rng = np.random.default_rng(14)
    depth = rng.uniform(0, 5, (30, 40)).astype(np.float32)
    mask = rng.random((30, 40)) < 0.7
    a = validate_output(DepthOutput(depth, mask), 30, 40, "x.jpg")
    depth2 = depth.copy()
    depth2[~mask] = np.nan  # forces the masked check; valid pixels unchanged
    b = validate_output(DepthOutput(depth2, mask), 30, 40, "x.jpg")
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.depth[mask], b.depth[mask])
