"""What the text formats share: the header that says what a file is, names made fit for
a comment or a string, and joint vectors as written."""

from __future__ import annotations

import re

import numpy as np

from skillbus.robot.model import JOINT_NAMES
from skillbus.runs.export.options import MAX_JOINT_ACCELERATION, MAX_JOINT_SPEED, ExportOptions
from skillbus.runs.export.skill import SkillTrajectory

__all__ = ["vector", "safe", "header_lines"]


def vector(row: np.ndarray) -> str:
    return "[" + ", ".join(row.tolist()) + "]"


def safe(text: str) -> str:
    """Text fit for a comment, a docstring or a URScript string: printable ASCII, no quotes.

    A task or run name is the user's (a TOML string may hold a newline or a quote): in a
    comment a newline would turn the rest of the name into program code.
    """
    return re.sub(r"[^ -~]|[\"'\\`$]", "_", text)


def header_lines(traj: SkillTrajectory, opts: ExportOptions) -> list[str]:
    from skillbus import __version__

    return [
        f"skillbus {__version__} export ({opts.format}) of {safe(traj.describe())}",
        f"task digest {traj.task_digest[:16]}; joints {', '.join(JOINT_NAMES)} (rad)",
        (f"checked before writing: every sample within the UR5's joint position limits, joint speed <= "
         f"{MAX_JOINT_SPEED:.4f} rad/s and acceleration <= {MAX_JOINT_ACCELERATION:g} rad/s^2 (finite differences "
         f"at {traj.rate:g} Hz, from rest and to rest)"),
    ]
