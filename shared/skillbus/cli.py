"""The `skillbus` command: one entry point, a subcommand per service and tool.

    skillbus learn tasks/paper_5_1.toml --algorithm bayes-pi2 --seed 0
    skillbus check tasks/paper_5_2.toml
    skillbus router & skillbus worker & skillbus learn tasks/paper_5_1.toml --distributed
    skillbus status
    skillbus calibrate arm.csv --profile ur5-cb3 --out calibrated.toml
"""

from __future__ import annotations

import argparse
import functools
import logging
import sys
import traceback
from importlib.metadata import entry_points

from skillbus.commands import ENTRY_POINTS, LOG_FORMAT, Command
from skillbus.errors import SkillbusError

__all__ = ["main", "build_parser", "commands", "LOG_FORMAT"]


def _cmd_check(args: argparse.Namespace) -> int:
    """Validate a task file and check its poses against the UR5 model (skillbus.learn.check)."""
    from skillbus.learn.check import check_task
    from skillbus.task.spec import load_task

    task = load_task(args.task, profile=args.profile)
    print(f"task '{task.name}' ({args.task}) is valid; digest {task.digest()[:16]}; profile {task.sim.profile}")
    print(f"  {task.description}")
    if task.uncertainty is not None:
        for line in task.uncertainty.describe(task.sim):
            print(f"  {line}")
    report = check_task(task)
    for line in report.lines():
        print(f"  {line}")
    print(f"{report.problems} problem(s) found")
    return 1 if report.problems and args.strict else 0


def _cmd_router(args: argparse.Namespace) -> int:
    from skillbus.bus.router import run_router
    from skillbus.bus.transport import transport_from_args

    return run_router(transport_from_args(args), ready_file=args.ready_file)


def _cmd_view(args: argparse.Namespace) -> int:
    """Open past runs in the Rerun viewer; several runs are overlaid in one view."""
    from pathlib import Path

    from skillbus.runs.folder import RunFolder
    from skillbus.runs.viz import build_comparison, open_in_viewer

    folders = [RunFolder.open(r) for r in args.runs]
    runs = [f.path for f in folders]
    if len(runs) == 1 and args.out is None:
        path = folders[0].recording_path
    else:
        path = Path(args.out) if args.out else runs[0].parent / "comparison.rrd"
        labels = build_comparison(runs, path)
        print(f"wrote {path}: {', '.join(labels)}")
    if args.no_open:
        print(f"recording: {path}")
        return 0
    return open_in_viewer([path])


def _cmd_summary(args: argparse.Namespace) -> int:
    from skillbus.runs.summary import format_summary, read_summary

    print(format_summary([read_summary(r) for r in args.runs]))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from skillbus.runs.export.command import run_command

    return run_command(args)


def _cmd_status(args: argparse.Namespace) -> int:
    from skillbus.bus.status import collect_status, format_status
    from skillbus.bus.transport import transport_from_args

    statuses, workers, problems = collect_status(transport_from_args(args), timeout=args.timeout)
    print(format_status(statuses, workers, problems))
    return 1 if any(p.startswith("no answer") for p in problems) else 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    """Estimate a UR profile's parameters from recordings of the real arm (skillbus.calib)."""
    import json
    from pathlib import Path

    from skillbus.calib import DEFAULT_FIT, CalibrationError, calibrate, read_recording

    if args.fit is None:
        fit: list[str] = list(DEFAULT_FIT)
    else:
        fit = [] if args.fit.strip().lower() == "none" else [n.strip() for n in args.fit.split(",") if n.strip()]
    if args.delay_cycles is not None and args.delay_cycles < 0:
        raise CalibrationError(f"--delay-cycles {args.delay_cycles}, expected an integer >= 0")
    recordings = [read_recording(r, args.format, joint_topic=args.joint_topic, command_topic=args.command_topic,
                                 stamps=args.stamps) for r in args.recordings]
    result = calibrate(recordings, args.profile, lookahead=args.lookahead, gain=args.gain,
                       delay_cycles=args.delay_cycles, fit=fit)
    snippet = result.toml()
    if args.report:
        Path(args.report).write_text(json.dumps(result.report(), indent=1) + "\n")
    if args.out:
        Path(args.out).write_text(snippet)
        found = ", ".join(f"{k} {e.value:.4g} +- {e.se:.2g}" for k, e in result.estimates.items())
        print(f"wrote {args.out}: {found or 'nothing estimated'}" + (f"; report {args.report}" if args.report else ""))
    else:
        print(snippet, end="")
    return 0


