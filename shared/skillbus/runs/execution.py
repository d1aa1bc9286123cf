"""Execution recordings: what one execution of an exported skill on a UR leaves (format in
docs/robot.md, "Execution recordings").

An execution recording is an RTDE CSV, the columns named as ur_rtde's
``startFileRecording`` names them (so `skillbus demos import` and RTDE tools read it),
one row per RTDE sample at the control rate::

    # skillbus execution recording: the ur-rtde script of run paper_5_1_ilc_s0 (...)
    # format: skillbus-execution
    # version: 1
    # units: rad
    # run: paper_5_1_ilc_s0_20261220-120000-000000
    # task_digest: 3f...                  (the full digest, 64 hex digits)
    # ...
    timestamp,target_q_0,...,target_q_5,actual_q_0,...,actual_qd_5,safety_mode,robot_mode,runtime_state,speed_scaling
    1234.504,0.19942209,...

The ``# key: value`` lines before the column header name the run and the export (the
keys of :data:`HEADER_KEYS`); ``skill_start`` is the controller timestamp of the skill's
t = 0, the RTDE sample read right after the first servoJ of the stream; the samples
start :data:`START_WINDOW` s before it (the stamp may be that much off). The exported
ur-rtde script (:mod:`skillbus.runs.export.ur_rtde_program`) writes these files on the
robot PC with its own few lines of code (it imports nothing of skillbus);
:func:`write_execution` writes the same format here (a simulated execution, tests).

:func:`read_execution` parses a file (:class:`ExecutionError` naming the file and the
line), :func:`execution_problems` judges it against the run it names (the task digest,
a complete execution: no stop, full speed, the whole skill covered), and
:func:`executed_on_grid` resamples what the arm did on the task's control grid.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skillbus.errors import SkillbusError
from skillbus.learn.rollout import RolloutResult, commanded_trajectory
from skillbus.robot.model import N_JOINTS
from skillbus.robot.sim import Execution, servo_target
from skillbus.runs.export.text import safe
from skillbus.task.costs import CostResult, via_point_cost
from skillbus.task.spec import Task

__all__ = [
    "FORMAT", "VERSION", "COLUMNS", "HEADER_KEYS", "ExecutionError", "ExecutionRecording",
    "read_execution", "write_execution", "execution_problems", "executed_on_grid", "start_offset",
    "executed_cost", "executed_rollout", "recording_problems", "with_header", "run_name",
]

FORMAT = "skillbus-execution"
VERSION = 1
_VECTORS = ("target_q", "actual_q", "actual_qd")
_STATES = ("safety_mode", "robot_mode", "runtime_state", "speed_scaling")
#: The columns, in order: RTDE's output names (ur_rtde's startFileRecording header).
COLUMNS = ("timestamp", *(f"{v}_{i}" for v in _VECTORS for i in range(N_JOINTS)), *_STATES)
#: The header's keys, in order, and what each holds.
HEADER_KEYS = {
    "format": f"{FORMAT!r}",
    "version": f"{VERSION}",
    "units": "rad (rad/s for actual_qd)",
    "run": "the run folder's name",
    "run_path": "the run folder as the export read it",
    "task": "the task's name",
    "task_digest": "the task's digest (run.json's task_digest)",
    "policy": "final or best",
    "update": "the exported policy's update",
    "export_rate": "Hz of the servoJ stream",
    "time_scale": "the export's --time-scale",
    "lookahead": "servoJ's lookahead_time (s)",
    "gain": "servoJ's gain",
    "skill_duration": "s from the first to the last servoJ",
    "skill_start": "controller timestamp (s) of the skill's t = 0",
    "streamed": "servoJ commands sent",
    "outcome": "completed, or what ended the stream",
}
#: RTDE's values for an arm that executes the program at full speed.
SAFETY_NORMAL = 1
ROBOT_RUNNING = 7
RUNTIME_PLAYING = 2
#: RTDE's names of the values (UR's RTDE guide; ur_rtde's getSafetyMode, getRobotMode, getRuntimeState).
SAFETY_MODES = {1: "normal", 2: "reduced", 3: "protective stop", 4: "recovery", 5: "safeguard stop",
                6: "system emergency stop", 7: "robot emergency stop", 8: "violation", 9: "fault",
                10: "validate joint id", 11: "undefined safety mode", 12: "automatic mode safeguard stop",
                13: "system three-position enabling stop"}
ROBOT_MODES = {-1: "no controller", 0: "disconnected", 1: "confirm safety", 2: "booting", 3: "power off",
               4: "power on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating firmware"}
RUNTIME_STATES = {0: "stopping", 1: "stopped", 2: "playing", 3: "pausing", 4: "paused", 5: "resuming"}
#: s: a sample this close to a grid time is taken as the sample at that time (RTDE's
#: timestamps are whole controller steps, 2 or 8 ms; a timestamp minus skill_start
#: differs from k / rate by float rounding only).
ON_GRID = 1e-6
#: Largest gap between two samples within the skill, in periods of the task's grid:
#: one lost sample is interpolated over, more are refused.
MAX_GAP_PERIODS = 2.0
#: Lowest speed scaling of a complete execution (the pendant's slider at 100 %).
FULL_SPEED = 1.0 - 1e-6


class ExecutionError(SkillbusError, ValueError):
    """An execution recording that cannot be read or cannot be learned from; the message
    names the file and the cause."""


@dataclass(frozen=True)
class ExecutionRecording:
    """One execution recording, as read.

    Attributes
    ----------
    source : str
        The file.
    header : dict of str to str
        The ``# key: value`` lines.
    timestamp : array, shape (n,)
        Controller time (s).
    target_q, actual_q, actual_qd : arrays, shape (n, 6)
        rad, rad, rad/s.
    safety_mode, robot_mode, runtime_state : arrays of int, shape (n,)
    speed_scaling : array, shape (n,)
    """

    source: str
    header: dict
    timestamp: np.ndarray
    target_q: np.ndarray
    actual_q: np.ndarray
    actual_qd: np.ndarray
    safety_mode: np.ndarray
    robot_mode: np.ndarray
    runtime_state: np.ndarray
    speed_scaling: np.ndarray

    @property
    def n_samples(self) -> int:
        return int(self.timestamp.shape[0])

    def number(self, key: str) -> float:
        """A header value as a float; ExecutionError if it is not a finite number."""
        value = self.header[key]
        try:
            x = float(value)
        except ValueError:
            x = math.nan
        if not math.isfinite(x):
            raise ExecutionError(f"{self.source}: header '{key}' is {value!r}, expected a finite number")
        return x

    @property
    def skill_time(self) -> np.ndarray:
        """s from the skill's t = 0 (``timestamp - skill_start``), shape (n,)."""
        return self.timestamp - self.number("skill_start")


