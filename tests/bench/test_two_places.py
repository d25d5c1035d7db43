"""Oakland then KITTI online: the class map, and a short stream over both places."""

import json

import numpy as np
import pytest

from bench.two_places import KITTI_AS_OAKLAND, kitti_lookup, kitti_place, main
from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.io import read_class_table


def test_every_mapped_kitti_class_is_one_of_the_benchmarks_and_means_an_oakland_class(kitti_sample):
    names = read_class_table(kitti_sample / "semantic-kitti.yaml").names
    assert set(KITTI_AS_OAKLAND) <= set(names)  # a renamed class would silently be geometry
    assert set(KITTI_AS_OAKLAND.values()) <= set(OAKLAND_CLASSES)
    lookup = kitti_lookup(names)
    assert lookup[UNLABELLED] == UNLABELLED
    assert [OAKLAND_CLASSES[lookup[names.index(k)]] for k in KITTI_AS_OAKLAND] == list(KITTI_AS_OAKLAND.values())
    assert (lookup[[i for i, n in enumerate(names) if n not in KITTI_AS_OAKLAND]] == UNLABELLED).all()


def test_the_kitti_place_scores_behind_the_car_what_it_learns_ahead_of_it(kitti_sample):
    (train_points, train_labels), (test_points, test_labels) = kitti_place(kitti_sample)
    assert (train_labels[train_points[:, 0] <= 0] == UNLABELLED).all() and (train_labels != UNLABELLED).sum() > 10_000
    assert (test_labels[test_points[:, 0] >= 0] == UNLABELLED).all() and (test_labels != UNLABELLED).sum() > 10_000
    assert OAKLAND_CLASSES.index("wire") not in np.unique(train_labels)


def test_a_stream_over_both_places_scores_both_after_every_strip_in_process_and_over_a_fleet(oakland_dir, kitti_sample, tmp_path):
    out, png = tmp_path / "two.json", tmp_path / "two.png"
    argv = ["--data", str(oakland_dir), "--kitti", str(kitti_sample), "--seeds", "0", "--passes", "1", "--tiles", "2", "--out", str(out), "--plot", str(png), "--fleet"]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    (run,) = report["runs"]
    stages = [c["stage"] for c in run["curve"]]
    assert stages == sorted(stages, key=["oakland", "kitti"].index) and {"oakland", "kitti"} == set(stages)
    learned = [c["points_learned"] for c in run["curve"]]
    assert learned == sorted(learned) and learned[-1] == learned[stages.index("kitti") - 1] + report["kitti_points_labelled"]
    before, after = run["curve"][stages.index("kitti") - 1], run["curve"][-1]
    assert after["kitti"]["overall_accuracy"] > before["kitti"]["overall_accuracy"]  # the second place is learned
    assert before["oakland"]["overall_accuracy"] > 0.85 and after["oakland"]["overall_accuracy"] > before["oakland"]["overall_accuracy"] - 0.02  # and the first kept
    s = report["summary"]
    assert s["oakland_change"] == round(s["overall_accuracy"]["oakland_after_kitti"] - s["overall_accuracy"]["oakland_before_kitti"], 4)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fleet = report["fleet"]  # the second stream waited for: learned, on top of the first
    first, second = fleet["after_oakland"], fleet["after_kitti"]
    assert second["stream"]["points_streamed"] == report["kitti_points_labelled"]
    assert second["kitti"]["model_version"] > first["kitti"]["model_version"]
    assert second["kitti"]["overall_accuracy"] > first["kitti"]["overall_accuracy"]
    # the fleet's code learners replayed their past, as --online-replay asked
    assert first["model"]["online_replay"] == 0.5 and second["model"]["rows_replayed"] > first["model"]["rows_replayed"] > 0


@pytest.mark.parametrize("share", [0.0, 0.5])
def test_the_online_replay_asked_for_is_what_the_learners_replay(oakland_dir, kitti_sample, share):
    from bench.two_places import one_seed
    from trainer import oakland
    from worker.client import strips

    train, test = oakland.load_train(oakland_dir), oakland.load_test(oakland_dir)
    kitti_train, kitti_test = kitti_place(kitti_sample)
    places = {"oakland": (test.points, test.labels), "kitti": kitti_test}
    run = one_seed(0, (train.points, train.labels), places, kitti_train, 1, 2, 1, online_replay=share)
    batches = [int((y != UNLABELLED).sum()) for _, y in [*strips(train.points, train.labels, 2), *strips(*kitti_train, 2)]]
    # every strip after the first replays its share of rows beside its own
    expected = np.cumsum([0] + [round(share * n) for n in batches[1:]])
    assert [c["rows_replayed"] for c in run["curve"]] == expected.tolist()
    assert [c["points_learned"] for c in run["curve"]] == np.cumsum(batches).tolist()  # replayed rows are not points learned
