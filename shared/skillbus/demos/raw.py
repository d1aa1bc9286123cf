"""A demonstration exactly as recorded (:class:`RawDemo`) and the error of unusable ones
(:class:`DemoError`): what every reader of demo files, bags and streams produces, and what
the store keeps.

Besides the type: its joint positions in radians (:func:`to_radians`), its file line
numbers in the compact form an upload carries (:func:`line_runs`, :func:`lines_from_runs`),
a source within the length a demo source may have (:func:`clip_source`), and counts in
words (:func:`plural`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from skillbus.demos.formats import RAW_FORMATS, UNITS
from skillbus.errors import SkillbusError
from skillbus.robot.model import N_JOINTS

__all__ = ["DemoError", "RawDemo", "READER_KEYS", "demo_error", "to_radians", "line_runs", "lines_from_runs",
           "clip_source", "plural", "MAX_SOURCE"]

#: Characters a demo source may have (a wire string's limit is 512; some room is left).
MAX_SOURCE = 500

#: RawDemo.meta keys set by the text readers; not written to exported files.
READER_KEYS = frozenset({"columns", "delimiter", "lines", "header_line", "units_line"})


class DemoError(SkillbusError, ValueError):
    """A demonstration file or stream is unusable; the message names the file, the line or column, and the problem."""


def demo_error(source: str, text: str) -> DemoError:
    """The DemoError of ``source`` (a file name or stream key): "demo '<source>' <text>"."""
    return DemoError(f"demo '{source}' {text}")


@dataclass(frozen=True)
class RawDemo:
    """A demonstration exactly as recorded.

    Attributes
    ----------
    t : array, shape (n_samples,)
        Time stamps in seconds as recorded (float64; need not start at 0).
    q : array, shape (n_samples, 6)
        Joint positions as recorded (float64), in ``units``, JOINT_NAMES order.
    units : str
        "rad" or "deg".
    source : str
        Where it came from: a file's path as the import was given it (relative to
        where it ran, or absolute), a bag's path, topic and time range, a stream key.
    fmt : str
        One of :data:`~skillbus.demos.formats.RAW_FORMATS`: "ur_rtde", "csv", "json", "npz", "stream",
        "simulated", "rosbag" or "ros2".
    meta : dict
        Text readers set "columns" (time column, then the six joint columns used),
        "delimiter" ("," or " " for white space), "lines" (1-based file line of each
        sample), "header_line" and, if declared, "units_line". Other entries are
        provenance (a JSON file's "meta" object, a stream's key, ...).

    The arrays are copies of what was passed in.
    """

    t: np.ndarray
    q: np.ndarray
    units: str
    source: str
    fmt: str
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=np.float64)
        q = np.array(self.q, dtype=np.float64)
        if q.size == 0 and t.shape == (0,):
            q = q.reshape(0, N_JOINTS)
        if t.ndim != 1 or q.shape != (t.shape[0], N_JOINTS):
            raise demo_error(self.source,
                             f"has t of shape {t.shape} and q of shape {q.shape}, expected (n,) and (n, {N_JOINTS})")
        if self.units not in UNITS:
            raise demo_error(self.source, f"has units {self.units!r}, expected 'rad' or 'deg'")
        if self.fmt not in RAW_FORMATS:
            raise demo_error(self.source, f"has fmt {self.fmt!r}, expected one of {', '.join(RAW_FORMATS)}")
        if not isinstance(self.meta, dict):
            raise demo_error(self.source, f"has meta of type {type(self.meta).__name__}, expected a dict")
        lines = self.meta.get("lines")
        if lines is not None and len(lines) != t.shape[0]:
            raise demo_error(self.source, f"has {plural(len(lines), 'line number')} in meta['lines'] for "
                                          f"{plural(t.shape[0], 'sample')}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])


def line_runs(lines: Sequence[int]) -> list[list[int]]:
    """File line numbers as runs ``[[first, count], ...]``: a few numbers instead of one
    per sample (a file's data lines are consecutive but for comments and blanks), so
    that they travel with an upload and warnings can name file lines."""
    runs: list[list[int]] = []
    for line in lines:
        if runs and runs[-1][0] + runs[-1][1] == line:
            runs[-1][1] += 1
        else:
            runs.append([int(line), 1])
    return runs


def lines_from_runs(runs: Any, n: int) -> list[int] | None:
    """The line numbers of :func:`line_runs`, or None if ``runs`` is malformed or does
    not cover exactly ``n`` samples."""
    if not isinstance(runs, list) or len(runs) > n:
        return None
    lines: list[int] = []
    for run in runs:
        if (not isinstance(run, list) or len(run) != 2 or not all(isinstance(x, int) and not isinstance(x, bool)
                                                                  and x >= 1 for x in run)):
            return None
        lines.extend(range(run[0], run[0] + run[1]))
        if len(lines) > n:
            return None
    return lines if len(lines) == n else None


def to_radians(raw: RawDemo) -> np.ndarray:
    """Joint positions of ``raw`` in radians, shape (n_samples, 6) (a new array)."""
    if raw.units == "deg":
        return np.deg2rad(raw.q)
    if raw.units == "rad":
        return raw.q.copy()
    raise demo_error(raw.source, f"has units {raw.units!r}, expected 'rad' or 'deg'")



def plural(n: int, word: str, words: str | None = None) -> str:
    """``n`` and the noun for it: "1 sample", "2 samples" (``words``: an irregular plural)."""
    return f"{n} {word if n == 1 else (words or word + 's')}"


def clip_source(path: str, rest: str = "") -> str:
    """``"<path> <rest>"`` (or ``path`` alone) within :data:`MAX_SOURCE` characters, cutting the path's start."""
    tail = f" {rest}" if rest else ""
    room = MAX_SOURCE - len(tail)
    if len(path) > room:
        path = "..." + path[-(room - 3):]
    return path + tail
