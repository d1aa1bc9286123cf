"""One execution of a policy on a physical UR through ur_rtde (PyPI ``ur-rtde``).

:class:`URArm` is what `skillbus robot` (skillbus_worker.robot) runs for each job. An
execution, in order (docs/robot.md, "The arm as a roll-out worker"):

1. the export's limit checks on the commanded trajectory (position, speed, acceleration,
   skillbus.runs.export.limits): a trajectory that breaks one never moves the arm;
2. the arm's state: connected, safety mode normal, robot mode running, speed scaling 1
   (RTDE's speed_scaling times target_speed_fraction: the limiter's and the pendant's
   slider's, each at 100 %);
3. moveJ to the trajectory's first pose at ``speed_fraction`` of the joint limits;
4. ur_rtde's RTDE file recording at the control rate (timestamp, target_q, actual_q,
   actual_qd, safety_mode, robot_mode, runtime_state, speed_scaling), started
   ``record_lead`` s before the stream;
5. the servoJ stream at the task's rate with the task's lookahead and gain, as the
   exported ur-rtde script streams it, then ``settle`` s of the arm held at the last pose
   (servoJ to it each period);
6. servoStop, stopScript, and the recording turned into an execution recording
   (skillbus.runs.execution) that names the run and the job.

What ends an execution early is returned, never retried here: a protective stop, an
emergency stop, a program stopped (from the pendant or the dashboard), speed scaling
below 1, a lost connection. :class:`Executed` says which, with the recording of what
the arm did up to then. The link is watched every cycle, since ur_rtde 1.6.5 does not
raise on a network fault: servoJ returns False, or, with the controller unreachable,
goes on returning True while nothing is sent; its receive interface then says it is
not connected (docs/robot.md, "The UR controller emulator"). A blocking moveJ on a link
that dies under it does not return (ur_rtde's); the operator stops the robot worker.

ur_rtde is imported when an arm is first connected, so that the rest of skillbus runs
without it (``pip install 'skillbus[robot]'``). Each execution opens its own RTDE
receive and control interfaces and closes them at its end: nothing of a stopped or
failed execution carries over to the next one (a controller restarted in between is
found again), at the cost of the control script's upload per execution (docs/
benchmarks.md, "The robot worker's overhead").
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.robot.model import N_JOINTS
from skillbus.runs.execution import (
    COLUMNS,
    ROBOT_MODES,
    ROBOT_RUNNING,
    RUNTIME_PLAYING,
    RUNTIME_STATES,
    SAFETY_MODES,
    SAFETY_NORMAL,
    START_WINDOW,
    ExecutionRecording,
    read_execution,
    write_execution,
)
from skillbus.runs.export.limits import limit_violations
from skillbus.runs.export.options import MAX_JOINT_ACCELERATION, MAX_JOINT_SPEED, MAX_SPEED_FRACTION, STOP_DECELERATION

__all__ = ["ArmConfig", "Executed", "URArm", "RECORD_VARIABLES", "ur_rtde_available"]

log = logging.getLogger("skillbus.robot")

#: ur_rtde's RTDEReceiveInterface variables the execution records (RTDE's names; the
#: execution recording keeps those of skillbus.runs.execution.COLUMNS). target_speed_fraction
#: is the pendant's speed slider, which RTDE reports apart from speed_scaling (the
#: trajectory limiter's): the arm runs at their product.
RECORD_VARIABLES = ["timestamp", "target_q", "actual_q", "actual_qd", "safety_mode", "robot_mode", "runtime_state",
                    "speed_scaling", "target_speed_fraction"]
#: Safety modes of an emergency stop (UR's RTDE guide).
EMERGENCY_STOPS = (6, 7)
PROTECTIVE_STOP = 3
#: s the end of an execution may take to close ur_rtde's interfaces (each disconnect takes 0.5 s).
CLOSE_TIMEOUT = 5.0


def ur_rtde_available() -> bool:
    try:
        import rtde_control  # noqa: F401
        import rtde_receive  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class ArmConfig:
    """How `skillbus robot` drives its arm.

    Attributes
    ----------
    host : str
        The UR controller's address.
    speed_fraction : float
        moveJ to the first pose at this share of the joint speed and acceleration limits
        (0, 0.5], as the export's ``--speed-fraction``.
    record_lead : float
        s the recording runs, the arm at rest at the first pose, before the first servoJ.
    settle : float
        s recorded after the skill's last servoJ, the last pose commanded each period while
        the arm comes to rest there.
    recordings : Path
        Folder where every execution recording is kept (the learner keeps its own copy).
    max_servoj_gap : float, optional
        s that two servoJ of a stream may be apart (None: 2.5 control periods). A robot PC
        that falls further behind makes the controller hold a stale target and then jump
        to the late one: the arm does not execute the skill's timing, and the execution is
        not learned from (:meth:`URArm.late_stream`).
    """

    host: str
    speed_fraction: float = 0.1
    record_lead: float = 0.1
    settle: float = 0.25
    recordings: Path = field(default_factory=lambda: Path("robot-recordings"))
    max_servoj_gap: float | None = None

    def __post_init__(self) -> None:
        from skillbus.errors import UsageError

        if not 0 < self.speed_fraction <= MAX_SPEED_FRACTION:
            raise UsageError(f"--speed-fraction is {self.speed_fraction!r}, expected (0, {MAX_SPEED_FRACTION:g}]")
        for name in ("record_lead", "settle"):
            if not 0 <= getattr(self, name) <= 5:
                raise UsageError(f"{name} is {getattr(self, name)!r}, expected 0 to 5 s")
        if self.max_servoj_gap is not None and not 0 < self.max_servoj_gap <= 10:
            raise UsageError(f"--max-servoj-gap is {1e3 * self.max_servoj_gap!r} ms, expected more than 0 and at "
                             "most 10000 ms")


@dataclass(frozen=True)
class Executed:
    """The outcome of one execution.

    Attributes
    ----------
    error : str
        Empty when the execution completed; otherwise its cause, for a person (it starts
        with the kind: "protective stop", "emergency stop", "program stopped", "speed
        scaling", "lost connection", "refused").
    path : Path or None
        The execution recording (None: the arm did not move, nothing was recorded).
    recording : ExecutionRecording or None
        Its contents, read back.
    seconds : dict
        Wall time of the parts: connect, movej, stream, settle, finish (s).
    servoj_gap : float
        The longest time between two servoJ of the skill's stream (s; 0 before two were sent).
    """

    error: str
    path: Path | None = None
    recording: ExecutionRecording | None = None
    seconds: dict = field(default_factory=dict)
    servoj_gap: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.error


class _Lost(Exception):
    """ur_rtde raised: the connection to the controller is gone."""


class URArm:
    """A physical UR, one execution at a time (the module docstring)."""

    def __init__(self, config: ArmConfig) -> None:
        self.config = config
        config.recordings.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------ one execution
    def execute(self, q_cmd: np.ndarray, rate: float, lookahead: float, gain: float, header: dict,
                name: str) -> Executed:
        """Execute the commanded positions ``q_cmd`` (n, 6), one row per 1 / ``rate`` s.

        ``header`` holds the execution recording's run keys (run, run_path, task,
        task_digest, policy, update, time_scale); ``name`` is the recording's file name in
        ``config.recordings``.
        """
        q_cmd = np.asarray(q_cmd, dtype=float)
        dt = 1.0 / rate
        t = np.arange(len(q_cmd)) * dt
        problems = limit_violations(t, q_cmd, rate)
        if problems:
            return Executed("refused before moving: the trajectory breaks the arm's limits: "
                            + "; ".join(p.describe() for p in problems))
        try:
            import rtde_control
            import rtde_receive
        except ImportError:
            return Executed("refused: ur_rtde is not installed on the robot PC (pip install 'skillbus[robot]')")
        cfg = self.config
        seconds: dict[str, float] = {}
        clock = time.perf_counter()
        rtde_file = Path(tempfile.mkstemp(prefix="ur_rtde-", suffix=".csv", dir=cfg.recordings)[1])
        gap = 0.0  # s, the longest time between two servoJ of the stream
        receive = control = None
        run: dict[str, Any] = {"outcome": "not started", "streamed": 0, "start": None, "recording": False}
        error = ""
        try:
            try:
                receive = rtde_receive.RTDEReceiveInterface(cfg.host, rate, RECORD_VARIABLES)
                problem = self._state_problem(receive)
                if problem:
                    return Executed(f"refused before moving: {problem}")
                control = rtde_control.RTDEControlInterface(cfg.host, rate)
            except RuntimeError as exc:
                return Executed(f"lost connection: cannot connect to the controller at {cfg.host}: {exc}")
            seconds["connect"] = time.perf_counter() - clock
            clock = time.perf_counter()
            speed = cfg.speed_fraction * MAX_JOINT_SPEED
            acceleration = cfg.speed_fraction * MAX_JOINT_ACCELERATION
            if not self._call(control.moveJ, q_cmd[0].tolist(), speed, acceleration):
                run["outcome"] = "moveJ to the first pose failed"
                error = self._cause(receive, control, "moveJ to the first pose was refused")
                return Executed(error, seconds=seconds)
            seconds["movej"] = time.perf_counter() - clock
            clock = time.perf_counter()
            receive.startFileRecording(str(rtde_file), RECORD_VARIABLES)
            run["recording"] = True
            time.sleep(cfg.record_lead)
            run["outcome"] = "interrupted during the stream"
            sent = None  # when the last servoJ of the stream returned
            for k, q in enumerate(q_cmd):
                t0 = control.initPeriod()
                ok = self._call(control.servoJ, q.tolist(), 0.0, 0.0, dt, lookahead, gain)
                now = time.perf_counter()
                if sent is not None:
                    gap = max(gap, now - sent)
                sent = now
                if not ok:
                    run["outcome"] = f"servoJ refused at sample {k} (t = {k * dt:.3f} s)"
                    error = self._cause(receive, control, f"servoJ refused at t = {k * dt:.3f} s of the skill")
                    break
                if k == 0:
                    run["start"] = receive.getTimestamp()  # the skill's t = 0, within a controller cycle
                run["streamed"] = k + 1
                if not receive.isConnected():  # ur_rtde's servoJ may go on returning True on a dead link
                    run["outcome"] = f"lost connection at sample {k}"
                    error = (f"lost connection: the RTDE link to {cfg.host} went down at t = {k * dt:.3f} s of the "
                             "skill (the arm stops when its stream stops)")
                    break
                scaling = receive.getSpeedScaling() * receive.getTargetSpeedFraction()
                if scaling < 1.0 - 1e-6:
                    run["outcome"] = f"speed scaling {scaling:.3g} at sample {k}"
                    error = (f"speed scaling: the arm was slowed to {scaling:.3g} of the skill's speed at t = "
                             f"{k * dt:.3f} s (the pendant's speed slider, or reduced mode); the execution was "
                             "stopped, since it no longer follows the skill's timing")
                    # A stop reports a speed scaling of 0 too, often a cycle before the next servoJ
                    # is refused: then the stop is the cause, not the slider.
                    problem = self._state_problem(receive)
                    if problem and not problem.startswith("speed scaling"):
                        run["outcome"] = (f"{problem.split(':', 1)[0]} at sample {k} (t = {k * dt:.3f} s, speed "
                                          f"scaling {scaling:.3g})")
                        error = f"{problem} (speed scaling {scaling:.3g} at t = {k * dt:.3f} s of the skill)"
                    break
                control.waitPeriod(t0)
            seconds["stream"] = time.perf_counter() - clock
            clock = time.perf_counter()
            if not error:
                run["outcome"] = "interrupted while settling"
                # The last pose goes on being commanded each period, as the controller holds it
                # anyway: the settle is a stream too, never a stream whose next command is late.
                last = q_cmd[-1].tolist()
                for _ in range(int(round(cfg.settle * rate))):
                    t0 = control.initPeriod()
                    if not self._call(control.servoJ, last, 0.0, 0.0, dt, lookahead, gain):
                        break  # a stop while settling: named just below
                    control.waitPeriod(t0)
                problem = self._state_problem(receive)
                if problem:
                    error = self._cause(receive, control, f"after the stream: {problem}")
                else:
                    run["outcome"] = "completed"
            seconds["settle"] = time.perf_counter() - clock
        except _Lost as exc:
            error = f"lost connection to the controller at {cfg.host} during the execution: {exc}"
            run["outcome"] = "lost connection"
        finally:
            clock = time.perf_counter()
            self._close(receive, control, run["recording"], lost=error.startswith("lost connection")
                        or run["outcome"] == "lost connection")
            seconds["finish"] = time.perf_counter() - clock
        path = recording = None
        if run["recording"]:
            path, recording = self._write(rtde_file, run, rate, lookahead, gain, len(q_cmd), header, name)
            if recording is None and not error:
                error = "lost connection: the RTDE recording holds no sample of the skill"
        with contextlib.suppress(OSError):
            os.remove(rtde_file)
        return Executed(error, path, recording, seconds, gap)

    def late_stream(self, done: Executed, rate: float) -> str:
        """Why a completed execution's stream was too late to learn from ("" when it was not):
        two servoJ further apart than ``max_servoj_gap``."""
        gap = done.servoj_gap
        limit = 2.5 / rate if self.config.max_servoj_gap is None else self.config.max_servoj_gap
        if gap <= limit:
            return ""
        return (f"the robot PC sent two servoJ {1e3 * gap:.1f} ms apart, expected at most {1e3 * limit:.1f} ms "
                f"(--max-servoj-gap; the stream's period is {1e3 / rate:.1f} ms): the controller held a stale "
                "target meanwhile, so the arm did not execute the skill's timing (a starved robot PC)")

    # ------------------------------------------------------------ helpers
    @staticmethod
    def _call(method: Any, *args: Any) -> bool:
        """A ur_rtde command; _Lost when ur_rtde raises (it does when the link is gone)."""
        try:
            return bool(method(*args))
        except RuntimeError as exc:
            raise _Lost(str(exc)) from None

    @staticmethod
    def _state_problem(receive: Any) -> str:
        """Why the arm cannot execute now ("" when it can)."""
        try:
            if not receive.isConnected():
                return "lost connection: the RTDE receive interface is not connected"
            safety = int(receive.getSafetyMode())
            robot_mode = int(receive.getRobotMode())
            scaling = float(receive.getSpeedScaling()) * float(receive.getTargetSpeedFraction())
        except RuntimeError as exc:
            return f"lost connection: {exc}"
        if safety == PROTECTIVE_STOP:
            return ("protective stop: the arm is protective-stopped; find the cause, unlock it on the pendant "
                    "(or the dashboard's 'unlock protective stop') and resume the run")
        if safety in EMERGENCY_STOPS:
            return f"emergency stop: safety mode {safety} ({SAFETY_MODES[safety]}); release it and power the arm on"
        if safety != SAFETY_NORMAL:
            return f"safety mode {safety} ({SAFETY_MODES.get(safety, 'unknown')}), expected {SAFETY_NORMAL} (normal)"
        if robot_mode != ROBOT_RUNNING:
            return (f"robot mode {robot_mode} ({ROBOT_MODES.get(robot_mode, 'unknown')}), expected {ROBOT_RUNNING} "
                    "(running): power the arm on and release its brakes")
        if scaling < 1.0 - 1e-6:
            return (f"speed scaling: {scaling:.3g}, expected 1 (set the pendant's speed slider to 100 %); a slowed "
                    "arm does not execute the skill's timing")
        return ""

    def _cause(self, receive: Any, control: Any, what: str) -> str:
        """The cause of a refused command, as the controller reports it."""
        time.sleep(0.05)  # a stop is reported within a few controller cycles of the refusal
        problem = self._state_problem(receive)
        if problem:
            return f"{problem} ({what})"
        try:
            running = bool(control.isProgramRunning())
            runtime = int(receive.getRuntimeState())
        except RuntimeError as exc:
            return f"lost connection to the controller ({what}): {exc}"
        if not running or runtime != RUNTIME_PLAYING:
            return (f"program stopped: runtime state {runtime} ({RUNTIME_STATES.get(runtime, 'unknown')}), the "
                    f"control script no longer runs (stopped from the pendant or the dashboard?) ({what})")
        return f"lost connection: the controller refused the command and reports no stop ({what})"

    def _close(self, receive: Any, control: Any, recording: bool, lost: bool = False) -> None:
        """Stop the servo stream and the control script, end the recording; never raises,
        and returns within CLOSE_TIMEOUT s: on a dead link ur_rtde's servoStop does not
        return (1.6.5), so it is not sent then (the controller stops an arm whose stream
        stopped), and the interfaces are closed on a thread that is left behind if they hang."""

        def close() -> None:
            if control is not None:
                try:
                    dead = lost or not control.isConnected() or (receive is not None and not receive.isConnected())
                except Exception:
                    dead = True
                calls = [control.disconnect] if dead else [lambda: control.servoStop(STOP_DECELERATION),
                                                            control.stopScript, control.disconnect]
                for call in calls:
                    try:
                        call()
                    except Exception as exc:  # a dead link: nothing more to stop
                        log.debug("closing the control interface: %s", exc)
            if receive is not None:
                if recording:
                    with contextlib.suppress(Exception):
                        receive.stopFileRecording()
                with contextlib.suppress(Exception):
                    receive.disconnect()

        closer = threading.Thread(target=close, name="ur_rtde-close", daemon=True)
        closer.start()
        closer.join(CLOSE_TIMEOUT)
        if closer.is_alive():
            log.warning("ur_rtde did not close its interfaces to %s within %g s (a dead link?); they are left behind",
                        self.config.host, CLOSE_TIMEOUT)

    def _write(self, rtde_file: Path, run: dict, rate: float, lookahead: float, gain: float, n: int,
               header: dict, name: str) -> tuple[Path | None, ExecutionRecording | None]:
        """ur_rtde's recording from the skill's start on, as an execution recording; read back."""
        rows = _recorded_rows(rtde_file, run["start"])
        if not rows:
            return None, None
        data = np.array(rows, dtype=float)
        path = self.config.recordings / name
        j = N_JOINTS
        write_execution(
            path,
            {**header, "export_rate": repr(float(rate)), "lookahead": repr(float(lookahead)),
             "gain": repr(float(gain)), "skill_duration": repr((n - 1) / rate), "skill_start": repr(float(run["start"])),
             "streamed": run["streamed"], "outcome": " ".join(str(run["outcome"]).split())},
            data[:, 0], data[:, 1:1 + j], data[:, 1 + j:1 + 2 * j], data[:, 1 + 2 * j:1 + 3 * j],
            data[:, -4].astype(int), data[:, -3].astype(int), data[:, -2].astype(int), data[:, -1],
            title=f"run {header['run']}, {name}, by skillbus robot on {self.config.host}",
        )
        return path, read_execution(path)


def _recorded_rows(path: Path, start: float | None) -> list[list[float]]:
    """COLUMNS of each package ur_rtde recorded in ``path``, from START_WINDOW s before the
    skill's start stamp on (the stamp may be that much off; a cut last line, written as
    the recorder stopped, is left out)."""
    if start is None or not path.exists():
        return []
    rows = []
    with open(path) as f:
        names = f.readline().strip().split(",")
        try:
            order = [names.index(c) for c in COLUMNS]
        except ValueError:
            return []
        for line in f:
            if not line.endswith("\n"):
                break
            values = line.strip().split(",")
            if len(values) != len(names):
                continue
            try:
                row = [float(values[i]) for i in order]
            except ValueError:
                continue
            if row[0] >= start - START_WINDOW - 1e-6:
                rows.append(row)
    return rows
