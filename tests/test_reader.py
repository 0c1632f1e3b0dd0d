"""labelgen.reader: LabelSet over real demo builds of the synthetic world, checked against its truth.

Fixtures: one synthetic world (1 scene x 3 keyframes, with injections), built twice through the
CLI: with the ``sim`` model and ``--embed-images`` (row groups of 6 rows = one frame each, so
predicate pushdown is observable), and with an exact affine model (truth depth under a known
affine, no noise) so that the labels equal the truth up to the PNG-16 quantum and the round trip
``point_map -> true surface point`` tests the reader's geometry, not the sim model's noise.
Derived builds (re-judged verdicts, a shard with an unknown schema version, a folder of the
previous schema) are written with the project's own writers (``labelgen.manifests.store``).
"""

from __future__ import annotations

import json
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.depth.base import DepthOutput
from labelgen.geometry import inv_T, project_points, unproject_depth
from labelgen.manifests import store
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.schema import COLUMNS, KEY, VERDICT_FIELDS
from labelgen.manifests.shards import META_KEY, file_sha256, read_shard_info, shard_path, verdict_path
from labelgen.reader import LabelSet, ReaderError, SchemaVersionError, row_K, row_T

SCENE = "synth-0000"


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _rejudge(out: Path, scene: str, change) -> None:
    """Rewrite a scene's verdict table with ``change(row)`` applied to each verdict row (the shard
    is not touched), update its record and the manifest: what ``labelgen build --refilter`` does."""
    vpath = verdict_path(out, scene)
    rows = pq.read_table(vpath).to_pylist()
    for row in rows:
        change(row)
    shard = pq.read_table(shard_path(out, scene), columns=[*KEY, "error"]).to_pylist()
    error = {tuple(r[k] for k in KEY): r["error"] is not None for r in shard}
    errors = [error[tuple(r[k] for k in KEY)] for r in rows]
    rec = store.read_record(out, scene)
    rec["verdicts"] = store.write_scene_verdicts(out, scene, rows, errors, read_shard_info(vpath).meta)
    store.write_record(out, rec)
    write_manifest(out, build_manifest(out))


def _replace_shard(out: Path, scene: str, table: pa.Table) -> Path:
    """Overwrite a scene's shard with ``table`` (as another writer would) and record it."""
    path = shard_path(out, scene)
    pq.write_table(table, path)
    rec = store.read_record(out, scene)
    st = path.stat()
    rec["shard"] = {**rec["shard"], "bytes": st.st_size, "sha256": file_sha256(path), "mtime_ns": st.st_mtime_ns}
    store.write_record(out, rec)
    write_manifest(out, build_manifest(out))
    return path


class ExactAffineModel:
    """Truth depth under a fixed affine (d = (truth - 0.7) / 1.15), valid where the truth is farther
    than 1 m (so d > 0; a surface nearer than that, e.g. the ego vehicle's own body in a rear
    camera, is outside the mask and never enters the alignment)."""

    identity = {"backend": "test-exact-affine", "file": "none", "sha256": "0"}
    batch_size = 6

    def __init__(self, dataset_root: str) -> None:
        self.truth = Path(dataset_root) / "truth"

    def predict(self, inputs):
        out = []
        for item in inputs:
            truth = np.load(self.truth / f"{Path(item.image_path).stem}.npz")["depth"]
            out.append(
                DepthOutput(depth=np.where(truth > 1.0, (truth - 0.7) / 1.15, 0).astype(np.float32), mask=truth > 1.0)
            )
        return out


def exact_affine_model(dataset_root=None, **_kw) -> ExactAffineModel:
    return ExactAffineModel(dataset_root)


def _build(world: Path, out: Path, model: str, *extra: str) -> None:
    args = ["build", "--dataset", "nuscenes", "--root", str(world), "--dataset-version", "v1.0-mini"]
    result = CliRunner().invoke(cli, [*args, "--model", model, "--out", str(out), "--quiet", *extra])
    assert result.exit_code == 0, result.output


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("reader")
    return generate_world(base, scenes=1, samples=3, seed=3).root


@pytest.fixture(scope="module")
def sim_build(world: Path) -> Path:
    out = world.parent / "labels-sim"
    cfg = world.parent / "rg6.toml"
    cfg.write_text("[output]\nrow_group_rows = 6\n")
    _build(world, out, "sim", "--embed-images", "--config", str(cfg))
    return out


