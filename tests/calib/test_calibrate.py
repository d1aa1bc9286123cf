"""`skillbus calibrate` (skillbus.calib): hidden parameters of a generated arm recovered from its
recordings in each input format, and recordings it cannot use refused with the reason.

The recordings come from the simulator itself (skillbus.calib.synthetic): 10 s of every
joint moving on ur5-cb3 with a servo lag 1.2 ms longer than the profile's and a 1.6 kg
payload, actual_q with 0.1 mrad of encoder noise (seeded). The tolerances are the issue's:
the lag within 0.5 ms, the payload within 0.3 kg. One more recording has the arm follow its
target 1.5 ms late (the profile: 0.4 ms), to be found within 0.3 ms.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib

import numpy as np
import pytest

from skillbus.calib import CalibrationError, calibrate, read_recording, simulate_recording, write_csv, write_ros2_bag
from skillbus.calib.recording import FLOAT64_ARRAY, Recording
from skillbus.cli import main
from skillbus.robot.profiles import SimConfig, profile_defaults

PROFILE = SimConfig(**profile_defaults("ur5-cb3"))
HIDDEN_LAG_SHIFT = 1.2e-3  # s more than the profile's 35.0 ms
HIDDEN_PAYLOAD = 1.6  # kg (the profile's: 1.0)
HIDDEN = dataclasses.replace(
    PROFILE, payload_mass=HIDDEN_PAYLOAD,
    servo_lag_per_lookahead=PROFILE.servo_lag_per_lookahead + HIDDEN_LAG_SHIFT / PROFILE.servo_lookahead_time)
LAG_TOL = 0.5e-3
PAYLOAD_TOL = 0.3
HIDDEN_TRACKING_LAG = 1.5e-3  # s the joint loop follows the target late (the profile's: 0.4 ms)
TRACKING_LAG_TOL = 0.3e-3

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recording() -> Recording:
    return simulate_recording(HIDDEN, duration=10.0, seed=0)


@pytest.fixture(scope="module")
def files(recording, tmp_path_factory):
    d = tmp_path_factory.mktemp("recordings")
    paths = {"ur-rtde": d / "arm_servoj.csv", "rtde": d / "arm_rtde.csv", "ros2": d / "arm_bag",
             "ros2-array": d / "arm_bag_array"}
    write_csv(recording, paths["ur-rtde"], command_prefix="servoj_q_", t0=51234.25)
    write_csv(recording, paths["rtde"], command_prefix=None, t0=51234.25)
    write_ros2_bag(recording, paths["ros2"])
    write_ros2_bag(recording, paths["ros2-array"], command_type=FLOAT64_ARRAY)
    return paths


@pytest.fixture(scope="module")
def lagged_recording() -> Recording:
    return simulate_recording(dataclasses.replace(HIDDEN, tracking_lag=HIDDEN_TRACKING_LAG), duration=10.0, seed=0)


def lag_of(config: SimConfig) -> float:
    return config.servo_lag


def test_the_hidden_arm_differs_from_the_profile_by_more_than_the_tolerances():
    assert abs(HIDDEN.servo_lag - PROFILE.servo_lag) - HIDDEN_LAG_SHIFT == pytest.approx(0, abs=1e-12)
    assert HIDDEN_LAG_SHIFT > LAG_TOL and abs(HIDDEN_PAYLOAD - PROFILE.payload_mass) > PAYLOAD_TOL
    assert abs(HIDDEN_TRACKING_LAG - PROFILE.tracking_lag) > TRACKING_LAG_TOL


def test_track_target_replays_what_execute_did_and_adjust_equals_a_new_simulator(recording):
    from skillbus.robot.sim import UR5Sim, servo_target

    n = 251  # 2 s
    q_cmd = recording.command[:n]
    with UR5Sim(PROFILE) as sim:
        ex = sim.execute(q_cmd, np.zeros_like(q_cmd), q_cmd[0])
        assert ex.stop is None
        np.testing.assert_array_equal(sim.track_target(servo_target(q_cmd, q_cmd[0], PROFILE)).q, ex.q)
        sim.adjust(payload_mass=HIDDEN_PAYLOAD, friction_compensation=0.8)
        adjusted = sim.track_target(ex.q_target).q
        sim.adjust(tracking_lag=HIDDEN_TRACKING_LAG)
        lagged = sim.track_target(ex.q_target).q
        lagged_execute = sim.execute(q_cmd, np.zeros_like(q_cmd), q_cmd[0]).q
        with pytest.raises(ValueError, match="cannot adjust servo_gain"):
            sim.adjust(servo_gain=300.0)
        with pytest.raises(ValueError, match=r"sim.tracking_lag is -0.001 s, expected a lag in \[0, 0.1\] s"):
            sim.adjust(tracking_lag=-1e-3)
        # Back to the profile's arm: the first run's motion again, bit for bit.
        sim.adjust(payload_mass=PROFILE.payload_mass, friction_compensation=PROFILE.friction_compensation,
                   tracking_lag=PROFILE.tracking_lag)
        np.testing.assert_array_equal(sim.track_target(ex.q_target).q, ex.q)
        np.testing.assert_array_equal(sim.execute(q_cmd, np.zeros_like(q_cmd), q_cmd[0]).q, ex.q)
    with UR5Sim(dataclasses.replace(PROFILE, payload_mass=HIDDEN_PAYLOAD, friction_compensation=0.8)) as fresh:
        np.testing.assert_array_equal(fresh.track_target(ex.q_target).q, adjusted)
    with UR5Sim(dataclasses.replace(PROFILE, payload_mass=HIDDEN_PAYLOAD, friction_compensation=0.8,
                                    tracking_lag=HIDDEN_TRACKING_LAG)) as fresh:
        np.testing.assert_array_equal(fresh.track_target(ex.q_target).q, lagged)
        np.testing.assert_array_equal(fresh.execute(q_cmd, np.zeros_like(q_cmd), q_cmd[0]).q, lagged_execute)
    assert np.abs(adjusted - ex.q).max() > 1e-5  # the change shows
    assert np.abs(lagged - adjusted).max() > 1e-4  # the lag's too: 1.1 ms more at up to ~0.9 rad/s


def test_ur_rtde_csv_through_the_command_line(files, tmp_path, capsys):
    out, report = tmp_path / "calibrated.toml", tmp_path / "calibrated.json"
    assert main(["calibrate", str(files["ur-rtde"]), "--profile", "ur5-cb3", "--out", str(out),
                 "--report", str(report)]) == 0
    assert "wrote" in capsys.readouterr().out
    snippet = tomllib.loads(out.read_text())
    sim, unc = snippet["sim"], snippet["uncertainty"]
    assert sim["profile"] == "ur5-cb3"
    assert set(sim) == {"profile", "servo_lag_per_lookahead", "payload_mass", "friction_compensation", "tracking_lag"}
    found = dataclasses.replace(PROFILE, servo_lag_per_lookahead=sim["servo_lag_per_lookahead"])
    assert abs(lag_of(found) - HIDDEN.servo_lag) < LAG_TOL
    assert abs(sim["payload_mass"] - HIDDEN_PAYLOAD) < PAYLOAD_TOL
    assert abs(sim["friction_compensation"] - HIDDEN.friction_compensation) < 0.05
    assert abs(sim["tracking_lag"] - HIDDEN.tracking_lag) < TRACKING_LAG_TOL  # the profile's 0.4 ms
    assert {"arms": 8, "seed": 0, "objective": "cvar", "alpha": 0.25}.items() <= unc.items()
    for key in ("servo_lag", "payload_mass", "friction_compensation", "tracking_lag"):
        lo, hi = unc[key]
        assert lo < hi, key
    for key in ("servo_lag", "tracking_lag"):
        lo, hi = unc[key]
        assert lo < 0 < hi, key  # ms around the [sim] lag
    assert 0 <= unc["payload_mass"][0] < sim["payload_mass"] < unc["payload_mass"][1]
    assert unc["friction_compensation"][0] >= 0 and unc["friction_compensation"][1] <= 1
    data = json.loads(report.read_text())
    after = data["tracking"]["after"]
    # The fitted joint loop leaves the encoder's noise (0.1 mrad RMS), per joint too.
    assert after["rms_mrad"] == pytest.approx(0.1, rel=0.15)
    assert len(after["rms_per_joint_mrad"]) == 6 and after["p95_mrad"] > after["rms_mrad"]
    assert data["tracking"]["before"]["rms_mrad"] > after["rms_mrad"]
    rec = data["recordings"][0]
    assert rec["format"] == "ur-rtde" and rec["rate_hz"] == pytest.approx(125.0)
    assert 0 < rec["target_to_actual"]["lag_ms"] < 2.0  # the joint loop's own, ~1 ms as real arms show


def test_rtde_log_without_commands_gives_the_tracking_but_not_the_servo_lag(files):
    rec = read_recording(files["rtde"])
    assert rec.format == "rtde" and rec.command is None
    result = calibrate([rec], "ur5-cb3")
    assert "servo_lag_per_lookahead" not in result.estimates
    assert abs(result.estimates["payload_mass"].value - HIDDEN_PAYLOAD) < PAYLOAD_TOL
    assert abs(result.estimates["tracking_lag"].value - HIDDEN.tracking_lag) < TRACKING_LAG_TOL  # target_q has it
    snippet = tomllib.loads(result.toml())
    assert "servo_lag_per_lookahead" not in snippet["sim"] and "servo_lag" not in snippet["uncertainty"]
    assert any("cannot be estimated" in n for n in result.notes)


def test_ros2_bag_with_joint_trajectory_commands(files):
    rec = read_recording(files["ros2"])
    assert rec.format == "ros2" and rec.target is None
    result = calibrate([rec], "ur5-cb3")
    assert abs(result.config.servo_lag - HIDDEN.servo_lag) < LAG_TOL
    assert abs(result.estimates["payload_mass"].value - HIDDEN_PAYLOAD) < PAYLOAD_TOL
    payload = result.estimates["payload_mass"]
    assert payload.uncertainty[0] < payload.value < payload.uncertainty[1]
    # Without target_q the arm's lag behind the target shows only in the servo lag's sum: not fitted.
    assert "tracking_lag" not in result.estimates and result.tracking["fitted"] == ["payload_mass",
                                                                                    "friction_compensation"]
    assert any(n.startswith("no recording holds target_q") and "profile's 0.40 ms stands" in n for n in result.notes)
    assert result.config.tracking_lag == PROFILE.tracking_lag


def test_a_hidden_tracking_lag_is_recovered_with_its_uncertainty(lagged_recording, tmp_path):
    """The arm 1.5 ms behind its target instead of the profile's 0.4 ms: the default fit finds it
    within 0.3 ms, and the servo lag, payload and compensation within their tolerances (without
    the lag in the fit, the compensation would drop to ~0.7 to make one). The [uncertainty]
    range is in ms around the [sim] value, as the task file takes it."""
    from skillbus.task.uncertainty import parse_uncertainty

    path = tmp_path / "lagged.csv"
    write_csv(lagged_recording, path, command_prefix="servoj_q_")
    result = calibrate([read_recording(path)], "ur5-cb3")
    lag = result.estimates["tracking_lag"]
    assert abs(lag.value - HIDDEN_TRACKING_LAG) < TRACKING_LAG_TOL
    assert 0 < lag.se < 0.05e-3 and abs(lag.value - HIDDEN_TRACKING_LAG) < 4 * lag.se
    assert abs(result.config.servo_lag - HIDDEN.servo_lag) < LAG_TOL
    assert abs(result.estimates["payload_mass"].value - HIDDEN_PAYLOAD) < PAYLOAD_TOL
    assert abs(result.estimates["friction_compensation"].value - HIDDEN.friction_compensation) < 0.05
    assert result.tracking["after"]["rms_mrad"] == pytest.approx(0.1, rel=0.15)  # the encoder's noise left
    assert not result.notes
    # Six joints tell the lag from the compensation: each joint's friction lags it by its own amount.
    corr = np.array(result.tracking["correlation"])
    assert result.tracking["fitted"] == ["payload_mass", "friction_compensation", "tracking_lag"]
    np.testing.assert_allclose(np.diag(corr), 1.0)
    assert 0.5 < corr[1, 2] < 0.8 and abs(corr[0, 2]) < 0.1
    snippet = tomllib.loads(result.toml())
    sim, unc = snippet["sim"], snippet["uncertainty"]
    assert abs(sim["tracking_lag"] - HIDDEN_TRACKING_LAG) < TRACKING_LAG_TOL
    lo, hi = unc["tracking_lag"]
    assert lo == pytest.approx(-2e3 * lag.se, rel=0.01) and hi == pytest.approx(2e3 * lag.se, rel=0.01)
    # The snippet as a task takes it: every arm's lag within the [sim] value + the range.
    nominal = SimConfig(**{**profile_defaults("ur5-cb3"), **sim})
    arms = parse_uncertainty(unc, nominal).ensemble(nominal)
    offsets = [1e3 * (a.tracking_lag - nominal.tracking_lag) for a in arms]
    assert lo - 1e-9 <= min(offsets) < 0 < max(offsets) <= hi + 1e-9


def test_ros2_bag_with_float64_array_commands_servo_lag_only(files):
    result = calibrate([read_recording(files["ros2-array"], "ros2")], "ur5-cb3", fit=())
    assert set(result.estimates) == {"servo_lag_per_lookahead"}
    assert abs(result.config.servo_lag - HIDDEN.servo_lag) < LAG_TOL


# ------------------------------------------------------------------ refused
def _rewrite(recording: Recording, path, **changes) -> None:
    write_csv(dataclasses.replace(recording, **changes), path, command_prefix="q_cmd_")


def test_a_recording_it_cannot_use_is_refused_with_the_reason(recording, tmp_path):
    n = recording.t.shape[0]
    cases = {}
    short = slice(0, 126)  # 1 s
    cases["too short: 1 s, expected at least 2 s"] = dict(
        t=recording.t[short], actual=recording.actual[short], target=recording.target[short],
        command_t=recording.t[short], command=recording.command[short])
    still = np.repeat(recording.target[:1], n, axis=0)
    cases["has no motion"] = dict(actual=still, target=still, command=still)
    t = recording.t.copy()
    t[500], t[501] = t[501], t[500]
    cases["non-monotonic state timestamps: sample 501"] = dict(t=t, command_t=t)
    # The command 250 ms ahead of the target: beyond the 200 ms searched.
    ahead = np.stack([np.interp(recording.t + 0.25, recording.t, recording.target[:, j]) for j in range(6)], axis=1)
    cases[r"command -> target lag is at the edge of the search range \[-10, 200\] ms"] = dict(command=ahead)
    for k, (reason, changes) in enumerate(cases.items()):
        path = tmp_path / f"bad_{k}.csv"
        _rewrite(recording, path, **changes)
        with pytest.raises(CalibrationError, match=reason):
            calibrate([read_recording(path)], "ur5-cb3", fit=())

    text = (tmp_path / "bad_0.csv").read_text().splitlines()
    header = text[0].split(",")
    keep = [i for i, name in enumerate(header) if name != "actual_q_3"]
    missing = tmp_path / "missing.csv"
    missing.write_text("\n".join(",".join(line.split(",")[i] for i in keep) for line in text) + "\n")
    with pytest.raises(CalibrationError, match="has no column actual_q_3; expected timestamp, target_q_0..5 and "
                                               "actual_q_0..5"):
        read_recording(missing)
    rtde = tmp_path / "rtde.csv"
    write_csv(recording, rtde, command_prefix=None)
    with pytest.raises(CalibrationError, match="has no command columns .* for --format ur-rtde"):
        read_recording(rtde, "ur-rtde")


def test_the_command_line_refuses_in_one_line(tmp_path, capsys):
    bad = tmp_path / "empty.csv"
    bad.write_text("timestamp,target_q_0\n")
    assert main(["calibrate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("skillbus calibrate: error: recording") and "has no column" in err
    assert len(err.strip().splitlines()) == 1


def test_a_stale_stream_is_refused_where_it_freezes(recording, tmp_path):
    """A logger that keeps writing its last packet (ProjectMoose's speedLog.txt): actual_q
    frozen bit for bit right after the arm moved. The recording is refused at the freeze;
    cut before it, it is used."""
    speed = np.abs(np.gradient(recording.actual, recording.t, axis=0)).max(axis=1)
    k = int(np.flatnonzero(speed > 0.3)[len(recording.t) // 4])  # a sample in motion
    frozen = recording.actual.copy()
    frozen[k + 1 :] = frozen[k]
    path = tmp_path / "stale.csv"
    _rewrite(recording, path, actual=frozen)
    with pytest.raises(CalibrationError, match=f"stale actual_q: samples {k + 1} to {len(recording.t) - 1} repeat "
                                               f"sample {k} .*cut the recording before sample {k + 1}"):
        read_recording(path)
    cut = slice(0, k + 1)
    _rewrite(recording, path, t=recording.t[cut], actual=frozen[cut], target=recording.target[cut],
             command_t=recording.t[cut], command=recording.command[cut])
    assert read_recording(path).t.shape == (k + 1,)


def test_a_parameter_at_its_bound_leaves_the_others_their_standard_errors(tmp_path):
    """A log of the base joint alone on an arm with no undeclared payload (as ProjectMoose's
    delayLog.txt calibrates): the fit takes the payload to the simulator's least mass. That
    parameter has no standard error and the whole valid range; the friction compensation
    keeps its own standard error (before, the singular covariance made every error infinite)
    and is recovered."""
    hidden = dataclasses.replace(PROFILE, friction_compensation=0.5, payload_mass=0.0)
    base = simulate_recording(hidden, duration=6.0, seed=1, joints=(0,))
    assert np.ptp(base.target[:, 1:], axis=0).max() == 0.0
    path = tmp_path / "base.csv"
    write_csv(base, path, command_prefix=None)
    result = calibrate([read_recording(path)], "ur5-cb3")
    comp = result.estimates["friction_compensation"]
    assert np.isfinite(comp.se) and 0 < comp.se < 0.05
    assert abs(comp.value - 0.5) < 3 * comp.se
    payload = result.estimates["payload_mass"]
    assert payload.value == pytest.approx(1e-3, abs=1e-6) and np.isnan(payload.se)
    assert payload.uncertainty == (0.0, 10.0)
    assert any(n.startswith("payload_mass ended at its bound 0.001") for n in result.notes)
    # One joint tells the compensation and the lag apart poorly (both lag it by ~its speed): noted.
    assert abs(result.estimates["tracking_lag"].value - PROFILE.tracking_lag) < TRACKING_LAG_TOL
    assert any(n.startswith("friction_compensation and tracking_lag are correlated +0.9") for n in result.notes)
    text = result.toml()
    assert "payload_mass = 0.001  # kg (no standard error: see the notes)" in text
    assert "inf" not in text and "nan" not in text


def test_rows_that_repeat_a_timestamp_count_once_the_first(files, tmp_path):
    """ur_rtde's file recording may write a package twice, or a row read while the package was replaced (one
    package's timestamp, the next one's values): as an execution recording of `skillbus robot` holds them. Each
    timestamp counts once, the first, as executed_on_grid counts it."""
    lines = files["rtde"].read_text().splitlines(keepends=True)
    header, rows = lines[0], lines[1:]
    again = []
    for k, row in enumerate(rows):
        again.append(row)
        if k % 7 == 3:  # a duplicate package, and a torn one: this stamp, the next row's values
            again.append(row)
            nxt = rows[min(k + 1, len(rows) - 1)].split(",")
            again.append(",".join([row.split(",")[0], *nxt[1:]]))
    path = tmp_path / "repeated.csv"
    path.write_text(header + "".join(again))
    original, read = read_recording(files["rtde"]), read_recording(path)
    np.testing.assert_array_equal(read.t, original.t)
    np.testing.assert_array_equal(read.actual, original.actual)
    np.testing.assert_array_equal(read.target, original.target)


def test_a_value_the_search_left_next_to_its_bound_is_on_it():
    """The bounded search stops near a bound, not on it: on a real UR5's base-only log the
    tracking lag ended at 1.5e-8 s (1.5e-5 of its 5 ms range) and, not counted as on the bound,
    got a standard error of 0.74 s and a range the task loader refused. Within 0.1 us (0.1 g,
    1e-4) it is on the bound; a value a recording pins near it is not (a lag of 1.35e-6 s +-
    4e-6, a payload of 1.8 g +- 4.6 found on an arm that carries none)."""
    from skillbus.calib.fit import bound_reached

    assert bound_reached("tracking_lag", 1.52e-8) == 0.0
    assert bound_reached("tracking_lag", 1.35e-6) is None
    assert bound_reached("tracking_lag", 5e-3 - 1e-9) == 5e-3
    assert bound_reached("payload_mass", 1e-3 + 1e-7) == 1e-3  # the simulator's least mass
    assert bound_reached("payload_mass", 1.8e-3) is None
    assert bound_reached("friction_compensation", 1.0 - 1e-5) == 1.0
    assert bound_reached("friction_compensation", 0.62) is None


def test_a_lag_that_ends_on_its_bound_gives_a_range_a_task_takes(tmp_path):
    """An arm with no tracking lag (the profile's is 0.4 ms): the fit takes it to its bound 0,
    says so naming the bound, and the [uncertainty] it writes stays within the fit's range
    (the arm's lag 0-5 ms) and loads as a task's."""
    from skillbus.task.uncertainty import parse_uncertainty

    hidden = dataclasses.replace(PROFILE, tracking_lag=0.0)
    path = tmp_path / "no_lag.csv"
    write_csv(simulate_recording(hidden, duration=6.0, seed=2), path, command_prefix=None)
    result = calibrate([read_recording(path)], "ur5-cb3")
    lag = result.estimates["tracking_lag"]
    assert lag.value < 1e-9 and np.isnan(lag.se)
    assert any(n.startswith("tracking_lag ended at its bound 0 (estimate") for n in result.notes)
    lo, hi = lag.uncertainty
    assert lo == pytest.approx(-1e3 * lag.value) and hi == pytest.approx(5.0 - 1e3 * lag.value)
    text = result.toml()
    assert "-0.0," not in text and "inf" not in text and "nan" not in text
    snippet = tomllib.loads(text)
    nominal = SimConfig(**{**profile_defaults("ur5-cb3"), **snippet["sim"]})
    arms = parse_uncertainty(snippet["uncertainty"], nominal).ensemble(nominal)
    assert all(0.0 <= a.tracking_lag <= 5e-3 + 1e-12 for a in arms)


def test_the_command_line_names_the_default_fit_of_calibrate(capsys):
    """`skillbus calibrate --help` names the fit calibrate() uses by default (the parser does
    not import skillbus.calib, so the text is written out there)."""
    from skillbus.calib import DEFAULT_FIT

    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    assert f"(default: {','.join(DEFAULT_FIT)};" in " ".join(capsys.readouterr().out.split())
