"""Learning end to end on the simulated UR5: demos, imitation, PI2, Bayesian-PI2, runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillbus.demos.formats import DEMO_RATE, simulate_demos
from skillbus.learn.loop import imitate, learn, task_demos
from skillbus.runs.folder import CURVE_COLUMNS, read_curve, read_run
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]
TASK_5_1 = ROOT / "tasks" / "paper_5_1.toml"


@pytest.fixture(scope="module")
def task():
    return load_task(TASK_5_1)


@pytest.fixture(scope="module")
def demos(task):
    return task_demos(task)


def test_simulated_demos_share_start_goal_and_duration(task, demos):
    assert len(demos) == task.skill.n_demos
    start, goal = np.array(task.skill.start), np.array(task.skill.goal)
    for d in demos:
        assert d.t.shape == (int(round(task.skill.duration * DEMO_RATE)) + 1,)
        np.testing.assert_allclose(np.diff(d.t), 1.0 / DEMO_RATE)
        assert np.array_equal(d.q[0], start)
        assert np.abs(d.q[-1] - goal).max() < 5e-3  # the robot settles on the goal
        # Smooth, like a hand-guided motion: bounded acceleration.
        qdd = np.diff(d.q, 2, axis=0) * DEMO_RATE**2
        assert np.abs(qdd).max() < 5.0
    # Varied: the demos differ mid-way by several centiradians.
    mid = np.array([d.q[len(d.t) // 2] for d in demos])
    assert mid.std(axis=0).max() > 0.01


def test_simulated_demos_are_seeded(task):
    s = task.skill
    a = simulate_demos(s.start, s.goal, s.duration, 2, np.random.default_rng(7))
    b = simulate_demos(s.start, s.goal, s.duration, 2, np.random.default_rng(7))
    c = simulate_demos(s.start, s.goal, s.duration, 2, np.random.default_rng(8))
    assert np.array_equal(a[1].q, b[1].q)
    assert not np.array_equal(a[1].q, c[1].q)


def test_imitation_reproduces_the_demos(task, demos):
    promp = imitate(task, demos)
    assert promp.mean.shape == (186,) and promp.cov.shape == (186, 186)
    mean, std = promp.distribution(demos[0].t)
    demo_mean = np.mean([d.q for d in demos], axis=0)
    assert np.abs(mean - demo_mean).max() < 5e-3
    assert np.all(std >= task.promp.prior_std * 0.5)


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["pi2", "bayes-pi2", "conditioning"])
def test_short_run_lowers_cost_and_via_point_error(task, demos, algorithm):
    result = learn(task, algorithm, seed=0, demos=demos, max_updates=6)
    first, last = result.curve[0], result.curve[-1]
    assert last["cost"] < first["cost"]
    assert last["via_point_error"] < first["via_point_error"]
    assert result.final.cost.total == pytest.approx(last["cost"])
    if algorithm == "conditioning":
        assert len(result.curve) == 2 and result.n_rollouts == 0
    else:
        assert last["update"] == 6 and result.n_rollouts == 6 * task.learner.n_rollouts


@pytest.mark.slow
def test_same_seed_same_weights_other_seed_other_weights(task, demos):
    a = learn(task, "bayes-pi2", seed=3, demos=demos, max_updates=2)
    b = learn(task, "bayes-pi2", seed=3, demos=demos, max_updates=2)
    c = learn(task, "bayes-pi2", seed=4, demos=demos, max_updates=2)
    assert np.array_equal(a.weights, b.weights)
    assert not np.array_equal(a.weights, c.weights)


@pytest.mark.slow
def test_bayes_pi2_beats_pi2_on_5_1_in_few_updates(task, demos):
    """The paper's claim in its weakest form, at one seed: after 15 updates Bayesian-PI2
    is closer to the via-point than PI2 (benchmarks/learning.py measures it over seeds)."""
    pi2 = learn(task, "pi2", seed=0, demos=demos, max_updates=15)
    bayes = learn(task, "bayes-pi2", seed=0, demos=demos, max_updates=15)
    assert bayes.curve[-1]["via_point_error"] < pi2.curve[-1]["via_point_error"]


@pytest.mark.slow
def test_cli_learn_writes_a_documented_run_folder(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", str(TASK_5_1), "--algorithm", "pi2",
         "--seed", "1", "--updates", "3", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "checkpoint.json", "curve.csv", "demos.npz", "recording.rrd", "result.npz", "run.json", "task.toml"]
    meta, arrays = read_run(out)
    assert meta["status"] == "finished" and meta["algorithm"] == "pi2" and meta["seed"] == 1
    assert meta["updates"] == 3 and meta["rollouts"] == 30
    assert meta["task_digest"] == load_task(TASK_5_1).digest()
    curve = read_curve(out)
    assert set(curve) == set(CURVE_COLUMNS) and curve["update"].tolist() == [0, 1, 2, 3]
    assert curve["cost"][-1] == pytest.approx(meta["final"]["cost"])
    assert arrays["weights"].shape == (186,) and arrays["q"].shape == (376, 6)
    assert arrays["flange_position"].shape == (376, 3) and arrays["via_flange_position"].shape == (1, 3)
    assert (out / "task.toml").read_text() == TASK_5_1.read_text()


@pytest.mark.slow
def test_cli_reports_a_bad_task_file_clearly(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TASK_5_1.read_text().replace("sigma = 0.05", "sigma = -0.05"))
    proc = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", str(bad), "--out", str(tmp_path / "run")],
        capture_output=True, text=True,
    )
    assert proc.returncode == 2
    assert "learner.sigma" in proc.stderr and "bad.toml" in proc.stderr
    assert not (tmp_path / "run").exists()
