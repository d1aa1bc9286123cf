"""`skillbus export RUN`: a finished run's learned skill, written for a real UR.

    skillbus export runs/x --format urscript  --out skill.script       # servoj stream, 125 Hz (CB3)
    skillbus export runs/x --format ur-rtde   --out skill.py --rate 500  # ur_rtde script, e-Series
    skillbus export runs/x --format csv       --out skill.csv
    skillbus export runs/x --format ros2-yaml --out skill.yaml         # JointTrajectory for ros2_control
    skillbus export runs/x --format ros2      --out skill_bag          # the same, as a rosbag2 (MCAP)

What is exported
----------------
The joint trajectory the learned policy commands: the ProMP of the final weights
(``weights`` in result.npz) or, with ``--best``, of the best noise-free policy
(``best_weights``). result.npz stores the final policy's commanded positions only at the
task's control rate (``q_commanded``) and the best policy's not at all, so the
trajectory is recomputed from the weights and resampled to the export rate **with the
ProMP itself**: its basis functions are evaluated at the export times, which gives the
policy's exact positions and analytic velocities at any rate, with no interpolation
error. This is the computation of :func:`skillbus.learn.rollout.commanded_trajectory` at
other times; it is done with :mod:`skillbus.primitives.promp` directly so that exporting loads no
physics engine, and for the final policy it is checked against the stored
``q_commanded`` (a result.npz whose weights and commanded trajectory disagree is refused).
``time_scale`` plays the same path that many times slower (speeds / s, accelerations
/ s^2): the way to run a skill at reduced speed on a servoj stream (docs/robot.md).

What is checked, before anything is written
-------------------------------------------
- the run finished (run.json ``status``), its task.toml matches the run's digest, and
  the exported policy did not end in a protective stop in the simulation;
- every sample within the UR5's joint position limits (the URDF's);
- joint speed <= pi rad/s and acceleration <= 40 rad/s^2 (the UR profiles' limits,
  ur_rtde's), by finite differences of the written positions at the export rate, with
  the arm at rest before the first sample and after the last: the stream starts from
  standstill at the first pose (after the move there) and the arm stops at the last.
The values checked are the written ones (positions rounded to 1e-8 rad). A refusal
names the joint, the time, the value and the limit (:class:`ExportError`). Files are
written through a temporary file and an atomic rename, so a reader (or a robot) never
sees half a program. No output carries a time stamp: the same run and options give the
same bytes.

The ROS 2 formats
-----------------
``ros2-yaml`` and ``ros2`` carry the same trajectory_msgs/msg/JointTrajectory for
ros2_control's joint_trajectory_controller, built once by :func:`joint_trajectory_points`:
the UR5's six joint names; point 0 the first pose at rest ``approach_time`` after the
start (the controller moves there from wherever the arm is); the skill's samples after
it with the ProMP's velocities, the last at rest; ``header.stamp`` 0 (the controller
starts the trajectory when it receives it). ``ros2-yaml`` writes it as the YAML that
``ros2 topic pub`` takes. ``ros2`` writes it as a rosbag2 folder for ``ros2 bag play``:
``metadata.yaml`` and ``<folder name>.mcap`` (MCAP storage, rosbag2 metadata version 8,
whose QoS string ROS 2 Humble's rosbag2 reads too), one CDR message on
:data:`ROS2_TOPIC` at bag time :data:`BAG_TIME_NS`, no QoS profile recorded (the
player's default, reliable and volatile, is what the controller subscribes with). Its
values are those of the YAML, bit for bit (the float64 of each written decimal). The
folder given to ``--out`` must not exist or be empty (there is no ``--force``: an
export never deletes anything); the bag is written in a temporary folder next to it,
its files fsynced, and renamed into place. The same run, options and folder name give
the same bytes (the .mcap names itself after its folder).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Final

import numpy as np

from skillbus.errors import SkillbusError
from skillbus.files import atomic_write
from skillbus.primitives.promp import BasisFunctions, trajectory
from skillbus.robot.model import JOINT_NAMES, N_JOINTS, joint_limits
from skillbus.robot.profiles import GAIN_RANGE, LOOKAHEAD_RANGE, profile_defaults
from skillbus.runs.folder import RunFolder, RunFolderError

__all__ = [
    "FORMATS",
    "ExportError",
    "ExportOptions",
    "ExportResult",
    "LimitViolation",
    "SkillTrajectory",
    "load_trajectory",
    "limit_violations",
    "check_trajectory",
    "JointTrajectoryPoints",
    "joint_trajectory_points",
    "render",
    "ros2_message",
    "write_ros2_bag",
    "export_run",
    "run_command",
]

#: ``--format`` values.
FORMATS = ("urscript", "ur-rtde", "csv", "ros2-yaml", "ros2")
#: Formats streamed with servoj, whose period must be whole controller steps.
STREAM_FORMATS = ("urscript", "ur-rtde")
#: Formats whose ``--out`` is a folder (a rosbag2), not a file.
FOLDER_FORMATS = ("ros2",)

_UR = profile_defaults("ur5-cb3")
#: rad/s, every joint: a UR5's 180 deg/s (the UR profiles' ``max_joint_speed``).
MAX_JOINT_SPEED: float = _UR["max_joint_speed"]
#: rad/s^2, every joint: ur_rtde's UR_JOINT_ACCELERATION_MAX (``max_joint_acceleration``).
MAX_JOINT_ACCELERATION: float = _UR["max_joint_acceleration"]

#: Decimals of every written joint value (1e-8 rad, far below a UR's encoder resolution;
#: at 500 Hz its rounding moves a finite-difference acceleration by < 0.003 rad/s^2).
DECIMALS = 8
#: s, an e-Series controller step; a CB3's is 8 ms. servoj's t is a multiple of it.
CONTROLLER_STEP = 0.002
#: Slowest servoj stream exported (Hz): at 20 ms a sample servoj's look-ahead no longer
#: smooths between samples, and finite differences stop describing what the arm does.
MIN_STREAM_RATE = 50.0
#: Rates of the file formats (csv, ros2-yaml, ros2), Hz.
FILE_RATE_RANGE = (1.0, 1000.0)
#: Largest ``speed_fraction``: the move to the first pose starts wherever the arm is,
#: along a path nobody checked for collisions; more than half the joint limits is not
#: what that move needs.
MAX_SPEED_FRACTION = 0.5
#: Largest ``time_scale``.
MAX_TIME_SCALE = 10.0
#: rad/s^2 of the stopj / servoStop that ends a stream. The stream ends at rest within
#: the acceleration limit (checked), so this stop takes milliseconds; ur_rtde's default.
STOP_DECELERATION = 10.0
#: rad: the ROS 2 formats' first segment (from wherever the arm is to the first pose) is timed
#: so that a move of up to half a turn on any joint stays within ``speed_fraction`` of
#: the joint speed limit (a cubic from rest to rest peaks at 1.5 x its mean speed).
APPROACH_RANGE = math.pi
#: Linux's limit on one command-line argument (MAX_ARG_STRLEN): `ros2 topic pub ...
#: "$(cat skill.yaml)"` fails beyond it.
ARG_MAX_BYTES = 128 * 1024
#: servoj lines beyond which a URScript program is reported as large: programs of a few
#: thousand motion lines have been reported to load slowly or not at all.
LARGE_URSCRIPT_LINES = 5000


#: Most samples one export writes (a 600 s skill at 500 Hz is 300,001).
MAX_SAMPLES = 1_000_000

#: The topic of the ROS 2 formats: UR's ROS 2 driver's scaled_joint_trajectory_controller.
ROS2_TOPIC = "/scaled_joint_trajectory_controller/joint_trajectory"
#: The message type of the ROS 2 formats.
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
#: ns, the ros2 bag's one message's receive time (and so the bag's start): a fixed value,
#: so that the same run gives the same bag; the bag is not a recording of anything.
BAG_TIME_NS = 0
#: rosbag2 metadata version of the ros2 bag: 8 stores the QoS profiles as a YAML string,
#: which ROS 2 Humble's rosbag2 reads too (version 9's YAML list makes it fail); Iron,
#: Jazzy and later read both.
ROSBAG2_VERSION: Final = 8


class ExportError(SkillbusError, ValueError):
    """An export is refused: the run, an option or the trajectory; nothing was written."""


# ---------------------------------------------------------------------- options
@dataclass(frozen=True)
class ExportOptions:
    """A validated `skillbus export` invocation (all but the run and the output path).

    Attributes
    ----------
    format : str
        One of FORMATS.
    rate : float
        Hz of the exported samples: servoj's rate for urscript and ur-rtde (125 for a
        CB3, 500 for an e-Series; the period must be a whole number of 2 ms steps, at
        least 50 Hz), the sample rate of csv, ros2-yaml and ros2 (1 to 1000 Hz).
    lookahead : float
        servoj's lookahead_time (s), UR's range [0.03, 0.2].
    gain : float
        servoj's gain, UR's range [100, 2000].
    speed_fraction : float
        Speed and acceleration of the move to the first pose as a fraction of the joint
        limits (movej / moveJ; ros2-yaml and ros2: the time of the first segment), (0, 0.5].
    time_scale : float
        Play the skill this many times slower, [1, 10].
    best : bool
        Export the best noise-free policy instead of the final one.
    """

    format: str
    rate: float = 125.0
    lookahead: float = 0.1
    gain: float = 300.0
    speed_fraction: float = 0.1
    time_scale: float = 1.0
    best: bool = False

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ExportError(f"--format is {self.format!r}, expected one of {', '.join(FORMATS)}")
        rate = self.rate
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ExportError(f"--rate is {rate!r}, expected a positive rate in Hz")
        if self.format in STREAM_FORMATS:
            steps = 1.0 / (rate * CONTROLLER_STEP)
            if not (abs(steps - round(steps)) < 1e-9 * steps and rate >= MIN_STREAM_RATE - 1e-9 and round(steps) >= 1):
                raise ExportError(
                    f"--rate is {rate:g} Hz, expected a servoj rate whose period is a whole number of 2 ms "
                    f"controller steps, from {MIN_STREAM_RATE:g} to 500 Hz: 125 for a CB3 (or 62.5), "
                    "500 for an e-Series (or 250, 125, ...)")
        else:
            lo, hi = FILE_RATE_RANGE
            if not lo <= rate <= hi:
                raise ExportError(f"--rate is {rate:g} Hz, expected a sample rate in [{lo:g}, {hi:g}] Hz")
        lo, hi = LOOKAHEAD_RANGE
        if not (math.isfinite(self.lookahead) and lo <= self.lookahead <= hi):
            raise ExportError(f"--lookahead is {self.lookahead!r} s, expected servoj's range [{lo}, {hi}] s")
        lo, hi = GAIN_RANGE
        if not (math.isfinite(self.gain) and lo <= self.gain <= hi):
            raise ExportError(f"--gain is {self.gain!r}, expected servoj's range [{lo:g}, {hi:g}]")
        if not (math.isfinite(self.speed_fraction) and 0 < self.speed_fraction <= MAX_SPEED_FRACTION):
            raise ExportError(f"--speed-fraction is {self.speed_fraction!r}, expected a fraction in "
                              f"(0, {MAX_SPEED_FRACTION:g}] of the joint speed and acceleration limits")
        if not (math.isfinite(self.time_scale) and 1.0 <= self.time_scale <= MAX_TIME_SCALE):
            raise ExportError(f"--time-scale is {self.time_scale!r}, expected a factor in [1, {MAX_TIME_SCALE:g}] "
                              "(the skill is played that many times slower)")

    @property
    def movej_speed(self) -> float:
        """rad/s of the move to the first pose."""
        return self.speed_fraction * MAX_JOINT_SPEED

    @property
    def movej_acceleration(self) -> float:
        """rad/s^2 of the move to the first pose."""
        return self.speed_fraction * MAX_JOINT_ACCELERATION

    @property
    def approach_time(self) -> float:
        """s of the ROS 2 formats' first segment (see APPROACH_RANGE)."""
        return 1.5 * APPROACH_RANGE / self.movej_speed