# ---------------------------------------------------------------------- writing
def _number(x: float) -> str:
    """repr of a float: reads back bit for bit."""
    return repr(float(x))


def write_execution(path: str | os.PathLike, header: dict, timestamp: np.ndarray, target_q: np.ndarray,
                    actual_q: np.ndarray, actual_qd: np.ndarray, safety_mode: np.ndarray | int = SAFETY_NORMAL,
                    robot_mode: np.ndarray | int = ROBOT_RUNNING, runtime_state: np.ndarray | int = RUNTIME_PLAYING,
                    speed_scaling: np.ndarray | float = 1.0, title: str = "") -> Path:
    """Write an execution recording (the module docstring), every float as its repr.

    Parameters
    ----------
    header : dict
        Values of HEADER_KEYS but ``format``, ``version`` and ``units`` (written here).
    timestamp : array, shape (n,)
    target_q, actual_q, actual_qd : arrays, shape (n, 6)
    safety_mode, robot_mode, runtime_state, speed_scaling : arrays of shape (n,), or one value for all rows
    """
    t = np.asarray(timestamp, dtype=float)
    n = t.shape[0]
    vectors = [np.asarray(a, dtype=float).reshape(n, N_JOINTS) for a in (target_q, actual_q, actual_qd)]
    states = [np.broadcast_to(np.asarray(s), (n,)) for s in (safety_mode, robot_mode, runtime_state)]
    scaling = np.broadcast_to(np.asarray(speed_scaling, dtype=float), (n,))
    missing = [k for k in HEADER_KEYS if k not in ("format", "version", "units") and k not in header]
    if missing:
        raise ValueError(f"the header lacks {', '.join(missing)}")
    fields = {"format": FORMAT, "version": VERSION, "units": "rad", **header}
    lines = [f"# skillbus execution recording{': ' + title if title else ''}"]
    lines += [f"# {k}: {fields[k]}" for k in HEADER_KEYS]
    lines.append(",".join(COLUMNS))
    for i in range(n):
        row = [_number(t[i])] + [_number(v) for a in vectors for v in a[i]]
        row += [str(int(s[i])) for s in states] + [_number(scaling[i])]
        lines.append(",".join(row))
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def with_header(text: bytes, changes: dict) -> bytes:
    """An execution recording's bytes with the header values of ``changes`` replaced
    (keys of HEADER_KEYS; the samples untouched, byte for byte). A learner keeping a
    robot's execution names in it the run and policy that were executed."""
    unknown = [k for k in changes if k not in HEADER_KEYS or k in ("format", "version", "units")]
    if unknown:
        raise ValueError(f"header keys {', '.join(unknown)} cannot be changed (expected some of "
                         f"{', '.join(k for k in HEADER_KEYS if k not in ('format', 'version', 'units'))})")
    lines = text.split(b"\n")
    for i, line in enumerate(lines):
        if not line.startswith(b"#"):
            break
        key = line[1:].split(b":", 1)[0].strip().decode()
        if key in changes:
            lines[i] = f"# {key}: {' '.join(str(changes[key]).split())}".encode()
    return b"\n".join(lines)


