"""The learning loop: imitation, then policy improvement, roll-outs through an evaluator.

The loop does not know where roll-outs run. An *evaluator* maps a batch of weight
vectors to their roll-out results in the same order; :class:`InProcessEvaluator` runs
them here, one after the other, and the distributed evaluator (over Zenoh) runs them on
workers. Whatever the evaluator, the same task, algorithm and seed give the same
weights bit for bit: all randomness is drawn by the learner, and a roll-out is a pure
function of (task, weights).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from skillbus.demos.formats import Demonstration, simulate_demos
from skillbus.errors import UsageError
from skillbus.learn.learner import LearnerParams, make_learner, relative_change
from skillbus.learn.rollout import RolloutResult, rollout
from skillbus.primitives.promp import ProMP
from skillbus.task.costs import PART_NAMES
from skillbus.task.spec import Task

__all__ = ["Evaluator", "InProcessEvaluator", "LearnResult", "learn", "imitate", "keep_flags", "task_demos"]


class Evaluator(Protocol):
    def evaluate(self, task: Task, weights: np.ndarray,
                 keep_execution: bool | Sequence[bool] = False) -> list[RolloutResult]:
        """Roll out each row of ``weights`` (shape (K, n_weights)); results in row order.

        ``keep_execution`` is one flag for every row, or a sequence of K flags, one per
        row (:func:`keep_flags`): the loop sends a batch and a noise-free policy in one
        call, and only the noise-free row needs its executed trajectory.
        """


def keep_flags(keep_execution: bool | Sequence[bool], n_rows: int) -> list[bool]:
    """The ``keep_execution`` flag of each of ``n_rows`` rows: a bool applies to all of them.

    Raises
    ------
    ValueError
        If a sequence does not hold exactly one flag per row.
    """
    if isinstance(keep_execution, (bool, np.bool_)):
        return [bool(keep_execution)] * n_rows
    flags = [bool(k) for k in keep_execution]
    if len(flags) != n_rows:
        raise ValueError(f"keep_execution holds {len(flags)} flags for {n_rows} rows of weights, "
                         "expected one bool, or one flag per row")
    return flags


class InProcessEvaluator:
    """Roll-outs in this process, one after the other (a task with ``[uncertainty]``:
    each candidate on all its arms, skillbus.learn.ensemble)."""

    def evaluate(self, task: Task, weights: np.ndarray,
                 keep_execution: bool | Sequence[bool] = False) -> list[RolloutResult]:
        weights = np.asarray(weights)
        flags = keep_flags(keep_execution, weights.shape[0])
        if task.uncertainty is not None:  # each candidate on every arm of the ensemble
            from skillbus.learn.ensemble import ensemble_rollout

            return [ensemble_rollout(task, w, keep_execution=keep) for w, keep in zip(weights, flags, strict=True)]
        return [rollout(task, w, keep_execution=keep) for w, keep in zip(weights, flags, strict=True)]


@dataclass
class LearnResult:
    """Everything a run produced.

    Attributes
    ----------
    curve : list of dict
        One row per evaluation of the noise-free mean: row 0 is the imitation result
        (update 0), row u the policy after update u. Keys: skillbus.runs.folder.CURVE_COLUMNS.
    promp : ProMP
    initial_weights, weights : arrays, shape (n_weights,)
    final : RolloutResult
        Roll-out of the final (last) weights, with the executed trajectory.
    stop_reason : str
    demos : list of Demonstration
    best_weights : array, shape (n_weights,)
        The noise-free policy of lowest cost among the curve's rows (the imitation
        included): the last policy is not always the best one seen.
    best_update : int
        The curve row ``best_weights`` was evaluated at.
    discarded_rollouts : int
        Exploration roll-outs evaluated but never told to the learner: with the
        overlapped schedule, the batch sent beside the noise-free evaluation on which a
        stop test fired. Not counted in the curve's ``rollouts``.
    """

    curve: list[dict]
    promp: ProMP
    initial_weights: np.ndarray
    weights: np.ndarray
    final: RolloutResult
    stop_reason: str
    demos: list[Demonstration] = field(default_factory=list)
    best_weights: np.ndarray | None = None
    best_update: int = 0
    discarded_rollouts: int = 0

    @property
    def best(self) -> dict:
        """The curve row of the best policy."""
        return self.curve[self.best_update]

    @property
    def n_rollouts(self) -> int:
        return int(self.curve[-1]["rollouts"])


def task_demos(task: Task) -> list[Demonstration]:
    """The skill's simulated kinesthetic demonstrations, seeded by ``skill.demo_seed``."""
    rng = np.random.default_rng(task.skill.demo_seed)
    s = task.skill
    return simulate_demos(s.start, s.goal, s.duration, s.n_demos, rng, variation=s.demo_variation)


