"""Unit tests of skillbus.primitives.promp: basis functions, ridge fit, distribution, conditioning."""

from __future__ import annotations

import numpy as np
import pytest

from skillbus.primitives.promp import (
    BasisFunctions,
    ProMP,
    ViaPoint,
    block_basis,
    condition_gaussian,
    fit_weights,
)

DURATION = 3.0
RATE = 125.0
N_BASIS = 31
N_JOINTS = 6
START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])
VIA_5_2 = (
    (1.0, np.array([0.8, 1.9, 1.2, -1.0, -0.18, -0.22])),
    (2.0, np.array([0.55, -1.5, 1.34, -0.62, -0.7, 0.16])),
)


def time_grid() -> np.ndarray:
    """3 s at 125 Hz, both ends included: 376 samples."""
    return np.arange(int(round(DURATION * RATE)) + 1) / RATE


def min_jerk_demos(n_demos: int, seed: int, variation: float = 0.05):
    """Min-jerk START -> GOAL plus smooth random detours that vanish at both ends."""
    rng = np.random.default_rng(seed)
    t = time_grid()
    s = t / DURATION
    profile = 10 * s**3 - 15 * s**4 + 6 * s**5
    k = np.arange(1, 4)
    demos = []
    for _ in range(n_demos):
        a = rng.normal(0.0, variation / k, size=(N_JOINTS, 3))
        detour = np.sin(np.pi * s)[:, None] * np.einsum("jk,sk->sj", a, np.sin(np.pi * k * s[:, None]))
        demos.append((t.copy(), START + (GOAL - START) * profile[:, None] + detour))
    return demos


@pytest.fixture(scope="module")
def promp() -> ProMP:
    return ProMP.from_demos(min_jerk_demos(10, seed=0), N_BASIS, DURATION, prior_std=0.01)


