"""Demonstration files: read, check and write recorded UR5 joint trajectories.

Reading is two steps. :func:`read_demo_file` parses a file into a :class:`RawDemo`,
exactly as recorded (times as the recorder wrote them, joint positions in the file's
units); it fails on files it cannot parse. :func:`check_demo` validates a RawDemo
(finite values, time order, UR5 joint limits, length, motion) and turns it into a
:class:`~skillbus.demos.formats.Demonstration` (radians, time from 0, repeated time stamps
dropped), with warnings for what it repaired or noticed. Every error is a
:class:`DemoError` whose message names the file, the line (text files) or the sample
(JSON, NPZ, streams), the column, and what was expected.

Formats
-------
ur_rtde
    CSV recordings of ur_rtde's ``RTDEReceiveInterface.startFileRecording`` (comma
    separated) and of the UR RTDE client's ``examples/record.py`` (space separated).
    A header names the columns; ``timestamp`` (s) and ``actual_q_0`` .. ``actual_q_5``
    (rad) are looked up by name among the others (target_q_*, actual_qd_*, ...).
csv
    A header with a time column ``time`` or ``t`` (s) and six joint columns, either
    ``shoulder_pan_joint`` .. ``wrist_3_joint`` or ``q0`` .. ``q5``. The units are
    declared by a comment ``# units: rad`` or ``# units: deg`` before the header, or by
    the ``units`` argument. Lines starting with ``#`` are comments.
json
    ``{"format": "skillbus-demo", "version": 1, "units": "rad", "joint_names": [...],
    "t": [...], "q": [[...6...], ...], "meta": {...}}`` (``meta`` optional).
npz
    Arrays ``t`` (n,) and ``q`` (n, 6), optionally ``units`` (0-d string array).

In both CSV kinds the delimiter is read off the header: a comma if the header has one,
otherwise white space.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from skillbus.demos.formats import RAW_FORMATS, UNITS, Demonstration
from skillbus.errors import SkillbusError
from skillbus.files import atomic_write
from skillbus.robot.model import JOINT_NAMES, N_JOINTS, joint_limits

__all__ = [
    "DemoError",
    "RawDemo",
    "CheckedDemo",
    "DemoLimits",
    "FORMATS",
    "WRITE_FORMATS",
    "RAW_FORMATS",
    "UNITS",
    "read_demo_file",
    "line_runs",
    "lines_from_runs",
    "check_demo",
    "to_radians",
    "write_demo_file",
    "compare_to_skill",
]

#: Values of read_demo_file's ``fmt``.
FORMATS = ("auto", "ur_rtde", "csv", "json", "npz")
#: Values of write_demo_file's ``fmt``.
WRITE_FORMATS = ("json", "csv", "npz")
# RAW_FORMATS (the values of RawDemo.fmt) and UNITS are skillbus.demos.formats', re-exported here.

UR_TIME = "timestamp"
UR_JOINTS = tuple(f"actual_q_{i}" for i in range(N_JOINTS))
CSV_TIMES = ("time", "t")
CSV_JOINT_SETS = (JOINT_NAMES, tuple(f"q{i}" for i in range(N_JOINTS)))
JSON_FORMAT = "skillbus-demo"
JSON_VERSION = 1
_JSON_REQUIRED = ("format", "version", "units", "joint_names", "t", "q")
_JSON_FIELDS = (*_JSON_REQUIRED, "meta")
_NPZ_ARRAYS = ("t", "q", "units")
_EXTENSIONS = {".json": "json", ".npz": "npz", ".csv": "text", ".txt": "text"}
#: RawDemo.meta keys set by the text readers; not written to exported files.
_READER_KEYS = frozenset({"columns", "delimiter", "lines", "header_line", "units_line"})
_UNITS_COMMENT = re.compile(r"#\s*units\s*[:=]\s*(\S*)\s*$", re.IGNORECASE)


class DemoError(SkillbusError, ValueError):
    """A demonstration file or stream is unusable; the message names the file, the line or column, and the problem."""


def _error(source: str, text: str) -> DemoError:
    return DemoError(f"demo '{source}' {text}")


# ------------------------------------------------------------------------ types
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
        File name (basename) or stream key.
    fmt : str
        One of :data:`RAW_FORMATS`: "ur_rtde", "csv", "json", "npz", "stream",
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
            raise _error(self.source,
                         f"has t of shape {t.shape} and q of shape {q.shape}, expected (n,) and (n, {N_JOINTS})")
        if self.units not in UNITS:
            raise _error(self.source, f"has units {self.units!r}, expected 'rad' or 'deg'")
        if self.fmt not in RAW_FORMATS:
            raise _error(self.source, f"has fmt {self.fmt!r}, expected one of {', '.join(RAW_FORMATS)}")
        if not isinstance(self.meta, dict):
            raise _error(self.source, f"has meta of type {type(self.meta).__name__}, expected a dict")
        lines = self.meta.get("lines")
        if lines is not None and len(lines) != t.shape[0]:
            raise _error(self.source, f"has {len(lines)} line numbers in meta['lines'] for {t.shape[0]} samples")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class CheckedDemo:
    """A validated demonstration.

    Attributes
    ----------
    demo : Demonstration
        Radians, t shifted to start at 0, repeated time stamps removed (first kept).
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
        A time step longer than gap_factor x the median step is a gap (dropped samples).
    min_rate, max_rate : float
        Sample rates (Hz, from the median step) outside this range are warned about.
    """

    min_duration: float = 0.5
    min_samples: int = 20
    min_motion: float = 0.02
    max_samples: int = 600_001
    gap_factor: float = 3.0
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


# ---------------------------------------------------------------------- reading
def read_demo_file(path: str | os.PathLike, units: str | None = None, fmt: str = "auto",
                   drop_partial_last_line: bool = False) -> RawDemo:
    """Parse a demonstration file, without judging its contents (see :func:`check_demo`).

    Parameters
    ----------
    path : str or path-like
    units : {"rad", "deg"}, optional
        Units of a file that does not declare them (generic CSV, NPZ without ``units``).
        If the file declares units, the argument must agree.
    fmt : {"auto", "ur_rtde", "csv", "json", "npz"}
        "auto" picks by extension (.json, .npz, .csv, .txt) and, for CSV files, by the
        header: one with a ``timestamp`` or an ``actual_q_*`` column is ur_rtde.
    drop_partial_last_line : bool
        Text files: drop a last line that was cut off (too few fields or a truncated
        number, no newline at the end: what stopping a recorder mid-write leaves)
        instead of refusing the file. The dropped line is reported by check_demo.

    Returns
    -------
    RawDemo

    Raises
    ------
    DemoError
        The file cannot be read or parsed; the message names the file and where.
    """
    path = Path(path)
    source = path.name
    if fmt not in FORMATS:
        raise _error(source, f"cannot be read as fmt={fmt!r}, expected one of {', '.join(FORMATS)}")
    if units is not None and units not in UNITS:
        raise _error(source, f"cannot be read with units={units!r}, expected 'rad', 'deg' or None")
    kind = _EXTENSIONS.get(path.suffix.lower()) if fmt == "auto" else fmt
    if kind is None:
        raise _error(
            source,
            f"has the extension {path.suffix or '(none)'!r}, expected .csv or .txt (ur_rtde or generic CSV), "
            ".json or .npz; or pass fmt",
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _error(source, f"cannot be read: {exc.strerror or exc} ({path})") from exc
    if not data.strip():
        raise _error(source, f"is empty ({len(data)} bytes), expected a demonstration")
    if kind == "npz":
        return _read_npz(data, source, units)
    text = _decode(data, source)
    if kind == "json":
        return _read_json(text, source, units)
    return _read_text(text, source, units, kind, drop_partial_last_line)


def _decode(data: bytes, source: str) -> str:
    nul = data.find(b"\x00")
    if nul >= 0:
        raise _error(source, f"is binary, not text: NUL byte at byte offset {nul}; expected a UTF-8 text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _error(
            source,
            f"is not UTF-8 text: byte 0x{data[exc.start]:02x} at offset {exc.start} cannot be decoded; "
            "expected a UTF-8 text file",
        ) from None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _declared_units(value: str | None, units: str | None, source: str, what: str) -> str:
    """Reconcile the units the file declares (``value``) with the ``units`` argument."""
    if value is not None and units is not None and value != units:
        raise _error(
            source,
            f"declares units '{value}' ({what}) but units={units!r} was passed; "
            "drop the argument or fix the file",
        )
    chosen = value if value is not None else units
    return chosen or ""


def _read_text(text: str, source: str, units: str | None, kind: str,
               drop_partial_last_line: bool = False) -> RawDemo:
    lines = text.split("\n")
    declared, units_line, header_index = None, None, None
    for k, line in enumerate(lines):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            m = _UNITS_COMMENT.match(s)
            if m and declared is None:
                declared, units_line = m.group(1).lower(), k + 1
                if declared not in UNITS:
                    raise _error(
                        source, f"line {k + 1} declares units {m.group(1)!r}, expected '# units: rad' or '# units: deg'"
                    )
            continue
        header_index = k
        break
    if header_index is None:
        raise _error(source, "has no header: it holds only comments; expected a line naming the columns")

    header_text = lines[header_index].strip()
    header_line = header_index + 1
    delimiter = "," if "," in header_text else " "

    def split(s: str) -> list[str]:
        return [f.strip() for f in s.split(",")] if delimiter == "," else s.split()

    names = split(header_text)
    if names[-1] == "" and len(names) > 1:  # a trailing comma
        names = names[:-1]
    shown = header_text if len(header_text) <= 60 else header_text[:57] + "..."
    if all(_is_number(n) for n in names):
        raise _error(
            source,
            f"has no header: line {header_line} is data ({shown!r}); expected a first line naming the columns "
            "(timestamp, actual_q_0..actual_q_5 for ur_rtde; time, q0..q5 or the joint names for CSV)",
        )
    if len(names) == 1:
        hint = next((f" (it looks {d!r}-separated)" for d in ";|" if d in header_text), "")
        raise _error(
            source,
            f"line {header_line}: the header is one column {shown!r}{hint}; expected columns separated by "
            "',' or by white space",
        )
    if "" in names:
        raise _error(source, f"line {header_line}: column {names.index('') + 1} of the header has no name")
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        index.setdefault(name, i)

    if kind == "text":
        kind = "ur_rtde" if UR_TIME in index or any(n.startswith("actual_q_") for n in names) else "csv"
    if kind == "ur_rtde":
        wanted = (UR_TIME, *UR_JOINTS)
        missing = [n for n in wanted if n not in index]
        if missing:
            raise _error(
                source,
                f"has no column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                "(expected timestamp and actual_q_0..actual_q_5)",
            )
        if declared is not None and declared != "rad":
            raise _error(
                source, f"declares units '{declared}' (line {units_line}) but ur_rtde recordings are in radians"
            )
        if units is not None and units != "rad":
            raise _error(source, f"is a ur_rtde recording, in radians, but units={units!r} was passed")
        chosen = "rad"
    else:
        times = [n for n in CSV_TIMES if n in index]
        if not times:
            raise _error(source, "has no time column (expected a column named time or t, in seconds)")
        if len(times) > 1:
            raise _error(source, "has both a 'time' and a 't' column, expected one time column")
        joints = next((s for s in CSV_JOINT_SETS if all(n in index for n in s)), None)
        if joints is None:
            best = max(CSV_JOINT_SETS, key=lambda s: sum(n in index for n in s))
            missing = [n for n in best if n not in index]
            raise _error(
                source,
                f"has no column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                f"(expected {CSV_JOINT_SETS[0][0]}..{CSV_JOINT_SETS[0][-1]} or q0..q5)",
            )
        wanted = (times[0], *joints)
        chosen = _declared_units(declared, units, source, f"line {units_line}")
        if not chosen:
            raise _error(
                source,
                "does not declare its units; add the first line '# units: rad' or '# units: deg', "
                "or pass units='rad' or units='deg'",
            )
    for name in wanted:
        if names.count(name) > 1:
            first = names.index(name)
            second = names.index(name, first + 1)
            raise _error(
                source, f"line {header_line}: column {name} appears twice (columns {first + 1} and {second + 1})"
            )

    cols = [index[n] for n in wanted]
    n_fields = len(names)
    partial = None  # the file line of a cut-off last line that was dropped
    t_values: list[float] = []
    q_values: list[list[float]] = []
    line_numbers: list[int] = []
    for k in range(header_index + 1, len(lines)):
        s = lines[k].strip()
        if not s or s.startswith("#"):
            continue
        fields = split(s)
        last = not any(x.strip() and not x.strip().startswith("#") for x in lines[k + 1:])
        if len(fields) != n_fields:
            if delimiter == "," and len(fields) == n_fields + 1 and fields[-1] == "":
                fields.pop()
            elif last and len(fields) < n_fields and not text.endswith("\n"):
                if drop_partial_last_line:
                    partial = k + 1
                    break
                raise _error(
                    source,
                    f"line {k + 1}, the last, has {len(fields)} fields, expected {n_fields}: it looks cut off (a "
                    "recording stopped mid-line, e.g. by Ctrl-C); drop it with --drop-partial-last-line "
                    "(drop_partial_last_line=True)",
                )
            else:
                raise _error(
                    source,
                    f"line {k + 1} has {len(fields)} fields, expected {n_fields} (one per column of the header "
                    f"on line {header_line})",
                )
        try:
            row = [float(fields[i]) for i in cols]
        except ValueError:
            if last and drop_partial_last_line and not text.endswith("\n"):
                partial = k + 1
                break
            bad = next(i for i in cols if not _is_number(fields[i]))
            raise _error(source, f"line {k + 1}, column {names[bad]}: {fields[bad]!r} is not a number") from None
        t_values.append(row[0])
        q_values.append(row[1:])
        line_numbers.append(k + 1)
    meta: dict[str, Any] = {
        "columns": list(wanted),
        "delimiter": delimiter,
        "lines": line_numbers,
        "header_line": header_line,
    }
    if units_line is not None:
        meta["units_line"] = units_line
    if partial is not None:
        meta["dropped_partial_line"] = partial
    return RawDemo(
        t=np.array(t_values, dtype=np.float64),
        q=np.array(q_values, dtype=np.float64).reshape(-1, N_JOINTS),
        units=chosen,
        source=source,
        fmt=kind,
        meta=meta,
    )


def _json_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _read_json(text: str, source: str, units: str | None) -> RawDemo:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _error(source, f"is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except RecursionError:
        raise _error(source, "nests JSON arrays or objects too deeply, expected the flat skillbus-demo layout") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise _error(source, f"is not usable JSON ({exc})") from None
    layout = "an object with fields " + ", ".join(_JSON_REQUIRED) + " (and optionally meta)"
    if not isinstance(data, dict):
        raise _error(source, f"holds a JSON {type(data).__name__}, expected {layout}")
    unknown = sorted(set(data) - set(_JSON_FIELDS))
    if unknown:
        raise _error(source, f"has the unknown field '{unknown[0]}', expected only {', '.join(_JSON_FIELDS)}")
    for key in _JSON_REQUIRED:
        if key not in data:
            raise _error(source, f"has no field '{key}', expected {layout}")
    if data["format"] != JSON_FORMAT:
        raise _error(source, f"field 'format' is {data['format']!r}, expected '{JSON_FORMAT}'")
    version = data["version"]
    if isinstance(version, bool) or version != JSON_VERSION or not isinstance(version, int):
        raise _error(source, f"field 'version' is {version!r}, expected {JSON_VERSION}")
    if data["units"] not in UNITS:
        raise _error(source, f"field 'units' is {data['units']!r}, expected 'rad' or 'deg'")
    if data["joint_names"] != list(JOINT_NAMES):
        raise _error(
            source, f"field 'joint_names' is {data['joint_names']!r}, expected {list(JOINT_NAMES)} (in this order)"
        )
    t, q = data["t"], data["q"]
    if not isinstance(t, list):
        raise _error(source, f"field 't' is a {type(t).__name__}, expected a list of times (s)")
    for i, x in enumerate(t):
        if not _json_number(x):
            raise _error(source, f"field 't[{i}]' is {x!r}, expected a number")
    if not isinstance(q, list):
        raise _error(source, f"field 'q' is a {type(q).__name__}, expected a list of rows of {N_JOINTS} joint "
                             "positions")
    if len(q) != len(t):
        raise _error(source, f"field 'q' has {len(q)} rows but field 't' has {len(t)} times, expected one row per time")
    for i, row in enumerate(q):
        if not isinstance(row, list):
            raise _error(source, f"field 'q[{i}]' is {row!r}, expected a list of {N_JOINTS} joint positions")
        if len(row) != N_JOINTS:
            raise _error(source, f"field 'q[{i}]' has {len(row)} values, expected {N_JOINTS} (one per joint in "
                                 "joint_names)")
        for j, x in enumerate(row):
            if not _json_number(x):
                raise _error(source, f"field 'q[{i}][{j}]' is {x!r}, expected a number")
    meta = data.get("meta", {})
    if not isinstance(meta, dict):
        raise _error(source, f"field 'meta' is a {type(meta).__name__}, expected an object")
    reserved = sorted(set(meta) & _READER_KEYS)
    if reserved:
        raise _error(source, f"field 'meta.{reserved[0]}' is reserved (set by the text readers), rename it")
    chosen = _declared_units(data["units"], units, source, "field 'units'")
    try:
        t_arr = np.array(t, dtype=np.float64)
        q_arr = np.array(q, dtype=np.float64).reshape(-1, N_JOINTS)
    except OverflowError:
        raise _error(source, "has a number in field 't' or 'q' too large for a float") from None
    return RawDemo(t=t_arr, q=q_arr, units=chosen, source=source, fmt="json", meta=dict(meta))


# What a corrupt zip or .npy member can raise while numpy reads it.
_ZIP_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, NotImplementedError, zlib.error, RuntimeError,
               KeyError, MemoryError, SyntaxError)


def _check_npz_headers(data: bytes, source: str, expected: str) -> None:
    """Refuse members whose .npy header declares more data than the member holds.

    numpy allocates the declared shape before reading; a 200-byte file may declare
    terabytes. The uncompressed size in the zip directory bounds what can be real.
    """
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            for info in archive.infolist():
                with archive.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                              else np.lib.format.read_array_header_2_0)(member)
                shape, _, dtype = header
                if dtype.hasobject:
                    continue  # refused when loaded: allow_pickle=False
                declared = math.prod(shape) * dtype.itemsize
                if declared > info.file_size or math.prod(shape) > N_JOINTS * DemoLimits().max_samples:
                    raise _error(source, f"array '{info.filename}' declares shape {shape} ({declared} bytes) but the "
                                         f"archive holds {info.file_size} bytes for it; {expected}")
    except DemoError:
        raise
    except Exception as exc:  # a corrupt archive or .npy header, whatever the parser raises (even SyntaxError)
        raise _error(source, f"is not a numpy .npz archive ({type(exc).__name__}: {exc}); {expected}") from None


def _read_npz(data: bytes, source: str, units: str | None) -> RawDemo:
    expected = f"expected an .npz archive with arrays t (n,) and q (n, {N_JOINTS}) and optionally units"
    if data.startswith(b"\x93NUMPY"):
        raise _error(source, f"is a single .npy array, not an .npz archive; {expected}")
    if not data.startswith(b"PK"):
        raise _error(source, f"is not a numpy .npz archive (no zip signature); {expected}")
    _check_npz_headers(data, source, expected)
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
    except _ZIP_ERRORS as exc:
        raise _error(source, f"is not a numpy .npz archive ({exc}); {expected}") from None
    with archive:
        names = list(archive.files)
        unknown = [n for n in names if n not in _NPZ_ARRAYS]
        if unknown:
            raise _error(source, f"has the unexpected array '{unknown[0]}', expected only t, q and units")
        arrays = {}
        for key in ("t", "q", "units"):
            if key not in names:
                if key == "units":
                    continue
                have = ", ".join(names) if names else "no arrays"
                raise _error(source, f"has no array '{key}' (it holds {have}); {expected}")
            try:
                arrays[key] = archive[key]
            except _ZIP_ERRORS as exc:
                raise _error(source, f"array '{key}' cannot be loaded ({exc}); {expected}") from None
    t, q = arrays["t"], arrays["q"]
    for key, arr in (("t", t), ("q", q)):
        if arr.dtype.kind not in "fiu":
            raise _error(source, f"array '{key}' has dtype {arr.dtype}, expected numbers (float64)")
    if t.ndim != 1:
        raise _error(source, f"array 't' has shape {t.shape}, expected (n,)")
    if q.shape != (t.shape[0], N_JOINTS):
        raise _error(source,
                     f"array 'q' has shape {q.shape}, expected ({t.shape[0]}, {N_JOINTS}) (one row per time in t)")
    declared = None
    if "units" in arrays:
        u = arrays["units"]
        value = None
        if u.ndim == 0 and u.dtype.kind in "US":
            value = u[()].decode("ascii", "replace") if u.dtype.kind == "S" else str(u[()])
        if value not in UNITS:
            raise _error(source, f"array 'units' is {u!r}, expected a 0-d string array 'rad' or 'deg'")
        declared = value
    chosen = _declared_units(declared, units, source, "array 'units'")
    if not chosen:
        raise _error(
            source,
            "does not declare its units; add a 0-d string array units ('rad' or 'deg') or pass units='rad' "
            "or units='deg'",
        )
    return RawDemo(t=t, q=q, units=chosen, source=source, fmt="npz", meta={})


# --------------------------------------------------------------------- checking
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
    raise _error(raw.source, f"has units {raw.units!r}, expected 'rad' or 'deg'")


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


def check_demo(raw: RawDemo, limits: DemoLimits = DemoLimits()) -> CheckedDemo:
    """Validate a recorded demonstration and convert it for learning.

    Errors: no samples, too many, a NaN or inf, time going backwards, a joint outside the
    UR5 limits (skillbus.robot.sim.joint_limits, after converting degrees), too few samples,
    too short, too little motion. Warnings (repaired or noticed): repeated time stamps
    (the repeats are dropped, the first sample of each time kept; repeats with other joint
    values are reported as stale time stamps), gaps (steps longer than
    ``limits.gap_factor`` x the median step), a sample rate outside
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
        raise _error(src, f"has no samples{after}, expected at least {limits.min_samples}")
    if n > limits.max_samples:
        raise _error(src, f"has {n} samples, more than the {limits.max_samples} allowed (DemoLimits.max_samples)")

    # 1. every value finite
    bad_t = ~np.isfinite(t)
    bad_q = ~np.isfinite(raw.q)
    bad = np.flatnonzero(bad_t | bad_q.any(axis=1))
    if bad.size:
        i = int(bad[0])
        j = -1 if bad_t[i] else int(np.argmax(bad_q[i]))
        value = float(t[i] if j < 0 else raw.q[i, j])
        raise _error(src, f"{_at(raw, i, j)} is {value!r}, expected a finite number")

    # 2. time never going backwards
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if back.size:
        i = int(back[0]) + 1
        raise _error(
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
            hint = ("; every value is within the limits if read as degrees: if the file is in degrees, declare "
                    "'# units: deg' or pass --units deg")
        raise _error(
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
        raise _error(src, f"time stamps run from {float(t[0])!r} to {float(t[-1])!r} s, a span a float cannot "
                          "hold; expected seconds")
    warnings = []
    if "dropped_partial_line" in raw.meta:
        warnings.append(f"demo '{src}': dropped line {raw.meta['dropped_partial_line']}, the last, cut off mid-line")
    repeats = np.flatnonzero(np.diff(ts) == 0) + 1
    keep = np.ones(n, dtype=bool)
    keep[repeats] = False
    if repeats.size:
        # A repeat with the same joint values is a sample recorded twice; one with other
        # values is a new sample under a stale time stamp (the recorder read the clock
        # late). Both are dropped, the first sample of each time kept; they are told apart.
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
            f"dropped {'them' if repeats.size > 1 else 'it'}, keeping the first sample of each time"
        )
    kept = np.flatnonzero(keep)
    t_kept = ts[kept]
    q_kept = q[kept]

    # 5. long enough, and moving
    m = int(kept.size)
    duration = float(t_kept[-1] - t_kept[0])
    if m < limits.min_samples:
        raise _error(
            src,
            f"has {m} samples{' with distinct time stamps' if repeats.size else ''} over {duration:.3f} s, "
            f"expected at least {limits.min_samples} (DemoLimits.min_samples)",
        )
    if duration < limits.min_duration:
        raise _error(
            src,
            f"is too short: it lasts {duration:.3f} s ({m} samples), expected at least {limits.min_duration:g} s "
            "(DemoLimits.min_duration)",
        )
    ranges = q_kept.max(axis=0) - q_kept.min(axis=0)
    j = int(np.argmax(ranges))
    if ranges[j] < limits.min_motion:
        raise _error(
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
                f"{speed:.3g} deg/s would be an ordinary speed: it looks like degrees; if so, declare "
                "'# units: deg' or pass --units deg"
            )
    gaps = np.flatnonzero(steps > limits.gap_factor * median)
    if gaps.size:
        k = int(gaps[np.argmax(steps[gaps])])
        warnings.append(
            f"demo '{src}' has {gaps.size} gap{'s' if gaps.size > 1 else ''} (dropped samples?): "
            f"step{'s' if gaps.size > 1 else ''} longer than {limits.gap_factor:g} x the median step of "
            f"{median * 1e3:.1f} ms, the largest {steps[k] * 1e3:.1f} ms after {_where(raw, int(kept[k]))}"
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
            "rate_hz": float(rate),
        },
    )
    return CheckedDemo(demo=demo, raw=raw, warnings=tuple(warnings))


