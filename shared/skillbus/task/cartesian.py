"""Cartesian via-points: a tool position (and orientation) solved to the joints the ProMP
makes most likely.

A task's via-point may give ``position`` (m) and optionally ``rotvec`` (the tool's
orientation, UR's rotation vector) instead of ``q`` (docs/tasks.md). Before learning,
:func:`resolve_task` solves each such point, at its time t, for

    q* = argmin_q (q - mu_t)^T Sigma_t^-1 (q - mu_t)
         subject to  tool_position(q) = position  [and tool_rotation(q) = R(rotvec)]
                     lower <= q <= upper          (the URDF's joint limits)

where mu_t, Sigma_t are the ProMP's joint mean and covariance at t (Phi_t mu_w,
Phi_t Sigma_w Phi_t^T: the distribution Eq. 15 conditions). Of the configurations that
put the tool there, this is the one closest to the demonstrations in the ProMP's own
metric; a position-only target leaves the UR5 three redundant degrees of freedom, which
the ProMP's covariance decides. The solution is verified by forward kinematics (the
position to 1e-6 m, the orientation to 1e-5 rad), within the joint limits and free of
self-collision and of the base plane; then the task's text gets the joints (``q = [...]``
in that via-point's table), so that workers, resume and every learner see an ordinary
joint via-point.

Kinematics: PyBullet's forward kinematics and analytic Jacobian on example-robot-data's
UR5 (the model the roll-outs run on; pinocchio's wheels need system libraries this
project cannot assume). The optimiser is SciPy's SLSQP, started from the ProMP mean,
from each demonstration at t and from PyBullet's null-space IK; the feasible solution of
least Mahalanobis distance wins, so the result is deterministic.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from skillbus.robot.model import N_JOINTS
from skillbus.task.spec import CartesianTarget, Task, TaskError, parse_task

__all__ = [
    "CartesianError",
    "CartesianSolution",
    "Kinematics",
    "POSITION_TOLERANCE",
    "ORIENTATION_TOLERANCE",
    "solve_via_point",
    "solve_all",
    "resolve_task",
    "resolved_source",
    "check_task_targets",
    "via_point_tool_targets",
    "via_tool_errors",
]

#: m: a solution must put the tool point this close to the target (forward kinematics).
POSITION_TOLERANCE = 1e-6
#: rad: and turn the tool this close to the target orientation.
ORIENTATION_TOLERANCE = 1e-5
#: m: a joint via-point given together with a position must reach it this closely.
GIVEN_Q_TOLERANCE = 1e-4
#: Mahalanobis distance above which a solution is reported as far from the demos (in 6
#: dimensions 99.9 % of the ProMP's own configurations lie within 4.7; Sect. 5.1's joint
#: via-point is 7 from the mean of its simulated demos).
FAR_FROM_DEMOS = 10.0


class CartesianError(TaskError):
    """A Cartesian via-point cannot be solved: unreachable, or only outside the limits."""


def rotation_error(R: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """Rotation vector (world frame, rad) turning ``R_target`` into ``R``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R @ R_target.T).as_rotvec()


class Kinematics:
    """Tool-point kinematics of the UR5 model: pose and Jacobian.

    Parameters
    ----------
    tcp_offset : (3,) m, the tool point in the flange frame (the task's ``[tool]``).
    """

    def __init__(self, tcp_offset: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        import pybullet

        from skillbus.robot.sim import UR5Sim, joint_limits

        self._pb = pybullet
        self.sim = UR5Sim()
        self.offset = np.array(tcp_offset, dtype=float)
        limits = joint_limits()
        self.lower = np.asarray(limits["lower"], dtype=float)
        self.upper = np.asarray(limits["upper"], dtype=float)

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> Kinematics:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tool position (3,), rotation matrix (3, 3)) at one configuration, base_link frame."""
        p, quat = self.sim.flange_pose(np.asarray(q, dtype=float))
        R = np.array(self._pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return p + R @ self.offset, R

    def positions(self, q: np.ndarray) -> np.ndarray:
        """Tool positions of configurations (n, 6) -> (n, 3)."""
        p, quat = self.sim.flange_pose(np.asarray(q, dtype=float).reshape(-1, N_JOINTS))
        R = np.array([self._pb.getMatrixFromQuaternion(x) for x in quat]).reshape(-1, 3, 3)
        return p + R @ self.offset

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(linear (3, 6) at the tool point, angular (3, 6)), base_link frame."""
        sim, pb = self.sim, self._pb
        joints = [float(x) for x in q]
        sim._reset(np.array(joints))
        # calculateJacobian's point is in the link's centre-of-mass frame; tool0 has no
        # inertia, so that is the flange frame (tests/task/test_cartesian.py checks it against
        # finite differences).
        lin, ang = pb.calculateJacobian(sim.robot, sim.flange_index, self.offset.tolist(), joints, [0.0] * N_JOINTS,
                                        [0.0] * N_JOINTS, physicsClientId=sim._client)
        return np.array(lin, dtype=float), np.array(ang, dtype=float)

    def pybullet_ik(self, position: np.ndarray, R: np.ndarray | None, rest: np.ndarray) -> np.ndarray:
        """PyBullet's damped least-squares IK toward ``rest`` (a start for the optimiser)."""
        from scipy.spatial.transform import Rotation

        sim, pb = self.sim, self._pb
        sim._reset(np.asarray(rest, dtype=float))
        # The IK targets the flange: move the tool point's target back by the offset.
        if R is not None:
            flange = position - R @ self.offset
            quat = Rotation.from_matrix(R).as_quat().tolist()
        else:
            flange = position - self.pose(rest)[1] @ self.offset
            quat = None
        span = (self.upper - self.lower).tolist()
        kwargs: dict[str, Any] = dict(lowerLimits=self.lower.tolist(), upperLimits=self.upper.tolist(),
                                      jointRanges=span, restPoses=[float(x) for x in rest],
                                      maxNumIterations=200, residualThreshold=1e-10, physicsClientId=sim._client)
        if quat is not None:
            kwargs["targetOrientation"] = quat
        q = pb.calculateInverseKinematics(sim.robot, sim.flange_index, flange.tolist(), **kwargs)
        return np.clip(np.array(q[:N_JOINTS], dtype=float), self.lower, self.upper)


