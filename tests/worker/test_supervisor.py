"""``stacklsh up``'s supervisor (worker.supervisor), without starting a fleet: its children here
are small ``python -c`` programs that write what happens to them to a file (their start, the
SIGTERM they get), so what the supervisor does is seen from the children's side."""

import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from bench.rigs import alive, wait_until
from worker import supervisor
from worker.bus import Keys
from worker.shard import CodeShardWorker
from worker.supervisor import STOP_ORDER, Child, Preloaded, Supervisor, shards_of_state

#: a child that notes its start (the system's monotonic clock, the same in every process) and exits 3
STARTS_AND_EXITS = "import sys, time\nwith open(sys.argv[1], 'a') as f: f.write(f'{time.monotonic()}\\n')\nsys.exit(3)"
#: a child that notes, in the file of its first argument, that it is ready (with its pid) and
#: the SIGTERM it gets, with the children still alive then (from the pids the file holds); it
#: then exits, unless its third argument is "stubborn"
TERM_AWARE = """import os, signal, sys
path, name, stubborn = sys.argv[1], sys.argv[2], sys.argv[3] == "stubborn"
def note(*words):
    with open(path, "a") as f:
        f.write(" ".join(words) + "\\n")
def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
def on_term(*_):
    with open(path) as f:
        ready = [line.split()[1:] for line in f if line.startswith("ready ")]
    note("term", name, ",".join(other for other, pid in ready if other != name and alive(int(pid))) or "-")
    if not stubborn:
        sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
note("ready", name, str(os.getpid()))
while True:
    signal.pause()
"""
#: a child that exits at once, and one that stays up until it is killed
EXITS = [sys.executable, "-c", "raise SystemExit(1)"]
STAYS = [sys.executable, "-c", "import signal\nwhile True: signal.pause()"]


