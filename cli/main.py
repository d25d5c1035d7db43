"""The ``stacklsh`` command: a thin front that dispatches to the trainer, the workers and the gateway.

Nothing imports this module; it may import any package of the project.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

#: stacklsh.features.FEATURE_SETS, named here so that building the parser does not import
#: numba (a test keeps the two equal)
FEATURE_SETS = ("paper", "paper-z", "compact", "extended")


def _data_dir(value: str | None) -> Path:
    from trainer.oakland import default_data_dir

    return Path(value) if value else default_data_dir()


def cmd_eval(args) -> int:
    from trainer.evaluate import (
        ALL_ROWS,
        format_table,
        run_oakland,
        write_plots,
        write_report,
    )

    rows = ALL_ROWS
    if args.features != "all":
        rows = tuple(r for r in rows if r.features == args.features)
    report = run_oakland(_data_dir(args.data), rows, wider=not args.no_wider, progress=not args.quiet)
    print(format_table(report))
    write_report(report, args.out)
    print(f"report written to {args.out}")
    if args.plots:
        for path in write_plots(report, args.plots):
            print(f"plot written to {path}")
    return 0


def cmd_train(args) -> int:
    from tqdm.auto import tqdm

    from stacklsh.classes import OAKLAND_CLASSES
    from stacklsh.configs import BEST, Config
    from stacklsh.snapshot import save_model
    from trainer import oakland
    from trainer.metrics import scores

    data = _data_dir(args.data)
    with tqdm(total=5, desc="train", unit="step", disable=args.quiet) as bar:
        bar.set_postfix_str("reading the training cloud")
        train = oakland.load_train(data)
        bar.update()
        model = Config(BEST.method, BEST.bits, args.features or BEST.features).estimator()
        bar.set_postfix_str(f"fitting {BEST.method} b={model.bits} ({model.features}) on {int((train.labels != 255).sum()):,} labelled points")
        t0 = time.perf_counter()
        model.fit(train.points, train.labels)
        fit_seconds = time.perf_counter() - t0
        bar.update()
        bar.set_postfix_str(f"writing {Path(args.out).name}")
        save_model(model, args.out)
        bar.update()
        bar.set_postfix_str("reading the test cloud")
        test = oakland.load_test(data)
        bar.update()
        bar.set_postfix_str("scoring the test cloud")
        result = scores(test.labels, model.predict(test.points), OAKLAND_CLASSES)
        bar.update()
    print(f"fitted {BEST.method} b={model.bits} ({model.features} features) in {fit_seconds:.1f} s; "
          f"model written to {args.out} ({Path(args.out).stat().st_size / 1e6:.1f} MB)")
    print(f"test (am): overall accuracy {result['overall_accuracy']:.4f}, mean F1 {result['mean_f1']:.4f}")
    return 0


#: ``--out`` suffixes of ``classify`` and what each writes.
_CLASSIFY_OUTPUTS = {".npy": "npy", ".ply": "ply", ".las": "las", ".laz": "las"}


def _classify_output(input_path: str, out_path: str) -> str:
    """The output kind of ``classify --out``; refuses a bad pair before any work is done."""
    kind = _CLASSIFY_OUTPUTS.get(Path(out_path).suffix.lower())
    if kind is None:
        raise ValueError(f"--out {out_path}: the suffix must be .npy (labels), .ply (points and labels), "
                         ".las or .laz (the input LAS with its classification set)")
    if kind == "las" and Path(input_path).suffix.lower() not in (".las", ".laz"):
        raise ValueError(f"--out {out_path}: LAS/LAZ output copies the points and header of a LAS/LAZ input, "
                         f"and {Path(input_path).name} is not one; use --out with .ply or .npy")
    return kind


def cmd_classify(args) -> int:
    from tqdm.auto import tqdm

    from stacklsh.io import atomic_writer, centred_float32, write_las, write_ply
    from stacklsh.snapshot import load_model
    from trainer.oakland_files import read_cloud  # every format of stacklsh.io, and the Oakland files

    kind = _classify_output(args.input, args.out)
    with tqdm(total=4, desc="classify", unit="step", disable=args.quiet) as bar:
        bar.set_postfix_str("loading the model")
        model = load_model(args.model)
        bar.update()
        bar.set_postfix_str(f"reading {Path(args.input).name}")
        cloud = read_cloud(args.input)
        bar.update()
        bar.set_postfix_str(f"labelling {len(cloud.points):,} points")
        t0 = time.perf_counter()
        points, _offset = centred_float32(cloud, model.lattice_unit)  # float32 without losing georeferenced digits, on the model's lattice
        labels = model.predict(points)
        seconds = time.perf_counter() - t0
        bar.update()
        bar.set_postfix_str(f"writing {Path(args.out).name}")
        if kind == "las":
            write_las(args.out, cloud, labels, table=model.classes_table())
            what = "LAS classification (ASPRS codes)"
        elif kind == "ply":
            write_ply(args.out, cloud.points, labels)
            what = "points and labels"
        else:
            with atomic_writer(args.out) as f:  # like the .ply and .las outputs: whole or not at all
                np.save(f, labels)
            what = "labels"
        bar.update()
    print(f"{len(labels):,} points labelled in {seconds:.2f} s ({len(labels) / seconds:,.0f} points/s); {what} written to {args.out}")
    return 0


def cmd_demo(args) -> int:
    from trainer.demo import run

    return run(args.data)


def _session_args(p, with_connect=True):
    if with_connect:
        p.add_argument("--connect", action="append", help="Zenoh router endpoint to connect to, repeatable (env STACKLSH_CONNECT, comma-separated; default: tcp/127.0.0.1:7447)")
        p.add_argument("--zenoh-config", help="a Zenoh client config (JSON5) to start from, e.g. with TLS or user/password (env STACKLSH_ZENOH_CONFIG)")
    p.add_argument("--prefix", help="key prefix of the bus (env STACKLSH_PREFIX; default: pcc)")
    p.add_argument("--log-level", help="DEBUG, INFO, WARNING (env STACKLSH_LOG_LEVEL; default: INFO)")


def _metrics_arg(p):
    p.add_argument("--metrics-port", type=int, help="serve Prometheus metrics on this port (env STACKLSH_METRICS_PORT; default: none)")


def cmd_router(args) -> int:
    import zenoh

    from worker.bus import zenoh_config
    from worker.runtime import setup_logging, stop_on_signals
    from worker.settings import RouterSettings, from_args

    settings = from_args(RouterSettings, args)
    setup_logging("router", settings.log_level)
    with stop_on_signals() as stop, zenoh.open(zenoh_config(mode="router", listen=settings.listen, file=settings.config)):
        print(f"Zenoh router listening on {', '.join(settings.listen or ['the endpoints of ' + str(settings.config)])}", flush=True)
        stop.wait()
    return 0


def cmd_learner(args) -> int:
    from worker.bus import Keys, open_session, parse_fraction
    from worker.learner import Learner
    from worker.runtime import setup_logging, share_cores, stop_on_signals
    from worker.settings import LearnerSettings, from_args

    s = from_args(LearnerSettings, args)
    setup_logging("learner", s.log_level)
    share_cores()
    shard, shards = parse_fraction(s.shard, "--shard")
    with stop_on_signals() as stop, open_session(s.connect, s.zenoh_config) as session:
        learner = Learner(
            session, Keys(s.prefix), role=s.role, shard=shard, shards=shards, state_dir=s.state_dir,
            bootstrap=s.bootstrap, publish_period=s.publish_period, publish_updates=s.publish_updates,
            metrics_port=s.metrics_port,
        )
        learner.run(stop)
    return 0


def cmd_hasher(args) -> int:
    from stacklsh.configs import FLEET, Config
    from stacklsh.io import read_class_table
    from worker.bus import Keys, open_session, parse_fraction
    from worker.hasher import Hasher
    from worker.runtime import reuse_freed_memory, setup_logging, share_cores, stop_on_signals
    from worker.settings import HasherSettings, from_args

    s = from_args(HasherSettings, args)
    setup_logging("hasher", s.log_level)
    share_cores()
    reuse_freed_memory()
    member, members = parse_fraction(s.member, "--member")
    # the fleet's configuration, with the settings tuned for the feature set asked for
    config = Config(FLEET.method, FLEET.bits if s.bits is None else s.bits, s.features or FLEET.features)
    overrides = {} if s.classes is None else {"class_table": read_class_table(s.classes).to_doc()}
    params = config.estimator(**overrides).get_params()
    with stop_on_signals() as stop, open_session(s.connect, s.zenoh_config) as session:
        Hasher(session, Keys(s.prefix), member=member, members=members, params=params, metrics_port=s.metrics_port, workers=s.workers, ros_labels=s.ros_labels).run(stop)
    return 0


def cmd_gateway(args) -> int:
    from service.gateway import serve
    from service.settings import GatewaySettings
    from worker.runtime import reuse_freed_memory, setup_logging, share_cores

    given = {}
    if args.http:
        host, _, port = args.http.rpartition(":")
        given.update(host=host or "127.0.0.1", port=int(port))
    if args.connect:
        given["connect"] = args.connect
    for name in ("prefix", "zenoh_config", "log_level"):
        if getattr(args, name) is not None:
            given[name] = getattr(args, name)
    settings = GatewaySettings(**given)
    setup_logging("gateway", settings.log_level)
    share_cores()
    reuse_freed_memory()
    serve(settings)
    return 0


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
    extra = []
    if s.bits is not None:
        extra += ["--bits", str(s.bits)]
    if s.features is not None:
        extra += ["--features", s.features]
    if s.classes is not None:
        extra += ["--classes", str(Path(s.classes).resolve())]
    if s.ros_labels:
        extra += ["--ros-labels"]
    children = supervisor.fleet(s.listen, s.http, s.prefix, s.state_dir, s.model, s.shards, s.hashers, extra, metrics_base=s.metrics_base)
    host, _, port = s.http.rpartition(":")
    print(f"fleet on {s.listen}, prefix {s.prefix!r}: gateway http://{host}:{port}/docs, metrics http://{host}:{port}/metrics", flush=True)
    with stop_on_signals() as stop:
        return supervisor.run(children, stop)


def cmd_info(args) -> int:
    import json

    from stacklsh.snapshot import load_model
    from trainer.describe import format_description

    doc = load_model(args.model).describe()
    print(json.dumps(doc, indent=2) if args.json else format_description(doc))
    return 0


def cmd_publish_model(args) -> int:
    from stacklsh.snapshot import model_from_bytes
    from worker.bus import BLOCK, Keys, open_session
    from worker.settings import BusSettings, from_args

    s = from_args(BusSettings, args)
    data = Path(args.model).read_bytes()
    model = model_from_bytes(data)  # refuse a bad file here, not on every learner
    keys = Keys(s.prefix)
    with open_session(s.connect, s.zenoh_config) as session:
        session.put(keys.model("bootstrap"), data, congestion_control=BLOCK)
        time.sleep(0.5)  # let the put leave before the session closes
    print(f"published {args.model} ({model.features} features, b={model.bits}) to {keys.model('bootstrap')}")
    return 0


def cmd_replay(args) -> int:
    from trainer.replay import format_summary, replay
    from worker.settings import BusSettings, from_args

    s = from_args(BusSettings, args)
    summary = replay(args.bag, args.topic, connect=s.connect, zenoh_config=s.zenoh_config, prefix=s.prefix, sensor=args.sensor,
                     rate=args.rate, wait=args.wait, progress=not args.quiet)
    print(format_summary(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stacklsh", description="Stacked locally hashed learning for point clouds.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the fleet, teach it over the bus, label scans", description="Start the fleet (stacklsh up) on loopback, stream labelled clouds to it (Oakland's training cloud when the data is found, else synthetic streets), publish scans it has not seen, and print accuracy and latency; serve until Ctrl-C (DEMO_ONCE=1: exit after the summary).")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("eval", help="reproduce the paper's Table 1", description="Every row of the paper's Table 1 on a dataset's protocol, printed beside the paper's numbers and written as JSON.")
    p.add_argument("dataset", choices=["oakland"], help="the benchmark")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.add_argument("--out", default="report.json", help="the JSON report (default: %(default)s)")
    p.add_argument("--plots", help="a folder for the confusion matrix and per-class gain PNGs")
    p.add_argument("--features", choices=["all", *FEATURE_SETS], default="all", help="which rows (default: %(default)s)")
    p.add_argument("--no-wider", action="store_true", help="skip the wider test set (parts aj, ak, al, ao, ap)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train", help="train the best configuration", description="Train the best configuration (stacked LSH SVM, extended features) on the paper's training set and save it as a snapshot.")
    p.add_argument("dataset", choices=["oakland"], help="the benchmark")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.add_argument("--out", default="model.slh", help="the model snapshot (default: %(default)s)")
    p.add_argument("--features", choices=FEATURE_SETS, help="override the feature set")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "classify", help="label every point of a file",
        description="Label every point of a cloud file: .las/.laz (LAS 1.0-1.4, LAZ via lazrs), .ply (ascii or "
        "binary), .pcd (ascii or binary), .xyz_label_conf, .node_features or .npy. Coordinates are centred on a "
        "lattice point (a multiple of the model's lattice unit) before float32, so georeferenced clouds lose no precision. The output follows the "
        "suffix of --out: .npy, one uint8 class index per input point in input order; .ply, binary PLY of "
        "double x y z and uchar label; .las/.laz (LAS/LAZ input only), the input points unchanged with the "
        "classification field set to ASPRS codes (vegetation 5, wire 14, pole 64 (user definable), ground 2, "
        "facade 6).",
    )
    p.add_argument("input", help="the cloud file (.las .laz .ply .pcd .xyz_label_conf .node_features .npy)")
    p.add_argument("--model", required=True, help="a model snapshot from `stacklsh train`")
    p.add_argument("--out", default="labels.npy", help="the output: .npy labels, .ply points and labels, or .las/.laz (LAS input only) (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_classify)

    p = sub.add_parser("up", help="run a Zenoh router and the whole fleet on this host", description="Start a Zenoh router, the learners (code shards and the context learner), the hashers and the HTTP gateway under one supervisor that restarts a crashed child and stops them all on SIGINT or SIGTERM. Flags win over the environment (STACKLSH_<FLAG>, e.g. STACKLSH_STATE_DIR).")
    p.add_argument("--listen", help="the router's endpoint (env STACKLSH_LISTEN; default: tcp/127.0.0.1:7447)")
    p.add_argument("--http", help="the gateway's HOST:PORT (env STACKLSH_HTTP; default: 127.0.0.1:8000)")
    p.add_argument("--state-dir", help="where the learners keep their state (env STACKLSH_STATE_DIR; default: state)")
    p.add_argument("--model", help="bootstrap the learners with a model from `stacklsh train` (used when they have no state)")
    p.add_argument("--shards", type=int, help="code learner shards (env STACKLSH_SHARDS; default: 2)")
    p.add_argument("--hashers", type=int, help="hashers (env STACKLSH_HASHERS; default: 1)")
    p.add_argument("--bits", type=int, help="hash bits of a fresh fleet (default: 8)")
    p.add_argument("--features", choices=FEATURE_SETS, help="features of a fresh fleet (default: compact)")
    p.add_argument("--classes", help="the class table (YAML or JSON) of a fresh fleet (env STACKLSH_CLASSES; default: Oakland's five)")
    p.add_argument("--ros-labels", action="store_true", default=None, help="the hashers also answer every scan as a PointCloud2 on {prefix}/labels/{sensor}/ros (env STACKLSH_ROS_LABELS)")
    p.add_argument("--metrics-base", type=int, help="first port of the workers' metrics endpoints, one per worker (env STACKLSH_METRICS_BASE; default: 9101; 0: none)")
    _session_args(p, with_connect=False)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("router", help="run a Zenoh router", description="A Zenoh router (multicast scouting off) for the fleet's clients.")
    p.add_argument("--listen", action="append", help="endpoint to listen on, repeatable, e.g. tcp/0.0.0.0:7447; replaces the config's (env STACKLSH_LISTEN)")
    p.add_argument("--config", help="a Zenoh router config (JSON5), e.g. deploy/zenoh/router.json5 (env STACKLSH_ROUTER_CONFIG)")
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
    p.add_argument("--ros-labels", action="store_true", default=None, help="also answer every scan as a PointCloud2 (x, y, z float32, label uint8) on {prefix}/labels/{sensor}/ros (env STACKLSH_ROS_LABELS)")
    _metrics_arg(p)
    _session_args(p)
    p.set_defaults(func=cmd_hasher)

    p = sub.add_parser("gateway", help="run the HTTP gateway", description="Classification and training over HTTP, the live model, Prometheus metrics. Settings: flags, else STACKLSH_GATEWAY_* variables (STACKLSH_GATEWAY_MAX_BODY_BYTES, STACKLSH_GATEWAY_GUARD_CLASSIFY, ...); STACKLSH_API_TOKEN guards POST /v1/train.")
    p.add_argument("--http", help="HOST:PORT (env STACKLSH_GATEWAY_HOST and STACKLSH_GATEWAY_PORT; default: 127.0.0.1:8000)")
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


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, ConnectionError) as exc:
        # bad input (a malformed file, a missing folder): one clear line, no traceback
        print(f"stacklsh {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
