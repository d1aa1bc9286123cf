"""The csv format: time and the six joint positions, one row per sample."""

from __future__ import annotations

from skillbus.robot.model import JOINT_NAMES
from skillbus.runs.export.options import ExportOptions
from skillbus.runs.export.skill import SkillTrajectory

__all__ = ["render_csv"]


def render_csv(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """time (s), then the six joint positions (rad) in JOINT_NAMES order, one row per sample."""
    rows = [",".join(("time", *JOINT_NAMES))]
    for t, row in zip(traj.t.tolist(), traj.q_text, strict=True):
        rows.append(",".join((repr(round(t, 9)), *row.tolist())))
    return "\n".join(rows) + "\n"
