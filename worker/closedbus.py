"""The files of a closed bus: the routers' dictionary (a random password per user), a router's
config (user/password authentication and the roles' access control, worker/buspolicy.py) and
a client config per role, with TLS where a mesh (worker/mesh.py) asks for it.

:func:`write_closed_bus` writes those of one router into one folder (files mode 0600);
``stacklsh up --closed-bus`` and ``stacklsh bus-credentials`` use it. What the router lets
each role do: docs/SECURITY.md.
"""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass
from pathlib import Path

from stacklsh.io import write_atomic
from worker.bus import DEFAULT_PREFIX
from worker.buspolicy import GRANTS, ROLES, access_control


def _scouting_off() -> dict:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


@dataclass(frozen=True)
class TLSFiles:
    """One end's TLS: the CA that signs the bus's certificates, and this end's certificate and key (PEM files)."""

    ca: str
    certificate: str
    key: str


def _tls(tls: TLSFiles, *, listen: bool) -> dict:
    """``transport.link`` with TLS only, mTLS, names checked on connect; a router's certificate
    serves both the links it accepts and those it opens."""
    section = {"root_ca_certificate": str(tls.ca), "enable_mtls": True, "verify_name_on_connect": True,
               "connect_private_key": str(tls.key), "connect_certificate": str(tls.certificate)}
    if listen:
        section.update(listen_private_key=str(tls.key), listen_certificate=str(tls.certificate))
    return {"protocols": ["tls"], "tls": section}


def router_config(listen: list[str], dictionary_file: str, prefix: str = DEFAULT_PREFIX, *, connect=(), user: str | None = None,
                  password: str | None = None, tls: TLSFiles | None = None, routers=(), lease_s: float | None = None) -> dict:
    """A router that lets in the users of ``dictionary_file`` and applies the roles' access
    control. In a mesh: it connects to the routers ``connect`` as ``user``/``password``, with
    TLS ``tls``, lets the routers whose certificates' common names are ``routers`` pass
    everything on, and gives up a link it has heard nothing on for ``lease_s`` (Zenoh's default: 10 s)."""
    transport = {"auth": {"usrpwd": {"dictionary_file": dictionary_file, **({"user": user, "password": password} if user else {})}}}
    if tls is not None:
        transport["link"] = _tls(tls, listen=True)
    if lease_s is not None:
        transport.setdefault("link", {})["tx"] = {"lease": round(lease_s * 1000), "keep_alive": 4}
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": _scouting_off(),
        "transport": transport,
        "access_control": access_control(prefix, routers),
    }


def client_config(connect: list[str], user: str, password: str, tls: TLSFiles | None = None) -> dict:
    """A client of the closed bus: its endpoints, scouting off, its user and password (and its TLS)."""
    transport = {"auth": {"usrpwd": {"user": user, "password": password}}}
    if tls is not None:
        transport["link"] = _tls(tls, listen=False)
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": []},
        "scouting": _scouting_off(),
        "transport": transport,
    }


@dataclass(frozen=True)
class BusFolder:
    """A folder of a closed bus's files: the routers' dictionary, ``credentials.txt``, and the configs."""

    folder: Path

    @property
    def dictionary(self) -> Path:
        return self.folder / "credentials.txt"


def client_file(role: str) -> str:
    """The file name of ``role``'s client config; ValueError for a role that is none of :data:`~worker.buspolicy.ROLES`."""
    if role not in GRANTS:
        raise ValueError(f"unknown bus role {role!r}: one of {', '.join(ROLES)}")
    return f"{role}.json5"


@dataclass(frozen=True)
class ClosedBus(BusFolder):
    """The files of a closed bus, in one folder."""

    @property
    def router(self) -> Path:
        return self.folder / "router.json5"

    def client(self, role: str) -> Path:
        return self.folder / client_file(role)


def write_closed_bus(folder, listen: str, connect: str | None = None, prefix: str = DEFAULT_PREFIX) -> ClosedBus:
    """Write a closed bus's files into ``folder`` (made 0700 if new; files 0600): the router's
    dictionary, with a fresh random password per role, the router's config (listening on
    ``listen``) and one client config per role (connecting to ``connect``, else ``listen``).
    Files of an earlier call are replaced, passwords and all."""
    bus = ClosedBus(Path(folder))
    passwords = write_dictionary(bus, ROLES)
    write_config(bus.router, router_config([listen], str(bus.dictionary.resolve()), prefix))
    for role in ROLES:
        write_config(bus.client(role), client_config([connect or listen], role, passwords[role]))
    return bus


def write_dictionary(bus: BusFolder, users) -> dict[str, str]:
    """The folder (0700 if new) and the dictionary, a fresh random password per user; returns them."""
    bus.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    passwords = {user: secrets.token_urlsafe(24) for user in users}
    write_atomic(bus.dictionary, "".join(f"{user}:{pw}\n" for user, pw in passwords.items()).encode(), mode=0o600)
    return passwords


def write_config(path: Path, doc: dict) -> None:
    """Write a Zenoh config ``doc`` to ``path`` as JSON (which JSON5 reads), mode 0600: it holds a password."""
    write_atomic(path, (json.dumps(doc, indent=2) + "\n").encode(), mode=0o600)