def _calibrate_args(p: argparse.ArgumentParser) -> None:
    # Defaults and validation live in skillbus.calib, imported only when this runs.
    p.add_argument("recordings", nargs="+", metavar="REC",
                   help="a ur_rtde / RTDE CSV (timestamp, target_q_0..5, actual_q_0..5, and for the servo lag "
                        "q_cmd_0..5 or servoj_q_0..5) or a ROS bag (joint states and commands)")
    p.add_argument("--profile", choices=("ur5-cb3", "ur5e"), default="ur5-cb3", help="the profile to calibrate")
    p.add_argument("--format", choices=("auto", "ur-rtde", "rtde", "ros2"), default="auto",
                   help="auto: a bag is ros2, a CSV with command columns ur-rtde, else rtde")
    p.add_argument("--out", default=None, help="write the [sim] and [uncertainty] tables here (default: print them)")
    p.add_argument("--report", default=None, help="write the whole result, residuals included, as JSON here")
    p.add_argument("--lookahead", type=float, default=None,
                   help="servoj lookahead_time the arm was streamed with, s (default: the profile's)")
    p.add_argument("--gain", type=float, default=None, help="servoj gain it was streamed with (default: the profile's)")
    p.add_argument("--delay-cycles", type=int, default=None,
                   help="control cycles from sending a command to the controller using it (default: the profile's)")
    p.add_argument("--fit", default=None,
                   help="the arm's parameters fitted to the tracking, comma-separated among payload_mass, "
                        "friction_scale, friction_compensation, tracking_lag (default: payload_mass,"
                        "friction_compensation,tracking_lag; tracking_lag only from recordings with target_q); "
                        "none: the servo lag only")
    p.add_argument("--joint-topic", default="/joint_states", help="ros2: the sensor_msgs/JointState topic")
    p.add_argument("--command-topic", default=None,
                   help="ros2: the JointTrajectory or Float64MultiArray command topic (default: the bag's only one)")
    p.add_argument("--stamps", choices=("bag", "header"), default="bag",
                   help="ros2: time from the bag's receive times (default) or the messages' header stamps")


def _check_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("task")
    p.add_argument("--strict", action="store_true", help="exit 1 when a problem is found")
    p.add_argument("--profile", choices=("ideal", "ur5-cb3", "ur5e"), default=None,
                   help="check against this execution profile (default: the task's [sim] profile)")


def _router_args(p: argparse.ArgumentParser) -> None:
    from skillbus.bus.ready import add_ready_file_arg
    from skillbus.bus.transport import add_transport_args

    add_ready_file_arg(p, "the router listens")
    add_transport_args(p, mode="router")


def _view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="run folders")
    p.add_argument("--out", default=None, help="where to write the comparison recording of several runs")
    p.add_argument("--no-open", action="store_true", help="only write/print the recording's path")


def _summary_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="run folders")


