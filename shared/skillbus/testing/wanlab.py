"""An emulated wide-area network on one Linux machine, for tests and benchmarks.

Each emulated remote host is a network namespace joined to this machine's namespace by a
link with a round-trip time and a loss rate. What runs in the namespace (a rollout
worker, ``skillbus status``) reaches this machine only over that link, at
``10.213.<k>.1``; this machine reaches it at ``10.213.<k>.2``.

    with Wan() as wan:
        far = wan.add_host(rtt=0.3, loss=0.0)
        subprocess.Popen(far.command(["skillbus", "worker", "--connect", f"tcp/{far.gateway}:7447"]))

or by hand, as root, to try a worker behind a long link (Ctrl-C removes it)::

    python -m skillbus.testing.wanlab up --rtt 0.3
    ip netns exec <namespace it prints> skillbus worker --connect tcp/10.213.0.1:7447

**The delay stage.** Linux's netem qdisc is the usual tool, but kernels without
``sch_netem`` exist (this project's CI machines have none, nor iptables for an NFQUEUE
rule). The link is therefore a user-space delay line that needs only ``/dev/net/tun``
and iproute2: a pair of TAP devices, one in each namespace, in the role of a veth pair,
and one process (``python -m skillbus.testing.wanlab link``) that copies every Ethernet frame
from one to the other after holding it for ``rtt / 2``, dropping a seeded pseudo-random
share ``loss`` of them in each direction. ARP frames pass at once (on a real WAN a host
resolves only its local gateway). The delay is constant, so frames keep their order; there is no bandwidth limit (the rollout service's messages are a few kB). The
same emulation on every kernel makes the benchmark's figures comparable between machines.

Needs root (namespaces and TAP devices); :func:`unavailable` says why it cannot run here.
Every namespace and device it makes is removed when the link process ends (``Wan.close``,
SIGTERM or SIGINT).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import fcntl
import os
import random
import select
import shutil
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass

__all__ = ["Host", "Wan", "unavailable"]

_TUNSETIFF = 0x400454CA
_IFF_TAP = 0x0002
_IFF_NO_PI = 0x1000
_SUBNET = "10.213"
_ETH_ARP = b"\x08\x06"  # EtherType of ARP


def unavailable() -> str | None:
    """Why this machine cannot emulate a WAN (None when it can)."""
    if sys.platform != "linux":
        return f"needs Linux network namespaces, this is {sys.platform}"
    if os.geteuid() != 0:
        return "needs root (network namespaces and TAP devices)"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` command"
    if not os.path.exists("/dev/net/tun"):
        return "needs /dev/net/tun (the tun module)"
    name = f"sbwanprobe{os.getpid()}"
    probe = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"cannot create a network namespace: {probe.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


@dataclass(frozen=True)
class Host:
    """An emulated remote host: a network namespace behind a link.

    Attributes
    ----------
    namespace : str
        The namespace's name (``ip netns exec <namespace> ...``).
    address : str
        The host's own address, as this machine reaches it.
    gateway : str
        This machine's address on the link, as the host reaches it (listen a router here).
    rtt, loss : float
        Round-trip time (s) added by the link and share of frames dropped each way.
    """

    namespace: str
    address: str
    gateway: str
    rtt: float
    loss: float

    def command(self, argv: list[str]) -> list[str]:
        """``argv`` run inside the host's namespace."""
        return ["ip", "netns", "exec", self.namespace, *argv]


