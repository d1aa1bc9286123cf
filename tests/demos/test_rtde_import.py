"""Importing RTDE recordings as real arms leave them (issue 23, item 5): a last line cut
inside its last number, radians by definition, lost samples, file paths as sources,
the measured rate, and several motions in one file cut on import."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from skillbus.cli import build_parser
from skillbus.demos.check import check_demo
from skillbus.demos.raw import DemoError
from skillbus.demos.read import read_demo_file

from .test_demo_io import RTDE_COLUMNS, T0, rtde_lines, trajectory, write_lines

# actual_q_5 last, as in the recipes whose logs showed the cut (the joint value was stored cut).
LAST_Q = [c for c in RTDE_COLUMNS if c != "actual_q_5"] + ["actual_q_5"]


def cut_file(path: Path, lines: list[str], keep: int) -> Path:
    """``lines`` without a final newline, the last line cut ``keep`` characters into its last field."""
    head, _, last = lines[-1].rpartition(",")
    path.write_text("\n".join(lines[:-1]) + "\n" + head + "," + last[:keep])
    return path


# ============================================================ 1. a last line cut mid-number
def test_a_last_line_cut_inside_its_last_number_is_refused_naming_the_line_and_the_option(tmp_path):
    t, q = trajectory()
    q = q + np.random.default_rng(0).normal(0.0, 1e-9, q.shape)  # measured values: every repr 15-17 digits
    lines = rtde_lines(t, q, ",", columns=LAST_Q, fixed6=False)
    assert len(lines[-1].rpartition(",")[2]) > 12
    path = cut_file(tmp_path / "robot_data.csv", lines, 3)  # "0.3" for 0.30000000071...: a 4 KiB boundary
    with pytest.raises(DemoError, match=r"line 377, the last, looks cut off inside its last number.*"
                                        r"actual_q_5.*--drop-partial-last-line"):
        read_demo_file(path)
    raw = read_demo_file(path, drop_partial_last_line=True)
    assert raw.n_samples == len(t) - 1 and raw.meta["dropped_partial_line"] == 377
    (warning,) = check_demo(raw).warnings
    assert "dropped line 377, the last" in warning
    assert "no final newline" in warning and "actual_q_5" in warning and "has 1 decimal where" in warning


def test_a_cut_that_keeps_as_many_digits_is_found_by_its_step(tmp_path):
    """Values written with few digits (here 4 decimals, some shorter): the cut shows in the step."""
    t, q = trajectory()
    lines = rtde_lines(t, q, ",", columns=LAST_Q, fixed6=False)
    rows = [lines[0]]
    for i, line in enumerate(lines[1:]):
        head, _, _ = line.rpartition(",")
        rows.append(f"{head},{round(float(q[i, 5]), 4)!r}")
    assert rows[1].endswith(",-0.3") and rows[-2].endswith(",0.3")  # short values at the start and the goal
    rows[-1] = rows[-1].rpartition(",")[0] + ",0.3123"  # a last value whose cut "0.31" keeps 2 decimals
    path = tmp_path / "coarse.csv"
    path.write_text("\n".join(rows[:-1]) + "\n" + rows[-1][:-2])
    with pytest.raises(DemoError, match=r"line 377, the last, looks cut off.*step"):
        read_demo_file(path)
    assert read_demo_file(path, drop_partial_last_line=True).n_samples == len(t) - 1


def test_a_complete_last_line_without_a_final_newline_is_data(tmp_path):
    t, q = trajectory()
    for fixed6 in (True, False):
        lines = rtde_lines(t, q, ",", columns=LAST_Q, fixed6=fixed6)
        path = tmp_path / f"complete_{fixed6}.csv"
        path.write_text("\n".join(lines))  # no final newline
        for drop in (False, True):
            raw = read_demo_file(path, drop_partial_last_line=drop)
            assert raw.n_samples == len(t) and "dropped_partial_line" not in raw.meta
            assert check_demo(raw).warnings == ()


def test_fixed_decimals_cut_short_are_refused(tmp_path):
    t, q = trajectory()
    lines = rtde_lines(t, q, ",", columns=LAST_Q, fixed6=True)  # ur_rtde: 6 decimals on every line
    path = cut_file(tmp_path / "ur_rtde.csv", lines, len(lines[-1].rpartition(",")[2]) - 1)
    with pytest.raises(DemoError, match=r"line 377, the last, looks cut off.*'0.30000' .*has 5 decimals where every other line has 6"):
        read_demo_file(path)


# ============================================================ 2. RTDE is radians
def test_rtde_degrees_hint_is_no_dead_end(tmp_path):
    t, q = trajectory()
    path = write_lines(tmp_path / "rtde_deg.csv", rtde_lines(t, np.rad2deg(q), ",", fixed6=False))
    with pytest.raises(DemoError) as info:
        check_demo(read_demo_file(path))
    text = str(info.value)
    assert "outside the UR5 limits" in text and "RTDE" in text and "radians" in text
    assert "pass --units deg" not in text and "declare '# units: deg'" not in text
    # What it suggests is not refused: none of these options exist for RTDE files.
    with pytest.raises(DemoError, match="is a ur_rtde recording, in radians"):
        read_demo_file(path, units="deg")
    # The speed warning too: small fast angles in an RTDE file.
    shaky = np.tile(np.array([0.0, -1.5, 1.5, -1.5, -1.0, 0.0]), (len(t), 1))
    shaky[:, 0] = 5.0 * np.sin(2 * np.pi * t)
    checked = check_demo(read_demo_file(write_lines(tmp_path / "fast.csv", rtde_lines(t, shaky, ",", fixed6=False))))
    (warning,) = [w for w in checked.warnings if "rad/s" in w]
    assert "beyond any UR joint" in warning and "RTDE" in warning and "pass --units deg" not in warning


# ============================================================ 3. lost samples
def test_every_lost_sample_is_counted_against_the_period(tmp_path):
    t = np.arange(376) * 0.008  # 125 Hz; the exact 3x step below is 0.024 as the file writes it
    _, q = trajectory()
    keep = np.ones(len(t), bool)
    keep[50] = False  # one lost: a 2x step
    keep[150:152] = False  # two lost: a 3x step
    keep[250:255] = False  # five lost: a 6x step
    lines = rtde_lines(t[keep], q[keep], " ", fixed6=False)
    checked = check_demo(read_demo_file(write_lines(tmp_path / "lossy.csv", lines)))
    (warning,) = checked.warnings
    assert "lost 8 samples in 3 gaps" in warning, warning
    assert "the longest 48.0 ms (5 samples lost) after line 248" in warning, warning
    meta = checked.demo.meta
    assert meta["n_gaps"] == 3 and meta["n_lost"] == 8 and meta["longest_gap_s"] == pytest.approx(0.048)


def test_a_single_lost_sample_is_reported(tmp_path):
    t, q = trajectory()
    keep = np.ones(len(t), bool)
    keep[100] = False
    checked = check_demo(read_demo_file(write_lines(tmp_path / "one.csv", rtde_lines(t[keep], q[keep], ","))))
    (warning,) = checked.warnings
    assert "lost 1 sample in 1 gap" in warning and "(1 sample lost)" in warning, warning
    assert checked.demo.meta["n_lost"] == 1


def test_an_exact_3x_step_is_two_lost_samples_whatever_the_rounding():
    from skillbus.demos.check import lost_samples

    for period in (0.008, 0.002, 1 / 125, 1 / 500, 0.1):
        steps = np.array([period] * 20 + [3 * period, period * (1 + 1e-12) * 3, period * (1 - 1e-12) * 3])
        assert lost_samples(steps, period).tolist() == [0] * 20 + [2, 2, 2]
    assert lost_samples(np.array([0.008, 0.0119, 0.0121, 0.016]), 0.008).tolist() == [0, 0, 1, 1]


# ============================================================ 5. minor
def test_repeated_stamps_are_said_to_be_kept_in_the_store(tmp_path):
    t, q = trajectory()
    lines = rtde_lines(t, q, ",", fixed6=False)
    lines.insert(101, lines[100])
    (warning,) = check_demo(read_demo_file(write_lines(tmp_path / "rep.csv", lines))).warnings
    assert "dropped" not in warning
    assert "stored as recorded" in warning and "learning uses the first sample of each time" in warning


def test_plurals():
    from skillbus.demos.raw import plural

    assert plural(1, "sample") == "1 sample" and plural(2, "sample") == "2 samples"
    assert plural(0, "gap") == "0 gaps"


def test_one_sample_is_one_sample(tmp_path):
    t, q = trajectory()
    path = write_lines(tmp_path / "one.csv", rtde_lines(t[:1], q[:1], ","))
    with pytest.raises(DemoError, match=r"has 1 sample over 0.000 s"):
        check_demo(read_demo_file(path))


# ============================================================ 6. several motions in one file
def two_motions() -> tuple[np.ndarray, np.ndarray]:
    """Two 3 s motions with 2 s of rest before, between and after them, at 125 Hz."""
    _, there = trajectory()
    _, back = trajectory(start=there[-1], goal=there[0])
    rest = int(2 * 125)
    q = np.concatenate([np.repeat(there[:1], rest, 0), there, np.repeat(there[-1:], rest, 0), back,
                        np.repeat(back[-1:], rest, 0)])
    return np.arange(len(q)) / 125.0, q


def import_args(*argv: str):
    return build_parser().parse_args(["demos", "import", *argv])


def test_an_rtde_file_is_split_at_its_rests_like_a_bag(tmp_path):
    from skillbus_recorder.client import _read_import

    t, q = two_motions()
    path = write_lines(tmp_path / "session.csv", rtde_lines(t, q, ",", fixed6=False))
    raws = _read_import(import_args(str(path), "--skill", "pick", "--split", "rest"))
    assert len(raws) == 2
    for raw in raws:
        assert raw.fmt == "ur_rtde" and raw.meta["split"] == "rest"
        checked = check_demo(raw)
        assert 2.5 < checked.demo.duration < 3.1
        assert raw.source.startswith(f"{path} ") and raw.source.endswith(" s")
        assert raw.meta["lines"][0] == int(round((raw.t[0] - T0) * 125)) + 2  # file lines travel with each piece
    assert raws[0].meta["to_s"] < raws[1].meta["from_s"]


def test_an_rtde_file_is_cut_by_ranges(tmp_path):
    from skillbus_recorder.client import _read_import

    t, q = two_motions()
    path = write_lines(tmp_path / "session.csv", rtde_lines(t, q, " ", fixed6=False))
    raws = _read_import(import_args(str(path), "--skill", "pick", "--range", "1.5:5.5", "--range", "6.5:"))
    assert [r.meta["range"] for r in raws] == ["1.5:5.5", "6.5:"]
    assert raws[0].t[0] - T0 == pytest.approx(1.5, abs=0.008) and raws[0].t[-1] - T0 == pytest.approx(5.5, abs=0.008)
    assert raws[1].t[-1] == pytest.approx(T0 + t[-1])
    with pytest.raises(DemoError, match=r"demo '.*session.csv' range 20:30 s starts after the last sample"):
        _read_import(import_args(str(path), "--skill", "pick", "--range", "20:30"))
    with pytest.raises(DemoError, match=r"--range cuts one recording, and 2 are given"):
        _read_import(import_args(str(path), str(path), "--skill", "pick", "--range", "1:4"))
    with pytest.raises(DemoError, match=r"--topic: for ROS bags"):
        _read_import(import_args(str(path), "--skill", "pick", "--topic", "/joint_states"))
