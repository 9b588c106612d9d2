"""The viewer's control panel (static/panel.js) in a real browser: headless Chromium (Debian's,
driven by Playwright) on the real page, against the real server, as tests/test_viewer_browser.py
runs them (its helpers are imported): one server around a small dam break (about 3000
particles) and one browser for the module, a fresh page per test with the simulation back at
the scene's start, paused (the values are read from the simulation, ``runner.sim.params``).

Without Chromium (or Playwright) the tests are skipped, unless the environment variable CI is
set: then they fail and say so.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hybridfluid.params import PARAM_SPECS
from test_viewer_browser import (
    SCENE,
    WAIT_MS,
    WAIT_S,
    button,
    open_page,
    start_server,
    url_of,
    wait_until,
)

try:
    from playwright.sync_api import Browser, Page, sync_playwright
except ImportError:  # pragma: no cover - handled by the browser fixture
    sync_playwright = None  # type: ignore[assignment]

VALIDATION_SCENE = "validate_dam_break_n2"  # the accurate solver, periodic in z
# (scene, solver, [choices that bring more sliders out: each walked once more with them])
WALKS = [
    (SCENE, "pbf", [{}]),
    (SCENE, "wcsph", [{}, {"eos": "ideal"}]),
    (SCENE, "flip", [{}, {"flip_transfer": "flip"}]),
    (VALIDATION_SCENE, "accurate", [{}, {"viscosity_model": "laminar"}]),
]
CHOICES = ("solver", "eos", "flip_transfer", "viscosity_model")  # the walks' choices


@pytest.fixture(scope="module")
def viewer(warm_kernels: None, tmp_path_factory) -> Iterator[Any]:
    """The module's server (the simulation thread starts running at once)."""
    v = start_server(record_dir=tmp_path_factory.mktemp("sessions"))
    try:
        yield v
    finally:
        v.stop()


@pytest.fixture
def page(viewer, browser: Browser) -> Iterator[Page]:
    """The page on the module's server, the simulation at the scene's start with the scene's
    values, paused; the server's refusals the page received are in ``page.refusals``; after
    the test, no uncaught exception may have happened in the page."""
    runner = viewer.runner
    runner.pause().result(WAIT_S)
    runner.load_scene(SCENE).result(WAIT_S)
    p = open_page(browser, url_of(viewer))
    refusals: list[str] = []
    # app.js logs each error event: "hybridfluid server: <message>"
    p.on(
        "console",
        lambda m: refusals.append(m.text) if m.text.startswith("hybridfluid server:") else None,
    )
    p.refusals = refusals  # type: ignore[attr-defined]
    try:
        yield p
        uncaught = [e for e in p.hf_errors if e.startswith("pageerror")]  # type: ignore[attr-defined]
        assert not uncaught, uncaught
    finally:
        p.context.close()


# --- helpers ------------------------------------------------------------------------------------


def open_advanced(page: Page) -> None:
    """Open the panel's advanced level (closed at first; a panel without levels shows all)
    and wait for lil-gui's opening transition to end."""
    if page.locator("#panel .hf-advanced").count() == 0:
        return
    if "lil-closed" in (page.locator("#panel .hf-advanced").get_attribute("class") or ""):
        page.locator("#panel .hf-advanced > .lil-title").click()
    page.wait_for_function(
        "() => { const f = document.querySelector('#panel .hf-advanced');"
        " return !f.classList.contains('lil-closed') && !f.classList.contains('lil-transition'); }"
    )


def visible(page: Page, name: str) -> bool:
    """Whether parameter ``name`` has a control the user can see."""
    return page.evaluate(
        "(name) => [...document.querySelectorAll(`#panel .lil-controller[data-param=${name}]`)]"
        ".some((e) => e.offsetParent !== null)",
        name,
    )


def visible_sliders(page: Page) -> list[tuple[str, int]]:
    """(parameter, its k-th slider: a vector's component) of every slider shown."""
    return [
        (name, k)
        for name, k in page.evaluate(
            """() => {
              const seen = {};
              const out = [];
              for (const e of document.querySelectorAll(
                  '#panel .lil-controller.lil-has-slider[data-param]')) {
                const name = e.dataset.param;
                seen[name] = (seen[name] ?? -1) + 1;
                if (e.offsetParent !== null) out.push([name, seen[name]]);
              }
              return out;
            }"""
        )
    ]


def sim_value(runner, name: str, k: int) -> float:
    value = getattr(runner.sim.params, name)
    return float(value[k] if isinstance(value, tuple) else value)


