"""`skillbus learn`: learn a task and write a run folder.

    skillbus learn tasks/paper_5_1.toml --algorithm bayes-pi2 --seed 0
    skillbus learn tasks/paper_5_1.toml --distributed --connect tcp/127.0.0.1:7447

Without ``--distributed`` the roll-outs run in this process; with it they run on the
rollout workers of the bus (`skillbus worker`), with bit-identical results.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import hashlib
import logging
import platform
import sys
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import numpy as np

from skillbus.bus.rollout_messages import Status
from skillbus.bus.transport import TransportConfig, add_transport_args, open_session, transport_from_args
from skillbus.errors import UsageError
from skillbus.learn.learner import ALGORITHMS
from skillbus.learn.loop import InProcessEvaluator, LearnResult, learn
from skillbus.robot.profiles import PROFILES
from skillbus.runs.folder import RunFolder, default_run_dir
from skillbus.task.spec import Task, load_task

from .bus import BusConfig, BusEvaluator
from .robot import TRUST, RobotConfig, RobotEvaluator, exploring, init_policy, init_state

log = logging.getLogger("skillbus.learner")

__all__ = ["LearnConfig", "add_arguments", "config_from_args", "run"]


@dataclass(frozen=True)
class LearnConfig:
    """A validated `skillbus learn` invocation."""

    task_path: Path
    algorithm: str = "bayes-pi2"
    seed: int = 0
    updates: int | None = None
    out: Path | None = None
    runs_root: Path = Path("runs")
    progress: bool = True
    distributed: bool = False
    demos: str = "simulated"
    accept_demos: bool = False
    profile: str | None = None
    resume: Path | None = None
    rerun: bool = True
    rerun_connect: str | None = None
    rerun_spawn: bool = False
    rerun_serve: bool = False
    transport: TransportConfig = TransportConfig()
    bus: BusConfig = BusConfig()
    robot: RobotConfig | None = None
    init: Path | None = None

    def __post_init__(self) -> None:
        if self.robot is not None and self.distributed:
            raise UsageError("--robot executes every roll-out on one physical arm; --distributed (simulated workers) "
                             "cannot be given with it")
        if self.algorithm not in ALGORITHMS:
            raise UsageError(f"unknown algorithm '{self.algorithm}', expected one of {', '.join(ALGORITHMS)}")
        if self.updates is not None and self.updates < 1:
            raise UsageError(f"--updates is {self.updates}, expected at least 1")
        if self.seed < 0:
            raise UsageError(f"--seed is {self.seed}, expected a non-negative integer")
        if self.demos not in ("simulated", "recorder"):
            raise UsageError(f"--demos is {self.demos!r}, expected simulated or recorder")
        if self.profile is not None and self.profile not in PROFILES:
            raise UsageError(f"--profile is {self.profile!r}, expected one of {', '.join(PROFILES)}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", type=Path, nargs="?", default=None, help="task file (TOML), e.g. tasks/paper_5_1.toml")
    parser.add_argument("--resume", type=Path, default=None, metavar="RUN",
                        help="continue an interrupted run folder from its last checkpoint (no TASK)")
    parser.add_argument("--from-execution", type=Path, default=None, metavar="REC",
                        help="one ILC step, offline, from an execution recording of an exported ilc run "
                             "(the ur-rtde script's --record; docs/robot.md); --out is the new run folder")
    parser.add_argument("--run", type=Path, default=None, metavar="RUN",
                        help="--from-execution: the executed run's folder (default: the one the recording names)")
    parser.add_argument("--algorithm", choices=ALGORITHMS, default="bayes-pi2")
    parser.add_argument("--seed", type=int, default=0, help="seed of the exploration noise")
    parser.add_argument("--updates", type=int, default=None, help="maximum number of updates (overrides the task)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<task>_<algorithm>_s<seed>_<time>)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--demos", choices=("simulated", "recorder"), default="simulated",
                        help="imitate the skill's simulated demos, or the demos the recorder stores for skill.name")
    parser.add_argument("--accept-demos", action="store_true",
                        help="learn from recorded demos even when they do not fit the task (start, goal, duration)")
    parser.add_argument("--profile", choices=PROFILES, default=None,
                        help="execute on this profile of the simulated UR5 with its defaults, instead of the task's [sim]")
    v = parser.add_argument_group("Rerun (default: the recording is saved as <run>/recording.rrd)")
    v.add_argument("--rerun-connect", metavar="URL", default=None,
                   help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    v.add_argument("--rerun-spawn", action="store_true", help="start a native viewer and stream to it")
    v.add_argument("--rerun-serve", action="store_true", help="serve the web viewer")
    v.add_argument("--no-rerun", action="store_true", help="log nothing to Rerun (no recording.rrd)")
    g = parser.add_argument_group("distributed (roll-outs on `skillbus worker` processes over Zenoh)")
    g.add_argument("--distributed", action="store_true", help="run the roll-outs on the bus's workers")
    g.add_argument("--rollout-timeout", type=float, default=BusConfig.rollout_timeout,
                   help="seconds before a roll-out without a result is sent to another worker")
    g.add_argument("--no-worker-timeout", type=float, default=BusConfig.no_worker_timeout,
                   help="seconds to wait for a live worker before failing")
    g.add_argument("--verify-first", type=int, default=BusConfig.verify_first,
                   help="results of each worker checked in-process before any is used (0: trust all)")
    g.add_argument("--verify-rate", type=float, default=BusConfig.verify_rate,
                   help="share of a trusted worker's results checked afterwards")
    g.add_argument("--verify-arms", type=int, default=BusConfig.verify_arms,
                   help="arms of a job with arms that such a spot check rolls out again (0: every arm; a worker's "
                        "first checks always take every arm)")
    g.add_argument("--no-backup-tasks", action="store_true",
                   help="no duplicates of the slowest roll-outs on idle workers at a batch's end")
    g.add_argument("--checker", metavar="ID", default=None,
                   help="check results with `skillbus checker --id ID` (on a trusted machine of the workers' numeric "
                        "class, which becomes the run's) instead of a checker process on this machine")
    r = parser.add_argument_group("on a physical arm (roll-outs executed by `skillbus robot`, docs/robot.md)")
    r.add_argument("--robot", nargs="?", const="", default=None, metavar="ID",
                   help="execute every roll-out, one at a time, on the `skillbus robot --id ID` (no ID: the one "
                        "robot that is up); trusted by the ACL's robot identity, not checked by determinism")
    r.add_argument("--init", type=Path, default=None, metavar="RUN",
                   help="start from a finished ilc run's skill and ILC state (its task and demos), e.g. a simulated "
                        "ensemble-robust run, so that the arm's executions only remove the model's residual (no TASK)")
    r.add_argument("--robot-wait", type=float, default=RobotConfig.wait,
                   help="seconds to wait for the robot to be up")
    r.add_argument("--robot-recording-retries", type=int, default=RobotConfig.recording_retries,
                   help="times an execution whose RTDE recording lost samples is made again (default 2)")
    r.add_argument("--robot-job-timeout", type=float, default=RobotConfig.job_timeout,
                   help="seconds an execution may take beyond the skill (the operator's confirmation, moveJ, settling)")
    add_transport_args(parser)


def config_from_args(args: argparse.Namespace) -> LearnConfig:
    init: Path | None = args.init
    if init is not None:
        if args.task is not None or args.resume is not None:
            raise UsageError("--init RUN learns the run's own task from its state; give no TASK and no --resume")
        if args.profile is not None:
            raise UsageError("--init RUN learns on the run's own task; --profile cannot be given with it")
    elif (args.task is None) == (args.resume is None):
        raise UsageError("give a TASK file to learn, or --resume RUN to continue a run, not both")
    robot = None
    if args.robot is not None:
        robot = RobotConfig(robot=args.robot or None, wait=args.robot_wait, job_timeout=args.robot_job_timeout,
                            recording_retries=args.robot_recording_retries)
    source: Path | None = args.task or args.resume or init
    assert source is not None  # one of the three is given (checked above)
    return LearnConfig(
        task_path=source if args.task else RunFolder(source).task_path,
        resume=args.resume,
        init=init,
        robot=robot,
        algorithm="ilc" if init is not None else args.algorithm,
        seed=args.seed,
        updates=args.updates,
        out=args.out,
        progress=not args.no_progress,
        distributed=args.distributed,
        demos=args.demos,
        accept_demos=args.accept_demos,
        profile=args.profile,
        rerun=not args.no_rerun,
        rerun_connect=args.rerun_connect,
        rerun_spawn=args.rerun_spawn,
        rerun_serve=args.rerun_serve,
        transport=transport_from_args(args),
        bus=BusConfig(rollout_timeout=args.rollout_timeout, no_worker_timeout=args.no_worker_timeout,
                      verify_first=args.verify_first, verify_rate=args.verify_rate, verify_arms=args.verify_arms,
                      backup_tasks=not args.no_backup_tasks, checker=args.checker),
    )


def run_id_of(out: Path) -> str:
    """The run's id on the bus: its folder's name and a digest of the folder's absolute
    path, so that two runs whose folders share a name (runs/a/x and runs/b/x) never share
    an id, and a resumed run keeps its own."""
    name = "".join(c if c.isalnum() or c in "-_." else "-" for c in Path(out).name)[:100] or "run"
    digest = hashlib.blake2b(str(Path(out).resolve()).encode(), digest_size=4).hexdigest()
    return f"{name}-{digest}"


def _float_env() -> dict:
    """The kernels this learner computes with (skillbus.fpenv): a run is bit-identical on
    machines whose entries agree. Says so on stderr when this process is not pinned."""
    from skillbus.fpenv import describe

    env = describe()
    if not env["pinned"]:
        log.warning("this learner's own floating point is not pinned (%s): its updates are bit-identical only "
                    "with learners of numeric class %s", env["note"], env["numeric_class"])
    return env


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("skillbus", "numpy", "pybullet", "example-robot-data"):
        try:
            out[pkg] = version(pkg)
        except Exception:  # a missing distribution is reported, not fatal
            out[pkg] = "unknown"
    return out


class _RunViz:
    """The learner's Rerun logging: everything it needs beyond the curve row."""

    def __init__(self, cfg: LearnConfig, task: Task, out: Path, demos) -> None:
        from skillbus.runs.viz import RunLogger, VizConfig

        self.task = task
        self.t = task.time_grid()
        self.logger = RunLogger(
            VizConfig(save=RunFolder(out).recording_path, connect=cfg.rerun_connect, spawn=cfg.rerun_spawn, serve=cfg.rerun_serve),
            out.name, cfg.algorithm,
        )
        from skillbus.task.cartesian import Kinematics, via_point_tool_targets

        self.kin = Kinematics(task.tool.tcp_offset)  # flange path, tool targets and errors
        self.via_targets = via_point_tool_targets(task, self.kin)

    def setup(self, demos) -> None:
        from skillbus.learn.loop import imitate

        via_q = np.array([v.q for v in self.task.via_points])
        labels = [f"via-point {i}" + (" (Cartesian)" if t is not None else "")
                  for i, t in enumerate(self.task.targets or (None,) * len(via_q))]
        self.logger.log_setup(demos, imitate(self.task, demos), self.t, [v.time for v in self.task.via_points],
                              via_q, self.via_targets, labels)

    def update(self, row: dict, mean_result, batch: np.ndarray, evaluator) -> None:
        from skillbus.learn.rollout import commanded_trajectory

        q = mean_result.execution.q
        flange, _ = self.kin.sim.flange_pose(q[::8])  # every 8th step (64 ms): a smooth path at an eighth of the cost
        rollouts = np.array([commanded_trajectory(self.task, w)[0] for w in batch]) if len(batch) else None
        status = getattr(evaluator, "status", None)
        from skillbus.task.cartesian import via_tool_errors

        ex = mean_result.execution
        _, reached, _ = via_tool_errors(self.task, ex.q, ex.qd, self.kin)
        self.logger.log_update(row, self.t, q, flange, rollouts,
                               workers_alive=None if status is None else status.workers_alive,
                               rollouts_per_second=None if status is None else status.rollouts_per_second,
                               via_targets=self.via_targets, via_reached=reached)

    def close(self, keep_serving: bool = False) -> None:
        self.kin.close()
        self.logger.close(keep_serving=keep_serving)


