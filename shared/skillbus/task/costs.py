"""Via-point task cost (paper Eqs. 10, 11 and 17), computed from an executed trajectory.

Pure numpy. The cost is returned per time step (PI2 needs the immediate cost of every
step for the cost-to-go S(tau_i), Eq. 8) and as named parts whose sum is the total.

Eq. 17, with the sums over all six joints (the text's "1 to 3" is a typo):

    smoothness   0.5 sum_j sum_i [ alpha * xdd_j(i)^2 + a_j(i)^2 ]
    via_point    K_v sum_j (x_j(t_v) - xv_j)^2        at the via-point's time t_v
    terminal     K_g sum_j [ xd_j(N)^2 + (x_j(N) - xg_j)^2 ]

and, beyond the paper, on the UR profiles (docs/algorithms.md, "Execution profiles"):

    protective_stop  K_s (1 + (N - m) / N) * severity  at the stop's step m (0 without a stop)

xdd is the executed joint acceleration, a the commanded (ProMP) acceleration. Eq. 17
sums over time indices without a dt, and so do we: the cost depends on the control
rate, which is part of the task.

Via-point times need not fall on the control grid (1.5 s at 125 Hz lies between steps
187 and 188). x_j(t_v) is then the cubic Hermite interpolation of the executed positions
and velocities of the two neighbouring steps, and the term is charged to the later step
m = ceil(t_v * rate), so the cost-to-go of every step up to m contains it. Snapping t_v
to the nearest step instead would shift the via-point by up to half a step (4 ms, a
2 mrad miss at 0.5 rad/s), more than the precision the learners reach.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CostWeights", "CostResult", "PART_NAMES", "via_point_cost", "via_point_steps", "interpolate_state"]

#: Names of the cost parts, in the order they are stored next to the total.
PART_NAMES = ("smoothness", "via_point", "terminal", "protective_stop")


@dataclass(frozen=True)
class CostWeights:
    """Weights of Eq. 17.

    Attributes
    ----------
    accel : float
        alpha, weight of the executed acceleration. The paper prints it as the garbled
        "0^3"; we read it as 10^3, one lost character (docs/algorithms.md gives the
        measurements behind the choice: with 1e-3 nothing holds the motion at the
        robot's start and PI2's exploration makes it jump there).
    via_point : float
        K of Eq. 11 (1e10 in Eq. 17).
    terminal : float
        K1 = K2 of Eq. 10 (1e3 in Eq. 17).
    """

    accel: float = 1e3
    via_point: float = 1e10
    terminal: float = 1e3

    def __post_init__(self) -> None:
        for name in ("accel", "via_point", "terminal"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"cost weight '{name}' is {value}, expected a finite number >= 0")


@dataclass(frozen=True)
class CostResult:
    """Cost of one roll-out.

    Attributes
    ----------
    per_step : array, shape (n_steps,)
        Immediate cost of every time step, the via-point and terminal terms included at
        their steps; ``per_step.sum() == total`` up to rounding.
    parts : dict of str to float
        The named parts of ``PART_NAMES``.
    via_point_error : array, shape (n_via_points, n_joints)
        Executed minus desired position at each via-point (rad).
    """

    per_step: np.ndarray
    parts: dict
    via_point_error: np.ndarray

    @property
    def total(self) -> float:
        return float(sum(self.parts.values()))

    @property
    def max_via_point_error(self) -> float:
        """Largest absolute joint error over all via-points (rad); 0 without via-points."""
        return float(np.abs(self.via_point_error).max()) if self.via_point_error.size else 0.0


def via_point_steps(times: Sequence[float], control_rate: float, n_steps: int) -> np.ndarray:
    """Step m = ceil(t_v * rate) each via-point's cost is charged to, shape (n_via_points,)."""
    scaled = np.asarray(times, dtype=float) * control_rate
    steps = np.ceil(scaled - 1e-9).astype(int)
    if np.any(steps < 0) or np.any(steps >= n_steps):
        raise ValueError(f"via-point steps {steps.tolist()} outside 0..{n_steps - 1}")
    return steps


