"""The demonstration store: SQLite behind one module.

One file (default ``data/demos.sqlite``) in WAL mode with ``synchronous=FULL``: a
committed import survives a crash of the process or of the machine. Every import is one
transaction: a crash or kill in the middle of it leaves none of its demonstrations. The
samples are kept exactly as recorded (time stamps and joint values in their recorded
units, float64); converting to radians and onto the learner's time base happens when
they are read for learning (docs/demos.md).

The schema version is SQLite's ``user_version``; :data:`MIGRATIONS` brings an older
file up to date in one transaction when it is opened, and a newer file is refused.
"""

from __future__ import annotations

import builtins
import datetime as _dt
import hashlib
import json
import sqlite3
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skillbus.demos.raw import RawDemo
from skillbus.errors import SkillbusError
from skillbus.robot.model import N_JOINTS

__all__ = ["SCHEMA_VERSION", "DemoStore", "StoredDemo", "StoreError"]

SCHEMA_VERSION = 1

#: Statements that bring the schema from version i - 1 to version i.
MIGRATIONS: dict[int, tuple[str, ...]] = {
    1: (
        """CREATE TABLE skills (
               id INTEGER PRIMARY KEY,
               name TEXT NOT NULL UNIQUE,
               created TEXT NOT NULL)""",
        """CREATE TABLE demos (
               id INTEGER PRIMARY KEY AUTOINCREMENT,
               skill_id INTEGER NOT NULL REFERENCES skills(id),
               source TEXT NOT NULL,
               fmt TEXT NOT NULL,
               units TEXT NOT NULL CHECK (units IN ('rad', 'deg')),
               n_samples INTEGER NOT NULL,
               duration REAL NOT NULL,
               t BLOB NOT NULL,
               q BLOB NOT NULL,
               sha256 TEXT NOT NULL,
               meta TEXT NOT NULL,
               warnings TEXT NOT NULL,
               created TEXT NOT NULL)""",
        "CREATE INDEX demos_by_skill ON demos(skill_id)",
    ),
}

class StoreError(SkillbusError, RuntimeError):
    """The database cannot be used (newer schema, corrupt file, missing demo)."""


class DuplicateDemoError(StoreError):
    """A demonstration is already stored (same samples, bit for bit)."""


@dataclass(frozen=True)
class StoredDemo:
    """One row of the store.

    Attributes
    ----------
    id : int
    skill : str
    created : str
        UTC ISO time it was stored.
    warnings : tuple of str
        What validation reported when it was stored.
    raw : RawDemo
        Exactly as recorded; ``raw.meta`` is the meta stored with it, nothing added.
        Listed without samples, ``raw.t`` has shape (0,) and ``raw.q`` (0, 6).
    n_samples : int
        Samples as recorded (also when listed without samples).
    duration : float
        Seconds from the first to the last sample as recorded (t[-1] - t[0]).
    """

    id: int
    skill: str
    created: str
    warnings: tuple[str, ...]
    raw: RawDemo
    n_samples: int
    duration: float


def _digest(t: np.ndarray, q: np.ndarray) -> str:
    return hashlib.sha256(t.tobytes() + q.tobytes()).hexdigest()


