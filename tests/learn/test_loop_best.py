"""The learning loop keeps the best noise-free policy and stops at the task's tolerance."""

import dataclasses
import json

import numpy as np
import pytest

from skillbus.learn.loop import learn
from skillbus.task.spec import load_task

from ..conftest import ROOT

TASK = ROOT / "tasks" / "paper_5_1.toml"
pytestmark = pytest.mark.slow


def with_learner(task, **changes):
    return dataclasses.replace(task, learner=dataclasses.replace(task.learner, **changes))


def test_tolerance_stop_fires_after_stop_window_updates_within_tolerance():
    task = with_learner(load_task(TASK, profile="ur5-cb3"), stop_window=3, max_updates=30)
    result = learn(task, "ilc", 0)
    assert result.stop_reason == "tolerance"
    errors = [row["via_point_error"] for row in result.curve]
    assert all(e <= task.learner.tolerance for e in errors[-3:])
    assert not all(e <= task.learner.tolerance for e in errors[-4:])  # it stopped as soon as it could
    assert len(result.curve) < 31


def test_tolerance_zero_disables_the_task_stop():
    task = with_learner(load_task(TASK, profile="ur5-cb3"), stop_window=3, tolerance=0.0, stop_rel_change=0.0)
    result = learn(task, "ilc", 0, max_updates=6)
    assert result.stop_reason == "max_updates" and len(result.curve) == 7


def test_best_policy_is_the_lowest_cost_row_and_survives_a_resume():
    task = with_learner(load_task(TASK, profile="ur5-cb3"), tolerance=0.0, stop_rel_change=0.0)
    checkpoints = []
    full = learn(task, "bayes-pi2", 1, max_updates=6,
                 on_checkpoint=lambda c: checkpoints.append(json.loads(json.dumps(c))))  # as written to disk
    costs = [row["cost"] for row in full.curve]
    assert full.best_update == int(np.argmin(costs))
    assert full.best["cost"] == min(costs)
    # The best weights are the policy of that update: a run stopped there ends with them.
    upto = learn(task, "bayes-pi2", 1, max_updates=max(full.best_update, 1))
    if full.best_update > 0:
        assert np.array_equal(upto.weights, full.best_weights)
    else:
        assert np.array_equal(full.best_weights, full.initial_weights)
    # Resumed from the checkpoint after update 3: the same best, bit for bit.
    resumed = learn(task, "bayes-pi2", 1, max_updates=6, resume=checkpoints[3])
    assert resumed.best_update == full.best_update
    assert np.array_equal(resumed.best_weights, full.best_weights)
    assert np.array_equal(resumed.weights, full.weights)
