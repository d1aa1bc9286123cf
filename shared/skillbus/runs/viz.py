"""Rerun behind one module: what a run shows, live and in its saved recording.

One application id (``skillbus``) across the services; one recording per run, its id
the run id, so the learner and the workers of a run log into the same recording.
Timelines: ``update`` (learning) and ``time`` (seconds within the trajectory).

Entity paths (docs/visualisation.md):

    learning/<algorithm>/cost/{total,smoothness,via_point,terminal}   Scalars per update
    learning/<algorithm>/log10_cost, via_point_error, sigma, rollouts_per_second, workers_alive
    learning/<algorithm>/via_point_error_m         the tool's largest distance from a via-point target (m)
    joints/<joint>/demos, promp_mean, promp_band   2D strips (x = t in s, y = -q in rad), static
    joints/<joint>/via_points                      2D points, static
    joints/<joint>/mean, rollouts                  2D strips per update
    robot/...                                      the UR5 from its URDF with meshes
    robot/urdf_root                                the URDF's root frame attached to robot/'s (static)
    robot/joints/<joint>                           joint transforms along the mean trajectory (62.5 Hz)
    robot/flange_path, robot/via_points            3D, the flange path and the via-points' tool targets
                                                   (Cartesian ones as given, joint ones through FK)
    robot/via_reached, robot/via_errors            where the tool was at each via-point's time, and
                                                   a segment to its target (labelled in mm), per update
    workers/<worker_id>/rollout_ms                 when workers are asked to (timeline ``batch``)

The 2D joint plots draw -q: Rerun's 2D views point y down, so positive angles point up.

Logging never stops or stalls a run: the SDK batches and sends on its own thread, and a
missing viewer only means the gRPC sink drops what it cannot deliver.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun.urdf as rru
from scipy.spatial.transform import Rotation

from skillbus.robot.model import JOINT_NAMES, ModelError, resolved_urdf

__all__ = ["APP_ID", "VizConfig", "RunLogger", "WorkerLogger", "open_in_viewer"]

APP_ID = "skillbus"
log = logging.getLogger("skillbus.viz")

_COLORS = {"bayes-pi2": (230, 85, 13), "pi2": (49, 130, 189), "conditioning": (49, 163, 84)}


@dataclass(frozen=True)
class VizConfig:
    """Where a run's recording goes.

    Attributes
    ----------
    save : Path or None
        .rrd file (default: <run>/recording.rrd); None for no file.
    connect : str or None
        gRPC URL of a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    spawn : bool
        Start a native viewer and stream to it.
    serve : bool
        Serve the web viewer (and a gRPC server it reads from).
    rollouts : bool
        Also draw the K roll-outs of every update.
    """

    save: Path | None = None
    connect: str | None = None
    spawn: bool = False
    serve: bool = False
    rollouts: bool = True


GRPC_PORT = 9876  # Rerun's defaults: the native viewer's gRPC port and the web viewer's HTTP port
WEB_PORT = 9090


def _sinks(cfg: VizConfig, rec: rr.RecordingStream) -> None:
    """Send ``rec`` to the file, a spawned or running viewer, and/or a served web viewer.

    ``set_sinks`` replaces every sink the stream had, so the gRPC server that ``serve``
    hosts is one of the sinks (a ``serve_grpc()`` before ``set_sinks`` is shut down by it).
    """
    import shutil
    import sys
    from urllib.parse import quote

    from rerun.sinks import LogSinkLike

    sinks: list[LogSinkLike] = []
    if cfg.save is not None:
        sinks.append(rr.FileSink(str(cfg.save)))
    if cfg.spawn:
        # recording=rec: without it spawn() looks at the global recording (there is none) and
        # does nothing ("Rerun is disabled - spawn() call ignored"). The venv's `rerun` when
        # the venv is not on PATH (`.venv/bin/skillbus learn ...`).
        exe = Path(sys.executable).with_name("rerun")
        rr.spawn(port=GRPC_PORT, connect=False, recording=rec,
                 executable_path=str(exe) if exe.exists() else shutil.which("rerun"))
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"))
    if cfg.connect:
        sinks.append(rr.GrpcSink(cfg.connect))
    if cfg.serve:
        url = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"
        if not cfg.spawn:  # a spawned viewer already serves the data on GRPC_PORT
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=GRPC_PORT))
        rr.serve_web_viewer(web_port=WEB_PORT, open_browser=False, connect_to=url)
        # The gRPC URL percent-encoded: a bare "+" in a query string reads as a space.
        log.info("web viewer: open http://127.0.0.1:%d/?url=%s while the run lasts", WEB_PORT, quote(url, safe=""))
    if sinks:
        rec.set_sinks(*sinks)


# The 3D view's camera when it opens: the whole UR5 (base at the origin, Z up, up to ~0.8 m
# high on these tasks) and its flange path in front of it (x 0..0.5, y 0.2..0.7, z 0.3..0.6 m),
# seen from the front right and a little above so the path is not hidden behind the arm;
# about half the view's height is the arm (tests/runs/test_viz.py checks the framing with
# Rerun's 55 degree field of view). In the robot's base frame (= the view's frame).
# paper_5_2 as printed swings the arm below the floor: that part leaves the view.
EYE = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(0.95, -0.65, 0.8), look_target=(0.15, 0.25, 0.33),
                        eye_up=(0.0, 0.0, 1.0))
ROBOT_FRAME = "tf#/robot"  # the implicit frame of the entity robot/, the URDF's root frame attached to it


def blueprint(algorithms: Sequence[str]) -> rrb.Blueprint:
    """Default layout: learning curves, the six joints, the robot in 3D."""
    joints = [rrb.Spatial2DView(origin=f"joints/{name}", name=f"{name} (t s, -q rad)") for name in JOINT_NAMES]
    curves = rrb.Vertical(
        rrb.TimeSeriesView(origin="learning", contents=[f"learning/{a}/log10_cost" for a in algorithms],
                           name="log10 cost of the mean"),
        rrb.TimeSeriesView(origin="learning", contents=[f"learning/{a}/via_point_error" for a in algorithms],
                           name="via-point error (rad)"),
        rrb.TimeSeriesView(origin="learning", contents=[f"learning/{a}/cost/**" for a in algorithms],
                           name="cost parts"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # Visual meshes only: drawing the collision meshes too makes both flicker.
                rrb.Spatial3DView(origin="robot", name="UR5",
                                  contents=["+ /robot/**", "- /robot/ur5/collision_geometries/**"],
                                  spatial_information=rrb.SpatialInformation(
                                      target_frame=ROBOT_FRAME, axes=rr.ViewCoordinates.RIGHT_HAND_Z_UP),
                                  eye_controls=EYE),
                curves, row_shares=[3, 2],
            ),
            rrb.Grid(*joints, grid_columns=2),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(state="expanded"),
        collapse_panels=False,
    )


def joint_transforms(joint, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translations (n, 3) and xyzw quaternions (n, 4) of a revolute URDF joint at ``values``.

    URDF: parent -> child = origin (xyz, rpy fixed-axis) then a rotation about ``axis``.
    The same as ``UrdfJoint.compute_transform`` for each value (tests/runs/test_viz.py), at a
    hundredth of the cost.
    """
    origin = Rotation.from_euler("xyz", joint.origin_rpy)
    motion = Rotation.from_rotvec(np.outer(np.asarray(values, dtype=float), joint.axis))
    quaternion = (origin * motion).as_quat()  # scipy: (x, y, z, w)
    translation = np.tile(np.asarray(joint.origin_xyz, dtype=float), (len(values), 1))
    return translation, quaternion


