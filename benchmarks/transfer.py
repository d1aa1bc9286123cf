""".venv/bin/python benchmarks/transfer.py [--tasks paper_5_1 paper_5_2_corrected] [--profiles ur5-cb3 ur5e]

How skills transfer to arms that differ as real ones do (issue 22's benchmark).

For each task and profile it learns, with `skillbus learn` in this process's machine:

* ``ilc``: nominal ILC, learned on the profile's one arm;
* ``ilc+ensemble``: ILC over an ensemble of the uncertainty below (``--arms`` drawn and the
  corners, objective worst, passage speeds 1, 0.7, 0.5, 0.35, 0.25);
* ``ilc+per-joint``: the same ensemble, with ILC's per-joint passage (each joint slowed
  until its error's spread over the arms is within 0.95 x the tolerance);
* ``bayes-pi2``: the paper's learner on the nominal arm, the best of the rest on 5.1;
* ``bayes-pi2+executed``: the same with ``bayes_target = "executed"`` (Eq. 15 conditioned on
  the target corrected by what the arm executed, the paper's y_t);
* any other algorithm name (``cma-es``, ``pibb``, ``pi2``): that learner on the nominal arm;

then rolls each run's final skill out on ``--held-out`` arms drawn with another seed plus
the corners (`skillbus transfer`), and once more on the same arms with one more cycle of
command delay (a late packet), reported as its own row. The uncertainty is the issue's
minimum unless given: servo lag +-3 ms, payload 0-2 kg, friction x0.5-2, compensation
0.8-1.0.

Reports, per run: the worst and p90 via-point error on the held-out arms, misses of the
tolerance, protective stops, smoothness relative to the imitation (median over the arms),
roll-outs (candidates x arms) and wall time (of learning: in process, or with ``--workers N``
on the bus, a router and N worker processes on this machine). Writes benchmarks/results/<--out>.json and .md (default transfer).
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from skillbus.testing.harness import Services, end_on_signals

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
SKILLBUS = [sys.executable, "-m", "skillbus.cli"]
UNCERTAINTY = ("servo_lag = [-3.0, 3.0]\npayload_mass = [0.0, 2.0]\nfriction_scale = [0.5, 2.0]\n"
               "friction_compensation = [0.8, 1.0]\n")
SCALES = "ilc_speed_scales = [1.0, 0.7, 0.5, 0.35, 0.25]\nilc_steps_per_scale = 3\n"
PER_JOINT = 'ilc_passage = "per-joint"\n'
EXECUTED = 'bayes_target = "executed"\n'


def with_uncertainty(text: str, profile: str, arms: int, ranges: str, learner_extra: str = "") -> str:
    """The task file ``text`` on ``profile`` with an [uncertainty] table (and ILC's passage speeds)."""
    lines, out, in_sim = text.splitlines(), [], False
    for line in lines:  # [sim] becomes the profile alone (the uncertainty needs a UR profile)
        if line.strip() == "[sim]":
            out += ["[sim]", f'profile = "{profile}"']
            in_sim = True
            continue
        if in_sim and line.startswith("["):
            in_sim = False
        if in_sim:
            continue
        out.append(line)
        if line.strip() == "[learner]" and learner_extra:
            out += learner_extra.strip().splitlines()
    if "[sim]" not in text:
        out += ["", "[sim]", f'profile = "{profile}"']
    table = f"\n[uncertainty]\narms = {arms}\nseed = 1\nobjective = \"worst\"\ncorners = true\n{ranges}"
    return "\n".join(out) + "\n" + table


def learn(task: Path, algorithm: str, out: Path, profile: str, updates: int, bus: tuple[str, ...] = ()) -> float:
    """`skillbus learn` of ``task``; ``bus``: its options to learn on the bus's workers instead of in process."""
    started = time.perf_counter()
    subprocess.run([*SKILLBUS, "learn", str(task), "--algorithm", algorithm, "--profile", profile, "--seed", "0",
                    "--updates", str(updates), "--no-rerun", "--no-progress", "--out", str(out), *bus],
                   check=True, capture_output=True, text=True)
    return time.perf_counter() - started


def transfer(run: Path, arms_from: Path, held_out: int) -> dict:
    subprocess.run([*SKILLBUS, "transfer", str(run), "--arms-from", str(arms_from), "--arms", str(held_out)],
                   check=True, capture_output=True, text=True)
    return json.loads((run / "run.json").read_text())["transfer"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    parser.add_argument("--tasks", nargs="+", default=["paper_5_1", "paper_5_2_corrected"])
    parser.add_argument("--profiles", nargs="+", default=["ur5-cb3"])
    parser.add_argument("--learners", nargs="+", default=["ilc", "ilc+ensemble", "ilc+per-joint", "bayes-pi2"])
    parser.add_argument("--held-out", type=int, default=50)
    parser.add_argument("--arms", type=int, default=4, help="drawn arms of the training ensemble (plus its corners)")
    parser.add_argument("--uncertainty", default=UNCERTAINTY, help="the [uncertainty] ranges, TOML lines")
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--out", default="transfer", help="results file name in benchmarks/results (.json, .md)")
    parser.add_argument("--workers", type=int, default=0,
                        help="learn on the bus with a router and this many worker processes on 127.0.0.1 (trust "
                             "checks at their defaults); 0, the default: in process")
    args = parser.parse_args()
    end_on_signals()  # killed, it still stops the services it started
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name, contextlib.ExitStack() as stack:
        tmp = Path(tmp_name)
        bus: tuple[str, ...] = ()
        if args.workers > 0:
            services = stack.enter_context(Services(tmp))
            endpoint = services.router()
            services.worker("workers", n=args.workers)
            bus = ("--distributed", "--connect", endpoint)
        for name in args.tasks:
            text = (ROOT / "tasks" / f"{name}.toml").read_text()
            for profile in args.profiles:
                delay = {"ur5-cb3": 1, "ur5e": 2}[profile]
                arms_from = tmp / f"{name}_{profile}_arms.toml"
                arms_from.write_text(with_uncertainty(text, profile, args.arms, args.uncertainty))
                late = tmp / f"{name}_{profile}_late.toml"  # the same arms, one cycle of delay more
                late.write_text(with_uncertainty(text, profile, args.arms, args.uncertainty
                                                 + f"command_delay_cycles = [{delay + 1}, {delay + 1}]\n"))
                robust = tmp / f"{name}_{profile}_robust.toml"
                robust.write_text(with_uncertainty(text, profile, args.arms, args.uncertainty, SCALES))
                per_joint = tmp / f"{name}_{profile}_per_joint.toml"
                per_joint.write_text(with_uncertainty(text, profile, args.arms, args.uncertainty, PER_JOINT))
                executed = tmp / f"{name}_{profile}_executed.toml"  # the nominal task, the paper's y_t
                executed.write_text(text.replace("[learner]\n", "[learner]\n" + EXECUTED, 1))
                for learner in args.learners:
                    out = tmp / f"{name}_{profile}_{learner}"
                    task, algorithm = {"ilc+ensemble": (robust, "ilc"), "ilc+per-joint": (per_joint, "ilc"),
                                       "bayes-pi2+executed": (executed, "bayes-pi2")}.get(
                        learner, (ROOT / "tasks" / f"{name}.toml", learner))
                    wall = learn(task, algorithm, out, profile, args.updates, bus)
                    meta = json.loads((out / "run.json").read_text())
                    size = meta.get("ensemble", {}).get("size", 1)
                    for label, source in (("", arms_from), (" +1 delay cycle", late)):
                        report = transfer(out, source, args.held_out)
                        final = next(p for p in report["policies"] if p["policy"] == "final")
                        rows.append({"task": name, "profile": profile, "learner": learner + label,
                                     "held_out": report["drawn"] + report["corners"], "worst": final["worst"],
                                     "p90": final["p90"], "median": final["median"], "misses": final["misses"],
                                     "stops": final["stops"], "smoothness": final["smoothness_ratio"],
                                     "candidates": int(meta["rollouts"]), "rollouts": int(meta["rollouts"]) * size,
                                     "wall_s": wall, "stop_reason": meta.get("stop_reason", "")})
                        print(json.dumps(rows[-1]), flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    result = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load": load, "workers": args.workers,
              "uncertainty": args.uncertainty,
              "arms": args.arms, "held_out": args.held_out, "rows": rows}
    (RESULTS / f"{args.out}.json").write_text(json.dumps(result, indent=2))
    md = ["| task | profile | learner | held-out arms | worst (mrad) | p90 (mrad) | misses | stops | smoothness | "
          "roll-outs (candidates) | wall (s) |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['task']} | {r['profile']} | {r['learner']} | {r['held_out']} | {1e3 * r['worst']:.2f} | "
                  f"{1e3 * r['p90']:.2f} | {r['misses']} | {r['stops']} | {r['smoothness']:.2f}x | "
                  f"{r['rollouts']} ({r['candidates']}) | {r['wall_s']:.0f} |")
    (RESULTS / f"{args.out}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
