"""Reading, checking and writing demonstration files (skillbus.demos.read, check, write, compare).

Every file is written into tmp_path the way its recorder writes it: ur_rtde's
startFileRecording (comma separated, fixed 6 decimals), the UR RTDE client's
record.py (space separated, Python floats), generic CSV, skillbus JSON and NPZ.
"""

from __future__ import annotations

import functools
import io
import json
from pathlib import Path

import numpy as np
import pytest

from skillbus.demos.check import CheckedDemo, DemoLimits, check_demo
from skillbus.demos.compare import compare_to_skill
from skillbus.demos.formats import Demonstration
from skillbus.demos.raw import DemoError, RawDemo, to_radians
from skillbus.demos.read import read_demo_file
from skillbus.demos.write import write_demo_file
from skillbus.robot.sim import JOINT_NAMES

START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])
RATE = 125.0
T0 = 3712.456  # a controller timestamp: seconds since the controller booted


def trajectory(duration: float = 3.0, rate: float = RATE, start=START, goal=GOAL) -> tuple[np.ndarray, np.ndarray]:
    """A minimum-jerk motion from start to goal: t (n,), q (n, 6) in rad."""
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    s = t / duration
    profile = 10 * s**3 - 15 * s**4 + 6 * s**5
    return t, start + profile[:, None] * (np.asarray(goal) - np.asarray(start))


# ------------------------------------------------------------ ur_rtde recordings
def _vec(name: str, size: int = 6) -> list[str]:
    return [f"{name}_{i}" for i in range(size)]


# The outputs of a full RTDE recipe, in a non-standard order, actual_q_* in the middle.
RTDE_COLUMNS = [
    "robot_mode",
    *_vec("target_q"),
    *_vec("actual_current"),
    "safety_mode",
    *_vec("target_qd"),
    *_vec("joint_temperatures"),
    "timestamp",
    *_vec("target_qdd"),
    *_vec("actual_TCP_pose"),
    "speed_scaling",
    *_vec("actual_q"),
    *_vec("actual_qd"),
    *_vec("target_current"),
    "actual_execution_time",
    *_vec("actual_TCP_speed"),
    *_vec("actual_TCP_force"),
    *_vec("target_moment"),
    "runtime_state",
    *_vec("target_TCP_pose"),
    *_vec("joint_control_output"),
    "actual_digital_input_bits",
    *_vec("actual_tool_accelerometer", 3),
    "target_speed_fraction",
    "actual_momentum",
    "actual_main_voltage",
    "actual_robot_voltage",
    "actual_robot_current",
    *_vec("actual_joint_voltage"),
    *_vec("joint_mode"),
    "actual_digital_output_bits",
    *_vec("target_TCP_speed"),
]
assert len(RTDE_COLUMNS) > 100 and len(set(RTDE_COLUMNS)) == len(RTDE_COLUMNS)
assert 0.3 < RTDE_COLUMNS.index("actual_q_0") / len(RTDE_COLUMNS) < 0.7


def rtde_value(name: str, i: int, t: np.ndarray, q: np.ndarray) -> float | int:
    """What a UR5 streams for column ``name`` at sample i (plausible, not physical)."""
    base, _, index = name.rpartition("_")
    j = int(index) if index.isdigit() and base else 0
    if name == "timestamp":
        return T0 + t[i]
    if base == "actual_q":
        return q[i, j]
    if base == "target_q":
        return q[min(i + 1, len(q) - 1), j]
    if name in ("robot_mode", "runtime_state"):
        return 7 if name == "robot_mode" else 2
    if name in ("safety_mode", "actual_digital_input_bits", "actual_digital_output_bits") or base == "joint_mode":
        return 1 if name == "safety_mode" else (253 if base == "joint_mode" else 0)
    if name == "speed_scaling" or name == "target_speed_fraction":
        return 1.0
    return 0.01 * ((7 * i + 3 * len(name) + j) % 101) - 0.5


def rtde_lines(t, q, delimiter: str = ",", columns=RTDE_COLUMNS, fixed6: bool = True) -> list[str]:
    """Header and rows as ur_rtde (fixed6, ',') or the RTDE client's record.py (' ') writes them."""

    def fmt(v):
        if isinstance(v, int):
            return str(v)
        return f"{v:.6f}" if fixed6 else repr(float(v))

    rows = [delimiter.join(columns)]
    for i in range(len(t)):
        rows.append(delimiter.join(fmt(rtde_value(c, i, t, q)) for c in columns))
    return rows


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def rounded6(x: np.ndarray) -> np.ndarray:
    return np.vectorize(lambda v: float(f"{v:.6f}"))(x)


# ------------------------------------------------------------------ generic CSV
def csv_lines(
    t, q, units: str | None = "rad", names=JOINT_NAMES, time: str = "time", delimiter: str = ","
) -> list[str]:
    lines = [] if units is None else [f"# units: {units}"]
    lines.append(delimiter.join((time, *names)))
    for ti, row in zip(t.tolist(), q.tolist(), strict=True):
        lines.append(delimiter.join(repr(v) for v in (ti, *row)))
    return lines


