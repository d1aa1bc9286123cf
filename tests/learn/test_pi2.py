"""Unit tests of skillbus.learn.pi2 (Eqs. 6, 8, 9, 12, 13 and Algorithm 1)."""

from __future__ import annotations

import numpy as np
import pytest

from skillbus.learn.pi2 import (
    control_costs,
    cost_to_go,
    pi2_update,
    projected_updates,
    rollout_probabilities,
    time_average,
)
from skillbus.primitives.promp import BasisFunctions


def small_phi(n_steps: int = 101, n_basis: int = 10, duration: float = 1.0) -> np.ndarray:
    return BasisFunctions(n_basis, duration)(np.linspace(0.0, duration, n_steps))


# ----------------------------------------------------------------------- cost-to-go
def test_cost_to_go_hand_example():
    per_step = np.array([[1.0, 2.0, 3.0, 4.0], [0.5, 0.0, 0.0, 10.0]])
    expected = np.array([[10.0, 9.0, 7.0, 4.0], [10.5, 10.0, 10.0, 10.0]])
    np.testing.assert_array_equal(cost_to_go(per_step), expected)


def test_cost_to_go_is_reversed_cumulative_sum():
    per_step = np.random.default_rng(0).uniform(0, 5, size=(7, 50))
    expected = np.array([[row[i:].sum() for i in range(row.size)] for row in per_step])
    np.testing.assert_allclose(cost_to_go(per_step), expected, rtol=1e-12, atol=0)


# --------------------------------------------------------------- roll-out probability
def test_rollout_probabilities_columns_sum_to_one():
    S = np.random.default_rng(1).uniform(0, 100, size=(10, 30))
    P = rollout_probabilities(S)
    assert P.shape == S.shape
    np.testing.assert_allclose(P.sum(axis=0), 1.0, rtol=0, atol=1e-12)
    assert np.all(P > 0)


def test_rollout_probabilities_lowest_cost_gets_highest_probability():
    S = np.random.default_rng(2).uniform(0, 100, size=(10, 30))
    P = rollout_probabilities(S)
    np.testing.assert_array_equal(np.argmax(P, axis=0), np.argmin(S, axis=0))
    np.testing.assert_array_equal(np.argmin(P, axis=0), np.argmax(S, axis=0))
    # Monotone: a lower cost never gets a lower probability.
    for i in range(S.shape[1]):
        order = np.argsort(S[:, i])
        assert np.all(np.diff(P[order, i]) <= 0)


