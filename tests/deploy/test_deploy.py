"""deploy/, docker-compose.yml and the Dockerfile, checked without a Docker engine or a cluster.

What can be checked is: the files parse; every command of a stacklsh container is a real
subcommand with real flags; every mounted file exists; Prometheus scrapes every process on its
real metrics port; every metric on the dashboard and in the alerts is one the fleet exports
(worker/metrics.py); every process mounts the files its bus config names, from what
`stacklsh bus-credentials --mesh` writes, and those files make a mesh of routers on loopback
that speaks TLS only, lets in only the roles' users and lets each do only what it does. Where the tools are on PATH, promtool checks the Prometheus files, `docker compose`
(or docker-compose) validates the compose file and `kubectl kustomize` renders the manifests;
the tests that need them skip otherwise.
"""

from __future__ import annotations

import ast
import contextlib
import io
import itertools
import json
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path, PurePosixPath

import pytest
import yaml
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from cli.main import build_parser, main
from worker.bus import open_router, zenoh_config
from worker.buspolicy import ROLES, access_control
from worker.mesh import CLIENT_CERTIFICATE, DeployMesh, write_deploy_mesh
from worker.metrics import STAGES

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES: dict = COMPOSE["services"]
#: the services that run the stacklsh image (built from the repository) as stacklsh, its ENTRYPOINT
STACKLSH_SERVICES = sorted(name for name, svc in SERVICES.items() if "build" in svc and "entrypoint" not in svc)
#: the services that run the same image as a Dask cluster (the survey's)
DASK_SERVICES = sorted(name for name, svc in SERVICES.items() if "build" in svc and svc.get("entrypoint") == ["dask"])
K8S_DOCS = [doc for path in sorted(K8S.glob("*.yaml")) if path.name != "kustomization.yaml"
            for doc in yaml.safe_load_all(path.read_text()) if doc]
WORKLOAD_KINDS = ("Deployment", "StatefulSet", "DaemonSet", "Job")
#: the job each role is scraped under (the alerts name them)
JOB_OF_ROLE = {"gateway": "gateway", "hasher": "hashers", "learner": "learners", "trainlog": "trainlog"}
REQUIRED_SERVICES = {"router-0", "router-1", "router-2", "learner-0", "learner-1", "learner-context", "trainlog", "hasher-0", "hasher-1", "gateway", "prometheus", "grafana"}
ALERTS = {"ScanLatencyP99OverBudget", "ScansDropped", "LearnerDown", "SnapshotStale", "LearningLag", "TrainingLogDown", "WorkerSilent", "WorkerGone"}
#: the routers, the same names in compose and Kubernetes
ROUTERS = sorted(name for name in STACKLSH_SERVICES if SERVICES[name]["command"][0] == "router")
#: `stacklsh bus-credentials deploy/bus --mesh <ROUTERS>` writes the closed bus's files there;
#: they hold the passwords and keys, so they are not in git
BUS = DeployMesh(DEPLOY / "bus")
BUS_FILES = {BUS.dictionary.name, BUS.ca.name, *(BUS.client(role).name for role in ROLES), *(BUS.router(name).name for name in ROUTERS),
             *(f(name).name for name in [*ROUTERS, CLIENT_CERTIFICATE] for f in (BUS.certificate, BUS.key))}


# -- helpers ---------------------------------------------------------------------------------
def compose_args(service: str) -> list[str]:
    command = SERVICES[service]["command"]
    return shlex.split(command) if isinstance(command, str) else [str(a) for a in command]


def k8s_containers():
    """(workload, container) for every container of every workload of the manifests."""
    for doc in K8S_DOCS:
        if doc["kind"] in WORKLOAD_KINDS:
            pod = doc["spec"]["template"]["spec"]
            for container in pod.get("initContainers", []) + pod["containers"]:
                yield doc, container


def is_stacklsh_image(image: str) -> bool:
    return image.rsplit("/", 1)[-1].split(":")[0].split("@")[0] == "stacklsh"


STACKLSH_CONTAINERS = [(doc, c) for doc, c in k8s_containers() if is_stacklsh_image(c["image"]) and c.get("command") != ["dask"]]
DASK_CONTAINERS = [(doc, c) for doc, c in k8s_containers() if is_stacklsh_image(c["image"]) and c.get("command") == ["dask"]]


def parse(args: list[str], where: str):
    """``build_parser().parse_args(args)``, failing with the offending command when argparse exits."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return build_parser().parse_args(args)
    except SystemExit:
        pass  # fail outside the handler: argparse's exit is not the story
    pytest.fail(f"{where}: `stacklsh {shlex.join(args)}` is not a valid stacklsh command:\n{err.getvalue()}")


def bus_role(args) -> str:
    """The closed bus's role of a stacklsh process (worker/buspolicy.py)."""
    if args.command == "learner":
        return "context" if args.role == "context" else "learner"
    return args.command


def generated(path: Path) -> bool:
    """Whether ``path`` is one of the files `stacklsh bus-credentials deploy/bus` writes."""
    return path.parent == BUS.folder and path.name in BUS_FILES


@pytest.fixture(scope="module")
def written_bus(tmp_path_factory) -> DeployMesh:
    """What `stacklsh bus-credentials deploy/bus --mesh ...` writes, as deploy/README.md runs it."""
    out = tmp_path_factory.mktemp("deploy") / "bus"
    assert main(["bus-credentials", str(out), "--mesh", ",".join(ROUTERS), "--alias", "localhost"]) == 0
    return DeployMesh(out)


