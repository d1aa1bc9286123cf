"""The demonstration recorder end to end: a real recorder process, a real SQLite file,
the `skillbus demos` commands as a user types them, a live stream from a publisher."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from skillbus.bus.demo_messages import DemoItem, DemoReply, DemoUpload, JointState, StreamStop
from skillbus.bus.recorder_client import RecorderClient, RecorderError, fetch_skill_demos
from skillbus.bus.transport import TransportConfig, keys, open_session, put
from skillbus.bus.wire import decode, encode
from skillbus.demos.raw import RawDemo
from skillbus.demos.read import read_demo_file
from skillbus.demos.store import DemoStore
from skillbus.demos.write import write_demo_file
from skillbus.learn.loop import imitate, task_demos
from skillbus.task.spec import load_task
from skillbus.testing.harness import wait_for_subscriber

from ..conftest import ROOT, wait_for

pytestmark = pytest.mark.slow
TASK = ROOT / "tasks" / "paper_5_1.toml"
START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])


def smooth(n: int = 376, rate: float = 125.0, t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    t = t0 + np.arange(n) / rate
    s = (t - t0) / (t[-1] - t0)
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    return t, START + np.outer(mj, GOAL - START)


RTDE_COLUMNS = (
    ["robot_mode", "target_q_0", "target_q_1", "target_q_2", "target_q_3", "target_q_4", "target_q_5", "timestamp"]
    + [f"target_qd_{i}" for i in range(6)]
    + [f"actual_q_{i}" for i in range(6)]
    + [f"actual_qd_{i}" for i in range(6)]
    + [f"actual_current_{i}" for i in range(6)]
    + [f"actual_TCP_pose_{i}" for i in range(6)]
    + ["safety_mode", "runtime_state", "speed_scaling", "actual_execution_time"]
)


def write_rtde(path: Path, delimiter: str = ",", t0: float = 1702540800.125,
               motion: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    t, q = motion or smooth()
    t = t + t0  # RTDE time stamps are controller time, not 0
    rows = [delimiter.join(RTDE_COLUMNS)]
    for ti, qi in zip(t, q, strict=True):
        values = {"timestamp": ti, "robot_mode": 7, "safety_mode": 1, "runtime_state": 2, "speed_scaling": 1.0,
                  "actual_execution_time": 0.7}
        for i in range(6):
            values.update({f"target_q_{i}": qi[i] + 1e-4, f"target_qd_{i}": 0.0, f"actual_q_{i}": qi[i],
                           f"actual_qd_{i}": 0.0, f"actual_current_{i}": 0.5, f"actual_TCP_pose_{i}": 0.1})
        rows.append(delimiter.join(repr(float(values[c])) for c in RTDE_COLUMNS))
    path.write_text("\n".join(rows) + "\n")
    return t, q


@pytest.fixture
def bus(services, tmp_path):
    services.router()
    db = tmp_path / "demos.sqlite"
    proc, log = services.recorder(db)
    session = open_session(TransportConfig(connect=(services.endpoint,)))
    try:
        yield services, db, session, proc, log
    finally:
        session.close()


def demos_cli(services, *args):
    return services.cli("demos", *args, "--connect", services.endpoint)


def count(db: Path) -> int:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as c:
        return c.execute("SELECT COUNT(*) FROM demos").fetchone()[0]


@pytest.mark.processes
def test_every_source_end_to_end(bus, tmp_path):
    services, db, session, _, _ = bus
    t, q = write_rtde(tmp_path / "rtde_comma.csv", ",")
    write_rtde(tmp_path / "rtde_space.csv", " ")
    t_ref, q_ref = smooth()
    raw_rad = RawDemo(t=t_ref, q=q_ref, units="rad", source="x", fmt="csv", meta={})
    write_demo_file(raw_rad, tmp_path / "generic_rad.csv", "csv")
    raw_deg = RawDemo(t=t_ref, q=np.rad2deg(q_ref), units="deg", source="x", fmt="csv", meta={})
    write_demo_file(raw_deg, tmp_path / "generic_deg.csv", "csv")
    write_demo_file(raw_rad, tmp_path / "demo.json", "json")
    write_demo_file(raw_rad, tmp_path / "demo.npz", "npz")
    files = ["rtde_comma.csv", "rtde_space.csv", "generic_rad.csv", "generic_deg.csv", "demo.json", "demo.npz"]
    # The same motion in six files: refused as duplicates by default, nothing stored.
    done = demos_cli(services, "import", *[str(tmp_path / f) for f in files], "--skill", "pick")
    # Files outside where the import runs keep their absolute paths as sources.
    assert done.returncode != 0 and f"has the same samples as '{tmp_path / 'rtde_comma.csv'}' of the same import" \
        in done.stderr
    assert "--allow-duplicate" in done.stderr and count(db) == 0
    done = demos_cli(services, "import", *[str(tmp_path / f) for f in files], "--skill", "pick", "--allow-duplicate")
    assert done.returncode == 0, done.stderr
    assert "stored 6 demonstration(s) of skill pick" in done.stdout

    client = RecorderClient(session)
    items = client.get(skill="pick")
    assert [i.source for i in items] == [str(tmp_path / f) for f in files]
    assert [i.fmt for i in items] == ["ur_rtde", "ur_rtde", "csv", "csv", "json", "npz"]
    # Kept exactly as recorded: RTDE controller time stamps, degrees in degrees.
    assert np.array_equal(items[0].t, t) and np.array_equal(items[0].q, q)
    assert np.array_equal(items[3].q, np.rad2deg(q_ref)) and items[3].units == "deg"
    # And the learner sees them in radians, from t = 0.
    demos = fetch_skill_demos(session, "pick")
    for d in demos:
        assert d.t[0] == 0.0
        np.testing.assert_allclose(d.q, q_ref, atol=1e-12)

    listing = demos_cli(services, "list")
    assert listing.returncode == 0 and "pick (6)" in listing.stdout
    assert demos_cli(services, "simulate", "--skill", "other", "-n", "2").returncode == 0
    one = demos_cli(services, "list", "--skill", "pick")
    assert one.stdout.splitlines()[0] == "skill pick: 6 demonstration(s) (1 other skill(s) stored)", one.stdout
    assert "other" not in one.stdout.split("\n", 1)[1]
    shown = demos_cli(services, "show", str(items[3].id))
    assert "376 samples over 3.000 s, units deg" in shown.stdout
    out = tmp_path / "exported.json"
    assert demos_cli(services, "export", str(items[0].id), "--out", str(out)).returncode == 0
    back = read_demo_file(out)
    assert np.array_equal(back.t, t) and np.array_equal(back.q, q)
    gone = demos_cli(services, "delete", str(items[5].id))
    assert gone.returncode == 0 and count(db) == 7
    missing = demos_cli(services, "delete", "999")
    assert missing.returncode == 2 and "no demonstration with id 999" in missing.stderr


@pytest.mark.processes
def test_simulated_demos_give_the_learner_the_in_process_promp(bus, tmp_path):
    services, db, session, _, _ = bus
    done = demos_cli(services, "simulate", "--task", str(TASK))
    assert done.returncode == 0, done.stderr
    assert "stored 10 simulated demonstration(s) of skill ur5_sweep" in done.stdout
    task = load_task(TASK)
    from_recorder = imitate(task, fetch_skill_demos(session, task.skill.name))
    in_process = imitate(task, task_demos(task))
    assert np.array_equal(from_recorder.mean, in_process.mean)
    assert np.array_equal(from_recorder.cov, in_process.cov)
    # The learner command asks the recorder itself.
    out = tmp_path / "run"
    learned = services.cli("learn", str(TASK), "--demos", "recorder", "--updates", "1", "--out", str(out),
                           "--no-progress", "--connect", services.endpoint)
    assert learned.returncode == 0, learned.stderr
    assert "imitating 10 demonstration(s) of skill ur5_sweep from the recorder" in learned.stderr
    with np.load(out / "result.npz") as r:
        assert np.array_equal(r["promp_mean"], in_process.mean)


@pytest.mark.processes
def test_learner_refuses_recorded_demos_that_do_not_fit_the_task_unless_accepted(bus, tmp_path):
    services, db, session, _, _ = bus
    # Demos of the same skill recorded from another start: shoulder_lift 0.3 rad away.
    other = tmp_path / "other_start.toml"
    other.write_text(TASK.read_text().replace("start = [0.2, -1.8, 1.6, -1.4, -0.6, -0.3]",
                                              "start = [0.2, -1.5, 1.6, -1.4, -0.6, -0.3]"))
    done = demos_cli(services, "simulate", "--task", str(other))
    assert done.returncode == 0, done.stderr
    out = tmp_path / "refused"
    refused = services.cli("learn", str(TASK), "--demos", "recorder", "--updates", "1", "--out", str(out),
                           "--no-progress", "--no-rerun", "--connect", services.endpoint)
    assert refused.returncode == 2
    assert "demo 0" in refused.stderr and "shoulder_lift_joint" in refused.stderr
    assert "0.3 rad from the task's start" in refused.stderr and "--accept-demos" in refused.stderr
    assert json.loads((out / "run.json").read_text())["status"] == "failed"
    accepted = services.cli("learn", str(TASK), "--demos", "recorder", "--updates", "1", "--out",
                            str(tmp_path / "accepted"), "--no-progress", "--no-rerun", "--accept-demos",
                            "--connect", services.endpoint)
    assert accepted.returncode == 0, accepted.stderr
    assert "warning: demo 0" in accepted.stderr


@pytest.mark.processes
def test_live_stream_is_recorded_with_gaps_and_disorder_reported(bus, tmp_path):
    services, db, session, _, _ = bus
    key = "robot/ur5/joint_states"
    proc, log = services.start("demos", "record", "--skill", "live", "--from", key, "--connect", services.endpoint,
                               name="record")
    wait_for(lambda: b"recording" in log.read_bytes(), 30, "the recorder CLI to listen")
    wait_for_subscriber(session, key)  # its subscriber is known through the router: our puts reach it
    t, q = smooth(n=500, rate=250.0, t0=100.0)  # a 2 s demonstration at 250 Hz
    sent = 0
    for i in range(len(t)):
        if 200 <= i < 215:
            continue  # 15 dropped samples: a 64 ms gap
        put(session, key, encode(JointState(float(t[i]), tuple(q[i]))))
        sent += 1
        if i == 300:  # one sample from the past arrives late
            put(session, key, encode(JointState(float(t[100]), tuple(q[100]))))
        if i % 25 == 0:
            time.sleep(0.01)  # paced like a live stream, not one burst
    put(session, key, b"not a joint state")
    put(session, key, encode(StreamStop()))
    proc.wait(timeout=60)
    text = log.read_text()
    assert proc.returncode == 0, text
    assert "1 sample(s) arrived out of order and were dropped" in text
    assert "1 malformed message(s) were rejected" in text
    assert "gap" in text
    (item,) = RecorderClient(session).get(skill="live")
    assert item.fmt == "stream" and item.t.shape == (sent,)
    assert np.all(np.diff(item.t) > 0)


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    t, q = smooth()
    cases = {}

    def csv_with(name: str, rows_fn, header="time,q0,q1,q2,q3,q4,q5", units="# units: rad"):
        lines = [units, header] if units else [header]
        lines += [rows_fn(i, ti, qi) for i, (ti, qi) in enumerate(zip(t, q, strict=True))]
        path = tmp_path / name
        path.write_text("\n".join(lines) + "\n")
        return path

    row = lambda i, ti, qi: ",".join(repr(float(v)) for v in (ti, *qi))
    cases["missing joint column"] = (
        csv_with("no_q5.csv", lambda i, ti, qi: ",".join(repr(float(v)) for v in (ti, *qi[:5])),
                 header="time,q0,q1,q2,q3,q4"), "no column q5")
    cases["NaN"] = (csv_with("nan.csv", lambda i, ti, qi: row(i, ti, qi).replace(repr(float(qi[2])), "nan", 1)
                             if i == 40 else row(i, ti, qi)), "is nan, expected a finite number")
    cases["time backwards"] = (csv_with("back.csv", lambda i, ti, qi: row(i, ti - 0.5 if i == 100 else ti, qi)), "back in time at line 103")
    cases["out of limits"] = (csv_with("limits.csv", lambda i, ti, qi: row(i, ti, [*qi[:2], 4.0, *qi[3:]])
                                       if i == 10 else row(i, ti, qi)), "outside the UR5 limits")
    cases["too short"] = (csv_with("short.csv", lambda i, ti, qi: row(i, ti * 0.05, qi)), "too short")
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    cases["empty file"] = (empty, "is empty")
    semi = tmp_path / "semicolon.csv"
    semi.write_text((tmp_path / "no_q5.csv").read_text().replace(",", ";"))
    cases["wrong delimiter"] = (semi, "separated")
    garbage = tmp_path / "garbage.csv"
    garbage.write_bytes(bytes(range(256)) * 20)
    cases["binary garbage"] = (garbage, "binary")
    cases["units not declared"] = (csv_with("nounits.csv", row, units=None), "does not declare its units")
    still = tmp_path / "still.json"
    write_demo_file(RawDemo(t=t, q=np.tile(q[0], (len(t), 1)), units="rad", source="x", fmt="json", meta={}), still, "json")
    cases["no motion"] = (still, "barely moves")
    npz = tmp_path / "no_q.npz"
    np.savez(npz, t=t)
    cases["npz without q"] = (npz, "no array 'q'")
    text = tmp_path / "text.csv"
    text.write_text("# units: rad\ntime,q0,q1,q2,q3,q4,q5\n0,a,b,c,d,e,f\n")
    cases["not a number"] = (text, "not a number")
    return cases


@pytest.mark.processes
def test_bad_inputs_are_refused_and_nothing_is_stored(bus, tmp_path):
    services, db, session, _, _ = bus
    assert demos_cli(services, "simulate", "--task", str(TASK), "-n", "2").returncode == 0
    before = count(db)
    cases = _bad_files(tmp_path)
    assert len(cases) >= 10
    good = tmp_path / "good.json"
    t, q = smooth()
    write_demo_file(RawDemo(t=t, q=q, units="rad", source="x", fmt="json", meta={}), good, "json")
    for problem, (path, needle) in cases.items():
        # A bad file in an import with a good one: the whole import is refused.
        done = demos_cli(services, "import", str(good), str(path), "--skill", "bad")
        assert done.returncode == 2, f"{problem}: {done.stdout}"
        assert path.name in done.stderr and needle.lower() in done.stderr.lower(), f"{problem}: {done.stderr}"
        assert count(db) == before, problem
    # The recorder checks again what a client sends, whatever the client checked.
    client = RecorderClient(session)
    nan_q = q.copy()
    nan_q[7, 3] = np.nan
    for q_bad, needle in ((nan_q, "NaN"), (q + 10.0, "limit"), (q[::-1].copy(), None)):
        t_bad = t if needle else t[::-1].copy()
        item = DemoItem(source="direct", fmt="stream", units="rad", t=t_bad, q=q_bad)
        with pytest.raises(RecorderError) as err:
            client._ask(keys.demos_add, DemoUpload("bad", (item,)))
        assert "direct" in str(err.value)
    garbage = session.get(keys.demos_add, payload=b"\x00garbage", timeout=10)
    (reply,) = [r for r in garbage if r.ok is not None]
    assert not decode(reply.ok.payload.to_bytes(), DemoReply).ok
    assert count(db) == before
    with DemoStore(db) as store:
        assert store.integrity_check() == "ok"


@pytest.mark.processes
def test_kill_9_mid_import_leaves_no_partial_demo(services, tmp_path):
    services.router()
    db = tmp_path / "demos.sqlite"
    proc, log = services.recorder(db, "--test-insert-delay", "0.02", log_level="debug")
    session = open_session(TransportConfig(connect=(services.endpoint,)))
    try:
        client = RecorderClient(session, timeout=10)
        t, q = smooth()
        client.upload("kept", [RawDemo(t=t, q=q, units="rad", source="first", fmt="stream", meta={})])
        items = [RawDemo(t=t, q=q + 0.001 * i, units="rad", source=f"big-{i}", fmt="stream", meta={}) for i in range(100)]
        failure = []
        sender = threading.Thread(target=lambda: failure.append(_try(client.upload, "big", items)), daemon=True)
        sender.start()
        wait_for(lambda: b"storing 100 demonstration(s)" in log.read_bytes(), 60, "the import to start")
        time.sleep(0.3)  # ~15 of 100 rows written inside the open transaction
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        sender.join(30)
    finally:
        session.close()
    assert failure and isinstance(failure[0], RecorderError)
    with DemoStore(db) as store:
        assert store.integrity_check() == "ok"
        assert store.skills() == {"kept": 1}
        assert store.count() == 1
    # The recorder starts again on the same file and serves it.
    services.recorder(db, name="recorder2")
    again = demos_cli(services, "list")
    assert again.returncode == 0 and "kept (1)" in again.stdout


def _try(fn, *args):
    try:
        return fn(*args)
    except Exception as exc:  # the result of the interrupted call, checked by the test
        return exc


@pytest.mark.processes
def test_two_imports_at_the_same_time_both_land(bus, tmp_path):
    services, db, session, _, _ = bus
    t, q = smooth()
    paths = []
    for i in range(6):
        p = tmp_path / f"d{i}.npz"
        write_demo_file(RawDemo(t=t, q=q + 0.01 * i, units="rad", source="x", fmt="npz", meta={}), p, "npz")
        paths.append(str(p))
    procs = [
        services.start("demos", "import", *paths[:3], "--skill", "a", "--connect", services.endpoint, name="imp_a"),
        services.start("demos", "import", *paths[3:], "--skill", "b", "--connect", services.endpoint, name="imp_b"),
    ]
    for proc, log in procs:
        proc.wait(60)
        assert proc.returncode == 0, log.read_text()
    with DemoStore(db) as store:
        assert store.skills() == {"a": 3, "b": 3}


def test_a_demo_stored_before_is_refused_unless_duplicates_are_allowed(tmp_path):
    """The store itself (no bus): the same samples again, later or under another skill."""
    from skillbus.demos.store import DuplicateDemoError

    t, q = smooth()
    raw = RawDemo(t=t, q=q, units="rad", source="rec_01.csv", fmt="csv", meta={})
    again = RawDemo(t=t, q=q, units="rad", source="rec_01_copy.csv", fmt="csv", meta={})
    other = RawDemo(t=t, q=q + 1e-9, units="rad", source="rec_02.csv", fmt="csv", meta={})
    with DemoStore(tmp_path / "demos.sqlite") as store:
        (first,) = store.add("pick", [raw])
        with pytest.raises(DuplicateDemoError, match=rf"demo 'rec_01_copy.csv' is already stored: demo {first} of "
                                                    r"skill 'pick' \(from 'rec_01.csv'\).*--allow-duplicate"):
            store.add("place", [other, again])  # refused whole: rec_02 is not stored either
        assert store.count() == 1
        assert len(store.add("place", [other, again], allow_duplicate=True)) == 2
        assert store.count() == 3 and store.integrity_check() == "ok"


@pytest.mark.processes
def test_import_warnings_name_the_file_once_and_its_lines(bus, tmp_path):
    services, db, _, _, _ = bus
    path = tmp_path / "rep.csv"
    write_rtde(path)
    lines = path.read_text().splitlines()
    lines.insert(100, lines[99])  # line 101 repeats line 100: the same sample twice
    path.write_text("\n".join(lines) + "\n")
    done = demos_cli(services, "import", str(path), "--skill", "pick")
    assert done.returncode == 0, done.stderr
    (warning,) = [w for w in done.stdout.splitlines() if w.startswith("warning:")]
    assert warning.startswith(f"warning: demo '{path}' has 1 repeated time stamp, the first at line 101")
    assert "as at line 100" in warning and warning.count("rep.csv") == 1


@pytest.mark.processes
def test_rtde_files_keep_their_paths_and_rates_and_split_on_import(bus, tmp_path):
    """Two robot_data.csv (record.py's default name) from two folders stay apart; the measured
    rate is stored and shown; an RTDE session of two motions is cut at its rests."""
    services, db, session, _, _ = bus
    for folder, t0 in (("monday", 100.0), ("tuesday", 200.0)):
        (tmp_path / folder).mkdir()
        write_rtde(tmp_path / folder / "robot_data.csv", t0=t0)
    t, q = smooth()
    rest = np.repeat(q[-1:], 250, axis=0)  # 2 s at the goal, then the way back
    two = (np.arange(2 * len(t) + 250) / 125.0, np.concatenate([q, rest, q[::-1]]))
    write_rtde(tmp_path / "session.csv", motion=two)
    services.cli_cwd = tmp_path  # where the user runs the import
    done = demos_cli(services, "import", "monday/robot_data.csv", "./tuesday/robot_data.csv", "--skill", "pick")
    assert done.returncode == 0, done.stderr
    assert "monday/robot_data.csv: 376 samples over 3.000 s, measured at 125 Hz" in done.stdout
    split = demos_cli(services, "import", "session.csv", "--skill", "pick", "--split", "rest")
    assert split.returncode == 0, split.stderr
    assert "session.csv: 2 demonstrations, s from the first sample: 0.000-" in split.stdout
    items = RecorderClient(session).get(skill="pick")
    assert [i.source for i in items[:2]] == ["monday/robot_data.csv", "tuesday/robot_data.csv"]
    assert [i.source.split(" ")[0] for i in items[2:]] == ["session.csv", "session.csv"]
    assert all(json.loads(i.meta_json)["rate_hz"] == pytest.approx(125.0, rel=1e-4) for i in items)
    assert all(json.loads(i.meta_json)["n_lost"] == 0 for i in items)
    assert [json.loads(i.meta_json)["split"] for i in items[2:]] == ["rest", "rest"]
    listing = demos_cli(services, "list", "--skill", "pick")
    rows = listing.stdout.splitlines()[1:]
    assert len(rows) == 4 and all("125 Hz" in row for row in rows), listing.stdout
    assert "monday/robot_data.csv" in rows[0] and "tuesday/robot_data.csv" in rows[1]
    shown = demos_cli(services, "show", str(items[0].id))
    assert "376 samples over 3.000 s, units rad, measured at 125 Hz" in shown.stdout
    with DemoStore(db) as store:  # the paths fit the store as it was: no migration
        assert store.schema_version == 1
