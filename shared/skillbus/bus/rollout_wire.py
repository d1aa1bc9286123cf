"""A roll-out and its wire form: the one place a RolloutResult becomes a Result message
and back (tests/bus/test_messages.py checks the round trip bit for bit), and the per-arm
roll-outs of a job with ``arms`` the entries of its result's ``arms``."""

from __future__ import annotations

from collections.abc import Sequence

from skillbus.bus.rollout_messages import ArmResult, Result
from skillbus.learn.rollout import RolloutResult
from skillbus.robot.profiles import ProtectiveStop
from skillbus.robot.sim import Execution
from skillbus.task.costs import CostResult

__all__ = ["to_message", "from_message", "to_arms_message", "arms_from_message"]


def to_message(r: RolloutResult, run_id: str, batch: int, index: int, attempt: int, worker_id: str,
               rollout_seconds: float = 0.0, held_seconds: float = 0.0) -> Result:
    """The worker's answer (skillbus.bus.rollout_messages.Result, ok) carrying roll-out ``r``.

    The execution travels only if ``r`` kept it. The one place a RolloutResult becomes a
    message; :func:`from_message` is its inverse (tests/bus/test_messages.py checks the
    round trip bit for bit).
    """
    execution = _execution_of(r)
    return Result(
        run_id=run_id, batch=batch, index=index, attempt=attempt, worker_id=worker_id, ok=True,
        per_step=r.cost.per_step, parts=r.cost.parts, via_point_error=r.cost.via_point_error,
        tracking_error=r.tracking_error, rollout_seconds=rollout_seconds, execution=execution, stop=r.stop,
        held_seconds=held_seconds,
    )


def to_arms_message(arms: Sequence[int], results: Sequence[RolloutResult], run_id: str, batch: int, index: int,
                    attempt: int, worker_id: str, rollout_seconds: float = 0.0,
                    held_seconds: float = 0.0) -> Result:
    """The answer to a job with ``arms``: ``results[k]`` is the roll-out on arm ``arms[k]``.

    Its own roll-out fields are empty; each arm's are an entry of ``arms`` (the inverse:
    :func:`arms_from_message`).
    """
    if len(arms) != len(results) or not arms:
        raise ValueError(f"{len(results)} roll-outs for {len(arms)} arms, expected one per arm and at least one")
    entries = tuple(ArmResult(arm=int(i), per_step=r.cost.per_step, parts=r.cost.parts,
                              via_point_error=r.cost.via_point_error, tracking_error=r.tracking_error,
                              execution=_execution_of(r), stop=r.stop)
                    for i, r in zip(arms, results, strict=True))
    return Result(run_id=run_id, batch=batch, index=index, attempt=attempt, worker_id=worker_id, ok=True,
                  rollout_seconds=rollout_seconds, held_seconds=held_seconds, arms=entries)


def from_message(result: Result) -> RolloutResult:
    """The roll-out an ok Result reports (the inverse of :func:`to_message`)."""
    if not result.ok:
        raise ValueError(f"result {result.run_id}/{result.batch}/{result.index} is an error ({result.error}), "
                         "expected an ok result")
    if result.arms:
        raise ValueError(f"result {result.run_id}/{result.batch}/{result.index} holds {len(result.arms)} arms' "
                         "roll-outs (arms_from_message), expected one roll-out")
    return _rollout(result.per_step, result.parts, result.via_point_error, result.tracking_error, result.execution,
                    result.stop)


def arms_from_message(result: Result) -> tuple[RolloutResult, ...]:
    """The roll-outs an ok Result of a job with ``arms`` reports, in its order (the inverse of
    :func:`to_arms_message`); the arm indices are ``[a.arm for a in result.arms]``."""
    if not result.ok or not result.arms:
        raise ValueError(f"result {result.run_id}/{result.batch}/{result.index} holds no arms' roll-outs, "
                         "expected an ok result of a job with arms")
    return tuple(_rollout(a.per_step, a.parts, a.via_point_error, a.tracking_error, a.execution, a.stop)
                 for a in result.arms)


def _execution_of(r: RolloutResult) -> dict | None:
    """The wire map of the execution ``r`` kept, or None."""
    if r.execution is None:
        return None
    ex = r.execution
    if r.q_commanded is None:
        raise ValueError("a roll-out that kept its execution has no q_commanded; expected both or neither")
    return {"t": ex.t, "q_commanded": r.q_commanded, "q": ex.q, "qd": ex.qd, "qdd": ex.qdd, "torque": ex.torque}


def _rollout(per_step, parts: dict, via_point_error, tracking_error: float, e: dict | None,
             stop: ProtectiveStop | None) -> RolloutResult:
    cost = CostResult(per_step=per_step, parts=dict(parts), via_point_error=via_point_error)
    execution = q_cmd = None
    if e is not None:
        execution = Execution(t=e["t"], q=e["q"], qd=e["qd"], qdd=e["qdd"], torque=e["torque"], stop=stop)
        q_cmd = e["q_commanded"]
    return RolloutResult(cost=cost, tracking_error=tracking_error, execution=execution, q_commanded=q_cmd, stop=stop)
