"""Jobs with arms: a candidate on an ensemble of arms (a task's [uncertainty]) on the bus.

The messages and the rules first (no I/O): a job's ``arms``, a result's per-arm entries,
their fingerprints, the dispatcher's acceptance and the learner's grouping of arms into
jobs. Then real Zenoh (a router on 127.0.0.1, multicast scouting off) and real PyBullet
on the ur5-cb3 profile: a worker's multi-arm answer equals the arms' roll-outs in this
process bit for bit, a protective stop on one arm included; ensemble ILC and PI2 learn on
two workers exactly what they learn in process; a worker that lies on one arm of a job is
caught.
"""

from __future__ import annotations

import dataclasses
import hashlib
import queue
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

import skillbus  # noqa: F401  (pins the floating point before numpy's kernels are used)
from skillbus.bus.dispatch import (
    ArmShape,
    DispatchConfig,
    Dispatcher,
    Rejected,
    ResultIn,
    RunShape,
    WorkerUp,
    arm_chunks,
)
from skillbus.bus.rollout_messages import Credit, Job, Result
from skillbus.bus.rollout_wire import arms_from_message, from_message, to_arms_message, to_message
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import TransportConfig, keys, open_session, put, subscribe_to_queue
from skillbus.bus.wire import decode, encode
from skillbus.fpenv import numeric_class
from skillbus.learn.loop import imitate, learn, task_demos
from skillbus.learn.rollout import RolloutResult, arms_fingerprint, arms_fingerprint_of, fingerprint, rollout
from skillbus.robot.profiles import ProtectiveStop
from skillbus.task.costs import CostResult
from skillbus.task.spec import parse_task

from ..conftest import ROOT, wait_for

BASE = (ROOT / "tasks" / "paper_5_1.toml").read_text()
DIGEST = "ab" * 32


def ensemble_source(arms: int, seed: int = 1, sim: str = 'profile = "ur5-cb3"\n', n_rollouts: int = 10) -> str:
    """paper_5_1 with ``sim`` as its [sim], ``n_rollouts`` a batch and an [uncertainty] of
    ``arms`` arms (servo look-ahead and gain)."""
    head, rest = BASE[: BASE.index("[sim]")], BASE[BASE.index("[learner]"):]
    rest = rest.replace("n_rollouts = 10\n", f"n_rollouts = {n_rollouts}\n", 1)
    return (f"{head}[sim]\n{sim}\n{rest}\n[uncertainty]\narms = {arms}\nseed = {seed}\nobjective = \"mean\"\n"
            "servo_lookahead_time = [0.03, 0.2]\nservo_gain = [100, 2000]\n")


#: A UR5 CB3 whose acceleration limit (3 rad/s^2) the weights of stopping_weights() break on arm 1 only.
LIMITED = 'profile = "ur5-cb3"\nmax_joint_acceleration = 3.0\n'


def stopping_weights(task) -> np.ndarray:
    """The imitation's mean perturbed (not at its first basis), so that on LIMITED's 4 arms
    (seed 1) arm 1 alone protective-stops."""
    noise = np.random.default_rng(0).standard_normal(task.n_weights)
    noise.reshape(6, -1)[:, 0] = 0.0
    return imitate(task, task_demos(task)).mean + 0.015 * noise


def fake(total: float, stop: bool = False, n_steps: int = 5) -> RolloutResult:
    cost = CostResult(per_step=np.full(n_steps, total / n_steps), parts={"smoothness": total},
                      via_point_error=np.full((1, 6), 1e-3 * total))
    return RolloutResult(cost, 0.25 * total, stop=ProtectiveStop("floor contact", 2, 0.016) if stop else None)


# ------------------------------------------------------------------ messages
def test_a_job_without_arms_keeps_its_bytes_and_one_with_arms_round_trips():
    plain = Job("run-1", 7, 3, 0, DIGEST, np.linspace(-1, 1, 12))
    assert "arms" not in msgpack.unpackb(encode(plain), raw=False)
    assert decode(encode(plain), Job).arms == ()
    multi = dataclasses.replace(plain, arms=(0, 2, 63))
    back = decode(encode(multi), Job)
    assert back.arms == (0, 2, 63) and encode(back) == encode(multi)
    assert msgpack.unpackb(encode(multi), raw=False)["arms"] == [0, 2, 63]


