"""The encoding as a value (stacklsh.encoding): its id and document the same as every
encoding's before it had a type, the round trip through the bus's form, and the refusal of
documents that are not encodings."""

import dataclasses
import hashlib

import numpy as np
import pytest

from stacklsh.encoding import Encoding, encoding_id
from stacklsh.featureset import FEATURE_REVISIONS
from stacklsh.parts import pack_part, unpack_part
from stacklsh.snapshot import SnapshotError
from stacklsh.stacked import StackedLSH

#: a small encoding, its id and the sha256 of its packed document, as the code before
#: :class:`Encoding` (a plain map, digested by ``stacklsh.online.encoding_id``) gave them
LEGACY_ID = 53203257132191471
LEGACY_SHA256 = "a36993a8d96a66fb775583b5469406b61520d4b3fc266a7e15dab32a71d49a34"


def small(**changes) -> Encoding:
    fields = {
        "params": {"bits": 2, "hamming_radius": 1, "features": "paper", "context_radii": (0.5, 1.0)}, "n_classes": 3,
        "n_point_features": 4, "feature_revision": 1, "feature_mean": np.arange(4, dtype=np.float64),
        "feature_scale": np.full(4, 0.5, np.float32), "hyperplanes": np.arange(8, dtype=np.float32).reshape(2, 4) - 3.5,
        "masks": np.array([0, 1, 2], np.int64),
    }
    return Encoding(**{**fields, **changes})


def valid_doc(**changes) -> dict:
    """The document of :func:`small` at the current feature revision, packed and unpacked."""
    doc = unpack_part(pack_part(small(feature_revision=FEATURE_REVISIONS["paper"]).to_doc()))
    doc.update(changes)
    return doc


def test_the_id_and_the_document_are_those_of_the_plain_map_before():
    enc = small()
    assert enc.id == LEGACY_ID
    doc = enc.to_doc()
    assert list(doc) == [
        "part", "version", "params", "n_classes", "n_point_features", "feature_revision",
        "feature_mean", "feature_scale", "hyperplanes", "masks", "id",
    ]
    assert hashlib.sha256(pack_part(doc)).hexdigest() == LEGACY_SHA256
    # tuples are kept as their document holds them, lists: one id for both
    assert small(params={**enc.params, "context_radii": [0.5, 1.0]}).id == LEGACY_ID
    assert encoding_id(doc["params"], *(doc[k] for k in ("feature_mean", "feature_scale", "hyperplanes", "masks"))) == LEGACY_ID


def test_the_id_follows_every_part_of_the_content():
    base = small()
    assert small(params={**base.params, "bits": 3}).id != base.id
    assert small(feature_mean=base.feature_mean + 1).id != base.id
    assert small(masks=np.array([0, 1], np.int64)).id != base.id
    assert small(n_classes=4).id == base.id  # not digested: the learners' shapes say it


def test_a_round_trip_through_the_bus_gives_the_same_encoding():
    enc = small(feature_revision=FEATURE_REVISIONS["paper"])
    back = Encoding.from_doc(unpack_part(pack_part(enc.to_doc())))
    assert back == enc and hash(back) == hash(enc) and back.id == enc.id
    assert pack_part(back.to_doc()) == pack_part(enc.to_doc())
    assert back != small(feature_revision=FEATURE_REVISIONS["paper"], version=2)


def test_a_models_encoding_goes_and_comes_back_whole():
    model = StackedLSH(bits=3, features="paper", folds=2)
    model.classes_ = np.arange(4)
    enc = model.init_encoding(np.random.default_rng(0).normal(size=(50, 256)).astype(np.float32)).encoding()
    assert (enc.n_classes, enc.n_point_features, enc.hyperplanes.shape) == (4, 256, (3, 256))
    assert enc.params["context_radii"] == list(model.context_radii)
    back = Encoding.from_doc(unpack_part(pack_part(enc.to_doc())))
    assert back == enc
    again = StackedLSH.from_encoding(back)
    assert again.encoding() == enc
    assert again.hyperplanes_.flags.writeable  # the model's own arrays, for the kernels