# ---------------------------------------------------------------------- reading
def read_execution(path: str | os.PathLike) -> ExecutionRecording:
    """Parse an execution recording; ExecutionError naming the file and line if it is not one."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ExecutionError(f"{source} cannot be read: {exc}") from None
    lines = text.split("\n")
    if text and not text.endswith("\n"):
        raise ExecutionError(f"{source} ends inside line {len(lines)} (no final newline): the recording was cut "
                             "short while it was written; record the execution again")
    header: dict[str, str] = {}
    k = 0
    while k < len(lines) and (not lines[k].strip() or lines[k].lstrip().startswith("#")):
        key, sep, value = lines[k].lstrip()[1:].partition(":")
        if sep and key.strip() and " " not in key.strip():
            header.setdefault(key.strip(), value.strip())
        k += 1
    if header.get("format") != FORMAT:
        raise ExecutionError(f"{source} is not an execution recording: its header has no line '# format: {FORMAT}' "
                             "(the ur-rtde script of `skillbus export` writes these files with --record)")
    if header.get("version") != str(VERSION):
        raise ExecutionError(f"{source} is an execution recording of version {header.get('version')!r}, "
                             f"expected {VERSION}")
    missing = [key for key in HEADER_KEYS if key not in header]
    if missing:
        raise ExecutionError(f"{source}: the header has no {', '.join(missing)} (expected '# key: value' lines "
                             f"for {', '.join(HEADER_KEYS)})")
    if k >= len(lines) or not lines[k].strip():
        raise ExecutionError(f"{source} has no column header after its comments")
    names = [c.strip() for c in lines[k].split(",")]
    absent = [c for c in COLUMNS if c not in names]
    if absent:
        raise ExecutionError(f"{source} line {k + 1}: no column {', '.join(absent[:3])}"
                             f"{' ...' if len(absent) > 3 else ''} (expected {COLUMNS[0]}, target_q_0 .. speed_scaling)")
    index = [names.index(c) for c in COLUMNS]
    rows = []
    for j in range(k + 1, len(lines)):
        if not lines[j].strip() or lines[j].lstrip().startswith("#"):
            continue
        fields = lines[j].split(",")
        if len(fields) != len(names):
            raise ExecutionError(f"{source} line {j + 1} has {len(fields)} fields, expected {len(names)}")
        try:
            rows.append([float(fields[i]) for i in index])
        except ValueError:
            bad = next(i for i in index if not _is_float(fields[i]))
            raise ExecutionError(f"{source} line {j + 1}, column {names[bad]}: {fields[bad].strip()!r} is not "
                                 "a number") from None
    if not rows:
        raise ExecutionError(f"{source} has no samples")
    data = np.array(rows, dtype=float)
    if not np.all(np.isfinite(data)):
        j = int(np.argmax(~np.all(np.isfinite(data), axis=1)))
        raise ExecutionError(f"{source}: sample {j} holds NaN or inf, expected finite values")
    n = N_JOINTS
    return ExecutionRecording(
        source=source, header=header, timestamp=data[:, 0],
        target_q=data[:, 1:1 + n], actual_q=data[:, 1 + n:1 + 2 * n], actual_qd=data[:, 1 + 2 * n:1 + 3 * n],
        safety_mode=data[:, -4].astype(int), robot_mode=data[:, -3].astype(int),
        runtime_state=data[:, -2].astype(int), speed_scaling=data[:, -1],
    )


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------- judging
def _first(mask: np.ndarray) -> int:
    return int(np.argmax(mask))


def execution_problems(rec: ExecutionRecording, task_digest: str, run_name: str, duration: float,
                       control_rate: float, update: int) -> list[str]:
    """Why ``rec`` is not a complete execution of the run's exported final policy (empty: it is).

    Checks, in order: the task digest and the run; the export (the final policy of the
    run's last update, at time scale 1); the stream's outcome; every sample's safety
    mode (normal), robot mode (running), runtime state (playing) and speed scaling (1);
    the skill's span [0, duration] covered, with no gap over MAX_GAP_PERIODS periods.
    """
    src, h = rec.source, rec.header
    if h["task_digest"] != task_digest:
        return [f"{src} is an execution of task digest {h['task_digest'][:16]} (task {h['task']!r}), not of this "
                f"run's task (digest {task_digest[:16]}): it belongs to another task or task version"]
    problems = []
    if h["run"] != run_name:
        problems.append(f"{src} is an execution of run {h['run']!r}, not of {run_name!r}")
    if h["policy"] != "final":
        problems.append(f"{src} executed the run's {h['policy']} policy; an ILC step continues from the final one "
                        "(export without --best)")
    if rec.number("update") != update:
        problems.append(f"{src} executed update {h['update']} of the run, whose final policy is update {update}")
    if rec.number("time_scale") != 1.0:
        problems.append(f"{src} executed the skill {h['time_scale']}x slower; an ILC step needs the skill at its "
                        "own speed (export without --time-scale)")
    return problems + recording_problems(rec, duration, control_rate)


def recording_problems(rec: ExecutionRecording, duration: float, control_rate: float) -> list[str]:
    """Why ``rec`` is not a complete execution of a skill of ``duration`` s (empty: it is),
    whatever run it names: the stream's outcome; every sample's safety mode (normal),
    robot mode (running), runtime state (playing) and speed scaling (1) over the skill's
    span; the span [0, duration] covered, with no gap over MAX_GAP_PERIODS periods."""
    src, h = rec.source, rec.header
    problems: list[str] = []
    if h["outcome"] != "completed":
        problems.append(f"{src}: the stream did not complete: {h['outcome']}")
    t = rec.skill_time
    # The skill's span (and the cycles its start may be off by, start_offset) is judged; the
    # settling after it is not: a program stopped once the arm rests at the last pose is fine.
    judged = t <= duration + START_WINDOW + 1.0 / control_rate + ON_GRID
    for name, values, good, names in (("safety mode", rec.safety_mode, SAFETY_NORMAL, SAFETY_MODES),
                                      ("robot mode", rec.robot_mode, ROBOT_RUNNING, ROBOT_MODES),
                                      ("runtime state", rec.runtime_state, RUNTIME_PLAYING, RUNTIME_STATES)):
        bad = (values != good) & judged
        if bad.any():
            i = _first(bad)
            problems.append(f"{src}: {name} {values[i]} ({names.get(int(values[i]), 'unknown')}) at t = {t[i]:.3f} s "
                            f"of the skill (sample {i}), expected {good} ({names[good]}) throughout: the execution "
                            "was stopped or interrupted")
    slow = (rec.speed_scaling < FULL_SPEED) & judged
    if slow.any():
        i = _first(slow)
        problems.append(f"{src}: speed scaling {rec.speed_scaling[i]:.3g} at t = {t[i]:.3f} s of the skill (sample {i}),"
                        " expected 1 throughout: the arm was slowed (the pendant's speed slider, reduced mode), so it "
                        "did not execute the skill's timing")
    if np.any(np.diff(rec.timestamp) < 0):
        i = _first(np.diff(rec.timestamp) < 0) + 1
        problems.append(f"{src}: timestamps go back at sample {i}, expected them in order")
        return problems
    if t[0] > ON_GRID or t[-1] < duration - ON_GRID:
        problems.append(f"{src} covers {t[0]:.3f} .. {t[-1]:.3f} s of the skill, expected 0 .. {duration:.3f} s: "
                        "the recording is cut short")
        return problems
    inside = (t >= -ON_GRID) & (t <= duration + ON_GRID)
    span = np.unique(t[inside])
    edges = np.concatenate([[t[t < -ON_GRID].max()] if (t < -ON_GRID).any() else [], span,
                            [t[t > duration + ON_GRID].min()] if (t > duration + ON_GRID).any() else []])
    gaps = np.diff(edges)
    limit = MAX_GAP_PERIODS / control_rate + ON_GRID
    if gaps.size and gaps.max() > limit:
        i = int(np.argmax(gaps))
        problems.append(f"{src} has no sample from t = {edges[i]:.3f} to {edges[i + 1]:.3f} s of the skill "
                        f"({gaps[i] * control_rate:.1f} periods at {control_rate:g} Hz), expected at most "
                        f"{MAX_GAP_PERIODS:g}: samples were lost")
    return problems


#: s by which a recording's start stamp may be off either way (:func:`start_offset`); a
#: recording keeps the RTDE samples of this long before the stamp too. The stamp read
#: after the first servoJ was found 1 to 3 cycles old, and once a cycle new, on a loaded
#: 2-core machine (125 Hz); 0.1 s is 12 cycles at 125 Hz, 50 at 500 Hz.
START_WINDOW = 0.1


def start_offset(rec: ExecutionRecording, expected_target: np.ndarray, t_grid: np.ndarray,
                 max_cycles: int | None = None) -> float:
    """Seconds to add to ``skill_start`` so that the recorded target_q lines up with
    ``expected_target``, the controller's target for the exported command on ``t_grid``.

    ``skill_start`` is the timestamp ur_rtde's receive interface held just after the first
    servoJ, which may be a few controller cycles old. The offset is the whole number of
    control cycles, within +-``max_cycles`` (default :data:`START_WINDOW`), of least squared
    difference between the two targets over the grid's interior; 0 on a tie (a recording
    stamped exactly keeps its times).
    """
    t_grid = np.asarray(t_grid, dtype=float)
    dt = float(t_grid[1] - t_grid[0])
    if max_cycles is None:
        max_cycles = max(1, int(round(START_WINDOW / dt)))
    inner = t_grid[max_cycles: len(t_grid) - max_cycles]
    expected = np.asarray(expected_target, dtype=float)[max_cycles: len(t_grid) - max_cycles]
    t = rec.skill_time
    keep = np.concatenate([[True], np.diff(rec.timestamp) > 0])
    best = (np.inf, 0)
    for shift in sorted(range(-max_cycles, max_cycles + 1), key=abs):
        times = inner + shift * dt
        if times[0] < t[keep][0] - ON_GRID or times[-1] > t[keep][-1] + ON_GRID:
            continue
        got = np.column_stack([np.interp(times, t[keep], rec.target_q[keep][:, j]) for j in range(N_JOINTS)])
        error = float(np.sum((got - expected) ** 2))
        if error < best[0]:
            best = (error, shift)
    return best[1] * dt


def executed_on_grid(rec: ExecutionRecording, t_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """actual_q and actual_qd at the task's control times (the skill's t = 0 at skill_start).

    A sample within ON_GRID of a grid time is taken as it is (a recording at the task's
    rate: the values bit for bit); between samples, linear interpolation. Repeated
    timestamps (the same RTDE package read twice) count once, the first.

    Returns
    -------
    q, qd : arrays, shape (len(t_grid), 6)
    """
    t = rec.skill_time
    keep = np.concatenate([[True], np.diff(rec.timestamp) > 0])
    t, q_rec, qd_rec = t[keep], rec.actual_q[keep], rec.actual_qd[keep]
    q = np.empty((len(t_grid), N_JOINTS))
    qd = np.empty_like(q)
    for k, tk in enumerate(np.asarray(t_grid, dtype=float)):
        i = int(np.searchsorted(t, tk))
        near = [j for j in (i - 1, i) if 0 <= j < len(t) and abs(t[j] - tk) <= ON_GRID]
        if near:
            j = min(near, key=lambda j: abs(t[j] - tk))
            q[k], qd[k] = q_rec[j], qd_rec[j]
            continue
        if i == 0 or i == len(t):
            raise ExecutionError(f"{rec.source} has no sample around t = {tk:.3f} s of the skill")
        s = (tk - t[i - 1]) / (t[i] - t[i - 1])
        q[k] = (1.0 - s) * q_rec[i - 1] + s * q_rec[i]
        qd[k] = (1.0 - s) * qd_rec[i - 1] + s * qd_rec[i]
    return q, qd


# ---------------------------------------------------------------------- costing
def executed_cost(task: Task, weights: np.ndarray, q: np.ndarray, qd: np.ndarray) -> CostResult:
    """The cost of an executed motion of policy ``weights``, as a roll-out's (no protective stop).

    Parameters
    ----------
    weights : array, shape (n_weights,)
    q, qd : arrays, shape (n_steps, 6)
        Executed positions and velocities on the task's control grid.
    """
    _, _, qdd_cmd = commanded_trajectory(task, weights)
    qdd = np.gradient(qd, task.sim.control_dt, axis=0)  # the simulator's Execution.qdd
    return via_point_cost(q, qd, qdd, qdd_cmd, task.sim.control_rate, [v.time for v in task.via_points],
                          np.array([v.q for v in task.via_points]), np.array(task.skill.goal), task.cost)


def executed_rollout(task: Task, weights: np.ndarray, rec: ExecutionRecording) -> tuple[RolloutResult, float]:
    """The roll-out ``rec`` shows of policy ``weights``: costed as a simulated roll-out is.

    The recording's start is lined up with the controller's target for this command
    (:func:`start_offset`: a stale first timestamp), actual_q and actual_qd are taken on
    the task's control grid (:func:`executed_on_grid`) and costed by
    :func:`executed_cost`. The execution's ``torque`` is zeros (an execution recording
    holds none), its ``q_target`` the recorded target_q on the grid. `skillbus robot`
    answers a job with this, and `skillbus learn --from-execution` steps from it: the
    same recording gives both the same numbers, bit for bit.

    Returns
    -------
    result : RolloutResult
        With its execution and commanded positions.
    offset : float
        Seconds added to ``skill_start`` (:func:`start_offset`).
    """
    q_cmd, _, _ = commanded_trajectory(task, weights)
    t_grid = task.time_grid()
    offset = start_offset(rec, servo_target(q_cmd, q_cmd[0], task.sim), t_grid)
    grid = t_grid + offset
    q, qd = executed_on_grid(rec, grid)
    cost = executed_cost(task, weights, q, qd)
    t = rec.skill_time
    keep = np.concatenate([[True], np.diff(rec.timestamp) > 0])
    target = np.column_stack([np.interp(grid, t[keep], rec.target_q[keep][:, j]) for j in range(N_JOINTS)])
    execution = Execution(t=np.array(t_grid), q=q, qd=qd, qdd=np.gradient(qd, task.sim.control_dt, axis=0),
                          torque=np.zeros_like(q), q_target=target)
    tracking = float(np.abs(q[1:] - q_cmd[1:]).max())
    return RolloutResult(cost, tracking, execution, q_cmd), offset


def run_name(path: str | Path) -> str:
    """The name of the run folder ``path`` as an execution recording's header holds it:
    printable, on one line (``# run:`` of HEADER_KEYS)."""
    return " ".join(safe(Path(path).name).split())
