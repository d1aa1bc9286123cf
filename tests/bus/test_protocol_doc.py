"""docs/protocol.md is the protocol: its examples and its digest recipe are checked here.

Every ```json message``` block of the document is turned into msgpack bytes the way the
document says (section 2), decoded with the real decoder into the class its section
names, re-encoded and compared; every ```json refused``` block must raise the error the
document prints under it; every field of the library's messages is in its section's
table, and every field a table lists is one the decoder knows.

The task digest is rebuilt from the TOML text by following section 4 step by step, with
the defaults read from the document's ```json task-layout``` block (not from
skillbus.task.spec), and compared with Task.digest() for every task file in tasks/, with and
without a profile override, and for variants that exercise each rule.

    pytest tests/bus/test_protocol_doc.py
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import msgpack
import numpy as np
import pytest

from skillbus.bus import demo_messages, rollout_messages, schema
from skillbus.bus.demo_messages import DemoItem
from skillbus.bus.rollout_messages import EXECUTION_FIELDS, ArmResult
from skillbus.bus.schema import MessageError
from skillbus.bus.wire import decode, encode
from skillbus.robot.profiles import ProtectiveStop
from skillbus.task.spec import TaskError, load_task, parse_task

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "protocol.md"
TASKS = sorted((ROOT / "tasks").glob("*.toml"))
PROFILES = (None, "ideal", "ur5-cb3", "ur5e")


# ------------------------------------------------------------ reading the document
@dataclass(frozen=True)
class Block:
    info: tuple[str, ...]  # the words after the opening fence
    text: str  # the lines between the fences, each with its newline
    headings: tuple[str, ...]  # the headings above it, nearest last
    after: str  # the first non-empty line after the closing fence


def doc_lines() -> list[str]:
    return DOC.read_text().splitlines(keepends=True)


def doc_blocks() -> list[Block]:
    lines = doc_lines()
    blocks, headings, i = [], [], 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            headings.append(line.strip())
        if line.startswith("```") and line.strip() != "```":
            info = tuple(line.strip()[3:].split())
            j = i + 1
            while not lines[j].startswith("```"):
                j += 1
            k = j + 1
            while k < len(lines) and not lines[k].strip():
                k += 1
            after = lines[k].strip() if k < len(lines) else ""
            blocks.append(Block(info, "".join(lines[i + 1 : j]), tuple(headings), after))
            i = j
        i += 1
    return blocks


BLOCKS = doc_blocks()


def blocks(*info: str) -> list[Block]:
    return [b for b in BLOCKS if b.info[: len(info)] == info]


def message_classes() -> dict[str, type]:
    """Every message type the library exports, by its wire name."""
    out = {}
    for module in (rollout_messages, demo_messages):
        for name in module.__all__:
            cls = getattr(module, name)
            if isinstance(cls, type) and isinstance(getattr(cls, "TYPE", None), str):
                out[cls.TYPE] = cls
    return out


CLASSES = message_classes()


def section_types(block: Block) -> set[str]:
    """The message types named (in backticks) by the nearest heading that names any."""
    for heading in reversed(block.headings):
        named = set(re.findall(r"`([a-z_]+)`", heading)) & set(CLASSES)
        if named:
            return named
    return set()


def section_tables(heading_start: str) -> list[list[set[str]]]:
    """The tables between the heading starting with ``heading_start`` and the next heading.

    Each table is a list of rows, each row the backticked names of its first cell.
    """
    lines = doc_lines()
    starts = [i for i, line in enumerate(lines) if line.startswith("#") and line.strip().startswith(heading_start)]
    assert len(starts) == 1, f"expected one heading {heading_start!r} in docs/protocol.md, found {len(starts)}"
    tables: list[list[set[str]]] = []
    in_fence, in_table = False, False
    for line in lines[starts[0] + 1 :]:
        if line.startswith("```"):
            in_fence = not in_fence
        if in_fence:
            continue
        if line.startswith("#"):
            break
        if line.startswith("|"):
            cell = line.split("|")[1]
            if not in_table:
                tables.append([])
                in_table = True
            elif not set(cell.strip()) <= set("-: "):
                tables[-1].append(set(re.findall(r"`([^`]+)`", cell)))
        else:
            in_table = False
    return tables


def documented(heading_start: str, table: int = 0) -> set[str]:
    tables = section_tables(heading_start)
    assert len(tables) > table, f"no table {table} under {heading_start!r}"
    return set().union(*tables[table])


def wire_fields(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


# ------------------------------------------- the document's JSON rendering -> msgpack
def to_wire_object(value):
    """Section 2: JSON objects, arrays, ints, floats; array maps' data becomes bin."""
    if isinstance(value, dict):
        if set(value) == {"dtype", "shape", "data"} and isinstance(value["data"], list):
            dtype = {"<f8": "<f8", "<f4": "<f4"}[value["dtype"]]
            data = np.array(value["data"], dtype=float).astype(dtype).tobytes()
            return {"dtype": value["dtype"], "shape": value["shape"], "data": data}
        return {k: to_wire_object(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_wire_object(v) for v in value]
    return value


def example_bytes(block: Block) -> bytes:
    return msgpack.packb(to_wire_object(json.loads(block.text)), use_bin_type=True)


def assert_same(a, b, where: str = "message") -> None:
    """Equal with the same msgpack types: int is not float, NaN equals NaN (by its bits)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} {a!r} against {type(b).__name__} {b!r}"
    if isinstance(a, dict):
        assert set(a) == set(b), f"{where}: keys {sorted(a)} against {sorted(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), f"{where}: {len(a)} items against {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert struct.pack("<d", a) == struct.pack("<d", b), f"{where}: {a!r} against {b!r}"
    else:
        assert a == b, f"{where}: {a!r} against {b!r}"


def unpack(data: bytes):
    return msgpack.unpackb(data, raw=False, strict_map_key=True)


# ------------------------------------------------------------------ the examples
MESSAGE_BLOCKS = blocks("json", "message")


def test_the_document_has_an_example_of_every_message_type():
    assert MESSAGE_BLOCKS, "no ```json message``` block in docs/protocol.md"
    shown = {json.loads(b.text)["type"] for b in MESSAGE_BLOCKS}
    assert set(CLASSES) - shown == set(), f"message types without an example: {sorted(set(CLASSES) - shown)}"
    # The two optional fields are shown present too.
    examples = [json.loads(b.text) for b in MESSAGE_BLOCKS]
    assert any(e["type"] == "result" and "stop" in e for e in examples)
    assert any(e["type"] == "task" and "profile" in e for e in examples)
    assert any(e["type"] == "result" and e["ok"] is False for e in examples)
    assert any(e["type"] == "result" and e.get("execution") is not None for e in examples)
    assert any(e["type"] == "job" and "arms" in e for e in examples)
    assert any(e["type"] == "result" and "arms" in e for e in examples)


@pytest.mark.parametrize("block", MESSAGE_BLOCKS, ids=lambda b: f"{json.loads(b.text)['type']}")
def test_example_decodes_and_round_trips(block: Block):
    example = json.loads(block.text)
    allowed = section_types(block)
    assert example["type"] in allowed, f"a {example['type']} example under {block.headings[-1]!r}"
    cls = CLASSES[example["type"]]
    data = example_bytes(block)
    msg = decode(data, cls)  # raises MessageError if the document is wrong
    assert type(msg) is cls
    again = encode(msg)
    # Every field of the example comes back with the same value and msgpack type ...
    sent, back = unpack(data), unpack(again)
    for key in sent:
        assert key in back, f"{example['type']}: the encoder drops field {key!r}"
        assert_same(back[key], sent[key], f"{example['type']}.{key}")
    # ... and a field the encoder adds is one the example could leave out: decoding the
    # re-encoded message gives the same message again (the fields' table is checked by
    # test_every_field_is_documented).
    assert type(decode(again, cls)) is cls
    assert encode(decode(again, cls)) == again


def message_heading(kind: str) -> str:
    return next(line.strip() for line in doc_lines()
                if re.match(rf"#+ `{kind}` \(", line))


@pytest.mark.parametrize("kind", sorted(CLASSES))
def test_every_field_is_documented(kind: str):
    """A message's first table lists exactly its fields: none missing, none unknown."""
    heading = message_heading(kind)
    tables = section_tables(heading)
    table = set().union(*tables[0]) if tables else set()  # stream_stop has no field, so no table
    have = wire_fields(CLASSES[kind])
    assert not have - table, (f"{kind} has field(s) {sorted(have - table)} that the table under {heading!r} "
                              "of docs/protocol.md does not list")
    assert not table - have, f"the table under {heading!r} lists {sorted(table - have)}, not fields of {kind}"


def test_nested_maps_are_documented():
    assert documented("### Demonstration messages") == wire_fields(DemoItem)
    result = section_tables(message_heading("result"))
    assert set().union(*result[1]) == set(EXECUTION_FIELDS)
    assert set().union(*result[2]) == wire_fields(ProtectiveStop)
    assert set().union(*result[3]) == wire_fields(ArmResult)


def test_msgpack_hex_is_the_credit_example():
    (hex_block,) = blocks("text", "msgpack-hex")
    credit = [b for b in MESSAGE_BLOCKS if json.loads(b.text)["type"] == "credit"][0]  # the first, the shortest
    data = bytes.fromhex(hex_block.text.replace(" ", "").replace("\n", ""))
    assert data == example_bytes(credit)
    m = re.search(r"these (\d+) bytes", DOC.read_text())
    assert m and int(m.group(1)) == len(data)


def test_array_example_of_section_2():
    a = schema.pack_array(np.array([[1.0, -0.5]]))
    text = DOC.read_text()
    shown = re.search(r"<16 bytes ([0-9a-f ]+)>", text).group(1)
    assert a["data"] == bytes.fromhex(shown.replace(" ", ""))
    assert a["dtype"] == "<f8" and a["shape"] == [1, 2]


@pytest.mark.parametrize("block", blocks("json", "refused"), ids=lambda b: b.after[:50])
def test_refused_example_gives_the_documented_error(block: Block):
    m = re.fullmatch(r"Refused: `(.+)`", block.after)
    assert m, f"a refused example must be followed by 'Refused: `<error>`', got {block.after!r}"
    with pytest.raises(MessageError) as exc:
        decode(example_bytes(block))
    assert str(exc.value) == m.group(1)


def test_examples_fit_the_example_task():
    """The examples are one conversation about the example task of section 4.3."""
    (toml_block,) = blocks("toml", "example-task")
    (uncertainty_block,) = blocks("toml", "example-uncertainty")
    task = parse_task(toml_block.text)
    ensemble = parse_task(toml_block.text + "\n" + uncertainty_block.text, profile="ur5-cb3")  # "Jobs with arms"
    examples = [json.loads(b.text) for b in MESSAGE_BLOCKS]
    digests = {None: task.digest(), "ur5-cb3": parse_task(toml_block.text, profile="ur5-cb3").digest()}
    for e in examples:
        if e["type"] == "job" and "arms" in e:
            assert e["task_digest"] == ensemble.digest()
            assert ensemble.digest() in DOC.read_text()
            assert all(0 <= i < len(ensemble.arms) for i in e["arms"])
        elif e["type"] == "job":
            assert e["task_digest"] == task.digest()
        if e["type"] == "job":
            assert e["weights"]["shape"] == [task.n_weights] == [len(e["weights"]["data"])]
        if e["type"] == "result" and "arms" in e:
            assert e["ok"] and e["per_step"]["shape"] == [0] and e["via_point_error"]["shape"] == [0, 6]
            for entry in e["arms"]:
                assert 0 <= entry["arm"] < len(ensemble.arms)
                assert entry["per_step"]["shape"] == [ensemble.n_steps]
                assert entry["via_point_error"]["shape"] == [len(ensemble.via_points), 6]
                assert math.isclose(sum(entry["per_step"]["data"]), sum(entry["parts"].values()), rel_tol=1e-6)
            continue
        if e["type"] == "task":
            assert e["source"] == toml_block.text
            assert e["digest"] == digests[e.get("profile")]
            assert parse_task(e["source"], profile=e.get("profile")).digest() == e["digest"]
        if e["type"] == "result" and e["ok"]:
            assert e["per_step"]["shape"] == [task.n_steps]
            assert e["via_point_error"]["shape"] == [len(task.via_points), 6]
            total = sum(e["parts"].values())
            assert math.isclose(sum(e["per_step"]["data"]), total, rel_tol=1e-6)
            if e["execution"] is not None:
                for k, a in e["execution"].items():
                    assert a["shape"] == ([task.n_steps] if k == "t" else [task.n_steps, 6]), k
        if e["type"] == "result" and not e["ok"]:
            assert e["per_step"]["shape"] == [0] and e["via_point_error"]["shape"] == [0, 6]


# -------------------------------------------------------------- the digest recipe
(LAYOUT_BLOCK,) = blocks("json", "task-layout")
LAYOUT = json.loads(LAYOUT_BLOCK.text)


def convert(value, kind: str, name: str):
    """Step 4: the layout's type (float keys become doubles even when written as ints)."""
    if kind == "int":
        assert isinstance(value, int) and not isinstance(value, bool), name
        return value
    if kind == "float":
        assert isinstance(value, (int, float)) and not isinstance(value, bool), name
        return float(value)
    if kind == "float[]":
        assert isinstance(value, list), name
        return [convert(v, "float", name) for v in value]
    m = re.fullmatch(r"float\[(\d+)\]", kind)
    if m:
        assert isinstance(value, list) and len(value) == int(m.group(1)), name
        return [convert(v, "float", name) for v in value]
    if kind == "bool":
        assert isinstance(value, bool), name
        return value
    assert kind == "str" and isinstance(value, str), name
    return value


def fill(table: dict, layout: dict, name: str, extra_allowed: set[str] = frozenset()) -> dict:
    unknown = set(table) - set(layout) - set(extra_allowed)
    assert not unknown, f"{name}: keys {sorted(unknown)} are not in the document's layout"
    out = {}
    for key, spec in layout.items():
        if key in table:
            out[key] = convert(table[key], spec[0], f"{name}.{key}")
        else:
            assert len(spec) == 2, f"{name}.{key} is required"
            out[key] = convert(spec[1], spec[0], f"{name}.{key}")
    return out


def canonical_object(text: str, profile: str | None) -> dict:
    data = tomllib.loads(text)  # step 1
    if profile is not None:  # step 2
        data["sim"] = {"profile": profile}
    obj = fill({k: v for k, v in data.items() if k in LAYOUT["top"]}, LAYOUT["top"], "top")  # steps 3, 4
    obj["schema"] = 1
    for section in ("skill", "promp", "cost"):
        obj[section] = fill(data.get(section, {}), LAYOUT[section], section)
    obj["via_points"] = []  # step 5
    for i, vp in enumerate(data["via_points"]):
        if "position" not in vp:
            obj["via_points"].append(fill(vp, LAYOUT["via_points[]"], f"via_points[{i}]"))
            continue
        present = LAYOUT["via_points[cartesian]:if-present"]
        element = fill({k: v for k, v in vp.items() if k not in present}, LAYOUT["via_points[cartesian]"],
                       f"via_points[{i}]")
        element.update({k: convert(vp[k], kind, f"via_points[{i}].{k}") for k, (kind,) in present.items() if k in vp})
        obj["via_points"].append(element)
    tool = data.get("tool", {})  # step 3: tool only when not the default
    for key, (kind, default) in LAYOUT["tool:if-not-default"].items():
        if key in tool and convert(tool[key], kind, f"tool.{key}") != convert(default, kind, key):
            obj.setdefault("tool", {})[key] = convert(tool[key], kind, f"tool.{key}")
    sim = data.get("sim", {})  # step 6
    p = sim.get("profile", "ideal")
    obj["sim"] = fill(sim, LAYOUT[f"sim:{p}"], "sim", {"profile"} if p == "ideal" else set())
    learner = data.get("learner", {})  # step 7
    later = LAYOUT["learner:if-not-default"]
    obj["learner"] = fill({k: v for k, v in learner.items() if k not in later}, LAYOUT["learner"], "learner")
    for key, (kind, default) in later.items():
        if key in learner:
            value = convert(learner[key], kind, f"learner.{key}")
            if value != convert(default, kind, key):
                obj["learner"][key] = value
    if "uncertainty" in data:  # step 7a
        table = data["uncertainty"]
        known = set(LAYOUT["uncertainty"]) | {"correction", "alpha", "corners"}
        u = fill({k: v for k, v in table.items() if k in known - {"correction", "alpha", "corners"}},
                 LAYOUT["uncertainty"], "uncertainty")
        u["correction"] = table.get("correction", "mean" if u["objective"] == "mean" else "minimax")
        if u["objective"] == "cvar":
            u["alpha"] = convert(table.get("alpha", 0.25), "float", "uncertainty.alpha")
        if table.get("corners") is True:
            u["corners"] = True
        for key, value in table.items():
            if key not in known:
                kind = "int" if key == "command_delay_cycles" else "float"
                u[key] = [convert(v, kind, f"uncertainty.{key}") for v in value]
        obj["uncertainty"] = u
    return obj


def format_float(x: float) -> str:
    """Step 8: shortest round-trip digits, positional for -4 <= e < 16, else d.ddde+XX."""
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    assert not math.isnan(x)
    sign = "-" if math.copysign(1.0, x) < 0 else ""
    if x == 0:
        return sign + "0.0"
    mantissa, exponent = np.format_float_scientific(abs(x), unique=True, trim="-").split("e")
    digits, e = mantissa.replace(".", ""), int(exponent)
    n = len(digits)
    if -4 <= e < 16:
        if e < 0:
            body = "0." + "0" * (-e - 1) + digits
        elif e >= n - 1:
            body = digits + "0" * (e - n + 1) + ".0"
        else:
            body = digits[: e + 1] + "." + digits[e + 1 :]
    else:
        body = digits[0] + ("." + digits[1:] if n > 1 else "") + "e" + ("-" if e < 0 else "+") + f"{abs(e):02d}"
    return sign + body


_SHORT = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\f": "\\f", "\n": "\\n", "\r": "\\r", "\t": "\\t"}


def format_string(s: str) -> str:
    out = []
    for ch in s:
        c = ord(ch)
        if ch in _SHORT:
            out.append(_SHORT[ch])
        elif 0x20 <= c <= 0x7E:
            out.append(ch)
        elif c > 0xFFFF:
            c -= 0x10000
            out.append(f"\\u{0xD800 + (c >> 10):04x}\\u{0xDC00 + (c & 0x3FF):04x}")
        else:
            out.append(f"\\u{c:04x}")
    return '"' + "".join(out) + '"'


def serialise(value) -> str:
    if value is True:
        return "true"
    if value is False:
        return "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return format_float(value)
    if isinstance(value, str):
        return format_string(value)
    if isinstance(value, list):
        return "[" + ",".join(serialise(v) for v in value) + "]"
    assert isinstance(value, dict)
    return "{" + ",".join(format_string(k) + ":" + serialise(value[k]) for k in sorted(value)) + "}"


def canonical_json(text: str, profile: str | None = None) -> str:
    return serialise(canonical_object(text, profile))


def recipe_digest(text: str, profile: str | None = None) -> str:
    return hashlib.sha256(canonical_json(text, profile).encode("ascii")).hexdigest()  # step 9


def test_paper_5_1_digest_follows_the_recipe():
    text = (ROOT / "tasks" / "paper_5_1.toml").read_text()
    expected = "73816f0a642c3a43aab870614a2755fbf7a4abee971c1800046f5fee23377696"
    assert recipe_digest(text) == expected
    assert load_task(ROOT / "tasks" / "paper_5_1.toml").digest() == expected


@pytest.mark.parametrize("profile", PROFILES, ids=str)
@pytest.mark.parametrize("path", TASKS, ids=lambda p: p.stem)
def test_recipe_gives_the_library_digest_of_every_shipped_task(path: Path, profile: str | None):
    if profile == "ideal" and "[uncertainty]" in path.read_text():  # step 1: invalid, so no digest
        with pytest.raises(TaskError, match="uncertainty applies to the UR profiles"):
            load_task(path, profile=profile)
        return
    assert recipe_digest(path.read_text(), profile) == load_task(path, profile=profile).digest()


def test_worked_examples_are_exact():
    canon = blocks("json", "canonical")
    assert len(canon) >= 3
    (toml_block,) = blocks("toml", "example-task")
    for block in canon:
        source, profile = block.info[2], (block.info[3] if len(block.info) > 3 else None)
        text = toml_block.text if source == "example-task" else (ROOT / source).read_text()
        shown = block.text.rstrip("\n")
        assert "\n" not in shown, "the canonical JSON is one line"
        assert canonical_json(text, profile) == shown
        m = re.fullmatch(r"SHA-256: `([0-9a-f]{64})`", block.after)
        assert m, f"a canonical block must be followed by 'SHA-256: `<hex>`', got {block.after!r}"
        assert hashlib.sha256(shown.encode("ascii")).hexdigest() == m.group(1)
        assert parse_task(text, profile=profile).digest() == m.group(1)


BASE = (ROOT / "tasks" / "paper_5_1.toml").read_text()


def edit(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


VARIANTS = {
    # [learner] keys after v0.1, at their documented defaults: left out of the digest.
    "later_learner_keys_at_defaults": BASE + 'exploration = "isotropic"\ntolerance = 0.001\nilc_gain = 1\n'
    'ilc_prior = "min-acceleration"\npibb_covariance_rate = 0.1\npibb_min_std = 1e-4\n',
    "later_learner_keys_changed": BASE + 'exploration = "promp"\ntolerance = 0.01\nilc_gain = 0.5\n'
    'ilc_prior = "promp"\npibb_covariance_rate = 0.2\npibb_min_std = 0\n',
    # ILC's passage speeds (a float[] list, integers for floats) and an [uncertainty] table (step 7a).
    "passage_and_uncertainty": edit(BASE, "[sim]\ncontrol_rate = 125.0\nphysics_substeps = 4\nposition_gain = 0.5\n"
                                    "velocity_gain = 1.0\n", '[sim]\nprofile = "ur5-cb3"\n')
    + "ilc_speed_scales = [1, 0.5]\n\n[uncertainty]\narms = 3\nobjective = \"cvar\"\ncorners = true\n"
    "servo_lag = [-2, 3]\ncommand_delay_cycles = [1, 2]\npayload_mass = [0.5, 1.5]\n",
    # A UR profile in the file, integers for floats, infinite limits.
    "ur5e_in_the_file": edit(BASE, "[sim]\ncontrol_rate = 125.0\nphysics_substeps = 4\nposition_gain = 0.5\n"
                             "velocity_gain = 1.0\n",
                             '[sim]\nprofile = "ur5e"\nservo_gain = 1500\npayload_com = [0, 0, 0.1]\n'
                             "max_joint_speed = inf\nfloor_height = -inf\ncommand_delay_cycles = 3\n"),
    # Floats on both sides of the positional / exponent boundaries, -0.0, an integer duration.
    "float_layouts": edit(edit(edit(edit(BASE, "via_point = 1e10", "via_point = 1e16"),
                                    "ridge = 1e-6", "ridge = 1e-5"),
                               "demo_variation = 0.08", "demo_variation = 5e-324"),
                          "start = [0.2, -1.8, 1.6, -1.4, -0.6, -0.3]\ngoal = [1.2, -1.0, 0.9, -0.6, -0.3, 0.3]\n"
                          "duration = 3.0",
                          "start = [-0.0, -1.8, 1.6, -1.4, -0.6, 123456789012345.67]\n"
                          "goal = [1.2, -1.0, 0.9, -0.6, -0.3, 0.3]\nduration = 3"),
    # Escapes in strings.
    "string_escapes": edit(BASE, 'description = "Pass q', 'description = "tab\\t \\u00e9 \\U0001F600 \\" \\\\ / '
                           '\\u007f \\u0001 \\b\\f\\r\\n~ Pass q'),
    # A [sim] away from the ideal defaults (with --profile ideal the defaults come back).
    "ideal_not_default": edit(BASE, "position_gain = 0.5", "position_gain = 0.3"),
    # No [sim], [cost], [learner] at all: every default.
    "sections_left_out": BASE.split("[cost]")[0],
    # Cartesian via-points: solved (q given), in the UR Base frame, with orientation and a tool.
    "cartesian_solved_with_tool": edit(BASE, "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]",
                                       'position = [0.3, 0.5, 0.4]\nframe = "base"\nrotvec = [0, 3, 0.5]\n'
                                       "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]") + "\n[tool]\ntcp_offset = [0, 0, 0.1]\n",
    # ... unsolved, frame and tool at their defaults.
    "cartesian_unsolved_defaults": edit(BASE, "q = [0.8, -1.14, 1.2, -1.0, -0.18, -0.02]",
                                        'position = [0.3, 0.5, 0.4]\nframe = "base_link"')
    + "\n[tool]\ntcp_offset = [0, 0, 0]\n",
}


@pytest.mark.parametrize("profile", PROFILES, ids=str)
@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_recipe_gives_the_library_digest_of_variants(name: str, profile: str | None):
    text = VARIANTS[name]
    if profile == "ideal" and "[uncertainty]" in text:  # step 1: invalid, so no digest
        with pytest.raises(TaskError):
            parse_task(text, profile=profile)
        return
    assert recipe_digest(text, profile) == parse_task(text, profile=profile).digest()


def test_variants_exercise_the_rules():
    """The variants change the digest exactly where the document says they do."""
    base = recipe_digest(BASE)
    assert recipe_digest(VARIANTS["later_learner_keys_at_defaults"]) == base
    assert recipe_digest(VARIANTS["later_learner_keys_changed"]) != base
    assert recipe_digest(VARIANTS["sections_left_out"]) == base  # paper_5_1 writes defaults only
    assert recipe_digest(VARIANTS["ideal_not_default"]) != base
    assert recipe_digest(VARIANTS["ideal_not_default"], "ideal") == base  # the override drops the file's [sim]
    assert '"max_joint_speed":Infinity' in canonical_json(VARIANTS["ur5e_in_the_file"])
    assert '"floor_height":-Infinity' in canonical_json(VARIANTS["ur5e_in_the_file"])
    floats = canonical_json(VARIANTS["float_layouts"])
    for shown in ('"via_point":1e+16', '"ridge":1e-05', '"demo_variation":5e-324', '"duration":3.0',
                  '"start":[-0.0,', "123456789012345.67]"):
        assert shown in floats, shown
    solved = canonical_json(VARIANTS["cartesian_solved_with_tool"])
    assert '"tool":{"tcp_offset":[0.0,0.0,0.1]}' in solved and '"rotvec":[0.0,3.0,0.5]' in solved
    unsolved = canonical_object(VARIANTS["cartesian_unsolved_defaults"], None)
    assert "tool" not in unsolved
    assert unsolved["via_points"] == [{"time": 1.5, "position": [0.3, 0.5, 0.4], "frame": "base_link", "std": 1e-4}]
    escaped = "\\u00e9 \\ud83d\\ude00 \\\" \\\\ / \\u007f \\u0001 \\b\\f\\r\\n~"
    assert escaped in canonical_json(VARIANTS["string_escapes"])


def test_float_rule_is_pythons_repr():
    """Section 4.1's float layout gives repr(x) (what json.dumps writes) on any double."""
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2**64, size=20000, dtype=np.uint64)
    values = [float(v) for v in bits.view(np.float64) if np.isfinite(v)]
    values += [1e16, 1e15, 9999999999999998.0, 1e-4, 9.999999999999999e-05, 1e-5, 0.1, 1 / 3, 2.0**-1074,
               1.7976931348623157e308, 0.0, -0.0, 125.0, 1e22, 123456789.125, math.pi, math.inf, -math.inf]
    for x in values:
        assert format_float(x) == json.dumps(x), repr(x)


def test_string_rule_is_json_dumps():
    chars = "".join(chr(c) for c in range(0x10000) if not 0xD800 <= c <= 0xDFFF)
    chars += "\U0001F600\U00010000\U0010FFFF"
    assert format_string(chars) == json.dumps(chars)


# ------------------------------------------- claims about the services (issue 20, item 5)
SECURITY = ROOT / "docs" / "security.md"


def table_rows(heading_start: str, table: int = 0, path: Path = DOC) -> list[list[str]]:
    """The body rows of a table under a heading: each row its cells, stripped."""
    lines = path.read_text().splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("#") and line.strip().startswith(heading_start)]
    assert len(starts) == 1, f"expected one heading {heading_start!r} in {path.name}, found {len(starts)}"
    tables: list[list[list[str]]] = []
    in_fence, in_table = False, False
    for line in lines[starts[0] + 1 :]:
        if line.startswith("```"):
            in_fence = not in_fence
        if in_fence:
            continue
        if line.startswith("#"):
            break
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not in_table:
                tables.append([])
                in_table = True
            elif not set("".join(cells)) <= set("-: "):
                tables[-1].append(cells)
        else:
            in_table = False
    assert len(tables) > table, f"no table {table} under {heading_start!r}"
    return tables[table]