def test_rollout_probabilities_normalised_formula():
    S = np.array([[0.0], [1.0], [2.0]])
    h = 10.0
    e = np.exp(-h * np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(rollout_probabilities(S, h)[:, 0], e / e.sum(), rtol=1e-14, atol=0)
    # Invariant to shifting and scaling the costs.
    np.testing.assert_allclose(rollout_probabilities(3.0 * S + 7.0, h), rollout_probabilities(S, h), rtol=1e-14)


def test_rollout_probabilities_uniform_for_equal_costs_without_nan():
    S = np.full((5, 4), 3.25)
    with np.errstate(all="raise"):
        P = rollout_probabilities(S)
    np.testing.assert_array_equal(P, np.full((5, 4), 0.2))


def test_rollout_probabilities_uniform_only_where_costs_are_equal():
    rng = np.random.default_rng(3)
    S = rng.uniform(0, 1, size=(4, 6))
    S[:, [1, 4]] = 2.0  # all roll-outs equal at steps 1 and 4 (max == min)
    with np.errstate(all="raise"):
        P = rollout_probabilities(S)
    assert not np.any(np.isnan(P))
    np.testing.assert_array_equal(P[:, [1, 4]], np.full((4, 2), 0.25))
    np.testing.assert_allclose(P.sum(axis=0), 1.0, rtol=0, atol=1e-12)
    others = [0, 2, 3, 5]
    assert np.all(P[:, others].max(axis=0) > 0.25)
    np.testing.assert_array_equal(np.argmax(P[:, others], axis=0), np.argmin(S[:, others], axis=0))


# ------------------------------------------------------------------- time average
def test_time_average_hand_example():
    # n_steps N = 3, one joint, two bases; weights (N - i) psi_b(t_i) = 3, 2, 1 times psi.
    phi = np.array([[0.8, 0.2], [0.5, 0.5], [0.1, 0.9]])
    dw = np.array([[[1.0, 2.0]], [[3.0, 4.0]], [[5.0, 6.0]]])  # (n_steps, n_joints, n_basis)
    # basis 0: (3*0.8*1 + 2*0.5*3 + 1*0.1*5) / (3*0.8 + 2*0.5 + 1*0.1) = 5.9 / 3.5
    # basis 1: (3*0.2*2 + 2*0.5*4 + 1*0.9*6) / (3*0.2 + 2*0.5 + 1*0.9) = 10.6 / 2.5
    expected = np.array([5.9 / 3.5, 10.6 / 2.5])
    np.testing.assert_allclose(time_average(dw, phi), expected, rtol=1e-14, atol=0)


def test_time_average_of_constant_update_is_that_constant():
    phi = small_phi(50, 8)
    const = np.random.default_rng(4).normal(size=(3, 8))
    dw = np.broadcast_to(const, (50, 3, 8))
    np.testing.assert_allclose(time_average(dw, phi), const.reshape(-1), rtol=1e-13, atol=1e-15)


def test_time_average_weights_early_steps_more():
    # dw = 1 at the first half of the steps, 0 after: with (N - i) weights the average
    # of a basis active across the middle leans to the early half (> the plain psi average).
    phi = small_phi(101, 5)
    dw = np.zeros((101, 1, 5))
    dw[:51] = 1.0
    out = time_average(dw, phi)
    plain = (phi[:51].sum(axis=0)) / phi.sum(axis=0)
    mid = 2  # centre at t = 0.5
    assert out[mid] > plain[mid] + 0.05


# --------------------------------------------------------------- projected updates
def test_projected_updates_single_rollout_equals_explicit_projection():
    rng = np.random.default_rng(5)
    n_steps, n_joints, n_basis = 12, 3, 6
    phi = small_phi(n_steps, n_basis)
    eps = rng.normal(size=(1, n_joints * n_basis))
    P = np.ones((1, n_steps))
    dw = projected_updates(phi, eps, P)
    assert dw.shape == (n_steps, n_joints, n_basis)
    E = eps.reshape(n_joints, n_basis)
    for i in range(n_steps):
        g = phi[i][:, None]
        M = (g @ g.T) / (g.T @ g)
        for j in range(n_joints):
            np.testing.assert_allclose(dw[i, j], M @ E[j], rtol=1e-12, atol=1e-15)


def test_projected_updates_are_probability_weighted_sums():
    rng = np.random.default_rng(6)
    n_steps, n_joints, n_basis, K = 9, 2, 5, 4
    phi = small_phi(n_steps, n_basis)
    eps = rng.normal(size=(K, n_joints * n_basis))
    P = rollout_probabilities(rng.uniform(size=(K, n_steps)))
    dw = projected_updates(phi, eps, P)
    singles = [projected_updates(phi, eps[k : k + 1], np.ones((1, n_steps))) for k in range(K)]
    expected = sum(P[k][:, None, None] * singles[k] for k in range(K))
    np.testing.assert_allclose(dw, expected, rtol=1e-12, atol=1e-15)


# ------------------------------------------------------------------ control costs
def test_control_costs_zero_weight_is_zero():
    rng = np.random.default_rng(7)
    phi = small_phi(20, 5)
    out = control_costs(rng.normal(size=10), rng.normal(size=(3, 10)), phi, 0.0)
    np.testing.assert_array_equal(out, np.zeros((3, 20)))


def test_control_costs_positive_weight_equals_explicit_loop():
    rng = np.random.default_rng(8)
    n_steps, n_joints, n_basis, K, r = 15, 3, 6, 4, 0.37
    phi = small_phi(n_steps, n_basis)
    w = rng.normal(size=n_joints * n_basis)
    eps = rng.normal(size=(K, n_joints * n_basis))
    out = control_costs(w, eps, phi, r)
    expected = np.empty((K, n_steps))
    for k in range(K):
        for i in range(n_steps):
            g = phi[i][:, None]
            M = (g @ g.T) / (g.T @ g)
            total = 0.0
            for j in range(n_joints):
                sl = slice(j * n_basis, (j + 1) * n_basis)
                v = w[sl] + M @ eps[k, sl]
                total += v @ v
            expected[k, i] = 0.5 * r * total
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=0)


# --------------------------------------------------------------------- pi2_update
def quadratic_cost(W: np.ndarray, w_star: np.ndarray, phi: np.ndarray, n_joints: int) -> np.ndarray:
    """Per-step cost sum_j (phi[i] @ (W_k - W*)_j)^2, shape (K, n_steps)."""
    n_basis = phi.shape[1]
    D = (W - w_star).reshape(W.shape[0], n_joints, n_basis)
    return (np.einsum("sb,kjb->ksj", phi, D) ** 2).sum(axis=2)


def run_quadratic(seed: int, n_updates: int = 30, K: int = 10, sigma0: float = 0.5, decay: float = 0.95):
    rng = np.random.default_rng(seed)
    n_joints, n_basis = 2, 10
    phi = small_phi(101, n_basis)
    w_star = rng.normal(size=n_joints * n_basis)
    w = np.zeros(n_joints * n_basis)
    c0 = quadratic_cost(w[None], w_star, phi, n_joints).sum()
    sigma = sigma0
    for _ in range(n_updates):
        eps = sigma * rng.standard_normal((K, w.size))
        w, P = pi2_update(w, eps, quadratic_cost(w[None] + eps, w_star, phi, n_joints), phi)
        sigma *= decay
    return c0, quadratic_cost(w[None], w_star, phi, n_joints).sum()


