"""The gateway tests' bus (a real Zenoh router on loopback, one per test module) and a real
model (helpers to put it on the bus and to serve a gateway: gateway_helpers)."""

import pytest

from worker.bus import open_router
from worker.localfleet import free_port


@pytest.fixture(scope="module")
def bus():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router([endpoint]):
        yield endpoint


@pytest.fixture(scope="session")
def street_model():
    """A stacked model of the paper's features fitted on a synthetic street: it really labels."""
    from stacklsh.model import StackedLSHClassifier
    from stacklsh.synthetic import street_scene

    return StackedLSHClassifier(bits=4, folds=3, features="paper").fit(*street_scene(3000, seed=1))
