"""The viewer through a real browser: headless Chromium (Debian's, driven by Playwright) on the
real page, against the real server (hybridfluid.viewer.server and .runner).

One server for the module, in a thread with its own event loop on a free loopback port,
around a small dam break (about 3000 particles), and one browser; each test opens the page in
a fresh browser context (its own cookie) after the simulation was put back to the scene's
start, running. The page's test hook ``window.hf`` (static/app.js) reads the page's state and
maps world points to the screen; the simulation is read from Python (``runner.sim``).

Without Chromium (or Playwright) the tests are skipped, unless the environment variable CI is
set: then they fail and say so.
"""

from __future__ import annotations

import asyncio
import base64
import concurrent.futures
import contextlib
import errno
import json
import math
import socket
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest

from conftest import OBSTACLE_SCENE
from hybridfluid.render import CHROMIUM_ARGS as RENDER_CHROMIUM_ARGS
from hybridfluid.session import read_session
from hybridfluid.viewer import protocol
from hybridfluid.viewer.runner import SimRunner
from hybridfluid.viewer.server import ServerThread, ViewerServer

try:
    from playwright.sync_api import Browser, Page, sync_playwright
except ImportError:  # pragma: no cover - handled by the browser fixture
    sync_playwright = None  # type: ignore[assignment]

TOKEN = "browser-test-token-0123456789"
SCENE = "dam_break"
PARTICLES = 3000
VIEWPORT = {"width": 1280, "height": 800}
WAIT_MS = 60_000  # per wait in the page: generous for 2 busy cores and cold kernels
WAIT_S = WAIT_MS / 1000
CHROMIUM_ARGS = ["--no-sandbox", *RENDER_CHROMIUM_ARGS]  # software WebGL, as render uses
BACKGROUND = (0x0D, 0x11, 0x17)  # render.js: renderer.setClearColor(0x0d1117)


# --- the server in a thread ------------------------------------------------------------------


def url_of(thread: ServerThread) -> str:
    """The page's URL with the token."""
    return f"{thread.base}/?token={TOKEN}"


def start_server(particles: int = PARTICLES, record_dir: Path | None = None) -> ServerThread:
    # sessions (the Record button) into a temporary folder, never the working directory
    record_dir = record_dir or Path(tempfile.mkdtemp(prefix="hf-sessions-"))
    runner = SimRunner(SCENE, overrides={"particles": particles}, record_dir=record_dir)
    return ServerThread(ViewerServer(runner, token=TOKEN)).start()