class DemoStore:
    """Demonstrations grouped by skill in one SQLite file.

    Parameters
    ----------
    path : str or Path
        Created with its folder if missing.
    insert_delay : float
        Fault injection for tests: seconds to sleep after each row written inside an
        import transaction, so that a test can kill the process mid-import; 0 (none)
        outside tests.
    """

    def __init__(self, path: str | Path, insert_delay: float = 0.0) -> None:
        self.path = Path(path)
        self.insert_delay = float(insert_delay)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # isolation_level=None: no implicit transactions, ours are explicit (BEGIN IMMEDIATE).
        self.conn = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
        self.conn.execute("PRAGMA journal_mode=WAL")
        self.conn.execute("PRAGMA synchronous=FULL")
        self.conn.execute("PRAGMA foreign_keys=ON")
        self._migrate()

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> DemoStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- schema
    @property
    def schema_version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self) -> None:
        version = self.schema_version
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.path} has schema version {version}, newer than this skillbus ({SCHEMA_VERSION}); upgrade skillbus"
            )
        if version == SCHEMA_VERSION:
            return
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            for v in range(version + 1, SCHEMA_VERSION + 1):
                for statement in MIGRATIONS[v]:
                    self.conn.execute(statement)
            self.conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` ('ok') plus a checksum of every demo's samples."""
        result = self.conn.execute("PRAGMA integrity_check").fetchone()[0]
        if result != "ok":
            return result
        for demo_id, t, q, sha in self.conn.execute("SELECT id, t, q, sha256 FROM demos"):
            if hashlib.sha256(t + q).hexdigest() != sha:
                return f"demo {demo_id}: samples do not match their checksum"
        return "ok"

    # ---------------------------------------------------------------- writes
    def add(self, skill: str, demos: Sequence[RawDemo], warnings: Sequence[Sequence[str]] | None = None,
            allow_duplicate: bool = False) -> list[int]:
        """Store ``demos`` under ``skill`` in one transaction; returns their ids.

        A demo whose samples (t and q, bit for bit) are already stored, or appear twice in
        ``demos``, is refused (:class:`DuplicateDemoError`, nothing stored) unless
        ``allow_duplicate``: importing the same file twice would weigh it twice in the fit.
        """
        warnings = warnings or [()] * len(demos)
        if len(warnings) != len(demos):
            raise ValueError("one warnings list per demo expected")
        now = _dt.datetime.now(_dt.UTC).isoformat()
        ids = []
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            row = self.conn.execute("SELECT id FROM skills WHERE name = ?", (skill,)).fetchone()
            if row is None:
                skill_id = self.conn.execute("INSERT INTO skills (name, created) VALUES (?, ?)", (skill, now)).lastrowid
            else:
                skill_id = row[0]
            seen: dict[str, str] = {}
            for raw, warn in zip(demos, warnings, strict=True):
                t = np.ascontiguousarray(raw.t, dtype="<f8")
                q = np.ascontiguousarray(raw.q, dtype="<f8")
                digest = _digest(t, q)
                if not allow_duplicate:
                    if digest in seen:
                        raise DuplicateDemoError(
                            f"demo '{raw.source}' has the same samples as '{seen[digest]}' of the same import "
                            f"(SHA-256 {digest[:12]}); nothing stored. Import it once, or allow duplicates "
                            "(--allow-duplicate)")
                    old = self.conn.execute(
                        "SELECT d.id, s.name, d.source FROM demos d JOIN skills s ON s.id = d.skill_id "
                        "WHERE d.sha256 = ? LIMIT 1", (digest,)).fetchone()
                    if old is not None:
                        raise DuplicateDemoError(
                            f"demo '{raw.source}' is already stored: demo {old[0]} of skill '{old[1]}' "
                            f"(from '{old[2]}') has the same samples (SHA-256 {digest[:12]}); nothing stored. "
                            "Allow duplicates with --allow-duplicate")
                    seen[digest] = raw.source
                meta = {k: v for k, v in raw.meta.items() if k != "lines"}
                cur = self.conn.execute(
                    "INSERT INTO demos (skill_id, source, fmt, units, n_samples, duration, t, q, sha256, meta,"
                    " warnings, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (skill_id, raw.source, raw.fmt, raw.units, int(t.shape[0]), float(t[-1] - t[0]),
                     t.tobytes(), q.tobytes(), digest, json.dumps(meta, default=str),
                     json.dumps(list(warn)), now),
                )
                assert cur.lastrowid is not None  # set by every INSERT
                ids.append(int(cur.lastrowid))
                if self.insert_delay:
                    time.sleep(self.insert_delay)
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return ids

    def delete(self, ids: Sequence[int]) -> list[int]:
        """Delete demos by id in one transaction; returns the ids that existed."""
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            found = [i for i in ids if self.conn.execute("SELECT 1 FROM demos WHERE id = ?", (i,)).fetchone()]
            self.conn.executemany("DELETE FROM demos WHERE id = ?", [(i,) for i in found])
            self.conn.execute("DELETE FROM skills WHERE id NOT IN (SELECT DISTINCT skill_id FROM demos)")
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return found

    # ----------------------------------------------------------------- reads
    def skills(self) -> dict[str, int]:
        """Skill name -> number of demos."""
        rows = self.conn.execute(
            "SELECT s.name, COUNT(d.id) FROM skills s LEFT JOIN demos d ON d.skill_id = s.id GROUP BY s.id ORDER BY s.name"
        )
        return dict(rows)

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM demos").fetchone()[0])

    def _select(self, where: str, args: tuple, with_samples: bool) -> list[StoredDemo]:
        cols = "d.id, s.name, d.created, d.warnings, d.source, d.fmt, d.units, d.meta, d.n_samples, d.duration"
        cols += ", d.t, d.q" if with_samples else ""
        rows = self.conn.execute(
            f"SELECT {cols} FROM demos d JOIN skills s ON s.id = d.skill_id {where} ORDER BY d.id", args
        ).fetchall()
        out = []
        for row in rows:
            demo_id, skill, created, warnings, source, fmt, units, meta, n, duration = row[:10]
            if with_samples:
                t = np.frombuffer(row[10], dtype="<f8").copy()
                q = np.frombuffer(row[11], dtype="<f8").reshape(n, N_JOINTS).copy()
            else:
                t, q = np.zeros(0), np.zeros((0, N_JOINTS))
            raw = RawDemo(t=t, q=q, units=units, source=source, fmt=fmt, meta=json.loads(meta))
            out.append(StoredDemo(id=demo_id, skill=skill, created=created, warnings=tuple(json.loads(warnings)),
                                  raw=raw, n_samples=int(n), duration=float(duration)))
        return out

    def list(self, skill: str = "", with_samples: bool = False) -> list[StoredDemo]:
        """Demos of ``skill`` (all when empty), ordered by id."""
        if skill:
            return self._select("WHERE s.name = ?", (skill,), with_samples)
        return self._select("", (), with_samples)

    # builtins.list: within the class, ``list`` is the method above.
    def get(self, ids: Sequence[int]) -> builtins.list[StoredDemo]:
        """Demos by id; StoreError naming the first missing id."""
        found = {d.id: d for d in self._select(
            f"WHERE d.id IN ({','.join('?' * len(ids))})", tuple(ids), True)} if ids else {}
        missing = [i for i in ids if i not in found]
        if missing:
            raise StoreError(f"no demonstration with id {missing[0]}")
        return [found[i] for i in ids]