# ---------------------------------------------------------------------- writing
def write_demo_file(raw: RawDemo, path: str | os.PathLike, fmt: str) -> None:
    """Export a recorded demonstration; :func:`read_demo_file` reads back t, q and units exactly.

    Parameters
    ----------
    raw : RawDemo
    path : str or path-like
        Written through a temporary file and an atomic rename.
    fmt : {"json", "csv", "npz"}
        json: the skillbus-demo layout; ``raw.meta`` (except the text readers' keys) is
        its "meta" and must be JSON-serialisable. csv: ``# units: ...``, then
        ``time,shoulder_pan_joint,...,wrist_3_joint``, floats as repr() (exact); no meta.
        npz: arrays t, q and units; no meta.
    """
    path = Path(path)
    if fmt not in WRITE_FORMATS:
        raise _error(raw.source, f"cannot be written as fmt={fmt!r}, expected one of {', '.join(WRITE_FORMATS)}")
    if fmt == "json":
        meta = {k: v for k, v in raw.meta.items() if k not in _READER_KEYS}
        doc = {
            "format": JSON_FORMAT,
            "version": JSON_VERSION,
            "units": raw.units,
            "joint_names": list(JOINT_NAMES),
            "t": raw.t.tolist(),
            "q": raw.q.tolist(),
            "meta": meta,
        }
        try:
            data = json.dumps(doc).encode()
        except (TypeError, ValueError) as exc:
            raise _error(raw.source, f"cannot be written to JSON: its meta is not JSON data ({exc})") from None
    elif fmt == "csv":
        out = [f"# units: {raw.units}", ",".join(("time", *JOINT_NAMES))]
        for t, row in zip(raw.t.tolist(), raw.q.tolist()):
            out.append(",".join(repr(x) for x in (t, *row)))
        data = ("\n".join(out) + "\n").encode()
    else:
        buf = io.BytesIO()
        np.savez(buf, t=raw.t, q=raw.q, units=np.array(raw.units))
        data = buf.getvalue()
    try:
        atomic_write(path, data)
    except OSError as exc:
        raise _error(raw.source, f"cannot be written to {path}: {exc.strerror or exc}") from exc


