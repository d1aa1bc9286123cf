"""Probabilistic movement primitives (ProMP) over the six UR5 joints.

Paper Sect. 2 (Eqs. 1-4) and Sect. 4 (Eq. 15). Pure numpy: no I/O, no global state,
no function mutates its inputs.

Conventions
-----------
- Phase ``z = t / duration`` in [0, 1] (the paper's z_t = t, scaled to the duration).
- ``n_basis`` normalised Gaussian basis functions per joint, centres evenly spread over
  [0, 1] (docs/algorithms.md, "ProMP").
- The weights of all joints are stacked joint-major into one vector of
  ``n_joints * n_basis`` (186 for the UR5 with 31 bases): ``weights[j * n_basis + b]`` is
  basis ``b`` of joint ``j``. ``weights.reshape(n_joints, n_basis)`` gives the per-joint
  view.
- One full covariance over the stacked vector keeps the correlation between joints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from skillbus.errors import UsageError

__all__ = [
    "BasisFunctions",
    "ProMP",
    "ViaPoint",
    "fit_weights",
    "block_basis",
]

#: Overlap of two neighbouring (unnormalised) basis functions at the midpoint between
#: their centres. The width follows movement_primitives' choice
#: h = -1 / (8 N^2 ln(overlap)), i.e. a Gaussian variance that shrinks as 1/N^2 so the
#: bases overlap the same way whatever their number.
BASIS_OVERLAP = 0.7


def basis_width(n_basis: int, overlap: float = BASIS_OVERLAP) -> float:
    """Variance ``h`` (in phase units squared) of each Gaussian basis function."""
    if n_basis < 2:
        raise ValueError(f"n_basis is {n_basis}, expected at least 2")
    if not 0.0 < overlap < 1.0:
        raise ValueError(f"overlap is {overlap}, expected a value in (0, 1)")
    return -1.0 / (8.0 * n_basis**2 * np.log(overlap))


@dataclass(frozen=True)
class BasisFunctions:
    """Normalised Gaussian basis functions over the phase z in [0, 1].

    Parameters
    ----------
    n_basis : int
        Number of basis functions per joint (31 in the paper).
    duration : float
        Duration T of the movement in seconds; derivatives are taken w.r.t. time.
    """

    n_basis: int
    duration: float

    def __post_init__(self) -> None:
        if self.n_basis < 2:
            raise ValueError(f"n_basis is {self.n_basis}, expected at least 2")
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration is {self.duration}, expected a positive number of seconds")

    @property
    def centers(self) -> np.ndarray:
        """Centres, shape (n_basis,), evenly spread over [0, 1]."""
        return np.linspace(0.0, 1.0, self.n_basis)

    @property
    def width(self) -> float:
        return basis_width(self.n_basis)

    def __call__(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """Basis values (or their time derivatives) at times ``t``.

        Parameters
        ----------
        t : array, shape (n_steps,)
            Times in seconds (not modified).
        derivative : {0, 1, 2}
            0 for psi, 1 for d psi / dt, 2 for d^2 psi / dt^2 (analytic, quotient rule).

        Returns
        -------
        phi : array, shape (n_steps, n_basis)
        """
        return self.all(t)[derivative]

    def all(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """psi, d psi/dt and d^2 psi/dt^2 at ``t``, each shape (n_steps, n_basis)."""
        t = np.asarray(t, dtype=float)
        if t.ndim != 1:
            raise ValueError(f"t has shape {t.shape}, expected a 1-D array of times")
        z = t / self.duration
        h = self.width
        d = z[:, None] - self.centers[None, :]
        # Unnormalised Gaussians b and their derivatives w.r.t. the phase.
        b = np.exp(-(d**2) / (2.0 * h))
        b1 = -b * d / h
        b2 = b * (d**2 / h**2 - 1.0 / h)
        s = b.sum(axis=1, keepdims=True)
        s1 = b1.sum(axis=1, keepdims=True)
        s2 = b2.sum(axis=1, keepdims=True)
        psi = b / s
        psi1 = b1 / s - b * s1 / s**2
        psi2 = b2 / s - 2.0 * b1 * s1 / s**2 - b * s2 / s**2 + 2.0 * b * s1**2 / s**3
        # Chain rule dz/dt = 1 / T.
        return psi, psi1 / self.duration, psi2 / self.duration**2


def block_basis(phi_row: np.ndarray, n_joints: int) -> np.ndarray:
    """Block-diagonal observation matrix H of Eq. 15 at one time.

    Parameters
    ----------
    phi_row : array, shape (n_basis,)
        Basis values at the via-point time.
    n_joints : int

    Returns
    -------
    H : array, shape (n_joints * n_basis, n_joints)
        ``H.T @ weights`` is the joint position vector at that time.
    """
    phi_row = np.asarray(phi_row, dtype=float)
    n_basis = phi_row.shape[0]
    H = np.zeros((n_joints * n_basis, n_joints))
    for j in range(n_joints):
        H[j * n_basis : (j + 1) * n_basis, j] = phi_row
    return H


def fit_weights(
    t: np.ndarray, q: np.ndarray, basis: BasisFunctions, ridge: float = 1e-6
) -> np.ndarray:
    """Ridge regression of one demonstration's weights.

    Parameters
    ----------
    t : array, shape (n_steps,)
        Sample times in seconds, within [0, basis.duration].
    q : array, shape (n_steps, n_joints)
        Joint positions in radians.
    basis : BasisFunctions
    ridge : float
        Ridge factor lambda in (Phi^T Phi + lambda I)^-1 Phi^T q.

    Returns
    -------
    weights : array, shape (n_joints * n_basis,)
        Joint-major stacked weights.
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise ValueError(f"q has shape {q.shape}, expected ({t.shape[0]}, n_joints) to match t")
    if ridge < 0:
        raise ValueError(f"ridge is {ridge}, expected >= 0")
    phi = basis(t)
    A = phi.T @ phi + ridge * np.eye(basis.n_basis)
    W = np.linalg.solve(A, phi.T @ q)  # (n_basis, n_joints)
    return W.T.reshape(-1).copy()


