"""The roll-out protocol's messages: credits, jobs, results, task blobs and run status.

Workers announce their capacity (:class:`Credit`), learners send roll-outs (:class:`Job`)
and task files (:class:`TaskBlob`), workers answer with :class:`Result`, and a learner
publishes its run's :class:`Status`. Each is a frozen dataclass with ``to_wire`` and a
checking ``from_wire`` (the checks of :mod:`skillbus.bus.schema`); :mod:`skillbus.bus.wire`
encodes and decodes them, and :mod:`skillbus.bus.rollout_wire` converts a roll-out to its
result and back. docs/protocol.md documents every field.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

from skillbus.bus.schema import (
    _CLASS,
    _DIGEST,
    _ID,
    LIMITS,
    MessageError,
    _bool,
    _float,
    _get,
    _int,
    _str,
    pack_array,
    unpack_array,
)
from skillbus.robot.model import N_JOINTS
from skillbus.robot.profiles import PROFILES, STOP_REASONS, ProtectiveStop

__all__ = ["INCOMPLETE_RECORDING", "ArmResult", "Credit", "Job", "Result", "Status", "TaskBlob"]

#: How a robot worker's error result for an execution that completed but cannot be learned
#: from begins (its recording lost RTDE samples, or its servoJ were sent late): the one
#: error a learner makes again by itself (``learn --robot-recording-retries``).
INCOMPLETE_RECORDING = "incomplete recording"


@dataclass(frozen=True)
class Credit:
    """Worker -> learners: my capacity and my load.

    ``slots``: roll-outs the worker runs or holds at once (its capacity; v0.1 sent the
    free slots here, which a learner cannot reconcile with jobs still on the wire).
    ``queued``: jobs it holds now, over all learners. ``served``: results it has sent
    since it started. A learner counts its own jobs in flight; a credit never overwrites
    that count (skillbus.bus.dispatch, rule 2). ``numeric_class``: what decides its roll-outs'
    last bits (skillbus.fpenv); a learner sends jobs only to workers of its run's class.
    A credit alone never makes a worker alive: its liveliness token does (rule 1).
    """

    TYPE: ClassVar[str] = "credit"
    worker_id: str
    slots: int = 1
    queued: int = 0
    served: int = 0
    numeric_class: str = ""  # skillbus.fpenv.numeric_class; "" (absent): not announced

    def to_wire(self) -> dict:
        d: dict = {"worker_id": self.worker_id, "slots": self.slots, "queued": self.queued, "served": self.served}
        if self.numeric_class:
            d["numeric_class"] = self.numeric_class
        return d

    @classmethod
    def from_wire(cls, d: dict) -> Credit:
        return cls(_str(d, "worker_id", _ID), _int(d, "slots", 0, 1024),
                   _int(d, "queued", 0, 1_000_000) if "queued" in d else 0,
                   _int(d, "served", 0, 2**62) if "served" in d else 0,
                   _str(d, "numeric_class", _CLASS) if "numeric_class" in d else "")


@dataclass(frozen=True)
class Job:
    """Learner -> one worker: roll out ``weights`` of run ``run_id``.

    ``batch`` numbers the learner's evaluations within the run, ``index`` the roll-out
    within the batch, ``attempt`` its dispatch (0 first, +1 per re-dispatch).
    ``arms``: indices into the task's ensemble (``Task.arms``, skillbus.task.uncertainty),
    distinct and ascending: the weights are rolled out on each of these arms and the
    result holds one outcome per arm (:attr:`Result.arms`); () (absent on the wire): one
    roll-out on the task's own arm. ``exploration``: the weights are a perturbed
    candidate of an exploring learner, not a policy; a physical arm (`skillbus robot`)
    refuses such jobs unless it was started to take them (false, absent on the wire: a
    policy, or a simulated roll-out, where it changes nothing).
    """

    TYPE: ClassVar[str] = "job"
    run_id: str
    batch: int
    index: int
    attempt: int
    task_digest: str
    weights: np.ndarray
    keep_execution: bool = False
    arms: tuple[int, ...] = ()
    exploration: bool = False

    def to_wire(self) -> dict:
        d = {
            "run_id": self.run_id,
            "batch": self.batch,
            "index": self.index,
            "attempt": self.attempt,
            "task_digest": self.task_digest,
            "weights": pack_array(self.weights),
            "keep_execution": self.keep_execution,
        }
        if self.arms:  # optional: absent for a roll-out on the task's own arm
            d["arms"] = [int(i) for i in self.arms]
        if self.exploration:  # optional: absent for a policy
            d["exploration"] = True
        return d

    @classmethod
    def from_wire(cls, d: dict) -> Job:
        return cls(
            run_id=_str(d, "run_id", _ID),
            batch=_int(d, "batch"),
            index=_int(d, "index", 0, 1_000_000),
            attempt=_int(d, "attempt", 0, 1_000_000),
            task_digest=_str(d, "task_digest", _DIGEST),
            weights=unpack_array(_get(d, "weights"), "weights", 1, LIMITS.max_weights),
            keep_execution=_bool(d, "keep_execution"),
            arms=_arm_indices(d["arms"]) if "arms" in d else (),
            exploration=_bool(d, "exploration") if "exploration" in d else False,
        )


def _arm_indices(value: Any) -> tuple[int, ...]:
    """A job's 'arms': 1 to max_arms distinct ascending integers in [0, max_arms)."""
    n = LIMITS.max_arms
    if not isinstance(value, list) or not 1 <= len(value) <= n:
        raise MessageError(f"field 'arms' must be a list of 1 to {n} arm indices")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n:
            raise MessageError(f"field 'arms' holds {v!r}, expected arm indices, integers in [0, {n - 1}]")
    if any(a >= b for a, b in zip(value, value[1:], strict=False)):
        raise MessageError(f"field 'arms' is {value!r}, expected distinct indices in ascending order")
    return tuple(value)


