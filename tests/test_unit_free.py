"""Unit-free alignment checks: the same network exported as depth and as disparity gets the same
verdicts; the collapse rule and the robust default alignment on far-depth outliers; held-out accuracy;
rules that cannot measure say so (no model mask); an older build's metrics upgraded without the model.

The real samples (``../shared/data/real``: nuScenes, KITTI, DDAD) are used where present, skipped
with a message where not; the demo world runs anywhere.
"""

# ruff: noqa: E741  (d = model depth, l = LiDAR depth)

from __future__ import annotations

import functools
import json
import math
import shutil
from pathlib import Path

import counting_model
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from tiny_models import make_onnx_depth_model, write_spec

from labelgen import align
from labelgen.cli import cli
from labelgen.filters import metrics as M
from labelgen.filters.rules import RULES_TABLE, evaluate, not_applicable_reason, verdict_row
from labelgen.manifests.schema import METRICS_VERSION
from labelgen.manifests.store import read_build
from labelgen.thresholds import thresholds_for

REAL = (Path(__file__).parents[1] / ".." / "shared" / "data" / "real").resolve()
C = 5.3  # the disparity export outputs C / depth: after labelgen inverts it, depth / C
NUS = thresholds_for({}, "nuscenes")
VERDICT = ["image_path", "accepted", "reasons", "patterns"]
NEAR = 1e-4  # a metric this close (relative) to its threshold may decide differently in float32


# --------------------------------------------------------------------------------------------------
# the same network as depth and as disparity


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, Path]:
    """The tiny analytic network (depth = 5 + 10 * mean(rgb)), with a bool mask output, exported as
    depth and as disparity ``C / depth`` (offset and scale divided by C, then 1 / that), and the
    same pair without a mask output."""
    base = tmp_path_factory.mktemp("exports")
    out = {}
    for mask in (True, False):
        tag = "mask" if mask else "nomask"
        out[f"depth-{tag}"] = make_onnx_depth_model(
            base / f"depth-{tag}.onnx", dynamic=True, with_mask=mask, mask_dtype="bool"
        )
        disp = make_onnx_depth_model(
            base / f"disp-{tag}.onnx",
            kind="disparity",
            dynamic=True,
            with_mask=mask,
            mask_dtype="bool",
            offset=5.0 / C,
            scale=10.0 / C,
        )
        write_spec(disp.with_suffix(".toml"), 'output_kind = "disparity"\n')
        out[f"disp-{tag}"] = disp
    return out


