"""The simulated UR5 and the roll-out function: real PyBullet, real URDF."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pybullet
import pytest

from skillbus.learn.rollout import commanded_trajectory, rollout
from skillbus.robot.sim import JOINT_NAMES, UR5Sim, joint_limits, urdf_path
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]
TASK = ROOT / "tasks" / "paper_5_1.toml"


@pytest.fixture(scope="module")
def sim():
    with UR5Sim() as s:
        yield s


@pytest.fixture(scope="module")
def task():
    return load_task(TASK)


def _weights(task, seed: int) -> np.ndarray:
    """A smooth min-jerk-like policy around the skill plus seeded noise: no demos needed."""
    from skillbus.primitives.promp import BasisFunctions, fit_weights

    t = task.time_grid()
    s = t / task.skill.duration
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    start, goal = np.array(task.skill.start), np.array(task.skill.goal)
    q = start + np.outer(mj, goal - start)
    w = fit_weights(t, q, BasisFunctions(task.promp.n_basis, task.skill.duration))
    return w + 0.02 * np.random.default_rng(seed).standard_normal(w.shape)


def _dh_flange(q: np.ndarray) -> np.ndarray:
    """UR5 flange position from Universal Robots' published DH parameters (base frame)."""
    d = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823]
    a = [0, -0.425, -0.39225, 0, 0, 0]
    alpha = [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0]
    T = np.eye(4)
    for i in range(6):
        ct, st, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(alpha[i]), np.sin(alpha[i])
        T = T @ np.array([[ct, -st * ca, st * sa, a[i] * ct], [st, ct * ca, -ct * sa, a[i] * st], [0, sa, ca, d[i]], [0, 0, 0, 1]])
    return T[:3, 3]


def test_model_has_six_revolute_joints_in_documented_order(sim):
    names = [pybullet.getJointInfo(sim.robot, j, physicsClientId=sim._client)[1].decode() for j in sim.joint_indices]
    kinds = [pybullet.getJointInfo(sim.robot, j, physicsClientId=sim._client)[2] for j in sim.joint_indices]
    assert tuple(names) == JOINT_NAMES
    assert kinds == [pybullet.JOINT_REVOLUTE] * 6
    assert urdf_path().name == "ur5_robot.urdf"
    limits = joint_limits()
    assert limits["effort"].tolist() == [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]


def test_meshes_are_loaded(sim):
    # Collision shapes come from the package's STL meshes, not primitives.
    shapes = pybullet.getCollisionShapeData(sim.robot, sim.joint_indices[1], physicsClientId=sim._client)
    assert shapes and shapes[0][2] == pybullet.GEOM_MESH
    assert b"upperarm.stl" in shapes[0][4]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flange_kinematics_match_ur_dh_parameters(sim, seed):
    q = np.random.default_rng(seed).uniform(-3.0, 3.0, 6)
    pos, quat = sim.flange_pose(q)
    dh = _dh_flange(q)
    # ur_description's base_link is the DH base frame turned by pi about z.
    np.testing.assert_allclose(pos, [-dh[0], -dh[1], dh[2]], atol=1e-6)
    assert abs(np.linalg.norm(quat) - 1.0) < 1e-6


def test_rollout_is_bit_identical_in_one_process(task):
    w_a, w_b = _weights(task, 0), _weights(task, 1)
    first = rollout(task, w_a, keep_execution=True)
    rollout(task, w_b)  # something else in between must not leak into the next roll-out
    second = rollout(task, w_a, keep_execution=True)
    assert np.array_equal(first.cost.per_step, second.cost.per_step)
    assert np.array_equal(first.execution.q, second.execution.q)
    assert np.array_equal(first.execution.torque, second.execution.torque)
    assert first.cost.parts == second.cost.parts


