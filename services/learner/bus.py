"""The learner's side of the rollout service: a batch of weights out, results back.

:class:`BusEvaluator` implements the loop's Evaluator over Zenoh as a thin adapter of
the sans-I/O dispatcher (skillbus.bus.dispatch, whose docstring lists every rule: credits,
liveliness, windows, placement, deadlines, backup tasks, acceptance, trust). The adapter
only translates: Zenoh messages into the dispatcher's events, its actions into puts
(``Send``), the learner's own reference roll-outs (``Verify``, in a child process or a
remote `skillbus checker`: skillbus_learner.checker) and errors (``Fail``), and logs the
quarantines. The run's numeric class is its checker's (rule 10): workers of other
classes are named, once, and get nothing; with none of its class alive, the run fails
within ``incompatible_timeout`` naming the classes it sees. What it rejects is logged
with counts, at most a few lines a kind every ``LOG_EVERY`` s, and blames only the id a
message claims, never a worker it cannot know sent it.

The results are put back in index order, so the learner sees exactly what the
in-process evaluator gives: the same weights, bit for bit, whatever ran where. A task with
``[uncertainty]`` sends each candidate as jobs of arms (skillbus.bus.dispatch.arm_chunks:
several per candidate when there are fewer candidates than workers, one otherwise), and
its per-arm results, put in ``Task.arms`` order, are combined as in process
(skillbus.learn.ensemble.combine).
"""

from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import assert_never

import numpy as np

from skillbus.bus.dispatch import (
    Action,
    ArmShape,
    CreditIn,
    DispatchConfig,
    Dispatcher,
    Event,
    Fail,
    Garbage,
    Incompatible,
    PartialReferenceIn,
    Quarantine,
    Redispatched,
    ReferenceFailed,
    ReferenceIn,
    Rejected,
    ResultIn,
    RunShape,
    Send,
    Spoofed,
    Tick,
    Verify,
    WorkerDown,
    WorkerUp,
    arm_chunks,
)
from skillbus.bus.rollout_messages import Credit, Job, Result, Status, TaskBlob
from skillbus.bus.rollout_wire import arms_from_message, from_message
from skillbus.bus.schema import LIMITS, MessageError
from skillbus.bus.transport import keys, put, serve_queries, subscribe, subscribe_liveliness
from skillbus.bus.wire import decode, encode
from skillbus.errors import SkillbusError, UsageError
from skillbus.fpenv import numeric_class as own_numeric_class
from skillbus.learn.loop import keep_flags
from skillbus.learn.rollout import RolloutResult, arms_fingerprint, arms_fingerprint_of, fingerprint
from skillbus.robot.model import N_JOINTS
from skillbus.task.spec import Task

from .checker import CheckerAnswer, CheckerFailure, CheckerHello, ReferenceChecker, RemoteChecker

__all__ = ["BusConfig", "BusEvaluator", "NoWorkersError", "IncompatibleWorkersError", "RolloutFailedError",
           "fingerprint"]

log = logging.getLogger("skillbus.learner")


@dataclass(frozen=True)
class _Sample:
    """A put on a key the learner subscribes to: ``what`` result or credit."""

    what: str
    key: str
    payload: bytes


@dataclass(frozen=True)
class _Token:
    """A worker's liveliness token came (alive) or went."""

    key: str
    alive: bool


#: What the evaluator's inbox holds: Zenoh's samples and the checker's answers.
_Item = _Sample | _Token | CheckerHello | CheckerAnswer | CheckerFailure


class NoWorkersError(SkillbusError, RuntimeError):
    """No rollout worker was alive for longer than the configured time."""


class IncompatibleWorkersError(NoWorkersError):
    """Workers are alive, but none of the run's numeric class."""


class RolloutFailedError(SkillbusError, RuntimeError):
    """A roll-out failed on every attempt."""


#: Seconds between the summary lines of a rejected kind of message (after its first few).
LOG_EVERY = 10.0
#: Lines of one kind logged in full before the counting starts.
LOG_FIRST = 3
#: Seconds a batch waits, quietly, for the classes of live workers that sent no credit yet.
ANNOUNCE_WAIT = 2.0
#: Seconds without a dispatch pass after which the evaluate loop runs one for time alone
#: (backups, stale jobs); the loop wakes at least this often while a batch runs.
TICK_INTERVAL = 0.2


