"""The rollout service's dispatcher as a pure state machine (sans-I/O).

Events go in, each with the time (``now``, seconds of any monotonic clock); actions come
out. Nothing here touches Zenoh, threads or a clock: the learner's Zenoh adapter
(skillbus_learner.bus.BusEvaluator) decodes messages into events (:data:`Event`), hands
them to :meth:`Dispatcher.handle`, and turns the actions (:data:`Action`) that come back
into puts, checks, log lines and errors; tests drive the same machine with a fake clock. Every rule of
acceptance (a credit under its own id, a result of this run, of the task's shapes, with
the execution its job asked for) and every counter is the core's; the adapter keeps none.

The rules, each tested in tests/bus/test_dispatch.py:

1. **Liveliness.** A worker is alive from its liveliness token until its token goes,
   and only then: a credit alone never makes a worker (anyone may put a credit under
   any id; a token is the router's word that a session holds it). A credit that comes
   before its token (the two travel apart) is kept, for a bounded number of ids, until
   the token comes; one that comes after the token went (sent before, delivered late)
   does not revive it; only a new token does.
2. **Credits are capacities, the learner's count is authoritative.** A credit says how
   many roll-outs the worker runs or holds at once (``slots``) and how many it holds now
   over all learners (``queued``). The dispatcher counts itself the jobs it has in
   flight on each worker; a credit never overwrites that count, so a credit that
   crosses a job on the wire cannot erase the job.
3. **Windows sized to the bandwidth-delay product.** A worker gets at most
   ``slots + ceil(rtt / rollout)`` jobs in flight (at most ``max_window``): enough to
   keep it busy across a round trip, no more. The round trip and the roll-out time are
   measured per worker from its results: the round trip is the time from sending a job
   to receiving its result, minus the roll-out time and the time the job waited on the
   worker (``held_seconds``), so queueing never inflates it (an inflated round trip
   would widen the window, which lengthens the queue: a feedback loop). Each estimate is
   the median of the worker's last ``_SAMPLES`` measurements, so one slow first roll-out
   (a cold simulator) does not brand a worker slow.
4. **Placement: the batch finishes soonest.** The next roll-out goes to the worker that
   would finish it first (its round trip plus its roll-out time for every roll-out
   queued before it); if that worker has no room in its window, the roll-out
   waits for it rather than go to a worker that would finish later (a slow remote
   worker never holds up a batch that a local one finishes sooner). A worker not yet
   *proven* (fewer than ``_SAMPLES_TO_PROVE`` results measured, or none for
   ``probe_interval`` s) counts as fast as the best proven one when that is better than
   its own figures, so it gets tried, but then with at most ``slots`` roll-outs in
   flight: a worker that is in fact slow costs at most one roll-out per slot, which
   backup tasks (rule 6) duplicate on a fast worker. Concretely, every roll-out still to
   send is list-scheduled (each where it would come back first, counting what the
   workers hold and what the plan gave them before it), and each worker is sent its share
   as far as its window allows.
5. **Deadlines.** A roll-out without a result after ``max(rollout_timeout, 4 x its
   expected time)`` is sent again (a new attempt, elsewhere if possible); the first
   valid result of any attempt wins.
6. **Backup tasks.** When no roll-out of the batch is left to send, an idle worker
   runs a duplicate (a new attempt) of the outstanding roll-out that would finish last,
   if it would finish it sooner by at least half a roll-out. Results are deterministic, so the first to arrive
   wins; the others are counted as duplicates and never accepted twice.
7. **Acceptance.** A result counts only for the current batch, from the worker the
   (index, attempt) was sent to, not quarantined, of the task's shapes; for a job with
   ``arms`` (a weight vector on several arms of the task's ensemble) it must report
   exactly the job's arms, in its order, each of the task's shapes (and each with the
   execution, if asked for); anything else is counted (rejected or duplicate) and ignored. An error result (including a non-finite cost, which the
   worker reports as an error) is retried, at most ``max_attempts`` times. Anyone who
   may put results can forge one under an honest worker's id, so with
   ``corroborate_errors`` (the learner's setting) an error is believed only when the
   learner's own roll-out fails too: the first error of a roll-out asks for its
   reference (``Verify``); if the reference fails (:meth:`Dispatcher.on_reference_failed`)
   the run fails naming both, and if it succeeds the roll-out takes it and the error
   counts as spoofed (``spoofed``, kind ``error``), as it does when a worker's result for
   it is accepted first. Without it, ``max_attempts`` errors of one roll-out fail the run.
8. **Trust by determinism.** A roll-out is a pure function of (task, weights), so a
   result can be checked by computing it again elsewhere (``Verify`` action: the
   adapter rolls it out in the learner's checker process, on the job's arms if it has
   any, and reports its fingerprint, which covers every arm). A
   worker's first ``verify_first`` results are checked before any is used; after that
   a pseudo-random ``verify_rate`` share of them, keyed by ``seed`` (which the adapter
   keeps secret, so that a worker cannot tell which of its answers will be checked). Which ones is known when a
   job is sent, so its check starts then (the reference is computed while the worker
   computes). A checked result is held until its check returns, so no update ever uses a
   result that failed one. A mismatch
   quarantines the worker for the run (with the evidence), discards every result of it
   not yet returned to the learner, and sends those roll-outs again; the checked
   roll-out itself takes the reference's result. A *spot* check of a trusted worker's
   job with arms (more than ``verify_arms`` of them) re-runs only ``verify_arms`` of its
   arms, drawn with ``seed`` (``Verify.arms``; their fingerprints come back with
   :meth:`Dispatcher.on_partial_reference`): if they match the worker's own, the result
   is used; if not, the whole job is rolled out again where it is trusted and the rules
   above decide with that. A worker's first checks, the checks of an id that has been
   impersonated and those of error results are always of every arm.
9. **Workers of equal standing share the work**; quarantined or gone workers get none.
   With no usable worker the adapter waits (and fails after its own timeout).
10. **One numeric class per run.** Roll-outs are bit-identical only between processes of
    one numeric class (skillbus.fpenv), and a run's class is its checker's
    (:meth:`Dispatcher.set_run_class`). A worker of another class is not a liar: it gets no
    job of the run and is listed by :meth:`Dispatcher.incompatible`; one whose class is
    not known yet (no credit) gets none either. Until the run's class is set, every
    class is accepted (the dispatcher alone, as in its tests).

What the dispatcher guarantees: the results it returns are the ones a correct worker
computes (for a worker that lies consistently, always; for one that lies only
sometimes after earning trust, each lie is caught with probability ``verify_rate``, or
``verify_rate`` x the share of a job's arms it touches when spot checks re-run
``verify_arms`` of them), in
index order; which worker ran which roll-out never changes them.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import statistics
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, assert_never

from skillbus.errors import UsageError

__all__ = [
    "DispatchConfig",
    "RunShape",
    "Event",
    "WorkerUp",
    "WorkerDown",
    "CreditIn",
    "ResultIn",
    "ArmShape",
    "Garbage",
    "ReferenceIn",
    "PartialReferenceIn",
    "ReferenceFailed",
    "Tick",
    "Action",
    "Send",
    "Verify",
    "Fail",
    "Quarantine",
    "Redispatched",
    "Rejected",
    "Spoofed",
    "Incompatible",
    "Dispatcher",
    "WorkerStats",
    "arm_chunks",
]


@dataclass(frozen=True)
class DispatchConfig:
    """Parameters of the dispatcher (docs/architecture.md, "Dispatch").

    Attributes
    ----------
    rollout_timeout : float
        Floor (s) of a roll-out's deadline before it is sent again.
    max_attempts : int
        Error results tolerated for one roll-out before the run fails.
    verify_first : int
        Results of each worker checked before any of its results is used (0: trust
        every worker, as before trust existed).
    verify_rate : float
        Share of a trusted worker's results checked afterwards, in [0, 1].
    verify_arms : int
        Arms of a job with arms that a spot check re-runs (rule 8); 0: every arm. A lie on
        every arm is caught as often either way; one on a few arms less often.
    max_window : int
        Jobs in flight on one worker at most.
    probe_interval : float
        A worker with no result measured for this long (s) is tried again (rule 4).
    backup_tasks : bool
        Let idle workers run duplicates of the slowest outstanding roll-outs.
    corroborate_errors : bool
        Believe an error result only when the learner's own roll-out fails too (rule 7).
    seed : int
        Keys which results are spot-checked (not the results themselves). Keep it from
        the workers, or they can tell which of their answers will be checked: the
        learner's adapter draws a secret one per run.
    """

    rollout_timeout: float = 10.0
    max_attempts: int = 5
    verify_first: int = 1
    verify_rate: float = 0.05
    verify_arms: int = 1
    max_window: int = 16
    probe_interval: float = 10.0
    backup_tasks: bool = True
    corroborate_errors: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rollout_timeout) and self.rollout_timeout > 0):
            raise UsageError(f"rollout_timeout is {self.rollout_timeout!r}, expected > 0 s")
        if not (isinstance(self.max_attempts, int) and self.max_attempts >= 1):
            raise UsageError(f"max_attempts is {self.max_attempts!r}, expected an integer >= 1")
        if not (isinstance(self.verify_first, int) and self.verify_first >= 0):
            raise UsageError(f"verify_first is {self.verify_first!r}, expected an integer >= 0")
        if not (0.0 <= self.verify_rate <= 1.0):
            raise UsageError(f"verify_rate is {self.verify_rate!r}, expected a share in [0, 1]")
        if not (isinstance(self.verify_arms, int) and self.verify_arms >= 0):
            raise UsageError(f"verify_arms is {self.verify_arms!r}, expected an integer >= 0 (0: every arm)")
        if not (isinstance(self.max_window, int) and self.max_window >= 1):
            raise UsageError(f"max_window is {self.max_window!r}, expected an integer >= 1")
        if not (math.isfinite(self.probe_interval) and self.probe_interval > 0):
            raise UsageError(f"probe_interval is {self.probe_interval!r}, expected > 0 s")


@dataclass(frozen=True)
class RunShape:
    """What a result of the run must look like (rule 7): the run's id and the task's shapes."""

    run_id: str
    n_steps: int
    n_via_points: int
    n_joints: int = 6


def arm_chunks(n_arms: int, n_candidates: int, n_workers: int, max_per_job: int = 64) -> list[tuple[int, ...]]:
    """How one candidate's ``n_arms`` arms are grouped into jobs (a job with arms).

    Into p jobs of contiguous runs of near-equal size, the longer ones first, p chosen
    to finish the batch soonest: the p, from ceil(n_arms / max_per_job) (the size of a
    result) to ``n_arms``, whose ``n_candidates`` x p jobs, each taken by the least
    loaded of ``n_workers`` workers in turn, end after the fewest arm roll-outs; of
    equals, the fewest jobs (round trips). So a lone candidate (ILC asks for one per
    update) keeps every worker busy, a batch of many candidates is one job per
    candidate when that divides evenly, and a batch whose last wave would leave workers
    idle (11 candidates on 2 workers) is cut finer. Which worker runs which job, and how
    the arms are grouped, never changes a result.

    Returns
    -------
    list of tuple of int
        The jobs' arm indices, ascending, covering 0 .. n_arms - 1 once.
    """
    if n_arms < 1 or n_candidates < 1 or max_per_job < 1:
        raise ValueError(f"arm_chunks({n_arms}, {n_candidates}, {n_workers}, {max_per_job}): expected at least one "
                         "arm, one candidate and one arm per job")
    workers = max(1, n_workers)

    def sizes(jobs: int) -> list[int]:
        size, longer = divmod(n_arms, jobs)
        return [size + (1 if j < longer else 0) for j in range(jobs)]

    def makespan(jobs: int) -> int:
        # The batch's jobs in order, dealt to the workers in turn (what the least loaded
        # worker first amounts to for runs of near-equal size), in arm roll-outs.
        chunk = sizes(jobs)
        load = [0] * min(workers, n_candidates * jobs)
        for i in range(n_candidates * jobs):
            load[i % workers] += chunk[i % jobs]
        return max(load)

    fewest = -(-n_arms // max_per_job)
    jobs = min(range(fewest, n_arms + 1), key=lambda p: (makespan(p), p))
    chunks, start = [], 0
    for size in sizes(jobs):
        chunks.append(tuple(range(start, start + size)))
        start += size
    return chunks


# ------------------------------------------------------------------------ events
@dataclass(frozen=True)
class WorkerUp:
    """A worker's liveliness token appeared."""

    worker: str


