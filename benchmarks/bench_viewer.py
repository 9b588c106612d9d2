"""Viewer benchmark: the real server streaming a running simulation to one WebSocket client.

Usage: ``python benchmarks/bench_viewer.py [--sizes 20000,50000] [--seconds 5]
[--trials 7] [--scene dam_break] [--set key=value ...] [--backend numba|warp|auto] [--browser]
[--budgets 0.05,inf]``.
Prints one table row per size (and per batch budget).

``--budgets`` runs each size once per wall-time budget of a batch
(:data:`~hybridfluid.viewer.runner.BATCH_BUDGET_S`, 0.05 s by default; ``inf``: a batch
always runs its ``substeps``, as before the budget existed), interleaved in one run, so that
what the budget costs (more, shorter batches: a frame encoded per batch) is a ratio measured
on one machine state.

For each size, a :class:`~hybridfluid.viewer.runner.SimRunner` of the scene (its own particle
count replaced by the size) is served by the real :class:`~hybridfluid.viewer.server.
ViewerServer` on a loopback port, in a thread with its own event loop; the client is an aiohttp
WebSocket in the main thread's loop (the token in the URL, the page's Origin). The kernels are
compiled first and the first second of streaming is not timed. Then, over ``--seconds`` of wall
time while the client reads every frame:

* **sim steps/s**: substeps the simulation took per wall second (``runner.sim.steps`` before
  and after), and **RTF**, the real-time factor: simulated seconds per wall second
  (``runner.sim.time``);
* **frames/s**: binary frames the client received per wall second (the server sends at most
  60 a second, latest wins; fewer when the simulation publishes fewer);
* **B/particle**: the frame payload, ``len(frame) / n``, which must be at most
  ``8 + header / n`` (3 x uint16 position + uint16 colour, plus the 64-byte header); the row
  says FAIL otherwise.

Then **push latency** on loopback, ``--trials`` times, ``TRIAL_GAP_S`` apart: from the moment
a ``push`` event is sent to the arrival of the first frame in which the particles the push
forces move its way noticeably faster than before, and than far ones. The push: a vertical ray
from above the box through a slow particle (of the two newest frames) away from the z walls,
so that it meets the fluid's top there, with a horizontal velocity of 5 m/s along z (the
dam break flows in x and y), against the motion along z that the particles there already have
(an earlier trial's spray can still fly at full speed), else away from the nearer z wall.
"Near" particles: within half the pointer radius of the ray and at most one radius below where
it meets the fluid in the newest frame (the push forces every particle within one radius of
the ray, from one radius above that point to two below); "far": more than four radii from the
ray. Each frame's velocities are its positions' change since the frame before over their
simulated time; a frame shows the push once the near particles' median velocity gained along
the push (against the two frames before the push) exceeds half the push's speed and the far
particles' 99th percentile of the same. Reported: the median and the largest of the trials,
in ms, and how many trials saw no such frame within 10 s. This covers the client's send, the
server's parsing, the wait for the simulation's current batch of substeps (the push is applied
at the start of the next), that batch, the frame's encoding, the sender's 60 fps pacing and
the transfer: at least one batch time, (substeps per batch) / (steps/s), and up to about two
batches plus a 60th of a second.

With ``--browser`` (Debian's Chromium, headless, software WebGL) the real page is opened too,
after the measurements above so that its rendering does not take their CPU: **page frames/s**
(frames the page received per second) and **draws/s** (``hf.benchmark``: the page drawing
every animation frame), and the simulation's substeps per second meanwhile, **with page**
(the page receiving and drawing frames as they come) and **drawing** (during
``hf.benchmark``): what live play gets with the browser sharing the cores. On a machine
without a GPU these figures are SwiftShader's, not a desktop browser's.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import shutil
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import aiohttp
import numpy as np

from hybridfluid import Simulation, load_scene
from hybridfluid.backends import resolve_backend
from hybridfluid.bench import parse_sizes
from hybridfluid.cli import parse_overrides
from hybridfluid.render import CHROMIUM_ARGS as RENDER_CHROMIUM_ARGS
from hybridfluid.viewer import protocol
from hybridfluid.viewer import runner as runner_module
from hybridfluid.viewer.runner import SimRunner
from hybridfluid.viewer.server import ServerThread, ViewerServer

TOKEN = "bench-viewer-token"
PUSH_SPEED = 5.0  # m/s, the push's velocity (pointer_strength 1: the forced velocity)
SLOW = 0.5  # m/s: the particles pushed are chosen among those slower than this
WARMUP_S = 1.0
TRIAL_GAP_S = 0.4
TRIAL_TIMEOUT_S = 10.0
CHROMIUM_ARGS = ["--no-sandbox", *RENDER_CHROMIUM_ARGS]  # software WebGL, as render uses


def log(line: str) -> None:
    """Progress on stderr (the table goes to stdout)."""
    print(line, file=sys.stderr, flush=True)


@dataclass
class Row:
    """One size's figures (see the module docstring for what each one measures)."""

    particles: int
    substeps: int = 0
    steps_per_s: float = math.nan
    rtf: float = math.nan
    frames_per_s: float = math.nan
    bytes_per_particle: float = math.nan
    payload_ok: bool = False
    latencies_ms: list[float] = field(default_factory=list)
    misses: int = 0
    page_frames_per_s: float | None = None
    draws_per_s: float | None = None
    page_steps_per_s: float | None = None
    """Substeps per wall second while the page received frames (the browser sharing the
    cores)."""
    drawing_steps_per_s: float | None = None
    """Substeps per wall second while the page drew every animation frame."""
    budget: float = math.nan
    """The batch's wall-time budget the row ran under, s."""


