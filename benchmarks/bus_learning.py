""".venv/bin/python benchmarks/bus_learning.py [--updates 20] [--repeats 2] [--task tasks/paper_5_1.toml]

Whole learning runs, same run, same roll-outs: in-process, a multiprocessing Pool(2), Ray
ActorPool(2) and the Zenoh rollout service with 2 workers (router and `skillbus worker -n 2` as
processes on 127.0.0.1, the learner's BusEvaluator in this process), once with its trust
checks at their defaults (or ``--verify-first``/``--verify-rate``) and once with none.
Bayesian-PI2 on ``--task`` (tasks/paper_5_1.toml by default), seed 0, no Rerun. Reports the wall time of each, its
speed-up over in-process, and checks that the learned weights are bit-identical. The five
are run in turn, ``--repeats`` times, so that a change of load hits all of them alike;
medians.

Ray (the bench extra) is the reference: a ``ray.util.ActorPool`` of 2 actors, each
holding the task and a warmed simulator, ``map`` over the roll-outs of a batch (results
in order).

A task with ``[uncertainty]`` (e.g. tasks/paper_5_1_robust.toml: 8 arms a candidate) rolls
each candidate out on every arm of its ensemble with every evaluator: in-process
(InProcessEvaluator, one after the other), Pool(2) and Ray each ``map`` over the batch's
(candidate, arm) pairs (each a roll-out of ``task.on_arm(arm)``) and combine each
candidate's arms with skillbus.learn.ensemble.combine as in process, and the bus sends
multi-arm jobs (skillbus.bus.dispatch.arm_chunks). The weights must stay bit-identical.
Ray is started locally (``ray.init(num_cpus=2)``, no dashboard) before the
runs and its start is not timed. Every evaluator starts warm: the pools' processes and
the bus's workers have built their simulators (a first evaluation before any timing), and
the bus's checker process (skillbus_learner.checker) has started (``wait_ready``). What
that start takes is reported apart (it is paid once per run, while the first batch runs).

Beside the wall times, the CPU seconds each evaluator's processes used during its runs
(medians; read from /proc, Linux only): this process (the learner, or the pool's parent),
the worker processes (the bus's, or the pool's), the router and the learner's checker.
On two cores that are both busy, every CPU second the learner, router and checker take is
half a second the workers do not have; what is left of the wall time is idle cores.
Ray's processes are not counted (its raylet and GCS run beside the actors).
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
import functools
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from skillbus.testing.harness import Services, end_on_signals

ROOT = Path(__file__).resolve().parents[1]
TASK = ROOT / "tasks" / "paper_5_1.toml"


@functools.lru_cache(maxsize=4)
def _pool_task(path: str):
    from skillbus.task.spec import load_task

    return load_task(path)  # once per pool process, as Ray's actors and the bus's workers hold theirs


def _rollout_on(task, arm, weights, keep):
    """One roll-out: on the task itself (``arm`` None) or on arm ``arm`` of its ensemble."""
    from skillbus.learn.rollout import rollout

    return rollout(task if arm is None else task.on_arm(task.arms[arm]), weights, keep_execution=keep)


def _pool_rollout(args):
    path, arm, weights, keep = args
    return _rollout_on(_pool_task(path), arm, weights, keep)


def _work(task, weights, keep_execution) -> list[tuple[int | None, np.ndarray, bool]]:
    """A batch's roll-outs: one per row, or one per (row, arm) of an ensemble task, row-major."""
    keep = [keep_execution] * len(weights) if isinstance(keep_execution, bool) else list(keep_execution)
    arms: list[int | None] = [None] if task.uncertainty is None else list(range(len(task.arms)))
    return [(a, w, k) for w, k in zip(weights, keep, strict=True) for a in arms]


def _gather(task, n_rows: int, rolled: list):
    """The rows' results from :func:`_work`'s roll-outs, an ensemble's combined as in process."""
    if task.uncertainty is None:
        return rolled
    from skillbus.learn.ensemble import combine

    m = len(task.arms)
    return [combine(task, rolled[i * m:(i + 1) * m]) for i in range(n_rows)]


class PoolEvaluator:
    """Roll-outs on a spawned multiprocessing Pool, rows in order (an ensemble's
    candidate x arm roll-outs spread over the pool, then combined)."""

    def __init__(self, processes: int, path: Path) -> None:
        self.pool = mp.get_context("spawn").Pool(processes)
        self.path = str(path)

    def evaluate(self, task, weights, keep_execution=False):
        jobs = [(self.path, a, w, k) for a, w, k in _work(task, weights, keep_execution)]
        return _gather(task, len(weights), self.pool.map(_pool_rollout, jobs, chunksize=1))

    def close(self) -> None:
        self.pool.close()
        self.pool.join()


