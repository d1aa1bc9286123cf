"""`skillbus summary RUN...`: what each finished run achieved, one line a run.

    skillbus summary runs/demo/conditioning runs/demo/ilc

Reads run.json only (no simulator, no bus). The columns: algorithm, execution profile,
roll-outs used, via-point error of the last and of the best noise-free policy (rad),
roll-outs until the best one was first at or below the task's tolerance, protective
stops among all roll-outs, and wall time.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from skillbus.runs.folder import RunFolder

__all__ = ["read_summary", "format_summary"]


def read_summary(run: str | Path) -> dict:
    """The numbers of one finished run folder (run.json), with a clear error if it is not
    one (:class:`skillbus.runs.folder.RunFolderError`)."""
    run = Path(run)
    folder = RunFolder(run)
    meta = folder.read_meta(finished=True)
    curve = folder.read_curve()
    tolerance = meta.get("tolerance", 1e-3)
    rows = zip(curve["rollouts"], curve["via_point_error"], curve["stop"], strict=True)
    reached = next((int(rollouts) for rollouts, error, stop in rows if error <= tolerance and not stop), None)
    transfer = meta.get("transfer")
    held_out = None
    if transfer is not None:
        held_out = next((p["worst"] for p in transfer["policies"] if p["policy"] == "final"), None)
    ensemble = meta.get("ensemble")
    return {
        "run": run.name,
        "algorithm": meta["algorithm"] + (f"+{ensemble['size']}arms" if ensemble else ""),
        "held_out_worst": held_out,
        "held_out_arms": None if transfer is None else transfer["drawn"] + transfer["corners"],
        "profile": meta.get("profile", "ideal"),
        "rollouts": int(meta["rollouts"]),
        "final_error": float(meta["final"]["via_point_error"]),
        "best_error": float(meta.get("best", {}).get("via_point_error", meta["final"]["via_point_error"])),
        "rollouts_to_tolerance": reached,
        "tolerance": tolerance,
        "protective_stops": int(meta.get("protective_stops", 0)),
        "final_stop": (meta["final"].get("protective_stop") or {}).get("reason", ""),
        "wall_time_s": float(meta["wall_time_s"]),
    }


def format_summary(rows: Sequence[dict]) -> str:
    """A plain-text table of :func:`read_summary` rows."""
    held = any(r.get("held_out_worst") is not None for r in rows)
    head = (f"{'algorithm':14s} {'profile':8s} {'roll-outs':>9s} {'final err':>10s} {'best err':>10s} "
            f"{'to tol.':>8s} {'stops':>6s} {'wall':>7s}" + (f" {'held-out worst':>14s}" if held else ""))
    lines = [head]
    for r in rows:
        to_tol = "never" if r["rollouts_to_tolerance"] is None else str(r["rollouts_to_tolerance"])
        stop = f"  final policy stops: {r['final_stop']}" if r["final_stop"] else ""
        worst = r.get("held_out_worst")
        column = "" if not held else f" {'-':>14s}" if worst is None else f" {worst:14.2e}"
        lines.append(f"{r['algorithm']:14s} {r['profile']:8s} {r['rollouts']:9d} {r['final_error']:10.2e} "
                     f"{r['best_error']:10.2e} {to_tol:>8s} {r['protective_stops']:6d} {r['wall_time_s']:6.1f}s"
                     f"{column}{stop}")
    tol = {r["tolerance"] for r in rows}
    lines.append(f"(errors in rad, the worst joint at any via-point, measured on the executed motion; "
                 f"'to tol.': roll-outs until the noise-free policy was within {', '.join(f'{t:g}' for t in tol)} rad)")
    if held:
        counts = sorted({r["held_out_arms"] for r in rows if r.get("held_out_arms")})
        lines.append(f"(held-out worst: the final policy's worst error over {', '.join(map(str, counts))} arms the run "
                     "did not learn on, `skillbus transfer`; +Narms: learned on an ensemble of N arms)")
    return "\n".join(lines)
