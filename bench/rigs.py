"""Rigs of the benchmarks and the tests: a training log or a model's parts on the bus in this
process, what the processes of a fleet are and use (from /proc), a wait for a condition, a
sensor sending scans to a fleet in a thread, and a ``stacklsh`` command run as a user runs it."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path


def wait_until(predicate, what: str, timeout: float = 10.0, poll_s: float = 0.02):
    """Poll ``predicate()`` until it returns something true, and return that; TimeoutError naming
    ``what`` after ``timeout`` s (a deadline for a condition, never a wait for a time)."""
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll_s)
    return value


class Scans:
    """A sensor named ``sensor`` sending ``points`` to a fleet as scans at ``hz`` (through
    ``client``, a :class:`~worker.client.FleetClient`) in a thread: :meth:`start`, then
    :meth:`stop` and :meth:`answers`, what came back for each scan sent."""

    def __init__(self, client, points, hz: float, *, sensor: str):
        self.client, self.points, self.period, self.sensor = client, points, 1.0 / hz, sensor
        self.sent = 0
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Scans:
        self.thread.start()
        return self

    def stop(self) -> None:
        self.stopping.set()
        self.thread.join()

    def _run(self):
        while not self.stopping.is_set():
            started = time.monotonic()
            self.client.scan(self.sensor, self.sent, self.points, sensor=self.sensor)
            self.sent += 1
            self.stopping.wait(max(0.0, self.period - (time.monotonic() - started)))

    def answers(self) -> dict:
        """How many scans came back with each status (``no_answer``: none within 10 s)."""
        statuses: dict[str, int] = {}
        for seq in range(self.sent):
            got = self.client.labels(self.sensor, seq, timeout=10)
            status = got[0]["status"] if got is not None else "no_answer"
            statuses[status] = statuses.get(status, 0) + 1
        return statuses


#: A process that runs its arguments as a command and writes that child's peak resident memory
#: (kilobytes) to the file named first. A child's ru_maxrss counts the memory of the process
#: it was forked from, up to its exec: started from this small one, a command's peak is its own,
#: not a benchmark's that holds clouds.
_PEAK_OF_CHILD = ("import resource, subprocess, sys; rc = subprocess.call(sys.argv[2:]); "
                  "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)); sys.exit(rc)")


def run_stacklsh(command: list[str], log: list) -> tuple[str, float, int]:
    """Run a stacklsh command (``python -m cli.main ...``) in a process of its own, echoing it
    and its output; its stdout, wall seconds and peak resident memory (bytes, the kernel's
    ru_maxrss of that process, started from a small one: :data:`_PEAK_OF_CHILD`). The
    command, its times and output are appended to ``log``; RuntimeError when it fails."""
    import tempfile

    line = "stacklsh " + " ".join(command)
    print(f"$ {line}", flush=True)
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err, tempfile.NamedTemporaryFile("r") as peak_file:
        t0 = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-c", _PEAK_OF_CHILD, peak_file.name, sys.executable, "-m", "cli.main", *command],
                                 stdout=out, stderr=err, cwd=Path(__file__).resolve().parents[1])
        child.wait()
        seconds = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
        peak = int(peak_file.read() or 0) * 1024  # kilobytes on Linux
    log.append({"command": line, "seconds": round(seconds, 1), "peak_rss_bytes": peak, "stdout": stdout, "stderr": stderr[-4000:]})
    print(stdout, end="", flush=True)
    if stderr.strip():
        print(stderr.strip(), file=sys.stderr, flush=True)
    if child.returncode != 0:
        raise RuntimeError(f"{line} exited with {child.returncode}")
    return stdout, seconds, peak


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
    if len(words) == 1:  # a child forked by `stacklsh up` (worker.supervisor.Preloaded): its argv as one line
        words = shlex.split(words[0])
    role = words[words.index("cli.main") + 1] if "cli.main" in words[:-1] else Path(words[0]).name if words else "?"
    if role == "learner" and "--role" in words[:-1]:
        role = f"learner-{words[words.index('--role') + 1]}"
    return role


def cpu_seconds(pid: int) -> float | None:
    """CPU seconds (user + system) used so far by process ``pid`` (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_seconds_by_role(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) used so far by the descendants of ``pid``, summed by
    :func:`role_of`."""
    out: dict[str, float] = {}
    for child in child_pids(pid):
        used = cpu_seconds(child)
        if used is not None:
            role = role_of(child)
            out[role] = out.get(role, 0.0) + used
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z")


@contextmanager
def _in_thread(loop):
    """``loop(stop)`` in a daemon thread while the block runs; then ``stop`` set and the thread joined."""
    import threading

    stop = threading.Event()
    thread = threading.Thread(target=loop, args=(stop,), daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@contextmanager
def serving_log(endpoint: str, prefix: str, db, *, shards: int = 1, n_classes: int | None = None):
    """A training log (:class:`worker.trainlog.LogWorker`, in a thread) on the bus while the
    block runs, its entries in the SQLite file ``db``; yields the worker."""
    from worker.bus import Keys, open_session
    from worker.trainlog import LogWorker, TrainingLog, learner_idents

    store = TrainingLog(db)
    try:
        with open_session(endpoint) as session:
            worker = LogWorker(session, Keys(prefix), store, learners=learner_idents(shards), n_classes=n_classes)
            worker.start()
            try:
                with _in_thread(worker.serve):
                    yield worker
            finally:
                worker.close()
    finally:
        store.close()


@contextmanager
def serving_context_learner(endpoint: str, prefix: str, model, state_dir):
    """A context learner (:class:`worker.context.ContextWorker`, in a thread) that took
    ``model``'s final classifier, on the bus while the block runs: it answers for the class
    table (``classes/change``) and changes it, its state in ``state_dir``."""
    from worker.bus import Keys, open_session
    from worker.context import ContextWorker

    with open_session(endpoint) as session:
        worker = ContextWorker(session, Keys(prefix), state_dir=Path(state_dir))
        worker.adopt_model(model)
        with _in_thread(worker.run):
            yield worker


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