def section_text(heading_start: str) -> str:
    """The text from a heading to the next heading of the same or a higher level."""
    lines = doc_lines()
    (start,) = [i for i, line in enumerate(lines) if line.startswith("#") and line.strip().startswith(heading_start)]
    level = len(lines[start]) - len(lines[start].lstrip("#"))
    end = next((j for j in range(start + 1, len(lines))
                if lines[j].startswith("#") and len(lines[j]) - len(lines[j].lstrip("#")) <= level
                and not lines[j].startswith("#" * (level + 1))), len(lines))
    return " ".join("".join(lines[start:end]).split())  # white space folded: sentences across lines


def row(rows: list[list[str]], first: str) -> list[str]:
    (found,) = [r for r in rows if r[0] == first]
    return found


(EXAMPLE_TASK_BLOCK,) = blocks("toml", "example-task")
EXAMPLE_TASK = parse_task(EXAMPLE_TASK_BLOCK.text)
(EXAMPLE_JOB,) = [json.loads(b.text) for b in MESSAGE_BLOCKS
                  if json.loads(b.text)["type"] == "job" and "arms" not in json.loads(b.text)]
EXAMPLE_WEIGHTS = np.array(EXAMPLE_JOB["weights"]["data"])


@pytest.fixture(scope="module")
def session():
    """A real Zenoh session on its own (a peer with no router, no scouting): its gets and
    puts reach its own queryables and subscribers only."""
    from skillbus.bus.transport import TransportConfig, open_session

    s = open_session(TransportConfig(mode="peer", connect=(), listen=("tcp/127.0.0.1:0",)))
    yield s
    s.close()


