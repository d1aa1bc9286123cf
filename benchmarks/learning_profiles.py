""".venv/bin/python benchmarks/learning_profiles.py

Learning on the execution profiles: every learner on the ideal UR5, the UR5 CB3 and the
UR5e, over seeds, and the roll-out time of each profile.

For each task (default tasks/paper_5_1.toml and tasks/paper_5_2_corrected.toml), each
profile (ideal, ur5-cb3, ur5e: ``load_task(path, profile=...)``), each algorithm
(conditioning, pi2, bayes-pi2, bayes-pi2+promp, ilc, cma-es, pibb) and each seed
0..N-1, runs ``skillbus.learn.loop.learn(task, algorithm, seed, max_updates=...)``
in-process, in a ``multiprocessing`` Pool with the 'spawn' start method (PyBullet's
DIRECT client does not survive fork), one run per pool task.

``bayes-pi2+promp`` is bayes-pi2 on the task with ``learner.exploration = "promp"``
(built with ``dataclasses.replace``: a new Task object, so its cached digest is computed
afresh; checked at start-up). The deterministic algorithms (conditioning and ilc: their
learners never read the Generator) are run with seed 0 only.

--max-updates defaults to 30, not the task files' 100: the targets concern <= 20
roll-outs, and v0.1's 100-update table of the ideal profile stays in docs/benchmarks.md
(benchmarks/learning.py). A run also ends earlier on the task's tolerance stop (the
noise-free policy within learner.tolerance = 1e-3 rad for stop_window updates in a row,
without a protective stop) or when the cost stops changing.

Per run it records:
  rollouts_to_1e-2, rollouts_to_1e-3
      exploration roll-outs (the curve's 'rollouts' column) done when the noise-free
      policy's via-point error (max over via-points and joints, rad) first is <= 0.01
      and <= 0.001 rad in a curve row whose policy did not protective-stop; None if
      never. The noise-free evaluation after each update is not counted (as in
      benchmarks/learning.py); 0 means the imitation already met it, and for
      conditioning a hit is at 0 roll-outs too (it needs none).
  final and best via-point error (best: the minimum over the curve's rows), smoothness
  of the final policy relative to the imitation (curve[-1]['smoothness'] /
  curve[0]['smoothness']), max |executed qd| / max_joint_speed and max |executed qdd| /
  max_joint_acceleration of the final execution (the ideal profile has no limits: there
  the UR's pi rad/s and 40 rad/s^2 are the reference), protective stops (the number
  among the batch roll-outs, the sum of the curve's 'batch_stops', and whether the final
  policy stops), updates, stop reason, wall time of the run, and the curve
  (via_point_error and rollouts per row).

Roll-out timing (one process, before the pool starts, so the pool's load does not
distort it): for each task, N repetitions (default 30), each rolling out the imitation
mean and one perturbed weight vector (mean + 0.05 rad N(0, I), the same for every
profile) on ideal, ur5-cb3, ur5e and "ideal@500Hz" (the ideal task's SimConfig with
control_rate 500, physics_substeps 1: the same 500 Hz physics rate as ideal, four times
the control steps), interleaved within each repetition so that a change of load hits
all of them alike. Reports the median ms and the ratio to ideal, and for ur5e the ratio
to ideal@500Hz: ur5e / ideal@500Hz is the cost of the extra modelling and checks,
ideal@500Hz / ideal that of more control steps.

Writes benchmarks/results/learning_profiles.json (meta with machine info and load
averages at start and end, timing, every run with its curve) and
benchmarks/results/learning_profiles.md (per task x profile one table, a row per
algorithm: median [25 %, 75 %] over seeds, seeds that reached each tolerance), and the
plots docs/img/profiles_<task>_<profile>.png (via-point error of the noise-free policy
against exploration roll-outs, median and 25-75 % band, log y, like the paper's
Figs. 3 and 7) and docs/img/profiles_trajectories_<task>.png (seed 0 on ur5-cb3:
commanded and executed positions of two joints for conditioning, ilc and bayes-pi2,
and the via-points, like Fig. 4).

Every finished run is also appended to benchmarks/results/learning_profiles.partial.jsonl;
--resume takes the runs found there (same task file, profile, algorithm, seed and
max-updates) instead of running them again, so a killed benchmark continues where it
stopped (the roll-out timing is measured again; meta lists the start of every segment).

Options: --seeds N (default 10), --tasks PATH [PATH ...], --profiles P [P ...],
--algorithms A [A ...], --workers N (default 2), --max-updates N (default 30),
--timing-reps N (default 30), --no-plots, --resume, --quick (smoke test: 1 seed,
3 updates, 3 timing repetitions).
"""