def test_pi2_update_lowers_cost_on_quadratic_toy():
    c0, c1 = run_quadratic(seed=0)
    # Measured for seed 0: the noise-free cost drops 42x in 30 updates (K = 10,
    # sigma 0.5 decaying by 0.95); a factor 10 leaves margin.
    assert c1 < c0 / 10.0


@pytest.mark.parametrize("seed", range(1, 6))
def test_pi2_update_lowers_cost_on_quadratic_toy_for_several_seeds(seed):
    c0, c1 = run_quadratic(seed=seed)
    # Measured for seeds 1..5: drops of 18x, 18x, 21x, 15x, 80x (over seeds 0..19 the
    # smallest is 10.4x, the median 32x).
    assert c1 < c0 / 5.0


def test_pi2_update_with_zero_exploration_keeps_weights():
    rng = np.random.default_rng(9)
    phi = small_phi(30, 6)
    w = rng.normal(size=12)
    new, P = pi2_update(w, np.zeros((5, 12)), rng.uniform(size=(5, 30)), phi)
    np.testing.assert_array_equal(new, w)
    np.testing.assert_allclose(P.sum(axis=0), 1.0, rtol=0, atol=1e-12)


def test_pi2_update_equals_composition_of_the_steps():
    rng = np.random.default_rng(10)
    n_steps, n_joints, n_basis, K, r = 40, 3, 7, 6, 0.01
    phi = small_phi(n_steps, n_basis)
    w = rng.normal(size=n_joints * n_basis)
    eps = 0.1 * rng.normal(size=(K, n_joints * n_basis))
    costs = rng.uniform(size=(K, n_steps))
    new, P = pi2_update(w, eps, costs, phi, h=7.0, control_weight=r)
    P_exp = rollout_probabilities(cost_to_go(costs + control_costs(w, eps, phi, r)), 7.0)
    np.testing.assert_allclose(P, P_exp, rtol=1e-13, atol=0)
    np.testing.assert_allclose(new, w + time_average(projected_updates(phi, eps, P_exp), phi), rtol=1e-13, atol=1e-15)


def test_pi2_update_follows_the_best_rollout_alone_when_it_dominates():
    # One roll-out is much cheaper at every step: with h = 50 its probability is
    # 1 - 3 exp(-50) everywhere, so the update is the one of that roll-out alone (K = 1).
    rng = np.random.default_rng(12)
    phi = small_phi(60, 6)
    eps = 0.2 * rng.normal(size=(4, 12))
    costs = np.ones((4, 60))
    costs[2] = 0.0
    new, P = pi2_update(np.zeros(12), eps, costs, phi, h=50.0)
    alone, _ = pi2_update(np.zeros(12), eps[2:3], costs[2:3], phi, h=50.0)
    np.testing.assert_allclose(P[2], 1.0, rtol=0, atol=1e-20)
    np.testing.assert_allclose(new, alone, rtol=0, atol=1e-15)
    assert np.abs(alone).max() > 0.05


def test_pi2_update_does_not_mutate_inputs():
    rng = np.random.default_rng(11)
    phi = small_phi(20, 5)
    w, eps, c = rng.normal(size=10), rng.normal(size=(3, 10)), rng.uniform(size=(3, 20))
    copies = [a.copy() for a in (w, eps, c, phi)]
    pi2_update(w, eps, c, phi, control_weight=0.5)
    for a, b in zip((w, eps, c, phi), copies, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_pi2_update_rejects_non_finite_costs(bad):
    phi = small_phi(20, 5)
    costs = np.ones((3, 20))
    costs[1, 7] = bad
    with pytest.raises(ValueError, match="NaN"):
        pi2_update(np.zeros(10), np.zeros((3, 10)), costs, phi)


def test_pi2_update_rejects_wrong_cost_shape():
    phi = small_phi(20, 5)
    with pytest.raises(ValueError, match=r"costs have shape \(3, 19\), expected \(3, 20\)"):
        pi2_update(np.zeros(10), np.zeros((3, 10)), np.ones((3, 19)), phi)
    with pytest.raises(ValueError, match=r"costs have shape \(4, 20\), expected \(3, 20\)"):
        pi2_update(np.zeros(10), np.zeros((3, 10)), np.ones((4, 20)), phi)


def test_pi2_update_rejects_wrong_eps_shape():
    phi = small_phi(20, 5)
    with pytest.raises(ValueError, match=r"eps has shape \(3, 9\), expected \(K, 10\)"):
        pi2_update(np.zeros(10), np.zeros((3, 9)), np.ones((3, 20)), phi)
    with pytest.raises(ValueError, match=r"eps has shape \(10,\)"):
        pi2_update(np.zeros(10), np.zeros(10), np.ones((3, 20)), phi)