def close(a: float, b: float) -> bool:
    """Equal as the slider's box shows them (5 significant digits)."""
    return math.isclose(a, b, rel_tol=2e-4, abs_tol=1e-12)


DRAG = """([name, k, end]) => {
  // mouse events on lil-gui's own listeners (mousedown on the slider, then mousemove and
  // mouseup on the window), as a press at the slider's end and a drag past it make them;
  // one call into the page instead of one per mouse step
  const row = document.querySelectorAll(
    `#panel .lil-controller.lil-has-slider[data-param="${name}"]`)[k];
  const s = row.querySelector('.lil-slider');
  const r = s.getBoundingClientRect();
  const y = r.top + r.height / 2;
  const [x0, x1] = end === 'low' ? [r.left + 1, r.left - 60] : [r.right - 1, r.right + 60];
  const at = (x) => ({ clientX: x, clientY: y, bubbles: true, cancelable: true, button: 0 });
  s.dispatchEvent(new MouseEvent('mousedown', at(x0)));
  window.dispatchEvent(new MouseEvent('mousemove', at(x1)));
  window.dispatchEvent(new MouseEvent('mouseup', at(x1)));
  return row.querySelector('input').value;
}"""


def drag_to_end(page: Page, name: str, k: int, end: str) -> float:
    """Press on slider ``k`` of ``name`` at its ``end`` ('low' or 'high') and drag past it,
    as a user would to reach the end; returns the value its box then shows."""
    return float(page.evaluate(DRAG, [name, k, end]))


def wait_page_param(page: Page, name: str, value: Any) -> None:
    """Until the page has the server's value ``value`` of ``name``."""
    page.wait_for_function(
        "([name, v]) => JSON.stringify(hf.state().params?.[name]) === JSON.stringify(v)",
        arg=[name, value],
        timeout=WAIT_MS,
    )


def restore(page: Page, runner, values: dict[str, Any]) -> None:
    """Put the parameters ``values`` back from the Python side, together, and wait until the
    page has them (the next slider's range depends on them)."""
    changed = {n: v for n, v in values.items() if getattr(runner.sim.params, n) != v}
    if changed:
        runner.set_params(**changed).result(WAIT_S)
    for name, value in values.items():
        wait_page_param(page, name, list(value) if isinstance(value, tuple) else value)


# --- the tests ----------------------------------------------------------------------------------


def test_every_slider_offers_only_values_the_server_accepts(page: Page, viewer) -> None:
    """Each slider of the panel, for each live solver of the dam break (pbf, wcsph, flip)
    and the accurate solver of a validation scene, and again with the choices that show more
    sliders, dragged to both of its ends: the server takes each value (no refusal) and the
    simulation's parameter is the value the slider's box shows."""
    runner = viewer.runner
    page.set_viewport_size({"width": 1280, "height": 1400})  # the whole panel, no scrolling
    open_advanced(page)
    walked: set[tuple[str, str, int]] = set()
    failures: list[str] = []
    for scene, solver, variants in WALKS:
        runner.load_scene(scene, particles=3000).result(WAIT_S)
        for name in CHOICES:  # the page has the scene's values
            wait_page_param(page, name, getattr(runner.sim.params, name))
        for variant in variants:
            for name, value in {"solver": solver, **variant}.items():
                runner.set_params(**{name: value}).result(WAIT_S)
                wait_page_param(page, name, value)
            start = runner.sim.params
            for name, k in visible_sliders(page):
                if (solver, name, k) in walked or not PARAM_SPECS[name].live:
                    continue  # an "on Reset" value is sent with the Reset, not live
                walked.add((solver, name, k))
                original = getattr(start, name)
                # both ends, then back: a slider's range depends on the others' values only
                for end in ("low", "high"):
                    before = len(page.refusals)  # type: ignore[attr-defined]
                    shown = drag_to_end(page, name, k, end)

                    def settled(name=name, k=k, shown=shown, before=before) -> bool:
                        page.wait_for_timeout(5)  # lets Playwright deliver the console events
                        return len(page.refusals) > before or close(  # type: ignore[attr-defined]
                            sim_value(runner, name, k), shown
                        )

                    wait_until(settled, f"the server's answer to {name}[{k}] = {shown}")
                    new = page.refusals[before:]  # type: ignore[attr-defined]
                    if new:
                        failures.append(f"{solver}: {name}[{k}] at its {end} end {shown}: {new}")
                    elif not close(sim_value(runner, name, k), shown):
                        failures.append(
                            f"{solver}: {name}[{k}] at its {end} end: the slider shows {shown}, "
                            f"the simulation has {sim_value(runner, name, k)}"
                        )
                back = {name: original}
                if name == "rest_density":  # the panel sends the mass along
                    back["particle_mass"] = start.particle_mass
                restore(page, runner, back)
    # every solver's sliders were found (the basic level's and the advanced level's)
    names = {(s, n) for s, n, _ in walked}
    for solver, name in [
        ("pbf", "xsph_c"),
        ("pbf", "scorr_k"),
        ("pbf", "smoothing_length"),
        ("wcsph", "viscosity"),
        ("wcsph", "gas_constant"),
        ("flip", "flip_cfl"),
        ("flip", "flip_blend"),
        ("pbf", "gravity"),
        ("accurate", "artificial_alpha"),
        ("accurate", "viscosity"),
    ]:
        assert (solver, name) in names, f"no {name} slider walked for {solver}"
    assert not failures, "\n".join(failures)


