"""Input checks of the estimator: a cloud and its labels (:func:`check_cloud`), and its
parameters, one kind of value a function (ints, ints or "auto", options, positive floats,
counts). Each raises TypeError for a wrong type and ValueError for a wrong value, with the
reason; none imports scikit-learn unless a column of labels has to be warned of (training).
"""

from __future__ import annotations

import math
import sys
import warnings
from numbers import Integral, Real

import numpy as np

from stacklsh.classes import UNLABELLED
from stacklsh.featureset import MAX_SCALE, MIN_SCALE, is_scale
from stacklsh.hashing import AUTO


def is_sparse(a) -> bool:
    """Whether ``a`` is a SciPy sparse array, without importing SciPy (60 ms): no one made
    one where scipy.sparse was never imported."""
    sparse = sys.modules.get("scipy.sparse")
    return sparse is not None and sparse.issparse(a)


#: ``labels`` left out of :func:`check_cloud`: a cloud alone
_NO_LABELS = object()


def check_cloud(points, labels=_NO_LABELS):
    """Validate a cloud (float N x 3, finite) and its labels (N class indices, 255 = none).

    Without ``labels`` it checks the cloud alone; ``labels=None`` is refused. Integral float
    labels are taken as indices, a column of labels (N x 1) with a warning.

    Returns ``(points, labels)``: float64 points, int64 labels (None without ``labels``).

    Examples
    --------
    >>> points, labels = check_cloud([[0, 0, 0], [1, 2, 3]], [1.0, 255])
    >>> points.dtype, labels.tolist()
    (dtype('float64'), [1, 255])
    >>> check_cloud([[0, 0, float("nan")]])
    Traceback (most recent call last):
    ...
    ValueError: points hold 1 non-finite rows (NaN or inf)
    """
    if is_sparse(points):
        raise ValueError("sparse input is not supported: points must be a dense (n, 3) array")
    points = np.asarray(points)
    if np.iscomplexobj(points):
        raise ValueError("Complex data not supported: points must be real x, y, z")
    if not np.issubdtype(points.dtype, np.number):
        raise ValueError(f"points must be numeric, got dtype {points.dtype}")
    if labels is not _NO_LABELS:
        labels = _check_labels(labels)
    if points.ndim == 1:
        raise ValueError(f"points must have shape (n, 3), got a 1-d array of shape {points.shape}; Reshape your data: points.reshape(1, -1) if it is one point")
    if points.ndim != 2 or points.shape[1] != 3:
        detail = f"{points.shape[0]} sample(s) of {points.shape[1]} feature(s) (shape={points.shape})" if points.ndim == 2 else f"shape {points.shape}"
        minimum = " while a minimum of 3 is required" if points.ndim == 2 and points.shape[1] < 3 else ""
        raise ValueError(f"points must have shape (n, 3) (x, y, z), got {detail}{minimum}.")
    points = points.astype(np.float64, copy=False)
    if len(points) == 0:
        raise ValueError("the cloud is empty")
    if not np.isfinite(points).all():
        raise ValueError(f"points hold {int((~np.isfinite(points)).any(axis=1).sum())} non-finite rows (NaN or inf)")
    if labels is _NO_LABELS:
        return points, None
    if labels.shape != (len(points),):
        raise ValueError(f"labels must have shape ({len(points)},), got {labels.shape}")
    return points, labels


