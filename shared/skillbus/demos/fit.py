"""Do the demonstrations fit the task? Checked before imitation, so a mismatch is named.

The learner imitates whatever demonstrations it is given, and the roll-outs start the
robot at rest at ``task.skill.start``. Demonstrations recorded from another start, to
another goal or over another duration are still learned from, and the result looks like
a run: three UR recordings of another start, goal and duration gave a 1.49 rad jump at
t = 0, torques at their limits, a tracking error of 2.7 rad, and a run marked finished.
:func:`check_demos_fit` compares every demonstration with the task; :func:`require_demos_fit`
raises :class:`DemoFitError` listing every mismatch unless the caller accepts them
(``skillbus learn --accept-demos``). Fewer than :data:`MIN_DEMOS` demonstrations are never
accepted.

Defaults (docs/demos.md, "Do the demos fit the task?", gives the measurements):

``start_tol = 0.01 rad``
    A demo's first sample is where the ProMP's mean starts, and the robot starts at
    ``skill.start``: the difference is a step executed at t = 0. On the simulated UR5 a
    0.01 rad step already raises the peak executed acceleration from 4 to 40-170 rad/s^2
    (taken at the torque limit on five of the six joints), and 0.01 rad is the start offset
    the learners themselves end with (docs/algorithms.md, alpha = 1e3). Through the ur5-cb3
    profile's servoj filters (skillbus.robot.profiles: 23 ms look-ahead and 3.3 ms gain time
    constants at 125 Hz) a step of d rad is a target acceleration of about 4000 d rad/s^2
    in the first cycle, so 0.01 rad is already at ur_rtde's 40 rad/s^2 limit. A recording
    started right after a ``movej`` to ``skill.start`` starts there.
``goal_tol = 0.05 rad``
    A demo's last sample is where the learned motion ends: the terminal cost (K_g = 1e3)
    charges 2.5 for 0.05 rad, nothing beside the via-point term (1e10 per rad^2), so
    learning does not pull the end back. 0.05 rad moves the UR5's flange by up to 4 cm
    (3.7 cm on the shoulder lift at the paper task's goal): about where a hand lets go of
    the arm in freedrive.
``duration_rel_tol = 0.2``
    The ProMP scales every demo's own duration onto ``skill.duration`` (ProMP.from_demos),
    so a demo D seconds long is imitated at D / T its recorded speed and (D / T)^2 its
    accelerations: within 20 %, at most 1.2x and 1.44x. More is usually still time before
    or after the motion in the recording, which would be squeezed into the skill.
Number of demos
    At least :data:`MIN_DEMOS` = 2: the ProMP's covariance is the demos' sample covariance,
    which needs two; with one the ProMP knows nothing of how the demos vary (only the
    isotropic prior ``promp.prior_std``), which the task files refuse too
    (``skill.n_demos >= 2``). A warning below :data:`RECOMMENDED_DEMOS` = 7: M demos give a
    covariance of rank <= M - 1 over the 186 weights, and conditioning on a via-point
    (Eq. 15, the heart of Bayesian-PI2) constrains the 6 joints there; with fewer than 7 the
    demos shape at most M - 1 of those 6 directions and the rest move only through the
    isotropic prior ``promp.prior_std`` (Sigma = Cov + s^2 I keeps every direction usable).

Pure numpy: no simulator, no bus.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from skillbus.errors import SkillbusError
from skillbus.robot.model import JOINT_NAMES

if TYPE_CHECKING:  # skillbus.task.spec imports the simulator's config; only its attributes are read
    from skillbus.demos.formats import Demonstration
    from skillbus.task.spec import Task

__all__ = [
    "ACCEPT_FLAG",
    "DEFAULT_START_TOL",
    "DEFAULT_GOAL_TOL",
    "DEFAULT_DURATION_REL_TOL",
    "MIN_DEMOS",
    "RECOMMENDED_DEMOS",
    "FitProblem",
    "DemoFitReport",
    "DemoFitError",
    "check_demos_fit",
    "require_demos_fit",
]

#: The `skillbus learn` flag that learns from demonstrations that do not fit the task.
ACCEPT_FLAG = "--accept-demos"
#: Largest joint difference (rad) of a demo's first sample to ``skill.start``.
DEFAULT_START_TOL = 0.01
#: Largest joint difference (rad) of a demo's last sample to ``skill.goal``.
DEFAULT_GOAL_TOL = 0.05
#: Largest relative difference of a demo's duration to ``skill.duration``.
DEFAULT_DURATION_REL_TOL = 0.2
#: Fewest demonstrations the ProMP's covariance can be learned from (never accepted below).
MIN_DEMOS = 2
#: Fewer demos than this give a covariance of rank < 6 (the UR5's joints): a warning.
RECOMMENDED_DEMOS = len(JOINT_NAMES) + 1

Kind = Literal["start", "goal", "duration", "too_few_demos", "few_demos"]


@dataclass(frozen=True)
class FitProblem:
    """One way the demonstrations do not fit the task.

    Attributes
    ----------
    kind : {"start", "goal", "duration", "too_few_demos", "few_demos"}
    demo : int or None
        0-based index of the demonstration in the list given; None for the count.
    source : str
        The demonstration's ``source`` (file name, stream key, ...); "" for the count.
    measured : float
        start / goal: the demo's first / last sample on ``joint`` (rad); duration: the
        demo's duration (s); count: the number of demos.
    expected : float
        The task's value: ``skill.start`` / ``skill.goal`` on ``joint`` (rad),
        ``skill.duration`` (s), or the number of demos needed.
    tolerance : float
        rad for start and goal, a fraction of ``skill.duration`` for the duration, 0 for
        the count.
    joint : str or None
        start / goal: the joint of the largest difference (skillbus.robot.model.JOINT_NAMES).
    severity : {"error", "warning"}
        An error stops learning unless accepted; a warning is reported only.
    detail : str
        The sentence after the numbers: what it does to learning and what to do.
    """

    kind: Kind
    demo: int | None
    source: str
    measured: float
    expected: float
    tolerance: float
    joint: str | None = None
    severity: Literal["error", "warning"] = "error"
    detail: str = ""

    @property
    def acceptable(self) -> bool:
        """Can ``--accept-demos`` let it through? Not fewer than MIN_DEMOS demos."""
        return self.kind != "too_few_demos"

    @property
    def difference(self) -> float:
        """start / goal: |measured - expected| (rad); duration: relative; count: shortfall."""
        if self.kind == "duration":
            return abs(self.measured - self.expected) / self.expected
        return abs(self.measured - self.expected)

    @property
    def message(self) -> str:
        """One line naming the demo (or the count), the numbers and what to do."""
        who = f"demo {self.demo} ({self.source or '(unnamed)'!r})"
        if self.kind in ("start", "goal"):
            verb, field = ("starts", "start") if self.kind == "start" else ("ends", "goal")
            return (
                f"{who} {verb} {self.difference:.3g} rad from the task's {field} on {self.joint} "
                f"({self.measured:.3f} rad, skill.{field} {self.expected:.3f} rad; tolerance {self.tolerance:g} rad): "
                f"{self.detail}"
            )
        if self.kind == "duration":
            longer = "longer" if self.measured > self.expected else "shorter"
            return (
                f"{who} lasts {self.measured:.3g} s, {100 * self.difference:.0f}% {longer} than the task's "
                f"{self.expected:g} s (skill.duration; tolerance {100 * self.tolerance:g}%): {self.detail}"
            )
        return self.detail


@dataclass(frozen=True)
class DemoFitReport:
    """What :func:`check_demos_fit` found.

    Attributes
    ----------
    task : str
        The task's name.
    skill : str
        ``skill.name``.
    n_demos : int
    problems : tuple of FitProblem
        Errors: the count first, then per demo in index order (start, goal, duration).
    warnings : tuple of FitProblem
    """

    task: str
    skill: str
    n_demos: int
    problems: tuple[FitProblem, ...] = ()
    warnings: tuple[FitProblem, ...] = ()

    @property
    def ok(self) -> bool:
        """No errors (warnings may remain)."""
        return not self.problems

    @property
    def acceptable(self) -> bool:
        """Every error can be accepted with ``--accept-demos``."""
        return all(p.acceptable for p in self.problems)

    def messages(self) -> list[str]:
        """One line per problem, then one per warning."""
        return [p.message for p in self.problems] + [w.message for w in self.warnings]


class DemoFitError(SkillbusError, ValueError):
    """The demonstrations do not fit the task; the message lists every problem, one a line.

    Attributes
    ----------
    report : DemoFitReport
    """

    def __init__(self, report: DemoFitReport) -> None:
        self.report = report
        n = len(report.problems)
        lines = [
            f"{n} problem{'s' if n != 1 else ''} with the {report.n_demos} demonstration"
            f"{'s' if report.n_demos != 1 else ''} of skill {report.skill!r} for task {report.task!r}:"
        ]
        lines += [f"  {p.message}" for p in report.problems]
        lines += [f"  warning: {w.message}" for w in report.warnings]
        if report.acceptable:
            lines.append(f"pass {ACCEPT_FLAG} to learn from them anyway")
        else:
            lines.append(f"{ACCEPT_FLAG} cannot accept fewer than {MIN_DEMOS} demonstrations")
        super().__init__("\n".join(lines))


# ---------------------------------------------------------------------- checks
def _tolerance(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} is {value!r}, expected a positive number")
    return float(value)


def _pose_problem(kind: Kind, index: int, demo: Demonstration, sample: np.ndarray, target: np.ndarray,
                  tol: float) -> FitProblem | None:
    diff = np.abs(sample - target)
    j = int(np.argmax(diff))
    if diff[j] <= tol:
        return None
    if kind == "start":
        detail = "record it from skill.start (movej there before recording)"
    else:
        detail = "end it at skill.goal, or set skill.goal to where the demos end"
    return FitProblem(kind, index, demo.source, float(sample[j]), float(target[j]), tol,
                      joint=JOINT_NAMES[j], detail=detail)


def _count_problems(n: int, task: Task) -> tuple[list[FitProblem], list[FitProblem]]:
    skill = task.skill.name
    if n < MIN_DEMOS:
        have = "no demonstrations" if n == 0 else f"{n} demonstration"
        detail = (
            f"{have} of skill {skill!r}, expected at least {MIN_DEMOS}: the ProMP's covariance is the demos' "
            f"covariance and needs two; record more (skillbus demos import|record --skill {skill})"
        )
        return [FitProblem("too_few_demos", None, "", float(n), float(MIN_DEMOS), 0.0, detail=detail)], []
    if n < RECOMMENDED_DEMOS:
        prior = task.promp.prior_std
        rest = (f"the isotropic prior (promp.prior_std = {prior:g} rad)" if prior > 0 else
                "nothing: promp.prior_std is 0, so they cannot move at all")
        detail = (
            f"only {n} demonstrations of skill {skill!r}: their covariance has rank <= {n - 1} over the "
            f"{len(task.skill.start) * task.promp.n_basis} ProMP weights, so a via-point's {len(JOINT_NAMES)} "
            f"joints are conditioned (Eq. 15) along the demos in at most {n - 1} directions and along {rest} "
            f"in the others; "
            f"record {RECOMMENDED_DEMOS} or more for exploration shaped by the demos"
        )
        return [], [FitProblem("few_demos", None, "", float(n), float(RECOMMENDED_DEMOS), 0.0,
                               severity="warning", detail=detail)]
    return [], []


def check_demos_fit(
    task: Task,
    demos: Sequence[Demonstration],
    *,
    start_tol: float = DEFAULT_START_TOL,
    goal_tol: float = DEFAULT_GOAL_TOL,
    duration_rel_tol: float = DEFAULT_DURATION_REL_TOL,
) -> DemoFitReport:
    """Check every demonstration against the task's skill before it is imitated.

    Parameters
    ----------
    task : Task
        Reads ``task.name``, ``task.skill`` (name, start, goal, duration) and
        ``task.promp`` (n_basis, prior_std).
    demos : sequence of Demonstration
        Each ``q`` shape (n_samples, 6), rad, in JOINT_NAMES order; ``t`` shape (n_samples,).
        Joint values are compared as they are, not modulo 2 pi: a UR joint at q + 2 pi is
        another turn of the joint, and the controller would drive it there.
    start_tol, goal_tol : float
        rad: the largest joint difference of a demo's first (last) sample to
        ``skill.start`` (``skill.goal``).
    duration_rel_tol : float
        The largest |duration - skill.duration| / skill.duration, the duration being the
        demo's last time stamp minus its first.

    Returns
    -------
    DemoFitReport
        Errors: fewer than MIN_DEMOS demos, a start, goal or duration out of tolerance.
        Warning: fewer than RECOMMENDED_DEMOS demos.

    Raises
    ------
    ValueError
        A tolerance that is not a positive number, or a demo without samples or with
        NaN or inf (demo_io.check_demo refuses those before they get here).
    """
    start_tol = _tolerance(start_tol, "start_tol")
    goal_tol = _tolerance(goal_tol, "goal_tol")
    duration_rel_tol = _tolerance(duration_rel_tol, "duration_rel_tol")
    demos = list(demos)
    skill = task.skill
    start = np.asarray(skill.start, dtype=float)
    goal = np.asarray(skill.goal, dtype=float)

    problems, warnings = _count_problems(len(demos), task)
    for i, demo in enumerate(demos):
        q = np.asarray(demo.q, dtype=float)
        t = np.asarray(demo.t, dtype=float)
        name = demo.source or "(unnamed)"
        if q.shape[0] == 0:
            raise ValueError(f"demo {i} ({name!r}) has no samples, expected a recorded trajectory")
        if q.shape[1:] != start.shape:
            raise ValueError(f"demo {i} ({name!r}) has q of shape {q.shape}, expected (n_samples, {start.shape[0]})")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise ValueError(f"demo {i} ({name!r}) has NaN or inf samples, expected finite values")
        for problem in (_pose_problem("start", i, demo, q[0], start, start_tol),
                        _pose_problem("goal", i, demo, q[-1], goal, goal_tol)):
            if problem is not None:
                problems.append(problem)
        duration = float(t[-1] - t[0])
        if abs(duration - skill.duration) > duration_rel_tol * skill.duration:
            factor = duration / skill.duration
            detail = (
                f"the ProMP would play it at {factor:.2f}x its recorded speed; trim the still time before and "
                f"after the motion, or record it in about {skill.duration:g} s"
            )
            problems.append(FitProblem("duration", i, demo.source, duration, float(skill.duration),
                                       duration_rel_tol, detail=detail))
    return DemoFitReport(task.name, skill.name, len(demos), tuple(problems), tuple(warnings))


def require_demos_fit(
    task: Task,
    demos: Sequence[Demonstration],
    accept: bool = False,
    *,
    start_tol: float = DEFAULT_START_TOL,
    goal_tol: float = DEFAULT_GOAL_TOL,
    duration_rel_tol: float = DEFAULT_DURATION_REL_TOL,
) -> DemoFitReport:
    """:func:`check_demos_fit`, raising when the demonstrations do not fit.

    Parameters
    ----------
    task, demos, start_tol, goal_tol, duration_rel_tol : see check_demos_fit.
    accept : bool
        ``--accept-demos``: return the report despite start, goal and duration problems
        (the caller prints ``report.messages()`` as warnings). Fewer than MIN_DEMOS
        demonstrations are refused even so: with none there is nothing to imitate, and
        with one the ProMP has no covariance of the demos at all.

    Returns
    -------
    DemoFitReport
        Its ``warnings`` (and, accepted, its ``problems``) are for the caller to print.

    Raises
    ------
    DemoFitError
        There are problems and ``accept`` is false, or there are fewer than MIN_DEMOS demos.
    """
    report = check_demos_fit(task, demos, start_tol=start_tol, goal_tol=goal_tol, duration_rel_tol=duration_rel_tol)
    if report.problems and not (accept and report.acceptable):
        raise DemoFitError(report)
    return report
