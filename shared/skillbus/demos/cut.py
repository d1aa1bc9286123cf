"""Cutting one recording into demonstrations, by time ranges or at the rests between
motions: shared by ROS bags (:func:`skillbus.demos.rosbag.cut_demos`) and demo files such
as an RTDE recording of a whole teaching session (:func:`cut_recording`). Nothing here
judges a demonstration, it only finds them; each piece then goes through
:func:`skillbus.demos.check.check_demo`.

Ranges
------
``START:END`` in seconds from the first sample (a bag's: its first message on the chosen
time base), both ends included; ``START:`` runs to the last sample. Ranges past the
recording, or that overlap, are refused.

Rest detection
--------------
With ``split="rest"`` a demonstration ends where the arm comes to rest and the next one
starts where it moves again. The arm is at rest at a sample when every joint's speed is
below ``rest_speed`` (default :data:`DEFAULT_REST_SPEED`, 0.02 rad/s), the speed being the
joint's displacement over :data:`SPEED_WINDOW` (0.1 s) around the sample divided by its
time: 1e-5 rad of position noise between two samples 2 ms apart (500 Hz) reads as
5e-3 rad/s, over 0.1 s as 1e-4 rad/s. A rest must last ``rest_duration``
(default :data:`DEFAULT_REST_DURATION`, 1 s) to separate two demonstrations: a hand
guiding the arm slows down or hesitates for a fraction of a second within one motion,
and a teacher who sets up the next demonstration pauses longer. 0.02 rad/s is about
1 deg/s, 3 % of the peak joint speed of the Sect. 5.1 demos (0.64 rad/s). Each
demonstration keeps the last rest sample before its motion and the first one after it,
so it starts and ends at rest; the rest in between belongs to neither. The cut falls
where the fastest joint passes ``rest_speed``: on a 3 s minimum-jerk motion of 1 rad,
0.136 s into it and 0.9 mrad from the rest pose (docs/demos.md).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from skillbus.demos.raw import DemoError, RawDemo, clip_source, demo_error, to_radians
from skillbus.errors import UsageError

__all__ = [
    "DEFAULT_REST_SPEED",
    "DEFAULT_REST_DURATION",
    "SPEED_WINDOW",
    "SPLITS",
    "Window",
    "parse_range",
    "format_range",
    "joint_speeds",
    "rest_pieces",
    "check_positive",
    "cut_windows",
    "cut_recording",
]

#: Values of ``split``: one demonstration per range (the whole recording without ranges),
#: or one per motion between rests.
SPLITS = ("none", "rest")
#: rad/s: every joint slower than this is at rest.
DEFAULT_REST_SPEED = 0.02
#: s: a rest at least this long separates two demonstrations.
DEFAULT_REST_DURATION = 1.0
#: s: joint speeds for rest detection are displacements over this window around a sample.
SPEED_WINDOW = 0.1

_RANGE = re.compile(r"^\s*([^:]*?)\s*:\s*([^:]*?)\s*$")

#: A piece: its first and last sample index (both included) and the range it was cut from (None: everything).
Window = tuple[int, int, "tuple[float, float | None] | None"]


def parse_range(text: str) -> tuple[float, float | None]:
    """``"START:END"`` in seconds from the first message -> (start, end); ``"START:"`` runs to the end (None).

    An empty START is 0. Raises ValueError with the expected form.
    """
    m = _RANGE.match(text)
    form = "expected START:END in seconds from the first message, e.g. 2.5:8 (START: runs to the end)"
    if m is None:
        raise ValueError(f"range {text!r}: {form}")
    values: list[float | None] = []
    for part, default in ((m.group(1), 0.0), (m.group(2), None)):
        if part == "":
            values.append(default)
            continue
        try:
            v = float(part)
        except ValueError:
            raise ValueError(f"range {text!r}: {part!r} is not a number; {form}") from None
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"range {text!r}: {part!r} is not a time >= 0; {form}")
        values.append(v)
    start, end = values
    assert start is not None
    if end is not None and end <= start:
        raise ValueError(f"range {text!r} does not end after it starts; {form}")
    return start, end


def format_range(start: float, end: float | None) -> str:
    """A range as ``--range`` takes it: ``"2.5:8"``, ``"10:"``."""
    return f"{start:g}:{'' if end is None else f'{end:g}'}"


def joint_speeds(t: np.ndarray, q: np.ndarray, window: float = SPEED_WINDOW) -> np.ndarray:
    """The largest joint speed at each sample (rad/s), over ``window`` seconds around it.

    The speed at sample i is max_j |q[b, j] - q[a, j]| / (t[b] - t[a]), a the last sample
    at or before t[i] - window / 2 and b the first at or after t[i] + window / 2 (or the
    first and last samples). Averaging over a window, not over one sample step, keeps
    encoder noise at a high sampling rate from looking like motion. ``t`` must be
    non-decreasing.
    """
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    n = t.shape[0]
    if n < 2:
        return np.zeros(n)
    i = np.arange(n)
    h = window / 2
    a = np.clip(np.searchsorted(t, t - h, side="right") - 1, 0, i)
    b = np.clip(np.searchsorted(t, t + h, side="left"), i, n - 1)
    dt = t[b] - t[a]
    dq = np.abs(q[b] - q[a]).max(axis=1)
    moving = dt > 0
    speed = np.zeros(n)
    speed[moving] = dq[moving] / dt[moving]
    return speed


def rest_pieces(t: np.ndarray, q: np.ndarray, rest_speed: float = DEFAULT_REST_SPEED,
                rest_duration: float = DEFAULT_REST_DURATION) -> list[tuple[int, int]]:
    """The motions between rests, as (first, last) sample indices (both included).

    A rest is a run of samples whose :func:`joint_speeds` are all below ``rest_speed``
    and that lasts at least ``rest_duration`` seconds. Each motion runs from the last
    sample of the rest before it (or the first sample) to the first sample of the rest
    after it (or the last sample). No rest: one piece, everything. Only rest: none.
    """
    check_positive("rest_speed", rest_speed, "rad/s")
    check_positive("rest_duration", rest_duration, "s")
    t = np.asarray(t, dtype=np.float64)
    n = t.shape[0]
    if n == 0:
        return []
    still = np.concatenate(([False], joint_speeds(t, q) < rest_speed, [False]))
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    runs = [(int(s), int(e) - 1) for s, e in zip(edges[::2], edges[1::2], strict=True)]  # (first, last) still sample
    rests = [(s, e) for s, e in runs if t[e] - t[s] >= rest_duration]
    pieces = []
    start = 0
    for first, last in rests:
        if first > start:
            pieces.append((start, first))
        start = last
    if start < n - 1:
        pieces.append((start, n - 1))
    return pieces


def check_positive(name: str, value: float, unit: str) -> None:
    """UsageError (the option ``--rest-speed`` or ``--rest-duration``) unless ``value`` is a number > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise UsageError(f"{name} is {value!r}, expected a number > 0 ({unit})")


