"""The assembler takes only what the fleet's learners would publish: parts on their own keys,
newer than those held, finite, and a new encoding only once parts learned on it arrive."""

from __future__ import annotations

import numpy as np
import pytest

from stacklsh import parts
from stacklsh.model import StackedLSHClassifier
from stacklsh.synthetic import street_scene
from worker.assembly import Assembler
from worker.bus import Keys, Stats

KEYS = Keys("asm")


def fitted(seed: int) -> StackedLSHClassifier:
    return StackedLSHClassifier(bits=3, folds=3, features="paper", random_state=seed).fit(*street_scene(3000, seed=seed))


@pytest.fixture(scope="module")
def fleet_parts():
    """``{encoding, shard/0, shard/1, context}`` of two models (packed), as their learners publish them."""
    out = []
    for seed in (1, 2):
        model = fitted(seed)
        doc = {"encoding": model.encoding().to_doc()}
        for i in range(2):
            part = model.code_learners(i, 2).part()
            doc[f"shard/{i}"] = part
        doc["context"] = model.context_learner().part()
        out.append(doc)
    return out


def offer(assembler, part: dict, key: str | None = None, **changes) -> bool:
    doc = {**part, **changes}
    own = f"shard/{doc['shard']}" if doc["part"] == "shard" else doc["part"]
    return assembler.offer(parts.pack_part(doc), KEYS.model(key or own))


def serving(first) -> Assembler:
    a = Assembler(KEYS, Stats())
    for k in ("encoding", "shard/0", "shard/1", "context"):
        assert offer(a, first[k])
    assert a.model()[0] is not None
    return a


def test_an_encoding_alone_never_takes_the_live_model_away(fleet_parts):
    first, second = fleet_parts
    a = serving(first)
    _, version = a.model()
    assert offer(a, second["encoding"])  # kept aside
    model, now = a.model()
    assert model is not None and now == version and a.encoding.id == first["encoding"]["id"]
    # once the fleet has learned on it (its shard 0 arrived), the new encoding labels
    assert offer(a, second["shard/0"]) and offer(a, second["shard/1"])
    model, _ = a.model()
    assert model is not None and a.encoding.id == second["encoding"]["id"]


def test_a_part_on_another_key_older_or_not_finite_is_refused_and_counted(fleet_parts):
    first, _ = fleet_parts
    a = serving(first)
    _, version = a.model()
    assert not offer(a, first["shard/0"], key="shard/1")
    assert not offer(a, first["context"], key="shard/0")
    newer = {**first["shard/1"], "version": first["shard/1"]["version"] + 1}
    assert offer(a, newer)
    assert not offer(a, first["shard/1"])  # a replay of the version before
    assert offer(a, newer)  # the same version again: nothing new, nothing refused
    coef = np.array(first["context"]["coef"])
    coef[0, 0] = np.nan
    assert not offer(a, first["context"], coef=coef, version=first["context"]["version"] + 5)
    assert dict(a.stats.rejected) == {"model:wrong_key": 2, "model:stale": 1, "model:nan": 1}
    assert a.model()[1] == version + 1  # the newer shard 1 only


def test_the_model_info_says_the_replay_share_and_the_rows_every_shard_replayed(fleet_parts):
    first, _ = fleet_parts
    a = serving(first)
    assert a.info()["online_replay"] == first["encoding"]["params"]["online_replay"] == 0.5
    assert a.info()["rows_replayed"] == 0  # a batch fit's learners have replayed nothing
    assert offer(a, first["shard/0"], version=first["shard/0"]["version"] + 1, rows_replayed=300)
    assert offer(a, first["shard/1"], version=first["shard/1"]["version"] + 1, rows_replayed=45)
    assert a.info()["rows_replayed"] == 345
