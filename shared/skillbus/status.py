"""`skillbus status`: the live runs and workers seen from any machine on the bus.

    skillbus status --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

from .messages import MessageError, Status, decode
from .transport import TransportConfig, keys, open_session

__all__ = ["collect_status", "format_status"]


def collect_status(cfg: TransportConfig, timeout: float = 2.0) -> tuple[list[Status], list[str], list[str]]:
    """(run statuses, live worker ids, problems) as the bus answers now."""
    statuses, workers, problems = [], [], []
    session = open_session(cfg)
    try:
        for reply in session.get(keys.statuses, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                statuses.append(decode(reply.ok.payload.to_bytes(), Status))
            except MessageError as exc:
                problems.append(f"{reply.ok.key_expr}: {exc}")
        for reply in session.liveliness().get(keys.workers, timeout=timeout):
            if reply.ok is not None:
                workers.append(keys.last(str(reply.ok.key_expr)))
    finally:
        session.close()
    return sorted(statuses, key=lambda s: s.run_id), sorted(workers), problems


def format_status(statuses: list[Status], workers: list[str], problems: list[str]) -> str:
    lines = [f"{len(statuses)} run(s)"]
    for s in statuses:
        lines.append(
            f"  {s.run_id}: {s.state}, {s.task} {s.algorithm} seed {s.seed}, update {s.update}/{s.max_updates}, "
            f"cost {s.cost:.4g}, via-point error {s.via_point_error:.2e} rad, {s.workers_alive} worker(s), "
            f"{s.rollouts} roll-outs at {s.rollouts_per_second:.1f}/s, {s.redispatched} re-dispatched, "
            f"{s.duplicates} duplicate(s), {s.rejected} rejected" + (f" - {s.message}" if s.message else "")
        )
    lines.append(f"{len(workers)} worker(s) alive")
    lines += [f"  {w}" for w in workers]
    lines += [f"problem: {p}" for p in problems]
    return "\n".join(lines)
