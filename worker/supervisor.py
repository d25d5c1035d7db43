"""``stacklsh up``: a Zenoh router and the whole fleet on one host, under one supervisor.

Children are ``stacklsh router|learner|hasher|gateway`` processes. One that dies is started
again (after a pause that grows if it keeps dying); SIGINT or SIGTERM stops them all, the
gateway and hashers first and the router last, and kills what has not stopped in time. On
Linux every child also gets SIGTERM if the supervisor itself dies, so none is left behind.

With :class:`Preloaded` (``stacklsh up``'s default on Linux), the supervisor imports the
children's modules once and forks each child from itself, instead of starting a fresh
interpreter: a child then starts without importing numba, FastAPI and the rest again (most of
a second of CPU a child, on a host whose hashers already use most of its cores), so a
restarted process is back sooner and slows the others less.
"""

from __future__ import annotations

import ctypes
import errno
import importlib
import logging
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from worker.closedbus import ClosedBus

log = logging.getLogger(__name__)

STOP_ORDER = ("gateway", "hasher", "trainlog", "learner", "router")
#: seconds a child must have run for its death to count as a fresh failure (its pause back to
#: a quarter second): a child in a crash loop dies within seconds of its start, and one that
#: ran a while (a router killed twice in a minute) should not wait longer each time
FRESH_AFTER_S = 10.0


def _die_with_parent() -> None:  # runs in the child, between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class ForkedChild:
    """A child forked by :class:`Preloaded`, waited for and signalled as a
    :class:`subprocess.Popen` is (the part of its interface the supervisor uses)."""

    def __init__(self, pid: int, argv: list[str]):
        self.pid, self.args = pid, argv
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if timeout is None:
            if self.returncode is None:
                self.returncode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
            return self.returncode
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Preloaded:
    """Children started by forking this process once it has imported ``preload``: those
    whose argv is ``python -m {module} ARGS`` run ``entry(ARGS)`` (an int, the exit status) in
    the fork, with the command line (``ps``, ``/proc/PID/cmdline``) and the fresh logging and
    signal handlers of the process that argv starts. Other children are started as programs.

    Fork from one thread only (``stacklsh up``'s supervisor has one): a lock another thread
    held at the fork stays held in the child. Linux only (:meth:`takes`)."""

    def __init__(self, entry: Callable[[list[str]], int], module: str, preload: Sequence[str] = ()):
        self.entry = entry
        self.prefix = [sys.executable, "-m", module]
        self.preload = tuple(preload)
        self._loaded = False

    def takes(self, argv: list[str]) -> bool:
        return sys.platform.startswith("linux") and argv[:3] == self.prefix

    def load(self) -> None:
        """Import the modules the children need (once): every child forked after shares them."""
        if not self._loaded:
            # BLAS runs in the calling thread in every child (worker.runtime.share_cores): its
            # pool is not started here, so the fork copies no thread of it
            os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
            for name in self.preload:
                importlib.import_module(name)
            self._loaded = True

    def start(self, argv: list[str]) -> ForkedChild:
        self.load()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _run_forked(self.entry, argv)  # never returns
        return ForkedChild(pid, argv)


def _run_forked(entry: Callable[[list[str]], int], argv: list[str]) -> None:
    """The forked child: as the program ``argv`` starts, then ``entry`` on its arguments;
    it leaves by ``os._exit``, never back into the supervisor's stack."""
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        _die_with_parent()
        for handler in logging.root.handlers[:]:  # the child sets up its own (worker.runtime.setup_logging)
            logging.root.removeHandler(handler)
        try:
            import setproctitle
        except ImportError:  # a dependency of the package; without it the child shows the supervisor's command line
            pass
        else:
            setproctitle.setproctitle(shlex.join(argv))
        sys.argv = [argv[2], *argv[3:]]
        code = entry(argv[3:])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
    except BaseException:  # noqa: BLE001 - whatever it is, the child ends here
        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code if isinstance(code, int) else 1)


@dataclass
class Child:
    name: str
    role: str
    argv: list[str]
    process: subprocess.Popen | ForkedChild | None = None
    restarts: int = 0
    next_start: float = 0.0
    started: float = field(default=0.0)


#: a code shard's state file (worker.learner): ``shard-{i}-of-{n}.part``
_SHARD_STATE = re.compile(r"shard-(\d+)-of-(\d+)\.part")