@pytest.mark.slow
def test_rollout_is_bit_identical_across_processes(task, tmp_path):
    w = _weights(task, 3)
    np.save(tmp_path / "w.npy", w)
    script = (
        "import sys, numpy as np\n"
        "from skillbus.task.spec import load_task\n"
        "from skillbus.learn.rollout import rollout\n"
        f"r = rollout(load_task({str(TASK)!r}), np.load({str(tmp_path / 'w.npy')!r}), keep_execution=True)\n"
        "np.save(sys.argv[1], np.concatenate([r.cost.per_step, r.execution.q.ravel()]))\n"
    )
    out = tmp_path / "other.npy"
    subprocess.run([sys.executable, "-c", script, str(out)], check=True, capture_output=True)
    here = rollout(task, w, keep_execution=True)
    theirs = np.load(out)
    assert np.array_equal(theirs, np.concatenate([here.cost.per_step, here.execution.q.ravel()]))


def test_rollout_executes_what_was_commanded(task):
    w = _weights(task, 0)
    result = rollout(task, w, keep_execution=True)
    ex = result.execution
    q_cmd, _, _ = commanded_trajectory(task, w)
    assert ex.q.shape == (task.n_steps, 6)
    assert np.array_equal(ex.q[0], np.array(task.skill.start))
    # The controller tracks the command closely but not perfectly: it is a real simulation.
    assert 1e-6 < result.tracking_error < 0.05
    assert np.abs(ex.q[1:] - q_cmd[1:]).max() == pytest.approx(result.tracking_error)
    # Gravity must be held: the torque on the shoulder lift is far from zero.
    assert np.abs(ex.torque[1:, 1]).mean() > 10.0
    assert np.all(np.abs(ex.torque) <= joint_limits()["effort"] + 1e-6)
    # Costs come from the executed motion: total = sum of parts = sum over steps.
    assert result.cost.total == pytest.approx(result.cost.per_step.sum(), rel=1e-12)


def test_rollout_rejects_bad_weights(task):
    w = _weights(task, 0)
    with pytest.raises(ValueError, match="NaN or inf"):
        rollout(task, np.where(np.arange(w.size) == 5, np.nan, w))
    with pytest.raises(ValueError, match=r"expected \(186,\)"):
        rollout(task, w[:-1])


def test_check_configuration_finds_the_printed_5_2_point_below_the_floor(sim):
    printed = np.array([0.8, 1.9, 1.2, -1.0, -0.18, -0.22])
    check = sim.check_configuration(printed)
    assert check["within_limits"]
    assert check["floor_penetration"] > 0.3
    ok = sim.check_configuration(np.array([0.8, -1.14, 1.2, -1.0, -0.18, -0.02]))
    assert ok["floor_penetration"] == 0.0 and ok["self_collisions"] == []


def test_check_configuration_finds_self_collision(sim):
    # Elbow folded fully back: the forearm runs into the upper arm.
    folded = np.array([0.0, -1.57, 3.1, 0.0, 0.0, 0.0])
    assert sim.check_configuration(folded)["self_collisions"]


_PATHS = ("from skillbus.robot.model import payload_urdf, resolved_urdf; "
          "print(resolved_urdf()); print(payload_urdf(1.2, (0.0, 0.0, 0.05)))")


def test_model_files_are_shared_by_processes_and_none_is_left_per_process(tmp_path):
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    runs = [subprocess.run([sys.executable, "-c", _PATHS], env=env, capture_output=True, text=True, timeout=120)
            for _ in range(3)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    paths = {tuple(r.stdout.split()) for r in runs}
    assert len(paths) == 1  # every process names the same two files
    (plain, payload), = paths
    folder = Path(plain).parent
    assert folder.parent == tmp_path and Path(payload).parent == folder
    assert sorted(p.name for p in tmp_path.rglob("*")) == sorted([folder.name, Path(plain).name, Path(payload).name])
    assert folder.stat().st_mode & 0o777 == 0o700
    # Removed behind a process's back (a /tmp cleaner), the file is written again.
    code = "import os; from skillbus.robot.model import resolved_urdf as r; p = r(); os.unlink(p); assert r() == p; print(open(p).read()[:5])"
    again = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and again.stdout.startswith("<"), again.stderr


def test_a_model_folder_others_can_write_is_refused(tmp_path):
    folder = tmp_path / f"skillbus-{os.getuid()}"
    folder.mkdir()
    folder.chmod(0o777)
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", _PATHS], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "that only it can write" in r.stderr and "set TMPDIR" in r.stderr
    assert list(folder.iterdir()) == []
