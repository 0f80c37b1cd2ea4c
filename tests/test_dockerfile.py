"""The Dockerfile cannot be built here (no Docker engine), so its install steps run in a clean
virtual environment instead: the files it copies, the commands between its "install steps"
markers, then the installed `flexrig` must start. Also the image's promises: python 3.11 slim,
a non-root user, ports 8000 and 8080, `flexrig serve --host 0.0.0.0` (which requires a token)."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "Dockerfile"


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments kept as ('#', text)."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in DOCKERFILE.read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            if line:
                out.append(("#", line[1:].strip()))
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        word, _, rest = full.partition(" ")
        out.append((word.upper(), rest.strip()))
    return out


def _stages() -> list[list[tuple[str, str]]]:
    stages: list[list[tuple[str, str]]] = []
    for ins in _instructions():
        if ins[0] == "FROM":
            stages.append([])
        if stages:
            stages[-1].append(ins)
    return stages


def test_image_promises():
    stages = _stages()
    final = stages[-1]
    base = final[0][1].split()[0]
    assert base == "python:3.11-slim", base
    users = [a for w, a in final if w == "USER"]
    assert users and users[-1] not in ("root", "0"), users
    exposed = {p for w, a in final if w == "EXPOSE" for p in a.split()}
    assert {"8000", "8080"} <= exposed
    cmd = [a for w, a in final if w == "CMD"][-1]
    assert cmd.startswith("[")
    import json

    argv = json.loads(cmd)
    assert argv[:2] == ["flexrig", "serve"] and argv[argv.index("--host") + 1] == "0.0.0.0"
    assert "FLEXRIG_TOKEN" in DOCKERFILE.read_text()
    # what the stages copy from the build context exists
    for stage in stages:
        for w, a in stage:
            if w == "COPY" and "--from=" not in a:
                *sources, _ = shlex.split(a)
                for src in sources:
                    assert (ROOT / src).exists(), f"Dockerfile copies {src}, which is missing"


def _install_steps(stage: list[tuple[str, str]], label: str) -> list[tuple[str, str]]:
    """(workdir, command) of the RUN lines between '# install steps (label)' markers."""
    steps, inside, workdir = [], False, "/"
    for w, a in stage:
        if w == "WORKDIR":
            workdir = a
        elif w == "#" and a == f"install steps ({label})":
            inside = True
        elif w == "#" and a == f"end install steps ({label})":
            inside = False
        elif w == "RUN" and inside:
            steps.append((workdir, a))
    assert steps, f"no install steps ({label}) in the Dockerfile"
    return steps


def _copy_context(stage, app: Path) -> None:
    """The stage's COPY instructions from the build context (this checkout) into ``app``
    (which stands for /app)."""
    workdir = "/app"
    for w, a in stage:
        if w == "WORKDIR":
            workdir = a
        if w != "COPY" or "--from=" in a:
            continue
        *sources, dest = shlex.split(a)
        target = _local(str(Path(workdir) / dest), app, make=False)
        into_dir = dest.endswith("/") or dest in (".", "./") or len(sources) > 1
        for src in sources:
            s = ROOT / src
            if s.is_dir():
                shutil.copytree(s, target, dirs_exist_ok=True,
                                ignore=shutil.ignore_patterns("__pycache__", "node_modules"))
            else:
                d = target / s.name if into_dir else target
                d.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(s, d)


def _run(cmd: str, cwd: Path, env: dict, timeout: float = 900) -> None:
    proc = subprocess.run(["sh", "-c", cmd], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, (f"install step failed: {cmd}\nstdout:\n{proc.stdout[-3000:]}"
                                  f"\nstderr:\n{proc.stderr[-3000:]}")


def _local(workdir: str, app: Path, make: bool = True) -> Path:
    """The path under ``app`` that stands for an image path under /app."""
    path = Path(os.path.normpath(workdir))
    assert path.is_relative_to("/app"), f"the Dockerfile works outside /app: {workdir}"
    local = app / path.relative_to("/app")
    if make:
        local.mkdir(parents=True, exist_ok=True)
    return local


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}


def test_web_install_steps(tmp_path):
    # the front-end stage on its own: the service stage copies only its result
    web_stage = _stages()[0]
    app = tmp_path / "app"
    app.mkdir()
    _copy_context(web_stage, app)
    for workdir, cmd in _install_steps(web_stage, "web"):
        _run(cmd, _local(workdir, app), _clean_env())
    assert (app / "web" / "node_modules" / "uplot" / "dist").is_dir()


def test_python_install_steps_in_a_clean_venv(tmp_path, monkeypatch):
    # pip byte-compiles every installed module by default: ~40 % of the steps' CPU time here,
    # and irrelevant to whether they work (pip ignores compile failures), so not done here
    monkeypatch.setenv("PIP_NO_COMPILE", "1")  # also for the venv's own pip (ensurepip)
    final = _stages()[-1]
    app = tmp_path / "app"
    app.mkdir()
    _copy_context(final, app)
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, clear=True).create(env_dir)
    bin_dir = env_dir / "bin"
    env = _clean_env()
    env = dict(env, PATH=f"{bin_dir}{os.pathsep}{env['PATH']}", VIRTUAL_ENV=str(env_dir),
               NUMBA_CACHE_DIR=str(tmp_path / "numba_cache"))
    for workdir, cmd in _install_steps(final, "python"):
        _run(cmd, _local(workdir, app), env)
    py = bin_dir / "python"
    assert py.exists() and Path(sys.executable) != py
    # the two start-up checks are independent: run them side by side
    check = subprocess.Popen(
        [str(bin_dir / "flexrig"), "serve", "--help"], cwd=tmp_path, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    imports = subprocess.Popen(
        [str(py), "-c", "import server.app, server.ws, server.viser_view, viser, fastapi, "
         "uvicorn, numba, filterpy; import server.app as a; print(a.__file__)"],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    check_out, check_err = check.communicate(timeout=120)
    imports_out, imports_err = imports.communicate(timeout=300)
    assert check.returncode == 0 and "--viser-port" in check_out, check_err
    assert imports.returncode == 0, imports_err
    assert str(app) in imports_out  # the venv runs the copied tree, not this checkout