def _build(out: Path, dataset: str, root: Path, model: Path | str, *extra: str) -> Path:
    args = ["build", "--dataset", dataset, "--root", str(root), "--model", str(model), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(cli, [*args, *extra])
    assert result.exit_code == 0, result.output + repr(result.exception)
    return out


def _near_threshold(row: dict, thresholds: dict) -> list[str]:
    """Rules whose metric lies within NEAR (relative) of one of its thresholds on this row."""
    hits = []
    for r in RULES_TABLE:
        v = row.get(r.metric)
        if r.kind == "flag" or v is None:
            continue
        for key in r.threshold_keys:
            thr = thresholds[key]
            if math.isfinite(thr) and abs(v - thr) <= NEAR * max(abs(thr), 1e-12):
                hits.append(f"{r.id}: {r.metric}={v:.9g} vs {key}={thr:g}")
    return hits


def _compare(a: Path, b: Path, dataset: str) -> tuple[int, list[str]]:
    """Assert equal verdicts row by row except where a deciding metric is within NEAR of its
    threshold (returned for the report); returns (rows compared, near-threshold notes)."""
    cols = [*VERDICT, "scale", "shift", "degenerate", "error", *M.METRIC_NAMES]
    ra = {r["image_path"]: r for r in read_build(a, cols).to_pylist()}
    rb = {r["image_path"]: r for r in read_build(b, cols).to_pylist()}
    assert ra.keys() == rb.keys() and ra
    thresholds = thresholds_for({}, dataset)
    notes = []
    for path, x in ra.items():
        y = rb[path]
        assert x["error"] is None and y["error"] is None, (path, x["error"], y["error"])
        near = _near_threshold(x, thresholds) + _near_threshold(y, thresholds)
        if near:
            notes.append(f"{dataset} {path}: " + "; ".join(near))
        same = [x[k] == y[k] for k in ("accepted", "reasons", "patterns")]
        if not near:
            assert all(same), (path, {k: (x[k], y[k]) for k in ("accepted", "reasons", "patterns", "scale")})
        if not x["degenerate"]:
            # the raw output differs by C: the scale does, nothing unit-free does
            assert y["scale"] == pytest.approx(C * x["scale"], rel=1e-4)
            assert y["shift"] == pytest.approx(x["shift"], rel=1e-4, abs=1e-4)
            for m in ("scale_spread", "structure_ratio", "shift_rel", "abs_rel", "abs_rel_holdout", "delta1"):
                if x[m] is not None:
                    assert y[m] == pytest.approx(x[m], rel=1e-3, abs=1e-6), (path, m)
    return len(ra), notes


REAL_SETS = [
    ("nuscenes", "nuscenes", ("--dataset-version", "v1.0-mini")),
    ("kitti", "kitti_raw", ("--option", "stride=1")),
    ("ddad", "ddad", ("--option", "stride=1")),
]


@pytest.mark.parametrize("tag", ["mask", "nomask"])
@pytest.mark.parametrize("dataset,folder,extra", REAL_SETS, ids=[s[0] for s in REAL_SETS])
def test_depth_and_disparity_exports_get_identical_verdicts_on_real_samples(
    exports, tmp_path, dataset, folder, extra, tag, capsys
):
    root = REAL / folder
    if not root.is_dir():
        pytest.skip(f"real {dataset} sample not found at {root} (shared/data/real)")
    a = _build(tmp_path / "depth", dataset, root, exports[f"depth-{tag}"], *extra)
    b = _build(tmp_path / "disp", dataset, root, exports[f"disp-{tag}"], *extra)
    n, notes = _compare(a, b, dataset)
    with capsys.disabled():
        print(f"\n{dataset} ({tag}): {n} images, identical verdicts; near a threshold: {notes or 'none'}")
    # the model without a mask output: overlap is null and low_overlap is not applicable
    if tag == "nomask":
        rows = read_build(b, ["overlap", "mask_source"]).to_pylist()
        assert all(r["overlap"] is None and r["mask_source"] == "none" for r in rows)
    else:
        assert all(r["mask_source"] == "model" for r in read_build(b, ["mask_source"]).to_pylist())


def test_depth_and_disparity_exports_get_identical_verdicts_on_the_demo_world(
    exports, injected_demo_build, tmp_path, capsys
):
    world = injected_demo_build.parent / "world"
    assert (world / "truth").is_dir()
    a = _build(tmp_path / "depth", "nuscenes", world, exports["depth-mask"], "--dataset-version", "v1.0-mini")
    b = _build(tmp_path / "disp", "nuscenes", world, exports["disp-mask"], "--dataset-version", "v1.0-mini")
    n, notes = _compare(a, b, "nuscenes")
    with capsys.disabled():
        print(f"\ndemo world: {n} images, identical verdicts; near a threshold: {notes or 'none'}")
    # DVGT's absolute bounds (scale_bounds = "absolute") are what the disparity export fails on
    cfg = tmp_path / "abs.toml"
    cfg.write_text('[filter]\nscale_bounds = "absolute"\n')
    result = CliRunner().invoke(cli, ["build", "--out", str(b), "--refilter", "--config", str(cfg), "--quiet"])
    assert result.exit_code == 0, result.output
    rows = read_build(b, ["reasons", "scale", "degenerate"]).to_pylist()
    assert all("scale_out_of_bounds" in r["reasons"] for r in rows if not r["degenerate"] and r["scale"] > 1.3)


def test_fit_checks_are_unit_free_on_constructed_arrays():
    rng = np.random.default_rng(1)
    l = np.exp(rng.uniform(np.log(3), np.log(60), 3000))
    d = (l - 1.0) / 1.3 * (1 + rng.normal(0, 0.03, l.size))
    fit = functools.partial(align.fit, method="roe_robust")
    ref = M.fit_metrics(d, l, fit(d, l), fit)
    for c in (5.3, 1 / 7.0, 1000.0):
        got = M.fit_metrics(d / c, l, fit(d / c, l), fit)
        for k, v in ref.items():
            assert got[k] == pytest.approx(v, rel=1e-9, abs=1e-12), (c, k)
    assert ref["scale_spread"] < 0.01 and abs(ref["structure_ratio"] - 1) < 0.05
    assert ref["shift_rel"] == pytest.approx(fit(d, l).shift / np.median(l))


def test_held_out_accuracy_equals_a_direct_computation():
    rng = np.random.default_rng(2)
    l = rng.uniform(4, 40, 801)
    d = (l - 0.5) / 0.9 * (1 + rng.normal(0, 0.05, l.size))
    fit = align.roe
    got = M.fit_metrics(d, l, fit(d, l), fit)
    scales, ars, d1s = [], [], []
    for k in range(M.SPLITS):
        half = np.random.default_rng(M.SPLIT_SEED + k).permutation(l.size)[: l.size // 2]
        rest = np.setdiff1d(np.arange(l.size), half)
        r = fit(d[half], l[half])
        scales.append(r.scale)
        a = r.scale * d[rest] + r.shift
        ars.append(np.mean(np.abs(a - l[rest]) / l[rest]))
        d1s.append(np.mean(np.maximum(a / l[rest], l[rest] / a) < 1.25))
    assert got["abs_rel_holdout"] == pytest.approx(np.mean(ars), rel=1e-12)
    assert got["delta1_holdout"] == pytest.approx(np.mean(d1s), rel=1e-12)
    assert got["scale_spread"] == pytest.approx(np.std(scales) / np.median(scales), rel=1e-12)
    # honest: the held-out error is above the in-sample one here
    a_all = fit(d, l).scale * d + fit(d, l).shift
    assert got["abs_rel_holdout"] >= np.mean(np.abs(a_all - l) / l)


def test_a_degenerate_half_makes_the_fit_ill_conditioned_and_too_few_points_measure_nothing():
    d = np.array([1.0, 1.0, 1.0, 1.0, 2.0, 2.0])  # some halves hold one model depth only
    l = 2 * d + 1
    fit = align.roe
    got = M.fit_metrics(d, l, fit(d, l), fit)
    assert got["scale_spread"] == M.SPREAD_DEGENERATE
    assert verdict_row({"scale_spread": got["scale_spread"]}, NUS)["reasons"] == ["ill_conditioned_fit"]
    assert all(v is None for v in M.fit_metrics(d[:3], l[:3], fit(d[:3], l[:3]), fit).values())


# --------------------------------------------------------------------------------------------------
# collapse


def far_outliers(n: int = 4760, n_out: int = 235, seed: int = 0):
    """The failing case: 235 of 4,760 LiDAR pixels with model depth 100-300 m (LiDAR 5-9 m)."""
    rng = np.random.default_rng(seed)
    l = np.exp(rng.uniform(np.log(3), np.log(60), n))
    d = (l - 1.0) / 1.3 * (1 + rng.normal(0, 0.02, n))
    out = np.zeros(n, bool)
    out[rng.choice(n, n_out, replace=False)] = True
    d[out] = rng.uniform(100, 300, n_out)
    l_true = l.copy()
    l[out] = rng.uniform(5, 9, n_out)
    return d, l, out, l_true


def test_plain_roe_collapses_on_far_depth_outliers_and_the_collapse_rule_says_so_never_c():
    d, l, out, _ = far_outliers()
    plain = align.roe(d, l)
    assert plain.scale < 0.05  # the flat plane
    fitted = M.fit_metrics(d, l, plain, align.roe)
    assert fitted["structure_ratio"] < 0.05
    a = plain.scale * d + plain.shift
    abs_rel = float(np.mean(np.abs(a - l) / l))
    d1 = float(np.mean(np.maximum(a / l, l / a) < 1.25))
    v = verdict_row({"abs_rel": abs_rel, "delta1": d1, "lidar_points": l.size, **fitted, "scale": plain.scale}, NUS)
    assert "alignment_collapse" in v["reasons"] and "collapse" in v["patterns"]
    assert not {"b", "c", "d"} & set(v["patterns"])


# The bound stated for the default alignment on the collapse case: AbsRel against the true LiDAR
# depth on the inlier pixels within 1.5x the model's own 2 % noise floor (measured 0.0143).
ROBUST_ABS_REL_BOUND = 0.02


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_default_alignment_resists_the_far_depth_outliers(seed):
    d, l, out, l_true = far_outliers(seed=seed)
    res = align.fit(d, l)  # the default: roe_robust
    assert not res.degenerate and res.scale == pytest.approx(1.3, rel=0.02) and res.shift == pytest.approx(1.0, abs=0.1)
    a = res.scale * d[~out] + res.shift
    assert float(np.mean(np.abs(a - l_true[~out]) / l_true[~out])) < ROBUST_ABS_REL_BOUND
    fitted = M.fit_metrics(d, l, res, align.fit)
    assert fitted["structure_ratio"] > 0.8
    # the label still holds the outliers: far_depth_outliers rejects it, blamed on collapse, not (c)
    assert fitted["far_share"] == pytest.approx(out.mean(), abs=0.005)
    a_all = res.scale * d + res.shift
    abs_rel = float(np.mean(np.abs(a_all - l) / l))
    v = verdict_row({"abs_rel": abs_rel, "lidar_points": l.size, **fitted}, NUS)
    assert "far_depth_outliers" in v["reasons"] and v["patterns"] == ["collapse"]
    # the certified truncated optimum at the same tau is the same line
    cert = align.roe(d, l, trunc=align.ROBUST_TAU)
    assert res.scale == pytest.approx(cert.scale, rel=1e-9) and res.shift == pytest.approx(cert.shift, abs=1e-9)


def test_the_default_alignment_equals_plain_roe_without_gross_outliers():
    rng = np.random.default_rng(5)
    l = rng.uniform(3, 50, 4000)
    d = (l - 2) / 1.6 * (1 + rng.normal(0, 0.03, l.size))
    d[:400] *= rng.uniform(1.2, 1.6, 400)  # a 10 % structural error of 20-60 %: not traded for inliers
    plain, robust = align.roe(d, l), align.roe_robust(d, l)
    assert (robust.scale, robust.shift) == (plain.scale, plain.shift)


def _collapse_world(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("collapse-world")
    root = Path(generate_world(base, scenes=1, samples=2, seed=4, inject=True, inject_share=0.5).root)
    inj = {r["image_path"]: r["pattern"] for r in json.loads((root / "truth" / "injections.json").read_text())}
    return root, inj


@pytest.fixture(scope="module")
def collapse_world(tmp_path_factory):
    return _collapse_world(tmp_path_factory)


def _far_model_outputs(root: Path, inj: dict[str, str]):
    """(image path, pattern, DepthOutput, LiDAR, truth) of the world's images; where the world has no
    ``collapse`` injection, every clean image gets far-depth outliers in its model output here (the
    fit pixels nearest a seeded LiDAR pixel, 5 % of them, model depth 150-300 m)."""
    from labelgen.adapters import open_adapter
    from labelgen.config import load_config
    from labelgen.depth import load_model
    from labelgen.pipeline import PendingImage, SceneSettings, _prepare

    have_collapse = "collapse" in inj.values()
    ad = open_adapter("nuscenes", str(root), version="v1.0-mini", split=None, options={})
    model = load_model("sim", dataset_root=str(root))
    settings = SceneSettings.from_config(load_config(None))
    for scene in ad.scenes():
        for frame in ad.frames(scene.id):
            points = np.asarray(frame.load_points(), dtype=np.float64)
            for k, cam in enumerate(frame.cameras):
                pat = inj.get(cam.image_path, "clean")
                if pat != ("collapse" if have_collapse else "clean"):
                    continue
                p = _prepare(scene, frame, cam, points, None, settings)
                assert isinstance(p, PendingImage)
                (out,) = model.predict([p.model_input()])
                if not have_collapse:
                    keep = p.lidar.gather(out.mask)
                    lin = p.lidar.lin[keep]
                    v, u = np.divmod(lin, p.lidar.width)
                    c = np.random.default_rng(k).integers(0, lin.size)
                    near = np.argsort((u - u[c]) ** 2 + (v - v[c]) ** 2, kind="stable")[: max(1, lin.size // 20)]
                    out.depth.flat[lin[near]] = np.random.default_rng(k).uniform(150, 300, near.size)
                with np.load(root / "truth" / f"{Path(cam.image_path).name.rsplit('.', 1)[0]}.npz") as z:
                    truth = np.asarray(z["depth"], np.float64)
                yield cam.image_path, out, p.lidar, truth


def test_synthetic_far_depth_outliers_collapse_plain_roe_not_the_default(collapse_world):
    root, inj = collapse_world
    n = collapsed_plain = 0
    for _, out, lidar, truth in _far_model_outputs(root, inj):
        d, l = M.fit_pixels(out.depth, out.mask, lidar)
        d, l = d.astype(np.float64), l.astype(np.float64)
        plain, robust = align.roe(d, l), align.fit(d, l)
        sr_plain = M.fit_metrics(d, l, plain, align.roe)["structure_ratio"]
        sr_robust = M.fit_metrics(d, l, robust, align.fit)["structure_ratio"]
        collapsed_plain += sr_plain is None or sr_plain < NUS["structure_ratio_min"]  # None: degenerate (s <= 0)
        assert sr_robust > 0.5, sr_robust
        # the default's label is right where the model is: AbsRel vs truth outside the outliers
        ok = out.mask & (truth > 0) & (out.depth < 100)
        lab = robust.scale * out.depth[ok] + robust.shift
        assert float(np.mean(np.abs(lab - truth[ok]) / truth[ok])) < 0.03
        n += 1
    assert n >= 1 and collapsed_plain >= max(1, n // 3), (n, collapsed_plain)


# --------------------------------------------------------------------------------------------------
# rules that cannot measure


def test_without_a_model_mask_overlap_is_not_applicable_and_says_why(exports, tmp_path):
    from labelgen.depth import load_model
    from labelgen.depth.base import DepthInput

    img = np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)
    inp = DepthInput(image=img, K=np.eye(3), image_path="x.png")
    (with_mask,) = load_model(str(exports["depth-mask"])).predict([inp])
    (without,) = load_model(str(exports["depth-nomask"])).predict([inp])
    assert with_mask.mask_source == "model" and without.mask_source == "none"
    row = {"overlap": None, "mask_source": "none", "lidar_points": 100, "degenerate": False}
    v = evaluate(row, NUS)
    assert v.not_applicable_list(0)[:1] == ["low_overlap"] and "low_overlap" not in v.reasons(0)
    assert not_applicable_reason("low_overlap", row) == "overlap not applicable: the model outputs no mask"
    assert not_applicable_reason("low_overlap", {**row, "overlap": 99.0}) is None


def test_calibrate_proposes_nothing_for_a_missing_or_constant_metric():
    from labelgen.filters.calibrate import propose_thresholds

    n = 50
    cols = {k: np.full(n, np.nan) for k in M.METRIC_NAMES}
    cols.update(abs_rel=np.linspace(0.01, 0.5, n), structure_ratio=np.full(n, 1.0))
    cols.update(scale=np.ones(n), shift=np.zeros(n), degenerate=np.zeros(n))
    prop = propose_thresholds(cols, NUS, {"overlap": 5.0, "structure_ratio": 5.0, "abs_rel": 5.0}, "nuscenes")
    assert "overlap" in prop.skipped and "no overlap values" in prop.skipped["overlap"]
    assert "constant" in prop.skipped["structure_ratio"]
    assert prop.proposed == ["abs_rel_max"]


# --------------------------------------------------------------------------------------------------
# an older build's metrics: upgraded from the stored labels, no model

MODEL = "python:counting_model:make"
NEW = ("scale_spread", "shift_rel", "structure_ratio", "far_share", "abs_rel_holdout", "delta1_holdout", "mask_source")


def _to_old_metrics(out: Path) -> None:
    """Make a build look written by the labelgen before the fit checks: no new columns, metrics
    version 1 in the shards and the records."""
    from labelgen.manifests.shards import META_KEY

    for path in sorted((out / "shards").glob("*.parquet")):
        table = pq.read_table(path)
        meta = json.loads(table.schema.metadata[META_KEY])
        meta["metrics_version"] = 1
        table = table.drop_columns(list(NEW)).replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
        pq.write_table(table, path)
    for rec_path in sorted((out / "records").glob("*.json")):
        rec = json.loads(rec_path.read_text())
        st = (out / rec["shard"]["path"]).stat()
        rec["shard"].update(bytes=st.st_size, mtime_ns=st.st_mtime_ns)
        rec["metrics_version"] = 1
        rec_path.write_text(json.dumps(rec))


def _reset_counts() -> None:
    import labelgen.scene_task as st

    st._MODELS.clear()
    counting_model.CALLS.update(load=0, predict=0)


def _plain_build(world: Path, out: Path, cfg: Path):
    args = ["build", "--dataset", "nuscenes", "--root", str(world), "--dataset-version", "v1.0-mini", "--model", MODEL]
    return CliRunner().invoke(cli, [*args, "--out", str(out), "--quiet", "--config", str(cfg)])


def test_an_old_metrics_build_upgrades_without_the_model_then_rejudges(injected_demo_build, tmp_path):
    world = injected_demo_build.parent / "world"
    cfg = tmp_path / "roe.toml"
    cfg.write_text('[align]\nmethod = "roe"\n')  # labels an older labelgen made the same way
    fresh = tmp_path / "fresh"
    _reset_counts()
    assert _plain_build(world, fresh, cfg).exit_code == 0
    for mode in ("upgrade", "build"):
        out = tmp_path / mode
        shutil.copytree(fresh, out)
        _to_old_metrics(out)
        assert (
            read_build(out, ["scale_spread"]).column("scale_spread").null_count == read_build(out, ["scene"]).num_rows
        )
        _reset_counts()
        if mode == "upgrade":
            result = CliRunner().invoke(cli, ["upgrade", str(out)])
            assert result.exit_code == 0, result.output
            assert "recomputed the metrics of" in result.output and f"-> {METRICS_VERSION}" in result.output
        else:  # a build with the same labels routes the scenes to the upgrade, not to the model
            result = _plain_build(world, out, cfg)
            assert result.exit_code == 0, result.output
            assert "metrics upgraded" in result.output and "model not run" in result.output
        assert counting_model.CALLS == {"load": 0, "predict": 0}
        cols = ["image_path", "depth", "lidar_depth", "scale", "abs_rel", *NEW, "accepted", "reasons", "patterns"]
        got = {r["image_path"]: r for r in read_build(out, cols).to_pylist()}
        want = {r["image_path"]: r for r in read_build(fresh, cols).to_pylist()}
        for path, g in got.items():
            w = want[path]
            assert (g["depth"], g["lidar_depth"], g["scale"], g["abs_rel"]) == (
                w["depth"],
                w["lidar_depth"],
                w["scale"],
                w["abs_rel"],
            )
            assert g["mask_source"] == "unknown"
            for m in NEW[:-1]:  # approximate: from the quantised stored labels
                assert (g[m] is None) == (w[m] is None), (path, m)
                if w[m] is not None:  # scale_spread is a sample of 8 halves: a pixel more or less moves them all
                    rel = 0.1 if m == "scale_spread" else 0.02
                    assert g[m] == pytest.approx(w[m], rel=rel, abs=2e-3), (path, m, g[m], w[m])
            assert (g["accepted"], g["reasons"], g["patterns"]) == (w["accepted"], w["reasons"], w["patterns"])
        records = [json.loads(p.read_text()) for p in sorted((out / "records").glob("*.json"))]
        assert all(r["metrics_version"] == METRICS_VERSION for r in records)
        # nothing left to upgrade; re-judging from the stored metrics works
        assert "nothing to do" in CliRunner().invoke(cli, ["upgrade", str(out)]).output
        result = CliRunner().invoke(cli, ["build", "--out", str(out), "--refilter", "--quiet"])
        assert result.exit_code == 0, result.output


def test_old_metrics_of_labels_stored_at_a_reduced_size_are_relabelled_not_recomputed(injected_demo_build, tmp_path):
    """The metrics are defined at full resolution; a 64-px label no longer holds those pixels, so
    ``labelgen upgrade`` refuses (naming the build to run) and a build runs the model again, giving
    the metrics of a fresh build exactly."""
    world = injected_demo_build.parent / "world"
    cfg = tmp_path / "small.toml"
    cfg.write_text('[align]\nmethod = "roe"\n[output]\nlabel_long_side = 64\n')
    fresh = tmp_path / "fresh"
    _reset_counts()
    assert _plain_build(world, fresh, cfg).exit_code == 0
    out = tmp_path / "old"
    shutil.copytree(fresh, out)
    _to_old_metrics(out)
    before = {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.parquet"))}
    result = CliRunner().invoke(cli, ["upgrade", str(out)])
    assert result.exit_code != 0
    assert "label_long_side = 64" in result.output and "labelgen build" in result.output, result.output
    assert {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.parquet"))} == before  # untouched
    _reset_counts()
    result = _plain_build(world, out, cfg)
    assert result.exit_code == 0, result.output
    assert "metrics upgraded" not in result.output and counting_model.CALLS["predict"] > 0
    cols = ["image_path", "depth", *NEW, "accepted", "reasons"]
    got = {r["image_path"]: r for r in read_build(out, cols).to_pylist()}
    want = {r["image_path"]: r for r in read_build(fresh, cols).to_pylist()}
    assert got == want
    records = [json.loads(p.read_text()) for p in sorted((out / "records").glob("*.json"))]
    assert all(r["metrics_version"] == METRICS_VERSION for r in records)
