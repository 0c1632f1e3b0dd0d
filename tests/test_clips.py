"""labelgen.torch.Clips: DVGT clips from a demo build, checked against the synthetic truth.

One synthetic world (1 scene x 3 keyframes) is built with the ``sim`` model through the CLI
(images stay in the dataset root). Derived builds, written with the project's scene writer
(``labelgen.manifests.store.write_scene``: label shard, verdict table, record), give controlled
cases: one rejected image (the sparse LiDAR fallback) and a second, shorter scene.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.geometry import inv_T, project_points
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.shards import read_shard_info, shard_path, verdict_path
from labelgen.manifests.store import read_scene, write_scene
from labelgen.reader import LabelSet, ReaderError, SchemaVersionError
from labelgen.torch import Clips, resize_sparse_depth, scale_intrinsics

SCENE = "synth-0000"
REJECTED = (1, "CAM_FRONT")  # (frame_index, camera) marked rejected in the derived build


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    return generate_world(tmp_path_factory.mktemp("clips"), scenes=1, samples=3, seed=5).root


@pytest.fixture(scope="module")
def build(world: Path) -> Path:
    out = world.parent / "labels"
    args = ["build", "--dataset", "nuscenes", "--root", str(world), "--dataset-version", "v1.0-mini", "--model", "sim"]
    result = CliRunner().invoke(cli, [*args, "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def derived(build: Path) -> Path:
    """The build with exactly one rejected image and a second scene of only 2 frames."""
    src = shard_path(build, SCENE)
    label_meta, verdict_meta = read_shard_info(src).meta, read_shard_info(verdict_path(build, SCENE)).meta
    rows = read_scene(build, src).to_pylist()  # label columns + the current verdicts
    for r in rows:
        r["accepted"] = r["depth"] is not None and (r["frame_index"], r["camera"]) != REJECTED
        if not r["accepted"] and not r["reasons"]:
            r["reasons"] = ["low_overlap"]
    short = [{**r, "scene": "synth-short"} for r in rows if r["frame_index"] < 2]
    out = build.parent / "derived"
    write_scene(out, SCENE, rows, label_meta, verdict_meta)
    write_scene(out, "synth-short", short, label_meta, verdict_meta)
    write_manifest(out, build_manifest(out))
    return out


def _frames(world: Path) -> list[dict]:
    return json.loads((world / "truth" / "world.json").read_text())["scenes"][0]["frames"]


def test_clip_items_have_the_documented_shapes_and_dtypes(build):
    clips = Clips(build, frames=2, views=3)
    assert len(clips) == 2  # starts 0 and 1 of 3 frames
    assert len(Clips(build, frames=2, views=3, stride=2)) == 1
    item = clips[1]
    H, W = 270, 480
    expected = {
        "images": ((2, 3, 3, H, W), torch.uint8),
        "points": ((2, 3, H, W, 3), torch.float32),
        "valid": ((2, 3, H, W), torch.bool),
        "dense": ((2, 3), torch.bool),
        "ego_poses": ((2, 4, 4), torch.float64),
        "intrinsics": ((2, 3, 3, 3), torch.float64),
        "timestamps_us": ((2, 3), torch.int64),
        "frame_index": ((2,), torch.int64),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(item[key].shape) == shape and item[key].dtype == dtype, key
    assert item["frame_index"].tolist() == [1, 2] and item["scene"] == SCENE
    assert item["cameras"] == ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"]  # first 3 in shard order
    assert torch.all(item["points"][~item["valid"]] == 0)
    batch = next(iter(torch.utils.data.DataLoader(clips, batch_size=2)))
    assert tuple(batch["points"].shape) == (2, 2, 3, H, W, 3)


def test_ego_poses_equal_the_synthetic_trajectory(world, build):
    frames = _frames(world)
    T_ref_world = inv_T(np.reshape(frames[0]["T_world_ego"], (4, 4)))
    clips = Clips(build, frames=2, views=1)
    for i in range(len(clips)):
        item = clips[i]
        for t, f in enumerate(item["frame_index"].tolist()):
            expected = T_ref_world @ np.reshape(frames[f]["T_world_ego"], (4, 4))
            np.testing.assert_allclose(item["ego_poses"][t].numpy(), expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(clips[0]["ego_poses"][0].numpy(), np.eye(4), atol=1e-12)
    assert np.linalg.norm(clips[1]["ego_poses"][1, :3, 3].numpy()) > 1.0  # the ego moved


def test_images_and_points_match_the_files_and_the_reader(world, build):
    clips = Clips(build, frames=1, views=6)
    labels = LabelSet(build)
    item = clips[2]
    for n, camera in enumerate(item["cameras"]):
        row = next(labels.rows(frame_index=2, camera=camera))
        bgr = cv2.imread(str(world / row["image_path"]))
        np.testing.assert_array_equal(item["images"][0, n].permute(1, 2, 0).numpy(), bgr[..., ::-1])
        np.testing.assert_array_equal(item["intrinsics"][0, n].numpy(), np.reshape(row["K"], (3, 3)))
        assert bool(item["dense"][0, n]) == row["accepted"]
        source = "depth" if row["accepted"] else "lidar_depth"
        ref = labels.point_map(row, "reference", source=source)
        ok = ~np.isnan(ref[..., 0])
        np.testing.assert_array_equal(item["valid"][0, n].numpy(), ok)
        np.testing.assert_allclose(item["points"][0, n].numpy()[ok], ref[ok], atol=2e-5, rtol=0)


def test_rejected_image_falls_back_to_sparse_lidar(derived):
    clips = Clips(derived, frames=2, views=2, scenes=[SCENE])
    labels = LabelSet(derived)
    item = clips[0]  # frames 0, 1; cameras CAM_FRONT_LEFT, CAM_FRONT
    assert item["dense"].tolist() == [[True, True], [True, False]]
    row = next(labels.rows(SCENE, frame_index=1, camera="CAM_FRONT"))
    lidar = labels.decode_lidar(row)
    np.testing.assert_array_equal(item["valid"][1, 1].numpy(), lidar > 0)
    assert 0 < item["valid"][1, 1].float().mean() < 0.2 < item["valid"][1, 0].float().mean()
    ref = labels.point_map(row, "reference", source="lidar_depth")
    ok = lidar > 0
    np.testing.assert_allclose(item["points"][1, 1].numpy()[ok], ref[ok], atol=2e-5, rtol=0)
    # accepted_only drops every clip that contains the rejected image.
    kept = Clips(derived, frames=1, views=2, accepted_only=True, scenes=[SCENE])
    assert [kept[i]["frame_index"].tolist() for i in range(len(kept))] == [[0], [2]]


def test_scene_shorter_than_the_clip_is_skipped(derived):
    clips = Clips(derived, frames=3, views=2)
    assert {clips[i]["scene"] for i in range(len(clips))} == {SCENE}
    assert clips.skipped_scenes == {"synth-short": "2 frames < frames=3"}
    assert len(Clips(derived, frames=2, views=2)) == 2 + 1  # the short scene gives one clip of 2
    with pytest.raises(ReaderError, match="no clip of 4 frames x 2 views.*synth-short: 2 frames < frames=4"):
        Clips(derived, frames=4, views=2)


def test_resize_keeps_intrinsics_and_points_consistent(build):
    labels = LabelSet(build)
    row = next(labels.rows(frame_index=0, accepted_only=True))
    cams = [row["camera"], "CAM_BACK"]
    full = Clips(build, frames=1, views=2, cameras=cams)[0]
    half = Clips(build, frames=1, views=2, size=(135, 240), cameras=cams)[0]
    assert tuple(half["images"].shape) == (1, 2, 3, 135, 240)
    K, Kh = full["intrinsics"][0, 0].numpy(), half["intrinsics"][0, 0].numpy()
    np.testing.assert_allclose(Kh, np.diag([0.5, 0.5, 1.0]) @ K)
    assert full["valid"].float().mean() > 0.5
    # Every resized point (camera frame) projects onto its resized pixel centre with the new K, and
    # its depth is the full-resolution depth of the source pixel holding that centre: (2j+1, 2i+1).
    assert bool(half["dense"][0, 0])
    full_depth = labels.decode_depth(row)
    T_cam_ref = inv_T(labels.T_frame_cam(row, "reference"))
    ok = half["valid"][0, 0].numpy()
    P = half["points"][0, 0].numpy()[ok].astype(np.float64) @ T_cam_ref[:3, :3].T + T_cam_ref[:3, 3]
    np.testing.assert_array_equal(ok, full_depth[1::2, 1::2] > 0)
    np.testing.assert_allclose(P[:, 2], full_depth[1::2, 1::2][ok], rtol=1e-5)
    u, v, _z, kept = project_points(P, Kh, 240, 135, None, 0.0)
    jj, ii = np.nonzero(ok)
    assert len(kept) == ok.sum()
    np.testing.assert_allclose(u, ii + 0.5, atol=1e-3)
    np.testing.assert_allclose(v, jj + 0.5, atol=1e-3)


def test_scale_intrinsics_moves_projections_with_the_image():
    K = np.array([[400.0, 0.0, 321.7], [0.0, 410.0, 239.2], [0.0, 0.0, 1.0]])
    P = np.array([[1.0, -0.5, 10.0], [-3.0, 2.0, 25.0]])
    u, v, _, _ = project_points(P, K, 640, 480, None, 0.0)
    u2, v2, _, _ = project_points(P, scale_intrinsics(K, 640, 480, 200, 120), 200, 120, None, 0.0)
    np.testing.assert_allclose(u2, u * 200 / 640)
    np.testing.assert_allclose(v2, v * 120 / 480)


def test_sparse_resize_keeps_the_nearest_return_per_target_pixel():
    rng = np.random.default_rng(0)
    depth = np.where(rng.random((37, 53)) < 0.1, rng.uniform(1, 80, (37, 53)), 0).astype(np.float32)
    got = resize_sparse_depth(depth, 10, 17)
    expected = np.zeros((10, 17), np.float32)
    for r, c in zip(*np.nonzero(depth)):  # brute force over the LiDAR pixels
        tr, tc = int((r + 0.5) * 10 / 37), int((c + 0.5) * 17 / 53)
        if expected[tr, tc] == 0 or depth[r, c] < expected[tr, tc]:
            expected[tr, tc] = depth[r, c]
    np.testing.assert_array_equal(got, expected)


def test_clips_survive_pickling_for_dataloader_workers(build):
    clips = Clips(build, frames=1, views=1)
    clone = pickle.loads(pickle.dumps(clips))
    a, b = clips[0], clone[0]
    assert torch.equal(a["points"], b["points"]) and torch.equal(a["images"], b["images"])


def test_bad_arguments_are_clear_errors(build):
    with pytest.raises(ValueError, match="2 cameras given for views=3"):
        Clips(build, frames=1, views=3, cameras=["CAM_FRONT", "CAM_BACK"])
    with pytest.raises(ValueError, match="size must be"):
        Clips(build, frames=1, views=1, size=(0, 10))
    with pytest.raises(ReaderError, match="only 6 cameras"):
        Clips(build, frames=1, views=7)


def test_a_folder_of_schema_version_1_is_refused_naming_labelgen_upgrade(build, tmp_path):
    """Verdict columns inside the shard, no verdicts/ or records/: Clips names the upgrade command."""
    joined = read_scene(build, shard_path(build, SCENE))
    meta = {**read_shard_info(shard_path(build, SCENE)).meta, "schema_version": 1}
    out = tmp_path / "v1"
    path = out / "shards" / f"{SCENE}.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(joined.replace_schema_metadata({"labelgen": json.dumps(meta)}), path)
    manifest = json.loads((build / "manifest.json").read_text())
    manifest["shards"][0]["bytes"] = path.stat().st_size
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SchemaVersionError, match=rf"{path}: .*schema version 1.*`labelgen upgrade {out}`"):
        Clips(out, frames=1, views=1)


# --- no non-finite point is ever valid ------------------------------------------------------------

NAN = float("nan")
# (frame_index, camera) -> (column, index) set to NaN / inf in a hand-written shard
BROKEN = {
    (1, "CAM_FRONT"): ("T_world_ego", 3, NAN),
    (1, "CAM_BACK"): ("K", 0, NAN),
    (0, "CAM_BACK_RIGHT"): ("T_ego_cam", 7, float("inf")),
}


@pytest.fixture(scope="module")
def non_finite(build: Path) -> Path:
    """Hand-written shards: scene ``synth-nan`` with the geometry of BROKEN rows (and the frame pose
    of every camera of frame 2) made non-finite; scene ``synth-nanref`` whose reference frame pose
    (frame 0's ``frame_T_world_ego``) is NaN."""
    src = shard_path(build, SCENE)
    label_meta, verdict_meta = read_shard_info(src).meta, read_shard_info(verdict_path(build, SCENE)).meta
    rows = read_scene(build, src).to_pylist()
    nan_rows, ref_rows = [], []
    for r in rows:
        a = {**r, "scene": "synth-nan"}
        broken = BROKEN.get((r["frame_index"], r["camera"]))
        if broken:
            column, i, value = broken
            a[column] = [*a[column][:i], value, *a[column][i + 1 :]]
        if r["frame_index"] == 2:
            a["frame_T_world_ego"] = [NAN] * 16
        nan_rows.append(a)
        b = {**r, "scene": "synth-nanref"}
        if r["frame_index"] == 0:
            b["frame_T_world_ego"] = [NAN, *b["frame_T_world_ego"][1:]]
        ref_rows.append(b)
    out = build.parent / "non-finite"
    write_scene(out, "synth-nan", nan_rows, label_meta, verdict_meta)
    write_scene(out, "synth-nanref", ref_rows, label_meta, verdict_meta)
    write_manifest(out, build_manifest(out))
    return out


def test_a_view_with_non_finite_geometry_has_no_valid_point(non_finite):
    clips = Clips(non_finite, frames=3, views=6, scenes=["synth-nan"])
    item = clips[0]
    cams = item["cameras"]
    assert torch.isfinite(item["points"]).all()  # never a NaN or inf in points
    assert torch.all(item["points"][~item["valid"]] == 0)
    broken = {(f, cams.index(c)) for f, c in BROKEN} | {(2, n) for n in range(6)}  # frame 2: its frame pose
    for t in range(3):
        for n in range(6):
            has = bool(item["valid"][t, n].any())
            assert has == ((t, n) not in broken), (t, cams[n])
            if (t, n) in broken:
                assert torch.all(item["points"][t, n] == 0)


def test_a_non_finite_reference_pose_leaves_no_valid_point_in_the_scene(non_finite):
    item = Clips(non_finite, frames=2, views=6, scenes=["synth-nanref"])[1]  # frames 1, 2: their own poses are fine
    assert not item["valid"].any() and torch.all(item["points"] == 0)
    assert torch.isnan(item["ego_poses"]).any()  # the stored poses are passed through as they are


def test_the_reader_gives_no_point_for_non_finite_geometry(non_finite):
    labels = LabelSet(non_finite)
    for row in labels.rows("synth-nan"):
        broken = (row["frame_index"], row["camera"]) in BROKEN or row["frame_index"] == 2
        for frame in ("camera", "ego", "world", "reference"):
            pts = labels.point_map(row, frame, source="lidar_depth")
            assert np.isnan(pts).all() if broken else np.isfinite(pts).all(axis=-1).any(), (row, frame)
            assert np.array_equal(np.isnan(pts).any(axis=-1), np.isnan(pts).all(axis=-1))  # a point is whole or NaN
    row = next(labels.rows("synth-nanref", frame_index=1))
    assert np.isfinite(labels.point_map(row, "world", source="lidar_depth")).any()
    assert np.isnan(labels.point_map(row, "reference", source="lidar_depth")).all()
