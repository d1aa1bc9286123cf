"""The rollout service end to end: a real router, learner and workers as processes on
127.0.0.1, talking Zenoh. Results must equal the in-process run bit for bit."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from skillbus.bus.rollout_messages import Job, Result, TaskBlob
from skillbus.bus.status import collect_status, format_status
from skillbus.bus.transport import TransportConfig, keys, open_session, put, serve_queries, subscribe_to_queue
from skillbus.bus.wire import decode, encode
from skillbus.learn.loop import learn, task_demos
from skillbus.learn.rollout import rollout
from skillbus.runs.folder import read_curve, read_run
from skillbus.task.spec import load_task
from skillbus.testing.harness import wait_for_queryable, wait_for_subscriber
from skillbus_learner.run import run_id_of

from .conftest import ROOT, wait_for

TASK = ROOT / "tasks" / "paper_5_1.toml"
pytestmark = [pytest.mark.slow, pytest.mark.processes]


@pytest.fixture(scope="module")
def task():
    return load_task(TASK)


_reference_cache: dict = {}


def reference(task, algorithm: str, updates: int, seed: int = 0) -> np.ndarray:
    """Final weights of the in-process run."""
    key = (algorithm, updates, seed)
    if key not in _reference_cache:
        _reference_cache[key] = learn(task, algorithm, seed, demos=task_demos(task), max_updates=updates).weights
    return _reference_cache[key]


def finished_run(proc, out: Path, timeout: float):
    proc.wait(timeout=timeout)
    meta, arrays = read_run(out)
    assert proc.returncode == 0, (out.parent / "learner.log").read_text()[-3000:]
    assert meta["status"] == "finished"
    return meta, arrays


def updates_done(out: Path) -> int:
    try:
        return int(read_curve(out)["update"][-1])
    except (OSError, IndexError, KeyError, ValueError):
        return -1


@pytest.mark.parametrize("n_workers", [1, 2])
def test_distributed_run_is_bit_identical_to_in_process(services, task, tmp_path, n_workers):
    services.router()
    services.worker("workers", n=n_workers)
    out = tmp_path / f"run{n_workers}"
    proc, _ = services.learner(TASK, out, "--updates", "3", "--algorithm", "bayes-pi2", "--seed", "0")
    meta, arrays = finished_run(proc, out, timeout=120)
    assert np.array_equal(arrays["weights"], reference(task, "bayes-pi2", 3))
    assert meta["rollouts"] == 30
    assert meta["bus"]["redispatched"] == 0 and meta["bus"]["rejected"] == 0


def test_ur_profile_on_the_bus_is_bit_identical_and_reports_protective_stops(services, tmp_path):
    """--profile travels with the task to the workers; stops and their cost come back intact."""
    services.router()
    services.worker("workers", n=2)
    # A UR5 CB3 whose acceleration limit (2 rad/s^2) the exploration breaks: protective stops.
    text = TASK.read_text()
    limited = tmp_path / "limited.toml"
    limited.write_text(text[: text.index("[sim]")] + '[sim]\nprofile = "ur5-cb3"\nmax_joint_acceleration = 2.0\n\n'
                       + text[text.index("[learner]") :])
    for path, extra in ((TASK, ("--profile", "ur5-cb3")), (limited, ())):
        out = tmp_path / path.stem
        proc, _ = services.learner(path, out, "--updates", "2", "--algorithm", "pi2", "--seed", "0", *extra,
                                   name=f"learner-{path.stem}")
        meta, arrays = finished_run(proc, out, timeout=180)
        task = load_task(path, profile=extra[1] if extra else None)
        ref = learn(task, "pi2", 0, demos=task_demos(task), max_updates=2)
        assert np.array_equal(arrays["weights"], ref.weights)
        assert meta["profile"] == "ur5-cb3" and meta["task_digest"] == task.digest()
        assert meta["protective_stops"] == sum(r["batch_stops"] for r in ref.curve)
        curve = read_curve(out)
        assert [float(c) for c in curve["cost"]] == [r["cost"] for r in ref.curve]
        assert list(curve["stop"]) == [r["stop"] for r in ref.curve]
    assert meta["protective_stops"] == 20 and meta["final"]["protective_stop"]["reason"] == "joint acceleration limit"


def _busy(log: Path) -> bool:
    """The worker's last roll-out line is a start without its done."""
    lines = [l for l in log.read_text().splitlines() if "skillbus.worker" in l and (" start " in l or " done " in l)]
    return bool(lines) and " start " in lines[-1]


