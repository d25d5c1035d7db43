"""A real fleet on loopback for the bus tests (see fleet_helpers)."""

import pytest
from fleet_helpers import running_fleet


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    with running_fleet(tmp, "test", hashers=2, env={"STACKLSH_GATEWAY_MAX_BODY_BYTES": str(8 << 20)}) as f:
        yield f