class _Tally:
    """Log a kind of event in full a few times, then as counts every LOG_EVERY s: a flood
    of garbage costs a few log lines, not a line per message."""

    def __init__(self, logger: logging.Logger, clock=time.monotonic) -> None:
        self.log = logger
        self.clock = clock
        self.seen: dict[str, int] = {}
        self.unsaid: dict[str, int] = {}
        self.said_at: dict[str, float] = {}

    def __call__(self, kind: str, level: int, msg: str, *args) -> None:
        n = self.seen[kind] = self.seen.get(kind, 0) + 1
        if n <= LOG_FIRST:
            self.log.log(level, msg + (" (more of these are counted, not logged)" if n == LOG_FIRST else ""), *args)
            self.said_at[kind] = self.clock()
            return
        self.unsaid[kind] = self.unsaid.get(kind, 0) + 1
        self.flush(level, kind)

    def flush(self, level: int = logging.WARNING, only: str | None = None, force: bool = False) -> None:
        now = self.clock()
        for kind in [only] if only is not None else list(self.unsaid):
            count = self.unsaid.get(kind, 0)
            if count and (force or now - self.said_at.get(kind, 0.0) >= LOG_EVERY):
                self.log.log(level, "%d more: %s (%d in all)", count, kind, self.seen[kind])
                self.unsaid[kind] = 0
                self.said_at[kind] = now


@dataclass(frozen=True)
class BusConfig:
    """Timeouts and trust of the distributed evaluator.

    Attributes
    ----------
    rollout_timeout : float
        Floor (s) of the deadline after which a dispatched roll-out is sent again
        (the deadline grows with the worker's measured round trip and queue).
    no_worker_timeout : float
        Seconds to wait for a usable worker before failing.
    max_attempts : int
        Error results tolerated for one roll-out before the run fails.
    status_interval : float
        Seconds between status messages while a batch is running.
    verify_first, verify_rate : int, float
        Trust by determinism: each worker's first results checked, then this share
        (skillbus.bus.dispatch.DispatchConfig).
    verify_arms : int
        Arms of a job with arms that a spot check re-runs (0: every arm; the first checks
        of a worker always re-run every arm).
    backup_tasks : bool
        Idle workers duplicate the slowest outstanding roll-outs of a batch.
    checker : str or None
        The id of a `skillbus checker` whose numeric class becomes the run's (a mixed
        fleet: workers on machines of another kind than the learner's); None: a checker
        process on this machine.
    incompatible_timeout : float
        Seconds a run waits, with workers alive but none of its class, before it fails
        naming their classes.
    checker_timeout : float
        Seconds to wait for the checker's numeric class before the first batch.
    """

    rollout_timeout: float = 10.0
    no_worker_timeout: float = 60.0
    max_attempts: int = 5
    status_interval: float = 1.0
    verify_first: int = 1
    verify_rate: float = 0.05
    verify_arms: int = 1
    backup_tasks: bool = True
    checker: str | None = None
    incompatible_timeout: float = 3.0
    checker_timeout: float = 30.0

    def __post_init__(self) -> None:
        for name in ("rollout_timeout", "no_worker_timeout", "status_interval", "incompatible_timeout",
                     "checker_timeout"):
            if not getattr(self, name) > 0:
                raise UsageError(f"{name} is {getattr(self, name)}, expected > 0 s")
        if self.max_attempts < 1:
            raise UsageError(f"max_attempts is {self.max_attempts}, expected >= 1")
        self.dispatch()  # validates the rest

    @property
    def checks(self) -> bool:
        """Whether any result is checked (then the learner runs a checker process)."""
        return self.verify_first > 0 or self.verify_rate > 0

    def dispatch(self, seed: int = 0) -> DispatchConfig:
        return DispatchConfig(rollout_timeout=self.rollout_timeout, max_attempts=self.max_attempts,
                              verify_first=self.verify_first, verify_rate=self.verify_rate,
                              verify_arms=self.verify_arms, backup_tasks=self.backup_tasks, corroborate_errors=True,
                              seed=seed)


