"""Session files: what a live viewer session did to its simulation, recorded so that
``hybridfluid replay`` (:mod:`hybridfluid.replay`) can run it again, headless.

A session file is JSON Lines (UTF-8, one JSON object a line), appended and flushed line by
line while the viewer records, so that a crash leaves a readable prefix. Line 1 is the
header; the scene is the full resolved scene as TOML, ``[derived]`` included::

    {"kind": "header", "format": "hybridfluid-session", "version": 1, "hybridfluid": "0.1.0",
     "created": "2025-05-01T12:00:00+00:00", "backend": "numba", "precision": "f32",
     "particles": 1536, "spacing": 0.0229, "scene": "name = \\"dam_break\\"\\n..."}

Every later line is one thing the viewer's runner did to the simulation, stamped with the
step count ``step`` and the simulated time ``t`` (s) at which it applied it. The runner
applies everything between two batches of substeps, so the stamp is exact: the state after
the batch that ended there::

    batch       {n, end_step, end_t, outcome, digest}   a batch of n substeps (outcome ok,
                                                        blew_up or failed), then a frame;
                                                        digest: CRC-32 of pos, then of vel
    set_params  {params}                                the values now in force
    push        {origin, direction, velocity, radius, depth}
                                                        as Simulation.push received them
                                                        (velocity x pointer_strength)
    control     {action: start|pause|step}              (a step's batch follows it)
    reset       {}
    scene       {scene, particles, spacing, backend, precision}   a scene or count switch
    record      {action: start|stop}

For example::

    {"kind": "batch", "step": 0, "t": 0.0, "n": 4, "end_step": 4,
     "end_t": 0.016666666666666666, "outcome": "ok", "digest": "5d1c1a0e9f0b3c72"}
    {"kind": "record", "step": 4, "t": 0.016666666666666666, "action": "start"}
    {"kind": "push", "step": 4, "t": 0.016666666666666666, "origin": [0.15, 0.79, 0.2],
     "direction": [0.0, -1.0, 0.0], "velocity": [3.0, 0.0, 0.0], "radius": 0.09,
     "depth": null}

A replay starts from the scene's initial state, so the lines before ``record start`` are the
run's history since its last reset or scene load (the runner keeps it, in a temporary file,
so that Record can be pressed at any moment); the frames that matter are those after it.
:func:`read_session` checks every line (JSON, kind, fields, ranges, and that each stamp
follows from the lines before it) and names the line of the first problem.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import tempfile
import tomllib
import zlib
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from .params import PARAM_SPECS, ParamError, validate_value
from .scenes import Scene, SceneError, scene_from_dict

if TYPE_CHECKING:
    from .simulation import Simulation
    from .state import ParticleState

__all__ = [
    "HISTORY_LIMIT_BYTES",
    "SESSION_FORMAT",
    "SESSION_SUFFIX",
    "SESSION_VERSION",
    "RecordingError",
    "Session",
    "SessionError",
    "SessionRecord",
    "SessionRecorder",
    "read_session",
    "scene_fields",
    "state_digest",
]

SESSION_FORMAT = "hybridfluid-session"
SESSION_VERSION = 1
SESSION_SUFFIX = ".session.jsonl"
MAX_LINE_BYTES = 4 << 20
"""A line longer than this is refused (a header with a large scene is a few kB)."""
HISTORY_LIMIT_BYTES = 1 << 30
"""The most history (lines since the last reset) the runner keeps on disk for a later
Record; past it the history is dropped and Record asks for a reset first."""

KINDS = ("header", "batch", "set_params", "push", "control", "reset", "scene", "record")
OUTCOMES = ("ok", "blew_up", "failed")
CONTROL_ACTIONS = ("start", "pause", "step")
RECORD_ACTIONS = ("start", "stop")


class SessionError(ValueError):
    """A session file that cannot be replayed; the message names the file and the line."""


class RecordingError(ValueError):
    """Recording cannot start, stop or go on (already recording, a folder that cannot be
    written, ...); the message says why, for the viewer's error reply."""


