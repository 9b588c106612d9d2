"""The live loop and the viewer's server under attack (issue 12): each test reproduces one
attack that once made a user wait, dropped a client or printed a traceback.

* a batch of many costly substeps (``substeps = 1000``, ``pbf_iterations = 50``, allowed in a
  scene file) held every command and the socket's reading for minutes; now a command ends the
  batch after the substep in progress, a batch ends after BATCH_BUDGET_S, and the receive loop
  never waits for the simulation;
* floods of cheap messages (hellos, pings, pushes) froze the server, queued without limit or
  dropped a client that read everything; now the welcome is cached, waiting pushes are bounded, the
  receive loop yields after each message and each client is rate-limited with error replies;
* integers beyond the largest float raised OverflowError (a traceback and a misleading 1008);
* two viewers on one host shared a cookie; malformed HTTP printed tracebacks; half-sent HTTP
  connections were held open for an hour;
* a fuzz of every message type and field (2,000 messages here, 20,000 in the slow variant), and
  a 20-minute soak of slider moves every 50 ms (slow).

They drive a real SimRunner and a real server on a loopback port with aiohttp's client, as
tests/test_viewer_server.py does (its helpers are used here).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import random
import socket
import time
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from hybridfluid import Simulation, load_scene
from hybridfluid.params import PARAM_SPECS
from hybridfluid.session import read_session
from hybridfluid.simulation import MAX_PENDING_PUSHES
from hybridfluid.viewer import protocol
from hybridfluid.viewer import runner as runner_module
from hybridfluid.viewer import server as server_module
from hybridfluid.viewer.runner import SimRunner
from hybridfluid.viewer.server import ServerThread, ViewerServer
from test_replay import WAIT_S, wait_until
from test_viewer_server import (
    TIMEOUT,
    TOKEN,
    Viewer,
    connect,
    next_frame,
    receive,
    reply,
    run,
    send,
    session,
    viewer,
)

pytestmark = pytest.mark.usefixtures("warm_kernels")

HEAVY = {"substeps": 1000, "pbf_iterations": 50}
"""A scene's settings that make one batch take ~1000 costly substeps (40 s and more here):
the attack's 197 s reset."""
PARTICLES = 1500


def substep_seconds(runner: SimRunner) -> float:
    """The wall time of one substep so far (the simulation's own clock)."""
    sim = runner.sim
    return sim.wall_seconds / max(sim.steps, 1)


def heavy_runner(folder: Path) -> SimRunner:
    return SimRunner("dam_break", overrides={"particles": PARTICLES, **HEAVY}, record_dir=folder)


def in_a_batch(runner: SimRunner) -> None:
    """Wait until the runner is some way into a batch (a few substeps taken)."""
    steps = runner.sim.steps
    wait_until(lambda: runner.sim.steps >= steps + 3, "a batch under way")


# --- the live loop -----------------------------------------------------------------------------


def test_a_command_is_applied_within_a_substep_of_a_long_batch(tmp_path: Path) -> None:
    runner = heavy_runner(tmp_path)
    try:
        runner.start().result(WAIT_S)
        for command in (lambda: runner.set_params(xsph_c=0.1), runner.reset, runner.pause):
            in_a_batch(runner)
            started = time.perf_counter()
            command().result(WAIT_S)
            waited = time.perf_counter() - started
            one = substep_seconds(runner)
            # before: the rest of the batch, up to 1000 substeps (40 s and more here)
            assert waited < 5 * one + 1.0, (waited, one)
        assert runner.running is False and 0 < runner.sim.steps < 1000
    finally:
        runner.stop()


