"""Task files: the skill, the via-points, the cost, the simulator and the learner.

A task file is TOML (format in docs/tasks.md). Loading validates every field and names
the bad one ("learner.sigma is -0.1, expected a positive number"); an unknown key is an
error, never silently ignored.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from skillbus.errors import SkillbusError
from skillbus.primitives.promp import ViaPoint
from skillbus.robot.model import N_JOINTS
from skillbus.robot.profiles import PROFILES, SimConfig, profile_defaults
from skillbus.task.costs import CostWeights
from skillbus.task.params import LearnerParams
from skillbus.task.uncertainty import Uncertainty, parse_uncertainty

__all__ = ["TaskError", "SkillSpec", "PrompSpec", "ToolSpec", "CartesianTarget", "Task", "load_task", "parse_task",
           "SCHEMA_VERSION", "FRAMES"]

SCHEMA_VERSION = 1
#: Longest skill a task may describe (s): 75,000 control steps at 125 Hz, what a worker accepts.
MAX_DURATION = 600.0
#: Control steps a worker accepts (messages.LIMITS.max_steps).
MAX_CONTROL_STEPS = 75_000


class TaskError(SkillbusError, ValueError):
    """A task file is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class SkillSpec:
    """The demonstrated skill: where it starts and ends and how long it takes.

    ``n_demos``, ``demo_seed`` and ``demo_variation`` drive the simulated kinesthetic
    demonstrations (skillbus.demos.formats) used when no recorded demonstrations are given.
    """

    name: str
    start: tuple[float, ...]
    goal: tuple[float, ...]
    duration: float
    n_demos: int = 10
    demo_seed: int = 0
    demo_variation: float = 0.08


@dataclass(frozen=True)
class PrompSpec:
    n_basis: int = 31
    ridge: float = 1e-6
    prior_std: float = 0.01


@dataclass(frozen=True)
class ToolSpec:
    """The tool point Cartesian via-points refer to (the task file's ``[tool]`` table).

    ``tcp_offset``: metres from the flange (``tool0``) in the flange frame, as a UR
    controller's TCP setting (x, y, z; its orientation part is taken as zero here).
    """

    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


#: Frames a Cartesian via-point may be given in. ``base_link``: the URDF's (ROS's) base
#: frame, the simulator's world. ``base``: the UR controller's Base frame, what the teach
#: pendant and ur_rtde's getActualTCPPose report: base_link turned by pi about z (x and y
#: negated), the ROS ``base`` frame of ur_description.
FRAMES = ("base_link", "base")


