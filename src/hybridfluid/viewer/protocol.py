"""The viewer's wire protocol, both directions, in one place.

Two kinds of traffic share one WebSocket:

* **Frames** (server -> client, binary): latest-wins particle snapshots. A client that falls
  behind is sent the newest frame, never a queue of old ones. Layout, little-endian::

      header  FRAME_HEADER (64 bytes): magic b"HFF1", version, seq, n, time, box lo/hi,
              colour range, colour mode, flags
      pos     n x 3 uint16: positions quantised over the box, (x - lo) / (hi - lo) * 65535
      colour  n uint16: the colour scalar quantised over [c_lo, c_hi]

  8 bytes per particle (the target), 1 mm resolution in a 60 m box.

* **Events** (both ways, JSON text): reliable and ordered. Every client message is an object
  with a ``type`` and an optional ``id`` (echoed in the reply); :func:`parse_client_message`
  validates type, fields, ranges and size, and raises :class:`ProtocolError` with a message
  for the error reply. The server then goes on.

Client -> server events (the table :data:`COMMANDS`, which :func:`parse_client_message`
checks them against and the server dispatches on):

    hello       {version}                       first message; a wrong version gets an error
    set_params  {params: {name: value, ...}}    live parameters only, each validated
    control     {action: start|pause|step|reset}
    push        {origin, direction, velocity, dt}
                                                pointer forcing along a camera ray (world
                                                units; the server scales velocity by
                                                pointer_strength and uses pointer_radius);
                                                dt (optional, 0..1 s): the time the mouse
                                                took for this motion: the push acts at
                                                every batch for that long (SimRunner.push)
    load_scene  {scene, particles|null, params|null}
                                                a built-in scene, optionally resized, with
                                                params overriding its own (the reset-only
                                                ones too: the panel's "on Reset" values;
                                                live ones in their live range)
    fit         {}                              fit the particle count to this machine:
                                                measure the real-time factor live,
                                                rebuild the scene with the count that runs
                                                in real time, verify (SimRunner.fit); its
                                                ack comes when it is done
    view        {colour_by: speed|density|pressure|plain}   this client's colouring
    record      {action: start|stop}            start or finish a session file (the run
                                                since its last reset, then everything that
                                                changes the simulation; see
                                                hybridfluid.session); one for all clients
    ping        {t}                             answered by pong {t} (latency probe)

Server -> client events (:func:`event`):

    welcome     {version, scene, params, specs, scenes, running, recording,
                 token_required}
                scene = {name, description, particles, n, lo, hi, spacing, obstacles,
                         periodic}: built by :func:`scene_info` (the one definition)
                obstacles = [{shape: "box", lo, hi} | {shape: "sphere", center, radius}]:
                the scene's static solids (m); periodic = [bool, bool, bool]: the axes
                x, y, z along which the box wraps around (no walls there)
                recording = {active, path, lines}: the session file being written, or
                the last one finished (path null before the first)
    scene       {scene, params, running}        after load_scene / reset, to every client
    params      {params, changed: [names]}      after any set_params, to every client
    status      {running, time, steps, steps_per_s, frames_per_s, rtf, density_error,
                 density_error_max, n, batch_s, compile, pushes_waiting, warnings,
                 clients}
                                                a few times a second, to every client;
                                                density errors are fractions (mean, max);
                                                batch_s: seconds the batch of substeps in
                                                progress has run (0 between batches), its
                                                kernel compiles not counted; compile =
                                                {active, current, current_s, kernels,
                                                recent, elapsed_s, warming};
                                                pushes_waiting: pushes queued while paused,
                                                applied by the next Start or Step;
                                                warnings: [{problem, message}] in force
    compile     {phase, kernel, seconds, kernels, done}
                                                Numba compiling the kernels: phase
                                                kernel_start / kernel_done (kernel: its
                                                name, seconds: its compile time), then
                                                ready (done: every name compiled) after
                                                the warm-up before the first step
    fit         {phase, ...}                    a fit to the machine: measuring / verifying
                                                {n, n_from, rtf_from, measure_s, why}, then
                                                done / stopped {n_from, n_to, rtf_from,
                                                rtf_to, ok, message, why, history}
    blowup      {message, cause, step, time}    the simulation paused itself
    warning     {problem, active, message}      a broken set-up (problem: density or
                                                stability) out of bounds for seconds,
                                                the message naming the parameter to
                                                change; active false: it is over
    recording   {active, path, lines, time, steps, error}
                                                recording started or stopped, to every
                                                client; path: the session file (absolute);
                                                error: why it stopped by itself (a write
                                                failed), else null
    error       {message, ref}                  reply to a message that was refused (ref
                                                null: the simulation itself failed, or the
                                                message had no readable id), or dropped (more
                                                than the server's rate limit: 200 a second,
                                                bursts of 400)
    ack         {ref}                           reply to an accepted message that has an id,
                                                sent once the simulation has applied it
                                                (within a substep of its arrival)
    pong        {t}

HTTP: ``GET /?token=T`` sets the ``hf_token_PORT`` cookie and redirects to ``/``; every other
request (the page, ``/static/...``, the ``/ws`` WebSocket) needs that cookie or ``?token=T``,
and the WebSocket's Origin must be the page's own.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..params import PARAM_SPECS, ParamError, as_number, validate_value

__all__ = [
    "COLOUR_MODES",
    "COMMANDS",
    "CONTROL_ACTIONS",
    "FRAME_HEADER",
    "MAX_MESSAGE_BYTES",
    "OBSTACLE_SHAPES",
    "PROTOCOL_VERSION",
    "RECORD_ACTIONS",
    "SCENE_INFO_KEYS",
    "Command",
    "DecodedFrame",
    "ProtocolError",
    "decode_frame",
    "encode_frame",
    "error_event",
    "event",
    "obstacle_info",
    "parse_client_message",
    "scene_info",
]

PROTOCOL_VERSION = 1
MAGIC = b"HFF1"
MAX_MESSAGE_BYTES = 16 * 1024
"""Client messages larger than this are refused before they are parsed."""
COLOUR_MODES = ("speed", "density", "pressure", "plain")
CONTROL_ACTIONS = ("start", "pause", "step", "reset")
RECORD_ACTIONS = ("start", "stop")
MAX_PARTICLES = 2_000_000
"""The most particles the viewer's particle-count control may ask for."""
MAX_PUSH_DT_S = 1.0
"""The longest mouse motion one push may stand for, s (the page sends one at least every
200 ms while the mouse moves)."""

