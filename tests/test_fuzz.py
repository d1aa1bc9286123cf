"""Property-based fuzz tests (hypothesis) of every decoder of skillbus.

Each decoder has one documented error type, and that is all it may raise:

* ``skillbus.bus.wire.decode(data, expected)``: a message, or :class:`MessageError`;
* ``skillbus.task.spec.parse_task(text, origin)``: a Task, or :class:`TaskError`;
* ``skillbus.demos.read.read_demo_file(path, units, fmt)`` then ``check_demo(raw)``: a
  RawDemo / CheckedDemo, or :class:`DemoError`.

Any other exception, a call that does not return within ``HANG_SECONDS`` (a watchdog,
:func:`bounded`, turns a hang into a failure) or a large allocation for a tiny input is
a bug. The bugs these tests found (all fixed since) are pinned by ``test_regression_*``
tests, each with its minimal input as an explicit ``@example``:

1. decode: unknown top-level keys of both str and bytes type -> TypeError (sorted()).
2. decode: an array map with 0 elements and a dimension >= 2**60 -> ValueError (numpy reshape).
3. parse_task: an integer too large for a float (>= 309 digits) -> OverflowError.
4. parse_task: an integer of more than 4300 digits anywhere -> ValueError (tomllib).
5. parse_task: TOML nested a few hundred levels deep -> RecursionError (tomllib).
6. read_demo_file: JSON nested about 1000 levels deep -> RecursionError.
7. read_demo_file: a JSON integer of more than 4300 digits -> ValueError.
8. read_demo_file: an .npz with a corrupted zip header byte -> NotImplementedError / RuntimeError.
9. read_demo_file: an np.savez_compressed .npz with a corrupted data byte -> zlib.error.
10. read_demo_file: a tiny .npz declaring a huge array -> allocates it first (MemoryError).
11. check_demo: finite time stamps whose shift to start at 0 overflows or merges -> a demo
    with inf or repeated times is returned (a contract violation, not an exception).

A bug found next gets a ``test_regression_*`` test with its minimal input before it is
fixed.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import signal
import struct
import tempfile
import time
import tracemalloc
import zipfile
from dataclasses import fields
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, currently_in_test_context, event, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from skillbus.bus import demo_messages, schema
from skillbus.bus import wire as codec
from skillbus.bus.demo_messages import DemoItem, DemoQuery, DemoReply, DemoUpload, JointState, StreamStop
from skillbus.bus.rollout_messages import EXECUTION_FIELDS, STATUS_STATES, Credit, Job, Result, Status, TaskBlob
from skillbus.bus.schema import MessageError, pack_array, unpack_array
from skillbus.demos.check import check_demo
from skillbus.demos.raw import DemoError, RawDemo
from skillbus.demos.read import read_demo_file
from skillbus.demos.write import write_demo_file
from skillbus.robot.model import JOINT_NAMES, joint_limits
from skillbus.task.spec import Task, TaskError, parse_task

ROOT = Path(__file__).resolve().parents[1]
HANG_SECONDS = 5.0


#: Share of each fuzz test's examples to run: 1 in make test (CI), less in make test-fast.
FUZZ_SCALE = float(os.environ.get("SKILLBUS_FUZZ_SCALE", "1"))


def fuzz(n: int, **kw):
    """Settings of one fuzz test: n examples, no deadline, slow data allowed.

    Derandomized (the same examples every run, from the test's own name) unless
    SKILLBUS_FUZZ_RANDOM=1: CI must not pass or fail by the draw; explore with the variable.
    """
    return settings(
        max_examples=max(5, round(n * FUZZ_SCALE)),
        deadline=None,
        derandomize=os.environ.get("SKILLBUS_FUZZ_RANDOM") != "1",
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
        **kw,
    )


def note_outcome(what: str) -> None:
    """Count outcomes in --hypothesis-show-statistics (no-op outside a @given test)."""
    if currently_in_test_context():
        event(what)


class _Hang(BaseException):
    """Raised by the watchdog; a BaseException so no ``except Exception`` swallows it."""


@contextlib.contextmanager
def bounded(what: str, seconds: float = HANG_SECONDS):
    """Fail (AssertionError) if the body runs longer than ``seconds``."""

    def on_alarm(signum, frame):
        raise _Hang()

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except _Hang:
        raise AssertionError(f"{what} did not return within {seconds} s (hang)") from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    """One directory for the files of this module (function-scoped tmp_path and @given do not mix)."""
    return tmp_path_factory.mktemp("fuzz")


# ============================================================================ messages
def decode_contract(data: bytes, expected=None):
    """decode() returns a message or raises MessageError; anything else propagates."""
    with bounded("messages.decode"):
        try:
            msg = codec.decode(data, expected)
        except MessageError:
            note_outcome("decode: MessageError")
            return None
    note_outcome("decode: accepted")
    assert type(msg) in codec._TYPES.values()
    return msg


def packb(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def wire_of(msg) -> dict:
    """The msgpack map of a message, as a receiver sees it."""
    return msgpack.unpackb(codec.encode(msg), raw=False)


# ---- random msgpack data
MP_INT = st.integers(-(2**63), 2**64 - 1)
MP_SCALARS = st.one_of(
    st.none(), st.booleans(), MP_INT, st.floats(), st.text(max_size=20), st.binary(max_size=20)
)
MP_KEYS = MP_SCALARS  # all hashable: maps with None, bool, int, float and bytes keys too
MP_VALUES = st.recursive(
    MP_SCALARS,
    lambda children: st.lists(children, max_size=6) | st.dictionaries(MP_KEYS, children, max_size=6),
    max_leaves=40,
)


@st.composite
def deep_values(draw, max_depth: int = 50):
    """A scalar wrapped in up to ``max_depth`` lists / one-entry maps."""
    value = draw(MP_SCALARS)
    for _ in range(draw(st.integers(1, max_depth))):
        value = [value] if draw(st.booleans()) else {draw(MP_KEYS): value}
    return value


# ---- valid messages of every type
IDS = st.from_regex(r"\A[A-Za-z0-9_.\-]{1,24}\Z")
SKILLS = st.from_regex(r"\A[A-Za-z0-9_.\-]{1,24}\Z")
DIGESTS = st.binary(min_size=32, max_size=32).map(bytes.hex)
TEXT = st.text(max_size=30)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
COUNT = st.integers(0, 2**62)


def f8_arrays(shape, elements=FINITE):
    return hnp.arrays(np.float64, shape, elements=elements)


def _rows(n_max: int, elements=FINITE):
    return st.integers(0, n_max).flatmap(lambda n: f8_arrays((n, 6), elements))


credits = st.builds(Credit, worker_id=IDS, slots=st.integers(0, 1024))
jobs = st.builds(
    Job,
    run_id=IDS,
    batch=COUNT,
    index=st.integers(0, 1_000_000),
    attempt=st.integers(0, 1_000_000),
    task_digest=DIGESTS,
    weights=st.integers(0, 60).flatmap(lambda n: f8_arrays((n,))),
    keep_execution=st.booleans(),
)


@st.composite
def executions(draw):
    n = draw(st.integers(0, 5))
    return {k: draw(f8_arrays((n,) if k == "t" else (n, 6))) for k in EXECUTION_FIELDS}


results = st.builds(
    Result,
    run_id=IDS,
    batch=COUNT,
    index=st.integers(0, 1_000_000),
    attempt=st.integers(0, 1_000_000),
    worker_id=IDS,
    ok=st.booleans(),
    error=TEXT,
    per_step=st.integers(0, 40).flatmap(lambda n: f8_arrays((n,))),
    parts=st.dictionaries(st.text(max_size=12), FINITE, max_size=5),
    via_point_error=_rows(3),
    tracking_error=FINITE,
    rollout_seconds=FINITE,
    execution=st.none() | executions(),
)
task_blobs = st.builds(TaskBlob, digest=DIGESTS, source=st.text(max_size=200))
statuses = st.builds(
    Status,
    run_id=IDS,
    task=TEXT,
    algorithm=TEXT,
    seed=COUNT,
    state=st.sampled_from(STATUS_STATES),
    update=COUNT,
    max_updates=COUNT,
    cost=st.floats(),  # documented: may be NaN or inf
    via_point_error=st.floats(),
    workers_alive=COUNT,
    rollouts=COUNT,
    rollouts_per_second=FINITE,
    redispatched=COUNT,
    duplicates=COUNT,
    rejected=COUNT,
    time=FINITE,
    message=TEXT,
)


@st.composite
def demo_items(draw):
    n = draw(st.integers(0, 8))
    return DemoItem(
        source=draw(TEXT),
        fmt=draw(st.sampled_from(demo_messages._DEMO_FORMATS)),
        units=draw(st.sampled_from(demo_messages._UNITS)),
        t=draw(f8_arrays((n,), st.floats())),  # samples as recorded: NaN allowed on the wire
        q=draw(f8_arrays((n, 6), st.floats())),
        meta_json=draw(TEXT),
        id=draw(COUNT),
        skill=draw(TEXT),
        created=draw(TEXT),
        warnings=tuple(draw(st.lists(TEXT, max_size=3))),
    )


demo_uploads = st.builds(DemoUpload, skill=SKILLS, demos=st.lists(demo_items(), max_size=2).map(tuple))
demo_queries = st.builds(
    DemoQuery, skill=st.just("") | SKILLS, ids=st.lists(st.integers(1, 2**63), max_size=6).map(tuple)
)
demo_replies = st.builds(
    DemoReply,
    ok=st.booleans(),
    error=TEXT,
    ids=st.lists(st.integers(-(2**63), 2**64 - 1), max_size=6).map(tuple),
    warnings=st.lists(TEXT, max_size=3).map(tuple),
    demos=st.lists(demo_items(), max_size=2).map(tuple),
    skills=st.dictionaries(TEXT, st.integers(-(2**63), 2**64 - 1), max_size=4),
)
joint_states = st.builds(JointState, t=FINITE, q=st.tuples(*[FINITE] * 6))
stream_stops = st.builds(StreamStop)

VALID_MESSAGES = st.one_of(
    credits, jobs, results, task_blobs, statuses, demo_uploads, demo_queries, demo_replies, joint_states,
    stream_stops,
)


def _paths(obj, prefix=()):
    """Every path (tuple of keys / indices) into a wire tree, the root excluded."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        yield prefix + (k,)
        yield from _paths(v, prefix + (k,))


def _at_path(obj, path):
    for k in path:
        obj = obj[k]
    return obj


# ---- properties
@fuzz(400)
@given(data=st.one_of(st.binary(max_size=4096), st.binary(min_size=1024, max_size=4096)),
       expected=st.none() | st.sampled_from(list(codec._TYPES.values())))
def test_decode_random_bytes(data, expected):
    decode_contract(data, expected)


@fuzz(200)
@given(data=st.one_of(st.binary(max_size=4096), st.text(max_size=200), st.integers(), st.none(),
                      st.lists(st.integers(0, 255), max_size=8)))
def test_decode_bytes_like_or_refused(data):
    """bytearray / memoryview are accepted; anything that is not bytes is refused with MessageError."""
    if isinstance(data, bytes):
        assert type(decode_contract(bytearray(data))) is type(decode_contract(memoryview(data)))
    else:
        assert decode_contract(data) is None


@fuzz(300)
@given(msg=VALID_MESSAGES)
def test_decode_round_trip_every_type(msg):
    """decode(encode(m)) is an m of the same type, re-encoding it gives the same bytes."""
    data = codec.encode(msg)
    out = decode_contract(data)
    assert type(out) is type(msg)
    assert codec.encode(out) == data
    assert type(decode_contract(data, expected=type(msg))) is type(msg)
    others = tuple(c for c in codec._TYPES.values() if c is not type(msg))
    assert decode_contract(data, expected=others) is None


@fuzz(300)
@given(job=jobs)
def test_job_round_trip(job):
    out = codec.decode(codec.encode(job), expected=Job)
    for f in fields(Job):
        a, b = getattr(job, f.name), getattr(out, f.name)
        if isinstance(a, np.ndarray):
            assert b.dtype == np.float64 and np.array_equal(a, b)
        else:
            assert a == b and type(a) is type(b)


@fuzz(300)
@given(state=joint_states)
def test_joint_state_round_trip(state):
    out = codec.decode(codec.encode(state), expected=JointState)
    assert out.t == state.t and out.q == state.q and np.array_equal(np.array(out.q), np.array(state.q))


@fuzz(200)
@given(msg=VALID_MESSAGES, data=st.data())
def test_decode_truncated_and_extended_messages(msg, data):
    """Every proper prefix of a valid message, and the message with bytes appended, is refused."""
    encoded = codec.encode(msg)
    cuts = range(len(encoded)) if len(encoded) <= 2048 else data.draw(
        st.lists(st.integers(0, len(encoded) - 1), min_size=1, max_size=200)
    )
    for cut in cuts:
        assert decode_contract(encoded[:cut]) is None, f"prefix of {cut} bytes of {len(encoded)} accepted"
    tail = data.draw(st.binary(min_size=1, max_size=16))
    assert decode_contract(encoded + tail) is None


@fuzz(300)
@given(value=st.one_of(MP_VALUES, deep_values()))
def test_decode_random_msgpack_structures(value):
    decode_contract(packb(value))


@fuzz(300)
@given(kind=st.sampled_from(sorted(codec._TYPES)), version=st.one_of(st.just(1), MP_SCALARS), data=st.data())
def test_decode_random_envelopes(kind, version, data):
    """Maps with a plausible v / type and random values for (some of) the type's fields."""
    names = [f.name for f in fields(codec._TYPES[kind])]
    body = data.draw(st.dictionaries(st.sampled_from(names) if names else st.nothing(),
                                     st.one_of(MP_VALUES, deep_values()), max_size=len(names)))
    body.update({"v": version, "type": kind})
    decode_contract(packb(body))


@fuzz(100)
@given(depth=st.integers(1, 5000), kind=st.sampled_from([b"\x91", b"\x81\xa1k", b"\xdc\x00\x01"]))
def test_decode_deeply_nested_raw_bytes(depth, kind):
    """Nesting far beyond msgpack's stack limit (1024) is refused, not a RecursionError or crash."""
    assert decode_contract(kind * depth + b"\xc0") is None


_NEW_KEYS = st.one_of(st.text(max_size=10), st.binary(max_size=10))


@fuzz(400)
@given(msg=VALID_MESSAGES, data=st.data())
def test_decode_valid_message_with_mutated_fields(msg, data):
    """Replace, delete or add (nested) fields of a valid message: a message or MessageError."""
    wire = wire_of(msg)
    for _ in range(data.draw(st.integers(1, 3))):
        paths = list(_paths(wire))
        op = data.draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if op == "add" or not paths:
            container = data.draw(st.sampled_from([()] + [p for p in paths if isinstance(_at_path(wire, p), dict)]))
            _at_path(wire, container)[data.draw(_NEW_KEYS)] = data.draw(MP_VALUES)
            continue
        path = data.draw(st.sampled_from(paths))
        parent = _at_path(wire, path[:-1])
        if op == "delete":
            del parent[path[-1]]
        else:
            parent[path[-1]] = data.draw(st.one_of(MP_VALUES, deep_values(10)))
    decode_contract(packb(wire))


@fuzz(200)
@given(msg=VALID_MESSAGES, data=st.data())
def test_decode_valid_message_with_one_field_of_wrong_type(msg, data):
    """One top-level field replaced by a value of another msgpack type than the valid one."""
    wire = wire_of(msg)
    key = data.draw(st.sampled_from(sorted(wire)))
    old = wire[key]
    new = data.draw(MP_VALUES.filter(lambda v: type(v) is not type(old)))
    wire[key] = new
    out = decode_contract(packb(wire))
    lenient = (
        (isinstance(old, float) and type(new) is int)  # an integer where a float is expected
        or (key == "execution" and new is None)  # execution is optional
        or (key == "v" and new == 1)  # True and 1.0 compare equal to the version 1
    )
    if not lenient:
        assert out is None, f"field {key!r}: {new!r} of type {type(new).__name__} accepted instead of {old!r}"


# array fields: (message strategy, path to the array map, ndim)
_ARRAY_FIELDS = [
    (jobs, ("weights",), 1),
    (results, ("per_step",), 1),
    (results, ("via_point_error",), 2),
    (results.filter(lambda r: r.execution is not None), ("execution", "t"), 1),
    (results.filter(lambda r: r.execution is not None), ("execution", "q"), 2),
    (st.builds(DemoUpload, skill=SKILLS, demos=st.tuples(demo_items())), ("demos", 0, "t"), 1),
    (st.builds(DemoUpload, skill=SKILLS, demos=st.tuples(demo_items())), ("demos", 0, "q"), 2),
]
HUGE = st.sampled_from([10**9, 2**31, 2**32, 2**53, 2**60, 2**62, 2**63 - 1, 2**63, 2**64 - 1])
DIMS = st.one_of(st.integers(0, 12), HUGE, st.integers(-(2**63), -1), st.booleans(), st.floats(),
                 st.text(max_size=3), st.none())
DTYPES = st.one_of(st.just("<f8"), st.sampled_from(["<f8", ">f8", "f8", "=f8", "<f4", "<i8", "|b1", "float64", "<F8",
                                                    " <f8", ""]), MP_SCALARS)


@st.composite
def array_maps(draw):
    shape = draw(st.one_of(st.lists(DIMS, max_size=4), MP_VALUES))
    ok_shape = isinstance(shape, list) and all(type(s) is int and s >= 0 for s in shape)
    if ok_shape and math.prod(shape) <= 64 and draw(st.booleans()):
        nbytes = max(0, 8 * math.prod(shape) + draw(st.sampled_from([0, 0, 0, -1, 1, -8, 8])))
        payload = draw(st.binary(min_size=nbytes, max_size=nbytes))
    else:
        payload = draw(st.one_of(st.binary(max_size=64), MP_VALUES))
    m = {"dtype": draw(DTYPES), "shape": shape, "data": payload}
    if draw(st.integers(0, 9)) == 0:
        del m[draw(st.sampled_from(sorted(m)))]
    if draw(st.integers(0, 9)) == 0:
        m[draw(_NEW_KEYS)] = draw(MP_SCALARS)
    return m


@fuzz(400)
@given(case=st.sampled_from(range(len(_ARRAY_FIELDS))), data=st.data())
def test_decode_bad_array_maps(case, data):
    """Wrong dtype, shape, data length, keys; huge shapes: refused quickly, without a big allocation."""
    strategy, path, ndim = _ARRAY_FIELDS[case]
    wire = wire_of(data.draw(strategy))
    arr = data.draw(array_maps())
    _at_path(wire, path[:-1])[path[-1]] = arr
    t0 = time.perf_counter()
    out = decode_contract(packb(wire))
    assert time.perf_counter() - t0 < 1.0
    shape = arr.get("shape")
    if out is not None:  # accepted: then it was a well-formed float64 array of that shape
        assert arr.get("dtype") == "<f8" and isinstance(shape, list) and len(shape) == ndim
        assert len(arr["data"]) == 8 * math.prod(shape)


@fuzz(100)
@given(case=st.sampled_from(range(len(_ARRAY_FIELDS))), data=st.data())
def test_decode_huge_declared_shape_is_refused_without_allocating(case, data):
    """shape [10**9, 10**9] and the like with a few bytes of data: MessageError, fast, no allocation."""
    strategy, path, ndim = _ARRAY_FIELDS[case]
    wire = wire_of(data.draw(strategy))
    shape = data.draw(st.lists(st.integers(1, 2**64 - 1), min_size=ndim, max_size=ndim)
                      .filter(lambda s: math.prod(s) > 6 * schema.LIMITS.max_demo_samples))
    if data.draw(st.booleans()):
        shape = [10**9] * ndim
    _at_path(wire, path[:-1])[path[-1]] = {"dtype": "<f8", "shape": shape, "data": data.draw(st.binary(max_size=64))}
    payload = packb(wire)
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        out = decode_contract(payload)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert out is None and elapsed < 0.5 and peak < 4 * 1024 * 1024, (elapsed, peak)


NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf, -math.nan])