def _strips(t: np.ndarray, curves: np.ndarray) -> list[np.ndarray]:
    """One 2D strip (t, -q) per row of ``curves`` (n_curves, n_steps)."""
    return [np.column_stack([t, -c]) for c in np.atleast_2d(curves)]


class RunLogger:
    """Logs one learning run.

    Parameters
    ----------
    cfg : VizConfig
    run_id : str
    algorithm : str
    """

    def __init__(self, cfg: VizConfig, run_id: str, algorithm: str) -> None:
        self.algorithm = algorithm
        self.cfg = cfg
        self.rec = rr.RecordingStream(APP_ID, recording_id=run_id)
        _sinks(cfg, self.rec)
        self.rec.send_recording_name(run_id)
        self.rec.send_blueprint(blueprint([algorithm]))
        self._robot = rru.UrdfTree.from_file_path(resolved_urdf(), entity_path_prefix="robot")
        # The URDF's meshes and joints live in named frames (base_link, ...) under its root
        # frame "world", apart from the entity tree: attach that root to robot/'s frame, so the
        # flange path and via-points (base frame = world) and the arm share one frame. Without
        # it the view shows no path and warns that those entities have no path to its frame.
        self.rec.log("robot/urdf_root", rr.Transform3D(parent_frame=ROBOT_FRAME, child_frame=self._robot.root_link().name),
                     static=True)
        joints = {n: self._robot.get_joint_by_name(n) for n in JOINT_NAMES}
        missing = [n for n, j in joints.items() if j is None]
        if missing:
            raise ModelError(f"the UR5 model {resolved_urdf()} has no joint(s) {missing}, expected {list(JOINT_NAMES)}")
        self._joints = [j for j in joints.values() if j is not None]
        # Logging the URDF reads and converts ~5 MB of meshes: do it beside the learner's
        # first roll-outs instead of before them.
        import threading

        self._model = threading.Thread(target=self._robot.log_urdf_to_recording, args=(self.rec,), daemon=True)
        self._model.start()
        self._color = _COLORS.get(algorithm, (120, 120, 120))

    # ------------------------------------------------------------ static
    def log_setup(self, demos, promp, t: np.ndarray, via_times, via_q: np.ndarray, via_flange: np.ndarray,
                  labels: Sequence[str] | None = None) -> None:
        """Demos, the ProMP's mean +- 2 std, the via-points (joint and Cartesian).

        ``via_flange``: (V, 3), the tool point each via-point asks for (its Cartesian
        target, or the forward kinematics of its joints); ``labels``: one per via-point.
        """
        mean, std = promp.distribution(t)
        for j, name in enumerate(JOINT_NAMES):
            base = f"joints/{name}"
            self.rec.log(f"{base}/demos", rr.LineStrips2D([np.column_stack([d.t, -d.q[:, j]]) for d in demos],
                                                          colors=(150, 150, 150), radii=0.004), static=True)
            self.rec.log(f"{base}/promp_mean", rr.LineStrips2D(_strips(t, mean[:, j]), colors=(40, 40, 40),
                                                               radii=0.006), static=True)
            band = np.vstack([mean[:, j] + 2 * std[:, j], mean[:, j] - 2 * std[:, j]])
            self.rec.log(f"{base}/promp_band", rr.LineStrips2D(_strips(t, band), colors=(100, 100, 100),
                                                               radii=0.003), static=True)
            self.rec.log(f"{base}/via_points", rr.Points2D(np.column_stack([via_times, -via_q[:, j]]),
                                                           colors=(220, 20, 60), radii=0.03), static=True)
        self.rec.log("robot/via_points", rr.Points3D(via_flange, colors=(220, 20, 60), radii=0.015,
                                                     labels=list(labels) if labels else None), static=True)

    # -------------------------------------------------------- per update
    def log_update(self, row: dict, t: np.ndarray, q_mean: np.ndarray, flange: np.ndarray,
                   rollouts_q: np.ndarray | None = None, workers_alive: int | None = None,
                   rollouts_per_second: float | None = None, via_targets: np.ndarray | None = None,
                   via_reached: np.ndarray | None = None) -> None:
        """One row of the learning curve and the trajectories of that update.

        Parameters
        ----------
        row : dict
            A curve row (skillbus.runs.folder.CURVE_COLUMNS).
        t : array, shape (n_steps,)
        q_mean : array, shape (n_steps, 6)
            Executed trajectory of the noise-free policy.
        flange : array, shape (n_steps, 3)
            Its flange path.
        rollouts_q : array, shape (K, n_steps, 6), optional
            Commanded trajectories of the update's roll-outs.
        via_targets, via_reached : arrays, shape (V, 3), optional
            The tool point each via-point asks for and where the noise-free policy's
            executed tool was at its time (NaN after a protective stop): drawn as points
            and error segments, their largest distance as ``via_point_error_m``.
        """
        rec = self.rec
        rec.reset_time()
        rec.set_time("update", sequence=int(row["update"]))
        base = f"learning/{self.algorithm}"
        for part in ("smoothness", "via_point", "terminal"):
            rec.log(f"{base}/cost/{part}", rr.Scalars(float(row[part])))
        rec.log(f"{base}/cost/total", rr.Scalars(float(row["cost"])))
        rec.log(f"{base}/log10_cost", rr.Scalars(float(np.log10(max(row["cost"], 1e-300)))))
        rec.log(f"{base}/via_point_error", rr.Scalars(float(row["via_point_error"])))
        rec.log(f"{base}/sigma", rr.Scalars(float(row["sigma"])))
        if rollouts_per_second is not None:
            rec.log(f"{base}/rollouts_per_second", rr.Scalars(float(rollouts_per_second)))
        if workers_alive is not None:
            rec.log(f"{base}/workers_alive", rr.Scalars(float(workers_alive)))
        for j, name in enumerate(JOINT_NAMES):
            rec.log(f"joints/{name}/mean", rr.LineStrips2D(_strips(t, q_mean[:, j]), colors=self._color, radii=0.008))
            if rollouts_q is not None and self.cfg.rollouts and len(rollouts_q):
                # Thin context lines: every 4th step (32 ms apart) is smooth enough.
                rec.log(f"joints/{name}/rollouts", rr.LineStrips2D(_strips(t[::4], rollouts_q[:, ::4, j]),
                                                                   colors=(*self._color, 90), radii=0.002))
        rec.log("robot/flange_path", rr.LineStrips3D([flange], colors=self._color, radii=0.004))
        if via_targets is not None and via_reached is not None:
            ok = np.all(np.isfinite(via_reached), axis=1)
            dist = np.linalg.norm(via_reached[ok] - via_targets[ok], axis=1)
            if ok.any():
                rec.log(f"{base}/via_point_error_m", rr.Scalars(float(dist.max())))
            rec.log("robot/via_reached", rr.Points3D(via_reached[ok], colors=self._color, radii=0.01,
                                                     labels=[f"{1e3 * d:.1f} mm" for d in dist]))
            rec.log("robot/via_errors", rr.LineStrips3D([np.vstack([a, b]) for a, b in
                                                         zip(via_reached[ok], via_targets[ok], strict=True)],
                                                        colors=(220, 20, 60), radii=0.002))
        # The robot along the mean trajectory: one transform per joint every other control
        # step (62.5 Hz, smooth to the eye at half the cost).
        t_anim, q_anim = t[::2], q_mean[::2]
        update = np.full(len(t_anim), int(row["update"]))
        for j, joint in enumerate(self._joints):
            translation, quaternion = joint_transforms(joint, q_anim[:, j])
            rec.send_columns(
                f"robot/joints/{joint.name}",
                indexes=[rr.TimeColumn("time", duration=t_anim), rr.TimeColumn("update", sequence=update)],
                columns=rr.Transform3D.columns(
                    translation=translation, quaternion=quaternion,
                    parent_frame=[joint.parent_link] * len(t_anim), child_frame=[joint.child_link] * len(t_anim),
                ),
            )
        rec.reset_time()

    def close(self, keep_serving: bool = False) -> None:
        """Flush and disconnect; ``keep_serving``: flush only, the served web viewer stays
        up (:meth:`serve_until_interrupted`)."""
        self._model.join()
        if keep_serving and self.cfg.serve:
            self.rec.flush(timeout_sec=5.0)
            return
        _close(self.rec)

    def serve_until_interrupted(self, stop=None) -> None:
        """Keep the web viewer's servers up, with the whole recording, until Ctrl-C or
        SIGTERM (or ``stop``, a threading.Event, is set); then disconnect.

        Our own handlers, installed here: the served viewer's native code takes SIGINT
        over once a page has connected (measured: Ctrl-C then did nothing for 30 s and
        more), so Python's KeyboardInterrupt cannot be relied on."""
        import signal
        import threading
        from urllib.parse import quote

        url = quote(f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy", safe="")
        log.info("the run is finished; web viewer still at http://127.0.0.1:%d/?url=%s until Ctrl-C", WEB_PORT, url)
        stop = stop or threading.Event()
        previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not stop.wait(0.2):
                pass
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            _close(self.rec, timeout=2.0)


def _close(rec: rr.RecordingStream, timeout: float = 5.0) -> None:
    """Flush and disconnect, bounded: a missing or slow viewer must not hold the run."""
    import threading

    try:
        rec.flush(timeout_sec=timeout)
    except RuntimeError as exc:  # e.g. "gRPC has been unable to connect": the file sink is written
        log.warning("Rerun viewer unreachable, live data dropped: %s", exc)
    done = threading.Thread(target=rec.disconnect, daemon=True)
    done.start()
    done.join(timeout)


class WorkerLogger:
    """A worker's roll-out timing, into the recording of the run it served."""

    def __init__(self, connect: str, worker_id: str) -> None:
        self.connect = connect
        self.worker_id = worker_id
        self._recs: dict[str, rr.RecordingStream] = {}

    def rollout(self, run_id: str, batch: int, seconds: float) -> None:
        rec = self._recs.get(run_id)
        if rec is None:
            if len(self._recs) >= 8:  # keep the few most recent runs
                _close(self._recs.pop(next(iter(self._recs))), timeout=0.5)
            rec = self._recs[run_id] = rr.RecordingStream(APP_ID, recording_id=run_id)
            rec.set_sinks(rr.GrpcSink(self.connect))
        rec.set_time("batch", sequence=int(batch))  # the learner's evaluation number (docs/protocol.md)
        rec.log(f"workers/{self.worker_id}/rollout_ms", rr.Scalars(1e3 * seconds))

    def close(self) -> None:
        for rec in self._recs.values():
            _close(rec, timeout=2.0)


def open_in_viewer(paths: Sequence[Path]) -> int:
    """Open .rrd files in the native viewer (`rerun FILE...`); returns its exit code."""
    import subprocess
    import sys

    missing = [str(p) for p in paths if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"no recording at {missing[0]}")
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe) if exe.exists() else "rerun", *map(str, paths)]
    return subprocess.call(cmd)