@pytest.fixture(scope="module")
def exact_build(world: Path) -> Path:
    # Register this module under a fixed name so `python:` model loading finds it in any import mode.
    sys.modules.setdefault("labelgen_tests_exact_model", sys.modules[__name__])
    out = world.parent / "labels-exact"
    _build(world, out, "python:labelgen_tests_exact_model:exact_affine_model")
    return out


def _truth(world: Path):
    return json.loads((world / "truth" / "world.json").read_text())["scenes"][0]


def test_rows_list_every_image_without_reading_blobs(sim_build):
    labels = LabelSet(sim_build)
    assert labels.scenes == [SCENE]
    rows = list(labels.rows())
    assert len(rows) == 18 == len(labels)
    assert [r["frame_index"] for r in rows[:7]] == [0] * 6 + [1]
    assert set(rows[0]) == set(COLUMNS)  # label columns (shard) + verdict columns (verdict table)
    assert labels.stats.blob_chunks_read == 0 and all(r.loaded_blobs() == [] for r in rows)
    depth = labels.decode_depth(rows[0])
    assert depth.dtype == np.float32 and depth.shape == (rows[0]["height"], rows[0]["width"])
    assert rows[0].loaded_blobs() == ["depth"] and labels.stats.blob_chunks_read == 1
    lidar = labels.decode_lidar(rows[0])
    assert lidar.dtype == np.float32 and 0 < (lidar > 0).mean() < 0.5  # sparse


def test_predicates_prune_row_groups_by_statistics(sim_build):
    labels = LabelSet(sim_build)
    md = pq.ParquetFile(sim_build / "shards" / f"{SCENE}.parquet").metadata
    assert md.num_row_groups == 3  # one frame (6 cameras) per row group

    assert list(labels.rows(dataset="kitti")) == []
    assert labels.stats.row_groups_read == 0 and labels.stats.row_groups_pruned == 3
    assert labels.stats.parquet_bytes == 0

    labels.stats.reset()
    rows = list(labels.rows(frame_index=2, cameras=["CAM_FRONT", "CAM_BACK"]))
    assert [(r["frame_index"], r["camera"]) for r in rows] == [(2, "CAM_FRONT"), (2, "CAM_BACK")]
    assert labels.stats.row_groups_read == 1 and labels.stats.row_groups_pruned == 2
    assert labels.stats.blob_chunks_read == 0

    labels.stats.reset()
    assert len(list(labels.rows(SCENE, split="v1.0-mini", accepted_only=True))) == sum(
        r["accepted"] for r in labels.rows()
    )
    with pytest.raises(ReaderError, match="cannot filter on 'depth'"):
        list(labels.rows(depth=b""))
    with pytest.raises(ReaderError, match="no scene 'nope'"):
        list(labels.rows("nope"))


def test_rows_carry_the_verdicts_of_the_verdict_table(sim_build):
    labels = LabelSet(sim_build)
    verdicts = {
        tuple(r[k] for k in KEY): r for r in pq.read_table(sim_build / "verdicts" / f"{SCENE}.parquet").to_pylist()
    }
    rows = list(labels.rows())
    assert len(verdicts) == len(rows) and labels.stats.verdict_tables_read == 1  # read once per scene
    for row in rows:
        v = verdicts[tuple(row[k] for k in KEY)]
        assert {k: row[k] for k in VERDICT_FIELDS} == {k: v[k] for k in VERDICT_FIELDS}
    assert any(not r["accepted"] for r in rows) and any(r["accepted"] for r in rows)
    rejected = list(labels.rows(accepted=False))
    assert [r.index for r in rejected] == [r.index for r in rows if not r["accepted"]]
    assert all(r["reasons"] for r in rejected if r["error"] is None)
    assert labels.stats.verdict_tables_read == 1
    table = labels.scene_table(SCENE)
    assert table.column("accepted").to_pylist() == [r["accepted"] for r in rows]
    assert table.column("reasons").to_pylist() == [r["reasons"] for r in rows]


def test_rejudged_verdicts_change_the_selection_without_touching_the_shard(sim_build, tmp_path):
    # Reject every image of frame 1 in the verdict table only: the reader prunes that row group.
    out = _copy(sim_build, tmp_path / "labels")
    shard_sha = file_sha256(shard_path(out, SCENE))
    _rejudge(out, SCENE, lambda r: r.update(accepted=False) if r["frame_index"] == 1 else None)
    assert file_sha256(shard_path(out, SCENE)) == shard_sha
    labels = LabelSet(out, verify=True)
    got = list(labels.rows(accepted_only=True))
    assert {r["frame_index"] for r in got} == {0, 2}
    assert labels.stats.row_groups_pruned == 1 and labels.stats.row_groups_read == 2
    assert all(not r["accepted"] for r in labels.rows(frame_index=1))


