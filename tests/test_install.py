"""The lean core install: what runs without the optional packages, and what the extras declare.

The core commands (demo, build with an ONNX model, audit, verify, calibrate) and ``LabelSet`` run in
a subprocess whose imports of every optional package (torch, scipy, open3d, ray, onnx, ...) fail,
as if they were not installed; the model identity is the same with and without ``onnx``; a feature
that needs an extra says which one. The packaging itself (pyproject.toml, scripts/setup.sh) is
checked too: no optional package in the core dependencies, every third-party module the tests and
benchmarks import declared in an extra, no package hand-listed in the setup script.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.metadata
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from buildkit import nuscenes_build_args

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 only
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
EXTRAS: dict[str, list[str]] = PYPROJECT["project"]["optional-dependencies"]
CORE: list[str] = PYPROJECT["project"]["dependencies"]

# What the core install must run without: the heavy extras and everything only the tests use.
OPTIONAL = (
    "torch",
    "scipy",
    "open3d",
    "ray",
    "onnx",
    "imagecodecs",
    "s3fs",
    "fsspec",
    "datasets",
    "sklearn",
    "moge",
    "utils3d",
    "nuscenes",
)

_BLOCKER = '''
import sys

_BLOCKED = frozenset({names!r})


class _NotInstalled:
    """Meta-path finder: importing a blocked package fails as if it were not installed."""

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in _BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}} (blocked by the lean-install test)", name=name)
        return None


sys.meta_path.insert(0, _NotInstalled())
'''


def _env_without(tmp_path: Path, names: tuple[str, ...]) -> dict[str, str]:
    """Environment whose Python processes (children and their workers too) cannot import ``names``:
    a sitecustomize on PYTHONPATH installs the blocking finder at start-up."""
    site = tmp_path / f"block-{hashlib.sha256(','.join(names).encode()).hexdigest()[:8]}"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(_BLOCKER.format(names=sorted(names)), encoding="utf-8")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(REPO), str(REPO / "tests")] + [env.get("PYTHONPATH", "")])
    env.pop("LABELGEN_CONFIG", None)
    return env


def _python(env: dict[str, str], code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=cwd, capture_output=True, text=True, timeout=600
    )


def _run_labelgen(env: dict[str, str], cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """``labelgen ARGS`` in a subprocess with ``env`` (whatever its exit status)."""
    return subprocess.run(
        [sys.executable, "-c", "import sys; from labelgen.cli import cli; sys.exit(cli())", *args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def _labelgen(env: dict[str, str], cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """``labelgen ARGS`` in a subprocess; asserts it succeeded."""
    proc = _run_labelgen(env, cwd, *args)
    assert proc.returncode == 0, f"labelgen {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def _onnx_model_with_external_data(folder: Path) -> Path:
    """A tiny fixed-size ONNX depth model whose weights live in ``ext.onnx.data`` beside it."""
    pytest.importorskip("torch")
    onnx = pytest.importorskip("onnx")
    from tiny_models import make_onnx_depth_model

    folder.mkdir(parents=True, exist_ok=True)
    inline = make_onnx_depth_model(folder / "inline.onnx")
    out = folder / "ext.onnx"
    onnx.save_model(
        onnx.load(str(inline)), str(out), save_as_external_data=True, location="ext.onnx.data", size_threshold=0
    )
    assert (folder / "ext.onnx.data").stat().st_size > 0
    return out


def test_the_blocking_finder_blocks(tmp_path: Path) -> None:
    env = _env_without(tmp_path, OPTIONAL)
    proc = _python(
        env,
        """
        import importlib
        for name in ("torch", "scipy.optimize", "open3d", "ray", "onnx"):
            try:
                importlib.import_module(name)
            except ImportError:
                continue
            raise SystemExit(f"{name} imported")
        import numpy, pyarrow, cv2, onnxruntime  # the core still imports
        print("blocked")
        """,
        tmp_path,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "blocked", proc.stderr


def test_core_commands_and_labelset_run_without_optional_packages(tmp_path: Path) -> None:
    model = _onnx_model_with_external_data(tmp_path / "model")
    env = _env_without(tmp_path, OPTIONAL)
    demo = tmp_path / "demo"
    _labelgen(env, tmp_path, "demo", "--out", str(demo), "--scenes", "1", "--samples", "1", "--quiet")
    assert (demo / "labels" / "manifest.json").is_file()

    out = tmp_path / "onnx-labels"
    proc = _labelgen(env, tmp_path, *nuscenes_build_args(demo / "world", out, model=str(model)))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["images"] == 6 and "external_data" in manifest["model"], proc.stderr

    _labelgen(env, tmp_path, "audit", str(out))
    assert (out / "audit" / "index.html").is_file()
    proc = _labelgen(env, tmp_path, "verify", str(out))
    assert "OK" in proc.stdout
    proc = _labelgen(
        env, tmp_path, "calibrate", str(demo / "labels"), "--drop", "all=10%", "--out", str(tmp_path / "c.toml")
    )
    assert (tmp_path / "c.toml").is_file()

    # A TorchScript model without torch: one error line naming the extra, not a traceback.
    (tmp_path / "m.pt").write_bytes(b"never loaded")
    args = nuscenes_build_args(demo / "world", tmp_path / "ts-labels", model=f"torchscript:{tmp_path / 'm.pt'}")
    proc = _run_labelgen(env, tmp_path, *args)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "labelgen: error: the TorchScript backend" in proc.stderr and "pip install 'labelgen[torch]'" in proc.stderr

    proc = _python(
        env,
        f"""
        import sys
        from labelgen.reader import LabelSet
        labels = LabelSet({str(demo / "labels")!r})
        rows = [r for r in labels.rows() if r["error"] is None]
        depth = labels.decode_depth(rows[0])
        points = labels.point_map(rows[0])
        assert depth.ndim == 2 and points.shape == (*depth.shape, 3), (depth.shape, points.shape)
        assert "torch" not in sys.modules and "scipy" not in sys.modules
        print(len(rows))
        """,
        tmp_path,
    )
    assert proc.returncode == 0 and int(proc.stdout.strip()) == 6, proc.stderr


def test_model_fingerprint_is_the_same_with_and_without_onnx(tmp_path: Path) -> None:
    from labelgen.depth import model_fingerprint

    model = _onnx_model_with_external_data(tmp_path)
    with_onnx = model_fingerprint(str(model))
    data = (tmp_path / "ext.onnx.data").read_bytes()
    assert with_onnx["external_data"] == {"ext.onnx.data": hashlib.sha256(data).hexdigest()}
    code = f"""
        import json
        from labelgen.depth import model_fingerprint
        print(json.dumps(model_fingerprint({str(model)!r})))
        """
    blocked = _python(
        _env_without(tmp_path, ("onnx",)), code + "import sys; assert 'onnx' not in sys.modules\n", tmp_path
    )
    assert blocked.returncode == 0, blocked.stderr
    assert json.loads(blocked.stdout) == with_onnx
    # Changing the external weights changes the identity (the .onnx file itself is unchanged).
    (tmp_path / "ext.onnx.data").write_bytes(data[:-4] + bytes(4))
    assert model_fingerprint(str(model))["external_data"] != with_onnx["external_data"]
    assert model_fingerprint(str(model))["sha256"] == with_onnx["sha256"]


def test_external_data_reader_agrees_with_onnx_on_every_kind_of_tensor(tmp_path: Path) -> None:
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper
    from onnx.external_data_helper import _get_all_tensors, convert_model_to_external_data, uses_external_data

    from labelgen.depth.spec import ModelLoadError, onnx_external_data_locations

    def onnx_listing(path: Path) -> list[str]:
        proto = onnx.load(str(path), load_external_data=False)
        return sorted(
            {
                e.value
                for t in _get_all_tensors(proto)
                if uses_external_data(t)
                for e in t.external_data
                if e.key == "location"
            }
        )

    # An initializer, a Constant node's tensor attribute and an initializer inside an If subgraph.
    def vi(name: str, dtype: int = TensorProto.FLOAT, shape: list[int] | None = None):
        return helper.make_tensor_value_info(name, dtype, [8, 8] if shape is None else shape)

    const = helper.make_node("Constant", [], ["c"], value=numpy_helper.from_array(np.ones((8, 8), np.float32), "c_val"))
    then_g = helper.make_graph(
        [helper.make_node("Add", ["sub_w", "w"], ["o1"])],
        "then",
        [],
        [vi("o1")],
        initializer=[numpy_helper.from_array(np.full((8, 8), 2, np.float32), "sub_w")],
    )
    else_g = helper.make_graph([helper.make_node("Identity", ["c"], ["o2"])], "else", [], [vi("o2")])
    graph = helper.make_graph(
        [const, helper.make_node("If", ["cond"], ["y"], then_branch=then_g, else_branch=else_g)],
        "g",
        [vi("cond", TensorProto.BOOL, [])],
        [vi("y")],
        initializer=[numpy_helper.from_array(np.arange(64, dtype=np.float32).reshape(8, 8), "w")],
    )
    proto = helper.make_model(graph)
    convert_model_to_external_data(proto, all_tensors_to_one_file=False, size_threshold=0, convert_attribute=True)
    path = tmp_path / "nested.onnx"
    onnx.save_model(proto, str(path))
    assert onnx_external_data_locations(path) == onnx_listing(path) == ["c_val", "sub_w", "w"]

    inline = tmp_path / "inline.onnx"
    onnx.save_model(helper.make_model(graph), str(inline))
    assert onnx_external_data_locations(inline) == onnx_listing(inline) == []

    for bad in (b"", b"\x0a\xff\xff\xff\x0f", b"\x3b\x01"):  # empty, a field past the end, a group
        (tmp_path / "bad.onnx").write_bytes(bad)
        with pytest.raises(ModelLoadError, match="bad.onnx: not a readable ONNX model"):
            onnx_external_data_locations(tmp_path / "bad.onnx")


def test_features_that_need_torch_name_the_extra(tmp_path: Path) -> None:
    env = _env_without(tmp_path, ("torch",))
    (tmp_path / "m.pt").write_bytes(b"not loaded")
    proc = _python(
        env,
        f"""
        from labelgen.errors import MissingExtraError
        messages = []
        try:
            import labelgen.torch
        except MissingExtraError as e:
            assert isinstance(e, ImportError)
            messages.append(str(e))
        from labelgen.depth import load_model
        for model in ("torchscript:{tmp_path / "m.pt"}",):
            try:
                load_model(model, device="cpu")
            except MissingExtraError as e:
                messages.append(str(e))
        from labelgen.depth.moge import MoGeModel
        try:
            MoGeModel.from_module(object(), "m.pt", device="cpu")
        except MissingExtraError as e:
            messages.append(str(e))
        print("\\n".join(messages))
        """,
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 3, proc.stdout
    assert lines[0].startswith("labelgen.torch")
    assert lines[1].startswith("the TorchScript backend")
    for line in lines:
        assert "needs torch, which is not installed" in line and "pip install 'labelgen[torch]'" in line


def test_numpy_roe_reference_equals_the_linear_program() -> None:
    linprog = pytest.importorskip("scipy.optimize").linprog
    from labelgen.synthetic.selfcheck import roe_reference

    def lp(d: np.ndarray, lid: np.ndarray) -> tuple[float, float]:
        n = len(d)
        A = np.block([[d[:, None], np.ones((n, 1)), -np.eye(n)], [-d[:, None], -np.ones((n, 1)), -np.eye(n)]])
        res = linprog(
            np.concatenate([[0.0, 0.0], 1.0 / lid]),
            A_ub=A,
            b_ub=np.concatenate([lid, -lid]),
            bounds=[(None, None)] * 2 + [(0, None)] * n,
            method="highs",
        )
        assert res.success
        return float(res.x[0]), float(res.x[1])

    rng = np.random.default_rng(5)
    for trial in range(12):
        n = int(rng.integers(3, 300))
        lid = rng.uniform(2.0, 60.0, n)
        d = (lid - rng.uniform(-1, 1)) / rng.uniform(0.7, 1.4) * np.exp(rng.normal(0, 0.2, n))
        d[rng.random(n) < 0.3] *= rng.uniform(0.3, 3.0)
        if trial % 3 == 0:
            d = np.round(d)  # ties in d
        s, t = roe_reference(d, lid)
        s_lp, t_lp = lp(d, lid)
        obj, obj_lp = (float(np.sum(np.abs(a * d + b - lid) / lid)) for a, b in ((s, t), (s_lp, t_lp)))
        assert obj == pytest.approx(obj_lp, rel=1e-9, abs=1e-12)
    # An exact affine relation is recovered exactly; constant d has no scale: s = 0 and t is the
    # 1/l-weighted median of l (weights 1, 0.5, 0.1: the first value already holds half of them).
    lid = rng.uniform(2.0, 60.0, 50)
    assert roe_reference((lid - 0.5) / 1.1, lid) == pytest.approx((1.1, 0.5), rel=1e-9)
    assert roe_reference(np.ones(3), np.array([1.0, 2.0, 10.0])) == (0.0, 1.0)


# --- the packaging ----------------------------------------------------------------------------------


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement.strip(), maxsplit=1)[0].lower().replace("_", "-")


def test_core_dependencies_leave_the_heavy_packages_to_extras() -> None:
    core = {_name(r) for r in CORE}
    assert not core & {"torch", "scipy", "open3d", "ray", "onnx", "s3fs", "fsspec", "datasets", "imagecodecs"}
    assert {_name(r) for r in EXTRAS["torch"]} == {"torch"}
    assert {_name(r) for r in EXTRAS["viz"]} == {"open3d"}
    assert {_name(r) for r in EXTRAS["ray"]} == {"ray"}
    assert "s3fs" in {_name(r) for r in EXTRAS["remote"]}
    assert "datasets" in {_name(r) for r in EXTRAS["hf"]}
    for extra in ("test", "reference"):
        loose = [r for r in EXTRAS[extra] if "==" not in r]
        assert not loose, f"the {extra} extra pins every package with ==, these are not: {loose}"


def _third_party_imports(folder: Path) -> set[str]:
    local = {p.stem for p in folder.glob("*.py")} | {"labelgen", "tests", "bench"}
    found: set[str] = set()
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found.update(a.name.partition(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.partition(".")[0])
            elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "importorskip" and node.args:
                arg = node.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    found.add(arg.value.partition(".")[0])
    return {m for m in found if m not in sys.stdlib_module_names and m not in local and m != "__future__"}


def test_every_package_the_tests_and_benchmarks_import_is_declared() -> None:
    declared = {_name(r) for r in CORE}
    for reqs in EXTRAS.values():
        declared |= {_name(r) for r in reqs if not _name(r).startswith("labelgen")}
    dists = importlib.metadata.packages_distributions()
    modules = _third_party_imports(REPO / "tests") | _third_party_imports(REPO / "bench")
    missing = {}
    for module in sorted(modules):
        names = {d.lower().replace("_", "-") for d in dists.get(module, [])}
        if not names:
            continue  # not installed here: a test that imports it skips (importorskip)
        if not names & declared:
            missing[module] = sorted(names)
    assert not missing, f"imported by tests/ or bench/ but declared in no extra of pyproject.toml: {missing}"


def test_setup_script_installs_extras_not_hand_lists() -> None:
    text = (REPO / "scripts" / "setup.sh").read_text(encoding="utf-8")
    script = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    assert 'install -e ".[dev]"' in script
    assert '["reference"]' in script and "--no-deps" in script
    for req in EXTRAS["reference"] + EXTRAS["test"]:
        assert _name(req) not in script.lower(), f"{_name(req)} is hand-listed in scripts/setup.sh"
    dev = EXTRAS["dev"]
    assert len(dev) == 1 and _name(dev[0]) == "labelgen"
    named = set(re.search(r"\[(.*)\]", dev[0]).group(1).split(","))
    assert named == set(EXTRAS) - {"dev", "reference"}


@pytest.mark.slow
def test_core_install_in_a_fresh_venv_has_no_optional_package_and_runs_the_demo(tmp_path: Path) -> None:
    """``pip install .`` into a new virtual environment (packages from the configured index)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    proc = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", str(REPO)],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    installed = {d.metadata["Name"].lower() for d in importlib.metadata.distributions(path=[str(_site(py))])}
    assert "labelgen" in installed
    assert not installed & {"torch", "scipy", "open3d", "ray", "onnx"}, sorted(installed)
    demo = subprocess.run(
        [str(venv / "bin" / "labelgen"), "demo", "--out", str(tmp_path / "demo"), "--scenes", "1", "--samples", "1"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert demo.returncode == 0, demo.stderr[-4000:]
    verify = subprocess.run(
        [str(venv / "bin" / "labelgen"), "verify", str(tmp_path / "demo" / "labels")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert verify.returncode == 0 and "OK" in verify.stdout, verify.stderr


def _site(py: Path) -> Path:
    out = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    )
    return Path(out.stdout.strip())