def cut_windows(rel: np.ndarray, q: np.ndarray, error: Callable[[str], DemoError], split: str = "none",
                ranges: Sequence[tuple[float, float | None]] = (), rest_speed: float = DEFAULT_REST_SPEED,
                rest_duration: float = DEFAULT_REST_DURATION, unit: str = "sample") -> list[Window]:
    """The pieces of a recording, by ranges and (``split="rest"``) at its rests.

    Parameters
    ----------
    rel : array, shape (n,)
        Seconds from the first sample, non-decreasing.
    q : array, shape (n, 6)
        Joint positions in radians.
    error : callable
        Makes the DemoError of a message about this recording (it names the recording).
    split, ranges, rest_speed, rest_duration
        As :func:`cut_recording`.
    unit : str
        What a sample is called in messages ("sample", a bag's "message").

    Returns
    -------
    list of (first, last, range)
        Sample indices, both included, in time order within each range, ranges in the
        order given; ``range`` None when no ranges were given.
    """
    if split not in SPLITS:
        raise ValueError(f"split is {split!r}, expected 'none' or 'rest'")
    if split == "rest":
        check_positive("rest_speed", rest_speed, "rad/s")
        check_positive("rest_duration", rest_duration, "s")
    n = int(rel.shape[0])
    last = float(rel[-1])
    windows: list[tuple[int, int, tuple[float, float | None] | None]] = []
    if not ranges:
        windows.append((0, n - 1, None))
    stops = [last if end is None else end for _, end in ranges]
    for i, (start, end) in enumerate(ranges):
        label = format_range(start, end)
        if start > last:
            raise error(f"range {label} s starts after the last {unit}, at {last:.3f} s from the first")
        if end is not None and end > last:
            raise error(f"range {label} s ends after the last {unit}, at {last:.3f} s from the "
                        f"first; write {format_range(start, None)} to run to the end")
        for j in range(i):
            if start <= stops[j] and ranges[j][0] <= stops[i]:
                raise error(f"ranges {format_range(*ranges[j])} and {label} s overlap; "
                            "each sample belongs to one demonstration at most")
        inside = np.flatnonzero((rel >= start) & (rel <= stops[i]))
        if inside.size == 0:
            raise error(f"range {label} s holds no {unit}")
        windows.append((int(inside[0]), int(inside[-1]), (start, end)))
    if split != "rest":
        return windows
    pieces: list[Window] = []
    for first, last_index, window in windows:
        found = rest_pieces(rel[first:last_index + 1], q[first:last_index + 1], rest_speed, rest_duration)
        if not found:
            span = f"range {format_range(*window)} s" if window else f"all {rel[last_index] - rel[first]:.3f} s"
            raise error(f"no motion found: in {span} every joint stays below "
                        f"{rest_speed:g} rad/s (the rest speed); lower it or cut by time ranges")
        pieces.extend((first + a, first + b, window) for a, b in found)
    return pieces


