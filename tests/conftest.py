"""Shared fixtures: services started as processes, the way a user starts them.

Every process is started in its own session (process group) and killed, with its
children, when the test ends. Services talk only to 127.0.0.1, on free ports, with
multicast scouting off (the skillbus default).
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

import skillbus  # noqa: F401  before numpy: pins the floating point (skillbus.fpenv)
from skillbus import harness
from skillbus.harness import free_port

__all__ = ["ROOT", "Services", "free_port", "wait_for"]

ROOT = Path(__file__).resolve().parents[1]


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    """Poll ``predicate`` until it returns a truthy value; fail the test after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Services(harness.Services):
    """The test's services (skillbus.harness): logs and ready files in its tmp_path, which
    is also the services' working folder; ``cli`` runs from the checkout.

    ``router()``, ``worker(name, n=..)`` and ``recorder(db, ...)`` return once the service
    wrote its ready file (a clear error with the end of its log otherwise); ``start``,
    ``learner`` and ``cli`` do not wait; ``cleanup()`` stops every process started.
    """

    def __init__(self, tmp_path: Path) -> None:
        super().__init__(tmp_path, cli_cwd=ROOT)
        self.tmp_path = tmp_path


@pytest.fixture
def services(tmp_path):
    s = Services(tmp_path)
    try:
        yield s
    finally:
        s.cleanup()