class BusEvaluator:
    """Evaluate batches on the rollout workers of the bus.

    Parameters
    ----------
    session : zenoh.Session
    run_id : str
    task : Task
        Served to workers by its digest.
    config : BusConfig
    status : Status
        Template of this run's status messages.
    """

    def __init__(self, session, run_id: str, task: Task, config: BusConfig, status: Status) -> None:
        self.session = session
        self.run_id = run_id
        self.task = task
        self.config = config
        self.status = status
        self.inbox: queue.Queue = queue.Queue()
        # Which results are spot-checked is keyed by a secret of this evaluator: derived from
        # the run id (which every job carries), a worker could tell which of its answers
        # will be checked and lie only in the others. Which ones are checked never changes
        # a learned weight, so the secret costs no determinism.
        self.dispatcher = Dispatcher(config.dispatch(secrets.randbits(64)),
                                     RunShape(run_id, task.n_steps, len(task.via_points), N_JOINTS))
        # Batch numbers start from the clock (microseconds): a learner resumed on the same
        # run id never mistakes a result meant for its killed predecessor for one of its own.
        self.batch = time.time_ns() // 1000
        self.rollouts_done = 0
        self._started = time.monotonic()
        self._last_status = 0.0
        self._task_blob = encode(TaskBlob(task.digest(), task.source, task.profile_override))
        self._weights = np.zeros((0, 0))
        self._keep: list[bool] = []
        self._jobs: list[tuple[int, tuple[int, ...]]] = []  # the batch's jobs: (candidate, arms)
        self._tally = _Tally(log)
        self._told: dict[str, str] = {}  # workers of another class, logged once: id -> class
        # The run's reference: its numeric class, its trust checks and the corroboration of
        # error results (Verify). A child process here (on a thread it held the GIL and
        # starved the dispatch), or a remote checker; started now so that it is ready by the
        # time the first results come back.
        self._checker: ReferenceChecker | RemoteChecker
        if config.checker:
            self._checker = RemoteChecker(session, config.checker, task, run_id, self.inbox)
        else:
            self._checker = ReferenceChecker(task, self.inbox, warm=config.checks)
        self._checker.start()
        # Workers alive now. Asked before the liveliness subscriber is declared: once it
        # is, zenoh 1.10 answers this session's liveliness queries with nothing.
        now = time.monotonic()
        for reply in session.liveliness().get(keys.workers, timeout=1.0):
            if reply.ok is not None:
                self.dispatcher.handle(WorkerUp(keys.last(str(reply.ok.key_expr))), now)
        inbox = self.inbox
        self._subs = [
            subscribe(session, keys.result(run_id), lambda key, payload: inbox.put(_Sample("result", key, payload))),
            subscribe(session, keys.credits, lambda key, payload: inbox.put(_Sample("credit", key, payload))),
            subscribe_liveliness(session, keys.workers, lambda key, alive: inbox.put(_Token(key, alive))),
        ]
        served = [
            (keys.task(task.digest()), lambda: self._task_blob),
            (keys.status(run_id), lambda: encode(self.status)),
        ]
        self._queryables = [session.declare_queryable(key) for key, _ in served]
        self._threads = [
            threading.Thread(target=serve_queries, args=(q, key, answer), daemon=True)
            for q, (key, answer) in zip(self._queryables, served, strict=True)
        ]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------ counters
    @property
    def alive(self) -> list[str]:
        return self.dispatcher.usable()

    @property
    def quarantined(self) -> list[dict]:
        """Workers quarantined for this run, with the evidence (for run.json)."""
        return list(self.dispatcher.quarantined)

    @property
    def spoofed(self) -> list[dict]:
        """Evidence of sessions that answered under another worker's id (for run.json)."""
        return list(self.dispatcher.spoofed)

    @property
    def workers(self) -> list[str]:
        """Every worker id that took part (alive, gone or quarantined)."""
        return sorted(self.dispatcher.workers)

    @property
    def results_by_worker(self) -> dict[str, int]:
        """Valid results each worker returned for this run (for run.json)."""
        return {w: s.results for w, s in sorted(self.dispatcher.workers.items())}

    @property
    def numeric_class(self) -> str | None:
        """The run's numeric class: its checker's (None until it is known)."""
        return self.dispatcher.run_class

    @property
    def incompatible(self) -> list[dict]:
        """Workers of another class than the run's seen during the run (for run.json)."""
        return [{"worker": w, "numeric_class": c or "none announced"} for w, c in sorted(self._told.items())]

    @property
    def worker_classes(self) -> dict[str, str | None]:
        """The numeric class each worker announced (None: no credit seen)."""
        return {w: s.numeric_class for w, s in sorted(self.dispatcher.workers.items())}

    @property
    def checker_info(self) -> dict:
        """Where the run's references are computed, and with what (for run.json)."""
        info = dict(self._checker.info or {})
        info["kind"] = self._checker.kind
        if isinstance(self._checker, RemoteChecker):
            info["id"] = self._checker.checker_id
        info.pop("checker", None)
        return info

    @property
    def counts(self) -> dict:
        return dict(self.dispatcher.counts)

    @property
    def redispatched(self) -> int:
        return self.dispatcher.counts["redispatched"]

    @property
    def duplicates(self) -> int:
        return self.dispatcher.counts["duplicates"]

    @property
    def rejected(self) -> int:
        return self.dispatcher.counts["rejected"]

    # ---------------------------------------------------------------- status
    def publish_status(self, **changes) -> None:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        c = self.dispatcher.counts
        self.status = replace(
            self.status,
            workers_alive=len(self.alive),
            rollouts=self.rollouts_done,
            rollouts_per_second=self.rollouts_done / elapsed,
            redispatched=c["redispatched"],
            duplicates=c["duplicates"],
            rejected=c["rejected"],
            verified=c["verified"],
            backups=c["backups"],
            quarantined=tuple(q["worker"] for q in self.dispatcher.quarantined),
            numeric_class=self.dispatcher.run_class or "",
            incompatible=tuple(self.dispatcher.incompatible().items()),
            spoofed=len(self.dispatcher.spoofed),
            time=time.time(),
            **changes,
        )
        put(self.session, keys.status(self.run_id), encode(self.status))
        self._last_status = time.monotonic()

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Wait until the learner's checker has started and, with trust checks on, can check
        results (its simulators built); with them off, until it has announced the run's
        numeric class, which the first batch waits for (rule 10). A run never needs this (its
        first batch waits for what it needs); a benchmark calls it, as it warms its pools, so
        that the checker's start (0.2-0.3 s of a core, on the cores the workers use) is not
        in the time of a run without checks either."""
        if self.config.checks:
            return self._checker.wait_ready(timeout)
        return self._checker.wait_class(timeout) is not None

    def _set_run_class(self) -> None:
        """Wait for the checker's numeric class and make it the run's (rule 10)."""
        where = (f"the checker {self.config.checker} (start it with `skillbus checker --id {self.config.checker}` "
                 "on a trusted machine of the class the workers have)") if self.config.checker \
            else "the learner's checker process"
        cls = self._checker.wait_class(self.config.checker_timeout)
        if cls is None:
            why = self._checker.dead or f"it announced none within {self.config.checker_timeout:g} s"
            msg = f"no numeric class from {where}: {why}"
            self.publish_status(state="failed", message=msg)
            raise RolloutFailedError(msg)
        own = own_numeric_class()
        log.info("run %s: numeric class %s (%s checker%s)%s", self.run_id, cls, self._checker.kind,
                 f" {self.config.checker}" if self.config.checker else "",
                 "" if cls == own else f"; this learner's own is {own}")
        self._apply(self.dispatcher.set_run_class(cls, time.monotonic()))

    def close(self) -> None:
        self._tally.flush(force=True)
        for q in self._queryables:  # ends their threads' iteration
            q.undeclare()
        for t in self._threads:
            t.join(timeout=2.0)
        self._checker.close()
        for s in self._subs:
            s.undeclare()

    # ------------------------------------------------------------ evaluation
    def evaluate(self, task: Task, weights: np.ndarray,
                 keep_execution: bool | Sequence[bool] = False) -> list[RolloutResult]:
        if task.digest() != self.task.digest():
            raise ValueError("this evaluator serves one task; got another")
        weights = np.asarray(weights, dtype=float)
        n = weights.shape[0]
        keep = keep_flags(keep_execution, n)
        if self.dispatcher.run_class is None:
            self._set_run_class()
        self.batch += 1
        self._weights = weights
        self._jobs = self._split(keep)
        self._keep = [keep[c] for c, _ in self._jobs]
        self._apply(self.dispatcher.start_batch(self.batch, len(self._jobs), time.monotonic(), self._keep,
                                                [arms for _, arms in self._jobs]))
        waiting_since: float | None = None
        warned = False
        while not self.dispatcher.done:
            now = time.monotonic()
            deadline = self.dispatcher.next_deadline()
            if (deadline is not None and deadline <= now) or now - self.dispatcher.last_pass >= TICK_INTERVAL:
                # Every result, token and new capacity already ran a dispatch pass: a pass for
                # time alone is due only when a deadline is, or after a quiet TICK_INTERVAL.
                self._apply(self.dispatcher.handle(Tick(), now))
            if self.dispatcher.outstanding and not self.dispatcher.usable():
                other = self.dispatcher.incompatible()
                if waiting_since is None:
                    waiting_since, warned = now, False
                if not warned and (not self.dispatcher.unannounced() or now - waiting_since > ANNOUNCE_WAIT):
                    # (a live worker's class comes with its next credit: an idle one sends one every 0.5 s)
                    warned = True
                    log.warning("no rollout worker of this run's numeric class alive; waiting up to %.0f s",
                                self.config.no_worker_timeout)
                    self.publish_status(state="waiting_for_workers", message="no rollout worker alive")
                if other and not self.dispatcher.unannounced() \
                        and now - waiting_since > min(self.config.incompatible_timeout, self.config.no_worker_timeout):
                    classes: dict[str, list[str]] = {}
                    for worker, cls in other.items():
                        classes.setdefault(cls or "none announced", []).append(worker)
                    seen = "; ".join(f"{cls} ({len(ws)}: {', '.join(ws[:3])}{', ...' if len(ws) > 3 else ''})"
                                     for cls, ws in sorted(classes.items()))
                    msg = (f"no rollout worker of this run's numeric class {self.dispatcher.run_class} is alive; "
                           f"{len(other)} worker(s) of other classes are: {seen}. Start workers of the run's class, "
                           "or run `skillbus checker --id ID` on a trusted machine of theirs and learn with "
                           "--checker ID (docs/security.md)")
                    self.publish_status(state="failed", message=msg[:1000])
                    raise IncompatibleWorkersError(msg)
                elif now - waiting_since > self.config.no_worker_timeout:
                    msg = (f"no rollout worker alive for {self.config.no_worker_timeout:.0f} s; start one with "
                           "`skillbus worker --connect <router endpoint>`")
                    self.publish_status(state="failed", message=msg)
                    raise NoWorkersError(msg)
            elif waiting_since is not None:
                waiting_since = None
                if warned:
                    log.info("rollout workers alive again: %d", len(self.alive))
                    self.publish_status(state="running", message="")
            if now - self._last_status > self.config.status_interval:
                self.publish_status()
                self._tally.flush()
            deadline = self.dispatcher.next_deadline()
            timeout = TICK_INTERVAL if deadline is None else min(TICK_INTERVAL, max(0.0, deadline - now))
            try:
                item = self.inbox.get(timeout=timeout)
            except queue.Empty:
                continue
            self._handle(item)
        results = self.dispatcher.results()
        self.rollouts_done += sum(len(arms) or 1 for _, arms in self._jobs)
        if self.task.uncertainty is None:
            return results
        return self._combine(n, results)

    def _split(self, keep: list[bool]) -> list[tuple[int, tuple[int, ...]]]:
        """The batch's jobs, (candidate, arms): one per candidate without an ensemble; with
        one, each candidate's arms in chunks (skillbus.bus.dispatch.arm_chunks) sized by the
        live workers, so that one candidate keeps them all busy. Only the grouping depends
        on the workers: the results are combined from the same per-arm roll-outs."""
        if self.task.uncertainty is None:
            return [(c, ()) for c in range(len(keep))]
        n_arms, n_steps = len(self.task.arms), self.task.n_steps
        jobs = []
        for c, k in enumerate(keep):
            # One arm's share of a result: per_step, via-point errors, and the execution's 31 values a step.
            arm_bytes = 8 * n_steps * (32 if k else 1) + 8 * N_JOINTS * len(self.task.via_points) + 1024
            chunks = arm_chunks(n_arms, len(keep), len(self.dispatcher.usable()),
                                max(1, min(LIMITS.max_arms, LIMITS.max_message_bytes // 2 // arm_bytes)))
            jobs += [(c, chunk) for chunk in chunks]
        return jobs

    def _combine(self, n: int, results: list) -> list[RolloutResult]:
        """The candidates' results from their jobs' per-arm roll-outs, as in process."""
        from skillbus.learn.ensemble import combine

        assert self.task.uncertainty is not None
        per_arm: list[list] = [[None] * len(self.task.arms) for _ in range(n)]
        for (c, arms), rolled in zip(self._jobs, results, strict=True):
            for i, r in zip(arms, rolled, strict=True):
                per_arm[c][i] = r
        return [combine(self.task, arms) for arms in per_arm]

    # ------------------------------------------------------------- actions
    def _apply(self, actions: list[Action]) -> None:
        deadline: list[int] = []
        for action in actions:
            if isinstance(action, Send):
                candidate, arms = self._jobs[action.index]
                job = Job(self.run_id, self.batch, action.index, action.attempt, self.task.digest(),
                          self._weights[candidate], self._keep[action.index], arms)
                put(self.session, keys.job(action.worker), encode(job))
            elif isinstance(action, Verify):
                candidate, arms = self._jobs[action.index]
                self._checker.check(self.batch, action.index, self._weights[candidate].copy(),
                                    self._keep[action.index], action.arms or arms)
            elif isinstance(action, Redispatched):
                if action.reason == "deadline":
                    deadline.append(action.index)
                elif action.reason == "gone":
                    log.warning("worker %s is gone; sending roll-out %d/%d again", action.worker, self.batch,
                                action.index)
            elif isinstance(action, Rejected):
                self._tally(f"rejected {action.what}s", logging.ERROR, "rejected a %s%s: %s", action.what,
                            f" under worker id {action.claimed}" if action.claimed else "", action.reason)
            elif isinstance(action, Spoofed):
                e = action.evidence
                if e.get("kind") == "error":
                    self._tally("spoofed error results", logging.WARNING,
                                "the error result for roll-out %d/%d under worker id %s is contradicted by %s: "
                                "counted as spoofed", e["batch"], e["index"], e["worker"], e["contradicted_by"])
                else:
                    self._tally("spoofed answers", logging.WARNING,
                                "an answer to roll-out %d/%d under worker id %s was not the roll-out's, and another "
                                "under that id was: counted as spoofed, and every later result under that id is "
                                "checked", e["batch"], e["index"], e["worker"])
            elif isinstance(action, Incompatible):
                self._tell_incompatible(action.worker, action.numeric_class)
            elif isinstance(action, Quarantine):
                log.error("worker %s quarantined for run %s: its result for roll-out %d/%d does not match "
                          "the learner's own roll-out (fingerprints %s, expected %s); its results are discarded "
                          "and rolled out again", action.worker, self.run_id, action.evidence["batch"],
                          action.evidence["index"], action.evidence["worker_fingerprint"][:12],
                          action.evidence["reference_fingerprint"][:12])
                self.publish_status()
            elif isinstance(action, Fail):
                self.publish_status(state="failed", message=action.message[:500])
                raise RolloutFailedError(action.message)
            else:
                assert_never(action)
        if deadline:
            log.warning("%d roll-out(s) of batch %d passed their deadline; sending them again", len(deadline),
                        self.batch)

    def _tell_incompatible(self, worker: str, cls: str) -> None:
        """Log a worker of another class once, with both classes and how to fix it."""
        self._told[worker] = cls
        if len(self._told) > 20:
            self._tally("workers of another numeric class", logging.WARNING, "worker %s: another class", worker)
            return
        log.warning("worker %s is of numeric class %s, not this run's %s: it gets no jobs of run %s (not a "
                    "fault: its roll-outs differ in the last bits). Fix: run workers of the run's class (import "
                    "skillbus before numpy, no SKILLBUS_NATIVE_FLOAT, the same numpy, pybullet and skillbus), "
                    "or learn with `--checker ID` of a `skillbus checker` on a trusted machine of class %s",
                    worker, cls or "(none announced: skillbus < 0.3?)", self.dispatcher.run_class, self.run_id,
                    cls or "?")

    # ------------------------------------------------------------- events in
    def _handle(self, item: _Item) -> None:
        """Decode one item of the inbox into the dispatcher's event, and apply its actions."""
        now = time.monotonic()
        event: Event
        if isinstance(item, _Token):
            worker = keys.last(item.key)
            event = WorkerUp(worker) if item.alive else WorkerDown(worker)
        elif isinstance(item, _Sample):
            event = self._decode(item)
        elif isinstance(item, CheckerHello):  # the class, set before the first batch (_set_run_class)
            return
        elif isinstance(item, CheckerAnswer):
            if item.batch == self.batch and item.arms and item.arms != self._jobs[item.index][1]:
                # A spot check of some of the job's arms (rule 8 of skillbus.bus.dispatch).
                event = PartialReferenceIn(item.batch, item.index,
                                           {a: fingerprint(r) for a, r in zip(item.arms, item.result, strict=True)})
            else:
                event = ReferenceIn(item.batch, item.index, _fingerprint(item.result), item.result)
        elif isinstance(item, CheckerFailure):
            event = ReferenceFailed(item.batch, item.index, item.message)
        else:
            assert_never(item)
        actions = self.dispatcher.handle(event, now)
        if isinstance(event, WorkerDown) and not any(isinstance(a, Redispatched) for a in actions):
            log.info("worker %s is gone (nothing of this batch in flight there)", event.worker)
        if isinstance(event, ResultIn) and not event.ok and not any(isinstance(a, Rejected) for a in actions):
            # Anyone may put one under any id: believed only if the learner's own roll-out fails too.
            self._tally("error results", logging.WARNING,
                        "an error result for roll-out %d/%d under worker id %s (believed only if the learner's own "
                        "roll-out fails too): %s", event.batch, event.index, event.worker, event.error[:300])
        self._apply(actions)

    def _decode(self, item: _Sample) -> Event:
        """A put on a result or credit key as the dispatcher's event (Garbage if it does not decode)."""
        if item.what == "credit":
            try:
                credit = decode(item.payload, Credit)
            except MessageError as exc:
                return Garbage("credit", item.key, str(exc))
            return CreditIn(keys.last(item.key), credit.worker_id, credit.slots, credit.queued, credit.numeric_class)
        try:
            result = decode(item.payload, Result)
        except MessageError as exc:
            return Garbage("result", item.key, str(exc))
        rolled: RolloutResult | tuple[RolloutResult, ...] | None = None
        if result.ok:
            rolled = arms_from_message(result) if result.arms else from_message(result)
        arms = tuple(ArmShape(a.arm, tuple(a.per_step.shape), tuple(a.via_point_error.shape),
                              a.execution is not None) for a in result.arms)
        # Each arm's fingerprint once: the job's is made of them, and a spot check compares them.
        per_arm = tuple(fingerprint(r) for r in rolled) if isinstance(rolled, tuple) else ()
        job_fp = "" if rolled is None else arms_fingerprint_of(per_arm) if per_arm else _fingerprint(rolled)
        return ResultIn(result.run_id, result.worker_id, result.batch, result.index, result.attempt, result.ok,
                        result.error, tuple(result.per_step.shape), tuple(result.via_point_error.shape),
                        result.execution is not None, job_fp, rolled, result.rollout_seconds, result.held_seconds,
                        arms, per_arm)


def _fingerprint(outcome: RolloutResult | tuple[RolloutResult, ...]) -> str:
    """The fingerprint of a job's outcome: its roll-out's, or that of its arms' roll-outs."""
    return arms_fingerprint(outcome) if isinstance(outcome, tuple) else fingerprint(outcome)
