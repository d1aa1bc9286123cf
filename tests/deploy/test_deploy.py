"""The deployment files (deploy/, .dockerignore) and the connect retry they rely on.

Without Docker or a cluster: the Zenoh connect retry of skillbus.bus.transport against a
router that starts late; the compose files and Kubernetes manifests parsed and checked
against each other and against the real `skillbus` command line (every command parses
with its subcommand's parser, every secret and volume referenced exists, every file a
command names is mounted where it looks); the secrets of deploy/make-secrets.sh driving
a real TLS router with roles; the pinned requirements against pyproject.toml; the build
context's whitelist. With a Docker daemon, deploy/test-compose.sh runs the real thing
(SKILLBUS_TEST_DOCKER=1: builds the images, a few minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import threading
import time
import tomllib
from pathlib import Path

import kubernetes_validate
import pytest
import ruamel.yaml
import zenoh

from skillbus.bus.transport import TransportConfig, add_transport_args, open_session, transport_from_args, zenoh_config
from skillbus.cli import build_parser

from ..conftest import free_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
WORKDIR = "/skillbus"  # the images' working directory (deploy/Dockerfile)
CLIENT_IDENTITY = {"worker": "worker", "learner": "learner", "recorder": "recorder"}  # compose service -> identity


def yaml_loader():
    """ruamel.yaml comes with rosbags, a dependency of skillbus (so it is in the images too)."""
    return ruamel.yaml.YAML(typ="safe")


def load_yaml(path: Path):
    return yaml_loader().load(path.read_text())


def load_yaml_all(path: Path) -> list:
    return [d for d in yaml_loader().load_all(path.read_text()) if d]


def interpolate(text: str) -> str:
    """Compose's ${VAR:-default} and ${VAR} with an empty environment."""
    return re.sub(r"\$\{[A-Za-z_][A-Za-z0-9_]*(?::?-([^}]*))?\}", lambda m: m.group(1) or "", text)


def argv_of(command) -> list[str]:
    """A compose command (list, or a string that compose splits like a shell) with the
    defaults of its variables."""
    if isinstance(command, str):
        return shlex.split(interpolate(command))
    return [interpolate(str(c)) for c in command]


def parse_skillbus(argv: list[str]) -> argparse.Namespace:
    """Parse as `skillbus ARGV` would (the parser of ARGV[0] only): an unknown command or
    option fails the test."""
    try:
        return build_parser(only=argv[0]).parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"`skillbus {shlex.join(argv)}` does not parse (exit {exc.code})")


def option(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def endpoint_files(endpoint: str) -> list[str]:
    """The files an endpoint's configuration (after '#') names: key_file=path;..."""
    config = endpoint.partition("#")[2]
    return [v for k, _, v in (kv.partition("=") for kv in config.split(";") if kv) if k.endswith("_file")]


# ---------------------------------------------------------------- connect retry

def test_connect_timeout_sets_zenoh_connect_retry():
    conf = zenoh_config(TransportConfig(connect=("tcp/127.0.0.1:7447",), connect_timeout=2.5))
    assert json.loads(conf.get_json("connect/timeout_ms")) == 2500
    assert json.loads(conf.get_json("connect/exit_on_failure")) is True
    forever = zenoh_config(TransportConfig(connect_timeout=-1))
    assert json.loads(forever.get_json("connect/timeout_ms")) == -1
    # Unset: Zenoh's own default (a client gives up at once), or the config file's.
    default = zenoh_config(TransportConfig())
    assert json.loads(default.get_json("connect/timeout_ms")) is None
    for bad in (-2, float("nan")):
        with pytest.raises(ValueError, match="--connect-timeout"):
            TransportConfig(connect_timeout=bad)


def test_connect_timeout_flag_reaches_the_transport():
    parser = argparse.ArgumentParser()
    add_transport_args(parser)
    assert transport_from_args(parser.parse_args(["--connect-timeout", "7"])).connect_timeout == 7.0
    assert transport_from_args(parser.parse_args([])).connect_timeout == 0.0
    # Every service has the flag.
    for command in ("worker", "recorder", "learn", "status", "router"):
        args = parse_skillbus([command, *(["tasks/paper_5_1.toml"] if command == "learn" else []),
                               "--connect-timeout", "3"])
        assert transport_from_args(args).connect_timeout == 3.0


@pytest.mark.processes
def test_client_waits_for_a_router_that_starts_late():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    # Without the retry a client gives up at once.
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="cannot open a Zenoh session"):
        open_session(TransportConfig(connect=(endpoint,)))
    assert time.monotonic() - t0 < 1.0
    # With it, it keeps trying until the router is there (started 1 s later).
    routers: list[zenoh.Session] = []
    late = threading.Timer(1.0, lambda: routers.append(
        open_session(TransportConfig(mode="router", connect=(), listen=(endpoint,)))))
    late.start()
    try:
        t0 = time.monotonic()
        session = open_session(TransportConfig(connect=(endpoint,), connect_timeout=20))
        waited = time.monotonic() - t0
        try:
            assert waited >= 0.9
            assert len(session.info.routers_zid()) == 1
        finally:
            session.close()
    finally:
        late.join()
        for r in routers:
            r.close()
    # And gives up when the time is over, saying how long it tried.
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"tried for 1\.5 s"):
        open_session(TransportConfig(connect=(endpoint,), connect_timeout=1.5))
    assert 1.3 < time.monotonic() - t0 < 6


