"""The viewer's server (hybridfluid.viewer.server and .runner) against a real socket.

Each test starts a real server on a free loopback port, in a thread with its own event loop,
around a small dam break (about 1500 particles), and talks to it with aiohttp's client: the
token and origin rules, the static files, the WebSocket handshake, frames, every client
message, latest-wins delivery, blow-ups and shutdown. The last tests drive the
``hybridfluid view`` command, one of them as a real process stopped with Ctrl-C (SIGINT).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
import yarl

from conftest import STATIC_SECRET as SECRET
from hybridfluid.cli import main
from hybridfluid.params import PARAM_SPECS
from hybridfluid.viewer import protocol
from hybridfluid.viewer import runner as runner_module
from hybridfluid.viewer import server as server_module
from hybridfluid.viewer.runner import SimRunner
from hybridfluid.viewer.server import (
    ServerThread,
    ViewerError,
    ViewerServer,
    make_app,
)

# every test here may start a subprocess or a server: the kernels are compiled first
pytestmark = pytest.mark.usefixtures("warm_kernels")

TOKEN = "test-token-0123456789"
PARTICLES = 1500
TIMEOUT = 30.0  # per wait for one message; generous for a loaded machine


# --- the server in a thread ------------------------------------------------------------------


class Viewer(ServerThread):
    """The library's ServerThread with the page's origin at hand."""

    @property
    def origin(self) -> str:
        return self.base


@contextlib.contextmanager
def viewer(
    static_dir: Path,
    *,
    scene: str = "dam_break",
    overrides: dict[str, Any] | None = None,
    port: int = 0,
    max_fps: float = server_module.MAX_FPS,
    record_dir: Path | None = None,
) -> Iterator[Viewer]:
    # sessions (the Record button) into the test's folder, never the working directory
    record_dir = record_dir or static_dir.parent / "sessions"
    runner = SimRunner(
        scene, overrides={"particles": PARTICLES, **(overrides or {})}, record_dir=record_dir
    )
    server = ViewerServer(runner, token=TOKEN, static_dir=static_dir, max_fps=max_fps)
    v = Viewer(server).start(port)
    try:
        yield v
    finally:
        v.stop()


def run(coro) -> Any:
    """Run a client scenario in this (the test's) thread, with an overall time limit."""
    return asyncio.run(asyncio.wait_for(coro, 180))


# --- client helpers ---------------------------------------------------------------------------


def session() -> aiohttp.ClientSession:
    # unsafe=True: keep cookies from an IP-address host (127.0.0.1)
    return aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True))


async def connect(s: aiohttp.ClientSession, v: Viewer, *, hello: bool = True):
    ws = await s.ws_connect(f"{v.base}/ws?token={TOKEN}", origin=v.origin)
    if hello:
        await send(ws, "hello", version=protocol.PROTOCOL_VERSION)
        welcome = await next_event(ws, "welcome")
        ws.welcome = welcome  # type: ignore[attr-defined]
    return ws


async def send(ws, kind: str, **fields: Any) -> None:
    await ws.send_str(json.dumps({"type": kind, **fields}))


def _pending(ws) -> collections.deque:
    """Messages read past while waiting for a reply, to be received again in order."""
    if not hasattr(ws, "hf_pending"):
        ws.hf_pending = collections.deque()
    return ws.hf_pending


async def receive(ws, timeout: float = TIMEOUT) -> aiohttp.WSMessage:
    pending = _pending(ws)
    if pending:
        return pending.popleft()
    msg = await ws.receive(timeout=timeout)
    if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
        raise ConnectionError(f"socket closed: {msg}")
    return msg


async def next_event(ws, kind: str, *, timeout: float = TIMEOUT, where=None) -> dict:
    """The next event of ``kind`` (frames and other events are skipped)."""
    deadline = time.monotonic() + timeout
    while True:
        msg = await receive(ws, max(0.01, deadline - time.monotonic()))
        if msg.type == aiohttp.WSMsgType.TEXT:
            event = json.loads(msg.data)
            if event["type"] == kind and (where is None or where(event)):
                return event


async def next_frame(ws, *, timeout: float = TIMEOUT, where=None) -> protocol.DecodedFrame:
    deadline = time.monotonic() + timeout
    while True:
        msg = await receive(ws, max(0.01, deadline - time.monotonic()))
        if msg.type == aiohttp.WSMsgType.BINARY:
            frame = protocol.decode_frame(msg.data)
            if where is None or where(frame):
                return frame


async def reply(ws, kind: str, ref: str, **fields: Any) -> dict:
    """Send a message with an id and return its ack or error; what arrived before the reply
    is received again by the next receive/next_event/next_frame, in order."""
    await send(ws, kind, id=ref, **fields)
    deadline = time.monotonic() + TIMEOUT
    before = []
    while True:
        msg = await receive(ws, max(0.01, deadline - time.monotonic()))
        if msg.type == aiohttp.WSMsgType.TEXT:
            event = json.loads(msg.data)
            if event["type"] in ("ack", "error") and event.get("ref") == ref:
                ws.hf_pending = collections.deque(before) + _pending(ws)
                return event
        before.append(msg)


