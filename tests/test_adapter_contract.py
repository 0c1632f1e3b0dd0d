"""The adapter contract shared by all five adapters: one registry, typed options, data identity.

Each adapter's own tests (``tests/test_<dataset>.py``) check its options and identity on its
fixture; this file checks what every adapter must have in common, on tiny generated datasets.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from ddad_fixture import write_ddad_fixture  # noqa: E402
from kitti_fixture import write_kitti_fixture  # noqa: E402
from openscene_fixture import write_openscene_fixture  # noqa: E402
from waymo_fixture import write_waymo_fixture  # noqa: E402

import labelgen.adapters as adapters  # noqa: E402
from labelgen.adapters import (  # noqa: E402
    Adapter,
    DatasetError,
    IdentityDigest,
    dataset_names,
    describe_options,
    get_adapter,
    has_option,
    make_options,
    open_adapter,
    option,
    register,
)
from labelgen.errors import LabelgenError  # noqa: E402

DATASETS = ("nuscenes", "kitti", "ddad", "waymo", "openscene")


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, Path]:
    """A tiny dataset root per adapter."""
    from test_nuscenes import _write_fixture as write_nuscenes_fixture

    base = tmp_path_factory.mktemp("contract")
    write_nuscenes_fixture(base / "nuscenes")
    return {
        "nuscenes": base / "nuscenes",
        "kitti": write_kitti_fixture(base / "kitti", frames=2).root,
        "ddad": write_ddad_fixture(base / "ddad", samples=1).root,
        "waymo": write_waymo_fixture(base / "waymo", frames=1).root,
        "openscene": write_openscene_fixture(base / "openscene", frames=1, ground_points=10).root,
    }


def test_one_registry_knows_every_dataset_and_imports_modules_lazily() -> None:
    assert dataset_names() == list(DATASETS)
    assert adapters.available() == list(DATASETS)
    for name in DATASETS:
        cls = get_adapter(name)
        assert issubclass(cls, Adapter) and cls.name == name and cls.description and cls.needs
    with pytest.raises(DatasetError, match=r"unknown dataset 'carla'; known: nuscenes, kitti, ddad, waymo, openscene"):
        get_adapter("carla")


def test_dataset_error_is_a_labelgen_error_and_still_a_runtime_error() -> None:
    assert issubclass(DatasetError, LabelgenError) and issubclass(DatasetError, RuntimeError)


@pytest.mark.parametrize("name", DATASETS)
def test_every_option_has_a_type_a_json_default_and_help(name: str) -> None:
    described = describe_options(name)
    assert described, f"{name} has no options"
    for opt, type_str, default, help_text in described:
        assert opt.isidentifier() and type_str and help_text
        json.dumps(default)
        assert has_option(name, opt)
    assert make_options(name, {}) == get_adapter(name).Options()  # defaults


@pytest.mark.parametrize("name", DATASETS)
def test_every_adapter_refuses_an_unknown_option_listing_the_known_ones(roots, name: str) -> None:
    with pytest.raises(DatasetError) as info:
        open_adapter(name, roots[name], options={"no_such_option": 1})
    message = str(info.value)
    assert message.startswith(f"{name} has no option 'no_such_option'; known options: ")
    for opt, type_str, default, _ in describe_options(name):
        assert f"{opt} ({type_str}, default {default!r})" in message
    assert "\n" not in message


@pytest.mark.parametrize(
    "name, key, value",
    [
        ("nuscenes", "sweeps", "abc"),
        ("kitti", "stride", 0),
        ("ddad", "stride", "two"),
        ("waymo", "rolling_shutter", "sometimes"),
        ("openscene", "cache_logs", -3),
    ],
)
def test_every_adapter_refuses_a_bad_value_in_one_line(roots, name: str, key: str, value) -> None:
    with pytest.raises(DatasetError) as info:
        open_adapter(name, roots[name], options={key: value})
    assert str(info.value).startswith(f"{name} option {key}={value!r}: expected ")
    assert "\n" not in str(info.value)


def test_only_nuscenes_aggregates_sweeps() -> None:
    assert [n for n in DATASETS if has_option(n, "sweeps")] == ["nuscenes"]


@pytest.mark.parametrize("name", DATASETS)
def test_effective_options_and_data_identity_are_json(roots, name: str) -> None:
    adapter = open_adapter(name, roots[name])
    effective = adapter.effective_options()
    assert set(effective) == {o[0] for o in describe_options(name)}
    assert json.loads(json.dumps(effective)) == effective
    identity = adapter.data_identity()
    assert set(identity) == {"dataset", "sha256", "files"} and identity["dataset"] == name
    assert len(identity["sha256"]) == 64 and identity["files"] > 0
    assert str(roots[name]) not in json.dumps(identity)  # nothing absolute in it
    frame = next(adapter.frames(adapter.scenes()[0].id))
    assert frame.T_world_ego is not None and frame.T_world_ego.shape == (4, 4)


def test_register_refuses_options_without_help_or_of_unsupported_types() -> None:
    class _Base(Adapter):
        def scenes(self):
            return []

        def frames(self, scene_id):
            return iter(())

        def _identity_files(self, digest):
            pass

    @dataclasses.dataclass(frozen=True)
    class NoHelp:
        n: int = 1

    @dataclasses.dataclass(frozen=True)
    class DictOption:
        d: dict = option(None, "a dict")

    @dataclasses.dataclass
    class NotFrozen:
        n: int = option(1, "n")

    for options_cls, message in [
        (NoHelp, "needs a default and help"),
        (DictOption, "not a supported"),
        (NotFrozen, "frozen"),
    ]:
        cls = type("_Bad", (_Base,), {"name": "_bad", "Options": options_cls})
        with pytest.raises(TypeError, match=message):
            register(cls)
    assert "_bad" not in dataset_names()


def test_identity_digest_is_order_independent_and_never_absolute(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text("{}")
    (tmp_path / "b.bin").write_bytes(b"1234")
    outside = tmp_path.parent / f"{tmp_path.name}-outside.txt"
    outside.write_text("x")
    one, two = IdentityDigest(tmp_path), IdentityDigest(tmp_path)
    one.add_content(tmp_path / "a.json")
    one.add_listing(tmp_path / "b.bin")
    two.add_listing(tmp_path / "b.bin")
    two.add_content(tmp_path / "a.json")
    assert one.hexdigest() == two.hexdigest() and one.files == 2
    one.add_content(tmp_path / "missing.json")  # recorded as missing, no exception
    assert one.hexdigest() != two.hexdigest()
    three = IdentityDigest(tmp_path)
    three.add_content(outside)
    assert all(str(tmp_path.parent) not in k for k in three._entries)


def test_identity_sha256_cache_is_invalidated_by_a_changed_file(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("LABELGEN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(IdentityDigest, "cache_min_bytes", 0)
    table = tmp_path / "root" / "table.json"
    table.parent.mkdir()
    table.write_text('{"a": 1}')

    def digest() -> str:
        d = IdentityDigest(tmp_path / "root")
        d.add_content(table)
        return d.hexdigest()

    first = digest()
    assert (tmp_path / "cache" / IdentityDigest.cache_name).is_file()
    assert digest() == first
    mtime = table.stat().st_mtime_ns
    table.write_text('{"a": 2}')  # same size, new content
    os.utime(table, ns=(mtime + 10**9, mtime + 10**9))  # and a new mtime even on coarse file systems
    assert digest() != first


_LIDAR_GLOBS = {
    "nuscenes": "samples/LIDAR_TOP/*.pcd.bin",
    "kitti": "*/*_sync/velodyne_points/data/*.bin",
    "ddad": "*/point_cloud/*/*.npz",
    "waymo": "lidar/*.parquet",
    "openscene": "sensor_blobs/*/*/MergedPointCloud/*.pcd",
}


@pytest.mark.parametrize("name", DATASETS)
def test_a_zero_byte_lidar_file_is_an_error_naming_it_not_an_empty_cloud(roots, tmp_path: Path, name: str) -> None:
    import shutil

    root = Path(shutil.copytree(roots[name], tmp_path / name))
    files = sorted(root.glob(_LIDAR_GLOBS[name]))
    assert files
    for path in files:
        path.write_bytes(b"")
    adapter = open_adapter(name, root)
    frame = next(adapter.frames(adapter.scenes()[0].id))
    with pytest.raises(DatasetError, match=r"empty \(0 bytes\)") as info:
        frame.load_points()
    assert any(str(p.resolve()) in str(info.value) or str(p) in str(info.value) for p in files)


@pytest.mark.parametrize("name", DATASETS)
def test_frames_carry_finite_geometry_and_no_error_on_the_fixtures(roots, name: str) -> None:
    import numpy as np

    adapter = open_adapter(name, roots[name])
    for scene in adapter.scenes():
        for frame in adapter.frames(scene.id):
            assert frame.error is None and np.all(np.isfinite(frame.T_world_ego))
            for cam in frame.cameras:
                assert cam.error is None, cam.error
                assert all(np.all(np.isfinite(a)) for a in (cam.K, cam.T_ego_cam, cam.T_world_ego))