def test_verdicts_in_another_row_order_are_joined_on_the_key(sim_build, tmp_path):
    out = _copy(sim_build, tmp_path / "labels")
    before = [(r.index, r["accepted"], r["reasons"]) for r in LabelSet(out).rows()]
    vpath = verdict_path(out, SCENE)
    rows = pq.read_table(vpath).to_pylist()[::-1]
    store.write_verdicts(vpath, rows, read_shard_info(vpath).meta)
    rec = store.read_record(out, SCENE)
    st = vpath.stat()
    rec["verdicts"] = {**rec["verdicts"], "bytes": st.st_size, "sha256": file_sha256(vpath), "mtime_ns": st.st_mtime_ns}
    store.write_record(out, rec)
    write_manifest(out, build_manifest(out))
    labels = LabelSet(out)
    assert [(r.index, r["accepted"], r["reasons"]) for r in labels.rows()] == before
    # A verdict table that lacks a row of the shard is stale: the error names it and the fix.
    store.write_verdicts(vpath, rows[1:], read_shard_info(vpath).meta)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["verdicts"][0]["bytes"] = vpath.stat().st_size
    write_manifest(out, manifest)
    with pytest.raises(ReaderError, match=r"no verdict for scene synth-0000 .*stale.*--refilter"):
        list(LabelSet(out).rows())


def test_point_map_of_accepted_pixels_lies_on_the_true_surface(world, exact_build):
    """Every accepted pixel within the LiDAR's 80 m range is within 0.05 m of the true surface point.

    Beyond 80 m the label is the model extrapolated with the fitted scale, whose error against 1 cm
    LiDAR noise is a few 1e-4 (e.g. 1.1496 for 1.15), i.e. up to ~8 cm at the 250 m horizon; there
    the bound is 0.05 m + 5e-4 x depth. Both bounds fail for any frame or pixel-centre mistake
    (a wrong camera pose moves points by metres, a half-pixel shift by ~0.1 m at 50 m).
    """
    labels = LabelSet(exact_build)
    truth = _truth(world)
    T_world_ref = np.asarray(truth["frames"][0]["T_world_ego"]).reshape(4, 4)  # keyframe ego pose, frame 0
    n_near, worst_near, worst_excess = 0, 0.0, 0.0
    for row in labels.rows(accepted_only=True):
        cam = truth["frames"][row["frame_index"]]["cameras"][row["camera"]]
        true_depth = np.load(world / "truth" / f"{Path(row['image_path']).stem}.npz")["depth"]
        # Independent chain from the generator's own poses: camera -> ego(t_cam) -> world -> reference.
        T_ref_cam = inv_T(T_world_ref) @ np.asarray(cam["T_world_ego"]).reshape(4, 4) @ row_T(row, "T_ego_cam")
        true_pts = unproject_depth(true_depth, row_K(row)) @ T_ref_cam[:3, :3].T + T_ref_cam[:3, 3]
        pts = labels.point_map(row, "reference")
        has = ~np.isnan(pts[..., 0])
        assert np.array_equal(has, labels.decode_depth(row) > 0)
        assert not np.any(has & (true_depth == 0)), "a label on a sky pixel"
        err = np.linalg.norm(pts - true_pts, axis=-1)
        near = has & (true_depth <= 80.0)
        worst_near = max(worst_near, float(err[near].max()))
        worst_excess = max(worst_excess, float((err[has] - 5e-4 * true_depth[has]).max()))
        n_near += int(near.sum())
    assert n_near > 500_000  # 17 accepted images of 480x270, most pixels closer than 80 m
    assert worst_near < 0.05
    assert worst_excess < 0.05


def test_point_map_frames_chain_and_reproject_onto_pixel_centres(sim_build):
    labels = LabelSet(sim_build)
    row = next(labels.rows(frame_index=1, camera="CAM_FRONT_RIGHT"))
    cam = labels.point_map(row, "camera")
    ego = labels.point_map(row, "ego")
    world = labels.point_map(row, "world")
    ref = labels.point_map(row, "reference")
    has = ~np.isnan(cam[..., 0])
    T_ego_cam, T_world_ego = row_T(row, "T_ego_cam"), row_T(row, "T_world_ego")
    np.testing.assert_allclose(ego[has], cam[has] @ T_ego_cam[:3, :3].T + T_ego_cam[:3, 3], atol=1e-9)
    np.testing.assert_allclose(world[has], ego[has] @ T_world_ego[:3, :3].T + T_world_ego[:3, 3], atol=1e-9)
    T_ref_world = inv_T(labels.reference_pose(SCENE))
    np.testing.assert_allclose(ref[has], world[has] @ T_ref_world[:3, :3].T + T_ref_world[:3, 3], atol=1e-8)
    # Camera points project back onto the centres of their own pixels (pixel (i, j) -> (i+.5, j+.5)).
    jj, ii = np.nonzero(has)
    u, v, z, kept = project_points(cam[has], row_K(row), row["width"], row["height"], None, 0.0)
    assert len(kept) == has.sum()
    np.testing.assert_allclose(u, ii + 0.5, atol=1e-9)
    np.testing.assert_allclose(v, jj + 0.5, atol=1e-9)
    np.testing.assert_allclose(z, labels.decode_depth(row)[has], rtol=1e-6)
    with pytest.raises(ReaderError, match="not one of camera, ego, world, reference"):
        labels.point_map(row, "map")


