"""The learner's checker process (skillbus_learner.checker): the trust checks' references.

Real child processes and real roll-outs: the reference must be the learner's own
roll-out bit for bit, and a checker that dies must fail the run loudly, never leave a
check unanswered (the dispatcher would hold the batch for ever).
"""

from __future__ import annotations

import os
import queue
import signal

import numpy as np
import pytest

from skillbus.learn.rollout import fingerprint, rollout
from skillbus.task.spec import load_task
from skillbus_learner.checker import CheckerAnswer, CheckerFailure, CheckerHello, ReferenceChecker

from ..conftest import ROOT

pytestmark = pytest.mark.slow  # spawned processes and real roll-outs: about 8 s


@pytest.fixture(scope="module")
def task():
    return load_task(ROOT / "tasks" / "paper_5_1.toml", profile="ur5-cb3")


def _next(inbox: queue.Queue, timeout: float = 60.0):
    """The next answer on the inbox, past the checker's hello (its numeric class)."""
    while True:
        event = inbox.get(timeout=timeout)
        if not isinstance(event, CheckerHello):
            return event


def _weights(task, scale: float, seed: int) -> np.ndarray:
    mean = np.repeat(np.array(task.skill.start), task.promp.n_basis)
    return mean + scale * np.random.default_rng(seed).standard_normal(task.n_weights)


@pytest.mark.processes
def test_references_are_the_learners_own_rollouts_bit_for_bit(task):
    inbox: queue.Queue = queue.Queue()
    checker = ReferenceChecker(task, inbox)
    try:
        assert checker.wait_ready(60.0)
        cases = [(0, _weights(task, 0.01, 1), False), (1, _weights(task, 0.02, 2), True)]
        for index, w, keep in cases:
            checker.check(7, index, w, keep)
        for index, w, keep in cases:
            answer = _next(inbox)
            assert isinstance(answer, CheckerAnswer) and (answer.batch, answer.index) == (7, index)
            r = answer.result
            mine = rollout(task, w, keep_execution=keep)
            assert fingerprint(r) == fingerprint(mine)
            assert np.array_equal(r.cost.per_step, mine.cost.per_step)
            assert (r.execution is not None) == keep
            if keep:
                assert np.array_equal(r.execution.q, mine.execution.q)
    finally:
        checker.close()
    assert not checker.alive


@pytest.mark.processes
def test_a_dead_checker_fails_every_check_instead_of_leaving_it_unanswered(task):
    inbox: queue.Queue = queue.Queue()
    checker = ReferenceChecker(task, inbox)
    try:
        assert checker.wait_ready(60.0)
        os.kill(checker.pid, signal.SIGKILL)
        checker._process.wait(timeout=10.0)
        checker.check(3, 0, _weights(task, 0.01, 3), False)  # sent to a dead child
        failed = _next(inbox, 10.0)
        assert isinstance(failed, CheckerFailure) and (failed.batch, failed.index) == (3, 0)
        assert "checker process ended" in failed.message and "-9" in failed.message
        checker.check(3, 1, _weights(task, 0.01, 4), False)  # asked after it died
        failed = _next(inbox, 10.0)
        assert (failed.batch, failed.index) == (3, 1) and "checker process ended" in failed.message
    finally:
        checker.close()


def test_nothing_is_started_until_a_check_is_needed(task):
    checker = ReferenceChecker(task, queue.Queue())
    checker.close()  # never started: nothing to stop
    assert checker._process is None


@pytest.mark.processes
def test_each_evaluator_keys_its_spot_checks_with_a_secret_and_stops_its_checker(services, task):
    """Which results are spot-checked must not follow from the run id (every job carries
    it): two evaluators of one run draw different keys. And an evaluator's checker process
    lives exactly as long as it does; with checks off it still gives the run its numeric
    class and corroborates error results, but builds no simulator before it is asked."""
    from skillbus.bus.rollout_messages import Status
    from skillbus.bus.transport import TransportConfig, open_session
    from skillbus_learner.bus import BusConfig, BusEvaluator

    endpoint = services.router()
    status = Status.initial("same-run", task.name, "pi2", state="running")
    session = open_session(TransportConfig(connect=(endpoint,)))
    try:
        first = BusEvaluator(session, "same-run", task, BusConfig(), status)
        second = BusEvaluator(session, "same-run", task, BusConfig(), status)
        unchecked = BusEvaluator(session, "same-run", task, BusConfig(verify_first=0, verify_rate=0.0), status)
        try:
            assert first.dispatcher.config.seed != second.dispatcher.config.seed
            assert first.wait_ready(60.0) and second.wait_ready(60.0) and unchecked.wait_ready(60.0)
            assert first._checker.warm and not unchecked._checker.warm
            checkers = [first._checker, second._checker, unchecked._checker]
            assert all(c.alive for c in checkers)
            assert unchecked._checker.wait_class(30.0) == first._checker.wait_class(30.0)
        finally:
            for e in (first, second, unchecked):
                e.close()
        assert not any(c.alive for c in checkers)
    finally:
        session.close()


@pytest.mark.parametrize("source, says", [
    ("[skill\nnot toml", "the learner's checker: task 000000000000"),  # refused: the parse error, named
    (None, "exit code 1"),  # crashed before it was ready
])
@pytest.mark.processes
def test_a_checker_that_cannot_start_says_so_at_once(task, source, says):
    """A child that cannot start (a task source it cannot parse, or a crash) makes
    wait_ready return False without waiting out its timeout, and every check fail."""
    import time
    from types import SimpleNamespace

    broken = SimpleNamespace(source=source, profile_override=None, digest=lambda: "0" * 64)
    inbox: queue.Queue = queue.Queue()
    checker = ReferenceChecker(broken, inbox)
    try:
        began = time.monotonic()
        assert not checker.wait_ready(60.0)
        assert time.monotonic() - began < 30.0
        checker.check(1, 0, _weights(task, 0.01, 5), False)
        failed = _next(inbox, 10.0)
        assert isinstance(failed, CheckerFailure) and (failed.batch, failed.index) == (1, 0)
        assert says in failed.message, failed.message
    finally:
        checker.close()