# ---------------------------------------------------------------- images

def test_requirements_pin_every_runtime_dependency_within_its_range():
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    pins = {}
    for line in (DEPLOY / "requirements.txt").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, sep, version = line.partition("==")
            assert sep, f"deploy/requirements.txt: {line!r} is not pinned with =="
            pins[canonicalize_name(name)] = version
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    for spec in pyproject["project"]["dependencies"] + pyproject["build-system"]["requires"]:
        req = Requirement(spec)
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} (pyproject.toml) is missing from deploy/requirements.txt"
        assert req.specifier.contains(pins[name]), f"deploy/requirements.txt pins {name}=={pins[name]}, outside {req}"
    for extra in pyproject["project"]["optional-dependencies"].values():
        for spec in extra:
            name = canonicalize_name(Requirement(spec).name)
            assert name not in pins or name in ("packaging",), f"{name} (an extra) is in the images"


def test_dockerfile_layers_user_and_targets():
    text = (DEPLOY / "Dockerfile").read_text()
    stages = re.findall(r"^FROM \S+ AS (\S+)", text, re.M)
    assert {"worker", "full"} <= set(stages)
    assert stages[-1] == "full"  # the default target
    lines = [line for line in text.splitlines() if line and not line.startswith("#")]
    for target in ("worker", "full"):
        start = next(i for i, line in enumerate(lines) if line.endswith(f"AS {target}"))
        end = next((i for i, line in enumerate(lines) if i > start and line.startswith("FROM ")), len(lines))
        stage = lines[start:end]
        assert "USER skillbus" in stage, f"{target} runs as root"
        source = next(i for i, line in enumerate(stage) if line.startswith("COPY shared"))
        packages = next(i for i, line in enumerate(stage) if line.startswith("COPY --from="))
        assert packages < source, f"{target}: the packages' layer must come before the code's"
        assert any("pip install --no-deps" in line for line in stage[source:])
    assert "pip install --no-deps -r /tmp/requirements.txt" in text


def dockerfile_stages() -> dict[str, list[str]]:
    """Stage name -> its lines (comments dropped, continuation lines joined)."""
    text = re.sub(r"\\\n", " ", (DEPLOY / "Dockerfile").read_text())
    stages: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        if line.startswith("FROM "):
            current = line.split()[-1]
            stages[current] = []
        if current is not None:
            stages[current].append(line)
    return stages


def test_build_ca_is_build_only():
    """A CA given for the build (a proxy re-signing TLS) reaches the builder stage's pip
    step and leaves with it: no final image holds or trusts it."""
    stages = dockerfile_stages()
    for name, lines in stages.items():
        uses = [line for line in lines if "EXTRA_CA" in line]
        if name == "deps":
            (run,) = [line for line in lines if line.startswith("RUN") and "EXTRA_CA" in line]
            assert "PIP_CERT=/tmp/build-ca.pem" in run and "rm -f /tmp/build-ca.pem" in run  # the same layer
            assert "update-ca-certificates" not in run
            assert any(line.startswith("ARG EXTRA_CA") for line in lines)
        else:
            assert not uses, f"stage {name} sees EXTRA_CA"
    for name in ("worker", "full"):
        for line in stages[name]:
            assert "update-ca-certificates" not in line and "ca-certificates" not in line, name
            if "pip install" in line:  # offline: skillbus itself, without its dependencies
                assert "--no-deps" in line and " -r " not in line, f"{name}: {line}"
            assert not (line.startswith("COPY --from=") and line.split()[1] not in ("--from=worker-deps",)), line
    base = (DEPLOY / "base-image.sh").read_text()
    assert "update-ca-certificates" not in base and "PIP_CERT" not in base  # the base is in every final image
    # The labels deploy/compose.sh finds the builder's untagged images by.
    assert "LABEL skillbus.build-stage=packages" in stages["worker-deps"]
    assert "LABEL skillbus.image=worker" in stages["worker"]
    assert "LABEL skillbus.image=full" in stages["full"]
    assert not any(line.startswith("LABEL") for line in stages["base"] + stages["deps"])


