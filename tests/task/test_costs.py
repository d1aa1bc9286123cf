"""Unit tests of skillbus.task.costs (Eqs. 10, 11, 17)."""

from __future__ import annotations

import numpy as np
import pytest

from skillbus.learn.pi2 import cost_to_go
from skillbus.task.costs import (
    PART_NAMES,
    CostWeights,
    interpolate_state,
    via_point_cost,
    via_point_steps,
)

RATE = 125.0
N_STEPS = 376  # 3 s at 125 Hz, both ends included
N_JOINTS = 6
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])


def random_rollout(seed: int):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(N_STEPS, N_JOINTS))
    qd = rng.normal(size=(N_STEPS, N_JOINTS))
    qdd = rng.normal(size=(N_STEPS, N_JOINTS))
    qdd_cmd = rng.normal(size=(N_STEPS, N_JOINTS))
    return q, qd, qdd, qdd_cmd


def cubic_rollout(seed: int):
    """Exactly cubic positions per joint with their exact velocities and accelerations."""
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(4, N_JOINTS)) * np.array([1.0, 0.5, 0.2, 0.05])[:, None]
    t = np.arange(N_STEPS) / RATE

    def q_at(tt):
        tt = np.asarray(tt, dtype=float)[:, None]
        return c[0] + c[1] * tt + c[2] * tt**2 + c[3] * tt**3

    q = q_at(t)
    qd = c[1] + 2 * c[2] * t[:, None] + 3 * c[3] * t[:, None] ** 2
    qdd = 2 * c[2] + 6 * c[3] * t[:, None]
    return q, qd, qdd, q_at


def test_total_is_sum_of_parts_and_of_per_step():
    q, qd, qdd, qdd_cmd = random_rollout(0)
    via_q = np.array([[0.8, -1.14, 1.2, -1.0, -0.18, -0.02], [0.55, -1.5, 1.34, -0.62, -0.7, 0.16]])
    res = via_point_cost(q, qd, qdd, qdd_cmd, RATE, [1.0, 2.3], via_q, GOAL, CostWeights())
    assert tuple(res.parts) == PART_NAMES
    assert res.total == sum(res.parts.values())
    assert res.per_step.shape == (N_STEPS,)
    np.testing.assert_allclose(res.per_step.sum(), res.total, rtol=1e-12, atol=0)
    assert res.via_point_error.shape == (2, N_JOINTS)


def test_smoothness_part_by_hand():
    q, qd, qdd, qdd_cmd = random_rollout(1)
    w = CostWeights(accel=0.25, via_point=0.0, terminal=0.0)
    res = via_point_cost(q, qd, qdd, qdd_cmd, RATE, [1.5], q[[187]], GOAL, w)
    expected_steps = np.array(
        [0.5 * sum(0.25 * qdd[i, j] ** 2 + qdd_cmd[i, j] ** 2 for j in range(N_JOINTS)) for i in range(N_STEPS)]
    )
    np.testing.assert_allclose(res.per_step, expected_steps, rtol=1e-13, atol=0)
    np.testing.assert_allclose(res.parts["smoothness"], expected_steps.sum(), rtol=1e-13)
    assert res.parts["via_point"] == 0.0 and res.parts["terminal"] == 0.0


def test_terminal_cost_by_hand():
    q, qd, qdd, qdd_cmd = random_rollout(2)
    w = CostWeights(accel=0.0, via_point=0.0, terminal=1e3)
    res = via_point_cost(q, qd, qdd, np.zeros_like(qdd_cmd), RATE, [1.0], q[[125]], GOAL, w)
    by_hand = 0.0
    for j in range(N_JOINTS):
        by_hand += qd[-1, j] ** 2 + (q[-1, j] - GOAL[j]) ** 2
    by_hand *= 1e3
    np.testing.assert_allclose(res.parts["terminal"], by_hand, rtol=1e-13)
    # Charged to the last step only.
    np.testing.assert_allclose(res.per_step[-1], by_hand, rtol=1e-13)
    np.testing.assert_array_equal(res.per_step[:-1], 0.0)


