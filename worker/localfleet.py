"""A fleet on this host for a script: ``stacklsh up`` in a child process, on loopback ports,
and a :class:`~worker.client.FleetClient` connected to it (the demo, the benchmarks and the
bus tests run it)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from worker.client import FleetClient
from worker.client import strips as strips_of  # teach's argument is named strips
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


class Fleet:
    def __init__(self, process, client, log_path, bus: ClosedBus | None = None):
        self.process, self.client, self.log_path = process, client, log_path
        self.bus = bus  # the closed bus's files (credentials, configs per role), or None on an open bus

    def log(self) -> str:
        """The end of the fleet's output (its processes' logs)."""
        return self.log_path.read_text(errors="replace")[-6000:]

    def teach(self, points, labels, *, passes: int, strips: int, frame: str = "strip", log=print) -> dict:
        """Send a labelled cloud to the fleet ``passes`` times as ``strips`` strips along x (each
        with a margin of geometry-only points, :func:`worker.client.strips`), each strip once the
        last is learned, then wait until the fleet's model is stacked and has every part learned
        from them. Returns the seconds it took, the labelled points and the clouds sent."""
        c = self.client
        pieces = list(strips_of(points, labels, strips))
        before = c.model_info().get("points_learned", 0)  # a fleet that has learned already: what this stream adds
        learned, started = 0, time.perf_counter()
        for p in range(passes):
            for i, (strip_points, strip_labels) in enumerate(pieces):
                c.train(f"{frame}-{i}", p * len(pieces) + i, strip_points, strip_labels)
                learned += int((strip_labels != 255).sum())
                c.wait_for(lambda n=before + learned: c.model_info()["points_learned"] >= n, 600, f"{before + learned} points learned\n{self.log()}")
            info = c.model_info()
            log(f"pass {p + 1}: {info['points_learned']:,} points learned, model version {info['version']}, {time.perf_counter() - started:.0f} s")
        seconds = time.perf_counter() - started
        # the context rows of the last strip, and the last parts, land after its code rows
        c.wait_for(lambda: c.model_info()["stacked"], 60, f"the stacker\n{self.log()}")
        c.wait_caught_up()
        return {"seconds": seconds, "points_streamed": learned, "clouds": passes * len(pieces)}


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
        # a session of its own: the fleet's processes are its group, killed together if need be
        process = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, cwd=tree, start_new_session=True)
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
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
