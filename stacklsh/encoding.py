"""The encoding of a model: what turns a cloud's features into codes (:class:`Encoding`).

A model's parameters, class count, feature width and revision, feature scaling, hyperplanes
and Hamming ball, with ``id``, a digest of them (:func:`encoding_id`): every learner built on
an encoding (:mod:`stacklsh.online`) is tagged with that id, and a fleet never changes its
encoding once it has one (codes must not move) but for its class table: an encoding after a
class change (:meth:`Encoding.with_class_change`) has the same arrays and one class more (or
one retired, or renamed), records the change in ``class_changes``, and the learners of the one
before go on on it (:meth:`Encoding.changes_since`). An encoding is a value: frozen, its
arrays read-only, equal to another of the same content.

On the bus and in learner state files it travels as a plain map (:meth:`Encoding.to_doc`,
packed by :func:`stacklsh.parts.pack_part`); :meth:`Encoding.from_doc` reads one back, checked
as a document from the bus needs (anything may arrive there). :func:`part_field` and
:func:`check_finite_fields` are the checks of a part's fields, every kind of part's.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stacklsh.arrays import all_finite
from stacklsh.classes import OAKLAND_TABLE, ClassChange, ClassTable
from stacklsh.featureset import FEATURE_REVISIONS, check_revision
from stacklsh.hashing import MAX_BITS, ball_masks
from stacklsh.snapshot import SnapshotError

#: the arrays of an encoding that its id digests, beside its parameters, and their dtypes
ENCODING_ARRAYS = {"feature_mean": np.float64, "feature_scale": np.float32, "hyperplanes": np.float32, "masks": np.int64}


def encoding_id(params: Mapping[str, Any], *arrays: np.ndarray, class_changes=()) -> int:
    """The digest of an encoding's parameters (as its document holds them: lists, not
    tuples), its arrays (those of :data:`ENCODING_ARRAYS`, in that order) and its class
    changes (none: the digest of an encoding before them): a non-negative int64."""
    h = hashlib.blake2b(digest_size=8)
    h.update(repr(sorted(params.items())).encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    if class_changes:
        h.update(repr([sorted(c.items()) for c in class_changes]).encode())
    return int.from_bytes(h.digest(), "little") >> 1


def part_field(doc: Mapping, key: str, kind=None, shape=None):
    """Field ``key`` of part ``doc``; :class:`SnapshotError` if it is missing or, given
    ``kind``, not of that type (not a bool for ``int``), or for ``kind="array"`` not an
    ndarray (of ``shape``, when given)."""
    if key not in doc:
        raise SnapshotError(f"{doc.get('part')} part: missing {key!r}")
    v = doc[key]
    if kind == "array":
        if not isinstance(v, np.ndarray) or (shape is not None and v.shape != tuple(shape)):
            got = v.shape if isinstance(v, np.ndarray) else type(v).__name__
            raise SnapshotError(f"{doc.get('part')} part: {key!r} must be an array of shape {shape}, got {got}")
    elif kind is not None and (not isinstance(v, kind) or isinstance(v, bool)):
        raise SnapshotError(f"{doc.get('part')} part: {key!r} must be {kind.__name__}")
    return v


def check_finite_fields(doc: Mapping, *keys: str) -> None:
    """:class:`SnapshotError` (reason ``"nan"``) if a field of ``keys`` of part ``doc`` holds
    NaN or infinite values."""
    for key in keys:
        if not all_finite(np.asarray(doc[key])):
            raise SnapshotError(f"{doc.get('part')} part: {key!r} holds NaN or infinite values", "nan")


def _read_only(a, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype)  # a copy: nothing outside can change it
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Encoding:
    """What fixes a model's codes (see :mod:`stacklsh.encoding`); built by
    :meth:`StackedLSH.encoding <stacklsh.stacked.StackedLSH.encoding>`, read from a document
    by :meth:`from_doc`.

    Parameters
    ----------
    params : mapping
        The estimator's parameters, an "auto" ``bits`` or ``hamming_radius`` as the int
        chosen; kept as its document holds them (tuples as lists), a copy of its own (not
        to be changed: the id digests it).
    n_classes : int
        The classes, 0 .. n_classes - 1.
    n_point_features : int
        The feature width d.
    feature_revision : int
        The revision of the feature set (:data:`~stacklsh.featureset.FEATURE_REVISIONS`).
    feature_mean : ndarray of float64, shape (d,)
    feature_scale : ndarray of float32, shape (d,)
        The standardisation of the features: ``(F - feature_mean) / feature_scale``.
    hyperplanes : ndarray of float32, shape (bits, d)
    masks : ndarray of int64
        The Hamming ball: XOR masks of every code within the radius
        (:func:`~stacklsh.hashing.ball_masks`).
    version : int, default=1
        The part's version (an encoding never changes: the versions of the parts built on
        it add to it).
    class_changes : tuple of dict, default=()
        The changes of the class table (:class:`~stacklsh.classes.ClassChange` documents, in
        order) that made this encoding from the one it was first: the same codes, a table
        that grew (:meth:`with_class_change`).

    Attributes
    ----------
    id : int
        The digest of the parameters and the arrays (:func:`encoding_id`): the same content,
        the same id.
    """

    params: Mapping[str, Any] = field(repr=False)
    n_classes: int
    n_point_features: int
    feature_revision: int
    feature_mean: np.ndarray = field(repr=False)
    feature_scale: np.ndarray = field(repr=False)
    hyperplanes: np.ndarray = field(repr=False)
    masks: np.ndarray = field(repr=False)
    version: int = 1
    class_changes: tuple = ()
    id: int = field(init=False)

    def __post_init__(self):
        # frozen: the normalised copies go in through object.__setattr__
        set_ = object.__setattr__
        set_(self, "params", copy.deepcopy({k: (list(v) if isinstance(v, tuple) else v) for k, v in self.params.items()}))
        for name, dtype in ENCODING_ARRAYS.items():
            set_(self, name, _read_only(getattr(self, name), dtype))
        set_(self, "class_changes", tuple(ClassChange.from_doc(c).to_doc() for c in self.class_changes))
        set_(self, "id", encoding_id(self.params, *self._arrays(), class_changes=self.class_changes))

    # -- the class table, and its changes ------------------------------------------------
    def class_table(self) -> ClassTable:
        """The table its classes are: its parameters', else Oakland's for five classes (what a
        model made without a table learns); :class:`SnapshotError` for other counts without one."""
        doc = self.params.get("class_table")
        if doc is None and self.n_classes == len(OAKLAND_TABLE):
            return OAKLAND_TABLE
        if doc is None:
            raise SnapshotError(f"encoding: {self.n_classes} classes and no class table to name them")
        return ClassTable.from_doc(doc)

    @property
    def retired(self) -> np.ndarray:
        """The indices (int64) of the classes of its table that were removed: never predicted,
        their labels refused."""
        table = self.params.get("class_table")
        return np.array([i for i, c in enumerate(table["classes"]) if c.get("retired")] if table else [], np.int64)

    def with_class_change(self, change: ClassChange) -> Encoding:
        """This encoding after ``change`` to its class table: the same parameters otherwise and
        the same arrays, so the same codes (nothing learned moves), one class more for a change
        that adds one; ``change`` recorded in :attr:`class_changes`. ValueError saying why
        the change cannot be made."""
        table = change.apply(self.class_table())
        params = {**self.params, "class_table": table.to_doc()}
        return Encoding(params=params, n_classes=len(table), n_point_features=self.n_point_features, feature_revision=self.feature_revision,
                        **{name: getattr(self, name) for name in ENCODING_ARRAYS}, version=self.version,
                        class_changes=(*self.class_changes, change.to_doc()))

    def changes_since(self, earlier: Encoding) -> list[ClassChange] | None:
        """The class changes that make this encoding out of ``earlier`` (an empty list when
        they are the same), or None when it is not ``earlier`` changed: other parameters or
        arrays, or a history of changes that does not start with ``earlier``'s."""
        if earlier.id == self.id:
            return []
        k = len(earlier.class_changes)
        if len(self.class_changes) <= k or list(self.class_changes[:k]) != list(earlier.class_changes):
            return None
        changes = [ClassChange.from_doc(c) for c in self.class_changes[k:]]
        replayed = earlier
        try:
            for change in changes:
                replayed = replayed.with_class_change(change)
        except (ValueError, SnapshotError):
            return None
        return changes if replayed.id == self.id else None

    def _arrays(self) -> list[np.ndarray]:
        return [getattr(self, name) for name in ENCODING_ARRAYS]

    def __eq__(self, other):
        if not isinstance(other, Encoding):
            return NotImplemented
        same = (self.id, self.version, self.n_classes, self.n_point_features, self.feature_revision, self.class_changes) == (
            other.id, other.version, other.n_classes, other.n_point_features, other.feature_revision, other.class_changes)
        return same and self.params == other.params and all(np.array_equal(a, b) for a, b in zip(self._arrays(), other._arrays(), strict=True))

    def __hash__(self):
        return hash(self.id)

    def to_doc(self) -> dict:
        """The encoding as a plain map (``"part": "encoding"``), what the bus and learner state
        files carry: the same keys, in the same order, as every encoding before this type."""
        return {
            "part": "encoding", "version": self.version, "params": copy.deepcopy(self.params), "n_classes": self.n_classes,
            "n_point_features": self.n_point_features, "feature_revision": self.feature_revision,
            **{name: getattr(self, name) for name in ENCODING_ARRAYS}, "id": self.id,
            **({"class_changes": [copy.deepcopy(c) for c in self.class_changes]} if self.class_changes else {}),
        }

    @classmethod
    def from_doc(cls, doc: Mapping) -> Encoding:
        """The encoding of ``doc`` (:meth:`to_doc`, unpacked), checked: every field there and
        of its type, the feature revision the current one, the arrays of the width, bits and
        dtypes the parameters say and finite, the scaling positive, 2 to 255 classes, and
        ``id`` the digest of the content. :class:`SnapshotError` saying what is wrong (reason
        ``"nan"`` for values that are not finite); whether a fleet can learn its parameters
        is :func:`stacklsh.parts.check_encoding`'s to say."""
        if not isinstance(doc, Mapping) or doc.get("part") != "encoding":
            raise SnapshotError("not an encoding part")
        params = part_field(doc, "params", dict)
        features, bits = params.get("features"), params.get("bits")
        if not isinstance(features, str) or isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits <= MAX_BITS:
            raise SnapshotError(f"encoding: its params must name a feature set and bits 0..{MAX_BITS}, got {features!r} and {bits!r}")
        radius = params.get("hamming_radius")
        if isinstance(radius, bool) or not isinstance(radius, int) or not 0 <= radius <= bits:
            raise SnapshotError(f"encoding: its params must give a hamming_radius 0..{bits} (its bits), got {radius!r}")
        try:
            check_revision(features, doc.get("feature_revision", 1))  # encodings before revisions: 1
        except ValueError as exc:
            raise SnapshotError(f"encoding: {exc}") from None
        d = part_field(doc, "n_point_features", int)
        for key in ("n_classes", "id", "version"):
            part_field(doc, key, int)
        part_field(doc, "feature_mean", "array", (d,))
        part_field(doc, "feature_scale", "array", (d,))
        part_field(doc, "hyperplanes", "array", (bits, d))
        part_field(doc, "masks", "array")
        if not 2 <= doc["n_classes"] <= 255 or d <= 0:
            raise SnapshotError("encoding: n_classes must be 2..255 and n_point_features positive")
        check_finite_fields(doc, "feature_mean", "feature_scale", "hyperplanes")
        if not (doc["feature_scale"] > 0).all():
            raise SnapshotError("encoding: feature_scale must be positive")
        for name, dtype in ENCODING_ARRAYS.items():
            if doc[name].dtype != dtype:  # the id digests the bytes: another dtype is other content
                raise SnapshotError(f"encoding part: {name!r} must be {np.dtype(dtype)}, got {doc[name].dtype}")
        if not np.array_equal(doc["masks"], ball_masks(bits, radius)):  # the ball the params say, or codes would train other learners
            raise SnapshotError(f"encoding: masks must be the Hamming ball of radius {radius} in {bits} bits")
        changes = doc.get("class_changes", [])
        if not isinstance(changes, list):
            raise SnapshotError("encoding: class_changes must be a list of class changes")
        try:
            encoding = cls(
                params=params, n_classes=doc["n_classes"], n_point_features=d, feature_revision=FEATURE_REVISIONS[features],
                **{name: doc[name] for name in ENCODING_ARRAYS}, version=doc["version"], class_changes=tuple(changes),
            )
        except ValueError as exc:  # a class change that is not one
            raise SnapshotError(f"encoding: {exc}") from None
        if encoding.id != doc["id"]:
            raise SnapshotError("encoding: id does not match its content")
        return encoding
