"""Unit tests of skillbus.demos.fit: do the demonstrations fit the task before imitation?

Mismatched demos are built from the task's own kinesthetic plan (skillbus.demos.formats.demo_plan,
pure numpy) and then moved: a start offset that fades out by the goal, a goal offset that
fades in, time stretched. The fitting case is the simulated demos the learner makes itself.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skillbus.demos.fit import (
    ACCEPT_FLAG,
    DEFAULT_DURATION_REL_TOL,
    DEFAULT_GOAL_TOL,
    DEFAULT_START_TOL,
    MIN_DEMOS,
    RECOMMENDED_DEMOS,
    DemoFitError,
    check_demos_fit,
    require_demos_fit,
)
from skillbus.demos.formats import Demonstration, demo_plan
from skillbus.primitives.promp import BasisFunctions, ProMP, block_basis
from skillbus.robot.model import JOINT_NAMES
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]
SHOULDER_LIFT = JOINT_NAMES.index("shoulder_lift_joint")
ELBOW = JOINT_NAMES.index("elbow_joint")


@pytest.fixture(scope="module")
def task():
    return load_task(ROOT / "tasks" / "paper_5_1.toml")


def planned(task, n_demos: int, seed: int = 0) -> list[Demonstration]:
    """``n_demos`` hand-guided plans of the task's skill: exact start, goal and duration."""
    rng = np.random.default_rng(seed)
    s = task.skill
    demos = []
    for i in range(n_demos):
        t, q, _ = demo_plan(np.array(s.start), np.array(s.goal), s.duration, s.demo_variation, rng)
        demos.append(Demonstration(t=t, q=q, source=f"rec_{i}.csv"))
    return demos


def _phase(demo: Demonstration) -> np.ndarray:
    s = (demo.t - demo.t[0]) / (demo.t[-1] - demo.t[0])
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def moved_start(demo: Demonstration, joint: int, offset: float, source: str | None = None) -> Demonstration:
    """The demo started ``offset`` rad away on ``joint``, the offset gone by its goal."""
    q = demo.q.copy()
    q[:, joint] += offset * (1 - _phase(demo))
    return Demonstration(t=demo.t, q=q, source=source or demo.source)


def moved_goal(demo: Demonstration, joint: int, offset: float) -> Demonstration:
    """The demo ended ``offset`` rad away on ``joint``, its start untouched."""
    q = demo.q.copy()
    q[:, joint] += offset * _phase(demo)
    return Demonstration(t=demo.t, q=q, source=demo.source)


def stretched(demo: Demonstration, factor: float) -> Demonstration:
    return Demonstration(t=demo.t * factor, q=demo.q, source=demo.source)


# ------------------------------------------------------------------- fitting demos
@pytest.fixture(scope="module")
def simulated(task):
    from skillbus.learn.loop import task_demos

    return task_demos(task)


def test_the_learners_simulated_demos_fit_their_task(task, simulated):
    report = check_demos_fit(task, simulated)
    assert report.ok and report.acceptable
    assert report.problems == () and report.warnings == ()
    assert report.n_demos == task.skill.n_demos == 10
    assert report.messages() == []
    assert require_demos_fit(task, simulated) == report
    # With margin: the executed demos start exactly at skill.start and end within a few mrad of the goal.
    assert max(np.abs(d.q[0] - task.skill.start).max() for d in simulated) < DEFAULT_START_TOL / 10
    assert max(np.abs(d.q[-1] - task.skill.goal).max() for d in simulated) < DEFAULT_GOAL_TOL / 10


def test_planned_demos_fit(task):
    assert check_demos_fit(task, planned(task, 10)).ok


# ------------------------------------------------------------------- each mismatch
def test_start_mismatch_names_the_demo_the_joint_and_the_numbers(task):
    demos = planned(task, 10)
    demos[2] = moved_start(demos[2], SHOULDER_LIFT, 1.49, source="rtde_pick.csv")
    report = check_demos_fit(task, demos)
    assert not report.ok and report.acceptable and report.warnings == ()
    (p,) = report.problems
    assert (p.kind, p.demo, p.source, p.joint) == ("start", 2, "rtde_pick.csv", "shoulder_lift_joint")
    assert p.severity == "error"
    assert p.measured == pytest.approx(-0.31) and p.expected == -1.8 and p.tolerance == DEFAULT_START_TOL
    assert p.difference == pytest.approx(1.49)
    assert p.message == (
        "demo 2 ('rtde_pick.csv') starts 1.49 rad from the task's start on shoulder_lift_joint "
        "(-0.310 rad, skill.start -1.800 rad; tolerance 0.01 rad): "
        "record it from skill.start (movej there before recording)"
    )


