"""The rollout service's protocol and transport: the wire format, Zenoh sessions and keys, the sans-I/O
dispatcher, router, status, readiness, and the adapters between roll-outs or demos and their messages.

Modules: ``demo_wire``, ``dispatch``, ``ready``, ``rollout_wire``, ``router``, ``status``, ``transport``, ``wire``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "BUS_MAX_MESSAGE_BYTES": "transport",
    "Credit": "wire",
    "DEFAULT_ENDPOINT": "transport",
    "DemoItem": "wire",
    "DemoQuery": "wire",
    "DemoReply": "wire",
    "DemoUpload": "wire",
    "DispatchConfig": "dispatch",
    "Dispatcher": "dispatch",
    "Fail": "dispatch",
    "Job": "wire",
    "JointState": "wire",
    "LEGACY_META_KEYS": "demo_wire",
    "LIMITS": "wire",
    "MessageError": "wire",
    "Quarantine": "dispatch",
    "ReadyFile": "ready",
    "Result": "wire",
    "SCHEMA_VERSION": "wire",
    "Send": "dispatch",
    "Status": "wire",
    "StreamStop": "wire",
    "TaskBlob": "wire",
    "TransportConfig": "transport",
    "Verify": "dispatch",
    "WorkerStats": "dispatch",
    "add_ready_file_arg": "ready",
    "add_transport_args": "transport",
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
