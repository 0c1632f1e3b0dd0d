"""Tests of the synthetic world (labelgen.synthetic) and the sim depth backend (labelgen.depth.sim)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from labelgen.depth.base import DepthInput, DepthModelError, DepthOutput
from labelgen.depth.sim import SimModel, affine_params
from labelgen.geometry import lidar_depth_image, make_T, quat_to_rot, transform_points
from labelgen.synthetic import generate_world
from labelgen.synthetic import inject as inj
from labelgen.synthetic import scene as sc
from labelgen.synthetic.egobody import EgoBody, body_mask
from labelgen.synthetic.inject import (
    COLLAPSE_LIDAR_SHARE,
    MIN_DEPTH_RATIO,
    MIN_LIDAR_SHARE,
    OCCLUDER_DISTANCES_M,
    PATTERNS,
    clipped_share,
    fit_weighted_l1,
    identity_is_optimal,
    lidar_depth_ratio,
    plan_injections,
    relocate,
    relocation_slots,
)
from labelgen.synthetic.rig import CAMERA_CHANNELS
from labelgen.synthetic.selfcheck import failed_rules, image_metrics, roe_reference

W, H = 240, 135
SHARE = 5 / 12  # 1 scene x 2 samples x 6 cameras: exactly one image per pattern


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    info = generate_world(out, scenes=1, samples=2, seed=3, width=W, height=H, inject=True, inject_share=SHARE)
    return info.root


@pytest.fixture(scope="module")
def clean_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth_clean")
    return generate_world(out, scenes=1, samples=2, seed=3, width=W, height=H, inject=False).root


def _tables(root: Path) -> dict[str, list[dict]]:
    return {p.stem: json.loads(p.read_text()) for p in (root / "v1.0-mini").glob("*.json")}


def _pose(rec: dict) -> np.ndarray:
    return make_T(quat_to_rot(rec["rotation"]), rec["translation"])


class _Devkit:
    """The nuScenes devkit chain, written from the tables (independent of labelgen's adapter)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        t = _tables(root)
        self.t = t
        self.ego = {r["token"]: r for r in t["ego_pose"]}
        self.cs = {r["token"]: r for r in t["calibrated_sensor"]}
        self.sensor = {r["token"]: r for r in t["sensor"]}
        self.sd = {r["token"]: r for r in t["sample_data"]}

    def channel(self, sd: dict) -> str:
        return self.sensor[self.cs[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]

    def keyframes(self, sample_token: str) -> dict[str, dict]:
        return {self.channel(r): r for r in self.sd.values() if r["sample_token"] == sample_token and r["is_key_frame"]}

    def lidar_world(self, sd: dict) -> np.ndarray:
        pts = np.fromfile(self.root / sd["filename"], dtype="<f4").reshape(-1, 5)[:, :3]
        T = _pose(self.ego[sd["ego_pose_token"]]) @ _pose(self.cs[sd["calibrated_sensor_token"]])
        return transform_points(T, pts)

    def camera(self, sd: dict) -> tuple[np.ndarray, np.ndarray]:
        cs = self.cs[sd["calibrated_sensor_token"]]
        return np.array(cs["camera_intrinsic"]), _pose(self.ego[sd["ego_pose_token"]]) @ _pose(cs)

    def truth(self, sd: dict) -> np.ndarray:
        return np.load(self.root / "truth" / (Path(sd["filename"]).name[:-4] + ".npz"))["depth"]

    def lidar_depth(self, cam_sd: dict, lidar_sd: dict) -> np.ndarray:
        K, T_world_cam = self.camera(cam_sd)
        return lidar_depth_image(self.lidar_world(lidar_sd), K, T_world_cam, cam_sd["width"], cam_sd["height"])

    def rgb(self, sd: dict) -> np.ndarray:
        return cv2.cvtColor(cv2.imread(str(self.root / sd["filename"])), cv2.COLOR_BGR2RGB)


def _injections(root: Path) -> dict[str, dict]:
    return {r["image_path"]: r for r in json.loads((root / "truth" / "injections.json").read_text())}


def _body(root: Path, sd: dict) -> np.ndarray | None:
    """The true ego-body mask of the camera of ``sd`` (None: that camera does not see the body)."""
    rec = _injections(root).get(sd["filename"], {}).get("ego_body")
    return None if rec is None else cv2.imread(str(root / rec["mask_path"]), cv2.IMREAD_GRAYSCALE) > 0


def _visible(root: Path, sd: dict, lidar_depth: np.ndarray) -> np.ndarray:
    """The LiDAR depth image without the pixels on the ego body (what labelgen keeps with self-masking)."""
    body = _body(root, sd)
    return lidar_depth if body is None else np.where(body, 0.0, lidar_depth).astype(np.float32)


# --- layout -------------------------------------------------------------------------------------


def test_world_has_all_13_tables_six_cameras_and_every_file(world: Path) -> None:
    t = _tables(world)
    assert set(t) == {
        "category",
        "attribute",
        "visibility",
        "instance",
        "sensor",
        "calibrated_sensor",
        "ego_pose",
        "log",
        "scene",
        "sample",
        "sample_data",
        "sample_annotation",
        "map",
    }
    channels = {r["channel"]: r["modality"] for r in t["sensor"]}
    assert channels == {**dict.fromkeys(CAMERA_CHANNELS, "camera"), "LIDAR_TOP": "lidar"}
    assert [s["name"] for s in t["scene"]] == ["synth-0000"]
    for sd in t["sample_data"]:
        path = world / sd["filename"]
        assert path.is_file(), sd["filename"]
        assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
        if sd["fileformat"] == "pcd":
            assert path.stat().st_size % 20 == 0 and path.stat().st_size > 0
        else:
            assert (sd["width"], sd["height"]) == (W, H)
            assert cv2.imread(str(path)).shape == (H, W, 3)
    logs = {r["token"] for r in t["log"]}
    assert t["map"] and set(t["map"][0]["log_tokens"]) == logs
    assert cv2.imread(str(world / t["map"][0]["filename"]), cv2.IMREAD_UNCHANGED) is not None


def test_keyframes_are_2hz_with_linked_intermediate_sweeps(world: Path) -> None:
    dk = _Devkit(world)
    samples = sorted(dk.t["sample"], key=lambda s: s["timestamp"])
    assert len(samples) == 2 and samples[0]["next"] == samples[1]["token"] and samples[1]["prev"] == samples[0]["token"]
    assert abs(samples[1]["timestamp"] - samples[0]["timestamp"] - 500_000) < 2_000
    lidar = [r for r in dk.sd.values() if dk.channel(r) == "LIDAR_TOP"]
    first = next(r for r in lidar if r["prev"] == "")
    chain = [first]
    while chain[-1]["next"]:
        chain.append(dk.sd[chain[-1]["next"]])
    assert len(chain) == len(lidar) == 2 + 4
    assert [r["is_key_frame"] for r in chain] == [True, False, False, False, False, True]
    assert all(a["timestamp"] < b["timestamp"] for a, b in zip(chain, chain[1:], strict=False))
    # A non-keyframe points to the sample that follows it in time.
    assert all(r["sample_token"] == samples[1]["token"] for r in chain[1:])
    # Cameras fire at their own times, each with its own ego pose; the ego moves between them.
    cams = dk.keyframes(samples[0]["token"])
    stamps = {c: r["timestamp"] for c, r in cams.items() if c != "LIDAR_TOP"}
    assert len(set(stamps.values())) == 6
    poses = [_pose(dk.ego[cams[c]["ego_pose_token"]])[:3, 3] for c in ("CAM_FRONT_LEFT", "CAM_BACK_LEFT")]
    assert np.linalg.norm(poses[0] - poses[1]) > 0.1
    assert all(r["translation"][2] == 0.0 for r in dk.t["ego_pose"])


def test_world_json_trajectory_matches_the_lidar_ego_poses(world: Path) -> None:
    dk = _Devkit(world)
    wj = json.loads((world / "truth" / "world.json").read_text())
    assert wj["seed"] == 3 and wj["parameters"]["width"] == W
    frames = wj["scenes"][0]["frames"]
    by_file = {r["filename"]: r for r in dk.sd.values()}
    for f in frames:
        sd = by_file[f["lidar_path"]]
        assert sd["timestamp"] == f["timestamp_us"]
        np.testing.assert_allclose(
            np.array(f["T_world_ego"]).reshape(4, 4), _pose(dk.ego[sd["ego_pose_token"]]), atol=1e-9
        )


# --- truth consistency --------------------------------------------------------------------------


def test_keyframe_lidar_lands_on_the_true_depth_of_every_camera(world: Path) -> None:
    dk = _Devkit(world)
    inj = _injections(world)
    for sample in dk.t["sample"]:
        kf = dk.keyframes(sample["token"])
        for ch in CAMERA_CHANNELS:
            lid = dk.lidar_depth(kf[ch], kf["LIDAR_TOP"])
            truth = dk.truth(kf[ch])
            body = _body(world, kf[ch])
            if body is not None:
                # The LiDAR sees the ground behind the ego body: every point painted onto the body is
                # far behind the body's own depth (this is what self-masking removes).
                on = (lid > 0) & body
                assert on.sum() > 100 and np.all(lid[on] > 2.0 * truth[on]), ch
                lid = _visible(world, kf[ch], lid)
            hit = lid > 0
            if inj.get(kf[ch]["filename"], {}).get("pattern") == "e":
                continue  # almost no LiDAR left by design
            assert hit.sum() > 645, ch
            rel = np.abs(truth[hit] - lid[hit]) / lid[hit]
            assert np.median(rel) < 0.01, (ch, np.median(rel))
            # Outliers are occlusion edges (parallax between LiDAR and camera), a small minority.
            assert np.mean(rel > 0.1) < 0.06, (ch, np.mean(rel > 0.1))


def test_raycaster_hits_analytic_shapes_at_hand_computed_distances() -> None:
    bld = sc._Builder()
    bld.box([10, -1, 0], [12, 1, 2], sc.MAT_VEHICLE, 1, (0.5, 0.5, 0.5))
    bld.add(sc.KIND_CYL, [0, 10, 0.5, 0, 5], sc.MAT_POLE, 2, (0.5, 0.5, 0.5))
    bld.add(sc.KIND_ELL, [-10, 0, 1, 2, 1, 1], sc.MAT_FOLIAGE, 3, (0.5, 0.5, 0.5))
    bld.add(sc.KIND_QUAD, [0, -10, 1, np.radians(45.0), 3, 3], sc.MAT_BILLBOARD, 4, (0.5, 0.5, 0.5))
    bld.box([20, -1, 0], [22, 1, 2], sc.MAT_VEHICLE, 5, (0.5, 0.5, 0.5), velocity=(-5, 0, 0))
    world = sc.World(bld.finish(), np.eye(4), 1.0, 0.0, 0.0, 10.0, np.array([0, 0, 1.0]), 0)
    o = np.array([0.0, 0.0, 1.0])
    dirs = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, -1], [0, 0, 1], [1, 0, -0.5]], float)
    h = sc.cast_rays(world, o, dirs, time_s=0.0)
    # box face x=10; cylinder surface y=9.5; ellipsoid x=-8; quad through (0,-10) at 45 deg -> y=-10;
    # ground at t=1 (unit down); sky; the ray (1,0,-0.5) meets the ground at t=2 before the box.
    np.testing.assert_allclose(h.t[:5], [10.0, 9.5, 8.0, 10.0, 1.0], atol=1e-9)
    assert np.isinf(h.t[5]) and h.kind[5] == sc.KIND_NONE
    assert h.t[6] == pytest.approx(2.0) and h.kind[6] == sc.KIND_GROUND
    np.testing.assert_allclose(h.normal[0], [-1, 0, 0])
    np.testing.assert_allclose(h.normal[1], [0, -1, 0], atol=1e-12)
    # The moving box (x in [20,22] at t=0, -5 m/s) is at x in [10,12] at t=2 and at [5,7] at t=3.
    far = np.array([[1.0, 0.0, 0.0]])
    world.prims.box_min[0] += (0, 100, 0)
    world.prims.box_max[0] += (0, 100, 0)  # move the static box out of the way
    assert sc.cast_rays(world, o, far, time_s=3.0).t[0] == pytest.approx(5.0)


