"""The dataset card OUT/README.md and the licence recorded in the manifest.

The card's front matter is parsed with PyYAML and with huggingface_hub's ``DatasetCard`` (the Hub's
own parser) where installed; ``datasets.load_dataset`` on a real build is in
``tests/test_readers_generic.py``.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.adapters import SYNTHETIC_LICENCE, Licence, dataset_names, get_adapter, licence_of
from labelgen.cli import cli
from labelgen.manifests import card as card_mod
from labelgen.manifests.card import CARD_NAME, hf_split, is_labelgen_card, render_card, write_card
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.schema import LABEL_COLUMNS, VERDICT_COLUMNS, Column
from labelgen.reader import LabelSet, manifest_problems

EXPECTED_LICENCES = {
    "nuscenes": ("cc-by-nc-sa-4.0", "CC BY-NC-SA 4.0"),
    "kitti": ("cc-by-nc-sa-3.0", "CC BY-NC-SA 3.0"),
    "ddad": ("cc-by-nc-sa-4.0", "CC BY-NC-SA 4.0"),
    "waymo": ("other", "Waymo Dataset License Agreement for Non-Commercial Use"),
    "openscene": ("other", "nuPlan Dataset License"),
}


@pytest.fixture(scope="module")
def build(injected_demo_build, tmp_path_factory) -> Path:
    """This module's own copy of the shared demo build."""
    return copy_build(injected_demo_build, tmp_path_factory.mktemp("card") / "labels")


def _front_matter(text: str) -> dict:
    yaml = pytest.importorskip("yaml")
    assert text.startswith("---\n")
    head, _, _ = text[4:].partition("\n---\n")
    return yaml.safe_load(head)


def _manifest(**over) -> dict:
    m = {
        "dataset": "nuscenes",
        "split": "v1.0-mini",
        "labelgen_version": "0.1.0",
        "label_sha256": "ab" * 32,
        "selection": {"version": "v1.0-mini"},
        "totals": {"scenes": 2, "images": 24, "accepted": 20, "rejected": 4, "errors": 0},
        "licence": get_adapter("nuscenes").licence.to_dict(),
        "shards": [],
    }
    m.update(over)
    return m


# --------------------------------------------------------------------------------------------
# Licences


def test_every_adapter_names_its_licence() -> None:
    assert sorted(dataset_names()) == sorted(EXPECTED_LICENCES)
    for name, (hf_id, title) in EXPECTED_LICENCES.items():
        lic = get_adapter(name).licence
        assert isinstance(lic, Licence) and (lic.hf_id, lic.name) == (hf_id, title), name
        assert lic.url.startswith("https://") and lic.data
        assert bool(lic.terms) == (hf_id == "other"), name  # the Hub's license_name for own terms


def _root_of(build: Path) -> str:
    """The dataset root a build read (its first shard's metadata)."""
    from labelgen.manifests.shards import read_shard_info

    manifest = json.loads((build / "manifest.json").read_text())
    return read_shard_info(build / manifest["shards"][0]["path"]).meta["root"]


def test_a_synthetic_world_carries_labelgens_licence(build) -> None:
    root = Path(_root_of(build))
    assert licence_of("nuscenes", root) == SYNTHETIC_LICENCE
    assert SYNTHETIC_LICENCE.hf_id == "apache-2.0"
    assert licence_of("nuscenes", root.parent / "no-such-root") == get_adapter("nuscenes").licence
    assert licence_of("nuscenes", None) == get_adapter("nuscenes").licence
    assert licence_of("no-such-dataset") is None


def test_the_manifest_records_the_licence_and_readers_accept_it(build) -> None:
    manifest = json.loads((build / "manifest.json").read_text())
    assert manifest["licence"] == SYNTHETIC_LICENCE.to_dict()
    from labelgen.manifests.shards import read_shard_info

    # The build records it in every shard's metadata too (what the labels were made from).
    assert read_shard_info(build / manifest["shards"][0]["path"]).meta["licence"] == SYNTHETIC_LICENCE.to_dict()
    assert manifest_problems(manifest) == []
    assert len(LabelSet(build, verify=True)) == manifest["totals"]["images"]


