"""The urscript format: a URScript program that moves to the first pose and streams the
skill with one servoj per sample."""

from __future__ import annotations

import re

from skillbus.runs.export.options import STOP_DECELERATION, ExportOptions
from skillbus.runs.export.skill import SkillTrajectory
from skillbus.runs.export.text import header_lines, safe, vector

__all__ = ["render_urscript"]


def _function_name(task: str) -> str:
    name = re.sub(r"\W", "_", task, flags=re.ASCII)
    return f"skillbus_{name}"[:60]


def render_urscript(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """A URScript program: movej to the first pose, one servoj per sample, stopj."""
    dt = f"{traj.dt:.3f}"
    name = _function_name(traj.task)
    lines = [f"# {line}" for line in header_lines(traj, opts)]
    lines += [
        (f"# movej to the first pose at {opts.speed_fraction:g} of the joint limits (v {opts.movej_speed:.4f} rad/s, "
         f"a {opts.movej_acceleration:.4g} rad/s^2), then servoj every {dt} s (lookahead_time {opts.lookahead:g} s, "
         f"gain {opts.gain:g}), then stopj."),
        "# One servoj per line rather than a list literal and a loop: every line is a motion",
        "# command, so the controller never runs a thread long without one (its 'program used",
        "# too much time without instructing the robot' runtime error), and no list of joint",
        "# vectors is needed: that is a list of lists, which not every controller's URScript",
        "# accepts, and a URScript list's size is fixed. The cost is program size: keep long",
        "# skills at 125 Hz or use the ur-rtde export, which streams from a PC.",
        "# Run it: send this file to the controller's port 30002 (e-Series: in Remote Control), or",
        "# load it in a Script node (File) and call " + name + "() after it (docs/robot.md).",
        f"def {name}():",
        "  # servoj's t must be a whole number of controller steps (CB3 0.008 s, e-Series 0.002 s)",
        f"  skillbus_steps = {dt} / get_steptime()",
        "  if skillbus_steps < 0.999 or norm(skillbus_steps - floor(skillbus_steps + 0.5)) > 0.001:",
        (f"    popup(\"skillbus: this program streams servoj every {dt} s, not a whole number of this controller's "
         "steps; export it again with --rate 125 (CB3) or 500 (e-Series)\", \"skillbus\", error=True)"),
        "    halt",
        "  end",
        f"  textmsg(\"skillbus: moving to the first pose of {safe(traj.task)}\")",
        f"  movej({vector(traj.q_text[0])}, a={round(opts.movej_acceleration, 6)!r}, v={opts.movej_speed:.8f})",
        f"  textmsg(\"skillbus: streaming {traj.n_samples} samples at {traj.rate:g} Hz\")",
    ]
    tail = f", 0, 0, {dt}, {opts.lookahead:g}, {opts.gain:g})"
    lines += [f"  servoj({vector(row)}{tail}" for row in traj.q_text]
    lines += [
        f"  stopj({float(STOP_DECELERATION)!r})",
        "  textmsg(\"skillbus: done\")",
        "end",
        "",
    ]
    return "\n".join(lines)
