"""Whitespace-separated numeric tables (PCD ascii, PLY ascii and the Oakland text files).

Tables are parsed with ``np.loadtxt``: since NumPy 1.23 it is a C parser that checks the
column count of every line, and on the Oakland files it measured faster (about 20 ms per
100k-line file) than stripping comments and calling ``np.fromstring``, which cannot tell a
short line from a long one. When the fast path fails, a slow pure-Python scan runs once to
find the offending line.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stacklsh.io.common import CloudFormatError


def strip_comment(line: str) -> str:
    """Return ``line`` without a ``#`` comment (as ``np.loadtxt(comments='#')`` does)."""
    cut = line.find("#")
    return line if cut < 0 else line[:cut]


def read_text(path: Path) -> str:
    """Read a whole file as text for the slow diagnostic scan."""
    # latin-1 maps every byte, so a stray binary byte becomes a bad token we can name.
    return path.read_text(encoding="latin-1")


def data_lines(text: str, skiprows: int) -> np.ndarray:
    """1-based line numbers of the lines that hold data (not blank, not comment)."""
    lines = text.splitlines()
    return np.array(
        [i + 1 for i in range(skiprows, len(lines)) if strip_comment(lines[i]).split()],
        dtype=np.int64,
    )


def locate_bad_line(text: str, columns: Sequence[str], skiprows: int) -> tuple[int, str] | None:
    """Find the first line with the wrong column count or a non-numeric token.

    Slow on purpose (one Python pass over the lines); only called after the fast
    parser failed, to turn its failure into a message that names the line.
    """
    ncols = len(columns)
    names = " ".join(columns) if ncols <= 6 else f"{' '.join(columns[:5])} ..."
    for i, raw in enumerate(text.splitlines()[skiprows:], start=skiprows + 1):
        tokens = strip_comment(raw).split()
        if not tokens:
            continue
        if len(tokens) != ncols:
            return i, f"expected {ncols} columns ({names}), found {len(tokens)}"
        for j, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                return i, f"column {j + 1} ({columns[j]}): {tok!r} is not a number"
    return None


def load_table(
    path: Path, columns: Sequence[str], *, skiprows: int = 0, text: str | None = None
) -> np.ndarray:
    """Parse a whitespace-separated numeric table into float64 (N, len(columns)).

    Parameters
    ----------
    path : Path
        The file (named in errors; read unless ``text`` is given).
    columns : sequence of str
        Column names, used for the expected count and in messages.
    skiprows : int
        Lines to skip first (a PCD header); line numbers stay those of the file.
    text : str, optional
        The file's content, when the caller has already read it.
    """
    src = io.StringIO(text) if text is not None else path
    try:
        with warnings.catch_warnings():
            # An empty table only warns in numpy; we raise our own error below.
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(
                src, dtype=np.float64, comments="#", ndmin=2, skiprows=skiprows, encoding="latin-1"
            )
    except OSError as exc:
        raise CloudFormatError(path, f"cannot read file ({exc.strerror or exc})") from None
    except ValueError as exc:
        text = read_text(path) if text is None else text
        found = locate_bad_line(text, columns, skiprows)
        if found is None:  # the C parser refused something float() accepts
            raise CloudFormatError(path, f"cannot parse numbers: {exc}") from None
        raise CloudFormatError(path, found[1], line=found[0]) from None
    if table.shape[0] == 0:
        raise CloudFormatError(path, "no points (the file is empty or holds only comments)")
    if table.shape[1] != len(columns):  # every line has the same wrong count
        text = read_text(path) if text is None else text
        line, what = locate_bad_line(text, columns, skiprows)
        raise CloudFormatError(path, what, line=line)
    return table



def text_line_mapper(path: Path, skiprows: int = 0, text: str | None = None):
    """Return a lazy row -> file line mapping for error messages."""

    def line_of_row(row: int) -> int | None:
        lines = data_lines(read_text(path) if text is None else text, skiprows)
        return int(lines[row]) if row < len(lines) else None

    return line_of_row