def json_doc(t, q, units: str = "rad", **extra) -> dict:
    doc = {
        "format": "skillbus-demo",
        "version": 1,
        "units": units,
        "joint_names": list(JOINT_NAMES),
        "t": t.tolist(),
        "q": q.tolist(),
    }
    doc.update(extra)
    return doc


def write_json(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc))
    return path


def write_npz(path: Path, **arrays) -> Path:
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def load(path, units=None, fmt="auto", limits=None) -> CheckedDemo:
    limits = limits or DemoLimits()
    return check_demo(read_demo_file(path, units=units, fmt=fmt), limits)


# ===================================================================== good files
def test_ur_rtde_comma_recording_full_column_set(tmp_path):
    t, q = trajectory()
    path = write_lines(tmp_path / "pick_01.csv", rtde_lines(t, q, ","))
    raw = read_demo_file(path)
    assert raw.fmt == "ur_rtde" and raw.units == "rad" and raw.source == "pick_01.csv"
    assert raw.meta["columns"] == ["timestamp", *[f"actual_q_{i}" for i in range(6)]]
    assert raw.meta["delimiter"] == ","
    assert raw.meta["lines"] == list(range(2, len(t) + 2))
    # ur_rtde writes 6 decimals; the values are exactly those decimals
    np.testing.assert_array_equal(raw.q, rounded6(q))
    np.testing.assert_array_equal(raw.t, rounded6(T0 + t))
    checked = check_demo(raw)
    assert checked.raw is raw and checked.warnings == ()
    demo = checked.demo
    assert isinstance(demo, Demonstration) and demo.source == "pick_01.csv"
    assert demo.t[0] == 0.0 and demo.t.shape == (376,) and demo.q.shape == (376, 6)
    np.testing.assert_allclose(demo.t, t, atol=2e-6)
    np.testing.assert_allclose(demo.q, q, atol=5e-7)
    assert demo.meta["t0"] == raw.t[0] and demo.meta["fmt"] == "ur_rtde"


def test_ur_rtde_space_recording_columns_found_by_name(tmp_path):
    """record.py: space separated, Python floats; columns in any order (here shuffled)."""
    t, q = trajectory()
    columns = list(np.random.default_rng(3).permutation(RTDE_COLUMNS))
    assert columns.index("actual_q_5") < columns.index("actual_q_0")
    path = write_lines(tmp_path / "pick_02.csv", rtde_lines(t, q, " ", columns=columns, fixed6=False))
    raw = read_demo_file(path)
    assert raw.fmt == "ur_rtde" and raw.meta["delimiter"] == " "
    np.testing.assert_array_equal(raw.q, q)  # repr() floats: exact
    np.testing.assert_array_equal(raw.t, T0 + t)
    demo = check_demo(raw).demo
    np.testing.assert_array_equal(demo.q, q)
    np.testing.assert_array_equal(demo.t, (T0 + t) - (T0 + t[0]))


def test_ur_rtde_tolerates_crlf_and_a_trailing_comma(tmp_path):
    t, q = trajectory()
    lines = [line + "," for line in rtde_lines(t, q, ",")]
    path = tmp_path / "pick_crlf.csv"
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    raw = read_demo_file(path)
    np.testing.assert_array_equal(raw.q, rounded6(q))


@pytest.mark.parametrize("names", [JOINT_NAMES, tuple(f"q{i}" for i in range(6))], ids=["joint_names", "q0_q5"])
@pytest.mark.parametrize("time", ["time", "t"])
def test_generic_csv_in_radians(tmp_path, names, time):
    t, q = trajectory()
    t = t + 0.25  # need not start at 0
    path = write_lines(tmp_path / "reach.csv", csv_lines(t, q, "rad", names=names, time=time))
    raw = read_demo_file(path)
    assert raw.fmt == "csv" and raw.units == "rad"
    assert raw.meta["columns"] == [time, *names] and raw.meta["units_line"] == 1
    np.testing.assert_array_equal(raw.t, t)
    np.testing.assert_array_equal(raw.q, q)
    demo = check_demo(raw).demo
    np.testing.assert_array_equal(demo.q, q)
    np.testing.assert_array_equal(demo.t, t - 0.25)


def test_generic_csv_in_degrees_converted_exactly(tmp_path):
    t, q = trajectory()
    q_deg = np.rad2deg(q)
    path = write_lines(tmp_path / "reach_deg.csv", csv_lines(t, q_deg, "deg"))
    raw = read_demo_file(path)
    assert raw.units == "deg"
    np.testing.assert_array_equal(raw.q, q_deg)  # stored as recorded, in degrees
    demo = check_demo(raw).demo
    np.testing.assert_array_equal(demo.q, np.deg2rad(q_deg))
    np.testing.assert_array_equal(to_radians(raw), np.deg2rad(q_deg))