async def acked(ws, kind: str, ref: str, **fields: Any) -> None:
    event = await reply(ws, kind, ref, **fields)
    assert event["type"] == "ack", event


# --- HTTP: token, cookie, host, static files --------------------------------------------------


def test_page_without_token_is_forbidden(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            for path in ("/", "/static/app.js", "/static/index.html", "/nope"):
                async with s.get(v.base + path) as r:
                    assert r.status == 403, path
                    assert "hf test page" not in await r.text()
            async with s.get(v.base + "/?token=wrong") as r:
                assert r.status == 403
            async with s.get(
                v.base + "/", cookies={server_module.cookie_name(v.port): "wrong"}
            ) as r:
                assert r.status == 403

    with viewer(static_dir) as v:
        run(scenario(v))


def test_token_sets_cookie_and_redirects(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            async with s.get(f"{v.base}/?token={TOKEN}", allow_redirects=False) as r:
                assert r.status in (302, 303)
                assert r.headers["Location"] == "/"
                cookie = r.headers["Set-Cookie"]
                assert f"{server_module.cookie_name(v.port)}={TOKEN}" in cookie
                for attribute in ("HttpOnly", "SameSite=Strict", "Path=/"):
                    assert attribute.lower() in cookie.lower(), cookie
            # the page's other query parameters survive the login (?look=surface)
            url = f"{v.base}/?look=surface&token={TOKEN}&x=1"
            async with s.get(url, allow_redirects=False) as r:
                assert r.status == 303 and r.headers["Location"] == "/?look=surface&x=1"
            # the cookie alone now opens the page and the files
            async with s.get(v.base + "/") as r:
                assert r.status == 200
                assert "hf test page" in await r.text()
                assert r.headers["X-Content-Type-Options"] == "nosniff"
            async with s.get(v.base + "/static/app.js") as r:
                assert r.status == 200
                assert r.content_type == "text/javascript"
                assert "answer = 42" in await r.text()
            async with s.get(v.base + "/static/vendor/three.module.js") as r:
                assert r.status == 200
            async with s.get(v.base + "/static/missing.js") as r:
                assert r.status == 404
        # a script may give the token in the query instead of a cookie
        async with (
            aiohttp.ClientSession() as s2,
            s2.get(f"{v.base}/static/app.js?token={TOKEN}") as r,
        ):
            assert r.status == 200

    with viewer(static_dir) as v:
        run(scenario(v))


TRAVERSALS = [
    "/static/../secret.txt",
    "/static/%2e%2e/secret.txt",
    "/static/%2E%2E/secret.txt",
    "/static/..%2fsecret.txt",
    "/static/..%2Fsecret.txt",
    "/static/%2e%2e%2fsecret.txt",
    "/static/vendor/../../secret.txt",
    "/static/vendor/%2e%2e/%2e%2e/secret.txt",
    "/static/..%5csecret.txt",
    "/static/.%2e/secret.txt",
    "/static//etc/passwd",
    "/static/%2fetc%2fpasswd",
    "/static/.hidden",
    "/static/./app.js",
    "/static/app.js%00.png",
    "/../secret.txt",
    "/%2e%2e/secret.txt",
]


def test_path_traversal_is_not_served(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            async with s.get(f"{v.base}/?token={TOKEN}") as r:
                assert r.status == 200
            for path in TRAVERSALS:
                # encoded=True: send the path as written, not normalised by the client
                url = yarl.URL(v.base + path, encoded=True)
                async with s.get(url) as r:
                    body = await r.text(errors="replace")
                    assert r.status in (400, 403, 404), (path, r.status)
                    assert SECRET not in body and "root:" not in body, path

    with viewer(static_dir) as v:
        run(scenario(v))


def test_foreign_host_header_is_refused(static_dir: Path) -> None:
    """DNS rebinding: a page at evil.example resolving to 127.0.0.1 sends its own Host."""

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            for host in (f"evil.example:{v.port}", "evil.example", f"127.0.0.1.evil:{v.port}"):
                async with s.get(
                    f"{v.base}/?token={TOKEN}", headers={"Host": host}, allow_redirects=False
                ) as r:
                    assert r.status == 403, host
            for host in (f"localhost:{v.port}", f"127.0.0.1:{v.port}"):
                async with s.get(
                    f"{v.base}/?token={TOKEN}", headers={"Host": host}, allow_redirects=False
                ) as r:
                    assert r.status == 303, host

    with viewer(static_dir) as v:
        run(scenario(v))


# --- WebSocket: who may connect ---------------------------------------------------------------


def test_websocket_without_token_is_refused(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with aiohttp.ClientSession() as s:
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await s.ws_connect(f"{v.base}/ws", origin=v.origin)
            assert info.value.status == 403
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await s.ws_connect(f"{v.base}/ws?token=nope", origin=v.origin)
            assert info.value.status == 403

    with viewer(static_dir) as v:
        run(scenario(v))


def test_websocket_from_foreign_origin_is_refused(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            async with s.get(f"{v.base}/?token={TOKEN}") as r:
                assert r.status == 200  # the cookie is set: only the origin is wrong
            for origin in ("http://evil.example", f"http://localhost:{v.port + 1}", "null"):
                with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                    await s.ws_connect(f"{v.base}/ws", origin=origin)
                assert info.value.status == 403, origin
            with pytest.raises(aiohttp.WSServerHandshakeError):
                await s.ws_connect(f"{v.base}/ws")  # no Origin at all
            ws = await s.ws_connect(f"{v.base}/ws", origin=v.origin)  # the cookie is enough
            await ws.close()

    with viewer(static_dir) as v:
        run(scenario(v))


# --- WebSocket: handshake, frames, messages ---------------------------------------------------


def test_handshake_welcome_and_frames(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await s.ws_connect(f"{v.base}/ws?token={TOKEN}", origin=v.origin)
            # nothing but an error until hello
            await send(ws, "ping", t=1, id="early")
            error = await next_event(ws, "error")
            assert error["ref"] == "early" and "first message must be hello" in error["message"]
            await send(ws, "hello", version=protocol.PROTOCOL_VERSION + 1, id="v")
            error = await next_event(ws, "error")
            assert error["ref"] == "v" and "not supported" in error["message"]
            await send(ws, "hello", version=protocol.PROTOCOL_VERSION, id="h")
            welcome = await next_event(ws, "welcome")
            sim = v.runner.sim
            assert welcome["version"] == protocol.PROTOCOL_VERSION
            assert welcome["token_required"] is True
            assert welcome["running"] is True
            assert {spec["name"] for spec in welcome["specs"]} == set(PARAM_SPECS)
            assert welcome["params"] == json.loads(json.dumps(sim.params.to_dict()))
            assert "dam_break" in welcome["scenes"] and "drop" in welcome["scenes"]
            scene = welcome["scene"]
            assert scene["name"] == "dam_break" and scene["n"] == sim.n
            assert scene["particles"] == PARTICLES
            assert scene["lo"] == [0.0, 0.0, 0.0] and scene["hi"] == [1.6, 0.8, 0.4]
            assert scene["spacing"] == pytest.approx(sim.spacing)
            assert tuple(scene) == protocol.SCENE_INFO_KEYS
            assert scene["obstacles"] == [] and scene["periodic"] == [False, False, False]
            assert (await next_event(ws, "ack"))["ref"] == "h"

            lo, hi = sim.domain
            seqs, times = [], []
            for _ in range(3):
                f = await next_frame(ws)
                assert f.x.shape == (sim.n, 3)
                assert np.all(np.isfinite(f.x))
                assert np.all(f.x >= lo - 1e-6) and np.all(f.x <= hi + 1e-6)
                np.testing.assert_allclose(f.lo, lo)
                np.testing.assert_allclose(f.hi, hi, rtol=1e-6)
                assert f.colour_mode == "speed"
                seqs.append(f.seq)
                times.append(f.time)
            assert seqs == sorted(seqs) and len(set(seqs)) == 3
            assert times[-1] > 0  # the simulation runs from the start
            # the fluid starts in the left 0.3 m of the tank, and has not left it yet
            assert np.median(f.x[:, 0]) < 0.8

            status = await next_event(ws, "status", where=lambda e: e["steps_per_s"] > 0)
            for key in ("time", "steps", "steps_per_s", "frames_per_s", "rtf", "density_error"):
                assert isinstance(status[key], int | float), key
            assert status["clients"] == 1 and status["n"] == sim.n
            assert status["running"] is True
            # every frame is `substeps` steps; the real-time factor is sim s per wall s
            substeps = sim.params.substeps
            assert status["frames_per_s"] * substeps == pytest.approx(status["steps_per_s"])
            assert 0 < status["rtf"] < status["steps_per_s"] * sim.params.time_step * 1.001
            assert 0 <= status["density_error"] <= status["density_error_max"] < 0.2

            # the density of a known state, the column one batch after rest: left running,
            # the frame came at whatever time the waits above took (0.5 to 0.95 s on a quiet
            # machine), and by 0.9 s the surge splashes and a lone droplet reads ~260 kg/m^3
            await acked(ws, "control", "p", action="pause")
            await acked(ws, "control", "r", action="reset")
            await acked(ws, "control", "s", action="step")
            await send(ws, "view", colour_by="density", id="c")
            assert (await next_event(ws, "ack"))["ref"] == "c"
            f = await next_frame(ws, where=lambda f: f.colour_mode == "density" and f.time > 0)
            # kg/m^3: near the rest density inside, lower at the free surface
            assert abs(np.median(f.colour) - 1000.0) < 100.0
            assert np.all((f.colour > 300.0) & (f.colour < 1500.0))
            await send(ws, "ping", t=12.5, id="p")
            assert (await next_event(ws, "pong"))["t"] == 12.5
            await ws.close()

    with viewer(static_dir) as v:
        run(scenario(v))


def test_set_params_changes_the_simulation_and_is_broadcast(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            a = await connect(s, v)
            b = await connect(s, v)
            assert v.runner.sim.params.viscosity != 1.25
            await acked(a, "set_params", "a1", params={"viscosity": 1.25, "substeps": 2})
            assert v.runner.sim.params.viscosity == 1.25
            assert v.runner.sim.params.substeps == 2
            for ws in (a, b):
                event = await next_event(ws, "params")
                assert event["params"]["viscosity"] == 1.25
                assert event["params"] == json.loads(json.dumps(v.runner.sim.params.to_dict()))
                assert sorted(event["changed"]) == ["substeps", "viscosity"]
            status = await next_event(b, "status")
            assert status["clients"] == 2
            # a refused value changes nothing
            error = await reply(a, "set_params", "a2", params={"viscosity": 1.0, "cfl_number": 5})
            assert error["type"] == "error" and "cfl_number" in error["message"]
            assert v.runner.sim.params.viscosity == 1.25
            # so does a value the simulation itself refuses (h outside 1.2..5 spacings)
            h = 10 * v.runner.sim.spacing
            error = await reply(a, "set_params", "a3", params={"smoothing_length": h})
            assert error["type"] == "error" and "smoothing_length" in error["message"]
            await a.close()
            await b.close()

    with viewer(static_dir) as v:
        run(scenario(v))


def test_malformed_messages_get_errors_and_the_server_goes_on(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            await ws.send_str("this is not json")
            assert "not valid JSON" in (await next_event(ws, "error"))["message"]
            await ws.send_bytes(b"\x00\x01\x02")
            assert "binary" in (await next_event(ws, "error"))["message"]
            await ws.send_str(json.dumps({"type": "push", "id": 7, "origin": [0, 0, 0]}))
            error = await next_event(ws, "error")
            assert error["ref"] == 7 and "direction" in error["message"]
            await ws.send_str(json.dumps({"type": "ping", "t": 1, "pad": "x" * 20000}))
            assert "larger than" in (await next_event(ws, "error"))["message"]
            await ws.send_str(
                '{"type": "push", "origin": [1e400, 0, 0], "direction": [0,0,1], '
                '"velocity": [0, 0, 0], "id": "inf"}'
            )
            error = await next_event(ws, "error")
            assert error["ref"] == "inf" and "finite" in error["message"]
            await send(ws, "load_scene", scene="/etc/passwd", id=8)
            assert "scene must be one of" in (await next_event(ws, "error"))["message"]
            # still serving: a valid message works, frames still come
            await send(ws, "ping", t=3, id=9)
            assert (await next_event(ws, "pong"))["t"] == 3
            await next_frame(ws)
            # a message far above the limit is cut off by the WebSocket itself (close 1009)
            await ws.send_str("x" * (server_module.WS_MAX_MSG_SIZE + 10))
            with pytest.raises(ConnectionError):
                while True:
                    await receive(ws)
            assert ws.close_code == 1009
            # and the server serves the next client
            ws2 = await connect(s, v)
            await next_frame(ws2)
            await ws2.close()

    with viewer(static_dir) as v:
        run(scenario(v))


def test_pause_step_reset(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        runner = v.runner
        async with session() as s:
            ws = await connect(s, v)
            await next_frame(ws, where=lambda f: f.time > 0)
            await acked(ws, "control", "p", action="pause")
            assert runner.running is False
            t1, steps1 = runner.sim.time, runner.sim.steps
            await asyncio.sleep(0.4)
            assert (runner.sim.time, runner.sim.steps) == (t1, steps1)  # time stops
            status = await next_event(ws, "status")
            assert status["running"] is False and status["time"] == t1
            assert status["steps_per_s"] == status["frames_per_s"] == status["rtf"] == 0
            assert status["batch_s"] == 0.0  # no batch in progress
            await acked(ws, "control", "s", action="step")  # one frame's worth
            assert runner.sim.steps == steps1 + runner.sim.params.substeps
            assert runner.sim.time > t1
            f = await next_frame(ws, where=lambda f: f.time > t1)
            assert f.time == runner.sim.time
            await asyncio.sleep(0.3)
            assert runner.sim.steps == steps1 + runner.sim.params.substeps  # still paused
            await acked(ws, "control", "r", action="reset")
            assert (runner.sim.time, runner.sim.steps) == (0.0, 0)
            # the scene event and the reset state's frame, in whichever order they come (the
            # events and the latest-wins frames travel by separate queues)
            scene, frame = None, None
            deadline = time.monotonic() + TIMEOUT
            while scene is None or frame is None:
                msg = await receive(ws, max(0.01, deadline - time.monotonic()))
                if msg.type == aiohttp.WSMsgType.BINARY:
                    decoded = protocol.decode_frame(msg.data)
                    frame = decoded if decoded.time == 0.0 else frame
                elif json.loads(msg.data)["type"] == "scene":
                    scene = json.loads(msg.data)
            assert scene["scene"]["n"] == runner.sim.n and scene["running"] is False
            await acked(ws, "control", "g", action="start")
            assert runner.running is True
            await next_frame(ws, where=lambda f: f.time > 0)
            await ws.close()

    with viewer(static_dir) as v:
        run(scenario(v))


def test_status_tells_how_long_a_batch_in_progress_has_run(static_dir: Path, monkeypatch) -> None:
    # (the page explains a long first batch: the kernels compiling on a first run); a
    # batch ends after BATCH_BUDGET_S of wall time: lifted here so that one runs for long
    monkeypatch.setattr(runner_module, "BATCH_BUDGET_S", 60.0)

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            status = await next_event(ws, "status", where=lambda e: e["batch_s"] > 0.2)
            assert status["running"] is True and status["batch_s"] < 60, status
            # the batch ends: its steps are counted
            done = status["steps"] + 1000
            await next_event(ws, "status", where=lambda e: e["steps"] >= done)
            await acked(ws, "control", "p", action="pause")
            # a status computed before the pause may still arrive after its ack: the first
            # paused one counts
            paused = await next_event(ws, "status", where=lambda e: not e["running"])
            assert paused["batch_s"] == 0.0
            await ws.close()

    # one displayed frame of 1,000 substeps at 1,500 particles: ~1.5 s of stepping here
    with viewer(static_dir, overrides={"substeps": 1000}) as v:
        run(scenario(v))


def test_load_scene_switches_and_keeps_the_command_line_overrides(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        runner = v.runner
        n_before = runner.sim.n
        async with session() as s:
            a = await connect(s, v)
            b = await connect(s, v)
            await acked(a, "load_scene", "l", scene="drop", particles=800)
            assert runner.sim.scene.name == "drop"
            assert runner.sim.n != n_before and abs(runner.sim.n - 800) < 200
            assert runner.sim.params.viscosity == 3.0  # the --set override survives
            for ws in (a, b):
                event = await next_event(ws, "scene")
                assert event["scene"]["name"] == "drop" and event["scene"]["n"] == runner.sim.n
                assert event["params"]["viscosity"] == 3.0
            f = await next_frame(b, where=lambda f: len(f.x) == runner.sim.n)
            assert np.all(np.isfinite(f.x))
            # particles: null takes the command line's count
            await acked(a, "load_scene", "l2", scene="dam_break", particles=None)
            assert runner.sim.scene.particles == PARTICLES and runner.sim.n == n_before
            # params override the scene's, the reset-only ones too (the panel's "on Reset")
            await acked(
                a, "load_scene", "l3", scene="dam_break", params={"solver": "flip", "flip_cell": 3}
            )
            assert runner.sim.params.solver == "flip" and runner.sim.params.flip_cell == 3.0
            assert runner.sim.params.viscosity == 3.0
            event = await next_event(b, "scene", where=lambda e: e["params"]["solver"] == "flip")
            assert event["params"]["flip_cell"] == 3.0
            # a bad one is refused by name, and the scene in use stays
            sim = runner.sim
            for params, named in (
                ({"flip_cell": 9}, "flip_cell"),
                ({"no_such": 1}, "no_such"),
                ({"substeps": 1000}, "substeps"),  # a live one: its live range
                ([1, 2], "params must be an object"),
            ):
                event = await reply(a, "load_scene", "bad", scene="drop", params=params)
                assert event["type"] == "error" and named in event["message"], event
            assert runner.sim is sim
            await a.close()
            await b.close()

    with viewer(static_dir, overrides={"viscosity": 3.0}) as v:
        run(scenario(v))


def test_push_moves_the_fluid_near_the_ray_only(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        runner = v.runner
        async with session() as s:
            ws = await connect(s, v)
            await acked(ws, "control", "p", action="pause")
            await acked(ws, "control", "r", action="reset")  # at rest
            radius = 0.06
            await acked(
                ws, "set_params", "q", params={"pointer_radius": radius, "pointer_strength": 2.0}
            )
            # straight down onto the middle of the water column's top (0..0.3, 0..0.6, 0..0.4)
            origin, direction = [0.15, 0.79, 0.2], [0.0, -1.0, 0.0]
            await acked(
                ws, "push", "x", origin=origin, direction=direction, velocity=[1.5, 0.0, 0.0]
            )
            await acked(ws, "control", "s", action="step")
            x, vel = runner.sim.state.x, runner.sim.state.v
            d = np.hypot(x[:, 0] - origin[0], x[:, 2] - origin[2])  # distance to the ray
            near = (d < 0.5 * radius) & (x[:, 1] > 0.5)
            far = d > 3 * radius
            assert near.sum() >= 3 and far.sum() > 100
            # forced to 1.5 m/s x pointer_strength 2 = 3 m/s along x
            assert np.median(vel[near, 0]) > 2.0
            assert np.max(np.linalg.norm(vel[far], axis=1)) < 0.5
            await ws.close()

    with viewer(static_dir) as v:
        run(scenario(v))


@pytest.mark.parametrize("max_fps", [server_module.MAX_FPS, 0.0])
def test_latest_wins_a_slow_client_gets_recent_frames(static_dir: Path, max_fps: float) -> None:
    """A client that stops reading is not sent a queue of old frames: once it reads again
    it reaches the newest frame after at most what the socket buffers held (some 850 kB on
    Linux loopback, about 70 frames of 12 kB here), the frames published meanwhile skipped.
    With no cap on the frame rate (max_fps 0) the sender fills the buffers and then waits;
    with the cap it also skips what comes faster than the cap. The simulation never waits
    for the client."""
    published = 300

    async def scenario(v: Viewer) -> None:
        runner = v.runner
        async with session() as s:
            ws = await connect(s, v)
            await acked(ws, "control", "p", action="pause")
            # the client stops reading, and `published` frames are published over ~3 s,
            # long enough to fill every buffer on the way (commands go to the runner itself:
            # the client's socket stays unread)
            for _ in range(published):
                await asyncio.wrap_future(runner.step_once())
                await asyncio.sleep(0.0075)
            steps = runner.sim.steps
            newest = runner.latest()[0]
            seqs = []
            while not seqs or seqs[-1] < newest:
                seqs.append((await next_frame(ws)).seq)
            assert seqs[-1] == newest
            assert len(seqs) <= published // 2, seqs  # a queue would hold them all
            assert np.diff(seqs).max() > 10, seqs  # frames were skipped
            # the simulation does not wait for a client that does not read
            await asyncio.wrap_future(runner.start())
            await asyncio.sleep(0.5)
            assert runner.sim.steps > steps
            await ws.close()

    with viewer(static_dir, overrides={"substeps": 1}, max_fps=max_fps) as v:
        run(scenario(v))


def test_blow_up_pauses_with_finite_positions(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        runner = v.runner
        async with session() as s:
            ws = await connect(s, v)
            other = await connect(s, v)
            await send(ws, "set_params", params={"time_stepping": "fixed", "time_step": 0.005})
            for client in (ws, other):
                event = await next_event(client, "blowup")
                assert "blew up" in event["message"] and event["cause"]
                assert event["step"] >= 1 and event["time"] > 0
            assert runner.running is False
            x = runner.sim.state.x
            assert np.all(np.isfinite(x)) and np.all(np.isfinite(runner.sim.state.v))
            status = await next_event(ws, "status")
            assert status["running"] is False
            # no frame of the blown-up state: the newest one is of the last good state
            f = protocol.decode_frame(runner.latest()[1])
            assert f.time <= event["time"] and np.all(np.isfinite(f.x))
            # the user can fix the parameter and go on
            await acked(ws, "control", "r", action="reset")
            await acked(ws, "control", "g", action="start")
            await next_frame(ws, where=lambda f: f.time > 0)
            await ws.close()
            await other.close()

    # WCSPH pinned: a fixed step past its acoustic limit blows up (PBF is stable there)
    with viewer(static_dir, overrides={"solver": "wcsph"}) as v:
        run(scenario(v))


def test_record_start_and_stop_write_a_session_and_tell_every_client(
    static_dir: Path, tmp_path: Path
) -> None:
    from hybridfluid.session import read_session

    folder = tmp_path / "my-sessions"

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            a = await connect(s, v)
            b = await connect(s, v)
            assert a.welcome["recording"] == {"active": False, "path": None, "lines": 0}
            # bad payloads are refused, and the server goes on
            error = await reply(a, "record", "r0", action="rewind")
            assert error["type"] == "error" and "record: action must be one of" in error["message"]
            error = await reply(a, "record", "r1", action="stop")
            assert error["type"] == "error" and error["message"] == "not recording"
            await acked(a, "record", "r2", action="start")
            for ws in (a, b):
                event = await next_event(ws, "recording")
                assert event["active"] is True and event["error"] is None
                path = Path(event["path"])
                assert path.parent == folder.absolute() and path.name.startswith("dam_break-")
            error = await reply(b, "record", "r3", action="start")
            assert error["type"] == "error" and "already recording to" in error["message"]
            # a page that connects now is told it is recording
            c = await connect(s, v)
            assert c.welcome["recording"]["active"] is True
            assert c.welcome["recording"]["path"] == str(path)
            await acked(a, "set_params", "p", params={"viscosity": 1.25})
            await acked(
                a, "push", "x", origin=[0.15, 0.79, 0.2], direction=[0, -1, 0], velocity=[1, 0, 0]
            )
            await next_frame(a)
            await acked(b, "record", "r4", action="stop")
            for ws in (a, b, c):
                event = await next_event(ws, "recording", where=lambda e: not e["active"])
                assert event["path"] == str(path) and event["lines"] > 3
            await send(a, "ping", t=7)
            assert (await next_event(a, "pong"))["t"] == 7
            for ws in (a, b, c):
                await ws.close()
        recorded = read_session(path)
        kinds = [r.kind for r in recorded.records]
        assert recorded.complete and "set_params" in kinds and "push" in kinds

    with viewer(static_dir, record_dir=folder) as v:
        run(scenario(v))


def test_record_into_a_folder_that_cannot_be_made_is_an_error_reply(
    static_dir: Path, tmp_path: Path
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            error = await reply(ws, "record", "r", action="start")
            assert error["type"] == "error"
            assert "cannot create the session folder" in error["message"]
            await next_frame(ws)  # still serving
            await ws.close()

    with viewer(static_dir, record_dir=blocker / "sessions") as v:
        run(scenario(v))


# --- ports and shutdown -----------------------------------------------------------------------


def test_taken_port_moves_on_and_port_is_freed_after_stop(static_dir: Path) -> None:
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    taken = blocker.getsockname()[1]
    try:
        with viewer(static_dir, port=taken) as v:
            assert taken < v.port <= taken + 20
            port = v.port

            async def until_closed() -> int | None:
                async with session() as s:
                    ws = await connect(s, v)
                    await next_frame(ws)
                    closing = asyncio.get_running_loop().run_in_executor(None, v.stop)
                    with pytest.raises(ConnectionError):
                        while True:
                            await receive(ws)
                    await closing
                    return ws.close_code

            assert run(until_closed()) == 1001  # "going away"
            assert not v.runner.alive  # the simulation thread has ended
        # the same port can be bound again at once (by the next viewer, as a user would)
        with viewer(static_dir, port=port) as again:
            assert again.port == port
    finally:
        blocker.close()


def test_no_free_port_is_a_viewer_error(static_dir: Path) -> None:
    blockers = []
    try:
        first = socket.socket()
        first.bind(("127.0.0.1", 0))
        first.listen()
        blockers.append(first)
        base = first.getsockname()[1]
        for p in range(base + 1, base + 3):
            b = socket.socket()
            try:
                b.bind(("127.0.0.1", p))
            except OSError:
                b.close()
                continue
            b.listen()
            blockers.append(b)
        runner = SimRunner("dam_break", overrides={"particles": 500})
        server = ViewerServer(runner, token=TOKEN, static_dir=static_dir)
        with pytest.raises(ViewerError, match="no free port"):
            asyncio.run(server.start(port=base, tries=3))
        assert not runner.alive
    finally:
        for b in blockers:
            b.close()


def test_make_app_runs_under_aiohttp_test_server(static_dir: Path) -> None:
    from aiohttp.test_utils import TestClient, TestServer

    async def scenario() -> None:
        runner = SimRunner("dam_break", overrides={"particles": 500})
        app = make_app(runner, token=TOKEN, static_dir=static_dir)
        async with TestClient(TestServer(app)) as client:
            r = await client.get("/")
            assert r.status == 403
            r = await client.get(f"/?token={TOKEN}")
            assert r.status == 200 and "hf test page" in await r.text()
        assert not runner.alive

    run(scenario())


# --- hybridfluid view ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["view", "no_such_scene", "--no-browser"], "unknown scene"),
        (["view", "--set", "bogus=1", "--no-browser"], "bogus"),
        (["view", "--set", "viscosity=-1", "--no-browser"], "viscosity"),
        (["view", "--port", "70000", "--no-browser"], "--port"),
        (["view", "--port", "x"], "invalid int"),
    ],
)
def test_view_user_errors_are_one_line(argv, needle, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hybridfluid: error:") and needle in err[0]


def test_view_passes_its_options_to_serve(monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(server_module, "serve", lambda scene, **kw: calls.append((scene, kw)))
    argv = [
        "view",
        "drop",
        "--port",
        "9100",
        "--host",
        "0.0.0.0",
        "--no-browser",
        "--set",
        "particles=2000",
        "--set",
        "viscosity=0.5",
    ]
    assert main(argv) == 0
    scene, kw = calls[0]
    assert scene == "drop"
    assert kw["port"] == 9100 and kw["host"] == "0.0.0.0" and kw["open_browser"] is False
    assert kw["overrides"] == {"particles": 2000, "viscosity": 0.5}
    assert main(["view"]) == 0
    scene, kw = calls[1]
    assert scene == "dam_break" and kw["port"] == 8765 and kw["host"] == "127.0.0.1"
    assert kw["open_browser"] is True and kw["overrides"] == {}


def test_view_process_serves_opens_the_browser_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    """The real command: prints the URL with its token, opens the browser ($BROWSER here, a
    shell that writes its argument down) on a 0600 file that redirects to the URL, never on
    the URL itself (a command line is readable by every local user in /proc/PID/cmdline),
    serves it, and exits 0 on Ctrl-C, port freed and the file gone."""
    opened = tmp_path / "opened.txt"
    env = {**os.environ, "BROWSER": f"/bin/sh -c 'echo \"$0\" > {opened}' %s"}
    env["XDG_STATE_HOME"] = str(tmp_path / "state")  # the kept token: not the user's own
    env.pop("DISPLAY", None)
    cmd = [sys.executable, "-m", "hybridfluid", "view", "--port", "0", "--set", "particles=800"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        url = None
        lines = []
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "?token=" in line:
                url = line.split()[-1]
        assert url is not None, "".join(lines) + proc.stderr.read()
        parsed = yarl.URL(url)
        assert parsed.host == "127.0.0.1" and len(parsed.query["token"]) >= 32

        async def check() -> None:
            async with session() as s:
                async with s.get(url, allow_redirects=False) as r:
                    assert r.status == 303
                async with s.get(url.split("?")[0] + "?token=wrong") as r:
                    assert r.status == 403
                base = f"http://127.0.0.1:{parsed.port}"
                ws = await s.ws_connect(f"{base}/ws", origin=base)
                await send(ws, "hello", version=protocol.PROTOCOL_VERSION)
                welcome = await next_event(ws, "welcome")
                assert welcome["scene"]["particles"] == 800
                await next_frame(ws)
                await ws.close()

        run(check())
        deadline = time.monotonic() + 20
        # the shell's redirect creates the file before echo fills it: wait for the content
        while time.monotonic() < deadline and not (opened.exists() and opened.read_text().strip()):
            time.sleep(0.05)
        argument = opened.read_text().strip()
        token = parsed.query["token"]
        assert token not in argument  # the browser's command line holds no token
        page = Path(yarl.URL(argument).path)
        assert argument.startswith("file://") and page.is_file(), argument
        assert page.stat().st_mode & 0o777 == 0o600  # only this user may read it
        assert page.parent.stat().st_mode & 0o777 == 0o700
        assert f"url={url}" in page.read_text() and f'"{url}"' in page.read_text()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        assert "Traceback" not in err
        assert not page.exists() and not page.parent.exists()  # removed on the way out
        with socket.socket() as probe:  # the port is free again
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(("127.0.0.1", parsed.port))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_view_with_its_output_pipe_closed_serves_and_stops_on_one_ctrl_c(tmp_path: Path) -> None:
    """``hybridfluid view | head -1``: the reader of stdout has gone. The viewer goes on
    serving (its lines go to stderr from then on) and the first Ctrl-C stops it, exit 0
    (it ended at its first line, or ignored the first Ctrl-C and exited 1 on the second)."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # nobody will ever read stdout
    cmd = [sys.executable, "-m", "hybridfluid", "view", "--port", "0", "--no-browser"]
    cmd += ["--set", "particles=800"]
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path)}
    proc = subprocess.Popen(cmd, stdout=write_end, stderr=subprocess.PIPE, text=True, env=env)
    os.close(write_end)
    try:
        url, lines = None, []
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line:
                break
            lines.append(line)
            if "?token=" in line:
                url = line.split()[-1]
        assert url is not None, "".join(lines)
        parsed = yarl.URL(url)

        async def check() -> None:
            async with session() as s:
                base = f"http://127.0.0.1:{parsed.port}"
                ws = await s.ws_connect(f"{base}/ws?token={parsed.query['token']}", origin=base)
                await send(ws, "hello", version=protocol.PROTOCOL_VERSION)
                await next_event(ws, "welcome")
                await next_frame(ws)
                await ws.close()

        run(check())
        proc.send_signal(signal.SIGINT)  # once
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_the_user_token_is_kept_private_and_reused(tmp_path: Path) -> None:
    """The token ``hybridfluid view`` keeps across restarts: created 0600 in a 0700 folder,
    the same on the next start, replaced on request; a file others may read is not used
    (a one-off token then, and a note saying why)."""
    path = tmp_path / "state" / "hybridfluid" / "viewer-token"
    token, note = server_module.user_token(path=path)
    assert note is None and len(token) >= 32
    assert path.stat().st_mode & 0o777 == 0o600
    assert path.parent.stat().st_mode & 0o777 == 0o700
    assert server_module.user_token(path=path) == (token, None)
    fresh, note = server_module.user_token(path=path, new=True)
    assert note is None and fresh != token and path.read_text().strip() == fresh
    path.chmod(0o644)
    one_off, note = server_module.user_token(path=path)
    assert one_off != fresh and note is not None and "other users" in note
    assert path.read_text().strip() == fresh  # left alone


def test_view_uses_the_kept_token_across_restarts(tmp_path: Path, monkeypatch) -> None:
    """``serve`` without a token takes the user's kept one (XDG_STATE_HOME here)."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert server_module.token_path() == tmp_path / "hybridfluid" / "viewer-token"
    seen = []

    async def fake_serve(server, **kw):
        seen.append(server.token)

    monkeypatch.setattr(server_module, "_serve", fake_serve)
    for _ in range(2):
        server_module.serve("dam_break", overrides={"particles": 800}, open_browser=False)
    assert seen[0] == seen[1] == server_module.token_path().read_text().strip()


def test_welcome_and_scene_events_carry_the_scenes_own_start_values(static_dir: Path) -> None:
    """scene_params: what the panel's 'scene defaults' restores, and what its Reset compares
    the values set against; not the values in force after a change or a Reset that kept it."""

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            start = ws.welcome["scene_params"]["xsph_c"]
            assert ws.welcome["params"]["xsph_c"] == start
            await acked(ws, "set_params", "a", params={"xsph_c": start + 0.1})
            ws2 = await connect(s, v)
            assert ws2.welcome["params"]["xsph_c"] == pytest.approx(start + 0.1)
            assert ws2.welcome["scene_params"]["xsph_c"] == start
            # a reload that keeps the value (the panel's Reset) still names the scene's own
            await acked(
                ws2, "load_scene", "b", scene="dam_break", particles=None,
                params={"xsph_c": start + 0.1},
            )  # fmt: skip
            event = await next_event(ws2, "scene")
            assert event["params"]["xsph_c"] == pytest.approx(start + 0.1)
            assert event["scene_params"]["xsph_c"] == start
            # and what a plain reset of that scene restores: the kept value
            assert event["start_params"]["xsph_c"] == pytest.approx(start + 0.1)

    with viewer(static_dir) as v:
        run(scenario(v))
