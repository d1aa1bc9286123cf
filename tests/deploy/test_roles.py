"""Roles on the bus: deploy/zenoh/router-acl.json5 enforced by a real router on 127.0.0.1.

Each identity of the configuration (learner, worker, recorder, cli, robot, checker), and a
"stranger" whose credentials are valid but who has no role, opens real Zenoh sessions
and tries each action of the protocol on the keys of ``skillbus.bus.transport.keys``: put,
delete, subscribe, serve (a queryable), query, declare a liveliness token, list and watch
the tokens. An action takes effect for exactly the identities docs/security.md names, and
for no other. Identities come from user/password (the shipped file) or from the common
name of a client certificate (the same rules over mutual TLS). Then a whole run goes
through the router, every service with its own identity (recorder, `skillbus demos`,
worker, distributed learner, `skillbus status`), bit-identical to the in-process run; and a
run on a physical arm (`skillbus robot` as robot, driving the UR controller emulator, and
`skillbus learn --robot` as learner) while a worker's session poses as an arm and answers
for it, which the learner never sees: the ACL identity is the trust in an arm.

Showing that something never arrives takes a wait. A probe first proves its path works
(an allowed session's message reaches the observer), then makes every identity try, then
waits for a marker sent after the attempts by an allowed session on the same path, and
then QUIET seconds more: a denied message would have arrived by then. Denied queries need
no wait: they end at once without a reply."""

from __future__ import annotations

import json
import queue
import secrets
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from skillbus.bus.transport import (
    TransportConfig,
    keys,
    open_session,
    put,
    subscribe_liveliness_to_queue,
    subscribe_to_queue,
)
from skillbus.runs.folder import RunFolder, read_run
from skillbus.task.spec import load_task

from ..conftest import ROOT, Services, free_port, wait_for

pytestmark = pytest.mark.slow
ZENOH_DIR = ROOT / "deploy" / "zenoh"
ROUTER_ACL = ZENOH_DIR / "router-acl.json5"
TASK = ROOT / "tasks" / "paper_5_1.toml"
ROLES = ("learner", "worker", "recorder", "cli", "robot", "checker")  # the identities of router-acl.json5
IDENTITIES = (*ROLES, "stranger")  # stranger: valid credentials, no role
QUIET = 0.5  # s a denied message is given to show up after the marker
DIGEST = "ab" * 32


# ---------------------------------------------------------------------- router and sessions
def start_acl_router(services: Services, tmp_path: Path) -> dict[str, Path]:
    """A router on router-acl.json5 with fresh passwords; each identity's client config.

    The roles' client configs are the shipped client-<identity>.json5 with the password
    replaced; "stranger" has a valid password and no role. router-acl.json5 names its
    dictionary relative to the router's working directory, the test's tmp_path (where
    Services starts processes).
    """
    passwords = {who: secrets.token_urlsafe(12) for who in IDENTITIES}
    credentials = tmp_path / "deploy" / "zenoh" / "credentials.txt"
    credentials.parent.mkdir(parents=True, exist_ok=True)
    credentials.write_text("".join(f"{who}:{pw}\n" for who, pw in passwords.items()))
    configs = {}
    for who in IDENTITIES:
        template = who if who in ROLES else "cli"  # the stranger: cli's file, its own user
        text = (ZENOH_DIR / f"client-{template}.json5").read_text()
        usrpwd = f'user: "{template}", password: "change-me-{template}"'
        assert usrpwd in text, f"client-{template}.json5 does not configure user {template!r} with the example password"
        configs[who] = tmp_path / f"client-{who}.json5"
        configs[who].write_text(text.replace(usrpwd, f'user: "{who}", password: "{passwords[who]}"'))
    services.endpoint = f"tcp/127.0.0.1:{free_port()}"
    _start_router(services, ROUTER_ACL)
    return configs


def client_certificate(certs: Path, name: str, ca: str = "ca") -> tuple[Path, Path]:
    """A client key and certificate with CN ``name``, signed by certs/<ca>-{cert,key}.pem."""
    key, csr, cert = certs / f"{name}-key.pem", certs / f"{name}.csr", certs / f"{name}-cert.pem"
    ext = certs / f"{name}.ext"  # an X.509 v3 certificate (rustls refuses v1) for client authentication
    ext.write_text("basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=clientAuth\n")
    openssl = lambda *args: subprocess.run(["openssl", *args], check=True, capture_output=True)
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
    openssl("x509", "-req", "-in", str(csr), "-CA", str(certs / f"{ca}-cert.pem"), "-CAkey", str(certs / f"{ca}-key.pem"),
            "-CAcreateserial", "-days", "2", "-extfile", str(ext), "-out", str(cert))
    return key, cert


