"""The overlapped schedule: the noise-free roll-out of update u rides with the batch of
update u + 1, one evaluator call per update, and every result stays bit for bit the
sequential schedule's (curve rows but their wall time, weights, best, stop, checkpoints,
resume)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import skillbus.learn.loop as loop
from skillbus.learn.bbo import CMAES, PIBB
from skillbus.learn.conditioning import Conditioning
from skillbus.learn.ilc import ILC
from skillbus.learn.loop import InProcessEvaluator, keep_flags, learn
from skillbus.learn.pi2_learners import PI2, BayesPI2
from skillbus.task.spec import load_task

from ..conftest import ROOT

TASK = ROOT / "tasks" / "paper_5_1.toml"
K = load_task(TASK).learner.n_rollouts


def task_with(profile=None, **learner):
    task = load_task(TASK, profile=profile)
    return dataclasses.replace(task, learner=dataclasses.replace(task.learner, **learner))


class CountingEvaluator:
    """InProcessEvaluator that records every call: its number of rows and keep flags."""

    def __init__(self) -> None:
        self.inner = InProcessEvaluator()
        self.calls: list[tuple[int, list[bool]]] = []

    def evaluate(self, task, weights, keep_execution=False):
        weights = np.asarray(weights)
        self.calls.append((weights.shape[0], keep_flags(keep_execution, weights.shape[0])))
        return self.inner.evaluate(task, weights, keep_execution)

    @property
    def rows(self) -> int:
        return sum(n for n, _ in self.calls)


@dataclasses.dataclass
class Run:
    result: loop.LearnResult
    evaluator: CountingEvaluator
    updates: list  # (row, mean per-step cost, mean execution kept?, batch) per on_update call
    checkpoints: list  # as written to disk
    learner: object  # the learner learn() ended with


def no_wall(rows):
    return [{k: v for k, v in row.items() if k != "wall_time"} for row in rows]


def no_wall_checkpoints(checkpoints):
    return [{**c, "curve": no_wall(c["curve"])} for c in checkpoints]


def run(monkeypatch, task, algorithm, overlap, **kwargs) -> Run:
    built = []

    def make_learner(*args):
        built.append(real(*args))
        return built[-1]

    real = loop.make_learner
    monkeypatch.setattr(loop, "make_learner", make_learner)
    evaluator, updates, checkpoints = CountingEvaluator(), [], []
    result = learn(
        task, algorithm, 3, evaluator=evaluator, overlap=overlap, keep_mean_execution=True,
        on_update=lambda row, mean, batch: updates.append(
            (dict(row), mean.cost.per_step.copy(), mean.execution is not None, np.array(batch))),
        on_checkpoint=lambda c: checkpoints.append(json.loads(json.dumps(c))), **kwargs)
    monkeypatch.setattr(loop, "make_learner", real)
    return Run(result, evaluator, updates, checkpoints, built[-1])


def assert_same(a: Run, b: Run) -> None:
    ra, rb = a.result, b.result
    assert no_wall(ra.curve) == no_wall(rb.curve)
    assert np.array_equal(ra.weights, rb.weights)
    assert np.array_equal(ra.best_weights, rb.best_weights) and ra.best_update == rb.best_update
    assert ra.stop_reason == rb.stop_reason and ra.n_rollouts == rb.n_rollouts
    assert np.array_equal(ra.final.cost.per_step, rb.final.cost.per_step)
    assert len(a.updates) == len(b.updates) == len(ra.curve)
    for (row_a, cost_a, kept_a, batch_a), (row_b, cost_b, kept_b, batch_b) in zip(a.updates, b.updates, strict=True):
        assert no_wall([row_a]) == no_wall([row_b]) and kept_a and kept_b
        assert np.array_equal(cost_a, cost_b) and np.array_equal(batch_a, batch_b)
    assert no_wall_checkpoints(a.checkpoints) == no_wall_checkpoints(b.checkpoints)
    assert a.learner.state() == b.learner.state()  # state() also proves no ask() is pending


def test_learners_say_whether_they_overlap():
    assert PI2.overlap_evaluation and BayesPI2.overlap_evaluation
    assert CMAES.overlap_evaluation and PIBB.overlap_evaluation
    assert not Conditioning.overlap_evaluation and not ILC.overlap_evaluation


def test_in_process_evaluator_takes_one_keep_flag_per_row():
    task = load_task(TASK)
    w = np.tile(loop.imitate(task, loop.task_demos(task)).mean, (2, 1))
    results = InProcessEvaluator().evaluate(task, w, [False, True])
    assert results[0].execution is None and results[1].execution is not None
    assert np.array_equal(results[0].cost.per_step, results[1].cost.per_step)
    assert keep_flags(True, 3) == [True] * 3 and keep_flags(np.bool_(False), 2) == [False] * 2
    with pytest.raises(ValueError, match="3 flags for 2 rows"):
        InProcessEvaluator().evaluate(task, w, [True, False, True])


@pytest.mark.slow
@pytest.mark.parametrize("algorithm, profile", [("pi2", None), ("bayes-pi2", None), ("bayes-pi2", "ur5-cb3"),
                                                ("cma-es", None), ("pibb", None)])
def test_overlapped_schedule_is_bit_identical_with_one_call_per_update(monkeypatch, algorithm, profile):
    n = 3
    task = task_with(profile, tolerance=0.0, stop_rel_change=0.0)
    over = run(monkeypatch, task, algorithm, True, max_updates=n)
    seq = run(monkeypatch, task, algorithm, False, max_updates=n)
    assert_same(over, seq)
    assert over.result.stop_reason == "max_updates" and over.result.curve[-1]["update"] == n
    assert over.result.discarded_rollouts == seq.result.discarded_rollouts == 0
    # Sequential: imitation, then batch and lone noise-free per update, then the final.
    assert len(seq.evaluator.calls) == 2 * n + 2
    # Overlapped: batch u + 1 with the noise-free row u (u = 0: the imitation), the last
    # noise-free row alone, the final. The same roll-outs; only the noise-free row keeps its execution.
    assert over.evaluator.calls == [(K + 1, [False] * K + [True])] * n + [(1, [True]), (1, [True])]
    assert over.evaluator.rows == seq.evaluator.rows == 1 + n * (K + 1) + 1


@pytest.mark.slow
@pytest.mark.parametrize("algorithm, profile, changes, stop", [
    ("pi2", None, {"tolerance": 0.0, "stop_rel_change": 0.2, "stop_window": 2}, "converged"),
    ("bayes-pi2", "ur5-cb3", {"tolerance": 0.2, "stop_window": 1}, "tolerance"),
    ("cma-es", None, {"tolerance": 0.0, "stop_rel_change": 0.2, "stop_window": 2}, "converged"),
])
def test_a_stop_discards_the_batch_beside_its_row_and_ends_as_the_sequential_run(
        monkeypatch, algorithm, profile, changes, stop):
    task = task_with(profile, **changes)
    over = run(monkeypatch, task, algorithm, True, max_updates=6)
    seq = run(monkeypatch, task, algorithm, False, max_updates=6)
    assert_same(over, seq)  # the learner each run ends with included
    last = over.result.curve[-1]["update"]
    assert over.result.stop_reason == stop and 1 < last < 6
    assert over.result.discarded_rollouts == K and seq.result.discarded_rollouts == 0
    assert over.result.n_rollouts == last * K
    assert len(over.evaluator.calls) == last + 2 and len(seq.evaluator.calls) == 2 * last + 2
    # Resumed (either schedule) from a checkpoint before the stop: the same stop, bit for bit.
    for overlap in (True, False):
        again = run(monkeypatch, task, algorithm, overlap, max_updates=6, resume=over.checkpoints[1])
        assert no_wall(again.result.curve) == no_wall(over.result.curve)
        assert np.array_equal(again.result.weights, over.result.weights)
        assert again.result.stop_reason == stop and again.learner.state() == over.learner.state()


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["bayes-pi2", "cma-es"])
def test_resume_from_an_overlapped_checkpoint_gives_the_uninterrupted_run(monkeypatch, algorithm):
    task = task_with(None, tolerance=0.0, stop_rel_change=0.0)
    full = run(monkeypatch, task, algorithm, True, max_updates=4)
    for overlap in (True, False):
        resumed = run(monkeypatch, task, algorithm, overlap, max_updates=4, resume=full.checkpoints[2])
        r, f = resumed.result, full.result
        assert no_wall(r.curve) == no_wall(f.curve)
        assert np.array_equal(r.weights, f.weights) and np.array_equal(r.best_weights, f.best_weights)
        assert r.best_update == f.best_update and r.n_rollouts == f.n_rollouts == 4 * K
        assert resumed.learner.state() == full.learner.state()
        # Its checkpoints are the uninterrupted run's from there on (the first rewrites the one it started from).
        assert no_wall_checkpoints(resumed.checkpoints) == no_wall_checkpoints(full.checkpoints[2:])


@pytest.mark.parametrize("algorithm, updates, calls", [("ilc", 2, 6), ("conditioning", None, 4)])
def test_learners_that_do_not_overlap_keep_the_sequential_calls(monkeypatch, algorithm, updates, calls):
    task = task_with(None, tolerance=0.0, stop_rel_change=0.0)
    over = run(monkeypatch, task, algorithm, True, max_updates=updates)
    seq = run(monkeypatch, task, algorithm, False, max_updates=updates)
    assert_same(over, seq)
    assert over.evaluator.calls == seq.evaluator.calls and len(over.evaluator.calls) == calls
