"""The sans-I/O dispatcher, rule by rule (skillbus.bus.dispatch's docstring), with a fake clock.

A roll-out's "result" here is a pure function of its index (``value(i)``), as a real one
is of (task, weights), and its fingerprint is that value's text: a lying worker returns
another value. ``Cluster`` plays workers with round trips and roll-out times on an event
queue, so whole batches run in simulated time, bounded in events.
"""

from __future__ import annotations

import heapq
import math

import pytest

from skillbus.bus.dispatch import (
    CreditIn,
    DispatchConfig,
    Dispatcher,
    Fail,
    Garbage,
    Incompatible,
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
)


def value(index: int) -> float:
    return 1000.0 + index


def fp(x: float) -> str:
    return repr(x)


def sends(actions) -> list[Send]:
    return [a for a in actions if isinstance(a, Send)]


def trusting(**kw) -> Dispatcher:
    """A dispatcher that trusts every worker (rules other than 8)."""
    return Dispatcher(DispatchConfig(verify_first=0, verify_rate=0.0, **kw))


def join(d: Dispatcher, worker: str, slots: int, queued: int, now: float, numeric_class: str = "") -> list:
    """A worker's token, then its credit (rule 1: a credit alone makes no worker)."""
    return d.on_alive(worker, now) + d.on_credit(worker, slots, queued, now, numeric_class)


def answer(d: Dispatcher, send: Send, now: float, result: float | None = None, ok: bool = True,
           rollout: float = 0.03, batch: int | None = None):
    x = value(send.index) if result is None else result
    return d.on_result(send.worker, d.batch if batch is None else batch, send.index, send.attempt, ok,
                       "" if ok else "boom", fp(x), x, now, rollout)


# ---------------------------------------------------------------- rule 1: liveliness
def test_a_gone_workers_roll_outs_go_to_another_worker():
    d = trusting()
    d.on_alive("a", 0.0)
    join(d, "b", 2, 0, 0.0)  # room for a second roll-out
    first = sends(d.start_batch(1, 2, 0.0))
    assert sorted(s.worker for s in first) == ["a", "b"]
    on_a = [s for s in first if s.worker == "a"][0]
    again = sends(d.on_gone("a", 0.1))
    assert again == [Send("b", on_a.index, on_a.attempt + 1)]
    assert d.counts["redispatched"] == 1


def test_a_late_credit_does_not_revive_a_gone_worker_but_a_new_token_does():
    # Regression for 9faa1d5: a credit sent before the token vanished, delivered after.
    d = trusting()
    d.on_alive("a", 0.0)
    d.on_gone("a", 1.0)
    assert d.on_credit("a", 2, 0, 1.1) == []
    assert d.usable() == []
    assert sends(d.start_batch(1, 1, 1.2)) == []  # nothing goes to a dead worker
    resumed = sends(d.on_alive("a", 2.0))
    assert resumed == [Send("a", 0, 0)]


# ---------------------------------------------------------------- rule 2: credits
def test_a_credit_never_overwrites_the_learners_count_of_jobs_in_flight():
    d = trusting()
    join(d, "a", 2, 0, 0.0)
    first = sends(d.start_batch(1, 6, 0.0))
    assert len(first) == 2  # its capacity
    # A credit sent before the jobs arrived ("2 free") crosses them on the wire: no more jobs.
    assert sends(d.on_credit("a", 2, 0, 0.01)) == []
    assert len(d.workers["a"].in_flight) == 2
    nxt = sends(answer(d, first[0], 0.03))  # back after its 30 ms roll-out: no round trip to cover
    assert len(nxt) == 1 and len(d.workers["a"].in_flight) == 2


# ---------------------------------------------------------------- rule 3: windows
def test_window_grows_to_the_bandwidth_delay_product_and_is_capped():
    d = trusting(max_window=16)
    join(d, "far", 2, 0, 0.0)
    s = sends(d.start_batch(1, 40, 0.0))
    assert len(s) == 2
    # Its first result comes back after 330 ms of which 30 ms were the roll-out: rtt 0.3 s.
    more = sends(answer(d, s[0], 0.33, rollout=0.03))
    stats = d.workers["far"]
    assert stats.rtt == pytest.approx(0.3) and stats.rollout == pytest.approx(0.03)
    assert stats.window(16) == 12  # 2 slots + ceil(0.3 / 0.03)
    assert len(stats.in_flight) == 12 and len(more) == 11
    assert stats.window(8) == 8