def dockerignore_excludes(path: str, patterns: list[str]) -> bool:
    """Whether Docker leaves ``path`` out of the build context: the last pattern that
    matches it or one of its parent folders decides ('!' re-includes)."""
    def regex(pattern: str) -> re.Pattern:
        out = ""
        i = 0
        while i < len(pattern):
            if pattern.startswith("**/", i):
                out += "(?:.*/)?"
                i += 3
            elif pattern.startswith("**", i):
                out += ".*"
                i += 2
            elif pattern[i] == "*":
                out += "[^/]*"
                i += 1
            elif pattern[i] == "?":
                out += "[^/]"
                i += 1
            elif pattern[i] == "[":
                j = pattern.index("]", i)
                out += pattern[i:j + 1]
                i = j + 1
            else:
                out += re.escape(pattern[i])
                i += 1
        return re.compile(out + "$")

    parts = path.split("/")
    prefixes = ["/".join(parts[:n]) for n in range(1, len(parts) + 1)]
    excluded = False
    for raw in patterns:
        negate = raw.startswith("!")
        pattern = raw[1:] if negate else raw
        pattern = pattern.strip("/")
        rx = regex(pattern)
        if any(rx.match(p) for p in prefixes):
            excluded = not negate
    return excluded


def test_dockerignore_keeps_secrets_and_local_state_out():
    patterns = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    kept = ["pyproject.toml", "README.md", "shared/skillbus/cli.py", "shared/skillbus/py.typed",
            "services/learner/run.py", "tasks/paper_5_1.toml", "deploy/requirements.txt",
            "deploy/zenoh/router-acl.json5", "deploy/zenoh/router.json5"]
    left_out = [".git/config", ".venv/bin/python", "runs/x/result.npz", "data/demos.sqlite", "x.rrd",
                "runs/x/recording.rrd", "deploy/zenoh/credentials.txt", "deploy/zenoh/certs/router-key.pem",
                "deploy/zenoh/certs/ca-key.pem", "deploy/secrets/credentials.txt",
                "deploy/secrets/client-worker.json5", "deploy/zenoh/client-worker.json5", "tests/deploy/test_deploy.py",
                "shared/skillbus/__pycache__/cli.cpython-311.pyc", "skillbus.egg-info/PKG-INFO",
                "shared/skillbus/leaked-key.pem", "tasks/credentials.txt", "tasks/demos.sqlite", ".env",
                "benchmarks/results/x.json", ".skillbus/local.pids"]
    for path in kept:
        assert not dockerignore_excludes(path, patterns), f"{path} is left out of the build context"
    for path in left_out:
        assert dockerignore_excludes(path, patterns), f"{path} would be sent to the builder"
    # Everything the Dockerfile copies from the context is in it.
    for source in re.findall(r"^COPY (?!--from)(.+) \S+$", (DEPLOY / "Dockerfile").read_text(), re.M):
        for item in source.split():
            probe = item.rstrip("/") + ("/router.json5" if item.startswith("deploy/zenoh") else "")
            assert not dockerignore_excludes(probe, patterns), f"COPY {item}: excluded by .dockerignore"


# ---------------------------------------------------------------- compose

def compose_files():
    base = load_yaml(DEPLOY / "compose.yaml")
    secure = load_yaml(DEPLOY / "compose.secure.yaml")
    return base, secure


def test_compose_starts_in_any_order_without_capabilities():
    base, _ = compose_files()
    assert "name" not in base, "a top-level name: breaks docker-compose 1.29"
    services = base["services"]
    assert set(services) == {"router", "worker", "learner", "recorder"}
    router = services["router"]
    assert router["healthcheck"]["test"][0] == "CMD"
    assert "7447" in " ".join(router["healthcheck"]["test"])
    # Published on the loopback unless told otherwise.
    (port,) = router["ports"]
    assert interpolate(port) == "127.0.0.1:7447:7447"
    assert router["restart"] == "unless-stopped"
    for name in ("worker", "learner", "recorder"):
        service = services[name]
        assert service["depends_on"]["router"]["condition"] == "service_healthy", name
        argv = argv_of(service["command"])
        assert float(option(argv, "--connect-timeout")) > 0, f"{name} does not retry its connection"
        assert option(argv, "--connect") == "tcp/router:7447"
    assert services["worker"]["restart"] == "unless-stopped"
    assert services["recorder"]["restart"] == "unless-stopped"
    assert services["learner"]["restart"] == "no"
    # The learner's run folder: the default, new for every run.
    assert "--out" not in argv_of(services["learner"]["command"])
    assert services["recorder"]["profiles"] == ["recorder"]
    for name, service in services.items():
        assert service["init"] is True, name
        assert service["read_only"] is True and service["tmpfs"] == ["/tmp"], name
        assert interpolate(service["user"]) == "1000:1000", name
        assert service["image"] == ("skillbus:latest" if name in ("learner", "recorder") else "skillbus-worker:latest")
        assert service["build"]["target"] == ("full" if name in ("learner", "recorder") else "worker")
        parse_skillbus(argv_of(service["command"]))
        # None needs a capability: no port below 1024, no file of another user.
        assert service["cap_drop"] == ["ALL"], f"{name} keeps Docker's default capabilities"
        assert "no-new-privileges:true" in service["security_opt"], name
        # One variable chooses the base image (and the build CA) for every build.
        args = service["build"]["args"]
        assert args["BASE_IMAGE"] == "${SKILLBUS_BASE_IMAGE:-python:3.11-slim}", name
        assert args["EXTRA_CA"] == "${SKILLBUS_EXTRA_CA:-}", name
        assert service["build"]["network"] == "${SKILLBUS_BUILD_NETWORK:-default}", name