EXECUTION_FIELDS = ("t", "q_commanded", "q", "qd", "qdd", "torque")


@dataclass(frozen=True)
class Result:
    """Worker -> learner of ``run_id``: the outcome of one job.

    ``ok`` false means the job could not be rolled out; ``error`` says why and the
    arrays are empty. The answer to a job with ``arms`` holds one :class:`ArmResult` per
    arm in ``arms``, in the job's order, and its own roll-out fields are empty (as an
    error result's); ``rollout_seconds`` is then the time of all of them.
    """

    TYPE: ClassVar[str] = "result"
    run_id: str
    batch: int
    index: int
    attempt: int
    worker_id: str
    ok: bool
    error: str = ""
    per_step: np.ndarray = field(default_factory=lambda: np.zeros(0))
    parts: dict = field(default_factory=dict)
    via_point_error: np.ndarray = field(default_factory=lambda: np.zeros((0, N_JOINTS)))
    tracking_error: float = 0.0
    rollout_seconds: float = 0.0
    execution: dict | None = None
    stop: ProtectiveStop | None = None
    held_seconds: float = 0.0
    arms: tuple[ArmResult, ...] = ()
    recording: bytes = b""

    def to_wire(self) -> dict:
        d = {
            "run_id": self.run_id,
            "batch": self.batch,
            "index": self.index,
            "attempt": self.attempt,
            "worker_id": self.worker_id,
            "ok": self.ok,
            "error": self.error[: LIMITS.max_string],
            "per_step": pack_array(self.per_step),
            "parts": {k: float(v) for k, v in self.parts.items()},
            "via_point_error": pack_array(self.via_point_error),
            "tracking_error": float(self.tracking_error),
            "rollout_seconds": float(self.rollout_seconds),
            "execution": _pack_execution(self.execution),
        }
        if self.stop is not None:  # optional: absent when the roll-out ran to its end
            d["stop"] = self.stop.to_dict()
        if self.held_seconds > 0.0:  # optional: absent when the worker started the job at once
            d["held_seconds"] = float(self.held_seconds)
        if self.arms:  # optional: the answer to a job with arms
            d["arms"] = [a.to_wire() for a in self.arms]
        if self.recording:  # optional: a physical arm's execution recording
            d["recording"] = bytes(self.recording)
        return d

    @classmethod
    def from_wire(cls, d: dict) -> Result:
        ok = _bool(d, "ok")
        parts, execution = _parts(d), _execution(d)
        result = cls(
            run_id=_str(d, "run_id", _ID),
            batch=_int(d, "batch"),
            index=_int(d, "index", 0, 1_000_000),
            attempt=_int(d, "attempt", 0, 1_000_000),
            worker_id=_str(d, "worker_id", _ID),
            ok=ok,
            error=_str(d, "error"),
            per_step=unpack_array(_get(d, "per_step"), "per_step", 1, LIMITS.max_steps),
            parts=parts,
            via_point_error=unpack_array(_get(d, "via_point_error"), "via_point_error", 2, N_JOINTS * 1000),
            tracking_error=_float(d, "tracking_error"),
            rollout_seconds=_float(d, "rollout_seconds"),
            execution=execution,
            stop=_stop(d.get("stop")),
            held_seconds=_held(d),
            arms=_arm_results(d["arms"]) if "arms" in d else (),
            recording=_recording(d),
        )
        if "arms" in d and not (ok and result.per_step.size == 0 and not result.parts
                                and result.via_point_error.size == 0 and result.tracking_error == 0.0
                                and result.execution is None and result.stop is None):
            raise MessageError("a result with 'arms' must be ok, with its own per_step, parts, via_point_error, "
                               "tracking_error, execution and stop empty (each arm's are in 'arms')")
        return result