def test_a_fluid_preset_sets_its_values_for_the_solver(page: Page, viewer) -> None:
    """The basic level's fluid choice: 'honey' sets PBF's XSPH viscosity and the density
    (with the particle mass in proportion), and the choice then shows it; 'water' goes back."""
    runner = viewer.runner
    start = runner.sim.params
    assert page.locator("[data-control=fluid] select").input_value() == "water"
    page.locator("[data-control=fluid] select").select_option("honey")
    wait_until(lambda: runner.sim.params.xsph_c == 0.5, "honey's XSPH viscosity")
    p = runner.sim.params
    assert p.rest_density == 1420
    assert math.isclose(p.particle_mass, start.particle_mass * 1.42, rel_tol=1e-9)
    page.wait_for_function(
        "document.querySelector('[data-control=fluid] select').value === 'honey'"
    )
    page.locator("[data-control=fluid] select").select_option("water")
    wait_until(lambda: runner.sim.params.xsph_c == 0.05, "water's XSPH viscosity")
    assert not page.refusals  # type: ignore[attr-defined]


def test_reset_keeps_the_values_set_and_scene_defaults_restores_the_scenes(
    page: Page, viewer
) -> None:
    """A value typed into a slider's box survives Reset (the run starts again with it);
    'scene defaults' starts again with the scene's own value."""
    runner = viewer.runner
    scene_value = runner.sim.params.xsph_c
    box = page.locator('[data-param="xsph_c"] input')
    box.fill("0.3")
    box.press("Enter")
    wait_until(lambda: runner.sim.params.xsph_c == 0.3, "xsph_c = 0.3 in the simulation")
    button(page, "Step").click()
    wait_until(lambda: runner.sim.steps > 0, "a step")
    button(page, "Reset").click()
    wait_until(lambda: runner.sim.steps == 0, "the reset")
    assert runner.sim.params.xsph_c == 0.3, "Reset dropped the value set"
    page.wait_for_function("hf.state().params.xsph_c === 0.3", timeout=WAIT_MS)
    assert box.input_value() == "0.3"
    # and a second Reset too (the scene's start values are still the scene's own)
    button(page, "Step").click()
    wait_until(lambda: runner.sim.steps > 0, "a step")
    button(page, "Reset").click()
    wait_until(lambda: runner.sim.steps == 0, "the second reset")
    assert runner.sim.params.xsph_c == 0.3, "a second Reset dropped the value set"
    button(page, "Step").click()
    wait_until(lambda: runner.sim.steps > 0, "a step")
    button(page, "scene defaults").click()
    wait_until(lambda: runner.sim.steps == 0, "the reload")
    wait_until(lambda: runner.sim.params.xsph_c == scene_value, "the scene's xsph_c")
    page.wait_for_function(f"hf.state().params.xsph_c === {scene_value}", timeout=WAIT_MS)
    assert not page.refusals  # type: ignore[attr-defined]


def test_a_validation_scene_hides_the_parameters_it_ignores(page: Page, viewer) -> None:
    """The validation dam break (accurate solver, boundary particles, artificial viscosity,
    Tait): the wall force's, the physical viscosity's and the ideal gas's parameters do
    nothing there and are not shown; those that act are."""
    runner = viewer.runner
    runner.load_scene("validate_dam_break_n2", particles=3000).result(WAIT_S)
    page.wait_for_function(
        "hf.state().scene?.name === 'validate_dam_break_n2'"
        " && hf.state().params.solver === 'accurate'",
        timeout=WAIT_MS,
    )
    open_advanced(page)
    for name in ("wall_stiffness", "wall_damping", "viscosity", "gas_constant", "xsph_c"):
        assert not visible(page, name), f"{name} has no effect here and is shown"
    for name in ("artificial_alpha", "sound_speed", "gravity", "time_step", "viscosity_model"):
        assert visible(page, name), f"{name} acts here and is not shown"
    # a choice that switches one on shows it (viscosity_model 'laminar' reads viscosity)
    page.locator('[data-param="viscosity_model"] select').select_option("laminar")
    wait_until(lambda: runner.sim.params.viscosity_model == "laminar", "the laminar model")
    page.wait_for_function(
        "[...document.querySelectorAll('[data-param=viscosity]')].some((e) => e.offsetParent)",
        timeout=WAIT_MS,
    )
    assert not visible(page, "artificial_alpha")


