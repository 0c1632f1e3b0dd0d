"""nuScenes official splits: the packaged scene lists and the adapter's ``split``.

The lists (``labelgen/adapters/nuscenes_splits.json``) are compared with the nuScenes devkit's
``nuscenes/utils/splits.py`` when the devkit is installed. The adapter is tested on a small
synthetic world whose scenes are renamed to official scene names (and end to end through
``labelgen build --split``), and on the real nuScenes sample where present (its one scene,
``scene-demo``, is in no official list).
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from labelgen.adapters import DatasetError, open_adapter
from labelgen.adapters.nuscenes import SPLITS, official_splits

REAL = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "nuscenes").resolve()
EXPECTED = {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}
# Official names given to the synthetic world's scenes: two of train and mini_train, one of val and
# mini_val, one of val and one of train outside the mini subset.
NAMES = ["scene-0061", "scene-0103", "scene-0655", "scene-0003", "scene-0001"]


# --------------------------------------------------------------------------------------------
# The packaged lists


def test_official_lists_have_the_published_sizes_and_name_their_source() -> None:
    data = official_splits()
    lists = data["splits"]
    assert {k: len(v) for k, v in lists.items()} == EXPECTED
    assert all(len(set(v)) == len(v) for v in lists.values())  # no scene twice in a list
    assert SPLITS == ("all", *EXPECTED)
    assert data["source"]["package"] == "nuscenes-devkit" and data["source"]["version"]
    assert data["source"]["file"] == "nuscenes/utils/splits.py" and len(data["source"]["sha256"]) == 64
    assert data["versions"] == {
        "train": "v1.0-trainval",
        "val": "v1.0-trainval",
        "test": "v1.0-test",
        "mini_train": "v1.0-mini",
        "mini_val": "v1.0-mini",
    }


def test_train_val_test_are_disjoint_and_mini_lies_inside_train_and_val() -> None:
    lists = {k: set(v) for k, v in official_splits()["splits"].items()}
    assert not lists["train"] & lists["val"] and not lists["train"] & lists["test"]
    assert not lists["val"] & lists["test"]
    assert len(lists["train"] | lists["val"] | lists["test"]) == 1000
    assert lists["mini_train"] | lists["mini_val"] <= lists["train"] | lists["val"]
    assert not lists["mini_train"] & lists["mini_val"]
    # The devkit's mini_train is not inside train: two of its scenes belong to val (docs/splits.md).
    assert lists["mini_train"] & lists["val"] == {"scene-0553", "scene-0796"}
    assert lists["mini_val"] <= lists["val"]
    assert all(name.startswith("scene-") and len(name) == 10 for s in lists.values() for name in s)


def test_official_lists_equal_the_devkits() -> None:
    splits = pytest.importorskip("nuscenes.utils.splits", reason="nuscenes-devkit is not installed")
    devkit = splits.create_splits_scenes()
    for name, scenes in official_splits()["splits"].items():
        assert scenes == list(devkit[name]), name


def test_the_adapter_never_imports_the_devkit() -> None:
    import subprocess
    import sys

    code = (
        "import sys; from labelgen.adapters.nuscenes import official_splits; official_splits(); "
        "print(any(m == 'nuscenes' or m.startswith('nuscenes.') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


# --------------------------------------------------------------------------------------------
# The adapter


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A 5-scene, 1-sample synthetic world (nuScenes layout) whose scenes carry :data:`NAMES`."""
    from labelgen.synthetic import generate_world

    root = generate_world(tmp_path_factory.mktemp("w"), scenes=5, samples=1, seed=5, width=96, height=64).root
    path = root / "v1.0-mini" / "scene.json"
    records = json.loads(path.read_text())
    for rec, name in zip(records, NAMES, strict=True):
        rec["name"] = name
    path.write_text(json.dumps(records))
    return Path(root)


