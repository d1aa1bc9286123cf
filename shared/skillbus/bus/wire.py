"""Wire messages of the rollout service: typed, one encode and one decode, msgpack.

Every message is a msgpack map with ``v`` (the schema version, :data:`SCHEMA_VERSION`)
and ``type``; arrays travel as ``{"dtype": "<f8", "shape": [...], "data": <bytes>}``.
Decoding checks everything a sender can get wrong (bytes that are not msgpack, a wrong
version or type, a missing or mistyped field, an array of the wrong dtype or shape, NaN
or inf where numbers must be finite, sizes over the limits) and raises
:class:`MessageError` saying what was wrong and what was expected. No pickle anywhere.
docs/protocol.md documents every field.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Protocol

import msgpack
import numpy as np

from skillbus.demos.formats import RAW_FORMATS as _DEMO_FORMATS
from skillbus.demos.formats import UNITS as _UNITS
from skillbus.errors import SkillbusError
from skillbus.robot.model import N_JOINTS
from skillbus.robot.profiles import PROFILES, STOP_REASONS, ProtectiveStop

__all__ = [
    "SCHEMA_VERSION",
    "LIMITS",
    "MessageError",
    "Credit",
    "Job",
    "Result",
    "Status",
    "TaskBlob",
    "DemoItem",
    "DemoUpload",
    "DemoQuery",
    "DemoReply",
    "JointState",
    "StreamStop",
    "encode",
    "decode",
]

SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Limits:
    """What a service accepts; larger messages are refused before they are decoded."""

    max_message_bytes: int = 16 * 1024 * 1024
    max_weights: int = N_JOINTS * 1000  # 1000 bases per joint
    max_steps: int = 125 * 600 + 1  # 10 minutes at 125 Hz, both ends included
    max_task_bytes: int = 64 * 1024
    max_string: int = 512
    max_demo_samples: int = 600_001  # 20 minutes at 500 Hz, both ends included
    max_demos_per_message: int = 1000


LIMITS = Limits()

_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
_DIGEST = re.compile(r"^[0-9a-f]{64}$")
#: A numeric class (skillbus.fpenv.numeric_class): printable, no spaces.
_CLASS = re.compile(r"^[A-Za-z0-9_.:+/\-]{1,200}$")


class MessageError(SkillbusError, ValueError):
    """A message could not be decoded or is invalid; the text says why."""


# ------------------------------------------------------------------- arrays
def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, dtype="<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(obj: Any, name: str, ndim: int, max_elements: int, finite: bool = True) -> np.ndarray:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise MessageError(f"field '{name}' must be an array map with dtype, shape and data")
    if obj["dtype"] != "<f8":
        raise MessageError(f"field '{name}' has dtype {obj['dtype']!r}, expected '<f8' (little-endian float64)")
    shape = obj["shape"]
    if (
        not isinstance(shape, list)
        or len(shape) != ndim
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s for s in shape)
    ):
        raise MessageError(f"field '{name}' has shape {shape!r}, expected {ndim} non-negative integers")
    n = math.prod(shape)
    if n > max_elements or any(s > max_elements for s in shape):
        raise MessageError(f"field '{name}' has {n} elements, more than the limit of {max_elements}")
    data = obj["data"]
    if not isinstance(data, bytes) or len(data) != 8 * n:
        got = len(data) if isinstance(data, bytes) else type(data).__name__
        raise MessageError(f"field '{name}' has {got} data bytes, expected {8 * n} for shape {shape}")
    a = np.frombuffer(data, dtype="<f8").reshape(shape).astype(float)
    if finite and not np.all(np.isfinite(a)):
        raise MessageError(f"field '{name}' contains NaN or inf, expected finite values")
    return a


# ---------------------------------------------------------------- validators
def _get(d: dict, name: str) -> Any:
    if name not in d:
        raise MessageError(f"missing field '{name}'")
    return d[name]


def _int(d: dict, name: str, lo: int = 0, hi: int = 2**62) -> int:
    v = _get(d, name)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise MessageError(f"field '{name}' is {v!r}, expected an integer in [{lo}, {hi}]")
    return v


def _float(d: dict, name: str, finite: bool = True) -> float:
    v = _get(d, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError(f"field '{name}' is {v!r}, expected a number")
    if finite and not math.isfinite(v):
        raise MessageError(f"field '{name}' is {v!r}, expected a finite number")
    return float(v)


def _str(d: dict, name: str, pattern: re.Pattern | None = None, max_len: int | None = None) -> str:
    v = _get(d, name)
    max_len = max_len or LIMITS.max_string
    if not isinstance(v, str) or len(v) > max_len:
        raise MessageError(f"field '{name}' must be a string of at most {max_len} characters")
    if pattern is not None and not pattern.fullmatch(v):
        raise MessageError(f"field '{name}' is {v[:80]!r}, expected to match {pattern.pattern}")
    return v


def _bool(d: dict, name: str) -> bool:
    v = _get(d, name)
    if not isinstance(v, bool):
        raise MessageError(f"field '{name}' is {v!r}, expected true or false")
    return v


# ------------------------------------------------------------------ messages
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
    def from_wire(cls, d: dict) -> "Credit":
        return cls(_str(d, "worker_id", _ID), _int(d, "slots", 0, 1024),
                   _int(d, "queued", 0, 1_000_000) if "queued" in d else 0,
                   _int(d, "served", 0, 2**62) if "served" in d else 0,
                   _str(d, "numeric_class", _CLASS) if "numeric_class" in d else "")


@dataclass(frozen=True)
class Job:
    """Learner -> one worker: roll out ``weights`` of run ``run_id``.

    ``batch`` numbers the learner's evaluations within the run, ``index`` the roll-out
    within the batch, ``attempt`` its dispatch (0 first, +1 per re-dispatch).
    """

    TYPE: ClassVar[str] = "job"
    run_id: str
    batch: int
    index: int
    attempt: int
    task_digest: str
    weights: np.ndarray
    keep_execution: bool = False

    def to_wire(self) -> dict:
        return {
            "run_id": self.run_id,
            "batch": self.batch,
            "index": self.index,
            "attempt": self.attempt,
            "task_digest": self.task_digest,
            "weights": pack_array(self.weights),
            "keep_execution": self.keep_execution,
        }

    @classmethod
    def from_wire(cls, d: dict) -> "Job":
        return cls(
            run_id=_str(d, "run_id", _ID),
            batch=_int(d, "batch"),
            index=_int(d, "index", 0, 1_000_000),
            attempt=_int(d, "attempt", 0, 1_000_000),
            task_digest=_str(d, "task_digest", _DIGEST),
            weights=unpack_array(_get(d, "weights"), "weights", 1, LIMITS.max_weights),
            keep_execution=_bool(d, "keep_execution"),
        )


EXECUTION_FIELDS = ("t", "q_commanded", "q", "qd", "qdd", "torque")


@dataclass(frozen=True)
class Result:
    """Worker -> learner of ``run_id``: the outcome of one job.

    ``ok`` false means the job could not be rolled out; ``error`` says why and the
    arrays are empty.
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
            "execution": None
            if self.execution is None
            else {k: pack_array(self.execution[k]) for k in EXECUTION_FIELDS},
        }
        if self.stop is not None:  # optional: absent when the roll-out ran to its end
            d["stop"] = self.stop.to_dict()
        if self.held_seconds > 0.0:  # optional: absent when the worker started the job at once
            d["held_seconds"] = float(self.held_seconds)
        return d

    @classmethod
    def from_wire(cls, d: dict) -> "Result":
        ok = _bool(d, "ok")
        parts = _get(d, "parts")
        if not isinstance(parts, dict) or len(parts) > 16:
            raise MessageError("field 'parts' must be a map of at most 16 named costs")
        clean_parts = {}
        for k in parts:
            if not isinstance(k, str) or len(k) > 64:
                raise MessageError("field 'parts' has a key that is not a short string")
            clean_parts[k] = _float(parts, k)
        execution = _get(d, "execution")
        if execution is not None:
            if not isinstance(execution, dict) or set(execution) != set(EXECUTION_FIELDS):
                raise MessageError(f"field 'execution' must be null or a map of {', '.join(EXECUTION_FIELDS)}")
            execution = {
                k: unpack_array(execution[k], f"execution.{k}", 1 if k == "t" else 2, LIMITS.max_steps * N_JOINTS)
                for k in EXECUTION_FIELDS
            }
        return cls(
            run_id=_str(d, "run_id", _ID),
            batch=_int(d, "batch"),
            index=_int(d, "index", 0, 1_000_000),
            attempt=_int(d, "attempt", 0, 1_000_000),
            worker_id=_str(d, "worker_id", _ID),
            ok=ok,
            error=_str(d, "error"),
            per_step=unpack_array(_get(d, "per_step"), "per_step", 1, LIMITS.max_steps),
            parts=clean_parts,
            via_point_error=unpack_array(_get(d, "via_point_error"), "via_point_error", 2, N_JOINTS * 1000),
            tracking_error=_float(d, "tracking_error"),
            rollout_seconds=_float(d, "rollout_seconds"),
            execution=execution,
            stop=_stop(d.get("stop")),
            held_seconds=_held(d),
        )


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
    def from_wire(cls, d: dict) -> "TaskBlob":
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
                state: str = "starting") -> "Status":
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
    def from_wire(cls, d: dict) -> "Status":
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