@dataclass(frozen=True)
class CartesianSolution:
    """How one Cartesian via-point was solved."""

    index: int
    time: float
    q: np.ndarray
    position_error_m: float
    orientation_error_rad: float | None
    mahalanobis: float
    start: str

    def to_dict(self) -> dict[str, Any]:
        return {"via_point": self.index, "time": self.time, "q": self.q.tolist(),
                "position_error_m": self.position_error_m, "orientation_error_rad": self.orientation_error_rad,
                "mahalanobis": self.mahalanobis, "start": self.start}

    def warning(self) -> str | None:
        """Why this solution may be hard to learn, or None."""
        if self.mahalanobis <= FAR_FROM_DEMOS:
            return None
        return (f"via-point {self.index}: the solved joints are {self.mahalanobis:.0f} standard deviations from the "
                "ProMP mean: a pose the demonstrations never came near (an orientation they did not use?); the "
                "learners must deform the motion far from what was shown")

    def describe(self) -> str:
        ori = "" if self.orientation_error_rad is None else f", orientation {self.orientation_error_rad:.1e} rad"
        q = ", ".join(f"{x:+.4f}" for x in self.q)
        return (f"via-point {self.index} t={self.time:g} s -> q = [{q}] rad; tool off by {self.position_error_m:.1e} m"
                f"{ori}; {self.mahalanobis:.2f} std from the ProMP mean (start: {self.start})")


def _demo_at(demo, t: float) -> np.ndarray:
    dt, dq = np.asarray(demo.t, dtype=float), np.asarray(demo.q, dtype=float)
    return np.array([np.interp(t, dt, dq[:, j]) for j in range(dq.shape[1])])


def _collision_free(kin: Kinematics, q: np.ndarray) -> str | None:
    check = kin.sim.check_configuration(q)
    if check["self_collisions"]:
        return f"self-collision {check['self_collisions']}"
    if check["floor_penetration"] > 0:
        return f"{check['lowest_link']} {check['floor_penetration']:.3f} m below the base plane"
    return None


