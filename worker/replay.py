"""``stacklsh replay``: a rosbag2 of PointCloud2 scans streamed to a running fleet.

The messages of one topic (already CDR in the bag) go unchanged to ``{prefix}/scan/{sensor}``,
at the recorded pace (the bag's timestamps) or at ``rate`` scans per second. The labels that
come back on ``{prefix}/labels/{sensor}`` are matched to the scans by (frame, seq), which a
hasher derives from the PointCloud2 header (``worker.messages.decode_pointcloud2``); the
summary gives scans sent, scans labelled and the p50/p99 latency from put to labels.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from worker.bus import BLOCK, Keys, open_session
from worker.messages import POINTCLOUD2, MessageError, decode_labels, decode_pointcloud2


@dataclass
class Summary:
    bag: str
    topic: str
    key: str
    sent: int = 0
    labelled: int = 0
    invalid: int = 0  # messages of the topic that are not a valid PointCloud2 (not sent)
    latencies_ms: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def percentile(self, q: float) -> float | None:
        return float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else None


def format_summary(s: Summary) -> str:
    lines = [f"replayed {s.topic} of {s.bag} to {s.key}: {s.sent} scans sent in {s.seconds:.1f} s, {s.labelled} labelled"]
    if s.invalid:
        lines.append(f"{s.invalid} messages were not valid PointCloud2 scans and were not sent")
    if s.latencies_ms:
        lines.append(f"latency (put to labels): p50 {s.percentile(50):.1f} ms, p99 {s.percentile(99):.1f} ms")
    else:
        lines.append("latency: no labels came back")
    return "\n".join(lines)


def _open_bag(bag: Path):
    from rosbags.rosbag2 import Reader, ReaderError

    folder = bag.parent if bag.is_file() else bag
    if not folder.exists():
        raise FileNotFoundError(f"no bag {bag}")
    try:
        reader = Reader(folder)
        reader.open()
    except ReaderError as exc:
        raise ValueError(f"cannot read the bag {bag}: {exc}") from None
    return reader


def replay(
    bag: str | Path, topic: str, *, connect=None, zenoh_config: str | None = None, prefix: str = "pcc", sensor: str | None = None,
    rate: float | None = None, wait: float = 10.0, progress: bool = True,
) -> Summary:
    """Stream ``topic`` of ``bag`` to the fleet; returns what was sent and what came back."""
    if rate is not None and not rate > 0:
        raise ValueError(f"--rate must be positive, got {rate}")
    bag = Path(bag)
    keys = Keys(prefix)
    sensor = sensor or topic.strip("/") or "replay"
    summary = Summary(str(bag), topic, keys.scan(sensor))
    reader = _open_bag(bag)
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        if not connections:
            have = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)) or "none"
            raise ValueError(f"the bag {bag} has no topic {topic}; its topics: {have}")
        wrong = [c.msgtype for c in connections if c.msgtype != POINTCLOUD2]
        if wrong:
            raise ValueError(f"topic {topic} of {bag} carries {wrong[0]}, not {POINTCLOUD2}")
        total = sum(c.msgcount for c in connections)
        sent_at: dict[tuple[str, int], float] = {}
        arrived = threading.Condition()

        def on_labels(sample) -> None:
            now = time.perf_counter()
            try:
                doc = decode_labels(sample.payload.to_bytes())
                ident = (doc["frame"], doc["seq"])
            except (MessageError, KeyError, TypeError):
                return
            with arrived:
                start = sent_at.pop(ident, None)
                if start is not None:
                    summary.labelled += 1
                    summary.latencies_ms.append((now - start) * 1000.0)
                    arrived.notify_all()

        with open_session(connect, zenoh_config) as session:
            sub = session.declare_subscriber(keys.labels(sensor), on_labels)
            try:
                started = time.perf_counter()
                first_ns = None
                with tqdm(total=total, desc="replay", unit="scan", disable=not progress) as bar:
                    for i, (_conn, stamp_ns, data) in enumerate(reader.messages(connections=connections)):
                        try:
                            cloud = decode_pointcloud2(data)
                        except MessageError:
                            summary.invalid += 1
                            bar.update()
                            continue
                        first_ns = stamp_ns if first_ns is None else first_ns
                        due = started + (i / rate if rate else (stamp_ns - first_ns) / 1e9)
                        pause = due - time.perf_counter()
                        if pause > 0:
                            time.sleep(pause)
                        with arrived:
                            sent_at[(cloud.frame, cloud.seq)] = time.perf_counter()
                        session.put(keys.scan(sensor), bytes(data), congestion_control=BLOCK)
                        summary.sent += 1
                        bar.update()
                summary.seconds = time.perf_counter() - started
                deadline = time.monotonic() + wait
                with arrived:
                    while summary.labelled < summary.sent and (left := deadline - time.monotonic()) > 0:
                        arrived.wait(left)
            finally:
                sub.undeclare()
    finally:
        reader.close()
    return summary
