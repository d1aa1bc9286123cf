"""The profile's parameters from a recording: servoj's look-ahead ratio and the joint loop's arm.

Two fits (docs/calibration.md, "skillbus calibrate"):

1. :func:`servo_ratio`: the servo lag measured on the recording (skillbus.calib.lag)
   becomes the profile's ``servo_lag_per_lookahead``. The profile's lag on a ramp is
   ``command_delay_cycles * dt + servo_lookahead_time * servo_lag_per_lookahead +
   1 / servo_gain`` (SimConfig.servo_lag), but the least-squares lag of a smooth motion
   through servoj's two filters is a little shorter than their ramp lag. So the ratio is
   the one whose model (skillbus.robot.sim.servo_target, fed with the recorded command)
   shows, by the same method on the same command, the lag measured on the arm; the
   recording's look-ahead, gain and delay are given (the profile's by default).
2. :func:`fit_tracking`: the arm behind the joint loop (payload mass, a scale on the
   profile's viscous and Coulomb friction, the friction compensation, the tracking lag:
   how late the loop follows the controller's target), by bounded least
   squares (scipy.optimize.least_squares) of the profile's joint loop, fed with the
   recorded controller target (UR5Sim.track_target), against the recorded actual
   positions. Each evaluation is one PyBullet run per recording; the standard errors
   come from the Jacobian at the solution, s^2 (J^T J)^-1, s^2 the residuals' variance,
   widened when the residuals are correlated in time (fewer independent samples).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from skillbus.calib.lag import signal_lag
from skillbus.calib.recording import CalibrationError
from skillbus.robot.profiles import SimConfig

__all__ = [
    "SERVO_SEARCH",
    "SEARCH_UNIT",
    "TRACK_SEARCH",
    "PARAMETERS",
    "DEFAULT_FIT",
    "WARMUP",
    "MIN_PAYLOAD",
    "TrackingFit",
    "on_grid",
    "servo_ratio",
    "model_target",
    "fit_tracking",
    "residual_stats",
]

#: s: shifts searched for a command -> target or command -> actual lag.
SERVO_SEARCH = (-0.01, 0.2)
#: s: shifts searched for a target -> actual lag.
TRACK_SEARCH = (-0.02, 0.05)
#: The arm's parameters the joint-loop fit can estimate, with their bounds.
PARAMETERS: dict[str, tuple[float, float]] = {
    "payload_mass": (0.0, 10.0),  # kg, SimConfig's range
    "friction_scale": (0.05, 10.0),  # x the profile's viscous and Coulomb friction
    "friction_compensation": (0.0, 1.0),
    "tracking_lag": (0.0, 5e-3),  # s the joint loop follows the target late (the profiles': 0.4 ms)
}
#: The unit the search sees each parameter in, in the parameter's own (SI) units: the
#: tracking lag in ms, so that its finite-difference step and scale are those of the others.
SEARCH_UNIT: dict[str, float] = {"tracking_lag": 1e-3}
#: What ``skillbus calibrate`` fits by default: the friction's scale and its compensation
#: move the tracking the same way (only scale * (1 - compensation) shows), so one of them.
#: The tracking lag is told apart from the compensation by a motion of several joints
#: (correlated about +0.7 on the generated recording, whose six joints move: each joint's
#: friction lags it by its own friction over its own stiffness, the lag every joint alike),
#: less so by one joint alone (+0.98 on the base alone: the note says so).
DEFAULT_FIT = ("payload_mass", "friction_compensation", "tracking_lag")
#: s: the start of each recording left out of the residuals (the replay starts at rest).
WARMUP = 0.25
#: kg: the least payload the simulator takes (PyBullet takes a link of mass 0 for a fixed one).
MIN_PAYLOAD = 1e-3


def on_grid(t: np.ndarray, values: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``values`` (n, 6) sampled at ``t`` (n,), linearly interpolated on a grid of step ``dt`` from t[0]."""
    grid = t[0] + np.arange(int(math.floor((t[-1] - t[0]) / dt + 1e-9)) + 1) * dt
    return grid, np.stack([np.interp(grid, t, values[:, j]) for j in range(values.shape[1])], axis=1)


