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

import math
from dataclasses import dataclass, replace

import numpy as np


def _quiet_import_pybullet():
    """Import pybullet without the "pybullet build time" line its C extension writes to
    stderr at import (it would reach the terminal of every skillbus command): file
    descriptor 2 points at /dev/null for the import only. Errors are exceptions, not
    lost."""
    import os
    import sys

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no usable stderr: nothing to protect
        import pybullet as module

        return module
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet as module
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return module


pybullet = _quiet_import_pybullet()

__all__ = [
    "JOINT_NAMES",
    "FLANGE_LINK",
    "SimConfig",
    "Execution",
    "JointLoop",
    "ProtectiveStop",
    "tracking_reference",
    "UR5Sim",
    "urdf_path",
    "joint_limits",
]

from skillbus.robot.model import (
    FLANGE_LINK,
    JOINT_NAMES,
    N_JOINTS,
    ModelError,
    joint_limits,
    payload_urdf,
    resolved_urdf,
    urdf_path,
)
from skillbus.robot.profiles import ProtectiveStop, SimConfig

_resolved_urdf = resolved_urdf  # the name the simulator uses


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
    q_target : array, shape (n_steps, 6), or None
        UR profiles: the controller's target after servoj's delay and filters (what an
        RTDE log calls ``target_q``); None on the ideal profile.
    stop : ProtectiveStop or None
        UR profiles: the protective stop that ended the motion early; after it the arm
        stands still where it stopped.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    torque: np.ndarray
    q_target: np.ndarray | None = None
    stop: ProtectiveStop | None = None


