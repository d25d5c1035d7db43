"""deploy/, docker-compose.yml and the Dockerfile, checked without a Docker engine or a cluster.

What can be checked is: the files parse; every command of a stacklsh container is a real
subcommand with real flags; every mounted file exists; Prometheus scrapes every process on its
real metrics port; every metric on the dashboard and in the alerts is one the fleet exports
(worker/metrics.py); the Zenoh configs load, scouting off, and their commented TLS and
user/password sections load too once uncommented, and work between a router and clients on
loopback. Where the tools are on PATH, promtool checks the Prometheus files, `docker compose`
(or docker-compose) validates the compose file and `kubectl kustomize` renders the manifests;
the tests that need them skip otherwise.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import re
import shlex
import shutil
import socket
import subprocess
import time
import tomllib
from pathlib import Path, PurePosixPath

import pytest
import yaml
import zenoh

from cli.main import build_parser, main
from trainer.certs import make_certificates
from worker.bus import zenoh_config
from worker.closedbus import ROLES, ClosedBus, access_control, write_closed_bus
from worker.metrics import STAGES

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES: dict = COMPOSE["services"]
#: the services that run the stacklsh image (built from the repository)
STACKLSH_SERVICES = sorted(name for name, svc in SERVICES.items() if "build" in svc)
K8S_DOCS = [doc for path in sorted(K8S.glob("*.yaml")) if path.name != "kustomization.yaml"
            for doc in yaml.safe_load_all(path.read_text()) if doc]
WORKLOAD_KINDS = ("Deployment", "StatefulSet", "DaemonSet", "Job")
#: the job each role is scraped under (the alerts name them)
JOB_OF_ROLE = {"gateway": "gateway", "hasher": "hashers", "learner": "learners", "trainlog": "trainlog"}
REQUIRED_SERVICES = {"router", "learner-0", "learner-1", "learner-context", "trainlog", "hasher-0", "hasher-1", "gateway", "prometheus", "grafana"}
ALERTS = {"ScanLatencyP99OverBudget", "ScansDropped", "LearnerDown", "SnapshotStale", "LearningLag", "TrainingLogDown"}
#: `stacklsh bus-credentials deploy/bus` writes the closed bus's files there; they hold the
#: passwords, so they are not in git
BUS = ClosedBus(DEPLOY / "bus")
BUS_FILES = {BUS.dictionary.name, *(BUS.client(role).name for role in ROLES)}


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


STACKLSH_CONTAINERS = [(doc, c) for doc, c in k8s_containers() if is_stacklsh_image(c["image"])]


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
    """The closed bus's role of a stacklsh process (worker/closedbus.py)."""
    if args.command == "learner":
        return "context" if args.role == "context" else "learner"
    return args.command


def generated(path: Path) -> bool:
    """Whether ``path`` is one of the files `stacklsh bus-credentials deploy/bus` writes."""
    return path.parent == BUS.folder and path.name in BUS_FILES


