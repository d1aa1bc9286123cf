"""One roll-out: (task, weights) -> result. What a rollout worker calls, unchanged.

The ProMP weights give the commanded trajectory (positions, velocities and
accelerations from the analytic basis derivatives); the simulated UR5 executes it from
rest at the skill's start; the cost (Eq. 17) is computed from what was executed.

The result depends on (task, weights) only. The one thing kept between calls is a
per-process cache of loaded simulators (loading the URDF takes ~0.3 s); every execution
restores the simulator to its freshly loaded state first, so the cache cannot change a
result (tests/robot/test_ur5.py checks this bit for bit, in one and in two processes).
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from skillbus.primitives.promp import BasisFunctions
from skillbus.robot.model import N_JOINTS
from skillbus.robot.profiles import ProtectiveStop, SimConfig
from skillbus.robot.sim import Execution, UR5Sim
from skillbus.task.costs import CostResult, via_point_cost
from skillbus.task.spec import Task

__all__ = ["RolloutResult", "Solver", "rollout", "commanded_trajectory", "simulator", "fingerprint",
           "arms_fingerprint", "arms_fingerprint_of", "check_finite"]

_SIMULATORS: OrderedDict[SimConfig, UR5Sim] = OrderedDict()
#: Simulators a process keeps (an ensemble's arms each need one, ~140 MB each on a UR
#: profile); the least recently used beyond it is closed. ``SKILLBUS_SIMULATORS`` sets it
#: (an ensemble larger than the cache reloads the URDF for each arm, ~0.3 s). A roll-out
#: starts from the freshly loaded state whatever the cache: it changes no result.
MAX_SIMULATORS = int(os.environ.get("SKILLBUS_SIMULATORS", "16"))


def simulator(config: SimConfig) -> UR5Sim:
    """The process's simulator for ``config``, created on first use."""
    sim = _SIMULATORS.get(config)
    if sim is None:
        sim = _SIMULATORS[config] = UR5Sim(config)
        while len(_SIMULATORS) > MAX_SIMULATORS:
            _SIMULATORS.popitem(last=False)[1].close()
    else:
        _SIMULATORS.move_to_end(config)
    return sim


@dataclass(frozen=True)
class RolloutResult:
    """Outcome of one roll-out.

    Attributes
    ----------
    cost : CostResult
        Per-step cost, named parts and via-point errors, from the executed motion.
    tracking_error : float
        Largest |executed - commanded| joint position over the roll-out (rad).
    execution : Execution or None
        The executed trajectory, when asked for.
    q_commanded : array, shape (n_steps, 6), or None
        The commanded positions, when the execution is kept.
    stop : ProtectiveStop or None
        UR profiles: the protective stop that ended the roll-out early.
    arms : tuple of RolloutResult
        A candidate on an ensemble (skillbus.learn.ensemble): its roll-out on each arm,
        in ``Task.arms`` order, of which the fields above are combined; () for one arm.
    """

    cost: CostResult
    tracking_error: float
    execution: Execution | None = None
    q_commanded: np.ndarray | None = None
    stop: ProtectiveStop | None = None
    arms: tuple[RolloutResult, ...] = ()


class Solver(Protocol):
    """What executes a task's weights and reports what was executed (dmpbbo's TaskSolver):
    :func:`rollout` on the simulated UR5 here; a real arm, reached through its controller,
    drops in where it is (a worker takes one). A solver's result depends on (task,
    weights) only when it is deterministic; the trust checks rely on that."""

    def __call__(self, task: Task, weights: np.ndarray, keep_execution: bool = False) -> RolloutResult: ...


def check_finite(r: RolloutResult) -> None:
    """Raise ValueError unless every cost of ``r`` is finite: the rule by which a worker
    answers with an error and the learner's checker fails a check (docs/protocol.md)."""
    if not (np.all(np.isfinite(r.cost.per_step)) and all(np.isfinite(v) for v in r.cost.parts.values())
            and np.all(np.isfinite(r.cost.via_point_error))):
        raise ValueError("the roll-out's cost is not finite (weights far outside any motion the UR5 can "
                         "make?); expected finite costs")


def fingerprint(r: RolloutResult) -> str:
    """SHA-256 of a roll-out's numbers (cost per step and parts, via-point errors, tracking
    error, protective stop): equal fingerprints, bit-identical results. The learner's trust
    checks compare these (skillbus.bus.dispatch). A result combined from an ensemble's arms
    (``r.arms``) covers each arm's fingerprint too; one of a single arm is just its own."""
    h = _numbers_hash(r)
    if r.arms:
        h.update(arms_fingerprint(r.arms).encode())
    return h.hexdigest()


