"""``stacklsh eval oakland``'s wider test set per cloud, its leave-one-cloud-out rows and the
information-gain rows, on synthetic part3 clouds (seconds, no data needed): the loaders of
trainer.oakland give a synthetic street per part, and a cheap configuration stands in for BEST."""

import json
from dataclasses import dataclass

import numpy as np
import pytest

from cli.main import main
from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.configs import Config
from stacklsh.model import StackedLSHClassifier
from stacklsh.synthetic import street_scene
from trainer import evaluate, oakland

PARTS = ("aj", "ak", "al", "am", "an", "ao", "ap")


@dataclass(frozen=True)
class _Cheap(Config):
    """A configuration whose estimator stacks on two folds, not five."""

    def estimator(self, **overrides):
        return super().estimator(**{"folds": 2, **overrides})


#: stands in for BEST: stacked (two passes over the clouds), cheap
CHEAP = _Cheap("stacked-lsh-knn", 2, "paper")
ROWS = (evaluate.Row("lsh-svm", 2, None, "cheap", "paper"), evaluate.Row(CHEAP.method, CHEAP.bits, None, "the best", CHEAP.features))
MAX_POINTS = 2_000
N_POINTS = 800  # a synthetic cloud's


def _raw(part):
    points, labels = street_scene(N_POINTS, seed=PARTS.index(part) + 1, length=10.0)
    return oakland.LabelledCloud(f"oakland_part3_{part}", points, labels)


def _subset(cloud, every):
    """The cloud labelled at every ``every``-th point only, as the protocol's subsets are."""
    labels = np.full(len(cloud), UNLABELLED, np.uint8)
    labels[::every] = cloud.labels[::every]
    return oakland.LabelledCloud(cloud.name, cloud.points, labels)


def _patch_loaders(mp):
    mp.setattr(oakland, "load_raw_labelled", lambda data_dir, part: _raw(part))
    mp.setattr(oakland, "load_train", lambda data_dir=None: _subset(_raw("an"), 2))
    mp.setattr(oakland, "load_test", lambda data_dir=None: _subset(_raw("am"), 3))
    mp.setattr(oakland, "load_wider", lambda data_dir=None: [_raw(p) for p in oakland.WIDER_PARTS])


