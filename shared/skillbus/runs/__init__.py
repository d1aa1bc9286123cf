"""What a run leaves and what is made of it: the run folder (run.json, curve.csv, result.npz),
summaries of finished runs, their Rerun recordings, and the learned skill exported for a robot.

Modules: ``export`` (a package: ``options``, ``skill``, ``limits``, the ``render_*`` of each
format, ``command``), ``folder``, ``summary``, ``transfer``, ``viz``. The names below are their faces,
loaded on first use: importing the package loads none of its modules, so a command pays
only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "APP_ID": "viz",
    "CURVE_COLUMNS": "folder",
    "ExportError": "export.options",
    "ExportOptions": "export.options",
    "ExportResult": "export.command",
    "FORMATS": "export.options",
    "JointTrajectoryPoints": "export.render_ros2",
    "LimitViolation": "export.limits",
    "RUN_FORMAT": "folder",
    "RunFolder": "folder",
    "RunFolderError": "folder",
    "RunLogger": "viz",
    "SkillTrajectory": "export.skill",
    "VizConfig": "viz",
    "WorkerLogger": "viz",
    "check_trajectory": "export.limits",
    "default_run_dir": "folder",
    "export_run": "export.command",
    "format_summary": "summary",
    "format_transfer": "transfer",
    "joint_trajectory_points": "export.render_ros2",
    "limit_violations": "export.limits",
    "load_trajectory": "export.skill",
    "open_in_viewer": "viz",
    "read_curve": "folder",
    "read_run": "folder",
    "read_summary": "summary",
    "transfer": "transfer",
    "TransferReport": "transfer",
    "render": "export.command",
    "ros2_message": "export.render_ros2",
    "run_command": "export.command",
    "write_ros2_bag": "export.render_ros2",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
