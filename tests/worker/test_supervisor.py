"""``stacklsh up``'s supervisor (worker.supervisor), without starting a fleet: its children here
are small ``python -c`` programs that write what happens to them to a file (their start, the
SIGTERM they get), so what the supervisor does is seen from the children's side."""

import signal
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest

from bench.rigs import wait_until
from worker import supervisor
from worker.bus import Keys
from worker.shard import CodeShardWorker
from worker.supervisor import STOP_ORDER, Child, Supervisor, shards_of_state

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


def test_sigterm_stops_every_child_gateway_first_and_router_last(tmp_path):
    """``stacklsh up``'s own loop (worker.runtime.stop_on_signals and supervisor.run) in a
    process of its own, stopped by SIGTERM."""
    notes = tmp_path / "notes"
    children = _term_aware_fleet(notes)
    program = ("import sys\nfrom worker import supervisor\nfrom worker.runtime import stop_on_signals\n"
               f"children = [supervisor.Child(n, r, a) for n, r, a in {[(c.name, c.role, c.argv) for c in children]!r}]\n"
               "with stop_on_signals() as stop:\n    sys.exit(supervisor.run(children, stop, 0.05))")
    up = subprocess.Popen([sys.executable, "-c", program], cwd=Path(supervisor.__file__).parents[1])
    try:
        wait_until(lambda: sum(line.startswith("ready") for line in lines(notes)) == len(children), "every child to be ready")
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) == 0
    finally:
        if up.poll() is None:
            up.kill()
    terms = _terms(notes)
    assert sorted(name for name, _ in terms) == sorted(c.name for c in children)  # each one SIGTERM, once
    _assert_stopped_role_by_role(terms)
    assert terms[-1] == ("router", set())  # last, alone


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
