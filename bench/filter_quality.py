"""Filter quality benchmark: precision of the label filter per failure pattern, against known truth.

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

Targets: recall >= 0.95 every pattern, attribution >= 0.9, false rejection <= 5 %,
accepted-label AbsRel <= 0.03.

Usage::

    .venv/bin/python bench/filter_quality.py                 # 9 scenes x 8 samples x 6 cameras = 432 images
    .venv/bin/python bench/filter_quality.py --quick         # 3 x 3 x 6 = 54 images, smoke run
    .venv/bin/python bench/filter_quality.py --out /tmp/fq --keep   # keep the world and labels
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from labelgen.config import load_config
from labelgen.executors import BuildRequest, run_build
from labelgen.filters.rules import PATTERNS
from labelgen.manifests.codec import decode_depth_png16
from labelgen.synthetic import generate_world

TARGETS = {"recall": 0.95, "attribution": 0.9, "false_rejection": 0.05, "abs_rel": 0.03}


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
    args = ap.parse_args()
    if args.quick:
        args.scenes, args.samples = 3, 3

    base = args.out or Path(tempfile.mkdtemp(prefix="labelgen-filter-quality-"))
    t0 = time.perf_counter()
    info = generate_world(base, scenes=args.scenes, samples=args.samples, seed=args.seed, inject_share=args.share)
    t_world = time.perf_counter() - t0
    world = info.root
    out = base / "labels"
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
    summary = run_build(req, show_progress=False)
    t_build = time.perf_counter() - t1

    cols = ["image_path", "accepted", "reasons", "patterns", "error", "depth"]
    rows = [r for p in sorted((out / "shards").glob("*.parquet")) for r in pq.read_table(p, columns=cols).to_pylist()]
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
    ok = True
    for pat in PATTERNS:
        paths = [p for p, q in injected.items() if q == pat]
        rs = [by_path[p] for p in paths if by_path[p]["error"] is None]
        rej = [r for r in rs if not r["accepted"]]
        hit = [r for r in rej if pat in r["patterns"]]
        exact = [r for r in rej if r["patterns"] == [pat]]
        recall = len(hit) / len(rs) if rs else float("nan")
        attrib = len(hit) / len(rej) if rej else float("nan")
        sole = len(exact) / len(rej) if rej else float("nan")
        rules = Counter(x for r in rs for x in r["reasons"]).most_common(3)
        blamed = Counter("".join(r["patterns"]) or "-" for r in rs).most_common(3)
        ok &= bool(rs) and recall >= TARGETS["recall"] and sole >= TARGETS["attribution"]
        print(
            f"({pat})      {len(rs):8d} {recall:7.3f} {attrib:7.3f} {sole:7.3f} {len(rej):8d}  "
            f"{', '.join(f'{k} {v}' for k, v in rules)} ({', '.join(f'{k}:{v}' for k, v in blamed)})"
        )
    clean = [r for r in rows if r["image_path"] not in injected and r["error"] is None]
    clean_rej = [r for r in clean if not r["accepted"]]
    fr = len(clean_rej) / len(clean) if clean else float("nan")
    fr_rules = Counter(x for r in clean_rej for x in r["reasons"]).most_common(4)
    ok &= fr <= TARGETS["false_rejection"]
    print("-" * 100)
    print(
        f"clean    {len(clean):8d}  false rejection {fr:.3f} ({len(clean_rej)} images"
        + (f": {', '.join(f'{k} {v}' for k, v in fr_rules)}" if fr_rules else "")
        + ")"
    )

    accepted = [r for r in rows if r["accepted"] and r["error"] is None]
    per_img, tot, npx = [], 0.0, 0
    leaked = Counter()
    for r in accepted:
        m, s, n = label_abs_rel(world, r)
        per_img.append(m)
        tot += s
        npx += n
        if r["image_path"] in injected:
            leaked[injected[r["image_path"]]] += 1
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
    print(f"manifest: {summary.manifest['totals']}")
    if args.keep or args.out is not None:
        print(f"kept: {base}")
    else:
        shutil.rmtree(base, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
