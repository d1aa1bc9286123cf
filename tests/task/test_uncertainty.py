"""A task's [uncertainty] (skillbus.task.uncertainty) and the ensemble learning on it (skillbus.learn.ensemble)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillbus.errors import UsageError
from skillbus.learn.ensemble import combine, ensemble_rollout, rank
from skillbus.learn.rollout import rollout
from skillbus.robot.profiles import SimConfig
from skillbus.task.spec import TaskError, parse_task

ROOT = Path(__file__).resolve().parents[2]
BASE = (ROOT / "tasks" / "paper_5_1.toml").read_text()
TABLE = """
[uncertainty]
arms = 3
seed = 7
objective = "cvar"
alpha = 0.5
servo_lag = [-3.0, 3.0]
command_delay_cycles = [1, 2]
payload_mass = [0.0, 2.0]
friction_scale = [0.5, 2.0]
friction_compensation = [0.8, 1.0]
"""


def task_with(table: str = TABLE, profile: str = "ur5-cb3"):
    return parse_task(BASE + table, profile=profile)


def test_the_table_is_parsed_kept_in_the_digest_and_drawn_within_its_ranges():
    task = task_with()
    u = task.uncertainty
    assert (u.arms, u.seed, u.objective, u.alpha, u.correction, u.worst_share) == (3, 7, "cvar", 0.5, "minimax", 2)
    nominal = parse_task(BASE, profile="ur5-cb3")
    assert nominal.uncertainty is None and nominal.arms == ()
    assert "uncertainty" not in nominal.to_dict()  # a task without the table keeps its digest
    assert task.digest() != nominal.digest()
    assert task_with(TABLE.replace("seed = 7", "seed = 8")).digest() != task.digest()
    assert task.to_dict()["uncertainty"]["servo_lag"] == [-3.0, 3.0]
    arms = task.arms
    assert len(arms) == 3 and all(isinstance(a, SimConfig) for a in arms)
    assert len(set(arms)) == 3  # three different arms
    for a in arms:
        assert -3e-3 <= a.servo_lag - a.command_delay_cycles * a.control_dt - (
            task.sim.servo_lag - task.sim.command_delay_cycles * task.sim.control_dt) <= 3e-3
        assert a.command_delay_cycles in (1, 2) and 0 <= a.payload_mass <= 2
        assert 0.8 <= a.friction_compensation <= 1.0
        scale = a.viscous_friction[0] / task.sim.viscous_friction[0]
        assert 0.5 <= scale <= 2.0
        np.testing.assert_allclose(np.array(a.coulomb_friction) / np.array(task.sim.coulomb_friction), scale)
        assert a.profile == "ur5-cb3" and a.control_rate == task.sim.control_rate  # the rest is the profile's
    assert task.on_arm(arms[0]).sim == arms[0] and task.on_arm(arms[0]).uncertainty is None
    # Another seed, another size: held-out arms (for a transfer report).
    held = task.uncertainty.draw(task.sim, arms=5, seed=99)
    assert len(held) == 5 and not set(held) & set(arms)
    corners = task.uncertainty.corners_of(task.sim)
    assert len(corners) == 32  # five parameters, each at its two ends
    assert {c.payload_mass for c in corners} == {0.0, 2.0}


def test_the_ensemble_drawn_is_identical_in_every_process():
    code = ("import skillbus; from pathlib import Path; from skillbus.task.spec import parse_task; "
            f"t = parse_task(Path({str(ROOT / 'tasks' / 'paper_5_1.toml')!r}).read_text() + {TABLE!r}, "
            "profile='ur5-cb3'); "
            "print(repr([sorted((k, v.hex() if isinstance(v, float) else repr(v)) for k, v in a.__dict__.items()) "
            "for a in t.arms]))")
    here = repr([sorted((k, v.hex() if isinstance(v, float) else repr(v)) for k, v in a.__dict__.items())
                 for a in task_with().arms])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == here


@pytest.mark.parametrize(("table", "message"), [
    ("[uncertainty]\nservo_lag = [-1.0, 1.0]\nlag = [0, 1]\n", "unknown key 'uncertainty.lag'"),
    ("[uncertainty]\npayload_mass = [2.0, 1.0]\n", "uncertainty.payload_mass is [2, 1]: an empty range"),
    ("[uncertainty]\npayload_mass = [-0.5, 1.0]\n", "outside the valid range [0, 10] (a mass is >= 0)"),
    ("[uncertainty]\nfriction_scale = [-1.0, 1.0]\n", "a scale of the friction is >= 0"),
    ("[uncertainty]\nservo_lookahead_time = [0.01, 0.05]\n", "outside servoj's range [0.03, 0.2]"),
    ("[uncertainty]\nservo_gain = [50, 500]\n", "outside servoj's range [100, 2000]"),
    ("[uncertainty]\ncommand_delay_cycles = [1.5, 2]\n", "expected two integers"),
    ("[uncertainty]\npayload_mass = 1.0\n", "expected a range [low, high]"),
    ("[uncertainty]\narms = 0\npayload_mass = [0, 1]\n", "uncertainty.arms is 0, expected an integer in [1, 64]"),
    ("[uncertainty]\nobjective = \"median\"\npayload_mass = [0, 1]\n", "expected one of: mean, cvar, worst"),
    ("[uncertainty]\nalpha = 0.5\npayload_mass = [0, 1]\n", "alpha applies to objective 'cvar'"),
    ("[uncertainty]\nobjective = \"cvar\"\nalpha = 0\npayload_mass = [0, 1]\n", "expected a share in (0, 1]"),
    ("[uncertainty]\narms = 4\n", "declares no parameter"),
    # -30 ms through the look-ahead filter of 26.5 ms: a negative time constant.
    ("[uncertainty]\nservo_lag = [-30.0, 0.0]\n", "sim.servo_lag_per_lookahead is"),
    # The profile's 0.4 ms minus 1 ms: a joint loop ahead of its target.
    ("[uncertainty]\ntracking_lag = [-1.0, 1.0]\n", "sim.tracking_lag is"),
    ("[uncertainty]\npayload_declared_error = [0.3, -0.3]\n", "an empty range"),
])
def test_bad_tables_are_refused_with_what_was_expected(table, message):
    with pytest.raises(TaskError) as err:
        task_with(table)
    assert message in str(err.value), str(err.value)


def test_the_later_parameters_keep_the_earlier_draws_and_act_as_documented():
    """tracking_lag and payload_declared_error are drawn after the first block of columns:
    adding them to a table leaves its other parameters' arms as they were."""
    task = task_with()
    extra = task_with(TABLE + "tracking_lag = [0.0, 1.5]\npayload_declared_error = [-0.2, 0.2]\n")
    for before, after in zip(task.arms, extra.arms, strict=True):
        assert (after.servo_lag, after.payload_mass, after.viscous_friction, after.friction_compensation) == (
            before.servo_lag, before.payload_mass, before.viscous_friction, before.friction_compensation)
        assert before.payload_declared_mass == task.sim.payload_declared_mass == 1.0  # fixed without the key
        assert before.tracking_lag == task.sim.tracking_lag
        assert 0.0 <= after.tracking_lag - task.sim.tracking_lag <= 1.5e-3
        # The controller declares the arm's own payload, to within the error (never below 0).
        assert after.payload_declared_mass == max(0.0, after.payload_mass + (
            after.payload_declared_mass - after.payload_mass))
        assert -0.2 - 1e-12 <= after.payload_declared_mass - after.payload_mass <= 0.2 + 1e-12 \
            or after.payload_declared_mass == 0.0
    small = task_with("[uncertainty]\npayload_mass = [0.0, 2.0]\ntracking_lag = [0.0, 1.5]\n"
                      "payload_declared_error = [-0.2, 0.2]\n")
    corners = small.uncertainty.corners_of(small.sim)
    assert len(corners) == 8
    assert {c.payload_declared_mass for c in corners} == {0.0, 0.2, 1.8, 2.2}
    assert {round(1e3 * (c.tracking_lag - small.sim.tracking_lag), 9) for c in corners} == {0.0, 1.5}
    assert any("payload_declared_error" in line and "drawn" in line for line in extra.uncertainty.describe(extra.sim))


