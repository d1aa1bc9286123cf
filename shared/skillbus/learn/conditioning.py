"""The one-shot conditioning baseline: the ProMP mean conditioned on the via-points (Eq. 15),
no learning, as a learner of the ask/tell contract (:class:`skillbus.learn.learner.Learner`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["Conditioning"]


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

    def tell(self, per_step_costs: np.ndarray, via_point_errors: np.ndarray | None = None,
             worst_errors: np.ndarray | None = None, via_point_spreads: np.ndarray | None = None) -> np.ndarray:
        self.weights = self.promp.condition(self.via_points).mean.copy()
        self.n_updates = 1
        return self.weights.copy()