# ------------------------------------------------------------ demonstrations
# _UNITS and _DEMO_FORMATS (imported above) are skillbus.demos.formats' UNITS and RAW_FORMATS.


def _span(t: Any) -> float:
    """t[-1] - t[0] of a demo's time stamps (0.0 without samples), in Python floats: no
    numpy warning for the NaN, inf or overflow a recording may hold."""
    t = np.asarray(t)
    return float(t[-1]) - float(t[0]) if t.shape[0] else 0.0


def _legacy_meta(meta_json: str) -> dict:
    """meta_json as a dict, {} if it is not the text of a JSON object."""
    try:
        meta = json.loads(meta_json)
    except (ValueError, RecursionError):
        return {}
    return meta if isinstance(meta, dict) else {}


@dataclass(frozen=True)
class DemoItem:
    """One demonstration on the wire, samples as recorded (see skillbus.demos.files.RawDemo).

    ``id`` and ``skill`` are filled by the recorder when it sends stored demos (0, "" on
    upload); ``created`` is a UTC ISO time, ``warnings`` what validation reported.
    ``n_samples`` and ``duration`` (t[-1] - t[0], s) describe the samples as recorded,
    also when the item carries none (a listing): left at None, they are taken from ``t``.
    skillbus.bus.demo_wire builds items from the other shapes of demo data.
    """

    source: str
    fmt: str
    units: str
    t: np.ndarray
    q: np.ndarray
    meta_json: str = "{}"
    id: int = 0
    skill: str = ""
    created: str = ""
    warnings: tuple[str, ...] = ()
    n_samples: int | None = None
    duration: float | None = None

    def __post_init__(self) -> None:
        if self.n_samples is None:
            object.__setattr__(self, "n_samples", int(np.asarray(self.t).shape[0]))
        if self.duration is None:
            object.__setattr__(self, "duration", _span(self.t))

    def to_wire(self) -> dict:
        return {
            "source": self.source, "fmt": self.fmt, "units": self.units,
            "t": pack_array(self.t), "q": pack_array(self.q), "meta_json": self.meta_json,
            "id": self.id, "skill": self.skill, "created": self.created, "warnings": list(self.warnings),
            "n_samples": self.n_samples, "duration": self.duration,
        }

    @classmethod
    def from_wire(cls, d: Any) -> "DemoItem":
        if not isinstance(d, dict):
            raise MessageError("a demo item must be a map")
        units = _str(d, "units")
        if units not in _UNITS:
            raise MessageError(f"field 'units' is {units!r}, expected rad or deg")
        fmt = _str(d, "fmt")
        if fmt not in _DEMO_FORMATS:
            raise MessageError(f"field 'fmt' is {fmt!r}, expected one of {', '.join(_DEMO_FORMATS)}")
        t = unpack_array(_get(d, "t"), "t", 1, LIMITS.max_demo_samples, finite=False)
        q = unpack_array(_get(d, "q"), "q", 2, N_JOINTS * LIMITS.max_demo_samples, finite=False)
        if q.shape != (t.shape[0], N_JOINTS):
            raise MessageError(f"field 'q' has shape {q.shape}, expected ({t.shape[0]}, {N_JOINTS}) to match t")
        warnings = _get(d, "warnings")
        if not isinstance(warnings, list) or len(warnings) > 100 or not all(isinstance(w, str) for w in warnings):
            raise MessageError("field 'warnings' must be a list of at most 100 strings")
        meta_json = _str(d, "meta_json", max_len=LIMITS.max_task_bytes)
        n_samples, duration = _extent(d, t, meta_json)
        return cls(
            source=_str(d, "source"), fmt=fmt, units=units, t=t, q=q, meta_json=meta_json,
            id=_int(d, "id"), skill=_str(d, "skill"), created=_str(d, "created"),
            warnings=tuple(w[: LIMITS.max_string] for w in warnings),
            n_samples=n_samples, duration=duration,
        )