def _check_demos(task: Task, demos, accept: bool) -> None:
    """Recorded demos must fit the task (start, goal, duration, count), or be accepted explicitly."""
    from skillbus.demos.fit import require_demos_fit

    report = require_demos_fit(task, demos, accept=accept)
    for line in report.messages():
        print(f"warning: {line}", file=sys.stderr)


def _solve_cartesian(task: Task, demos, folder: RunFolder) -> Task:
    """The task with its Cartesian via-points solved (skillbus.task.cartesian), recorded in the
    run folder; a task whose Cartesian via-points carry joints has them checked."""
    if not task.has_cartesian:
        return task
    from skillbus.learn.loop import imitate
    from skillbus.task.cartesian import check_task_targets, resolve_task

    if task.resolved:  # given with q, or a resumed run's solved task.toml
        for problem in check_task_targets(task):
            print(f"warning: {problem}", file=sys.stderr)
        return task
    resolved, solutions = resolve_task(task, imitate(task, demos), demos)
    for s in solutions:
        print(f"solved {s.describe()}", file=sys.stderr)
        if s.warning():
            print(f"warning: {s.warning()}", file=sys.stderr)
    folder.replace_task(resolved.source, {"task_digest": resolved.digest(), "task_input_digest": task.digest(),
                                          "cartesian": [s.to_dict() for s in solutions]})
    return resolved


