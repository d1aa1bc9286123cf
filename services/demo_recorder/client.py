"""`skillbus demos ...`: bring demonstrations to the recorder, list, show, export, delete.

    skillbus demos import rec_01.csv rec_02.csv --skill pick
    skillbus demos import session_bag --skill pick --split rest      # a ROS bag, one demo per motion
    skillbus demos import robot_data.csv --skill pick --split rest   # an RTDE session, one demo per motion
    skillbus demos simulate --skill ur5_sweep -n 10 --seed 0
    skillbus demos record --skill pick --from robot/ur5/joint_states
    skillbus demos record --skill pick --ros2 /joint_states          # ROS 2 over rmw_zenoh
    skillbus demos record --skill pick --ros2 /joint_states --wire bridge --idle-stop 2   # zenoh-bridge-ros2dds
    skillbus demos list
    skillbus demos show 3
    skillbus demos export 3 --out demo3.json
    skillbus demos delete 3

Every command talks to `skillbus recorder` over the bus (`--connect`), so it works from
any machine. Files are read and checked here first (a bad file is reported before
anything is sent) and checked again by the recorder, which stores an import all or
nothing.

Recording from ROS 2 (`--ros2 TOPIC`, skillbus.demos.ros2) needs no ROS install: the
session subscribes to the sensor_msgs/JointState topic as ROS 2 puts it on Zenoh, either
through rmw_zenoh (`--wire rmw_zenoh`, the default: key `<domain>/<topic>/<type>/<hash>`
with any hash, so Humble and Jazzy publishers both match; CDR payload; the 33-byte
attachment's sequence numbers count lost samples) or through zenoh-bridge-ros2dds
(`--wire bridge`: key `<topic>` without its leading '/'). The UR5's joints are taken by
name (any order, with or without a tf prefix, or `--joints`), time from the header stamps
(`--stamps header`; the attachment's source timestamps or the arrival times if the
publisher leaves them at zero, with a warning) or the arrival times (`--stamps arrival`).
Malformed, out-of-order and repeated samples are dropped and counted; the recording stops
at Ctrl-C, `--max-seconds`, or `--idle-stop S` seconds without a sample; it is checked
and stored like any other recording (docs/demos.md, "Live ROS 2 topics").
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.bus.demo_messages import DemoReply, JointState, StreamStop
from skillbus.bus.demo_wire import raw_from_demo, raw_from_item
from skillbus.bus.recorder_client import RecorderClient
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import add_transport_args, open_session, subscribe_to_queue, transport_from_args
from skillbus.bus.wire import decode
from skillbus.demos.check import check_demo
from skillbus.demos.cut import DEFAULT_REST_DURATION, DEFAULT_REST_SPEED, SPLITS, cut_recording, parse_range
from skillbus.demos.formats import UNITS, simulate_demos
from skillbus.demos.raw import DemoError, RawDemo, clip_source, plural, to_radians
from skillbus.demos.read import FORMATS, read_demo_file
from skillbus.demos.ros2 import STAMPS as LIVE_STAMPS
from skillbus.demos.ros2 import WIRES, normalize_topic, record_ros2
from skillbus.demos.rosbag import DEFAULT_TOPIC, STAMPS, is_bag, read_bag_demos
from skillbus.demos.write import WRITE_FORMATS, write_demo_file
from skillbus.robot.model import N_JOINTS
from skillbus.task.spec import load_task

__all__ = ["add_arguments", "run_command"]

log = logging.getLogger("skillbus.demos")


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="demos_command", required=True, metavar="ACTION")

    p = sub.add_parser("import", help="import demonstration files (UR RTDE CSV, CSV, JSON, NPZ) and ROS bags")
    p.add_argument("files", nargs="+", type=Path)
    p.add_argument("--skill", required=True)
    p.add_argument("--units", choices=UNITS, default=None, help="units of generic CSV files without a '# units:' line")
    p.add_argument("--format", choices=FORMATS, default="auto", dest="fmt")
    bags = p.add_argument_group("ROS bags", "a rosbag2 directory (sqlite3 or MCAP), its .db3 or .mcap file, or a "
                                "ROS 1 .bag; sensor_msgs/JointState of the UR5's joints (docs/demos.md)")
    bags.add_argument("--topic", default=None, help=f"the JointState topic (default {DEFAULT_TOPIC})")
    bags.add_argument("--stamps", choices=STAMPS, default=None,
                      help="time from the messages' header stamps (default) or the bag's receive times")
    cuts = p.add_argument_group("cutting", "one recording (a bag, or a file such as an RTDE session) into "
                                "several demonstrations")
    cuts.add_argument("--split", choices=SPLITS, default=None,
                      help="none: one demo per --range, or the whole recording (default); rest: one demo per motion "
                           "between rests")
    cuts.add_argument("--range", dest="ranges", type=_bag_range, action="append", default=None, metavar="START:END",
                      help="seconds from the first sample (a bag's first message); repeat for several demos; START: "
                           "runs to the end")
    cuts.add_argument("--rest-speed", type=float, default=None, metavar="RAD_S",
                      help=f"--split rest: every joint slower than this is at rest (default {DEFAULT_REST_SPEED:g} rad/s)")
    cuts.add_argument("--rest-duration", type=float, default=None, metavar="S",
                      help=f"--split rest: a rest this long separates two demos (default {DEFAULT_REST_DURATION:g} s)")
    p.add_argument("--allow-duplicate", action="store_true",
                   help="store a demo even if the same samples are already stored (refused by default)")
    p.add_argument("--drop-partial-last-line", action="store_true",
                   help="drop a last line cut off mid-write (a recording stopped by Ctrl-C, a log cut at a 4 KiB "
                        "boundary: too few fields, or a last number cut short, and no final newline) instead of "
                        "refusing the file")

    p = sub.add_parser("simulate", help="simulated kinesthetic demonstrations on the UR5")
    p.add_argument("--skill", default=None, help="skill name (default: the task's skill)")
    p.add_argument("--task", type=Path, default=Path("tasks/paper_5_1.toml"), help="start, goal, duration from this task")
    p.add_argument("-n", type=int, default=None, help="number of demos (default: the task's skill.n_demos)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the task's skill.demo_seed)")

    p = sub.add_parser("record", help="record one demonstration from a live joint-state stream (skillbus's "
                                      "own messages, or a ROS 2 topic)")
    p.add_argument("--skill", required=True)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--from", dest="key", default=None, metavar="KEY",
                        help="Zenoh key a robot bridge publishes skillbus JointState messages on")
    source.add_argument("--ros2", dest="ros2_topic", default=None, metavar="TOPIC",
                        help="a ROS 2 sensor_msgs/JointState topic, e.g. /joint_states (docs/demos.md)")
    ros = p.add_argument_group("ROS 2 (--ros2)", "joint states straight from ROS 2 over Zenoh, no ROS install needed")
    ros.add_argument("--wire", choices=WIRES, default=None,
                     help="rmw_zenoh: ROS 2 running on rmw_zenoh_cpp (default); bridge: zenoh-bridge-ros2dds")
    ros.add_argument("--domain", type=int, default=None, metavar="ID",
                     help="ROS_DOMAIN_ID of the rmw_zenoh system (default: $ROS_DOMAIN_ID, else 0)")
    ros.add_argument("--joints", nargs="+", default=None, metavar="NAME",
                     help="the six joint names, shoulder_pan to wrist_3 in that order (default: the UR5's names, "
                          "with or without a tf prefix)")
    ros.add_argument("--stamps", choices=LIVE_STAMPS, default=None,
                     help="time from the messages' header stamps (default) or from their arrival here")
    p.add_argument("--idle-stop", type=float, default=None, metavar="SECONDS",
                   help="stop once no sample came for this long after the first (the publisher stopped)")
    p.add_argument("--max-seconds", type=float, default=600.0, help="stop after this long at the latest")

    p = sub.add_parser("list", help="list skills and demonstrations")
    p.add_argument("--skill", default="")

    p = sub.add_parser("show", help="show one demonstration")
    p.add_argument("id", type=int)

    p = sub.add_parser("export", help="write one demonstration to a file")
    p.add_argument("id", type=int)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--format", choices=WRITE_FORMATS, default=None, dest="fmt",
                   help="default: from the file extension")

    p = sub.add_parser("delete", help="delete demonstrations")
    p.add_argument("ids", type=int, nargs="+")

    for action in sub.choices.values():
        add_transport_args(action)


def _bag_range(text: str) -> tuple[float, float | None]:
    try:
        return parse_range(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _source(path: Path) -> str:
    """A demo file's source: its path relative to where the import runs, or its absolute path if it is elsewhere.

    Two ``robot_data.csv`` (record.py's default name) from two folders stay apart.
    """
    absolute = os.path.abspath(path)
    relative = os.path.relpath(absolute)
    inside = relative != os.pardir and not relative.startswith(os.pardir + os.sep)
    return clip_source(relative if inside else absolute)


def _read_import(args: argparse.Namespace) -> list[RawDemo]:
    """The files of `demos import` read and checked, each ROS bag cut into its demonstrations, and each
    demo file too when --split or --range is given (skillbus.demos.cut, as bags are cut).

    Bag options with no bag among the files, or one --range for several recordings, are
    refused rather than ignored: either is a mistake that would store other demos than meant.
    """
    bags = [path for path in args.files if args.fmt == "auto" and is_bag(path)]
    given = [f"--{name.replace('_', '-').replace('ranges', 'range')}"
             for name in ("topic", "stamps", "split", "ranges", "rest_speed", "rest_duration")
             if getattr(args, name) is not None]
    bag_only = [o for o in given if o in ("--topic", "--stamps")]
    if bag_only and not bags:
        raise DemoError(f"{', '.join(bag_only)}: for ROS bags, and none of the files is one (a rosbag2 directory, "
                        ".db3, .mcap or .bag)")
    if args.ranges and len(args.files) > 1:
        raise DemoError(f"--range cuts one recording, and {len(args.files)} are given; import them one at a time")
    rest_given = [o for o in ("--rest-speed", "--rest-duration") if o in given]
    if rest_given and args.split != "rest":
        raise DemoError(f"{' and '.join(rest_given)} need{'s' if len(rest_given) == 1 else ''} --split rest")
    cut: dict[str, Any] = {"split": args.split or "none", "ranges": args.ranges or (),
           "rest_speed": DEFAULT_REST_SPEED if args.rest_speed is None else args.rest_speed,
           "rest_duration": DEFAULT_REST_DURATION if args.rest_duration is None else args.rest_duration}
    raws: list[RawDemo] = []
    for path in args.files:
        if path not in bags:
            raw = read_demo_file(path, units=args.units, fmt=args.fmt,
                                 drop_partial_last_line=args.drop_partial_last_line, source=_source(path))
            if cut["split"] == "none" and not cut["ranges"]:
                pieces = [raw]
            else:
                check_demo(raw)  # whole first: its errors name file lines, then each piece is checked
                pieces = cut_recording(raw, **cut)
                print(f"{raw.source}: {plural(len(pieces), 'demonstration')}, s from the first sample: "
                      + ", ".join(f"{r.meta['from_s']:.3f}-{r.meta['to_s']:.3f}" for r in pieces), flush=True)
        else:
            pieces = read_bag_demos(path, topic=args.topic or DEFAULT_TOPIC, stamps=args.stamps or "header", **cut)
            print(f"bag {path}: {len(pieces)} demonstration(s) on {pieces[0].meta['topic']}, "
                  f"{pieces[0].meta['stamps']} stamps, s from the first message: "
                  + ", ".join(f"{r.meta['from_s']:.3f}-{r.meta['to_s']:.3f}" for r in pieces), flush=True)
        for raw in pieces:
            demo = check_demo(raw).demo
            print(f"{raw.source}: {plural(raw.n_samples, 'sample')} over {demo.duration:.3f} s, measured at "
                  f"{demo.meta['rate_hz']:.4g} Hz", flush=True)
        raws.extend(pieces)
    return raws


def _print_reply(reply: DemoReply, what: str) -> None:
    print(f"stored {len(reply.ids)} {what}: ids {', '.join(map(str, reply.ids))}")
    for w in reply.warnings:
        print(f"warning: {w}")


def _check_record_args(args: argparse.Namespace) -> None:
    """Refuse ROS 2 options with --from, and bad values, before anything is opened."""
    given = [f"--{name}" for name in ("wire", "domain", "joints", "stamps") if getattr(args, name) is not None]
    if args.key is not None and given:
        raise DemoError(f"{', '.join(given)}: for --ros2 topics; --from KEY records skillbus's own JointState "
                        "messages")
    for name in ("idle_stop", "max_seconds"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise DemoError(f"--{name.replace('_', '-')} is {value:g}, expected seconds > 0")
    if args.ros2_topic is None:
        return
    try:
        normalize_topic(args.ros2_topic)
    except ValueError as exc:
        raise DemoError(f"--ros2: {exc}") from None
    if args.domain is not None and args.domain < 0:
        raise DemoError(f"--domain is {args.domain}, expected a ROS_DOMAIN_ID >= 0")
    if args.domain is not None and args.wire == "bridge":
        raise DemoError("--domain: for --wire rmw_zenoh; zenoh-bridge-ros2dds keys carry no domain")
    if args.joints is not None and (len(args.joints) != N_JOINTS or len(set(args.joints)) != N_JOINTS):
        raise DemoError(f"--joints has {len(args.joints)} name(s)"
                        f"{' with repeats' if len(args.joints) == N_JOINTS else ''}"
                        ", expected the six distinct names of shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2 "
                        "and wrist_3, in that order")
    args.ros2_domain = _ros2_domain(args) if (args.wire or "rmw_zenoh") == "rmw_zenoh" else 0


def _ros2_domain(args: argparse.Namespace) -> int:
    if args.domain is not None:
        return args.domain
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not env:
        return 0
    if not env.isdigit():
        raise DemoError(f"ROS_DOMAIN_ID is {env!r}, expected a number >= 0; or pass --domain")
    return int(env)


def _record_ros2(session, args: argparse.Namespace) -> tuple[RawDemo, list[str]]:
    """A demonstration from a ROS 2 topic (skillbus.demos.ros2) until Ctrl-C, --idle-stop or --max-seconds."""
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        return record_ros2(session, args.ros2_topic, wire=args.wire or "rmw_zenoh",
                           domain=args.ros2_domain,
                           joints=args.joints, stamps=args.stamps or "header", idle_stop=args.idle_stop,
                           max_seconds=args.max_seconds, stop=stop)
    finally:
        signal.signal(signal.SIGINT, previous)


def _record_stream(session, key: str, max_seconds: float,
                   idle_stop: float | None = None) -> tuple[RawDemo, list[str]]:
    """Samples of ``key`` until a stop message, Ctrl-C, ``max_seconds`` or ``idle_stop`` s without a sample."""
    inbox: queue.Queue = queue.Queue()
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    sub = subscribe_to_queue(session, key, inbox, "state")
    t: list[float] = []
    q: list[tuple[float, ...]] = []
    notes: list[str] = []
    out_of_order = rejected = 0
    started = time.monotonic()
    last_arrival: float | None = None
    print(f"recording {key}: Ctrl-C or a stop message ends the demonstration", flush=True)
    try:
        while not stop.is_set() and time.monotonic() - started < max_seconds:
            if idle_stop is not None and last_arrival is not None and time.monotonic() - last_arrival >= idle_stop:
                break
            try:
                _, _, payload = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            last_arrival = time.monotonic()
            try:
                msg = decode(payload, (JointState, StreamStop))
            except MessageError as exc:
                rejected += 1
                log.error("rejected a sample on %s: %s", key, exc)
                continue
            if isinstance(msg, StreamStop):
                break
            if t and msg.t < t[-1]:
                out_of_order += 1  # arrived late: dropped, the recording keeps time order
                continue
            t.append(msg.t)
            q.append(msg.q)
    finally:
        sub.undeclare()
        signal.signal(signal.SIGINT, previous)
    if out_of_order:
        notes.append(f"{out_of_order} sample(s) arrived out of order and were dropped")
    if rejected:
        notes.append(f"{rejected} malformed message(s) were rejected")
    if not t:
        raise DemoError(f"stream '{key}': no joint-state sample received")
    raw = RawDemo(t=np.array(t), q=np.array(q), units="rad", source=key, fmt="stream",
                  meta={"out_of_order": out_of_order, "rejected": rejected})
    return raw, notes


# ------------------------------------------------------------------ commands
# One function per `skillbus demos` action. Each reads and checks what it can before it
# opens the session (_recorder): a bad file or option is reported before any network
# traffic.
@contextmanager
def _recorder(args: argparse.Namespace) -> Iterator[RecorderClient]:
    """A client of the recorder on a session opened from ``args``; the session is closed on the way out."""
    session = open_session(transport_from_args(args))
    try:
        yield RecorderClient(session)
    finally:
        session.close()


def _import(args: argparse.Namespace) -> None:
    raws = _read_import(args)
    with _recorder(args) as client:
        _print_reply(client.upload(args.skill, raws, allow_duplicate=args.allow_duplicate),
                     f"demonstration(s) of skill {args.skill}")


def _simulate(args: argparse.Namespace) -> None:
    task = load_task(args.task)  # a bad task file is reported before any network traffic
    s = task.skill
    n = args.n if args.n is not None else s.n_demos
    seed = args.seed if args.seed is not None else s.demo_seed
    skill = args.skill or s.name
    demos = simulate_demos(s.start, s.goal, s.duration, n, np.random.default_rng(seed), variation=s.demo_variation)
    raws = [raw_from_demo(d, source=f"simulated-{seed}-{i:03d}", fmt="simulated",
                          meta={"seed": seed, "index": i, "task": str(args.task)}) for i, d in enumerate(demos)]
    with _recorder(args) as client:
        _print_reply(client.upload(skill, raws), f"simulated demonstration(s) of skill {skill}")


def _record(args: argparse.Namespace) -> None:
    _check_record_args(args)
    with _recorder(args) as client:
        if args.ros2_topic is not None:
            raw, notes = _record_ros2(client.session, args)
        else:
            raw, notes = _record_stream(client.session, args.key, args.max_seconds, args.idle_stop)
        for note in notes:
            print(f"warning: {note}")
        check_demo(raw)
        _print_reply(client.upload(args.skill, [raw]), f"recorded demonstration of skill {args.skill}")


def _list(args: argparse.Namespace) -> None:
    with _recorder(args) as client:
        reply = client.list(args.skill)
        if args.skill:  # the header is about the skill asked for, not every skill stored
            n = reply.skills.get(args.skill, 0)
            others = len(reply.skills) - (args.skill in reply.skills)
            print(f"skill {args.skill}: {n} demonstration(s)"
                  + (f" ({others} other skill(s) stored)" if others else ""))
        else:
            print(f"{len(reply.skills)} skill(s): " + ", ".join(f"{k} ({v})" for k, v in reply.skills.items()))
        for d in reply.demos:  # listed without samples: n_samples and duration say how long each is
            print(f"  {d.id:5d}  {d.skill:16s} {d.fmt:10s} {d.n_samples:7d} {'sample ' if d.n_samples == 1 else 'samples'}"
                  f" {d.duration:7.3f} s {_rate(d.meta_json):>9s}"
                  f"  {d.source}  {d.created[:19]}" + (f"  ({len(d.warnings)} warning(s))" if d.warnings else ""))


def _rate(meta_json: str) -> str:
    """The measured rate the recorder stored with a demo ("125 Hz"), "" for a demo stored without one."""
    try:
        rate = json.loads(meta_json).get("rate_hz")
    except (ValueError, RecursionError, AttributeError):
        return ""
    return f"{rate:.4g} Hz" if type(rate) in (int, float) else ""


def _show(args: argparse.Namespace) -> None:
    with _recorder(args) as client:
        (item,) = client.get(ids=[args.id])
        raw = raw_from_item(item)
        q = to_radians(raw)
        print(f"demo {item.id} of skill {item.skill}: {raw.fmt} from {raw.source}, stored {item.created}")
        rate = _rate(item.meta_json)
        print(f"  {plural(raw.t.shape[0], 'sample')} over {raw.t[-1] - raw.t[0]:.3f} s, units {raw.units}"
              + (f", measured at {rate}" if rate else ""))
        print(f"  start (rad) {np.array2string(q[0], precision=3)}")
        print(f"  goal  (rad) {np.array2string(q[-1], precision=3)}")
        for w in item.warnings:
            print(f"  warning: {w}")


def _export(args: argparse.Namespace) -> None:
    fmt = args.fmt or args.out.suffix.lstrip(".")
    if fmt not in WRITE_FORMATS:  # before any network traffic
        raise DemoError(f"cannot tell the export format from '{args.out}'; use --format json, csv or npz")
    with _recorder(args) as client:
        (item,) = client.get(ids=[args.id])
        write_demo_file(raw_from_item(item), args.out, fmt)
        print(f"wrote demo {item.id} to {args.out}")


def _delete(args: argparse.Namespace) -> None:
    with _recorder(args) as client:
        reply = client.delete(args.ids)
        print(f"deleted {len(reply.ids)} demonstration(s): {', '.join(map(str, reply.ids))}")


#: `skillbus demos ACTION` -> the function that carries it out.
COMMANDS: dict[str, Callable[[argparse.Namespace], None]] = {
    "import": _import,
    "simulate": _simulate,
    "record": _record,
    "list": _list,
    "show": _show,
    "export": _export,
    "delete": _delete,
}


def run_command(args: argparse.Namespace) -> int:
    COMMANDS[args.demos_command](args)
    return 0
