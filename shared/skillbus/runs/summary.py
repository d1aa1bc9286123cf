"""`skillbus summary RUN...`: what each finished run achieved, one line a run.

    skillbus summary runs/demo/conditioning runs/demo/ilc

Reads run.json only (no simulator, no bus). The columns: algorithm, execution profile,
roll-outs used, via-point error of the last and of the best noise-free policy (rad),
roll-outs until the best one was first at or below the task's tolerance, protective
stops among all roll-outs, and wall time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from skillbus.errors import UsageError

__all__ = ["read_summary", "format_summary"]


def read_summary(run: str | Path) -> dict:
    """The numbers of one finished run folder (run.json), with a clear error if it is not one."""
    run = Path(run)
    path = run / "run.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run} is not a run folder (no run.json)")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path} is not valid JSON: {exc}") from None
    if meta.get("status") != "finished":
        raise UsageError(f"{run} has not finished (status {meta.get('status')!r})")
    curve_rows = _curve(run)
    tolerance = meta.get("tolerance", 1e-3)
    reached = next((int(r["rollouts"]) for r in curve_rows if float(r["via_point_error"]) <= tolerance
                    and not r.get("stop")), None)
    return {
        "run": run.name,
        "algorithm": meta["algorithm"],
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


def _curve(run: Path) -> list[dict]:
    import csv

    with open(run / "curve.csv", newline="") as f:
        return list(csv.DictReader(f))


def format_summary(rows: Sequence[dict]) -> str:
    """A plain-text table of :func:`read_summary` rows."""
    head = (f"{'algorithm':14s} {'profile':8s} {'roll-outs':>9s} {'final err':>10s} {'best err':>10s} "
            f"{'to tol.':>8s} {'stops':>6s} {'wall':>7s}")
    lines = [head]
    for r in rows:
        to_tol = "never" if r["rollouts_to_tolerance"] is None else str(r["rollouts_to_tolerance"])
        stop = f"  final policy stops: {r['final_stop']}" if r["final_stop"] else ""
        lines.append(f"{r['algorithm']:14s} {r['profile']:8s} {r['rollouts']:9d} {r['final_error']:10.2e} "
                     f"{r['best_error']:10.2e} {to_tol:>8s} {r['protective_stops']:6d} {r['wall_time_s']:6.1f}s{stop}")
    tol = {r["tolerance"] for r in rows}
    lines.append(f"(errors in rad, the worst joint at any via-point, measured on the executed motion; "
                 f"'to tol.': roll-outs until the noise-free policy was within {', '.join(f'{t:g}' for t in tol)} rad)")
    return "\n".join(lines)