def lines(path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


@pytest.fixture
def clock(monkeypatch):
    """The supervisor's clock, moved by hand: ``clock.now`` is its ``time.monotonic()``."""
    fake = SimpleNamespace(now=1000.0)
    fake.monotonic = lambda: fake.now
    fake.sleep = lambda s: setattr(fake, "now", fake.now + s)
    monkeypatch.setattr(supervisor, "time", fake)
    return fake


def _died(sup: Supervisor, child: Child) -> None:
    """Let the child's process end (it exits, or has been killed) and the supervisor see it."""
    child.process.wait(timeout=20)
    sup.poll()
    assert child.process is None  # not started again at once


def _restart_delay(sup: Supervisor, child: Child, clock, most: float = 60.0) -> float:
    """The delay after which the supervisor starts the dead ``child`` again, found by moving
    the clock on in steps of 1/8 s after the poll that saw it die: it is not started before."""
    died_at = clock.now
    while child.process is None:
        assert clock.now - died_at <= most, "not started again"
        clock.now += 0.125
        sup.poll()
    return clock.now - died_at


def test_a_child_that_exits_is_started_again_after_growing_pauses(tmp_path):
    starts = tmp_path / "starts"
    stop = threading.Event()
    child = Child("hasher-0", "hasher", [sys.executable, "-c", STARTS_AND_EXITS, str(starts)])
    runner = threading.Thread(target=supervisor.run, args=([child], stop, 0.02))
    runner.start()
    try:
        wait_until(lambda: len(lines(starts)) >= 3, "the child to be started three times")
    finally:
        stop.set()
        runner.join(30)
    assert not runner.is_alive()
    at = [float(line) for line in lines(starts)]
    # a quarter of a second before the first restart, half a second before the second (at least)
    assert at[1] - at[0] >= 0.25 and at[2] - at[1] >= 0.5, at


def test_a_child_that_keeps_dying_waits_twice_as_long_each_time_up_to_30_s(clock):
    child = Child("learner-0", "learner", EXITS)
    sup = Supervisor([child])
    sup.start()
    delays = []
    for _ in range(9):
        _died(sup, child)
        delays.append(_restart_delay(sup, child, clock))
    assert delays == [0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 30.0, 30.0]
    sup.stop()


def test_the_pause_starts_again_from_a_quarter_second_once_a_child_stayed_up_ten_seconds(clock):
    child = Child("gateway", "gateway", EXITS)
    sup = Supervisor([child])
    sup.start()
    delays = []
    for _ in range(3):  # 0.25, 0.5, 1 s: the next is 2 s
        _died(sup, child)
        delays.append(_restart_delay(sup, child, clock))
    child.argv = STAYS  # from its next start the child stays up until it is killed
    _died(sup, child)
    delays.append(_restart_delay(sup, child, clock))
    clock.now += 5.0  # up 5 s: a failure like the last ones
    child.process.kill()
    _died(sup, child)
    delays.append(_restart_delay(sup, child, clock))
    clock.now += 11.0  # up over FRESH_AFTER_S: a fresh failure
    child.process.kill()
    _died(sup, child)
    delays.append(_restart_delay(sup, child, clock))
    assert delays == [0.25, 0.5, 1.0, 2.0, 4.0, 0.25]
    sup.stop()


def _term_aware_fleet(notes, stubborn: str | None = None) -> list[Child]:
    """One child of each role (two learners), in the order ``stacklsh up`` starts them."""
    names = [("router", "router"), ("learner-0", "learner"), ("learner-context", "learner"), ("trainlog", "trainlog"),
             ("hasher-0", "hasher"), ("hasher-1", "hasher"), ("gateway", "gateway")]
    return [Child(name, role, [sys.executable, "-c", TERM_AWARE, str(notes), name, "stubborn" if name == stubborn else "-"]) for name, role in names]


def _role_of(name: str) -> str:
    return name.split("-")[0]


def _terms(notes) -> list[tuple[str, set[str]]]:
    """The SIGTERMs the children got, in order: who, and which other children were alive then."""
    return [(name, set(others.split(",")) - {"-"}) for word, name, others in map(str.split, lines(notes)) if word == "term"]


def _assert_stopped_role_by_role(terms) -> None:
    """Each child was told to stop only once every child of the roles before its own (in
    STOP_ORDER: gateway, hashers, training log, learners, router) had stopped."""
    for name, others in terms:
        earlier = {o for o in others if STOP_ORDER.index(_role_of(o)) < STOP_ORDER.index(_role_of(name))}
        assert not earlier, f"{name} was told to stop while {earlier} still ran"
    order = [STOP_ORDER.index(_role_of(name)) for name, _ in terms]
    assert order == sorted(order)


#: ``stacklsh up``'s own loop (worker.runtime.stop_on_signals and supervisor.run) in a process
#: of its own, logging as ``up`` does; with ``preload``, the children whose argv is
#: ``python -m snippet CODE ARGS`` are forked from it and run CODE with ARGS as their argv
UP = """import json, logging, sys
from worker import supervisor
from worker.runtime import setup_logging, stop_on_signals
def run_snippet(args):
    sys.argv = ["-c", *args[1:]]
    exec(args[0], {"__name__": "__main__"})
    return 0
setup_logging("up")
children = [supervisor.Child(n, r, a) for n, r, a in json.loads(sys.argv[1])]
preloaded = supervisor.Preloaded(run_snippet, "snippet", ["json"]) if sys.argv[2] == "preload" else None
with stop_on_signals() as stop:
    sys.exit(supervisor.run(children, stop, 0.05, preloaded=preloaded))
"""


def _program(code: str, *args: str, preload: bool) -> list[str]:
    """The argv of a child running ``code`` with ``args``: forked by UP's Preloaded, or a program."""
    return [sys.executable, "-m", "snippet", code, *args] if preload else [sys.executable, "-c", code, *args]


def _up(children: list[Child], preload: bool) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", UP, json.dumps([(c.name, c.role, c.argv) for c in children]), "preload" if preload else "exec"],
                            cwd=Path(supervisor.__file__).parents[1])


def _term_aware_children(notes, preload: bool) -> list[Child]:
    return [Child(c.name, c.role, _program(TERM_AWARE, *c.argv[3:], preload=preload)) for c in _term_aware_fleet(notes)]


def _ready(notes) -> dict[str, int]:
    """The pid of each child that said it was ready, by name (the last one's)."""
    return {name: int(pid) for word, name, pid in map(str.split, lines(notes)) if word == "ready"}


