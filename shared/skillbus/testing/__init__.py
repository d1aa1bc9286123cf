"""What tests and benchmarks start services with: the process harness and the emulated WAN.

Modules: ``harness``, ``wanlab``, ``ur_emulator`` (a UR controller for ur_rtde). The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "EmulatorConfig": "ur_emulator",
    "EmulatorProcess": "ur_emulator",
    "Host": "wanlab",
    "OTHER_CLASS": "harness",
    "URControllerEmulator": "ur_emulator",
    "ServiceError": "harness",
    "Services": "harness",
    "Wan": "wanlab",
    "emulator_sim_config": "ur_emulator",
    "free_loopback_host": "ur_emulator",
    "free_port": "harness",
    "start_ur_emulator": "ur_emulator",
    "stop_processes": "harness",
    "unavailable": "wanlab",
    "wait_for_queryable": "harness",
    "wait_for_subscriber": "harness",
    "wait_ready_file": "harness",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
