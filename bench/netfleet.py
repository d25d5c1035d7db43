"""Several hosts on one machine: Linux network namespaces joined by veth pairs, for the tests
and benchmarks that run the fleet across hosts and cut the links between them.

Topology. ``Hosts(["a", "b", "c"])`` makes one network namespace per name and, unless
``links`` says fewer, a veth pair between every two of them: for three, a triangle, every host
reaching every other directly, as hosts on one network do. Every link is a /30 of its own in
198.18.0.0/16 (of RFC 2544's range for benchmarks); each namespace has its loopback up and no IP
forwarding, so a host reaches only its direct neighbours, and whatever routes around a cut
link is the fleet's (Zenoh's routers), not the kernel's. ``root="c"`` also joins this process's
own namespace to ``c`` by one more pair (in 198.19.0.0/16, checked unused here), so
that the caller can talk to c's services, over HTTP and on the bus, without entering a namespace.
Those addresses are this machine's, so :class:`Hosts` with a root link take turns, across
processes (two test workers), by a lock file in the temporary folder, held while they last.

``cut(a, b)`` sets both ends of the a-b pair down (the kernel then has no route between them:
packets are not delivered, and nothing is reset, as when a cable is pulled), ``restore(a, b)``
sets them up again; ``isolate(host)`` and ``rejoin(host)`` do it to every link of a host at once
(a host lost whole: its power, its switch). ``popen(host, argv)`` starts a process in the host's namespace (``ip netns
exec``); :meth:`Hosts.close` (or leaving the ``with`` block) stops those, then every other
process still in the namespaces, and deletes the namespaces, which deletes their veths.

Making namespaces needs Linux, root (CAP_SYS_ADMIN) and iproute2: :func:`unavailable` says why
they cannot be made here (a test then skips with that reason), and :class:`Hosts` raises
:class:`HostsUnavailable` when it cannot make them.
"""

from __future__ import annotations

import fcntl
import ipaddress
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

from worker.buspolicy import ROLES
from worker.client import FleetClient
from worker.closedbus import TLSFiles
from worker.mesh import MESH_LEASE_S, Mesh, MeshRouter, write_mesh
from worker.tls import make_ca, make_certificate

ROOT = "root"  # this process's own namespace, as a link's end
_LINK_NET = ipaddress.ip_network("198.18.0.0/16")  # the links between hosts: in their namespaces only
_ROOT_NET = ipaddress.ip_network("198.19.0.0/16")  # the link from here: its end in this namespace


#: how long :class:`Hosts` with a root link waits for another one to close
ROOT_LINK_WAIT_S = 900.0


class HostsUnavailable(RuntimeError):
    """Namespaces cannot be made here; the message says why."""


def _hold_root_link(wait_s: float = ROOT_LINK_WAIT_S):
    """The lock on this machine's link addresses (``_ROOT_NET``), an open file to close to let
    it go: one :class:`Hosts` with a root link at a time, whatever process makes it."""
    held = open(Path(tempfile.gettempdir()) / "stacklsh-netfleet-root-link.lock", "a+")  # noqa: SIM115 - held until Hosts.close
    deadline = time.monotonic() + wait_s
    while True:
        try:
            fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return held
        except BlockingIOError:
            if time.monotonic() > deadline:
                held.close()
                raise HostsUnavailable(f"another process's hosts held the link from this namespace ({_ROOT_NET}) for {wait_s:.0f} s") from None
            time.sleep(0.2)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True, timeout=30)


