"""`skillbus worker`: stateless PyBullet UR5 roll-out workers on the bus.

    skillbus worker                                  # one process per core, router on this machine
    skillbus worker -n 4 --connect tcp/10.0.0.5:7447 # four processes, router elsewhere

A worker announces itself with a liveliness token, tells the learners how many roll-outs
it can take (a credit), and evaluates the jobs it is sent with the same roll-out function
as the in-process learner (a job with arms: on each of those arms of the task's ensemble,
answered in one result). It keeps nothing that matters: a cache of loaded simulators
and of tasks fetched by digest. Killing it at any moment loses no roll-out: the learner
sees its token vanish and sends its job to another worker.

`skillbus checker` runs the same loop as a run's trusted reference on another key space
(skillbus/check/<id> in, skillbus/reference/<run> out; skillbus_learner.checker): a
learner started with ``--checker ID`` takes its numeric class as the run's, so that
workers of that class, on machines unlike the learner's, can serve the run.

``-n N`` starts N worker processes with the spawn method (PyBullet does not survive a
fork); they stop when the parent stops or dies. With ``--ready-file PATH`` each process
tells the parent when it serves, and the parent writes PATH (skillbus.bus.ready) once all N
do: PATH means every one of them serves. It is removed while a crashed process's
replacement starts, and written again, with the new worker id, once it serves.
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing
import os
import queue
import signal
import socket
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import assert_never

from skillbus.bus.ready import ReadyFile, add_ready_file_arg
from skillbus.bus.rollout_messages import Credit, Job, TaskBlob
from skillbus.bus.rollout_wire import to_arms_message, to_message
from skillbus.bus.schema import LIMITS, MessageError
from skillbus.bus.transport import (
    LARGE_MESSAGE_BYTES,
    TransportConfig,
    add_transport_args,
    keys,
    open_session,
    put,
    release_memory,
    transport_from_args,
)
from skillbus.bus.wire import decode, encode
from skillbus.errors import UsageError
from skillbus.fpenv import describe as describe_float
from skillbus.fpenv import numeric_class
from skillbus.learn.rollout import Solver, check_finite, rollout
from skillbus.task.spec import Task, TaskError, parse_served_task

from .jobs import Drop, JobBook, Refuse, Replay, Roll

__all__ = ["WorkerConfig", "Role", "WORKER", "CHECKER", "add_arguments", "config_from_args", "run", "serve",
           "add_checker_arguments", "checker_config_from_args", "run_checker"]

log = logging.getLogger("skillbus.worker")

@dataclass(frozen=True)
class Role:
    """The key space a serving process uses: a worker's, or a checker's."""

    name: str
    token: Callable[[str], str]
    jobs: Callable[[str], str]
    results: Callable[[str], str]
    credit: Callable[[str], str]


WORKER = Role("worker", keys.worker, keys.job, keys.result, keys.credit)
CHECKER = Role("checker", keys.checker, keys.check, keys.reference, keys.checker_credit)


@dataclass(frozen=True)
class WorkerConfig:
    """A validated `skillbus worker` invocation.

    Attributes
    ----------
    transport : TransportConfig
    processes : int
        Worker processes to start (default: one per core).
    credit_interval : float
        Seconds between credits while idle, so a learner that starts later finds us.
    task_timeout : float
        Seconds to wait for a task file fetched by its digest.
    slots : int
        Roll-outs a worker process announces it runs or holds at once. A learner keeps
        ``slots + ceil(rtt / rollout)`` of its jobs in flight on it, so with 1 the next job
        already waits while one runs, which hides the round trip; 2 adds one more queued
        job, which leaves the batch's end less balanced (docs/benchmarks.md, 13.4).
    ready_file : Path or None
        Written once every worker process serves (skillbus.bus.ready), removed on exit.
    """

    transport: TransportConfig
    processes: int = 1
    credit_interval: float = 0.5
    task_timeout: float = 5.0
    log_level: str = "INFO"
    rerun_connect: str | None = None
    slots: int = 1
    ready_file: Path | None = None

    def __post_init__(self) -> None:
        if self.processes < 1:
            raise UsageError(f"-n is {self.processes}, expected at least 1 worker process")
        if not 1 <= self.slots <= 16:
            raise UsageError(f"--slots is {self.slots}, expected 1 to 16")
        if not self.credit_interval > 0:
            raise UsageError(f"--credit-interval is {self.credit_interval}, expected > 0 s")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-n", "--processes", type=int, default=os.cpu_count() or 1,
                        help="worker processes to start (default: one per core)")
    parser.add_argument("--credit-interval", type=float, default=0.5, help="seconds between idle credits")
    parser.add_argument("--slots", type=int, default=WorkerConfig.slots,
                        help="roll-outs a process announces it runs or holds at once (default 1: a learner still sends "
                             "the next one while one runs, slots + ceil(rtt / rollout) in flight)")
    parser.add_argument("--rerun-connect", metavar="URL", default=None,
                        help="log each roll-out's time to the run's recording in this Rerun viewer")
    add_ready_file_arg(parser, "every worker process serves (its job subscriber and liveliness token declared; "
                               "with -n N, all N: the file lists their worker ids)")
    add_transport_args(parser)


def config_from_args(args: argparse.Namespace) -> WorkerConfig:
    return WorkerConfig(transport=transport_from_args(args), processes=args.processes,
                        credit_interval=args.credit_interval, log_level=args.log_level.upper(),
                        rerun_connect=args.rerun_connect, slots=args.slots, ready_file=args.ready_file)


def new_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40]
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class _Worker:
    def __init__(self, cfg: WorkerConfig, worker_id: str, stop: threading.Event,
                 on_ready: Callable[[str], None] | None = None, role: Role = WORKER,
                 solver: Solver = rollout) -> None:
        self.cfg = cfg
        self.role = role
        self.solver = solver
        self.worker_id = worker_id
        self.stop = stop
        self.on_ready = on_ready
        self.tasks: OrderedDict[str, Task] = OrderedDict()
        self.book = JobBook(worker_id)  # the rules of its jobs (skillbus_worker.jobs)
        self.viz = None
        if cfg.rerun_connect:
            from skillbus.runs.viz import WorkerLogger

            self.viz = WorkerLogger(cfg.rerun_connect, worker_id)

    # ------------------------------------------------------------------ serving
    def serve(self) -> None:
        inbox: queue.Queue = queue.Queue()
        self.numeric_class = numeric_class()  # announced in every credit (skillbus.fpenv)
        self._credited = -math.inf  # when the last credit was put (time.monotonic())
        # Each job is stamped with its arrival, for the time it waits here (Result.held_seconds);
        # Zenoh's thread only enqueues, this thread handles (blocking on the queue).
        try:
            with (open_session(self.cfg.transport) as session,
                  session.liveliness().declare_token(self.role.token(self.worker_id)),
                  session.declare_subscriber(
                      self.role.jobs(self.worker_id),
                      lambda sample: inbox.put_nowait((time.perf_counter(), sample.payload.to_bytes())))):
                self.session = session
                log.info("%s %s serving (pid %d), numeric class %s", self.role.name, self.worker_id, os.getpid(),
                         self.numeric_class)
                if self.on_ready is not None:
                    self.on_ready(self.worker_id)
                fp = describe_float()
                if not fp["pinned"]:  # only runs of its class use it (skillbus.bus.dispatch, rule 10)
                    log.warning("floating point not pinned (%s): this %s serves only runs of its numeric class",
                                fp["note"], self.role.name)
                self._credit(inbox)
                while not self.stop.is_set():
                    try:
                        arrived, data = inbox.get(timeout=self.cfg.credit_interval)
                    except queue.Empty:
                        self._credit(inbox)
                        continue
                    self._handle(data, backlog=inbox.qsize(), arrived=arrived)
                    if len(data) >= LARGE_MESSAGE_BYTES:  # no ordinary job is: a flood, or an attack
                        del data
                        release_memory()
                    if time.monotonic() - self._credited >= self.cfg.credit_interval:
                        # While busy, a credit every interval rather than after every job: the
                        # learners count their own jobs in flight, so a credit after each job told
                        # them nothing new and cost a message through the router per job.
                        self._credit(inbox)
        finally:
            if self.viz is not None:
                self.viz.close()
            log.info("worker %s stopped after %d roll-outs (%d errors)", self.worker_id, self.served, self.errors)

    def _credit(self, inbox: queue.Queue) -> None:
        # Capacity and load; the learners count their own jobs in flight (skillbus.bus.dispatch).
        credit = Credit(self.worker_id, self.cfg.slots, inbox.qsize(), self.served, self.numeric_class)
        put(self.session, self.role.credit(self.worker_id), encode(credit))
        self._credited = time.monotonic()

    @property
    def served(self) -> int:
        return self.book.served

    @property
    def errors(self) -> int:
        return self.book.errors

    @property
    def duplicates(self) -> int:
        return self.book.duplicates

    def _handle(self, data: bytes, backlog: int = 0, arrived: float | None = None) -> None:
        """One job message: the book decides (skillbus_worker.jobs), this does the I/O."""
        action = self.book.receive(data, backlog)
        match action:
            case Drop(error):
                log.error("%s", error)
                return
            case Refuse(_, run_id, error, payload):
                log.error("refused job %s/%d/%d/%d: %s", *action.job_id, error)
                put(self.session, self.role.results(run_id), payload)
                return
            case Replay(job_id, run_id, payload):
                log.info("job %s/%d/%d/%d answered before; sending the same result", *job_id)
                put(self.session, self.role.results(run_id), payload)
                return
            case Roll(job):
                self._roll(job, arrived)
            case _:
                assert_never(action)

    def _roll(self, job: Job, arrived: float | None) -> None:
        try:
            task = self._task(job.task_digest)
            n_arms = len(task.arms)
            wrong = self.book.check(job, task.n_weights, task.name, n_arms)
            if wrong is not None:
                raise MessageError(wrong)
            log.debug("start %s/%d/%d/%d", job.run_id, job.batch, job.index, job.attempt)
            started = time.perf_counter()
            held = 0.0 if arrived is None else max(0.0, started - arrived)
            # A job with arms: the same roll-out on each of those arms of the task's ensemble.
            ensemble = task.arms if job.arms else ()
            rolled = [self.solver(task.on_arm(ensemble[i]), job.weights, keep_execution=job.keep_execution)
                      for i in job.arms] or [self.solver(task, job.weights, keep_execution=job.keep_execution)]
            elapsed = time.perf_counter() - started
            for i, r in enumerate(rolled):
                try:
                    check_finite(r)
                except ValueError as exc:
                    raise ValueError(f"arm {job.arms[i]}: {exc}" if job.arms else str(exc)) from None
        except (MessageError, TaskError, ValueError, RuntimeError) as exc:
            log.error("job %s/%d/%d failed: %s", job.run_id, job.batch, job.index, exc)
            log.debug("traceback of the failed job %s/%d/%d:", job.run_id, job.batch, job.index, exc_info=True)
            put(self.session, self.role.results(job.run_id), self.book.error(job, str(exc)).payload)
            return
        if job.keep_execution and any(r.execution is None for r in rolled):  # rollout(keep_execution=True) keeps it
            raise RuntimeError(f"roll-out {job.run_id}/{job.batch}/{job.index} returned no execution")
        if job.arms:
            result = to_arms_message(job.arms, rolled, job.run_id, job.batch, job.index, job.attempt, self.worker_id,
                                     rollout_seconds=elapsed, held_seconds=held)
        else:
            result = to_message(rolled[0], job.run_id, job.batch, job.index, job.attempt, self.worker_id,
                                rollout_seconds=elapsed, held_seconds=held)
        put(self.session, self.role.results(job.run_id), self.book.answer(result))
        if self.viz is not None:
            self.viz.rollout(job.run_id, job.batch, elapsed)
        log.debug("done %s/%d/%d/%d in %.1f ms", job.run_id, job.batch, job.index, job.attempt, 1e3 * elapsed)

    def _task(self, digest: str) -> Task:
        """The task of ``digest``: from the cache, or fetched once from its learner."""
        task = self.tasks.get(digest)
        if task is not None:
            self.tasks.move_to_end(digest)
            return task
        blob = None
        for reply in self.session.get(keys.task(digest), timeout=self.cfg.task_timeout):
            if reply.ok is not None:
                try:
                    blob = decode(reply.ok.payload.to_bytes(), TaskBlob)
                    break
                except MessageError as exc:
                    log.error("bad task reply for %s: %s", digest[:12], exc)
        if blob is None:
            raise TaskError(f"unknown task {digest[:12]}: no learner answered {keys.task(digest)}")
        task = parse_served_task(blob.source, digest, blob.profile)
        steps = task.n_steps * task.sim.physics_substeps
        if task.n_steps > LIMITS.max_steps or steps > 4 * LIMITS.max_steps:
            raise TaskError(f"task {task.name} has {task.n_steps} control steps ({steps} physics steps), more than "
                            f"this worker accepts ({LIMITS.max_steps} and {4 * LIMITS.max_steps})")
        self.tasks[digest] = task
        while len(self.tasks) > 16:
            self.tasks.popitem(last=False)
        return task


def serve(cfg: WorkerConfig, worker_id: str | None = None, stop: threading.Event | None = None,
          on_ready: Callable[[str], None] | None = None, role: Role = WORKER) -> None:
    """Serve roll-outs in this process until ``stop`` is set (or SIGINT/SIGTERM);
    ``on_ready(worker_id)`` is called once it serves."""
    stop = stop or threading.Event()
    _Worker(cfg, worker_id or new_worker_id(), stop, on_ready, role).serve()


# ------------------------------------------------------------------ skillbus checker
def add_checker_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--id", dest="checker_id", default=None,
                        help="the checker's id, which learners name with --checker ID (default: host-pid-random)")
    parser.add_argument("--credit-interval", type=float, default=0.5, help="seconds between idle credits")
    add_ready_file_arg(parser, "the checker serves (its check subscriber and liveliness token declared)")
    add_transport_args(parser)


def checker_config_from_args(args: argparse.Namespace) -> tuple[WorkerConfig, str]:
    checker_id = args.checker_id or new_worker_id()
    if not all(c.isalnum() or c in "-_." for c in checker_id) or not 1 <= len(checker_id) <= 128:
        raise UsageError(f"--id is {checker_id!r}, expected 1-128 letters, digits, '-', '_' or '.'")
    cfg = WorkerConfig(transport=transport_from_args(args), processes=1, credit_interval=args.credit_interval,
                       log_level=args.log_level.upper(), slots=1, ready_file=args.ready_file)
    return cfg, checker_id


def run_checker(cfg: WorkerConfig, checker_id: str) -> int:
    """`skillbus checker`: one process answering the checks of the learners that name it."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    ready = ReadyFile(cfg.ready_file)
    try:
        serve(cfg, checker_id, stop=stop, role=CHECKER,
              on_ready=lambda cid: ready.write("checker", processes=1, workers=[{"id": cid, "pid": os.getpid()}]))
    finally:
        ready.remove()
    return 0


