"""The viewer's wire protocol (hybridfluid.viewer.protocol): binary frames that survive the
round trip to within their quantisation, and a validator that accepts every well-formed
client message and refuses every malformed one with a message that says what is wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import OBSTACLE_SCENE
from hybridfluid.params import PARAM_SPECS
from hybridfluid.viewer import protocol
from hybridfluid.viewer.protocol import (
    COLOUR_MODES,
    FRAME_HEADER,
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    ProtocolError,
    colour_scalar,
    decode_frame,
    encode_frame,
    parse_client_message,
)

SCENES = ["dam_break", "drop"]
LO = np.array([0.0, -1.0, 2.0])
HI = np.array([1.6, 0.8, 2.4])


def _parse(msg) -> dict:
    text = msg if isinstance(msg, str | bytes | bytearray) else json.dumps(msg)
    return parse_client_message(text, scene_names=SCENES)


def _refused(msg, *needles: str) -> str:
    with pytest.raises(ProtocolError) as info:
        _parse(msg)
    text = str(info.value)
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"
    return text


# --- frames ------------------------------------------------------------------------------


def _particles(rng: np.random.Generator, n: int):
    x = LO + rng.random((n, 3)) * (HI - LO)
    v = rng.normal(size=(n, 3))
    rho = 1000.0 + 20.0 * rng.normal(size=n)
    p = 1e4 * rng.random(n)
    return x, v, rho, p


def test_header_is_64_bytes() -> None:
    assert FRAME_HEADER.size == 64


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_frame_round_trip_within_quantisation(rng, dtype) -> None:
    n = 5000
    x, v, rho, p = _particles(rng, n)
    x = x.astype(dtype)
    x[0], x[1] = LO, HI  # the corners land exactly on 0 and 65535
    colour = colour_scalar("speed", v, rho, p)
    data = encode_frame(
        seq=41, time=1.25, x=x, lo=LO, hi=HI, colour=colour, colour_mode="speed", flags=3
    )
    assert len(data) == 64 + 8 * n
    f = decode_frame(data)
    assert (f.seq, f.time, f.colour_mode, f.flags) == (41, 1.25, "speed", 3)
    assert f.x.shape == (n, 3)
    np.testing.assert_allclose(f.lo, LO, atol=1e-6)
    np.testing.assert_allclose(f.hi, HI, atol=1e-6)
    # half a quantisation step, plus float32 rounding of the box in the header
    tol = (HI - LO) / 65535 * 0.5 + 1e-6
    assert np.all(np.abs(f.x - x) <= tol)
    np.testing.assert_allclose(f.x[0], LO, atol=1e-6)
    np.testing.assert_allclose(f.x[1], HI, atol=1e-6)


def test_positions_outside_the_box_are_clamped_to_it(rng) -> None:
    x = np.array([[-5.0, 0.0, 2.2], [9.0, 0.5, 99.0]])
    data = encode_frame(seq=0, time=0.0, x=x, lo=LO, hi=HI, colour=np.zeros(2), colour_mode="plain")
    f = decode_frame(data)
    assert np.all(f.x >= LO - 1e-6) and np.all(f.x <= HI + 1e-6)


@pytest.mark.parametrize("mode", COLOUR_MODES)
def test_colour_modes_round_trip(rng, mode) -> None:
    x, v, rho, p = _particles(rng, 2000)
    c = colour_scalar(mode, v, rho, p)
    assert c.dtype == np.float32 and c.shape == (2000,)
    expected = {
        "speed": np.linalg.norm(v, axis=1),
        "density": rho,
        "pressure": p,
        "plain": np.zeros(2000),
    }[mode]
    np.testing.assert_allclose(c, expected, rtol=1e-5, atol=1e-3)
    f = decode_frame(encode_frame(seq=1, time=0.0, x=x, lo=LO, hi=HI, colour=c, colour_mode=mode))
    assert f.colour_mode == mode
    if mode == "plain":
        assert np.all(f.colour == 0.0)
        return
    # the colour range is the 1st..99th percentile: inside it, values survive to 1/65535
    c_lo, c_hi = np.percentile(c, [1.0, 99.0])
    inside = (c >= c_lo) & (c <= c_hi)
    step = (c_hi - c_lo) / 65535
    assert np.all(np.abs(f.colour[inside] - c[inside]) <= step + 1e-3 * abs(c_hi))
    assert np.all(f.colour >= c_lo - step) and np.all(f.colour <= c_hi + step)


def test_uniform_colour_gets_a_nonempty_range() -> None:
    x = np.full((10, 3), 0.5)
    f = decode_frame(
        encode_frame(
            seq=0, time=0.0, x=x, lo=LO, hi=HI, colour=np.full(10, 7.0), colour_mode="density"
        )
    )
    assert np.all(np.isfinite(f.colour))


def test_empty_frame() -> None:
    data = encode_frame(
        seq=0, time=0.0, x=np.zeros((0, 3)), lo=LO, hi=HI, colour=np.zeros(0), colour_mode="speed"
    )
    assert len(data) == 64 and len(decode_frame(data).x) == 0


def test_decode_refuses_broken_frames(rng) -> None:
    x, v, rho, p = _particles(rng, 10)
    data = encode_frame(
        seq=0,
        time=0.0,
        x=x,
        lo=LO,
        hi=HI,
        colour=colour_scalar("speed", v, rho, p),
        colour_mode="speed",
    )
    with pytest.raises(ProtocolError, match="shorter"):
        decode_frame(data[:10])
    with pytest.raises(ProtocolError, match="does not hold"):
        decode_frame(data[:-1])
    with pytest.raises(ProtocolError, match="version"):
        decode_frame(b"XXXX" + data[4:])


def test_events_are_json_without_nan() -> None:
    assert json.loads(protocol.event("pong", t=1.5)) == {"type": "pong", "t": 1.5}
    assert json.loads(protocol.error_event("bad", 3)) == {
        "type": "error",
        "message": "bad",
        "ref": 3,
    }
    with pytest.raises(ValueError):
        protocol.event("status", time=float("nan"))


# --- client messages: accepted -----------------------------------------------------------


@pytest.mark.parametrize(
    ("msg", "expected"),
    [
        ({"type": "hello", "version": PROTOCOL_VERSION}, {}),
        ({"type": "hello", "version": PROTOCOL_VERSION, "id": "h1"}, {"id": "h1"}),
        (
            {"type": "set_params", "params": {"viscosity": 0.5, "substeps": 8.0}, "id": 4},
            {"params": {"viscosity": 0.5, "substeps": 8}, "id": 4},
        ),
        (
            {"type": "set_params", "params": {"gravity": [0, -1, 0], "eos": "ideal"}},
            {"params": {"gravity": (0.0, -1.0, 0.0), "eos": "ideal"}},
        ),
        (
            {"type": "set_params", "params": {"clamp_pressure": False}},
            {"params": {"clamp_pressure": False}},
        ),
        *[
            ({"type": "control", "action": a}, {"action": a})
            for a in ("start", "pause", "step", "reset")
        ],
        (
            {"type": "push", "origin": [0, 1, 2], "direction": [0, 0, -1], "velocity": [1, 0, 0]},
            {"origin": [0.0, 1.0, 2.0], "direction": [0.0, 0.0, -1.0], "velocity": [1.0, 0.0, 0.0]},
        ),
        (
            {"type": "load_scene", "scene": "drop", "particles": None},
            {"scene": "drop", "particles": None},
        ),
        (
            {"type": "load_scene", "scene": "dam_break", "particles": 5000},
            {"scene": "dam_break", "particles": 5000},
        ),
        *[({"type": "view", "colour_by": m}, {"colour_by": m}) for m in COLOUR_MODES],
        ({"type": "ping", "t": 12.5}, {"t": 12.5}),
    ],
)
def test_valid_messages_are_accepted(msg, expected) -> None:
    out = _parse(msg)
    assert out["type"] == msg["type"]
    assert out.get("id") == expected.get("id")
    for key, value in expected.items():
        assert out[key] == value


# --- client messages: refused ------------------------------------------------------------


@pytest.mark.parametrize("text", ["", "{", "hello", "{'type': 'ping'}", "[1,"])
def test_non_json_is_refused(text) -> None:
    _refused(text, "not valid JSON")


@pytest.mark.parametrize("text", ["[]", "3", '"ping"', "null", '[{"type": "ping", "t": 1}]'])
def test_non_object_is_refused(text) -> None:
    _refused(text, "JSON object")


def test_deep_nesting_is_refused_not_crashing() -> None:
    _refused("[" * 5000 + "]" * 5000, "")


@pytest.mark.parametrize("kind", ["explode", None, 3, "HELLO", ""])
def test_unknown_type_is_refused(kind) -> None:
    text = _refused({"type": kind}, "unknown message type")
    assert "hello" in text and "set_params" in text  # the known ones are listed


def test_missing_type_is_refused() -> None:
    _refused({"t": 1}, "unknown message type")


@pytest.mark.parametrize(
    ("msg", "needle"),
    [
        ({"type": "set_params"}, "params must be a non-empty object"),
        ({"type": "control"}, "action must be one of"),
        ({"type": "push", "origin": [0, 0, 0], "direction": [0, 0, 1]}, "velocity"),
        ({"type": "push", "direction": [0, 0, 1], "velocity": [0, 0, 0]}, "origin"),
        ({"type": "load_scene"}, "scene must be one of"),
        ({"type": "view"}, "colour_by must be one of"),
        ({"type": "ping"}, "t must be a finite number"),
        ({"type": "hello"}, "version None"),
    ],
)
def test_missing_fields_are_refused(msg, needle) -> None:
    _refused(msg, needle)


@pytest.mark.parametrize(
    "msg",
    [
        {"type": "hello", "version": PROTOCOL_VERSION, "extra": 1},
        {"type": "ping", "t": 1, "foo": 2},
        {"type": "control", "action": "start", "force": True},
        {"type": "view", "colour_by": "speed", "camera": [0, 0, 0]},
        {"type": "load_scene", "scene": "drop", "particles": None, "path": "/etc"},
        {
            "type": "push",
            "origin": [0, 0, 0],
            "direction": [0, 0, 1],
            "velocity": [0, 0, 0],
            "radius": 1,
        },
    ],
)
def test_extra_fields_are_refused(msg) -> None:
    _refused(msg, "unknown field")


@pytest.mark.parametrize(
    ("msg", "needle"),
    [
        ({"type": "set_params", "params": [["viscosity", 1]]}, "non-empty object"),
        ({"type": "set_params", "params": {}}, "non-empty object"),
        ({"type": "set_params", "params": {"viscosity": "thick"}}, "viscosity"),
        ({"type": "set_params", "params": {"viscosity": True}}, "viscosity"),
        ({"type": "set_params", "params": {"substeps": 2.5}}, "whole number"),
        ({"type": "set_params", "params": {"clamp_pressure": 1}}, "true or false"),
        ({"type": "set_params", "params": {"gravity": [0, -9.81]}}, "three numbers"),
        ({"type": "set_params", "params": {"eos": "water"}}, "'ideal', 'tait'"),
        ({"type": "control", "action": 1}, "action must be one of"),
        (
            {"type": "push", "origin": "0,0,0", "direction": [0, 0, 1], "velocity": [0, 0, 0]},
            "origin: expected three numbers",
        ),
        (
            {"type": "push", "origin": [0, 0], "direction": [0, 0, 1], "velocity": [0, 0, 0]},
            "origin: expected three numbers",
        ),
        (
            {"type": "push", "origin": [0, "1", 0], "direction": [0, 0, 1], "velocity": [0, 0, 0]},
            "origin: expected three numbers",
        ),
        (
            {"type": "push", "origin": [0, True, 0], "direction": [0, 0, 1], "velocity": [0, 0, 0]},
            "origin: expected three numbers",
        ),
        ({"type": "load_scene", "scene": 3}, "scene must be one of"),
        ({"type": "load_scene", "scene": "drop", "particles": "1000"}, "whole number"),
        ({"type": "load_scene", "scene": "drop", "particles": 1000.0}, "whole number"),
        ({"type": "load_scene", "scene": "drop", "particles": True}, "whole number"),
        ({"type": "view", "colour_by": "rainbow"}, "colour_by must be one of"),
        ({"type": "ping", "t": "now"}, "finite number"),
        ({"type": "ping", "t": True}, "finite number"),
        ({"type": "ping", "t": 1, "id": [1]}, "id: expected"),
        ({"type": "ping", "t": 1, "id": "x" * 65}, "id: expected"),
    ],
)
def test_wrong_types_are_refused(msg, needle) -> None:
    _refused(msg, needle)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        # JSON cannot carry NaN, but Python's parser reads these, and 1e400 is inf
        (
            '{"type": "push", "origin": [NaN, 0, 0], "direction": [0, 0, 1], '
            '"velocity": [0, 0, 0]}',
            "origin: every component must be finite",
        ),
        (
            '{"type": "push", "origin": [1e400, 0, 0], "direction": [0, 0, 1], '
            '"velocity": [0, 0, 0]}',
            "origin: every component must be finite",
        ),
        (
            '{"type": "push", "origin": [0, 0, 0], "direction": [0, -Infinity, 1], '
            '"velocity": [0, 0, 0]}',
            "direction: every component must be finite",
        ),
        (
            '{"type": "push", "origin": [1e7, 0, 0], "direction": [0, 0, 1], '
            '"velocity": [0, 0, 0]}',
            "within +-1e+06",
        ),
        (
            '{"type": "push", "origin": [0, 0, 0], "direction": [0, 0, 1], '
            '"velocity": [0, 5000, 0]}',
            "velocity: every component must be finite and within",
        ),
        ('{"type": "ping", "t": 1e400}', "finite number"),
        ('{"type": "ping", "t": NaN}', "finite number"),
        ('{"type": "set_params", "params": {"viscosity": 1e400}}', "out of range"),
        ('{"type": "set_params", "params": {"viscosity": NaN}}', "out of range"),
        ('{"type": "set_params", "params": {"gravity": [0, 1e400, 0]}}', "out of range"),
        # integers beyond the largest float (~1.8e308): an OverflowError once (issue 12)
        ('{"type": "ping", "t": 1' + "0" * 400 + "}", "finite number"),
        ('{"type": "ping", "t": -1' + "0" * 400 + "}", "finite number"),
        ('{"type": "set_params", "params": {"viscosity": 1' + "0" * 400 + "}}", "out of range"),
        ('{"type": "set_params", "params": {"substeps": 1' + "0" * 400 + "}}", "out of range"),
        (
            '{"type": "set_params", "params": {"gravity": [0, -1' + "0" * 400 + ", 0]}}",
            "out of range",
        ),
        (
            '{"type": "push", "origin": [1' + "0" * 400 + ', 0, 0], "direction": [0, 0, 1], '
            '"velocity": [0, 0, 0]}',
            "origin: every component must be finite",
        ),
        (
            '{"type": "push", "origin": [0, 0, 0], "direction": [0, 0, 1], '
            '"velocity": [0, -1' + "0" * 400 + ", 0]}",
            "velocity: every component must be finite",
        ),
    ],
)
def test_non_finite_and_huge_numbers_are_refused(text, needle) -> None:
    message = _refused(text, needle)
    assert len(message) < 200, message  # a 400-digit number is not echoed whole


@pytest.mark.parametrize(("name", "live_top"), [("substeps", 16), ("pbf_iterations", 10)])
def test_live_changes_are_held_to_the_live_range(name, live_top) -> None:
    spec = PARAM_SPECS[name]
    assert spec.live_high == live_top < spec.high  # a scene file may go further
    _parse({"type": "set_params", "params": {name: live_top}})
    _refused(
        {"type": "set_params", "params": {name: live_top + 1}},
        f"in [1, {live_top}]",
        f"scene file takes up to {spec.high:g}",
    )


def test_zero_direction_is_refused() -> None:
    _refused(
        {"type": "push", "origin": [0, 0, 0], "direction": [0, 0, 0], "velocity": [1, 0, 0]},
        "direction: must not be the zero vector",
    )


def test_unknown_parameter_is_refused() -> None:
    _refused({"type": "set_params", "params": {"viscosityy": 1.0}}, "unknown parameter")


@pytest.mark.parametrize("name", [n for n, s in PARAM_SPECS.items() if not s.live])
def test_non_live_parameter_is_refused(name) -> None:
    value = PARAM_SPECS[name].default
    _refused({"type": "set_params", "params": {name: value}}, name, "cannot change live")


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("viscosity", -1.0),
        ("substeps", 0),
        ("substeps", 1001),
        ("time_step", 1.0),
        ("gravity", [0, -101, 0]),
        ("pointer_strength", 21),
    ],
)
def test_out_of_range_parameter_is_refused(name, value) -> None:
    _refused({"type": "set_params", "params": {name: value}}, name, "out of range")


def test_one_bad_parameter_refuses_the_whole_message() -> None:
    _refused({"type": "set_params", "params": {"viscosity": 1.0, "substeps": -3}}, "substeps")


def test_unknown_scene_is_refused() -> None:
    text = _refused({"type": "load_scene", "scene": "../../etc/passwd"}, "scene must be one of")
    assert "dam_break" in text and "drop" in text


@pytest.mark.parametrize("particles", [0, 99, -5, protocol.MAX_PARTICLES + 1, 10**30])
def test_bad_particle_count_is_refused(particles) -> None:
    _refused(
        {"type": "load_scene", "scene": "drop", "particles": particles},
        "particles must be a whole number in [100,",
    )


def test_oversized_message_is_refused_before_parsing() -> None:
    big = json.dumps({"type": "ping", "t": 1, "pad": "x" * MAX_MESSAGE_BYTES})
    _refused(big, f"larger than {MAX_MESSAGE_BYTES} bytes")
    # multi-byte characters count as bytes, not characters
    _refused(
        '{"type": "ping", "t": 1, "p": "' + "é" * (MAX_MESSAGE_BYTES // 2 + 1) + '"}', "larger than"
    )
    # just under the limit is parsed (and refused for its extra field, not its size)
    pad = MAX_MESSAGE_BYTES - len(json.dumps({"type": "ping", "t": 1, "pad": ""}))
    text = _refused(json.dumps({"type": "ping", "t": 1, "pad": "x" * pad}), "unknown field")
    assert "larger" not in text


@pytest.mark.parametrize("data", [b'{"type": "ping", "t": 1}', bytearray(b"\x00\x01")])
def test_binary_message_is_refused(data) -> None:
    _refused(data, "binary messages are not accepted")


@pytest.mark.parametrize("version", [0, PROTOCOL_VERSION + 1, "1", None, 1.5, True, 1.0])
def test_wrong_hello_version_is_refused(version) -> None:
    _refused(
        {"type": "hello", "version": version},
        "is not supported",
        f"server speaks version {PROTOCOL_VERSION}",
        "reload the page",
    )


# --- record (the viewer's Record button) ----------------------------------------------------


@pytest.mark.parametrize("action", protocol.RECORD_ACTIONS)
def test_record_message_is_accepted(action) -> None:
    out = _parse({"type": "record", "action": action, "id": 5})
    assert out == {"type": "record", "id": 5, "action": action}


@pytest.mark.parametrize(
    ("msg", "needle"),
    [
        ({"type": "record"}, "record: action must be one of start, stop"),
        ({"type": "record", "action": "pause"}, "record: action must be one of"),
        ({"type": "record", "action": ["start"]}, "record: action must be one of"),
        ({"type": "record", "action": None}, "record: action must be one of"),
        ({"type": "record", "action": "start", "path": "/etc/x"}, "unknown field(s) path"),
    ],
)
def test_bad_record_message_is_refused(msg, needle) -> None:
    _refused(msg, needle)


def test_record_is_listed_among_the_known_types() -> None:
    assert "record" in _refused({"type": "recrod"}, "unknown message type")


# --- the scene object of welcome / scene ------------------------------------------------------


def _scene_info(**kw) -> dict:
    args = dict(
        name="s", description="d", particles=300, n=288, lo=[0, 0, 0], hi=[1, 1, 1], spacing=0.01
    )
    return protocol.scene_info(**{**args, **kw})


def test_scene_info_carries_the_obstacles_and_periodic_axes(tmp_path) -> None:
    from hybridfluid.scenes import load_scene

    path = tmp_path / "obstacles.toml"
    path.write_text(OBSTACLE_SCENE, encoding="utf-8")
    scene = load_scene(path)
    info = _scene_info(
        name=scene.name,
        lo=scene.domain_lo,
        hi=scene.domain_hi,
        obstacles=scene.obstacles,
        periodic=scene.periodic,
    )
    assert tuple(info) == protocol.SCENE_INFO_KEYS
    assert info["obstacles"] == [
        {"shape": "box", "lo": [0.126, 0.0, 0.026], "hi": [0.149, 0.034, 0.06]},
        {"shape": "sphere", "center": [0.09, 0.02, 0.043], "radius": 0.014},
    ]
    assert info["periodic"] == [False, False, True]
    # what goes on the wire: plain JSON, read back the same
    sent = json.loads(protocol.event("scene", scene=info, params={}, running=False))
    assert sent["scene"] == info
    # the same list from the scene file's tables (hybridfluid render reads scene.toml)
    assert protocol.obstacle_info([o.to_dict() for o in scene.obstacles]) == info["obstacles"]


def test_scene_info_without_obstacles_has_empty_lists() -> None:
    info = _scene_info(lo=np.zeros(3), hi=np.ones(3, dtype=np.float32))
    assert info["obstacles"] == [] and info["periodic"] == [False, False, False]
    assert info["lo"] == [0.0, 0.0, 0.0] and all(type(c) is float for c in info["hi"])
    json.dumps(info, allow_nan=False)  # numpy types are converted


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"obstacles": [{"shape": "cone", "lo": [0, 0, 0]}]}, "obstacles[0].shape"),
        ({"obstacles": [{"shape": "box", "lo": [0, 0, 0]}]}, "obstacles[0]: missing hi"),
        ({"obstacles": [{"shape": "box", "lo": [0, 0], "hi": [1, 1, 1]}]}, "obstacles[0].lo"),
        ({"obstacles": [{"shape": "box", "lo": [0, 1, 0], "hi": [1, 1, 1]}]}, "below hi"),
        (
            {"obstacles": [{"shape": "sphere", "center": [0, 0, float("nan")], "radius": 1}]},
            "finite",
        ),
        ({"obstacles": [{"shape": "sphere", "center": [0, 0, 0], "radius": 0}]}, "radius"),
        ({"obstacles": [{"shape": "sphere", "center": [0, 0, 0], "radius": True}]}, "radius"),
        ({"periodic": [True, False]}, "periodic"),
        ({"periodic": [1, 0, 0]}, "periodic"),
        ({"lo": [0, 2, 0]}, "below its hi"),
    ],
)
def test_scene_info_refuses_what_cannot_be_drawn(kw, needle) -> None:
    with pytest.raises(ValueError) as info:
        _scene_info(**kw)
    assert needle in str(info.value)