def test_raycaster_broad_phase_matches_brute_force_on_a_random_street() -> None:
    world = sc.build_world(11, 2.0)
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(3000, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) * np.sign(rng.uniform(-1, 0.3, 3000))
    o = np.array([3.0, -1.5, 1.6])
    fast = sc.cast_rays(world, o, dirs, 0.7, grid=(30, 100), tile=8)
    p = world.prims
    shift = p.velocity * 0.7
    best = np.full(len(dirs), np.inf)
    for i in range(p.count):  # brute force: every primitive against every ray, no culling
        oo = np.broadcast_to(o - shift[i], dirs.shape)
        if i < p.n_box:
            t = sc._box_pairs(
                oo, dirs, np.broadcast_to(p.box_min[i], dirs.shape), np.broadcast_to(p.box_max[i], dirs.shape)
            )
        elif i < p.n_box + p.n_cyl:
            t = sc._cyl_pairs(oo, dirs, np.broadcast_to(p.cyl[i - p.n_box], (len(dirs), 5)))
        elif i < p.n_box + p.n_cyl + p.n_ell:
            t = sc._ell_pairs(oo, dirs, np.broadcast_to(p.ell[i - p.n_box - p.n_cyl], (len(dirs), 6)))
        else:
            continue
        best = np.minimum(best, t)
    tg = np.where(dirs[:, 2] < 0, -o[2] / dirs[:, 2], np.inf)
    gd = np.hypot(tg * dirs[:, 0], tg * dirs[:, 1])
    best = np.minimum(best, np.where(gd < sc.GROUND_RADIUS_M, tg, np.inf))
    np.testing.assert_array_equal(np.isfinite(fast.t), np.isfinite(best))
    ok = np.isfinite(best)
    np.testing.assert_allclose(fast.t[ok], best[ok], rtol=1e-12)


