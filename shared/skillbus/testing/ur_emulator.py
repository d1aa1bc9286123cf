"""A UR controller emulator that ur_rtde (PyPI ``ur-rtde``) connects to unchanged.

    python -m skillbus.testing.ur_emulator --host 127.0.0.2 --profile ur5-cb3 --ready-file /tmp/ur.ready

It serves, on the loopback address it is given (each emulator its own 127.0.0.N, so
tests run in parallel; the ports are ur_rtde's, fixed):

- RTDE on 30004: protocol version 2, the controller version, output and input recipes,
  start and pause, data packages at the controller's rate (125 Hz CB3, 500 Hz e-Series);
- the script ports 30001-30003: it recognises ur_rtde's control script (``def
  rtde_control():``) and runs its register protocol (rtde_control.script's main loop and
  ``process_cmd``) for moveJ, servoJ, servoStop and stopScript; it never executes URScript;
- the dashboard server on 29999: what RTDEControlInterface asks (PolyscopeVersion, stop,
  is in remote control, get serial number) and unlock protective stop.

Behind it the skillbus UR profile (:class:`skillbus.robot.profiles.SimConfig`, a
:class:`skillbus.robot.sim.UR5Sim`) executes the motion one control cycle at a time: a
servoJ stream passes the profile's command delay and servoj filters (with the stream's
own lookahead and gain) and the joint loop (:meth:`UR5Sim.joint_loop`); the joint speed
limit (on the arm's speed), the acceleration limit (on the target) and the geometric checks
protective-stop the arm, reported as a
real controller does (safety_mode 3, safety_status_bits bit 2, the program paused).
docs/robot.md ("The UR controller emulator") says which parts follow ur_rtde's source and
what a real controller may do differently.

While a servoJ stream runs, the emulator is in lockstep with its client by default: one
servoJ (of time t) advances the arm t / control period cycles, so a stream is executed as
:meth:`UR5Sim.execute` executes the same command, bit for bit, whatever the client's
timing jitter; a stream whose next command is late by more than ``lockstep_timeout``
advances on the wall clock with the last target, as a real controller does.

Faults a robot client must survive can be injected (the command line's options, the
same keywords of :func:`start_ur_emulator`):

- ``--max-joint-speed`` / ``--max-joint-acceleration``: the safety configuration's joint
  limits, at most the profile's (pi rad/s, 40 rad/s^2), as a real UR's safety settings
  lower them; a servoJ stream whose target exceeds them protective-stops mid-stream as at
  the profile's own limits (safety_mode 3, the program paused, servoJ then refused).
- ``--drop-after-servoj N``: the network drops (a cable pulled out) after the N-th servoJ
  of each servo stream: the emulator closes every client connection it holds at once
  (RTDE, script and dashboard) and forgets their input registers, the arm comes to rest
  as when its client is lost (the program keeps running), the error "network dropped
  after servoJ N (fault injected)" is logged, and it keeps listening, so a client can
  connect again at once (the cable plugged back in); with ``--drop-outage SECONDS`` it
  refuses connections that long first. ur_rtde 1.6.5 (tests/testing/test_ur_emulator.py,
  docs/robot.md): its control interface reconnects by itself when it can, stops the
  program it finds and uploads its script again; what servoJ returns meanwhile depends on
  which of its threads saw the drop first (False while its receive thread reconnects;
  True, or RuntimeError, where the servoJ's own failed send reconnects, and two
  reconnects at once can hang or crash its process). When it cannot reconnect, servoJ
  returns True forever (nothing is sent) and only ``isConnected()`` is False. Its
  receive interface does not reconnect by itself (``reconnect()`` does):
  ``isConnected()`` is False and its getters return the last values.
- ``--speed-scaling F`` (0 < F <= 1): the controller's speed scaling, RTDE's
  speed_scaling output (ur_rtde's getSpeedScaling; 0 in a protective stop), and
  ``--speed-slider F``: the pendant's speed slider, RTDE's target_speed_fraction
  (getTargetSpeedFraction). A real controller reports them apart, speed_scaling being
  its trajectory limiter's scaling, and moves at their product (ur_rtde's
  getSpeedScalingCombined). Both are only reported: the arm still executes at full
  speed, where a real controller slows the motion down by the product.

The RTDE outputs a client records are consistent with each other: robot_mode is RUNNING
(7) throughout; before a program and after it stops runtime_state is STOPPED (1), while
ur_rtde's control script runs PLAYING (2), and a protective stop pauses it (PAUSED, 4)
with safety_mode PROTECTIVE_STOP (3), speed_scaling 0 and the target at rest where the
arm stands (target_q = actual_q, target_qd = actual_qd = 0).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.robot.model import JOINT_NAMES, N_JOINTS
from skillbus.robot.profiles import ProtectiveStop, SimConfig, profile_defaults

__all__ = ["EmulatorConfig", "URControllerEmulator", "URPorts", "check_safety_limits", "emulator_sim_config",
           "free_loopback_host", "EXIT_ADDRESS_IN_USE",
           "run_emulator", "start_ur_emulator", "EmulatorProcess", "EMULATED_COMMANDS"]


@dataclass(frozen=True)
class URPorts:
    """ur_rtde's fixed ports."""

    rtde: int = 30004
    script: tuple[int, ...] = (30001, 30002, 30003)
    dashboard: int = 29999


# RTDE message types (UR's RTDE guide; ur_rtde include/ur_rtde/rtde.h RTDECommand).
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")

# RTDE field types -> struct format (big-endian, as the controller sends them).
_TYPE_FORMAT = {"DOUBLE": "d", "VECTOR6D": "6d", "VECTOR3D": "3d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
                "INT32": "i", "UINT32": "I", "UINT64": "Q", "UINT8": "B", "BOOL": "?"}

_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D", "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32",
    "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32", "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32", "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE", "ft_raw_wrench": "VECTOR6D",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    **{f"output_int_register_{i}": "INT32" for i in range(48)},
    **{f"output_double_register_{i}": "DOUBLE" for i in range(48)},
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
}

_INPUT_TYPES: dict[str, str] = {
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D", "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
}

# UR's robot, safety and runtime states (RTDE guide; ur_rtde's rtde_control_interface.h).
ROBOT_MODE_RUNNING = 7
JOINT_MODE_RUNNING = 253
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE_STOPPED = 1 << 2
SAFETY_BIT_STOPPED_DUE_TO_SAFETY = 1 << 10
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
RUNTIME_PAUSED = 4
ROBOT_STATUS_POWER_ON = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1

# rtde_control.script's register protocol (ur_rtde's RTDE::RobotCommand::Type and the
# script's signal_ready / signal_done_with_cmd).
CMD_NONE, CMD_MOVEJ, CMD_SERVOJ, CMD_SERVO_STOP, CMD_STOP_SCRIPT = 0, 1, 11, 16, 255
SCRIPT_READY, SCRIPT_DONE = 1, 2
#: The commands the emulator runs; the script's main loop treats these as real-time ones.
_REALTIME_COMMANDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58})
#: ur_rtde command number -> name, for the commands the emulator implements.
EMULATED_COMMANDS = {CMD_MOVEJ: "moveJ", CMD_SERVOJ: "servoJ", CMD_SERVO_STOP: "servoStop",
                     CMD_STOP_SCRIPT: "stopScript"}
