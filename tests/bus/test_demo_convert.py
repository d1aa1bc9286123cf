"""Demonstration data between its shapes (skillbus.bus.demo_wire), through the real wire
encoding (skillbus.bus.wire.encode / decode) and a real SQLite store in tmp_path.

    RawDemo --item_from_raw--> DemoItem --encode--> bytes --decode--> DemoItem --raw_from_item--> RawDemo
    StoredDemo --item_from_stored--> DemoItem          RawDemo --demo_from_raw--> Demonstration
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest

import skillbus.demos as demo_room
from skillbus.bus import demo_messages
from skillbus.bus.demo_messages import DemoItem, DemoReply, DemoUpload
from skillbus.bus.demo_wire import demo_from_raw, item_from_raw, item_from_stored, raw_from_demo, raw_from_item
from skillbus.bus.schema import MessageError, pack_array
from skillbus.bus.wire import decode, encode
from skillbus.demos import formats as demos
from skillbus.demos import raw as demo_raw
from skillbus.demos import read as demo_read
from skillbus.demos.check import check_demo
from skillbus.demos.formats import Demonstration
from skillbus.demos.raw import DemoError, RawDemo, line_runs
from skillbus.demos.read import read_demo_file
from skillbus.demos.store import DemoStore
from skillbus.demos.write import write_demo_file
from skillbus.robot.model import JOINT_NAMES, N_JOINTS

ROOT = Path(__file__).resolve().parents[2]
START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])


def trajectory(duration: float = 1.0, rate: float = 125.0, t0: float = 3712.456) -> tuple[np.ndarray, np.ndarray]:
    """A minimum-jerk motion, t as a controller clock (not from 0), q in rad."""
    t = np.arange(int(round(duration * rate)) + 1) / rate
    s = t / duration
    return t0 + t, START + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * (GOAL - START)


def csv_file(path: Path, t: np.ndarray, q: np.ndarray, units: str = "deg", comment_every: int = 0) -> Path:
    """A generic CSV recording; with comment_every, a comment and a blank line after every
    that many samples, so that the samples' file lines are not consecutive."""
    lines = [f"# units: {units}", ",".join(("time", *JOINT_NAMES))]
    for i, (ti, row) in enumerate(zip(t.tolist(), q.tolist(), strict=True)):
        lines.append(",".join(repr(v) for v in (ti, *row)))
        if comment_every and (i + 1) % comment_every == 0:
            lines += ["# operator paused", ""]
    path.write_text("\n".join(lines) + "\n")
    return path


def wire(raw: RawDemo) -> RawDemo:
    """raw -> item -> the bytes of an upload -> item -> raw."""
    data = encode(DemoUpload("pick", (item_from_raw(raw),)))
    (item,) = decode(data, DemoUpload).demos
    return raw_from_item(item)


def assert_same_raw(back: RawDemo, raw: RawDemo) -> None:
    assert back.t.dtype == raw.t.dtype == np.float64 and back.q.dtype == np.float64
    assert back.t.tobytes() == raw.t.tobytes() and back.q.tobytes() == raw.q.tobytes()
    assert (back.units, back.source, back.fmt) == (raw.units, raw.source, raw.fmt)
    assert back.meta == raw.meta


# ------------------------------------------------------------------ round trips
def odd_raw() -> RawDemo:
    """Values a float round trip through text would not keep: NaN payloads, -0.0, subnormals."""
    t, q = trajectory(0.2)
    q = q.copy()
    q[1] = [0.1 + 0.2, -0.0, 1e-310, 1 / 3, -2 / 3, 5e-324]
    q[2, 0] = np.frombuffer(np.array([0x7FF8_0000_0000_1234], dtype="<u8").tobytes(), dtype="<f8")[0]
    t = t.copy()
    t[3] = np.inf
    return RawDemo(t=t, q=q, units="rad", source="robot/ur5/joint_states", fmt="stream",
                   meta={"out_of_order": 2, "rejected": 0, "nested": {"a": [1, 2.5, None, "x"]}})


def test_round_trip_raw_item_bytes_item_raw_bit_for_bit(tmp_path):
    t, q = trajectory()
    raws = [
        read_demo_file(csv_file(tmp_path / "rec_01.csv", t, np.rad2deg(q))),
        read_demo_file(csv_file(tmp_path / "paused.csv", t, q, units="rad", comment_every=40)),
        odd_raw(),
        RawDemo(t=t, q=q, units="rad", source="bag /joint_states 0.000-1.000 s", fmt="rosbag",
                meta={"bag": "session_bag", "topic": "/joint_states", "from_s": 0.0, "to_s": 1.0}),
    ]
    write_demo_file(raws[0], tmp_path / "rec_01.json", "json")
    write_demo_file(raws[0], tmp_path / "rec_01.npz", "npz")
    raws += [read_demo_file(tmp_path / "rec_01.json"), read_demo_file(tmp_path / "rec_01.npz")]
    for raw in raws:
        assert_same_raw(wire(raw), raw)
    # In a reply too, and re-encoding the decoded message gives the same bytes.
    reply = DemoReply(ok=True, demos=tuple(item_from_raw(r) for r in raws))
    data = encode(reply)
    back = decode(data, DemoReply)
    assert encode(back) == data
    for item, raw in zip(back.demos, raws, strict=True):
        assert_same_raw(raw_from_item(item), raw)
        assert item.n_samples == raw.n_samples
        assert np.float64(item.duration).tobytes() == np.float64(float(raw.t[-1]) - float(raw.t[0])).tobytes()