@pytest.mark.parametrize("arms, says", [
    ([], "field 'arms' must be a list of 1 to 64 arm indices"),
    (list(range(65)), "field 'arms' must be a list of 1 to 64 arm indices"),
    ([0, 64], "field 'arms' holds 64, expected arm indices, integers in [0, 63]"),
    ([-1], "field 'arms' holds -1, expected arm indices, integers in [0, 63]"),
    ([True], "field 'arms' holds True, expected arm indices"),
    ([1.0], "field 'arms' holds 1.0, expected arm indices"),
    ([2, 2], "field 'arms' is [2, 2], expected distinct indices in ascending order"),
    ([3, 1], "field 'arms' is [3, 1], expected distinct indices in ascending order"),
    (3, "field 'arms' must be a list of 1 to 64 arm indices"),
])
def test_bad_arms_of_a_job_are_refused_with_what_was_expected(arms, says):
    wire = msgpack.unpackb(encode(Job("run-1", 7, 3, 0, DIGEST, np.zeros(12))), raw=False)
    with pytest.raises(MessageError, match=None) as err:
        decode(msgpack.packb({**wire, "arms": arms}, use_bin_type=True), Job)
    assert str(err.value).startswith(says), str(err.value)


def test_a_result_with_arms_round_trips_bit_for_bit_and_its_fingerprint_covers_every_arm():
    rolled = [fake(1.0), fake(2.0, stop=True), fake(3.0)]
    msg = to_arms_message((1, 4, 5), rolled, "run-1", 7, 3, 0, "w-1", rollout_seconds=0.5)
    data = encode(msg)
    back = decode(data, Result)
    assert encode(back) == data and [a.arm for a in back.arms] == [1, 4, 5]
    assert back.per_step.shape == (0,) and back.via_point_error.shape == (0, 6) and back.parts == {}
    again = arms_from_message(back)
    assert [fingerprint(r) for r in again] == [fingerprint(r) for r in rolled]
    assert again[1].stop == rolled[1].stop and again[0].stop is None
    assert arms_fingerprint(again) == arms_fingerprint(rolled)
    assert arms_fingerprint_of([fingerprint(r) for r in rolled]) == arms_fingerprint(rolled)  # the learner's way
    # One arm a bit off changes the job's fingerprint; so does another order of the arms.
    off = dataclasses.replace(rolled[2], tracking_error=np.nextafter(rolled[2].tracking_error, 1.0))
    assert arms_fingerprint([*rolled[:2], off]) != arms_fingerprint(rolled)
    assert arms_fingerprint(rolled[::-1]) != arms_fingerprint(rolled)
    with pytest.raises(ValueError, match="holds 3 arms' roll-outs"):
        from_message(back)
    # A single roll-out's message has no arms and keeps its bytes.
    single = to_message(rolled[0], "run-1", 7, 3, 0, "w-1")
    assert "arms" not in msgpack.unpackb(encode(single), raw=False)


def test_a_single_arms_fingerprint_is_what_it_always_was():
    r = fake(2.0, stop=True)
    h = hashlib.sha256()
    for arr in (r.cost.per_step, r.cost.via_point_error):
        a = np.ascontiguousarray(np.asarray(arr, dtype="<f8"))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr(sorted((k, float(v).hex()) for k, v in r.cost.parts.items())).encode())
    h.update(float(r.tracking_error).hex().encode())
    h.update(repr(sorted(r.stop.to_dict().items())).encode())
    assert fingerprint(r) == h.hexdigest()
    # A combined ensemble result covers its arms too.
    assert fingerprint(dataclasses.replace(r, arms=(fake(1.0),))) != fingerprint(r)


@pytest.mark.parametrize("change, says", [
    ({"per_step": {"dtype": "<f8", "shape": [1], "data": b"\x00" * 8}}, "a result with 'arms' must be ok"),
    ({"ok": False}, "a result with 'arms' must be ok"),
    ({"arms": []}, "field 'arms' must be a list of 1 to 64 arm results"),
    ({"arms": [7]}, "field 'arms[0]' must be a map"),
    ({"arms": [{"arm": 1}]}, "missing field 'per_step'"),
    ({"extra_in_arm": True}, "unknown field 'colour' in 'arms[0]'"),
])
def test_malformed_results_with_arms_are_refused(change, says):
    wire = msgpack.unpackb(encode(to_arms_message((1,), [fake(1.0)], "run-1", 7, 3, 0, "w-1")), raw=False)
    if "extra_in_arm" in change:
        wire["arms"][0]["colour"] = "red"
    else:
        wire.update(change)
    with pytest.raises(MessageError) as err:
        decode(msgpack.packb(wire, use_bin_type=True), Result)
    assert str(err.value).startswith(says), str(err.value)


