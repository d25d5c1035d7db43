"""Model snapshots as msgpack: plain maps of numbers, strings and typed arrays, never pickles;
and their files (:func:`save_model`, :func:`load_model`).

Anything on the bus or on disk may be hostile, so snapshots go through :mod:`stacklsh.codec`
(its dtypes, size limits and checks), and decoding rejects an unknown format or a newer
version with a clear error. Arrays are tagged array maps (``{"__array__": {"dtype", "shape",
"data"}}``).
"""

from __future__ import annotations

from stacklsh.classes import ClassChange
from stacklsh.codec import ALLOWED_DTYPES, MAX_ARRAY_BYTES, decode_array, encode_array, pack, unpack
from stacklsh.codec import CodecError as SnapshotError  # a snapshot's faults are the codec's
from stacklsh.featureset import FEATURE_REVISIONS, check_revision, is_scale
from stacklsh.io import read_file, write_atomic

__all__ = [
    "ALLOWED_DTYPES", "FORMAT", "MAX_ARRAY_BYTES", "VERSION", "SnapshotError", "decode_array", "encode_array",
    "load_model", "model_from_bytes", "model_to_bytes", "save_model",
]

FORMAT = "stacklsh-model"
VERSION = 1

_FITTED = (
    "classes_", "n_features_in_", "n_point_features_", "feature_mean_", "feature_scale_", "hyperplanes_",
    "masks_", "code_counts_", "slot_of_code_", "n_slots_", "points_learned_",
)
_STACKED = ("context_moments_", "context_mean_", "context_scale_", "final_coef_", "final_intercept_")
#: the code shape in use and, for an "auto" bits or radius, the gains it was chosen by (a
#: snapshot without them, from before "auto", has the int parameters)
_SHAPE = ("bits_", "hamming_radius_")
_CHOICE = "information_gains_"
#: the scale in use and, for an "auto" scale, the point spacing it was chosen by (a snapshot
#: without them, from before scales, has scale 1)
_SCALE, _SPACING = "scale_", "point_spacing_"
#: the changes of a live class table the model's encoding went through (none: not written)
_CHANGES = "class_changes_"


def model_to_bytes(model) -> bytes:
    """Serialise a fitted :class:`~stacklsh.stacked.StackedLSH` (or its scikit-learn estimator)."""
    model._check_fitted()
    fitted = {k: getattr(model, k) for k in _FITTED + _SHAPE}
    fitted[_SCALE] = model._scale()
    for name in (_CHOICE, _SPACING, _CHANGES):
        if getattr(model, name, None):
            fitted[name] = getattr(model, name)
    if model.serves_stacked:  # a stacked model before its first context rows has no final classifier
        fitted.update({k: getattr(model, k) for k in _STACKED})
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "feature_revision": FEATURE_REVISIONS[model.features],
        "params": model.stored_params(),
        "fitted": fitted,
        "table": {"kind": model.table_.kind, "state": model.table_.state()},
    }
    return pack(doc)


def model_from_bytes(data: bytes, *, estimator: bool = True):
    """A fitted model from :func:`model_to_bytes` output; :class:`SnapshotError` if invalid.

    ``estimator``: a :class:`~stacklsh.model.StackedLSHClassifier` (scikit-learn's estimator);
    False: a :class:`~stacklsh.stacked.StackedLSH`, which labels the same and never imports
    scikit-learn (it trains too, importing it then)."""
    if estimator:
        from stacklsh.model import StackedLSHClassifier as cls
    else:
        from stacklsh.stacked import StackedLSH as cls

    doc = unpack(data, what="snapshot")
    if doc.get("format") != FORMAT:
        raise SnapshotError(f"not a {FORMAT} snapshot")
    if not isinstance(doc.get("version"), int) or doc["version"] > VERSION:
        raise SnapshotError(f"snapshot version {doc.get('version')!r} is newer than this reader ({VERSION})")
    from stacklsh.stacked import UnknownParameters

    try:
        try:
            params = cls.params_from_doc(doc["params"])
        except UnknownParameters as exc:  # a newer version's: named, not "malformed"
            raise SnapshotError(str(exc)) from None
        model = cls(**params)
        model.validate_params()
        try:
            check_revision(model.features, doc.get("feature_revision", 1))  # snapshots before revisions: 1
        except ValueError as exc:
            raise SnapshotError(str(exc)) from None
        keys = _FITTED + (_STACKED if model.stacked and "final_coef_" in doc["fitted"] else ())
        for k in keys:
            setattr(model, k, doc["fitted"][k])
        fitted = doc["fitted"]
        model.bits_, model.hamming_radius_ = (fitted["bits_"], fitted["hamming_radius_"]) if "bits_" in fitted else (model.bits, model.hamming_radius)
        for name in _SHAPE:
            value = getattr(model, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 16:
                raise SnapshotError(f"malformed snapshot: {name} must be an int in [0, 16], got {value!r}")
        if model.hyperplanes_.shape != (model.bits_, model.n_point_features_):
            raise SnapshotError(f"malformed snapshot: hyperplanes of shape {model.hyperplanes_.shape}, not ({model.bits_}, {model.n_point_features_})")
        if _CHOICE in fitted:
            model.information_gains_ = [dict(g) for g in fitted[_CHOICE]]
        model.scale_ = fitted.get(_SCALE, 1.0)
        if not is_scale(model.scale_) or (not isinstance(model.scale, str) and model.scale_ != model.scale):
            raise SnapshotError(f"malformed snapshot: scale_ must be a power of two in [1, 16] (the scale parameter, unless 'auto'), got {model.scale_!r}")
        if _SPACING in fitted:
            model.point_spacing_ = fitted[_SPACING]
            if isinstance(model.point_spacing_, bool) or not isinstance(model.point_spacing_, float) or not model.point_spacing_ > 0:
                raise SnapshotError(f"malformed snapshot: point_spacing_ must be a float > 0, got {model.point_spacing_!r}")
        if _CHANGES in fitted:
            model.class_changes_ = tuple(ClassChange.from_doc(c).to_doc() for c in fitted[_CHANGES])
        if doc["table"]["kind"] != model.local:
            raise SnapshotError(f"table kind {doc['table']['kind']!r} does not match local={model.local!r}")
        model.table_ = model._make_table().load_state(dict(doc["table"]["state"]))
    except SnapshotError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise SnapshotError(f"malformed snapshot: {exc!r}") from None
    return model


def save_model(model, path) -> None:
    """Write a fitted model as a snapshot file, atomically (a crash never leaves half a model)."""
    write_atomic(path, model_to_bytes(model))


def load_model(path, *, estimator: bool = True):
    """A fitted model from a snapshot file; its ``predict(points)`` labels a whole cloud.
    ``estimator``: as :func:`model_from_bytes`.

    :class:`SnapshotError` (naming the file) if it is no snapshot,
    :class:`~stacklsh.io.CloudFormatError` if there is no such file.
    """
    path, data = read_file(path)
    try:
        return model_from_bytes(data, estimator=estimator)
    except SnapshotError as exc:
        raise SnapshotError(f"{path.name}: {exc}", exc.reason) from None
