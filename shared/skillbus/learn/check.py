"""What `skillbus check` finds in a task: its poses and legs against the UR5 model.

Each pose (start, via-points, goal) is checked on the simulator's model: within the
URDF's joint limits, free of self-collisions, above the base plane. Each leg between two
consecutive poses is checked for the mean joint speed it needs against the velocity
limits (on a UR profile, the controller's lower speed limit). Cartesian via-points are
first solved as `skillbus learn` would (check_report); one that has no
solution is a problem, and its legs cannot be timed.

The checks are necessary, not sufficient: a task that passes may still make the arm
stop (a leg's peak speed is above its mean); one that fails will.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from skillbus.robot.model import JOINT_NAMES, joint_limits
from skillbus.task.cartesian import CartesianError, check_task_targets, resolve_task, solve_all
from skillbus.task.spec import Task

__all__ = ["PoseCheck", "LegCheck", "TaskCheck", "check_task"]


@dataclass(frozen=True)
class PoseCheck:
    """One pose of the task on the model."""

    name: str
    time: float
    q: np.ndarray
    flange: np.ndarray  # (3,), m, base_link frame
    notes: tuple[str, ...]  # empty: no problem

    @property
    def ok(self) -> bool:
        return not self.notes

    def describe(self) -> str:
        f = self.flange
        return (f"{self.name:12s} t={self.time:4.2f} s  flange ({f[0]:+.3f}, {f[1]:+.3f}, {f[2]:+.3f}) m  "
                + ("; ".join(self.notes) if self.notes else "ok"))


@dataclass(frozen=True)
class LegCheck:
    """The move from one pose to the next: the joint that needs the highest share of its limit."""

    start: str
    end: str
    joint: str
    speed: float  # rad/s, mean over the leg
    limit: float  # rad/s

    @property
    def ok(self) -> bool:
        return self.speed <= self.limit

    def describe(self) -> str:
        flag = "" if self.ok else "  exceeds the velocity limit"
        return (f"{self.start} -> {self.end}: mean speed up to {self.speed:.2f} rad/s on {self.joint}"
                f" (limit {self.limit:.2f}){flag}")


@dataclass(frozen=True)
class TaskCheck:
    """Everything `skillbus check` reports of one task."""

    task: Task  # with its Cartesian via-points solved when all had a solution
    cartesian: tuple[str, ...] = ()  # the Cartesian report's lines
    cartesian_problems: int = 0
    poses: tuple[PoseCheck, ...] = ()
    legs: tuple[LegCheck, ...] = ()

    @property
    def problems(self) -> int:
        return self.cartesian_problems + sum(not p.ok for p in self.poses) + sum(not leg.ok for leg in self.legs)

    def lines(self) -> list[str]:
        """The report, one line per Cartesian note, pose and leg."""
        return [*self.cartesian, *(p.describe() for p in self.poses), *(leg.describe() for leg in self.legs)]


def velocity_limits(task: Task) -> np.ndarray:
    """Joint speed limits (rad/s): the URDF's, and on a UR profile at most the controller's."""
    limit = np.array(joint_limits()["velocity"], dtype=float)
    if task.sim.is_ur:  # the profile's speed limit (180 deg/s on a UR5), below the URDF's 3.15 rad/s
        limit = np.minimum(limit, task.sim.max_joint_speed)
    return limit


def check_task(task: Task) -> TaskCheck:
    """Check ``task``'s poses and legs on the UR5 model (loads PyBullet)."""
    from skillbus.robot.sim import UR5Sim

    cartesian: list[str] = []
    cartesian_problems = 0
    if task.has_cartesian:
        task, cartesian, cartesian_problems = check_report(task)
    named = [("start", 0.0, np.array(task.skill.start, dtype=float))]
    named += [(f"via-point {i}", v.time, np.asarray(v.q, dtype=float)) for i, v in enumerate(task.via_points)]
    named += [("goal", task.skill.duration, np.array(task.skill.goal, dtype=float))]
    if not task.resolved:  # a Cartesian via-point had no solution: its legs cannot be timed
        named = [p for p in named if np.all(np.isfinite(p[2]))]
    poses = []
    with UR5Sim() as sim:
        for name, t, q in named:
            c = sim.check_configuration(q)
            pos, _ = sim.flange_pose(q)
            notes = []
            if not c["within_limits"]:
                notes.append("outside the joint limits")
            if c["self_collisions"]:
                notes.append(f"self-collision {c['self_collisions']}")
            if c["floor_penetration"] > 0:
                notes.append(f"{c['lowest_link']} {c['floor_penetration']:.3f} m below the base plane")
            poses.append(PoseCheck(name, float(t), q, np.asarray(pos, dtype=float).reshape(3), tuple(notes)))
    limit = velocity_limits(task)
    legs = []
    for a, b in itertools.pairwise(poses):
        speed = np.abs(b.q - a.q) / max(b.time - a.time, 1e-9)
        worst = int(np.argmax(speed / limit))
        legs.append(LegCheck(a.name, b.name, JOINT_NAMES[worst], float(speed[worst]), float(limit[worst])))
    return TaskCheck(task, tuple(cartesian), cartesian_problems, tuple(poses), tuple(legs))


def check_report(task: Task) -> tuple[Task, list[str], int]:
    """What `skillbus check` says of a task's Cartesian via-points, solved (or verified)
    as `skillbus learn` would, against the ProMP of the task's simulated demos: (the task
    with them solved when all are reachable, the lines to print, the problems)."""
    from skillbus.learn.loop import imitate, task_demos  # (the simulator: only when this runs)

    if task.resolved:
        lines = check_task_targets(task)
        return task, lines, len(lines)
    demos = task_demos(task)
    promp = imitate(task, demos)
    lines = [f"Cartesian via-points, solved against the ProMP of the task's {len(demos)} simulated demos "
             "(`learn --demos recorder` solves against the recorded ones):"]
    results = solve_all(task, promp, demos)
    for r in results:
        if isinstance(r, CartesianError):
            lines.append(f"unreachable: {r}")
        else:
            lines.append(r.describe())
            if r.warning():
                lines.append(f"warning: {r.warning()}")
    problems = sum(isinstance(r, CartesianError) for r in results)
    if problems == 0:
        task, _ = resolve_task(task, promp, demos, solved=results)
    return task, lines, problems
