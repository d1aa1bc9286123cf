"""Unit tests of the learners (skillbus.learn.pi2_learners, conditioning, learner): heuristic window,
Bayesian-PI2, PI2 ask/tell, conditioning."""

from __future__ import annotations

import numpy as np
import pytest

from skillbus.learn.conditioning import Conditioning
from skillbus.learn.learner import ALGORITHMS, LearnerParams, make_learner, relative_change
from skillbus.learn.pi2_learners import PI2, BayesPI2, heuristic_window
from skillbus.primitives.promp import ProMP, ViaPoint

DURATION = 3.0
RATE = 125.0
N_BASIS = 31
N_JOINTS = 6
START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])
VIA_5_1 = [ViaPoint(1.5, [0.8, -1.14, 1.2, -1.0, -0.18, -0.02], 1e-4)]
VIA_5_2 = [
    ViaPoint(1.0, [0.8, 1.9, 1.2, -1.0, -0.18, -0.22], 1e-4),
    ViaPoint(2.0, [0.55, -1.5, 1.34, -0.62, -0.7, 0.16], 1e-4),
]


def time_grid() -> np.ndarray:
    return np.arange(int(round(DURATION * RATE)) + 1) / RATE


def min_jerk_demos(n_demos: int, seed: int, variation: float = 0.05):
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


def expected_window(promp: ProMP, times, half_width: int = 5) -> np.ndarray:
    """Per joint: the 2 * half_width + 1 bases centred on the most active one, clipped."""
    per_joint = np.zeros(N_BASIS, dtype=bool)
    for tv in times:
        act = promp.basis(np.array([tv]))[0]
        c = int(np.argmax(act))
        for b in range(c - half_width, c + half_width + 1):
            if 0 <= b < N_BASIS:
                per_joint[b] = True
    return np.tile(per_joint, N_JOINTS)


def learner(cls, promp, via_points, seed=0, **params):
    return cls(promp, via_points, time_grid(), LearnerParams(**params), np.random.default_rng(seed))


# ---------------------------------------------------------------- heuristic window
def test_heuristic_window_one_via_point_is_11_bases_centred_on_most_active(promp):
    mask = heuristic_window(promp, [1.5], 5)
    assert mask.dtype == bool and mask.shape == (N_JOINTS * N_BASIS,)
    per_joint = mask.reshape(N_JOINTS, N_BASIS)
    # t = 1.5 s is phase 0.5: basis 15 is the most active, the window is 10..20.
    assert int(np.argmax(promp.basis(np.array([1.5]))[0])) == 15
    expected = np.zeros(N_BASIS, dtype=bool)
    expected[10:21] = True
    for j in range(N_JOINTS):
        np.testing.assert_array_equal(per_joint[j], expected)
    assert mask.sum() == 11 * N_JOINTS
    np.testing.assert_array_equal(mask, expected_window(promp, [1.5]))


@pytest.mark.parametrize("t_via", [0.52, 0.9, 1.234, 2.2, 2.41])
def test_heuristic_window_matches_argmax_at_other_times(promp, t_via):
    mask = heuristic_window(promp, [t_via], 5)
    np.testing.assert_array_equal(mask, expected_window(promp, [t_via]))
    assert mask.sum() == 11 * N_JOINTS


def test_heuristic_window_is_clipped_at_the_start(promp):
    # t = 0.1 s is phase 1/30: basis 1 is the most active; bases -4..6 clip to 0..6.
    assert int(np.argmax(promp.basis(np.array([0.1]))[0])) == 1
    mask = heuristic_window(promp, [0.1], 5).reshape(N_JOINTS, N_BASIS)
    expected = np.zeros(N_BASIS, dtype=bool)
    expected[0:7] = True
    for j in range(N_JOINTS):
        np.testing.assert_array_equal(mask[j], expected)


