"""A candidate on an ensemble of arms: M roll-outs, one cost (skillbus.task.uncertainty).

A task with ``[uncertainty]`` rolls each candidate out on its M arms (``Task.arms``) and
gives the learners one :class:`~skillbus.learn.rollout.RolloutResult` made of them by
:func:`combine`, so every learner (PI2, Bayesian-PI2, ILC, CMA-ES, PI^BB) learns the
ensemble's objective unchanged:

- the arms are ranked worst first: a protective stop before none, then a miss of the
  task's tolerance before a pass, then the higher total cost (ties: the lower arm index);
- the per-step cost and its parts are the mean over the objective's share of that ranking:
  all arms (``mean``), the worst ceil(alpha M) (``cvar``, as EPOpt), or the worst one
  (``worst``); a stop or a miss on one arm thus counts against the candidate;
- the via-point error the learners see (ILC re-conditions on it) is the ensemble's
  correction: the mean error over the arms, or the middle of their range per joint
  (``minimax``: the common shift that minimises the largest error), and half that range
  per joint (``spread``, ILC's per-joint passage reads it); the curve and the stop rule
  see the worst arm's error (:attr:`EnsembleCost.max_via_point_error`);
- the tracking error is the largest over the arms, the stop the worst-ranked arm's, and
  a kept execution is that of the worst-ranked arm.

:func:`combine` is a pure function of the per-arm results in ``Task.arms`` order: in
process, or from a multi-arm job's answer, the same arms give the same bits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from skillbus.learn.rollout import RolloutResult, rollout
from skillbus.task.costs import CostResult
from skillbus.task.spec import Task

__all__ = ["EnsembleCost", "combine", "ensemble_rollout", "rank"]


@dataclass(frozen=True)
class EnsembleCost(CostResult):
    """The cost of a candidate over its arms: ``via_point_error`` is the ensemble's
    correction (the module docstring), ``worst_error`` the largest absolute error of any
    arm, ``spread`` half the range of each joint's error over the arms, shape
    (n_via_points, n_joints): what no common shift of the target removes."""

    worst_error: float = 0.0
    spread: np.ndarray | None = None

    @property
    def max_via_point_error(self) -> float:
        return self.worst_error


def rank(task: Task, arms: Sequence[RolloutResult]) -> list[int]:
    """Arm indices, worst first (stopped, then missing the tolerance, then by total cost)."""
    tolerance = task.learner.tolerance

    def badness(i: int) -> tuple:
        r = arms[i]
        missed = tolerance > 0 and r.cost.max_via_point_error > tolerance
        return (r.stop is not None, missed, r.cost.total, -i)

    return sorted(range(len(arms)), key=badness, reverse=True)


def combine(task: Task, arms: Sequence[RolloutResult]) -> RolloutResult:
    """One result of the per-arm results ``arms`` (in ``task.arms`` order) under the task's objective."""
    u = task.uncertainty
    if u is None:
        raise ValueError(f"task '{task.name}' has no [uncertainty]: nothing to combine")
    if len(arms) != u.size:
        raise ValueError(f"{len(arms)} arm results for task '{task.name}', expected its {u.size} arms")
    order = rank(task, arms)
    share = sorted(order[: u.worst_share])  # averaged in arm order: the same bits whatever the ranking's ties
    per_step = np.mean(np.stack([arms[i].cost.per_step for i in share]), axis=0)
    parts = {name: float(np.mean([arms[i].cost.parts[name] for i in share])) for name in arms[0].cost.parts}
    errors = np.stack([np.asarray(r.cost.via_point_error, dtype=float) for r in arms])
    correction = (np.mean(errors, axis=0) if u.correction == "mean"
                  else 0.5 * (errors.max(axis=0) + errors.min(axis=0)))
    worst = max(r.cost.max_via_point_error for r in arms)
    stopped = next((arms[i].stop for i in order if arms[i].stop is not None), None)
    head = arms[order[0]]
    return RolloutResult(
        cost=EnsembleCost(per_step=per_step, parts=parts, via_point_error=correction, worst_error=worst,
                          spread=0.5 * (errors.max(axis=0) - errors.min(axis=0))),
        tracking_error=max(r.tracking_error for r in arms),
        execution=head.execution,
        q_commanded=head.q_commanded,
        stop=stopped,
        arms=tuple(arms),
    )


def ensemble_rollout(task: Task, weights: np.ndarray, keep_execution: bool = False) -> RolloutResult:
    """``weights`` rolled out on each of the task's arms, combined (:func:`combine`)."""
    return combine(task, [rollout(task.on_arm(sim), weights, keep_execution=keep_execution) for sim in task.arms])
