""".venv/bin/python benchmarks/learning.py

Learning statistics over seeds: PI2, Bayesian-PI2 and one-shot conditioning on the
paper's tasks.

For each task (default tasks/paper_5_1.toml, tasks/paper_5_2.toml as printed and
tasks/paper_5_2_corrected.toml), each algorithm (pi2, bayes-pi2, conditioning) and each
seed 0..N-1, runs ``skillbus.learn.loop.learn(task, algorithm, seed)`` in-process, in a
``multiprocessing`` Pool with the 'spawn' start method (PyBullet's DIRECT client does
not survive fork), one run per pool task.

Per run it records:
  rollouts_to_1e-2, rollouts_to_1e-3
      exploration roll-outs (the curve's 'rollouts' column) done when the noise-free
      mean's via-point error (max over via-points and joints, rad) first falls below
      0.01 and 0.001 rad; None if it never does. The one noise-free evaluation of the
      mean after every update is NOT counted (add 1 per update for the total number of
      simulations). 0 means the imitation (update 0) or the conditioning already met it.
  final via-point error (overall and per via-point), final smoothness part, final cost,
  number of updates, stop reason, wall time of the run, final tracking error
  (max |executed - commanded| q), max |executed qdd|, max |executed qd|, and the whole
  learning curve.

Writes benchmarks/results/learning.json (raw per-run results and curves),
benchmarks/results/learning_summary.json and .md (per task x algorithm: median and
interquartile range over seeds of each metric, number of seeds that reached each
tolerance), and the plots docs/img/learning_<task>.png (cost and via-point error of the
noise-free mean per update, median and 25-75 % band over seeds) and
docs/img/trajectories_<task>.png (seed 0: demonstrations, ProMP mean, final executed
trajectories, via-points).

Medians of "roll-outs to tolerance" count a seed that never reached it as +inf, so a
median is "not reached" when fewer than half of the seeds reached it.

Options: --seeds N (default 10), --tasks PATH [PATH ...], --algorithms A [A ...],
--workers N (default 2), --max-updates N (override the task files, for quick checks),
--no-plots.
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import os

# One BLAS thread per worker process (inherited by the spawned workers).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import datetime as _dt
import json
import multiprocessing as mp
import platform
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
IMG = ROOT / "docs" / "img"
DEFAULT_TASKS = ("tasks/paper_5_1.toml", "tasks/paper_5_2.toml", "tasks/paper_5_2_corrected.toml")
ALGORITHMS = ("pi2", "bayes-pi2", "conditioning")
TOLERANCES = (1e-2, 1e-3)
COLORS = {"pi2": "tab:blue", "bayes-pi2": "tab:red", "conditioning": "tab:green"}
LABELS = {"pi2": "PI2", "bayes-pi2": "Bayesian-PI2", "conditioning": "conditioning (Eq. 15)"}

METRICS = (
    # key, header, format
    ("rollouts_to_1e-2", "roll-outs to 1e-2 rad", "{:.0f}"),
    ("rollouts_to_1e-3", "roll-outs to 1e-3 rad", "{:.0f}"),
    ("final_via_point_error", "final via-pt err (rad)", "{:.2e}"),
    ("final_smoothness", "final smoothness", "{:.3g}"),
    ("final_cost", "final cost", "{:.3g}"),
    ("n_updates", "updates", "{:.0f}"),
    ("wall_time", "wall time (s)", "{:.1f}"),
    ("final_tracking_error", "tracking err (rad)", "{:.2e}"),
    ("max_abs_qdd", "max abs qdd (rad/s2)", "{:.3g}"),
    ("max_abs_qd", "max abs qd (rad/s)", "{:.3g}"),
)


def tol_key(tol: float) -> str:
    return f"rollouts_to_{tol:.0e}".replace("e-0", "e-")


# ------------------------------------------------------------------ worker side
def run_one(job: tuple[str, str, int, int | None, bool]) -> dict:
    """One learning run; the trajectories only when ``keep`` (seed 0)."""
    task_path, algorithm, seed, max_updates, keep = job
    from skillbus.learn.loop import learn
    from skillbus.task.spec import load_task

    task = load_task(ROOT / task_path)
    t0 = time.perf_counter()
    res = learn(task, algorithm, seed, max_updates=max_updates)
    wall = time.perf_counter() - t0
    curve = res.curve
    errors = [row["via_point_error"] for row in curve]
    out: dict = {
        "task": task.name,
        "task_file": task_path,
        "algorithm": algorithm,
        "seed": seed,
        "pid": os.getpid(),
    }
    for tol in TOLERANCES:
        hit = next((row["rollouts"] for row in curve if row["via_point_error"] < tol), None)
        out[tol_key(tol)] = None if hit is None else int(hit)
    ex = res.final.execution
    final_cost = res.final.cost
    out.update(
        {
            "final_via_point_error": final_cost.max_via_point_error,
            "final_via_point_error_per_point": np.abs(final_cost.via_point_error).max(axis=1).tolist(),
            "final_smoothness": final_cost.parts["smoothness"],
            "final_via_point_part": final_cost.parts["via_point"],
            "final_terminal": final_cost.parts["terminal"],
            "final_cost": final_cost.total,
            "n_updates": int(curve[-1]["update"]),
            "n_rollouts": int(curve[-1]["rollouts"]),
            "stop_reason": res.stop_reason,
            "wall_time": wall,
            "final_tracking_error": res.final.tracking_error,
            "max_abs_qdd": float(np.abs(ex.qdd).max()),
            "max_abs_qd": float(np.abs(ex.qd).max()),
            "max_abs_qd_per_joint": np.abs(ex.qd).max(axis=0).tolist(),
            "finite": bool(
                np.all(np.isfinite(res.weights))
                and np.isfinite(final_cost.total)
                and all(np.isfinite(row["cost"]) for row in curve)
            ),
            "min_via_point_error_on_curve": float(np.min(errors)),
            "curve": [{k: (float(v) if k not in ("update", "rollouts") else int(v)) for k, v in row.items()}
                      for row in curve],
        }
    )
    if keep:
        mean, std = res.promp.distribution(ex.t)
        out["traj"] = {
            "t": ex.t,
            "q": ex.q,
            "q_commanded": res.final.q_commanded,
            "demos": [(d.t, d.q) for d in res.demos],
            "promp_mean": mean,
            "promp_std": std,
            "via_points": [(v.time, np.asarray(v.q)) for v in task.via_points],
        }
    return out


# ------------------------------------------------------------------ summaries
def quartiles(values: list) -> tuple[float, float, float]:
    """25/50/75 % of values, None counted as +inf."""
    a = np.array([np.inf if v is None else float(v) for v in values])
    if a.size == 0:
        return (np.nan, np.nan, np.nan)
    finite = np.isfinite(a)
    if finite.all():
        return tuple(float(x) for x in np.percentile(a, [25, 50, 75]))
    # Percentiles with +inf: sort and interpolate only between finite neighbours.
    s = np.sort(a)
    out = []
    for p in (25, 50, 75):
        pos = (s.size - 1) * p / 100.0
        lo, hi = int(np.floor(pos)), int(np.ceil(pos))
        if not np.isfinite(s[hi]):
            out.append(np.inf)
        else:
            out.append(float(s[lo] + (s[hi] - s[lo]) * (pos - lo)))
    return tuple(out)


def summarize(runs: list[dict], tasks: list[str], algorithms: list[str]) -> list[dict]:
    rows = []
    for task in tasks:
        for alg in algorithms:
            sel = [r for r in runs if r["task"] == task and r["algorithm"] == alg]
            if not sel:
                continue
            row: dict = {"task": task, "algorithm": alg, "n_seeds": len(sel)}
            for key, _, _ in METRICS:
                q25, q50, q75 = quartiles([r[key] for r in sel])
                row[key] = {"median": q50, "q25": q25, "q75": q75}
            for tol in TOLERANCES:
                row[f"reached_{tol:.0e}"] = sum(r[tol_key(tol)] is not None for r in sel)
            reasons: dict[str, int] = {}
            for r in sel:
                reasons[r["stop_reason"]] = reasons.get(r["stop_reason"], 0) + 1
            row["stop_reasons"] = reasons
            row["all_finite"] = all(r["finite"] for r in sel)
            pp = np.array([r["final_via_point_error_per_point"] for r in sel])
            row["final_via_point_error_per_point_median"] = np.median(pp, axis=0).tolist()
            rows.append(row)
    return rows


def fmt(value: float, spec: str) -> str:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return "n/a"
    if np.isinf(value):
        return "not reached"
    return spec.format(value)


def markdown(summary: list[dict], n_seeds: int) -> str:
    lines = []
    head = ["task", "algorithm"] + [h for _, h, _ in METRICS] + ["reached 1e-2", "reached 1e-3", "stop"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for row in summary:
        cells = [row["task"], row["algorithm"]]
        for key, _, spec in METRICS:
            m = row[key]
            if m["q25"] == m["q75"] == m["median"]:
                cells.append(fmt(m["median"], spec))
            else:
                cells.append(f"{fmt(m['median'], spec)} [{fmt(m['q25'], spec)}, {fmt(m['q75'], spec)}]")
        cells.append(f"{row['reached_1e-02']}/{row['n_seeds']}")
        cells.append(f"{row['reached_1e-03']}/{row['n_seeds']}")
        cells.append(", ".join(f"{k} {v}" for k, v in sorted(row["stop_reasons"].items())))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"Median [25 %, 75 %] over {n_seeds} seeds. Roll-outs are exploration roll-outs; the one "
        "noise-free evaluation per update is not counted; a seed that never reached a tolerance "
        "counts as +inf."
    )
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ plots
def save_png(fig, path: Path) -> None:
    """Save at 110 dpi as a 256-colour palette PNG (a few times smaller than RGBA)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    img.save(path, format="PNG", optimize=True)


