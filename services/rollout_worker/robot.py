"""`skillbus robot`: one physical UR as a roll-out worker on the bus, through ur_rtde.

    skillbus robot --robot-ip 192.168.1.10 --id ur5-lab -c deploy/secrets/client-robot.json5

It serves `skillbus learn --robot` on its own key space (skillbus/robot/<id>: the
token, skillbus/robot-job/<id>: the jobs, skillbus/robot-result/<run>: the answers),
which a router with roles gives only to the ACL's ``robot`` identity: that identity is
the trust a learner puts in a physical arm, whose executions are not deterministic and
cannot be checked by rolling them out again (docs/security.md).

A job is one execution (skillbus_worker.arm.URArm: the limit checks, moveJ to the
start, the servoJ stream at the task's rate with the task's lookahead and gain, the
RTDE recording). The answer is the roll-out of what the arm executed, costed from the
recording as `skillbus learn --from-execution` costs it (skillbus.runs.execution.
executed_rollout), with the recording itself, which the learner keeps in its run folder;
a copy stays in ``--recordings``.

Rules:

- one job at a time (a credit of one slot); jobs wait in order behind it;
- no exploration batches (a job marked ``exploration``: perturbed weights) unless
  started with ``--explore``; no job with ensemble arms (this is one arm), none of a
  task that is not on a UR profile (its rate, lookahead and gain are the stream's);
- an operator confirms the first motion of each run at this terminal, and again after
  any failed execution of the run, unless ``--yes``;
- an execution that ends early (a protective stop, an emergency stop, a stopped program,
  speed scaling below 1, a lost connection) is answered with an error result naming the
  cause (and the recording of what the arm did), never retried: the learner stops, and
  the run is resumed once the arm is recovered (docs/robot.md). An execution that
  completed but whose recording lost RTDE samples, or whose servoJ were sent further
  apart than ``--max-servoj-gap`` (the controller held a stale target), is answered with
  an error that starts with "incomplete recording": the arm is fine, and the learner may
  send it again.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from skillbus.bus.ready import ReadyFile, add_ready_file_arg
from skillbus.bus.rollout_messages import INCOMPLETE_RECORDING, Job, Result
from skillbus.bus.rollout_wire import to_message
from skillbus.bus.schema import LIMITS, MessageError
from skillbus.bus.transport import add_transport_args, keys, put, transport_from_args
from skillbus.bus.wire import encode
from skillbus.errors import UsageError
from skillbus.learn.rollout import check_finite, commanded_trajectory
from skillbus.runs.execution import ExecutionError, executed_rollout, recording_problems
from skillbus.task.spec import TaskError

from .arm import ArmConfig, Executed, URArm
from .worker import Role, WorkerConfig, _Worker, new_worker_id

__all__ = ["ROBOT", "RobotConfig", "add_arguments", "config_from_args", "run", "serve_robot"]

log = logging.getLogger("skillbus.robot")

ROBOT = Role("robot", keys.robot, keys.robot_job, keys.robot_result, keys.robot_credit)


@dataclass(frozen=True)
class RobotConfig:
    """A validated `skillbus robot` invocation."""

    worker: WorkerConfig
    arm: ArmConfig
    robot_id: str
    explore: bool = False
    yes: bool = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot-ip", required=True, help="the UR controller's address")
    parser.add_argument("--id", dest="robot_id", default=None,
                        help="this arm's id on the bus, which `skillbus learn --robot ID` names (default: host-pid-random)")
    parser.add_argument("--yes", action="store_true",
                        help="do not ask the operator to confirm the first motion of each run")
    parser.add_argument("--explore", action="store_true",
                        help="also execute exploration candidates (perturbed weights of PI2, CMA-ES, ...); "
                             "by default only policies")
    parser.add_argument("--speed-fraction", type=float, default=0.1,
                        help="moveJ to the start at this share of the joint speed and acceleration limits (default 0.1)")
    parser.add_argument("--recordings", type=Path, default=Path("robot-recordings"),
                        help="folder that keeps every execution recording (default ./robot-recordings)")
    parser.add_argument("--max-servoj-gap", type=float, default=None, metavar="MS",
                        help="ms two servoJ of a stream may be apart; a later one made the controller hold a stale "
                             "target, and the execution is sent again (default: 2.5 periods of the task's rate)")
    parser.add_argument("--credit-interval", type=float, default=0.5, help="seconds between idle credits")
    add_ready_file_arg(parser, "the robot worker serves (its job subscriber and liveliness token declared)")
    add_transport_args(parser)


def config_from_args(args: argparse.Namespace) -> RobotConfig:
    robot_id = args.robot_id or new_worker_id()
    if not all(c.isalnum() or c in "-_." for c in robot_id) or not 1 <= len(robot_id) <= 128:
        raise UsageError(f"--id is {robot_id!r}, expected 1-128 letters, digits, '-', '_' or '.'")
    worker = WorkerConfig(transport=transport_from_args(args), processes=1, credit_interval=args.credit_interval,
                          log_level=args.log_level.upper(), slots=1, ready_file=args.ready_file)
    gap = None if args.max_servoj_gap is None else args.max_servoj_gap / 1e3
    arm = ArmConfig(host=args.robot_ip, speed_fraction=args.speed_fraction, recordings=args.recordings,
                    max_servoj_gap=gap)
    return RobotConfig(worker=worker, arm=arm, robot_id=robot_id, explore=args.explore, yes=args.yes)


class _Robot(_Worker):
    """The worker loop (skillbus_worker.worker) with a physical arm as its solver."""

    def __init__(self, cfg: RobotConfig, stop: threading.Event, on_ready: Callable[[str], None] | None,
                 ask: Callable[[str], bool]) -> None:
        super().__init__(cfg.worker, cfg.robot_id, stop, on_ready, role=ROBOT)
        self.robot = cfg
        self.arm = URArm(cfg.arm)
        self.ask = ask
        self.confirmed: set[str] = set()  # runs whose first motion the operator confirmed
        self.failed: OrderedDict[tuple, bytes] = OrderedDict()  # error answers, replayed, never re-executed
        self.executions = 0

    def _roll(self, job: Job, arrived: float | None) -> None:
        jid = (job.run_id, job.batch, job.index, job.attempt)
        if jid in self.failed:  # the same job again: the same error, the arm does not move
            put(self.session, self.role.results(job.run_id), self.failed[jid])
            return
        started = time.perf_counter()
        held = 0.0 if arrived is None else max(0.0, started - arrived)
        result = self._execute(job)
        result = dataclasses.replace(result, rollout_seconds=time.perf_counter() - started, held_seconds=held)
        if result.ok:
            payload = self.book.answer(result)
        else:
            self.book.errors += 1
            self.confirmed.discard(job.run_id)  # a failed execution: the operator confirms the next motion again
            payload = encode(result)
            self.failed[jid] = payload
            while len(self.failed) > 64:
                self.failed.popitem(last=False)
            log.error("job %s/%d/%d/%d failed: %s", *jid, result.error)
        put(self.session, self.role.results(job.run_id), payload)

    def _error(self, job: Job, error: str, recording: bytes = b"") -> Result:
        return Result(run_id=job.run_id, batch=job.batch, index=job.index, attempt=job.attempt,
                      worker_id=self.worker_id, ok=False, error=error[: LIMITS.max_string], recording=recording)

    def _execute(self, job: Job) -> Result:
        try:
            task = self._task(job.task_digest)
        except (MessageError, TaskError, ValueError) as exc:
            return self._error(job, f"refused: {exc}")
        wrong = self.book.check(job, task.n_weights, task.name, len(task.arms))
        if wrong is not None:
            return self._error(job, f"refused: {wrong}")
        if job.arms:
            return self._error(job, f"refused: the job names ensemble arms {list(job.arms)[:8]}; a physical arm is "
                                    "one arm (`skillbus learn --robot` sends jobs without arms)")
        if job.exploration and not self.robot.explore:
            return self._error(job, "refused: an exploration candidate (perturbed weights); this arm executes only "
                                    "policies (start `skillbus robot --explore` to let it explore)")
        if not task.sim.is_ur:
            return self._error(job, f"refused: task {task.name} is on the {task.sim.profile} profile; a UR executes "
                                    "tasks of a UR profile (ur5-cb3, ur5e), whose rate, lookahead and gain it streams")
        q_cmd = commanded_trajectory(task, job.weights)[0]
        if job.run_id not in self.confirmed:
            question = (f"Run {job.run_id} (task {task.name}) asks to move the arm at {self.robot.arm.host}: moveJ to "
                        f"[{', '.join(f'{v:.3f}' for v in q_cmd[0])}] at {self.robot.arm.speed_fraction:g} of the joint "
                        f"limits, then a {task.skill.duration:g} s skill. Emergency stop in reach? Type yes to start: ")
            if not (self.robot.yes or self.ask(question)):
                return self._error(job, f"refused: the operator did not confirm the first motion of run {job.run_id}")
            self.confirmed.add(job.run_id)
        self.executions += 1
        name = f"{job.run_id}-b{job.batch}-i{job.index}-a{job.attempt}.csv"
        header = {"run": job.run_id, "run_path": "", "task": task.name, "task_digest": task.digest(),
                  "policy": "exploration" if job.exploration else "policy", "update": job.batch, "time_scale": 1.0}
        sim = task.sim
        log.info("executing job %s/%d/%d/%d on %s (%d samples at %g Hz)", job.run_id, job.batch, job.index,
                 job.attempt, self.robot.arm.host, len(q_cmd), sim.control_rate)
        done: Executed = self.arm.execute(q_cmd, sim.control_rate, sim.servo_lookahead_time, sim.servo_gain, header,
                                          name)
        recording = done.path.read_bytes() if done.path is not None else b""
        if len(recording) > LIMITS.max_recording_bytes:
            log.warning("the recording %s is %d bytes, more than a result carries (%d): kept here only", done.path,
                        len(recording), LIMITS.max_recording_bytes)
            recording = b""
        if not done.ok:
            return self._error(job, done.error, recording)
        assert done.recording is not None
        problems = recording_problems(done.recording, task.skill.duration, sim.control_rate)
        late = self.arm.late_stream(done, sim.control_rate)
        problems += [late] if late else []
        if problems:  # RTDE packages lost, or servoJ sent late, on a starved robot PC: not learned from
            return self._error(job, f"{INCOMPLETE_RECORDING}: the execution completed, but it cannot be learned "
                                    "from: " + "; ".join(problems), recording)
        try:
            rolled, offset = executed_rollout(task, job.weights, done.recording)
            check_finite(rolled)
        except (ExecutionError, ValueError) as exc:
            return self._error(job, f"the execution cannot be costed: {exc}", recording)
        log.info("job %s/%d/%d/%d executed: via-point error %.3g rad, start offset %+.0f ms, servoJ gaps up to "
                 "%.1f ms, %s", job.run_id, job.batch, job.index, job.attempt, rolled.cost.max_via_point_error,
                 1e3 * offset, 1e3 * done.servoj_gap, ", ".join(f"{k} {v:.2f} s" for k, v in done.seconds.items()))
        message = to_message(rolled, job.run_id, job.batch, job.index, job.attempt, self.worker_id)
        return dataclasses.replace(message, recording=recording)


def _ask_terminal(stream_in: TextIO = sys.stdin, stream_out: TextIO = sys.stderr) -> Callable[[str], bool]:
    def ask(question: str) -> bool:
        if not stream_in.isatty():
            log.error("no operator to confirm the first motion (stdin is not a terminal): start `skillbus robot` "
                      "with --yes where the motion is confirmed otherwise")
            return False
        stream_out.write(question)
        stream_out.flush()
        return stream_in.readline().strip().lower() == "yes"

    return ask


def serve_robot(cfg: RobotConfig, stop: threading.Event | None = None,
                on_ready: Callable[[str], None] | None = None, ask: Callable[[str], bool] | None = None) -> None:
    """Serve executions on the arm until ``stop`` is set."""
    _Robot(cfg, stop or threading.Event(), on_ready, ask or _ask_terminal()).serve()


def run(cfg: RobotConfig) -> int:
    """`skillbus robot`: serve until SIGINT or SIGTERM."""
    from .arm import ur_rtde_available

    if not ur_rtde_available():
        raise UsageError("skillbus robot drives the arm through ur_rtde, which is not installed: "
                         "pip install 'skillbus[robot]' (PyPI ur-rtde)")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    ready = ReadyFile(cfg.worker.ready_file)
    log.info("robot %s: the UR at %s, recordings in %s%s", cfg.robot_id, cfg.arm.host, cfg.arm.recordings,
             "" if cfg.explore else "; policies only (no exploration)")
    try:
        serve_robot(cfg, stop, on_ready=lambda rid: ready.write("robot", processes=1,
                                                                workers=[{"id": rid, "pid": os.getpid()}]))
    finally:
        ready.remove()
    return 0
