"""Import layering of the ``labelgen`` package: no import cycles, and no module imports upwards.

The layers (also in docs/design.md, "Layers"; a test keeps both in step): a module may import
modules of its own level or below, never above. Levels are assigned by exact module name (relative
to ``labelgen``) or by a ``package.*`` pattern; an exact name wins over a pattern. A new module
must be given a level here (and in docs/design.md) before the test passes.

The analysis is static (``ast`` over ``labelgen/**/*.py``) and counts module-level and
function-level imports alike (a lazy import still ties the two modules together); imports under
``if TYPE_CHECKING:`` are not counted (they never run). Importing ``a.b.c`` also runs the
``a.b`` package, so a package may not sit above any of its modules.
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "labelgen"
DESIGN = REPO / "docs" / "design.md"

# level -> modules (names relative to ``labelgen``; "" is the package itself, ``x.*`` a pattern)
LAYERS: dict[int, list[str]] = {
    0: ["", "errors", "types", "faults", "text"],
    1: [
        "_kernels",
        "geometry",
        "thresholds",
        "manifests",
        "manifests.schema",
        "manifests.codec",
        "manifests.sparse_codec",
        "resample",
        "selfmask",
        "rowfilter",
        "storage",
    ],
    2: ["config", "adapters", "adapters.*"],
    3: ["depth", "depth.*", "align"],
    4: ["filters", "filters.rules", "filters.metrics"],
    5: ["manifests.*"],
    6: ["pipeline", "scene_task", "rejudge", "filters.calibrate"],
    7: ["executors", "ray_executor", "build", "upgrade"],
    8: ["reader", "torch", "audit", "audit.*", "cli_errors", "filters.cli"],
    9: ["cli", "synthetic", "synthetic.*"],
}
LAYER_NAMES = {
    0: "leaves",
    1: "pure helpers and the on-disk formats",
    2: "configuration and datasets",
    3: "depth models and alignment",
    4: "filters",
    5: "shards, verdicts and manifests",
    6: "one scene (pipeline) and re-judging",
    7: "builds (executors)",
    8: "readers and audits",
    9: "command line and synthetic world",
}

# Known violations (importer, imported), being fixed elsewhere. Each entry must still be a real
# violation (the test fails on a stale entry, so the list only shrinks); never add to it.
KNOWN: set[tuple[str, str]] = set()  # no exceptions: every import follows the layers


@dataclass(frozen=True)
class Import:
    importer: str  # module name, e.g. "labelgen.config"
    imported: str  # module name
    file: str  # path relative to the repo
    line: int
    lazy: bool  # inside a function

    def where(self) -> str:
        return f"{self.file}:{self.line}" + (" (inside a function)" if self.lazy else "")


def module_files() -> dict[str, Path]:
    mods = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


class _Collector(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool, mods: dict[str, Path], file: str) -> None:
        self.module, self.is_package, self.mods, self.file = module, is_package, mods, file
        self.depth = 0
        self.found: list[Import] = []

    def _owner(self, name: str) -> str | None:
        """The labelgen module that ``name`` (a module or an attribute path) lives in."""
        while name and name not in self.mods:
            name = name.rpartition(".")[0]
        return name or None

    def _add(self, target: str | None, node: ast.AST) -> None:
        if target and target != self.module:
            self.found.append(Import(self.module, target, self.file, node.lineno, self.depth > 0))

    def visit_FunctionDef(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_AsyncFunctionDef = visit_FunctionDef
    visit_Lambda = visit_FunctionDef

    def visit_If(self, node: ast.If) -> None:
        if _is_type_checking(node.test):
            for child in node.orelse:
                self.visit(child)
            return
        self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            if alias.name == "labelgen" or alias.name.startswith("labelgen."):
                self._add(self._owner(alias.name), node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = node.module or ""
        if node.level:
            package = self.module.split(".") if self.is_package else self.module.split(".")[:-1]
            package = package[: len(package) - node.level + 1]
            base = ".".join(package + ([base] if base else []))
        if not (base == "labelgen" or base.startswith("labelgen.")):
            return
        for alias in node.names:
            full = f"{base}.{alias.name}"
            # ``from labelgen.x import y``: y is a submodule, or an attribute of labelgen.x
            self._add(full if full in self.mods else self._owner(base), node)


def collect_imports() -> list[Import]:
    mods = module_files()
    found: list[Import] = []
    for name, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        c = _Collector(name, path.name == "__init__.py", mods, str(path.relative_to(REPO)))
        c.visit(tree)
        found.extend(c.found)
    return found


def level_of(module: str) -> int | None:
    rel = module.removeprefix("labelgen").removeprefix(".")
    best: tuple[int, int] | None = None  # (specificity, level)
    for level, names in LAYERS.items():
        for entry in names:
            if entry == rel:
                return level
            if entry.endswith(".*"):
                prefix = entry[:-2]
                if rel.startswith(prefix + ".") and (best is None or len(prefix) > best[0]):
                    best = (len(prefix), level)
    return None if best is None else best[1]


def _short(module: str) -> str:
    return module.removeprefix("labelgen.") if module != "labelgen" else "labelgen (package)"


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_level():
    missing = sorted(_short(m) for m in module_files() if level_of(m) is None)
    assert not missing, (
        f"give these modules a level in LAYERS (tests/test_layers.py) and in docs/design.md: {', '.join(missing)}"
    )


def test_no_import_cycles():
    edges: dict[str, set[str]] = {}
    lines: dict[tuple[str, str], Import] = {}
    for imp in collect_imports():
        if (imp.importer, imp.imported) in KNOWN:
            continue
        edges.setdefault(imp.importer, set()).add(imp.imported)
        lines.setdefault((imp.importer, imp.imported), imp)
    problems = []
    for comp in _cycles(edges):
        members = set(comp)
        inside = sorted(
            f"  {lines[(a, b)].where()}: {_short(a)} imports {_short(b)}"
            for a in comp
            for b in edges.get(a, ())
            if b in members
        )
        problems.append(f"import cycle among {', '.join(_short(m) for m in comp)}:\n" + "\n".join(inside))
    assert not problems, "\n".join(problems)


def test_no_module_imports_a_higher_layer():
    problems = []
    for imp in collect_imports():
        a, b = level_of(imp.importer), level_of(imp.imported)
        if a is None or b is None or b <= a or (imp.importer, imp.imported) in KNOWN:
            continue
        problems.append(
            f"  {imp.where()}: {_short(imp.importer)} (level {a}) imports {_short(imp.imported)} (level {b})"
        )
    for module in module_files():
        parent = module.rpartition(".")[0]
        lp, lm = level_of(parent), level_of(module)
        if parent and lp is not None and lm is not None and lp > lm:
            problems.append(
                f"  package {_short(parent)} (level {lp}) sits above its module {_short(module)} (level {lm}); "
                "importing the module runs the package"
            )
    assert not problems, "upward imports (a module may import only its own level or below):\n" + "\n".join(
        sorted(set(problems))
    )


def test_known_violations_are_still_violations():
    """So the allow-list only shrinks: a fixed violation must leave KNOWN."""
    edges = {(i.importer, i.imported) for i in collect_imports()}
    stale = []
    for a, b in sorted(KNOWN):
        la, lb = level_of(a), level_of(b)
        if (a, b) not in edges:
            stale.append(f"{a} no longer imports {b}")
        elif la is not None and lb is not None and lb <= la and (b, a) not in edges:
            stale.append(f"{a} -> {b} is neither upward nor part of a two-module cycle any more")
    assert not stale, "delete these from KNOWN in tests/test_layers.py: " + "; ".join(stale)


def test_the_layer_table_in_docs_design_md_matches():
    text = DESIGN.read_text(encoding="utf-8")
    m = re.search(r"<!-- layers:begin -->(.*?)<!-- layers:end -->", text, re.S)
    assert m, f"{DESIGN}: no layer table between <!-- layers:begin --> and <!-- layers:end -->"
    documented: dict[int, list[str]] = {}
    for row in m.group(1).splitlines():
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        if len(cells) >= 3 and cells[0].isdigit():
            documented[int(cells[0])] = [n.strip("` ") for n in cells[2].split(",") if n.strip()]
    expected = {level: [n or "labelgen" for n in names] for level, names in LAYERS.items()}
    rows = "\n".join(
        f"| {level} | {LAYER_NAMES[level]} | {', '.join(f'`{n}`' for n in names)} |"
        for level, names in expected.items()
    )
    assert documented == expected, (
        f"{DESIGN}: the layer table differs from tests/test_layers.py; it should read:\n{rows}"
    )


def test_the_analysis_sees_lazy_and_relative_imports(tmp_path):
    # a self-check of the collector on a made-up module tree
    mods = {"labelgen": Path("x"), "labelgen.a": Path("x"), "labelgen.b": Path("x"), "labelgen.b.c": Path("x")}
    src = (
        "from typing import TYPE_CHECKING\n"
        "from labelgen.a import thing\n"
        "if TYPE_CHECKING:\n    from labelgen.b import c\n"
        "def f():\n    from .. import a\n    import labelgen.b.c\n"
    )
    c = _Collector("labelgen.b", True, mods, "labelgen/b/__init__.py")
    c.visit(ast.parse(src))
    assert [(i.imported, i.line, i.lazy) for i in c.found] == [
        ("labelgen.a", 2, False),
        ("labelgen.a", 6, True),
        ("labelgen.b.c", 7, True),
    ]
    assert _cycles({"a": {"b"}, "b": {"a", "c"}, "c": set()}) == [["a", "b"]]


@pytest.mark.parametrize("module", sorted(module_files()))
def test_every_module_imports(module):
    importlib.import_module(module)


def test_every_module_imports_first_in_a_fresh_interpreter():
    """Each module imported first (nothing of labelgen loaded but the leaves, which import nothing
    of labelgen and so cannot be part of a cycle): a cycle that only bites in some import order
    shows up here as an ImportError."""
    importers = {i.importer for i in collect_imports()}
    keep = sorted(m for m in module_files() if m not in importers and m != "labelgen")
    script = (
        "import importlib, sys\n"
        f"mods = {sorted(module_files())!r}\n"
        f"keep = set({keep!r})\n"
        "bad = []\n"
        "for m in mods:\n"
        "    for k in [k for k in sys.modules if (k == 'labelgen' or k.startswith('labelgen.')) and k not in keep]:\n"
        "        del sys.modules[k]\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except Exception as e:\n"
        "        bad.append(f'{m}: {type(e).__name__}: {e}')\n"
        "print('\\n'.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert proc.returncode == 0, f"modules that fail when imported first:\n{proc.stdout}{proc.stderr[-2000:]}"