# -------------------------------------------------------------------- the skill
@dataclass(frozen=True)
class SkillTrajectory:
    """The exported samples of one policy and where they come from.

    Attributes
    ----------
    t : array, shape (n,)
        s from the start of the stream, ``k / rate``.
    q : array, shape (n, 6)
        rad, the written positions (rounded to DECIMALS).
    qd : array, shape (n, 6)
        rad/s, the ProMP's analytic velocities at ``t`` (rounded to DECIMALS).
    q_text, qd_text : arrays of str, shape (n, 6)
        The same values as written.
    simulated_servo : (rate, lookahead_time, gain) or None
        How the run's UR profile streamed servoj in simulation (None: profile ideal).
    """

    run: Path
    task: str
    task_digest: str
    algorithm: str
    seed: int
    profile: str
    policy: str
    update: int
    via_point_error: float
    rate: float
    time_scale: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_text: np.ndarray = field(repr=False)
    qd_text: np.ndarray = field(repr=False)
    simulated_servo: tuple[float, float, float] | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        return 1.0 / self.rate

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def describe(self) -> str:
        """One line: what these samples are."""
        slower = f", {self.time_scale:g}x slower" if self.time_scale != 1.0 else ""
        return (f"run {self.run.name}: task {self.task}, {self.algorithm} seed {self.seed}, profile {self.profile}, "
                f"{self.policy} policy (update {self.update}, via-point error {self.via_point_error:.3g} rad); "
                f"{self.n_samples} samples at {self.rate:g} Hz over {self.duration:.3f} s{slower}")