def test_goal_mismatch(task):
    demos = planned(task, 10)
    demos[4] = moved_goal(demos[4], ELBOW, -0.3)
    (p,) = check_demos_fit(task, demos).problems
    assert (p.kind, p.demo, p.source, p.joint) == ("goal", 4, "rec_4.csv", "elbow_joint")
    assert p.measured == pytest.approx(0.6) and p.expected == 0.9 and p.difference == pytest.approx(0.3)
    assert p.message == (
        "demo 4 ('rec_4.csv') ends 0.3 rad from the task's goal on elbow_joint "
        "(0.600 rad, skill.goal 0.900 rad; tolerance 0.05 rad): "
        "end it at skill.goal, or set skill.goal to where the demos end"
    )


@pytest.mark.parametrize(
    "factor, words",
    [
        (1.5, "lasts 4.5 s, 50% longer than the task's 3 s (skill.duration; tolerance 20%): "
              "the ProMP would play it at 1.50x its recorded speed"),
        (2 / 3, "lasts 2 s, 33% shorter than the task's 3 s (skill.duration; tolerance 20%): "
                "the ProMP would play it at 0.67x its recorded speed"),
    ],
)
def test_duration_mismatch(task, factor, words):
    demos = planned(task, 10)
    demos[7] = stretched(demos[7], factor)
    (p,) = check_demos_fit(task, demos).problems
    assert (p.kind, p.demo, p.source, p.joint) == ("duration", 7, "rec_7.csv", None)
    assert p.measured == pytest.approx(3.0 * factor) and p.expected == 3.0
    assert p.tolerance == DEFAULT_DURATION_REL_TOL
    assert p.message.startswith(f"demo 7 ('rec_7.csv') {words}; trim the still time")


def test_tolerances_are_inclusive_limits(task):
    demos = planned(task, 10)
    inside = [moved_start(demos[0], SHOULDER_LIFT, 0.0099), moved_goal(demos[1], ELBOW, -0.0499),
              stretched(demos[2], 1.199), stretched(demos[3], 0.801)] + demos[4:]
    assert check_demos_fit(task, inside).ok
    outside = [moved_start(demos[0], SHOULDER_LIFT, 0.0101), moved_goal(demos[1], ELBOW, -0.0501),
               stretched(demos[2], 1.201), stretched(demos[3], 0.799)] + demos[4:]
    kinds = [(p.kind, p.demo) for p in check_demos_fit(task, outside).problems]
    assert kinds == [("start", 0), ("goal", 1), ("duration", 2), ("duration", 3)]


def test_custom_tolerances(task):
    demos = planned(task, 10)
    demos[0] = moved_start(demos[0], SHOULDER_LIFT, 0.03)
    assert not check_demos_fit(task, demos).ok
    assert check_demos_fit(task, demos, start_tol=0.05).ok
    for bad in (0, -0.1, float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ValueError, match="start_tol is .*expected a positive number"):
            check_demos_fit(task, demos, start_tol=bad)


@pytest.mark.parametrize("n", [0, 1])
def test_fewer_than_two_demos_is_an_error_never_accepted(task, n):
    demos = planned(task, n)
    report = check_demos_fit(task, demos)
    (p,) = report.problems
    assert (p.kind, p.demo, p.measured, p.expected) == ("too_few_demos", None, n, MIN_DEMOS)
    assert not p.acceptable and not report.acceptable
    have = "no demonstrations" if n == 0 else "1 demonstration"
    assert p.message.startswith(f"{have} of skill 'ur5_sweep', expected at least 2: the ProMP's covariance")
    for accept in (False, True):
        with pytest.raises(DemoFitError) as exc:
            require_demos_fit(task, demos, accept=accept)
        assert str(exc.value).splitlines()[-1] == f"{ACCEPT_FLAG} cannot accept fewer than 2 demonstrations"
        assert exc.value.report == report


@pytest.mark.parametrize("n", [2, 3, RECOMMENDED_DEMOS - 1])
def test_few_demos_is_a_warning(task, n):
    demos = planned(task, n)
    report = require_demos_fit(task, demos)  # does not raise
    assert report.ok and report.problems == ()
    (w,) = report.warnings
    assert (w.kind, w.severity, w.measured, w.expected) == ("few_demos", "warning", n, 7)
    assert w.message.startswith(
        f"only {n} demonstrations of skill 'ur5_sweep': their covariance has rank <= {n - 1} over the 186 ProMP weights"
    )
    assert "promp.prior_std = 0.01 rad" in w.message and "record 7 or more" in w.message
    assert report.messages() == [w.message]
    assert check_demos_fit(task, planned(task, RECOMMENDED_DEMOS)).warnings == ()


def test_few_demos_rank_is_what_the_warning_says(task):
    """The threshold's reason, measured: M demos condition at most M - 1 of a via-point's 6 joints."""
    p, s = task.promp, task.skill
    via_time = task.via_points[0].time
    H = block_basis(BasisFunctions(p.n_basis, s.duration)(np.array([via_time]))[0], len(JOINT_NAMES))
    for m in range(2, RECOMMENDED_DEMOS + 2):
        demos = planned(task, m, seed=m)
        promp = ProMP.from_demos([(d.t, d.q) for d in demos], p.n_basis, s.duration, ridge=p.ridge, prior_std=0.0)
        gram = H.T @ promp.cov @ H  # (6, 6): the demos' covariance of the joints at the via-point
        eig = np.linalg.eigvalsh(gram)
        rank = int((eig > 1e-9 * eig.max()).sum())
        assert rank == min(m - 1, len(JOINT_NAMES)), m
        # The prior fills the missing directions: the regularised covariance has full rank.
        full = H.T @ (promp.cov + p.prior_std**2 * np.eye(promp.cov.shape[0])) @ H
        assert np.linalg.eigvalsh(full).min() > 0.5 * p.prior_std**2 * np.square(H).sum(axis=0).min()