def test_heuristic_window_is_clipped_at_the_end(promp):
    mask = heuristic_window(promp, [2.95], 5).reshape(N_JOINTS, N_BASIS)
    c = int(np.argmax(promp.basis(np.array([2.95]))[0]))
    assert c == 30
    expected = np.zeros(N_BASIS, dtype=bool)
    expected[25:31] = True
    for j in range(N_JOINTS):
        np.testing.assert_array_equal(mask[j], expected)


def test_heuristic_window_two_via_points_is_the_union(promp):
    # 1 s -> basis 10 (window 5..15), 2 s -> basis 20 (window 15..25): union 5..25.
    mask = heuristic_window(promp, [1.0, 2.0], 5)
    np.testing.assert_array_equal(mask, heuristic_window(promp, [1.0], 5) | heuristic_window(promp, [2.0], 5))
    expected = np.zeros(N_BASIS, dtype=bool)
    expected[5:26] = True
    np.testing.assert_array_equal(mask, np.tile(expected, N_JOINTS))
    # Far apart: two disjoint windows of 11.
    far = heuristic_window(promp, [0.6, 2.4], 5)  # bases 6 and 24
    assert far.sum() == 22 * N_JOINTS


def test_heuristic_window_half_width_zero_is_the_single_most_active_basis(promp):
    mask = heuristic_window(promp, [1.5], 0).reshape(N_JOINTS, N_BASIS)
    assert mask.sum() == N_JOINTS
    assert np.all(mask[:, 15])


def test_bayes_learner_window_uses_its_via_points(promp):
    bp = learner(BayesPI2, promp, VIA_5_2)
    np.testing.assert_array_equal(bp.window, expected_window(promp, [1.0, 2.0]))


# --------------------------------------------------------------------- Bayes-PI2 ask
@pytest.mark.parametrize("via_points", [VIA_5_1, VIA_5_2], ids=["5.1", "5.2"])
def test_bayes_ask_perturbs_towards_the_bayesian_estimate_on_the_window(promp, via_points):
    bp = learner(BayesPI2, promp, via_points, seed=3, n_rollouts=50)
    target = bp.bayesian_estimate()
    w = bp.weights.copy()
    batch = bp.ask()
    assert batch.shape == (50, N_JOINTS * N_BASIS)
    np.testing.assert_array_equal(bp.last_target, target)
    eps = batch - w[None, :]
    direction = np.sign(target - w)
    win = bp.window & (direction != 0)
    assert win.sum() == bp.window.sum()  # w+ != w everywhere on the window here
    assert np.all(np.sign(eps[:, win]) == direction[None, win])
    # Off the window: Gaussian, both signs for every weight over 50 roll-outs.
    off = ~bp.window
    assert np.all((eps[:, off] > 0).any(axis=0))
    assert np.all((eps[:, off] < 0).any(axis=0))
    # The directions on the window are not all the same (the test is not trivial).
    assert (direction[win] > 0).any() and (direction[win] < 0).any()


def test_bayes_ask_magnitudes_are_sigma_scaled(promp):
    bp = learner(BayesPI2, promp, VIA_5_1, seed=4, n_rollouts=400, sigma=0.05)
    eps = bp.ask() - bp.weights[None, :]
    on = eps[:, bp.window]
    off = eps[:, ~bp.window]
    # |N(0, sigma^2)| has mean sigma sqrt(2/pi); N(0, sigma^2) has std sigma.
    np.testing.assert_allclose(np.abs(on).mean(), 0.05 * np.sqrt(2 / np.pi), rtol=0.02)
    np.testing.assert_allclose(off.std(), 0.05, rtol=0.02)


def test_bayesian_estimate_moves_the_current_policy_onto_the_via_points(promp):
    bp = learner(BayesPI2, promp, VIA_5_2)
    bp.weights = bp.weights + 0.01 * np.random.default_rng(5).normal(size=bp.weights.size)
    target = bp.bayesian_estimate()
    q, _, _ = promp.trajectory(np.array([1.0, 2.0]), target)
    # Measured 4.0e-4 rad with the task's via-point std of 1e-4.
    assert np.abs(q - np.array([v.q for v in VIA_5_2])).max() < 1e-3