def model_target(command: np.ndarray, start: np.ndarray, config: SimConfig, ratio: float) -> np.ndarray:
    """The profile's servoj target for ``command`` (n, 6) at the control rate, with look-ahead ratio ``ratio``."""
    from skillbus.robot.sim import servo_target

    return servo_target(command, start, replace(config, servo_lag_per_lookahead=ratio))


def servo_ratio(lag: float, command: np.ndarray, start: np.ndarray, config: SimConfig) -> tuple[float, float]:
    """The look-ahead ratio whose servoj model lags ``lag`` (s) behind ``command``, and d lag / d ratio.

    Parameters
    ----------
    lag : float
        The command -> target lag measured on the arm (s).
    command : array, shape (n, 6)
        The recorded command at the profile's control rate; row 0 is the state before the motion.
    start : array, shape (6,)
    config : SimConfig
        The profile with the recording's look-ahead, gain and delay.

    Raises
    ------
    CalibrationError
        The lag is shorter than the delay and the gain alone give (no look-ahead filter
        left), or longer than a ratio within the search range gives.
    """
    from scipy.optimize import brentq

    dt = config.control_dt
    t = np.arange(command.shape[0]) * dt

    def model_lag(ratio: float) -> float:
        return signal_lag(t, command, t, model_target(command, start, config, ratio), SERVO_SEARCH,
                          "model's command -> target")

    floor = model_lag(0.0)
    settings = (f"command_delay_cycles {config.command_delay_cycles}, servo_gain {config.servo_gain:g}, "
                f"servo_lookahead_time {config.servo_lookahead_time:g} s")
    if lag < floor:
        raise CalibrationError(
            f"the servo lag {1e3 * lag:.2f} ms is shorter than the delay and the gain alone give ({1e3 * floor:.2f} "
            f"ms at {settings}): expected the recording's own servoj settings (--delay-cycles, --gain, --lookahead)")
    top = 0.9 * SERVO_SEARCH[1] / config.servo_lookahead_time
    ceiling = model_lag(top)
    if lag > ceiling:
        raise CalibrationError(f"the servo lag {1e3 * lag:.2f} ms is longer than the model gives at a look-ahead "
                               f"ratio of {top:.3g} ({1e3 * ceiling:.2f} ms at {settings})")
    ratio = float(brentq(lambda r: model_lag(r) - lag, 0.0, top, xtol=1e-6))
    step = max(1e-3, 0.02 * ratio)
    slope = (model_lag(ratio + step) - model_lag(max(0.0, ratio - step))) / (ratio + step - max(0.0, ratio - step))
    return ratio, float(slope)


@dataclass(frozen=True)
class TrackingFit:
    """The joint-loop fit.

    Attributes
    ----------
    names : tuple of str
        The parameters fitted (keys of PARAMETERS).
    values, se : tuple of float
        Their estimates and standard errors, in the parameters' own units (tracking_lag in s).
    correlation : array, shape (p, p)
    before, after : dict
        :func:`residual_stats` of the profile as given and as fitted.
    evaluations : int
        Joint-loop runs (each one PyBullet run per recording).
    executed : list of arrays (n_i, 6)
        The fitted joint loop's motion for each recording.
    """

    names: tuple[str, ...]
    values: tuple[float, ...]
    se: tuple[float, ...]
    correlation: np.ndarray
    before: dict
    after: dict
    evaluations: int
    executed: list

    def value(self, name: str) -> float:
        return self.values[self.names.index(name)]