def arms_fingerprint(arms: Sequence[RolloutResult]) -> str:
    """SHA-256 of the roll-outs of one weight vector on several arms (a job with arms), in
    their order: each arm's :func:`fingerprint`; equal fingerprints, bit-identical arms."""
    return arms_fingerprint_of([fingerprint(r) for r in arms])


def arms_fingerprint_of(fingerprints: Sequence[str]) -> str:
    """:func:`arms_fingerprint` from the arms' own fingerprints, for a caller that has them."""
    h = hashlib.sha256(b"arms")
    for f in fingerprints:
        h.update(f.encode())
    return h.hexdigest()


def _numbers_hash(r: RolloutResult):
    h = hashlib.sha256()
    for arr in (r.cost.per_step, r.cost.via_point_error):
        a = np.ascontiguousarray(np.asarray(arr, dtype="<f8"))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr(sorted((k, float(v).hex()) for k, v in r.cost.parts.items())).encode())
    h.update(float(r.tracking_error).hex().encode())
    h.update(repr(None if r.stop is None else sorted(r.stop.to_dict().items())).encode())
    return h


@functools.lru_cache(maxsize=16)
def _basis_matrices(n_basis: int, duration: float, n_steps: int, control_rate: float):
    """psi, dpsi/dt, d2psi/dt2 at the control steps, each (n_steps, n_basis), read-only."""
    t = np.arange(n_steps) * (1.0 / control_rate)  # exactly Task.time_grid()
    mats = BasisFunctions(n_basis, duration).all(t)
    for m in mats:
        m.setflags(write=False)
    return mats


def commanded_trajectory(task: Task, weights: np.ndarray):
    """q, qd, qdd commanded by ``weights`` at the task's control times, each (n_steps, 6)."""
    weights = np.asarray(weights, dtype=float)
    n_basis = task.promp.n_basis
    if weights.shape != (task.n_weights,):
        raise ValueError(f"weights have shape {weights.shape}, expected ({task.n_weights},)")
    psi, psi1, psi2 = _basis_matrices(n_basis, task.skill.duration, task.n_steps, task.sim.control_rate)
    W = weights.reshape(N_JOINTS, n_basis).T
    return psi @ W, psi1 @ W, psi2 @ W


def rollout(task: Task, weights: np.ndarray, keep_execution: bool = False, sim: UR5Sim | None = None) -> RolloutResult:
    """Execute ``weights`` on the simulated UR5 and cost what it did.

    Parameters
    ----------
    task : Task
    weights : array, shape (task.n_weights,) = (N_JOINTS * n_basis,)
        Joint-major stacked ProMP weights.
    keep_execution : bool
        Keep the executed trajectory in the result (costly to ship over the bus).
    sim : UR5Sim, optional
        The simulator to use (one of ``task.sim``'s configuration); by default this
        process's cached one. A thread that rolls out beside another needs its own.

    Returns
    -------
    RolloutResult
    """
    weights = np.asarray(weights, dtype=float)
    if not np.all(np.isfinite(weights)):
        raise ValueError("weights contain NaN or inf, expected finite values")
    task.require_resolved()  # a Cartesian via-point must be solved to joints before anything is costed
    q_cmd, qd_cmd, qdd_cmd = commanded_trajectory(task, weights)
    # The ideal profile starts at rest at skill.start (v0.1). A UR program first moves the
    # arm to the trajectory's first point (movej), then streams it with servoj: a UR
    # profile starts at rest there, and a perturbed first basis weight is no jump at t = 0.
    start = q_cmd[0] if task.sim.is_ur else np.array(task.skill.start)
    executed = (sim or simulator(task.sim)).execute(q_cmd, qd_cmd, start)
    cost = via_point_cost(
        executed.q,
        executed.qd,
        executed.qdd,
        qdd_cmd,
        task.sim.control_rate,
        [v.time for v in task.via_points],
        np.array([v.q for v in task.via_points]),
        np.array(task.skill.goal),
        task.cost,
        stop_step=None if executed.stop is None else executed.stop.step,
        stop_cost=task.sim.protective_stop_cost,
        stop_severity=1.0 if executed.stop is None else executed.stop.severity,
    )
    tracking = float(np.abs(executed.q[1:] - q_cmd[1:]).max())
    if keep_execution:
        return RolloutResult(cost, tracking, executed, q_cmd, stop=executed.stop)
    return RolloutResult(cost, tracking, stop=executed.stop)
