"""Calibration from recordings of a real arm: a UR profile's parameters and their uncertainty (`skillbus calibrate`).

Modules: ``recording``, ``lag``, ``fit``, ``calibration``, ``synthetic``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "COMMAND_PREFIXES": "recording",
    "Calibration": "calibration",
    "CalibrationError": "recording",
    "DEFAULT_FIT": "fit",
    "Estimate": "calibration",
    "FORMATS": "recording",
    "LagEstimate": "lag",
    "PARAMETERS": "fit",
    "Recording": "recording",
    "TrackingFit": "fit",
    "calibrate": "calibration",
    "estimate_lag": "lag",
    "fit_tracking": "fit",
    "read_recording": "recording",
    "servo_ratio": "fit",
    "simulate_recording": "synthetic",
    "write_csv": "recording",
    "write_ros2_bag": "recording",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
