"""`skillbus robot` and `skillbus learn --robot` against the UR controller emulator (issue 23).

A short ILC run is learned once for the module in the simulator (paper 5.1 on the ur5-cb3
profile, 5 roll-outs, seconds). Each test then starts a real router on 127.0.0.1, a UR
controller emulator (skillbus.testing.ur_emulator: the real ur_rtde connects to it; the
ur5-cb3 profile behind it, with the parameters the test hides from the learner) on its
own loopback address, and `skillbus robot` driving it, and runs `skillbus learn --robot`.
What is mocked: the arm itself (there is none here); the emulator stands in for its
controller, and docs/robot.md says how a real one may differ.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillbus.demos.check import check_demo
from skillbus.demos.read import read_demo_file
from skillbus.runs.execution import read_execution
from skillbus.runs.folder import RunFolder
from skillbus.testing.harness import Services
from skillbus.testing.ur_emulator import start_ur_emulator

pytest.importorskip("rtde_control", reason="ur_rtde (PyPI ur-rtde) is not installed")

pytestmark = [pytest.mark.processes, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
TOLERANCE = 1e-3  # rad, paper_5_1's


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> Path:
    """ILC on the nominal ur5-cb3 profile (servo lag 35 ms, 1 kg): the skill the arm starts from."""
    out = tmp_path_factory.mktemp("sim") / "ilc_sim"
    proc = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", str(ROOT / "tasks" / "paper_5_1.toml"), "--algorithm", "ilc",
         "--profile", "ur5-cb3", "--out", str(out), "--no-progress", "--no-rerun"],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def _servo_streams(log: dict) -> int:
    """The servo streams the emulated arm executed (runs of consecutive 'servo' cycles)."""
    servo = np.asarray(log["motion"]) == "servo"
    return int(np.sum(servo[1:] & ~servo[:-1]) + servo[0])


def _complete(executions: list[dict]) -> list[dict]:
    """The executions that were learned from. The others may only be incomplete recordings (RTDE packages
    ur_rtde lost on a starved CPU: the learner sends those again), never a fault made again."""
    assert all(e["ok"] or e["error"].startswith("incomplete recording") for e in executions), executions
    return [e for e in executions if e["ok"]]


#: ms: the emulator waits up to 2 s for a stream's late servoJ (lockstep), so only a longer gap changes the
#: motion there; a real controller does not wait (the default, 2.5 periods).
EMULATOR_SERVOJ_GAP = "1500"


def _robot(s: Services, host: str, tmp: Path, *extra: str, name: str = "robot") -> None:
    s.start_service("robot", "--robot-ip", host, "--id", "ur5-emu", "--recordings", str(tmp / "robot-recordings"),
                    "--speed-fraction", "0.5", "--max-servoj-gap", EMULATOR_SERVOJ_GAP, *extra,
                    "--connect", s.endpoint or "", name=name, what="the robot worker to serve", timeout=60)


def test_ilc_on_an_emulated_arm_with_hidden_parameters_reaches_the_tolerance_within_three_executions(sim_run,
                                                                                                      tmp_path):
    """From the simulated skill, on an arm whose servo lag (37 ms) and payload (1.6 kg) the learner does not
    know: the first execution misses (the model's residual), ILC removes it within three executions, every
    execution is kept, trusted by the robot identity, and its recording is the interface: it imports as a demo
    and `--from-execution` makes the same step the live run made."""
    out = tmp_path / "on_arm"
    with Services(tmp_path) as s:
        s.router()
        with start_ur_emulator(tmp_path / "emulator", profile="ur5-cb3", servo_lag=0.037, payload_mass=1.6) as emu:
            _robot(s, emu.host, tmp_path, "--yes")
            proc = s.cli("learn", "--robot-recording-retries", "6", "--robot", "ur5-emu", "--init", str(sim_run), "--updates", "2", "--out", str(out),
                         "--no-progress", "--no-rerun", "--connect", s.endpoint or "", timeout=300)
            assert proc.returncode == 0, proc.stderr[-4000:] + (tmp_path / "robot.log").read_text()[-3000:]
            s.stop("robot")
            log = emu.stop()
    folder = RunFolder(out)
    meta = folder.read_meta(finished=True)
    everything = folder.read_executions()
    executions = _complete(everything)
    errors = [e["via_point_error"] for e in executions]
    # One execution per policy (ILC's batch and curve row are one execution): 3 for 2 updates, no retry.
    assert len(executions) == 3 and _servo_streams(log) == len(everything)
    assert errors[0] > TOLERANCE  # the simulated skill misses on this arm
    assert min(errors) <= TOLERANCE and errors[-1] <= TOLERANCE, (errors, (tmp_path / "robot.log").read_text()[-3000:])
    curve = folder.read_curve()
    np.testing.assert_array_equal(curve["via_point_error"], errors)
    assert meta["final"]["via_point_error"] == errors[-1] and "robot ur5-emu" in meta["final"]["evaluated_on"]
    assert meta["robot"]["robots"] == ["ur5-emu"] and "not checked by determinism" in meta["robot"]["trust"]
    assert meta["bus"] is None and meta["init"]["run"] == str(sim_run.resolve())
    # The first policy is the simulated run's final one.
    np.testing.assert_array_equal(executions[0]["weights"], RunFolder(sim_run).read_result()["weights"])
    # Every recording is kept, here and on the robot PC; the first names the run it executed.
    first = read_execution(folder.executions_path / executions[0]["recording"])
    assert first.header["run"] == sim_run.name and first.header["policy"] == "final"
    assert first.header["outcome"] == "completed"
    assert first.skill_time[0] < 0  # the samples before the start stamp are kept (it may be a cycle new)
    assert len(list((tmp_path / "robot-recordings").glob("*.csv"))) == len(everything)
    raw = read_demo_file(folder.executions_path / executions[1]["recording"])  # what `skillbus demos import` reads
    assert raw.fmt == "ur_rtde" and raw.units == "rad"
    check_demo(raw)
    # `--from-execution` on the first recording makes the live run's first step, bit for bit.
    step = tmp_path / "step"
    proc = subprocess.run([sys.executable, "-m", "skillbus.cli", "learn", "--from-execution",
                           str(folder.executions_path / executions[0]["recording"]), "--out", str(step)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    np.testing.assert_array_equal(RunFolder(step).read_result()["weights"], executions[1]["weights"])


def test_the_arm_takes_no_unconfirmed_motion_and_no_exploration(sim_run, tmp_path):
    """Without --yes and with no operator at a terminal, the first motion is refused; an exploring learner's
    candidates are refused by a robot not started with --explore. Neither moves the arm, neither is retried."""
    with Services(tmp_path) as s:
        s.router()
        with start_ur_emulator(tmp_path / "emulator", profile="ur5-cb3") as emu:
            _robot(s, emu.host, tmp_path)  # no --yes, stdin is not a terminal
            proc = s.cli("learn", "--robot-recording-retries", "6", "--robot", "--init", str(sim_run), "--updates", "1", "--out",
                         str(tmp_path / "unconfirmed"), "--no-progress", "--no-rerun", "--connect", s.endpoint or "")
            assert proc.returncode != 0
            assert "the operator did not confirm the first motion" in proc.stderr, proc.stderr[-3000:]
            assert "skillbus learn --resume" in proc.stderr
            s.stop("robot")
            _robot(s, emu.host, tmp_path, "--yes", name="robot2")
            proc = s.cli("learn", str(ROOT / "tasks" / "paper_5_1.toml"), "--algorithm", "pi2", "--profile", "ur5-cb3",
                         "--robot", "ur5-emu", "--updates", "1", "--out", str(tmp_path / "explores"), "--no-progress",
                         "--no-rerun", "--connect", s.endpoint or "")
            assert proc.returncode != 0
            assert "an exploration candidate" in proc.stderr and "--explore" in proc.stderr, proc.stderr[-3000:]
            s.stop("robot2")
            log = emu.stop()
    assert _servo_streams(log) == 0 and not np.any(np.asarray(log["motion"]) == "movej")
    for run in ("unconfirmed", "explores"):
        meta = json.loads((tmp_path / run / "run.json").read_text())
        assert meta["status"] == "failed" and meta["robot"]["executions"] == 1
        (entry,) = RunFolder(tmp_path / run).read_executions()
        assert not entry["ok"] and entry["recording"] is None  # refused before moving: nothing recorded


def _executions_started(s: Services, name: str = "robot") -> int:
    return (s.workdir / f"{name}.log").read_text().count("executing job")


def test_a_protective_stop_ends_the_run_naming_it_and_the_run_resumes_once_the_arm_is_recovered(sim_run, tmp_path):
    """The cell's safety configuration limits the joints to 0.4 rad/s, under the skill's 0.65: the arm
    protective-stops mid-stream. The run stops with that cause, nothing is retried, the recording of what the
    arm did is kept; once the arm is recovered (here: the controller restarted with its usual limits), the run
    resumes and learns."""
    out = tmp_path / "on_arm"
    hidden = {"profile": "ur5-cb3", "servo_lag": 0.037, "payload_mass": 1.6}
    with Services(tmp_path) as s:
        s.router()
        learn = ("--no-progress", "--no-rerun", "--connect", s.endpoint or "")
        with start_ur_emulator(tmp_path / "emulator1", max_joint_speed=0.4, **hidden) as emu:
            host = emu.host
            _robot(s, host, tmp_path, "--yes", "--speed-fraction", "0.1")  # its moveJ at 0.31 rad/s, within 0.4
            proc = s.cli("learn", "--robot-recording-retries", "6", "--robot", "ur5-emu", "--init", str(sim_run), "--updates", "1", "--out", str(out),
                         *learn, timeout=300)
            assert proc.returncode != 0
            assert "protective stop" in proc.stderr and f"skillbus learn --resume {out}" in proc.stderr, proc.stderr
            assert _executions_started(s) == 1  # not retried
            stopped = emu.stop()
        assert _servo_streams(stopped) == 1 and any("protective stop: joint speed limit" in e
                                                    for e in stopped["errors"])
        meta = RunFolder(out).read_meta()
        assert meta["status"] == "failed" and "protective stop" in meta["error"]
        (entry,) = RunFolder(out).read_executions()
        assert not entry["ok"] and "protective stop" in entry["error"]
        partial = read_execution(RunFolder(out).executions_path / entry["recording"])  # what the arm did, kept
        # The stop shows as the refused servoJ, or a cycle earlier as RTDE's speed scaling dropping to 0.
        outcome = partial.header["outcome"]
        assert outcome.startswith(("servoJ refused", "protective stop at sample")), outcome
        assert 3 in set(partial.safety_mode.tolist())
        # The arm recovered: the same controller address, its usual limits.
        with start_ur_emulator(tmp_path / "emulator2", host=host, **hidden) as emu:
            proc = s.cli("learn", "--resume", str(out), *learn, timeout=300)
            assert proc.returncode == 0, proc.stderr[-3000:] + (tmp_path / "robot.log").read_text()[-3000:]
            emu.stop()
    folder = RunFolder(out)
    meta = folder.read_meta(finished=True)
    stopped_one, *rest = folder.read_executions()
    executions = [stopped_one, *_complete(rest)]
    assert [e["ok"] for e in executions] == [False, True, True] and meta["resumed"] == 1
    np.testing.assert_array_equal(executions[1]["weights"], executions[0]["weights"])  # the same policy again
    assert executions[-1]["via_point_error"] <= TOLERANCE
    assert folder.read_curve()["update"].tolist() == [0, 1]


def test_a_connection_dropped_mid_stream_ends_the_run_naming_it(sim_run, tmp_path):
    """The controller's network goes down after 100 servoJ commands (for 2 s): the execution ends with a lost
    connection, never retried; the robot worker keeps serving."""
    out = tmp_path / "on_arm"
    with Services(tmp_path) as s:
        s.router()
        with start_ur_emulator(tmp_path / "emulator", profile="ur5-cb3", drop_after_servoj=100,
                               drop_outage=2.0) as emu:
            _robot(s, emu.host, tmp_path, "--yes")
            proc = s.cli("learn", "--robot-recording-retries", "6", "--robot", "ur5-emu", "--init", str(sim_run), "--updates", "1", "--out", str(out),
                         "--no-progress", "--no-rerun", "--connect", s.endpoint or "", timeout=300)
            assert proc.returncode != 0
            assert "lost connection" in proc.stderr, proc.stderr[-3000:] + (tmp_path / "robot.log").read_text()[-3000:]
            assert _executions_started(s) == 1
            assert s.by_name["robot"][0].poll() is None  # still serving
            log = emu.stop()
    assert any("network dropped after servoJ 100" in e for e in log["errors"])
    (entry,) = RunFolder(out).read_executions()
    assert not entry["ok"] and "lost connection" in entry["error"]


def test_a_stream_sent_late_is_not_learned_from_and_is_sent_again(sim_run, tmp_path):
    """Two servoJ further apart than --max-servoj-gap (here 0.5 ms, under the 8 ms period, so every stream is
    late): each execution completes, is kept, and is answered as not to be learned from, naming the gap; the
    learner sends it again (the one retry path a test drives every time), and stops once its retries are spent."""
    out = tmp_path / "on_arm"
    with Services(tmp_path) as s:
        s.router()
        with start_ur_emulator(tmp_path / "emulator", profile="ur5-cb3") as emu:
            _robot(s, emu.host, tmp_path, "--yes", "--max-servoj-gap", "0.5")
            proc = s.cli("learn", "--robot-recording-retries", "1", "--robot", "ur5-emu", "--init", str(sim_run),
                         "--updates", "1", "--out", str(out), "--no-progress", "--no-rerun",
                         "--connect", s.endpoint or "", timeout=300)
            assert proc.returncode != 0
            assert "the execution was made 2 times" in proc.stderr, proc.stderr[-3000:]
            assert _executions_started(s) == 2
            log = emu.stop()
    assert _servo_streams(log) == 2 and len(log["errors"]) == 0  # the arm itself was fine
    executions = RunFolder(out).read_executions()
    assert [e["ok"] for e in executions] == [False, False]
    for e in executions:
        assert e["error"].startswith("incomplete recording") and "servoJ" in e["error"], e["error"]
        assert "ms apart, expected at most 0.5 ms (--max-servoj-gap" in e["error"], e["error"]
        assert read_execution(RunFolder(out).executions_path / e["recording"]).header["outcome"] == "completed"
