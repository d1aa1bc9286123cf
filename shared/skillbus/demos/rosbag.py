"""Demonstrations from ROS bags: sensor_msgs/JointState topics, read without a ROS install.

A UR5 driven through ROS (ur_robot_driver, or any bridge that publishes joint states)
is usually recorded with ``ros2 bag record`` or ``rosbag record``, often one bag for a
whole teaching session. :func:`read_joint_states` reads one JointState topic of such a
bag through the pure-Python ``rosbags`` library; :func:`cut_demos` (or both at once,
:func:`read_bag_demos`) cuts it into one :class:`~skillbus.demos.raw.RawDemo` per
demonstration, by explicit time ranges or at the rests between motions. Each piece then
goes through :func:`skillbus.demos.check.check_demo` like every other format: nothing here
judges a demonstration, it only finds them.

Bags
----
rosbag2
    A directory with ``metadata.yaml`` and its storage files, sqlite3 (``.db3``) or
    MCAP (``.mcap``), zstd-compressed or not. The path of a storage file is accepted too: when
    its directory's ``metadata.yaml`` names it, the whole bag is read (split bags,
    compression), otherwise the file alone.
ROS 1
    A ``.bag`` file.

Bags that embed their message definitions (ROS 1, MCAP, sqlite3 from Iron on) are
decoded with them; older sqlite3 bags with the standard JointState definition.

Joints and time
---------------
Joints are matched by name, in whatever order the message lists them; names other than
the UR5's six (a gripper, a second arm) are ignored, and a message without one of the
six is an error. Positions are radians (JointState's unit). Time comes from each
message's ``header.stamp`` (default: when the driver sampled the joints) or from the
bag's receive time (``stamps="bag"``: when the recorder got the message, which includes
the transport's delays and jitter; for publishers that leave the stamp at zero). The
samples keep those times exactly, in seconds; ranges and demo sources give them as
seconds from the first message of the topic.

Cutting
-------
Ranges and rest detection (``split="rest"``) are those of :mod:`skillbus.demos.cut`,
which cuts demo files the same way; ranges count seconds from the first message of the
topic on the chosen time base.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from skillbus.demos.cut import (
    DEFAULT_REST_DURATION,
    DEFAULT_REST_SPEED,
    SPEED_WINDOW,
    SPLITS,
    check_positive,
    cut_windows,
    format_range,
    joint_speeds,
    parse_range,
    rest_pieces,
)
from skillbus.demos.raw import DemoError, RawDemo, clip_source, plural
from skillbus.errors import SkillbusError
from skillbus.robot.model import JOINT_NAMES

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader

__all__ = [
    "DEFAULT_TOPIC",
    "DEFAULT_REST_SPEED",
    "DEFAULT_REST_DURATION",
    "SPEED_WINDOW",
    "STAMPS",
    "SPLITS",
    "JOINT_STATE",
    "JointStates",
    "JointNamesError",
    "joint_columns",
    "joint_row",
    "header_stamp_ns",
    "decode_joint_state_cdr",
    "is_bag",
    "parse_range",
    "read_joint_states",
    "joint_speeds",
    "rest_pieces",
    "cut_demos",
    "read_bag_demos",
]

#: Topic read when none is given (ur_robot_driver's and joint_state_broadcaster's).
DEFAULT_TOPIC = "/joint_states"
#: Values of ``stamps``: the messages' header stamps, or the bag's receive times.
STAMPS = ("header", "bag")
#: The message type read, as rosbags names it for ROS 1 and ROS 2 alike.
JOINT_STATE = "sensor_msgs/msg/JointState"

_BAG_SUFFIXES = (".bag", ".db3", ".mcap")
_EXPECTED_BAG = "expected a rosbag2 directory (with metadata.yaml), its .db3 or .mcap file, or a ROS 1 .bag file"


def _error(bag: str, text: str) -> DemoError:
    return DemoError(f"bag '{bag}' {text}")


# ------------------------------------------------------------------------ types
@dataclass(frozen=True)
class JointStates:
    """The UR5's joints as one JointState topic of a bag holds them, in bag order.

    Attributes
    ----------
    bag : str
        The bag's path as given (for messages and demo sources).
    kind : str
        "rosbag2" or "ros1".
    topic : str
    header_ns : int64 array, shape (n,)
        Each message's header.stamp, nanoseconds.
    bag_ns : int64 array, shape (n,)
        Each message's receive time in the bag, nanoseconds.
    q : array, shape (n, 6)
        Joint positions in radians, JOINT_NAMES order.
    names : tuple of str
        The joint names of the first message, in its order.
    ignored : tuple of str
        Joint names present in the messages that are not the UR5's, sorted.
    """

    bag: str
    kind: str
    topic: str
    header_ns: np.ndarray
    bag_ns: np.ndarray
    q: np.ndarray
    names: tuple[str, ...]
    ignored: tuple[str, ...]

    @property
    def n_messages(self) -> int:
        return int(self.q.shape[0])

    def stamps_ns(self, stamps: str) -> np.ndarray:
        """The time of each message on the chosen time base ("header" or "bag"), nanoseconds."""
        if stamps not in STAMPS:
            raise ValueError(f"stamps is {stamps!r}, expected 'header' or 'bag'")
        return self.header_ns if stamps == "header" else self.bag_ns


# ----------------------------------------------------------------------- paths
def is_bag(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a ROS bag (a directory, a .db3, .mcap or .bag file) rather than a demo file."""
    path = Path(path)
    return path.is_dir() or path.suffix.lower() in _BAG_SUFFIXES