#: How the control script announces itself (ur_rtde's ScriptClient::sendScript).
CONTROL_SCRIPT_HEAD = "def rtde_control():"
_SCRIPT_MARKERS = ("def process_cmd(cmd):", "def rtde_cmd():", "read_input_integer_reg(0)")

#: (major, minor, bugfix, build) of the emulated controller, and the PolyScope string.
CONTROLLER_VERSIONS = {"ur5-cb3": (3, 15, 7, 106331), "ur5e": (5, 11, 1, 108318)}


def emulator_sim_config(profile: str = "ur5-cb3", *, payload_mass: float | None = None,
                        servo_lag: float | None = None, **overrides: Any) -> SimConfig:
    """The SimConfig an emulated controller runs: a UR profile with the caller's changes.

    Parameters
    ----------
    profile : str
        ``ur5-cb3`` or ``ur5e``.
    payload_mass : float, optional
        kg at the flange (unknown to the controller's model unless ``payload_declared_mass``).
    servo_lag : float, optional
        Seconds from a servoj command to the controller's target on a ramp (the
        profile's ``servo_lag``), reached through ``servo_lag_per_lookahead``.
    **overrides
        Any other SimConfig field.
    """
    if profile not in CONTROLLER_VERSIONS:
        raise ValueError(f"emulated profile {profile!r}, expected one of {', '.join(CONTROLLER_VERSIONS)}")
    values = {**profile_defaults(profile), **overrides}
    if payload_mass is not None:
        values["payload_mass"] = payload_mass
    config = SimConfig(**values)
    if servo_lag is not None:
        rest = servo_lag - config.command_delay_cycles * config.control_dt - 1.0 / config.servo_gain
        if rest < 0:
            raise ValueError(f"servo lag {servo_lag * 1e3:g} ms is below the profile's command delay and gain "
                             f"({(servo_lag - rest) * 1e3:g} ms)")
        config = replace(config, servo_lag_per_lookahead=rest / config.servo_lookahead_time)
    return config


def check_safety_limits(profile: str, max_joint_speed: float | None = None,
                        max_joint_acceleration: float | None = None) -> None:
    """Refuse a safety limit a UR's safety settings cannot set: above the profile's or not positive.

    Raises
    ------
    ValueError
        Saying which limit was wrong and the range it must lie in.
    """
    if profile not in CONTROLLER_VERSIONS:
        raise ValueError(f"emulated profile {profile!r}, expected one of {', '.join(CONTROLLER_VERSIONS)}")
    defaults = profile_defaults(profile)
    for name, value, unit in (("max_joint_speed", max_joint_speed, "rad/s"),
                              ("max_joint_acceleration", max_joint_acceleration, "rad/s^2")):
        if value is None:
            continue
        top = float(defaults[name])
        if not (math.isfinite(value) and 0.0 < value <= top):
            raise ValueError(f"{name} {value!r} {unit}: a safety configuration lowers the {profile} profile's "
                             f"limit, expected a value in (0, {top:g}] {unit}")


def _check_faults(drop_after_servoj: int | None, speed_scaling: float, speed_slider: float,
                  drop_outage: float) -> None:
    if drop_after_servoj is not None and not (isinstance(drop_after_servoj, int) and drop_after_servoj >= 1):
        raise ValueError(f"drop_after_servoj is {drop_after_servoj!r}, expected a count of servoJ commands >= 1")
    if not (math.isfinite(drop_outage) and 0.0 <= drop_outage <= 600.0):
        raise ValueError(f"drop_outage is {drop_outage!r}, expected seconds in [0, 600]")
    for name, value in (("speed_scaling", speed_scaling), ("speed_slider", speed_slider)):
        if not (math.isfinite(value) and 0.0 < value <= 1.0):
            raise ValueError(f"{name} is {value!r}, expected a fraction of full speed in (0, 1]")


@dataclass
class EmulatorConfig:
    """What an emulated controller is.

    Attributes
    ----------
    host : str
        The loopback address it listens on (127.0.0.N).
    sim : SimConfig
        The arm behind it (a UR profile).
    start_q : tuple of 6 floats
        Where the arm rests when the controller starts (rad).
    servo_gain_path : array (n, 6), optional
        The poses whose smallest inertia sets the joint loop's gains for the next servoJ
        streams (UR5Sim.execute takes the whole controller target; a controller does
        not know a stream's future): by default the stream's start pose.
    lockstep : bool
        A servoJ stream advances one cycle per servoJ period received (see the module).
    lockstep_timeout : float
        Seconds a lockstep stream waits for its next command before it advances anyway,
        as a real controller would, with the last target. It is longer than a loaded test
        machine stalls a client: with 0.25 s, a 1.2 s stall of the robot worker's stream
        took its via-point error from 1.11 to 5.45 mrad (measured).
    settle_time : float
        Seconds the joint loop holds a finished motion's last target before the arm is
        taken at rest there.
    log : Path, optional
        Where the cycle log (npz) is written when the emulator stops.
    ports : URPorts
        The ports it serves (ur_rtde's).
    drop_after_servoj : int, optional
        Fault injection: the network drops after this many servoJ commands of each servo
        stream (every client connection is closed; see the module).
    drop_outage : float
        Seconds the controller then stays unreachable (connections refused), a cable
        pulled out and plugged back in later; 0: it accepts connections at once.
    speed_scaling : float
        The controller's speed scaling in (0, 1], reported as RTDE's speed_scaling (0 in a
        protective stop); the motion is not slowed down (a real controller slows it).
    speed_slider : float
        The pendant's speed slider in (0, 1], reported as RTDE's target_speed_fraction;
        the motion is not slowed down either.
    """

    host: str = "127.0.0.2"
    sim: SimConfig = field(default_factory=emulator_sim_config)
    start_q: tuple[float, ...] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    servo_gain_path: np.ndarray | None = None
    lockstep: bool = True
    lockstep_timeout: float = 2.0
    settle_time: float = 0.1
    log: Path | None = None
    ports: URPorts = field(default_factory=URPorts)
    drop_after_servoj: int | None = None
    speed_scaling: float = 1.0
    speed_slider: float = 1.0
    drop_outage: float = 0.0

    def __post_init__(self) -> None:
        if not self.sim.is_ur or self.sim.profile not in CONTROLLER_VERSIONS:
            raise ValueError(f"the emulator needs a UR profile ({', '.join(CONTROLLER_VERSIONS)}), "
                             f"not {self.sim.profile!r}")
        if len(self.start_q) != N_JOINTS:
            raise ValueError(f"start_q has {len(self.start_q)} values, expected {N_JOINTS}")
        _check_faults(self.drop_after_servoj, self.speed_scaling, self.speed_slider, self.drop_outage)

    @property
    def version(self) -> tuple[int, int, int, int]:
        return CONTROLLER_VERSIONS[self.sim.profile]


