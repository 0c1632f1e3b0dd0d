"""`labelgen audit`: HTML report of a demo build, counts equal the manifest, renders in headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.audit import inspect as ins
from labelgen.audit.cli import audit as audit_cmd
from labelgen.audit.report import PATTERN_NAMES, find_thresholds, run_audit, sensitivity


@pytest.fixture(scope="module")
def build(injected_demo_build, tmp_path_factory) -> Path:
    """This module's own copy of the shared demo build (tests here may write into it)."""
    return copy_build(injected_demo_build, tmp_path_factory.mktemp("build") / "labels")


@pytest.fixture(scope="module")
def report(build) -> Path:
    result = CliRunner().invoke(audit_cmd, [str(build), "--quiet", "--examples", "2"])
    assert result.exit_code == 0, result.output
    assert "report:" in result.output
    return build / "audit" / "index.html"


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.srcs: list[str] = []
        self.rows: list[dict[str, str]] = []
        self.title = ""
        self._in_title = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.srcs.append(a["src"])
        if tag == "tr" and "data-count" in a:
            self.rows.append(a)
        self._in_title = tag == "title"

    def handle_data(self, data):
        if self._in_title:
            self.title += data

    def handle_endtag(self, tag):
        self._in_title = False


def _parse(path: Path) -> _Collect:
    p = _Collect()
    p.feed(path.read_text())
    return p


def test_report_counts_equal_the_manifest_and_name_every_pattern(build, report):
    manifest = json.loads((build / "manifest.json").read_text())
    parsed = _parse(report)
    text = report.read_text()
    totals = {r["data-total"]: int(r["data-count"]) for r in parsed.rows if "data-total" in r}
    assert totals == {k: manifest["totals"][k] for k in ("images", "accepted", "rejected", "errors")}
    patterns = {r["data-pattern"]: int(r["data-count"]) for r in parsed.rows if "data-pattern" in r}
    assert {p: n for p, n in patterns.items() if n} == manifest["patterns"]
    assert manifest["patterns"], "the injected demo world should produce rejections"
    rules = {r["data-rule"]: int(r["data-count"]) for r in parsed.rows if "data-rule" in r}
    assert {r: n for r, n in rules.items() if n} == manifest["rules"]
    for p in manifest["patterns"]:
        assert f"({p}) {PATTERN_NAMES[p]}" in text
        # each occurring pattern has example cards with the four panels
        section = text.split(f"id='examples-{p}'")[1].split("<h3")[0]
        assert section.count("<img") >= 4
        assert "rules fired:" in section
    assert "warn" not in re.sub(r"<style>.*?</style>", "", text, flags=re.S)  # no consistency warnings


def test_every_image_the_report_references_exists(report):
    srcs = _parse(report).srcs
    assert len(srcs) >= 7 + 7 + 3  # histograms, sensitivity plots, alignment plots (+ examples)
    for src in srcs:
        assert not src.startswith(("http:", "https:", "/")), src  # self-contained, relative
        assert (report.parent / src).is_file(), src


def test_report_shows_active_thresholds_from_the_manifest(build, report):
    manifest = json.loads((build / "manifest.json").read_text())
    thr = find_thresholds(manifest, manifest["dataset"])
    assert thr["abs_rel_max"] == pytest.approx(0.2915)  # nuScenes default recorded in the build
    assert f"abs_rel_max = {thr['abs_rel_max']:g}" in report.read_text()


def test_find_thresholds_reads_flat_and_per_dataset_tables():
    per_ds = {"config": {"filter": {"default": {"overlap_min": 90.0}, "kitti": {"overlap_min": 99.5}}}}
    assert find_thresholds(per_ds, "kitti") == {"overlap_min": 99.5}
    assert find_thresholds(per_ds, "waymo") == {"overlap_min": 90.0}
    assert find_thresholds({"thresholds": {"abs_rel_max": 0.3}, "config": None}, "x") == {"abs_rel_max": 0.3}
    assert find_thresholds({}, "nuscenes") == {}


def test_audit_decodes_depth_only_for_the_rows_with_pictures(build, tmp_path, monkeypatch):
    out = tmp_path / "labels"
    shutil.copytree(build, out)
    calls = []
    real = ins.decode_depth
    monkeypatch.setattr(ins, "decode_depth", lambda b: calls.append(1) or real(b))
    run_audit(out, examples=0, progress=False, pictures_rejected=0, pictures_accepted=0)
    assert calls == []  # histograms, sensitivity and tables come from the scalar columns
    run_audit(out, examples=1, progress=False, pictures_rejected=0, pictures_accepted=0)
    n_patterns = len(json.loads((out / "manifest.json").read_text())["patterns"])
    assert 0 < len(calls) <= 2 * n_patterns  # depth + lidar_depth of one example per pattern
    calls.clear()
    run_audit(out, examples=0, progress=False, pictures_rejected=2, pictures_accepted=1)
    assert len(calls) == 2 * 3  # the two most severe rejected rows and one accepted row
    assert len(list((out / "audit" / "img").glob("row*_depth.webp"))) == 3


