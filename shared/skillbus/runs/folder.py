"""Run folders: what a learning run leaves on disk (format in docs/run-format.md).

    <run>/run.json      what ran (task, algorithm, seed, versions), how it ended, final numbers
    <run>/task.toml     the task file as it was read (Cartesian via-points: with their solved joints)
    <run>/task.input.toml   the file as it was read, when task.toml got solved joints
    <run>/curve.csv     one row per update: cost of the noise-free mean, its parts, errors
    <run>/result.npz    ProMP, initial and final weights, final executed trajectory
    <run>/demos.npz     the demonstrations the ProMP was learned from
    <run>/checkpoint.json   the learner's state after the last update (--resume)

curve.csv is appended and flushed after every update, so a run that is stopped keeps
its curve so far; the other files are written when the run ends, each through a
temporary file and an atomic rename, so a reader never sees half a file.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from skillbus.task.costs import PART_NAMES
from skillbus.errors import UsageError
from skillbus.files import atomic_write

__all__ = ["RUN_FORMAT", "CURVE_COLUMNS", "RunWriter", "read_curve", "read_run", "default_run_dir"]

RUN_FORMAT = 1
CURVE_COLUMNS = (
    "update",
    "rollouts",
    "sigma",
    "cost",
    *PART_NAMES,
    "via_point_error",
    "tracking_error",
    "wall_time",
    "batch_stops",
    "stop",
)
_INT_COLUMNS = ("update", "rollouts", "batch_stops")
_TEXT_COLUMNS = ("stop",)


def default_run_dir(root: str | Path, task_name: str, algorithm: str, seed: int) -> Path:
    """runs/<task>_<algorithm>_s<seed>_<UTC timestamp>."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S-%f")
    return Path(root) / f"{task_name}_{algorithm}_s{seed}_{stamp}"


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    # allow_pickle spelled out (savez's default): **arrays are then typed as arrays only.
    np.savez(buf, allow_pickle=True, **arrays)
    return buf.getvalue()


@dataclass
class RunWriter:
    """Writes one run folder. Create it, ``start()``, ``add_update()`` per update, ``finish()``."""

    path: Path

    def start(self, task_source: str, meta: dict[str, Any]) -> None:
        # The folder may exist already (deploy/local/up.sh puts the services' logs in
        # it), but never holds another run.
        self.path.mkdir(parents=True, exist_ok=True)
        if (self.path / "run.json").exists():
            raise FileExistsError(f"{self.path} already holds a run (run.json); choose another --out")
        atomic_write(self.path / "task.toml", task_source.encode())
        self._meta = {"format": RUN_FORMAT, **meta, "status": "running"}
        atomic_write(self.path / "run.json", json.dumps(self._meta, indent=2).encode())
        self._curve = open(self.path / "curve.csv", "w", newline="")
        self._writer = csv.DictWriter(self._curve, fieldnames=CURVE_COLUMNS)
        self._writer.writeheader()
        self._curve.flush()

    def replace_task(self, task_source: str, meta: dict[str, Any]) -> None:
        """The task after its Cartesian via-points were solved: task.toml becomes it (what
        workers and --resume read), the file as read is kept as task.input.toml, and
        ``meta`` (the new digest, the solutions) goes into run.json."""
        if not (self.path / "task.input.toml").exists():
            os.replace(self.path / "task.toml", self.path / "task.input.toml")
        atomic_write(self.path / "task.toml", task_source.encode())
        self._meta.update(meta)
        atomic_write(self.path / "run.json", json.dumps(self._meta, indent=2).encode())

    def resume(self, last_update: int) -> dict[str, Any]:
        """Reopen an interrupted run: keep curve rows up to ``last_update``, append after."""
        self._meta = json.loads((self.path / "run.json").read_text())
        with open(self.path / "curve.csv", newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["update"]) <= last_update]
        self._curve = open(self.path / "curve.csv", "w", newline="")
        self._writer = csv.DictWriter(self._curve, fieldnames=CURVE_COLUMNS)
        self._writer.writeheader()
        self._writer.writerows(rows)
        self._curve.flush()
        self._meta["status"] = "running"
        self._meta["resumed"] = self._meta.get("resumed", 0) + 1
        atomic_write(self.path / "run.json", json.dumps(self._meta, indent=2).encode())
        return self._meta

    def checkpoint(self, state: dict[str, Any]) -> None:
        """The learner's state after an update, written durably (fsync, atomic rename)."""
        atomic_write(self.path / "checkpoint.json", json.dumps(state).encode())

    def read_checkpoint(self) -> dict[str, Any]:
        path = self.path / "checkpoint.json"
        if not path.is_file():
            raise FileNotFoundError(f"{self.path} has no checkpoint.json: nothing to resume")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise UsageError(f"{path} is not valid JSON: {exc}") from None

    def add_update(self, row: dict[str, float]) -> None:
        self._writer.writerow({k: int(row[k]) if k in _INT_COLUMNS else row[k] if k in _TEXT_COLUMNS
                               else repr(float(row[k])) for k in CURVE_COLUMNS})
        self._curve.flush()

    def write_demos(self, demos: Sequence) -> None:
        arrays = {}
        for i, d in enumerate(demos):
            arrays[f"t_{i:03d}"] = d.t
            arrays[f"q_{i:03d}"] = d.q
        atomic_write(self.path / "demos.npz", _npz_bytes(arrays))

    def finish(self, arrays: dict[str, np.ndarray], summary: dict[str, Any]) -> None:
        self._curve.close()
        atomic_write(self.path / "result.npz", _npz_bytes(arrays))
        self._meta.update(summary)
        self._meta["status"] = "finished"
        atomic_write(self.path / "run.json", json.dumps(self._meta, indent=2).encode())

    def fail(self, reason: str) -> None:
        if not self._curve.closed:
            self._curve.close()
        self._meta.update({"status": "failed", "error": reason})
        atomic_write(self.path / "run.json", json.dumps(self._meta, indent=2).encode())


def read_curve(run: str | Path) -> dict[str, np.ndarray]:
    """curve.csv as columns, each an array of shape (n_rows,) (``stop``: strings, "" for none)."""
    with open(Path(run) / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([r.get(k) or "" for r in rows]) if k in _TEXT_COLUMNS
            else np.array([float(r.get(k) or 0) for r in rows]) for k in CURVE_COLUMNS}


def read_run(run: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(run.json, result.npz arrays) of a finished run."""
    run = Path(run)
    meta = json.loads((run / "run.json").read_text())
    with np.load(run / "result.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return meta, arrays