def lone_worker(session, **changes):
    import threading

    from skillbus.bus.transport import TransportConfig
    from skillbus_worker.worker import WorkerConfig, _Worker

    cfg = WorkerConfig(transport=TransportConfig(mode="peer", connect=()), **changes)
    w = _Worker(cfg, "doc-1-000000", threading.Event())
    w.session = session
    return w


def results_of(session, run_id: str):
    """A subscriber on run_id's result key and the queue of the payloads it receives."""
    import queue

    from skillbus.bus.transport import keys

    inbox: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(keys.result(run_id), lambda s: inbox.put_nowait(s.payload.to_bytes()))
    return sub, inbox


# 1. A wrong-shape ok result is rejected, not an error result; its deadline re-sends it.
def test_wrong_shape_ok_result_is_rejected_not_an_error_result(session):
    import time

    from skillbus.bus.rollout_messages import Result, Status
    from skillbus_learner.bus import BusConfig, BusEvaluator, _Sample

    text = section_text("### What a mismatch does")
    assert ("an `ok` result whose `per_step` or `via_point_error` does not have the task's shape, or without the "
            "`execution` its job asked for | logged, counted in `rejected`; ignored: it is **not** an error result"
            ) in text
    assert "handled as an error result" not in DOC.read_text()
    task = EXAMPLE_TASK
    ev = BusEvaluator(session, "docwrongshape", task, BusConfig(verify_first=0, verify_rate=0),
                      Status.initial("docwrongshape", task.name))
    try:
        now = time.monotonic()
        ev._apply(ev.dispatcher.on_alive("w1", now))
        ev.batch += 1
        ev._weights, ev._keep, ev._jobs = EXAMPLE_WEIGHTS[None, :], [False], [(0, ())]
        ev._apply(ev.dispatcher.start_batch(ev.batch, 1, now))
        wrong = Result(run_id="docwrongshape", batch=ev.batch, index=0, attempt=0, worker_id="w1", ok=True,
                       per_step=np.zeros(task.n_steps + 1), parts={"smoothness": 0.0},
                       via_point_error=np.zeros((1, 6)))
        ev._handle(_Sample("result", "skillbus/result/docwrongshape", encode(wrong)))
        assert (ev.rejected, ev.redispatched, ev.dispatcher.done) == (1, 0, False)
        ev._apply(ev.dispatcher.on_tick(now + BusConfig().rollout_timeout + 1.0))  # its deadline
        assert ev.redispatched == 1
    finally:
        ev.close()


