"""The README's two set-up commands are the ones CI and users run: `.ci/run` must run exactly
the README's test command, and the main job must serve the dashboard."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _setup_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    setup = text.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    return [b.strip() for b in re.findall(r"```sh\n(.*?)```", setup, flags=re.S)]


def test_readme_has_two_setup_commands_and_ci_runs_the_test_one():
    main, tests = _setup_commands()
    assert "\n" not in main and "\n" not in tests  # one command each
    assert main.endswith("flexrig serve") and "npm ci --prefix web" in main
    assert "pytest" in tests and "scripts/install-chromium" in tests
    ci_lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()
                if ln.strip() and not ln.lstrip().startswith("#")]
    assert ci_lines[-1] == tests