def test_kill_9_of_workers_mid_update_loses_nothing(services, task, tmp_path):
    services.router()
    a, a_log = services.worker("a", log_level="debug")
    b, b_log = services.worker("b", log_level="debug")
    out = tmp_path / "run"
    proc, learner_log = services.learner(TASK, out, "--updates", "8", "--algorithm", "pi2", "--seed", "2")
    wait_for(lambda: updates_done(out) >= 1, 60, "the first update")
    wait_for(lambda: _busy(a_log), 20, "worker a to be in a roll-out", interval=0.002)
    os.kill(a.pid, signal.SIGKILL)
    services.worker("c")
    reached = updates_done(out)
    wait_for(lambda: updates_done(out) >= reached + 2, 60, "two more updates")
    wait_for(lambda: _busy(b_log), 20, "worker b to be in a roll-out", interval=0.002)
    os.kill(b.pid, signal.SIGKILL)
    meta, arrays = finished_run(proc, out, timeout=120)
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 8, seed=2))
    assert meta["rollouts"] == 80
    # Each kill hit a worker in a roll-out (unless, on a loaded machine, the roll-out's
    # result left between our look at its log and the kill): every re-dispatch is
    # counted in the status, one per roll-out the learner saw lost.
    lost = learner_log.read_text().count("is gone; sending roll-out")
    assert meta["bus"]["redispatched"] == lost >= 1


def test_a_stalled_worker_is_worked_around_and_its_late_results_ignored(services, task, tmp_path):
    services.router()
    a, a_log = services.worker("a", log_level="debug")
    services.worker("b")
    out = tmp_path / "run"
    proc, learner_log = services.learner(TASK, out, "--updates", "7", "--algorithm", "pi2", "--seed", "3",
                                         "--rollout-timeout", "2")
    wait_for(lambda: updates_done(out) >= 1, 60, "the first update")
    wait_for(lambda: _busy(a_log), 20, "worker a to be in a roll-out", interval=0.002)
    os.kill(a.pid, signal.SIGSTOP)  # a straggler: alive (its token stays) but making no progress
    try:
        reached = updates_done(out)
        wait_for(lambda: updates_done(out) >= reached + 2, 60, "two updates without the stalled worker")
    finally:
        os.kill(a.pid, signal.SIGCONT)  # it resumes and delivers its results, now late
    meta, arrays = finished_run(proc, out, timeout=120)
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 7, seed=3))
    # Worked around by a backup task on the idle worker, or by the deadline (2 s) if none was idle.
    text = learner_log.read_text()
    assert meta["bus"]["backups"] + meta["bus"]["redispatched"] >= 1
    assert meta["bus"]["backups"] >= 1 or "passed their deadline; sending them again" in text
    assert meta["bus"]["duplicates"] >= 1, "the stalled worker's late results never came back"


def test_router_restart_mid_run(services, task, tmp_path):
    endpoint = services.router()
    router, _ = services.procs[0]
    services.worker("workers", n=2)
    out = tmp_path / "run"
    proc, log = services.learner(TASK, out, "--updates", "8", "--algorithm", "bayes-pi2", "--seed", "4",
                                 "--no-rerun")
    wait_for(lambda: updates_done(out) >= 2, 60, "two updates")
    os.killpg(router.pid, signal.SIGKILL)
    router.wait(10)
    time.sleep(1.0)  # the fault: the run goes on for a second with no router at all
    services.router(endpoint=endpoint, name="router2")  # same endpoint
    meta, arrays = finished_run(proc, out, timeout=120)
    assert np.array_equal(arrays["weights"], reference(task, "bayes-pi2", 8, seed=4))
    text = log.read_text()
    assert "rollout workers alive again" in text


