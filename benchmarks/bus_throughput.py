""".venv/bin/python benchmarks/bus_throughput.py

What does the rollout service over Zenoh cost, and does it scale from 1 to 2 workers?

Starts, as separate processes each in its own process group (killed at the end, also on
error; skillbus.testing.harness, which waits for each one's --ready-file), a Zenoh router
``python -m skillbus.cli router --listen tcp/127.0.0.1:<free port>`` and rollout workers
``python -m skillbus.cli worker -n 1 --connect <that endpoint>`` (one process each), and
measures in this one run:

1. Throughput on the 3 s task (default tasks/paper_5_1.toml, 376 control steps). The same
   batches of weights (ProMP mean of the task's simulated demonstrations + seeded
   Gaussian noise, sigma 0.05; default 24 batches x 10 roll-outs) go through

     inproc   ``InProcessEvaluator`` in this process;
     bus1     ``BusEvaluator`` with 1 worker process;
     bus2     ``BusEvaluator`` with 2 worker processes;
     pool2    ``multiprocessing.Pool`` ('spawn' context) with 2 processes, whose
              initializer parses the task and warms the simulator; ``map`` over the
              roll-outs of a batch (chunksize 1) returning the per-step costs;
     pool1    the same Pool with 1 process.

   The machine is shared and its speed drifts by +-15 % within seconds, so the paths are
   interleaved batch by batch. The batches are split into rounds (default 6 of 4
   batches); a round has a 1-worker segment, where every batch goes through inproc, bus1
   and pool1 one after the other (order rotated from batch to batch), and a 2-worker
   segment, where every batch goes through bus2 and pool2 (order alternated). Even rounds
   run the 1-worker segment first, odd rounds the 2-worker one, so worker 2 is started
   (before a 2-worker segment) and stopped with SIGTERM (before a 1-worker segment) once
   every two rounds; the router and worker 1 stay up for the whole run. At the start of a
   segment every path of it runs one untimed warm-up batch (other weights), the bus
   until every live worker has returned a result and a batch ran without re-dispatch. Nothing else runs in between: the
   pool processes and idle workers wait blocked.
   Reported per path: roll-outs/s (roll-outs / summed batch wall time); CPU seconds of
   this (learner) process (``time.process_time``, all its threads, Zenoh's included), of
   the router, of the worker processes or of the pool processes (``/proc/<pid>/stat``);
   and the busy CPU of every other process on the machine (``/proc/stat`` minus ours:
   noise from other users, in cores; the hypervisor's steal time apart).
   Ratios: bus1/inproc (target >= 0.95, i.e. the bus costs under 5 %), bus2/bus1
   (target >= 1.8), pool2/pool1 (reference: what 2 processes give on this machine
   without any bus), bus2/pool2, pool1/inproc. Each is given over all roll-outs (ratio of
   the summed times) and as the median (and quartiles) of paired ratios: per batch for
   paths of the same segment (same batch, seconds apart), per round for bus2/bus1 and
   pool2/pool1. Every path's per-step costs must equal the in-process ones bit for bit
   (asserted; the bus paths also compare via-point errors and tracking errors).

2. The per-message cost, exposed by a light roll-out: the task with skill.duration 0.05 s
   (7 control steps) and its via-point at 0.025 s, made by editing the TOML text and
   ``parse_task``; weights = ProMP mean of its own demonstrations + noise. 500 roll-outs
   in batches of 50 (defaults) in process and on the bus with 1 worker, interleaved batch
   by batch (in-process first on even batches, bus first on odd ones). Overhead per
   roll-out = bus - in-process time per roll-out (median of the paired batch differences).
   With ``--worker-slots 1`` a worker holds one roll-out at a time, so each roll-out also
   pays the whole round trip job -> worker -> result + credit -> learner; with 2 slots
   (the worker's default since commit 2fa7fa5) the next job waits in the worker's queue
   and the overhead is the worker's own per-message work (decode the job, encode and put
   the result and the credit), unless the learner or the router is slower than that.
   How many workers one learner can keep busy on the 3 s task:
     N = T_3s / c
   where T_3s is the in-process time of one 3 s roll-out (part 1) and c the learner-side
   time one roll-out costs. The learner serves the roll-outs one after the other; N
   workers each return a result every T_3s (plus latency), so they ask N * c seconds of
   learner work per T_3s; the learner saturates at N = T_3s / c. Three values of c:
   - the measured overhead (bus - in-process wall time per light roll-out): the formula
     asked for; with 1 slot conservative (a lower bound on N), since it also holds the
     worker's own decode/encode and the round trip, during which the learner is idle;
     with 2 slots the learner's work overlaps the worker's and the overhead can be
     smaller than the learner's CPU per roll-out, so it bounds nothing;
   - this process's CPU time per light roll-out on the bus: the learner's own work per
     roll-out when it is busy back to back, as it is at saturation;
   - this process's CPU time per 3 s roll-out on the bus (part 1) less its idle burn
     over that time (``idle_learner_cpu_fraction`` x wall time per roll-out): its work
     per roll-out when every event wakes it from idle (colder, so dearer).
   All three count the Zenoh threads of the process, which can run on another core.
   The router's CPU per roll-out gives its own such limit when it shares the learner's
   machine.

3. Prints markdown tables and writes benchmarks/results/bus_throughput.json; the
   services' logs go to benchmarks/results/bus_throughput_logs/ (overwritten each run).

Options: --task PATH, --batches N (24), --batch-size K (10), --rounds R (6), --sigma S
(0.05), --seed N (0), --light-rollouts N (500), --light-batch K (50), --worker-slots N
(passed to the workers as --slots; default: the worker's own default), --out PATH.
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import os

# One BLAS thread per process (inherited by the services and the pool processes).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import datetime as _dt
import json
import multiprocessing as mp
import platform
import re
import subprocess
import sys
import threading
import time
from importlib.metadata import version
from pathlib import Path

import msgpack
import numpy as np

from skillbus.bus.rollout_messages import Status
from skillbus.bus.transport import TransportConfig, keys, open_session
from skillbus.learn.loop import InProcessEvaluator, imitate, task_demos
from skillbus.learn.rollout import rollout
from skillbus.task.spec import Task, load_task, parse_task
from skillbus.testing.harness import Services, end_on_signals
from skillbus_learner.bus import BusConfig, BusEvaluator
from skillbus_worker.worker import WorkerConfig

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "bus_throughput.json"
LOGS = ROOT / "benchmarks" / "results" / "bus_throughput_logs"
TARGET_BUS_OVERHEAD = 0.95  # bus1 / inproc
TARGET_SCALING = 1.8  # bus2 / bus1
CLK_TCK = os.sysconf("SC_CLK_TCK")


# --------------------------------------------------------------------- machine
def _run(cmd: list[str]) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=ROOT).stdout.strip()
    except OSError:
        return ""


def machine_info() -> dict:
    model = ""
    for line in _run(["lscpu"]).splitlines():
        if line.startswith("Model name:"):
            model = line.split(":", 1)[1].strip()
    return {
        "cpu": model,
        "nproc": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "date_utc": _run(["date", "-u"]),
        "commit": _run(["git", "rev-parse", "--short", "HEAD"]),
        "dirty": bool(_run(["git", "status", "--porcelain", "--untracked-files=no"])),
        "packages": {p: version(p) for p in ("numpy", "pybullet", "eclipse-zenoh", "msgpack", "skillbus")},
        "load_average_at_start": list(os.getloadavg()),
    }


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def system_busy_seconds() -> float:
    """CPU seconds all cores spent busy since boot (/proc/stat), summed over cores; no steal."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, _idle, _iowait, irq, softirq, _steal = v[:8]
    return (user + nice + system + irq + softirq) / CLK_TCK


