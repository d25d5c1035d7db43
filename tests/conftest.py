"""Shared test setup: the repository on sys.path, the Oakland data folder, the LAS sample tile, small models."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# The project is not installed into the venv; make `import stacklsh` / `import trainer`
# work however pytest is started (its prepend import mode only adds the test folders).
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


def find_oakland_dir() -> Path | None:
    """The oakland3d folder from STACKLSH_DATA or ``<repo>/../shared/data``, or None."""
    base = Path(os.environ.get("STACKLSH_DATA", REPO_ROOT.parent / "shared" / "data"))
    for candidate in (base / "oakland3d", base):
        if (candidate / "raw_xyz_label_conf").is_dir():
            return candidate
    return None


@pytest.fixture(scope="session")
def oakland_dir() -> Path:
    """Path to the oakland3d folder; skips the test when the data is missing."""
    found = find_oakland_dir()
    if found is None:
        pytest.skip("Oakland 3-D data not found (set STACKLSH_DATA to the folder holding oakland3d/)")
    return found


@pytest.fixture(scope="session")
def kitti_sample() -> Path:
    """The semantickitti-sample folder from STACKLSH_DATA or ``<repo>/../shared/data``; skips when missing."""
    path = Path(os.environ.get("STACKLSH_DATA", REPO_ROOT.parent / "shared" / "data")) / "semantickitti-sample"
    if not (path / "semantic-kitti.yaml").is_file():
        pytest.skip(f"SemanticKITTI sample not found at {path} (set STACKLSH_DATA)")
    return path


@pytest.fixture(scope="session")
def sample_las() -> Path:
    """The laspy ASPRS sample tile from STACKLSH_DATA or ``<repo>/../shared/data``; skips when missing."""
    base = Path(os.environ.get("STACKLSH_DATA", REPO_ROOT.parent / "shared" / "data"))
    path = base / "laspy-asprs-sample" / "file_with_both_wkt_and_geotiff_vlrs.las"
    if not path.is_file():
        pytest.skip(f"LAS sample not found at {path} (set STACKLSH_DATA)")
    return path


def _asprs_street(n_points: int, seed: int, *, unclassified_every: int = 10):
    """A synthetic street (float64 points) and ASPRS codes for it, seven classes: ground 2;
    vegetation split by height into low 3, medium 4 and high 5 (thirds of its points); building
    6; wire 14; pole 64 (user definable); and every ``unclassified_every``-th point 1."""
    import numpy as np

    from stacklsh.synthetic import street_scene

    points, labels = street_scene(n_points, seed=seed)
    codes = np.array([5, 14, 64, 2, 6])[labels]
    vegetation = np.flatnonzero(labels == 0)
    z = points[vegetation, 2]
    low, high = np.quantile(z, [1 / 3, 2 / 3])
    codes[vegetation[z < low]] = 3
    codes[vegetation[(z >= low) & (z < high)]] = 4
    if unclassified_every:
        codes[::unclassified_every] = 1
    return points.astype(np.float64), codes


@pytest.fixture(scope="session")
def asprs_street():
    """``asprs_street(n_points, seed)``: a synthetic street and ASPRS codes of seven classes."""
    return _asprs_street


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A small model fitted on a synthetic street, saved; (model, path)."""
    from stacklsh import StackedLSHClassifier, save_model
    from stacklsh.synthetic import street_scene

    model = StackedLSHClassifier(bits=3, folds=2, features="paper").fit(*street_scene(5000, seed=1))
    path = tmp_path_factory.mktemp("model") / "tiny.slh"
    save_model(model, path)
    return model, path


@pytest.fixture(scope="session")
def tiled_model():
    """Stacked LSH-4 SVM of the compact features, fitted on a synthetic street (labelling in tiles)."""
    from stacklsh.configs import model_for
    from stacklsh.synthetic import street_scene

    points, labels = street_scene(20_000, seed=1)
    return model_for("stacked-lsh-svm", 4, "compact", folds=3).fit(points, labels)


@pytest.fixture(scope="session")
def utm_scene():
    """Another synthetic street on a LAS file's 1 cm grid, as a survey in UTM: many points sit on voxel borders."""
    import numpy as np

    from stacklsh.synthetic import street_scene

    points, _ = street_scene(20_000, seed=2)
    return np.round(points * 100.0) / 100.0 + np.array([512_000.0, 4_400_000.0, 200.0])