def _final_arrays(task: Task, result: LearnResult) -> dict[str, np.ndarray]:
    ex, q_commanded, best_weights = result.final.execution, result.final.q_commanded, result.best_weights
    if ex is None or q_commanded is None or best_weights is None:  # learn() always sets the three
        raise RuntimeError("the learning result lacks the final execution or the best weights")
    from skillbus.task.cartesian import Kinematics, via_tool_errors

    via_q = np.array([v.q for v in task.via_points])
    with Kinematics(task.tool.tcp_offset) as kin:  # one kinematic model for every position below
        flange, _ = kin.sim.flange_pose(ex.q)
        via_flange, _ = kin.sim.flange_pose(via_q)
        tool_target, tool_reached, tool_error = via_tool_errors(task, ex.q, ex.qd, kin)
    return {
        "promp_mean": np.asarray(result.promp.mean),
        "promp_cov": np.asarray(result.promp.cov),
        "initial_weights": result.initial_weights,
        "weights": result.weights,
        "best_weights": best_weights,
        "t": ex.t,
        "q_commanded": q_commanded,
        "q": ex.q,
        "qd": ex.qd,
        "qdd": ex.qdd,
        "torque": ex.torque,
        "flange_position": flange,
        "via_times": np.array([v.time for v in task.via_points]),
        "via_q": via_q,
        "via_flange_position": via_flange,
        "via_tool_target": tool_target,
        "via_tool_reached": tool_reached,
        "via_tool_error_m": tool_error,
        "per_step_cost": result.final.cost.per_step,
    }


