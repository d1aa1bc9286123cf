"""`skillbus router`: a Zenoh router (a zenoh session in router mode).

    skillbus router                                  # listens on tcp/127.0.0.1:7447
    skillbus router --listen tcp/0.0.0.0:7447        # reachable from other machines
    skillbus router --ready-file /tmp/ready          # /tmp/ready exists while it listens

deploy/compose.yaml and deploy/k8s run it; zenohd or the eclipse/zenoh container can
replace it: the services only need an endpoint to connect to.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading

from skillbus.bus.ready import ReadyFile
from skillbus.bus.transport import DEFAULT_ENDPOINT, TransportConfig, open_session, zenoh_config
from skillbus.errors import UsageError

__all__ = ["run_router"]

log = logging.getLogger("skillbus.router")


def _listen_endpoints(cfg: TransportConfig) -> list[str]:
    """The endpoints the router listens on: the flags', else its config file's."""
    if cfg.listen:
        return list(cfg.listen)
    endpoints = json.loads(zenoh_config(cfg).get_json("listen/endpoints"))
    if isinstance(endpoints, dict):  # Zenoh's per-mode form, {"router": [...], "peer": [...]}
        endpoints = endpoints.get("router", [])
    return [str(e) for e in endpoints]


def run_router(cfg: TransportConfig, ready: threading.Event | None = None,
               ready_file: str | os.PathLike | None = None) -> int:
    """Run a router until SIGINT/SIGTERM; once it listens, set ``ready`` and write
    ``ready_file`` (skillbus.bus.ready: its zid and endpoints), removed when it stops."""
    if cfg.mode != "router":
        raise UsageError(f"skillbus router needs --mode router, got {cfg.mode}")
    if not cfg.listen and cfg.config_file is None:
        cfg = TransportConfig(mode="router", connect=cfg.connect, listen=(DEFAULT_ENDPOINT,),
                              multicast_scouting=cfg.multicast_scouting)
    announce = ReadyFile(ready_file)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(cfg)
    try:
        where = ", ".join(cfg.listen) or f"(from {cfg.config_file})"
        log.info("router %s listening on %s", session.zid(), where)
        print(f"skillbus router listening on {where}", flush=True)
        announce.write("router", zid=str(session.zid()), endpoints=_listen_endpoints(cfg))
        if ready is not None:
            ready.set()
        stop.wait()
    finally:
        announce.remove()
        session.close()
    return 0
