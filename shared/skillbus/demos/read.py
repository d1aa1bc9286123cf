"""Reading demonstration files: :func:`read_demo_file` parses a file into a
:class:`~skillbus.demos.raw.RawDemo`, exactly as recorded (times as the recorder wrote
them, joint positions in the file's units); it fails on files it cannot parse, and judges
nothing else (:func:`skillbus.demos.check.check_demo` does). Every error is a
:class:`~skillbus.demos.raw.DemoError` whose message names the file, the line (text
files) or the sample (JSON, NPZ), the column, and what was expected.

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
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.demos.check import DemoLimits
from skillbus.demos.formats import UNITS
from skillbus.demos.raw import READER_KEYS, DemoError, RawDemo, demo_error, plural
from skillbus.robot.model import JOINT_NAMES, N_JOINTS

__all__ = ["FORMATS", "JSON_FORMAT", "JSON_VERSION", "read_demo_file"]

#: Values of read_demo_file's ``fmt``.
FORMATS = ("auto", "ur_rtde", "csv", "json", "npz")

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
_UNITS_COMMENT = re.compile(r"#\s*units\s*[:=]\s*(\S*)\s*$", re.IGNORECASE)


def read_demo_file(path: str | os.PathLike, units: str | None = None, fmt: str = "auto",
                   drop_partial_last_line: bool = False, source: str | None = None) -> RawDemo:
    """Parse a demonstration file, without judging its contents (see :func:`~skillbus.demos.check.check_demo`).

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
        Text files: drop a last line that was cut off instead of refusing the file. A
        last line without a final newline is cut off when it has too few fields, when
        its last field is not a number, or when its last number is shorter than every
        other line's in that column (fewer decimals or significant digits; by two or
        more where the column's width varies, as Python's shortest floats do) or changes
        the column's step by more than 10 times any other line does: a recorder
        stopped mid-write, or a log cut at a buffer boundary (real RTDE logs end at
        4 KiB boundaries, e.g. "3.3" for 3.3577656745910645). A last line whose fields
        are complete is data, with or without its newline. The dropped line, and why,
        is reported by check_demo (``meta["dropped_partial_line"]``, ``meta["partial_reason"]``).
    source : str, optional
        The demo's source (default: the file's name); ``skillbus demos import`` passes
        the path as given, relative to where it runs or absolute.

    Returns
    -------
    RawDemo

    Raises
    ------
    DemoError
        The file cannot be read or parsed; the message names the file and where.
    """
    path = Path(path)
    source = source or path.name
    if fmt not in FORMATS:
        raise demo_error(source, f"cannot be read as fmt={fmt!r}, expected one of {', '.join(FORMATS)}")
    if units is not None and units not in UNITS:
        raise demo_error(source, f"cannot be read with units={units!r}, expected 'rad', 'deg' or None")
    kind = _EXTENSIONS.get(path.suffix.lower()) if fmt == "auto" else fmt
    if kind is None:
        raise demo_error(
            source,
            f"has the extension {path.suffix or '(none)'!r}, expected .csv or .txt (ur_rtde or generic CSV), "
            ".json or .npz; or pass fmt",
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise demo_error(source, f"cannot be read: {exc.strerror or exc} ({path})") from exc
    if not data.strip():
        raise demo_error(source, f"is empty ({len(data)} bytes), expected a demonstration")
    if kind == "npz":
        return _read_npz(data, source, units)
    text = _decode(data, source)
    if kind == "json":
        return _read_json(text, source, units)
    return _read_text(text, source, units, kind, drop_partial_last_line)


def _decode(data: bytes, source: str) -> str:
    nul = data.find(b"\x00")
    if nul >= 0:
        raise demo_error(source, f"is binary, not text: NUL byte at byte offset {nul}; expected a UTF-8 text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise demo_error(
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


def _digits(field: str) -> tuple[int, int]:
    """(decimals, significant digits) of a number as written: "-0.0350" -> (4, 3), "253" -> (0, 3)."""
    mantissa = field.lower().split("e")[0].lstrip("+-")
    whole, _, decimals = mantissa.partition(".")
    return len(decimals), len((whole + decimals).lstrip("0"))


def _cut_number(field: str, others: list[str], column: str) -> str:
    """Why the last field of a last line without a newline looks cut short ("" if it does not).

    ``others`` are the same column's fields on the lines before. Cut: fewer decimals or
    significant digits than every other line (by two or more where the other lines'
    counts vary, as the shortest float repr's do: a measured double is written with
    15-17 digits, rarely fewer), or a value that changes the column's step by more than
    10 times any other line does.
    """
    if not others or not _is_number(field):
        return ""
    mine = _digits(field)
    theirs = [_digits(f) for f in others]
    for m, what in enumerate(("decimal", "significant digit")):
        counts = [d[m] for d in theirs]
        lo, fixed = min(counts), min(counts) == max(counts)
        if mine[m] < lo - (0 if fixed else 1):
            return (f"its last field {field!r} (column {column}) has {plural(mine[m], what)} "
                    f"where every other line has {lo if fixed else f'at least {lo}'}")
    if len(others) < 3:
        return ""
    try:
        values = np.array([float(f) for f in [*others[-1000:], field]])
    except ValueError:
        return ""
    if not np.all(np.isfinite(values)):
        return ""
    change = np.abs(np.diff(values, 2))  # how much each line changes the column's step
    usual = float(change[:-1].max())
    if usual > 0 and change[-1] > 10 * usual:
        return (f"its last field {field!r} (column {column}) changes the column's step by {change[-1]:.3g}, more "
                f"than 10 times any other line does (at most {usual:.3g})")
    return ""


def _declared_units(value: str | None, units: str | None, source: str, what: str) -> str:
    """Reconcile the units the file declares (``value``) with the ``units`` argument."""
    if value is not None and units is not None and value != units:
        raise demo_error(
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
                    raise demo_error(
                        source, f"line {k + 1} declares units {m.group(1)!r}, expected '# units: rad' or '# units: deg'"
                    )
            continue
        header_index = k
        break
    if header_index is None:
        raise demo_error(source, "has no header: it holds only comments; expected a line naming the columns")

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
        raise demo_error(
            source,
            f"has no header: line {header_line} is data ({shown!r}); expected a first line naming the columns "
            "(timestamp, actual_q_0..actual_q_5 for ur_rtde; time, q0..q5 or the joint names for CSV)",
        )
    if len(names) == 1:
        hint = next((f" (it looks {d!r}-separated)" for d in ";|" if d in header_text), "")
        raise demo_error(
            source,
            f"line {header_line}: the header is one column {shown!r}{hint}; expected columns separated by "
            "',' or by white space",
        )
    if "" in names:
        raise demo_error(source, f"line {header_line}: column {names.index('') + 1} of the header has no name")
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        index.setdefault(name, i)

    if kind == "text":
        kind = "ur_rtde" if UR_TIME in index or any(n.startswith("actual_q_") for n in names) else "csv"
    if kind == "ur_rtde":
        wanted = (UR_TIME, *UR_JOINTS)
        missing = [n for n in wanted if n not in index]
        if missing:
            raise demo_error(
                source,
                f"has no column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                "(expected timestamp and actual_q_0..actual_q_5)",
            )
        if declared is not None and declared != "rad":
            raise demo_error(
                source, f"declares units '{declared}' (line {units_line}) but ur_rtde recordings are in radians"
            )
        if units is not None and units != "rad":
            raise demo_error(source, f"is a ur_rtde recording, in radians, but units={units!r} was passed")
        chosen = "rad"
    else:
        times = [n for n in CSV_TIMES if n in index]
        if not times:
            raise demo_error(source, "has no time column (expected a column named time or t, in seconds)")
        if len(times) > 1:
            raise demo_error(source, "has both a 'time' and a 't' column, expected one time column")
        joints = next((s for s in CSV_JOINT_SETS if all(n in index for n in s)), None)
        if joints is None:
            best = max(CSV_JOINT_SETS, key=lambda s: sum(n in index for n in s))
            missing = [n for n in best if n not in index]
            raise demo_error(
                source,
                f"has no column{'s' if len(missing) > 1 else ''} {', '.join(missing)} "
                f"(expected {CSV_JOINT_SETS[0][0]}..{CSV_JOINT_SETS[0][-1]} or q0..q5)",
            )
        wanted = (times[0], *joints)
        chosen = _declared_units(declared, units, source, f"line {units_line}")
        if not chosen:
            raise demo_error(
                source,
                "does not declare its units; add the first line '# units: rad' or '# units: deg', "
                "or pass units='rad' or units='deg'",
            )
    for name in wanted:
        if names.count(name) > 1:
            first = names.index(name)
            second = names.index(name, first + 1)
            raise demo_error(
                source, f"line {header_line}: column {name} appears twice (columns {first + 1} and {second + 1})"
            )

    cols = [index[n] for n in wanted]
    n_fields = len(names)
    unfinished = not text.endswith("\n")  # no final newline: the last line may be cut off
    cut_advice = ("a recording stopped mid-write, or a log cut at a buffer boundary (real RTDE logs end at 4 KiB "
                  "boundaries); drop it with --drop-partial-last-line (drop_partial_last_line=True)")
    partial = None  # the file line of a cut-off last line that was dropped
    reason = ""
    t_values: list[float] = []
    q_values: list[list[float]] = []
    line_numbers: list[int] = []
    last_fields: list[str] = []  # each data line's last field, to judge a cut last line by
    for k in range(header_index + 1, len(lines)):
        s = lines[k].strip()
        if not s or s.startswith("#"):
            continue
        fields = split(s)
        last = unfinished and not any(x.strip() and not x.strip().startswith("#") for x in lines[k + 1:])
        if len(fields) != n_fields:
            if delimiter == "," and len(fields) == n_fields + 1 and fields[-1] == "":
                fields.pop()
            elif last and len(fields) < n_fields:
                reason = (f"it has {len(fields)} of {n_fields} fields and no final newline: cut off mid-line")
                if drop_partial_last_line:
                    partial = k + 1
                    break
                raise demo_error(
                    source,
                    f"line {k + 1}, the last, has {plural(len(fields), 'field')}, expected {n_fields}: it looks cut off (a "
                    "recording stopped mid-line, e.g. by Ctrl-C); drop it with --drop-partial-last-line "
                    "(drop_partial_last_line=True)",
                )
            else:
                raise demo_error(
                    source,
                    f"line {k + 1} has {plural(len(fields), 'field')}, expected {n_fields} (one per column of the header "
                    f"on line {header_line})",
                )
        if last:
            cut = _cut_number(fields[-1], last_fields, names[n_fields - 1])
            if cut:
                reason = f"it has no final newline, and {cut}: cut off inside its last number"
                if drop_partial_last_line:
                    partial = k + 1
                    break
                raise demo_error(source, f"line {k + 1}, the last, looks cut off inside its last number: it has no "
                                         f"final newline, and {cut}; {cut_advice}")
        try:
            row = [float(fields[i]) for i in cols]
        except ValueError:
            bad = next(i for i in cols if not _is_number(fields[i]))
            if last and bad == n_fields - 1:
                reason = (f"it has no final newline, and its last field {fields[bad]!r} (column {names[bad]}) is not "
                          "a number: cut off inside it")
                if drop_partial_last_line:
                    partial = k + 1
                    break
                raise demo_error(source, f"line {k + 1}, the last, looks cut off: column {names[bad]}: "
                                         f"{fields[bad]!r} is not a number and the file has no final newline; "
                                         f"{cut_advice}") from None
            raise demo_error(source, f"line {k + 1}, column {names[bad]}: {fields[bad]!r} is not a number") from None
        t_values.append(row[0])
        q_values.append(row[1:])
        line_numbers.append(k + 1)
        last_fields.append(fields[-1])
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
        meta["partial_reason"] = reason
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
        raise demo_error(source, f"is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except RecursionError:
        raise demo_error(source,
                         "nests JSON arrays or objects too deeply, expected the flat skillbus-demo layout") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise demo_error(source, f"is not usable JSON ({exc})") from None
    layout = "an object with fields " + ", ".join(_JSON_REQUIRED) + " (and optionally meta)"
    if not isinstance(data, dict):
        raise demo_error(source, f"holds a JSON {type(data).__name__}, expected {layout}")
    unknown = sorted(set(data) - set(_JSON_FIELDS))
    if unknown:
        raise demo_error(source, f"has the unknown field '{unknown[0]}', expected only {', '.join(_JSON_FIELDS)}")
    for key in _JSON_REQUIRED:
        if key not in data:
            raise demo_error(source, f"has no field '{key}', expected {layout}")
    if data["format"] != JSON_FORMAT:
        raise demo_error(source, f"field 'format' is {data['format']!r}, expected '{JSON_FORMAT}'")
    version = data["version"]
    if isinstance(version, bool) or version != JSON_VERSION or not isinstance(version, int):
        raise demo_error(source, f"field 'version' is {version!r}, expected {JSON_VERSION}")
    if data["units"] not in UNITS:
        raise demo_error(source, f"field 'units' is {data['units']!r}, expected 'rad' or 'deg'")
    if data["joint_names"] != list(JOINT_NAMES):
        raise demo_error(
            source, f"field 'joint_names' is {data['joint_names']!r}, expected {list(JOINT_NAMES)} (in this order)"
        )
    t, q = data["t"], data["q"]
    if not isinstance(t, list):
        raise demo_error(source, f"field 't' is a {type(t).__name__}, expected a list of times (s)")
    for i, x in enumerate(t):
        if not _json_number(x):
            raise demo_error(source, f"field 't[{i}]' is {x!r}, expected a number")
    if not isinstance(q, list):
        raise demo_error(source, f"field 'q' is a {type(q).__name__}, expected a list of rows of {N_JOINTS} joint "
                                  "positions")
    if len(q) != len(t):
        raise demo_error(source,
                         f"field 'q' has {len(q)} rows but field 't' has {len(t)} times, expected one row per time")
    for i, row in enumerate(q):
        if not isinstance(row, list):
            raise demo_error(source, f"field 'q[{i}]' is {row!r}, expected a list of {N_JOINTS} joint positions")
        if len(row) != N_JOINTS:
            raise demo_error(source, f"field 'q[{i}]' has {plural(len(row), 'value')}, expected {N_JOINTS} (one per joint in "
                                      "joint_names)")
        for j, x in enumerate(row):
            if not _json_number(x):
                raise demo_error(source, f"field 'q[{i}][{j}]' is {x!r}, expected a number")
    meta = data.get("meta", {})
    if not isinstance(meta, dict):
        raise demo_error(source, f"field 'meta' is a {type(meta).__name__}, expected an object")
    reserved = sorted(set(meta) & READER_KEYS)
    if reserved:
        raise demo_error(source, f"field 'meta.{reserved[0]}' is reserved (set by the text readers), rename it")
    chosen = _declared_units(data["units"], units, source, "field 'units'")
    try:
        t_arr = np.array(t, dtype=np.float64)
        q_arr = np.array(q, dtype=np.float64).reshape(-1, N_JOINTS)
    except OverflowError:
        raise demo_error(source, "has a number in field 't' or 'q' too large for a float") from None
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
                    raise demo_error(source, f"array '{info.filename}' declares shape {shape} ({declared} bytes) "
                                             f"but the archive holds {info.file_size} bytes for it; {expected}")
    except DemoError:
        raise
    except Exception as exc:  # a corrupt archive or .npy header, whatever the parser raises (even SyntaxError)
        raise demo_error(source, f"is not a numpy .npz archive ({type(exc).__name__}: {exc}); {expected}") from None


def _read_npz(data: bytes, source: str, units: str | None) -> RawDemo:
    expected = f"expected an .npz archive with arrays t (n,) and q (n, {N_JOINTS}) and optionally units"
    if data.startswith(b"\x93NUMPY"):
        raise demo_error(source, f"is a single .npy array, not an .npz archive; {expected}")
    if not data.startswith(b"PK"):
        raise demo_error(source, f"is not a numpy .npz archive (no zip signature); {expected}")
    _check_npz_headers(data, source, expected)
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
    except _ZIP_ERRORS as exc:
        raise demo_error(source, f"is not a numpy .npz archive ({exc}); {expected}") from None
    with archive:
        names = list(archive.files)
        unknown = [n for n in names if n not in _NPZ_ARRAYS]
        if unknown:
            raise demo_error(source, f"has the unexpected array '{unknown[0]}', expected only t, q and units")
        arrays = {}
        for key in ("t", "q", "units"):
            if key not in names:
                if key == "units":
                    continue
                have = ", ".join(names) if names else "no arrays"
                raise demo_error(source, f"has no array '{key}' (it holds {have}); {expected}")
            try:
                arrays[key] = archive[key]
            except _ZIP_ERRORS as exc:
                raise demo_error(source, f"array '{key}' cannot be loaded ({exc}); {expected}") from None
    t, q = arrays["t"], arrays["q"]
    for key, arr in (("t", t), ("q", q)):
        if arr.dtype.kind not in "fiu":
            raise demo_error(source, f"array '{key}' has dtype {arr.dtype}, expected numbers (float64)")
    if t.ndim != 1:
        raise demo_error(source, f"array 't' has shape {t.shape}, expected (n,)")
    if q.shape != (t.shape[0], N_JOINTS):
        raise demo_error(source,
                          f"array 'q' has shape {q.shape}, expected ({t.shape[0]}, {N_JOINTS}) (one row per time in t)")
    declared = None
    if "units" in arrays:
        u = arrays["units"]
        value = None
        if u.ndim == 0 and u.dtype.kind in "US":
            value = u[()].decode("ascii", "replace") if u.dtype.kind == "S" else str(u[()])
        if value not in UNITS:
            raise demo_error(source, f"array 'units' is {u!r}, expected a 0-d string array 'rad' or 'deg'")
        declared = value
    chosen = _declared_units(declared, units, source, "array 'units'")
    if not chosen:
        raise demo_error(
            source,
            "does not declare its units; add a 0-d string array units ('rad' or 'deg') or pass units='rad' "
            "or units='deg'",
        )
    return RawDemo(t=t, q=q, units=chosen, source=source, fmt="npz", meta={})

