"""The ``stacklsh`` command: a thin front that dispatches to the trainer, the workers and the gateway.

Nothing imports this module; it may import any package of the project.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

from stacklsh.attributes import ATTRIBUTES, parse_attributes
from stacklsh.featureset import FEATURE_SETS
from stacklsh.io.lastiles import TILE_POINTS
from stacklsh.tiles import LABEL_TILE_POINTS
from trainer.defaults import DEFAULT_LOCO_MAX_POINTS, DEFAULT_MAX_POINTS


def _data_dir(value: str | None) -> Path:
    from trainer.oakland import default_data_dir

    return Path(value) if value else default_data_dir()


def _files(inputs: list[str]) -> list[str]:
    """``inputs`` of ``train`` or ``eval`` with files; ValueError for the benchmark's name among them."""
    if "oakland" in inputs and not Path("oakland").exists():
        raise ValueError("oakland names the benchmark: `stacklsh train oakland` or `stacklsh eval oakland`, alone")
    return inputs


def _write_report(report: dict, args, clouds) -> None:
    from trainer.evaluate import write_plots, write_report

    write_report(report, args.out)
    print(f"report written to {args.out}")
    if args.plots:
        for path in write_plots(report, args.plots, clouds):
            print(f"plot written to {path}")


def cmd_eval_files(args) -> int:
    from trainer.evaluate import evaluate_files, format_files_table

    clouds = [] if args.plots else None  # each scored cloud, for its top-down picture
    report = evaluate_files(args.model, _files(args.inputs), progress=not args.quiet, scored_clouds=clouds)
    print(format_files_table(report))
    _write_report(report, args, clouds)
    return 0


def cmd_eval_oakland(args) -> int:
    from trainer.evaluate import ALL_ROWS, format_oakland, run_oakland

    if args.loco_max_points is not None:
        if args.no_loco:
            raise ValueError("--loco-max-points caps the leave-one-cloud-out fits, which --no-loco skips: give one of them")
        if args.loco_max_points < 1:
            raise ValueError(f"--loco-max-points must be at least 1, got {args.loco_max_points}")
    rows = ALL_ROWS if args.features == "all" else tuple(r for r in ALL_ROWS if r.features == args.features)
    clouds = [] if args.plots else None
    max_points = DEFAULT_LOCO_MAX_POINTS if args.loco_max_points is None else args.loco_max_points
    report = run_oakland(_data_dir(args.data), rows, wider=not args.no_wider, loco=not args.no_loco,
                         loco_max_points=max_points, progress=not args.quiet, scored_clouds=clouds)
    print(format_oakland(report))
    _write_report(report, args, clouds)
    return 0