def _extent(d: dict, t: np.ndarray, meta_json: str) -> tuple[int, float]:
    """A demo item's n_samples and duration: its fields if present (both optional);
    else, with samples, from ``t``; else (a listing from a recorder older than these
    fields, which put them in meta_json) from meta_json, and 0 / 0.0 if not there."""
    n = int(t.shape[0])
    legacy = _legacy_meta(meta_json) if n == 0 and not ("n_samples" in d and "duration" in d) else {}
    if "n_samples" in d:
        n_samples = _int(d, "n_samples", 0, LIMITS.max_demo_samples)
        if n and n_samples != n:
            raise MessageError(f"field 'n_samples' is {n_samples}, expected {n}, the length of t")
    else:
        old_n = legacy.get("n_samples")  # JSON numbers: exactly int or float, never bool
        n_samples = old_n if type(old_n) is int and 0 <= old_n <= LIMITS.max_demo_samples else n
    if "duration" in d:
        duration = _float(d, "duration", finite=False)
    else:
        old_d = legacy.get("duration")
        duration = float(old_d) if type(old_d) is float or (type(old_d) is int and abs(old_d) < 2**53) else _span(t)
    return n_samples, duration


def _items(d: dict, name: str = "demos") -> tuple[DemoItem, ...]:
    items = _get(d, name)
    if not isinstance(items, list) or len(items) > LIMITS.max_demos_per_message:
        raise MessageError(f"field '{name}' must be a list of at most {LIMITS.max_demos_per_message} demos")
    out = []
    for i, item in enumerate(items):
        try:
            out.append(DemoItem.from_wire(item))
        except MessageError as exc:
            raise MessageError(f"{name}[{i}]: {exc}") from None
    return tuple(out)


