"""Whole files: the one atomic writer of the project, and checked reads.

A file written here is whole or absent: the data goes to a temporary file beside the
target, is fsynced, renamed over the target, and the directory is fsynced, so that neither
a crash nor a power cut leaves half a file, and an error leaves the old file as it was.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from stacklsh.io.common import as_path


@contextmanager
def atomic_writer(path, mode: int = 0o666) -> Iterator[BinaryIO]:
    """A binary file whose content replaces ``path`` when the block ends without an error.

    The parent directories are made if missing. The temporary file (``.{name}.{random}.tmp``
    in the same directory) is created with permissions ``mode`` less the umask (``0o666``: what
    a plain ``open`` gives; ``0o600`` for what only its owner may read); it is removed if
    the block raises.

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     with atomic_writer(Path(tmp) / "a.bin") as f:
    ...         _ = f.write(b"whole")
    ...     sorted(p.name for p in Path(tmp).iterdir()), (Path(tmp) / "a.bin").read_bytes()
    (['a.bin'], b'whole')
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        tmp = path.with_name(f".{path.name}.{os.urandom(4).hex()}.tmp")  # what secrets.token_hex does, without its 7 ms import
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
            break
        except FileExistsError:
            continue
        except OSError as exc:
            raise _write_error(exc, path, tmp) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        error = _write_error(exc, path, tmp)
        if error is exc:
            raise
        raise error from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)


def _write_error(exc: OSError, path: Path, tmp: Path) -> OSError:
    """An error of the write itself (a full disk, a read-only or forbidden folder, a quota) as
    an OSError of the same kind that names the file being written (``path``), not the
    temporary one, or none (a failed ``write`` names no file); any other error as it is.

    >>> str(_write_error(OSError(28, "No space left on device"), Path("a/m.slh"), Path("a/.m.slh.1.tmp")))
    '[Errno 28] cannot write a/m.slh: No space left on device'
    >>> type(_write_error(PermissionError(13, "Permission denied", "a/.m.slh.1.tmp"), Path("a/m.slh"), Path("a/.m.slh.1.tmp"))).__name__
    'PermissionError'
    """
    if exc.errno is None or exc.filename not in (None, str(tmp)):
        return exc
    return OSError(exc.errno, f"cannot write {path}: {exc.strerror}")  # OSError(errno, ...) is the errno's subclass


def _fsync_directory(directory: Path) -> None:
    """Make a rename in ``directory`` durable."""
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path, data: bytes, mode: int = 0o666) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_writer`: the old file or the new one, never half."""
    with atomic_writer(path, mode) as f:
        f.write(data)


def read_file(path) -> tuple[Path, bytes]:
    """``(path, its bytes)``; :class:`~stacklsh.io.CloudFormatError` if there is no such file
    or it is a directory."""
    path = as_path(path)
    return path, path.read_bytes()
