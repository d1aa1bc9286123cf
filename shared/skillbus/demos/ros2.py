"""Live sensor_msgs/JointState from a ROS 2 system over Zenoh, without a ROS install.

A ROS 2 system reaches Zenoh in one of two ways, and :func:`record_ros2` records a
demonstration from either (``skillbus demos record --ros2 TOPIC``; docs/demos.md):

``rmw_zenoh`` (ROS 2's Zenoh middleware, ``RMW_IMPLEMENTATION=rmw_zenoh_cpp``)
    Every message is a Zenoh put on ``<domain_id>/<topic>/<type>/<type_hash>``, e.g.
    ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13ee3a3...``: the topic
    is the fully qualified name without its leading (and trailing) ``/``, the ``/``
    inside it kept; the type is the DDS name ``<package>::msg::dds_::<Name>_``; the
    hash is ``TypeHashNotSupported`` on Humble and ``RIHS01_<sha256 of the type
    description>`` from Iron on (one value for JointState in every distribution,
    :data:`JOINT_STATE_RIHS01`). The payload is the CDR message with its 4-byte
    encapsulation header; every sample carries a 33-byte attachment, all integers
    little-endian (:class:`Attachment`)::

        offset  size  field
        0       8     sequence number, int64, per publisher, 1 for its first message
        8       8     source timestamp, int64, ns since the UNIX epoch (the publisher's
                      system clock when it published)
        16      1     16: the GID's length (a LEB128 length prefix, one byte for 16)
        17      16    publisher GID

    We subscribe to ``<domain_id>/<topic>/*/*``: one key chunk for the type, one for the
    hash, so Humble and Jazzy publishers both match and a publisher of another type on
    the topic is recognised (and reported) rather than mis-decoded.

``bridge`` (zenoh-bridge-ros2dds, next to a DDS-based ROS 2)
    The key is the topic without its leading ``/`` (with a bridge ``namespace`` in it
    if the bridge was given one); the payload is the same CDR; no attachment.

Sources (read, not copied): ros2/rmw_zenoh docs/design.md at 2feea92b2e423b74ae2a4c0171c56ac851db45af
("Topic and Service name mapping to Zenoh key expressions"; "Publishers": the attachment
layout); rmw_zenoh_cpp/src/detail/attachment_helpers.cpp at
534747dca92adf15e1b1b975123037ca278db5ba (sequence number, source timestamp, GID through
zenoh::ext::Serializer: int64s as 8 little-endian bytes, the std::array<uint8_t, 16> as a
LEB128 length and its bytes); rmw_zenoh_cpp/src/detail/liveliness_utils.cpp at
3411fdec149fe0c932f24d4d79ef908eb81d7482 (TopicInfo: domain, strip_slashes(name), type,
hash); rmw_zenoh_cpp/src/detail/type_support_common.cpp at
bfc065f8c80cc3bc4d1963dc44ac5a472460903a (``<namespace>::dds_::<name>_``); the Humble
branch's rmw_zenoh_cpp/src/detail/rmw_publisher_data.cpp at
046fd7c7ef58c3db9b79ef4eef4277754618db11 ("TypeHashNotSupported"; sequence numbers from 1;
source timestamp from the system clock; a 16-byte GID) and rmw_zenoh_cpp/CHANGELOG.rst at
03d282e77622210f4f29d6f1e6d5782e89b77d3e (the 33-byte layout on Humble from 0.1.2). The
JointState hash is rosbags' ``Typestore.hash_rihs01`` (which gives design.md's example
hash for std_msgs/msg/String too).

Earlier rmw_zenoh releases on Zenoh 1.x (before the "Change serialization format in
attachment_helpers.cpp" change, PR #601; Humble before 0.1.2) wrote the same three
values each after its name as a string ("sequence_number", "source_timestamp",
"source_gid"; 77 bytes, attachment_helpers.cpp at 1cfc9f61b70d440b18ea8f92b7190c3654add499):
:meth:`Attachment.decode` reads that form too.

Samples are matched to the UR5's joints by name whatever their order (with or without a
tf prefix, e.g. ``ur_shoulder_pan_joint``; or the names given as ``joints``), through
:mod:`skillbus.demos.rosbag`'s decoder and name matching, as bags are. Zenoh callbacks only
enqueue (the key, payload, attachment bytes and arrival time); all decoding happens in
the recording loop.
"""