# ------------------------------------------------------------------ basis functions
def test_basis_shape_and_partition_of_unity():
    basis = BasisFunctions(N_BASIS, DURATION)
    t = np.linspace(0.0, DURATION, 3001)
    psi, psi1, psi2 = basis.all(t)
    assert psi.shape == psi1.shape == psi2.shape == (3001, N_BASIS)
    np.testing.assert_allclose(psi.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    # Derivatives of a constant sum are zero (relative to their magnitude, ~8 and ~200).
    assert np.abs(psi1.sum(axis=1)).max() < 1e-12
    assert np.abs(psi2.sum(axis=1)).max() < 1e-10
    assert np.all(psi >= 0)


def test_basis_centres_evenly_spread_over_phase():
    basis = BasisFunctions(N_BASIS, DURATION)
    np.testing.assert_array_equal(basis.centers, np.linspace(0.0, 1.0, N_BASIS))
    # Each basis peaks at the time of its centre.
    t = basis.centers * DURATION
    np.testing.assert_array_equal(np.argmax(basis(t), axis=1), np.arange(N_BASIS))


@pytest.mark.parametrize("t_probe", [0.0, 1e-3, 0.05, 0.7, 1.5, 1.77, 2.95, 2.999, 3.0])
def test_basis_first_derivative_matches_central_difference(t_probe):
    basis = BasisFunctions(N_BASIS, DURATION)
    t = np.array([t_probe])
    dt = 1e-5
    fd = (basis(t + dt) - basis(t - dt)) / (2 * dt)
    analytic = basis(t, derivative=1)
    scale = np.abs(analytic).max()
    # Measured relative error of the central difference: <= 1.1e-8.
    np.testing.assert_allclose(analytic, fd, rtol=0, atol=1e-6 * scale)


@pytest.mark.parametrize("t_probe", [0.0, 1e-3, 0.05, 0.7, 1.5, 1.77, 2.95, 2.999, 3.0])
def test_basis_second_derivative_matches_central_difference(t_probe):
    basis = BasisFunctions(N_BASIS, DURATION)
    t = np.array([t_probe])
    analytic = basis(t, derivative=2)
    scale = np.abs(analytic).max()
    # Central difference of the analytic first derivative (measured <= 1.2e-8 relative).
    dt = 1e-5
    fd_of_d1 = (basis(t + dt, 1) - basis(t - dt, 1)) / (2 * dt)
    np.testing.assert_allclose(analytic, fd_of_d1, rtol=0, atol=1e-6 * scale)
    # Second difference of psi itself (measured <= 6e-7 relative with dt = 1e-4).
    dt = 1e-4
    fd2 = (basis(t + dt) - 2 * basis(t) + basis(t - dt)) / dt**2
    np.testing.assert_allclose(analytic, fd2, rtol=0, atol=1e-5 * scale)


def test_basis_call_equals_all():
    basis = BasisFunctions(N_BASIS, DURATION)
    t = np.random.default_rng(3).uniform(0, DURATION, 50)
    for d, arr in enumerate(basis.all(t)):
        np.testing.assert_array_equal(basis(t, derivative=d), arr)


def test_basis_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n_basis"):
        BasisFunctions(1, DURATION)
    with pytest.raises(ValueError, match="duration"):
        BasisFunctions(N_BASIS, 0.0)
    with pytest.raises(ValueError, match="1-D"):
        BasisFunctions(N_BASIS, DURATION)(np.zeros((2, 2)))


def test_block_basis_maps_weights_to_joint_positions():
    rng = np.random.default_rng(4)
    phi_row = rng.uniform(size=N_BASIS)
    w = rng.normal(size=N_JOINTS * N_BASIS)
    H = block_basis(phi_row, N_JOINTS)
    assert H.shape == (N_JOINTS * N_BASIS, N_JOINTS)
    np.testing.assert_allclose(H.T @ w, w.reshape(N_JOINTS, N_BASIS) @ phi_row, rtol=1e-14, atol=0)


# ------------------------------------------------------------------------ ridge fit
def test_ridge_fit_reproduces_smooth_trajectory_with_zero_end_velocity():
    # Low-frequency cosines cos(k pi t / T), k = 1..3: zero velocity at both ends, like a
    # demonstration that starts and stops at rest.
    t = time_grid()
    k = np.arange(1, 4)
    amp = np.array([0.4, 0.2, 0.1])[None, :] * np.array([1.0, -1.0, 0.5, -0.5, 0.8, -0.8])[:, None]
    offset = np.linspace(-1.0, 1.0, N_JOINTS)

    def q_of(tt):
        return offset + np.cos(np.pi * k * (tt / DURATION)[:, None]) @ amp.T

    q = q_of(t)
    w = fit_weights(t, q, BasisFunctions(N_BASIS, DURATION))
    assert w.shape == (N_JOINTS * N_BASIS,)
    promp = ProMP(BasisFunctions(N_BASIS, DURATION), N_JOINTS, w, np.eye(w.size))
    q_fit, _, _ = promp.trajectory(t)
    # Measured: 7.2e-4 rad (largest at the ends, where the normalised bases bend least).
    assert np.abs(q_fit - q).max() < 1e-3
    t_dense = np.linspace(0.0, DURATION, 2001)
    assert np.abs(promp.trajectory(t_dense)[0] - q_of(t_dense)).max() < 1e-3


def test_ridge_fit_reproduces_sum_of_sines_interior_and_ends():
    # Sines with non-zero velocity at the ends: the normalised Gaussian bases reproduce
    # the interior well, the last/first ~0.1 s less well.
    t = time_grid()
    j = np.arange(N_JOINTS)
    q = (
        0.3 * np.sin(2 * np.pi * 0.2 * (1 + 0.1 * j) * t[:, None] + j)
        + 0.1 * np.sin(2 * np.pi * 0.5 * t[:, None] + 0.5 * j)
        + 0.05 * j
    )
    w = fit_weights(t, q, BasisFunctions(N_BASIS, DURATION), ridge=1e-6)
    q_fit = BasisFunctions(N_BASIS, DURATION)(t) @ w.reshape(N_JOINTS, N_BASIS).T
    err = np.abs(q_fit - q).max(axis=1)
    # Measured: 8.3e-4 rad on [0.16 s, 2.84 s], 3.8e-3 rad overall (at t = 0).
    assert err[20:-20].max() < 1e-3
    assert err.max() < 5e-3


def test_from_demos_single_demo_mean_equals_fit_and_cov_is_prior():
    t = time_grid()
    q = min_jerk_demos(1, seed=5)[0][1]
    basis = BasisFunctions(N_BASIS, DURATION)
    promp = ProMP.from_demos([(t, q)], N_BASIS, DURATION, ridge=1e-6, prior_std=0.02)
    np.testing.assert_allclose(promp.mean, fit_weights(t, q, basis, 1e-6), rtol=0, atol=1e-12)
    np.testing.assert_allclose(promp.cov, 0.02**2 * np.eye(promp.n_weights), rtol=0, atol=1e-18)
    # Min-jerk + detour is reproduced (measured 4e-4 rad).
    assert np.abs(promp.trajectory(t)[0] - q).max() < 1e-3


def test_from_demos_rescales_demo_time_onto_duration():
    # A demo recorded over 2.5 s starting at t = 7 s is mapped onto [0, 3] s.
    t = time_grid()
    q = min_jerk_demos(1, seed=6)[0][1]
    a = ProMP.from_demos([(t, q)], N_BASIS, DURATION)
    b = ProMP.from_demos([(7.0 + t * (2.5 / DURATION), q)], N_BASIS, DURATION)
    np.testing.assert_allclose(a.mean, b.mean, rtol=0, atol=1e-9)


def test_from_demos_cov_is_demo_cov_plus_prior():
    demos = min_jerk_demos(10, seed=1)
    basis = BasisFunctions(N_BASIS, DURATION)
    W = np.array([fit_weights(t, q, basis) for t, q in demos])
    promp = ProMP.from_demos(demos, N_BASIS, DURATION, prior_std=0.01)
    np.testing.assert_allclose(promp.mean, W.mean(axis=0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(promp.cov, np.cov(W, rowvar=False) + 1e-4 * np.eye(W.shape[1]), rtol=0, atol=1e-15)
    # Without the prior the demo covariance has rank <= M - 1 = 9.
    bare = ProMP.from_demos(demos, N_BASIS, DURATION, prior_std=0.0)
    assert np.linalg.matrix_rank(bare.cov) <= 9


def test_from_demos_rejects_bad_input():
    t = time_grid()
    q = min_jerk_demos(1, seed=0)[0][1]
    with pytest.raises(ValueError, match="no demonstrations"):
        ProMP.from_demos([], N_BASIS, DURATION)
    with pytest.raises(ValueError, match="prior_std"):
        ProMP.from_demos([(t, q)], N_BASIS, DURATION, prior_std=-1.0)
    with pytest.raises(ValueError, match="joints"):
        ProMP.from_demos([(t, q), (t, q[:, :5])], N_BASIS, DURATION)
    with pytest.raises(ValueError, match="time span"):
        ProMP.from_demos([(np.zeros_like(t), q)], N_BASIS, DURATION)
    with pytest.raises(ValueError, match="shape"):
        fit_weights(t[:-1], q, BasisFunctions(N_BASIS, DURATION))


# --------------------------------------------------------------------- distribution
def test_sample_mean_and_std_match_distribution(promp):
    n = 5000
    rng = np.random.default_rng(11)
    W = promp.sample(rng, n)
    assert W.shape == (n, promp.n_weights)
    t = np.linspace(0.0, DURATION, 61)
    mean, std = promp.distribution(t)
    q = np.stack([promp.trajectory(t, w)[0] for w in W])  # (n, n_steps, n_joints)
    # Standard error of the mean is std / sqrt(n); of the std about std / sqrt(2 n)
    # (1 %); 5 standard errors leaves margin over 61 x 6 points.
    assert np.all(np.abs(q.mean(axis=0) - mean) <= 5 * std / np.sqrt(n))
    np.testing.assert_allclose(q.std(axis=0), std, rtol=5 / np.sqrt(2 * n), atol=0)


def test_sample_weights_mean_and_cov(promp):
    n = 20000
    W = promp.sample(np.random.default_rng(12), n)
    sd = np.sqrt(np.diag(promp.cov))
    assert np.all(np.abs(W.mean(axis=0) - promp.mean) <= 5 * sd / np.sqrt(n))
    np.testing.assert_allclose(W.std(axis=0), sd, rtol=5 / np.sqrt(2 * n), atol=0)


def test_sample_is_reproducible_with_the_same_seed(promp):
    a = promp.sample(np.random.default_rng(7), 5)
    b = promp.sample(np.random.default_rng(7), 5)
    np.testing.assert_array_equal(a, b)


def test_distribution_derivatives_are_those_of_the_mean_trajectory(promp):
    t = np.linspace(0.0, DURATION, 40)
    q, qd, qdd = promp.trajectory(t)
    np.testing.assert_allclose(promp.distribution(t, 0)[0], q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(promp.distribution(t, 1)[0], qd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(promp.distribution(t, 2)[0], qdd, rtol=0, atol=1e-10)


def test_trajectory_velocity_matches_finite_difference_of_position(promp):
    t = np.linspace(0.05, DURATION - 0.05, 30)
    dt = 1e-5
    q, qd, qdd = promp.trajectory(t)
    qp, qdp, _ = promp.trajectory(t + dt)
    qm, qdm, _ = promp.trajectory(t - dt)
    np.testing.assert_allclose(qd, (qp - qm) / (2 * dt), rtol=0, atol=1e-6 * np.abs(qd).max())
    np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * dt), rtol=0, atol=1e-6 * np.abs(qdd).max())


# --------------------------------------------------------------------- conditioning
@pytest.mark.parametrize("std", [0.0, 1e-9])
@pytest.mark.parametrize("t_via", [1.5, 1.0 / 3.0, 0.1, 2.987])
def test_condition_with_zero_std_passes_via_point_with_zero_variance(promp, std, t_via):
    target = np.array([0.8, -1.14, 1.2, -1.0, -0.18, -0.02])
    cond = promp.condition([ViaPoint(t_via, target, std)])
    H = promp.observation_matrix([t_via])
    # Measured: <= 1.3e-14 rad and variance <= 1.5e-18 rad^2.
    assert np.abs(H.T @ cond.mean - target).max() < 1e-6
    q_at, _, _ = cond.trajectory(np.array([t_via]))
    assert np.abs(q_at[0] - target).max() < 1e-6
    _, std_at = cond.distribution(np.array([t_via]))
    assert (std_at**2).max() < 1e-12
    # The prior's variance there was not small.
    assert (promp.distribution(np.array([t_via]))[1] ** 2).min() > 1e-5


def test_conditioning_with_prior_passes_both_paper_5_2_via_points():
    demos = min_jerk_demos(10, seed=0)
    promp = ProMP.from_demos(demos, N_BASIS, DURATION, prior_std=0.01)
    times = np.array([v[0] for v in VIA_5_2])
    targets = np.array([v[1] for v in VIA_5_2])
    # The demos do not pass the via-points (measured miss 3.5 rad and 0.42 rad).
    for _, q in demos:
        assert np.abs(q[[125, 250]] - targets).max() > 0.3
    exact = promp.condition([ViaPoint(tv, q, 0.0) for tv, q in VIA_5_2])
    assert np.abs(exact.trajectory(times)[0] - targets).max() < 1e-6  # measured 1.7e-14
    tolerant = promp.condition([ViaPoint(tv, q, 1e-4) for tv, q in VIA_5_2])
    assert np.abs(tolerant.trajectory(times)[0] - targets).max() < 1e-3  # measured 4.0e-4


def test_conditioning_without_prior_misses_a_paper_5_2_via_point():
    demos = min_jerk_demos(10, seed=0)
    promp = ProMP.from_demos(demos, N_BASIS, DURATION, prior_std=0.0)
    times = np.array([v[0] for v in VIA_5_2])
    targets = np.array([v[1] for v in VIA_5_2])
    # std 1e-4 as in tasks/paper_5_2.toml (std 0 makes S singular without the prior).
    cond = promp.condition([ViaPoint(tv, q, 1e-4) for tv, q in VIA_5_2])
    miss = np.abs(cond.trajectory(times)[0] - targets).max()
    assert miss > 0.05  # measured 1.9 rad


@pytest.mark.parametrize("std", [0.0, 1e-4, 1e-2])
def test_condition_stacked_equals_sequential(promp, std):
    vps = [ViaPoint(tv, q, std) for tv, q in VIA_5_2]
    stacked = promp.condition(vps)
    sequential = promp.condition([vps[0]]).condition([vps[1]])
    # Measured: 3.4e-14 on the mean, 3e-18 on the covariance.
    np.testing.assert_allclose(stacked.mean, sequential.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(stacked.cov, sequential.cov, rtol=0, atol=1e-8)
    reverse = promp.condition([vps[1]]).condition([vps[0]])
    np.testing.assert_allclose(stacked.mean, reverse.mean, rtol=0, atol=1e-8)


def test_condition_matches_explicit_kalman_formula(promp):
    t_via, target = VIA_5_2[1]
    std = 1e-2
    H = promp.observation_matrix([t_via])
    S = std**2 * np.eye(N_JOINTS) + H.T @ promp.cov @ H
    K = promp.cov @ H @ np.linalg.inv(S)
    mean = promp.mean + K @ (target - H.T @ promp.mean)
    cov = promp.cov - K @ H.T @ promp.cov
    cond = promp.condition([ViaPoint(t_via, target, std)])
    np.testing.assert_allclose(cond.mean, mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(cond.cov, cov, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(cond.cov, cond.cov.T)


def test_condition_on_no_via_points_returns_equal_copy(promp):
    mean, cov = condition_gaussian(promp.mean, promp.cov, promp, [])
    np.testing.assert_array_equal(mean, promp.mean)
    np.testing.assert_array_equal(cov, promp.cov)
    assert mean.flags.writeable and not np.shares_memory(mean, promp.mean)


def test_condition_rejects_wrong_number_of_joints(promp):
    with pytest.raises(ValueError, match="joints"):
        promp.condition([ViaPoint(1.0, np.zeros(5), 0.0)])


def test_via_point_rejects_negative_std_and_2d_q():
    with pytest.raises(ValueError, match="std"):
        ViaPoint(1.0, np.zeros(6), -1e-3)
    with pytest.raises(ValueError, match="shape"):
        ViaPoint(1.0, np.zeros((2, 6)), 0.0)


# ------------------------------------------------------------------------ no mutation
def test_fit_and_from_demos_do_not_mutate_inputs():
    demos = min_jerk_demos(3, seed=2)
    copies = [(t.copy(), q.copy()) for t, q in demos]
    fit_weights(demos[0][0], demos[0][1], BasisFunctions(N_BASIS, DURATION))
    ProMP.from_demos(demos, N_BASIS, DURATION)
    for (t, q), (t0, q0) in zip(demos, copies, strict=True):
        np.testing.assert_array_equal(t, t0)
        np.testing.assert_array_equal(q, q0)


def test_trajectory_distribution_condition_do_not_mutate_inputs(promp):
    rng = np.random.default_rng(9)
    t = np.linspace(0.0, DURATION, 17)
    t0 = t.copy()
    w = promp.mean + 0.01 * rng.normal(size=promp.n_weights)
    w0 = w.copy()
    promp.trajectory(t, w)
    promp.distribution(t, 1)
    np.testing.assert_array_equal(t, t0)
    np.testing.assert_array_equal(w, w0)

    q = VIA_5_2[0][1].copy()
    q_before = q.copy()
    vp = ViaPoint(1.0, q, 1e-4)
    q[0] = 99.0  # the via-point holds its own copy
    np.testing.assert_array_equal(vp.q, q_before)
    vp_q = vp.q.copy()
    mean_before, cov_before = promp.mean.copy(), promp.cov.copy()
    promp.condition([vp])
    np.testing.assert_array_equal(promp.mean, mean_before)
    np.testing.assert_array_equal(promp.cov, cov_before)
    np.testing.assert_array_equal(vp.q, vp_q)

    mean = promp.mean + 0.1
    cov = 2.0 * np.array(promp.cov)
    mean0, cov0 = mean.copy(), cov.copy()
    new_mean, new_cov = condition_gaussian(mean, cov, promp, [vp])
    np.testing.assert_array_equal(mean, mean0)
    np.testing.assert_array_equal(cov, cov0)
    assert not np.shares_memory(new_mean, mean) and not np.shares_memory(new_cov, cov)
    np.testing.assert_array_equal(vp.q, vp_q)


def test_promp_arrays_are_read_only_copies():
    basis = BasisFunctions(N_BASIS, DURATION)
    n = N_JOINTS * N_BASIS
    mean = np.zeros(n)
    cov = np.eye(n)
    promp = ProMP(basis, N_JOINTS, mean, cov)
    assert not promp.mean.flags.writeable
    assert not promp.cov.flags.writeable
    with pytest.raises(ValueError):
        promp.mean[0] = 1.0
    with pytest.raises(ValueError):
        promp.cov[0, 0] = 2.0
    # The caller's arrays stay writeable and are not shared.
    mean[0] = 5.0
    assert promp.mean[0] == 0.0
    assert cov.flags.writeable
    cond = promp.condition([ViaPoint(1.0, np.ones(N_JOINTS), 0.0)])
    assert not cond.mean.flags.writeable and not cond.cov.flags.writeable


def test_promp_rejects_wrong_shapes():
    basis = BasisFunctions(N_BASIS, DURATION)
    n = N_JOINTS * N_BASIS
    with pytest.raises(ValueError, match="mean has shape"):
        ProMP(basis, N_JOINTS, np.zeros(n - 1), np.eye(n))
    with pytest.raises(ValueError, match="cov has shape"):
        ProMP(basis, N_JOINTS, np.zeros(n), np.eye(n - 1))
    promp = ProMP(basis, N_JOINTS, np.zeros(n), np.eye(n))
    with pytest.raises(ValueError, match="weights have shape"):
        promp.trajectory(np.linspace(0, 1, 5), np.zeros(n + 1))
