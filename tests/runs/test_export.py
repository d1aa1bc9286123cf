"""`skillbus export`: a real run's learned skill as URScript, a ur_rtde script, CSV, ROS 2 YAML
and a ROS 2 bag.

One short run is learned once for the module (the one-shot conditioning, seconds); every
test exports it (or a copy of it, edited the way a broken or too fast run would be) with
the real command and reads the file back: the URScript servoj lines, the ur_rtde script
run with --dry-run in its own process, the CSV rows, the YAML points, the bag's message
(with rosbags, as a ROS 2 tool would read it). The reference is
what the run stored (result.npz's q_commanded, at the task's 125 Hz), or what
skillbus.learn.rollout.commanded_trajectory gives for stored weights.
"""

from __future__ import annotations

import ast
import csv
import importlib.util
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillbus.cli import build_parser, main
from skillbus.robot.model import JOINT_NAMES
from skillbus.runs.export.command import render
from skillbus.runs.export.limits import check_trajectory, limit_violations
from skillbus.runs.export.options import FORMATS, ExportError, ExportOptions
from skillbus.runs.export.render_ros2 import BAG_TIME_NS, joint_trajectory_points, ros2_message
from skillbus.runs.export.render_ur_rtde import DATA_BEGIN, DATA_END, fill_program, program_text
from skillbus.runs.export.skill import load_trajectory
from skillbus.runs.folder import read_run
from skillbus.task.spec import load_task

ROOT = Path(__file__).resolve().parents[2]
RATE = 125.0
ATOL = 6e-9  # the written values are rounded to 1e-8 rad


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", "tasks/paper_5_1.toml", "--algorithm", "conditioning",
         "--out", str(out), "--no-progress", "--no-rerun"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def cb3_run_dir(tmp_path_factory) -> Path:
    """The same skill learned on the realistic CB3 profile (servoj at lookahead 0.03 s, gain 2000)."""
    out = tmp_path_factory.mktemp("export_cb3") / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", "tasks/paper_5_1.toml", "--profile", "ur5-cb3",
         "--algorithm", "conditioning", "--out", str(out), "--no-progress", "--no-rerun"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def stored(run_dir):
    meta, arrays = read_run(run_dir)
    return meta, arrays


def export_cli(*argv: str) -> int:
    return main(["export", *argv])


def copy_run(run_dir: Path, dest: Path, meta_changes: dict | None = None, **arrays) -> Path:
    """A copy of the run folder with some result.npz arrays or run.json keys replaced."""
    shutil.copytree(run_dir, dest)
    if arrays:
        with np.load(dest / "result.npz") as data:
            content = {k: data[k] for k in data.files}
        content.update(arrays)
        np.savez(dest / "result.npz", **content)
    if meta_changes:
        meta = json.loads((dest / "run.json").read_text())
        meta.update(meta_changes)
        (dest / "run.json").write_text(json.dumps(meta))
    return dest


def with_weights(run_dir: Path, dest: Path, weights: np.ndarray) -> Path:
    """A copy whose final policy is ``weights``, its q_commanded recomputed as the learner does."""
    from skillbus.learn.rollout import commanded_trajectory

    task = load_task(run_dir / "task.toml")
    q, _, _ = commanded_trajectory(task, weights)
    return copy_run(run_dir, dest, weights=weights, q_commanded=q)


def parse_servo_lines(lines: list[str], name: str) -> list[tuple]:
    """The argument tuples of every ``name(...)`` line (servoj in URScript, servoJ in the dry run)."""
    return [ast.literal_eval(line.strip()[len(name):]) for line in lines if line.strip().startswith(name + "(")]


def read_tree(path: Path) -> dict[str, bytes]:
    """A file's bytes, or every file of a folder by its relative path (a ros2 bag)."""
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def read_ros2_bag(bag: Path) -> tuple[list, list]:
    """The bag's connections and its (connection, timestamp, message) triples, read with
    rosbags' rosbag2 Reader and deserialized with the ROS 2 Humble typestore."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with Reader(bag) as reader:
        connections = list(reader.connections)
        messages = [(c, t, typestore.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    return connections, messages


def parse_ros2_yaml(text: str) -> dict:
    """The YAML export's subset, without PyYAML: comments, joint_names, one flow mapping per point."""
    doc: dict = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        if line.startswith("joint_names: ["):
            doc["joint_names"] = [s.strip() for s in line[len("joint_names: ["):-1].split(",")]
        elif line == "points:":
            doc["points"] = []
        elif line.startswith("- {"):
            doc["points"].append(json.loads(re.sub(r"(\w+):", r'"\1":', line[2:])))
        else:
            raise AssertionError(f"unexpected YAML line {line!r}")
    return doc