def interpolate_state(
    q: np.ndarray, qd: np.ndarray, control_rate: float, times: Sequence[float]
) -> np.ndarray:
    """Positions at arbitrary times by cubic Hermite interpolation between steps.

    Parameters
    ----------
    q, qd : arrays, shape (n_steps, n_joints)
        Positions and velocities at t_i = i / control_rate.
    control_rate : float
    times : sequence of float, within [0, (n_steps - 1) / control_rate]

    Returns
    -------
    q_at : array, shape (len(times), n_joints)
    """
    dt = 1.0 / control_rate
    out = np.empty((len(times), q.shape[1]))
    for row, time in enumerate(times):
        x = float(time) * control_rate
        i0 = min(int(np.floor(x + 1e-9)), q.shape[0] - 1)
        s = x - i0
        if s <= 1e-9 or i0 == q.shape[0] - 1:
            out[row] = q[i0]
            continue
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        out[row] = h00 * q[i0] + h10 * dt * qd[i0] + h01 * q[i0 + 1] + h11 * dt * qd[i0 + 1]
    return out


def via_point_cost(
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    qdd_commanded: np.ndarray,
    control_rate: float,
    via_times: Sequence[float],
    via_q: np.ndarray,
    goal: np.ndarray,
    weights: CostWeights,
    stop_step: int | None = None,
    stop_cost: float = 0.0,
    stop_severity: float = 1.0,
) -> CostResult:
    """Cost of Eq. 17 from an executed trajectory.

    Parameters
    ----------
    q, qd, qdd : arrays, shape (n_steps, n_joints)
        Executed positions (rad), velocities (rad/s), accelerations (rad/s^2).
    qdd_commanded : array, shape (n_steps, n_joints)
        Commanded (ProMP) accelerations, the a_j(i) of Eq. 17.
    control_rate : float
        Hz; sample i is at t = i / control_rate.
    via_times : sequence of float, length n_via_points
        Time t_v of each via-point (s).
    via_q : array, shape (n_via_points, n_joints)
        Desired joint positions at the via-points.
    goal : array, shape (n_joints,)
        Goal position x_g.
    weights : CostWeights
    stop_step : int, optional
        Control step of a protective stop (UR profiles): ``stop_cost * (1 + fraction of
        the motion left) * stop_severity`` is charged to it, so an early stop costs up
        to twice a late one and the cost-to-go of every step before the stop contains it.
    stop_cost : float
    stop_severity : float
        >= 1: how far past its limit the stop went (value / limit for a speed or
        acceleration limit, 1 for a contact). Roll-outs that all stop then still differ
        in cost, the least violent the cheapest, so a learner moves away from the stops.

    Returns
    -------
    CostResult
    """
    q = np.asarray(q, dtype=float)
    n_steps, n_joints = q.shape
    for name, arr in (("qd", qd), ("qdd", qdd), ("qdd_commanded", qdd_commanded)):
        if np.shape(arr) != q.shape:
            raise ValueError(f"{name} has shape {np.shape(arr)}, expected {q.shape}")
    via_q = np.asarray(via_q, dtype=float).reshape(-1, n_joints)
    if via_q.shape[0] != len(via_times):
        raise ValueError(f"{via_q.shape[0]} via-point targets for {len(via_times)} via-point times")
    via_steps = via_point_steps(via_times, control_rate, n_steps)

    smooth = 0.5 * (weights.accel * np.square(qdd) + np.square(qdd_commanded)).sum(axis=1)
    per_step = smooth.copy()

    via_error = interpolate_state(q, np.asarray(qd, dtype=float), control_rate, via_times) - via_q
    via_terms = weights.via_point * np.square(via_error).sum(axis=1)
    np.add.at(per_step, via_steps, via_terms)

    terminal = weights.terminal * (
        np.square(qd[-1]).sum() + np.square(q[-1] - np.asarray(goal, dtype=float)).sum()
    )
    per_step[-1] += terminal

    stopped = 0.0
    if stop_step is not None:
        if not 0 <= stop_step < n_steps:
            raise ValueError(f"stop_step is {stop_step}, expected a step in 0..{n_steps - 1}")
        stopped = stop_cost * (1.0 + (n_steps - 1 - stop_step) / max(1, n_steps - 1)) * max(1.0, stop_severity)
        per_step[stop_step] += stopped

    parts = {
        "smoothness": float(smooth.sum()),
        "via_point": float(via_terms.sum()),
        "terminal": float(terminal),
        "protective_stop": float(stopped),
    }
    return CostResult(per_step=per_step, parts=parts, via_point_error=via_error)
