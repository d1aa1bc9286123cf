""".venv/bin/python benchmarks/bus_learning.py [--updates 20] [--repeats 2]

Whole learning runs, same run, same roll-outs: in-process, a multiprocessing Pool(2), Ray
ActorPool(2) and the Zenoh rollout service with 2 workers (router and `skillbus worker -n 2` as
processes on 127.0.0.1, the learner's BusEvaluator in this process), once with its trust
checks at their defaults (or ``--verify-first``/``--verify-rate``) and once with none.
Bayesian-PI2 on tasks/paper_5_1.toml, seed 0, no Rerun. Reports the wall time of each, its
speed-up over in-process, and checks that the learned weights are bit-identical. The five
are run in turn, ``--repeats`` times, so that a change of load hits all of them alike;
medians.

Ray (the bench extra) is the reference: a ``ray.util.ActorPool`` of 2 actors, each
holding the task and a warmed simulator, ``map`` over the roll-outs of a batch (results
in order). Ray is started locally (``ray.init(num_cpus=2)``, no dashboard) before the
runs and its start is not timed. Every evaluator starts warm: the pools' processes and
the bus's workers have built their simulators (a first evaluation before any timing), and
the bus's checker process (skillbus_learner.checker) has started (``wait_ready``). What
that start takes is reported apart (it is paid once per run, while the first batch runs).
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

from skillbus.testing.harness import Services

ROOT = Path(__file__).resolve().parents[1]
TASK = ROOT / "tasks" / "paper_5_1.toml"


@functools.lru_cache(maxsize=4)
def _pool_task(path: str):
    from skillbus.task.spec import load_task

    return load_task(path)  # once per pool process, as Ray's actors and the bus's workers hold theirs


def _pool_rollout(args):
    from skillbus.learn.rollout import rollout

    path, weights, keep = args
    return rollout(_pool_task(path), weights, keep_execution=keep)


class PoolEvaluator:
    """Roll-outs on a spawned multiprocessing Pool, rows in order."""

    def __init__(self, processes: int) -> None:
        self.pool = mp.get_context("spawn").Pool(processes)

    def evaluate(self, task, weights, keep_execution=False):
        keep = [keep_execution] * len(weights) if isinstance(keep_execution, bool) else list(keep_execution)
        jobs = [(str(TASK), w, k) for w, k in zip(weights, keep, strict=True)]
        return self.pool.map(_pool_rollout, jobs, chunksize=1)

    def close(self) -> None:
        self.pool.close()
        self.pool.join()


class RayEvaluator:
    """Roll-outs on a Ray ActorPool of ``processes`` actors, rows in order."""

    def __init__(self, processes: int) -> None:
        import ray
        from ray.util import ActorPool

        ray.init(num_cpus=processes, include_dashboard=False, log_to_driver=False, logging_level="ERROR")

        @ray.remote
        class RolloutActor:
            def __init__(self, path: str) -> None:
                from skillbus.task.spec import load_task

                self.task = load_task(path)

            def rollout(self, weights, keep):
                from skillbus.learn.rollout import rollout

                return rollout(self.task, weights, keep_execution=keep)

        self.ray = ray
        self.actors = [RolloutActor.remote(str(TASK)) for _ in range(processes)]
        self.pool = ActorPool(self.actors)

    def evaluate(self, task, weights, keep_execution=False):
        keep = [keep_execution] * len(weights) if isinstance(keep_execution, bool) else list(keep_execution)
        return list(self.pool.map(lambda a, wk: a.rollout.remote(*wk), list(zip(weights, keep, strict=True))))

    def close(self) -> None:
        self.ray.shutdown()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[2])
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--verify-rate", type=float, default=None,
                        help="the bus's spot-check rate (default BusConfig's 0.05)")
    parser.add_argument("--verify-first", type=int, default=None,
                        help="results of each worker checked before any is used (default BusConfig's 1)")
    parser.add_argument("--no-backups", action="store_true", help="the bus without backup tasks")
    args = parser.parse_args(argv)

    from skillbus.bus.rollout_messages import Status
    from skillbus.bus.transport import TransportConfig, open_session
    from skillbus.learn.loop import InProcessEvaluator, learn, task_demos
    from skillbus.task.spec import load_task
    from skillbus_learner.bus import BusConfig, BusEvaluator

    task = load_task(TASK)
    demos = task_demos(task)
    logs = tempfile.TemporaryDirectory(prefix="bus_learning-")
    services = Services(Path(logs.name))
    try:  # every process started here is stopped, whatever fails
        endpoint = services.router()
        services.worker("workers", n=2)  # returns once both worker processes serve
        pool = PoolEvaluator(2)
        ray_pool = RayEvaluator(2)
        # A session per BusEvaluator, as `skillbus learn` has: on a session that had a
        # liveliness subscriber before, zenoh 1.10 answers the next evaluator's liveliness
        # query with nothing, and it would wait for the workers' next credits.
        sessions = [open_session(TransportConfig(connect=(endpoint,))) for _ in range(1 + 2 * args.repeats)]
        fresh = iter(sessions)
        times: dict[str, list[float]] = {"in-process": [], "Pool(2)": [], "Ray ActorPool(2)": [], "bus, 2 workers": [],
                                         "bus, 2 workers, no checks": []}
        weights: dict[str, np.ndarray] = {}
        counts: dict[str, dict] = {}
        checker_start: list[float] = []
        try:
            warm = np.zeros((2, 186)) + np.repeat(np.array(task.skill.start), 31)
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
                    started = time.perf_counter()
                    result = learn(task, "bayes-pi2", 0, evaluator=evaluator, demos=demos, max_updates=args.updates)
                    times[name].append(time.perf_counter() - started)
                    weights[name] = result.weights
                    if isinstance(evaluator, BusEvaluator):
                        counts[name] = evaluator.counts
                        evaluator.close()
                    print(f"repeat {rep} {name:15s} {times[name][-1]:6.2f} s", flush=True)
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
    print(f"\n{task.name}, bayes-pi2, seed 0, {args.updates} updates ({args.updates * 10} roll-outs), "
          f"median of {args.repeats}; load average {os.getloadavg()[0]:.2f}")
    print("| evaluator | wall (s) | speed-up over in-process |\n|---|---:|---:|")
    for name, ts in times.items():
        t = statistics.median(ts)
        print(f"| {name} | {t:.2f} | {base / t:.2f}x |")
    print(f"weights bit-identical across all: {same}")
    if checker_start:
        print(f"the bus's checker process: started and ready in {statistics.median(checker_start):.2f} s (median)")
    for name, c in counts.items():
        print(f"{name}, counts of the last run: {c}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