# ------------------------------------------------------------------- URScript
def test_urscript_moves_to_the_start_then_streams_every_sample(run_dir, stored, tmp_path, capsys):
    _, arrays = stored
    out = tmp_path / "skill.script"
    assert export_cli(str(run_dir), "--format", "urscript", "--out", str(out)) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    text = out.read_text()
    lines = text.splitlines()
    q_ref = arrays["q_commanded"]

    body = [line for line in lines if not line.startswith("#")]
    assert body[0] == "def skillbus_paper_5_1():" and body[-1] == "end"
    moves = [line.strip() for line in body if line.strip().startswith("movej(")]
    assert len(moves) == 1
    m = re.fullmatch(r"movej\((\[.*\]), a=([0-9.]+), v=([0-9.]+)\)", moves[0])
    assert m, moves[0]
    np.testing.assert_allclose(ast.literal_eval(m.group(1)), q_ref[0], rtol=0, atol=ATOL)
    assert float(m.group(2)) == pytest.approx(0.1 * 40.0)
    assert float(m.group(3)) == pytest.approx(0.1 * math.pi, abs=1e-8)

    servo = parse_servo_lines(body, "servoj")
    assert len(servo) == len(q_ref) == 376
    np.testing.assert_allclose(np.array([s[0] for s in servo]), q_ref, rtol=0, atol=ATOL)
    assert {s[1:] for s in servo} == {(0, 0, 0.008, 0.1, 300)}  # servoj(q, 0, 0, t, lookahead_time, gain)
    # The stream's times: sample k is sent at k * t, the last at the skill's duration.
    assert (len(servo) - 1) * servo[0][3] == pytest.approx(float(arrays["t"][-1]))
    order = [i for i, line in enumerate(body) if line.strip().startswith(("movej(", "servoj(", "stopj("))]
    kinds = [body[i].strip().split("(")[0] for i in order]
    assert kinds == ["movej"] + ["servoj"] * 376 + ["stopj"]
    assert "get_steptime()" in text and "halt" in text  # refuses a controller whose step t is not a multiple of


def test_urscript_at_500_hz_is_resampled_by_the_promp(run_dir, stored, tmp_path):
    _, arrays = stored
    out = tmp_path / "skill_e.script"
    assert export_cli(str(run_dir), "--format", "urscript", "--out", str(out), "--rate", "500",
                      "--lookahead", "0.03", "--gain", "1200", "--speed-fraction", "0.2") == 0
    servo = parse_servo_lines(out.read_text().splitlines(), "servoj")
    q = np.array([s[0] for s in servo])
    assert len(servo) == 1501 and {s[1:] for s in servo} == {(0, 0, 0.002, 0.03, 1200)}
    q_ref = arrays["q_commanded"]
    # Every 4th sample is a 125 Hz control time: the ProMP there is the stored command.
    np.testing.assert_allclose(q[::4], q_ref, rtol=0, atol=ATOL)
    # Between them the ProMP's own values, close to (not equal to) a linear interpolation.
    t_ref = np.arange(len(q_ref)) / RATE
    t = np.arange(len(q)) / 500.0
    linear = np.column_stack([np.interp(t, t_ref, q_ref[:, j]) for j in range(6)])
    gap = np.abs(q - linear).max()
    assert 1e-8 < gap < 1e-4
    assert re.search(r"movej\(.*a=8\.0, v=0\.62831853\)", out.read_text())


