"""What readers serve is what the build wrote: tampering with a file or the manifest is caught.

One small synthetic build (2 scenes x 2 samples x 6 cameras, with injected failures) through the
CLI. Each test copies it and changes one thing:

* a same-size byte flip inside a column chunk (a geometry list ``K``, a scalar metric
  ``abs_rel``, the depth blob ``depth``; the string list ``reasons`` of a verdict table) or the
  footer: sizes still match, so the cheap checks pass; ``labelgen verify``, ``LabelSet(verify=True)``
  and ``Clips(verify=True)`` refuse it naming the file;
* an edit of ``manifest.json``: refused by the cheap default checks of ``LabelSet`` and ``Clips``
  where they can see it (the manifest against itself, ``OUT/records``, the files' sizes and
  footers), by ``verify=True`` and ``labelgen verify`` otherwise.

Resume-side tampering (a changed shard is rebuilt) is in tests/test_tamper_resume.py.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from buildkit import cli_build, flip_in_column, nuscenes_build_args, tiny_world
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.reader import IntegrityError, LabelSet, ManifestError, ReaderError, SchemaVersionError
from labelgen.torch import Clips


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return tiny_world(tmp_path_factory, "tamper", scenes=2, seed=2, samples=2, inject=True)


@pytest.fixture(scope="module")
def built(world, tmp_path_factory) -> Path:
    out = cli_build(world, tmp_path_factory.mktemp("built") / "labels")
    assert LabelSet(out, verify=True).scenes  # the untouched build passes every check
    return out


@pytest.fixture
def out(built, tmp_path) -> Path:
    dst = tmp_path / "labels"
    shutil.copytree(built, dst)
    return dst


OPENERS: dict[str, Callable[[Path, bool], object]] = {
    "LabelSet": lambda out, verify: LabelSet(out, verify=verify),
    "Clips": lambda out, verify: Clips(out, frames=1, views=1, verify=verify),
}


def _verify_cmd(out: Path):
    return CliRunner().invoke(cli, ["verify", str(out), "--quiet"])


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


def _write_manifest(out: Path, manifest: dict) -> None:
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))


# --- byte flips ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("folder", "column"),
    [("shards", "K"), ("shards", "abs_rel"), ("shards", "depth"), ("verdicts", "reasons"), ("shards", "footer")],
)
def test_a_same_size_byte_flip_is_caught_by_verify_and_refused_with_verify_true(out, folder, column):
    entry = _manifest(out)[folder][0]
    path = out / entry["path"]
    before = path.read_bytes()
    if column == "footer":  # inside the Parquet footer (the file metadata), before its length and magic
        data = bytearray(before)
        data[-20] ^= 0x5A
        path.write_bytes(bytes(data))
    else:
        flip_in_column(path, column)
    assert path.read_bytes() != before and path.stat().st_size == len(before)

    result = _verify_cmd(out)
    assert result.exit_code == 1
    assert f"PROBLEM {entry['path']}: sha256 mismatch" in result.output, result.output
    assert "Traceback" not in result.output

    for name, open_ in OPENERS.items():
        with pytest.raises(IntegrityError) as exc:
            open_(out, True)
        msg = str(exc.value)
        assert msg.startswith(f"{path}: sha256 differs from the manifest's"), (name, msg)
        assert "re-run `labelgen build`" in msg and "\n" not in msg
    if column != "footer":
        # Same size, intact footer: opening a LabelSet is stat calls and footers only, so it opens.
        LabelSet(out)


# --- manifest edits -------------------------------------------------------------------------------


def _bump(table: dict, key: str) -> None:
    table[key] = table.get(key, 0) + 1


def _drop_second_scene(m: dict) -> None:
    """Remove a scene from the manifest and fix every total, so that only OUT/records can tell."""
    shard, verdicts = m["shards"].pop(1), m["verdicts"].pop(1)
    m["totals"]["scenes"] -= 1
    m["totals"]["images"] -= shard["rows"]
    for key in ("accepted", "rejected", "errors"):
        m["totals"][key] -= verdicts[key]
    for key in ("patterns", "rules"):
        for name, n in verdicts[key].items():
            m[key][name] -= n


def _move_one_acceptance(m: dict) -> None:
    """One verdict entry says one image more is rejected, the totals agree: self-consistent."""
    v = next(v for v in m["verdicts"] if v["accepted"])
    v["accepted"] -= 1
    v["rejected"] += 1
    m["totals"]["accepted"] -= 1
    m["totals"]["rejected"] += 1


def _one_row_more(m: dict) -> None:
    """A shard and its verdict table claim a row more, every sum agrees: only the footer can tell."""
    m["shards"][0]["rows"] += 1
    m["verdicts"][0]["rows"] += 1
    m["verdicts"][0]["accepted"] += 1
    m["totals"]["images"] += 1
    m["totals"]["accepted"] += 1


def _double_first_threshold(m: dict) -> None:
    key = sorted(m["thresholds"])[0]
    m["thresholds"][key] = m["thresholds"][key] * 2 + 1


def _absolute_path(m: dict, out: Path) -> None:
    m["shards"][0]["path"] = str(out / m["shards"][0]["path"])


# name -> (edit, what the cheap default checks say (None: they pass), what verify=True says,
#          what `labelgen verify` prints)
EDITS: dict[str, tuple[Callable[..., None], str | None, str, str]] = {
    "totals.accepted": (
        lambda m: _bump(m["totals"], "accepted"),
        r"totals\.accepted is \d+ but the verdict entries sum to \d+",
        r"totals\.accepted",
        "manifest.json: totals.accepted is",
    ),
    "pattern count": (
        lambda m: _bump(m["patterns"], "a"),
        r"patterns differ from the sums over the verdict entries \(a: ",
        r"patterns differ",
        "manifest.json: patterns",
    ),
    "rule count": (
        lambda m: _bump(m["rules"], "low_overlap"),
        r"rules differ from the sums over the verdict entries \(low_overlap: ",
        r"rules differ",
        "manifest.json: rules",
    ),
    "thresholds": (
        _double_first_threshold,
        None,
        r"thresholds .* differ from those \S+ was judged with",
        "manifest.json: thresholds",
    ),
    "schema_version 1": (
        lambda m: m.update(schema_version=1),
        r"schema version 1.*`labelgen upgrade",
        r"schema version 1",
        "PROBLEM manifest.json: written with labelgen schema version 1",
    ),
    "schema_version 99": (
        lambda m: m.update(schema_version=99),
        r"schema version 99 is not one this labelgen .* upgrade labelgen",
        r"schema version 99",
        "PROBLEM manifest.json: schema version 99",
    ),
    "schema_version '2'": (
        lambda m: m.update(schema_version="2"),
        r"schema version '2' is not one",
        r"schema version '2'",
        "PROBLEM manifest.json: schema version '2'",
    ),
    "label_sha256": (
        lambda m: m.update(label_sha256="0" * 64),
        r"label_sha256 0{12}\.\.\. is the hash of none of its entries",
        r"label_sha256",
        "manifest.json: label_sha256",
    ),
    "verdict_sha256": (
        lambda m: m.update(verdict_sha256="0" * 64),
        r"verdict_sha256 0{12}\.\.\. is the hash of none of its entries",
        r"verdict_sha256",
        "stale verdicts",
    ),
    "entry dropped": (
        _drop_second_scene,
        r"1 scene record\(s\) in records/ are not in the manifest .*`labelgen manifest ",
        r"not in the manifest",
        "is built but not in the manifest",
    ),
    "duplicate scene": (
        lambda m: m["shards"].append(dict(m["shards"][0])),
        r"is listed in two shard entries",
        r"two shard entries",
        "named twice in the manifest",
    ),
    "../ path": (
        lambda m: m["shards"][0].update(path="shards/../../outside.parquet"),
        r"path 'shards/\.\./\.\./outside\.parquet' is not a file in OUT/shards \(refusing to read outside it\)",
        r"refusing to read outside",
        "refusing to read it",
    ),
    "absolute path": (
        _absolute_path,
        r"is absolute; entries name files inside OUT/shards \(refusing to read outside OUT\)",
        r"is absolute",
        "refusing to read it",
    ),
    "no shards list": (
        lambda m: m.pop("shards"),
        r"has no 'shards' list",
        r"has no 'shards' list",
        "PROBLEM manifest.json: has no 'shards' list",
    ),
    "shard sha256": (
        lambda m: m["shards"][0].update(sha256="0" * 64),
        None,
        r"sha256 differs from the manifest's",
        "sha256 mismatch",
    ),
    "verdict entry counts": (
        _move_one_acceptance,
        None,
        r"verdicts entry of scene .* has accepted \d+, its record \(records/\S+\) says \d+",
        "differs from its record's",
    ),
    "row counts": (
        _one_row_more,
        r"rows but the manifest records",
        r"rows but the manifest records",
        "rows, the manifest recorded",
    ),
}


@pytest.mark.parametrize("name", sorted(EDITS))
def test_a_manifest_edit_is_refused_by_the_cheapest_check_that_can_see_it(out, name):
    edit, cheap, verified, printed = EDITS[name]
    manifest = _manifest(out)
    edit(*((manifest, out) if edit is _absolute_path else (manifest,)))
    _write_manifest(out, manifest)
    for opener, open_ in OPENERS.items():
        if cheap is None:
            open_(out, False)  # consistent with itself, its records and the files' sizes and footers
        else:
            with pytest.raises(ReaderError, match=cheap) as exc:
                open_(out, False)
            assert "\n" not in str(exc.value), opener
        with pytest.raises(ReaderError, match=verified) as exc:
            open_(out, True)
        msg = str(exc.value)
        assert "\n" not in msg and (str(out) in msg), (opener, msg)
    result = _verify_cmd(out)
    assert result.exit_code == 1, result.output
    assert printed in result.output, result.output
    assert "Traceback" not in result.output


def test_refusals_are_labelgen_errors_of_the_documented_classes(out):
    from labelgen.errors import LabelgenError

    manifest = _manifest(out)
    _bump(manifest["totals"], "accepted")
    _write_manifest(out, manifest)
    with pytest.raises(ManifestError) as exc:
        LabelSet(out)
    assert isinstance(exc.value, LabelgenError) and str(exc.value).startswith(f"{out / 'manifest.json'}: ")
    assert f"`labelgen manifest {out}`" in str(exc.value)
    manifest["schema_version"] = 1
    _write_manifest(out, manifest)
    with pytest.raises(SchemaVersionError, match=re.escape(f"`labelgen upgrade {out}`")):
        Clips(out, frames=1, views=1)


def test_a_missing_records_folder_is_refused(out):
    shutil.rmtree(out / "records")
    for open_ in OPENERS.values():
        with pytest.raises(ManifestError, match=r"records: missing; a build folder of schema version 2"):
            open_(out, False)


# --- foreign files --------------------------------------------------------------------------------


def test_foreign_files_in_the_folders_are_findings_and_do_not_break_readers_or_builds(world, out):
    """The build plans from OUT/records and readers open what the manifest lists: neither lists
    OUT/shards, so foreign files there never crash them; `labelgen verify` names each."""
    pq.write_table(pa.table({"x": [1, 2, 3]}), out / "shards" / "foreign.parquet")
    pq.write_table(pa.table({"y": ["a"]}), out / "verdicts" / "foreign.parquet")
    (out / "shards" / "junk.parquet").write_bytes(b"PAR1 not a parquet file")
    foreign = {p: p.read_bytes() for p in (out / "shards").glob("*.parquet") if p.stem in ("foreign", "junk")}
    before = _manifest(out)

    result = _verify_cmd(out)
    assert result.exit_code == 1
    assert "PROBLEM shards/foreign.parquet: unknown shard" in result.output and "foreign Parquet file" in result.output
    assert "PROBLEM verdicts/foreign.parquet: unknown verdict table" in result.output
    assert "PROBLEM shards/junk.parquet: unknown shard" in result.output
    for open_ in OPENERS.values():
        open_(out, True)

    result = CliRunner().invoke(cli, nuscenes_build_args(world, out))
    assert result.exit_code == 0, result.output
    assert "0 built, 2 resumed" in result.output
    after = _manifest(out)
    assert after["shards"] == before["shards"] and after["verdicts"] == before["verdicts"]
    assert {p: p.read_bytes() for p in foreign} == foreign  # left as they were
    LabelSet(out, verify=True)