def cut_recording(raw: RawDemo, split: str = "none", ranges: Sequence[tuple[float, float | None]] = (),
                  rest_speed: float = DEFAULT_REST_SPEED,
                  rest_duration: float = DEFAULT_REST_DURATION) -> list[RawDemo]:
    """Cut a recording read from a file (e.g. an RTDE session) into demonstrations, as bags are cut.

    Parameters
    ----------
    raw : RawDemo
        Finite values, time never going backwards (what check_demo checks first).
    split : {"none", "rest"}
        "none": one demonstration per range. "rest": the motions between rests within
        each range (see :func:`rest_pieces`).
    ranges : sequence of (start, end)
        Seconds from the first sample, both ends included; end None runs to the last
        sample. Empty: the whole recording. They must not overlap.
    rest_speed, rest_duration : float
        Rest detection (rad/s, s) for ``split="rest"``.

    Returns
    -------
    list of RawDemo
        Without ranges or split, ``[raw]`` itself. Otherwise each piece keeps the
        recording's units, format and meta, its own file lines (``meta["lines"]``), the
        source "<source> <from>-<to> s" (seconds from the first sample) and meta
        ``split``, ``samples`` (first and last sample index), ``from_s``, ``to_s``, and
        ``range``, ``rest_speed``, ``rest_duration`` where they apply.

    Raises
    ------
    DemoError
        Times not finite or going backwards, a range outside the recording, overlapping
        ranges, a split that finds no motion.
    """
    if split == "none" and not ranges:
        return [raw]
    t = raw.t
    if raw.n_samples == 0 or not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise demo_error(raw.source, "cannot be cut: its time stamps must be finite and never go backwards "
                                     "(check it whole first)")
    q = to_radians(raw)
    if split == "rest" and not np.all(np.isfinite(q)):
        raise demo_error(raw.source, "cannot be cut at its rests: it holds joint values that are not finite")
    rel = t - t[0]
    windows = cut_windows(rel, q, lambda text: demo_error(raw.source, text), split=split, ranges=ranges,
                          rest_speed=rest_speed, rest_duration=rest_duration)
    lines = raw.meta.get("lines")
    n = raw.n_samples
    pieces = []
    for a, b, window in windows:
        meta: dict[str, Any] = {k: v for k, v in raw.meta.items() if k != "lines"}
        if b != n - 1:  # a cut-off line dropped after the last sample belongs to the last piece only
            meta.pop("dropped_partial_line", None)
            meta.pop("partial_reason", None)
        if lines is not None:
            meta["lines"] = list(lines[a:b + 1])
        meta.update({"split": split, "samples": [a, b], "from_s": float(rel[a]), "to_s": float(rel[b])})
        if window is not None:
            meta["range"] = format_range(*window)
        if split == "rest":
            meta["rest_speed"] = float(rest_speed)
            meta["rest_duration"] = float(rest_duration)
        pieces.append(RawDemo(t=t[a:b + 1], q=raw.q[a:b + 1], units=raw.units, fmt=raw.fmt,
                              source=clip_source(raw.source, f"{rel[a]:.3f}-{rel[b]:.3f} s"), meta=meta))
    return pieces