# --------------------------------------------------------------------- ur_rtde
def test_ur_rtde_script_dry_run_prints_what_it_would_send(run_dir, stored, tmp_path):
    _, arrays = stored
    out = tmp_path / "skill.py"
    assert export_cli(str(run_dir), "--format", "ur-rtde", "--out", str(out)) == 0
    assert out.stat().st_mode & 0o111  # executable
    imports = {line.split()[1] for line in out.read_text().splitlines() if line.startswith("import ")}
    assert imports == {"argparse", "os", "sys", "time"}  # stdlib only: ur_rtde is imported to move the robot, not before
    # -I: isolated from PYTHONPATH and the user's site-packages; run from an empty folder.
    proc = subprocess.run([sys.executable, "-I", str(out), "--dry-run"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[-1] == "dry run: nothing was sent"
    assert any(line.startswith("limits: ok (376 samples") for line in lines)
    assert lines.index("stopScript()") == lines.index("servoStop(10.0)") + 1

    moves = parse_servo_lines(lines, "moveJ")
    assert len(moves) == 1
    np.testing.assert_allclose(moves[0][0], arrays["q_commanded"][0], rtol=0, atol=ATOL)
    assert moves[0][1:] == pytest.approx((0.1 * math.pi, 4.0))
    servo = parse_servo_lines(lines, "servoJ")
    assert len(servo) == 376
    np.testing.assert_allclose(np.array([s[0] for s in servo]), arrays["q_commanded"], rtol=0, atol=ATOL)
    assert {s[1:] for s in servo} == {(0.0, 0.0, 0.008, 0.1, 300.0)}
    assert lines.index(next(x for x in lines if x.startswith("moveJ("))) < lines.index(
        next(x for x in lines if x.startswith("servoJ(")))


def test_ur_rtde_script_checks_its_trajectory_itself(run_dir, tmp_path):
    out = tmp_path / "skill.py"
    assert export_cli(str(run_dir), "--format", "ur-rtde", "--out", str(out)) == 0
    lines = out.read_text().splitlines()
    first = lines.index("TRAJECTORY = (") + 1
    row = list(ast.literal_eval(lines[first + 200].strip().rstrip(",")))
    row[2] += 0.1  # a 0.1 rad jump of the elbow at sample 200: 12.5 rad/s at 125 Hz
    lines[first + 200] = "    (" + ", ".join(f"{v:.8f}" for v in row) + "),"
    out.write_text("\n".join(lines) + "\n")
    proc = subprocess.run([sys.executable, "-I", str(out), "--dry-run"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    # The same checks as the exporter's, earliest first: the jump's acceleration, then its speed.
    m = re.fullmatch(r"refusing to run: elbow_joint acceleration ([0-9.]+) rad/s\^2 at t = 1\.592 s, "
                     r"limit 40 rad/s\^2; elbow_joint speed ([0-9.]+) rad/s at t = 1\.600 s, limit 3\.1416 rad/s\n",
                     proc.stderr)
    assert m, proc.stderr
    assert float(m.group(1)) > 1000 and 11 < float(m.group(2)) < 13
    assert "servoJ(" not in proc.stdout


def _data_names(text: str) -> list[str]:
    """The names assigned between the program's data markers, in order."""
    lines = text.splitlines()
    block = lines[lines.index(DATA_BEGIN) + 1:lines.index(DATA_END)]
    return [line.split(" = ")[0] for line in block if re.match(r"[A-Z_]+ = ", line)]


def test_ur_rtde_script_is_the_program_with_the_skill_filled_in(run_dir, tmp_path):
    """The program in the package runs as it stands (placeholder data); an export is that
    file with its docstring's run paragraph and its data block filled in, nothing else."""
    program = program_text()
    assert program == (ROOT / "shared/skillbus/runs/export/ur_rtde_program.py").read_text()
    proc = subprocess.run([sys.executable, "-I", "-", "--dry-run"], input=program, cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "dry run: nothing was sent"
    assert len(parse_servo_lines(proc.stdout.splitlines(), "servoJ")) == 3

    out = tmp_path / "skill.py"
    assert export_cli(str(run_dir), "--format", "ur-rtde", "--out", str(out)) == 0
    script = out.read_text()
    assert _data_names(script) == _data_names(program)  # the placeholder names what an export writes
    body = program[program.index(DATA_END):]
    assert script.endswith(body)  # the code after the data block, as it is
    usage = program[program.index("\n\n    python3 THIS_FILE --dry-run"):program.index(DATA_BEGIN)]
    assert script.count(usage) == 1  # the docstring's usage lines and the imports, as they are
    with pytest.raises(RuntimeError, match="not one data block"):
        fill_program(program.replace(DATA_END, ""), "doc", "DATA = 1")


def test_ur_rtde_script_without_ur_rtde_does_not_start(run_dir, tmp_path):
    out = tmp_path / "skill.py"
    assert export_cli(str(run_dir), "--format", "ur-rtde", "--out", str(out)) == 0
    # -S: no site-packages, so no ur_rtde (the test extra installs it): a robot PC without it.
    proc = subprocess.run([sys.executable, "-I", "-S", str(out), "--robot-ip", "127.0.0.1"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "ur_rtde is not installed" in proc.stderr
    proc = subprocess.run([sys.executable, "-I", str(out)], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--robot-ip is required unless --dry-run" in proc.stderr


# ------------------------------------------------------------------------- CSV
def test_csv_reads_back_as_the_commanded_trajectory(run_dir, stored, tmp_path):
    _, arrays = stored
    out = tmp_path / "skill.csv"
    assert export_cli(str(run_dir), "--format", "csv", "--out", str(out)) == 0
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["time", *JOINT_NAMES]
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (376, 7)
    np.testing.assert_allclose(data[:, 0], arrays["t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(data[:, 1:], arrays["q_commanded"], rtol=0, atol=ATOL)


def test_csv_rate_and_time_scale(run_dir, stored, tmp_path):
    _, arrays = stored
    out = tmp_path / "slow.csv"
    assert export_cli(str(run_dir), "--format", "csv", "--out", str(out), "--rate", "250", "--time-scale", "2") == 0
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    # 2x slower at 250 Hz: 6 s, and every 4th row (t = 4k / 250 = 2 * k / 125) is the
    # stored command at k / 125: the same path, played slower.
    assert data.shape == (1501, 7)
    np.testing.assert_allclose(data[:, 0], np.arange(1501) / 250.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(data[::4, 1:], arrays["q_commanded"], rtol=0, atol=ATOL)
    speed = np.abs(np.diff(data[:, 1:], axis=0)).max() * 250.0
    original = np.abs(np.diff(arrays["q_commanded"], axis=0)).max() * RATE
    assert speed == pytest.approx(original / 2, rel=0.02)


# ------------------------------------------------------------------- ROS 2 YAML
def test_ros2_yaml_reads_back_as_a_joint_trajectory(run_dir, stored, tmp_path):
    _, arrays = stored
    out = tmp_path / "skill.yaml"
    assert export_cli(str(run_dir), "--format", "ros2-yaml", "--out", str(out), "--speed-fraction", "0.3") == 0
    text = out.read_text()
    doc = parse_ros2_yaml(text)
    if importlib.util.find_spec("yaml") is not None:  # PyYAML is not a dependency; when it is here, agree with it
        import yaml

        assert yaml.safe_load(text) == doc
    assert doc["joint_names"] == list(JOINT_NAMES)
    points = doc["points"]
    assert len(points) == 376
    q = np.array([p["positions"] for p in points])
    qd = np.array([p["velocities"] for p in points])
    np.testing.assert_allclose(q, arrays["q_commanded"], rtol=0, atol=ATOL)
    # The first pose is reached from wherever the arm is in 1.5 * pi / (0.3 * pi) = 5 s,
    # at rest; the skill follows at its own times and ends at rest.
    approach = 1.5 / 0.3
    times = np.array([p["time_from_start"]["sec"] + p["time_from_start"]["nanosec"] * 1e-9 for p in points])
    np.testing.assert_allclose(times, approach + np.arange(376) / RATE, rtol=0, atol=1e-9)
    assert all(0 <= p["time_from_start"]["nanosec"] < 1_000_000_000 for p in points)
    assert np.all(np.diff(times) > 0)
    assert not qd[0].any() and not qd[-1].any()
    # The velocities are the ProMP's analytic ones: close to central differences of the command.
    central = (arrays["q_commanded"][2:] - arrays["q_commanded"][:-2]) * RATE / 2
    np.testing.assert_allclose(qd[1:-1], central, rtol=0, atol=2e-3)
    assert np.abs(qd[1:-1]).max() > 0.1


# ------------------------------------------------------------------- ROS 2 bag
def test_ros2_bag_holds_the_joint_trajectory_of_ros2_yaml(run_dir, stored, tmp_path, capsys):
    from ruamel.yaml import YAML

    _, arrays = stored
    bag = tmp_path / "skill_bag"
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(bag), "--speed-fraction", "0.3") == 0
    out = capsys.readouterr().out
    assert f"wrote {bag} (ros2: 376 points at 125 Hz, 3.000 s, final policy of run; rosbag2 (MCAP)" in out
    assert f"ros2 bag play {bag}" in out
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "skill_bag.mcap"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["skill_bag"]  # no temporary folder left

    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == "mcap"
    assert info["message_count"] == 1
    assert info["relative_file_paths"] == ["skill_bag.mcap"]
    assert info["starting_time"]["nanoseconds_since_epoch"] == BAG_TIME_NS
    # Version 8: the QoS profiles are a string (Humble's rosbag2 cannot read version 9's list).
    assert info["version"] == 8
    (topic,) = info["topics_with_message_count"]
    assert topic["message_count"] == 1
    assert topic["topic_metadata"]["name"] == "/scaled_joint_trajectory_controller/joint_trajectory"
    assert topic["topic_metadata"]["type"] == "trajectory_msgs/msg/JointTrajectory"
    assert topic["topic_metadata"]["serialization_format"] == "cdr"
    assert isinstance(topic["topic_metadata"]["offered_qos_profiles"], str)

    connections, messages = read_ros2_bag(bag)
    assert [(c.topic, c.msgtype) for c in connections] == [
        ("/scaled_joint_trajectory_controller/joint_trajectory", "trajectory_msgs/msg/JointTrajectory")]
    assert "trajectory_msgs/JointTrajectoryPoint[] points" in connections[0].msgdef.data  # the definition is in
    (_, timestamp, msg), = messages
    assert timestamp == BAG_TIME_NS
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (0, 0, "")
    assert msg.joint_names == list(JOINT_NAMES)
    points = msg.points
    assert len(points) == 376
    q = np.array([p.positions for p in points])
    qd = np.array([p.velocities for p in points])
    np.testing.assert_allclose(q, arrays["q_commanded"], rtol=0, atol=ATOL)
    # The first pose is reached in 1.5 * pi / (0.3 * pi) = 5 s, at rest; the skill follows
    # at its own times and ends at rest, with the ProMP's velocities in between.
    times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in points])
    np.testing.assert_allclose(times, 1.5 / 0.3 + np.arange(376) / RATE, rtol=0, atol=1e-9)
    assert all(0 <= p.time_from_start.nanosec < 1_000_000_000 for p in points)
    assert not qd[0].any() and not qd[-1].any()
    central = (arrays["q_commanded"][2:] - arrays["q_commanded"][:-2]) * RATE / 2
    np.testing.assert_allclose(qd[1:-1], central, rtol=0, atol=2e-3)
    assert np.abs(qd[1:-1]).max() > 0.1
    assert all(p.accelerations.size == 0 and p.effort.size == 0 for p in points)

    # The message of ros2-yaml with the same options, value for value.
    yaml_out = tmp_path / "skill.yaml"
    assert export_cli(str(run_dir), "--format", "ros2-yaml", "--out", str(yaml_out), "--speed-fraction", "0.3") == 0
    doc = parse_ros2_yaml(yaml_out.read_text())
    assert doc["joint_names"] == msg.joint_names
    assert np.array_equal(q, np.array([p["positions"] for p in doc["points"]]))
    assert np.array_equal(qd, np.array([p["velocities"] for p in doc["points"]]))
    assert [(p.time_from_start.sec, p.time_from_start.nanosec) for p in points] == [
        (p["time_from_start"]["sec"], p["time_from_start"]["nanosec"]) for p in doc["points"]]


def test_ros2_bag_rate_and_time_scale(run_dir, stored, tmp_path):
    _, arrays = stored
    bag = tmp_path / "slow_bag"
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(bag), "--rate", "250", "--time-scale", "2") == 0
    (_, _, msg), = read_ros2_bag(bag)[1]
    q = np.array([p.positions for p in msg.points])
    assert q.shape == (1501, 6)
    np.testing.assert_allclose(q[::4], arrays["q_commanded"], rtol=0, atol=ATOL)  # the same path, 2x slower
    ns = np.array([p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in msg.points])
    np.testing.assert_array_equal(ns, 15 * 10**9 + np.arange(1501) * 4_000_000)  # approach 15 s, every 4 ms


def test_ros2_bag_is_the_same_bytes_for_the_same_run(run_dir, tmp_path):
    a, b = tmp_path / "a" / "skill_bag", tmp_path / "b" / "skill_bag"
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(a)) == 0
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(b)) == 0
    mcap = (a / "skill_bag.mcap").read_bytes()
    assert mcap.startswith(b"\x89MCAP0\r\n") and len(mcap) > 376 * 6 * 2 * 8  # the points are in it
    assert mcap == (b / "skill_bag.mcap").read_bytes()
    assert (a / "metadata.yaml").read_bytes() == (b / "metadata.yaml").read_bytes()
    # Other options make another message: the comparison above sees the content.
    c = tmp_path / "c" / "skill_bag"
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(c), "--speed-fraction", "0.2") == 0
    assert (c / "skill_bag.mcap").read_bytes() != mcap


def test_ros2_bag_folder_must_be_new_or_empty(run_dir, stored, tmp_path, capsys):
    full = tmp_path / "full"
    full.mkdir()
    (full / "notes.txt").write_text("mine\n")
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(full)) == 2
    assert f"--out {full} is a folder that is not empty" in capsys.readouterr().err
    assert [p.name for p in full.iterdir()] == ["notes.txt"] and (full / "notes.txt").read_text() == "mine\n"

    a_file = tmp_path / "skill.bag"
    a_file.write_text("not a bag\n")
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(a_file)) == 2
    assert f"--out {a_file} is a file, expected the rosbag2 folder" in capsys.readouterr().err
    assert a_file.read_text() == "not a bag\n"

    # A refused trajectory leaves an empty folder empty; a good one is written into it.
    _, arrays = stored
    weights = arrays["weights"].copy()
    weights[2 * 31 + 15] += 0.8
    fast = with_weights(run_dir, tmp_path / "fast", weights)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert export_cli(str(fast), "--format", "ros2", "--out", str(empty)) == 2
    assert "refusing to export" in capsys.readouterr().err
    assert empty.is_dir() and not any(empty.iterdir())
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(empty)) == 0
    assert sorted(p.name for p in empty.iterdir()) == ["empty.mcap", "metadata.yaml"]
    assert len(read_ros2_bag(empty)[1]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "fast", "full", "skill.bag"]  # nothing left over
    # Exported again onto the bag: refused, the bag kept.
    before = read_tree(empty)
    assert export_cli(str(run_dir), "--format", "ros2", "--out", str(empty)) == 2
    assert "is a folder that is not empty" in capsys.readouterr().err
    assert read_tree(empty) == before


# ------------------------------------------------------------------ --best policy
def test_best_exports_the_best_weights(run_dir, stored, tmp_path):
    from skillbus.learn.rollout import commanded_trajectory

    _, arrays = stored
    best = arrays["best_weights"].copy()
    best[5 * 31:] += 0.01  # wrist_3 shifted by 10 mrad: a best policy unlike the final one
    run = copy_run(run_dir, tmp_path / "run", best_weights=best)
    task = load_task(run / "task.toml")
    q_best, _, _ = commanded_trajectory(task, best)
    assert export_cli(str(run), "--format", "csv", "--out", str(tmp_path / "best.csv"), "--best") == 0
    assert export_cli(str(run), "--format", "csv", "--out", str(tmp_path / "final.csv")) == 0
    np.testing.assert_allclose(np.loadtxt(tmp_path / "best.csv", delimiter=",", skiprows=1)[:, 1:], q_best,
                               rtol=0, atol=ATOL)
    np.testing.assert_allclose(np.loadtxt(tmp_path / "final.csv", delimiter=",", skiprows=1)[:, 1:],
                               arrays["q_commanded"], rtol=0, atol=ATOL)
    out = tmp_path / "best.script"
    assert export_cli(str(run), "--format", "urscript", "--out", str(out), "--best") == 0
    assert "best policy (update 1" in out.read_text()


# ------------------------------------------------------------------- refusals
@pytest.mark.parametrize("fmt", FORMATS)
def test_a_too_fast_trajectory_is_refused(run_dir, stored, tmp_path, capsys, fmt):
    _, arrays = stored
    weights = arrays["weights"].copy()
    weights[2 * 31 + 15] += 0.8  # a bump of the elbow's middle basis: 3.7 rad/s around t = 1.4 s
    run = with_weights(run_dir, tmp_path / "fast", weights)
    out = tmp_path / "out" / "skill"
    assert export_cli(str(run), "--format", fmt, "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"skillbus export: error: refusing to export {run} (final policy at 125 Hz): ")
    speed = re.search(r"elbow_joint speed ([0-9.]+) rad/s at t = ([0-9.]+) s, limit 3.1416 rad/s", err)
    assert speed, err
    assert float(speed.group(1)) > math.pi and 1.3 < float(speed.group(2)) < 1.6
    assert re.search(r"elbow_joint acceleration [0-9.]+ rad/s\^2 at t = [0-9.]+ s, limit 40 rad/s\^2", err)
    assert "--time-scale" in err
    assert not out.exists() and not out.parent.exists()  # nothing written, not even the folder


def test_starting_from_rest_counts_and_depends_on_the_rate(run_dir, stored, tmp_path, capsys):
    _, arrays = stored
    weights = arrays["weights"].copy()
    weights[:31] += np.linspace(0.0, 0.3, 31)  # the shoulder pan already moving ~0.09 rad/s at t = 0
    run = with_weights(run_dir, tmp_path / "ramp", weights)
    assert export_cli(str(run), "--format", "urscript", "--out", str(tmp_path / "a.script")) == 0
    capsys.readouterr()
    # From rest to that speed in one 2 ms step is ~43 rad/s^2: refused at 500 Hz (11 at 125 Hz).
    assert export_cli(str(run), "--format", "urscript", "--out", str(tmp_path / "b.script"), "--rate", "500") == 2
    err = capsys.readouterr().err
    m = re.search(r"shoulder_pan_joint acceleration ([0-9.]+) rad/s\^2 at t = 0\.000 s, limit 40 rad/s\^2", err)
    assert m and float(m.group(1)) > 40, err
    assert "speed" not in err.split("refusing to export")[1].split("; a skill")[0]
    assert not (tmp_path / "b.script").exists()
    # Played 4x slower it starts at a quarter of the speed: within the limit at 500 Hz.
    assert export_cli(str(run), "--format", "urscript", "--out", str(tmp_path / "c.script"), "--rate", "500",
                      "--time-scale", "4") == 0


def test_a_position_outside_the_joint_limits_is_refused(run_dir, stored, tmp_path, capsys):
    _, arrays = stored
    weights = arrays["weights"].copy()
    weights[2 * 31:3 * 31] += 2.0  # the whole elbow trajectory 2 rad higher: 3.6 rad at the start
    run = with_weights(run_dir, tmp_path / "far", weights)
    assert export_cli(str(run), "--format", "csv", "--out", str(tmp_path / "x.csv")) == 2
    err = capsys.readouterr().err
    assert "elbow_joint position 3.6 rad at t = 0.000 s, limit +3.1416 rad" in err
    assert "speed" not in err and not (tmp_path / "x.csv").exists()


def test_an_unfinished_run_is_refused(run_dir, tmp_path, capsys):
    running = copy_run(run_dir, tmp_path / "running", meta_changes={"status": "running"})
    assert export_cli(str(running), "--format", "csv", "--out", str(tmp_path / "a.csv")) == 2
    assert f"{running} has not finished (status 'running')" in capsys.readouterr().err
    failed = copy_run(run_dir, tmp_path / "failed", meta_changes={"status": "failed", "error": "KeyboardInterrupt: "})
    assert export_cli(str(failed), "--format", "urscript", "--out", str(tmp_path / "b.script")) == 2
    assert "has not finished (status 'failed': KeyboardInterrupt: )" in capsys.readouterr().err
    assert export_cli(str(tmp_path), "--format", "csv", "--out", str(tmp_path / "c.csv")) == 2
    assert "is not a run folder (no run.json)" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in ("a.csv", "b.script", "c.csv"))


def test_a_run_that_does_not_hold_together_is_refused(run_dir, stored, tmp_path, capsys):
    _, arrays = stored
    weights = arrays["weights"].copy()
    weights[7] += 0.01
    edited = copy_run(run_dir, tmp_path / "edited", weights=weights)  # q_commanded left as it was
    assert export_cli(str(edited), "--format", "csv", "--out", str(tmp_path / "a.csv")) == 2
    assert "the final weights do not give the stored q_commanded" in capsys.readouterr().err

    stop = {"reason": "floor contact", "step": 100, "time": 0.8, "joint": "", "value": 0.0, "limit": 0.0,
            "detail": "wrist_1_link"}
    meta = json.loads((run_dir / "run.json").read_text())
    final = {**meta["final"], "protective_stop": stop}
    stopped = copy_run(run_dir, tmp_path / "stopped", meta_changes={"final": final})
    assert export_cli(str(stopped), "--format", "urscript", "--out", str(tmp_path / "b.script")) == 2
    err = capsys.readouterr().err
    assert "ended in a protective stop in simulation (floor contact: wrist_1_link at 0.800 s)" in err

    broken = copy_run(run_dir, tmp_path / "broken")
    (broken / "result.npz").write_bytes((broken / "result.npz").read_bytes()[:1000])  # cut short
    assert export_cli(str(broken), "--format", "csv", "--out", str(tmp_path / "d.csv")) == 2
    assert "result.npz cannot be read" in capsys.readouterr().err

    task_edited = copy_run(run_dir, tmp_path / "task_edited")
    toml = task_edited / "task.toml"
    toml.write_text(toml.read_text().replace("duration = 3.0", "duration = 3.5"))
    assert export_cli(str(task_edited), "--format", "csv", "--out", str(tmp_path / "c.csv")) == 2
    assert "task.toml does not match the run's task digest" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--format", "urscript", "--lookahead", "0.01"], "--lookahead is 0.01 s, expected servoj's range [0.03, 0.2] s"),
    (["--format", "urscript", "--lookahead", "0.25"], "--lookahead is 0.25 s"),
    (["--format", "ur-rtde", "--gain", "50"], "--gain is 50.0, expected servoj's range [100, 2000]"),
    (["--format", "ur-rtde", "--gain", "2500"], "--gain is 2500.0"),
    (["--format", "urscript", "--speed-fraction", "0"], "--speed-fraction is 0.0, expected a fraction in (0, 0.5]"),
    (["--format", "urscript", "--speed-fraction", "0.8"], "--speed-fraction is 0.8"),
    (["--format", "urscript", "--rate", "300"],
     "--rate is 300 Hz, expected a servoj rate whose period is a whole number of 2 ms controller steps"),
    (["--format", "ur-rtde", "--rate", "1000"], "--rate is 1000 Hz, expected a servoj rate"),
    (["--format", "urscript", "--rate", "25"], "--rate is 25 Hz, expected a servoj rate"),
    (["--format", "csv", "--rate", "0"], "--rate is 0.0, expected a positive rate in Hz"),
    (["--format", "csv", "--rate", "nan"], "--rate is nan, expected a positive rate in Hz"),
    (["--format", "ros2-yaml", "--rate", "5000"], "--rate is 5000 Hz, expected a sample rate in [1, 1000] Hz"),
    (["--format", "ros2", "--rate", "0.5"], "--rate is 0.5 Hz, expected a sample rate in [1, 1000] Hz"),
    (["--format", "ros2", "--speed-fraction", "0.6"], "--speed-fraction is 0.6"),
    (["--format", "csv", "--time-scale", "0.5"], "--time-scale is 0.5, expected a factor in [1, 10]"),
    (["--format", "csv", "--time-scale", "11"], "--time-scale is 11.0"),
])
def test_bad_options_are_refused(run_dir, tmp_path, capsys, argv, message):
    out = tmp_path / "skill.out"
    assert export_cli(str(run_dir), *argv, "--out", str(out)) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_bad_format_and_missing_options_are_usage_errors(run_dir, tmp_path, capsys):
    for argv in (["--format", "gcode", "--out", str(tmp_path / "a")], ["--format", "csv"]):
        with pytest.raises(SystemExit) as exc:
            export_cli(str(run_dir), *argv)
        assert exc.value.code == 2
    assert "invalid choice: 'gcode'" in capsys.readouterr().err
    with pytest.raises(ExportError, match="--format is 'gcode'"):
        ExportOptions(format="gcode")
    # The command line offers exactly the module's formats.
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    fmt = next(a for a in sub.choices["export"]._actions if a.dest == "format")
    assert tuple(fmt.choices) == FORMATS