@pytest.fixture(scope="module")
def run():
    """run_oakland on the synthetic parts, with the point arrays each leave-one-out fit got;
    (report, fitted: the parts of each fit_clouds call of several clouds)."""
    fitted = []
    real_fit_clouds = StackedLSHClassifier.fit_clouds
    by_points = {}

    def spy(self, clouds, **kwargs):
        fitted.append([by_points.get(np.asarray(c[0]).tobytes()[:4096], "?") for c in clouds])
        return real_fit_clouds(self, clouds, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        _patch_loaders(mp)
        for part in PARTS:
            by_points[_raw(part).points.tobytes()[:4096]] = part
        mp.setattr(StackedLSHClassifier, "fit_clouds", spy)
        report = evaluate.run_oakland("synthetic", ROWS, loco=True, loco_max_points=MAX_POINTS, best=CHEAP, progress=False)
    return report, [parts for parts in fitted if len(parts) > 1]  # the rows' fits are of one cloud


def test_the_wider_scores_are_kept_pooled_and_given_per_cloud(run):
    report, _ = run
    for row in report["rows"]:
        wide = row["wider"]
        assert list(wide["per_cloud"]) == list(oakland.WIDER_PARTS)
        # the pooled scores are those of the clouds together
        assert np.sum([c["confusion"] for c in wide["per_cloud"].values()], axis=0).tolist() == wide["confusion"]
        assert sum(c["points_scored"] for c in wide["per_cloud"].values()) == wide["points_scored"] == 5 * N_POINTS
        for name, s in wide["per_cloud"].items():
            truth = _raw(name).labels
            assert s["points_scored"] == len(truth) and s["per_class"]["pole"]["support"] == int((truth == 2).sum())


def test_each_cloud_left_out_is_scored_by_a_model_of_the_others(run):
    report, fitted = run
    loo = report["leave_one_out"]
    assert loo["max_points"] == MAX_POINTS and loo["configuration"] == {"method": CHEAP.method, "bits": CHEAP.bits, "features": CHEAP.features, "hamming_radius": CHEAP.hamming_radius}
    assert list(loo["clouds"]) == ["am", *oakland.WIDER_PARTS]
    # one fit per cloud left out, on what the report says; the arrays fitted on are those of
    # the other clouds, never the one scored
    assert len(fitted) == len(loo["clouds"])
    for (held, s), parts in zip(loo["clouds"].items(), fitted):
        assert held not in s["trained_on"] and held not in parts
        assert s["trained_on"] == parts == [p for p in PARTS if p != held]
        assert 0 < s["points_learned"] <= MAX_POINTS
    # am is scored at the protocol's test points, the others whole
    assert loo["clouds"]["am"]["points_scored"] == len(range(0, N_POINTS, 3))
    assert all(loo["clouds"][p]["points_scored"] == N_POINTS for p in oakland.WIDER_PARTS)
    pooled = loo["pooled_wider"]
    assert pooled["clouds"] == list(oakland.WIDER_PARTS)
    assert np.sum([loo["clouds"][p]["confusion"] for p in oakland.WIDER_PARTS], axis=0).tolist() == pooled["confusion"]
    assert loo["clouds"]["aj"]["overall_accuracy"] > 0.5  # a model, not noise


def test_the_report_is_json_and_its_tables_hold_a_line_per_cloud(run, tmp_path):
    report, _ = run
    evaluate.write_report(report, tmp_path / "r.json")
    loaded = json.loads((tmp_path / "r.json").read_text())
    assert loaded["best"] == {"method": CHEAP.method, "bits": CHEAP.bits, "features": CHEAP.features, "hamming_radius": CHEAP.hamming_radius}
    assert set(loaded["leave_one_out"]) == {"configuration", "max_points", "clouds", "pooled_wider"}

    wider = evaluate.format_wider_table(report).splitlines()
    assert "the best" not in wider[0] and f"{CHEAP.method} b={CHEAP.bits} {CHEAP.features}" in wider[0]
    heads = wider[1].split()
    for name in OAKLAND_CLASSES:
        assert heads.count(name) == 2  # its recall and precision
    body = [line.split()[0] for line in wider[3:]]
    assert body == [*oakland.WIDER_PARTS, "pooled"]
    best = evaluate.best_row(report)
    aj = next(line for line in wider[3:] if line.startswith("aj "))
    assert f"{best['wider']['per_cloud']['aj']['overall_accuracy']:.3f}" in aj

    assert f"{best['wider']['per_cloud']['aj']['mean_iou']:.3f}" == aj.split()[4]  # OA, mean F1, mean IoU

    loco = evaluate.format_loco_table(report).splitlines()
    assert [line.split()[0] for line in loco[3:]] == ["am", *oakland.WIDER_PARTS, "pooled"]
    am = loco[3].split()
    # an only (the best row on the test cloud) beside the leave-one-out score
    assert am[1] == f"{best['overall_accuracy']:.3f}" and am[2] == f"{report['leave_one_out']['clouds']['am']['overall_accuracy']:.3f}"
    assert am[5:7] == [f"{best['mean_iou']:.3f}", f"{report['leave_one_out']['clouds']['am']['mean_iou']:.3f}"]
    assert "mean IoU" in evaluate.format_table(report).splitlines()[0]

    text = evaluate.format_oakland(report)
    assert text.startswith(evaluate.format_table(report)) and "\n".join(wider) in text and "\n".join(loco) in text
    names = [p.name for p in evaluate.write_plots(report, tmp_path / "plots")]
    assert "leave_one_out.png" in names


def test_without_the_best_row_the_loco_table_has_no_an_column(run):
    report, _ = run
    others = {**report, "rows": [r for r in report["rows"] if r["title"] != "the best"]}
    assert evaluate.format_wider_table(others) == ""
    lines = evaluate.format_loco_table(others).splitlines()
    assert all(line.split()[1] == "-" for line in lines[3:])
    assert evaluate.format_loco_table({**report, "leave_one_out": None}) == ""


class _Auto(StackedLSHClassifier):
    """A model that says it chose its bits by information gain, as ``bits="auto"`` will."""

    def fit(self, points, labels, **kwargs):
        super().fit(points, labels, **kwargs)
        self.information_gains_ = [{"bits": np.int64(b), "hamming_radius": r, "gain_bits": np.float64(0.1 * b)}
                                   for b, r in ((1, 0), (2, 0), (2, 1))]
        self.bits_, self.hamming_radius_ = np.int64(2), 0
        return self


def test_a_row_that_chose_its_bits_reports_the_candidates(monkeypatch):
    seen = []

    def fake_model_for(method, bits, features, **overrides):
        seen.append(bits)
        return (_Auto if bits == "auto" else StackedLSHClassifier)(bits=2, local="svm", features=features, stacked=False)

    monkeypatch.setattr(evaluate, "model_for", fake_model_for)
    train, test = _subset(_raw("an"), 2), _subset(_raw("am"), 3)
    row = evaluate.Row("lsh-svm", "auto", None, "auto bits", "paper")
    cache = evaluate.FeatureCache()
    result = evaluate.evaluate_row(row, train, test, [], cache)
    assert seen == ["auto"]  # the row's "auto" goes to the estimator as it is
    assert result["information_gain"]["chosen"] == {"bits": 2, "hamming_radius": 0}
    assert [c["bits"] for c in result["information_gain"]["candidates"]] == [1, 2, 2]
    plain = evaluate.evaluate_row(evaluate.Row("lsh-svm", 2, None, "fixed", "paper"), train, test, [], cache)
    assert "information_gain" not in plain
    report = {"classes": list(OAKLAND_CLASSES), "rows": [result]}
    json.dumps(report)  # numpy scalars made plain
    assert evaluate.format_table(report).splitlines()[2].split()[1] == "auto"
    gains = evaluate.format_information_gain(report).splitlines()
    assert "chose bits 2, Hamming radius 0" in gains[0]
    assert [line.split()[:2] for line in gains[3:]] == [["1", "0"], ["2", "0"], ["2", "1"]]
    assert gains[4].endswith("<- chosen") and not gains[3].endswith("<- chosen")
    assert evaluate.format_information_gain({"rows": [{**result, "information_gain": None}]}) == ""


@pytest.mark.parametrize(("flags", "loco", "max_points"), [([], True, 100_000), (["--no-loco"], False, 100_000),
                                                           (["--loco-max-points", "1500"], True, 1_500)])
def test_the_command_runs_the_loco_rows_unless_told_not_to(run, monkeypatch, tmp_path, capsys, flags, loco, max_points):
    asked = {}

    def ran(data_dir, rows, **kwargs):  # the report of the fixture's run, as asked
        asked.update(kwargs)
        return {k: v for k, v in run[0].items() if k != "leave_one_out" or kwargs["loco"]}

    monkeypatch.setattr(evaluate, "run_oakland", ran)
    assert main(["eval", "oakland", "--data", str(tmp_path), "--out", str(tmp_path / "r.json"), "--quiet", *flags]) == 0
    assert asked == {"wider": True, "loco": loco, "loco_max_points": max_points, "progress": False, "scored_clouds": None}  # no --plots: no picture
    out = capsys.readouterr().out
    report = json.loads((tmp_path / "r.json").read_text())
    assert ("leave_one_out" in report) == loco and ("leave one cloud out" in out) == loco
    assert "wider test set" in out and all(f"\n{p} " in out for p in oakland.WIDER_PARTS)


@pytest.mark.parametrize(("argv", "message"), [
    (["eval", "oakland", "--loco-max-points", "0"], "--loco-max-points must be at least 1, got 0"),
    (["eval", "oakland", "--no-loco", "--loco-max-points", "10"], "--loco-max-points caps the leave-one-cloud-out fits, which --no-loco skips"),
])
def test_the_loco_flags_are_refused_where_they_mean_nothing(tmp_path, capsys, argv, message):
    assert main([a.format(d=tmp_path) for a in argv] + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_the_test_cloud_scored_by_the_most_accurate_row_is_pictured_from_above(tmp_path):
    from trainer.metrics import scores

    clouds = []
    with pytest.MonkeyPatch.context() as mp:
        _patch_loaders(mp)
        report = evaluate.run_oakland("synthetic", ROWS, wider=False, progress=False, scored_clouds=clouds)
    (cloud,) = clouds
    assert cloud.name == "oakland_part3_am" and len(cloud.points) == N_POINTS
    best = evaluate.most_accurate(report["rows"])
    assert scores(cloud.truth, cloud.predicted, OAKLAND_CLASSES)["confusion"] == best["confusion"]
    names = [p.name for p in evaluate.write_plots(report, tmp_path / "plots", clouds)]
    assert names[0] == "confusion.png" and names[-1] == "topdown_oakland_part3_am.png"