def steal_seconds() -> float:
    """CPU seconds the hypervisor took from this VM's cores since boot (/proc/stat)."""
    with open("/proc/stat") as f:
        return int(f.readline().split()[8]) / CLK_TCK


# -------------------------------------------------------------------- services
# The router and the workers: skillbus.testing.harness (separate `skillbus` processes, each in its
# own process group, logs in LOGS, ready files). What follows reads the counts they log.
def rollouts_logged(services: Services) -> dict[str, int]:
    """Roll-outs each worker logged when it stopped (warm-ups included)."""
    out = {}
    for name, (_, log) in services.by_name.items():
        m = re.findall(rb"stopped after (\d+) roll-outs", log.read_bytes())
        if m:
            out[name] = int(m[-1])
    return out


# ------------------------------------------------------------------------ pool
_POOL_TASK: Task | None = None


def _pool_init(source: str, warm_weights: np.ndarray) -> None:
    global _POOL_TASK
    _POOL_TASK = parse_task(source, origin="benchmark task")
    rollout(_POOL_TASK, warm_weights)  # loads the URDF: the simulator is warm


def _pool_rollout(weights: np.ndarray) -> np.ndarray:
    return rollout(_POOL_TASK, weights).cost.per_step


# ---------------------------------------------------------------------- timing
def status_template(run_id: str, task: Task) -> Status:
    return Status.initial(run_id, task.name, "benchmark")


class ResultCounter:
    """Which workers answered, seen by a subscriber of its own (only during warm-ups)."""

    def __init__(self, session, run_id: str) -> None:
        self.workers: set[str] = set()
        self._lock = threading.Lock()

        def on_sample(sample) -> None:
            try:
                wid = msgpack.unpackb(sample.payload.to_bytes(), raw=False).get("worker_id")
            except Exception:
                return
            with self._lock:
                self.workers.add(wid)

        self._sub = session.declare_subscriber(keys.result(run_id), on_sample)

    def close(self) -> None:
        self._sub.undeclare()