@dataclass(frozen=True)
class ArmResult:
    """One arm's outcome in the answer to a job with ``arms`` (:attr:`Result.arms`): the
    roll-out fields of a :class:`Result`, and ``arm``, its index in the task's ensemble."""

    arm: int
    per_step: np.ndarray
    parts: dict
    via_point_error: np.ndarray
    tracking_error: float
    execution: dict | None = None
    stop: ProtectiveStop | None = None

    def to_wire(self) -> dict:
        d = {
            "arm": int(self.arm),
            "per_step": pack_array(self.per_step),
            "parts": {k: float(v) for k, v in self.parts.items()},
            "via_point_error": pack_array(self.via_point_error),
            "tracking_error": float(self.tracking_error),
            "execution": _pack_execution(self.execution),
        }
        if self.stop is not None:
            d["stop"] = self.stop.to_dict()
        return d

    @classmethod
    def from_wire(cls, d: Any, where: str = "arms[]") -> ArmResult:
        if not isinstance(d, dict):
            raise MessageError(f"field '{where}' must be a map (arm, per_step, parts, via_point_error, "
                               "tracking_error, execution, stop)")
        unknown = sorted(str(k) for k in d if k not in _ARM_KEYS)
        if unknown:
            raise MessageError(f"unknown field {unknown[0]!r} in '{where}'")
        return cls(
            arm=_int(d, "arm", 0, LIMITS.max_arms - 1),
            per_step=unpack_array(_get(d, "per_step"), f"{where}.per_step", 1, LIMITS.max_steps),
            parts=_parts(d),
            via_point_error=unpack_array(_get(d, "via_point_error"), f"{where}.via_point_error", 2, N_JOINTS * 1000),
            tracking_error=_float(d, "tracking_error"),
            execution=_execution(d),
            stop=_stop(d.get("stop")),
        )


_ARM_KEYS = frozenset({"arm", "per_step", "parts", "via_point_error", "tracking_error", "execution", "stop"})


def _arm_results(value: Any) -> tuple[ArmResult, ...]:
    """A result's 'arms': 1 to max_arms arm outcomes (the message's size bounds their total)."""
    n = LIMITS.max_arms
    if not isinstance(value, list) or not 1 <= len(value) <= n:
        raise MessageError(f"field 'arms' must be a list of 1 to {n} arm results")
    return tuple(ArmResult.from_wire(v, f"arms[{i}]") for i, v in enumerate(value))


