"""The package layout: imports run downward only (server -> rig_emulator -> estimator_core),
no circle of module-level imports, and whatever walks the kernel sources covers subpackages."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from estimator_core import _jit

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("estimator_core", "rig_emulator", "server")  # each may import only those before it


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYERS:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def _imports(path: Path, module: str, top_level_only: bool) -> set[str]:
    """Project modules that ``module`` imports (absolute and relative imports resolved)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # `from pkg import module`
    return {m for m in found if m.split(".")[0] in LAYERS}


def test_imports_run_downward_only():
    mods = _modules()
    upward = []
    for name, path in mods.items():
        layer = LAYERS.index(name.split(".")[0])
        for imp in _imports(path, name, top_level_only=False):
            if LAYERS.index(imp.split(".")[0]) > layer:
                upward.append(f"{name} imports {imp}")
    assert not upward, "imports against the layers (server -> rig_emulator -> estimator_core):\n" \
        + "\n".join(upward)


def test_no_circle_of_module_level_imports():
    mods = _modules()
    graph = {name: {m for m in _imports(path, name, top_level_only=True) if m in mods}
             for name, path in mods.items()}
    # a package's __init__ importing its own modules is how re-exports work; not a circle
    for name in graph:
        graph[name] = {m for m in graph[name] if not (m.startswith(name + ".")
                                                      and mods[name].name == "__init__.py")}
    state: dict[str, int] = {}
    circle: list[str] = []

    def visit(node: str, trail: list[str]) -> bool:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circle.extend(trail[trail.index(nxt):] + [node, nxt] if nxt in trail
                              else [node, nxt])
                return True
            if state.get(nxt) is None and visit(nxt, trail + [node]):
                return True
        state[node] = 2
        return False

    for name in sorted(graph):
        if state.get(name) is None and visit(name, []):
            break
    assert not circle, "module-level import circle: " + " -> ".join(circle)


def test_kernel_sources_cover_the_subpackages():
    names = {p.relative_to(ROOT).as_posix() for p in _jit.kernel_sources()}
    for sub in ("estimator_core/estimation/dae_ukf.py", "estimator_core/control/controller.py",
                "estimator_core/model/dynamics.py", "rig_emulator/plant/kernels.py",
                "rig_emulator/loop/closedloop.py"):
        assert sub in names
    walked = {p.relative_to(ROOT).as_posix() for pkg in ("estimator_core", "rig_emulator")
              for p in (ROOT / pkg).rglob("*.py")}
    assert names == walked


def test_an_edit_or_a_move_in_a_subpackage_changes_the_cache_key(tmp_path, monkeypatch):
    for pkg in ("estimator_core", "rig_emulator"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(_jit, "_ROOT", tmp_path)
    before = _jit.source_hash()
    assert before == _jit.source_hash()
    kernel = tmp_path / "estimator_core" / "estimation" / "dae_ukf.py"
    text = kernel.read_text()
    kernel.write_text(text + "\n# an edit\n")
    edited = _jit.source_hash()
    assert edited != before
    kernel.write_text(text)
    assert _jit.source_hash() == before
    (tmp_path / "rig_emulator" / "plant" / "sensors.py").rename(
        tmp_path / "rig_emulator" / "loop" / "sensors.py")
    assert _jit.source_hash() != before


def test_the_installed_package_list_holds_every_subpackage(tmp_path):
    """setuptools' package discovery, as pip runs it, finds every folder with an __init__.py."""
    from setuptools import find_packages

    found = set(find_packages(str(ROOT), include=["estimator_core*", "rig_emulator*", "server*"]))
    expected = {".".join(p.parent.relative_to(ROOT).parts) for pkg in LAYERS
                for p in (ROOT / pkg).rglob("__init__.py")}
    assert expected <= found
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'include = ["estimator_core*", "rig_emulator*", "server*"]' in pyproject


@pytest.mark.parametrize("module", ["estimator_core.params", "estimator_core.tunables",
                                    "server.api_models", "server.protocol", "server.channels",
                                    "server.ws", "server.cli_results", "server.settings"])
def test_web_side_modules_load_without_numba(module):
    """What the web process needs to check a request, speak to the loop and stream telemetry
    loads no numba (the kernels' compile and cache load stay in the loop process)."""
    code = f"import sys, {module}; assert 'numba' not in sys.modules, sorted(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
