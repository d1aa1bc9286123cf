"""The learners' contract and registry: :class:`Learner`, the ask/tell shape every learner
keeps, and :func:`make_learner`, which builds any of them by name.

The learners are PI2 and Bayesian-PI2 (:mod:`skillbus.learn.pi2_learners`), the one-shot
conditioning (:mod:`skillbus.learn.conditioning`), ILC (:mod:`skillbus.learn.ilc`), and
the black-box CMA-ES and PI^BB (:mod:`skillbus.learn.bbo`); their names are
:data:`ALGORITHMS` and their parameters :class:`LearnerParams`, both defined in
:mod:`skillbus.task.params` and named here with the registry.

``ask()`` returns the K weight vectors to roll out in this update; ``tell(costs,
via_point_errors)`` takes the K per-time-step cost arrays (same order) and, for the
learners that use what the robot executed, the K via-point errors (executed minus
desired, shape (K, n_via_points, n_joints)), and returns the new policy weights. The
roll-outs themselves happen elsewhere (in-process, or on workers over the bus), so a
learner holds no simulator and does no I/O. Randomness comes from the Generator given
at construction, drawn only in ``ask()``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from skillbus.learn.bbo import CMAES, PIBB
from skillbus.learn.conditioning import Conditioning
from skillbus.learn.ilc import ILC
from skillbus.learn.pi2_learners import PI2, BayesPI2
from skillbus.primitives.promp import ProMP, ViaPoint
from skillbus.task.params import ALGORITHMS, EXPLORATIONS, LearnerParams

__all__ = [
    "ALGORITHMS",
    "EXPLORATIONS",
    "Learner",
    "LearnerParams",
    "make_learner",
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

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None,
             worst_errors: np.ndarray | None = None, via_point_spreads: np.ndarray | None = None) -> np.ndarray:
        """Costs (K, n_steps) and via-point errors (K, n_via_points, n_joints) of the
        pending batch, executed minus desired, and each roll-out's largest absolute
        via-point error (K,) (on an ensemble, its worst arm's; ILC's passage-speed search
        reads it) and, on an ensemble, half the range of each joint's error over the arms
        (K, n_via_points, n_joints; ILC's per-joint passage reads it); returns the new
        weights, shape (n_weights,)."""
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
