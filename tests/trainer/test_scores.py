"""Scores of a labelling: mean IoU as the street benchmarks take it, over the classes present."""

import numpy as np

from trainer.metrics import scores

CLASSES = ["road", "car", "pole", "person"]


def test_mean_iou_is_over_the_classes_in_the_truth_or_the_predictions():
    truth = np.array([0, 0, 0, 0, 1, 1, 255, 255])
    predicted = np.array([0, 0, 0, 2, 1, 0, 3, 3])  # pole predicted once, never true; person only on points not scored
    s = scores(truth, predicted, CLASSES)
    road, car, pole = 3 / 5, 1 / 2, 0.0  # tp / (tp + fp + fn)
    assert [s["per_class"][c]["iou"] for c in CLASSES] == [round(road, 4), round(car, 4), pole, 0.0]
    assert s["iou_classes"] == 3  # person is in neither the scored truth nor the predictions of scored points
    assert s["mean_iou"] == round((road + car + pole) / 3, 4)
    assert s["mean_f1"] == round((3 / 4 + 2 / 3) / 4, 4)  # F1 over every class: road 3/4, car 2/3, pole and person 0


def test_a_class_the_table_has_and_the_data_lacks_does_not_lower_the_mean():
    truth = np.array([0, 1, 0, 1])
    few, many = scores(truth, truth, CLASSES[:2]), scores(truth, truth, CLASSES)
    assert few["mean_iou"] == many["mean_iou"] == 1.0 and many["iou_classes"] == 2
    assert scores(np.full(3, 255), np.zeros(3), CLASSES)["mean_iou"] == 0.0  # nothing scored