def light_task_source(source: str) -> str:
    """The task file text with skill.duration 0.05 s and the via-point at 0.025 s."""
    out, n = re.subn(r'(?m)^name = "([^"]+)"$', r'name = "\1_light"', source, count=1)
    assert n == 1, "task name not found"
    out, n = re.subn(r"(?m)^(duration\s*=\s*)[0-9.eE+-]+\s*$", r"\g<1>0.05", out, count=1)
    assert n == 1, "skill.duration not found"
    out, n = re.subn(r"(?m)^(time\s*=\s*)[0-9.eE+-]+\s*$", r"\g<1>0.025", out, count=1)
    assert n == 1, "via_points time not found"
    return out


def mean_weights(task: Task) -> np.ndarray:
    return np.asarray(imitate(task, task_demos(task)).mean, dtype=float)


PATHS = ("inproc", "bus1", "bus2", "pool1", "pool2")
SEGMENTS = {1: ("inproc", "bus1", "pool1"), 2: ("bus2", "pool2")}
NAMES = {"inproc": "in-process", "bus1": "bus, 1 worker", "bus2": "bus, 2 workers",
         "pool1": "Pool(1, spawn)", "pool2": "Pool(2, spawn)"}
COUNTERS = ("redispatched", "duplicates", "rejected")


def spread(x) -> dict:
    x = np.asarray(x, dtype=float)
    return {"median": float(np.median(x)), "q1": float(np.percentile(x, 25)), "q3": float(np.percentile(x, 75)),
            "min": float(x.min()), "max": float(x.max()), "n": int(x.size), "values": x.tolist()}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    ap.add_argument("--task", type=Path, default=ROOT / "tasks" / "paper_5_1.toml")
    ap.add_argument("--batches", type=int, default=24)
    ap.add_argument("--batch-size", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--sigma", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--light-rollouts", type=int, default=500)
    ap.add_argument("--light-batch", type=int, default=50)
    ap.add_argument("--worker-slots", type=int, default=None)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if args.batches % args.rounds:
        ap.error(f"--batches {args.batches} is not a multiple of --rounds {args.rounds}")
    if args.light_rollouts % args.light_batch:
        ap.error(f"--light-rollouts {args.light_rollouts} is not a multiple of --light-batch {args.light_batch}")
    return args


FIELDS = ("wall", "learner_cpu", "router_cpu", "service_cpu", "others_cpu", "steal")