@dataclass(frozen=True)
class CartesianTarget:
    """A via-point given as a tool position (and optionally orientation) instead of joints.

    ``position``: metres, in ``frame``; ``rotvec``: the tool's orientation as a rotation
    vector (rx, ry, rz, rad: UR's pose convention), or None for position only. The
    learners work on the joint configuration skillbus.task.cartesian solves it to (the
    via-point's ``q``, written into the run's task.toml).
    """

    position: tuple[float, float, float]
    rotvec: tuple[float, float, float] | None = None
    frame: str = "base_link"

    def in_base_link(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(position (3,), rotation matrix (3, 3) or None) in the base_link frame."""
        p = np.array(self.position, dtype=float)
        R = None
        if self.rotvec is not None:
            from scipy.spatial.transform import Rotation  # here: loading a task needs no scipy

            R = Rotation.from_rotvec(self.rotvec).as_matrix()
        if self.frame == "base":
            turn = np.diag([-1.0, -1.0, 1.0])
            p = turn @ p
            R = None if R is None else turn @ R
        return p, R


@dataclass(frozen=True, eq=False)
class Task:
    """A validated task. Build it with :func:`load_task` or :func:`parse_task`.

    Two tasks are equal when their digests are; a task is hashable.
    """

    name: str
    description: str
    skill: SkillSpec
    promp: PrompSpec
    via_points: tuple[ViaPoint, ...]
    cost: CostWeights
    sim: SimConfig
    learner: LearnerParams
    #: Per via-point: its Cartesian target, or None for a joint via-point. A Cartesian
    #: via-point without ``q`` in the file is *unresolved*: its ViaPoint.q is NaN until
    #: skillbus.task.cartesian solves it (:attr:`resolved`, :meth:`require_resolved`).
    targets: tuple[CartesianTarget | None, ...] = ()
    tool: ToolSpec = ToolSpec()
    #: The arms the skill must work on (``[uncertainty]``), or None: the nominal arm only.
    uncertainty: Uncertainty | None = None
    source: str = field(default="", compare=False, repr=False)
    #: ``--profile`` given when the task was loaded: ``source`` plus this rebuild the task.
    profile_override: str | None = field(default=None, compare=False, repr=False)

    @property
    def n_steps(self) -> int:
        """Control steps of one roll-out, both ends included."""
        return int(round(self.skill.duration * self.sim.control_rate)) + 1

    @property
    def n_weights(self) -> int:
        """ProMP weights of a policy: n_basis per joint, joint-major (the shape of a Job's weights)."""
        return N_JOINTS * self.promp.n_basis

    @functools.cached_property
    def resolved(self) -> bool:
        """Every via-point has joints (no Cartesian one waits to be solved)."""
        return all(np.all(np.isfinite(v.q)) for v in self.via_points)

    @property
    def has_cartesian(self) -> bool:
        return any(t is not None for t in self.targets)

    def require_resolved(self) -> None:
        """TaskError unless every via-point has joints."""
        if not self.resolved:
            todo = [i for i, v in enumerate(self.via_points) if not np.all(np.isfinite(v.q))]
            raise TaskError(f"task '{self.name}': Cartesian via-point(s) {todo} not solved to joints yet; "
                            "`skillbus learn` solves them against the ProMP of the demos "
                            "(skillbus.task.cartesian.resolve_task), `skillbus check` shows the solution")

    def time_grid(self) -> np.ndarray:
        """Control times of a roll-out, shape (n_steps,), seconds."""
        return np.arange(self.n_steps) * self.sim.control_dt

    def to_dict(self) -> dict[str, Any]:
        """The task as plain data, in the layout of the TOML file."""
        return {
            "schema": SCHEMA_VERSION,
            "name": self.name,
            "description": self.description,
            "skill": {**asdict(self.skill), "start": list(self.skill.start), "goal": list(self.skill.goal)},
            "promp": asdict(self.promp),
            "via_points": [_via_point_dict(v, t) for v, t in zip(self.via_points, self.targets or
                                                                  (None,) * len(self.via_points), strict=True)],
            "cost": asdict(self.cost),
            "sim": self.sim.to_dict(),
            "learner": self.learner.to_dict(),
            # Only when set: tasks without a tool keep the digests they had before it existed.
            **({"tool": {"tcp_offset": list(self.tool.tcp_offset)}} if self.tool != ToolSpec() else {}),
            **({"uncertainty": self.uncertainty.to_dict()} if self.uncertainty is not None else {}),
        }

    @functools.cached_property
    def arms(self) -> tuple[SimConfig, ...]:
        """The ensemble (``[uncertainty]``'s M arms drawn with its seed, then its corners if they join); () without one."""
        return () if self.uncertainty is None else self.uncertainty.ensemble(self.sim)

    def on_arm(self, sim: SimConfig) -> Task:
        """This task on one arm: ``sim`` instead of the nominal, no uncertainty (a roll-out's task)."""
        return dataclasses.replace(self, sim=sim, uncertainty=None)

    def digest(self) -> str:
        """SHA-256 of the canonical JSON of :meth:`to_dict`: the task's identity on the bus."""
        return self._digest

    @functools.cached_property
    def _digest(self) -> str:
        canon = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Task) and self.digest() == other.digest()

    def __hash__(self) -> int:
        return hash(self.digest())


def _via_point_dict(v, target: CartesianTarget | None) -> dict[str, Any]:
    if target is None:
        return {"time": v.time, "q": v.q.tolist(), "std": v.std}
    d: dict[str, Any] = {"time": v.time, "position": list(target.position), "frame": target.frame, "std": v.std}
    if target.rotvec is not None:
        d["rotvec"] = list(target.rotvec)
    if np.all(np.isfinite(v.q)):
        d["q"] = v.q.tolist()
    return d


# ---------------------------------------------------------------------- parsing
_TOP_KEYS = {"schema", "name", "description", "skill", "promp", "via_points", "cost", "sim", "learner", "tool",
             "uncertainty"}
_REQUIRED_SECTIONS = ("skill", "via_points")


def load_task(path: str | Path, profile: str | None = None) -> Task:
    """Read and validate a task file (``profile``: see :func:`parse_task`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise TaskError(f"task file '{path}' cannot be read: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise TaskError(f"task file '{path}' is not UTF-8 text: {exc}") from None
    return parse_task(text, origin=str(path), profile=profile)


def parse_served_task(text: str, digest: str, profile: str | None = None) -> Task:
    """The task a learner serves under ``digest`` (its source and ``--profile``, as in a
    TaskBlob), parsed and checked against the digest: a worker and the learner's checker
    roll out only the task they were asked for."""
    task = parse_task(text, origin=f"task {digest[:12]}", profile=profile)
    if task.digest() != digest:
        raise TaskError(f"task fetched for {digest[:12]} has digest {task.digest()[:12]}")
    return task


def parse_task(text: str, origin: str = "<task>", profile: str | None = None) -> Task:
    """Validate the TOML text of a task; errors name ``origin`` and the field.

    ``profile`` overrides ``[sim]``: the task is executed on that profile with its
    defaults (the file's other ``[sim]`` keys are ignored), as ``--profile`` does.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TaskError(f"{origin}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise TaskError(f"{origin}: arrays or tables nested too deeply, expected the task layout of docs/tasks.md") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise TaskError(f"{origin}: not usable TOML ({exc})") from None
    try:
        return _build(data, text, profile)
    except TaskError as exc:
        raise TaskError(f"{origin}: {exc}") from None


def _fail(msg: str) -> None:
    raise TaskError(msg)


def _check_keys(table: Any, name: str, allowed: set[str]) -> dict:
    if not isinstance(table, dict):
        _fail(f"'{name}' must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        _fail(f"unknown key '{name}.{unknown[0]}', expected one of: {', '.join(sorted(allowed))}")
    return table


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(f"{name} is {value!r}, expected a number")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer too large for a float
        finite = False
    if not finite:
        _fail(f"{name} is {str(value)[:40]}, expected a finite number")
    return float(value)


def _integer(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(f"{name} is {value!r}, expected an integer")
    return int(value)


def _boolean(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        _fail(f"{name} is {value!r}, expected true or false")
    return value


def _joints(value: Any, name: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        _fail(f"{name} is {value!r}, expected a list of {N_JOINTS} joint positions (rad)")
    if len(value) != N_JOINTS:
        _fail(f"{name} has {len(value)} values, expected {N_JOINTS} (one per UR5 joint, rad)")
    return tuple(_number(v, f"{name}[{i}]") for i, v in enumerate(value))


def _typed_section(data: dict, name: str, cls, converters: dict) -> Any:
    """Build dataclass ``cls`` from table ``data[name]``, defaults for missing keys."""
    allowed = {f.name for f in fields(cls)}
    table = _check_keys(data.get(name, {}), name, allowed)
    kwargs = {key: converters[key](value, f"{name}.{key}") for key, value in table.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        msg = str(exc)
        _fail(msg if msg.startswith(f"{name}.") else f"{name}: {msg}")


_SIM_CONVERTERS = {
    "profile": lambda v, n: _choice(v, n, PROFILES),
    "control_rate": _number,
    "physics_substeps": _integer,
    "position_gain": _number,
    "velocity_gain": _number,
    "gravity": _number,
    "velocity_feedforward": _boolean,
    "servo_lookahead_time": _number,
    "servo_gain": _number,
    "servo_lag_per_lookahead": _number,
    "command_delay_cycles": _integer,
    "servo_bandwidth": _number,
    "tracking_lag": _number,
    "payload_mass": _number,
    "payload_com": lambda v, n: _numbers(v, n, 3),
    "payload_declared_mass": _number,
    "viscous_friction": lambda v, n: _numbers(v, n, N_JOINTS),
    "coulomb_friction": lambda v, n: _numbers(v, n, N_JOINTS),
    "friction_compensation": _number,
    "max_joint_speed": lambda v, n: _number_or_inf(v, n),
    "max_joint_acceleration": lambda v, n: _number_or_inf(v, n),
    "floor_height": lambda v, n: _number_or_inf(v, n),
    "self_collision": _boolean,
    "collision_check_period": _number,
    "protective_stop_cost": _number,
}


def _choice(value: Any, name: str, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        _fail(f"{name} is {value!r}, expected one of: {', '.join(allowed)}")
    return value


def _numbers(value: Any, name: str, n: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        _fail(f"{name} is {value!r}, expected a list of {n} numbers")
    return tuple(_number(v, f"{name}[{i}]") for i, v in enumerate(value))


def _scales(value: Any, name: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) > 16:
        _fail(f"{name} is {value!r}, expected a list of at most 16 fractions (e.g. [1.0, 0.6, 0.4])")
    return tuple(_number(v, f"{name}[{i}]") for i, v in enumerate(value))


def _vector3(value: Any, name: str) -> tuple[float, float, float]:
    x, y, z = _numbers(value, name, 3)
    return x, y, z


def _number_or_inf(value: Any, name: str) -> float:
    if isinstance(value, float) and math.isinf(value):
        return value  # TOML's inf / -inf: no limit
    return _number(value, name)


def _sim_section(table: Any, profile_override: str | None) -> SimConfig:
    """[sim]: the profile's defaults, then the file's keys (or only the profile's, with an override)."""
    table = _check_keys(table, "sim", set(_SIM_CONVERTERS))
    if profile_override is not None:
        table = {"profile": _choice(profile_override, "--profile", PROFILES)}
    profile = _choice(table.get("profile", "ideal"), "sim.profile", PROFILES)
    ideal_only = {"position_gain", "velocity_gain", "velocity_feedforward"}
    ur_only = set(_SIM_CONVERTERS) - ideal_only - {"profile", "control_rate", "physics_substeps", "gravity"}
    misplaced = sorted(set(table) & (ur_only if profile == "ideal" else ideal_only))
    if misplaced:
        kind = "the UR profiles (ur5-cb3, ur5e)" if profile == "ideal" else "profile 'ideal' (PyBullet's motors)"
        _fail(f"sim.{misplaced[0]} applies to {kind}, not to profile '{profile}'")
    values = profile_defaults(profile)
    values.update({key: _SIM_CONVERTERS[key](value, f"sim.{key}") for key, value in table.items()})
    try:
        return SimConfig(**values)
    except ValueError as exc:
        msg = str(exc)
        _fail(msg if msg.startswith("sim.") else f"sim: {msg}")
    raise AssertionError("unreachable")


def _build(data: dict, text: str, profile_override: str | None = None) -> Task:
    _check_keys(data, "task", _TOP_KEYS)
    for section in _REQUIRED_SECTIONS:
        if section not in data:
            _fail(f"missing section '{section}'")
    schema = data.get("schema", SCHEMA_VERSION)
    if isinstance(schema, bool) or not isinstance(schema, int) or schema != SCHEMA_VERSION:
        _fail(f"schema is {schema!r}, expected {SCHEMA_VERSION}")
    name = data.get("name", "")
    if not isinstance(name, str) or not name:
        _fail(f"name is {name!r}, expected a non-empty string")
    description = data.get("description", "")
    if not isinstance(description, str):
        _fail(f"description is {description!r}, expected a string")

    # [skill]
    skill_keys = {f.name for f in fields(SkillSpec)}
    table = _check_keys(data["skill"], "skill", skill_keys)
    for key in ("name", "start", "goal", "duration"):
        if key not in table:
            _fail(f"missing key 'skill.{key}'")
    if not isinstance(table["name"], str) or not table["name"]:
        _fail(f"skill.name is {table['name']!r}, expected a non-empty string")
    duration = _number(table["duration"], "skill.duration")
    if not 0 < duration <= MAX_DURATION:
        _fail(f"skill.duration is {duration}, expected a positive number of seconds, at most {MAX_DURATION:g}")
    n_demos = _integer(table.get("n_demos", 10), "skill.n_demos")
    if n_demos < 2:
        _fail(f"skill.n_demos is {n_demos}, expected at least 2 (a covariance needs two demos)")
    variation = _number(table.get("demo_variation", 0.08), "skill.demo_variation")
    if variation < 0:
        _fail(f"skill.demo_variation is {variation}, expected >= 0 (rad)")
    skill = SkillSpec(
        name=table["name"],
        start=_joints(table["start"], "skill.start"),
        goal=_joints(table["goal"], "skill.goal"),
        duration=duration,
        n_demos=n_demos,
        demo_seed=_integer(table.get("demo_seed", 0), "skill.demo_seed"),
        demo_variation=variation,
    )

    promp = _typed_section(
        data, "promp", PrompSpec, {"n_basis": _integer, "ridge": _number, "prior_std": _number}
    )
    if promp.n_basis < 2:
        _fail(f"promp.n_basis is {promp.n_basis}, expected at least 2")
    if promp.ridge < 0:
        _fail(f"promp.ridge is {promp.ridge}, expected >= 0")
    if promp.prior_std < 0:
        _fail(f"promp.prior_std is {promp.prior_std}, expected >= 0 (rad)")

    cost = _typed_section(data, "cost", CostWeights, dict.fromkeys(("accel", "via_point", "terminal"), _number))
    sim = _sim_section(data.get("sim", {}), profile_override)
    if duration * sim.control_rate > MAX_CONTROL_STEPS:
        _fail(f"skill.duration {duration:g} s at sim.control_rate {sim.control_rate:g} Hz makes "
              f"{duration * sim.control_rate:.0f} control steps, expected at most {MAX_CONTROL_STEPS} (what a worker accepts)")

    def _text(value: Any, name: str) -> str:
        if not isinstance(value, str):
            _fail(f"{name} is {value!r}, expected a string")
        return value

    learner_conv = {
        "n_rollouts": _integer,
        "sigma": _number,
        "sigma_decay": _number,
        "h": _number,
        "window_half_width": _integer,
        "control_weight": _number,
        "stop_rel_change": _number,
        "stop_window": _integer,
        "max_updates": _integer,
        "exploration": _text,
        "tolerance": _number,
        "ilc_gain": _number,
        "ilc_prior": _text,
        "pibb_covariance_rate": _number,
        "pibb_min_std": _number,
        "ilc_speed_scales": _scales,
        "ilc_steps_per_scale": _integer,
        "bayes_target": _text,
        "ilc_passage": _text,
    }
    learner = _typed_section(data, "learner", LearnerParams, learner_conv)

    # [tool]
    tool_table = _check_keys(data.get("tool", {}), "tool", {"tcp_offset"})
    tool = ToolSpec()
    if "tcp_offset" in tool_table:
        offset = _vector3(tool_table["tcp_offset"], "tool.tcp_offset")
        if max(abs(x) for x in offset) > 1.0:
            _fail(f"tool.tcp_offset is {list(offset)}, expected metres from the flange, within 1 m (millimetres?)")
        tool = ToolSpec(tcp_offset=offset)

    # [[via_points]]
    vps = data["via_points"]
    if not isinstance(vps, list) or not vps:
        _fail("via_points must be a non-empty array of tables ([[via_points]])")
    via_points, targets = [], []
    for i, vp in enumerate(vps):
        label = f"via_points[{i}]"
        _check_keys(vp, label, {"time", "q", "std", "position", "rotvec", "frame"})
        if "time" not in vp:
            _fail(f"missing key '{label}.time'")
        if "q" not in vp and "position" not in vp:
            _fail(f"{label} has neither 'q' (joints, rad) nor 'position' (a tool position, m): expected one of them")
        time = _number(vp["time"], f"{label}.time")
        if not 0.0 <= time <= duration:
            _fail(f"{label}.time is {time}, expected a time within [0, {duration}] s (skill.duration)")
        std = _number(vp.get("std", 1e-3), f"{label}.std")
        if std < 0:
            _fail(f"{label}.std is {std}, expected >= 0 (rad)")
        target = None
        if "position" in vp:
            position = _vector3(vp["position"], f"{label}.position")
            if max(abs(x) for x in position) > 2.0:
                _fail(f"{label}.position is {list(position)}, expected metres within 2 m of the base "
                      "(a UR5 reaches 0.85 m; millimetres?)")
            rotvec = _vector3(vp["rotvec"], f"{label}.rotvec") if "rotvec" in vp else None
            if rotvec is not None and math.hypot(*rotvec) > 2 * math.pi:
                _fail(f"{label}.rotvec is {list(rotvec)}, expected a rotation vector of at most 2 pi rad "
                      "(UR's rx, ry, rz in rad; degrees?)")
            target = CartesianTarget(position=position, rotvec=rotvec,
                                     frame=_choice(vp.get("frame", "base_link"), f"{label}.frame", FRAMES))
        elif "rotvec" in vp or "frame" in vp:
            _fail(f"{label} has rotvec/frame but no position: they belong to a Cartesian via-point")
        q = np.array(_joints(vp["q"], f"{label}.q")) if "q" in vp else np.full(N_JOINTS, np.nan)
        via_points.append(ViaPoint(time=time, q=q, std=std))
        targets.append(target)
    times = [v.time for v in via_points]
    if times != sorted(times) or len(set(times)) != len(times):
        _fail(f"via_points times {times} must be strictly increasing")

    # [uncertainty]
    uncertainty = None
    if "uncertainty" in data:
        try:
            uncertainty = parse_uncertainty(data["uncertainty"], sim)
        except ValueError as exc:
            _fail(str(exc))

    return Task(
        name=name,
        description=description,
        skill=skill,
        promp=promp,
        via_points=tuple(via_points),
        targets=tuple(targets),
        tool=tool,
        cost=cost,
        sim=sim,
        learner=learner,
        uncertainty=uncertainty,
        source=text,
        profile_override=profile_override,
    )