# magic, version, flags, seq, n, time, lo[3], hi[3], c_lo, c_hi, colour mode, padding
FRAME_HEADER = struct.Struct("<4sHHIId3f3fffB7x")
"""Offsets: magic 0, version 4, flags 6, seq 8, n 12, time 16 (f64), lo 24, hi 36, c_lo 48,
c_hi 52, colour mode 56; 64 bytes in all (the page's decoder uses the same offsets)."""


class ProtocolError(ValueError):
    """A client message that cannot be accepted; the text goes back in an error event."""


# --- frames -------------------------------------------------------------------------------


def colour_scalar(mode: str, v: np.ndarray, rho: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The per-particle value a colour mode shows (float32)."""
    if mode == "speed":
        return np.sqrt((v.astype(np.float32) ** 2).sum(axis=1))
    if mode == "density":
        return rho.astype(np.float32)
    if mode == "pressure":
        return p.astype(np.float32)
    return np.zeros(len(rho), dtype=np.float32)


def _quantise(values: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray:
    span = np.maximum(np.asarray(hi, np.float32) - np.asarray(lo, np.float32), 1e-30)
    u = (values - np.asarray(lo, np.float32)) / span
    return np.clip(np.rint(u * 65535.0), 0, 65535).astype("<u2")


def encode_frame(
    *,
    seq: int,
    time: float,
    x: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    colour: np.ndarray,
    colour_mode: str,
    flags: int = 0,
) -> bytes:
    """One binary frame: positions ``x`` (N, 3) quantised over the box, ``colour`` (N,) over
    its own 1st..99th percentile range (so that one splash does not wash out the rest)."""
    n = int(x.shape[0])
    if n and colour_mode != "plain":
        c_lo, c_hi = (float(c) for c in np.percentile(colour, [1.0, 99.0]))
        if not c_hi > c_lo:
            c_hi = c_lo + 1.0
    else:
        c_lo, c_hi = 0.0, 1.0
    header = FRAME_HEADER.pack(
        MAGIC,
        PROTOCOL_VERSION,
        flags,
        seq & 0xFFFFFFFF,
        n,
        float(time),
        *(float(v) for v in lo),
        *(float(v) for v in hi),
        c_lo,
        c_hi,
        COLOUR_MODES.index(colour_mode),
    )
    pos = _quantise(x.astype(np.float32, copy=False), lo, hi)
    col = _quantise(colour.astype(np.float32, copy=False), c_lo, c_hi)
    return header + pos.tobytes() + col.tobytes()


@dataclass(frozen=True)
class DecodedFrame:
    """A frame read back (for tests and tools): positions dequantised to metres."""

    seq: int
    time: float
    x: np.ndarray
    colour: np.ndarray
    colour_mode: str
    lo: np.ndarray
    hi: np.ndarray
    flags: int


def decode_frame(data: bytes) -> DecodedFrame:
    """Inverse of :func:`encode_frame` (up to quantisation: 1/65535 of the box)."""
    if len(data) < FRAME_HEADER.size:
        raise ProtocolError("frame shorter than its header")
    magic, version, flags, seq, n, time, *rest = FRAME_HEADER.unpack_from(data)
    if magic != MAGIC or version != PROTOCOL_VERSION:
        raise ProtocolError(f"not a version-{PROTOCOL_VERSION} frame")
    lo, hi = np.array(rest[0:3]), np.array(rest[3:6])
    c_lo, c_hi, mode = rest[6], rest[7], rest[8]
    if len(data) != FRAME_HEADER.size + 8 * n:
        raise ProtocolError(f"frame of {len(data)} bytes does not hold {n} particles")
    off = FRAME_HEADER.size
    q = np.frombuffer(data, dtype="<u2", count=3 * n, offset=off).reshape(n, 3)
    c = np.frombuffer(data, dtype="<u2", count=n, offset=off + 6 * n)
    x = lo + q.astype(np.float64) / 65535.0 * (hi - lo)
    colour = c_lo + c.astype(np.float64) / 65535.0 * (c_hi - c_lo)
    return DecodedFrame(seq, time, x, colour, COLOUR_MODES[mode], lo, hi, flags)


# --- the scene object of the welcome and scene events ---------------------------------------

SCENE_INFO_KEYS = (
    "name",
    "description",
    "particles",
    "n",
    "lo",
    "hi",
    "spacing",
    "obstacles",
    "periodic",
)
"""The keys of the ``scene`` object, in order (:func:`scene_info`)."""
OBSTACLE_SHAPES = {"box": ("lo", "hi"), "sphere": ("center", "radius")}
"""Each obstacle shape and its fields (besides ``shape``), as the scene files write them."""


def _is_number(c: Any) -> bool:
    return isinstance(c, int | float | np.number) and not isinstance(c, bool | np.bool_)


def _info_vec3(where: str, value: Any) -> list[float]:
    if (
        isinstance(value, str | bytes)
        or not hasattr(value, "__len__")
        or len(value) != 3
        or not all(_is_number(c) for c in value)
    ):
        raise ValueError(f"{where}: expected three numbers [x, y, z], not {value!r}")
    out = [float(c) for c in value]
    if not all(math.isfinite(c) for c in out):
        raise ValueError(f"{where}: every component must be finite, not {out}")
    return out


def obstacle_info(obstacles: Any) -> list[dict[str, Any]]:
    """The ``obstacles`` list of the ``scene`` object: each one ``{shape: "box", lo, hi}`` or
    ``{shape: "sphere", center, radius}`` (m), from :class:`~hybridfluid.scenes.Obstacle`
    objects or from mappings with the same fields (a scene file's ``[[obstacle]]`` tables);
    raises ValueError naming the obstacle and field that cannot be drawn."""
    out = []
    for i, ob in enumerate(obstacles):
        where = f"obstacles[{i}]"

        def get(key: str, ob: Any = ob, where: str = where) -> Any:
            value = ob.get(key) if isinstance(ob, dict) else getattr(ob, key, None)
            if value is None:
                raise ValueError(f"{where}: missing {key}")
            return value

        shape = get("shape")
        if shape == "box":
            lo, hi = _info_vec3(f"{where}.lo", get("lo")), _info_vec3(f"{where}.hi", get("hi"))
            if not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{where}: lo {lo} must be below hi {hi} on every axis")
            out.append({"shape": "box", "lo": lo, "hi": hi})
        elif shape == "sphere":
            center = _info_vec3(f"{where}.center", get("center"))
            radius = get("radius")
            if not (_is_number(radius) and math.isfinite(radius) and radius > 0):
                raise ValueError(f"{where}.radius: expected a finite number > 0, not {radius!r}")
            out.append({"shape": "sphere", "center": center, "radius": float(radius)})
        else:
            raise ValueError(
                f"{where}.shape: expected one of {', '.join(OBSTACLE_SHAPES)}, not {shape!r}"
            )
    return out


def scene_info(
    *,
    name: str,
    description: str,
    particles: int,
    n: int,
    lo: Any,
    hi: Any,
    spacing: float,
    obstacles: Any = (),
    periodic: Any = (False, False, False),
) -> dict[str, Any]:
    """The ``scene`` object of the ``welcome`` and ``scene`` events (keys
    :data:`SCENE_INFO_KEYS`), checked: the box ``lo < hi``, the obstacles as
    :func:`obstacle_info` gives them, ``periodic`` three booleans (x, y, z). ValueError
    names what is wrong."""
    box_lo, box_hi = _info_vec3("lo", lo), _info_vec3("hi", hi)
    if not all(a < b for a, b in zip(box_lo, box_hi, strict=True)):
        raise ValueError(f"the box's lo {box_lo} must be below its hi {box_hi} on every axis")
    wrap = list(periodic)
    if len(wrap) != 3 or not all(isinstance(p, bool | np.bool_) for p in wrap):
        raise ValueError(f"periodic: expected three booleans (x, y, z), not {periodic!r}")
    return {
        "name": str(name),
        "description": str(description),
        "particles": int(particles),
        "n": int(n),
        "lo": box_lo,
        "hi": box_hi,
        "spacing": float(spacing),
        "obstacles": obstacle_info(obstacles),
        "periodic": [bool(p) for p in wrap],
    }


# --- events ---------------------------------------------------------------------------------


def event(kind: str, **fields: Any) -> str:
    """A server event as JSON text (NaN/inf are refused: browsers' JSON.parse rejects them)."""
    return json.dumps({"type": kind, **fields}, allow_nan=False)


def error_event(message: str, ref: Any = None) -> str:
    """The reply to a message that could not be accepted."""
    return event("error", message=message, ref=ref)


def _vec3(msg: dict, key: str, *, nonzero: bool = False, limit: float = 1e6) -> list[float]:
    value = msg.get(key)
    out = [as_number(c) for c in value] if isinstance(value, list) else []
    if len(out) != 3 or any(c is None for c in out):
        raise ProtocolError(f"{key}: expected three numbers [x, y, z]")
    if not all(math.isfinite(c) and abs(c) <= limit for c in out):
        raise ProtocolError(f"{key}: every component must be finite and within +-{limit:g}")
    if nonzero and not any(out):
        raise ProtocolError(f"{key}: must not be the zero vector")
    return out


def _only(msg: dict, allowed: tuple[str, ...]) -> None:
    extra = sorted(set(msg) - set(allowed) - {"type", "id"})
    if extra:
        raise ProtocolError(f"{msg['type']}: unknown field(s) {', '.join(extra)}")


def _one_of(msg: dict, kind: str, key: str, choices: Sequence[str]) -> str:
    value = msg.get(key)
    if value not in choices:
        raise ProtocolError(f"{kind}: {key} must be one of {', '.join(choices)}")
    return value


# --- client messages: one table ---------------------------------------------------------------
#
# Each parser gets the message (its fields already held to the command's) and the built-in
# scene names, and returns the clean fields; it raises ProtocolError saying what is wrong.


def _parse_hello(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    version = msg.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {version!r} is not supported: the server speaks "
            f"version {PROTOCOL_VERSION}; reload the page"
        )
    return {}


def _checked_params(command: str, params: dict, *, live_only: bool) -> dict[str, Any]:
    """``params`` {name: value}, each a known parameter in its range (a live one in its
    live range); ``live_only``: the reset-only ones refused."""
    clean = {}
    for name, value in params.items():
        spec = PARAM_SPECS.get(name)
        if spec is None:
            raise ProtocolError(f"{command}: unknown parameter {name!r}")
        if live_only and not spec.live:
            raise ProtocolError(f"{command}: {name} cannot change live (it needs a reset)")
        try:
            clean[name] = validate_value(name, value, live=spec.live)
        except ParamError as exc:
            raise ProtocolError(f"{command}: {exc}") from None
    return clean


def _parse_set_params(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    params = msg.get("params")
    if not isinstance(params, dict) or not params:
        raise ProtocolError("set_params: params must be a non-empty object")
    return {"params": _checked_params("set_params", params, live_only=True)}


def _parse_control(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    return {"action": _one_of(msg, "control", "action", CONTROL_ACTIONS)}


def _parse_push(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    dt = msg.get("dt", 0.0)
    dt_value = None if isinstance(dt, bool) else as_number(dt)
    if dt_value is None or not 0.0 <= dt_value <= MAX_PUSH_DT_S:
        raise ProtocolError(f"push: dt must be a number of seconds in [0, {MAX_PUSH_DT_S:g}]")
    return {
        "origin": _vec3(msg, "origin"),
        "direction": _vec3(msg, "direction", nonzero=True),
        "velocity": _vec3(msg, "velocity", limit=1e3),
        "dt": float(dt_value),
    }


def _scene_params(msg: dict) -> dict[str, Any] | None:
    """load_scene's ``params``: None, or {name: value} of known parameters, each in its
    range (a live one in its live range, as set_params takes it)."""
    params = msg.get("params")
    if params is None:
        return None
    if not isinstance(params, dict):
        raise ProtocolError("load_scene: params must be an object {name: value} or null")
    return _checked_params("load_scene", params, live_only=False)


def _parse_load_scene(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    name = _one_of(msg, "load_scene", "scene", scene_names)
    particles = msg.get("particles")
    if particles is not None and (
        isinstance(particles, bool)
        or not isinstance(particles, int)
        or not 100 <= particles <= MAX_PARTICLES
    ):
        raise ProtocolError(
            f"load_scene: particles must be a whole number in [100, {MAX_PARTICLES}]"
        )
    return {"scene": name, "particles": particles, "params": _scene_params(msg)}


def _parse_fit(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    return {}


def _parse_view(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    return {"colour_by": _one_of(msg, "view", "colour_by", COLOUR_MODES)}


def _parse_record(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    return {"action": _one_of(msg, "record", "action", RECORD_ACTIONS)}


def _parse_ping(msg: dict, scene_names: Sequence[str]) -> dict[str, Any]:
    t = as_number(msg.get("t"))
    if t is None or not math.isfinite(t):
        raise ProtocolError("ping: t must be a finite number")
    return {"t": msg["t"]}  # echoed as sent


@dataclass(frozen=True)
class Command:
    """One client message type: the fields it may carry (besides ``type`` and ``id``), the
    function that checks them, and who carries it out."""

    name: str
    fields: tuple[str, ...]
    parse: Callable[[dict, Sequence[str]], dict[str, Any]]
    """``parse(msg, scene_names)``: the clean fields; raises :class:`ProtocolError`."""
    by_runner: bool
    """True: the simulation thread applies it (:class:`~hybridfluid.viewer.runner.SimRunner`,
    between two batches), and its ack waits for that; False: the server answers at once."""


COMMANDS: dict[str, Command] = {
    c.name: c
    for c in (
        Command("hello", ("version",), _parse_hello, by_runner=False),
        Command("set_params", ("params",), _parse_set_params, by_runner=True),
        Command("control", ("action",), _parse_control, by_runner=True),
        Command("push", ("origin", "direction", "velocity", "dt"), _parse_push, by_runner=True),
        Command("load_scene", ("scene", "particles", "params"), _parse_load_scene, by_runner=True),
        Command("fit", (), _parse_fit, by_runner=True),
        Command("view", ("colour_by",), _parse_view, by_runner=False),
        Command("record", ("action",), _parse_record, by_runner=True),
        Command("ping", ("t",), _parse_ping, by_runner=False),
    )
}
"""The client -> server messages (the module docstring's list, in its order): the one table
that :func:`parse_client_message` checks against and the server dispatches on
(:meth:`ViewerServer._handle <hybridfluid.viewer.server.ViewerServer._handle>`)."""


def parse_client_message(text: str | bytes, *, scene_names: Sequence[str]) -> dict[str, Any]:
    """Validate one client message and return it as a clean dict (``type``, ``id`` and the
    fields its :data:`COMMANDS` entry gives); raises :class:`ProtocolError` saying what is
    wrong."""
    if isinstance(text, bytes | bytearray):
        raise ProtocolError("binary messages are not accepted from clients")
    if len(text.encode("utf-8", "surrogatepass")) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message larger than {MAX_MESSAGE_BYTES} bytes")
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError):
        raise ProtocolError("not valid JSON") from None
    if not isinstance(msg, dict):
        raise ProtocolError("a message must be a JSON object with a 'type'")
    kind = msg.get("type")
    ref = msg.get("id")
    if ref is not None and not (isinstance(ref, int | str) and len(str(ref)) <= 64):
        raise ProtocolError("id: expected a short string or integer")
    command = COMMANDS.get(kind) if isinstance(kind, str) else None
    if command is None:
        known = ", ".join(COMMANDS)
        raise ProtocolError(f"unknown message type {kind!r}: expected one of {known}")
    _only(msg, command.fields)
    return {"type": kind, "id": ref, **command.parse(msg, scene_names)}
