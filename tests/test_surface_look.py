"""The viewer's water-surface look (static/surface.js, FluidView's looks in static/render.js) in
a real browser: headless Chromium (Debian's, software WebGL) on the real page, against the real
server running a small dam break (about 3000 particles).

The page's view is reached through its module (``import('/static/render.js')``:
``FluidView.current``); the surface's targets are read back with ``view.readSurface`` (the
spheres' depth as drawn, and after the narrow-range filter).

Without Chromium (or Playwright) the tests are skipped, unless the environment variable CI is
set: then they fail and say so.
"""

from __future__ import annotations

import base64
from collections.abc import Iterator

import numpy as np
import pytest

from hybridfluid.viewer.server import ServerThread
from test_viewer_browser import (
    BACKGROUND,
    SCENE,
    VIEWPORT,
    WAIT_MS,
    WAIT_S,
    decode_png,
    open_page,
    start_server,
    url_of,
    wait_until,
)

try:
    from playwright.sync_api import Browser, Page, sync_playwright
except ImportError:  # pragma: no cover - handled by the browser fixture
    sync_playwright = None  # type: ignore[assignment]

VIEW = "(await import('/static/render.js')).FluidView.current"


@pytest.fixture(scope="module")
def viewer(warm_kernels: None, tmp_path_factory) -> Iterator[ServerThread]:
    v = start_server(record_dir=tmp_path_factory.mktemp("sessions"))
    try:
        yield v
    finally:
        v.stop()


@pytest.fixture(scope="module")
def page(viewer: ServerThread, browser: Browser) -> Iterator[Page]:
    """One page for the module, opened with ``?look=surface`` (each test leaves it in the
    surface look, the marker hidden)."""
    p = paused_page(viewer, browser, "look=surface")
    try:
        yield p
    finally:
        p.context.close()


def paused_page(viewer: ServerThread, browser: Browser, query: str = "") -> Page:
    """The page on the scene a moment after its start (the column falling), paused, with the
    frame drawn; console errors and uncaught exceptions in ``page.hf_errors``."""
    runner = viewer.runner
    runner.load_scene(SCENE).result(WAIT_S)
    runner.start().result(WAIT_S)
    page = open_page(browser, url_of(viewer))
    if query:  # (the login's redirect keeps no other query parameters: the page again)
        page.goto(f"{viewer.base}/?{query}")
        page.wait_for_function(
            "window.hf && hf.state().connected && hf.state().frames > 0", timeout=WAIT_MS
        )
    page.wait_for_function("hf.state().time > 0.15", timeout=WAIT_MS)
    runner.pause().result(WAIT_S)
    page.wait_for_function("!hf.state().running", timeout=WAIT_MS)
    seq = runner.latest()[0]
    page.wait_for_function(f"hf.state().lastSeq >= {seq}", timeout=WAIT_MS)
    return page


def view(page: Page, expression: str):
    """Evaluate ``expression`` with ``view`` bound to the page's FluidView."""
    return page.evaluate(f"async () => {{ const view = {VIEW}; return {expression}; }}")


def picture(page: Page) -> np.ndarray:
    """The page's pixels (H, W, 3) as drawn now (a forced draw, then a screenshot decoded by
    the browser: no imaging library)."""
    view(page, "view.tick(true)")
    # the panel, status line and legend change on their own (the frame rate): hidden
    page.add_style_tag(content="body > *:not(#stage) { visibility: hidden !important; }")
    return decode_png(page, page.screenshot())


def errors(page: Page) -> list[str]:
    return list(page.hf_errors)  # type: ignore[attr-defined]


def roughness(depth: np.ndarray, ring: int = 3) -> float:
    """Mean |Laplacian| of the depth over pixels whose whole (2 ring + 1)^2 neighbourhood is
    water: the bumps of the surface, away from its silhouettes."""
    water = depth > 0
    inner = water.copy()
    for dy in range(-ring, ring + 1):
        for dx in range(-ring, ring + 1):
            inner &= np.roll(np.roll(water, dy, 0), dx, 1)
    lap = (
        np.roll(depth, 1, 0) + np.roll(depth, -1, 0) + np.roll(depth, 1, 1) + np.roll(depth, -1, 1)
    ) - 4 * depth
    assert inner.sum() > 500, f"only {inner.sum()} pixels well inside the water"
    return float(np.abs(lap[inner]).mean())