def test_generic_csv_units_from_the_argument(tmp_path):
    t, q = trajectory()
    path = write_lines(tmp_path / "reach_arg.csv", csv_lines(t, np.rad2deg(q), units=None))
    raw = read_demo_file(path, units="deg")
    assert raw.units == "deg"
    # agreeing with the file's declaration is fine
    path2 = write_lines(tmp_path / "reach_ok.csv", csv_lines(t, q, "rad"))
    assert read_demo_file(path2, units="rad").units == "rad"


def test_json_file(tmp_path):
    t, q = trajectory()
    path = write_json(tmp_path / "wipe.json", json_doc(t, q, "rad", meta={"operator": "ana", "take": 3}))
    raw = read_demo_file(path)
    assert raw.fmt == "json" and raw.units == "rad" and raw.meta == {"operator": "ana", "take": 3}
    np.testing.assert_array_equal(raw.t, t)
    np.testing.assert_array_equal(raw.q, q)
    np.testing.assert_array_equal(check_demo(raw).demo.q, q)


def test_json_in_degrees(tmp_path):
    t, q = trajectory()
    path = write_json(tmp_path / "wipe_deg.json", json_doc(t, np.rad2deg(q), "deg"))
    demo = load(path).demo
    np.testing.assert_array_equal(demo.q, np.deg2rad(np.rad2deg(q)))


def test_npz_file(tmp_path):
    t, q = trajectory()
    path = write_npz(tmp_path / "place.npz", t=t, q=q, units=np.array("rad"))
    raw = read_demo_file(path)
    assert raw.fmt == "npz" and raw.units == "rad"
    np.testing.assert_array_equal(raw.q, q)
    # without a units array, the argument gives them
    path2 = write_npz(tmp_path / "place_bare.npz", t=t, q=np.rad2deg(q))
    raw2 = read_demo_file(path2, units="deg")
    np.testing.assert_array_equal(check_demo(raw2).demo.q, np.deg2rad(np.rad2deg(q)))


def test_raw_demo_copies_its_inputs_and_to_radians_does_not_mutate():
    t, q = trajectory()
    q_deg = np.rad2deg(q)
    before = q_deg.copy()
    raw = RawDemo(t=t, q=q_deg, units="deg", source="stream/ur5/1", fmt="stream", meta={})
    q_deg[0, 0] = 99.0
    np.testing.assert_array_equal(raw.q, before)
    rad = to_radians(raw)
    rad[:] = 0
    np.testing.assert_array_equal(raw.q, before)


# ================================================================ auto-detection
@pytest.mark.parametrize(
    "name, kind",
    [
        ("a.csv", "ur_rtde"),
        ("b.txt", "ur_rtde"),
        ("c.csv", "csv"),
        ("d.TXT", "csv"),
        ("e.json", "json"),
        ("f.npz", "npz"),
    ],
)
def test_auto_detection(tmp_path, name, kind):
    t, q = trajectory()
    path = tmp_path / name
    if name in ("a.csv", "b.txt"):
        write_lines(path, rtde_lines(t, q, "," if name == "a.csv" else " "))
    elif name in ("c.csv", "d.TXT"):
        write_lines(path, csv_lines(t, q))
    elif kind == "json":
        write_json(path, json_doc(t, q))
    else:
        write_npz(path, t=t, q=q, units=np.array("rad"))
    assert read_demo_file(path).fmt == kind


def test_explicit_fmt_overrides_the_extension(tmp_path):
    t, q = trajectory()
    path = write_lines(tmp_path / "take.log", csv_lines(t, q))
    with pytest.raises(DemoError, match=r"demo 'take.log' has the extension '.log'"):
        read_demo_file(path)
    assert read_demo_file(path, fmt="csv").fmt == "csv"
    rtde = write_lines(tmp_path / "take.rtde", rtde_lines(t, q))
    assert read_demo_file(rtde, fmt="ur_rtde").fmt == "ur_rtde"
    with pytest.raises(DemoError, match=r"has no time column"):
        read_demo_file(rtde, fmt="csv")
    with pytest.raises(DemoError, match=r"fmt='xlsx', expected one of auto, ur_rtde, csv, json, npz"):
        read_demo_file(path, fmt="xlsx")
    with pytest.raises(DemoError, match=r"units='radians', expected 'rad', 'deg' or None"):
        read_demo_file(path, units="radians")


# ===================================================================== exporting
def _sources(tmp_path) -> dict[str, RawDemo]:
    t, q = trajectory()
    q_odd = q.copy()
    q_odd[5] = [0.1 + 0.2, -0.0, 1e-310, 1 / 3, -2 / 3, 5e-324]  # awkward floats
    return {
        "ur_rtde": read_demo_file(write_lines(tmp_path / "rec.csv", rtde_lines(t, q))),
        "csv_deg": read_demo_file(write_lines(tmp_path / "deg.csv", csv_lines(t, np.rad2deg(q), "deg"))),
        "odd": RawDemo(t=T0 + t, q=q_odd, units="rad", source="odd", fmt="stream", meta={"key": "demo/ur5/odd"}),
    }