# ------------------------------------------------------------------ the rules
def test_each_candidates_arms_are_grouped_by_the_batch_and_the_workers():
    assert arm_chunks(4, 1, 2) == [(0, 1), (2, 3)]  # one candidate keeps both workers busy
    assert arm_chunks(5, 1, 3) == [(0, 1), (2, 3), (4,)]  # near-equal runs, the longer first
    assert arm_chunks(3, 1, 8) == [(0,), (1,), (2,)]  # at most one job per arm
    assert arm_chunks(4, 12, 2) == [(0, 1, 2, 3)]  # many candidates, evenly: one job, one round trip, each
    assert arm_chunks(4, 11, 2) == [(0, 1), (2, 3)]  # 11 on 2 workers: cut finer, no worker idles at the end
    assert arm_chunks(8, 11, 2) == [(0, 1, 2, 3), (4, 5, 6, 7)]  # tasks/paper_5_1_robust.toml's batches
    assert arm_chunks(4, 2, 3) == [(0,), (1,), (2,), (3,)]  # 8 jobs on 3 workers end after 3 arms, not 4
    assert arm_chunks(4, 1, 0) == [(0, 1, 2, 3)]  # no worker yet: one job
    assert arm_chunks(64, 1, 1, max_per_job=10) == [tuple(range(0, 10)), *(tuple(range(a, a + 9)) for a in
                                                                         range(10, 64, 9))]  # the size of a result
    for n_arms in (1, 5, 64):
        for workers in (1, 2, 7, 200):
            chunks = arm_chunks(n_arms, 1, workers)
            assert [i for c in chunks for i in c] == list(range(n_arms))


def _result(batch: int, index: int, arms: tuple[int, ...], n_steps: int = 5, keep=(), steps_of=None) -> ResultIn:
    shapes = tuple(ArmShape(a, ((steps_of or {}).get(a, n_steps),), (1, 6), a in keep) for a in arms)
    return ResultIn("run-1", "w1", batch, index, 0, True, per_step_shape=() if arms else (n_steps,),
                    via_point_error_shape=() if arms else (1, 6), fingerprint=f"fp-{index}", result=index,
                    arms=shapes)


def test_the_dispatcher_accepts_only_the_jobs_arms_each_of_the_tasks_shapes():
    d = Dispatcher(DispatchConfig(verify_first=0, verify_rate=0.0), RunShape("run-1", 5, 1))
    d.handle(WorkerUp("w1"), 0.0)
    d.start_batch(1, 3, 0.0, keep=[False, True, False], arms=[(0, 1), (2, 3), ()])
    cases = [
        (_result(1, 0, (0,)), "result 1/0 reports arms [0], expected its job's [0, 1]"),
        (_result(1, 0, (1, 0)), "result 1/0 reports arms [1, 0], expected its job's [0, 1]"),
        (_result(1, 0, ()), "result 1/0 reports arms none, expected its job's [0, 1]"),
        (_result(1, 2, (0,)), "result 1/2 reports arms [0], expected its job's none"),
        (_result(1, 0, (0, 1), steps_of={1: 4}), "result 1/0 arm 1 has per_step (4,) and via_point_error (1, 6), "
                                                 "expected (5,) and (1, 6)"),
        (_result(1, 1, (2, 3), keep=(2,)), "result 1/1 without the execution asked for"),
    ]
    for event, says in cases:
        actions = d.handle(event, 0.1)
        assert [a.reason for a in actions if isinstance(a, Rejected)] == [says]
    assert d.counts["rejected"] == len(cases) and d.outstanding == 3
    for event in (_result(1, 0, (0, 1)), _result(1, 1, (2, 3), keep=(2, 3)), _result(1, 2, ())):
        assert not [a for a in d.handle(event, 0.2) if isinstance(a, Rejected)]
    assert d.done and d.results() == [0, 1, 2]