def named_files(config: Path) -> list[PurePosixPath]:
    """The files a Zenoh config of the bus names: its dictionary and its TLS files."""
    cfg = load(config)  # Zenoh fills in every key it has, unset ones as null
    tls = get(cfg, "transport/link/tls")
    named = [get(cfg, "transport/auth/usrpwd/dictionary_file")]
    named += [tls[k] for k in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key")]
    return [PurePosixPath(p) for p in dict.fromkeys(named) if p]


def config_of(args, bus: DeployMesh, service: str) -> Path:
    """The file of ``bus`` a stacklsh process takes as its bus config: a router's own, or its role's."""
    return bus.router(service) if args.command == "router" else bus.client(bus_role(args))


def test_bus_credentials_writes_the_files_deploy_takes(written_bus):
    assert {p.name for p in written_bus.folder.iterdir() if p.is_file()} == BUS_FILES
    assert (written_bus.authority / "ca-key.pem").is_file() and not written_bus.key("ca").exists(), "the CA's key stays in ca/, off the fleet"
    assert {p.name for p in (written_bus.folder / "local").iterdir()} == {written_bus.client(role).name for role in ROLES}
    secrets = [*written_bus.folder.iterdir(), *(written_bus.folder / "local").iterdir()]
    assert all(p.stat().st_mode & 0o077 == 0 for p in secrets), "the secrets are the owner's only"
    assert "deploy/bus/" in (REPO / ".gitignore").read_text().splitlines(), "the passwords stay out of git"


def test_the_routers_certificates_name_every_host_they_are_reached_by(written_bus):
    """Each router's certificate names the router (its peers and compose's clients reach it so),
    `router` (Kubernetes's clients reach any router so) and localhost (the published port)."""
    for name in ROUTERS:
        certificate = x509.load_pem_x509_certificate(written_bus.certificate(name).read_bytes())
        assert certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(names.get_values_for_type(x509.DNSName)) == {name, "router", "localhost"}, names


def compose_mounts(service: str) -> list[tuple[str, str, str]]:
    """(kind, source, target) of a compose service's volumes: kind is bind or volume."""
    out = []
    for entry in SERVICES[service].get("volumes", []):
        if isinstance(entry, dict):
            kind, source, target = entry.get("type", "volume"), entry.get("source", ""), entry["target"]
        else:
            source, target = re.match(r"(\$\{[^}]*\}|[^:]*):([^:]*)", entry).groups()  # a source may be ${VAR:-default}
            kind = "bind" if source.startswith((".", "/", "~", "$")) else "volume"
        out.append((kind, source, target))
    return out


def host_file_behind(service: str, container_path: str) -> Path | None:
    """The host file a compose service sees at ``container_path`` (through a bind mount), or None."""
    path = PurePosixPath(container_path)
    for kind, source, target in compose_mounts(service):
        if kind != "bind":
            continue
        if path == PurePosixPath(target):
            return REPO / source
        if PurePosixPath(target) in path.parents:
            return REPO / source / path.relative_to(target)
    return None


def endpoint(locator: str) -> tuple[str, str, int]:
    proto, _, rest = locator.partition("/")
    host, _, port = rest.rpartition(":")
    return proto, host, int(port)


def split_target(target: str) -> tuple[str, int]:
    host, _, port = target.rpartition(":")
    return host, int(port)


def metrics_port(args) -> int | None:
    """The port a stacklsh process serves its metrics on: --metrics-port, or the gateway's HTTP port."""
    if args.command == "gateway":
        return int(args.http.rpartition(":")[2])
    return getattr(args, "metrics_port", None)


def scrape_targets(config: dict) -> dict[tuple[str, int], dict]:
    """(host, port) -> the scrape job, over every static target of a Prometheus config."""
    out = {}
    for job in config["scrape_configs"]:
        for static in job.get("static_configs", []):
            for target in static["targets"]:
                key = split_target(target)
                assert key not in out, f"{target} is scraped twice"
                out[key] = job
    return out


# -- the metrics the fleet exports, read from worker/metrics.py --------------------------------
def exported_series() -> dict[str, set[str]]:
    """Series name -> its labels, for every Histogram, Counter and Gauge made in worker/metrics.py."""
    tree = ast.parse((REPO / "worker" / "metrics.py").read_text())
    series: dict[str, set[str]] = {}
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)):
            continue
        func = node.func.id if isinstance(node.func, ast.Name) else getattr(node.func, "attr", None)
        if func not in ("Histogram", "Counter", "Gauge"):
            continue
        name = node.args[0].value
        labels_node = node.args[2] if len(node.args) > 2 else next((k.value for k in node.keywords if k.arg == "labelnames"), None)
        labels = {e.value for e in labels_node.elts} if isinstance(labels_node, (ast.List, ast.Tuple)) else set()
        if func == "Histogram":
            series[f"{name}_bucket"] = labels | {"le"}
            series[f"{name}_sum"] = series[f"{name}_count"] = labels
        elif func == "Counter":
            series[name if name.endswith("_total") else f"{name}_total"] = labels
        else:
            series[name] = labels
    return series


SERIES = exported_series()
TARGET_LABELS = {"job", "instance"}  # added by Prometheus to every scraped series
PROMQL_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "and", "or", "unless", "bool", "offset"}
PROMQL_FUNCTIONS = {
    "sum", "min", "max", "avg", "count", "stddev", "topk", "bottomk", "quantile", "count_values", "group",
    "rate", "irate", "increase", "delta", "idelta", "deriv", "histogram_quantile", "abs", "ceil", "floor", "round",
    "clamp_min", "clamp_max", "absent", "absent_over_time", "avg_over_time", "max_over_time", "min_over_time",
    "sum_over_time", "count_over_time", "last_over_time", "changes", "resets", "time", "timestamp", "vector",
    "scalar", "label_replace", "label_join", "sort", "sort_desc",
}