def documented_commands() -> dict[str, list[str]]:
    """The commands a reader copies: the code blocks of docs/deploy.md, the comment lines
    of the compose files that show commands, and the scripts' own lines."""
    out: dict[str, list[str]] = {}
    doc = (ROOT / "docs" / "deploy.md").read_text().splitlines()
    out["docs/deploy.md"] = [line.strip() for line in doc if line.startswith("    ") and not line.lstrip().startswith("#")]
    for name in ("compose.yaml", "compose.secure.yaml"):
        out[f"deploy/{name}"] = [line.lstrip("# ").strip() for line in (DEPLOY / name).read_text().splitlines()
                                 if line.startswith("#   ")]
    for name in ("test-compose.sh", "compose.sh"):
        out[f"deploy/{name}"] = [line.strip() for line in (DEPLOY / name).read_text().splitlines()
                                 if line.strip() and not line.lstrip().startswith("#")]
    return out


def test_documented_runs_survive_a_lost_worker():
    """`up --exit-code-from learner` (or --abort-on-container-exit) stops the project when
    any container exits, a killed worker included: the documented way is `up -d` for the
    router and workers and `run --rm learner` for the run, on compose v1 and v2 alike."""
    for where, lines in documented_commands().items():
        for line in lines:
            assert "--exit-code-from" not in line and "--abort-on-container-exit" not in line, f"{where}: {line}"
    docs = documented_commands()["docs/deploy.md"]
    for secure in ("", "--secure "):
        assert f"deploy/compose.sh {secure}run --rm learner" in docs
        assert any(line.startswith(f"deploy/compose.sh {secure}up -d") and line.endswith("router worker")
                   for line in docs), secure
    for compose in ("docker compose -f deploy/compose.yaml", "docker compose -f deploy/compose.yaml -f deploy/compose.secure.yaml"):
        assert f"{compose} run --rm learner" in docs
    text = (ROOT / "docs" / "deploy.md").read_text()
    assert "unknown shorthand flag: 'f' in -f" in text and "docker-compose" in text  # the hint for compose v1
    # test-compose.sh kills a worker mid-run and compares that run's weights.
    script = (DEPLOY / "test-compose.sh").read_text()
    assert 'docker kill "$victim"' in script
    assert "same_weights killed inprocess" in script
    assert "run --rm -T learner" in script


def test_compose_secure_override_mounts_each_identity_where_its_config_looks():
    base, secure = compose_files()
    secrets = secure["secrets"]
    written = {"credentials.txt", "certs/router-cert.pem", "certs/router-key.pem", "certs/ca-cert.pem",
               *(f"client-{identity}.json5" for identity in CLIENT_IDENTITY.values())}
    assert {interpolate(s["file"]).removeprefix("./secrets/") for s in secrets.values()} <= written
    assert set(secure["services"]) == set(base["services"])
    # The same command but for the transport: --config and a tls/ endpoint.
    strip = {"--config", "--connect", "--listen"}

    def rest(a):
        return [x for i, x in enumerate(a) if x not in strip and (i == 0 or a[i - 1] not in strip)]
    for name, service in secure["services"].items():
        argv = argv_of(service["command"])
        parse_skillbus(argv)
        base_argv = argv_of(base["services"][name]["command"])
        assert rest(argv) == rest(base_argv), name
        mounted = {}
        for ref in service["secrets"]:
            assert ref["source"] in secrets, f"{name}: secret {ref['source']} is not defined"
            mounted[ref["target"]] = interpolate(secrets[ref["source"]]["file"]).removeprefix("./secrets/")
        if name == "router":
            dictionary = json.loads(zenoh.Config.from_file(str(ROOT / option(argv, "--config")))
                                    .get_json("transport/auth/usrpwd/dictionary_file"))
            assert mounted[f"{WORKDIR}/{dictionary}"] == "credentials.txt"
            listen = option(argv, "--listen")
            assert listen.startswith("tls/0.0.0.0:7447#")
            files = endpoint_files(listen)
            assert len(files) == 2
            for f in files:
                assert mounted[f"{WORKDIR}/{f}"] == f.removeprefix("deploy/secrets/")
            assert not any(v.startswith("client-") or v.endswith("ca-key.pem") for v in mounted.values())
        else:
            identity = CLIENT_IDENTITY[name]
            assert option(argv, "--connect") == "tls/router:7447"
            config = option(argv, "--config")
            assert mounted[f"{WORKDIR}/{config}"] == f"client-{identity}.json5", f"{name}: its own identity only"
            assert mounted[f"{WORKDIR}/deploy/secrets/certs/ca-cert.pem"] == "certs/ca-cert.pem"
            assert len(mounted) == 2, f"{name} gets more secrets than its own"


