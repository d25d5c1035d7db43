"""The bus's certificates: a CA and certificates it signs, made with the ``openssl`` command
as deploy/README.md makes them (EC P-256 keys, no passphrase), for a mesh of routers
(``stacklsh bus-credentials --mesh``) and for the TLS tests and benchmarks.

The ``cryptography`` package is not a dependency of the project, so this takes the CLI.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def openssl_missing() -> str | None:
    """Why certificates cannot be made here, or None."""
    return None if shutil.which("openssl") else "openssl is not on PATH"


def _openssl(folder: Path, *args: str) -> None:
    if (why := openssl_missing()) is not None:
        raise RuntimeError(f"cannot make certificates: {why}")
    done = subprocess.run(["openssl", *args], cwd=folder, check=False, capture_output=True, text=True, timeout=60)
    if done.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {done.stderr.strip()}")


def make_ca(folder: Path, name: str = "ca", days: int = 2) -> Path:
    """A self-signed CA in ``folder``: ``{name}.pem`` and ``{name}-key.pem``; returns the certificate."""
    folder.mkdir(parents=True, exist_ok=True)
    _openssl(folder, "req", "-x509", *_EC, "-days", str(days), "-subj", f"/CN=stacklsh-{name}", "-keyout", f"{name}-key.pem", "-out", f"{name}.pem")
    return folder / f"{name}.pem"


def make_certificate(folder: Path, name: str, sans: list[str], ca: str = "ca", days: int = 2) -> tuple[Path, Path]:
    """``{name}.pem`` (common name ``name``, subject alternative names ``sans`` such as
    ``DNS:localhost`` or ``IP:10.0.0.1``) signed by the CA ``{ca}`` of ``folder``, and its key
    ``{name}-key.pem``; returns (certificate, key)."""
    _openssl(folder, "req", *_EC, "-subj", f"/CN={name}", "-keyout", f"{name}-key.pem", "-out", f"{name}.csr")
    (folder / f"{name}.ext").write_text(f"subjectAltName={','.join(sans)}\n")
    _openssl(folder, "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}-key.pem", "-CAcreateserial",
             "-days", str(days), "-extfile", f"{name}.ext", "-out", f"{name}.pem")
    return folder / f"{name}.pem", folder / f"{name}-key.pem"


def make_certificates(folder: Path) -> None:
    """A CA (``ca.pem``), and router and client certificates for localhost, as deploy/README.md makes them."""
    make_ca(folder)
    for name in ("router", "client"):
        make_certificate(folder, name, ["DNS:localhost"])
