"""`labelgen inspect`: row metadata and verdict, overlays, PLY export that reprojects exactly."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.audit import inspect as ins
from labelgen.audit.cli import inspect_cmd
from labelgen.manifests import store
from labelgen.manifests.codec import decode_depth_png16
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.shards import read_shard_info


@pytest.fixture(scope="module")
def build(injected_demo_build, tmp_path_factory) -> Path:
    """This module's own copy of the shared demo build (tests here may write into it)."""
    return copy_build(injected_demo_build, tmp_path_factory.mktemp("build") / "labels")


def _scene_rows(build: Path) -> tuple[str, list[dict]]:
    """The first scene and its rows: label columns joined with the current verdicts."""
    manifest = json.loads((build / "manifest.json").read_text())
    entry = manifest["shards"][0]
    return entry["scenes"][0], store.read_scene(build, build / entry["path"]).to_pylist()


def _reference_pose(rows: list[dict]) -> np.ndarray:
    """The documented reference: the first frame's keyframe ego pose (or its earliest camera pose)."""
    first = min(rows, key=lambda r: (r["frame_index"], r["timestamp_us"]))
    T = first.get("frame_T_world_ego") or first["T_world_ego"]
    return np.asarray(T, np.float64).reshape(4, 4)


def _project_cv2(points_cam: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Independent projection (OpenCV) of camera-frame points to pixel coordinates."""
    d = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    uv, _ = cv2.projectPoints(points_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)
    return uv.reshape(-1, 2)


def test_ply_has_one_point_per_valid_depth_pixel_and_reprojects_within_half_a_pixel(build, tmp_path):
    scene, rows = _scene_rows(build)
    frame = sorted({r["frame_index"] for r in rows})[1]
    frame_rows = [r for r in rows if r["frame_index"] == frame]
    pts = ins.frame_points(build, scene, frame, include_rejected=True)
    ply = tmp_path / "frame.ply"
    assert ins.write_ply(ply, pts.xyz, pts.rgb) == ply.stat().st_size
    xyz, rgb = ins.read_ply(ply)
    depths = {r["camera"]: decode_depth_png16(r["depth"]) for r in frame_rows if r["depth"] is not None}
    assert len(depths) >= 2  # several cameras contribute
    assert xyz.shape == (sum(int((d > 0).sum()) for d in depths.values()), 3)
    assert pts.cameras == [r["camera"] for r in frame_rows if r["depth"] is not None]
    assert pts.accepted == [bool(r["accepted"]) for r in frame_rows if r["depth"] is not None]
    np.testing.assert_array_equal(xyz, pts.xyz.astype(np.float32))  # float32 in the file, exactly
    np.testing.assert_array_equal(rgb, pts.rgb)
    T_world_ref = _reference_pose(rows)
    start = 0
    for cam, count in zip(pts.cameras, pts.counts):
        row = next(r for r in frame_rows if r["camera"] == cam)
        depth = depths[cam]
        assert count == int((depth > 0).sum())
        chunk = xyz[start : start + count]
        start += count
        T_world_cam = np.reshape(row["T_world_ego"], (4, 4)) @ np.reshape(row["T_ego_cam"], (4, 4))
        T_cam_ref = np.linalg.inv(T_world_cam) @ T_world_ref
        p_cam = chunk @ T_cam_ref[:3, :3].T + T_cam_ref[:3, 3]
        np.testing.assert_allclose(p_cam[:, 2], depth[depth > 0], rtol=1e-6, atol=1e-4)  # z: stored depth (float32)
        jj, ii = np.nonzero(depth > 0)  # row-major order, as documented
        uv = _project_cv2(p_cam, np.reshape(row["K"], (3, 3)), row["distortion"])
        err = np.hypot(uv[:, 0] - (ii + 0.5), uv[:, 1] - (jj + 0.5))
        assert err.max() < 0.5, (cam, err.max())
    assert start == xyz.shape[0]


def test_ply_points_are_coloured_by_their_image_pixels(build):
    scene, rows = _scene_rows(build)
    pts = ins.frame_points(build, scene, None)
    first = min(r["frame_index"] for r in rows)
    row = next(r for r in rows if r["frame_index"] == first and r["camera"] == pts.cameras[0])
    root = pq.ParquetFile(ins.find_shard(build, scene)).schema_arrow.metadata[b"labelgen"]
    image = cv2.imread(str(Path(json.loads(root)["root"]) / row["image_path"]))[..., ::-1]
    depth = decode_depth_png16(row["depth"])
    np.testing.assert_array_equal(pts.rgb[: pts.counts[0]], image[depth > 0])


def test_numpy_ply_reads_back_in_open3d(build, tmp_path):
    if not ins.open3d_available():
        pytest.skip("open3d is not installed (pip install 'labelgen[viz]'; it needs libusb-1.0)")
    import open3d as o3d

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(500, 3)) * 20
    rgb = rng.integers(0, 256, size=(500, 3), dtype=np.uint8)
    ins.write_ply(tmp_path / "a.ply", xyz, rgb)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    np.testing.assert_array_equal(np.asarray(pcd.points), xyz.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(np.rint(np.asarray(pcd.colors) * 255).astype(np.uint8), rgb)


def test_cli_inspect_prints_the_verdict_and_writes_overlays_and_ply(build, tmp_path):
    scene, rows = _scene_rows(build)
    rejected = next(r for r in rows if not r["accepted"] and r["error"] is None)
    save, ply = tmp_path / "look", tmp_path / "f.ply"
    args = [str(build), "--scene", scene, "--frame", str(rejected["frame_index"])]
    result = CliRunner().invoke(
        inspect_cmd, [*args, "--camera", rejected["camera"], "--save", str(save), "--ply", str(ply), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert "rejected: rules " + ", ".join(rejected["reasons"]) in result.output
    assert result.output.count("verdict:") == 1
    assert rejected["image_path"] in result.output
    pngs = sorted(p.name.rsplit("_", 1)[1] for p in save.glob("*.png"))
    assert pngs == ["depth.png", "error.png", "image.png", "lidar.png"]
    lidar = cv2.imread(str(next(save.glob("*_lidar.png"))))
    # The image size plus the colour bar below it.
    assert lidar.shape[1] == rejected["width"] and rejected["height"] + 20 < lidar.shape[0] < rejected["height"] + 200
    image = cv2.imread(str(next(save.glob("*_image.png"))))
    assert image.shape[:2] == (rejected["height"], rejected["width"])
    assert ply.exists() and "points from" in result.output


def _ply_header(path: Path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header\n")].decode("ascii").splitlines()


def _mixed_frame(rows: list[dict]) -> int:
    """A frame with both accepted images and rejected images that have a dense label."""
    for f in sorted({r["frame_index"] for r in rows}):
        fr = [r for r in rows if r["frame_index"] == f]
        if any(r["accepted"] for r in fr) and any(not r["accepted"] and r["depth"] is not None for r in fr):
            return f
    raise AssertionError("the injected demo build should have a frame with accepted and rejected images")


def test_cli_ply_writes_accepted_images_only_unless_all_as_float32(build, tmp_path):
    scene, rows = _scene_rows(build)
    frame = _mixed_frame(rows)
    fr = [r for r in rows if r["frame_index"] == frame]
    n_pts = {r["camera"]: int((decode_depth_png16(r["depth"]) > 0).sum()) for r in fr if r["depth"] is not None}
    acc = [r["camera"] for r in fr if r["accepted"]]
    rej = [r["camera"] for r in fr if not r["accepted"] and r["error"] is None]
    with_label = [r["camera"] for r in fr if r["depth"] is not None]
    args = [str(build), "--scene", scene, "--frame", str(frame), "--quiet"]

    default, everything = tmp_path / "accepted.ply", tmp_path / "all.ply"
    result = CliRunner().invoke(inspect_cmd, [*args, "--ply", str(default)])
    assert result.exit_code == 0, result.output
    n_acc = sum(n_pts[c] for c in acc)
    xyz, _ = ins.read_ply(default)
    assert xyz.shape == (n_acc, 3)
    header = _ply_header(default)
    assert [h for h in header if h.startswith("property")] == [
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue",
    ]  # fmt: skip
    assert "format binary_little_endian 1.0" in header and f"element vertex {n_acc}" in header
    assert default.stat().st_size == len(ins.ply_header(n_acc)) + 15 * n_acc
    line = next(x for x in result.output.splitlines() if x.startswith("ply:"))
    assert f"{n_acc:,} points from {len(acc)} image" in line
    assert f"left out: {len(rej)} rejected image" in line and "--all to include" in line

    result = CliRunner().invoke(inspect_cmd, [*args, "--ply", str(everything), "--all"])
    assert result.exit_code == 0, result.output
    n_all = sum(n_pts.values())
    assert n_all > n_acc and ins.read_ply(everything)[0].shape == (n_all, 3)
    assert everything.stat().st_size == len(ins.ply_header(n_all)) + 15 * n_all
    line = next(x for x in result.output.splitlines() if x.startswith("ply:"))
    assert f"{n_all:,} points from {len(with_label)} images" in line and "rejected image (--all" not in line
    # The library call behind it: the same split, and the cameras named in shard order.
    pts = ins.frame_points(build, scene, frame)
    assert pts.cameras == acc and all(pts.accepted) and pts.rejected_left_out == len(rej)
    pts = ins.frame_points(build, scene, frame, include_rejected=True)
    assert pts.cameras == with_label and pts.rejected_left_out == 0


def test_ply_progress_bar_goes_to_stderr_and_quiet_silences_it(build, tmp_path, capsys):
    scene, rows = _scene_rows(build)
    frame = _mixed_frame(rows)
    ins.frame_points(build, scene, frame, progress=True)
    assert "image" in capsys.readouterr().err  # tqdm: "... n/n [..., image/s]"
    ins.frame_points(build, scene, frame, progress=False)
    assert capsys.readouterr().err == ""


def test_read_rows_joins_the_current_verdicts_and_selects_by_verdict(build):
    scene, rows = _scene_rows(build)
    got = ins.read_rows(build, scene)
    assert got == rows
    rejected = [r for r in rows if not r["accepted"] and r["error"] is None]
    assert ins.read_rows(build, scene, verdict="rejected") == rejected
    assert ins.read_rows(build, scene, verdict="accepted") == [r for r in rows if r["accepted"]]
    assert ins.first_frame(build, scene, verdict="rejected") == min(r["frame_index"] for r in rejected)
    slim = ins.read_rows(build, scene, frame=rejected[0]["frame_index"], columns=list(ins.META_COLUMNS))
    assert all(set(r) == set(ins.META_COLUMNS) and "accepted" in r for r in slim)
    with pytest.raises(ins.InspectError, match="verdict must be one of accepted, rejected, error"):
        ins.read_rows(build, scene, verdict="maybe")


def test_cli_inspect_shows_a_rejudged_verdict_without_a_new_shard(build, tmp_path):
    out = copy_build(build, tmp_path / "labels")
    scene, rows = _scene_rows(out)
    row = next(r for r in rows if r["accepted"])
    vpath = out / "verdicts" / ins.find_shard(out, scene).name
    vrows = pq.read_table(vpath).to_pylist()
    for v in vrows:
        if (v["frame_index"], v["camera"]) == (row["frame_index"], row["camera"]):
            v.update(accepted=False, reasons=["low_overlap"], patterns=["a"])
    rec = store.read_record(out, scene)
    errors = [r["error"] is not None for r in rows]  # same row order as the verdict table
    rec["verdicts"] = store.write_scene_verdicts(out, scene, vrows, errors, read_shard_info(vpath).meta)
    store.write_record(out, rec)
    write_manifest(out, build_manifest(out))
    args = [str(out), "--scene", scene, "--frame", str(row["frame_index"]), "--camera", row["camera"]]
    result = CliRunner().invoke(inspect_cmd, args)
    assert result.exit_code == 0, result.output
    assert "verdict: rejected: rules low_overlap; patterns a" in result.output
    result = CliRunner().invoke(inspect_cmd, [str(out), "--scene", scene, "--verdict", "rejected"])
    first = min(
        r["frame_index"] for r in store.read_scene(out, ins.find_shard(out, scene)).to_pylist() if not r["accepted"]
    )
    assert result.exit_code == 0, result.output
    assert "accepted" not in result.output.replace("verdict: rejected", "") and f"frame_index={first} " in result.output
    result = CliRunner().invoke(inspect_cmd, [str(out), "--scene", scene, "--verdict", "error"])
    assert result.exit_code == 2 and "has no error rows" in result.output


def test_overlays_paint_lidar_pixels_and_error_is_zero_where_depth_equals_lidar():
    h, w = 40, 60
    lidar = np.zeros((h, w), np.float32)
    lidar[10, 20], lidar[30, 50] = 10.0, 20.0
    dense = np.full((h, w), 10.0, np.float32)  # exact at the first point, 50% off at the second
    from labelgen.manifests.codec import encode_depth_png16

    row = {"width": w, "height": h, "lidar_depth": encode_depth_png16(lidar), "depth": encode_depth_png16(dense)}
    image = np.full((h, w, 3), 200, np.uint8)
    ov, legend = ins.render_overlays(row, image, dot_radius=0)
    assert legend["lidar_pixels"] == 2 and legend["depth_pixels"] == h * w
    changed = np.argwhere(np.any(ov["lidar"] != image, axis=2))
    assert sorted(map(tuple, changed)) == [(10, 20), (30, 50)]
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
    np.testing.assert_array_equal(ov["error"][10, 20], lut[0])  # zero error
    np.testing.assert_array_equal(ov["error"][30, 50], lut[255])  # 50% = the cap


def test_unknown_scene_and_frame_are_clear_errors(build):
    scene, _ = _scene_rows(build)
    result = CliRunner().invoke(inspect_cmd, [str(build), "--scene", "nope"])
    assert result.exit_code == 2 and "scene 'nope' is not in the build" in result.output and scene in result.output
    result = CliRunner().invoke(inspect_cmd, [str(build), "--scene", scene, "--frame", "999"])
    assert result.exit_code == 2 and "has no frame 999" in result.output


def test_view_without_open3d_names_the_extra(monkeypatch):
    monkeypatch.setattr(ins, "open3d_available", lambda: False)
    with pytest.raises(ins.InspectError, match=r"labelgen\[viz\]"):
        ins.view_points(np.zeros((1, 3)), np.zeros((1, 3), np.uint8))


def test_a_folder_of_schema_version_1_is_refused_naming_labelgen_upgrade(build, tmp_path):
    out = copy_build(build, tmp_path / "labels")
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**manifest, "schema_version": 1}))
    result = CliRunner().invoke(inspect_cmd, [str(out), "--scene", manifest["shards"][0]["scenes"][0]])
    assert result.exit_code == 2 and f"labelgen upgrade {out}" in result.output
