"""`skillbus learn --from-execution REC`: one ILC step, offline, from a recorded execution.

    skillbus export runs/paper_5_1_ilc --format ur-rtde --out skill.py
    python3 skill.py --robot-ip 192.168.1.10 --record exec1.csv     # on the robot PC
    skillbus learn --from-execution exec1.csv --out runs/paper_5_1_ilc_exec1
    skillbus export runs/paper_5_1_ilc_exec1 --format ur-rtde --out skill.py   # and again

The recording (skillbus.runs.execution) names the run whose final policy was executed.
The step is the one the live learner makes after a roll-out: the run's ILC learner is
rebuilt (the ProMP of the run's demos.npz, the task's parameters) and restored from its
checkpoint (a run learned in the simulator then goes on on a new plant, ILC.new_plant: its
gain anew, its passage speed kept, as `skillbus learn --robot --init RUN` starts), its
``ask()`` is checked to be the exported policy, and it is told the
executed motion's per-step costs and via-point errors, computed from actual_q and
actual_qd on the task's control grid exactly as a simulated roll-out's are
(skillbus.task.costs.via_point_cost, the accelerations by np.gradient as the simulator's).

The result is a new run folder, never a change to the executed run: that run stays the
record of what was learned and exported (its result.npz, curve and digests are what
`skillbus export` and `--resume` read), and each execution step is a folder of its own
(``parent`` and ``from_execution`` in its run.json, the recording copied in as
``execution.csv``), a chain that can be exported, executed and stepped again. Its curve
is the parent's rows and one row for the new policy, its ``final`` numbers the
simulator's evaluation of the new policy on the run's profile (as every run's are: the
export's protective-stop check reads them), and ``from_execution`` says what the arm did.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import platform
import shutil
import sys
from pathlib import Path

import numpy as np

from skillbus.errors import UsageError
from skillbus.learn.ilc import ILC
from skillbus.learn.loop import InProcessEvaluator, LearnResult, imitate
from skillbus.runs.execution import ExecutionError, executed_rollout, execution_problems, read_execution, run_name
from skillbus.runs.folder import RunFolder, RunFolderError
from skillbus.task.costs import PART_NAMES
from skillbus.task.spec import load_task

__all__ = ["check_args", "find_run", "step_from_execution"]

#: The recording's name in the new run folder.
EXECUTION_FILE = "execution.csv"


def check_args(args) -> None:
    """--from-execution takes no TASK, --resume, --distributed or --algorithm (it is an ilc step)."""
    given = [flag for flag, value in (("TASK", args.task), ("--resume", args.resume),
                                      ("--distributed", args.distributed)) if value]
    if given:
        raise UsageError(f"--from-execution makes one offline step from a recording; {', '.join(given)} "
                         "cannot be given with it")


def find_run(header: dict, run: Path | None) -> Path:
    """The run folder a recording names: ``run`` if given, else its run_path, else runs/<run>."""
    if run is not None:
        return Path(run)
    for candidate in (Path(header["run_path"]), Path("runs") / header["run"]):
        if (candidate / "run.json").is_file():
            return candidate
    raise UsageError(f"the recording names run {header['run']!r} ({header['run_path']}), which is not here; "
                     "pass the run folder with --run RUN")


def step_from_execution(recording: str | Path, out: str | Path | None = None, run: str | Path | None = None) -> Path:
    """One ILC step from ``recording``; the new run folder (default: <run>_exec<update + 1>)."""
    rec = read_execution(recording)
    parent = RunFolder(find_run(rec.header, None if run is None else Path(run)))
    try:
        meta = parent.read_meta(finished=True)
        arrays = parent.read_result()
    except RunFolderError as exc:
        raise ExecutionError(f"{recording}: {exc}") from None
    if meta.get("algorithm") != "ilc":
        raise ExecutionError(f"{parent.path} was learned with {meta.get('algorithm')!r}; --from-execution makes an "
                             "ILC step, from a run learned with --algorithm ilc (or made by --from-execution)")
    task = load_task(parent.task_path, profile=meta.get("profile_override"))
    if task.digest() != meta.get("task_digest"):
        raise ExecutionError(f"{parent.path}/task.toml does not match the run's task digest: it was edited after the run")
    update = int(meta["updates"])
    problems = execution_problems(rec, task.digest(), run_name(parent.path),
                                  task.skill.duration, task.sim.control_rate, update)
    if problems:
        raise ExecutionError("refused: " + "; ".join(problems))

    # 1. The run's learner, where it stopped: its policy is the one that was executed.
    checkpoint = parent.read_checkpoint()
    from skillbus.demos.formats import Demonstration

    demos = [Demonstration(t=t, q=q, source="run folder") for t, q in parent.read_demos()]
    promp = imitate(task, demos)
    learner = ILC(promp, task.via_points, task.time_grid(), task.learner, np.random.default_rng(int(meta["seed"])))
    learner.restore(checkpoint["learner"])
    if "from_execution" not in meta and "robot" not in meta:
        # Learned in the simulator: the arm is a new plant (ILC.new_plant), as for
        # `skillbus learn --robot --init RUN`, whose first step this is, bit for bit.
        learner.new_plant()
    weights = learner.ask()[0]
    if not np.array_equal(weights, arrays["weights"]):
        raise ExecutionError(f"{parent.path}: the checkpoint's policy is not the run's final weights; "
                             "the folder is inconsistent")
    # 2. What the arm did, on the control grid, costed as a roll-out; the recording's start
    #    lined up with the controller's target for this command (a stale first timestamp).
    executed, offset = executed_rollout(task, weights, rec)
    cost = executed.cost
    # 3. The ILC update (Learner.tell), as the live loop makes it.
    new_weights = learner.tell(cost.per_step[None, :], cost.via_point_error[None],
                               worst_errors=np.array([cost.max_via_point_error]))
    # 4. The new policy's simulated evaluation, and the new run folder.
    final = InProcessEvaluator().evaluate(task, new_weights[None, :], keep_execution=True)[0]
    header = {**rec.header, "start_offset": offset}
    return _write_run(parent, meta, arrays, checkpoint, task, demos, promp, Path(recording), header, cost,
                      learner, final, out)


def _write_run(parent, meta, arrays, checkpoint, task, demos, promp, recording, header, cost, learner, final,
               out) -> Path:
    from .run import _final_arrays, _versions

    update = int(meta["updates"]) + 1
    out = Path(out) if out is not None else parent.path.with_name(f"{parent.path.name}_exec{update}")
    folder = RunFolder(out)
    keys = ("task", "task_file", "task_digest", "task_input_digest", "cartesian", "profile", "profile_override",
            "algorithm", "seed", "demos", "ensemble")
    digest = hashlib.sha256(recording.read_bytes()).hexdigest()
    folder.start(task.source, {
        **{k: meta[k] for k in keys if k in meta},
        "max_updates": max(int(meta.get("max_updates", update)), update),
        "started": _dt.datetime.now(_dt.UTC).isoformat(),
        "host": platform.node(),
        "versions": _versions(),
        "parent": str(parent.path.resolve()),
        "from_execution": {
            "recording": str(recording.resolve()),
            "recording_sha256": digest,
            "kept_as": EXECUTION_FILE,
            "run": header["run"],
            "update": int(header["update"]),
            "export_rate": float(header["export_rate"]),
            "lookahead": float(header["lookahead"]),
            "gain": float(header["gain"]),
            "skill_start": float(header["skill_start"]),
            # s added to skill_start to line the recorded target up with the command's (a stale first stamp)
            "start_offset": float(header["start_offset"]),
            "cost": cost.total,
            "parts": cost.parts,
            "via_point_error": cost.max_via_point_error,
            "via_point_error_per_joint": np.abs(cost.via_point_error).tolist(),
        },
    })
    try:
        shutil.copyfile(recording, out / EXECUTION_FILE)
        folder.write_demos(demos)
        curve = [dict(row) for row in checkpoint["curve"]]
        for row in curve:
            folder.add_update(row)
        row = {"update": update, "rollouts": int(checkpoint["rollouts"]) + 1, "sigma": 0.0, "cost": final.cost.total,
               "via_point_error": final.cost.max_via_point_error, "tracking_error": final.tracking_error,
               "wall_time": float(curve[-1]["wall_time"]) if curve else 0.0,
               **{name: final.cost.parts[name] for name in PART_NAMES},
               "stop": "" if final.stop is None else final.stop.reason, "batch_stops": 0}
        folder.add_update(row)
        curve.append(row)
        state = learner.state()
        folder.checkpoint({"learner": state, "curve": curve, "rollouts": row["rollouts"],
                           "best_weights": state["weights"]})
        weights = np.array(state["weights"])
        result = LearnResult(curve=curve, promp=promp, initial_weights=np.array(arrays["initial_weights"]),
                             weights=weights, final=final, stop_reason="from_execution", demos=demos,
                             best_weights=weights, best_update=update)
        folder.finish(_final_arrays(task, result), {
            "finished": _dt.datetime.now(_dt.UTC).isoformat(),
            "stop_reason": "from_execution",
            "updates": update,
            "rollouts": row["rollouts"],
            "final": {
                "evaluated_on": f"the simulator, profile {task.sim.profile}",
                "cost": final.cost.total,
                "parts": final.cost.parts,
                "via_point_error": final.cost.max_via_point_error,
                "via_point_error_per_joint": np.abs(final.cost.via_point_error).tolist(),
                "tracking_error": final.tracking_error,
                "protective_stop": None if final.stop is None else final.stop.to_dict(),
            },
            "best": {"update": update, "rollouts": row["rollouts"], "cost": final.cost.total,
                     "via_point_error": final.cost.max_via_point_error,
                     "protective_stop": None if final.stop is None else final.stop.reason},
            "protective_stops": int(meta.get("protective_stops", 0)),
            "tolerance": task.learner.tolerance,
            "initial": meta.get("initial"),
            "wall_time_s": row["wall_time"],
            "bus": None,
            "quarantined": [],
        })
    except BaseException as exc:
        folder.fail(f"{type(exc).__name__}: {exc}")
        raise
    print(f"executed update {update - 1} of {parent.path.name}: via-point error {cost.max_via_point_error:.3g} rad "
          f"on the arm; ILC update {update} (simulated via-point error {final.cost.max_via_point_error:.3g} rad)",
          file=sys.stderr)
    return out