# --- the server in a thread ------------------------------------------------------------------


# --- the client -------------------------------------------------------------------------------


async def next_frame(ws, timeout: float) -> tuple[bytes, float]:
    """The next binary frame and the time it arrived (events are skipped)."""
    deadline = time.perf_counter() + timeout
    while True:
        msg = await ws.receive(timeout=max(0.01, deadline - time.perf_counter()))
        if msg.type == aiohttp.WSMsgType.BINARY:
            return msg.data, time.perf_counter()
        if msg.type != aiohttp.WSMsgType.TEXT:
            raise ConnectionError(f"the socket closed: {msg}")


async def stream(ws, runner: SimRunner, seconds: float, row: Row) -> None:
    """Read every frame for ``seconds``: rates and frame size into ``row``."""
    end = time.perf_counter() + WARMUP_S
    while time.perf_counter() < end:
        await next_frame(ws, 60)
    sim = runner.sim
    steps0, time0, wall0 = sim.steps, sim.time, time.perf_counter()
    frames, sizes = 0, set()
    end = wall0 + seconds
    while True:
        data, arrived = await next_frame(ws, 60)
        if arrived > end:
            break
        frames += 1
        sizes.add(len(data))
    wall = time.perf_counter() - wall0
    row.steps_per_s = (sim.steps - steps0) / wall
    row.rtf = (sim.time - time0) / wall
    row.frames_per_s = frames / wall
    n = sim.n
    row.bytes_per_particle = max(sizes) / n
    row.payload_ok = max(sizes) <= 8 * n + protocol.FRAME_HEADER.size


