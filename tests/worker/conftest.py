"""A real fleet on loopback for the bus tests (worker.localfleet)."""

from types import SimpleNamespace

import pytest

from worker.localfleet import running_fleet


@pytest.fixture(scope="session")
def street_rows():
    """An encoding (paper features, b = 4, 5 classes) of a small synthetic street, its labels and its training rows."""
    from stacklsh import parts
    from stacklsh.model import StackedLSHClassifier
    from stacklsh.synthetic import street_scene

    params = StackedLSHClassifier(bits=4, folds=3, features="paper").get_params()
    points, labels = street_scene(3000, seed=21)
    F = parts.estimator_for(params).compute_features(points)[0]
    enc = parts.new_encoding(params, F, 5)
    return enc, labels, parts.model_from_encoding(enc).training_rows(points, labels, point_features=F)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    with running_fleet(tmp, "test", hashers=2, shards=2, env={"STACKLSH_GATEWAY_MAX_BODY_BYTES": str(8 << 20)}) as f:
        yield f


class FakeSession:
    """What a worker's handlers ask of its Zenoh session, without a bus: its puts are kept in
    ``puts`` (key, payload), and a get is answered with the payloads of ``replies``."""

    def __init__(self):
        self.puts, self.replies = [], []

    def put(self, key, payload, congestion_control=None):
        self.puts.append((key, payload))

    def get(self, key, timeout=None):
        return [SimpleNamespace(ok=SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda p=p: p))) for p in self.replies]


@pytest.fixture
def session():
    """A :class:`FakeSession`."""
    return FakeSession()