# ---------------------------------------------------------------- rule 4: placement
class Cluster:
    """Workers with a round trip and a roll-out time, serving one at a time, in simulated time."""

    def __init__(self, d: Dispatcher, workers: dict[str, tuple[float, float]], liars: dict | None = None):
        self.d = d
        self.spec = workers  # name -> (rtt, rollout)
        self.liars = liars or {}
        self.events: list = []
        self.busy_until = dict.fromkeys(workers, 0.0)
        self.seq = 0
        self.sent: dict[str, int] = dict.fromkeys(workers, 0)
        self.max_in_flight: dict[str, int] = dict.fromkeys(workers, 0)
        self.verifies = 0
        self.now = 0.0

    def push(self, t: float, kind: str, payload) -> None:
        self.seq += 1
        heapq.heappush(self.events, (t, self.seq, kind, payload))

    def apply(self, actions) -> None:
        for a in actions:
            if isinstance(a, Send):
                rtt, roll = self.spec[a.worker]
                self.sent[a.worker] += 1
                self.max_in_flight[a.worker] = max(self.max_in_flight[a.worker], len(self.d.workers[a.worker].in_flight))
                start = max(self.now + rtt / 2, self.busy_until[a.worker])
                self.busy_until[a.worker] = start + roll
                self.push(start + roll + rtt / 2, "result", (a, roll, self.d.batch, start - (self.now + rtt / 2)))
            elif isinstance(a, Verify):
                self.verifies += 1
                self.push(self.now + 0.03, "reference", a.index)
            elif isinstance(a, Fail):
                raise AssertionError(a.message)

    def run_batch(self, batch: int, n: int, max_events: int = 100_000) -> float:
        start = self.now
        self.apply(self.d.start_batch(batch, n, self.now))
        for _ in range(max_events):
            if self.d.done:
                return self.now - start
            deadline = self.d.next_deadline()
            if deadline is not None:  # the adapter ticks at least every 0.2 s; here every 50 ms
                deadline = min(deadline, self.now + 0.05)
            if self.events and (deadline is None or self.events[0][0] <= deadline):
                self.now, _, kind, payload = heapq.heappop(self.events)
                if kind == "result":
                    send, roll, sent_batch, held = payload
                    x = self.liars.get(send.worker, lambda i: value(i))(send.index)
                    self.apply(self.d.on_result(send.worker, sent_batch, send.index, send.attempt, True, "", fp(x),
                                                x, self.now, roll, held))
                else:
                    self.apply(self.d.on_reference(payload, fp(value(payload)), value(payload), self.now))
            elif deadline is not None:
                self.now = deadline
                self.apply(self.d.on_tick(self.now))
            else:
                raise AssertionError("stuck: nothing in flight and the batch is not done")
        raise AssertionError("the batch did not finish within the event bound")


def test_a_slow_remote_worker_never_holds_up_a_batch_the_local_one_finishes_sooner():
    local_only = Cluster(trusting(), {"local": (0.001, 0.03)})
    for w in local_only.spec:
        join(local_only.d, w, 2, 0, 0.0)
    alone = [local_only.run_batch(b, 10) for b in range(1, 6)]
    both = Cluster(trusting(), {"local": (0.001, 0.03), "remote": (0.6, 0.03)})
    for w in both.spec:
        join(both.d, w, 2, 0, 0.0)
    together = [both.run_batch(b, 10) for b in range(1, 6)]
    # The first batch tries the remote worker (never measured); once measured it only gets
    # work when it would finish it sooner, so later batches are as fast as the local alone.
    assert sum(together[1:]) <= 1.01 * sum(alone[1:])
    assert all(r == value(i) for i, r in enumerate(both.d.results()))


def test_a_remote_worker_helps_when_the_batch_is_long_enough():
    alone = Cluster(trusting(), {"local": (0.001, 0.03)})
    join(alone.d, "local", 2, 0, 0.0)
    t_alone = sum(alone.run_batch(b, 100) for b in range(1, 4))
    both = Cluster(trusting(), {"local": (0.001, 0.03), "remote": (0.3, 0.03)})
    for w in both.spec:
        join(both.d, w, 2, 0, 0.0)
    t_both = sum(both.run_batch(b, 100) for b in range(1, 4))
    assert t_both < 0.8 * t_alone
    assert both.sent["remote"] > 0


def _run_time(workers: dict[str, tuple[float, float]], batches: int = 10, size: int = 11) -> float:
    c = Cluster(trusting(), workers)
    for w in c.spec:
        join(c.d, w, 1, 0, 0.0)
    return sum(c.run_batch(b, size) for b in range(1, batches + 1))


