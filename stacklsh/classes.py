"""Class tables shared by the core, the trainer and the fleet.

A :class:`ClassTable` names a model's classes and maps them to the codes of the files they
come from and go to: each class *reads* one or more source codes (LAS classification codes,
or a PLY/PCD label field) and *writes* one; the codes it *ignores* mean "not labelled" (255:
the point shapes features and context but is never trained on). Labels on the bus and over
HTTP are indices into the table. A table travels as a plain map (:meth:`ClassTable.to_doc`),
in a model's parameters and so in its snapshots and its fleet's encoding.

ASPRS codes
-----------
``stacklsh classify ... --out out.las`` writes each point's class into the LAS
classification field as the ASPRS code of :data:`ASPRS_CODE_OF_CLASS` (LAS 1.4 R15,
table "ASPRS Standard Point Classes" of point formats 6-10):

=====  ==========  ==========  ==============================================
index  class       ASPRS code  ASPRS meaning
=====  ==========  ==========  ==============================================
0      vegetation  5           high vegetation
1      wire        14          wire - conductor (phase)
2      pole        64          user definable (see below)
3      ground      2           ground
4      facade      6           building
=====  ==========  ==========  ==============================================

ASPRS has no class for a street pole (lamp post, sign post, utility pole). Code 15,
"transmission tower", is a lattice tower of a power line, and a tool that reads 15
would treat our poles as such; codes 19-63 are reserved for ASPRS. So poles get 64,
the first user-definable code (64-255). Point formats 0-5 keep the class in 5 bits
(0-31) and cannot hold 64: writing a pole into such a file raises (see
:func:`stacklsh.io.write_las`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

#: Label value meaning "geometry only": the point shapes features and context but is never trained on.
UNLABELLED = 255

#: The ASPRS standard point classes of LAS 1.4 R15 (codes 19-63 reserved, 64-255 user definable).
ASPRS_STANDARD_CLASSES = {
    0: "never classified", 1: "unclassified", 2: "ground", 3: "low vegetation", 4: "medium vegetation",
    5: "high vegetation", 6: "building", 7: "low point (noise)", 8: "model key-point", 9: "water", 10: "rail",
    11: "road surface", 12: "overlap", 13: "wire - guard (shield)", 14: "wire - conductor (phase)",
    15: "transmission tower", 16: "wire-structure connector", 17: "bridge deck", 18: "high noise",
}

#: The largest code a class reads or writes: the 16 bits of a SemanticKITTI label's semantic id
#: (moving classes are 252-259). LAS keeps a classification in 8 bits (0-255; see :func:`stacklsh.io.write_las`).
MAX_CODE = 0xFFFF

#: ASPRS codes that mean "not labelled" unless a table says otherwise: never classified, unclassified
ASPRS_UNLABELLED = (0, 1)

#: The code of a LAS point flagged withheld (ASPRS: not to be processed), whatever its
#: classification: no class reads it, so such a point is neither learned nor scored
#: (:func:`stacklsh.io.las.las_codes`).
WITHHELD = -1


@dataclass(frozen=True)
class ClassSpec:
    """One class: its name, the source codes read as it, the code written for it; ``retired``:
    removed from a live table (:class:`ClassChange`), it reads no code and is never predicted,
    and keeps its index so that the indices after it do not move."""

    name: str
    reads: tuple[int, ...]
    writes: int
    retired: bool = False


@dataclass(frozen=True)
class ClassTable:
    """A model's classes, in index order, and the codes they read, write and ignore.

    Examples
    --------
    >>> table = ClassTable.from_doc({"classes": [{"name": "ground", "reads": [2, 11]}, {"name": "building", "reads": [6]}]})
    >>> table.names, table.labels_of([2, 11, 6, 1]).tolist(), table.codes_of([0, 1, 255]).tolist()
    (('ground', 'building'), [0, 0, 1, 255], [2, 6, 1])
    """

    classes: tuple[ClassSpec, ...]
    ignore: tuple[int, ...] = ASPRS_UNLABELLED

    def __post_init__(self):
        if not 1 <= len(self.classes) < UNLABELLED:
            raise ValueError(f"a class table needs 1 to {UNLABELLED - 1} classes, got {len(self.classes)}")
        seen: dict[int, str] = {c: "ignore" for c in self.ignore}
        if len(seen) != len(self.ignore):
            raise ValueError(f"ignore lists a code twice: {list(self.ignore)}")
        names, written = set(), {}
        for spec in self.classes:
            if not isinstance(spec.name, str) or not spec.name.strip() or spec.name in names:
                raise ValueError(f"class names must be distinct, non-empty strings; {spec.name!r} is not")
            names.add(spec.name)
            for code in (*spec.reads, spec.writes):
                if not isinstance(code, int) or isinstance(code, bool) or not 0 <= code <= MAX_CODE:
                    raise ValueError(f"class {spec.name!r}: codes are integers 0..{MAX_CODE}, got {code!r}")
            if spec.retired:
                if spec.reads:
                    raise ValueError(f"class {spec.name!r} is retired and reads no code, got {list(spec.reads)}")
                continue  # its index stays; its written code is free for another class
            if not spec.reads:
                raise ValueError(f"class {spec.name!r} reads no code")
            for code in spec.reads:
                if code in seen and seen[code] == "ignore":
                    raise ValueError(f"code {code} is both read by {spec.name!r} and ignored")
                if code in seen:
                    raise ValueError(f"code {code} is read by both {seen[code]!r} and {spec.name!r}: a code means one class")
                seen[code] = spec.name
            if spec.writes in written:
                raise ValueError(f"{spec.name!r} and {written[spec.writes]!r} both write code {spec.writes}")
            written[spec.writes] = spec.name

    def __len__(self) -> int:
        return len(self.classes)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.classes)

    @property
    def live(self) -> np.ndarray:
        """Whether each class, in index order, may be predicted (not retired)."""
        return np.array([not c.retired for c in self.classes])

    def index(self, name: str) -> int:
        """The index of class ``name``; ValueError naming the classes for another name."""
        for i, spec in enumerate(self.classes):
            if spec.name == name:
                return i
        raise ValueError(f"no class {name!r}: the classes are {', '.join(self.names)}")

    @property
    def writes(self) -> tuple[int, ...]:
        """The code written for each class, in index order."""
        return tuple(c.writes for c in self.classes)

    def labels_of(self, codes) -> np.ndarray:
        """Class indices (uint8; 255 for ignored codes and :data:`WITHHELD`) of source
        ``codes``; ValueError, naming them, for codes the table neither reads nor ignores."""
        codes = np.asarray(codes)
        if codes.size and (codes.min() < WITHHELD or codes.max() > MAX_CODE):
            raise ValueError(f"codes must lie in 0..{MAX_CODE}, got {int(codes.min())}..{int(codes.max())}")
        # one slot more, last, for WITHHELD (-1 indexes it)
        lookup = np.full(max(self.top_code, int(codes.max()) if codes.size else 0) + 2, -1, np.int16)
        lookup[list(self.ignore)] = UNLABELLED
        lookup[WITHHELD] = UNLABELLED
        for index, spec in enumerate(self.classes):
            lookup[list(spec.reads)] = index
        labels = lookup[codes.astype(np.int64)]
        if (labels < 0).any():
            unknown = sorted(int(c) for c in np.unique(codes[labels < 0]))
            raise ValueError(f"codes {unknown} are neither read by a class nor ignored ({self.describe_codes(unknown)}); add them to the table or to ignore")
        return labels.astype(np.uint8)

    @property
    def top_code(self) -> int:
        """The largest code the table reads, writes or ignores."""
        return max(max(c for spec in self.classes for c in (*spec.reads, spec.writes)), *self.ignore, 0)

    def codes_of(self, labels) -> np.ndarray:
        """The code written for each class index (uint8, or uint16 where the table writes a code
        over 255); 255 (not labelled) writes 1 (ASPRS "unclassified") unless the table reads 1 as
        a class, then its first ignored code."""
        labels = np.asarray(labels)
        if labels.size and (labels.min() < 0 or (labels.max() >= len(self) and labels.max() != UNLABELLED)):
            raise ValueError(f"labels must be class indices 0..{len(self) - 1} or {UNLABELLED}")
        read = {c for spec in self.classes for c in spec.reads}
        unlabelled = 1 if 1 not in read or not self.ignore else self.ignore[0]
        lookup = np.full(256, unlabelled, np.uint8 if max(*self.writes, unlabelled) <= 255 else np.uint16)
        lookup[: len(self)] = self.writes
        return lookup[labels.astype(np.int64)]

    @staticmethod
    def describe_codes(codes) -> str:
        return ", ".join(f"{c} {ASPRS_STANDARD_CLASSES.get(c, 'user definable' if c >= 64 else 'reserved')}" for c in codes)

    def to_doc(self) -> dict:
        """The table as a plain map (lists, ints, strings): what models and files carry."""
        return {"classes": [{"name": c.name, "reads": list(c.reads), "writes": c.writes, **({"retired": True} if c.retired else {})} for c in self.classes],
                "ignore": list(self.ignore)}

    @classmethod
    def from_doc(cls, doc) -> ClassTable:
        """A table from its map (:meth:`to_doc`; ``writes`` defaults to the first code read,
        ``reads`` to the code written, ``ignore`` to ASPRS 0 and 1); ValueError saying what is wrong."""
        if isinstance(doc, ClassTable):
            return doc
        if not isinstance(doc, Mapping) or not isinstance(doc.get("classes"), list):
            raise ValueError("a class table is a map with a list of classes: {classes: [{name, reads, writes}, ...], ignore: [...]}")
        unknown = set(doc) - {"classes", "ignore"}
        if unknown:
            raise ValueError(f"unknown fields in the class table: {sorted(map(str, unknown))}")
        specs = []
        for i, c in enumerate(doc["classes"]):
            if isinstance(c, str):
                raise ValueError(f"class {i} ({c!r}): give its codes, e.g. {{name: {c}, reads: [2]}}")
            if not isinstance(c, Mapping) or "name" not in c or not ({"reads", "writes"} & set(c)):
                raise ValueError(f"class {i}: needs a name and its codes (reads and/or writes), got {c!r}")
            extra = set(c) - {"name", "reads", "writes", "retired"}
            if extra:
                raise ValueError(f"class {i} ({c.get('name')!r}): unknown fields {sorted(map(str, extra))}")
            retired = c.get("retired", False)
            if not isinstance(retired, bool):
                raise ValueError(f"class {c['name']!r}: retired must be true or false")
            reads = c.get("reads", [] if retired else [c.get("writes")])
            reads = [reads] if isinstance(reads, int) else reads
            if not isinstance(reads, list | tuple):
                raise ValueError(f"class {c['name']!r}: reads must be a list of codes")
            specs.append(ClassSpec(c["name"], tuple(reads), c.get("writes", reads[0] if reads else None), retired))
        ignore = doc.get("ignore", list(ASPRS_UNLABELLED))
        if not isinstance(ignore, list | tuple) or not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= MAX_CODE for x in ignore):
            raise ValueError(f"ignore must be a list of codes 0..{MAX_CODE}, got {ignore!r}")
        return cls(tuple(specs), tuple(ignore))

    @classmethod
    def from_codes(cls, codes) -> ClassTable:
        """The ASPRS standard classes present among ``codes`` (a user-definable or reserved
        code becomes a class named after it), each reading and writing its own code; ASPRS 0
        and 1 are ignored, and so is :data:`WITHHELD`."""
        present = sorted(int(c) for c in np.unique(np.asarray(codes)) if int(c) not in (*ASPRS_UNLABELLED, WITHHELD))
        if not present:
            raise ValueError("no labelled point: every code is 0 (never classified) or 1 (unclassified)")
        return cls(tuple(ClassSpec(ASPRS_STANDARD_CLASSES.get(c, f"code {c}"), (c,), c) for c in present))


#: What a :class:`ClassChange` may do to a live table.
CLASS_CHANGES = ("add", "split", "rename", "remove")


@dataclass(frozen=True)
class ClassChange:
    """A change of a live class table (a running fleet's) that moves no class's index, so that
    labels given before it mean the same after it:

    - ``add``: a new class ``name``, last, reading the codes ``reads`` (none read by another
      class; an ignored one is read from then on) and writing ``writes`` (default: its first
      read); it starts knowing nothing.
    - ``split``: a new class ``to``, last, takes the codes ``reads`` from class ``name`` (some,
      not all of them) and starts as a copy of it, which then learns the difference; ``name``
      writes its first remaining code if it wrote one of those.
    - ``rename``: class ``name`` becomes ``to``.
    - ``remove``: class ``name`` is retired: never predicted again, its codes ignored (points
      of them are geometry, not labels), its index kept.

    Examples
    --------
    >>> table = ClassTable.from_doc({"classes": [{"name": "ground", "reads": [2]}, {"name": "vegetation", "reads": [3, 4, 5]}]})
    >>> split = ClassChange("split", "vegetation", to="tree", reads=(5,))
    >>> split.apply(table).to_doc()["classes"][1:], split.origin(table)
    ([{'name': 'vegetation', 'reads': [3, 4], 'writes': 3}, {'name': 'tree', 'reads': [5], 'writes': 5}], 1)
    """

    op: str
    name: str
    to: str | None = None
    reads: tuple[int, ...] = ()
    writes: int | None = None

    def __post_init__(self):
        if self.op not in CLASS_CHANGES:
            raise ValueError(f"a class change is one of {', '.join(CLASS_CHANGES)}, got {self.op!r}")
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError("a class change names its class: a non-empty string")
        if self.op in ("split", "rename") and (not isinstance(self.to, str) or not self.to.strip()):
            raise ValueError(f"a {self.op} names the new class: to must be a non-empty string")
        if self.op not in ("split", "rename") and self.to is not None:
            raise ValueError(f"an {self.op} takes no 'to'")
        codes = (*self.reads, *(() if self.writes is None else (self.writes,)))
        if any(not isinstance(c, int) or isinstance(c, bool) or not 0 <= c <= MAX_CODE for c in codes):
            raise ValueError(f"codes are integers 0..{MAX_CODE}, got {list(codes)}")
        if self.op in ("add", "split") and not self.reads:
            raise ValueError(f"an {self.op} gives the codes the new class reads")
        if self.op in ("rename", "remove") and codes:
            raise ValueError(f"a {self.op} takes no codes")
        if len(set(self.reads)) != len(self.reads):
            raise ValueError(f"reads lists a code twice: {list(self.reads)}")

    @property
    def new_name(self) -> str | None:
        """The name the change brings into the table (None for a removal)."""
        return {"add": self.name, "split": self.to, "rename": self.to}.get(self.op)

    def origin(self, table: ClassTable) -> int | None:
        """For a change that adds a class (index ``len(table)``): the index of the class it
        starts as a copy of, -1 for none; None for a change that adds no class."""
        if self.op == "add":
            return -1
        return table.index(self.name) if self.op == "split" else None

    def apply(self, table: ClassTable) -> ClassTable:
        """The table after the change; ValueError saying why it cannot be made."""
        specs = list(table.classes)
        if self.new_name is not None and self.new_name in table.names:
            raise ValueError(f"there is a class {self.new_name!r} already{' (retired)' if specs[table.index(self.new_name)].retired else ''}")
        ignore = list(table.ignore)
        if self.op == "add":
            read = {c: spec.name for spec in specs for c in spec.reads}
            taken = [c for c in self.reads if c in read]
            if taken:
                raise ValueError(f"code {taken[0]} is read by {read[taken[0]]!r}: split that class to give it a class of its own")
            ignore = [c for c in ignore if c not in self.reads]
            specs.append(ClassSpec(self.name, tuple(self.reads), self.reads[0] if self.writes is None else self.writes))
            return ClassTable(tuple(specs), tuple(ignore))
        i = table.index(self.name)
        parent = specs[i]
        if parent.retired:
            raise ValueError(f"class {self.name!r} is retired")
        if self.op == "rename":
            specs[i] = ClassSpec(self.to, parent.reads, parent.writes)
        elif self.op == "remove":
            if int(table.live.sum()) <= 2:
                raise ValueError("a table keeps two classes or more that may be predicted")
            specs[i] = ClassSpec(parent.name, (), parent.writes, retired=True)
            ignore += [c for c in parent.reads if c not in ignore]
        else:  # split
            moved = [c for c in self.reads if c not in parent.reads]
            if moved:
                raise ValueError(f"class {self.name!r} does not read code {moved[0]} (it reads {list(parent.reads)})")
            kept = tuple(c for c in parent.reads if c not in self.reads)
            if not kept:
                raise ValueError(f"a split leaves class {self.name!r} some of its codes: rename it instead")
            specs[i] = ClassSpec(parent.name, kept, parent.writes if parent.writes not in self.reads else kept[0])
            specs.append(ClassSpec(self.to, tuple(self.reads), self.reads[0] if self.writes is None else self.writes))
        return ClassTable(tuple(specs), tuple(ignore))

    def describe(self) -> str:
        """The change in words, for logs and answers."""
        return {
            "add": f"added class {self.name!r} (reads {list(self.reads)})",
            "split": f"split class {self.to!r} (reads {list(self.reads)}) from {self.name!r}",
            "rename": f"renamed class {self.name!r} to {self.to!r}",
            "remove": f"removed class {self.name!r}",
        }[self.op]

    def to_doc(self) -> dict:
        doc = {"op": self.op, "name": self.name}
        if self.to is not None:
            doc["to"] = self.to
        if self.reads:
            doc["reads"] = list(self.reads)
        if self.writes is not None:
            doc["writes"] = self.writes
        return doc

    @classmethod
    def from_doc(cls, doc) -> ClassChange:
        """A change from its map (:meth:`to_doc`); ValueError saying what is wrong."""
        if not isinstance(doc, Mapping):
            raise ValueError("a class change is a map: {op, name, to?, reads?, writes?}")
        unknown = set(doc) - {"op", "name", "to", "reads", "writes"}
        if unknown:
            raise ValueError(f"unknown fields in the class change: {sorted(map(str, unknown))}")
        reads = doc.get("reads", [])
        if not isinstance(reads, list | tuple):
            raise ValueError("reads must be a list of codes")
        return cls(doc.get("op"), doc.get("name"), doc.get("to"), tuple(reads), doc.get("writes"))


#: The five Oakland 3-D classes, in the index order the project uses everywhere; as written to
#: LAS: vegetation 5 (high vegetation; reads low, medium and high), wire 14 (wire - conductor;
#: reads guard and conductor), pole 64 (user definable: ASPRS has no pole class), ground 2
#: (reads road surface too), facade 6 (building).
OAKLAND_TABLE = ClassTable((
    ClassSpec("vegetation", (3, 4, 5), 5), ClassSpec("wire", (13, 14), 14), ClassSpec("pole", (64,), 64),
    ClassSpec("ground", (2, 11), 2), ClassSpec("facade", (6,), 6),
))

#: The names of :data:`OAKLAND_TABLE`'s classes.
OAKLAND_CLASSES = OAKLAND_TABLE.names

#: ASPRS LAS classification code of each class, indexed like :data:`OAKLAND_CLASSES`.
ASPRS_CODE_OF_CLASS = OAKLAND_TABLE.writes
