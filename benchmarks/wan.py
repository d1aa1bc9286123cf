"""sudo .venv/bin/python benchmarks/wan.py [--updates 10] [--repeats 2] [--scenarios ...]

Does adding a machine ever slow a run? Whole learning runs with rollout workers behind an
emulated wide-area link (skillbus.testing.wanlab: a network namespace per remote machine, joined
to this one by a user-space delay line that adds a fixed round trip).

Bayesian-PI2 on tasks/paper_5_1.toml, seed 0, ``--updates`` updates (10 roll-outs each,
plus the noise-free evaluation, overlapped with the batch). The learner's BusEvaluator
runs in this process with the default BusConfig (trust checks on: a worker's first
result is checked by the learner's checker process before any is used, then 5 %; the
checker is started and warm before the timing starts, as the workers are); the router and every
worker (``skillbus worker -n 1``, one per emulated machine) are processes. A scenario
names its workers: ``local`` is a worker on this machine (127.0.0.1), ``remote@0.3`` one
behind a link of 0.3 s round trip, ``remote@0.3/0.05`` the same link losing 5 % of the
frames in each direction (seeded). Each scenario starts a fresh router and its workers,
waits until they serve, runs the learner, and stops them. Scenarios run in turn,
``--repeats`` times (medians), so that a change of load hits all of them alike.

Reported per scenario: roll-outs/s (roll-outs the learner asked for / wall time of
``learn``), its ratio to ``local`` alone, the share of roll-outs whose result came from
remote workers, the backup duplicates (run.json's ``bus.backups``), duplicates dropped,
roll-outs sent again; every run's learned weights must equal the in-process run's bit for
bit (exit 1 otherwise).

Both "machines" share this machine's cores; the emulation adds delay, not compute.
Needs root (skips with the reason otherwise).
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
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

DEFAULT_SCENARIOS = [
    "local",
    "local,remote@0.02",
    "local,remote@0.3",
    "local,remote@0.6",
    "remote@0,remote@0",
    "remote@0.3,remote@0.3",
]


class Counting:
    """Counts the roll-outs the learner asks for."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.rollouts = 0

    def evaluate(self, task, weights, keep_execution=False):
        self.rollouts += len(weights)
        return self.inner.evaluate(task, weights, keep_execution)


