"""Depth / error colours: the no-label colour is never a map colour, clipping, ranges, colour bars,
and the audit / inspect panels drawn with them."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from labelgen.audit import colormap as cm
from labelgen.audit import inspect as ins
from labelgen.manifests import store
from labelgen.manifests.codec import decode_depth, encode_depth_png16


def _dist(rgb: np.ndarray, colour) -> np.ndarray:
    return np.sqrt(((rgb.reshape(-1, 3).astype(np.float64) - np.asarray(colour, np.float64)) ** 2).sum(axis=1))


def _any_depths() -> np.ndarray:
    """Valid depths from micrometres to a thousand kilometres, float32 extremes included."""
    rng = np.random.default_rng(0)
    d = np.concatenate(
        [
            np.geomspace(1e-6, 1e6, 5000),
            rng.uniform(0, 300, 5000),
            [np.finfo(np.float32).tiny, np.finfo(np.float32).max, 1e-30, 1e30],
        ]
    )
    return d[d > 0]


@pytest.mark.parametrize("vmin, vmax", [(1.0, 80.0), (2.3, 41.7), (0.01, 0.02), (50.0, 50.0), (10.0, 1.0)])
@pytest.mark.parametrize("no_label", [cm.NO_LABEL, (255, 255, 255)])
def test_the_no_label_colour_never_appears_in_valid_pixels_for_any_depth(vmin, vmax, no_label):
    d = _any_depths()
    rgb = cm.colorize_depth(d, vmin, vmax, no_label=no_label)
    assert rgb.shape == (d.size, 3) and rgb.dtype == np.uint8
    assert _dist(rgb, no_label).min() >= cm.MIN_NO_LABEL_DISTANCE  # not even near it (far / clipped included)
    assert _dist(cm.lut("depth"), no_label).min() >= cm.MIN_NO_LABEL_DISTANCE


@pytest.mark.parametrize("no_label", [cm.NO_LABEL, (255, 255, 255)])
def test_zero_nan_negative_and_inf_depth_map_to_the_no_label_colour(no_label):
    d = np.array([[0.0, np.nan, -3.0], [np.inf, -np.inf, 5.0]], np.float32)
    rgb = cm.colorize_depth(d, 1.0, 80.0, no_label=no_label)
    assert rgb.shape == (2, 3, 3)
    invalid = ~(np.isfinite(d) & (d > 0))
    assert np.all(rgb[invalid] == np.asarray(no_label, np.uint8))
    assert _dist(rgb[~invalid], no_label).min() >= cm.MIN_NO_LABEL_DISTANCE


def test_error_colours_never_use_the_no_label_colour_and_nan_does():
    rel = np.concatenate([np.linspace(0, 5, 2000), [1e9, np.nan, -1.0]])
    rgb = cm.colorize_error(rel, 0.5)
    assert _dist(rgb[:-2], cm.NO_LABEL).min() >= cm.MIN_NO_LABEL_DISTANCE
    assert np.all(rgb[-2:] == np.asarray(cm.NO_LABEL, np.uint8))
    np.testing.assert_array_equal(rgb[0], cm.lut("error")[0])  # 0 error
    np.testing.assert_array_equal(rgb[-3], cm.lut("error")[-1])  # above the cap: the cap's colour


def test_depth_is_clipped_into_the_end_colours_near_red_far_blue_and_no_end_is_near_black():
    table = cm.lut("depth")
    lo, hi = 5.0, 40.0
    rgb = cm.colorize_depth(np.array([0.001, 4.9, 5.0, 40.0, 41.0, 1e6]), lo, hi)
    for k in (0, 1, 2):
        np.testing.assert_array_equal(rgb[k], table[0])
    for k in (3, 4, 5):
        np.testing.assert_array_equal(rgb[k], table[-1])
    near, far = table[0].astype(int), table[-1].astype(int)
    assert near[0] > near[2] + 100 and far[2] > far[0] + 100  # red near, blue far
    assert _dist(table, (0, 0, 0)).min() > 150  # a far sky is never drawn near-black
    assert _dist(table, (255, 255, 255)).min() > 150
    assert len({tuple(c) for c in table}) > 200  # a real ramp, not a handful of colours


def test_a_no_label_colour_the_map_uses_is_refused():
    with pytest.raises(ValueError, match="too close to a colour of the depth map"):
        cm.colorize_depth(np.ones(3), 1, 2, no_label=tuple(int(c) for c in cm.lut("depth")[128]))
    with pytest.raises(ValueError, match="too close to a colour of the error map"):
        cm.colorize_error(np.ones(3), 1, no_label=(240, 230, 50))  # viridis ends in this yellow
    with pytest.raises(ValueError, match="0-255"):
        cm.colorize_depth(np.ones(3), 1, 2, no_label=(300, 0, 0))


def test_depth_range_is_the_1st_to_99th_percentile_of_the_first_map_with_valid_depth():
    rng = np.random.default_rng(1)
    lidar = np.zeros((50, 60), np.float32)
    lidar[rng.integers(0, 50, 400), rng.integers(0, 60, 400)] = rng.uniform(2, 70, 400)
    lidar[0, 0] = np.nan
    dense = np.full((50, 60), 500.0, np.float32)
    lo, hi = cm.depth_range(lidar, dense)
    v = lidar[np.isfinite(lidar) & (lidar > 0)]
    assert (lo, hi) == pytest.approx(tuple(np.percentile(v, [1, 99])))
    assert cm.depth_range(None, np.zeros((4, 4)), dense) == pytest.approx((500.0, 500.0 * 1.001 + 1e-3))
    assert cm.depth_range(None, np.zeros(3)) == cm.FIXED_DEPTH_RANGE_M


def test_colour_bar_strip_shows_the_ramp_and_the_no_label_swatch_only_when_asked():
    with_swatch = cm.colorbar_strip(480, 3.0, 70.0)
    without = cm.colorbar_strip(480, 3.0, 70.0, no_label=None, title="depth")
    assert with_swatch.shape[1] == 480 and 30 <= with_swatch.shape[0] <= 60
    magenta = np.all(with_swatch == np.asarray(cm.NO_LABEL, np.uint8), axis=2)
    assert magenta.sum() > 20 and not np.all(without == np.asarray(cm.NO_LABEL, np.uint8), axis=2).any()
    for strip in (with_swatch, without):
        flat = {tuple(c) for c in strip.reshape(-1, 3)}
        assert tuple(cm.lut("depth")[0]) in flat and tuple(cm.lut("depth")[-1]) in flat
    err = cm.colorbar_strip(480, 0.0, 0.5, kind="error", unit="%")
    assert tuple(cm.lut("error")[-1]) in {tuple(c) for c in err.reshape(-1, 3)}
    big = cm.add_colorbar(np.zeros((30, 1600, 3), np.uint8), 1.0, 80.0)
    assert big.shape[1] == 1600 and big.shape[0] > 30 + 60  # the bar scales with the panel
    assert cm.colorbar_strip(12, 1.0, 2.0).shape[1] == 12  # too narrow for a ramp: still a strip


def test_overlays_draw_far_depth_in_a_map_colour_and_no_label_in_magenta():
    h, w = 30, 40
    lidar = np.zeros((h, w), np.float32)
    lidar[20:, ::3] = np.linspace(3, 30, w)[::3]
    dense = np.full((h, w), 200.0, np.float32)  # a fully labelled far sky (png16 stores up to 256 m) ...
    dense[20:] = 10.0
    dense[5:8, 5:8] = 0.0  # ... with a hole
    row = {"width": w, "height": h, "lidar_depth": encode_depth_png16(lidar), "depth": encode_depth_png16(dense)}
    ov, legend = ins.render_overlays(row, np.full((h, w, 3), 90, np.uint8), dot_radius=0)
    assert legend["depth_range_from"] == "lidar" and legend["no_label_rgb"] == cm.NO_LABEL
    decoded = decode_depth(row["depth"])
    lo, hi = legend["depth_range_m"]
    np.testing.assert_array_equal(ov["depth"], cm.colorize_depth(decoded, lo, hi))
    hole = decoded == 0
    assert np.all(ov["depth"][hole] == np.asarray(cm.NO_LABEL, np.uint8))
    assert _dist(ov["depth"][~hole], cm.NO_LABEL).min() >= cm.MIN_NO_LABEL_DISTANCE
    np.testing.assert_array_equal(ov["depth"][0, 0], cm.lut("depth")[-1])  # sky: the far end colour (clipped)
    panels = ins.overlay_panels(ov, legend)
    for kind in ("lidar", "depth", "error"):
        assert panels[kind].shape[0] > h and panels[kind].shape[1] == w
        np.testing.assert_array_equal(panels[kind][:h], ov[kind])  # the bar is below, nothing covered
    assert panels["image"].shape == ov["image"].shape
    assert ins.overlay_panels(ov, legend, pad_image=True)["image"].shape == panels["depth"].shape


def test_a_row_without_a_dense_label_is_all_no_label():
    row = {"width": 8, "height": 6, "lidar_depth": None, "depth": None}
    ov, legend = ins.render_overlays(row, None)
    assert np.all(ov["depth"] == np.asarray(cm.NO_LABEL, np.uint8)) and legend["depth_range_from"] == "fixed"


def _demo_rows(build: Path) -> list[dict]:
    manifest = json.loads((build / "manifest.json").read_text())
    entry = manifest["shards"][0]
    return store.read_scene(build, build / entry["path"]).to_pylist()


def test_audit_and_inspect_panels_of_the_demo_build_use_the_shared_colours(injected_demo_build, tmp_path):
    from labelgen.audit.data import Example
    from labelgen.audit.plots import THUMB_WIDTH, example_pngs

    rows = [r for r in _demo_rows(injected_demo_build) if r["depth"] is not None]
    row = max(rows, key=lambda r: int((decode_depth(r["depth"]) == 0).sum()))  # the row with most holes
    depth = decode_depth(row["depth"])
    ov, legend = ins.render_overlays(row, None)
    lo, hi = legend["depth_range_m"]
    np.testing.assert_array_equal(ov["depth"], cm.colorize_depth(depth, lo, hi))
    # Audit: every panel but the image has a bar below; the depth panel is only map or no-label colours.
    pngs, _ = example_pngs(Example("a", 0, row, 1.0, None, None))
    imgs = {k: cv2.imdecode(np.frombuffer(v, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for k, v in pngs.items()}
    th = round(depth.shape[0] * THUMB_WIDTH / depth.shape[1])
    assert {k: im.shape[1] for k, im in imgs.items()} == dict.fromkeys(ins.OVERLAY_KINDS, THUMB_WIDTH)
    assert len({im.shape[0] for im in imgs.values()}) == 1 and imgs["depth"].shape[0] > th
    allowed = {tuple(c) for c in cm.lut("depth")} | {cm.NO_LABEL}
    assert {tuple(c) for c in imgs["depth"][:th].reshape(-1, 3)} <= allowed
    # Inspect --save writes the same panels at the label size.
    paths = ins.save_overlays(ov, tmp_path, "x", legend=legend)
    saved = cv2.imread(str(paths["depth"]))[..., ::-1]
    np.testing.assert_array_equal(saved[: depth.shape[0]], ov["depth"])
    assert saved.shape[0] > depth.shape[0]
