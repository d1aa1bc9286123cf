"""The learner's side of the rollout service: a batch of weights out, results back.

:class:`BusEvaluator` implements the loop's Evaluator over Zenoh as a thin adapter of
the sans-I/O dispatcher (skillbus.dispatch, whose docstring lists every rule: credits,
liveliness, windows, placement, deadlines, backup tasks, acceptance, trust). The adapter
only translates: Zenoh messages into the dispatcher's events, its actions into puts
(``Send``), the learner's own reference roll-outs (``Verify``, in a child process:
skillbus_learner.checker) and errors (``Fail``), and logs the quarantines.

The results are put back in index order, so the learner sees exactly what the
in-process evaluator gives: the same weights, bit for bit, whatever ran where.
"""

from __future__ import annotations

import logging
import queue
import secrets
import threading
import time
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from skillbus.dispatch import DispatchConfig, Dispatcher, Fail, Quarantine, Send, Verify
from skillbus.errors import SkillbusError, UsageError
from skillbus.messages import Credit, Job, MessageError, Result, Status, TaskBlob, decode, encode
from skillbus.rollout import RolloutResult, fingerprint, from_message
from skillbus.task import Task
from skillbus.transport import keys, put, serve_queries, subscribe_liveliness_to_queue, subscribe_to_queue
from skillbus.ur5_model import N_JOINTS

from .checker import ReferenceChecker

__all__ = ["BusConfig", "BusEvaluator", "NoWorkersError", "RolloutFailedError", "fingerprint"]

log = logging.getLogger("skillbus.learner")


class NoWorkersError(SkillbusError, RuntimeError):
    """No rollout worker was alive for longer than the configured time."""