def tls_client_config(path: Path, certs: Path, key: Path | None = None, cert: Path | None = None) -> Path:
    tls = {"root_ca_certificate": str(certs / "ca-cert.pem")}
    if key is not None:
        tls.update(connect_private_key=str(key), connect_certificate=str(cert), enable_mtls=True)
    path.write_text(json.dumps({"mode": "client", "scouting": {"multicast": {"enabled": False}},
                                "transport": {"link": {"tls": tls}}}))
    return path


def start_acl_router_mtls(services: Services, tmp_path: Path) -> dict[str, Path]:
    """router-acl.json5 with mutual TLS instead of passwords: each identity is the CN
    skillbus-<identity> of a client certificate from make-certs.sh's CA."""
    certs = tmp_path / "certs"
    subprocess.run([str(ZENOH_DIR / "make-certs.sh"), "localhost", "127.0.0.1"], check=True, capture_output=True,
                   env={"CERT_DIR": str(certs), "PATH": "/usr/bin:/bin"})
    conf = zenoh.Config.from_file(str(ROUTER_ACL))
    conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": None, "password": None, "dictionary_file": None}))
    conf.insert_json5("transport/link/tls", json.dumps({
        "listen_private_key": str(certs / "router-key.pem"), "listen_certificate": str(certs / "router-cert.pem"),
        "root_ca_certificate": str(certs / "ca-cert.pem"), "enable_mtls": True}))
    router_config = tmp_path / "router-acl-mtls.json5"
    router_config.write_text(str(conf))
    configs = {who: tls_client_config(tmp_path / f"client-{who}.json5", certs,
                                      *client_certificate(certs, f"skillbus-{who}")) for who in IDENTITIES}
    services.endpoint = f"tls/127.0.0.1:{free_port()}"
    _start_router(services, router_config)
    return configs


def _start_router(services: Services, config: Path) -> None:
    services.start_service("router", "--config", str(config), "--listen", services.endpoint, name="router",
                           what="the router with roles to listen", timeout=20)


class Inbox:
    """What a subscriber's callback enqueued (skillbus.bus.transport), kept in arrival order."""

    def __init__(self) -> None:
        self.queue: queue.Queue = queue.Queue()
        self.items: list[tuple] = []

    def seen(self) -> list[tuple]:
        while True:
            try:
                self.items.append(self.queue.get_nowait())
            except queue.Empty:
                return self.items

    def has(self, key: str, payload=None) -> bool:
        return any(k == key and (payload is None or p == payload) for _, k, p in self.seen())


class Bus:
    """Sessions of the identities on the router with roles; everything closed at the end."""

    def __init__(self, endpoint: str, configs: dict[str, Path]) -> None:
        self.endpoint, self.configs = endpoint, configs
        self.sessions: list[zenoh.Session] = []
        self.kept: list = []  # subscribers, queryables, tokens: undeclared when dropped

    def open(self, who: str) -> zenoh.Session:
        session = open_session(TransportConfig(connect=(self.endpoint,), config_file=self.configs[who]))
        self.sessions.append(session)
        return session

    def keep(self, entity):
        self.kept.append(entity)
        return entity

    def close(self) -> None:
        self.kept.clear()
        for session in self.sessions:
            session.close()


@pytest.fixture(scope="module", params=["password", "certificate"])
def roles(request, tmp_path_factory):
    """The router with roles, its endpoint and the client configs; identities from
    passwords (router-acl.json5 as shipped) or from client certificates (mutual TLS)."""
    tmp_path = tmp_path_factory.mktemp(f"roles-{request.param}")
    services = Services(tmp_path)
    try:
        start = start_acl_router if request.param == "password" else start_acl_router_mtls
        configs = start(services, tmp_path)
        yield request.param, services.endpoint, configs
    finally:
        services.cleanup()


@pytest.fixture
def bus(roles):
    b = Bus(*roles[1:])
    try:
        yield b
    finally:
        b.close()


def deliver(session: zenoh.Session, key: str, payload: bytes, watch: Inbox, what: str) -> None:
    """Put on key until the watching subscriber has received it: the path works."""
    wait_for(lambda: put(session, key, payload) or watch.has(key, payload), 10, what)


def quiet() -> None:
    """The bounded wait that shows an absence (see the module docstring)."""
    time.sleep(QUIET)


def answer_with(key: str, payload: bytes) -> Callable[[zenoh.Query], None]:
    return lambda query: query.reply(key, payload)


def replies(session: zenoh.Session, key: str, timeout: float = 2.0):
    """A query to every matching queryable, every reply kept (no consolidation)."""
    return session.get(key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                       timeout=timeout)


def payloads(handler) -> set[bytes]:
    return {r.ok.payload.to_bytes() for r in handler if r.ok is not None}