@fuzz(200)
@given(job=jobs.filter(lambda j: j.weights.size > 0), bad=NONFINITE, data=st.data())
def test_decode_nonfinite_weights_refused(job, bad, data):
    w = job.weights.copy()
    w[data.draw(st.integers(0, w.size - 1))] = bad
    bad_job = Job(job.run_id, job.batch, job.index, job.attempt, job.task_digest, w, job.keep_execution)
    assert decode_contract(codec.encode(bad_job)) is None


@fuzz(200)
@given(state=joint_states, bad=NONFINITE, where=st.integers(-1, 5))
def test_decode_nonfinite_joint_state_refused(state, bad, where):
    q = list(state.q)
    t = state.t
    if where < 0:
        t = bad
    else:
        q[where] = bad
    assert decode_contract(codec.encode(JointState(t=t, q=tuple(q)))) is None


@fuzz(200)
@given(result=results, bad=NONFINITE, data=st.data())
def test_decode_nonfinite_result_numbers_refused(result, bad, data):
    wire = wire_of(result)
    where = data.draw(st.sampled_from(["tracking_error", "rollout_seconds", "parts", "per_step"]))
    if where == "parts":
        wire["parts"]["x"] = bad
    elif where == "per_step":
        wire["per_step"] = pack_array(np.append(unpack_array(wire["per_step"], "p", 1, 10**6), bad))
    else:
        wire[where] = bad
    assert decode_contract(packb(wire)) is None


