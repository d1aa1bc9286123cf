"""Demonstrations from ROS bags (skillbus.demos.rosbag and `skillbus demos import BAG`).

Every bag is written into tmp_path with rosbags' own writers, the way `ros2 bag record`
(sqlite3 and MCAP storage) and `rosbag record` (ROS 1) write them: JointState messages
whose joints come in a shuffled order, two orders alternating, with a gripper joint among
them, header stamps from the robot's clock and receive times a few ms later with jitter.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from skillbus.bus.recorder_client import RecorderClient
from skillbus.bus.transport import TransportConfig, open_session
from skillbus.cli import main as skillbus_main
from skillbus.demos.check import check_demo
from skillbus.demos.raw import DemoError
from skillbus.demos.rosbag import (
    DEFAULT_REST_DURATION,
    DEFAULT_REST_SPEED,
    JOINT_STATE,
    cut_demos,
    is_bag,
    parse_range,
    read_bag_demos,
    read_joint_states,
    rest_pieces,
)
from skillbus.robot.model import JOINT_NAMES

START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])
RATE = 125.0
EPOCH_NS = 1_733_000_000_123_000_000  # header stamps: the robot's clock, ROS time since the epoch
GRIPPER = "robotiq_85_left_knuckle_joint"
ORDERS = (  # the joint order of even and of odd messages, with the gripper among them
    ("wrist_3_joint", "elbow_joint", GRIPPER, "shoulder_pan_joint", "wrist_1_joint", "shoulder_lift_joint",
     "wrist_2_joint"),
    (GRIPPER, "shoulder_lift_joint", "wrist_2_joint", "wrist_3_joint", "shoulder_pan_joint", "elbow_joint",
     "wrist_1_joint"),
)
KINDS = ("sqlite3", "mcap", "ros1")
STORES = {"ros2": get_typestore(Stores.ROS2_HUMBLE), "ros1": get_typestore(Stores.ROS1_NOETIC)}


# ------------------------------------------------------------------ recordings
def min_jerk(start, goal, duration: float) -> np.ndarray:
    """A minimum-jerk motion sampled at RATE, both ends included: q (n, 6)."""
    s = np.arange(int(round(duration * RATE)) + 1) / RATE / duration
    profile = 10 * s**3 - 15 * s**4 + 6 * s**5
    return np.asarray(start) + profile[:, None] * (np.asarray(goal) - np.asarray(start))


def hold(q, duration: float) -> np.ndarray:
    return np.tile(q, (int(round(duration * RATE)), 1))


@dataclass
class Session:
    """What a teaching session's bag holds: positions, both clocks, and where each motion is."""

    q: np.ndarray
    header_ns: np.ndarray
    bag_ns: np.ndarray
    motions: list[tuple[int, int]]  # first and last sample of each motion (its rest poses excluded)

    def rel(self, stamps: str = "header") -> np.ndarray:
        ns = self.header_ns if stamps == "header" else self.bag_ns
        return (ns - ns[0]) / 1e9


def session(seed: int = 0) -> Session:
    """Rest, S->G in 3 s, rest, G->S in 2.5 s with a 0.4 s hesitation halfway, rest, S->G, rest.

    Every sample carries 1e-5 rad of encoder noise; the rests last 1.5, 1.5, 1.2 and 1.5 s.
    """
    mid = (START + GOAL) / 2
    parts = [hold(START, 1.5), min_jerk(START, GOAL, 3.0)[1:], hold(GOAL, 1.5), min_jerk(GOAL, mid, 1.25)[1:],
             hold(mid, 0.4), min_jerk(mid, START, 1.25)[1:], hold(START, 1.2), min_jerk(START, GOAL, 3.0)[1:],
             hold(GOAL, 1.5)]
    bounds, k = [], 0
    for p in parts:
        bounds.append((k, k + len(p) - 1))
        k += len(p)
    motions = [(bounds[1][0], bounds[1][1]), (bounds[3][0], bounds[5][1]), (bounds[7][0], bounds[7][1])]
    rng = np.random.default_rng(seed)
    q = np.concatenate(parts) + rng.normal(0, 1e-5, (k, 6))
    header_ns = EPOCH_NS + np.round(np.arange(k) / RATE * 1e9).astype(np.int64)
    bag_ns = header_ns + 4_000_000 + rng.integers(0, 2_000_000, k)  # received 4-6 ms later
    return Session(q=q, header_ns=header_ns, bag_ns=bag_ns, motions=motions)