def test_pi2_ask_is_gaussian_around_the_weights(promp):
    pi2 = learner(PI2, promp, VIA_5_1, seed=6, n_rollouts=400, sigma=0.05)
    eps = pi2.ask() - pi2.weights[None, :]
    np.testing.assert_allclose(eps.std(), 0.05, rtol=0.02)
    assert abs(eps.mean()) < 5 * 0.05 / np.sqrt(eps.size)


# ----------------------------------------------------------------------- ask / tell
@pytest.mark.parametrize("cls", [PI2, BayesPI2])
def test_ask_twice_without_tell_raises(promp, cls):
    lrn = learner(cls, promp, VIA_5_1)
    lrn.ask()
    with pytest.raises(RuntimeError, match="twice"):
        lrn.ask()


@pytest.mark.parametrize("cls", [PI2, BayesPI2])
def test_tell_without_ask_raises(promp, cls):
    lrn = learner(cls, promp, VIA_5_1)
    costs = np.ones((lrn.params.n_rollouts, time_grid().size))
    with pytest.raises(RuntimeError, match="without a pending ask"):
        lrn.tell(costs)
    lrn.ask()
    lrn.tell(costs)
    with pytest.raises(RuntimeError, match="without a pending ask"):
        lrn.tell(costs)


@pytest.mark.parametrize("cls", [PI2, BayesPI2])
def test_sigma_decays_by_sigma_decay_per_tell(promp, cls):
    lrn = learner(cls, promp, VIA_5_1, seed=7, sigma=0.05, sigma_decay=0.9)
    rng = np.random.default_rng(8)
    n_steps = time_grid().size
    assert lrn.sigma == 0.05
    for i in range(1, 5):
        batch = lrn.ask()
        weights = lrn.tell(rng.uniform(size=(batch.shape[0], n_steps)))
        assert lrn.n_updates == i
        assert lrn.sigma == pytest.approx(0.05 * 0.9**i, rel=1e-14)
        np.testing.assert_array_equal(weights, lrn.weights)
    # Later perturbations are scaled by the decayed sigma.
    eps = lrn.ask() - lrn.weights[None, :]
    assert np.abs(eps).max() < 6 * 0.05 * 0.9**4


@pytest.mark.parametrize("cls", [PI2, BayesPI2])
def test_same_seed_gives_bit_identical_batches(promp, cls):
    a = learner(cls, promp, VIA_5_2, seed=42)
    b = learner(cls, promp, VIA_5_2, seed=42)
    c = learner(cls, promp, VIA_5_2, seed=43)
    n_steps = time_grid().size
    for _ in range(3):
        ba, bb = a.ask(), b.ask()
        np.testing.assert_array_equal(ba, bb)
        assert not np.array_equal(ba, c.ask())
        costs = np.linspace(1.0, 2.0, ba.shape[0])[:, None] * np.ones((1, n_steps))
        np.testing.assert_array_equal(a.tell(costs), b.tell(costs))
        c.tell(costs)


def test_tell_returns_a_copy_and_rejects_nan(promp):
    lrn = learner(PI2, promp, VIA_5_1)
    n_steps = time_grid().size
    lrn.ask()
    bad = np.ones((lrn.params.n_rollouts, n_steps))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        lrn.tell(bad)
    out = lrn.tell(np.ones((lrn.params.n_rollouts, n_steps)))
    out[:] = 0.0
    assert np.abs(lrn.weights).max() > 0.1


def test_learners_do_not_modify_the_promp(promp):
    mean = promp.mean.copy()
    lrn = learner(BayesPI2, promp, VIA_5_2)
    batch = lrn.ask()
    lrn.tell(np.random.default_rng(0).uniform(size=(batch.shape[0], time_grid().size)))
    np.testing.assert_array_equal(promp.mean, mean)


