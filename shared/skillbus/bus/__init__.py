"""The rollout service's protocol and transport: the wire format (its schema, the roll-out and the demo
protocols' messages, their codec), Zenoh sessions and keys, the sans-I/O dispatcher, router, status,
readiness, and the adapters between roll-outs or demos and their messages.

Modules: ``demo_messages``, ``demo_wire``, ``dispatch``, ``ready``, ``recorder_client``, ``rollout_messages``,
``rollout_wire``, ``router``, ``schema``, ``status``, ``transport``, ``wire``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "BUS_MAX_MESSAGE_BYTES": "transport",
    "ArmResult": "rollout_messages",
    "Credit": "rollout_messages",
    "DEFAULT_ENDPOINT": "transport",
    "DemoItem": "demo_messages",
    "DemoQuery": "demo_messages",
    "DemoReply": "demo_messages",
    "DemoUpload": "demo_messages",
    "DispatchConfig": "dispatch",
    "Dispatcher": "dispatch",
    "Fail": "dispatch",
    "Job": "rollout_messages",
    "JointState": "demo_messages",
    "LEGACY_META_KEYS": "demo_wire",
    "LIMITS": "schema",
    "MessageError": "schema",
    "Quarantine": "dispatch",
    "ReadyFile": "ready",
    "Result": "rollout_messages",
    "SCHEMA_VERSION": "schema",
    "Send": "dispatch",
    "Status": "rollout_messages",
    "StreamStop": "demo_messages",
    "TaskBlob": "rollout_messages",
    "TransportConfig": "transport",
    "Verify": "dispatch",
    "WorkerStats": "dispatch",
    "add_ready_file_arg": "ready",
    "add_transport_args": "transport",
    "arms_from_message": "rollout_wire",
    "collect_status": "status",
    "decode": "wire",
    "demo_from_raw": "demo_wire",
    "encode": "wire",
    "format_status": "status",
    "from_message": "rollout_wire",
    "item_from_raw": "demo_wire",
    "item_from_stored": "demo_wire",
    "keys": "transport",
    "open_session": "transport",
    "put": "transport",
    "raw_from_demo": "demo_wire",
    "raw_from_item": "demo_wire",
    "read_ready_file": "ready",
    "run_router": "router",
    "subscribe_liveliness_to_queue": "transport",
    "subscribe_to_queue": "transport",
    "to_arms_message": "rollout_wire",
    "to_message": "rollout_wire",
    "transport_from_args": "transport",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