# ------------------------------------------------------------ accepting and raising
@pytest.mark.parametrize(
    "move",
    [lambda d: moved_start(d, SHOULDER_LIFT, 0.2), lambda d: moved_goal(d, ELBOW, 0.2), lambda d: stretched(d, 2.0)],
    ids=["start", "goal", "duration"],
)
def test_accept_lets_each_mismatch_through(task, move):
    demos = planned(task, 10)
    demos[5] = move(demos[5])
    with pytest.raises(DemoFitError) as exc:
        require_demos_fit(task, demos)
    assert isinstance(exc.value, ValueError)
    lines = str(exc.value).splitlines()
    assert lines[0] == "1 problem with the 10 demonstrations of skill 'ur5_sweep' for task 'paper_5_1':"
    assert lines[1].startswith("  demo 5 ('rec_5.csv') ")
    assert lines[-1] == f"pass {ACCEPT_FLAG} to learn from them anyway"
    report = require_demos_fit(task, demos, accept=True)
    assert report == exc.value.report and len(report.problems) == 1
    assert report.messages() == [lines[1].strip()]


def test_three_foreign_recordings_list_every_problem(task):
    """The measured incident: three UR recordings of another start, goal and duration."""
    demos = planned(task, 3, seed=4)
    names = ["rtde_pick.csv", "rtde_place.csv", "rtde_wave.csv"]
    foreign = []
    for i, (d, name) in enumerate(zip(demos, names, strict=True)):
        d = moved_start(d, SHOULDER_LIFT, 1.49 - 0.1 * i, source=name)
        d = moved_goal(d, ELBOW, 0.4 + 0.1 * i)
        foreign.append(stretched(d, 1.6))
    report = check_demos_fit(task, foreign)
    assert [(p.demo, p.kind) for p in report.problems] == [
        (i, kind) for i in range(3) for kind in ("start", "goal", "duration")
    ]
    assert [w.kind for w in report.warnings] == ["few_demos"]
    with pytest.raises(DemoFitError) as exc:
        require_demos_fit(task, foreign)
    lines = str(exc.value).splitlines()
    assert lines[0] == "9 problems with the 3 demonstrations of skill 'ur5_sweep' for task 'paper_5_1':"
    assert lines[1:10] == [f"  {p.message}" for p in report.problems]
    assert lines[1].startswith("  demo 0 ('rtde_pick.csv') starts 1.49 rad from the task's start on shoulder_lift")
    assert lines[5].startswith("  demo 1 ('rtde_place.csv') ends 0.5 rad from the task's goal on elbow_joint")
    assert lines[9].startswith("  demo 2 ('rtde_wave.csv') lasts 4.8 s, 60% longer than the task's 3 s")
    assert lines[10].startswith("  warning: only 3 demonstrations of skill 'ur5_sweep'")
    assert lines[11] == f"pass {ACCEPT_FLAG} to learn from them anyway"
    accepted = require_demos_fit(task, foreign, accept=True)
    assert accepted == report and len(accepted.messages()) == 10


def test_too_few_with_other_problems_is_still_refused(task):
    demo = moved_start(planned(task, 1)[0], SHOULDER_LIFT, 0.5)
    with pytest.raises(DemoFitError) as exc:
        require_demos_fit(task, [demo], accept=True)
    kinds = [p.kind for p in exc.value.report.problems]
    assert kinds == ["too_few_demos", "start"]
    assert str(exc.value).splitlines()[-1] == f"{ACCEPT_FLAG} cannot accept fewer than 2 demonstrations"


def test_unusable_demos_raise(task):
    demos = planned(task, 3)
    q = demos[1].q.copy()
    q[10, 3] = np.nan
    bad = demos[:1] + [Demonstration(t=demos[1].t, q=q, source="nan.csv")]
    with pytest.raises(ValueError, match=r"demo 1 \('nan.csv'\) has NaN or inf samples"):
        check_demos_fit(task, bad)
    empty = Demonstration(t=np.zeros(0), q=np.zeros((0, 6)), source="empty.csv")
    with pytest.raises(ValueError, match=r"demo 0 \('empty.csv'\) has no samples"):
        check_demos_fit(task, [empty, demos[0]])


def test_joint_names_need_no_simulator():
    import subprocess
    import sys

    code = "import sys, skillbus.demos.fit; assert 'pybullet' not in sys.modules, 'pybullet imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