@pytest.mark.parametrize("fmt", ["json", "csv", "npz"])
def test_export_round_trips_bit_for_bit(tmp_path, fmt):
    for label, raw in _sources(tmp_path).items():
        out = tmp_path / f"export_{label}.{fmt}"
        write_demo_file(raw, out, fmt)
        back = read_demo_file(out)
        assert back.fmt == fmt and back.units == raw.units and back.source == out.name
        assert back.t.tobytes() == raw.t.tobytes(), label
        assert back.q.tobytes() == raw.q.tobytes(), label
        # and again: the export of the export is the same file (csv, json)
        if fmt != "npz":
            again = tmp_path / f"again_{label}.{fmt}"
            write_demo_file(back, again, fmt)
            assert again.read_bytes() == out.read_bytes()
    assert not list(tmp_path.glob(".*.tmp"))  # no temporary files left


def test_export_json_keeps_provenance_not_reader_bookkeeping(tmp_path):
    raws = _sources(tmp_path)
    write_demo_file(raws["odd"], tmp_path / "odd.json", "json")
    assert read_demo_file(tmp_path / "odd.json").meta == {"key": "demo/ur5/odd"}
    write_demo_file(raws["ur_rtde"], tmp_path / "rec.json", "json")
    assert json.loads((tmp_path / "rec.json").read_text())["meta"] == {}
    bad = RawDemo(t=raws["odd"].t, q=raws["odd"].q, units="rad", source="odd", fmt="stream", meta={"x": object()})
    with pytest.raises(DemoError, match=r"demo 'odd' cannot be written to JSON"):
        write_demo_file(bad, tmp_path / "bad.json", "json")
    with pytest.raises(DemoError, match=r"demo 'odd' cannot be written as fmt='toml'"):
        write_demo_file(raws["odd"], tmp_path / "odd.toml", "toml")


# ================================================== repaired: repeats and gaps
def test_repeated_time_stamps_are_stored_and_skipped_for_learning(tmp_path):
    t, q = trajectory()
    lines = rtde_lines(t, q, ",", fixed6=False)
    # the controller repeated samples 50 and 200 (rows are lines i + 2), the repeat with other joint values
    row50 = lines[51].split(",")
    qi = RTDE_COLUMNS.index("actual_q_0")
    row50[qi] = repr(float(q[50, 0] + 0.01))
    lines.insert(52, ",".join(row50))  # line 53: same time as line 52
    lines.insert(203, lines[202])  # line 204 repeats line 203 (sample 200 after the insert shift)
    path = write_lines(tmp_path / "pick_rep.csv", lines)
    checked = load(path)
    assert len(checked.raw.t) == len(t) + 2
    assert len(checked.demo.t) == len(t)
    np.testing.assert_array_equal(checked.demo.q, q)  # first sample of each time kept
    assert np.all(np.diff(checked.demo.t) > 0)
    (warning,) = checked.warnings
    assert "demo 'pick_rep.csv' has 2 repeated time stamps, the first at line 53" in warning
    assert "as at line 52" in warning and "learning uses the first sample of each time" in warning
    # Told apart: line 204 is the same sample twice, line 53 a new sample under a stale stamp.
    assert "1 with the same joint values" in warning
    assert "1 with other joint values (stale time stamps" in warning and "the first at line 53)" in warning
    assert checked.demo.meta["n_repeated"] == 2


def test_lost_samples_are_counted_in_gaps(tmp_path):
    t, q = trajectory()
    keep = np.ones(len(t), bool)
    keep[100:105] = False  # 5 samples lost: a 48 ms step
    keep[250:253] = False  # 3 lost: a 32 ms step
    path = write_lines(tmp_path / "pick_gap.csv", rtde_lines(t[keep], q[keep], " ", fixed6=False))
    checked = load(path)
    (warning,) = checked.warnings
    assert "demo 'pick_gap.csv' lost 8 samples in 2 gaps" in warning
    assert "periods of 8.0 ms, the median step" in warning
    assert "the longest 48.0 ms (5 samples lost) after line 101" in warning
    np.testing.assert_array_equal(checked.demo.t, t[keep] + T0 - (T0 + t[0]))
    assert checked.demo.meta["n_gaps"] == 2 and checked.demo.meta["n_lost"] == 8


def test_stream_messages_name_the_sample():
    t, q = trajectory()
    q = q.copy()
    q[7, 4] = np.nan
    raw = RawDemo(t=t, q=q, units="rad", source="skillbus/demo/ur5/17", fmt="stream", meta={})
    with pytest.raises(DemoError, match=r"demo 'skillbus/demo/ur5/17' sample 7, wrist_2_joint \(q\[7\]\[4\]\) is nan"):
        check_demo(raw)
    with pytest.raises(DemoError, match=r"has t of shape \(376,\) and q of shape \(376, 5\)"):
        RawDemo(t=t, q=q[:, :5], units="rad", source="s", fmt="stream", meta={})
    with pytest.raises(DemoError, match=r"has units 'grad'"):
        RawDemo(t=t, q=q, units="grad", source="s", fmt="stream", meta={})