def _attributes_arg(text: str) -> tuple[str, ...]:
    try:
        return parse_attributes(text)
    except (TypeError, ValueError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _train_options(args) -> dict:
    if args.max_points < 1:
        raise ValueError(f"--max-points must be at least 1, got {args.max_points}")
    return {"features": args.features, "bits": args.bits, "scale": args.scale, "max_points": args.max_points, "progress": not args.quiet,
            "online_replay": args.online_replay}


def cmd_train_files(args) -> int:
    from trainer.train import format_summary, train_files

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    summary = train_files(_files(args.inputs), args.out, classes=args.classes, tile_points=args.tile_points, attributes=args.attributes,
                          scheduler=args.scheduler, workers=args.workers, **_train_options(args))
    print(format_summary(summary))
    return 0


def cmd_train_oakland(args) -> int:
    from trainer.train import format_summary, train_oakland

    print(format_summary(train_oakland(_data_dir(args.data), args.out, **_train_options(args))))
    return 0


def cmd_classify(args) -> int:
    from cli.classify import classify

    return classify(args)


def cmd_demo(args) -> int:
    from cli.demo import run

    return run(args.data)


def _session_args(p, with_connect=True):
    if with_connect:
        p.add_argument("--connect", action="append", help="Zenoh router endpoint to connect to, repeatable (env STACKLSH_CONNECT, comma-separated; default: tcp/127.0.0.1:7447)")
        p.add_argument("--zenoh-config", help="a Zenoh client config (JSON5) to start from, e.g. with TLS or user/password (env STACKLSH_ZENOH_CONFIG)")
    p.add_argument("--prefix", help="key prefix of the bus (env STACKLSH_PREFIX; default: pcc)")
    p.add_argument("--log-level", help="DEBUG, INFO, WARNING (env STACKLSH_LOG_LEVEL; default: INFO)")


def _metrics_arg(p):
    p.add_argument("--metrics-port", type=int, help="serve Prometheus metrics on this port (env STACKLSH_METRICS_PORT; default: none)")
    p.add_argument("--metrics-host", help="the address the metrics endpoint listens on, e.g. 0.0.0.0 for every interface (env STACKLSH_METRICS_HOST; default: 127.0.0.1)")


def cmd_router(args) -> int:
    from worker.bus import open_router
    from worker.runtime import setup_logging, stop_on_signals
    from worker.settings import RouterSettings, from_args

    settings = from_args(RouterSettings, args)
    setup_logging("router", settings.log_level)
    with stop_on_signals() as stop, open_router(settings.listen, settings.config):
        print(f"Zenoh router listening on {', '.join(settings.listen or ['the endpoints of ' + str(settings.config)])}", flush=True)
        stop.wait()
    return 0


def cmd_learner(args) -> int:
    from worker.bus import WATCHED_LEASE_S, Keys, open_session, parse_fraction
    from worker.context import ContextWorker
    from worker.runtime import setup_logging, share_cores, stop_on_signals
    from worker.settings import LearnerSettings, from_args
    from worker.shard import CodeShardWorker

    s = from_args(LearnerSettings, args)
    setup_logging("learner", s.log_level)
    share_cores()
    shard, shards = parse_fraction(s.shard, "--shard")
    if s.role not in ("codes", "context"):  # STACKLSH_ROLE is not checked by the parser's choices
        raise ValueError(f"unknown learner role {s.role!r}")
    options = dict(state_dir=s.state_dir, bootstrap=s.bootstrap, publish_period=s.publish_period, publish_updates=s.publish_updates,
                   metrics_port=s.metrics_port, metrics_host=s.metrics_host)
    # a learner stopped or hung is given up within a second: the hashers' learn rows, which
    # the router was blocked sending it, go on to the others (the log sends its share again)
    with stop_on_signals() as stop, open_session(s.connect, s.zenoh_config, lease_s=WATCHED_LEASE_S) as session:
        if s.role == "codes":
            learner = CodeShardWorker(session, Keys(s.prefix), shard=shard, shards=shards, **options)
        else:
            learner = ContextWorker(session, Keys(s.prefix), **options)
        learner.run(stop)
    return 0


def cmd_trainlog(args) -> int:
    from stacklsh.io import read_class_table
    from worker.bus import Keys, open_session
    from worker.runtime import setup_logging, stop_on_signals
    from worker.settings import LogSettings, from_args
    from worker.trainlog import LogWorker, TrainingLog, learner_idents

    s = from_args(LogSettings, args)
    setup_logging("trainlog", s.log_level)
    n_classes = len(read_class_table(s.classes)) if s.classes is not None else None
    store = TrainingLog(s.db, synchronous=s.synchronous)
    try:
        with stop_on_signals() as stop, open_session(s.connect, s.zenoh_config) as session:
            LogWorker(session, Keys(s.prefix), store, learners=learner_idents(s.shards), n_classes=n_classes, redeliver_s=s.redeliver_s,
                      metrics_port=s.metrics_port, metrics_host=s.metrics_host).run(stop)
    finally:
        store.close()
    return 0


def hasher_params(s) -> dict:
    """The estimator parameters a hasher of settings ``s`` (:class:`~worker.settings.HasherSettings`)
    proposes a fresh fleet's encoding with: the fleet's configuration, with the settings
    tuned for the feature set asked for, and its bits, scale, class table and replay."""
    from dataclasses import replace

    from stacklsh.configs import FLEET
    from stacklsh.io import read_class_table

    config = replace(FLEET, bits=FLEET.bits if s.bits is None else s.bits, features=s.features or FLEET.features)
    overrides = {} if s.classes is None else {"class_table": read_class_table(s.classes).to_doc()}
    if s.scale is not None:  # STACKLSH_SCALE is not checked by the parser's type
        overrides["scale"] = _scale_setting(s.scale)
    if s.online_replay is not None:
        overrides["online_replay"] = s.online_replay
    return config.params(**overrides)


def cmd_hasher(args) -> int:
    from worker.bus import WATCHED_LEASE_S, Keys, open_session, parse_fraction
    from worker.hasher import Hasher
    from worker.runtime import reuse_freed_memory, setup_logging, share_cores, stop_on_signals
    from worker.settings import HasherSettings, from_args

    s = from_args(HasherSettings, args)
    setup_logging("hasher", s.log_level)
    share_cores()
    reuse_freed_memory()
    member, members = parse_fraction(s.member, "--member")
    params = hasher_params(s)
    # two sessions: scans and labels on one the router gives up within a second of silence (a
    # hasher stopped or hung: its token goes, and the other members take its share), learning
    # on another, whose puts may wait on a slow learner without holding a scan's labels back
    with (stop_on_signals() as stop, open_session(s.connect, s.zenoh_config, lease_s=WATCHED_LEASE_S) as session,
          open_session(s.connect, s.zenoh_config) as learning):
        Hasher(session, Keys(s.prefix), learning_session=learning, member=member, members=members, params=params, metrics_port=s.metrics_port, metrics_host=s.metrics_host,
               workers=s.workers, ros_labels=s.ros_labels, max_scan_age_s=s.max_scan_age_s, order_hold_s=s.order_hold_s).run(stop)
    return 0


def cmd_gateway(args) -> int:
    from service.gateway import serve
    from service.settings import GatewaySettings
    from worker.runtime import ONE_CLOUD_SPINS, reuse_freed_memory, setup_logging, share_cores

    given = {}
    if args.http:
        host, _, port = args.http.rpartition(":")
        given.update(host=host or "127.0.0.1", port=int(port))
    if args.connect:
        given["connect"] = args.connect
    for name in ("prefix", "zenoh_config", "log_level", "classes", "guard_classify", "max_points_in_flight", "tile_points", "labelling_slots", "header_timeout_s", "body_timeout_s"):
        if getattr(args, name, None) is not None:
            given[name] = getattr(args, name)
    settings = GatewaySettings(**given)
    setup_logging("gateway", settings.log_level)
    # one labelling slot: no other cloud of its own waits for the cores its spinning team holds
    share_cores(ONE_CLOUD_SPINS if settings.labelling_slots == 1 else 0)
    # its labelling threads' arenas keep a cloud's working set (a 100k scan: 4,800 page faults
    # and 27 ms of system time a request without, none and 7 ms with); after a cloud over a
    # tile, return_freed_memory gives it back
    reuse_freed_memory()
    serve(settings)
    return 0


#: the modules the fleet's processes import (cmd_router, cmd_learner, cmd_trainlog, cmd_hasher, cmd_gateway)
FLEET_MODULES = ("zenoh", "stacklsh.configs", "stacklsh.io", "worker.bus", "worker.runtime", "worker.settings", "worker.shard", "worker.context",
                 "worker.trainlog", "worker.hasher", "service.gateway", "service.settings")


def cmd_up(args) -> int:
    from worker import supervisor
    from worker.runtime import setup_logging, stop_on_signals
    from worker.settings import UpSettings, from_args

    s = from_args(UpSettings, args)
    if s.classes is not None:
        from stacklsh.io import read_class_table

        read_class_table(s.classes)  # a bad file is refused here, not by every hasher
    if s.model and not Path(s.model).is_file():
        raise FileNotFoundError(f"no model file {s.model}")
    setup_logging("up", s.log_level)
    shards = s.shards or supervisor.shards_of_state(s.state_dir) or 1
    extra = []
    if s.bits is not None:
        extra += ["--bits", str(s.bits)]
    if s.features is not None:
        extra += ["--features", s.features]
    if s.scale is not None:
        extra += ["--scale", str(_scale_setting(s.scale))]
    if s.online_replay is not None:
        extra += ["--online-replay", str(s.online_replay)]
    if s.classes is not None:
        extra += ["--classes", str(Path(s.classes).resolve())]
    if s.ros_labels:
        extra += ["--ros-labels"]
    gateway_extra = [] if s.classes is None else ["--classes", str(Path(s.classes).resolve())]
    bus = None
    if s.closed_bus:
        from worker.closedbus import write_closed_bus

        bus = write_closed_bus(Path(s.state_dir) / "bus", s.listen, supervisor.connect_endpoint(s.listen), s.prefix)
    if args.guard_classify:
        gateway_extra += ["--guard-classify"]
    children = supervisor.fleet(s.listen, s.http, s.prefix, s.state_dir, s.model, shards, s.hashers, extra, metrics_base=s.metrics_base,
                                extra_gateway=gateway_extra, metrics_host=s.metrics_host, bus=bus,
                                classes=str(Path(s.classes).resolve()) if s.classes is not None else None)
    taken = supervisor.addresses_taken(children)
    if taken:  # refused before anything starts: a child that cannot bind would be restarted forever
        raise ValueError("cannot start the fleet: " + "; ".join(taken) + " (stop what holds it, or give another address)")
    host, _, port = s.http.rpartition(":")
    print(f"fleet on {s.listen}, prefix {s.prefix!r}: gateway http://{host}:{port}/docs, viewer http://{host}:{port}/, metrics http://{host}:{port}/metrics", flush=True)
    if bus is not None:
        print(f"closed bus: connect with --zenoh-config {bus.client('client')} (scans, training clouds, labels), "
              f"{bus.client('operator')} for publish-model; a fresh password per role at every start", flush=True)
    # the children import these (their cmd_* functions): imported once here, then forked
    preloaded = supervisor.Preloaded(main, "cli.main", FLEET_MODULES) if s.preload else None
    with stop_on_signals() as stop:
        return supervisor.run(children, stop, preloaded=preloaded)


def cmd_bus_credentials(args) -> int:
    from worker.bus import DEFAULT_PREFIX
    from worker.buspolicy import ROLES
    from worker.closedbus import write_closed_bus
    from worker.mesh import write_deploy_mesh

    prefix = args.prefix or DEFAULT_PREFIX
    if args.mesh:
        names = [n.strip() for n in args.mesh.split(",") if n.strip()]
        try:
            mesh = write_deploy_mesh(args.out, {n: f"{n}:{args.port}" for n in names}, args.connect or f"tls/router:{args.port}",
                                     aliases=args.alias or (), mount=args.mount, prefix=prefix, days=args.days)
        except (ValueError, RuntimeError) as e:
            raise SystemExit(f"stacklsh bus-credentials: {e}") from None
        print(f"wrote a mesh of {len(names)} routers in {mesh.folder} (mode 0600): {mesh.dictionary.name} (a random password per role and router), "
              f"{', '.join(mesh.router(n).name for n in names)}, the client configs {', '.join(mesh.client(r).name for r in ROLES)}, "
              f"and the TLS files {mesh.ca.name}, {', '.join(mesh.certificate(n).name for n in [*names, 'client'])} with their keys; "
              f"the client configs for this machine in {mesh.local('client').parent}; the CA's key is in {mesh.authority}: keep it off the fleet's hosts")
        return 0
    bus = write_closed_bus(args.out, args.listen, args.connect or "tcp/router:7447", prefix)
    print(f"wrote {bus.dictionary} (a random password per role), {bus.router} and the client configs "
          f"{', '.join(bus.client(role).name for role in ROLES)} in {bus.folder} (mode 0600)")
    return 0


def cmd_info(args) -> int:
    import json

    from cli.info import format_description
    from stacklsh.snapshot import load_model

    doc = load_model(args.model).describe()
    print(json.dumps(doc, indent=2) if args.json else format_description(doc))
    return 0


def format_class_table(answer: dict) -> str:
    """The table of a class table answer (:func:`worker.client.change_classes`), one class a line."""
    lines = [f"{'index':>5}  {'class':<20} {'reads':<20} writes"]
    for i, c in enumerate(answer["class_table"]["classes"]):
        reads = "(removed)" if c.get("retired") else ", ".join(map(str, c["reads"]))
        lines.append(f"{i:>5}  {c['name']:<20} {reads:<20} {c['writes']}")
    lines.append(f"ignored codes: {', '.join(map(str, answer['class_table'].get('ignore', []))) or 'none'}; encoding {answer['encoding']}, "
                 f"{len(answer['class_changes'])} change(s) since the fleet started")
    return "\n".join(lines)


def cmd_classes(args) -> int:
    import json

    from stacklsh.classes import ClassChange
    from worker.bus import Keys, open_session
    from worker.client import change_classes
    from worker.settings import BusSettings, from_args

    change = None
    if args.op != "show":
        if not args.name:
            raise ValueError(f"`stacklsh classes {args.op}` needs the class's name")
        reads = tuple(int(c) for c in args.reads.split(",")) if args.reads else ()
        change = ClassChange(args.op, args.name, to=args.to, reads=reads, writes=args.writes).to_doc()  # ValueError before the bus
    s = from_args(BusSettings, args)
    with open_session(s.connect, s.zenoh_config) as session:
        answer = change_classes(session, Keys(s.prefix), change, timeout=args.timeout)
    if args.json:
        print(json.dumps(answer, indent=2))
    else:
        if "made" in answer:
            print(f"{answer['made']}: the learners, hashers, training log and gateway take it from the bus")
        print(format_class_table(answer))
    return 0


def cmd_publish_model(args) -> int:
    from stacklsh.parts import estimator_for
    from stacklsh.snapshot import model_from_bytes
    from worker.bus import BLOCK, Keys, open_session
    from worker.settings import BusSettings, from_args

    s = from_args(BusSettings, args)
    data = Path(args.model).read_bytes()
    model = model_from_bytes(data)  # refuse a bad file here, not on every learner
    estimator_for(model.encoding().params)  # and a model a fleet cannot learn (attributes, k-NN)
    keys = Keys(s.prefix)
    with open_session(s.connect, s.zenoh_config) as session:
        session.put(keys.model("bootstrap"), data, congestion_control=BLOCK)
        time.sleep(0.5)  # let the put leave before the session closes
    print(f"published {args.model} ({model.features} features, b={model.bits}) to {keys.model('bootstrap')}")
    return 0


def cmd_replay(args) -> int:
    from worker.replay import format_summary, replay
    from worker.settings import BusSettings, from_args

    s = from_args(BusSettings, args)
    summary = replay(args.bag, args.topic, connect=s.connect, zenoh_config=s.zenoh_config, prefix=s.prefix, sensor=args.sensor,
                     rate=args.rate, wait=args.wait, progress=not args.quiet)
    print(format_summary(summary))
    return 0


#: What ``--online-replay`` sets, for ``up`` and ``hasher`` (:mod:`stacklsh.replay`).
REPLAY_HELP = ("the share of each labelled batch that the code learners learn again from an even sample of the rows they learned before, "
               "so that a new place does not erase the last")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stacklsh", description="Stacked locally hashed learning for point clouds.")
    sub = parser.add_subparsers(dest="command", required=True)
    parser.set_defaults(commands=sub.choices)  # each command's parser, for errors in its own words (parse_args)

    p = sub.add_parser("demo", help="run the fleet, teach it over the bus, label scans", description="Start the fleet (stacklsh up) on loopback, stream labelled clouds to it (Oakland's training cloud when the data is found, else synthetic streets), publish scans it has not seen, and print accuracy and latency; serve until Ctrl-C (DEMO_ONCE=1: exit after the summary).")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "eval", help="score a model on labelled files (`eval oakland`: the paper's Table 1)",
        description="Label every point of each file with --model and score it against the file's own labels, "
        "per file and pooled (overall accuracy, mean F1, mean IoU over the classes present in the scored truth or "
        "the predictions, per-class precision, recall, F1 and IoU, "
        "confusion), printed and written as JSON. The file's codes go through the model's class table (`stacklsh "
        "info`); points of a code it does not read are not scored. Formats and codes as for `stacklsh train`.",
        epilog="stacklsh eval oakland [--data DIR] ...: the benchmark's Table 1 instead (see `stacklsh eval oakland --help`).",
    )
    p.add_argument("inputs", nargs="+", metavar="FILE_OR_DIR", help="labelled files or folders (every labelled file directly in a folder)")
    p.add_argument("--model", required=True, help="the model snapshot to score (from `stacklsh train`)")
    _report_args(p, plots="a folder for the PNGs: confusion matrices (pooled and per file) and a top-down picture of each scored cloud (truth beside prediction, errors marked)")
    p.set_defaults(func=cmd_eval_files)

    p = sub.add_parser(
        "train", help="train the best configuration on labelled files (`train oakland`: on Oakland's training set)",
        description="Train the best configuration (stacked LSH SVM, compact features) and save it as a snapshot. "
        "Inputs are labelled files or folders (every labelled file directly in a folder, sorted): .las/.laz (the "
        "classification field), .ply (a vertex property label, classification or class), .pcd (a field label, "
        "classification or class), .npy (X.npy: points (N, 3); X.labels.npy beside it: one integer code per point) "
        "SemanticKITTI .bin (sequences/SS/velodyne/NNNNNN.bin, its raw ids in sequences/SS/labels/NNNNNN.label; "
        "give --classes semantic-kitti.yaml) and Oakland raw .xyz_label_conf (the Oakland protocol's mapping and "
        "classes). Each point's label is a code 0..255, read as an ASPRS code (2 ground, 3/4/5 low/medium/high vegetation, 6 building, 14 wire, 64-255 user "
        "definable; 0 never classified and 1 unclassified mean not labelled) unless --classes gives a class table; "
        "without one the classes are the codes present. Points of a code the table does not read shape the features "
        "and context of their file but are not trained on; stderr says how many. Each file's features are computed "
        "within that file; with --scheduler or --workers, the inputs are the LAS/LAZ tiles of one survey, each tile's features "
        "computed on Dask with a halo from the tiles beside, as in their merged cloud.",
        epilog="stacklsh train oakland [--data DIR] ...: the benchmark's training set instead (see `stacklsh train oakland --help`).",
    )
    p.add_argument("inputs", nargs="+", metavar="FILE_OR_DIR", help="labelled files or folders")
    p.add_argument("--classes", help="the class table (YAML or JSON: classes with the codes each reads and writes, codes ignored; or SemanticKITTI's semantic-kitti.yaml, "
                   "its learning_map); default: the classes of the codes present")
    p.add_argument("--tile-points", type=int, default=TILE_POINTS, help="a LAS/LAZ file of more points is read in chunks and learned in x-y tiles of at most this many, each with a halo of the model's reach (default: %(default)s)")
    p.add_argument("--attributes", type=_attributes_arg, metavar="LIST",
                   help=f"the per-point attributes to learn from beside the geometry, comma-separated ({', '.join(ATTRIBUTES)}), or none "
                   "(default: every one that all the training files carry; a file to classify must then carry them too)")
    p.add_argument("--scheduler", help="the inputs are the LAS/LAZ tiles of one survey, learned as one merged cloud: each tile's features computed with a halo "
                   "from the tiles beside, on the running Dask scheduler at this address (e.g. tcp://10.0.0.5:8786), whose workers read the tiles at the same paths")
    p.add_argument("--workers", type=int, help="the same on a local Dask cluster of this many worker processes")
    _fit_args(p)
    p.set_defaults(func=cmd_train_files)

    p = sub.add_parser(
        "classify", help="label every point of a file, of any size",
        description="Label every point of a cloud file: .las/.laz (LAS 1.0-1.4, LAZ via lazrs), .ply (ascii or "
        "binary), .pcd (ascii, binary or binary_compressed), .bin (a KITTI Velodyne scan), .xyz_label_conf, .node_features or .npy. The cloud is "
        "labelled in x-y tiles of at most --tile-points points, each with a halo as wide as the model's reach, so every point gets "
        "the label of the whole cloud; a LAS/LAZ input is read in chunks and its output written as it goes, in "
        "bounded memory whatever its size. The output follows the suffix of --out: .npy, one uint8 class index per "
        "input point in input order; .ply, binary PLY of double x y z and uchar label; .las/.laz (LAS/LAZ input "
        "only), the input points, header, scales, offsets and VLRs unchanged with the classification field set to "
        "the codes of the model's class table (see `stacklsh info`); .label, a SemanticKITTI labels file, one uint32 a "
        "point, the code its class writes (a raw id with semantic-kitti.yaml's table). Where the input's point format (0-5) cannot "
        "hold a code (above 31), the output moves to the LAS 1.4 format with the same fields (6, 7, 9 or 10) and "
        "says so on stderr; --point-format chooses it instead. A survey (several LAS/LAZ tiles, or a folder of them, "
        "--out a folder) is labelled as one cloud on Dask: each tile with a halo of the model's reach read from the "
        "tiles beside it, so there are no seams at their edges; one output a tile, the input LAS with its "
        "classification set, written whole or not at all; the folder's manifest (stacklsh-survey.json) lets a rerun "
        "skip the tiles done, and label again those changed since and the tiles beside them.",
    )
    p.add_argument("input", nargs="+", help="the cloud file (.las .laz .ply .pcd .bin .xyz_label_conf .node_features .npy); or a survey: "
                   "folders and LAS/LAZ tiles, labelled as one cloud")
    p.add_argument("--model", required=True, help="a model snapshot from `stacklsh train`")
    p.add_argument("-o", "--out", default="labels.npy", help="the output: .npy labels, .ply points and labels, .las/.laz (LAS input only), or .label (SemanticKITTI); "
                   "for a survey, a folder (default: %(default)s)")
    p.add_argument("--scheduler", help="a survey: the address of a running Dask scheduler (e.g. tcp://10.0.0.5:8786), whose workers read "
                   "the tiles, the model and --out at the same paths (default: a local Dask cluster)")
    p.add_argument("--workers", type=int, help="a survey on a local Dask cluster: its worker processes (default: one a core)")
    p.add_argument("--tile-points", type=int, help="points a tile holds at most, before its halo: memory grows with it, about 1 KiB a point "
                   f"(default: {TILE_POINTS} for LAS/LAZ, read in chunks in bounded memory; {LABEL_TILE_POINTS} for the other formats, whose points are read whole anyway)")
    p.add_argument("--point-format", type=int, choices=range(11), metavar="{0..10}", help="point format of a LAS/LAZ output (default: the input's, or its LAS 1.4 counterpart where a code does not fit)")
    p.add_argument("--work-dir", help="where a LAS/LAZ input's scratch files go, up to about 60 bytes a point (default: the system's temporary folder)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_classify)

    p = sub.add_parser("up", help="run a Zenoh router and the whole fleet on this host", description="Start a Zenoh router, the learners (code shards and the context learner), the hashers and the HTTP gateway under one supervisor that restarts a crashed child and stops them all on SIGINT or SIGTERM. Flags win over the environment (STACKLSH_<FLAG>, e.g. STACKLSH_STATE_DIR).")
    p.add_argument("--listen", help="the router's endpoint (env STACKLSH_LISTEN; default: tcp/127.0.0.1:7447)")
    p.add_argument("--http", help="the gateway's HOST:PORT (env STACKLSH_HTTP; default: 127.0.0.1:8000)")
    p.add_argument("--state-dir", help="where the learners keep their state (env STACKLSH_STATE_DIR; default: state)")
    p.add_argument("--model", help="bootstrap the learners with a model from `stacklsh train` (used when they have no state)")
    p.add_argument("--shards", type=int, help="code learner shards, one process each (env STACKLSH_SHARDS; default: the shards whose state files --state-dir holds, else 1, as one host gains nothing from more: each shard gets and checks every row of the Hamming balls)")
    p.add_argument("--hashers", type=int, help="hashers (env STACKLSH_HASHERS; default: 1)")
    p.add_argument("--bits", type=int, help="hash bits of a fresh fleet (default: 8)")
    p.add_argument("--features", choices=FEATURE_SETS, help="features of a fresh fleet (default: compact)")
    p.add_argument("--scale", type=_scale, help="the scale of a fresh fleet: auto, from the point spacing of the first labelled cloud it learns (a new sensor), "
                   "or a power of two from 1 to 16 (env STACKLSH_SCALE; default: 1, Oakland's)")
    p.add_argument("--online-replay", type=float, help=f"of a fresh fleet: {REPLAY_HELP} (env STACKLSH_ONLINE_REPLAY; default: 0.5; 0: none)")
    p.add_argument("--classes", help="the class table (YAML or JSON) of a fresh fleet (env STACKLSH_CLASSES; default: Oakland's five)")
    p.add_argument("--ros-labels", action="store_true", default=None, help="the hashers also answer every scan as a PointCloud2 on {prefix}/labels/{sensor}/ros (env STACKLSH_ROS_LABELS)")
    p.add_argument("--metrics-base", type=int, help="first port of the workers' metrics endpoints, one per worker (env STACKLSH_METRICS_BASE; default: 9101; 0: none)")
    p.add_argument("--metrics-host", help="the address the workers' metrics endpoints listen on (env STACKLSH_METRICS_HOST; default: the host of --http)")
    p.add_argument("--closed-bus", action="store_true", default=None, help="close the bus: the router lets in only the fleet's roles, by user/password, and lets each do only what it does (access control); "
                   "the credentials, the router's config and a client config per role are written to STATE_DIR/bus (env STACKLSH_CLOSED_BUS)")
    p.add_argument("--guard-classify", action="store_true", help="the gateway's POST /v1/classify needs the token too (env STACKLSH_GATEWAY_GUARD_CLASSIFY)")
    p.add_argument("--no-preload", dest="preload", action="store_false", default=None,
                   help="start each process as a fresh interpreter; by default (on Linux) the supervisor imports the fleet's modules once and forks every process from itself, "
                        "so a process starts, and a crashed one is back, without importing them again (env STACKLSH_PRELOAD=false)")
    _session_args(p, with_connect=False)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("bus-credentials", help="write the credentials and configs of a closed bus", description="Write into OUT (mode 0600) what closes the bus: credentials.txt, the router's user:password dictionary with a fresh random password for each role (hasher, learner, context, trainlog, gateway, client, operator); router.json5, a router that lets in those users and lets each do only what its role does (Zenoh access control, default deny); and <role>.json5, the client config of each role, for --zenoh-config. With --mesh, a mesh of routers meshed over TLS instead, as deploy/ runs it: <name>.json5 per router, a CA and the routers' and clients' certificates. deploy/README.md says how compose and Kubernetes take them.")
    p.add_argument("out", help="the folder to write (made if missing; files there are replaced)")
    p.add_argument("--listen", default="tcp/0.0.0.0:7447", help="the router's endpoint in router.json5 (default: %(default)s; not with --mesh)")
    p.add_argument("--connect", help="the router endpoint in the client configs; a client's --connect replaces it (default: tcp/router:7447, with --mesh tls/router:PORT)")
    p.add_argument("--prefix", help="key prefix of the bus (default: pcc)")
    p.add_argument("--mesh", metavar="NAMES", help="comma-separated router names, e.g. router-0,router-1,router-2: a mesh of routers, each reached by the others at NAME:PORT over TLS with client certificates (mTLS), "
                   "each pair linked once, every router's certificate naming NAME and the host of --connect")
    p.add_argument("--alias", action="append", metavar="HOST", help="another host name or address every router's certificate of --mesh holds, repeatable, for clients that reach a router by it "
                   "(e.g. localhost, through a port published on the host)")
    p.add_argument("--port", type=int, default=7447, help="the port every router of --mesh listens on (default: %(default)s)")
    p.add_argument("--mount", default="/etc/stacklsh/bus", help="where the processes of --mesh see OUT: the configs name their files there (default: %(default)s)")
    p.add_argument("--days", type=int, default=825, help="how long the certificates of --mesh are valid (default: %(default)s)")
    p.set_defaults(func=cmd_bus_credentials)

    p = sub.add_parser("router", help="run a Zenoh router", description="A Zenoh router (multicast scouting off) for the fleet's clients.")
    p.add_argument("--listen", action="append", help="endpoint to listen on, repeatable, e.g. tcp/0.0.0.0:7447; replaces the config's (env STACKLSH_LISTEN)")
    p.add_argument("--config", help="a Zenoh router config (JSON5), e.g. a router's file of `stacklsh bus-credentials --mesh` (env STACKLSH_ROUTER_CONFIG)")
    p.add_argument("--log-level", help="DEBUG, INFO, WARNING (env STACKLSH_LOG_LEVEL; default: INFO)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("learner", help="run a learner (a shard of codes, or the context learner)", description="Learn the rows of the codes this shard owns (code %% n == i; shard 0 also the global learner), or, with --role context, the context rows; publish snapshots and persist state.")
    p.add_argument("--role", choices=["codes", "context"], help="(env STACKLSH_ROLE; default: codes)")
    p.add_argument("--shard", help="i/n: this shard owns the codes with code %% n == i (env STACKLSH_SHARD; default: 0/1)")
    p.add_argument("--state-dir", help="state to resume from and write to (env STACKLSH_STATE_DIR; default: state)")
    p.add_argument("--bootstrap", help="a model file to start from when there is no state (env STACKLSH_BOOTSTRAP)")
    p.add_argument("--publish-period", type=float, help="seconds between snapshots while learning (env STACKLSH_PUBLISH_PERIOD; default: 1)")
    p.add_argument("--publish-updates", type=int, help="learner updates that force a snapshot (env STACKLSH_PUBLISH_UPDATES; default: 2000000)")
    _metrics_arg(p)
    _session_args(p)
    p.set_defaults(func=cmd_learner)

    p = sub.add_parser("hasher", help="run a hasher (labels scans, routes labelled clouds to the learners)", description="Subscribe to scans and labelled clouds: label scans with the live model, turn labelled clouds into learn messages.")
    p.add_argument("--member", help="i/n: of n hashers, this one takes the clouds with crc32(frame:seq) %% n == i (env STACKLSH_MEMBER; default: 0/1)")
    p.add_argument("--workers", type=int, help="threads labelling scans at once; one of them also learns the labelled clouds, one at a time (env STACKLSH_WORKERS; default: 2)")
    p.add_argument("--bits", type=int, help="hash bits if this hasher proposes the fleet's encoding (env STACKLSH_BITS)")
    p.add_argument("--features", choices=FEATURE_SETS, help="features if this hasher proposes the fleet's encoding (env STACKLSH_FEATURES)")
    p.add_argument("--classes", help="the class table (YAML or JSON) if this hasher proposes the fleet's encoding (env STACKLSH_CLASSES)")
    p.add_argument("--scale", type=_scale, help="the scale if this hasher proposes the fleet's encoding: auto (from the first labelled cloud's point spacing) or a power of two from 1 to 16 (env STACKLSH_SCALE; default: 1)")
    p.add_argument("--online-replay", type=float, help=f"if this hasher proposes the fleet's encoding: {REPLAY_HELP} (env STACKLSH_ONLINE_REPLAY; default: 0.5; 0: none)")
    p.add_argument("--ros-labels", action="store_true", default=None, help="also answer every scan as a PointCloud2 (x, y, z float32, label uint8) on {prefix}/labels/{sensor}/ros (env STACKLSH_ROS_LABELS)")
    p.add_argument("--max-scan-age-s", type=float, help="a scan that waited longer is answered with status too_old, not labelled (env STACKLSH_MAX_SCAN_AGE_S; default: 2; 0: never)")
    p.add_argument("--order-hold-s", type=float, help="each sensor's answers in the order of its scans: an answer waits at most this long for the earlier scans' "
                   "of its sensor, labelled by this hasher or another whose token is up (env STACKLSH_ORDER_HOLD_S; default: 2.5; 0: each answer as soon as it is done)")
    _metrics_arg(p)
    _session_args(p)
    p.set_defaults(func=cmd_hasher)

    p = sub.add_parser("trainlog", help="run the training log (labelled clouds, durable, until every learner learned them)", description="The fleet's training log: a labelled cloud sent to {prefix}/log/append/{sensor} (POST /v1/train, FleetClient.train) is acknowledged once committed to an SQLite file in WAL mode, then handed to the hashers on {prefix}/log/entry/{lsn}, again and again until every learner has learned it; a cloud of a frame and seq already in the log is not added twice. Plain puts on {prefix}/train/** are appended too, unacknowledged.")
    p.add_argument("--db", help="the SQLite file (env STACKLSH_DB; default: state/trainlog.sqlite)")
    p.add_argument("--shards", type=int, help="the fleet's code shards: an entry goes out again until each shard and the context learner learned it (env STACKLSH_SHARDS; default: 1)")
    p.add_argument("--synchronous", choices=("FULL", "NORMAL"), help="SQLite's synchronous: FULL survives a power cut, NORMAL a crash of any process (env STACKLSH_SYNCHRONOUS; default: FULL)")
    p.add_argument("--redeliver-s", type=float, help="seconds after which an entry some learner lacks goes out again (env STACKLSH_REDELIVER_S; default: 5)")
    p.add_argument("--classes", help="the class table (YAML or JSON) of a fresh fleet: labels outside it are refused (env STACKLSH_CLASSES; default: Oakland's five; the fleet's encoding's once it exists)")
    _metrics_arg(p)
    _session_args(p)
    p.set_defaults(func=cmd_trainlog)

    p = sub.add_parser("gateway", help="run the HTTP gateway", description="Classification and training over HTTP, the live model, Prometheus metrics. Settings: flags, else STACKLSH_GATEWAY_* variables (STACKLSH_GATEWAY_MAX_BODY_BYTES, STACKLSH_GATEWAY_GUARD_CLASSIFY, ...); STACKLSH_API_TOKEN guards POST /v1/train.")
    p.add_argument("--http", help="HOST:PORT (env STACKLSH_GATEWAY_HOST and STACKLSH_GATEWAY_PORT; default: 127.0.0.1:8000)")
    p.add_argument("--classes", help="the class table (YAML or JSON) the fleet was started with: GET /v1/model shows it until the fleet's encoding exists (env STACKLSH_CLASSES)")
    p.add_argument("--guard-classify", action="store_true", default=None, help="POST /v1/classify needs the token too (env STACKLSH_GATEWAY_GUARD_CLASSIFY; default: open)")
    p.add_argument("--max-points-in-flight", type=int, help="points of the bodies being read, decoded or labelled at once; over it 429 (env STACKLSH_GATEWAY_MAX_POINTS_IN_FLIGHT; default: 4000000)")
    p.add_argument("--tile-points", type=int, help="bigger clouds are labelled in tiles of about this many points (env STACKLSH_GATEWAY_TILE_POINTS; default: 250000)")
    p.add_argument("--labelling-slots", type=int, help="clouds or tiles labelled at once (env STACKLSH_GATEWAY_LABELLING_SLOTS; default: 1)")
    p.add_argument("--header-timeout-s", type=float, help="seconds a request's headers may take (env STACKLSH_GATEWAY_HEADER_TIMEOUT_S; default: 10)")
    p.add_argument("--body-timeout-s", type=float, help="seconds a request's body may take; then 408 (env STACKLSH_GATEWAY_BODY_TIMEOUT_S; default: 60)")
    _session_args(p)
    p.set_defaults(func=cmd_gateway)

    p = sub.add_parser("info", help="what a model is: its configuration, classes and codes", description="Print a model snapshot's configuration, feature set, class table (names and the codes each class reads and writes) and what it has learned; --json for the same as JSON.")
    p.add_argument("model", help="the model snapshot")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("publish-model", help="bootstrap a running fleet with a trained model", description="Put a model from `stacklsh train` on the bus; every learner takes its part of it.")
    p.add_argument("model", help="the model snapshot")
    _session_args(p)
    p.set_defaults(func=cmd_publish_model)

    p = sub.add_parser("classes", help="show or change a running fleet's class table",
                       description="Show the class table of a running fleet, or change it while it runs: add a class (reading "
                       "codes no class reads), split codes off a class into a new one that starts as a copy of it, rename a "
                       "class, or remove one (never predicted again; its codes are then read as not labelled). No class "
                       "moves its index, so labels sent before a change mean what they meant; a new class is learned from "
                       "the next labelled clouds that carry it. The context learner makes the change and saves it before it "
                       "answers; on a closed bus, run it with the operator's config.")
    p.add_argument("op", nargs="?", default="show", choices=["show", "add", "split", "rename", "remove"], help="what to do (default: show)")
    p.add_argument("name", nargs="?", help="the class: the new one for add, the one split, renamed or removed otherwise")
    p.add_argument("--reads", help="add, split: the codes the new class reads, comma-separated (e.g. 10 or 3,4)")
    p.add_argument("--writes", type=int, help="add, split: the code written for the new class (default: the first it reads)")
    p.add_argument("--to", help="rename: the new name; split: the new class's name")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the context learner (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the answer as JSON")
    _session_args(p)
    p.set_defaults(func=cmd_classes)

    p = sub.add_parser("replay", help="stream a rosbag2 of PointCloud2 scans to a running fleet", description="Put the PointCloud2 messages of one topic of a rosbag2 (sqlite3 or MCAP) on {prefix}/scan/{sensor}, at the recorded rate or --rate, collect their labels from {prefix}/labels/{sensor} and print scans sent, scans labelled and the p50/p99 latency.")
    p.add_argument("bag", help="the bag folder (or an .mcap / .db3 file in it)")
    p.add_argument("--topic", required=True, help="the PointCloud2 topic, e.g. /velodyne_points")
    p.add_argument("--sensor", help="the {sensor} of the scan key (default: the topic without its leading slash)")
    p.add_argument("--rate", type=float, help="scans per second (default: the recorded rate)")
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the last labels (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _session_args(p)
    p.set_defaults(func=cmd_replay)
    return parser


def _report_args(p, *, plots: str) -> None:
    p.add_argument("-o", "--out", default="report.json", help="the JSON report (default: %(default)s)")
    p.add_argument("--plots", help=plots)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _scale(value: str):
    """``--scale``: "auto" or a power of two (as a float)."""
    from stacklsh.featureset import MAX_SCALE, MIN_SCALE, is_scale

    if value == "auto":
        return value
    try:
        scale = float(value)
    except ValueError:
        scale = None
    if scale is None or not is_scale(scale):
        raise argparse.ArgumentTypeError(f"expected auto or a power of two from {MIN_SCALE:g} to {MAX_SCALE:g}, got {value!r}")
    return scale


def _scale_setting(value) -> str | float:
    """A scale from the environment or a flag: :func:`_scale`'s, ValueError for another value."""
    try:
        return _scale(str(value))
    except argparse.ArgumentTypeError as exc:
        raise ValueError(f"scale: {exc}") from None


def _fit_args(p) -> None:
    p.add_argument("-o", "--out", default="model.slh", help="the model snapshot (default: %(default)s)")
    p.add_argument("--features", choices=FEATURE_SETS, help="override the feature set (default: compact)")
    p.add_argument("--bits", type=int, help="hash bits b, 0-16 (default: 8; fewer: coarser codes, a faster fit)")
    p.add_argument("--scale", type=_scale, default="auto", help="what every length of the features and the context is multiplied by: auto, the power of two "
                   "nearest the training clouds' point spacing over Oakland's, at least 1 (1 on Oakland, 2 on an IGN airborne tile), or a power of two from 1 to 16 (default: %(default)s)")
    p.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS, help="most labelled points to learn from; above it the biggest classes are thinned, evenly and deterministically, every class kept (default: %(default)s)")
    p.add_argument("--online-replay", type=float, help=f"for a fleet started from the model (stacklsh up --model): {REPLAY_HELP} (default: 0.5; 0: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def benchmark_parser(command: str) -> argparse.ArgumentParser:
    """The parser of ``stacklsh train oakland`` or ``stacklsh eval oakland``: the Oakland 3-D
    benchmark, with flags of its own."""
    data = "the oakland3d folder, or the folder holding it (default: $STACKLSH_DATA)"
    if command == "train":
        p = argparse.ArgumentParser(prog="stacklsh train oakland", description="Train the best configuration on the Oakland 3-D "
                                    "protocol's training set (part3_an's labelled subset) and score it on the test cloud (am).")
        p.add_argument("--data", help=data)
        _fit_args(p)
        p.set_defaults(func=cmd_train_oakland, command="train oakland")
        return p
    p = argparse.ArgumentParser(
        prog="stacklsh eval oakland",
        description="Every row of the paper's Table 1 on the Oakland 3-D protocol (trained on part3_an's labelled subset, "
        "scored on am.pcd), beside the paper's numbers, each row also scored on the wider test set (parts aj, ak, al, ao, "
        "ap) pooled and per cloud; then the best configuration (what `train oakland` trains) per wider cloud, with each "
        "class's recall and precision; then leave-one-cloud-out rows: the best configuration trained on every other "
        "part3 cloud (fully labelled) and scored on the one left out (am at the protocol's test points, the wider clouds "
        "whole, and those pooled), beside it trained on an alone; and, for a row that picks its bits by information "
        "gain, the candidates and the choice. JSON keys: rows[] (scores, wider{..., per_cloud{aj..ap}}, "
        "information_gain), best, leave_one_out{max_points, clouds{am, aj..ap: scores, trained_on}, pooled_wider}.",
    )
    p.add_argument("--data", help=data)
    p.add_argument("--features", choices=["all", *FEATURE_SETS], default="all", help="which rows (default: %(default)s)")
    p.add_argument("--no-wider", action="store_true", help="do not score the rows on the wider test set (parts aj, ak, al, ao, ap)")
    p.add_argument("--no-loco", action="store_true", help="skip the leave-one-cloud-out rows (six fits of the best configuration, whichever rows --features picks; the longest part)")
    p.add_argument("--loco-max-points", type=int, metavar="N", help=f"most labelled points each leave-one-cloud-out fit learns from; above it the biggest classes are thinned evenly (default: {DEFAULT_LOCO_MAX_POINTS:,})")
    _report_args(p, plots="a folder for the PNGs: the confusion matrix of the most accurate row, a top-down picture of the test cloud by that row, per-class gains and the leave-one-cloud-out scores")
    p.set_defaults(func=cmd_eval_oakland, command="eval oakland")
    return p


def parse_args(argv=None) -> argparse.Namespace:
    """The command line: ``train oakland`` and ``eval oakland`` by their own parsers, every other
    command by :func:`build_parser`'s."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) >= 2 and argv[0] in ("train", "eval") and argv[1] == "oakland":
        return benchmark_parser(argv[0]).parse_args(argv[2:])
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        # what argparse says at the top, with the top's usage, said by the command's parser:
        # "stacklsh train: error: ..." beside the usage of train
        args.commands[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    del args.commands
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, ConnectionError) as exc:
        # bad input (a malformed file, a missing folder): one clear line, no traceback
        print(f"stacklsh {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # the host's refusal (a full disk, a forbidden folder): one line naming the file; a
        # file written through stacklsh.io.atomic_writer is whole or left as it was
        what = exc.strerror or str(exc)
        print(f"stacklsh {args.command}: error: {what}" + (f": {exc.filename}" if exc.filename else ""), file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


def command() -> int:
    """The ``stacklsh`` process: :func:`main`, then a quick exit."""
    try:
        return main()
    finally:
        # numba and llvmlite leave a heap of small objects, and the collections the interpreter
        # runs as it exits walk them all: 0.2 s of a 0.9 s `stacklsh classify` here
        # (docs/BENCHMARKS.md). Frozen, they are skipped; the process is ending, so nothing they
        # would free matters, and atexit handlers and files closing run as before.
        gc.freeze()


if __name__ == "__main__":
    sys.exit(command())