def test_camera_views_look_along_their_axes(page: Page) -> None:
    """camera.js on a real FluidView: 'front' looks along z, 'side' along x, 'top' down y
    (the box's centre line along that axis is one point on the screen), each with the whole
    box in the picture; 'home' puts back the opening view. The panel has the four buttons."""
    for name in ("home", "front", "side", "top"):
        assert page.locator(f'#panel button[data-action="camera-{name}"]').is_visible()
    result = page.evaluate(
        """async () => {
          const base = new URL('/static/', location.href);
          const { FluidView } = await import(new URL('render.js', base).href);
          const { setCameraView } = await import(new URL('camera.js', base).href);
          const holder = document.createElement('div');
          document.body.appendChild(holder);
          const view = new FluidView(holder);
          const lo = [0, 0, 0], hi = [1.6, 0.6, 0.4];
          view.setBox(lo, hi, 0.02);
          const c = lo.map((l, k) => (l + hi[k]) / 2);
          const home = view.camera.position.toArray();
          const out = {};
          for (const name of ['front', 'side', 'top', 'home']) {
            setCameraView(view, name);
            const spread = [0, 1, 2].map((k) => {
              const a = c.slice(); const b = c.slice();
              a[k] = lo[k]; b[k] = hi[k];
              const p = view.toClient(...a); const q = view.toClient(...b);
              return Math.hypot(p.x - q.x, p.y - q.y);
            });
            const rect = view.canvas.getBoundingClientRect();
            let inside = true;
            const corners = [];
            for (let i = 0; i < 8; i++) {
              const corner = [0, 1, 2].map((k) => (i & (1 << k) ? hi[k] : lo[k]));
              const p = view.toClient(...corner);
              corners.push([Math.round(p.x), Math.round(p.y)]);
              inside &&= p.x >= rect.left && p.x <= rect.right;
              inside &&= p.y >= rect.top && p.y <= rect.bottom;
            }
            const where = [rect.left, rect.top, rect.right, rect.bottom].map(Math.round);
            const position = view.camera.position.toArray();
            out[name] = { spread, inside, corners, where, position };
          }
          out.homeAgain = Math.hypot(...out.home.position.map((v, k) => v - home[k]));
          return out;
        }"""
    )
    for name, axis in (("front", 2), ("side", 0), ("top", 1)):
        spread = result[name]["spread"]
        assert spread[axis] < 1.0, f"{name}: the {'xyz'[axis]} axis is not seen end-on: {spread}"
        assert min(s for k, s in enumerate(spread) if k != axis) > 20, (name, spread)
        assert result[name]["inside"], f"{name}: the box leaves the picture: {result[name]}"
    assert min(result["home"]["spread"]) > 20  # the opening view is oblique
    assert result["homeAgain"] < 1e-9, "home is not the opening view"


def test_panel_levels_fit_and_screenshots(page: Page, viewer, tmp_path: Path) -> None:
    """The basic level is open and the advanced closed at first; the look choice is in the
    basic level's view part. Every number fits its box and no name is cut short, with either
    level open and with each live solver (screenshots in tmp_path, to look at)."""
    runner = viewer.runner
    basic = page.locator("#panel .hf-basic")
    assert "lil-closed" not in (basic.get_attribute("class") or "")
    assert "lil-closed" in (page.locator("#panel .hf-advanced").get_attribute("class") or "")
    look = page.locator("#panel .hf-basic [data-control=look] select")
    assert look.is_visible()
    assert "particles" in look.evaluate("(s) => [...s.options].map((o) => o.value)")
    for name in ("xsph_c", "rest_density", "pointer_strength", "pointer_radius", "gravity"):
        assert page.locator(f'#panel .hf-basic [data-param="{name}"]').first.is_visible(), name
    assert not visible(page, "scorr_k")  # advanced: closed
    page.screenshot(path=str(tmp_path / "panel_basic.png"))

    cut = """() => {
      const bad = [];
      for (const e of document.querySelectorAll('#panel input, #panel .lil-name')) {
        if (e.offsetParent === null) continue;
        if (e.scrollWidth > e.clientWidth + 1) bad.push(e.value ?? e.textContent);
      }
      return bad;
    }"""
    assert page.evaluate(cut) == []
    open_advanced(page)
    page.wait_for_timeout(500)  # lil-gui's opening transition
    height = page.evaluate("document.querySelector('#panel > .lil-children').scrollHeight")
    page.set_viewport_size({"width": 1280, "height": int(height) + 60})
    page.wait_for_timeout(300)
    page.locator("#panel").screenshot(path=str(tmp_path / "panel_advanced.png"))
    assert visible(page, "scorr_k")
    assert page.evaluate(cut) == []
    for solver in ("wcsph", "flip"):  # the other solvers' rows fit as well
        runner.set_params(solver=solver).result(WAIT_S)
        wait_page_param(page, "solver", solver)
        page.wait_for_timeout(100)
        assert page.evaluate(cut) == [], solver
    page.locator("#panel").screenshot(path=str(tmp_path / "panel_advanced_flip.png"))