from __future__ import annotations

import logging
import queue
import re
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from skillbus.demos.raw import DemoError, RawDemo
from skillbus.demos.rosbag import (
    DEFAULT_TOPIC,
    JOINT_STATE,
    JointNamesError,
    decode_joint_state_cdr,
    header_stamp_ns,
    joint_columns,
    joint_row,
)
from skillbus.errors import UsageError
from skillbus.robot.model import JOINT_NAMES

__all__ = [
    "WIRES",
    "STAMPS",
    "FMT",
    "JOINT_STATE_DDS",
    "HUMBLE_TYPE_HASH",
    "JOINT_STATE_RIHS01",
    "ATTACHMENT_BYTES",
    "GID_BYTES",
    "Attachment",
    "normalize_topic",
    "dds_type_name",
    "topic_key",
    "subscription_key",
    "distro_of",
    "Ros2JointStream",
    "record_ros2",
]

log = logging.getLogger("skillbus.ros2")

#: How the ROS 2 system reaches Zenoh: ROS 2's own middleware, or zenoh-bridge-ros2dds.
WIRES = ("rmw_zenoh", "bridge")
#: Time bases: the messages' header stamps (default), or when each sample arrived here.
STAMPS = ("header", "arrival")
#: RawDemo.fmt of a live ROS 2 recording (meta["protocol"] is "ros2" too).
FMT = "ros2"
#: The DDS type name rmw_zenoh puts in the key for sensor_msgs/msg/JointState.
JOINT_STATE_DDS = "sensor_msgs::msg::dds_::JointState_"
#: The type hash chunk of a Humble publisher's key (Humble has no type hashes).
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
#: REP-2011 type hash of sensor_msgs/msg/JointState (Iron, Jazzy, Kilted, Rolling alike).
JOINT_STATE_RIHS01 = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
#: Size of rmw_zenoh's attachment, and of the publisher GID in it.
ATTACHMENT_BYTES = 33
GID_BYTES = 16

_KEYED_FIELDS = ("sequence_number", "source_timestamp", "source_gid")
_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_LOGGED_PER_KIND = 10  # malformed samples logged one by one; the rest are counted


