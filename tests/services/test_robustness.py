"""A live worker and a live learner each take 10,000 random messages and keep serving,
with bounded memory. Bounded in count and time; everything on 127.0.0.1."""

from __future__ import annotations

import queue
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from skillbus.bus.rollout_messages import Job, Result, TaskBlob
from skillbus.bus.transport import TransportConfig, keys, open_session, put, subscribe_to_queue
from skillbus.bus.wire import decode, encode
from skillbus.learn.loop import learn, task_demos
from skillbus.runs.folder import read_curve, read_run
from skillbus.task.spec import load_task
from skillbus_learner.run import run_id_of

from ..conftest import ROOT, wait_for

TASK = ROOT / "tasks" / "paper_5_1.toml"
N_MESSAGES = 10_000
pytestmark = [pytest.mark.slow, pytest.mark.processes]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def random_messages(rng: np.random.Generator, n: int, template: dict) -> list[bytes]:
    """Random bytes, truncated valid messages, valid msgpack of the wrong shape."""
    valid = msgpack.packb(template)
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 512))))
        elif kind == 1:
            out.append(valid[: int(rng.integers(0, len(valid)))])
        elif kind == 2:
            broken = dict(template)
            key = list(broken)[int(rng.integers(0, len(broken)))]
            broken[key] = [None, -1, "x" * 10, 1e308, {"a": []}, b"\x00"][int(rng.integers(0, 6))]
            out.append(msgpack.packb(broken))
        else:
            out.append(msgpack.packb([int(rng.integers(0, 1000))] * int(rng.integers(0, 50))))
    return out


def test_live_worker_survives_10000_random_messages(services, tmp_path):
    endpoint = services.router()
    worker, wlog = services.worker("w")
    task = load_task(TASK)
    session = open_session(TransportConfig(connect=(endpoint,)))
    inbox: queue.Queue = queue.Queue()
    try:
        wid = wait_for(lambda: [keys.last(str(r.ok.key_expr)) for r in session.liveliness().get(keys.workers, timeout=2)
                                if r.ok is not None], 10, "the worker token")[0]
        subscribe_to_queue(session, keys.result("fuzz-run"), inbox, "r")
        task_q = session.declare_queryable(keys.task(task.digest()))
        weights = learn(task, "conditioning", 0, demos=task_demos(task)).weights
        good = Job("fuzz-run", 1, 0, 0, task.digest(), weights)
        put(session, keys.job(wid), encode(good))  # warm: fetches the task, loads the simulator
        query = wait_for(lambda: task_q.try_recv(), 20, "the worker's task query")
        query.reply(keys.task(task.digest()), encode(TaskBlob(task.digest(), task.source)))
        query.drop()
        first = decode(inbox.get(timeout=30)[2], Result)
        assert first.ok
        before = rss_mb(worker.pid)
        started = time.monotonic()
        for payload in random_messages(np.random.default_rng(0), N_MESSAGES, msgpack.unpackb(encode(good))):
            put(session, keys.job(wid), payload)
        put(session, keys.job(wid), encode(Job("fuzz-run", 2, 0, 0, task.digest(), weights)))
        deadline = time.monotonic() + 120
        served = None
        while served is None and time.monotonic() < deadline:
            r = decode(inbox.get(timeout=max(0.1, deadline - time.monotonic()))[2], Result)
            if r.batch == 2:
                served = r
        assert served is not None and served.ok, "the valid job after the garbage was not served"
        assert np.array_equal(served.per_step, first.per_step)
        elapsed = time.monotonic() - started
        after = rss_mb(worker.pid)
        assert worker.poll() is None
        assert after - before < 50, f"worker memory grew from {before:.0f} to {after:.0f} MB"
        assert wlog.read_text().count("rejected a job message") > N_MESSAGES // 2
        print(f"worker: {N_MESSAGES} random messages in {elapsed:.1f} s, RSS {before:.0f} -> {after:.0f} MB")
    finally:
        session.close()


def test_live_learner_survives_10000_random_messages(services, tmp_path):
    endpoint = services.router()
    services.worker("w")
    task = load_task(TASK)
    reference = learn(task, "pi2", 1, demos=task_demos(task), max_updates=6).weights
    out = tmp_path / "run"
    proc, log = services.learner(TASK, out, "--updates", "6", "--algorithm", "pi2", "--seed", "1", "--no-rerun")
    session = open_session(TransportConfig(connect=(endpoint,)))
    try:
        wait_for(lambda: (out / "curve.csv").exists() and len(read_curve(out)["update"]) >= 1, 60, "the first row")
        before = rss_mb(proc.pid)
        run_id = run_id_of(out)
        template = msgpack.unpackb(encode(Result(run_id, 1, 0, 0, "fuzzer", True, per_step=np.zeros(376))))
        rng = np.random.default_rng(1)
        for i, payload in enumerate(random_messages(rng, N_MESSAGES, template)):
            put(session, keys.result(run_id) if i % 2 else keys.credit(f"fuzzer-{i % 7}"), payload)
        after = rss_mb(proc.pid) if proc.poll() is None else before
    finally:
        session.close()
    proc.wait(timeout=180)
    assert proc.returncode == 0, log.read_text()[-2000:]
    meta, arrays = read_run(out)
    assert np.array_equal(arrays["weights"], reference)
    assert meta["bus"]["rejected"] > N_MESSAGES // 2
    assert after - before < 100, f"learner memory grew from {before:.0f} to {after:.0f} MB"