# ---------------------------------------------------------------------- probes
# Each probe makes every identity try one action and returns the identities for which
# it took effect.
def put_probe(bus: Bus, key_of: Callable[[str], str], sender: str, receiver: str, pattern: str,
              delete: bool = False, publisher: bool = False) -> set[str]:
    """Every identity puts its name on key_of(identity), or deletes it, or puts through a
    declared publisher: whose message reaches the receiver?"""
    watch = Inbox()
    bus.keep(subscribe_to_queue(bus.open(receiver), pattern, watch.queue, "seen"))
    legit = bus.open(sender)
    deliver(legit, key_of("ready"), b"ready", watch, f"a {sender}'s put on {key_of('ready')} to reach the {receiver}")
    if publisher:
        block = zenoh.CongestionControl.BLOCK
        publishers = {who: bus.keep(bus.open(who).declare_publisher(key_of(who), congestion_control=block))
                      for who in IDENTITIES}
        marker = bus.keep(legit.declare_publisher(key_of("marker"), congestion_control=block))
        wait_for(lambda: marker.matching_status.matching, 10, f"the {sender}'s publisher to match the {receiver}")
        quiet()  # the other publishers learn of the subscriber as soon, or never
        for who, pub in publishers.items():
            pub.put(who.encode())
        marker.put(b"marker")
    else:
        for who in IDENTITIES:
            session = bus.open(who)
            if delete:
                session.delete(key_of(who))
            else:
                put(session, key_of(who), who.encode())
        put(legit, key_of("marker"), b"marker")
    wait_for(lambda: watch.has(key_of("marker"), b"marker"), 10, "the marker")
    quiet()
    return {who for who in IDENTITIES if watch.has(key_of(who), b"" if delete else who.encode())}


def serve_probe(bus: Bus, key: str, server: str, querier: str) -> set[str]:
    """Every identity serves key, answering its name: whose answers reach the querier?"""
    for who in IDENTITIES:
        bus.keep(bus.open(who).declare_queryable(key, answer_with(key, who.encode())))
    bus.keep(bus.open(server).declare_queryable(key, answer_with(key, b"legit")))
    asker = bus.open(querier)
    answers: set[bytes] = set()
    wait_for(lambda: answers.update(payloads(replies(asker, key))) or b"legit" in answers, 10,
             f"the {server}'s queryable on {key} to answer the {querier}")
    quiet()
    answers |= payloads(replies(asker, key))
    return {who for who in IDENTITIES if who.encode() in answers}


def query_probe(bus: Bus, key: str, server: str, querier: str, asked: str | None = None,
                declared: bool = False) -> set[str]:
    """The server answers on key; every identity asks ``asked`` (default key), with
    session.get or a declared querier: who gets the answer?"""
    bus.keep(bus.open(server).declare_queryable(key, answer_with(key, b"answer")))
    legit = bus.open(querier)
    wait_for(lambda: b"answer" in payloads(replies(legit, key)), 10, f"the {server} to answer the {querier} on {key}")
    if declared:
        options = dict(target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0)
        queriers = {who: bus.keep(bus.open(who).declare_querier(asked or key, **options)) for who in IDENTITIES}
        matched = bus.keep(legit.declare_querier(key, **options))
        wait_for(lambda: matched.matching_status.matching, 10, f"the {querier}'s querier to match the {server}")
        quiet()  # the other queriers learn of the queryable as soon, or never
        pending = {who: q.get() for who, q in queriers.items()}
    else:
        pending = {who: replies(bus.open(who), asked or key) for who in IDENTITIES}  # all asked at once
    return {who for who, handler in pending.items() if b"answer" in payloads(handler)}


def read_probe(bus: Bus, pattern: str, streams: list[tuple[str, str, str, str]]) -> set[str]:
    """Every identity subscribes pattern while each (sender, key, receiver, receiver's pattern)
    stream flows to its allowed receiver: who receives anything?"""
    inboxes = {who: Inbox() for who in IDENTITIES}
    for who, inbox in inboxes.items():
        bus.keep(subscribe_to_queue(bus.open(who), pattern, inbox.queue, who))
    for sender, key, receiver, receiver_pattern in streams:
        watch = Inbox()
        bus.keep(subscribe_to_queue(bus.open(receiver), receiver_pattern, watch.queue, receiver))
        deliver(bus.open(sender), key, b"data", watch, f"the {sender}'s {key} to reach the {receiver}")
    quiet()
    return {who for who, inbox in inboxes.items() if inbox.seen()}