def _pack_execution(execution: dict | None) -> dict | None:
    return None if execution is None else {k: pack_array(execution[k]) for k in EXECUTION_FIELDS}


def _parts(d: dict) -> dict:
    """The 'parts' map of a Result or an ArmResult."""
    parts = _get(d, "parts")
    if not isinstance(parts, dict) or len(parts) > 16:
        raise MessageError("field 'parts' must be a map of at most 16 named costs")
    clean_parts = {}
    for k in parts:
        if not isinstance(k, str) or len(k) > 64:
            raise MessageError("field 'parts' has a key that is not a short string")
        clean_parts[k] = _float(parts, k)
    return clean_parts


def _execution(d: dict) -> dict | None:
    """The 'execution' of a Result or an ArmResult: null, or its six arrays."""
    execution = _get(d, "execution")
    if execution is None:
        return None
    if not isinstance(execution, dict) or set(execution) != set(EXECUTION_FIELDS):
        raise MessageError(f"field 'execution' must be null or a map of {', '.join(EXECUTION_FIELDS)}")
    return {k: unpack_array(execution[k], f"execution.{k}", 1 if k == "t" else 2, LIMITS.max_steps * N_JOINTS)
            for k in EXECUTION_FIELDS}


def _recording(d: dict) -> bytes:
    """The optional 'recording' of a Result (b"" when absent)."""
    if "recording" not in d:
        return b""
    v = d["recording"]
    if not isinstance(v, bytes) or not 0 < len(v) <= LIMITS.max_recording_bytes:
        size = len(v) if isinstance(v, bytes) else type(v).__name__
        raise MessageError(f"field 'recording' is {size} bytes, expected 1 to {LIMITS.max_recording_bytes} bytes "
                           "(an execution recording's text)")
    return v


def _held(d: dict) -> float:
    """The optional 'held_seconds' of a Result (0.0 when absent)."""
    if "held_seconds" not in d:
        return 0.0
    v = _float(d, "held_seconds")
    if not 0.0 <= v <= 86400.0:
        raise MessageError(f"field 'held_seconds' is {v!r}, expected 0 to 86400 s")
    return v


def _stop(d: Any) -> ProtectiveStop | None:
    """The optional 'stop' map of a Result."""
    if d is None:
        return None
    if not isinstance(d, dict):
        raise MessageError("field 'stop' must be a map (reason, step, time, joint, value, limit, detail)")
    reason = _str(d, "reason")
    if reason not in STOP_REASONS:
        raise MessageError(f"field 'stop.reason' is {reason[:40]!r}, expected one of {', '.join(STOP_REASONS)}")
    return ProtectiveStop(reason=reason, step=_int(d, "step", 0, LIMITS.max_steps), time=_float(d, "time"),
                          joint=_str(d, "joint"), value=_float(d, "value"), limit=_float(d, "limit", finite=False),
                          detail=_str(d, "detail"))


@dataclass(frozen=True)
class TaskBlob:
    """Learner -> worker, as the reply to a task query: the task file's text."""

    TYPE: ClassVar[str] = "task"
    digest: str
    source: str
    profile: str | None = None  # the learner's --profile, when it overrides the file's [sim]

    def to_wire(self) -> dict:
        d = {"digest": self.digest, "source": self.source}
        if self.profile is not None:
            d["profile"] = self.profile
        return d

    @classmethod
    def from_wire(cls, d: dict) -> TaskBlob:
        profile = d.get("profile")
        if profile is not None and profile not in PROFILES:
            raise MessageError(f"field 'profile' is {str(profile)[:40]!r}, expected one of {', '.join(PROFILES)}")
        return cls(_str(d, "digest", _DIGEST), _str(d, "source", max_len=LIMITS.max_task_bytes), profile)


STATUS_STATES = ("starting", "waiting_for_workers", "running", "finished", "failed")


