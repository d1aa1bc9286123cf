"""`skillbus check` in the library (skillbus.learn.check): each rule finds what it is for.

Every pose is checked on the real PyBullet model of the UR5; each case changes one thing
in the paper's task and expects exactly that problem.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skillbus.cli import main
from skillbus.learn.check import check_task, velocity_limits
from skillbus.robot.model import JOINT_NAMES, joint_limits
from skillbus.task.spec import parse_task

ROOT = Path(__file__).resolve().parents[2]
SOURCE = (ROOT / "tasks" / "paper_5_1.toml").read_text()
VIA = "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]"


def _task(text: str, profile: str | None = None):
    return parse_task(text, origin="test", profile=profile)


def _with_via(q: str) -> str:
    assert VIA in SOURCE
    return SOURCE.replace(VIA, f"q = {q}")


def test_the_paper_task_has_no_problem():
    report = check_task(_task(SOURCE))
    assert report.problems == 0
    assert [p.name for p in report.poses] == ["start", "via-point 0", "goal"]
    assert [p.time for p in report.poses] == [0.0, 1.5, 3.0]
    assert [(leg.start, leg.end) for leg in report.legs] == [("start", "via-point 0"), ("via-point 0", "goal")]
    assert all(p.ok for p in report.poses) and all(leg.ok for leg in report.legs)
    assert len(report.lines()) == 5 and report.lines()[0].startswith("start ")
    # The flange of the start pose is where the model puts it (above the base plane).
    assert report.poses[0].flange.shape == (3,) and report.poses[0].flange[2] > 0


@pytest.mark.parametrize("q, note", [
    ("[0.8, -1.14, 3.3, -1.0, -0.18, -0.02]", "outside the joint limits"),
    ("[0.8, 0.6, 0.3, -1.0, -0.18, -0.02]", "below the base plane"),
    ("[0.8, -1.14, 2.9, -1.0, -0.18, -0.02]", "self-collision"),
], ids=["joint-limits", "base-plane", "self-collision"])
def test_a_bad_via_point_is_one_problem_named_on_its_pose(q, note):
    report = check_task(_task(_with_via(q)))
    assert report.problems == 1
    start, via, goal = report.poses
    assert start.ok and goal.ok and not via.ok
    assert any(note in n for n in via.notes), via.notes
    assert note in via.describe()


def test_a_leg_too_fast_for_the_arm_is_a_problem():
    fast = SOURCE.replace("duration = 3.0", "duration = 0.4").replace("time = 1.5", "time = 0.2")
    report = check_task(_task(fast))
    assert all(p.ok for p in report.poses)
    first = report.legs[0]
    q0, q1 = report.poses[0].q, report.poses[1].q
    speed, limit = np.abs(q1 - q0) / 0.2, velocity_limits(report.task)
    worst = int(np.argmax(speed / limit))
    assert first.joint == JOINT_NAMES[worst] and first.speed == pytest.approx(speed[worst])
    assert first.limit == limit[worst] and first.speed > first.limit
    assert not first.ok and "exceeds the velocity limit" in first.describe()
    assert report.problems == sum(not leg.ok for leg in report.legs) >= 1


def test_a_ur_profile_checks_against_the_controllers_speed_limit():
    urdf = np.asarray(joint_limits()["velocity"], dtype=float)
    assert np.array_equal(velocity_limits(_task(SOURCE)), urdf)
    cb3 = _task(SOURCE, profile="ur5-cb3")
    limit = velocity_limits(cb3)
    assert np.all(limit <= urdf) and np.all(limit == np.minimum(urdf, cb3.sim.max_joint_speed))
    assert np.any(limit < urdf)  # 180 deg/s, below the URDF's 3.15 rad/s
    assert all(leg.limit == pytest.approx(limit.min()) for leg in check_task(cb3).legs)


def test_the_cli_prints_the_report_and_strict_fails_on_a_problem(tmp_path, capsys):
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(SOURCE)
    bad.write_text(_with_via("[0.8, 0.6, 0.3, -1.0, -0.18, -0.02]"))
    assert main(["check", str(good), "--strict"]) == 0
    out = capsys.readouterr().out
    assert f"task 'paper_5_1' ({good}) is valid" in out and out.rstrip().endswith("0 problem(s) found")
    assert main(["check", str(bad)]) == 0  # a report, not a failure, without --strict
    assert main(["check", str(bad), "--strict"]) == 1
    out = capsys.readouterr().out
    assert "below the base plane" in out and out.rstrip().endswith("1 problem(s) found")