def solve_via_point(kin: Kinematics, index: int, time: float, target: CartesianTarget, mean: np.ndarray,
                    cov: np.ndarray, starts: Sequence[tuple[str, np.ndarray]] = ()) -> CartesianSolution:
    """Solve one Cartesian via-point (see the module docstring).

    Parameters
    ----------
    mean, cov : (6,), (6, 6): the ProMP's joint distribution at ``time``.
    starts : extra (label, q) starting points (e.g. the demonstrations at ``time``).

    Raises
    ------
    CartesianError
        Nothing within the limits reaches the target; the message gives the closest
        the tool came and where.
    """
    from scipy.optimize import minimize

    p_target, R_target = target.in_base_link()
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    jitter = 1e-12 * max(1.0, float(np.trace(cov)))
    P = np.linalg.inv(cov + jitter * np.eye(N_JOINTS))
    P = 0.5 * (P + P.T)
    scale = 1.0 / max(1.0, float(np.trace(P)) / N_JOINTS)  # objective of order 1: SLSQP's tolerances are absolute

    def objective(q):
        d = q - mean
        return 0.5 * scale * float(d @ P @ d)

    def gradient(q):
        return scale * (P @ (q - mean))

    def residual(q):
        p, R = kin.pose(q)
        r = p - p_target
        return r if R_target is None else np.concatenate([r, rotation_error(R, R_target)])

    def residual_jac(q):
        lin, ang = kin.jacobian(q)
        return lin if R_target is None else np.vstack([lin, ang])

    candidates = [("ProMP mean", np.clip(mean, kin.lower, kin.upper)), *starts]
    candidates.append(("PyBullet IK", kin.pybullet_ik(p_target, R_target, np.clip(mean, kin.lower, kin.upper))))
    bounds = list(zip(kin.lower, kin.upper, strict=True))
    best: CartesianSolution | None = None
    closest = (math.inf, None, "")
    for label, q0 in candidates:
        q0 = np.clip(np.asarray(q0, dtype=float), kin.lower, kin.upper)
        res = minimize(objective, q0, jac=gradient, method="SLSQP", bounds=bounds,
                       constraints=[{"type": "eq", "fun": residual, "jac": residual_jac}],
                       options={"ftol": 1e-9, "maxiter": 100})
        q = np.clip(res.x, kin.lower, kin.upper)
        p, R = kin.pose(q)
        pos_err = float(np.linalg.norm(p - p_target))
        ori_err = None if R_target is None else float(np.linalg.norm(rotation_error(R, R_target)))
        if pos_err < closest[0]:
            closest = (pos_err, q, label)
        if pos_err > POSITION_TOLERANCE or (ori_err is not None and ori_err > ORIENTATION_TOLERANCE):
            continue
        if _collision_free(kin, q) is not None:
            continue
        d = q - mean
        sol = CartesianSolution(index, float(time), q, pos_err, ori_err, float(math.sqrt(max(0.0, d @ P @ d))), label)
        if best is None or sol.mahalanobis < best.mahalanobis - 1e-12:
            best = sol
    if best is None:
        dist, q_close, label = closest
        what = "position" if R_target is None else "pose"
        hint = ""
        if q_close is not None and dist <= POSITION_TOLERANCE:
            hint = f"; the configurations that reach it collide or leave the limits ({_collision_free(kin, q_close)})"
        frame = "base_link" if target.frame == "base_link" else "the UR controller's Base frame"
        raise CartesianError(
            f"via-point {index} (t={time:g} s): no joint configuration within the UR5's limits reaches the tool "
            f"{what} ({', '.join(f'{x:+.3f}' for x in target.position)}) m in {frame}; the closest the solver "
            f"got is {dist:.3f} m away{hint}. Expected a target within the arm's reach (about 0.85 m from the "
            "shoulder) and, with rotvec, an orientation the wrist can take there")
    return best


def _joint_distribution(promp, time: float) -> tuple[np.ndarray, np.ndarray]:
    H = promp.observation_matrix([time]).T  # (n_joints, n_weights)
    return H @ promp.mean, H @ promp.cov @ H.T


def solve_all(task: Task, promp, demos: Sequence = ()) -> list[CartesianSolution | CartesianError]:
    """Each unsolved Cartesian via-point's solution, or the error saying why it has none."""
    out: list[CartesianSolution | CartesianError] = []
    with Kinematics(task.tool.tcp_offset) as kin:
        # targets is () for a task without Cartesian via-points: nothing to solve.
        for i, (v, target) in enumerate(zip(task.via_points, task.targets, strict=False)):
            if target is None or np.all(np.isfinite(v.q)):
                continue
            mean, cov = _joint_distribution(promp, v.time)
            starts = [(f"demo {k}", _demo_at(d, v.time)) for k, d in enumerate(demos)]
            try:
                out.append(solve_via_point(kin, i, v.time, target, mean, cov, starts))
            except CartesianError as exc:
                out.append(exc)
    return out


def resolve_task(task: Task, promp, demos: Sequence = (),
                 solved: Sequence[CartesianSolution | CartesianError] | None = None) -> tuple[Task, list[CartesianSolution]]:
    """The task with every unsolved Cartesian via-point solved to joints, and the solutions.

    ``promp``: the ProMP the learner imitates (skillbus.learn.loop.imitate);
    ``demos``: its demonstrations, used as starting points; ``solved``: what
    :func:`solve_all` returned, if it ran already. A task without unsolved Cartesian
    via-points comes back unchanged (and no solutions).

    Raises
    ------
    CartesianError
        For the first via-point without a solution.
    """
    results = solve_all(task, promp, demos) if solved is None else list(solved)
    for r in results:
        if isinstance(r, CartesianError):
            raise r
    solutions = [r for r in results if isinstance(r, CartesianSolution)]
    if not solutions:
        return task, []
    text = resolved_source(task.source, {s.index: s for s in solutions}, len(task.via_points))
    resolved = parse_task(text, origin=f"task {task.name} (Cartesian via-points solved)",
                          profile=task.profile_override)
    for s in solutions:
        if not np.array_equal(resolved.via_points[s.index].q, s.q):
            raise AssertionError(f"via-point {s.index}: the written joints do not read back exactly")
    return resolved, solutions