class RayEvaluator:
    """Roll-outs on a Ray ActorPool of ``processes`` actors, rows in order (an ensemble's
    candidate x arm roll-outs spread over the pool, then combined)."""

    def __init__(self, processes: int, path: Path) -> None:
        import ray
        from ray.util import ActorPool

        ray.init(num_cpus=processes, include_dashboard=False, log_to_driver=False, logging_level="ERROR")

        @ray.remote
        class RolloutActor:
            def __init__(self, path: str) -> None:
                from skillbus.task.spec import load_task

                self.task = load_task(path)

            def rollout(self, arm, weights, keep):
                return _rollout_on(self.task, arm, weights, keep)

        self.ray = ray
        self.actors = [RolloutActor.remote(str(path)) for _ in range(processes)]
        self.pool = ActorPool(self.actors)

    def evaluate(self, task, weights, keep_execution=False):
        work = _work(task, weights, keep_execution)
        return _gather(task, len(weights), list(self.pool.map(lambda a, job: a.rollout.remote(*job), work)))

    def close(self) -> None:
        self.ray.shutdown()


def _cpu(pid: int | None, with_children: bool = False) -> float:
    """CPU seconds (user + system) process ``pid`` has used, and with ``with_children`` its
    live child processes too (a `worker -n 2`'s workers); 0 where /proc cannot tell."""
    if pid is None:
        return 0.0
    total = 0.0
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        if with_children:
            with open(f"/proc/{pid}/task/{pid}/children") as f:
                total += sum(_cpu(int(c)) for c in f.read().split())
    except (OSError, ValueError, IndexError):
        pass
    return total


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system


