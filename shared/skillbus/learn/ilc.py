"""Iterative learning control of the via-points through Eq. 15 (not in the paper), as a learner
of the ask/tell contract (:class:`skillbus.learn.learner.Learner`).

:class:`ILC` moves the conditioning target against the via-point error the robot
executed; the conditioning it applies is one linear map, built once.
"""

from __future__ import annotations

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
        return self._mean + self._gain_matrix @ y

    def ask(self) -> np.ndarray:
        """The current policy, once and noise-free, shape (1, n_weights)."""
        if self._pending:
            raise RuntimeError("ask() called twice without tell(): the pending roll-out would be lost")
        self._pending = True
        return self._command[None, :].copy()

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None) -> np.ndarray:
        """Move the target against the executed via-point error.

        Parameters
        ----------
        per_step_costs : array, shape (1, n_steps)
            Checked, not used.
        via_point_errors : array, shape (1, n_via_points, n_joints)
            Executed minus desired position at each via-point (rad). Required.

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
        self._command = self.policy(self.targets)
        self.weights = self._command.copy()
        self.n_updates += 1
        self._pending = False
        return self.weights.copy()

    def state(self) -> dict:
        """Everything needed to continue exactly where this learner is (JSON-safe)."""
        if self._pending:
            raise RuntimeError("state() between ask() and tell(): the pending roll-out would be lost")
        return {"weights": self.weights.tolist(), "targets": self.targets.tolist(), "gain": self.gain,
                "n_gain_halvings": self.n_gain_halvings, "last_error": self.last_error,
                "n_updates": self.n_updates}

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
        self._command = self.policy(self.targets)
        self._pending = False


def _ilc_conditioning(promp: ProMP, via_points: Sequence[ViaPoint], prior: str):
    """(mean, G, held) with policy(y*) = mean + G @ concat(y*, held): Eq. 15 as a linear map.

    The observations are the via-points' positions (targets y*, their std) and, for the
    "min-acceleration" prior, the start and goal positions and velocities of the
    imitation mean (``held``, std 1e-6), so that the correction leaves the ends alone.
    """
    basis, n_joints, nb = promp.basis, promp.n_joints, promp.basis.n_basis
    mean = np.asarray(promp.mean, dtype=float)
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
    held = H[:, len(via_points) * n_joints :].T @ mean
    S = np.diag(np.concatenate(noise)) + H.T @ cov @ H
    gain = np.linalg.solve(S, (cov @ H).T).T  # Sigma H S^-1
    # policy(y) = mean + gain (y - H^T mean) = (mean - gain H^T mean) + gain y
    return mean - gain @ (H.T @ mean), gain, held


def promp_prior_scale(promp: ProMP) -> float:
    """Mean variance per weight of the ProMP's covariance (the scale of ILC's smooth prior)."""
    return float(np.mean(np.diag(promp.cov)))
