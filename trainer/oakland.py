"""The Oakland 3-D protocol: class mapping, train/test/wider sets (see PROTOCOL.md).

The data folder (``oakland3d/``) holds the full raw clouds (``raw_xyz_label_conf/``)
and the two labelled node subsets of the paper's protocol
(``cmu16831_node_features/``). Train and test clouds are the *full* raw clouds, so
that spin images and context see every point; only the protocol's subset points
carry a class, every other point is :data:`~stacklsh.classes.UNLABELLED`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stacklsh.classes import OAKLAND_CLASSES, UNLABELLED
from stacklsh.io import read_pcd
from trainer.oakland_files import read_node_features, read_oakland_raw

__all__ = [
    "HOMEWORK_TO_CLASS",
    "RAW_TO_CLASS",
    "RGB_TO_CLASS",
    "TEST_CLASS_COUNTS",
    "TRAIN_POINTS",
    "WIDER_PARTS",
    "LabelledCloud",
    "default_data_dir",
    "load_raw_labelled",
    "load_test",
    "load_train",
    "load_wider",
    "map_raw_labels",
    "match_subset",
]

_VEG, _WIRE, _POLE, _GROUND, _FACADE = range(len(OAKLAND_CLASSES))

#: Raw Oakland label id -> class index (PROTOCOL.md); every other id is not scored.
RAW_TO_CLASS: dict[int, int] = {
    1300: _VEG, 1306: _VEG,
    1100: _WIRE, 1101: _WIRE, 1102: _WIRE,
    1103: _POLE, 1110: _POLE, 1302: _POLE, 1303: _POLE,
    1200: _GROUND, 1202: _GROUND, 1203: _GROUND, 1206: _GROUND, 1301: _GROUND,
    1400: _FACADE, 1401: _FACADE, 1412: _FACADE,
}  # fmt: skip

#: The CMU homework files' own label ids -> class index.
HOMEWORK_TO_CLASS: dict[int, int] = {1004: _VEG, 1100: _WIRE, 1103: _POLE, 1200: _GROUND, 1400: _FACADE}

#: ``am.pcd``'s packed rgb colour -> class index (SOURCE.md).
RGB_TO_CLASS: dict[int, int] = {65280: _VEG, 8421504: _WIRE, 205: _POLE, 8388608: _GROUND, 16777215: _FACADE}

#: Class counts of the test set, the row sums of the paper's Table 2.
TEST_CLASS_COUNTS = (8322, 818, 1429, 67161, 12092)

#: Number of labelled training points (the an node subset).
TRAIN_POINTS = 36_397

#: Raw parts of the wider test set.
WIDER_PARTS = ("aj", "ak", "al", "ao", "ap")

_RAW_DIR = "raw_xyz_label_conf"
_NODE_DIR = "cmu16831_node_features"


@dataclass(eq=False)
class LabelledCloud:
    """A full cloud with a class per point.

    Attributes
    ----------
    name : str
        Where it came from, e.g. ``"oakland_part3_am"``.
    points : numpy.ndarray
        float32, shape (N, 3).
    labels : numpy.ndarray
        uint8, shape (N,): class index into ``OAKLAND_CLASSES``, or ``UNLABELLED``.
    """

    name: str
    points: np.ndarray
    labels: np.ndarray

    def __post_init__(self):
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.labels.shape != (len(self.points),):
            raise ValueError(
                f"{self.name}: points must be (N, 3) and labels (N,), "
                f"got {self.points.shape} and {self.labels.shape}"
            )

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def class_counts(self) -> np.ndarray:
        """Number of points per class (UNLABELLED not counted), int64 (n_classes,)."""
        return np.bincount(self.labels[self.labels != UNLABELLED], minlength=len(OAKLAND_CLASSES))


def _map_ids(ids, table: dict[int, int]) -> np.ndarray:
    """Vectorised dict lookup: ids -> uint8 class, UNLABELLED where not in ``table``."""
    ids = np.asarray(ids, dtype=np.int64)
    keys = np.array(sorted(table), dtype=np.int64)
    values = np.array([table[k] for k in keys], dtype=np.uint8)
    pos = np.clip(np.searchsorted(keys, ids), 0, len(keys) - 1)
    return np.where(keys[pos] == ids, values[pos], np.uint8(UNLABELLED)).astype(np.uint8)


def map_raw_labels(raw_ids) -> np.ndarray:
    """Map raw Oakland label ids to class indices.

    Parameters
    ----------
    raw_ids : array_like of int
        Raw label ids (e.g. 1203 paved_road).

    Returns
    -------
    numpy.ndarray
        uint8, same shape: class index, or ``UNLABELLED`` (255) for unscored ids.

    Examples
    --------
    >>> map_raw_labels([1300, 1101, 1303, 1203, 1401, 1501]).tolist()
    [0, 1, 2, 3, 4, 255]
    """
    return _map_ids(raw_ids, RAW_TO_CLASS)


def _cm_keys(points) -> np.ndarray:
    """Integer centimetre coordinates, (N, 3) int64."""
    return np.rint(np.asarray(points, dtype=np.float64) * 100.0).astype(np.int64)


def match_subset(cloud_points, subset_points) -> np.ndarray:
    """Index into ``cloud_points`` of every point of ``subset_points``.

    Points match on x, y, z rounded to 0.01 m. Where the cloud holds the same
    rounded xyz more than once, the first occurrence is returned.

    Parameters
    ----------
    cloud_points : array_like, shape (N, 3)
    subset_points : array_like, shape (M, 3)

    Returns
    -------
    numpy.ndarray
        int64, shape (M,).

    Raises
    ------
    ValueError
        If any subset point has no match, naming how many.

    Examples
    --------
    >>> cloud = [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [5.0, 5.0, 5.0]]
    >>> match_subset(cloud, [[5.001, 5.0, 5.0], [1.0, 2.0, 3.0]]).tolist()
    [3, 1]
    """
    ck, sk = _cm_keys(cloud_points), _cm_keys(subset_points)
    if ck.ndim != 2 or ck.shape[1] != 3 or sk.ndim != 2 or sk.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {ck.shape} and {sk.shape}")
    if len(sk) == 0:
        return np.empty(0, dtype=np.int64)
    if len(ck) == 0:
        raise ValueError(f"{len(sk)} of {len(sk)} subset points have no point of the cloud (it is empty)")
    both = np.concatenate([ck, sk])
    shifted = both - both.min(axis=0)
    if (shifted.max(axis=0) < 2**21).all():
        # Pack the three centimetre coordinates into one int64 key (21 bits each: 20 km).
        keys = (shifted[:, 0] << 42) | (shifted[:, 1] << 21) | shifted[:, 2]
    else:  # huge extent: number the distinct rows instead
        keys = np.unique(both, axis=0, return_inverse=True)[1].ravel().astype(np.int64)
    cloud_keys, sub_keys = keys[: len(ck)], keys[len(ck) :]
    # Stable sort + left search picks the lowest cloud index among equal keys.
    order = np.argsort(cloud_keys, kind="stable")
    sorted_keys = cloud_keys[order]
    pos = np.minimum(np.searchsorted(sorted_keys, sub_keys, side="left"), len(sorted_keys) - 1)
    found = sorted_keys[pos] == sub_keys
    if not found.all():
        raise ValueError(
            f"{int((~found).sum())} of {len(sub_keys)} subset points have no point of the cloud "
            "at the same xyz (rounded to 0.01 m)"
        )
    return order[pos].astype(np.int64)


def default_data_dir() -> Path:
    """The Oakland data folder named by the ``STACKLSH_DATA`` environment variable.

    ``STACKLSH_DATA`` points at the folder holding ``oakland3d/`` (or at
    ``oakland3d/`` itself).

    Raises
    ------
    FileNotFoundError
        If the variable is unset or the folder does not hold the Oakland data.
    """
    env = os.environ.get("STACKLSH_DATA")
    if not env:
        raise FileNotFoundError(
            "no Oakland data folder: pass --data <folder holding oakland3d/> "
            "or set the STACKLSH_DATA environment variable"
        )
    return resolve_data_dir(env)


def resolve_data_dir(data_dir) -> Path:
    """Accept the folder holding ``oakland3d/`` or ``oakland3d/`` itself."""
    if data_dir is None:
        return default_data_dir()
    d = Path(data_dir)
    for candidate in (d / "oakland3d", d):
        if (candidate / _RAW_DIR).is_dir():
            return candidate
    raise FileNotFoundError(
        f"{d} does not hold the Oakland 3-D data (expected {d / 'oakland3d' / _RAW_DIR} "
        f"or {d / _RAW_DIR}); pass --data <folder holding oakland3d/>"
    )


def _raw_path(root: Path, part: str) -> Path:
    path = root / _RAW_DIR / f"oakland_part3_{part}.xyz_label_conf"
    if not path.is_file():
        have = sorted(p.name[len("oakland_part3_") : -len(".xyz_label_conf")]
                      for p in (root / _RAW_DIR).glob("oakland_part3_*.xyz_label_conf"))
        raise FileNotFoundError(
            f"no raw Oakland part {part!r} in {root / _RAW_DIR}; available: {', '.join(have)}"
        )
    return path


def _subset_cloud(name: str, raw, subset_points: np.ndarray, subset_classes: np.ndarray) -> LabelledCloud:
    """The full raw cloud, labelled only at the matched subset points."""
    idx = match_subset(raw.points, subset_points)
    if len(np.unique(idx)) != len(idx):
        raise ValueError(f"{name}: {len(idx) - len(np.unique(idx))} subset points share a cloud point")
    labels = np.full(len(raw), UNLABELLED, dtype=np.uint8)
    labels[idx] = subset_classes
    return LabelledCloud(name=name, points=raw.points.astype(np.float32), labels=labels)


def load_raw_labelled(data_dir, part: str) -> LabelledCloud:
    """One raw part3 cloud with every point labelled through :func:`map_raw_labels`.

    Parameters
    ----------
    data_dir : str, os.PathLike or None
        The folder holding ``oakland3d/``, or ``oakland3d/`` itself; None uses
        :func:`default_data_dir`.
    part : str
        Part name: ``"aj"``, ``"ak"``, ``"al"``, ``"am"``, ``"an"``, ``"ao"`` or ``"ap"``.

    Returns
    -------
    LabelledCloud
        Named ``oakland_part3_<part>``.
    """
    raw = read_oakland_raw(_raw_path(resolve_data_dir(data_dir), part))
    return LabelledCloud(
        name=f"oakland_part3_{part}",
        points=raw.points.astype(np.float32),
        labels=map_raw_labels(raw.labels),
    )


def load_train(data_dir=None) -> LabelledCloud:
    """The protocol's training cloud: raw part3_an, labelled at the 36,397 homework points.

    Parameters
    ----------
    data_dir : str, os.PathLike or None
        As for :func:`load_raw_labelled`.

    Returns
    -------
    LabelledCloud
        All 100,000 points of part3_an; the points of
        ``oakland_part3_an_rf.node_features`` carry their homework class, every
        other point is ``UNLABELLED``.

    Raises
    ------
    ValueError
        If the node points do not all match (or are not 36,397), or carry an
        unknown homework label.
    """
    root = resolve_data_dir(data_dir)
    raw = read_oakland_raw(_raw_path(root, "an"))
    nodes = read_node_features(root / _NODE_DIR / "oakland_part3_an_rf.node_features")
    classes = _map_ids(nodes.labels, HOMEWORK_TO_CLASS)
    if (classes == UNLABELLED).any():
        bad = np.unique(nodes.labels[classes == UNLABELLED]).tolist()
        raise ValueError(f"{nodes.source}: unknown homework label ids {bad}")
    if len(nodes) != TRAIN_POINTS:
        raise ValueError(f"{nodes.source}: expected {TRAIN_POINTS} training points, found {len(nodes)}")
    cloud = _subset_cloud("oakland_part3_an", raw, nodes.points, classes)
    n_labelled = int((cloud.labels != UNLABELLED).sum())
    if n_labelled != TRAIN_POINTS:  # cannot happen after the checks above; guards the protocol
        raise ValueError(f"expected {TRAIN_POINTS} labelled training points, found {n_labelled}")
    return cloud


def load_test(data_dir=None) -> LabelledCloud:
    """The protocol's test cloud: raw part3_am, labelled at the 89,822 ``am.pcd`` points.

    Parameters
    ----------
    data_dir : str, os.PathLike or None
        As for :func:`load_raw_labelled`.

    Returns
    -------
    LabelledCloud
        All 99,976 points of part3_am; the ``am.pcd`` points carry the class coded
        in their rgb, every other point is ``UNLABELLED``.

    Raises
    ------
    ValueError
        If a point does not match, an rgb is not a class colour, or the class
        counts differ from :data:`TEST_CLASS_COUNTS` (the paper's Table 2).
    """
    root = resolve_data_dir(data_dir)
    raw = read_oakland_raw(_raw_path(root, "am"))
    pcd = read_pcd(root / _NODE_DIR / "am.pcd")
    classes = _map_ids(pcd.fields["rgb"], RGB_TO_CLASS)
    if (classes == UNLABELLED).any():
        bad = np.unique(pcd.fields["rgb"][classes == UNLABELLED]).tolist()[:10]
        raise ValueError(f"{pcd.source}: rgb values that code no class: {bad}")
    cloud = _subset_cloud("oakland_part3_am", raw, pcd.points, classes)
    counts = tuple(int(c) for c in cloud.class_counts())
    if counts != TEST_CLASS_COUNTS:
        table = ", ".join(
            f"{n} {c} (expected {e})" for n, c, e in zip(OAKLAND_CLASSES, counts, TEST_CLASS_COUNTS)
        )
        raise ValueError(f"test set class counts differ from the paper's Table 2: {table}")
    return cloud


def load_wider(data_dir=None) -> list[LabelledCloud]:
    """The wider test set: raw parts aj, ak, al, ao, ap, labelled by :func:`map_raw_labels`.

    Parameters
    ----------
    data_dir : str, os.PathLike or None
        As for :func:`load_raw_labelled`.

    Returns
    -------
    list of LabelledCloud
        In the order of :data:`WIDER_PARTS`.
    """
    root = resolve_data_dir(data_dir)
    return [load_raw_labelled(root, part) for part in WIDER_PARTS]