def token_probe(bus: Bus, key_of: Callable[[str], str] = keys.worker, pattern: str = keys.workers,
                owner: str = "worker") -> set[str]:
    """Every identity declares a worker token (or another kind, whose owner marks the end):
    whose does a learner see (subscriber), or a cli list (worker tokens)?"""
    workers = key_of == keys.worker  # (bound methods: equal, not identical)
    watch = Inbox()
    bus.keep(subscribe_liveliness_to_queue(bus.open("learner"), pattern, watch.queue, "alive"))
    for who in IDENTITIES:
        bus.keep(bus.open(who).liveliness().declare_token(key_of(f"probe-{who}")))
    bus.keep(bus.open(owner).liveliness().declare_token(key_of("marker")))
    wait_for(lambda: watch.has(key_of("marker"), True), 10, "the marker token")
    quiet()
    watched = {key for _, key, alive in watch.seen() if alive}
    if workers:
        assert watched == listed(bus.open("cli").liveliness().get(keys.workers, timeout=2.0)), (
            "the learner's liveliness subscriber and the cli's liveliness query disagree")
    return {who for who in IDENTITIES if key_of(f"probe-{who}") in watched}


def list_workers_probe(bus: Bus, key_of: Callable[[str], str] = keys.worker, pattern: str = keys.workers,
                       owner: str = "worker") -> set[str]:
    """A worker's token (or the owner's of another kind) is up: whose liveliness query lists it?"""
    bus.keep(bus.open(owner).liveliness().declare_token(key_of("present")))
    legit = bus.open("learner")
    wait_for(lambda: key_of("present") in listed(legit.liveliness().get(pattern, timeout=2.0)), 10,
             f"the learner to list the {owner}")
    pending = {who: bus.open(who).liveliness().get(pattern, timeout=2.0) for who in IDENTITIES}
    return {who for who, handler in pending.items() if key_of("present") in listed(handler)}


def listed(handler) -> set[str]:
    """The keys of the tokens a liveliness query's replies name."""
    return {str(r.ok.key_expr) for r in handler if r.ok is not None}


def watch_workers_probe(bus: Bus) -> set[str]:
    """Every identity declares a liveliness subscriber (with history) on the worker tokens,
    one token up before and one after: who sees any?"""
    bus.keep(bus.open("worker").liveliness().declare_token(keys.worker("before")))
    watch = Inbox()
    bus.keep(subscribe_liveliness_to_queue(bus.open("learner"), keys.workers, watch.queue, "alive"))
    wait_for(lambda: watch.has(keys.worker("before"), True), 10, "the learner to see the first token")
    inboxes = {who: Inbox() for who in IDENTITIES}
    for who, inbox in inboxes.items():
        bus.keep(subscribe_liveliness_to_queue(bus.open(who), keys.workers, inbox.queue, who))
    bus.keep(bus.open("worker").liveliness().declare_token(keys.worker("after")))
    wait_for(lambda: watch.has(keys.worker("after"), True), 10, "the learner to see the second token")
    quiet()
    return {who for who, inbox in inboxes.items() if inbox.seen()}


def robot_key(who: str) -> str:
    return f"robot/{who}/joint_states"


STREAMS = {  # (sender, key, receiver, receiver's pattern) as the services use them
    "job": ("learner", keys.job("w1"), "worker", keys.job("w1")),
    "result": ("worker", keys.result("run1"), "learner", keys.result("run1")),
    "credit": ("worker", keys.credit("w1"), "learner", keys.credits),
    "status": ("learner", keys.status("run1"), "cli", keys.statuses),
    "upload": ("cli", keys.demos_ingest, "recorder", keys.demos_ingest),
    "robot": ("robot", robot_key("ur5"), "cli", "robot/**"),
    "check": ("learner", keys.check("c1"), "checker", keys.check("c1")),
    "reference": ("checker", keys.reference("run1"), "learner", keys.reference("run1")),
    "checker credit": ("checker", keys.checker_credit("c1"), "learner", keys.checker_credit("c1")),
    "robot job": ("learner", keys.robot_job("ur5"), "robot", keys.robot_job("ur5")),
    "robot result": ("robot", keys.robot_result("run1"), "learner", keys.robot_result("run1")),
}

