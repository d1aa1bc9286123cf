"""The "promp" exploration noise's shape, shared by PI2's family and the black-box learners."""

from __future__ import annotations

import numpy as np

from skillbus.errors import UsageError
from skillbus.primitives.promp import ProMP

__all__ = ["exploration_factor"]


def exploration_factor(promp: ProMP) -> np.ndarray:
    """A with A A^T = Sigma_promp / sbar^2, sbar^2 = mean(diag(Sigma_promp)).

    ``sigma * A @ z`` with z ~ N(0, I) is the "promp" exploration noise: covariance
    (sigma / sbar)^2 Sigma_promp, average per-weight variance sigma^2.

    Returns
    -------
    A : array, shape (n_weights, n_weights)
        Lower-triangular (the Cholesky factor of Sigma_promp divided by sbar).
    """
    cov = np.asarray(promp.cov, dtype=float)
    sbar = float(np.sqrt(np.mean(np.diag(cov))))
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise UsageError(
            "learner.exploration = 'promp' needs a positive definite ProMP covariance, "
            "and this one is not; give the ProMP an isotropic prior (promp.prior_std > 0)"
        ) from None
    return chol / sbar
