"""OpenScene adapter, restricted unpickler and binary PCD reader, on a generated fixture in the released layout."""

from __future__ import annotations

import builtins
import os
import pickle
import re
import struct
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import build_with_tiny_model
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).parent))

from openscene_fixture import DEFAULT_PCD_FIELDS, write_openscene_fixture, write_pcd  # noqa: E402

from labelgen.adapters import DatasetError, get_adapter, has_option, open_adapter  # noqa: E402
from labelgen.adapters.openscene import CAMERA_ORDER, OpenSceneAdapter, image_size  # noqa: E402
from labelgen.adapters.pcd import PcdError, read_pcd, read_pcd_header  # noqa: E402
from labelgen.adapters.safe_pickle import UnsafePickleError, safe_load, safe_loads  # noqa: E402
from labelgen.geometry import project_world_points  # noqa: E402


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
    return write_openscene_fixture(tmp_path_factory.mktemp("os") / "openscene-v1.1", logs=2, frames=4)


@pytest.fixture(scope="module")
def adapter(fx) -> OpenSceneAdapter:
    return get_adapter("openscene")(fx.root)


def all_frames(adapter):
    return [f for s in adapter.scenes() for f in adapter.frames(s.id)]


def rewrite_pickle(path: Path, infos: list[dict]) -> None:
    path.write_bytes(pickle.dumps(infos, protocol=pickle.HIGHEST_PROTOCOL))


# ------------------------------------------------------------------------------------------------
# Geometry


def test_lidar_points_come_back_in_world_frame_from_ego_frame_pcd(fx, adapter):
    frames = all_frames(adapter)
    assert len(frames) == 8
    for frame in frames:
        P = frame.load_points()
        assert P.dtype == np.float64 and P.shape == fx.lidar_world[frame.meta["token"]].shape
        # Independent reference: scipy's quaternion (scalar-last) applied to the ego-frame file values.
        info = next(f for f in fx.frames() if f["token"] == frame.meta["token"])
        w, x, y, z = info["ego2global_rotation"]
        cols = fx.lidar_columns[frame.meta["token"]]
        ego = np.column_stack([cols[a] for a in "xyz"]).astype(np.float32).astype(np.float64)
        ref = Rotation.from_quat([x, y, z, w]).apply(ego) + info["ego2global_translation"]
        np.testing.assert_allclose(P, ref, rtol=0, atol=1e-6)
        # The known world markers (first rows of every cloud) survive the float32 ego-frame round trip.
        np.testing.assert_allclose(P[: len(fx.markers)], fx.markers, rtol=0, atol=1e-4)


def test_projection_with_distortion_matches_hand_computed_value(fx, adapter):
    frame = next(iter(adapter.frames(adapter.scenes()[0].id)))
    info = next(f for f in fx.frames() if f["token"] == frame.meta["token"])
    cam = next(c for c in frame.cameras if c.name == "CAM_F0")
    rec = info["cams"]["CAM_F0"]
    # A point at camera coordinates (6.0, -3.0, 10.0), placed in the world by hand with the raw
    # pickle values: p_ego = R_cam->ego p_cam + t (sensor2lidar_* are camera -> ego), then ego2global.
    p_cam = np.array([6.0, -3.0, 10.0])
    p_ego = rec["sensor2lidar_rotation"] @ p_cam + rec["sensor2lidar_translation"]
    w, x, y, z = info["ego2global_rotation"]
    p_world = Rotation.from_quat([x, y, z, w]).apply(p_ego) + info["ego2global_translation"]
    # OpenCV's distortion equations, written out.
    k1, k2, p1, p2, k3 = rec["distortion"]
    xn, yn = 0.6, -0.3
    r2 = xn * xn + yn * yn
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    K = rec["cam_intrinsic"]
    u_ref, v_ref = K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]
    u, v, depth, idx = project_world_points(
        p_world[None], cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion
    )
    assert idx.tolist() == [0]
    assert u[0] == pytest.approx(u_ref, abs=1e-6) and v[0] == pytest.approx(v_ref, abs=1e-6)
    assert depth[0] == pytest.approx(10.0, abs=1e-9)
    # The distortion is significant here (otherwise the test would not check its order).
    assert abs(u_ref - (K[0, 0] * xn + K[0, 2])) > 1.0
    # And cv2.projectPoints agrees.
    uv, _ = cv2.projectPoints(np.array([[6.0, -3.0, 10.0]]), np.zeros(3), np.zeros(3), K, rec["distortion"])
    np.testing.assert_allclose(uv.reshape(2), [u_ref, v_ref], atol=1e-9)


def blob_centroid(gray: np.ndarray, u: float, v: float, r: int = 3) -> tuple[float, float, float]:
    """Intensity-weighted centroid (labelgen pixel-centre convention) of the dot near (u, v)."""
    i0, j0 = int(np.floor(u)), int(np.floor(v))
    patch = gray[j0 - r : j0 + r + 1, i0 - r : i0 + r + 1].astype(np.float64)
    w = np.clip(patch - 60.0, 0, None)  # background is ~40-70 grey levels
    jj, ii = np.mgrid[j0 - r : j0 + r + 1, i0 - r : i0 + r + 1]
    s = w.sum()
    return float((w * (ii + 0.5)).sum() / s), float((w * (jj + 0.5)).sum() / s), float(patch.max())