@dataclass(frozen=True)
class Status:
    """Learner -> anyone: the progress of one run."""

    TYPE: ClassVar[str] = "status"
    run_id: str
    task: str
    algorithm: str
    seed: int
    state: str
    update: int
    max_updates: int
    cost: float
    via_point_error: float
    workers_alive: int
    rollouts: int
    rollouts_per_second: float
    redispatched: int
    duplicates: int
    rejected: int
    time: float
    message: str = ""
    # Optional (absent from v0.1 learners' messages): trust and backup tasks (skillbus.bus.dispatch).
    verified: int = 0
    backups: int = 0
    quarantined: tuple[str, ...] = ()
    # Optional (absent before numeric classes): the run's class, the live workers of other
    # classes (worker id, class), and answers under a worker's id that were not its own.
    numeric_class: str = ""
    incompatible: tuple[tuple[str, str], ...] = ()
    spoofed: int = 0

    @classmethod
    def initial(cls, run_id: str, task: str, algorithm: str = "", seed: int = 0, max_updates: int = 0,
                state: str = "starting") -> Status:
        """The status of a run before its first roll-out: no cost yet (NaN), every count 0."""
        if state not in STATUS_STATES:
            raise ValueError(f"state {state!r}, expected one of {', '.join(STATUS_STATES)}")
        return cls(
            run_id=run_id, task=task, algorithm=algorithm, seed=seed, state=state, update=0,
            max_updates=max_updates, cost=float("nan"), via_point_error=float("nan"), workers_alive=0,
            rollouts=0, rollouts_per_second=0.0, redispatched=0, duplicates=0, rejected=0, time=0.0,
        )

    def to_wire(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["quarantined"] = list(self.quarantined)
        d["incompatible"] = [list(pair) for pair in self.incompatible]
        return d

    @classmethod
    def from_wire(cls, d: dict) -> Status:
        state = _str(d, "state")
        if state not in STATUS_STATES:
            raise MessageError(f"field 'state' is {state!r}, expected one of {', '.join(STATUS_STATES)}")
        return cls(
            run_id=_str(d, "run_id", _ID),
            task=_str(d, "task"),
            algorithm=_str(d, "algorithm"),
            seed=_int(d, "seed"),
            state=state,
            update=_int(d, "update"),
            max_updates=_int(d, "max_updates"),
            cost=_float(d, "cost", finite=False),
            via_point_error=_float(d, "via_point_error", finite=False),
            workers_alive=_int(d, "workers_alive"),
            rollouts=_int(d, "rollouts"),
            rollouts_per_second=_float(d, "rollouts_per_second"),
            redispatched=_int(d, "redispatched"),
            duplicates=_int(d, "duplicates"),
            rejected=_int(d, "rejected"),
            time=_float(d, "time"),
            message=_str(d, "message"),
            verified=_int(d, "verified") if "verified" in d else 0,
            backups=_int(d, "backups") if "backups" in d else 0,
            quarantined=_ids(d.get("quarantined", []), "quarantined"),
            numeric_class=_str(d, "numeric_class") if "numeric_class" in d else "",
            incompatible=_pairs(d.get("incompatible", []), "incompatible"),
            spoofed=_int(d, "spoofed") if "spoofed" in d else 0,
        )


def _pairs(value: Any, name: str) -> tuple[tuple[str, str], ...]:
    """[[worker id, numeric class], ...]"""
    if not isinstance(value, list) or len(value) > 1024:
        raise MessageError(f"field '{name}' must be a list of at most 1024 [worker id, numeric class] pairs")
    for v in value:
        if not (isinstance(v, list) and len(v) == 2 and isinstance(v[0], str) and _ID.match(v[0])
                and isinstance(v[1], str) and len(v[1]) <= 200):
            raise MessageError(f"field '{name}' must hold [worker id, numeric class] pairs, got {str(v)[:80]}")
    return tuple((v[0], v[1]) for v in value)


def _ids(value: Any, name: str) -> tuple[str, ...]:
    if not isinstance(value, list) or len(value) > 1024:
        raise MessageError(f"field '{name}' must be a list of at most 1024 worker ids")
    if not all(isinstance(v, str) and _ID.match(v) for v in value):
        raise MessageError(f"field '{name}' must hold worker ids ({_ID.pattern})")
    return tuple(value)