# -------------------------------------------------------------------- comparing
def compare_to_skill(demo: Demonstration, others: Sequence[Demonstration], tol: float = 0.1) -> list[str]:
    """Warnings when a demo does not start or end where the skill's other demos do.

    Parameters
    ----------
    demo : Demonstration
    others : sequence of Demonstration
        The skill's other demonstrations; with none, there is nothing to compare.
    tol : float
        Radians: the largest joint difference to the median start (goal) of ``others``
        that is accepted.

    Returns
    -------
    list of str, empty when the start and the goal are both within ``tol``.
    """
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol is {tol!r}, expected a positive number (rad)")
    if not others:
        return []
    name = demo.source or "(unnamed)"
    warnings = []
    for label, row in (("start", 0), ("goal", -1)):
        median = np.median(np.stack([o.q[row] for o in others]), axis=0)
        diff = np.abs(demo.q[row] - median)
        j = int(np.argmax(diff))
        if diff[j] > tol:
            warnings.append(
                f"demo '{name}' {'starts' if row == 0 else 'ends'} {diff[j]:.3f} rad from the median {label} of "
                f"the other {len(others)} demo{'s' if len(others) > 1 else ''} ({JOINT_NAMES[j]}: "
                f"{demo.q[row, j]:.3f} rad against {median[j]:.3f} rad), expected within {tol:g} rad"
            )
    return warnings
