"""ROS 2 over Zenoh against a real fleet on loopback: a PointCloud2 scan is labelled as the
same points sent as msgpack, answered also as a PointCloud2 (``--ros-labels``), and
``stacklsh replay`` streams a rosbag2 to the fleet and prints its summary."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_ros2 import SPREAD, pointcloud2

from stacklsh.model import StackedLSHClassifier
from stacklsh.snapshot import save_model
from stacklsh.synthetic import street_scene
from worker.localfleet import running_fleet
from worker.messages import decode_pointcloud2, typestore

TRAIN = street_scene(8_000, seed=11)
SCAN = street_scene(4_000, seed=12)[0]


@pytest.fixture(scope="module")
def ros_fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ros2")
    # any model will do: C=0.001 and 2 folds fit in 3 s where the defaults and 3 folds take 11 s
    model = StackedLSHClassifier(bits=4, folds=2, C=0.001, features="paper").fit(*TRAIN)
    save_model(model, tmp / "model.slh")
    with running_fleet(tmp, "ros", features=None, bits=None, model=str(tmp / "model.slh"), env={"STACKLSH_ROS_LABELS": "1"}) as f:
        c = f.client
        c.wait_for(lambda: c.get("/readyz")[0] == 200 and c.model_info()["stacked"], 60, f"the bootstrapped model\n{f.log()}")
        yield f, model


def test_a_pointcloud2_scan_gets_the_labels_of_the_same_points_as_msgpack(ros_fleet):
    fleet, model = ros_fleet
    c = fleet.client
    organised = np.vstack([SCAN, np.full((4_032 - len(SCAN), 3), np.nan, np.float32)])  # 63 x 64, NaN holes
    ros_answers = []
    sub = c.session.declare_subscriber(c.keys.labels("lidar/ros"), lambda sample: ros_answers.append(sample.payload.to_bytes()))

    try:
        c.scan("msgpack", 1, SCAN, sensor="lidar")
        as_msgpack, _ = c.labels("msgpack", 1, timeout=60)
        data = pointcloud2(organised, layout=SPREAD, height=63, frame="velodyne", stamp=(100, 5))
        c.put_raw(c.keys.scan("lidar"), data)
        got = c.labels("velodyne", 100_000_000_005, timeout=60)
        assert got is not None, fleet.log()
        as_ros, _ = got
        c.wait_for(lambda: len(ros_answers) == 2, 30, f"both answers on labels/lidar/ros\n{fleet.log()}")
    finally:
        sub.undeclare()
    assert len(as_ros["labels"]) == len(organised) and (as_ros["labels"][len(SCAN):] == 255).all()
    assert np.array_equal(as_ros["labels"][: len(SCAN)], as_msgpack["labels"])
    assert np.array_equal(as_msgpack["labels"], model.predict(SCAN))
    # the msgpack scan's answer came first on labels/lidar/ros; the PointCloud2's is the last
    answer = typestore().deserialize_cdr(ros_answers[-1], "sensor_msgs/msg/PointCloud2")
    assert (answer.height, answer.width, answer.header.frame_id) == (63, 64, "velodyne")
    label = next(f for f in answer.fields if f.name == "label")
    assert np.array_equal(np.frombuffer(answer.data.tobytes(), np.uint8).reshape(-1, answer.point_step)[:, label.offset], as_ros["labels"])
    assert np.array_equal(decode_pointcloud2(ros_answers[-1]).points, SCAN)


def test_replay_streams_a_bag_to_the_fleet(ros_fleet, tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    fleet, _ = ros_fleet
    bag = tmp_path / "drive"
    ts = typestore()
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        for i in range(3):
            w.write(conn, 1_000_000_000 + i * 100_000_000, pointcloud2(SCAN[i::3], layout=SPREAD, stamp=(200 + i, 0)))
    cmd = [sys.executable, "-m", "cli.main", "replay", str(bag), "--connect", fleet.client.connect, "--prefix", "ros", "--sensor", "bag", "--quiet"]
    out = subprocess.run([*cmd, "--topic", "/points", "--wait", "60"], capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr + fleet.log()
    assert "3 scans sent" in out.stdout and "3 labelled" in out.stdout and "p99" in out.stdout, out.stdout
    out = subprocess.run([*cmd, "--topic", "/nope"], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2 and "/nope" in out.stderr and "/points (sensor_msgs/msg/PointCloud2)" in out.stderr and str(bag) in out.stderr, out.stderr
