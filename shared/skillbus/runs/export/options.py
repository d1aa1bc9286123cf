"""What an export may be: its formats, the joint limits its checks use, and the options of one
invocation (:class:`ExportOptions`, validated), with the error of every refusal
(:class:`ExportError`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from skillbus.errors import SkillbusError
from skillbus.robot.profiles import GAIN_RANGE, LOOKAHEAD_RANGE, profile_defaults

__all__ = ["FORMATS", "ExportError", "ExportOptions"]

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