def test_point_map_with_distortion_reprojects_exactly(sim_build):
    labels = LabelSet(sim_build)
    row = dict(next(labels.rows(frame_index=0, camera="CAM_FRONT")))
    row["distortion"] = [-0.12, 0.03, 0.001, -0.0005, 0.0]
    depth = np.full((row["height"], row["width"]), 12.5, np.float32)
    pts = labels.point_map(row, "camera", depth=depth)
    u, v, _z, kept = project_points(pts.reshape(-1, 3), row_K(row), row["width"], row["height"], row["distortion"], 0.0)
    jj, ii = np.divmod(kept, row["width"])
    assert len(kept) == depth.size
    np.testing.assert_allclose(u, ii + 0.5, atol=1e-5)
    np.testing.assert_allclose(v, jj + 0.5, atol=1e-5)


def test_reference_pose_is_the_first_keyframe_ego_pose(world, sim_build):
    labels = LabelSet(sim_build)
    frames = _truth(world)["frames"]
    np.testing.assert_allclose(labels.reference_pose(SCENE), np.reshape(frames[0]["T_world_ego"], (4, 4)), atol=1e-9)
    poses = labels.frame_poses(SCENE)
    assert sorted(poses) == [0, 1, 2]
    for f in frames:
        np.testing.assert_allclose(poses[f["index"]], np.reshape(f["T_world_ego"], (4, 4)), atol=1e-9)
        # ...which is not any camera's pose: cameras fire up to ~45 ms before the LiDAR keyframe.
        cam_t = [np.reshape(c["T_world_ego"], (4, 4))[:3, 3] for c in f["cameras"].values()]
        assert min(np.linalg.norm(t - poses[f["index"]][:3, 3]) for t in cam_t) > 1e-3


def test_embedded_images_equal_the_dataset_files(world, sim_build):
    labels = LabelSet(sim_build)
    for row in labels.rows(frame_index=0):
        data = (world / row["image_path"]).read_bytes()
        assert row["image"] == data
        np.testing.assert_array_equal(labels.read_image(row), LabelSet(sim_build).read_image({**row, "image": None}))
    assert labels.stats.image_file_bytes == 0  # every image came from the shard


def test_images_are_read_from_the_dataset_root_when_not_embedded(world, exact_build, tmp_path):
    labels = LabelSet(exact_build)
    row = next(labels.rows())
    assert row["image"] is None
    img = labels.read_image(row)
    assert img.shape == (row["height"], row["width"], 3) and img.dtype == np.uint8
    assert labels.stats.image_file_bytes == (world / row["image_path"]).stat().st_size
    with pytest.raises(ReaderError, match="pass image_root="):
        LabelSet(exact_build, image_root=tmp_path).read_image(row)


def test_label_set_is_picklable_for_dataloader_workers(sim_build):
    labels = LabelSet(sim_build)
    row = next(labels.rows())
    clone = pickle.loads(pickle.dumps(labels))
    np.testing.assert_array_equal(clone.decode_depth(next(clone.rows())), labels.decode_depth(row))


def test_shards_without_a_later_nullable_column_read_it_as_null(sim_build, tmp_path):
    # A shard written before `frame_T_world_ego` existed: the reader falls back to the first
    # camera's pose of each frame for the reference frame.
    out = _copy(sim_build, tmp_path / "labels")
    table = pq.read_table(shard_path(out, SCENE))
    _replace_shard(out, SCENE, table.drop_columns(["frame_T_world_ego"]))
    labels = LabelSet(out)
    row = next(labels.rows())
    assert row["frame_T_world_ego"] is None and "frame_T_world_ego" not in set(row)
    np.testing.assert_array_equal(labels.reference_pose(SCENE), row_T(row, "T_world_ego"))
    joined = store.read_scene(out, shard_path(out, SCENE))  # the store's reader fills it with nulls too
    assert joined.column_names == list(COLUMNS) and joined.column("frame_T_world_ego").null_count == joined.num_rows


