"""README.md "Train from the labels": its Python block runs as written against a small build
(only the demo folder's path is replaced by the fixture's)."""

from __future__ import annotations

import re
import runpy
from pathlib import Path

import pytest
from buildkit import nuscenes_build_args
from click.testing import CliRunner

from labelgen.cli import cli

README = Path(__file__).resolve().parents[1] / "README.md"
DEMO_LABELS = "/tmp/demo/labels"


def quickstart() -> str:
    text = README.read_text()
    section = text.split("\n## Train from the labels\n", 1)
    assert len(section) == 2, "README.md has no '## Train from the labels' section"
    body = section[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", body, flags=re.S)
    assert len(blocks) == 1, "the section should hold one ```python block"
    return blocks[0]


def test_the_quickstart_is_about_ten_lines_and_uses_the_demo_folder():
    code = quickstart()
    lines = [line for line in code.splitlines() if line.strip()]
    assert len(lines) <= 12
    assert DEMO_LABELS in code


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    from labelgen.synthetic import generate_world

    base = tmp_path_factory.mktemp("quickstart")
    world = generate_world(base, scenes=1, samples=2, seed=2, width=64, height=36).root
    out = base / "labels"
    result = CliRunner().invoke(cli, nuscenes_build_args(world, out))
    assert result.exit_code == 0, result.output
    return out


def test_the_quickstart_runs(built, tmp_path):
    script = tmp_path / "quickstart.py"
    script.write_text(quickstart().replace(DEMO_LABELS, str(built)))
    namespace = runpy.run_path(str(script), run_name="__main__")
    images, points, valid = namespace["images"], namespace["points"], namespace["valid"]
    assert images.ndim == 5 and images.shape[2] == 3 and images.shape[-1] == 512  # (T, V, 3, H, 512)
    assert points.shape == (*valid.shape, 3) and valid.any()
    assert images.shape[0] * images.shape[1] <= 48
    assert namespace["xyz"].shape[-1] == 3
