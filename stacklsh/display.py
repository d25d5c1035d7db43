"""What a picture of a labelled cloud needs: a colour for each class, and the cloud thinned to
as many points as a picture can show. Pictures only: the cloud that is labelled is never thinned.

The gateway's viewer (``GET /``) and the top-down plots of ``stacklsh eval --plots`` colour
classes the same way.
"""

from __future__ import annotations

import numpy as np

#: the colour of a class by its name (Oakland's classes and ASPRS's), RGB hex
NAMED_COLOURS = {
    "vegetation": "#2ca02c", "high vegetation": "#2ca02c", "medium vegetation": "#7ccd3c", "low vegetation": "#b8e986",
    "wire": "#ffd400", "wire - conductor (phase)": "#ffd400", "wire - guard (shield)": "#ff9f1c",
    "pole": "#e6194b", "transmission tower": "#e6194b",
    "ground": "#a0703c", "road surface": "#6b4b2a",
    "facade": "#3c8ce6", "building": "#3c8ce6",
    "water": "#00c8c8", "bridge deck": "#9a6bd6", "rail": "#f032e6", "low point (noise)": "#ff7f7f",
}
#: the colours of the other classes, in turn (none of them a named class's)
PALETTE = ("#f58231", "#911eb4", "#46f0f0", "#bcf60c", "#fabebe", "#008080", "#e6beff", "#9a6324", "#fffac8",
           "#800000", "#aaffc3", "#808000", "#ffd8b1", "#000075", "#ff4fa0", "#5fd35f")
#: the colour of a point without a class (label 255)
UNLABELLED_COLOUR = "#8c8c8c"


def class_colours(names) -> list[str]:
    """A distinct RGB hex colour for each class name: its own colour when it has one
    (:data:`NAMED_COLOURS`, case and spacing ignored), else the next of :data:`PALETTE`
    not taken (cycling when the palette runs out).

    >>> class_colours(["vegetation", "wire", "pole", "ground", "facade"])
    ['#2ca02c', '#ffd400', '#e6194b', '#a0703c', '#3c8ce6']
    >>> class_colours(["Ground", "code 64", "building", "code 65"])
    ['#a0703c', '#f58231', '#3c8ce6', '#911eb4']
    """
    named = [NAMED_COLOURS.get(" ".join(str(n).lower().split())) for n in names]
    taken = {c for c in named if c is not None}
    spare = iter([c for c in PALETTE if c not in taken] or PALETTE)
    out = []
    for colour in named:
        if colour is None or colour in out:  # two classes of one colour (building and facade): the second gets its own
            colour = next(spare, None) or PALETTE[len(out) % len(PALETTE)]
        out.append(colour)
    return out


def rgb_bytes(colours) -> np.ndarray:
    """``(n, 3)`` uint8 RGB of hex colours.

    >>> rgb_bytes(["#2ca02c", "#FFD400"]).tolist()
    [[44, 160, 44], [255, 212, 0]]
    """
    return np.array([[int(c[i:i + 2], 16) for i in (1, 3, 5)] for c in colours], np.uint8).reshape(-1, 3)


def thinned(n: int, most: int, seed: int = 0) -> np.ndarray | None:
    """The indices (ascending) of ``most`` of ``n`` points drawn evenly at random (seeded: the
    same every time), each class keeping its share; None when all ``n`` fit.

    >>> thinned(10, 20) is None
    True
    >>> idx = thinned(1_000_000, 1000)
    >>> len(idx), bool((np.diff(idx) > 0).all()), bool((idx == thinned(1_000_000, 1000)).all())
    (1000, True, True)
    """
    if most < 1:
        raise ValueError(f"most must be at least 1, got {most}")
    if n <= most:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, most, replace=False))