def _usage(evaluator, pool: PoolEvaluator, worker_pid: int, router_pid: int) -> dict[str, float]:
    """CPU seconds so far of each group of processes a run may use (:func:`_cpu`)."""
    checker = getattr(getattr(evaluator, "_checker", None), "pid", None)
    return {"learner": _own_cpu(), "bus workers": _cpu(worker_pid, with_children=True),
            "pool workers": sum(_cpu(p.pid) for p in pool.pool._pool),  # type: ignore[attr-defined]
            "router": _cpu(router_pid), "checker": _cpu(checker)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[2])
    parser.add_argument("--task", type=Path, default=TASK,
                        help="the task file (default tasks/paper_5_1.toml); one with [uncertainty] is learned over "
                             "its ensemble by every evaluator")
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--verify-rate", type=float, default=None,
                        help="the bus's spot-check rate (default BusConfig's 0.05)")
    parser.add_argument("--verify-first", type=int, default=None,
                        help="results of each worker checked before any is used (default BusConfig's 1)")
    parser.add_argument("--no-backups", action="store_true", help="the bus without backup tasks")
    parser.add_argument("--worker-slots", type=int, default=None,
                        help="the bus workers' --slots (default: skillbus worker's)")
    args = parser.parse_args(argv)
    end_on_signals()  # killed, it still stops every service it started (its finally clauses run)

    from skillbus.bus.rollout_messages import Status
    from skillbus.bus.transport import TransportConfig, open_session
    from skillbus.learn.loop import InProcessEvaluator, learn, task_demos
    from skillbus.task.spec import load_task
    from skillbus_learner.bus import BusConfig, BusEvaluator

    path = args.task.resolve()
    task = load_task(path)
    demos = task_demos(task)
    logs = tempfile.TemporaryDirectory(prefix="bus_learning-")
    services = Services(Path(logs.name))
    try:  # every process started here is stopped, whatever fails
        endpoint = services.router()
        slots = () if args.worker_slots is None else ("--slots", str(args.worker_slots))
        services.worker("workers", n=2, extra=slots)  # returns once both worker processes serve
        pool = PoolEvaluator(2, path)
        ray_pool = RayEvaluator(2, path)
        # A session per BusEvaluator, as `skillbus learn` has: on a session that had a
        # liveliness subscriber before, zenoh 1.10 answers the next evaluator's liveliness
        # query with nothing, and it would wait for the workers' next credits.
        sessions = [open_session(TransportConfig(connect=(endpoint,))) for _ in range(1 + 2 * args.repeats)]
        fresh = iter(sessions)
        times: dict[str, list[float]] = {"in-process": [], "Pool(2)": [], "Ray ActorPool(2)": [], "bus, 2 workers": [],
                                         "bus, 2 workers, no checks": []}
        weights: dict[str, np.ndarray] = {}
        cpu: dict[str, list[dict[str, float]]] = {name: [] for name in times}
        worker_pid, router_pid = services.pid("workers"), services.pid("router")
        counts: dict[str, dict] = {}
        checker_start: list[float] = []
        try:
            warm = np.zeros((2, len(task.skill.start) * task.promp.n_basis)) \
                + np.repeat(np.array(task.skill.start), task.promp.n_basis)
            pool.evaluate(task, warm)  # warm the pools
            ray_pool.evaluate(task, warm)
            # and the bus's workers (each fetches the task and builds its simulator)
            warm_bus = BusEvaluator(next(fresh), "warm", task, BusConfig(verify_first=0, verify_rate=0.0),
                                    Status.initial("warm", task.name, "bayes-pi2", state="running"))
            warm_bus.evaluate(task, np.repeat(warm, 3, axis=0))
            warm_bus.close()
            for rep in range(args.repeats):
                for name in times:
                    if name.startswith("bus"):
                        run_id = f"bench{rep}" + ("n" if "no checks" in name else "")
                        status = Status.initial(run_id, task.name, "bayes-pi2", max_updates=args.updates,
                                                state="running")
                        if "no checks" in name:
                            options: dict = {"verify_rate": 0.0, "verify_first": 0}
                        else:
                            options = {k: v for k, v in (("verify_rate", args.verify_rate),
                                                         ("verify_first", args.verify_first)) if v is not None}
                        if args.no_backups:
                            options["backup_tasks"] = False
                        began = time.perf_counter()
                        evaluator = BusEvaluator(next(fresh), run_id, task, BusConfig(**options), status)
                        # Its checker process started and warm, as the pools' processes are.
                        assert evaluator.wait_ready(60.0), "the learner's checker did not start"
                        if "no checks" not in name:
                            checker_start.append(time.perf_counter() - began)
                    elif name == "Pool(2)":
                        evaluator = pool
                    elif name == "Ray ActorPool(2)":
                        evaluator = ray_pool
                    else:
                        evaluator = InProcessEvaluator()
                    before = _usage(evaluator, pool, worker_pid, router_pid)
                    started = time.perf_counter()
                    result = learn(task, "bayes-pi2", 0, evaluator=evaluator, demos=demos, max_updates=args.updates)
                    times[name].append(time.perf_counter() - started)
                    after = _usage(evaluator, pool, worker_pid, router_pid)
                    cpu[name].append({k: after[k] - before[k] for k in after})
                    weights[name] = result.weights
                    if isinstance(evaluator, BusEvaluator):
                        counts[name] = evaluator.counts
                        evaluator.close()
                    used = cpu[name][-1]
                    workers = used["bus workers"] if name.startswith("bus") else used["pool workers"]
                    print(f"repeat {rep} {name:15s} {times[name][-1]:6.2f} s (CPU s: learner {used['learner']:.2f}, "
                          f"workers {workers:.2f}, router {used['router']:.2f}, checker {used['checker']:.2f})",
                          flush=True)
        finally:
            pool.close()
            ray_pool.close()
            for session in sessions:
                session.close()
    finally:
        services.cleanup(timeout=30.0)
        logs.cleanup()
    base = statistics.median(times["in-process"])
    same = all(np.array_equal(weights[n], weights["in-process"]) for n in weights)
    arms = len(task.arms) or 1
    print(f"\n{task.name}, bayes-pi2, seed 0, {args.updates} updates ({args.updates * task.learner.n_rollouts} "
          f"candidates{f' x {arms} arms' if arms > 1 else ''}), "
          f"median of {args.repeats}; load average {os.getloadavg()[0]:.2f}")
    print("| evaluator | wall (s) | speed-up over in-process |\n|---|---:|---:|")
    for name, ts in times.items():
        t = statistics.median(ts)
        print(f"| {name} | {t:.2f} | {base / t:.2f}x |")
    print(f"weights bit-identical across all: {same}")
    print("\nCPU seconds used during a run (median), by process; idle = 2 cores x wall - the sum")
    print("| evaluator | learner | workers | router | checker | sum | idle of 2 cores |\n|---|---:|---:|---:|---:|---:|---:|")
    for name, runs in cpu.items():
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        workers = med["bus workers"] if name.startswith("bus") else med["pool workers"] if name == "Pool(2)" else 0.0
        total = med["learner"] + workers + med["router"] + med["checker"]
        note = " (actors not counted)" if name.startswith("Ray") else ""
        print(f"| {name}{note} | {med['learner']:.2f} | {workers:.2f} | {med['router']:.2f} | {med['checker']:.2f} "
              f"| {total:.2f} | {2 * statistics.median(times[name]) - total:.2f} |")
    if checker_start:
        print(f"the bus's checker process: started and ready in {statistics.median(checker_start):.2f} s (median)")
    for name, c in counts.items():
        print(f"{name}, counts of the last run: {c}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
