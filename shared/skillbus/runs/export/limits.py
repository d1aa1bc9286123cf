"""The limit checks of an export: every sample within the UR5's joint position limits, joint
speed and acceleration within the UR profiles' limits, by finite differences of the
written positions at the export rate (:func:`limit_violations`); :func:`check_trajectory`
refuses a skill that breaks any of them, before anything is written."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from skillbus.robot.model import JOINT_NAMES, joint_limits
from skillbus.runs.export.options import MAX_JOINT_ACCELERATION, MAX_JOINT_SPEED, ExportError
from skillbus.runs.export.skill import SkillTrajectory

__all__ = ["LimitViolation", "limit_violations", "check_trajectory"]


@dataclass(frozen=True)
class LimitViolation:
    """The first sample of one kind over a limit (and how many are)."""

    kind: str  # "position", "speed" or "acceleration"
    joint: str
    time: float
    value: float
    limit: float
    count: int

    _UNITS: ClassVar[dict[str, str]] = {"position": "rad", "speed": "rad/s", "acceleration": "rad/s^2"}

    def describe(self) -> str:
        """E.g. 'elbow_joint speed 5.21 rad/s at t = 1.456 s, limit 3.1416 rad/s (12 samples over)'."""
        unit = self._UNITS[self.kind]
        value = self.value if self.kind == "position" else abs(self.value)
        limit = f"{self.limit:+.4f}" if self.kind == "position" else f"{self.limit:.5g}"
        more = f" ({self.count} samples over)" if self.count > 1 else ""
        return f"{self.joint} {self.kind} {value:.4g} {unit} at t = {self.time:.3f} s, limit {limit} {unit}{more}"


def limit_violations(t: np.ndarray, q: np.ndarray, rate: float) -> list[LimitViolation]:
    """Position, speed and acceleration limits of samples ``q`` (n, 6) at ``rate``.

    Speed: backward differences ``(q_k - q_{k-1}) * rate`` at t_k. Acceleration: second
    differences at each sample with the arm at rest before the first sample and after
    the last (``q_{-1} = q_0``, ``q_n = q_{n-1}``): the start from standstill and the
    stop count. Returns the earliest violation of each kind, earliest first.
    """
    limits = joint_limits()
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    padded = np.concatenate([q[:1], q, q[-1:]])
    speed = np.diff(padded, axis=0)[:-1] * rate  # row k: (q_k - q_{k-1}) / dt, row 0 = 0 (rest)
    accel = (padded[2:] - 2.0 * padded[1:-1] + padded[:-2]) * rate**2
    found = []
    lower, upper = limits["lower"], limits["upper"]
    checks = (
        ("position", q, (q < lower) | (q > upper), np.where(q < lower, lower, upper)),
        ("speed", speed, np.abs(speed) > MAX_JOINT_SPEED, np.full_like(q, MAX_JOINT_SPEED)),
        ("acceleration", accel, np.abs(accel) > MAX_JOINT_ACCELERATION, np.full_like(q, MAX_JOINT_ACCELERATION)),
    )
    for kind, values, over, limit in checks:
        if over.any():
            k = int(np.argmax(over.any(axis=1)))
            j = int(np.argmax(over[k]))
            found.append(LimitViolation(kind, JOINT_NAMES[j], float(t[k]), float(values[k, j]), float(limit[k, j]),
                                        int(over.any(axis=1).sum())))
    return sorted(found, key=lambda v: v.time)


def check_trajectory(traj: SkillTrajectory) -> None:
    """Raise ExportError naming every kind of limit the samples break (nothing is written)."""
    problems = limit_violations(traj.t, traj.q, traj.rate)
    if problems:
        hint = ""
        if any(p.kind in ("speed", "acceleration") for p in problems):
            hint = ("; a skill too fast for the arm cannot be exported as it is (try --time-scale to play it "
                    "slower, or learn it on a UR profile, --profile ur5-cb3, whose protective stops the "
                    "learner avoids)")
        raise ExportError(f"refusing to export {traj.run} ({traj.policy} policy at {traj.rate:g} Hz): "
                          + "; ".join(p.describe() for p in problems) + hint)