_SKILL = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


@dataclass(frozen=True)
class DemoUpload:
    """Client -> recorder: store these demonstrations of ``skill``, all or none."""

    TYPE: ClassVar[str] = "demo_upload"
    skill: str
    demos: tuple[DemoItem, ...]
    allow_duplicate: bool = False

    def to_wire(self) -> dict:
        d: dict[str, Any] = {"skill": self.skill, "demos": [d.to_wire() for d in self.demos]}
        if self.allow_duplicate:  # optional: absent means false
            d["allow_duplicate"] = True
        return d

    @classmethod
    def from_wire(cls, d: dict) -> "DemoUpload":
        return cls(_str(d, "skill", _SKILL), _items(d),
                   _bool(d, "allow_duplicate") if "allow_duplicate" in d else False)


@dataclass(frozen=True)
class DemoQuery:
    """Client -> recorder: which demos to list, get or delete (ids, or all of a skill)."""

    TYPE: ClassVar[str] = "demo_query"
    skill: str = ""
    ids: tuple[int, ...] = ()

    def to_wire(self) -> dict:
        return {"skill": self.skill, "ids": list(self.ids)}

    @classmethod
    def from_wire(cls, d: dict) -> "DemoQuery":
        skill = _str(d, "skill")
        if skill and not _SKILL.fullmatch(skill):
            raise MessageError(f"field 'skill' is {skill[:80]!r}, expected to match {_SKILL.pattern}")
        ids = _get(d, "ids")
        if not isinstance(ids, list) or len(ids) > 100_000 or not all(
            isinstance(i, int) and not isinstance(i, bool) and i > 0 for i in ids
        ):
            raise MessageError("field 'ids' must be a list of positive integers")
        return cls(skill, tuple(ids))