def compose_command() -> list[str] | None:
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


@pytest.mark.skipif(compose_command() is None, reason="needs docker compose or docker-compose (no daemon needed)")
@pytest.mark.docker
def test_compose_config_is_valid(tmp_path):
    env = {**os.environ, "SKILLBUS_SECRETS": str(tmp_path)}
    for files in (["compose.yaml"], ["compose.yaml", "compose.secure.yaml"]):
        cmd = [*compose_command(), *sum((["-f", f] for f in files), []), "--profile", "recorder", "config", "-q"]
        proc = subprocess.run(cmd, cwd=DEPLOY, env=env, capture_output=True, text=True)
        assert proc.returncode == 0, f"{shlex.join(cmd)}: {proc.stderr}"


# ---------------------------------------------------------------- deploy/compose.sh, with stand-ins

FAKE_DOCKER = """#!/bin/sh
# `docker` as deploy/compose.sh uses it. FAKE_PLUGIN=1: it has the compose v2 plugin.
case "$1 $2" in
  "compose version") [ "${FAKE_PLUGIN:-0}" = 1 ] || { echo "unknown shorthand flag" >&2; exit 1; }
                     [ "$3" = --short ] && echo 2.40.0 || echo "Docker Compose version v2.40.0"; exit 0 ;;
  "compose "*) shift; echo "docker compose $*" >> "$FAKE_LOG"; exit 0 ;;
  "image inspect") case " $* " in *" $FAKE_HAVE "*) exit 0 ;; *) exit 1 ;; esac ;;
  "pull "*) exit 1 ;;
  *) exit 0 ;;
esac
"""
FAKE_COMPOSE_V1 = """#!/bin/sh
[ "$1" = version ] && { [ "$2" = --short ] && echo 1.29.2 || echo "docker-compose version 1.29.2"; exit 0; }
[ "${FAKE_TLS_PROXY:-0}" = 1 ] && { echo "SSLError(... [SSL: CERTIFICATE_VERIFY_FAILED] ...)"; exit 1; }
echo "docker-compose $* | uid=$SKILLBUS_UID:$SKILLBUS_GID base=${SKILLBUS_BASE_IMAGE:-} ca=${SKILLBUS_EXTRA_CA:-}" >> "$FAKE_LOG"
"""


def compose_sh(tmp_path, *args, plugin=False, v1=True, have="skillbus-base:bookworm", **env):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "docker").write_text(FAKE_DOCKER)
    (bin_dir / "docker").chmod(0o755)
    # Without v1: a docker-compose that is not there (it hides one in /usr/bin).
    missing = '#!/bin/sh\necho "docker-compose: command not found" >&2; exit 127\n'
    (bin_dir / "docker-compose").write_text(FAKE_COMPOSE_V1 if v1 else missing)
    (bin_dir / "docker-compose").chmod(0o755)
    log = tmp_path / "calls.log"
    log.write_text("")
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("SKILLBUS_") and k != "COMPOSE"}
    run_env = {**base_env, "PATH": f"{bin_dir}:/usr/bin:/bin", "FAKE_LOG": str(log), "FAKE_PLUGIN": str(int(plugin)),
               "FAKE_HAVE": have, "SKILLBUS_RUNS": str(tmp_path / "runs"), "SKILLBUS_DATA": str(tmp_path / "data"),
               **env}
    proc = subprocess.run([str(DEPLOY / "compose.sh"), *args], env=run_env, capture_output=True, text=True)
    return proc, log.read_text().splitlines()