def test_worker_started_mid_run_receives_work(services, task, tmp_path):
    services.router()
    services.worker("first")
    out = tmp_path / "run"
    # 20 updates (about 10 s): the run is still going when the late worker and the status query come.
    proc, _ = services.learner(TASK, out, "--updates", "20", "--algorithm", "bayes-pi2", "--seed", "1")
    wait_for(lambda: updates_done(out) >= 1, 60, "the first update")
    _, late_log = services.worker("late", log_level="debug")
    status = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "status", "--connect", services.endpoint],
        capture_output=True, text=True, timeout=60,
    )
    assert status.returncode == 0, status.stderr
    assert f"{run_id_of(out)}: running, paper_5_1 bayes-pi2 seed 1" in status.stdout
    assert "2 worker(s) alive" in status.stdout
    meta, arrays = finished_run(proc, out, timeout=120)
    served = late_log.read_text().count(" done ")
    assert served > 0, "the worker started mid-run got no roll-out"
    assert np.array_equal(arrays["weights"], reference(task, "bayes-pi2", 20, seed=1))


def test_no_worker_alive_fails_clearly_after_the_configured_time(services, tmp_path):
    services.router()
    out = tmp_path / "run"
    started = time.monotonic()
    proc, log = services.learner(TASK, out, "--no-worker-timeout", "3")
    proc.wait(timeout=60)
    elapsed = time.monotonic() - started
    text = log.read_text()
    assert proc.returncode == 2
    assert "no rollout worker of this run's numeric class alive; waiting up to 3 s" in text
    assert "error: no rollout worker alive for 3 s" in text and "skillbus worker" in text
    assert elapsed >= 3
    assert json.loads((out / "run.json").read_text())["status"] == "failed"


# ---------------------------------------------------------------- bad input
class _Bus:
    """A test client on the router: publishes by hand, collects what it subscribes to."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(TransportConfig(connect=(endpoint,)))
        self.inbox: queue.Queue = queue.Queue()
        self.subs = []
        self.threads = []

    def subscribe(self, key: str):
        self.subs.append(subscribe_to_queue(self.session, key, self.inbox, "sample"))

    def serve_task(self, task) -> None:
        key = keys.task(task.digest())
        q = self.session.declare_queryable(key)
        blob = encode(TaskBlob(task.digest(), task.source))
        t = threading.Thread(target=serve_queries, args=(q, key, lambda: blob), daemon=True)
        t.start()
        self.threads.append((t, q))

    def next(self, timeout: float = 10.0):
        return self.inbox.get(timeout=timeout)

    def close(self) -> None:
        for t, q in self.threads:
            q.undeclare()  # ends the thread's iteration
            t.join(2)
        for s in self.subs:
            s.undeclare()
        self.session.close()


def _worker_id(bus: _Bus) -> str:
    ids = wait_for(lambda: [keys.last(str(r.ok.key_expr)) for r in bus.session.liveliness().get(keys.workers, timeout=2)
                            if r.ok is not None], 10, "a worker token")
    return ids[0]


def _routed(bus: _Bus, endpoint: str, wid: str, run_id: str, task) -> None:
    """Wait until the worker's results on ``run_id`` reach ``bus`` and its task queries
    reach ``bus``'s queryable (both known to the router), and until ``bus`` knows the
    worker's job subscriber, so that what it puts there is delivered."""
    wait_for_subscriber(endpoint, keys.result(run_id))
    wait_for_queryable(endpoint, keys.task(task.digest()))
    wait_for_subscriber(bus.session, keys.job(wid))


