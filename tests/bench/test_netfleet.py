"""bench/netfleet.py's hosts: why they cannot be made, and (as root) a triangle whose links
carry TCP, cut and restored, and that leaves nothing behind."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bench import netfleet
from bench.netfleet import ROOT, Hosts, HostsUnavailable, unavailable

REASON = unavailable()


def test_without_root_or_iproute2_hosts_say_why(monkeypatch):
    monkeypatch.setattr(netfleet.os, "geteuid", lambda: 1000)
    assert unavailable() == "making network namespaces needs root"
    with pytest.raises(HostsUnavailable, match="needs root"):
        Hosts(["a", "b"])
    monkeypatch.setattr(netfleet.os, "geteuid", lambda: 0)
    monkeypatch.setattr(netfleet.shutil, "which", lambda name: None)
    assert unavailable() == "iproute2's ip is not on PATH"


def namespaces() -> set[str]:
    return {line.split()[0] for line in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout.splitlines() if line}


def links() -> set[str]:
    return {line.split()[0] for line in subprocess.run(["ip", "-br", "link"], capture_output=True, text=True, check=True).stdout.splitlines() if line}


SERVE = "import socket, sys\ns = socket.create_server((sys.argv[1], 9000)); print('ready', flush=True)\nwhile True: s.accept()[0].close()"
CONNECT = "import socket, sys; socket.create_connection((sys.argv[1], 9000), timeout=1).close()"


@pytest.mark.skipif(REASON is not None, reason=REASON or "")
def test_a_triangle_carries_tcp_until_cut_and_leaves_nothing_behind():
    with Hosts(["a", "b", "c"], root="c") as hosts:
        # its own, named after its tag (another test's hosts may come and go meanwhile)
        assert len({n for n in namespaces() if hosts.tag in n}) == 3
        assert len({n for n in links() if hosts.tag in n}) == 1  # the root's end of the pair into c
        assert sorted(hosts.neighbours("a")) == ["b", "c"] and sorted(hosts.neighbours("c")) == ["a", "b", ROOT]
        server = hosts.popen("a", [sys.executable, "-c", SERVE, hosts.address("a", "c")], stdout=subprocess.PIPE, text=True)
        assert server.stdout.readline().strip() == "ready"

        def reaches(host: str, where: str) -> bool:
            return hosts.run(host, [sys.executable, "-c", CONNECT, hosts.address("a", where)], capture_output=True).returncode == 0

        assert reaches("c", "c")
        assert not reaches("b", "c"), "b reached a's address on the a-c link: the kernel forwards"
        hosts.cut("c", "a")
        assert not reaches("c", "c")
        hosts.restore("c", "a")
        assert reaches("c", "c")
    assert not {n for n in namespaces() | links() if hosts.tag in n}
    assert server.poll() is not None  # stopped when the hosts closed


HOLDS_A_ROOT_LINK = """import sys
from bench.netfleet import Hosts
with Hosts(["a"], root="a"):
    print("made", flush=True)
    sys.stdin.readline()
"""


@pytest.mark.skipif(REASON is not None, reason=REASON or "")
def test_hosts_with_a_root_link_in_two_processes_take_turns():
    import threading
    from pathlib import Path

    other = subprocess.Popen([sys.executable, "-c", HOLDS_A_ROOT_LINK], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             cwd=Path(netfleet.__file__).parents[1])
    try:
        assert other.stdout.readline().strip() == "made"
        made = threading.Event()

        def make():
            with Hosts(["b"], root="b"):
                made.set()

        mine = threading.Thread(target=make)
        mine.start()
        assert not made.wait(1.0)  # waiting for the other's addresses, not failing on them
        other.stdin.write("\n")
        other.stdin.flush()
        assert other.wait(timeout=30) == 0
        assert made.wait(30)
        mine.join(30)
    finally:
        if other.poll() is None:
            other.kill()