def test_compose_sh_finds_compose_v1_or_v2_and_says_which(tmp_path):
    proc, calls = compose_sh(tmp_path, "run", "--rm", "learner")
    assert proc.returncode == 0, proc.stderr
    assert "compose.sh: using docker-compose (1.29.2)" in proc.stderr
    (call,) = calls
    assert call.startswith(f"docker-compose -f {DEPLOY}/compose.yaml run --rm learner |")
    proc, calls = compose_sh(tmp_path, "--secure", "up", "-d", "router", "worker", plugin=True,
                             SKILLBUS_SECRETS=str(tmp_path / "secrets"))
    assert proc.returncode == 0, proc.stderr
    assert "compose.sh: using docker compose (2.40.0)" in proc.stderr
    assert calls == [f"docker compose -f {DEPLOY}/compose.yaml -f {DEPLOY}/compose.secure.yaml up -d router worker"]
    # The wrong one asked for: a hint at the one that is here.
    proc, _ = compose_sh(tmp_path, "ps", COMPOSE="docker compose")
    assert proc.returncode == 1 and "docker-compose (v1) is here" in proc.stderr and "unknown shorthand flag" in proc.stderr
    proc, _ = compose_sh(tmp_path, "ps", plugin=True, v1=False, COMPOSE="docker-compose")
    assert proc.returncode == 1 and "COMPOSE='docker compose'" in proc.stderr
    proc, _ = compose_sh(tmp_path, "ps", v1=False)
    assert proc.returncode == 1 and "apt-get install docker-compose" in proc.stderr
    # down: the recorder's profile too.
    proc, calls = compose_sh(tmp_path, "down")
    assert proc.returncode == 0, proc.stderr
    assert calls[-1].startswith(f"docker-compose -f {DEPLOY}/compose.yaml --profile recorder down |")


def test_compose_sh_runs_services_as_an_unprivileged_user(tmp_path):
    secrets = tmp_path / "secrets"
    secrets.mkdir()
    (secrets / "credentials.txt").write_text("x")
    (secrets / "credentials.txt").chmod(0o600)
    proc, calls = compose_sh(tmp_path, "--secure", "run", "--rm", "learner", SKILLBUS_SECRETS=str(secrets))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "runs").is_dir() and (tmp_path / "data").is_dir()  # before Docker makes them
    if os.getuid() == 0:
        # As root: the images' user, and the folders and secrets handed to it.
        assert calls[0].endswith("uid=1000:1000 base= ca=")
        for path in (tmp_path / "runs", tmp_path / "data", secrets, secrets / "credentials.txt"):
            assert (path.stat().st_uid, path.stat().st_gid) == (1000, 1000), path
        assert (secrets / "credentials.txt").stat().st_mode & 0o777 == 0o600
        assert "as root: services run as 1000:1000" in proc.stderr
        refused, _ = compose_sh(tmp_path, "up", "-d", SKILLBUS_UID="0")
        assert refused.returncode == 1 and "SKILLBUS_UID=0 would run every service as root" in refused.stderr
    else:
        assert calls[0].endswith(f"uid={os.getuid()}:{os.getgid()} base= ca=")
        assert (tmp_path / "runs").stat().st_uid == os.getuid()


def test_compose_sh_build_takes_one_base_image_variable(tmp_path):
    # Only the debootstrap base is here: it is taken, and said.
    proc, calls = compose_sh(tmp_path, "build")
    assert proc.returncode == 0, proc.stderr
    assert "base image: skillbus-base:bookworm" in proc.stderr
    assert calls[0].startswith(f"docker-compose -f {DEPLOY}/compose.yaml build --force-rm |")
    assert "base=skillbus-base:bookworm" in calls[0]
    # Given: passed as it is, and a build CA file as its PEM text.
    ca = tmp_path / "ca.pem"
    ca.write_text("-----BEGIN CERTIFICATE-----")
    proc, calls = compose_sh(tmp_path, "build", have="python:3.11-slim", SKILLBUS_BASE_IMAGE="python:3.11-slim",
                             SKILLBUS_EXTRA_CA=str(ca))
    assert proc.returncode == 0, proc.stderr
    assert calls[0].endswith("base=python:3.11-slim ca=-----BEGIN CERTIFICATE-----")
    # Neither here nor pullable: the way out.
    proc, calls = compose_sh(tmp_path, "build", have="none")
    assert proc.returncode == 1 and "deploy/base-image.sh" in proc.stderr and not calls
    # Behind a proxy that re-signs TLS, without its CA: what to give.
    proc, _ = compose_sh(tmp_path, "build", FAKE_TLS_PROXY="1")
    assert proc.returncode == 1 and "SKILLBUS_EXTRA_CA=/path/to/ca.pem" in proc.stderr


# ---------------------------------------------------------------- secrets + TLS router, for real

