"""Demonstrations: the data type, the names every shape of demo data shares, and a
seeded generator of kinesthetic-like demos.

:data:`UNITS` and :data:`RAW_FORMATS` are defined here, once, for every module that
names them (skillbus.demos.raw's RawDemo, skillbus.bus.demo_messages' DemoItem, the CLIs): this
module imports numpy and nothing heavier, so the wire messages can import it.

A person guiding the UR5 by hand from one pose to another produces trajectories with
the same start, goal and duration and the same general trend, but each with its own
detour and its own timing. The generator models that as:

1. a minimum-jerk profile from start to goal (the classic model of a human point-to-point
   movement, Flash & Hogan 1985),
2. evaluated on a randomly warped phase u(s) = s + c sin(2 pi s) / (2 pi), |c| < 0.2,
   (speeding up or slowing down mid-way, same start and end time),
3. plus a smooth per-joint detour sin(pi s) * sum_k a_k sin(k pi s), k = 1..3,
   a_k ~ N(0, (variation / k)^2), which leaves the start and goal and their zero
   velocities untouched,
4. executed on the simulated UR5 and sampled at 125 Hz like a UR controller's RTDE
   recording, so a demonstration is what a robot did, not a formula.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from skillbus.robot.model import N_JOINTS

if TYPE_CHECKING:  # the simulator (PyBullet) is imported only to simulate
    from skillbus.robot.sim import UR5Sim

__all__ = ["Demonstration", "simulate_demos", "DEMO_RATE", "UNITS", "RAW_FORMATS"]

#: Sampling rate of a UR controller's joint-state recording (CB3 RTDE), Hz.
DEMO_RATE = 125.0
#: Units of recorded joint positions (RawDemo.units, DemoItem.units).
UNITS = ("rad", "deg")
#: Where a recorded demonstration came from (RawDemo.fmt, DemoItem.fmt, Demonstration.meta["fmt"]).
RAW_FORMATS = ("ur_rtde", "csv", "json", "npz", "stream", "simulated", "rosbag", "ros2")


@dataclass(frozen=True)
class Demonstration:
    """One recorded joint trajectory.

    Attributes
    ----------
    t : array, shape (n_samples,)
        Sample times in seconds from the first sample.
    q : array, shape (n_samples, 6)
        Joint positions in radians, in skillbus.robot.sim.JOINT_NAMES order.
    source : str
        Where it came from (file name, stream key, "simulated").
    meta : dict
        Free-form provenance (seed, index, ...).
    """

    t: np.ndarray
    q: np.ndarray
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=float)
        q = np.array(self.q, dtype=float)
        if t.ndim != 1 or q.shape != (t.shape[0], N_JOINTS):
            raise ValueError(f"demonstration has t {t.shape} and q {q.shape}, expected (n,) and (n, {N_JOINTS})")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def demo_plan(
    start: np.ndarray, goal: np.ndarray, duration: float, variation: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The intended (hand-guided) motion of one demonstration at 125 Hz.

    Returns
    -------
    t : array, shape (n_samples,)
    q, qd : arrays, shape (n_samples, 6)
    """
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    n = int(round(duration * DEMO_RATE)) + 1
    t = np.arange(n) / DEMO_RATE
    s = t / duration
    c = rng.uniform(-0.2, 0.2)
    u = s + c * np.sin(2 * np.pi * s) / (2 * np.pi)
    k = np.arange(1, 4)
    a = rng.standard_normal((N_JOINTS, 3)) * (variation / k)[None, :]
    detour = np.sin(np.pi * s)[:, None] * (np.sin(np.pi * np.outer(s, k)) @ a.T)
    q = start + _min_jerk(u)[:, None] * (goal - start) + detour
    qd = np.gradient(q, 1.0 / DEMO_RATE, axis=0)
    return t, q, qd


def simulate_demos(
    start,
    goal,
    duration: float,
    n_demos: int,
    rng: np.random.Generator,
    variation: float = 0.08,
    sim: UR5Sim | None = None,
) -> list[Demonstration]:
    """Simulated kinesthetic demonstrations of one skill.

    Parameters
    ----------
    start, goal : array-like, shape (6,)
        Joint positions (rad) every demonstration starts and ends at.
    duration : float
        Seconds.
    n_demos : int
    rng : numpy.random.Generator
    variation : float
        Scale (rad) of the detours between demonstrations.
    sim : UR5Sim, optional
        A simulator at 125 Hz control rate; one is created (and closed) if not given.

    Returns
    -------
    list of Demonstration, each sampled at 125 Hz, ``meta`` holding its index.
    """
    from skillbus.robot.sim import SimConfig, UR5Sim

    own = sim is None
    sim = sim or UR5Sim(SimConfig(control_rate=DEMO_RATE))
    if sim.config.control_rate != DEMO_RATE:
        raise ValueError(f"simulator runs at {sim.config.control_rate} Hz, expected {DEMO_RATE} Hz")
    try:
        demos = []
        for i in range(n_demos):
            t, q, qd = demo_plan(start, goal, duration, variation, rng)
            executed = sim.execute(q, qd, np.asarray(start, dtype=float))
            demos.append(Demonstration(t=executed.t, q=executed.q, source="simulated", meta={"index": i}))
        return demos
    finally:
        if own:
            sim.close()