def _resolve(path: Path, bag: str) -> tuple[Path, str]:
    """The path to open and the kind of bag, or a DemoError saying what ``path`` is instead."""
    if not path.exists():
        raise _error(bag, f"does not exist; {_EXPECTED_BAG}")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            storage = sorted(p.name for p in path.iterdir() if p.suffix.lower() in (".db3", ".mcap"))
            if storage:  # `ros2 bag record` writes metadata.yaml last: a killed recording has none
                raise _error(bag, f"is a directory without metadata.yaml, holding {', '.join(storage)}: pass "
                                  f"{'that file' if len(storage) == 1 else 'one of them'} (or restore metadata.yaml "
                                  "with `ros2 bag reindex`)")
            raise _error(bag, f"is a directory without metadata.yaml, not a rosbag2 bag; {_EXPECTED_BAG}")
        return path, "rosbag2"
    suffix = path.suffix.lower()
    if suffix == ".bag":
        if path.suffix != ".bag":  # rosbags tells ROS 1 from rosbag2 by the exact suffix
            raise _error(bag, f"has the extension {path.suffix!r}; rename it to end in '.bag'")
        return path, "ros1"
    if suffix in (".db3", ".mcap"):
        metadata = path.parent / "metadata.yaml"
        try:
            listed = metadata.is_file() and path.name in metadata.read_text(errors="replace")
        except OSError:
            listed = False
        return (path.parent if listed else path), "rosbag2"
    raise _error(bag, f"has the extension {path.suffix or '(none)'!r}; {_EXPECTED_BAG}")


# ---------------------------------------------------------------------- reading
@functools.cache
def _typestore(kind: str):
    """The standard message definitions, for bags that do not embed theirs (rosbag2 before Iron).

    sensor_msgs/msg/JointState is the same in every ROS 2 distribution (Humble to Kilted:
    one RIHS01 hash), so Humble's definition decodes Jazzy's messages too.
    """
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)


def decode_joint_state_cdr(data: bytes) -> Any:
    """One CDR-serialised sensor_msgs/msg/JointState (with its 4-byte encapsulation header),
    decoded with the standard definition; whatever rosbags raises for bytes that are not one."""
    return _typestore("rosbag2").deserialize_cdr(data, JOINT_STATE)