def test_markers_drawn_by_opencv_appear_where_labelgen_projects_them(fx, adapter):
    checked = 0
    for frame in all_frames(adapter):
        for cam in frame.cameras:
            gray = cv2.cvtColor(
                cv2.imdecode(np.frombuffer(cam.read_bytes(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY
            )
            assert gray.shape == (cam.height, cam.width) == (fx.height, fx.width)
            u, v, _, _ = project_world_points(fx.markers, cam.K, cam.T_world_cam, cam.width, cam.height, cam.distortion)
            inner = (u > 6) & (u < cam.width - 6) & (v > 6) & (v < cam.height - 6)
            assert inner.sum() >= 10, (cam.name, inner.sum())
            for uu, vv in zip(u[inner], v[inner]):
                cu, cv_, peak = blob_centroid(gray, uu, vv)
                assert peak > 200
                assert abs(cu - uu) < 0.3 and abs(cv_ - vv) < 0.3, (cam.name, uu, vv, cu, cv_)
                checked += 1
            # Negative control: treating sensor2lidar as ego -> camera (inverting it) misses the dots.
            wrong = cam.T_world_ego @ np.linalg.inv(cam.T_ego_cam)
            uw, vw, _, _ = project_world_points(fx.markers, cam.K, wrong, cam.width, cam.height, cam.distortion)
            hits = sum(gray[int(b), int(a)] > 200 for a, b in zip(uw, vw))
            assert hits <= 0.2 * max(1, len(uw))
    assert checked > 500


def test_cameras_carry_intrinsics_distortion_and_static_pose(fx, adapter):
    for frame in all_frames(adapter):
        info = next(f for f in fx.frames() if f["token"] == frame.meta["token"])
        assert [c.name for c in frame.cameras] == list(CAMERA_ORDER)
        for cam in frame.cameras:
            rec = info["cams"][cam.name]
            np.testing.assert_array_equal(cam.K, rec["cam_intrinsic"])
            np.testing.assert_array_equal(cam.distortion, rec["distortion"])
            np.testing.assert_array_equal(cam.T_ego_cam[:3, :3], rec["sensor2lidar_rotation"])
            np.testing.assert_array_equal(cam.T_ego_cam[:3, 3], rec["sensor2lidar_translation"])
            np.testing.assert_allclose(cam.T_world_ego, info["ego2global"], atol=1e-9)
            assert cam.timestamp_us == frame.timestamp_us == info["timestamp"]
            assert cam.image_path == f"sensor_blobs/{fx.split}/{rec['data_path']}"
            assert (fx.root / cam.image_path).is_file()


def test_image_size_read_from_jpeg_and_png_headers(tmp_path):
    img = np.zeros((37, 53, 3), np.uint8)
    cases = {
        "base.jpg": cv2.imencode(".jpg", img)[1],
        "prog.jpg": cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1],
        "a.png": cv2.imencode(".png", img)[1],
    }
    for name, buf in cases.items():
        (tmp_path / name).write_bytes(buf.tobytes())
        assert image_size(tmp_path / name) == (53, 37), name
    # An EXIF-like APP1 segment before the frame header is skipped.
    jpg = cases["base.jpg"].tobytes()
    app1 = b"\xff\xe1" + struct.pack(">H", 2 + 3000) + b"\x00" * 3000
    (tmp_path / "exif.jpg").write_bytes(jpg[:2] + app1 + jpg[2:])
    assert image_size(tmp_path / "exif.jpg") == (53, 37)
    (tmp_path / "junk.jpg").write_bytes(b"not an image")
    assert image_size(tmp_path / "junk.jpg") is None
    assert image_size(tmp_path / "missing.jpg") is None


# ------------------------------------------------------------------------------------------------
# Scenes, splits, layout


def test_scenes_are_grouped_by_scene_token_and_named_by_scene_name(fx, adapter):
    scenes = adapter.scenes()
    expected = {}
    for f in fx.frames():
        expected.setdefault(f["scene_name"], []).append(f["token"])
    assert (
        [s.id for s in scenes]
        == list(expected)
        == ["log-0000-scene-0000", "log-0000-scene-0001", "log-0001-scene-0000", "log-0001-scene-0001"]
    )
    for s in scenes:
        assert (s.dataset, s.split, s.num_frames, s.num_images) == ("openscene", "mini", 2, 16)
        frames = list(adapter.frames(s.id))
        assert [f.meta["token"] for f in frames] == expected[s.id]
        assert [f.index for f in frames] == [0, 1]
        assert all(f.scene == s.id for f in frames)
        assert np.all(np.diff([f.timestamp_us for f in frames]) == 500_000)  # 2 Hz, every pickle frame


def test_scene_spanning_two_logs_is_merged_and_time_ordered(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", logs=2, frames=2, scenes_per_log=1, ground_points=10)
    a, b = (fx.root / "meta_datas" / "mini" / f"{log}.pkl" for log in fx.logs)
    infos_b = fx.infos[fx.logs[1]]
    first = fx.infos[fx.logs[0]][0]
    for f in infos_b:  # log 1 continues log 0's scene and comes earlier in time
        f["scene_token"], f["scene_name"] = first["scene_token"], first["scene_name"]
        f["timestamp"] -= 10**9
    rewrite_pickle(b, infos_b)
    ad = OpenSceneAdapter(fx.root)
    (scene,) = ad.scenes()
    assert scene.num_frames == 4
    tokens = [f.meta["token"] for f in ad.frames(scene.id)]
    assert tokens == [f["token"] for f in infos_b] + [f["token"] for f in fx.infos[fx.logs[0]]]
    assert a.exists()


def test_frames_without_scene_token_split_where_frame_idx_restarts(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=5, scenes_per_log=2, ground_points=10)
    (log,) = fx.logs
    infos = fx.infos[log]
    assert [f["frame_idx"] for f in infos] == [0, 1, 2, 0, 1]
    for f in infos:
        del f["scene_token"]
        f["scene_name"] = None
    rewrite_pickle(fx.root / "meta_datas" / "mini" / f"{log}.pkl", infos)
    scenes = OpenSceneAdapter(fx.root).scenes()
    assert [s.num_frames for s in scenes] == [3, 2]
    assert [s.id for s in scenes] == [f"{log}#1", f"{log}#2"]


def test_duplicate_scene_names_fall_back_to_tokens(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=4, ground_points=10)
    (log,) = fx.logs
    infos = fx.infos[log]
    for f in infos:
        f["scene_name"] = "same"
    rewrite_pickle(fx.root / "meta_datas" / "mini" / f"{log}.pkl", infos)
    ids = [s.id for s in OpenSceneAdapter(fx.root).scenes()]
    assert ids == list(dict.fromkeys(f["scene_token"] for f in infos))


def test_listing_scenes_reads_no_sensor_data(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, ground_points=10)
    for p in [*(fx.root / "sensor_blobs").rglob("*.jpg"), *(fx.root / "sensor_blobs").rglob("*.pcd")]:
        p.unlink()  # every JPEG and PCD gone; the pickles alone must list the scenes
    ad = OpenSceneAdapter(fx.root)
    assert [s.num_frames for s in ad.scenes()] == [1, 1]
    frame = next(iter(ad.frames(ad.scenes()[0].id)))
    with pytest.raises(DatasetError, match=r"CAM_F0/[0-9a-f]{16}\.jpg.*download the sensor_blobs"):
        frame.cameras[0].read_bytes()
    with pytest.raises(DatasetError, match=r"MergedPointCloud/[0-9a-f]{16}\.pcd: LiDAR file not found"):
        frame.load_points()


def test_split_defaults_to_the_only_one_and_errors_list_the_choices(tmp_path):
    root = tmp_path / "os"
    write_openscene_fixture(root, split="mini", frames=2, ground_points=10)
    assert OpenSceneAdapter(root).split == "mini"
    write_openscene_fixture(root, split="test", frames=2, ground_points=10, seed=1)
    with pytest.raises(DatasetError, match=r"several splits present \(mini, test\)"):
        OpenSceneAdapter(root)
    assert OpenSceneAdapter(root, split="test").split == "test"
    with pytest.raises(DatasetError, match=r"split 'trainval' has no log pickles; present: mini, test"):
        OpenSceneAdapter(root, split="trainval")
    with pytest.raises(DatasetError, match="is --root the openscene-v1.1 folder"):
        OpenSceneAdapter(tmp_path)


def test_navsim_layout_navsim_logs_is_accepted(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", layout="navsim", frames=2, ground_points=10)
    ad = OpenSceneAdapter(fx.root)
    assert ad.meta_dir == fx.root / "navsim_logs" / "mini"
    frames = all_frames(ad)
    assert len(frames) == 2 and frames[0].load_points().shape[0] == len(fx.markers) + 10


def test_camera_subset_option_accepts_cli_string(fx):
    ad = open_adapter("openscene", fx.root, options={"cameras": "CAM_B0,CAM_F0", "cache_logs": "1"})
    assert ad.effective_options() == {"cameras": ["CAM_B0", "CAM_F0"], "cache_logs": 1, "rate_hz": 2.0}
    assert ad.scenes()[0].num_images == 2 * 2
    assert [c.name for c in all_frames(ad)[0].cameras] == ["CAM_F0", "CAM_B0"]


def test_missing_lidar_path_raises_naming_the_frame_token(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, lidar_none=(1,), ground_points=10)
    frames = all_frames(OpenSceneAdapter(fx.root))
    assert frames[0].load_points().shape == (len(fx.markers) + 10, 3)
    token = fx.infos[fx.logs[0]][1]["token"]
    with pytest.raises(DatasetError, match=rf"\.pkl: frame {token} has lidar_path None"):
        frames[1].load_points()


def test_non_identity_lidar2ego_is_reported_and_not_applied(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, lidar2ego_translation=(0.0, 0.0, 1.9), ground_points=10)
    frame = all_frames(OpenSceneAdapter(fx.root))[0]
    assert any("lidar2ego is not identity" in w for w in frame.warnings)
    np.testing.assert_allclose(frame.load_points()[: len(fx.markers)], fx.markers, atol=1e-4)


def test_metadata_paths_escaping_the_root_are_refused(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, ground_points=10)
    (log,) = fx.logs
    infos = fx.infos[log]
    infos[0]["cams"]["CAM_F0"]["data_path"] = "../../../../etc/passwd"
    infos[1]["lidar_path"] = "../../meta_datas/mini/" + log + ".pkl"
    rewrite_pickle(fx.root / "meta_datas" / "mini" / f"{log}.pkl", infos)
    ad = OpenSceneAdapter(fx.root)
    frame = next(iter(ad.frames(ad.scenes()[0].id)))  # that camera's row is the error, not the scene
    bad = frame.cameras[0]
    assert bad.name == "CAM_F0" and "escapes the dataset root" in bad.error
    assert bad.image_path == "../../../../etc/passwd"
    assert all(c.error is None for c in frame.cameras[1:])
    with pytest.raises(DatasetError):
        bad.read_bytes()  # never read
    with pytest.raises(DatasetError, match="escapes the dataset root"):
        next(iter(ad.frames(ad.scenes()[1].id))).load_points()


def test_malformed_camera_record_names_pickle_frame_and_field(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, ground_points=10)
    (log,) = fx.logs
    infos = fx.infos[log]
    infos[0]["cams"]["CAM_L1"]["cam_intrinsic"] = np.eye(2)
    rewrite_pickle(fx.root / "meta_datas" / "mini" / f"{log}.pkl", infos)
    ad = OpenSceneAdapter(fx.root)
    frame = next(iter(ad.frames(ad.scenes()[0].id)))
    errors = {c.name: c.error for c in frame.cameras}
    assert re.search(
        rf"{log}\.pkl: frame {infos[0]['token']} camera CAM_L1: 'cam_intrinsic' must be 3x3", errors["CAM_L1"]
    )
    assert [n for n, e in errors.items() if e] == ["CAM_L1"]


# ------------------------------------------------------------------------------------------------
# Restricted unpickler


class _System:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Eval:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (builtins.eval, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


@pytest.mark.parametrize(
    "payload, global_name", [(_System, os.system.__module__ + ".system"), (_Eval, "builtins.eval")]
)
def test_malicious_pickle_is_refused_and_never_runs(tmp_path, payload, global_name):
    marker = tmp_path / "marker"
    fx = write_openscene_fixture(tmp_path / "os", frames=2, ground_points=10)
    evil = fx.root / "meta_datas" / "mini" / "0000-evil.pkl"
    evil.write_bytes(pickle.dumps([{"token": "x", "payload": payload(marker)}], protocol=pickle.HIGHEST_PROTOCOL))
    ad = OpenSceneAdapter(fx.root)
    scenes = ad.scenes()  # the bad log is one failed pseudo-scene; the other logs' scenes are listed
    assert [s.id for s in scenes][-1] == "0000-evil" and len(scenes) == 3
    with pytest.raises(DatasetError, match=rf"{evil}: refusing to unpickle global {global_name}"):
        next(ad.frames("0000-evil"))
    assert len(list(ad.frames(scenes[0].id))) > 0
    with pytest.raises(DatasetError, match=global_name):
        safe_load(evil)
    for proto in range(0, pickle.HIGHEST_PROTOCOL + 1):
        with pytest.raises(UnsafePickleError):
            safe_loads(pickle.dumps(payload(marker), protocol=proto))
    assert not marker.exists()


def test_safe_load_reads_numpy_pickles_of_every_protocol_and_numpy1_names():
    obj = [
        {
            "a": np.arange(12.0).reshape(3, 4),
            "f": np.zeros((2, 3), order="F"),
            "s": np.float64(2.5),
            "i": np.int64(-3),
            "u": np.array([1, 2], np.uint8),
            "str": np.str_("x"),
            "dt": np.dtype("<u2"),
            "rec": np.array([(1, 2.0)], dtype=[("a", "<i4"), ("b", "<f8")]),
            "obj": np.array([1, None, "z"], object),
            "set": {1, 2},
            "bytes": b"\x00\xff",
            "none": None,
            "tuple": (1, "a"),
            "cx": 1 + 2j,
        }
    ]
    for proto in range(0, pickle.HIGHEST_PROTOCOL + 1):
        (got,) = safe_loads(pickle.dumps(obj, protocol=proto))
        for k, want in obj[0].items():
            assert type(got[k]) is type(want), (proto, k)
            if isinstance(want, np.ndarray):
                assert got[k].dtype == want.dtype and got[k].flags.f_contiguous == want.flags.f_contiguous
                np.testing.assert_array_equal(got[k], want)
            else:
                assert got[k] == want, (proto, k)
    # numpy 1.x writes numpy.core.*; under numpy 2 it must load without touching the deprecated shim.
    legacy = pickle.dumps(obj, protocol=2).replace(b"numpy._core.", b"numpy.core.")
    assert b"numpy.core.multiarray" in legacy
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (got,) = safe_loads(legacy)
    np.testing.assert_array_equal(got["a"], obj[0]["a"])


def test_safe_load_refuses_other_numpy_and_codec_globals():
    for module, name in [
        ("numpy", "load"),
        ("numpy.testing", "run_module_suite"),
        ("os", "system"),
        ("subprocess", "Popen"),
    ]:
        data = f"c{module}\n{name}\n)R.".encode()
        with pytest.raises(UnsafePickleError, match=rf"{module}\.{name}"):
            safe_loads(data, "evil.pkl")
    # _codecs.encode is allowed for protocol-2 bytes, but only for latin-1.
    with pytest.raises(DatasetError, match="only str -> latin1"):
        safe_loads(b"c_codecs\nencode\n(Vabc\nVrot13\ntR.", "x.pkl")


def test_pickle_cannot_tamper_with_the_allowed_globals():
    try:
        import numpy._core.numeric as numeric  # numpy 2
    except ImportError:  # numpy 1.x
        import numpy.core.numeric as numeric

    before = numeric._frombuffer.__defaults__
    # GLOBAL _frombuffer; BUILD with slot state {'__defaults__': (1,)} = setattr on the global.
    safe_loads(b"cnumpy._core.numeric\n_frombuffer\n(N}V__defaults__\n(I1\ntstb.")
    assert numeric._frombuffer.__defaults__ == before
    for target in (b"cnumpy\nndarray\n", b"cbuiltins\nset\n", b"cnumpy._core.multiarray\n_reconstruct\n"):
        with pytest.raises(DatasetError):
            safe_loads(target + b"(N}V__doc__\nVx\nstb.")


def test_corrupt_and_missing_pickles_are_clear_errors(tmp_path):
    good = pickle.dumps([{"a": np.zeros(100)}], protocol=5)
    (tmp_path / "t.pkl").write_bytes(good[: len(good) // 2])
    with pytest.raises(DatasetError, match=r"t\.pkl: not a readable pickle.*Re-download"):
        safe_load(tmp_path / "t.pkl")
    with pytest.raises(DatasetError, match=r"nope\.pkl: cannot read pickle"):
        safe_load(tmp_path / "nope.pkl")


# ------------------------------------------------------------------------------------------------
# Binary PCD reader


def _columns(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "x": rng.normal(0, 30, n),
        "y": rng.normal(0, 30, n),
        "z": rng.normal(0, 2, n),
        "intensity": rng.integers(0, 256, n),
        "ring": rng.integers(0, 65536, n),
        "lidar_info": rng.integers(-128, 128, n),
    }


def _struct_reference(path: Path, fields) -> dict[str, np.ndarray]:
    """Independent reference: per-record struct.unpack of the packed little-endian body."""
    blob = path.read_bytes()
    body = blob[blob.index(b"DATA binary\n") + len(b"DATA binary\n") :]
    code = {("F", 4): "f", ("F", 8): "d", ("U", 1): "B", ("U", 2): "H", ("I", 1): "b", ("U", 4): "I", ("I", 8): "q"}
    fmt = "<" + "".join(code[(t, s)] for _, t, s in fields)
    rows = [r for r in struct.iter_unpack(fmt, body[: struct.calcsize(fmt) * (len(body) // struct.calcsize(fmt))])]
    return {name: np.array([r[k] for r in rows]) for k, (name, _, _) in enumerate(fields)}


@pytest.mark.parametrize(
    "fields",
    [
        DEFAULT_PCD_FIELDS,
        (("x", "F", 8), ("y", "F", 4), ("z", "F", 8), ("ring", "U", 2), ("intensity", "U", 1), ("lidar_info", "I", 1)),
        (("lidar_info", "I", 1), ("x", "F", 4), ("y", "F", 4), ("z", "F", 4), ("intensity", "U", 4), ("ring", "I", 8)),
    ],
)
def test_mixed_field_types_are_read_exactly(tmp_path, fields):
    rng = np.random.default_rng(3)
    cols = _columns(257, rng)
    if dict((f[0], f[2]) for f in fields)["ring"] == 8:
        cols["ring"] = rng.integers(-(2**62), 2**62, 257)
    path = tmp_path / "a.pcd"
    write_pcd(path, cols, fields)
    got = read_pcd(path)
    ref = _struct_reference(path, fields)
    assert list(got) == [f[0] for f in fields]
    kinds = {"F": "f", "U": "u", "I": "i"}
    for name, t, s in fields:
        if name in "xyz":
            assert got[name].dtype == np.float32
            np.testing.assert_array_equal(got[name], ref[name].astype(np.float32))
        else:
            assert got[name].dtype == np.dtype(f"{kinds[t]}{s}")
            np.testing.assert_array_equal(got[name], ref[name])
    header = read_pcd_header(path)
    assert header.points == header.width == 257 and header.dtype.itemsize == sum(f[2] for f in fields)


def test_pcd_header_comments_lowercase_keys_padding_and_trailing_bytes(tmp_path):
    rec = np.zeros(3, dtype=np.dtype({"names": ["x", "y", "z", "_pad"], "formats": ["<f4", "<f4", "<f4", "<u2"]}))
    rec["x"], rec["y"], rec["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    head = (
        b"# hello\nversion .7\nfields x y z _\n\nsize 4 4 4 2\ntype F F F U\ncount 1 1 1 1\nwidth 3\nheight 1\n"
        b"# a comment\nviewpoint 0 0 0 1 0 0 0\npoints 3\ndata binary\r\n"
    )
    (tmp_path / "p.pcd").write_bytes(head + rec.tobytes() + b"\x00" * 11)  # trailing junk is ignored
    got = read_pcd(tmp_path / "p.pcd")
    assert list(got) == ["x", "y", "z"]
    np.testing.assert_array_equal(got["z"], [7, 8, 9])


def test_pcd_with_too_large_points_count_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "short.pcd"
    write_pcd(path, _columns(10, np.random.default_rng(0)), DEFAULT_PCD_FIELDS, points=11)
    with pytest.raises(PcdError, match=rf"{path}: body holds 160 bytes but POINTS 11 x 16-byte records need 176"):
        read_pcd(path)
    truncated = tmp_path / "trunc.pcd"
    truncated.write_bytes((tmp_path / "short.pcd").read_bytes()[:-7])
    with pytest.raises(PcdError, match=rf"{truncated}: .*truncated"):
        read_pcd(truncated)


@pytest.mark.parametrize("data", ["ascii", "binary_compressed"])
def test_pcd_other_than_data_binary_is_an_error_naming_the_file(tmp_path, data):
    path = tmp_path / f"{data}.pcd"
    write_pcd(path, _columns(4, np.random.default_rng(0)), DEFAULT_PCD_FIELDS, data=data)
    with pytest.raises(PcdError, match=rf"{path}: PCD 'DATA {data}' is not supported"):
        read_pcd(path)


def test_pcd_with_count_2_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "count.pcd"
    write_pcd(path, _columns(4, np.random.default_rng(0)), DEFAULT_PCD_FIELDS, count=[1, 1, 1, 2, 1, 1])
    with pytest.raises(PcdError, match=rf"{path}: field 'intensity' has COUNT 2"):
        read_pcd(path)


@pytest.mark.parametrize(
    "header, message",
    [
        (b"VERSION 0.7\nFIELDS x y\nSIZE 4\nTYPE F F\nPOINTS 1\nDATA binary\n", "SIZE has 1 values for 2 FIELDS"),
        (b"FIELDS x\nSIZE 3\nTYPE F\nPOINTS 1\nDATA binary\n", "TYPE F with SIZE 3"),
        (b"FIELDS x\nSIZE 4\nTYPE Q\nPOINTS 1\nDATA binary\n", "TYPE 'Q'"),
        (
            b"FIELDS x\nSIZE 4\nTYPE F\nWIDTH 2\nHEIGHT 1\nPOINTS 1\nDATA binary\n",
            "WIDTH 2 x HEIGHT 1 = 2 but POINTS 1",
        ),
        (b"FIELDS x\nSIZE 4\nTYPE F\nPOINTS 1\n", "no 'DATA' line"),
        (b"FIELDS x\nTYPE F\nPOINTS 1\nDATA binary\n", "lacks the required SIZE"),
        (b"FIELDS x x\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA binary\n", "repeats a field name"),
    ],
)
def test_malformed_pcd_headers_are_errors_naming_the_file(tmp_path, header, message):
    path = tmp_path / "bad.pcd"
    path.write_bytes(header + b"\x00" * 64)
    with pytest.raises(PcdError, match=str(path)) as err:
        read_pcd(path)
    assert message in str(err.value)


def test_non_finite_points_are_dropped_by_the_adapter(tmp_path):
    fx = write_openscene_fixture(tmp_path / "os", frames=2, ground_points=10)
    info = fx.infos[fx.logs[0]][0]
    cols = dict(fx.lidar_columns[info["token"]])
    cols["x"] = np.asarray(cols["x"], dtype=np.float64).copy()
    cols["x"][5] = np.nan
    write_pcd(fx.root / "sensor_blobs" / "mini" / info["lidar_path"], cols, DEFAULT_PCD_FIELDS)
    P = all_frames(OpenSceneAdapter(fx.root))[0].load_points()
    assert P.shape == (len(fx.markers) + 10 - 1, 3) and np.isfinite(P).all()


# ------------------------------------------------------------------------------------------------
# End to end


def test_labelgen_build_on_the_fixture_writes_valid_shards(fx, tmp_path):
    _, shards = build_with_tiny_model(tmp_path, "openscene", fx.root, "--limit", "3")
    assert [Path(p).stem for p in shards] == sorted(s.id for s in OpenSceneAdapter(fx.root).scenes()[:3])
    for rows in shards.values():
        assert len(rows) == 2 * 8  # one row per frame x camera
        assert {(r["frame_index"], r["camera"]) for r in rows} == {(i, c) for i in range(2) for c in CAMERA_ORDER}
        for r in rows:
            assert r["error"] is None, r["error"]
            assert r["dataset"] == "openscene" and r["split"] == "mini"
            assert (r["width"], r["height"]) == (fx.width, fx.height)
            assert len(r["distortion"]) == 5 and r["lidar_depth"] is not None


def test_registry_lists_openscene_with_description_and_needs(fx):
    cls = get_adapter("openscene")
    assert cls is OpenSceneAdapter
    assert "OpenScene" in cls.description and "meta_datas/<split>" in cls.needs and "navsim_logs" in cls.needs
    # one merged cloud per 2 Hz frame: no sweeps option, so the build does not pass [lidar] sweeps
    assert not has_option(cls, "sweeps")
    with pytest.raises(DatasetError, match=r"openscene has no option 'sweeps'; known options: cameras .*cache_logs"):
        open_adapter("openscene", fx.root, options={"sweeps": 2})


def test_frame_pose_is_ego2global_of_the_log_entry(fx, adapter):
    for frame in all_frames(adapter):
        info = next(f for f in fx.frames() if f["token"] == frame.meta["token"])
        T = frame.T_world_ego
        assert T.shape == (4, 4) and T.dtype == np.float64 and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0) and T[3].tolist() == [0, 0, 0, 1]
        np.testing.assert_allclose(T, info["ego2global"], atol=1e-9)
        assert frame.warnings == []


@pytest.mark.parametrize(
    "options, expect",
    [
        ({"cache_logs": 0}, "openscene option cache_logs=0: expected a positive integer"),
        ({"cache_logs": "many"}, "openscene option cache_logs='many': expected a positive integer"),
        ({"cameras": []}, "openscene option cameras=[]: expected a list of names"),
        ({"cameras": {"CAM_F0": 1}}, "openscene option cameras={'CAM_F0': 1}: expected a list of names"),
    ],
)
def test_bad_option_value_is_a_one_line_dataset_error(fx, options, expect):
    with pytest.raises(DatasetError) as info:
        open_adapter("openscene", fx.root, options=options)
    assert str(info.value).startswith(expect) and "\n" not in str(info.value)


def test_data_identity_survives_moving_the_root_changes_with_a_pickle_and_caches_digests(tmp_path, monkeypatch):
    import labelgen.adapters as adapters_mod

    monkeypatch.setenv("LABELGEN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(adapters_mod.IdentityDigest, "cache_min_bytes", 0)  # the fixture's pickles are small
    fx = write_openscene_fixture(tmp_path / "a" / "os", logs=2, frames=2, ground_points=10)
    before = OpenSceneAdapter(fx.root).data_identity()
    assert before["dataset"] == "openscene" and before["files"] == 2  # one entry per log pickle
    hashed = []
    real_sha = adapters_mod.file_sha256
    monkeypatch.setattr(adapters_mod, "file_sha256", lambda p: hashed.append(p) or real_sha(p))
    assert OpenSceneAdapter(fx.root).data_identity() == before
    assert hashed == []  # digests came from the on-disk cache
    moved = tmp_path / "b" / "moved"
    moved.parent.mkdir()
    (tmp_path / "a" / "os").rename(moved)
    assert OpenSceneAdapter(moved).data_identity() == before  # re-hashed at the new place, same digest
    assert len(hashed) == 2
    pkl = sorted((moved / "meta_datas" / "mini").glob("*.pkl"))[1]
    infos = safe_load(pkl)
    infos[0]["timestamp"] += 1  # same size, other content
    rewrite_pickle(pkl, infos)
    assert OpenSceneAdapter(moved).data_identity()["sha256"] != before["sha256"]


def test_scene_index_is_cached_on_disk_and_rebuilt_when_a_pickle_changes(tmp_path, monkeypatch):
    import labelgen.adapters.openscene as osmod

    monkeypatch.setenv("LABELGEN_CACHE_DIR", str(tmp_path / "cache"))
    fx = write_openscene_fixture(tmp_path / "os", logs=2, frames=2, ground_points=10)
    first = OpenSceneAdapter(fx.root).scenes()
    assert len(list((tmp_path / "cache").glob("openscene-index-*.json"))) == 1

    loads = []
    real_load = osmod.safe_load
    monkeypatch.setattr(osmod, "safe_load", lambda p: loads.append(p) or real_load(p))
    again = OpenSceneAdapter(fx.root)
    assert again.scenes() == first
    assert loads == []  # listing came from the cache, no pickle was read
    frames = list(again.frames(first[0].id))
    assert len(frames) == first[0].num_frames and len(loads) == 1  # only the scene's own log

    pkl = sorted((fx.root / "meta_datas" / "mini").glob("*.pkl"))[0]
    infos = real_load(pkl)[:1]  # the log loses frames: the cached index must not be used
    rewrite_pickle(pkl, infos)
    changed = OpenSceneAdapter(fx.root).scenes()
    assert sum(s.num_frames for s in changed) == sum(s.num_frames for s in first) - 1


# A few bytes of pickle that ask an allowed callable for gigabytes (protocol 2 / 4 opcodes written out).
_HUGE_PICKLES = {
    "bytearray(2**31-1)": b"\x80\x02c__builtin__\nbytearray\nJ\xff\xff\xff\x7f\x85R.",
    "bytes(2**31)": b"\x80\x02cbuiltins\nbytes\n\x8a\x05\x00\x00\x00\x80\x00\x85R.",
    "numpy.ndarray((2**28,), f8)": b"\x80\x02cnumpy\nndarray\nJ\x00\x00\x00\x10\x85X\x02\x00\x00\x00f8\x86R.",
    "_reconstruct(ndarray, (2**31,), u1)": (
        b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n\x8a\x05\x00\x00\x00\x80\x00\x85C\x01B\x87R."
    ),
    "list(range(2**28))": b"\x80\x02cbuiltins\nlist\ncbuiltins\nrange\nJ\x00\x00\x00\x10\x85R\x85R.",
    "str(range(2**40))": b"\x80\x02cbuiltins\nstr\ncbuiltins\nrange\n\x8a\x06\x00\x00\x00\x00\x00\x01\x85R\x85R.",
}


@pytest.mark.parametrize("what", list(_HUGE_PICKLES))
def test_tiny_pickle_cannot_allocate_gigabytes(tmp_path, what):
    import resource

    from labelgen.adapters.safe_pickle import PickleTooLargeError

    path = tmp_path / "bomb.pkl"
    path.write_bytes(_HUGE_PICKLES[what])
    assert path.stat().st_size < 80
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(PickleTooLargeError, match=rf"{path}: refusing to unpickle: .* allowed for a \d+-byte pickle"):
        safe_load(path)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # KiB: nothing was allocated


def test_copying_one_object_over_and_over_is_bounded_by_the_pickle_size(tmp_path):
    from labelgen.adapters.safe_pickle import PickleTooLargeError, allocation_limit

    # memo[0] = 1 MiB of bytes (in the file); then bytearray(memo[0]) many times, 5 bytes of pickle each
    big = b"\x80\x04B" + (1 << 20).to_bytes(4, "little") + bytes(1 << 20) + b"\x94"
    copies = 100
    body = b"(" + b"\x8c\x08builtins\x8c\tbytearray\x93h\x00\x85R0" * copies + b"N."
    data = big + body
    assert copies * (1 << 20) > allocation_limit(len(data))
    with pytest.raises(PickleTooLargeError, match="bytearray"):
        safe_loads(data, "copies.pkl")
    few = big + b"(" + b"\x8c\x08builtins\x8c\tbytearray\x93h\x00\x85R0" * 3 + b"N."
    assert safe_loads(few, "few.pkl") is None  # within the budget: loads


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_large_legitimate_numpy_pickles_still_load(protocol):
    obj = [{"lidar": np.arange(3_000_000, dtype=np.float64), "names": {"CAM_F0", "CAM_B0"}, "t": np.int64(5)}]
    data = pickle.dumps(obj, protocol=protocol)
    assert len(data) > 20 << 20  # above the fixed part of the budget
    (got,) = safe_loads(data, "big.pkl")
    np.testing.assert_array_equal(got["lidar"], obj[0]["lidar"])
    assert got["names"] == {"CAM_F0", "CAM_B0"} and got["t"] == 5


def test_one_bad_log_fails_only_its_scenes_and_one_bad_image_path_only_its_row(tmp_path):
    import json

    from click.testing import CliRunner
    from tiny_models import make_onnx_depth_model

    from labelgen.cli import cli

    fx = write_openscene_fixture(tmp_path / "os", logs=3, frames=2, scenes_per_log=1, ground_points=50)
    meta = fx.root / "meta_datas" / "mini"
    broken = meta / f"{fx.logs[1]}.pkl"
    broken.write_bytes(broken.read_bytes()[:100])  # truncated download
    infos = fx.infos[fx.logs[2]]
    infos[1]["cams"]["CAM_R0"]["data_path"] = "../../../outside.jpg"
    rewrite_pickle(meta / f"{fx.logs[2]}.pkl", infos)
    model = make_onnx_depth_model(tmp_path / "tiny.onnx")
    out = tmp_path / "out"
    args = ["build", "--dataset", "openscene", "--root", str(fx.root), "--model", str(model), "--out", str(out)]
    result = CliRunner().invoke(cli, [*args, "--quiet"])
    assert result.exit_code == 1, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    (failed,) = manifest["failed_scenes"]
    assert failed["scene"] == fx.logs[1] and f"{broken}: not a readable pickle" in failed["error"]
    assert manifest["totals"]["scenes"] == 2 and manifest["totals"]["images"] == 2 * 2 * 8
    assert manifest["totals"]["errors"] == 1  # the one camera with the bad path, nothing else
    import pyarrow.parquet as pq

    rows = [r for p in sorted((out / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    (bad,) = [r for r in rows if r["error"]]
    assert (bad["camera"], bad["frame_index"], bad["image_path"]) == ("CAM_R0", 1, "../../../outside.jpg")
    assert "escapes the dataset root" in bad["error"]