@dataclass(frozen=True)
class WorkerDown:
    """A worker's liveliness token went."""

    worker: str


@dataclass(frozen=True)
class CreditIn:
    """A credit, put on the key of ``key_worker``."""

    key_worker: str
    worker: str
    slots: int
    queued: int = 0
    numeric_class: str = ""


@dataclass(frozen=True)
class ArmShape:
    """What one arm's entry of a result of a job with arms claims: its arm and its shapes."""

    arm: int
    per_step_shape: tuple[int, ...]
    via_point_error_shape: tuple[int, ...]
    has_execution: bool = False


@dataclass(frozen=True)
class ResultIn:
    """A result message, decoded: its ids, what it claims, and its numbers' fingerprint
    (``arms``: the entries of the answer to a job with arms, whose own shapes are then empty)."""

    run_id: str
    worker: str
    batch: int
    index: int
    attempt: int
    ok: bool
    error: str = ""
    per_step_shape: tuple[int, ...] = ()
    via_point_error_shape: tuple[int, ...] = ()
    has_execution: bool = False
    fingerprint: str = ""
    result: Any = None
    rollout_seconds: float = 0.0
    held_seconds: float = 0.0
    arms: tuple[ArmShape, ...] = ()
    arm_fingerprints: tuple[str, ...] = ()  # a job with arms: each arm's roll-out's, in the job's order


@dataclass(frozen=True)
class Garbage:
    """A message that did not decode (``what``: result or credit)."""

    what: str
    key: str
    reason: str


@dataclass(frozen=True)
class ReferenceIn:
    """The checker's roll-out of (batch, index), after a :class:`Verify`."""

    batch: int
    index: int
    fingerprint: str
    result: Any


@dataclass(frozen=True)
class PartialReferenceIn:
    """The checker's roll-outs of some arms of job (batch, index), after a :class:`Verify`
    with ``arms``: each arm's fingerprint."""

    batch: int
    index: int
    fingerprints: dict[int, str]


@dataclass(frozen=True)
class ReferenceFailed:
    """The checker's roll-out of (batch, index) failed; ``batch`` None: the checker itself
    is gone or could not start."""

    batch: int | None
    index: int
    message: str


@dataclass(frozen=True)
class Tick:
    """Time passed."""


Event = WorkerUp | WorkerDown | CreditIn | ResultIn | Garbage | ReferenceIn | PartialReferenceIn | ReferenceFailed | Tick