# 2. An unserved digest fails at once; the timeout applies only to a silent queryable.
def test_unserved_task_digest_fails_at_once(session):
    import time

    from skillbus.bus.transport import keys
    from skillbus.task.spec import TaskError

    text = section_text("## 5. The task fetch")
    assert "**at once** when no queryable on the bus matches" in text
    assert "within the 5 s" not in DOC.read_text()
    w = lone_worker(session)
    assert f"at most {w.cfg.task_timeout:g} s (`WorkerConfig.task_timeout`" in section_text("## 1. Transport")
    started = time.perf_counter()
    with pytest.raises(TaskError, match=r"^unknown task abababababab: no learner answered skillbus/task/(ab){32}$"):
        w._task("ab" * 32)
    assert time.perf_counter() - started < min(2.0, w.cfg.task_timeout / 2)
    # A queryable that matches but never answers: then the timeout runs out.
    quiet = lone_worker(session, task_timeout=0.5)
    queryable = session.declare_queryable(keys.task("cd" * 32))  # a channel nobody reads
    try:
        started = time.perf_counter()
        with pytest.raises(TaskError, match="no learner answered"):
            quiet._task("cd" * 32)
        assert time.perf_counter() - started >= 0.4
    finally:
        queryable.undeclare()


# 3. Map keys: str or bin parse; a bin key is never a field name.
def test_map_keys_are_as_section_2_says():
    keys_text = section_text("### Map keys")
    assert "str or bin" in section_text("## 6. Validation")
    assert "(an int, a bin) is refused" not in DOC.read_text()

    def error(obj) -> str:
        with pytest.raises(MessageError) as exc:
            decode(msgpack.packb(obj, use_bin_type=True))
        return str(exc.value)

    credit = {"v": 1, "type": "credit", "worker_id": "w1", "slots": 2}
    shown = [error({**credit, 1: 1}), error({**credit, b"x": 1}),
             error({b"v": 1, **{k: v for k, v in credit.items() if k != "v"}})]
    for message in shown:  # the errors section 2 quotes are the decoder's
        assert f"`{message}`" in keys_text, message
    assert error({"v": 1, "type": "credit", b"worker_id": "w1", "slots": 2}).startswith("unknown field b'worker_id'")
    ok = json.loads(next(b.text for b in MESSAGE_BLOCKS if '"stop"' in b.text))
    kept = json.loads(next(b.text for b in MESSAGE_BLOCKS if '"q_commanded"' in b.text))
    for example, refused in ((ok, lambda m: m["per_step"].update({b"dtype": "<f8"})),
                             (ok, lambda m: m["parts"].update({b"x": 1.0})),
                             (kept, lambda m: m["execution"].update({b"t": m["execution"]["t"]}))):
        bad = to_wire_object(example)
        refused(bad)
        error(bad)
    wire = to_wire_object(ok)
    wire["stop"][b"reason"] = "self-collision"  # ignored: the str key is the one read
    assert decode(msgpack.packb(wire, use_bin_type=True)).stop.reason == ok["stop"]["reason"]
    upload = json.loads(next(b.text for b in MESSAGE_BLOCKS if json.loads(b.text)["type"] == "demo_upload"))
    wire = to_wire_object(upload)
    wire["demos"][0][b"fmt"] = "npz"
    assert decode(msgpack.packb(wire, use_bin_type=True)).demos[0].fmt == upload["demos"][0]["fmt"]


