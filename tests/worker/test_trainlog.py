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


def test_a_restarted_log_checks_clouds_against_the_table_it_took_last(tmp_path, street_rows):
    # every learner and the log killed after a class was added: the log comes back before any
    # learner answers for the encoding, and must not refuse the new class's labels

    from stacklsh import parts
    from stacklsh.classes import ClassChange
    from worker.bus import Keys, open_router, open_session
    from worker.client import append
    from worker.localfleet import free_port
    from worker.trainlog import LogWorker, NotAcknowledged

    enc, _, _ = street_rows
    wider = enc.with_class_change(ClassChange("add", "extra", reads=(99,)))
    db = tmp_path / "log.sqlite"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    labels = np.full(50, 255, np.uint8)
    labels[:20] = enc.n_classes  # the added class's index
    with open_router([endpoint]), open_session(endpoint) as session:
        store = TrainingLog(db)
        worker = LogWorker(session, Keys("restart"), store, learners=["shard-0-of-1", "context"], n_classes=enc.n_classes)
        worker._take_encoding(parts.pack_part(wider.to_doc()))  # as its subscriber takes a put
        store.close()
        payload = encode_cloud("f", 1, np.zeros((50, 3), np.float32), labels)
        for saved in (True, False):
            store = TrainingLog(db)
            if not saved:  # a log from before the change never took it: the class is refused
                store._db.execute("DELETE FROM fleet_table")
            worker = LogWorker(session, Keys("restart"), store, learners=["shard-0-of-1", "context"], n_classes=enc.n_classes)
            worker.start()  # no learner on the bus to answer for the encoding
            try:
                if saved:
                    assert store.saved_table() == {"n_classes": enc.n_classes + 1, "retired": [], "max_extent": parts.estimator_for(wider.params).max_extent}
                    assert worker.n_classes == enc.n_classes + 1
                    assert append(session, Keys("restart"), "van", payload, timeout=10)["accepted"] == 20
                else:
                    with pytest.raises(NotAcknowledged, match="not classes of the fleet's table"):
                        append(session, Keys("restart"), "van", payload, timeout=10)
            finally:
                worker.close()
                store.close()