def _time_derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """d/dt of samples ``x`` (n_steps, ...) ``dt`` s apart: np.gradient along axis 0
    (second-order central differences, first-order at the ends)."""
    return np.gradient(x, dt, axis=0)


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
            payload_urdf(self.config.payload_mass, self.config.payload_com) if self.config.is_ur else _resolved_urdf(),
            useFixedBase=True,
            # No visual shapes: nothing here renders, and they are half of a loaded arm's memory.
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE | pybullet.URDF_IGNORE_VISUAL_SHAPES,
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
                raise ModelError(f"UR5 joint '{name}' is not revolute")
            self.joint_indices.append(index)
        self.link_indices = links
        self.flange_index = links[FLANGE_LINK]
        self.effort = joint_limits()["effort"]
        # Turn off the default velocity motors so only our controller acts.
        pybullet.setJointMotorControlArray(
            self.robot,
            self.joint_indices,
            pybullet.VELOCITY_CONTROL,
            forces=[0.0] * N_JOINTS,
            physicsClientId=c,
        )
        self._saved = pybullet.saveState(physicsClientId=c)
        self._model: _ControllerModel | None = None
        if self.config.is_ur:
            self._model = _ControllerModel(self.config)

    # ----------------------------------------------------------------- lifecycle
    def close(self) -> None:
        if self._model is not None:
            self._model.close()
            self._model = None
        if self._client is not None:
            pybullet.disconnect(physicsClientId=self._client)
            self._client = None

    def __enter__(self) -> UR5Sim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reset(self, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        c = self._client
        pybullet.restoreState(self._saved, physicsClientId=c)
        qd = np.zeros(N_JOINTS) if qd is None else qd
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
        if q_cmd.shape != (n_steps, N_JOINTS) or qd_cmd.shape != (n_steps, N_JOINTS):
            raise ValueError(f"commands have shapes {q_cmd.shape}, {qd_cmd.shape}, expected (n, {N_JOINTS})")
        if self.config.is_ur:
            return self._execute_ur(q_cmd, np.asarray(start, dtype=float))
        c = self._client
        robot = self.robot
        joints = self.joint_indices
        forces = self.effort.tolist()
        kp = [self.config.position_gain] * N_JOINTS
        kd = [self.config.velocity_gain] * N_JOINTS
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
        n = len(rows) * N_JOINTS
        q = np.empty((n_steps, N_JOINTS))
        qd = np.zeros((n_steps, N_JOINTS))
        torque = np.zeros((n_steps, N_JOINTS))
        q[0] = start
        q[1:] = np.fromiter((s[0] for row in rows for s in row), float, n).reshape(-1, N_JOINTS)
        qd[1:] = np.fromiter((s[1] for row in rows for s in row), float, n).reshape(-1, N_JOINTS)
        torque[1:] = np.fromiter((s[3] for row in rows for s in row), float, n).reshape(-1, N_JOINTS)
        qdd = _time_derivative(qd, self.config.control_dt)
        t = np.arange(n_steps) * self.config.control_dt
        return Execution(t=t, q=q, qd=qd, qdd=qdd, torque=torque)

    def _execute_ur(self, q_cmd: np.ndarray, start: np.ndarray) -> Execution:
        """A UR profile's execution: servoj's stream, the controller's joint loop, the limits.

        1. The controller's target: the command delayed by ``command_delay_cycles`` and
           filtered by servoj's look-ahead and gain (:func:`servo_target`).
        2. The first step whose target exceeds the joint acceleration limit is a
           protective stop: the arm executes up to it.
        3. Every physics step the joint loop sets the torques: the controller's model
           feedforward (inverse dynamics of the arm with the declared payload and the
           compensated share of the friction, along its reference, per control step) plus
           a critically damped PD on the reference (interpolated within the control step,
           each physics step aiming where it starts), its gains scaled by the smallest
           inertia along the target; the reference is the target ``tracking_lag`` late
           (:func:`tracking_reference`); the arm carries the real payload and its joints'
           whole friction.
        4. The first step where a joint of the arm moves faster than the joint speed limit
           is a protective stop (UR's safety system watches the arm's joint speeds).
        5. The executed motion is checked against the floor and for self-collision every
           ``collision_check_period``; the first colliding step is a protective stop.
        After a stop the arm stands still where it stopped.
        """
        cfg = self.config
        n_steps = q_cmd.shape[0]
        dt = cfg.control_dt
        q_t = servo_target(q_cmd, start, cfg)
        qd_t, qdd_t = _target_derivatives(q_t, dt)
        stop = _acceleration_stop(qdd_t, cfg)
        last = n_steps - 1 if stop is None else stop.step
        q_r, qd_r, qdd_r = _reference(q_t, qd_t, qdd_t, cfg)
        ex_q, ex_qd, torque = self._joint_loop(q_r, qd_r, qdd_r, last, start, q_t[: last + 1])
        fast = _speed_stop(ex_qd[: last + 1], cfg)
        if fast is not None and fast.step < last:
            stop, last = fast, fast.step
        elif fast is not None and stop is None:
            stop = fast
        model = self._model
        assert model is not None
        collision = model.first_collision(ex_q[: last + 1], cfg)
        if collision is not None:
            stop = collision
            last = stop.step
        if last < n_steps - 1:  # protective stop: the arm stands still from there on
            ex_q[last + 1 :] = ex_q[last]
            ex_qd[last:] = 0.0
            torque[last + 1 :] = 0.0
        qdd = _time_derivative(ex_qd, dt)
        t = np.arange(n_steps) * dt
        return Execution(t=t, q=ex_q, qd=ex_qd, qdd=qdd, torque=torque, q_target=q_t, stop=stop)

    def track_target(self, q_target: np.ndarray) -> Execution:
        """A UR profile's joint loop fed with a given controller target (step 3 of ``execute``).

        What a real arm's RTDE log shows as ``target_q`` replayed through the profile's
        joint loop, to compare the executed motion with the log's ``actual_q``
        (skillbus.calib). servoj's model is skipped (the target is given), and so are
        the protective stops: the speed and acceleration limits and the geometric
        checks. The loop follows the target ``tracking_lag`` late, as in ``execute``.
        The arm starts at rest at ``q_target[0]``. On a target that
        :func:`servo_target` made and that stops nowhere, the executed motion is that of
        :meth:`execute`, bit for bit.

        Parameters
        ----------
        q_target : array, shape (n_steps, 6)
            The controller's target at the control rate (rad); row 0 is the start.

        Returns
        -------
        Execution
            ``q_target`` as given, ``stop`` None.
        """
        cfg = self.config
        if not cfg.is_ur:
            raise ValueError(f"track_target needs a UR profile (ur5-cb3, ur5e), not {cfg.profile!r}")
        q_t = np.array(q_target, dtype=float)
        n_steps = q_t.shape[0]
        if q_t.ndim != 2 or q_t.shape[1] != N_JOINTS or n_steps < 2:
            raise ValueError(f"target has shape {q_t.shape}, expected (n >= 2, {N_JOINTS})")
        dt = cfg.control_dt
        qd_t, qdd_t = _target_derivatives(q_t, dt)
        q_r, qd_r, qdd_r = _reference(q_t, qd_t, qdd_t, cfg)
        ex_q, ex_qd, torque = self._joint_loop(q_r, qd_r, qdd_r, n_steps - 1, q_t[0].copy(), q_t)
        qdd = _time_derivative(ex_qd, dt)
        t = np.arange(n_steps) * dt
        return Execution(t=t, q=ex_q, qd=ex_qd, qdd=qdd, torque=torque, q_target=q_t, stop=None)

    #: The fields of the config :meth:`adjust` changes in place.
    ADJUSTABLE = ("payload_mass", "viscous_friction", "coulomb_friction", "friction_compensation", "tracking_lag")

    def adjust(self, **changes) -> None:
        """Change the arm's payload mass, joint friction, friction compensation or tracking lag in place.

        For fits that execute many variants of one arm (skillbus.calib): cheaper than
        loading a new simulator, with the same results bit for bit. The friction, its
        compensation and the tracking lag are read from the config on every run (the
        joint loop's reference, :func:`tracking_reference`, is made from
        ``tracking_lag`` each time), so changing the config is enough. The payload's mass
        (and the inertia of its 5 cm sphere) is changed on the loaded link, so the
        simulator must have been created with a payload (``payload_mass > 0``), and the
        mass stays > 0 (PyBullet takes a link of mass 0 for a fixed one).

        Parameters
        ----------
        **changes
            Values of :data:`ADJUSTABLE` fields of the config, validated as in SimConfig.
        """
        unknown = sorted(set(changes) - set(self.ADJUSTABLE))
        if unknown:
            raise ValueError(f"cannot adjust {', '.join(unknown)}; expected some of {', '.join(self.ADJUSTABLE)}")
        if not self.config.is_ur:
            raise ValueError(f"adjust needs a UR profile (ur5-cb3, ur5e), not {self.config.profile!r}")
        config = replace(self.config, **changes)
        if "payload_mass" in changes:
            link = self.link_indices.get("payload")
            if link is None or not config.payload_mass > 0:
                raise ValueError(f"payload_mass {config.payload_mass!r}: adjust changes the mass of a loaded payload, "
                                 "expected a simulator created with a payload and a mass > 0")
            inertia = 0.4 * config.payload_mass * 0.05**2  # payload_urdf's solid sphere
            pybullet.changeDynamics(self.robot, link, mass=config.payload_mass,
                                    localInertiaDiagonal=[inertia] * 3, physicsClientId=self._client)
        self.config = config

    def _joint_loop(self, q_t: np.ndarray, qd_t: np.ndarray, qdd_t: np.ndarray, last: int,
                    start: np.ndarray, gain_path: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The controller's joint loop along its reference ``q_t`` up to step ``last``, from rest at ``start``.

        ``gain_path``: the poses whose smallest inertia sets the gains (the target up to
        ``last``). Returns the executed positions, velocities and torques, shape
        (n_steps, 6) each, filled up to row ``last`` (the rows after it are zero).
        """
        cfg = self.config
        model = self._model
        assert model is not None
        n_steps = q_t.shape[0]
        c = self._client
        robot, joints = self.robot, self.joint_indices
        control, step, states = pybullet.setJointMotorControlArray, pybullet.stepSimulation, pybullet.getJointStates
        TORQUE = pybullet.TORQUE_CONTROL
        n_sub = cfg.physics_substeps
        kp, kd = model.gains(gain_path)
        # Per joint: (kp, kd, viscous, coulomb, effort), zipped with the state in the hot loop.
        joint_params = list(zip(kp, kd, cfg.viscous_friction, cfg.coulomb_friction, self.effort.tolist(), strict=True))
        # The joint loop runs every physics step on the target interpolated linearly
        # within the control step (the controller's own interpolation of servoj).
        frac = (np.arange(n_sub) / n_sub)[None, :, None]  # each physics step aims where it starts
        sub_targets = (q_t[:last] [:, None, :] + frac * (q_t[1 : last + 1] - q_t[:last])[:, None, :]).tolist()
        velocities = qd_t[1 : last + 1].tolist()
        feedforward = model.inverse_dynamics(q_t[1 : last + 1], qd_t[1 : last + 1], qdd_t[1 : last + 1])
        if cfg.friction_compensation > 0:  # the controller's friction model, along the target velocity
            v = qd_t[1 : last + 1]
            compensated = cfg.friction_compensation * (np.asarray(cfg.viscous_friction) * v + np.asarray(
                cfg.coulomb_friction) * np.tanh(v * _COULOMB_SHARPNESS))
            feedforward = (np.asarray(feedforward).reshape(-1, N_JOINTS) + compensated).tolist()
        tanh = math.tanh

        self._reset(start)
        row = states(robot, joints, physicsClientId=c)
        rows = []
        for i in range(last):
            velocity, ff = velocities[i], feedforward[i]
            for target in sub_targets[i]:
                tau = [
                    min(max(f + a * (x - s[0]) + b * (v - s[1]) - fv * s[1] - fc * tanh(s[1] * _COULOMB_SHARPNESS),
                            -e), e)
                    # The hot loop: each has n_joints entries (joint_params zipped strict above).
                    for f, x, v, s, (a, b, fv, fc, e) in zip(ff, target, velocity, row, joint_params)  # noqa: B905
                ]
                control(robot, joints, TORQUE, forces=tau, physicsClientId=c)  # applies for one physics step
                step(physicsClientId=c)
                row = states(robot, joints, physicsClientId=c)
            rows.append((row, tau))
        ex_q = np.empty((n_steps, N_JOINTS))
        ex_qd = np.zeros((n_steps, N_JOINTS))
        torque = np.zeros((n_steps, N_JOINTS))
        ex_q[0] = start
        if rows:
            ex_q[1 : last + 1] = [[s[0] for s in r] for r, _ in rows]
            ex_qd[1 : last + 1] = [[s[1] for s in r] for r, _ in rows]
            torque[1 : last + 1] = [tau for _, tau in rows]
        return ex_q, ex_qd, torque

    def joint_loop(self, start: np.ndarray, gain_path: np.ndarray, start_velocity: np.ndarray | None = None
                   ) -> JointLoop:
        """A UR profile's joint loop run one control step at a time, for a controller emulator.

        :meth:`execute` runs the same loop over a whole target in one go; a
        :class:`JointLoop` takes the controller's target step by step, as a controller
        receives a stream. Started at rest at ``start`` with the gains of
        ``gain_path`` and fed the target :meth:`execute` makes, its steps are
        :meth:`execute`'s executed motion, bit for bit.

        Parameters
        ----------
        start : array, shape (6,)
            Where the arm is (rad); the simulated arm is reset there.
        gain_path : array, shape (n, 6)
            The poses whose smallest inertia sets the joint loop's gains (``execute``
            uses the whole controller target).
        start_velocity : array, shape (6,), optional
            The arm's joint velocities (rad/s); at rest by default.
        """
        if not self.config.is_ur:
            raise ValueError(f"joint_loop needs a UR profile (ur5-cb3, ur5e), not {self.config.profile!r}")
        return JointLoop(self, np.asarray(start, dtype=float), np.asarray(gain_path, dtype=float),
                         None if start_velocity is None else np.asarray(start_velocity, dtype=float))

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
        rows = q.reshape(-1, N_JOINTS)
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


class JointLoop:
    """The joint loop of :meth:`UR5Sim.execute` one control step at a time (see
    :meth:`UR5Sim.joint_loop`, which makes one). It drives the simulator it was made
    from: one loop at a time per simulator."""

    def __init__(self, sim: UR5Sim, start: np.ndarray, gain_path: np.ndarray,
                 start_velocity: np.ndarray | None) -> None:
        cfg = sim.config
        model = sim._model
        assert model is not None
        self._sim = sim
        self._model = model
        kp, kd = model.gains(gain_path)
        self._joint_params = list(zip(kp, kd, cfg.viscous_friction, cfg.coulomb_friction, sim.effort.tolist(),
                                      strict=True))
        self._frac = (np.arange(cfg.physics_substeps) / cfg.physics_substeps)[None, :, None]
        self._viscous = np.asarray(cfg.viscous_friction)
        self._coulomb = np.asarray(cfg.coulomb_friction)
        # The targets so far, for the reference tracking_lag behind them (tracking_reference).
        self._targets: list[np.ndarray] = []
        self._count = 0
        self._reference_from: np.ndarray | None = None
        self._reference_qd = np.zeros(N_JOINTS)
        sim._reset(start, start_velocity)
        self._row = pybullet.getJointStates(sim.robot, sim.joint_indices, physicsClientId=sim._client)

    def step(self, q_from: np.ndarray, q_to: np.ndarray, qd_to: np.ndarray, qdd_to: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control step along the controller's target from ``q_from`` to ``q_to``.

        With a ``tracking_lag``, the loop follows the targets it was given that much late
        (:func:`tracking_reference` over them, the first ``q_from`` held before them) and
        takes the reference's own backward differences, from rest; ``qd_to`` and
        ``qdd_to`` are then not used.

        Parameters
        ----------
        q_from, q_to : arrays, shape (6,)
            The target at the start and at the end of the step (rad).
        qd_to, qdd_to : arrays, shape (6,)
            The target's velocity and acceleration at the end of the step (backward
            differences, as :meth:`UR5Sim.execute` takes them).

        Returns
        -------
        q, qd, torque : arrays, shape (6,)
            The arm's joint positions and velocities at the end of the step, and the
            torques of its last physics step.
        """
        sim, cfg = self._sim, self._sim.config
        if cfg.tracking_lag > 0:
            if not self._targets:
                self._targets.append(np.asarray(q_from, dtype=float).copy())
                self._reference_from = self._targets[0]
                self._count = 1
            self._targets.append(np.asarray(q_to, dtype=float).copy())
            self._count += 1
            reference = _delayed_row(self._targets, self._count, cfg)
            assert self._reference_from is not None
            q_from, q_to = self._reference_from, reference
            qd_to = (reference - self._reference_from) / cfg.control_dt
            qdd_to = (qd_to - self._reference_qd) / cfg.control_dt
            self._reference_from, self._reference_qd = reference, qd_to
            keep = int(math.floor(cfg.tracking_lag / cfg.control_dt)) + 2
            if len(self._targets) > keep + 1:  # the first target stays: it is held before the stream
                del self._targets[1 : len(self._targets) - keep]
        q_from = np.asarray(q_from, dtype=float)[None, :]
        q_to = np.asarray(q_to, dtype=float)[None, :]
        qd_row = np.asarray(qd_to, dtype=float)[None, :]
        qdd_row = np.asarray(qdd_to, dtype=float)[None, :]
        # The same expressions as UR5Sim._joint_loop, on one row.
        sub_targets = (q_from[:, None, :] + self._frac * (q_to - q_from)[:, None, :]).tolist()[0]
        velocity = qd_row[0].tolist()
        ff = self._model.inverse_dynamics(q_to, qd_row, qdd_row)
        if cfg.friction_compensation > 0:
            v = qd_row
            compensated = cfg.friction_compensation * (self._viscous * v + self._coulomb * np.tanh(
                v * _COULOMB_SHARPNESS))
            ff = (np.asarray(ff).reshape(-1, N_JOINTS) + compensated).tolist()
        ff_row = ff[0]
        c, robot, joints = sim._client, sim.robot, sim.joint_indices
        control, step, states = pybullet.setJointMotorControlArray, pybullet.stepSimulation, pybullet.getJointStates
        TORQUE = pybullet.TORQUE_CONTROL
        tanh = math.tanh
        row = self._row
        tau: list[float] = []
        for target in sub_targets:
            tau = [
                min(max(f + a * (x - s[0]) + b * (v - s[1]) - fv * s[1] - fc * tanh(s[1] * _COULOMB_SHARPNESS),
                        -e), e)
                for f, x, v, s, (a, b, fv, fc, e) in zip(ff_row, target, velocity, row, self._joint_params)  # noqa: B905
            ]
            control(robot, joints, TORQUE, forces=tau, physicsClientId=c)
            step(physicsClientId=c)
            row = states(robot, joints, physicsClientId=c)
        self._row = row
        return (np.array([s[0] for s in row]), np.array([s[1] for s in row]), np.array(tau))

    def contact(self, q: np.ndarray) -> ProtectiveStop | None:
        """The protective stop of the arm at ``q`` touching the floor or itself (step 0), else None."""
        cfg = self._sim.config
        hit = self._model._contact(np.asarray(q, dtype=float))
        if hit is None:
            return None
        reason, detail = hit
        return ProtectiveStop(reason=reason, step=0, time=0.0, joint="", value=0.0,
                              limit=cfg.floor_height if reason == "floor contact" else 0.0, detail=detail)


# ---------------------------------------------------------------------- UR profiles
#: Coulomb friction is c * tanh(qd * sharpness): the full force beyond ~0.2 rad/s. Sharper,
#: the explicit joint loop chatters on the light wrist joints.
_COULOMB_SHARPNESS = 5.0

def servo_target(q_cmd: np.ndarray, start: np.ndarray, config: SimConfig) -> np.ndarray:
    """The UR controller's target for a streamed command, as servoj makes it.

    The command of step i reaches the controller ``command_delay_cycles`` later and
    passes two first-order filters: servoj's look-ahead (time constant
    ``servo_lookahead_time * servo_lag_per_lookahead``) and its proportional gain
    (1 / ``servo_gain``). On a ramp the target lags the command by
    ``config.servo_lag``. Before the stream starts the target is the arm's position.

    Parameters
    ----------
    q_cmd : array, shape (n_steps, 6)
        Commanded positions; row 0 is the state before the motion.
    start : array, shape (6,)
    config : SimConfig

    Returns
    -------
    q_target : array, shape (n_steps, 6); row 0 is ``start``.
    """
    n_steps = q_cmd.shape[0]
    delay = config.command_delay_cycles
    held = q_cmd[np.clip(np.arange(1, n_steps) - delay, 0, None)]
    held[: max(0, delay - 1)] = start  # nothing has arrived yet: the target stays where the arm is
    # Imported here: scipy.signal takes 1.5 s to import, and only the UR profiles filter.
    from scipy.signal import lfilter

    out = np.empty_like(q_cmd)
    out[0] = start
    x = held
    for tau in config.servo_time_constants:
        # Backward Euler, y[k] = y[k-1] + dt / tau (x[k] - y[k]): its lag behind a sampled ramp
        # (and the mean delay of its step response) is tau exactly, so the target lags by
        # config.servo_lag. exp(-dt / tau) lags by ~tau - dt / 2: 30.7 ms instead of 35 ms at 125 Hz.
        alpha = tau / (tau + config.control_dt)
        x, _ = lfilter([1.0 - alpha], [1.0, -alpha], x, axis=0, zi=(alpha * start)[None, :])
    out[1:] = x
    return out


def _lag_taps(config: SimConfig) -> tuple[int, float]:
    """(k, a): the reference at step i is (1 - a) * target[i - k] + a * target[i - k - 1]."""
    steps = config.tracking_lag / config.control_dt
    k = int(math.floor(steps))
    return k, steps - k


def tracking_reference(q_t: np.ndarray, config: SimConfig) -> np.ndarray:
    """What the UR profiles' joint loop follows: the controller's target ``tracking_lag`` late.

    The target (one row per control step, row 0 where the arm rests) is delayed by
    ``config.tracking_lag`` with linear interpolation between control steps; before the
    first row it is held at row 0. With no lag it is the target itself.

    Parameters
    ----------
    q_t : array, shape (n_steps, 6)
    config : SimConfig

    Returns
    -------
    array, shape (n_steps, 6)
    """
    if config.tracking_lag == 0:
        return q_t
    k, a = _lag_taps(config)
    index = np.arange(q_t.shape[0])
    out = (1.0 - a) * q_t[np.clip(index - k, 0, None)] + a * q_t[np.clip(index - k - 1, 0, None)]
    out[index - k <= 0] = q_t[0]  # both taps before the stream: the start itself ((1 - a) x + a x may not be x)
    return out


def _delayed_row(targets: list[np.ndarray], count: int, config: SimConfig) -> np.ndarray:
    """The last row of :func:`tracking_reference` over the ``count`` targets streamed so far.

    ``targets`` holds the first of them (held before the stream) and at least the last
    k + 2 (the rows between may have been dropped)."""
    k, a = _lag_taps(config)
    last = count - 1
    if last - k <= 0:
        return targets[0]

    def row(j: int) -> np.ndarray:
        return targets[0] if j <= 0 else targets[len(targets) - 1 - (last - j)]

    return (1.0 - a) * row(last - k) + a * row(last - k - 1)


def _reference(q_t: np.ndarray, qd_t: np.ndarray, qdd_t: np.ndarray, config: SimConfig
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The joint loop's reference and its backward differences (the target's own with no lag)."""
    if config.tracking_lag == 0:
        return q_t, qd_t, qdd_t
    q_r = tracking_reference(q_t, config)
    qd_r, qdd_r = _target_derivatives(q_r, config.control_dt)
    return q_r, qd_r, qdd_r


def _target_derivatives(q_t: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Backward differences of the controller's target: velocity and acceleration, row 0 zero."""
    qd_t = np.zeros_like(q_t)
    qd_t[1:] = np.diff(q_t, axis=0) / dt
    qdd_t = np.zeros_like(q_t)
    qdd_t[1:] = np.diff(qd_t, axis=0) / dt
    return qd_t, qdd_t


def _acceleration_stop(qdd_t: np.ndarray, config: SimConfig) -> ProtectiveStop | None:
    """The first step whose target breaks the joint acceleration limit."""
    over = np.abs(qdd_t) > config.max_joint_acceleration
    if not over.any():
        return None
    step = int(np.argmax(over.any(axis=1)))
    joint = int(np.argmax(np.abs(qdd_t[step]) - config.max_joint_acceleration))
    return ProtectiveStop(reason="joint acceleration limit", step=step, time=step * config.control_dt,
                          joint=JOINT_NAMES[joint], value=float(qdd_t[step, joint]),
                          limit=float(config.max_joint_acceleration))


def _speed_stop(qd: np.ndarray, config: SimConfig) -> ProtectiveStop | None:
    """The first step where a joint of the arm (executed velocities ``qd``) breaks the joint speed limit."""
    over = np.abs(qd) > config.max_joint_speed
    if not over.any():
        return None
    step = int(np.argmax(over.any(axis=1)))
    joint = int(np.argmax(np.abs(qd[step]) - config.max_joint_speed))
    return ProtectiveStop(reason="joint speed limit", step=step, time=step * config.control_dt,
                          joint=JOINT_NAMES[joint], value=float(qd[step, joint]), limit=float(config.max_joint_speed))


class _ControllerModel:
    """What the UR controller knows: the arm with the declared payload, and its geometry.

    A second PyBullet client holds the model arm (inverse dynamics for the feedforward,
    inertia for the gains) and a floor plane; geometric checks reset this arm, never
    the simulated one.
    """

    _LINKS = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self._client = c = pybullet.connect(pybullet.DIRECT)
        self.robot = pybullet.loadURDF(
            payload_urdf(config.payload_declared_mass, config.payload_com), useFixedBase=True,
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE | pybullet.URDF_IGNORE_VISUAL_SHAPES, physicsClientId=c)
        pybullet.setGravity(0.0, 0.0, -config.gravity, physicsClientId=c)
        names, links = {}, {}
        for j in range(pybullet.getNumJoints(self.robot, physicsClientId=c)):
            info = pybullet.getJointInfo(self.robot, j, physicsClientId=c)
            names[info[1].decode()] = j
            links[info[12].decode()] = j
        self.joints = [names[n] for n in JOINT_NAMES]
        self.link_names = {v: k for k, v in links.items()}
        self.link_names[-1] = "base_link"
        moving = [links[n] for n in self._LINKS]
        chain = [-1, *moving]
        # Non-adjacent pairs of the kinematic chain (adjacent links touch at their joint).
        self.pairs = [(a, b) for i, a in enumerate(chain) for b in chain[i + 2 :]]
        self.moving = moving[1:]  # the shoulder link cannot reach the floor
        self.floor = None
        if math.isfinite(config.floor_height):
            shape = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=c)
            self.floor = pybullet.createMultiBody(0.0, shape, basePosition=[0, 0, config.floor_height],
                                                  physicsClientId=c)

    def close(self) -> None:
        if self._client is not None:
            pybullet.disconnect(physicsClientId=self._client)
            self._client = None

    def _set(self, q: np.ndarray) -> None:
        for k, j in enumerate(self.joints):
            pybullet.resetJointState(self.robot, j, float(q[k]), 0.0, physicsClientId=self._client)

    def gains(self, path: np.ndarray, samples: int = 16) -> tuple[list[float], list[float]]:
        """PD gains of a critically damped loop at ``servo_bandwidth`` for a motion along ``path``.

        Scaled per joint by the smallest inertia the joint feels along the path (sampled
        at ``samples`` poses), 1 / (M^-1)_jj, the inertia with the other joints free
        (<= M_jj): the explicit loop is then stable wherever the arm goes. Scaling by
        M_jj, or by the inertia at the start only, makes it chatter at 250 Hz once the
        arm comes to rest where it feels less inertia.

        Parameters
        ----------
        path : array, shape (n, 6)
        """
        path = np.asarray(path, dtype=float).reshape(-1, N_JOINTS)
        picks = np.unique(np.linspace(0, path.shape[0] - 1, min(samples, path.shape[0])).round().astype(int))
        inertia = np.full(N_JOINTS, np.inf)
        for q in path[picks]:
            mass = np.array(pybullet.calculateMassMatrix(self.robot, q.tolist(), physicsClientId=self._client))
            inertia = np.minimum(inertia, 1.0 / np.diag(np.linalg.inv(mass)))
        omega = 2.0 * math.pi * self.config.servo_bandwidth
        return (inertia * omega**2).tolist(), (inertia * 2.0 * omega).tolist()

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> list:
        """Torques (Nm) of the model arm along (q, qd, qdd), one row of 6 per step."""
        c, robot, calc = self._client, self.robot, pybullet.calculateInverseDynamics
        return [calc(robot, a, b, d, physicsClientId=c)
                for a, b, d in zip(q.tolist(), qd.tolist(), qdd.tolist(), strict=True)]

    def _contact(self, q: np.ndarray) -> tuple[str, str] | None:
        """(reason, detail) of the arm at q touching the floor or itself, else None."""
        c = self._client
        self._set(q)
        if self.floor is not None:
            for link in self.moving:
                if pybullet.getClosestPoints(self.robot, self.floor, 0.0, linkIndexA=link, physicsClientId=c):
                    return "floor contact", self.link_names[link]
        if self.config.self_collision:
            for a, b in self.pairs:
                if pybullet.getClosestPoints(self.robot, self.robot, 0.0, linkIndexA=a, linkIndexB=b,
                                             physicsClientId=c):
                    return "self-collision", f"{self.link_names[a]} / {self.link_names[b]}"
        return None

    def first_collision(self, q: np.ndarray, config: SimConfig) -> ProtectiveStop | None:
        """The first step of q (shape (n, 6)) in contact, checked every collision_check_period."""
        if self.floor is None and not config.self_collision:
            return None
        stride = max(1, int(round(config.collision_check_period * config.control_rate)))
        n = q.shape[0]
        checks = list(range(0, n, stride))
        if checks[-1] != n - 1:
            checks.append(n - 1)
        previous = -1
        for k in checks:
            if self._contact(q[k]) is not None:
                for step in range(previous + 1, k + 1):  # the first contact since the last clear check
                    hit = self._contact(q[step])
                    if hit is not None:
                        reason, detail = hit
                        return ProtectiveStop(reason=reason, step=step, time=step * config.control_dt,
                                              joint="", value=0.0, limit=config.floor_height
                                              if reason == "floor contact" else 0.0, detail=detail)
            previous = k
        return None