def _open(path: Path, kind: str, bag: str) -> AnyReader:
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=_typestore(kind))
        reader.open()
    except Exception as exc:  # a corrupt bag raises whatever its parser meets (sqlite, struct, yaml, ...)
        mcap = path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap*")))
        repair = ("; `rosbag reindex` repairs a recording that was killed" if kind == "ros1" else
                  "; `mcap recover` repairs a recording that was killed" if mcap else "")
        raise _error(bag, f"cannot be read as a {'ROS 1' if kind == 'ros1' else 'rosbag2'} bag "
                          f"({type(exc).__name__}: {exc}): it is damaged or not a bag{repair}") from None
    return reader


def _decoder(reader: AnyReader, kind: str) -> Callable[[bytes], Any]:
    """Deserialise JointState with the bag's own definition, else with the standard one.

    A bag can embed definitions for some of its types only; rosbags then has none for
    the others.
    """
    if JOINT_STATE in reader.typestore.types:
        return lambda data: reader.deserialize(data, JOINT_STATE)
    if kind == "ros1":
        store = _typestore(kind)
        return lambda data: store.deserialize_ros1(data, JOINT_STATE)
    return decode_joint_state_cdr


def _topic_list(topics: dict, only_joint_states: bool) -> str:
    names = [f"{name} ({plural(info.msgcount, 'message')})" if only_joint_states else f"{name} ({info.msgtype})"
             for name, info in sorted(topics.items()) if not only_joint_states or info.msgtype == JOINT_STATE]
    return ", ".join(names)


def read_joint_states(path: str | os.PathLike, topic: str = DEFAULT_TOPIC) -> JointStates:
    """The UR5's joint positions from one sensor_msgs/JointState topic of a bag.

    Parameters
    ----------
    path : str or path-like
        A rosbag2 directory, its .db3 or .mcap file, or a ROS 1 .bag file.
    topic : str
        The JointState topic (default :data:`DEFAULT_TOPIC`).

    Returns
    -------
    JointStates
        Every message of the topic, in the bag's order.

    Raises
    ------
    DemoError
        The bag cannot be read, has no such topic (the message lists the JointState
        topics it has), the topic holds another type or no message, a message cannot be
        decoded, lacks one of the UR5's joints or has not one position per name.
    """
    path = Path(path)
    bag = str(path)
    where = f"topic '{topic}'"
    opened, kind = _resolve(path, bag)
    reader = _open(opened, kind, bag)
    try:
        topics = reader.topics
        if topic not in topics:
            present = _topic_list(topics, only_joint_states=True)
            if present:
                raise _error(bag, f"has no topic '{topic}'; its {JOINT_STATE} topics: {present} "
                                  "(pass one as the topic)")
            others = _topic_list(topics, only_joint_states=False) or "none"
            raise _error(bag, f"has no topic '{topic}' and no {JOINT_STATE} topic at all; its topics: {others}")
        info = topics[topic]
        if info.msgtype != JOINT_STATE:
            present = _topic_list(topics, only_joint_states=True)
            hint = f"; its {JOINT_STATE} topics: {present}" if present else f"; it has no {JOINT_STATE} topic"
            held = info.msgtype or "messages of several types"
            raise _error(bag, f"{where} holds {held}, expected {JOINT_STATE}{hint}")
        decode = _decoder(reader, kind)
        header_ns: list[int] = []
        bag_ns: list[int] = []
        rows: list[np.ndarray] = []
        columns: dict[tuple[str, ...], np.ndarray] = {}  # names of a message -> index of each UR5 joint
        first_names: tuple[str, ...] = ()
        ignored: set[str] = set()
        k = -1
        messages = reader.messages(connections=[c for c in reader.connections if c.topic == topic])
        while True:
            try:
                item = next(messages, None)
            except Exception as exc:  # a truncated or corrupt storage file
                raise _error(bag, f"{where} cannot be read after message {k} ({type(exc).__name__}: {exc})") from None
            if item is None:
                break
            k += 1
            _, timestamp, data = item
            try:
                msg = decode(data)
            except Exception as exc:
                raise _error(bag, f"{where}: message {k} cannot be decoded as {JOINT_STATE} "
                                  f"({type(exc).__name__}: {exc})") from None
            names = tuple(msg.name)
            try:
                index = columns.get(names)
                if index is None:
                    index = joint_columns(names)
                    columns[names] = index
                    ignored.update(n for n in names if n not in JOINT_NAMES)
                    if not first_names:
                        first_names = names
                rows.append(joint_row(msg, index))
            except JointNamesError as exc:
                raise _error(bag, f"{where}: message {k} {exc}") from None
            header_ns.append(header_stamp_ns(msg))
            bag_ns.append(int(timestamp))
    finally:
        reader.close()
    if not rows:
        raise _error(bag, f"{where} has no messages, expected {JOINT_STATE} messages of the UR5's joints")
    return JointStates(
        bag=bag,
        kind=kind,
        topic=topic,
        header_ns=np.array(header_ns, dtype=np.int64),
        bag_ns=np.array(bag_ns, dtype=np.int64),
        q=np.stack(rows),
        names=first_names,
        ignored=tuple(sorted(ignored)),
    )


