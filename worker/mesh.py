"""A mesh of routers, for a fleet across hosts: a router on each host, its workers clients of
their host's router, the routers linked over TLS with client certificates (mTLS), every router
with the same dictionary and the roles' access control (worker/buspolicy.py).
:func:`write_mesh` writes the routers' and the clients' configs; :func:`write_deploy_mesh`
(``stacklsh bus-credentials --mesh``) those of a deployment (deploy/), with a new CA and its
certificates. What Zenoh does on such links, and why the configs are as they are:
docs/SECURITY.md, "A mesh of routers".
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path

from stacklsh.io import write_atomic
from worker.bus import DEFAULT_PREFIX
from worker.buspolicy import ROLES
from worker.closedbus import BusFolder, TLSFiles, client_config, client_file, router_config, write_config, write_dictionary
from worker.tls import make_ca, make_certificate


@dataclass(frozen=True)
class MeshRouter:
    """One router of a mesh: its name (its user on the other routers and its certificate's
    common name), the ``tls/`` endpoints it listens on, the other routers' endpoints it connects
    to, its TLS, and the endpoint and TLS of its own clients (None: its clients take the
    mesh's shared client configs, :func:`write_mesh`)."""

    name: str
    listen: list[str]
    connect: list[str]
    tls: TLSFiles
    client_connect: str | None = None
    client_tls: TLSFiles | None = None


@dataclass(frozen=True)
class Mesh(BusFolder):
    """The files of a mesh of routers, in one folder: the dictionary, which every router takes,
    ``{name}.json5`` per router; ``{name}/{role}.json5``, the client configs of the clients of
    router ``name``, or ``{role}.json5``, the client configs every router's clients share."""

    def router(self, name: str) -> Path:
        return self.folder / f"{name}.json5"

    def client(self, role: str, router: str | None = None) -> Path:
        return self.folder / (router or "") / client_file(role)


def _router_names(names: list[str]) -> list[str]:
    """``names``; ValueError unless they are distinct, no role's, and letters, digits and '-'
    (each is a user name and a certificate's common name)."""
    if len(set(names)) != len(names) or set(names) & set(ROLES) or not all(n and n.replace("-", "").isalnum() for n in names):
        raise ValueError(f"router names must be distinct, not a role, letters, digits and '-': {names}")
    return names


#: how long a router of a mesh waits on a silent link before it gives it up and routes around it
MESH_LEASE_S = 4.0


def write_mesh(folder, routers: list[MeshRouter], prefix: str = DEFAULT_PREFIX, lease_s: float = MESH_LEASE_S, *,
               clients: dict[str, tuple[str, TLSFiles]] | None = None, dictionary_file: str | None = None) -> Mesh:
    """Write a mesh's files into ``folder`` (docs/SECURITY.md, "A mesh of routers"): the
    dictionary of the roles and of the routers, a fresh random password each; every router's
    config; the client configs of every router's clients that has its own; and those of
    ``clients``: subfolder (``""``: the folder itself) -> an endpoint and its TLS.
    ``dictionary_file``: the dictionary's path as the routers see it (default: where it is written)."""
    names = _router_names([r.name for r in routers])
    mesh = Mesh(Path(folder))
    passwords = write_dictionary(mesh, [*ROLES, *names])
    dictionary = dictionary_file or str(mesh.dictionary.resolve())
    for r in routers:
        others = [n for n in names if n != r.name]
        write_config(mesh.router(r.name), router_config(r.listen, dictionary, prefix, connect=r.connect, user=r.name, password=passwords[r.name],
                                                        tls=r.tls, routers=others, lease_s=lease_s))
        if r.client_connect is not None:
            (mesh.folder / r.name).mkdir(exist_ok=True, mode=0o700)
            for role in ROLES:
                write_config(mesh.client(role, r.name), client_config([r.client_connect], role, passwords[role], r.client_tls))
    for sub, (connect, tls) in (clients or {}).items():
        (mesh.folder / sub).mkdir(exist_ok=True, mode=0o700)
        for role in ROLES:
            write_config(mesh.client(role, sub), client_config([connect], role, passwords[role], tls))
    return mesh


#: where a deployment mounts its bus folder (compose and Kubernetes), so where its configs point
DEPLOY_MOUNT = "/etc/stacklsh/bus"
#: the client certificate's common name: no router's, so it carries no router rights
CLIENT_CERTIFICATE = "client"


@dataclass(frozen=True)
class DeployMesh(Mesh):
    """The files of :func:`write_deploy_mesh`: the :class:`Mesh`'s, with the shared client
    configs, and the TLS files ``ca.pem``, ``{name}.pem`` and ``{name}-key.pem`` for every
    router and for :data:`CLIENT_CERTIFICATE`; ``local/{role}.json5``, the same client configs
    with the files named where they are written, for clients on the machine that wrote them;
    the CA's key, and the certificates it signed, are under ``ca/``, which no process of the
    fleet needs."""

    def local(self, role: str) -> Path:
        return self.client(role, "local")

    def certificate(self, name: str) -> Path:
        return self.folder / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.folder / f"{name}-key.pem"

    @property
    def ca(self) -> Path:
        return self.folder / "ca.pem"

    @property
    def authority(self) -> Path:
        """The CA's folder: its key, to sign more certificates; keep it off the fleet's hosts."""
        return self.folder / "ca"


def _host_port(address: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"a router's address is HOST:PORT, not {address!r}")
    return host, int(port)


def _san(host: str) -> str:
    """A subject alternative name for a host name or an IP address."""
    try:
        ipaddress.ip_address(host)
        return f"IP:{host}"
    except ValueError:
        return f"DNS:{host}"


def write_deploy_mesh(folder, routers: dict[str, str], client_connect: str, *, aliases=(), mount: str = DEPLOY_MOUNT,
                      prefix: str = DEFAULT_PREFIX, lease_s: float = MESH_LEASE_S, days: int = 825) -> DeployMesh:
    """Write into ``folder`` a mesh of routers for a deployment, TLS and all: ``routers`` maps
    each router's name to the ``HOST:PORT`` the other routers reach it at; each listens on
    every interface at its port, TLS only, and connects to the routers named before it (each
    pair once). Every client's config connects to ``client_connect`` (a ``tls/HOST:PORT``
    endpoint; a client's ``--connect`` replaces it), whose host every router's certificate
    names too, so a client may reach any router by it, as by the host names or addresses
    ``aliases`` (e.g. ``localhost``, for a port published on a host). A new CA (valid ``days``) signs a
    certificate per router and one for the clients. The configs name their files under
    ``mount``, where the processes see the folder, except those of ``local/``."""
    proto, _, client_address = client_connect.partition("/")
    client_host, _ = _host_port(client_address)
    if proto != "tls":
        raise ValueError(f"the clients connect over TLS: a tls/HOST:PORT endpoint, not {client_connect!r}")
    _router_names(list(routers))  # before any certificate is made for them
    addresses = {name: _host_port(address) for name, address in routers.items()}
    if len(addresses) < 2:
        raise ValueError("a mesh has two routers or more")
    mesh = DeployMesh(Path(folder))
    mesh.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    authority = mesh.authority
    authority.mkdir(exist_ok=True, mode=0o700)
    make_ca(authority, days=days)
    for name, (host, _) in addresses.items():
        make_certificate(authority, name, sorted({_san(h) for h in (host, client_host, *aliases)}), days=days)
    make_certificate(authority, CLIENT_CERTIFICATE, [f"DNS:{CLIENT_CERTIFICATE}"], days=days)
    for name in [*addresses, CLIENT_CERTIFICATE]:
        for made, there in ((authority / f"{name}.pem", mesh.certificate(name)), (authority / f"{name}-key.pem", mesh.key(name))):
            write_atomic(there, made.read_bytes(), mode=0o600)
    write_atomic(mesh.ca, (authority / "ca.pem").read_bytes(), mode=0o600)

    def files(name: str, where: str = mount) -> TLSFiles:
        return TLSFiles(f"{where}/{mesh.ca.name}", f"{where}/{mesh.certificate(name).name}", f"{where}/{mesh.key(name).name}")

    names = list(addresses)
    meshed = [MeshRouter(name, [f"tls/0.0.0.0:{addresses[name][1]}"], [f"tls/{routers[earlier]}" for earlier in names[:i]], files(name))
              for i, name in enumerate(names)]
    clients = {"": (client_connect, files(CLIENT_CERTIFICATE)), "local": (client_connect, files(CLIENT_CERTIFICATE, str(mesh.folder.resolve())))}
    write_mesh(mesh.folder, meshed, prefix, lease_s, clients=clients, dictionary_file=f"{mount}/{mesh.dictionary.name}")
    return mesh
