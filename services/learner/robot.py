"""`skillbus learn --robot`: the learner's roll-outs executed on one physical UR.

    skillbus robot --robot-ip 192.168.1.10 --id ur5-lab        # on the robot PC
    skillbus learn --robot ur5-lab --init runs/paper_5_1_robust --updates 3

:class:`RobotEvaluator` is the loop's Evaluator for a run on a real arm. It sends each
roll-out, one at a time, to the `skillbus robot` it names (skillbus/robot-job/<id>) and
waits for what the arm executed (skillbus/robot-result/<run>), and:

- trusts it by the ACL's ``robot`` identity, not by determinism: a real arm never
  executes the same weights the same way twice, so nothing is rolled out again to check
  it (run.json's ``robot.trust`` says so);
- executes a policy once: the loop asks for the same weights more than once (ILC rolls
  its policy as the batch and as the curve's noise-free row, and the final policy once
  more), and each of those is the same execution, its result kept by the weights'
  bytes; a resumed run reads them back from the run folder;
- keeps every execution in the run folder (skillbus.runs.folder.RunFolder.add_execution:
  the recording, the arm's answer, an index entry) before the learner uses it;
- never retries a fault: an execution that ended early (a protective stop, an emergency
  stop, a stopped program, speed scaling below 1, a lost connection) or a robot that went
  away raises :class:`RobotStoppedError` naming the cause, the run folder keeps its
  checkpoint, and `skillbus learn --resume RUN` continues once the arm is recovered. The
  one exception: an execution that completed but whose recording lost RTDE samples (an
  error result starting with "incomplete recording", a robot PC starved of CPU) is sent
  again, up to ``RobotConfig.recording_retries`` times, each one kept and logged.
"""

from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from skillbus.bus.rollout_messages import INCOMPLETE_RECORDING, Job, Result, Status, TaskBlob
from skillbus.bus.rollout_wire import from_message
from skillbus.bus.schema import MessageError
from skillbus.bus.transport import keys, put, serve_queries, subscribe_liveliness_to_queue, subscribe_to_queue
from skillbus.bus.wire import decode, encode
from skillbus.errors import SkillbusError, UsageError
from skillbus.learn.loop import keep_flags
from skillbus.learn.rollout import RolloutResult
from skillbus.runs.execution import run_name, with_header
from skillbus.runs.folder import RunFolder
from skillbus.task.spec import Task

__all__ = ["RobotConfig", "RobotEvaluator", "RobotStoppedError", "NoRobotError", "TRUST"]

log = logging.getLogger("skillbus.learner")

#: What run.json says of the trust in a physical arm's results.
TRUST = ("the ACL's robot identity: results are not checked by determinism, since a real arm never executes the "
         "same weights the same way twice")


class RobotStoppedError(SkillbusError, RuntimeError):
    """An execution on the arm ended early, or the arm went away; the run can be resumed."""


class NoRobotError(SkillbusError, RuntimeError):
    """No `skillbus robot` (or not the one named) is up."""


class _Incomplete(Exception):
    """An execution that completed, whose recording lost samples: it may be made again."""


@dataclass(frozen=True)
class RobotConfig:
    """A run on a physical arm.

    Attributes
    ----------
    robot : str or None
        The `skillbus robot --id` to execute on; None: the one robot that is up (an error
        when several are: a run learns one arm's residual).
    wait : float
        Seconds to wait for the robot to be up.
    job_timeout : float
        Seconds to wait for one execution's answer beyond the skill itself (the operator's
        confirmation of the first motion, the move to the start, the settling).
    recording_retries : int
        Times an execution whose recording lost samples is sent again (the module docstring).
    """

    robot: str | None = None
    wait: float = 30.0
    job_timeout: float = 300.0
    recording_retries: int = 2

    def __post_init__(self) -> None:
        for name in ("wait", "job_timeout"):
            if not getattr(self, name) > 0:
                raise UsageError(f"{name} is {getattr(self, name)!r}, expected > 0 s")
        if not 0 <= self.recording_retries <= 10:
            raise UsageError(f"recording_retries is {self.recording_retries!r}, expected 0 to 10")

    def to_dict(self) -> dict:
        return {"robot": self.robot, "wait": self.wait, "job_timeout": self.job_timeout,
                "recording_retries": self.recording_retries}


