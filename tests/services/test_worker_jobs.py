"""The worker's job core (skillbus_worker.jobs): bytes in, one action out, no I/O."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from skillbus.bus.wire import Job, Result, decode, encode
from skillbus_worker.jobs import Drop, JobBook, Refuse, Replay, Roll

DIGEST = "ab" * 32


def job(attempt: int = 0, weights=None, run_id: str = "run-1", index: int = 3) -> Job:
    w = np.linspace(-1.0, 1.0, 186) if weights is None else weights
    return Job(run_id, 7, index, attempt, DIGEST, w, False)


def ok_result(j: Job, worker_id: str = "w-1", per_step=None) -> Result:
    per_step = np.arange(5.0) if per_step is None else per_step
    return Result(run_id=j.run_id, batch=j.batch, index=j.index, attempt=j.attempt, worker_id=worker_id, ok=True,
                  per_step=per_step, parts={"smoothness": 1.5}, via_point_error=np.zeros((1, 6)))


def test_a_new_job_is_rolled_out_and_its_answer_replayed_bytes_for_bytes():
    book = JobBook("w-1")
    first = job()
    action = book.receive(encode(first))
    assert isinstance(action, Roll)
    assert (action.job.run_id, action.job.index) == ("run-1", 3)
    np.testing.assert_array_equal(action.job.weights, first.weights)
    payload = book.answer(ok_result(first))
    assert decode(payload, Result).ok and book.served == 1
    # The same job id again, even with other weights: the stored answer, not a roll-out.
    again = book.receive(encode(job(weights=first.weights + 1.0)))
    assert again == Replay(("run-1", 7, 3, 0), "run-1", payload)
    assert (book.served, book.duplicates, book.errors) == (1, 1, 0)
    assert isinstance(book.receive(encode(job(attempt=1))), Roll)  # another attempt is another job


def test_answers_are_remembered_within_bounds():
    book = JobBook("w-1", answered_jobs=2, answer_bytes=400)
    jobs = [job(index=i) for i in range(3)]
    for j in jobs:
        book.answer(ok_result(j))
    assert isinstance(book.receive(encode(jobs[0])), Roll)  # the oldest of three was forgotten
    assert isinstance(book.receive(encode(jobs[2])), Replay)
    big = job(index=9)
    book.answer(ok_result(big, per_step=np.zeros(200)))  # over answer_bytes: rolled out again
    assert isinstance(book.receive(encode(big)), Roll)


def test_a_backlog_over_the_limit_refuses_the_job_with_an_error_result():
    book = JobBook("w-1", max_backlog=4)
    assert isinstance(book.receive(encode(job()), backlog=4), Roll)
    refused = book.receive(encode(job()), backlog=5)
    assert isinstance(refused, Refuse) and refused.job_id == ("run-1", 7, 3, 0)
    reply = decode(refused.payload, Result)
    assert (reply.ok, reply.worker_id, reply.error) == (False, "w-1",
                                                        "worker overloaded: 5 jobs waiting, more than 4")
    assert book.errors == 1


def test_an_undecodable_job_is_answered_when_it_names_its_ids_and_dropped_otherwise():
    book = JobBook("w-1")
    wire = msgpack.unpackb(encode(job()), raw=False)
    wire["weights"]["shape"] = [5]  # 186 values declared as 5: a malformed array
    refused = book.receive(msgpack.packb(wire, use_bin_type=True))
    assert isinstance(refused, Refuse) and refused.run_id == "run-1"
    assert decode(refused.payload, Result).error.startswith("job rejected: ")
    dropped = book.receive(b"\x93not a job")
    assert isinstance(dropped, Drop) and dropped.error.startswith("rejected a job message: ")
    wire["batch"] = -1  # ids that are not valid ids are not answered either
    assert isinstance(book.receive(msgpack.packb(wire, use_bin_type=True)), Drop)
    assert book.errors == 3 and book.served == 0


def test_weights_of_the_wrong_shape_for_the_task_are_an_error_not_a_roll_out():
    j = job(weights=np.zeros(12))
    assert JobBook.check(j, 186, "paper_5_1") == "weights have shape (12,), expected (186,) for task paper_5_1"
    assert JobBook.check(job(), 186, "paper_5_1") is None
    book = JobBook("w-1")
    refused = book.error(j, "weights have shape (12,)")
    assert decode(refused.payload, Result).error == "weights have shape (12,)"
    # An error is not remembered: the same job is tried again when it comes again.
    assert isinstance(book.receive(encode(j)), Roll)


@pytest.mark.parametrize("field", ["run_id", "batch", "index", "attempt"])
def test_a_job_missing_an_id_is_dropped(field):
    wire = msgpack.unpackb(encode(job()), raw=False)
    del wire[field]
    assert isinstance(JobBook("w-1").receive(msgpack.packb(wire, use_bin_type=True)), Drop)


def test_a_job_naming_arms_its_task_lacks_is_an_error_naming_the_cause():
    with_arms = Job("run-1", 7, 3, 0, DIGEST, np.zeros(186), False, (0, 2))
    assert JobBook.check(with_arms, 186, "paper_5_1", n_arms=3) is None
    assert JobBook.check(with_arms, 186, "paper_5_1", n_arms=2) == (
        "job names arm 2 of task paper_5_1, whose ensemble has 2 arms; expected indices 0 to 1")
    assert JobBook.check(with_arms, 186, "paper_5_1") == (
        "job names arms [0, 2] of task paper_5_1, which has no [uncertainty] ensemble; expected no arms")
    assert JobBook.check(job(), 186, "paper_5_1", n_arms=3) is None  # no arms: the nominal arm, ensemble or not
    # The weights are checked first.
    assert JobBook.check(Job("run-1", 7, 3, 0, DIGEST, np.zeros(6), False, (5,)), 186, "t").startswith(
        "weights have shape (6,)")


@pytest.mark.parametrize("arms, says", [
    ([3, 1], "field 'arms' is [3, 1], expected distinct indices in ascending order"),
    ([0, 0], "field 'arms' is [0, 0], expected distinct indices in ascending order"),
    ([64], "field 'arms' holds 64, expected arm indices, integers in [0, 63]"),
    ([], "field 'arms' must be a list of 1 to 64 arm indices"),
])
def test_a_job_with_bad_arms_is_answered_with_an_error_result(arms, says):
    book = JobBook("w-1")
    wire = msgpack.unpackb(encode(job()), raw=False)
    refused = book.receive(msgpack.packb({**wire, "arms": arms}, use_bin_type=True))
    assert isinstance(refused, Refuse) and refused.job_id == ("run-1", 7, 3, 0)
    reply = decode(refused.payload, Result)
    assert (reply.ok, reply.error) == (False, f"job rejected: {says}")
    assert isinstance(book.receive(encode(Job("run-1", 7, 4, 0, DIGEST, np.zeros(186), False, (1, 2)))), Roll)
