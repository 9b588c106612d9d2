"""The viewer's command vocabulary in one table (hybridfluid.viewer.protocol.COMMANDS), the
session's line kinds in another (hybridfluid.session.LINE_KINDS), and those who read them:
the server's handlers, the recorder, the replay, the page's copy of the protocol's constants
(static/*.js, compared here with the Python ones: the page has no build step that could
generate them), and the docstrings that list the commands and kinds.

No simulation runs here: the server is built around a stub runner.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import re
import struct
from pathlib import Path
from typing import Any

import pytest

from hybridfluid import session
from hybridfluid.replay.engine import ON_KIND
from hybridfluid.session import LINE_KINDS
from hybridfluid.session.kinds import line_text
from hybridfluid.viewer import protocol
from hybridfluid.viewer.protocol import COMMANDS

STATIC = Path(protocol.__file__).parent / "static"


# --- the table and the docstring ------------------------------------------------------------


def _docstring_table(doc: str) -> dict[str, set[str]]:
    """The lines ``    name   {field, field: ..., ...}`` of a docstring: each name and the
    fields (the words before ``:``, ``|`` or ``,`` at the braces' top level)."""
    out = {}
    for m in re.finditer(r"^    (\w+) +\{(.*)$", doc, flags=re.MULTILINE):
        depth, top = 1, ""
        for ch in m.group(2):
            depth += {"{": 1, "}": -1}.get(ch, 0)
            if depth == 0:
                break
            top += ch if depth == 1 else ""
        out[m.group(1)] = {re.match(r"\s*(\w*)", part).group(1) for part in top.split(",")} - {""}
    return out


def test_the_protocol_docstring_lists_the_table_in_its_order() -> None:
    doc = (protocol.__doc__ or "").split("Client -> server events", 1)[1]
    listed = _docstring_table(doc.split("Server -> client events", 1)[0])
    assert list(listed) == list(COMMANDS)
    assert listed == {name: set(c.fields) for name, c in COMMANDS.items()}


def test_the_session_docstring_lists_the_line_kinds_in_their_order() -> None:
    listed = _docstring_table(session.__doc__ or "")
    stamped = {name: set(k.fields) for name, k in LINE_KINDS.items() if name != "header"}
    assert list(listed) == list(stamped)
    assert listed == stamped


def test_the_unknown_type_error_lists_the_table() -> None:
    with pytest.raises(protocol.ProtocolError) as info:
        protocol.parse_client_message('{"type": "nope"}', scene_names=[])
    assert str(info.value).endswith("expected one of " + ", ".join(COMMANDS))


def test_each_entry_is_named_by_its_key() -> None:
    assert all(name == c.name for name, c in COMMANDS.items())


def test_the_replay_does_something_with_every_kind_of_line() -> None:
    assert list(ON_KIND) == [name for name in LINE_KINDS if name != "header"]


def test_the_session_actions_are_the_protocol_ones() -> None:
    """A control line is a control message the runner logged (a reset has its own line);
    a record line, a record message."""
    assert tuple(a for a in protocol.CONTROL_ACTIONS if a != "reset") == session.CONTROL_ACTIONS
    assert session.RECORD_ACTIONS == protocol.RECORD_ACTIONS


def test_a_line_is_written_in_the_tables_order() -> None:
    fields = {"depth": None, "radius": 0.1, "origin": (0, 0, 0), "direction": [0, 0, 1]}
    text = line_text("push", {**fields, "velocity": [1, 2, 3]}, stamp=(3, 0.5))
    assert list(json.loads(text)) == ["kind", "step", "t", *LINE_KINDS["push"].fields]
    assert '"origin": [0, 0, 0]' in text  # a tuple is written as a list


@pytest.mark.parametrize(
    "fields", [{"action": "start", "extra": 1}, {}, {"actions": "start"}], ids=str
)
def test_a_line_with_other_fields_than_its_kinds_is_a_bug(fields) -> None:
    with pytest.raises(TypeError, match="a record line has the fields action"):
        line_text("record", fields, stamp=(0, 0.0))


# --- the server's handlers ------------------------------------------------------------------


class _StubRunner:
    """What the server's handlers call on a SimRunner, each command a resolved Future."""

    info = {"scene": {}, "params": {}}
    running = False

    def __init__(self) -> None:
        self.calls: list[str] = []

    def _done(self, name: str) -> concurrent.futures.Future:
        self.calls.append(name)
        fut: concurrent.futures.Future = concurrent.futures.Future()
        fut.set_result(None)
        return fut

    def set_params(self, **params: Any) -> concurrent.futures.Future:
        return self._done("set_params")

    def start(self) -> concurrent.futures.Future:
        return self._done("start")

    def pause(self) -> concurrent.futures.Future:
        return self._done("pause")

    def step_once(self) -> concurrent.futures.Future:
        return self._done("step_once")

    def reset(self) -> concurrent.futures.Future:
        return self._done("reset")

    def fit(self) -> concurrent.futures.Future:
        return self._done("fit")

    def push(self, **ray: Any) -> concurrent.futures.Future:
        return self._done("push")

    def load_scene(
        self, name: str, *, particles: int | None, params: dict | None = None
    ) -> concurrent.futures.Future:
        return self._done("load_scene")

    def start_recording(self) -> concurrent.futures.Future:
        return self._done("start_recording")

    def stop_recording(self) -> concurrent.futures.Future:
        return self._done("stop_recording")

    def recording_info(self) -> dict[str, Any]:
        return {"active": False, "path": None, "lines": 0}

    def set_colour_modes(self, modes: Any) -> None:
        self.calls.append("set_colour_modes")


class _StubClient:
    def __init__(self) -> None:
        self.events: list[str] = []
        self.mode = "speed"
        self.last_sent = None
        self.welcomed = False
        self.wake = asyncio.Event()

    def send_event(self, text: str) -> None:
        self.events.append(text)


VALID = {
    "hello": {"version": protocol.PROTOCOL_VERSION},
    "set_params": {"params": {"viscosity": 0.01}},
    "control": {"action": "pause"},
    "push": {"origin": [0, 1, 0], "direction": [0, -1, 0], "velocity": [1, 0, 0]},
    "load_scene": {"scene": "drop", "particles": None},
    "view": {"colour_by": "density"},
    "record": {"action": "start"},
    "ping": {"t": 1.5},
    "fit": {},
}


def _server() -> Any:
    pytest.importorskip("aiohttp")
    from hybridfluid.viewer.server import ViewerServer

    return ViewerServer(_StubRunner(), token="t")  # type: ignore[arg-type]


def test_the_server_has_one_handler_per_command() -> None:
    assert list(_server()._handlers) == list(COMMANDS)


@pytest.mark.parametrize("name", list(COMMANDS))
def test_a_command_the_table_gives_the_runner_waits_for_it(name) -> None:
    """``by_runner``: the handler returns the runner's Future (the ack waits for it);
    the others are answered at once (None)."""
    server = _server()
    assert set(VALID) == set(COMMANDS)
    text = json.dumps({"type": name, **VALID[name]})
    request = protocol.parse_client_message(text, scene_names=["dam_break", "drop"])
    pending = server._handle(_StubClient(), request)
    if COMMANDS[name].by_runner:
        assert isinstance(pending, concurrent.futures.Future)
        assert server.runner.calls
    else:
        assert pending is None


# --- the page's constants -------------------------------------------------------------------


def _js_const(text: str, name: str) -> str:
    m = re.search(rf"^export const {name} = (.+?);$", text, flags=re.MULTILINE | re.DOTALL)
    if m is None:
        raise AssertionError(f"protocol.js: no 'export const {name} = ...;'")
    return m.group(1)


def _js_strings(text: str) -> list[str]:
    return re.findall(r"'([^'\\]*)'", text)


def _header_offsets() -> dict[str, int]:
    """The byte offset of each FRAME_HEADER field, from its struct format."""
    fields = ["magic", "version", "flags", "seq", "n", "time", "lo", "hi", "cLo", "cHi", "mode"]
    codes = re.findall(r"\d*[a-zA-Z]", protocol.FRAME_HEADER.format[1:])
    out, prefix = {}, "<"
    for name, code in zip(fields, codes, strict=False):
        out[name] = struct.calcsize(prefix)
        prefix += code
    return out


def page_mismatches(files: dict[str, str]) -> list[str]:
    """Where the page's files (name -> text) disagree with the Python protocol: one line
    each, empty when they agree."""
    js = files["protocol.js"]
    problems = []

    def check(what: str, page: Any, python: Any) -> None:
        if page != python:
            problems.append(f"{what}: the page has {page!r}, protocol.py {python!r}")

    check("PROTOCOL_VERSION", int(_js_const(js, "PROTOCOL_VERSION")), protocol.PROTOCOL_VERSION)
    check("HEADER_BYTES", int(_js_const(js, "HEADER_BYTES")), protocol.FRAME_HEADER.size)
    check(
        "MAX_PARTICLES",
        int(_js_const(js, "MAX_PARTICLES").replace("_", "")),
        protocol.MAX_PARTICLES,
    )
    check("COLOUR_MODES", _js_strings(_js_const(js, "COLOUR_MODES")), list(protocol.COLOUR_MODES))
    units = re.findall(r"(\w+):", _js_const(js, "COLOUR_UNITS"))
    check("COLOUR_UNITS' modes", units, list(protocol.COLOUR_MODES))
    magic = re.search(r"magic !== '(\w+)'", js)
    check("the frame magic", magic and magic.group(1), protocol.MAGIC.decode())
    off = re.search(r"const OFF = \{(.+?)\};", js, flags=re.DOTALL)
    page_off = {k: int(v) for k, v in re.findall(r"(\w+): (\d+)", off.group(1) if off else "")}
    check("the header offsets (OFF)", page_off, _header_offsets())
    check(
        "the header format in the comment",
        (re.search(r'FRAME_HEADER: "([^"]+)"', js) or [None, None])[1],
        protocol.FRAME_HEADER.format,
    )
    # what the page sends: message types, and the literal actions of control and record
    for name, text in files.items():
        for kind in re.findall(r"type: '(\w+)'", text):
            if kind not in COMMANDS:
                problems.append(f"{name} sends {kind!r}, not a client message type")
        for kind, allowed in (
            ("control", protocol.CONTROL_ACTIONS),
            ("record", protocol.RECORD_ACTIONS),
        ):
            sent = re.findall(rf"\b{kind}\(([^)]*)\)", text)
            sent += re.findall(rf"type: '{kind}', action: ([^}}]*)\}}", text)
            for action in _js_strings(" ".join(sent)):
                if action not in allowed:
                    problems.append(f"{name} sends {kind} {action!r}, not one of {allowed}")
    return problems


def _page_files() -> dict[str, str]:
    return {p.name: p.read_text(encoding="utf-8") for p in sorted(STATIC.glob("*.js"))}


def test_the_page_agrees_with_the_protocol() -> None:
    assert page_mismatches(_page_files()) == []


def test_the_page_actions_are_found_at_all() -> None:
    """The action check reads what it should (else it could pass by finding nothing)."""
    files = _page_files()
    sent = re.findall(r"\bcontrol\(([^)]*)\)", files["panel.js"] + files["app.js"])
    assert {"start", "pause", "step"} <= set(_js_strings(" ".join(sent)))


@pytest.mark.parametrize(
    ("file", "old", "new", "needle"),
    [
        ("protocol.js", "PROTOCOL_VERSION = 1;", "PROTOCOL_VERSION = 2;", "PROTOCOL_VERSION"),
        ("protocol.js", "HEADER_BYTES = 64;", "HEADER_BYTES = 60;", "HEADER_BYTES"),
        ("protocol.js", "'pressure', 'plain'", "'plain', 'pressure'", "COLOUR_MODES"),
        ("protocol.js", "MAX_PARTICLES = 2_000_000", "MAX_PARTICLES = 1_000_000", "MAX_PART"),
        ("protocol.js", "cLo: 48", "cLo: 44", "offsets"),
        ("protocol.js", "plain: ''", "flat: ''", "COLOUR_UNITS"),
        ("app.js", "type: 'set_params'", "type: 'set_param'", "'set_param'"),
        ("panel.js", "control('step')", "control('stepp')", "'stepp'"),
        ("app.js", "action: 'reset'", "action: 'restart'", "'restart'"),
    ],
)
def test_a_page_that_disagrees_is_caught(file, old, new, needle) -> None:
    files = _page_files()
    assert old in files[file]
    files[file] = files[file].replace(old, new)
    problems = page_mismatches(files)
    assert problems and needle in " ".join(problems)
