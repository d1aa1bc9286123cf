"""The skill an export writes: the samples of a finished run's final (or best) policy at
the export's rate (:class:`SkillTrajectory`, :func:`load_trajectory`), read through the
run folder (:class:`~skillbus.runs.folder.RunFolder`).

What is exported
----------------
The joint trajectory the learned policy commands: the ProMP of the final weights
(``weights`` in result.npz) or, with ``--best``, of the best noise-free policy
(``best_weights``). result.npz stores the final policy's commanded positions only at the
task's control rate (``q_commanded``) and the best policy's not at all, so the
trajectory is recomputed from the weights and resampled to the export rate **with the
ProMP itself**: its basis functions are evaluated at the export times, which gives the
policy's exact positions and analytic velocities at any rate, with no interpolation
error. This is the computation of :func:`skillbus.learn.rollout.commanded_trajectory` at
other times; it is done with :mod:`skillbus.primitives.promp` directly so that exporting loads no
physics engine, and for the final policy it is checked against the stored
``q_commanded`` (a result.npz whose weights and commanded trajectory disagree is refused).
``time_scale`` plays the same path that many times slower (speeds / s, accelerations
/ s^2): the way to run a skill at reduced speed on a servoj stream (docs/robot.md).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.primitives.promp import BasisFunctions, trajectory
from skillbus.robot.model import N_JOINTS
from skillbus.runs.export.options import ExportError
from skillbus.runs.folder import RunFolder, RunFolderError

__all__ = ["DECIMALS", "MAX_SAMPLES", "SkillTrajectory", "load_trajectory", "simulated_servo"]

#: Decimals of every written joint value (1e-8 rad, far below a UR's encoder resolution;
#: at 500 Hz its rounding moves a finite-difference acceleration by < 0.003 rad/s^2).
DECIMALS = 8
#: Most samples one export writes (a 600 s skill at 500 Hz is 300,001).
MAX_SAMPLES = 1_000_000


@dataclass(frozen=True)
class SkillTrajectory:
    """The exported samples of one policy and where they come from.

    Attributes
    ----------
    t : array, shape (n,)
        s from the start of the stream, ``k / rate``.
    q : array, shape (n, 6)
        rad, the written positions (rounded to DECIMALS).
    qd : array, shape (n, 6)
        rad/s, the ProMP's analytic velocities at ``t`` (rounded to DECIMALS).
    q_text, qd_text : arrays of str, shape (n, 6)
        The same values as written.
    simulated_servo : (rate, lookahead_time, gain) or None
        How the run's UR profile streamed servoj in simulation (None: profile ideal).
    """

    run: Path
    task: str
    task_digest: str
    algorithm: str
    seed: int
    profile: str
    policy: str
    update: int
    via_point_error: float
    rate: float
    time_scale: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_text: np.ndarray = field(repr=False)
    qd_text: np.ndarray = field(repr=False)
    simulated_servo: tuple[float, float, float] | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        return 1.0 / self.rate

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def describe(self) -> str:
        """One line: what these samples are."""
        slower = f", {self.time_scale:g}x slower" if self.time_scale != 1.0 else ""
        return (f"run {self.run.name}: task {self.task}, {self.algorithm} seed {self.seed}, profile {self.profile}, "
                f"{self.policy} policy (update {self.update}, via-point error {self.via_point_error:.3g} rad); "
                f"{self.n_samples} samples at {self.rate:g} Hz over {self.duration:.3f} s{slower}")


def _fixed(values: np.ndarray) -> np.ndarray:
    """Values as written: fixed-point with DECIMALS (URScript has no exponent notation), -0 as 0."""
    values = np.where(np.abs(values) < 0.5 * 10.0**-DECIMALS, 0.0, values)
    return np.char.mod(f"%.{DECIMALS}f", values)


def _read_run(run: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """run.json and result.npz of a finished run; ExportError (from the folder's
    RunFolderError) if ``run`` is not one."""
    folder = RunFolder(run)
    try:
        return folder.read_meta(finished=True), folder.read_result()
    except RunFolderError as exc:
        raise ExportError(str(exc)) from exc


def load_trajectory(run: str | Path, rate: float = 125.0, best: bool = False,
                    time_scale: float = 1.0) -> SkillTrajectory:
    """The commanded trajectory of a finished run's final (or best) policy at ``rate``.

    Resampled with the ProMP itself (module docstring): positions and analytic velocities
    of the policy's weights at ``t_k = k / rate``, ``k = 0 .. round(duration * time_scale
    * rate)``, the phase running ``time_scale`` times slower. Checks the run (finished,
    task digest, no protective stop of the policy in simulation, weights consistent with
    the stored commanded trajectory), not the limits (:func:`check_trajectory`).
    """
    from skillbus.task.spec import load_task

    run = Path(run)
    meta, arrays = _read_run(run)
    folder = RunFolder(run)
    result = f"{run}/{folder.result_path.name}"  # in messages, as the folder's own (RunFolderError)
    task = load_task(folder.task_path, profile=meta.get("profile_override"))
    if task.digest() != meta.get("task_digest"):
        raise ExportError(f"{run}/task.toml does not match the run's task digest: it was edited after the run")
    policy = "best" if best else "final"
    key = "best_weights" if best else "weights"
    if key not in arrays:
        raise ExportError(f"{result} has no {key}")
    weights = np.asarray(arrays[key], dtype=float)
    n_basis = task.promp.n_basis
    if weights.shape != (task.n_weights,) or not np.all(np.isfinite(weights)):
        raise ExportError(f"{result}: {key} have shape {weights.shape} or non-finite values, "
                          f"expected {task.n_weights} finite weights")
    summary = meta.get("best" if best else "final") or {}
    stop = summary.get("protective_stop")
    if stop:
        what = stop if isinstance(stop, str) else _describe_stop(stop)
        raise ExportError(f"the {policy} policy of {run} ended in a protective stop in simulation ({what}): "
                          "a real UR would stop too; it is not exported")
    basis = BasisFunctions(n_basis, task.skill.duration)
    if not best:
        # The stored commanded trajectory is this computation on the task's grid: a
        # mismatch means result.npz was not written by this skillbus, or was edited.
        q_task, _, _ = trajectory(basis, weights, task.time_grid(), N_JOINTS)
        stored = arrays.get("q_commanded")
        if stored is None or stored.shape != q_task.shape or not np.allclose(stored, q_task, rtol=0, atol=1e-9):
            raise ExportError(f"{result}: the final weights do not give the stored q_commanded; "
                              "the file is inconsistent and is not exported")
    n = round(task.skill.duration * time_scale * rate) + 1
    if n > MAX_SAMPLES:
        raise ExportError(f"{task.skill.duration:g} s x {time_scale:g} at {rate:g} Hz makes {n} samples, expected at "
                          f"most {MAX_SAMPLES}: lower --rate or --time-scale")
    t = np.arange(n) * (1.0 / rate)  # as Task.time_grid(): at the task's rate, its grid bit for bit
    q, qd, _ = trajectory(basis, weights, t / time_scale if time_scale != 1.0 else t, N_JOINTS)
    qd = qd / time_scale
    q_text, qd_text = _fixed(q), _fixed(qd)
    update = int(summary.get("update", 0)) if best else int(meta.get("updates", 0))
    return SkillTrajectory(
        run=run, task=task.name, task_digest=task.digest(), algorithm=str(meta.get("algorithm", "")),
        seed=int(meta.get("seed", 0)), profile=str(meta.get("profile", task.sim.profile)), policy=policy,
        update=update, via_point_error=float(summary.get("via_point_error", float("nan"))), rate=float(rate),
        time_scale=float(time_scale), t=t, q=q_text.astype(float), qd=qd_text.astype(float),
        q_text=q_text, qd_text=qd_text,
        simulated_servo=(task.sim.control_rate, task.sim.servo_lookahead_time, task.sim.servo_gain)
        if task.sim.is_ur else None,
    )


def _describe_stop(stop: dict[str, Any]) -> str:
    reason = stop.get("reason", "protective stop")
    if stop.get("joint"):
        return f"{reason}: {stop['joint']} {abs(stop.get('value', 0.0)):.3g} > {stop.get('limit', 0.0):.3g} " \
               f"at {stop.get('time', 0.0):.3f} s"
    return f"{reason}: {stop.get('detail', '')} at {stop.get('time', 0.0):.3f} s"



def simulated_servo(run: str | os.PathLike) -> tuple[float, float, float] | None:
    """(rate, lookahead_time, gain) with which the run's UR profile streamed servoj in
    simulation, or None (profile ideal, or a run folder that cannot be read: the export
    itself then says what is wrong)."""
    from skillbus.task.spec import load_task

    try:
        meta, _ = _read_run(Path(run))
        task = load_task(RunFolder(Path(run)).task_path, profile=meta.get("profile_override"))
    except Exception:  # noqa: BLE001 - reported by export_run with its own message
        return None
    if not task.sim.is_ur:
        return None
    return task.sim.control_rate, task.sim.servo_lookahead_time, task.sim.servo_gain