def test_truth_depth_is_camera_z_of_the_ground_for_a_level_camera() -> None:
    world = sc.World(sc._Builder().finish(), np.eye(4), 1.0, 0.0, 0.0, 10.0, np.array([0, 0, 1.0]), 0)
    from labelgen.synthetic.render import render_camera
    from labelgen.synthetic.rig import _R_EGO_CAM_FORWARD, CameraSpec

    K = np.array([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = _R_EGO_CAM_FORWARD
    T[2, 3] = 1.5
    r = render_camera(world, CameraSpec("CAM_FRONT", 160, 90, K, T, 0), T, 0.0, np.random.default_rng(0))
    rows = np.arange(90) + 0.5
    expected = np.where(rows > 45, 1.5 * 100.0 / np.maximum(rows - 45, 1e-9), 0.0)
    expected = np.where(expected * np.hypot(1, 80 / 100) < sc.GROUND_RADIUS_M * 0.99, expected, r.depth[:, 80])
    np.testing.assert_allclose(r.depth[:, 80], expected, rtol=1e-6)
    assert np.all(r.depth[:45] == 0)  # sky above the horizon


# --- determinism --------------------------------------------------------------------------------


def test_same_seed_gives_identical_bytes_and_another_seed_differs(tmp_path: Path) -> None:
    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    kw = dict(scenes=1, samples=1, width=96, height=54, inject=True, inject_share=0.5)
    a = files(generate_world(tmp_path / "a", seed=5, **kw).root)
    b = files(generate_world(tmp_path / "b", seed=5, **kw).root)
    c = files(generate_world(tmp_path / "c", seed=6, **kw).root)
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert a.keys() != c.keys() or any(a[k] != c[k] for k in a)


def test_regenerating_replaces_a_world_but_refuses_a_foreign_folder(tmp_path: Path) -> None:
    kw = dict(scenes=1, samples=1, width=64, height=36, inject=False)
    generate_world(tmp_path, seed=1, **kw)
    generate_world(tmp_path, seed=1, **kw)
    other = tmp_path / "other"
    (other / "world").mkdir(parents=True)
    with pytest.raises(FileExistsError, match="not written by the synthetic generator"):
        generate_world(other, seed=1, **kw)


# --- sim model ----------------------------------------------------------------------------------


def test_sim_model_returns_truth_under_a_near_metric_affine(world: Path) -> None:
    dk = _Devkit(world)
    inj = _injections(world)
    model = SimModel(world, seed=0)
    assert model.identity == {"backend": "sim", "file": None, "sha256": None, "seed": 0}
    # The ego body needs nothing of the model (it sees the body and returns its true depth).
    cams = [
        r
        for r in dk.sd.values()
        if r["fileformat"] == "jpg" and inj.get(r["filename"], {}).get("pattern") in (None, "ego_body")
    ]
    assert any(inj.get(r["filename"], {}).get("pattern") == "ego_body" for r in cams)
    outs = model.predict([DepthInput(dk.rgb(r), dk.camera(r)[0], r["filename"]) for r in cams])
    for r, out in zip(cams, outs, strict=True):
        assert isinstance(out, DepthOutput)
        truth = dk.truth(r)
        np.testing.assert_array_equal(out.mask, truth > 0)
        m = out.mask
        A = np.column_stack([out.depth[m], np.ones(m.sum())])
        (s, t), *_ = np.linalg.lstsq(A, truth[m], rcond=None)
        resid = A @ [s, t] - truth[m]
        assert np.median(np.abs(resid) / truth[m]) < 0.02
        s_true, t_true = affine_params(0, r["filename"], float(truth[m].min()))
        assert s == pytest.approx(s_true, rel=0.05) and 0.8 <= s_true <= 1.2 and -1 <= t_true <= 1
        assert np.all(out.depth[m] > 0)
    again = model.predict([DepthInput(dk.rgb(cams[0]), dk.camera(cams[0])[0], cams[0]["filename"])])[0]
    np.testing.assert_array_equal(again.depth, outs[0].depth)
    other = SimModel(world, seed=1).predict([DepthInput(dk.rgb(cams[0]), dk.camera(cams[0])[0], cams[0]["filename"])])[
        0
    ]
    assert not np.array_equal(other.depth, outs[0].depth)


def test_sim_model_refuses_roots_and_images_without_truth(tmp_path: Path, world: Path) -> None:
    with pytest.raises(DepthModelError, match="only on dataset roots written by the synthetic generator"):
        SimModel(tmp_path)
    out = SimModel(world).predict([DepthInput(np.zeros((H, W, 3), np.uint8), np.eye(3), "samples/CAM_FRONT/x.jpg")])
    assert isinstance(out[0], DepthModelError) and "x.npz" in str(out[0])


# --- failure injection --------------------------------------------------------------------------


def test_injection_schedule_is_seeded_balanced_and_one_per_image() -> None:
    plan = plan_injections(0, 2, 4, 0.3)
    assert len(plan) == round(0.3 * 48)
    assert len({(p.scene, p.frame, p.channel) for p in plan}) == len(plan)
    counts = {k: sum(p.pattern == k for p in plan) for k in "abcde"}
    assert max(counts.values()) - min(counts.values()) <= 1
    assert plan == plan_injections(0, 2, 4, 0.3) and plan != plan_injections(1, 2, 4, 0.3)


def test_injected_images_differ_from_clean_ones_as_designed(world: Path, clean_world: Path) -> None:
    dk, dk0 = _Devkit(world), _Devkit(clean_world)
    inj = _injections(world)
    assert sorted(r["pattern"] for r in inj.values() if r["pattern"] in PATTERNS) == list("abcde")
    by_file = {r["filename"]: r for r in dk.sd.values()}
    clean_by_file = {r["filename"]: r for r in dk0.sd.values()}
    for path, rec in inj.items():
        assert {"image_path", "pattern", "scene", "frame_index", "camera"} <= rec.keys()
        sd, sd0 = by_file[path], clean_by_file[path]
        lidar_sd = dk.keyframes(sd["sample_token"])["LIDAR_TOP"]
        rgb, rgb0 = dk.rgb(sd), dk0.rgb(sd0)
        if rec["pattern"] == "a":
            z = np.load(world / "truth" / (Path(path).name[:-4] + ".npz"))
            lid = _visible(world, sd, dk.lidar_depth(sd, lidar_sd)) > 0
            assert (lid & z["inject_mask"]).sum() / lid.sum() >= 0.15
            assert clipped_share(rgb) < 0.05
        elif rec["pattern"] == "b":
            assert clipped_share(rgb) >= 0.4 > clipped_share(rgb0) + 0.3
        elif rec["pattern"] == "d":
            sharp = cv2.Laplacian(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()
            sharp0 = cv2.Laplacian(cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()
            assert sharp < 0.3 * sharp0
        elif rec["pattern"] == "e":
            n = (dk.lidar_depth(sd, lidar_sd) > 0).sum()
            n0 = (dk0.lidar_depth(sd0, dk0.keyframes(sd0["sample_token"])["LIDAR_TOP"]) > 0).sum()
            assert n < 300 < 645 < n0
            # The other cameras keep enough LiDAR to pass the point-count rule.
            for ch, other in dk.keyframes(sd["sample_token"]).items():
                if ch not in ("LIDAR_TOP", rec["camera"]):
                    assert (dk.lidar_depth(other, lidar_sd) > 0).sum() > 645 * 2


def test_reference_filter_metrics_catch_each_pattern_and_pass_clean_images(world: Path) -> None:
    dk = _Devkit(world)
    inj = _injections(world)
    model = SimModel(world, seed=0)
    for sample in dk.t["sample"]:
        kf = dk.keyframes(sample["token"])
        for ch in CAMERA_CHANNELS:
            sd = kf[ch]
            rgb = dk.rgb(sd)
            out = model.predict([DepthInput(rgb, dk.camera(sd)[0], sd["filename"])])[0]
            lidar = dk.lidar_depth(sd, kf["LIDAR_TOP"])
            # Judged as labelgen does with self-masking on: no LiDAR on the ego body.
            m = image_metrics(out.depth, out.mask, _visible(world, sd, lidar), rgb)
            fired = set(failed_rules(m))
            pattern = inj.get(sd["filename"], {}).get("pattern")
            if pattern in (None, "ego_body"):
                assert not fired, (ch, m)
            elif pattern == "a":
                assert "overlap" in fired and m["exposure"] < 0.05
            elif pattern == "b":
                assert m["exposure"] >= 0.4 and fired & {"abs_rel", "delta1", "overlap"}
            elif pattern in ("c", "d"):
                assert fired & {"abs_rel", "delta1"} and m["exposure"] < 0.05
            if pattern in ("b", "c", "d"):
                # The model's error is structural: the alignment keeps the model's own affine,
                # so only the pattern's rules fire, not the scale/shift ones of pattern (e).
                s_true, t_true = affine_params(0, sd["filename"], 0.5)
                assert not fired & {"scale", "shift"}, (pattern, m)
                assert m["scale"] == pytest.approx(s_true, rel=0.06), (pattern, m)
            elif pattern == "e":
                assert m["lidar_points"] < 300 or m["uv_spread"] < 40
            elif pattern == "collapse":
                # Far-depth outliers on a few % of the LiDAR pixels collapse the plain ROE fit.
                assert m["scale"] < 0.05 and "scale" in fired, m
                assert m["overlap"] >= 0.97 and m["exposure"] < 0.05


def test_occluders_are_placed_nearer_until_the_lidar_sees_them(world: Path) -> None:
    inj = _injections(world)
    occluded = [r for r in inj.values() if r["pattern"] in ("a", "c")]
    assert occluded
    for rec in occluded:
        tries = rec["placement_tries"]
        dists = [d for d, _ in tries]
        # Distances are tried in order, and the search stops at the first that reaches the share.
        assert dists == list(OCCLUDER_DISTANCES_M[rec["pattern"]][: len(dists)])
        assert all(sh < MIN_LIDAR_SHARE[rec["pattern"]] for _, sh in tries[:-1])
        if len(tries) < len(OCCLUDER_DISTANCES_M[rec["pattern"]]):
            assert tries[-1][1] >= MIN_LIDAR_SHARE[rec["pattern"]]
        # The LiDAR cast at placement agrees with the rendered object mask on the written LiDAR.
        assert rec["lidar_share_at_placement"] == pytest.approx(rec["lidar_pixel_share"], abs=0.08)


def test_weighted_l1_fit_matches_the_linear_program_on_random_problems() -> None:
    rng = np.random.default_rng(7)
    for _ in range(8):
        n = int(rng.integers(20, 300))
        lid = rng.uniform(2.0, 60.0, n)
        x = (lid - rng.uniform(-1, 1)) / rng.uniform(0.7, 1.4) * np.exp(rng.normal(0, 0.2, n))
        x[rng.random(n) < 0.3] *= rng.uniform(0.3, 3.0)
        a, b = fit_weighted_l1(x, lid)
        a_ref, b_ref = roe_reference(x, lid)
        obj = np.sum(np.abs(a * x + b - lid) / lid)
        obj_ref = np.sum(np.abs(a_ref * x + b_ref - lid) / lid)
        assert obj == pytest.approx(obj_ref, rel=1e-7, abs=1e-9)


def test_identity_optimality_check_agrees_with_the_linear_program() -> None:
    rng = np.random.default_rng(11)
    verdicts = []
    for _ in range(40):
        n = 200
        lid = rng.uniform(3.0, 40.0, n)
        pred = lid.copy()
        k = int(rng.integers(20, 140))
        bad = rng.permutation(n)[:k]
        pred[bad] = lid[bad] * np.exp(rng.choice([-1, 1], k) * rng.uniform(0.3, 1.0, k))
        clean = np.ones(n, bool)
        clean[bad] = False
        ok = identity_is_optimal(pred, lid, clean, margin=0.0)
        a, b = roe_reference(pred, lid)
        obj_lp = np.sum(np.abs(a * pred + b - lid) / lid)
        obj_id = np.sum(np.abs(pred - lid) / lid)
        # The identity is optimal exactly when the LP cannot do better (720 directions resolve it).
        assert ok == (obj_lp >= obj_id - 1e-6 * obj_id), (ok, a, b, obj_lp, obj_id)
        verdicts.append(ok)
    # The random problems cover both answers.
    assert any(verdicts) and not all(verdicts)


# --- relocation rule for (b)-(d) ----------------------------------------------------------------


def test_lidar_depth_ratio_is_p90_over_p10_of_the_lidar_pixels() -> None:
    img = np.zeros((4, 5), np.float32)
    img.flat[[0, 2, 4, 6, 8, 10, 12, 14, 16, 18]] = np.arange(1, 11)
    # Linear-interpolated percentiles of 1..10: p10 = 1 + 0.9 = 1.9, p90 = 9 + 0.1 = 9.1 (zeros ignored).
    assert lidar_depth_ratio(img) == pytest.approx(9.1 / 1.9, rel=1e-12)
    assert lidar_depth_ratio(np.full((3, 3), 4.0, np.float32)) == pytest.approx(1.0)
    one = np.zeros((3, 3), np.float32)
    one[1, 1] = 7.0
    assert lidar_depth_ratio(one) == 1.0


def test_relocation_slots_try_the_same_keyframe_first_then_the_nearest_keyframes() -> None:
    slots = relocation_slots(0, 2, 1, "CAM_BACK", 4)
    assert len(slots) == len(set(slots)) == 4 * 6 - 1 and (2, 1, "CAM_BACK") not in slots
    assert all(sc_ == 2 for sc_, _, _ in slots)
    assert [f for _, f, _ in slots] == [1] * 5 + [0] * 6 + [2] * 6 + [3] * 6
    assert {c for _, f, c in slots[:5]} == set(CAMERA_CHANNELS) - {"CAM_BACK"}
    assert slots == relocation_slots(0, 2, 1, "CAM_BACK", 4)
    assert slots != relocation_slots(1, 2, 1, "CAM_BACK", 4)


def test_relocate_takes_the_first_free_expressible_slot_under_the_schedule_constraints() -> None:
    planned = (0, 0, "CAM_FRONT")
    taken = {planned: "c", (0, 0, "CAM_BACK"): "e", (0, 0, "CAM_FRONT_LEFT"): "b"}
    slots = [(0, 0, "CAM_FRONT_LEFT"), (0, 0, "CAM_BACK_RIGHT"), (0, 0, "CAM_FRONT_RIGHT"), (0, 1, "CAM_BACK")]
    ratio = {(0, 0, "CAM_FRONT"): 1.2, (0, 0, "CAM_FRONT_RIGHT"): 1.4, (0, 1, "CAM_BACK"): 3.0}
    judged = []

    def expressible(slot):
        judged.append(slot)
        return ratio[slot] >= MIN_DEPTH_RATIO, {"lidar_depth_ratio": ratio[slot]}

    slot, tries = relocate(planned, "c", taken, slots, expressible)
    # CAM_FRONT_LEFT is injected; CAM_BACK_RIGHT neighbours the (e) on CAM_BACK, a world pattern like (c).
    assert slot == (0, 1, "CAM_BACK")
    assert judged == [planned, (0, 0, "CAM_FRONT_RIGHT"), (0, 1, "CAM_BACK")]
    assert [(t["frame_index"], t["camera"], t["expressible"]) for t in tries] == [
        (0, "CAM_FRONT", False),
        (0, "CAM_FRONT_RIGHT", False),
        (1, "CAM_BACK", True),
    ]
    assert tries[-1]["lidar_depth_ratio"] == 3.0
    # (b) changes no world geometry, so the neighbour of the (e) is allowed for it.
    ratio[(0, 0, "CAM_BACK_RIGHT")] = 2.5
    judged.clear()
    assert relocate(planned, "b", {**taken, planned: "b"}, slots, expressible)[0] == (0, 0, "CAM_BACK_RIGHT")
    # Nothing qualifies within max_tries: None, and only max_tries slots were judged.
    ratio[(0, 0, "CAM_BACK_RIGHT")] = 1.0
    judged.clear()
    slot, tries = relocate(planned, "b", {**taken, planned: "b"}, slots[:3], expressible, max_tries=2)
    assert slot is None and len(tries) == len(judged) == 2
    # An expressible planned slot stays.
    ratio[planned] = 2.0
    stay = {"frame_index": 0, "camera": "CAM_FRONT", "expressible": True, "lidar_depth_ratio": 2.0}
    assert relocate(planned, "c", taken, slots, expressible) == (planned, [stay])


def _ratio_of(dk: _Devkit, rec: dict) -> float:
    by_file = {r["filename"]: r for r in dk.sd.values()}
    sd = by_file[rec["image_path"]]
    return lidar_depth_ratio(_visible(dk.root, sd, dk.lidar_depth(sd, dk.keyframes(sd["sample_token"])["LIDAR_TOP"])))


def test_every_injected_b_c_d_image_has_the_depth_range_to_express_its_failure(world: Path) -> None:
    dk = _Devkit(world)
    recs = [r for r in _injections(world).values() if r["pattern"] in ("b", "c", "d")]
    assert sorted(r["pattern"] for r in recs) == list("bcd")
    for rec in recs:
        assert rec["expressible"] is True and "moved_from" not in rec
        assert rec["lidar_depth_ratio"] >= MIN_DEPTH_RATIO and rec["model_error"]["balanced"] is True
        # Recorded at generation from labelgen's projection of the written keyframe sweep ((c): from the
        # placement cast, whose rays have no azimuth jitter); the devkit chain agrees.
        assert _ratio_of(dk, rec) == pytest.approx(rec["lidar_depth_ratio"], rel=1e-6 if rec["pattern"] != "c" else 0.1)


def test_an_injection_planned_on_too_flat_a_view_moves_to_a_camera_that_can_express_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    kw = dict(scenes=1, samples=2, seed=3, width=W, height=H, inject=True, inject_share=SHARE)
    planned = {(p.frame, p.channel): p.pattern for p in plan_injections(3, 1, 2, SHARE)}
    # A stricter rule than the default, so that some planned cameras of this small world fail it.
    monkeypatch.setattr(inj, "MIN_DEPTH_RATIO", 4.5)
    root = generate_world(tmp_path, **kw).root
    dk = _Devkit(root)
    recs = [r for r in _injections(root).values() if r["pattern"] in PATTERNS]
    assert sorted(r["pattern"] for r in recs) == list("abcde")  # same counts, one failure per image
    moved = [r for r in recs if "moved_from" in r]
    assert moved, "the stricter rule should move at least one injection in this world"
    for rec in recs:
        slot = (rec["frame_index"], rec["camera"])
        if rec["pattern"] in "ae":
            assert planned[slot] == rec["pattern"]  # world patterns other than (c) never move
            continue
        if "moved_from" in rec:
            src = (rec["moved_from"]["frame_index"], rec["moved_from"]["camera"])
            assert planned[src] == rec["pattern"] and src != slot and slot not in planned
            tries = rec["relocation_tries"]
            assert (tries[0]["frame_index"], tries[0]["camera"]) == src and not tries[0]["expressible"]
            assert tries[0]["lidar_depth_ratio"] < 4.5
            assert (tries[-1]["frame_index"], tries[-1]["camera"]) == slot and tries[-1]["expressible"]
        else:
            assert planned[slot] == rec["pattern"]
        if rec["expressible"]:
            assert rec["lidar_depth_ratio"] >= 4.5
            if rec["pattern"] != "c":
                assert _ratio_of(dk, rec) == pytest.approx(rec["lidar_depth_ratio"], rel=1e-6)
        else:  # nowhere qualified: it stays where planned, with every try recorded
            assert "moved_from" not in rec and len(rec["relocation_tries"]) >= 1
    # The moved injection's model error is built on its new camera (the sim model reads it there).
    z = np.load(root / "truth" / (Path(moved[0]["image_path"]).name[:-4] + ".npz"))
    assert "inject_depth" in z.files and z["inject_mask"].any()


# --- the ego body -------------------------------------------------------------------------------


def test_the_ego_body_is_seen_by_cam_back_only_with_its_true_depth_and_recorded(world: Path) -> None:
    dk = _Devkit(world)
    inj = _injections(world)
    wj = json.loads((world / "truth" / "world.json").read_text())["scenes"][0]
    assert list(wj["ego_body"]["cameras"]) == ["CAM_BACK"]
    body = EgoBody.from_json(wj["ego_body"])
    mask = cv2.imread(str(world / wj["ego_body"]["cameras"]["CAM_BACK"]["mask_path"]), cv2.IMREAD_GRAYSCALE) > 0
    assert 0.1 < mask.mean() < 0.2
    assert mask[-1].mean() > 0.9 and not mask[: H // 2].any()  # a band at the image bottom
    cams = [r for r in dk.sd.values() if r["fileformat"] == "jpg"]
    back = [r for r in cams if dk.channel(r) == "CAM_BACK"]
    assert len(back) == 2
    for sd in back:
        rec = inj[sd["filename"]]
        assert rec["ego_body"]["mask_path"] == wj["ego_body"]["cameras"]["CAM_BACK"]["mask_path"]
        assert rec["ego_body"]["image_share"] == pytest.approx(mask.mean())
        assert rec["pattern"] in PATTERNS or rec["pattern"] in ("ego_body", "collapse")
        # The body is the nearest surface there: its true depth is well under the 1 m min LiDAR depth.
        truth = dk.truth(sd)
        assert np.all((truth[mask] > 0.1) & (truth[mask] < 1.0))
        # Its mask is the known body model rendered through the written calibration.
        K, T_world_cam = dk.camera(sd)
        T_ego_cam = _pose(dk.cs[sd["calibrated_sensor_token"]])
        np.testing.assert_array_equal(body_mask(body, K, T_ego_cam, W, H), mask)
        # Recorded: the share of the image's projected LiDAR pixels that land on the body.
        lid = dk.lidar_depth(sd, dk.keyframes(sd["sample_token"])["LIDAR_TOP"]) > 0
        assert rec["ego_body"]["lidar_pixels_on_body"] == (lid & mask).sum() > 100
    for sd in cams:
        if dk.channel(sd) != "CAM_BACK":
            assert "ego_body" not in inj.get(sd["filename"], {})


def test_the_lidar_never_hits_the_ego_body_and_its_pixels_stay_the_same_across_frames(world: Path) -> None:
    dk = _Devkit(world)
    wj = json.loads((world / "truth" / "world.json").read_text())["scenes"][0]
    e = np.array(wj["ego_body"]["ellipsoids"])[0]
    for sd in [r for r in dk.sd.values() if r["fileformat"] == "pcd"]:
        pts = np.fromfile(world / sd["filename"], dtype="<f4").reshape(-1, 5)[:, :3]
        ego = transform_points(_pose(dk.cs[sd["calibrated_sensor_token"]]), pts)
        q = np.sum(((ego - e[:3]) / e[3:]) ** 2, axis=1)
        assert q.min() > 1.5  # no return on (or near) the body
    mask = cv2.imread(str(world / wj["ego_body"]["cameras"]["CAM_BACK"]["mask_path"]), cv2.IMREAD_GRAYSCALE) > 0
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    back = sorted((r for r in dk.sd.values() if r["fileformat"] == "jpg" and dk.channel(r) == "CAM_BACK"),
                  key=lambda r: r["timestamp"])  # fmt: skip
    a, b = (dk.rgb(r).astype(np.float64) for r in back)
    # Same pixels on the body (sensor noise and JPEG only), a different view everywhere else.
    assert np.abs(a - b)[inner].mean() < 2.0
    assert np.abs(a - b)[~mask].mean() > 10.0


def test_a_clean_world_has_no_ego_body(clean_world: Path) -> None:
    wj = json.loads((clean_world / "truth" / "world.json").read_text())
    assert wj["parameters"]["ego_body"] is False and wj["scenes"][0]["ego_body"] is None
    assert not list((clean_world / "truth").glob("egomask_*.png"))
    assert json.loads((clean_world / "truth" / "injections.json").read_text()) == []


# --- far-depth model outliers (collapse) ----------------------------------------------------------


def test_a_collapse_image_has_far_depth_outliers_on_a_few_percent_of_its_lidar(world: Path) -> None:
    dk = _Devkit(world)
    recs = [r for r in _injections(world).values() if r["pattern"] == "collapse"]
    assert len(recs) == 1  # round(0.05 * 12 images)
    rec = recs[0]
    err = rec["model_error"]
    assert COLLAPSE_LIDAR_SHARE[0] - 0.005 <= err["region_lidar_share"] <= COLLAPSE_LIDAR_SHARE[1] + 0.005
    assert err["collapsed"] is True and err["expected_fit"][0] < 0.05
    sd = next(r for r in dk.sd.values() if r["filename"] == rec["image_path"])
    z = np.load(world / "truth" / (Path(rec["image_path"]).name[:-4] + ".npz"))
    region = z["inject_mask"]
    lid = _visible(world, sd, dk.lidar_depth(sd, dk.keyframes(sd["sample_token"])["LIDAR_TOP"]))
    assert (region & (lid > 0)).sum() / (lid > 0).sum() == pytest.approx(err["region_lidar_share"])
    # The region is one patch of the scene (a connected blob), never sky.
    n_comp, _ = cv2.connectedComponents(region.astype(np.uint8))
    assert n_comp == 2 and np.all(z["depth"][region] > 0)
    out = SimModel(world).predict([DepthInput(dk.rgb(sd), dk.camera(sd)[0], sd["filename"])])[0]
    assert np.all(out.mask[region]) and np.median(out.depth[region]) > 200.0  # far, and kept valid
    s, _t = roe_reference(out.depth[lid > 0][::2], lid[lid > 0][::2])
    assert 0 < s < 0.05  # plain ROE collapses: the label becomes a near-flat plane


def test_collapse_goes_only_to_images_the_a_to_e_schedule_left_clean() -> None:
    assert sum(inj.collapse_counts(0, 9, 8, 0.05)) == round(0.05 * 432)
    assert inj.collapse_counts(0, 9, 8, 0.05) == inj.collapse_counts(0, 9, 8, 0.05)
    assert inj.collapse_counts(0, 2, 2, 0.0) == [0, 0]
    with pytest.raises(ValueError, match="collapse_share"):
        inj.collapse_counts(0, 1, 1, 1.5)
    taken = {(0, "CAM_FRONT"), (1, "CAM_BACK"), (0, "CAM_BACK_LEFT")}
    slots = inj.collapse_slots(4, 0, 2, 5, taken)
    assert len(slots) == len(set(slots)) == 5 and not set(slots) & taken
    assert slots == inj.collapse_slots(4, 0, 2, 5, taken) and slots != inj.collapse_slots(5, 0, 2, 5, taken)


def test_the_new_classes_leave_the_a_to_e_injections_and_other_cameras_unchanged(tmp_path: Path) -> None:
    kw = dict(scenes=1, samples=2, seed=5, width=96, height=54, inject=True, inject_share=0.5)
    new = generate_world(tmp_path / "new", collapse_share=0.25, **kw).root
    old = generate_world(tmp_path / "old", ego_body=False, collapse_share=0.0, **kw).root
    recs_new, recs_old = _injections(new), _injections(old)
    keep = ("pattern", "frame_index", "camera", "moved_from", "expressible")
    a_to_e = {p: {k: r.get(k) for k in keep} for p, r in recs_new.items() if r["pattern"] in PATTERNS}
    assert a_to_e == {p: {k: r.get(k) for k in keep} for p, r in recs_old.items()}
    assert sum(r["pattern"] == "collapse" for r in recs_new.values()) == 3
    # Off CAM_BACK (the body camera), images and LiDAR are byte-identical; the collapse images differ
    # only in their truth file (the model side).
    for p in sorted(new.rglob("*")):
        rel = p.relative_to(new)
        if p.is_file() and rel.parts[0] in ("samples", "sweeps") and "CAM_BACK__" not in rel.name:
            assert p.read_bytes() == (old / rel).read_bytes(), rel