def imitate(task: Task, demos: Sequence[Demonstration]) -> ProMP:
    """Imitation (Sect. 2): the ProMP of the demonstrations, with the task's prior."""
    p = task.promp
    return ProMP.from_demos(
        [(d.t, d.q) for d in demos], p.n_basis, task.skill.duration, ridge=p.ridge, prior_std=p.prior_std
    )


def _row(update: int, rollouts: int, sigma: float, result: RolloutResult, wall: float,
         batch: Sequence[RolloutResult] = ()) -> dict[str, Any]:
    row: dict[str, Any] = {
        "update": update,
        "rollouts": rollouts,
        "sigma": sigma,
        "cost": result.cost.total,
        "via_point_error": result.cost.max_via_point_error,
        "tracking_error": result.tracking_error,
        "wall_time": wall,
    }
    row.update({name: result.cost.parts[name] for name in PART_NAMES})
    # Protective stops (UR profiles): of the noise-free policy, and among the batch's roll-outs.
    row["stop"] = "" if result.stop is None else result.stop.reason
    row["batch_stops"] = sum(r.stop is not None for r in batch)
    return row


def _best(curve: Sequence[dict]) -> int:
    """Index of the curve row of lowest cost (the first of equals)."""
    return min(range(len(curve)), key=lambda i: (curve[i]["cost"], i))


def _stop_test(curve: Sequence[dict], params: LearnerParams) -> str | None:
    """The stop rule on the curve so far: "tolerance", "converged", or None (go on)."""
    window = params.stop_window
    # The task is done: the noise-free policy passes every via-point within the task's
    # tolerance for stop_window updates in a row.
    if params.tolerance > 0 and len(curve) > window and all(
        c["via_point_error"] <= params.tolerance and not c["stop"] for c in curve[-window:]
    ):
        return "tolerance"
    # Or the cost no longer changes (Algorithm 1, line 7), for stop_window updates in a row.
    tol = params.stop_rel_change
    if tol > 0 and len(curve) > window + 1:
        recent = [c["cost"] for c in curve[-window - 1 :]]
        if all(relative_change(a, b) < tol for a, b in itertools.pairwise(recent)):
            return "converged"
    return None


@dataclass(frozen=True)
class _Policy:
    """A policy whose noise-free evaluation (its curve row) is still to come.

    Attributes
    ----------
    update : int
        Its curve row (0: the imitation).
    weights : array, shape (n_weights,)
    state : dict
        ``learner.state()`` right after the ``tell()`` that produced it (before any
        ``ask()`` for the imitation): what its checkpoint holds.
    rollouts : int
        Exploration roll-outs up to and including its update.
    sigma : float
        The exploration scale its update sampled with (the learner's at the imitation).
    batch : array, shape (K, n_weights)
        The weights of the batch that produced it ((0, n_weights) for the imitation).
    results : sequence of RolloutResult
        Their roll-outs, in order.
    """

    update: int
    weights: np.ndarray
    state: dict
    rollouts: int
    sigma: float
    batch: np.ndarray
    results: Sequence[RolloutResult]