# ---- regressions of decode
@fuzz(50)
@example(kind="stream_stop", str_key="", bytes_key=b"")
@given(kind=st.sampled_from(sorted(codec._TYPES)), str_key=st.text(max_size=8), bytes_key=st.binary(max_size=8))
def test_regression_decode_mixed_str_bytes_unknown_keys(kind, str_key, bytes_key):
    names = {f.name for f in fields(codec._TYPES[kind])} | {"v", "type"}
    assume(str_key not in names)
    # minimal: 84 a1 76 01 a4 74797065 ab 73747265616d5f73746f70 a0 c0 c4 00 c0
    decode_contract(packb({"v": 1, "type": kind, str_key: None, bytes_key: None}))


@fuzz(50)
@example(case=2, big=2**60, zero_first=True)
@given(case=st.sampled_from([2, 4, 6]), big=st.integers(2**60, 2**64 - 1), zero_first=st.booleans())
def test_regression_decode_zero_size_array_with_huge_dimension(case, big, zero_first):
    strategy, path, ndim = _ARRAY_FIELDS[case]
    msg = {2: Result("r", 0, 0, 0, "w", True, execution=None),
           4: Result("r", 0, 0, 0, "w", True,
                       execution={k: np.zeros((0,) if k == "t" else (0, 6)) for k in EXECUTION_FIELDS}),
           6: DemoUpload("s", (DemoItem("f", "csv", "rad", np.zeros(0), np.zeros((0, 6))),))}[case]
    wire = wire_of(msg)
    _at_path(wire, path[:-1])[path[-1]] = {"dtype": "<f8", "shape": [0, big] if zero_first else [big, 0], "data": b""}
    decode_contract(packb(wire))