def shards_of_state(state_dir) -> int | None:
    """The shard count of the code learners whose state files ``state_dir`` holds (the
    largest, if several), None for none: a fleet started again on its state keeps the shards
    that learned it, whatever the default, since a shard resumes only from its own file."""
    directory = Path(state_dir)
    if not directory.is_dir():
        return None
    counts = [int(m[2]) for p in directory.iterdir() if (m := _SHARD_STATE.fullmatch(p.name))]
    return max(counts) if counts else None


def connect_endpoint(listen: str) -> str:
    """Where the fleet connects for a router listening on ``listen`` (0.0.0.0 -> loopback)."""
    proto, _, rest = listen.partition("/")
    host, _, port = rest.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def fleet(
    listen: str, http: str, prefix: str, state_dir: str, model: str | None, shards: int, hashers: int,
    extra_hasher: list[str] | None = None, metrics_base: int = 0, extra_gateway: list[str] | None = None,
    metrics_host: str | None = None, bus: ClosedBus | None = None, classes: str | None = None,
) -> list[Child]:
    """The children of ``stacklsh up``; worker k serves its metrics on ``metrics_host`` (default:
    the host of ``http``) and port ``metrics_base + k`` (none when 0), the gateway on its HTTP
    port. With ``bus`` (a closed bus's files) the router takes its config and every client the
    config of its role."""
    host, _, port = http.rpartition(":")
    host = host or "127.0.0.1"
    ports = iter(range(metrics_base, metrics_base + shards + hashers + 2)) if metrics_base else None

    def metrics():
        return ["--metrics-port", str(next(ports)), "--metrics-host", metrics_host or host] if ports else []

    def common(role):
        return ["--connect", connect, "--prefix", prefix, *(["--zenoh-config", str(bus.client(role))] if bus else [])]

    exe = [sys.executable, "-m", "cli.main"]
    connect = connect_endpoint(listen)
    boot = ["--bootstrap", model] if model else []
    children = [Child("router", "router", [*exe, "router", "--listen", listen, *(["--config", str(bus.router)] if bus else [])])]
    for i in range(shards):
        children.append(Child(f"learner-{i}", "learner", [*exe, "learner", *common("learner"), "--shard", f"{i}/{shards}", "--state-dir", state_dir, *boot, *metrics()]))
    children.append(Child("learner-context", "learner", [*exe, "learner", *common("context"), "--role", "context", "--state-dir", state_dir, *boot, *metrics()]))
    log_args = ["--db", str(Path(state_dir) / "trainlog.sqlite"), "--shards", str(shards), *(["--classes", classes] if classes else [])]
    children.append(Child("trainlog", "trainlog", [*exe, "trainlog", *common("trainlog"), *log_args, *metrics()]))
    for i in range(hashers):
        children.append(Child(f"hasher-{i}", "hasher", [*exe, "hasher", *common("hasher"), "--member", f"{i}/{hashers}", *(extra_hasher or []), *metrics()]))
    children.append(Child("gateway", "gateway", [*exe, "gateway", *common("gateway"), "--http", f"{host}:{port}", *(extra_gateway or [])]))
    return children


#: the hosts that listen on every interface
_ANY_HOST = frozenset({"0.0.0.0", "::", ""})