def test_demo_limits_validate_and_apply(tmp_path):
    t, q = trajectory(duration=0.4)
    path = write_lines(tmp_path / "short.csv", csv_lines(t, q))
    assert load(path, limits=DemoLimits(min_duration=0.3)).demo.duration == pytest.approx(0.4)
    for bad in (dict(min_duration=-1.0), dict(min_samples=1), dict(max_samples=10), dict(gap_factor=1.0),
                dict(min_motion=float("nan"))):
        with pytest.raises(ValueError, match=r"limits\."):
            DemoLimits(**bad)


# ================================================================= compare_to_skill
def test_compare_to_skill():
    t, q = trajectory()
    others = [Demonstration(t=t, q=q + 0.01 * k, source=f"d{k}") for k in range(5)]
    assert compare_to_skill(Demonstration(t=t, q=q + 0.02, source="ok.csv"), others) == []
    off = q.copy()
    off[0, 1] += 0.3  # starts 0.3 rad off on shoulder_lift
    warnings = compare_to_skill(Demonstration(t=t, q=off, source="off.csv"), others)
    assert len(warnings) == 1
    assert warnings[0].startswith("demo 'off.csv' starts 0.280 rad from the median start of the other 5 demos")
    assert "shoulder_lift_joint" in warnings[0] and "within 0.1 rad" in warnings[0]
    both = q + np.array([0, 0, 0, 0, 0, 0.5])
    warnings = compare_to_skill(Demonstration(t=t, q=both, source="both.csv"), others, tol=0.2)
    assert [w.split()[2] for w in warnings] == ["starts", "ends"]
    assert compare_to_skill(Demonstration(t=t, q=both), []) == []
    with pytest.raises(ValueError, match="tol"):
        compare_to_skill(others[0], others, tol=0.0)


# ==================================================================== bad inputs
@functools.cache
def _ur_default(delimiter: str) -> tuple[str, ...]:
    return tuple(rtde_lines(*trajectory(), delimiter=delimiter))


def _ur(t=None, q=None, delimiter: str = ","):
    if t is None:
        return list(_ur_default(delimiter))
    return rtde_lines(t, q, delimiter=delimiter)


def _csv(t=None, q=None, **kw):
    if t is None:
        t, q = trajectory()
    return csv_lines(t, q, **kw)


def _replace_field(lines: list[str], line_no: int, column: str, value: str, delimiter: str = ",") -> list[str]:
    """Put ``value`` into ``column`` of file line ``line_no`` (1-based)."""
    header = next(line for line in lines if not line.startswith("#")).split(delimiter)
    fields = lines[line_no - 1].split(delimiter)
    fields[header.index(column)] = value
    out = list(lines)
    out[line_no - 1] = delimiter.join(fields)
    return out


def _drop_column(lines: list[str], column: str) -> list[str]:
    header = lines[0].split(",")
    k = header.index(column)
    return [",".join(f for i, f in enumerate(line.split(",")) if i != k) for line in lines]


def _swap_times(lines):
    out = list(lines)
    a, b = out[51].split(","), out[52].split(",")  # lines 52 and 53
    k = RTDE_COLUMNS.index("timestamp")
    a[k], b[k] = b[k], a[k]
    out[51], out[52] = ",".join(a), ",".join(b)
    return out


def _still():
    t, _ = trajectory()
    q = np.tile(START, (len(t), 1))
    q[:, 5] += 0.005 * np.sin(t)
    return t, q


def _text(lines):
    return lambda p: write_lines(p, lines)


def _bytes(data):
    return lambda p: p.write_bytes(data)


def _json(mutate):
    def make(p):
        t, q = trajectory()
        doc = json_doc(t, q)
        mutate(doc)
        return write_json(p, doc)

    return make


def _npz_bytes() -> bytes:
    buf = io.BytesIO()
    np.savez(buf, t=_t, q=_q, units=np.array("rad"))
    return buf.getvalue()


def _npy_bytes() -> bytes:
    buf = io.BytesIO()
    np.save(buf, _q)
    return buf.getvalue()


def _npz(**arrays):
    return lambda p: write_npz(p, **arrays)


_t, _q = trajectory()
_q_elbow_out = _q.copy()
_q_elbow_out[10, 2] = 3.3
_q_deg_out = np.rad2deg(_q)
_q_deg_out[20, 2] = 190.0
_GARBAGE = bytes(range(256)) * 8
_LATIN1 = "time,q0,q1,q2,q3,q4,q5\n# r\u00e9glage\n".encode("latin-1")