# ------------------------------------------------------------------------ actions
@dataclass(frozen=True)
class Send:
    """Send roll-out ``index`` of the current batch to ``worker`` as ``attempt``."""

    worker: str
    index: int
    attempt: int
    backup: bool = False


@dataclass(frozen=True)
class Verify:
    """Roll out ``index`` where it is trusted (the learner's checker process) and report its
    fingerprint with :meth:`Dispatcher.on_reference`; with ``arms`` (a spot check of some of
    a job's arms), only those, each arm's fingerprint with :meth:`Dispatcher.on_partial_reference`."""

    index: int
    arms: tuple[int, ...] = ()


@dataclass(frozen=True)
class Fail:
    """The run cannot go on: ``message`` says why."""

    message: str


@dataclass(frozen=True)
class Quarantine:
    """``worker`` returned a result that its check contradicts; it gets no more work."""

    worker: str
    evidence: dict


@dataclass(frozen=True)
class Redispatched:
    """Roll-out ``index`` is queued to be sent again: ``reason`` gone, deadline, error or
    quarantine; ``worker`` the one it was on (None if unknown)."""

    index: int
    reason: str
    worker: str | None = None


@dataclass(frozen=True)
class Rejected:
    """A message refused by the rules of acceptance (counted in ``rejected``): for the log."""

    what: str
    reason: str
    claimed: str = ""  # the worker id it came under, if any


@dataclass(frozen=True)
class Spoofed:
    """An answer under a worker's id that was not its own (evidence as in ``spoofed``)."""

    evidence: dict


@dataclass(frozen=True)
class Incompatible:
    """A live worker of another numeric class than the run's (first seen): it gets no job."""

    worker: str
    numeric_class: str


Action = Send | Verify | Fail | Quarantine | Redispatched | Rejected | Spoofed | Incompatible


# ------------------------------------------------------------------------ state
@dataclass
class WorkerStats:
    """What the dispatcher knows of one worker."""

    alive: bool = True  # its liveliness token is there
    numeric_class: str | None = None  # from its credits; None before the first
    slots: int = 1
    queued: int = 0
    in_flight: set = field(default_factory=set)  # {(batch, index, attempt)} sent, no result yet
    sent_at: dict = field(default_factory=dict)  # (batch, index, attempt) -> now when sent
    stale_until: dict = field(default_factory=dict)  # earlier batches' jobs: when to stop counting them
    rtt_samples: deque = field(default_factory=lambda: deque(maxlen=_SAMPLES))  # s, transport only
    rollout_samples: deque = field(default_factory=lambda: deque(maxlen=_SAMPLES))  # s, on the worker
    measured: int = 0  # results measured
    measured_at: float | None = None  # when the last one was
    rtt: float | None = None  # s, median of rtt_samples (None before the first)
    rollout: float | None = None  # s, median of rollout_samples
    checked: int = 0  # results checked and found right
    trusted: bool = False
    quarantined: bool = False
    spoofed: bool = False  # two different answers to one job came under its id: check everything
    results: int = 0
    backups_won: int = 0

    def measure(self, rtt: float, rollout: float, now: float) -> None:
        """One more measurement; the estimates are the medians of the last few."""
        self.rtt_samples.append(rtt)
        self.rollout_samples.append(rollout)
        self.rtt = statistics.median(self.rtt_samples)
        self.rollout = statistics.median(self.rollout_samples)
        self.measured += 1
        self.measured_at = now

    def proven(self, now: float, probe_interval: float) -> bool:
        """Measured often enough, and recently enough, for its estimates to be believed."""
        return (self.measured >= _SAMPLES_TO_PROVE and self.measured_at is not None
                and now - self.measured_at <= max(probe_interval, 4.0 * (self.rollout or 0.0)))

    def window(self, max_window: int) -> int:
        rtt, rollout = self.rtt, self.rollout
        if rtt is None or not rollout:
            return min(max_window, self.slots)
        return min(max_window, self.slots + math.ceil(rtt / rollout - 1e-9))


def _rtt_of(s: WorkerStats) -> float:
    """Sort key of measured workers: the round trip (inf before the first measurement)."""
    return math.inf if s.rtt is None else s.rtt


def _rollout_of(s: WorkerStats) -> float:
    """Sort key of measured workers: the roll-out time (inf before the first measurement)."""
    return math.inf if s.rollout is None else s.rollout


@dataclass
class _Held:
    """A result kept until its check returns."""

    worker: str
    attempt: int
    fingerprint: str
    result: Any
    backup: bool = False
    checking: bool = False  # a Verify of it is out
    alternatives: list = field(default_factory=list)  # other answers under the same id: [(fingerprint, result)]
    arm_fingerprints: tuple[str, ...] = ()  # a job with arms: each arm's, in the job's order


_SAMPLES = 7  # measurements per estimate (their median)
_UNANNOUNCED = 1024  # credits kept for ids without a token yet (rule 1): the newest of so many ids
_SAMPLES_TO_PROVE = 3  # measurements before a worker's estimates are believed


