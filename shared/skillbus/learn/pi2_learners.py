"""PI2 and Bayesian-PI2 as ask/tell learners (Algorithms 1 and 2) on the ProMP weights.

:class:`PI2` samples the exploration noise (Eq. 14) and updates with
:func:`skillbus.learn.pi2.pi2_update`, the pure update of Eqs. 5-13; :class:`BayesPI2`
directs the noise on the bases around the via-points (:func:`heuristic_window`, Eq. 16)
toward the ProMP conditioned on them (Eq. 15). Both keep the learners' contract
(:class:`skillbus.learn.learner.Learner`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from skillbus.errors import UsageError
from skillbus.learn.exploration import exploration_factor
from skillbus.learn.pi2 import pi2_update
from skillbus.primitives.promp import ProMP, ViaPoint, condition_gaussian
from skillbus.task.costs import via_point_steps
from skillbus.task.params import LearnerParams

__all__ = ["PI2", "BayesPI2", "heuristic_window"]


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

    def _told(self, probabilities: np.ndarray, via_point_errors: np.ndarray | None) -> None:
        """What a subclass keeps of a batch beyond the update (Bayesian-PI2's executed error)."""

    def ask(self) -> np.ndarray:
        """Weights of the K roll-outs of this update, shape (K, n_weights)."""
        if self._eps is not None:
            raise RuntimeError("ask() called twice without tell(): the pending batch would be lost")
        self._base = self.weights.copy()
        self._eps = self._exploration()
        return self._base[None, :] + self._eps

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None,
             worst_errors: np.ndarray | None = None, via_point_spreads: np.ndarray | None = None) -> np.ndarray:
        """Update from the costs of the batch of the last ``ask()``.

        Parameters
        ----------
        per_step_costs : array, shape (K, n_steps)
        via_point_errors : array, shape (K, n_via_points, n_joints), optional
            Unused by PI2; Bayesian-PI2's ``bayes_target = "executed"`` reads it.
        worst_errors : array, shape (K,), optional
            Unused (part of the learners' common contract).
        via_point_spreads : array, shape (K, n_via_points, n_joints), optional
            Unused (part of the learners' common contract).

        Returns
        -------
        weights : array, shape (n_weights,)
        """
        base, eps = self._base, self._eps  # set together by ask()
        if base is None or eps is None:
            raise RuntimeError("tell() called without a pending ask()")
        new, probabilities = pi2_update(
            base,
            eps,
            per_step_costs,
            self.phi,
            h=self.params.h,
            control_weight=self.params.control_weight,
        )
        self._told(probabilities, via_point_errors)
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
        t = np.asarray(t, dtype=float)
        self._steps = via_point_steps([v.time for v in self.via_points], 1.0 / float(t[1] - t[0]), len(t))
        #: What the arm executed at the via-points minus what was commanded there, estimated
        #: from the last batch (``bayes_target = "executed"``), shape (n_via_points, n_joints);
        #: zeros before any: the arm is taken to execute what it is commanded.
        self.executed_offset = np.zeros((len(self.via_points), promp.n_joints))
        self._H = promp.observation_matrix([v.time for v in self.via_points])

    def bayesian_estimate(self) -> np.ndarray:
        """w+ of Algorithm 2, line 4, shape (n_weights,).

        ``bayes_target = "commanded"`` (the default): Eq. 15 on the current weights with the
        via-points as the observation, innovation y* - H^T w. ``"executed"``: the innovation
        is the via-point minus where the arm would be (the paper's "current position y_t"),
        y* - (H^T w + d), d the arm's offset from its command at the via-point
        (:attr:`executed_offset`): the batch's executed-minus-commanded positions, each
        roll-out weighted by its PI2 probability at the via-point's step. The conditioning
        then aims past the target by what the arm falls short of its command.
        """
        via_points = self.via_points
        if self.params.bayes_target == "executed":
            aim = np.array([v.q for v in via_points]) - self.executed_offset
            via_points = tuple(ViaPoint(time=v.time, q=aim[i], std=v.std) for i, v in enumerate(via_points))
        target, _ = condition_gaussian(self.weights, self.promp.cov, self.promp, via_points)
        return target

    def _told(self, probabilities: np.ndarray, via_point_errors: np.ndarray | None) -> None:
        if self.params.bayes_target != "executed":
            return
        if via_point_errors is None:
            raise ValueError("bayes-pi2 with bayes_target = \"executed\" needs the executed via-point errors, got None")
        errors = np.asarray(via_point_errors, dtype=float)  # executed - desired, (K, n_via_points, n_joints)
        desired = np.array([v.q for v in self.via_points])
        assert self._base is not None and self._eps is not None  # set by ask(), cleared after tell()
        thetas = self._base[None, :] + self._eps  # the batch's weights
        commanded = (thetas @ self._H).reshape(errors.shape)
        offsets = desired[None] + errors - commanded
        p = np.asarray(probabilities, dtype=float)[:, self._steps]  # (K, n_via_points)
        self.executed_offset = np.einsum("kv,kvj->vj", p / p.sum(axis=0, keepdims=True), offsets)

    def state(self) -> dict:
        state = super().state()
        if self.params.bayes_target == "executed":
            state["executed_offset"] = self.executed_offset.tolist()
        return state

    def restore(self, state: dict) -> None:
        super().restore(state)
        if self.params.bayes_target == "executed":
            self.executed_offset = np.array(state["executed_offset"], dtype=float)

    def _exploration(self) -> np.ndarray:
        target = self.bayesian_estimate()
        self.last_target = target
        eta = np.sign(target - self.weights)  # line 5
        eta_prime = np.where(self.window, eta, 1.0)  # Eq. 16
        eps = self._gaussian()  # as PI2's, isotropic or ProMP-shaped
        eps = np.where(self.window[None, :], np.abs(eps), eps)  # positive on the window
        return eta_prime[None, :] * eps  # line 6