@pytest.mark.parametrize("preload", [False, True], ids=["programs", "preloaded"])
def test_sigterm_stops_every_child_gateway_first_and_router_last(tmp_path, preload):
    notes = tmp_path / "notes"
    children = _term_aware_children(notes, preload)
    up = _up(children, preload)
    try:
        wait_until(lambda: len(_ready(notes)) == len(children), "every child to be ready", timeout=30)
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) == 0
    finally:
        if up.poll() is None:
            up.kill()
    terms = _terms(notes)
    assert sorted(name for name, _ in terms) == sorted(c.name for c in children)  # each one SIGTERM, once
    _assert_stopped_role_by_role(terms)
    assert terms[-1] == ("router", set())  # last, alone


@pytest.mark.parametrize("preload", [False, True], ids=["programs", "preloaded"])
def test_every_child_gets_sigterm_when_the_supervisor_is_killed(tmp_path, preload):
    notes = tmp_path / "notes"
    children = _term_aware_children(notes, preload)[:3]
    up = _up(children, preload)
    try:
        pids = wait_until(lambda: len(_ready(notes)) == len(children) and _ready(notes), "every child to be ready", timeout=30)
        up.kill()
        up.wait(timeout=10)
        wait_until(lambda: len(_terms(notes)) == len(children), "every child's SIGTERM")
        wait_until(lambda: not any(alive(pid) for pid in pids.values()), "every child to exit")
    finally:
        if up.poll() is None:
            up.kill()


#: a child that notes, as JSON, what it was started with, and waits to be killed
NOTES_ITS_START = """import json, logging, os, signal, sys
note = {"argv": sys.argv, "pid": os.getpid(), "ppid": os.getppid(), "root_handlers": len(logging.root.handlers),
        "sigint": signal.getsignal(signal.SIGINT) is signal.default_int_handler, "sigterm": signal.getsignal(signal.SIGTERM) == signal.SIG_DFL}
with open(sys.argv[1], "a") as f:
    f.write(json.dumps(note) + "\\n")
while True:
    signal.pause()
"""


def test_a_preloaded_child_is_a_fork_of_the_supervisor_started_as_its_program_would_be(tmp_path):
    notes = tmp_path / "notes"
    child = Child("hasher-0", "hasher", _program(NOTES_ITS_START, str(notes), "--member", "0/1", preload=True))
    up = _up([child], preload=True)
    try:
        first = wait_until(lambda: [json.loads(line) for line in lines(notes)], "the child's start", timeout=30)[0]
        assert first["ppid"] == up.pid  # forked by the supervisor, not a program it started
        assert first["argv"] == ["-c", str(notes), "--member", "0/1"]
        # the signal handlers and logging of a fresh interpreter, not the supervisor's
        assert first["sigint"] and first["sigterm"] and first["root_handlers"] == 0
        # ps and /proc show the command line the child stands for
        assert shlex.split(Path(f"/proc/{first['pid']}/cmdline").read_text().strip("\0")) == child.argv
        os.kill(first["pid"], signal.SIGKILL)  # and one that dies is forked again
        again = wait_until(lambda: len(lines(notes)) == 2 and json.loads(lines(notes)[1]), "the child's restart", timeout=30)
        assert again["ppid"] == up.pid and again["pid"] != first["pid"]
    finally:
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) == 0


def test_the_supervisor_forks_only_the_children_of_its_module(monkeypatch):
    preloaded = Preloaded(lambda args: 0, "cli.main")
    monkeypatch.setattr(supervisor.sys, "platform", "linux")
    assert preloaded.takes([sys.executable, "-m", "cli.main", "hasher"])
    assert not preloaded.takes([sys.executable, "-m", "other", "hasher"])
    assert not preloaded.takes(["/usr/bin/python3.9", "-m", "cli.main", "hasher"])  # another interpreter: its own program
    monkeypatch.setattr(supervisor.sys, "platform", "darwin")
    assert not preloaded.takes([sys.executable, "-m", "cli.main", "hasher"])  # no PR_SET_PDEATHSIG there


