"""Iterative learning control of the via-points through Eq. 15 (not in the paper), as a learner
of the ask/tell contract (:class:`skillbus.learn.learner.Learner`).

:class:`ILC` moves the conditioning target against the via-point error the robot
executed; the conditioning it applies is one linear map, built once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from skillbus.errors import UsageError
from skillbus.primitives.promp import ProMP, ViaPoint, block_basis
from skillbus.task.params import LearnerParams

__all__ = ["ILC"]


class ILC:
    """Iterative learning control of the via-points through Eq. 15 (not in the paper).

    The policy is always the mean of the imitation ProMP (its mean and covariance, not
    the current weights) conditioned (Eq. 15, :func:`~skillbus.primitives.promp.condition_gaussian`) on a moving
    target y*_k at the via-points' times, with the via-points' own std. Each update
    rolls that policy out once, noise-free (``ask()`` returns K = 1 row), reads the
    executed via-point error e_k = executed - desired (``via_point_errors[0]``, shape
    (n_via_points, n_joints); desired = the task's via-points) and moves the target
    against it::

        y*_0     = the task's via-points
        y*_{k+1} = y*_k - L_k e_k
        w_{k+1}  = mean of the ProMP conditioned on y*_{k+1}

    so that the command over-shoots by what the robot under-shoots. ``weights`` starts
    at the ProMP mean (the curve's update 0 is the imitation, as for every learner);
    the first roll-out is the conditioning baseline's policy (target y*_0) and from
    update 1 on ``ask()`` returns ``weights``.

    Safeguard: if max|e_k| is larger than max|e_{k-1}|, L is halved before the step
    (L_k = L_{k-1} / 2, for this and every later step; ``n_gain_halvings`` counts them).
    A plant with |1 - L J| > 1 then becomes stable after a few halvings, at the price of
    slower steps.

    Convergence assumption. Near the solution the executed via-point position is a
    smooth function of the target, e_{k+1} - e_k = J (y*_{k+1} - y*_k), with J close to
    the identity: each joint's servo passes the commanded position through, up to a
    constant offset (which ILC removes whatever it is) and a small lag d. Moving the
    target by D moves the command by D g(t), g the bump by which the conditioning
    moves the trajectory around t_v (g(t_v) = 1, at least a basis wide), so the
    executed position moves by D g(t_v - d): J ~ 1 - d^2 / (2 w^2) for a bump of std w,
    near 1 while d is small against the basis width (std 57 ms at 31 bases over 3 s).
    Then e_{k+1} = (I - L J) e_k, which converges when the spectral radius of
    (I - L J) is below 1 (|1 - L J| < 1 for a scalar J: L in (0, 2 / J)), in one step
    when L J = I. The conditioning itself is linear in y*, of gain
    1 - std^2 / (std^2 + H^T Sigma H) per joint: 1 to 1e-7 with the tasks' 1e-4 rad.

    When it fails (no learning rule here repairs these; the halving only stops growth):

    - a protective stop or a torque/velocity limit before the via-point time: the
      executed position no longer depends on the target (J ~ 0) and the target winds up;
    - a joint limit at the via-point: e stays, y* keeps moving outside the limit;
    - a lag comparable to the basis width: the executed value at t_v is the command
      at t_v - d, which the conditioning at t_v moves only partly (J well below 1, and
      where the bump has side lobes of the other sign, possibly negative): slow
      convergence, or none;
    - via-points the ProMP cannot reach within its covariance (the conditioning's
      condition number check raises) or that need more speed than the robot has;
    - via-points whose errors couple strongly (two close in time): J is then a full
      matrix, and a scalar L may not contract all its directions.

    Passage speed (``ilc_speed_scales``, for tasks with an ensemble of arms). On an arm
    whose servo lag differs from the model's by d, the executed via-point is off by
    about v d, v the joint velocity there: a passage at 0.54 rad/s misses by 0.5 mrad
    per ms of lag, which no shift of the target removes for every arm at once. With
    scales, the policy is also conditioned on the velocity at each via-point, s times
    the velocity of the nominal policy (the positions-only conditioning of the task's
    via-points), Eq. 15 with the basis derivative and std 1e-3 rad/s. ILC runs at the
    first (fastest) scale; a scale whose roll-out meets the task's tolerance on the
    worst arm (``worst_errors`` of :meth:`tell`) is kept and refined; a scale that still
    misses it after ``ilc_steps_per_scale`` updates hands its target on to the next
    scale. When every scale missed, ILC returns to the scale of lowest cost (the
    ensemble's objective: smoothness against the via-point term, the task's weights)
    and stays there. So the speed is chosen by the task's tolerance and objective, not
    by hand, within ``len(scales) * ilc_steps_per_scale`` updates of search.

    Per-joint passage (``ilc_passage = "per-joint"``, for tasks with an ensemble). The
    error of joint j at a via-point spreads over the arms by about a_j + b_j |v_j|: a part
    no speed removes (a payload the controller does not know, friction it does not
    compensate) and the servo lag's share, b_j ~ the lag's half-range. ILC's target
    removes the spread's middle, so the worst arm's error ends near the half-range of
    that spread (``via_point_spreads`` of :meth:`tell`, skillbus.learn.ensemble). Each
    joint's velocity at each via-point is conditioned to s_j times the nominal skill's,
    s_j = 1 at first; after each update, a joint whose spread exceeds
    ``PASSAGE_GOAL`` x the tolerance is slowed: s_j *= goal / spread the first time (as
    if all of the spread were speed), then by the secant through its last two (s_j,
    spread) points to the goal; a joint whose spread did not shrink when it was slowed
    goes back to its faster scale and stays there (speed is not what limits it). Only
    the joints that need it are slowed, each as little as the ensemble shows it needs:
    the smoothness a slower passage costs is paid where it buys tolerance. Scales never
    grow and stop at ``PASSAGE_MIN_SCALE``, so the search ends.

    The rng is unused: ILC is deterministic. ``sigma`` is 0.

    Parameters
    ----------
    promp : ProMP
    via_points : sequence of ViaPoint
        At least one.
    t : array, shape (n_steps,)
        Control times of a roll-out.
    params : LearnerParams
        ``ilc_gain`` (L_0) and ``max_updates``.
    rng : numpy.random.Generator
        Unused (the common constructor).
    """

    name = "ilc"
    overlap_evaluation = False

    def __init__(
        self,
        promp: ProMP,
        via_points: Sequence[ViaPoint],
        t: np.ndarray,
        params: LearnerParams,
        rng: np.random.Generator,
    ) -> None:
        if len(via_points) == 0:
            raise ValueError("ilc needs at least one via-point, got none")
        self.promp = promp
        self.via_points = tuple(via_points)
        self.params = params
        self.n_steps = int(np.asarray(t).shape[0])
        self.weights = np.array(promp.mean, dtype=float)
        self.sigma = 0.0
        self.n_updates = 0
        self.gain = float(params.ilc_gain)
        self.n_gain_halvings = 0
        #: y*_k, shape (n_via_points, n_joints).
        self.targets = np.array([v.q for v in self.via_points], dtype=float)
        #: max|e| of the last update's roll-out (None before the first).
        self.last_error: float | None = None
        self._mean, self._gain_matrix, self._held = _ilc_conditioning(promp, self.via_points, params.ilc_prior)
        self.scales = tuple(float(v) for v in params.ilc_speed_scales)
        self.passage = params.passage
        if self.passage == "per-joint" and not params.tolerance > 0:
            raise UsageError("learner.ilc_passage 'per-joint' slows joints until their spread is within "
                             "learner.tolerance, which is 0: expected a tolerance > 0 (rad)")
        n_velocities = len(self.via_points) * promp.n_joints
        #: Per-joint passage: each (via-point, joint)'s velocity scale, its last (scale,
        #: spread) point (NaN before the first) and whether speed was found not to help it.
        self.joint_scales = np.ones(n_velocities)
        self.joint_previous = np.full((n_velocities, 2), np.nan)
        self.joint_frozen = np.zeros(n_velocities, dtype=bool)
        #: The scale in use (an index into ``scales``), its updates so far, whether the search is over,
        #: and the (scale index, cost, targets) each scale that missed the tolerance ended with.
        self.scale_index = 0
        self.steps_at_scale = 0
        self.settled = False
        self.tried: list[tuple[int, float, list]] = []
        if self.passage != "positions":
            nominal = self._mean + self._gain_matrix @ np.concatenate([self.targets.reshape(-1), self._held])
            self._mean, self._gain_matrix, self._held, self._velocity = _passage_conditioning(
                promp, self.via_points, params.ilc_prior, nominal)
        self._command = self.policy(self.targets)
        self._pending = False

    @property
    def finished(self) -> bool:
        return self.n_updates >= self.params.max_updates

    def policy(self, targets: np.ndarray) -> np.ndarray:
        """Mean of the imitation ProMP conditioned on ``targets`` (Eq. 15).

        Parameters
        ----------
        targets : array, shape (n_via_points, n_joints)
            Conditioning targets at the via-points' times, with their std.

        Returns
        -------
        weights : array, shape (n_weights,)
        """
        y = np.concatenate([np.asarray(targets, dtype=float).reshape(-1), self._held])
        if self.passage == "uniform":
            y = np.concatenate([y, self.scales[self.scale_index] * self._velocity])
        elif self.passage == "per-joint":
            y = np.concatenate([y, self.joint_scales * self._velocity])
        return self._mean + self._gain_matrix @ y

    def ask(self) -> np.ndarray:
        """The current policy, once and noise-free, shape (1, n_weights)."""
        if self._pending:
            raise RuntimeError("ask() called twice without tell(): the pending roll-out would be lost")
        self._pending = True
        return self._command[None, :].copy()

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None,
             worst_errors: np.ndarray | None = None, via_point_spreads: np.ndarray | None = None) -> np.ndarray:
        """Move the target against the executed via-point error.

        Parameters
        ----------
        per_step_costs : array, shape (1, n_steps)
            Checked, not used.
        via_point_errors : array, shape (1, n_via_points, n_joints)
            Executed minus desired position at each via-point (rad); on an ensemble, the
            error it corrects for (skillbus.learn.ensemble). Required.
        worst_errors : array, shape (1,), optional
            The roll-out's largest absolute via-point error over the arms (default:
            max|via_point_errors|); the passage-speed search reads it.
        via_point_spreads : array, shape (1, n_via_points, n_joints), optional
            On an ensemble, half the range of each joint's error over the arms
            (skillbus.learn.ensemble); the per-joint passage reads it (None: no ensemble,
            no spread, the passage stays as it is).

        Returns
        -------
        weights : array, shape (n_weights,)
        """
        if not self._pending:
            raise RuntimeError("tell() called without a pending ask()")
        costs = np.asarray(per_step_costs, dtype=float)
        if costs.shape != (1, self.n_steps):
            raise ValueError(f"costs have shape {costs.shape}, expected (1, {self.n_steps}): ilc rolls out one policy")
        if via_point_errors is None:
            raise ValueError("ilc needs the executed via-point errors, got None; "
                             "expected an array of shape (1, n_via_points, n_joints)")
        errors = np.asarray(via_point_errors, dtype=float)
        expected = (1,) + self.targets.shape
        if errors.shape != expected:
            raise ValueError(f"via_point_errors have shape {errors.shape}, expected {expected}")
        if not np.all(np.isfinite(errors)):
            raise ValueError("via_point_errors contain NaN or inf, expected finite values (rad)")
        error = errors[0]
        size = float(np.abs(error).max())
        if self.last_error is not None and size > self.last_error:  # safeguard: halve L
            self.gain *= 0.5
            self.n_gain_halvings += 1
        self.targets = self.targets - self.gain * error  # y*_{k+1} = y*_k - L e_k
        self.last_error = size
        if self.passage == "uniform":
            worst = size if worst_errors is None else float(np.asarray(worst_errors, dtype=float).reshape(-1)[0])
            self._next_scale(float(costs.sum()), worst)
        elif self.passage == "per-joint" and via_point_spreads is not None:
            spreads = np.asarray(via_point_spreads, dtype=float)
            if spreads.shape != expected:
                raise ValueError(f"via_point_spreads have shape {spreads.shape}, expected {expected}")
            if not np.all(np.isfinite(spreads)) or np.any(spreads < 0):
                raise ValueError("via_point_spreads contain NaN, inf or negative values, expected half-ranges >= 0 (rad)")
            self._slow_joints(spreads[0].reshape(-1))
        self._command = self.policy(self.targets)
        self.weights = self._command.copy()
        self.n_updates += 1
        self._pending = False
        return self.weights.copy()

    def _next_scale(self, cost: float, worst: float) -> None:
        """The passage-speed search after an update at the current scale (the class docstring)."""
        self.steps_at_scale += 1
        tolerance = self.params.tolerance
        if self.settled or (tolerance > 0 and worst <= tolerance) or self.steps_at_scale < self.params.ilc_steps_per_scale:
            return
        self.tried.append((self.scale_index, cost, self.targets.tolist()))
        if self.scale_index + 1 < len(self.scales):
            self.scale_index += 1
        else:  # every scale missed: back to the cheapest, and stay
            best, _, targets = min(self.tried, key=lambda t: (t[1], t[0]))
            self.scale_index = best
            self.targets = np.array(targets, dtype=float)
            self.settled = True
        self.steps_at_scale = 0
        self.gain = float(self.params.ilc_gain)  # a new scale is a new plant: the halvings start again
        self.last_error = None

    def _slow_joints(self, spread: np.ndarray) -> None:
        """The per-joint passage after an update whose spreads are ``spread`` (the class docstring)."""
        goal = PASSAGE_GOAL * self.params.tolerance
        changed = False
        for k, now in enumerate(spread.tolist()):
            s = float(self.joint_scales[k])
            last_s, last_spread = (float(v) for v in self.joint_previous[k])
            if self.joint_frozen[k] or now <= goal:
                self.joint_previous[k] = (s, now)
                continue
            if math.isfinite(last_s) and last_s > s:  # slowed before: the secant to the goal
                slope = (last_spread - now) / (last_s - s)
                if not slope > 0:  # slower did not shrink it: back to the faster scale, for good
                    self.joint_scales[k] = last_s
                    self.joint_frozen[k] = True
                    changed = True
                    continue
                new = s - (now - goal) / slope
            else:
                new = s * goal / now  # as if all of the spread were the speed's
            new = max(PASSAGE_MIN_SCALE, min(new, s))
            self.joint_previous[k] = (s, now)
            if new < s:
                self.joint_scales[k] = new
                changed = True
            else:  # at the floor already
                self.joint_frozen[k] = True
        if changed:  # a new passage is a new plant: the halvings start again
            self.gain = float(self.params.ilc_gain)
            self.last_error = None

    def state(self) -> dict:
        """Everything needed to continue exactly where this learner is (JSON-safe)."""
        if self._pending:
            raise RuntimeError("state() between ask() and tell(): the pending roll-out would be lost")
        state = {"weights": self.weights.tolist(), "targets": self.targets.tolist(), "gain": self.gain,
                 "n_gain_halvings": self.n_gain_halvings, "last_error": self.last_error,
                 "n_updates": self.n_updates}
        if self.passage == "uniform":
            state["passage"] = {"scale_index": self.scale_index, "steps_at_scale": self.steps_at_scale,
                                "settled": self.settled, "tried": [list(t) for t in self.tried]}
        elif self.passage == "per-joint":  # NaN is not JSON: the points before the first are None
            state["passage_joints"] = {
                "scales": self.joint_scales.tolist(),
                "previous": [None if not math.isfinite(a) else [a, b] for a, b in self.joint_previous.tolist()],
                "frozen": self.joint_frozen.tolist()}
        return state

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state`: the same next roll-outs, bit for bit."""
        targets = np.array(state["targets"], dtype=float)
        if targets.shape != self.targets.shape:
            raise UsageError(f"checkpoint targets have shape {targets.shape}, expected {self.targets.shape}")
        weights = np.array(state["weights"], dtype=float)
        if weights.shape != self.weights.shape:
            raise UsageError(f"checkpoint weights have shape {weights.shape}, expected {self.weights.shape}")
        self.targets = targets
        self.weights = weights
        self.gain = float(state["gain"])
        self.n_gain_halvings = int(state["n_gain_halvings"])
        self.last_error = None if state["last_error"] is None else float(state["last_error"])
        self.n_updates = int(state["n_updates"])
        if self.passage == "per-joint":
            joints = state["passage_joints"]
            scales = np.array(joints["scales"], dtype=float)
            if scales.shape != self.joint_scales.shape:
                raise UsageError(f"checkpoint joint scales have shape {scales.shape}, expected {self.joint_scales.shape}")
            self.joint_scales = scales
            self.joint_previous = np.array([[math.nan, math.nan] if p is None else p for p in joints["previous"]],
                                           dtype=float)
            self.joint_frozen = np.array(joints["frozen"], dtype=bool)
        elif self.passage == "uniform":
            passage = state["passage"]
            self.scale_index = int(passage["scale_index"])
            self.steps_at_scale = int(passage["steps_at_scale"])
            self.settled = bool(passage["settled"])
            self.tried = [(int(i), float(c), t) for i, c, t in passage["tried"]]
        self._command = self.policy(self.targets)
        self._pending = False


    def new_plant(self) -> None:
        """Go on learning on another plant than the one the state was learned on (the real
        arm after the simulator): the gain and its safeguard start again (the last error
        was another plant's), and the passage speed the search chose is kept (settled: the
        few executions on the new plant remove its residual at that speed)."""
        if self._pending:
            raise RuntimeError("new_plant() between ask() and tell(): the pending roll-out would be lost")
        self.gain = float(self.params.ilc_gain)
        self.n_gain_halvings = 0
        self.last_error = None
        if self.passage == "uniform":
            self.settled = True
            self.steps_at_scale = 0
        elif self.passage == "per-joint":  # the passage is kept: no further slowing on the new plant
            self.joint_frozen[:] = True

    def start_from(self, state: dict) -> None:
        """Start a run on a new plant from another run's :meth:`state`: :meth:`restore`,
        :meth:`new_plant`, and the update count from 0 (this run's own updates)."""
        self.restore(state)
        self.new_plant()
        self.n_updates = 0


def _ilc_prior(promp: ProMP, via_points: Sequence[ViaPoint], prior: str):
    """(cov, H, noise): the prior ILC conditions and its observations, the via-points'
    positions and, for the "min-acceleration" prior, the start and goal positions and
    velocities (std 1e-6)."""
    basis, n_joints, nb = promp.basis, promp.n_joints, promp.basis.n_basis
    H = promp.observation_matrix([v.time for v in via_points])
    noise = [np.full(n_joints, v.std**2) for v in via_points]
    if prior == "promp":
        cov = np.asarray(promp.cov, dtype=float)
    else:
        # Commanded acceleration energy per joint, A = int psi''(t) psi''(t)^T dt.
        t = np.linspace(0.0, basis.duration, 40 * nb + 1)
        accel = basis(t, derivative=2)
        energy = accel.T @ accel * (t[1] - t[0])
        ridge = 1e-4 * np.trace(energy) / nb  # a small ridge keeps the inverse finite
        block = np.linalg.inv(energy + ridge * np.eye(nb))
        block *= promp_prior_scale(promp) / np.mean(np.diag(block))
        cov = np.kron(np.eye(n_joints), block)
        ends = np.array([0.0, basis.duration])
        for derivative in (0, 1):
            phi = basis(ends, derivative)
            H = np.hstack([H, *[block_basis(row, n_joints) for row in phi]])
            noise += [np.full(n_joints, 1e-12)] * len(ends)
    return cov, H, noise


def _ilc_conditioning(promp: ProMP, via_points: Sequence[ViaPoint], prior: str, velocity_rows=None):
    """(mean, G, held) with policy(y*) = mean + G @ concat(y*, held): Eq. 15 as a linear map.

    The observations are the via-points' positions (targets y*, their std) and, for the
    "min-acceleration" prior, the start and goal positions and velocities of the
    imitation mean (``held``, std 1e-6), so that the correction leaves the ends alone.
    ``velocity_rows`` (H_v, std): further observations after those, whose targets the
    caller appends to y (the passage-speed search's velocities at the via-points).
    """
    mean = np.asarray(promp.mean, dtype=float)
    cov, H, noise = _ilc_prior(promp, via_points, prior)
    held = H[:, len(via_points) * promp.n_joints :].T @ mean
    if velocity_rows is not None:
        Hv, std = velocity_rows
        H = np.hstack([H, Hv])
        noise = noise + [np.full(promp.n_joints, std**2)] * (Hv.shape[1] // promp.n_joints)
    S = np.diag(np.concatenate(noise)) + H.T @ cov @ H
    gain = np.linalg.solve(S, (cov @ H).T).T  # Sigma H S^-1
    # policy(y) = mean + gain (y - H^T mean) = (mean - gain H^T mean) + gain y
    return mean - gain @ (H.T @ mean), gain, held


#: Std (rad/s) of the velocity observations of the passage-speed search.
PASSAGE_VELOCITY_STD = 1e-3
#: Per-joint passage: the spread a joint is slowed to, as a share of the tolerance (the
#: rest is the margin for arms the ensemble does not hold), and the slowest scale.
PASSAGE_GOAL = 0.95
PASSAGE_MIN_SCALE = 0.05


def _passage_conditioning(promp: ProMP, via_points: Sequence[ViaPoint], prior: str, nominal: np.ndarray):
    """(mean, G, held, velocity): :func:`_ilc_conditioning` with the velocity at each
    via-point observed as well, policy(y*, s) = mean + G @ concat(y*, held, s * velocity),
    ``velocity`` that of the weights ``nominal`` at the via-points (stacked per via-point, per joint)."""
    phi1 = promp.basis(np.array([v.time for v in via_points]), 1)
    Hv = np.hstack([block_basis(row, promp.n_joints) for row in phi1])
    mean, gain, held = _ilc_conditioning(promp, via_points, prior, (Hv, PASSAGE_VELOCITY_STD))
    return mean, gain, held, Hv.T @ np.asarray(nominal, dtype=float)


def promp_prior_scale(promp: ProMP) -> float:
    """Mean variance per weight of the ProMP's covariance (the scale of ILC's smooth prior)."""
    return float(np.mean(np.diag(promp.cov)))