def test_the_ideal_profile_has_no_uncertainty():
    with pytest.raises(TaskError, match="uncertainty applies to the UR profiles"):
        task_with("[uncertainty]\npayload_mass = [0, 1]\n", profile="ideal")


def test_a_candidate_on_the_ensemble_is_its_arms_combined_by_the_objective():
    task = task_with("[uncertainty]\narms = 3\nseed = 2\nobjective = \"mean\"\nservo_lag = [-3.0, 3.0]\n"
                     "payload_mass = [0.0, 2.0]\n")
    from skillbus.learn.loop import imitate, task_demos

    weights = imitate(task, task_demos(task)).mean
    arms = [rollout(task.on_arm(a), weights) for a in task.arms]
    r = ensemble_rollout(task, weights)
    assert len(r.arms) == 3
    for got, want in zip(r.arms, arms, strict=True):  # each arm's roll-out, bit for bit
        assert np.array_equal(got.cost.per_step, want.cost.per_step)
    assert np.array_equal(r.cost.per_step, np.mean(np.stack([a.cost.per_step for a in arms]), axis=0))
    errors = np.stack([a.cost.via_point_error for a in arms])
    assert np.array_equal(r.cost.via_point_error, errors.mean(axis=0))  # the mean correction
    assert r.cost.max_via_point_error == max(a.cost.max_via_point_error for a in arms)  # the curve sees the worst
    # worst / cvar: the highest-cost arm alone; minimax: the middle of the arms' errors.
    worst = task_with("[uncertainty]\narms = 3\nseed = 2\nobjective = \"worst\"\nservo_lag = [-3.0, 3.0]\n"
                      "payload_mass = [0.0, 2.0]\n")
    w = combine(worst, arms)
    head = max(range(3), key=lambda i: arms[i].cost.total)
    assert rank(worst, arms)[0] == head
    assert np.array_equal(w.cost.per_step, arms[head].cost.per_step)
    assert np.array_equal(w.cost.via_point_error, 0.5 * (errors.max(axis=0) + errors.min(axis=0)))
    with pytest.raises(ValueError, match="2 arm results for task 'paper_5_1', expected its 3 arms"):
        combine(worst, arms[:2])