def test_writes_are_atomic_and_a_refusal_keeps_the_old_file(run_dir, stored, tmp_path, capsys):
    _, arrays = stored
    out = tmp_path / "skill.csv"
    out.write_text("the previous export\n")
    weights = arrays["weights"].copy()
    weights[2 * 31 + 15] += 0.8
    fast = with_weights(run_dir, tmp_path / "fast", weights)
    assert export_cli(str(fast), "--format", "csv", "--out", str(out)) == 2
    assert out.read_text() == "the previous export\n"
    assert export_cli(str(run_dir), "--format", "csv", "--out", str(out)) == 0
    assert out.read_text().startswith("time,shoulder_pan_joint,")
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["skill.csv"]  # no temporary file left
    assert export_cli(str(run_dir), "--format", "csv", "--out", str(tmp_path)) == 2
    assert "is a folder, expected a file path" in capsys.readouterr().err


def test_the_same_run_and_options_give_the_same_bytes(run_dir, tmp_path):
    for fmt in FORMATS:
        # In two folders under the same name: a ros2 bag's .mcap is named after its folder.
        a, b = tmp_path / "a" / f"skill.{fmt}", tmp_path / "b" / f"skill.{fmt}"
        assert export_cli(str(run_dir), "--format", fmt, "--out", str(a)) == 0
        assert export_cli(str(run_dir), "--format", fmt, "--out", str(b)) == 0
        content = read_tree(a)
        assert content and all(content.values())
        assert content == read_tree(b)


