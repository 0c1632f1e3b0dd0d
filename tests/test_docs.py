"""The repository stands alone: nothing in it refers to files or issue numbers it does not hold,
and every relative link of its Markdown pages points at a file that exists.

What the docs need is written into ``docs/`` (``design.md``, ``formats.md``, ``schema.md``,
``scaling.md``); public sources are cited by their full address. Tests may read the small real
dataset samples in the sibling folder ``../shared/data`` (and skip cleanly without them); nothing
else may point there.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
THIS = Path(__file__).resolve().relative_to(REPO).as_posix()

# Planning files that lived outside the repository; their content belongs in docs/ instead.
OUTSIDE_FILES = re.compile(r"\b(?:DESIGN|FORMATS|STYLE|DVGT_FACTS)\.md\b")
ISSUE_REFERENCES = [
    re.compile(r"\bissues?\s*#?\d+", re.IGNORECASE),  # "issue 7", "issue #12", "issues #3"
    re.compile(r"\(#\d+\)"),  # "(#12)"
    re.compile(r"\b(?:PR|pull request)\s*#?\d+", re.IGNORECASE),
    re.compile(r"\b[\w.-]+/[\w.-]+#\d+\b"),  # "owner/repo#12": write the issue's full address instead
]
SHARED_FOLDER = re.compile(r"(?:\.\./|/work/)shared\b|\bshared/data\b")
MARKDOWN_PAGES = ["README.md", "docs/*.md", "bench/*.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def tracked_text_files() -> dict[str, str]:
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True, timeout=60
        ).stdout.decode()
    except (OSError, subprocess.CalledProcessError) as exc:  # not a git checkout (e.g. an sdist)
        pytest.skip(f"cannot list the tracked files ({exc})")
    files = {}
    for rel in filter(None, out.split("\0")):
        path = REPO / rel
        if not path.is_file():
            continue  # deleted in the working tree, not yet committed
        try:
            files[rel] = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # binary
    return files


def _hits(pattern: re.Pattern, files: dict[str, str], skip) -> list[str]:
    hits = []
    for rel, text in sorted(files.items()):
        if skip(rel):
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if pattern.search(line):
                hits.append(f"  {rel}:{number}: {line.strip()[:120]}")
    return hits


def test_nothing_refers_to_planning_files_outside_the_repository():
    hits = _hits(OUTSIDE_FILES, tracked_text_files(), lambda rel: rel == THIS)
    assert not hits, "write what the reader needs into docs/ instead of referring to:\n" + "\n".join(hits)


@pytest.mark.parametrize("pattern", ISSUE_REFERENCES, ids=lambda p: p.pattern)
def test_nothing_refers_to_issue_numbers(pattern):
    hits = _hits(pattern, tracked_text_files(), lambda rel: rel == THIS)
    assert not hits, "say what the issue said, or cite a public issue by its full address:\n" + "\n".join(hits)


def test_only_tests_use_the_shared_sample_folder():
    hits = _hits(SHARED_FOLDER, tracked_text_files(), lambda rel: rel.startswith("tests/"))
    assert not hits, (
        "only tests may read ../shared/data (skipping cleanly without it); elsewhere take a path argument "
        "or LABELGEN_REAL_SAMPLES:\n" + "\n".join(hits)
    )


def _without_code(markdown: str) -> str:
    markdown = re.sub(r"^(```|~~~).*?^\1", "", markdown, flags=re.S | re.M)  # fenced blocks
    return re.sub(r"`[^`\n]*`", "", markdown)  # inline code


def markdown_pages() -> list[Path]:
    pages = {p for pattern in MARKDOWN_PAGES for p in REPO.glob(pattern)}
    return sorted(pages)


@pytest.mark.parametrize("page", markdown_pages(), ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_relative_markdown_link_points_at_a_file_in_the_repository(page):
    broken = []
    for target in LINK.findall(_without_code(page.read_text(encoding="utf-8"))):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue  # a web address or an anchor on this page
        path = (page.parent / target.split("#", 1)[0]).resolve()
        if not path.exists():
            broken.append(f"{target} (no such file)")
        elif REPO not in path.parents and path != REPO:
            broken.append(f"{target} (outside the repository)")
    assert not broken, f"{page.relative_to(REPO)}: broken links: {', '.join(broken)}"


def test_the_readme_links_the_design_and_format_docs():
    links = set(LINK.findall(_without_code((REPO / "README.md").read_text(encoding="utf-8"))))
    assert {"docs/design.md", "docs/formats.md"} <= links


def test_the_link_checker_sees_links_and_ignores_code():
    text = 'see [a](docs/a.md) and ![img](x.png "t")\n```\n[not](code.md)\n```\nand `[nor](this.md)`\n'
    assert LINK.findall(_without_code(text)) == ["docs/a.md", "x.png"]
    assert ISSUE_REFERENCES[0].search("as issue 7 says") and ISSUE_REFERENCES[1].search("fixed (#12)")
    assert not any(p.search("https://github.com/o/r/issues/71 and color:#888") for p in ISSUE_REFERENCES)