def test_the_panels_checks_agree_with_the_servers(page: Page) -> None:
    """The checks the panel mirrors (panel.js refusal(), which narrows the sliders) against
    the simulation's own (Simulation.set_params) on random combinations of the parameters
    they couple, for each solver: no combination the panel takes is refused (a slider would
    offer it), and the panel refuses at most a few the server takes."""
    from hybridfluid import Simulation, load_scene
    from hybridfluid.params import ParamError, spec_dicts

    rng = np.random.default_rng(15)
    specs = spec_dicts()
    checks = []
    for scene, solver in [
        (SCENE, "pbf"),
        (SCENE, "wcsph"),
        (SCENE, "flip"),
        (VALIDATION_SCENE, "accurate"),
    ]:
        sim = Simulation(load_scene(scene, particles=3000, solver=solver))
        base = sim.params
        lo, hi = np.asarray(sim.scene.domain_lo), np.asarray(sim.scene.domain_hi)
        ctx = {
            "spacing": sim.spacing,
            "diagonal": float(np.linalg.norm(hi - lo)),
            "periodicLengths": [float(hi[k] - lo[k]) for k in range(3) if sim.scene.periodic[k]],
        }
        for _ in range(60):
            # around the scene's values: each coupled parameter scaled by up to 4x either way
            def near(x: float, spread: float = 4.0) -> float:
                return float(x * spread ** rng.uniform(-1, 1))

            change = {
                "smoothing_length": near(base.smoothing_length, 2.0),
                "particle_mass": near(base.particle_mass),
                "rest_density": near(base.rest_density, 2.0),
                "max_speed": near(base.max_speed, 30.0),
                "gravity": [0.0, float(-rng.uniform(0, 60)), float(rng.uniform(-20, 20))],
                "time_step": min(0.1, near(base.time_step)),
                "cfl_number": float(rng.uniform(0.05, 1.0)),
            }
            if solver == "pbf":
                change |= {
                    "scorr_k": float(rng.uniform(0, 1)),
                    "scorr_dq": float(rng.uniform(0, 0.5)),
                    "scorr_n": int(rng.integers(1, 9)),
                    "pbf_iterations": int(rng.integers(1, 11)),
                }
            change = {
                k: v
                for k, v in change.items()
                if PARAM_SPECS[k].read_by(solver)
                or k in ("rest_density", "particle_mass", "gravity", "max_speed")
            }
            values = base.to_dict() | change
            try:
                sim.set_params(**change)
                server = True
                sim.set_params(**{k: getattr(base, k) for k in change})
            except ParamError as exc:
                server = str(exc)
            checks.append((solver, values, ctx, server))
    verdicts = page.evaluate(
        """async ([checks, specs]) => {
          const { refusal } = await import(new URL('/static/panel.js', location.href).href);
          return checks.map(([solver, values, ctx]) => refusal(values, ctx, specs));
        }""",
        [[[s, v, c] for s, v, c, _ in checks], specs],
    )
    offered = [
        f"{s}: the panel takes {v}, the server refuses: {server}"
        for (s, v, _, server), verdict in zip(checks, verdicts, strict=True)
        if verdict == "" and server is not True
    ]
    assert not offered, "\n".join(offered[:5])
    withheld = sum(
        1
        for (_, _, _, server), verdict in zip(checks, verdicts, strict=True)
        if verdict != "" and server is True
    )
    refused = sum(1 for *_, server in checks if server is not True)
    assert refused > len(checks) // 5, "too few refused combinations to test the checks"
    assert withheld <= len(checks) // 50, f"the panel withholds {withheld} combinations"