# ================================================================================ task
TASK_TEXT = (ROOT / "tasks" / "paper_5_1.toml").read_text()
TASK_LINES = TASK_TEXT.split("\n")
TASK_SECTIONS = ["[skill]", "[promp]", "[[via_points]]", "[cost]", "[sim]", "[learner]", "[[skill]]", "[sim.x]",
                 "[via_points]", "[[learner]]"]
TASK_KEYS = sorted({ln.split("=")[0].strip() for ln in TASK_LINES if "=" in ln and not ln.startswith("#")}
                   | {"velocity_feedforward", "gravity", "v", "x"})


def parse_contract(text: str):
    with bounded("task.parse_task"):
        try:
            task = parse_task(text, origin="fuzz.toml")
        except TaskError as exc:
            assert str(exc).startswith("fuzz.toml: "), exc
            note_outcome("parse_task: TaskError " + ("(TOML)" if "not valid TOML" in str(exc) else "(fields)"))
            return None
    note_outcome("parse_task: accepted")
    assert isinstance(task, Task)
    return task


def _toml_float(x: float) -> str:
    return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(x), repr(x))


_BARE = st.from_regex(r"\A[A-Za-z0-9_\-]{1,8}\Z")
TOML_SCALARS = st.one_of(
    st.integers(-(2**63), 2**63 - 1).map(str),  # TOML integers are 64-bit; longer ones: see the known bugs
    st.integers(0, 2**63 - 1).map(hex),
    st.integers(0, 2**63 - 1).map(oct),
    st.integers(0, 2**63 - 1).map(bin),
    st.floats().map(_toml_float),
    st.sampled_from(["true", "false", "1e400", "-1e400", "+1.0", "3.", ".5", "1__0", "1_000", "0.0", "-0.0", "+nan",
                     "1979-05-27T07:32:00Z", "1979-05-27", "07:32:00", "1979-05-27T00:32:00.999999-07:00",
                     "1979-13-45", '"""a\nb"""', "'''x'''", '""', "''", "[]", "{}", "[,]", "{a=}"]),
    st.text(max_size=20).map(json.dumps),
    st.text(max_size=20).map(lambda s: json.dumps(s, ensure_ascii=False)),
    st.text(max_size=20).filter(lambda s: "'" not in s and "\n" not in s and "\r" not in s).map(lambda s: f"'{s}'"),
    st.text(alphabet="0123456789.+-eE_xob[]{}=,\"' tfnai", max_size=20),
)
TOML_VALUES = st.recursive(
    TOML_SCALARS,
    lambda ch: st.lists(ch, max_size=6).map(lambda xs: "[" + ", ".join(xs) + "]")
    | st.dictionaries(_BARE, ch, max_size=4).map(lambda d: "{" + ", ".join(f"{k} = {v}" for k, v in d.items()) + "}"),
    max_leaves=12,
)
TOML_LINES = st.one_of(
    st.builds(lambda k, v: f"{k} = {v}", st.sampled_from(TASK_KEYS) | _BARE, TOML_VALUES),
    st.sampled_from(TASK_SECTIONS),
    st.sampled_from(TASK_LINES),
    st.text(max_size=40),
)


