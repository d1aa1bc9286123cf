"""The live viewers, started the way a user starts them.

(a) ``skillbus learn --rerun-serve``: headless Chromium opens the URL the learner logs. The
    page must show the run: the viewer's own state (``window._handle.viewer_state()``, the
    Viewer Control API's GetStateResponse, which names the open recordings and each view's
    reports) has the run's recording, and the screenshot has the run's trajectories in
    their colour. The same checks fail on a web viewer that gets no data (a page pointed
    at a port where nothing listens).
(b) ``skillbus learn --rerun-spawn`` under Xvfb: a native viewer starts, outlives the learner
    (Rerun detaches it) and has the whole recording, asked through
    ``rerun.experimental.ViewerClient``; its UR5 view has no reports (the warning icon).

Both use Rerun's fixed ports (gRPC 9876, web viewer 9090, skillbus.runs.viz.GRPC_PORT/WEB_PORT:
the CLI has no option for them) and skip when one is taken. They need Debian's packages
chromium (a), xvfb and mesa-vulkan-drivers (b: lavapipe, the viewer's software renderer),
and skip without them. Every process started here is killed, with its group, at the end.

``python -m tests.test_viz_viewers URL OUT.png`` screenshots a web viewer (docs/screenshot.sh).
"""

from __future__ import annotations

import base64
import contextlib
import glob
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from skillbus.runs.viz import GRPC_PORT, WEB_PORT

from ..conftest import ROOT, free_port, wait_for

TASK = ROOT / "tasks" / "paper_5_1.toml"
pytestmark = [pytest.mark.slow, pytest.mark.viewer]

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
XVFB = shutil.which("Xvfb")
LAVAPIPE = glob.glob("/usr/share/vulkan/icd.d/lvp_icd*.json") + glob.glob("/etc/vulkan/icd.d/lvp_icd*.json")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SIZE = (1280, 800)

# Printable bytes of the viewer's encoded GetStateResponse (its strings are plain UTF-8).
STATE_JS = """(() => { const h = window._handle; if (!h) return null;
  let s = ''; for (const b of h.viewer_state()) s += (b >= 32 && b < 127) ? String.fromCharCode(b) : '|';
  return s; })()"""

# Pixels of the run's colour (bayes-pi2, skillbus.runs.viz._COLORS) below the top bar, where the
# orange "Software rasterizer" badge is: the joint trajectories and the flange path.
COUNT_JS = """(async (png) => {
  const img = await createImageBitmap(await (await fetch('data:image/png;base64,' + png)).blob());
  const c = new OffscreenCanvas(img.width, img.height), g = c.getContext('2d');
  g.drawImage(img, 0, 0);
  const d = g.getImageData(0, 0, img.width, img.height).data;
  let n = 0;
  for (let i = Math.floor(0.06 * img.height) * img.width * 4; i < d.length; i += 4)
    if (Math.abs(d[i] - 230) < 25 && Math.abs(d[i + 1] - 85) < 25 && Math.abs(d[i + 2] - 13) < 25) n++;
  return n; })"""
MIN_RUN_PIXELS = 150  # a run shows 400-1000 at 1280x800; a viewer without data 0


