"""stacklsh.warmup: the kernels compiled ahead, into a cache that later processes load."""

import json
import os
import subprocess
import sys

import pytest

from stacklsh.warmup import warm_kernels

# a fresh interpreter: label a scan and learn a labelled cloud as a fleet's processes do, then
# report every kernel of the package that had to be compiled (a miss of numba's cache)
FLEET_PATHS = """
import json, sys
from dataclasses import replace
import numba
from stacklsh.configs import FLEET
from stacklsh.synthetic import street_scene
points, labels = street_scene(4000, seed=7)
model = replace(FLEET, bits=3).estimator().fit(points, labels)  # stacklsh train
model.decision_function(points)                               # a hasher's scan, the gateway's request
F = model.compute_features(points)[0]                         # a hasher's labelled cloud
rows = model.training_rows(points, labels, point_features=F)
model.context_rows(points, rows)
model.partial_fit(points, labels)                             # the learners
misses = sorted(
    f"{name}.{attr}" for name, module in sys.modules.items() if name.startswith("stacklsh")
    for attr, value in vars(module).items()
    if isinstance(value, numba.core.registry.CPUDispatcher) and value.stats.cache_misses
)
print(json.dumps(misses))
"""


def run(code_or_args, cache_dir, *, module=False):
    argv = [sys.executable, "-m", *code_or_args] if module else [sys.executable, "-c", code_or_args]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    return subprocess.run(argv, env=env, capture_output=True, text=True, check=True, timeout=600).stdout


def test_after_warm_a_fleets_paths_compile_nothing(tmp_path):
    out = run(["cli.main", "warm", "--features", "compact"], tmp_path / "warm", module=True)
    assert "compact:" in out and "kernels ready" in out
    assert json.loads(run(FLEET_PATHS, tmp_path / "warm").splitlines()[-1]) == []


def test_an_unknown_feature_set_is_refused():
    with pytest.raises(ValueError, match="unknown feature set"):
        warm_kernels("spin-only")