class Bench:
    """One run: the weights, the services, the evaluators and pools, and what the timed
    batches recorded. The phases, in order: ``set_up``, ``measure_idle``, ``run_rounds``
    (part 1: per round and segment, a warm-up then the timed batches), ``run_light``
    (part 2), ``close`` (always); then the module's ``check_identical``, ``summarize``,
    ``report`` and ``write_results`` read what it recorded."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.info = machine_info()
        self.task = task = load_task(args.task)
        self.mean = mean = mean_weights(task)
        self.K, self.B, self.R = K, B, R = args.batch_size, args.batches, args.rounds
        self.batches = mean + args.sigma * np.random.default_rng(args.seed).standard_normal((B, K, mean.size))
        self.warm = mean + args.sigma * np.random.default_rng(args.seed + 1000).standard_normal((K, mean.size))
        self.per_round = B // R
        print(f"task {task.name}: {task.n_steps} control steps; {B} batches x {K} roll-outs, {R} rounds; "
              f"load average {self.info['load_average_at_start']}", flush=True)

        LOGS.mkdir(parents=True, exist_ok=True)
        self.services = Services(LOGS, cwd=ROOT)
        self.worker_args = () if args.worker_slots is None else ("--slots", str(args.worker_slots))
        self.worker_slots = args.worker_slots if args.worker_slots is not None else WorkerConfig.slots
        self.session = None
        self.ev: BusEvaluator | None = None
        self.ev_light: BusEvaluator | None = None
        self.pools: dict = {}
        self.inproc = InProcessEvaluator()
        self.rec = {p: {f: [0.0] * B for f in FIELDS} for p in PATHS}  # per path, per batch
        self.costs: dict[str, list] = {p: [None] * B for p in PATHS}
        self.extra: dict[str, list] = {p: [None] * B for p in ("inproc", "bus1", "bus2")}  # via-point, tracking errors
        self.warmups = dict.fromkeys(PATHS, 0)
        self.counters_timed = dict.fromkeys(COUNTERS, 0)
        self.second: str | None = None  # name of the running second worker
        self.run_id = f"bench-bus-{os.getpid()}"
        self.idle_cpu_fraction = 0.0
        self.served: dict[str, int] = {}
        self.light_raw: dict = {}

    # ---------------------------------------------------------------- set-up
    def start_worker(self, name: str) -> None:
        self.services.worker(name, extra=self.worker_args, timeout=60.0)

    def set_up(self) -> None:
        """The router, worker 1, this process's session and bus evaluator, the pools."""
        self.services.router(timeout=60.0)
        self.start_worker("worker1")
        self.session = open_session(TransportConfig(connect=(self.services.endpoint,)))
        self.ev = BusEvaluator(self.session, self.run_id, self.task, BusConfig(),
                               status_template(self.run_id, self.task))
        ctx = mp.get_context("spawn")
        for n in (1, 2):
            self.pools[n] = ctx.Pool(n, initializer=_pool_init, initargs=(self.task.source, self.mean))

    def measure_idle(self) -> None:
        """Idle learner: what this process burns with the bus evaluator open and nothing to do."""
        c0, t0 = time.process_time(), time.perf_counter()
        time.sleep(2.0)  # the measurement: two seconds of nothing to do
        self.idle_cpu_fraction = (time.process_time() - c0) / (time.perf_counter() - t0)

    def set_workers(self, n: int) -> None:
        if n == 2 and self.second is None:
            self.second = f"worker2_{sum(k.startswith('worker2') for k in self.services.by_name) + 1}"
            self.start_worker(self.second)
        elif n == 1 and self.second is not None:
            self.services.stop(self.second)
            self.second = None

    # --------------------------------------------------------------- warm-up
    def bus_warm(self, n_workers: int) -> int:
        """Warm-up batches until every live worker has returned a result and one batch ran clean.

        Clean = nothing re-dispatched: after a worker is stopped the evaluator may keep
        it as alive with free slots (a late credit re-adds it, see the report), and the
        roll-outs sent to it wait for the deadline; that must happen here, untimed.
        """
        assert self.ev is not None
        counter = ResultCounter(self.session, self.run_id)
        try:
            for i in range(1, 11):
                before = self.ev.redispatched
                self.ev.evaluate(self.task, self.warm)
                if len(counter.workers) >= n_workers and self.ev.redispatched == before:
                    return i
            raise RuntimeError(f"{len(counter.workers)} of {n_workers} workers answered in 10 warm-ups, "
                               f"re-dispatches in every one")
        finally:
            counter.close()

    def warm_up(self, path: str) -> None:
        if path.startswith("bus"):
            self.warmups[path] += self.bus_warm(int(path[-1]))
        else:
            self.run(path, self.warm)
            self.warmups[path] += 1

    # ------------------------------------------------------------ timed runs
    def run(self, path: str, b: np.ndarray):
        if path == "inproc":
            return self.inproc.evaluate(self.task, b)
        if path.startswith("bus"):
            assert self.ev is not None
            return self.ev.evaluate(self.task, b)
        return self.pools[int(path[-1])].map(_pool_rollout, list(b), chunksize=1)

    def own_pids(self) -> list[int]:
        pids = [os.getpid()] + [pr.pid for pr, _ in self.services.procs if pr.poll() is None]
        return pids + [w.pid for pl in self.pools.values() for w in pl._pool]  # noqa: SLF001 (pool processes)

    def service_pids(self, path: str) -> list[int]:
        if path == "bus1":
            return [self.services.pid("worker1")]
        if path == "bus2":
            assert self.second is not None
            return [self.services.pid("worker1"), self.services.pid(self.second)]
        if path.startswith("pool"):
            return [w.pid for w in self.pools[int(path[-1])]._pool]  # noqa: SLF001
        return []

    def timed(self, path: str, i: int) -> None:
        ev = self.ev
        own, sp, rpid = self.own_pids(), self.service_pids(path), self.services.pid("router")
        before = {k: getattr(ev, k) for k in COUNTERS}
        o0, x0, r0 = sum(map(cpu_seconds, own)), sum(map(cpu_seconds, sp)), cpu_seconds(rpid)
        s0, st0 = system_busy_seconds(), steal_seconds()
        c0, t0 = time.process_time(), time.perf_counter()
        out = self.run(path, self.batches[i])
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        s1, st1 = system_busy_seconds(), steal_seconds()
        o1, x1, r1 = sum(map(cpu_seconds, own)), sum(map(cpu_seconds, sp)), cpu_seconds(rpid)
        d = self.rec[path]
        d["wall"][i], d["learner_cpu"][i], d["router_cpu"][i], d["service_cpu"][i] = wall, cpu, r1 - r0, x1 - x0
        d["others_cpu"][i], d["steal"][i] = (s1 - s0) - (o1 - o0), st1 - st0
        if path.startswith("pool"):
            self.costs[path][i] = list(out)
        else:
            self.costs[path][i] = [r.cost.per_step for r in out]
            self.extra[path][i] = [(r.cost.via_point_error, r.tracking_error) for r in out]
        if path.startswith("bus"):
            for k in COUNTERS:
                self.counters_timed[k] += getattr(ev, k) - before[k]

    def run_rounds(self) -> None:
        """Part 1: per round, the 1-worker and the 2-worker segment (order alternating), each
        a warm-up of its paths, then its batches through its paths (order rotated)."""
        R, per_round, rec = self.R, self.per_round, self.rec
        for r in range(R):
            idx = list(range(r * per_round, (r + 1) * per_round))
            for seg in ((1, 2) if r % 2 == 0 else (2, 1)):
                self.set_workers(seg)
                seg_paths = SEGMENTS[seg]
                for p in seg_paths:
                    self.warm_up(p)
                for i in idx:
                    k = i % len(seg_paths)
                    for p in seg_paths[k:] + seg_paths[:k]:
                        self.timed(p, i)
                print(f"round {r + 1}/{R}, {seg} worker(s): "
                      + ", ".join(f"{p} {sum(rec[p]['wall'][i] for i in idx):.3f} s" for p in seg_paths), flush=True)
        assert self.ev is not None
        self.ev.close()
        self.ev = None

    def run_light(self) -> None:
        """Part 2: the light task, in process and on the bus with 1 worker, interleaved."""
        args, services, inproc = self.args, self.services, self.inproc
        self.set_workers(1)
        light = parse_task(light_task_source(self.task.source), origin="light task")
        assert light.via_points[0].time <= light.skill.duration
        light_mean = mean_weights(light)
        LK = args.light_batch
        NL = args.light_rollouts // LK
        light_batches = light_mean + args.sigma * np.random.default_rng(args.seed + 1).standard_normal(
            (NL, LK, light_mean.size))
        light_run = f"bench-light-{os.getpid()}"
        self.ev_light = ev_light = BusEvaluator(self.session, light_run, light, BusConfig(),
                                                status_template(light_run, light))
        for _ in range(2):  # task fetch by the worker, caches
            inproc.evaluate(light, light_batches[0])
            ev_light.evaluate(light, light_batches[0])
        t_in, t_bus, light_costs_in, light_costs_bus = [], [], [], []
        cpu_light_bus = 0.0
        own = self.own_pids()
        r0, w0 = cpu_seconds(services.pid("router")), cpu_seconds(services.pid("worker1"))
        o0, s0, tl0 = sum(map(cpu_seconds, own)), system_busy_seconds(), time.perf_counter()
        for i, b in enumerate(light_batches):
            for which in (("in", "bus") if i % 2 == 0 else ("bus", "in")):
                c0, t = time.process_time(), time.perf_counter()
                if which == "in":
                    out = inproc.evaluate(light, b)
                    t_in.append(time.perf_counter() - t)
                    light_costs_in.extend(r.cost.per_step for r in out)
                else:
                    out = ev_light.evaluate(light, b)
                    t_bus.append(time.perf_counter() - t)
                    cpu_light_bus += time.process_time() - c0
                    light_costs_bus.extend(r.cost.per_step for r in out)
        # the router and the worker idle through the in-process batches: included, tiny
        cpu_light_router = cpu_seconds(services.pid("router")) - r0
        cpu_light_worker = cpu_seconds(services.pid("worker1")) - w0
        light_others_cores = ((system_busy_seconds() - s0) - (sum(map(cpu_seconds, own)) - o0)) / (
            time.perf_counter() - tl0)
        light_counters = {k: getattr(ev_light, k) for k in COUNTERS}
        ev_light.close()
        self.ev_light = None
        self.light_raw = dict(light=light, LK=LK, NL=NL, t_in=t_in, t_bus=t_bus, costs_in=light_costs_in,
                              costs_bus=light_costs_bus, cpu_bus=cpu_light_bus, cpu_router=cpu_light_router,
                              cpu_worker=cpu_light_worker, others_cores=light_others_cores,
                              counters=light_counters)

    def close(self) -> None:
        """Whatever happened: the evaluators, the pools, the session, every service process."""
        try:
            for obj in (self.ev, self.ev_light):
                if obj is not None:
                    try:
                        obj.close()
                    except Exception as exc:  # cleanup must go on
                        print(f"closing an evaluator failed: {exc}", file=sys.stderr)
            for pool in self.pools.values():
                pool.terminate()
                pool.join()
            if self.session is not None:
                self.session.close()
        finally:
            self.services.cleanup()
        self.served = rollouts_logged(self.services)