# ------------------------------------------------------------------ attachment
@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every sample: the publisher's sequence number, its
    source timestamp (ns since the UNIX epoch) and its 16-byte GID."""

    sequence_number: int
    source_timestamp: int
    gid: bytes
    keyed: bool = False  # decoded from the older form with field names

    def encode(self) -> bytes:
        """The 33 bytes rmw_zenoh writes (the current form)."""
        if len(self.gid) != GID_BYTES:
            raise ValueError(f"gid has {len(self.gid)} bytes, expected {GID_BYTES}")
        return struct.pack("<qqB", self.sequence_number, self.source_timestamp, GID_BYTES) + bytes(self.gid)

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        """Read an attachment, current (33 bytes) or keyed (77 bytes) form; ValueError otherwise."""
        data = bytes(data)
        if len(data) == ATTACHMENT_BYTES:
            seq, ts, n = struct.unpack_from("<qqB", data)
            if n != GID_BYTES:
                raise ValueError(f"GID length byte is {n}, expected {GID_BYTES}")
            return cls(seq, ts, data[17:])
        if data[:1] == bytes([len(_KEYED_FIELDS[0])]) and data[1:16] == _KEYED_FIELDS[0].encode():
            return cls._decode_keyed(data)
        raise ValueError(f"{len(data)} bytes ({data[:40].hex()}{'...' if len(data) > 40 else ''}), expected "
                         f"{ATTACHMENT_BYTES}: sequence number, source timestamp, GID length 16, GID")

    @classmethod
    def _decode_keyed(cls, data: bytes) -> Attachment:
        values: list = []
        at = 0
        for name in _KEYED_FIELDS:
            key, at = _leb128_bytes(data, at)
            if key != name.encode():
                raise ValueError(f"keyed attachment: field {key!r} where {name!r} was expected")
            if name == "source_gid":
                gid, at = _leb128_bytes(data, at)
                if len(gid) != GID_BYTES:
                    raise ValueError(f"keyed attachment: GID of {len(gid)} bytes, expected {GID_BYTES}")
                values.append(gid)
            else:
                if at + 8 > len(data):
                    raise ValueError(f"keyed attachment: cut off in {name}")
                values.append(struct.unpack_from("<q", data, at)[0])
                at += 8
        if at != len(data):
            raise ValueError(f"keyed attachment: {len(data) - at} bytes after the GID")
        return cls(values[0], values[1], values[2], keyed=True)


def _leb128_bytes(data: bytes, at: int) -> tuple[bytes, int]:
    """A LEB128 length at ``at`` and that many bytes after it; ValueError if cut off."""
    n = shift = 0
    while True:
        if at >= len(data) or shift > 28:
            raise ValueError("keyed attachment: bad or cut-off length")
        byte = data[at]
        at += 1
        n |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            break
    if at + n > len(data):
        raise ValueError("keyed attachment: cut off")
    return data[at:at + n], at + n


# ------------------------------------------------------------------------ keys
def normalize_topic(topic: str) -> str:
    """The fully qualified topic name (``/joint_states``), from it or from ``joint_states``.

    ValueError for names ROS 2 does not allow in a fully qualified name (empty tokens,
    tokens not of letters, digits and underscores starting with a letter or underscore,
    ``~`` or ``{}`` substitutions).
    """
    if not isinstance(topic, str) or not topic.strip("/"):
        raise ValueError(f"topic {topic!r} is empty, expected a ROS 2 topic name such as {DEFAULT_TOPIC}")
    name = topic if topic.startswith("/") else "/" + topic
    if name.endswith("/"):
        raise ValueError(f"topic {topic!r} ends with '/', expected a ROS 2 topic name such as {DEFAULT_TOPIC}")
    for token in name[1:].split("/"):
        if not _NAME_TOKEN.match(token):
            raise ValueError(f"topic {topic!r} has the token {token!r}: ROS 2 names are '/'-separated tokens of "
                             "letters, digits and underscores, not starting with a digit (no '~' or '{}')")
    return name


def dds_type_name(ros_type: str = JOINT_STATE) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_`` (rmw_zenoh's key chunk)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def topic_key(topic: str, wire: str = "rmw_zenoh", domain: int = 0, type_hash: str = JOINT_STATE_RIHS01,
              ros_type: str = JOINT_STATE) -> str:
    """The key a publisher of ``topic`` puts on: rmw_zenoh's ``<domain>/<topic>/<type>/<hash>``, or
    the bridge's ``<topic>``, the topic without its leading ``/``."""
    return _key(topic, wire, domain, f"{dds_type_name(ros_type)}/{type_hash}")


def subscription_key(topic: str, wire: str = "rmw_zenoh", domain: int = 0) -> str:
    """What :func:`record_ros2` subscribes to: ``<domain>/<topic>/*/*`` (any type, any hash), or the bridge's key."""
    return _key(topic, wire, domain, "*/*")


def _key(topic: str, wire: str, domain: int, type_and_hash: str) -> str:
    name = normalize_topic(topic)[1:]
    _check_wire(wire)
    if wire == "bridge":
        return name
    _check_domain(domain)
    return f"{domain}/{name}/{type_and_hash}"


def distro_of(type_hash: str) -> str:
    """Which ROS 2 distributions publish with this type hash chunk, in words."""
    if type_hash == HUMBLE_TYPE_HASH:
        return "Humble"
    if type_hash == JOINT_STATE_RIHS01:
        return "Jazzy, or another distribution from Iron on"
    if type_hash.startswith("RIHS01_"):
        return "a distribution from Iron on, but not the standard JointState's hash"
    return "unknown"


