"""A roll-out and its wire form: the one place a RolloutResult becomes a Result message
and back (tests/bus/test_messages.py checks the round trip bit for bit)."""

from __future__ import annotations

from skillbus.bus.rollout_messages import Result
from skillbus.learn.rollout import RolloutResult
from skillbus.robot.sim import Execution
from skillbus.task.costs import CostResult

__all__ = ["to_message", "from_message"]


def to_message(r: RolloutResult, run_id: str, batch: int, index: int, attempt: int, worker_id: str,
               rollout_seconds: float = 0.0, held_seconds: float = 0.0) -> Result:
    """The worker's answer (skillbus.bus.rollout_messages.Result, ok) carrying roll-out ``r``.

    The execution travels only if ``r`` kept it. The one place a RolloutResult becomes a
    message; :func:`from_message` is its inverse (tests/bus/test_messages.py checks the
    round trip bit for bit).
    """
    execution = None
    if r.execution is not None:
        ex = r.execution
        if r.q_commanded is None:
            raise ValueError("a roll-out that kept its execution has no q_commanded; expected both or neither")
        execution = {"t": ex.t, "q_commanded": r.q_commanded, "q": ex.q, "qd": ex.qd, "qdd": ex.qdd,
                     "torque": ex.torque}
    return Result(
        run_id=run_id, batch=batch, index=index, attempt=attempt, worker_id=worker_id, ok=True,
        per_step=r.cost.per_step, parts=r.cost.parts, via_point_error=r.cost.via_point_error,
        tracking_error=r.tracking_error, rollout_seconds=rollout_seconds, execution=execution, stop=r.stop,
        held_seconds=held_seconds,
    )


def from_message(result: Result) -> RolloutResult:
    """The roll-out an ok Result reports (the inverse of :func:`to_message`)."""
    if not result.ok:
        raise ValueError(f"result {result.run_id}/{result.batch}/{result.index} is an error ({result.error}), "
                         "expected an ok result")
    cost = CostResult(per_step=result.per_step, parts=dict(result.parts), via_point_error=result.via_point_error)
    execution = q_cmd = None
    if result.execution is not None:
        e = result.execution
        execution = Execution(t=e["t"], q=e["q"], qd=e["qd"], qdd=e["qdd"], torque=e["torque"], stop=result.stop)
        q_cmd = e["q_commanded"]
    return RolloutResult(cost=cost, tracking_error=result.tracking_error, execution=execution, q_commanded=q_cmd,
                         stop=result.stop)
