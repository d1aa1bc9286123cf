"""A bounded soak: 16 workers, a light roll-out, 10,000 roll-outs through the bus.

Every roll-out's result arrives exactly once, every service's memory stays bounded.
Bounded in count (10,000) and time (the test fails after 300 s); 127.0.0.1 only."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from skillbus.bus.rollout_messages import Status
from skillbus.bus.transport import TransportConfig, open_session
from skillbus.learn.rollout import rollout
from skillbus.task.spec import parse_task
from skillbus_learner.bus import BusConfig, BusEvaluator

from ..conftest import ROOT, wait_for
from ..services.test_robustness import rss_mb

N_WORKERS = 16
N_ROLLOUTS = 10_000
BATCH = 200
pytestmark = [pytest.mark.slow, pytest.mark.processes]


def light_task():
    text = (ROOT / "tasks" / "paper_5_1.toml").read_text()
    text = text.replace("duration = 3.0", "duration = 0.05").replace("time = 1.5", "time = 0.024")
    return parse_task(text, origin="light task")


def test_soak_16_workers_10000_rollouts(services, tmp_path):
    task = light_task()
    assert task.n_steps == 7
    services.router()
    workers = [services.worker(f"w{i}") for i in range(N_WORKERS)]
    router = services.procs[0][0]
    session = open_session(TransportConfig(connect=(services.endpoint,)))
    status = Status.initial("soak", task.name, "none", state="running")
    # Backup tasks off: this test counts that nothing at all is sent twice (with them on,
    # idle workers duplicate stragglers by design, and the duplicates are never accepted).
    evaluator = BusEvaluator(session, "soak", task, BusConfig(rollout_timeout=30, backup_tasks=False), status)
    rng = np.random.default_rng(0)
    base = 0.01 * rng.standard_normal(task.n_weights) + np.repeat(np.array(task.skill.start), task.promp.n_basis)
    try:
        # Warm-up: every worker fetches the task and loads its simulator (~60 MB) once.
        for _ in range(3):
            evaluator.evaluate(task, base + 0.001 * rng.standard_normal((4 * N_WORKERS, base.size)))
        evaluator.rollouts_done = 0
        started = time.monotonic()
        mem_before = {"learner": rss_mb(os.getpid()), "router": rss_mb(router.pid), **{f"w{i}": rss_mb(p.pid) for i, (p, _) in enumerate(workers)}}
        spot = []
        for b in range(N_ROLLOUTS // BATCH):
            weights = base + 0.001 * rng.standard_normal((BATCH, base.size))
            results = evaluator.evaluate(task, weights)
            assert len(results) == BATCH and all(r is not None for r in results)
            if b % 10 == 0:  # kept for a bit-for-bit check against in-process roll-outs below
                spot += [(weights[i], results[i].cost.per_step) for i in (0, BATCH - 1)]
            assert time.monotonic() - started < 300, "soak took too long"
        elapsed = time.monotonic() - started
        mem_after = {"learner": rss_mb(os.getpid()), "router": rss_mb(router.pid), **{f"w{i}": rss_mb(p.pid) for i, (p, _) in enumerate(workers)}}
    finally:
        evaluator.close()
        session.close()
    assert evaluator.rollouts_done == N_ROLLOUTS  # each accepted exactly once ...
    assert evaluator.duplicates == 0 and evaluator.rejected == 0 and evaluator.redispatched == 0  # ... and no more
    growth = {k: mem_after[k] - mem_before[k] for k in mem_before}
    for w, per_step in spot:
        assert np.array_equal(per_step, rollout(task, w).cost.per_step)
    checked = len(spot)
    assert max(growth.values()) < 20, f"memory grew: {growth}"
    per_worker = [log.read_text().count("serving") for _, log in workers]
    assert all(n == 1 for n in per_worker)
    print(f"soak: {N_ROLLOUTS} roll-outs on {N_WORKERS} workers in {elapsed:.1f} s "
          f"({N_ROLLOUTS / elapsed:.0f}/s), {checked} spot-checked bit for bit; "
          f"RSS growth max {max(growth.values()):.1f} MB (learner {growth['learner']:.1f}, router {growth['router']:.1f} MB)")


def test_floods_of_maximal_messages_leave_router_and_worker_memory_flat(services):
    """Rounds of messages at the library's size limit (16 MiB) on a worker's job key, and
    one over the bus's limit per round: the router drops the oversized one (its
    transport's max_message_size, set by skillbus.bus.transport), the worker refuses the
    rest, and neither process grows after the first rounds."""
    from skillbus.bus.schema import LIMITS
    from skillbus.bus.transport import BUS_MAX_MESSAGE_BYTES, keys, put

    endpoint = services.router()
    router = services.procs[0][0]
    worker, wlog = services.worker("w")
    flood = open_session(TransportConfig(connect=(endpoint,)))
    try:
        wid = wait_for(lambda: [keys.last(str(r.ok.key_expr)) for r in flood.liveliness().get(keys.workers, timeout=2)
                                if r.ok is not None], 10, "the worker token")[0]
        rng = np.random.default_rng(0)
        maximal = rng.bytes(LIMITS.max_message_bytes)
        oversized = rng.bytes(BUS_MAX_MESSAGE_BYTES + 1024 * 1024)
        per_round, rounds, memory, peaks = 6, 11, [], []
        for r in range(rounds):
            for _ in range(per_round):
                put(flood, keys.job(wid), maximal)
            put(flood, keys.job(wid), oversized)
            wait_for(lambda want=per_round * (r + 1): wlog.read_text().count("rejected a job message") >= want, 60,
                     f"the worker to refuse round {r}")
            # The floor of five samples 0.1 s apart: what the process keeps, not the message
            # its allocator is still handing back when one sample is taken.
            samples = []
            for _ in range(5):
                samples.append((rss_mb(router.pid), rss_mb(worker.pid)))
                time.sleep(0.1)
            memory.append((min(a for a, _ in samples), min(b for _, b in samples)))
            peaks.append((max(a for a, _ in samples), max(b for _, b in samples)))
        refused = wlog.read_text().count("rejected a job message")
        assert refused == per_round * rounds, f"{refused} refused: the oversized messages reached the worker"
        assert router.poll() is None and worker.poll() is None
        print(f"RSS (router, worker) MB per round: {[(round(a), round(b)) for a, b in memory]}")
        # Bounded after warm-up (rounds 0-2). The worker trims its heaps after each large
        # message (skillbus.bus.transport.release_memory): without that, what it kept between
        # rounds swung by up to five 16 MiB messages (191-267 MB over 30 rounds, no trend),
        # with it the floor is flat (154-155 MB measured). So: every later floor within one
        # message of the warm-up floors, every sample within one round of messages of the
        # warm-up peak. The growth this guards against, one message or more kept per round
        # (the router's 66 -> 500 MB of the issue), leaves the first bound by round 4.
        for who, k in (("router", 0), ("worker", 1)):
            floor = max(m[k] for m in memory[:3])
            late = max(m[k] for m in memory[3:])
            assert late < floor + 16 + 10, f"{who} kept memory: warm-up floor {floor:.0f} MB, floors {memory}"
            peak = max(m[k] for m in peaks[:3])
            assert max(m[k] for m in peaks) < peak + per_round * 16 + 10, f"{who} memory unbounded: {peaks}"
    finally:
        flood.close()
