"""Helpers shared by the test modules (not a test module itself)."""

from __future__ import annotations

import time


def wait_for(predicate, what: str = "condition", timeout: float = 60.0,
             interval: float = 0.02):
    """Poll ``predicate`` until it returns something truthy (returned) or fail after
    ``timeout`` s naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