@pytest.mark.parametrize(
    "split, kept",
    [
        ("mini_train", ["scene-0061", "scene-0655"]),
        ("mini_val", ["scene-0103"]),
        ("val", ["scene-0103", "scene-0003"]),
        ("train", ["scene-0061", "scene-0655", "scene-0001"]),
    ],
)
def test_a_named_split_keeps_only_its_scenes_and_says_how_many_it_skipped(world, split, kept) -> None:
    adapter = open_adapter("nuscenes", world, split=split)
    scenes = adapter.scenes()
    assert [s.id for s in scenes] == kept  # scene.json order
    assert {s.split for s in scenes} == {split}
    assert adapter.notes() == [
        f"skipped {len(NAMES) - len(kept)} scene(s) of v1.0-mini not in split {split} (the official nuScenes scene list)"
    ]
    left_out = next(n for n in NAMES if n not in kept)
    with pytest.raises(DatasetError, match=rf"scene '{left_out}' is not in nuScenes split '{split}'"):
        next(adapter.frames(left_out))
    assert next(adapter.frames(kept[0])).scene == kept[0]


@pytest.mark.parametrize("split", [None, "all", "ALL"])
def test_all_keeps_every_scene_under_the_table_folder_name(world, split) -> None:
    adapter = open_adapter("nuscenes", world, split=split)
    assert [s.id for s in adapter.scenes()] == NAMES
    assert {s.split for s in adapter.scenes()} == {"v1.0-mini"}
    assert adapter.notes() == []


def test_split_names_are_case_insensitive(world) -> None:
    assert [s.split for s in open_adapter("nuscenes", world, split="Mini_Val").scenes()] == ["mini_val"]


@pytest.mark.parametrize("bad", ["trainval", "v1.0-mini", "mini", "training"])
def test_an_unknown_split_is_an_error_listing_the_known_ones(world, bad) -> None:
    with pytest.raises(DatasetError) as info:
        open_adapter("nuscenes", world, split=bad)
    message = str(info.value)
    assert f"nuScenes split {bad!r} is not an official split" in message
    assert "known splits: all, train, val, test, mini_train, mini_val" in message


def test_a_split_listing_no_scene_of_the_root_says_so(world) -> None:
    with pytest.raises(DatasetError) as info:
        open_adapter("nuscenes", world, split="test").scenes()
    message = str(info.value)
    assert "nuScenes split 'test' (the official list of 150 scenes, in v1.0-test) lists no scene of" in message
    assert str(world / "v1.0-mini" / "scene.json") in message and "e.g. scene-0061" in message
    assert "split all (the default)" in message


def test_the_unrenamed_synthetic_world_is_in_no_split(tmp_path) -> None:
    from labelgen.synthetic import generate_world

    root = generate_world(tmp_path, scenes=1, samples=1, seed=0, width=64, height=48).root
    assert [s.id for s in open_adapter("nuscenes", root).scenes()] == ["synth-0000"]
    for split in SPLITS[1:]:
        with pytest.raises(DatasetError, match=rf"nuScenes split '{split}' .* lists no scene of .*synth-0000"):
            open_adapter("nuscenes", root, split=split).scenes()


def _real_root() -> Path:
    if not (REAL / "v1.0-mini" / "scene.json").is_file():
        pytest.skip(f"real nuScenes sample not found at {REAL} (expected v1.0-mini/)")
    return REAL


def test_real_sample_all_keeps_its_scene_and_official_splits_list_none_of_it() -> None:
    root = _real_root()
    names = [rec["name"] for rec in json.loads((root / "v1.0-mini" / "scene.json").read_text())]
    official = official_splits()["splits"]
    scenes = open_adapter("nuscenes", root).scenes()
    assert [s.id for s in scenes] == names and {s.split for s in scenes} == {"v1.0-mini"}
    for split in ("mini_train", "mini_val", "train"):
        adapter = open_adapter("nuscenes", root, split=split)
        kept = [n for n in names if n in official[split]]
        if kept:  # a sample holding official scenes: exactly those are kept
            assert [s.id for s in adapter.scenes()] == kept
        else:  # the shipped sample's one scene is "scene-demo", in no official list
            with pytest.raises(DatasetError, match=rf"nuScenes split '{split}' .* lists no scene of"):
                adapter.scenes()


# --------------------------------------------------------------------------------------------
# End to end: labelgen build --split


def _build(root: Path, out: Path, *extra: str):
    from labelgen.cli import cli

    args = ["build", "--dataset", "nuscenes", "--root", str(root), "--model", "sim", "--out", str(out), "--quiet"]
    return CliRunner().invoke(cli, [*args, *extra])