def test_task_baseline_parses():
    task = parse_contract(TASK_TEXT)
    assert task is not None and task.name == "paper_5_1"


@fuzz(400)
@given(text=st.one_of(st.text(max_size=2000), st.text(alphabet="[]{}=\"'#.,\n\t 0123456789abcdefinstrulx_-+:TZ",
                                                          max_size=2000)))
def test_parse_task_random_text(text):
    parse_contract(text)


@fuzz(200)
@given(text=st.text(alphabet=st.characters(codec="utf-8"), max_size=300), where=st.integers(0, len(TASK_LINES)))
def test_parse_task_random_unicode_inserted(text, where):
    lines = list(TASK_LINES)
    lines.insert(where, text)
    doc = "\n".join(lines)
    parse_contract(doc)


@st.composite
def task_mutations(draw):
    lines = list(TASK_LINES)
    for _ in range(draw(st.integers(1, 5))):
        op = draw(st.sampled_from(["delete", "duplicate", "replace_value", "replace_value", "insert", "swap"]))
        i = draw(st.integers(0, len(lines) - 1)) if lines else 0
        if op == "delete" and lines:
            del lines[i]
        elif op == "duplicate" and lines:
            lines.insert(draw(st.integers(0, len(lines))), lines[i])
        elif op == "replace_value":
            keyed = [k for k, ln in enumerate(lines) if "=" in ln and not ln.lstrip().startswith("#")]
            if keyed:
                k = draw(st.sampled_from(keyed))
                lines[k] = lines[k].split("=", 1)[0] + "= " + draw(TOML_VALUES)
        elif op == "swap" and len(lines) > 1:
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines.insert(draw(st.integers(0, len(lines))), draw(TOML_LINES))
    return "\n".join(lines)


@fuzz(400)
@given(text=task_mutations())
def test_parse_task_mutated_paper_task(text):
    task = parse_contract(text)
    if task is not None:  # accepted: then it is self-consistent
        assert task.skill.duration > 0 and len(task.skill.start) == 6 and len(task.via_points) >= 1
        times = [v.time for v in task.via_points]
        assert times == sorted(set(times)) and all(0 <= t <= task.skill.duration for t in times)
        assert len(task.digest()) == 64


# ---- regressions of parse_task
_NUMBER_LINES = [k for k, ln in enumerate(TASK_LINES)
                 if re.match(r"^(duration|demo_variation|ridge|prior_std|time|std|accel|via_point|terminal|"
                             r"control_rate|position_gain|velocity_gain|sigma|sigma_decay|h|control_weight|"
                             r"stop_rel_change) = ", ln)]


@fuzz(50)
@example(line=_NUMBER_LINES[0], digits=309)
@given(line=st.sampled_from(_NUMBER_LINES), digits=st.integers(309, 4299))
def test_regression_parse_task_integer_too_large_for_float(line, digits):
    lines = list(TASK_LINES)
    lines[line] = lines[line].split("=")[0] + "= 1" + "0" * digits
    parse_contract("\n".join(lines))


@fuzz(20)
@example(digits=4301)
@given(digits=st.integers(4301, 20_000))
def test_regression_parse_task_integer_with_too_many_digits(digits):
    parse_contract("x = 1" + "0" * (digits - 1))


@fuzz(20)
@example(depth=10_000, table=False)
@given(depth=st.integers(1000, 10_000), table=st.booleans())
def test_regression_parse_task_deep_nesting(depth, table):
    value = "{a=" * depth + "1" + "}" * depth if table else "[" * depth + "]" * depth
    parse_contract("x = " + value)


# ============================================================================= demo_io
START = np.array([0.2, -1.8, 1.6, -1.4, -0.6, -0.3])
GOAL = np.array([1.2, -1.0, 0.9, -0.6, -0.3, 0.3])


def min_jerk(duration: float = 3.0, rate: float = 125.0) -> tuple[np.ndarray, np.ndarray]:
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    s = t / duration
    return t, START + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * (GOAL - START)


BASE_T, BASE_Q = min_jerk()
BASE_RAW = RawDemo(t=BASE_T, q=BASE_Q, units="rad", source="base", fmt="csv")


def _written(fmt: str) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"base.{fmt}"
        write_demo_file(BASE_RAW, p, fmt)
        return p.read_bytes()


BASE_CSV, BASE_JSON, BASE_NPZ = _written("csv"), _written("json"), _written("npz")
_buf = io.BytesIO()
np.savez_compressed(_buf, t=BASE_T, q=BASE_Q, units=np.array("rad"))
BASE_NPZ_COMPRESSED = _buf.getvalue()
CSV_LINES = BASE_CSV.decode().split("\n")
LIMITS = joint_limits()
LOWER, UPPER = LIMITS["lower"], LIMITS["upper"]


@st.composite
def joint_paths(draw, n: int):
    """(n, 6): a ramp between two poses inside the UR5 limits, plus random noise; or random values."""
    pose = st.tuples(*[st.floats(float(lo), float(hi)) for lo, hi in zip(LOWER, UPPER, strict=True)]).map(np.array)
    a, b = draw(pose), draw(pose)
    ramp = a + np.linspace(0, 1, n)[:, None] * (b - a)
    kind = draw(st.sampled_from(["ramp", "noisy", "random", "wide"]))
    if kind == "ramp":
        return ramp
    if kind == "noisy":
        return ramp + draw(f8_arrays((n, 6), st.floats(-0.05, 0.05)))
    return draw(f8_arrays((n, 6), st.floats() if kind == "random" else st.floats(-400, 400)))