def test_bus_credentials_writes_the_files_deploy_takes(tmp_path):
    out = tmp_path / "bus"
    assert main(["bus-credentials", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == BUS_FILES | {BUS.router.name}
    assert "deploy/bus/" in (REPO / ".gitignore").read_text().splitlines(), "the passwords stay out of git"


def compose_mounts(service: str) -> list[tuple[str, str, str]]:
    """(kind, source, target) of a compose service's volumes: kind is bind or volume."""
    out = []
    for entry in SERVICES[service].get("volumes", []):
        if isinstance(entry, dict):
            kind, source, target = entry.get("type", "volume"), entry.get("source", ""), entry["target"]
        else:
            source, target = entry.split(":")[:2]
            kind = "bind" if source.startswith((".", "/", "~")) else "volume"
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


def uncomment(text: str, tag: str) -> str:
    """The JSON5 text with the ``// >>> tag`` ... ``// <<< tag`` sections uncommented, the way
    deploy/README.md says: delete the ``// `` at the start of each of their lines."""
    out, inside = [], False
    for line in text.splitlines():
        stripped = line.strip()
        if stripped in (f"// >>> {tag}", f"// <<< {tag}"):
            inside = stripped.startswith("// >>>")
            out.append(line)
            continue
        if inside and stripped.startswith("// "):
            line = line.replace("// ", "", 1)
        out.append(line)
    assert not inside, f"section {tag} is not closed"
    return "\n".join(out) + "\n"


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
def test_every_compose_command_is_a_real_stacklsh_command(service):
    args = parse(compose_args(service), f"docker-compose.yml service {service}")
    assert args.command in ("router", "learner", "trainlog", "hasher", "gateway")
    if args.command != "router":
        for locator in args.connect or []:
            _, host, _ = endpoint(locator)
            assert host in SERVICES and parse(compose_args(host), host).command == "router", f"{service} connects to {locator}, which is not the router"
    for path in filter(None, (getattr(args, "config", None), getattr(args, "zenoh_config", None))):
        source = host_file_behind(service, path)
        assert source is not None and (source.is_file() or generated(source)), f"{service}: {path} is not mounted from a file of the repository"
    if args.command != "router":
        assert args.zenoh_config and host_file_behind(service, args.zenoh_config) == BUS.client(bus_role(args)), f"{service} has not its role's credentials"


def test_compose_router_has_its_dictionary():
    router = parse(compose_args("router"), "router")
    dictionary = get(load(host_file_behind("router", router.config)), "transport/auth/usrpwd/dictionary_file")
    assert host_file_behind("router", dictionary) == BUS.dictionary


def test_compose_clients_reach_the_router_where_it_listens():
    router = parse(compose_args("router"), "router")
    listens = router.listen or get(load(host_file_behind("router", router.config)), "listen/endpoints")
    listening = {(proto, port) for proto, _, port in map(endpoint, listens)}
    for service in STACKLSH_SERVICES:
        args = parse(compose_args(service), service)
        if args.command == "router":
            continue
        assert args.connect, f"{service} names no router (--connect)"
        for proto, _, port in map(endpoint, args.connect):
            assert (proto, port) in listening, f"{service} connects over {proto} to :{port}; the router listens on {sorted(listening)}"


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
        for kind, source, target in compose_mounts(service):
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
ZENOH = {"router": DEPLOY / "zenoh" / "router.json5", "client": DEPLOY / "zenoh" / "client.json5"}


def load(path: Path) -> zenoh.Config:
    return zenoh.Config.from_file(str(path))


def get(cfg: zenoh.Config, key: str):
    return json.loads(cfg.get_json(key))


@pytest.mark.parametrize("mode", sorted(ZENOH))
def test_the_zenoh_configs_load_with_scouting_off(mode):
    cfg = load(ZENOH[mode])
    assert get(cfg, "mode") == mode
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "scouting/gossip/enabled") is False
    if mode == "router":
        assert get(cfg, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    else:
        assert get(cfg, "connect/endpoints") == ["tcp/router:7447"]


@pytest.mark.parametrize("mode", sorted(ZENOH))
def test_the_commented_tls_and_password_sections_load_once_uncommented(mode, tmp_path):
    """The router's user/password is on (the bus is closed), its TLS commented; the client's both commented."""
    text = ZENOH[mode].read_text()
    for tag in ("tls", "usrpwd") if mode == "client" else ("tls",):
        assert f"// >>> {tag}" in text, f"{mode}.json5 has no commented {tag} section"
    if mode == "router":
        assert "// >>> usrpwd" not in text and get(load(ZENOH[mode]), "transport/auth/usrpwd/dictionary_file")
        assert get(load(ZENOH[mode]), "access_control/enabled") is True
    path = tmp_path / f"{mode}.json5"
    path.write_text(uncomment(uncomment(text, "tls"), "usrpwd"))
    cfg = load(path)  # a misspelt key is an error here
    tls = get(cfg, "transport/link/tls")
    assert tls["root_ca_certificate"] and tls["enable_mtls"] is True
    if mode == "router":
        assert tls["listen_private_key"] and tls["listen_certificate"]
        assert "tls/0.0.0.0:7447" in get(cfg, "listen/endpoints")
        assert get(cfg, "transport/auth/usrpwd/dictionary_file")
    else:
        assert tls["connect_private_key"] and tls["connect_certificate"]
        assert "tls/router:7447" in get(cfg, "connect/endpoints")
        assert get(cfg, "transport/auth/usrpwd/user") in ROLES and get(cfg, "transport/auth/usrpwd/password")
    assert get(cfg, "scouting/multicast/enabled") is False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def secured(mode: str, tags: tuple[str, ...], folder: Path, replace: dict[str, str] | None = None) -> Path:
    """deploy/zenoh/<mode>.json5 with the sections ``tags`` on and the example paths pointed at ``folder``."""
    text = ZENOH[mode].read_text()
    for tag in tags:
        text = uncomment(text, tag)
    text = text.replace("/etc/stacklsh/tls/", f"{folder}/").replace("/etc/stacklsh/bus/credentials.txt", f"{folder}/credentials.txt")
    for old, new in (replace or {}).items():
        assert old in text
        text = text.replace(old, new)
    path = folder / f"{mode}-{'-'.join(tags)}-{len(list(folder.glob('*.json5')))}.json5"
    path.write_text(text)
    return path


def round_trip(locator: str, client_file: Path, key: str = "pcc/model/bootstrap", publisher_file: Path | None = None, wait: float = 3) -> list[bytes]:
    """What a subscriber gets of one put on ``key`` within ``wait`` seconds, the subscriber
    opened from ``client_file``, the publisher from ``publisher_file`` (default: the same)."""
    got = []
    with zenoh.open(zenoh_config(mode="client", connect=[locator], file=str(client_file))) as sub_session:
        sub = sub_session.declare_subscriber(key, lambda sample: got.append(sample.payload.to_bytes()))
        with zenoh.open(zenoh_config(mode="client", connect=[locator], file=str(publisher_file or client_file))) as pub_session:
            time.sleep(0.2)
            pub_session.put(key, b"hello")
            deadline = time.monotonic() + wait
            while not got and time.monotonic() < deadline:
                time.sleep(0.05)
        sub.undeclare()
    return got


def refused(locator: str, client_file: Path) -> bool:
    try:
        with zenoh.open(zenoh_config(mode="client", connect=[locator], file=str(client_file))):
            return False
    except zenoh.ZError:
        return True


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not on PATH")
def test_tls_mtls_and_password_work_between_a_router_and_clients(tmp_path):
    """The README's recipe on loopback: a router with TLS on and clients with both sections on
    talk (the operator, whose role puts and hears model/bootstrap); a client without a
    certificate, over plain TCP, or with a wrong password is refused."""
    make_certificates(tmp_path)
    (tmp_path / "credentials.txt").write_text("operator:change-me\n")
    both = ("tls", "usrpwd")
    operator = {'user: "client"': 'user: "operator"'}
    router_file = secured("router", ("tls",), tmp_path)
    locator = f"tls/localhost:{free_port()}"
    # --listen replaces the file's endpoints, as `stacklsh router --listen` does
    with zenoh.open(zenoh_config(mode="router", listen=[locator], file=str(router_file))):
        assert round_trip(locator, secured("client", both, tmp_path, operator)) == [b"hello"]
        no_cert = secured("client", both, tmp_path, {**operator, "enable_mtls: true": "enable_mtls: false",
                                                     'connect_private_key: "': '// connect_private_key: "',
                                                     'connect_certificate: "': '// connect_certificate: "'})
        assert refused(locator, no_cert), "a client without a certificate got in"
        wrong = secured("client", both, tmp_path, {**operator, 'password: "change-me"': 'password: "wrong"'})
        assert refused(locator, wrong), "a client with a wrong password got in"
        assert refused(locator, secured("client", ("tls",), tmp_path)), "a client without a password got in"
        assert refused(locator.replace("tls/", "tcp/"), ZENOH["client"]), "a plain TCP client got in"


def test_the_deployed_access_control_is_the_closed_bus_of_pcc():
    """deploy/zenoh/router.json5's rules are worker.closedbus's, which `stacklsh up --closed-bus` runs."""
    made = zenoh.Config()
    made.insert_json5("access_control", json.dumps(access_control("pcc")))
    assert get(load(ZENOH["router"]), "access_control") == get(made, "access_control")


def test_the_deployed_router_closes_the_bus(tmp_path):
    """deploy/zenoh/router.json5 on loopback with the files of `stacklsh bus-credentials`: no
    client gets in without a password; a scan (client) role cannot put learn rows or model
    parts; the hasher's learn rows reach the learners and the learners' parts the hashers."""
    bus = write_closed_bus(tmp_path / "bus", "tcp/0.0.0.0:7447", "tcp/router:7447")
    router_file = tmp_path / "router.json5"
    router_file.write_text(ZENOH["router"].read_text().replace("/etc/stacklsh/bus/credentials.txt", str(bus.dictionary)))
    locator = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=[locator], file=str(router_file))):
        assert refused(locator, ZENOH["client"]), "a client without a password got in"
        hasher, learner, client = bus.client("hasher"), bus.client("learner"), bus.client("client")
        assert round_trip(locator, hasher, "pcc/scan/lidar", client) == [b"hello"]
        for listener, key in ((learner, "pcc/learn/3"), (hasher, "pcc/model/shard/0"), (hasher, "pcc/model/encoding"), (learner, "pcc/model/bootstrap")):
            assert round_trip(locator, listener, key, client, wait=1) == [], f"a client's put on {key} got through"
        assert round_trip(locator, learner, "pcc/learn/3", hasher) == [b"hello"]
        assert round_trip(locator, hasher, "pcc/model/shard/0", learner) == [b"hello"]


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
def test_every_k8s_container_args_is_a_real_stacklsh_command(doc, container):
    assert "command" not in container, "the image's ENTRYPOINT is stacklsh: give args only"
    args = parse([str(a) for a in container["args"]], container_id(doc, container))
    pod = doc["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    claims = {c["metadata"]["name"] for c in doc["spec"].get("volumeClaimTemplates", [])}
    mounts = container.get("volumeMounts", [])

    def mounted(path: str) -> str:
        """The ConfigMap's text of ``path``, or the key of the Secret `stacklsh-bus` behind it."""
        mount = next((m for m in mounts if PurePosixPath(m["mountPath"]) in PurePosixPath(path).parents), None)
        assert mount is not None, f"{path} is not mounted"
        volume, name = volumes[mount["name"]], str(PurePosixPath(path).relative_to(mount["mountPath"]))
        if "secret" in volume:
            assert volume["secret"]["secretName"] == "stacklsh-bus"
            (key,) = [i["key"] for i in volume["secret"]["items"] if i["path"] == name]
            assert key in BUS_FILES, f"{path}: the Secret stacklsh-bus has no {key} (stacklsh bus-credentials)"
            return key
        (cm,) = k8s("ConfigMap", volume["configMap"]["name"])
        assert name in cm["data"], f"ConfigMap {cm['metadata']['name']} has no {path}"
        return cm["data"][name]

    if args.command == "router":
        dictionary = get(zenoh.Config.from_json5(mounted(args.config)), "transport/auth/usrpwd/dictionary_file")
        assert mounted(dictionary) == BUS.dictionary.name, "the router's dictionary comes from the Secret"
    else:
        assert args.zenoh_config and mounted(args.zenoh_config) == BUS.client(bus_role(args)).name, "not its role's credentials"
        for proto, host, port in map(endpoint, args.connect or []):
            (service,) = k8s("Service", host)
            assert port in [p["port"] for p in service["spec"]["ports"]]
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


def test_k8s_shards_and_members_cover_the_codes_and_clouds():
    parsed = [parse([str(a) for a in c["args"]], container_id(d, c)) for d, c in STACKLSH_CONTAINERS]
    assert {a.command for a in parsed} == {"router", "learner", "trainlog", "hasher", "gateway"}
    for role, attr in (("learner", "shard"), ("hasher", "member")):
        fractions = sorted(getattr(a, attr) for a in parsed if a.command == role and (getattr(a, "role", None) or "codes") == "codes")
        n = int(fractions[0].split("/")[1])
        assert fractions == [f"{i}/{n}" for i in range(n)] and n >= 2, f"{role}s: {fractions}"
    assert sum(1 for a in parsed if a.command == "learner" and a.role == "context") == 1


def test_k8s_config_maps_are_the_files_of_deploy():
    (zenoh_cm,) = k8s("ConfigMap", "zenoh")
    assert zenoh_cm["data"] == {"router.json5": ZENOH["router"].read_text()}, "ConfigMap zenoh differs from router.json5"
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
    assert pyproject["project"]["scripts"]["stacklsh"] == "cli.main:main"
    ignored = {line.strip() for line in (REPO / ".dockerignore").read_text().splitlines() if line.strip() and not line.startswith("#")}
    assert {".venv", ".git", "state", "**/*.slh"} <= ignored
    needed = {"pyproject.toml", "README.md", *pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    assert not {n.rstrip("*") for n in needed} & ignored, "the image needs what .dockerignore leaves out"
