"""``skillbus calibrate``: a UR profile's parameters and their uncertainty from recordings of the real arm.

    skillbus calibrate arm.csv --profile ur5-cb3 --out calibrated.toml --report calibrated.json

:func:`calibrate` takes recordings (skillbus.calib.recording) and a profile and estimates:

* ``servo_lag_per_lookahead``, when the recordings hold the streamed command: the lag of
  the controller's target (ur-rtde CSV) or of the arm (ros2 bag, less the joint loop's
  own lag) behind the command (skillbus.calib.lag), turned into the profile's ratio
  (skillbus.calib.fit.servo_ratio) at the recording's look-ahead, gain and delay;
* the arm behind the joint loop, by default ``payload_mass``, ``friction_compensation``
  (or ``friction_scale``) and ``tracking_lag``, fitted to the recorded motion
  (skillbus.calib.fit.fit_tracking); ``tracking_lag`` only from recordings with target_q
  (in a bag it cannot be told from the servo lag, and the profile's stands);
* the target -> actual lag of every recording that has target_q, and of the fitted model.

:meth:`Calibration.toml` writes a ``[sim]`` table and an ``[uncertainty]`` table for a
task file: each range is the estimate +- 2 standard errors, clipped to valid values;
the residuals are comments. :meth:`Calibration.report` is the whole result as JSON data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from skillbus.calib.fit import (
    DEFAULT_FIT,
    PARAMETERS,
    SERVO_SEARCH,
    TRACK_SEARCH,
    bound_reached,
    fit_tracking,
    model_target,
    on_grid,
    servo_ratio,
)
from skillbus.calib.lag import LagEstimate, estimate_lag, signal_lag
from skillbus.calib.recording import CalibrationError, Recording
from skillbus.robot.profiles import PROFILES, SimConfig, profile_defaults
from skillbus.task.uncertainty import valid_range

__all__ = ["Estimate", "Calibration", "calibrate", "UNCERTAINTY_DEFAULTS", "RANGE_SE"]

#: The ensemble settings the snippet starts the task with (the task's own choice).
UNCERTAINTY_DEFAULTS: dict[str, Any] = {"arms": 8, "seed": 0, "objective": "cvar", "alpha": 0.25}
#: A range is the estimate +- this many standard errors.
RANGE_SE = 2.0
#: Rounds of servo ratio and arm fit again, for recordings without target_q.
MAX_ROUNDS = 2


@dataclass(frozen=True)
class Estimate:
    """One estimated parameter.

    Attributes
    ----------
    name : str
        servo_lag_per_lookahead, payload_mass, friction_scale, friction_compensation or
        tracking_lag.
    value, se : float
        The estimate and its standard error, in the parameter's unit (tracking_lag in s).
    uncertainty : (float, float)
        The ``[uncertainty]`` range as the task file takes it: servo_lag in ms added to
        the [sim] lag, payload_mass in kg, friction_scale as a factor on the [sim]
        friction, friction_compensation as a fraction, tracking_lag in ms added to the
        [sim] tracking_lag (the estimate, which [sim] holds).
    unit : str
    """

    name: str
    value: float
    se: float
    uncertainty: tuple[float, float]
    unit: str

    def to_dict(self) -> dict:
        return {"value": self.value, "se": self.se, "uncertainty": list(self.uncertainty), "unit": self.unit}


@dataclass(frozen=True)
class Calibration:
    """What :func:`calibrate` found.

    Attributes
    ----------
    profile : str
    config : SimConfig
        The profile with the estimates (and the recording's servoj settings).
    estimates : dict of str -> Estimate
    recordings : list of dict
        Per recording: what it held and the lags measured on it.
    tracking : dict
        The joint-loop fit's residuals (before and after), correlations and evaluations.
    notes : list of str
    """

    profile: str
    config: SimConfig
    estimates: dict[str, Estimate]
    recordings: list[dict]
    tracking: dict
    notes: list[str] = field(default_factory=list)
    uncertainty: dict[str, Any] = field(default_factory=lambda: dict(UNCERTAINTY_DEFAULTS))

    # ----------------------------------------------------------------- output
    def toml(self) -> str:
        """The ``[sim]`` and ``[uncertainty]`` tables for a task file, with the residuals as comments."""
        defaults = SimConfig(**profile_defaults(self.profile))
        lines = [f"# skillbus calibrate: {len(self.recordings)} recording(s) on profile {self.profile}; each range is "
                 f"the estimate +- {RANGE_SE:g} standard errors"]
        for rec in self.recordings:
            lines.append(f"#   {rec['source']} ({rec['format']}, {rec['duration_s']:.1f} s at {rec['rate_hz']:.0f} Hz)")
        lines += ["[sim]", f'profile = "{self.profile}"']
        for key in ("servo_lookahead_time", "servo_gain", "command_delay_cycles"):
            value = getattr(self.config, key)
            if value != getattr(defaults, key):
                lines.append(f"{key} = {value!r}  # the recording's servoj setting")
        est = self.estimates
        if "servo_lag_per_lookahead" in est:
            e = est["servo_lag_per_lookahead"]
            lines.append(f"servo_lag_per_lookahead = {_num(e.value, e.se)}  # servo lag "
                         f"{1e3 * self.config.servo_lag:.2f} ms +- {1e3 * e.se * self.config.servo_lookahead_time:.2f}")
        if "payload_mass" in est:
            e = est["payload_mass"]
            lines.append(f"payload_mass = {_num(e.value, e.se)}  # kg {_pm(e.se)}")
        if "friction_scale" in est:
            e = est["friction_scale"]
            lines.append(f"viscous_friction = {_vector(self.config.viscous_friction)}  # x {_num(e.value, e.se)} "
                         "the profile's")
            lines.append(f"coulomb_friction = {_vector(self.config.coulomb_friction)}")
        if "friction_compensation" in est:
            e = est["friction_compensation"]
            lines.append(f"friction_compensation = {_num(e.value, e.se)}  # {_pm(e.se)}")
        if "tracking_lag" in est:
            e = est["tracking_lag"]
            lines.append(f"tracking_lag = {_num(e.value, e.se)}  # s: {1e3 * e.value:.3f} "
                         + (f"+- {_num(1e3 * e.se, 1e3 * e.se)} ms" if math.isfinite(e.se) else f"ms {_pm(e.se)}"))
        lines += ["", "[uncertainty]"]
        u = self.uncertainty
        lines += [f"arms = {u['arms']}", f"seed = {u['seed']}", f'objective = "{u["objective"]}"',
                  f"alpha = {u['alpha']!r}"]
        comments = {"servo_lag": "ms, added to the [sim] lag (through the look-ahead filter)",
                    "payload_mass": "kg, absolute", "friction_scale": "x the [sim] viscous and Coulomb friction",
                    "friction_compensation": "fraction of the friction compensated",
                    "tracking_lag": "ms, added to the [sim] tracking_lag (the arm's lag behind the target)"}
        for name, e in est.items():
            key = "servo_lag" if name == "servo_lag_per_lookahead" else name
            se = e.se * self.config.servo_lookahead_time * 1e3 if key == "servo_lag" else e.se
            if key == "tracking_lag":
                se = 1e3 * e.se
            if key == "friction_scale":
                se = e.se / e.value if e.value > 0 else math.inf
            lo, hi = (_num(v, se) for v in e.uncertainty)
            lines.append(f"{key} = [{lo}, {hi}]  # {comments[key]}")
        t = self.tracking
        if t:
            lines.append("# joint-loop residuals |model - actual_q| (mrad), profile as given -> fitted:")
            b, a = t["before"], t["after"]
            lines.append(f"#   RMS {b['rms_mrad']:.3f} -> {a['rms_mrad']:.3f}, p95 {b['p95_mrad']:.3f} -> "
                         f"{a['p95_mrad']:.3f}, max {b['max_mrad']:.3f} -> {a['max_mrad']:.3f}")
            lines.append("#   RMS per joint " + " ".join(f"{v:.3f}" for v in a["rms_per_joint_mrad"]) + "; p95 per joint "
                         + " ".join(f"{v:.3f}" for v in a["p95_per_joint_mrad"]))
        for rec in self.recordings:
            for key, label in (("command_to_target", "command -> target_q"), ("command_to_actual", "command -> actual_q"),
                               ("target_to_actual", "target_q -> actual_q")):
                if rec.get(key):
                    lines.append(f"# {label} lag {rec[key]['lag_ms']:.2f} +- {rec[key]['se_ms']:.2f} ms "
                                 f"({rec['source']})")
        if t.get("model_target_to_actual_ms") is not None:
            lines.append(f"# target_q -> actual_q lag of the fitted model {t['model_target_to_actual_ms']:.2f} ms")
        lines += [f"# note: {n}" for n in self.notes]
        return "\n".join(lines) + "\n"

    def report(self) -> dict:
        """The whole result as plain data (``--report``)."""
        return {"profile": self.profile, "estimates": {k: e.to_dict() for k, e in self.estimates.items()},
                "sim": self.config.to_dict(), "servo_lag_ms": 1e3 * self.config.servo_lag,
                "recordings": self.recordings, "tracking": self.tracking, "notes": self.notes,
                "uncertainty": self.uncertainty}


def _num(value: float, se: float) -> str:
    """``value`` with digits down to a tenth of ``se`` (at least 3 significant, at most 6 decimals)."""
    if not math.isfinite(value):
        return repr(value)
    decimals = max(0, min(6, 1 - int(math.floor(math.log10(se))))) if se > 0 and math.isfinite(se) else 6
    if value != 0:
        decimals = max(decimals, min(6, 2 - int(math.floor(math.log10(abs(value))))))
    return repr(round(value, decimals) + 0.0)  # + 0.0: no "-0.0"


def _pm(se: float) -> str:
    """'+- se' for a comment, or why there is none."""
    return f"+- {_num(se, se)}" if math.isfinite(se) else "(no standard error: see the notes)"


def _vector(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(round(v, 4)) for v in values) + "]"


def _profile(profile: str, lookahead: float | None, gain: float | None, delay_cycles: int | None) -> SimConfig:
    if profile not in PROFILES or profile == "ideal":
        raise CalibrationError(f"profile {profile!r}, expected a UR profile: "
                               f"{', '.join(p for p in PROFILES if p != 'ideal')}")
    values = profile_defaults(profile)
    for key, v in (("servo_lookahead_time", lookahead), ("servo_gain", gain), ("command_delay_cycles", delay_cycles)):
        if v is not None:
            values[key] = v
    try:
        return SimConfig(**values)
    except ValueError as exc:
        raise CalibrationError(f"the recording's servoj settings: {exc}") from None


def _lag(what: str, rec: Recording, t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray, y: np.ndarray,
         search: tuple[float, float]) -> LagEstimate:
    try:
        return estimate_lag(t_x, x, t_y, y, search, what)
    except CalibrationError as exc:
        raise CalibrationError(f"recording '{rec.source}': {exc}") from None


def calibrate(recordings: Sequence[Recording], profile: str = "ur5-cb3", lookahead: float | None = None,
              gain: float | None = None, delay_cycles: int | None = None,
              fit: Sequence[str] | None = DEFAULT_FIT) -> Calibration:
    """Estimate a UR profile's parameters from recordings of the real arm.

    Parameters
    ----------
    recordings : sequence of Recording
    profile : str
        "ur5-cb3" or "ur5e".
    lookahead, gain, delay_cycles : optional
        servoj's look-ahead time (s), gain and the command delay (cycles) the recordings
        were made with (default: the profile's).
    fit : sequence of str, or None
        The arm's parameters to fit to the tracking (keys of skillbus.calib.fit.PARAMETERS);
        None or empty: the servo lag only. ``tracking_lag`` is left out, with a note, when
        no recording holds target_q.

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationError
        A recording that cannot be used, or a fit that cannot be made from it.
    """
    if not recordings:
        raise CalibrationError("no recording given; expected at least one")
    config = _profile(profile, lookahead, gain, delay_cycles)
    dt = config.control_dt
    notes: list[str] = []
    reports: list[dict] = []
    ratios: list[tuple[float, float]] = []
    targets: list[np.ndarray] = []
    actuals: list[np.ndarray] = []
    # Recordings without target_q (bags): index -> (command, start, (index in ratios, command -> actual lag, its se)).
    pending: dict[int, tuple[np.ndarray, np.ndarray, tuple[int, float, float]]] = {}
    for rec in recordings:
        info = rec.describe()
        if abs(rec.rate - config.control_rate) > 0.01 * config.control_rate:
            notes.append(f"{rec.source} was recorded at {rec.rate:.1f} Hz and is resampled at the profile's "
                         f"{config.control_rate:g} Hz")
        grid, actual = on_grid(rec.t, rec.actual, dt)
        start = (rec.target if rec.target is not None else rec.actual)[0]
        command = None
        if rec.command is not None and rec.command_t is not None:  # held at its ends
            command = np.stack([np.interp(grid, rec.command_t, rec.command[:, j]) for j in range(6)], axis=1)
        if rec.target is not None:
            _, target = on_grid(rec.t, rec.target, dt)
            ta = _lag("target -> actual", rec, rec.t, rec.target, rec.t, rec.actual, TRACK_SEARCH)
            info["target_to_actual"] = ta.to_dict()
            targets.append(target)
            if rec.command is not None and rec.command_t is not None and command is not None:
                ct = _lag("command -> target", rec, rec.command_t, rec.command, rec.t, rec.target, SERVO_SEARCH)
                ca = _lag("command -> actual", rec, rec.command_t, rec.command, rec.t, rec.actual, SERVO_SEARCH)
                info["command_to_target"] = ct.to_dict()
                info["command_to_actual"] = ca.to_dict()
                ratio, slope = _ratio(rec, ct.lag, command, start, config)
                ratios.append((ratio, ct.se / slope))
                info["servo_lag_per_lookahead"] = ratio
        else:
            assert command is not None and rec.command is not None and rec.command_t is not None
            ca = _lag("command -> actual", rec, rec.command_t, rec.command, rec.t, rec.actual, SERVO_SEARCH)
            info["command_to_actual"] = ca.to_dict()
            # The arm lags the target too: take the profile's joint-loop lag off (its own run).
            nominal = model_target(command, start, config, config.servo_lag_per_lookahead)
            loop = _joint_loop_lag(config, nominal)
            info["model_target_to_actual_ms"] = 1e3 * loop
            ratio, slope = _ratio(rec, ca.lag - loop, command, start, config)
            pending[len(targets)] = (command, start, (len(ratios), ca.lag, ca.se))
            ratios.append((ratio, ca.se / slope))
            info["servo_lag_per_lookahead"] = ratio
            targets.append(nominal)
        actuals.append(actual)
        reports.append(info)

    fit = tuple(fit or ())
    if "tracking_lag" in fit and all(rec.target is None for rec in recordings):
        # The target of a bag is servoj's model: the arm's lag behind it and servoj's own lag
        # show only as their sum (command -> actual), which the servo lag takes.
        fit = tuple(n for n in fit if n != "tracking_lag")
        notes.append("no recording holds target_q: the arm's lag behind the controller's target (tracking_lag) and "
                     "servoj's lag show only as their sum, command -> actual; tracking_lag is not fitted and the "
                     f"profile's {1e3 * config.tracking_lag:.2f} ms stands (the servo lag takes the rest)")
    estimates: dict[str, Estimate] = {}
    if not ratios:
        notes.append("no recording holds the streamed command: servoj's lag (command -> target) cannot be estimated "
                     "from target_q and actual_q alone; the profile's servo_lag_per_lookahead stands")
    arm = config  # the profile's arm: the fit's parameters are relative to it
    result = None
    evaluations = rounds = 0
    # A bag's target is the servoj model's (its ratio from the command -> actual lag less
    # the joint loop's lag): after a fit of the arm, its joint loop's lag is measured again
    # and the ratio and the fit redone, until the ratio moves by less than a tenth of its error.
    for _ in range(1 + (MAX_ROUNDS if pending and fit else 0)):
        if ratios:
            arm = replace(arm, servo_lag_per_lookahead=_combine(ratios)[0])
        for i in pending:
            cmd, start, _ = pending[i]
            targets[i] = model_target(cmd, start, arm, arm.servo_lag_per_lookahead)
        if not fit:
            break
        result = fit_tracking(targets, actuals, arm, fit, initial=None if result is None else result.values)
        evaluations += result.evaluations
        rounds += 1
        moved = 0.0
        for i, (cmd, start, (k, lag, lag_se)) in pending.items():
            t = np.arange(targets[i].shape[0]) * dt
            loop = signal_lag(t, targets[i], t, result.executed[i], TRACK_SEARCH, "model's target -> actual")
            new_ratio, slope = _ratio(recordings[i], lag - loop, cmd, start, arm)
            moved = max(moved, abs(new_ratio - ratios[k][0]) / max(ratios[k][1], 1e-9))
            ratios[k] = (new_ratio, lag_se / slope)
            reports[i]["model_target_to_actual_ms"] = 1e3 * loop
            reports[i]["servo_lag_per_lookahead"] = new_ratio
        if moved < 0.1:
            break
    config = arm
    if ratios:
        ratio, ratio_se = _combine(ratios)  # the last round's (within a tenth of an error of the fit's)
        config = replace(config, servo_lag_per_lookahead=ratio)
        lag_se_ms = 1e3 * ratio_se * config.servo_lookahead_time
        lo_t, hi_t = valid_range("servo_lag")
        lower = max(-RANGE_SE * lag_se_ms, -1e3 * ratio * config.servo_lookahead_time, lo_t)
        estimates["servo_lag_per_lookahead"] = Estimate("servo_lag_per_lookahead", ratio, ratio_se,
                                                        (lower, min(RANGE_SE * lag_se_ms, hi_t)), "s per s of look-ahead")

    tracking: dict = {}
    if result is not None:
        changes: dict = {}
        for name, value, se in zip(result.names, result.values, result.se, strict=True):
            lo_b, hi_b = PARAMETERS[name]
            if name == "friction_scale":
                changes["viscous_friction"] = tuple(value * f for f in config.viscous_friction)
                changes["coulomb_friction"] = tuple(value * f for f in config.coulomb_friction)
                rel = se / value if value > 0 and math.isfinite(se) else math.inf
                rng = (max(0.0, 1.0 - RANGE_SE * rel), 1.0 + RANGE_SE * rel) if math.isfinite(rel) else (
                    lo_b / value if value > 0 else 0.0, hi_b / value if value > 0 else math.inf)
            elif name == "tracking_lag":  # ms added to the [sim] value, as the task file takes it
                changes[name] = value
                half = RANGE_SE * 1e3 * se if math.isfinite(se) else math.inf  # not identified: the fit's range
                rng = (max(-half, 1e3 * (lo_b - value)), min(half, 1e3 * (hi_b - value)))
            elif not math.isfinite(se):  # not identified by the recordings: the whole valid range
                changes[name] = value
                rng = (lo_b, hi_b)
            else:
                changes[name] = value
                rng = (max(lo_b, value - RANGE_SE * se), min(hi_b, value + RANGE_SE * se))
            lo_t, hi_t = valid_range(name)  # what a task file accepts (a range so wide it says little)
            rng = (max(rng[0], lo_t), min(rng[1], hi_t))
            estimates[name] = Estimate(name, value, se, rng, {"payload_mass": "kg", "tracking_lag": "s"}.get(name, ""))
        config = replace(config, **changes)
        loop_lags = [signal_lag(np.arange(len(q)) * dt, tgt, np.arange(len(q)) * dt, q, TRACK_SEARCH,
                                "model's target -> actual") for tgt, q in zip(targets, result.executed, strict=True)]
        tracking = {"fitted": list(result.names), "before": result.before, "after": result.after,
                    "evaluations": evaluations, "rounds": rounds, "correlation": np.round(result.correlation, 4).tolist(),
                    "model_target_to_actual_ms": 1e3 * float(np.mean(loop_lags))}
        strong = [(a, b, result.correlation[i, j]) for i, a in enumerate(result.names)
                  for j, b in enumerate(result.names) if i < j and abs(result.correlation[i, j]) > 0.95]
        for a, b, c in strong:
            notes.append(f"{a} and {b} are correlated {c:+.3f} in the fit: the recording tells them apart "
                         "poorly (fit one of them)")
        for name in result.names:
            bound = bound_reached(name, estimates[name].value)  # the fit's own test
            if bound is not None:
                notes.append(f"{name} ended at its bound {bound:g} (estimate {estimates[name].value:.3g}): it has no "
                             "standard error there, and its [uncertainty] range is the whole valid range")
            elif not math.isfinite(estimates[name].se):
                notes.append(f"{name} is not identified by the recordings (they do not move it): it has no standard "
                             "error, and its [uncertainty] range is the whole valid range")
    return Calibration(profile=profile, config=config, estimates=estimates, recordings=reports, tracking=tracking,
                       notes=notes)


def _combine(ratios: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """The inverse-variance weighted mean of (ratio, se) pairs, and its standard error."""
    weights = np.array([1.0 / max(se, 1e-9) ** 2 for _, se in ratios])
    return float(np.sum(weights * [r for r, _ in ratios]) / weights.sum()), float(1.0 / math.sqrt(weights.sum()))


def _ratio(rec: Recording, lag: float, command: np.ndarray, start: np.ndarray,
           config: SimConfig) -> tuple[float, float]:
    try:
        return servo_ratio(lag, command, start, config)
    except CalibrationError as exc:
        raise CalibrationError(f"recording '{rec.source}': {exc}") from None


def _joint_loop_lag(config: SimConfig, target: np.ndarray) -> float:
    """The profile's target -> actual lag (s) on ``target``: one run of its joint loop."""
    from skillbus.robot.sim import UR5Sim

    with UR5Sim(config) as sim:
        q = sim.track_target(target).q
    t = np.arange(target.shape[0]) * config.control_dt
    return signal_lag(t, target, t, q, TRACK_SEARCH, "model's target -> actual")