@dataclass(frozen=True, eq=False)
class ViaPoint:
    """A joint-space via-point: pass ``q`` at ``time`` with tolerance ``std`` (rad).

    ``q`` is stored read-only. Compared by value (time, q, std) and hashable.
    """

    time: float
    q: np.ndarray
    std: float = 0.0

    def __post_init__(self) -> None:
        q = np.array(self.q, dtype=float)
        q.setflags(write=False)
        object.__setattr__(self, "q", q)
        if self.q.ndim != 1:
            raise ValueError(f"via-point q has shape {self.q.shape}, expected (n_joints,)")
        if self.std < 0:
            raise ValueError(f"via-point std is {self.std}, expected >= 0")

    def _key(self) -> tuple:
        return (float(self.time), tuple(self.q.tolist()), float(self.std))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ViaPoint) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


@dataclass(frozen=True)
class ProMP:
    """A Gaussian distribution over the stacked weights of all joints.

    Attributes
    ----------
    basis : BasisFunctions
    n_joints : int
    mean : array, shape (n_joints * n_basis,)
    cov : array, shape (n_joints * n_basis, n_joints * n_basis)
    """

    basis: BasisFunctions
    n_joints: int
    mean: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        n = self.n_joints * self.basis.n_basis
        mean = np.array(self.mean, dtype=float)
        cov = np.array(self.cov, dtype=float)
        if mean.shape != (n,):
            raise ValueError(f"mean has shape {mean.shape}, expected ({n},)")
        if cov.shape != (n, n):
            raise ValueError(f"cov has shape {cov.shape}, expected ({n}, {n})")
        mean.setflags(write=False)
        cov.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)

    @property
    def n_weights(self) -> int:
        return self.n_joints * self.basis.n_basis

    # ------------------------------------------------------------------ learning
    @classmethod
    def from_demos(
        cls,
        demos: Sequence[tuple[np.ndarray, np.ndarray]],
        n_basis: int,
        duration: float,
        ridge: float = 1e-6,
        prior_std: float = 0.01,
    ) -> ProMP:
        """Learn (mu, Sigma) from M demonstrations (imitation, Sect. 2).

        Parameters
        ----------
        demos : sequence of (t, q)
            Each ``t`` shape (n_steps,) in seconds from 0, ``q`` shape (n_steps, n_joints).
            Times are scaled onto [0, duration] by the demo's own last time stamp, so
            demos of slightly different lengths share one phase.
        n_basis, duration : see BasisFunctions.
        ridge : float
            Ridge factor of the per-demo fit.
        prior_std : float
            s in Sigma = Cov(demo weights) + s^2 I (docs/algorithms.md, "ProMP"): without it the demo
            covariance has rank <= M - 1 and via-points outside the demos' span cannot
            be reached by conditioning.
        """
        if len(demos) < 1:
            raise ValueError("no demonstrations given, expected at least 1")
        if prior_std < 0:
            raise ValueError(f"prior_std is {prior_std}, expected >= 0")
        basis = BasisFunctions(n_basis, duration)
        rows: list[np.ndarray] = []
        n_joints: int | None = None
        for i, (t, q) in enumerate(demos):
            t = np.asarray(t, dtype=float)
            q = np.asarray(q, dtype=float)
            if q.ndim != 2:
                raise ValueError(f"demo {i}: q has shape {q.shape}, expected (n_steps, n_joints)")
            if n_joints is None:
                n_joints = q.shape[1]
            elif q.shape[1] != n_joints:
                raise ValueError(f"demo {i} has {q.shape[1]} joints, expected {n_joints}")
            span = t[-1] - t[0]
            if span <= 0:
                raise ValueError(f"demo {i} has a time span of {span} s, expected > 0")
            t_phase = (t - t[0]) * (duration / span)
            rows.append(fit_weights(t_phase, q, basis, ridge))
        assert n_joints is not None  # set by the first of the (at least one) demos
        W = np.array(rows)
        mean = W.mean(axis=0)
        n = W.shape[1]
        cov = np.cov(W, rowvar=False) if len(W) > 1 else np.zeros((n, n))
        cov = cov + prior_std**2 * np.eye(n)
        return cls(basis, int(n_joints), mean, cov)

    # --------------------------------------------------------------- trajectories
    def trajectory(self, t: np.ndarray, weights: np.ndarray | None = None):
        """Positions, velocities and accelerations of one weight vector.

        Parameters
        ----------
        t : array, shape (n_steps,)
        weights : array, shape (n_weights,), optional
            Defaults to the mean.

        Returns
        -------
        q, qd, qdd : arrays, each shape (n_steps, n_joints)
        """
        w = self.mean if weights is None else np.asarray(weights, dtype=float)
        return trajectory(self.basis, w, t, self.n_joints)

    def distribution(self, t: np.ndarray, derivative: int = 0):
        """Mean and standard deviation of the trajectory distribution (Eq. 4).

        Returns
        -------
        mean, std : arrays, each shape (n_steps, n_joints)
        """
        phi = self.basis(t, derivative)  # (n_steps, n_basis)
        nb = self.basis.n_basis
        W = self.mean.reshape(self.n_joints, nb)
        mean = phi @ W.T
        var = np.empty_like(mean)
        for j in range(self.n_joints):
            block = self.cov[j * nb : (j + 1) * nb, j * nb : (j + 1) * nb]
            var[:, j] = np.einsum("sb,bc,sc->s", phi, block, phi)
        return mean, np.sqrt(np.maximum(var, 0.0))

    def sample(self, rng: np.random.Generator, n_samples: int) -> np.ndarray:
        """Weight samples, shape (n_samples, n_weights)."""
        return rng.multivariate_normal(self.mean, self.cov, size=n_samples, method="cholesky")

    # ------------------------------------------------------------------ Eq. 15
    def observation_matrix(self, times: Sequence[float]) -> np.ndarray:
        """Stacked H of Eq. 15 for several times, shape (n_weights, n_joints * len(times))."""
        phi = self.basis(np.asarray(times, dtype=float))
        return np.hstack([block_basis(row, self.n_joints) for row in phi])

    def condition(self, via_points: Sequence[ViaPoint]) -> ProMP:
        """Condition on joint-space via-points (Kalman update, Eq. 15).

        All via-points are stacked into one update (equal in exact arithmetic to
        conditioning one after the other).

        Returns
        -------
        ProMP
            A new ProMP; ``self`` is unchanged.
        """
        mean, cov = condition_gaussian(self.mean, self.cov, self, via_points)
        return ProMP(self.basis, self.n_joints, mean, cov)


