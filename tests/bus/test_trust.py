"""Forged and wrong results never change the learned weights (trust by determinism).

Real router, workers and learner as processes on 127.0.0.1; the attackers are Zenoh
sessions of this test process. Each run must end bit-identical to the in-process run,
with the attacker named in run.json.
"""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest

from skillbus.bus.rollout_messages import Credit, Job, Result
from skillbus.bus.transport import TransportConfig, keys, open_session, put, subscribe_to_queue
from skillbus.bus.wire import decode, encode
from skillbus.fpenv import numeric_class
from skillbus_learner.run import run_id_of

from ..conftest import wait_for
from ..test_distributed import TASK, finished_run, reference, task, updates_done  # noqa: F401  (fixture)

pytestmark = [pytest.mark.slow, pytest.mark.processes]


class _Attacker:
    """A session that answers jobs with zero costs, as ``worker_id`` (its own or another's)."""

    def __init__(self, endpoint: str, worker_id: str, listen: str, declare_token: bool,
                 forge=None) -> None:
        self.session = open_session(TransportConfig(connect=(endpoint,)))
        self.worker_id = worker_id
        self.inbox: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.answered = 0
        self.token = self.session.liveliness().declare_token(keys.worker(worker_id)) if declare_token else None
        self.sub = subscribe_to_queue(self.session, listen, self.inbox, "job")
        self.forge = forge or (lambda job: dict(per_step=np.zeros(376), parts={"smoothness": 0.0, "via_point": 0.0,
                                                "terminal": 0.0, "protective_stop": 0.0},
                                                via_point_error=np.zeros((1, 6))))
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        last_credit = 0.0
        deadline = time.monotonic() + 300  # bounded: the test ends long before
        while not self.stop.is_set() and time.monotonic() < deadline:
            if self.token is not None and time.monotonic() - last_credit > 0.2:
                # The run's numeric class is no secret (status shows it): claiming it buys jobs, not trust.
                put(self.session, keys.credit(self.worker_id),
                    encode(Credit(self.worker_id, 64, numeric_class=numeric_class())))
                last_credit = time.monotonic()
            try:
                _, key, payload = self.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                job = decode(payload, Job)
            except Exception:
                continue
            worker = keys.last(key)  # answer as whoever the job was meant for
            forged = self.forge(job)
            if forged is None:  # a forged error result
                answer = Result(job.run_id, job.batch, job.index, job.attempt, worker, False, error="forged failure")
            else:
                answer = Result(job.run_id, job.batch, job.index, job.attempt, worker, True, **forged,
                                rollout_seconds=0.001)
            put(self.session, keys.result(job.run_id), encode(answer))
            self.answered += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.sub.undeclare()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


def test_a_fake_worker_with_big_credits_and_zero_costs_is_quarantined(services, task, tmp_path):  # noqa: F811
    endpoint = services.router()
    services.worker("honest")
    eve = _Attacker(endpoint, "eve-666-aaaaaa", keys.job("eve-666-aaaaaa"), declare_token=True)
    try:
        out = tmp_path / "run"
        wait_for(lambda: True, 1, "")
        proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0")
        meta, arrays = finished_run(proc, out, timeout=180)
    finally:
        eve.close()
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 3))
    assert [q["worker"] for q in meta["quarantined"]] == ["eve-666-aaaaaa"]
    q = meta["quarantined"][0]
    assert q["worker_fingerprint"] != q["reference_fingerprint"]
    assert eve.answered >= 1
    assert "worker eve-666-aaaaaa quarantined" in log.read_text()


def test_an_eavesdropper_answering_first_under_the_real_workers_id_changes_nothing(services, task, tmp_path):  # noqa: F811
    endpoint = services.router()
    services.worker("honest")
    # No token of its own: it listens to every worker's jobs and answers in their name.
    mallory = _Attacker(endpoint, "unused", "skillbus/job/**", declare_token=False)
    try:
        out = tmp_path / "run"
        proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0")
        meta, arrays = finished_run(proc, out, timeout=240)
    finally:
        mallory.close()
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 3))
    assert mallory.answered >= 1
    # The honest worker's id was used by someone else: named as spoofed, with the evidence,
    # and every later result under it checked.
    spoofed = meta["bus"]["spoofed"]
    assert spoofed and {s["worker"] for s in spoofed} == {meta["bus"]["workers"][0]}
    assert all(s["forged_fingerprint"] != s["reference_fingerprint"] for s in spoofed)