def test_build_with_a_split_writes_its_name_skips_the_rest_and_hashes_it(world, tmp_path) -> None:
    result = _build(world, tmp_path / "val", "--split", "val")
    assert result.exit_code == 0, result.output
    assert "skipped 3 scene(s) of v1.0-mini not in split val (the official nuScenes scene list)" in result.output
    table = pq.read_table(tmp_path / "val" / "shards")
    assert sorted(set(table.column("scene").to_pylist())) == ["scene-0003", "scene-0103"]
    assert set(table.column("split").to_pylist()) == {"val"}
    manifest = json.loads((tmp_path / "val" / "manifest.json").read_text())
    assert manifest["split"] == "val" and manifest["totals"]["scenes"] == 2

    result = _build(world, tmp_path / "all")
    assert result.exit_code == 0, result.output
    assert "not in split" not in result.output
    every = json.loads((tmp_path / "all" / "manifest.json").read_text())
    assert every["totals"]["scenes"] == 5 and every["split"] == "v1.0-mini"
    assert every["label_sha256"] != manifest["label_sha256"]  # the split is in the label hash
    assert every["selection"]["split"] is None and manifest["selection"]["split"] == "val"

    # Another split into the same folder is refused: a val folder must not end up holding other scenes.
    result = _build(world, tmp_path / "val", "--split", "mini_val")
    assert result.exit_code != 0
    assert "holds labels of split 'val' (scene scene-0003), not 'mini_val'; use another --out per split" in (
        result.output
    )
    assert set(pq.read_table(tmp_path / "val" / "shards").column("split").to_pylist()) == {"val"}
    # ... unless asked for, and then the scenes are relabelled under the new split.
    result = _build(world, tmp_path / "val", "--split", "mini_val", "--overwrite")
    assert result.exit_code == 0, result.output
    assert set(pq.read_table(tmp_path / "val" / "shards" / "scene-0103.parquet").column("split").to_pylist()) == {
        "mini_val"
    }


def test_split_all_by_name_is_the_default_and_split_names_ignore_case(world, tmp_path) -> None:
    assert _build(world, tmp_path / "default").exit_code == 0
    named = _build(world, tmp_path / "default", "--split", "ALL")
    assert named.exit_code == 0, named.output
    assert "0 built, 5 resumed" in named.output  # nothing relabelled
    a = json.loads((tmp_path / "default" / "manifest.json").read_text())
    assert a["selection"]["split"] is None and a["totals"]["scenes"] == 5
    assert _build(world, tmp_path / "val", "--split", "val").exit_code == 0
    upper = _build(world, tmp_path / "val", "--split", "VAL")
    assert upper.exit_code == 0 and "0 built, 2 resumed" in upper.output, upper.output
    assert json.loads((tmp_path / "val" / "manifest.json").read_text())["selection"]["split"] == "val"


def test_build_with_an_unknown_split_fails_with_the_known_ones(world, tmp_path) -> None:
    result = _build(world, tmp_path / "o", "--split", "bogus")
    assert result.exit_code != 0
    assert "nuScenes split 'bogus' is not an official split; known splits: all, train, val" in result.output


def test_labelgen_datasets_names_the_nuscenes_splits() -> None:
    from labelgen.cli import cli

    result = CliRunner().invoke(cli, ["datasets"])
    assert result.exit_code == 0, result.output
    nuscenes = result.output.split("\nkitti")[0]
    assert "--split all (default) or an official scene list: train, val, test, mini_train, mini_val" in nuscenes


def test_the_default_dataset_version_by_name_is_the_same_build(world, tmp_path) -> None:
    # The label hash holds the table folder the adapter reads, not the option as typed: writing out
    # the default (v1.0-mini) resumes a build that left it out, and the other way round.
    assert _build(world, tmp_path / "o").exit_code == 0
    named = _build(world, tmp_path / "o", "--dataset-version", "v1.0-mini")
    assert named.exit_code == 0 and "0 built, 5 resumed" in named.output, named.output
    again = _build(world, tmp_path / "o")
    assert again.exit_code == 0 and "0 built, 5 resumed" in again.output, again.output
    assert json.loads((tmp_path / "o" / "manifest.json").read_text())["selection"]["version"] == "v1.0-mini"


def test_a_missing_table_folder_names_the_option_to_pass(world, tmp_path) -> None:
    result = _build(world, tmp_path / "o", "--dataset-version", "v1.0-trainval")
    assert result.exit_code != 0
    assert "pass --dataset-version for another table folder, e.g. v1.0-mini" in result.output