def test_unknown_shard_schema_version_fails_naming_the_shard(sim_build, tmp_path):
    out = _copy(sim_build, tmp_path / "labels")
    path = shard_path(out, SCENE)
    table = pq.read_table(path)
    future = json.dumps({**read_shard_info(path).meta, "schema_version": 99}).encode()
    _replace_shard(out, SCENE, table.replace_schema_metadata({META_KEY: future}))
    with pytest.raises(SchemaVersionError) as exc:
        LabelSet(out)
    msg = str(exc.value)
    assert str(path) in msg and "schema version 99" in msg and "upgrade labelgen" in msg and "\n" not in msg


def _v1_folder(sim_build: Path, out: Path) -> Path:
    """A folder as schema version 1 wrote it: verdict columns inside the shard, no verdicts/ or
    records/, a manifest listing the shards."""
    joined = store.read_scene(sim_build, shard_path(sim_build, SCENE))
    meta = {k: v for k, v in read_shard_info(shard_path(sim_build, SCENE)).meta.items() if k != "kind"}
    meta["schema_version"] = 1
    path = out / "shards" / f"{SCENE}.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(joined.replace_schema_metadata({META_KEY: json.dumps(meta).encode()}), path)
    rows = joined.num_rows
    entry = {"path": f"shards/{SCENE}.parquet", "scenes": [SCENE], "rows": rows, "bytes": path.stat().st_size}
    manifest = {"schema_version": 1, "totals": {"scenes": 1, "images": rows}, "shards": [{**entry, "sha256": ""}]}
    (out / "manifest.json").write_text(json.dumps(manifest))
    return path


def test_a_folder_of_schema_version_1_is_refused_naming_labelgen_upgrade(sim_build, tmp_path):
    out = tmp_path / "v1"
    path = _v1_folder(sim_build, out)
    with pytest.raises(SchemaVersionError) as exc:
        LabelSet(out)
    msg = str(exc.value)
    assert msg.startswith(str(out / "manifest.json")) and "schema version 1" in msg
    assert f"`labelgen upgrade {out}`" in msg and "\n" not in msg
    # A v2 manifest over a v1 shard: the shard itself is refused, with the same command.
    manifest = json.loads((sim_build / "manifest.json").read_text())
    manifest["shards"][0]["bytes"] = path.stat().st_size
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(SchemaVersionError) as exc:
        LabelSet(out)
    msg = str(exc.value)
    assert msg.startswith(str(path)) and f"`labelgen upgrade {out}`" in msg and "\n" not in msg
    with pytest.raises(store.FolderSchemaError, match="labelgen upgrade"):
        store.read_scene(out, path)


def test_verify_checks_the_sha256_of_shards_and_verdict_tables(sim_build, tmp_path):
    for kind in ("shards", "verdicts"):
        out = _copy(sim_build, tmp_path / kind)
        path = out / kind / f"{SCENE}.parquet"
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0x01  # same size: only the sha256 can tell
        path.write_bytes(bytes(data))
        LabelSet(out)  # sizes match: opening without verify= does not read the files
        with pytest.raises(ReaderError, match=rf"{path}: sha256 differs from the manifest"):
            LabelSet(out, verify=True)


def test_missing_or_resized_verdict_table_is_a_clear_error(sim_build, tmp_path):
    out = _copy(sim_build, tmp_path / "labels")
    vpath = verdict_path(out, SCENE)
    vpath.write_bytes(vpath.read_bytes() + b"\0")
    with pytest.raises(ReaderError, match=r"verdicts/synth-0000.parquet: \d+ bytes but the manifest records"):
        LabelSet(out)
    vpath.unlink()
    with pytest.raises(ReaderError, match=r"verdicts/synth-0000.parquet: listed in .* but missing"):
        LabelSet(out)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["verdicts"] = []
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ReaderError, match="no verdict table listed for scene 'synth-0000'.*--refilter"):
        LabelSet(out)


def test_scenes_argument_opens_only_those_scenes(sim_build, tmp_path):
    labels = LabelSet(sim_build, scenes=[SCENE])
    assert labels.scenes == [SCENE] and len(labels) == 18
    with pytest.raises(ReaderError, match="no scene 'nope'"):
        LabelSet(sim_build, scenes=["nope"])