# ------------------------------------------------------------------- make_learner
def test_make_learner_builds_each_algorithm(promp):
    from skillbus.learn.bbo import CMAES, PIBB
    from skillbus.learn.ilc import ILC

    expected = {"pi2": PI2, "bayes-pi2": BayesPI2, "conditioning": Conditioning, "ilc": ILC,
                "cma-es": CMAES, "pibb": PIBB}
    assert set(ALGORITHMS) == set(expected)
    for name, cls in expected.items():
        lrn = make_learner(name, promp, VIA_5_1, time_grid(), LearnerParams(), np.random.default_rng(0))
        assert type(lrn) is cls and lrn.name == name


def test_make_learner_rejects_unknown_algorithm_listing_the_valid_ones(promp):
    with pytest.raises(ValueError) as info:
        make_learner("sgd", promp, VIA_5_1, time_grid(), LearnerParams(), np.random.default_rng(0))
    msg = str(info.value)
    assert "sgd" in msg
    for name in ALGORITHMS:
        assert name in msg


# -------------------------------------------------------------------- conditioning
def test_conditioning_learner_returns_exactly_the_conditioned_mean(promp):
    lrn = make_learner("conditioning", promp, VIA_5_2, time_grid(), LearnerParams(), np.random.default_rng(0))
    assert not lrn.finished
    batch = lrn.ask()
    assert batch.shape == (0, N_JOINTS * N_BASIS)
    w = lrn.tell(np.empty((0, time_grid().size)))
    np.testing.assert_array_equal(w, promp.condition(VIA_5_2).mean)
    np.testing.assert_array_equal(lrn.weights, promp.condition(VIA_5_2).mean)
    assert lrn.finished and lrn.n_updates == 1


# --------------------------------------------------------------------- parameters
@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_rollouts": 1}, "learner.n_rollouts"),
        ({"sigma": 0.0}, "learner.sigma"),
        ({"sigma_decay": 1.01}, "learner.sigma_decay"),
        ({"sigma_decay": 0.0}, "learner.sigma_decay"),
        ({"h": -1.0}, "learner.h"),
        ({"window_half_width": -1}, "learner.window_half_width"),
        ({"control_weight": -0.1}, "learner.control_weight"),
        ({"stop_rel_change": -1e-3}, "learner.stop_rel_change"),
        ({"max_updates": 0}, "learner.max_updates"),
    ],
)
def test_learner_params_reject_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        LearnerParams(**kwargs)


def test_relative_change():
    assert relative_change(2.0, 1.0) == 0.5
    assert relative_change(-4.0, -3.0) == 0.25
    assert relative_change(0.0, 0.0) == 0.0
    assert relative_change(0.0, 1.0) == float("inf")


def test_bayes_with_the_executed_error_aims_past_the_via_point_by_what_the_arm_missed(promp):
    commanded = learner(BayesPI2, promp, VIA_5_1)
    executed = learner(BayesPI2, promp, VIA_5_1, bayes_target="executed")
    # Before any batch the arm is taken to execute its command: the two estimates are equal.
    assert np.array_equal(executed.bayesian_estimate(), commanded.bayesian_estimate())
    # A batch on an arm that falls 2 mrad short of its command on joint 0, whatever the command.
    batch = executed.ask()
    H = promp.observation_matrix([1.5])
    desired = np.asarray(VIA_5_1[0].q)
    errors = ((batch @ H) - desired)[:, None, :]
    errors[:, 0, 0] -= 2e-3
    executed.tell(np.ones((batch.shape[0], len(time_grid()))), errors)
    np.testing.assert_allclose(executed.executed_offset[0], [-2e-3, 0, 0, 0, 0, 0], rtol=0, atol=1e-12)
    aimed = (H.T @ executed.bayesian_estimate()) - desired  # the conditioned policy's command at the via-point
    assert aimed[0] == pytest.approx(2e-3, abs=1e-5) and np.abs(aimed[1:]).max() < 1e-5
    # It is kept in the checkpoint: a restored learner aims the same.
    again = learner(BayesPI2, promp, VIA_5_1, bayes_target="executed")
    again.restore(executed.state())
    assert np.array_equal(again.bayesian_estimate(), executed.bayesian_estimate())
    with pytest.raises(ValueError, match="bayes_target is 'measured'"):
        LearnerParams(bayes_target="measured")