def test_an_empty_recording_round_trips():
    raw = RawDemo(t=np.zeros(0), q=np.zeros((0, N_JOINTS)), units="deg", source="empty.csv", fmt="csv",
                  meta={"header_line": 2, "lines": []})
    item = item_from_raw(raw)
    assert (item.n_samples, item.duration) == (0, 0.0)
    assert_same_raw(wire(raw), raw)


def test_line_runs_compaction(tmp_path):
    t, q = trajectory()  # 126 samples
    raw = read_demo_file(csv_file(tmp_path / "paused.csv", t, q, units="rad", comment_every=50))
    lines = raw.meta["lines"]
    assert len(lines) == 126 and lines[:2] == [3, 4] and lines[50] == 55  # after '# operator paused' and a blank
    item = item_from_raw(raw)
    meta = json.loads(item.meta_json)
    assert "lines" not in meta and meta["line_runs"] == [[3, 50], [55, 50], [107, 26]] == line_runs(lines)
    assert meta["columns"] == ["time", *JOINT_NAMES] and meta["header_line"] == 2 and meta["units_line"] == 1
    assert len(item.meta_json) < 300  # three runs instead of 126 line numbers
    back = raw_from_item(item)
    assert back.meta["lines"] == lines and "line_runs" not in back.meta
    # A recording without file lines has no line_runs.
    stream = RawDemo(t=t, q=q, units="rad", source="k", fmt="stream", meta={})
    assert json.loads(item_from_raw(stream).meta_json) == {}


def test_warnings_after_the_wire_name_file_lines(tmp_path):
    """What the recorder reports about an upload names the file's lines, as on the client."""
    t, q = trajectory()
    t = t.copy()
    t[60] = t[59]  # a repeated time stamp, sample 60, after one pause: file line 60 + 3 + 2
    raw = read_demo_file(csv_file(tmp_path / "rep.csv", t, q, units="rad", comment_every=50))
    here, there = check_demo(raw).warnings, check_demo(wire(raw)).warnings
    assert here == there and any("the first at line 65 " in w for w in there), there


def test_line_runs_that_do_not_cover_the_samples_are_dropped():
    t, q = trajectory(0.1)
    for runs in ([[3, 5]], [[3, len(t) + 1]], "3-16", [[0, len(t)]], [[3, True]]):
        item = DemoItem(source="x.csv", fmt="csv", units="rad", t=t, q=q,
                        meta_json=json.dumps({"line_runs": runs, "delimiter": ","}))
        assert raw_from_item(item).meta == {"delimiter": ","}, runs


def test_a_bad_meta_json_is_a_demo_error():
    t, q = trajectory(0.1)
    for text, needle in (("{not json", "meta_json is not JSON"), ("[1, 2]", "meta_json must be a JSON object")):
        item = DemoItem(source="x.csv", fmt="csv", units="rad", t=t, q=q, meta_json=text)
        with pytest.raises(DemoError, match=re.escape(f"demo 'x.csv': {needle}")):
            raw_from_item(item)


# --------------------------------------------------------------- the store
def test_a_stored_demo_listed_without_samples_reports_n_samples_and_duration(tmp_path):
    t, q = trajectory(2.0)
    raw = read_demo_file(csv_file(tmp_path / "rec_01.csv", t, np.rad2deg(q)))
    with DemoStore(tmp_path / "demos.sqlite") as store:
        (demo_id,) = store.add("pick", [raw], [["a warning"]])
        (listed,) = store.list("pick")
        (got,) = store.get([demo_id])
    duration = float(t[-1] - t[0])
    for stored in (listed, got):
        assert (stored.id, stored.skill, stored.n_samples, stored.duration) == (demo_id, "pick", 251, duration)
        assert stored.warnings == ("a warning",)
        # The store adds nothing to meta: it is the meta stored (the reader's, without lines).
        assert stored.raw.meta == {k: v for k, v in raw.meta.items() if k != "lines"}
    assert listed.raw.t.shape == (0,) and listed.raw.q.shape == (0, N_JOINTS)

    # listed: an item without samples that still says how long the demo is
    (item,) = decode(encode(DemoReply(ok=True, demos=(item_from_stored(listed),))), DemoReply).demos
    assert item.t.shape == (0,) and item.q.shape == (0, N_JOINTS)
    assert (item.id, item.skill, item.created, item.warnings) == (demo_id, "pick", listed.created, ("a warning",))
    assert item.n_samples == 251 and item.duration == duration
    # ... with copies in meta_json for older clients, which read them there
    meta = json.loads(item.meta_json)
    assert meta["n_samples"] == 251 and meta["duration"] == duration

    # got: the samples as recorded, bit for bit, and the same numbers
    (item,) = decode(encode(DemoReply(ok=True, demos=(item_from_stored(got),))), DemoReply).demos
    assert item.n_samples == 251 and item.duration == duration
    back = raw_from_item(item)
    assert back.t.tobytes() == raw.t.tobytes() and back.q.tobytes() == raw.q.tobytes()
    assert (back.units, back.fmt, back.source) == ("deg", "csv", "rec_01.csv")


