"""A fleet of seven classes of its own, from a class table file: trained over HTTP and the
bus, serving the table's classes over HTTP and the bus."""

from __future__ import annotations

import json

import numpy as np
import yaml

from stacklsh.synthetic import street_scene
from worker.localfleet import running_fleet
from worker.messages import encode_cloud

SEVEN = {
    "classes": [
        {"name": "road", "reads": [11]}, {"name": "ground", "reads": [2]}, {"name": "low vegetation", "reads": [3]},
        {"name": "high vegetation", "reads": [5]}, {"name": "wire", "reads": [14]}, {"name": "pole", "reads": [64]},
        {"name": "building", "reads": [6]},
    ],
    "ignore": [0, 1],
}


def seven_classes(points, labels):
    """Oakland's five classes split into the table's seven: ground into road and ground (by
    x), vegetation into low and high (by height)."""
    out = np.full(len(labels), 255, np.uint8)
    ground, veg = labels == 3, labels == 0
    out[ground] = np.where(points[ground, 0] < np.median(points[ground, 0]), 0, 1)
    out[veg] = np.where(points[veg, 2] < np.median(points[veg, 2]), 2, 3)
    out[labels == 1], out[labels == 2], out[labels == 4] = 4, 5, 6
    return out


def test_a_fleet_learns_and_serves_the_classes_of_its_table(tmp_path):
    table = tmp_path / "seven.yaml"
    table.write_text(yaml.safe_dump(SEVEN))
    clouds = [street_scene(12_000, seed=40 + i) for i in range(3)]
    clouds = [(p, seven_classes(p, l)) for p, l in clouds]
    with running_fleet(tmp_path, "seven", features="paper", bits=4, env={"STACKLSH_CLASSES": str(table)}) as fleet:
        c = fleet.client
        # the gateway shows the table the fleet was started with from the start
        assert c.model_info()["classes"] == [entry["name"] for entry in SEVEN["classes"]]
        # over HTTP, then over the bus, each cloud once the one before is learned: context
        # rows need a model to score with
        learned = 0
        for i, (p, l) in enumerate(clouds):
            if i == 0:
                status, body = c.post("/v1/train", encode_cloud("http-0", 0, p, l), "application/msgpack")
                assert status == 200, body
            else:
                c.train(f"bus-{i}", i, p, l)
            learned += int((l != 255).sum())
            c.wait_for(lambda n=learned: c.model_info()["points_learned"] >= n, 120, f"cloud {i} to be learned\n{fleet.log()}")
        c.wait_for(lambda: c.model_info()["stacked"], 60, f"the final classifier\n{fleet.log()}")
        info = c.model_info()
        assert info["n_classes"] == 7 and info["classes"] == [entry["name"] for entry in SEVEN["classes"]]
        assert info["class_table"]["classes"][0] == {"name": "road", "reads": [11], "writes": 11}
        test_points, test_labels = street_scene(8_000, seed=49)
        truth = seven_classes(test_points, test_labels)
        # the last context rows may still be landing: HTTP and the bus are compared under one
        # model version (a few tries, each a fresh pair of requests)
        for attempt in range(10):
            status, body = c.post("/v1/classify", json.dumps({"frame": "http", "seq": attempt, "points": test_points.tolist()}).encode(), "application/json")
            assert status == 200, body
            answer = json.loads(body)
            c.scan("scan", attempt, test_points)
            over_bus, _ = c.labels("scan", attempt, timeout=60)
            if over_bus["model_version"] == answer["model_version"]:
                break
        assert over_bus["model_version"] == answer["model_version"], "the model kept changing"
        over_http = np.array(answer["labels"])
        assert np.array_equal(over_bus["labels"], over_http)
        assert over_http.max() < 7 and len(np.unique(over_http)) >= 5
        # the splits of ground and vegetation are not all geometry: scored with them merged
        merged = np.array([0, 0, 1, 1, 2, 3, 4])
        assert (merged[over_http] == merged[truth]).mean() > 0.8, (merged[over_http] == merged[truth]).mean()
        assert (over_http == truth).mean() > 0.5
