"""PI2 policy improvement on ProMP weights (paper Sect. 3, Eqs. 5-14; Theodorou et al. 2010).

Pure numpy functions from (weights, perturbations, costs) to a weight update.
Exploration is in parameter space: roll-out k uses ``weights + eps[k]`` (Eq. 14), the
perturbation held constant over the whole roll-out.

Shapes used throughout
----------------------
K        number of roll-outs of one update
n_steps  number of control steps of a roll-out
n_joints, n_basis : the ProMP's; weights are stacked joint-major (see promp.py)
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cost_to_go",
    "control_costs",
    "rollout_probabilities",
    "projected_updates",
    "time_average",
    "pi2_update",
]


def cost_to_go(per_step: np.ndarray) -> np.ndarray:
    """S(tau_i, k) of Eq. 8: sum of the immediate costs from step i to the end.

    Parameters
    ----------
    per_step : array, shape (K, n_steps)
        Immediate costs, the terminal cost included at the last step.

    Returns
    -------
    S : array, shape (K, n_steps)
    """
    per_step = np.asarray(per_step, dtype=float)
    return np.cumsum(per_step[:, ::-1], axis=1)[:, ::-1]


def control_costs(
    weights: np.ndarray, eps: np.ndarray, phi: np.ndarray, control_weight: float
) -> np.ndarray:
    """Immediate control cost 0.5 (w + M_t eps)^T R (w + M_t eps) of Eq. 8, R = r I.

    Parameters
    ----------
    weights : array, shape (n_joints * n_basis,)
    eps : array, shape (K, n_joints * n_basis)
    phi : array, shape (n_steps, n_basis)
    control_weight : float
        r. With r = 0 (the default of our tasks) the term vanishes.

    Returns
    -------
    costs : array, shape (K, n_steps)
    """
    K = eps.shape[0]
    n_steps, n_basis = phi.shape
    if control_weight == 0.0:
        return np.zeros((K, n_steps))
    W = weights.reshape(-1, n_basis)  # (n_joints, n_basis)
    E = eps.reshape(K, -1, n_basis)  # (K, n_joints, n_basis)
    gg = np.einsum("sb,sb->s", phi, phi)  # (n_steps,)
    ge = np.einsum("sb,kjb->ksj", phi, E)  # g . eps  (K, n_steps, n_joints)
    gw = phi @ W.T  # g . w  (n_steps, n_joints)
    ww = np.sum(W * W)
    # |w + M eps|^2 = |w|^2 + 2 (g.w)(g.eps)/(g.g) + (g.eps)^2/(g.g), per joint block.
    sq = ww + ((2.0 * gw[None] * ge + ge**2) / gg[None, :, None]).sum(axis=2)
    return 0.5 * control_weight * sq


def rollout_probabilities(S: np.ndarray, h: float = 10.0) -> np.ndarray:
    """P(tau_i, k) of Eq. 6 with the standard PI2 normalisation.

    P ~ exp(-h (S - min_k S) / (max_k S - min_k S)) per time step, normalised over the
    K roll-outs. Where all roll-outs have the same cost-to-go (max = min) the
    probabilities are uniform.

    Parameters
    ----------
    S : array, shape (K, n_steps)
    h : float
        Sharpness (the 1 / lambda of Eq. 6 after normalisation).

    Returns
    -------
    P : array, shape (K, n_steps); each column sums to 1.
    """
    S = np.asarray(S, dtype=float)
    lo = S.min(axis=0, keepdims=True)
    span = S.max(axis=0, keepdims=True) - lo
    flat = span <= 0.0
    expo = np.exp(-h * (S - lo) / np.where(flat, 1.0, span))
    expo = np.where(flat, 1.0, expo)
    return expo / expo.sum(axis=0, keepdims=True)


def projected_updates(phi: np.ndarray, eps: np.ndarray, P: np.ndarray) -> np.ndarray:
    """delta w(t_i) = sum_k P(tau_i,k) M_{t_i} eps_k (Eqs. 9 and 12), R = I.

    M_t = g_t g_t^T / (g_t^T g_t) projects each joint's perturbation onto the basis
    vector g_t active at t.

    Parameters
    ----------
    phi : array, shape (n_steps, n_basis)
    eps : array, shape (K, n_joints * n_basis)
    P : array, shape (K, n_steps)

    Returns
    -------
    dw : array, shape (n_steps, n_joints, n_basis)
    """
    K = eps.shape[0]
    n_steps, n_basis = phi.shape
    E = eps.reshape(K, -1, n_basis)  # (K, n_joints, n_basis)
    gg = np.einsum("sb,sb->s", phi, phi)  # (n_steps,)
    ge = np.einsum("sb,kjb->ksj", phi, E)  # (K, n_steps, n_joints)
    coeff = np.einsum("ks,ksj->sj", P, ge) / gg[:, None]  # (n_steps, n_joints)
    return coeff[:, :, None] * phi[:, None, :]


def time_average(dw: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Eq. 13: per basis b, average dw over time with weights (N - i) psi_b(t_i).

    Parameters
    ----------
    dw : array, shape (n_steps, n_joints, n_basis)
    phi : array, shape (n_steps, n_basis)

    Returns
    -------
    delta : array, shape (n_joints * n_basis,)
        Joint-major stacked update of the weights.
    """
    n_steps = phi.shape[0]
    time_weight = (n_steps - np.arange(n_steps))[:, None] * phi  # (n_steps, n_basis)
    num = np.einsum("sb,sjb->jb", time_weight, dw)
    den = time_weight.sum(axis=0)  # (n_basis,)
    return (num / den[None, :]).reshape(-1)


def pi2_update(
    weights: np.ndarray,
    eps: np.ndarray,
    per_step_costs: np.ndarray,
    phi: np.ndarray,
    h: float = 10.0,
    control_weight: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One PI2 update (Algorithm 1, lines 4-6).

    Parameters
    ----------
    weights : array, shape (n_weights,)
        Policy the roll-outs were sampled around.
    eps : array, shape (K, n_weights)
        Perturbations actually applied: roll-out k ran ``weights + eps[k]``.
    per_step_costs : array, shape (K, n_steps)
        Immediate costs of each roll-out as returned by the roll-out function.
    phi : array, shape (n_steps, n_basis)
        Basis values at the control steps.
    h : float
        Sharpness of Eq. 6.
    control_weight : float
        r of R = r I in Eq. 8.

    Returns
    -------
    new_weights : array, shape (n_weights,)
    P : array, shape (K, n_steps)
        The roll-out probabilities, for diagnostics.
    """
    weights = np.asarray(weights, dtype=float)
    eps = np.asarray(eps, dtype=float)
    per_step_costs = np.asarray(per_step_costs, dtype=float)
    if eps.ndim != 2 or eps.shape[1] != weights.shape[0]:
        raise ValueError(f"eps has shape {eps.shape}, expected (K, {weights.shape[0]})")
    if per_step_costs.shape != (eps.shape[0], phi.shape[0]):
        raise ValueError(
            f"costs have shape {per_step_costs.shape}, expected ({eps.shape[0]}, {phi.shape[0]})"
        )
    if not np.all(np.isfinite(per_step_costs)):
        raise ValueError("costs contain NaN or inf, expected finite values")
    immediate = per_step_costs + control_costs(weights, eps, phi, control_weight)
    P = rollout_probabilities(cost_to_go(immediate), h)
    delta = time_average(projected_updates(phi, eps, P), phi)
    return weights + delta, P
