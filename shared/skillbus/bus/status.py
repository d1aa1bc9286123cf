"""`skillbus status`: the live runs and workers seen from any machine on the bus.

    skillbus status --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import time

from skillbus.bus.rollout_messages import Status
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import TransportConfig, keys, open_session
from skillbus.bus.wire import decode

__all__ = ["collect_status", "format_status"]


def collect_status(cfg: TransportConfig, timeout: float | None = None,
                   session=None) -> tuple[list[Status], list[str], list[str]]:
    """(run statuses, live worker ids, problems) as the bus answers now.

    The worker tokens are asked first, with ``timeout`` (10 s when None): the router
    answers that query itself, so the time its answer takes is the round trip to the
    router. The runs are then asked with ``timeout``, or, when None, with 4 round trips
    (at least 2 s): a far router gets the time it needs. A query that nothing answered
    within its time (zenoh then ends the query with an error reply) is reported as a
    problem, never as "0 runs". ``session``: an open
    session to use (and leave open) instead of opening one from ``cfg``.
    """
    statuses, workers, problems = [], [], []
    own = session is None
    session = open_session(cfg) if own else session
    try:
        probe = 10.0 if timeout is None else timeout
        started = time.monotonic()
        timed_out = False
        for reply in session.liveliness().get(keys.workers, timeout=probe):
            if reply.ok is not None:
                workers.append(keys.last(str(reply.ok.key_expr)))
            else:  # zenoh's answer when the query's time ran out before the router's final reply
                timed_out = True
        rtt = time.monotonic() - started
        where = ", ".join(cfg.connect) or "the configured endpoint"
        if timed_out:
            problems.append(f"no answer from the router within {probe:g} s: the worker list may be incomplete "
                            f"(is a router at {where}? a longer --timeout helps over a slow link)")
        wait = timeout if timeout is not None else max(2.0, 4.0 * rtt)
        for reply in session.get(keys.statuses, timeout=wait):
            if reply.ok is None:
                problems.append(f"no answer to the run query within {wait:g} s: runs may be missing "
                                f"(a longer --timeout helps over a slow link)")
                continue
            try:
                statuses.append(decode(reply.ok.payload.to_bytes(), Status))
            except MessageError as exc:
                problems.append(f"{reply.ok.key_expr}: {exc}")
    finally:
        if own:
            session.close()
    return sorted(statuses, key=lambda s: s.run_id), sorted(workers), problems


def format_status(statuses: list[Status], workers: list[str], problems: list[str]) -> str:
    lines = [f"{len(statuses)} run(s)"]
    for s in statuses:
        lines.append(
            f"  {s.run_id}: {s.state}, {s.task} {s.algorithm} seed {s.seed}, update {s.update}/{s.max_updates}, "
            f"cost {s.cost:.4g}, via-point error {s.via_point_error:.2e} rad, {s.workers_alive} worker(s), "
            f"{s.rollouts} roll-outs at {s.rollouts_per_second:.1f}/s, {s.redispatched} re-dispatched, "
            f"{s.duplicates} duplicate(s), {s.rejected} rejected, {s.verified} checked, {s.backups} backup(s)"
            + (f", quarantined: {', '.join(s.quarantined)}" if s.quarantined else "")
            + (f", {s.spoofed} spoofed answer(s)" if s.spoofed else "")
            + (f" - {s.message}" if s.message else "")
        )
        if s.numeric_class:
            lines.append(f"    numeric class {s.numeric_class}")
        if s.incompatible:  # not faults: workers whose roll-outs differ in the last bits (skillbus.fpenv)
            lines.append(f"    {len(s.incompatible)} worker(s) of another numeric class, given no jobs: "
                         + ", ".join(f"{w} ({c or 'none announced'})" for w, c in s.incompatible))
    lines.append(f"{len(workers)} worker(s) alive")
    lines += [f"  {w}" for w in workers]
    lines += [f"problem: {p}" for p in problems]
    return "\n".join(lines)