def _fraction(seed: int, *key: Any) -> float:
    """A deterministic pseudo-random number in [0, 1) of ``key``."""
    h = hashlib.blake2b(repr((seed, *key)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "big") / 2**64


class Dispatcher:
    """Dispatch the roll-outs of one run's batches over its workers (rules in the module doc).

    Parameters
    ----------
    config : DispatchConfig
    """

    def __init__(self, config: DispatchConfig | None = None, shape: RunShape | None = None) -> None:
        self.config = config or DispatchConfig()
        self.shape = shape  # the rules of acceptance that need the run and its task (rule 7); None: none
        self.workers: dict[str, WorkerStats] = {}
        self.gone: set[str] = set()
        self.quarantined: list[dict] = []
        self.spoofed: list[dict] = []  # evidence of sessions answering under another worker's id
        self.run_class: str | None = None  # rule 10; None: any class
        # Counters over the run.
        self.counts = {"redispatched": 0, "duplicates": 0, "rejected": 0, "backups": 0, "backup_wins": 0,
                       "verified": 0, "verify_mismatches": 0, "discarded": 0, "errors": 0,
                       "errors_spoofed": 0, "credits_without_token": 0}
        self._unannounced: dict[str, tuple[int, int, str]] = {}  # id -> its credit, until its token (rule 1)
        self._claims: dict[int, list[dict]] = {}  # index -> error results not corroborated yet (rule 7)
        self._keep: list[bool] = []  # the batch's roll-outs whose execution was asked for
        self._arms: list[tuple[int, ...]] = []  # each job's arms of the task's ensemble (() : none)
        self._requeued: list[Redispatched] = []  # made by _again, handed out by handle()
        self._told_incompatible: set[str] = set()
        self.batch: int | None = None
        self._n = 0
        self._results: list[Any] = []
        self._done: list[bool] = []
        self._attempts: list[int] = []
        self._errors: list[int] = []
        self._todo: list[int] = []
        self._deadline: dict[tuple[int, int], float] = {}
        self._owner: dict[tuple[int, int], str] = {}  # every dispatch of the batch -> its worker
        self._accepted_from: dict[int, str] = {}
        self._accepted_key: dict[int, tuple[int, str]] = {}  # index -> (attempt, fingerprint) accepted
        self._held: dict[int, _Held] = {}
        self._reference: dict[int, tuple[str, Any]] = {}
        self._verifying: set[int] = set()  # references asked for in this batch
        self._partial: dict[int, dict[int, str]] = {}  # index -> {arm: fingerprint} of its spot check's arms
        self._partial_asked: set[int] = set()  # spot checks of some arms asked for in this batch
        self._precheck_for: dict[str, int] = {}  # untrusted worker -> the roll-out checked ahead
        self._pending: list = []  # Verify actions made while sending
        self._backup_keys: set[tuple[int, int]] = set()
        self._eta: dict[tuple[int, int], float] = {}  # when each dispatch is expected back
        self._last_now = 0.0
        self._cache: dict | None = None  # figures computed once per _dispatch call

    # -------------------------------------------------------------- events
    def handle(self, event: Event, now: float) -> list[Action]:
        """One event in, the actions it calls for out (the typed face of the ``on_*`` methods,
        with the rules of acceptance that need the run's shape)."""
        spoofed = len(self.spoofed)
        actions: list[Action]
        if isinstance(event, WorkerUp):
            actions = self.on_alive(event.worker, now)
        elif isinstance(event, WorkerDown):
            actions = self.on_gone(event.worker, now)
        elif isinstance(event, CreditIn):
            if event.worker != event.key_worker:
                self.counts["rejected"] += 1
                actions = [Rejected("credit", f"on the key of worker {event.key_worker} naming worker {event.worker}",
                                    event.key_worker)]
            else:
                actions = self.on_credit(event.worker, event.slots, event.queued, now, event.numeric_class)
        elif isinstance(event, ResultIn):
            problem = self._refusal(event)
            if problem:
                self.counts["rejected"] += 1
                actions = [Rejected("result", problem, event.worker)]
            else:
                actions = self.on_result(event.worker, event.batch, event.index, event.attempt, event.ok, event.error,
                                         event.fingerprint, event.result, now, event.rollout_seconds,
                                         event.held_seconds, event.arm_fingerprints)
        elif isinstance(event, Garbage):
            self.counts["rejected"] += 1
            actions = [Rejected(event.what, f"on {event.key}: {event.reason}")]
        elif isinstance(event, ReferenceIn):
            actions = self.on_reference(event.index, event.fingerprint, event.result, now) \
                if event.batch == self.batch else []
        elif isinstance(event, PartialReferenceIn):
            actions = self.on_partial_reference(event.index, event.fingerprints, now) \
                if event.batch == self.batch else []
        elif isinstance(event, ReferenceFailed):
            if event.batch is None:
                actions = [Fail(f"the learner's checker failed: {event.message}")]
            else:
                actions = self.on_reference_failed(event.index, event.message, now) if event.batch == self.batch else []
        elif isinstance(event, Tick):
            actions = self.on_tick(now)
        else:
            assert_never(event)
        out: list[Action] = [*self._requeued, *actions]
        self._requeued = []
        out += [Spoofed(e) for e in self.spoofed[spoofed:]]
        for worker, cls in self.incompatible().items():
            if worker not in self._told_incompatible:
                self._told_incompatible.add(worker)
                out.append(Incompatible(worker, cls))
        return out

    def _refusal(self, r: ResultIn) -> str:
        """Why a result is not an answer to any job of this run (rule 7), or ""."""
        shape = self.shape
        if shape is None:
            return ""
        if r.run_id != shape.run_id:
            return f"for run {r.run_id}, not this run's"
        if not r.ok:
            return ""
        claims = r.arms or (ArmShape(-1, r.per_step_shape, r.via_point_error_shape, r.has_execution),)
        for a in claims:
            if a.per_step_shape != (shape.n_steps,) or a.via_point_error_shape != (shape.n_via_points, shape.n_joints):
                return (f"result {r.batch}/{r.index}{'' if a.arm < 0 else f' arm {a.arm}'} has per_step "
                        f"{a.per_step_shape} and via_point_error {a.via_point_error_shape}, expected "
                        f"({shape.n_steps},) and ({shape.n_via_points}, {shape.n_joints})")
        if r.batch != self.batch or not 0 <= r.index < len(self._keep):
            return ""  # late or unknown: counted as such by on_result
        arms, job_arms = tuple(a.arm for a in r.arms), self._arms[r.index]
        if arms != job_arms:
            return (f"result {r.batch}/{r.index} reports arms {list(arms) or 'none'}, expected its job's "
                    f"{list(job_arms) or 'none'}")
        if self._keep[r.index] and not all(a.has_execution for a in claims):
            return f"result {r.batch}/{r.index} without the execution asked for"
        return ""

    # -------------------------------------------------------------- workers
    def on_alive(self, worker: str, now: float) -> list:
        """A liveliness token appeared (a new or returning worker)."""
        self.gone.discard(worker)
        stats = self.workers.setdefault(worker, WorkerStats())
        stats.alive = True
        early = self._unannounced.pop(worker, None)
        if early is not None:  # its credit came first
            stats.slots, stats.queued, stats.numeric_class = early
        return self._dispatch(now)

    def on_gone(self, worker: str, now: float) -> list:
        """Its liveliness token went: its roll-outs in flight are sent again."""
        self.gone.add(worker)
        stats = self.workers.get(worker)
        if stats is None:
            return []
        stats.alive = False
        self._take_back(stats)
        return self._dispatch(now)

    def on_credit(self, worker: str, slots: int, queued: int, now: float, numeric_class: str = "") -> list:
        """A credit: the worker's capacity, load and numeric class, never the learner's
        in-flight count; without the worker's token, it makes no worker (rule 1)."""
        slots = max(1, int(slots))
        stats = self.workers.get(worker)
        if stats is None or not stats.alive:
            if worker not in self.gone:  # a token may still come: keep the newest credits of a bounded set
                self.counts["credits_without_token"] += 1
                self._unannounced.pop(worker, None)
                self._unannounced[worker] = (slots, int(queued), numeric_class)
                while len(self._unannounced) > _UNANNOUNCED:
                    del self._unannounced[next(iter(self._unannounced))]
            return []  # sent before its token vanished and delivered after, or a ghost
        changed = stats.slots != slots or stats.numeric_class != numeric_class
        stats.slots = slots
        stats.queued = int(queued)
        stats.numeric_class = numeric_class
        # Only a new capacity or class can change what to send (the learner counts its own
        # jobs in flight): most credits, one per roll-out, cost no dispatch.
        return self._dispatch(now) if changed else []

    def set_run_class(self, numeric_class: str, now: float) -> list:
        """The run's numeric class (its checker's): only its workers get jobs (rule 10)."""
        self.run_class = numeric_class
        return self._dispatch(now)

    def _compatible(self, stats: WorkerStats) -> bool:
        return self.run_class is None or stats.numeric_class == self.run_class

    def usable(self) -> list[str]:
        """Workers that may get work: alive, not quarantined, of the run's class."""
        return [w for w, s in self.workers.items() if s.alive and not s.quarantined and self._compatible(s)]

    def incompatible(self) -> dict[str, str]:
        """Live workers of another numeric class than the run's: id -> its class ("" if it
        announces none)."""
        if self.run_class is None:
            return {}
        return {w: s.numeric_class for w, s in sorted(self.workers.items())
                if s.alive and s.numeric_class is not None and s.numeric_class != self.run_class}

    def unannounced(self) -> list[str]:
        """Live workers whose class is not known yet (no credit since their token)."""
        if self.run_class is None:
            return []
        return sorted(w for w, s in self.workers.items() if s.alive and s.numeric_class is None)

    # -------------------------------------------------------------- batches
    def start_batch(self, batch: int, n: int, now: float, keep: Sequence[bool] | None = None,
                    arms: Sequence[Sequence[int]] | None = None) -> list:
        """A new batch of ``n`` roll-outs (indices 0..n-1); results of earlier ones are late.
        ``keep``: which of them must come back with their execution; ``arms``: each job's
        arms of the task's ensemble, () for a roll-out on the task's own arm (rule 7)."""
        self.batch = batch
        self._n = n
        self._keep = [False] * n if keep is None else [bool(k) for k in keep]
        self._arms = [()] * n if arms is None else [tuple(int(i) for i in a) for a in arms]
        self._requeued = []
        if len(self._keep) != n:
            raise ValueError(f"keep has {len(self._keep)} flags for {n} roll-outs")
        if len(self._arms) != n:
            raise ValueError(f"arms has {len(self._arms)} entries for {n} roll-outs")
        self._results = [None] * n
        self._done = [False] * n
        self._attempts = [0] * n
        self._errors = [0] * n
        self._todo = list(range(n))
        self._deadline.clear()
        self._owner.clear()
        self._accepted_from.clear()
        self._accepted_key.clear()
        self._held.clear()
        self._reference.clear()
        self._verifying.clear()
        self._partial.clear()
        self._partial_asked.clear()
        self._precheck_for.clear()
        self._pending = []
        self._backup_keys.clear()
        self._eta.clear()
        self._claims.clear()
        for stats in self.workers.values():  # earlier batches' jobs still occupy their workers a while
            for key in stats.in_flight:
                stats.stale_until.setdefault(key, now + self.config.rollout_timeout)
        return self._dispatch(now)

    @property
    def done(self) -> bool:
        return self.batch is not None and all(self._done)

    def results(self) -> list[Any]:
        """The batch's results in index order (once :attr:`done`)."""
        if not self.done:
            raise RuntimeError("results() before the batch is done")
        return list(self._results)

    @property
    def outstanding(self) -> int:
        return self._n - sum(self._done)

    def on_tick(self, now: float) -> list:
        """Time passed: roll-outs past their deadline are sent again."""
        for key, deadline in sorted(self._deadline.items()):
            if deadline <= now and key in self._deadline:
                del self._deadline[key]
                self._forget(key, now)  # still counted on its worker a while: it may be stalled, not gone
                self._again(key, "deadline")
        return self._dispatch(now)

    def next_deadline(self) -> float | None:
        return min(self._deadline.values(), default=None)

    @property
    def last_pass(self) -> float:
        """When the last dispatch pass ran (its ``now``; 0 before the first)."""
        return self._last_now

    # -------------------------------------------------------------- results
    def on_result(self, worker: str, batch: int, index: int, attempt: int, ok: bool, error: str,
                  fingerprint: str, result: Any, now: float, rollout_seconds: float = 0.0,
                  held_seconds: float = 0.0, arm_fingerprints: Sequence[str] = ()) -> list:
        """A result message from ``worker`` (already decoded and shape-checked by the adapter).

        ``fingerprint`` identifies the result's numbers (equal fingerprints, equal results);
        ``result`` is what :meth:`results` returns for it; ``arm_fingerprints``, for a job
        with arms, each arm's (what a spot check of some arms compares).
        """
        stats = self.workers.get(worker)
        key3 = (batch, index, attempt)
        if stats is not None and key3 in stats.in_flight:  # sent to this worker: it is free of it now
            sent = stats.sent_at.pop(key3, None)
            stats.in_flight.discard(key3)
            stats.stale_until.pop(key3, None)
            if sent is not None and ok:
                self._measure(stats, now - sent, rollout_seconds, held_seconds, now)
        if batch != self.batch:
            self.counts["duplicates"] += 1  # late: a batch already returned
            return self._dispatch(now)
        if not 0 <= index < self._n or self._owner.get((index, attempt)) != worker:
            self.counts["rejected"] += 1  # not sent that roll-out: forged or misrouted
            return []
        key = (index, attempt)
        self._deadline.pop(key, None)
        if stats is None or stats.quarantined:
            if stats is not None and ok and self._rehabilitate(worker, batch, index, attempt, fingerprint):
                return self._dispatch(now)
            self.counts["rejected"] += 1
            return self._dispatch(now)
        if self._done[index] or index in self._held and self._held[index].worker == worker:
            self.counts["duplicates"] += 1
            if ok:
                return self._conflict(worker, index, attempt, fingerprint, result) + self._dispatch(now)
            return self._dispatch(now)
        if not ok:
            self._errors[index] += 1
            self.counts["errors"] += 1
            if self.config.corroborate_errors:  # believed only if the learner's own roll-out fails too
                self._claims.setdefault(index, []).append({"worker": worker, "attempt": attempt, "error": error[:200]})
                if self._errors[index] < self.config.max_attempts:
                    self._again(key, "error")  # an honest error (a worker's fault) is worked around meanwhile
                asked = self._verify(index) if index not in self._reference else self._settle_claims(index)
                return asked + self._dispatch(now)
            if self._errors[index] >= self.config.max_attempts:
                return [Fail(f"roll-out {index} of batch {batch} failed {self._errors[index]} times, "
                             f"last on {worker}: {error}")]
            self._again(key, "error")
            return self._dispatch(now)
        stats.results += 1
        if index in self._held:  # another worker's result for it is already held
            self.counts["duplicates"] += 1
            return self._dispatch(now)
        backup = key in self._backup_keys
        actions: list = []
        if not stats.trusted and self.config.verify_first > 0:
            # Rule 8: nothing of an untrusted worker is used; one check at a time proves it.
            self._held[index] = _Held(worker, attempt, fingerprint, result, backup)
            actions += self._check_next(worker)
        elif stats.trusted and (stats.spoofed or _fraction(self.config.seed, self.batch, index, worker)
                                < self.config.verify_rate):
            self._held[index] = _Held(worker, attempt, fingerprint, result, backup, checking=True,
                                      arm_fingerprints=tuple(arm_fingerprints))
            if index in self._reference or not self._spot_checks_some_arms(index, stats):
                actions += self._settle(index) if index in self._reference else self._verify(index)
            else:
                actions += self._settle_partial(index) if index in self._partial else self._verify_partial(index)
        else:
            self._accept(index, worker, result, backup, key=(attempt, fingerprint))
        return actions + self._dispatch(now)

    def on_reference(self, index: int, fingerprint: str, result: Any, now: float) -> list:
        """The trusted re-computation of roll-out ``index`` (after a :class:`Verify`)."""
        if self.batch is None or not 0 <= index < self._n:
            return []
        self._reference[index] = (fingerprint, result)
        return self._settle(index) + self._settle_claims(index) + self._dispatch(now)

    def on_partial_reference(self, index: int, fingerprints: dict[int, str], now: float) -> list:
        """The trusted re-computation of some arms of job ``index`` (after a :class:`Verify`
        with ``arms``): each arm's fingerprint."""
        if self.batch is None or not 0 <= index < self._n:
            return []
        self._partial[index] = dict(fingerprints)
        return self._settle_partial(index) + self._dispatch(now)

    def on_reference_failed(self, index: int, message: str, now: float) -> list:
        """The learner's own roll-out of ``index`` failed (or could not be computed): the run
        cannot go on. Error results claimed for it are corroborated and named (rule 7)."""
        claims = self._claims.get(index, [])
        said = "; ".join(f"{c['worker']} (attempt {c['attempt']}): {c['error']}" for c in claims[:3])
        also = f"; {len(claims)} error result(s) agree: {said}" if claims else ""
        return [Fail(f"roll-out {index} of batch {self.batch} failed on the learner's own roll-out: {message}{also}")]

    # -------------------------------------------------------------- internals
    def _settle_claims(self, index: int) -> list:
        """The reference of ``index`` succeeded: error results claimed for it were not the
        roll-out's (rule 7); it takes the reference unless a result was accepted."""
        if index not in self._claims:
            return []
        if self._done[index]:
            self._spoof_claims(index, "the result accepted")
        elif index not in self._held:  # (a held result takes its check, and with it the claims)
            self._accept(index, "reference", self._reference[index][1], backup=False)
        return []

    def _spoof_claims(self, index: int, contradicted_by: str) -> None:
        """Error results for ``index`` that a successful roll-out contradicts: spoofed."""
        for claim in self._claims.pop(index, []):
            self.counts["errors_spoofed"] += 1
            self.spoofed.append({"worker": claim["worker"], "batch": self.batch, "index": index,
                                 "attempt": claim["attempt"], "kind": "error", "error": claim["error"],
                                 "contradicted_by": contradicted_by})

    def _verify(self, index: int) -> list:
        """Ask for the reference of ``index`` once per batch (none if asked or known)."""
        if index in self._verifying or index in self._reference:
            return []
        self._verifying.add(index)
        self.counts["verified"] += 1
        return [Verify(index)]

    def _spot_arms(self, index: int) -> tuple[int, ...]:
        """The arms a spot check of job ``index`` re-runs (rule 8), drawn with the secret
        seed; () when it re-runs them all (a job of ``verify_arms`` arms or fewer)."""
        arms, k = self._arms[index], self.config.verify_arms
        if k <= 0 or len(arms) <= k:
            return ()
        order = sorted(range(len(arms)), key=lambda j: _fraction(self.config.seed, self.batch, index, "arm", j))
        return tuple(sorted(arms[j] for j in order[:k]))

    def _spot_checks_some_arms(self, index: int, stats: WorkerStats) -> bool:
        """Whether a spot check of this (trusted) worker's job ``index`` re-runs only some of
        its arms: not for an id another session answers under, nor a job of few arms."""
        return not stats.spoofed and bool(self._spot_arms(index))

    def _verify_partial(self, index: int) -> list:
        """Ask for the spot check of some of job ``index``'s arms once per batch (none if
        asked, known, or its whole reference is)."""
        if index in self._partial_asked or index in self._reference or index in self._verifying:
            return []
        self._partial_asked.add(index)
        self.counts["verified"] += 1
        return [Verify(index, self._spot_arms(index))]

    def _settle_partial(self, index: int) -> list:
        """Compare the held result of ``index`` with its spot check's arms: use it if they
        match; if not, ask for the whole job's reference, with which :meth:`_settle` decides."""
        held = self._held.get(index)
        if held is None or not held.checking:
            return []
        if index in self._reference:  # the whole reference came (another check asked for it)
            return self._settle(index)
        partial = self._partial.get(index)
        if partial is None:
            return []  # its arms are still being rolled out
        position = {arm: j for j, arm in enumerate(self._arms[index])}
        same = len(held.arm_fingerprints) == len(position) and all(
            arm in position and held.arm_fingerprints[position[arm]] == fp for arm, fp in partial.items())
        if not same or held.alternatives or self.workers[held.worker].spoofed:
            return self._verify(index)  # the whole job, where it is trusted: the full rules decide
        del self._held[index]
        self._accept(index, held.worker, held.result, held.backup, key=(held.attempt, held.fingerprint))
        return self._passed(held)

    def _precheck(self, worker: str, stats: WorkerStats, index: int) -> None:
        """Start now the check its result will need (rule 8), so that the reference is
        computed while the worker computes and the result is not held waiting for it."""
        if stats.quarantined:
            return
        if not stats.trusted and self.config.verify_first > 0:
            if worker in self._precheck_for:
                return  # one check at a time proves a worker
            self._precheck_for[worker] = index
        elif not (stats.trusted and (stats.spoofed or _fraction(self.config.seed, self.batch, index, worker)
                                     < self.config.verify_rate)):
            return
        elif self._spot_checks_some_arms(index, stats):
            self._pending += self._verify_partial(index)
            return
        self._pending += self._verify(index)

    def _check_next(self, worker: str) -> list:
        """Send one held result of an untrusted worker to be checked, if none is out."""
        mine = [i for i, h in self._held.items() if h.worker == worker]
        if any(self._held[i].checking for i in mine) or not mine:
            return []
        # The one whose check started when it was sent, if any; else the oldest.
        index = min(mine, key=lambda i: (i not in self._reference and i not in self._verifying, i))
        self._held[index].checking = True
        if index in self._reference:  # already computed (its pre-check, or another worker's check)
            return self._settle(index)
        return self._verify(index)

    def _settle(self, index: int) -> list:
        """Compare the held result of ``index`` with its reference: accept, or quarantine."""
        held = self._held.get(index)
        if held is None or not held.checking:
            return []
        del self._held[index]
        fingerprint, reference = self._reference[index]
        stats = self.workers[held.worker]
        if held.fingerprint != fingerprint and (stats.spoofed or any(f == fingerprint for f, _ in held.alternatives)):
            # Another session answered under this worker's id: the reference stands, the id stays.
            stats.spoofed = True
            self.spoofed.append({"worker": held.worker, "batch": self.batch, "index": index,
                                 "attempt": held.attempt, "forged_fingerprint": held.fingerprint,
                                 "reference_fingerprint": fingerprint})
            self._accept(index, "reference", reference, backup=False)
            if not any(f == fingerprint for f, _ in held.alternatives):
                return self._check_next(held.worker)  # nothing learned of the worker itself: go on
            return self._passed(held)  # its own answer was among them, and right
        if held.fingerprint != fingerprint:
            # A lie or a broken build: the reference result stands, the worker is out.
            self.counts["verify_mismatches"] += 1
            evidence = {"batch": self.batch, "index": index, "attempt": held.attempt,
                        "worker_fingerprint": held.fingerprint, "reference_fingerprint": fingerprint}
            self._accept(index, "reference", reference, backup=False)
            return [self._quarantine(held.worker, evidence)]
        self._accept(index, held.worker, held.result, held.backup, key=(held.attempt, held.fingerprint))
        return self._passed(held)

    def _passed(self, held: _Held) -> list:
        """A worker's check passed: check its next result, or trust it and release the rest
        of what it returned meanwhile (every check path ends here or in _check_next, so no
        held result waits for a check that nothing will start)."""
        stats = self.workers[held.worker]
        stats.checked += 1
        if stats.checked < self.config.verify_first:
            return self._check_next(held.worker)
        stats.trusted = True
        # Trusted now: the rest of what it returned meanwhile is used (spot checks aside).
        actions: list = []
        for other, h in sorted(self._held.items()):
            if h.worker == held.worker and not h.checking:
                if stats.spoofed or _fraction(self.config.seed, self.batch, other, h.worker) < self.config.verify_rate:
                    h.checking = True
                    actions += self._settle(other) if other in self._reference else self._verify(other)
                else:
                    del self._held[other]
                    self._accept(other, h.worker, h.result, h.backup, key=(h.attempt, h.fingerprint))
        return actions

    def _conflict(self, worker: str, index: int, attempt: int, fingerprint: str, result: Any) -> list:
        """A second answer under ``worker``'s id to the same job: if it differs, one is forged.

        An honest worker answers a job once (a repeat of the same job gets the same bytes),
        so two different answers under one id mean another session answers in its name.
        Both are kept and the learner's own roll-out decides, as long as the batch has not
        been returned; the id is checked on every result from then on.
        """
        held = self._held.get(index)
        if held is not None and held.worker == worker and held.attempt == attempt:
            if fingerprint == held.fingerprint or any(f == fingerprint for f, _ in held.alternatives):
                return []
            held.alternatives.append((fingerprint, result))
            self.workers[worker].spoofed = True
            if not held.checking:
                held.checking = True
                return self._settle(index) if index in self._reference else self._verify(index)
            return []
        accepted = self._accepted_key.get(index)
        if self._accepted_from.get(index) == worker and accepted is not None and accepted[0] == attempt \
                and accepted[1] != fingerprint:
            # Already accepted, not yet returned: take it back and let the reference decide.
            first = self._results[index]
            self._done[index] = False
            self._results[index] = None
            del self._accepted_from[index]
            self.workers[worker].spoofed = True
            self._held[index] = _Held(worker, attempt, accepted[1], first, checking=True,
                                      alternatives=[(fingerprint, result)])
            return self._settle(index) if index in self._reference else self._verify(index)
        return []

    def _rehabilitate(self, worker: str, batch: int, index: int, attempt: int, fingerprint: str) -> bool:
        """The quarantined id's own answer to the job its quarantine came from is right: it was
        impersonated, not lying. It works again, every result checked."""
        for q in self.quarantined:
            if (q["worker"], q["batch"], q["index"], q["attempt"]) == (worker, batch, index, attempt) \
                    and q["reference_fingerprint"] == fingerprint:
                self.quarantined.remove(q)
                self.spoofed.append({**q, "forged_fingerprint": q["worker_fingerprint"]})
                stats = self.workers[worker]
                stats.quarantined = False
                stats.spoofed = True
                stats.trusted = True
                return True
        return False

    def _quarantine(self, worker: str, evidence: dict) -> Quarantine:
        stats = self.workers[worker]
        stats.quarantined = True
        stats.trusted = False
        self.quarantined.append({"worker": worker, **evidence})
        # Its results of this batch not yet returned are discarded and run again.
        for index, source in list(self._accepted_from.items()):
            if source == worker:
                self._done[index] = False
                self._results[index] = None
                del self._accepted_from[index]
                self.counts["discarded"] += 1
                self._again((index, self._attempts[index]), "quarantine")
        for index, held in list(self._held.items()):
            if held.worker == worker:
                del self._held[index]
                self.counts["discarded"] += 1
                self._again((index, self._attempts[index]), "quarantine")
        self._take_back(stats, "quarantine")
        return Quarantine(worker, evidence)

    def _accept(self, index: int, worker: str, result: Any, backup: bool,
                key: tuple[int, str] | None = None) -> None:
        if key is not None:
            self._accepted_key[index] = key
        if index in self._claims:
            self._spoof_claims(index, "the learner's own roll-out" if worker == "reference" else f"{worker}'s result")
        self._done[index] = True
        self._results[index] = result
        self._accepted_from[index] = worker
        if index in self._todo:
            self._todo.remove(index)
        if backup:
            self.counts["backup_wins"] += 1
            if worker in self.workers:
                self.workers[worker].backups_won += 1
        # Other attempts still in flight are now duplicates: no deadline; their workers count
        # them until their results (or the timeout) come.
        for pending in [k for k in self._deadline if k[0] == index]:
            self._deadline.pop(pending, None)
            owner = self._owner.get(pending)
            if owner in self.workers and (self.batch, *pending) in self.workers[owner].in_flight:
                self.workers[owner].stale_until.setdefault((self.batch, *pending),
                                                           self._last_now + self.config.rollout_timeout)

    def _take_back(self, stats: WorkerStats, reason: str = "gone") -> None:
        """A worker gets no more work: its roll-outs of this batch in flight are queued again."""
        for batch, index, attempt in sorted(stats.in_flight):
            if batch == self.batch:
                self._forget((index, attempt))
                self._again((index, attempt), reason)
        stats.in_flight.clear()
        stats.sent_at.clear()
        stats.stale_until.clear()

    def _forget(self, key: tuple[int, int], now: float | None = None) -> None:
        """Stop waiting for dispatch ``key``; its worker still counts it until ``now`` + timeout
        (it may still be running it), or no more at all without ``now``."""
        self._deadline.pop(key, None)
        worker = self._owner.get(key)
        stats = self.workers.get(worker) if worker else None
        if stats is None:
            return
        key3 = (self.batch, *key)
        if now is None:
            stats.in_flight.discard(key3)
            stats.sent_at.pop(key3, None)
            stats.stale_until.pop(key3, None)
        elif key3 in stats.in_flight:
            stats.stale_until[key3] = now + self.config.rollout_timeout

    def _again(self, key: tuple[int, int], reason: str = "") -> None:
        """Queue roll-out ``index`` once more if it has no result and nothing else runs it."""
        index, attempt = key
        if self._done[index] or index in self._held or index in self._todo:
            return
        if any(k[0] == index for k in self._deadline):
            return  # another attempt (a backup) is still running
        self._attempts[index] = max(self._attempts[index], attempt) + 1
        self.counts["redispatched"] += 1
        self._requeued.append(Redispatched(index, reason, self._owner.get(key)))
        self._todo.insert(0, index)

    def _measure(self, stats: WorkerStats, elapsed: float, rollout: float, held: float, now: float) -> None:
        rollout = max(rollout, 1e-6)
        stats.measure(max(0.0, elapsed - rollout - max(0.0, held)), rollout, now)

    def _figures(self, stats: WorkerStats) -> tuple[float, float, bool]:
        """(round trip, roll-out time, borrowed) to plan with for this worker.

        A worker not proven yet is planned with the best figures of the proven workers
        (or, with none proven, of the measured ones) when those are better than its own
        or it has none (borrowed: rule 4), so it gets tried; with no figures anywhere,
        zeros, the same for all (the plan then deals the roll-outs round).
        """
        cache = self._cache
        if cache is not None and id(stats) in cache:
            return cache[id(stats)]
        figures = self._figures_of(stats)
        if cache is not None:
            cache[id(stats)] = figures
        return figures

    def _figures_of(self, stats: WorkerStats) -> tuple[float, float, bool]:
        rtt, rollout = stats.rtt, stats.rollout
        if stats.proven(self._last_now, self.config.probe_interval) and rtt is not None and rollout is not None:
            return rtt, rollout, False  # (proven: measured, so both figures are set)
        reference = self._reference_figures(exclude=stats)
        if reference is not None:
            best_rtt, best_rollout = reference
            if rtt is None or rollout is None or best_rtt + best_rollout < rtt + rollout:
                return best_rtt, best_rollout, True
        if rtt is None or rollout is None:
            return 0.0, 0.0, True
        return rtt, rollout, False

    def _reference_figures(self, exclude: WorkerStats) -> tuple[float, float] | None:
        """The best (round trip, roll-out time) of the proven workers, or of the measured
        ones when none is proven; ``exclude`` left out. Computed once per dispatch."""
        cache = self._cache
        if cache is not None and "reference" in cache:
            ranked = cache["reference"]
        else:
            # rtt and rollout are set together (WorkerStats.measure): a measured worker has both.
            measured = [s for s in self.workers.values() if s.alive and not s.quarantined
                        and s.rtt is not None and s.rollout is not None]
            proven = [s for s in measured if s.proven(self._last_now, self.config.probe_interval)]
            pool = proven or measured
            # The two best of each figure: enough to leave one worker out.
            ranked = (sorted(pool, key=_rtt_of)[:2], sorted(pool, key=_rollout_of)[:2])
            if cache is not None:
                cache["reference"] = ranked
        by_rtt = [s for s in ranked[0] if s is not exclude]
        by_rollout = [s for s in ranked[1] if s is not exclude]
        if not by_rtt or not by_rollout:
            return None  # no other worker measured
        rtt, rollout = by_rtt[0].rtt, by_rollout[0].rollout
        if rtt is None or rollout is None:  # not reached: only measured workers are ranked
            return None
        return rtt, rollout

    def _plan(self, usable: list[str], n: int, room: dict[str, int]) -> dict[str, int]:
        """How many of ``n`` roll-outs each worker gets when each goes where it would come
        back first, given what the workers already hold (windows ignored). Stops once
        every worker with ``room`` has a share that fills it: the rest cannot be sent now."""
        share = dict.fromkeys(usable, 0)
        unfilled = sum(room.values())
        heap = []  # (when its next roll-out would come back, roll-outs it would hold, name, ...)
        for w in usable:
            stats = self.workers[w]
            rtt, rollout, _ = self._figures(stats)
            held = len(stats.in_flight)
            heap.append((rtt + (held + 1) * rollout, held, w, rollout))
        heapq.heapify(heap)  # ties go to the worker holding fewer: one with room, if any
        for _ in range(n):
            if unfilled <= 0:
                break
            finish, held, w, rollout = heapq.heappop(heap)
            share[w] += 1
            if share[w] <= room[w]:
                unfilled -= 1
            heapq.heappush(heap, (finish + rollout, held + 1, w, rollout))
        return share

    def _expected(self, stats: WorkerStats, extra: int = 0) -> float:
        """Seconds until a roll-out sent now to this worker would come back."""
        rtt, rollout, _ = self._figures(stats)
        # A worker process runs one roll-out at a time; the jobs ahead of this one queue.
        ahead = len(stats.in_flight) + extra
        return rtt + (ahead + 1) * rollout

    def _free(self, stats: WorkerStats) -> int:
        """How many more jobs the worker may take now (rules 3 and 4)."""
        limit = stats.window(self.config.max_window)
        if self._figures(stats)[2]:
            limit = min(limit, stats.slots)  # tried optimistically: one roll-out per slot at a time
        return max(0, limit - len(stats.in_flight))

    def _room(self, stats: WorkerStats) -> bool:
        """Whether the worker may take one more job now."""
        return self._free(stats) > 0

    def _dispatch(self, now: float) -> list:
        """Send what can be sent now (rules 3, 4 and 6)."""
        self._last_now = now
        for stats in self.workers.values():  # stop counting jobs that outlived their timeout
            for key, until in list(stats.stale_until.items()):
                if until <= now:
                    del stats.stale_until[key]
                    stats.in_flight.discard(key)
                    stats.sent_at.pop(key, None)
        actions: list = []
        usable = list(self.usable())
        if self.batch is None or not usable:
            return actions
        self._cache = {}
        try:
            if self._todo:
                actions += self._place(usable, now)
            if not self._todo and self.config.backup_tasks:
                actions += self._backups(usable, now)
        finally:
            self._cache = None
        actions += self._pending  # checks started with their jobs (rule 8)
        self._pending = []
        return actions

    def _place(self, usable: list[str], now: float) -> list:
        """Rule 4: list-schedule every roll-out still to send, each where it would come back
        first (windows ignored), then send each worker its share as far as its window
        allows; a share that does not fit waits for its worker."""
        actions: list = []
        room = {w: self._free(self.workers[w]) for w in usable}
        if not any(room.values()):
            return actions  # nothing can be sent: no need to plan
        share = self._plan(usable, len(self._todo), room)
        for worker in sorted(share, key=lambda w: (self._expected(self.workers[w]), w)):
            stats = self.workers[worker]
            for _ in range(min(share[worker], room[worker])):
                if not self._todo:
                    break
                actions.append(self._send(worker, stats, self._todo.pop(0), now, backup=False))
        # A share waits for its worker only while results of this batch are still to
        # come back (each one plans again); with none, what has room takes the rest.
        if self._todo and not any(key[0] == self.batch for w in usable for key in self.workers[w].in_flight):
            for worker in sorted(usable, key=lambda w: (self._expected(self.workers[w]), w)):
                stats = self.workers[worker]
                while self._todo and self._room(stats):
                    actions.append(self._send(worker, stats, self._todo.pop(0), now, backup=False))
        return actions

    def _send(self, worker: str, stats: WorkerStats, index: int, now: float, backup: bool) -> Send:
        attempt = self._attempts[index]
        if backup:
            attempt = self._attempts[index] = self._attempts[index] + 1
        key = (index, attempt)
        expected = self._expected(stats)
        if backup:
            self._backup_keys.add(key)
        stats.in_flight.add((self.batch, *key))
        stats.sent_at[(self.batch, *key)] = now
        self._owner[key] = worker
        self._deadline[key] = now + max(self.config.rollout_timeout, 4.0 * expected)
        self._eta[key] = now + expected
        self._precheck(worker, stats, index)
        return Send(worker, index, attempt, backup)

    def _queue_etas(self) -> dict[tuple[int, int], float]:
        """When each job of this batch in flight should come back, from its place in its
        worker's queue: the oldest is the one running (started at the worker's last result,
        or on arrival if sent later), each after it one roll-out later. Fresher than the
        estimate made when it was sent, which assumed every job ahead would take as long."""
        etas: dict[tuple[int, int], float] = {}
        for stats in self.workers.values():
            if stats.rollout is None or not stats.in_flight:
                continue
            mine = sorted((t, key) for key, t in stats.sent_at.items() if key[0] == self.batch)
            rtt, rollout = stats.rtt or 0.0, stats.rollout
            # When the worker finished its last job (its result left rtt/2 before it came).
            free = (stats.measured_at - rtt / 2) if stats.measured_at is not None else -math.inf
            for sent, key in mine:
                free = max(sent + rtt / 2, free) + rollout  # arrives, waits its turn, runs
                etas[(key[1], key[2])] = free + rtt / 2
        return etas

    def _backups(self, usable: list[str], now: float) -> list:
        """Idle workers duplicate the outstanding roll-outs that would come back last (rule 6)."""
        actions: list = []
        running: dict[int, float] = {}  # index -> when its earliest attempt is expected back
        queue_eta = self._queue_etas()
        for index, attempt in self._deadline:
            if self._done[index] or index in self._held:
                continue
            eta = queue_eta.get((index, attempt), self._eta.get((index, attempt), now))
            worker = self._owner[(index, attempt)]
            sent = self.workers[worker].sent_at.get((self.batch, index, attempt), now)
            # Overdue: it has taken as long again as it has so far (its worker may be stalled).
            eta = max(eta, 2.0 * now - sent) if now > eta else eta
            running[index] = min(running.get(index, math.inf), eta)
        if not running:
            return actions
        idle = sorted((self._expected(self.workers[w]), w) for w in usable if not self.workers[w].in_flight)
        for index in sorted(running, key=lambda i: -running[i]):
            if not idle:
                break
            owners = {self._owner.get((index, a)) for a in range(self._attempts[index] + 1)}
            if any(w in owners for _, w in idle):
                continue  # one of its attempts is on an idle worker already
            expected, helper = idle[0]
            # Only a clear gain pays: a duplicate that loses still occupies its worker's
            # core into the next batch (on a small machine, the learner's too).
            margin = 0.5 * (self._figures(self.workers[helper])[1] or 0.0)
            if now + expected + margin >= running[index]:
                continue  # it would not come back clearly sooner
            idle.pop(0)
            self.counts["backups"] += 1
            actions.append(self._send(helper, self.workers[helper], index, now, backup=True))
        return actions
