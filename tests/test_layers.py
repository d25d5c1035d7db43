"""The layers of the project, checked from the source (parsed with ``ast``, never imported).

- ``stacklsh/`` (the core) imports none of ``worker``, ``service``, ``trainer``, ``cli``, and no
  network, HTTP, bus or progress library.
- ``worker/`` and ``service/`` do not import ``trainer``.
- Nothing imports ``cli`` (``cli`` may import everything).

Imports inside functions count: a lazy import is an import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("stacklsh", "worker", "service", "trainer", "cli")

# Top-level names the core may not import: the other packages, and network, HTTP, bus,
# metrics-server and progress libraries.
CORE_FORBIDDEN = frozenset(
    {
        "worker",
        "service",
        "trainer",
        "cli",
        "zenoh",
        "fastapi",
        "starlette",
        "uvicorn",
        "httpx",
        "httpx2",
        "requests",
        "aiohttp",
        "prometheus_client",
        "tqdm",
        "socket",
        "socketserver",
        "http",
        "ssl",
        "asyncio",
        "smtplib",
        "ftplib",
        "xmlrpc",
    }
)
# ``urllib.parse`` is pure string handling; the rest of urllib opens connections.
CORE_FORBIDDEN_DOTTED = ("urllib.request", "urllib.error", "urllib3")

FORBIDDEN = {
    "stacklsh": CORE_FORBIDDEN,
    "worker": frozenset({"trainer", "cli"}),
    "service": frozenset({"trainer", "cli"}),
    "trainer": frozenset({"cli"}),
    "cli": frozenset(),
}


def imported_names(tree: ast.AST, package: str) -> list[tuple[int, list[str]]]:
    """Every import statement of ``tree``, anywhere in it, as its line and the names it reads.

    Relative imports are resolved against ``package`` (``from .x import y`` inside
    ``worker`` is ``worker.x``); ``from pkg import name`` reads ``pkg`` and ``pkg.name``,
    since ``name`` may be a module (``from urllib import request``).
    """
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, [alias.name]) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = f"{package}.{base}" if base else package
            found.append((node.lineno, [base] + [f"{base}.{alias.name}" for alias in node.names]))
    return found


def is_forbidden(name: str, package: str) -> bool:
    if name.split(".")[0] in FORBIDDEN[package]:
        return True
    dotted = CORE_FORBIDDEN_DOTTED if package == "stacklsh" else ()
    return any(name == d or name.startswith(d + ".") for d in dotted)


def violations(source: str, package: str, module: str = "<string>") -> list[str]:
    """The imports of ``source`` (a module of ``package``) that break the layers, one a statement."""
    found = []
    for line, names in imported_names(ast.parse(source, module), package):
        bad = [name for name in names if is_forbidden(name, package)]
        if bad:
            found.append(f"{module}:{line} imports {bad[0]}")
    return sorted(set(found))


def modules():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            yield package, path


def test_every_package_is_found():
    found = {package for package, _ in modules()}
    assert found == set(PACKAGES)


@pytest.mark.parametrize(
    ("package", "path"),
    list(modules()),
    ids=[str(path.relative_to(ROOT)) for _, path in modules()],
)
def test_module_keeps_its_layer(package, path):
    rel = str(path.relative_to(ROOT))
    bad = violations(path.read_text(encoding="utf-8"), package, rel)
    assert not bad, "layer violations:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    ("package", "source", "name"),
    [
        ("stacklsh", "import zenoh\n", "zenoh"),
        ("stacklsh", "from urllib.request import urlopen\n", "urllib.request"),
        ("stacklsh", "from http import client\n", "http"),
        ("stacklsh", "def f():\n    from worker import bus\n    return bus\n", "worker"),
        ("stacklsh", "def f():\n    import tqdm.auto\n", "tqdm.auto"),
        ("worker", "def f():\n    from trainer.evaluate import x\n    return x\n", "trainer.evaluate"),
        ("service", "import trainer\n", "trainer"),
        ("trainer", "from cli import main\n", "cli"),
        ("worker", "from cli.main import main\n", "cli.main"),
    ],
)
def test_checker_catches_a_violation(package, source, name):
    bad = violations(source, package, "synthetic.py")
    assert any(b.endswith(f"imports {name}") for b in bad), bad


@pytest.mark.parametrize(
    ("package", "source"),
    [
        ("stacklsh", "import numpy as np\nfrom urllib.parse import quote\n"),
        ("stacklsh", "from . import grid\nfrom .features import x\n"),
        ("worker", "import zenoh\nfrom stacklsh import model\n"),
        ("cli", "import trainer\nimport worker\nimport service\n"),
    ],
)
def test_checker_lets_allowed_imports_pass(package, source):
    assert violations(source, package, "synthetic.py") == []


def test_relative_import_resolves_to_its_package():
    # A relative import inside worker names worker's own modules, never trainer.
    assert violations("from .trainer import x\n", "worker") == []
    assert violations("from urllib import request\n", "stacklsh") == [
        "<string>:1 imports urllib.request"
    ]