def promql_parts(expr: str) -> tuple[dict[str, set[str]], set[str]]:
    """The series an expression selects (name -> labels matched) and the labels it groups by.

    A small tokenizer for the PromQL this project writes, not a parser: strings, matchers,
    ranges and grouping clauses are taken out first; what is left that is not a function, a
    keyword or a number is a metric name.
    """
    selected: dict[str, set[str]] = {}
    expr = re.sub(r"\$\{?\w+\}?", "", expr)  # Grafana variables ($__rate_interval, $stage)
    for m in re.finditer(r"([A-Za-z_:][A-Za-z0-9_:]*)?\s*\{([^}]*)\}", expr):
        name = m.group(1) or ""
        selected.setdefault(name, set()).update(re.findall(r"([A-Za-z_]\w*)\s*(?:=~|!~|!=|=)", m.group(2)))
    bare = re.sub(r'"(?:[^"\\]|\\.)*"', " ", expr)
    bare = re.sub(r"\{[^}]*\}|\[[^\]]*\]", " ", bare)
    grouping: set[str] = set()
    for m in re.finditer(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\(([^)]*)\)", bare):
        grouping.update(label.strip() for label in m.group(1).split(",") if label.strip())
    bare = re.sub(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", bare)
    bare = re.sub(r"(?<![\w:.])\d+(?:\.\d+)?(?:[eE][+-]?\d+)?", " ", bare)
    for m in re.finditer(r"[A-Za-z_:][A-Za-z0-9_:]*", bare):
        token = m.group(0)
        if bare[m.end():].lstrip().startswith("("):
            assert token in PROMQL_FUNCTIONS, f"unknown PromQL function {token!r} in {expr!r}"
        elif token not in PROMQL_KEYWORDS:
            selected.setdefault(token, set())
    selected.pop("", None)
    return selected, grouping


def check_expr(expr: str, where: str) -> set[str]:
    """Every metric of ``expr`` is one the fleet exports (or ``up``), with labels it has."""
    selected, grouping = promql_parts(expr)
    assert selected, f"{where}: no metric in {expr!r}"
    known = {**SERIES, "up": set()}
    available = set(TARGET_LABELS)
    for name, labels in selected.items():
        assert name in known, f"{where}: {name} is not a metric of worker/metrics.py (expr {expr!r})"
        assert labels <= known[name] | TARGET_LABELS, f"{where}: {name} has no label {sorted(labels - known[name] - TARGET_LABELS)}"
        available |= known[name]
    assert grouping <= available, f"{where}: groups by {sorted(grouping - available)}, which no metric of {expr!r} has"
    return set(selected)


def test_the_promql_reader_finds_metrics_and_labels():
    selected, grouping = promql_parts('histogram_quantile(0.99, sum by (le, stage) (rate(stacklsh_stage_seconds_bucket{stage="$stage"}[$__rate_interval]))) > 0.5')
    assert selected == {"stacklsh_stage_seconds_bucket": {"stage"}} and grouping == {"le", "stage"}
    selected, _ = promql_parts('x_total and on () sum(up{job="learners"}) == 0')
    assert selected == {"x_total": set(), "up": {"job"}}
    with pytest.raises(AssertionError, match="not a metric"):
        check_expr("rate(stacklsh_scans_droped_total[5m])", "typo")
    with pytest.raises(AssertionError, match="no label"):
        check_expr('stacklsh_queue_depth{stage="x"}', "bad label")
    assert "stacklsh_scan_latency_seconds_bucket" in SERIES and "stacklsh_points_classified_total" in SERIES


# -- docker-compose.yml ----------------------------------------------------------------------
def test_compose_has_the_fleet():
    assert REQUIRED_SERVICES <= set(SERVICES), f"missing services {sorted(REQUIRED_SERVICES - set(SERVICES))}"
    images = {SERVICES[name].get("image") for name in STACKLSH_SERVICES}
    assert len(images) == 1, f"the stacklsh services should share one image, not {images}"
    for name in STACKLSH_SERVICES:
        build = SERVICES[name]["build"]
        context = build if isinstance(build, str) else build.get("context", ".")
        dockerfile = "Dockerfile" if isinstance(build, str) else build.get("dockerfile", "Dockerfile")
        assert (REPO / context / dockerfile).is_file(), f"{name}: no {context}/{dockerfile}"
    roles = {parse(compose_args(n), n).command for n in STACKLSH_SERVICES}
    assert roles == {"router", "learner", "trainlog", "hasher", "gateway"}
    assert SERVICES["prometheus"]["image"].startswith("prom/prometheus")
    assert SERVICES["grafana"]["image"].startswith("grafana/grafana")


@pytest.mark.parametrize("service", STACKLSH_SERVICES)
def test_every_compose_command_is_a_real_stacklsh_command(service, written_bus):
    args = parse(compose_args(service), f"docker-compose.yml service {service}")
    assert args.command in ("router", "learner", "trainlog", "hasher", "gateway")
    if args.command != "router":
        assert args.connect, f"{service} names no router (--connect)"
        for locator in args.connect:
            _, host, _ = endpoint(locator)
            assert host in ROUTERS, f"{service} connects to {locator}, which is no router"
    config = args.config if args.command == "router" else args.zenoh_config
    assert config, f"{service} takes no bus config"
    assert host_file_behind(service, config) == config_of(args, BUS, service), f"{service} has not its own bus config"
    for path in named_files(config_of(args, written_bus, service)):
        assert host_file_behind(service, str(path)) == BUS.folder / path.name, f"{service}: {path}, which its bus config names, is not mounted from deploy/bus/"


def test_compose_clients_reach_their_router_where_it_listens(written_bus):
    for service in STACKLSH_SERVICES:
        args = parse(compose_args(service), service)
        if args.command == "router":
            continue
        for proto, host, port in map(endpoint, args.connect):
            listening = {(p, n) for p, _, n in map(endpoint, get(load(written_bus.router(host)), "listen/endpoints"))}
            assert (proto, port) in listening, f"{service} connects over {proto} to {host}:{port}; {host} listens on {sorted(listening)}"


def test_the_routers_are_meshed_each_pair_once(written_bus):
    links = []
    for name in ROUTERS:
        for proto, host, port in map(endpoint, get(load(written_bus.router(name)), "connect/endpoints")):
            assert proto == "tls" and host in ROUTERS and host != name, f"{name} connects to {proto}/{host}"
            assert (proto, port) in {(p, n) for p, _, n in map(endpoint, get(load(written_bus.router(host)), "listen/endpoints"))}
            links.append(frozenset((name, host)))
    assert len(links) == len(set(links)), "a pair of routers is linked twice: Zenoh refuses the second link"
    assert set(links) == {frozenset(pair) for pair in itertools.combinations(ROUTERS, 2)}, "every pair of routers is linked"


NUMBA_CACHE_DIR = re.search(r"NUMBA_CACHE_DIR=(\S+)", (REPO / "Dockerfile").read_text())[1]


def test_every_compose_worker_shares_one_jit_cache():
    """Each worker mounts the named volume at the image's NUMBA_CACHE_DIR: what one process
    compiled, every later one loads (a restart costs no compile)."""
    for service in STACKLSH_SERVICES:
        if parse(compose_args(service), service).command == "router":
            continue
        mine = [source for kind, source, target in compose_mounts(service) if target == NUMBA_CACHE_DIR]
        assert mine == ["numba-cache"], f"{service} does not mount the numba-cache volume at {NUMBA_CACHE_DIR}"


def test_compose_shards_and_members_cover_the_codes_and_clouds():
    parsed = [parse(compose_args(n), n) for n in STACKLSH_SERVICES]
    for role, attr in (("learner", "shard"), ("hasher", "member")):
        fractions = [getattr(a, attr) for a in parsed if a.command == role and (getattr(a, "role", None) or "codes") == "codes"]
        ns = {f.split("/")[1] for f in fractions}
        assert len(ns) == 1, f"{role}s disagree on n: {fractions}"
        n = int(ns.pop())
        assert n >= 2 and sorted(int(f.split("/")[0]) for f in fractions) == list(range(n)), f"{role}s: {fractions}"
    assert sum(1 for a in parsed if a.command == "learner" and a.role == "context") == 1


def test_every_compose_mount_exists():
    declared = set(COMPOSE.get("volumes") or {})
    for service in SERVICES:
        for kind, source, _target in compose_mounts(service):
            if kind == "bind" and source.startswith("$"):
                continue  # the user's folder, named by the environment
            if kind == "bind":
                assert (REPO / source).exists() or generated(REPO / source), f"{service} mounts {source}, which does not exist"
            else:
                assert source in declared, f"{service} uses volume {source!r}, not declared under volumes:"


def test_compose_learners_keep_their_state_in_a_volume_each():
    volumes = []
    for service in STACKLSH_SERVICES:
        args = parse(compose_args(service), service)
        if args.command != "learner":
            continue
        mine = [source for kind, source, target in compose_mounts(service) if kind == "volume" and target == args.state_dir]
        assert mine, f"{service}: --state-dir {args.state_dir} is not a named volume"
        volumes += mine
    assert len(volumes) == len(set(volumes)) == 3


def test_compose_gateway_is_published_and_takes_the_token_from_the_host():
    args = parse(compose_args("gateway"), "gateway")
    host, _, port = args.http.rpartition(":")
    assert host == "0.0.0.0", "the gateway must listen on every interface of its container"
    assert any(str(p).split(":")[-1].split("/")[0] == port for p in SERVICES["gateway"]["ports"])
    env = SERVICES["gateway"]["environment"]
    if isinstance(env, dict):
        assert "STACKLSH_API_TOKEN" in env and (env["STACKLSH_API_TOKEN"] is None or "${STACKLSH_API_TOKEN" in str(env["STACKLSH_API_TOKEN"]))
    else:
        assert any(e == "STACKLSH_API_TOKEN" or e.startswith("STACKLSH_API_TOKEN=${STACKLSH_API_TOKEN") for e in env)
        env = dict(e.split("=", 1) for e in env if "=" in e)
    assert env["STACKLSH_GATEWAY_GUARD_CLASSIFY"] == "true", "classify is guarded by the token too"


def test_compose_depends_on_names_services():
    for name, svc in SERVICES.items():
        for dep in svc.get("depends_on", []):
            assert dep in SERVICES, f"{name} depends on {dep}, which is no service"


def compose_cli() -> list[str] | None:
    """``docker compose`` or ``docker-compose``, whichever can validate a file here (no engine needed)."""
    for cli in (["docker", "compose"], ["docker-compose"]):
        if shutil.which(cli[0]) and subprocess.run([*cli, "version"], check=False, capture_output=True, timeout=60).returncode == 0:
            return cli
    return None


def test_compose_validates_its_own_file():
    cli = compose_cli()
    if cli is None:
        pytest.skip("neither `docker compose` nor `docker-compose` is here")
    done = subprocess.run([*cli, "-f", str(REPO / "docker-compose.yml"), "config", "-q"], check=False, cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def dask_flags(subcommand: str) -> set[str]:
    """The options of ``dask <subcommand>`` (scheduler, worker), from its --help."""
    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask, "no dask command: dask[distributed] is a dependency"
    done = subprocess.run([dask, subcommand, "--help"], check=True, capture_output=True, text=True, timeout=120)
    return set(re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", done.stdout))


def check_dask_args(args: list[str], where: str) -> None:
    assert args and args[0] in ("scheduler", "worker"), f"{where}: `dask {shlex.join(args)}` is neither a scheduler nor a worker"
    unknown = {a.split("=")[0] for a in args[1:] if a.startswith("--")} - dask_flags(args[0])
    assert not unknown, f"{where}: `dask {args[0]}` has no {sorted(unknown)}"


def dask_endpoint(args: list[str]) -> tuple[str, int]:
    """A worker's scheduler (host, port), or a scheduler's own listening port (host "")."""
    if args[0] == "worker":
        proto, host, port = endpoint(args[1].replace("://", "/"))
        assert proto == "tcp"
        return host, port
    return "", int(args[args.index("--port") + 1])


def test_compose_runs_a_dask_cluster_for_surveys_from_the_stacklsh_image():
    assert DASK_SERVICES, "no Dask scheduler and workers in docker-compose.yml"
    images = {SERVICES[name].get("image") for name in STACKLSH_SERVICES + DASK_SERVICES}
    assert len(images) == 1, f"the Dask services should run the stacklsh image, not {images}"
    roles = {name: [str(a) for a in SERVICES[name]["command"]] for name in DASK_SERVICES}
    for name, args in roles.items():
        check_dask_args(args, f"docker-compose.yml service {name}")
        assert "survey" in SERVICES[name].get("profiles", []), f"{name} starts with the fleet: it belongs to the survey profile"
    (scheduler,) = [n for n, a in roles.items() if a[0] == "scheduler"]
    workers = [n for n, a in roles.items() if a[0] == "worker"]
    assert workers
    for name in workers:
        assert dask_endpoint(roles[name]) == (scheduler, dask_endpoint(roles[scheduler])[1]), f"{name} does not reach the scheduler where it listens"
        mounts = {target: source for _, source, target in compose_mounts(name)}
        assert "/survey" in mounts and mounts.get(NUMBA_CACHE_DIR) == "numba-cache", f"{name} must mount the survey and the JIT cache"
        assert "--nthreads" in roles[name] and roles[name][roles[name].index("--nthreads") + 1] == "1", "a worker labels one tile at a time"


# -- Prometheus --------------------------------------------------------------------------------
PROMETHEUS = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())


def test_prometheus_scrapes_every_compose_process_by_service_name():
    targets = scrape_targets(PROMETHEUS)
    for host, port in targets:
        assert host in SERVICES, f"scrape target {host}:{port} is not a compose service"
    workers = [n for n in STACKLSH_SERVICES if parse(compose_args(n), n).command != "router"]
    for service in workers:
        args = parse(compose_args(service), service)
        port = metrics_port(args)
        assert port, f"{service} serves no metrics (--metrics-port)"
        assert args.command == "gateway" or args.metrics_host == "0.0.0.0", f"{service}: Prometheus scrapes it by service name, so --metrics-host 0.0.0.0"
        job = targets.get((service, port))
        assert job is not None, f"{service} (metrics on :{port}) is not scraped"
        assert job["job_name"] == JOB_OF_ROLE[args.command]
        assert job.get("metrics_path", "/metrics") == "/metrics"
    assert {host for host, _ in targets} == set(workers), "Prometheus scrapes something that is no stacklsh worker"
    assert PROMETHEUS["rule_files"] == ["alerts.yml"]
    assert (DEPLOY / "prometheus" / "alerts.yml").is_file()
    assert host_file_behind("prometheus", "/etc/prometheus/prometheus.yml") == DEPLOY / "prometheus" / "prometheus.yml"


def test_the_alert_rules():
    doc = yaml.safe_load((DEPLOY / "prometheus" / "alerts.yml").read_text())
    rules = {rule["alert"]: rule for group in doc["groups"] for rule in group["rules"] if "alert" in rule}
    assert ALERTS <= set(rules), f"missing alerts {sorted(ALERTS - set(rules))}"
    for name, rule in rules.items():
        assert re.fullmatch(r"\d+[smh]", str(rule.get("for", ""))), f"{name} has no `for`"
        assert rule["labels"]["severity"] in ("info", "warning", "critical")
        assert rule["annotations"]["summary"]
        check_expr(rule["expr"], f"alert {name}")
    assert "stacklsh_scan_latency_seconds_bucket" in rules["ScanLatencyP99OverBudget"]["expr"]
    assert "0.99" in rules["ScanLatencyP99OverBudget"]["expr"]
    assert "stacklsh_scans_dropped_total" in rules["ScansDropped"]["expr"]
    assert re.search(r'up\{job="learners"\}\s*==\s*0', rules["LearnerDown"]["expr"])
    assert "stacklsh_snapshot_age_seconds" in rules["SnapshotStale"]["expr"]
    assert 'stacklsh_fleet_workers{state="silent"}' in rules["WorkerSilent"]["expr"] and 'state="gone"' in rules["WorkerGone"]["expr"]
    scraped_jobs = {job["job_name"] for job in PROMETHEUS["scrape_configs"]}
    assert "learners" in scraped_jobs


needs_promtool = pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool is not on PATH")


@needs_promtool
def test_promtool_accepts_the_config_and_the_rules():
    for args in (["check", "config", "deploy/prometheus/prometheus.yml"], ["check", "rules", "deploy/prometheus/alerts.yml"]):
        done = subprocess.run(["promtool", *args], check=False, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, f"promtool {' '.join(args)}:\n{done.stdout}{done.stderr}"


# -- Grafana ------------------------------------------------------------------------------------
DASHBOARD = json.loads((DEPLOY / "grafana" / "dashboards" / "stacklsh.json").read_text())


def dashboard_panels(panels=None):
    for panel in DASHBOARD["panels"] if panels is None else panels:
        yield panel
        yield from dashboard_panels(panel.get("panels", []))


def test_grafana_is_provisioned_with_prometheus_and_the_dashboard():
    sources = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())["datasources"]
    (source,) = [s for s in sources if s["type"] == "prometheus"]
    assert source["uid"] == "prometheus" and source["url"] == "http://prometheus:9090"
    assert "prometheus" in SERVICES
    providers = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/stacklsh.yml").read_text())["providers"]
    (provider,) = providers
    assert provider["type"] == "file" and provider["options"]["path"] == "/var/lib/grafana/dashboards"
    assert host_file_behind("grafana", "/var/lib/grafana/dashboards/stacklsh.json") == DEPLOY / "grafana/dashboards/stacklsh.json"
    assert host_file_behind("grafana", "/etc/grafana/provisioning/datasources/prometheus.yml") == DEPLOY / "grafana/provisioning/datasources/prometheus.yml"


def test_every_dashboard_metric_is_exported():
    used: set[str] = set()
    ids = []
    for panel in dashboard_panels():
        ids.append(panel["id"])
        if panel["type"] == "row":
            continue
        assert panel["targets"], f"panel {panel['title']!r} has no query"
        for target in panel["targets"]:
            assert target["datasource"]["uid"] == "prometheus", panel["title"]
            used |= check_expr(target["expr"], f"panel {panel['title']!r}")
        assert panel["datasource"]["uid"] == "prometheus"
    assert len(ids) == len(set(ids)), "panel ids are not unique"
    wanted = {"stacklsh_stage_seconds_bucket", "stacklsh_scan_latency_seconds_bucket", "stacklsh_points_classified_total",
              "stacklsh_points_trained_total", "stacklsh_scans_dropped_total", "stacklsh_messages_rejected_total",
              "stacklsh_snapshot_age_seconds", "stacklsh_learners_alive", "stacklsh_model_version", "stacklsh_queue_depth", "up"}
    assert wanted <= used, f"the dashboard shows nothing of {sorted(wanted - used)}"


def test_the_dashboard_has_the_latency_quantiles_and_every_stage():
    exprs = [t["expr"] for p in dashboard_panels() for t in p.get("targets", [])]
    for histogram, by in (("stacklsh_stage_seconds_bucket", "stage"), ("stacklsh_scan_latency_seconds_bucket", "entry")):
        quantiles = {m for e in exprs if histogram in e for m in re.findall(r"histogram_quantile\(([\d.]+)", e)}
        assert quantiles == {"0.5", "0.95", "0.99"}, histogram
        assert all(re.search(rf"by \(le, {by}\)", e) for e in exprs if histogram in e)
    (stage,) = [v for v in DASHBOARD["templating"]["list"] if v["name"] == "stage"]
    assert stage["query"].split(",") == list(STAGES)
    assert any(p.get("repeat") == "stage" for p in dashboard_panels())
    assert any('up{job="learners"}' in e for e in exprs)


# -- Zenoh -------------------------------------------------------------------------------------
def load(path: Path) -> zenoh.Config:
    return zenoh.Config.from_file(str(path))


def get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def round_trip(locator: str, client_file: Path, key: str, publisher_file: Path, publisher_locator: str, wait: float = 3) -> list[bytes]:
    """What a subscriber (opened from ``client_file``, at ``locator``) gets of a put on ``key``
    within ``wait`` seconds, the publisher opened from ``publisher_file`` at ``publisher_locator``:
    the put again every 0.1 s until the first arrives (the subscription may not have crossed
    the mesh yet when the first goes out), the rest of them dropped."""
    got = []
    with zenoh.open(zenoh_config(mode="client", connect=[locator], file=str(client_file))) as sub_session:
        sub = sub_session.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
        with zenoh.open(zenoh_config(mode="client", connect=[publisher_locator], file=str(publisher_file))) as pub_session:
            deadline = time.monotonic() + wait
            while not got and time.monotonic() < deadline:
                pub_session.put(key, b"hello")
                time.sleep(0.1)
        sub.undeclare()
    return got[:1]


def refused(locator: str, client_file: Path) -> bool:
    try:
        with zenoh.open(zenoh_config(mode="client", connect=[locator], file=str(client_file))):
            return False
    except zenoh.ZError:
        return True


def edited(config: Path, out: Path, edit) -> Path:
    """A copy of a JSON bus config, ``edit`` applied to its document."""
    doc = json.loads(config.read_text())
    edit(doc)
    out.write_text(json.dumps(doc))
    return out


def test_the_deployed_mesh_is_closed_and_encrypted(tmp_path):
    """The mesh `stacklsh bus-credentials --mesh` writes, on loopback (its routers at
    localhost:<port>): the roles' rows and parts cross it from router to router; a client's
    learn rows and model parts do not; no client gets in without a certificate, its password,
    or over plain TCP."""
    ports = dict(zip(ROUTERS, (free_port() for _ in ROUTERS)))
    folder = tmp_path / "bus"
    bus = write_deploy_mesh(folder, {name: f"localhost:{port}" for name, port in ports.items()}, f"tls/localhost:{ports[ROUTERS[-1]]}",
                            mount=str(folder.resolve()))
    first, last = (f"tls/localhost:{ports[name]}" for name in (ROUTERS[0], ROUTERS[-1]))
    hasher, learner, client, operator = (bus.client(role) for role in ("hasher", "learner", "client", "operator"))
    with contextlib.ExitStack() as routers:
        for name in ROUTERS:
            routers.enter_context(zenoh.open(load(bus.router(name))))
        deadline = time.monotonic() + 20  # the later routers connect to the earlier ones as they come up
        while not round_trip(first, learner, "pcc/learn/3", hasher, last, wait=1):
            assert time.monotonic() < deadline, f"the hasher's learn rows never crossed the mesh from {ROUTERS[-1]} to {ROUTERS[0]}"
        assert round_trip(last, hasher, "pcc/model/shard/0", learner, first) == [b"hello"]
        assert round_trip(first, learner, "pcc/model/bootstrap", bus.local("operator"), last) == [b"hello"]
        for listener, key in ((learner, "pcc/learn/3"), (hasher, "pcc/model/shard/0"), (hasher, "pcc/model/encoding"), (learner, "pcc/model/bootstrap")):
            assert round_trip(first, listener, key, client, last, wait=1) == [], f"a client's put on {key} crossed the mesh"

        def no_password(doc):
            del doc["transport"]["auth"]

        def wrong_password(doc):
            doc["transport"]["auth"]["usrpwd"]["password"] = "wrong"

        def no_certificate(doc):
            tls = doc["transport"]["link"]["tls"]
            tls.update(enable_mtls=False)
            del tls["connect_certificate"], tls["connect_private_key"]

        def plain_tcp(doc):
            del doc["transport"]["link"]

        for name, edit in (("no_password", no_password), ("wrong_password", wrong_password), ("no_certificate", no_certificate)):
            assert refused(last, edited(operator, tmp_path / f"{name}.json", edit)), f"a client with {name} got in"
        assert refused(last.replace("tls/", "tcp/"), edited(operator, tmp_path / "tcp.json", plain_tcp)), "a plain TCP client got in"


def test_the_deployed_access_control_is_the_closed_bus_of_pcc(written_bus):
    """Every router's rules are worker.buspolicy's of the prefix pcc, which `stacklsh up --closed-bus` runs, and the other routers'."""
    for name in ROUTERS:
        made = zenoh.Config()
        made.insert_json5("access_control", json.dumps(access_control("pcc", routers=[r for r in ROUTERS if r != name])))
        assert get(load(written_bus.router(name)), "access_control") == get(made, "access_control")
        assert get(load(written_bus.router(name)), "transport/link/protocols") == ["tls"], "the routers speak TLS only"


# -- Kubernetes --------------------------------------------------------------------------------
def k8s(kind: str, name: str | None = None) -> list[dict]:
    return [d for d in K8S_DOCS if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]


def container_id(doc, container) -> str:
    return f"{doc['kind']}/{doc['metadata']['name']}/{container['name']}"


def test_kustomization_lists_every_manifest():
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    listed = kustomization["resources"]
    assert sorted(listed) == sorted(p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")
    assert {"namespace.yaml", "router.yaml", "learners.yaml", "hashers.yaml", "gateway.yaml", "prometheus.yaml"} <= set(listed)
    assert kustomization["namespace"] == k8s("Namespace")[0]["metadata"]["name"]
    assert any(i["name"] == "stacklsh" for i in kustomization.get("images", []))
    for doc in K8S_DOCS:
        assert doc.get("apiVersion") and doc["metadata"].get("name"), doc


@pytest.mark.parametrize("doc,container", STACKLSH_CONTAINERS, ids=[container_id(d, c) for d, c in STACKLSH_CONTAINERS])
def test_every_k8s_container_args_is_a_real_stacklsh_command(doc, container, written_bus):
    assert "command" not in container, "the image's ENTRYPOINT is stacklsh: give args only"
    args = parse([str(a) for a in container["args"]], container_id(doc, container))
    pod = doc["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    claims = {c["metadata"]["name"] for c in doc["spec"].get("volumeClaimTemplates", [])}
    mounts = container.get("volumeMounts", [])

    def mounted(path: str) -> str:
        """The key of the Secret `stacklsh-bus` behind ``path``."""
        mount = next((m for m in mounts if PurePosixPath(m["mountPath"]) in PurePosixPath(path).parents), None)
        assert mount is not None, f"{path} is not mounted"
        volume, name = volumes[mount["name"]], str(PurePosixPath(path).relative_to(mount["mountPath"]))
        assert volume["secret"]["secretName"] == "stacklsh-bus"
        (key,) = [i["key"] for i in volume["secret"]["items"] if i["path"] == name]
        assert key in BUS_FILES, f"{path}: the Secret stacklsh-bus has no {key} (stacklsh bus-credentials --mesh)"
        return key

    name = doc["metadata"]["name"]
    config = args.config if args.command == "router" else args.zenoh_config
    assert config and mounted(config) == config_of(args, BUS, name).name, "not its own bus config"
    for path in named_files(config_of(args, written_bus, name)):
        assert mounted(str(path)) == path.name, f"{path}, which its bus config names, is not its file of the Secret"
    if args.command != "router":
        for _proto, host, port in map(endpoint, args.connect or []):
            (service,) = k8s("Service", host)
            assert port in [p["port"] for p in service["spec"]["ports"]]
            routers = [d for d in k8s("Deployment") if service["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()]
            assert sorted(d["metadata"]["name"] for d in routers) == ROUTERS, f"{host}:{port} is not every router"
    if args.command == "learner":
        assert doc["kind"] == "StatefulSet" and doc["spec"]["replicas"] == 1
        state = [m for m in mounts if m["mountPath"] == args.state_dir]
        assert state and state[0]["name"] in claims, "a learner's --state-dir must be a PersistentVolumeClaim"
    if args.command == "gateway":
        assert args.http.startswith("0.0.0.0:")
        env = {e["name"]: e for e in container.get("env", [])}
        assert "secretKeyRef" in env["STACKLSH_API_TOKEN"]["valueFrom"], "the API token comes from a Secret"
        assert env["STACKLSH_GATEWAY_GUARD_CLASSIFY"]["value"] == "true", "classify is guarded by the token too"
    port = metrics_port(args)
    if port:
        assert port in [p["containerPort"] for p in container.get("ports", [])]
        assert args.command == "gateway" or args.metrics_host == "0.0.0.0", "Prometheus scrapes it by Service, so --metrics-host 0.0.0.0"


K8S_WORKERS = [(d, c) for d, c in STACKLSH_CONTAINERS if c["args"][0] != "router"]


@pytest.mark.parametrize("doc,container", K8S_WORKERS, ids=[container_id(d, c) for d, c in K8S_WORKERS])
def test_every_k8s_worker_keeps_its_jit_cache_while_its_pod_lives(doc, container):
    volumes = {v["name"]: v for v in doc["spec"]["template"]["spec"]["volumes"]}
    (mount,) = [m for m in container["volumeMounts"] if m["mountPath"] == NUMBA_CACHE_DIR]
    assert "emptyDir" in volumes[mount["name"]], f"{container_id(doc, container)}: {NUMBA_CACHE_DIR} is not an emptyDir"


def test_k8s_shards_and_members_cover_the_codes_and_clouds():
    parsed = [parse([str(a) for a in c["args"]], container_id(d, c)) for d, c in STACKLSH_CONTAINERS]
    assert {a.command for a in parsed} == {"router", "learner", "trainlog", "hasher", "gateway"}
    for role, attr in (("learner", "shard"), ("hasher", "member")):
        fractions = sorted(getattr(a, attr) for a in parsed if a.command == role and (getattr(a, "role", None) or "codes") == "codes")
        n = int(fractions[0].split("/")[1])
        assert fractions == [f"{i}/{n}" for i in range(n)] and n >= 2, f"{role}s: {fractions}"
    assert sum(1 for a in parsed if a.command == "learner" and a.role == "context") == 1


def test_k8s_routers_are_the_compose_routers_each_behind_its_own_service():
    """One `stacklsh bus-credentials --mesh` serves both: the same router names, each reached by its name."""
    routers = [d for d, c in STACKLSH_CONTAINERS if c["args"][0] == "router"]
    assert sorted(d["metadata"]["name"] for d in routers) == ROUTERS
    for doc in routers:
        (service,) = k8s("Service", doc["metadata"]["name"])
        assert service["spec"]["selector"].items() <= doc["spec"]["template"]["metadata"]["labels"].items()
        assert [d["metadata"]["name"] for d in routers if service["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()] == [doc["metadata"]["name"]]


def test_k8s_config_maps_are_the_files_of_deploy():
    (prom_cm,) = k8s("ConfigMap", "prometheus")
    assert prom_cm["data"]["alerts.yml"] == (DEPLOY / "prometheus" / "alerts.yml").read_text()


def test_k8s_prometheus_scrapes_every_process():
    (prom_cm,) = k8s("ConfigMap", "prometheus")
    config = yaml.safe_load(prom_cm["data"]["prometheus.yml"])
    assert config["rule_files"] == ["alerts.yml"]
    targets = scrape_targets(config)
    scraped = set()
    for doc, container in STACKLSH_CONTAINERS:
        args = parse([str(a) for a in container["args"]], container_id(doc, container))
        port = metrics_port(args)
        if args.command == "router":
            continue
        name = doc["metadata"]["name"]
        if doc["kind"] == "StatefulSet":
            hosts = [f"{name}-{i}.{doc['spec']['serviceName']}" for i in range(doc["spec"]["replicas"])]
            assert k8s("Service", doc["spec"]["serviceName"])[0]["spec"]["clusterIP"] == "None"
        else:
            labels = doc["spec"]["template"]["metadata"]["labels"]
            services = [s for s in k8s("Service") if s["spec"].get("selector") and s["spec"]["selector"].items() <= labels.items()
                        and (s["metadata"]["name"], port) in targets]
            assert len(services) == 1, f"{name}: no single Service scraped on :{port}"
            hosts = [services[0]["metadata"]["name"]]
        for host in hosts:
            job = targets.get((host, port))
            assert job is not None, f"{name} is not scraped at {host}:{port}"
            assert job["job_name"] == JOB_OF_ROLE[args.command]
            scraped.add((host, port))
    assert scraped == set(targets), f"scraped but no such process: {sorted(set(targets) - scraped)}"


def test_k8s_runs_a_dask_cluster_for_surveys_on_a_shared_volume():
    assert DASK_CONTAINERS, "no Dask scheduler and workers in the manifests"
    by_role = {}
    for doc, container in DASK_CONTAINERS:
        args = [str(a) for a in container["args"]]
        check_dask_args(args, container_id(doc, container))
        by_role.setdefault(args[0], []).append((doc, container, args))
    (scheduler,) = by_role["scheduler"]
    for doc, container, args in by_role["worker"]:
        host, port = dask_endpoint(args)
        (service,) = k8s("Service", host)
        assert port in [p["port"] for p in service["spec"]["ports"]]
        assert service["spec"]["selector"].items() <= scheduler[0]["spec"]["template"]["metadata"]["labels"].items(), f"{host} is not the scheduler"
        volumes = {v["name"]: v for v in doc["spec"]["template"]["spec"]["volumes"]}
        (survey,) = [m for m in container["volumeMounts"] if m["mountPath"] == "/survey"]
        (claim,) = k8s("PersistentVolumeClaim", volumes[survey["name"]]["persistentVolumeClaim"]["claimName"])
        assert claim["spec"]["accessModes"] == ["ReadWriteMany"], "every worker reads and writes the survey at once"
        assert doc["spec"]["replicas"] >= 2


@needs_promtool
def test_promtool_accepts_the_k8s_prometheus_config(tmp_path):
    (prom_cm,) = k8s("ConfigMap", "prometheus")
    for name, text in prom_cm["data"].items():
        (tmp_path / name).write_text(text)
    done = subprocess.run(["promtool", "check", "config", str(tmp_path / "prometheus.yml")], check=False, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl is not on PATH")
def test_kustomize_renders_the_manifests():
    done = subprocess.run(["kubectl", "kustomize", str(K8S)], check=False, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rendered = [d for d in yaml.safe_load_all(done.stdout) if d]
    assert len(rendered) == len(K8S_DOCS)
    assert all(d["metadata"].get("namespace") == "stacklsh" for d in rendered if d["kind"] != "Namespace")


# -- the image -----------------------------------------------------------------------------------
def test_the_dockerfile_builds_a_non_root_stacklsh_image():
    text = (REPO / "Dockerfile").read_text()
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    assert lines[0] == "FROM python:3.11-slim"
    assert 'ENTRYPOINT ["stacklsh"]' in lines
    user = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert user and user[-1].split(":")[0] not in ("root", "0")
    assert re.search(r"NUMBA_CACHE_DIR=(\S+)", text)
    assert "pip install --no-cache-dir" in text
    for line in lines:
        if line.startswith("COPY ") and "--from" not in line:
            for source in line.split()[1:-1]:
                assert source == "." or (REPO / source).exists(), f"COPY {source}: no such file"
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert pyproject["project"]["scripts"]["stacklsh"] == "cli.main:command"
    ignored = {line.strip() for line in (REPO / ".dockerignore").read_text().splitlines() if line.strip() and not line.startswith("#")}
    assert {".venv", ".git", "state", "**/*.slh", "deploy"} <= ignored, "deploy/bus holds the passwords and keys: never in the image"
    assert {"bench", "tests"} <= ignored, "the benchmarks and tests are not shipped"
    needed = {"pyproject.toml", "README.md", *pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    assert not {n.rstrip("*") for n in needed} & ignored, "the image needs what .dockerignore leaves out"


def test_the_sensor_config_reconnects_as_the_fleets_clients_do_and_reaches_a_router():
    # the README's "Connecting a sensor" gives this file to a sensor: the same retry as the
    # project's own clients, no multicast, and it really reaches a router at its endpoint
    from worker.bus import RECONNECT
    from worker.localfleet import free_port

    cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "sensor.json5"))
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/retry")) == RECONNECT
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    got = []
    with open_router([endpoint]) as router:
        router.declare_subscriber("pcc/scan/**", lambda sample: got.append(sample.payload.to_bytes()))
        with zenoh.open(cfg) as sensor:
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:
                sensor.put("pcc/scan/lidar", b"a scan")
                time.sleep(0.05)
    assert got and got[0] == b"a scan"