def test_shards_without_a_recorded_licence_get_the_adapters(build, tmp_path) -> None:
    """Shards written before the licence was recorded: the manifest derives it from the dataset
    and the recorded root (here a KITTI-named build whose root is gone)."""
    from labelgen.manifests import manifest as manifest_mod

    assert manifest_mod._licence("kitti", {"root": str(tmp_path / "gone")}) == get_adapter("kitti").licence.to_dict()
    assert manifest_mod._licence("nuscenes", {"root": _root_of(build)}) == SYNTHETIC_LICENCE.to_dict()
    recorded = {"name": "X", "hf_id": "other", "url": "https://x", "data": "x"}
    assert manifest_mod._licence("kitti", {"licence": recorded}) == recorded
    assert manifest_mod._licence(None, {}) is None


# --------------------------------------------------------------------------------------------
# Rendering


@pytest.mark.parametrize("dataset", sorted(EXPECTED_LICENCES))
def test_front_matter_has_configs_licence_and_tags(dataset) -> None:
    lic = get_adapter(dataset).licence
    text = render_card(
        _manifest(dataset=dataset, licence=lic.to_dict()), {"depth": "png16", "lidar_depth": "sparse-u16"}
    )
    meta = _front_matter(text)
    assert meta["configs"] == [
        {"config_name": "labels", "data_files": [{"split": "train", "path": "shards/*.parquet"}], "default": True},
        {"config_name": "verdicts", "data_files": [{"split": "train", "path": "verdicts/*.parquet"}]},
    ]
    assert meta["license"] == lic.hf_id
    if lic.hf_id == "other":
        assert meta["license_name"] == lic.terms and meta["license_link"] == lic.url
    else:
        assert "license_name" not in meta
    assert {"depth-estimation", "lidar", "labelgen"} <= set(meta["tags"]) and meta["task_categories"] == [
        "depth-estimation"
    ]
    assert f"[{lic.name}]({lic.url})" in text and lic.data in text
    if lic.hf_id.startswith("cc-by-nc-sa"):
        assert "non-commercial use only" in text and "same terms" in text


def test_the_hub_parses_the_card() -> None:
    hub = pytest.importorskip("huggingface_hub")
    lic = get_adapter("waymo").licence
    card = hub.DatasetCard(render_card(_manifest(dataset="waymo", split="validation", licence=lic.to_dict())))
    data = card.data.to_dict()
    assert data["license"] == "other" and data["license_name"] == "waymo-open-dataset-license"
    assert data["configs"][0]["config_name"] == "labels" and data["configs"][0]["default"] is True
    assert data["configs"][0]["data_files"] == [{"split": "validation", "path": "shards/*.parquet"}]


@pytest.mark.parametrize(
    "split, expected",
    [("val", "validation"), ("mini_val", "validation"), ("validation", "validation"), ("train", "train")]
    + [("mini_train", "train"), ("test", "test"), ("testing", "test"), ("v1.0-mini", "train"), (None, "train")],
)
def test_the_datasets_split_follows_the_builds_split(split, expected) -> None:
    assert hf_split(split) == expected
    meta = _front_matter(render_card(_manifest(split=split)))
    assert {f["split"] for c in meta["configs"] for f in c["data_files"]} == {expected}


def test_features_are_generated_from_the_schema(monkeypatch) -> None:
    text = render_card(_manifest())
    for c in LABEL_COLUMNS + VERDICT_COLUMNS:
        rows = [line for line in text.splitlines() if line.startswith(f"| `{c.name}` |")]
        assert rows and all(f"| {c.role} |" in r for r in rows), c.name
        if c.name not in ("split", "patterns"):  # those two say more (test below)
            assert any(c.doc.replace("|", "\\|") in r for r in rows), c.name
    assert "| `K` | list<float64>[9] | geometry | px |" in text
    assert "| `reasons` | list<string> | verdict |" in text
    import pyarrow as pa

    extra = Column("new_metric", pa.float64(), "metric", "1", "a metric added to the schema")
    monkeypatch.setattr(card_mod, "LABEL_COLUMNS", (*LABEL_COLUMNS, extra))
    assert "| `new_metric` | float64 | metric | 1 | a metric added to the schema |" in render_card(_manifest())