def unavailable(root_link: bool = False) -> str | None:
    """Why network namespaces cannot be made here (not Linux, not root, no iproute2, or making
    one fails; with ``root_link``, also the addresses of a link from this namespace in use
    here), or None when they can."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux, not {sys.platform}"
    if os.geteuid() != 0:
        return "making network namespaces needs root"
    if shutil.which("ip") is None:
        return "iproute2's ip is not on PATH"
    probe = f"nf-probe-{secrets.token_hex(3)}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"ip netns add fails here: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return _root_net_in_use() if root_link else None


def _root_net_in_use() -> str | None:
    for line in (_ip("-4", "route", "show", "table", "all").stdout + _ip("-4", "-o", "addr").stdout).splitlines():
        for word in line.split():
            try:
                net = ipaddress.ip_network(word, strict=False)
            except ValueError:
                continue
            if net.prefixlen > 0 and net.overlaps(_ROOT_NET):
                return f"{_ROOT_NET} is in use here ({line.strip()})"
    return None


class Hosts:
    """Network namespaces joined by veth pairs (module docstring); a context manager."""

    def __init__(self, names, links=None, root: str | None = None):
        self.names = list(names)
        if len(set(self.names)) != len(self.names) or not all(n.isalnum() and len(n) <= 4 for n in self.names):
            raise ValueError(f"host names must be distinct, alphanumeric, at most 4 characters: {self.names}")
        self.links = [tuple(link) for link in (links if links is not None else combinations(self.names, 2))]
        if root is not None:
            self.links.append((ROOT, root))
        self.tag = secrets.token_hex(3)  # namespaces and veths of this instance are named after it
        self._ends: dict[tuple[str, str], tuple[str, str]] = {}  # (host, peer) -> (interface, address)
        self._processes: list[subprocess.Popen] = []
        self._made: list[str] = []
        self._veths: list[str] = []  # one end of every pair made, named as when it was made here
        self._root_lock = None
        try:
            if root is not None and not unavailable():
                self._root_lock = _hold_root_link()
            self._make()
        except BaseException:
            self.close()
            raise

    # -- making and deleting ------------------------------------------------------------------
    def ns(self, host: str) -> str:
        """The namespace of ``host``."""
        if host not in self.names:
            raise KeyError(f"no host {host!r}: {self.names}")
        return f"nf-{self.tag}-{host}"

    def _make(self) -> None:
        reason = unavailable(root_link=any(ROOT in link for link in self.links))
        if reason:
            raise HostsUnavailable(reason)
        for host in self.names:
            _ip("netns", "add", self.ns(host))
            self._made.append(self.ns(host))
            _ip("-n", self.ns(host), "link", "set", "dev", "lo", "up")
        for k, (a, b) in enumerate(self.links):
            net = _ROOT_NET if ROOT in (a, b) else _LINK_NET
            hosts = list(ipaddress.ip_network((int(net.network_address) + 4 * k, 30)).hosts())
            ifa, ifb = f"nf{self.tag}{k}x", f"nf{self.tag}{k}y"  # at most 15 characters
            _ip("link", "add", ifa, "type", "veth", "peer", "name", ifb)
            self._veths.append(ifa)
            for host, ifname, addr, peer in ((a, ifa, hosts[0], b), (b, ifb, hosts[1], a)):
                where = [] if host == ROOT else ["-n", self.ns(host)]
                if host != ROOT:
                    _ip("link", "set", "dev", ifname, "netns", self.ns(host))
                _ip(*where, "addr", "add", f"{addr}/30", "dev", ifname)
                _ip(*where, "link", "set", "dev", ifname, "up")
                self._ends[(host, peer)] = (ifname, str(addr))

    def close(self) -> None:
        """Stop the processes started here, then whatever is left in the namespaces; delete them."""
        for p in self._processes:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self._processes:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for ns in self._made:
            for pid in _ip("netns", "pids", ns, check=False).stdout.split():
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for ns in self._made:
            _ip("netns", "del", ns, check=False)
        # a pair goes with the namespace of either end; one still here (the root's, or a make that
        # failed half way) goes now
        here = _ip("-o", "link", "show").stdout
        for ifname in self._veths:
            if f" {ifname}@" in here or f" {ifname}:" in here:
                _ip("link", "del", ifname, check=False)
        self._made.clear()
        self._veths.clear()
        if self._root_lock is not None:  # the link's addresses are free again
            self._root_lock.close()
            self._root_lock = None

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- addresses and links ------------------------------------------------------------------
    def address(self, host: str, peer: str) -> str:
        """``host``'s address on its link to ``peer`` (either may be :data:`ROOT`)."""
        return self._ends[(host, peer)][1]

    def addresses(self, host: str) -> list[str]:
        """Every address of ``host`` (one per link)."""
        return [addr for (h, _peer), (_ifname, addr) in self._ends.items() if h == host]

    def neighbours(self, host: str) -> list[str]:
        return [peer for (h, peer) in self._ends if h == host]

    def _set(self, a: str, b: str, state: str) -> None:
        if (a, b) not in self._ends:
            raise KeyError(f"no link between {a!r} and {b!r}")
        for host, peer in ((a, b), (b, a)):
            where = [] if host == ROOT else ["-n", self.ns(host)]
            _ip(*where, "link", "set", "dev", self._ends[(host, peer)][0], state)

    def cut(self, a: str, b: str) -> None:
        """Take the a-b link down, both ends."""
        self._set(a, b, "down")

    def restore(self, a: str, b: str) -> None:
        """Bring the a-b link up again, both ends."""
        self._set(a, b, "up")

    def isolate(self, host: str) -> list[str]:
        """Take every link of ``host`` down; the peers it was linked to."""
        peers = self.neighbours(host)
        for peer in peers:
            self.cut(host, peer)
        return peers

    def rejoin(self, host: str) -> None:
        """Bring every link of ``host`` up again."""
        for peer in self.neighbours(host):
            self.restore(host, peer)

    def linked(self, a: str, b: str) -> bool:
        """Whether ``a`` holds an established TCP connection with ``b``'s address on their link."""
        argv = ["ss", "-Htn", "state", "established", "dst", self.address(b, a)]
        out = subprocess.run(argv if a == ROOT else self.argv(a, argv), capture_output=True, text=True, timeout=30, check=True).stdout
        return bool(out.strip())

    # -- processes ----------------------------------------------------------------------------
    def argv(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run in ``host``'s namespace."""
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def popen(self, host: str, argv: list[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` in ``host``'s namespace (``ip netns exec`` execs it: the pid is the
        command's); stopped by :meth:`close`."""
        process = subprocess.Popen(self.argv(host, argv), **kwargs)
        self._processes.append(process)
        return process

    def run(self, host: str, argv: list[str], **kwargs) -> subprocess.CompletedProcess:
        kwargs.setdefault("timeout", 60)
        return subprocess.run(self.argv(host, argv), **kwargs)


# -- the fleet across hosts ---------------------------------------------------------------------
#: where the fleet runs by default: the learners on a (shard 0 of 2 and the context learner) and b
#: (shard 1), a hasher and the gateway on c, the host the caller reaches, and the training log
#: there too where the fleet has one (its bus role; it lands with issue 17)
PLACEMENT = {"a": [("learner", "0/2"), ("context",)], "b": [("learner", "1/2")],
             "c": [("hasher", "0/1"), ("gateway",), *([("trainlog",)] if "trainlog" in ROLES else [])]}
ROUTER_PORT, HTTP_PORT = 7447, 8000
REPO = Path(__file__).resolve().parents[1]


@dataclass
class MeshFleet:
    """A fleet on :class:`Hosts`: a router per host, meshed (worker.mesh.write_mesh), and
    the workers of the placement, each a client of its host's router; ``client`` is connected
    from this namespace to the entry host's router and gateway."""

    hosts: Hosts
    mesh: Mesh
    tls: Path
    logs: Path
    entry: str
    client: FleetClient
    processes: dict[str, subprocess.Popen]

    def router_endpoint(self, host: str, peer: str = ROOT) -> str:
        """``host``'s router, as ``peer`` reaches it."""
        return f"tls/{self.hosts.address(host, peer)}:{ROUTER_PORT}"

    def log(self, chars: int = 2500) -> str:
        """The end of every process's log, and which have exited."""
        out = []
        for name, p in self.processes.items():
            text = (self.logs / f"{name}.log").read_text(errors="replace")[-chars:]
            out.append(f"--- {name} ({'running' if p.poll() is None else f'exited {p.returncode}'})\n{text}")
        return "\n".join(out)


def _router_name(host: str) -> str:
    return f"router-{host}"


def _worker_argv(worker: tuple, host: str, mesh: Mesh, prefix: str, state: Path, hasher_args: list[str], shards: int) -> tuple[str, list[str]]:
    kind, *args = worker  # the kind of worker is its role on the bus
    common = ["--connect", f"tls/127.0.0.1:{ROUTER_PORT}", "--zenoh-config", str(mesh.client(kind, _router_name(host))), "--prefix", prefix]
    exe = [sys.executable, "-m", "cli.main"]
    if kind == "learner":
        return f"learner-{args[0].replace('/', '-of-')}", [*exe, "learner", *common, "--shard", args[0], "--state-dir", str(state)]
    if kind == "context":
        return "learner-context", [*exe, "learner", *common, "--role", "context", "--state-dir", str(state)]
    if kind == "hasher":
        return f"hasher-{args[0].replace('/', '-of-')}", [*exe, "hasher", *common, "--member", args[0], *hasher_args]
    if kind == "gateway":
        return "gateway", [*exe, "gateway", *common, "--http", f"0.0.0.0:{HTTP_PORT}"]
    if kind == "trainlog":
        return "trainlog", [*exe, "trainlog", *common, "--db", str(state / "trainlog.sqlite"), "--shards", str(shards)]
    raise ValueError(f"unknown worker {worker!r}")


def _wait_listening(hosts: Hosts, host: str, port: int, deadline: float) -> None:
    while not hosts.run(host, ["ss", "-Htln", f"sport = :{port}"], capture_output=True, text=True, check=True).stdout.strip():
        if time.monotonic() > deadline:
            raise RuntimeError(f"nothing listens on port {port} on host {host}")
        time.sleep(0.1)


@contextmanager
def mesh_fleet(tmp: Path, prefix: str, placement: dict[str, list[tuple]] | None = None, *, entry: str = "c", features: str = "paper", bits: int = 4,
               lease_s: float = MESH_LEASE_S, timeout: float = 120):
    """The fleet of ``placement`` (host -> workers: ``("learner", "i/n")``, ``("context",)``,
    ``("hasher", "i/n")``, ``("gateway",)``, ``("trainlog",)``) on a triangle of :class:`Hosts`, the gateway's
    host ``entry`` joined to this namespace; its CA, certificates, mesh files and logs under
    ``tmp``. Yields a :class:`MeshFleet` once the gateway answers and every worker reports its
    status on the bus; stops everything and deletes the hosts at the end."""
    placement = placement or PLACEMENT
    tls, logs = tmp / "tls", tmp / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    with Hosts(placement, root=entry) as hosts:
        make_ca(tls)
        routers = []
        for i, host in enumerate(hosts.names):
            name = _router_name(host)
            make_certificate(tls, name, [*(f"IP:{a}" for a in hosts.addresses(host)), "IP:127.0.0.1"])
            make_certificate(tls, f"client-{host}", ["DNS:localhost"])
            # each pair of routers once: a later router connects to the earlier ones it has a link to
            # (Zenoh refuses a second link between two routers, and logs an error at every retry)
            earlier = [peer for peer in hosts.names[:i] if peer in hosts.neighbours(host)]
            routers.append(MeshRouter(
                name, [f"tls/0.0.0.0:{ROUTER_PORT}"], [f"tls/{hosts.address(peer, host)}:{ROUTER_PORT}" for peer in earlier],
                TLSFiles(str(tls / "ca.pem"), str(tls / f"{name}.pem"), str(tls / f"{name}-key.pem")),
                f"tls/127.0.0.1:{ROUTER_PORT}", TLSFiles(str(tls / "ca.pem"), str(tls / f"client-{host}.pem"), str(tls / f"client-{host}-key.pem"))))
        mesh = write_mesh(tmp / "mesh", routers, prefix, lease_s=lease_s)
        processes: dict[str, subprocess.Popen] = {}

        def start(name: str, host: str, argv: list[str]) -> None:
            with open(logs / f"{name}.log", "wb") as log:
                processes[name] = hosts.popen(host, argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)

        deadline = time.monotonic() + timeout
        for host in hosts.names:
            start(_router_name(host), host, [sys.executable, "-m", "cli.main", "router", "--config", str(mesh.router(_router_name(host)))])
        for host in hosts.names:
            _wait_listening(hosts, host, ROUTER_PORT, deadline)
        hasher_args = ["--features", features, "--bits", str(bits)]
        shards = max((int(w[1].split("/")[1]) for ws in placement.values() for w in ws if w[0] == "learner"), default=1)
        workers = 0
        for host, wanted in placement.items():
            for worker in wanted:
                name, argv = _worker_argv(worker, host, mesh, prefix, tmp / f"state-{host}", hasher_args, shards)
                start(name, host, argv)
                workers += 1
        address = hosts.address(entry, ROOT)
        client = FleetClient(f"tls/{address}:{ROUTER_PORT}", prefix, f"{address}:{HTTP_PORT}", zenoh_config=str(mesh.client("client", _router_name(entry))))
        fleet = MeshFleet(hosts, mesh, tls, logs, entry, client, processes)
        with client:
            while True:
                exited = [name for name, p in processes.items() if p.poll() is not None]
                if exited:
                    raise RuntimeError(f"{', '.join(exited)} exited at start:\n{fleet.log()}")
                try:
                    if client.get("/healthz", timeout=2)[0] == 200 and len(client.status(timeout=1)) >= workers:
                        break
                except OSError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the fleet did not come up in {timeout:.0f} s:\n{fleet.log()}")
                time.sleep(0.5)
            yield fleet
