"""Execution recordings and `skillbus learn --from-execution` (issue 23, item 3).

Two short ILC runs are learned once for the module on the ur5-cb3 profile, of 1 and of 2
updates (seconds each). A "recording" of the 1-update run's final policy is made with
skillbus's own UR profile (its roll-out's actual motion, written in the recording format)
and stepped from: the step must be the 2-update run's second update, bit for bit. The
exported ur-rtde script itself writes a recording, driving the real ur_rtde against the
UR controller emulator (skillbus.testing.ur_emulator), the ur5-cb3 profile behind it.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillbus.cli import build_parser, main
from skillbus.demos.check import check_demo
from skillbus.demos.read import read_demo_file
from skillbus.learn.learner import make_learner
from skillbus.learn.loop import imitate
from skillbus.learn.rollout import rollout
from skillbus.runs.execution import (
    COLUMNS,
    HEADER_KEYS,
    START_WINDOW,
    ExecutionError,
    executed_on_grid,
    execution_problems,
    read_execution,
    write_execution,
)
from skillbus.runs.folder import RunFolder
from skillbus.task.costs import interpolate_state
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]
START = 1234.504  # s, a controller timestamp: the skill's t = 0 in the recordings


def learn(out: Path, updates: int) -> Path:
    proc = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", "tasks/paper_5_1.toml", "--algorithm", "ilc",
         "--profile", "ur5-cb3", "--updates", str(updates), "--out", str(out), "--no-progress", "--no-rerun"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("exec")
    return learn(root / "ilc1", 1), learn(root / "ilc2", 2)


def run_task(run: Path):
    meta = RunFolder(run).read_meta()
    return load_task(run / "task.toml", profile=meta.get("profile_override")), meta


def simulate_recording(run: Path, path: Path, noise: float = 0.0, cut: float | None = None,
                       header: dict | None = None, before: int = 5, **states) -> Path:
    """The run's final policy executed on skillbus's UR profile, written as the script writes
    its recording: ``before`` samples before the skill's t = 0, the skill, 0.25 s of settling."""
    task, meta = run_task(run)
    weights = RunFolder(run).read_result()["weights"]
    ex = rollout(task, weights, keep_execution=True).execution
    assert ex is not None and ex.q_target is not None
    dt = task.sim.control_dt
    after = round(0.25 / dt)
    t = np.arange(-before, len(ex.t) + after) * dt
    pad = lambda a, hold=True: np.concatenate([np.repeat(a[:1], before, 0), a,  # noqa: E731
                                               np.repeat(a[-1:] if hold else 0 * a[-1:], after, 0)])
    q, qd, target = pad(ex.q), pad(ex.qd, hold=False), pad(ex.q_target)
    if noise:
        q = q + np.random.default_rng(0).normal(0.0, noise, q.shape)
    if cut is not None:
        keep = t <= cut
        t, q, qd, target = t[keep], q[keep], qd[keep], target[keep]
        states = {k: (np.asarray(v)[keep] if np.ndim(v) else v) for k, v in states.items()}
    fields = {"run": run.name, "run_path": str(run.resolve()), "task": task.name, "task_digest": task.digest(),
              "policy": "final", "update": meta["updates"], "export_rate": 125.0, "time_scale": 1.0,
              "lookahead": 0.03, "gain": 2000.0, "skill_duration": task.skill.duration, "skill_start": START,
              "streamed": len(ex.t), "outcome": "completed", **(header or {})}
    return write_execution(path, fields, START + t, target, q, qd, **states)


# ---------------------------------------------------------------- the format
def test_a_recording_reads_back_bit_for_bit_and_lies_on_the_control_grid(runs, tmp_path):
    run1, _ = runs
    path = simulate_recording(run1, tmp_path / "exec.csv")
    rec = read_execution(path)
    text = path.read_text().splitlines()
    assert [line.split(":")[0] for line in text[1:1 + len(HEADER_KEYS)]] == [f"# {k}" for k in HEADER_KEYS]
    assert text[1 + len(HEADER_KEYS)] == ",".join(COLUMNS)
    task, _ = run_task(run1)
    ex = rollout(task, RunFolder(run1).read_result()["weights"], keep_execution=True).execution
    assert rec.n_samples == 5 + task.n_steps + 31
    assert execution_problems(rec, task.digest(), run1.name, task.skill.duration, 125.0, 1) == []
    q, qd = executed_on_grid(rec, task.time_grid())
    assert np.array_equal(q, ex.q) and np.array_equal(qd, ex.qd)  # the roll-out's motion, bit for bit
    # Between the samples: linear interpolation.
    q_mid, _ = executed_on_grid(rec, task.time_grid()[:2] + 0.004)
    np.testing.assert_allclose(q_mid[1], 0.5 * (ex.q[1] + ex.q[2]), rtol=0, atol=1e-12)


