"""A local fleet (`stacklsh up` in a child process: a Zenoh router and every worker) on
loopback ports, for the benchmarks, the online-versus-batch run and the tests."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from trainer.client import FleetClient
from worker.closedbus import ClosedBus


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_range(n: int) -> int:
    """A base port with ``n`` free ports from it."""
    for _ in range(100):
        base = free_port()
        if base + n >= 65535:
            continue
        socks = []
        try:
            for p in range(base, base + n):
                s = socket.socket()
                s.bind(("127.0.0.1", p))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


def child_pids(pid: int) -> set[int]:
    """Every descendant of ``pid`` (from /proc)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def rss_bytes(pid: int) -> int:
    """The resident memory of process ``pid`` (VmRSS of /proc/<pid>/status; 0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def role_of(pid: int) -> str:
    """The role of a fleet process: the word after ``cli.main`` on its command line
    (``router``, ``hasher``, ``trainlog``, ...; ``learner-context`` for the context learner),
    else its program's name ("?" once it is gone)."""
    try:
        words = [a.decode(errors="replace") for a in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0") if a]
    except OSError:
        return "?"
    role = words[words.index("cli.main") + 1] if "cli.main" in words[:-1] else Path(words[0]).name if words else "?"
    if role == "learner" and "--role" in words[:-1]:
        role = f"learner-{words[words.index('--role') + 1]}"
    return role


def cpu_seconds_by_role(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) used so far by the descendants of ``pid``, summed by
    :func:`role_of`."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for child in child_pids(pid):
        try:
            fields = Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        role = role_of(child)
        out[role] = out.get(role, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z")


class Fleet:
    def __init__(self, process, client, log_path, bus: ClosedBus | None = None):
        self.process, self.client, self.log_path = process, client, log_path
        self.bus = bus  # the closed bus's files (credentials, configs per role), or None on an open bus

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-6000:]


@contextmanager
def running_fleet(tmp: Path, prefix: str, *, features: str | None = "paper", bits: int | None = 4, model: str | None = None, env=None, timeout: float = 60, ports: tuple[int, int] | None = None, hashers: int = 1, metrics_base: int = 0,
                  closed_bus: bool = False, shards: int | None = None, tree: Path | None = None):
    """Start ``stacklsh up`` with its state under ``tmp``; yields a :class:`Fleet` whose client is
    connected (with ``closed_bus``, as the client role of ``stacklsh up --closed-bus``); SIGTERM
    (then SIGKILL for what is left) at the end. ``tree``, a checkout of this repository (by
    default the working directory's): the code every process of the fleet runs, started there
    so that its packages come first on their path."""
    port, http = ports or (free_port(), free_port())
    log_path = tmp / f"{prefix}.log"
    state = tmp / f"{prefix}-state"
    argv = [
        sys.executable, "-m", "cli.main", "up", "--listen", f"tcp/127.0.0.1:{port}", "--http", f"127.0.0.1:{http}",
        "--prefix", prefix, "--state-dir", str(state),
    ]
    argv += ["--features", features] if features else []
    argv += ["--bits", str(bits)] if bits is not None else []
    argv += ["--model", str(model)] if model else []
    argv += ["--shards", str(shards)] if shards is not None else []
    argv += ["--hashers", str(hashers), "--metrics-base", str(metrics_base)]
    argv += ["--closed-bus"] if closed_bus else []
    bus = ClosedBus(state / "bus") if closed_bus else None
    config = bus.client("client") if bus else None
    with open(log_path, "wb") as log:
        process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, cwd=tree)
    client = None
    try:
        deadline = time.monotonic() + timeout
        while True:  # the router listens half a second after start; the gateway a few seconds later
            try:
                if config is None or config.exists():  # `up` writes it as it starts
                    client = FleetClient(f"tcp/127.0.0.1:{port}", prefix, f"127.0.0.1:{http}", zenoh_config=config and str(config)).__enter__()
                    if client.get("/healthz", timeout=2)[0] == 200:
                        break
            except (ConnectionError, OSError):
                pass
            if client is not None:
                client.__exit__(None, None, None)
                client = None
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(f"the fleet did not come up:\n{log_path.read_text(errors='replace')[-4000:]}")
            time.sleep(0.5)
        yield Fleet(process, client, log_path, bus)
    finally:
        if client is not None:
            client.__exit__(None, None, None)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                for pid in child_pids(process.pid):
                    os.kill(pid, signal.SIGKILL)
                process.kill()
                process.wait()


@contextmanager
def serving_log(endpoint: str, prefix: str, db, *, shards: int = 1, n_classes: int | None = None):
    """A training log (:class:`worker.trainlog.LogWorker`, in a thread) on the bus while the
    block runs, its entries in the SQLite file ``db``; yields the worker."""
    import threading

    from worker.bus import Keys, open_session
    from worker.trainlog import LogWorker, TrainingLog, learner_idents

    store = TrainingLog(db)
    stop = threading.Event()
    try:
        with open_session(endpoint) as session:
            worker = LogWorker(session, Keys(prefix), store, learners=learner_idents(shards), n_classes=n_classes)
            worker.start()
            thread = threading.Thread(target=worker.serve, args=(stop,), daemon=True)
            thread.start()
            try:
                yield worker
            finally:
                stop.set()
                thread.join()
                worker.close()
    finally:
        store.close()


@contextmanager
def serving_model(endpoint: str, prefix: str, model):
    """A model's parts (encoding, one shard, context) on the bus while the block runs, as a
    fleet's learners hold them: put once, and answered to the queries of late joiners."""
    from stacklsh.parts import pack_part
    from worker.bus import BLOCK, Keys, open_session

    keys = Keys(prefix)
    parts = {keys.model(name): pack_part(part) for name, part in (
        ("encoding", model.encoding().to_doc()), ("shard/0", model.code_learners(0, 1).part()), ("context", model.context_learner().part()))}
    with open_session(endpoint) as session:
        queryables = [session.declare_queryable(key, lambda query, key=key, data=data: query.reply(key, data)) for key, data in parts.items()]
        for key, data in parts.items():
            session.put(key, data, congestion_control=BLOCK)
        try:
            yield
        finally:
            for q in queryables:
                q.undeclare()
