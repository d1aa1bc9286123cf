"""Comparing a demonstration to its skill's others: :func:`compare_to_skill` warns when a
demo does not start or end where the other demos of the skill do."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from skillbus.demos.formats import Demonstration
from skillbus.robot.model import JOINT_NAMES

__all__ = ["compare_to_skill"]


def compare_to_skill(demo: Demonstration, others: Sequence[Demonstration], tol: float = 0.1) -> list[str]:
    """Warnings when a demo does not start or end where the skill's other demos do.

    Parameters
    ----------
    demo : Demonstration
    others : sequence of Demonstration
        The skill's other demonstrations; with none, there is nothing to compare.
    tol : float
        Radians: the largest joint difference to the median start (goal) of ``others``
        that is accepted.

    Returns
    -------
    list of str, empty when the start and the goal are both within ``tol``.
    """
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol is {tol!r}, expected a positive number (rad)")
    if not others:
        return []
    name = demo.source or "(unnamed)"
    warnings = []
    for label, row in (("start", 0), ("goal", -1)):
        median = np.median(np.stack([o.q[row] for o in others]), axis=0)
        diff = np.abs(demo.q[row] - median)
        j = int(np.argmax(diff))
        if diff[j] > tol:
            warnings.append(
                f"demo '{name}' {'starts' if row == 0 else 'ends'} {diff[j]:.3f} rad from the median {label} of "
                f"the other {len(others)} demo{'s' if len(others) > 1 else ''} ({JOINT_NAMES[j]}: "
                f"{demo.q[row, j]:.3f} rad against {median[j]:.3f} rad), expected within {tol:g} rad"
            )
    return warnings