# 4. The session settings a client needs are the ones the services use.
def test_session_settings_are_the_services():
    from skillbus.bus.transport import BUS_MAX_MESSAGE_BYTES, TransportConfig, zenoh_config

    rows = table_rows("### Sessions")
    conf = zenoh_config(TransportConfig())
    checked = set()
    for cells in rows:
        names = re.findall(r"`([^`]+)`", cells[0])
        m = re.fullmatch(r"`([^`]+)`", cells[1])
        if len(names) != 1 or m is None:
            continue
        key = names[0]
        assert json.loads(conf.get_json(key)) == json.loads(m.group(1)), key
        checked.add(key)
    assert checked == {"mode", "connect/endpoints", "scouting/multicast/enabled", "transport/link/rx/max_message_size"}
    assert json.loads(row(rows, "`transport/link/rx/max_message_size`")[1].strip("`")) == BUS_MAX_MESSAGE_BYTES
    assert schema.LIMITS.max_message_bytes < BUS_MAX_MESSAGE_BYTES  # the largest message fits, with its framing
    timed = zenoh_config(TransportConfig(connect_timeout=2.5))
    assert json.loads(timed.get_json("connect/timeout_ms")) == 2500
    assert json.loads(timed.get_json("connect/exit_on_failure")) is True
    assert json.loads(zenoh_config(TransportConfig(connect_timeout=-1)).get_json("connect/timeout_ms")) == -1
    # The deploy files agree: the router's limit, and clients without multicast scouting.
    import zenoh

    deploy = ROOT / "deploy" / "zenoh"
    router = zenoh.Config.from_file(str(deploy / "router.json5"))
    assert json.loads(router.get_json("transport/link/rx/max_message_size")) == BUS_MAX_MESSAGE_BYTES
    for path in sorted(deploy.glob("client-*.json5")):
        client = zenoh.Config.from_file(str(path))
        assert json.loads(client.get_json("mode")) == "client", path.name
        assert json.loads(client.get_json("scouting/multicast/enabled")) is False, path.name