def test_audit_of_an_old_build_without_metric_columns_still_works(build, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(build, out)
    for path in (out / "shards").glob("*.parquet"):
        pf = pq.ParquetFile(path)
        table = pf.read()
        table = table.drop_columns(["overlap", "abs_rel", "sharpness"])
        table = table.set_column(
            table.schema.get_field_index("delta1"), "delta1", pa.nulls(table.num_rows, pa.float64())
        )
        pq.write_table(table.replace_schema_metadata(pf.schema_arrow.metadata), path)
    from labelgen.manifests.manifest import build_manifest, write_manifest

    write_manifest(out, build_manifest(out))
    result = run_audit(out, examples=1, progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    assert result.counts["images"] == manifest["totals"]["images"]
    assert result.counts["patterns"] == manifest["patterns"]
    text = result.index.read_text()
    for rule in ("low_overlap", "high_abs_rel", "low_delta1"):  # their metric is gone or all null
        row = re.search(rf"<tr><td class=l>{rule}</td>.*?</tr>", text, flags=re.S).group(0)
        assert "no values" in row
    assert "abs_rel=-" in text  # example cards show a missing metric as '-', not 0
    for src in _parse(result.index).srcs:
        assert (result.index.parent / src).is_file()


def test_sensitivity_matches_brute_force_on_random_metrics():
    rng = np.random.default_rng(3)
    v = rng.normal(size=300)
    v[rng.random(300) < 0.1] = np.nan  # missing metrics never fire
    others = rng.random(300) < 0.2
    grid = np.linspace(-3, 3, 41)
    for kind in ("min", "max", "range_lo", "range_hi"):
        other = 1.0 if kind == "range_lo" else -1.0
        alone, total = sensitivity(v, kind, grid, other, others)
        for g, a, t in zip(grid, alone, total):
            with np.errstate(invalid="ignore"):
                fires = {
                    "min": v < g,
                    "max": v > g,
                    "range_lo": (v < min(g, other)) | (v > other),
                    "range_hi": (v > max(g, other)) | (v < other),
                }[kind]
            assert a == fires.sum() and t == (fires | others).sum(), (kind, g)


def test_report_renders_in_headless_chromium(report, tmp_path):
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
    ]
    url = report.resolve().as_uri()
    shot = tmp_path / "shot.png"
    run = subprocess.run(
        [exe, *flags, f"--screenshot={shot}", "--window-size=1400,2000", url], capture_output=True, timeout=120
    )
    assert shot.exists(), run.stderr.decode(errors="replace")[-2000:]
    import cv2

    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2000, 1400)
    assert img.std() > 20  # not blank: text, tables and plots rendered
    dom = subprocess.run([exe, *flags, "--dump-dom", url], capture_output=True, timeout=120).stdout.decode()
    title = _parse(report).title
    assert title.startswith("labelgen audit") and f"<title>{title}</title>" in dom
    assert "pattern-" in dom
    # the script ran: the table of every row is filled in (one body row per image) and the report is current
    n = json.loads((report.parent / "summary.json").read_text())["counts"]["images"]
    body = dom.split('id="rows-table"')[1].split("</tbody>")[0]
    assert body.count("<tr data-index=") == n > 0
    assert 'data-state="current"' in dom
    # a row's view rendered on open (#row=N): its four pictures
    view = subprocess.run([exe, *flags, "--dump-dom", url + "#row=0"], capture_output=True, timeout=120).stdout.decode()
    section = view.split('id="row-view"')[1].split("</section>")[0]
    assert "row 0:" in section and ("data-kind=" in section or "No pictures" in section)


def test_errors_section_lists_every_failed_sample_and_scene(build, tmp_path):
    from labelgen.manifests.manifest import build_manifest, write_manifest
    from labelgen.manifests.store import write_failure

    out = tmp_path / "labels"
    shutil.copytree(build, out)
    path = next((out / "shards").glob("*.parquet"))
    pf = pq.ParquetFile(path)
    table = pf.read()
    errors = table.column("error").to_pylist()
    errors[1] = "samples/CAM_X/broken.jpg: image is empty or corrupt"
    table = table.set_column(table.schema.get_field_index("error"), "error", pa.array(errors, pa.string()))
    pq.write_table(table.replace_schema_metadata(pf.schema_arrow.metadata), path)
    write_failure(out, "scene-9999", "DatasetError: scene-9999: sample table broken", None)
    write_manifest(out, build_manifest(out))
    result = run_audit(out, examples=0, progress=False)
    text = result.index.read_text()
    assert result.counts["errors"] == 1
    assert "samples/CAM_X/broken.jpg: image is empty or corrupt" in text
    assert "scene-9999: sample table broken" in text
    assert ", 1 error, 1 failed scene" in result.summary and "1 failed scenes" not in result.summary
    assert "Errors (1 sample, 1 scene)</h2>" in text
    assert json.loads((out / "audit" / "errors.json").read_text())["rows"][0]["error"] == errors[1]