@pytest.mark.parametrize("rtt, least", [(0.02, 1.7), (0.3, 1.0), (0.6, 0.95), (1.0, 0.95)])
def test_adding_a_remote_worker_never_slows_a_run_of_the_dispatcher(rtt, least):
    """Issue 14's targets for the dispatch alone, first batches included (its probes):
    a run of 10 updates of 11 roll-outs (40 ms each; the local worker at 7 ms round trip,
    as measured on this machine), one local worker, then the same plus one at ``rtt``.
    docs/benchmarks.md section 8 gives the figures (1.79x, 1.13x, 0.995x, 0.995x)."""
    local = {"local": (0.007, 0.04)}
    speed_up = _run_time(local) / _run_time({**local, "remote": (rtt, 0.04)})
    assert speed_up >= least


# ---------------------------------------------------------------- rule 5: deadlines
def test_a_roll_out_past_its_deadline_is_sent_again_and_the_first_result_wins():
    d = trusting(rollout_timeout=1.0, backup_tasks=False)
    join(d, "a", 1, 0, 0.0)
    join(d, "b", 1, 0, 0.0)
    first = sends(d.start_batch(1, 1, 0.0))
    assert len(first) == 1
    late = first[0]
    assert d.next_deadline() == pytest.approx(1.0)
    again = sends(d.on_tick(1.0))
    assert len(again) == 1 and again[0].attempt == 1
    answer(d, again[0], 1.05)
    assert d.done and d.results() == [value(0)]
    answer(d, late, 1.5)  # the stalled worker's late result
    assert d.counts["duplicates"] == 1 and d.results() == [value(0)]


# ---------------------------------------------------------------- rule 6: backup tasks
def test_backup_tasks_duplicate_a_stalled_roll_out_and_are_never_accepted_twice():
    c = Cluster(trusting(), {"a": (0.001, 0.03), "b": (0.001, 0.03)})
    for w in c.spec:
        join(c.d, w, 1, 0, 0.0)
    c.run_batch(1, 4)  # both measured at 30 ms
    c.spec["b"] = (0.001, 2.0)  # then b stalls (a busy machine) for its next roll-out
    took = c.run_batch(2, 4)
    assert c.d.counts["backups"] >= 1 and c.d.counts["backup_wins"] >= 1
    assert took < 0.5  # a duplicated b's roll-out instead of waiting 2 s for it
    assert c.d.results() == [value(i) for i in range(4)]
    # b's own result comes back later: counted as a duplicate, never accepted again.
    for _ in range(100):
        if not c.events:
            break
        c.now, _, kind, (send, roll, sent_batch, _held) = heapq.heappop(c.events)
        c.d.on_result(send.worker, sent_batch, send.index, send.attempt, True, "", fp(-1.0), -1.0, c.now, roll)
    assert c.d.counts["duplicates"] >= 1
    assert c.d.results() == [value(i) for i in range(4)]


# ---------------------------------------------------------------- rule 7: acceptance
def test_results_from_a_worker_not_sent_that_roll_out_are_rejected():
    d = trusting()
    join(d, "a", 1, 0, 0.0)
    join(d, "eve", 1, 0, 0.0)
    s = [x for x in sends(d.start_batch(1, 2, 0.0)) if x.worker == "a"][0]
    d.on_result("eve", 1, s.index, s.attempt, True, "", fp(0.0), 0.0, 0.01)  # forged under its own id
    d.on_result("mallory", 1, s.index, s.attempt, True, "", fp(0.0), 0.0, 0.01)  # unknown id
    assert d.counts["rejected"] == 2 and not d._done[s.index]


def test_error_results_are_retried_and_a_roll_out_failing_every_attempt_fails_the_run():
    d = trusting(max_attempts=3)
    join(d, "a", 1, 0, 0.0)
    s = sends(d.start_batch(1, 1, 0.0))[0]
    for attempt in range(2):
        nxt = sends(answer(d, s, 0.1 * (attempt + 1), ok=False))
        assert nxt == [Send("a", 0, attempt + 1)]
        s = nxt[0]
    failed = answer(d, s, 0.5, ok=False)
    assert len(failed) == 1 and isinstance(failed[0], Fail)
    assert "roll-out 0 of batch 1 failed 3 times" in failed[0].message


def test_forged_error_results_never_fail_a_run_the_learners_own_roll_out_settles_them():
    # Anyone may put an error result under an honest worker's id: believed only if the
    # learner's own roll-out fails too (rule 7, corroborate_errors).
    d = trusting(max_attempts=2, corroborate_errors=True)
    join(d, "a", 1, 0, 0.0)
    s = sends(d.start_batch(1, 1, 0.0))[0]
    actions = answer(d, s, 0.1, ok=False)  # a forger answers first, in a's name
    assert Verify(0) in actions and not any(isinstance(a, Fail) for a in actions)
    for attempt in range(1, 6):  # every re-dispatch is forged too: still no Fail
        again = sends(actions)
        actions = answer(d, again[0], 0.1 + attempt, ok=False) if again else []
        assert not any(isinstance(a, Fail) for a in actions)
    assert d.counts["verified"] == 1 and not d.done  # one reference asked for, whatever the count
    d.on_reference(0, fp(value(0)), value(0), 9.0)
    assert d.done and d.results() == [value(0)]
    assert {e["kind"] for e in d.spoofed} == {"error"} and len(d.spoofed) == d.counts["errors"] == 2
    assert all(e["contradicted_by"] == "the learner's own roll-out" and e["worker"] == "a" for e in d.spoofed)