@dataclass(frozen=True)
class DemoReply:
    """Recorder -> client: the outcome of an upload, list, get or delete.

    ``ids`` are the demos stored or deleted; ``demos`` the demos asked for (for a list,
    with empty samples); ``skills`` maps each skill to its number of demos.
    """

    TYPE: ClassVar[str] = "demo_reply"
    ok: bool
    error: str = ""
    ids: tuple[int, ...] = ()
    warnings: tuple[str, ...] = ()
    demos: tuple[DemoItem, ...] = ()
    skills: dict = field(default_factory=dict)

    def to_wire(self) -> dict:
        return {
            "ok": self.ok, "error": self.error[: 4 * LIMITS.max_string], "ids": list(self.ids),
            "warnings": [w[: LIMITS.max_string] for w in self.warnings[:1000]],
            "demos": [d.to_wire() for d in self.demos], "skills": dict(self.skills),
        }

    @classmethod
    def from_wire(cls, d: dict) -> "DemoReply":
        ids = _get(d, "ids")
        warnings = _get(d, "warnings")
        skills = _get(d, "skills")
        if not isinstance(ids, list) or not all(isinstance(i, int) for i in ids):
            raise MessageError("field 'ids' must be a list of integers")
        if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
            raise MessageError("field 'warnings' must be a list of strings")
        if not isinstance(skills, dict) or not all(isinstance(k, str) and isinstance(v, int) for k, v in skills.items()):
            raise MessageError("field 'skills' must map skill names to counts")
        return cls(_bool(d, "ok"), _str(d, "error", max_len=4 * LIMITS.max_string), tuple(ids),
                   tuple(warnings), _items(d), skills)


@dataclass(frozen=True)
class JointState:
    """Robot bridge -> recorder CLI: one joint-state sample of a live stream."""

    TYPE: ClassVar[str] = "joint_state"
    t: float
    q: tuple[float, ...]

    def to_wire(self) -> dict:
        return {"t": float(self.t), "q": [float(x) for x in self.q]}

    @classmethod
    def from_wire(cls, d: dict) -> "JointState":
        q = _get(d, "q")
        if not isinstance(q, list) or len(q) != N_JOINTS:
            raise MessageError(f"field 'q' must be a list of {N_JOINTS} joint positions, got {q!r}"[:200])
        return cls(_float(d, "t"), tuple(_float({"q": x}, "q") for x in q))


@dataclass(frozen=True)
class StreamStop:
    """Robot bridge -> recorder CLI: the demonstration on this key is over."""

    TYPE: ClassVar[str] = "stream_stop"

    def to_wire(self) -> dict:
        return {}

    @classmethod
    def from_wire(cls, d: dict) -> "StreamStop":
        return cls()


_TYPES = {
    cls.TYPE: cls
    for cls in (Credit, Job, Result, TaskBlob, Status, DemoUpload, DemoQuery, DemoReply, JointState, StreamStop)
}


def encode(msg) -> bytes:
    """msgpack bytes of a message, with its schema version and type."""
    body = msg.to_wire()
    body["v"] = SCHEMA_VERSION
    body["type"] = msg.TYPE
    return msgpack.packb(body, use_bin_type=True)


class _Message(Protocol):
    """What every message class has: its wire name (the ``type`` field)."""

    TYPE: ClassVar[str]


def decode(data: bytes, expected: type[_Message] | tuple[type[_Message], ...] | None = None):
    """Decode and validate a message; ``expected`` restricts the accepted types.

    Raises
    ------
    MessageError
        with a message that says what was wrong.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f"payload is a {type(data).__name__}, expected bytes")
    if len(data) > LIMITS.max_message_bytes:
        raise MessageError(f"message of {len(data)} bytes exceeds the limit of {LIMITS.max_message_bytes}")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            use_list=True,
        )
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError(f"payload is not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise MessageError(f"message is a msgpack {type(obj).__name__}, expected a map")
    version = obj.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise MessageError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    kind = obj.get("type")
    cls = _TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise MessageError(f"message type {kind!r}, expected one of {', '.join(_TYPES)}")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            raise MessageError(f"message type {kind!r}, expected {', '.join(c.TYPE for c in allowed)}")
    allowed_keys = {f.name for f in fields(cls)} | {"v", "type"}
    unknown = sorted(repr(k) for k in obj if k not in allowed_keys)
    if unknown:
        raise MessageError(f"unknown field {unknown[0]} in a {kind} message")
    return cls.from_wire(obj)