def test_manifest_problems_are_clear_errors(sim_build, tmp_path):
    with pytest.raises(ReaderError, match="no manifest"):
        LabelSet(tmp_path)
    manifest = json.loads((sim_build / "manifest.json").read_text())
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "schema_version": 7}))
    with pytest.raises(SchemaVersionError, match="manifest.json: schema version 7 .* upgrade labelgen"):
        LabelSet(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ReaderError, match="listed in .* but missing"):
        LabelSet(tmp_path)


def test_rows_without_a_dense_label_say_so(sim_build):
    labels = LabelSet(sim_build)
    row = dict(next(labels.rows()))
    row.update(depth=None, error="samples/x.jpg: image is empty or corrupt")
    with pytest.raises(ReaderError, match="has no 'depth'.*image is empty or corrupt"):
        labels.decode_depth(row)


# --- generic readers: the folder needs no labelgen code (docs/schema.md) ------------------------------

_JOIN = ["scene", "frame_index", "camera"]


def _expected_verdicts(out: Path) -> dict[tuple, tuple]:
    return {tuple(r[k] for k in KEY): (r["accepted"], list(r["reasons"])) for r in LabelSet(out).rows()}


def test_pyarrow_datasets_read_and_join_the_folder(sim_build):
    import pyarrow.dataset as ds

    labels, verdicts = ds.dataset(sim_build / "shards").to_table(), ds.dataset(sim_build / "verdicts").to_table()
    # Acero joins scalar columns (not list columns such as K or reasons): join the keys, then take.
    pairs = (
        labels.select(_JOIN)
        .append_column("_l", pa.array(np.arange(labels.num_rows)))
        .join(verdicts.select(_JOIN).append_column("_v", pa.array(np.arange(verdicts.num_rows))), keys=_JOIN)
    )
    table = labels.take(pairs["_l"])
    for name in ("accepted", "reasons", "patterns"):
        table = table.append_column(name, verdicts[name].take(pairs["_v"]))
    assert table.num_rows == labels.num_rows == 18 and set(table.column_names) == set(COLUMNS)
    got = {
        tuple(r[k] for k in KEY): (r["accepted"], r["reasons"])
        for r in table.select([*KEY, "accepted", "reasons"]).to_pylist()
    }
    assert got == _expected_verdicts(sim_build)
    # Scalar columns join directly.
    scalar = ds.dataset(sim_build / "shards").to_table(columns=[*_JOIN, "abs_rel"])
    joined = scalar.join(verdicts.select([*_JOIN, "accepted"]), keys=_JOIN)
    assert joined.num_rows == 18


def test_pandas_reads_and_joins_the_folder(sim_build):
    pd = pytest.importorskip("pandas")
    out = str(sim_build)
    df = pd.read_parquet(f"{out}/shards").merge(
        pd.read_parquet(f"{out}/verdicts"), on=["scene", "frame_index", "camera"]
    )
    assert len(df) == 18 and set(df.columns) == set(COLUMNS)
    got = {(r.scene, int(r.frame_index), r.camera): (bool(r.accepted), list(r.reasons)) for r in df.itertuples()}
    assert got == _expected_verdicts(sim_build)


def test_polars_reads_and_joins_the_folder(sim_build):
    pl = pytest.importorskip("polars")
    out = str(sim_build)
    df = pl.read_parquet(f"{out}/shards/*.parquet").join(
        pl.read_parquet(f"{out}/verdicts/*.parquet"), on=["scene", "frame_index", "camera"]
    )
    assert df.height == 18 and set(df.columns) == set(COLUMNS)
    got = {(r["scene"], r["frame_index"], r["camera"]): (r["accepted"], r["reasons"]) for r in df.iter_rows(named=True)}
    assert got == _expected_verdicts(sim_build)


def test_duckdb_reads_and_joins_the_folder(sim_build):
    duckdb = pytest.importorskip("duckdb")
    out = str(sim_build)
    sql = (
        f"SELECT scene, frame_index, camera, accepted, reasons, depth FROM '{out}/shards/*.parquet' "
        f"JOIN '{out}/verdicts/*.parquet' USING (scene, frame_index, camera)"
    )
    rows = duckdb.sql(sql).fetchall()
    assert len(rows) == 18
    assert {r[:3]: (r[3], list(r[4])) for r in rows} == _expected_verdicts(sim_build)
    assert all(r[5] is None or bytes(r[5]).startswith(b"\x89PNG") for r in rows)


# --- integrity: cheap by default, hashes on request -------------------------------------------------