BAD = [
    # id, file name, how to make it, read_demo_file kwargs, limits, substrings of the message
    ("missing_joint_column", "pick_03.csv", _text(_drop_column(_ur(), "actual_q_5")), {}, None,
     ["demo 'pick_03.csv' has no column actual_q_5 (expected timestamp and actual_q_0..actual_q_5)"]),
    ("missing_joint_columns_csv", "reach_03.csv", _text(_csv(names=JOINT_NAMES[:4] + ("wrist_2", "wrist_3_joint"))), {},
     None, ["demo 'reach_03.csv' has no column wrist_2_joint (expected shoulder_pan_joint..wrist_3_joint or q0..q5)"]),
    ("missing_timestamp", "pick_04.csv", _text(_drop_column(_ur(), "timestamp")), {}, None,
     ["demo 'pick_04.csv' has no column timestamp"]),
    ("missing_time_csv", "reach_04.csv", _text(_csv(time="seconds")), {}, None,
     ["demo 'reach_04.csv' has no time column (expected a column named time or t"]),
    ("nan", "reach_nan.csv", _text(_replace_field(_csv(), 103, "elbow_joint", "nan")), {}, None,
     ["demo 'reach_nan.csv' line 103, column elbow_joint is nan, expected a finite number"]),
    ("inf", "pick_inf.csv", _text(_replace_field(_ur(), 77, "timestamp", "inf")), {}, None,
     ["demo 'pick_inf.csv' line 77, column timestamp is inf"]),
    ("minus_inf_json", "wipe_inf.json", _json(lambda d: d["q"][9].__setitem__(3, float("-inf"))), {}, None,
     ["demo 'wipe_inf.json' sample 9, wrist_1_joint (q[9][3]) is -inf"]),
    ("time_backwards", "pick_back.csv", _text(_swap_times(_ur())), {}, None,
     ["demo 'pick_back.csv' goes back in time at line 53: t = 3712.856 s after 3712.864 s at line 52"]),
    ("out_of_limits", "pick_lim.csv", _text(_ur(_t, _q_elbow_out)), {}, None,
     ["demo 'pick_lim.csv' line 12, column actual_q_2 is 3.3 rad, outside the UR5 limits [-3.1416, 3.1416] rad "
      "of elbow_joint"]),
    ("out_of_limits_deg", "reach_lim.csv", _text(_csv(_t, _q_deg_out, units="deg")), {}, None,
     ["demo 'reach_lim.csv' line 23, column elbow_joint is 190.0 deg (3.3161 rad)", "[-180.00, 180.00] deg"]),
    ("too_short", "short.csv", _text(_csv(*trajectory(duration=0.4))), {}, None,
     ["demo 'short.csv' is too short: it lasts 0.400 s (51 samples), expected at least 0.5 s"]),
    ("too_few_samples", "sparse.csv", _text(_csv(*trajectory(rate=3.0))), {}, None,
     ["demo 'sparse.csv' has 10 samples over 3.000 s, expected at least 20 (DemoLimits.min_samples)"]),
    ("too_little_motion", "still.csv", _text(_csv(*_still())), {}, None,
     ["demo 'still.csv' barely moves: its largest joint range is 0.0050 rad (wrist_3_joint), expected at least "
      "0.02 rad"]),
    ("too_many_samples", "long.csv", _text(_csv()), {}, DemoLimits(max_samples=300),
     ["demo 'long.csv' has 376 samples, more than the 300 allowed (DemoLimits.max_samples)"]),
    ("empty", "empty.csv", _bytes(b""), {}, None, ["demo 'empty.csv' is empty (0 bytes)"]),
    ("blank", "blank.json", _bytes(b"\n \n"), {}, None, ["demo 'blank.json' is empty"]),
    ("semicolons", "excel.csv", _text([line.replace(",", ";") for line in _csv(units=None)]), {"units": "rad"}, None,
     ["demo 'excel.csv' line 1: the header is one column 'time;shoulder_pan_joint;", "(it looks ';'-separated)",
      "expected columns separated by ',' or by white space"]),
    ("binary", "garbage.csv", _bytes(_GARBAGE), {}, None,
     ["demo 'garbage.csv' is binary, not text: NUL byte at byte offset 0"]),
    ("not_utf8", "latin1.csv", _bytes(_LATIN1), {}, None,
     ["demo 'latin1.csv' is not UTF-8 text: byte 0xe9 at offset 26"]),
    ("undeclared_units", "bare.csv", _text(_csv(units=None)), {}, None,
     ["demo 'bare.csv' does not declare its units; add the first line '# units: rad' or '# units: deg', "
      "or pass units='rad' or units='deg'"]),
    ("conflicting_units", "deg.csv", _text(_csv(units="deg")), {"units": "rad"}, None,
     ["demo 'deg.csv' declares units 'deg' (line 1) but units='rad' was passed"]),
    ("conflicting_units_ur_rtde", "pick_deg.csv", _text(_ur()), {"units": "deg"}, None,
     ["demo 'pick_deg.csv' is a ur_rtde recording, in radians, but units='deg' was passed"]),
    ("conflicting_units_json", "wipe_units.json", _json(lambda d: None), {"units": "deg"}, None,
     ["demo 'wipe_units.json' declares units 'rad' (field 'units') but units='deg' was passed"]),
    ("bad_units_comment", "radians.csv", _text(["# units: radians", *_csv(units=None)]), {}, None,
     ["demo 'radians.csv' line 1 declares units 'radians', expected '# units: rad' or '# units: deg'"]),
    ("json_joint_names", "wipe_names.json", _json(lambda d: d.__setitem__("joint_names", ["j1", "j2"])), {}, None,
     ["demo 'wipe_names.json' field 'joint_names' is ['j1', 'j2'], expected ['shoulder_pan_joint'"]),
    ("json_version", "wipe_v2.json", _json(lambda d: d.__setitem__("version", 2)), {}, None,
     ["demo 'wipe_v2.json' field 'version' is 2, expected 1"]),
    ("json_format", "wipe_fmt.json", _json(lambda d: d.__setitem__("format", "rosbag")), {}, None,
     ["demo 'wipe_fmt.json' field 'format' is 'rosbag', expected 'skillbus-demo'"]),
    ("json_units", "wipe_u.json", _json(lambda d: d.__setitem__("units", "turns")), {}, None,
     ["demo 'wipe_u.json' field 'units' is 'turns', expected 'rad' or 'deg'"]),
    ("json_row", "wipe_row.json", _json(lambda d: d["q"][3].pop()), {}, None,
     ["demo 'wipe_row.json' field 'q[3]' has 5 values, expected 6 (one per joint in joint_names)"]),
    ("json_value", "wipe_val.json", _json(lambda d: d["q"][4].__setitem__(1, "0.5")), {}, None,
     ["demo 'wipe_val.json' field 'q[4][1]' is '0.5', expected a number"]),
    ("json_time", "wipe_t.json", _json(lambda d: d["t"].__setitem__(2, None)), {}, None,
     ["demo 'wipe_t.json' field 't[2]' is None, expected a number"]),
    ("json_lengths", "wipe_len.json", _json(lambda d: d["q"].pop()), {}, None,
     ["demo 'wipe_len.json' field 'q' has 375 rows but field 't' has 376 times"]),
    ("json_missing", "wipe_noq.json", _json(lambda d: d.pop("q")), {}, None, ["demo 'wipe_noq.json' has no field 'q'"]),
    ("json_unknown", "wipe_extra.json", _json(lambda d: d.__setitem__("qd", [])), {}, None,
     ["demo 'wipe_extra.json' has the unknown field 'qd'"]),
    ("json_syntax", "wipe_syntax.json", _bytes(b'{"format": "skillbus-demo",\n "t": [0.0, 0.1,]}'), {}, None,
     ["demo 'wipe_syntax.json' is not valid JSON: ", "at line 2"]),
    ("npz_missing_q", "place_noq.npz", _npz(t=_t, units=np.array("rad")), {}, None,
     ["demo 'place_noq.npz' has no array 'q' (it holds t, units)"]),
    ("npz_shape", "place_shape.npz", _npz(t=_t, q=_q[:, :5], units=np.array("rad")), {}, None,
     ["demo 'place_shape.npz' array 'q' has shape (376, 5), expected (376, 6)"]),
    ("npz_object", "place_obj.npz", _npz(t=_t, q=np.array([[None] * 6] * 376, dtype=object)), {"units": "rad"},
     None, ["demo 'place_obj.npz' array 'q' cannot be loaded"]),
    ("npz_units", "place_units.npz", _npz(t=_t, q=_q, units=np.array(["rad", "rad"])), {}, None,
     ["demo 'place_units.npz' array 'units' is", "expected a 0-d string array 'rad' or 'deg'"]),
    ("npz_no_units", "place_bare.npz", _npz(t=_t, q=_q), {}, None,
     ["demo 'place_bare.npz' does not declare its units"]),
    ("npz_not_zip", "place_text.npz", _bytes(b"t,q\n1,2\n"), {}, None,
     ["demo 'place_text.npz' is not a numpy .npz archive (no zip signature)"]),
    ("npz_single_npy", "place_npy.npz", lambda p: p.write_bytes(_npy_bytes()), {}, None,
     ["demo 'place_npy.npz' is a single .npy array, not an .npz archive"]),
    ("npz_truncated", "place_cut.npz", lambda p: p.write_bytes(_npz_bytes()[:300]), {}, None,
     ["demo 'place_cut.npz' is not a numpy .npz archive"]),
    ("non_number", "pick_abc.csv", _text(_replace_field(_ur(), 30, "actual_q_3", "abc")), {}, None,
     ["demo 'pick_abc.csv' line 30, column actual_q_3: 'abc' is not a number"]),
    ("non_number_space", "pick_abc.txt", _text(_replace_field(_ur(delimiter=" "), 31, "timestamp", "12:00:01", " ")),
     {}, None, ["demo 'pick_abc.txt' line 31, column timestamp: '12:00:01' is not a number"]),
    ("wrong_field_count", "pick_cut.csv", _text(_ur()[:40] + [_ur()[40][:25]] + _ur()[41:]), {}, None,
     ["demo 'pick_cut.csv' line 41 has", f"fields, expected {len(RTDE_COLUMNS)} (one per column of the header on "
      "line 1)"]),
    ("no_header", "headless.csv", _text(_csv()[2:]), {"units": "rad"}, None,
     ["demo 'headless.csv' has no header: line 1 is data"]),
    ("only_comments", "comments.csv", _text(["# units: rad", "# nothing recorded"]), {}, None,
     ["demo 'comments.csv' has no header: it holds only comments"]),
    ("header_only", "header.csv", _text(_csv()[:2]), {}, None,
     ["demo 'header.csv' has no samples after the header (line 2)"]),
    ("duplicate_column", "dup.csv", _text(_csv(names=("q0", "q1", "q2", "q3", "q4", "q5", "q0"))), {}, None,
     ["demo 'dup.csv' line 2: column q0 appears twice (columns 2 and 8)"]),
    ("unknown_extension", "take.xlsx", _bytes(b"PK\x03\x04"), {}, None,
     ["demo 'take.xlsx' has the extension '.xlsx', expected .csv or .txt"]),
]


