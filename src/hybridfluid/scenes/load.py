"""Finding and reading a scene: the built-in scenes (the ``.toml`` files of this package,
looked up by name), scene files by path, and TOML errors that name the line and key.
"""

from __future__ import annotations

import os
import re
import stat
import tomllib
import warnings
from importlib import resources
from pathlib import Path
from typing import Any

from ..params import unknown_key_message
from .model import Scene, SceneError
from .parse import scene_from_dict


class SceneNameWarning(UserWarning):
    """A built-in scene was asked for by a name that is also a file or folder in the working
    directory: the built-in scene is loaded (``./NAME`` names the file)."""


MAX_SCENE_FILE_BYTES = 10 * 2**20
"""A scene file is a few kilobytes of TOML; a larger one is not read into memory."""


def builtin_scene_names() -> list[str]:
    """Names of the scenes shipped with the package."""
    folder = resources.files(__package__)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scene(name_or_path: str | Path, **overrides: Any) -> Scene:
    """A built-in scene by name (see :func:`builtin_scene_names`) or a scene file by path,
    with ``overrides`` (``particles=N``, ``seed=S`` or any parameter) applied.

    A string without a path separator and without the ``.toml`` suffix is a built-in name,
    always: a file or folder of that name in the working directory does not replace the
    built-in scene (a :class:`SceneNameWarning` says it is there; ``./NAME`` loads the
    file). Anything else, and any :class:`~pathlib.Path`, is a scene file.

    Raises :class:`SceneError` for an unknown scene, a bad file or a bad override; the
    message names the file, the key and the allowed values.
    """
    if isinstance(name_or_path, str) and _is_builtin_name(name_or_path):
        text, source = _builtin_text(name_or_path)
    else:
        text, source = _read_scene_file(Path(name_or_path))
    data = _parse_toml(text, source)
    try:
        scene = scene_from_dict(data, source=source)
        return scene.with_overrides(**overrides)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from None


def _is_builtin_name(text: str) -> bool:
    """No path separator and no ``.toml`` suffix: the name of a built-in scene."""
    separators = {"/", os.sep, os.altsep} - {None}
    return not any(sep in text for sep in separators) and not text.lower().endswith(".toml")


def _exists_here(name: str) -> str | None:
    """'file' or 'folder' where ``./name`` exists, else None."""
    try:
        path = Path(name)
        return "folder" if path.is_dir() else "file" if path.exists() else None
    except (OSError, ValueError):  # a name the file system cannot hold
        return None


def _builtin_text(name: str) -> tuple[str, str]:
    """The TOML text and source of the built-in scene ``name``; SceneError listing the
    built-in names for another name."""
    names = builtin_scene_names()
    here = _exists_here(name)
    if name not in names:
        how = (
            f" ./{name} is a {here} here: write ./{name} for a scene file."
            if here == "file"
            else " A scene file is given by its path (ending .toml, or with a folder: ./NAME)."
        )
        raise SceneError(unknown_key_message(name, names, "scene") + how)
    if here == "file":
        warnings.warn(
            f"./{name} exists; {name!r} is the built-in scene; write ./{name} to use the file",
            SceneNameWarning,
            stacklevel=3,
        )
    elif here == "folder":
        warnings.warn(
            f"./{name} (a folder) exists; {name!r} is the built-in scene",
            SceneNameWarning,
            stacklevel=3,
        )
    text = resources.files(__package__).joinpath(f"{name}.toml").read_text("utf-8")
    return text, f"builtin:{name}"


def _read_scene_file(path: Path) -> tuple[str, str]:
    """The text and source of a scene file, read as UTF-8; SceneError naming the file."""
    shown = str(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SceneError(f"scene file {shown!r} not found") from None
    except (OSError, ValueError) as exc:
        raise SceneError(f"scene file {shown!r}: {getattr(exc, 'strerror', None) or exc}") from None
    if stat.S_ISDIR(info.st_mode):
        raise SceneError(f"scene file {shown!r} is a folder, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise SceneError(f"scene file {shown!r} is not a regular file")
    if info.st_size > MAX_SCENE_FILE_BYTES:
        raise SceneError(
            f"scene file {shown!r} is {info.st_size:,} bytes; a scene file is at most "
            f"{MAX_SCENE_FILE_BYTES // 2**20} MiB of TOML"
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"scene file {shown!r} cannot be read: {exc.strerror or exc}") from None
    try:
        return raw.decode("utf-8"), shown
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise SceneError(
            f"{shown}: not a UTF-8 text file (byte 0x{raw[exc.start]:02x} on line {line}); "
            f"save the scene as UTF-8"
        ) from None


_AT_LINE = re.compile(r"\s*\(at line (\d+), column \d+\)$")
_AT_END = re.compile(r"\s*\(at end of document\)$")
_TWICE = re.compile(r"^Cannot declare \((.*)\) twice$")


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    """The parsed scene; SceneError naming the file, the line and, where a key or table is
    given twice, its name."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {_toml_problem(str(exc), text)}") from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise SceneError(
            f"{source}: not valid as a scene: arrays or tables nested too deeply (a scene "
            f"nests a few levels)"
        ) from None


def _toml_problem(message: str, text: str) -> str:
    """tomllib's message, with the key or table it is about and the line's text: its
    'Cannot overwrite a value (at line 15, column 16)' names neither."""
    lines = text.splitlines()
    at = _AT_LINE.search(message)
    if at:
        n = int(at.group(1))
    elif _AT_END.search(message):
        n = max((i + 1 for i, line in enumerate(lines) if line.strip()), default=1)
    else:
        return message
    what = (_AT_LINE.sub("", message) if at else _AT_END.sub("", message)).strip()
    line = lines[n - 1].strip() if 0 < n <= len(lines) else ""
    shown = line if len(line) <= 60 else line[:57] + "..."
    twice = _TWICE.match(what)
    if twice:
        table = ".".join(part.strip().strip("'\"") for part in twice.group(1).split(",") if part)
        return f"the table [{table}] is declared twice (line {n}: {shown!r})"
    if what == "Cannot overwrite a value" and "=" in line:
        key = line.split("=", 1)[0].strip()
        return f"the key {key!r} is given twice (line {n}: {shown!r})"
    return f"{what} (line {n}: {shown!r})" if at else f"{what} (at the end of the file)"
