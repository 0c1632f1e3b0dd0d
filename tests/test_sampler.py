"""labelgen.torch.DVGTBatches / DVGTSampler: batches built the way DVGT trains, over a real tiny build.

One synthetic world (2 scenes x 3 keyframes, six 96x54 cameras) built with the ``sim`` model, and
a copy of it as a second label folder; geometry rules are also checked on synthetic arrays of
nuScenes-like (1600x900) and KITTI-like (1242x375) sizes.
"""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from buildkit import nuscenes_build_args
from click.testing import CliRunner
from torch.utils.data import DataLoader

from labelgen.cli import cli
from labelgen.geometry import inv_T
from labelgen.reader import LabelSet, ReaderError
from labelgen.torch import (
    DVGT_SHORT_SIZES,
    DVGTBatches,
    DVGTSampler,
    crop_size,
    fit_view,
    resized_size,
)


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> tuple[Path, Path]:
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("sampler")
    world = generate_world(base, scenes=2, samples=3, seed=5, width=96, height=54).root
    out = base / "labels"
    result = CliRunner().invoke(cli, nuscenes_build_args(world, out))
    assert result.exit_code == 0, result.output
    second = base / "labels-b"
    shutil.copytree(out, second)
    return out, second


def _nearest_gap(values: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Distance of each value to the nearest allowed one."""
    pool = np.unique(allowed.astype(np.float64))
    i = np.clip(np.searchsorted(pool, values), 1, len(pool) - 1)
    return np.minimum(np.abs(values - pool[i - 1]), np.abs(values - pool[i]))


def _same(a: dict, b: dict) -> bool:
    return (
        a["plan"] == b["plan"]
        and all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor) and k != "points")
        and torch.equal(torch.nan_to_num(a["points"]), torch.nan_to_num(b["points"]))
    )


def test_resize_and_crop_sizes_follow_the_recipe():
    assert resized_size(1600, 900) == (518, 291)  # what label_long_side = 518 stores
    assert resized_size(1242, 375) == (518, 156)
    assert resized_size(96, 54) == (518, 291)  # small images are enlarged
    assert resized_size(375, 1242) == (156, 518)
    for short in DVGT_SHORT_SIZES:
        assert crop_size([(1600, 900)], short) == (512, short)
        assert crop_size([(1242, 375)], short) == (512, 144)  # 156 px: the largest multiple of 16 that fits
        assert crop_size([(375, 1242)], short) == (144, 512)  # whatever the aspect
    # One size per batch: the most constraining camera decides the fall-back.
    assert crop_size([(1600, 900), (1242, 375)], 224) == (512, 144)
    assert crop_size([(1920, 1280), (1920, 886)], 224) == (512, 224)  # Waymo: 345 and 239 px tall
    with pytest.raises(ReaderError, match="mix landscape and portrait"):
        crop_size([(1600, 900), (900, 1600)], 160)


def _scene_image(width: int, height: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    depth = rng.uniform(2.0, 60.0, (height, width)).astype(np.float32)
    depth[rng.random((height, width)) < 0.3] = 0.0  # holes: no depth
    K = np.array([[0.8 * width, 0.0, 0.51 * width], [0.0, 0.8 * width, 0.49 * height], [0.0, 0.0, 1.0]])
    return image, depth, K


def test_a_label_at_the_resized_size_is_only_cropped():
    # nuScenes-like 1600x900 image, label stored at label_long_side = 518 (518x291, K scaled).
    image, _, K = _scene_image(1600, 900, 0)
    _, label, _ = _scene_image(518, 291, 1)
    K_label = np.diag([518 / 1600, 291 / 900, 1.0]) @ K
    img, depth, K_out, resampled = fit_view(image, label, K_label, (518, 291), (512, 176))
    assert not resampled and img.shape == (176, 512, 3) and depth.shape == (176, 512)
    x0, y0 = (518 - 512) // 2, (291 - 176) // 2
    assert np.array_equal(depth, label[y0 : y0 + 176, x0 : x0 + 512])  # bit-identical: no resampling
    assert np.allclose(K_out, K_label - np.array([[0, 0, x0], [0, 0, y0], [0, 0, 0]]))


@pytest.mark.parametrize("size, sparse", [((1600, 900), False), ((1242, 375), False), ((1242, 375), True)])
def test_a_resampled_label_never_blends_depths(size, sparse):
    width, height = size
    image, label, K = _scene_image(width, height, 2)
    out = crop_size([size], 224)
    img, depth, K_out, resampled = fit_view(image, label, K, size, out, sparse=sparse)
    assert resampled and depth.shape == (out[1], out[0]) and img.shape == (out[1], out[0], 3)
    values = set(np.unique(label).tolist())
    assert set(np.unique(depth).tolist()) <= values  # every stored value is a source value or 0
    assert (depth == 0).any() and (depth > 0).mean() > 0.3


def test_the_adjusted_intrinsics_map_each_cropped_pixel_to_its_source_pixel():
    # A point that projects to pixel centre (i + 0.5, j + 0.5) of the crop projects, with the
    # label's K, to the source position of that pixel (scale, then the crop offset).
    _, _, K = _scene_image(1242, 375, 3)
    out = crop_size([(1242, 375)], 224)
    img, _, K_out, _ = fit_view(np.zeros((375, 1242, 3), np.uint8), None, K, (1242, 375), out)
    wr, hr = resized_size(1242, 375)
    x0, y0 = (wr - out[0]) // 2, (hr - out[1]) // 2
    u, v = np.meshgrid(np.arange(out[0]) + 0.5, np.arange(out[1]) + 0.5)
    rays = np.linalg.inv(K_out) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    src = K @ rays
    src = src[:2] / src[2]
    assert np.allclose(src[0], (u.ravel() + x0) * 1242 / wr) and np.allclose(src[1], (v.ravel() + y0) * 375 / hr)


def test_batch_points_reproject_onto_their_pixels_with_the_adjusted_K(folders):
    data = DVGTBatches([folders[0]])
    sampler = DVGTSampler(data, batches=2, seed=1)
    labels = LabelSet(folders[0])
    for plan in sampler:
        batch = data[plan]
        T, V = len(plan.frames), len(plan.cameras)
        W, H = plan.size
        assert batch["images"].shape == (T, V, 3, H, W) and batch["points"].shape == (T, V, H, W, 3)
        assert torch.allclose(batch["ego_poses"][0], torch.eye(4, dtype=torch.float64), atol=1e-9)
        checked = 0
        for t in range(T):
            for v in range(V):
                ok = batch["valid"][t, v].numpy()
                if not ok.any():
                    continue
                pts = batch["points"][t, v].numpy()[ok].astype(np.float64)
                cam = (inv_T(batch["cam_to_ref"][t, v].numpy()) @ np.c_[pts, np.ones(len(pts))].T)[:3]
                uvw = batch["intrinsics"][t, v].numpy() @ cam
                rows, cols = np.nonzero(ok)
                assert np.allclose(uvw[0] / uvw[2], cols + 0.5, atol=2e-3)
                assert np.allclose(uvw[1] / uvw[2], rows + 0.5, atol=2e-3)
                # Depths are stored label values (nearest, never blended).
                (row,) = labels.rows(plan.scene, frame_index=plan.frames[t], camera=plan.cameras[v])
                label = labels.decode_depth(row) if batch["dense"][t, v] else labels.decode_lidar(row)
                assert _nearest_gap(cam[2], label[label > 0]).max() < 1e-5 * cam[2].max()
                checked += 1
        assert checked > 0
        # The reference frame is the ego frame of the batch's first frame.
        first = labels.frame_poses(plan.scene)[plan.frames[0]]
        row = next(labels.rows(plan.scene, frame_index=plan.frames[0], camera=plan.cameras[0]))
        T_world_cam = np.asarray(row["T_world_ego"]).reshape(4, 4) @ np.asarray(row["T_ego_cam"]).reshape(4, 4)
        assert np.allclose(batch["cam_to_ref"][0, 0].numpy(), inv_T(first) @ T_world_cam)


def test_views_and_frames_follow_floor_48_over_v(folders):
    data = DVGTBatches([folders[0]])
    assert data.labels[0]._scene_tables == {}  # the index holds a few columns, not the scene tables
    sampler = DVGTSampler(data, batches=300, seed=0)
    views = Counter()
    for plan in sampler:
        v, t = len(plan.cameras), len(plan.frames)
        views[v] += 1
        assert t * v <= 48 and t == min(48 // v, 3)  # the scenes have 3 frames
        frames = data.scenes[0][plan.scene].frames
        i = frames.index(plan.frames[0])
        assert plan.frames == frames[i : i + t]  # consecutive
    assert set(views) == {2, 3, 4, 5, 6}
    # A long scene gives exactly floor(48 / v) frames; a smaller budget gives floor(12 / v).
    scene = data._scene_lists[0][0]
    data.scenes[0][scene].frames = tuple(range(100))
    for budget in (48, 12):
        data.max_images = budget
        for i in range(200):
            plan = data.plan(np.random.default_rng([3, i]))
            if plan.scene == scene:
                assert len(plan.frames) == budget // len(plan.cameras)
                assert len(plan.frames) * len(plan.cameras) <= budget


def test_kitti_like_rows_fall_back_to_144(folders):
    data = DVGTBatches([folders[0]])
    for entry in data.scenes[0].values():
        entry.sizes = {c: (1242, 375) for c in entry.sizes}  # synthesised KITTI-like rows
    plans = [data.plan(np.random.default_rng([0, i])) for i in range(100)]
    assert {p.size for p in plans} == {(512, 144)}
    assert len({p.short_drawn for p in plans}) == len(DVGT_SHORT_SIZES)  # every size was drawn


def test_same_seed_same_batches_other_seed_other_batches(folders):
    data = DVGTBatches([folders[0]])
    a = [data[p] for p in DVGTSampler(data, batches=3, seed=11)]
    b = [data[p] for p in DVGTSampler(data, batches=3, seed=11)]
    assert all(_same(x, y) for x, y in zip(a, b))
    assert plans(data, 11) != plans(data, 12)
    assert plans(data, 11, epoch=0) != plans(data, 11, epoch=1)  # set_epoch gives another epoch
    assert plans(data, 11, epoch=1) == plans(data, 11, epoch=1)


def plans(data: DVGTBatches, seed: int, epoch: int = 0) -> list[tuple]:
    sampler = DVGTSampler(data, batches=20, seed=seed)
    sampler.set_epoch(epoch)
    return [(p.scene, p.frames, p.cameras, p.size) for p in sampler]


def test_a_dataloader_with_two_workers_yields_the_in_process_batches(folders):
    data = DVGTBatches([folders[0]])
    sampler = DVGTSampler(data, batches=4, seed=5)
    sampler.set_epoch(2)
    here = [data[p] for p in sampler]
    loaded = list(DataLoader(data, sampler=sampler, batch_size=None, num_workers=2))
    assert len(loaded) == len(here) == 4
    assert all(_same(x, y) for x, y in zip(here, loaded))


def test_dataset_weights_are_respected(folders):
    data = DVGTBatches({folders[0]: 3.0, folders[1]: 1.0})
    assert data.weights == [0.75, 0.25]
    counts = Counter(p.source for p in DVGTSampler(data, batches=2000, seed=4))
    assert abs(counts[0] / 2000 - 0.75) < 0.04  # ~4.4 standard deviations
    with pytest.raises(ReaderError, match="weights must be positive"):
        DVGTBatches({folders[0]: 0.0})


def test_indexing_without_a_plan_is_a_clear_error(folders):
    data = DVGTBatches([folders[0]])
    with pytest.raises(TypeError, match="indexed by BatchPlan"):
        data[0]