class JointNamesError(SkillbusError, ValueError):
    """A JointState message whose names or positions do not give the joints expected.

    The text continues "message K ..." (rosbag_io) or "sample K ..." (ros2_live): it says
    what the message has and what was expected.
    """


def joint_columns(names: Sequence[str], expected: Sequence[str] = JOINT_NAMES) -> np.ndarray:
    """Where each of the ``expected`` joints (default the UR5's) is in a message's name list.

    Any order; names not expected are ignored. Raises JointNamesError for a name listed
    twice or an expected joint missing, naming the message's joints and the expected ones.
    """
    names = tuple(names)
    found = ", ".join(names) if names else "none"
    for name in set(names):
        if names.count(name) > 1:
            raise JointNamesError(f"names joint {name} twice (its joints: {found})")
    missing = [j for j in expected if j not in names]
    if missing:
        whose = "the UR5's" if tuple(expected) == JOINT_NAMES else "the joints"
        raise JointNamesError(
            f"has no joint{'s' if len(missing) > 1 else ''} {', '.join(missing)}; its joints: "
            f"{found}; expected {whose} {', '.join(expected)} (in any order; other joints are ignored)"
        )
    return np.array([names.index(j) for j in expected])


def joint_row(msg: Any, index: np.ndarray) -> np.ndarray:
    """The positions of a JointState message at ``index`` (from :func:`joint_columns`), float64.

    Raises JointNamesError unless the message has one position per name.
    """
    n = len(msg.name)
    position = np.asarray(msg.position, dtype=np.float64)
    if position.shape != (n,):
        raise JointNamesError(f"has {n} joint names but {position.size} positions, expected one position per name")
    return position[index]


