"""The gateway tests' bus: a real Zenoh router on loopback, one per test module."""

import pytest
import zenoh

from trainer.localfleet import free_port
from worker.bus import zenoh_config


@pytest.fixture(scope="module")
def bus():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(mode="router", listen=[endpoint])):
        yield endpoint