class Wan:
    """Emulated remote hosts; a context manager that removes them all on exit."""

    def __init__(self) -> None:
        reason = unavailable()
        if reason is not None:
            raise RuntimeError(f"cannot emulate a WAN here: {reason}")
        self.hosts: list[Host] = []
        self._links: list[subprocess.Popen] = []

    def add_host(self, rtt: float, loss: float = 0.0, seed: int = 0, timeout: float = 20.0) -> Host:
        """A new remote host behind a link of round trip ``rtt`` (s) and ``loss`` per direction."""
        if not (0.0 <= rtt <= 60.0):
            raise ValueError(f"rtt is {rtt!r} s, expected 0 to 60 s")
        if not (0.0 <= loss < 1.0):
            raise ValueError(f"loss is {loss!r}, expected a share in [0, 1)")
        k = _free_subnet()
        namespace = f"sbwan{os.getpid()}-{k}"
        link = subprocess.Popen(
            [sys.executable, "-m", "skillbus.testing.wanlab", "link", "--namespace", namespace, "--subnet", str(k),
             "--rtt", repr(rtt), "--loss", repr(loss), "--seed", str(seed)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )
        self._links.append(link)
        line = _readline(link, timeout)
        if line.strip() != "ready":
            self.close()
            stderr = link.stderr.read() if link.poll() is not None and link.stderr is not None else ""
            raise RuntimeError(f"the WAN link for {namespace} did not start: {line.strip()!r} {stderr}")
        host = Host(namespace, f"{_SUBNET}.{k}.2", f"{_SUBNET}.{k}.1", rtt, loss)
        self.hosts.append(host)
        return host

    def close(self) -> None:
        for link in self._links:
            if link.poll() is None:
                link.send_signal(signal.SIGTERM)
        for link in self._links:
            try:
                link.wait(10)
            except subprocess.TimeoutExpired:
                link.kill()
                link.wait()
        for host in self.hosts:  # normally gone already with their link
            subprocess.run(["ip", "netns", "del", host.namespace], capture_output=True)
        self._links.clear()
        self.hosts.clear()

    def __enter__(self) -> Wan:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    stdout = proc.stdout
    assert stdout is not None, "the link process is started with stdout=PIPE"
    ready, _, _ = select.select([stdout], [], [], timeout)
    return stdout.readline() if ready else f"(nothing within {timeout} s)"


def _free_subnet() -> int:
    used = subprocess.run(["ip", "-o", "-4", "addr", "show"], capture_output=True, text=True).stdout
    taken = set(os.listdir("/run/netns")) if os.path.isdir("/run/netns") else set()
    for k in range(256):
        if f" {_SUBNET}.{k}." not in used and not any(n.endswith(f"-{k}") and n.startswith("sbwan") for n in taken):
            return k
    raise RuntimeError(f"no free {_SUBNET}.k.0/24 subnet left")


# ----------------------------------------------------------------- the link process
def _tap(name: str) -> int:
    fd = os.open("/dev/net/tun", os.O_RDWR)
    fcntl.ioctl(fd, _TUNSETIFF, struct.pack("16sH", name.encode(), _IFF_TAP | _IFF_NO_PI))
    return fd


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def _delay_line(a: int, b: int, one_way: float, loss: float, seed: int, stop) -> None:
    """Copy frames a <-> b, each held ``one_way`` s, a share ``loss`` dropped, until ``stop()``."""
    rng = random.Random(seed)
    queues: dict[int, collections.deque[tuple[float, bytes]]] = {a: collections.deque(), b: collections.deque()}
    other = {a: b, b: a}
    while not stop():
        now = time.monotonic()
        heads = [q[0][0] for q in queues.values() if q]
        timeout = min(0.2, max(0.0, min(heads) - now)) if heads else 0.2
        try:
            readable, _, _ = select.select([a, b], [], [], timeout)
        except InterruptedError:
            continue
        now = time.monotonic()
        for fd in readable:
            frame = os.read(fd, 65536)
            if frame[12:14] == _ETH_ARP:
                os.write(other[fd], frame)  # neighbour discovery is local on a real WAN: not delayed
                continue
            if loss and rng.random() < loss:
                continue
            queues[other[fd]].append((now + one_way, frame))
        for fd, queue in queues.items():
            while queue and queue[0][0] <= now:
                with contextlib.suppress(OSError):  # the far side went down while closing: drop, as a wire would
                    os.write(fd, queue.popleft()[1])


def _run_link(namespace: str, k: int, rtt: float, loss: float, seed: int) -> int:
    stopping = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopping.append(True))
    near, far = f"sbw{os.getpid() % 100000}a", f"sbw{os.getpid() % 100000}b"
    _ip("netns", "add", namespace)
    try:
        a, b = _tap(near), _tap(far)
        _ip("link", "set", far, "netns", namespace)
        _ip("addr", "add", f"{_SUBNET}.{k}.1/24", "dev", near)
        _ip("link", "set", near, "up")
        _ip("-n", namespace, "addr", "add", f"{_SUBNET}.{k}.2/24", "dev", far)
        _ip("-n", namespace, "link", "set", far, "up")
        _ip("-n", namespace, "link", "set", "lo", "up")
        print("ready", flush=True)
        _delay_line(a, b, rtt / 2.0, loss, seed, lambda: bool(stopping))
        os.close(a)
        os.close(b)
    finally:
        subprocess.run(["ip", "netns", "del", namespace], capture_output=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m skillbus.testing.wanlab", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_ in (("up", "make one emulated remote host and keep it until Ctrl-C"),
                        ("link", "(internal) run one link; prints 'ready' once it carries frames")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--rtt", type=float, required=True, help="round-trip time added, seconds")
        p.add_argument("--loss", type=float, default=0.0, help="share of frames dropped each way")
        p.add_argument("--seed", type=int, default=0, help="seeds which frames are dropped")
        if name == "link":
            p.add_argument("--namespace", required=True)
            p.add_argument("--subnet", type=int, required=True)
    args = parser.parse_args(argv)
    if args.command == "link":
        return _run_link(args.namespace, args.subnet, args.rtt, args.loss, args.seed)
    reason = unavailable()
    if reason is not None:
        print(f"error: cannot emulate a WAN here: {reason}", file=sys.stderr)
        return 2
    with Wan() as wan:
        host = wan.add_host(args.rtt, args.loss, args.seed)
        print(f"namespace {host.namespace}: this machine is {host.gateway} from it, it is {host.address}; "
              f"rtt {args.rtt} s, loss {args.loss}. Ctrl-C removes it.\n"
              f"  ip netns exec {host.namespace} skillbus worker --connect tcp/{host.gateway}:7447", flush=True)
        stop = []
        signal.signal(signal.SIGINT, lambda *_: stop.append(True))
        signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
        while not stop:
            time.sleep(0.2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