# action: (probe, the identities for which it takes effect; every other one is denied)
ACTIONS: dict[str, tuple[Callable[[Bus], set[str]], set[str]]] = {
    "put a job": (lambda b: put_probe(b, keys.job, "learner", "worker", "skillbus/job/*"), {"learner"}),
    "put a result": (lambda b: put_probe(b, keys.result, "worker", "learner", "skillbus/result/*"), {"worker"}),
    "put a credit": (lambda b: put_probe(b, keys.credit, "worker", "learner", keys.credits), {"worker"}),
    "put a status": (lambda b: put_probe(b, keys.status, "learner", "cli", keys.statuses), {"learner"}),
    "put a demo upload": (lambda b: put_probe(b, lambda _: keys.demos_ingest, "cli", "recorder", keys.demos_ingest),
                          {"cli"}),
    "put a robot joint state": (lambda b: put_probe(b, robot_key, "robot", "cli", "robot/**"), {"robot"}),
    "publish jobs": (lambda b: put_probe(b, keys.job, "learner", "worker", "skillbus/job/*", publisher=True),
                     {"learner"}),
    "publish results": (lambda b: put_probe(b, keys.result, "worker", "learner", "skillbus/result/*",
                                            publisher=True), {"worker"}),
    "publish credits": (lambda b: put_probe(b, keys.credit, "worker", "learner", keys.credits, publisher=True),
                        {"worker"}),
    "publish statuses": (lambda b: put_probe(b, keys.status, "learner", "cli", keys.statuses, publisher=True),
                         {"learner"}),
    "publish demo uploads": (lambda b: put_probe(b, lambda _: keys.demos_ingest, "cli", "recorder", keys.demos_ingest,
                                                 publisher=True), {"cli"}),
    "publish robot joint states": (lambda b: put_probe(b, robot_key, "robot", "cli", "robot/**", publisher=True),
                                   {"robot"}),
    "delete a result": (lambda b: put_probe(b, keys.result, "worker", "learner", "skillbus/result/*", delete=True),
                        set()),
    "serve a task": (lambda b: serve_probe(b, keys.task(DIGEST), "learner", "worker"), {"learner"}),
    "serve a status": (lambda b: serve_probe(b, keys.status("run1"), "learner", "cli"), {"learner"}),
    "serve demos/add": (lambda b: serve_probe(b, keys.demos_add, "recorder", "cli"), {"recorder"}),
    "serve demos/list": (lambda b: serve_probe(b, keys.demos_list, "recorder", "cli"), {"recorder"}),
    "serve demos/get": (lambda b: serve_probe(b, keys.demos_get, "recorder", "learner"), {"recorder"}),
    "serve demos/delete": (lambda b: serve_probe(b, keys.demos_delete, "recorder", "cli"), {"recorder"}),
    "read jobs": (lambda b: read_probe(b, "skillbus/job/*", [STREAMS["job"]]), {"worker"}),
    "read results": (lambda b: read_probe(b, "skillbus/result/*", [STREAMS["result"]]), {"learner"}),
    "read credits": (lambda b: read_probe(b, keys.credits, [STREAMS["credit"]]), {"learner"}),
    "read statuses": (lambda b: read_probe(b, keys.statuses, [STREAMS["status"]]), {"cli"}),
    "read demo uploads": (lambda b: read_probe(b, keys.demos_ingest, [STREAMS["upload"]]), {"recorder"}),
    "read a robot stream": (lambda b: read_probe(b, "robot/**", [STREAMS["robot"]]), {"cli"}),
    "read skillbus/**": (lambda b: read_probe(b, "skillbus/**", [STREAMS[s] for s in ("job", "result", "credit",
                                                                                       "status", "upload", "robot job",
                                                                                       "robot result")]), set()),
    "fetch a task": (lambda b: query_probe(b, keys.task(DIGEST), "learner", "worker"), {"worker", "checker", "robot"}),
    "ask the statuses": (lambda b: query_probe(b, keys.status("run1"), "learner", "cli", keys.statuses), {"cli"}),
    "ask demos/list": (lambda b: query_probe(b, keys.demos_list, "recorder", "cli"), {"learner", "cli"}),
    "ask demos/get": (lambda b: query_probe(b, keys.demos_get, "recorder", "cli"), {"learner", "cli"}),
    "ask demos/add": (lambda b: query_probe(b, keys.demos_add, "recorder", "cli"), {"cli"}),
    "ask demos/delete": (lambda b: query_probe(b, keys.demos_delete, "recorder", "cli"), {"cli"}),
    "fetch a task with a querier": (lambda b: query_probe(b, keys.task(DIGEST), "learner", "worker", declared=True),
                                    {"worker", "checker", "robot"}),
    "ask the statuses with a querier": (lambda b: query_probe(b, keys.status("run1"), "learner", "cli", keys.statuses,
                                                              declared=True), {"cli"}),
    "ask demos/get with a querier": (lambda b: query_probe(b, keys.demos_get, "recorder", "learner", declared=True),
                                     {"learner", "cli"}),
    "ask skillbus/**": (lambda b: query_probe(b, keys.task(DIGEST), "learner", "worker", "skillbus/**"), set()),
    "declare a worker token": (token_probe, {"worker"}),
    # A learner's checker (--checker ID): only the checker identity may answer as the learner's own.
    "put a check": (lambda b: put_probe(b, keys.check, "learner", "checker", "skillbus/check/*"), {"learner"}),
    "put a reference": (lambda b: put_probe(b, keys.reference, "checker", "learner", "skillbus/reference/*"),
                        {"checker"}),
    "put a checker credit": (lambda b: put_probe(b, keys.checker_credit, "checker", "learner",
                                                 "skillbus/checker-credit/*"), {"checker"}),
    "read checks": (lambda b: read_probe(b, "skillbus/check/*", [STREAMS["check"]]), {"checker"}),
    "read references": (lambda b: read_probe(b, "skillbus/reference/*", [STREAMS["reference"]]), {"learner"}),
    "declare a checker token": (lambda b: token_probe(b, keys.checker, keys.checkers, "checker"), {"checker"}),
    # A physical arm (`skillbus robot`): only the robot identity may announce an arm or answer for one,
    # since its answers are trusted by that identity, not checked by determinism.
    "put a robot job": (lambda b: put_probe(b, keys.robot_job, "learner", "robot", "skillbus/robot-job/*"),
                        {"learner"}),
    "put a robot result": (lambda b: put_probe(b, keys.robot_result, "robot", "learner", "skillbus/robot-result/*"),
                           {"robot"}),
    "publish robot results": (lambda b: put_probe(b, keys.robot_result, "robot", "learner",
                                                  "skillbus/robot-result/*", publisher=True), {"robot"}),
    "read robot jobs": (lambda b: read_probe(b, "skillbus/robot-job/*", [STREAMS["robot job"]]), {"robot"}),
    "read robot results": (lambda b: read_probe(b, "skillbus/robot-result/*", [STREAMS["robot result"]]),
                           {"learner"}),
    "declare a robot token": (lambda b: token_probe(b, keys.robot, keys.robots, "robot"), {"robot"}),
    "list the robots": (lambda b: list_workers_probe(b, keys.robot, keys.robots, "robot"), {"learner"}),
    "list the workers": (list_workers_probe, {"learner", "cli"}),
    "watch the workers": (watch_workers_probe, {"learner"}),
}


