""".venv/bin/python benchmarks/many_workers.py [--workers 32] [--batches 30] [--batch 100] [--arms M]

What does one learner cost per roll-out, and how many workers can it feed?

Starts a router and ``--workers`` worker processes (``skillbus worker -n N``, one roll-out
slot pair each) on 127.0.0.1 and sends them batches of a *light* roll-out (the task of
tests/bus/test_soak.py: tasks/paper_5_1.toml cut to 0.05 s, 7 control steps, about 1 ms), so
the workers are never the bottleneck and the learner's own work shows: dispatch, encoding
the jobs, decoding and checking the results, the trust checks. The learner is this
process's BusEvaluator (default BusConfig: first result of each worker + 5 % checked in
the learner's checker process; and once with the checks off).

``--arms M`` (M > 1) gives the light task an ``[uncertainty]`` of M arms (the ur5-cb3
profile, servo look-ahead and gain drawn with seed 1, objective ``mean``): each candidate
is a job of M arms (skillbus.bus.dispatch.arm_chunks: one job a candidate while the batch
has at least as many candidates as workers), every worker really rolls it out on each of
its arms, and the learner really decodes, fingerprints and combines the M per-arm results
(skillbus.learn.ensemble.combine), as in a run. A roll-out is then one candidate on one
arm: ``--batch`` candidates make ``--batch`` x M roll-outs.

Reported: roll-outs/s; the learner's CPU time per roll-out (``time.process_time`` of this
process over the timed batches: every thread, Zenoh's included; the in-process trust
checks included when on); the router's CPU per roll-out (/proc/<pid>/stat). From them, the
number of workers one learner keeps busy on the real 3 s task: N = T / c, T the
in-process time of one 3 s roll-out (measured here, on the task's profile: ur5-cb3 with
``--arms``), c the learner's CPU per roll-out. The checker's roll-outs run in its own
process and are not in c.
On a 2-core machine the 32 workers and the learner share the cores: c is measured under
that contention, so N is a lower bound for a learner on its own core.
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from skillbus.testing.harness import Services, end_on_signals

ROOT = Path(__file__).resolve().parents[1]


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(x) for x in out]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[2])
    parser.add_argument("--workers", type=int, default=32)
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--batch", type=int, default=100)
    parser.add_argument("--arms", type=int, default=1,
                        help="arms of the light task's ensemble, each candidate one multi-arm job (default 1: none)")
    args = parser.parse_args(argv)
    end_on_signals()  # killed, it still stops every service it started (its finally clauses run)
    if not 1 <= args.arms <= 64:
        parser.error(f"--arms is {args.arms}, expected 1 to 64 (an [uncertainty]'s arms)")

    from skillbus.bus.rollout_messages import Status
    from skillbus.bus.transport import TransportConfig, open_session
    from skillbus.learn.rollout import rollout
    from skillbus.task.spec import parse_task
    from skillbus_learner.bus import BusConfig, BusEvaluator

    text = (ROOT / "tasks" / "paper_5_1.toml").read_text()
    if args.arms > 1:  # the ur5-cb3 profile, and an ensemble of --arms arms
        head, rest = text[: text.index("[sim]")], text[text.index("[learner]"):]
        text = (f'{head}[sim]\nprofile = "ur5-cb3"\n\n{rest}\n[uncertainty]\narms = {args.arms}\nseed = 1\n'
                'objective = "mean"\nservo_lookahead_time = [0.03, 0.2]\nservo_gain = [100, 2000]\n')
    full = parse_task(text, origin="3 s task")
    if args.arms > 1:
        full = full.on_arm(full.arms[0])  # one roll-out: one arm
    light = parse_task(text.replace("duration = 3.0", "duration = 0.05").replace("time = 1.5", "time = 0.024"),
                       origin="light task")
    arms = len(light.arms) or 1
    start = np.repeat(np.array(full.skill.start), full.promp.n_basis)
    rollout(full, start)
    t0 = time.perf_counter()
    for _ in range(10):
        rollout(full, start)
    t_full = (time.perf_counter() - t0) / 10

    logs = tempfile.TemporaryDirectory(prefix="many_workers-")
    services = Services(Path(logs.name))
    session = None
    rng = np.random.default_rng(0)
    rows = []
    try:
        endpoint = services.router()
        # Returns once every worker process serves (its ready file lists all of them).
        services.worker("workers", n=args.workers, log_level="warning", timeout=300.0)
        router = services.pid("router")
        session = open_session(TransportConfig(connect=(endpoint,)))
        for label, config in (("trust checks on (defaults)", BusConfig()),
                              ("trust checks off", BusConfig(verify_first=0, verify_rate=0.0))):
            status = Status.initial(f"many{len(rows)}", light.name, "bench", state="running")
            bus = BusEvaluator(session, f"many{len(rows)}", light, config, status)
            weights = start[None, :] + 0.05 * rng.standard_normal((args.batch, start.size))
            for _ in range(3):  # warm-up: every worker fetches the task and is measured
                bus.evaluate(light, weights)
            router_cpu0 = _cpu_seconds(router)
            cpu0, wall0 = time.process_time(), time.perf_counter()
            for _ in range(args.batches):
                weights = start[None, :] + 0.05 * rng.standard_normal((args.batch, start.size))
                bus.evaluate(light, weights)
            wall = time.perf_counter() - wall0
            cpu = time.process_time() - cpu0
            router_cpu = _cpu_seconds(router) - router_cpu0
            n = args.batches * args.batch * arms  # roll-outs: candidates x arms
            used = len([w for w, s in bus.dispatcher.workers.items() if s.results > 0])
            rows.append((label, n / wall, 1e6 * cpu / n, 1e6 * router_cpu / n, used, bus.counts["verified"]))
            bus.close()
    finally:
        if session is not None:
            session.close()
        services.cleanup(timeout=30.0)
        logs.cleanup()
    print(f"\n{args.workers} workers, light task ({light.n_steps} steps"
          f"{f', {arms} arms a candidate, one job each' if arms > 1 else ''}), {args.batches} batches of "
          f"{args.batch}{f' candidates ({args.batch * arms} roll-outs)' if arms > 1 else ''}; "
          f"3 s task in-process: {1e3 * t_full:.1f} ms per roll-out; load average {os.getloadavg()[0]:.2f}")
    print("| learner | roll-outs/s | learner CPU per roll-out (us) | router CPU per roll-out (us) | "
          "workers used | jobs checked | workers one learner feeds on the 3 s task |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for label, rate, c, r, used, checked in rows:
        print(f"| {label} | {rate:.0f} | {c:.0f} | {r:.0f} | {used} | {checked} | {1e6 * t_full / c:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
