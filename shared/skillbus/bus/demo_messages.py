"""The demo protocol's messages: uploads to the recorder, queries, its replies, and live streams.

A client stores demonstrations with :class:`DemoUpload`, lists, gets or deletes them with
:class:`DemoQuery`, and the recorder answers with :class:`DemoReply`; each demonstration
travels as a :class:`DemoItem`. A robot bridge streams :class:`JointState` samples and
ends with :class:`StreamStop`. Each is a frozen dataclass with ``to_wire`` and a checking
``from_wire`` (the checks of :mod:`skillbus.bus.schema`); :mod:`skillbus.bus.wire` encodes
and decodes them, and :mod:`skillbus.bus.demo_wire` converts demos to items and back.
docs/protocol.md documents every field.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from skillbus.bus.schema import LIMITS, MessageError, _bool, _float, _get, _int, _str, pack_array, unpack_array
from skillbus.demos.formats import RAW_FORMATS as _DEMO_FORMATS
from skillbus.demos.formats import UNITS as _UNITS
from skillbus.robot.model import N_JOINTS

__all__ = ["DemoItem", "DemoUpload", "DemoQuery", "DemoReply", "JointState", "StreamStop"]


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
    def from_wire(cls, d: Any) -> DemoItem:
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
    def from_wire(cls, d: dict) -> DemoUpload:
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
    def from_wire(cls, d: dict) -> DemoQuery:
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
    def from_wire(cls, d: dict) -> DemoReply:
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
    def from_wire(cls, d: dict) -> JointState:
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
    def from_wire(cls, d: dict) -> StreamStop:
        return cls()
