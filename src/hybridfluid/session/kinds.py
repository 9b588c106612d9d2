"""The kinds of session line in one table (:data:`LINE_KINDS`): the fields each one holds
after its stamp, in the order the recorder writes them, and the check the reader runs on them.
The format itself is described in :mod:`hybridfluid.session`.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ..params import PARAM_SPECS, ParamError, validate_value
from ..scenes import Scene, SceneError, scene_from_dict

if TYPE_CHECKING:
    from ..simulation import Simulation
    from ..state import ParticleState

SESSION_FORMAT = "hybridfluid-session"
SESSION_VERSION = 1
SESSION_SUFFIX = ".session.jsonl"
MAX_LINE_BYTES = 4 << 20
"""A line longer than this is refused (a header with a large scene is a few kB)."""

OUTCOMES = ("ok", "blew_up", "failed")
CONTROL_ACTIONS = ("start", "pause", "step")
RECORD_ACTIONS = ("start", "stop")


class SessionError(ValueError):
    """A session file that cannot be replayed; the message names the file and the line."""


class FieldError(Exception):
    """A field problem, turned into a SessionError with the line by the reader."""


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


SCENE_KEYS = ("backend", "precision", "particles", "spacing", "scene")
"""The fields of :func:`scene_fields`, in order: a header's last ones and a scene line's."""


def _json_value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def line_text(kind: str, fields: dict[str, Any], *, stamp: tuple[int, float] | None) -> str:
    """One session line as JSON text (no newline): ``kind``, the stamp (``step``, ``t``; None
    for the header, which has none), then the fields in :data:`LINE_KINDS`' order. Fields
    other than the kind's are a bug in the writer (TypeError)."""
    order = LINE_KINDS[kind].fields
    if set(fields) != set(order):
        raise TypeError(f"a {kind} line has the fields {', '.join(order)}, not {sorted(fields)}")
    record: dict[str, Any] = {"kind": kind}
    if stamp is not None:
        record.update(step=int(stamp[0]), t=float(stamp[1]))
    record.update({key: _json_value(fields[key]) for key in order})
    # allow_nan=False: a NaN would make the line unreadable for strict JSON parsers
    return json.dumps(record, allow_nan=False, separators=(", ", ": "))


# --- the checks of the reader ------------------------------------------------------------------


def _get(rec: dict, key: str) -> Any:
    if key not in rec:
        raise FieldError(f"{key} is missing")
    return rec[key]


def _int(rec: dict, key: str, low: int = 0) -> int:
    value = _get(rec, key)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise FieldError(f"{key} = {value!r}: expected a whole number >= {low}")
    return value


def _number(rec: dict, key: str, *, positive: bool = False, nullable: bool = False) -> Any:
    value = _get(rec, key)
    if value is None and nullable:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FieldError(f"{key} = {value!r}: expected a finite number")
    if positive and not value > 0:
        raise FieldError(f"{key} = {value!r}: expected a number > 0")
    return float(value)


def _vec3(rec: dict, key: str, *, nonzero: bool = False) -> list[float]:
    value = _get(rec, key)
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in value)
        or not all(math.isfinite(c) for c in value)
    ):
        raise FieldError(f"{key} = {value!r}: expected three finite numbers [x, y, z]")
    if nonzero and not any(value):
        raise FieldError(f"{key}: must not be the zero vector")
    return [float(c) for c in value]


def _choice(rec: dict, key: str, choices: tuple[str, ...]) -> str:
    value = _get(rec, key)
    if value not in choices:
        raise FieldError(f"{key} = {value!r}: expected one of {', '.join(choices)}")
    return value


def _scene(text: Any, where: str) -> Scene:
    if not isinstance(text, str):
        raise FieldError("scene: expected the scene as TOML text")
    try:
        return scene_from_dict(tomllib.loads(text), source=where)
    except tomllib.TOMLDecodeError as exc:
        raise FieldError(f"scene: not valid TOML: {exc}") from None
    except RecursionError:
        raise FieldError("scene: not valid TOML: nested too deeply") from None
    except SceneError as exc:
        raise FieldError(f"scene: {exc}") from None


def _params(rec: dict) -> dict[str, Any]:
    params = _get(rec, "params")
    if not isinstance(params, dict) or not params:
        raise FieldError("params: expected a non-empty object of parameter: value")
    out = {}
    for name, value in params.items():
        spec = PARAM_SPECS.get(name)
        if spec is None or not spec.live:
            raise FieldError(f"params: {name!r} is not a live parameter")
        try:
            out[name] = validate_value(name, value)
        except ParamError as exc:
            raise FieldError(f"params: {exc}") from None
    return out


def _check_scene_fields(rec: dict, where: str) -> tuple[dict[str, Any], Scene]:
    backend = _get(rec, "backend")
    if not isinstance(backend, str) or not backend:
        raise FieldError(f"backend = {backend!r}: expected a backend name")
    out = {
        "backend": backend,
        "precision": _choice(rec, "precision", ("f32", "f64")),
        "particles": _int(rec, "particles", 1),
        "spacing": _number(rec, "spacing", positive=True),
    }
    scene = _scene(_get(rec, "scene"), where)
    out["scene"] = rec["scene"]
    return out, scene


