""".venv/bin/python benchmarks/robot_overhead.py [--executions 5] [--profile ur5-cb3]

The robot worker's overhead per execution beyond the motion itself (issue 23's benchmark),
measured on the UR controller emulator (skillbus.testing.ur_emulator) with the real ur_rtde.

It learns paper 5.1 with ILC in the simulator (seconds), starts a router, an emulator and
`skillbus robot` (``--speed-fraction`` as given), and runs `skillbus learn --robot --init`
for ``--executions - 1`` updates: each policy executed once. From the robot's log it reads
each execution's parts (connect: the RTDE receive and control interfaces and the control
script's upload; movej: the move back to the first pose from the last one; stream: the
servoJ stream, the skill itself; settle; finish: servoStop, stopScript, the disconnects),
and from the run folder the learner's wall time per execution (job out to result in,
recording kept). Overhead = wall time per execution - the skill's duration.

Writes benchmarks/results/robot_overhead.json and prints a table (docs/benchmarks.md,
"The robot worker's overhead").
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
import json
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

from skillbus.runs.folder import RunFolder
from skillbus.testing.harness import Services, end_on_signals
from skillbus.testing.ur_emulator import start_ur_emulator

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PARTS = ("connect", "movej", "stream", "settle", "finish")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--executions", type=int, default=5, help="executions on the emulated arm (default 5)")
    parser.add_argument("--profile", default="ur5-cb3", choices=("ur5-cb3", "ur5e"))
    parser.add_argument("--speed-fraction", type=float, default=0.1, help="the robot's moveJ speed (default 0.1)")
    args = parser.parse_args(argv)
    end_on_signals()  # killed, it still stops every service it started (its finally clauses run)
    if args.executions < 2:
        parser.error("--executions is at least 2")
    with tempfile.TemporaryDirectory(prefix="skillbus-robot-bench-") as tmp:
        work = Path(tmp)
        with Services(work) as s:
            sim = work / "sim"
            done = s.cli("learn", str(ROOT / "tasks" / "paper_5_1.toml"), "--algorithm", "ilc", "--profile",
                         args.profile, "--out", str(sim), "--no-progress", "--no-rerun", timeout=600)
            if done.returncode != 0:
                raise SystemExit(done.stderr[-3000:])
            s.router()
            with start_ur_emulator(work / "emulator", profile=args.profile, servo_lag=0.037, payload_mass=1.6) as emu:
                s.start_service("robot", "--robot-ip", emu.host, "--id", "bench", "--yes", "--speed-fraction",
                                str(args.speed_fraction), "--recordings", str(work / "recordings"), "--connect",
                                s.endpoint or "", name="robot", what="the robot worker", timeout=60)
                out = work / "on_arm"
                started = time.perf_counter()
                run = s.cli("learn", "--robot", "bench", "--init", str(sim), "--updates", str(args.executions - 1),
                            "--out", str(out), "--no-progress", "--no-rerun", "--connect", s.endpoint or "",
                            timeout=60 * args.executions + 120)
                wall = time.perf_counter() - started
                if run.returncode != 0:
                    raise SystemExit(run.stderr[-3000:])
                s.stop("robot")
            log = (work / "robot.log").read_text()
        folder = RunFolder(out)
        executions = folder.read_executions()
        duration = float(re.search(r"^duration\s*=\s*([0-9.]+)", (sim / "task.toml").read_text(), re.M).group(1))
    parts = {p: [float(x) for x in re.findall(rf"\b{p} ([0-9.]+) s", log)] for p in PARTS}
    gaps = [b["time"] - a["time"] for a, b in zip(executions, executions[1:], strict=False)]
    arm = [e["rollout_seconds"] for e in executions]
    result = {
        "date": time.strftime("%Y-%m-%d"), "machine": os.uname().machine, "cpus": os.cpu_count(),
        "load": os.getloadavg(), "profile": args.profile, "speed_fraction": args.speed_fraction,
        "skill_duration_s": duration, "executions": len(executions), "learn_wall_s": wall,
        "parts_median_s": {p: statistics.median(v) for p, v in parts.items() if v},
        "robot_seconds_per_execution_median": statistics.median(arm),
        "learner_seconds_between_executions_median": statistics.median(gaps) if gaps else None,
        "overhead_s": statistics.median(arm) - duration,
        "via_point_errors": [e["via_point_error"] for e in executions],
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "robot_overhead.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"{len(executions)} executions of a {duration:g} s skill on the emulated {args.profile} "
          f"(speed fraction {args.speed_fraction:g}), load {result['load'][0]:.2f}:")
    print("| part | median (s) |\n|---|---:|")
    for p, v in result["parts_median_s"].items():
        print(f"| {p} | {v:.3f} |")
    print(f"| the robot's time per execution | {result['robot_seconds_per_execution_median']:.3f} |")
    if gaps:
        print(f"| the learner's time between executions | {result['learner_seconds_between_executions_median']:.3f} |")
    print(f"overhead beyond the skill: {result['overhead_s']:.3f} s per execution; via-point errors "
          + ", ".join(f"{e:.3g}" for e in result["via_point_errors"]) + " rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