from __future__ import annotations

import skillbus  # noqa: F401  first: pins the floating point before numpy loads (skillbus.fpenv)

# isort: split

import os

# One BLAS thread per worker process (inherited by the spawned workers).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import dataclasses
import datetime as _dt
import json
import multiprocessing as mp
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import fmt, machine_info, padded, quartiles, save_png, tol_key  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PARTIAL = RESULTS / "learning_profiles.partial.jsonl"
IMG = ROOT / "docs" / "img"
DEFAULT_TASKS = ("tasks/paper_5_1.toml", "tasks/paper_5_2_corrected.toml")
PROFILE_NAMES = ("ideal", "ur5-cb3", "ur5e")
ALGORITHMS = ("conditioning", "pi2", "bayes-pi2", "bayes-pi2+promp", "ilc", "cma-es", "pibb")
#: Learners that never read their Generator: one seed is all of them.
DETERMINISTIC = ("conditioning", "ilc")
TOLERANCES = (1e-2, 1e-3)
COLORS = {
    "conditioning": "tab:green",
    "pi2": "tab:blue",
    "bayes-pi2": "tab:red",
    "bayes-pi2+promp": "tab:purple",
    "ilc": "tab:orange",
    "cma-es": "tab:brown",
    "pibb": "tab:cyan",
}
LABELS = {
    "conditioning": "conditioning (Eq. 15)",
    "pi2": "PI2",
    "bayes-pi2": "Bayesian-PI2",
    "bayes-pi2+promp": "Bayesian-PI2, ProMP noise",
    "ilc": "ILC",
    "cma-es": "CMA-ES",
    "pibb": "PI^BB",
}
PROMP_SUFFIX = "+promp"

METRICS = (
    # key, header, format
    ("rollouts_to_1e-2", "roll-outs to 1e-2", "{:.0f}"),
    ("rollouts_to_1e-3", "roll-outs to 1e-3", "{:.0f}"),
    ("final_via_point_error", "final via-pt err (rad)", "{:.1e}"),
    ("best_via_point_error", "best via-pt err (rad)", "{:.1e}"),
    ("smoothness_ratio", "smoothness / imitation", "{:.3g}"),
    ("qd_ratio", "max qd / limit", "{:.2f}"),
    ("qdd_ratio", "max qdd / limit", "{:.2f}"),
    ("batch_stops", "batch stops", "{:.0f}"),
    ("n_updates", "updates", "{:.0f}"),
    ("wall_time", "wall (s)", "{:.1f}"),
)


# ------------------------------------------------------------------ tasks
def build_task(task_path: str, profile: str, algorithm: str):
    """The task on ``profile``, and the learner's name: "X+promp" is X with ProMP-shaped noise."""
    from skillbus.task.spec import load_task

    task = load_task(ROOT / task_path, profile=profile)
    if algorithm.endswith(PROMP_SUFFIX):
        # A new Task object: its cached digest is computed from the new learner params.
        # (task.source still holds the file's text, which only a rebuild from source reads.)
        task = dataclasses.replace(task, learner=dataclasses.replace(task.learner, exploration="promp"))
        algorithm = algorithm[: -len(PROMP_SUFFIX)]
    return task, algorithm


