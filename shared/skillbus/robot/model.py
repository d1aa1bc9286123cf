"""The UR5 model without a simulator: joint names, limits and the URDF's location.

Importing this module does not import PyBullet (skillbus.robot.sim does), so file parsers and
validators can know the robot without loading a physics engine.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import os
import tempfile
from pathlib import Path

import numpy as np

from skillbus.errors import SkillbusError

__all__ = ["ModelError", "JOINT_NAMES", "N_JOINTS", "FLANGE_LINK", "urdf_path", "package_share", "resolved_urdf", "payload_urdf",
           "joint_limits"]

#: The six revolute joints, in the order of every joint vector in skillbus.
JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
#: Joints of every joint vector: the one definition (task files, demo files, messages).
N_JOINTS = len(JOINT_NAMES)
#: Link whose frame is the tool flange (ROS-Industrial convention).
FLANGE_LINK = "tool0"

_URDF_IN_PACKAGE = "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
_SHARE_IN_PACKAGE = "cmeel.prefix/share"


class ModelError(SkillbusError, RuntimeError):
    """The UR5 model cannot be used: example-robot-data is missing, or its URDF is not the UR5's."""


def urdf_path() -> Path:
    """Path of ur5_robot.urdf inside the installed example-robot-data package."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise ModelError(
            "the package example-robot-data is not installed; it provides the UR5 model "
            "(pip install example-robot-data)"
        ) from exc
    path = Path(str(dist.locate_file(_URDF_IN_PACKAGE)))
    if not path.is_file():
        raise ModelError(f"example-robot-data has no UR5 model at {path}")
    return path


def package_share() -> Path:
    """Folder that ``package://`` URIs of example-robot-data resolve against."""
    return urdf_path().parents[4]


@functools.lru_cache(maxsize=1)
def joint_limits() -> dict[str, np.ndarray]:
    """Position, velocity and effort limits of the six joints from the URDF.

    Returns
    -------
    dict with 'lower', 'upper' (rad), 'velocity' (rad/s), 'effort' (Nm), each shape (6,).
    """
    import xml.etree.ElementTree as ET

    root = ET.parse(urdf_path()).getroot()
    found = {}
    for joint in root.findall("joint"):
        name = joint.get("name")
        if name in JOINT_NAMES:
            lim = joint.find("limit")
            if lim is None:
                raise ModelError(f"the UR5 URDF's joint {name} has no <limit>")
            found[name] = [float(lim.attrib[k]) for k in ("lower", "upper", "velocity", "effort")]
    missing = [n for n in JOINT_NAMES if n not in found]
    if missing:
        raise ModelError(f"the UR5 URDF lacks the joints {missing}")
    arr = np.array([found[n] for n in JOINT_NAMES])
    return {"lower": arr[:, 0], "upper": arr[:, 1], "velocity": arr[:, 2], "effort": arr[:, 3]}


def resolved_urdf() -> str:
    """Path of the URDF with ``package://`` mesh URIs made absolute (:func:`model_dir`).

    PyBullet and Rerun's URDF loader both read it without a ROS package path. The file is
    written again if something (a /tmp cleaner) removed it since the last call.
    """
    return _model_file(_resolved_urdf_bytes(), "ur5")


@functools.lru_cache(maxsize=1)
def _resolved_urdf_bytes() -> bytes:
    text = urdf_path().read_text()
    return text.replace("package://", str(package_share()) + os.sep).encode()


def payload_urdf(mass: float, com: tuple[float, float, float]) -> str:
    """Path of the resolved URDF with a tool payload fixed to the flange (:func:`model_dir`).

    The payload is a link ``payload`` on a fixed joint at ``tool0`` with its centre of
    mass at ``com`` (m, flange frame) and the inertia of a 5 cm-radius solid sphere of
    ``mass`` kg; it has no collision geometry. With mass 0 this is :func:`resolved_urdf`.
    """
    if mass == 0.0:
        return resolved_urdf()
    return _model_file(_payload_urdf_bytes(float(mass), tuple(float(c) for c in com)), "ur5-payload")


@functools.lru_cache(maxsize=8)
def _payload_urdf_bytes(mass: float, com: tuple[float, ...]) -> bytes:
    import xml.etree.ElementTree as ET

    root = ET.fromstring(_resolved_urdf_bytes())
    inertia = 0.4 * mass * 0.05**2
    link = ET.SubElement(root, "link", name="payload")
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=" ".join(repr(float(v)) for v in com), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=repr(float(mass)))
    ET.SubElement(inertial, "inertia", ixx=repr(inertia), iyy=repr(inertia), izz=repr(inertia),
                  ixy="0", ixz="0", iyz="0")
    joint = ET.SubElement(root, "joint", name="tool0-payload_fixed_joint", type="fixed")
    ET.SubElement(joint, "parent", link=FLANGE_LINK)
    ET.SubElement(joint, "child", link="payload")
    ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
    return ET.tostring(root)  # the bytes ElementTree.write gave before


def model_dir() -> Path:
    """This user's folder of generated model files (``<tmp>/skillbus-<uid>``, mode 0700).

    The files in it are named by their content's hash, so every process of one install
    shares one file per model and none is left behind per process (a temporary URDF per
    process would leave one in a worker machine's /tmp at every start).
    """
    uid = os.getuid() if hasattr(os, "getuid") else 0
    path = Path(tempfile.gettempdir()) / f"skillbus-{uid}"
    path.mkdir(mode=0o700, exist_ok=True)
    st = path.lstat()
    if hasattr(os, "getuid") and (not path.is_dir() or path.is_symlink() or st.st_uid != uid or st.st_mode & 0o022):
        raise ModelError(f"{path} is not a folder of this user's (uid {uid}) that only it can write; "
                         "expected skillbus to own it: remove it, or set TMPDIR to another folder")
    return path


def _model_file(data: bytes, stem: str) -> str:
    """Path of a file holding ``data`` in :func:`model_dir`, written atomically if missing."""
    path = model_dir() / f"{stem}-{hashlib.sha256(data).hexdigest()[:16]}.urdf"
    try:
        if path.read_bytes() == data:
            return str(path)
    except FileNotFoundError:
        pass
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)  # atomic: a process that reads it sees all of one file
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return str(path)
