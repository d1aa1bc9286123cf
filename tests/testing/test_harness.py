"""skillbus.testing.harness: a script that starts services and is killed leaves none behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

SCRIPT = textwrap.dedent("""
    import skillbus, sys, time
    from pathlib import Path
    from skillbus.testing.harness import Services, end_on_signals
    end_on_signals()
    services = Services(Path(sys.argv[1]))
    try:
        services.router()
        print(services.pid("router"), flush=True)
        time.sleep(120)
    finally:
        services.cleanup()
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has ended
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_script_killed_with_a_signal_stops_the_services_it_started(tmp_path: Path, sig: int) -> None:
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        router = int(proc.stdout.readline())
        assert _alive(router)
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 128 + sig
        deadline = time.monotonic() + 10
        while _alive(router) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(router), "the router outlived the script that started it"
    finally:
        proc.kill()
        proc.wait()