def check_promp_task(task_path: str) -> dict:
    """The '+promp' task's digest is its own (not the cached digest of the original)."""
    import hashlib

    base, _ = build_task(task_path, "ideal", "bayes-pi2")
    base_digest = base.digest()  # fill the original's cache first
    promp, _ = build_task(task_path, "ideal", "bayes-pi2" + PROMP_SUFFIX)
    fresh = hashlib.sha256(json.dumps(promp.to_dict(), sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    if promp.digest() != fresh or promp.digest() == base_digest or promp.learner.exploration != "promp":
        raise RuntimeError(f"{task_path}: the +promp task's digest is stale ({promp.digest()[:12]}, "
                           f"expected {fresh[:12]}, original {base_digest[:12]})")
    return {"task_file": task_path, "digest": base_digest, "promp_digest": promp.digest()}


def reference_limits(sim) -> tuple[float, float]:
    """(speed rad/s, acceleration rad/s^2) limits of ``sim``; the UR's for the ideal profile."""
    from skillbus.robot.profiles import profile_defaults

    ur = profile_defaults("ur5-cb3")
    speed = sim.max_joint_speed if np.isfinite(sim.max_joint_speed) else ur["max_joint_speed"]
    accel = sim.max_joint_acceleration if np.isfinite(sim.max_joint_acceleration) else ur["max_joint_acceleration"]
    return float(speed), float(accel)


# ------------------------------------------------------------------ worker side
def run_one(job: tuple[str, str, str, int, int, bool]) -> dict:
    """One learning run; the trajectories only when ``keep``."""
    task_path, profile, algorithm, seed, max_updates, keep = job
    from skillbus.learn.loop import learn

    task, learner_name = build_task(task_path, profile, algorithm)
    t0 = time.perf_counter()
    res = learn(task, learner_name, seed, max_updates=max_updates)
    wall = time.perf_counter() - t0
    curve = res.curve
    out: dict = {
        "task": task.name,
        "task_file": task_path,
        "profile": profile,
        "algorithm": algorithm,
        "seed": seed,
        "max_updates": max_updates,
        "digest": task.digest(),
        "pid": os.getpid(),
    }
    for tol in TOLERANCES:
        hit = next((row["rollouts"] for row in curve if row["via_point_error"] <= tol and not row["stop"]), None)
        out[tol_key(tol)] = None if hit is None else int(hit)
    ex = res.final.execution
    speed_limit, accel_limit = reference_limits(task.sim)
    errors = [row["via_point_error"] for row in curve]
    clean = [row["via_point_error"] for row in curve if not row["stop"]]
    stops: dict[str, int] = {}
    for row in curve:
        if row["stop"]:
            stops[row["stop"]] = stops.get(row["stop"], 0) + 1
    out.update(
        {
            "final_via_point_error": res.final.cost.max_via_point_error,
            "best_via_point_error": float(np.min(errors)),
            "best_via_point_error_without_stop": float(np.min(clean)) if clean else None,
            "best_update": res.best_update,
            "smoothness_ratio": curve[-1]["smoothness"] / curve[0]["smoothness"],
            "max_abs_qd": float(np.abs(ex.qd).max()),
            "max_abs_qdd": float(np.abs(ex.qdd).max()),
            "qd_ratio": float(np.abs(ex.qd).max()) / speed_limit,
            "qdd_ratio": float(np.abs(ex.qdd).max()) / accel_limit,
            "reference_limits": [speed_limit, accel_limit],
            "batch_stops": int(sum(row["batch_stops"] for row in curve)),
            "noise_free_stops": stops,
            "final_stop": None if res.final.stop is None else res.final.stop.describe(),
            "final_tracking_error": res.final.tracking_error,
            "n_updates": int(curve[-1]["update"]),
            "n_rollouts": int(curve[-1]["rollouts"]),
            "stop_reason": res.stop_reason,
            "wall_time": wall,
            "curve": [{"update": int(row["update"]), "rollouts": int(row["rollouts"]),
                       "via_point_error": float(row["via_point_error"]), "cost": float(row["cost"]),
                       "stop": row["stop"], "batch_stops": int(row["batch_stops"])} for row in curve],
        }
    )
    if keep:
        out["traj"] = {
            "t": ex.t,
            "q": ex.q,
            "q_commanded": res.final.q_commanded,
            "via_points": [(v.time, np.asarray(v.q)) for v in task.via_points],
        }
    return out


def job_key(r: dict) -> tuple:
    return (r["task_file"], r["profile"], r["algorithm"], int(r["seed"]), int(r["max_updates"]))


def to_json(r: dict) -> dict:
    """A run as plain data (the trajectories' arrays as lists)."""
    out = dict(r)
    if "traj" in out:
        tr = out["traj"]
        out["traj"] = {"t": tr["t"].tolist(), "q": tr["q"].tolist(), "q_commanded": tr["q_commanded"].tolist(),
                       "via_points": [(tv, np.asarray(qv).tolist()) for tv, qv in tr["via_points"]]}
    return out


def from_json(r: dict) -> dict:
    if "traj" in r:
        tr = r["traj"]
        r["traj"] = {"t": np.array(tr["t"]), "q": np.array(tr["q"]), "q_commanded": np.array(tr["q_commanded"]),
                     "via_points": [(tv, np.array(qv)) for tv, qv in tr["via_points"]]}
    return r


# ------------------------------------------------------------------ roll-out timing
def time_rollouts(task_paths: list[str], profiles: list[str], reps: int) -> list[dict]:
    """Median roll-out time per profile, interleaved per repetition (see the docstring)."""
    from skillbus.learn.loop import imitate, task_demos
    from skillbus.learn.rollout import rollout
    from skillbus.task.spec import load_task

    out = []
    for path in task_paths:
        # ideal always: the reference of every ratio.
        tasks = {p: load_task(ROOT / path, profile=p) for p in PROFILE_NAMES if p == "ideal" or p in profiles}
        ideal = tasks["ideal"]
        fast = dataclasses.replace(ideal.sim, control_rate=500.0, physics_substeps=1)
        tasks["ideal@500Hz"] = dataclasses.replace(ideal, sim=fast)
        mean = imitate(ideal, task_demos(ideal)).mean
        rng = np.random.default_rng(12345)
        perturbed = mean[None, :] + 0.05 * rng.standard_normal((reps, mean.shape[0]))
        for task in tasks.values():  # warm-up: load the URDF, fill the caches
            rollout(task, mean)
        times: dict[str, dict[str, list[float]]] = {k: {"mean": [], "perturbed": []} for k in tasks}
        stops: dict[str, int] = dict.fromkeys(tasks, 0)
        load_before = list(os.getloadavg())
        for i in range(reps):
            for name, task in tasks.items():
                for kind, w in (("mean", mean), ("perturbed", perturbed[i])):
                    t0 = time.perf_counter()
                    r = rollout(task, w)
                    times[name][kind].append(time.perf_counter() - t0)
                    stops[name] += kind == "perturbed" and r.stop is not None
        load_after = list(os.getloadavg())
        med = {k: {kind: 1e3 * float(np.median(v)) for kind, v in d.items()} for k, d in times.items()}
        for k, d in times.items():
            med[k]["all"] = 1e3 * float(np.median(d["mean"] + d["perturbed"]))
        row = {
            "task_file": path,
            "task": ideal.name,
            "reps": reps,
            "n_steps": {k: t.n_steps for k, t in tasks.items()},
            "median_ms": med,
            "ratio_to_ideal": {k: {kind: med[k][kind] / med["ideal"][kind] for kind in med[k]} for k in med},
            "perturbed_stops": stops,
            "load_before": load_before,
            "load_after": load_after,
        }
        if "ur5e" in med:
            row["ur5e_to_ideal_500Hz"] = {kind: med["ur5e"][kind] / med["ideal@500Hz"][kind] for kind in med["ur5e"]}
        out.append(row)
    return out


# ------------------------------------------------------------------ summaries
def summarize(runs: list[dict], tasks: list[str], profiles: list[str], algorithms: list[str]) -> list[dict]:
    rows = []
    for task in tasks:
        for profile in profiles:
            for alg in algorithms:
                sel = [r for r in runs if r["task"] == task and r["profile"] == profile and r["algorithm"] == alg]
                if not sel:
                    continue
                row: dict = {"task": task, "profile": profile, "algorithm": alg, "n_seeds": len(sel)}
                for key, _, _ in METRICS:
                    q25, q50, q75 = quartiles([r[key] for r in sel])
                    row[key] = {"median": q50, "q25": q25, "q75": q75}
                for tol in TOLERANCES:
                    row[f"reached_{tol:.0e}"] = sum(r[tol_key(tol)] is not None for r in sel)
                row["final_stops"] = sum(r["final_stop"] is not None for r in sel)
                row["batch_stops_total"] = sum(r["batch_stops"] for r in sel)
                row["batch_rollouts_total"] = sum(r["n_rollouts"] for r in sel)
                reasons: dict[str, int] = {}
                for r in sel:
                    reasons[r["stop_reason"]] = reasons.get(r["stop_reason"], 0) + 1
                row["stop_reasons"] = reasons
                rows.append(row)
    return rows


def cell(m: dict, spec: str) -> str:
    if m["q25"] == m["q75"] == m["median"]:
        return fmt(m["median"], spec)
    return f"{fmt(m['median'], spec)} [{fmt(m['q25'], spec)}, {fmt(m['q75'], spec)}]"


def markdown(summary: list[dict], timing: list[dict], meta: dict) -> str:
    lines = [
        "# Learning on the execution profiles",
        "",
        f"`{meta['command']}`, {meta['date_utc']}, commit {meta['machine']['commit']}"
        f"{' (dirty)' if meta['machine']['dirty'] else ''}, {meta['machine']['cpu']} x{meta['machine']['nproc']}, "
        f"{meta['workers']} workers; max {meta['max_updates']} updates; load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in meta['load_average_at_start'])} at start, "
        f"{', '.join(f'{x:.2f}' for x in meta['load_average_at_end'])} at end; "
        f"total {meta['total_wall_time_s'] / 60:.1f} min"
        + (f" in the last of {len(meta['segments'])} segments (resumed; loads at their starts: "
           + "; ".join(", ".join(f"{x:.2f}" for x in seg["load_average_at_start"]) for seg in meta["segments"])
           + ")" if len(meta["segments"]) > 1 else "") + ".",
        "",
        "Median [25 %, 75 %] over seeds (conditioning and ilc are deterministic: seed 0 only). "
        "Roll-outs are exploration roll-outs when the noise-free policy first is within the tolerance "
        "without a protective stop (the one noise-free evaluation per update is not counted); a seed that "
        "never reached it counts as +inf, so the median is 'not reached' when fewer than half did. "
        "max qd / qdd are of the final execution, over the profile's limits (ideal: the UR's pi rad/s and "
        "40 rad/s^2). 'batch stops': protective stops among a run's exploration roll-outs; 'final stops': "
        "seeds whose final policy protective-stops.",
    ]
    head = ["algorithm", "seeds"] + [h for _, h, _ in METRICS[:2]] + ["reached 1e-2", "reached 1e-3"] + \
        [h for _, h, _ in METRICS[2:]] + ["final stops", "stop reason"]
    key = None
    for row in summary:
        if (row["task"], row["profile"]) != key:
            key = (row["task"], row["profile"])
            lines += ["", f"## {row['task']}, {row['profile']}", ""]
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
        cells = [row["algorithm"], str(row["n_seeds"])]
        cells += [cell(row[k], s) for k, _, s in METRICS[:2]]
        cells += [f"{row['reached_1e-02']}/{row['n_seeds']}", f"{row['reached_1e-03']}/{row['n_seeds']}"]
        cells += [cell(row[k], s) for k, _, s in METRICS[2:]]
        cells.append(f"{row['final_stops']}/{row['n_seeds']}")
        cells.append(", ".join(f"{k} {v}" for k, v in sorted(row["stop_reasons"].items())))
        lines.append("| " + " | ".join(cells) + " |")
    if timing:
        lines += ["", "## Roll-out time", "",
                  "One process, before the learning runs; each repetition rolls out the imitation mean and "
                  "one perturbed weight vector on every configuration in turn. Median ms (ratio to ideal).",
                  ""]
        names = list(timing[0]["median_ms"])
        lines.append("| task | kind | " + " | ".join(names) + " | ur5e / ideal@500Hz |")
        lines.append("|" + "---|" * (len(names) + 3))
        for t in timing:
            for kind in ("mean", "perturbed", "all"):
                cells = [t["task"], f"{kind} (n={t['reps'] * (2 if kind == 'all' else 1)})"]
                cells += [f"{t['median_ms'][n][kind]:.1f} ({t['ratio_to_ideal'][n][kind]:.2f})" for n in names]
                cells.append(f"{t['ur5e_to_ideal_500Hz'][kind]:.2f}" if "ur5e_to_ideal_500Hz" in t else "n/a")
                lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        lines.append("Control steps per roll-out: " + "; ".join(
            f"{t['task']}: " + ", ".join(f"{k} {v}" for k, v in t["n_steps"].items()) for t in timing[:1]) +
            ". Perturbed roll-outs that protective-stopped (they end early): " + "; ".join(
            f"{t['task']}: " + ", ".join(f"{k} {v}" for k, v in t["perturbed_stops"].items()) for t in timing) + ".")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ plots
def plot_profile(runs: list[dict], task: str, profile: str, algorithms: list[str], path: Path) -> None:
    """Via-point error of the noise-free policy against exploration roll-outs (Figs. 3 and 7)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    xmax = 1
    for alg in algorithms:
        sel = [r for r in runs if r["task"] == task and r["profile"] == profile and r["algorithm"] == alg]
        if not sel:
            continue
        if alg == "conditioning":
            value = float(np.median([r["curve"][-1]["via_point_error"] for r in sel]))
            ax.axhline(value, color=COLORS[alg], linestyle="--", label=f"{LABELS[alg]} (0 roll-outs)")
            continue
        M = padded([np.array([row["via_point_error"] for row in r["curve"]]) for r in sel])
        longest = max(sel, key=lambda r: len(r["curve"]))
        x = np.array([row["rollouts"] for row in longest["curve"]])
        xmax = max(xmax, int(x[-1]))
        q25, q50, q75 = np.percentile(M, [25, 50, 75], axis=0)
        ax.plot(x, q50, color=COLORS[alg], label=f"{LABELS[alg]} (n={len(sel)})",
                marker="." if len(x) < 40 and alg == "ilc" else None, markersize=3)
        if len(sel) > 1:
            ax.fill_between(x, q25, q75, color=COLORS[alg], alpha=0.2, linewidth=0)
    for tol in TOLERANCES:
        ax.axhline(tol, color="0.5", linewidth=0.7, linestyle=":")
    ax.axvline(20, color="0.5", linewidth=0.7, linestyle="-.")  # the targets concern <= 20 roll-outs
    ax.set_yscale("log")
    ax.set_xscale("symlog", linthresh=10)
    ax.set_xlim(0, xmax)
    ax.set_xlabel("exploration roll-outs (symlog; the noise-free evaluation per update not counted)")
    ax.set_ylabel("via-point error of the mean (rad)")
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{task} on {profile}: median and 25-75 % over seeds", fontsize=10)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def plot_trajectories(runs: list[dict], task: str, path: Path, profile: str = "ur5-cb3") -> bool:
    """Seed 0 on ``profile``: commanded vs executed of two joints, whole motion and near each via-point."""
    import matplotlib.pyplot as plt

    from skillbus.robot.sim import JOINT_NAMES

    algs = ("conditioning", "ilc", "bayes-pi2")
    seed0 = {r["algorithm"]: r for r in runs
             if r["task"] == task and r["profile"] == profile and r["algorithm"] in algs and "traj" in r}
    if not seed0:
        return False
    ref = next(iter(seed0.values()))["traj"]
    vias = ref["via_points"]
    # The two joints the conditioning misses most at the via-points (they show the servo lag).
    base = seed0.get("conditioning", next(iter(seed0.values())))["traj"]
    miss = np.zeros(6)
    for tv, qv in vias:
        k = int(np.argmin(np.abs(base["t"] - tv)))
        miss = np.maximum(miss, np.abs(base["q"][k] - qv))
    joints = sorted(np.argsort(miss)[-2:].tolist())
    fig, axes = plt.subplots(len(joints), 1 + len(vias), figsize=(4 + 3.2 * len(vias), 3.2 * len(joints)),
                             dpi=110, squeeze=False, gridspec_kw={"width_ratios": [2] + [1] * len(vias)})
    for row, j in enumerate(joints):
        for col, ax in enumerate(axes[row]):
            for alg in algs:
                if alg not in seed0:
                    continue
                tr = seed0[alg]["traj"]
                ax.plot(tr["t"], tr["q_commanded"][:, j], color=COLORS[alg], linewidth=0.9, linestyle="--",
                        label=f"{LABELS[alg]}, commanded")
                ax.plot(tr["t"], tr["q"][:, j], color=COLORS[alg], linewidth=1.3,
                        label=f"{LABELS[alg]}, executed")
            for i, (tv, qv) in enumerate(vias):
                ax.plot([tv], [qv[j]], marker="o", markersize=7, markerfacecolor="none", markeredgecolor="m",
                        markeredgewidth=1.5, linestyle="none", label="via-point" if i == 0 else None)
            if col > 0:  # zoom: +-0.15 s around the via-point, +-0.03 rad
                tv, qv = vias[col - 1]
                ax.set_xlim(tv - 0.15, tv + 0.15)
                ax.set_ylim(qv[j] - 0.03, qv[j] + 0.03)
                ax.set_title(f"{JOINT_NAMES[j]} near t = {tv:g} s", fontsize=9)
            else:
                ax.set_title(JOINT_NAMES[j], fontsize=9)
            ax.set_ylabel("rad", fontsize=8)
            ax.tick_params(labelsize=8)
            ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=8)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7)
    fig.suptitle(f"{task} on {profile}, seed 0: final policies, commanded (dashed) and executed", fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 0.96))
    save_png(fig, path)
    plt.close(fig)
    return True


# ------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="learning on the execution profiles, over seeds")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--profiles", nargs="+", default=list(PROFILE_NAMES), choices=PROFILE_NAMES)
    parser.add_argument("--algorithms", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-updates", type=int, default=30)
    parser.add_argument("--timing-reps", type=int, default=30)
    parser.add_argument("--no-plots", action="store_true")
    parser.add_argument("--resume", action="store_true", help=f"take the runs already in {PARTIAL.name}")
    parser.add_argument("--quick", action="store_true", help="smoke test: 1 seed, 3 updates, 3 timing repetitions")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.max_updates, args.timing_reps = 1, 3, 3

    from skillbus.learn.learner import ALGORITHMS as KNOWN
    from skillbus.task.spec import load_task

    missing = sorted({a.removesuffix(PROMP_SUFFIX) for a in args.algorithms} - set(KNOWN))
    if missing:
        parser.error(f"algorithm(s) {', '.join(missing)} not in skillbus.learn.learner.ALGORITHMS ({', '.join(KNOWN)})")

    started = time.perf_counter()
    date = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    load_start = list(os.getloadavg())
    machine = machine_info()  # at the start: the commit the workers import
    try:
        machine["packages"]["cma"] = version("cma")
    except PackageNotFoundError:
        machine["packages"]["cma"] = None
    digests = [check_promp_task(p) for p in args.tasks] if any(
        a.endswith(PROMP_SUFFIX) for a in args.algorithms) else []
    task_names = [load_task(ROOT / p).name for p in args.tasks]

    print(f"timing roll-outs ({args.timing_reps} repetitions per task)...", flush=True)
    timing = time_rollouts(args.tasks, args.profiles, args.timing_reps) if args.timing_reps > 0 else []
    for t in timing:
        print(f"  {t['task']}: " + ", ".join(
            f"{k} {v['all']:.1f} ms ({t['ratio_to_ideal'][k]['all']:.2f})" for k, v in t["median_ms"].items()),
            flush=True)

    # Long runs first (the population learners), the one-shot last, so the pool's tail is short.
    cheap = {"conditioning": 2, "ilc": 1}
    jobs = [
        (p, prof, alg, seed, args.max_updates, seed == 0 and prof == "ur5-cb3")
        for alg in sorted(args.algorithms, key=lambda a: cheap.get(a, 0))
        for seed in range(1 if alg in DETERMINISTIC else args.seeds)
        for prof in args.profiles
        for p in args.tasks
    ]
    RESULTS.mkdir(parents=True, exist_ok=True)
    wanted = {(p, prof, alg, seed, mu) for p, prof, alg, seed, mu, _ in jobs}
    runs: list[dict] = []
    segments: list[dict] = []
    if args.resume and PARTIAL.exists():
        lines = [json.loads(line) for line in PARTIAL.read_text().splitlines() if line.strip()]
        segments = [d["segment"] for d in lines if "segment" in d]
        done = {job_key(d): d for d in lines if "segment" not in d}
        runs = [from_json(d) for k, d in done.items() if k in wanted]
        print(f"resuming: {len(runs)} of {len(jobs)} runs from {PARTIAL.relative_to(ROOT)}", flush=True)
    elif PARTIAL.exists():
        PARTIAL.unlink()
    have = {job_key(r) for r in runs}
    jobs = [j for j in jobs if (j[0], j[1], j[2], j[3], j[4]) not in have]
    segment = {"date_utc": date, "load_average_at_start": load_start, "load_average_at_pool_start":
               list(os.getloadavg()), "commit": machine["commit"], "dirty": machine["dirty"],
               "n_runs": len(jobs), "timing": timing}
    segments.append(segment)
    with PARTIAL.open("a") as f:
        f.write(json.dumps({"segment": segment}) + "\n")
    ctx = mp.get_context("spawn")
    n_before = len(runs)
    with ctx.Pool(args.workers) as pool:
        for i, r in enumerate(pool.imap_unordered(run_one, jobs), n_before + 1):
            runs.append(r)
            with PARTIAL.open("a") as f:
                f.write(json.dumps(to_json(r), default=lambda x: None) + "\n")
            print(
                f"[{i:3d}/{n_before + len(jobs)}] {r['task']:20s} {r['profile']:8s} {r['algorithm']:16s} seed {r['seed']:2d}: "
                f"{r['n_updates']:3d} updates ({r['stop_reason']}), via-pt err {r['final_via_point_error']:.2e}, "
                f"to 1e-2 {r['rollouts_to_1e-2']}, to 1e-3 {r['rollouts_to_1e-3']}, batch stops "
                f"{r['batch_stops']}, final stop {r['final_stop'] or '-'}, {r['wall_time']:.1f} s",
                flush=True,
            )
    total = time.perf_counter() - started
    order = {k: i for i, k in enumerate((t, p, a) for t in task_names for p in args.profiles for a in ALGORITHMS)}
    runs.sort(key=lambda r: (order[(r["task"], r["profile"], r["algorithm"])], r["seed"]))

    meta = {
        "command": ".venv/bin/python benchmarks/learning_profiles.py " + " ".join(
            argv if argv is not None else sys.argv[1:]),
        "date_utc": date,
        "machine": machine,
        "workers": args.workers,
        "start_method": "spawn",
        "seeds": args.seeds,
        "deterministic_seed0_only": list(DETERMINISTIC),
        "tasks": args.tasks,
        "profiles": args.profiles,
        "algorithms": args.algorithms,
        "max_updates": args.max_updates,
        "tolerances": list(TOLERANCES),
        "promp_digests": digests,
        "total_wall_time_s": total,
        "total_wall_time_note": "of the last segment only" if len(segments) > 1 else "",
        "segments": [{k: v for k, v in seg.items() if k != "timing"} for seg in segments],
        "load_average_at_start": segments[0]["load_average_at_start"],
        "load_average_at_end": list(os.getloadavg()),
        "note": ("rollouts_to_* count exploration roll-outs at the first curve row within the tolerance and "
                 "without a protective stop; the noise-free evaluation per update is not counted. qd_ratio, "
                 "qdd_ratio: the final execution's max over the profile's limits (ideal: pi rad/s, 40 rad/s^2)."),
    }
    raw = [{k: v for k, v in r.items() if k != "traj"} for r in runs]
    summary = summarize(runs, task_names, args.profiles, list(ALGORITHMS))
    (RESULTS / "learning_profiles.json").write_text(
        json.dumps({"meta": meta, "timing": timing, "summary": summary, "runs": raw}, indent=1,
                   default=lambda x: None) + "\n")
    table = markdown(summary, timing, meta)
    (RESULTS / "learning_profiles.md").write_text(table)
    print()
    print(table)

    if not args.no_plots:
        import matplotlib

        matplotlib.use("Agg")
        IMG.mkdir(parents=True, exist_ok=True)
        for task in task_names:
            for profile in args.profiles:
                name = f"profiles_{task}_{profile}.png"
                plot_profile(runs, task, profile, list(ALGORITHMS), IMG / name)
                print(f"wrote docs/img/{name} ({(IMG / name).stat().st_size / 1024:.0f} KB)")
            name = f"profiles_trajectories_{task}.png"
            if plot_trajectories(runs, task, IMG / name):
                print(f"wrote docs/img/{name} ({(IMG / name).stat().st_size / 1024:.0f} KB)")
    print(f"total wall time {total:.0f} s with {args.workers} workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
