"""Demonstrations: their formats and units, files in and out, checks and fits against a task, the SQLite store,
ROS bags and live ROS 2.

Modules: ``check``, ``compare``, ``cut``, ``fit``, ``formats``, ``raw``, ``read``, ``ros2``, ``rosbag``, ``store``,
``write``. The names below are their faces, loaded on first use: importing the package loads
none of its modules, so a command pays only for what it runs."""

from __future__ import annotations

import importlib
from typing import Any

#: name -> the module of this package that defines it
_FACE = {
    "ACCEPT_FLAG": "fit",
    "ATTACHMENT_BYTES": "ros2",
    "Attachment": "ros2",
    "CheckedDemo": "check",
    "DEFAULT_DURATION_REL_TOL": "fit",
    "DEFAULT_GOAL_TOL": "fit",
    "DEFAULT_REST_DURATION": "cut",
    "DEFAULT_REST_SPEED": "cut",
    "DEFAULT_START_TOL": "fit",
    "DEFAULT_TOPIC": "rosbag",
    "DEMO_RATE": "formats",
    "DemoError": "raw",
    "DemoFitError": "fit",
    "DemoFitReport": "fit",
    "DemoLimits": "check",
    "DemoStore": "store",
    "Demonstration": "formats",
    "FMT": "ros2",
    "FORMATS": "read",
    "FitProblem": "fit",
    "GID_BYTES": "ros2",
    "HUMBLE_TYPE_HASH": "ros2",
    "JOINT_STATE": "rosbag",
    "JOINT_STATE_DDS": "ros2",
    "JOINT_STATE_RIHS01": "ros2",
    "JointNamesError": "rosbag",
    "JointStates": "rosbag",
    "MIN_DEMOS": "fit",
    "RAW_FORMATS": "formats",
    "RECOMMENDED_DEMOS": "fit",
    "RawDemo": "raw",
    "Ros2JointStream": "ros2",
    "SCHEMA_VERSION": "store",
    "SPEED_WINDOW": "cut",
    "SPLITS": "cut",
    "STAMPS": "ros2",
    "StoreError": "store",
    "StoredDemo": "store",
    "UNITS": "formats",
    "WIRES": "ros2",
    "WRITE_FORMATS": "write",
    "check_demo": "check",
    "check_demos_fit": "fit",
    "compare_to_skill": "compare",
    "clip_source": "raw",
    "cut_demos": "rosbag",
    "cut_recording": "cut",
    "cut_windows": "cut",
    "dds_type_name": "ros2",
    "format_range": "cut",
    "decode_joint_state_cdr": "rosbag",
    "distro_of": "ros2",
    "header_stamp_ns": "rosbag",
    "is_bag": "rosbag",
    "joint_columns": "rosbag",
    "joint_row": "rosbag",
    "joint_speeds": "cut",
    "line_runs": "raw",
    "lines_from_runs": "raw",
    "normalize_topic": "ros2",
    "plural": "raw",
    "parse_range": "cut",
    "read_bag_demos": "rosbag",
    "read_demo_file": "read",
    "read_joint_states": "rosbag",
    "record_ros2": "ros2",
    "require_demos_fit": "fit",
    "rest_pieces": "cut",
    "simulate_demos": "formats",
    "subscription_key": "ros2",
    "to_radians": "raw",
    "topic_key": "ros2",
    "write_demo_file": "write",
}

__all__ = sorted(_FACE)


def __getattr__(name: str) -> Any:
    if name in _FACE:
        return getattr(importlib.import_module(f"{__name__}.{_FACE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