def padded(curves: list[np.ndarray]) -> np.ndarray:
    """Stack curves of different lengths, carrying a stopped run's last value forward."""
    n = max(len(c) for c in curves)
    return np.array([np.concatenate([c, np.full(n - len(c), c[-1])]) for c in curves])


def plot_learning(runs: list[dict], task: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    per_update = {r["curve"][1]["rollouts"] for r in runs
                  if r["task"] == task and r["algorithm"] != "conditioning" and len(r["curve"]) > 1}
    xlabel = f"update ({per_update.pop()} exploration roll-outs each)" if len(per_update) == 1 else "update"
    for ax, key, title in (
        (axes[0], "cost", "cost of the noise-free mean"),
        (axes[1], "via_point_error", "via-point error of the mean (rad, max over joints)"),
    ):
        for alg in ("pi2", "bayes-pi2"):
            sel = [r for r in runs if r["task"] == task and r["algorithm"] == alg]
            if not sel:
                continue
            M = padded([np.array([row[key] for row in r["curve"]]) for r in sel])
            x = np.arange(M.shape[1])
            q25, q50, q75 = np.percentile(M, [25, 50, 75], axis=0)
            ax.plot(x, q50, color=COLORS[alg], label=f"{LABELS[alg]} (median, n={len(sel)})")
            ax.fill_between(x, q25, q75, color=COLORS[alg], alpha=0.25, linewidth=0)
        cond = [r for r in runs if r["task"] == task and r["algorithm"] == "conditioning"]
        if cond:
            value = float(np.median([r["curve"][-1][key] for r in cond]))
            ax.axhline(value, color=COLORS["conditioning"], linestyle="--", label=LABELS["conditioning"])
        if key == "via_point_error":
            for tol in TOLERANCES:
                ax.axhline(tol, color="0.5", linewidth=0.7, linestyle=":")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{task}: median and 25-75 % over seeds", fontsize=11)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def plot_trajectories(runs: list[dict], task: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    from skillbus.robot.sim import JOINT_NAMES

    seed0 = {r["algorithm"]: r for r in runs if r["task"] == task and "traj" in r}
    if not seed0:
        return
    ref = next(iter(seed0.values()))["traj"]
    fig, axes = plt.subplots(3, 2, figsize=(10, 8), dpi=110, sharex=True)
    for j, ax in enumerate(axes.flat):
        for k, (t, q) in enumerate(ref["demos"]):
            ax.plot(t, q[:, j], color="0.65", linewidth=0.6, label="demonstrations" if k == 0 else None)
        ax.plot(ref["t"], ref["promp_mean"][:, j], color="k", linewidth=1.2, label="ProMP mean")
        for alg in ALGORITHMS:
            if alg in seed0:
                tr = seed0[alg]["traj"]
                ax.plot(tr["t"], tr["q"][:, j], color=COLORS[alg], linewidth=1.1,
                        linestyle="--" if alg == "conditioning" else "-", label=f"{LABELS[alg]}, executed")
        for i, (tv, qv) in enumerate(ref["via_points"]):
            ax.plot([tv], [qv[j]], marker="o", markersize=6, markerfacecolor="none", markeredgecolor="m",
                    markeredgewidth=1.5, linestyle="none", label="via-points" if i == 0 else None)
        ax.set_title(JOINT_NAMES[j], fontsize=9)
        ax.set_ylabel("rad", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=8)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    fig.suptitle(f"{task}, seed 0: final executed joint trajectories", fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    save_png(fig, path)
    plt.close(fig)


# ------------------------------------------------------------------ main
def machine_info() -> dict:
    model = ""
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return {
        "cpu": model,
        "nproc": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "commit": subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                                 capture_output=True, text=True).stdout.strip(),
        "dirty": bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                                     capture_output=True, text=True).stdout.strip()),
        "packages": {p: version(p) for p in ("numpy", "scipy", "pybullet", "example-robot-data", "matplotlib", "skillbus")},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="learning statistics over seeds")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-updates", type=int, default=None)
    parser.add_argument("--no-plots", action="store_true")
    args = parser.parse_args(argv)

    from skillbus.task.spec import load_task

    task_names = [load_task(ROOT / p).name for p in args.tasks]
    # Long runs first so the pool's tail is short.
    jobs = [
        (p, alg, seed, args.max_updates, seed == 0)
        for alg in sorted(args.algorithms, key=lambda a: a == "conditioning")
        for seed in range(args.seeds)
        for p in args.tasks
    ]
    started = time.perf_counter()
    date = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    load_start = list(os.getloadavg())
    machine = machine_info()  # at the start: the commit the workers import
    runs: list[dict] = []
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers, maxtasksperchild=None) as pool:
        for i, r in enumerate(pool.imap_unordered(run_one, jobs), 1):
            runs.append(r)
            print(
                f"[{i:3d}/{len(jobs)}] {r['task']:20s} {r['algorithm']:12s} seed {r['seed']:2d}: "
                f"{r['n_updates']:3d} updates ({r['stop_reason']}), via-point error "
                f"{r['final_via_point_error']:.2e} rad, to 1e-2 {r['rollouts_to_1e-2']}, to 1e-3 "
                f"{r['rollouts_to_1e-3']}, {r['wall_time']:.1f} s",
                flush=True,
            )
    total = time.perf_counter() - started
    order = {(t, a): k for k, (t, a) in enumerate((t, a) for t in task_names for a in ALGORITHMS)}
    runs.sort(key=lambda r: (order[(r["task"], r["algorithm"])], r["seed"]))

    meta = {
        "command": ".venv/bin/python benchmarks/learning.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date_utc": date,
        "machine": machine,
        "workers": args.workers,
        "start_method": "spawn",
        "seeds": args.seeds,
        "tasks": args.tasks,
        "algorithms": args.algorithms,
        "max_updates_override": args.max_updates,
        "total_wall_time_s": total,
        "load_average_at_start": load_start,
        "load_average_at_end": list(os.getloadavg()),
        "note": "rollouts_to_* count exploration roll-outs only; the noise-free evaluation per update is not counted",
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    raw = [{k: v for k, v in r.items() if k != "traj"} for r in runs]
    (RESULTS / "learning.json").write_text(json.dumps({"meta": meta, "runs": raw}, indent=1) + "\n")
    summary = summarize(runs, task_names, list(ALGORITHMS))
    table = markdown(summary, args.seeds)
    (RESULTS / "learning_summary.json").write_text(
        json.dumps({"meta": meta, "summary": summary}, indent=1, default=lambda x: None) + "\n"
    )
    (RESULTS / "learning_summary.md").write_text(table)
    print()
    print(table)
    print("median final error per via-point (rad):")
    for row in summary:
        pp = ", ".join(f"{e:.2e}" for e in row["final_via_point_error_per_point_median"])
        print(f"  {row['task']:20s} {row['algorithm']:12s} {pp}   all finite: {row['all_finite']}")

    if not args.no_plots:
        import matplotlib

        matplotlib.use("Agg")
        IMG.mkdir(parents=True, exist_ok=True)
        for task in task_names:
            for name, fn in ((f"learning_{task}.png", plot_learning), (f"trajectories_{task}.png", plot_trajectories)):
                fn(runs, task, IMG / name)
                print(f"wrote docs/img/{name} ({(IMG / name).stat().st_size / 1024:.0f} KB)")
    print(f"total wall time {total:.0f} s with {args.workers} workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