@pytest.mark.parametrize("action", list(ACTIONS))
@pytest.mark.processes
def test_only_the_allowed_identities_can(bus, action):
    probe, allowed = ACTIONS[action]
    took_effect = probe(bus)
    assert took_effect == allowed, (f"{action}: allowed for {sorted(allowed) or 'nobody'}, took effect for "
                                    f"{sorted(took_effect) or 'nobody'}")


@pytest.mark.processes
def test_without_valid_credentials_a_session_cannot_connect(roles, tmp_path):
    auth, endpoint, configs = roles
    if auth == "password":
        wrong = tmp_path / "wrong.json5"
        wrong.write_text(configs["learner"].read_text().replace('password: "', 'password: "not-'))
        refused = [None, wrong, ZENOH_DIR / "client-learner.json5"]  # none, wrong, the example's
    else:
        certs = configs["learner"].parent / "certs"
        other = tmp_path / "other-ca"  # a certificate named right, from a CA the router does not trust
        subprocess.run([str(ZENOH_DIR / "make-certs.sh"), "localhost"], check=True, capture_output=True,
                       env={"CERT_DIR": str(other), "PATH": "/usr/bin:/bin"})
        forged = tls_client_config(tmp_path / "forged.json5", certs, *client_certificate(other, "skillbus-learner"))
        refused = [None, tls_client_config(tmp_path / "no-cert.json5", certs), forged]
    for config in refused:
        with pytest.raises(RuntimeError, match="cannot open a Zenoh session"):
            open_session(TransportConfig(connect=(endpoint,), config_file=config)).close()