def _child(cfg: WorkerConfig, parent_pid: int, slot: int = 0, reports=None) -> None:
    from skillbus.commands import LOG_FORMAT

    logging.basicConfig(level=cfg.log_level, format=LOG_FORMAT)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def watch_parent() -> None:  # exit when orphaned: never leave workers behind
        while not stop.wait(0.5):
            if os.getppid() != parent_pid:
                stop.set()

    threading.Thread(target=watch_parent, daemon=True).start()

    def report(worker_id: str) -> None:  # to the parent, which writes the ready file
        if reports is not None:
            reports.put((slot, worker_id, os.getpid()))

    serve(cfg, stop=stop, on_ready=report)


def run(cfg: WorkerConfig) -> int:
    """Run ``cfg.processes`` workers; returns when they have all stopped."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    ready = ReadyFile(cfg.ready_file)
    if cfg.processes == 1:
        try:
            serve(cfg, stop=stop, on_ready=lambda wid: ready.write(
                "worker", processes=1, workers=[{"id": wid, "pid": os.getpid()}]))
        finally:
            ready.remove()
        return 0
    ctx = multiprocessing.get_context("spawn")
    # Each child reports (slot, worker id, pid) once it serves; None: no ready file, no reports.
    reports = ctx.Queue() if cfg.ready_file is not None else None
    serving: dict[int, dict] = {}  # slot -> {"id", "pid"} of the children that serve

    def start_child(slot: int):
        child = ctx.Process(target=_child, args=(cfg, os.getpid(), slot, reports), daemon=False)
        child.start()
        return child

    children = [start_child(i) for i in range(cfg.processes)]
    log.info("started %d worker processes: %s", len(children), ", ".join(str(c.pid) for c in children))
    try:
        # Polled faster while the ready file waits for a child's report.
        while not stop.wait(0.5 if reports is None or len(serving) == len(children) else 0.05):
            changed = False
            while reports is not None:
                try:
                    slot, worker_id, pid = reports.get_nowait()
                except queue.Empty:
                    break
                if children[slot].pid == pid:  # not the late report of a replaced process
                    serving[slot] = {"id": worker_id, "pid": pid}
                    changed = True
            for i, c in enumerate(children):
                if not c.is_alive():  # a crashed worker is replaced; its jobs are re-dispatched
                    log.warning("worker process %s exited with %s; starting a new one", c.pid, c.exitcode)
                    if serving.pop(i, None) is not None:
                        ready.remove()  # until its replacement serves
                    children[i] = start_child(i)
            if changed and len(serving) == len(children):
                ready.write("worker", processes=len(children), workers=[serving[i] for i in sorted(serving)])
    finally:
        ready.remove()
        for c in children:
            if c.is_alive():
                c.terminate()
        deadline = time.monotonic() + 5.0
        for c in children:
            c.join(max(0.1, deadline - time.monotonic()))
            if c.is_alive():
                c.kill()
                c.join()
    return 0