def demo_contract(path: Path, units=None, fmt="auto"):
    """read_demo_file then check_demo: results, or DemoError; checks what a success promises."""
    with bounded("demo_io.read_demo_file + check_demo"):
        try:
            raw = read_demo_file(path, units=units, fmt=fmt)
        except DemoError as exc:
            assert str(exc).startswith(f"demo '{path.name}' "), exc
            note_outcome("read_demo_file: DemoError")
            return None, None
        assert isinstance(raw, RawDemo) and raw.t.shape[0] == raw.q.shape[0] and raw.q.shape[1:] == (6,)
        try:
            checked = check_demo(raw)
        except DemoError as exc:
            assert str(exc).startswith(f"demo '{path.name}' "), exc
            note_outcome("check_demo: DemoError")
            return raw, None
    note_outcome("check_demo: accepted")
    d = checked.demo
    assert d.t[0] == 0 and np.all(np.diff(d.t) > 0) and np.all(np.isfinite(d.t)) and d.t.size >= 20
    assert np.all(np.isfinite(d.q)) and np.all(d.q >= LIMITS["lower"]) and np.all(d.q <= LIMITS["upper"])
    return raw, checked


def write(fuzz_dir: Path, name: str, data: bytes) -> Path:
    p = fuzz_dir / name
    p.write_bytes(data)
    return p


def test_demo_baselines(fuzz_dir):
    for name, data in (("b.csv", BASE_CSV), ("b.json", BASE_JSON), ("b.npz", BASE_NPZ), ("c.npz", BASE_NPZ_COMPRESSED)):
        raw, checked = demo_contract(write(fuzz_dir, name, data))
        assert checked is not None and np.array_equal(raw.t, BASE_T) and np.array_equal(raw.q, BASE_Q), name


EXTS = st.sampled_from([".csv", ".json", ".npz", ".txt"])
UNITS = st.sampled_from([None, "rad", "deg"])
FMTS = st.sampled_from(["auto", "auto", "ur_rtde", "csv", "json", "npz"])


@fuzz(400)
@given(data=st.one_of(st.binary(max_size=4096), st.binary(min_size=1024, max_size=4096)), ext=EXTS)
def test_demo_random_bytes(fuzz_dir, data, ext):
    demo_contract(write(fuzz_dir, "random" + ext, data))


@fuzz(300)
@given(text=st.one_of(st.text(max_size=1000), st.text(alphabet="0123456789.,-+eE#: \t\nnaifrdgtq_", max_size=1000)),
       ext=EXTS, units=UNITS, fmt=FMTS)
def test_demo_random_text(fuzz_dir, text, ext, units, fmt):
    demo_contract(write(fuzz_dir, "text" + ext, text.encode("utf-8", "surrogatepass")), units=units, fmt=fmt)


# ---- CSV mutations
@fuzz(300)
@given(cut=st.integers(0, len(BASE_CSV) - 1), units=UNITS)
def test_demo_csv_truncated(fuzz_dir, cut, units):
    raw, _ = demo_contract(write(fuzz_dir, "cut.csv", BASE_CSV[:cut]), units=units)
    if raw is not None:  # a prefix: every row but the (possibly cut) last one is the original's
        n = raw.t.shape[0]
        assert n <= BASE_T.size
        head = max(n - 1, 0)
        assert np.array_equal(raw.t[:-1], BASE_T[:head]) and np.array_equal(raw.q[:-1], BASE_Q[:head])


@fuzz(300)
@given(flips=st.lists(st.tuples(st.integers(0, len(BASE_CSV) - 1),
                                st.integers(0, 255) | st.sampled_from(b"0123456789.-+eE, \t\n#")),
                      min_size=1, max_size=10),
       units=UNITS)
def test_demo_csv_byte_flips(fuzz_dir, flips, units):
    data = bytearray(BASE_CSV)
    for pos, value in flips:
        data[pos] = value
    demo_contract(write(fuzz_dir, "flip.csv", bytes(data)), units=units)


NUMBER_TEXT = st.one_of(st.floats().map(repr), st.integers().map(str),
                        st.sampled_from(["nan", "inf", "-inf", "1e400", "", "x", "0x10", "1_000", " 1 ", "1e-400",
                                         "7", "-7", "1,5"]))
CSV_INSERTS = st.one_of(
    st.text(max_size=80).map(lambda s: s.replace("\n", " ")),
    st.text(alphabet="0123456789.,-+eE# \tnaif", max_size=80),
    st.lists(NUMBER_TEXT, max_size=9).map(",".join),
    st.lists(NUMBER_TEXT, min_size=7, max_size=7).map(",".join),
    st.sampled_from(["# units: deg", "# units: rad", "# units: furlongs", "#units=DEG", "",
                     "time," + ",".join(JOINT_NAMES), "t,q0,q1,q2,q3,q4,q5", "timestamp," + ",".join(
                         f"actual_q_{i}" for i in range(6)), "time time", ",,,,,,", ",".join(["nan"] * 7),
                     "0,0,0,0,0,0,0,", "\r", "\ufeff", "time,time,q0,q1,q2,q3,q4,q5"]),
)


@fuzz(300)
@given(inserts=st.lists(st.tuples(st.integers(0, len(CSV_LINES)), CSV_INSERTS), min_size=1, max_size=5),
       units=UNITS)
def test_demo_csv_inserted_lines(fuzz_dir, inserts, units):
    lines = list(CSV_LINES)
    for where, line in inserts:
        lines.insert(where, line)
    demo_contract(write(fuzz_dir, "ins.csv", "\n".join(lines).encode("utf-8", "surrogatepass")), units=units)


# a comment: one line, no NUL (a NUL byte anywhere makes the file binary, refused by design)
_COMMENTS = st.text(max_size=40).map(lambda s: "#" + s.replace("\n", " ").replace("\x00", ""))


@fuzz(100)
@given(inserts=st.lists(st.tuples(st.integers(2, len(CSV_LINES)),
                                  _COMMENTS | st.sampled_from(["", " ", "\t", "\u3000", "\r"])),
                        min_size=1, max_size=5))
