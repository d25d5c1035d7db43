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
    before_ns, before_links = namespaces(), links()
    with Hosts(["a", "b", "c"], root="c") as hosts:
        assert len(namespaces() - before_ns) == 3 and len(links() - before_links) == 1  # the root's end of the pair into c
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
    assert namespaces() == before_ns and links() == before_links
    assert server.poll() is not None  # stopped when the hosts closed