def learn(
    task: Task,
    algorithm: str,
    seed: int,
    evaluator: Evaluator | None = None,
    demos: Sequence[Demonstration] | None = None,
    max_updates: int | None = None,
    on_update: Callable[[dict, RolloutResult, np.ndarray], None] | None = None,
    keep_mean_execution: bool = False,
    resume: dict | None = None,
    on_checkpoint: Callable[[dict], None] | None = None,
    overlap: bool = True,
    init: dict | None = None,
) -> LearnResult:
    """Learn the task: imitation, then PI2, Bayesian-PI2 or one-shot conditioning.

    Schedules. An update is: ask the learner for its batch, roll it out, tell the
    learner the costs, roll out the new policy noise-free (its curve row), then the
    stop tests on the curve. *Sequential*: each update makes two dependent evaluator
    calls, the batch and then the lone noise-free roll-out. *Overlapped* (``overlap``,
    for the learners whose ``overlap_evaluation`` is True): the noise-free roll-out of
    the policy after update u (u = 0 is the imitation) is the last row of the
    evaluator call that rolls out the batch of update u + 1, so an update costs one
    call and the noise-free roll-out runs beside the batch; after the last update it
    goes alone. Both schedules make the learner calls ask(1), tell(1), ask(2), tell(2),
    ... in the same order with the same costs (the learner does no I/O and draws its
    randomness only in ``ask()``; a roll-out is a pure function of task and weights),
    so every weight, curve row (``wall_time`` aside), ``on_update`` call and checkpoint
    is the same, bit for bit. Row u is built, given to ``on_update`` and checkpointed
    only once its noise-free roll-out is known, from what was saved right after
    ``tell(u)``: its sigma, roll-out count, batch and ``learner.state()``.

    The one difference is a stop test firing on row u: the overlapped schedule has then
    already called ``ask(u + 1)`` (it advanced the learner's rng) and rolled that batch
    out. The batch is discarded, never told (``LearnResult.discarded_rollouts``), and
    the learner is rebuilt and restored from the state saved after ``tell(u)``: by the
    Learner contract (``state()`` after a ``tell()`` given to ``restore()`` of a freshly
    built learner continues bit-identically) it is then the learner the sequential run
    ends with, whatever happened after that state was taken. A fresh learner, not
    ``restore()`` on the same one, because a restore need not clear a pending ``ask()``.

    Parameters
    ----------
    task : Task
    algorithm : str
        One of skillbus.learn.learner.ALGORITHMS.
    seed : int
        Seeds the learner's exploration noise.
    evaluator : Evaluator, optional
        Where roll-outs run; in-process by default.
    demos : sequence of Demonstration, optional
        Defaults to the skill's simulated demonstrations.
    max_updates : int, optional
        Overrides ``task.learner.max_updates``.
    on_update : callable, optional
        ``on_update(row, mean_result, batch)`` after every evaluation of the noise-free
        policy: its curve row, its roll-out, and the weights of the batch that led to it
        (shape (K, n_weights); (0, n_weights) for the imitation row).
    keep_mean_execution : bool
        Return the executed trajectory of every noise-free roll-out (for live views);
        it changes no result.
    resume : dict, optional
        A checkpoint given to ``on_checkpoint`` by an earlier call with the same task,
        algorithm, seed and demos (under either schedule): learning continues after its
        last update and ends bit-identical to an uninterrupted run.
    on_checkpoint : callable, optional
        Called with a JSON-safe checkpoint after the imitation and after every update.
    overlap : bool
        Use the overlapped schedule where the learner allows it (``False``: always
        sequential). It changes no result, only how roll-outs are grouped into
        evaluator calls (and the wall time).
    init : dict, optional
        Another run's learner state (its checkpoint's ``learner``) to start from on a new
        plant, e.g. a simulated skill's state for a run on the real arm: the learner's
        ``start_from(init)`` (ILC's: its policy and target, its gain anew, the passage
        speed kept), and the curve starts at update 0 with that policy. The demos must
        be that run's. Not with ``resume``.
    """
    task.require_resolved()  # Cartesian via-points: skillbus.task.cartesian.resolve_task first
    evaluator = evaluator or InProcessEvaluator()
    params = task.learner
    if max_updates is not None:  # the task itself is unchanged: its digest is its identity on the bus
        params = dataclasses.replace(params, max_updates=max_updates)
    demos = list(demos) if demos is not None else task_demos(task)
    started = time.perf_counter()

    # 1. Imitation: the ProMP of the demonstrations; its mean is the first policy.
    promp = imitate(task, demos)

    def new_learner():
        return make_learner(algorithm, promp, task.via_points, task.time_grid(), params, np.random.default_rng(seed))

    learner = new_learner()
    overlap = overlap and learner.overlap_evaluation
    n_weights = learner.weights.shape[0]
    pending: _Policy | None  # the policy whose curve row is next, until its roll-out is known

    def checkpoint(state: dict, rollouts: int) -> None:
        if on_checkpoint:
            # The curve so far, not the live list: a callback that keeps checkpoints keeps each as it was.
            on_checkpoint({"learner": state, "curve": list(curve), "rollouts": rollouts,
                           "best_weights": best_weights.tolist()})

    if init is not None:
        if resume is not None:
            raise ValueError("init and resume are exclusive: a resumed run continues from its own checkpoint")
        start_from = getattr(learner, "start_from", None)
        if start_from is None:
            raise UsageError(f"{algorithm} cannot start from another run's state (init); ilc can")
        start_from(init)
    if resume is None:
        curve: list[dict] = []
        rollouts = 0
        best_weights = np.array(learner.weights)
        pending = _Policy(0, np.array(learner.weights), learner.state(), 0, learner.sigma,
                          np.empty((0, n_weights)), ())
    else:
        learner.restore(resume["learner"])
        curve = [dict(row) for row in resume["curve"]]
        rollouts = int(resume["rollouts"])
        started -= curve[-1]["wall_time"]  # wall time goes on from the interrupted run
        best_weights = np.array(resume.get("best_weights", learner.weights), dtype=float)
        pending = None
        checkpoint(learner.state(), rollouts)

    stop_reason = "max_updates"
    discarded = 0
    while pending is not None or not learner.finished:
        # 2. Sample the K perturbed policies of the next update; the sequential schedule
        #    first finishes the pending policy's row.
        batch = learner.ask() if not learner.finished and (pending is None or overlap) else None
        # 3. Roll them out, and the pending policy noise-free as the last row, in one call.
        rows = [batch] if batch is not None else []
        flags = [False] * len(batch) if batch is not None else []
        if pending is not None:
            rows.append(pending.weights[None, :])
            flags.append(keep_mean_execution)
        keep = flags if len(set(flags)) > 1 else bool(flags and flags[0])  # one bool when they agree
        results = evaluator.evaluate(task, np.vstack(rows), keep_execution=keep)
        if pending is not None:
            # 4. The pending policy's row: the learning curve, its checkpoint, the stop rule.
            mean_result, results = results[-1], results[:-1]
            curve.append(_row(pending.update, pending.rollouts, pending.sigma, mean_result,
                              time.perf_counter() - started, pending.results))
            if _best(curve) == len(curve) - 1:
                best_weights = np.array(pending.weights)
            if on_update:
                on_update(curve[-1], mean_result, pending.batch)
            checkpoint(pending.state, pending.rollouts)
            reason = _stop_test(curve, params)
            if reason is not None:
                stop_reason = reason
                if batch is not None:  # overlapped: the batch beside this row is never told
                    discarded += len(batch)
                    learner = new_learner()
                    learner.restore(pending.state)
                break
            pending = None
        if batch is None:
            continue
        # 5. Update the policy from the per-step costs (and, for ILC, the executed via-point errors).
        rollouts += len(results)
        costs = np.array([r.cost.per_step for r in results]).reshape(len(results), task.n_steps)
        via_errors = np.array([r.cost.via_point_error for r in results]).reshape(
            len(results), len(task.via_points), len(task.skill.start))
        sigma_used = learner.sigma
        worst = np.array([r.cost.max_via_point_error for r in results])  # an ensemble's worst arm
        spreads = [getattr(r.cost, "spread", None) for r in results]  # an ensemble's, per joint
        spread = None if any(x is None for x in spreads) else np.array(spreads).reshape(via_errors.shape)
        weights = learner.tell(costs, via_errors, worst_errors=worst, via_point_spreads=spread)
        pending = _Policy(learner.n_updates, weights, learner.state(), rollouts, sigma_used, batch, results)
    if algorithm == "conditioning":
        stop_reason = "one_shot"

    final = evaluator.evaluate(task, learner.weights[None, :], keep_execution=True)[0]
    return LearnResult(
        curve=curve,
        promp=promp,
        initial_weights=np.array(promp.mean),
        weights=np.array(learner.weights),
        final=final,
        stop_reason=stop_reason,
        demos=demos,
        best_weights=best_weights,
        best_update=_best(curve),
        discarded_rollouts=discarded,
    )