def test_terminal_cost_is_zero_at_rest_on_the_goal():
    q, qd, qdd, qdd_cmd = random_rollout(3)
    q[-1] = GOAL
    qd[-1] = 0.0
    res = via_point_cost(q, qd, qdd, qdd_cmd, RATE, [1.0], q[[125]], GOAL, CostWeights())
    assert res.parts["terminal"] == 0.0


@pytest.mark.parametrize("step", [0, 1, 124, 125, 187, 250, 374, 375])
def test_via_point_on_the_grid_uses_the_sample_exactly(step):
    q, qd, qdd, qdd_cmd = random_rollout(4)
    t_v = step / RATE
    via_q = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]])
    w = CostWeights(accel=0.0, via_point=1e10, terminal=0.0)
    res = via_point_cost(q, qd, qdd, np.zeros_like(qdd_cmd), RATE, [t_v], via_q, GOAL, w)
    np.testing.assert_array_equal(res.via_point_error[0], q[step] - via_q[0])
    expected = 1e10 * np.sum((q[step] - via_q[0]) ** 2)
    np.testing.assert_allclose(res.parts["via_point"], expected, rtol=1e-14)
    # Charged to exactly that step.
    assert np.flatnonzero(res.per_step).tolist() == [step]
    np.testing.assert_allclose(res.per_step[step], expected, rtol=1e-14)


def test_every_grid_time_maps_to_its_own_sample_and_step():
    q, qd, _, _ = random_rollout(5)
    times = np.arange(N_STEPS) / RATE
    np.testing.assert_array_equal(interpolate_state(q, qd, RATE, times), q)
    np.testing.assert_array_equal(via_point_steps(times, RATE, N_STEPS), np.arange(N_STEPS))


@pytest.mark.parametrize("t_v", [1.5, 0.0042, 1.0 / 3.0, 2.0 + 1e-3, 2.9951])
def test_via_point_between_samples_uses_cubic_hermite(t_v):
    # Cubic Hermite interpolation of positions and velocities is exact for a cubic.
    q, qd, qdd, q_at = cubic_rollout(6)
    assert abs(t_v * RATE - round(t_v * RATE)) > 1e-3  # strictly between two samples
    exact = q_at([t_v])[0]
    np.testing.assert_allclose(interpolate_state(q, qd, RATE, [t_v])[0], exact, rtol=0, atol=1e-12)
    via_q = exact[None, :] + 0.01
    res = via_point_cost(q, qd, qdd, qdd, RATE, [t_v], via_q, GOAL, CostWeights())
    np.testing.assert_allclose(res.via_point_error[0], np.full(N_JOINTS, -0.01), rtol=0, atol=1e-12)
    # Linear interpolation between the two samples would not be exact (sanity check
    # that the cubic is curved enough to tell them apart).
    i0 = int(np.floor(t_v * RATE))
    s = t_v * RATE - i0
    linear = (1 - s) * q[i0] + s * q[i0 + 1]
    assert np.abs(linear - exact).max() > 1e-9


def test_hermite_midpoint_formula_by_hand():
    # Between two samples at s = 1/2: (q0 + q1)/2 + dt (qd0 - qd1)/8.
    q = np.array([[0.0], [1.0], [3.0]])
    qd = np.array([[2.0], [-1.0], [0.0]])
    dt = 1.0 / RATE
    out = interpolate_state(q, qd, RATE, [0.5 * dt])
    np.testing.assert_allclose(out[0, 0], 0.5 + dt * (2.0 + 1.0) / 8.0, rtol=1e-14)


@pytest.mark.parametrize("t_v, step", [(1.5, 188), (1.0, 125), (2.0, 250), (0.0042, 1), (2.9951, 375), (3.0, 375)])
def test_via_point_term_is_charged_to_step_ceil_t_rate(t_v, step):
    q, qd, qdd, qdd_cmd = random_rollout(7)
    assert via_point_steps([t_v], RATE, N_STEPS).tolist() == [step]
    w = CostWeights(accel=0.0, via_point=1e10, terminal=0.0)
    res = via_point_cost(q, qd, qdd, np.zeros_like(qdd_cmd), RATE, [t_v], np.zeros((1, N_JOINTS)), GOAL, w)
    assert np.flatnonzero(res.per_step).tolist() == [step]
    np.testing.assert_allclose(res.per_step[step], res.parts["via_point"], rtol=1e-14)
    # The cost-to-go of every step up to m contains the term; after m none does.
    S = cost_to_go(res.per_step[None, :])[0]
    assert np.all(S[: step + 1] == res.per_step[step])
    assert np.all(S[step + 1 :] == 0.0)


