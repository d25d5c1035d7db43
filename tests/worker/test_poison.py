"""Hostile and broken messages on every key the fleet listens on, between valid ones.

A real fleet (`stacklsh up`) starts from the model of `stacklsh train oakland`; hypothesis
makes the poison (garbage, rows of huge finite values, labels and folds outside the tables,
rows of the wrong width, forged encodings, parts on the wrong key or with NaN, replays of
old parts, clouds too wide to grid) and every so often a valid labelled tile of Oakland's
training cloud and a valid scan go out between them. At the end: no process died, every
refusal was counted under its reason by every worker that met it, every valid labelled
point was learned once, and the accuracy on the test cloud moved no more than the valid
clouds alone move it.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.rigs import child_pids
from stacklsh import parts
from stacklsh.codec import decode_array, encode_array, pack, unpack
from stacklsh.encoding import Encoding
from stacklsh.online import context_row_bounds
from stacklsh.snapshot import load_model
from trainer import oakland
from trainer.train import train_oakland
from worker.client import strips
from worker.localfleet import running_fleet
from worker.messages import encode_cloud

pytestmark = pytest.mark.oakland

MSGPACK = "application/msgpack"
SHARDS = ("shard-0-of-2", "shard-1-of-2")
#: poison messages put by the fuzz, and how often a valid tile and scan go between them
EXAMPLES, VALID_EVERY = 240, 30


@pytest.fixture(scope="module")
def oakland_model(oakland_dir, tmp_path_factory):
    path = tmp_path_factory.mktemp("poison") / "oakland.slh"
    train_oakland(oakland_dir, path, progress=False)
    return path


@pytest.fixture(scope="module")
def data(oakland_dir):
    return oakland.load_train(oakland_dir), oakland.load_test(oakland_dir)


def am_accuracy(client, test) -> float:
    status, body = client.post("/v1/classify", encode_cloud("am", 1, test.points.astype(np.float32)), MSGPACK, accept=MSGPACK, timeout=120)
    assert status == 200, body[:300]
    labels = decode_array(unpack(body)["labels"], "labels")
    known = test.labels != 255
    return float((labels[known] == test.labels[known]).mean())


def rejected(client) -> dict[str, Counter]:
    """Each worker's refusals by ``key:reason``, by worker id (the gateway as "gateway")."""
    out = {}
    for s in client.status():
        out["gateway" if s["role"] == "gateway" else s["id"]] = Counter(s["rejected"]) + Counter({"scans_dropped": s["counts"].get("scans_dropped", 0)})
    return out


def current_parts(client) -> dict[str, bytes]:
    """The parts the fleet serves now, by key."""
    return {str(r.ok.key_expr): r.ok.payload.to_bytes() for r in client.session.get(client.keys.model("**"), timeout=3.0) if r.ok is not None}


def versions(parts_by_key: dict[str, bytes], keys) -> dict[str, int]:
    """The version of each learned part (the shards' and the context's) of ``parts_by_key``."""
    return {k: parts.unpack_part(v)["version"] for k, v in parts_by_key.items() if k != keys.model("encoding")}


def miscounted(before: dict, after: dict, sent: Counter) -> list[tuple]:
    """The poison's refusals not counted as expected between the ``rejected`` of ``before``
    and ``after``: ``(who, reason, counted, sent)`` of each (none: every refusal counted)."""

    def delta(who, reason):
        return after.get(who, Counter())[reason] - before.get(who, Counter())[reason]

    hashers = [w for w in after if w not in (*SHARDS, "context", "gateway", "log")]
    out = []
    for (who, reason), n in ((k, v) for k, v in sent.items() if k != "messages"):
        if who == "shards":
            out += [(shard, reason, delta(shard, reason), n) for shard in SHARDS if delta(shard, reason) != n]
        elif who == "hashers":
            if reason == "scan:bad_cloud":  # the scans a hasher labels, and those it dropped for newer ones
                counted, want = sum(delta(h, reason) + delta(h, "scans_dropped") for h in hashers), n
            else:
                counted, want = sum(delta(h, reason) for h in hashers), n * len(hashers)
            out += [("hashers", reason, counted, want)] if counted != want else []
        elif delta(who, reason) != n:
            out.append((who, reason, delta(who, reason), n))
    return out