# 5 and 8. Control steps and the ProMP basis: the table and the reference against the library.
def reference_code() -> dict:
    (block,) = blocks("python", "promp-basis")
    namespace: dict = {}
    exec(compile(block.text, "docs/protocol.md (promp-basis)", "exec"), namespace)
    return namespace


def task_with(duration: float, control_rate: float):
    text = edit(EXAMPLE_TASK_BLOCK.text, "duration = 0.016", f"duration = {duration!r}")
    return parse_task(text + f"\n[sim]\ncontrol_rate = {control_rate!r}\n")


def test_control_steps_table_is_the_library_rule():
    ref = reference_code()
    rows = table_rows("### Weights, the ProMP basis and control steps")
    assert len(rows) >= 5
    products = set()
    for duration, rate, product, n, times in rows:
        d, r = float(duration), float(rate)
        assert d * r == float(product), (duration, rate)
        task = task_with(d, r)
        assert task.n_steps == int(n) == ref["n_steps"](d, r), (duration, rate)
        grid = task.time_grid()
        np.testing.assert_array_equal(grid, np.arange(task.n_steps) * (1.0 / r))  # t_i = i * (1 / rate)
        shown = [float(x) for x in times.replace("...,", "").split(",")]
        if "..." in times:  # the first steps and the last
            np.testing.assert_allclose(np.r_[grid[: len(shown) - 1], grid[-1]], shown, rtol=1e-12)
        else:
            np.testing.assert_allclose(grid, shown, rtol=1e-12)
        products.add(d * r % 1.0)
    assert 0.5 in products, "the table shows a tie"
    # A via-point past the last step: the task validates, its roll-outs cannot be costed.
    from skillbus.task.costs import via_point_steps

    late = parse_task(edit(edit(EXAMPLE_TASK_BLOCK.text, "duration = 0.016", "duration = 0.02"),
                           "time = 0.008", "time = 0.02"))
    with pytest.raises(ValueError) as exc:
        via_point_steps([v.time for v in late.via_points], late.sim.control_rate, late.n_steps)
    assert f"(`{exc.value}`)" in section_text("### Weights, the ProMP basis and control steps")
    text = section_text("### Weights, the ProMP basis and control steps")
    assert "n_steps = int(round(skill.duration * sim.control_rate)) + 1" in text
    assert "1.5 and 2.5 both become 2, 4.5 becomes 4" in text
    assert [round(x) for x in (1.5, 2.5, 4.5)] == [2, 2, 4]
    from skillbus.task.spec import MAX_CONTROL_STEPS

    assert f"exceeds {MAX_CONTROL_STEPS:,} does not validate" in text


