"""Black-box learners on the ProMP weights: CMA-ES and PI^BB (not in the paper).

Both see a roll-out only through its total cost J_k = sum of its per-step costs (the
same total as the curve's ``cost``): a whole weight vector is sampled per roll-out and
no time structure is used, unlike PI2's per-step cost-to-go (Eqs. 8, 12, 13). They
keep the learners' contract (:class:`skillbus.learn.learner.Learner`): ``ask()`` returns K
weight vectors, ``tell()`` takes their per-step costs (via-point errors are unused).

Checkpoints hold no pickled object: a learner's state is the JSON list of every total
cost it was told plus the rng state it started from, and :meth:`restore` replays the
updates (sampling again from that rng, telling the same costs) on a fresh learner.
Replay needs no roll-out and ends on the same weights and rng state, which it checks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from skillbus.errors import UsageError
from skillbus.learn.exploration import exploration_factor
from skillbus.learn.pi2 import rollout_probabilities
from skillbus.primitives.promp import ProMP, ViaPoint
from skillbus.task.params import LearnerParams

__all__ = ["CMAES", "PIBB"]


class _ReplayedLearner:
    """ask/tell bookkeeping and checkpoint-by-replay of the black-box learners.

    A subclass implements ``_reset()`` (the state at construction), ``_sample()``
    (draw this update's batch from ``self.rng``, shape (K, n_weights)) and
    ``_update(totals)`` (the update from the batch's total costs, shape (K,)).
    """

    name = ""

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
        self.n_steps = int(np.asarray(t).shape[0])
        self.n_updates = 0
        self.weights = np.array(promp.mean, dtype=float)
        self._rng_start = rng.bit_generator.state
        self._costs: list[list[float]] = []
        self._pending: np.ndarray | None = None
        self._reset()

    # -- the algorithm
    def _reset(self) -> None:
        raise NotImplementedError

    def _sample(self) -> np.ndarray:
        raise NotImplementedError

    def _update(self, totals: np.ndarray) -> None:
        raise NotImplementedError

    # -- the contract
    @property
    def finished(self) -> bool:
        return self.n_updates >= self.params.max_updates

    def ask(self) -> np.ndarray:
        """Weights of the K roll-outs of this update, shape (K, n_weights)."""
        if self._pending is not None:
            raise RuntimeError("ask() called twice without tell(): the pending batch would be lost")
        self._pending = self._sample()
        return self._pending.copy()

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None,
             worst_errors: np.ndarray | None = None, via_point_spreads: np.ndarray | None = None) -> np.ndarray:
        """Update from the costs of the batch of the last ``ask()``.

        Parameters
        ----------
        per_step_costs : array, shape (K, n_steps)
            Summed per roll-out into its total cost J_k.
        via_point_errors : array, shape (K, n_via_points, n_joints), optional
            Unused (part of the learners' common contract).
        worst_errors : array, shape (K,), optional
            Unused (part of the learners' common contract).
        via_point_spreads : array, shape (K, n_via_points, n_joints), optional
            Unused (part of the learners' common contract).

        Returns
        -------
        weights : array, shape (n_weights,)
        """
        if self._pending is None:
            raise RuntimeError("tell() called without a pending ask()")
        costs = np.asarray(per_step_costs, dtype=float)
        expected = (self._pending.shape[0], self.n_steps)
        if costs.shape != expected:
            raise ValueError(f"costs have shape {costs.shape}, expected {expected}")
        if not np.all(np.isfinite(costs)):
            raise ValueError("costs contain NaN or inf, expected finite values")
        totals = costs.sum(axis=1)
        self._update(totals)
        self._costs.append(totals.tolist())
        self._pending = None
        self.n_updates += 1
        return self.weights.copy()

    def state(self) -> dict:
        """The costs told so far and the initial rng state (JSON-safe); see the module doc."""
        if self._pending is not None:
            raise RuntimeError("state() between ask() and tell(): the pending batch would be lost")
        return {"algorithm": self.name, "rng_start": self._rng_start, "costs": [list(c) for c in self._costs],
                "n_updates": self.n_updates, "weights": self.weights.tolist(), "rng": self.rng.bit_generator.state}

    def restore(self, state: dict) -> None:
        """Replay the updates of :meth:`state` from the initial rng state: bit for bit.

        Raises
        ------
        ValueError
            If the checkpoint is another algorithm's, its costs have the wrong shape, or
            the replay does not end on the checkpoint's weights and rng state (a
            different ProMP, parameters, or cma version than the run that wrote it).
        """
        if state.get("algorithm") != self.name:
            raise UsageError(f"checkpoint is of algorithm {state.get('algorithm')!r}, expected {self.name!r}")
        costs = [np.array(c, dtype=float) for c in state["costs"]]
        for i, c in enumerate(costs):
            if c.shape != (self.params.n_rollouts,):
                raise UsageError(f"checkpoint costs of update {i + 1} have shape {c.shape}, "
                                 f"expected ({self.params.n_rollouts},) (learner.n_rollouts)")
        if len(costs) != int(state["n_updates"]):
            raise UsageError(f"checkpoint holds the costs of {len(costs)} updates, expected n_updates = {state['n_updates']}")
        self.rng.bit_generator.state = state["rng_start"]
        self._rng_start = self.rng.bit_generator.state
        self.weights = np.array(self.promp.mean, dtype=float)
        self._costs, self._pending, self.n_updates = [], None, 0
        self._reset()
        for totals in costs:
            self._sample()
            self._update(totals)
            self._costs.append(totals.tolist())
            self.n_updates += 1
        weights = np.array(state["weights"], dtype=float)
        if weights.shape != self.weights.shape or not np.array_equal(weights, self.weights) \
                or self.rng.bit_generator.state != state["rng"]:
            raise UsageError(
                f"replaying {len(costs)} updates of the checkpoint does not give its weights and rng state: "
                "expected the same ProMP, via-points, [learner] parameters and library versions as the run that wrote it"
            )


class PIBB(_ReplayedLearner):
    """PI^BB: PI2 as a black-box optimiser, with covariance adaptation.

    Stulp & Sigaud (2012), "Path Integral Policy Improvement with Covariance Matrix
    Adaptation" (ICML; PI2-CMA) and "Policy Improvement Methods: Between Black-Box
    Optimization and Episodic Reinforcement Learning" (PI^BB): PI2 with the
    perturbation sampled once per roll-out and applied to the whole parameter vector,
    the cost-to-go replaced by the total cost, and no per-step projection or time
    averaging. Each update:

    1. sample theta_k = w + eps_k, eps_k ~ N(0, Sigma), k = 1..K (``ask()``);
    2. J_k = total cost of roll-out k;
    3. P_k = exp(-h (J_k - min J) / (max J - min J)) / sum (Eq. 6 on one "time step",
       :func:`skillbus.learn.pi2.rollout_probabilities` on J as a (K, 1) array; uniform when
       all J are equal);
    4. w <- sum_k P_k theta_k (computed as w + sum_k P_k eps_k);
    5. Sigma <- (1 - rate) Sigma + rate sum_k P_k (theta_k - w_old)(theta_k - w_old)^T:
       reward-weighted averaging around the *old* mean, as CMA-ES's rank-mu update and
       PI2-CMA do, low-pass filtered with rate = ``pibb_covariance_rate`` (dmpbbo's
       UpdaterCovarAdaptation ``learning_rate``);
    6. every eigenvalue of Sigma is raised to at least ``pibb_min_std``^2 (PI2-CMA bounds
       the eigenvalues, dmpbbo's ``covar_bounds``) so exploration never collapses onto
       the K directions a batch spans.

    Sigma starts at sigma^2 I ("isotropic") or (sigma / sbar)^2 Sigma_promp ("promp").
    There is no sigma decay (``sigma_decay`` is unused): the covariance adaptation
    sets the exploration. ``sigma`` reports sqrt(mean(diag(Sigma))), the average
    per-weight std. Samples are drawn as eps = z @ F^T with F = V sqrt(lambda) from
    the eigendecomposition of Sigma (valid even when ``pibb_min_std`` = 0 leaves Sigma
    singular), z standard normal, shape (K, n_weights).

    Parameters
    ----------
    promp : ProMP
        Its mean is the initial policy.
    via_points : sequence of ViaPoint
        Unused (the common constructor).
    t : array, shape (n_steps,)
    params : LearnerParams
        ``n_rollouts``, ``sigma``, ``exploration``, ``h``, ``pibb_covariance_rate``,
        ``pibb_min_std``, ``max_updates``.
    rng : numpy.random.Generator
    """

    name = "pibb"
    overlap_evaluation = True

    def _reset(self) -> None:
        n = self.weights.shape[0]
        sigma = float(self.params.sigma)
        if self.params.exploration == "promp":
            factor = sigma * exploration_factor(self.promp)
            cov = factor @ factor.T  # (sigma / sbar)^2 Sigma_promp
        else:
            cov = sigma**2 * np.eye(n)
        self._set_covariance(cov)
        self._eps: np.ndarray | None = None

    def _set_covariance(self, cov: np.ndarray) -> None:
        """Symmetrise, bound the eigenvalues below (step 6), keep the sampling factor."""
        cov = 0.5 * (cov + cov.T)
        eigval, eigvec = np.linalg.eigh(cov)
        eigval = np.maximum(eigval, self.params.pibb_min_std**2)
        self.covariance = (eigvec * eigval) @ eigvec.T
        self._factor = eigvec * np.sqrt(eigval)  # F F^T = Sigma

    @property
    def sigma(self) -> float:
        """Average per-weight std, sqrt(mean(diag(Sigma))) (rad)."""
        return float(np.sqrt(np.mean(np.diag(self.covariance))))

    def _sample(self) -> np.ndarray:
        z = self.rng.standard_normal((self.params.n_rollouts, self.weights.shape[0]))
        self._eps = z @ self._factor.T  # step 1
        return self.weights[None, :] + self._eps

    def _update(self, totals: np.ndarray) -> None:
        assert self._eps is not None
        eps = self._eps
        P = rollout_probabilities(totals[:, None], self.params.h)[:, 0]  # step 3, shape (K,)
        self.weights = self.weights + P @ eps  # step 4
        rate = self.params.pibb_covariance_rate
        sample_cov = (eps * P[:, None]).T @ eps  # step 5, around the old mean
        self._set_covariance((1.0 - rate) * self.covariance + rate * sample_cov)  # steps 5, 6
        self._eps = None


class CMAES(_ReplayedLearner):
    """CMA-ES (Hansen's ``cma`` package) on the ProMP weights, total cost as fitness.

    x0 = the ProMP mean, sigma0 = ``params.sigma``, popsize = ``params.n_rollouts``,
    fitness of roll-out k = its total cost J_k. All of cma's defaults otherwise
    (full covariance, CSA step size; mirrored sampling when popsize < 6); its own
    termination criteria end the run too (``finished``; ``stop`` holds them).

    With ``exploration = "promp"`` the search runs in the coordinates
    x = A^-1 (w - mu), A A^T = Sigma_promp / sbar^2 (:func:`exploration_factor`):
    cma starts isotropic there, which is a start with covariance
    sigma0^2 Sigma_promp / sbar^2 in weight space (CMA-ES is invariant under this
    affine change of coordinates, given the matching start); x0 is then 0, i.e. the
    ProMP mean.

    Determinism: cma's ``randn`` option is a function drawing from ``self.rng``, and it
    raises if cma calls it outside ``ask()``; ``seed`` is NaN so cma never seeds or
    reads numpy's global generator (with these options cma 4.x draws nowhere else:
    tests/learn/test_learners_extra.py checks that the global state is untouched). Nothing
    is printed or written (verbose=-9, verb_log=0, verb_disp=0).

    ``sigma`` is cma's current step size (in the whitened coordinates for "promp").

    Parameters
    ----------
    promp : ProMP
    via_points : sequence of ViaPoint
        Unused (the common constructor).
    t : array, shape (n_steps,)
    params : LearnerParams
        ``n_rollouts``, ``sigma``, ``exploration``, ``max_updates``.
    rng : numpy.random.Generator
    """

    name = "cma-es"
    overlap_evaluation = True

    def _reset(self) -> None:
        import cma  # a heavy import, only when CMA-ES runs

        n = self.weights.shape[0]
        mean = np.array(self.promp.mean, dtype=float)
        self._mean = mean
        self._factor = exploration_factor(self.promp) if self.params.exploration == "promp" else None
        x0 = mean if self._factor is None else np.zeros(n)
        self._drawing = False
        options = {
            "popsize": self.params.n_rollouts,
            "randn": self._randn,
            "seed": float("nan"),
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        self._es = cma.CMAEvolutionStrategy(x0, float(self.params.sigma), options)
        self._asked: list[np.ndarray] | None = None
        self.stop: dict = {}
        self.weights = self._to_weights(np.asarray(self._es.mean, dtype=float))

    def _randn(self, *shape: int) -> np.ndarray:
        """cma's ``randn(lam, n)``, from our Generator and only inside ``ask()``."""
        if not self._drawing:
            raise RuntimeError("cma drew random numbers outside ask(): the learner would not be reproducible")
        return self.rng.standard_normal(shape)

    def _to_weights(self, x: np.ndarray) -> np.ndarray:
        """Weights of cma's point(s) x, shape (..., n_weights)."""
        return np.array(x, dtype=float) if self._factor is None else self._mean + x @ self._factor.T

    @property
    def finished(self) -> bool:
        return self.n_updates >= self.params.max_updates or bool(self.stop)

    @property
    def sigma(self) -> float:
        """cma's current step size sigma."""
        return float(self._es.sigma)

    def _sample(self) -> np.ndarray:
        self._drawing = True
        try:
            asked = self._es.ask()
        finally:
            self._drawing = False
        self._asked = asked
        return self._to_weights(np.array(asked, dtype=float))

    def _update(self, totals: np.ndarray) -> None:
        assert self._asked is not None
        self._es.tell(self._asked, [float(j) for j in totals])
        self._asked = None
        self.stop = dict(self._es.stop())  # once per update: replay sees the same calls
        self.weights = self._to_weights(np.asarray(self._es.mean, dtype=float))
