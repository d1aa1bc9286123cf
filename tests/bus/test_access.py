"""Access control with Zenoh's own transport authentication and TLS, on 127.0.0.1.

The router requires a user/password (usrpwd) or TLS; a worker with the right credentials
serves a real learner; a session with wrong or no credentials cannot connect at all, so
it can neither publish work nor read results."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from skillbus.bus.transport import TransportConfig, open_session
from skillbus.runs.folder import read_run

from ..conftest import ROOT, free_port

TASK = ROOT / "tasks" / "paper_5_1.toml"
pytestmark = [pytest.mark.slow, pytest.mark.processes]


def _router(services, config: Path, endpoint: str) -> None:
    services.endpoint = endpoint
    services.start_service("router", "--config", str(config), name="router", what="the router to listen", timeout=20)


def _client_config(path: Path, body: str) -> Path:
    path.write_text("{ mode: \"client\", scouting: { multicast: { enabled: false } }, " + body + " }")
    return path


def _learn_through(services, tmp_path: Path, client_cfg: Path) -> dict:
    out = tmp_path / "run"
    proc, log = services.start("learn", str(TASK), "--distributed", "--config", str(client_cfg), "--connect",
                               services.endpoint, "--updates", "2", "--out", str(out), "--no-progress",
                               "--no-rerun", name="learner")
    proc.wait(timeout=120)
    assert proc.returncode == 0, log.read_text()[-2000:]
    meta, arrays = read_run(out)
    return meta


def _cannot_connect(endpoint: str, config: Path | None) -> str:
    with pytest.raises(RuntimeError) as err:
        session = open_session(TransportConfig(connect=(endpoint,), config_file=config))
        session.close()
    return str(err.value)


def test_user_password_authentication(services, tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    (tmp_path / "credentials.txt").write_text("worker:right-worker\nlearner:right-learner\n")
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(  # % formatting: str.format would double every brace of the JSON5
        "{ mode: \"router\", listen: { endpoints: [\"%s\"] }, "  # noqa: UP031
        "scouting: { multicast: { enabled: false } }, "
        "transport: { auth: { usrpwd: { user: \"router\", password: \"router-secret\", dictionary_file: \"%s\" } } } }"
        % (endpoint, tmp_path / "credentials.txt")
    )
    _router(services, router_cfg, endpoint)
    auth = lambda user, pw: f'transport: {{ auth: {{ usrpwd: {{ user: "{user}", password: "{pw}" }} }} }}'
    worker_cfg = _client_config(tmp_path / "worker.json5", auth("worker", "right-worker"))
    learner_cfg = _client_config(tmp_path / "learner.json5", auth("learner", "right-learner"))
    wrong_cfg = _client_config(tmp_path / "wrong.json5", auth("worker", "wrong"))

    services.start_service("worker", "-n", "1", "--config", str(worker_cfg), "--connect", endpoint, name="worker",
                           what="the authenticated worker to serve", timeout=30)
    meta = _learn_through(services, tmp_path, learner_cfg)
    assert meta["status"] == "finished" and meta["rollouts"] == 20

    assert "cannot open a Zenoh session" in _cannot_connect(endpoint, wrong_cfg)
    assert "cannot open a Zenoh session" in _cannot_connect(endpoint, None)


def test_tls(services, tmp_path):
    certs = tmp_path / "certs"
    subprocess.run([str(ROOT / "deploy" / "zenoh" / "make-certs.sh"), "localhost", "127.0.0.1"], check=True,
                   env={"CERT_DIR": str(certs), "PATH": "/usr/bin:/bin"}, capture_output=True)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router_cfg = tmp_path / "router.json5"
    router_cfg.write_text(  # % formatting, as above
        "{ mode: \"router\", listen: { endpoints: [\"%s\"] }, "  # noqa: UP031
        "scouting: { multicast: { enabled: false } }, "
        "transport: { link: { tls: { listen_private_key: \"%s\", listen_certificate: \"%s\", "
        "root_ca_certificate: \"%s\" } } } }"
        % (endpoint, certs / "router-key.pem", certs / "router-cert.pem", certs / "ca-cert.pem")
    )
    _router(services, router_cfg, endpoint)
    client_cfg = _client_config(tmp_path / "client.json5",
                                f'transport: {{ link: {{ tls: {{ root_ca_certificate: "{certs / "ca-cert.pem"}" }} }} }}')
    services.start_service("worker", "-n", "1", "--config", str(client_cfg), "--connect", endpoint, name="worker",
                           what="the TLS worker to serve", timeout=30)
    meta = _learn_through(services, tmp_path, client_cfg)
    assert meta["status"] == "finished" and meta["rollouts"] == 20

    # Without the CA the router's certificate is not trusted; plain TCP does not answer.
    assert "cannot open a Zenoh session" in _cannot_connect(endpoint, None)
    assert "cannot open a Zenoh session" in _cannot_connect(f"tcp/127.0.0.1:{port}", None)