def test_a_push_ends_a_long_batch_and_its_own_batch_shows_it_after_a_display_frame(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # only the push rule may end these batches (the budget lifted: 1000 substeps, 40 s+)
    monkeypatch.setattr(runner_module, "BATCH_BUDGET_S", 60.0)
    runner = heavy_runner(tmp_path)
    try:
        runner.start().result(WAIT_S)
        in_a_batch(runner)  # a few substeps in: more than PUSH_BATCH_S
        seq0 = runner.latest()[0]
        started = time.perf_counter()
        runner.push(origin=[0.15, 0.79, 0.2], direction=[0, -1, 0], velocity=[1, 0, 0]).result(
            WAIT_S
        )
        applied = time.perf_counter() - started
        one = substep_seconds(runner)
        # applied after the substep in progress (before: the batch's end, 40 s and more)
        assert applied < 3 * one + 1.0, (applied, one)
        # the batch that applied it publishes after its first substep past PUSH_BATCH_S
        wait_until(lambda: runner.latest()[0] >= seq0 + 2, "the push's frame")
        shown = time.perf_counter() - started
        assert shown < 6 * one + 1.0, (shown, one)
        assert runner.sim.steps < 1000
    finally:
        runner.stop()


def test_frames_keep_coming_whatever_substeps_is(tmp_path: Path) -> None:
    runner = heavy_runner(tmp_path)
    try:
        runner.start().result(WAIT_S)
        in_a_batch(runner)
        seq0 = runner.latest()[0]
        time.sleep(2.0)
        frames = runner.latest()[0] - seq0
        assert frames >= 3, frames  # before: none, a frame per 1000 substeps (40 s and more)
        one = substep_seconds(runner)
        # a frame at least every BATCH_BUDGET_S plus a substep
        expected = 2.0 / (runner_module.BATCH_BUDGET_S + one)
        assert frames >= 0.5 * expected, (frames, expected, one)
        assert runner.sim.steps < 1000  # no batch ran to its 1000 substeps
    finally:
        runner.stop()


def test_a_step_publishes_as_it_goes_and_a_pause_ends_it(tmp_path: Path) -> None:
    runner = heavy_runner(tmp_path)
    try:
        runner.pause().result(WAIT_S)
        seq0 = runner.latest()[0]
        step = runner.step_once()
        wait_until(lambda: runner.latest()[0] >= seq0 + 3, "frames during the step")
        assert not step.done()
        runner.pause().result(WAIT_S)  # within a substep, not at the end of 1000
        assert step.result(WAIT_S) is False  # ended before its 1000 substeps
        steps = runner.sim.steps
        assert 0 < steps < 1000
        time.sleep(0.3)
        assert runner.sim.steps == steps  # paused: nothing more
        runner.set_params(substeps=3).result(WAIT_S)
        assert runner.step_once().result(WAIT_S) is True  # a whole step of 3
        assert runner.sim.steps == steps + 3
    finally:
        runner.stop()


def test_queued_pushes_are_bounded(tmp_path: Path) -> None:
    runner = heavy_runner(tmp_path)
    try:
        runner.start().result(WAIT_S)
        runner.start_recording().result(WAIT_S)
        in_a_batch(runner)
        pushes = [
            runner.push(
                origin=[0.05 + 1e-5 * k, 0.79, 0.2], direction=[0, -1, 0], velocity=[1, 0, 0]
            )
            for k in range(10_000)
        ]
        path = Path(runner.stop_recording().result(WAIT_S))
        results = [fut.result(WAIT_S) for fut in pushes]  # each one answered
        assert all(isinstance(hit, bool) for hit in results)
        assert results.count(False) >= 10_000 - 4 * MAX_PENDING_PUSHES  # dropped ones
        lines = [r for r in read_session(path).records if r.kind == "push"]
        # only the newest MAX_PENDING_PUSHES queued reach the simulation at a batch's end
        # (before: all 10,000, queued without limit)
        assert MAX_PENDING_PUSHES <= len(lines) <= 4 * MAX_PENDING_PUSHES, len(lines)
        assert lines[-1].fields["origin"][0] == pytest.approx(0.05 + 1e-5 * 9_999)

    finally:
        runner.stop()


def test_pushes_waiting_for_a_step_are_bounded() -> None:
    sim = Simulation(load_scene("dam_break", particles=PARTICLES))
    for k in range(1000):  # a pointer held over a paused simulation for 17 s
        sim.push([0.05 + 1e-4 * k, 0.79, 0.2], [0, -1, 0], [3.0, 0, 0], radius=0.02)
    assert len(sim._pushes) == MAX_PENDING_PUSHES
    assert sim._pushes[-1].origin[0] == pytest.approx(0.05 + 1e-4 * 999)  # the newest kept
    sim.step(1)
    assert not sim._pushes


def test_a_session_with_batches_cut_short_replays_bit_for_bit(tmp_path: Path) -> None:
    from hybridfluid.replay import replay

    runner = SimRunner(
        "dam_break", overrides={"particles": PARTICLES, "substeps": 200}, record_dir=tmp_path
    )
    try:
        runner.start().result(WAIT_S)
        path = Path(runner.start_recording().result(WAIT_S))
        for k in range(6):  # commands that end batches early, between budget-ended ones
            in_a_batch(runner)
            runner.set_params(xsph_c=0.05 + 0.01 * k).result(WAIT_S)
            runner.push(origin=[0.1, 0.79, 0.2], direction=[0, -1, 0], velocity=[1, 0, 0])
        runner.pause().result(WAIT_S)
        runner.stop_recording().result(WAIT_S)
        last = (runner.sim.steps, runner.sim.time, runner.sim.state.x.copy())
    finally:
        runner.stop()
    sizes = [r.fields["n"] for r in read_session(path).records if r.kind == "batch"]
    assert len(set(sizes)) > 1 and max(sizes) < 200, sizes  # cut short, at different points
    result = replay(path)
    assert result.exact and result.verified is True, result.warnings
    assert (result.sim.steps, result.sim.time) == last[:2]
    assert result.sim.state.x.tobytes() == last[2].tobytes()


# --- the socket never waits for the simulation -----------------------------------------------


def test_a_flood_of_commands_during_a_long_batch_is_answered_at_once(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            await next_frame(ws, where=lambda f: f.time > 0)
            started = time.perf_counter()
            for k in range(300):
                await send(ws, "set_params", id=f"p{k}", params={"xsph_c": 0.01 + k * 1e-4})
            await send(ws, "ping", t=1.5)
            acks: set[str] = set()
            pong_s = None
            while pong_s is None or len(acks) < 300:
                msg = await receive(ws)
                if msg.type != aiohttp.WSMsgType.TEXT:
                    continue
                event = json.loads(msg.data)
                assert event["type"] != "error", event
                if event["type"] == "ack":
                    acks.add(event["ref"])
                elif event["type"] == "pong":
                    pong_s = time.perf_counter() - started
            answered_s = time.perf_counter() - started
            one = substep_seconds(v.runner)
            # before: each set_params waited for the batch in progress (minutes in all)
            assert pong_s < 5.0, pong_s
            assert answered_s < 10 * one + 5.0, (answered_s, one)
            assert v.runner.sim.params.xsph_c == pytest.approx(0.01 + 299e-4)
            await ws.close()

    with viewer(static_dir, overrides=HEAVY) as v:
        run(scenario(v))


@pytest.mark.parametrize(("kind", "count"), [("ping", 2000), ("hello", 2000)])
def test_a_burst_of_cheap_messages_does_not_drop_a_client_that_reads(
    static_dir: Path, kind: str, count: int
) -> None:
    fields = {"ping": {"t": 1.0}, "hello": {"version": protocol.PROTOCOL_VERSION}}[kind]
    answer = {"ping": "pong", "hello": "welcome"}[kind]

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            started = time.perf_counter()

            async def read_all() -> tuple[int, int]:
                answers = errors = 0
                while answers + errors < count:
                    msg = await receive(ws)
                    if msg.type != aiohttp.WSMsgType.TEXT:
                        continue
                    event = json.loads(msg.data)
                    if event["type"] == answer:
                        answers += 1
                    elif event["type"] == "error":
                        assert "too many messages" in event["message"], event
                        errors += 1
                return answers, errors

            reader = asyncio.create_task(read_all())  # a client that reads everything
            # the server's loop busy for a moment (a GC pause, a slow callback) while the
            # burst arrives: it then finds the whole burst waiting, and reads it in 64 kB chunks
            v.loop.call_soon_threadsafe(time.sleep, 0.5)
            for _ in range(count):
                await send(ws, kind, **fields)
            answers, errors = await reader
            # before: the receive loop read a chunk's messages without yielding, the replies
            # passed MAX_PENDING_EVENTS and the client was dropped (1008); a hello took ~7 ms
            assert not ws.closed
            assert time.perf_counter() - started < 30
            assert answers >= server_module.RATE_BURST and errors > 0, (answers, errors)
            await asyncio.sleep(count / server_module.RATE_PER_S)  # the bucket refills
            assert (await reply(ws, "view", "v", colour_by="density"))["type"] == "ack"
            await next_frame(ws)
            await ws.close()

    with viewer(static_dir) as v:
        run(scenario(v))


def test_the_welcome_is_built_once_per_state(static_dir: Path) -> None:
    with viewer(static_dir) as v:
        server = v.server
        v.runner.pause().result(WAIT_S)
        first = server._welcome()
        assert server._welcome() is first  # cached: the same text, not rebuilt
        v.runner.set_params(xsph_c=0.2).result(WAIT_S)
        changed = server._welcome()
        assert changed is not first and json.loads(changed)["params"]["xsph_c"] == 0.2


HUGE = 10**400  # a JSON integer beyond the largest float (~1.8e308)


@pytest.mark.parametrize(
    "message",
    [
        {"type": "set_params", "params": {"substeps": HUGE}},
        {"type": "set_params", "params": {"xsph_c": -HUGE}},
        {"type": "set_params", "params": {"gravity": [0, HUGE, 0]}},
        {"type": "push", "origin": [HUGE, 0, 0], "direction": [0, -1, 0], "velocity": [1, 0, 0]},
        {"type": "push", "origin": [0, 0, 0], "direction": [0, -1, 0], "velocity": [0, -HUGE, 0]},
        {"type": "ping", "t": HUGE},
        {"type": "load_scene", "scene": "drop", "particles": HUGE},
    ],
    ids=lambda m: m["type"] + "-" + str(sorted(m)[1:]),
)
def test_integers_too_large_for_a_float_get_an_error(
    static_dir: Path, message: dict, caplog
) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            event = await reply(
                ws, message["type"], "big", **{k: val for k, val in message.items() if k != "type"}
            )
            assert event["type"] == "error", event
            assert "OverflowError" not in event["message"] and len(event["message"]) < 300
            assert (await reply(ws, "ping", "after", t=1))["type"] == "ack"  # still open
            await ws.close()

    with caplog.at_level(logging.DEBUG), viewer(static_dir) as v:
        run(scenario(v))
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the server's log"


def test_the_panel_offers_the_live_range_and_the_scene_file_the_rest(static_dir: Path) -> None:
    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            specs = {spec["name"]: spec for spec in ws.welcome["specs"]}
            assert specs["substeps"]["live_high"] == 16 and specs["substeps"]["high"] == 1000
            assert specs["pbf_iterations"]["live_high"] == 10
            assert ws.welcome["params"]["substeps"] == 1000  # the scene file's value stands
            refused = await reply(ws, "set_params", "s", params={"substeps": 17})
            assert refused["type"] == "error"
            assert "in [1, 16]" in refused["message"] and "1000" in refused["message"]
            refused = await reply(ws, "set_params", "i", params={"pbf_iterations": 50})
            assert refused["type"] == "error" and "in [1, 10]" in refused["message"]
            assert (await reply(ws, "set_params", "ok", params={"substeps": 16}))["type"] == "ack"
            await ws.close()

    with viewer(static_dir, overrides=HEAVY) as v:
        run(scenario(v))


# --- HTTP ---------------------------------------------------------------------------------------


def test_two_viewers_on_one_host_keep_their_own_login(static_dir: Path, tmp_path: Path) -> None:
    other = ViewerServer(
        SimRunner("dam_break", overrides={"particles": 500}, record_dir=tmp_path),
        token="another-token-9876543210",
        static_dir=static_dir,
    )

    async def scenario(a: Viewer, b: ServerThread) -> None:
        async with session() as s:  # one browser: one cookie jar for the host 127.0.0.1
            async with s.get(f"{a.base}/?token={TOKEN}") as r:
                assert r.status == 200
            async with s.get(f"{b.base}/?token={other.token}") as r:
                assert r.status == 200
            # before: both set hf_token, so logging in to b logged out of a (403)
            for base in (a.base, b.base):
                async with s.get(f"{base}/") as r:
                    assert r.status == 200, base

    with viewer(static_dir) as a:
        b = ServerThread(other).start(0)
        try:
            run(scenario(a, b))
        finally:
            b.stop()


def test_a_malformed_http_request_is_one_log_line(static_dir: Path, caplog) -> None:
    with caplog.at_level(logging.DEBUG), viewer(static_dir) as v:
        for request in (
            b"GARBAGE\r\n\r\n",
            b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nBad Header\r\n\r\n",
        ):
            with socket.create_connection(("127.0.0.1", v.port), timeout=TIMEOUT) as sock:
                sock.sendall(request)
                answer = sock.recv(4096)
                assert answer.split(b" ")[1] == b"400", answer
    malformed = [r for r in caplog.records if "malformed HTTP request" in r.getMessage()]
    assert len(malformed) == 2, [r.getMessage() for r in caplog.records]
    assert all(r.exc_info is None and "\n" not in r.getMessage() for r in malformed)
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the server's log"


def test_half_sent_http_connections_are_closed(static_dir: Path, monkeypatch) -> None:
    monkeypatch.setattr(server_module, "HTTP_IDLE_TIMEOUT_S", 1.0)
    with viewer(static_dir) as v:
        socks = [
            socket.create_connection(("127.0.0.1", v.port), timeout=TIMEOUT) for _ in range(20)
        ]
        try:
            for sock in socks:
                sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finished
            started = time.monotonic()
            for sock in socks:
                sock.settimeout(max(0.1, 15.0 - (time.monotonic() - started)))
                # before: held open for an hour (aiohttp's keep-alive default)
                assert sock.recv(4096) == b""  # closed by the server
            assert time.monotonic() - started < 10.0
        finally:
            for sock in socks:
                sock.close()


# --- fuzz and soak -------------------------------------------------------------------------------


def _junk(rng: random.Random) -> Any:
    return rng.choice(
        [
            None,
            True,
            -1,
            0,
            HUGE,
            -HUGE,
            1e308,
            -0.0,
            "",
            "x" * rng.randint(1, 300),
            "NaN",
            [],
            [1, 2],
            [1, 2, 3, 4],
            ["a", "b", "c"],
            {},
            {"a": 1},
            [[[[1]]]],
            rng.uniform(-1e9, 1e9),
            rng.randint(-(10**6), 10**6),
        ]
    )


def _live_value(rng: random.Random, name: str) -> Any:
    spec = PARAM_SPECS[name]
    if spec.kind == "bool":
        return rng.random() < 0.5
    if spec.kind == "choice":
        return rng.choice(spec.choices)
    low = spec.low if spec.low is not None else -10.0
    high = spec.top(live=True) if spec.top(live=True) is not None else 10.0
    if spec.kind == "int":
        return rng.randint(int(low), int(high))
    if spec.log and low > 0:
        value = math.exp(rng.uniform(math.log(low), math.log(high)))
    else:
        value = rng.uniform(low, high)
    return [0.0, -abs(value) % 20, 0.0] if spec.kind == "vec3" else value


LIVE = [name for name, spec in PARAM_SPECS.items() if spec.live]
SCENES_FUZZED = ["dam_break", "drop", "deck", "double_dam_break", "nope", "../etc/passwd", ""]


def _fuzz_message(rng: random.Random, k: int) -> tuple[str | bytes, str | None]:
    """One random message and its id (None where it has no readable one)."""
    ref = f"f{k}"
    roll = rng.random()
    if roll < 0.03:
        return rng.randbytes(rng.randint(0, 64)), None  # a binary message
    if roll < 0.06:
        return rng.choice(["{", "[1, 2", "nul", "\x00", "[" * 5000, '{"type": "ping"']), None
    if roll < 0.08:
        return json.dumps(rng.choice([[], 1, "hello", None])), None
    kind = rng.choice(
        ["hello", "set_params", "control", "push", "load_scene", "view", "record", "ping"]
        + ["nope", "", None, 7]
    )
    msg: dict[str, Any] = {"type": kind, "id": ref}
    good = rng.random() < 0.5
    if kind == "hello":
        msg["version"] = protocol.PROTOCOL_VERSION if good else _junk(rng)
    elif kind == "set_params":
        names = rng.sample(LIVE, rng.randint(1, 3))
        params = {name: _live_value(rng, name) if good else _junk(rng) for name in names}
        if rng.random() < 0.1:
            params[rng.choice(["precision", "solver", "nope", ""])] = 1
        msg["params"] = params if rng.random() > 0.05 else _junk(rng)
    elif kind in ("control", "record"):
        actions = protocol.CONTROL_ACTIONS if kind == "control" else protocol.RECORD_ACTIONS
        msg["action"] = rng.choice(actions) if good else _junk(rng)
    elif kind == "push":
        for key in ("origin", "direction", "velocity"):
            vec = [rng.uniform(-1, 2) for _ in range(3)]
            msg[key] = vec if good or rng.random() < 0.5 else _junk(rng)
    elif kind == "load_scene":
        msg["scene"] = rng.choice(SCENES_FUZZED) if good else _junk(rng)
        msg["particles"] = rng.choice([None, rng.randint(100, 1200)]) if good else _junk(rng)
        msg["params"] = rng.choice([None, {"xsph_c": 0.05}]) if good else _junk(rng)
    elif kind == "view":
        msg["colour_by"] = rng.choice(protocol.COLOUR_MODES) if good else _junk(rng)
    elif kind == "ping":
        msg["t"] = rng.uniform(0, 1e6) if good else _junk(rng)
    if rng.random() < 0.05:
        msg[rng.choice(["extra", "params", "t", "x" * 80])] = _junk(rng)
    if rng.random() < 0.03:
        msg["id"] = rng.choice([HUGE, {"a": 1}, "y" * 100, 1.5])
        ref = None
    if rng.random() < 0.02:
        del msg["type"]
    return json.dumps(msg), ref


def _fuzz(static_dir: Path, count: int, caplog) -> None:
    rng = random.Random(20261218)

    async def scenario(v: Viewer) -> None:
        async with session() as s:
            ws = await connect(s, v)
            frames = 0
            for start in range(0, count, 50):
                refs: set[str] = set()
                anonymous = 0
                for k in range(start, min(start + 50, count)):
                    data, ref = _fuzz_message(rng, k)
                    if isinstance(data, bytes):
                        await ws.send_bytes(data)
                    else:
                        await ws.send_str(data)
                    if ref is None:
                        anonymous += 1
                    else:
                        refs.add(ref)
                # every message gets exactly one ack or error (an error without a ref where
                # the message had no readable id)
                while refs or anonymous:
                    msg = await receive(ws, 120)
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        frames += 1
                        continue
                    event = json.loads(msg.data)
                    if event["type"] in ("ack", "error"):
                        ref = event["ref"]
                        if ref is None:
                            anonymous -= 1
                            assert anonymous >= 0, event
                        else:
                            assert ref in refs, event
                            refs.discard(ref)
                        assert "internal error" not in event.get("message", ""), event
                await asyncio.sleep(50 / server_module.RATE_PER_S)  # within the rate limit
            assert not ws.closed
            assert frames > count / 200, frames  # it kept stepping (and publishing) throughout
            # and it still works: the default scene, running
            for kind, fields in (
                ("load_scene", {"scene": "dam_break", "particles": 800}),
                ("control", {"action": "start"}),
            ):
                assert (await reply(ws, kind, kind, **fields))["type"] == "ack"
            await next_frame(ws, where=lambda f: f.time > 0.02)
            await ws.close()

    with caplog.at_level(logging.DEBUG), viewer(static_dir) as v:
        run_long(scenario(v), count / 10 + 120)
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the server's log"
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def run_long(coro, seconds: float) -> Any:
    return asyncio.run(asyncio.wait_for(coro, seconds))


def test_fuzz_every_message_type_and_field(static_dir: Path, caplog) -> None:
    _fuzz(static_dir, 2000, caplog)


@pytest.mark.slow
def test_fuzz_every_message_type_and_field_at_length(static_dir: Path, caplog) -> None:
    _fuzz(static_dir, 20_000, caplog)


SOAK_S = float(os.environ.get("HYBRIDFLUID_SOAK_S", 1200))
"""The soak's length (20 minutes; HYBRIDFLUID_SOAK_S=60 for a short one)."""


@pytest.mark.slow
def test_soak_random_slider_moves_every_50_ms(static_dir: Path, caplog) -> None:
    """A user dragging sliders for 20 minutes, one change every 50 ms, on the default scene
    (pbf at its default 20,000 particles): every change is acknowledged within a substep
    plus a frame or so, and the client is never dropped. A blow-up the random values cause
    is met as a user would meet it: Reset and Start."""
    rng = random.Random(1200)
    sliders = [n for n in LIVE if PARAM_SPECS[n].kind in ("float", "int") and n != "time_step"]

    async def scenario(v: Viewer) -> None:
        latencies: list[float] = []
        async with session() as s:
            ws = await connect(s, v)
            await next_frame(ws, where=lambda f: f.time > 0)
            sent: dict[str, float] = {}
            end = time.monotonic() + SOAK_S
            k = 0
            resets = 0
            while time.monotonic() < end:
                name = rng.choice(sliders)
                ref = f"s{k}"
                k += 1
                await send(ws, "set_params", id=ref, params={name: _live_value(rng, name)})
                sent[ref] = time.perf_counter()
                tick = time.monotonic() + 0.05
                while (wait := tick - time.monotonic()) > 0:
                    try:
                        msg = await ws.receive(timeout=wait)
                    except TimeoutError:
                        break
                    assert msg.type in (aiohttp.WSMsgType.TEXT, aiohttp.WSMsgType.BINARY), msg
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        event = json.loads(msg.data)
                        if event["type"] in ("ack", "error") and event["ref"] in sent:
                            latencies.append(time.perf_counter() - sent.pop(event["ref"]))
                        elif event["type"] == "blowup":
                            resets += 1
                            await send(ws, "control", action="reset")
                            await send(ws, "control", action="start")
            while sent:  # the last answers
                msg = await receive(ws, 60)
                if msg.type == aiohttp.WSMsgType.TEXT:
                    sent.pop(json.loads(msg.data).get("ref"), None)
            assert not ws.closed
            await ws.close()
        one = substep_seconds(v.runner)
        latencies.sort()
        p99 = latencies[int(0.99 * (len(latencies) - 1))]
        print(
            f"soak: {len(latencies)} slider moves, {resets} blow-ups reset; latency median "
            f"{1e3 * latencies[len(latencies) // 2]:.1f} ms, p99 {1e3 * p99:.1f} ms, max "
            f"{1e3 * latencies[-1]:.1f} ms; a substep {1e3 * one:.1f} ms"
        )
        assert p99 < 2 * one + 2 * runner_module.BATCH_BUDGET_S + 0.5, (p99, one)

    runner = SimRunner("dam_break", record_dir=static_dir.parent / "sessions")
    server = ViewerServer(runner, token=TOKEN, static_dir=static_dir)
    v = Viewer(server).start(0)
    try:
        with caplog.at_level(logging.WARNING):
            run_long(scenario(v), SOAK_S + 300)
    finally:
        v.stop()
    assert not [r for r in caplog.records if r.exc_info], "a traceback in the server's log"