def residual_stats(residuals: Sequence[np.ndarray]) -> dict:
    """RMS, p95 and max of |residual| (mrad), over all joints and per joint, of (n_i, 6) arrays in rad."""
    r = np.vstack(residuals) * 1e3
    a = np.abs(r)
    return {"rms_mrad": float(np.sqrt(np.mean(r**2))), "p95_mrad": float(np.percentile(a, 95)),
            "max_mrad": float(a.max()), "rms_per_joint_mrad": np.sqrt(np.mean(r**2, axis=0)).tolist(),
            "p95_per_joint_mrad": np.percentile(a, 95, axis=0).tolist(), "samples": int(r.shape[0])}


def _changes(config: SimConfig, names: Sequence[str], x: Sequence[float] | np.ndarray) -> dict:
    changes: dict = {}
    for name, v in zip(names, x, strict=True):
        if name == "payload_mass":
            changes["payload_mass"] = max(float(v), MIN_PAYLOAD)
        elif name == "friction_scale":
            changes["viscous_friction"] = tuple(float(v) * f for f in config.viscous_friction)
            changes["coulomb_friction"] = tuple(float(v) * f for f in config.coulomb_friction)
        else:
            changes[name] = float(v)
    return changes


def start_value(config: SimConfig, name: str) -> float:
    """Where the fit of ``name`` starts: the profile's value (a scale of 1)."""
    return 1.0 if name == "friction_scale" else float(getattr(config, name))


def fit_tracking(targets: Sequence[np.ndarray], actuals: Sequence[np.ndarray], config: SimConfig,
                 names: Sequence[str] = DEFAULT_FIT, initial: Sequence[float] | None = None) -> TrackingFit:
    """Fit the arm behind the profile's joint loop to recorded motions.

    Parameters
    ----------
    targets, actuals : sequences of arrays, shape (n_i, 6)
        Per recording, the controller's target and the arm's actual positions on the
        profile's control grid (rad); each recording starts at rest at targets[i][0].
    config : SimConfig
        The profile (a UR one) the parameters not fitted keep.
    names : sequence of str
        Keys of PARAMETERS.
    initial : sequence of float, optional
        Where the search starts, in the parameters' own units (default: the profile's
        values, :func:`start_value`). The search itself sees each in SEARCH_UNIT.

    Raises
    ------
    CalibrationError
        An unknown parameter, or a fit scipy cannot finish.
    """
    from scipy.optimize import least_squares

    from skillbus.robot.sim import UR5Sim

    names = tuple(names)
    unknown = [n for n in names if n not in PARAMETERS]
    if unknown or not names or len(set(names)) != len(names):
        raise CalibrationError(f"fit {', '.join(names) or '(nothing)'}: expected distinct names among "
                               f"{', '.join(PARAMETERS)}")
    skip = int(round(WARMUP * config.control_rate))
    base = config
    if base.payload_mass <= 0:  # adjust() changes the mass of a loaded payload link
        base = replace(base, payload_mass=1.0)
    counter = [0]
    # The search runs on x / unit (SEARCH_UNIT: the tracking lag in ms); values and errors are in SI.
    unit = np.array([SEARCH_UNIT.get(n, 1.0) for n in names])
    with UR5Sim(base) as sim:
        def run(x: np.ndarray) -> list[np.ndarray]:
            sim.adjust(**_changes(config, names, x * unit))
            counter[0] += 1
            return [sim.track_target(tgt).q for tgt in targets]

        def residual(x: np.ndarray) -> np.ndarray:
            return np.concatenate([(q - a)[skip:].ravel() for q, a in zip(run(x), actuals, strict=True)]) * 1e3  # mrad

        x0 = np.array([start_value(config, n) for n in names]) / unit
        before = residual_stats([(q - a)[skip:] for q, a in zip(run(x0), actuals, strict=True)])
        # The payload's floor is the simulator's least mass: below it the fit would see a flat cost.
        lower = np.array([fit_bounds(n)[0] for n in names]) / unit
        upper = np.array([fit_bounds(n)[1] for n in names]) / unit
        try:
            first = x0 if initial is None else np.asarray(initial, dtype=float) / unit
            result = least_squares(residual, np.clip(first, lower, upper), bounds=(lower, upper), method="trf",
                                   diff_step=1e-3, x_scale=np.maximum(np.abs(x0), 0.1), xtol=1e-6, ftol=1e-8,
                                   max_nfev=60)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise CalibrationError(f"the joint-loop fit failed ({exc})") from None
        executed = run(result.x)
    after = residual_stats([(q - a)[skip:] for q, a in zip(executed, actuals, strict=True)])
    jac = np.asarray(result.jac)
    m, p = jac.shape
    s2 = 2.0 * float(result.cost) / max(1, m - p) * 1e-6  # the residuals were in mrad, the values in search units
    jac = jac * 1e-3
    # A parameter at a bound, or one the recording does not move (a zero column: the payload
    # on a motion of the base alone), has no standard error (NaN); the others get theirs from
    # their own columns, so that one such parameter does not take the others' with it.
    free = [i for i, n in enumerate(names)
            if bound_reached(n, float(result.x[i] * unit[i])) is None and np.any(jac[:, i] != 0)]
    cov = np.full((p, p), np.nan)
    if free:
        sub = jac[:, free]
        try:
            cov[np.ix_(free, free)] = s2 * np.linalg.inv(sub.T @ sub)
        except np.linalg.LinAlgError:
            cov[np.ix_(free, free)] = np.inf
    # Residuals that are not white (a model error that drifts slowly, not only the
    # encoder's noise) carry fewer independent samples than they count: the errors grow
    # by sqrt(n / n_eff), n_eff = n (1 - rho) / (1 + rho) with rho their lag-1 autocorrelation.
    rho = _lag1_autocorrelation([(q - a)[skip:] for q, a in zip(executed, actuals, strict=True)])
    inflation = math.sqrt((1.0 + rho) / (1.0 - rho)) if rho > 0 else 1.0
    diagonal = np.diag(cov)
    se = np.where(np.isnan(diagonal), np.nan, np.sqrt(np.clip(np.nan_to_num(diagonal, nan=0.0), 0.0, None))) * inflation
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se) * inflation**2  # the covariance's own: the widening is in se alone
    after["lag1_autocorrelation"] = rho
    return TrackingFit(names=names, values=tuple(float(v) for v in result.x * unit),
                       se=tuple(float(v) for v in se * unit),
                       correlation=corr, before=before, after=after, evaluations=counter[0], executed=executed)


