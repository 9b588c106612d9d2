"""Reading a session file back: :func:`read_session` checks every line (the format is described
in :mod:`hybridfluid.session`, each kind's fields in
:data:`~hybridfluid.session.kinds.LINE_KINDS`) and returns a :class:`Session`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..scenes import Scene
from .kinds import (
    KINDS,
    LINE_KINDS,
    MAX_LINE_BYTES,
    FieldError,
    SessionError,
    check_line,
    check_stamp,
)


@dataclass(frozen=True)
class SessionRecord:
    """One line of a session after the header: its number in the file (1-based), its kind,
    its stamp (``step``, ``t``) and its other fields, checked; a ``scene`` line's scene is
    in :attr:`scene`."""

    line: int
    kind: str
    step: int
    t: float
    fields: dict[str, Any]
    scene: Scene | None = None


@dataclass(frozen=True)
class Session:
    """A session file read and checked (:func:`read_session`)."""

    path: Path
    header: dict[str, Any]
    """The header's fields (``scene`` is the TOML text)."""
    scene: Scene
    """The header's scene: the run's, as of its last reset or scene load before Record."""
    records: tuple[SessionRecord, ...]
    complete: bool
    """Whether the file ends with its ``record stop`` line (False: read with partial=True)."""
    notes: tuple[str, ...] = field(default_factory=tuple)
    """What a partial read left out, in words."""

    @property
    def batches(self) -> int:
        """Number of batch lines (for a progress bar)."""
        return sum(1 for r in self.records if r.kind == "batch")


def read_session(path: str | os.PathLike[str], *, partial: bool = False) -> Session:
    """Read and check a session file; raises :class:`SessionError` naming the line.

    A session that was cut off (its last line has no end, or its ``record stop`` line is
    missing: the viewer was killed while recording) is refused unless ``partial``; then the
    whole lines before the cut are read, and :attr:`Session.notes` says what was left out.
    """
    path = Path(path)
    name = str(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"session file {name!r} not found") from None
    except OSError as exc:
        raise SessionError(f"cannot read session file {name!r}: {exc.strerror or exc}") from None
    if not data:
        raise SessionError(f"{name}: line 1: the file is empty, not a session")
    lines = data.split(b"\n")
    notes: list[str] = []
    if lines[-1] == b"":
        lines.pop()  # the file ends with a newline, as a whole session does
    else:
        cut = len(lines)
        if not partial:
            raise SessionError(
                f"{name}: line {cut}: the line is cut off (the file ends inside it: the "
                f"recording was interrupted); lines 1-{cut - 1} are whole: replay them with "
                f"--partial"
            )
        notes.append(f"line {cut} was cut off and is left out")
        lines.pop()
        if not lines:
            raise SessionError(f"{name}: line 1: cut off: nothing whole to replay")

    def bad(number: int, message: str) -> SessionError:
        return SessionError(f"{name}: line {number}: {message}")

    header: dict[str, Any] = {}
    scene: Scene | None = None
    records: list[SessionRecord] = []
    expected = (0, 0.0)  # the stamp the next line must carry
    started = stopped = False
    for number, raw in enumerate(lines, start=1):
        if len(raw) > MAX_LINE_BYTES:
            raise bad(number, f"longer than {MAX_LINE_BYTES} bytes")
        if stopped:
            raise bad(number, "a line after 'record stop', which ends a session")
        try:
            rec = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise bad(number, "not UTF-8 text") from None
        except (ValueError, RecursionError):
            raise bad(number, f"not valid JSON: {raw[:80]!r}") from None
        if not isinstance(rec, dict):
            raise bad(number, "expected a JSON object with a 'kind'")
        kind = rec.get("kind")
        if kind not in KINDS:
            raise bad(number, f"unknown kind {kind!r}: expected one of {', '.join(KINDS)}")
        if number == 1:
            if kind != "header":
                raise bad(1, f"expected the header (kind 'header'), not {kind!r}: not a session")
            header, scene = _read_header(rec, name)
            continue
        if kind == "header":
            raise bad(number, "a second header")
        try:
            step, t = check_stamp(rec)
            fields, rec_scene = check_line(kind, rec, f"{name}:{number}")
        except FieldError as exc:
            raise bad(number, f"{kind}: {exc}") from None
        if (step, t) != expected:
            raise bad(
                number,
                f"{kind} at step {step}, t = {t!r} s does not follow the lines before it "
                f"(they leave the simulation at step {expected[0]}, t = {expected[1]!r} s)",
            )
        if kind == "batch":
            expected = (fields["end_step"], fields["end_t"])
            if fields["outcome"] == "ok" and (fields["end_step"] != step + fields["n"]):
                raise bad(number, f"batch: end_step {fields['end_step']} is not step + n")
            if fields["outcome"] == "ok" and fields["digest"] is None:
                raise bad(number, "batch: a batch that went well needs its digest")
        elif kind in ("reset", "scene"):
            expected = (0, 0.0)
        elif kind == "record":
            if fields["action"] == "start":
                if started:
                    raise bad(number, "a second 'record start'")
                started = True
            else:
                if not started:
                    raise bad(number, "'record stop' before 'record start'")
                stopped = True
        records.append(SessionRecord(number, kind, step, t, fields, rec_scene))
    assert scene is not None
    if not started:
        raise bad(len(lines), "the session has no 'record start' line")
    if not stopped:
        if not partial:
            raise bad(
                len(lines),
                "the session ends without its 'record stop' line (the viewer stopped while "
                "recording, or the file was cut); replay what it holds with --partial",
            )
        notes.append(f"the session ends at line {len(lines)} without its 'record stop' line")
    return Session(path, header, scene, tuple(records), stopped, tuple(notes))


def _read_header(rec: dict, name: str) -> tuple[dict[str, Any], Scene]:
    try:
        return LINE_KINDS["header"].check(rec, f"{name}:1")
    except FieldError as exc:
        raise SessionError(f"{name}: line 1: header: {exc}") from None