def test_a_stopped_or_missing_arm_ranks_worst_whatever_its_cost():
    task = task_with("[uncertainty]\narms = 3\nobjective = \"worst\"\npayload_mass = [0.0, 2.0]\n")
    from skillbus.learn.rollout import RolloutResult
    from skillbus.robot.profiles import ProtectiveStop
    from skillbus.task.costs import CostResult

    def result(total: float, error: float, stop: bool = False) -> RolloutResult:
        cost = CostResult(per_step=np.full(task.n_steps, total / task.n_steps), parts={"smoothness": total},
                          via_point_error=np.full((1, 6), error))
        return RolloutResult(cost, 0.0, stop=ProtectiveStop("floor contact", 5, 0.04) if stop else None)

    cheap_miss, costly_pass, stopped = result(1.0, 5e-3), result(100.0, 1e-4), result(0.5, 1e-4, stop=True)
    assert rank(task, [cheap_miss, costly_pass, stopped]) == [2, 0, 1]
    combined = combine(task, [cheap_miss, costly_pass, stopped])
    assert combined.stop is not None and combined.cost.total == 0.5


def test_ensemble_learning_is_bit_identical_run_to_run():
    from skillbus.learn.loop import learn

    task = task_with("[uncertainty]\narms = 2\nseed = 3\nobjective = \"mean\"\nservo_lag = [-2.0, 2.0]\n")
    a = learn(task, "ilc", 0, max_updates=2)
    b = learn(task, "ilc", 0, max_updates=2)
    assert np.array_equal(a.weights, b.weights)
    assert [row["via_point_error"] for row in a.curve] == [row["via_point_error"] for row in b.curve]
    assert len(a.final.arms) == 2


def test_transfer_reports_a_runs_skill_on_held_out_arms_and_records_it(tmp_path):
    import json

    from skillbus.runs.folder import RunFolder
    from skillbus.runs.transfer import HELD_OUT_SEED_OFFSET, format_transfer, transfer

    run = tmp_path / "run"
    learn = subprocess.run([sys.executable, "-m", "skillbus.cli", "learn", str(ROOT / "tasks" / "paper_5_1.toml"),
                            "--profile", "ur5-cb3", "--algorithm", "ilc", "--updates", "1", "--no-rerun", "--no-progress",
                            "--out", str(run)], capture_output=True, text=True, timeout=300)
    assert learn.returncode == 0, learn.stderr
    arms_from = tmp_path / "arms.toml"
    arms_from.write_text(BASE + "[uncertainty]\narms = 4\nseed = 5\nservo_lag = [-3.0, 3.0]\n")
    report = transfer(run, arms=2, uncertainty_from=arms_from)
    assert json.loads((run / "run.json").read_text())["transfer"] == json.loads(json.dumps(report))
    assert (report["seed"], report["drawn"], report["corners"]) == (5 + HELD_OUT_SEED_OFFSET, 2, 2)
    final = next(p for p in report["policies"] if p["policy"] == "final")
    # The same numbers as rolling the final weights out on those arms here.
    task = parse_task(BASE + "[uncertainty]\narms = 4\nseed = 5\nservo_lag = [-3.0, 3.0]\n", profile="ur5-cb3")
    held = list(task.uncertainty.draw(task.sim, arms=2, seed=report["seed"])) + list(task.uncertainty.corners_of(task.sim))
    weights = RunFolder(run).read_result()["weights"]
    errors = [rollout(task.on_arm(a), weights).cost.max_via_point_error for a in held]
    assert final["worst"] == max(errors) and final["median"] == float(np.median(errors))
    assert final["arms"] == 4 and "final" in format_transfer(run, report)
    with pytest.raises(Exception, match="has no \\[uncertainty\\] table"):
        transfer(run)