def _flag(argv: Sequence[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv[:-1] else None


def listening_addresses(children: Sequence[Child]) -> list[tuple[str, str, str, int]]:
    """The TCP addresses the ``children`` of :func:`fleet` will listen on, read from their
    command lines: ``(child, flag, host, port)`` for the router's ``--listen`` (a tcp or tls
    endpoint), each ``--metrics-port`` on its ``--metrics-host`` and the gateway's ``--http``.

    >>> [a[1:] for a in listening_addresses(fleet("tcp/0.0.0.0:7447", "127.0.0.1:8000", "p", "s", None, 1, 1))]
    [('--listen', '0.0.0.0', 7447), ('--http', '127.0.0.1', 8000)]
    """
    found = []
    for child in children:
        listen, http, metrics = _flag(child.argv, "--listen"), _flag(child.argv, "--http"), _flag(child.argv, "--metrics-port")
        if listen is not None:
            proto, _, rest = listen.partition("/")
            host, _, port = re.split(r"[#?]", rest, maxsplit=1)[0].rpartition(":")
            if proto in ("tcp", "tls") and port.isdigit():
                found.append((child.name, "--listen", host.strip("[]"), int(port)))
        if metrics is not None:
            found.append((child.name, "--metrics-port", _flag(child.argv, "--metrics-host") or "127.0.0.1", int(metrics)))
        if http is not None:
            host, _, port = http.rpartition(":")
            found.append((child.name, "--http", host.strip("[]") or "127.0.0.1", int(port)))
    return found


def addresses_taken(children: Sequence[Child]) -> list[str]:
    """What stops a child of ``children`` from listening where it is told to, one line each
    (none when every address is free): a port another process listens on, an address this
    host does not have. Each is bound for a moment, as the child will (``SO_REUSEADDR``: a
    port left in TIME_WAIT by a fleet just stopped is free)."""
    import socket

    problems, given = [], {}
    for name, flag, host, port in listening_addresses(children):
        # one port on two hosts of this machine clashes when either is every interface
        clash = next((who for (h, p), who in given.items() if p == port and (h == host or _ANY_HOST & {h, host})), None)
        if clash is not None:
            problems.append(f"{name}'s {flag} {host}:{port} is also {clash}")
            continue
        given[host, port] = f"{name}'s {flag}"
        try:
            family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
            with socket.socket(family, socket.SOCK_STREAM) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind((host, port))
        except OSError as exc:  # socket.gaierror too
            why = "is in use by another process" if getattr(exc, "errno", None) == errno.EADDRINUSE else f"cannot be listened on ({exc.strerror or exc})"
            problems.append(f"{name}'s {flag} {host}:{port} {why}")
    return problems


class Supervisor:
    def __init__(self, children: list[Child], *, grace_s: float = 10.0, preloaded: Preloaded | None = None):
        self.children = children
        self.grace_s = grace_s
        self.preloaded = preloaded
        self.stopping = threading.Event()

    def _start(self, child: Child) -> None:
        if self.preloaded is not None and self.preloaded.takes(child.argv):
            child.process = self.preloaded.start(child.argv)
        else:
            child.process = subprocess.Popen(child.argv, preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)  # noqa: PLW1509 (one thread)
        child.started = time.monotonic()
        log.info("started %s (pid %d)", child.name, child.process.pid)

    def start(self) -> None:
        for child in self.children:
            self._start(child)
            if child.role == "router":
                time.sleep(0.5)  # the clients connect at open(): let the router listen first

    def poll(self) -> None:
        """Restart children that died (each after its pause)."""
        if self.stopping.is_set():
            return
        now = time.monotonic()
        for child in self.children:
            p = child.process
            if p is not None and p.poll() is None:
                continue
            if p is not None:
                if now - child.started > FRESH_AFTER_S:
                    child.restarts = 0  # it ran a good while: a fresh failure
                # a quarter of a second first (a Ctrl-C reaches the children first and the
                # supervisor a moment later, within it), doubling while it keeps dying
                delay = min(0.25 * 2.0 ** child.restarts, 30.0)
                log.warning("%s exited with %s; restarting in %.2f s", child.name, p.returncode, delay)
                child.process, child.next_start = None, now + delay
                child.restarts += 1
            elif now >= child.next_start:
                self._start(child)

    def stop(self) -> None:
        self.stopping.set()
        for role in STOP_ORDER:
            group = [c for c in self.children if c.role == role and c.process and c.process.poll() is None]
            for c in group:
                c.process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + self.grace_s
            for c in group:
                try:
                    c.process.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop in %.0f s: killing it", c.name, self.grace_s)
                    c.process.kill()
                    c.process.wait()


def run(children: list[Child], stop: threading.Event, poll_s: float = 0.1, preloaded: Preloaded | None = None) -> int:
    """Start the children and restart those that die until ``stop`` is set; then stop them all.
    ``preloaded``: the children it takes are forked from this process (:class:`Preloaded`).

    One thread does it all, so a signal never meets a restart half done."""
    sup = Supervisor(children, preloaded=preloaded)
    try:
        sup.start()
        while not stop.wait(poll_s):
            sup.poll()
    finally:
        sup.stop()
    log.info("fleet stopped")
    return 0