@pytest.mark.parametrize("name, make, kwargs, limits, expected", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_inputs(tmp_path, name, make, kwargs, limits, expected):
    path = tmp_path / name
    make(path)
    with pytest.raises(DemoError) as info:
        load(path, limits=limits or DemoLimits(), **kwargs)
    message = str(info.value)
    assert f"'{name}'" in message
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(DemoError, match=r"demo 'pick_99.csv' cannot be read: No such file or directory"):
        read_demo_file(tmp_path / "pick_99.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(DemoError, match=r"demo 'dir.csv' cannot be read: Is a directory"):
        read_demo_file(tmp_path / "dir.csv")


def test_demo_error_is_a_value_error():
    assert issubclass(DemoError, ValueError)


# ================================================ import findings (issue "real robots")
def test_a_cut_off_last_line_is_refused_with_a_hint_or_dropped_on_request(tmp_path):
    t, q = trajectory()
    lines = rtde_lines(t, q, ",")
    path = tmp_path / "stopped.csv"
    path.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])  # Ctrl-C mid-line
    with pytest.raises(DemoError, match=r"line 377, the last, has \d+ fields, expected \d+: it looks cut off.*"
                                        r"--drop-partial-last-line"):
        read_demo_file(path)
    checked = check_demo(read_demo_file(path, drop_partial_last_line=True))
    assert len(checked.raw.t) == len(t) - 1
    assert any("dropped line 377, the last: it has" in w and "fields and no final newline: cut off mid-line" in w
               for w in checked.warnings), checked.warnings
    # A short line that is not the last stays an error.
    lines.insert(100, lines[100][:20])
    with pytest.raises(DemoError, match=r"line 101 has \d+ fields"):
        read_demo_file(write_lines(tmp_path / "short.csv", lines), drop_partial_last_line=True)


