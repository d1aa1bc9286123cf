"""`--ready-file`: a router, workers and a recorder as processes on 127.0.0.1 write it
once they serve (not before), with the documented content (skillbus.bus.ready), and remove
it when they stop."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from skillbus.bus.ready import ReadyFile, read_ready_file
from skillbus.bus.transport import TransportConfig, keys, open_session
from skillbus.errors import UsageError
from skillbus.testing.harness import ServiceError, wait_for_subscriber

from ..conftest import ROOT, free_port, wait_for

pytestmark = pytest.mark.slow


def _stop(proc: subprocess.Popen) -> int:
    os.killpg(proc.pid, signal.SIGTERM)
    return proc.wait(30)


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _live_workers(endpoint: str) -> set[str]:
    session = open_session(TransportConfig(connect=(endpoint,)))
    try:
        return {keys.last(str(r.ok.key_expr)) for r in session.liveliness().get(keys.workers, timeout=2)
                if r.ok is not None}
    finally:
        session.close()


def test_ready_file_is_written_whole_replaces_a_stale_one_and_checks_its_folder(tmp_path):
    path = tmp_path / "svc.ready"
    path.write_text("left by a process killed with SIGKILL")
    ready = ReadyFile(path)
    assert not path.exists()  # a stale file speaks for nobody
    ready.write("router", endpoints=["tcp/127.0.0.1:1"])
    assert read_ready_file(path) == {"service": "router", "pid": os.getpid(), "endpoints": ["tcp/127.0.0.1:1"]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["svc.ready"]  # no temporary file left
    ready.remove()
    ready.remove()
    assert read_ready_file(path) is None
    ReadyFile(None).write("router")  # no --ready-file: nothing to do
    with pytest.raises(UsageError, match="does not exist"):
        ReadyFile(tmp_path / "no" / "such" / "folder.ready")
    done = subprocess.run([sys.executable, "-m", "skillbus.cli", "router", "--listen", f"tcp/127.0.0.1:{free_port()}",
                           "--ready-file", str(tmp_path / "no" / "r.ready")], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert done.returncode == 2 and "the folder" in done.stderr and "does not exist" in done.stderr


@pytest.mark.processes
def test_router_writes_its_ready_file_once_it_listens_and_removes_it_on_exit(services, tmp_path):
    endpoint = services.router()
    router, _ = services.by_name["router"]
    info = json.loads((tmp_path / "router.ready").read_text())
    assert info == {"service": "router", "pid": router.pid, "zid": info["zid"], "endpoints": [endpoint]}
    assert len(info["zid"]) >= 16 and int(info["zid"], 16) > 0
    port = int(endpoint.rsplit(":", 1)[1])
    socket.create_connection(("127.0.0.1", port), timeout=5).close()  # listening now, not some time later
    open_session(TransportConfig(connect=(endpoint,))).close()
    assert _stop(router) == 0
    assert not (tmp_path / "router.ready").exists()


@pytest.mark.processes
def test_a_router_that_cannot_listen_writes_no_ready_file(services, tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        with pytest.raises(ServiceError, match="exited with 2 before it served") as err:
            services.router(endpoint=endpoint, name="busy")
    assert "busy.log" in str(err.value) and "cannot open a Zenoh session" in str(err.value)  # the end of its log
    assert not (tmp_path / "busy.ready").exists()


@pytest.mark.processes
def test_worker_writes_its_ready_file_only_once_it_serves(services, tmp_path):
    """Started before its router: no file while it cannot connect; the file once it serves,
    naming the worker whose token and job subscriber are on the bus."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    ready = tmp_path / "w.ready"
    with socket.socket() as fake:  # a TCP listener that is no router: the worker's connection goes nowhere
        fake.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        fake.bind(("127.0.0.1", port))
        fake.listen()
        fake.settimeout(60)
        worker, wlog = services.start("worker", "-n", "1", "--connect", endpoint, "--connect-timeout", "-1",
                                      "--ready-file", str(ready), name="w")
        conn, _ = fake.accept()  # the worker is trying to open its session ...
        conn.close()
        assert worker.poll() is None, wlog.read_text()
        assert not ready.exists()  # ... and does not serve yet
    services.router(endpoint=endpoint)
    info = wait_for(lambda: read_ready_file(ready), 60, "the worker's ready file")
    (wid,) = [w["id"] for w in info["workers"]]
    assert info == {"service": "worker", "pid": worker.pid, "processes": 1, "workers": [{"id": wid, "pid": worker.pid}]}
    assert f"worker {wid} serving" in wlog.read_text()
    assert wid in wait_for(lambda: _live_workers(endpoint), 10, "the worker's token")
    wait_for_subscriber(endpoint, keys.job(wid))
    assert _stop(worker) == 0
    assert not ready.exists()


@pytest.mark.processes
def test_worker_with_two_processes_lists_both_and_rewrites_the_file_for_a_replacement(services, tmp_path):
    endpoint = services.router()
    parent, wlog = services.worker("w", n=2)  # returns once the file is there
    ready = tmp_path / "w.ready"
    info = read_ready_file(ready)
    assert info["service"] == "worker" and info["pid"] == parent.pid and info["processes"] == 2
    ids = [w["id"] for w in info["workers"]]
    pids = [w["pid"] for w in info["workers"]]
    assert len(set(ids)) == 2 and len(set(pids)) == 2 and parent.pid not in pids
    assert all(_ppid(pid) == parent.pid for pid in pids)  # the parent's worker processes
    assert all(f"worker {wid} serving (pid {pid})" in wlog.read_text() for wid, pid in zip(ids, pids, strict=True))
    wait_for(lambda: set(ids) <= _live_workers(endpoint), 10, "both tokens")
    # A crashed worker process is replaced: the file lists the replacement once it serves.
    os.kill(pids[0], signal.SIGKILL)

    def replaced():
        now = read_ready_file(ready)
        return now if now is not None and pids[0] not in [w["pid"] for w in now["workers"]] else None

    again = wait_for(replaced, 60, "the file to list the replacement")
    assert again["processes"] == 2 and len(again["workers"]) == 2
    assert again["workers"][1] == info["workers"][1] and again["workers"][0]["id"] not in ids
    assert _stop(parent) == 0
    assert not ready.exists()
    assert not any(Path(f"/proc/{w['pid']}").exists() for w in again["workers"])  # stopped with their parent


@pytest.mark.processes
def test_recorder_writes_its_ready_file_once_it_serves_and_removes_it_on_exit(services, tmp_path):
    services.router()
    db = tmp_path / "demos.sqlite"
    recorder, _ = services.recorder(db)
    info = read_ready_file(tmp_path / "recorder.ready")
    assert info == {"service": "recorder", "pid": recorder.pid, "db": str(db), "demonstrations": 0,
                    "schema": info["schema"]}
    listed = services.cli("demos", "list", "--connect", services.endpoint, timeout=60)  # it answers
    assert listed.returncode == 0, listed.stderr
    assert _stop(recorder) == 0
    assert not (tmp_path / "recorder.ready").exists()