# ------------------------------------------------------------------ on the bus
class _Bus:
    """A test client on the router: publishes by hand, serves tasks, collects results."""

    def __init__(self, endpoint: str) -> None:
        from skillbus.bus.rollout_messages import TaskBlob
        from skillbus.bus.transport import serve_queries

        self._blob, self._serve = TaskBlob, serve_queries
        self.session = open_session(TransportConfig(connect=(endpoint,)))
        self.inbox: queue.Queue = queue.Queue()
        self.subs: list = []
        self.threads: list = []

    def serve_task(self, task) -> None:
        key = keys.task(task.digest())
        q = self.session.declare_queryable(key)
        blob = encode(self._blob(task.digest(), task.source, task.profile_override))
        t = threading.Thread(target=self._serve, args=(q, key, lambda: blob), daemon=True)
        t.start()
        self.threads.append((t, q))

    def close(self) -> None:
        for t, q in self.threads:
            q.undeclare()
            t.join(2)
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.mark.slow
@pytest.mark.processes
def test_a_job_with_arms_is_the_arms_roll_outs_in_process_bit_for_bit_stops_included(services):
    from skillbus.testing.harness import wait_for_queryable, wait_for_subscriber

    task = parse_task(ensemble_source(4, sim=LIMITED))
    nominal = parse_task(BASE, profile="ur5-cb3")  # no [uncertainty]
    weights = stopping_weights(task)
    endpoint = services.router()
    services.worker("w")
    bus = _Bus(endpoint)
    try:
        wid = wait_for(lambda: [keys.last(str(r.ok.key_expr)) for r in
                                bus.session.liveliness().get(keys.workers, timeout=2) if r.ok is not None],
                       10, "a worker token")[0]
        bus.subs.append(subscribe_to_queue(bus.session, keys.result("arms-run"), bus.inbox, "result"))
        bus.serve_task(task)
        bus.serve_task(nominal)
        wait_for_subscriber(endpoint, keys.result("arms-run"))
        wait_for_queryable(endpoint, keys.task(task.digest()))
        wait_for_queryable(endpoint, keys.task(nominal.digest()))
        wait_for_subscriber(bus.session, keys.job(wid))
        jobs = [
            Job("arms-run", 1, 0, 0, task.digest(), weights, False, (0, 1, 2, 3)),
            Job("arms-run", 1, 1, 0, task.digest(), weights, True, (1, 3)),
            Job("arms-run", 1, 2, 0, task.digest(), weights, False, (1, 4)),  # no arm 4 in 4 arms
            Job("arms-run", 1, 3, 0, nominal.digest(), weights, False, (0,)),  # a task without [uncertainty]
        ]
        for job in jobs:
            put(bus.session, keys.job(wid), encode(job))
        wire = msgpack.unpackb(encode(jobs[0]), raw=False)
        put(bus.session, keys.job(wid), msgpack.packb({**wire, "index": 4, "arms": [3, 1]}, use_bin_type=True))
        replies: dict[int, Result] = {}
        while len(replies) < 5:
            r = decode(bus.inbox.get(timeout=60)[2], Result)
            replies[r.index] = r
    finally:
        bus.close()
    here = [rollout(task.on_arm(a), weights, keep_execution=True) for a in task.arms]
    assert [h.stop is not None for h in here] == [False, True, False, False]  # a stop on arm 1 alone
    for index, arms in ((0, (0, 1, 2, 3)), (1, (1, 3))):
        r = replies[index]
        assert r.ok, r.error
        assert [a.arm for a in r.arms] == list(arms)
        got = arms_from_message(r)
        for i, g in zip(arms, got, strict=True):
            want = here[i]
            assert fingerprint(g) == fingerprint(want)  # per step, parts, via-point errors, tracking, stop
            assert np.array_equal(g.cost.per_step, want.cost.per_step) and g.stop == want.stop
            if index == 1:  # the execution asked for, of every arm
                assert np.array_equal(g.execution.q, want.execution.q)
                assert np.array_equal(g.q_commanded, want.q_commanded)
            else:
                assert g.execution is None
    assert replies[1].arms[0].stop.reason == "joint acceleration limit"
    assert not replies[2].ok and replies[2].error == (
        "job names arm 4 of task paper_5_1, whose ensemble has 4 arms; expected indices 0 to 3")
    assert not replies[3].ok and replies[3].error == (
        "job names arms [0] of task paper_5_1, which has no [uncertainty] ensemble; expected no arms")
    assert not replies[4].ok and replies[4].error == (
        "job rejected: field 'arms' is [3, 1], expected distinct indices in ascending order")