def build_comparison(runs: Sequence[Path], out: Path) -> list[str]:
    """One recording that overlays the learning curves of several run folders.

    Each run's curve.csv is logged under ``learning/<label>/...`` with its label the
    algorithm (``<algorithm>_s<seed>`` when two runs share an algorithm), so PI2 and
    Bayesian-PI2 on the same task show in one view. Returns the labels.
    """
    from skillbus.runs.folder import RunFolder

    metas = [RunFolder(Path(r)).read_meta() for r in runs]
    algorithms = [m["algorithm"] for m in metas]
    labels = [a if algorithms.count(a) == 1 else f"{a}_s{m['seed']}" for a, m in zip(algorithms, metas, strict=True)]
    rec = rr.RecordingStream(APP_ID, recording_id="compare-" + "-".join(Path(r).name for r in runs)[:200])
    rec.set_sinks(rr.FileSink(str(out)))
    rec.send_blueprint(blueprint(labels))
    for run, label in zip(runs, labels, strict=True):
        curve = RunFolder(Path(run)).read_curve()
        updates = rr.TimeColumn("update", sequence=curve["update"].astype(int))
        series = {
            "cost/total": curve["cost"], "cost/smoothness": curve["smoothness"], "cost/via_point": curve["via_point"],
            "cost/terminal": curve["terminal"], "log10_cost": np.log10(np.maximum(curve["cost"], 1e-300)),
            "via_point_error": curve["via_point_error"], "sigma": curve["sigma"],
        }
        for name, values in series.items():
            rec.send_columns(f"learning/{label}/{name}", indexes=[updates], columns=rr.Scalars.columns(scalars=values))
    rec.flush()
    rec.disconnect()
    return labels
