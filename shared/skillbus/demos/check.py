"""Checking a recorded demonstration: :func:`check_demo` validates a
:class:`~skillbus.demos.raw.RawDemo` (finite values, time order, UR5 joint limits,
length, motion; :class:`DemoLimits`) and turns it into a
:class:`~skillbus.demos.formats.Demonstration` (radians, time from 0, repeated time stamps
dropped), with warnings for what it repaired or noticed (:class:`CheckedDemo`). Every
error is a :class:`~skillbus.demos.raw.DemoError` whose message names the file, the line
(text files) or the sample (JSON, NPZ, streams), the column, and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from skillbus.demos.formats import Demonstration
from skillbus.demos.raw import RawDemo, demo_error, plural, to_radians
from skillbus.robot.model import JOINT_NAMES, N_JOINTS, joint_limits

__all__ = ["CheckedDemo", "DemoLimits", "check_demo", "lost_samples"]


@dataclass(frozen=True)
class CheckedDemo:
    """A validated demonstration.

    Attributes
    ----------
    demo : Demonstration
        Radians, t shifted to start at 0, repeated time stamps removed (first kept);
        its meta holds fmt, units, t0, n_repeated, n_gaps, n_lost (lost samples),
        longest_gap_s and rate_hz (from the median step).
    raw : RawDemo
        Exactly as recorded (what gets stored).
    warnings : tuple of str
        Repairs and oddities (repeated time stamps, gaps), each naming the file.
    """

    demo: Demonstration
    raw: RawDemo
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class DemoLimits:
    """What check_demo accepts.

    Attributes
    ----------
    min_duration : float
        Seconds from the first to the last sample.
    min_samples : int
        Samples with distinct time stamps.
    min_motion : float
        Radians: the largest range of any one joint over the demo.
    max_samples : int
        Samples as recorded (600 000 is 20 min at 500 Hz).
    gap_factor : float
        A time step of at least gap_factor x the median step (the measured period) is a
        gap; a step of about k periods lost k - 1 samples (:func:`lost_samples`). The
        default 1.5 is half-way between one period and two, so that neither jitter nor
        float rounding decides whether a sample was lost.
    min_rate, max_rate : float
        Sample rates (Hz, from the median step) outside this range are warned about.
    """

    min_duration: float = 0.5
    min_samples: int = 20
    min_motion: float = 0.02
    max_samples: int = 600_001
    gap_factor: float = 1.5
    min_rate: float = 100.0
    max_rate: float = 1000.0

    def __post_init__(self) -> None:
        for name in ("min_duration", "min_motion"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"limits.{name} is {v!r}, expected a number >= 0")
        for name in ("min_samples", "max_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 2:
                raise ValueError(f"limits.{name} is {v!r}, expected an integer >= 2")
        if self.max_samples < self.min_samples:
            raise ValueError(
                f"limits.max_samples is {self.max_samples}, expected at least limits.min_samples ({self.min_samples})"
            )
        g = self.gap_factor
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not (math.isfinite(g) and g > 1):
            raise ValueError(f"limits.gap_factor is {g!r}, expected a number > 1")


def _where(raw: RawDemo, i: int) -> str:
    """Where sample ``i`` came from: the file line for text files, else the sample index."""
    lines = raw.meta.get("lines")
    return f"line {lines[i]}" if lines is not None else f"sample {i}"


def _at(raw: RawDemo, i: int, j: int) -> str:
    """Where value ``j`` (-1: the time, 0..5: a joint) of sample ``i`` came from."""
    columns = raw.meta.get("columns")
    if raw.meta.get("lines") is not None and columns is not None and len(columns) == N_JOINTS + 1:
        return f"{_where(raw, i)}, column {columns[j + 1]}"
    if j < 0:
        return f"sample {i}, t[{i}]"
    return f"sample {i}, {JOINT_NAMES[j]} (q[{i}][{j}])"


def _angle(value_rad: float, raw_value: float, units: str) -> str:
    if units == "deg":
        return f"{raw_value!r} deg ({value_rad:.4f} rad)"
    return f"{raw_value!r} rad"


def _degrees_advice(raw: RawDemo) -> str:
    """What to do about values that look like degrees in ``raw``, read as radians.

    A file that names its units can be declared in degrees. An RTDE recording cannot be:
    actual_q is radians by definition (ur_rtde and the RTDE client write what the
    controller sends), so the values come from something else.
    """
    if raw.fmt == "ur_rtde":
        return ("but RTDE's actual_q columns are radians by definition (neither '# units:' nor --units applies to "
                "an RTDE recording), so look elsewhere: the arm may not be a UR5 (a UR3's wrist 3 turns without "
                "limit), the rows may not line up with the header, or another tool converted the file and kept "
                "RTDE's column names; a file in degrees is read as a generic CSV (columns time, q0..q5, first "
                "line '# units: deg')")
    return "if the file is in degrees, declare '# units: deg' or pass --units deg"


def lost_samples(steps: np.ndarray, period: float, gap_factor: float = 1.5) -> np.ndarray:
    """Samples lost before each step: round(step / period) - 1 for a step of at least
    ``gap_factor`` periods, else 0.

    Parameters
    ----------
    steps : array, shape (n,)
        Time steps (s), > 0.
    period : float
        The measured sample period (s), > 0.

    Returns
    -------
    array of int, shape (n,)
        A step of about k periods is k - 1 lost samples: an exact 3x step (whatever its
        float rounding) is 2, a 2x step 1.
    """
    ratio = np.asarray(steps, dtype=np.float64) / period
    lost = np.floor(ratio + 0.5).astype(np.int64) - 1
    return np.where(ratio >= gap_factor, np.maximum(lost, 1), 0)


def check_demo(raw: RawDemo, limits: DemoLimits = DemoLimits()) -> CheckedDemo:
    """Validate a recorded demonstration and convert it for learning.

    Errors: no samples, too many, a NaN or inf, time going backwards, a joint outside the
    UR5 limits (skillbus.robot.sim.joint_limits, after converting degrees), too few samples,
    too short, too little motion. Warnings (repaired or noticed): repeated time stamps
    (stored as recorded; learning uses the first sample of each time; repeats with other
    joint values are reported as stale time stamps), lost samples (steps of at least
    ``limits.gap_factor`` x the median step, counted by :func:`lost_samples`), a sample rate outside
    ``limits.min_rate``-``limits.max_rate``, joint speeds that only make sense in degrees,
    a cut-off last line that was dropped. Locations are file lines for text
    files and 0-based sample indices otherwise.

    Parameters
    ----------
    raw : RawDemo
    limits : DemoLimits

    Returns
    -------
    CheckedDemo

    Raises
    ------
    DemoError
    """
    src = raw.source
    t = raw.t
    n = raw.n_samples
    if n == 0:
        after = f" after the header (line {raw.meta['header_line']})" if "header_line" in raw.meta else ""
        raise demo_error(src, f"has no samples{after}, expected at least {limits.min_samples}")
    if n > limits.max_samples:
        raise demo_error(src, f"has {plural(n, 'sample')}, more than the {limits.max_samples} allowed "
                              "(DemoLimits.max_samples)")

    # 1. every value finite
    bad_t = ~np.isfinite(t)
    bad_q = ~np.isfinite(raw.q)
    bad = np.flatnonzero(bad_t | bad_q.any(axis=1))
    if bad.size:
        i = int(bad[0])
        j = -1 if bad_t[i] else int(np.argmax(bad_q[i]))
        value = float(t[i] if j < 0 else raw.q[i, j])
        raise demo_error(src, f"{_at(raw, i, j)} is {value!r}, expected a finite number")

    # 2. time never going backwards
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if back.size:
        i = int(back[0]) + 1
        raise demo_error(
            src,
            f"goes back in time at {_where(raw, i)}: t = {float(t[i])!r} s after {float(t[i - 1])!r} s at "
            f"{_where(raw, i - 1)}; expected non-decreasing time stamps",
        )

    # 3. every joint within the UR5 limits
    q = to_radians(raw)
    lim = joint_limits()
    lower, upper = lim["lower"], lim["upper"]
    outside = (q < lower) | (q > upper)
    rows = np.flatnonzero(outside.any(axis=1))
    if rows.size:
        i = int(rows[0])
        j = int(np.argmax(outside[i]))
        if raw.units == "deg":
            span = (
                f"[{np.rad2deg(lower[j]):.2f}, {np.rad2deg(upper[j]):.2f}] deg "
                f"([{lower[j]:.4f}, {upper[j]:.4f}] rad)"
            )
        else:
            span = f"[{lower[j]:.4f}, {upper[j]:.4f}] rad"
        hint = ""
        if raw.units == "rad" and np.all((np.deg2rad(raw.q) >= lower) & (np.deg2rad(raw.q) <= upper)):
            hint = ("; every value is within the limits if read as degrees" + (", " if raw.fmt == "ur_rtde" else ": ")
                    + _degrees_advice(raw))
        raise demo_error(
            src,
            f"{_at(raw, i, j)} is {_angle(float(q[i, j]), float(raw.q[i, j]), raw.units)}, outside the UR5 limits "
            f"{span} of {JOINT_NAMES[j]}{hint}",
        )

    # 4. repeated time stamps: keep the first sample of each time. Judged on the times
    #    shifted to start at 0, which is what the learner gets: two stamps distinct as
    #    recorded can become one after the shift.
    with np.errstate(over="ignore"):
        ts = t - t[0]
    if not np.all(np.isfinite(ts)):
        raise demo_error(src, f"time stamps run from {float(t[0])!r} to {float(t[-1])!r} s, a span a float cannot "
                               "hold; expected seconds")
    warnings = []
    if "dropped_partial_line" in raw.meta:
        why = raw.meta.get("partial_reason") or "cut off mid-line"
        warnings.append(f"demo '{src}': dropped line {raw.meta['dropped_partial_line']}, the last: {why}")
    repeats = np.flatnonzero(np.diff(ts) == 0) + 1
    keep = np.ones(n, dtype=bool)
    keep[repeats] = False
    if repeats.size:
        # A repeat with the same joint values is a sample recorded twice; one with other
        # values is a new sample under a stale time stamp (the recorder read the clock
        # late). Both are stored as recorded and skipped for learning (the first sample
        # of each time is used); they are told apart.
        stale = repeats[np.any(raw.q[repeats] != raw.q[repeats - 1], axis=1)]
        same = repeats.size - stale.size
        i = int(repeats[0])
        kinds = []
        if same:
            kinds.append(f"{same} with the same joint values (a sample recorded twice)")
        if stale.size:
            k = int(stale[0])
            kinds.append(f"{stale.size} with other joint values (stale time stamps: a new sample under the "
                         f"previous time, the first at {_where(raw, k)})")
        warnings.append(
            f"demo '{src}' has {repeats.size} repeated time stamp{'s' if repeats.size > 1 else ''}, the first at "
            f"{_where(raw, i)} (t = {float(t[i])!r} s, as at {_where(raw, i - 1)}): {' and '.join(kinds)}; "
            f"{'they are' if repeats.size > 1 else 'it is'} stored as recorded, and learning uses the first sample "
            "of each time"
        )
    kept = np.flatnonzero(keep)
    t_kept = ts[kept]
    q_kept = q[kept]

    # 5. long enough, and moving
    m = int(kept.size)
    duration = float(t_kept[-1] - t_kept[0])
    if m < limits.min_samples:
        raise demo_error(
            src,
            f"has {plural(m, 'sample')}{' with distinct time stamps' if repeats.size else ''} over {duration:.3f} s, "
            f"expected at least {limits.min_samples} (DemoLimits.min_samples)",
        )
    if duration < limits.min_duration:
        raise demo_error(
            src,
            f"is too short: it lasts {duration:.3f} s ({plural(m, 'sample')}), expected at least {limits.min_duration:g} s "
            "(DemoLimits.min_duration)",
        )
    ranges = q_kept.max(axis=0) - q_kept.min(axis=0)
    j = int(np.argmax(ranges))
    if ranges[j] < limits.min_motion:
        raise demo_error(
            src,
            f"barely moves: its largest joint range is {ranges[j]:.4f} rad ({JOINT_NAMES[j]}), expected at "
            f"least {limits.min_motion:g} rad (DemoLimits.min_motion)",
        )

    # 6. gaps (dropped samples) and the sample rate
    steps = np.diff(t_kept)
    median = float(np.median(steps))
    rate = 1.0 / median if median > 0 else math.inf
    if not (limits.min_rate <= rate <= limits.max_rate):
        warnings.append(
            f"demo '{src}' is sampled at {rate:.4g} Hz (median step {median * 1e3:.3g} ms), outside "
            f"{limits.min_rate:g}-{limits.max_rate:g} Hz (RTDE records at 125 or 500 Hz): "
            + ("fast motion between samples is lost" if rate < limits.min_rate else
               "are the time stamps in seconds?")
        )
    if raw.units == "rad" and steps.size:
        speed = np.max(np.abs(np.diff(q_kept, axis=0)) / steps[:, None])
        if speed > 2 * math.pi and speed * math.pi / 180 <= math.pi:
            warnings.append(
                f"demo '{src}' moves a joint at up to {speed:.3g} rad/s, beyond any UR joint (pi rad/s), but "
                f"{speed:.3g} deg/s would be an ordinary speed: it looks like degrees"
                + (", " if raw.fmt == "ur_rtde" else "; ") + _degrees_advice(raw)
            )
    lost = lost_samples(steps, median, limits.gap_factor) if median > 0 else np.zeros(steps.size, dtype=np.int64)
    gaps = np.flatnonzero(lost)
    n_lost = int(lost.sum())
    longest = 0.0
    if gaps.size:
        k = int(gaps[np.argmax(steps[gaps])])
        longest = float(steps[k])
        warnings.append(
            f"demo '{src}' lost {plural(n_lost, 'sample')} in {plural(int(gaps.size), 'gap')} (steps of "
            f"{limits.gap_factor:g} or more periods of {median * 1e3:.1f} ms, the median step; a step of k periods "
            f"is k - 1 lost samples): the longest {longest * 1e3:.1f} ms ({plural(int(lost[k]), 'sample')} lost) "
            f"after {_where(raw, int(kept[k]))}"
        )

    demo = Demonstration(
        t=t_kept - t_kept[0],
        q=q_kept,
        source=src,
        meta={
            "fmt": raw.fmt,
            "units": raw.units,
            "t0": float(t[0]),
            "n_repeated": int(repeats.size),
            "n_gaps": int(gaps.size),
            "n_lost": n_lost,
            "longest_gap_s": longest,
            "rate_hz": float(rate),
        },
    )
    return CheckedDemo(demo=demo, raw=raw, warnings=tuple(warnings))
