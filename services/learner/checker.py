"""The run's reference roll-outs: trust checks, corroborated errors, and its numeric class.

The dispatcher checks a worker's result by rolling the same weights out where it is
trusted (skillbus.bus.dispatch, rules 7 and 8), and a run's numeric class is that checker's
(rule 10): only workers of that class get its jobs. Two checkers, one interface:

- :class:`ReferenceChecker`, the default: a child process of the learner. A roll-out is
  a Python loop over PyBullet calls that holds the GIL, so on a thread of the learner it
  starved the dispatch (a 20-update run on 2 workers fell from 1.97x to 1.20x in-process,
  docs/benchmarks.md). The child is started at its own module entry
  (``python -m skillbus_learner.checker``), never by multiprocessing's spawn, which
  re-imports the user's main module: a script that imported numpy before skillbus would
  then load numpy unpinned in the child too, and every honest worker would fail its
  checks. Its entry imports skillbus first, and it inherits the pinned environment
  (skillbus.fpenv sets it even in a learner that is itself past pinning). It parses the
  task from the same source, so its roll-outs are those of its class, bit for bit.
- :class:`RemoteChecker`: ``skillbus checker`` on a trusted machine of another class
  (an ARM server, a CPU without AVX2), reached over the bus: the run's class is then
  that machine's, and workers of that class can serve the run (docs/security.md).

Both answer on the evaluator's inbox with a :class:`CheckerHello` once the class is
known, a :class:`CheckerAnswer` for a check, and a :class:`CheckerFailure` when a
reference fails or the checker is gone (every check asked then and later fails: none is
left unanswered).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import skillbus  # noqa: F401  (pins the floating point before numpy loads: this is the child's entry too)

# isort: split

import numpy as np

from skillbus.bus.rollout_messages import Credit, Job, Result
from skillbus.bus.rollout_wire import arms_from_message, from_message
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import keys, put, subscribe_liveliness_to_queue, subscribe_to_queue
from skillbus.bus.wire import decode, encode
from skillbus.learn.rollout import MAX_SIMULATORS, check_finite, rollout, simulator
from skillbus.robot.model import N_JOINTS
from skillbus.task.spec import Task, TaskError, parse_served_task

__all__ = ["CHECKER_NICE", "reference_rollout", "ReferenceChecker", "RemoteChecker", "CheckerHello", "CheckerAnswer", "CheckerFailure",
           "CheckerEvent"]

#: How much the checker process yields to workers on the learner's machine (os.nice).
#: A held result waits for its check at the end of a batch, when the workers wait for
#: the next one, so the check gets a core then; while the workers run it takes a small
#: share (about a tenth of a core at 10), not a third of the machine. In
#: benchmarks/bus_learning.py the difference is within this machine's noise.
CHECKER_NICE = 10

log = logging.getLogger("skillbus.learner")


@dataclass(frozen=True)
class CheckerHello:
    """The checker is up: ``info`` is its skillbus.fpenv.describe() (its numeric class)."""

    info: dict


@dataclass(frozen=True)
class CheckerAnswer:
    """The reference roll-out of (batch, index): on ``arms`` of the task's ensemble (a
    tuple of their roll-outs) when the check named arms."""

    batch: int
    index: int
    result: Any
    arms: tuple[int, ...] = ()


@dataclass(frozen=True)
class CheckerFailure:
    """The reference of (batch, index) failed, or (batch None) the checker is gone."""

    batch: int | None
    index: int
    message: str


CheckerEvent = CheckerHello | CheckerAnswer | CheckerFailure


def _event(message: tuple, arms: tuple[int, ...] = ()) -> CheckerEvent:
    """The child's ``(tag, key, payload)`` on the pipe as an inbox event (``arms``: those of
    the check it answers)."""
    tag, key, payload = message
    if tag == "reference":
        return CheckerAnswer(key[0], key[1], payload, tuple(arms))
    return CheckerFailure(None if key is None else key[0], -1 if key is None else key[1], payload)


# ------------------------------------------------------------------ the child process
def _child_main(argv: list[str] | None = None) -> int:
    """``python -m skillbus_learner.checker --fd N``: the child's loop.

    In: ``(source, profile, digest, warm)`` once, then ``(batch, index, weights, keep,
    arms)`` per check (None: stop). Out: ``("hello", None, describe())`` once the task is
    parsed, ``("ready", None, None)`` once the simulators are built (the task's arm, or
    its ensemble's arms up to the simulator cache; at once unless ``warm``), then one ``("reference", (batch, index), result)`` or ``("check_failed",
    (batch, index), message)`` per check. With ``arms`` (a job with arms), the result is
    the tuple of the roll-outs on those arms of the task's ensemble, in their order.
    """
    parser = argparse.ArgumentParser(prog="python -m skillbus_learner.checker")
    parser.add_argument("--fd", type=int, required=True, help="the learner's end of a socket pair")
    parser.add_argument("--nice", type=int, default=0)
    args = parser.parse_args(argv)
    if args.nice > 0:
        with contextlib.suppress(OSError):  # not allowed here: it runs at the learner's priority
            os.nice(args.nice)
    conn = Connection(args.fd)
    try:
        source, profile, digest, warm = conn.recv()
    except (EOFError, OSError):
        return 0
    from skillbus.fpenv import describe

    try:
        task = parse_served_task(source, digest, profile)
    except TaskError as exc:  # cannot happen unless parsing differs between processes
        conn.send(("check_failed", None, f"the learner's checker: {exc}"))
        return 1
    conn.send(("hello", None, describe()))
    if warm:  # built now (about 0.1-0.6 s each), not when the first check is waited for
        for sim in (task.arms or (task.sim,))[:MAX_SIMULATORS]:  # an ensemble's jobs carry its arms
            simulator(sim)
        # And one roll-out: a process's first costs about 1 s more than the next ones (46 ms on
        # paper_5_1_robust's arms), which the first check would take from the workers' cores.
        still = np.repeat(np.asarray(task.skill.start, dtype=float), task.promp.n_basis)
        with contextlib.suppress(Exception):  # a warm-up only: a real check reports its own failure
            rollout(task.on_arm(task.arms[0]) if task.arms else task, still)
    conn.send(("ready", None, None))
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):  # the learner is gone
            return 0
        if item is None:
            return 0
        batch, index, weights, keep, arms = item
        try:
            r = reference_rollout(task, weights, keep, arms)
        except Exception as exc:  # the learner's own roll-out fails: the run fails with it
            conn.send(("check_failed", (batch, index), f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("reference", (batch, index), r))


def reference_rollout(task: Task, weights, keep: bool, arms: tuple[int, ...] = ()):
    """The roll-out a worker's answer to the job (``weights``, ``keep``, ``arms``) must equal:
    one RolloutResult, or with ``arms`` the tuple of the roll-outs on those arms of the task's
    ensemble. Raises as the worker answers with an error (docs/protocol.md): a cost that is
    not finite, arms the task does not have."""
    if not arms:
        r = rollout(task, weights, keep_execution=keep)
        check_finite(r)  # the worker's rule for an error result (docs/protocol.md)
        return r
    ensemble = task.arms
    if not ensemble or arms[-1] >= len(ensemble):
        raise ValueError(f"arms {list(arms)[:8]} of task {task.name}, whose ensemble has {len(ensemble)} arms")
    out = tuple(rollout(task.on_arm(ensemble[i]), weights, keep_execution=keep) for i in arms)
    for i, r in zip(arms, out, strict=True):
        try:
            check_finite(r)
        except ValueError as exc:
            raise ValueError(f"arm {i}: {exc}") from None
    return out


class _Checker:
    """What both checkers share: the class handshake, and failing every check once gone."""

    kind = ""

    def __init__(self, inbox: queue.Queue) -> None:
        self.inbox = inbox
        self.info: dict | None = None  # the checker's skillbus.fpenv.describe(), once known
        self._hello = threading.Event()
        self._ready = threading.Event()
        self._settled = threading.Event()  # ready, or dead
        self._lock = threading.Lock()
        self._dead: str | None = None  # why the checker is gone, once it is

    @property
    def numeric_class(self) -> str | None:
        return None if self.info is None else self.info.get("numeric_class")

    def start(self) -> None:
        raise NotImplementedError

    def wait_class(self, timeout: float) -> str | None:
        """Start the checker and wait until its numeric class is known (None: it died or
        ``timeout`` passed; :attr:`dead` says which)."""
        self.start()
        deadline = time.monotonic() + timeout
        while not self._hello.is_set() and self._dead is None and time.monotonic() < deadline:
            self._hello.wait(0.05)
        return self.numeric_class

    def wait_ready(self, timeout: float) -> bool:
        """Start the checker and wait until it can check; True if it can, False if it died
        first or ``timeout`` passed."""
        self.start()
        self._settled.wait(timeout)
        return self._ready.is_set()

    @property
    def dead(self) -> str | None:
        return self._dead

    def _set_hello(self, info: dict) -> None:
        self.info = info
        self._hello.set()
        self.inbox.put(CheckerHello(info))

    def _fail_all(self, message: str, pending: list[tuple[int, int]]) -> None:
        """The checker is gone: fail the checks in flight, now and later."""
        with self._lock:
            if self._dead is None:
                self._dead = message
            self._settled.set()
        for batch, index in pending:
            self.inbox.put(CheckerFailure(batch, index, message))


class ReferenceChecker(_Checker):
    """Roll-outs of ``task`` computed in a child process; answers go to ``inbox``.

    The child starts with :meth:`start` (or the first :meth:`check`, or
    :meth:`wait_class`); with ``warm`` it builds its simulator at once, so that it is
    ready by the time the first result needs its check. ``env``: variables set for the
    child (tests make a checker of another numeric class with it).
    """

    kind = "local"

    def __init__(self, task: Task, inbox: queue.Queue, nice: int = CHECKER_NICE, warm: bool = True,
                 env: dict[str, str] | None = None) -> None:
        super().__init__(inbox)
        self.task = task
        self.nice = nice
        self.warm = warm
        self.env = env or {}  # variables set for the child on top of this process's
        self._requests: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._process: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def check(self, batch: int, index: int, weights, keep: bool, arms: tuple[int, ...] = ()) -> None:
        """Ask for the reference roll-out of ``weights`` (on ``arms`` of the task's ensemble,
        if any; answered on the inbox)."""
        self.start()
        with self._lock:
            if self._dead is None:
                self._requests.put((batch, index, weights, keep, tuple(arms)))
                return
        # The child is gone: say so again, never leave a check unanswered.
        self.inbox.put(CheckerFailure(batch, index, self._dead))

    def start(self) -> None:
        """Start the child (once)."""
        if self._thread is not None:
            return
        ours, theirs = socket.socketpair()
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "skillbus_learner.checker", "--fd", str(theirs.fileno()),
                 "--nice", str(self.nice)],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env={**os.environ, **self.env})
        finally:
            theirs.close()
        conn = Connection(ours.detach())
        conn.send((self.task.source, self.task.profile_override, self.task.digest(), self.warm))
        self._thread = threading.Thread(target=self._relay, args=(conn,), name="skillbus-checker-relay", daemon=True)
        self._thread.start()

    def _exit_code(self) -> int | None:
        assert self._process is not None
        try:
            return self._process.wait(timeout=1.0)  # reaped, so that its exit code is known
        except subprocess.TimeoutExpired:
            return None

    def _relay(self, conn: Connection) -> None:
        """Send one request, wait for its answer (the GIL is free meanwhile), repeat."""
        item = None
        try:
            hello = conn.recv()
            if hello[0] != "hello":  # ("check_failed", None, why): the child could not start
                self._fail(None, hello[2])
                return
            self._set_hello(hello[2])
            conn.recv()  # ("ready", None, None): its simulator is built
            self._ready.set()
            self._settled.set()
            while True:
                item = self._requests.get()
                if item is None:
                    conn.send(None)
                    return
                conn.send(item)
                self.inbox.put(_event(conn.recv(), item[4]))
        except (EOFError, OSError) as exc:
            if item is not None or not self._ready.is_set():
                self._fail(item, f"the learner's checker process ended (exit code {self._exit_code()}): "
                                 f"{type(exc).__name__}")
        finally:
            conn.close()

    def _fail(self, item: Any, message: str) -> None:
        pending = [] if item is None else [(item[0], item[1])]
        with self._lock:
            self._dead = self._dead or message
            while True:
                try:
                    request = self._requests.get_nowait()
                except queue.Empty:
                    break
                if request is not None:
                    pending.append((request[0], request[1]))
        self._fail_all(message, pending)

    def close(self, timeout: float = 5.0) -> None:
        if self._thread is None or self._process is None:
            return
        self._requests.put(None)  # after the check in flight, if any: it ends a roll-out first
        self._thread.join(timeout=timeout)
        try:
            self._process.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            log.warning("the checker process did not stop; terminating it")
            self._process.terminate()
            try:
                self._process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()


class RemoteChecker(_Checker):
    """Checks by ``skillbus checker --id CHECKER_ID`` over the bus; answers go to ``inbox``.

    The checker announces its numeric class in its credits; each check is a job on
    ``skillbus/check/<id>``, answered as a result on ``skillbus/reference/<run_id>`` under
    the checker's id. Its answers are trusted as the learner's own: only the ``checker``
    identity of the ACL may put there (docs/security.md). If its token goes, or a check
    goes unanswered for ``check_timeout`` s, every check in flight and later fails.
    """

    kind = "remote"

    def __init__(self, session, checker_id: str, task: Task, run_id: str, inbox: queue.Queue,
                 check_timeout: float = 120.0) -> None:
        super().__init__(inbox)
        self.session = session
        self.checker_id = checker_id
        self.task = task
        self.run_id = run_id
        self.check_timeout = check_timeout
        self._events: queue.Queue = queue.Queue()
        self._pending: dict[tuple[int, int], tuple[int, float, bool, tuple[int, ...]]] = {}  # -> (attempt,
        # sent at, keep, arms)
        self._sequence = 0
        self._subs: list = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._subs = [
            subscribe_to_queue(self.session, keys.reference(self.run_id), self._events, "reference"),
            subscribe_to_queue(self.session, keys.checker_credit(self.checker_id), self._events, "credit"),
            subscribe_liveliness_to_queue(self.session, keys.checker(self.checker_id), self._events, "alive"),
        ]
        self._thread = threading.Thread(target=self._serve, name="skillbus-remote-checker", daemon=True)
        self._thread.start()

    def check(self, batch: int, index: int, weights, keep: bool, arms: tuple[int, ...] = ()) -> None:
        self.start()
        with self._lock:
            if self._dead is None:
                self._sequence += 1
                self._pending[(batch, index)] = (self._sequence, time.monotonic(), keep, tuple(arms))
                job = Job(self.run_id, batch, index, self._sequence, self.task.digest(), weights, keep, tuple(arms))
                put(self.session, keys.check(self.checker_id), encode(job))
                return
        self.inbox.put(CheckerFailure(batch, index, self._dead or "the checker is gone"))

    def _gone(self, message: str) -> None:
        with self._lock:
            pending = sorted(self._pending)
            self._pending.clear()
        self._fail_all(message, pending)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                tag, key, payload = self._events.get(timeout=0.5)
            except queue.Empty:
                tag = ""
            now = time.monotonic()
            with self._lock:
                late = [k for k, (_, sent, _, _) in self._pending.items() if now - sent > self.check_timeout]
            if late:
                self._gone(f"the run's checker {self.checker_id} did not answer a check within "
                           f"{self.check_timeout:g} s")
            if tag == "alive" and not payload and self._hello.is_set():
                self._gone(f"the run's checker {self.checker_id} is gone (its liveliness token went)")
            elif tag == "credit":
                try:
                    credit = decode(payload, Credit)
                except MessageError as exc:
                    log.warning("rejected a credit on %s: %s", key, exc)
                    continue
                if credit.worker_id == self.checker_id and credit.numeric_class and not self._hello.is_set():
                    self._set_hello({"numeric_class": credit.numeric_class, "checker": self.checker_id})
                    self._ready.set()
                    self._settled.set()
            elif tag == "reference":
                self._answer(payload)

    def _answer(self, payload: bytes) -> None:
        try:
            result = decode(payload, Result)
        except MessageError as exc:
            log.warning("rejected a reference on %s: %s", keys.reference(self.run_id), exc)
            return
        key = (result.batch, result.index)
        with self._lock:
            pending = self._pending.get(key)
            if pending is None or result.worker_id != self.checker_id or result.attempt != pending[0]:
                return  # not an answer to a check of ours (late, or not the checker's)
            del self._pending[key]
        if not result.ok:
            self.inbox.put(CheckerFailure(*key, f"the run's checker {self.checker_id}: {result.error}"))
            return
        keep, arms = pending[2], pending[3]
        outcomes = result.arms or (result,)  # each an ArmResult, or the result itself
        if (tuple(a.arm for a in result.arms) != arms
                or any(o.per_step.shape != (self.task.n_steps,)
                       or o.via_point_error.shape != (len(self.task.via_points), N_JOINTS)
                       or (keep and o.execution is None) for o in outcomes)):
            self.inbox.put(CheckerFailure(*key, f"the run's checker {self.checker_id} answered a malformed "
                                                f"result (arms {[a.arm for a in result.arms]}, expected "
                                                f"{list(arms)}; per_step {[o.per_step.shape for o in outcomes]})"))
            return
        self.inbox.put(CheckerAnswer(*key, arms_from_message(result) if arms else from_message(result), arms))

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout)
        for s in self._subs:
            s.undeclare()
        self._subs = []


if __name__ == "__main__":
    sys.exit(_child_main())
