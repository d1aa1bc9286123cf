"""Learner wall time with and without Rerun logging, measured in the same run.

    .venv/bin/python benchmarks/logging_overhead.py [--updates 30] [--repeats 3]

Runs `skillbus learn` in this process (services/learner/run.py, in-process roll-outs)
on tasks/paper_5_1.toml with the default recording (<run>/recording.rrd: curves, joint
plots, roll-outs, the UR5 along the mean trajectory) and with --no-rerun, alternating
(A B B A ...), and reports the median of the paired ratios. Target: under 5 % more.
Also checks that the learned weights are bit-identical with and without logging.
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from skillbus.runs.folder import RunFolder
from skillbus_learner.run import LearnConfig, run

ROOT = Path(__file__).resolve().parents[1]
TASK = ROOT / "tasks" / "paper_5_1.toml"


def one(out: Path, rerun: bool, updates: int) -> float:
    started = time.perf_counter()
    run(LearnConfig(task_path=TASK, algorithm="bayes-pi2", seed=0, updates=updates, out=out, progress=False,
                    rerun=rerun))
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        one(tmp / "warm", True, 2)  # imports, URDF, caches
        on, off, ratios, sizes = [], [], [], []
        for i in range(args.repeats):
            order = (True, False) if i % 2 == 0 else (False, True)
            times = {}
            for rerun in order:
                out = tmp / f"{'on' if rerun else 'off'}{i}"
                times[rerun] = one(out, rerun, args.updates)
            on.append(times[True])
            off.append(times[False])
            ratios.append(times[True] / times[False])
            sizes.append((tmp / f"on{i}" / "recording.rrd").stat().st_size)
            a, b = (RunFolder(tmp / f"{name}{i}").read_result() for name in ("on", "off"))
            assert np.array_equal(a["weights"], b["weights"]), "logging changed the learned weights"
    result = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit,
        "updates": args.updates,
        "seconds_with_logging": on,
        "seconds_without_logging": off,
        "paired_ratios": ratios,
        "median_ratio": statistics.median(ratios),
        "recording_bytes": sizes,
        "weights_identical": True,
    }
    print(f"| | median s | runs |\n|---|---:|---|\n| with logging | {statistics.median(on):.2f} | "
          f"{', '.join(f'{x:.2f}' for x in on)} |\n| without | {statistics.median(off):.2f} | "
          f"{', '.join(f'{x:.2f}' for x in off)} |")
    print(f"with / without = {result['median_ratio']:.3f} (paired ratios {', '.join(f'{r:.3f}' for r in ratios)}); "
          f"target < 1.05: {'met' if result['median_ratio'] < 1.05 else 'NOT met'}; "
          f"recording {statistics.median(sizes) / 1e6:.1f} MB for {args.updates} updates; weights bit-identical")
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "logging_overhead.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
