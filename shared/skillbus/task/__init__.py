"""What a task asks: the task file and its digest, the learners' parameters, the cost (Eq. 17) and Cartesian
via-points solved to joints.

Modules: ``cartesian``, ``costs``, ``params``, ``spec``, ``uncertainty``. The names below
are their faces, loaded on first use: importing the package loads none of its modules, so a
command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "ALGORITHMS": "params",
    "CORRECTIONS": "uncertainty",
    "CartesianError": "cartesian",
    "CartesianSolution": "cartesian",
    "CartesianTarget": "spec",
    "CostResult": "costs",
    "CostWeights": "costs",
    "EXPLORATIONS": "params",
    "FRAMES": "spec",
    "ILC_PRIORS": "params",
    "Kinematics": "cartesian",
    "LearnerParams": "params",
    "OBJECTIVES": "uncertainty",
    "ORIENTATION_TOLERANCE": "cartesian",
    "PART_NAMES": "costs",
    "POSITION_TOLERANCE": "cartesian",
    "PrompSpec": "spec",
    "SCHEMA_VERSION": "spec",
    "SkillSpec": "spec",
    "Task": "spec",
    "TaskError": "spec",
    "ToolSpec": "spec",
    "Uncertainty": "uncertainty",
    "check_task_targets": "cartesian",
    "interpolate_state": "costs",
    "load_task": "spec",
    "parse_task": "spec",
    "parse_uncertainty": "uncertainty",
    "resolve_task": "cartesian",
    "resolved_source": "cartesian",
    "solve_all": "cartesian",
    "solve_via_point": "cartesian",
    "via_point_cost": "costs",
    "via_point_steps": "costs",
    "via_point_tool_targets": "cartesian",
    "via_tool_errors": "cartesian",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
