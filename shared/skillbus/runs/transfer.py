"""How a run's skill transfers: its weights rolled out on held-out arms (`skillbus transfer`).

The held-out arms come from an ``[uncertainty]`` table (skillbus.task.uncertainty): the
run's own task's, or another task file's (a run learned on the nominal arm has none), drawn
with another seed than the one learned on, plus the table's corners. For each policy (the
final weights, and the imitation's for comparison) the report gives the via-point error
per arm (median, p90, worst), the protective stops, and the smoothness relative to the
imitation's on the same arms. run.json records it under ``transfer``.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.errors import UsageError
from skillbus.learn.rollout import rollout
from skillbus.runs.folder import RunFolder
from skillbus.task.spec import Task, load_task

__all__ = ["TransferReport", "transfer", "format_transfer", "HELD_OUT_SEED_OFFSET"]

#: The held-out draw's seed is the table's plus this (never the arms learned on).
HELD_OUT_SEED_OFFSET = 1_000_003


@dataclass(frozen=True)
class TransferReport:
    """A policy's numbers over the held-out arms (errors in rad)."""

    policy: str
    arms: int
    median: float
    p90: float
    worst: float
    stops: int
    misses: int
    smoothness_ratio: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _report(policy: str, task: Task, errors: list[float], stops: list[bool], smooth: list[float],
            reference: list[float]) -> TransferReport:
    e = np.asarray(errors)
    tol = task.learner.tolerance
    return TransferReport(policy, len(errors), float(np.median(e)), float(np.quantile(e, 0.9)), float(e.max()),
                          int(sum(stops)), int(np.sum(e > tol)) if tol > 0 else 0,
                          float(np.median(np.asarray(smooth) / np.asarray(reference))))


def transfer(run: str | Path, arms: int = 50, seed: int | None = None, corners: bool = True,
             uncertainty_from: str | Path | None = None, record: bool = True) -> dict[str, Any]:
    """The transfer report of finished run ``run`` (the module docstring); with ``record``,
    also written into its run.json."""
    folder = RunFolder.open(run)
    meta = folder.read_meta(finished=True)
    result = folder.read_result()
    task = load_task(folder.task_path, profile=meta.get("profile_override"))
    source = task
    if uncertainty_from is not None:
        source = load_task(uncertainty_from, profile=task.sim.profile if task.sim.is_ur else None)
    u = source.uncertainty
    if u is None:
        where = f"{uncertainty_from}" if uncertainty_from is not None else f"the run's task ({folder.task_path})"
        raise UsageError(f"{where} has no [uncertainty] table to draw held-out arms from; pass --arms-from TASK "
                         "with one (docs/tasks.md, [uncertainty])")
    if source.sim.profile != task.sim.profile or source.n_steps != task.n_steps:
        raise UsageError(f"{uncertainty_from}: profile {source.sim.profile} with {source.n_steps} steps, expected "
                         f"the run's profile {task.sim.profile} with {task.n_steps}")
    draw_seed = u.seed + HELD_OUT_SEED_OFFSET if seed is None else seed
    held = list(u.draw(task.sim, arms=arms, seed=draw_seed)) + (list(u.corners_of(task.sim)) if corners else [])
    policies = {"final": result["weights"], "imitation": result["initial_weights"]}
    if "best_weights" in result:
        policies["best"] = result["best_weights"]
    # Arm by arm, every policy on it: each arm's simulator is loaded once (a cache holds 16).
    rolled: dict[str, list] = {name: [] for name in policies}
    for a in held:
        arm_task = task.on_arm(a)
        for name, w in policies.items():
            rolled[name].append(rollout(arm_task, w))
    reference = [r.cost.parts["smoothness"] for r in rolled["imitation"]]
    reports = [_report(name, task, [r.cost.max_via_point_error for r in rs], [r.stop is not None for r in rs],
                       [r.cost.parts["smoothness"] for r in rs], reference).to_dict() for name, rs in rolled.items()]
    out = {
        "date": _dt.datetime.now(_dt.UTC).isoformat(),
        "uncertainty": u.to_dict(),
        "uncertainty_from": str(uncertainty_from) if uncertainty_from is not None else "the run's task",
        "seed": draw_seed,
        "drawn": arms,
        "corners": len(held) - arms,
        "tolerance": task.learner.tolerance,
        "policies": reports,
    }
    if record:
        folder.update_meta({"transfer": out})
    return out


def format_transfer(run: str | Path, report: dict[str, Any]) -> str:
    """A plain-text table of a :func:`transfer` report."""
    lines = [f"{Path(run).name}: {report['drawn']} held-out arms (seed {report['seed']}) + {report['corners']} "
             f"corners, from {report['uncertainty_from']}",
             f"{'policy':10s} {'median':>10s} {'p90':>10s} {'worst':>10s} {'misses':>7s} {'stops':>6s} "
             f"{'smoothness':>11s}"]
    for p in report["policies"]:
        lines.append(f"{p['policy']:10s} {p['median']:10.2e} {p['p90']:10.2e} {p['worst']:10.2e} "
                     f"{p['misses']:7d} {p['stops']:6d} {p['smoothness_ratio']:10.2f}x")
    lines.append(f"(errors in rad; misses: over the tolerance {report['tolerance']:g} rad; smoothness: median "
                 "ratio to the imitation's on the same arm)")
    return "\n".join(lines)