def test_stored_demos_become_demonstrations_in_radians_from_t_0(tmp_path):
    t, q = trajectory()
    raw = read_demo_file(csv_file(tmp_path / "rec_01.csv", t, np.rad2deg(q)))
    with DemoStore(tmp_path / "demos.sqlite") as store:
        store.add("pick", [raw])
        (stored,) = store.list("pick", with_samples=True)
        (listed,) = store.list("pick")
    demo = demo_from_raw(stored.raw)
    checked = check_demo(raw).demo  # no repeated time stamps here: the same samples
    assert isinstance(demo, Demonstration) and demo.source == "rec_01.csv"
    assert demo.t[0] == 0.0 and np.array_equal(demo.t, checked.t) and np.array_equal(demo.q, checked.q)
    assert np.array_equal(demo.q, np.deg2rad(raw.q))
    with pytest.raises(DemoError, match="demo 'rec_01.csv' has no samples"):
        demo_from_raw(listed.raw)


def test_a_demonstration_as_a_recording():
    t, q = trajectory()
    demo = Demonstration(t=t - t[0], q=q, source="simulated", meta={"index": 3})
    raw = raw_from_demo(demo, source="simulated-0-003", fmt="simulated", meta={"seed": 0, "index": 3})
    assert (raw.units, raw.fmt, raw.source, raw.meta) == ("rad", "simulated", "simulated-0-003", {"seed": 0, "index": 3})
    assert raw.t.tobytes() == demo.t.tobytes() and raw.q.tobytes() == demo.q.tobytes()
    assert_same_raw(wire(raw), raw)


# ------------------------------------------------------- older senders, limits
def old_item(t: np.ndarray, q: np.ndarray, meta: dict) -> dict:
    """A demo item as a sender older than n_samples and duration wrote it."""
    return {"source": "rec_01.csv", "fmt": "csv", "units": "deg", "t": pack_array(t), "q": pack_array(q),
            "meta_json": json.dumps(meta), "id": 7, "skill": "pick", "created": "2025-06-01T12:00:03.512204+00:00",
            "warnings": []}


def reply_of(*items: dict) -> bytes:
    return msgpack.packb({"v": 1, "type": "demo_reply", "ok": True, "error": "", "ids": [], "warnings": [],
                          "demos": list(items), "skills": {"pick": 1}}, use_bin_type=True)


def test_an_item_from_an_older_recorder_decodes():
    empty_t, empty_q = np.zeros(0), np.zeros((0, N_JOINTS))
    # docs/protocol.md: the listing of an older recorder, n_samples and duration only in meta_json
    listed = old_item(empty_t, empty_q, {"columns": ["time", "q0", "q1", "q2", "q3", "q4", "q5"], "delimiter": ",",
                                         "header_line": 2, "units_line": 1, "n_samples": 376, "duration": 3.0})
    (item,) = decode(reply_of(listed), DemoReply).demos
    assert (item.n_samples, item.duration) == (376, 3.0) and item.t.shape == (0,)
    assert type(item.n_samples) is int and type(item.duration) is float
    # re-encoded, the fields are explicit, and decode to the same
    again = encode(decode(reply_of(listed), DemoReply))
    assert encode(decode(again, DemoReply)) == again
    (item,) = decode(again, DemoReply).demos
    assert (item.n_samples, item.duration) == (376, 3.0)

    # with samples: t says how many and how long (whatever meta_json holds)
    t, q = trajectory()
    (item,) = decode(reply_of(old_item(t, q, {"n_samples": 5, "duration": 0.5})), DemoReply).demos
    assert item.n_samples == len(t) and item.duration == float(t[-1]) - float(t[0])

    # neither fields nor usable copies: 0 and 0.0
    for meta_json in ("{}", "[]", "{not json", "[" * 20000, json.dumps({"n_samples": True, "duration": "3 s"}),
                      json.dumps({"n_samples": -1, "duration": 10**400})):
        bad = {**old_item(empty_t, empty_q, {}), "meta_json": meta_json}
        (item,) = decode(reply_of(bad), DemoReply).demos
        assert (item.n_samples, item.duration) == (0, 0.0), meta_json