def test_demo_csv_comment_and_blank_lines_after_header_change_nothing(fuzz_dir, inserts):
    lines = list(CSV_LINES)
    for where, line in inserts:
        lines.insert(where, line)
    raw, checked = demo_contract(write(fuzz_dir, "comments.csv", "\n".join(lines).encode("utf-8", "surrogatepass")))
    assert checked is not None and np.array_equal(raw.t, BASE_T) and np.array_equal(raw.q, BASE_Q)


# ---- JSON mutations
JSON_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.sampled_from([10**400, -(10**400), 2**64, 2**1023 * 3]),
              st.floats(), st.text(max_size=20)),
    lambda ch: st.lists(ch, max_size=8) | st.dictionaries(st.text(max_size=8), ch, max_size=5),
    max_leaves=30,
)
JSON_NUMBERS = st.one_of(st.floats(), st.floats(-7, 7), st.integers(-10, 10), st.sampled_from([10**400, 2**64]))


@st.composite
def json_mutations(draw):
    doc = json.loads(BASE_JSON)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["replace", "delete", "add", "t_item", "q_row", "q_item", "cut_t", "cut_q"]))
        if op == "replace" and doc:
            doc[draw(st.sampled_from(sorted(doc)))] = draw(JSON_VALUES)
        elif op == "delete" and doc:
            del doc[draw(st.sampled_from(sorted(doc)))]
        elif op == "add":
            doc[draw(st.sampled_from(["meta", "extra", "lines", "T"]))] = draw(JSON_VALUES)
        elif op in ("t_item", "cut_t") and isinstance(doc.get("t"), list) and doc["t"]:
            i = draw(st.integers(0, len(doc["t"]) - 1))
            if op == "t_item":
                doc["t"][i] = draw(JSON_NUMBERS | JSON_VALUES)
            else:
                del doc["t"][i:]
        elif op in ("q_row", "q_item", "cut_q") and isinstance(doc.get("q"), list) and doc["q"]:
            i = draw(st.integers(0, len(doc["q"]) - 1))
            if op == "q_row":
                doc["q"][i] = draw(JSON_VALUES)
            elif op == "cut_q":
                del doc["q"][i:]
            elif isinstance(doc["q"][i], list) and doc["q"][i]:
                doc["q"][i][draw(st.integers(0, len(doc["q"][i]) - 1))] = draw(JSON_NUMBERS | JSON_VALUES)
    return json.dumps(doc).encode()


@fuzz(300)
@given(data=json_mutations(), units=UNITS)
def test_demo_json_mutated_document(fuzz_dir, data, units):
    demo_contract(write(fuzz_dir, "doc.json", data), units=units)


@fuzz(200)
@given(cut=st.integers(0, len(BASE_JSON)),
       flips=st.lists(st.tuples(st.integers(0, len(BASE_JSON) - 1), st.integers(0, 255)), max_size=6))
def test_demo_json_bytes_mutated(fuzz_dir, cut, flips):
    data = bytearray(BASE_JSON)
    for pos, value in flips:
        data[pos] = value
    demo_contract(write(fuzz_dir, "bytes.json", bytes(data[:cut])))


# ---- NPZ
NPZ_DTYPES = st.sampled_from(["<f8", ">f8", "<f4", "<f2", "<i8", "|u1", "|b1", "<c16", "<U4", "|S4", "<M8[s]"])


def _astype(a: np.ndarray, dtype: str) -> np.ndarray:
    try:
        with np.errstate(all="ignore"):
            return a.astype(dtype)
    except (TypeError, ValueError):
        return a


@st.composite
def npz_archives(draw):
    n = draw(st.integers(0, 60))
    arrays = {}
    if draw(st.integers(0, 9)):
        t = np.sort(draw(f8_arrays((n,), st.floats(-10, 10)))) if draw(st.booleans()) else np.linspace(0, 1, n)
        arrays["t"] = _astype(t, draw(NPZ_DTYPES)) if draw(st.integers(0, 3)) == 0 else t
    if draw(st.integers(0, 9)):
        rows = n if draw(st.integers(0, 4)) else draw(st.integers(0, 60))
        q = draw(joint_paths(rows))
        arrays["q"] = _astype(q, draw(NPZ_DTYPES)) if draw(st.integers(0, 3)) == 0 else q
    if draw(st.booleans()):
        arrays["units"] = draw(st.one_of(
            st.sampled_from(["rad", "deg", "Rad", ""]).map(np.array),
            st.sampled_from([b"rad", b"deg", b"\xff"]).map(np.array),
            st.just(np.array(["rad"])), st.just(np.array(1.0)), st.text(max_size=5).map(np.array)))
    for _ in range(draw(st.integers(0, 2)) if draw(st.integers(0, 3)) == 0 else 0):  # odd arrays / shapes / names
        arrays[draw(st.sampled_from(["t", "q", "units", "x", "T", "q.npy"]))] = draw(
            hnp.arrays(draw(NPZ_DTYPES), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=7)))
    if draw(st.integers(0, 19)) == 0:  # an object array: needs pickle to load, which the reader refuses
        arrays[draw(st.sampled_from(["t", "q"]))] = np.array([None, 1], dtype=object)
    buf = io.BytesIO()
    (np.savez_compressed if draw(st.booleans()) else np.savez)(buf, **arrays)
    return buf.getvalue()


@fuzz(300)
@given(data=npz_archives(), units=UNITS)
def test_demo_npz_random_archives(fuzz_dir, data, units):
    demo_contract(write(fuzz_dir, "arch.npz", data), units=units)


@fuzz(200)
@given(compressed=st.booleans(), frac=st.floats(0, 1, exclude_max=True))
def test_demo_npz_truncated(fuzz_dir, compressed, frac):
    base = BASE_NPZ_COMPRESSED if compressed else BASE_NPZ
    demo_contract(write(fuzz_dir, "cut.npz", base[: int(frac * len(base))]))


# ---- regressions of read_demo_file
@fuzz(20)
@example(depth=100_000, obj=False)
@given(depth=st.integers(1000, 200_000), obj=st.booleans())
def test_regression_demo_json_deep_nesting(fuzz_dir, depth, obj):
    data = b'{"a":' * depth + b"0" + b"}" * depth if obj else b"[" * depth + b"]" * depth
    demo_contract(write(fuzz_dir, "deep.json", data))


