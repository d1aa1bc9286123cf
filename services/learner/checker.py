"""The learner's reference roll-outs for trust checks, in a process of their own.

The dispatcher checks a worker's result by rolling the same weights out where it is
trusted (skillbus.dispatch, rule 8). That roll-out used to run on a thread of the
learner's process, and a roll-out is a Python loop over PyBullet calls that holds the
GIL: while a check ran, every result and job the learner handled waited for the GIL
(Python hands it over every 5 ms), the workers' queues ran dry, and a 20-update run on
2 workers fell from 1.97x to 1.20x in-process (benchmarks/bus_learning.py, 2026-12-18).
So the checks run in a child process, started with the spawn method (PyBullet does not
survive fork) the first time one is needed, with its own simulator. The child inherits
the pinned floating point of the parent's environment (skillbus.fpenv) and parses the
task from the same source, so its roll-outs are the learner's own, bit for bit.

One check runs at a time, as the dispatcher asks for them; a thread of the learner waits
on the child's pipe (outside the GIL) and hands each answer to the evaluator's inbox.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import threading
from typing import Any

import skillbus  # noqa: F401  (pins the floating point before numpy loads, in the child too)
from skillbus.rollout import rollout, simulator
from skillbus.task import Task, TaskError, parse_served_task

__all__ = ["CHECKER_NICE", "ReferenceChecker"]

#: How much the checker process yields to workers on the learner's machine (os.nice).
#: A held result waits for its check at the end of a batch, when the workers wait for
#: the next one, so the check gets a core then; while the workers run it takes a small
#: share (about a tenth of a core at 10), not a third of the machine. The difference was
#: within this machine's noise in benchmarks/bus_learning.py (2026-12-18).
CHECKER_NICE = 10

log = logging.getLogger("skillbus.learner")


def _child(conn, source: str, profile: str | None, digest: str, nice: int = 0) -> None:
    """The child's loop: (batch, index, weights, keep) in, ("reference", batch, (index, result)) out."""
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:  # not allowed here: it runs at the learner's priority
            pass
    try:
        task = parse_served_task(source, digest, profile)
    except TaskError as exc:  # cannot happen unless parsing differs between processes
        conn.send(("check_failed", "-", f"the learner's checker: {exc}"))
        return
    simulator(task.sim)  # built now (about 0.6 s), not when the first check is waited for
    conn.send(("ready", "", None))
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):  # the learner is gone
            return
        if item is None:
            return
        batch, index, weights, keep = item
        try:
            r = rollout(task, weights, keep_execution=keep)
        except Exception as exc:  # a reference that fails is a bug: the learner fails the run with it
            conn.send(("check_failed", f"{batch}/{index}", f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("reference", str(batch), (index, r)))


class ReferenceChecker:
    """Roll-outs of ``task`` computed in a spawned child; answers go to ``inbox``.

    The child starts with :meth:`start` (or the first :meth:`check`) and builds its
    simulator at once, so that it is ready when the first result needs its check.

    Events put on the inbox, in the evaluator's ``(tag, key, payload)`` form:
    ``("reference", str(batch), (index, RolloutResult))`` and, if a reference fails or
    the child dies, ``("check_failed", "batch/index", message)``.
    """

    def __init__(self, task: Task, inbox: queue.Queue, nice: int = CHECKER_NICE) -> None:
        self.task = task
        self.inbox = inbox
        self.nice = nice
        self._requests: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._process: Any = None
        self._ready = threading.Event()
        self._settled = threading.Event()  # ready, or dead
        self._lock = threading.Lock()
        self._dead: str | None = None  # why the child is gone, once it is

    def check(self, batch: int, index: int, weights, keep: bool) -> None:
        """Ask for the reference roll-out of ``weights`` (answered on the inbox)."""
        self.start()
        with self._lock:
            if self._dead is None:
                self._requests.put((batch, index, weights, keep))
                return
        # The child is gone: say so again, never leave a check unanswered.
        self.inbox.put(("check_failed", f"{batch}/{index}", self._dead))

    def start(self) -> None:
        """Start the child (once)."""
        if self._thread is not None:
            return
        ctx = mp.get_context("spawn")
        ours, theirs = ctx.Pipe()
        self._process = ctx.Process(target=_child, name="skillbus-checker", daemon=True,
                                    args=(theirs, self.task.source, self.task.profile_override, self.task.digest(),
                                          self.nice))
        self._process.start()
        theirs.close()
        self._thread = threading.Thread(target=self._relay, args=(ours,), daemon=True)
        self._thread.start()

    def wait_ready(self, timeout: float) -> bool:
        """Start the child and wait until it can check (its simulator built); True if it can,
        False if it died first or ``timeout`` passed."""
        self.start()
        self._settled.wait(timeout)
        return self._ready.is_set()

    def _relay(self, conn) -> None:
        """Send one request, wait for its answer (the GIL is free meanwhile), repeat."""
        item = None
        try:
            hello = conn.recv()
            if hello[0] != "ready":  # ("check_failed", "-", why): the child could not start
                self._fail(None, hello[2])
                return
            self._ready.set()
            self._settled.set()
            while True:
                item = self._requests.get()
                if item is None:
                    conn.send(None)
                    return
                conn.send(item)
                self.inbox.put(conn.recv())
        except (EOFError, OSError) as exc:
            if item is not None or not self._ready.is_set():
                self._process.join(timeout=1.0)  # reaped, so that its exit code is known
                self._fail(item, f"the learner's checker process ended (exit code {self._process.exitcode}): "
                                 f"{type(exc).__name__}")
        finally:
            conn.close()

    def _fail(self, item, message: str) -> None:
        """The child is gone: fail the check in flight and every one asked for, now and later."""
        with self._lock:
            self._dead = message
            self._settled.set()
            pending = [] if item is None else [item]
            while True:
                try:
                    pending.append(self._requests.get_nowait())
                except queue.Empty:
                    break
        for request in pending:  # (none, if it died before any was asked: check() answers later ones)
            if request is not None:
                self.inbox.put(("check_failed", f"{request[0]}/{request[1]}", message))

    def close(self, timeout: float = 5.0) -> None:
        if self._thread is None:
            return
        self._requests.put(None)  # after the check in flight, if any: it ends a roll-out first
        self._thread.join(timeout=timeout)
        self._process.join(timeout=1.0)
        if self._process.is_alive():
            log.warning("the checker process did not stop; terminating it")
            self._process.terminate()
            self._process.join(timeout=timeout)