def test_promp_basis_is_the_library_basis():
    from skillbus.learn.rollout import commanded_trajectory
    from skillbus.primitives.promp import BASIS_OVERLAP, BasisFunctions, basis_width

    text = section_text("### Weights, the ProMP basis and control steps")
    assert f"`promp.BASIS_OVERLAP` = {BASIS_OVERLAP:g}" in text
    for n in (2, 31):
        assert f"{basis_width(n):.9g} for N = {n}" in text, n
    np.testing.assert_array_equal(BasisFunctions(5, 1.0).centers, [b / 4 for b in range(5)])
    commanded = reference_code()["commanded"]
    rng = np.random.default_rng(20)
    paper = load_task(ROOT / "tasks" / "paper_5_1.toml")
    cases = [(EXAMPLE_TASK, EXAMPLE_WEIGHTS), (paper, rng.normal(0.0, 1.0, paper.n_weights)),
             (task_with(0.02, 125.0), rng.normal(0.0, 1.0, EXAMPLE_TASK.n_weights))]
    for task, weights in cases:
        mine = commanded(list(weights), task.promp.n_basis, task.skill.duration, task.sim.control_rate)
        for name, ref, lib in zip(("q", "qd", "qdd"), mine, commanded_trajectory(task, weights), strict=True):
            ref = np.array(ref)
            assert ref.shape == lib.shape == (task.n_steps, 6), name
            np.testing.assert_allclose(ref, lib, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(lib).max()), err_msg=name)
    # Equal weights hold a joint, with zero velocity.
    held = np.repeat(np.array(paper.skill.start), paper.promp.n_basis)
    q, qd, _ = commanded_trajectory(paper, held)
    np.testing.assert_allclose(q, np.broadcast_to(paper.skill.start, q.shape), atol=1e-12)
    np.testing.assert_allclose(qd, 0.0, atol=1e-9)
    # The example execution's commanded positions are those of the example job's weights.
    (shown,) = [json.loads(b.text)["execution"]["q_commanded"] for b in MESSAGE_BLOCKS
                if json.loads(b.text)["type"] == "result" and json.loads(b.text).get("execution")]
    q = np.array(commanded(list(EXAMPLE_WEIGHTS), 2, EXAMPLE_TASK.skill.duration, EXAMPLE_TASK.sim.control_rate)[0])
    np.testing.assert_allclose(np.array(shown["data"]).reshape(shown["shape"]), q, atol=1e-6)


# 6. A job id is never re-used: the worker replays its stored answer whatever the weights.
def test_a_reused_job_id_replays_the_old_answer(session):
    from skillbus.bus.rollout_messages import Job, Result, TaskBlob
    from skillbus.bus.transport import keys
    from skillbus_worker.jobs import ANSWER_BYTES, ANSWERED_JOBS

    text = section_text("### `job` (")
    assert f"last {ANSWERED_JOBS} job ids (only answers of at most {ANSWER_BYTES // 1024} KiB" in text
    assert "**never re-using a job id**" in text
    assert f"last {ANSWERED_JOBS} answers of at most {ANSWER_BYTES // 1024} KiB" in section_text("## 7. Dispatch")
    task = EXAMPLE_TASK
    blob = encode(TaskBlob(task.digest(), task.source, None))
    served = session.declare_queryable(keys.task(task.digest()), lambda q: q.reply(keys.task(task.digest()), blob))
    sub, inbox = results_of(session, "docjobids")
    try:
        w = lone_worker(session)
        other = EXAMPLE_WEIGHTS + 0.05
        for attempt, weights in ((0, EXAMPLE_WEIGHTS), (0, other), (1, other)):
            w._handle(encode(Job("docjobids", 7, 0, attempt, task.digest(), weights, False)))
        first, again, new = (inbox.get(timeout=30) for _ in range(3))
        assert again == first  # the old answer, bytes for bytes, for other weights
        assert decode(again, Result).attempt == 0
        assert not np.array_equal(decode(new, Result).per_step, decode(first, Result).per_step)
        assert w.duplicates == 1
    finally:
        sub.undeclare()
        served.undeclare()


