"""The arms a skill must work on: a task's ``[uncertainty]`` table and the ensembles drawn from it.

A real UR differs from its execution profile (skillbus.robot.profiles) in its servo lag,
its payload, its friction and how much of it the controller compensates. A task declares
a range for each parameter that matters; an *ensemble* is M arms drawn from those ranges
with a seed, each a complete :class:`~skillbus.robot.profiles.SimConfig`. Nothing is random
at roll-out time: the same table and seed give the same arms, bit for bit, in every
process (the draw is PCG64's integer stream turned into doubles, then ``lo + (hi - lo) * u``,
exact IEEE arithmetic everywhere).

    [uncertainty]
    arms = 8                            # M
    seed = 0                            # the draw
    objective = "cvar"                  # "mean", "cvar" (mean of the worst alpha share) or "worst"
    alpha = 0.25                        # cvar's share of the arms
    correction = "minimax"              # ILC's target over the arms: "mean" or "minimax"
    corners = true                      # the corners of the ranges join the M arms (at most 64)
    servo_lag = [-3.0, 3.0]             # ms added to the profile's servoj lag
    command_delay_cycles = [1, 2]       # an integer range
    payload_mass = [0.0, 2.0]           # kg
    payload_com_z = [0.0, 0.1]          # m, along the flange's z
    friction_scale = [0.5, 2.0]         # x the profile's viscous and Coulomb friction
    friction_compensation = [0.8, 1.0]
    servo_lookahead_time = [0.03, 0.05] # s, within servoj's range
    servo_gain = [1000, 2000]           # within servoj's range
    servo_bandwidth = [20, 30]          # Hz
    tracking_lag = [-0.3, 1.5]          # ms added to the profile's target-to-actual lag
    payload_declared_error = [-0.2, 0.2] # kg: the payload set on the controller minus the real one

Every range is ``[low, high]`` with ``low <= high``, drawn uniformly (an integer range:
each integer equally likely). ``servo_lag`` acts through the look-ahead filter's time
constant (``servo_lag_per_lookahead``), the part of the lag no public data pins down;
``friction_scale`` multiplies both friction vectors. ``tracking_lag`` is added to the
profile's lag of the joint loop behind the controller's target (real UR5s: 0.5-2 ms,
docs/calibration.md). Without ``payload_declared_error`` every arm's controller declares the
profile's payload, whatever the arm carries (a payload set once and never changed); with it,
each arm's controller declares the arm's own payload plus that error (the payload set on the
robot, as UR's manual requires, to within what a user knows of it). A parameter not listed
keeps the profile's value on every arm. Only the UR profiles have these parameters.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from skillbus.robot.profiles import GAIN_RANGE, LOOKAHEAD_RANGE, SimConfig

__all__ = ["OBJECTIVES", "CORRECTIONS", "PARAMETERS", "Uncertainty", "parse_uncertainty"]

#: How a candidate's arms make one cost.
OBJECTIVES = ("mean", "cvar", "worst")
#: What ILC corrects for over the arms: their mean error, or the middle of their range
#: (which minimises the largest error of a common shift).
CORRECTIONS = ("mean", "minimax")
#: The uncertain parameters, in the order of the draw's columns (a fixed order: adding a
#: parameter to a table never changes another's draw).
PARAMETERS = ("servo_lag", "command_delay_cycles", "payload_mass", "payload_com_z", "friction_scale",
              "friction_compensation", "servo_lookahead_time", "servo_gain", "servo_bandwidth",
              "tracking_lag", "payload_declared_error")
#: How many of PARAMETERS the draw's first block of columns holds; the later ones are drawn
#: after it from the same stream, so that every table of the first ones keeps its arms.
_FIRST_BLOCK = 9
_INTEGER = frozenset({"command_delay_cycles"})
_UNITS = {"servo_lag": "ms", "command_delay_cycles": "cycles", "payload_mass": "kg", "payload_com_z": "m",
          "friction_scale": "x", "friction_compensation": "", "servo_lookahead_time": "s", "servo_gain": "",
          "servo_bandwidth": "Hz", "tracking_lag": "ms", "payload_declared_error": "kg"}
#: Absolute bounds of each parameter's range (a range outside them is refused).
_BOUNDS = {
    "servo_lag": (-30.0, 100.0),
    "command_delay_cycles": (0, 100),
    "payload_mass": (0.0, 10.0),
    "payload_com_z": (-0.5, 0.5),
    "friction_scale": (0.0, 10.0),
    "friction_compensation": (0.0, 1.0),
    "servo_lookahead_time": LOOKAHEAD_RANGE,
    "servo_gain": GAIN_RANGE,
    "servo_bandwidth": (1e-3, math.inf),
    "tracking_lag": (-100.0, 100.0),
    "payload_declared_error": (-10.0, 10.0),
}
MAX_ARMS = 64
_KEYS = frozenset({"arms", "seed", "objective", "alpha", "correction", "corners", *PARAMETERS})


def valid_range(name: str) -> tuple[float, float]:
    """The bounds a range of parameter ``name`` must lie within (in the table's units)."""
    return _BOUNDS[name]


@dataclass(frozen=True)
class Uncertainty:
    """A validated ``[uncertainty]`` table (the module docstring).

    Attributes
    ----------
    arms : int
        M, the ensemble's size (1 to 64).
    seed : int
        Seeds the draw of the ensemble.
    objective : str
        One of OBJECTIVES.
    alpha : float
        ``cvar``: the share of the worst arms averaged, in (0, 1].
    correction : str
        One of CORRECTIONS.
    ranges : tuple of (name, low, high)
        The uncertain parameters, in PARAMETERS order.
    corners : bool
        The ensemble is the M drawn arms followed by the corners of the ranges (every
        low/high combination of the parameters whose range is not a point): a worst-case
        objective then sees the extremes, which a few random arms rarely reach.
    """

    arms: int = 8
    seed: int = 0
    objective: str = "mean"
    alpha: float = 0.25
    correction: str = "mean"
    ranges: tuple[tuple[str, float, float], ...] = ()
    corners: bool = False

    @property
    def n_corners(self) -> int:
        """How many corners the ranges have (the ensemble holds them when ``corners``)."""
        return 2 ** sum(hi > lo for _, lo, hi in self.ranges)

    @property
    def size(self) -> int:
        """The ensemble's number of arms: M, plus the corners when they join it."""
        return self.arms + (self.n_corners if self.corners else 0)

    @property
    def worst_share(self) -> int:
        """How many of the ensemble's arms the objective averages: all, ceil(alpha n), or one."""
        if self.objective == "mean":
            return self.size
        if self.objective == "worst":
            return 1
        return max(1, math.ceil(self.alpha * self.size - 1e-12))

    def ensemble(self, nominal: SimConfig) -> tuple[SimConfig, ...]:
        """The arms a candidate is rolled out on: the M drawn, then the corners if they join."""
        return self.draw(nominal) + (self.corners_of(nominal) if self.corners else ())

    def to_dict(self) -> dict[str, Any]:
        """The table as plain data (the task digest covers it)."""
        out: dict[str, Any] = {"arms": self.arms, "seed": self.seed, "objective": self.objective,
                               "correction": self.correction}
        if self.objective == "cvar":
            out["alpha"] = self.alpha
        if self.corners:  # only when set: a table without it keeps its digest
            out["corners"] = True
        for name, lo, hi in self.ranges:
            out[name] = [int(lo), int(hi)] if name in _INTEGER else [lo, hi]
        return out

    # ------------------------------------------------------------------ ensembles
    def draw(self, nominal: SimConfig, arms: int | None = None, seed: int | None = None) -> tuple[SimConfig, ...]:
        """``arms`` arms (default M) drawn with ``seed`` (default the table's) around ``nominal``."""
        n = self.arms if arms is None else arms
        rng = np.random.Generator(np.random.PCG64(self.seed if seed is None else seed))
        u = rng.random((n, _FIRST_BLOCK))
        if any(PARAMETERS.index(name) >= _FIRST_BLOCK for name, _, _ in self.ranges):
            u = np.hstack([u, rng.random((n, len(PARAMETERS) - _FIRST_BLOCK))])
        column = {name: i for i, name in enumerate(PARAMETERS)}
        out = []
        for row in u:
            values: dict[str, float] = {}
            for name, lo, hi in self.ranges:
                x = float(row[column[name]])
                if name in _INTEGER:
                    values[name] = int(lo) + min(int(x * (int(hi) - int(lo) + 1)), int(hi) - int(lo))
                else:
                    values[name] = lo + (hi - lo) * x
            out.append(arm(nominal, values))
        return tuple(out)

    def corners_of(self, nominal: SimConfig, limit: int = 64) -> tuple[SimConfig, ...]:
        """The arms at the corners of the ranges (every low/high combination), at most
        ``limit`` of them (the first parameters' corners when there are more)."""
        wide = [(name, lo, hi) for name, lo, hi in self.ranges if hi > lo]
        while wide and 2 ** len(wide) > limit:
            wide = wide[:-1]
        out = []
        for combo in itertools.product(*[(lo, hi) for _, lo, hi in wide]):
            out.append(arm(nominal, {name: v for (name, _, _), v in zip(wide, combo, strict=True)}))
        return tuple(out)

    def describe(self, nominal: SimConfig) -> list[str]:
        """Lines for `skillbus check`: the objective, then each range beside the nominal value."""
        share = {"mean": "the mean over all arms", "worst": "the worst arm",
                 "cvar": f"the mean of the worst {self.worst_share} (alpha {self.alpha:g})"}[self.objective]
        corners = f" and the {self.n_corners} corners" if self.corners else ""
        lines = [f"ensemble: {self.arms} arms drawn with seed {self.seed}{corners}; cost: {share}; "
                 f"ILC corrects for the {self.correction} error"]
        drawn = self.draw(nominal)
        for name, lo, hi in self.ranges:
            values = [arm_value(a, nominal, name) for a in drawn]
            lines.append(f"  {name:22s} [{lo:g}, {hi:g}] {_UNITS[name]}".rstrip()
                         + f"; drawn {min(values):.4g} to {max(values):.4g}; nominal {nominal_value(nominal, name)}")
        lags = [1e3 * a.servo_lag for a in drawn]
        lines.append(f"  the arms' servo lag: {min(lags):.2f} to {max(lags):.2f} ms "
                     f"(nominal {1e3 * nominal.servo_lag:.2f} ms)")
        return lines


def arm_value(sim: SimConfig, nominal: SimConfig, name: str) -> float:
    """Uncertain parameter ``name`` of the arm ``sim`` drawn around ``nominal`` (in its table's units)."""
    if name == "servo_lag":
        return 1e3 * (sim.servo_lag - nominal.servo_lag)
    if name == "payload_com_z":
        return sim.payload_com[2]
    if name == "tracking_lag":
        return 1e3 * (sim.tracking_lag - nominal.tracking_lag)
    if name == "payload_declared_error":
        return sim.payload_declared_mass - sim.payload_mass
    if name == "friction_scale":
        i = int(np.argmax(nominal.viscous_friction))
        return sim.viscous_friction[i] / nominal.viscous_friction[i] if nominal.viscous_friction[i] else 1.0
    return float(getattr(sim, name))


def nominal_value(nominal: SimConfig, name: str) -> str:
    """The profile's own value of uncertain parameter ``name``, for display."""
    if name == "servo_lag":
        return f"lag {1e3 * nominal.servo_lag:.2f} ms"
    if name == "payload_com_z":
        return f"{nominal.payload_com[2]:g} m"
    if name == "tracking_lag":
        return f"lag {1e3 * nominal.tracking_lag:.2f} ms"
    if name == "payload_declared_error":
        return f"{nominal.payload_declared_mass - nominal.payload_mass:g} kg"
    if name == "friction_scale":
        return "1x"
    return f"{getattr(nominal, name):g}"


def arm(nominal: SimConfig, values: dict[str, float]) -> SimConfig:
    """``nominal`` with the uncertain parameters ``values`` applied (names of PARAMETERS)."""
    changes: dict[str, Any] = {}
    for name, v in values.items():
        if name == "servo_lag":
            lookahead = values.get("servo_lookahead_time", nominal.servo_lookahead_time)
            changes["servo_lag_per_lookahead"] = nominal.servo_lag_per_lookahead + (v * 1e-3) / lookahead
        elif name == "payload_com_z":
            x, y, _ = nominal.payload_com
            changes["payload_com"] = (x, y, v)
        elif name == "tracking_lag":
            changes["tracking_lag"] = nominal.tracking_lag + v * 1e-3
        elif name == "payload_declared_error":
            mass = values.get("payload_mass", nominal.payload_mass)
            changes["payload_declared_mass"] = max(0.0, mass + v)  # no controller takes a negative mass
        elif name == "friction_scale":
            changes["viscous_friction"] = tuple(f * v for f in nominal.viscous_friction)
            changes["coulomb_friction"] = tuple(f * v for f in nominal.coulomb_friction)
        else:
            changes[name] = int(v) if name in _INTEGER else v
    return dataclasses.replace(nominal, **changes)


def _range(value: Any, name: str) -> tuple[float, float]:
    if not (isinstance(value, list) and len(value) == 2):
        raise ValueError(f"uncertainty.{name} is {value!r}, expected a range [low, high]")
    integer = name in _INTEGER
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"uncertainty.{name} is {value!r}, expected two finite numbers")
        if integer and not (isinstance(v, int) or float(v).is_integer()):
            raise ValueError(f"uncertainty.{name} is {value!r}, expected two integers (a number of cycles)")
    lo, hi = (int(v) for v in value) if integer else (float(v) for v in value)
    if lo > hi:
        raise ValueError(f"uncertainty.{name} is [{lo:g}, {hi:g}]: an empty range, expected low <= high")
    blo, bhi = _BOUNDS[name]
    if lo < blo or hi > bhi:
        what = "servoj's range" if name in ("servo_lookahead_time", "servo_gain") else "the valid range"
        raise ValueError(f"uncertainty.{name} is [{lo:g}, {hi:g}], outside {what} [{blo:g}, {bhi:g}]"
                         + (" (a mass is >= 0)" if name == "payload_mass" else "")
                         + (" (a scale of the friction is >= 0)" if name == "friction_scale" else ""))
    return lo, hi


