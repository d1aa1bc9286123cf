"""Start skillbus services as processes, wait until they serve, stop every one of them.

For the tests (tests/conftest.py), the benchmarks and scripts; the services themselves
do not use it.

    services = Services(Path("/tmp/run"))
    try:
        endpoint = services.router()                 # tcp/127.0.0.1:<free port>
        services.worker("workers", n=2)              # returns once both worker processes serve
        services.recorder(Path("/tmp/run/demos.sqlite"))
        wait_for_subscriber(endpoint, "some/key")    # a subscriber on some/key is known to the router
    finally:
        services.cleanup()                           # SIGTERM, then SIGKILL what is left

Every process is ``python -m skillbus.cli ...`` in its own session (process group), its
output in ``<workdir>/<name>.log``. ``router``, ``worker`` and ``recorder`` pass
``--ready-file <workdir>/<name>.ready`` and return once the service wrote it
(skillbus.bus.ready); they raise :class:`ServiceError` with the end of the service's log if
it exits first or the timeout passes. Nothing is read from the logs to decide readiness.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from skillbus.bus.ready import read_ready_file
from skillbus.errors import SkillbusError

__all__ = ["Services", "ServiceError", "OTHER_CLASS", "end_on_signals", "free_port", "stop_processes",
           "wait_ready_file", "wait_for_subscriber", "wait_for_queryable"]


class ServiceError(SkillbusError, RuntimeError):
    """A service did not come up: it exited, or did not serve within its timeout."""


#: The environment of a process of another numeric class than a pinned one, on any x86-64
#: machine with AVX2 (skillbus.fpenv): its machine's own kernels, and OpenBLAS's AVX ones,
#: which sum in another order than the pinned Haswell kernels.
OTHER_CLASS = {"SKILLBUS_NATIVE_FLOAT": "1", "OPENBLAS_CORETYPE": "Sandybridge"}


def _terminate(signum: int, _frame: Any) -> None:
    raise SystemExit(128 + signum)


def end_on_signals() -> None:
    """Make SIGTERM and SIGHUP end this process through its ``finally`` clauses (SystemExit
    128 + the signal), as Ctrl-C does, so that a script killed with ``kill`` still runs its
    :meth:`Services.cleanup` and leaves no router or worker behind. Call it in the main
    thread of a script that starts services."""
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGHUP, _terminate)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 (now; nothing holds it for the caller)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def log_tail(log: Path, chars: int = 3000) -> str:
    try:
        return log.read_text(errors="replace")[-chars:]
    except FileNotFoundError:
        return "(no log)"


def wait_ready_file(proc: subprocess.Popen, ready: Path, log: Path, timeout: float, what: str) -> dict:
    """The content of ``ready`` once ``proc`` wrote it; ServiceError (with the end of
    ``log``) if ``proc`` exits first or ``timeout`` seconds pass."""
    deadline = time.monotonic() + timeout
    while True:
        info = read_ready_file(ready)
        if info is not None:
            return info
        if proc.poll() is not None:
            raise ServiceError(f"{what} exited with {proc.returncode} before it served; the end of {log}:\n"
                               f"{log_tail(log)}")
        if time.monotonic() > deadline:
            raise ServiceError(f"timed out after {timeout} s waiting for {what} (no {ready}); the end of {log}:\n"
                               f"{log_tail(log)}")
        time.sleep(0.02)


def _exited(proc: subprocess.Popen, deadline: float) -> bool:
    """Whether ``proc`` exits by ``deadline``, without reaping it: while it is a zombie its
    pid, hence its process group's id, cannot be reused, so a SIGKILL to the group after
    this reaches only what we started."""
    while True:
        if proc.returncode is not None:
            return True
        try:
            if os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return True
        except ChildProcessError:  # reaped elsewhere
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def stop_processes(procs: Sequence[subprocess.Popen], timeout: float = 10.0) -> None:
    """Stop processes started each in its own process group, children included: SIGTERM to
    every group still running (last started first), then, after at most ``timeout``
    seconds in all, SIGKILL to every group (whatever is left of it) and reap."""
    for proc in reversed(procs):
        if proc.returncode is None and not _exited(proc, 0.0):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for proc in procs:
        _exited(proc, deadline)
        with contextlib.suppress(ProcessLookupError):  # whatever is left of the group, children included
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _matched(entity: Any) -> bool:
    # zenoh-python 1.10 returns a MatchingStatus from ``matching_status`` (its stub says bool).
    status = entity.matching_status
    return bool(getattr(status, "matching", status))


def _wait_for_match(where: Any, key: str, queryable: bool, timeout: float) -> None:
    from skillbus.bus.transport import TransportConfig, open_session

    session = open_session(TransportConfig(connect=(where,))) if isinstance(where, str) else where
    try:
        entity = session.declare_querier(key) if queryable else session.declare_publisher(key)
        matched = threading.Event()
        listener = entity.declare_matching_listener(lambda status: matched.set() if status.matching else None)
        try:
            if not (_matched(entity) or matched.wait(timeout)):
                kind = "queryable" if queryable else "subscriber"
                seen = f"through the router at {where}" if isinstance(where, str) else "by the session"
                raise TimeoutError(f"no {kind} on {key} seen {seen} within {timeout} s")
        finally:
            listener.undeclare()
            entity.undeclare()
    finally:
        if isinstance(where, str):
            session.close()


def wait_for_subscriber(where: str | Any, key: str, timeout: float = 10.0) -> None:
    """Return once a subscriber matching ``key`` is known (TimeoutError after ``timeout``).

    ``where`` is a router's endpoint: a probe session of its own connects there, so a
    match means the router knows the subscriber and forwards what anyone puts on ``key``;
    or a zenoh Session: that session knows it (through its router, for a client), so what
    it puts on ``key`` reaches it. Zenoh's matching status of a publisher, not a sleep.
    """
    _wait_for_match(where, key, False, timeout)


def wait_for_queryable(where: str | Any, key: str, timeout: float = 10.0) -> None:
    """:func:`wait_for_subscriber` for a queryable answering queries on ``key``."""
    _wait_for_match(where, key, True, timeout)


class Services:
    """`skillbus` subcommands started as processes, each in its own process group; all of
    them stopped by :meth:`cleanup` (or at the end of a ``with`` block).

    Attributes
    ----------
    workdir : Path
        Where the logs (``<name>.log``) and ready files (``<name>.ready``) go.
    procs : list of (Popen, Path)
        Every process started, with its log, in order.
    by_name : dict
        name -> (Popen, Path), the last process started under that name.
    ready : dict
        name -> the content of its ready file (skillbus.bus.ready), for the services waited on.
    endpoint : str or None
        The endpoint of the last router started.
    """

    def __init__(self, workdir: Path, cwd: Path | None = None, cli_cwd: Path | None = None) -> None:
        """``cwd``: the services' working folder (default ``workdir``); ``cli_cwd``: that of
        :meth:`cli` (default this process's)."""
        self.workdir = Path(workdir)
        self.cwd = Path(cwd) if cwd is not None else self.workdir
        self.cli_cwd = cli_cwd
        self.procs: list[tuple[subprocess.Popen, Path]] = []
        self.by_name: dict[str, tuple[subprocess.Popen, Path]] = {}
        self.ready: dict[str, dict] = {}
        self.endpoint: str | None = None

    def __enter__(self) -> Services:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.cleanup()

    def start(self, *args: str, name: str, log_level: str = "info", env: dict | None = None,
              wrap: Sequence[str] = ()) -> tuple[subprocess.Popen, Path]:
        """Start ``skillbus <args>``, output in ``<name>.log``; ``wrap``: a command prefix,
        e.g. ``ip netns exec NS``. Returns at once."""
        log = self.workdir / f"{name}.log"
        cmd = [*wrap, sys.executable, "-m", "skillbus.cli", "--log-level", log_level, *args]
        with open(log, "wb") as out:  # the child has its own copy of the descriptor
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, cwd=self.cwd,
                                    start_new_session=True, env={**os.environ, **(env or {})})
        self.procs.append((proc, log))
        self.by_name[name] = (proc, log)
        return proc, log

    def start_service(self, *args: str, name: str, what: str, timeout: float, log_level: str = "info",
                      env: dict | None = None, wrap: Sequence[str] = ()) -> tuple[subprocess.Popen, Path]:
        """:meth:`start` a router, worker or recorder with ``--ready-file <name>.ready``
        (appended to ``args``) and wait until it serves."""
        ready = self.workdir / f"{name}.ready"
        ready.unlink(missing_ok=True)
        proc, log = self.start(*args, "--ready-file", str(ready), name=name, log_level=log_level, env=env, wrap=wrap)
        self.ready[name] = wait_ready_file(proc, ready, log, timeout, f"{what} (pid {proc.pid})")
        return proc, log

    def router(self, also_on: Sequence[str] = (), endpoint: str | None = None, name: str = "router",
               timeout: float = 20.0) -> str:
        """Start a router on ``endpoint`` (default tcp/127.0.0.1:<a free port>) and on the
        addresses ``also_on``, same port; returns its endpoint once it listens."""
        endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        port = endpoint.rsplit(":", 1)[1]
        extra = [a for addr in also_on for a in ("--listen", f"tcp/{addr}:{port}")]
        self.endpoint = endpoint
        self.start_service("router", "--listen", endpoint, *extra, name=name, what=f"the router {name} to listen",
                           timeout=timeout)
        return endpoint

    def worker(self, name: str, n: int = 1, log_level: str = "info", host: Any = None, extra: Sequence[str] = (),
               timeout: float = 30.0, env: dict | None = None) -> tuple[subprocess.Popen, Path]:
        """``n`` worker processes under one `skillbus worker -n n` (``extra``: more of its
        options), connected to the last router; returns once all ``n`` serve. ``host``: a
        skillbus.testing.wanlab Host to run it on (through the host's gateway to the router);
        ``env``: variables set for it (:data:`OTHER_CLASS` makes a worker of another
        numeric class)."""
        if self.endpoint is None:
            raise ServiceError("start a router first")
        endpoint, wrap = self.endpoint, ()
        if host is not None:
            endpoint, wrap = self.endpoint.replace("127.0.0.1", host.gateway), tuple(host.command([]))
        return self.start_service("worker", "-n", str(n), *extra, "--connect", endpoint, name=name,
                                  what=f"worker {name} to serve", timeout=timeout, log_level=log_level, wrap=wrap,
                                  env=env)

    def checker(self, checker_id: str, name: str = "checker", log_level: str = "info", timeout: float = 30.0,
                env: dict | None = None) -> tuple[subprocess.Popen, Path]:
        """`skillbus checker --id checker_id`, connected to the last router; returns once it serves."""
        if self.endpoint is None:
            raise ServiceError("start a router first")
        return self.start_service("checker", "--id", checker_id, "--connect", self.endpoint, name=name,
                                  what=f"checker {checker_id} to serve", timeout=timeout, log_level=log_level,
                                  env=env)

    def recorder(self, db: Path, *extra: str, name: str = "recorder", log_level: str = "info",
                 timeout: float = 30.0) -> tuple[subprocess.Popen, Path]:
        """The demonstration recorder on ``db``, connected to the last router."""
        if self.endpoint is None:
            raise ServiceError("start a router first")
        return self.start_service("recorder", "--db", str(db), "--connect", self.endpoint, *extra, name=name,
                                  what=f"{name} to serve", timeout=timeout, log_level=log_level)

    def learner(self, task: Path, out: Path, *extra: str, name: str = "learner") -> tuple[subprocess.Popen, Path]:
        """`skillbus learn TASK --distributed` against the last router; returns at once."""
        if self.endpoint is None:
            raise ServiceError("start a router first")
        return self.start("learn", str(task), "--distributed", "--connect", self.endpoint, "--out", str(out),
                          "--no-progress", *extra, name=name)

    def cli(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        """Run one `skillbus` command to completion, its output captured."""
        return subprocess.run([sys.executable, "-m", "skillbus.cli", *args], stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, timeout=timeout, cwd=self.cli_cwd)

    def pid(self, name: str) -> int:
        return self.by_name[name][0].pid

    def stop(self, name: str, timeout: float = 10.0) -> None:
        """Stop the process ``name`` (and its group): SIGTERM, SIGKILL after ``timeout``."""
        stop_processes([self.by_name[name][0]], timeout)

    def cleanup(self, timeout: float = 10.0) -> None:
        """Stop every process started here (SIGTERM, SIGKILL after ``timeout``)."""
        stop_processes([proc for proc, _ in self.procs], timeout)