async def push_latency(
    ws, runner: SimRunner, prev: bytes, last: bytes, rng: np.random.Generator
) -> float:
    """One trial (module docstring): seconds from sending the push to the first frame that
    shows it; nan when none did within TRIAL_TIMEOUT_S. ``prev`` and ``last`` are the two
    newest frames received before it."""
    sim = runner.sim
    radius = sim.params.pointer_radius
    before, ref = protocol.decode_frame(prev), protocol.decode_frame(last)
    x0 = ref.x
    lo, hi = ref.lo, ref.hi
    v0 = (ref.x - before.x) / max(ref.time - before.time, 1e-9)  # before the push, m/s
    speed = np.linalg.norm(v0, axis=1)
    # a slow particle away from the z walls; the ray comes down on it from above the box
    mid_z = (lo[2] + hi[2]) / 2
    inner = np.abs(x0[:, 2] - mid_z) < 0.3 * (hi[2] - lo[2])
    candidates = np.flatnonzero(inner & (speed < SLOW))
    if len(candidates) == 0:
        candidates = np.flatnonzero(inner)
    for _ in range(50):
        p = x0[rng.choice(candidates)]
        origin = np.array([p[0], hi[1] + 1.0, p[2]])
        to_ray = np.hypot(x0[:, 0] - p[0], x0[:, 2] - p[2])
        depth = origin[1] - x0[:, 1]  # along the ray
        t_hit = np.min(np.where(to_ray < radius, depth, np.inf))
        near = (to_ray < 0.5 * radius) & (depth >= t_hit) & (depth <= t_hit + radius)
        far = to_ray > 4 * radius
        if near.sum() >= 3 and far.sum() >= 50:
            break
    else:
        raise RuntimeError("found no spot to push with near and far particles")
    # along z, against the near particles' own z motion (an earlier push's spray can still
    # fly at its full speed), else away from the nearer z wall
    vz = float(np.median(v0[near, 2]))
    sign = -np.sign(vz) if abs(vz) > SLOW else (1.0 if p[2] < mid_z else -1.0)
    axis = np.array([0.0, 0.0, sign])
    message = {
        "type": "push",
        "origin": origin.tolist(),
        "direction": [0.0, -1.0, 0.0],
        "velocity": (PUSH_SPEED * axis).tolist(),
    }
    sent = time.perf_counter()
    await ws.send_str(json.dumps(message))
    while time.perf_counter() - sent < TRIAL_TIMEOUT_S:
        data, arrived = await next_frame(ws, TRIAL_TIMEOUT_S)
        frame = protocol.decode_frame(data)
        if frame.seq <= ref.seq or len(frame.x) != len(x0) or not frame.time > ref.time:
            continue
        v = (frame.x - ref.x) / (frame.time - ref.time)  # between the last two frames, m/s
        ref = frame
        gained = (v - v0) @ axis  # velocity gained along the push since before it
        near_gain = float(np.median(gained[near]))
        if near_gain > 0.5 * PUSH_SPEED and near_gain > float(np.percentile(gained[far], 99)):
            return arrived - sent
    return math.nan


async def measure(
    size: int,
    scene: str,
    seconds: float,
    trials: int,
    overrides: dict[str, Any],
    backend: str = "numba",
) -> tuple[Row, Any]:
    """Serve ``scene`` at ``size`` particles (and ``overrides``) on ``backend`` and measure
    it; returns the row and the still running server (for the page's figures)."""
    runner = SimRunner(scene, overrides={**overrides, "particles": size}, backend=backend)
    row = Row(particles=runner.sim.n, substeps=runner.sim.params.substeps)
    server = ServerThread(ViewerServer(runner, token=TOKEN)).start()
    try:
        async with aiohttp.ClientSession() as session:
            ws = await session.ws_connect(
                f"{server.base}/ws?token={TOKEN}", origin=server.base, max_msg_size=0
            )
            hello = {"type": "hello", "version": protocol.PROTOCOL_VERSION}
            await ws.send_str(json.dumps(hello))
            await stream(ws, runner, seconds, row)
            rng = np.random.default_rng(size)
            for _ in range(trials):
                await asyncio.sleep(TRIAL_GAP_S)
                # the two newest frames as the reference: read what arrived meanwhile
                prev, _ = await next_frame(ws, 60)
                last, _ = await next_frame(ws, 60)
                while True:
                    try:
                        newer, _ = await next_frame(ws, 0.005)
                    except TimeoutError:
                        break
                    prev, last = last, newer
                latency = await push_latency(ws, runner, prev, last, rng)
                if math.isnan(latency):
                    row.misses += 1
                else:
                    row.latencies_ms.append(1000 * latency)
            await ws.close()
    except BaseException:
        server.stop()
        raise
    return row, server