def test_demos_import_reads_an_execution_recording(runs, tmp_path):
    run1, _ = runs
    path = simulate_recording(run1, tmp_path / "exec.csv")
    raw = read_demo_file(path)
    assert raw.fmt == "ur_rtde" and raw.units == "rad" and raw.n_samples == 5 + 376 + 31
    np.testing.assert_array_equal(raw.q, read_execution(path).actual_q)
    check_demo(raw)  # no error: a demonstration as any RTDE recording
    # `skillbus demos import`'s reading of its files, as the command parses them.
    from skillbus_recorder.client import _read_import

    args = build_parser().parse_args(["demos", "import", str(path), "--skill", "pick"])
    (imported,) = _read_import(args)
    assert imported.n_samples == raw.n_samples


# ---------------------------------------------------------------- the step
def test_the_step_from_an_execution_is_the_live_learners_next_update_bit_for_bit(runs, tmp_path):
    run1, run2 = runs
    rec = simulate_recording(run1, tmp_path / "exec.csv")
    out = tmp_path / "step"
    assert main(["learn", "--from-execution", str(rec), "--out", str(out)]) == 0
    step, live = RunFolder(out), RunFolder(run2)
    assert step.read_checkpoint()["learner"] == live.read_checkpoint()["learner"]  # weights, targets, gain
    assert np.array_equal(step.read_result()["weights"], live.read_result()["weights"])
    meta = step.read_meta(finished=True)
    assert meta["updates"] == 2 and meta["parent"] == str(run1.resolve())
    assert meta["from_execution"]["via_point_error"] == RunFolder(run1).read_meta()["final"]["via_point_error"]
    curve, live_curve = step.read_curve(), live.read_curve()
    for key in ("update", "rollouts", "cost", "via_point_error"):
        assert np.array_equal(curve[key], live_curve[key]), key
    assert (out / "execution.csv").read_bytes() == rec.read_bytes()
    # The new run is a run: it exports, and it steps again from its own execution.
    assert main(["export", str(out), "--format", "ur-rtde", "--out", str(tmp_path / "skill.py")]) == 0
    rec2 = simulate_recording(out, tmp_path / "exec2.csv")
    assert main(["learn", "--from-execution", str(rec2), "--out", str(tmp_path / "step2")]) == 0
    assert RunFolder(tmp_path / "step2").read_meta()["updates"] == 3


def test_with_encoder_noise_the_step_is_the_learners_tell_of_the_same_errors(runs, tmp_path):
    run1, _ = runs
    rec = simulate_recording(run1, tmp_path / "noisy.csv", noise=1e-4)  # 0.1 mrad
    out = tmp_path / "step"
    assert main(["learn", "--from-execution", str(rec), "--out", str(out)]) == 0
    task, meta = run_task(run1)
    folder = RunFolder(run1)
    from skillbus.demos.formats import Demonstration

    promp = imitate(task, [Demonstration(t=t, q=q, source="") for t, q in folder.read_demos()])
    learner = make_learner("ilc", promp, task.via_points, task.time_grid(), task.learner, np.random.default_rng(0))
    learner.restore(folder.read_checkpoint()["learner"])
    learner.ask()
    q, qd = executed_on_grid(read_execution(rec), task.time_grid())
    errors = interpolate_state(q, qd, task.sim.control_rate, [v.time for v in task.via_points]) - np.array(
        [v.q for v in task.via_points])
    weights = learner.tell(np.zeros((1, task.n_steps)), errors[None])
    assert np.array_equal(RunFolder(out).read_result()["weights"], weights)


