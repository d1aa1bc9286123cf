"""Demonstration data between its shapes: the one module that converts, field by field.

The shapes
----------
:class:`~skillbus.demos.raw.RawDemo`
    As recorded: time stamps and joint positions in the recording's units, ``fmt``,
    ``meta`` (the text readers' ``lines``: one file line per sample).
:class:`~skillbus.demos.store.StoredDemo`
    A row of the store: a RawDemo (its ``meta`` as stored, without ``lines``) with
    ``id``, ``skill``, ``created``, ``warnings``, ``n_samples`` and ``duration``.
:class:`~skillbus.bus.demo_messages.DemoItem`
    The wire form (docs/protocol.md, "Demonstration messages"): the RawDemo's fields,
    ``meta`` as JSON text (``lines`` compacted to ``line_runs``), and the StoredDemo's.
:class:`~skillbus.demos.formats.Demonstration`
    What is learned from: radians, time from 0.

The conversions
---------------
:func:`item_from_raw`
    RawDemo -> DemoItem: the client's uploads.
:func:`raw_from_item`
    DemoItem -> RawDemo: the recorder (uploads); the client (show, export,
    fetch_skill_demos).
:func:`item_from_stored`
    StoredDemo -> DemoItem: the recorder's list and get replies.
:func:`demo_from_raw`
    RawDemo -> Demonstration, unchecked: the recorder's stored demos (checked when they
    were stored), for comparing a new demo with them.
:func:`raw_from_demo`
    Demonstration -> RawDemo: ``skillbus demos simulate``.

Validating a recording and converting it for learning is
:func:`skillbus.demos.check.check_demo` (its ``.demo``); this module does not judge samples.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np

from skillbus.bus.demo_messages import DemoItem
from skillbus.demos.formats import Demonstration
from skillbus.demos.raw import DemoError, RawDemo, line_runs, lines_from_runs, to_radians

if TYPE_CHECKING:  # the store (SQLite) is not needed to convert its rows
    from skillbus.demos.store import StoredDemo

__all__ = ["item_from_raw", "raw_from_item", "item_from_stored", "demo_from_raw", "raw_from_demo",
           "LEGACY_META_KEYS"]

#: meta_json keys a stored item also carries, as copies of its n_samples and duration
#: fields: what clients older than those fields read (`skillbus demos list`).
LEGACY_META_KEYS = ("n_samples", "duration")


def item_from_raw(raw: RawDemo) -> DemoItem:
    """The wire item of a recording (an upload): ``id`` 0, no skill, created or warnings.

    ``meta["lines"]`` (one file line per sample) travels as ``line_runs``
    (``[[first, count], ...]``, skillbus.demos.raw.line_runs), so that the recorder's
    warnings name file lines; the other meta entries as they are (JSON, ``str()`` for
    what JSON cannot hold). ``n_samples`` and ``duration`` are those of ``raw.t``.
    """
    meta: dict[str, Any] = {k: v for k, v in raw.meta.items() if k != "lines"}
    if raw.meta.get("lines") is not None:
        meta["line_runs"] = line_runs(raw.meta["lines"])
    return DemoItem(source=raw.source, fmt=raw.fmt, units=raw.units, t=raw.t, q=raw.q,
                    meta_json=json.dumps(meta, default=str))


def raw_from_item(item: DemoItem) -> RawDemo:
    """The recording an item carries (uploaded, or sent by the recorder with its samples).

    ``line_runs`` in its meta becomes ``meta["lines"]`` again when it covers exactly
    the item's samples (and is dropped otherwise). The item's store fields (id, skill,
    created, warnings, n_samples, duration) are not part of a RawDemo.

    Raises
    ------
    DemoError
        ``meta_json`` is not the text of a JSON object, or the samples are not a
        RawDemo's (shapes, units, fmt).
    """
    try:
        meta = json.loads(item.meta_json)
    except ValueError as exc:
        raise DemoError(f"demo '{item.source}': meta_json is not JSON ({exc})") from None
    except RecursionError:  # e.g. 10,000 nested lists: within the 64 KiB limit, too deep to parse
        raise DemoError(f"demo '{item.source}': meta_json is nested too deeply, expected a flat JSON object "
                        "of provenance (source, seed, ...)") from None
    if not isinstance(meta, dict):
        raise DemoError(f"demo '{item.source}': meta_json must be a JSON object")
    if "line_runs" in meta:
        lines = lines_from_runs(meta.pop("line_runs"), int(np.asarray(item.t).shape[0]))
        if lines is not None:
            meta["lines"] = lines
    return RawDemo(t=item.t, q=item.q, units=item.units, source=item.source, fmt=item.fmt, meta=meta)


def item_from_stored(stored: StoredDemo) -> DemoItem:
    """The wire item of a stored demo (with its samples, or none when listed).

    ``n_samples`` and ``duration`` are the store's, and are copied into meta_json too
    (:data:`LEGACY_META_KEYS`): clients older than those fields read them there, and an
    exported JSON file keeps them in its meta as it always has.
    """
    raw = stored.raw
    meta = {**raw.meta, "n_samples": stored.n_samples, "duration": stored.duration}
    return DemoItem(source=raw.source, fmt=raw.fmt, units=raw.units, t=raw.t, q=raw.q,
                    meta_json=json.dumps(meta, default=str), id=stored.id, skill=stored.skill,
                    created=stored.created, warnings=stored.warnings,
                    n_samples=stored.n_samples, duration=stored.duration)


def demo_from_raw(raw: RawDemo) -> Demonstration:
    """A recording in radians (skillbus.demos.raw.to_radians) with time from its first sample.

    Unchecked, and nothing dropped: for demos that passed check_demo when they were
    stored. A new recording is converted by check_demo (``check_demo(raw).demo``), which
    also drops repeated time stamps.

    Raises
    ------
    DemoError
        ``raw`` has no samples (a stored demo listed without them).
    """
    if raw.n_samples == 0:
        raise DemoError(f"demo '{raw.source}' has no samples to learn from")
    return Demonstration(t=raw.t - raw.t[0], q=to_radians(raw), source=raw.source)


def raw_from_demo(demo: Demonstration, source: str, fmt: str, meta: dict | None = None) -> RawDemo:
    """A Demonstration as a recording (radians, its times), e.g. a simulated one to upload."""
    return RawDemo(t=demo.t, q=demo.q, units="rad", source=source, fmt=fmt, meta=dict(meta or {}))
