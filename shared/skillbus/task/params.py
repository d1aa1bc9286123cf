"""The learners' parameters, as a task file's [learner] table gives them (config apart
from the algorithms that read it: skillbus.learn.learner and its learners)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

__all__ = ["ALGORITHMS", "BAYES_TARGETS", "EXPLORATIONS", "ILC_PASSAGES", "ILC_PRIORS", "LearnerParams"]

ALGORITHMS = ("bayes-pi2", "pi2", "conditioning", "ilc", "cma-es", "pibb")
#: Priors ILC conditions from (``learner.ilc_prior``).
ILC_PRIORS = ("min-acceleration", "promp")
#: How ILC chooses the passage at the via-points (``learner.ilc_passage``).
ILC_PASSAGES = ("positions", "uniform", "per-joint")

#: What Bayesian-PI2's conditioning compares the via-points with (``learner.bayes_target``).
BAYES_TARGETS = ("commanded", "executed")

#: Shapes of the exploration noise (``learner.exploration``).
EXPLORATIONS = ("isotropic", "promp")


@dataclass(frozen=True)
class LearnerParams:
    """Parameters of the learners, as the task file's [learner] table gives them.

    Every learner reads the ones it needs: PI2 and Bayesian-PI2 all but the ``ilc_``
    and ``pibb_`` ones; ILC ``ilc_gain`` and ``max_updates``; CMA-ES ``n_rollouts``,
    ``sigma``, ``exploration`` and ``max_updates``; PI^BB those and ``h`` and the
    ``pibb_`` ones. The loop reads the stop rule (``stop_rel_change``, ``stop_window``,
    ``tolerance``, ``max_updates``).

    Attributes
    ----------
    n_rollouts : int
        K, roll-outs per update (the population size of CMA-ES and PI^BB).
    sigma : float
        Standard deviation (rad) of the exploration noise per basis weight at the first
        update (Eq. 14: "proportional to the order of magnitude of the data"); CMA-ES's
        initial step size sigma0.
    sigma_decay : float
        PI2 and Bayesian-PI2: sigma is multiplied by this after every update, in (0, 1].
    h : float
        Sharpness of the roll-out probabilities (Eq. 6); PI^BB uses it on the total cost.
    window_half_width : int
        Bayesian-PI2: bases on each side of the most active basis at a via-point that
        get the directed perturbation (Eq. 16; 5 in the paper).
    control_weight : float
        r of R = r I in the control-cost term of Eq. 8.
    stop_rel_change : float
        Stop when the relative change of the noise-free cost between two updates stays
        below this for ``stop_window`` updates in a row (Algorithm 1, line 7); 0 disables
        the test.
    stop_window : int
        Consecutive updates the change must stay small: one small change happens by
        chance while PI2 is still far from the via-point.
    max_updates : int
        Upper bound on the number of updates.
    exploration : {"isotropic", "promp"}
        Shape of the exploration noise. "isotropic": eps ~ N(0, sigma^2 I) (Eq. 14, the
        paper's). "promp": eps ~ N(0, (sigma / sbar)^2 Sigma_promp) with
        sbar^2 = mean(diag(Sigma_promp)): the average per-weight std is still sigma, but
        the perturbations are correlated like the demonstrations (across bases and
        joints). PI2 and Bayesian-PI2 draw it; PI^BB starts its covariance there and
        CMA-ES searches in the coordinates where it is isotropic. ILC does not explore.
    tolerance : float
        Via-point error (rad, the worst joint) within which the loop stops the run
        (for ``stop_window`` updates in a row); 0 disables that test. Read by the loop,
        not by the learners.
    ilc_gain : float
        ILC: the learning gain L of y*_{k+1} = y*_k - L e_k, in (0, 2). The update
        converges when |1 - L J| < 1 for the plant's gain J; J near 1 makes L = 1 a
        deadbeat step. Halved after any update whose error grew (see :class:`ILC`).
    ilc_prior : {"min-acceleration", "promp"}
        ILC: the Gaussian its policy is conditioned from. "promp": the imitation ProMP
        (Eq. 15 as the paper uses it); its isotropic prior puts much of a far
        via-point's correction on the few bases around it, a sharp bump (on Sect. 5.2
        corrected 83x the imitation's smoothness cost). "min-acceleration": the ProMP's
        mean with a covariance proportional to the inverse of the commanded
        acceleration energy, start and goal held: the smoothest correction that passes
        the targets (1.5x and 8.6x on Sect. 5.1 and 5.2 corrected, docs/algorithms.md).
    pibb_covariance_rate : float
        PI^BB: the low-pass rate of the covariance adaptation,
        Sigma <- (1 - rate) Sigma + rate * sum_k P_k (theta_k - w)(theta_k - w)^T,
        in (0, 1]. 1 replaces Sigma by the reward-weighted sample covariance of K
        samples around the old mean, rank <= K in 186 dimensions, so every other
        direction falls to ``pibb_min_std`` at once; 0.1 keeps 90 % of the previous
        shape per update (higher rates converge prematurely: docs/algorithms.md).
    pibb_min_std : float
        PI^BB: lower bound (rad) on the square root of every eigenvalue of Sigma, so the
        exploration never collapses (>= 0; 0 disables the bound).
    ilc_speed_scales : tuple of float
        ILC: passage speeds to try, as fractions of the nominal skill's joint velocity at
        the via-points, fastest first, each in (0, 1]; () (the default): the via-points'
        positions only. With scales, ILC also conditions the velocity at each via-point
        (Eq. 15 with the basis derivative) and keeps the fastest scale whose worst error
        meets ``tolerance``, else the scale of lowest cost (see :class:`~skillbus.learn.ilc.ILC`).
    ilc_steps_per_scale : int
        ILC with scales: updates spent at a scale that misses the tolerance before the next.
    ilc_passage : {"", "positions", "uniform", "per-joint"}
        ILC: how the passage at the via-points is chosen. "positions": positions only;
        "uniform": the search over ``ilc_speed_scales``; "per-joint": each joint's
        velocity at each via-point slowed from the nominal skill's until the spread of
        that joint's error over the ensemble's arms (the part no shift of the target
        removes) is within the tolerance (see :class:`~skillbus.learn.ilc.ILC`). ""
        (the default): "uniform" with scales, else "positions".
    bayes_target : {"commanded", "executed"}
        Bayesian-PI2: what the conditioning of Algorithm 2, line 4 compares the via-points
        with: the current policy's commanded position (the default, as Eq. 15 reads), or
        what the arm executed (the paper's "current position y_t"; see
        :meth:`~skillbus.learn.pi2_learners.BayesPI2.bayesian_estimate`).
    """

    n_rollouts: int = 10
    sigma: float = 0.05
    sigma_decay: float = 0.96
    h: float = 10.0
    window_half_width: int = 5
    control_weight: float = 0.0
    stop_rel_change: float = 1e-4
    stop_window: int = 5
    max_updates: int = 100
    exploration: str = "isotropic"
    tolerance: float = 1e-3
    ilc_gain: float = 1.0
    ilc_prior: str = "min-acceleration"
    pibb_covariance_rate: float = 0.1
    pibb_min_std: float = 1e-4
    ilc_speed_scales: tuple[float, ...] = ()
    ilc_steps_per_scale: int = 3
    bayes_target: str = "commanded"
    ilc_passage: str = ""

    def __post_init__(self) -> None:
        if not (isinstance(self.n_rollouts, int) and self.n_rollouts >= 2):
            raise ValueError(f"learner.n_rollouts is {self.n_rollouts!r}, expected an integer >= 2")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"learner.sigma is {self.sigma!r}, expected a positive number (rad)")
        if not (0.0 < self.sigma_decay <= 1.0):
            raise ValueError(f"learner.sigma_decay is {self.sigma_decay!r}, expected a value in (0, 1]")
        if not (np.isfinite(self.h) and self.h > 0):
            raise ValueError(f"learner.h is {self.h!r}, expected a positive number")
        if not (isinstance(self.window_half_width, int) and self.window_half_width >= 0):
            raise ValueError(
                f"learner.window_half_width is {self.window_half_width!r}, expected an integer >= 0"
            )
        if not (np.isfinite(self.control_weight) and self.control_weight >= 0):
            raise ValueError(f"learner.control_weight is {self.control_weight!r}, expected >= 0")
        if not (np.isfinite(self.stop_rel_change) and self.stop_rel_change >= 0):
            raise ValueError(f"learner.stop_rel_change is {self.stop_rel_change!r}, expected >= 0")
        if not (isinstance(self.stop_window, int) and self.stop_window >= 1):
            raise ValueError(f"learner.stop_window is {self.stop_window!r}, expected an integer >= 1")
        if not (isinstance(self.max_updates, int) and self.max_updates >= 1):
            raise ValueError(f"learner.max_updates is {self.max_updates!r}, expected an integer >= 1")
        if not (isinstance(self.exploration, str) and self.exploration in EXPLORATIONS):
            raise ValueError(
                f"learner.exploration is {self.exploration!r}, expected one of "
                + ", ".join(repr(e) for e in EXPLORATIONS)
            )
        if not (_is_real(self.tolerance) and np.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(
                f"learner.tolerance is {self.tolerance!r}, expected a number >= 0 (rad; 0 disables it)"
            )
        if not (_is_real(self.ilc_gain) and 0.0 < self.ilc_gain < 2.0):
            raise ValueError(f"learner.ilc_gain is {self.ilc_gain!r}, expected a value in (0, 2)")
        if self.ilc_prior not in ILC_PRIORS:
            raise ValueError(f"learner.ilc_prior is {self.ilc_prior!r}, expected one of {', '.join(ILC_PRIORS)}")
        if not (_is_real(self.pibb_covariance_rate) and 0.0 < self.pibb_covariance_rate <= 1.0):
            raise ValueError(
                f"learner.pibb_covariance_rate is {self.pibb_covariance_rate!r}, expected a value in (0, 1]"
            )
        if not (_is_real(self.pibb_min_std) and np.isfinite(self.pibb_min_std) and self.pibb_min_std >= 0):
            raise ValueError(f"learner.pibb_min_std is {self.pibb_min_std!r}, expected a number >= 0 (rad)")

        scales = self.ilc_speed_scales
        if not (isinstance(scales, tuple) and all(_is_real(v) and 0.0 < v <= 1.0 for v in scales)
                and list(scales) == sorted(scales, reverse=True) and len(set(scales)) == len(scales)
                and len(scales) <= 16):
            raise ValueError(f"learner.ilc_speed_scales is {list(scales) if isinstance(scales, tuple) else scales!r}, "
                             "expected at most 16 distinct fractions in (0, 1], fastest first")
        if not (isinstance(self.ilc_steps_per_scale, int) and 1 <= self.ilc_steps_per_scale <= 100):
            raise ValueError(f"learner.ilc_steps_per_scale is {self.ilc_steps_per_scale!r}, expected 1 to 100")

        if self.ilc_passage not in ("", *ILC_PASSAGES):
            raise ValueError(f"learner.ilc_passage is {self.ilc_passage!r}, expected one of: {', '.join(ILC_PASSAGES)}")
        if self.ilc_passage == "uniform" and not scales:
            raise ValueError("learner.ilc_passage is 'uniform' but ilc_speed_scales is empty: expected the scales to try")
        if self.ilc_passage in ("positions", "per-joint") and scales:
            raise ValueError(f"learner.ilc_passage is {self.ilc_passage!r}, which tries no scales, but "
                             "ilc_speed_scales is set: expected one or the other")
        if self.bayes_target not in BAYES_TARGETS:
            raise ValueError(f"learner.bayes_target is {self.bayes_target!r}, expected one of: {', '.join(BAYES_TARGETS)}")

    @property
    def passage(self) -> str:
        """ILC's passage mode, the default resolved: "positions", "uniform" or "per-joint"."""
        return self.ilc_passage or ("uniform" if self.ilc_speed_scales else "positions")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict:
        """Plain data for the task's digest: the fields added after v0.1 only where they
        differ from their defaults, so a v0.1 task keeps the digest it had (its run
        folders still resume)."""
        defaults = {f.name: f.default for f in fields(self)}
        out = {k: v for k, v in asdict(self).items() if k not in _AFTER_V01 or v != defaults[k]}
        if "ilc_speed_scales" in out:
            out["ilc_speed_scales"] = list(out["ilc_speed_scales"])
        return out


#: Fields added after v0.1: at their defaults a task reads as v0.1 wrote it.
_AFTER_V01 = ("exploration", "tolerance", "ilc_gain", "ilc_prior", "pibb_covariance_rate", "pibb_min_std",
              "ilc_speed_scales", "ilc_steps_per_scale", "bayes_target", "ilc_passage")


def _is_real(value: object) -> bool:
    """A real number (int or float, numpy's included), not a bool."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