@pytest.mark.parametrize("cycles", [-4, 1, 4])
def test_a_start_stamp_off_by_cycles_either_way_is_lined_up(runs, tmp_path, cycles):
    """The stamp read after the first servoJ was found 1-3 cycles old, and once a cycle new (a loaded CI
    machine): within START_WINDOW either way the recording is lined up, and the step is the one an exact stamp
    gives, bit for bit (4 cycles was beyond the former +-3)."""
    run1, _ = runs
    task, _ = run_task(run1)
    assert abs(cycles) < START_WINDOW * task.sim.control_rate
    steps = []
    for name, stamp in (("exact", START), ("off", START + cycles * task.sim.control_dt)):
        rec = simulate_recording(run1, tmp_path / f"{name}.csv", before=16, header={"skill_start": stamp})
        assert main(["learn", "--from-execution", str(rec), "--out", str(tmp_path / name)]) == 0
        steps.append(RunFolder(tmp_path / name))
    exact, off = steps
    assert np.array_equal(off.read_result()["weights"], exact.read_result()["weights"])
    assert exact.read_meta()["from_execution"]["start_offset"] == 0.0
    offset = off.read_meta()["from_execution"]["start_offset"]
    assert offset == pytest.approx(-cycles * task.sim.control_dt, abs=1e-9)


# ---------------------------------------------------------------- refusals
def refused(capsys, rec: Path, out: Path) -> str:
    """The one-line error of `skillbus learn --from-execution REC`, which must fail and write nothing."""
    capsys.readouterr()
    assert main(["learn", "--from-execution", str(rec), "--out", str(out)]) != 0
    assert not out.exists()
    return capsys.readouterr().err


def _other_digest(run):
    return {"header": {"task_digest": "f" * 64, "task": "another"}}


REFUSALS = [
    ("another task", _other_digest, r"task digest ffffffffffffffff \(task 'another'\), not of this run's task"),
    ("a protective stop", lambda run: {"safety_mode": np.where(np.arange(412) >= 200, 3, 1)},
     r"safety mode 3 \(protective stop\) at t = 1\.560 s of the skill \(sample 200\)"),
    ("a stopped program", lambda run: {"runtime_state": np.where(np.arange(412) >= 300, 1, 2)},
     r"runtime state 1 \(stopped\) at t = 2\.360 s"),
    ("speed scaling below 1", lambda run: {"speed_scaling": np.where(np.arange(412) >= 100, 0.5, 1.0)},
     r"speed scaling 0\.5 at t = 0\.760 s of the skill \(sample 100\), expected 1 throughout"),
    ("a recording cut short", lambda run: {"cut": 1.5},
     r"covers -0\.040 \.\. 1\.496 s of the skill, expected 0 \.\. 3\.000 s: the recording is cut short"),
    ("the best policy", lambda run: {"header": {"policy": "best"}}, r"executed the run's best policy"),
    ("an earlier update", lambda run: {"header": {"update": 0}}, r"executed update 0 of the run, whose final"),
    ("a stream that failed", lambda run: {"header": {"outcome": "servoJ refused at sample 3 (t = 0.024 s)"}},
     r"the stream did not complete: servoJ refused at sample 3"),
]


@pytest.mark.parametrize(("what", "changes", "message"), REFUSALS, ids=[r[0] for r in REFUSALS])
def test_a_bad_recording_is_refused_naming_the_cause(runs, tmp_path, capsys, what, changes, message):
    run1, _ = runs
    rec = simulate_recording(run1, tmp_path / "bad.csv", **changes(run1))
    err = refused(capsys, rec, tmp_path / "step")
    assert err.startswith("skillbus learn: error: refused: ") and re.search(message, err), err