# ------------------------------------------------------------- correctness
def check_identical(bench: Bench) -> dict[str, bool]:
    """Every path's per-step costs (the bus's also via-point and tracking errors) equal the
    in-process ones bit for bit; asserted."""
    costs, extra = bench.costs, bench.extra
    flat = {p: np.array([c for batch in costs[p] for c in batch]) for p in PATHS}
    ref = flat["inproc"]
    identical = {p: bool(flat[p].shape == ref.shape and flat[p].tobytes() == ref.tobytes())
                 for p in PATHS if p != "inproc"}
    ref_extra = [e for batch in extra["inproc"] for e in batch]
    for p in ("bus1", "bus2"):
        got = [e for batch in extra[p] for e in batch]
        identical[p] = identical[p] and len(got) == len(ref_extra) and all(
            a[0].tobytes() == b[0].tobytes() and a[1] == b[1] for a, b in zip(ref_extra, got, strict=True))
    li, lb = np.array(bench.light_raw["costs_in"]), np.array(bench.light_raw["costs_bus"])
    identical["light_bus1"] = bool(li.shape == lb.shape and li.tobytes() == lb.tobytes())
    print(f"per-step costs bit-identical to in-process: {identical}")
    assert all(identical.values()), f"results differ between paths: {identical}"
    return identical


