"""The layers of the project, checked from the source (parsed with ``ast``, never imported),
and the wheel that ships it.

- ``stacklsh/`` (the core) imports none of ``worker``, ``service``, ``trainer``, ``cli``,
  ``bench``, and no network, HTTP, bus or progress library.
- ``worker/`` and ``service/`` do not import ``trainer``.
- ``trainer/`` (training and evaluation) imports of the project the core alone.
- Nothing imports ``cli`` (``cli`` may import every package of the product) or ``bench`` (the
  benchmarks and rigs, which may import everything but ``cli``).
- The product (every package but ``bench``) imports none of the test tools, has no module
  that runs as a script (only ``cli.main``: the product is reached through the ``stacklsh``
  command) and no module named as a benchmark; the wheel holds the product's packages alone.

Imports inside functions count: a lazy import is an import.
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PRODUCT = ("stacklsh", "worker", "service", "trainer", "cli")
PACKAGES = (*PRODUCT, "bench")
# the test tools (the test extra of pyproject.toml): none is a dependency of the product
TEST_TOOLS = frozenset({"pytest", "_pytest", "xdist", "pytest_randomly", "hypothesis", "schemathesis", "playwright", "httpx2", "httpx"})

# Top-level names the core may not import: the other packages, and network, HTTP, bus,
# metrics-server and progress libraries.
CORE_FORBIDDEN = frozenset(
    {
        "worker",
        "service",
        "trainer",
        "cli",
        "bench",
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
    "stacklsh": CORE_FORBIDDEN | TEST_TOOLS,
    "worker": frozenset({"trainer", "cli", "bench"}) | TEST_TOOLS,
    "service": frozenset({"trainer", "cli", "bench"}) | TEST_TOOLS,
    "trainer": frozenset({"worker", "service", "cli", "bench"}) | TEST_TOOLS,
    "cli": frozenset({"bench"}) | TEST_TOOLS,
    "bench": frozenset({"cli"}),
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


# the names benchmarks and rigs go by (bench/ has them all)
BENCHMARK_NAME = re.compile(r"^(bench.*|.*_bench|against|chaos|fuzz.*|.*_shot|netfleet|rigs|online_vs_batch)\.py$")


def runs_as_script(source: str) -> bool:
    """Whether a module has an ``if __name__ == "__main__":`` block."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Compare):
            names = [n.id for n in ast.walk(node.test) if isinstance(n, ast.Name)]
            texts = [n.value for n in ast.walk(node.test) if isinstance(n, ast.Constant)]
            if "__name__" in names and "__main__" in texts:
                return True
    return False


@pytest.mark.parametrize("path", [path for package, path in modules() if package in PRODUCT], ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_of_the_product_is_a_benchmark(path):
    assert not BENCHMARK_NAME.match(path.name), f"{path.relative_to(ROOT)} is named as a benchmark: it belongs in bench/"
    if path.relative_to(ROOT) != Path("cli/main.py"):
        assert not runs_as_script(path.read_text(encoding="utf-8")), (
            f"{path.relative_to(ROOT)} runs as a script: the product runs through the stacklsh command (cli/), benchmarks from bench/")


def test_the_checks_of_a_benchmark_catch_one():
    assert BENCHMARK_NAME.match("bench_fleet.py") and BENCHMARK_NAME.match("viewer_shot.py") and not BENCHMARK_NAME.match("tiles.py")
    assert runs_as_script('if __name__ == "__main__":\n    main()\n') and not runs_as_script("x = __name__\n")


@pytest.fixture(scope="module")
def wheel_files(tmp_path_factory) -> list[str]:
    # built from a copy of the tree (setuptools writes build/ beside the sources), the
    # benchmarks and tests in it too, as a checkout has them
    tree, out = tmp_path_factory.mktemp("tree"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, tree / name)
    for package in (*PACKAGES, "tests"):
        shutil.copytree(ROOT / package, tree / package, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet", "--wheel-dir", str(out), str(tree)],
                   check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = out.glob("stacklsh-*.whl")
    with zipfile.ZipFile(wheel) as z:
        return z.namelist()


def test_the_wheel_holds_the_product_alone(wheel_files):
    tops = {name.split("/")[0] for name in wheel_files}
    assert tops == {*PRODUCT, next(t for t in tops if t.endswith(".dist-info"))}, tops
    assert not [n for n in wheel_files if BENCHMARK_NAME.match(n.rsplit("/", 1)[-1])]
    # what the product serves and runs is in it: the viewer's page, every module of every package
    assert "service/static/index.html" in wheel_files
    for package in PRODUCT:
        for path in (ROOT / package).rglob("*.py"):
            assert str(path.relative_to(ROOT)) in wheel_files, path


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
        ("trainer", "from worker.client import FleetClient\n", "worker.client"),
        ("worker", "from cli.main import main\n", "cli.main"),
        ("service", "from bench.rigs import serving_log\n", "bench.rigs"),
        ("worker", "import pytest\n", "pytest"),
        ("bench", "from cli.main import main\n", "cli.main"),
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
        ("bench", "import trainer\nimport worker\nimport service\nimport pytest\n"),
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