def _check_labels(labels):
    """Labels as int64 class indices in [0, 255]; ValueError, with the reason, if they are not."""
    if labels is None:
        raise ValueError("StackedLSHClassifier requires y to be passed, but the target y is None (labels: one class index per point)")
    if is_sparse(labels):
        raise ValueError("sparse labels are not supported: labels must be a dense array")
    labels = np.asarray(labels)
    if np.iscomplexobj(labels):
        raise ValueError("Complex data not supported: labels must be integer class indices")
    if labels.ndim == 2 and labels.shape[1] == 1:
        from sklearn.exceptions import DataConversionWarning  # training: scikit-learn is loaded anyway

        warnings.warn(
            "A column-vector y was passed when a 1d array was expected: labels of shape (n, 1) taken as (n,)",
            DataConversionWarning, stacklevel=5,
        )
        labels = labels[:, 0]
    if labels.ndim != 1:
        raise ValueError(f"labels must be a 1d array of class indices, got shape {labels.shape}")
    if labels.size and np.issubdtype(labels.dtype, np.floating):
        if not np.isfinite(labels).all():
            raise ValueError("labels hold NaN or inf: labels must be integer class indices in [0, 255]")
        if (labels != np.round(labels)).any():
            raise ValueError("Unknown label type: continuous; labels must be integer class indices in [0, 255] (255: geometry only)")
    elif labels.size and not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"Unknown label type: dtype {labels.dtype}; labels must be integer class indices in [0, 255] (255: geometry only)")
    if labels.size and (labels.min() < 0 or labels.max() > UNLABELLED):
        raise ValueError("labels must be integer class indices in [0, 255] (255: geometry only)")
    return labels.astype(np.int64)


# -- parameters -------------------------------------------------------------------------------
def check_int(model, name: str, low: int, high: int | None = None) -> None:
    """Parameter ``name`` of ``model`` is an int (not a bool) in [low, high] (>= low without ``high``)."""
    value = getattr(model, name)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if value < low or (high is not None and value > high):
        span = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ValueError(f"{name} must be {span}, got {value!r}")


def check_int_or_auto(model, name: str, low: int, high: int) -> None:
    """Parameter ``name`` of ``model`` is an int in [low, high] or exactly
    :data:`~stacklsh.hashing.AUTO` (chosen by information gain)."""
    value = getattr(model, name)
    if isinstance(value, str):
        if value != AUTO:
            raise ValueError(f"{name} must be an int in [{low}, {high}] or exactly {AUTO!r} (chosen by information gain), got {value!r}")
        return
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an int in [{low}, {high}] or {AUTO!r}, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value!r}; or {AUTO!r}, chosen by information gain")


def check_scale(model, name: str) -> None:
    """Parameter ``name`` of ``model`` is a power of two in [1, 16]
    (:func:`~stacklsh.featureset.is_scale`) or exactly :data:`~stacklsh.hashing.AUTO` (from
    the point spacing)."""
    value = getattr(model, name)
    if isinstance(value, str):
        if value != AUTO:
            raise ValueError(f"{name} must be a power of two or exactly {AUTO!r} (from the training clouds' point spacing), got {value!r}")
        return
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a float (a power of two) or {AUTO!r}, got {value!r}")
    if not is_scale(value):
        raise ValueError(f"{name} must be a power of two in [{MIN_SCALE:g}, {MAX_SCALE:g}] (every grid on the lattice), got {value!r}; or {AUTO!r}, from the point spacing")


def check_option(model, name: str, options) -> None:
    """Parameter ``name`` of ``model`` is one of ``options`` (None, or strings compared by value)."""
    value = getattr(model, name)
    if not any(value is o or (isinstance(value, str) and value == o) for o in options):
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")


def check_share(model, name: str, high: float = 10.0) -> None:
    """Parameter ``name`` of ``model`` is a real number in [0, high]: a share of a batch."""
    value = getattr(model, name)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a float, got {value!r}")
    if not (math.isfinite(value) and 0 <= value <= high):
        raise ValueError(f"{name} must be a number in [0, {high:g}], got {value!r}")


def check_positive(name: str, value) -> None:
    """``value`` (named ``name`` in the message) is a real number, finite and > 0."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a float, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def check_count(name: str, value, *, or_none: bool = False) -> None:
    """ValueError unless ``value`` is an int >= 1 (or, with ``or_none``, None): an argument of
    a fit, not a parameter, so a wrong type is a wrong value too.

    Examples
    --------
    >>> check_count("max_points", None, or_none=True)
    >>> check_count("encoding_points", 0)
    Traceback (most recent call last):
    ...
    ValueError: encoding_points must be an int >= 1, got 0
    """
    if value is None and or_none:
        return
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, Integral) or value < 1:
        raise ValueError(f"{name} must be an int >= 1{' or None' if or_none else ''}, got {value!r}")
