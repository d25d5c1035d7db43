"""The training log's store and its bookkeeping, in process (the fleet's use of it is in
test_durable.py)."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from worker.messages import decode_cloud, encode_cloud
from worker.trainlog import LogProgress, TrainingLog


def cloud(frame="f", seq=1, n=10, labelled=7):
    labels = np.full(n, 255, np.uint8)
    labels[:labelled] = 1
    payload = encode_cloud(frame, seq, np.zeros((n, 3), np.float32), labels)
    return decode_cloud(payload, require_labels=True), payload


def test_an_entry_is_committed_once_per_frame_and_seq(tmp_path):
    log = TrainingLog(tmp_path / "log.sqlite")
    c, payload = cloud()
    assert log.append("van", c, payload) == (1, False)
    assert log.append("van", c, payload) == (1, True)  # a retry: the same entry
    c2, payload2 = cloud(seq=2**64 - 1, labelled=3)  # a u64 seq, past SQLite's i64
    assert log.append("van", c2, payload2) == (2, False)
    assert log.head() == 2 and log.labelled() == 10 and log.labelled(after=1) == 3 and log.labelled_of([2]) == 3
    assert log.payload(1) == payload
    log.close()
    # committed: another connection, as after a crash, sees both
    again = TrainingLog(tmp_path / "log.sqlite")
    assert again.head() == 2 and again.payload(2) == payload2
    assert again.forget_payloads(1) == 1 and again.payload(1) is None and again.labelled() == 10  # what it was stays
    again.close()


def test_the_log_is_sqlite_in_wal_mode(tmp_path):
    TrainingLog(tmp_path / "log.sqlite").close()
    with sqlite3.connect(tmp_path / "log.sqlite") as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_progress_counts_entries_learned_out_of_order():
    p = LogProgress()
    for lsn in (2, 3, 5):
        p.add(lsn)
    assert p.through == 0 and p.has(3) and not p.has(1) and not p.has(4)
    p.add(1)
    assert p.through == 3 and p.done == {5}
    p.add(4)
    assert p.through == 5 and p.done == set()
    assert LogProgress.from_doc(p.to_doc()) == p
    with pytest.raises(ValueError):
        LogProgress.from_doc({"through": 4, "done": [3]})  # done must lie above through
