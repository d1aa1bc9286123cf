"""Cartesian via-points: parsing, the ProMP-most-likely IK, the solved task file, and a
Cartesian task learned on the bus, killed and resumed (skillbus.task.cartesian)."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from skillbus.learn.loop import imitate, learn, task_demos
from skillbus.learn.rollout import rollout
from skillbus.runs.folder import read_curve, read_run
from skillbus.task.cartesian import (
    POSITION_TOLERANCE,
    CartesianError,
    Kinematics,
    _demo_at,
    _joint_distribution,
    resolve_task,
    resolved_source,
    solve_via_point,
)
from skillbus.task.spec import CartesianTarget, TaskError, load_task, parse_task

from ..conftest import ROOT, wait_for

JOINT_TASK = ROOT / "tasks" / "paper_5_1.toml"
CARTESIAN_TASK = ROOT / "tasks" / "paper_5_1_cartesian.toml"


def _with_via_point(table: str) -> str:
    text = JOINT_TASK.read_text()
    start = text.index("[[via_points]]")
    end = text.index("[cost]")
    return text[:start] + table + "\n" + text[end:]


@pytest.fixture(scope="module")
def promp_5_1():
    task = load_task(JOINT_TASK)
    demos = task_demos(task)
    return task, demos, imitate(task, demos)


# ------------------------------------------------------------------------ parsing
def test_joint_tasks_keep_their_digests():
    # Pinned before Cartesian via-points existed: runs, resumes and workers identify tasks by them.
    assert load_task(JOINT_TASK).digest().startswith("73816f0a642c3a43")
    assert load_task(ROOT / "tasks" / "paper_5_2.toml").digest().startswith("6c1fe537683db126")


@pytest.mark.parametrize("table, message", [
    ("[[via_points]]\ntime = 1.5\nstd = 1e-4\n", "neither 'q'"),
    ("[[via_points]]\ntime = 1.5\nposition = [307, 589, 384]\n", "millimetres?"),
    ("[[via_points]]\ntime = 1.5\nposition = [0.3, 0.5]\n", "expected a list of 3 numbers"),
    ("[[via_points]]\ntime = 1.5\nposition = [0.3, 0.5, 0.4]\nrotvec = [90, 0, 0]\n", "degrees?"),
    ("[[via_points]]\ntime = 1.5\nposition = [0.3, 0.5, 0.4]\nframe = \"world\"\n", "base_link, base"),
    ("[[via_points]]\ntime = 1.5\nq = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]\nrotvec = [0, 0, 0]\n",
     "no position"),
])
def test_bad_cartesian_via_points_are_refused_by_name(table, message):
    with pytest.raises(TaskError, match="via_points\\[0\\]") as err:
        parse_task(_with_via_point(table), origin="t.toml")
    assert message in str(err.value)


def test_bad_tcp_offset_is_refused():
    text = _with_via_point("[[via_points]]\ntime = 1.5\nposition = [0.3, 0.5, 0.4]\n") + "\n[tool]\ntcp_offset = [0, 0, 150]\n"
    with pytest.raises(TaskError, match="tool.tcp_offset .*millimetres"):
        parse_task(text)


def test_an_unsolved_cartesian_task_is_refused_where_it_would_be_costed():
    task = load_task(CARTESIAN_TASK)
    assert task.has_cartesian and not task.resolved
    weights = np.repeat(np.array(task.skill.start), task.promp.n_basis)
    with pytest.raises(TaskError, match="not solved to joints"):
        rollout(task, weights)
    with pytest.raises(TaskError, match="not solved to joints"):
        learn(task, "conditioning", 0)


def test_ur_base_frame_is_base_link_turned_by_pi_about_z():
    rotvec = (0.3, -1.1, 0.4)
    link = CartesianTarget((0.1, 0.2, 0.3), rotvec, "base_link").in_base_link()
    base = CartesianTarget((0.1, 0.2, 0.3), rotvec, "base").in_base_link()
    assert np.allclose(base[0], [-0.1, -0.2, 0.3])
    assert np.allclose(link[1], Rotation.from_rotvec(rotvec).as_matrix(), atol=1e-12)
    assert np.allclose(base[1], Rotation.from_euler("z", np.pi).as_matrix() @ link[1], atol=1e-12)


# --------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.02, -0.03, 0.12)])
def test_tool_jacobian_matches_finite_differences(offset):
    q = np.array([0.8, -1.14, 1.2, -1.0, -0.18, -0.02])
    with Kinematics(offset) as kin:
        lin, ang = kin.jacobian(q)
        eps = 1e-4
        fd_lin, fd_ang = np.empty((3, 6)), np.empty((3, 6))
        for k in range(6):
            up, down = q.copy(), q.copy()
            up[k] += eps
            down[k] -= eps
            fd_lin[:, k] = (kin.pose(up)[0] - kin.pose(down)[0]) / (2 * eps)
            fd_ang[:, k] = Rotation.from_matrix(kin.pose(up)[1] @ kin.pose(down)[1].T).as_rotvec() / (2 * eps)
        # FK is float32-precise in PyBullet (6e-8 m): finite differences carry ~1e-3 of noise.
        assert np.abs(lin - fd_lin).max() < 2e-3
        assert np.abs(ang - fd_ang).max() < 2e-3
        # The tool point is rigidly |offset| from the flange, whatever the configuration.
        for qq in (q, q + 0.3):
            flange, _ = kin.sim.flange_pose(qq)
            assert np.isclose(np.linalg.norm(kin.pose(qq)[0] - flange), np.linalg.norm(offset), atol=1e-7)


def test_position_target_solves_to_the_promp_most_likely_joints(promp_5_1):
    task, demos, promp = promp_5_1
    v = task.via_points[0]
    mean, cov = _joint_distribution(promp, v.time)
    precision = np.linalg.inv(cov)
    with Kinematics() as kin:
        p, _ = kin.pose(v.q)
        sol = solve_via_point(kin, 0, v.time, CartesianTarget(tuple(p)), mean, cov,
                              [(f"demo {k}", _demo_at(d, v.time)) for k, d in enumerate(demos)])
        reached, _ = kin.pose(sol.q)
        check = kin.sim.check_configuration(sol.q)
    assert np.linalg.norm(reached - p) <= POSITION_TOLERANCE
    assert check["within_limits"] and not check["self_collisions"]
    # Three redundant degrees of freedom: the solution is closer to the demonstrations in
    # the ProMP's metric than the paper's joints, which put the flange at the same place.
    paper = float(np.sqrt((v.q - mean) @ precision @ (v.q - mean)))
    assert sol.mahalanobis < paper - 1.0, (sol.mahalanobis, paper)
    # ... and it is a minimum: moving along the constraint's null space only gets farther.
    lin, _ = Kinematics().jacobian(sol.q)
    null = np.linalg.svd(lin)[2][3:]
    d0 = (sol.q - mean) @ precision @ (sol.q - mean)
    for direction in null:
        for step in (1e-3, -1e-3):
            q = sol.q + step * direction
            assert (q - mean) @ precision @ (q - mean) > d0 - 1e-9


def test_full_pose_target_recovers_the_joints_it_came_from(promp_5_1):
    task, demos, promp = promp_5_1
    v = task.via_points[0]
    mean, cov = _joint_distribution(promp, v.time)
    offset = (0.0, 0.0, 0.1)
    with Kinematics(offset) as kin:
        p, R = kin.pose(v.q)
        target = CartesianTarget(tuple(p), tuple(Rotation.from_matrix(R).as_rotvec()))
        sol = solve_via_point(kin, 0, v.time, target, mean, cov)
    # Position and orientation fix all six joints up to the IK branch: the ProMP picks the
    # demonstrated one, which is the paper's configuration.
    assert np.abs(sol.q - v.q).max() < 1e-5
    assert sol.orientation_error_rad is not None and sol.orientation_error_rad < 1e-5


def test_unreachable_target_says_how_far_it_is(promp_5_1):
    task, _, promp = promp_5_1
    mean, cov = _joint_distribution(promp, 1.5)
    with Kinematics() as kin, pytest.raises(CartesianError, match=r"via-point 0 .*closest the solver got is 0\.\d+ m"):
        solve_via_point(kin, 0, 1.5, CartesianTarget((0.3, 1.2, 0.4)), mean, cov)


# ------------------------------------------------------------------- the task file
def test_solved_task_keeps_the_file_and_reads_back_bit_for_bit(promp_5_1):
    _, demos, promp = promp_5_1
    task = load_task(CARTESIAN_TASK)
    solved, solutions = resolve_task(task, promp, demos)
    assert len(solutions) == 1 and solved.resolved and solved.has_cartesian
    assert np.array_equal(solved.via_points[0].q, solutions[0].q)
    # The user's comments stay; only the q line is added.
    added = [line for line in solved.source.splitlines() if line not in task.source.splitlines()]
    assert len(added) == 1 and added[0].startswith("q = [")
    again = parse_task(solved.source)
    assert again.digest() == solved.digest() != task.digest()
    # Solving is deterministic: the same demos give the same joints, bit for bit.
    assert np.array_equal(resolve_task(task, promp, demos)[0].via_points[0].q, solutions[0].q)
    # A solved task is an ordinary joint task to the learners.
    assert np.isfinite(rollout(solved, promp.mean).cost.total)


def test_inline_via_points_cannot_be_written_and_say_so(promp_5_1):
    text = JOINT_TASK.read_text()
    start, end = text.index("[[via_points]]"), text.index("[cost]")
    # TOML: a top-level key comes before the tables.
    inline = "via_points = [{time = 1.5, position = [0.307, 0.589, 0.384]}]\n" + text[:start] + text[end:]
    task = parse_task(inline)
    with pytest.raises(TaskError, match=r"\[\[via_points\]\] table"):
        resolved_source(task.source, {0: None}, 1)  # type: ignore[dict-item]


# ------------------------------------------------------------------ the command line
@pytest.mark.slow
def test_check_reports_solved_and_unreachable_targets(services, tmp_path):
    ok = services.cli("check", str(CARTESIAN_TASK), "--strict")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "via-point 0 t=1.5 s -> q = [" in ok.stdout and "0 problem(s) found" in ok.stdout
    far = tmp_path / "far.toml"
    far.write_text(CARTESIAN_TASK.read_text().replace("[0.307, 0.589, 0.384]", "[0.307, 1.2, 0.384]"))
    bad = services.cli("check", str(far), "--strict")
    assert bad.returncode == 1
    assert "unreachable: via-point 0" in bad.stdout and "1 problem(s) found" in bad.stdout
    # A pendant pose (UR Base frame, a TCP) in an orientation the demos never had: solved,
    # and a warning, not a problem.
    odd = tmp_path / "odd.toml"
    odd.write_text(CARTESIAN_TASK.read_text().replace(
        'position = [0.307, 0.589, 0.384]', 'position = [-0.190, -0.681, 0.362]\nrotvec = [2.2, -2.2, 0.0]').replace(
        'frame = "base_link"', 'frame = "base"') + "\n[tool]\ntcp_offset = [0.0, 0.0, 0.15]\n")
    warned = services.cli("check", str(odd), "--strict")
    assert warned.returncode == 0, warned.stdout + warned.stderr
    assert "standard deviations from the ProMP mean" in warned.stdout and "0 problem(s) found" in warned.stdout


# ------------------------------------------------------------ learned on the bus, resumed
def _rows(out) -> int:
    try:
        return len(read_curve(out)["update"])
    except (OSError, KeyError, ValueError):
        return 0


@pytest.mark.slow
@pytest.mark.processes
def test_cartesian_task_on_the_bus_killed_and_resumed_is_bit_identical(services, tmp_path):
    task = load_task(CARTESIAN_TASK)
    demos = task_demos(task)
    solved, solutions = resolve_task(task, imitate(task, demos), demos)
    reference = learn(solved, "bayes-pi2", 1, demos=demos, max_updates=8)
    services.router()
    services.worker("w", n=2)
    out = tmp_path / "run"
    bus = ("--distributed", "--connect", services.endpoint)
    first, _ = services.start("learn", str(CARTESIAN_TASK), "--algorithm", "bayes-pi2", "--seed", "1",
                              "--updates", "8", "--out", str(out), "--no-progress", *bus, name="first")
    wait_for(lambda: _rows(out) >= 4, 120, "three updates")
    os.kill(first.pid, signal.SIGKILL)
    first.wait(10)
    meta = json.loads((out / "run.json").read_text())
    assert meta["task_digest"] == solved.digest() and meta["task_input_digest"] == task.digest()
    assert meta["cartesian"][0]["q"] == solutions[0].q.tolist()
    assert (out / "task.input.toml").read_text() == CARTESIAN_TASK.read_text()
    assert load_task(out / "task.toml").digest() == solved.digest()

    again, log = services.start("learn", "--resume", str(out), "--no-progress", *bus, name="again")
    again.wait(120)
    assert again.returncode == 0, log.read_text()[-2000:]
    meta, arrays = read_run(out)
    assert meta["status"] == "finished" and meta["resumed"] == 1
    assert np.array_equal(arrays["weights"], reference.weights)
    # The tool's distance from the Cartesian target, from what the arm executed.
    err = meta["final"]["via_point_error_m"]
    joint_err = np.abs(meta["final"]["via_point_error_per_joint"][0])
    # No point of a UR5 is more than 1 m from a joint axis: the tool moves at most 1 m per rad.
    assert len(err) == 1 and 0 < err[0] <= 1.0 * joint_err.sum()
    assert np.allclose(arrays["via_tool_target"][0], [0.307, 0.589, 0.384])
    assert np.isclose(np.linalg.norm(arrays["via_tool_reached"][0] - arrays["via_tool_target"][0]), err[0])
