"""The worker's job handling as a pure core: bytes of a job in, what to do out.

:class:`JobBook` decides, for each job message a worker receives, one action:

- :class:`Replay`: the job was answered before (a duplicate on the wire, a learner's
  replay); send the same answer again, bytes for bytes, without rolling it out;
- :class:`Refuse`: answer with an error result naming the cause (a job that does not
  decode but names its run and ids, a backlog over ``max_backlog``, weights of the wrong
  shape for the task, arms its task's ensemble does not have);
- :class:`Drop`: nothing can be answered (a message that does not even say whose job it
  is); the learner's timeout re-dispatches it;
- :class:`Roll`: roll it out.

It also encodes what is sent back (:meth:`JobBook.answer`, :meth:`JobBook.error`),
remembers the answers for replays within bounded memory and keeps the counters. It does
no I/O and reads no clock: the worker (skillbus_worker.worker) is the adapter that
receives, fetches tasks, rolls out and puts; tests drive the core with plain bytes.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import msgpack

from skillbus.bus.wire import Job, MessageError, Result, decode, encode

__all__ = ["JobId", "Replay", "Refuse", "Drop", "Roll", "JobAction", "JobBook", "MAX_BACKLOG", "ANSWERED_JOBS",
           "ANSWER_BYTES"]

#: Jobs waiting in a worker's queue beyond which it refuses new ones (a learner never sends
#: more than the worker's credit, so only a flood or a confused peer gets there).
MAX_BACKLOG = 64
#: Answers kept to de-duplicate jobs received twice (only answers up to ANSWER_BYTES are
#: kept: at most 256 x 64 KiB = 16 MiB).
ANSWERED_JOBS = 256
ANSWER_BYTES = 64 * 1024

#: (run_id, batch, index, attempt): what names one job.
JobId = tuple[str, int, int, int]


@dataclass(frozen=True)
class Replay:
    """Send ``payload``, the answer given before to ``job_id``, again."""

    job_id: JobId
    run_id: str
    payload: bytes


@dataclass(frozen=True)
class Refuse:
    """Answer ``job_id`` with an error result: ``payload`` is that result, encoded."""

    job_id: JobId
    run_id: str
    error: str
    payload: bytes


@dataclass(frozen=True)
class Drop:
    """A message that names no job: nothing to answer."""

    error: str


@dataclass(frozen=True)
class Roll:
    """Roll out ``job`` (its task fetched by digest, then :meth:`JobBook.check`)."""

    job: Job


JobAction = Replay | Refuse | Drop | Roll


def job_id(job: Job) -> JobId:
    return (job.run_id, job.batch, job.index, job.attempt)


def _error_target(data: bytes) -> JobId | None:
    """The ids of a job message that failed to decode, if they can be read and are valid."""
    try:
        obj = msgpack.unpackb(data, raw=False)
        ids = (obj["run_id"], obj["batch"], obj["index"], obj["attempt"])
        # Validated as a job's ids are (types, ranges): a bogus id is not answered.
        rest = {k: v for k, v in obj.items() if k != "arms"}  # bad arms are answered too
        Job.from_wire({**rest, "weights": {"dtype": "<f8", "shape": [0], "data": b""},
                       "task_digest": "0" * 64, "keep_execution": False})
        return ids
    except Exception:
        return None


class JobBook:
    """The rules of one serving process's jobs (the module docstring)."""

    def __init__(self, worker_id: str, max_backlog: int = MAX_BACKLOG, answered_jobs: int = ANSWERED_JOBS,
                 answer_bytes: int = ANSWER_BYTES) -> None:
        self.worker_id = worker_id
        self.max_backlog = max_backlog
        self.answered_jobs = answered_jobs
        self.answer_bytes = answer_bytes
        self._answers: OrderedDict[JobId, bytes] = OrderedDict()
        self.served = 0
        self.errors = 0
        self.duplicates = 0

    def receive(self, data: bytes, backlog: int = 0) -> JobAction:
        """What to do with the job message ``data``, with ``backlog`` more waiting behind it."""
        try:
            job = decode(data, Job)
        except MessageError as exc:
            target = _error_target(data)
            if target is None:
                self.errors += 1
                return Drop(f"rejected a job message: {exc}")
            return self._refuse(target, f"job rejected: {exc}")
        jid = job_id(job)
        answer = self._answers.get(jid)
        if answer is not None:
            self._answers.move_to_end(jid)
            self.duplicates += 1
            return Replay(jid, job.run_id, answer)
        if backlog > self.max_backlog:  # a flood on our key: refuse, the learner sends it elsewhere
            return self._refuse(jid, f"worker overloaded: {backlog} jobs waiting, more than {self.max_backlog}")
        return Roll(job)

    @staticmethod
    def check(job: Job, n_weights: int, task_name: str, n_arms: int = 0) -> str | None:
        """Why ``job`` does not fit its task (``n_weights`` of task ``task_name``, whose
        ``[uncertainty]`` ensemble has ``n_arms`` arms, 0 without one), or None; the adapter
        answers it with :meth:`error`."""
        if job.weights.shape != (n_weights,):
            return f"weights have shape {job.weights.shape}, expected ({n_weights},) for task {task_name}"
        if job.arms and n_arms == 0:
            return (f"job names arms {list(job.arms)[:8]} of task {task_name}, which has no [uncertainty] "
                    "ensemble; expected no arms")
        if job.arms and job.arms[-1] >= n_arms:
            return (f"job names arm {job.arms[-1]} of task {task_name}, whose ensemble has {n_arms} arms; "
                    f"expected indices 0 to {n_arms - 1}")
        return None

    def error(self, job: Job, error: str) -> Refuse:
        """The error result of a job that could not be rolled out (its task, the solver)."""
        return self._refuse(job_id(job), error)

    def answer(self, result: Result) -> bytes:
        """``result`` (of a job rolled out) encoded, counted, and remembered for replays
        when it is small (an answer carrying an execution is rolled out again instead)."""
        payload = encode(result)
        self.served += 1
        if len(payload) <= self.answer_bytes:
            jid = (result.run_id, result.batch, result.index, result.attempt)
            self._answers[jid] = payload
            while len(self._answers) > self.answered_jobs:
                self._answers.popitem(last=False)
        return payload

    def _refuse(self, jid: JobId, error: str) -> Refuse:
        self.errors += 1
        run_id, batch, index, attempt = jid
        msg = Result(run_id=run_id, batch=batch, index=index, attempt=attempt, worker_id=self.worker_id, ok=False,
                     error=error)
        return Refuse(jid, run_id, error, encode(msg))
