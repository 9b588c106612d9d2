"""The viewer runner's side of a session: :class:`SessionRecorder` writes the lines (the format
is described in :mod:`hybridfluid.session`, each kind's fields in
:data:`~hybridfluid.session.kinds.LINE_KINDS`).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from .kinds import SESSION_FORMAT, SESSION_SUFFIX, SESSION_VERSION, line_text, scene_fields

if TYPE_CHECKING:
    from ..simulation import Simulation

HISTORY_LIMIT_BYTES = 1 << 30
"""The most history (lines since the last reset) the runner keeps on disk for a later
Record; past it the history is dropped and Record asks for a reset first."""


class RecordingError(ValueError):
    """Recording cannot start, stop or go on (already recording, a folder that cannot be
    written, ...); the message says why, for the viewer's error reply."""


class SessionRecorder:
    """The viewer runner's log: every line of the current run (since its last reset or scene
    load) in a temporary history file, and while recording, the session file as well.

    Used by one thread, the simulation's: :meth:`log` stamps a line with the simulation's
    step count and time (or the ``stamp`` given) and writes it. :meth:`start` writes the
    header and the history into a new file in ``record_dir`` (named after the scene and the
    local time), then the ``record start`` line; :meth:`stop` the ``record stop`` line, and
    closes it. A write that fails stops the recording (:class:`RecordingError` from
    :meth:`log`); the simulation goes on.
    """

    def __init__(
        self, record_dir: str | os.PathLike[str], *, history_limit: int = HISTORY_LIMIT_BYTES
    ) -> None:
        self.record_dir = Path(record_dir)
        self.history_limit = history_limit
        self.path: Path | None = None
        """The session file being written; None when not recording."""
        self.last_path: Path | None = None
        """The last session file finished."""
        self.lines = 0
        """Lines written to the session file being (or last) written."""
        self._file: IO[str] | None = None
        self._history: IO[str] | None = None
        self._history_bytes = 0
        self._history_lines = 0
        self._history_lost: str | None = None
        self._run: dict[str, Any] = {}

    @property
    def active(self) -> bool:
        """Whether a session file is being written."""
        return self._file is not None

    def new_run(self, sim: Simulation) -> None:
        """A run starts from the scene's initial state (construction, reset, scene load): the
        history restarts empty, and a later recording's header describes ``sim``."""
        self._run = scene_fields(sim)
        self._history_bytes = self._history_lines = 0
        self._history_lost = None
        if self._history is not None:
            try:
                self._history.seek(0)
                self._history.truncate()
            except OSError as exc:
                self._lose_history(f"the history file failed: {exc.strerror or exc}")

    def log(
        self, kind: str, sim: Simulation, *, stamp: tuple[int, float] | None = None, **fields: Any
    ) -> None:
        """Write one line (to the history, and to the session file while recording)."""
        step, t = stamp if stamp is not None else (sim.steps, sim.time)
        line = line_text(kind, fields, stamp=(step, t)) + "\n"
        self._keep(line)
        self._write(line)

    def start(self, sim: Simulation) -> Path:
        """Open a new session file: header, the run so far, ``record start``."""
        if self._file is not None:
            raise RecordingError(f"already recording to {self.path}")
        if self._history_lost is not None:
            raise RecordingError(
                f"cannot record this run: {self._history_lost}; press Reset (the replay starts "
                f"from the scene's initial state), then Record"
            )
        path, f = self._create(sim.scene.name)
        try:
            header = {
                "format": SESSION_FORMAT,
                "version": SESSION_VERSION,
                "hybridfluid": _package_version(),
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
                **self._run,
            }
            f.write(line_text("header", header, stamp=None) + "\n")
            lines = 1
            if self._history is not None:
                self._history.flush()
                self._history.seek(0)
                shutil.copyfileobj(self._history, f)
                self._history.seek(0, os.SEEK_END)
                lines += self._history_lines
            f.flush()
        except OSError as exc:
            f.close()
            with contextlib.suppress(OSError):
                path.unlink()
            raise RecordingError(f"cannot write {path}: {exc.strerror or exc}") from None
        self._file, self.path, self.lines = f, path, lines
        self._write(_record_line(sim, "start"))
        return path

    def stop(self, sim: Simulation) -> Path:
        """Write ``record stop``, flush to disk, close; returns the file's path."""
        if self._file is None:
            raise RecordingError("not recording")
        path = self.path
        self._write(_record_line(sim, "stop"))
        self._close()
        assert path is not None
        return path

    def close(self, sim: Simulation) -> None:
        """End everything (the runner stops): the recording, if any, and the history."""
        if self._file is not None:
            with contextlib.suppress(RecordingError):
                self.stop(sim)
        if self._history is not None:
            with contextlib.suppress(OSError):
                self._history.close()
            self._history = None

    # --- internals ------------------------------------------------------------------------

    def _keep(self, line: str) -> None:
        """Append to the history (a temporary file, deleted on close). A reset or scene
        line goes there too; new_run() empties the history right after it."""
        if self._history_lost is not None:
            return
        size = len(line)
        if self._history_bytes + size > self.history_limit:
            self._lose_history(
                f"its history since the last reset passed {self.history_limit >> 20} MiB"
            )
            return
        try:
            if self._history is None:
                # kept open for the runner's life (closed by close()), not a with block
                self._history = tempfile.TemporaryFile(  # noqa: SIM115
                    "w+", encoding="utf-8", newline="\n", prefix="hybridfluid-history-"
                )
            self._history.write(line)
        except OSError as exc:
            self._lose_history(f"the history file failed: {exc.strerror or exc}")
            return
        self._history_bytes += size
        self._history_lines += 1

    def _lose_history(self, why: str) -> None:
        self._history_lost = why
        self._history_bytes = self._history_lines = 0
        if self._history is not None:
            with contextlib.suppress(OSError):
                self._history.close()
            self._history = None

    def _write(self, line: str) -> None:
        f = self._file
        if f is None:
            return
        if not line.endswith("\n"):
            line += "\n"
        try:
            f.write(line)
            f.flush()  # line by line: a crash leaves a readable prefix
        except OSError as exc:
            path = self.path
            self._close()
            raise RecordingError(
                f"recording stopped: cannot write {path}: {exc.strerror or exc}"
            ) from None
        self.lines += 1

    def _close(self) -> None:
        f, self._file = self._file, None
        self.last_path, self.path = self.path, None
        if f is None:
            return
        with contextlib.suppress(OSError):
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(OSError):
            f.close()

    def _create(self, scene_name: str) -> tuple[Path, IO[str]]:
        folder = self.record_dir
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(
                f"cannot create the session folder {folder}: {exc.strerror or exc}"
            ) from None
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", scene_name).strip("._") or "session"
        stem = f"{safe}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
        for k in range(1, 1000):
            path = (folder / f"{stem}{'' if k == 1 else f'-{k}'}{SESSION_SUFFIX}").absolute()
            try:
                return path, open(path, "x", encoding="utf-8", newline="\n")  # noqa: SIM115
            except FileExistsError:
                continue
            except OSError as exc:
                raise RecordingError(f"cannot create {path}: {exc.strerror or exc}") from None
        raise RecordingError(f"cannot create a session file in {folder}: too many named {stem}")


def _record_line(sim: Simulation, action: str) -> str:
    """The ``record start`` or ``record stop`` line (never kept in the history)."""
    return line_text("record", {"action": action}, stamp=(sim.steps, sim.time))


def _package_version() -> str:
    from .. import __version__

    return __version__
