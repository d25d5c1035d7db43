"""Class table files: the classes of a model and their codes, as YAML or JSON.

    classes:
      - {name: ground, reads: [2, 11], writes: 2}
      - {name: vegetation, reads: [3, 4, 5], writes: 5}
      - {name: building, reads: [6]}
    ignore: [0, 1, 7, 18]

``writes`` defaults to the first code read, ``reads`` to the code written, ``ignore`` to
ASPRS 0 and 1 (see :class:`stacklsh.classes.ClassTable`).

A SemanticKITTI benchmark file (``semantic-kitti.yaml``: a map with ``learning_map``) is a
table too (:func:`semantic_kitti_table`): its scored classes 1..19, in that order, each
reading the raw ids ``learning_map`` sends to it and writing ``learning_map_inv``'s, named by
``labels``; the raw ids it sends to 0 are ignored (not scored).
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from stacklsh.classes import ClassSpec, ClassTable
from stacklsh.io.files import read_file


class ClassTableError(ValueError):
    """A class table file that cannot be read; the message starts with the file's name."""


def read_class_table(path) -> ClassTable:
    """The class table of a ``.yaml``/``.yml`` or ``.json`` file; :class:`ClassTableError`
    naming the file and what is wrong."""
    try:
        path, data = read_file(path)
    except ValueError as exc:
        raise ClassTableError(str(exc)) from None
    suffix = path.suffix.lower()
    try:
        if suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(data)
        elif suffix == ".json":
            doc = json.loads(data)
        else:
            raise ClassTableError(f"{path.name}: a class table is .yaml, .yml or .json, not {suffix or 'a file without suffix'}")
        if isinstance(doc, Mapping) and "learning_map" in doc:
            return semantic_kitti_table(doc)
        return ClassTable.from_doc(doc)
    except ClassTableError:
        raise
    except (ValueError, TypeError) as exc:  # bad JSON, or a table that does not hold together
        raise ClassTableError(f"{path.name}: {exc}") from None
    except Exception as exc:
        if type(exc).__module__.startswith("yaml"):  # yaml.YAMLError and its kinds
            raise ClassTableError(f"{path.name}: not YAML: {exc}") from None
        raise


def _id_map(doc: Mapping, key: str, kind: type) -> dict:
    """``doc[key]`` as a map of integer ids to ``kind``; ValueError saying what is wrong."""
    value = doc.get(key, {})
    if not isinstance(value, Mapping) or not all(
            isinstance(k, int) and not isinstance(k, bool) and isinstance(v, kind) and not isinstance(v, bool) for k, v in value.items()):
        raise ValueError(f"{key} must map integer ids to {kind.__name__} values, got {value!r}"[:300])
    return dict(value)


def semantic_kitti_table(doc: Mapping) -> ClassTable:
    """The class table of a SemanticKITTI benchmark map (``semantic-kitti.yaml``).

    Class k (each non-zero value of ``learning_map``, in increasing order: the benchmark's
    1..19) reads every raw id ``learning_map`` sends to k, writes ``learning_map_inv[k]``
    (else the first id it reads) and is named ``labels`` of that id; the ids sent to 0
    (unlabeled, outlier, ...) are ignored. ValueError saying what is wrong.

    Examples
    --------
    >>> table = semantic_kitti_table({"labels": {0: "unlabeled", 10: "car", 40: "road", 252: "moving-car"},
    ...     "learning_map": {0: 0, 10: 1, 40: 2, 252: 1}, "learning_map_inv": {0: 0, 1: 10, 2: 40}})
    >>> table.names, table.labels_of([10, 252, 40, 0]).tolist(), table.writes
    (('car', 'road'), [0, 0, 1, 255], (10, 40))
    """
    learning = _id_map(doc, "learning_map", int)
    inverse = _id_map(doc, "learning_map_inv", int)
    names = _id_map(doc, "labels", str)
    scored = sorted(set(learning.values()) - {0})
    if not scored:
        raise ValueError("learning_map sends every raw id to 0 (not scored): no class to learn")
    classes = []
    for k in scored:
        reads = tuple(sorted(raw for raw, v in learning.items() if v == k))
        writes = inverse.get(k, reads[0])
        classes.append(ClassSpec(names.get(writes, f"class {k}"), reads, writes))
    return ClassTable(tuple(classes), tuple(sorted(raw for raw, v in learning.items() if v == 0)))