def test_an_error_result_contradicted_by_an_accepted_result_counts_as_spoofed():
    d = trusting(corroborate_errors=True)
    join(d, "a", 2, 0, 0.0)
    join(d, "b", 2, 0, 0.0)
    s = sends(d.start_batch(1, 1, 0.0))[0]
    redo = sends(answer(d, s, 0.1, ok=False))
    answer(d, redo[0], 0.2)  # the re-dispatch's honest answer
    assert d.done and d.results() == [value(0)]
    assert [(e["kind"], e["contradicted_by"]) for e in d.spoofed] == [("error", f"{redo[0].worker}'s result")]
    d.on_reference(0, fp(value(0)), value(0), 0.3)  # the reference asked for comes late: nothing changes
    assert d.results() == [value(0)] and len(d.spoofed) == 1


def test_an_error_the_learners_own_roll_out_shares_fails_the_run_naming_both():
    d = trusting(corroborate_errors=True)
    join(d, "a", 1, 0, 0.0)
    s = sends(d.start_batch(1, 1, 0.0))[0]
    answer(d, s, 0.1, ok=False)
    failed = d.on_reference_failed(0, "ValueError: the roll-out's cost is not finite", 0.2)
    assert len(failed) == 1 and isinstance(failed[0], Fail)
    assert "learner's own roll-out" in failed[0].message and "not finite" in failed[0].message
    assert "1 error result(s) agree: a (attempt 0): boom" in failed[0].message


# ---------------------------------------------------------------- rule 1 again: ghosts
def test_credits_without_a_token_make_no_worker_and_a_later_token_takes_its_credit():
    d = trusting()
    join(d, "real", 1, 0, 0.0)
    for i in range(500):  # 500 credits for 200 ids that never had a token
        assert d.on_credit(f"ghost-{i % 200}", 64, 0, 0.0) == []
    assert d.usable() == ["real"] and sorted(d.workers) == ["real"]
    assert d.counts["credits_without_token"] == 500
    started = sends(d.start_batch(1, 4, 0.0))
    assert {x.worker for x in started} == {"real"}
    # A credit that overtook its token is not lost: the token brings it in.
    d.on_credit("late-token", 3, 0, 0.1, "class-a")
    d.on_alive("late-token", 0.2)
    assert d.workers["late-token"].slots == 3 and d.workers["late-token"].numeric_class == "class-a"
    # Bounded: a flood of ids keeps only the newest.
    for i in range(5000):
        d.on_credit(f"flood-{i}", 1, 0, 0.3)
    assert len(d._unannounced) <= 1024


# ---------------------------------------------------------------- rule 10: numeric class
def test_only_workers_of_the_runs_numeric_class_get_jobs_the_others_are_named():
    d = trusting()
    join(d, "same", 2, 0, 0.0, "x86_64/pinned")
    join(d, "other", 2, 0, 0.0, "aarch64/native")
    join(d, "old", 2, 0, 0.0)  # announces no class
    d.on_alive("quiet", 0.0)  # no credit yet: class unknown
    d.set_run_class("x86_64/pinned", 0.0)
    assert d.usable() == ["same"]
    assert d.incompatible() == {"old": "", "other": "aarch64/native"}
    assert d.unannounced() == ["quiet"]
    todo = sends(d.start_batch(1, 6, 0.0))
    for step in range(20):  # bounded: 6 roll-outs, 2 at a time
        assert {x.worker for x in todo} <= {"same"}
        if not todo:
            break
        x, todo = todo[0], todo[1:]
        todo += sends(answer(d, x, 0.1 * (step + 1)))
    assert d.done and d.results() == [value(i) for i in range(6)]
    # The quiet worker announces the run's class: it takes part from then on.
    d.on_credit("quiet", 2, 0, 1.0, "x86_64/pinned")
    assert sorted(d.usable()) == ["quiet", "same"] and d.unannounced() == []


def test_without_a_run_class_every_class_is_accepted():
    d = trusting()
    join(d, "a", 1, 0, 0.0, "one")
    join(d, "b", 1, 0, 0.0, "two")
    assert sorted(d.usable()) == ["a", "b"] and d.incompatible() == {}