def test_the_shipped_files_agree():
    """router-acl.json5 parses in zenoh; its subjects are the users of credentials.example.txt,
    each with a client-<user>.json5."""
    acl = json.loads(zenoh.Config.from_file(str(ROUTER_ACL)).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    users = [line.split(":")[0] for line in (ZENOH_DIR / "credentials.example.txt").read_text().split()]
    assert sorted(users) == sorted(ROLES)
    subjects = acl["subjects"]
    assert sorted(u for s in subjects for u in s.get("usernames") or ()) == sorted(ROLES)
    assert sorted(n for s in subjects for n in s.get("cert_common_names") or ()) == sorted(f"skillbus-{r}" for r in ROLES)
    for who in ROLES:
        client = zenoh.Config.from_file(str(ZENOH_DIR / f"client-{who}.json5"))
        assert json.loads(client.get_json("transport/auth/usrpwd/user")) == who


@pytest.mark.processes
def test_a_whole_run_with_every_service_in_its_role(services, tmp_path):
    from skillbus.learn.loop import learn, task_demos

    configs = start_acl_router(services, tmp_path)
    endpoint = services.endpoint
    as_ = lambda who: ("--config", str(configs[who]), "--connect", endpoint)
    services.start_service("recorder", "--db", str(tmp_path / "demos.sqlite"), *as_("recorder"), name="recorder",
                           what="the recorder to serve", timeout=30)
    stored = services.cli("demos", "simulate", "--task", str(TASK), *as_("cli"))
    assert stored.returncode == 0, stored.stderr
    assert "stored 10 simulated demonstration(s) of skill ur5_sweep" in stored.stdout
    services.start_service("worker", "-n", "1", *as_("worker"), name="worker", what="the worker to serve", timeout=30)
    status = services.cli("status", *as_("cli"))
    assert status.returncode == 0 and "1 worker(s) alive" in status.stdout, status.stdout + status.stderr
    denied = services.cli("status", *as_("worker"))  # a worker may not list the workers: it sees none
    assert denied.returncode == 0 and "0 worker(s) alive" in denied.stdout, denied.stdout + denied.stderr

    out = tmp_path / "run"
    proc, learner_log = services.start("learn", str(TASK), "--distributed", "--demos", "recorder", *as_("learner"),
                                       "--updates", "1", "--out", str(out), "--no-progress", "--no-rerun",
                                       name="learner")
    proc.wait(timeout=180)
    assert proc.returncode == 0, learner_log.read_text()[-3000:]
    assert "imitating 10 demonstration(s) of skill ur5_sweep from the recorder" in learner_log.read_text()
    meta, arrays = read_run(out)
    assert meta["status"] == "finished" and meta["rollouts"] == 10
    task = load_task(TASK)
    in_process = learn(task, "bayes-pi2", 0, demos=task_demos(task), max_updates=1)
    assert np.array_equal(arrays["weights"], in_process.weights)


@pytest.mark.processes
def test_a_run_checked_by_a_remote_checker_in_its_role(services, tmp_path):
    """`skillbus checker` as the checker identity and `learn --checker` as the learner's:
    the rules of router-acl.json5 carry the checks, references and class announcements."""
    from skillbus.learn.loop import learn, task_demos

    configs = start_acl_router(services, tmp_path)
    as_ = lambda who: ("--config", str(configs[who]), "--connect", services.endpoint)
    services.start_service("checker", "--id", "trusted-1", *as_("checker"), name="checker",
                           what="the checker to serve", timeout=30)
    services.start_service("worker", "-n", "1", *as_("worker"), name="worker", what="the worker to serve", timeout=30)
    out = tmp_path / "run"
    proc, log = services.start("learn", str(TASK), "--distributed", *as_("learner"), "--checker", "trusted-1",
                               "--updates", "2", "--algorithm", "pi2", "--out", str(out), "--no-progress",
                               "--no-rerun", name="learner")
    proc.wait(timeout=180)
    assert proc.returncode == 0, log.read_text()[-3000:]
    meta, arrays = read_run(out)
    assert meta["bus"]["checker"]["kind"] == "remote" and meta["bus"]["verified"] >= 1
    assert meta["quarantined"] == [] and meta["bus"]["incompatible"] == []
    task = load_task(TASK)
    assert np.array_equal(arrays["weights"], learn(task, "pi2", 0, demos=task_demos(task), max_updates=2).weights)


@pytest.mark.processes
def test_a_physical_arm_in_its_role_and_no_worker_answering_for_it(services, tmp_path):
    """`skillbus robot` as the robot identity, driving the UR controller emulator, serves
    `skillbus learn --robot` as the learner's: the run finishes, trusted by that identity.
    Meanwhile a session with the worker's credentials poses as an arm (a token on
    skillbus/robot/<id>) and answers for it (puts on skillbus/robot-result/<run>): nothing
    of it reaches the learner identity. Shown as the probes show an absence: a session of
    the learner identity sees the real robot's token and answers (the paths work), and,
    after the impostor's last attempt, a robot-identity marker on each path, then QUIET
    seconds more; the learner's own statuses count one robot alive, never two."""
    pytest.importorskip("rtde_control", reason="ur_rtde (PyPI ur-rtde) is not installed")
    import threading

    from skillbus.bus.rollout_messages import Result, Status
    from skillbus.bus.wire import decode, encode
    from skillbus.testing.ur_emulator import start_ur_emulator
    from skillbus_learner.run import run_id_of

    configs = start_acl_router(services, tmp_path)
    as_ = lambda who: ("--config", str(configs[who]), "--connect", services.endpoint)
    sim = tmp_path / "sim"  # the simulated skill the arm starts from (ILC on the nominal ur5-cb3)
    made = services.cli("learn", str(TASK), "--algorithm", "ilc", "--profile", "ur5-cb3", "--out", str(sim),
                        "--no-progress", "--no-rerun", timeout=300)
    assert made.returncode == 0, made.stderr[-3000:]
    out = tmp_path / "on_arm"
    run_id = run_id_of(out)
    bus = Bus(services.endpoint, configs)
    try:
        answers, tokens, statuses = Inbox(), Inbox(), Inbox()
        learner_view = bus.open("learner")
        bus.keep(subscribe_to_queue(learner_view, keys.robot_result("*"), answers.queue, "answer"))
        bus.keep(subscribe_liveliness_to_queue(learner_view, keys.robots, tokens.queue, "token"))
        bus.keep(subscribe_to_queue(bus.open("cli"), keys.status(run_id), statuses.queue, "status"))
        impostor = bus.open("worker")
        bus.keep(impostor.liveliness().declare_token(keys.robot("impostor")))
        forged = [encode(Result(run_id=run_id, batch=0, index=0, attempt=0, worker_id="ur5-emu", ok=False,
                                error="forged by the worker identity")), b"forged by the worker identity"]
        done = threading.Event()

        def forge() -> None:  # answers for the arm throughout the run
            while not done.wait(0.05):
                for payload in forged:
                    put(impostor, keys.robot_result(run_id), payload)

        forger = threading.Thread(target=forge, daemon=True)
        forger.start()
        with start_ur_emulator(tmp_path / "emulator", profile="ur5-cb3") as emu:
            services.start_service("robot", "--robot-ip", emu.host, "--id", "ur5-emu", "--yes", "--speed-fraction",
                                   "0.5", "--recordings", str(tmp_path / "robot-recordings"),
                                   "--max-servoj-gap", "1500", *as_("robot"),  # the emulator waits 2 s for a late servoJ
                                   name="robot", what="the robot worker to serve", timeout=60)
            learn = services.cli("learn", "--robot-recording-retries", "6", "--robot", "ur5-emu", "--init", str(sim), "--updates", "1", "--out",
                                 str(out), "--no-progress", "--no-rerun", *as_("learner"), timeout=120)
            done.set()
            forger.join(timeout=5)
            robot_log = (tmp_path / "robot.log").read_text()
            assert learn.returncode == 0, learn.stderr[-3000:] + robot_log[-3000:]
            # The markers, after the impostor's last attempts, from the identity that may.
            marker = bus.open("robot")
            bus.keep(marker.liveliness().declare_token(keys.robot("marker")))
            put(marker, keys.robot_result(run_id), b"marker")
            wait_for(lambda: answers.has(keys.robot_result(run_id), b"marker"), 10, "the robot identity's marker answer")
            wait_for(lambda: tokens.has(keys.robot("marker"), True), 10, "the robot identity's marker token")
            quiet()
            # A liveliness query answered nothing within its 2 s once, under a loaded CI: asked again.
            robots = {keys.robot("ur5-emu"), keys.robot("marker")}
            found: list[set[str]] = []
            wait_for(lambda: found.append(listed(learner_view.liveliness().get(keys.robots, timeout=2.0)))
                     or robots <= found[-1], 20, "the learner's listing of the robot tokens")
            listed_by_learner = found[-1]
            services.stop("robot")
    finally:
        bus.close()

    meta, _ = read_run(out)
    assert meta["status"] == "finished"
    assert meta["robot"]["robots"] == ["ur5-emu"] and "not checked by determinism" in meta["robot"]["trust"]
    executions = RunFolder(out).read_executions()
    # Every execution on the real arm; one whose recording lost RTDE samples (a starved CPU) is made again.
    assert any(e["ok"] for e in executions) and all(
        e["robot"] == "ur5-emu" and (e["ok"] or e["error"].startswith("incomplete recording")) for e in executions
    ), executions
    # The learner identity saw the real arm's token and answers, and nothing of the impostor's.
    assert {key for _, key, alive in tokens.seen() if alive} == {keys.robot("ur5-emu"), keys.robot("marker")}
    assert listed_by_learner == {keys.robot("ur5-emu"), keys.robot("marker")}
    got = [payload for _, _, payload in answers.seen() if payload != b"marker"]
    assert len(got) == len(executions) and not set(got) & set(forged)
    assert all(decode(p, Result).worker_id == "ur5-emu" and (decode(p, Result).ok or decode(p, Result).error.startswith(
        "incomplete recording")) for p in got)
    # The learner itself counted one robot alive in each of its statuses (two, had it seen the impostor).
    alive = [decode(payload, Status).workers_alive for _, _, payload in statuses.seen()]
    assert alive and set(alive) == {1}, alive
    assert "that is not a result" not in learn.stderr
