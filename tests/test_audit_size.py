"""Size of the audit report: WebP pictures keep a report with 100 pictured rows under 10 MB."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import copy_build

from labelgen.audit.report import run_audit

LIMIT = 10 * 2**20  # bytes: a report with 100 pictured rows (four panels each) stays below this


def _sizes(audit: Path) -> tuple[int, int, int]:
    """(bytes of the whole report folder, bytes of the rows' pictures, number of pictured rows)."""
    total = sum(p.stat().st_size for p in audit.rglob("*") if p.is_file())
    pics = list((audit / "img").glob("row*_*"))
    rows = {p.name.split("_")[0] for p in pics}
    return total, sum(p.stat().st_size for p in pics), len(rows)


def _check_webp(audit: Path) -> None:
    pics = list((audit / "img").glob("row*_*"))
    assert pics and all(p.suffix == ".webp" for p in pics)
    for p in pics:
        head = p.read_bytes()[:12]
        assert head[:4] == b"RIFF" and head[8:12] == b"WEBP", p


def test_pictures_are_webp_and_100_rows_of_them_fit_in_10_mb(injected_demo_build, tmp_path):
    """Every row of the 18-image demo build (480 x 270 px) pictured: the per-row bytes, times 100, plus
    the rest of the report stay under the limit (the slow test below builds 100 rows for real)."""
    out = copy_build(injected_demo_build, tmp_path / "labels")
    run_audit(out, examples=3, progress=False, pictures_rejected=100, pictures_accepted=100)
    audit = out / "audit"
    total, pics, n = _sizes(audit)
    assert n == 18  # every row
    _check_webp(audit)
    per_row = pics / n
    assert per_row < 80_000, f"{per_row:.0f} bytes of pictures per row"
    assert (total - pics) + 100 * per_row < LIMIT
    assert not list((audit / "img").glob("row*.png")) and not list((audit / "img").glob("ex_*"))


@pytest.mark.slow
def test_a_report_with_100_pictured_rows_is_under_10_mb(tmp_path):
    from labelgen.cli import cli
    from labelgen.synthetic import generate_world

    root = generate_world(tmp_path, scenes=1, samples=17, seed=1, inject=True, sweeps_between=1).root
    out = tmp_path / "labels"
    args = ["build", "--dataset", "nuscenes", "--root", str(root), "--dataset-version", "v1.0-mini", "--model", "sim"]
    result = CliRunner().invoke(cli, [*args, "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    run_audit(out, examples=3, progress=False, pictures_rejected=100, pictures_accepted=100)
    total, _, n = _sizes(out / "audit")
    assert n == 102
    _check_webp(out / "audit")
    assert total < LIMIT, f"{total / 2**20:.1f} MiB for {n} pictured rows"