@pytest.fixture(scope="module")
def secrets_dir(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("skillbus")  # laid out like /skillbus in the images
    subprocess.run([str(DEPLOY / "make-secrets.sh"), str(workdir / "deploy" / "secrets")], check=True,
                   capture_output=True)
    return workdir


def test_make_secrets_writes_one_identity_per_role(secrets_dir):
    secrets = secrets_dir / "deploy" / "secrets"
    users = dict(line.split(":", 1) for line in (secrets / "credentials.txt").read_text().split())
    assert set(users) == {"learner", "worker", "recorder", "cli", "robot", "checker"}
    assert len(set(users.values())) == 6 and all(len(p) >= 32 for p in users.values())
    for user, password in users.items():
        conf = zenoh.Config.from_file(str(secrets / f"client-{user}.json5"))
        assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == user
        assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == password
        assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == "deploy/secrets/certs/ca-cert.pem"
        assert json.loads(conf.get_json("mode")) == "client"
    for f in secrets.rglob("*"):
        if f.is_file():
            assert f.stat().st_mode & 0o077 == 0, f"{f.name} is readable by others"
    sans = subprocess.run(["openssl", "x509", "-in", str(secrets / "certs" / "router-cert.pem"), "-noout", "-ext",
                           "subjectAltName"], capture_output=True, text=True, check=True).stdout
    for name in ("DNS:router", "DNS:localhost", "DNS:skillbus-router", "DNS:skillbus-router.skillbus.svc.cluster.local"):
        assert name in sans
    # A second run does not overwrite them.
    again = subprocess.run([str(DEPLOY / "make-secrets.sh"), str(secrets)], capture_output=True, text=True)
    assert again.returncode != 0 and "already holds" in again.stderr


@pytest.mark.processes
def test_secure_router_of_compose_admits_the_identities_over_tls_only(secrets_dir, monkeypatch):
    """The router and worker commands of compose.secure.yaml, run here in the layout of
    the containers: the password file and keys where they are mounted."""
    _, secure = compose_files()
    workdir = secrets_dir
    (workdir / "deploy" / "zenoh").mkdir(exist_ok=True)
    shutil.copy(workdir / "deploy" / "secrets" / "credentials.txt", workdir / "deploy" / "zenoh" / "credentials.txt")
    shutil.copy(DEPLOY / "zenoh" / "router-acl.json5", workdir / "deploy" / "zenoh" / "router-acl.json5")
    monkeypatch.chdir(workdir)
    port = free_port()
    router_argv = argv_of(secure["services"]["router"]["command"])
    listen = option(router_argv, "--listen").replace("0.0.0.0:7447", f"127.0.0.1:{port}")
    router = open_session(TransportConfig(mode="router", connect=(), listen=(listen,),
                                          config_file=Path(option(router_argv, "--config"))))
    try:
        for service in ("worker", "learner", "recorder"):
            argv = argv_of(secure["services"][service]["command"])
            endpoint = option(argv, "--connect").replace("router:7447", f"localhost:{port}")
            session = open_session(TransportConfig(connect=(endpoint,), config_file=Path(option(argv, "--config"))))
            assert len(session.info.routers_zid()) == 1
            session.close()
        # A wrong password, or plain TCP, is refused.
        wrong = workdir / "wrong.json5"
        wrong.write_text(re.sub(r'password: "\w+"', 'password: "wrong"',
                                (workdir / "deploy" / "secrets" / "client-worker.json5").read_text()))
        with pytest.raises(RuntimeError):
            open_session(TransportConfig(connect=(f"tls/localhost:{port}",), config_file=wrong))
        with pytest.raises(RuntimeError):
            open_session(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",),
                                         config_file=Path("deploy/secrets/client-worker.json5")))
    finally:
        router.close()


# ---------------------------------------------------------------- Kubernetes

def k8s_objects() -> list[tuple[str, dict]]:
    objects = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name != "kustomization.yaml":
            objects += [(path.name, doc) for doc in load_yaml_all(path)]
    return objects


