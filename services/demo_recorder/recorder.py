"""`skillbus recorder`: the demonstration store as a service on the bus.

    skillbus recorder                               # data/demos.sqlite, router on this machine
    skillbus recorder --db /srv/skillbus/demos.sqlite --connect tcp/10.0.0.5:7447

It answers queries on skillbus/demos/{add,list,get,delete} and stores the uploads put on
skillbus/demos/ingest. Every upload is validated (skillbus.demos.check.check_demo) before
anything is stored, and stored in one transaction: all of its demonstrations or none.
SQLite is used from the service's main thread only; Zenoh's threads only enqueue.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import logging
import queue
import signal
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import zenoh

from skillbus.bus.demo_messages import DemoQuery, DemoReply, DemoUpload
from skillbus.bus.demo_wire import demo_from_raw, item_from_stored, raw_from_item
from skillbus.bus.ready import ReadyFile, add_ready_file_arg
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import (
    TransportConfig,
    add_transport_args,
    keys,
    open_session,
    transport_from_args,
)
from skillbus.bus.wire import decode, encode
from skillbus.demos.check import check_demo
from skillbus.demos.compare import compare_to_skill
from skillbus.demos.raw import DemoError
from skillbus.demos.store import DemoStore, StoreError

__all__ = ["RecorderConfig", "add_arguments", "config_from_args", "run"]

log = logging.getLogger("skillbus.recorder")
DEFAULT_DB = Path("data/demos.sqlite")


@dataclass(frozen=True)
class RecorderConfig:
    """A `skillbus recorder` invocation; ``insert_delay``: the store's fault injection for
    tests (skillbus.demos.store.DemoStore), 0 otherwise."""

    transport: TransportConfig
    db: Path = DEFAULT_DB
    insert_delay: float = 0.0
    ready_file: Path | None = None  # skillbus.bus.ready: written once it serves


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", type=Path, default=DEFAULT_DB, help=f"SQLite file (default {DEFAULT_DB})")
    # For tests only (a kill in the middle of an import), hence not in --help.
    parser.add_argument("--test-insert-delay", type=float, default=0.0, metavar="SECONDS", help=argparse.SUPPRESS)
    add_ready_file_arg(parser, "the recorder serves (its queryables and ingest subscriber declared)")
    add_transport_args(parser)


def config_from_args(args: argparse.Namespace) -> RecorderConfig:
    return RecorderConfig(transport=transport_from_args(args), db=args.db, insert_delay=args.test_insert_delay,
                          ready_file=args.ready_file)


#: check_demo's measurements stored in each demo's meta.
MEASURED = ("rate_hz", "n_lost")


class _Recorder:
    def __init__(self, store: DemoStore) -> None:
        self.store = store

    def upload(self, msg: DemoUpload) -> DemoReply:
        if not msg.demos:
            return DemoReply(ok=False, error="the upload holds no demonstration")
        raws, warnings = [], []
        # The skill's stored demos in radians, for the start/goal comparison only: they
        # were checked when they were stored and are not judged again.
        others = [demo_from_raw(d.raw) for d in self.store.list(msg.skill, with_samples=True)]
        for item in msg.demos:
            raw = raw_from_item(item)
            checked = check_demo(raw)  # DemoError: the whole upload is refused
            warn = list(checked.warnings) + compare_to_skill(checked.demo, others)
            # What was measured is stored with it: the rate (from the median step) and the lost samples.
            raw = replace(raw, meta={**raw.meta, **{k: checked.demo.meta[k] for k in MEASURED}})
            raws.append(raw)
            warnings.append(warn)
            others.append(checked.demo)
        log.debug("storing %d demonstration(s) of skill %s", len(raws), msg.skill)
        ids = self.store.add(msg.skill, raws, warnings, allow_duplicate=msg.allow_duplicate)
        log.info("stored %d demonstration(s) of skill %s: ids %s", len(ids), msg.skill, ids)
        # Every warning names its demo already ("demo 'rec_01.csv' ...").
        flat = [w if w.startswith(f"demo '{r.source}'") else f"{r.source}: {w}" for r, ws in zip(raws, warnings, strict=True)
                for w in ws]
        return DemoReply(ok=True, ids=tuple(ids), warnings=tuple(flat))

    def answer(self, key: str, payload: bytes | None) -> DemoReply:
        try:
            if key == keys.demos_add:
                return self.upload(decode(payload or b"", DemoUpload))
            query = decode(payload, DemoQuery) if payload else DemoQuery()
            if key == keys.demos_list:
                items = tuple(item_from_stored(d) for d in self.store.list(query.skill))
                return DemoReply(ok=True, demos=items, skills=self.store.skills())
            if key == keys.demos_get:
                found = self.store.get(query.ids) if query.ids else self.store.list(query.skill, with_samples=True)
                if not found:
                    return DemoReply(ok=False, error=f"no demonstrations of skill '{query.skill}'" if query.skill
                                     else "no demonstrations stored")
                return DemoReply(ok=True, demos=tuple(item_from_stored(d) for d in found))
            if key == keys.demos_delete:
                if not query.ids:
                    return DemoReply(ok=False, error="delete needs the ids of the demonstrations to delete")
                deleted = self.store.delete(query.ids)
                missing = [i for i in query.ids if i not in deleted]
                if missing:
                    return DemoReply(ok=False, ids=tuple(deleted), error=f"no demonstration with id {missing[0]}")
                return DemoReply(ok=True, ids=tuple(deleted))
            return DemoReply(ok=False, error=f"unknown recorder key {key}")
        except (MessageError, DemoError, StoreError) as exc:
            log.error("refused a request on %s: %s", key, exc)
            return DemoReply(ok=False, error=str(exc))


def _enqueue(inbox: queue.Queue, key: str, query: zenoh.Query) -> None:
    inbox.put((key, query))


def run(cfg: RecorderConfig, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    ready = ReadyFile(cfg.ready_file)
    store = DemoStore(cfg.db, insert_delay=cfg.insert_delay)
    recorder = _Recorder(store)
    # Zenoh's threads only enqueue (a query, to be answered here, or an upload's bytes);
    # this thread alone uses SQLite, blocking on the queue between requests.
    inbox: queue.Queue = queue.Queue()
    try:
        with contextlib.ExitStack() as declared:
            session = declared.enter_context(open_session(cfg.transport))
            for key in (keys.demos_add, keys.demos_list, keys.demos_get, keys.demos_delete):
                declared.enter_context(session.declare_queryable(key, functools.partial(_enqueue, inbox, key)))
            declared.enter_context(session.declare_subscriber(
                keys.demos_ingest, lambda sample: inbox.put((keys.demos_ingest, sample.payload.to_bytes()))))
            log.info("recorder serving %s (%d demonstrations, schema %d)", cfg.db, store.count(), store.schema_version)
            print(f"skillbus recorder serving {cfg.db}", flush=True)
            ready.write("recorder", db=str(cfg.db), demonstrations=store.count(), schema=store.schema_version)
            while not stop.is_set():
                try:
                    key, item = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                if key == keys.demos_ingest:
                    reply = recorder.answer(keys.demos_add, item)
                    if not reply.ok:
                        log.error("refused an upload on %s: %s", keys.demos_ingest, reply.error)
                    continue
                with item:  # the query: its replies go out when it is dropped, at the end of the block
                    try:
                        payload = item.payload.to_bytes() if item.payload is not None else None
                        item.reply(key, encode(recorder.answer(key, payload)))
                    except Exception as exc:  # one bad request must not end the service
                        log.error("failed to answer %s: %s", key, exc)
    finally:
        ready.remove()
        store.close()
        log.info("recorder stopped")
    return 0
