"""``stacklsh up``'s supervisor (worker.supervisor), without starting a fleet."""

from worker.bus import Keys
from worker.shard import CodeShardWorker
from worker.supervisor import shards_of_state


def test_a_fleet_started_again_keeps_the_shard_count_of_its_learners_state_files(tmp_path):
    assert shards_of_state(tmp_path / "missing") is None
    assert shards_of_state(tmp_path) is None
    (tmp_path / "context.part").write_bytes(b"")
    (tmp_path / "trainlog.sqlite").write_bytes(b"")
    assert shards_of_state(tmp_path) is None  # the context learner's file is no shard's
    for i in range(2):
        (tmp_path / f"shard-{i}-of-2.part").write_bytes(b"")
    (tmp_path / ".shard-0-of-2.part.1a2b.tmp").write_bytes(b"")  # a write cut short
    assert shards_of_state(tmp_path) == 2


def test_the_state_file_pattern_is_the_learners_own(tmp_path):
    learner = CodeShardWorker(None, Keys("unit"), shard=3, shards=4, state_dir=tmp_path)
    learner.state_path.write_bytes(b"")
    assert shards_of_state(tmp_path) == 4
