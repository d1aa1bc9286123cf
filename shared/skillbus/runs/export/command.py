"""`skillbus export RUN`: load a run's skill, check it, render it and write it
(:func:`export_run`), and the command over that (:func:`run_command`)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from skillbus.files import atomic_write
from skillbus.runs.export.limits import check_trajectory
from skillbus.runs.export.options import FOLDER_FORMATS, STREAM_FORMATS, ExportError, ExportOptions
from skillbus.runs.export.render_csv import render_csv
from skillbus.runs.export.render_ros2 import (
    JOINT_TRAJECTORY,
    ROS2_TOPIC,
    check_bag_folder,
    render_ros2_yaml,
    write_ros2_bag,
)
from skillbus.runs.export.render_ur_rtde import render_ur_rtde
from skillbus.runs.export.render_urscript import render_urscript
from skillbus.runs.export.skill import SkillTrajectory, load_trajectory, simulated_servo

__all__ = ["ExportResult", "render", "export_run", "run_command"]

#: Linux's limit on one command-line argument (MAX_ARG_STRLEN): `ros2 topic pub ...
#: "$(cat skill.yaml)"` fails beyond it.
ARG_MAX_BYTES = 128 * 1024
#: servoj lines beyond which a URScript program is reported as large: programs of a few
#: thousand motion lines have been reported to load slowly or not at all.
LARGE_URSCRIPT_LINES = 5000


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
        check_bag_folder(out)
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


def run_command(args: argparse.Namespace) -> int:
    """`skillbus export`: options the command line left out take, for a run learned on a
    UR profile, the servoj rate, lookahead and gain it simulated (what ILC and the other
    learners learned the lag of), else ExportOptions' defaults."""
    given = {name: getattr(args, name) for name in ("rate", "lookahead", "gain", "speed_fraction", "time_scale")
             if getattr(args, name, None) is not None}
    servo = simulated_servo(args.run) if args.format in ("urscript", "ur-rtde") else None
    if servo is not None:
        for name, value in zip(("rate", "lookahead", "gain"), servo, strict=True):
            given.setdefault(name, value)
    options = ExportOptions(format=args.format, best=bool(args.best), **given)
    result = export_run(args.run, args.out, options)
    for line in result.warnings:
        print(f"warning: {line}", file=sys.stderr)
    print(result.summary())
    return 0