def test_corners_join_the_ensemble_when_asked():
    task = task_with("[uncertainty]\narms = 3\ncorners = true\nservo_lag = [-3.0, 3.0]\npayload_mass = [0.0, 2.0]\n"
                     "command_delay_cycles = [1, 1]\n")  # a point range has no corners
    u = task.uncertainty
    assert (u.n_corners, u.size, len(task.arms)) == (4, 7, 7)
    assert task.arms[:3] == u.draw(task.sim) and task.arms[3:] == u.corners_of(task.sim)
    assert task.to_dict()["uncertainty"]["corners"] is True
    assert "corners" not in task_with().to_dict()["uncertainty"]  # off: the table's digest as without the key
    with pytest.raises(TaskError, match="make 72 arms, more than 64"):
        task_with("[uncertainty]\narms = 8\ncorners = true\nservo_lag = [-1.0, 1.0]\npayload_mass = [0.0, 2.0]\n"
                  "friction_scale = [0.5, 2.0]\nfriction_compensation = [0.8, 1.0]\npayload_com_z = [0.0, 0.1]\n"
                  "servo_bandwidth = [20.0, 30.0]\n")


ROBUST = BASE.replace("[learner]", "[learner]\nilc_speed_scales = [1.0, 0.5, 0.3]\nilc_steps_per_scale = 2\n") + """
[uncertainty]
arms = 2
seed = 4
objective = "worst"
corners = true
servo_lag = [-3.0, 3.0]
"""


def test_ilc_with_passage_speeds_resumes_bit_identically():
    from skillbus.learn.loop import learn

    task = parse_task(ROBUST, profile="ur5-cb3")
    checkpoints: list[dict] = []
    full = learn(task, "ilc", 0, max_updates=5, on_checkpoint=checkpoints.append)
    assert full.curve[-1]["update"] >= 3
    resumed = learn(task, "ilc", 0, max_updates=5, resume=checkpoints[3])
    assert np.array_equal(resumed.weights, full.weights)
    assert "passage" in checkpoints[3]["learner"]


def test_bad_passage_speeds_are_refused():
    for scales, message in (("[0.5, 1.0]", "fastest first"), ("[1.5]", "fractions in (0, 1]"), ("0.5", "a list")):
        with pytest.raises(TaskError, match=re.escape(message)):
            parse_task(BASE.replace("[learner]", f"[learner]\nilc_speed_scales = {scales}\n"), profile="ur5-cb3")


def test_ensemble_ilc_beats_nominal_ilc_on_held_out_arms():
    from skillbus.learn.loop import learn

    nominal = learn(parse_task(BASE, profile="ur5-cb3"), "ilc", 0, max_updates=4)
    task = parse_task(ROBUST, profile="ur5-cb3")
    robust = learn(task, "ilc", 0, max_updates=8)
    held = list(task.uncertainty.draw(task.sim, arms=4, seed=99)) + list(task.uncertainty.corners_of(task.sim))

    def worst(weights) -> float:
        return max(rollout(task.on_arm(a), weights).cost.max_via_point_error for a in held)

    nominal_worst, robust_worst = worst(nominal.weights), worst(robust.weights)
    assert robust_worst < 0.8 * nominal_worst, (robust_worst, nominal_worst)


PER_JOINT = BASE.replace("[learner]", "[learner]\nilc_passage = \"per-joint\"\n") + ROBUST[ROBUST.index("\n[uncertainty]"):]


