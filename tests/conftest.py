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
from skillbus.testing import harness
from skillbus.testing.harness import free_port

__all__ = ["ROOT", "Services", "free_port", "wait_for"]

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    """Poll ``predicate`` until it returns a truthy value; fail the test after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


# Seconds each slow test file took (pytest --junitxml, 2 processes, 2026-12-17), for the
# order in which `make test` hands whole files to its two processes (--dist loadfile
# --no-loadscope-reorder): longest first, so that no long file starts last and runs
# alone at the end (xdist's default order, by number of tests, put the few long tests
# last: 56 s of one idle core here). Keyed by the file's path in tests/. A file missing
# here counts as quick; a stale number costs time, never a result; a key that names no
# file is refused at collection.
FILE_SECONDS = {
    "test_distributed.py": 194, "bus/test_arms.py": 76, "learn/test_overlap.py": 88, "runs/test_viz_viewers.py": 84,
    "learn/test_resume.py": 78, "bus/test_soak.py": 71, "deploy/test_roles.py": 105, "test_fuzz.py": 64,
    "test_wan.py": 59, "task/test_cartesian.py": 56, "services/test_recorder.py": 54, "runs/test_viz.py": 52,
    "bus/test_trust.py": 43, "learn/test_learning.py": 40, "services/test_robustness.py": 27,
    "learn/test_loop_best.py": 24, "bus/test_access.py": 22, "demos/test_ros2_live.py": 17,
    "bus/test_ready.py": 14, "robot/test_profiles.py": 13, "calib/test_calibrate.py": 28, "test_fpenv.py": 11, "runs/test_export.py": 11,
    "learn/test_ideal_reference.py": 9, "services/test_checker.py": 8, "demos/test_rosbag.py": 9,
    "learn/test_learners_extra.py": 8, "deploy/test_deploy.py": 7, "services/test_robot.py": 100,
    "testing/test_ur_emulator.py": 40, "runs/test_execution.py": 45, "task/test_uncertainty.py": 30,
}


def _file_of(item) -> str:
    """The item's file as FILE_SECONDS names it: its path in tests/."""
    path = Path(item.path).resolve()
    return path.relative_to(TESTS).as_posix() if path.is_relative_to(TESTS) else str(path)


def pytest_collection_modifyitems(config, items):
    stale = sorted(name for name in FILE_SECONDS if not (TESTS / name).is_file())
    if stale:
        raise pytest.UsageError(f"tests/conftest.py: FILE_SECONDS names no such file in tests/: {', '.join(stale)}")
    weight = {}
    for item in items:
        weight.setdefault(_file_of(item), FILE_SECONDS.get(_file_of(item), 0))
    order = {name: i for i, name in enumerate(weight)}  # ties keep collection order
    items.sort(key=lambda item: (-weight[_file_of(item)], order[_file_of(item)]))


class Services(harness.Services):
    """The test's services (skillbus.testing.harness): logs and ready files in its tmp_path, which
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