def _row_of(text: str, name: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith(f"| `{name}` |")]
    assert len(rows) == 1, name
    return rows[0]


def test_patterns_list_every_pattern_of_the_filter_and_split_names_the_table_folder(monkeypatch) -> None:
    from labelgen.filters import rules

    text = render_card(_manifest())
    row = _row_of(text, "patterns")
    assert "a..e" not in row
    for p, name in rules.PATTERN_NAMES.items():
        assert f"`{p}` {name}" in row, p
    assert "`alignment_collapse`" in row and "`far_depth_outliers`" in row  # collapse's rules
    # taken from the filter's definitions, not a list of its own
    monkeypatch.setitem(rules.PATTERN_NAMES, "f", "a new pattern")
    assert "`f` a new pattern" in _row_of(render_card(_manifest()), "patterns")
    split = _row_of(text, "split")
    assert "adapter's split" not in split and "table folder" in split and "`v1.0-mini`" in split
    assert "in this build `mini_val`" in _row_of(render_card(_manifest(split="mini_val")), "split")


def test_counts_are_singular_for_one() -> None:
    text = render_card(_manifest(totals={"scenes": 1, "images": 1, "accepted": 1, "rejected": 0, "errors": 0}))
    assert ": 1 scene, 1 image." in text and "1 scenes" not in text
    assert ": 2 scenes, 24 images." in render_card(_manifest())


def test_depth_encoding_names_each_columns_codec_and_the_join_key() -> None:
    text = render_card(_manifest(), {"depth": "log16", "lidar_depth": "sparse-u16"})
    assert "| `depth` (aligned dense depth) | `log16` |" in text
    assert "| `lidar_depth` (projected LiDAR) | `sparse-u16` |" in text
    assert "**`(scene, frame_index, camera)`**" in text
    assert "cv2.imdecode" in text and "Image.open" in text and "LabelSet" in text
    png = render_card(_manifest(), {"depth": "png16", "lidar_depth": "png16"})
    assert "| `depth` (aligned dense depth) | `png16` | PNG, 16-bit grey, of `round(depth_m * 256)`" in png
    assert "see the shard metadata" in render_card(_manifest(), None)


def test_rendering_is_deterministic_and_marked() -> None:
    one, two = render_card(_manifest()), render_card(_manifest())
    assert one == two and is_labelgen_card(one)
    assert one.rstrip("\n").splitlines()[-1].startswith("<!-- labelgen dataset card; sha256 ")
    edited = one.replace("## Licence", "## Licence\n\nMy note.")
    assert not is_labelgen_card(edited)
    assert not is_labelgen_card("# my own dataset\n")
    # The card depends on the labels only: other verdict counts give the same card.
    verdicts_changed = _manifest(totals={"scenes": 2, "images": 24, "accepted": 3, "rejected": 21, "errors": 0})
    assert render_card(verdicts_changed) == one


# --------------------------------------------------------------------------------------------
# Writing


def test_write_card_replaces_only_its_own_unchanged_card(tmp_path, caplog) -> None:
    path = tmp_path / CARD_NAME
    assert write_card(tmp_path, _manifest()) and is_labelgen_card(path.read_text())
    first = path.read_text()
    mtime = path.stat().st_mtime_ns
    assert write_card(tmp_path, _manifest()) and path.stat().st_mtime_ns == mtime  # unchanged: not rewritten
    assert write_card(tmp_path, _manifest(split="val"))  # labelgen's own card: replaced
    assert path.read_text() != first and "split: validation" in path.read_text()
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary left

    edited = path.read_text().replace("## Licence", "## Licence\n\nLocal notes.")
    path.write_text(edited)
    with caplog.at_level(logging.WARNING, logger="labelgen"):
        assert not write_card(tmp_path, _manifest())
    assert path.read_text() == edited
    assert f"{path} was not written by labelgen or was edited since; left as it is" in caplog.text

    path.write_text("# my dataset\n")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="labelgen"):
        assert not write_card(tmp_path, _manifest())
    assert path.read_text() == "# my dataset\n" and "left as it is" in caplog.text

    path.unlink()  # removed: written afresh
    assert write_card(tmp_path, _manifest()) and path.read_text() == first