def test_a_child_that_ignores_sigterm_is_killed_after_the_grace_period_before_the_next_role_stops(tmp_path):
    assert Supervisor([]).grace_s == 10.0  # stacklsh up's
    notes = tmp_path / "notes"
    children = _term_aware_fleet(notes, stubborn="learner-0")
    sup = Supervisor(children, grace_s=1.0)
    sup.start()
    try:
        wait_until(lambda: sum(line.startswith("ready") for line in lines(notes)) == len(children), "every child to be ready")
    finally:
        sup.stop()
    by_name = {c.name: c.process.returncode for c in children}
    assert by_name.pop("learner-0") == -signal.SIGKILL
    assert set(by_name.values()) == {0}
    terms = _terms(notes)
    assert sorted(name for name, _ in terms) == sorted(c.name for c in children)
    # the router is told to stop only once the learner that ignored SIGTERM has been killed
    _assert_stopped_role_by_role(terms)
    assert terms[-1] == ("router", set())
    sup.poll()  # and a stopped supervisor starts nothing again
    assert all(c.process.poll() is not None for c in children)


def test_a_fleet_started_again_keeps_the_shard_count_of_its_learners_state_files(tmp_path):
    assert shards_of_state(tmp_path / "missing") is None
    assert shards_of_state(tmp_path) is None
    (tmp_path / "context.part").write_bytes(b"")
    (tmp_path / "trainlog.sqlite").write_bytes(b"")
    assert shards_of_state(tmp_path) is None  # the context learner's file is no shard's
    for i in range(2):
        (tmp_path / f"shard-{i}-of-2.part").write_bytes(b"")
    (tmp_path / ".shard-0-of-2.part.1a2b.tmp").write_bytes(b"")  # a write cut short
    assert shards_of_state(tmp_path) == 2


def test_the_state_file_pattern_is_the_learners_own(tmp_path):
    learner = CodeShardWorker(None, Keys("unit"), shard=3, shards=4, state_dir=tmp_path)
    learner.state_path.write_bytes(b"")
    assert shards_of_state(tmp_path) == 4


def test_up_refuses_an_address_in_use_before_it_starts_anything(tmp_path):
    import socket

    from worker.localfleet import free_port_range

    base = free_port_range(8)
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", base))
        holder.listen()
        started = time.monotonic()
        # a process of its own, bounded: were the check gone, the fleet would start and restart its gateway until killed
        done = subprocess.run([sys.executable, "-m", "cli.main", "up", "--listen", f"tcp/127.0.0.1:{base + 1}", "--http", f"127.0.0.1:{base}",
                               "--state-dir", str(tmp_path), "--metrics-base", "0", "--no-preload"],
                              capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 2, done.stderr
    assert f"gateway's --http 127.0.0.1:{base} is in use by another process" in done.stderr
    assert f"{base + 1}" not in done.stderr  # the router's port is free
    assert "started" not in done.stderr and not list(tmp_path.glob("*.sqlite"))  # nothing started
    assert time.monotonic() - started < 30


def test_the_fleets_addresses_are_read_from_its_command_lines_and_checked_together():
    from worker.localfleet import free_port_range

    base = free_port_range(8)
    children = supervisor.fleet(f"tcp/127.0.0.1:{base}#iface=lo", f"127.0.0.1:{base + 1}", "p", "state", None, 2, 1, metrics_base=base + 2)
    addresses = supervisor.listening_addresses(children)
    assert [(flag, port) for _, flag, _, port in addresses] == [
        ("--listen", base), *[("--metrics-port", base + 2 + k) for k in range(5)], ("--http", base + 1)]
    assert supervisor.addresses_taken(children) == []
    clash = supervisor.fleet(f"tcp/127.0.0.1:{base}", f"127.0.0.1:{base + 3}", "p", "state", None, 1, 1, metrics_base=base + 2)
    assert supervisor.addresses_taken(clash) == [f"gateway's --http 127.0.0.1:{base + 3} is also learner-context's --metrics-port"]
    assert "cannot be listened on" in supervisor.addresses_taken(supervisor.fleet("tcp/192.0.2.1:7447", f"127.0.0.1:{base + 1}", "p", "s", None, 1, 1))[0]
    every_interface = supervisor.fleet(f"tcp/0.0.0.0:{base + 1}", f"127.0.0.1:{base + 1}", "p", "state", None, 1, 1)
    assert supervisor.addresses_taken(every_interface) == [f"gateway's --http 127.0.0.1:{base + 1} is also router's --listen"]
