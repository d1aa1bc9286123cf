"""The adapters between the library's values and the bus's messages.

A roll-out becomes a Result in one place (skillbus.bus.rollout_wire.to_message) and comes back in
one place (from_message); a run's first status is Status.initial. These tests pin that
the round trip through the wire is exact, so the learner's trust checks (which compare
fingerprints, skillbus.bus.dispatch) see the worker's numbers bit for bit.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from skillbus.bus.rollout_messages import STATUS_STATES, Result, Status
from skillbus.bus.rollout_wire import from_message, to_message
from skillbus.bus.wire import decode, encode
from skillbus.learn.rollout import fingerprint, rollout
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", params=[None, "ur5-cb3"], ids=["ideal", "ur5-cb3"])
def task(request):
    return load_task(ROOT / "tasks" / "paper_5_1.toml", profile=request.param)


def _weights(task, scale: float) -> np.ndarray:
    rng = np.random.default_rng(3)
    start = np.repeat(np.asarray(task.skill.start, dtype=float), task.promp.n_basis)
    return start + scale * rng.standard_normal(start.size)


@pytest.mark.parametrize("keep", [False, True], ids=["costs", "with-execution"])
def test_a_rollout_survives_the_wire_bit_for_bit(task, keep):
    r = rollout(task, _weights(task, 0.05), keep_execution=keep)
    msg = to_message(r, "run-1", 7, 3, 2, "w-1", rollout_seconds=0.25, held_seconds=0.5)
    assert (msg.run_id, msg.batch, msg.index, msg.attempt, msg.worker_id, msg.ok) == ("run-1", 7, 3, 2, "w-1", True)
    assert msg.rollout_seconds == 0.25 and msg.held_seconds == 0.5
    back = from_message(decode(encode(msg), Result))
    assert fingerprint(back) == fingerprint(r)
    assert np.array_equal(back.cost.per_step, r.cost.per_step)
    assert back.cost.parts == r.cost.parts
    assert np.array_equal(back.cost.via_point_error, r.cost.via_point_error)
    assert back.tracking_error == r.tracking_error
    assert back.stop == r.stop
    if keep:
        assert r.execution is not None and back.execution is not None and back.q_commanded is not None
        for name in ("t", "q", "qd", "qdd", "torque"):
            assert np.array_equal(getattr(back.execution, name), getattr(r.execution, name)), name
        assert np.array_equal(back.q_commanded, r.q_commanded)
    else:
        assert back.execution is None and back.q_commanded is None and msg.execution is None


def test_the_fingerprint_sees_a_change_in_the_last_bit(task):
    r = rollout(task, _weights(task, 0.05))
    msg = to_message(r, "run-1", 0, 0, 0, "w-1")
    nudged = msg.per_step.copy()
    nudged[len(nudged) // 2] = np.nextafter(nudged[len(nudged) // 2], np.inf)
    forged = Result(**{**msg.__dict__, "per_step": nudged})
    assert fingerprint(from_message(forged)) != fingerprint(r)


def test_an_error_result_is_no_rollout():
    err = Result("run-1", 0, 0, 0, "w-1", ok=False, error="the task could not be fetched")
    with pytest.raises(ValueError, match="the task could not be fetched"):
        from_message(err)


def test_initial_status_has_no_cost_and_zero_counts():
    s = Status.initial("run-1", "paper_5_1", "bayes-pi2", seed=4, max_updates=20)
    assert (s.run_id, s.task, s.algorithm, s.seed, s.max_updates, s.state) == (
        "run-1", "paper_5_1", "bayes-pi2", 4, 20, "starting")
    assert math.isnan(s.cost) and math.isnan(s.via_point_error)
    assert s.update == s.workers_alive == s.rollouts == s.redispatched == s.duplicates == s.rejected == 0
    assert s.verified == s.backups == 0 and s.quarantined == ()
    back = decode(encode(s), Status)
    assert back.run_id == s.run_id and math.isnan(back.cost)
    for state in STATUS_STATES:
        assert Status.initial("r", "t", state=state).state == state
    with pytest.raises(ValueError, match="expected one of"):
        Status.initial("r", "t", state="sleeping")