def test_library_api(run_dir, stored):
    _, arrays = stored
    traj = load_trajectory(run_dir, rate=RATE)
    assert traj.n_samples == 376 and traj.policy == "final" and traj.task == "paper_5_1"
    np.testing.assert_allclose(traj.q, arrays["q_commanded"], rtol=0, atol=ATOL)
    check_trajectory(traj)  # within the limits: no exception
    ros2 = ExportOptions(format="ros2")
    with pytest.raises(ExportError, match="writes a rosbag2 folder, not text"):
        render(traj, ros2)
    points = joint_trajectory_points(traj, ros2)  # what ros2-yaml writes and the ros2 bag holds
    assert len(points) == 376 and points.sec_nanosec(0) == (15, 0) and points.sec_nanosec(375) == (18, 0)
    msg = ros2_message(traj, ros2)
    assert msg.__msgtype__ == "trajectory_msgs/msg/JointTrajectory" and len(msg.points) == 376
    np.testing.assert_array_equal(msg.points[200].positions, points.positions[200].astype(float))
    t = np.arange(3) / RATE
    q = np.zeros((3, 6))
    q[1, 4] = 0.03  # 3.75 rad/s, and 1875 rad/s^2 from rest
    problems = limit_violations(t, q, RATE)
    assert [p.kind for p in problems] == ["acceleration", "speed"]
    expected = "wrist_2_joint speed 3.75 rad/s at t = 0.008 s, limit 3.1416 rad/s (2 samples over)"
    assert problems[1].describe() == expected
    assert problems[0].joint == "wrist_2_joint" and problems[0].time == 0.0 and problems[0].count == 3