def _check_wire(wire: str) -> None:
    if wire not in WIRES:
        raise ValueError(f"wire is {wire!r}, expected one of {', '.join(WIRES)}")


def _check_domain(domain: int) -> None:
    if isinstance(domain, bool) or not isinstance(domain, int) or domain < 0:
        raise ValueError(f"domain is {domain!r}, expected a ROS_DOMAIN_ID >= 0")


# ---------------------------------------------------------------------- stream
class _Unmatched(Exception):
    """A message whose names do not give the joints wanted (skipped, counted, reported)."""


class Ros2JointStream:
    """The samples of one ROS 2 JointState topic, as they arrive, turned into a RawDemo.

    Feed it what the subscriber queued (:meth:`feed`), then take :meth:`result`. Nothing
    in here raises for a bad sample: a payload that is not a JointState (or names a joint
    twice, or has not one position per name, or a non-finite position) is logged and
    counted as malformed; a JointState without the wanted joints (another publisher on
    the topic, a gripper) is counted as unmatched; a sample of another message type on an
    rmw_zenoh key is counted too. :meth:`result` refuses a stream with no usable sample,
    saying what was seen.

    Parameters
    ----------
    topic : str
    wire : {"rmw_zenoh", "bridge"}
    domain : int
        ROS_DOMAIN_ID (rmw_zenoh only).
    joints : sequence of 6 str, optional
        The joint names of shoulder_pan .. wrist_3, in that order; default the UR5's
        names (JOINT_NAMES), with or without one tf prefix shared by all six.
    stamps : {"header", "arrival"}
        "header": each message's header.stamp; if a publisher leaves stamps at zero, the
        attachment's source timestamps (rmw_zenoh), else the arrival times, and a note
        says so. "arrival": when each sample reached this process (wall clock).
    """

    def __init__(self, topic: str = DEFAULT_TOPIC, wire: str = "rmw_zenoh", domain: int = 0,
                 joints: Sequence[str] | None = None, stamps: str = "header") -> None:
        self.topic = normalize_topic(topic)
        _check_wire(wire)
        if wire == "rmw_zenoh":
            _check_domain(domain)
        if stamps not in STAMPS:
            raise ValueError(f"stamps is {stamps!r}, expected 'header' or 'arrival'")
        if joints is not None:
            joints = tuple(joints)
            if len(joints) != len(JOINT_NAMES) or len(set(joints)) != len(joints) or not all(joints):
                # UsageError: `--joints` with an empty name passes the command's own check
                raise UsageError(f"joints {list(joints)}: expected {len(JOINT_NAMES)} distinct names, those of "
                                 f"{', '.join(JOINT_NAMES)} in that order")
        self.wire = wire
        self.domain = domain
        self.joints = joints
        self.stamps = stamps
        self.subscription = subscription_key(self.topic, wire, domain)
        self._rmw_prefix = f"{domain}/{self.topic[1:]}/"
        self.received = 0
        self.malformed = 0
        self.unmatched = 0
        self.other_type = 0
        self.repeated_sequence = 0  # a publisher's sequence number again or going back: dropped
        self.attachments_missing = 0
        self.attachments_unreadable = 0
        self.attachments_keyed = 0
        self.sequence_gaps = 0
        self.samples_lost = 0
        self.keys: Counter[str] = Counter()  # JointState keys seen, samples each
        self.other_types: Counter[str] = Counter()
        self.unmatched_names: dict[tuple[str, ...], int] = {}
        self.unmatched_reasons: dict[tuple[str, ...], str] = {}
        self.first_error = ""
        self.ignored: set[str] = set()
        self.prefixes: set[str] = set()
        self._columns: dict[tuple[str, ...], np.ndarray | _Unmatched] = {}
        self._last_sequence: dict[bytes, int] = {}
        self._rows: list[np.ndarray] = []
        self._header_ns: list[int] = []
        self._source_ns: list[int | None] = []
        self._arrival_ns: list[int] = []
        self._logged: Counter[str] = Counter()

    @property
    def n_usable(self) -> int:
        return len(self._rows)

    # -------------------------------------------------------------- feeding
    def feed(self, key: str, payload: bytes, attachment: bytes | None, arrival_ns: int) -> bool:
        """Take one sample; True if it was kept (a JointState with the wanted joints)."""
        self.received += 1
        where = f"sample {self.received - 1} on {key}"
        if self.wire == "rmw_zenoh":
            rest = key[len(self._rmw_prefix):] if key.startswith(self._rmw_prefix) else ""
            type_name, _, type_hash = rest.partition("/")
            if type_name != JOINT_STATE_DDS or not type_hash or "/" in type_hash:
                self.other_type += 1
                self.other_types[type_name or key] += 1
                return False
        if key not in self.keys:
            self._announce_key(key)
        self.keys[key] += 1
        stamp = None
        if attachment is not None:
            try:
                att = Attachment.decode(attachment)
            except ValueError as exc:
                self.attachments_unreadable += 1
                self._log("attachment", f"{where}: unreadable attachment, ignored: {exc}", logging.WARNING)
                att = None
            if att is not None:
                self.attachments_keyed += att.keyed
                last = self._last_sequence.get(att.gid)
                if last is not None and att.sequence_number <= last:
                    self.repeated_sequence += 1
                    return False
                if last is not None and att.sequence_number > last + 1:
                    self.sequence_gaps += 1
                    self.samples_lost += att.sequence_number - last - 1
                self._last_sequence[att.gid] = att.sequence_number
                stamp = att.source_timestamp
        elif self.wire == "rmw_zenoh":
            self.attachments_missing += 1
        try:
            msg = decode_joint_state_cdr(payload)
        except Exception as exc:  # whatever rosbags raises for bytes that are not a JointState
            return self._malformed(where, f"cannot be decoded as {JOINT_STATE} ({type(exc).__name__}: {exc})")
        names = tuple(msg.name)
        try:
            index = self._index(names)
        except JointNamesError as exc:
            return self._malformed(where, str(exc))
        except _Unmatched:
            self.unmatched += 1
            self.unmatched_names[names] = self.unmatched_names.get(names, 0) + 1
            return False
        try:
            row = joint_row(msg, index)
        except JointNamesError as exc:
            return self._malformed(where, str(exc))
        if not np.all(np.isfinite(row)):
            bad = [JOINT_NAMES[i] for i in np.flatnonzero(~np.isfinite(row))]
            return self._malformed(where, f"has non-finite positions for {', '.join(bad)}")
        self._rows.append(row)
        self._header_ns.append(header_stamp_ns(msg))
        self._source_ns.append(stamp)
        self._arrival_ns.append(int(arrival_ns))
        return True

    def _announce_key(self, key: str) -> None:
        if self.wire == "rmw_zenoh":
            type_hash = key.rsplit("/", 1)[-1]
            if type_hash not in (HUMBLE_TYPE_HASH, JOINT_STATE_RIHS01):
                log.warning("%s: type hash %s is not the standard %s's (%s): the publisher's JointState "
                            "definition differs; samples that do not decode are counted as malformed",
                            key, type_hash, JOINT_STATE, JOINT_STATE_RIHS01)

    def describe_key(self, key: str) -> str:
        """``key`` and, for rmw_zenoh, which distribution its type hash says published it."""
        if self.wire != "rmw_zenoh":
            return f"{key} (zenoh-bridge-ros2dds)"
        type_hash = key.rsplit("/", 1)[-1]
        return f"{key} (rmw_zenoh publisher, {distro_of(type_hash)}: type hash {type_hash})"

    def _malformed(self, where: str, why: str) -> bool:
        self.malformed += 1
        if not self.first_error:
            self.first_error = f"{where} {why}"
        self._log("malformed", f"rejected {where}: {why}", logging.ERROR)
        return False

    def _log(self, kind: str, text: str, level: int) -> None:
        self._logged[kind] += 1
        if self._logged[kind] <= _LOGGED_PER_KIND:
            log.log(level, "%s", text)
            if self._logged[kind] == _LOGGED_PER_KIND:
                log.log(level, "further %s samples are counted, not logged", kind)

    def _index(self, names: tuple[str, ...]) -> np.ndarray:
        cached = self._columns.get(names)
        if cached is None:
            try:
                cached = self._match(names)
            except _Unmatched as exc:
                cached = exc
                self.unmatched_reasons[names] = str(exc)
            self._columns[names] = cached
        if isinstance(cached, _Unmatched):
            raise cached
        return cached

    def _match(self, names: tuple[str, ...]) -> np.ndarray:
        """Columns of the wanted joints; JointNamesError (malformed) for a name listed twice,
        _Unmatched for names that are not the joints wanted."""
        if len(set(names)) != len(names):
            joint_columns(names)  # raises its "names joint X twice" error
        if self.joints is not None:
            expected = self.joints
            prefix = ""
        else:
            prefixes = sorted({n[:-len(JOINT_NAMES[0])] for n in names if n.endswith(JOINT_NAMES[0])})
            fits = [p for p in prefixes if all(p + j in names for j in JOINT_NAMES)]
            if len(fits) > 1:
                raise _Unmatched(f"it has {len(fits)} UR arms (tf prefixes {', '.join(repr(p) for p in fits)}): "
                                 "name the six joints of one with --joints")
            prefix = fits[0] if fits else ""
            expected = tuple(prefix + j for j in JOINT_NAMES)
        try:
            index = joint_columns(names, expected)
        except JointNamesError as exc:
            raise _Unmatched(str(exc)) from None
        if prefix:
            self.prefixes.add(prefix)
        self.ignored.update(n for n in names if n not in expected)
        return index

    # -------------------------------------------------------------- result
    def result(self, stopped_by: str = "") -> tuple[RawDemo, list[str]]:
        """The recording as a RawDemo for check_demo (fmt :data:`FMT`, units rad), and notes
        (warnings) for the user. DemoError when no sample was usable, saying what was seen."""
        if not self._rows:
            raise DemoError(self._nothing_usable())
        notes: list[str] = []
        header = np.array(self._header_ns, dtype=np.int64)
        arrival = np.array(self._arrival_ns, dtype=np.int64)
        base = self.stamps
        if base == "header" and np.any(header == 0):
            zero = int(np.count_nonzero(header == 0))
            if all(s is not None for s in self._source_ns):
                base = "source"
                instead = "the rmw_zenoh attachments' source timestamps (when the publisher sent each message)"
            else:
                base = "arrival"
                instead = "the arrival times here (which add the transport's delay and jitter)"
            notes.append(f"{zero} of {header.size} sample(s) have a zero header stamp (the publisher does not stamp "
                         f"its messages): time is taken from {instead}")
        ns = {"header": header, "arrival": arrival}.get(base)
        if ns is None:
            ns = np.array(self._source_ns, dtype=np.int64)
        keep = np.zeros(ns.size, dtype=bool)
        out_of_order = repeated = 0
        last = None
        for i, v in enumerate(ns.tolist()):
            if last is not None and v < last:
                out_of_order += 1
            elif last is not None and v == last:
                repeated += 1
            else:
                keep[i] = True
                last = v
        repeated_total = repeated + self.repeated_sequence
        if out_of_order:
            notes.append(f"{out_of_order} sample(s) arrived out of order ({base} stamps going back) and were dropped")
        if repeated_total:
            notes.append(f"{repeated_total} repeated sample(s) (the same {base} stamp, or a publisher's sequence "
                         "number again) were dropped")
        if self.malformed:
            notes.append(f"{self.malformed} malformed sample(s) were rejected (first: {self.first_error})")
        if self.unmatched:
            notes.append(f"{self.unmatched} JointState sample(s) without the joints recorded were skipped: "
                         + self._names_seen(self.unmatched_names))
        if self.other_type:
            notes.append(f"{self.other_type} sample(s) of another type on the topic were skipped: "
                         + ", ".join(f"{k} ({v})" for k, v in sorted(self.other_types.items())))
        if self.sequence_gaps:
            notes.append(f"the rmw_zenoh sequence numbers have {self.sequence_gaps} gap(s): {self.samples_lost} "
                         "sample(s) published were not received")
        if self.attachments_missing:
            notes.append(f"{self.attachments_missing} sample(s) on rmw_zenoh keys had no attachment (no sequence "
                         "numbers for them): is the publisher rmw_zenoh? (zenoh-bridge-ros2dds: --wire bridge)")
        if self.attachments_unreadable:
            notes.append(f"{self.attachments_unreadable} attachment(s) could not be read and were ignored")
        if len(self.keys) > 1:
            notes.append(f"samples came on {len(self.keys)} keys: " + ", ".join(sorted(self.keys)))
        if len(self._last_sequence) > 1:
            notes.append(f"{len(self._last_sequence)} publishers (GIDs) published these joints")
        first_key = next(iter(self.keys))
        meta: dict = {
            "protocol": "ros2",
            "wire": self.wire,
            "topic": self.topic,
            "subscribed": self.subscription,
            "key": first_key,
            "keys_seen": dict(self.keys),
            "stamps": base,
            "stamps_requested": self.stamps,
            "samples_received": self.received,
            "samples": int(np.count_nonzero(keep)),
            "malformed": self.malformed,
            "unmatched": self.unmatched,
            "other_type": self.other_type,
            "out_of_order": out_of_order,
            "repeated": repeated_total,
        }
        if self.wire == "rmw_zenoh":
            hashes = sorted({k.rsplit("/", 1)[-1] for k in self.keys})
            meta.update({
                "domain": self.domain,
                "type_hash": hashes[0] if len(hashes) == 1 else hashes,
                "distro": distro_of(hashes[0]) if len(hashes) == 1 else [distro_of(h) for h in hashes],
                "sequence_gaps": self.sequence_gaps,
                "samples_lost": self.samples_lost,
                "publishers": len(self._last_sequence),
                "attachments_missing": self.attachments_missing,
                "attachments_unreadable": self.attachments_unreadable,
            })
            if self.attachments_keyed:
                meta["attachments_keyed"] = self.attachments_keyed
        if self.joints is not None:
            meta["joints"] = list(self.joints)
        if self.prefixes:
            meta["tf_prefix"] = sorted(self.prefixes)[0] if len(self.prefixes) == 1 else sorted(self.prefixes)
        if self.ignored:
            meta["ignored_joints"] = sorted(self.ignored)
        if stopped_by:
            meta["stopped_by"] = stopped_by
        where = f"domain {self.domain}, " if self.wire == "rmw_zenoh" else ""
        raw = RawDemo(t=ns[keep] / 1e9, q=np.stack(self._rows)[keep], units="rad", fmt=FMT,
                      source=f"ros2 {self.topic} ({where}{self.wire})", meta=meta)
        return raw, notes

    def _expected_text(self) -> str:
        if self.joints is not None:
            return f"the joints {', '.join(self.joints)} (--joints; in any order, other joints are ignored)"
        return (f"the UR5's {', '.join(JOINT_NAMES)} (in any order, with or without a tf prefix such as "
                f"'ur_'; other joints are ignored; --joints names them otherwise)")

    @staticmethod
    def _names_seen(counts: dict[tuple[str, ...], int]) -> str:
        shown = sorted(counts.items(), key=lambda kv: -kv[1])[:5]
        text = "; ".join(f"[{', '.join(names) or 'no names'}] ({n} sample(s))" for names, n in shown)
        return "joint names seen " + text + (f"; and {len(counts) - 5} other name list(s)" if len(counts) > 5 else "")

    def _nothing_usable(self) -> str:
        what = f"ROS 2 topic {self.topic} ({self.wire}" + (f", domain {self.domain}" if self.wire == "rmw_zenoh" else "")
        what += f", key {self.subscription})"
        if not self.received:
            hint = (f"is a publisher running with RMW_IMPLEMENTATION=rmw_zenoh_cpp and ROS_DOMAIN_ID={self.domain}, "
                    "its router reachable from this session? (for zenoh-bridge-ros2dds: --wire bridge)"
                    if self.wire == "rmw_zenoh" else
                    "is zenoh-bridge-ros2dds running and reachable, with this topic allowed? (for ROS 2 on "
                    "rmw_zenoh: --wire rmw_zenoh)")
            return f"{what}: no sample received; {hint}"
        parts = []
        if self.other_type:
            parts.append(f"{self.other_type} sample(s) of another type: "
                         + ", ".join(f"{k} ({v})" for k, v in sorted(self.other_types.items()))
                         + f", expected {JOINT_STATE_DDS} ({JOINT_STATE})")
        if self.unmatched:
            reasons = sorted({r for r in self.unmatched_reasons.values() if "UR arms" in r})
            parts.append(f"{self.unmatched} JointState sample(s) without the joints recorded; "
                         + self._names_seen(self.unmatched_names) + "; expected " + self._expected_text()
                         + (f" ({'; '.join(reasons)})" if reasons else ""))
        if self.malformed:
            parts.append(f"{self.malformed} malformed sample(s) (first: {self.first_error})")
        if self.repeated_sequence:
            parts.append(f"{self.repeated_sequence} repeated sample(s)")
        return f"{what}: none of the {self.received} sample(s) received is usable: " + "; ".join(parts)


