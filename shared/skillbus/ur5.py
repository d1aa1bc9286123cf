"""The simulated UR5: PyBullet in DIRECT mode, the only module that imports pybullet.

The model is ur_description's ``ur5_robot.urdf`` with its meshes, as shipped by the
``example-robot-data`` package, on a fixed base at the world origin.

A :class:`UR5Sim` executes a joint trajectory through PyBullet's joint position
controllers (position and velocity targets, torques capped at the URDF's effort limits)
at a fixed control rate, with several physics steps per control step, and records what
was executed. Before every execution the world is restored to the state saved right
after loading, so an execution depends on its inputs only: the same input gives the same
output bit for bit, whatever ran before, in this or another process.

PyBullet's DIRECT connection does not survive ``fork``: create simulators in the process
that uses them (spawned processes or separate commands).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet

__all__ = [
    "JOINT_NAMES",
    "FLANGE_LINK",
    "SimConfig",
    "Execution",
    "UR5Sim",
    "urdf_path",
    "joint_limits",
]

from .ur5_model import FLANGE_LINK, JOINT_NAMES, joint_limits, package_share, resolved_urdf, urdf_path

_resolved_urdf = resolved_urdf  # the name the simulator uses


@dataclass(frozen=True)
class SimConfig:
    """How the UR5 is simulated and controlled.

    Attributes
    ----------
    control_rate : float
        Hz at which targets are set and the state is recorded (125 Hz like a UR CB3
        controller's RTDE stream).
    physics_substeps : int
        Physics steps per control step (physics rate = control_rate * physics_substeps).
    position_gain, velocity_gain : float
        PyBullet POSITION_CONTROL gains (Kp on the position error, Kd on the velocity
        error of the motor constraint), the same for every joint.
    velocity_feedforward : bool
        Also send the commanded velocity as the motor's velocity target. Off by default:
        PyBullet's motor constraint adds the velocity target to the position term, and
        with it the UR5 ran 0.45 control steps ahead of the command (2.2 mrad at the
        peak speed of the demos), against 0.05 steps behind (0.6 mrad) without it
        (measured in docs/algorithms.md, "The simulated UR5").
    gravity : float
        m/s^2 along -z.
    """

    control_rate: float = 125.0
    physics_substeps: int = 4
    position_gain: float = 0.5
    velocity_gain: float = 1.0
    velocity_feedforward: bool = False
    gravity: float = 9.81

    def __post_init__(self) -> None:
        if not (np.isfinite(self.control_rate) and self.control_rate > 0):
            raise ValueError(f"sim.control_rate is {self.control_rate!r}, expected a positive rate in Hz")
        if not (isinstance(self.physics_substeps, int) and self.physics_substeps >= 1):
            raise ValueError(f"sim.physics_substeps is {self.physics_substeps!r}, expected an integer >= 1")
        for name in ("position_gain", "velocity_gain"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 < v <= 1.0):
                raise ValueError(f"sim.{name} is {v!r}, expected a value in (0, 1]")
        if not isinstance(self.velocity_feedforward, bool):
            raise ValueError(f"sim.velocity_feedforward is {self.velocity_feedforward!r}, expected true or false")
        if not np.isfinite(self.gravity):
            raise ValueError(f"sim.gravity is {self.gravity!r}, expected a finite number")

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_rate

    @property
    def physics_dt(self) -> float:
        return 1.0 / (self.control_rate * self.physics_substeps)


@dataclass(frozen=True)
class Execution:
    """What the simulated UR5 executed, sampled at the control rate.

    Attributes
    ----------
    t : array, shape (n_steps,)
        Seconds from the start.
    q, qd, qdd : arrays, shape (n_steps, 6)
        Executed joint positions (rad), velocities (rad/s) and accelerations (rad/s^2,
        from the executed velocities by second-order finite differences).
    torque : array, shape (n_steps, 6)
        Motor torques applied in the last physics step of each control step (Nm).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    torque: np.ndarray


class UR5Sim:
    """A PyBullet UR5 in its own DIRECT physics client.

    Parameters
    ----------
    config : SimConfig
    """

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self._client = pybullet.connect(pybullet.DIRECT)
        c = self._client
        pybullet.setGravity(0.0, 0.0, -self.config.gravity, physicsClientId=c)
        pybullet.setTimeStep(self.config.physics_dt, physicsClientId=c)
        self.robot = pybullet.loadURDF(
            _resolved_urdf(),
            useFixedBase=True,
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=c,
        )
        names = {}
        links = {}
        for j in range(pybullet.getNumJoints(self.robot, physicsClientId=c)):
            info = pybullet.getJointInfo(self.robot, j, physicsClientId=c)
            names[info[1].decode()] = (j, info[2])
            links[info[12].decode()] = j
        self.joint_indices = []
        for name in JOINT_NAMES:
            index, kind = names[name]
            if kind != pybullet.JOINT_REVOLUTE:
                raise RuntimeError(f"UR5 joint '{name}' is not revolute")
            self.joint_indices.append(index)
        self.link_indices = links
        self.flange_index = links[FLANGE_LINK]
        self.effort = joint_limits()["effort"]
        # Turn off the default velocity motors so only our controller acts.
        pybullet.setJointMotorControlArray(
            self.robot,
            self.joint_indices,
            pybullet.VELOCITY_CONTROL,
            forces=[0.0] * 6,
            physicsClientId=c,
        )
        self._saved = pybullet.saveState(physicsClientId=c)
        self._floor = None

    # ----------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self._client is not None:
            pybullet.disconnect(physicsClientId=self._client)
            self._client = None

    def __enter__(self) -> "UR5Sim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        c = self._client
        pybullet.restoreState(self._saved, physicsClientId=c)
        qd = np.zeros(6) if qd is None else qd
        for k, j in enumerate(self.joint_indices):
            pybullet.resetJointState(self.robot, j, float(q[k]), float(qd[k]), physicsClientId=c)

    # ------------------------------------------------------------------ execution
    def execute(self, q_cmd: np.ndarray, qd_cmd: np.ndarray, start: np.ndarray) -> Execution:
        """Track a commanded trajectory from rest at ``start``.

        Parameters
        ----------
        q_cmd, qd_cmd : arrays, shape (n_steps, 6)
            Position and velocity targets, one row per control step; row i is the
            target during control step i, and the state is recorded at its end.
            Step 0 is the initial state at ``start`` (recorded before any motion).
        start : array, shape (6,)
            Joint positions the robot rests at before the motion (rad).

        Returns
        -------
        Execution
        """
        q_cmd = np.asarray(q_cmd, dtype=float)
        qd_cmd = np.asarray(qd_cmd, dtype=float)
        n_steps = q_cmd.shape[0]
        if q_cmd.shape != (n_steps, 6) or qd_cmd.shape != (n_steps, 6):
            raise ValueError(f"commands have shapes {q_cmd.shape}, {qd_cmd.shape}, expected (n, 6)")
        c = self._client
        robot = self.robot
        joints = self.joint_indices
        forces = self.effort.tolist()
        kp = [self.config.position_gain] * 6
        kd = [self.config.velocity_gain] * 6
        substeps = range(self.config.physics_substeps)
        control = pybullet.setJointMotorControlArray
        step = pybullet.stepSimulation
        states = pybullet.getJointStates
        POSITION = pybullet.POSITION_CONTROL
        # Plain lists: PyBullet converts them faster than numpy rows (hot loop).
        targets = q_cmd.tolist()
        velocities = qd_cmd.tolist() if self.config.velocity_feedforward else None

        self._reset(np.asarray(start, dtype=float))
        rows = []
        for i in range(1, n_steps):
            if velocities is None:  # PyBullet's velocity target then defaults to 0
                control(robot, joints, POSITION, targetPositions=targets[i], forces=forces,
                        positionGains=kp, velocityGains=kd, physicsClientId=c)
            else:
                control(robot, joints, POSITION, targetPositions=targets[i], targetVelocities=velocities[i],
                        forces=forces, positionGains=kp, velocityGains=kd, physicsClientId=c)
            for _ in substeps:
                step(physicsClientId=c)
            rows.append(states(robot, joints, physicsClientId=c))
        # Each joint state is (position, velocity, reaction forces, applied torque).
        n = len(rows) * 6
        q = np.empty((n_steps, 6))
        qd = np.zeros((n_steps, 6))
        torque = np.zeros((n_steps, 6))
        q[0] = start
        q[1:] = np.fromiter((s[0] for row in rows for s in row), float, n).reshape(-1, 6)
        qd[1:] = np.fromiter((s[1] for row in rows for s in row), float, n).reshape(-1, 6)
        torque[1:] = np.fromiter((s[3] for row in rows for s in row), float, n).reshape(-1, 6)
        qdd = np.gradient(qd, self.config.control_dt, axis=0)
        t = np.arange(n_steps) * self.config.control_dt
        return Execution(t=t, q=q, qd=qd, qdd=qdd, torque=torque)

    # --------------------------------------------------------------- kinematics
    def flange_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics of the tool flange (``tool0``).

        Parameters
        ----------
        q : array, shape (6,) or (n, 6)

        Returns
        -------
        position : array, shape (3,) or (n, 3), metres in the base frame
        quaternion : array, shape (4,) or (n, 4), (x, y, z, w)
        """
        q = np.asarray(q, dtype=float)
        single = q.ndim == 1
        rows = q.reshape(-1, 6)
        pos = np.empty((rows.shape[0], 3))
        quat = np.empty((rows.shape[0], 4))
        for i, row in enumerate(rows):
            self._reset(row)
            state = pybullet.getLinkState(
                self.robot, self.flange_index, computeForwardKinematics=True, physicsClientId=self._client
            )
            pos[i] = state[4]
            quat[i] = state[5]
        return (pos[0], quat[0]) if single else (pos, quat)

    def check_configuration(self, q: np.ndarray, margin: float = 0.0) -> dict:
        """Geometric check of one configuration: joint limits, self-collision, floor.

        Parameters
        ----------
        q : array, shape (6,)
        margin : float
            Distance (m) below which two bodies count as colliding.

        Returns
        -------
        dict with
            'within_limits' : bool,
            'self_collisions' : list of (link, link) pairs of non-adjacent links in contact,
            'floor_penetration' : float, metres the robot's collision geometry reaches below
                the base plane z = 0 (links other than the base; 0 if none),
            'lowest_link' : str, the link reaching lowest.
        """
        q = np.asarray(q, dtype=float)
        limits = joint_limits()
        within = bool(np.all(q >= limits["lower"]) and np.all(q <= limits["upper"]))
        self._reset(q)
        c = self._client
        pybullet.performCollisionDetection(physicsClientId=c)
        names = {v: k for k, v in self.link_indices.items()}
        moving = [self.link_indices[n] for n in (
            "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link"
        )]
        chain = [-1] + moving  # base link then the moving links in kinematic order
        pairs = []
        for a_pos, a in enumerate(chain):
            for b in chain[a_pos + 2 :]:  # skip adjacent links: they touch at their joint
                if pybullet.getClosestPoints(
                    self.robot, self.robot, margin, linkIndexA=a, linkIndexB=b, physicsClientId=c
                ):
                    pairs.append((names.get(a, "base_link"), names[b]))
        lowest, lowest_link = 0.0, ""
        for link in moving[1:]:
            aabb_min, _ = pybullet.getAABB(self.robot, link, physicsClientId=c)
            if aabb_min[2] < lowest:
                lowest, lowest_link = aabb_min[2], names[link]
        return {
            "within_limits": within,
            "self_collisions": pairs,
            "floor_penetration": float(max(0.0, -lowest)),
            "lowest_link": lowest_link,
        }