def run_scenario(spec: str, hosts: dict, task, demos, updates: int, tmp: Path, tag: str) -> dict:
    from skillbus.bus.rollout_messages import Status
    from skillbus.bus.transport import TransportConfig, open_session
    from skillbus.learn.loop import learn
    from skillbus_learner.bus import BusConfig, BusEvaluator

    parts = spec.split(",")
    gateways = sorted({hosts[p].gateway for p in parts if p != "local"})
    services = Services(tmp)  # logs and ready files <tag>-router.*, <tag>-worker<i>.*
    try:
        endpoint = services.router(also_on=gateways, name=f"{tag}-router")  # 127.0.0.1 and every gateway
        local_ids = set()  # a local worker's id, from its ready file; remote ones run in a namespace
        for i, part in enumerate(parts):  # each returns once that worker serves
            services.worker(f"{tag}-worker{i}", host=None if part == "local" else hosts[part], timeout=60.0)
            if part == "local":
                local_ids.update(w["id"] for w in services.ready[f"{tag}-worker{i}"]["workers"])
        session = open_session(TransportConfig(connect=(endpoint,)))
        try:
            time.sleep(1.0 + 2 * max((hosts[p].rtt for p in parts if p != "local"), default=0.0))
            status = Status.initial(tag, task.name, "bayes-pi2", max_updates=updates, state="running")
            bus = BusEvaluator(session, tag, task, BusConfig(), status)
            if not bus.wait_ready(60.0):  # its checker process warm, as the workers are
                raise RuntimeError(f"{spec}: the learner's checker process did not start")
            if len(bus.alive) != len(parts):
                raise RuntimeError(f"{spec}: {len(bus.alive)} of {len(parts)} workers seen alive")
            counting = Counting(bus)
            started = time.perf_counter()
            result = learn(task, "bayes-pi2", 0, evaluator=counting, demos=demos, max_updates=updates)
            wall = time.perf_counter() - started
            stats = bus.dispatcher.workers
            remote_results = sum(s.results for w, s in stats.items() if w not in local_ids)
            all_results = sum(s.results for s in stats.values())
            counts = bus.counts
            per_worker = {("local " if w in local_ids else "remote ") + w[-6:]:
                          (s.rtt, s.rollout, s.results, s.window(bus.dispatcher.config.max_window),
                           [round(x * 1e3) for x in s.rollout_samples], [round(x * 1e3) for x in s.rtt_samples])
                          for w, s in stats.items()}
            bus.close()
        finally:
            session.close()
    finally:
        services.cleanup(timeout=30.0)
    return {
        "wall": wall,
        "rollouts": counting.rollouts,
        "rate": counting.rollouts / wall,
        "remote_share": remote_results / max(all_results, 1),
        "backups": counts["backups"],
        "duplicates": counts["duplicates"],
        "redispatched": counts["redispatched"],
        "weights": result.weights,
        "per_worker": per_worker,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[2])
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--scenarios", nargs="+", default=DEFAULT_SCENARIOS,
                        help="comma-separated workers: local, remote@RTT (s), remote@RTT/LOSS; e.g. local,remote@0.6")
    parser.add_argument("--verbose", action="store_true", help="per-worker round trip, roll-out time, results")
    args = parser.parse_args(argv)
    end_on_signals()  # killed, it still stops every service it started (its finally clauses run)

    from skillbus.learn.loop import InProcessEvaluator, learn, task_demos
    from skillbus.task.spec import load_task
    from skillbus.testing.wanlab import Wan, unavailable

    reason = unavailable()
    if reason is not None:
        print(f"skipped: cannot emulate a WAN here: {reason}")
        return 0
    task = load_task(TASK)
    demos = task_demos(task)
    reference = learn(task, "bayes-pi2", 0, evaluator=InProcessEvaluator(), demos=demos,
                      max_updates=args.updates).weights
    results: dict[str, list[dict]] = {s: [] for s in args.scenarios}
    with Wan() as wan, tempfile.TemporaryDirectory() as tmpdir:
        hosts = {}
        for spec in args.scenarios:  # one emulated machine per remote worker of the widest scenario
            want: dict[str, int] = {}
            for part in spec.split(","):
                if part != "local":
                    want[part] = want.get(part, 0) + 1
            for part, n in want.items():
                have = [k for k in hosts if k.split("#")[0] == part]
                for j in range(len(have), n):
                    rtt, _, loss = part.split("@")[1].partition("/")
                    hosts[f"{part}#{j}"] = wan.add_host(float(rtt), loss=float(loss or 0.0), seed=j)
        for rep in range(args.repeats):
            for spec in args.scenarios:
                seen: dict[str, int] = {}
                named = []
                for part in spec.split(","):
                    if part == "local":
                        named.append(part)
                    else:
                        j = seen.get(part, 0)
                        seen[part] = j + 1
                        named.append(f"{part}#{j}")
                tag = f"r{rep}-{len(results[spec])}-{abs(hash(spec)) % 10000}"
                r = run_scenario(",".join(named), hosts, task, demos, args.updates, Path(tmpdir), tag)
                r["same"] = bool(np.array_equal(r.pop("weights"), reference))
                results[spec].append(r)
                print(f"repeat {rep} {spec:28s} {r['rate']:6.2f} roll-outs/s  remote share {r['remote_share']:.2f}  "
                      f"backups {r['backups']}  dup {r['duplicates']}  resent {r['redispatched']}  "
                      f"bit-identical {r['same']}", flush=True)
                if args.verbose:
                    for w, (rtt, ro, n, win, ros, rtts) in r["per_worker"].items():
                        print(f"    {w}: rtt {rtt if rtt is None else round(rtt * 1e3, 1)} ms, roll-out "
                              f"{ro if ro is None else round(ro * 1e3, 1)} ms, {n} results, window {win}; last roll-outs {ros} ms, "
                              f"round trips {rtts} ms")
    base = statistics.median(r["rate"] for r in results.get("local", [])) if "local" in results else None
    print(f"\n{task.name}, bayes-pi2, seed 0, {args.updates} updates, median of {args.repeats}; "
          f"load average at the end {os.getloadavg()[0]:.2f}")
    print("| workers | roll-outs/s | vs local alone | remote share | backups | duplicates | resent | bit-identical |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    same = True
    for spec, rs in results.items():
        rate = statistics.median(r["rate"] for r in rs)
        ratio = f"{rate / base:.2f}x" if base else "-"
        same = same and all(r["same"] for r in rs)
        print(f"| {spec.replace(',', ' + ')} | {rate:.1f} | {ratio} | "
              f"{statistics.median(r['remote_share'] for r in rs):.2f} | "
              f"{sum(r['backups'] for r in rs)} | {sum(r['duplicates'] for r in rs)} | "
              f"{sum(r['redispatched'] for r in rs)} | {all(r['same'] for r in rs)} |")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
