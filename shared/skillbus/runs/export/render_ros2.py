"""The ROS 2 formats, ros2-yaml and ros2: one trajectory_msgs/msg/JointTrajectory, as the
YAML of ``ros2 topic pub`` or as a rosbag2 folder for ``ros2 bag play``.

``ros2-yaml`` and ``ros2`` carry the same trajectory_msgs/msg/JointTrajectory for
ros2_control's joint_trajectory_controller, built once by :func:`joint_trajectory_points`:
the UR5's six joint names; point 0 the first pose at rest ``approach_time`` after the
start (the controller moves there from wherever the arm is); the skill's samples after
it with the ProMP's velocities, the last at rest; ``header.stamp`` 0 (the controller
starts the trajectory when it receives it). ``ros2-yaml`` writes it as the YAML that
``ros2 topic pub`` takes. ``ros2`` writes it as a rosbag2 folder for ``ros2 bag play``:
``metadata.yaml`` and ``<folder name>.mcap`` (MCAP storage, rosbag2 metadata version 8,
whose QoS string ROS 2 Humble's rosbag2 reads too), one CDR message on
:data:`ROS2_TOPIC` at bag time :data:`BAG_TIME_NS`, no QoS profile recorded (the
player's default, reliable and volatile, is what the controller subscribes with). Its
values are those of the YAML, bit for bit (the float64 of each written decimal). The
folder given to ``--out`` must not exist or be empty (there is no ``--force``: an
export never deletes anything); the bag is written in a temporary folder next to it,
its files fsynced, and renamed into place. The same run, options and folder name give
the same bytes (the .mcap names itself after its folder).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from skillbus.robot.model import JOINT_NAMES
from skillbus.runs.export.options import APPROACH_RANGE, ExportError, ExportOptions
from skillbus.runs.export.skill import SkillTrajectory
from skillbus.runs.export.text import header_lines, vector

__all__ = [
    "ROS2_TOPIC",
    "JOINT_TRAJECTORY",
    "BAG_TIME_NS",
    "JointTrajectoryPoints",
    "joint_trajectory_points",
    "render_ros2_yaml",
    "ros2_message",
    "check_bag_folder",
    "write_ros2_bag",
]

#: The topic of the ROS 2 formats: UR's ROS 2 driver's scaled_joint_trajectory_controller.
ROS2_TOPIC = "/scaled_joint_trajectory_controller/joint_trajectory"
#: The message type of the ROS 2 formats.
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
#: ns, the ros2 bag's one message's receive time (and so the bag's start): a fixed value,
#: so that the same run gives the same bag; the bag is not a recording of anything.
BAG_TIME_NS = 0
#: rosbag2 metadata version of the ros2 bag: 8 stores the QoS profiles as a YAML string,
#: which ROS 2 Humble's rosbag2 reads too (version 9's YAML list makes it fail); Iron,
#: Jazzy and later read both.
ROSBAG2_VERSION: Final = 8


@dataclass(frozen=True)
class JointTrajectoryPoints:
    """The points of the ROS 2 formats' JointTrajectory, as written (both formats' one source).

    Attributes
    ----------
    positions, velocities : arrays of str, shape (n, 6)
        rad and rad/s in JOINT_NAMES order, the decimals written (the ros2 bag stores
        their float64 values).
    time_from_start : array of int, shape (n,)
        ns from the start of the trajectory (``sec = ns // 10**9``, ``nanosec = ns % 10**9``).
    """

    positions: np.ndarray
    velocities: np.ndarray
    time_from_start: np.ndarray

    def __len__(self) -> int:
        return int(self.time_from_start.shape[0])

    def sec_nanosec(self, k: int) -> tuple[int, int]:
        """Point k's time_from_start as builtin_interfaces/msg/Duration's (sec, nanosec)."""
        sec, nanosec = divmod(int(self.time_from_start[k]), 1_000_000_000)
        return sec, nanosec


def joint_trajectory_points(traj: SkillTrajectory, opts: ExportOptions) -> JointTrajectoryPoints:
    """The JointTrajectory points of checked samples ``traj`` (ros2-yaml and ros2).

    Point 0 is the first pose at rest, ``approach_time`` after the start: the
    joint_trajectory_controller interpolates to it from wherever the arm is. Point k
    follows at ``approach_time + t_k`` with the ProMP's velocities, which make its cubic
    segments the policy's own; the last point's velocities are 0 (the arm stops there,
    and a controller set not to allow a nonzero velocity at the end refuses it).
    """
    approach = opts.approach_time
    velocities = traj.qd_text.copy()  # written with DECIMALS: wider than "0.0"
    velocities[0] = velocities[-1] = "0.0"
    ns = np.array([round((approach + k / traj.rate) * 1e9) for k in range(traj.n_samples)], dtype=np.int64)
    return JointTrajectoryPoints(positions=traj.q_text, velocities=velocities, time_from_start=ns)


def _duration(sec_nanosec: tuple[int, int]) -> str:
    return f"{{sec: {sec_nanosec[0]}, nanosec: {sec_nanosec[1]}}}"


def render_ros2_yaml(traj: SkillTrajectory, opts: ExportOptions) -> str:
    """trajectory_msgs/msg/JointTrajectory as YAML, one point per line (flow mappings);
    the points are :func:`joint_trajectory_points`."""
    approach = opts.approach_time
    points = joint_trajectory_points(traj, opts)
    lines = [f"# {line}" for line in header_lines(traj, opts)]
    lines += [
        f"# Point 0 is the first pose at rest {approach:g} s after receipt: the controller moves there from where the",
        (f"# arm is (within {opts.speed_fraction:g} of the joint speed limit for a move of up to "
         f"{APPROACH_RANGE:.4f} rad on every joint); the skill follows."),
        "# header.stamp is left 0: the controller starts the trajectory when it receives it.",
        ("# Publish: ros2 topic pub --once /scaled_joint_trajectory_controller/joint_trajectory "
         "trajectory_msgs/msg/JointTrajectory \"$(cat THIS_FILE)\"   (docs/robot.md)"),
        "joint_names: [" + ", ".join(JOINT_NAMES) + "]",
        "points:",
    ]
    for k in range(len(points)):
        lines.append(f"- {{positions: {vector(points.positions[k])}, velocities: {vector(points.velocities[k])}, "
                     f"time_from_start: {_duration(points.sec_nanosec(k))}}}")
    return "\n".join(lines) + "\n"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def ros2_message(traj: SkillTrajectory, opts: ExportOptions, typestore=None):
    """The trajectory_msgs/msg/JointTrajectory of checked samples ``traj`` as a rosbags
    message of ``typestore`` (default ROS 2 Humble's): :func:`joint_trajectory_points`,
    their written decimals as float64, ``header.stamp`` 0 and ``frame_id`` empty."""
    store = typestore if typestore is not None else _typestore()
    types = store.types
    Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
    Point, Duration = types["trajectory_msgs/msg/JointTrajectoryPoint"], types["builtin_interfaces/msg/Duration"]
    points = joint_trajectory_points(traj, opts)
    positions = points.positions.astype(np.float64)
    velocities = points.velocities.astype(np.float64)
    empty = np.zeros(0, dtype=np.float64)
    return types[JOINT_TRAJECTORY](
        header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""),
        joint_names=list(JOINT_NAMES),
        points=[Point(positions=positions[k], velocities=velocities[k], accelerations=empty, effort=empty,
                      time_from_start=Duration(*points.sec_nanosec(k)))
                for k in range(len(points))],
    )


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_bag_folder(out: Path) -> None:
    if out.is_symlink():
        raise ExportError(f"--out {out} is a symbolic link, expected the rosbag2 folder to write (new or empty)")
    if out.is_dir():
        if any(out.iterdir()):
            raise ExportError(f"--out {out} is a folder that is not empty: the ros2 format writes a new rosbag2 "
                              "folder there; name a new (or empty) folder, or remove this one first")
    elif out.exists():
        raise ExportError(f"--out {out} is a file, expected the rosbag2 folder to write (new or empty)")


def write_ros2_bag(out: str | Path, traj: SkillTrajectory, opts: ExportOptions) -> int:
    """Write ``traj``'s JointTrajectory (:func:`ros2_message`) as a rosbag2 folder ``out``
    with MCAP storage: one message on ROS2_TOPIC at BAG_TIME_NS. ``out`` must not exist
    or be an empty folder. Written in a temporary folder next to it, fsynced and renamed
    into place: ``out`` is absent (or empty) or the whole bag. Returns the bag's bytes."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    out = Path(out)
    check_bag_folder(out)
    target = Path(os.path.abspath(out))
    if not target.name:
        raise ExportError(f"--out {out} names no folder to write")
    store = _typestore()
    data = bytes(store.serialize_cdr(ros2_message(traj, opts, store), JOINT_TRAJECTORY))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        bag = tmp / target.name  # the .mcap is named after its folder: the final name from the start
        try:
            with Writer(bag, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP) as writer:
                connection = writer.add_connection(ROS2_TOPIC, JOINT_TRAJECTORY, typestore=store)
                writer.write(connection, BAG_TIME_NS, data)
        except Exception as exc:  # rosbags' WriterError, or the file system's
            raise ExportError(f"writing the rosbag2 {out} failed: {exc}") from None
        files = sorted(bag.iterdir())
        for path in files:
            _fsync(path)
        _fsync(bag)
        size = sum(path.stat().st_size for path in files)
        try:
            os.rename(bag, target)  # onto an empty folder too (POSIX rename)
        except OSError as exc:
            raise ExportError(f"--out {out} could not be replaced by the bag ({exc.strerror}): it was created or "
                              "filled while the bag was written") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return size