def wait_until(predicate: Callable[[], Any], what: str, timeout: float = WAIT_S) -> Any:
    """Poll ``predicate`` (Python side) until it is truthy; fail saying ``what`` on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def in_thread(coro_fn: Callable[[], Any]) -> Any:
    """Run an asyncio client scenario in a thread of its own (Playwright's sync API owns this
    thread's event loop), with an overall time limit."""
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(lambda: asyncio.run(asyncio.wait_for(coro_fn(), 120))).result()


# --- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def viewer(warm_kernels: None, tmp_path_factory) -> Iterator[ServerThread]:
    """The module's server (the simulation thread starts running at once)."""
    v = start_server(record_dir=tmp_path_factory.mktemp("sessions"))
    try:
        yield v
    finally:
        v.stop()


def open_page(browser: Browser, url: str) -> Page:
    """A page in a fresh context, opened at ``url``, with its console errors and uncaught
    exceptions collected in ``page.hf_errors``; returns once it is connected and has a
    frame."""
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    errors: list[str] = []

    def on_console(message) -> None:
        if message.type == "error":
            errors.append(f"console: {message.text} ({message.location})")

    page.on("console", on_console)
    page.on("pageerror", lambda exc: errors.append(f"pageerror: {exc}"))
    page.hf_errors = errors  # type: ignore[attr-defined]
    page.goto(url)
    page.wait_for_function(
        "window.hf && hf.state().connected && hf.state().frames > 0", timeout=WAIT_MS
    )
    return page


@pytest.fixture
def page(viewer: ServerThread, browser: Browser) -> Iterator[Page]:
    """The page on the module's server, the simulation back at the scene's start, running;
    after the test, no uncaught exception may have happened in the page."""
    runner = viewer.runner
    runner.load_scene(SCENE).result(WAIT_S)  # the scene's own parameters, its count
    runner.start().result(WAIT_S)
    p = open_page(browser, url_of(viewer))
    try:
        yield p
        uncaught = [e for e in p.hf_errors if e.startswith("pageerror")]
        assert not uncaught, uncaught
    finally:
        p.context.close()


# --- page helpers --------------------------------------------------------------------------------


def state(page: Page) -> dict[str, Any]:
    return page.evaluate("hf.state()")


def screen(page: Page, point) -> tuple[float, float]:
    """A world point's client coordinates in the page."""
    s = page.evaluate("([x, y, z]) => hf.toScreen(x, y, z)", [float(c) for c in point])
    return s["x"], s["y"]


def button(page: Page, name: str):
    """A button of the panel by its label (Pause/Start, Step, Reset)."""
    return page.locator("#panel button", has_text=name)


def wait_page_synced(page: Page, runner: SimRunner) -> None:
    """Until the page has received the runner's newest frame (and drawn it)."""
    seq = runner.latest()[0]
    page.wait_for_function(f"hf.state().lastSeq >= {seq}", timeout=WAIT_MS)
    page.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")


def pause(page: Page, runner: SimRunner) -> None:
    """Pause with the panel's Pause button; returns once the simulation has stopped."""
    button(page, "Pause").click()
    wait_until(lambda: not runner.running, "the simulation to pause")
    page.wait_for_function("!hf.state().running", timeout=WAIT_MS)


def open_advanced(page: Page) -> None:
    """Open the panel's advanced level (closed at first; the solver's internals are there)."""
    page.locator("#panel .hf-advanced > .lil-title").click()
    page.wait_for_function(
        "() => { const f = document.querySelector('#panel .hf-advanced');"
        " return !f.classList.contains('lil-closed') && !f.classList.contains('lil-transition'); }"
    )


def decode_png(page: Page, png: bytes) -> np.ndarray:
    """A screenshot's pixels (H, W, 3) as ints, decoded by the browser (no imaging library)."""
    w, h, data = page.evaluate(
        """async (b64) => {
            const img = new Image();
            img.src = 'data:image/png;base64,' + b64;
            await img.decode();
            const c = document.createElement('canvas');
            c.width = img.width;
            c.height = img.height;
            const g = c.getContext('2d');
            g.drawImage(img, 0, 0);
            const d = g.getImageData(0, 0, c.width, c.height).data;
            let s = '';
            for (let i = 0; i < d.length; i += 8192) {
                s += String.fromCharCode.apply(null, d.subarray(i, i + 8192));
            }
            return [c.width, c.height, btoa(s)];
        }""",
        base64.b64encode(png).decode("ascii"),
    )
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(h, w, 4)[..., :3].astype(int)


def pixels(page: Page, png: bytes, points) -> np.ndarray:
    """RGB of a screenshot at client points (the nearest pixel, halves rounded up)."""
    rgb = decode_png(page, png)
    at = [(math.floor(float(y) + 0.5), math.floor(float(x) + 0.5)) for x, y in points]
    return np.array([rgb[i, j] for i, j in at], dtype=float).reshape(-1, 3)


@contextlib.contextmanager
def recorded_pushes(monkeypatch: pytest.MonkeyPatch, runner: SimRunner) -> Iterator[list[dict]]:
    """The pushes the server hands to the runner (the server calls ``runner.push``)."""
    seen: list[dict] = []
    real = runner.push

    def push(**kwargs: Any):
        seen.append(kwargs)
        return real(**kwargs)

    monkeypatch.setattr(runner, "push", push)
    try:
        yield seen
    finally:
        monkeypatch.setattr(runner, "push", real)


def hover(page: Page, start: tuple[float, float], delta: tuple[float, float], moves: int) -> None:
    """Move the mouse (no button) from ``start`` by ``delta`` px per move, one move every 25 ms
    (the page sends at most ~60 pushes a second, and starts afresh after 200 ms still)."""
    x, y = start
    page.mouse.move(x, y)
    page.wait_for_timeout(30)
    for i in range(1, moves + 1):
        page.mouse.move(x + i * delta[0], y + i * delta[1])
        page.wait_for_timeout(25)


# --- 1-2: the page loads and draws -------------------------------------------------------------


def test_page_loads_without_console_errors_and_receives_frames(
    page: Page, viewer: ServerThread
) -> None:
    page.wait_for_function("hf.state().frames >= 5", timeout=WAIT_MS)
    st = state(page)
    assert st["connected"] and st["connState"] == "connected"
    assert st["n"] == viewer.runner.sim.n > 0
    assert st["scene"]["name"] == SCENE and st["scene"]["n"] == st["n"]
    assert st["params"]["viscosity"] == viewer.runner.sim.params.viscosity
    assert page.url == f"{viewer.base}/"  # the token URL logged in and redirected
    page.wait_for_timeout(500)  # time for late errors (a frame or event that fails)
    assert page.hf_errors == [], page.hf_errors


def test_canvas_shows_the_particles(page: Page, viewer: ServerThread, tmp_path: Path) -> None:
    runner = viewer.runner
    pause(page, runner)
    runner.reset().result(WAIT_S)  # the column at rest: a still picture
    wait_page_synced(page, runner)
    shot = tmp_path / "viewer.png"
    png = page.screenshot(path=str(shot))
    assert shot.stat().st_size > 1000

    rng = np.random.default_rng(1)
    x = runner.sim.state.x
    sample = x[rng.choice(len(x), 200, replace=False)]
    centroid = page.evaluate("hf.centroid()")
    assert np.allclose(centroid, x.mean(axis=0), atol=0.01)
    fluid = [screen(page, centroid)] + [screen(page, p) for p in sample]
    w, h = VIEWPORT["width"], VIEWPORT["height"]
    assert all(0 <= sx < w and 0 <= sy < h for sx, sy in fluid), fluid[:5]
    # top left, under the status line and the fit box
    corner = [(3 + i, 110 + j) for i in range(0, 20, 4) for j in range(0, 20, 4)]
    rgb = pixels(page, png, fluid + corner)
    fluid_rgb, corner_rgb = rgb[: len(fluid)], rgb[len(fluid) :]
    assert np.abs(corner_rgb - BACKGROUND).max() <= 3, corner_rgb  # the corner is background
    # the spheres' shaded rims at speed 0 are dark blue, (3, 9, 27) or so: not background
    differs = np.abs(fluid_rgb - BACKGROUND).max(axis=1) > 6
    assert differs[0], f"the centroid's pixel is the background: {fluid_rgb[0]}"
    assert differs.mean() > 0.9, f"{differs.mean():.0%} of the particles' pixels are drawn"


# --- 3-5: the panel and the pointer ------------------------------------------------------------


def test_panel_slider_sets_the_simulation_parameter(page: Page, viewer: ServerThread) -> None:
    runner = viewer.runner
    assert runner.sim.params.xsph_c != 0.3
    box = page.locator('[data-param="xsph_c"] input')
    box.fill("0.3")  # typed into the slider's box, Enter applies it
    box.press("Enter")
    wait_until(lambda: runner.sim.params.xsph_c == 0.3, "xsph_c 0.3 in the simulation")
    page.wait_for_function("hf.state().params.xsph_c === 0.3", timeout=WAIT_MS)

    # dragged along the slider: the value the slider shows reaches the simulation
    slider = page.locator('[data-param="xsph_c"] .lil-slider')
    b = slider.bounding_box()
    assert b is not None
    y = b["y"] + b["height"] / 2
    page.mouse.move(b["x"] + 0.3 * b["width"], y)
    page.mouse.down()
    for f in np.linspace(0.3, 0.7, 9)[1:]:
        page.mouse.move(b["x"] + f * b["width"], y)
        page.wait_for_timeout(30)
    page.mouse.up()
    wait_until(lambda: runner.sim.params.xsph_c != 0.3, "the dragged xsph_c")
    page.wait_for_timeout(300)  # the drag's last value is sent when it ends
    shown = float(box.input_value())
    wait_until(
        lambda: abs(runner.sim.params.xsph_c - shown) <= 1e-3 * shown,
        f"xsph_c {shown} (the slider's) in the simulation",
    )
    assert runner.sim.params.xsph_c == state(page)["params"]["xsph_c"]


def test_panel_shows_only_the_parameters_of_the_solver_in_use(
    page: Page, viewer: ServerThread
) -> None:
    open_advanced(page)

    def visible(name: str) -> bool:
        return page.locator(f'[data-param="{name}"]').first.is_visible()

    runner = viewer.runner
    assert runner.sim.params.solver == "pbf"
    assert visible("xsph_c") and visible("pbf_iterations")
    assert not visible("viscosity") and not visible("gas_constant")
    assert page.locator('[data-param="rest_density"]').first.is_visible()  # both solvers
    picker = page.locator("#panel select:has(option:text-is('deck'))")
    picker.select_option("deck")
    wait_until(lambda: runner.sim.scene.name == "deck", "the deck scene in the simulation")
    page.wait_for_function("hf.state().scene.name === 'deck'", timeout=WAIT_MS)
    page.wait_for_function(
        "() => { const e = document.querySelector('[data-param=\"viscosity\"]');"
        " return e && e.offsetParent !== null; }",
        timeout=WAIT_MS,
    )
    assert visible("viscosity") and visible("gas_constant")
    assert not visible("xsph_c") and not visible("pbf_iterations")
    # the whole pbf folder is hidden, not left as an empty title
    assert not page.locator("#panel .lil-title:text-is('pbf')").is_visible()


def test_switching_the_solver_live_keeps_the_particles_and_shows_its_parameters(
    page: Page, viewer: ServerThread
) -> None:
    open_advanced(page)

    def visible(name: str) -> bool:
        return page.locator(f'[data-param="{name}"]').first.is_visible()

    runner = viewer.runner
    pause(page, runner)
    before = runner.sim.checkpoint()
    scene_solver = before["params"].get("solver", runner.sim.scene.params.get("solver"))
    page.locator('[data-param="solver"] select').select_option("flip")
    wait_until(lambda: runner.sim.params.solver == "flip", "solver flip in the simulation")
    page.wait_for_function(
        "() => { const e = document.querySelector('[data-param=\"flip_cfl\"]');"
        " return e && e.offsetParent !== null; }",
        timeout=WAIT_MS,
    )
    assert visible("flip_transfer") and visible("flip_tolerance")
    assert not visible("viscosity") and not visible("xsph_c") and not visible("cfl_number")
    # the switch moved nothing
    st = runner.sim.read_state()
    assert st.pos.tobytes() == before["pos"].tobytes() and runner.sim.time == before["time"]
    # back to the scene's solver, for the tests after this one
    page.locator('[data-param="solver"] select').select_option(scene_solver)
    wait_until(lambda: runner.sim.params.solver == scene_solver, "the scene's solver again")
    page.wait_for_function(
        "() => { const e = document.querySelector('[data-param=\"flip_cfl\"]');"
        " return e && e.offsetParent === null; }",
        timeout=WAIT_MS,
    )
    button(page, "Start").click()
    wait_until(lambda: runner.running, "the simulation to run again")


def test_an_on_reset_parameter_waits_for_reset_which_reloads_the_scene_with_it(
    page: Page, viewer: ServerThread
) -> None:
    open_advanced(page)
    runner = viewer.runner
    pause(page, runner)
    page.locator('[data-param="solver"] select').select_option("flip")
    wait_until(lambda: runner.sim.params.solver == "flip", "solver flip in the simulation")
    row = page.locator('[data-param="flip_cell"]').first
    page.wait_for_function(
        "() => { const e = document.querySelector('[data-param=\"flip_cell\"]');"
        " return e && e.offsetParent !== null; }",
        timeout=WAIT_MS,
    )
    assert "on Reset" in row.inner_text()
    cell = runner.sim.params.flip_cell
    box = page.locator('[data-param="flip_cell"] input').first
    box.fill("3")
    box.press("Enter")
    # nothing is sent until Reset: the grid is built at the reset
    page.wait_for_timeout(300)
    assert runner.sim.params.flip_cell == cell and runner.sim.params.solver == "flip"
    sim = runner.sim
    button(page, "Reset").click()
    # Reset reloads the scene with the value, and with the solver in use (a live switch's)
    wait_until(lambda: runner.sim is not sim, "the scene reloaded")
    assert runner.sim.params.flip_cell == 3.0 and runner.sim.params.solver == "flip"
    assert runner.sim.time == 0.0 and runner.sim.scene.name == SCENE
    page.wait_for_function("hf.state().params.flip_cell === 3", timeout=WAIT_MS)
    # the control shows the value in force; a plain Reset now goes back to the scene's start
    assert box.input_value() == "3"
    sim = runner.sim
    button(page, "Reset").click()
    wait_until(lambda: runner.sim.time == 0.0, "the reset")
    assert runner.sim is sim  # no reload: nothing changed


def test_hovering_over_the_fluid_pushes_the_particles_near_the_ray(
    page: Page, viewer: ServerThread, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = viewer.runner
    pause(page, runner)
    button(page, "Reset").click()  # the column at rest
    wait_until(lambda: runner.sim.time == 0.0, "the reset")
    wait_page_synced(page, runner)
    radius = 0.05  # a small pointer (after the reset: it restores the scene's parameters)
    runner.set_params(pointer_radius=radius, pointer_strength=8.0).result(WAIT_S)
    page.wait_for_function(f"hf.state().params.pointer_radius === {radius}", timeout=WAIT_MS)

    cx, cy = screen(page, page.evaluate("hf.centroid()"))
    start, delta, moves = (cx - 30, cy), (3.0, 0.0), 20
    for i in (0, moves):
        assert page.evaluate(f"hf.hitAt({start[0] + i * delta[0]}, {cy})"), "the path misses"
    x0 = runner.sim.state.x.copy()
    v0 = runner.sim.state.v.copy()
    steps0 = runner.sim.steps
    pushes0 = state(page)["pushes"]
    with recorded_pushes(monkeypatch, runner) as pushes:
        hover(page, start, delta, moves)
        sent = state(page)["pushes"] - pushes0
        assert sent >= 3, f"the page sent {sent} pushes while the mouse moved over the fluid"
        wait_until(lambda: len(pushes) >= sent, "the pushes at the server")
        page.mouse.move(5, 5)  # off the fluid (the panel's buttons are over the canvas)
        button(page, "Step").click()
        substeps = runner.sim.params.substeps
        wait_until(lambda: runner.sim.steps == steps0 + substeps, "one frame's steps")
    assert len(pushes) == state(page)["pushes"] - pushes0  # every push sent, no other
    assert not runner.running
    dv = np.linalg.norm(runner.sim.state.v - v0, axis=1)

    # each push's ray (world units): the particles where it meets the fluid (well inside the
    # stretch it forces, from the first particle within the radius to 2 radii beyond), and
    # every particle's distance to it
    near = np.zeros(len(x0), bool)
    to_ray = []
    for push in pushes:
        o, d = np.asarray(push["origin"]), np.asarray(push["direction"])
        d = d / np.linalg.norm(d)
        t = (x0 - o) @ d
        to_ray.append(np.linalg.norm(x0 - o - t[:, None] * d, axis=1))
        t_hit = np.min(np.where(to_ray[-1] < radius, t, np.inf))
        assert np.isfinite(t_hit), "a push whose ray misses the fluid"
        near |= (to_ray[-1] < 0.5 * radius) & (t >= t_hit) & (t <= t_hit + radius)
    far = np.min(to_ray, axis=0) > 4 * radius
    assert near.sum() >= 3 and far.sum() >= 50, (near.sum(), far.sum())
    assert np.median(dv[near]) > 3 * dv[far].max(), (np.median(dv[near]), dv[far].max())
    # pushed along the mouse's motion: to the right on the screen, +x in the world here
    dvx = (runner.sim.state.v - v0)[near, 0]
    assert np.median(dvx) > 0, np.median(dvx)


def test_dragging_with_a_button_orbits_and_does_not_push(
    page: Page, viewer: ServerThread, monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = viewer.runner
    corner = runner.sim.domain[0]  # a corner of the box (its centre is the orbit's pivot)
    with recorded_pushes(monkeypatch, runner) as pushes:
        cx, cy = screen(page, page.evaluate("hf.centroid()"))
        page.mouse.move(cx, cy)
        page.wait_for_timeout(300)  # a still mouse: the next move starts afresh
        before = state(page)["pushes"], len(pushes)
        box_before = screen(page, corner)
        page.mouse.down()
        for i in range(1, 21):
            page.mouse.move(cx + 8 * i, cy + 3 * i)
            page.wait_for_timeout(20)
        page.mouse.up()
        page.wait_for_timeout(500)  # any push would have reached the server by now
        assert (state(page)["pushes"], len(pushes)) == before

        def moved() -> float:
            box_after = screen(page, corner)
            return float(np.hypot(box_after[0] - box_before[0], box_after[1] - box_before[1]))

        # the OrbitControls are damped: the rotation reaches the camera in the page's
        # animation frames, which a loaded machine draws late (CI once saw none in 0.5 s)
        wait_until(lambda: moved() > 5, "the camera to orbit (the box's corner to move 5 px)")

        # the same motion without a button does push (the counts above can change)
        cx, cy = screen(page, page.evaluate("hf.centroid()"))
        hover(page, (cx - 30, cy), (3.0, 0.0), 20)
        wait_until(lambda: len(pushes) > before[1], "a push from hovering")
        assert state(page)["pushes"] > before[0]


# --- 6-7: run controls and scenes ---------------------------------------------------------------


def test_pause_step_reset_buttons(page: Page, viewer: ServerThread) -> None:
    runner = viewer.runner
    wait_until(lambda: runner.sim.time > 0, "the simulation to run")
    pause(page, runner)
    assert button(page, "Start").count() == 1  # the toggle now offers Start
    t1, steps1 = runner.sim.time, runner.sim.steps
    page.wait_for_function(f"hf.state().time === {t1!r}", timeout=WAIT_MS)
    page.wait_for_timeout(500)
    assert (runner.sim.time, runner.sim.steps) == (t1, steps1)  # time stops
    assert state(page)["time"] == t1

    button(page, "Step").click()
    substeps = runner.sim.params.substeps
    wait_until(lambda: runner.sim.steps == steps1 + substeps, "one frame's substeps")
    t2 = runner.sim.time
    assert t2 > t1
    page.wait_for_function(f"hf.state().time === {t2!r}", timeout=WAIT_MS)
    page.wait_for_timeout(300)
    assert (runner.sim.steps, runner.running) == (steps1 + substeps, False)  # still paused

    button(page, "Reset").click()
    wait_until(lambda: (runner.sim.time, runner.sim.steps) == (0.0, 0), "the reset")
    page.wait_for_function("hf.state().time === 0", timeout=WAIT_MS)
    assert not runner.running

    button(page, "Start").click()
    wait_until(lambda: runner.running and runner.sim.time > 0, "the simulation to run again")
    page.wait_for_function("hf.state().running && hf.state().time > 0", timeout=WAIT_MS)


def test_scene_picker_loads_another_scene(page: Page, viewer: ServerThread) -> None:
    runner = viewer.runner
    n_before = state(page)["n"]
    picker = page.locator("#panel select:has(option:text-is('drop'))")
    assert picker.input_value() == SCENE
    picker.select_option("drop")
    wait_until(lambda: runner.sim.scene.name == "drop", "the drop scene in the simulation")
    n = runner.sim.n
    assert n != n_before and abs(n - PARTICLES) < 0.3 * PARTICLES  # the count override kept
    page.wait_for_function(
        f"hf.state().scene.name === 'drop' && hf.state().scene.n === {n} && hf.state().n === {n}",
        timeout=WAIT_MS,
    )
    assert picker.input_value() == "drop"


def test_record_button_writes_a_session_and_shows_its_path(
    page: Page, viewer: ServerThread
) -> None:
    runner = viewer.runner
    record = page.locator("#panel [data-action=record] button")
    assert record.inner_text().endswith("Record")
    assert page.locator("#rec").is_hidden()
    record.click()
    page.wait_for_function("hf.state().recording?.active === true", timeout=WAIT_MS)
    path = Path(state(page)["recording"]["path"])
    assert runner.recording_info()["path"] == str(path)
    indicator = page.locator("#rec")
    assert indicator.is_visible() and "REC" in indicator.inner_text()
    assert record.inner_text().endswith("Stop recording")
    wait_until(lambda: runner.recording_info()["lines"] > 5, "some batches recorded")
    record.click()
    page.wait_for_function("hf.state().recording?.active === false", timeout=WAIT_MS)
    assert indicator.inner_text() == f"session saved: {path}"
    assert record.inner_text().endswith("Record")
    session = read_session(path)  # a whole session, ending with its stop line
    assert session.complete and session.batches > 0


# --- obstacles and periodic axes ----------------------------------------------------------------


def test_the_scenes_obstacles_are_drawn_and_rebuilt_with_the_scene(
    browser: Browser, warm_kernels: None, tmp_path: Path
) -> None:
    from hybridfluid import Simulation, load_scene

    path = tmp_path / "obstacles.toml"
    path.write_text(OBSTACLE_SCENE, encoding="utf-8")
    # 700 particles: at fewer, 3 smoothing lengths no longer fit the periodic axis
    Simulation(load_scene(path)).step(2)  # compiles the solver's kernels, without a time limit
    runner = SimRunner(path, record_dir=tmp_path / "sessions")
    v = ServerThread(ViewerServer(runner, token=TOKEN)).start()
    page = None
    try:
        runner.pause().result(WAIT_S)  # the fluid still in its corner, off the obstacles
        page = open_page(browser, url_of(v))
        wait_page_synced(page, runner)
        expected = [o.to_dict() for o in runner.sim.scene.obstacles]
        assert state(page)["scene"]["obstacles"] == expected
        assert state(page)["scene"]["periodic"] == [False, False, True]

        drawn = page.evaluate("hf.sceneObjects()")
        box, sphere = drawn["obstacles"]
        for mesh in (box, sphere):
            assert mesh["inScene"] and mesh["visible"] and mesh["lit"], mesh
        assert box["geometry"] == "BoxGeometry" and sphere["geometry"] == "SphereGeometry"
        np.testing.assert_allclose(box["bounds"]["min"], expected[0]["lo"], atol=1e-6)
        np.testing.assert_allclose(box["bounds"]["max"], expected[0]["hi"], atol=1e-6)
        np.testing.assert_allclose(sphere["position"], expected[1]["center"], atol=1e-9)
        assert sphere["parameters"]["radius"] == pytest.approx(expected[1]["radius"])
        # z wraps around: the outlines of the two faces across it dashed, the edges along it not
        assert drawn["periodic"] == [False, False, True]
        assert {(b["name"], b["dashed"], b["segments"]) for b in drawn["box"]} == {
            ("walls", False, 4),
            ("periodic", True, 8),
        }
        note = page.locator("#periodic")
        assert note.is_visible() and note.inner_text() == "periodic in z"

        # on the screen: grey solids where they project (the fluid is left of them)
        centres = [[0.1375, 0.034, 0.043], expected[1]["center"]]  # the box's top, the sphere
        points = [screen(page, c) for c in centres]
        around = [(x + dx, y + dy) for x, y in points for dx in (-2, 0, 2) for dy in (-2, 0, 2)]
        rgb = pixels(page, page.screenshot(), around).reshape(2, -1, 3)
        for name, patch in zip(("box", "sphere"), rgb, strict=True):
            grey = (patch.max(axis=1) - patch.min(axis=1) < 30) & (patch.mean(axis=1) > 50)
            assert grey.all(), f"the {name} is not drawn grey there: {patch.tolist()}"

        # another scene: its (no) obstacles replace these, its box has walls all round
        runner.load_scene("dam_break", particles=500).result(WAIT_S)
        page.wait_for_function("hf.state().scene.name === 'dam_break'", timeout=WAIT_MS)
        drawn = page.evaluate("hf.sceneObjects()")
        assert drawn["obstacles"] == [] and drawn["periodic"] == [False, False, False]
        assert [(b["name"], b["dashed"], b["segments"]) for b in drawn["box"]] == [
            ("walls", False, 12)
        ]
        assert note.is_hidden()
        # and back, then Reset: the obstacles drawn again, once
        runner.load_scene(path).result(WAIT_S)
        page.wait_for_function("hf.state().scene.name === 'obstacles'", timeout=WAIT_MS)
        runner.pause().result(WAIT_S)
        button(page, "Reset").click()
        wait_until(lambda: runner.sim.time == 0.0, "the reset")
        wait_page_synced(page, runner)
        drawn = page.evaluate("hf.sceneObjects()")
        assert [m["geometry"] for m in drawn["obstacles"]] == ["BoxGeometry", "SphereGeometry"]
        assert note.is_visible()
        uncaught = [e for e in page.hf_errors if e.startswith("pageerror")]
        assert not uncaught, uncaught
    finally:
        if page is not None:
            page.context.close()
        v.stop()


# --- 8-10: the server's guards, bad messages, shutdown -----------------------------------------


def test_requests_without_token_or_from_a_foreign_origin_are_refused(
    viewer: ServerThread,
) -> None:
    def status(url: str) -> int:
        try:
            with urllib.request.urlopen(url, timeout=WAIT_S) as response:
                return response.status
        except urllib.error.HTTPError as exc:
            return exc.code

    for path in ("/", "/static/app.js"):
        assert status(viewer.base + path) == 403, path
        assert status(f"{viewer.base}{path}?token=wrong-{TOKEN}") == 403, path
    assert status(f"{viewer.base}/static/app.js?token={TOKEN}") == 200

    async def websockets() -> None:
        async with aiohttp.ClientSession() as s:
            ws_url = f"{viewer.base}/ws?token={TOKEN}"
            with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                await s.ws_connect(ws_url, origin="http://evil.example")
            assert refused.value.status == 403
            # the same request from the page's own origin is served
            ws = await s.ws_connect(ws_url, origin=viewer.base)
            await ws.send_str(json.dumps({"type": "hello", "version": protocol.PROTOCOL_VERSION}))
            msg = await ws.receive(timeout=WAIT_S)
            assert json.loads(msg.data)["type"] == "welcome"
            await ws.close()

    in_thread(websockets)


def test_malformed_messages_get_errors_and_the_page_keeps_receiving(
    page: Page, viewer: ServerThread
) -> None:
    runner = viewer.runner
    viscosity = runner.sim.params.viscosity
    # a second socket from the page (its cookie, its origin) sends what the page never would
    errors = page.evaluate(
        """async () => {
            const ws = new WebSocket(`ws://${location.host}/ws`);
            const events = [];
            ws.onmessage = (e) => {
                if (typeof e.data === 'string') events.push(JSON.parse(e.data));
            };
            await new Promise((ok, fail) => { ws.onopen = ok; ws.onerror = fail; });
            const until = (type) => new Promise((ok, fail) => {
                const t0 = performance.now();
                const look = () => {
                    if (events.some((m) => m.type === type)) ok();
                    else if (performance.now() - t0 > 60000) fail(new Error('no ' + type));
                    else setTimeout(look, 20);
                };
                look();
            });
            ws.send(JSON.stringify({ type: 'hello', version: 1 }));
            await until('welcome');
            ws.send('{"type": "set_params", this is not json');
            ws.send(JSON.stringify({ type: 'teleport', id: 'u' }));
            ws.send(JSON.stringify({ type: 'set_params', id: 'r', params: { viscosity: -5 } }));
            ws.send(JSON.stringify({ type: 'ping', id: 'p', t: 1 }));
            await until('pong');
            ws.close();
            return events.filter((m) => m.type === 'error');
        }"""
    )
    assert len(errors) == 3, errors
    garbage, unknown, out_of_range = errors
    assert "not valid JSON" in garbage["message"] and garbage["ref"] is None
    assert "unknown message type" in unknown["message"] and unknown["ref"] == "u"
    assert "viscosity" in out_of_range["message"] and out_of_range["ref"] == "r"
    assert runner.sim.params.viscosity == viscosity  # nothing changed
    # the server goes on: the page's own socket is still served new frames
    seq = state(page)["lastSeq"]
    page.wait_for_function(f"hf.state().connected && hf.state().lastSeq > {seq}", timeout=WAIT_MS)


def test_port_is_free_after_the_server_closes(browser: Browser, warm_kernels: None) -> None:
    v = start_server(particles=1000)
    page = None
    try:
        page = open_page(browser, url_of(v))  # a live WebSocket while the server closes
        port = v.port
        v.stop()  # await server.close()
        page.wait_for_function("!hf.state().connected", timeout=WAIT_MS)
        assert not v.runner.alive  # the simulation thread has ended
        with socket.socket() as probe, pytest.raises(OSError) as refused:
            probe.settimeout(5)
            probe.connect(("127.0.0.1", port))
        assert refused.value.errno == errno.ECONNREFUSED
        with socket.socket() as again:
            # as any server binds (aiohttp does the same): the closed connections' TIME_WAIT
            # entries do not hold the port then
            again.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            again.bind(("127.0.0.1", port))
            again.listen()
    finally:
        if page is not None:
            page.context.close()
        v.stop()


# --- real time on the user's machine (issue 15) -------------------------------------------------


def test_the_status_says_real_time_and_the_fit_box_fits_the_count(
    page: Page, viewer: ServerThread, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The status line says the real-time factor plainly ('0.4× real time'); the fit box
    shows the count and the factor beside it, and its button measures, rebuilds the scene
    with the count it picked, and says what it measured; the page then shows that count."""
    from hybridfluid.viewer import runner as runner_module

    monkeypatch.setattr(runner_module, "FIT_MEASURE_S", 0.6)
    monkeypatch.setattr(runner_module, "FIT_SETTLE_S", 0.1)
    page.wait_for_function(
        "/\\d× real time/.test(document.getElementById('stats').textContent)", timeout=WAIT_MS
    )
    n = viewer.runner.sim.n
    assert state(page)["fitBox"].startswith(f"{n:,} particles")
    page.wait_for_function("/× real time/.test(hf.state().fitBox)", timeout=WAIT_MS)
    page.locator("#fit-button").click()
    page.wait_for_function(
        "hf.state().fit && ['done', 'stopped'].includes(hf.state().fit.phase)", timeout=WAIT_MS
    )
    fit = state(page)["fit"]
    assert fit["phase"] == "done", fit
    assert fit["n_from"] == n and fit["n_to"] == viewer.runner.sim.n
    assert len(fit["history"]) >= 1 and fit["history"][0][0] == n
    page.wait_for_function(f"hf.state().n === {fit['n_to']}", timeout=WAIT_MS)
    st = state(page)
    assert f"{fit['n_to']:,}" in st["fitNote"]
    assert st["fitBox"].startswith(f"{fit['n_to']:,} particles")


def test_space_after_step_starts_the_simulation(page: Page, viewer: ServerThread) -> None:
    """Space right after a click on Step (running) starts the simulation: the page knew
    it was paused only from the next status, up to 250 ms later, so the Space sent a
    pause, and it stepped once; the focused Step button must not take the Space either."""
    runner = viewer.runner
    wait_until(lambda: runner.running, "the simulation to run")
    page.wait_for_function("hf.state().running", timeout=WAIT_MS)
    button(page, "Step").click()
    page.keyboard.press("Space")
    wait_until(lambda: runner.running, "Space to start the simulation")
    page.wait_for_timeout(800)
    assert runner.running
    page.wait_for_function("hf.state().running", timeout=WAIT_MS)


SAMPLE_RANGES_JS = """async ([count, ms]) => {
    const out = [];
    for (let i = 0; i < count; i++) {
        await new Promise((r) => setTimeout(r, ms));
        const f = hf.state().frameColour;
        if (f) out.push([f.lo, f.hi, f.frameLo, f.frameHi, hf.state().legend]);
    }
    return out;
}"""


def test_the_colour_legend_follows_the_fluid_smoothly_and_locks(
    page: Page, viewer: ServerThread
) -> None:
    """Each frame brings its own colour range (it jumped: white was 3.6 m/s, then 0.26);
    the page draws with, and the legend shows, a range that follows it smoothly, and the
    legend's lock keeps it fixed while the frames' own ranges move on."""
    page.wait_for_function("hf.state().frames >= 10 && hf.state().legend", timeout=WAIT_MS)
    auto = page.evaluate(SAMPLE_RANGES_JS, [25, 80])
    frame_moves = sum(abs(b[3] - a[3]) for a, b in zip(auto, auto[1:], strict=False))
    shown_moves = sum(abs(b[1] - a[1]) for a, b in zip(auto, auto[1:], strict=False))
    assert frame_moves > 0, "the frames' ranges did not change: nothing to smooth"
    assert shown_moves < frame_moves, (shown_moves, frame_moves)
    page.locator("#legend-lock").check()
    assert state(page)["legendLocked"] is True
    page.wait_for_timeout(300)  # the legend's text is redrawn at 4 Hz
    locked = page.evaluate(SAMPLE_RANGES_JS, [15, 100])
    assert len({(lo, hi) for lo, hi, *_ in locked}) == 1, "the locked range moved"
    assert len({text for *_, text in locked}) == 1  # and so did the legend's text not
    assert len({(flo, fhi) for _, _, flo, fhi, _ in locked}) > 1  # while the frames' did
    page.locator("#legend-lock").uncheck()
    unlocked = page.evaluate(SAMPLE_RANGES_JS, [15, 100])
    assert len({(lo, hi) for lo, hi, *_ in unlocked}) > 1, "unlocked, the range stays put"


def test_a_page_left_open_reconnects_to_a_restarted_viewer(
    browser: Browser, warm_kernels: None, tmp_path: Path
) -> None:
    """A viewer restarted on the same port with the same token (``hybridfluid view`` keeps
    one per user: server.user_token) takes the open page back by itself; one restarted with
    another token is named as such (its URL is the way back), not left as a silent 403."""

    def serve(port: int, token: str) -> ServerThread:
        runner = SimRunner(SCENE, overrides={"particles": 800}, record_dir=tmp_path)
        return ServerThread(ViewerServer(runner, token=token)).start(port)

    first = serve(0, TOKEN)
    port = first.port
    page = None
    second = third = None
    try:
        page = open_page(browser, url_of(first))
        first.stop()
        page.wait_for_function("!hf.state().connected", timeout=WAIT_MS)
        second = serve(port, TOKEN)
        page.wait_for_function("hf.state().connected && hf.state().connects >= 2", timeout=WAIT_MS)
        seq = state(page)["lastSeq"]
        page.wait_for_function(f"hf.state().lastSeq > {seq}", timeout=WAIT_MS)
        second.stop()
        second = None
        third = serve(port, "another-token-0123456789abcdef-xyz")
        page.wait_for_function(
            "(hf.state().disconnected || '').includes('another token')", timeout=WAIT_MS
        )
        assert not state(page)["connected"]
    finally:
        if page is not None:
            page.context.close()
        for v in (second, third):
            if v is not None:
                v.stop()
