"""The ``stacklsh`` command: a thin front that dispatches to the trainer (and, later, the fleet).

Nothing imports this module; it may import any package of the project.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _data_dir(value: str | None) -> Path:
    from trainer.oakland import default_data_dir

    return Path(value) if value else default_data_dir()


def cmd_eval(args) -> int:
    from trainer.evaluate import EXTENDED_ROWS, PAPER_ROWS, format_table, run_oakland, write_plots, write_report

    rows = PAPER_ROWS + EXTENDED_ROWS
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
    from stacklsh.io import save_model
    from trainer import oakland
    from trainer.evaluate import BEST, model_for
    from trainer.metrics import scores
    from stacklsh.classes import OAKLAND_CLASSES

    data = _data_dir(args.data)
    train = oakland.load_train(data)
    model = model_for(BEST["method"], BEST["bits"], args.features or BEST["features"])
    print(f"training {BEST['method']} b={model.bits} features={model.features} on {int((train.labels != 255).sum())} labelled points")
    t0 = time.perf_counter()
    model.fit(train.points, train.labels)
    print(f"fitted in {time.perf_counter() - t0:.1f} s")
    save_model(model, args.out)
    print(f"model written to {args.out} ({Path(args.out).stat().st_size / 1e6:.1f} MB)")
    test = oakland.load_test(data)
    result = scores(test.labels, model.predict(test.points), OAKLAND_CLASSES)
    print(f"test (am): overall accuracy {result['overall_accuracy']:.4f}, mean F1 {result['mean_f1']:.4f}")
    return 0


def cmd_classify(args) -> int:
    from tqdm.auto import tqdm

    from stacklsh.io import load_model, read_cloud

    with tqdm(total=4, desc="classify", unit="step", disable=args.quiet) as bar:
        bar.set_postfix_str("loading the model")
        model = load_model(args.model)
        bar.update()
        bar.set_postfix_str(f"reading {Path(args.input).name}")
        cloud = read_cloud(args.input)
        bar.update()
        bar.set_postfix_str(f"labelling {len(cloud.points):,} points")
        t0 = time.perf_counter()
        labels = model.predict(cloud.points)
        seconds = time.perf_counter() - t0
        bar.update()
        bar.set_postfix_str(f"writing {Path(args.out).name}")
        np.save(args.out, labels)
        bar.update()
    print(f"{len(labels):,} points labelled in {seconds:.2f} s ({len(labels) / seconds:,.0f} points/s); labels written to {args.out}")
    return 0


def cmd_demo(args) -> int:
    from trainer.demo import run

    return run(args.data)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stacklsh", description="Stacked locally hashed learning for point clouds.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="train and label a synthetic street (and Oakland, when found)", description="Train on a synthetic street scene, label an unseen one, and, when the Oakland 3-D data is found, train on the paper's split and score the test cloud.")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("eval", help="reproduce the paper's Table 1", description="Every row of the paper's Table 1 on a dataset's protocol, printed beside the paper's numbers and written as JSON.")
    p.add_argument("dataset", choices=["oakland"], help="the benchmark")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.add_argument("--out", default="report.json", help="the JSON report (default: %(default)s)")
    p.add_argument("--plots", help="a folder for the confusion matrix and per-class gain PNGs")
    p.add_argument("--features", choices=["all", "paper", "extended"], default="all", help="which rows (default: %(default)s)")
    p.add_argument("--no-wider", action="store_true", help="skip the wider test set (parts aj, ak, al, ao, ap)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train", help="train the best configuration", description="Train the best configuration (stacked LSH SVM, extended features) on the paper's training set and save it as a snapshot.")
    p.add_argument("dataset", choices=["oakland"], help="the benchmark")
    p.add_argument("--data", help="the oakland3d folder (default: $STACKLSH_DATA/oakland3d)")
    p.add_argument("--out", default="model.slh", help="the model snapshot (default: %(default)s)")
    p.add_argument("--features", choices=["paper", "extended"], help="override the feature set")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("classify", help="label every point of a file", description="Label every point of a cloud file (.xyz_label_conf, .node_features, .pcd, .npy), writing one uint8 class index per input point, in input order.")
    p.add_argument("input", help="the cloud file")
    p.add_argument("--model", required=True, help="a model snapshot from `stacklsh train`")
    p.add_argument("--out", default="labels.npy", help="the labels (.npy, default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_classify)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as exc:
        # bad input (a malformed file, a missing folder): one clear line, no traceback
        print(f"stacklsh {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