def _task_file(tmp_path: Path, name: str, source: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(source)
    return path


@pytest.mark.slow
@pytest.mark.processes
@pytest.mark.parametrize("algorithm, arms, n_rollouts, checker", [
    ("ilc", 3, 10, False),  # one candidate per update: its arms split over the two workers
    ("pi2", 2, 4, True),  # checked by a `skillbus checker` (jobs with arms to it too)
])
def test_ensemble_learning_on_two_workers_is_the_in_process_run(services, tmp_path, algorithm, arms, n_rollouts,
                                                                  checker):
    from skillbus.runs.folder import read_curve

    from ..test_distributed import finished_run

    source = ensemble_source(arms, sim=LIMITED if algorithm == "pi2" else 'profile = "ur5-cb3"\n',
                             n_rollouts=n_rollouts)
    path = _task_file(tmp_path, algorithm, source)
    services.router()
    services.worker("workers", n=2)
    extra: tuple[str, ...] = ()
    if checker:
        services.checker("ref-arms")
        extra = ("--checker", "ref-arms")
    out = tmp_path / "run"
    proc, _ = services.learner(path, out, "--updates", "2", "--algorithm", algorithm, "--seed", "0", *extra)
    meta, arrays = finished_run(proc, out, timeout=240)
    task = parse_task(source)
    ref = learn(task, algorithm, 0, demos=task_demos(task), max_updates=2)
    assert np.array_equal(arrays["weights"], ref.weights)
    curve = read_curve(out)
    assert [float(c) for c in curve["cost"]] == [r["cost"] for r in ref.curve]
    assert [float(c) for c in curve["via_point_error"]] == [r["via_point_error"] for r in ref.curve]
    assert meta["bus"]["rejected"] == 0 and meta["quarantined"] == []
    assert meta["bus"]["verified"] >= 2  # each worker's first job was checked, on its arms
    # Both workers served the run; how many jobs each got is timing (one may start after the other's first
    # credits), and changes no result.
    assert len(meta["bus"]["results_by_worker"]) == 2 and sum(meta["bus"]["results_by_worker"].values()) > 0
    if algorithm == "pi2":
        assert meta["bus"]["checker"]["kind"] == "remote"
        assert meta["protective_stops"] == sum(r["batch_stops"] for r in ref.curve)


class _Liar:
    """A worker session that rolls multi-arm jobs out honestly, here, and then lies on the
    last arm of each (its tracking error one ulp off): a worker wrong on one arm of many."""

    def __init__(self, endpoint: str, task, worker_id: str = "liar-1-aaaaaa", honest_first: int = 0,
                 every_arm: bool = False) -> None:
        self.session = open_session(TransportConfig(connect=(endpoint,)))
        self.task = task
        self.worker_id = worker_id
        self.honest_first = honest_first  # answers given right before the lies start
        self.every_arm = every_arm  # lie on every arm, not only the last
        self.inbox: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self.answered = 0
        self.arms_seen: list[tuple[int, ...]] = []
        self.token = self.session.liveliness().declare_token(keys.worker(worker_id))
        self.sub = subscribe_to_queue(self.session, keys.job(worker_id), self.inbox, "job")
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        last_credit = 0.0
        deadline = time.monotonic() + 300
        while not self.stop.is_set() and time.monotonic() < deadline:
            if time.monotonic() - last_credit > 0.2:
                put(self.session, keys.credit(self.worker_id),
                    encode(Credit(self.worker_id, 1, numeric_class=numeric_class())))
                last_credit = time.monotonic()
            try:
                _, _, payload = self.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            job = decode(payload, Job)
            self.arms_seen.append(job.arms)
            arms = self.task.arms
            rolled = [rollout(self.task.on_arm(arms[i]), job.weights, keep_execution=job.keep_execution)
                      for i in job.arms]
            if self.answered >= self.honest_first:
                for k in range(len(rolled)) if self.every_arm else (-1,):
                    rolled[k] = dataclasses.replace(rolled[k], tracking_error=np.nextafter(rolled[k].tracking_error, 1.0))
            answer = to_arms_message(job.arms, rolled, job.run_id, job.batch, job.index, job.attempt,
                                     self.worker_id, rollout_seconds=0.01)
            put(self.session, keys.result(job.run_id), encode(answer))
            self.answered += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=10)
        self.sub.undeclare()
        self.token.undeclare()
        self.session.close()


