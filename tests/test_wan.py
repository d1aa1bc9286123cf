"""The rollout service over an emulated wide-area link (skillbus.testing.wanlab).

Workers and `skillbus status` run in network namespaces behind a delay line of a given
round trip; the router, learner and local workers on this machine. Needs root: skipped,
with the reason, otherwise. Results must equal the in-process run bit for bit whatever
the latency; the timing figures are benchmarks/wan.py's, not asserted here.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from skillbus.learn.loop import learn, task_demos
from skillbus.runs.folder import read_curve, read_run
from skillbus.task.spec import load_task
from skillbus.testing.wanlab import Wan, unavailable

from .conftest import ROOT, wait_for

TASK = ROOT / "tasks" / "paper_5_1.toml"
_REASON = unavailable()
pytestmark = [pytest.mark.slow, pytest.mark.root, pytest.mark.skipif(_REASON is not None, reason=f"no WAN emulation: {_REASON}")]


@pytest.fixture
def wan():
    """Emulated hosts; ask for it before ``services`` so that the processes on the hosts
    are stopped before their links go."""
    with Wan() as w:
        yield w


def _connect_times(host, n: int = 4) -> list[float]:
    server = socket.socket()
    server.bind((host.gateway, 0))
    server.listen()
    port = server.getsockname()[1]

    def accept():
        for _ in range(n):
            server.accept()[0].close()

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    code = (f"import socket, time\nfor _ in range({n}):\n t = time.monotonic()\n"
            f" socket.create_connection(('{host.gateway}', {port}), timeout=10).close()\n"
            f" print(time.monotonic() - t)")
    out = subprocess.run(host.command([sys.executable, "-c", code]), capture_output=True, text=True, timeout=60)
    server.close()
    assert out.returncode == 0, out.stderr
    return [float(x) for x in out.stdout.split()]


def test_the_link_adds_its_round_trip_and_is_removed_on_close():
    with Wan() as wan:
        host = wan.add_host(rtt=0.2)
        namespace = host.namespace
        times = _connect_times(host)
        # A TCP connect is one round trip (ARP is not delayed).
        assert all(0.2 <= t < 0.3 for t in times), times
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert namespace not in listed
    assert "10.213." not in subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True).stdout


def test_loss_drops_a_seeded_share_of_frames(wan):
    host = wan.add_host(rtt=0.0, loss=0.3, seed=1)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind((host.gateway, 0))
    sink.settimeout(1.0)
    port = sink.getsockname()[1]
    code = (f"import socket, time\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
            f"for i in range(20):\n s.sendto(b'warm', ('{host.gateway}', {port})); time.sleep(0.02)\n"
            f"for i in range(400):\n s.sendto(str(i).encode(), ('{host.gateway}', {port})); time.sleep(0.001)\n")
    subprocess.run(host.command([sys.executable, "-c", code]), check=True, timeout=60)
    got = set()
    try:
        while True:
            data = sink.recv(64)
            if data != b"warm":
                got.add(int(data))
    except TimeoutError:
        pass
    assert 0.55 * 400 < len(got) < 0.85 * 400, len(got)


@pytest.fixture(scope="module")
def task():
    return load_task(TASK)


@pytest.mark.processes
def test_far_workers_give_the_in_process_weights_and_backups_are_counted(wan, services, task, tmp_path):
    near = wan.add_host(rtt=0.0)
    far = wan.add_host(rtt=0.3)
    services.router(also_on=(near.gateway, far.gateway))
    local, _ = services.worker("local")
    services.worker("far", host=far)
    out = tmp_path / "mixed"
    proc, log = services.learner(TASK, out, "--updates", "3", "--algorithm", "bayes-pi2", "--seed", "0")
    proc.wait(timeout=180)
    assert proc.returncode == 0, log.read_text()[-3000:]
    meta, arrays = read_run(out)
    reference = learn(task, "bayes-pi2", 0, demos=task_demos(task), max_updates=3).weights
    assert np.array_equal(arrays["weights"], reference)
    bus = meta["bus"]
    assert {"backups", "duplicates", "redispatched"} <= set(bus)
    # A backup's losing copy, when it arrives in time, is dropped as a duplicate, never accepted twice.
    assert bus["duplicates"] <= bus["backups"] + bus["redispatched"]
    assert meta["rollouts"] == 30

    # Two workers behind 0.3 s links and nothing local: they do all the work, right.
    services.worker("far2", host=far)
    local.terminate()
    local.wait(10)
    out2 = tmp_path / "far"
    proc, log = services.learner(TASK, out2, "--updates", "3", "--algorithm", "bayes-pi2", "--seed", "0",
                                 name="learner2")
    proc.wait(timeout=240)
    assert proc.returncode == 0, log.read_text()[-3000:]
    assert np.array_equal(read_run(out2)[1]["weights"], reference)


@pytest.mark.processes
def test_status_from_far_away_waits_for_the_answer_or_says_none_came(wan, services, tmp_path):
    far = wan.add_host(rtt=1.2)
    services.router(also_on=(far.gateway,))
    services.worker("local")
    # A run that goes on for the whole test: no tolerance stop, no convergence stop.
    long_task = tmp_path / "long.toml"
    long_task.write_text(TASK.read_text().replace("stop_rel_change = 1e-4", "stop_rel_change = 0.0\ntolerance = 0.0"))
    out = tmp_path / "long"
    services.learner(long_task, out, "--updates", "5000", "--algorithm", "bayes-pi2", "--seed", "0", "--no-rerun")
    wait_for(lambda: (out / "curve.csv").exists() and len(read_curve(out)["update"]) > 1, 120,
             "the run to make an update")
    endpoint = services.endpoint.replace("127.0.0.1", far.gateway)
    status = [sys.executable, "-m", "skillbus.cli", "status", "--connect", endpoint]
    started = time.monotonic()
    done = subprocess.run(far.command(status), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 run(s)" in done.stdout and "1 worker(s) alive" in done.stdout, done.stdout
    assert time.monotonic() - started >= 1.2
    # A timeout shorter than the round trip: "no answer", exit 1, never "0 runs" and success.
    done = subprocess.run(far.command([*status, "--timeout", "1"]), capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stdout
    assert "no answer from the router within 1 s" in done.stdout
