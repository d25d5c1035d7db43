"""The README's Python snippet runs as written, on a labelled LAS tile."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def snippet(after: str) -> str:
    """The first ```python block of the README after the heading ``after``."""
    text = README.read_text(encoding="utf-8")
    return re.search(r"```python\n(.*?)```", text[text.index(after):], re.S).group(1)


def test_the_snippet_of_your_own_files_labels_a_tile(sample_las, tmp_path, monkeypatch):
    import laspy

    las = laspy.read(sample_las)
    las.write(tmp_path / "tile.laz")  # LAZ, as the snippet names its files
    las.write(tmp_path / "new.laz")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(snippet("## Your own files"), scope)  # noqa: S102 - the README's own code
    codes, labels = scope["codes"], scope["labels"]
    assert labels.dtype == np.uint8 and len(labels) == len(las.points)
    truth = np.asarray(las.classification)
    labelled = ~np.isin(truth, [0, 1])
    assert set(np.unique(codes)) <= set(np.unique(truth[labelled]))
    assert (codes[labelled] == truth[labelled]).mean() > 0.8  # the tile it learned from