def _port_taken(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Rerun's servers: TIME_WAIT is no owner
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def _skip_unless_ports_free(*ports: int) -> None:
    taken = [p for p in ports if _port_taken(p)]
    if taken:
        pytest.skip(f"port(s) {taken} in use (a Rerun viewer running?): --rerun-serve/--rerun-spawn use fixed ports")


def _kill_group(proc: subprocess.Popen, timeout: float = 10) -> None:
    """SIGTERM, then SIGKILL, the process group of ``proc`` (started with start_new_session)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout)
            if sig == signal.SIGTERM:
                continue
        except subprocess.TimeoutExpired:
            continue
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout)


def _learn(tmp_path: Path, out: Path, *extra: str, updates: int, env: dict | None = None) -> tuple[subprocess.Popen, Path]:
    log = tmp_path / "learn.log"
    with open(log, "wb") as log_file:  # the child holds its own copy of the fd
        proc = subprocess.Popen(
            [sys.executable, "-m", "skillbus.cli", "learn", str(TASK), "--updates", str(updates), "--seed", "4",
             "--out", str(out), "--no-progress", *extra],
            stdout=log_file, stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp_path,
            env={**os.environ, **(env or {})},
        )
    return proc, log


class Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (fds 3 and 4).

    A plain ``--screenshot`` captures before the viewer's wasm has started, so the page is
    loaded, waited on and captured over the protocol instead; no websocket client needed.
    """

    def __init__(self, profile: Path, log: Path) -> None:
        profile.mkdir(parents=True, exist_ok=True)
        to_chrome, self._cmd = os.pipe()
        self._res, from_chrome = os.pipe()

        def fds() -> None:  # in the child: its ends as fds 3 and 4, inheritable
            import fcntl

            a, b = fcntl.fcntl(to_chrome, fcntl.F_DUPFD, 10), fcntl.fcntl(from_chrome, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        with open(log, "wb") as log_file:
            self.proc = subprocess.Popen(
                [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={SIZE[0]},{SIZE[1]}",
                 "--remote-debugging-pipe", "about:blank"],
                stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT, close_fds=False,
                preexec_fn=fds, start_new_session=True,
            )
        os.close(to_chrome)
        os.close(from_chrome)
        self._buf = b""
        self._id = 0
        page = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True})["sessionId"]
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": SIZE[0], "height": SIZE[1], "deviceScaleFactor": 1, "mobile": False}, page=True)
        self.call("Page.enable", page=True)

    def call(self, method: str, params: dict | None = None, page: bool = False, timeout: float = 60) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if page:
            msg["sessionId"] = self.session
        os.write(self._cmd, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" not in self._buf:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([self._res], [], [], left)[0]:
                    raise TimeoutError(f"Chromium did not answer {method} within {timeout} s")
                chunk = os.read(self._res, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"Chromium exited (code {self.proc.poll()}) during {method}")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:  # anything else is an event
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def evaluate(self, expression: str, timeout: float = 60):
        result = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True, "awaitPromise": True},
                           page=True, timeout=timeout)
        if "exceptionDetails" in result:
            raise RuntimeError(f"page script failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def open(self, url: str) -> None:
        self.call("Page.navigate", {"url": url}, page=True)

    def screenshot(self) -> str:
        """The page as a base64 PNG."""
        return self.call("Page.captureScreenshot", {"format": "png"}, page=True)["data"]

    def viewer_state(self) -> str | None:
        """The printable text of the viewer's state, or None before its wasm has started."""
        return self.evaluate(STATE_JS)

    def run_pixels(self, png: str) -> int:
        return int(self.evaluate(f"{COUNT_JS}({json.dumps(png)})"))

    def close(self) -> None:
        for fd in (self._cmd, self._res):
            with contextlib.suppress(OSError):
                os.close(fd)
        _kill_group(self.proc)


def watch_web_viewer(browser: Chromium, url: str, run_id: str, timeout: float) -> tuple[bool, str | None, str, int]:
    """Open ``url`` and poll until the viewer shows the recording ``run_id`` (or ``timeout``).

    Shows = its state has the recording and its ``update`` timeline, and the screenshot has
    at least MIN_RUN_PIXELS of the run's colour. Returns (shown, state, png, pixels).
    """
    browser.open(url)
    deadline = time.monotonic() + timeout
    state, png, pixels = None, "", 0
    while time.monotonic() < deadline:
        time.sleep(2)
        state = browser.viewer_state()
        if state and f"recording_id={run_id}" in state and "update" in state:
            png = browser.screenshot()
            pixels = browser.run_pixels(png)
            if pixels >= MIN_RUN_PIXELS:
                return True, state, png, pixels
    if not png:
        png = browser.screenshot()
        pixels = browser.run_pixels(png)
    return False, state, png, pixels


@pytest.fixture
def browser(tmp_path):
    if CHROMIUM is None:
        pytest.skip("chromium not installed (Debian: apt-get install chromium)")
    b = Chromium(tmp_path / "profile", tmp_path / "chromium.log")
    try:
        yield b
    finally:
        b.close()


def test_served_web_viewer_shows_the_run(tmp_path, browser):
    _skip_unless_ports_free(GRPC_PORT, WEB_PORT)
    out = tmp_path / "run"
    # After the run the learner keeps serving the whole recording until Ctrl-C: the page
    # is opened only then, and must still get the run from its start.
    learner, log = _learn(tmp_path, out, "--rerun-serve", updates=3)
    try:
        line = wait_for(lambda: re.search(rb"web viewer: open (\S+)", log.read_bytes()) or learner.poll() is not None,
                        60, "the learner to log the web viewer's URL")
        assert line is not True, log.read_text()  # the learner ended without serving
        url = line.group(1).decode()
        assert url == f"http://127.0.0.1:{WEB_PORT}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{GRPC_PORT}%2Fproxy"
        wait_for(lambda: b"the run is finished; web viewer still at" in log.read_bytes() or learner.poll() is not None,
                 120, "the run to finish and keep serving")
        assert learner.poll() is None, log.read_text()  # it must not exit before Ctrl-C
        assert json.loads((out / "run.json").read_text())["status"] == "finished"  # results first
        shown, state, png, pixels = watch_web_viewer(browser, url, out.name, timeout=90)
        (tmp_path / "web.png").write_bytes(base64.b64decode(png))
        assert shown, f"the web viewer did not show run {out.name}: {pixels} px of its colour, state {state!r:.2000}"
        # No view reports a failure (e.g. "No transform path ..."), once the static data is in.
        clean = wait_for(lambda: "No transform path" not in (browser.viewer_state() or ""), 60, "no view reports")
        assert clean
        learner.send_signal(signal.SIGINT)  # Ctrl-C ends the serving, not the run: exit 0
        assert learner.wait(30) == 0, log.read_text()
    finally:
        _kill_group(learner)


def test_the_web_viewer_check_fails_without_data(tmp_path, browser):
    """The same checks on a web viewer whose gRPC URL has nothing behind it."""
    web_port, nothing = free_port(), free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", "import time, rerun as rr\n"
         f"rr.serve_web_viewer(web_port={web_port}, open_browser=False)\ntime.sleep(300)"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    try:
        wait_for(lambda: _port_taken(web_port), 30, "the web viewer server")
        url = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{nothing}%2Fproxy"
        shown, state, png, pixels = watch_web_viewer(browser, url, "run", timeout=25)
        assert state is not None, "the viewer's wasm did not start"  # the page itself did load
        assert not shown and pixels < MIN_RUN_PIXELS and "recording_id=" not in state
    finally:
        _kill_group(server)


# ----------------------------------------------------------------------------- native


def _processes_with(token: str) -> list[int]:
    """Pids whose environment holds ``token`` (the spawned viewer inherits the learner's)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if token.encode() in (entry / "environ").read_bytes():
                    pids.append(int(entry.name))
            except OSError:  # gone, or not ours to read
                pass
    return pids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill_pids(pids: list[int], timeout: float = 10) -> None:
    """SIGTERM, then SIGKILL, these pids (the detached viewer is no child of ours)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(map(_alive, pids)):
            time.sleep(0.1)
        if not any(map(_alive, pids)):
            return


@pytest.fixture
def xvfb(tmp_path):
    if XVFB is None:
        pytest.skip("Xvfb not installed (Debian: apt-get install xvfb)")
    if not LAVAPIPE:
        pytest.skip("no software Vulkan renderer for the viewer (Debian: apt-get install mesa-vulkan-drivers)")
    read, write = os.pipe()
    with open(tmp_path / "xvfb.log", "wb") as log_file:
        proc = subprocess.Popen([XVFB, "-displayfd", str(write), "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                                pass_fds=(write,), stdout=subprocess.DEVNULL, stderr=log_file, start_new_session=True)
    os.close(write)
    try:
        ready = select.select([read], [], [], 30)[0]
        number = os.read(read, 64).decode().strip() if ready else ""
        assert number.isdigit(), f"Xvfb did not start: {(tmp_path / 'xvfb.log').read_text()}"
        yield f":{number}"
    finally:
        os.close(read)
        _kill_group(proc)


def test_spawned_native_viewer_gets_the_recording(tmp_path, xvfb):
    import rerun.experimental as rrx

    _skip_unless_ports_free(GRPC_PORT)
    out, token = tmp_path / "run", f"SKILLBUS_TEST_VIEWER={uuid.uuid4().hex}"
    key, value = token.split("=")
    # PATH without the venv: the learner must find the venv's `rerun` itself.
    learner, log = _learn(tmp_path, out, "--rerun-spawn", updates=3,
                          env={"DISPLAY": xvfb, key: value, "PATH": "/usr/bin:/bin"})
    viewers: list[int] = []
    try:
        assert learner.wait(180) == 0, log.read_text()
        viewers = [p for p in _processes_with(token) if p != learner.pid]
        assert viewers, f"no viewer process started: {log.read_text()}"
        client = wait_for(lambda: _connect(rrx, f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"), 30,
                          "the viewer's gRPC server")

        def complete():
            state = client.get_state()
            rec = next((r for r in state.recordings if r.store_id.endswith(f":{out.name}")), None)
            update = rec and next((t for t in rec.timelines if t.name == "update"), None)
            return state if update and update.end == 3 and not state.loading else None

        state = wait_for(complete, 60, f"the viewer to hold recording {out.name} up to update 3")
        (ur5,) = [v for v in state.views if v.name == "UR5"]
        assert ur5.view_class == "3D" and ur5.origin == "/robot"
        assert ur5.reports == [], ur5.reports  # the view's warning icon
        png = client.take_screenshot(ur5.view_id)
        (tmp_path / "ur5.png").write_bytes(png)
        try:
            import numpy as np
            from PIL import Image
        except ImportError:  # Pillow is not a test dependency: the state above is the check
            return
        import io

        rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3).astype(int)
        path = (np.abs(rgb - (230, 85, 13)) < 25).all(axis=1).sum()
        arm = len(np.unique(rgb @ np.array([65536, 256, 1])))
        assert path >= 50 and arm >= 500, (path, arm)  # the flange path and the shaded meshes
    finally:
        _kill_group(learner)
        _kill_pids(viewers or [p for p in _processes_with(token) if p != learner.pid])


def _connect(rrx, url: str):
    try:
        client = rrx.ViewerClient.connect(url)
        client.get_state()
        return client
    except Exception:  # not up yet
        return None


# ------------------------------------------------------------------------- docs


def main(argv: list[str]) -> int:
    """``URL OUT.png [RUN_ID]``: screenshot a web viewer once it shows a recording."""
    url, out = argv[0], Path(argv[1])
    run_id = argv[2] if len(argv) > 2 else ""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        b = Chromium(Path(tmp) / "profile", Path(tmp) / "chromium.log")
        try:
            shown, state, png, pixels = watch_web_viewer(b, url, run_id, timeout=120)
            time.sleep(5)  # let it draw the rest of what it got
            out.write_bytes(base64.b64decode(b.screenshot()))
        finally:
            b.close()
    print(f"wrote {out} ({'shows' if shown else 'does NOT show'} the run: {pixels} px of its colour)")
    return 0 if shown else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
