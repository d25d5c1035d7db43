"""The feature sets' configuration: named sets, revisions, names, bounds, cells and reach."""

import subprocess
import sys

import numpy as np
import pytest

from stacklsh.featureset import (
    FEATURE_REVISIONS,
    FEATURE_SETS,
    FeatureConfig,
    check_revision,
    feature_bounds,
    feature_cells,
    feature_names,
    feature_reach,
    locality_cell,
)


def test_the_configuration_imports_no_numba():
    # the command's parser, snapshots and the gateway read the sets without loading the JIT (a fresh process)
    script = "import sys; import stacklsh.featureset; print('numba' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "False", "importing stacklsh.featureset imported numba"


def test_the_compact_sets_columns_are_the_extended_sets_after_its_first_image():
    assert feature_names(FeatureConfig.compact()) == feature_names(FeatureConfig.extended())[256:]
    with pytest.raises(ValueError, match="expected one of paper, paper-z, compact, extended"):
        FeatureConfig.named("fast")


def test_only_paper_z_spins_about_z():
    assert FeatureConfig.named("paper-z").spins[0].vertical_axis and not FeatureConfig.named("paper").spins[0].vertical_axis


def test_every_named_set_has_a_revision_and_names_and_bounds_for_each_feature():
    assert set(FEATURE_REVISIONS) == set(FEATURE_SETS)
    widths = {name: len(feature_names(FeatureConfig.named(name))) for name in FEATURE_SETS}
    assert widths == {"paper": 256, "paper-z": 256, "compact": 124, "extended": 380}
    for name in FEATURE_SETS:
        low, high = feature_bounds(FeatureConfig.named(name))
        assert len(low) == len(high) == widths[name] and (low < high).all()
    # columns are bounded by nothing but the cloud
    low, high = feature_bounds(FeatureConfig(spins=(), column_cells=(0.5,)))
    assert np.array_equal(high, [np.inf, np.inf]) and np.allclose(low, -1e-3)


def test_a_model_of_another_revision_is_refused():
    check_revision("compact", FEATURE_REVISIONS["compact"])
    with pytest.raises(ValueError, match="revision 2 of the 'compact' features.*retrain"):
        check_revision("compact", 2)
    with pytest.raises(ValueError, match="unknown feature set 'fast'"):
        check_revision("fast", 1)


def test_the_cells_and_reach_of_the_named_sets():
    # the 0.5 m image's grid of radius / 2, the 1 m image's and its 40 cm downsampling, the eigen scales' 2 s / 3
    assert feature_cells(FeatureConfig.paper()) == [0.25] and locality_cell(FeatureConfig.paper()) == 0.25
    assert feature_cells(FeatureConfig.compact()) == pytest.approx([0.5, 0.4] + [2 * s / 3 for s in (0.25, 0.5, 1.0, 2.0, 4.0)])
    assert locality_cell(FeatureConfig(spins=())) is None
    # the spin support, and the 4 m scale's 8/3 m blocks
    assert feature_reach(FeatureConfig.paper()) == 0.5
    assert feature_reach(FeatureConfig.compact()) == feature_reach(FeatureConfig.extended()) == pytest.approx(16 / 3 * np.sqrt(2))
