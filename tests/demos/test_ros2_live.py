"""Live joint states from ROS 2 over Zenoh (skillbus.demos.ros2, `skillbus demos record --ros2`).

No ROS install: the publishers here reproduce what ROS 2 puts on Zenoh, byte for byte as
ros2/rmw_zenoh's docs/design.md states it (commit 2feea92b2e423b74ae2a4c0171c56ac851db45af):

- rmw_zenoh: key ``<domain>/<topic without leading '/'>/sensor_msgs::msg::dds_::JointState_/<hash>``
  (``TypeHashNotSupported`` from Humble, ``RIHS01_...`` from Jazzy), the CDR message as
  rosbags' own serializer writes it, and the 33-byte attachment serialised with zenoh-ext
  (the serializer rmw_zenoh uses through zenoh-cpp): sequence number from 1, source
  timestamp, GID. The Jazzy publisher is a zenoh-ext advanced publisher with a cache and
  sample-miss heartbeats, as rmw_zenoh declares one for a TRANSIENT_LOCAL, RELIABLE topic.
- zenoh-bridge-ros2dds: key ``<topic without leading '/'>``, the same CDR, no attachment.

Joints come in a shuffled order (two orders alternating) with a gripper joint among them.
Every wait is bounded; processes are the conftest `services` fixture's, cleaned up by it.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext as zext
from rosbags.typesys import Stores, get_typestore

from skillbus.bus.demo_messages import JointState
from skillbus.bus.transport import TransportConfig, open_session, put
from skillbus.bus.wire import encode
from skillbus.cli import main as skillbus_main
from skillbus.demos.check import check_demo
from skillbus.demos.raw import DemoError
from skillbus.demos.ros2 import (
    FMT,
    HUMBLE_TYPE_HASH,
    JOINT_STATE_DDS,
    JOINT_STATE_RIHS01,
    Attachment,
    Ros2JointStream,
    dds_type_name,
    normalize_topic,
    subscription_key,
    topic_key,
)
from skillbus.demos.rosbag import JOINT_STATE
from skillbus.robot.model import JOINT_NAMES
from skillbus_recorder.client import RecorderClient

from ..conftest import wait_for

STORES = {"humble": get_typestore(Stores.ROS2_HUMBLE), "jazzy": get_typestore(Stores.ROS2_JAZZY)}
START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])
RATE = 250.0
EPOCH_NS = 1_733_000_000_123_000_000  # header stamps: the robot's clock, ROS time since the epoch
GRIPPER = "robotiq_85_left_knuckle_joint"
ORDERS = (
    ("wrist_3_joint", "elbow_joint", GRIPPER, "shoulder_pan_joint", "wrist_1_joint", "shoulder_lift_joint",
     "wrist_2_joint"),
    (GRIPPER, "shoulder_lift_joint", "wrist_2_joint", "wrist_3_joint", "shoulder_pan_joint", "elbow_joint",
     "wrist_1_joint"),
)
GID = bytes.fromhex("8b20917502ee955ac4476e0266340d5c")


def motion(n: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """A 2 s minimum-jerk motion at 250 Hz: header stamps (ns) and q (n, 6)."""
    s = np.arange(n) / (n - 1)
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    return EPOCH_NS + np.round(np.arange(n) / RATE * 1e9).astype(np.int64), START + np.outer(mj, GOAL - START)


def cdr(stamp_ns: int, names, positions, distro: str = "humble") -> bytes:
    """A sensor_msgs/msg/JointState as ur_robot_driver publishes it, serialised by rosbags (CDR, little-endian)."""
    store = STORES[distro]
    Time, Header = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    n = len(names)
    msg = store.types[JOINT_STATE](
        header=Header(stamp=Time(sec=int(stamp_ns) // 10**9, nanosec=int(stamp_ns) % 10**9), frame_id="base_link"),
        name=list(names), position=np.asarray(positions, dtype=np.float64), velocity=np.zeros(n), effort=np.zeros(n))
    return bytes(store.serialize_cdr(msg, JOINT_STATE))


def ur5_cdr(stamp_ns: int, q_row, order, prefix: str = "", distro: str = "humble") -> bytes:
    values = dict(zip(JOINT_NAMES, np.asarray(q_row).tolist(), strict=True), **{GRIPPER: 0.42})
    return cdr(stamp_ns, [n if n == GRIPPER else prefix + n for n in order], [values[n] for n in order], distro)


def rmw_attachment(sequence_number: int, source_ns: int, gid: bytes = GID) -> bytes:
    """The attachment as rmw_zenoh's AttachmentData::serialize_to_zbytes writes it, with zenoh-ext's serializer."""
    return zext.z_serialize((zext.Int64(sequence_number), zext.Int64(source_ns), gid)).to_bytes()


# ------------------------------------------------------------------ wire format
def test_attachment_bytes_are_the_documented_33():
    """design.md "Publishers": 8 bytes sequence number (int64 LE), 8 bytes timestamp (ns since the epoch,
    int64 LE), 1 byte GID length (16), 16 bytes GID."""
    att = Attachment(sequence_number=42, source_timestamp=0x1122334455667788, gid=bytes(range(0xF0, 0x100)))
    expected = bytes.fromhex(
        "2a00000000000000"                   # sequence number 42
        "8877665544332211"                   # source timestamp 0x1122334455667788 ns
        "10"                                 # GID length 16
        "f0f1f2f3f4f5f6f7f8f9fafbfcfdfeff"   # GID
    )
    assert att.encode() == expected and len(expected) == 33
    assert att.encode() == rmw_attachment(42, 0x1122334455667788, bytes(range(0xF0, 0x100)))  # zenoh-ext agrees
    assert Attachment.decode(expected) == att
    back = Attachment.decode(rmw_attachment(-1, -2))
    assert (back.sequence_number, back.source_timestamp, back.gid) == (-1, -2, GID)


def test_keyed_attachments_of_earlier_releases_are_read():
    """rmw_zenoh on Zenoh 1.x before PR #601 wrote each value after its name (attachment_helpers.cpp
    at 1cfc9f61b70d440b18ea8f92b7190c3654add499)."""
    keyed = (b"\x0fsequence_number" + struct.pack("<q", 7) + b"\x10source_timestamp" + struct.pack("<q", 99)
             + b"\x0asource_gid" + b"\x10" + GID)
    assert keyed == zext.z_serialize(("sequence_number", zext.Int64(7), "source_timestamp", zext.Int64(99),
                                      "source_gid", GID)).to_bytes()
    assert Attachment.decode(keyed) == Attachment(7, 99, GID, keyed=True)
    for bad, needle in ((keyed[:-1], "cut off"), (keyed + b"\x00", "after the GID"),
                        (b"\x0fsequence_numbex" + keyed[16:], "33")):
        with pytest.raises(ValueError, match=needle):
            Attachment.decode(bad)


def test_malformed_attachments_are_refused():
    good = Attachment(1, 2, GID).encode()
    for bad, needle in ((good[:32], "32 bytes"), (good + b"\x00", "34 bytes"), (b"", "0 bytes"),
                        (good[:16] + b"\x0f" + good[17:], "GID length byte is 15")):
        with pytest.raises(ValueError, match=needle):
            Attachment.decode(bad)
    with pytest.raises(ValueError, match="gid has 15 bytes"):
        Attachment(1, 2, GID[:15]).encode()


def test_keys_are_rmw_zenohs_and_the_bridges():
    assert dds_type_name(JOINT_STATE) == JOINT_STATE_DDS == "sensor_msgs::msg::dds_::JointState_"
    assert topic_key("/joint_states", type_hash=HUMBLE_TYPE_HASH) == \
        "0/joint_states/sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported"
    assert topic_key("/ur5/joint_states", domain=7) == \
        f"7/ur5/joint_states/sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_RIHS01}"  # the inner '/' stays
    assert topic_key("joint_states", domain=3, type_hash="X") == topic_key("/joint_states", domain=3, type_hash="X")
    assert topic_key("/joint_states", wire="bridge") == "joint_states"
    assert topic_key("/ur5/joint_states", wire="bridge") == "ur5/joint_states"
    assert subscription_key("/ur5/joint_states", domain=7) == "7/ur5/joint_states/*/*"
    assert subscription_key("/joint_states", wire="bridge") == "joint_states"
    # design.md's example key, rebuilt.
    assert topic_key("/robot1/chatter", ros_type="std_msgs/msg/String",
                     type_hash="RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18") == \
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" \
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    for bad in ("", "/", "/joint states", "//joint_states", "/joint_states/", "~/joint_states", "/1st",
                "/joint_states/*", "/a/{ns}"):
        with pytest.raises(ValueError, match="topic"):
            normalize_topic(bad)
    with pytest.raises(ValueError, match="wire"):
        topic_key("/joint_states", wire="dds")
    with pytest.raises(ValueError, match="domain"):
        topic_key("/joint_states", domain=-1)


def test_the_jointstate_type_hash_is_rosbags_for_every_distribution():
    for store in (get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS2_JAZZY),
                  get_typestore(Stores.ROS2_KILTED)):
        assert store.hash_rihs01(JOINT_STATE) == JOINT_STATE_RIHS01
        # The same function gives design.md's example hash for std_msgs/msg/String.
        assert store.hash_rihs01("std_msgs/msg/String") == \
            "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


# ----------------------------------------------------------- stream, no network
def feed_motion(stream: Ros2JointStream, key: str, n: int = 200, attachment: bool = True, zero_stamps=False,
                prefix: str = "") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ns, q = motion(n)
    source = ns + 1_500_000
    arrival = ns + 4_000_000
    for i in range(n):
        payload = ur5_cdr(0 if zero_stamps else int(ns[i]), q[i], ORDERS[i % 2], prefix)
        att = rmw_attachment(i + 1, int(source[i])) if attachment else None
        assert stream.feed(key, payload, att, int(arrival[i]))
    return ns, source, arrival, q


def test_header_stamps_joint_names_in_any_order_and_a_tf_prefix():
    stream = Ros2JointStream("/joint_states")
    key = topic_key("/joint_states", type_hash=HUMBLE_TYPE_HASH)
    ns, _, _, q = feed_motion(stream, key, prefix="ur_")
    raw, notes = stream.result()
    assert notes == []
    assert np.array_equal(raw.t, ns / 1e9) and np.array_equal(raw.q, q)
    assert raw.fmt == FMT and raw.units == "rad" and raw.source == "ros2 /joint_states (domain 0, rmw_zenoh)"
    assert raw.meta["tf_prefix"] == "ur_" and raw.meta["ignored_joints"] == [GRIPPER]
    assert raw.meta["type_hash"] == HUMBLE_TYPE_HASH and raw.meta["distro"] == "Humble"
    assert raw.meta["key"] == key and raw.meta["sequence_gaps"] == 0 and raw.meta["publishers"] == 1
    check_demo(raw)


def test_zero_header_stamps_fall_back_to_the_source_timestamp_then_arrival():
    stream = Ros2JointStream("/joint_states")
    _, source, _, q = feed_motion(stream, topic_key("/joint_states"), zero_stamps=True)
    raw, notes = stream.result()
    assert np.array_equal(raw.t, source / 1e9) and raw.meta["stamps"] == "source"
    assert notes == ["200 of 200 sample(s) have a zero header stamp (the publisher does not stamp its messages): "
                     "time is taken from the rmw_zenoh attachments' source timestamps (when the publisher sent "
                     "each message)"]
    bridge = Ros2JointStream("/joint_states", wire="bridge")
    _, _, arrival, _ = feed_motion(bridge, "joint_states", attachment=False, zero_stamps=True)
    raw, notes = bridge.result()
    assert np.array_equal(raw.t, arrival / 1e9) and raw.meta["stamps"] == "arrival"
    assert "time is taken from the arrival times here" in notes[0]
    asked = Ros2JointStream("/joint_states", stamps="arrival")
    _, _, arrival, _ = feed_motion(asked, topic_key("/joint_states"))
    raw, notes = asked.result()
    assert np.array_equal(raw.t, arrival / 1e9) and raw.meta["stamps"] == "arrival" and notes == []


def test_disorder_repeats_gaps_and_bad_samples_are_dropped_and_counted():
    key = topic_key("/joint_states")
    stream = Ros2JointStream("/joint_states")
    ns, q = motion(100)
    kept = []
    seq = 0
    for i in range(100):
        seq += 1
        if i == 50:
            seq += 4  # 4 samples lost on the way: one gap
        assert stream.feed(key, ur5_cdr(int(ns[i]), q[i], ORDERS[i % 2]), rmw_attachment(seq, int(ns[i])), 0)
        kept.append(i)
        if i == 20:  # the same sample again (same sequence number)
            assert not stream.feed(key, ur5_cdr(int(ns[i]), q[i], ORDERS[0]), rmw_attachment(seq, int(ns[i])), 0)
        if i == 30:  # an old sample, arriving late under a new sequence number
            seq += 1
            assert stream.feed(key, ur5_cdr(int(ns[10]), q[10], ORDERS[0]), rmw_attachment(seq, int(ns[10])), 0)
        if i == 40:  # the same stamp again from another publisher
            assert stream.feed(key, ur5_cdr(int(ns[i]), q[i], ORDERS[0]), rmw_attachment(1, 0, bytes(16)), 0)
    assert not stream.feed(key, b"\x00\x01\x00\x00garbage", rmw_attachment(seq + 1, 0), 0)
    assert not stream.feed(key, ur5_cdr(int(ns[99]) + 1, q[99], ORDERS[0])[:30], None, 0)  # cut off
    assert not stream.feed(key, cdr(int(ns[99]) + 2, [*JOINT_NAMES, "elbow_joint"], [0.0] * 7), None, 0)
    assert not stream.feed(key, cdr(int(ns[99]) + 3, JOINT_NAMES, [0.0] * 5), None, 0)
    assert not stream.feed(key, cdr(int(ns[99]) + 4, JOINT_NAMES, [0.0, np.nan, 0, 0, 0, 0]), None, 0)
    assert not stream.feed(key, cdr(int(ns[99]) + 5, [GRIPPER], [0.1]), None, 0)  # the gripper's own publisher
    assert not stream.feed(f"0/joint_states/std_msgs::msg::dds_::String_/{HUMBLE_TYPE_HASH}", b"x", None, 0)
    assert stream.feed(key, ur5_cdr(int(ns[99]) + 6, q[99], ORDERS[0]), b"\x01\x02", 0)  # attachment ignored
    raw, notes = stream.result()
    assert np.array_equal(raw.t[:100], ns / 1e9) and np.array_equal(raw.q[:100], q)
    assert raw.t.shape == (101,) and raw.t[100] == (ns[99] + 6) / 1e9
    meta = raw.meta
    assert (meta["out_of_order"], meta["repeated"], meta["malformed"], meta["unmatched"], meta["other_type"]) == \
        (1, 2, 5, 1, 1), meta
    assert (meta["sequence_gaps"], meta["samples_lost"], meta["publishers"]) == (1, 4, 2)
    assert meta["attachments_unreadable"] == 1 and meta["samples_received"] == 111
    text = "\n".join(notes)
    assert "1 sample(s) arrived out of order" in text and "2 repeated sample(s)" in text
    assert "5 malformed sample(s) were rejected (first: sample 103 on" in text
    assert "have 1 gap(s): 4 sample(s) published were not received" in text
    assert f"[{GRIPPER}] (1 sample(s))" in text and "std_msgs::msg::dds_::String_ (1)" in text


def test_named_joints_and_two_arms():
    key = topic_key("/joint_states")
    left = [f"left_{j}" for j in JOINT_NAMES]
    right = [f"right_{j}" for j in JOINT_NAMES]
    ns, q = motion(60)
    both = Ros2JointStream("/joint_states")
    mine = Ros2JointStream("/joint_states", joints=right)
    for i in range(60):
        payload = cdr(int(ns[i]), [*left, *right], [*(q[i] + 1.0), *q[i]])
        both.feed(key, payload, None, 0)
        mine.feed(key, payload, None, 0)
    with pytest.raises(DemoError) as err:
        both.result()
    assert "it has 2 UR arms (tf prefixes 'left_', 'right_'): name the six joints of one with --joints" in \
        str(err.value)
    raw, _ = mine.result()
    assert np.array_equal(raw.q, q) and raw.meta["joints"] == right and raw.meta["ignored_joints"] == sorted(left)
    with pytest.raises(ValueError, match="expected 6 distinct names"):
        Ros2JointStream(joints=right[:5])


def test_a_stream_without_the_ur5_joints_is_refused_naming_what_it_saw():
    stream = Ros2JointStream("/joint_states")
    names = [f"joint_{i}" for i in range(1, 7)]
    for i in range(5):
        stream.feed(topic_key("/joint_states"), cdr(EPOCH_NS + i, names, [0.0] * 6), None, 0)
    with pytest.raises(DemoError) as err:
        stream.result()
    assert str(err.value) == (
        "ROS 2 topic /joint_states (rmw_zenoh, domain 0, key 0/joint_states/*/*): none of the 5 sample(s) received "
        "is usable: 5 JointState sample(s) without the joints recorded; joint names seen [joint_1, joint_2, joint_3, "
        "joint_4, joint_5, joint_6] (5 sample(s)); expected the UR5's shoulder_pan_joint, shoulder_lift_joint, "
        "elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint (in any order, with or without a tf prefix such "
        "as 'ur_'; other joints are ignored; --joints names them otherwise)")
    with pytest.raises(DemoError, match="no sample received; is a publisher running with "
                                        "RMW_IMPLEMENTATION=rmw_zenoh_cpp and ROS_DOMAIN_ID=0"):
        Ros2JointStream("/joint_states").result()


def test_record_options_that_do_not_apply_are_refused(capsys):
    assert skillbus_main(["demos", "record", "--skill", "x", "--from", "robot/js", "--wire", "bridge"]) == 2
    assert "--wire: for --ros2 topics; --from KEY records skillbus's own JointState messages" in \
        capsys.readouterr().err
    assert skillbus_main(["demos", "record", "--skill", "x", "--ros2", "/joint states"]) == 2
    assert "--ros2: topic '/joint states' has the token 'joint states'" in capsys.readouterr().err
    assert skillbus_main(["demos", "record", "--skill", "x", "--ros2", "/js", "--joints", "a", "b"]) == 2
    assert "--joints has 2 name(s), expected the six distinct names" in capsys.readouterr().err
    assert skillbus_main(["demos", "record", "--skill", "x", "--ros2", "/js", "--wire", "bridge", "--domain",
                          "3"]) == 2
    assert "--domain: for --wire rmw_zenoh" in capsys.readouterr().err
    assert skillbus_main(["demos", "record", "--skill", "x", "--ros2", "/js", "--idle-stop", "0"]) == 2
    assert "--idle-stop is 0, expected seconds > 0" in capsys.readouterr().err
    for argv in (["demos", "record", "--skill", "x"],
                 ["demos", "record", "--skill", "x", "--from", "k", "--ros2", "/js"]):
        with pytest.raises(SystemExit) as done:
            skillbus_main(argv)
        assert done.value.code == 2
    assert "one of the arguments --from --ros2 is required" in capsys.readouterr().err


# ----------------------------------------------------------------- end to end
@pytest.fixture
def bus(services, tmp_path):
    services.router()
    proc, log = services.recorder(tmp_path / "demos.sqlite")
    session = open_session(TransportConfig(connect=(services.endpoint,)))
    try:
        yield services, session
    finally:
        session.close()


def start_recording(services, skill: str, *args: str):
    proc, log = services.start("demos", "record", "--skill", skill, *args, "--connect", services.endpoint,
                               name=f"record_{skill}")
    wait_for(lambda: b"recording ROS 2 topic" in log.read_bytes() or proc.poll() is not None, 30,
             "the record command to subscribe")
    assert proc.poll() is None, log.read_text()
    return proc, log


def wait_subscribed(session, key: str) -> None:
    """Until the router has told this session of a subscriber matching ``key`` (at most 20 s)."""
    probe = session.declare_publisher(key)
    try:
        wait_for(lambda: probe.matching_status.matching, 20, f"a subscriber matching {key}")
    finally:
        probe.undeclare()


CASES = {
    # name: (topic, wire, domain, type hash, tf prefix, distro of the CDR)
    "humble": ("/joint_states", "rmw_zenoh", 0, HUMBLE_TYPE_HASH, "", "humble"),
    "jazzy": ("/ur5/joint_states", "rmw_zenoh", 7, JOINT_STATE_RIHS01, "ur5_", "jazzy"),
    "bridge": ("/joint_states", "bridge", None, None, "", "humble"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
@pytest.mark.processes
def test_a_ros2_publisher_is_recorded_and_stored_as_published(bus, case):
    services, session = bus
    topic, wire, domain, type_hash, prefix, distro = CASES[case]
    args = ["--ros2", topic, "--max-seconds", "60"]
    if wire == "bridge":
        args += ["--wire", "bridge"]  # stopped with Ctrl-C below
    else:
        args += ["--idle-stop", "1.5"]
    if domain:
        args += ["--domain", str(domain)]
    proc, log = start_recording(services, f"live_{case}", *args)
    key = topic_key(topic, wire, domain or 0, type_hash or "")
    wait_subscribed(session, key)
    if case == "jazzy":  # as rmw_zenoh declares a TRANSIENT_LOCAL, RELIABLE publisher
        pub = zext.declare_advanced_publisher(session, key, cache=zext.CacheConfig(max_samples=10),
                                              sample_miss_detection=zext.MissDetectionConfig(
                                                  heartbeat=None, sporadic_heartbeat=0.5),
                                              publisher_detection=True)
    else:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    ns, q = motion()
    seq = 0
    try:
        for i in range(len(ns)):
            payload = ur5_cdr(int(ns[i]), q[i], ORDERS[i % 2], prefix, distro)
            seq += 1
            if i == 300 and wire == "rmw_zenoh":
                seq += 3  # three samples the publisher sent that never arrived: one sequence gap
            att = rmw_attachment(seq, time.time_ns()) if wire == "rmw_zenoh" else None
            pub.put(payload, attachment=att)
            if i in (100, 200):  # malformed: counted, skipped (rmw_zenoh attaches to every sample)
                seq += 1
                att = rmw_attachment(seq, time.time_ns()) if wire == "rmw_zenoh" else None
                pub.put(b"\x00\x01\x00\x00 not a JointState", attachment=att)
            if i % 25 == 0:
                time.sleep(0.01)
    finally:
        pub.undeclare()
    if wire == "bridge":
        time.sleep(1.0)  # the last samples on their way through the router
        os.kill(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)  # --idle-stop ends it once the publisher is quiet
    text = log.read_text()
    assert proc.returncode == 0, text
    assert f"stored 1 recorded demonstration of skill live_{case}" in text
    assert "2 malformed sample(s) were rejected" in text
    if wire == "rmw_zenoh":
        distro_text = "Humble" if case == "humble" else "Jazzy"
        assert f"receiving {key} (rmw_zenoh publisher, {distro_text}" in text
        assert "the rmw_zenoh sequence numbers have 1 gap(s): 3 sample(s) published were not received" in text
    else:
        assert f"receiving {key} (zenoh-bridge-ros2dds)" in text
    assert ("stopped (Ctrl-C)" if wire == "bridge" else "stopped (no sample for 1.5 s)") in text

    (item,) = RecorderClient(session).get(skill=f"live_{case}")
    assert item.fmt == FMT and item.units == "rad"
    assert np.array_equal(item.t, ns / 1e9) and np.array_equal(item.q, q)  # exactly what was published
    meta = json.loads(item.meta_json)
    assert meta["protocol"] == "ros2" and meta["wire"] == wire and meta["topic"] == topic
    assert meta["key"] == key and meta["malformed"] == 2 and meta["samples"] == len(ns)
    assert meta["stamps"] == "header" and meta["ignored_joints"] == [GRIPPER]
    assert meta["stopped_by"] == ("interrupt" if wire == "bridge" else "idle")
    if wire == "rmw_zenoh":
        assert meta["type_hash"] == type_hash and meta["domain"] == domain
        assert meta["sequence_gaps"] == 1 and meta["samples_lost"] == 3 and meta["publishers"] == 1
        assert meta["attachments_missing"] == 0 and "had no attachment" not in text
    if prefix:
        assert meta["tf_prefix"] == prefix


@pytest.mark.slow
@pytest.mark.processes
def test_a_ros2_stream_without_the_ur5_joints_is_refused_and_nothing_stored(bus):
    services, session = bus
    proc, log = start_recording(services, "wrong", "--ros2", "/joint_states", "--idle-stop", "1", "--max-seconds",
                                "60")
    key = topic_key("/joint_states", type_hash=HUMBLE_TYPE_HASH)
    wait_subscribed(session, key)
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    names = [f"joint_{i}" for i in range(1, 7)]
    ns, q = motion(50)
    try:
        for i in range(len(ns)):
            pub.put(cdr(int(ns[i]), names, q[i]), attachment=rmw_attachment(i + 1, int(ns[i])))
    finally:
        pub.undeclare()
    proc.wait(timeout=60)
    text = log.read_text()
    assert proc.returncode == 2, text
    assert ("none of the 50 sample(s) received is usable: 50 JointState sample(s) without the joints recorded; "
            "joint names seen [joint_1, joint_2, joint_3, joint_4, joint_5, joint_6] (50 sample(s)); expected the "
            "UR5's shoulder_pan_joint") in text
    assert RecorderClient(session).list().demos == ()


@pytest.mark.slow
@pytest.mark.processes
def test_idle_stop_ends_a_skillbus_stream_too(bus):
    services, session = bus
    key = "robot/ur5/joint_states"
    proc, log = services.start("demos", "record", "--skill", "idle", "--from", key, "--idle-stop", "1",
                               "--connect", services.endpoint, name="record_idle")
    wait_for(lambda: b"recording" in log.read_bytes() or proc.poll() is not None, 30, "the record command")
    wait_subscribed(session, key)
    ns, q = motion()
    for i in range(len(ns)):
        put(session, key, encode(JointState(float(ns[i] / 1e9), tuple(q[i]))))
    proc.wait(timeout=60)  # no stop message: the silence ends it
    assert proc.returncode == 0, log.read_text()
    (item,) = RecorderClient(session).get(skill="idle")
    assert item.t.shape == (len(ns),)