def joint_state(store, stamp_ns: int, names, positions):
    """A sensor_msgs/JointState as ur_robot_driver publishes it (velocities and efforts too)."""
    Time = store.types["builtin_interfaces/msg/Time"]
    Header = store.types["std_msgs/msg/Header"]
    header = {"stamp": Time(sec=int(stamp_ns) // 10**9, nanosec=int(stamp_ns) % 10**9), "frame_id": ""}
    if "seq" in Header.__dataclass_fields__:  # ROS 1
        header["seq"] = 0
    n = len(names)
    return store.types[JOINT_STATE](header=Header(**header), name=list(names),
                                    position=np.asarray(positions, dtype=np.float64), velocity=np.zeros(n),
                                    effort=np.zeros(n))


def ur5_message(store, stamp_ns: int, q_row: np.ndarray, order) -> object:
    values = dict(zip(JOINT_NAMES, q_row.tolist(), strict=True), **{GRIPPER: 0.42})
    return joint_state(store, stamp_ns, order, [values[n] for n in order])


def write_bag(path: Path, kind: str, topics: dict[str, tuple[str, list[tuple[int, object]]]]) -> Path:
    """Write ``{topic: (msgtype, [(receive time ns, message), ...])}`` as a bag of ``kind``.

    Returns the bag's path: ``path`` for rosbag2 (a directory), ``path`` + .bag for ROS 1.
    """
    if kind == "ros1":
        path = path.with_suffix(".bag")
        store = STORES["ros1"]
        writer = Writer1(path)
        serialize = store.serialize_ros1
    else:
        store = STORES["ros2"]
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=Writer2.VERSION_LATEST, storage_plugin=plugin)
        serialize = store.serialize_cdr
    with writer:
        written = []
        for topic, (msgtype, messages) in topics.items():
            connection = writer.add_connection(topic, msgtype, typestore=store)
            written.extend((ns, connection, msg) for ns, msg in messages)
        for ns, connection, msg in sorted(written, key=lambda x: x[0]):
            writer.write(connection, int(ns), serialize(msg, connection.msgtype))
    return path


def write_session(path: Path, kind: str, s: Session | None = None, extra: dict | None = None) -> Path:
    s = s or session()
    store = STORES["ros1" if kind == "ros1" else "ros2"]
    messages = [(int(s.bag_ns[i]), ur5_message(store, int(s.header_ns[i]), s.q[i], ORDERS[i % 2]))
                for i in range(len(s.q))]
    return write_bag(path, kind, {"/joint_states": (JOINT_STATE, messages), **(extra or {})})


def string_messages(kind: str, n: int = 3) -> tuple[str, list]:
    store = STORES["ros1" if kind == "ros1" else "ros2"]
    String = store.types["std_msgs/msg/String"]
    return "std_msgs/msg/String", [(EPOCH_NS + i * 10**8, String(data=f"hello {i}")) for i in range(n)]


def small_bag(tmp_path: Path, kind: str, rows: list[tuple[int, int, list[str], list[float]]],
              name: str = "bag") -> Path:
    """A bag of JointState messages given as (header ns, receive ns, names, positions)."""
    store = STORES["ros1" if kind == "ros1" else "ros2"]
    messages = [(bag_ns, joint_state(store, header_ns, names, pos)) for header_ns, bag_ns, names, pos in rows]
    return write_bag(tmp_path / name, kind, {"/joint_states": (JOINT_STATE, messages)})


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    """The session recorded once in each format (the tests only read them)."""
    root = tmp_path_factory.mktemp("bags")
    return {kind: write_session(root / f"session_{kind}", kind) for kind in KINDS}


# ---------------------------------------------------------------------- reading
@pytest.mark.parametrize("kind", KINDS)
def test_every_bag_format_reads_the_ur5_joints_by_name(bags, kind):
    s = session()
    states = read_joint_states(bags[kind])
    assert states.kind == ("ros1" if kind == "ros1" else "rosbag2")
    assert np.array_equal(states.q, s.q)  # shuffled names, a gripper among them: matched exactly
    assert np.array_equal(states.header_ns, s.header_ns) and np.array_equal(states.bag_ns, s.bag_ns)
    assert states.names == ORDERS[0] and states.ignored == (GRIPPER,)

    (whole,) = read_bag_demos(bags[kind])  # header stamps, no split: the whole bag
    assert whole.units == "rad" and whole.fmt == "rosbag"
    assert np.array_equal(whole.t, s.header_ns / 1e9) and np.array_equal(whole.q, s.q)
    duration = (s.header_ns[-1] - s.header_ns[0]) / 1e9
    assert whole.source == f"{bags[kind]} /joint_states 0.000-{duration:.3f} s"
    assert whole.meta["bag"] == str(bags[kind]) and whole.meta["topic"] == "/joint_states"
    assert whole.meta["stamps"] == "header" and whole.meta["ignored_joints"] == [GRIPPER]
    json.dumps(whole.meta)  # stored as JSON by the recorder
    checked = check_demo(whole)
    assert checked.demo.t[0] == 0.0 and checked.warnings == ()

    (received,) = read_bag_demos(bags[kind], stamps="bag")
    assert np.array_equal(received.t, s.bag_ns / 1e9) and not np.array_equal(received.t, whole.t)
    assert received.meta["stamps"] == "bag"
    check_demo(received)


@pytest.mark.parametrize("kind", ("sqlite3", "mcap"))
def test_a_rosbag2_storage_file_reads_as_its_bag_and_alone(bags, kind, tmp_path):
    (storage,) = [p for p in bags[kind].iterdir() if p.suffix in (".db3", ".mcap")]
    assert is_bag(storage) and is_bag(bags[kind])
    assert np.array_equal(read_joint_states(storage).q, session().q)
    alone = tmp_path / storage.name  # without its metadata.yaml
    shutil.copy(storage, alone)
    states = read_joint_states(alone)
    assert np.array_equal(states.q, session().q) and np.array_equal(states.header_ns, session().header_ns)


@pytest.mark.parametrize("drop", ("all", "joint_state"))
def test_rosbag2_without_message_definitions(tmp_path, drop):
    """A Humble-era sqlite3 bag embeds no definition (all), or a bag embeds some types only (joint_state)."""
    path = write_session(tmp_path / "humble", "sqlite3", extra={"/chatter": string_messages("sqlite3")})
    with sqlite3.connect(path / "humble.db3") as db:
        where = "" if drop == "all" else f" WHERE topic_type = '{JOINT_STATE}'"
        assert db.execute(f"DELETE FROM message_definitions{where}").rowcount >= 1
    db.close()
    states = read_joint_states(path)
    assert np.array_equal(states.q, session().q) and np.array_equal(states.header_ns, session().header_ns)


@pytest.mark.parametrize("mode", (CompressionMode.FILE, CompressionMode.MESSAGE))
def test_compressed_rosbag2(tmp_path, mode):
    s = session()
    store = STORES["ros2"]
    writer = Writer2(tmp_path / "zstd", version=Writer2.VERSION_LATEST, storage_plugin=StoragePlugin.SQLITE3)
    writer.set_compression(mode, CompressionFormat.ZSTD)
    with writer:
        connection = writer.add_connection("/joint_states", JOINT_STATE, typestore=store)
        for i in range(len(s.q)):
            msg = ur5_message(store, int(s.header_ns[i]), s.q[i], ORDERS[i % 2])
            writer.write(connection, int(s.bag_ns[i]), store.serialize_cdr(msg, JOINT_STATE))
    assert np.array_equal(read_joint_states(tmp_path / "zstd").q, s.q)


def test_demo_files_are_not_bags(tmp_path):
    assert not is_bag(tmp_path / "rec.csv") and not is_bag(tmp_path / "demo.json")


# ---------------------------------------------------------------------- cutting
@pytest.mark.parametrize("stamps", ("header", "bag"))
def test_time_ranges_cut_exactly_their_samples(bags, stamps):
    s = session()
    rel = s.rel(stamps)
    ranges = [parse_range("1.0:4.75"), parse_range("6.3:9.2"), parse_range("10.5:")]
    raws = read_bag_demos(bags["mcap"], stamps=stamps, ranges=ranges)
    assert len(raws) == 3
    ns = s.header_ns if stamps == "header" else s.bag_ns
    for raw, (start, end) in zip(raws, ranges, strict=True):
        inside = (rel >= start) & (rel <= (rel[-1] if end is None else end))
        assert np.array_equal(raw.t, ns[inside] / 1e9) and np.array_equal(raw.q, s.q[inside])
        first, last = np.flatnonzero(inside)[[0, -1]]
        assert raw.source == f"{bags['mcap']} /joint_states {rel[first]:.3f}-{rel[last]:.3f} s"
        assert raw.meta["messages"] == [first, last]
        check_demo(raw)
    assert [r.meta["range"] for r in raws] == ["1:4.75", "6.3:9.2", "10.5:"]
    assert raws[2].t[-1] == ns[-1] / 1e9  # "10.5:" runs to the last message


@pytest.mark.parametrize("kind", KINDS)
def test_rest_detection_cuts_one_demo_per_motion(bags, kind):
    s = session()
    rel = s.rel()
    raws = read_bag_demos(bags[kind], split="rest")
    assert len(raws) == 3  # the 0.4 s hesitation in the second motion is shorter than the 1 s rest
    previous_last = -1
    for raw, (first, last) in zip(raws, s.motions, strict=True):
        a, b = raw.meta["messages"]
        assert previous_last < a  # in time order, no sample in two demos
        previous_last = b
        # A contiguous piece of the bag holding the whole motion and little of the rests.
        assert np.array_equal(raw.t, s.header_ns[a:b + 1] / 1e9) and np.array_equal(raw.q, s.q[a:b + 1])
        assert rel[first] - 0.1 <= rel[a] <= rel[first] + 0.2 and rel[last] - 0.2 <= rel[b] <= rel[last] + 0.1
        # It starts and ends at rest: on the rest poses up to the noise and the first mrad of motion.
        assert np.abs(raw.q[0] - s.q[first - 1]).max() < 2e-3 and np.abs(raw.q[-1] - s.q[last + 1]).max() < 2e-3
        assert raw.meta["split"] == "rest" and raw.meta["rest_speed"] == DEFAULT_REST_SPEED
        assert raw.meta["rest_duration"] == DEFAULT_REST_DURATION
        checked = check_demo(raw)
        np.testing.assert_allclose(checked.demo.t[-1], rel[b] - rel[a], atol=1e-9)

    shorter = read_bag_demos(bags[kind], split="rest", rest_duration=0.3)
    assert len(shorter) == 4  # now the hesitation ends a demo
    assert shorter[0].meta["messages"] == raws[0].meta["messages"]
    assert shorter[3].meta["messages"] == raws[2].meta["messages"]
    assert shorter[1].meta["messages"][0] == raws[1].meta["messages"][0]
    assert shorter[2].meta["messages"][1] == raws[1].meta["messages"][1]
    # A threshold above the motions' speeds leaves nothing to cut.
    with pytest.raises(DemoError, match=r"no motion found: in all 1[0-9.]+ s every joint stays below 5 rad/s"):
        read_bag_demos(bags[kind], split="rest", rest_speed=5.0)


def test_rest_detection_within_ranges(bags):
    s = session()
    rel = s.rel()
    alone = read_bag_demos(bags["sqlite3"], split="rest")
    raws = read_bag_demos(bags["sqlite3"], split="rest", ranges=[(0.0, 10.05)])
    assert len(raws) == 2  # the first two motions; the third starts at 10.1 s
    assert all(raw.meta["range"] == "0:10.05" for raw in raws)
    assert [r.meta["messages"] for r in raws] == [r.meta["messages"] for r in alone[:2]]
    # A range that ends less than a rest after a motion ends that motion's demo.
    raws = read_bag_demos(bags["sqlite3"], split="rest", ranges=[(0.0, 9.0)])
    assert [r.meta["messages"] for r in raws] == [alone[0].meta["messages"], [alone[1].meta["messages"][0], 1125]]
    assert rel[1125] <= 9.0 < rel[1126]
    with pytest.raises(DemoError, match=r"range 4.6:5.9 s every joint stays below 0.02 rad/s"):
        read_bag_demos(bags["sqlite3"], split="rest", ranges=[(4.6, 5.9)])  # the rest at the goal
    assert rel[-1] > 9.0


def test_rest_pieces_at_the_edges():
    t = np.arange(500) / 500.0 * 4  # 4 s at 125 Hz
    q = np.tile(START, (500, 1))
    assert rest_pieces(t, q) == []  # only rest
    moving = q + np.outer(t, np.ones(6)) * 0.1  # 0.1 rad/s throughout: no rest
    assert rest_pieces(t, moving) == [(0, 499)]
    ramp = q.copy()
    ramp[:250] += np.outer(t[:250] - t[250], np.ones(6)) * 0.1  # moving first, then 2 s still
    (piece,) = rest_pieces(t, ramp)
    assert piece[0] == 0 and 250 <= piece[1] <= 257  # the first still sample, up to SPEED_WINDOW / 2 after
    with pytest.raises(ValueError, match="rest_speed is 0, expected a number > 0"):
        rest_pieces(t, q, rest_speed=0)
    with pytest.raises(ValueError, match="rest_duration is -1.0, expected a number > 0"):
        rest_pieces(t, q, rest_duration=-1.0)


def test_parse_range():
    assert parse_range("2.5:8") == (2.5, 8.0)
    assert parse_range(" 3 : ") == (3.0, None)
    assert parse_range(":4") == (0.0, 4.0)
    for text, problem in (("5", "expected START:END"), ("a:3", "'a' is not a number"),
                          ("4:2", "does not end after it starts"), ("3:3", "does not end after"),
                          ("-1:2", "'-1' is not a time >= 0"), ("1:2:3", "expected START:END"),
                          ("nan:2", "'nan' is not a time >= 0")):
        with pytest.raises(ValueError, match=problem):
            parse_range(text)


def test_range_errors(bags):
    path = bags["mcap"]
    last = session().rel()[-1]
    with pytest.raises(DemoError, match=rf"range 5:30 s ends after the last message, at {last:.3f} s from the "
                                        r"first; write 5: to run to the end"):
        read_bag_demos(path, ranges=[(5.0, 30.0)])
    with pytest.raises(DemoError, match="range 30: s starts after the last message"):
        read_bag_demos(path, ranges=[(30.0, None)])
    with pytest.raises(DemoError, match="ranges 1:4 and 3:6 s overlap"):
        read_bag_demos(path, ranges=[(1.0, 4.0), (3.0, 6.0)])
    with pytest.raises(DemoError, match="ranges 1:4 and 2: s overlap"):
        read_bag_demos(path, ranges=[(1.0, 4.0), (2.0, None)])
    with pytest.raises(DemoError, match="range 1.001:1.002 s holds no message"):
        read_bag_demos(path, ranges=[(1.001, 1.002)])
    # A range too short for a demonstration is cut, and check_demo names it.
    (short,) = read_bag_demos(path, ranges=[(1.0, 1.3)])
    with pytest.raises(DemoError, match=rf"demo '{path} /joint_states 1.000-1.296 s' is too short: it lasts 0.296 s"):
        check_demo(short)


# ----------------------------------------------------------------------- errors
def test_no_topic_of_that_name_lists_the_joint_state_topics(tmp_path):
    s = session()
    store = STORES["ros2"]
    other = [(int(s.bag_ns[i]), ur5_message(store, int(s.header_ns[i]), s.q[i], ORDERS[0])) for i in range(5)]
    path = write_session(tmp_path / "two_arms", "mcap", s, extra={"/ur5/joint_states": (JOINT_STATE, other),
                                                                   "/chatter": string_messages("mcap")})
    with pytest.raises(DemoError) as err:
        read_joint_states(path, topic="/joint_state")
    text = str(err.value)
    assert text.startswith(f"bag '{path}' has no topic '/joint_state'; its {JOINT_STATE} topics: ")
    assert f"/joint_states ({len(s.q)} messages), /ur5/joint_states (5 messages)" in text and "/chatter" not in text
    assert np.array_equal(read_joint_states(path, topic="/ur5/joint_states").q, s.q[:5])


def test_a_bag_without_joint_states_lists_its_topics(tmp_path):
    path = write_bag(tmp_path / "talk", "ros1", {"/chatter": string_messages("ros1")})
    with pytest.raises(DemoError, match=rf"bag '{path}' has no topic '/joint_states' and no {JOINT_STATE} topic at "
                                        r"all; its topics: /chatter \(std_msgs/msg/String\)"):
        read_joint_states(path)


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_message_type_on_the_topic(tmp_path, kind):
    path = write_session(tmp_path / "bag", kind, extra={"/chatter": string_messages(kind)})
    with pytest.raises(DemoError, match=rf"bag '{path}' topic '/chatter' holds std_msgs/msg/String, expected "
                                        rf"{JOINT_STATE}; its {JOINT_STATE} topics: /joint_states \("):
        read_joint_states(path, topic="/chatter")


@pytest.mark.parametrize("kind", KINDS)
def test_empty_topic(tmp_path, kind):
    path = write_bag(tmp_path / "empty", kind, {"/joint_states": (JOINT_STATE, [])})
    with pytest.raises(DemoError, match=rf"bag '{path}' topic '/joint_states' has no messages, expected "
                                        rf"{JOINT_STATE} messages of the UR5's joints"):
        read_joint_states(path)


def test_a_missing_joint_names_the_bag_topic_joint_and_the_names_found(tmp_path):
    names = [n for n in JOINT_NAMES if n != "wrist_3_joint"] + [GRIPPER]
    ok = list(JOINT_NAMES)
    rows = [(EPOCH_NS, EPOCH_NS, ok, [0.0] * 6), (EPOCH_NS + 8_000_000, EPOCH_NS + 8_000_000, names, [0.0] * 6)]
    path = small_bag(tmp_path, "sqlite3", rows)
    with pytest.raises(DemoError) as err:
        read_joint_states(path)
    assert str(err.value) == (
        f"bag '{path}' topic '/joint_states': message 1 has no joint wrist_3_joint; its joints: "
        f"shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, {GRIPPER}; expected "
        f"the UR5's {', '.join(JOINT_NAMES)} (in any order; other joints are ignored)"
    )


def test_malformed_joint_lists(tmp_path):
    twice = small_bag(tmp_path, "mcap", [(EPOCH_NS, EPOCH_NS, [*JOINT_NAMES, "elbow_joint"], [0.0] * 7)], "twice")
    with pytest.raises(DemoError, match="message 0 names joint elbow_joint twice"):
        read_joint_states(twice)
    short = small_bag(tmp_path, "mcap", [(EPOCH_NS, EPOCH_NS, [*JOINT_NAMES, GRIPPER], [0.0] * 6)], "short")
    with pytest.raises(DemoError, match="message 0 has 7 joint names but 6 positions, expected one position per name"):
        read_joint_states(short)


def test_a_message_that_cannot_be_decoded(tmp_path):
    store = STORES["ros2"]
    good = store.serialize_cdr(joint_state(store, EPOCH_NS, JOINT_NAMES, [0.0] * 6), JOINT_STATE)
    with Writer2(tmp_path / "bad", version=Writer2.VERSION_LATEST, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/joint_states", JOINT_STATE, typestore=store)
        writer.write(connection, EPOCH_NS, good)
        writer.write(connection, EPOCH_NS + 8_000_000, good[:20])  # cut off
    with pytest.raises(DemoError, match=rf"bag '{tmp_path / 'bad'}' topic '/joint_states': message 1 cannot be "
                                        rf"decoded as {JOINT_STATE} \("):
        read_joint_states(tmp_path / "bad")


@pytest.mark.parametrize("kind", KINDS)
def test_unreadable_bags(tmp_path, kind):
    """A real bag whose storage file is damaged: cut off mid-write (a killed recording) or overwritten."""
    path = write_session(tmp_path / "bag", kind)
    storage = path if kind == "ros1" else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    data = storage.read_bytes()
    what = "ROS 1" if kind == "ros1" else "rosbag2"
    repair = {"ros1": "; `rosbag reindex` repairs a recording that was killed",
              "mcap": "; `mcap recover` repairs a recording that was killed", "sqlite3": ""}[kind]
    for damaged in (data[: len(data) // 2], data[:16] + b"\x07garbage" * 200):
        storage.write_bytes(damaged)
        with pytest.raises(DemoError) as err:
            read_joint_states(path)
        text = str(err.value)
        assert text.startswith(f"bag '{path}' cannot be read as a {what} bag (")
        assert text.endswith(f"): it is damaged or not a bag{repair}")


def test_paths_that_are_not_bags(tmp_path):
    with pytest.raises(DemoError, match=rf"bag '{tmp_path / 'nope.bag'}' does not exist; expected a rosbag2"):
        read_joint_states(tmp_path / "nope.bag")
    (tmp_path / "folder").mkdir()
    with pytest.raises(DemoError, match="is a directory without metadata.yaml, not a rosbag2 bag"):
        read_joint_states(tmp_path / "folder")
    killed = write_session(tmp_path / "killed", "sqlite3")  # `ros2 bag record` killed before writing metadata.yaml
    (killed / "metadata.yaml").unlink()
    with pytest.raises(DemoError, match=r"is a directory without metadata.yaml, holding killed.db3: pass that file "
                                        r"\(or restore metadata.yaml with `ros2 bag reindex`\)"):
        read_joint_states(killed)
    assert np.array_equal(read_joint_states(killed / "killed.db3").q, session().q)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DemoError, match=r"has the extension '.txt'; expected a rosbag2 directory"):
        read_joint_states(tmp_path / "notes.txt")
    garbage = tmp_path / "garbage.db3"
    garbage.write_bytes(b"\x00" * 100)
    with pytest.raises(DemoError, match="cannot be read as a rosbag2 bag"):
        read_joint_states(garbage)


@pytest.mark.parametrize("kind", ("mcap", "ros1"))
def test_zero_header_stamps_point_to_the_bag_times(tmp_path, kind):
    q = min_jerk(START, GOAL, 1.0)
    rows = [(0, EPOCH_NS + int(i * 8e6), list(JOINT_NAMES), q[i]) for i in range(len(q))]
    path = small_bag(tmp_path, kind, rows)
    with pytest.raises(DemoError, match=r"message 0 \(and 125 more\) has a zero header stamp: its publisher does "
                                        r"not stamp its messages; use the bag's receive times \(stamps='bag', "
                                        r"--stamps bag\)"):
        read_bag_demos(path)
    (raw,) = read_bag_demos(path, stamps="bag")
    check_demo(raw)


def test_header_stamps_going_backwards(tmp_path):
    q = min_jerk(START, GOAL, 1.0)
    header = EPOCH_NS + (np.arange(len(q)) * 8_000_000).astype(np.int64)
    header[50] = header[48]  # a stale stamp from a second publisher
    rows = [(int(header[i]), EPOCH_NS + i * 8_000_000 + 5_000_000, list(JOINT_NAMES), q[i]) for i in range(len(q))]
    path = small_bag(tmp_path, "sqlite3", rows)
    with pytest.raises(DemoError, match=r"topic '/joint_states': the header stamp of message 50 is 0.008000 s before "
                                        r"that of message 49: time goes backwards; the bag's receive times"):
        read_bag_demos(path)
    assert len(read_bag_demos(path, stamps="bag")) == 1


def test_bad_arguments(bags):
    states = read_joint_states(bags["mcap"])
    with pytest.raises(ValueError, match="stamps is 'ros', expected 'header' or 'bag'"):
        read_bag_demos(bags["mcap"], stamps="ros")
    with pytest.raises(ValueError, match="split is 'pause', expected 'none' or 'rest'"):
        cut_demos(states, split="pause")
    with pytest.raises(ValueError, match=r"rest_speed is nan, expected a number > 0 \(rad/s\)"):
        cut_demos(states, split="rest", rest_speed=float("nan"))


# ------------------------------------------------------------------------- CLI
def import_cli(capsys, *args: str) -> tuple[int, str, str]:
    """`skillbus demos import ...` in this process; the errors tested come before any network traffic."""
    code = skillbus_main(["demos", "import", *args, "--connect", "tcp/127.0.0.1:9"])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_refuses_bag_options_that_do_not_apply(bags, tmp_path, capsys):
    csv = tmp_path / "rec.csv"
    csv.write_text("# units: rad\ntime,q0,q1,q2,q3,q4,q5\n")
    code, _, err = import_cli(capsys, str(csv), "--skill", "pick", "--topic", "/arm/joint_states", "--split", "rest")
    assert code == 2 and "--topic: for ROS bags, and none of the files is one" in err  # --split cuts files too
    code, _, err = import_cli(capsys, str(bags["mcap"]), str(bags["ros1"]), "--skill", "pick", "--range", "1:4")
    assert code == 2 and "--range cuts one recording, and 2 are given; import them one at a time" in err
    code, _, err = import_cli(capsys, str(bags["mcap"]), "--skill", "pick", "--rest-speed", "0.05")
    assert code == 2 and "--rest-speed needs --split rest" in err
    with pytest.raises(SystemExit) as exited:
        import_cli(capsys, str(bags["mcap"]), "--skill", "pick", "--range", "4-6")
    assert exited.value.code == 2
    assert "argument --range: range '4-6': expected START:END in seconds" in capsys.readouterr().err


def test_cli_reports_a_piece_that_fails_its_check(bags, capsys):
    code, out, err = import_cli(capsys, str(bags["ros1"]), "--skill", "pick", "--range", "1:4.75", "--range", "5:5.2")
    assert code == 2
    assert "bag " + str(bags["ros1"]) + ": 2 demonstration(s) on /joint_states, header stamps" in out
    assert f"error: demo '{bags['ros1']} /joint_states 5.000-5.200 s' is too short: it lasts 0.200 s" in err


# ------------------------------------------------------------------ end to end
@pytest.mark.slow
@pytest.mark.processes
def test_bags_import_into_the_recorder_end_to_end(services, bags, tmp_path):
    services.router()
    services.recorder(tmp_path / "demos.sqlite")
    s = session()
    expected = read_bag_demos(bags["mcap"], split="rest")
    done = services.cli("demos", "import", str(bags["mcap"]), "--skill", "pick", "--split", "rest",
                        "--connect", services.endpoint)
    assert done.returncode == 0, done.stderr
    pieces = ", ".join(f"{r.meta['from_s']:.3f}-{r.meta['to_s']:.3f}" for r in expected)
    assert f"bag {bags['mcap']}: 3 demonstration(s) on /joint_states, header stamps, s from the first message: " \
           f"{pieces}\n" in done.stdout
    assert "stored 3 demonstration(s) of skill pick" in done.stdout
    # The second motion goes back from the goal to the start: the recorder warns, and stores it.
    assert f"warning: demo '{expected[1].source}' starts 0.999 rad from the median start of the other 1 demo" \
           in done.stdout

    ranges = ["1:4.75", "6.3:9.2"]
    done = services.cli("demos", "import", str(bags["ros1"]), "--skill", "ros1", "--stamps", "bag",
                        "--range", ranges[0], "--range", ranges[1], "--connect", services.endpoint)
    assert done.returncode == 0, done.stderr
    assert "stored 2 demonstration(s) of skill ros1" in done.stdout

    session_ = open_session(TransportConfig(connect=(services.endpoint,)))
    try:
        client = RecorderClient(session_)
        stored = client.get(skill="pick")
        from_ros1 = client.get(skill="ros1")
    finally:
        session_.close()
    assert [item.source for item in stored] == [raw.source for raw in expected]
    for item, raw in zip(stored, expected, strict=True):
        assert item.fmt == "rosbag" and item.units == "rad"
        assert np.array_equal(item.t, raw.t) and np.array_equal(item.q, raw.q)  # exactly as in the bag
        meta = json.loads(item.meta_json)
        assert meta["bag"] == str(bags["mcap"]) and meta["topic"] == "/joint_states" and meta["split"] == "rest"
    rel = s.rel("bag")
    for item, text in zip(from_ros1, ranges, strict=True):
        start, end = parse_range(text)
        inside = (rel >= start) & (rel <= end)
        assert np.array_equal(item.t, s.bag_ns[inside] / 1e9) and np.array_equal(item.q, s.q[inside])
        assert json.loads(item.meta_json)["range"] == text and json.loads(item.meta_json)["stamps"] == "bag"
