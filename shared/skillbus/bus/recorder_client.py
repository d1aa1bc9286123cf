"""Requests to the demonstration recorder over the bus (`skillbus demos`, and a learner's
`--demos recorder`): the queries of docs/protocol.md's demonstration messages."""

from __future__ import annotations

import builtins
from collections.abc import Sequence

from skillbus.bus.demo_messages import DemoItem, DemoQuery, DemoReply, DemoUpload
from skillbus.bus.demo_wire import item_from_raw, raw_from_item
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import keys
from skillbus.bus.wire import decode, encode
from skillbus.demos.check import check_demo
from skillbus.demos.formats import Demonstration
from skillbus.demos.raw import RawDemo
from skillbus.errors import SkillbusError

__all__ = ["RecorderClient", "RecorderError", "fetch_skill_demos"]


class RecorderError(SkillbusError, RuntimeError):
    """The recorder refused a request or did not answer."""


class RecorderClient:
    """Requests to the recorder over a Zenoh session."""

    def __init__(self, session, timeout: float = 30.0) -> None:
        self.session = session
        self.timeout = timeout

    def _ask(self, key: str, msg) -> DemoReply:
        for reply in self.session.get(key, payload=encode(msg), timeout=self.timeout):
            if reply.ok is None:
                continue
            try:
                answer = decode(reply.ok.payload.to_bytes(), DemoReply)
            except MessageError as exc:
                raise RecorderError(f"the recorder's reply on {key} is malformed: {exc}") from None
            if not answer.ok:
                raise RecorderError(answer.error)
            return answer
        raise RecorderError(f"no recorder answered on {key} within {self.timeout:.0f} s; start one with `skillbus recorder`")

    def upload(self, skill: str, raws: Sequence[RawDemo], allow_duplicate: bool = False) -> DemoReply:
        return self._ask(keys.demos_add, DemoUpload(skill, tuple(item_from_raw(r) for r in raws), allow_duplicate))

    def list(self, skill: str = "") -> DemoReply:
        return self._ask(keys.demos_list, DemoQuery(skill=skill))

    # builtins.list: within the class, ``list`` is the method above.
    def get(self, ids: Sequence[int] = (), skill: str = "") -> builtins.list[DemoItem]:
        return list(self._ask(keys.demos_get, DemoQuery(skill=skill, ids=tuple(ids))).demos)

    def delete(self, ids: Sequence[int]) -> DemoReply:
        return self._ask(keys.demos_delete, DemoQuery(ids=tuple(ids)))


def fetch_skill_demos(session, skill: str) -> list[Demonstration]:
    """The skill's demonstrations from the recorder, checked, in radians, time from 0."""
    items = RecorderClient(session).get(skill=skill)
    return [check_demo(raw_from_item(item)).demo for item in items]