# Each check gets the line (a dict; its fields already held to the kind's) and where it is
# (``file:line``, for a scene's error messages), and returns the fields checked and the
# scene the line holds (None but for a header or a scene line); it raises FieldError.


def _check_header(rec: dict, where: str) -> tuple[dict[str, Any], Scene]:
    if rec.get("format") != SESSION_FORMAT:
        raise FieldError(f"format = {rec.get('format')!r}: expected {SESSION_FORMAT!r}")
    version = _int(rec, "version", 1)
    if version > SESSION_VERSION:
        raise FieldError(
            f"version {version}: written by a newer hybridfluid (this one reads version "
            f"{SESSION_VERSION}); upgrade to replay it"
        )
    extra = sorted(set(rec) - {"kind", *LINE_KINDS["header"].fields})
    if extra:
        raise FieldError(f"unknown field(s) {', '.join(extra)}")
    fields, scene = _check_scene_fields(rec, where)
    for key in ("hybridfluid", "created"):
        if not isinstance(_get(rec, key), str):
            raise FieldError(f"{key}: expected a string")
    return {
        **fields,
        "version": version,
        "hybridfluid": rec["hybridfluid"],
        "created": rec["created"],
    }, scene


def _check_batch(rec: dict, where: str) -> tuple[dict[str, Any], None]:
    outcome = _choice(rec, "outcome", OUTCOMES)
    digest = _get(rec, "digest")
    if digest is not None and not (
        isinstance(digest, str) and re.fullmatch(r"[0-9a-f]{16}", digest)
    ):
        raise FieldError(f"digest = {digest!r}: expected 16 hex digits or null")
    out = {
        "n": _int(rec, "n", 1),
        "end_step": _int(rec, "end_step"),
        "end_t": _number(rec, "end_t"),
        "outcome": outcome,
        "digest": digest,
    }
    return out, None


def _check_set_params(rec: dict, where: str) -> tuple[dict[str, Any], None]:
    return {"params": _params(rec)}, None


def _check_push(rec: dict, where: str) -> tuple[dict[str, Any], None]:
    return {
        "origin": _vec3(rec, "origin"),
        "direction": _vec3(rec, "direction", nonzero=True),
        "velocity": _vec3(rec, "velocity"),
        "radius": _number(rec, "radius", positive=True),
        "depth": _number(rec, "depth", positive=True, nullable=True),
    }, None


def _check_control(rec: dict, where: str) -> tuple[dict[str, Any], None]:
    return {"action": _choice(rec, "action", CONTROL_ACTIONS)}, None


def _check_reset(rec: dict, where: str) -> tuple[dict[str, Any], None]:
    return {}, None


def _check_record(rec: dict, where: str) -> tuple[dict[str, Any], None]:
    return {"action": _choice(rec, "action", RECORD_ACTIONS)}, None


@dataclass(frozen=True)
class LineKind:
    """One kind of session line: its fields after ``kind`` and the stamp (``step``, ``t``;
    the header has no stamp), in the order they are written, and the reader's check of
    them."""

    name: str
    fields: tuple[str, ...]
    check: Callable[[dict, str], tuple[dict[str, Any], Scene | None]]
    """``check(line, where)``: the fields checked, and the line's scene (header, scene) or
    None; raises :class:`FieldError`."""


LINE_KINDS: dict[str, LineKind] = {
    k.name: k
    for k in (
        LineKind(
            "header", ("format", "version", "hybridfluid", "created", *SCENE_KEYS), _check_header
        ),
        LineKind("batch", ("n", "end_step", "end_t", "outcome", "digest"), _check_batch),
        LineKind("set_params", ("params",), _check_set_params),
        LineKind("push", ("origin", "direction", "velocity", "radius", "depth"), _check_push),
        LineKind("control", ("action",), _check_control),
        LineKind("reset", (), _check_reset),
        LineKind("scene", SCENE_KEYS, _check_scene_fields),
        LineKind("record", ("action",), _check_record),
    )
}
"""Every kind of session line (the :mod:`hybridfluid.session` docstring's list, in its order,
the header first): the one table that the recorder writes by (:func:`line_text`), the reader
checks against (:func:`check_line`) and the replay dispatches on
(:data:`hybridfluid.replay.engine.ON_KIND`)."""
KINDS = tuple(LINE_KINDS)


def check_stamp(rec: dict) -> tuple[int, float]:
    """A line's stamp (``step``, ``t``), checked; raises FieldError."""
    return _int(rec, "step"), _number(rec, "t")


def check_line(kind: str, rec: dict, where: str) -> tuple[dict[str, Any], Scene | None]:
    """The fields of a line after its stamp, checked; raises FieldError."""
    extra = sorted(set(rec) - {"kind", "step", "t", *LINE_KINDS[kind].fields})
    if extra:
        raise FieldError(f"unknown field(s) {', '.join(extra)}")
    return LINE_KINDS[kind].check(rec, where)
