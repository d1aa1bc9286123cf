""".venv/bin/python benchmarks/rollout_speed.py

How fast is one roll-out, and how much of it is PyBullet?

Measures in one process, pinned to one core, interleaved (A B C D, then D C B A, ...)
so that slow drifts and noise from other processes hit every variant alike:

  rollout   ``skillbus.learn.rollout.rollout(task, weights)`` of the 3 s task
            (tasks/paper_5_1.toml, weights = ProMP mean of the task's simulated demos):
            ProMP trajectory, execution on the simulated UR5, recording, cost (Eq. 17).
  execute   ``UR5Sim.execute`` alone (the commanded trajectory precomputed); extra
            information: what the ProMP and the cost add on top of it.
  bare      the minimum any controller needs on a freshly loaded UR5 (a second UR5Sim,
            its client and ids only): restore the saved state and reset the six joints,
            then for each of the n_steps - 1 control steps one
            ``setJointMotorControlArray(POSITION_CONTROL)`` with precomputed target
            tuples and the same forces and gains, ``physics_substeps`` x
            ``stepSimulation`` and one ``getJointStates``. No ProMP, no numpy
            recording, no cost.
  step      the pure stepping loop: the same reset, then only the
            (n_steps - 1) * physics_substeps ``stepSimulation`` calls (extra information:
            the floor set by the physics engine itself).
  breakdown (extra information, also interleaved): ``bare_lists`` is the bare loop fed
            the way ``execute`` feeds PyBullet since commit dd0995d (``q_cmd.tolist()``
            inside the timed call, rows as plain lists, no velocity targets when
            velocity_feedforward is off), so execute - bare_lists is the recording;
            ``bare_numpy`` is the bare loop fed the way ``execute`` did before dd0995d
            (numpy rows plus all-zero numpy velocity-target rows), to show what that
            change saves; ``promp`` is ``commanded_trajectory(task, weights)``; ``cost``
            is ``via_point_cost`` on a recorded execution.

Reported: median ms per call of each, roll-outs per second = 1000 / median, and the
ratio rollout / bare (target <= 1.10) as the median of the paired per-repetition
ratios (the verdict; robust to other processes on the machine), next to the ratio of
the medians and the ratio of the minima. Prints a markdown table and writes
benchmarks/results/rollout_speed.json.

Options: --reps N (default 30), --warmup N (default 3), --task PATH, --cpu K (core to
pin to; default the last core this process may use).
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import os

# One core: no BLAS thread pools (set before numpy is imported).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import datetime as _dt
import json
import platform
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pybullet

from skillbus.learn.loop import imitate, task_demos
from skillbus.learn.rollout import commanded_trajectory, rollout, simulator
from skillbus.robot.model import N_JOINTS
from skillbus.robot.sim import UR5Sim
from skillbus.task.costs import via_point_cost
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "rollout_speed.json"
TARGET_RATIO = 1.10


def machine_info() -> dict:
    def run(cmd: list[str]) -> str:
        try:
            return subprocess.run(cmd, capture_output=True, text=True, check=False).stdout.strip()
        except OSError:
            return ""

    model = ""
    for line in run(["lscpu"]).splitlines():
        if line.startswith("Model name:"):
            model = line.split(":", 1)[1].strip()
    return {
        "cpu": model,
        "nproc": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "commit": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True).stdout.strip(),
        "dirty": bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                                     capture_output=True, text=True).stdout.strip()),
        "packages": {p: version(p) for p in ("numpy", "pybullet", "example-robot-data", "skillbus")},
        "load_average_at_start": list(os.getloadavg()),
    }


def make_bare(task, q_cmd: np.ndarray, qd_sent: np.ndarray):
    """The bare PyBullet loops on a freshly loaded UR5, inputs precomputed."""
    sim = UR5Sim(task.sim)
    c, robot, joints = sim._client, sim.robot, list(sim.joint_indices)
    saved = sim._saved
    start = [float(x) for x in task.skill.start]
    targets = [tuple(float(x) for x in row) for row in q_cmd[1:]]
    forces = [float(x) for x in sim.effort]
    kp = [task.sim.position_gain] * N_JOINTS
    kd = [task.sim.velocity_gain] * N_JOINTS
    n_sub = task.sim.physics_substeps
    n_control = q_cmd.shape[0] - 1
    control = pybullet.setJointMotorControlArray
    step = pybullet.stepSimulation
    states = pybullet.getJointStates
    restore = pybullet.restoreState
    reset_joint = pybullet.resetJointState
    POSITION = pybullet.POSITION_CONTROL
    pairs = list(zip(joints, start, strict=True))

    def reset() -> None:
        restore(saved, physicsClientId=c)
        for j, q0 in pairs:
            reset_joint(robot, j, q0, 0.0, physicsClientId=c)

    def bare():
        reset()
        last = None
        for target in targets:
            control(
                robot,
                joints,
                POSITION,
                targetPositions=target,
                forces=forces,
                positionGains=kp,
                velocityGains=kd,
                physicsClientId=c,
            )
            for _ in range(n_sub):
                step(physicsClientId=c)
            last = states(robot, joints, physicsClientId=c)
        return last

    def bare_lists():
        rows = q_cmd.tolist()
        reset()
        last = None
        for i in range(1, len(rows)):
            control(
                robot,
                joints,
                POSITION,
                targetPositions=rows[i],
                forces=forces,
                positionGains=kp,
                velocityGains=kd,
                physicsClientId=c,
            )
            for _ in range(n_sub):
                step(physicsClientId=c)
            last = states(robot, joints, physicsClientId=c)
        return last

    def bare_numpy():
        reset()
        last = None
        for i in range(1, q_cmd.shape[0]):
            control(
                robot,
                joints,
                POSITION,
                targetPositions=q_cmd[i],
                targetVelocities=qd_sent[i],
                forces=forces,
                positionGains=kp,
                velocityGains=kd,
                physicsClientId=c,
            )
            for _ in range(n_sub):
                step(physicsClientId=c)
            last = states(robot, joints, physicsClientId=c)
        return last

    def stepping():
        reset()
        for _ in range(n_control * n_sub):
            step(physicsClientId=c)

    return sim, bare, bare_lists, bare_numpy, stepping


def summarize(samples_ms: list[float]) -> dict:
    a = np.asarray(samples_ms)
    q25, q50, q75 = np.percentile(a, [25, 50, 75])
    return {
        "median_ms": float(q50),
        "q25_ms": float(q25),
        "q75_ms": float(q75),
        "min_ms": float(a.min()),
        "per_second": float(1000.0 / q50),
        "samples_ms": [float(x) for x in a],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[2])
    parser.add_argument("--task", default=str(ROOT / "tasks" / "paper_5_1.toml"))
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--cpu", type=int, default=None)
    args = parser.parse_args(argv)

    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[-1] if args.cpu is None else args.cpu
    os.sched_setaffinity(0, {cpu})

    machine = machine_info()  # before the measurement: load average and commit at the start
    task = load_task(args.task)
    weights = np.array(imitate(task, task_demos(task)).mean)
    q_cmd, qd_cmd, _ = commanded_trajectory(task, weights)
    start = np.array(task.skill.start)
    ours_sim = simulator(task.sim)  # the cached simulator rollout() uses
    # The bare loops' velocity targets: qd_cmd, or zeros without feed-forward (execute()
    # then sends none, and PyBullet's default is 0: the same physics).
    qd_sent = qd_cmd if task.sim.velocity_feedforward else np.zeros_like(qd_cmd)
    bare_sim, bare, bare_lists, bare_numpy, stepping = make_bare(task, q_cmd, qd_sent)

    # Sanity: the bare loop drives the same physics as the roll-out (velocity targets
    # are 0 in both: velocity_feedforward is off), so its final state must be equal.
    ref = rollout(task, weights, keep_execution=True)
    last = bare()
    q_bare = np.array([s[0] for s in last])
    same_physics = bool(np.array_equal(q_bare, ref.execution.q[-1]))
    if task.sim.velocity_feedforward:
        same_physics = None  # the bare loop sends no velocity targets; not comparable

    ex = ref.execution
    vias = [v.time for v in task.via_points]
    via_q = np.array([v.q for v in task.via_points])
    goal = np.array(task.skill.goal)
    qdd_cmd = commanded_trajectory(task, weights)[2]
    variants = {
        "rollout": lambda: rollout(task, weights),
        "execute": lambda: ours_sim.execute(q_cmd, qd_cmd, start),
        "bare": bare,
        "step": stepping,
        "bare_lists": bare_lists,
        "bare_numpy": bare_numpy,
        "promp": lambda: commanded_trajectory(task, weights),
        "cost": lambda: via_point_cost(
            ex.q, ex.qd, ex.qdd, qdd_cmd, task.sim.control_rate, vias, via_q, goal, task.cost
        ),
    }
    names = list(variants)
    for _ in range(args.warmup):
        for name in names:
            variants[name]()
    times: dict[str, list[float]] = {n: [] for n in names}
    clock = time.perf_counter_ns
    for rep in range(args.reps):
        order = names if rep % 2 == 0 else names[::-1]
        for name in order:
            fn = variants[name]
            t0 = clock()
            fn()
            times[name].append((clock() - t0) / 1e6)
    bare_sim.close()

    stats = {n: summarize(times[n]) for n in names}
    per_rep = np.asarray(times["rollout"]) / np.asarray(times["bare"])
    ratio_of_medians = stats["rollout"]["median_ms"] / stats["bare"]["median_ms"]
    result = {
        "command": ".venv/bin/python benchmarks/rollout_speed.py " + " ".join(argv or sys.argv[1:]),
        "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine,
        "pinned_cpu": cpu,
        "task": task.name,
        "duration_s": task.skill.duration,
        "n_steps": task.n_steps,
        "control_rate_hz": task.sim.control_rate,
        "physics_substeps": task.sim.physics_substeps,
        "stepSimulation_calls": (task.n_steps - 1) * task.sim.physics_substeps,
        "reps": args.reps,
        "warmup": args.warmup,
        "bare_same_final_state_as_rollout": same_physics,
        "variants": stats,
        "ratio_rollout_over_bare": {
            "of_medians": float(ratio_of_medians),
            "median_per_rep": float(np.median(per_rep)),
            "q25_per_rep": float(np.percentile(per_rep, 25)),
            "q75_per_rep": float(np.percentile(per_rep, 75)),
            "of_minima": float(stats["rollout"]["min_ms"] / stats["bare"]["min_ms"]),
        },
        "ratio_execute_over_bare": float(stats["execute"]["median_ms"] / stats["bare"]["median_ms"]),
        "ratio_bare_over_step": float(stats["bare"]["median_ms"] / stats["step"]["median_ms"]),
        "target_ratio": TARGET_RATIO,
        # The verdict uses the paired per-repetition ratio: each repetition runs both
        # variants back to back, so noise from other processes mostly cancels; the
        # ratio of two independent medians does not (on a shared machine it swung from
        # 0.92 to 1.25 between runs).
        "within_target": bool(np.median(per_rep) <= TARGET_RATIO),
        "load_average_at_end": list(os.getloadavg()),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")

    labels = {
        "rollout": "`rollout(task, weights)` (ours, whole roll-out)",
        "execute": "`UR5Sim.execute` only",
        "bare": "bare PyBullet control loop",
        "step": "pure `stepSimulation` loop",
        "bare_lists": "(breakdown) bare loop fed as `execute` feeds it (`tolist()` rows, no velocity targets)",
        "bare_numpy": "(breakdown) bare loop fed as before dd0995d (numpy rows + zero velocity targets)",
        "promp": "(breakdown) `commanded_trajectory` (ProMP q, qd, qdd)",
        "cost": "(breakdown) `via_point_cost` (Eq. 17)",
    }
    print(
        f"task {task.name}: {task.skill.duration:g} s, {task.n_steps} control steps at "
        f"{task.sim.control_rate:g} Hz, {task.sim.physics_substeps} physics steps each; "
        f"{args.reps} interleaved repetitions after {args.warmup} warm-ups, pinned to CPU {cpu}"
    )
    print()
    print("| variant | median ms | IQR ms | min ms | per second |")
    print("|---|---:|---:|---:|---:|")
    for n in names:
        s = stats[n]
        print(
            f"| {labels[n]} | {s['median_ms']:.2f} | {s['q25_ms']:.2f}-{s['q75_ms']:.2f} | "
            f"{s['min_ms']:.2f} | {s['per_second']:.1f} |"
        )
    r = result["ratio_rollout_over_bare"]
    print()
    print(
        f"rollout / bare = {r['median_per_rep']:.3f} (median of the paired per-repetition ratios, "
        f"IQR {r['q25_per_rep']:.3f}-{r['q75_per_rep']:.3f}); ratio of the medians {r['of_medians']:.3f}, "
        f"of the minima {r['of_minima']:.3f}; "
        f"target <= {TARGET_RATIO:.2f}: {'met' if result['within_target'] else 'NOT met'}"
    )
    print(f"execute / bare = {result['ratio_execute_over_bare']:.3f}; bare / step = {result['ratio_bare_over_step']:.3f}")
    print(f"bare loop ends in the same state as the roll-out: {same_physics}")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