def test_build_writes_the_card_with_the_manifest(build) -> None:
    text = (build / CARD_NAME).read_text()
    manifest = json.loads((build / "manifest.json").read_text())
    assert is_labelgen_card(text)
    assert text == render_card(manifest, {"depth": "png16", "lidar_depth": "sparse-u16"})
    meta = _front_matter(text)
    assert meta["license"] == "apache-2.0" and "synthetic" in meta["tags"]
    n_sc, n_im = manifest["totals"]["scenes"], manifest["totals"]["images"]
    assert f"{n_sc} scene{'s' * (n_sc != 1)}, {n_im} image{'s' * (n_im != 1)}" in text


def test_manifest_command_refilter_and_upgrade_keep_the_card_current(build, tmp_path) -> None:
    out = copy_build(build, tmp_path / "labels")
    card = out / CARD_NAME
    card.unlink()
    result = CliRunner().invoke(cli, ["manifest", str(out)])
    assert result.exit_code == 0, result.output
    assert is_labelgen_card(card.read_text())
    before, mtime = card.read_bytes(), card.stat().st_mtime_ns
    manifest_before = (out / "manifest.json").read_bytes()

    tight = tmp_path / "tight.toml"
    tight.write_text("[filter.nuscenes]\nabs_rel_max = 0.01\ndelta1_min = 0.99\n")
    result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--config", str(tight), "--quiet"])
    assert result.exit_code == 0, result.output
    assert (out / "manifest.json").read_bytes() != manifest_before  # new verdicts ...
    assert card.read_bytes() == before and card.stat().st_mtime_ns == mtime  # ... the same card, untouched

    result = CliRunner().invoke(cli, ["upgrade", str(out), "--depth-codec", "log16"])
    assert result.exit_code == 0, result.output
    assert "| `depth` (aligned dense depth) | `log16` |" in card.read_text()
    assert is_labelgen_card(card.read_text())


def test_a_users_readme_survives_a_rebuild_of_the_manifest(build, tmp_path, caplog) -> None:
    out = copy_build(build, tmp_path / "labels")
    (out / CARD_NAME).write_text("# Our labels\n\nInternal notes.\n")
    with caplog.at_level(logging.WARNING, logger="labelgen"):
        write_manifest(out, build_manifest(out))
    assert (out / CARD_NAME).read_text() == "# Our labels\n\nInternal notes.\n"
    assert "was not written by labelgen" in caplog.text
    shutil.rmtree(out)


def test_a_kitti_build_inherits_cc_by_nc_sa_3_0(tmp_path) -> None:
    """A real adapter's licence end to end: shard metadata, manifest and card of a KITTI build."""
    from conftest import build_with_tiny_model
    from kitti_fixture import write_kitti_fixture

    fx = write_kitti_fixture(tmp_path / "kitti", frames=5)
    out, _ = build_with_tiny_model(tmp_path, "kitti", fx.root)
    kitti = get_adapter("kitti").licence
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["licence"] == kitti.to_dict()
    text = (out / CARD_NAME).read_text()
    meta = _front_matter(text)
    assert meta["license"] == "cc-by-nc-sa-3.0" and "kitti" in meta["tags"] and "synthetic" not in meta["tags"]
    assert "[CC BY-NC-SA 3.0](https://www.cvlibs.net/datasets/kitti/raw_data.php)" in text
    assert "non-commercial use only" in text