def _transfer_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="a finished run folder")
    p.add_argument("--arms", type=int, default=50, help="held-out arms to draw (default 50), besides the corners")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the held-out draw (default: the table's seed + 1000003, never the arms learned on)")
    p.add_argument("--no-corners", action="store_true", help="only the drawn arms, not the corners of the ranges")
    p.add_argument("--arms-from", metavar="TASK", default=None,
                   help="a task file whose [uncertainty] gives the arms (default: the run's own task's)")
    p.add_argument("--no-record", action="store_true", help="print only; do not write the report into run.json")


def _cmd_transfer(args: argparse.Namespace) -> int:
    """How a finished run's skill does on held-out arms (skillbus.runs.transfer)."""
    from skillbus.errors import UsageError
    from skillbus.runs.transfer import format_transfer, transfer

    if not 1 <= args.arms <= 1000:
        raise UsageError(f"--arms is {args.arms}, expected 1 to 1000 held-out arms")
    report = transfer(args.run, arms=args.arms, seed=args.seed, corners=not args.no_corners,
                      uncertainty_from=args.arms_from, record=not args.no_record)
    print(format_transfer(args.run, report))
    return 0


def _export_args(p: argparse.ArgumentParser) -> None:
    # Defaults (None) and validation live in skillbus.runs.export (options, command), imported only when this runs.
    p.add_argument("run", help="run folder")
    p.add_argument("--format", required=True, choices=("urscript", "ur-rtde", "csv", "ros2-yaml", "ros2"),
                   help="ros2: a rosbag2 (MCAP) holding one JointTrajectory; ros2-yaml: the same for ros2 topic pub")
    p.add_argument("--out", required=True, help="file to write (atomically); ros2: the bag folder, new or empty")
    p.add_argument("--rate", type=float, default=None,
                   help="Hz of the samples (default: the run's UR profile's, else 125 (a CB3); 500 for an e-Series)")
    p.add_argument("--lookahead", type=float, default=None,
                   help="servoj lookahead_time, 0.03-0.2 s (default: the run's UR profile's, else 0.1)")
    p.add_argument("--gain", type=float, default=None,
                   help="servoj gain, 100-2000 (default: the run's UR profile's, else 300)")
    p.add_argument("--speed-fraction", type=float, default=None,
                   help="move to the first pose at this fraction of the joint limits, up to 0.5 (default 0.1)")
    p.add_argument("--time-scale", type=float, default=None,
                   help="play the skill this many times slower, 1-10 (default 1): reduced speed for first runs")
    p.add_argument("--best", action="store_true", help="the best noise-free policy instead of the final one")


def _status_args(p: argparse.ArgumentParser) -> None:
    from skillbus.bus.transport import add_transport_args

    p.add_argument("--timeout", type=float, default=None,
                   help="seconds to wait for answers (default: 4 round trips to the router, at least 2 s)")
    add_transport_args(p)


# The library's own tools; the services' subcommands come from their entry points
# (skillbus.commands). The arguments of a command are added only when that command runs
# (or for build_parser() without ``only``): each service's module loads its dependencies,
# and `skillbus --help` should load none.
_TOOLS: dict[str, Command] = {
    "check": Command("validate a task file and check its poses on the UR5 model", _check_args, _cmd_check, order=20),
    "router": Command("run a Zenoh router (default tcp/127.0.0.1:7447)", _router_args, _cmd_router, order=30),
    "view": Command("open past runs in the Rerun viewer (several: overlaid curves)", _view_args, _cmd_view, order=80),
    "summary": Command("one line per finished run: errors, roll-outs, protective stops, time", _summary_args,
                       _cmd_summary, order=90),
    "transfer": Command("a finished run's skill on held-out arms of a task's [uncertainty]: via-point errors "
                        "(median, p90, worst), stops, smoothness; recorded in run.json", _transfer_args,
                        _cmd_transfer, order=95),
    "export": Command("write a finished run's learned skill for a real UR (URScript, ur_rtde, CSV, ROS 2), checked "
                      "against the joint limits", _export_args, _cmd_export, order=100),
    "status": Command("print the live runs and workers on the bus", _status_args, _cmd_status, order=110),
    "calibrate": Command("estimate a UR profile's servo lag, payload, friction and tracking lag, with their "
                         "uncertainty, from recordings of the real arm", _calibrate_args, _cmd_calibrate, order=105),
}


@functools.cache
def commands() -> dict[str, Command]:
    """Every subcommand, in `skillbus --help` order: the tools above and the services'
    (the entry points of skillbus.commands)."""
    found = dict(_TOOLS)
    for ep in entry_points(group=ENTRY_POINTS):
        command = ep.load()
        if not isinstance(command, Command):
            raise TypeError(f"entry point {ep.name} = {ep.value} of {ENTRY_POINTS} is not a skillbus.commands.Command")
        found.setdefault(ep.name, command)
    return dict(sorted(found.items(), key=lambda kv: (kv[1].order, kv[0])))


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``only``, the arguments of that command alone (the
    others are listed with their help line): what ``main`` uses, so that a command loads
    only the modules it needs."""
    parser = argparse.ArgumentParser(prog="skillbus", description="Fast robot skill learning on a UR5.")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"),
                        help="logging level of the services (default info)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, command in commands().items():
        p = sub.add_parser(name, help=command.help)
        if only is None or only == name:
            command.arguments(p)
        p.set_defaults(func=command.run, **command.defaults)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (after the global options), or None."""
    i = 0
    while i < len(argv):
        token = argv[i]
        if token == "--log-level":
            i += 2
            continue
        if token.startswith("--log-level="):
            i += 1
            continue
        return token if token in commands() else None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_command_of(argv) or "")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format=LOG_FORMAT)
    try:
        return args.func(args)
    except (SkillbusError, OSError) as exc:  # what the user can fix: one line; anything else is a bug
        print(f"skillbus {args.command}: error: {exc}", file=sys.stderr)
        if args.log_level == "debug":  # where it came from
            traceback.print_exc()
        return 2
    except KeyboardInterrupt:
        print(f"skillbus {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