def test_a_worker_whose_costs_are_subtly_wrong_is_quarantined(services, task, tmp_path):  # noqa: F811
    endpoint = services.router()
    services.worker("honest")

    def subtle(job: Job) -> dict:  # costs scaled by a factor depending on the weights
        from skillbus.learn.rollout import rollout
        from skillbus.task.spec import load_task

        r = rollout(load_task(TASK), job.weights)
        scale = 1.0 + 1e-9 * float(np.abs(job.weights).sum())
        return dict(per_step=r.cost.per_step * scale, parts={k: v * scale for k, v in r.cost.parts.items()},
                    via_point_error=r.cost.via_point_error, tracking_error=r.tracking_error)

    bad = _Attacker(endpoint, "broken-1-bbbbbb", keys.job("broken-1-bbbbbb"), declare_token=True, forge=subtle)
    try:
        out = tmp_path / "run"
        proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0")
        meta, arrays = finished_run(proc, out, timeout=240)
    finally:
        bad.close()
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 3))
    assert [q["worker"] for q in meta["quarantined"]] == ["broken-1-bbbbbb"]


def test_forged_error_results_under_the_honest_workers_id_never_end_a_run(services, task, tmp_path):  # noqa: F811
    """Anyone who may put results can answer every job first with `ok: false` in the honest
    worker's name: that used to end a run 30-85 ms after its first job, blaming the worker.
    An error is believed only when the learner's own roll-out fails too. A flood of garbage
    beside it costs a few log lines, not one per message."""
    endpoint = services.router()
    services.worker("honest")
    (honest,) = [w["id"] for w in services.ready["honest"]["workers"]]
    forger = _Attacker(endpoint, "unused", "skillbus/job/**", declare_token=False, forge=lambda job: None)
    flood = open_session(TransportConfig(connect=(endpoint,)))
    out = tmp_path / "run"
    try:
        proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0")
        wait_for(lambda: updates_done(out) >= 0 or proc.poll() is not None, 60, "the first update")
        for i in range(5000):  # garbage on the run's result key and on the credit keys
            put(flood, keys.result(run_id_of(out)) if i % 2 else keys.credit(honest), b"\x93garbage" + bytes([i % 256]))
        meta, arrays = finished_run(proc, out, timeout=300)
    finally:
        forger.close()
        flood.close()
    assert forger.answered >= 3
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 3))
    assert meta["quarantined"] == []
    errors = [e for e in meta["bus"]["spoofed"] if e.get("kind") == "error"]
    assert errors and {e["worker"] for e in errors} == {honest} and meta["bus"]["errors_spoofed"] == len(errors)
    assert meta["bus"]["rejected"] >= 2500
    text = log.read_text()
    # Counted, not a line each; and nothing says the honest worker failed.
    assert len(text) < 60_000, f"{len(text)} bytes of log for 5000 rejected messages"
    assert sum("rejected" in line for line in text.splitlines()) <= 20
    assert not any("failed" in line and honest in line for line in text.splitlines())
    assert "more: rejected results" in text or "more: rejected credits" in text


def test_ghost_credits_without_tokens_make_no_workers(services, task, tmp_path):  # noqa: F811
    """500 credits for 200 ids that never had a liveliness token: none is a worker, no job
    goes to a ghost, and the run takes its usual time even without backup tasks."""
    endpoint = services.router()
    services.worker("honest")
    (honest,) = [w["id"] for w in services.ready["honest"]["workers"]]
    ghosts = open_session(TransportConfig(connect=(endpoint,)))
    stop = threading.Event()

    def haunt() -> None:
        deadline = time.monotonic() + 120  # bounded: the run ends long before
        while not stop.is_set() and time.monotonic() < deadline:
            for i in range(500):
                ghost = f"ghost-{i % 200}-aaaaaa"
                put(ghosts, keys.credit(ghost), encode(Credit(ghost, 64, numeric_class=numeric_class())))
            stop.wait(0.5)

    thread = threading.Thread(target=haunt, daemon=True)
    thread.start()
    out = tmp_path / "run"
    try:
        proc, _ = services.learner(TASK, out, "--updates", "3", "--algorithm", "pi2", "--seed", "0",
                                   "--no-backup-tasks")
        meta, arrays = finished_run(proc, out, timeout=120)
    finally:
        stop.set()
        thread.join(timeout=10)
        ghosts.close()
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 3))
    assert meta["bus"]["workers"] == [honest]
    assert meta["bus"]["credits_without_token"] >= 500
    assert meta["bus"]["redispatched"] == 0  # nothing was sent to a ghost and waited out
