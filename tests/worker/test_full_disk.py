"""A full disk: a real fleet (`stacklsh up`) whose state directory (the training log's SQLite
file and the learners' state) is a small tmpfs the test mounts and then fills. New training
is refused, clearly and counted (`/v1/train` 503, reason `store`; the bus client's
NotAcknowledged), scans are still labelled, and once space is freed the fleet takes
training again by itself and has learned every acknowledged point once."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import urllib.request

import pytest

from bench.rigs import child_pids, role_of
from stacklsh.synthetic import street_scene
from worker.localfleet import running_fleet
from worker.messages import encode_cloud
from worker.trainlog import NotAcknowledged

PREFIX = "fulldisk"


@contextlib.contextmanager
def small_filesystem(path, size: str = "48m"):
    """A tmpfs of ``size`` mounted at ``path`` for the block (root: the test's machine and CI)."""
    path.mkdir(parents=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(folder) -> int:
    """Write a file in ``folder`` until its filesystem has no byte left; the bytes written."""
    written, block = 0, b"\0" * (1 << 20)
    with open(folder / "filler", "wb", buffering=0) as f:
        for size in (1 << 20, 1 << 12, 1):
            chunk = block[:size]
            with contextlib.suppress(OSError):
                while True:
                    written += f.write(chunk)
    return written


def rejected(http: str, reason: str) -> float:
    """The gateway's count of training refusals for ``reason`` (its /metrics)."""
    text = urllib.request.urlopen(f"http://{http}/metrics", timeout=10).read().decode()
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith("stacklsh_messages_rejected_total{") and 'key="http_train"' in line and f'reason="{reason}"' in line)


def test_a_full_disk_refuses_training_clearly_keeps_labelling_and_recovers_when_freed(tmp_path):
    clouds = [street_scene(4000, seed=700 + i) for i in range(4)]
    scan, _ = street_scene(3000, seed=799)
    with small_filesystem(tmp_path / f"{PREFIX}-state") as state, running_fleet(tmp_path, PREFIX, timeout=120) as fleet:
        c = fleet.client
        c.train("first", 1, *clouds[0])
        c.wait_for(lambda: c.model_info()["points_learned"] > 0, 60, f"the first cloud learned\n{fleet.log()}")
        # a cloud acknowledged, then the disk filled before the learners can save what they learn of it:
        # the hashers are held (SIGSTOP) from the acknowledgement until the disk is full
        hashers = [pid for pid in child_pids(fleet.process.pid) if role_of(pid) == "hasher"]
        for pid in hashers:
            os.kill(pid, signal.SIGSTOP)
        try:
            c.train("before", 1, *clouds[1])
            assert fill(state) > 0
        finally:
            for pid in hashers:
                os.kill(pid, signal.SIGCONT)
        acknowledged = labelled(clouds[0]) + labelled(clouds[1])
        # the learners learn it and cannot save it: counted, said, and nothing published a restart would forget
        c.wait_for(lambda: any(s.get("rejected", {}).get("learner:store") for s in c.status()), 30, f"a learner's save refused\n{fleet.log()}")
        # training is refused while the disk is full: on the bus and over HTTP, saying why, counted
        with pytest.raises(NotAcknowledged) as refused:
            c.train("while-full", 1, *clouds[2], timeout=10)
        assert refused.value.reason == "store" and "training log cannot take it" in str(refused.value)
        status, body = c.post("/v1/train", encode_cloud("while-full", 2, *clouds[2]), "application/msgpack")
        assert status == 503 and json_reason(body) == "store", body
        assert rejected(c.http, "store") >= 1
        # scans are still labelled, by the last model the fleet published
        c.scan("during", 1, scan)
        doc, _ = c.wait_for(lambda: c.labels("during", 1, timeout=2), 30, "a scan labelled while the disk is full")
        assert doc["status"] == "labelled" and len(doc["labels"]) == len(scan)
        # space freed: the learners save and publish what they learned, training is taken
        # again, and every acknowledged point is learned once
        (state / "filler").unlink()
        c.wait_for(lambda: _try_train(c, "after", 1, clouds[3]), 30, "training taken again")
        acknowledged += labelled(clouds[3])
        info = c.wait_caught_up(120)
        assert info["points_acknowledged"] == acknowledged
        assert info["points_learned"] == acknowledged, info


def _try_train(client, frame, seq, cloud):
    try:
        return client.train(frame, seq, *cloud, timeout=5)
    except NotAcknowledged:
        return None


def json_reason(body: bytes) -> str | None:
    return json.loads(body).get("detail", {}).get("reason")


def labelled(cloud) -> int:
    return int((cloud[1] != 255).sum())


def test_fill_leaves_no_byte(tmp_path):
    with small_filesystem(tmp_path / "small", "1m") as small:
        fill(small)
        with pytest.raises(OSError), open(small / "more", "wb", buffering=0) as f:
            f.write(b"\0" * 4096)