# 9. How many jobs a worker queues: the same in section 8 and in docs/security.md.
def test_queued_jobs_limit_is_the_workers(session):
    from skillbus.bus.dispatch import DispatchConfig
    from skillbus.bus.rollout_messages import Job, Result
    from skillbus.errors import UsageError
    from skillbus_worker.jobs import MAX_BACKLOG
    from skillbus_worker.worker import WorkerConfig

    limits = " ".join(row(table_rows("## 8. Limits"), "queued jobs")[1].split())
    security = " ".join(row(table_rows("## Limits a service enforces", path=SECURITY), "jobs waiting at a worker")[1]
                        .split())
    for where in (limits, security):
        assert f"while more than {MAX_BACKLOG} others wait behind it" in where, where
        assert f"min({DispatchConfig().max_window}, slots + ceil(rtt / rollout))" in where, where
    assert "beyond its credit" not in SECURITY.read_text()
    assert "(`--slots`, 1 to 16, default 1)" in limits
    assert WorkerConfig(transport=lone_worker(session).cfg.transport).slots == 1
    for slots, fine in ((1, True), (16, True), (0, False), (17, False)):
        if fine:
            WorkerConfig(transport=lone_worker(session).cfg.transport, slots=slots)
        else:
            with pytest.raises(UsageError):
                WorkerConfig(transport=lone_worker(session).cfg.transport, slots=slots)
    # The job taken while more than MAX_BACKLOG others wait is the one refused (no roll-out).
    sub, inbox = results_of(session, "docbacklog")
    try:
        job = encode(Job("docbacklog", 1, 0, 0, "ef" * 32, EXAMPLE_WEIGHTS, False))
        lone_worker(session)._handle(job, backlog=MAX_BACKLOG + 1)
        refused = decode(inbox.get(timeout=10), Result)
        assert not refused.ok
        assert refused.error == f"worker overloaded: {MAX_BACKLOG + 1} jobs waiting, more than {MAX_BACKLOG}"
        lone_worker(session)._handle(job, backlog=MAX_BACKLOG)  # not refused: fails on its unknown task
        assert decode(inbox.get(timeout=10), Result).error.startswith("unknown task efefefefefef")
    finally:
        sub.undeclare()


# 7. Floating-point pinning, and its dependence on import order.
def run_python(code: str, **env: str) -> dict:
    import os
    import subprocess
    import sys

    clean = {k: v for k, v in os.environ.items()
             if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "OPENBLAS_NUM_THREADS",
                          "SKILLBUS_NATIVE_FLOAT")}
    out = subprocess.run([sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


REPORT = ("import json, os; from skillbus.fpenv import describe; print(json.dumps({'pinned': describe()['pinned'], "
          "**{k: os.environ.get(k) for k in ('OPENBLAS_CORETYPE', 'NPY_DISABLE_CPU_FEATURES', "
          "'OPENBLAS_NUM_THREADS')}}))")


def test_floating_point_pinning_is_documented():
    import platform

    from skillbus import fpenv

    rows = table_rows("### Floating point")
    pinned = {cells[0].strip("`"): cells[1].split("`")[1] for cells in rows}
    assert pinned == {"OPENBLAS_CORETYPE": fpenv.BLAS_CORE, "NPY_DISABLE_CPU_FEATURES": fpenv.NUMPY_DISABLED,
                      "OPENBLAS_NUM_THREADS": "1"}
    text = section_text("### Floating point")
    assert "`SKILLBUS_NATIVE_FLOAT=1`" in text and "**numpy was imported before skillbus**" in text
    assert any(line.strip() == "#### Numeric class" for line in doc_lines())
    native = run_python("import skillbus; " + REPORT, SKILLBUS_NATIVE_FLOAT="1")
    assert native == {"pinned": False, "OPENBLAS_CORETYPE": None, "NPY_DISABLE_CPU_FEATURES": None,
                      "OPENBLAS_NUM_THREADS": None}
    late = run_python("import numpy, skillbus; " + REPORT)
    assert late["pinned"] is False  # numpy chose its kernels before skillbus could pin them
    if platform.machine().lower() not in ("x86_64", "amd64") or not {"avx2", "fma"} <= fpenv._cpu_flags():
        pytest.skip("this machine is not x86-64-v3: skillbus leaves it on its own kernels")
    first = run_python("import skillbus, numpy; " + REPORT)
    assert first == {"pinned": True, **pinned}


# 10. How a run id is formed (services/learner/run.py: the base name of the run folder).
def test_run_id_paragraph():
    from skillbus.runs.folder import default_run_dir

    text = section_text("## 1. Transport")
    m = re.search(r"without `--out` the folder is `runs/<task name>_<algorithm>_s<seed>_<UTC time ([^>]+)>`", text)
    assert m, "the run id paragraph of section 1 names the default folder"
    name = default_run_dir(ROOT / "runs", "paper_5_1", "bayes-pi2", 0).name
    prefix, stamp = name[: len("paper_5_1_bayes-pi2_s0_")], name[len("paper_5_1_bayes-pi2_s0_"):]
    assert prefix == "paper_5_1_bayes-pi2_s0_"
    import datetime as dt

    dt.datetime.strptime(stamp, m.group(1))
    example = re.search(r"e\.g\. `(paper_5_1_bayes-pi2_s0_[0-9-]+)`", text).group(1)
    dt.datetime.strptime(example[len(prefix):], m.group(1))
    assert re.fullmatch(schema._ID, example)


def test_run_ids_follow_the_paragraph_and_never_collide():
    import hashlib

    from skillbus_learner.run import run_id_of

    text = section_text("## 1. Transport")
    assert "BLAKE2b digest (4 bytes) of the folder's" in text and "absolute path" in text
    a, b = ROOT / "runs" / "a" / "exp", ROOT / "runs" / "b" / "exp"
    assert run_id_of(a) != run_id_of(b)
    assert run_id_of(a) == "exp-" + hashlib.blake2b(str(a.resolve()).encode(), digest_size=4).hexdigest()
    odd = run_id_of(ROOT / "runs" / ("my run: " + "x" * 200))
    assert re.fullmatch(schema._ID, odd) and odd.startswith("my-run--xxx") and len(odd) == 100 + 9