def test_two_via_points_on_the_same_step_add_up():
    q, qd, qdd, _ = random_rollout(8)
    w = CostWeights(accel=0.0, via_point=1.0, terminal=0.0)
    zero = np.zeros_like(qdd)
    # 1.501 s and 1.503 s both charge step ceil(187.6) = ceil(187.9) = 188.
    res = via_point_cost(q, qd, zero, zero, RATE, [1.501, 1.503], np.zeros((2, N_JOINTS)), GOAL, w)
    per_vp = np.square(res.via_point_error).sum(axis=1)
    np.testing.assert_allclose(res.per_step[188], per_vp.sum(), rtol=1e-14)
    assert np.flatnonzero(res.per_step).tolist() == [188]


def test_max_via_point_error():
    q, qd, qdd, qdd_cmd = random_rollout(9)
    via_q = q[[125, 250]].copy()
    via_q[1, 3] += 0.02
    via_q[0, 0] -= 0.005
    res = via_point_cost(q, qd, qdd, qdd_cmd, RATE, [1.0, 2.0], via_q, GOAL, CostWeights())
    assert res.max_via_point_error == pytest.approx(0.02, rel=1e-12)


def test_cost_does_not_mutate_inputs():
    q, qd, qdd, qdd_cmd = random_rollout(10)
    via_q = np.ones((1, N_JOINTS))
    goal = GOAL.copy()
    copies = [a.copy() for a in (q, qd, qdd, qdd_cmd, via_q, goal)]
    via_point_cost(q, qd, qdd, qdd_cmd, RATE, [1.5], via_q, goal, CostWeights())
    for a, b in zip((q, qd, qdd, qdd_cmd, via_q, goal), copies, strict=True):
        np.testing.assert_array_equal(a, b)


def test_cost_rejects_mismatched_shapes():
    q, qd, qdd, qdd_cmd = random_rollout(11)
    with pytest.raises(ValueError, match="qdd_commanded has shape"):
        via_point_cost(q, qd, qdd, qdd_cmd[:-1], RATE, [1.5], np.zeros((1, 6)), GOAL, CostWeights())
    with pytest.raises(ValueError, match="qd has shape"):
        via_point_cost(q, qd[:, :5], qdd, qdd_cmd, RATE, [1.5], np.zeros((1, 6)), GOAL, CostWeights())
    with pytest.raises(ValueError, match="2 via-point targets for 1 via-point times"):
        via_point_cost(q, qd, qdd, qdd_cmd, RATE, [1.5], np.zeros((2, 6)), GOAL, CostWeights())
    with pytest.raises(ValueError, match="outside"):
        via_point_cost(q, qd, qdd, qdd_cmd, RATE, [3.1], np.zeros((1, 6)), GOAL, CostWeights())


@pytest.mark.parametrize("name", ["accel", "via_point", "terminal"])
@pytest.mark.parametrize("value", [-1.0, -1e-12, float("nan"), float("inf")])
def test_cost_weights_reject_bad_values_naming_the_weight(name, value):
    with pytest.raises(ValueError, match=f"'{name}'"):
        CostWeights(**{name: value})


def test_cost_weights_defaults_of_eq_17_and_zero_allowed():
    w = CostWeights()
    # K_v = 1e10 and K_g = 1e3 are printed in Eq. 17 (alpha is garbled, not checked).
    assert (w.via_point, w.terminal) == (1e10, 1e3)
    assert w.accel >= 0
    z = CostWeights(accel=0.0, via_point=0.0, terminal=0.0)
    assert (z.accel, z.via_point, z.terminal) == (0.0, 0.0, 0.0)
