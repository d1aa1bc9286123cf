"""The lag of one joint signal behind another: least squares on a fine grid of shifts.

The method of Universal_Robots_Client_Library#86 (docs/calibration.md, section 1.1), in
the least-squares form of docs/calibration.md, section 3: the lag of y behind x is

    d = argmin_d  sum_j sum_k (y_j(t_k) - x_j(t_k - d))^2

over the samples k where x_j moves (|dx_j/dt| > :data:`MOVE_SPEED`), x linearly
interpolated, pooled over the moving joints j. The shift runs over a coarse grid
(:data:`COARSE_STEP`) across the search range, then a fine one (:data:`FINE_STEP`) around
the coarse minimum, and a parabola through the fine minimum and its neighbours gives the
lag between grid points. A minimum at either end of the search range is not a lag: it is
refused (the signals are then not shifted copies within that range).

The standard error comes from segments: the moving span is cut into
:data:`N_SEGMENTS` parts of equal time, each gives its own lag, and the error is their
standard deviation over sqrt(number of segments).

Pure numpy, no I/O.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from skillbus.calib.recording import CalibrationError

__all__ = ["LagEstimate", "estimate_lag", "signal_lag", "MOVE_SPEED", "COARSE_STEP", "FINE_STEP",
           "N_SEGMENTS", "MIN_MOVING_SAMPLES"]

#: rad/s: a joint's sample counts where its reference signal moves faster than this.
MOVE_SPEED = 0.02
#: s: the coarse grid of shifts across the search range.
COARSE_STEP = 0.5e-3
#: s: the fine grid around the coarse minimum (+- 2 coarse steps).
FINE_STEP = 0.05e-3
#: parts of the moving span whose lags give the standard error.
N_SEGMENTS = 5
#: moving samples (over all joints) a lag needs, in the whole recording and in a segment.
MIN_MOVING_SAMPLES = 20


@dataclass(frozen=True)
class LagEstimate:
    """The lag of y behind x.

    Attributes
    ----------
    lag : float
        Seconds, pooled over the moving joints.
    se : float
        Its standard error (s), from the segments' spread.
    per_joint : tuple of float
        Each joint's own lag (s); NaN for a joint that does not move.
    segments : tuple of float
        Each segment's pooled lag (s).
    n_samples : int
        Moving samples used, over all joints.
    search : (float, float)
        The range of shifts searched (s).
    """

    lag: float
    se: float
    per_joint: tuple[float, ...]
    segments: tuple[float, ...]
    n_samples: int
    search: tuple[float, float]

    def to_dict(self) -> dict:
        return {"lag_ms": 1e3 * self.lag, "se_ms": 1e3 * self.se,
                "per_joint_ms": [None if math.isnan(v) else 1e3 * v for v in self.per_joint],
                "segments_ms": [1e3 * v for v in self.segments], "n_samples": self.n_samples,
                "search_ms": [1e3 * self.search[0], 1e3 * self.search[1]]}


def _moving(t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray, search: tuple[float, float]) -> np.ndarray:
    """Mask (n_y, n_joints): x moves at t_y, and t_y - d lies within x's span for every d searched."""
    speed = np.abs(np.gradient(x, t_x, axis=0))
    speed_at_y = np.stack([np.interp(t_y, t_x, speed[:, j]) for j in range(x.shape[1])], axis=1)
    lo, hi = search
    inside = (t_y - hi >= t_x[0]) & (t_y - lo <= t_x[-1])
    return (speed_at_y > MOVE_SPEED) & inside[:, None]


def _costs(t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray, y: np.ndarray, mask: np.ndarray,
           shifts: np.ndarray) -> np.ndarray:
    """Sum of squares of y - x(t - d) over the masked samples, for each shift d."""
    out = np.zeros(shifts.shape[0])
    for j in range(x.shape[1]):
        sel = mask[:, j]
        if not sel.any():
            continue
        ty, yj = t_y[sel], y[sel, j]
        for k, d in enumerate(shifts):
            r = yj - np.interp(ty - d, t_x, x[:, j])
            out[k] += float(r @ r)
    return out