def parse_uncertainty(table: Any, nominal: SimConfig) -> Uncertainty:
    """The ``[uncertainty]`` table, validated against the task's ``[sim]`` (``nominal``).

    Raises ValueError whose message names the key, what it was and what was expected:
    unknown keys, empty or inverted ranges, ranges outside servoj's or the profile's
    valid values, and any arm of the corners that the profile refuses.
    """
    if not isinstance(table, dict):
        raise ValueError(f"uncertainty is {table!r}, expected a table")
    unknown = sorted(set(table) - _KEYS)
    if unknown:
        raise ValueError(f"unknown key 'uncertainty.{unknown[0]}', expected one of: {', '.join(sorted(_KEYS))}")
    if not nominal.is_ur:
        raise ValueError("uncertainty applies to the UR profiles (ur5-cb3, ur5e), not to profile 'ideal': "
                         "its arm has none of these parameters")

    def integer(key: str, default: int, lo: int, hi: int) -> int:
        v = table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ValueError(f"uncertainty.{key} is {v!r}, expected an integer in [{lo}, {hi}]")
        return v

    arms = integer("arms", 8, 1, MAX_ARMS)
    seed = integer("seed", 0, 0, 2**63 - 1)
    objective = table.get("objective", "mean")
    if objective not in OBJECTIVES:
        raise ValueError(f"uncertainty.objective is {objective!r}, expected one of: {', '.join(OBJECTIVES)}")
    alpha = table.get("alpha", 0.25)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha <= 1:
        raise ValueError(f"uncertainty.alpha is {alpha!r}, expected a share in (0, 1]")
    if "alpha" in table and objective != "cvar":
        raise ValueError(f"uncertainty.alpha applies to objective 'cvar', not to {objective!r}")
    correction = table.get("correction", "mean" if objective == "mean" else "minimax")
    if correction not in CORRECTIONS:
        raise ValueError(f"uncertainty.correction is {correction!r}, expected one of: {', '.join(CORRECTIONS)}")
    ranges = tuple((name, *_range(table[name], name)) for name in PARAMETERS if name in table)
    if not ranges:
        raise ValueError(f"uncertainty declares no parameter, expected at least one of: {', '.join(PARAMETERS)}")
    corners = table.get("corners", False)
    if not isinstance(corners, bool):
        raise ValueError(f"uncertainty.corners is {corners!r}, expected true or false")
    result = Uncertainty(arms, seed, objective, float(alpha), correction, ranges, corners)
    if result.size > MAX_ARMS:
        raise ValueError(f"uncertainty: {arms} arms and {result.n_corners} corners make {result.size} arms, more "
                         f"than {MAX_ARMS}; expected fewer arms or fewer uncertain parameters")
    # Every arm the ranges can give must be one the profile accepts (a lag that would need
    # a negative filter, a bandwidth over the physics rate / 10, ...): the corners bound them.
    lows = {name: lo for name, lo, _ in ranges}
    highs = {name: hi for name, _, hi in ranges}
    for values in (lows, highs):
        try:
            arm(nominal, values)
        except ValueError as exc:
            raise ValueError(f"uncertainty: an arm at the {'low' if values is lows else 'high'} ends of the ranges "
                             f"is not a valid arm: {exc}") from None
    return result
