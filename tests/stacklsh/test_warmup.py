"""stacklsh.warmup: the kernels a fleet runs, compiled (or loaded) ahead by the warm-up."""

import json
import subprocess
import sys

import pytest

from stacklsh.warmup import warm_kernels

# a fresh interpreter: the warm-up of the fleet's feature set, then a scan labelled and a
# labelled cloud learned as a fleet's processes do; every kernel signature of the package
# that the fleet's paths needed and the warm-up had not made ready is printed
FLEET_PATHS = """
import json, sys
from dataclasses import replace
import numba
from stacklsh.configs import FLEET
from stacklsh.synthetic import street_scene
from stacklsh.warmup import warm_kernels

def ready():
    return {(name, attr, str(sig)) for name, module in list(sys.modules.items()) if name.startswith("stacklsh")
            for attr, value in vars(module).items() if isinstance(value, numba.core.registry.CPUDispatcher)
            for sig in value.signatures}

warm_kernels(FLEET.features)
before = ready()
points, labels = street_scene(4000, seed=7)
model = replace(FLEET, bits=3).estimator().fit(points, labels)  # stacklsh train
model.decision_function(points)                                 # a hasher's scan, the gateway's request
F = model.compute_features(points)[0]                           # a hasher's labelled cloud
rows = model.training_rows(points, labels, point_features=F)
model.context_rows(points, rows)
model.partial_fit(points, labels)                               # the learners
print(json.dumps(sorted(map(list, ready() - before))))
"""


def test_the_warm_up_readies_every_kernel_a_fleet_runs():
    out = subprocess.run([sys.executable, "-c", FLEET_PATHS], capture_output=True, text=True, check=True, timeout=600).stdout
    assert json.loads(out.splitlines()[-1]) == []


def test_an_unknown_feature_set_is_refused():
    with pytest.raises(ValueError, match="unknown feature set"):
        warm_kernels("spin-only")