class RolloutFailedError(SkillbusError, RuntimeError):
    """A roll-out failed on every attempt."""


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
        (skillbus.dispatch.DispatchConfig).
    backup_tasks : bool
        Idle workers duplicate the slowest outstanding roll-outs of a batch.
    """

    rollout_timeout: float = 10.0
    no_worker_timeout: float = 60.0
    max_attempts: int = 5
    status_interval: float = 1.0
    verify_first: int = 1
    verify_rate: float = 0.05
    backup_tasks: bool = True

    def __post_init__(self) -> None:
        for name in ("rollout_timeout", "no_worker_timeout", "status_interval"):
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
                              backup_tasks=self.backup_tasks, seed=seed)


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
        self.dispatcher = Dispatcher(config.dispatch(secrets.randbits(64)))
        # Batch numbers start from the clock (microseconds): a learner resumed on the same
        # run id never mistakes a result meant for its killed predecessor for one of its own.
        self.batch = time.time_ns() // 1000
        self.rollouts_done = 0
        self._started = time.monotonic()
        self._last_status = 0.0
        self._stop = threading.Event()
        self._task_blob = encode(TaskBlob(task.digest(), task.source, task.profile_override))
        self._weights = np.zeros((0, 0))
        self._keep: list[bool] = []
        # The reference roll-outs of trust checks (Verify) run in a child process (on a
        # thread here they held the GIL and starved the dispatch), started now so that it
        # is ready by the time the first results come back.
        self._checker = ReferenceChecker(task, self.inbox)
        if config.checks:
            self._checker.start()
        # Workers alive now. Asked before the liveliness subscriber is declared: once it
        # is, zenoh 1.10 answers this session's liveliness queries with nothing.
        now = time.monotonic()
        for reply in session.liveliness().get(keys.workers, timeout=1.0):
            if reply.ok is not None:
                self.dispatcher.on_alive(keys.last(str(reply.ok.key_expr)), now)
        self._subs = [
            subscribe_to_queue(session, keys.result(run_id), self.inbox, "result"),
            subscribe_to_queue(session, keys.credits, self.inbox, "credit"),
            subscribe_liveliness_to_queue(session, keys.workers, self.inbox, "alive"),
        ]
        served = [
            (keys.task(task.digest()), lambda: self._task_blob),
            (keys.status(run_id), lambda: encode(self.status)),
        ]
        self._queryables = [session.declare_queryable(key) for key, _ in served]
        self._threads = [
            threading.Thread(target=serve_queries, args=(q, key, answer, self._stop), daemon=True)
            for q, (key, answer) in zip(self._queryables, served)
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
            time=time.time(),
            **changes,
        )
        put(self.session, keys.status(self.run_id), encode(self.status))
        self._last_status = time.monotonic()

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Wait until the learner can check results (its checker process has its simulator
        built): True at once when trust checks are off. A run never needs this (its first
        checks wait for the checker); a benchmark calls it, as it warms its pools."""
        return not self.config.checks or self._checker.wait_ready(timeout)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._checker.close()
        for s in self._subs:
            s.undeclare()
        for q in self._queryables:
            q.undeclare()

    # ------------------------------------------------------------ evaluation
    def evaluate(self, task: Task, weights: np.ndarray,
                 keep_execution: bool | Sequence[bool] = False) -> list[RolloutResult]:
        if task.digest() != self.task.digest():
            raise ValueError("this evaluator serves one task; got another")
        weights = np.asarray(weights, dtype=float)
        n = weights.shape[0]
        keep = [bool(keep_execution)] * n if isinstance(keep_execution, (bool, np.bool_)) else list(keep_execution)
        if len(keep) != n:
            raise ValueError(f"keep_execution has {len(keep)} values for {n} roll-outs")
        self.batch += 1
        self._weights, self._keep = weights, keep
        self._apply(self.dispatcher.start_batch(self.batch, n, time.monotonic()))
        waiting_since: float | None = None
        while not self.dispatcher.done:
            now = time.monotonic()
            before = self.dispatcher.counts["redispatched"]
            self._apply(self.dispatcher.on_tick(now))
            if self.dispatcher.counts["redispatched"] > before:
                log.warning("%d roll-out(s) of batch %d passed their deadline; sending them again",
                            self.dispatcher.counts["redispatched"] - before, self.batch)
            if self.dispatcher.outstanding and not self.dispatcher.usable():
                if waiting_since is None:
                    waiting_since = now
                    log.warning("no rollout worker alive; waiting up to %.0f s", self.config.no_worker_timeout)
                    self.publish_status(state="waiting_for_workers", message="no rollout worker alive")
                elif now - waiting_since > self.config.no_worker_timeout:
                    msg = (f"no rollout worker alive for {self.config.no_worker_timeout:.0f} s; start one with "
                           "`skillbus worker --connect <router endpoint>`")
                    self.publish_status(state="failed", message=msg)
                    raise NoWorkersError(msg)
            elif waiting_since is not None:
                waiting_since = None
                log.info("rollout workers alive again: %d", len(self.alive))
                self.publish_status(state="running", message="")
            if now - self._last_status > self.config.status_interval:
                self.publish_status()
            deadline = self.dispatcher.next_deadline()
            timeout = 0.2 if deadline is None else min(0.2, max(0.0, deadline - now))
            try:
                event = self.inbox.get(timeout=timeout)
            except queue.Empty:
                continue
            self._handle(event)
        results = self.dispatcher.results()
        self.rollouts_done += n
        return results

    # ------------------------------------------------------------- actions
    def _apply(self, actions: list) -> None:
        for action in actions:
            if isinstance(action, Send):
                job = Job(self.run_id, self.batch, action.index, action.attempt, self.task.digest(),
                          self._weights[action.index], self._keep[action.index])
                put(self.session, keys.job(action.worker), encode(job))
            elif isinstance(action, Verify):
                self._checker.check(self.batch, action.index, self._weights[action.index].copy(),
                                    self._keep[action.index])
            elif isinstance(action, Quarantine):
                log.error("worker %s quarantined for run %s: its result for roll-out %d/%d does not match "
                          "the learner's own roll-out (fingerprints %s, expected %s); its results are discarded "
                          "and rolled out again", action.worker, self.run_id, action.evidence["batch"],
                          action.evidence["index"], action.evidence["worker_fingerprint"][:12],
                          action.evidence["reference_fingerprint"][:12])
                self.publish_status()
            elif isinstance(action, Fail):
                self.publish_status(state="failed", message=action.message)
                raise RolloutFailedError(action.message)

    def _handle(self, event) -> None:
        tag, key, payload = event
        now = time.monotonic()
        d = self.dispatcher
        if tag == "alive":
            worker = keys.last(key)
            if payload:
                self._apply(d.on_alive(worker, now))
            else:
                before = d.counts["redispatched"]
                lost = sorted(i for b, i, _ in d.workers[worker].in_flight if b == self.batch) \
                    if worker in d.workers else []
                actions = d.on_gone(worker, now)
                for index in lost[: d.counts["redispatched"] - before]:
                    log.warning("worker %s is gone; sending roll-out %d/%d again", worker, self.batch, index)
                if not lost:
                    log.info("worker %s is gone (nothing of this batch in flight there)", worker)
                self._apply(actions)
            return
        if tag == "reference":
            index, r = payload
            if int(key) == self.batch:
                self._apply(d.on_reference(index, fingerprint(r), r, now))
            return
        if tag == "check_failed":
            raise RolloutFailedError(f"the learner's check of roll-out {key} failed: {payload}")
        if tag == "credit":
            try:
                credit = decode(payload, Credit)
            except MessageError as exc:
                d.counts["rejected"] += 1
                log.error("rejected a credit on %s: %s", key, exc)
                return
            if credit.worker_id != keys.last(key):
                d.counts["rejected"] += 1
                log.error("rejected a credit on %s naming worker %s", key, credit.worker_id)
                return
            self._apply(d.on_credit(credit.worker_id, credit.slots, credit.queued, now))
            return
        try:
            result = decode(payload, Result)
        except MessageError as exc:
            d.counts["rejected"] += 1
            log.error("rejected a result on %s: %s", key, exc)
            return
        if result.run_id != self.run_id:
            d.counts["rejected"] += 1
            log.error("rejected a result for run %s on %s", result.run_id, key)
            return
        ok, error = result.ok, result.error
        problem = ""
        if ok and (result.per_step.shape != (self.task.n_steps,)
                   or result.via_point_error.shape != (len(self.task.via_points), N_JOINTS)):
            problem = (f"result has per_step {result.per_step.shape} and via_point_error "
                       f"{result.via_point_error.shape}, expected ({self.task.n_steps},) and "
                       f"({len(self.task.via_points)}, 6)")
        elif ok and result.execution is None and result.batch == self.batch \
                and 0 <= result.index < len(self._keep) and self._keep[result.index]:
            problem = "result without the execution asked for"
        if problem:  # not an answer to the job (forged or broken): refused, the deadline re-sends
            d.counts["rejected"] += 1
            log.error("rejected result %d/%d from %s: %s", result.batch, result.index, result.worker_id, problem)
            return
        if not ok:
            log.error("roll-out %d/%d failed on %s: %s", result.batch, result.index, result.worker_id, error)
        rolled = from_message(result) if ok else None
        fp = fingerprint(rolled) if rolled is not None else ""
        actions = d.on_result(result.worker_id, result.batch, result.index, result.attempt, ok, error, fp,
                              rolled, now, result.rollout_seconds, result.held_seconds)
        self._apply(actions)