def header_stamp_ns(msg: Any) -> int:
    """A message's ``header.stamp`` in nanoseconds (0 when the publisher leaves it unset)."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# --------------------------------------------------------------------- cutting
def cut_demos(states: JointStates, stamps: str = "header", split: str = "none",
              ranges: Sequence[tuple[float, float | None]] = (), rest_speed: float = DEFAULT_REST_SPEED,
              rest_duration: float = DEFAULT_REST_DURATION) -> list[RawDemo]:
    """Cut a bag's joint states into demonstrations, each a RawDemo for check_demo.

    Parameters
    ----------
    states : JointStates
    stamps : {"header", "bag"}
        The time base: header stamps or the bag's receive times.
    split : {"none", "rest"}
        "none": one demonstration per range. "rest": the motions between rests within
        each range (see :func:`rest_pieces`).
    ranges : sequence of (start, end)
        Seconds from the first message on the chosen time base, both ends included; end
        None runs to the last message. Empty: the whole bag. They must not overlap.
    rest_speed, rest_duration : float
        Rest detection (rad/s, s) for ``split="rest"``.

    Returns
    -------
    list of RawDemo
        In time order within each range, ranges in the order given. Each has units
        "rad", fmt "rosbag" (a recorded topic), its times as recorded (seconds), the
        source "<bag> <topic> <from>-<to> s" (seconds from the first message) and meta
        naming the bag, topic, time base, message indices and range.

    Raises
    ------
    DemoError
        Zero header stamps, time going backwards, a range outside the recording,
        overlapping ranges, a split that finds no motion.
    ValueError
        ``stamps`` or ``split`` not one of their values; UsageError (a ValueError, the
        options ``--rest-speed``, ``--rest-duration``): ``rest_speed`` or ``rest_duration``
        not a number > 0.
    """
    if split not in SPLITS:
        raise ValueError(f"split is {split!r}, expected 'none' or 'rest'")
    if split == "rest":
        check_positive("rest_speed", rest_speed, "rad/s")
        check_positive("rest_duration", rest_duration, "s")
    ns = states.stamps_ns(stamps)
    bag, where = states.bag, f"topic '{states.topic}'"
    if stamps == "header":
        zero = np.flatnonzero(ns == 0)
        if zero.size:
            more = f" (and {zero.size - 1} more)" if zero.size > 1 else ""
            raise _error(bag, f"{where}: message {int(zero[0])}{more} has a zero header stamp: "
                              "its publisher does not stamp its messages; use the bag's receive times (stamps='bag', "
                              "--stamps bag)")
    back = np.flatnonzero(np.diff(ns) < 0)
    if back.size:
        k = int(back[0]) + 1
        hint = "; the bag's receive times (stamps='bag', --stamps bag) are in order" if stamps == "header" else ""
        raise _error(bag, f"{where}: the {stamps} stamp of message {k} is {(ns[k - 1] - ns[k]) / 1e9:.6f} s before "
                          f"that of message {k - 1}: time goes backwards{hint}")
    rel = (ns - ns[0]) / 1e9
    windows = cut_windows(rel, states.q, lambda text: _error(bag, f"{where}: {text}"), split=split, ranges=ranges,
                          rest_speed=rest_speed, rest_duration=rest_duration, unit="message")
    t = ns / 1e9
    raws = []
    for a, b, window in windows:
        meta: dict[str, Any] = {
            "bag": bag,
            "bag_format": states.kind,
            "topic": states.topic,
            "stamps": stamps,
            "split": split,
            "messages": [a, b],
            "from_s": float(rel[a]),
            "to_s": float(rel[b]),
        }
        if window is not None:
            meta["range"] = format_range(*window)
        if split == "rest":
            meta["rest_speed"] = float(rest_speed)
            meta["rest_duration"] = float(rest_duration)
        if states.ignored:
            meta["ignored_joints"] = list(states.ignored)
        raws.append(RawDemo(
            t=t[a:b + 1], q=states.q[a:b + 1], units="rad", fmt="rosbag",
            source=clip_source(bag, f"{states.topic} {rel[a]:.3f}-{rel[b]:.3f} s"), meta=meta,
        ))
    return raws


def read_bag_demos(path: str | os.PathLike, topic: str = DEFAULT_TOPIC, stamps: str = "header",
                   split: str = "none", ranges: Sequence[tuple[float, float | None]] = (),
                   rest_speed: float = DEFAULT_REST_SPEED,
                   rest_duration: float = DEFAULT_REST_DURATION) -> list[RawDemo]:
    """The demonstrations of one JointState topic of a bag: :func:`read_joint_states`, then :func:`cut_demos`.

    Every RawDemo still has to pass :func:`skillbus.demos.check.check_demo`.
    """
    if stamps not in STAMPS:
        raise ValueError(f"stamps is {stamps!r}, expected 'header' or 'bag'")
    if split not in SPLITS:
        raise ValueError(f"split is {split!r}, expected 'none' or 'rest'")
    return cut_demos(read_joint_states(path, topic), stamps=stamps, split=split, ranges=ranges,
                     rest_speed=rest_speed, rest_duration=rest_duration)
