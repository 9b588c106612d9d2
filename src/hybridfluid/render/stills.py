"""A folder of PNG stills and its options record (``render.json``): a rerun with the same
options keeps the PNGs already there, one with other options removes them first."""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any

from hybridfluid.io.atomic import is_tmp_name, write_json

from .options import RenderError, RenderOptions
from .run_folder import RunInfo

#: The options record beside the stills; its ``version`` changes when the picture would.
OPTIONS_NAME = "render.json"
OPTIONS_VERSION = 2  # 2: the look (the surface by default)
_PNG_RE = re.compile(r"^frame_(\d{6,})\.png$")


def stills_record(options: RenderOptions, run: RunInfo, value_range: tuple[float, float]) -> dict:
    """The options record of a stills folder: whatever decides the pixels."""
    return {
        "version": OPTIONS_VERSION,
        "width": options.width,
        "height": options.height,
        "look": options.look,
        "color_by": options.color_by,
        "color_range": list(value_range),
        "camera": asdict(options.camera),
        "run": run.identity,
    }


def _existing_pngs(folder: Path) -> dict[int, Path]:
    found = {}
    for entry in os.scandir(folder):
        match = _PNG_RE.match(entry.name)
        if match and entry.is_file():
            found[int(match.group(1))] = Path(entry.path)
    return found


def prepare_stills(out: Path, record: dict, *, overwrite: bool, note: Any) -> dict[int, Path]:
    """Make ``out`` ready for stills with ``record``'s options; the PNGs that can be kept."""
    out.mkdir(parents=True, exist_ok=True)
    for entry in os.scandir(out):  # leftovers of an interrupted render
        if is_tmp_name(entry.name) and entry.is_file():
            Path(entry.path).unlink(missing_ok=True)
    existing = _existing_pngs(out)
    record_path = out / OPTIONS_NAME
    old = None
    if record_path.is_file():
        try:
            old = json.loads(record_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = None
    if existing and old is None and not overwrite:
        raise RenderError(
            f"--out {str(out)!r} holds {len(existing)} frame PNG(s) without a readable "
            f"{OPTIONS_NAME} (not stills of this command): choose another folder or pass "
            "--overwrite to replace them"
        )
    # same options (a JSON round trip: tuples become lists): keep what is there
    if old == json.loads(json.dumps(record)) and not overwrite:
        return existing
    if existing:
        why = "--overwrite" if overwrite else "the options changed since they were rendered"
        note(f"removing the {len(existing)} PNG(s) in {out} ({why})")
    # the old PNGs go before the new record is written: an interruption in between leaves
    # the old record with fewer of its PNGs, never PNGs under a record they do not match
    for path in existing.values():
        path.unlink(missing_ok=True)
    write_json(record_path, record)
    return {}