def poison(encoding: Encoding, old_parts: dict[str, bytes], keys):
    """A strategy of ``(key, payload, expected)``: ``expected`` maps a worker (or "hashers",
    "shards") to the ``key:reason`` it counts the message under, or to ``"any"``."""
    d, c, n_folds = encoding.n_point_features, encoding.n_classes, encoding.params["folds"]
    enc_id = encoding.id
    n_codes = 1 << encoding.params["bits"]
    ctx_width = len(context_row_bounds(encoding)[0])
    sizes = st.integers(1, 64)
    huge = st.floats(1e5, 3e38, allow_nan=False, allow_infinity=False) | st.floats(-3e38, -1e5, allow_nan=False, allow_infinity=False)

    def learn(n, rows, labels, folds, code=None, enc=enc_id):
        doc = {"encoding": enc, "frame": "poison", "seq": 1, "rows": encode_array(rows), "labels": encode_array(labels)}
        if folds is not None:
            doc["folds"] = encode_array(folds)
        return keys.learn(code) if code is not None else keys.learn_context, pack(doc)

    @st.composite
    def huge_rows(draw):
        n = draw(sizes)
        rows = np.zeros((n, d), np.float32)
        rows[draw(st.integers(0, n - 1)), draw(st.integers(0, d - 1))] = draw(huge)
        key, payload = learn(n, rows, np.zeros(n, np.uint8), np.zeros(n, np.uint8), draw(st.integers(0, n_codes - 1)))
        return key, payload, {"shards": "learn:out_of_range"}

    @st.composite
    def bad_labels(draw):
        n = draw(sizes)
        labels = np.zeros(n, np.uint8)
        labels[draw(st.integers(0, n - 1))] = draw(st.integers(c, 255))
        key, payload = learn(n, np.zeros((n, d), np.float32), labels, np.zeros(n, np.uint8), draw(st.integers(0, n_codes - 1)))
        return key, payload, {"shards": "learn:labels"}

    @st.composite
    def bad_folds(draw):
        n = draw(sizes)
        folds = np.full(n, draw(st.integers(n_folds, 255)), np.uint8)
        key, payload = learn(n, np.zeros((n, d), np.float32), np.zeros(n, np.uint8), folds, draw(st.integers(0, n_codes - 1)))
        return key, payload, {"shards": "learn:folds"}

    @st.composite
    def wrong_width(draw):
        n, w = draw(sizes), draw(st.integers(1, 2 * d).filter(lambda w: w != d))
        key, payload = learn(n, np.zeros((n, w), np.float32), np.zeros(n, np.uint8), np.zeros(n, np.uint8), draw(st.integers(0, n_codes - 1)))
        return key, payload, {"shards": "learn:width"}

    @st.composite
    def forged_encoding_id(draw):
        n = draw(sizes)
        key, payload = learn(n, np.zeros((n, d), np.float32), np.zeros(n, np.uint8), np.zeros(n, np.uint8), draw(st.integers(0, n_codes - 1)), enc=draw(st.integers(0, 2**62).filter(lambda e: e != enc_id)))
        return key, payload, {"shards": "learn:encoding"}

    @st.composite
    def code_out_of_range(draw):
        n = draw(sizes)
        key, payload = learn(n, np.zeros((n, d), np.float32), np.zeros(n, np.uint8), np.zeros(n, np.uint8), draw(st.integers(n_codes, 10**9)))
        return key, payload, {"shards": "learn:code"}

    @st.composite
    def context_poison(draw):
        n = draw(sizes)
        kind = draw(st.sampled_from(["out_of_range", "labels", "width"]))
        rows, labels = np.zeros((n, ctx_width), np.float32), np.zeros(n, np.uint8)
        if kind == "out_of_range":
            rows[draw(st.integers(0, n - 1)), draw(st.integers(0, ctx_width - 1))] = draw(huge)
        elif kind == "labels":
            labels[:] = draw(st.integers(c, 255))
        else:
            rows = np.zeros((n, draw(st.integers(1, 2 * ctx_width).filter(lambda w: w != ctx_width))), np.float32)
        key, payload = learn(n, rows, labels, None)
        return key, payload, {"context": f"learn:{kind}"}

    @st.composite
    def forged_encoding(draw):
        # a valid encoding of the same parameters, scaled from other features: every check
        # passes, but the fleet has learned on its own
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        F = rng.normal(size=(64, d)).astype(np.float32)
        doc = parts.new_encoding(encoding.params, F, c).to_doc()
        return keys.model("encoding"), parts.pack_part(doc), {"shards": "model:encoding_conflict"}

    @st.composite
    def part_on_wrong_key(draw):
        shard = draw(st.sampled_from([0, 1]))
        payload = old_parts[keys.model(f"shard/{shard}")]
        return keys.model(f"shard/{1 - shard}"), payload, {"gateway": "model:wrong_key", "hashers": "model:wrong_key"}

    @st.composite
    def part_with_nan(draw):
        doc = parts.unpack_part(old_parts[keys.model("context")])
        coef = np.array(doc["coef"])
        coef.flat[draw(st.integers(0, coef.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        doc["coef"], doc["version"] = coef, doc["version"] + 10**6
        return keys.model("context"), parts.pack_part(doc), {"gateway": "model:nan", "hashers": "model:nan"}

    @st.composite
    def replay(draw):
        key = draw(st.sampled_from([keys.model("shard/0"), keys.model("shard/1"), keys.model("context")]))
        return key, old_parts[key], {"gateway": "model:stale", "hashers": "model:stale"}

    @st.composite
    def train_bad_labels(draw):
        n = draw(st.integers(10, 200))
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        labels = np.zeros(n, np.uint8)
        labels[draw(st.integers(0, n - 1))] = draw(st.integers(c, 254))
        return keys.train("poison"), encode_cloud("poison", 1, rng.normal(size=(n, 3)), labels), {"log": "train:label"}

    @st.composite
    def too_wide(draw):
        n = draw(st.integers(10, 200))
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        points = rng.normal(size=(n, 3)).astype(np.float32)
        points[0, draw(st.integers(0, 2))] = draw(st.floats(1e6, 1e30))
        return keys.scan("poison"), encode_cloud("poison", draw(st.integers(0, 2**31)), points), {"hashers": "scan:bad_cloud"}

    garbage = st.tuples(
        st.sampled_from([keys.scan("poison"), keys.train("poison"), keys.learn(3), keys.learn_context, keys.model("encoding"),
                         keys.model("shard/0"), keys.model("context"), keys.model("bootstrap"), keys.learn("banana"),
                         keys.log_entry(10**6), keys.log_entry("x"), keys.log_progress("shard-0-of-2"), keys.log_progress("nobody")]),
        st.binary(max_size=96),
    ).map(lambda kp: (kp[0], kp[1], {}))
    return st.one_of(huge_rows(), bad_labels(), bad_folds(), wrong_width(), forged_encoding_id(), code_out_of_range(), context_poison(),
                     forged_encoding(), part_on_wrong_key(), part_with_nan(), replay(), train_bad_labels(), too_wide(), garbage)


#: valid tiles sent in a run: one before the poison, then one every VALID_EVERY messages
VALID_TILES = 1 + EXAMPLES // VALID_EVERY


def run(tmp_path, model_path, train, test, *, poisoned: bool) -> dict:
    """A fleet started from ``model_path`` learns :data:`VALID_TILES` tiles of the training
    cloud, each waited for, and with ``poisoned`` the fuzz's messages between them."""
    prefix = "poison" if poisoned else "clean"
    with running_fleet(tmp_path, prefix, features=None, bits=None, model=model_path, timeout=120, shards=2) as fleet:
        c = fleet.client
        try:  # a bound, not a timing: the fleet's processes start and load the model in turns with whatever else runs
            c.wait_for(lambda: c.get("/readyz")[0] == 200, 120, "the bootstrapped model")
        except TimeoutError as exc:
            raise TimeoutError(f"{exc}\n{fleet.log()}") from None
        encoding = load_model(model_path).encoding()
        # the parts as served now: replayed later, once learning has moved every version on
        old_parts = c.wait_for(lambda: (p := current_parts(c)).keys() >= {c.keys.model(k) for k in ("shard/0", "shard/1", "context")} and p, 30, "the fleet's parts")
        out = {"before_accuracy": am_accuracy(c, test), "before": rejected(c), "sent": Counter()}
        pids = child_pids(fleet.process.pid)
        learned = [c.model_info()["points_learned"]]
        valid = [(p.astype(np.float32), lab) for p, lab in strips(train.points, train.labels, 24)]
        sent_valid = [0]

        def send_valid():
            i = sent_valid[0]
            p, lab = valid[i % len(valid)]
            c.train("tile", i, p, lab)
            learned.append(learned[-1] + int((lab != 255).sum()))
            # a scan waits for its labels: the hasher drops the oldest of a queue of scans, and
            # the poison scans would crowd it out
            c.scan("valid-scan", i, p[:2000])
            assert c.labels("valid-scan", i, timeout=30) is not None, f"valid scan {i} unanswered"
            # each tile learned before the next: both runs learn in the same steps
            c.wait_for(lambda: c.model_info()["points_learned"] >= learned[-1], 60, f"tile {i} learned\n{fleet.log()}")
            sent_valid[0] += 1

        send_valid()
        # every learned part has moved on from the parts kept (their replays are then stale)
        kept = versions(old_parts, c.keys)
        c.wait_for(lambda: all(versions(current_parts(c), c.keys).get(k, 0) > v for k, v in kept.items()), 60, f"every part published again\n{fleet.log()}")
        if poisoned:
            sent = out["sent"]

            @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                      suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.large_base_example])
            @given(poison(encoding, old_parts, c.keys))
            def put_poison(message):
                key, payload, expected = message
                c.put_raw(key, payload)
                for who, reason in expected.items():
                    sent[who, reason] += 1
                sent["messages"] += 1
                if sent["messages"] % VALID_EVERY == 0 and sent_valid[0] < VALID_TILES:
                    send_valid()

            put_poison()
        while sent_valid[0] < VALID_TILES:
            send_valid()
        # the last refusals counted (or, past the deadline, the test names what is missing) and
        # the last publication taken: every learner caught up, the gateway's model settled
        try:
            c.wait_for(lambda: not miscounted(out["before"], rejected(c), out["sent"]), 60, "every refusal counted")
        except TimeoutError:
            pass
        c.wait_caught_up()
        out.update(after=rejected(c), after_accuracy=am_accuracy(c, test), points_learned=c.model_info()["points_learned"], expected_learned=learned[-1])
        out["restarted"] = child_pids(fleet.process.pid) != pids
    return out


def test_poison_on_every_key_costs_nothing(tmp_path, oakland_model, data):
    train, test = data
    clean = run(tmp_path, oakland_model, train, test, poisoned=False)
    got = run(tmp_path, oakland_model, train, test, poisoned=True)
    assert not got["restarted"], "a fleet process died and was restarted"
    # every valid labelled point learned, once
    assert got["points_learned"] == got["expected_learned"] and clean["points_learned"] == clean["expected_learned"]
    sent = got["sent"]
    assert miscounted(got["before"], got["after"], sent) == []  # every refusal counted, by every worker that met it
    print(f"poison: {sent['messages']} messages, {VALID_TILES} valid tiles; am {got['before_accuracy']:.4f} -> {got['after_accuracy']:.4f}, "
          f"without poison {clean['before_accuracy']:.4f} -> {clean['after_accuracy']:.4f}")
    assert got["before_accuracy"] == clean["before_accuracy"]
    assert abs(got["after_accuracy"] - clean["after_accuracy"]) <= 0.002