def test_an_older_client_upload_decodes():
    t, q = trajectory()
    wire_item = {**old_item(t, q, {"delimiter": ","}), "id": 0, "skill": "", "created": ""}
    data = msgpack.packb({"v": 1, "type": "demo_upload", "skill": "pick", "demos": [wire_item]}, use_bin_type=True)
    (item,) = decode(data, DemoUpload).demos
    assert item.n_samples == len(t) and item.duration == float(t[-1]) - float(t[0])
    assert raw_from_item(item).t.tobytes() == t.tobytes()


def test_n_samples_and_duration_on_the_wire_are_checked():
    t, q = trajectory(0.1)
    good = item_from_raw(RawDemo(t=t, q=q, units="rad", source="x", fmt="stream"))
    for change, error in (
        ({"n_samples": len(t) + 1}, f"demos[0]: field 'n_samples' is {len(t) + 1}, expected {len(t)}, the length of t"),
        ({"n_samples": -1}, "demos[0]: field 'n_samples' is -1, expected an integer in [0, 600001]"),
        ({"n_samples": 1.0}, "demos[0]: field 'n_samples' is 1.0, expected an integer in [0, 600001]"),
        ({"duration": "1 s"}, "demos[0]: field 'duration' is '1 s', expected a number"),
    ):
        body = {"v": 1, "type": "demo_upload", "skill": "pick", "demos": [{**good.to_wire(), **change}]}
        with pytest.raises(MessageError) as exc:
            decode(msgpack.packb(body, use_bin_type=True))
        assert str(exc.value) == error
    # A listing's n_samples is not tied to its (empty) t; its duration may be any number.
    listing = DemoItem(source="x", fmt="stream", units="rad", t=np.zeros(0), q=np.zeros((0, N_JOINTS)),
                       n_samples=600_001, duration=1200.0)
    (item,) = decode(encode(DemoReply(ok=True, demos=(listing,))), DemoReply).demos
    assert (item.n_samples, item.duration) == (600_001, 1200.0)


# ----------------------------------------------------------------- boundaries
def test_units_and_formats_are_defined_once():
    assert demo_room.UNITS is demos.UNITS and demo_room.RAW_FORMATS is demos.RAW_FORMATS
    assert demo_raw.UNITS is demos.UNITS and demo_raw.RAW_FORMATS is demos.RAW_FORMATS and demo_read.UNITS is demos.UNITS
    assert demo_messages._UNITS is demos.UNITS and demo_messages._DEMO_FORMATS is demos.RAW_FORMATS


def test_only_messages_and_demo_convert_build_demo_items():
    """The other modules convert through skillbus.bus.demo_wire (the tests may build items)."""
    allowed = {ROOT / "shared/skillbus/bus/demo_messages.py", ROOT / "shared/skillbus/bus/demo_wire.py"}
    builders = [path.relative_to(ROOT) for folder in ("shared", "services") for path in (ROOT / folder).rglob("*.py")
                if path not in allowed and re.search(r"\bDemoItem\(", path.read_text())]
    assert builders == []


def test_meta_json_nested_too_deeply_is_a_demo_error():
    t, q = trajectory(0.1)
    deep = "[" * 20_000 + "]" * 20_000  # 40 kB: within the wire's 64 KiB for meta_json, too deep for json.loads
    item = decode(encode(DemoUpload("pick", (DemoItem(source="x.csv", fmt="csv", units="rad", t=t, q=q,
                                                      meta_json=deep),))), DemoUpload).demos[0]
    with pytest.raises(DemoError, match=re.escape("demo 'x.csv': meta_json is nested too deeply")):
        raw_from_item(item)


# ------------------------------------------------- checks before the network
def _demos_cli(capsys, *args: str) -> tuple[int, str]:
    """`skillbus demos ...` in this process, against a port where no router listens."""
    from skillbus.cli import main

    code = main(["demos", *args, "--connect", "tcp/127.0.0.1:9"])
    return code, capsys.readouterr().err


def test_export_format_and_simulate_task_are_checked_before_connecting(tmp_path, capsys):
    code, err = _demos_cli(capsys, "export", "1", "--out", str(tmp_path / "demo.txt"))
    assert code == 2 and "cannot tell the export format from" in err and "Zenoh" not in err
    assert not (tmp_path / "demo.txt").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = 1\nname = 'x'\n")
    code, err = _demos_cli(capsys, "simulate", "--task", str(bad))
    assert code == 2 and str(bad) in err and "Zenoh" not in err