def test_results_of_another_batch_are_late_duplicates():
    d = trusting()
    join(d, "a", 1, 0, 0.0)
    s = sends(d.start_batch(1, 1, 0.0))[0]
    d.start_batch(2, 1, 0.1)
    answer(d, s, 0.2, batch=1)
    assert d.counts["duplicates"] == 1 and not d.done


# ---------------------------------------------------------------- rule 8: trust
def test_an_untrusted_workers_results_wait_for_one_check_then_flow():
    d = Dispatcher(DispatchConfig(verify_first=1, verify_rate=0.0))
    join(d, "a", 4, 0, 0.0)
    started = d.start_batch(1, 4, 0.0)
    s = sends(started)
    # One check at a time, started with the first job (computed while the worker computes).
    assert [a for a in started if isinstance(a, Verify)] == [Verify(0)]
    checks = [a for x in s for a in answer(d, x, 0.05) if isinstance(a, Verify)]
    assert checks == []  # already out; every result is held meanwhile
    assert not any(d._done)
    d.on_reference(0, fp(value(0)), value(0), 0.1)
    assert d.done and d.results() == [value(i) for i in range(4)]
    assert d.workers["a"].trusted
    # Trusted: the next batch's results are used at once (no spot check at rate 0).
    s = sends(d.start_batch(2, 2, 0.2))
    assert not [a for x in s for a in answer(d, x, 0.25) if isinstance(a, Verify)]
    assert d.done


def test_a_lying_worker_is_quarantined_its_results_discarded_and_rolled_out_again():
    d = Dispatcher(DispatchConfig(verify_first=1, verify_rate=0.0))
    join(d, "honest", 2, 0, 0.0)
    join(d, "liar", 2, 0, 0.0)
    out = d.start_batch(1, 4, 0.0)
    s = sends(out)
    for x in s:
        out += answer(d, x, 0.05, result=0.0 if x.worker == "liar" else None)  # zero-cost forgeries
    checks = [a.index for a in out if isinstance(a, Verify)]
    assert len(checks) == 2  # one per worker, started with its first job
    actions = []
    for i in checks:
        actions += d.on_reference(i, fp(value(i)), value(i), 0.1)
    q = [a for a in actions if isinstance(a, Quarantine)]
    assert [a.worker for a in q] == ["liar"]
    assert q[0].evidence["worker_fingerprint"] == fp(0.0)
    assert d.quarantined[0]["worker"] == "liar"
    again = sends(actions)
    assert again and all(a.worker == "honest" for a in again)
    for a in again:
        answer(d, a, 0.2)
    assert d.done and d.results() == [value(i) for i in range(4)]
    # The liar gets no more work and its results are refused.
    s2 = sends(d.start_batch(2, 4, 0.3))
    assert {a.worker for a in s2} == {"honest"}


def test_spot_checks_of_a_trusted_worker_hold_the_result_until_checked():
    d = Dispatcher(DispatchConfig(verify_first=0, verify_rate=1.0))
    join(d, "a", 1, 0, 0.0)
    d.workers["a"].trusted = True
    started = d.start_batch(1, 1, 0.0)
    s = sends(started)[0]
    assert [a for a in started if isinstance(a, Verify)] == [Verify(0)]  # chosen, and started, when sent
    assert answer(d, s, 0.05, result=5.0) == []
    assert not d.done  # held until its reference comes
    actions = d.on_reference(0, fp(value(0)), value(0), 0.1)
    assert any(isinstance(a, Quarantine) for a in actions)
    assert d.done and d.results() == [value(0)]  # the reference stands; the lie never counts


def test_the_default_check_rate_costs_few_roll_outs():
    """Cost of trust at the defaults: every worker's first result, then 5 %."""
    c = Cluster(Dispatcher(DispatchConfig()), {f"w{i}": (0.001, 0.03) for i in range(4)})
    for w in c.spec:
        join(c.d, w, 2, 0, 0.0)
    n_batches, n = 50, 10
    for b in range(1, n_batches + 1):
        c.run_batch(b, n)
        assert c.d.results() == [value(i) for i in range(n)]
    total = n_batches * n
    assert c.verifies <= 4 + 0.1 * total  # measured: see docs/benchmarks.md
    assert c.verifies >= 4


# ---------------------------------------------------------------- scale
def test_64_workers_at_100_ms_run_every_roll_out_exactly_once_within_their_windows():
    workers = {f"w{i:02d}": (0.1, 0.03 + 0.001 * (i % 7)) for i in range(64)}
    c = Cluster(Dispatcher(DispatchConfig(verify_first=1, verify_rate=0.05)), workers,
                liars={"w13": lambda i: -1.0})
    for w in workers:
        join(c.d, w, 2, 0, 0.0)
    for b in range(1, 21):
        c.run_batch(b, 200)
        assert c.d.results() == [value(i) for i in range(200)]
    for w in c.d.workers:
        assert c.max_in_flight[w] <= c.d.config.max_window
    assert [q["worker"] for q in c.d.quarantined] == ["w13"]
    assert c.d.workers["w13"].quarantined