def test_the_per_joint_passage_slows_only_the_joints_whose_spread_misses():
    """ILC's per-joint rule (skillbus.learn.ilc.ILC, "Per-joint passage") on given spreads."""
    from skillbus.learn.ilc import ILC, PASSAGE_GOAL
    from skillbus.learn.loop import imitate, task_demos

    task = parse_task(PER_JOINT, profile="ur5-cb3")
    learner = ILC(imitate(task, task_demos(task)), task.via_points, task.time_grid(), task.learner,
                  np.random.default_rng(0))
    tol, goal = task.learner.tolerance, PASSAGE_GOAL * task.learner.tolerance
    costs, errors = np.zeros((1, task.n_steps)), np.zeros((1, 1, 6))

    def step(spread):
        learner.ask()
        learner.tell(costs, errors, via_point_spreads=np.array(spread, dtype=float).reshape(1, 1, 6))
        return learner.joint_scales.copy()

    # Joints 0-3 within the goal keep their speed; 4 is slowed as if all its spread were speed.
    s = step([0.5 * tol, goal, 0.0, 0.1 * tol, 2 * goal, 1.5 * goal])
    np.testing.assert_allclose(s, [1, 1, 1, 1, 0.5, 1 / 1.5])
    # Then the secant through its two points: joint 4's spread is half speed, half not.
    s = step([0.5 * tol, goal, 0.0, 0.1 * tol, 1.2 * goal, 1.5 * goal])
    np.testing.assert_allclose(s[4], 0.5 - 0.2 / (0.8 / 0.5))  # slope 0.8 goal per 0.5 of scale
    assert s[5] == 1.0 and learner.joint_frozen[5]  # slower did not shrink it: back to full speed, for good
    # A resumed learner continues with the same passage, bit for bit.
    again = ILC(learner.promp, task.via_points, task.time_grid(), task.learner, np.random.default_rng(0))
    again.restore(learner.state())
    assert np.array_equal(again.ask(), learner.ask())
    # A tolerance of 0 gives the rule nothing to aim at.
    with pytest.raises(UsageError, match="expected a tolerance > 0"):
        ILC(learner.promp, task.via_points, task.time_grid(),
            parse_task(PER_JOINT.replace("[learner]", "[learner]\ntolerance = 0.0"), profile="ur5-cb3").learner,
            np.random.default_rng(0))


def test_per_joint_ilc_resumes_bit_identically_and_beats_nominal_ilc_on_held_out_arms():
    from skillbus.learn.loop import learn

    task = parse_task(PER_JOINT, profile="ur5-cb3")
    checkpoints: list[dict] = []
    robust = learn(task, "ilc", 0, max_updates=6, on_checkpoint=checkpoints.append)
    scales = np.array(checkpoints[-1]["learner"]["passage_joints"]["scales"])
    assert np.all(scales <= 1.0) and np.any(scales < 1.0), scales  # the lag's spread made it slow down
    resumed = learn(task, "ilc", 0, max_updates=6, resume=checkpoints[2])
    assert np.array_equal(resumed.weights, robust.weights)
    nominal = learn(parse_task(BASE, profile="ur5-cb3"), "ilc", 0, max_updates=4)
    held = list(task.uncertainty.draw(task.sim, arms=4, seed=99)) + list(task.uncertainty.corners_of(task.sim))

    def worst(weights) -> float:
        return max(rollout(task.on_arm(a), weights).cost.max_via_point_error for a in held)

    assert worst(robust.weights) < 0.8 * worst(nominal.weights)


def test_bad_passage_modes_are_refused():
    for extra, message in (('ilc_passage = "fast"', "expected one of: positions, uniform, per-joint"),
                           ('ilc_passage = "uniform"', "ilc_speed_scales is empty"),
                           ('ilc_passage = "per-joint"\nilc_speed_scales = [1.0, 0.5]', "one or the other")):
        with pytest.raises(TaskError, match=re.escape(message)):
            parse_task(BASE.replace("[learner]", f"[learner]\n{extra}\n"), profile="ur5-cb3")


@pytest.mark.parametrize("algorithm", ["pi2", "bayes-pi2", "cma-es", "pibb"])
def test_every_learner_learns_the_ensemble_objective(algorithm):
    from skillbus.learn.loop import learn

    task = parse_task(BASE.replace("n_rollouts = 10", "n_rollouts = 3") + "[uncertainty]\narms = 2\nseed = 6\n"
                      "objective = \"cvar\"\nalpha = 0.5\nservo_lag = [-2.0, 2.0]\n", profile="ur5-cb3")
    a = learn(task, algorithm, 0, max_updates=1)
    assert len(a.final.arms) == 2 and a.curve[-1]["rollouts"] == 3  # candidates; each rolled out on both arms
    # The curve's cost is the objective's: the worst-ranked of the two arms (cvar with alpha 0.5 of 2).
    assert a.final.cost.total == a.final.arms[rank(task, a.final.arms)[0]].cost.total
    b = learn(task, algorithm, 0, max_updates=1)
    assert np.array_equal(a.weights, b.weights)
