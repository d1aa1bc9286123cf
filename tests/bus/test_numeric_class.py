"""One numeric class per run (skillbus.fpenv; skillbus.bus.dispatch, rule 10), on a real bus.

A worker of another numeric class is not a liar: its roll-outs differ from the run's in
the last bits because its kernels do. It gets no jobs, is named, and a run with only such
workers fails within seconds saying so. A learner whose script imported numpy first still
gets a pinned checker, so honest pinned workers pass its checks. And a fleet of another
class learns through a `skillbus checker` of that class, bit-identical to evaluating every
roll-out on that class directly.

Another class is made on any x86-64 machine with AVX2 by OTHER_CLASS (the machine's own
kernels and OpenBLAS's Sandybridge ones): tests/test_fpenv.py shows it changes results.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import time

import numpy as np
import pytest

from skillbus import fpenv
from skillbus.bus.status import collect_status, format_status
from skillbus.bus.transport import TransportConfig
from skillbus.learn.loop import keep_flags, learn, task_demos
from skillbus.learn.rollout import fingerprint, rollout
from skillbus.runs.folder import read_run
from skillbus.testing.harness import OTHER_CLASS
from skillbus_learner.checker import CheckerAnswer, CheckerFailure, ReferenceChecker

from ..conftest import ROOT, wait_for
from ..test_distributed import TASK, finished_run, reference, task  # noqa: F401  (fixture)

pytestmark = [pytest.mark.slow, pytest.mark.processes,
              pytest.mark.skipif(not fpenv._STATE["pinned"], reason=f"not pinned here: {fpenv._STATE['reason']}")]

PINNING = ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "OPENBLAS_NUM_THREADS", "SKILLBUS_NATIVE_FLOAT")


class OtherClassEvaluator:
    """Every roll-out computed directly in one process of the other class, in order: what
    a run on that class must equal, whatever ran where."""

    def __init__(self, of_task) -> None:
        self.inbox: queue.Queue = queue.Queue()
        self.process = ReferenceChecker(of_task, self.inbox, nice=0, env=OTHER_CLASS)

    def evaluate(self, of_task, weights, keep_execution=False):
        flags = keep_flags(keep_execution, len(weights))
        for i, (w, keep) in enumerate(zip(weights, flags, strict=True)):
            self.process.check(0, i, np.array(w), keep)
        results: dict[int, object] = {}
        while len(results) < len(weights):
            event = self.inbox.get(timeout=120)
            if isinstance(event, CheckerFailure):
                raise RuntimeError(event.message)
            if isinstance(event, CheckerAnswer):
                results[event.index] = event.result
        return [results[i] for i in range(len(weights))]

    def close(self) -> None:
        self.process.close()


def _worker_ids(services, name: str) -> list[str]:
    return [w["id"] for w in services.ready[name]["workers"]]


def _other_class(services) -> str:
    """The numeric class a process of OTHER_CLASS announces (asked of a real one)."""
    out = subprocess.run([sys.executable, "-c", "import skillbus, skillbus.fpenv as f; print(f.numeric_class())"],
                         capture_output=True, text=True, timeout=60, env={**os.environ, **OTHER_CLASS}, check=True)
    return out.stdout.strip()


def test_a_learner_script_that_imported_numpy_first_checks_pinned_workers_without_quarantine(services, tmp_path):
    """The reported failure: a script imports numpy before skillbus, so its learner cannot be
    pinned; its checker used to be spawned by re-importing that script, unpinned too, and
    quarantined every honest worker. Now the checker starts at its own entry, pinned."""
    endpoint = services.router()
    services.worker("workers", n=2)
    out = tmp_path / "run"
    script = tmp_path / "user_script.py"
    script.write_text(
        "import numpy  # first, as a notebook does\n"
        "import sys\n"
        "from pathlib import Path\n"
        "import skillbus\n"
        "from skillbus.bus.transport import TransportConfig\n"
        "from skillbus_learner.run import LearnConfig, run\n"
        "run(LearnConfig(task_path=Path(sys.argv[1]), algorithm='pi2', seed=0, updates=3, out=Path(sys.argv[2]),\n"
        "                progress=False, distributed=True, rerun=False,\n"
        "                transport=TransportConfig(connect=(sys.argv[3],))))\n")
    env = {k: v for k, v in os.environ.items() if k not in PINNING}  # as a user's shell has it
    proc = subprocess.run([sys.executable, str(script), str(TASK), str(out), endpoint], capture_output=True,
                          text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    meta, _ = read_run(out)
    assert meta["status"] == "finished"
    assert meta["quarantined"] == [] and meta["bus"]["verify_mismatches"] == 0
    # It says so: the learner's own numerics are not pinned, its checker's are.
    assert not meta["floating_point"]["pinned"] and "numpy was imported before skillbus" in meta["floating_point"]["note"]
    assert meta["bus"]["checker"]["pinned"] and meta["bus"]["checker"]["kind"] == "local"
    assert meta["bus"]["numeric_class"] == fpenv.numeric_class()  # the workers' (and this test's) class
    assert "numpy was imported before skillbus" in proc.stderr and "not pinned" in proc.stderr


def test_workers_of_another_class_get_no_jobs_and_are_named(services, task, tmp_path):  # noqa: F811
    endpoint = services.router()
    services.worker("same")
    _, other_log = services.worker("other", log_level="debug", env=OTHER_CLASS)
    (other,) = _worker_ids(services, "other")
    other_class = _other_class(services)
    assert other_class != fpenv.numeric_class()
    out = tmp_path / "run"
    proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0")
    # While it runs, `skillbus status` names the worker of the other class.
    seen = wait_for(lambda: [s for s in collect_status(TransportConfig(connect=(endpoint,)), timeout=2)[0]
                             if s.incompatible] or (proc.poll() is not None and ["ended"]), 120,
                    "the run's status to name the other worker")
    meta, arrays = finished_run(proc, out, timeout=240)
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 3))
    if seen != ["ended"]:
        assert seen[0].incompatible == ((other, other_class),)
        assert f"{other} ({other_class})" in format_status(seen, [], [])
    assert meta["bus"]["incompatible"] == [{"worker": other, "numeric_class": other_class}]
    assert meta["bus"]["worker_classes"][other] == other_class
    assert meta["quarantined"] == []
    assert " start " not in other_log.read_text()  # it rolled nothing out
    said = [line for line in log.read_text().splitlines() if f"worker {other} is of numeric class" in line]
    assert len(said) == 1 and other_class in said[0] and fpenv.numeric_class() in said[0]


def test_only_workers_of_another_class_fail_the_run_within_seconds_naming_their_class(services, tmp_path):
    services.router()
    services.worker("other", n=2, env=OTHER_CLASS)
    other_class = _other_class(services)
    out = tmp_path / "run"
    started = time.monotonic()
    proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2")
    proc.wait(timeout=120)
    elapsed = time.monotonic() - started
    text = log.read_text()
    assert proc.returncode == 2, text[-2000:]
    assert "no rollout worker of this run's numeric class" in text and other_class in text
    assert "2 worker(s) of other classes" in text
    # Seconds, not the 60 s no-worker timeout (the rest is start-up and imitation).
    assert elapsed < 45, f"{elapsed:.0f} s"
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "failed" and "numeric class" in meta["error"]


def test_a_fleet_of_another_class_learns_through_a_checker_of_that_class(services, task, tmp_path):  # noqa: F811
    """The mixed-fleet path (docs/security.md): `skillbus checker` on a trusted machine of
    the workers' class makes that the run's class; the learner stays where it is."""
    services.router()
    services.checker("ref-other", env=OTHER_CLASS)
    services.worker("other", n=2, env=OTHER_CLASS)
    other_class = _other_class(services)
    out = tmp_path / "run"
    proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0",
                                 "--checker", "ref-other")
    meta, arrays = finished_run(proc, out, timeout=300)
    evaluator = OtherClassEvaluator(task)
    try:
        expected = learn(task, "pi2", 0, evaluator=evaluator, demos=task_demos(task), max_updates=3).weights
        # The class matters: the same roll-out differs between the two classes.
        w = np.array(expected)
        mine = fingerprint(rollout(task, w))
        theirs = evaluator.evaluate(task, w[None])[0]
        assert fingerprint(theirs) != mine
    finally:
        evaluator.close()
    assert np.array_equal(arrays["weights"], expected)
    assert meta["bus"]["numeric_class"] == other_class
    assert meta["bus"]["checker"] == {**meta["bus"]["checker"], "kind": "remote", "id": "ref-other",
                                      "numeric_class": other_class}
    assert meta["quarantined"] == [] and meta["bus"]["incompatible"] == []
    assert meta["bus"]["verified"] >= 2  # each worker's first result was checked, by the checker
    assert set(meta["bus"]["worker_classes"].values()) == {other_class}
