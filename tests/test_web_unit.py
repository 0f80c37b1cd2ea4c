"""The dashboard's own unit tests (frame parsing, ring buffers, min/max decimation, form
checks) run in Node's test runner; this wraps them so the one test command runs them too."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_dashboard_unit_tests_pass_in_node():
    node = shutil.which("node")
    assert node, "Node.js is needed for the dashboard (npm ci --prefix web) and its tests"
    assert (ROOT / "web" / "node_modules" / "uplot").is_dir(), \
        "web/node_modules is missing: run npm ci --prefix web (part of the test command)"
    proc = subprocess.run([node, "--test", "web/test/"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "# fail 0" in proc.stdout and "# pass" in proc.stdout