def state_digest(state: ParticleState) -> str:
    """CRC-32 of the positions' bytes, then of the velocities' (16 hex digits): the replay
    compares it after each batch to tell that it reproduces the live run bit for bit."""
    pos = state.pos if state.pos.flags.c_contiguous else state.pos.copy()
    vel = state.vel if state.vel.flags.c_contiguous else state.vel.copy()
    return f"{zlib.crc32(pos):08x}{zlib.crc32(vel):08x}"


def scene_fields(sim: Simulation) -> dict[str, Any]:
    """What a header or a scene line says about the simulation's scene."""
    return {
        "backend": sim.backend_name,
        "precision": sim.params.precision,
        "particles": sim.n,
        "spacing": sim.spacing,
        "scene": sim.scene.to_toml(derived=sim.derived),
    }


def _json_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _dumps(record: dict[str, Any]) -> str:
    # allow_nan=False: a NaN would make the line unreadable for strict JSON parsers
    return json.dumps(record, allow_nan=False, separators=(", ", ": "))


# --- recording -------------------------------------------------------------------------------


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
        record = {"kind": kind, "step": int(step), "t": float(t)}
        record.update({k: _json_value(v) for k, v in fields.items()})
        line = _dumps(record) + "\n"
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
                "kind": "header",
                "format": SESSION_FORMAT,
                "version": SESSION_VERSION,
                "hybridfluid": _package_version(),
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
                **self._run,
            }
            f.write(_dumps(header) + "\n")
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
        self._write(_dumps({"kind": "record", "step": sim.steps, "t": sim.time, "action": "start"}))
        return path

    def stop(self, sim: Simulation) -> Path:
        """Write ``record stop``, flush to disk, close; returns the file's path."""
        if self._file is None:
            raise RecordingError("not recording")
        path = self.path
        self._write(_dumps({"kind": "record", "step": sim.steps, "t": sim.time, "action": "stop"}))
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


def _package_version() -> str:
    from . import __version__

    return __version__


# --- reading ---------------------------------------------------------------------------------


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


class _FieldError(Exception):
    """A field problem, turned into a SessionError with the line by the reader."""


def _get(rec: dict, key: str) -> Any:
    if key not in rec:
        raise _FieldError(f"{key} is missing")
    return rec[key]


def _int(rec: dict, key: str, low: int = 0) -> int:
    value = _get(rec, key)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise _FieldError(f"{key} = {value!r}: expected a whole number >= {low}")
    return value


def _number(rec: dict, key: str, *, positive: bool = False, nullable: bool = False) -> Any:
    value = _get(rec, key)
    if value is None and nullable:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _FieldError(f"{key} = {value!r}: expected a finite number")
    if positive and not value > 0:
        raise _FieldError(f"{key} = {value!r}: expected a number > 0")
    return float(value)


def _vec3(rec: dict, key: str, *, nonzero: bool = False) -> list[float]:
    value = _get(rec, key)
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in value)
        or not all(math.isfinite(c) for c in value)
    ):
        raise _FieldError(f"{key} = {value!r}: expected three finite numbers [x, y, z]")
    if nonzero and not any(value):
        raise _FieldError(f"{key}: must not be the zero vector")
    return [float(c) for c in value]


def _choice(rec: dict, key: str, choices: tuple[str, ...]) -> str:
    value = _get(rec, key)
    if value not in choices:
        raise _FieldError(f"{key} = {value!r}: expected one of {', '.join(choices)}")
    return value


def _scene(text: Any, where: str) -> Scene:
    if not isinstance(text, str):
        raise _FieldError("scene: expected the scene as TOML text")
    try:
        return scene_from_dict(tomllib.loads(text), source=where)
    except tomllib.TOMLDecodeError as exc:
        raise _FieldError(f"scene: not valid TOML: {exc}") from None
    except RecursionError:
        raise _FieldError("scene: not valid TOML: nested too deeply") from None
    except SceneError as exc:
        raise _FieldError(f"scene: {exc}") from None


def _params(rec: dict) -> dict[str, Any]:
    params = _get(rec, "params")
    if not isinstance(params, dict) or not params:
        raise _FieldError("params: expected a non-empty object of parameter: value")
    out = {}
    for name, value in params.items():
        spec = PARAM_SPECS.get(name)
        if spec is None or not spec.live:
            raise _FieldError(f"params: {name!r} is not a live parameter")
        try:
            out[name] = validate_value(name, value)
        except ParamError as exc:
            raise _FieldError(f"params: {exc}") from None
    return out