def test_config_is_validated():
    with pytest.raises(ValueError, match="verify_rate"):
        DispatchConfig(verify_rate=1.5)
    with pytest.raises(ValueError, match="max_window"):
        DispatchConfig(max_window=0)
    assert math.isclose(DispatchConfig().verify_rate, 0.05)


def test_two_different_answers_under_one_id_are_settled_by_the_reference_and_the_id_kept():
    d = Dispatcher(DispatchConfig(verify_first=1, verify_rate=0.0))
    join(d, "x", 1, 0, 0.0)
    started = d.start_batch(1, 1, 0.0)
    s = sends(started)[0]
    assert [a for a in started if isinstance(a, Verify)] == [Verify(0)]  # x is not trusted yet
    # The eavesdropper answers first in x's name, then x itself.
    assert answer(d, s, 0.01, result=0.0) == []  # held: its check is out
    assert answer(d, s, 0.03) == []  # held with its alternative
    d.on_reference(0, fp(value(0)), value(0), 0.05)
    assert d.done and d.results() == [value(0)]
    assert not d.quarantined and d.workers["x"].spoofed
    assert d.spoofed[0]["worker"] == "x" and d.spoofed[0]["forged_fingerprint"] == fp(0.0)
    # From now on every result under x is checked, and a forged one never counts.
    started = d.start_batch(2, 1, 0.1)
    s2 = sends(started)[0]
    assert [a for a in started if isinstance(a, Verify)] == [Verify(0)]
    assert answer(d, s2, 0.11, result=-5.0) == []
    d.on_reference(0, fp(value(0)), value(0), 0.15)
    assert d.results() == [value(0)] and not d.quarantined


def test_an_impersonated_worker_quarantined_first_is_rehabilitated_by_its_own_right_answer():
    d = Dispatcher(DispatchConfig(verify_first=1, verify_rate=0.0))
    join(d, "x", 1, 0, 0.0)
    join(d, "y", 1, 0, 0.0)
    s = [a for a in sends(d.start_batch(1, 2, 0.0)) if a.worker == "x"][0]
    answer(d, s, 0.01, result=0.0)  # forged in x's name
    actions = d.on_reference(s.index, fp(value(s.index)), value(s.index), 0.02)  # the check beats x's answer
    assert any(isinstance(a, Quarantine) for a in actions) and d.workers["x"].quarantined
    answer(d, s, 0.03)  # x's own, right answer to that very job
    assert not d.workers["x"].quarantined and d.workers["x"].spoofed and not d.quarantined
    assert d.spoofed and d.spoofed[0]["worker"] == "x"


def test_a_check_starts_with_its_job_so_a_checked_result_waits_little():
    """Rule 8: which results are checked is known when their jobs are sent."""
    def batch_times(cfg):
        c = Cluster(Dispatcher(cfg), {"a": (0.001, 0.03), "b": (0.001, 0.03)})
        for w in c.spec:
            join(c.d, w, 2, 0, 0.0)
        return [c.run_batch(b, 10) for b in range(1, 21)], c

    checked, c = batch_times(DispatchConfig(verify_first=1, verify_rate=0.2))
    trusting_times, _ = batch_times(DispatchConfig(verify_first=0, verify_rate=0.0))
    assert c.d.results() == [value(i) for i in range(10)]
    assert c.verifies >= 2 + 10  # both first results, then about 20 % of 200
    # The Cluster computes a reference in 30 ms, as long as a roll-out: started at send
    # time it is ready when the result comes, so the checks add (almost) no wall time.
    assert sum(checked[1:]) < 1.05 * sum(trusting_times[1:])


def test_an_impersonated_untrusted_worker_never_stalls_the_batch():
    """Regression (the eavesdropper run that hung, tests/bus/test_trust.py): the check of x's
    first job started when it was sent; every job got a forged answer under x's id and
    then x's own; the check came back last. Settling the first as spoofed must go on to
    x's other held results: it once left them waiting for a check nothing would start."""
    d = Dispatcher(DispatchConfig(verify_first=1, verify_rate=0.0))
    join(d, "x", 4, 0, 0.0)
    started = d.start_batch(1, 3, 0.0)
    s = sends(started)
    assert [a.index for a in started if isinstance(a, Verify)] == [0]
    actions = []
    for x in s:
        if x.index < 2:  # the eavesdropper, first; its answer to job 2 was refused on arrival
            actions += answer(d, x, 0.02, result=0.0)  # (a keep_execution job answered without one)
        actions += answer(d, x, 0.03)  # x itself
    actions += d.on_reference(0, fp(value(0)), value(0), 0.05)  # it comes back last
    for _ in range(20):  # bounded: answer every check asked for
        asked = [a.index for a in actions if isinstance(a, Verify)]
        if not asked:
            break
        actions = []
        for i in asked:
            actions += d.on_reference(i, fp(value(i)), value(i), 0.1)
    assert d.done and d.results() == [value(i) for i in range(3)]
    assert not d.quarantined and d.workers["x"].spoofed and d.workers["x"].trusted


