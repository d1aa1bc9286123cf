"""Learners with an ask/tell shape: PI2, Bayesian-PI2, the one-shot conditioning and ILC.

The black-box learners (CMA-ES, PI^BB) are in :mod:`skillbus.learn.bbo`; :func:`make_learner`
builds any of them by name and :class:`Learner` is the contract they all keep.

``ask()`` returns the K weight vectors to roll out in this update; ``tell(costs,
via_point_errors)`` takes the K per-time-step cost arrays (same order) and, for the
learners that use what the robot executed, the K via-point errors (executed minus
desired, shape (K, n_via_points, n_joints)), and returns the new policy weights. The
roll-outs themselves happen elsewhere (in-process, or on workers over the bus), so a
learner holds no simulator and does no I/O. Randomness comes from the Generator given
at construction, drawn only in ``ask()``.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from skillbus.errors import UsageError
from skillbus.learn.bbo import CMAES, PIBB
from skillbus.learn.exploration import exploration_factor
from skillbus.learn.pi2 import pi2_update
from skillbus.primitives.promp import ProMP, ViaPoint, block_basis, condition_gaussian
from skillbus.task.params import ALGORITHMS, EXPLORATIONS, LearnerParams

__all__ = [
    "ALGORITHMS",
    "EXPLORATIONS",
    "Learner",
    "LearnerParams",
    "PI2",
    "BayesPI2",
    "Conditioning",
    "ILC",
    "make_learner",
    "heuristic_window",
    "exploration_factor",
    "relative_change",
]

@runtime_checkable
class Learner(Protocol):
    """The ask/tell contract every learner keeps (built by :func:`make_learner`).

    One update is ``batch = ask()``, the K roll-outs of ``batch`` (elsewhere), then
    ``tell(per_step_costs, via_point_errors)``. Randomness comes only from the
    Generator given at construction and is drawn only in ``ask()``; ``state()`` taken
    after a ``tell()`` and given to ``restore()`` of a freshly built learner (same
    ProMP, via-points, times, parameters) continues bit-identically.

    Attributes
    ----------
    name : str
        The algorithm's name, one of ALGORITHMS.
    weights : array, shape (n_weights,)
        The current (noise-free) policy.
    sigma : float
        Current exploration scale (rad; 0 for learners that do not explore).
    n_updates : int
        Completed updates.
    finished : bool
        No more updates are wanted (``max_updates`` reached, or one-shot done).
    overlap_evaluation : bool
        A class attribute: the loop may roll out the noise-free policy after update u
        in the same evaluator call as the batch of update u + 1 (``ask()`` before the
        stop test of row u is known). False where that gains nothing: ILC's next batch
        is its noise-free policy itself, and the one-shot conditioning has no batch.
    """

    name: str
    overlap_evaluation: bool

    @property
    def weights(self) -> np.ndarray: ...

    @property
    def sigma(self) -> float: ...

    @property
    def n_updates(self) -> int: ...

    @property
    def finished(self) -> bool: ...

    def ask(self) -> np.ndarray:
        """Weights of this update's roll-outs, shape (K, n_weights); raises if one is pending."""
        ...

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None) -> np.ndarray:
        """Costs (K, n_steps) and via-point errors (K, n_via_points, n_joints) of the
        pending batch, executed minus desired; returns the new weights, shape (n_weights,)."""
        ...

    def state(self) -> dict:
        """JSON-safe checkpoint; raises between ``ask()`` and ``tell()``."""
        ...

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state`, bit for bit."""
        ...


def relative_change(previous: float, current: float) -> float:
    """|current - previous| / |previous| (inf when previous is 0 and current is not)."""
    if previous == current:
        return 0.0
    if previous == 0.0:
        return float("inf")
    return abs(current - previous) / abs(previous)


def heuristic_window(promp: ProMP, times: Sequence[float], half_width: int) -> np.ndarray:
    """Boolean mask of the bases that Bayesian-PI2 perturbs in a directed way (Eq. 16).

    For each via-point time: the basis with the largest activation there and
    ``half_width`` on each side (clipped at the ends), for every joint.

    Returns
    -------
    mask : array of bool, shape (n_joints * n_basis,)
    """
    nb = promp.basis.n_basis
    per_joint = np.zeros(nb, dtype=bool)
    phi = promp.basis(np.asarray(times, dtype=float))
    for row in phi:
        centre = int(np.argmax(row))
        per_joint[max(0, centre - half_width) : min(nb, centre + half_width + 1)] = True
    return np.tile(per_joint, promp.n_joints)


class PI2:
    """PI2 on the ProMP weights (Algorithm 1).

    The exploration noise is eps_k ~ N(0, sigma^2 I) (Eq. 14) or, with
    ``params.exploration = "promp"``, eps_k = sigma A z_k with A A^T = Sigma_promp / sbar^2
    (:func:`exploration_factor`, computed once). Both consume the same standard normal
    draws z, shape (K, n_weights), one batch per ``ask()``.

    Parameters
    ----------
    promp : ProMP
        The imitation result; its mean is the initial policy.
    via_points : sequence of ViaPoint
        The task's via-points (used by Bayesian-PI2 and the conditioning baseline).
    t : array, shape (n_steps,)
        Control times of a roll-out, at which the costs are given.
    params : LearnerParams
    rng : numpy.random.Generator
    """

    name = "pi2"
    overlap_evaluation = True

    def __init__(
        self,
        promp: ProMP,
        via_points: Sequence[ViaPoint],
        t: np.ndarray,
        params: LearnerParams,
        rng: np.random.Generator,
    ) -> None:
        self.promp = promp
        self.via_points = tuple(via_points)
        self.params = params
        self.rng = rng
        self.phi = promp.basis(np.asarray(t, dtype=float))
        self.weights = np.array(promp.mean, dtype=float)
        self.sigma = float(params.sigma)
        self.n_updates = 0
        self._eps: np.ndarray | None = None
        self._base: np.ndarray | None = None
        self._factor = exploration_factor(promp) if params.exploration == "promp" else None

    @property
    def finished(self) -> bool:
        return self.n_updates >= self.params.max_updates

    def state(self) -> dict:
        """Everything needed to continue exactly where this learner is (JSON-safe)."""
        if self._eps is not None:
            raise RuntimeError("state() between ask() and tell(): the pending batch would be lost")
        return {"weights": self.weights.tolist(), "sigma": self.sigma, "n_updates": self.n_updates,
                "rng": self.rng.bit_generator.state}

    def restore(self, state: dict) -> None:
        """Continue from :meth:`state`: the same next batches, bit for bit."""
        weights = np.array(state["weights"], dtype=float)
        if weights.shape != self.weights.shape:
            raise UsageError(f"checkpoint weights have shape {weights.shape}, expected {self.weights.shape}")
        self.weights = weights
        self.sigma = float(state["sigma"])
        self.n_updates = int(state["n_updates"])
        self.rng.bit_generator.state = state["rng"]

    def _gaussian(self) -> np.ndarray:
        """Gaussian perturbations of Eq. 14, shape (K, n_weights), isotropic or ProMP-shaped."""
        shape = (self.params.n_rollouts, self.weights.shape[0])
        if self._factor is None:
            return self.sigma * self.rng.standard_normal(shape)  # v0.1's draws, bit for bit
        return self.sigma * (self.rng.standard_normal(shape) @ self._factor.T)

    def _exploration(self) -> np.ndarray:
        """Perturbations eps_k of Eq. 14, shape (K, n_weights)."""
        return self._gaussian()

    def ask(self) -> np.ndarray:
        """Weights of the K roll-outs of this update, shape (K, n_weights)."""
        if self._eps is not None:
            raise RuntimeError("ask() called twice without tell(): the pending batch would be lost")
        self._base = self.weights.copy()
        self._eps = self._exploration()
        return self._base[None, :] + self._eps

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None) -> np.ndarray:
        """Update from the costs of the batch of the last ``ask()``.

        Parameters
        ----------
        per_step_costs : array, shape (K, n_steps)
        via_point_errors : array, shape (K, n_via_points, n_joints), optional
            Unused by PI2 (part of the learners' common contract).

        Returns
        -------
        weights : array, shape (n_weights,)
        """
        base, eps = self._base, self._eps  # set together by ask()
        if base is None or eps is None:
            raise RuntimeError("tell() called without a pending ask()")
        new, _ = pi2_update(
            base,
            eps,
            per_step_costs,
            self.phi,
            h=self.params.h,
            control_weight=self.params.control_weight,
        )
        self.weights = new
        self._eps = None
        self._base = None
        self.sigma *= self.params.sigma_decay
        self.n_updates += 1
        return self.weights.copy()


class BayesPI2(PI2):
    """Bayesian-PI2 (Algorithm 2, Eq. 16).

    Before sampling, the current policy is conditioned on the via-points with the
    ProMP's covariance (Eq. 15, mean = current weights; docs/algorithms.md, "Bayesian-PI2"), giving w+.
    On the window of bases around each via-point the perturbation is a positive random
    magnitude times eta = sign(w+ - w); elsewhere it is Gaussian as in PI2. With
    ``exploration = "promp"`` the Gaussian is ProMP-shaped and the sign rule is the same
    (eps -> |eps| * eta on the window), so the magnitudes there keep the demos'
    correlations of size but not of sign.
    """

    name = "bayes-pi2"
    overlap_evaluation = True

    def __init__(self, promp, via_points, t, params, rng) -> None:
        super().__init__(promp, via_points, t, params, rng)
        self.window = heuristic_window(promp, [v.time for v in self.via_points], params.window_half_width)
        self.last_target: np.ndarray | None = None

    def bayesian_estimate(self) -> np.ndarray:
        """w+ of Algorithm 2, line 4, shape (n_weights,)."""
        target, _ = condition_gaussian(self.weights, self.promp.cov, self.promp, self.via_points)
        return target

    def _exploration(self) -> np.ndarray:
        target = self.bayesian_estimate()
        self.last_target = target
        eta = np.sign(target - self.weights)  # line 5
        eta_prime = np.where(self.window, eta, 1.0)  # Eq. 16
        eps = self._gaussian()  # as PI2's, isotropic or ProMP-shaped
        eps = np.where(self.window[None, :], np.abs(eps), eps)  # positive on the window
        return eta_prime[None, :] * eps  # line 6


class Conditioning:
    """One-shot baseline: w+ of Eq. 15 from the ProMP mean, no learning.

    ``ask()`` returns an empty batch; ``tell()`` returns w+ and finishes.
    """

    name = "conditioning"
    overlap_evaluation = False

    def __init__(self, promp, via_points, t, params, rng) -> None:
        self.promp = promp
        self.via_points = tuple(via_points)
        self.params = params
        self.weights = np.array(promp.mean, dtype=float)
        self.sigma = 0.0
        self.n_updates = 0

    @property
    def finished(self) -> bool:
        return self.n_updates >= 1

    def ask(self) -> np.ndarray:
        return np.empty((0, self.weights.shape[0]))

    def state(self) -> dict:
        return {"weights": self.weights.tolist(), "n_updates": self.n_updates}

    def restore(self, state: dict) -> None:
        self.weights = np.array(state["weights"], dtype=float)
        self.n_updates = int(state["n_updates"])

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None) -> np.ndarray:
        self.weights = self.promp.condition(self.via_points).mean.copy()
        self.n_updates = 1
        return self.weights.copy()


class ILC:
    """Iterative learning control of the via-points through Eq. 15 (not in the paper).

    The policy is always the mean of the imitation ProMP (its mean and covariance, not
    the current weights) conditioned (Eq. 15, :func:`condition_gaussian`) on a moving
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


#: A learner class as make_learner builds it: (promp, via_points, t, params, rng) -> Learner.
_LearnerClass = Callable[[ProMP, Sequence[ViaPoint], np.ndarray, LearnerParams, np.random.Generator], Learner]


def make_learner(
    algorithm: str,
    promp: ProMP,
    via_points: Sequence[ViaPoint],
    t: np.ndarray,
    params: LearnerParams,
    rng: np.random.Generator,
) -> Learner:
    """Build the learner named ``algorithm`` (one of ALGORITHMS).

    Parameters
    ----------
    algorithm : str
        One of ALGORITHMS.
    promp : ProMP
        The imitation result: initial policy (and covariance) of every learner.
    via_points : sequence of ViaPoint
    t : array, shape (n_steps,)
        Control times of a roll-out, at which the costs are given.
    params : LearnerParams
    rng : numpy.random.Generator
        The learner's only source of randomness.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm '{algorithm}', expected one of {', '.join(ALGORITHMS)}")
    if algorithm in ("cma-es", "pibb"):

        return (CMAES if algorithm == "cma-es" else PIBB)(promp, via_points, t, params, rng)
    classes: dict[str, _LearnerClass] = {"pi2": PI2, "bayes-pi2": BayesPI2, "conditioning": Conditioning,
                                         "ilc": ILC}
    return classes[algorithm](promp, via_points, t, params, rng)