_SCENE_KEYS = ("backend", "precision", "particles", "spacing", "scene")
_FIELDS: dict[str, tuple[str, ...]] = {
    "header": ("format", "version", "hybridfluid", "created", *_SCENE_KEYS),
    "batch": ("n", "end_step", "end_t", "outcome", "digest"),
    "set_params": ("params",),
    "push": ("origin", "direction", "velocity", "radius", "depth"),
    "control": ("action",),
    "reset": (),
    "scene": _SCENE_KEYS,
    "record": ("action",),
}


def _check_scene_fields(rec: dict, where: str) -> tuple[dict[str, Any], Scene]:
    backend = _get(rec, "backend")
    if not isinstance(backend, str) or not backend:
        raise _FieldError(f"backend = {backend!r}: expected a backend name")
    out = {
        "backend": backend,
        "precision": _choice(rec, "precision", ("f32", "f64")),
        "particles": _int(rec, "particles", 1),
        "spacing": _number(rec, "spacing", positive=True),
    }
    scene = _scene(_get(rec, "scene"), where)
    out["scene"] = rec["scene"]
    return out, scene


def _check_fields(kind: str, rec: dict, where: str) -> tuple[dict[str, Any], Scene | None]:
    """The fields of a line after its stamp, checked; raises _FieldError."""
    extra = sorted(set(rec) - {"kind", "step", "t", *_FIELDS[kind]})
    if extra:
        raise _FieldError(f"unknown field(s) {', '.join(extra)}")
    if kind == "batch":
        outcome = _choice(rec, "outcome", OUTCOMES)
        digest = _get(rec, "digest")
        if digest is not None and not (
            isinstance(digest, str) and re.fullmatch(r"[0-9a-f]{16}", digest)
        ):
            raise _FieldError(f"digest = {digest!r}: expected 16 hex digits or null")
        out = {
            "n": _int(rec, "n", 1),
            "end_step": _int(rec, "end_step"),
            "end_t": _number(rec, "end_t"),
            "outcome": outcome,
            "digest": digest,
        }
        return out, None
    if kind == "set_params":
        return {"params": _params(rec)}, None
    if kind == "push":
        return {
            "origin": _vec3(rec, "origin"),
            "direction": _vec3(rec, "direction", nonzero=True),
            "velocity": _vec3(rec, "velocity"),
            "radius": _number(rec, "radius", positive=True),
            "depth": _number(rec, "depth", positive=True, nullable=True),
        }, None
    if kind == "control":
        return {"action": _choice(rec, "action", CONTROL_ACTIONS)}, None
    if kind == "reset":
        return {}, None
    if kind == "scene":
        return _check_scene_fields(rec, where)
    return {"action": _choice(rec, "action", RECORD_ACTIONS)}, None  # record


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
            step = _int(rec, "step")
            t = _number(rec, "t")
            fields, rec_scene = _check_fields(kind, rec, f"{name}:{number}")
        except _FieldError as exc:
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
        if rec.get("format") != SESSION_FORMAT:
            raise _FieldError(f"format = {rec.get('format')!r}: expected {SESSION_FORMAT!r}")
        version = _int(rec, "version", 1)
        if version > SESSION_VERSION:
            raise _FieldError(
                f"version {version}: written by a newer hybridfluid (this one reads version "
                f"{SESSION_VERSION}); upgrade to replay it"
            )
        extra = sorted(set(rec) - {"kind", *_FIELDS["header"]})
        if extra:
            raise _FieldError(f"unknown field(s) {', '.join(extra)}")
        fields, scene = _check_scene_fields(rec, f"{name}:1")
        for key in ("hybridfluid", "created"):
            if not isinstance(_get(rec, key), str):
                raise _FieldError(f"{key}: expected a string")
    except _FieldError as exc:
        raise SessionError(f"{name}: line 1: header: {exc}") from None
    return {
        **fields,
        "version": version,
        "hybridfluid": rec["hybridfluid"],
        "created": rec["created"],
    }, scene