def page_figures(server: ServerThread, seconds: float, row: Row) -> None:
    """Open the real page in headless Chromium: frames it received per second, and draws per
    second when it draws every animation frame (``hf.benchmark``)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        log("  --browser: Playwright is not installed; no page figures")
        return
    executable = shutil.which("chromium") or "/usr/bin/chromium"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"{server.base}/?token={TOKEN}")
            page.wait_for_function(
                "window.hf && hf.state().connected && hf.state().frames > 0", timeout=120_000
            )
            page.wait_for_timeout(1000 * WARMUP_S)
            sim = server.runner.sim
            f0, s0, t0 = page.evaluate("hf.state().frames"), sim.steps, time.perf_counter()
            page.wait_for_timeout(1000 * seconds)
            f1, s1, t1 = page.evaluate("hf.state().frames"), sim.steps, time.perf_counter()
            row.page_frames_per_s = (f1 - f0) / (t1 - t0)
            row.page_steps_per_s = (s1 - s0) / (t1 - t0)
            row.draws_per_s = page.evaluate(f"hf.benchmark({int(1000 * seconds)})")
            s2, t2 = sim.steps, time.perf_counter()
            row.drawing_steps_per_s = (s2 - s1) / (t2 - t1)
        finally:
            browser.close()


# --- the table --------------------------------------------------------------------------------


def format_table(rows: list[Row]) -> str:
    """The rows as a plain text table."""
    head = [
        "particles",
        "budget s",
        "substeps",
        "sim steps/s",
        "RTF",
        "frames/s",
        "B/particle (max)",
        "push latency ms (median, max)",
    ]
    with_page = any(r.draws_per_s is not None for r in rows)
    if with_page:
        head += ["page frames/s", "draws/s", "sim steps/s with page, drawing"]
    body = []
    for r in rows:
        limit = 8 + protocol.FRAME_HEADER.size / r.particles
        payload = f"{r.bytes_per_particle:.4f} ({limit:.4f})" + ("" if r.payload_ok else " FAIL")
        if r.latencies_ms:
            latency = f"{statistics.median(r.latencies_ms):.0f}, {max(r.latencies_ms):.0f}"
        else:
            latency = "-"
        if r.misses:
            latency += f" ({r.misses} not seen)"
        cells = [
            f"{r.particles}",
            f"{r.budget:g}",
            f"{r.substeps}",
            f"{r.steps_per_s:.0f}",
            f"{r.rtf:.3f}",
            f"{r.frames_per_s:.1f}",
            payload,
            latency,
        ]
        if with_page:
            cells += [
                "-" if r.page_frames_per_s is None else f"{r.page_frames_per_s:.1f}",
                "-" if r.draws_per_s is None else f"{r.draws_per_s:.1f}",
                "-"
                if r.page_steps_per_s is None
                else f"{r.page_steps_per_s:.0f}, {r.drawing_steps_per_s:.0f}",
            ]
        body.append(cells)
    widths = [max([len(head[i])] + [len(b[i]) for b in body]) for i in range(len(head))]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=parse_sizes, default=(20_000, 50_000))
    ap.add_argument("--seconds", type=float, default=5.0, help="timed seconds of streaming")
    ap.add_argument("--trials", type=int, default=7, help="push latency trials per size")
    ap.add_argument("--scene", default="dam_break")
    ap.add_argument("--browser", action="store_true", help="also open the page in Chromium")
    ap.add_argument(
        "--backend",
        default="numba",
        choices=("numba", "warp", "auto"),
        help="the simulation's backend (default numba; warp: a CUDA GPU, or Warp's CPU device)",
    )
    ap.add_argument(
        "--budgets",
        type=lambda text: [float(b) for b in text.split(",")],
        default=None,
        help="wall-time budgets of a batch to compare, s (e.g. 0.05,inf); default: the runner's",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a parameter of the scene, e.g. --set solver=wcsph",
    )
    args = ap.parse_args(argv)
    overrides = parse_overrides(args.overrides)

    log("compiling the kernels...")
    small = load_scene(args.scene, **{**overrides, "particles": 500})
    # "auto" as `hybridfluid view` resolves it: by the scene's solver and precision
    backend = resolve_backend(
        args.backend, precision=overrides.get("precision"), solver=small.params.get("solver")
    )
    warm = Simulation(small, backend=backend)
    warm.push([0.1, 5.0, 0.1], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0])
    warm.step(2)
    rows = []
    budgets = args.budgets or [runner_module.BATCH_BUDGET_S]
    for size in args.sizes:
        for budget in budgets:
            runner_module.BATCH_BUDGET_S = budget
            log(
                f"{size} particles, batch budget {budget:g} s: streaming for {args.seconds:g} s, "
                f"{args.trials} push trials"
            )
            row, server = asyncio.run(
                measure(size, args.scene, args.seconds, args.trials, overrides, backend)
            )
            row.budget = budget
            try:
                if args.browser:
                    log("  the page in Chromium...")
                    page_figures(server, args.seconds, row)
            finally:
                server.stop()
            rows.append(row)
    print(format_table(rows))
    print(
        f"(RTF 1 = real time; scene {args.scene}, backend {backend}"
        + "".join(f", {k}={v}" for k, v in overrides.items())
        + f"; frames carry {protocol.FRAME_HEADER.size} "
        f"header bytes + 8 per particle; latency: push sent -> first frame showing it)"
    )
    return 0 if all(r.payload_ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
