"""The codec of the wire messages: one encode and one decode, msgpack, and the registry of types.

Every message is a msgpack map with ``v`` (the schema version,
:data:`skillbus.bus.schema.SCHEMA_VERSION`) and ``type`` (the message class's ``TYPE``)
beside its fields. :func:`decode` checks everything a sender can get wrong (bytes that are
not msgpack, a wrong version or type, an unknown field, sizes over the limits) and hands
the fields to the class's ``from_wire``, which checks them (:mod:`skillbus.bus.schema`);
every refusal is a :class:`~skillbus.bus.schema.MessageError` saying what was wrong and
what was expected. No pickle anywhere. The messages are those of the roll-out protocol
(:mod:`skillbus.bus.rollout_messages`) and of the demo protocol
(:mod:`skillbus.bus.demo_messages`); docs/protocol.md documents every field.
"""

from __future__ import annotations

from dataclasses import fields
from typing import ClassVar, Protocol

import msgpack

from skillbus.bus.demo_messages import DemoQuery, DemoReply, DemoUpload, JointState, StreamStop
from skillbus.bus.rollout_messages import Credit, Job, Result, Status, TaskBlob
from skillbus.bus.schema import LIMITS, SCHEMA_VERSION, MessageError

__all__ = ["encode", "decode"]

#: wire name (``type``) -> message class, of every message either protocol has
_TYPES = {
    cls.TYPE: cls
    for cls in (Credit, Job, Result, TaskBlob, Status, DemoUpload, DemoQuery, DemoReply, JointState, StreamStop)
}


def encode(msg) -> bytes:
    """msgpack bytes of a message, with its schema version and type."""
    body = msg.to_wire()
    body["v"] = SCHEMA_VERSION
    body["type"] = msg.TYPE
    return msgpack.packb(body, use_bin_type=True)


class _Message(Protocol):
    """What every message class has: its wire name (the ``type`` field)."""

    TYPE: ClassVar[str]


def decode(data: bytes, expected: type[_Message] | tuple[type[_Message], ...] | None = None):
    """Decode and validate a message; ``expected`` restricts the accepted types.

    Raises
    ------
    MessageError
        with a message that says what was wrong.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload is a {type(data).__name__}, expected bytes")
    if len(data) > LIMITS.max_message_bytes:
        raise MessageError(f"message of {len(data)} bytes exceeds the limit of {LIMITS.max_message_bytes}")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            use_list=True,
        )
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"message is a msgpack {type(obj).__name__}, expected a map")
    version = obj.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise MessageError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    kind = obj.get("type")
    cls = _TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"message type {kind!r}, expected one of {', '.join(_TYPES)}")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            raise MessageError(f"message type {kind!r}, expected {', '.join(c.TYPE for c in allowed)}")
    allowed_keys = {f.name for f in fields(cls)} | {"v", "type"}
    unknown = sorted(repr(k) for k in obj if k not in allowed_keys)
    if unknown:
        raise MessageError(f"unknown field {unknown[0]} in a {kind} message")
    return cls.from_wire(obj)