def test_worker_rejects_bad_jobs_and_serves_the_next_valid_one(services, task, tmp_path):
    endpoint = services.router()
    _, wlog = services.worker("w")
    bus = _Bus(endpoint)
    try:
        wid = _worker_id(bus)
        bus.subscribe(keys.result("test-run"))
        bus.serve_task(task)
        _routed(bus, endpoint, wid, "test-run", task)
        weights = np.asarray(reference(task, "conditioning", 1))
        good = Job("test-run", 1, 0, 0, task.digest(), weights)
        wire = msgpack.unpackb(encode(good))

        put(bus.session, keys.job(wid), b"\x00\xffnot msgpack at all")
        put(bus.session, keys.job(wid), msgpack.packb({**wire, "v": 99}))
        short = Job("test-run", 1, 1, 0, task.digest(), weights[:-6])
        put(bus.session, keys.job(wid), encode(short))
        bad_nan = dict(wire, index=2, weights={"dtype": "<f8", "shape": [186], "data": np.full(186, np.nan).tobytes()})
        put(bus.session, keys.job(wid), msgpack.packb(bad_nan))
        put(bus.session, keys.job(wid), encode(good))

        replies = {}
        while len(replies) < 4:
            _, _, payload = bus.next(timeout=20)
            r = decode(payload, Result)
            replies[(r.index, r.ok)] = r
        # The wrong version, the short weights and the NaN weights got error results ...
        assert replies[(0, False)].error.startswith("job rejected: schema version 99")
        assert "expected (186,)" in replies[(1, False)].error
        assert "NaN or inf" in replies[(2, False)].error
        # ... and the valid job after them was served, with the in-process result.
        served = replies[(0, True)]
        here = rollout(task, weights)
        assert np.array_equal(served.per_step, here.cost.per_step)
        text = wlog.read_text()
        assert "rejected a job message: payload is not valid msgpack" in text
    finally:
        bus.close()


def test_worker_answers_a_repeated_job_from_its_cache_and_a_non_finite_cost_as_an_error(services, task, tmp_path):
    endpoint = services.router()
    _, wlog = services.worker("w")
    bus = _Bus(endpoint)
    try:
        wid = _worker_id(bus)
        bus.subscribe(keys.result("test-run"))
        bus.serve_task(task)
        _routed(bus, endpoint, wid, "test-run", task)
        weights = np.asarray(reference(task, "conditioning", 1))
        job = Job("test-run", 1, 0, 0, task.digest(), weights)
        put(bus.session, keys.job(wid), encode(job))
        first = bus.next(timeout=20)[2]
        put(bus.session, keys.job(wid), encode(job))  # the same job id again: a replay
        again = bus.next(timeout=20)[2]
        assert again == first  # the same bytes, not rolled out again
        assert wlog.read_text().count("answered before; sending the same result") == 1
        # Finite but huge weights: an error result, not an "ok" with inf costs sent forever.
        huge = Job("test-run", 1, 1, 0, task.digest(), np.full(weights.shape, 1e300))
        put(bus.session, keys.job(wid), encode(huge))
        r = decode(bus.next(timeout=30)[2], Result)
        assert not r.ok and r.index == 1
        assert "not finite" in r.error or "NaN or inf" in r.error
    finally:
        bus.close()


