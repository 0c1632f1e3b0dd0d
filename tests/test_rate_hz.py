"""Subsampling by time (``rate_hz``) in every adapter, and the legacy ``stride``.

The rule (:mod:`labelgen.adapters.sampling`): keep the first native frame, then each frame at
least ``1 / rate_hz - period / 2`` after the last kept one (period = median native frame spacing);
``rate_hz`` 0 or inf keeps every frame; kept frames are numbered 0, 1, 2, ...; ``stride`` (every
stride-th native frame) stays for compatibility and excludes ``rate_hz``.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))

from ddad_fixture import _SAMPLE_STEP, write_ddad_fixture  # noqa: E402
from kitti_fixture import DRIVE, write_kitti_fixture  # noqa: E402
from openscene_fixture import write_openscene_fixture  # noqa: E402
from tiny_models import make_onnx_depth_model  # noqa: E402
from waymo_fixture import write_waymo_fixture  # noqa: E402

from labelgen.adapters import DatasetError, describe_options, get_adapter, make_options, open_adapter  # noqa: E402
from labelgen.adapters.sampling import DEFAULT_RATE_HZ, native_period_us, select_by_rate  # noqa: E402
from labelgen.cli import cli  # noqa: E402

DATASETS = ("nuscenes", "kitti", "ddad", "waymo", "openscene")
REAL_DDAD = (Path(__file__).parents[1] / ".." / "shared" / "data" / "real" / "ddad").resolve()


# ------------------------------------------------------------------------------------------------
# The rule


def test_10hz_with_jitter_keeps_every_fifth_frame_at_2hz() -> None:
    ts = [1_000_000 + 100_000 * k + (k * 37) % 23 for k in range(23)]
    assert native_period_us(ts) == pytest.approx(100_000, abs=30)
    assert select_by_rate(ts, 2.0) == [0, 5, 10, 15, 20]
    assert select_by_rate(ts, 1.0) == [0, 10, 20]
    assert select_by_rate(ts, 10.0) == list(range(23))
    assert select_by_rate(ts, 5.0) == list(range(0, 23, 2))


def test_2hz_and_1hz_native_frames_are_all_kept_at_2hz() -> None:
    two = [k * 500_000 + (-1) ** k * 800 for k in range(8)]  # nuScenes-like keyframes with jitter
    assert select_by_rate(two, 2.0) == list(range(8))
    assert select_by_rate(two, 1.0) == [0, 2, 4, 6]
    one = [k * 1_000_000 for k in range(5)]
    assert select_by_rate(one, 2.0) == list(range(5))


def test_a_missing_native_frame_shifts_the_selection_to_the_next_frame() -> None:
    ts = [100_000 * k for k in range(15) if k != 5]  # frame 5 lost
    kept = [ts[i] // 100_000 for i in select_by_rate(ts, 2.0)]
    assert kept == [0, 6, 11]  # not [0, 10] (a hole) and not a neighbour before the threshold


@pytest.mark.parametrize("rate", [0.0, math.inf])
def test_rate_zero_or_inf_keeps_every_native_frame(rate: float) -> None:
    ts = [100_000 * k for k in range(7)]
    assert select_by_rate(ts, rate) == list(range(7))


def test_no_or_one_frame() -> None:
    assert select_by_rate([], 2.0) == [] and select_by_rate([5], 2.0) == [0]


# ------------------------------------------------------------------------------------------------
# Options: every adapter has rate_hz; stride and rate_hz exclude each other


@pytest.mark.parametrize("name", DATASETS)
def test_every_adapter_has_rate_hz_default_2_with_help(name: str) -> None:
    opts = {o[0]: o for o in describe_options(name)}
    _, type_str, default, help_text = opts["rate_hz"]
    assert (type_str, default) == ("float >= 0", 2.0) and DEFAULT_RATE_HZ == 2.0
    assert "1/rate_hz - half the native frame period" in help_text and "0 or inf = every native frame" in help_text
    assert make_options(name, {"rate_hz": "inf"}).rate_hz == math.inf
    assert make_options(name, {"rate_hz": "0"}).rate_hz == 0.0
    with pytest.raises(DatasetError, match=rf"{name} option rate_hz=-1: expected a number >= 0"):
        make_options(name, {"rate_hz": -1})


@pytest.mark.parametrize("name", ["kitti", "ddad", "waymo"])
def test_stride_and_rate_hz_together_are_refused(name: str) -> None:
    assert dict((o[0], o[2]) for o in describe_options(name))["stride"] is None  # "not given"
    with pytest.raises(DatasetError, match=rf"^{name} options stride=5 and rate_hz=2 exclude each other"):
        make_options(name, {"stride": 5, "rate_hz": 2})
    with pytest.raises(DatasetError, match=rf"^{name} options stride=5 and rate_hz=1 exclude each other"):
        get_adapter(name)(".", options=get_adapter(name).Options(stride=5, rate_hz=1.0))
    assert make_options(name, {"stride": "none", "rate_hz": 1}).rate_hz == 1.0  # stride not given


# ------------------------------------------------------------------------------------------------
# Per adapter


def test_nuscenes_keeps_every_2hz_keyframe_by_default_and_every_other_at_1hz(tmp_path: Path) -> None:
    from test_nuscenes import _write_fixture

    _write_fixture(tmp_path)
    default = open_adapter("nuscenes", tmp_path)
    assert [f.index for f in default.frames("scene-0001")] == [0, 1, 2]
    assert [(s.num_frames, s.skipped_frames) for s in default.scenes()] == [(3, 0)]
    slow = open_adapter("nuscenes", tmp_path, options={"rate_hz": 1})
    frames = list(slow.frames("scene-0001"))
    assert [f.meta["sample_token"] for f in frames] == ["sample0", "sample2"]
    assert [f.index for f in frames] == [0, 1]
    (scene,) = slow.scenes()
    assert (scene.num_frames, scene.num_images, scene.skipped_frames) == (2, 6, 1)
    assert len(list(open_adapter("nuscenes", tmp_path, options={"rate_hz": 0}).frames("scene-0001"))) == 3


def test_kitti_10hz_drive_keeps_every_fifth_frame_with_consecutive_indices(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=12)
    adapter = open_adapter("kitti", fx.root)
    frames = list(adapter.frames(DRIVE))
    assert [f.meta["frame_number"] for f in frames] == [0, 5, 10]
    assert [f.index for f in frames] == [0, 1, 2]
    (scene,) = adapter.scenes()
    assert (scene.num_frames, scene.num_images, scene.skipped_frames) == (3, 6, 9)
    assert len(list(open_adapter("kitti", fx.root, options={"rate_hz": "inf"}).frames(DRIVE))) == 12


def test_kitti_lost_frame_shifts_rate_selection_while_stride_leaves_a_hole(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=12, drop={"velodyne_points": [5]})
    by_rate = list(open_adapter("kitti", fx.root).frames(DRIVE))
    assert [(f.index, f.meta["frame_number"]) for f in by_rate] == [(0, 0), (1, 6), (2, 11)]
    by_stride = list(open_adapter("kitti", fx.root, options={"stride": 5}).frames(DRIVE))
    assert [(f.index, f.meta["frame_number"]) for f in by_stride] == [(0, 0), (2, 10)]  # the legacy grid


def test_ddad_1hz_scene_keeps_every_sample_at_the_default_rate(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=4, sample_step=10 * _SAMPLE_STEP)
    adapter = open_adapter("ddad", fx.root)
    frames = list(adapter.frames("000000"))
    assert np.all(np.diff([f.timestamp_us for f in frames]) == 1_000_000)  # 1 Hz
    assert [(f.index, f.meta["sample_index"]) for f in frames] == [(0, 0), (1, 1), (2, 2), (3, 3)]
    assert adapter.skipped_frames("000000") == 0
    assert len(list(open_adapter("ddad", fx.root, options={"stride": 5}).frames("000000"))) == 1  # what stride did


def test_ddad_10hz_scene_keeps_every_fifth_sample(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=11)
    adapter = open_adapter("ddad", fx.root)
    assert [(f.index, f.meta["sample_index"]) for f in adapter.frames("000000")] == [(0, 0), (1, 5), (2, 10)]
    assert adapter.skipped_frames("000000") == 8
    assert adapter.scenes()[0].skipped_frames is None  # listing does not parse scene JSONs


@pytest.mark.skipif(not (REAL_DDAD / "scene_01").is_dir(), reason=f"real DDAD sample not found at {REAL_DDAD}")
def test_real_ddad_sample_is_10hz_so_2hz_keeps_its_first_sample() -> None:
    adapter = open_adapter("ddad", REAL_DDAD)
    all_frames = list(open_adapter("ddad", REAL_DDAD, options={"rate_hz": 0}).frames("scene_01"))
    assert np.all(np.abs(np.diff([f.timestamp_us for f in all_frames]) - 100_000) < 1_000)  # 10 Hz, 3 samples
    assert [f.meta["sample_index"] for f in adapter.frames("scene_01")] == [0]
    assert adapter.skipped_frames("scene_01") == 2


def test_waymo_10hz_segment_keeps_every_fifth_frame(tmp_path: Path) -> None:
    fx = write_waymo_fixture(tmp_path / "waymo", frames=12)
    adapter = open_adapter("waymo", fx.root)
    frames = list(adapter.frames(fx.segment))
    assert [f.timestamp_us for f in frames] == sorted(fx.frame_timestamps)[::5]
    assert [f.index for f in frames] == [0, 1, 2]
    (scene,) = adapter.scenes()
    assert (scene.num_frames, scene.skipped_frames) == (3, 9)
    assert len(list(open_adapter("waymo", fx.root, options={"stride": 2}).frames(fx.segment))) == 6


def test_openscene_2hz_frames_are_all_kept_by_default(tmp_path: Path) -> None:
    fx = write_openscene_fixture(tmp_path / "os", frames=6, scenes_per_log=1, ground_points=10)
    adapter = open_adapter("openscene", fx.root)
    (scene,) = adapter.scenes()
    assert (scene.num_frames, scene.num_images, scene.skipped_frames) == (6, 48, 0)
    assert [f.index for f in adapter.frames(scene.id)] == list(range(6))
    slow = open_adapter("openscene", fx.root, options={"rate_hz": 1.0})
    (scene,) = slow.scenes()
    assert (scene.num_frames, scene.num_images, scene.skipped_frames) == (3, 24, 3)
    tokens = [f.meta["token"] for f in slow.frames(scene.id)]
    assert tokens == [fx.frames()[k]["token"] for k in (0, 2, 4)]


# ------------------------------------------------------------------------------------------------
# The build


def _build(tmp_path: Path, dataset: str, root: Path, *extra: str):
    model = make_onnx_depth_model(tmp_path / "tiny.onnx")
    out = tmp_path / "out"
    args = ["build", "--dataset", dataset, "--root", str(root), "--model", str(model), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(cli, [*args, *extra])
    assert result.exit_code == 0, result.output + repr(result.exception)
    rows = [r for p in sorted((out / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    return result.output, rows, json.loads((out / "manifest.json").read_text())


def test_build_reports_the_frames_skipped_by_subsampling_and_numbers_kept_frames(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=12)
    output, rows, manifest = _build(tmp_path, "kitti", fx.root)
    assert "9 frames skipped by subsampling" in output
    assert sorted({r["frame_index"] for r in rows}) == [0, 1, 2] and manifest["totals"]["images"] == 6
    assert manifest["selection"]["options"]["rate_hz"] == 2.0 and manifest["selection"]["options"]["stride"] is None


def test_build_of_a_1hz_ddad_scene_labels_every_sample(tmp_path: Path) -> None:
    fx = write_ddad_fixture(tmp_path / "ddad", samples=4, sample_step=10 * _SAMPLE_STEP)
    output, rows, manifest = _build(tmp_path, "ddad", fx.root)
    assert sorted({r["frame_index"] for r in rows}) == [0, 1, 2, 3] and manifest["totals"]["errors"] == 0
    assert "skipped by subsampling" not in output


def test_build_refuses_stride_with_rate_hz(tmp_path: Path) -> None:
    fx = write_kitti_fixture(tmp_path / "kitti", frames=3)
    args = ["build", "--dataset", "kitti", "--root", str(fx.root), "--model", "sim", "--out", str(tmp_path / "o")]
    result = CliRunner().invoke(cli, [*args, "--option", "stride=5", "--option", "rate_hz=2"])
    assert result.exit_code == 2 and "stride=5 and rate_hz=2 exclude each other" in result.output