class RobotEvaluator:
    """The loop's Evaluator on one physical arm (the module docstring).

    Parameters
    ----------
    session : zenoh.Session
    run_id : str
    task : Task
        Served to the robot by its digest.
    folder : RunFolder
        Where every execution is kept; a resumed run's executions are read back from it.
    config : RobotConfig
    status : Status
        Template of this run's status messages.
    exploration : bool
        The learner explores (its batches are perturbed weights): jobs say so, and a robot
        not started with ``--explore`` refuses them.
    policies : dict, optional
        Weights (their bytes) -> the execution recording's header values that name them
        (run, run_path, policy, update): the first policy of a run started with ``--init``
        is that run's final one, so its kept recording names that run and `skillbus learn
        --from-execution` steps from it as this run did. Every other recording names this
        run (the robot's own values of policy and update: its job).
    """

    def __init__(self, session, run_id: str, task: Task, folder: RunFolder, config: RobotConfig, status: Status,
                 exploration: bool = False, policies: dict[bytes, dict] | None = None) -> None:
        self.session = session
        self.run_id = run_id
        self.task = task
        self.folder = folder
        self.config = config
        self.status = status
        self.exploration = exploration
        self.policies = dict(policies or {})
        self.inbox: queue.Queue = queue.Queue()
        self.batch = time.time_ns() // 1000  # as BusEvaluator: never a result of a killed predecessor
        self.executions = 0
        self.reused = 0
        self.robots: set[str] = set()
        self.used: set[str] = set()
        self._memo: dict[bytes, RolloutResult] = {}
        self._started = time.monotonic()
        for entry in folder.read_executions():  # a resumed run: what the arm executed before
            if entry.get("ok"):
                result = decode((folder.executions_path / entry["result"]).read_bytes(), Result)
                self._memo[np.array(entry["weights"], dtype=float).tobytes()] = from_message(result)
        self._task_blob = encode(TaskBlob(task.digest(), task.source, task.profile_override))
        for reply in session.liveliness().get(keys.robots, timeout=1.0):
            if reply.ok is not None:
                self.robots.add(keys.last(str(reply.ok.key_expr)))
        self._subs = [
            subscribe_to_queue(session, keys.robot_result(run_id), self.inbox, "result"),
            subscribe_liveliness_to_queue(session, keys.robots, self.inbox, "token"),
        ]
        served = [(keys.task(task.digest()), lambda: self._task_blob), (keys.status(run_id), lambda: encode(self.status))]
        self._queryables = [session.declare_queryable(key) for key, _ in served]
        self._threads = [threading.Thread(target=serve_queries, args=(q, key, answer), daemon=True)
                         for q, (key, answer) in zip(self._queryables, served, strict=True)]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------ the Evaluator
    def evaluate(self, task: Task, weights: np.ndarray,
                 keep_execution: bool | Sequence[bool] = False) -> list[RolloutResult]:
        """Each row of ``weights`` executed on the arm once (a row executed before: its result)."""
        if task.digest() != self.task.digest():
            raise ValueError("this evaluator serves one task; got another")
        weights = np.asarray(weights, dtype=float)
        keep_flags(keep_execution, weights.shape[0])  # validates; every execution is kept anyway
        results = []
        for w in weights:
            key = np.ascontiguousarray(w).tobytes()
            if key in self._memo:
                self.reused += 1
            else:
                self._memo[key] = self._execute(w)
            results.append(self._memo[key])
        return results

    def publish_status(self, **changes) -> None:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        self.status = replace(self.status, workers_alive=len(self.robots), rollouts=self.executions,
                              rollouts_per_second=self.executions / elapsed, time=time.time(), **changes)
        put(self.session, keys.status(self.run_id), encode(self.status))

    def close(self) -> None:
        for q in self._queryables:
            q.undeclare()
        for t in self._threads:
            t.join(timeout=2.0)
        for s in self._subs:
            s.undeclare()

    def summary(self) -> dict:
        """run.json's ``robot``: the arm, the trust, the executions."""
        return {**self.config.to_dict(), "robots": sorted(self.used), "trust": TRUST,
                "executions": len(self.folder.read_executions()), "executions_this_session": self.executions,
                "reused": self.reused, "index": f"{self.folder.executions_path.name}/index.json"}

    # ------------------------------------------------------------ one execution
    def _robot(self) -> str:
        """The robot to execute on, waiting up to ``config.wait`` for it."""
        deadline = time.monotonic() + self.config.wait
        while True:
            self._drain(0.0)
            named = self.config.robot
            if named is not None and named in self.robots:
                return named
            if named is None and len(self.robots) == 1:
                return next(iter(self.robots))
            if named is None and len(self.robots) > 1:
                raise NoRobotError(f"{len(self.robots)} robots are up ({', '.join(sorted(self.robots))}): name the "
                                   "one to learn on with --robot ID (a run learns one arm's residual)")
            if time.monotonic() > deadline:
                up = f"robots up: {', '.join(sorted(self.robots))}" if self.robots else "no robot is up"
                want = f"robot {named!r}" if named else "a robot"
                raise NoRobotError(f"{want} was not up within {self.config.wait:g} s ({up}); start `skillbus robot "
                                   "--robot-ip IP --id ID` on the robot PC, connected to this router")
            self._drain(0.1)

    def _drain(self, timeout: float) -> list[tuple[str, str, object]]:
        """Apply liveliness changes from the inbox; return the other items (results)."""
        items = []
        try:
            item = self.inbox.get(timeout=timeout) if timeout > 0 else self.inbox.get_nowait()
            while True:
                tag, key, value = item
                if tag == "token":
                    robot = keys.last(key)
                    if value:
                        self.robots.add(robot)
                    else:
                        self.robots.discard(robot)
                else:
                    items.append(item)
                item = self.inbox.get_nowait()
        except queue.Empty:
            pass
        return items

    def _execute(self, weights: np.ndarray) -> RolloutResult:
        for attempt in range(self.config.recording_retries + 1):
            try:
                return self._execute_once(weights)
            except _Incomplete as exc:
                if attempt == self.config.recording_retries:
                    made = "once" if attempt == 0 else f"{attempt + 1} times"
                    raise RobotStoppedError(f"{exc} (the execution was made {made}). "
                                            f"{self._resume_hint()}") from None
                log.warning("%s; the same policy is executed again (%d of %d)", exc, attempt + 1,
                            self.config.recording_retries)
        raise AssertionError("unreachable")

    def _execute_once(self, weights: np.ndarray) -> RolloutResult:
        robot = self._robot()
        self.batch += 1
        job = Job(run_id=self.run_id, batch=self.batch, index=0, attempt=0, task_digest=self.task.digest(),
                  weights=np.array(weights), keep_execution=True, exploration=self.exploration)
        put(self.session, keys.robot_job(robot), encode(job))
        self.used.add(robot)
        log.info("execution %d of the run on robot %s (job %d)", len(self.folder.read_executions()) + 1, robot,
                 job.batch)
        deadline = time.monotonic() + self.task.skill.duration + self.config.job_timeout
        while True:
            for _, _, payload in self._drain(0.2):
                assert isinstance(payload, bytes)
                try:
                    result = decode(payload, Result)
                except MessageError as exc:
                    log.error("a message on %s that is not a result: %s", keys.robot_result(self.run_id), exc)
                    continue
                if (result.batch, result.index, result.attempt) != (job.batch, 0, 0):
                    continue  # an answer to a job of an earlier session of this run
                if result.worker_id != robot:
                    log.error("an answer to job %d under worker id %r, expected robot %r: ignored", job.batch,
                              result.worker_id, robot)
                    continue
                return self._keep(robot, job, weights, result, payload)
            if robot not in self.robots:
                self._keep(robot, job, weights, None, b"")
                raise RobotStoppedError(f"robot {robot} went away during execution {self.executions + 1} (its session "
                                        f"ended): the arm may have stopped mid-motion. {self._resume_hint()}")
            if time.monotonic() > deadline:
                self._keep(robot, job, weights, None, b"")
                raise RobotStoppedError(f"robot {robot} did not answer execution {self.executions + 1} within "
                                        f"{self.task.skill.duration + self.config.job_timeout:g} s. {self._resume_hint()}")

    def _keep(self, robot: str, job: Job, weights: np.ndarray, result: Result | None, payload: bytes
              ) -> RolloutResult:
        """The execution into the run folder, then its roll-out (or RobotStoppedError)."""
        self.executions += 1
        entry = {"robot": robot, "job": job.batch, "ok": bool(result is not None and result.ok),
                 "error": "" if result is None else result.error,
                 "weights_sha256": hashlib.sha256(np.ascontiguousarray(weights).tobytes()).hexdigest(),
                 "weights": np.asarray(weights, dtype=float).tolist(), "time": time.time()}
        rolled = None
        if result is not None and result.ok:
            rolled = from_message(result)
            entry.update(via_point_error=rolled.cost.max_via_point_error, cost=rolled.cost.total,
                         rollout_seconds=result.rollout_seconds)
        elif result is None:
            entry["error"] = "no answer (the robot went away, or timed out)"
        recording = b"" if result is None else result.recording
        if recording:
            names = self.policies.get(np.ascontiguousarray(weights).tobytes(),
                                      {"run": run_name(self.folder.path),
                                       "run_path": str(self.folder.path)})
            recording = with_header(recording, names)
        kept = self.folder.add_execution(entry, recording, payload)
        if rolled is not None:
            log.info("execution %d on %s: via-point error %.3g rad (kept as %s)", kept["number"], robot,
                     rolled.cost.max_via_point_error, kept["recording"])
            return rolled
        if result is not None and result.error.startswith(INCOMPLETE_RECORDING):
            raise _Incomplete(f"execution {kept['number']} on robot {robot}: {result.error}")
        if result is not None:
            raise RobotStoppedError(f"execution {kept['number']} on robot {robot} ended: {result.error}. "
                                    f"{self._resume_hint()}")
        return None  # type: ignore[return-value]  # the callers raise

    def _resume_hint(self) -> str:
        return (f"The run is kept ({self.folder.path}); once the arm is recovered (the cause found, the stop "
                f"unlocked), continue it with `skillbus learn --resume {self.folder.path}`")


def exploring(algorithm: str) -> bool:
    """Whether a learner's batches are perturbed weights (ILC and conditioning roll out policies)."""
    return algorithm not in ("ilc", "conditioning")


def init_policy(folder: RunFolder, meta: dict) -> dict[bytes, dict]:
    """RobotEvaluator's ``policies`` for a run started from ``folder`` (``--init``): its final
    weights name it, as the exported script of that run would (skillbus.runs.export)."""
    weights = np.ascontiguousarray(folder.read_result()["weights"], dtype=float)
    return {weights.tobytes(): {"run": run_name(folder.path), "run_path": str(folder.path),
                                "policy": "final", "update": int(meta["updates"])}}


def init_state(run: Path) -> tuple[RunFolder, dict, dict]:
    """A finished run to start from (``--init RUN``): its folder, run.json and checkpoint."""
    folder = RunFolder.open(run)
    meta = folder.read_meta(finished=True)
    if meta.get("algorithm") != "ilc":
        raise UsageError(f"--init {run}: the run was learned with {meta.get('algorithm')!r}; --init starts ILC from "
                         "an ilc run (or a --from-execution step of one)")
    return folder, meta, folder.read_checkpoint()