#: How close to a bound of the fit a value is on it, in the parameter's own (SI) units: the
#: bounded search stops near a bound, not on it (the tracking lag ended 1.5e-8 s above 0,
#: with a standard error of 0.74 s, on a real UR5's base-only log), and far below anything
#: a recording resolves (a payload of 0 kg is found to a few grams: 0.1 g is on the bound).
BOUND_TOLERANCE: dict[str, float] = {"payload_mass": 1e-4, "friction_scale": 1e-4, "friction_compensation": 1e-4,
                                     "tracking_lag": 1e-7}


def fit_bounds(name: str) -> tuple[float, float]:
    """The bounds the joint-loop fit searches ``name`` in, in its own (SI) units."""
    lower, upper = PARAMETERS[name]
    return (max(lower, MIN_PAYLOAD) if name == "payload_mass" else lower), upper


def bound_reached(name: str, value: float) -> float | None:
    """The bound of the fit ``value`` of ``name`` ended on (as :func:`fit_tracking` tells
    it: no standard error there), or None."""
    lower, upper = fit_bounds(name)
    tol = BOUND_TOLERANCE[name]
    if value - lower <= tol:
        return lower
    if upper - value <= tol:
        return upper
    return None


def _lag1_autocorrelation(residuals: Sequence[np.ndarray]) -> float:
    """The lag-1 autocorrelation of residual series (n_i, 6), pooled over recordings and joints, below 0.99."""
    num = den = 0.0
    for r in residuals:
        c = r - r.mean(axis=0)
        num += float(np.sum(c[1:] * c[:-1]))
        den += float(np.sum(c * c))
    return min(0.99, num / den) if den > 0 else 0.0