@fuzz(20)
@example(digits=4301, in_document=False)
@given(digits=st.integers(4301, 20_000), in_document=st.booleans())
def test_regression_demo_json_integer_with_too_many_digits(fuzz_dir, digits, in_document):
    number = b"1" + b"0" * (digits - 1)
    data = BASE_JSON.replace(b'"t": [0.0', b'"t": [' + number, 1) if in_document else number
    demo_contract(write(fuzz_dir, "bigint.json", data))


def _central_directory(data: bytes) -> int:
    return data.find(b"PK\x01\x02")


def _flipped(base: bytes, flips) -> bytes:
    data = bytearray(base)
    for pos, value in flips:
        data[pos % len(data)] = value
    return bytes(data)


_FLIPS = st.lists(st.tuples(st.integers(0, len(BASE_NPZ) - 1), st.integers(0, 255)), min_size=1, max_size=3)
# positions in the zip structures of the stored archive: local headers (start of each member), central directory
_HEADER_POSITIONS = st.one_of(
    st.integers(0, 63),
    st.integers(BASE_NPZ.find(b"PK\x03\x04", 4), BASE_NPZ.find(b"PK\x03\x04", 4) + 63),
    st.integers(_central_directory(BASE_NPZ), len(BASE_NPZ) - 1),
)


@fuzz(300)
@example(flips=[(_central_directory(BASE_NPZ) + 10, 99)])  # compression method 99 in t.npy's entry
@given(flips=st.lists(st.tuples(_HEADER_POSITIONS, st.integers(0, 255)), min_size=1, max_size=3))
def test_regression_demo_npz_byte_flips_in_zip_headers(fuzz_dir, flips):
    demo_contract(write(fuzz_dir, "flip.npz", _flipped(BASE_NPZ, flips)))


@fuzz(300)
@example(flips=[(55, 0)])  # byte 55: the first byte of t.npy's deflate stream
@given(flips=_FLIPS)
def test_regression_demo_npz_byte_flips_in_compressed_data(fuzz_dir, flips):
    demo_contract(write(fuzz_dir, "flip.npz", _flipped(BASE_NPZ_COMPRESSED, flips)))


def _npy_declaring(shape: tuple[int, ...]) -> bytes:
    """A .npy header declaring ``shape`` (float64), and no data."""
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': %r, }" % (shape,)  # noqa: UP031  (%: a dict's braces)
    header += " " * ((64 - (10 + len(header) + 1) % 64) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode()


def _npz_declaring(count: int, name: str = "t") -> bytes:
    """A zip whose ``name``.npy declares ``count`` rows but holds no data (t is a valid 1-sample array otherwise)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        if name == "t":
            z.writestr("t.npy", _npy_declaring((count,)))
        else:
            one = io.BytesIO()
            np.save(one, np.zeros(1))
            z.writestr("t.npy", one.getvalue())
            z.writestr("q.npy", _npy_declaring((count, 6)))
    return buf.getvalue()


@fuzz(20)
@example(count=10**12, name="t")
@given(count=st.integers(10**11, 10**15), name=st.sampled_from(["t", "q"]))
def test_regression_demo_npz_huge_declared_shape(fuzz_dir, count, name):
    path = write(fuzz_dir, "huge.npz", _npz_declaring(count, name))
    tracemalloc.start()
    try:
        demo_contract(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * 1024 * 1024, f"reading a {path.stat().st_size}-byte file allocated {peak} bytes"


# ---- check_demo on its own
@fuzz(300)
@given(n=st.integers(0, 60), units=st.sampled_from(["rad", "deg"]), data=st.data())
def test_check_demo_random_raw(n, units, data):
    t = data.draw(st.one_of(
        f8_arrays((n,), st.floats()),
        st.just(np.arange(n) / 125.0),
        st.floats(1e-6, 1e6).map(lambda k: np.arange(n) * k),
        f8_arrays((n,), st.floats(-1e308, 1e308)).map(np.sort),
        f8_arrays((n,), st.sampled_from([0.0, 0.004, 0.008, 0.1, 1.0, 5e-324])).map(np.cumsum),
    ))
    q = data.draw(joint_paths(n))
    if units == "deg":
        q = np.rad2deg(q)
    raw = RawDemo(t=t, q=q, units=units, source="raw", fmt="stream")
    with bounded("check_demo"):
        try:
            checked = check_demo(raw)
        except DemoError as exc:
            assert str(exc).startswith("demo 'raw' "), exc
            note_outcome("check_demo: DemoError")
            return
    note_outcome("check_demo: accepted")
    d = checked.demo
    assert d.t[0] == 0 and np.all(np.diff(d.t) > 0) and np.all(np.isfinite(d.t)) and d.t.size >= 20
    assert d.duration >= 0.5 and np.all(d.q >= LOWER) and np.all(d.q <= UPPER)
    assert np.ptp(d.q, axis=0).max() >= 0.02


def _moving(n: int) -> np.ndarray:
    return START + np.linspace(0, 1, n)[:, None] * (GOAL - START)


@fuzz(50)
@example(first=-1e308, last=1e308)
@given(first=st.floats(-1.7e308, -1e308), last=st.floats(1e308, 1.7e308))
def test_regression_check_demo_time_span_overflows_to_inf(first, last):
    t = np.concatenate([[first], np.linspace(0, last, 29)])
    try:  # refused with a clear error, or accepted with finite, strictly increasing times
        checked = check_demo(RawDemo(t=t, q=_moving(30), units="rad", source="raw", fmt="stream"))
    except DemoError as exc:
        assert str(exc).startswith("demo 'raw' "), exc
        return
    assert np.all(np.isfinite(checked.demo.t)), checked.demo.t


@fuzz(50)
@example(first=-1e20, step=1e-12)
@given(first=st.floats(-1e300, -1e17), step=st.floats(1e-12, 1e-3))
def test_regression_check_demo_time_shift_merges_time_stamps(first, step):
    t = np.concatenate([[first], 1.0 + np.arange(29) * step])
    try:  # refused with a clear error, or accepted with finite, strictly increasing times
        checked = check_demo(RawDemo(t=t, q=_moving(30), units="rad", source="raw", fmt="stream"))
    except DemoError as exc:
        assert str(exc).startswith("demo 'raw' "), exc
        return
    assert np.all(np.diff(checked.demo.t) > 0), checked.demo.t