_VIA_HEADER = re.compile(r"^[ \t]*\[\[[ \t]*via_points[ \t]*\]\][ \t]*(#.*)?$", re.MULTILINE)


def resolved_source(source: str, solutions: dict[int, CartesianSolution], n_via_points: int) -> str:
    """``source`` with ``q = [...]`` written into the solved via-points' tables.

    The line goes right after the table's ``[[via_points]]`` header (TOML keys may come
    in any order), so the user's comments and layout stay; floats are written with
    repr, which reads back bit for bit.
    """
    headers = list(_VIA_HEADER.finditer(source))
    if len(headers) != n_via_points:
        raise TaskError(f"cannot write the solved joints into the task: found {len(headers)} [[via_points]] "
                        f"table header(s) for {n_via_points} via-point(s); expected each via-point written as its "
                        "own [[via_points]] table (not an inline array)")
    out, last = [], 0
    for i, m in enumerate(headers):
        if i not in solutions:
            continue
        s = solutions[i]
        end = m.end()
        ori = "" if s.orientation_error_rad is None else f", {s.orientation_error_rad:.0e} rad"
        line = (f"\nq = [{', '.join(repr(float(x)) for x in s.q)}]  # solved from position by skillbus.task.cartesian: "
                f"{s.position_error_m:.0e} m{ori}, {s.mahalanobis:.2f} std from the ProMP mean")
        out += [source[last:end], line]
        last = end
    out.append(source[last:])
    return "".join(out)


def via_point_tool_targets(task: Task, kin: Kinematics) -> np.ndarray:
    """Tool position each via-point asks for, base_link frame, (n_via_points, 3): the
    target of a Cartesian one, the forward kinematics of a joint one's q."""
    out = np.empty((len(task.via_points), 3))
    targets = task.targets or (None,) * len(task.via_points)
    for i, (v, t) in enumerate(zip(task.via_points, targets, strict=True)):
        out[i] = t.in_base_link()[0] if t is not None else kin.pose(v.q)[0]
    return out


def via_tool_errors(task: Task, q: np.ndarray, qd: np.ndarray,
                    kin: Kinematics | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tool targets, tool positions reached, distances m), each per via-point, of an
    executed trajectory (q, qd at the task's control rate, (n, 6)): the tool point at each
    via-point's time (cubic Hermite between steps, as the via-point cost), NaN where the
    execution ended before it (a protective stop). ``kin``: reuse one (else made here)."""
    from skillbus.task.costs import interpolate_state

    times = [v.time for v in task.via_points]
    reached = np.full((len(times), 3), np.nan)
    own = kin is None
    kin = kin or Kinematics(task.tool.tcp_offset)
    try:
        targets = via_point_tool_targets(task, kin)
        for i, t in enumerate(times):
            if t * task.sim.control_rate <= len(q) - 1 + 1e-9:
                reached[i] = kin.positions(interpolate_state(q, qd, task.sim.control_rate, [t]))[0]
    finally:
        if own:
            kin.close()
    return targets, reached, np.linalg.norm(reached - targets, axis=1)


def check_task_targets(task: Task, kin: Kinematics | None = None) -> list[str]:
    """Problems of Cartesian via-points that already carry joints (given with ``q``):
    the joints must put the tool on the target. ``kin``: reuse one (else made here)."""
    if kin is None:
        with Kinematics(task.tool.tcp_offset) as own:
            return check_task_targets(task, own)
    problems = []
    for i, (v, t) in enumerate(zip(task.via_points, task.targets, strict=False)):  # () without Cartesian ones
        if t is None or not np.all(np.isfinite(v.q)):
            continue
        p_target, R_target = t.in_base_link()
        p, R = kin.pose(v.q)
        err = float(np.linalg.norm(p - p_target))
        if err > GIVEN_Q_TOLERANCE:
            problems.append(f"via-point {i}: its q puts the tool {err:.4f} m from its position, expected within "
                            f"{GIVEN_Q_TOLERANCE:g} m (drop q to have skillbus solve it)")
        if R_target is not None:
            ori = float(np.linalg.norm(rotation_error(R, R_target)))
            if ori > 1e-3:
                problems.append(f"via-point {i}: its q turns the tool {ori:.4f} rad from its rotvec, expected "
                                "within 0.001 rad")
    return problems