def test_opening_hashes_nothing_and_reads_no_data_page(sim_build, monkeypatch):
    import labelgen.reader as reader

    hashed: list[Path] = []
    monkeypatch.setattr(reader, "file_sha256", lambda path: hashed.append(Path(path)) or file_sha256(path))
    labels = LabelSet(sim_build)
    assert hashed == [] and labels.stats.parquet_bytes == 0 and labels.stats.verdict_tables_read == 0
    LabelSet(sim_build, verify=True)
    assert sorted(p.parent.name for p in hashed) == ["shards", "verdicts"]


def test_a_hand_written_shard_with_a_nan_pose_gives_no_points(sim_build, tmp_path):
    rows = store.read_scene(sim_build, shard_path(sim_build, SCENE)).to_pylist()
    bad = (1, "CAM_FRONT")
    for r in rows:
        if (r["frame_index"], r["camera"]) == bad:
            r["T_world_ego"] = [float("nan"), *r["T_world_ego"][1:]]
    out = tmp_path / "labels"
    meta = read_shard_info(shard_path(sim_build, SCENE)).meta
    store.write_scene(out, SCENE, rows, meta, read_shard_info(verdict_path(sim_build, SCENE)).meta)
    write_manifest(out, build_manifest(out))
    labels = LabelSet(out, verify=True)
    for row in labels.rows(frame_index=1):
        for frame in ("camera", "ego", "world", "reference"):
            pts = labels.point_map(row, frame, source="lidar_depth")
            if row["camera"] == bad[1]:
                assert np.isnan(pts).all(), frame  # no point of this row is valid, in any frame
            else:
                assert np.isfinite(pts).all(axis=-1).sum() == (labels.decode_lidar(row) > 0).sum(), frame


def test_where_ranges_and_expressions_select_and_prune(sim_build):
    labels = LabelSet(sim_build)
    every = list(labels.rows())
    expected = [r.index for r in every if r["abs_rel"] is not None and r["abs_rel"] < 0.01]
    assert 0 < len(expected) < len(every)
    assert [r.index for r in labels.rows(where="abs_rel < 0.01")] == expected
    assert [r.index for r in labels.rows(where=pc.field("abs_rel") < 0.01)] == expected
    front = [r.index for r in every if r["camera"] == "CAM_FRONT" and r["frame_index"] >= 1]
    assert [r.index for r in labels.rows(where="frame_index >= 1 and camera == 'CAM_FRONT'")] == front

    # A range on frame_index (one frame per row group) reads only the group it can match.
    labels.stats.reset()
    rows = list(labels.rows(where="0 < frame_index < 2"))
    assert {r["frame_index"] for r in rows} == {1} and len(rows) == 6
    assert labels.stats.row_groups_read == 1 and labels.stats.row_groups_pruned == 2
    labels.stats.reset()
    assert len(list(labels.rows(where="not (frame_index <= 1) or frame_index > 5"))) == 6
    assert labels.stats.row_groups_read == 1 and labels.stats.row_groups_pruned == 2
    labels.stats.reset()  # an Arrow expression is pruned by Arrow's own statistics pass
    assert len(list(labels.rows(where=pc.field("frame_index") >= 2))) == 6
    assert labels.stats.row_groups_read == 1 and labels.stats.row_groups_pruned == 2
    # Keywords and where= combine with "and".
    assert [r.index for r in labels.rows(camera="CAM_FRONT", where="frame_index >= 1")] == front


def test_where_filters_the_verdict_columns(sim_build, tmp_path):
    labels = LabelSet(sim_build)
    every = list(labels.rows())
    rejected = [r.index for r in every if not r["accepted"]]
    assert [r.index for r in labels.rows(where="not accepted")] == rejected
    assert [r.index for r in labels.rows(where=pc.field("accepted") == False)] == rejected  # noqa: E712
    pattern = next(p for r in every for p in r["patterns"])
    with_pattern = [r.index for r in every if pattern in r["patterns"]]
    assert [r.index for r in labels.rows(where=f"'{pattern}' in patterns")] == with_pattern
    # Re-judged verdicts (frame 1 all rejected) prune its row group for a filter on accepted.
    out = _copy(sim_build, tmp_path / "labels")
    _rejudge(out, SCENE, lambda r: r.update(accepted=False) if r["frame_index"] == 1 else None)
    labels = LabelSet(out)
    got = list(labels.rows(where="accepted and frame_index <= 1"))
    assert got and {r["frame_index"] for r in got} == {0}
    assert labels.stats.row_groups_read == 1 and labels.stats.row_groups_pruned == 2


