"""Filter quality benchmark: precision of the label filter per failure pattern, against known truth,
and the README's calibrate recipe measured against the same truth.

Builds an injected synthetic world (nuScenes layout, so the packaged nuScenes thresholds apply),
runs the full pipeline (projection, ``sim`` model, ROE, metrics, rules) and compares the verdicts
with ``truth/injections.json`` and the labels with the true depth ``truth/<stem>.npz``.

Printed per pattern:

* ``injected`` -- images with that injected failure;
* ``recall`` -- share of them rejected AND attributed to the pattern (the pattern is in ``patterns``);
* ``attrib`` -- among the rejected ones, share whose ``patterns`` contain that pattern;
* ``sole`` -- among the rejected ones, share whose ``patterns`` is exactly ``[that pattern]`` (no other
  pattern blamed as well); the attribution target is checked on this, the strict one;
* ``top rules`` -- the rules that fired most often on them.

Plus the false rejection rate on clean images (with the rules that rejected them) and the AbsRel
of the accepted labels against the synthetic truth (per image over the pixels where both the label
and the truth have depth, then the mean over images; pooled over pixels in brackets).

Then the calibrate recipe (``--recipe``, default the README's ``--drop abs_rel=5%``): it runs
``labelgen calibrate OUT <recipe> --out OUT/../calibrated.toml``, re-judges every image with
:func:`labelgen.filters.rules.evaluate` on the build's stored metrics and the calibrated thresholds,
and prints recall per pattern and false rejections before / after. The recipe must not lose recall.
A sweep (``--sweep``) measures single drops the same way (through
:func:`labelgen.filters.calibrate.propose_thresholds`, what ``labelgen calibrate`` runs), to show
where a drop starts to lose recall and whether calibrate warned.

Targets: recall >= 0.95 every pattern, attribution >= 0.9, false rejection <= 5 %, accepted-label
AbsRel <= 0.03; recipe: recall after >= recall before for every pattern.

Usage::

    .venv/bin/python bench/filter_quality.py                 # 9 scenes x 8 samples x 6 cameras = 432 images
    .venv/bin/python bench/filter_quality.py --quick         # 3 x 3 x 6 = 54 images, smoke run
    .venv/bin/python bench/filter_quality.py --out /tmp/fq --keep   # keep the world and labels
    .venv/bin/python bench/filter_quality.py --recipe "--drop abs_rel=5% --drop delta1=5%"
    .venv/bin/python bench/filter_quality.py --out /tmp/fq --reuse  # re-measure an existing world and build
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from click.testing import CliRunner

from labelgen.build import BuildRequest, run_build
from labelgen.cli import cli
from labelgen.config import load_config
from labelgen.filters.calibrate import current_thresholds, load_build_metrics, parse_drop, propose_thresholds
from labelgen.filters.rules import PATTERNS, RULE_INPUTS, evaluate
from labelgen.manifests.codec import decode_depth_png16
from labelgen.manifests.store import read_build
from labelgen.synthetic import generate_world
from labelgen.thresholds import thresholds_for

TARGETS = {"recall": 0.95, "attribution": 0.9, "false_rejection": 0.05, "abs_rel": 0.03}
# What the README's calibrate section tells users to run.
README_RECIPE = "--drop abs_rel=5%"
DEFAULT_SWEEP = "abs_rel=1%,abs_rel=5%,abs_rel=10%,abs_rel=20%,delta1=5%,delta1=20%,all=5%"


def truth_depth(world: Path, image_path: str) -> np.ndarray:
    with np.load(world / "truth" / f"{Path(image_path).name.rsplit('.', 1)[0]}.npz") as z:
        return np.asarray(z["depth"], dtype=np.float64)


def label_abs_rel(world: Path, row: dict) -> tuple[float, float, int]:
    """(per-image AbsRel, sum of |a - D| / D, pixel count) of one accepted label against the truth."""
    a = decode_depth_png16(row["depth"]).astype(np.float64)
    D = truth_depth(world, row["image_path"])
    sel = (a > 0) & (D > 0)
    err = np.abs(a[sel] - D[sel]) / D[sel]
    return float(err.mean()) if err.size else float("nan"), float(err.sum()), int(err.size)


def score(by_path: dict[str, dict[str, Any]], injected: dict[str, str]) -> dict[str, Any]:
    """Per pattern (recall, attribution, sole attribution, rules) and on clean images (false
    rejection) of verdicts ``{image_path: {accepted, reasons, patterns, error}}``."""
    out: dict[str, Any] = {"patterns": {}}
    for pat in PATTERNS:
        rs = [by_path[p] for p, q in injected.items() if q == pat and by_path[p]["error"] is None]
        rej = [r for r in rs if not r["accepted"]]
        hit = [r for r in rej if pat in r["patterns"]]
        exact = [r for r in rej if list(r["patterns"]) == [pat]]
        out["patterns"][pat] = {
            "n": len(rs),
            "rejected": len(rej),
            "recall": len(hit) / len(rs) if rs else float("nan"),
            "attrib": len(hit) / len(rej) if rej else float("nan"),
            "sole": len(exact) / len(rej) if rej else float("nan"),
            "rules": Counter(x for r in rs for x in r["reasons"]).most_common(3),
            "blamed": Counter("".join(r["patterns"]) or "-" for r in rs).most_common(3),
        }
    clean = [r for p, r in by_path.items() if p not in injected and r["error"] is None]
    clean_rej = [r for r in clean if not r["accepted"]]
    out["clean"] = len(clean)
    out["false_rejected"] = len(clean_rej)
    out["false_rejection"] = len(clean_rej) / len(clean) if clean else float("nan")
    out["false_rules"] = Counter(x for r in clean_rej for x in r["reasons"]).most_common(4)
    return out


def run_recipe(out: Path, base: Path, recipe: str, rows: list[dict[str, Any]]) -> tuple[dict, dict, str, str]:
    """Run ``labelgen calibrate OUT <recipe>`` and re-judge ``rows`` with the calibrated thresholds.

    Returns (verdicts by image path, calibrated thresholds, calibrate's stdout, its stderr).
    """
    target = base / "calibrated.toml"
    args = ["calibrate", str(out), *shlex.split(recipe), "--out", str(target)]
    res = CliRunner().invoke(cli, args)
    if res.exit_code != 0:
        raise SystemExit(f"labelgen {' '.join(args)} failed ({res.exit_code}): {res.output}")
    if not target.exists():
        raise SystemExit(f"labelgen {' '.join(args)} proposed nothing:\n{res.stdout}")
    thresholds = thresholds_for(load_config(target).filter, "nuscenes")
    cols = {k: [r[k] for r in rows] for k in RULE_INPUTS}
    v = evaluate(cols, thresholds)
    judged = {}
    for i, r in enumerate(rows):
        err = r["error"] is not None
        judged[r["image_path"]] = {
            "accepted": bool(v.accepted[i]) and not err,
            "reasons": [] if err else v.reasons(i),
            "patterns": [] if err else v.pattern_list(i),
            "error": r["error"],
        }
    return judged, thresholds, res.stdout, res.stderr


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=9)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--share", type=float, default=0.3, help="share of images with an injected failure")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="3 scenes x 3 samples (54 images)")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--recipe", default=README_RECIPE, help=f"calibrate options to measure (default {README_RECIPE!r})")
    ap.add_argument(
        "--sweep",
        default=DEFAULT_SWEEP,
        help="comma-separated METRIC=P%% drops to measure one by one ('' for none)",
    )
    ap.add_argument("--reuse", action="store_true", help="reuse the world and labels under --out if present")
    args = ap.parse_args()
    if args.quick:
        args.scenes, args.samples = 3, 3

    base = args.out or Path(tempfile.mkdtemp(prefix="labelgen-filter-quality-"))
    t0 = time.perf_counter()
    out = base / "labels"
    reuse = args.reuse and (out / "manifest.json").exists() and any(base.glob("*/truth/injections.json"))
    if reuse:
        world = next(base.glob("*/truth/injections.json")).parent.parent
    else:
        world = generate_world(
            base, scenes=args.scenes, samples=args.samples, seed=args.seed, inject_share=args.share
        ).root
    t_world = time.perf_counter() - t0
    req = BuildRequest(
        dataset="nuscenes",
        root=str(world),
        out=str(out),
        model="sim",
        config=load_config(None),
        version="v1.0-mini",
        workers=args.workers,
        overwrite=True,
    )
    t1 = time.perf_counter()
    req.overwrite = not reuse
    summary = run_build(req, show_progress=False)  # with --reuse: resumes, every scene is kept
    t_build = time.perf_counter() - t1

    cols = ["image_path", "accepted", "reasons", "patterns", "error", *RULE_INPUTS]
    rows = read_build(out, columns=cols).to_pylist()  # label columns joined with the verdicts
    injected = {r["image_path"]: r["pattern"] for r in json.loads((world / "truth" / "injections.json").read_text())}
    by_path = {r["image_path"]: r for r in rows}
    missing = sorted(set(injected) - set(by_path))
    if missing:
        print(f"error: {len(missing)} injected images have no shard row, e.g. {missing[0]}", file=sys.stderr)
        return 2
    errors = [r for r in rows if r["error"] is not None]

    print(
        f"world: {args.scenes} scenes x {args.samples} samples x 6 cameras = {len(rows)} images, seed {args.seed}, "
        f"{len(injected)} injected ({args.share:.0%}); generate {t_world:.1f} s, build {t_build:.1f} s "
        f"({args.workers} workers); {len(errors)} error rows"
    )
    print()
    head = (
        f"{'pattern':8s} {'injected':>8s} {'recall':>7s} {'attrib':>7s} {'sole':>7s} {'rejected':>8s}  "
        "top rules (patterns blamed)"
    )
    print(head)
    print("-" * 100)
    s = score(by_path, injected)
    ok = True
    for pat, p in s["patterns"].items():
        ok &= bool(p["n"]) and p["recall"] >= TARGETS["recall"] and p["sole"] >= TARGETS["attribution"]
        print(
            f"({pat})      {p['n']:8d} {p['recall']:7.3f} {p['attrib']:7.3f} {p['sole']:7.3f} {p['rejected']:8d}  "
            f"{', '.join(f'{k} {v}' for k, v in p['rules'])} ({', '.join(f'{k}:{v}' for k, v in p['blamed'])})"
        )
    ok &= s["false_rejection"] <= TARGETS["false_rejection"]
    print("-" * 100)
    print(
        f"clean    {s['clean']:8d}  false rejection {s['false_rejection']:.3f} ({s['false_rejected']} images"
        + (f": {', '.join(f'{k} {v}' for k, v in s['false_rules'])}" if s["false_rules"] else "")
        + ")"
    )

    accepted = [r["image_path"] for r in rows if r["accepted"] and r["error"] is None]
    full = {r["image_path"]: r for r in read_build(out, columns=["image_path", "depth"]).to_pylist()}
    per_img, tot, npx = [], 0.0, 0
    leaked: Counter[str] = Counter()
    for path in accepted:
        m, s_, n = label_abs_rel(world, full[path])
        per_img.append(m)
        tot += s_
        npx += n
        if path in injected:
            leaked[injected[path]] += 1
    mean_abs_rel = float(np.nanmean(per_img)) if per_img else float("nan")
    worst = float(np.nanmax(per_img)) if per_img else float("nan")
    ok &= mean_abs_rel <= TARGETS["abs_rel"]
    print(
        f"accepted {len(accepted):8d}  AbsRel vs truth {mean_abs_rel:.4f} per image (pooled {tot / max(npx, 1):.4f}, "
        f"worst image {worst:.4f}); injected images accepted: {dict(leaked) or 'none'}"
    )
    print()
    print(
        f"targets: recall >= {TARGETS['recall']}, sole attribution >= {TARGETS['attribution']}, false rejection <= "
        f"{TARGETS['false_rejection']}, accepted AbsRel <= {TARGETS['abs_rel']}: {'PASS' if ok else 'FAIL'}"
    )

    # --- the calibrate recipe ---------------------------------------------------------------------
    judged, cal, cal_out, cal_err = run_recipe(out, base, args.recipe, rows)
    before = thresholds_for(load_config(None).filter, "nuscenes")
    changed = {k: (before[k], cal[k]) for k in before if cal[k] != before[k]}
    s2 = score(judged, injected)
    print()
    print(f"recipe: labelgen calibrate OUT {args.recipe} --out calibrated.toml, then re-judged with evaluate()")
    print("changed: " + (", ".join(f"{k} {a:.4g} -> {b:.4g}" for k, (a, b) in changed.items()) or "nothing"))
    for line in cal_err.splitlines():
        print(f"  calibrate said: {line}")
    print(f"{'pattern':8s} {'injected':>8s} {'recall before':>14s} {'recall after':>13s} {'sole after':>11s}")
    print("-" * 60)
    kept = True
    for pat in PATTERNS:
        a, b = s["patterns"][pat], s2["patterns"][pat]
        kept &= not (b["recall"] < a["recall"])
        print(f"({pat})      {a['n']:8d} {a['recall']:14.3f} {b['recall']:13.3f} {b['sole']:11.3f}")
    print("-" * 60)
    print(
        f"clean    {s['clean']:8d}  false rejections before {s['false_rejected']} ({s['false_rejection']:.3f}), "
        f"after {s2['false_rejected']} ({s2['false_rejection']:.3f})"
        + (f": {', '.join(f'{k} {v}' for k, v in s2['false_rules'])}" if s2["false_rules"] else "")
    )
    print(f"recipe keeps the recall of every pattern: {'PASS' if kept else 'FAIL'}")
    ok &= kept

    # --- drop sweep: where a percentile drop starts to lose recall (same code path as calibrate) ----
    if args.sweep:
        print()
        print("drop sweep (propose_thresholds on the build's metrics, re-judged with evaluate):")
        print(f"{'drop':16s} {'proposed':34s} {'warned':>6s} {'min recall':>10s} {'lost':>12s} {'false rej':>9s}")
        print("-" * 92)
        bm = load_build_metrics(out)
        current, _ = current_thresholds(out, bm)
        cols_np = {k: np.array([np.nan if r[k] is None else float(r[k]) for r in rows]) for k in RULE_INPUTS}
        errs = np.array([r["error"] is not None for r in rows])
        for item in args.sweep.split(","):
            prop = propose_thresholds(bm.columns, current, parse_drop([item]), "nuscenes")
            v = evaluate(cols_np, prop.thresholds)
            sw = score(
                {
                    r["image_path"]: {
                        "accepted": bool(v.accepted[i]) and not errs[i],
                        "reasons": v.reasons(i),
                        "patterns": v.pattern_list(i),
                        "error": r["error"],
                    }
                    for i, r in enumerate(rows)
                },
                injected,
            )
            rec = {q: d["recall"] for q, d in sw["patterns"].items()}
            lost = ", ".join(f"{q} {rec[q]:.2f}" for q in PATTERNS if rec[q] < s["patterns"][q]["recall"]) or "-"
            keys = ", ".join(f"{k} {prop.thresholds[k]:.4g}" for k in prop.proposed)
            if len(prop.proposed) > 2:
                keys = f"{len(prop.proposed)} thresholds"
            print(
                f"{item:16s} {keys:34s} {'yes' if prop.warnings else 'no':>6s} {min(rec.values()):10.3f} "
                f"{lost:>12s} {sw['false_rejected']:9d}"
            )

    print(f"manifest: {summary.manifest['totals']}")
    if args.keep or args.out is not None:
        print(f"kept: {base}")
    else:
        shutil.rmtree(base, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
