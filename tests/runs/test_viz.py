"""Rerun recordings: written by real runs, read back with Rerun's own reader and CLI."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb
import rerun.urdf as rru
from scipy.spatial.transform import Rotation

from skillbus.robot.model import JOINT_NAMES, resolved_urdf
from skillbus.runs.viz import ROBOT_FRAME, blueprint, joint_transforms

from ..conftest import ROOT, free_port

TASK = ROOT / "tasks" / "paper_5_1.toml"
RERUN = Path(sys.executable).with_name("rerun")
pytestmark = pytest.mark.slow


def learn(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", str(TASK), "--updates", "3", "--seed", "4",
         "--out", str(out), "--no-progress", *extra],
        capture_output=True, text=True, timeout=300,
    )


def read_back(path: Path) -> tuple[Counter, dict[str, set], list]:
    reader = rr.chunk.RrdReader(path)
    rows: Counter = Counter()
    timelines: dict[str, set] = {}
    for chunk in reader.stream():
        rows[chunk.entity_path] += chunk.num_rows
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, timelines, reader.recordings()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("viz")
    logged, plain = root / "logged", root / "plain"
    for out, extra in ((logged, ()), (plain, ("--no-rerun",))):
        done = learn(out, *extra)
        assert done.returncode == 0, done.stderr
    return logged, plain


def test_recording_verifies_and_has_every_entity_with_the_right_rows(runs):
    logged, _ = runs
    path = logged / "recording.rrd"
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    rows, timelines, recordings = read_back(path)
    (store,) = recordings
    assert store.application_id == "skillbus" and store.recording_id == logged.name
    n_updates, n_steps = 3, 376
    for part in ("total", "smoothness", "via_point", "terminal"):
        assert rows[f"/learning/bayes-pi2/cost/{part}"] == n_updates + 1
        assert "update" in timelines[f"/learning/bayes-pi2/cost/{part}"]
    for name in ("log10_cost", "via_point_error", "sigma"):
        assert rows[f"/learning/bayes-pi2/{name}"] == n_updates + 1
    for joint in JOINT_NAMES:
        assert rows[f"/joints/{joint}/mean"] == n_updates + 1
        assert rows[f"/joints/{joint}/rollouts"] == n_updates  # the imitation row has no roll-outs
        for static in ("demos", "promp_mean", "promp_band", "via_points"):
            assert rows[f"/joints/{joint}/{static}"] == 1
            assert timelines[f"/joints/{joint}/{static}"] == set()
        assert rows[f"/robot/joints/{joint}"] == (n_updates + 1) * len(range(0, n_steps, 2))
        assert {"time", "update"} <= timelines[f"/robot/joints/{joint}"]
    assert rows["/robot/flange_path"] == n_updates + 1
    assert rows["/robot/via_points"] == 1
    for per_update in ("/robot/via_reached", "/robot/via_errors", "/learning/bayes-pi2/via_point_error_m"):
        assert rows[per_update] == n_updates + 1, per_update
    # The UR5 model with its meshes.
    meshes = [e for e in rows if e.startswith("/robot/ur5/visual_geometries/")]
    assert len(meshes) >= 7


def test_learned_weights_are_bit_identical_with_logging_on_and_off(runs):
    logged, plain = runs
    assert not (plain / "recording.rrd").exists()
    with np.load(logged / "result.npz") as a, np.load(plain / "result.npz") as b:
        assert np.array_equal(a["weights"], b["weights"])
        assert np.array_equal(a["q"], b["q"])


def test_a_missing_viewer_does_not_stop_the_run(tmp_path, runs):
    logged, _ = runs
    out = tmp_path / "run"
    started = time.monotonic()
    done = learn(out, "--rerun-connect", f"rerun+http://127.0.0.1:{free_port()}/proxy")
    assert done.returncode == 0, done.stderr
    assert time.monotonic() - started < 120
    with np.load(out / "result.npz") as a, np.load(logged / "result.npz") as b:
        assert np.array_equal(a["weights"], b["weights"])
    # The file sink still has the whole recording.
    rows, _, _ = read_back(out / "recording.rrd")
    assert rows["/learning/bayes-pi2/cost/total"] == 4


def test_view_overlays_several_runs_in_one_recording(tmp_path, runs):
    logged, plain = runs
    other = tmp_path / "pi2"
    done = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", str(TASK), "--algorithm", "pi2", "--updates", "2",
         "--out", str(other), "--no-progress", "--no-rerun"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    out = tmp_path / "compare.rrd"
    view = subprocess.run([sys.executable, "-m", "skillbus.cli", "view", str(logged), str(other), "--out", str(out),
                           "--no-open"], capture_output=True, text=True, timeout=120)
    assert view.returncode == 0, view.stderr
    rows, _, _ = read_back(out)
    assert rows["/learning/bayes-pi2/cost/total"] == 4
    assert rows["/learning/pi2/cost/total"] == 3
    bad = subprocess.run([sys.executable, "-m", "skillbus.cli", "view", str(tmp_path)], capture_output=True, text=True)
    assert bad.returncode == 2 and "not a run folder" in bad.stderr


def test_joint_transforms_match_rerun_urdf_joints():
    tree = rru.UrdfTree.from_file_path(resolved_urdf(), entity_path_prefix="robot")
    values = np.array([0.0, 0.4, -1.3, 2.9])
    for name in JOINT_NAMES:
        joint = tree.get_joint_by_name(name)
        translation, quaternion = joint_transforms(joint, values)
        for v, tr, qu in zip(values, translation, quaternion, strict=True):
            ref = joint.compute_transform(float(v), clamp=False)
            ref_q = np.array(ref.quaternion.as_arrow_array().to_pylist()[0])
            ref_t = np.array(ref.translation.as_arrow_array().to_pylist()[0])
            assert min(np.abs(ref_q - qu).max(), np.abs(ref_q + qu).max()) < 1e-6
            np.testing.assert_allclose(tr, ref_t, atol=1e-6)


def _link_origins(tree, q) -> list[np.ndarray]:
    """Origins of every URDF link at joint angles ``q`` (JOINT_NAMES order), in the root frame."""
    angles = dict(zip(JOINT_NAMES, q, strict=True))
    frames = {tree.root_link().name: np.eye(4)}
    pending = list(tree.joints())
    while pending:
        for joint in [j for j in pending if j.parent_link in frames]:
            translation, quaternion = joint_transforms(joint, np.array([angles.get(joint.name, 0.0)]))
            step = np.eye(4)
            step[:3, :3] = Rotation.from_quat(quaternion[0]).as_matrix()
            step[:3, 3] = translation[0]
            frames[joint.child_link] = frames[joint.parent_link] @ step
            pending.remove(joint)
    return [f[:3, 3] for f in frames.values()]


def test_the_3d_view_opens_on_the_whole_arm_and_its_path():
    """The UR5 view's camera (blueprint) frames the arm on every pose of the tasks' sweeps.

    Projects every link origin along start -> via-points -> goal through the view's eye
    with Rerun's 55 degree vertical field of view and a 5:4 view: all inside the middle
    80 % (margin for the meshes, ~6 cm), and the arm at least a third of the view high
    (no far-away speck, and no close-up: the eye is over a metre away).
    """
    import tomllib

    view = _ur5_view(blueprint(["bayes-pi2"]))
    assert view.properties["SpatialInformation"].target_frame.as_arrow_array().to_pylist() == [ROBOT_FRAME]
    axes = view.properties["SpatialInformation"].axes.as_arrow_array().to_pylist()
    assert axes == rr.components.ViewCoordinatesBatch(rr.ViewCoordinates.RIGHT_HAND_Z_UP).as_arrow_array().to_pylist()
    eye = view.properties["EyeControls3D"]
    position, target, up = (np.array(getattr(eye, f).as_arrow_array().to_pylist()[0])
                            for f in ("position", "look_target", "eye_up"))
    assert 1.0 < np.linalg.norm(target - position) < 2.0
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, up) / np.linalg.norm(np.cross(forward, up))
    upward = np.cross(right, forward)
    half_height, aspect = np.tan(np.radians(55) / 2), 1.25
    tree = rru.UrdfTree.from_file_path(resolved_urdf(), entity_path_prefix="robot")
    # paper_5_2 as printed swings the arm through the floor (docs/algorithms.md): not framed.
    for name in ("paper_5_1", "paper_5_1_cartesian", "paper_5_2_corrected"):
        task = tomllib.loads((ROOT / "tasks" / f"{name}.toml").read_text())
        stops = [task["skill"]["start"], *(v["q"] for v in task["via_points"] if "q" in v), task["skill"]["goal"]]
        stops = np.array(stops, dtype=float)
        poses = [a + w * (b - a) for a, b in itertools.pairwise(stops) for w in np.linspace(0, 1, 6)]
        points = np.array([p for q in poses for p in _link_origins(tree, q)]) - position
        depth = points @ forward
        assert (depth > 0.3).all(), name
        x, y = points @ right / (depth * half_height * aspect), points @ upward / (depth * half_height)
        assert np.abs(x).max() < 0.8 and np.abs(y).max() < 0.8, (name, np.abs(x).max(), np.abs(y).max())
        assert y.max() - y.min() > 0.66, (name, y.max() - y.min())


def _column(path: Path, entity: str, column: str) -> list:
    values = []
    for chunk in rr.chunk.RrdReader(path).stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                values += batch.column(column).to_pylist()
    return values


def test_a_cartesian_run_shows_its_target_and_how_far_the_tool_passed(tmp_path):
    out = tmp_path / "cartesian"
    done = subprocess.run(
        [sys.executable, "-m", "skillbus.cli", "learn", str(ROOT / "tasks" / "paper_5_1_cartesian.toml"),
         "--updates", "2", "--seed", "4", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    path = out / "recording.rrd"
    (targets,) = _column(path, "/robot/via_points", "Points3D:positions")
    assert np.allclose(targets, [[0.307, 0.589, 0.384]])  # the target as given, not through FK
    assert _column(path, "/robot/via_points", "Points3D:labels") == [["via-point 0 (Cartesian)"]]
    errors = [x[0] for x in _column(path, "/learning/bayes-pi2/via_point_error_m", "Scalars:scalars")]
    meta = json.loads((out / "run.json").read_text())
    assert len(errors) == 3 and errors[-1] == pytest.approx(meta["final"]["via_point_error_m"][0], rel=1e-9)
    reached = _column(path, "/robot/via_reached", "Points3D:positions")
    labels = _column(path, "/robot/via_reached", "Points3D:labels")
    assert len(reached) == 3 and labels[-1] == [f"{1e3 * errors[-1]:.1f} mm"]


def test_the_urdf_frames_hang_off_the_robot_entity(runs):
    """The URDF's named frames join robot/'s frame: else the flange path and via-points have
    no transform path to the view's frame, and the view shows them not (its warning icon)."""
    logged, _ = runs
    edges = []
    for chunk in rr.chunk.RrdReader(logged / "recording.rrd").stream():
        batch = chunk.to_record_batch()
        if "Transform3D:parent_frame" in batch.schema.names:
            parents = batch.column("Transform3D:parent_frame").to_pylist()
            children = batch.column("Transform3D:child_frame").to_pylist()
            edges += [(chunk.entity_path, p[0], c[0]) for p, c in zip(parents, children, strict=True)]
    assert ("/robot/urdf_root", ROBOT_FRAME, "world") in edges
    parents = {p for _, p, _ in edges}
    children = {c for _, _, c in edges}
    assert parents - children == {ROBOT_FRAME}  # one tree, rooted in the robot/ entity's frame
    view = _ur5_view(blueprint(["bayes-pi2"]))
    assert str(view.origin).strip("/") == "robot" and ROBOT_FRAME == "tf#/robot"


def _ur5_view(bp) -> rrb.Spatial3DView:
    def walk(container):
        for item in getattr(container, "contents", []):
            yield item
            yield from walk(item)

    (view,) = [v for v in walk(bp.root_container) if isinstance(v, rrb.Spatial3DView)]
    assert view.name == "UR5"
    return view