def test_an_arrow_expression_of_the_wrong_types_is_an_error_naming_the_expression(sim_build):
    labels = LabelSet(sim_build)
    with pytest.raises(ReaderError, match=r"rows\(where=.*camera.*\): the expression does not apply to the columns"):
        list(labels.rows(where=pc.field("camera") < 3))


def test_an_expression_arrow_cannot_prune_by_still_selects_its_rows(sim_build, monkeypatch):
    """Row-group pruning is an optimisation: where Arrow cannot split a shard by the expression, every
    group is read and the rows are filtered after (the same rows)."""
    import labelgen.reader as reader_module

    labels = LabelSet(sim_build)
    want = [r.index for r in labels.rows(where=pc.field("frame_index") >= 2)]

    def cannot_split(*a, **kw):
        raise pa.ArrowNotImplementedError("no statistics pass for this expression")

    # the one call of the pruning pass that reaches Arrow's dataset layer
    monkeypatch.setattr(reader_module.storage, "arrow_filesystem", cannot_split)
    labels = LabelSet(sim_build)
    assert [r.index for r in labels.rows(where=pc.field("frame_index") >= 2)] == want
    assert labels.stats.row_groups_pruned == 0 and labels.stats.row_groups_read == 3


def test_float_equality_and_unknown_names_are_errors_naming_the_fix(sim_build):
    labels = LabelSet(sim_build)
    with pytest.raises(ReaderError, match=r"abs_rel is a float column .* rows\(where=\"abs_rel < 0.1\"\)"):
        list(labels.rows(abs_rel=0.1))
    with pytest.raises(ReaderError, match="float column"):
        list(labels.rows(delta1=[1.0, 0.5]))
    assert list(labels.rows(abs_rel=None)) == [r for r in labels.rows() if r["abs_rel"] is None]  # null test is fine
    for bad in ({"abs_rl": 1}, {"where": "abs_rl < 0.1"}, {"where": pc.field("abs_rl") < 0.1}):
        with pytest.raises(ReaderError, match="'abs_rl' is not a column|cannot filter on 'abs_rl'") as exc:
            list(labels.rows(**bad))
        assert "filterable columns: abs_rel, abs_rel_holdout, accepted" in str(exc.value)
    with pytest.raises(ReaderError, match="frame_index is int32 but 'x' is a string"):
        list(labels.rows(frame_index="x"))
    with pytest.raises(ReaderError, match="where= takes a string"):
        list(labels.rows(where=0.1))
    assert len(labels.scenes) == 1 and repr(labels) == f"LabelSet({str(sim_build)!r}: 1 scene, {len(labels)} rows)"
    # A pattern or rule no build can hold is a typo, not an empty selection.
    with pytest.raises(ReaderError, match=r"'sky' is never in patterns; patterns holds a, b, c, d, e, collapse"):
        list(labels.rows(where="abs_rel < 0.1 or not ('sky' in patterns)"))
    with pytest.raises(ReaderError, match=r"'bogus' is never in reasons; reasons holds low_overlap, high_abs_rel"):
        list(labels.rows(where="'bogus' in reasons"))
    assert list(labels.rows(where="'high_abs_rel' in reasons")) == [
        r for r in labels.rows() if "high_abs_rel" in r["reasons"]
    ]


def test_scene_columns_read_some_columns_uncached_and_frame_poses_of_rows_follow_the_rule(sim_build):
    from labelgen.reader import frame_poses_of

    labels = LabelSet(sim_build)
    cols = labels.scene_columns(SCENE, ["frame_index", "camera", "width"])
    assert cols.column_names == ["frame_index", "camera", "width"] and cols.num_rows == 18
    table = labels.scene_table(SCENE)
    assert cols.column("camera").to_pylist() == table.column("camera").to_pylist()
    labels = LabelSet(sim_build)
    labels.scene_columns(SCENE, ["frame_index"])
    assert labels._scene_tables == {}  # not cached
    with pytest.raises(ReaderError, match="not non-blob label columns"):
        labels.scene_columns(SCENE, ["depth"])
    poses = labels.frame_poses(SCENE)
    got = frame_poses_of(labels.rows(SCENE))
    assert sorted(got) == sorted(poses) and all(np.array_equal(got[f], poses[f]) for f in poses)
    # Without frame_T_world_ego the first camera row's T_world_ego of each frame is used.
    rows = [{**r, "frame_T_world_ego": None} for r in labels.rows(SCENE)]
    first = {}
    for r in rows:
        first.setdefault(r["frame_index"], r["T_world_ego"])
    fallback = frame_poses_of(rows)
    assert all(np.array_equal(fallback[f], np.asarray(first[f]).reshape(4, 4)) for f in first)