def test_a_recording_cut_while_written_and_lost_samples_are_refused(runs, tmp_path, capsys):
    run1, _ = runs
    rec = simulate_recording(run1, tmp_path / "exec.csv")
    text = rec.read_text()
    (tmp_path / "cut.csv").write_text(text[: len(text) // 2])
    with pytest.raises(ExecutionError, match=r"ends inside line \d+ \(no final newline\)"):
        read_execution(tmp_path / "cut.csv")
    lines = text.splitlines()
    first = 1 + len(HEADER_KEYS) + 1 + 5  # the comments, the column header, 5 samples before t = 0
    (tmp_path / "gap.csv").write_text("\n".join(lines[:first + 100] + lines[first + 103:]) + "\n")
    err = refused(capsys, tmp_path / "gap.csv", tmp_path / "step")
    assert "no sample from t = 0.792 to 0.824 s of the skill (4.0 periods at 125 Hz), expected at most 2" in err
    with pytest.raises(ExecutionError, match="is not an execution recording"):
        (tmp_path / "plain.csv").write_text("\n".join(lines[1 + len(HEADER_KEYS):]) + "\n")
        read_execution(tmp_path / "plain.csv")


# ---------------------------------------------------------------- the script records
@pytest.mark.processes
def test_the_exported_script_records_its_execution_and_the_step_reads_it(runs, tmp_path, capsys):
    from skillbus.testing.ur_emulator import start_ur_emulator

    run1, _ = runs
    script = tmp_path / "skill.py"
    assert main(["export", str(run1), "--format", "ur-rtde", "--out", str(script)]) == 0
    dry = subprocess.run([sys.executable, "-I", str(script), "--dry-run"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=60)
    assert dry.returncode == 0, dry.stderr
    line = next(x for x in dry.stdout.splitlines() if x.startswith("recording: would be written to "))
    assert str(tmp_path / "skill.execution-") in line and not list(tmp_path.glob("*.csv"))
    task, _ = run_task(run1)
    # ur_rtde's recorder keeps only the newest of the packages that wait in its socket, so a
    # client starved of CPU (the rest of the suite on both cores) loses some: the step must
    # then refuse the recording for exactly that, and the execution is made again (6 tries).
    for attempt in range(6):
        rec, out = tmp_path / f"exec{attempt}.csv", tmp_path / f"step{attempt}"
        with start_ur_emulator(tmp_path / f"emulator{attempt}", profile="ur5-cb3") as emu:  # the real ur_rtde
            proc = subprocess.run([sys.executable, str(script), "--robot-ip", emu.host, "--yes", "--record",
                                   str(rec)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert re.search(rf"recording: \d+ samples written to {re.escape(str(rec))}", proc.stdout), proc.stdout
        got = read_execution(rec)
        assert got.header["task_digest"] == task.digest() and got.header["run"] == run1.name
        assert got.header["outcome"] == "completed" and got.header["streamed"] == str(task.n_steps)
        # The step refuses any problem: a mode not normal or running, speed scaling < 1, a cut recording.
        if main(["learn", "--from-execution", str(rec), "--out", str(out)]) == 0:
            break
        gaps = np.diff(got.timestamp[got.skill_time <= task.skill.duration + 0.05])
        assert gaps.max() > 2.5 / task.sim.control_rate, "refused, but no samples were lost"
        assert "samples were lost" in capsys.readouterr().err
    else:
        pytest.fail("six executions in a row lost RTDE packages")
    meta = RunFolder(out).read_meta(finished=True)
    assert meta["updates"] == 2
    # The emulator runs the same profile: what the arm did at the via-point is what the simulated roll-out
    # of that policy does (up to the joint-loop gains the emulator takes from the start pose, not the path),
    # once the recording's start is lined up with the command (its first stamp is a cycle or two old here).
    executed = meta["from_execution"]
    # How old the first stamp was: timing, 1 to 3 cycles here (once -1 with the suite on both cores).
    cycles = executed["start_offset"] * task.sim.control_rate
    assert round(cycles) == pytest.approx(cycles, abs=1e-6) and abs(round(cycles)) <= START_WINDOW * task.sim.control_rate
    # The recording keeps the samples of START_WINDOW before the stamp, as the robot worker's does.
    assert got.skill_time[0] < 0
    program = (Path(__file__).resolve().parents[2] / "shared/skillbus/runs/export/ur_rtde_program.py").read_text()
    assert f"RECORD_BEFORE = {START_WINDOW!r}\n" in program
    simulated = rollout(task, RunFolder(run1).read_result()["weights"]).cost.max_via_point_error
    assert abs(executed["via_point_error"] - simulated) < 5e-4, (executed["via_point_error"], simulated)