def _resume(cfg: LearnConfig, out: Path) -> tuple[LearnConfig, Task, RunFolder, dict | None, list]:
    """What the interrupted run folder ``out`` holds: its config, task, folder, checkpoint, demos."""
    from skillbus.demos.formats import Demonstration

    folder = RunFolder(out)
    meta = folder.read_meta()
    try:
        checkpoint: dict | None = folder.read_checkpoint()
    except FileNotFoundError:  # stopped before its first curve row (a first execution refused): starts again
        checkpoint = None
    if meta.get("status") == "finished":
        raise UsageError(f"{out} is finished; nothing to resume")
    task = load_task(folder.task_path, profile=meta.get("profile_override"))
    if task.digest() != meta["task_digest"]:
        raise UsageError(f"{out}/task.toml does not match the run's task digest")
    demos = [Demonstration(t=t, q=q, source="run folder") for t, q in folder.read_demos()]
    cfg = dataclasses.replace(cfg, task_path=folder.task_path, algorithm=meta["algorithm"], seed=meta["seed"],
                              updates=meta["max_updates"], out=out, demos="simulated")
    if meta.get("robot") and cfg.robot is None:  # a run on a physical arm goes on on that arm
        saved = meta["robot"]
        cfg = dataclasses.replace(cfg, robot=RobotConfig(robot=saved.get("robot"), wait=float(saved["wait"]),
                                                         job_timeout=float(saved["job_timeout"]),
                                                         recording_retries=int(saved.get("recording_retries", 2))))
    if cfg.robot is not None and not meta.get("robot"):
        raise UsageError(f"{out} was learned in the simulator; --robot cannot resume it on an arm (start a run on "
                         f"the arm from it with --init {out} once it has finished)")
    if meta.get("init"):  # started from another run's state: where its first policy comes from
        cfg = dataclasses.replace(cfg, init=Path(meta["init"]["run"]))
    folder.resume(-1 if checkpoint is None else int(checkpoint["curve"][-1]["update"]))
    return cfg, task, folder, checkpoint, demos