def _minimum(t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray, y: np.ndarray, mask: np.ndarray,
             search: tuple[float, float], what: str) -> float:
    lo, hi = search
    coarse = np.arange(lo, hi + COARSE_STEP / 2, COARSE_STEP)
    c = _costs(t_x, x, t_y, y, mask, coarse)
    k = int(np.argmin(c))
    if k == 0 or k == coarse.shape[0] - 1:
        raise CalibrationError(f"the {what} lag is at the edge of the search range [{1e3 * lo:g}, {1e3 * hi:g}] ms "
                       f"(least squares at {1e3 * coarse[k]:g} ms): the signals are not shifted copies within "
                       "it; expected a lag inside (check the columns, the time stamps and the servoj settings)")
    fine = np.arange(coarse[k] - 2 * COARSE_STEP, coarse[k] + 2 * COARSE_STEP + FINE_STEP / 2, FINE_STEP)
    f = _costs(t_x, x, t_y, y, mask, fine)
    i = int(np.clip(np.argmin(f), 1, fine.shape[0] - 2))
    a, b, cc = f[i - 1], f[i], f[i + 1]
    curvature = a - 2 * b + cc
    offset = 0.5 * (a - cc) / curvature if curvature > 0 else 0.0
    return float(fine[i] + np.clip(offset, -1.0, 1.0) * FINE_STEP)


def signal_lag(t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray, y: np.ndarray, search: tuple[float, float],
               what: str = "signal") -> float:
    """The pooled lag (s) of y (sampled at t_y) behind x (at t_x), without segments or per-joint lags.

    Parameters
    ----------
    t_x : array, shape (n_x,)
    x : array, shape (n_x, n_joints)
    t_y : array, shape (n_y,)
    y : array, shape (n_y, n_joints)
    search : (float, float)
        The range of shifts (s).
    what : str
        Named in errors ("command -> target").
    """
    mask = _moving(t_x, x, t_y, search)
    if mask.sum() < MIN_MOVING_SAMPLES:
        raise CalibrationError(f"the {what} lag needs motion: {int(mask.sum())} samples move faster than {MOVE_SPEED} "
                       f"rad/s, expected at least {MIN_MOVING_SAMPLES}")
    return _minimum(t_x, x, t_y, y, mask, search, what)


def estimate_lag(t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray, y: np.ndarray, search: tuple[float, float],
                 what: str = "signal", n_segments: int = N_SEGMENTS) -> LagEstimate:
    """The lag of y behind x with its standard error and the lag of each joint.

    Parameters as :func:`signal_lag`; ``n_segments`` parts of the moving span give the
    standard error (at least 3 of them must move).

    Raises
    ------
    CalibrationError
        Too little motion (overall or in the segments), or a minimum at the edge of the
        search range.
    """
    t_x, x, t_y, y = (np.asarray(a, dtype=float) for a in (t_x, x, t_y, y))
    mask = _moving(t_x, x, t_y, search)
    n = int(mask.sum())
    if n < MIN_MOVING_SAMPLES:
        raise CalibrationError(f"the {what} lag needs motion: {n} samples move faster than {MOVE_SPEED} rad/s, "
                       f"expected at least {MIN_MOVING_SAMPLES}")
    lag = _minimum(t_x, x, t_y, y, mask, search, what)
    per_joint = []
    for j in range(x.shape[1]):
        one = np.zeros_like(mask)
        one[:, j] = mask[:, j]
        if one.sum() < MIN_MOVING_SAMPLES:
            per_joint.append(math.nan)
            continue
        try:
            per_joint.append(_minimum(t_x, x, t_y, y, one, search, what))
        except CalibrationError:
            per_joint.append(math.nan)
    rows = np.flatnonzero(mask.any(axis=1))
    edges = np.linspace(t_y[rows[0]], t_y[rows[-1]], n_segments + 1)
    segments = []
    for a, b in itertools.pairwise(edges):
        part = mask & ((t_y >= a) & (t_y <= b))[:, None]
        if part.sum() >= MIN_MOVING_SAMPLES:
            segments.append(_minimum(t_x, x, t_y, y, part, search, what))
    if len(segments) < 3:
        raise CalibrationError(f"the {what} lag's uncertainty needs motion in at least 3 of {n_segments} parts of the "
                       f"recording, found {len(segments)}: record a longer motion")
    se = float(np.std(segments, ddof=1) / math.sqrt(len(segments)))
    return LagEstimate(lag=lag, se=se, per_joint=tuple(per_joint), segments=tuple(segments), n_samples=n,
                       search=(float(search[0]), float(search[1])))