def targets(page: Page) -> tuple[np.ndarray, np.ndarray]:
    """The spheres' depth as drawn and after the filter, of one draw (m; 0: no water)."""
    read = view(
        page,
        """(view.tick(true), ['depth', 'smoothed'].map((name) => {
            const { width, height, data } = view.readSurface(name);
            const bytes = new Uint8Array(data.buffer);
            let s = '';
            for (let i = 0; i < bytes.length; i += 8192) {
                s += String.fromCharCode.apply(null, bytes.subarray(i, i + 8192));
            }
            return [width, height, btoa(s)];
        }))""",
    )
    return tuple(  # type: ignore[return-value]
        np.frombuffer(base64.b64decode(b64), "<f4").reshape(h, w).astype(float)
        for w, h, b64 in read
    )


def test_surface_look_draws_water_without_errors(page: Page) -> None:
    look = view(page, "({look: view.look, looks: view.looks, reason: view.lookReason})")
    assert look["look"] == "surface" and look["looks"] == ["surface", "particles"]
    assert "?look=surface" in look["reason"]
    img = picture(page)
    background = (img == BACKGROUND).all(axis=-1)
    # the water: where the particles are, not the background, and blue-green
    c = page.evaluate("(() => { const c = hf.centroid(); return hf.toScreen(...c); })()")
    x, y = round(c["x"]), round(c["y"])
    patch = img[y - 3 : y + 4, x - 3 : x + 4].reshape(-1, 3)
    assert not background[y - 3 : y + 4, x - 3 : x + 4].any()
    r, g, b = patch.mean(axis=0)
    assert b > r + 20 and g > r + 10, f"not water-coloured at the centroid: {r, g, b}"
    assert 0.02 < (~background).mean() < 0.6
    assert not errors(page), errors(page)


def test_software_webgl_starts_with_particles_and_says_why(
    viewer: ServerThread, browser: Browser
) -> None:
    page = open_page(browser, url_of(viewer))
    try:
        page.goto(f"{viewer.base}/?look=nonsense")
        page.wait_for_function("window.hf && hf.state().frames > 0", timeout=WAIT_MS)
        look = view(page, "({look: view.look, reason: view.lookReason})")
        assert look["look"] == "particles"
        assert look["reason"].startswith("particles: WebGL runs in software here")
        assert "SwiftShader" in look["reason"]
        # an unknown ?look= is named in a warning, not an error
        assert not errors(page), errors(page)
    finally:
        page.context.close()


def test_the_filter_smooths_the_depth(page: Page) -> None:
    """Inside the water, the filtered depth is much less bumpy than the spheres' depth; with
    the filter's iterations at 0 the two are the same (so the measure sees a no-op)."""
    iterations = view(page, "view.surface.iterations")
    try:
        raw, smoothed = targets(page)
        # the silhouette is kept: water stays water and background stays background
        assert ((raw > 0) == (smoothed > 0)).all()
        before, after = roughness(raw), roughness(smoothed)
        assert after < 0.35 * before, (before, after)
        # the depth stays where the water is: within a sphere radius (the median: at the
        # silhouettes, where only the inner side is averaged, it moves more)
        inside = raw > 0
        radius = view(page, "view.surface.sphereRadius")
        assert np.median(np.abs(smoothed[inside] - raw[inside])) < radius
        view(page, "view.surface.iterations = 0")
        raw0, same = targets(page)
        assert roughness(same) == pytest.approx(roughness(raw0))
        assert not errors(page), errors(page)
    finally:
        view(page, f"view.surface.iterations = {iterations}")


def test_toggling_the_look_both_ways(page: Page) -> None:
    try:
        assert view(page, "view.look") == "surface"
        water = picture(page)
        view(page, "(window.hfLooks = [], view.onLookChange = (look) => hfLooks.push(look))")
        assert view(page, "view.setLook('particles')") is True
        beads = picture(page)
        reason = view(page, "view.lookReason")
        assert reason.startswith("particles: chosen") and "?look=surface" in reason
        assert view(page, "view.setLook('bubbles')") is False  # unknown: nothing changes
        assert view(page, "view.look") == "particles"
        assert view(page, "view.setLook('surface')") is True
        again = picture(page)
        assert page.evaluate("hfLooks") == ["particles", "surface"]  # the panel's hook
        changed = np.abs(beads - water).sum(axis=-1) > 30
        assert changed.mean() > 0.01, "the surface looks like the particles"
        # back to the surface: the same picture as before
        assert np.abs(again - water).sum(axis=-1).max() <= 3
        # the box, floor and background are the same in both looks
        far = ~changed
        assert np.abs(water[far] - beads[far]).mean() < 1.0
        assert not errors(page), errors(page)
    finally:
        view(page, "(view.onLookChange = null, view.setLook('surface'))")