def _fixed(values: np.ndarray) -> np.ndarray:
    """Values as written: fixed-point with DECIMALS (URScript has no exponent notation), -0 as 0."""
    values = np.where(np.abs(values) < 0.5 * 10.0**-DECIMALS, 0.0, values)
    return np.char.mod(f"%.{DECIMALS}f", values)


def _read_run(run: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """run.json and result.npz of a finished run; ExportError (from the folder's
    RunFolderError) if ``run`` is not one."""
    folder = RunFolder(run)
    try:
        return folder.read_meta(finished=True), folder.read_result()
    except RunFolderError as exc:
        raise ExportError(str(exc)) from exc


def load_trajectory(run: str | Path, rate: float = 125.0, best: bool = False,
                    time_scale: float = 1.0) -> SkillTrajectory:
    """The commanded trajectory of a finished run's final (or best) policy at ``rate``.

    Resampled with the ProMP itself (module docstring): positions and analytic velocities
    of the policy's weights at ``t_k = k / rate``, ``k = 0 .. round(duration * time_scale
    * rate)``, the phase running ``time_scale`` times slower. Checks the run (finished,
    task digest, no protective stop of the policy in simulation, weights consistent with
    the stored commanded trajectory), not the limits (:func:`check_trajectory`).
    """
    from skillbus.task.spec import load_task

    run = Path(run)
    meta, arrays = _read_run(run)
    folder = RunFolder(run)
    result = f"{run}/{folder.result_path.name}"  # in messages, as the folder's own (RunFolderError)
    task = load_task(folder.task_path, profile=meta.get("profile_override"))
    if task.digest() != meta.get("task_digest"):
        raise ExportError(f"{run}/task.toml does not match the run's task digest: it was edited after the run")
    policy = "best" if best else "final"
    key = "best_weights" if best else "weights"
    if key not in arrays:
        raise ExportError(f"{result} has no {key}")
    weights = np.asarray(arrays[key], dtype=float)
    n_basis = task.promp.n_basis
    if weights.shape != (task.n_weights,) or not np.all(np.isfinite(weights)):
        raise ExportError(f"{result}: {key} have shape {weights.shape} or non-finite values, "
                          f"expected {task.n_weights} finite weights")
    summary = meta.get("best" if best else "final") or {}
    stop = summary.get("protective_stop")
    if stop:
        what = stop if isinstance(stop, str) else _describe_stop(stop)
        raise ExportError(f"the {policy} policy of {run} ended in a protective stop in simulation ({what}): "
                          "a real UR would stop too; it is not exported")
    basis = BasisFunctions(n_basis, task.skill.duration)
    if not best:
        # The stored commanded trajectory is this computation on the task's grid: a
        # mismatch means result.npz was not written by this skillbus, or was edited.
        q_task, _, _ = trajectory(basis, weights, task.time_grid(), N_JOINTS)
        stored = arrays.get("q_commanded")
        if stored is None or stored.shape != q_task.shape or not np.allclose(stored, q_task, rtol=0, atol=1e-9):
            raise ExportError(f"{result}: the final weights do not give the stored q_commanded; "
                              "the file is inconsistent and is not exported")
    n = round(task.skill.duration * time_scale * rate) + 1
    if n > MAX_SAMPLES:
        raise ExportError(f"{task.skill.duration:g} s x {time_scale:g} at {rate:g} Hz makes {n} samples, expected at "
                          f"most {MAX_SAMPLES}: lower --rate or --time-scale")
    t = np.arange(n) * (1.0 / rate)  # as Task.time_grid(): at the task's rate, its grid bit for bit
    q, qd, _ = trajectory(basis, weights, t / time_scale if time_scale != 1.0 else t, N_JOINTS)
    qd = qd / time_scale
    q_text, qd_text = _fixed(q), _fixed(qd)
    update = int(summary.get("update", 0)) if best else int(meta.get("updates", 0))
    return SkillTrajectory(
        run=run, task=task.name, task_digest=task.digest(), algorithm=str(meta.get("algorithm", "")),
        seed=int(meta.get("seed", 0)), profile=str(meta.get("profile", task.sim.profile)), policy=policy,
        update=update, via_point_error=float(summary.get("via_point_error", float("nan"))), rate=float(rate),
        time_scale=float(time_scale), t=t, q=q_text.astype(float), qd=qd_text.astype(float),
        q_text=q_text, qd_text=qd_text,
        simulated_servo=(task.sim.control_rate, task.sim.servo_lookahead_time, task.sim.servo_gain)
        if task.sim.is_ur else None,
    )


def _describe_stop(stop: dict[str, Any]) -> str:
    reason = stop.get("reason", "protective stop")
    if stop.get("joint"):
        return f"{reason}: {stop['joint']} {abs(stop.get('value', 0.0)):.3g} > {stop.get('limit', 0.0):.3g} " \
               f"at {stop.get('time', 0.0):.3f} s"
    return f"{reason}: {stop.get('detail', '')} at {stop.get('time', 0.0):.3f} s"


# ----------------------------------------------------------------------- limits
@dataclass(frozen=True)
class LimitViolation:
    """The first sample of one kind over a limit (and how many are)."""

    kind: str  # "position", "speed" or "acceleration"
    joint: str
    time: float
    value: float
    limit: float
    count: int

    _UNITS: ClassVar[dict[str, str]] = {"position": "rad", "speed": "rad/s", "acceleration": "rad/s^2"}

    def describe(self) -> str:
        """E.g. 'elbow_joint speed 5.21 rad/s at t = 1.456 s, limit 3.1416 rad/s (12 samples over)'."""
        unit = self._UNITS[self.kind]
        value = self.value if self.kind == "position" else abs(self.value)
        limit = f"{self.limit:+.4f}" if self.kind == "position" else f"{self.limit:.5g}"
        more = f" ({self.count} samples over)" if self.count > 1 else ""
        return f"{self.joint} {self.kind} {value:.4g} {unit} at t = {self.time:.3f} s, limit {limit} {unit}{more}"


def limit_violations(t: np.ndarray, q: np.ndarray, rate: float) -> list[LimitViolation]:
    """Position, speed and acceleration limits of samples ``q`` (n, 6) at ``rate``.

    Speed: backward differences ``(q_k - q_{k-1}) * rate`` at t_k. Acceleration: second
    differences at each sample with the arm at rest before the first sample and after
    the last (``q_{-1} = q_0``, ``q_n = q_{n-1}``): the start from standstill and the
    stop count. Returns the earliest violation of each kind, earliest first.
    """
    limits = joint_limits()
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    padded = np.concatenate([q[:1], q, q[-1:]])
    speed = np.diff(padded, axis=0)[:-1] * rate  # row k: (q_k - q_{k-1}) / dt, row 0 = 0 (rest)
    accel = (padded[2:] - 2.0 * padded[1:-1] + padded[:-2]) * rate**2
    found = []
    lower, upper = limits["lower"], limits["upper"]
    checks = (
        ("position", q, (q < lower) | (q > upper), np.where(q < lower, lower, upper)),
        ("speed", speed, np.abs(speed) > MAX_JOINT_SPEED, np.full_like(q, MAX_JOINT_SPEED)),
        ("acceleration", accel, np.abs(accel) > MAX_JOINT_ACCELERATION, np.full_like(q, MAX_JOINT_ACCELERATION)),
    )
    for kind, values, over, limit in checks:
        if over.any():
            k = int(np.argmax(over.any(axis=1)))
            j = int(np.argmax(over[k]))
            found.append(LimitViolation(kind, JOINT_NAMES[j], float(t[k]), float(values[k, j]), float(limit[k, j]),
                                        int(over.any(axis=1).sum())))
    return sorted(found, key=lambda v: v.time)


def check_trajectory(traj: SkillTrajectory) -> None:
    """Raise ExportError naming every kind of limit the samples break (nothing is written)."""
    problems = limit_violations(traj.t, traj.q, traj.rate)
    if problems:
        hint = ""
        if any(p.kind in ("speed", "acceleration") for p in problems):
            hint = ("; a skill too fast for the arm cannot be exported as it is (try --time-scale to play it "
                    "slower, or learn it on a UR profile, --profile ur5-cb3, whose protective stops the "
                    "learner avoids)")
        raise ExportError(f"refusing to export {traj.run} ({traj.policy} policy at {traj.rate:g} Hz): "
                          + "; ".join(p.describe() for p in problems) + hint)


# ---------------------------------------------------------------------- formats
def _vector(row: np.ndarray) -> str:
    return "[" + ", ".join(row.tolist()) + "]"


def _safe(text: str) -> str:
    """Text fit for a comment, a docstring or a URScript string: printable ASCII, no quotes.

    A task or run name is the user's (a TOML string may hold a newline or a quote): in a
    comment a newline would turn the rest of the name into program code.
    """
    return re.sub(r"[^ -~]|[\"'\\`$]", "_", text)


def _header_lines(traj: SkillTrajectory, opts: ExportOptions) -> list[str]:
    from skillbus import __version__

    return [
        f"skillbus {__version__} export ({opts.format}) of {_safe(traj.describe())}",
        f"task digest {traj.task_digest[:16]}; joints {', '.join(JOINT_NAMES)} (rad)",
        (f"checked before writing: every sample within the UR5's joint position limits, joint speed <= "
         f"{MAX_JOINT_SPEED:.4f} rad/s and acceleration <= {MAX_JOINT_ACCELERATION:g} rad/s^2 (finite differences "
         f"at {traj.rate:g} Hz, from rest and to rest)"),
    ]


def _function_name(task: str) -> str:
    name = re.sub(r"\W", "_", task, flags=re.ASCII)
    return f"skillbus_{name}"[:60]


def render_urscript(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """A URScript program: movej to the first pose, one servoj per sample, stopj."""
    dt = f"{traj.dt:.3f}"
    name = _function_name(traj.task)
    lines = [f"# {line}" for line in _header_lines(traj, opts)]
    lines += [
        (f"# movej to the first pose at {opts.speed_fraction:g} of the joint limits (v {opts.movej_speed:.4f} rad/s, "
         f"a {opts.movej_acceleration:.4g} rad/s^2), then servoj every {dt} s (lookahead_time {opts.lookahead:g} s, "
         f"gain {opts.gain:g}), then stopj."),
        "# One servoj per line rather than a list literal and a loop: every line is a motion",
        "# command, so the controller never runs a thread long without one (its 'program used",
        "# too much time without instructing the robot' runtime error), and no list of joint",
        "# vectors is needed: that is a list of lists, which not every controller's URScript",
        "# accepts, and a URScript list's size is fixed. The cost is program size: keep long",
        "# skills at 125 Hz or use the ur-rtde export, which streams from a PC.",
        "# Run it: send this file to the controller's port 30002 (e-Series: in Remote Control), or",
        "# load it in a Script node (File) and call " + name + "() after it (docs/robot.md).",
        f"def {name}():",
        "  # servoj's t must be a whole number of controller steps (CB3 0.008 s, e-Series 0.002 s)",
        f"  skillbus_steps = {dt} / get_steptime()",
        "  if skillbus_steps < 0.999 or norm(skillbus_steps - floor(skillbus_steps + 0.5)) > 0.001:",
        (f"    popup(\"skillbus: this program streams servoj every {dt} s, not a whole number of this controller's "
         "steps; export it again with --rate 125 (CB3) or 500 (e-Series)\", \"skillbus\", error=True)"),
        "    halt",
        "  end",
        f"  textmsg(\"skillbus: moving to the first pose of {_safe(traj.task)}\")",
        f"  movej({_vector(traj.q_text[0])}, a={round(opts.movej_acceleration, 6)!r}, v={opts.movej_speed:.8f})",
        f"  textmsg(\"skillbus: streaming {traj.n_samples} samples at {traj.rate:g} Hz\")",
    ]
    tail = f", 0, 0, {dt}, {opts.lookahead:g}, {opts.gain:g})"
    lines += [f"  servoj({_vector(row)}{tail}" for row in traj.q_text]
    lines += [
        f"  stopj({float(STOP_DECELERATION)!r})",
        "  textmsg(\"skillbus: done\")",
        "end",
        "",
    ]
    return "\n".join(lines)


def render_csv(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """time (s), then the six joint positions (rad) in JOINT_NAMES order, one row per sample."""
    rows = [",".join(("time", *JOINT_NAMES))]
    for t, row in zip(traj.t.tolist(), traj.q_text):
        rows.append(",".join((repr(round(t, 9)), *row.tolist())))
    return "\n".join(rows) + "\n"


@dataclass(frozen=True)
class JointTrajectoryPoints:
    """The points of the ROS 2 formats' JointTrajectory, as written (both formats' one source).

    Attributes
    ----------
    positions, velocities : arrays of str, shape (n, 6)
        rad and rad/s in JOINT_NAMES order, the decimals written (the ros2 bag stores
        their float64 values).
    time_from_start : array of int, shape (n,)
        ns from the start of the trajectory (``sec = ns // 10**9``, ``nanosec = ns % 10**9``).
    """

    positions: np.ndarray
    velocities: np.ndarray
    time_from_start: np.ndarray

    def __len__(self) -> int:
        return int(self.time_from_start.shape[0])

    def sec_nanosec(self, k: int) -> tuple[int, int]:
        """Point k's time_from_start as builtin_interfaces/msg/Duration's (sec, nanosec)."""
        sec, nanosec = divmod(int(self.time_from_start[k]), 1_000_000_000)
        return sec, nanosec


def joint_trajectory_points(traj: SkillTrajectory, opts: ExportOptions) -> JointTrajectoryPoints:
    """The JointTrajectory points of checked samples ``traj`` (ros2-yaml and ros2).

    Point 0 is the first pose at rest, ``approach_time`` after the start: the
    joint_trajectory_controller interpolates to it from wherever the arm is. Point k
    follows at ``approach_time + t_k`` with the ProMP's velocities, which make its cubic
    segments the policy's own; the last point's velocities are 0 (the arm stops there,
    and a controller set not to allow a nonzero velocity at the end refuses it).
    """
    approach = opts.approach_time
    velocities = traj.qd_text.copy()  # written with DECIMALS: wider than "0.0"
    velocities[0] = velocities[-1] = "0.0"
    ns = np.array([round((approach + k / traj.rate) * 1e9) for k in range(traj.n_samples)], dtype=np.int64)
    return JointTrajectoryPoints(positions=traj.q_text, velocities=velocities, time_from_start=ns)


def _duration(sec_nanosec: tuple[int, int]) -> str:
    return f"{{sec: {sec_nanosec[0]}, nanosec: {sec_nanosec[1]}}}"


def render_ros2_yaml(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """trajectory_msgs/msg/JointTrajectory as YAML, one point per line (flow mappings);
    the points are :func:`joint_trajectory_points`."""
    approach = opts.approach_time
    points = joint_trajectory_points(traj, opts)
    lines = [f"# {line}" for line in _header_lines(traj, opts)]
    lines += [
        f"# Point 0 is the first pose at rest {approach:g} s after receipt: the controller moves there from where the",
        (f"# arm is (within {opts.speed_fraction:g} of the joint speed limit for a move of up to "
         f"{APPROACH_RANGE:.4f} rad on every joint); the skill follows."),
        "# header.stamp is left 0: the controller starts the trajectory when it receives it.",
        ("# Publish: ros2 topic pub --once /scaled_joint_trajectory_controller/joint_trajectory "
         "trajectory_msgs/msg/JointTrajectory \"$(cat THIS_FILE)\"   (docs/robot.md)"),
        "joint_names: [" + ", ".join(JOINT_NAMES) + "]",
        "points:",
    ]
    for k in range(len(points)):
        lines.append(f"- {{positions: {_vector(points.positions[k])}, velocities: {_vector(points.velocities[k])}, "
                     f"time_from_start: {_duration(points.sec_nanosec(k))}}}")
    return "\n".join(lines) + "\n"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def ros2_message(traj: SkillTrajectory, opts: ExportOptions, typestore=None):
    """The trajectory_msgs/msg/JointTrajectory of checked samples ``traj`` as a rosbags
    message of ``typestore`` (default ROS 2 Humble's): :func:`joint_trajectory_points`,
    their written decimals as float64, ``header.stamp`` 0 and ``frame_id`` empty."""
    store = typestore if typestore is not None else _typestore()
    types = store.types
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    Point, Duration = types["trajectory_msgs/msg/JointTrajectoryPoint"], types["builtin_interfaces/msg/Duration"]
    points = joint_trajectory_points(traj, opts)
    positions = points.positions.astype(np.float64)
    velocities = points.velocities.astype(np.float64)
    empty = np.zeros(0, dtype=np.float64)
    return types[JOINT_TRAJECTORY](
        header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""),
        joint_names=list(JOINT_NAMES),
        points=[Point(positions=positions[k], velocities=velocities[k], accelerations=empty, effort=empty,
                      time_from_start=Duration(*points.sec_nanosec(k)))
                for k in range(len(points))],
    )


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _check_bag_folder(out: Path) -> None:
    if out.is_symlink():
        raise ExportError(f"--out {out} is a symbolic link, expected the rosbag2 folder to write (new or empty)")
    if out.is_dir():
        if any(out.iterdir()):
            raise ExportError(f"--out {out} is a folder that is not empty: the ros2 format writes a new rosbag2 "
                              "folder there; name a new (or empty) folder, or remove this one first")
    elif out.exists():
        raise ExportError(f"--out {out} is a file, expected the rosbag2 folder to write (new or empty)")


def write_ros2_bag(out: str | Path, traj: SkillTrajectory, opts: ExportOptions) -> int:
    """Write ``traj``'s JointTrajectory (:func:`ros2_message`) as a rosbag2 folder ``out``
    with MCAP storage: one message on ROS2_TOPIC at BAG_TIME_NS. ``out`` must not exist
    or be an empty folder. Written in a temporary folder next to it, fsynced and renamed
    into place: ``out`` is absent (or empty) or the whole bag. Returns the bag's bytes."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    out = Path(out)
    _check_bag_folder(out)
    target = Path(os.path.abspath(out))
    if not target.name:
        raise ExportError(f"--out {out} names no folder to write")
    store = _typestore()
    data = bytes(store.serialize_cdr(ros2_message(traj, opts, store), JOINT_TRAJECTORY))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        bag = tmp / target.name  # the .mcap is named after its folder: the final name from the start
        try:
            with Writer(bag, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP) as writer:
                connection = writer.add_connection(ROS2_TOPIC, JOINT_TRAJECTORY, typestore=store)
                writer.write(connection, BAG_TIME_NS, data)
        except Exception as exc:  # rosbags' WriterError, or the file system's
            raise ExportError(f"writing the rosbag2 {out} failed: {exc}") from None
        files = sorted(bag.iterdir())
        for path in files:
            _fsync(path)
        _fsync(bag)
        size = sum(path.stat().st_size for path in files)
        try:
            os.rename(bag, target)  # onto an empty folder too (POSIX rename)
        except OSError as exc:
            raise ExportError(f"--out {out} could not be replaced by the bag ({exc.strerror}): it was created or "
                              "filled while the bag was written") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return size


_UR_RTDE_BODY = r'''

def check_limits():
    """Lines naming the first sample over each limit, earliest first (empty: within all of them).

    Speed: backward differences at the rate; acceleration: second differences with the
    arm at rest before the first sample and after the last (the stream starts from
    standstill at the first pose and stops at the last): what skillbus checked.
    """
    dt = 1.0 / RATE
    n = len(TRAJECTORY)
    first = {}
    for k in range(n):
        q = TRAJECTORY[k]
        prev = TRAJECTORY[k - 1] if k > 0 else q
        after = TRAJECTORY[k + 1] if k + 1 < n else q
        for j in range(6):
            checks = (
                ("position", q[j], LOWER[j] <= q[j] <= UPPER[j], LOWER[j] if q[j] < LOWER[j] else UPPER[j], "rad"),
                ("speed", (q[j] - prev[j]) / dt, abs(q[j] - prev[j]) / dt <= MAX_SPEED, MAX_SPEED, "rad/s"),
                ("acceleration", (after[j] - 2.0 * q[j] + prev[j]) / dt ** 2,
                 abs(after[j] - 2.0 * q[j] + prev[j]) / dt ** 2 <= MAX_ACCELERATION, MAX_ACCELERATION, "rad/s^2"),
            )
            for kind, value, ok, limit, unit in checks:
                if not ok and kind not in first:
                    first[kind] = (k, "%s %s %.4g %s at t = %.3f s, limit %.5g %s" % (
                        JOINT_NAMES[j], kind, value if kind == "position" else abs(value), unit, k * dt, limit, unit))
    return [text for _, text in sorted(first.values())]


def fmt(q):
    return "[" + ", ".join("%.8f" % v for v in q) + "]"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot-ip", help="the UR controller's address (required unless --dry-run)")
    parser.add_argument("--dry-run", action="store_true",
                        help="check the limits and print every command it would send; connect to nothing")
    parser.add_argument("--yes", action="store_true", help="do not ask for confirmation before the robot moves")
    args = parser.parse_args(argv)
    if not args.dry_run and not args.robot_ip:
        parser.error("--robot-ip is required unless --dry-run")
    print(DESCRIPTION)
    problems = check_limits()
    if problems:
        print("refusing to run: " + "; ".join(problems), file=sys.stderr)
        return 2
    print("limits: ok (%d samples within the joint position limits, speed <= %.4f rad/s, acceleration <= %g rad/s^2)"
          % (len(TRAJECTORY), MAX_SPEED, MAX_ACCELERATION))
    dt = 1.0 / RATE
    if args.dry_run:
        print("RTDEControlInterface(%r, %r)" % (args.robot_ip or "ROBOT_IP", RATE))
        print("moveJ(%s, %r, %r)" % (fmt(TRAJECTORY[0]), MOVEJ_SPEED, MOVEJ_ACCELERATION))
        for q in TRAJECTORY:
            print("servoJ(%s, 0.0, 0.0, %r, %r, %r)" % (fmt(q), dt, LOOKAHEAD, GAIN))
        print("servoStop(%r)" % STOP_DECELERATION)
        print("stopScript()")
        print("dry run: nothing was sent")
        return 0
    try:
        from rtde_control import RTDEControlInterface
    except ImportError:
        print("ur_rtde is not installed: pip install ur_rtde (or run with --dry-run)", file=sys.stderr)
        return 2
    rtde_c = RTDEControlInterface(args.robot_ip, RATE)
    try:
        if not args.yes:
            answer = input("The robot moves to the first pose at %g of its joint limits, then runs the skill "
                           "(%.2f s). Emergency stop in reach? Type yes to start: "
                           % (SPEED_FRACTION, (len(TRAJECTORY) - 1) * dt))
            if answer.strip().lower() != "yes":
                print("not started")
                return 1
        if not rtde_c.moveJ(list(TRAJECTORY[0]), MOVEJ_SPEED, MOVEJ_ACCELERATION):
            print("moveJ to the first pose failed (protective stop? see the teach pendant)", file=sys.stderr)
            return 3
        for k, q in enumerate(TRAJECTORY):
            t_start = rtde_c.initPeriod()
            if not rtde_c.servoJ(list(q), 0.0, 0.0, dt, LOOKAHEAD, GAIN):
                print("servoJ refused at sample %d (t = %.3f s): the controller stopped the program "
                      "(protective stop? see the teach pendant)" % (k, k * dt), file=sys.stderr)
                return 3
            rtde_c.waitPeriod(t_start)
        print("done: %d samples streamed" % len(TRAJECTORY))
        return 0
    finally:  # also on Ctrl-C: stop the servo stream and the control script
        try:
            rtde_c.servoStop(STOP_DECELERATION)
        except TypeError:  # ur_rtde before 1.5: servoStop() has no deceleration
            rtde_c.servoStop()
        rtde_c.stopScript()


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # --dry-run | head: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(0)
'''


def render_ur_rtde(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """A self-contained Python script: ur_rtde's moveJ to the first pose, servoJ stream.

    The trajectory and the limits are constants in the script, which checks them again
    itself (a hand-edited script is checked too) and imports ur_rtde only to move the
    robot: ``--dry-run`` runs anywhere.
    """
    limits = joint_limits()
    header = "\n".join(_header_lines(traj, opts))
    rows = ",\n".join(f"    ({', '.join(row.tolist())})" for row in traj.q_text)
    lines = [
        "#!/usr/bin/env python3",
        f'"""Run the learned skill {_safe(traj.task)} on a UR with ur_rtde (generated by skillbus export).',
        "",
        header,
        "",
        "    python3 THIS_FILE --dry-run                  # check the limits, print every command; no robot",
        "    python3 THIS_FILE --robot-ip 192.168.1.10    # move the robot (pip install ur_rtde; docs/robot.md)",
        '"""',
        "",
        "import argparse",
        "import os",
        "import sys",
        "",
        f"DESCRIPTION = {traj.describe()!r}",
        f"JOINT_NAMES = {tuple(JOINT_NAMES)!r}",
        f"RATE = {traj.rate!r}  # Hz: servoJ's period is 1 / RATE",
        f"LOOKAHEAD = {float(opts.lookahead)!r}  # s, servoj lookahead_time",
        f"GAIN = {float(opts.gain)!r}  # servoj gain",
        f"SPEED_FRACTION = {float(opts.speed_fraction)!r}",
        f"MOVEJ_SPEED = {opts.movej_speed!r}  # rad/s, the move to the first pose",
        f"MOVEJ_ACCELERATION = {opts.movej_acceleration!r}  # rad/s^2",
        f"STOP_DECELERATION = {STOP_DECELERATION!r}  # rad/s^2, servoStop",
        f"MAX_SPEED = {MAX_JOINT_SPEED!r}  # rad/s, every joint",
        f"MAX_ACCELERATION = {MAX_JOINT_ACCELERATION!r}  # rad/s^2, every joint",
        f"LOWER = {tuple(float(v) for v in limits['lower'])!r}  # rad, the UR5 URDF's",
        f"UPPER = {tuple(float(v) for v in limits['upper'])!r}",
        f"# {traj.n_samples} samples, one every 1 / RATE s from t = 0, rad",
        "TRAJECTORY = (",
        rows + ",",
        ")",
    ]
    return "\n".join(lines) + _UR_RTDE_BODY


_RENDERERS = {
    "urscript": render_urscript,
    "ur-rtde": render_ur_rtde,
    "csv": render_csv,
    "ros2-yaml": render_ros2_yaml,
}


def render(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """The text of ``opts.format`` for checked samples ``traj`` (ros2, a bag folder, has
    none: :func:`write_ros2_bag`)."""
    if opts.format not in _RENDERERS:
        raise ExportError(f"--format {opts.format} writes a rosbag2 folder, not text: use write_ros2_bag")
    return _RENDERERS[opts.format](traj, opts)


# ------------------------------------------------------------------------ write
@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_run` wrote."""

    path: Path
    trajectory: SkillTrajectory
    options: ExportOptions
    bytes: int
    warnings: tuple[str, ...] = ()

    def summary(self) -> str:
        traj, fmt = self.trajectory, self.options.format
        what = {"urscript": "servoj lines", "ur-rtde": "servoJ samples", "csv": "rows",
                "ros2-yaml": "points", "ros2": "points"}[fmt]
        bag = (f"; rosbag2 (MCAP) of one {JOINT_TRAJECTORY} on {ROS2_TOPIC}, play it with ros2 bag play "
               f"{self.path}" if fmt == "ros2" else "")
        return (f"wrote {self.path} ({fmt}: {traj.n_samples} {what} at {traj.rate:g} Hz, {traj.duration:.3f} s, "
                f"{traj.policy} policy of {traj.run.name}{bag}); limits checked")


def export_run(run: str | Path, out: str | Path, options: ExportOptions) -> ExportResult:
    """Load, check and write a run's learned skill; raise ExportError (writing nothing) on a problem."""
    out = Path(out)
    if options.format in FOLDER_FORMATS:
        _check_bag_folder(out)
    elif out.is_dir():
        raise ExportError(f"--out {out} is a folder, expected a file path")
    traj = load_trajectory(run, rate=options.rate, best=options.best, time_scale=options.time_scale)
    check_trajectory(traj)
    text = render(traj, options) if options.format not in FOLDER_FORMATS else ""
    warnings = []
    if options.format == "urscript" and traj.n_samples > LARGE_URSCRIPT_LINES:
        warnings.append(f"the program has {traj.n_samples} servoj lines: programs of a few thousand motion lines "
                        "load slowly on a UR controller or not at all; consider --format ur-rtde, or --rate 125")
    if options.format == "ros2-yaml" and len(text.encode()) > ARG_MAX_BYTES:
        warnings.append(f"the message is {len(text.encode()) // 1024} KiB: too long for `ros2 topic pub ... \"$(cat "
                        f"{out.name})\"` (Linux's 128 KiB argument limit); use ros2 topic pub --yaml-file (newer "
                        "ROS 2 releases) or a lower --rate (the controller interpolates between points)")
    sim = traj.simulated_servo
    if options.format in STREAM_FORMATS and sim is not None and sim != (options.rate, options.lookahead, options.gain):
        # What the learner compensated (servoj's lag: ILC learns from it) is the lag of
        # these settings; other settings make the arm follow the stream differently.
        warnings.append(f"the run was learned on profile {traj.profile}, which streams servoj at {sim[0]:g} Hz with "
                        f"lookahead_time {sim[1]:g} s and gain {sim[2]:g}; this export uses {options.rate:g} Hz, "
                        f"{options.lookahead:g} s and {options.gain:g}, so the arm will follow it differently from "
                        f"the simulation: --rate {sim[0]:g} --lookahead {sim[1]:g} --gain {sim[2]:g} match it")
    if traj.simulated_servo is None:
        warnings.append("the run was learned on the 'ideal' profile: no servoj lag, payload, friction or protective "
                        "stops were simulated; learning on --profile ur5-cb3 (or ur5e) is closer to the robot")
    if options.format in FOLDER_FORMATS:
        size = write_ros2_bag(out, traj, options)
        return ExportResult(out, traj, options, size, tuple(warnings))
    out.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode()
    atomic_write(out, data, mode=0o755 if options.format == "ur-rtde" else 0o644)
    size = len(data)
    return ExportResult(out, traj, options, size, tuple(warnings))


def simulated_servo(run: str | os.PathLike) -> tuple[float, float, float] | None:
    """(rate, lookahead_time, gain) with which the run's UR profile streamed servoj in
    simulation, or None (profile ideal, or a run folder that cannot be read: the export
    itself then says what is wrong)."""
    from skillbus.task.spec import load_task

    try:
        meta, _ = _read_run(Path(run))
        task = load_task(RunFolder(Path(run)).task_path, profile=meta.get("profile_override"))
    except Exception:  # noqa: BLE001 - reported by export_run with its own message
        return None
    if not task.sim.is_ur:
        return None
    return task.sim.control_rate, task.sim.servo_lookahead_time, task.sim.servo_gain


def run_command(args: argparse.Namespace) -> int:
    """`skillbus export`: options the command line left out take, for a run learned on a
    UR profile, the servoj rate, lookahead and gain it simulated (what ILC and the other
    learners learned the lag of), else ExportOptions' defaults."""
    given = {name: getattr(args, name) for name in ("rate", "lookahead", "gain", "speed_fraction", "time_scale")
             if getattr(args, name, None) is not None}
    servo = simulated_servo(args.run) if args.format in ("urscript", "ur-rtde") else None
    if servo is not None:
        for name, value in zip(("rate", "lookahead", "gain"), servo):
            given.setdefault(name, value)
    options = ExportOptions(format=args.format, best=bool(args.best), **given)
    result = export_run(args.run, args.out, options)
    for line in result.warnings:
        print(f"warning: {line}", file=sys.stderr)
    print(result.summary())
    return 0