class _Motion:
    """A motion of the arm: a controller target stepped through the joint loop.

    ``kind`` is "movej" (a planned target, ``path``), "servo" (a servoJ stream through
    servoj's delay and filters) or "stop" (a deceleration of the target to rest).
    """

    def __init__(self, kind: str, loop: Any, q_t: np.ndarray, qd_t: np.ndarray) -> None:
        self.kind = kind
        self.loop = loop
        self.step = 0
        self.q_t = q_t.copy()
        self.qd_t = qd_t.copy()
        self.path: list[np.ndarray] = []
        self.commands: list[np.ndarray] = []  # servo: command of each cycle, [0] the start
        self.filters: list[np.ndarray] = []
        self.servo_params: tuple[float, float] = (0.0, 0.0)
        self.deceleration = 0.0
        self.settle_left = 0
        self.history: list[np.ndarray] = []  # executed q since the last geometric check
        self.done_signal = False  # the script waits for this motion (signal_done_with_cmd)
        self.servoj_count = 0  # servo: the servoJ commands of this stream the script processed


class URControllerEmulator:
    """The emulated controller: its servers, its control cycle and the arm behind it.

    Use :func:`run_emulator` (or the module's command line) to serve until a signal, or
    ``with URControllerEmulator(cfg) as emu:`` in a process that runs no ur_rtde client:
    ur_rtde's constructors hold the GIL while they wait for the controller.
    """

    def __init__(self, config: EmulatorConfig) -> None:
        from skillbus.robot.sim import UR5Sim

        self.config = config
        self.sim_config = config.sim
        self.dt = self.sim_config.control_dt
        self._sim = UR5Sim(self.sim_config)
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self._rtde_conns: list[_RTDEConnection] = []
        self._clients: set[socket.socket] = set()  # every accepted connection still open
        self._outage_count = 0  # network outages so far (fault injection)
        self._outage_end = 0.0  # when the last one ends (time.monotonic())
        # State the controller publishes.
        self.q = np.array(config.start_q, dtype=float)
        self.qd = np.zeros(N_JOINTS)
        self.q_target = self.q.copy()
        self.qd_target = np.zeros(N_JOINTS)
        self.qdd_target = np.zeros(N_JOINTS)
        self.cycle = 0
        self.safety_mode = SAFETY_MODE_NORMAL
        self.runtime_state = RUNTIME_STOPPED
        self.stop_event: ProtectiveStop | None = None
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self._fresh_servo = False
        self._pending: deque[tuple[_RTDEConnection, dict[str, Any]]] = deque()
        self._offset = 0  # the script's register offset (0 or 24)
        self._executing_cmd = False
        self._motion: _Motion | None = None
        self._script_wait: str | None = None  # the blocking command the script is in
        self._async_wr_count = 0
        self._async_op_id = 0
        self.errors: list[str] = []
        self._log: dict[str, list[Any]] = {k: [] for k in (
            "cycle", "timestamp", "q_target", "q", "qd", "safety_mode", "runtime_state", "motion", "motion_step")}

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> URControllerEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Bind every port, then start the control cycle and the servers."""
        host, ports = self.config.host, self.config.ports
        for port, handler in [(ports.rtde, self._serve_rtde), (ports.dashboard, self._serve_dashboard),
                              *[(p, self._serve_script) for p in ports.script]]:
            try:
                server = self._listen(port)
            except OSError as e:
                self.close()
                raise OSError(e.errno, f"ur-emulator: cannot listen on {host}:{port} ({e.strerror}); each emulator "
                              "needs its own loopback address (free_loopback_host())") from e
            self._spawn(self._accept_loop, server, port, handler)
        self._spawn(self._control_loop)

    def _listen(self, port: int) -> socket.socket:
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind((self.config.host, port))
        except OSError:
            server.close()
            raise
        server.listen(8)
        server.settimeout(0.2)
        with self._lock:
            self._servers.append(server)
        return server

    def close(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for t in self._threads:
            t.join(timeout=2.0)
        for s in self._servers:
            s.close()
        for c in list(self._rtde_conns):
            c.close()
        self._servers.clear()
        self._threads.clear()
        if self.config.log is not None:
            self.write_log(self.config.log)
        self._sim.close()

    def _spawn(self, target: Any, *args: Any) -> None:
        t = threading.Thread(target=target, args=args, daemon=True)
        t.start()
        self._threads.append(t)

    def log_arrays(self) -> dict[str, np.ndarray]:
        """The cycle log: one row per control cycle (positions in rad)."""
        with self._lock:
            return {k: np.array(v) for k, v in self._log.items()} | {"errors": np.array(self.errors, dtype=str)}

    def write_log(self, path: Path) -> None:
        arrays = self.log_arrays()
        tmp = Path(f"{path}.tmp.npz")
        np.savez(tmp, **arrays)  # type: ignore[arg-type]  # numpy stubs take the keyword allow_pickle for a name
        os.replace(tmp, path)

    # --------------------------------------------------------------- the servers
    def _accept_loop(self, server: socket.socket, port: int, handler: Any) -> None:
        seen = self._outage_count
        while not self._stop.is_set():
            if self._outage_count != seen:  # a network outage: refuse connections until it ends
                seen = self._outage_count
                with self._lock, contextlib.suppress(ValueError):
                    self._servers.remove(server)
                server.close()
                while not self._stop.is_set() and time.monotonic() < self._outage_end:
                    time.sleep(0.01)
                if self._stop.is_set():
                    return
                try:
                    server = self._listen(port)
                except OSError as e:
                    self._error(f"cannot listen on {self.config.host}:{port} again after the outage ({e})")
                    return
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._outage_count != seen:
                    continue
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients.add(conn)
            self._spawn(self._serve_client, handler, conn)

    def _serve_client(self, handler: Any, conn: socket.socket) -> None:
        try:
            handler(conn)
        finally:
            with self._lock:
                self._clients.discard(conn)
            with contextlib.suppress(OSError):
                conn.close()

    def _drop_network(self, count: int) -> None:
        """Fault injection: every client connection is cut at once; the servers keep listening.

        Each connection is shut down in both directions (its peer reads the end of the
        stream, its handler here returns and closes it); the servo stream stops as for a
        lost client. The RTDE connections are forgotten at once, as the controller closed
        them: a client that reconnects before their handlers return finds its input
        registers free, and no handler returning later stops the stream of a client
        connected since.
        """
        outage = self.config.drop_outage
        self._error(f"network dropped after servoJ {count} (fault injected): every client connection is closed"
                    + (f", connections are refused for {outage:g} s" if outage > 0 else ""))
        self._input_client_lost(report=False)
        for rc in self._rtde_conns:
            rc.abandon()
        self._rtde_conns.clear()
        if outage > 0:
            # Linux: shutting a listening socket down stops it listening (connections are refused) and
            # wakes its accept; its accept loop listens again when the outage ends.
            self._outage_end = time.monotonic() + outage
            self._outage_count += 1
            for server in list(self._servers):
                with contextlib.suppress(OSError):
                    server.shutdown(socket.SHUT_RDWR)
        for conn in list(self._clients):
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)

    def _error(self, message: str) -> None:
        with self._lock:
            self.errors.append(message)
        print(f"ur-emulator: {message}", file=sys.stderr, flush=True)

    def _serve_dashboard(self, conn: socket.socket) -> None:
        """The dashboard server (port 29999): one line in, one line out."""
        major, minor, bugfix, build = self.config.version
        with conn, conn.makefile("rwb") as f:
            f.write(b"Connected: Universal Robots Dashboard Server\n")
            f.flush()
            for raw in f:
                line = raw.decode(errors="replace").strip()
                reply = self._dashboard_reply(line, f"URSoftware {major}.{minor}.{bugfix}.{build} (emulated)")
                f.write((reply + "\n").encode())
                f.flush()
                if line == "quit":
                    return

    def _dashboard_reply(self, line: str, version: str) -> str:
        if line == "PolyscopeVersion":
            return version
        if line == "stop":
            with self._lock:
                self._end_program("dashboard stop")
            return "Stopped"
        if line == "is in remote control":
            return "true"
        if line == "get serial number":
            return "20235500001"
        if line == "robotmode":
            return "Robotmode: RUNNING"
        if line == "safetymode" or line == "safetystatus":
            with self._lock:
                stopped = self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP
            return f"Safetymode: {'PROTECTIVE_STOP' if stopped else 'NORMAL'}"
        if line == "programState":
            with self._lock:
                return "PLAYING rtde_control" if self.runtime_state == RUNTIME_PLAYING else "STOPPED <unnamed>"
        if line == "unlock protective stop":
            with self._lock:
                if self.safety_mode != SAFETY_MODE_PROTECTIVE_STOP:
                    return "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of " \
                           "protective stop before unlocking"
                self.safety_mode = SAFETY_MODE_NORMAL
                self.stop_event = None
                self._end_program("protective stop unlocked")
            return "Protective stop releasing"
        if line == "close safety popup":
            return "closing safety popup"
        if line == "quit":
            return "Disconnected"
        self._error(f"dashboard command {line!r} is not emulated")
        return f"could not understand: '{line}'"

    def _serve_script(self, conn: socket.socket) -> None:
        """A script port: collect a script program, recognise ur_rtde's control script."""
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    conn.settimeout(0.2)
                    chunk = conn.recv(65536)
                except TimeoutError:
                    chunk = None
                except OSError:
                    return
                if chunk == b"":
                    break
                if chunk:
                    buf += chunk
                text = buf.decode(errors="replace")
                if text.lstrip().startswith("def ") and "\nend\n" in text:
                    end = text.index("\nend\n") + len("\nend\n")
                    self._load_script(text[:end])
                    buf = text[end:].encode()
                elif buf and not text.lstrip().startswith("def ") and text.endswith("\n"):
                    self._error(f"script command {text.strip()[:60]!r} is not emulated (only ur_rtde's "
                                "control script is)")
                    buf = b""

    def _load_script(self, script: str) -> None:
        head = script.lstrip().splitlines()[0].strip()
        if head != CONTROL_SCRIPT_HEAD or not all(m in script for m in _SCRIPT_MARKERS):
            self._error(f"script {head!r} is not ur_rtde's control script; the emulator runs only that "
                        "script's register protocol, never URScript")
            return
        offset = 0
        for line in script.splitlines():
            if line.strip().startswith("global reg_offset_int ="):
                value = line.split("=", 1)[1].split("#", 1)[0].strip()
                offset = int(value or "0")
        with self._lock:
            if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
                self._error("a program cannot start while the arm is protective-stopped (unlock it first)")
                return
            self._end_program("new program")
            self._offset = offset
            self.runtime_state = RUNTIME_PLAYING
            self._executing_cmd = False
            self._script_wait = None
            self._write_async_progress(-1)  # reset_async_progress()
            self._set_out(0, SCRIPT_READY)  # signal_ready()

    def _serve_rtde(self, conn: socket.socket) -> None:
        rc = _RTDEConnection(conn)
        with self._lock:
            self._rtde_conns.append(rc)
        try:
            while not self._stop.is_set():
                message = rc.read_message(self._stop)
                if message is None:
                    break
                kind, payload = message
                self._rtde_message(rc, kind, payload)
        except ConnectionResetError:
            pass  # the client closed its socket with packages unread (ur_rtde's disconnect may): it is gone
        except (OSError, struct.error, ValueError) as e:
            if not self._stop.is_set():
                self._error(f"RTDE connection failed: {e}")
        finally:
            with self._lock:
                if rc in self._rtde_conns:  # not yet dropped (_drop_network)
                    self._rtde_conns.remove(rc)
                    if rc.inputs:
                        self._input_client_lost()
            rc.close()

    def _rtde_message(self, rc: _RTDEConnection, kind: int, payload: bytes) -> None:
        if kind == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            rc.send(kind, struct.pack(">B", 1 if version in (1, 2) else 0))
        elif kind == RTDE_GET_URCONTROL_VERSION:
            rc.send(kind, struct.pack(">IIII", *self.config.version))
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (frequency,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode().split(",") if n]
            types = [_OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            missing = [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"]
            if missing:
                self._error(f"RTDE outputs not emulated: {', '.join(missing)} (answered NOT_FOUND)")
            rc.outputs = (names, types) if not missing else None
            rc.period = max(1, round(self.sim_config.control_rate / frequency)) if frequency > 0 else 1
            rc.send(kind, struct.pack(">B", 1) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in payload.decode().split(",") if n]
            types = [_INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            with self._lock:
                used = {n for c in self._rtde_conns if c is not rc for recipe in c.inputs.values() for n in recipe[0]}
            types = ["IN_USE" if n in used and t != "NOT_FOUND" else t for n, t in zip(names, types, strict=True)]
            bad = [f"{n} ({t})" for n, t in zip(names, types, strict=True) if t in ("NOT_FOUND", "IN_USE")]
            recipe_id = len(rc.inputs) + 1
            if bad:
                self._error(f"RTDE inputs refused: {', '.join(bad)}")
                rc.send(kind, struct.pack(">B", 0) + ",".join(types).encode())
                return
            rc.inputs[recipe_id] = (names, types)
            rc.send(kind, struct.pack(">B", recipe_id) + ",".join(types).encode())
        elif kind == RTDE_CONTROL_PACKAGE_START:
            ok = rc.outputs is not None or bool(rc.inputs)
            rc.send(kind, struct.pack(">B", 1 if ok else 0))
            rc.started = ok
        elif kind == RTDE_CONTROL_PACKAGE_PAUSE:
            rc.started = False
            rc.send(kind, struct.pack(">B", 1))
        elif kind == RTDE_DATA_PACKAGE:
            recipe_id = payload[0]
            if recipe_id not in rc.inputs:
                self._error(f"RTDE data package for unknown input recipe {recipe_id}")
                return
            names, types = rc.inputs[recipe_id]
            fmt = ">" + "".join(_TYPE_FORMAT[t] for t in types)
            values = struct.unpack(fmt, payload[1 : 1 + struct.calcsize(fmt)])
            with self._wake:
                self._pending.append((rc, _group(names, types, values)))
                self._wake.notify_all()
        elif kind == RTDE_TEXT_MESSAGE:
            pass
        else:
            self._error(f"RTDE message type {kind} is not emulated")

    def _input_client_lost(self, report: bool = True) -> None:
        """The RTDE client that wrote the input registers is gone: stop the arm, clear the registers."""
        self._pending.clear()
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        if self._motion is not None and self._motion.kind == "servo":
            self._begin_stop(10.0)
            if report:
                self._error("the RTDE client writing the input registers disconnected: the servo stream is stopped")

    # ------------------------------------------------------------- registers
    def _set_out(self, reg: int, value: int) -> None:
        self.out_int[reg + self._offset] = value

    def _in_int(self, reg: int) -> int:
        return self.in_int[reg + self._offset]

    def _in_double(self, reg: int) -> float:
        return self.in_double[reg + self._offset]

    def _write_async_progress(self, value: int) -> None:
        """rtde_control.script's write_async_progress_register."""
        self._async_wr_count = 0 if self._async_wr_count + 1 > 127 else self._async_wr_count + 1
        if value == 0:
            self._async_op_id = 0 if self._async_op_id + 1 > 127 else self._async_op_id + 1
        reg = self._async_wr_count * 65536 + self._async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self._set_out(2, reg)

    def _apply(self, values: dict[str, Any]) -> None:
        for name, value in values.items():
            if name.startswith("input_int_register_"):
                self.in_int[int(name.rsplit("_", 1)[1])] = int(value)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(value)

    # ------------------------------------------------------------ the control cycle
    def _control_loop(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            with self._wake:
                if self._lockstep_stream():
                    deadline = time.monotonic() + self.config.lockstep_timeout
                    while not self._stop.is_set() and not self._pending_servo() and time.monotonic() < deadline:
                        self._wake.wait(timeout=max(0.0, deadline - time.monotonic()))
                    next_tick = time.monotonic()
                else:
                    delay = next_tick - time.monotonic()
                    if delay > 0:
                        self._wake.wait(timeout=delay)
                        if self._lockstep_stream() or next_tick > time.monotonic():
                            continue  # woken early: a stream may have started
                if self._stop.is_set():
                    return
                self._cycle()
                packets = [(c, self._output(c)) for c in self._rtde_conns if c.started and c.outputs is not None
                           and self.cycle % c.period == 0]
            for c, data in packets:
                try:
                    c.send(RTDE_DATA_PACKAGE, data)
                except OSError:
                    c.abandon()
            next_tick += self.dt
            if next_tick < time.monotonic() - 10 * self.dt:  # fell behind: do not catch up in a burst
                next_tick = time.monotonic()

    def _lockstep_stream(self) -> bool:
        """A lockstep servo stream waits for the command of its next cycle."""
        m = self._motion
        return (self.config.lockstep and m is not None and m.kind == "servo" and self.runtime_state == RUNTIME_PLAYING
                and any(c.inputs for c in self._rtde_conns))

    def _pending_servo(self) -> bool:
        m = self._motion
        return bool(self._pending) or (m is not None and len(m.commands) > m.step + 1)

    def _cycle(self) -> None:
        """One control cycle: the inputs, the script's main loop, the arm, the log."""
        # 1. Input packages, in order: in a lockstep stream, up to the next servoJ.
        servo_key = f"input_int_register_{self._offset}"
        self._fresh_servo = False
        m = self._motion
        ahead = m is not None and m.kind == "servo" and len(m.commands) > m.step + 1
        while self._pending and not (self.config.lockstep and ahead):
            _, values = self._pending.popleft()
            self._apply(values)
            if values.get(servo_key) == CMD_SERVOJ:
                self._fresh_servo = True
                if self.config.lockstep:
                    break
        # 2. The control script (rtde_control.script's main loop).
        if self.runtime_state == RUNTIME_PLAYING and self._script_wait is None:
            self._script_step()
        # 3. The arm.
        motion = self._motion
        kind = "" if motion is None else motion.kind
        self._arm_step()
        if self._script_wait is not None and self._motion is None:
            self._script_wait = None
            self._set_out(0, SCRIPT_DONE)  # signal_done_with_cmd()
        self.cycle += 1
        log = self._log
        log["cycle"].append(self.cycle)
        log["timestamp"].append(self.cycle * self.dt)
        log["q_target"].append(self.q_target.copy())
        log["q"].append(self.q.copy())
        log["qd"].append(self.qd.copy())
        log["safety_mode"].append(self.safety_mode)
        log["runtime_state"].append(self.runtime_state)
        log["motion"].append(kind)
        log["motion_step"].append(-1 if motion is None else motion.step)

    def _script_step(self) -> None:
        cmd = self._in_int(0)
        if cmd in _REALTIME_COMMANDS:
            # A servoJ is taken once, in the cycle its package arrives; in the cycles
            # after it the servo thread keeps servoing to the last target.
            if cmd != CMD_SERVOJ or self._fresh_servo:
                self._process(cmd)
            if self.runtime_state == RUNTIME_PLAYING:
                self._set_out(0, SCRIPT_READY)
        elif cmd == CMD_NONE:
            self._executing_cmd = False
            self._set_out(0, SCRIPT_READY)
        elif not self._executing_cmd:
            self._executing_cmd = True
            self._process(cmd)

    def _process(self, cmd: int) -> None:
        """rtde_control.script's process_cmd for the emulated commands."""
        if cmd == CMD_MOVEJ:
            q = np.array([self._in_double(i) for i in range(6)])
            speed, acceleration = self._in_double(6), self._in_double(7)
            if self._in_int(1) == 1:
                self._fail(cmd, "asynchronous moveJ")
                return
            self._begin_movej(q, speed, acceleration)
            self._script_wait = "movej"
        elif cmd == CMD_SERVOJ:
            q = np.array([self._in_double(i) for i in range(6)])
            t, lookahead, gain = self._in_double(8), self._in_double(9), self._in_double(10)
            self._servo(q, t, lookahead, gain)
        elif cmd == CMD_SERVO_STOP:
            if self._motion is not None and self._motion.kind == "servo":
                self._begin_stop(self._in_double(0))
                self._script_wait = "servo_stop"
            else:
                self._set_out(0, SCRIPT_DONE)
        elif cmd == CMD_STOP_SCRIPT:
            self._end_program("stopScript")
        else:
            self._fail(cmd, f"command {cmd}")

    def _fail(self, cmd: int, what: str) -> None:
        self._error(f"{what} is not emulated (emulated: {', '.join(EMULATED_COMMANDS.values())}); the program "
                    "stops, as a script error stops it on a controller")
        self._end_program(f"unsupported command {cmd}")

    def _end_program(self, why: str) -> None:
        """The program stops (stopScript, dashboard stop, a new program): the arm comes to rest."""
        if self._motion is not None and self._motion.kind in ("servo", "movej"):
            self._begin_stop(10.0)
        self._script_wait = None
        if self.runtime_state != RUNTIME_STOPPED:
            self.runtime_state = RUNTIME_STOPPED

    # ---------------------------------------------------------------- the arm
    def _begin_movej(self, goal: np.ndarray, speed: float, acceleration: float) -> None:
        """movej: the controller plans a synchronised trapezoidal joint motion (the leading
        joint at ``speed`` and ``acceleration``) and its joint loop tracks it."""
        path = _trapezoid(self.q_target, goal, speed, acceleration, self.dt)
        gain_path = np.array([self.q_target, *path])
        motion = _Motion("movej", self._sim.joint_loop(self.q, gain_path, self.qd), self.q_target, self.qd_target)
        motion.path = list(path)
        motion.settle_left = max(1, round(self.config.settle_time / self.dt))
        self._motion = motion

    def _servo(self, q: np.ndarray, t: float, lookahead: float, gain: float) -> None:
        m = self._motion
        if m is None or m.kind != "servo":
            gain_path = self.config.servo_gain_path
            gain_path = np.array([self.q]) if gain_path is None else gain_path
            m = _Motion("servo", self._sim.joint_loop(self.q, gain_path, self.qd), self.q_target, self.qd_target)
            m.commands = [self.q_target.copy()]
            m.filters = [self.q_target.copy(), self.q_target.copy()]
            self._motion = m
        m.servo_params = (lookahead, gain)
        cycles = max(1, round(t / self.dt)) if t > 0 else 1
        m.commands.extend([q.copy()] * cycles)
        m.servoj_count += 1
        if m.servoj_count == self.config.drop_after_servoj:
            self._drop_network(m.servoj_count)

    def _begin_stop(self, deceleration: float) -> None:
        m = self._motion
        if m is None:
            return
        m.kind = "stop"
        m.deceleration = deceleration if deceleration > 0 else 10.0
        m.settle_left = max(1, round(self.config.settle_time / self.dt))

    def _arm_step(self) -> None:
        m = self._motion
        if m is None or self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
            return
        cfg = self.sim_config
        dt = self.dt
        q_prev, qd_prev = m.q_t, m.qd_t
        if m.kind == "servo":
            k = m.step + 1
            index = max(k - cfg.command_delay_cycles, 0)
            x = m.commands[min(index, len(m.commands) - 1)]
            lookahead, gain = m.servo_params
            taus = replace(cfg, servo_lookahead_time=lookahead, servo_gain=gain).servo_time_constants
            for j, tau in enumerate(taus):
                alpha = tau / (tau + dt)
                m.filters[j] = (1.0 - alpha) * x + alpha * m.filters[j]  # servo_target's backward Euler
                x = m.filters[j]
            q_t = x
        elif m.kind == "movej" and m.path:
            q_t = m.path.pop(0)
        elif m.kind == "stop" and np.any(qd_prev != 0):
            speed = np.abs(qd_prev)
            v = np.sign(qd_prev) * np.maximum(speed - m.deceleration * dt, 0.0)
            q_t = q_prev + v * dt
        else:  # the target is at rest: hold it, then take the arm at rest there
            q_t = q_prev
            m.settle_left -= 1
            if m.settle_left <= 0:
                self.q, self.qd = q_t.copy(), np.zeros(N_JOINTS)
                self.q_target, self.qd_target, self.qdd_target = q_t.copy(), np.zeros(N_JOINTS), np.zeros(N_JOINTS)
                self._motion = None
                return
        qd_t = (q_t - q_prev) / dt
        qdd_t = (qd_t - qd_prev) / dt
        m.step += 1
        self.q_target, self.qd_target, self.qdd_target = q_t, qd_t, qdd_t
        stop = _limit(qdd_t, cfg, m.step)
        q, qd, _ = m.loop.step(q_prev, q_t, qd_t, qdd_t)
        m.q_t, m.qd_t = q_t, qd_t
        self.q, self.qd = q, qd
        m.history.append(q)
        if stop is None:
            stop = _speed_limit(qd, cfg, m.step)
        if stop is None:
            stop = self._geometric_check(m)
        if stop is not None:
            self._protective_stop(stop)

    def _geometric_check(self, m: _Motion) -> ProtectiveStop | None:
        """UR5Sim.execute's checks every collision_check_period of the motion; the first
        contact since the last clear check is the stop, and the arm stands there."""
        cfg = self.sim_config
        stride = max(1, int(round(cfg.collision_check_period * cfg.control_rate)))
        if m.step % stride != 0:
            return None
        history, m.history = m.history, []
        if m.loop.contact(history[-1]) is None:
            return None
        first = m.step - len(history) + 1
        for offset, q in enumerate(history):
            hit = m.loop.contact(q)
            if hit is not None:
                self.q = q.copy()
                return replace(hit, step=first + offset, time=(first + offset) * self.dt)
        return None

    def _protective_stop(self, stop: ProtectiveStop) -> None:
        """As a controller: the arm stands still, safety_mode PROTECTIVE_STOP, the program paused."""
        self.stop_event = stop
        self.qd = np.zeros(N_JOINTS)
        # The arm stands: the controller's target is where it stands, at rest.
        self.q_target, self.qd_target, self.qdd_target = self.q.copy(), np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
        if self.runtime_state == RUNTIME_PLAYING:
            self.runtime_state = RUNTIME_PAUSED
        self._motion = None
        self._script_wait = None
        self._pending.clear()
        self._error(f"protective stop: {stop.describe()}")

    # ------------------------------------------------------------------ outputs
    def _output(self, rc: _RTDEConnection) -> bytes:
        assert rc.outputs is not None
        names, types = rc.outputs
        values: list[Any] = []
        for name in names:
            v = self._field(name)
            if isinstance(v, (list, tuple, np.ndarray)):
                values.extend(float(x) if _TYPE_FORMAT[_OUTPUT_TYPES[name]].endswith("d") else int(x) for x in v)
            else:
                values.append(v)
        fmt = ">B" + "".join(_TYPE_FORMAT[t] for t in types)
        return struct.pack(fmt, 1, *values)

    def _field(self, name: str) -> Any:
        cfg = self.sim_config
        stopped = self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP
        running = self.runtime_state == RUNTIME_PLAYING
        simple: dict[str, Any] = {
            "timestamp": self.cycle * self.dt,
            "target_q": self.q_target, "target_qd": self.qd_target, "target_qdd": self.qdd_target,
            "actual_q": self.q, "actual_qd": self.qd,
            "robot_mode": ROBOT_MODE_RUNNING, "joint_mode": [JOINT_MODE_RUNNING] * N_JOINTS,
            "safety_mode": self.safety_mode, "safety_status": self.safety_mode,
            "runtime_state": self.runtime_state,
            "robot_status_bits": ROBOT_STATUS_POWER_ON | (ROBOT_STATUS_PROGRAM_RUNNING if running else 0),
            "safety_status_bits": (SAFETY_BIT_PROTECTIVE_STOPPED | SAFETY_BIT_STOPPED_DUE_TO_SAFETY) if stopped
            else SAFETY_BIT_NORMAL,
            "speed_scaling": 0.0 if stopped else self.config.speed_scaling,
            "target_speed_fraction": self.config.speed_slider,
            "joint_temperatures": [30.0] * N_JOINTS, "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
            "actual_execution_time": 0.5, "payload": cfg.payload_declared_mass,
            "payload_cog": list(cfg.payload_com), "actual_tool_accelerometer": [0.0, 0.0, -9.81],
        }
        if name in simple:
            return simple[name]
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_int_register_"):
            return self.in_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_double_register_"):
            return self.in_double[int(name.rsplit("_", 1)[1])]
        kind = _OUTPUT_TYPES[name]
        return {"VECTOR6D": [0.0] * 6, "VECTOR3D": [0.0] * 3, "VECTOR6INT32": [0] * 6, "DOUBLE": 0.0}.get(kind, 0)


def _group(names: list[str], types: list[str], values: tuple[Any, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    i = 0
    for name, kind in zip(names, types, strict=True):
        n = int(_TYPE_FORMAT[kind][0]) if _TYPE_FORMAT[kind][0].isdigit() else 1
        out[name] = values[i] if n == 1 else values[i : i + n]
        i += n
    return out


def _limit(qdd_t: np.ndarray, cfg: SimConfig, step: int) -> ProtectiveStop | None:
    """UR5Sim.execute's acceleration limit on the controller's target at one step."""
    over = np.abs(qdd_t) > cfg.max_joint_acceleration
    if not over.any():
        return None
    joint = int(np.argmax(np.abs(qdd_t) - cfg.max_joint_acceleration))
    return ProtectiveStop(reason="joint acceleration limit", step=step, time=step * cfg.control_dt,
                          joint=JOINT_NAMES[joint], value=float(qdd_t[joint]), limit=float(cfg.max_joint_acceleration))


def _speed_limit(qd: np.ndarray, cfg: SimConfig, step: int) -> ProtectiveStop | None:
    """UR5Sim.execute's joint speed limit on the arm's joint speeds at one step."""
    over = np.abs(qd) > cfg.max_joint_speed
    if not over.any():
        return None
    joint = int(np.argmax(np.abs(qd) - cfg.max_joint_speed))
    return ProtectiveStop(reason="joint speed limit", step=step, time=step * cfg.control_dt,
                          joint=JOINT_NAMES[joint], value=float(qd[joint]), limit=float(cfg.max_joint_speed))


def _trapezoid(start: np.ndarray, goal: np.ndarray, speed: float, acceleration: float, dt: float
               ) -> list[np.ndarray]:
    """movej's target from ``start`` to ``goal``, one row per control step after ``start``."""
    delta = goal - start
    distance = float(np.max(np.abs(delta)))
    if distance == 0.0:
        return [goal.copy()]
    speed, acceleration = max(speed, 1e-6), max(acceleration, 1e-6)
    if distance < speed**2 / acceleration:  # triangular: the leading joint never reaches speed
        t_acc = math.sqrt(distance / acceleration)
        peak, t_total = acceleration * t_acc, 2.0 * t_acc
    else:
        t_acc = speed / acceleration
        peak, t_total = speed, distance / speed + t_acc
    n = max(1, math.ceil(t_total / dt - 1e-9))
    rows = []
    for k in range(1, n + 1):
        t = min(k * dt, t_total)
        if t < t_acc:
            s = 0.5 * acceleration * t**2
        elif t <= t_total - t_acc:
            s = 0.5 * acceleration * t_acc**2 + peak * (t - t_acc)
        else:
            s = distance - 0.5 * acceleration * (t_total - t) ** 2
        rows.append(start + delta * (s / distance))
    rows[-1] = goal.copy()
    return rows


class _RTDEConnection:
    """One RTDE client: its recipes and a lock for the messages it is sent."""

    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.buffer = b""
        self.outputs: tuple[list[str], list[str]] | None = None
        self.inputs: dict[int, tuple[list[str], list[str]]] = {}
        self.period = 1
        self.started = False
        self._send_lock = threading.Lock()
        self._closed = False

    def read_message(self, stop: threading.Event) -> tuple[int, bytes] | None:
        self.conn.settimeout(0.2)
        while True:
            if len(self.buffer) >= 3:
                (size,) = struct.unpack(">H", self.buffer[:2])
                if size < 3:
                    raise ValueError(f"RTDE message of size {size}, expected >= 3")
                if len(self.buffer) >= size:
                    kind, payload = self.buffer[2], self.buffer[3:size]
                    self.buffer = self.buffer[size:]
                    return kind, payload
            if stop.is_set():
                return None
            try:
                chunk = self.conn.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return None
            self.buffer += chunk

    def send(self, kind: int, payload: bytes) -> None:
        with self._send_lock:
            if not self._closed:
                self.conn.sendall(struct.pack(">HB", 3 + len(payload), kind) + payload)

    def abandon(self) -> None:
        """Send no more and end the connection; its reader (which closes it) then sees the end."""
        self._closed = True
        with contextlib.suppress(OSError):
            self.conn.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self.conn.close()


# ---------------------------------------------------------------- running it
def free_loopback_host(ports: URPorts | None = None, first: int = 2) -> str:
    """A 127.0.0.N whose ur_rtde ports are all free (N from ``first``)."""
    ports = ports or URPorts()
    for n in range(first, 255):
        host = f"127.0.0.{n}"
        ok = True
        for port in (ports.rtde, ports.dashboard, *ports.script):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    ok = False
                    break
        if ok:
            return host
    raise OSError("no loopback address 127.0.0.2-254 has ur_rtde's ports free")


def run_emulator(config: EmulatorConfig, ready_file: Path | None = None) -> None:
    """Serve until SIGTERM or SIGINT; then write the log (if configured) and return."""
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    with URControllerEmulator(config):
        if ready_file is not None:
            tmp = Path(f"{ready_file}.tmp")
            tmp.write_text(f"{config.host}\n")
            os.replace(tmp, ready_file)
        done.wait()


@dataclass
class EmulatorProcess:
    """An emulator started by :func:`start_ur_emulator`."""

    host: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def stop(self) -> dict[str, np.ndarray]:
        """Stop the emulator and return its cycle log."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            self.process.wait(timeout=20)
        with np.load(self.log_path) as data:
            return {k: data[k] for k in data.files}


@contextlib.contextmanager
def start_ur_emulator(workdir: Path, *, host: str | None = None, profile: str = "ur5-cb3",
                      start_q: np.ndarray | None = None, servo_gain_path: np.ndarray | None = None,
                      payload_mass: float | None = None, servo_lag: float | None = None,
                      max_joint_speed: float | None = None, max_joint_acceleration: float | None = None,
                      drop_after_servoj: int | None = None, speed_scaling: float = 1.0,
                      speed_slider: float = 1.0, drop_outage: float = 0.0, timeout: float = 30.0) -> Iterator[EmulatorProcess]:
    """Start an emulator as a process (ur_rtde's clients then run in the caller's).

    Parameters
    ----------
    workdir : Path
        Where its ready file, cycle log and gain path go.
    host : str, optional
        The loopback address (default: a free one, :func:`free_loopback_host`).
    profile : str
        ``ur5-cb3`` or ``ur5e``.
    start_q, servo_gain_path :
        As :class:`EmulatorConfig`'s.
    payload_mass, servo_lag :
        As :func:`emulator_sim_config`'s.
    max_joint_speed, max_joint_acceleration : float, optional
        The safety configuration's joint limits (rad/s, rad/s^2), at most the profile's:
        a servoJ target beyond them protective-stops the arm.
    drop_after_servoj : int, optional
        Fault injection: the network drops after the N-th servoJ of each servo stream.
    drop_outage : float
        Seconds the controller then refuses connections (0: it accepts them at once).
    speed_scaling : float
        The controller's speed scaling in (0, 1] that RTDE's speed_scaling reports.
    speed_slider : float
        The pendant's speed slider in (0, 1] that RTDE's target_speed_fraction reports.
        Neither slows the motion down.
    timeout : float
        Seconds to wait for the emulator to listen.

    Yields
    ------
    EmulatorProcess
        Its host and process; ``stop()`` returns the cycle log.

    Notes
    -----
    An address chosen here may be taken by another process between the check and the
    emulator's bind (emulators of parallel tests): the emulator then says so
    (:data:`EXIT_ADDRESS_IN_USE`) and the next free address is tried, up to
    :data:`_HOST_ATTEMPTS` times. A ``host`` given is used or refused.
    """
    check_safety_limits(profile, max_joint_speed, max_joint_acceleration)
    _check_faults(drop_after_servoj, speed_scaling, speed_slider, drop_outage)
    workdir.mkdir(parents=True, exist_ok=True)
    args = ["--profile", profile]
    if start_q is not None:
        args += ["--start-q", *[repr(float(v)) for v in start_q]]
    if payload_mass is not None:
        args += ["--payload-mass", repr(payload_mass)]
    if servo_lag is not None:
        args += ["--servo-lag-ms", repr(servo_lag * 1e3)]
    if max_joint_speed is not None:
        args += ["--max-joint-speed", repr(float(max_joint_speed))]
    if max_joint_acceleration is not None:
        args += ["--max-joint-acceleration", repr(float(max_joint_acceleration))]
    if drop_after_servoj is not None:
        args += ["--drop-after-servoj", str(drop_after_servoj)]
    if drop_outage:
        args += ["--drop-outage", repr(float(drop_outage))]
    if speed_scaling != 1.0:
        args += ["--speed-scaling", repr(float(speed_scaling))]
    if speed_slider != 1.0:
        args += ["--speed-slider", repr(float(speed_slider))]
    first = 2
    for attempt in range(1, _HOST_ATTEMPTS + 1):
        chosen = host or free_loopback_host(first=first)
        ready, log = workdir / f"ur-emulator-{chosen}.ready", workdir / f"ur-emulator-{chosen}.npz"
        ready.unlink(missing_ok=True)
        cmd = [sys.executable, "-m", "skillbus.testing.ur_emulator", "--host", chosen, *args,
               "--ready-file", str(ready), "--log", str(log)]
        if servo_gain_path is not None:
            path = workdir / f"ur-emulator-{chosen}-gain-path.npy"
            np.save(path, np.asarray(servo_gain_path, dtype=float))
            cmd += ["--servo-gain-path", str(path)]
        process = subprocess.Popen(cmd)
        try:
            listening = _wait_until_ready(process, ready, chosen, timeout)
        except BaseException:
            _terminate(process)
            raise
        if listening:
            break
        if host is not None or attempt == _HOST_ATTEMPTS:
            raise RuntimeError(f"ur-emulator on {chosen} exited before it was ready: its address is in use"
                               + ("" if host is not None else f" ({attempt} free addresses tried, each taken "
                                                              "before the emulator could listen on it)"))
        first = int(chosen.rsplit(".", 1)[1]) + 1  # taken since it was found free: the next one
    try:
        yield EmulatorProcess(host=chosen, process=process, log_path=log)
    finally:
        _terminate(process)


#: How many free loopback addresses start_ur_emulator tries when the one it found is taken before the emulator binds it.
_HOST_ATTEMPTS = 5
#: The emulator's exit status when its address is in use (ur_rtde's ports taken on it).
EXIT_ADDRESS_IN_USE = 3


def _wait_until_ready(process: subprocess.Popen[bytes], ready: Path, host: str, timeout: float) -> bool:
    """Wait for an emulator's ready file: True once it listens, False if it exited because its address is
    in use; RuntimeError if it exited otherwise, TimeoutError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not ready.exists():
        if process.poll() is not None:
            if process.returncode == EXIT_ADDRESS_IN_USE:
                return False
            raise RuntimeError(f"ur-emulator on {host} exited with {process.returncode} before it was ready")
        if time.monotonic() > deadline:
            raise TimeoutError(f"ur-emulator on {host} not ready after {timeout:g} s")
        time.sleep(0.02)
    return True


def _terminate(process: subprocess.Popen[bytes]) -> None:
    """SIGTERM (the emulator writes its log), SIGKILL after 20 s."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.2", help="loopback address to listen on (127.0.0.N)")
    parser.add_argument("--profile", default="ur5-cb3", choices=sorted(CONTROLLER_VERSIONS))
    parser.add_argument("--payload-mass", type=float, default=None, help="kg at the flange")
    parser.add_argument("--servo-lag-ms", type=float, default=None, help="servoj's lag behind a ramp (ms)")
    parser.add_argument("--start-q", type=float, nargs=N_JOINTS, default=None, help="the arm's start pose (rad)")
    parser.add_argument("--servo-gain-path", type=Path, default=None,
                        help=".npy of poses (n, 6) whose smallest inertia sets a servo stream's joint-loop gains")
    parser.add_argument("--no-lockstep", action="store_true", help="servo streams advance on the wall clock only")
    faults = parser.add_argument_group("fault injection")
    faults.add_argument("--max-joint-speed", type=float, default=None, metavar="RAD_S",
                        help="the safety configuration's joint speed limit (rad/s), at most the profile's pi: "
                             "a servoJ target faster than it protective-stops the arm")
    faults.add_argument("--max-joint-acceleration", type=float, default=None, metavar="RAD_S2",
                        help="the safety configuration's joint acceleration limit (rad/s^2), at most the "
                             "profile's 40: a servoJ target beyond it protective-stops the arm")
    faults.add_argument("--drop-after-servoj", type=int, default=None, metavar="N",
                        help="the network drops after the N-th servoJ of each servo stream: every client "
                             "connection is closed at once, the arm comes to rest, new clients may connect")
    faults.add_argument("--drop-outage", type=float, default=0.0, metavar="SECONDS",
                        help="after a drop, connections are refused this long (the cable plugged back in "
                             "later; default 0: at once)")
    faults.add_argument("--speed-scaling", type=float, default=1.0, metavar="F",
                        help="the controller's speed scaling (0 < F <= 1) reported as RTDE's speed_scaling "
                             "(0 in a protective stop); the motion itself is not slowed (default 1)")
    faults.add_argument("--speed-slider", type=float, default=1.0, metavar="F",
                        help="the pendant's speed slider (0 < F <= 1) reported as RTDE's "
                             "target_speed_fraction; the motion itself is not slowed (default 1)")
    parser.add_argument("--ready-file", type=Path, default=None, help="written once every port listens")
    parser.add_argument("--log", type=Path, default=None, help="the cycle log (npz), written at exit")


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    check_safety_limits(args.profile, args.max_joint_speed, args.max_joint_acceleration)
    limits = {name: value for name, value in (("max_joint_speed", args.max_joint_speed),
                                              ("max_joint_acceleration", args.max_joint_acceleration))
              if value is not None}
    sim = emulator_sim_config(args.profile, payload_mass=args.payload_mass,
                              servo_lag=None if args.servo_lag_ms is None else args.servo_lag_ms / 1e3, **limits)
    kwargs: dict[str, Any] = {"drop_after_servoj": args.drop_after_servoj, "speed_scaling": args.speed_scaling,
                              "speed_slider": args.speed_slider,
                              "drop_outage": args.drop_outage}
    if args.start_q is not None:
        kwargs["start_q"] = tuple(args.start_q)
    if args.servo_gain_path is not None:
        kwargs["servo_gain_path"] = np.load(args.servo_gain_path)
    return EmulatorConfig(host=args.host, sim=sim, lockstep=not args.no_lockstep, log=args.log, **kwargs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ur-emulator", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args)
    except ValueError as e:
        parser.error(str(e))
    try:
        run_emulator(config, args.ready_file)
    except OSError as e:
        if e.errno != errno.EADDRINUSE:
            raise
        print(e, file=sys.stderr, flush=True)
        return EXIT_ADDRESS_IN_USE
    return 0


if __name__ == "__main__":
    sys.exit(main())