def test_the_marker_and_hit_test_work_in_the_surface_look(page: Page) -> None:
    """Hovering over the water shows the pointer's orange marker on the water."""
    try:
        c = page.evaluate("(() => { const c = hf.centroid(); return hf.toScreen(...c); })()")
        before = picture(page)
        assert page.evaluate(f"hf.hitAt({c['x']}, {c['y']})") is not None
        page.mouse.move(c["x"] - 5, c["y"])
        page.mouse.move(c["x"], c["y"])
        wait_until(lambda: view(page, "view.marker.visible"), "the marker to show")
        after = picture(page)
        x, y = round(c["x"]), round(c["y"])
        r, g, b = after[y - 2 : y + 3, x - 2 : x + 3].reshape(-1, 3).mean(axis=0)
        assert r > 200 and r > b + 80, f"no orange marker at the pointer: {r, g, b}"
        assert np.abs(after - before).sum(axis=-1).max() > 100
        assert not errors(page), errors(page)
    finally:
        page.mouse.move(0, 0)
        view(page, "view.showMarker(null)")


def test_the_frame_rate_probe_keeps_the_surface_only_within_its_budget(page: Page) -> None:
    """The hardware default's check, run here: 8 surface frames timed, then the surface stays
    if their median is within 1000/30 ms, else particles, the reason giving the time."""
    try:
        look, reason = view(
            page,
            """(() => {
                view.startProbe();
                for (let i = 0; i < 8 && view.probe; i++) view.tick(true);
                return [view.look, view.lookReason];
            })()""",
        )
        ms = float(reason.split(" ms a frame")[0].split()[-1])
        if ms > 1000 / 30:
            assert look == "particles" and "over the 33 ms budget" in reason, reason
        else:
            assert look == "surface" and "draws the water in" in reason, reason
        assert not errors(page), errors(page)
    finally:
        view(page, "view.setLook('surface')")


def test_the_surface_follows_a_resize(page: Page) -> None:
    try:
        page.set_viewport_size({"width": 900, "height": 600})
        page.wait_for_function("document.getElementById('view').width === 900", timeout=WAIT_MS)
        width, height, scale = view(
            page,
            """(view.tick(true), [view.readSurface('smoothed').width,
                view.readSurface('smoothed').height, view.surface.scale])""",
        )
        assert (width, height) == (round(900 * scale), round(600 * scale))
        img = picture(page)
        assert img.shape[:2] == (600, 900)
        assert not (img == BACKGROUND).all(axis=-1).all()
        assert not errors(page), errors(page)
    finally:
        page.set_viewport_size(VIEWPORT)


def test_isolated_particles_are_spray_and_a_lattice_is_not(page: Page) -> None:
    """markSpray on a 6^3 lattice at the spacing, plus one particle 3 spacings away from it
    and a pair 3 away the other way: the three are spray, the lattice is not."""
    flags, count = view(
        page,
        """(() => {
            const s = 0.02, pts = [];
            for (let i = 0; i < 6; i++) for (let j = 0; j < 6; j++) for (let k = 0; k < 6; k++) {
                pts.push(0.2 + i * s, 0.2 + j * s, 0.2 + k * s);
            }
            pts.push(0.2 + 8 * s, 0.25, 0.25, 0.2 - 3 * s, 0.25, 0.25, 0.2 - 3 * s, 0.25 + s, 0.25);
            const n = pts.length / 3, flags = new Float32Array(n);
            const count = view.surface.markSpray(Float32Array.from(pts), n, flags,
                { lo: [0, 0, 0], hi: [1, 1, 1], spacing: s });
            return [Array.from(flags), count];
        })()""",
    )
    assert count == 3 and flags[-3:] == [1, 1, 1] and not any(flags[:-3])
