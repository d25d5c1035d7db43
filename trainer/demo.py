"""``make demo`` for the batch core: train on synthetic streets, label an unseen one, and, when
the Oakland 3-D data is found, train the best configuration on the paper's split and score it."""

from __future__ import annotations

import time

from stacklsh.classes import OAKLAND_CLASSES
from stacklsh.synthetic import street_scene
from trainer.evaluate import BEST, model_for
from trainer.metrics import scores


def _print_scores(title: str, result: dict, seconds: float, n: int) -> None:
    print(f"\n{title}: overall accuracy {result['overall_accuracy']:.3f}, mean F1 {result['mean_f1']:.3f}, "
          f"{n:,} points in {seconds:.2f} s ({n / seconds:,.0f} points/s)")
    for name, c in result["per_class"].items():
        print(f"  {name:<11} precision {c['precision']:.3f}  recall {c['recall']:.3f}  F1 {c['f1']:.3f}  ({c['support']:,} points)")


def run(data_dir=None) -> int:
    points, labels = street_scene(30_000, seed=1)
    test_points, test_labels = street_scene(80_000, seed=2)
    model = model_for(BEST["method"], BEST["bits"], BEST["features"])
    print(f"synthetic street: training {BEST['method']} b={BEST['bits']} ({BEST['features']} features) on {len(points):,} points")
    t0 = time.perf_counter()
    model.fit(points, labels)
    print(f"fitted in {time.perf_counter() - t0:.1f} s (the first run also compiles the kernels)")
    model.predict(test_points[:2000])  # warm the kernels before timing
    t0 = time.perf_counter()
    predicted = model.predict(test_points)
    _print_scores("synthetic street, unseen layout", scores(test_labels, predicted, OAKLAND_CLASSES), time.perf_counter() - t0, len(test_points))

    from trainer import oakland

    try:
        root = oakland.resolve_data_dir(data_dir)
        train, test = oakland.load_train(root), oakland.load_test(root)
    except (FileNotFoundError, ValueError):
        print("\nOakland 3-D not found (set STACKLSH_DATA to the folder holding oakland3d/): synthetic only.")
        return 0
    print(f"\nOakland 3-D found: training on the paper's split ({int((train.labels != 255).sum()):,} labelled points)")
    model = model_for(BEST["method"], BEST["bits"], BEST["features"])
    t0 = time.perf_counter()
    model.fit(train.points, train.labels)
    print(f"fitted in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    predicted = model.predict(test.points)
    _print_scores("Oakland test cloud (am)", scores(test.labels, predicted, OAKLAND_CLASSES), time.perf_counter() - t0, len(test.points))
    print("\nThe whole Table 1: stacklsh eval oakland --data DIR --out report.json")
    return 0