def test_an_encoding_cannot_be_changed():
    params = {"bits": 2, "hamming_radius": 1, "features": "paper", "context_radii": [0.5, 1.0]}
    mean = np.arange(4, dtype=np.float64)
    enc = small(params=params, feature_mean=mean)
    with pytest.raises(dataclasses.FrozenInstanceError):
        enc.n_classes = 4
    with pytest.raises(ValueError, match="read-only"):
        enc.hyperplanes[0, 0] = 1.0
    params["context_radii"].append(2.0)
    mean[0] = 7.0
    assert enc.params["context_radii"] == [0.5, 1.0] and enc.feature_mean[0] == 0.0 and enc.id == LEGACY_ID
    doc = enc.to_doc()
    doc["params"]["context_radii"].append(2.0)
    assert enc.params["context_radii"] == [0.5, 1.0]


@pytest.mark.parametrize(
    "changes, match, reason",
    [
        ({"part": "shard"}, "not an encoding part", "malformed"),
        ({"params": [1, 2]}, "'params' must be dict", "malformed"),
        ({"params": {"bits": 2, "features": ["paper"]}}, "feature set", "malformed"),
        ({"params": {"bits": 17, "features": "paper"}}, "bits 0..16", "malformed"),
        ({"params": {"bits": True, "features": "paper"}}, "bits 0..16", "malformed"),
        ({"params": {"bits": 2, "hamming_radius": 3, "features": "paper"}}, "hamming_radius 0..2", "malformed"),
        ({"params": {"bits": 2, "features": "paper"}}, "hamming_radius 0..2", "malformed"),
        ({"feature_revision": 7}, "revision 7 of the 'paper' features", "malformed"),
        ({"n_point_features": 4.0}, "'n_point_features' must be int", "malformed"),
        ({"n_classes": True}, "'n_classes' must be int", "malformed"),
        ({"id": "12"}, "'id' must be int", "malformed"),
        ({"version": None}, "'version' must be int", "malformed"),
        ({"feature_mean": np.zeros(3)}, "'feature_mean' must be an array of shape", "malformed"),
        ({"feature_scale": [0.5] * 4}, "'feature_scale' must be an array", "malformed"),
        ({"hyperplanes": np.zeros((3, 4), np.float32)}, "'hyperplanes' must be an array of shape", "malformed"),
        ({"masks": 0}, "'masks' must be an array", "malformed"),
        ({"n_classes": 1}, "n_classes must be 2..255", "malformed"),
        ({"n_classes": 256}, "n_classes must be 2..255", "malformed"),
        ({"feature_mean": np.array([0.0, np.nan, 2.0, 3.0])}, "NaN or infinite", "nan"),
        ({"hyperplanes": np.full((2, 4), np.inf, np.float32)}, "NaN or infinite", "nan"),
        ({"feature_scale": np.array([0.5, 0.0, 0.5, 0.5], np.float32)}, "feature_scale must be positive", "malformed"),
        ({"feature_mean": np.arange(4, dtype=np.float32)}, "'feature_mean' must be float64", "malformed"),
        ({"masks": np.array([0, 1, 2], np.int32)}, "'masks' must be int64", "malformed"),
        ({"masks": np.array([0, 1, 3], np.int64)}, "masks must be the Hamming ball of radius 1 in 2 bits", "malformed"),
        ({"masks": np.array([0, 1], np.int64)}, "masks must be the Hamming ball", "malformed"),
        ({"feature_mean": np.arange(1, 5, dtype=np.float64)}, "id does not match", "malformed"),
        ({"id": LEGACY_ID + 1}, "id does not match", "malformed"),
    ],
)
def test_from_doc_refuses_what_is_not_an_encoding(changes, match, reason):
    assert Encoding.from_doc(valid_doc()).id == LEGACY_ID  # the document before the change is taken
    with pytest.raises(SnapshotError, match=match) as refused:
        Encoding.from_doc(valid_doc(**changes))
    assert refused.value.reason == reason


@pytest.mark.parametrize("key", ["params", "n_point_features", "n_classes", "id", "version", "feature_mean", "feature_scale", "hyperplanes", "masks"])
def test_from_doc_names_a_missing_field(key):
    doc = valid_doc()
    del doc[key]
    with pytest.raises(SnapshotError, match=f"missing {key!r}"):
        Encoding.from_doc(doc)


def test_an_encoding_before_feature_revisions_is_read_as_revision_1():
    doc = valid_doc()
    del doc["feature_revision"]
    with pytest.raises(SnapshotError, match="revision 1 of the 'paper' features"):
        Encoding.from_doc(doc)