# ------------------------------------------------------------------- recording
def record_ros2(session, topic: str = DEFAULT_TOPIC, wire: str = "rmw_zenoh", domain: int = 0,
                joints: Sequence[str] | None = None, stamps: str = "header", idle_stop: float | None = None,
                max_seconds: float = 600.0, stop: threading.Event | None = None,
                announce: Callable[[str], None] = lambda text: print(text, flush=True)) -> tuple[RawDemo, list[str]]:
    """Record one demonstration from a ROS 2 JointState topic over the Zenoh ``session``.

    Runs until ``stop`` is set (Ctrl-C), ``max_seconds`` have passed, or, with
    ``idle_stop``, no sample arrived for that many seconds after the first one (the
    publisher stopped). Parameters as :class:`Ros2JointStream`. Returns the RawDemo (to
    check and upload) and notes (warnings). Raises DemoError if no sample was usable.
    """
    if idle_stop is not None and not idle_stop > 0:
        raise ValueError(f"idle_stop is {idle_stop!r}, expected seconds > 0")
    if not max_seconds > 0:
        raise ValueError(f"max_seconds is {max_seconds!r}, expected seconds > 0")
    stream = Ros2JointStream(topic, wire, domain, joints, stamps)
    stop = stop if stop is not None else threading.Event()
    inbox: queue.Queue = queue.Queue()

    def on_sample(sample) -> None:  # on a Zenoh thread: only enqueue
        att = sample.attachment
        inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), None if att is None else att.to_bytes(),
                          time.time_ns()))

    sub = session.declare_subscriber(stream.subscription, on_sample)
    ends = "Ctrl-C" + (f", {idle_stop:g} s without a sample" if idle_stop else "") + f" or {max_seconds:g} s"
    announce(f"recording ROS 2 topic {stream.topic} over {wire} (key {stream.subscription}): {ends} ends the "
             "demonstration")
    started = time.monotonic()
    last_arrival: float | None = None
    stopped_by = "max_seconds"
    try:
        while True:
            now = time.monotonic()
            if stop.is_set():
                stopped_by = "interrupt"
                break
            if now - started >= max_seconds:
                break
            if idle_stop is not None and last_arrival is not None and now - last_arrival >= idle_stop:
                stopped_by = "idle"
                break
            try:
                item = inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            last_arrival = time.monotonic()
            seen = len(stream.keys)
            stream.feed(*item)
            if len(stream.keys) > seen:
                announce(f"receiving {stream.describe_key(item[0])}")
    finally:
        sub.undeclare()
    while True:  # what arrived before the stop
        try:
            stream.feed(*inbox.get_nowait())
        except queue.Empty:
            break
    why = {"interrupt": "Ctrl-C", "idle": f"no sample for {idle_stop} s", "max_seconds": f"after {max_seconds:g} s"}
    announce(f"stopped ({why[stopped_by]}): {stream.received} sample(s) received, {stream.n_usable} usable")
    return stream.result(stopped_by)
