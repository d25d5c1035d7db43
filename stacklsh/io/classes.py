"""Class table files: the classes of a model and their codes, as YAML or JSON.

    classes:
      - {name: ground, reads: [2, 11], writes: 2}
      - {name: vegetation, reads: [3, 4, 5], writes: 5}
      - {name: building, reads: [6]}
    ignore: [0, 1, 7, 18]

``writes`` defaults to the first code read, ``reads`` to the code written, ``ignore`` to
ASPRS 0 and 1 (see :class:`stacklsh.classes.ClassTable`).
"""

from __future__ import annotations

import json

from stacklsh.classes import ClassTable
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
        return ClassTable.from_doc(doc)
    except ClassTableError:
        raise
    except (ValueError, TypeError) as exc:  # bad JSON, or a table that does not hold together
        raise ClassTableError(f"{path.name}: {exc}") from None
    except Exception as exc:
        if type(exc).__module__.startswith("yaml"):  # yaml.YAMLError and its kinds
            raise ClassTableError(f"{path.name}: not YAML: {exc}") from None
        raise
