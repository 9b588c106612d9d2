"""Atomic file writes: a file under its final name is always whole.

Every file of a run folder is first written under a temporary name in the same folder
(``.<name>.<random>.tmp``), flushed to disk with ``fsync`` and only then moved onto its final
name with :func:`os.replace`, which is atomic on POSIX and Windows when both names are on the
same file system (hence the same folder). A process killed at any instant therefore leaves
either the old file, the new file, or no file under the final name, plus at worst a leftover
``.tmp`` file that readers ignore.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

__all__ = ["TMP_SUFFIX", "atomic_path", "is_tmp_name", "write_atomic", "write_json", "write_text"]

#: Every temporary file of the store ends with this; readers skip such names.
TMP_SUFFIX = ".tmp"


def is_tmp_name(name: str) -> bool:
    """Tell whether a file name is one of the store's temporary names (``.<...>.tmp``)."""
    return name.startswith(".") and name.endswith(TMP_SUFFIX)


def _create_tmp(path: Path) -> Path:
    """Create a new, empty temporary file next to ``path`` and return its name."""
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}{TMP_SUFFIX}")
        try:
            # O_EXCL: never reuse a name another writer holds. Mode 0o666 lets the umask decide
            # the final permissions, as for a file created by open() (mkstemp would force 0o600).
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp


def _fsync_file(path: Path) -> None:
    """Flush a file's data to disk, whoever wrote it (a library may have written by name)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(folder: Path) -> None:
    """Flush a folder's entries so that a finished rename survives a power cut.

    Not every platform can open a folder (Windows cannot); there the rename is still atomic,
    only its durability is up to the operating system, so the failure is ignored.
    """
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        with suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path to write instead of ``path``; move it onto ``path`` on success.

    The temporary file exists (empty) when the block starts, lies in the same folder as
    ``path`` and has a name starting with ``"."`` and ending with ``".tmp"``. When the block
    ends normally the file is fsynced and atomically replaces ``path`` (an existing file is
    overwritten). When the block raises, the temporary file is removed and the exception
    propagates; ``path`` is left untouched.

    Writers that pick a format from the file name (``numpy.savez`` appends ``.npz``, meshio
    guesses from the extension) must be told the format or given an open file object.
    """
    path = Path(path)
    tmp = _create_tmp(path)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        # BaseException: a KeyboardInterrupt in the middle of a write must not leave the
        # temporary file behind either.
        with suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def write_atomic(path: str | os.PathLike[str], data: bytes | str) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`).

    ``str`` data is encoded as UTF-8; ``bytes`` are written as they are.
    """
    if isinstance(data, str):
        payload = data.encode("utf-8")
    elif isinstance(data, (bytes, bytearray, memoryview)):
        payload = bytes(data)
    else:
        raise TypeError(f"write_atomic needs bytes or str, got {type(data).__name__}")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(payload)


def write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically in the given encoding."""
    if not isinstance(text, str):
        raise TypeError(f"write_text needs a str, got {type(text).__name__}")
    write_atomic(path, text.encode(encoding))


def _json_default(obj: Any) -> Any:
    """Convert the non-JSON types a simulation summary typically holds."""
    # Imported here so that this module stays usable without numpy.
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically: indent 2, sorted keys, final newline.

    numpy scalars and arrays are written as numbers and lists, paths as strings. NaN and
    infinity are refused with a ``ValueError``: JSON has no such values and strict parsers
    (a browser's ``JSON.parse``) reject the ``NaN`` that Python would write otherwise.
    """
    text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False, default=_json_default)
    write_atomic(path, text + "\n")