def test_learner_rejects_bad_messages_and_ignores_late_and_duplicate_results(services, task, tmp_path):
    endpoint = services.router()
    services.worker("w")
    out = tmp_path / "run"
    run_id = run_id_of(out)
    bus = _Bus(endpoint)
    bus.subscribe(keys.result(run_id))
    wait_for_subscriber(endpoint, keys.result(run_id))  # the router forwards the results to us from the first
    proc, log = services.learner(TASK, out, "--updates", "4", "--algorithm", "pi2", "--seed", "5")
    duplicates = intruders = late = 0
    try:
        # Garbage on every key the learner listens to, while it runs.
        wait_for(lambda: updates_done(out) >= 0, 60, "the learner to start")
        put(bus.session, keys.result(run_id), b"garbage")
        put(bus.session, keys.credit("intruder"), b"\x93\x01\x02")
        put(bus.session, keys.credit("intruder"), msgpack.packb({"v": 1, "type": "credit", "worker_id": "other", "slots": 1}))
        wrong_shape = Result(run_id, 1, 0, 0, "intruder", True, per_step=np.zeros(376))
        wire = msgpack.unpackb(encode(wrong_shape))
        wire["per_step"]["shape"] = [375]
        put(bus.session, keys.result(run_id), msgpack.packb(wire))
        put(bus.session, keys.result(run_id), msgpack.packb({**wire, "v": 0}))
        # Every real result comes back: once as an exact copy (a duplicate, whatever
        # arrives first), once with its costs zeroed from a worker that was not sent it
        # (refused), and, once the next batch has started, zeroed in the real worker's
        # name (a late result). None of them may change the learned weights.
        seen: dict[int, list[Result]] = {}
        ours: set[bytes] = set()
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                _, _, payload = bus.next(timeout=0.2)
            except queue.Empty:
                continue
            try:
                r = decode(payload, Result)
            except Exception:
                continue
            if r.worker_id == "intruder" or payload in ours:
                continue  # our own messages come back to us too
            ours.add(payload)
            put(bus.session, keys.result(run_id), payload)
            duplicates += 1
            zeroed = dict(per_step=np.zeros_like(r.per_step), parts=dict.fromkeys(r.parts, 0.0),
                          via_point_error=np.zeros_like(r.via_point_error))
            put(bus.session, keys.result(run_id), encode(Result(r.run_id, r.batch, r.index, r.attempt, "intruder", True, **zeroed)))
            intruders += 1
            seen.setdefault(r.batch, []).append(r)
            for old in seen.pop(r.batch - 1, []):
                stale = encode(Result(old.run_id, old.batch, old.index, old.attempt, old.worker_id, True, **zeroed))
                ours.add(stale)
                put(bus.session, keys.result(run_id), stale)
                late += 1
    finally:
        bus.close()
    meta, arrays = finished_run(proc, out, timeout=60)
    assert np.array_equal(arrays["weights"], reference(task, "pi2", 4, seed=5))
    assert duplicates >= 30 and late >= 30
    # Every injected message is counted as rejected or as a duplicate (an intruder's
    # result for a batch already done is a late one); the last copies may arrive after
    # the run ended.
    assert meta["bus"]["rejected"] >= 5 + intruders // 2
    assert meta["bus"]["rejected"] + meta["bus"]["duplicates"] >= 5 + duplicates + intruders + late - 16
    text = log.read_text()
    assert "rejected a result" in text and "rejected a credit" in text


def test_worker_refuses_a_task_beyond_its_limits(services, task, tmp_path):
    from skillbus.task.spec import parse_task

    endpoint = services.router()
    services.worker("w")
    # The longest skill a task may have (600 s), simulated with 8 physics steps per control step.
    long_task = parse_task(TASK.read_text().replace("duration = 3.0", "duration = 600.0")
                           .replace("physics_substeps = 4", "physics_substeps = 8"), origin="long")
    bus = _Bus(endpoint)
    try:
        wid = _worker_id(bus)
        bus.subscribe(keys.result("limits"))
        bus.serve_task(long_task)
        _routed(bus, endpoint, wid, "limits", long_task)
        put(bus.session, keys.job(wid), encode(Job("limits", 1, 0, 0, long_task.digest(), np.zeros(186))))
        reply = decode(bus.next(timeout=20)[2], Result)
        assert not reply.ok and "more than this worker accepts" in reply.error
    finally:
        bus.close()


def test_status_on_an_idle_bus_answers_with_nothing_and_no_problem(services):
    endpoint = services.router()
    statuses, workers, problems = collect_status(TransportConfig(connect=(endpoint,)))
    assert (statuses, workers, problems) == ([], [], [])
    assert format_status(statuses, workers, problems) == "0 run(s)\n0 worker(s) alive"