def test_servo_settings_unlike_the_simulated_ones_are_reported(run_dir, cb3_run_dir, tmp_path, capsys):
    out = tmp_path / "skill.script"
    # Left out, the servoj settings are the ones the run's profile simulated: no warning.
    assert export_cli(str(cb3_run_dir), "--format", "urscript", "--out", str(out)) == 0
    assert "warning" not in capsys.readouterr().err
    assert "(lookahead_time 0.03 s, gain 2000)" in out.read_text()
    assert "profile ur5-cb3" in out.read_text().splitlines()[0]
    # Other settings given: the export says the arm will follow it differently.
    assert export_cli(str(cb3_run_dir), "--format", "urscript", "--out", str(out), "--lookahead", "0.1",
                      "--gain", "300") == 0
    err = capsys.readouterr().err
    assert ("the run was learned on profile ur5-cb3, which streams servoj at 125 Hz with lookahead_time 0.03 s and "
            "gain 2000; this export uses 125 Hz, 0.1 s and 300") in err
    assert "--rate 125 --lookahead 0.03 --gain 2000 match it" in err
    # The file formats carry no servoj settings; the ideal run is told it simulated none of this.
    assert export_cli(str(cb3_run_dir), "--format", "csv", "--out", str(tmp_path / "a.csv")) == 0
    assert "warning" not in capsys.readouterr().err
    assert export_cli(str(run_dir), "--format", "csv", "--out", str(tmp_path / "b.csv")) == 0
    assert "learned on the 'ideal' profile" in capsys.readouterr().err