def test_the_sample_rate_is_reported_and_a_rate_outside_100_to_1000_hz_warned(tmp_path):
    t, q = trajectory(rate=RATE)
    checked = load(write_lines(tmp_path / "ok.csv", csv_lines(t, q)))
    assert checked.demo.meta["rate_hz"] == pytest.approx(RATE)
    assert not checked.warnings
    t, q = trajectory(rate=10.0)
    checked = load(write_lines(tmp_path / "slow.csv", csv_lines(t, q)))
    assert checked.demo.meta["rate_hz"] == pytest.approx(10.0)
    (warning,) = checked.warnings
    assert "is sampled at 10 Hz (median step 100 ms), outside 100-1000 Hz" in warning


def test_degrees_declared_as_radians_are_caught_with_a_hint(tmp_path):
    t, q = trajectory()
    # Large angles in degrees read as radians: outside the limits, and the hint says degrees.
    with pytest.raises(DemoError, match=r"outside the UR5 limits.*if read as degrees.*'# units: deg'"):
        load(write_lines(tmp_path / "deg.csv", csv_lines(t, np.rad2deg(q), units="rad")))
    # Small angles in degrees pass the limits; a fast motion gives them away: 5 deg of
    # amplitude at 1 Hz is 31 deg/s, read as 31 rad/s, beyond any UR joint.
    shaky = np.tile(np.array([0.0, -1.5, 1.5, -1.5, -1.0, 0.0]), (len(t), 1))
    shaky[:, 0] = 5.0 * np.sin(2 * np.pi * t)
    checked = load(write_lines(tmp_path / "deg_fast.csv", csv_lines(t, shaky, units="rad")))
    assert any("moves a joint at up to 31.4 rad/s" in w and "it looks like degrees" in w and "--units deg" in w
               for w in checked.warnings), checked.warnings
    # The same numbers slowly (0.05 Hz: 1.6 deg/s) cannot be told from radians: no warning.
    shaky[:, 0] = 5.0 * np.sin(2 * np.pi * 0.05 * t)
    checked = load(write_lines(tmp_path / "deg_slow.csv", csv_lines(t, shaky, units="rad")))
    assert not any("degrees" in w for w in checked.warnings)