def run(cfg: LearnConfig) -> Path:
    """Learn ``cfg.task_path`` (or continue ``cfg.resume``) and write its run folder."""
    checkpoint = None
    checkpoint_init = None
    policies: dict[bytes, dict] = {}
    demos = None
    if cfg.resume is not None:
        out = Path(cfg.resume)
        cfg, task, folder, checkpoint, demos = _resume(cfg, out)
        # run.json's max_updates (always written; None would stand for the task's, as in learn())
        max_updates = cfg.updates if cfg.updates is not None else task.learner.max_updates
        if cfg.init is not None:
            init_folder, init_meta, init_checkpoint = init_state(cfg.init)
            policies = init_policy(init_folder, init_meta)
            if checkpoint is None:
                checkpoint_init = init_checkpoint["learner"]
        if checkpoint is None:
            print(f"resuming {out} from its start (it stopped before its first update)", file=sys.stderr)
        else:
            print(f"resuming {out} after update {int(checkpoint['curve'][-1]['update'])}", file=sys.stderr)
    else:
        init_meta = None
        if cfg.init is not None:  # the run's task, demos and ILC state (skillbus_learner.robot.init_state)
            init_folder, init_meta, init_checkpoint = init_state(cfg.init)
            cfg = dataclasses.replace(cfg, profile=init_meta.get("profile_override"))
        task = load_task(cfg.task_path, profile=cfg.profile)
        if cfg.init is not None and init_meta is not None:
            if task.digest() != init_meta.get("task_digest"):
                raise UsageError(f"{cfg.init}/task.toml does not match that run's task digest: it was edited")
            from skillbus.demos.formats import Demonstration

            demos = [Demonstration(t=t, q=q, source=f"run folder {cfg.init}") for t, q in init_folder.read_demos()]
            checkpoint_init = init_checkpoint["learner"]
            policies = init_policy(init_folder, init_meta)
            cfg = dataclasses.replace(cfg, seed=int(init_meta["seed"]), demos="simulated")
        out = cfg.out or default_run_dir(cfg.runs_root, task.name, cfg.algorithm, cfg.seed)
        max_updates = cfg.updates or task.learner.max_updates
        folder = RunFolder(Path(out))
        folder.start(
            task.source,
            {
                "task": task.name,
                "task_file": str(cfg.task_path),
                "task_digest": task.digest(),
                "profile": task.sim.profile,
                "profile_override": cfg.profile,
                "algorithm": cfg.algorithm,
                "seed": cfg.seed,
                "max_updates": 1 if cfg.algorithm == "conditioning" else max_updates,
                "started": _dt.datetime.now(_dt.UTC).isoformat(),
                "host": platform.node(),
                "versions": _versions(),
                "floating_point": _float_env(),
                "demos": cfg.demos,
                # The arms every candidate is rolled out on (skillbus.task.uncertainty), when the task has them.
                **({"ensemble": {**task.uncertainty.to_dict(), "size": task.uncertainty.size}}
                   if task.uncertainty is not None and cfg.robot is None else {}),
                **({"robot": {**cfg.robot.to_dict(), "trust": TRUST}} if cfg.robot is not None else {}),
                **({"init": {"run": str(Path(str(cfg.init)).resolve()), "algorithm": init_meta["algorithm"],
                             "updates": init_meta["updates"], "profile": init_meta.get("profile"),
                             "final": init_meta.get("final", {}).get("via_point_error")}}
                   if init_meta is not None else {}),
            },
        )
    failed = False
    session = bar = viz = None
    evaluator: BusEvaluator | RobotEvaluator | None = None
    try:
        if cfg.distributed or cfg.robot is not None or (cfg.demos == "recorder" and demos is None):
            session = open_session(cfg.transport)
        if cfg.demos == "recorder" and demos is None:
            from skillbus.bus.recorder_client import fetch_skill_demos

            demos = fetch_skill_demos(session, task.skill.name)
            _check_demos(task, demos, cfg.accept_demos)
            print(f"imitating {len(demos)} demonstration(s) of skill {task.skill.name} from the recorder",
                  file=sys.stderr)
        if demos is None:
            from skillbus.learn.loop import task_demos

            demos = task_demos(task)
        # Cartesian via-points are solved against the ProMP of these demos, before any
        # worker is sent the task: the solved task is the one the run learns (and resumes).
        task = _solve_cartesian(task, demos, folder)
        if cfg.distributed:
            run_id = run_id_of(Path(out))
            status = Status.initial(run_id, task.name, cfg.algorithm, cfg.seed, max_updates)
            evaluator = BusEvaluator(session, run_id, task, cfg.bus, status)
        if cfg.robot is not None:
            run_id = run_id_of(Path(out))
            status = Status.initial(run_id, task.name, cfg.algorithm, cfg.seed, max_updates)
            evaluator = RobotEvaluator(session, run_id, task, folder, cfg.robot, status,
                                       exploration=exploring(cfg.algorithm), policies=policies)
        if cfg.rerun:
            viz = _RunViz(cfg, task, Path(out), demos)
        if cfg.progress and cfg.algorithm != "conditioning":
            from tqdm import tqdm

            bar = tqdm(total=max_updates, desc=f"{task.name} {cfg.algorithm}", unit="update", file=sys.stderr)

        def on_update(row: dict, mean_result, batch) -> None:
            folder.add_update(row)
            if evaluator is not None:
                evaluator.publish_status(state="running", update=int(row["update"]), cost=row["cost"],
                                         via_point_error=row["via_point_error"])
            if viz is not None:
                viz.update(row, mean_result, batch, evaluator)
            if bar is not None:
                if row["update"] > 0:
                    bar.update(1)
                bar.set_postfix_str(f"cost {row['cost']:.4g}  via-point error {row['via_point_error']:.2e} rad")

        if checkpoint is None:
            folder.write_demos(demos)  # at the start: a resumed run imitates the same demos
        if viz is not None:
            viz.setup(demos)
        result = learn(task, cfg.algorithm, cfg.seed, evaluator=evaluator or InProcessEvaluator(),
                       demos=demos, max_updates=max_updates, on_update=on_update, keep_mean_execution=viz is not None,
                       resume=checkpoint, on_checkpoint=folder.checkpoint, init=checkpoint_init)
        bus_stats = None
        robot_stats = None
        if isinstance(evaluator, RobotEvaluator):
            evaluator.publish_status(state="finished")
            robot_stats = evaluator.summary()
        elif evaluator is not None:
            evaluator.publish_status(state="finished")
            bus_stats = {k: getattr(evaluator.status, k) for k in
                         ("workers_alive", "rollouts", "rollouts_per_second", "redispatched", "duplicates", "rejected")}
            bus_stats.update({k: v for k, v in evaluator.counts.items() if k not in bus_stats})
            bus_stats["quarantined"] = evaluator.quarantined
            bus_stats["spoofed"] = evaluator.spoofed
            bus_stats["workers"] = evaluator.workers
            bus_stats["run_id"] = evaluator.run_id
            bus_stats["results_by_worker"] = evaluator.results_by_worker
            # One numeric class per run (skillbus.bus.dispatch, rule 10): its checker's; the
            # workers' own, and those of another class, which got no job.
            bus_stats["numeric_class"] = evaluator.numeric_class
            bus_stats["checker"] = evaluator.checker_info
            bus_stats["worker_classes"] = evaluator.worker_classes
            bus_stats["incompatible"] = evaluator.incompatible
    except BaseException as exc:
        failed = True
        if isinstance(evaluator, RobotEvaluator):
            folder.update_meta({"robot": {**folder.read_meta().get("robot", {}), **evaluator.summary()}})
        folder.fail(f"{type(exc).__name__}: {exc}")
        raise
    finally:
        if bar is not None:
            bar.close()
        if evaluator is not None:
            evaluator.close()
        if session is not None:
            session.close()
        if viz is not None:
            viz.close(keep_serving=not failed)
    last = result.curve[-1]
    best = result.best
    arrays = _final_arrays(task, result)
    folder.finish(
        arrays,
        {
            "finished": _dt.datetime.now(_dt.UTC).isoformat(),
            "stop_reason": result.stop_reason,
            "updates": int(last["update"]),
            "rollouts": result.n_rollouts,
            "final": {
                **({"evaluated_on": f"the arm of robot {', '.join(robot_stats['robots'])} (its last execution)"}
                   if robot_stats is not None else {}),
                "cost": result.final.cost.total,
                "parts": result.final.cost.parts,
                "via_point_error": result.final.cost.max_via_point_error,
                "via_point_error_per_joint": np.abs(result.final.cost.via_point_error).tolist(),
                "via_point_error_m": [float(x) if np.isfinite(x) else None for x in arrays["via_tool_error_m"]],
                "tracking_error": result.final.tracking_error,
                "protective_stop": None if result.final.stop is None else result.final.stop.to_dict(),
            },
            "best": {
                "update": int(best["update"]),
                "rollouts": int(best["rollouts"]),
                "cost": best["cost"],
                "via_point_error": best["via_point_error"],
                "protective_stop": best["stop"] or None,
            },
            "protective_stops": int(sum(int(r["batch_stops"]) for r in result.curve)),
            "tolerance": task.learner.tolerance,
            "initial": {"cost": result.curve[0]["cost"], "via_point_error": result.curve[0]["via_point_error"]},
            "wall_time_s": last["wall_time"],
            "bus": bus_stats,
            "quarantined": [] if bus_stats is None else bus_stats["quarantined"],
            **({"robot": robot_stats} if robot_stats is not None else {}),
        },
    )
    if viz is not None and cfg.rerun_serve:  # results are written: serve the recording until Ctrl-C
        viz.logger.serve_until_interrupted()
    return Path(out)