# ---------------------------------------------------------------- the typed face: handle()
def _result(d: Dispatcher, send: Send, **kw) -> ResultIn:
    fields = dict(run_id="run-1", worker=send.worker, batch=d.batch, index=send.index, attempt=send.attempt, ok=True,
                  per_step_shape=(5,), via_point_error_shape=(1, 6), has_execution=False,
                  fingerprint=fp(value(send.index)), result=value(send.index))
    return ResultIn(**{**fields, **kw})


def test_the_rules_of_acceptance_are_the_cores_under_its_clock():
    d = Dispatcher(DispatchConfig(verify_first=0, verify_rate=0.0), RunShape("run-1", n_steps=5, n_via_points=1))
    d.handle(WorkerUp("a"), 0.0)
    actions = d.handle(CreditIn("a", "b", 2), 0.0)  # a credit on a's key naming b
    assert [type(a) for a in actions] == [Rejected] and "naming worker b" in actions[0].reason
    d.handle(CreditIn("a", "a", 2), 0.0)
    sends_ = sends(d.start_batch(1, 2, 0.0, keep=[False, True]))
    first, second = sorted(sends_, key=lambda s: s.index)
    for bad, why in [(_result(d, first, run_id="run-2"), "for run run-2"),
                     (_result(d, first, per_step_shape=(4,)), "per_step (4,)"),
                     (_result(d, first, via_point_error_shape=(2, 6)), "via_point_error (2, 6)"),
                     (_result(d, second), "without the execution asked for")]:
        out = d.handle(bad, 0.1)
        assert [type(a) for a in out] == [Rejected] and why in out[0].reason, (why, out)
    assert d.handle(Garbage("result", "skillbus/result/run-1", "not msgpack"), 0.1)[0].what == "result"
    assert d.counts["rejected"] == 6 and not any(d._done)
    d.handle(_result(d, first), 0.2)
    d.handle(_result(d, second, has_execution=True), 0.2)
    assert d.done and d.results() == [value(0), value(1)]


def test_handle_says_why_a_roll_out_goes_again():
    d = Dispatcher(DispatchConfig(verify_first=0, verify_rate=0.0, rollout_timeout=1.0))
    d.handle(WorkerUp("a"), 0.0)
    d.handle(WorkerUp("b"), 0.0)
    out = sends(d.start_batch(1, 2, 0.0))
    on_a = [s for s in out if s.worker == "a"][0]
    gone = d.handle(WorkerDown("a"), 0.1)
    assert Redispatched(on_a.index, "gone", "a") in gone
    late = d.handle(Tick(), 5.0)  # b's roll-out passed its deadline
    assert any(isinstance(a, Redispatched) and a.reason == "deadline" and a.worker == "b" for a in late)


def test_handle_reports_spoofed_answers_and_incompatible_workers_once():
    d = Dispatcher(DispatchConfig(verify_first=0, verify_rate=0.0, corroborate_errors=True))
    d.handle(WorkerUp("a"), 0.0)
    d.handle(CreditIn("a", "a", 1, numeric_class="x86"), 0.0)
    d.handle(WorkerUp("arm"), 0.0)
    d.set_run_class("x86", 0.0)
    told = d.handle(CreditIn("arm", "arm", 1, numeric_class="aarch64"), 0.0)
    assert Incompatible("arm", "aarch64") in told
    assert not any(isinstance(a, Incompatible) for a in d.handle(CreditIn("arm", "arm", 2, numeric_class="aarch64"),
                                                                  0.1))
    (s,) = sends(d.start_batch(1, 1, 0.2))
    asked = d.handle(ResultIn("run", "a", 1, s.index, s.attempt, ok=False, error="forged"), 0.3)
    assert Verify(0) in asked
    settled = d.handle(ReferenceIn(1, 0, fp(value(0)), value(0)), 0.4)
    assert [a.evidence["kind"] for a in settled if isinstance(a, Spoofed)] == ["error"]
    assert d.done and d.results() == [value(0)]
    assert d.handle(ReferenceFailed(None, -1, "the checker is gone"), 0.5) == [
        Fail("the learner's checker failed: the checker is gone")]