def trajectory(
    basis: BasisFunctions, weights: np.ndarray, t: np.ndarray, n_joints: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q, qd, qdd of stacked ``weights`` at times ``t``, each shape (n_steps, n_joints)."""
    weights = np.asarray(weights, dtype=float)
    expected = n_joints * basis.n_basis
    if weights.shape != (expected,):
        raise ValueError(f"weights have shape {weights.shape}, expected ({expected},)")
    W = weights.reshape(n_joints, basis.n_basis).T  # (n_basis, n_joints)
    psi, psi1, psi2 = basis.all(t)
    return psi @ W, psi1 @ W, psi2 @ W


def condition_gaussian(
    mean: np.ndarray, cov: np.ndarray, promp: ProMP, via_points: Sequence[ViaPoint]
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 15 on an arbitrary (mean, cov) with the ProMP's basis.

    K = Sigma H (Sigma_y* + H^T Sigma H)^-1, mu+ = mu + K (y* - H^T mu),
    Sigma+ = Sigma - K H^T Sigma. Bayesian-PI2 calls this with the current policy as
    the mean and the ProMP's covariance (docs/algorithms.md, "Bayesian-PI2").

    Returns
    -------
    mean, cov : arrays, shapes (n_weights,), (n_weights, n_weights); new arrays.
    """
    if len(via_points) == 0:
        return np.array(mean, dtype=float), np.array(cov, dtype=float)
    for v in via_points:
        if v.q.shape != (promp.n_joints,):
            raise ValueError(
                f"via-point at t={v.time} has {v.q.shape[0]} joints, expected {promp.n_joints}"
            )
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    H = promp.observation_matrix([v.time for v in via_points])
    y = np.concatenate([v.q for v in via_points])
    sigma_y = np.diag(np.concatenate([np.full(promp.n_joints, v.std**2) for v in via_points]))
    cov_H = cov @ H  # (n, d)
    S = sigma_y + H.T @ cov_H  # (d, d), symmetric positive definite
    cond = np.linalg.cond(S)
    if not np.isfinite(cond) or cond > 1e12:
        raise UsageError(
            f"conditioning is singular (condition number {cond:.1e}): the via-points lie outside "
            "the span of the covariance; give the ProMP an isotropic prior (promp.prior_std > 0) "
            "or the via-points a tolerance (std > 0)"
        )
    K = np.linalg.solve(S, cov_H.T).T  # Sigma H S^-1, S symmetric
    new_mean = mean + K @ (y - H.T @ mean)
    new_cov = cov - K @ cov_H.T
    new_cov = 0.5 * (new_cov + new_cov.T)
    return new_mean, new_cov