def test_k8s_manifests_fit_together():
    objects = k8s_objects()
    kinds = {(doc["kind"], doc["metadata"].get("name") or doc["metadata"]["generateName"]) for _, doc in objects}
    assert {("Deployment", "skillbus-router"), ("Service", "skillbus-router"), ("Deployment", "skillbus-worker"),
            ("Job", "skillbus-learn-"), ("Deployment", "skillbus-recorder"),
            ("PersistentVolumeClaim", "skillbus-demos"), ("PersistentVolumeClaim", "skillbus-runs")} <= kinds
    kustomization = load_yaml(K8S / "kustomization.yaml")
    for resource in kustomization["resources"]:
        assert (K8S / resource).is_file()
    assert "learner-job.yaml" not in kustomization["resources"]  # generateName: kubectl create, one Job per run
    assert "secrets.example.yaml" not in kustomization["resources"]  # placeholders, never applied
    secrets = {doc["metadata"]["name"]: set(doc["stringData"]) for _, doc in objects if doc["kind"] == "Secret"}
    claims = {doc["metadata"]["name"] for _, doc in objects if doc["kind"] == "PersistentVolumeClaim"}
    services = {doc["metadata"]["name"]: doc for _, doc in objects if doc["kind"] == "Service"}
    router_acl = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router-acl.json5"))
    dictionary = json.loads(router_acl.get_json("transport/auth/usrpwd/dictionary_file"))
    workloads = [(f, doc) for f, doc in objects if doc["kind"] in ("Deployment", "Job")]
    for file, doc in workloads:
        pod = doc["spec"]["template"]["spec"]
        assert pod["securityContext"]["runAsNonRoot"] is True, file
        volumes = {v["name"]: v for v in pod["volumes"]}
        (container,) = pod["containers"]
        argv = [str(a) for a in container["args"]]
        parse_skillbus(argv)
        command = argv[0]
        image = container["image"].rsplit("/", 1)[-1].split(":")[0]
        assert image == ("skillbus-worker" if command in ("router", "worker") else "skillbus"), file
        assert container["securityContext"]["readOnlyRootFilesystem"] is True
        # Every file the command names, where a volume puts it.
        files: dict[str, tuple[str, str]] = {}  # path in the container -> (secret, key)
        for mount in container["volumeMounts"]:
            volume = volumes[mount["name"]]
            if "secret" in volume:
                secret = volume["secret"]["secretName"]
                assert secret in secrets, f"{file}: Secret {secret} is not in secrets.example.yaml"
                for item in volume["secret"]["items"]:
                    assert item["key"] in secrets[secret], f"{file}: {secret} has no key {item['key']}"
                    if "subPath" in mount:
                        if mount["subPath"] == item["path"]:
                            files[mount["mountPath"]] = (secret, item["key"])
                    else:
                        files[f"{mount['mountPath']}/{item['path']}"] = (secret, item["key"])
            elif "persistentVolumeClaim" in volume:
                assert volume["persistentVolumeClaim"]["claimName"] in claims, file
        if command == "router":
            assert files[f"{WORKDIR}/{dictionary}"] == ("skillbus-router", "credentials.txt")
            listen = option(argv, "--listen")
            for f in endpoint_files(listen):
                assert files[f"{WORKDIR}/{f}"][0] == "skillbus-router", f
            (port,) = container["ports"]
            assert port["containerPort"] == int(listen.split("#")[0].rsplit(":", 1)[1])
            service = services["skillbus-router"]
            assert service["spec"]["selector"].items() <= doc["spec"]["template"]["metadata"]["labels"].items()
            (sport,) = service["spec"]["ports"]
            assert sport["targetPort"] in (port["name"], port["containerPort"])
            assert container["readinessProbe"]["tcpSocket"]["port"] in (port["name"], port["containerPort"])
        else:
            identity = {"worker": "worker", "learn": "learner", "recorder": "recorder"}[command]
            config = option(argv, "--config")
            assert files[f"{WORKDIR}/{config}"] == (f"skillbus-{identity}", f"client-{identity}.json5")
            assert files[f"{WORKDIR}/deploy/secrets/certs/ca-cert.pem"] == (f"skillbus-{identity}", "ca-cert.pem")
            assert float(option(argv, "--connect-timeout")) != 0
            host, _, port = option(argv, "--connect").removeprefix("tls/").rpartition(":")
            assert host in services and int(port) == services[host]["spec"]["ports"][0]["port"]
            if command in ("worker", "recorder"):  # ready once it serves: its ready file, on a writable volume
                ready = option(argv, "--ready-file")
                assert container["readinessProbe"]["exec"]["command"] == ["test", "-f", ready], file
                assert any(ready.startswith(m["mountPath"] + "/") and "emptyDir" in volumes[m["name"]]
                           for m in container["volumeMounts"]), file
    job = next(doc for _, doc in workloads if doc["kind"] == "Job")
    assert job["spec"]["template"]["spec"]["restartPolicy"] == "Never"
    assert "--out" not in job["spec"]["template"]["spec"]["containers"][0]["args"]  # a new run folder per run


def test_k8s_manifests_validate_against_the_kubernetes_schemas():
    for _file, doc in k8s_objects():
        if "generateName" in doc["metadata"]:  # the validator wants a name
            doc = {**doc, "metadata": {**doc["metadata"], "name": doc["metadata"]["generateName"] + "x"}}
        kubernetes_validate.validate(doc, kubernetes_validate.latest_version(), strict=True)


# ---------------------------------------------------------------- scripts, and the real thing

@pytest.mark.parametrize("script", ["test-compose.sh", "compose.sh", "make-secrets.sh", "base-image.sh",
                                    "zenoh/make-certs.sh"])
def test_scripts_parse(script):
    assert subprocess.run(["bash", "-n", str(DEPLOY / script)]).returncode == 0
    assert os.access(DEPLOY / script, os.X_OK), f"deploy/{script} is not executable"


def docker_daemon() -> bool:
    return shutil.which("docker") is not None and subprocess.run(["docker", "info"], capture_output=True).returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("SKILLBUS_TEST_DOCKER") != "1" or not docker_daemon(),
                    reason="needs a Docker daemon and SKILLBUS_TEST_DOCKER=1: deploy/test-compose.sh builds the "
                           "images and runs compose (minutes)")
@pytest.mark.docker
def test_compose_end_to_end():
    proc = subprocess.run([str(DEPLOY / "test-compose.sh")], capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert "PASS" in proc.stdout