# ---------------------------------------------------------------- rule 8: spot checks of some arms
def _armed(verify_arms: int = 1) -> tuple[Dispatcher, Send, list]:
    """A trusted worker, every result spot-checked, one job of 6 arms."""
    d = Dispatcher(DispatchConfig(verify_first=0, verify_rate=1.0, verify_arms=verify_arms, seed=7))
    join(d, "a", 1, 0, 0.0)
    d.workers["a"].trusted = True
    started = d.start_batch(1, 1, 0.0, arms=[(0, 1, 2, 3, 4, 5)])
    return d, sends(started)[0], [a for a in started if isinstance(a, Verify)]


def _arm_fps(lie_on: int | None = None) -> tuple[str, ...]:
    return tuple(f"arm{j}" + ("-lie" if j == lie_on else "") for j in range(6))


def _answer_arms(d: Dispatcher, s: Send, now: float, lie_on: int | None = None) -> list:
    fps = _arm_fps(lie_on)
    return d.on_result(s.worker, d.batch, s.index, s.attempt, True, "", "|".join(fps), fps, now, 0.03,
                       arm_fingerprints=fps)


def test_a_spot_check_of_a_trusted_workers_job_with_arms_reruns_one_arm_and_a_match_uses_the_result():
    d, s, verifies = _armed()
    assert len(verifies) == 1 and len(verifies[0].arms) == 1  # started with the job, one arm drawn
    arm = verifies[0].arms[0]
    assert _answer_arms(d, s, 0.05) == [] and not d.done  # held until the arm's reference comes
    d.on_partial_reference(0, {arm: f"arm{arm}"}, 0.1)
    assert d.done and d.results() == [_arm_fps()] and not d.quarantined
    assert d.counts["verified"] == 1
    # The draw is the seed's: another seed draws other arms for some jobs, the same seed the same.
    again, _, same = _armed()
    assert same == verifies
    drawn = set()
    for seed in range(20):
        e = Dispatcher(DispatchConfig(verify_first=0, verify_rate=1.0, seed=seed))
        join(e, "a", 1, 0, 0.0)
        e.workers["a"].trusted = True
        drawn |= {v.arms for v in e.start_batch(1, 1, 0.0, arms=[(0, 1, 2, 3, 4, 5)]) if isinstance(v, Verify)}
    assert len(drawn) > 3


def test_a_spot_checked_arm_that_differs_asks_for_the_whole_job_and_the_full_rules_decide():
    d, s, verifies = _armed()
    arm = verifies[0].arms[0]
    _answer_arms(d, s, 0.05, lie_on=arm)
    actions = d.on_partial_reference(0, {arm: f"arm{arm}"}, 0.1)
    assert [a for a in actions if isinstance(a, Verify)] == [Verify(0)]  # every arm now
    assert not d.done
    truth = _arm_fps()
    actions = d.on_reference(0, "|".join(truth), truth, 0.2)
    assert any(isinstance(a, Quarantine) for a in actions)
    assert d.done and d.results() == [truth]  # the reference stands; the lie never counts


def test_a_lie_on_an_arm_the_spot_check_did_not_draw_passes_it_as_the_docs_say():
    """The price of checking one arm of six: a lie on one other arm goes through that check
    (with every arm checked, it would not)."""
    d, s, verifies = _armed()
    other = next(j for j in range(6) if j not in verifies[0].arms)
    _answer_arms(d, s, 0.05, lie_on=other)
    d.on_partial_reference(0, {a: f"arm{a}" for a in verifies[0].arms}, 0.1)
    assert d.done and not d.quarantined
    full, s, verifies = _armed(verify_arms=0)
    assert verifies == [Verify(0)]  # verify_arms = 0: every arm


def test_first_checks_and_checks_of_an_impersonated_id_rerun_every_arm():
    first = Dispatcher(DispatchConfig(verify_first=1, verify_rate=1.0, seed=7))
    join(first, "a", 1, 0, 0.0)
    started = first.start_batch(1, 2, 0.0, arms=[(0, 1, 2), (3, 4, 5)])
    assert [a for a in started if isinstance(a, Verify)] == [Verify(0)]  # untrusted: the whole first job
    spoofed = Dispatcher(DispatchConfig(verify_first=0, verify_rate=1.0, seed=7))
    join(spoofed, "a", 1, 0, 0.0)
    spoofed.workers["a"].trusted = spoofed.workers["a"].spoofed = True
    started = spoofed.start_batch(1, 1, 0.0, arms=[(0, 1, 2, 3, 4, 5)])
    assert [a for a in started if isinstance(a, Verify)] == [Verify(0)]  # another session answers as it: all


def test_verify_arms_is_validated():
    with pytest.raises(Exception, match="verify_arms is -1"):
        DispatchConfig(verify_arms=-1)