@pytest.mark.slow
@pytest.mark.processes
def test_a_worker_lying_on_one_arm_of_a_job_is_quarantined_and_changes_nothing(services, tmp_path):
    from ..test_distributed import finished_run

    source = ensemble_source(4)
    task = parse_task(source)
    path = _task_file(tmp_path, "ilc4", source)
    endpoint = services.router()
    services.worker("honest")
    liar = _Liar(endpoint, task)
    try:
        out = tmp_path / "run"
        proc, log = services.learner(path, out, "--updates", "1", "--algorithm", "ilc", "--seed", "0")
        meta, arrays = finished_run(proc, out, timeout=240)
    finally:
        liar.close()
    ref = learn(task, "ilc", 0, demos=task_demos(task), max_updates=1)
    assert np.array_equal(arrays["weights"], ref.weights)
    assert liar.answered >= 1 and all(len(arms) >= 2 for arms in liar.arms_seen)  # one arm wrong of several
    assert [q["worker"] for q in meta["quarantined"]] == ["liar-1-aaaaaa"]
    q = meta["quarantined"][0]
    assert q["worker_fingerprint"] != q["reference_fingerprint"]
    assert "worker liar-1-aaaaaa quarantined" in log.read_text()


@pytest.mark.processes
@pytest.mark.parametrize("remote", [False, True], ids=["local-checker", "remote-checker"])
def test_spot_checks_rerun_one_arm_of_a_job_and_catch_a_trusted_worker_that_turns_to_lying(services, remote):
    """Every result spot-checked (verify_rate 1) on jobs of 3 arms: an honest worker's are
    checked on one arm each (the checker rolls out a third of what the workers do) and used;
    a worker that answers its first (fully checked) job right and then lies on every arm is
    caught by a one-arm check, which asks for the whole job's reference, and quarantined. The
    batch is the in-process one, bit for bit."""
    from skillbus.bus.rollout_messages import Status
    from skillbus.learn.loop import InProcessEvaluator
    from skillbus_learner.bus import BusConfig, BusEvaluator

    task = parse_task(ensemble_source(6, n_rollouts=4))
    endpoint = services.router()
    services.worker("honest")
    if remote:  # a `skillbus checker` answering on the bus (learn --checker ID)
        services.checker("ref-spot")
    liar = _Liar(endpoint, task, honest_first=1, every_arm=True)
    session = open_session(TransportConfig(connect=(endpoint,)))
    try:
        weights = imitate(task, task_demos(task)).mean + 1e-3 * np.random.default_rng(3).standard_normal((4, task.n_weights))
        expected = InProcessEvaluator().evaluate(task, weights)
        status = Status.initial("spot", task.name, "pi2", state="running")
        evaluator = BusEvaluator(session, "spot", task,
                                 BusConfig(verify_rate=1.0, checker="ref-spot" if remote else None), status)
        asked: list[tuple[int, ...]] = []
        check = evaluator._checker.check

        def recording_check(batch, index, w, keep, arms=()):
            asked.append(tuple(arms))
            check(batch, index, w, keep, arms)

        evaluator._checker.check = recording_check  # what the checker was asked to roll out
        try:
            assert evaluator.wait_ready(60.0)
            got = [evaluator.evaluate(task, weights) for _ in range(2)]
            d = evaluator.dispatcher
        finally:
            evaluator.close()
    finally:
        liar.close()
        session.close()
    for batch in got:
        assert [fingerprint(r) for r in batch] == [fingerprint(r) for r in expected]
    assert liar.answered >= 2, "the liar got no job after its first"
    assert [q["worker"] for q in d.quarantined] == ["liar-1-aaaaaa"]
    assert d.counts["verify_mismatches"] == 1
    jobs = {arms for _, arms in evaluator._jobs}
    assert all(len(arms) > 1 for arms in jobs)
    one_arm = [a for a in asked if len(a) == 1]
    assert len(one_arm) >= len(asked) // 2  # the spot checks: one arm each
    assert any(a in jobs for a in asked)  # the first checks, and the liar's, of the whole job
