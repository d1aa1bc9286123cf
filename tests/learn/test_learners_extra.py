"""Unit tests of the learners beyond the paper (ILC, CMA-ES, PI^BB) and of the ProMP-shaped
exploration: the ask/tell contract, bit-identical resume, convergence on toys, parameters.

Toys: a ProMP of 2 joints x 4 bases (8 weights) with a random full covariance; the
"cost" puts sum((w - w_star)^2) at the last step, the ILC "plant" maps the commanded
via-point positions through executed = J * commanded + offset.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from skillbus.learn.exploration import exploration_factor
from skillbus.learn.ilc import ILC
from skillbus.learn.learner import ALGORITHMS, Learner, LearnerParams, make_learner
from skillbus.learn.pi2_learners import PI2, BayesPI2
from skillbus.primitives.promp import BasisFunctions, ProMP, ViaPoint

NEW = ("ilc", "cma-es", "pibb")
N_BASIS, N_JOINTS, DURATION = 4, 2, 1.0
T = np.linspace(0.0, DURATION, 11)
VIA = [ViaPoint(0.3, [0.5, -0.2], 1e-4), ViaPoint(0.7, [0.1, 0.4], 1e-4)]
ROOT = Path(__file__).resolve().parents[2]


def toy_promp(n_basis: int = N_BASIS, n_joints: int = N_JOINTS, seed: int = 1) -> ProMP:
    """A ProMP with a random full covariance (correlated weights, variances ~0.01-0.05)."""
    rng = np.random.default_rng(seed)
    n = n_basis * n_joints
    m = rng.normal(size=(n, n))
    cov = 0.01 * (m @ m.T / n + np.eye(n))
    return ProMP(BasisFunctions(n_basis, DURATION), n_joints, rng.normal(0.0, 0.3, n), cov)


PROMP = toy_promp()
W_STAR = PROMP.mean + np.random.default_rng(2).normal(0.0, 0.3, PROMP.n_weights)
H = PROMP.observation_matrix([v.time for v in VIA])
DESIRED = np.array([v.q for v in VIA])


def quadratic_costs(batch: np.ndarray) -> np.ndarray:
    """Per-step costs (K, n_steps): zero, and sum((w - w_star)^2) at the last step."""
    costs = np.zeros((batch.shape[0], T.size))
    costs[:, -1] = ((batch - W_STAR) ** 2).sum(axis=1)
    return costs


def plant_errors(batch: np.ndarray, gain: float = 0.9, offset: float = 0.05) -> np.ndarray:
    """Executed minus desired via-point positions (K, n_via, n_joints) of a toy plant."""
    commanded = (batch @ H).reshape(batch.shape[0], len(VIA), N_JOINTS)
    return gain * commanded + offset - DESIRED[None]


def build(algorithm: str, seed: int = 0, promp: ProMP = PROMP, **params) -> Learner:
    return make_learner(algorithm, promp, VIA, T, LearnerParams(**params), np.random.default_rng(seed))


def step(learner: Learner) -> tuple[np.ndarray, np.ndarray]:
    """One update on the toys; returns (batch, new weights)."""
    batch = learner.ask()
    weights = learner.tell(quadratic_costs(batch), plant_errors(batch))
    return batch, weights


# ------------------------------------------------------------------------- contract
def test_every_algorithm_named_builds_its_learner_and_an_unknown_name_lists_them_in_order():
    for algorithm in ALGORITHMS:
        assert make_learner(algorithm, PROMP, VIA, T, LearnerParams(), np.random.default_rng(0)).name == algorithm
    with pytest.raises(ValueError, match="unknown algorithm 'pi3', expected one of "
                                         "bayes-pi2, pi2, conditioning, ilc, cma-es, pibb$"):
        make_learner("pi3", PROMP, VIA, T, LearnerParams(), np.random.default_rng(0))


@pytest.mark.parametrize("algorithm", NEW)
def test_ask_tell_shapes_and_bookkeeping(algorithm):
    lrn = build(algorithm, max_updates=3)
    assert isinstance(lrn, Learner) and lrn.name == algorithm
    assert lrn.weights.shape == (PROMP.n_weights,)
    np.testing.assert_array_equal(lrn.weights, PROMP.mean)  # update 0 is the imitation
    k = 1 if algorithm == "ilc" else 10
    for u in range(3):
        assert not lrn.finished
        batch = lrn.ask()
        assert batch.shape == (k, PROMP.n_weights)
        weights = lrn.tell(quadratic_costs(batch), plant_errors(batch))
        assert weights.shape == (PROMP.n_weights,)
        np.testing.assert_array_equal(weights, lrn.weights)
        assert lrn.n_updates == u + 1
        assert isinstance(lrn.sigma, float)
    assert lrn.finished


@pytest.mark.parametrize("algorithm", NEW)
def test_ask_twice_tell_without_ask_and_state_while_pending_raise(algorithm):
    lrn = build(algorithm)
    with pytest.raises(RuntimeError, match="without a pending ask"):
        lrn.tell(np.zeros((1, T.size)), np.zeros((1, len(VIA), N_JOINTS)))
    lrn.ask()
    with pytest.raises(RuntimeError, match="ask\\(\\) called twice"):
        lrn.ask()
    with pytest.raises(RuntimeError, match="between ask\\(\\) and tell\\(\\)"):
        lrn.state()


@pytest.mark.parametrize("algorithm", NEW)
def test_tell_rejects_costs_of_the_wrong_shape(algorithm):
    lrn = build(algorithm)
    batch = lrn.ask()
    with pytest.raises(ValueError, match="costs have shape"):
        lrn.tell(np.zeros((batch.shape[0], T.size + 1)), plant_errors(batch))


@pytest.mark.parametrize("algorithm", NEW)
def test_randomness_is_drawn_only_in_ask(algorithm):
    lrn = build(algorithm)
    rng = lrn.rng if hasattr(lrn, "rng") else None
    for _ in range(3):
        batch = lrn.ask()
        if rng is not None:
            before = rng.bit_generator.state
        lrn.tell(quadratic_costs(batch), plant_errors(batch))
        if rng is not None:
            assert rng.bit_generator.state == before


# --------------------------------------------------------------------------- resume
@pytest.mark.parametrize("exploration", ["isotropic", "promp"])
@pytest.mark.parametrize("algorithm", NEW)
def test_resume_is_bit_identical(algorithm, exploration):
    n_before, n_after = 4, 3
    straight = build(algorithm, seed=5, exploration=exploration)
    expected = [step(straight) for _ in range(n_before + n_after)]

    first = build(algorithm, seed=5, exploration=exploration)
    for _ in range(n_before):
        step(first)
    checkpoint = json.loads(json.dumps(first.state(), allow_nan=False))  # JSON-safe, as written to disk
    resumed = build(algorithm, seed=123, exploration=exploration)  # restore must replace the rng state
    resumed.restore(checkpoint)
    assert resumed.n_updates == n_before
    np.testing.assert_array_equal(resumed.weights, expected[n_before - 1][1])
    for u in range(n_after):
        batch, weights = step(resumed)
        np.testing.assert_array_equal(batch, expected[n_before + u][0])
        np.testing.assert_array_equal(weights, expected[n_before + u][1])
    assert resumed.sigma == straight.sigma


@pytest.mark.parametrize("algorithm", ["cma-es", "pibb"])
def test_restore_refuses_a_checkpoint_that_does_not_replay(algorithm):
    lrn = build(algorithm, seed=5)
    for _ in range(2):
        step(lrn)
    other = build(algorithm, seed=5, sigma=0.07)  # other parameters: the replay differs
    with pytest.raises(ValueError, match="does not give its weights"):
        other.restore(lrn.state())
    with pytest.raises(ValueError, match="checkpoint is of algorithm"):
        build("pibb" if algorithm == "cma-es" else "cma-es").restore(lrn.state())


# ----------------------------------------------------------------- black-box: toys
def test_cma_es_finds_the_quadratic_optimum():
    lrn = build("cma-es", seed=0, sigma=0.2, max_updates=200)
    while not lrn.finished:
        step(lrn)
    # Measured: max |w - w_star| < 1e-5 after ~110 updates; cma stops itself ('tolfun').
    assert np.abs(lrn.weights - W_STAR).max() < 1e-5
    assert lrn.n_updates <= 200


def test_pibb_finds_the_quadratic_optimum():
    lrn = build("pibb", seed=0, sigma=0.2, max_updates=300)
    errors = []
    while not lrn.finished:
        errors.append(np.abs(step(lrn)[1] - W_STAR).max())
    # Measured on 24 seeds: 1e-3 reached after 197-239 updates with the default rate 0.1;
    # the std floor (1e-4) then bounds the precision.
    assert errors[-1] < 1e-3
    assert errors[0] > 0.1


def test_pibb_update_is_the_reward_weighted_mean_and_covariance():
    lrn = build("pibb", seed=3, pibb_min_std=0.0)
    w_old, cov_old = lrn.weights.copy(), lrn.covariance.copy()
    batch = lrn.ask()
    costs = quadratic_costs(batch)
    lrn.tell(costs)
    total = costs.sum(axis=1)
    p = np.exp(-10.0 * (total - total.min()) / (total.max() - total.min()))
    p /= p.sum()
    eps = batch - w_old
    np.testing.assert_allclose(lrn.weights, p @ batch, rtol=0, atol=1e-12)
    expected_cov = 0.9 * cov_old + 0.1 * (eps * p[:, None]).T @ eps
    np.testing.assert_allclose(lrn.covariance, expected_cov, rtol=0, atol=1e-14)


def test_pibb_covariance_never_falls_below_the_std_floor():
    lrn = build("pibb", seed=4, pibb_covariance_rate=1.0, pibb_min_std=1e-3)
    for _ in range(20):
        step(lrn)
    # Rate 1 replaces Sigma by the reward-weighted estimate, which shrinks every update.
    assert np.linalg.eigvalsh(lrn.covariance).min() >= 1e-6 * (1 - 1e-9)


def test_cma_es_is_seeded_by_our_generator_only(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # cma must write nothing here
    np.random.seed(7)
    global_before = np.random.get_state()
    runs = []
    for _ in range(2):
        lrn = build("cma-es", seed=11, n_rollouts=4)  # popsize < 6: cma's mirrored sampling too
        runs.append([step(lrn) for _ in range(5)])
        assert lrn.sigma == float(lrn._es.sigma)
    for (b1, w1), (b2, w2) in zip(*runs, strict=True):
        np.testing.assert_array_equal(b1, b2)
        np.testing.assert_array_equal(w1, w2)
    global_after = np.random.get_state()
    assert global_before[0] == global_after[0]
    np.testing.assert_array_equal(global_before[1], global_after[1])
    assert global_before[2:] == global_after[2:]
    assert list(tmp_path.iterdir()) == []
    different = build("cma-es", seed=12, n_rollouts=4)
    assert not np.array_equal(different.ask(), runs[0][0][0])


def test_cma_es_starts_at_the_promp_mean_with_sigma0():
    lrn = build("cma-es", seed=0, sigma=0.03)
    np.testing.assert_array_equal(lrn.weights, PROMP.mean)
    assert lrn.sigma == 0.03
    batch = lrn.ask()
    z = np.random.default_rng(0).standard_normal((10, PROMP.n_weights))
    # cma starts from C = diag(1 + 1.25e-5 i), not exactly I (it breaks ties on purpose).
    np.testing.assert_allclose(batch - PROMP.mean, 0.03 * z, rtol=1e-4, atol=1e-15)


def test_cma_es_promp_exploration_searches_in_whitened_coordinates():
    lrn = build("cma-es", seed=0, sigma=0.03, exploration="promp")
    np.testing.assert_allclose(lrn.weights, PROMP.mean, rtol=0, atol=1e-15)
    batch = lrn.ask()
    z = np.random.default_rng(0).standard_normal((10, PROMP.n_weights))
    a = exploration_factor(PROMP)
    y = np.linalg.solve(a, (batch - PROMP.mean).T).T  # back to cma's coordinates
    np.testing.assert_allclose(y, 0.03 * z, rtol=1e-4, atol=1e-15)


# ---------------------------------------------------------------------------- ILC
def run_ilc(plant_gain: float, updates: int, **params) -> tuple[ILC, list[float]]:
    # The update law on Eq. 15 as the paper conditions (the toy's 4 bases per joint cannot
    # also hold both ends still, as the default min-acceleration prior does).
    params.setdefault("ilc_prior", "promp")
    lrn = build("ilc", max_updates=updates, **params)
    errors = []
    while not lrn.finished:
        batch = lrn.ask()
        e = plant_errors(batch, gain=plant_gain)
        errors.append(float(np.abs(e).max()))
        lrn.tell(quadratic_costs(batch), e)
    return lrn, errors


def test_ilc_converges_on_a_scaled_and_offset_plant():
    lrn, errors = run_ilc(0.9, updates=8)
    # e_{k+1} = (1 - L J) e_k = 0.1 e_k: 0.07 rad, then ten times smaller each update.
    assert errors[0] > 0.05
    assert errors[6] < 1e-6
    assert all(b < 0.2 * a for a, b in itertools.pairwise(errors[:7]))
    assert lrn.gain == 1.0 and lrn.n_gain_halvings == 0


def test_ilc_halves_the_gain_on_a_diverging_plant_and_then_converges():
    lrn, errors = run_ilc(2.5, updates=30)  # |1 - L J| = 1.5 with L = 1: the error grows
    assert errors[1] > errors[0]
    assert lrn.n_gain_halvings >= 1 and lrn.gain <= 0.5
    assert errors[-1] < 1e-6  # |1 - 0.5 * 2.5| = 0.25


def test_ilc_first_rollout_is_the_conditioning_and_each_step_moves_the_target():
    lrn = build("ilc", ilc_gain=0.6, ilc_prior="promp")
    batch = lrn.ask()
    # Eq. 15 as a precomputed linear map of the targets: equal to the conditioning up to rounding.
    np.testing.assert_allclose(batch[0], PROMP.condition(VIA).mean, rtol=1e-12, atol=1e-12)
    e = plant_errors(batch)
    weights = lrn.tell(quadratic_costs(batch), e)
    np.testing.assert_array_equal(lrn.targets, DESIRED - 0.6 * e[0])
    moved = [ViaPoint(v.time, q, v.std) for v, q in zip(VIA, lrn.targets, strict=True)]
    np.testing.assert_allclose(weights, PROMP.condition(moved).mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(lrn.ask()[0], weights)  # then ask() is the current policy
    assert lrn.sigma == 0.0


def test_ilc_min_acceleration_prior_holds_the_ends_and_passes_the_targets():
    promp = toy_promp(n_basis=12)
    lrn = make_learner("ilc", promp, VIA, T, LearnerParams(), np.random.default_rng(0))
    w = lrn.ask()[0]
    q, qd, _ = promp.trajectory(np.array([0.0, 0.3, 0.7, DURATION]), w)
    q0, qd0, _ = promp.trajectory(np.array([0.0, DURATION]))
    np.testing.assert_allclose(q[[0, 3]], q0, atol=1e-8)  # start and goal held
    np.testing.assert_allclose(qd[[0, 3]], qd0, atol=1e-7)
    np.testing.assert_allclose(q[1:3], DESIRED, atol=1e-3)  # within a few via-point stds
    # A smoother correction than the conditioning on the ProMP's covariance: less added acceleration.
    t = np.linspace(0.0, DURATION, 201)
    rough = make_learner("ilc", promp, VIA, T, LearnerParams(ilc_prior="promp"), np.random.default_rng(0)).ask()[0]
    added = [(promp.trajectory(t, x)[2] - promp.trajectory(t)[2]) for x in (w, rough)]
    assert (added[0] ** 2).sum() < 0.5 * (added[1] ** 2).sum()
    with pytest.raises(ValueError, match="learner.ilc_prior is 'smooth', expected one of"):
        LearnerParams(ilc_prior="smooth")


def test_ilc_needs_the_via_point_errors():
    lrn = build("ilc", ilc_prior="promp")
    batch = lrn.ask()
    with pytest.raises(ValueError, match="ilc needs the executed via-point errors"):
        lrn.tell(quadratic_costs(batch), None)
    with pytest.raises(ValueError, match=r"via_point_errors have shape \(1, 1, 2\), expected \(1, 2, 2\)"):
        lrn.tell(quadratic_costs(batch), np.zeros((1, 1, 2)))
    with pytest.raises(ValueError, match="at least one via-point"):
        make_learner("ilc", PROMP, [], T, LearnerParams(), np.random.default_rng(0))


# ------------------------------------------------------------------ exploration
def test_promp_exploration_has_the_scaled_promp_covariance():
    sigma, k = 0.05, 40_000
    pi2 = PI2(PROMP, VIA, T, LearnerParams(n_rollouts=k, sigma=sigma, exploration="promp"),
              np.random.default_rng(0))
    eps = pi2.ask() - PROMP.mean
    sbar2 = np.mean(np.diag(PROMP.cov))
    target = (sigma**2 / sbar2) * PROMP.cov
    sample = np.cov(eps, rowvar=False)
    # Std of a sample covariance entry <= sqrt(2 / k) * max variance (0.7 % here): 5 of them.
    scale = np.diag(target).max()
    np.testing.assert_allclose(sample, target, rtol=0, atol=5 * np.sqrt(2 / k) * scale)
    assert abs(np.mean(np.diag(sample)) - sigma**2) < 0.02 * sigma**2  # average std stays sigma
    assert np.abs(eps.mean(axis=0)).max() < 5 * np.sqrt(scale / k)
    # The demos' correlations are there: an isotropic draw's off-diagonal is ~0.
    off = ~np.eye(PROMP.n_weights, dtype=bool)
    assert np.abs(target[off]).max() > 20 * np.sqrt(2 / k) * scale


def test_isotropic_exploration_keeps_the_v01_draws_bit_for_bit():
    n = PROMP.n_weights
    for params in (LearnerParams(), LearnerParams(exploration="isotropic")):
        pi2 = PI2(PROMP, VIA, T, params, np.random.default_rng(3))
        z = np.random.default_rng(3).standard_normal((10, n))
        np.testing.assert_array_equal(pi2.ask(), PROMP.mean[None, :] + 0.05 * z)

        bp = BayesPI2(PROMP, VIA, T, params, np.random.default_rng(3))
        eta = np.sign(bp.bayesian_estimate() - PROMP.mean)
        eps = 0.05 * np.random.default_rng(3).standard_normal((10, n))
        eps = np.where(bp.window[None, :], np.abs(eps), eps)
        expected = PROMP.mean[None, :] + np.where(bp.window, eta, 1.0)[None, :] * eps
        np.testing.assert_array_equal(bp.ask(), expected)


def test_bayes_pi2_promp_exploration_keeps_the_sign_rule_on_the_window():
    params = LearnerParams(exploration="promp", window_half_width=0)  # 2 of 4 bases per joint
    pi2 = PI2(PROMP, VIA, T, params, np.random.default_rng(8))
    bp = BayesPI2(PROMP, VIA, T, params, np.random.default_rng(8))
    pi2.ask()
    gaussian = pi2._eps  # the same draws, ProMP-shaped
    eta = np.sign(bp.bayesian_estimate() - PROMP.mean)
    bp.ask()
    eps = bp._eps  # the perturbations applied
    window = bp.window
    assert window.any() and not window.all()
    np.testing.assert_array_equal(eps[:, ~window], gaussian[:, ~window])
    np.testing.assert_array_equal(eps[:, window], np.abs(gaussian[:, window]) * eta[window])


def test_pibb_initial_covariance_follows_the_exploration():
    iso = build("pibb", sigma=0.04, pibb_min_std=0.0)
    np.testing.assert_allclose(iso.covariance, 0.04**2 * np.eye(PROMP.n_weights), rtol=0, atol=1e-15)
    assert iso.sigma == pytest.approx(0.04, rel=1e-12)
    shaped = build("pibb", sigma=0.04, pibb_min_std=0.0, exploration="promp")
    expected = (0.04**2 / np.mean(np.diag(PROMP.cov))) * PROMP.cov
    np.testing.assert_allclose(shaped.covariance, expected, rtol=0, atol=1e-12 * expected.max())
    assert shaped.sigma == pytest.approx(0.04, rel=1e-12)


def test_promp_exploration_needs_a_positive_definite_covariance():
    flat = ProMP(BasisFunctions(N_BASIS, DURATION), N_JOINTS, PROMP.mean, np.zeros_like(PROMP.cov))
    with pytest.raises(ValueError, match="positive definite ProMP covariance.*prior_std"):
        PI2(flat, VIA, T, LearnerParams(exploration="promp"), np.random.default_rng(0))


# ---------------------------------------------------------------------- parameters
@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"exploration": "gaussian"}, "learner.exploration"),
        ({"exploration": 3}, "learner.exploration"),
        ({"tolerance": -1e-3}, "learner.tolerance"),
        ({"tolerance": float("nan")}, "learner.tolerance"),
        ({"tolerance": float("inf")}, "learner.tolerance"),
        ({"ilc_gain": 0.0}, "learner.ilc_gain"),
        ({"ilc_gain": 2.0}, "learner.ilc_gain"),
        ({"ilc_gain": -0.5}, "learner.ilc_gain"),
        ({"pibb_covariance_rate": 0.0}, "learner.pibb_covariance_rate"),
        ({"pibb_covariance_rate": 1.5}, "learner.pibb_covariance_rate"),
        ({"pibb_min_std": -1e-4}, "learner.pibb_min_std"),
        ({"pibb_min_std": float("nan")}, "learner.pibb_min_std"),
        ({"pibb_min_std": True}, "learner.pibb_min_std"),
    ],
)
def test_learner_params_reject_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.") + " is .*expected"):
        LearnerParams(**kwargs)


def test_learner_params_accept_the_bounds():
    LearnerParams(tolerance=0.0, ilc_gain=1.99, pibb_covariance_rate=1.0, pibb_min_std=0.0, exploration="promp")


def test_learner_params_keep_the_v01_layout_at_the_defaults():
    v01 = {"n_rollouts", "sigma", "sigma_decay", "h", "window_half_width", "control_weight",
           "stop_rel_change", "stop_window", "max_updates"}
    assert set(LearnerParams().to_dict()) == v01
    assert LearnerParams(exploration="promp", ilc_gain=0.5).to_dict()["exploration"] == "promp"
    assert LearnerParams(exploration="promp", ilc_gain=0.5).to_dict()["ilc_gain"] == 0.5


def test_task_file_learner_table_takes_the_new_keys():
    from skillbus.task.spec import TaskError, parse_task

    text = (ROOT / "tasks/paper_5_1.toml").read_text()
    extra = ('exploration = "promp"\ntolerance = 0.0005\nilc_gain = 0.8\n'
             "pibb_covariance_rate = 0.2\npibb_min_std = 1e-5\n")
    task = parse_task(text.replace("[learner]\n", "[learner]\n" + extra))
    p = task.learner
    assert (p.exploration, p.tolerance, p.ilc_gain, p.pibb_covariance_rate, p.pibb_min_std) == (
        "promp", 5e-4, 0.8, 0.2, 1e-5)
    defaults = parse_task(text).learner
    assert (defaults.exploration, defaults.tolerance, defaults.ilc_gain) == ("isotropic", 1e-3, 1.0)
    with pytest.raises(TaskError, match="learner.exploration is 3, expected a string"):
        parse_task(text.replace("[learner]\n", "[learner]\nexploration = 3\n"))
    with pytest.raises(TaskError, match="learner.exploration is 'cholesky', expected one of"):
        parse_task(text.replace("[learner]\n", '[learner]\nexploration = "cholesky"\n'))
    with pytest.raises(TaskError, match="learner.ilc_gain is 2.5"):
        parse_task(text.replace("[learner]\n", "[learner]\nilc_gain = 2.5\n"))
    with pytest.raises(TaskError, match="learner.tolerance is 'x', expected a number"):
        parse_task(text.replace("[learner]\n", '[learner]\ntolerance = "x"\n'))


# ------------------------------------------------------------ on the real simulator
@pytest.mark.slow
@pytest.mark.parametrize("algorithm, updates", [("ilc", 2), ("cma-es", 5), ("pibb", 5)])
def test_short_run_on_the_ur5_lowers_the_via_point_error(algorithm, updates):
    from skillbus.learn.loop import learn
    from skillbus.task.spec import load_task

    task = load_task(ROOT / "tasks/paper_5_1.toml")
    result = learn(task, algorithm, seed=0, max_updates=updates)
    errors = [row["via_point_error"] for row in result.curve]
    assert 2 <= len(errors) <= updates + 1
    # Measured (ideal profile, seed 0): the imitation misses by 0.30 rad; ILC passes within
    # 2e-5 rad after one update; CMA-ES and PI^BB, blind in 186 dimensions with 10
    # roll-outs, are at 0.24 and 0.16 rad after 5 updates (2 are not enough for CMA-ES).
    assert errors[0] > 0.2
    if algorithm == "ilc":
        assert errors[-1] < 1e-3
    else:
        assert errors[-1] < 0.9 * errors[0]