# ------------------------------------------------------------------ numbers
def summarize(bench: Bench) -> dict:
    """Throughput, ratios, verdicts, CPU per roll-out, the light part and the capacity."""
    B, K, R, per_round, rec = bench.B, bench.K, bench.R, bench.per_round, bench.rec
    n_total = B * K
    paths = {}
    for p in PATHS:
        d = {f: float(sum(rec[p][f])) for f in FIELDS}
        wall = d["wall"]
        paths[p] = {
            "rollouts": n_total,
            "wall_s": wall,
            "rollouts_per_s": n_total / wall,
            "ms_per_rollout": 1e3 * wall / n_total,
            "learner_cpu_s": d["learner_cpu"],
            "learner_cpu_fraction_of_wall": d["learner_cpu"] / wall,
            "router_cpu_s": d["router_cpu"],
            "service_cpu_s": d["service_cpu"],  # workers (bus), pool processes (pool), 0 (inproc)
            "service_cpu_ms_per_rollout": 1e3 * d["service_cpu"] / n_total,
            "other_processes_cores_busy": d["others_cpu"] / wall,
            "steal_cores": d["steal"] / wall,
            "warmup_batches": bench.warmups[p],
            "batch_wall_s": rec[p]["wall"],
        }
    tput = {p: paths[p]["rollouts_per_s"] for p in PATHS}
    w = {p: np.array(rec[p]["wall"]) for p in PATHS}
    rounds = [slice(r * per_round, (r + 1) * per_round) for r in range(R)]
    ratios = {
        "bus1_over_inproc": {"all": tput["bus1"] / tput["inproc"], "paired": spread(w["inproc"] / w["bus1"]),
                             "paired_by": "batch"},
        "bus2_over_bus1": {"all": tput["bus2"] / tput["bus1"],
                           "paired": spread([w["bus1"][s].sum() / w["bus2"][s].sum() for s in rounds]),
                           "paired_by": "round"},
        "pool2_over_pool1": {"all": tput["pool2"] / tput["pool1"],
                             "paired": spread([w["pool1"][s].sum() / w["pool2"][s].sum() for s in rounds]),
                             "paired_by": "round"},
        "bus2_over_pool2": {"all": tput["bus2"] / tput["pool2"], "paired": spread(w["pool2"] / w["bus2"]),
                            "paired_by": "batch"},
        "pool1_over_inproc": {"all": tput["pool1"] / tput["inproc"], "paired": spread(w["inproc"] / w["pool1"]),
                              "paired_by": "batch"},
    }
    verdict = {
        "bus1_over_inproc_at_least_0.95": ratios["bus1_over_inproc"]["all"] >= TARGET_BUS_OVERHEAD,
        "bus1_over_inproc_paired_median_at_least_0.95":
            ratios["bus1_over_inproc"]["paired"]["median"] >= TARGET_BUS_OVERHEAD,
        "bus2_over_bus1_at_least_1.8": ratios["bus2_over_bus1"]["all"] >= TARGET_SCALING,
        "bus2_over_bus1_paired_median_at_least_1.8": ratios["bus2_over_bus1"]["paired"]["median"] >= TARGET_SCALING,
    }
    cpu_ms = {"inproc (learner)": 1e3 * paths["inproc"]["learner_cpu_s"] / n_total,
              "bus1 (worker)": paths["bus1"]["service_cpu_ms_per_rollout"],
              "bus2 (workers)": paths["bus2"]["service_cpu_ms_per_rollout"],
              "pool1 (pool process)": paths["pool1"]["service_cpu_ms_per_rollout"],
              "pool2 (pool processes)": paths["pool2"]["service_cpu_ms_per_rollout"]}

    lr = bench.light_raw
    light, LK, NL = lr["light"], lr["LK"], lr["NL"]
    t_in_a, t_bus_a = np.array(lr["t_in"]) / LK, np.array(lr["t_bus"]) / LK
    overhead_s = float(np.median(t_bus_a - t_in_a))
    t3 = 1.0 / tput["inproc"]
    n_light = NL * LK
    learner_cpu_per = lr["cpu_bus"] / n_light
    router_cpu_per = lr["cpu_router"] / n_light
    worker_cpu_per = lr["cpu_worker"] / n_light
    light_res = {
        "task_n_steps": light.n_steps,
        "duration_s": light.skill.duration,
        "via_point_time_s": light.via_points[0].time,
        "rollouts_each": n_light,
        "batch_size": LK,
        "inproc_us_per_rollout_median": 1e6 * float(np.median(t_in_a)),
        "bus1_us_per_rollout_median": 1e6 * float(np.median(t_bus_a)),
        "overhead_us_per_rollout": 1e6 * overhead_s,
        "overhead_us_paired": spread(1e6 * (t_bus_a - t_in_a)),
        "learner_cpu_us_per_rollout_bus": 1e6 * learner_cpu_per,
        "router_cpu_us_per_rollout": 1e6 * router_cpu_per,
        "worker_cpu_us_per_rollout": 1e6 * worker_cpu_per,
        "evaluator_counters": lr["counters"],
        "other_processes_cores_busy": lr["others_cores"],
        "batch_wall_s_inproc": lr["t_in"],
        "batch_wall_s_bus1": lr["t_bus"],
    }
    # The learner's CPU per 3 s roll-out on the bus, less what it burns idle over that time
    # (polling threads, Zenoh): its marginal cost per roll-out when it waits ~T_3s between events.
    marginal_3s = {p: paths[p]["learner_cpu_s"] / n_total - bench.idle_cpu_fraction * paths[p]["wall_s"] / n_total
                   for p in ("bus1", "bus2")}
    capacity = {
        "t_3s_rollout_ms": 1e3 * t3,
        "learner_cpu_ms_per_3s_rollout_minus_idle": {p: 1e3 * v for p, v in marginal_3s.items()},
        "workers_per_learner_from_3s_learner_cpu": {p: t3 / v if v > 0 else float("inf")
                                                    for p, v in marginal_3s.items()},
        "workers_per_learner_from_overhead": t3 / overhead_s if overhead_s > 0 else float("inf"),
        "workers_per_learner_from_learner_cpu": t3 / learner_cpu_per if learner_cpu_per > 0 else float("inf"),
        "workers_per_router_from_router_cpu": t3 / router_cpu_per if router_cpu_per > 0 else float("inf"),
        "worker_utilisation_3s_if_overhead_serial": t3 / (t3 + overhead_s),
        "formula": "N = T_3s / c: the learner spends c per roll-out, serially; N workers return N results per "
                   "T_3s, i.e. ask N*c of learner time per T_3s, which saturates the learner at N = T_3s / c. "
                   "c = bus - in-process wall time per light roll-out gives a lower bound on N (it includes the "
                   "round trip, during which the learner waits); c = learner CPU per light roll-out is closer "
                   "to the real limit.",
    }
    return {"n_total": n_total, "paths": paths, "ratios": ratios, "verdict": verdict, "cpu_ms": cpu_ms,
            "t3": t3, "n_light": n_light, "light": light_res, "marginal_3s": marginal_3s, "capacity": capacity}


