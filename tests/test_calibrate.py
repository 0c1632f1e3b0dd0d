"""`labelgen calibrate`: percentile thresholds only for the metrics named, the current thresholds'
table without --drop, no proposal for constant or missing metrics, loosening warnings, atomic
write; on builds written with known metric distributions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from labelgen.cli import cli
from labelgen.config import Config, load_config
from labelgen.filters import calibrate as C
from labelgen.filters.calibrate import (
    BOUNDS,
    LOOSEN_MARGIN,
    CalibrateError,
    calibrate_build,
    load_build_metrics,
    load_metrics,
    parse_drop,
    propose_thresholds,
)
from labelgen.filters.rules import RULE_INPUTS, RULES_TABLE, evaluate, verdict_row
from labelgen.manifests.manifest import build_manifest, write_manifest
from labelgen.manifests.schema import LABEL_FIELDS
from labelgen.manifests.store import write_scene
from labelgen.thresholds import packaged_defaults, thresholds_for

N_SCENES, N_ROWS = 4, 250  # 1000 images
NUS = thresholds_for({}, "nuscenes")
_EYE4 = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]


def _metrics(i: int) -> dict:
    """Metrics of image i (0..999): permutations of known grids, so percentiles are hand-computable."""
    return {
        "abs_rel": 0.001 * (1 + i),  # 0.001 .. 1.000
        "delta1": 1.0 - 0.0005 * i,
        "overlap": 100.0 - 0.01 * i,
        "lidar_points": 600 + 10 * i,
        "uv_spread": 60.0 + 0.1 * i,
        "scale": 0.5 + 0.001 * i,
        "shift": -5.0 + 0.01 * i,
        "exposure": 0.05,  # constant
        "sharpness": 500.0,
        "degenerate": False,
    }


def _row(scene: str, k: int, m: dict, thresholds: dict, error: str | None = None) -> dict:
    row = {
        "dataset": "nuscenes",
        "split": "v1.0-mini",
        "scene": scene,
        "frame_index": k,
        "timestamp_us": 1000 * k,
        "camera": "CAM_FRONT",
        "image_path": f"samples/CAM_FRONT/{scene}_{k}.jpg",
        "width": 16,
        "height": 8,
        "K": [10.0, 0, 8, 0, 10.0, 4, 0, 0, 1],
        "distortion": [],
        "T_ego_cam": _EYE4,
        "T_world_ego": _EYE4,
        "frame_T_world_ego": None,
        "depth": b"\x00" * 8,
        "lidar_depth": b"\x00" * 8,
        "points": int(m["lidar_points"] or 0),
        "residual": 0.01,
        "image": None,
        "error": error,
        "mask_source": "model",
        **m,
    }
    row.update({k: None for k in LABEL_FIELDS if k not in row})  # metrics the grid leaves out
    return {**row, **({"accepted": False, "reasons": [], "patterns": []} if error else verdict_row(m, thresholds))}


def _write_build(out: Path, metrics_of=_metrics, thresholds: dict | None = None) -> Path:
    cfg = load_config(None)
    thresholds = thresholds or NUS
    for s in range(N_SCENES):
        scene = f"scene-{s}"
        rows = [_row(scene, k, metrics_of(s * N_ROWS + k), thresholds) for k in range(N_ROWS)]
        # one failed sample per shard: never enters calibration
        none = {k: None for k in ("abs_rel", "delta1", "overlap", "lidar_points", "uv_spread")}
        rows.append(_row(scene, 999, {**metrics_of(0), **none}, thresholds, error="broken.jpg: corrupt"))
        label_meta = {
            "dataset": "nuscenes",
            "split": "v1.0-mini",
            "config": {k: v for k, v in cfg.to_dict().items() if k != "filter"},
            "model": {"backend": "sim"},
            "root": "/nowhere",
        }
        verdict_meta = {"thresholds": dict(thresholds), "verdict_sha256": "x"}
        write_scene(out, scene, rows, label_meta, verdict_meta, row_group_rows=64)
    write_manifest(out, build_manifest(out))
    return out


@pytest.fixture()
def build(tmp_path) -> Path:
    return _write_build(tmp_path / "labels")


def test_the_calibratable_bounds_come_from_the_rule_table():
    threshold_rules = [r for r in RULES_TABLE if r.kind != "flag"]
    assert [b.rule for b in BOUNDS.values()] == [r.id for r in threshold_rules]
    for b in BOUNDS.values():
        r = next(r for r in RULES_TABLE if r.id == b.rule)
        assert b.metric == r.metric and b.keys == r.threshold_keys


def test_load_metrics_reads_the_rule_inputs_of_every_row(build):
    table = load_metrics(build)
    assert table.num_rows == N_SCENES * (N_ROWS + 1)
    assert set(RULE_INPUTS) <= set(table.column_names)
    bm = load_build_metrics(build)
    assert bm.rows == N_SCENES * N_ROWS  # error rows are left out
    assert bm.dataset == "nuscenes" and bm.config["align"]["method"] == Config().align.method


def test_proposals_equal_the_requested_percentiles_and_only_for_the_metrics_named(build):
    bm = load_build_metrics(build)
    prop = propose_thresholds(bm.columns, NUS, parse_drop(["abs_rel=5%", "delta1=10", "scale=2%"]), "nuscenes")
    t = prop.thresholds
    assert prop.drops["abs_rel"] == 5.0 and prop.drops["overlap"] == C.KEEP
    assert set(prop.proposed) == {"abs_rel_max", "delta1_min", "scale_min", "scale_max"}
    # hand-computed linear-interpolation percentiles of the grids (n = 1000, rank = q (n - 1)):
    # abs_rel = 0.001 (1 + i): 95th pct at rank 949.05 -> 0.001 * (950 + 0.05)
    assert t["abs_rel_max"] == pytest.approx(0.95005, abs=1e-12)
    # delta1 = 1 - 0.0005 i (decreasing): 10th pct at ascending rank 99.9, i.e. i = 999 - 99.9
    assert t["delta1_min"] == pytest.approx(1.0 - 0.0005 * 899.1, abs=1e-12)
    # scale = 0.5 + 0.001 i, 2 % split over both tails: ranks 9.99 and 989.01
    assert t["scale_min"] == pytest.approx(0.5 + 0.001 * 9.99, abs=1e-12)
    assert t["scale_max"] == pytest.approx(0.5 + 0.001 * 989.01, abs=1e-12)
    # every metric not named keeps its current threshold (no silent default drop)
    for key in set(NUS) - set(prop.proposed):
        assert t[key] == NUS[key], key
    # and each rule alone rejects the requested share
    assert np.sum(bm.columns["abs_rel"] > t["abs_rel_max"]) == 50
    assert np.sum(bm.columns["delta1"] < t["delta1_min"]) == 100
    sc = bm.columns["scale"]
    assert np.sum((sc < t["scale_min"]) | (sc > t["scale_max"])) == 20


def test_all_drops_every_metric_and_a_named_metric_wins():
    drops = parse_drop(["all=4%", "shift=keep", "abs_rel=1%"])
    assert drops == {**{m: 4.0 for m in BOUNDS}, "shift": "keep", "abs_rel": 1.0}
    assert parse_drop([]) == {}


def test_keep_zero_constant_and_missing_metrics():
    n = 101
    cols = {k: np.full(n, np.nan) for k in RULE_INPUTS}
    cols.update(abs_rel=np.linspace(0, 1, n), scale=np.linspace(0.5, 1.5, n), uv_spread=np.full(n, 80.0))
    cols["degenerate"] = np.zeros(n)
    drops = {"abs_rel": "keep", "scale": 0.0, "uv_spread": 5.0, "delta1": 5.0}
    prop = propose_thresholds(cols, NUS, drops, "nuscenes")
    t = prop.thresholds
    assert t["abs_rel_max"] == NUS["abs_rel_max"] and prop.drops["abs_rel"] == "keep"
    assert (t["scale_min"], t["scale_max"]) == (0.5, 1.5)  # 0 % drop: the extremes, rejects nothing
    # constant: no proposal, and the reason is given
    assert t["uv_spread_min"] == NUS["uv_spread_min"] and "constant" in prop.skipped["uv_spread"]
    # missing in every row: no proposal
    assert t["delta1_min"] == NUS["delta1_min"] and "no delta1 values" in prop.skipped["delta1"]
    assert set(prop.proposed) == {"scale_min", "scale_max"}


def test_degenerate_alignments_do_not_enter_the_scale_and_shift_percentiles():
    n = 100
    cols = {k: np.full(n, np.nan) for k in RULE_INPUTS}
    cols["scale"] = np.linspace(0.9, 1.1, n)
    cols["degenerate"] = np.zeros(n)
    cols["scale"][:10] = 1.0  # identity results of degenerate alignments
    cols["degenerate"][:10] = 1.0
    prop = propose_thresholds(cols, NUS, {"scale": 0.0})
    assert (prop.thresholds["scale_min"], prop.thresholds["scale_max"]) == (cols["scale"][10], 1.1)
    v = evaluate(cols, NUS)
    j = [r.id for r in RULES_TABLE].index("scale_out_of_bounds")
    assert v.not_applicable[:10, j].all() and not v.not_applicable[10:, j].any()


@pytest.mark.parametrize("bad", ["abs_rel", "absrel=5%", "abs_rel=five", "abs_rel=120%", "degenerate=5%"])
def test_malformed_drops_are_errors_naming_the_item(bad):
    with pytest.raises(CalibrateError, match="--drop"):
        parse_drop([bad])


def test_loosening_a_packaged_default_beyond_the_margin_is_warned_about(build):
    bm = load_build_metrics(build)
    default = packaged_defaults()["nuscenes"]["abs_rel_max"]
    loose = propose_thresholds(bm.columns, NUS, {"abs_rel": 5.0}, "nuscenes")  # 0.95 vs 0.2915
    assert len(loose.warnings) == 1 and "abs_rel_max" in loose.warnings[0] and "loosens" in loose.warnings[0]
    # a proposal within the margin, or one that tightens, is not
    cols = {**bm.columns, "abs_rel": np.linspace(0, default * (1 + LOOSEN_MARGIN / 2), bm.rows)}
    assert propose_thresholds(cols, NUS, {"abs_rel": 0.0}, "nuscenes").warnings == []
    assert propose_thresholds(bm.columns, NUS, {"abs_rel": 80.0}, "nuscenes").warnings == []  # 0.2 < 0.2915
    # two-sided: shift_min = percentile 0.5 of -5..5 is below -3.56 - 10 %
    shift = propose_thresholds(bm.columns, NUS, {"shift": 1.0}, "nuscenes")
    assert [w.split()[0] for w in shift.warnings] == ["shift_min", "shift_max"]


def test_cli_without_drop_prints_the_current_thresholds_and_writes_nothing(build):
    res = CliRunner().invoke(cli, ["calibrate", str(build)])
    assert res.exit_code == 0, res.output
    assert "proposed" not in res.output.splitlines()[0] and "nothing proposed" in res.output
    line = next(ln for ln in res.output.splitlines() if ln.startswith("high_abs_rel"))
    bm = load_build_metrics(build)
    n_now = int(np.sum(bm.columns["abs_rel"] > NUS["abs_rel_max"]))
    assert line.split()[2:5] == [f"{NUS['abs_rel_max']:.4g}", str(n_now), f"{100 * n_now / bm.rows:.1f}%"]
    assert not (build / "calibrated.toml").exists()


def test_cli_drop_changes_only_the_named_metric_warns_and_writes_a_loadable_config(build, tmp_path):
    plain = CliRunner().invoke(cli, ["calibrate", str(build)]).output
    target = tmp_path / "cal" / "calibrated.toml"
    res = CliRunner().invoke(cli, ["calibrate", str(build), "--drop", "abs_rel=5%", "--out", str(target)])
    assert res.exit_code == 0, res.output
    assert res.stdout != plain  # the table shows the proposal
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("high_abs_rel"))
    assert "0.9501" in line and "5%" in line and line.split()[-3] == "50"  # rejects with the proposal
    assert "warning: abs_rel_max" in res.stderr
    text = target.read_text()
    assert "# WARNING: abs_rel_max" in text
    t = thresholds_for(load_config(target).filter, "nuscenes")
    assert t["abs_rel_max"] == pytest.approx(0.95005)
    assert {k: v for k, v in t.items() if k != "abs_rel_max"} == {k: v for k, v in NUS.items() if k != "abs_rel_max"}
    assert load_config(target).align.method == Config().align.method  # the build's own non-filter settings
    assert [p.name for p in target.parent.iterdir()] == ["calibrated.toml"]  # no temporary left


def test_calibrate_reads_the_thresholds_the_build_was_judged_with(tmp_path):
    strict = {**NUS, "abs_rel_max": 0.1}
    out = _write_build(tmp_path / "labels", thresholds=strict)
    result = calibrate_build(out)
    assert result.thresholds["abs_rel_max"] == 0.1 and result.path is None
    line = next(ln for ln in result.table.splitlines() if ln.startswith("high_abs_rel"))
    assert line.split()[3] == "900"  # abs_rel > 0.1: images 100..999


def test_the_calibrated_config_is_written_atomically(build, monkeypatch):
    target = build / "calibrated.toml"
    target.write_text("# the previous config\n")

    def boom(src, dst):
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(C.os, "replace", boom)
    with pytest.raises(OSError):
        calibrate_build(build, {"abs_rel": 5.0})
    assert target.read_text() == "# the previous config\n"  # untouched
    assert sorted(p.name for p in build.iterdir() if p.name.startswith(".calibrated")) == []
    monkeypatch.undo()
    result = calibrate_build(build, {"abs_rel": 5.0})
    assert result.path == target and math.isclose(load_config(target).filter["nuscenes"]["abs_rel_max"], 0.95005)