def test_audit_says_why_a_rule_is_not_applicable_and_shows_held_out_accuracy(build, tmp_path):
    """A model without a mask output: overlap is null, the report says why low_overlap cannot judge."""
    out = tmp_path / "labels"
    shutil.copytree(build, out)
    for path in (out / "shards").glob("*.parquet"):
        pf = pq.ParquetFile(path)
        table = pf.read()
        n = table.num_rows
        table = table.set_column(table.schema.get_field_index("overlap"), "overlap", pa.nulls(n, pa.float64()))
        table = table.set_column(
            table.schema.get_field_index("mask_source"), "mask_source", pa.array(["none"] * n, pa.string())
        )
        pq.write_table(table.replace_schema_metadata(pf.schema_arrow.metadata), path)
    from labelgen.manifests.manifest import build_manifest, write_manifest

    write_manifest(out, build_manifest(out))
    result = run_audit(out, examples=1, progress=False)
    text = result.index.read_text()
    assert "overlap not applicable: the model outputs no mask" in text
    assert "low_overlap: overlap not applicable: the model outputs no mask" in result.summary
    na = {r["data-rule"]: r["data-not-applicable"] for r in _parse(result.index).rows if "data-rule" in r}
    assert int(na["low_overlap"]) == result.counts["images"] - result.counts["errors"]
    assert "held out abs_rel=" in text and "in-sample abs_rel=" in text
    summary = json.loads((out / "audit" / "summary.json").read_text())
    assert any(x["rule"] == "low_overlap" and x["count"] for x in summary["not_applicable"])


def test_audit_options_choose_how_many_rows_get_pictures(build, tmp_path):
    out = tmp_path / "labels"
    shutil.copytree(build, out)
    args = [str(out), "--quiet", "--examples", "0", "--pictures", "1", "--accepted-pictures", "2"]
    result = CliRunner().invoke(audit_cmd, args)
    assert result.exit_code == 0, result.output
    assert json.loads((out / "audit" / "summary.json").read_text())["pictures"] == {
        "rows": 3,
        "rejected": 1,
        "accepted": 2,
    }
    assert len({p.name.split("_")[0] for p in (out / "audit" / "img").glob("row*_*.webp")}) == 3


def test_a_disabled_threshold_is_shown_as_disabled_in_the_table_and_on_its_plots(build, report, monkeypatch):
    """The default scale and shift bounds are +-inf (off): the report says so, not "unknown"."""
    from labelgen.audit import plots
    from labelgen.audit.data import build_context

    ctx = build_context(build, examples=0)
    assert ctx.thresholds["nuscenes"]["scale_min"] == -np.inf and ctx.thresholds["nuscenes"]["shift_max"] == np.inf
    rows = {(r["rule"], r["threshold"].split()[0]): r for r in ctx.sensitivity_rows}
    for rule, key, value in (("scale_out_of_bounds", "scale_min", "-inf"), ("shift_out_of_bounds", "shift_max", "inf")):
        r = rows[(rule, key)]
        assert r["threshold"] == f"{key} = {value}: disabled (±inf)" and r["rejects"] == 0, r
        assert r["detail"].startswith("off: this bound never fires")
    assert not any("unknown" in r["threshold"] for r in ctx.sensitivity_rows)
    assert "scale_min = -inf: disabled (±inf)" in report.read_text()
    # the plots say it where the line would be
    labels: list[str] = []

    def capture(fig) -> bytes:
        labels.extend(ax.get_xlabel() for ax in fig.axes)
        return b"png"

    monkeypatch.setattr(plots, "to_png", capture)
    (scale,) = [sp for sp in ctx.sensitivities if sp.rule == "scale_out_of_bounds"]
    plots.sensitivity_png(scale)
    assert "scale_min = -inf: disabled (±inf), never fires" in labels[0]
    assert "scale_max = inf: disabled (±inf), never fires" in labels[1]
    (abs_rel,) = [sp for sp in ctx.sensitivities if sp.rule == "high_abs_rel"]
    labels.clear()
    plots.sensitivity_png(abs_rel)
    assert labels == ["abs_rel_max (abs_rel)"]  # an active threshold: its line, no note
    labels.clear()
    plots.histogram_png(ctx.alignment["scale"])
    assert "scale_min = -inf, scale_max = inf: disabled (never fire)" in labels[0]


def test_counts_of_one_are_singular(build, report):
    from labelgen.text import plural

    assert (plural(1, "rejected image"), plural(0, "scene"), plural(2, "error")) == (
        "1 rejected image",
        "0 scenes",
        "2 errors",
    )
    text = report.read_text()
    assert not re.search(r"\b1 (rejected images|scenes|samples|rows)\b", text)
    counts = json.loads((build / "audit" / "summary.json").read_text())["counts"]
    for p, n in counts["patterns"].items():
        assert f": {plural(n, 'rejected image')}</h3>" in text, p