# ------------------------------------------------------------------- report
def report(bench: Bench, numbers: dict) -> None:
    """The markdown tables and lines on stdout."""
    info, task, worker_slots = bench.info, bench.task, bench.worker_slots
    B, K, R = bench.B, bench.K, bench.R
    n_total, paths, ratios = numbers["n_total"], numbers["paths"], numbers["ratios"]
    light, light_res, capacity = bench.light_raw["light"], numbers["light"], numbers["capacity"]
    n_light, LK, t3, marginal_3s = numbers["n_light"], bench.light_raw["LK"], numbers["t3"], numbers["marginal_3s"]
    print()
    print(f"## Rollout service over Zenoh ({info['date_utc']}, commit {info['commit']}"
          f"{' + uncommitted changes' if info['dirty'] else ''})")
    print()
    print(f"3 s task ({task.n_steps} control steps), {n_total} roll-outs per path ({B} batches x {K}, {R} rounds, "
          f"interleaved batch by batch); workers with {worker_slots} slot(s)")
    print()
    print("| path | roll-outs/s | ms/roll-out | learner CPU s (% of wall) | router CPU s "
          "| CPU ms/roll-out where it ran | others' CPU (cores) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for p in PATHS:
        d = paths[p]
        where = 1e3 * d["learner_cpu_s"] / n_total if p == "inproc" else d["service_cpu_ms_per_rollout"]
        print(f"| {NAMES[p]} | {d['rollouts_per_s']:.1f} | {d['ms_per_rollout']:.2f} | "
              f"{d['learner_cpu_s']:.2f} ({100 * d['learner_cpu_fraction_of_wall']:.1f} %) | "
              f"{d['router_cpu_s']:.2f} | {where:.2f} | {d['other_processes_cores_busy']:.2f} |")
    print()
    print("| ratio | all roll-outs | paired: median [quartiles] (min - max) | target |")
    print("|---|---:|---:|---|")
    labels = {"bus1_over_inproc": ("bus 1 worker / in-process", TARGET_BUS_OVERHEAD),
              "bus2_over_bus1": ("bus 2 workers / bus 1 worker", TARGET_SCALING),
              "pool2_over_pool1": ("Pool 2 / Pool 1 (reference)", None),
              "bus2_over_pool2": ("bus 2 workers / Pool 2", None),
              "pool1_over_inproc": ("Pool 1 / in-process", None)}
    for key, (label, target) in labels.items():
        x = ratios[key]
        q = x["paired"]
        tgt = "-" if target is None else f">= {target}: all {'met' if x['all'] >= target else 'NOT met'}, " \
              f"paired median {'met' if q['median'] >= target else 'NOT met'}"
        print(f"| {label} | {x['all']:.3f} | {q['median']:.3f} [{q['q1']:.3f}, {q['q3']:.3f}] "
              f"({q['min']:.3f} - {q['max']:.3f}), {q['n']} {x['paired_by']}{'es' if x['paired_by'] == 'batch' else 's'} "
              f"| {tgt} |")
    print()
    print("steal (cores) per path: " + ", ".join(f"{p} {paths[p]['steal_cores']:.3f}" for p in PATHS))
    print(f"idle learner (bus evaluator open, nothing to do): {100 * bench.idle_cpu_fraction:.2f} % of a core")
    print(f"evaluator counters during the timed batches: {bench.counters_timed}; warm-up batches: {bench.warmups}")
    if any(bench.counters_timed.values()):
        print("WARNING: re-dispatched, duplicate or rejected results in timed batches: the bus timings include them")
    print(f"roll-outs per worker process (warm-ups and light part included): {bench.served}")
    print()
    print(f"light task ({light.n_steps} control steps, {n_light} roll-outs each, batches of {LK}, interleaved):")
    print()
    print("| | us/roll-out |")
    print("|---|---:|")
    print(f"| in-process (median of batches) | {light_res['inproc_us_per_rollout_median']:.0f} |")
    print(f"| bus, 1 worker (median of batches) | {light_res['bus1_us_per_rollout_median']:.0f} |")
    q = light_res["overhead_us_paired"]
    print(f"| overhead = bus - in-process (median [quartiles] of paired batches) | {q['median']:.0f} "
          f"[{q['q1']:.0f}, {q['q3']:.0f}] |")
    print(f"| learner CPU per bus roll-out | {light_res['learner_cpu_us_per_rollout_bus']:.0f} |")
    print(f"| router CPU per bus roll-out | {light_res['router_cpu_us_per_rollout']:.0f} |")
    print(f"| worker CPU per bus roll-out | {light_res['worker_cpu_us_per_rollout']:.0f} |")
    print(f"\nothers' CPU during the light part: {light_res['other_processes_cores_busy']:.2f} cores busy")
    print()
    print(f"workers one learner can keep busy on the 3 s task (T_3s = {capacity['t_3s_rollout_ms']:.2f} ms): "
          f"T_3s / overhead = {capacity['workers_per_learner_from_overhead']:.0f} "
          f"({'a lower bound' if worker_slots == 1 else 'overhead and learner work overlap with 2+ slots'}); "
          f"T_3s / learner CPU = {capacity['workers_per_learner_from_learner_cpu']:.0f}; "
          f"router: T_3s / router CPU = {capacity['workers_per_router_from_router_cpu']:.0f}; "
          f"T_3s / (T_3s + overhead) = {100 * capacity['worker_utilisation_3s_if_overhead_serial']:.1f} %")
    print("learner CPU per 3 s roll-out on the bus less its idle burn: "
          + ", ".join(f"{p} {1e3 * v:.2f} ms (T_3s / that = {t3 / v:.0f} workers)" for p, v in marginal_3s.items()))


def write_results(bench: Bench, numbers: dict, identical: dict[str, bool]) -> None:
    args = bench.args
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {
        "benchmark": "bus_throughput",
        "machine": bench.info,
        "config": {"task": str(args.task), "batches": bench.B, "batch_size": bench.K, "rounds": bench.R,
                   "sigma": args.sigma, "seed": args.seed, "light_rollouts": numbers["n_light"],
                   "light_batch": bench.light_raw["LK"], "worker_slots": bench.worker_slots,
                   "segments": {str(k): list(v) for k, v in SEGMENTS.items()},
                   "bus_config": BusConfig().__dict__},
        "throughput": numbers["paths"],
        "ratios": numbers["ratios"],
        "cpu_ms_per_rollout_where_it_ran": numbers["cpu_ms"],
        "targets": {"bus1_over_inproc": TARGET_BUS_OVERHEAD, "bus2_over_bus1": TARGET_SCALING},
        "verdict": numbers["verdict"],
        "identical": identical,
        "idle_learner_cpu_fraction": bench.idle_cpu_fraction,
        "evaluator_counters_timed": bench.counters_timed,
        "worker_rollouts_logged": bench.served,
        "light": numbers["light"],
        "capacity": numbers["capacity"],
        "load_average_at_end": list(os.getloadavg()),
        "finished_utc": _dt.datetime.now(_dt.UTC).isoformat(),
    }
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    end_on_signals()  # a SIGTERM (or SIGHUP) ends the run through the finally clauses: no service left behind

    bench = Bench(args)
    try:
        bench.set_up()
        bench.measure_idle()
        bench.run_rounds()
        bench.run_light()
    finally:
        bench.close()
    identical = check_identical(bench)
    numbers = summarize(bench)
    report(bench, numbers)
    write_results(bench, numbers, identical)
    return 0


if __name__ == "__main__":
    sys.exit(main())
