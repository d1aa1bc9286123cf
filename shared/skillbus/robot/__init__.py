"""The arm: the UR5 model (URDF, joints, limits), the execution profiles of real URs, and the PyBullet simulator.

Modules: ``model``, ``profiles``, ``sim``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "Execution": "sim",
    "JointLoop": "sim",
    "FLANGE_LINK": "model",
    "JOINT_NAMES": "model",
    "ModelError": "model",
    "N_JOINTS": "model",
    "PROFILES": "profiles",
    "ProtectiveStop": "profiles",
    "STOP_REASONS": "profiles",
    "SimConfig": "profiles",
    "UR5Sim": "sim",
    "joint_limits": "model",
    "package_share": "model",
    "payload_urdf": "model",
    "profile_defaults": "profiles",
    "resolved_urdf": "model",
    "urdf_path": "model",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
