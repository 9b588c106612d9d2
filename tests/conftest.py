"""Shared helpers for the tests."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid.backends.numba_backend import NumbaBackend
from hybridfluid.state import ParticleState


def brute_pairs(x: np.ndarray, h: float) -> set[tuple[int, int]]:
    """All ordered pairs (i, j), i != j, closer than h: the brute-force twin of the grid."""
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    i, j = np.nonzero(d2 < h * h)
    return {(a, b) for a, b in zip(i.tolist(), j.tolist(), strict=True) if a != b}


def binned_backend(x: np.ndarray, v: np.ndarray, h: float, lo, hi, dtype=np.float64):
    """A backend with particles binned (sorted by cell); returns (backend, state)."""
    state = ParticleState.from_positions(x, dtype=dtype, rest_density=1000.0)
    state.vel[:] = v.T
    b = NumbaBackend(state.n, dtype)
    b.begin(state)
    b.bin(h, np.asarray(lo, float), np.asarray(hi, float))
    return b, state


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def warm_kernels() -> None:
    """Compile (or load from Numba's cache) the kernels of the solvers, a push's too, in
    this process before a test starts a subprocess or a server: on a cold cache that takes
    minutes on 2 cores (measured: 2m05s for PBF, 1m06s more for WCSPH), longer than the
    tests' waits, which are for the command or the page, not the compiler. A subprocess
    then loads them from the cache."""
    for solver in ("pbf", "wcsph", "accurate", "flip"):
        sim = hf.Simulation(hf.load_scene("dam_break", particles=500, solver=solver))
        sim.push([0.15, 0.79, 0.2], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], 0.05)
        sim.step(2)


# A scene file with a box and a sphere obstacle, periodic in z, for the accurate solver (the
# viewer's and the protocol's obstacle tests).
OBSTACLE_SCENE = """
name = "obstacles"
description = "A column past a box and a sphere, periodic in z"
particles = 700

[domain]
lo = [0.0, 0.0, 0.0]
hi = [0.23, 0.115, 0.086]
periodic = ["z"]

[[fluid]]
shape = "box"
lo = [0.0, 0.0, 0.0]
hi = [0.06, 0.08, 0.086]

[[obstacle]]
shape = "box"
lo = [0.126, 0.0, 0.026]
hi = [0.149, 0.034, 0.06]

[[obstacle]]
shape = "sphere"
center = [0.09, 0.02, 0.043]
radius = 0.014

[params]
solver = "accurate"
"""


STATIC_SECRET = "TOP SECRET: outside the static folder"
"""What the viewer's static folder fixture keeps beside the folder (and hidden in it): no
request may ever read it."""


@pytest.fixture
def static_dir(tmp_path: Path) -> Path:
    """A static folder for a viewer's server with a page, a script and a vendored file; a
    secret file beside it and a hidden one in it (STATIC_SECRET)."""
    static = tmp_path / "static"
    (static / "vendor").mkdir(parents=True)
    (static / "index.html").write_text("<!doctype html><title>hf test page</title>")
    (static / "app.js").write_text("export const answer = 42;\n")
    (static / "vendor" / "three.module.js").write_text("export const three = 1;\n")
    (static / ".hidden").write_text(STATIC_SECRET)
    (tmp_path / "secret.txt").write_text(STATIC_SECRET)
    return static


def assert_one_error_line(err: str) -> str:
    """A command's stderr is one ``hybridfluid: error:`` line, no traceback; returns it."""
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert lines[0].startswith("hybridfluid: error: "), lines[0]
    assert "Traceback" not in err
    return lines[0]


# --- the browser of the viewer's tests -----------------------------------------------------------


def browser_unavailable(why: str) -> None:
    """No browser here: a failure on CI (the browser tests must run there), else a skip."""
    message = f"{why}; the viewer's browser tests need it (Debian: apt-get install chromium)"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="module")
def browser() -> Iterator:
    """One headless Chromium for the module (Debian's, not a Playwright download), with the
    render's flags (software WebGL)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        browser_unavailable("Playwright is not installed")
    from hybridfluid.render import CHROMIUM_ARGS

    executable = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(executable).exists():
        browser_unavailable(f"no Chromium at {executable}")
    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=executable, headless=True, args=["--no-sandbox", *CHROMIUM_ARGS]
        )
        try:
            yield b
        finally:
            b.close()
