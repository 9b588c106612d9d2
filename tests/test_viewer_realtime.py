"""Real time on the user's machine (issue 15): the viewer's rates when frames are slow, the
kernels' compile progress, fitting the particle count to the machine, and the page's side of
them (the real-time factor said plainly, the fit box).

The runner tests drive a real :class:`~hybridfluid.viewer.runner.SimRunner` on a small dam
break; the page tests use the browser module's server and Chromium fixtures pattern (one
server, one browser for the module).
"""

from __future__ import annotations

import time

import pytest

from hybridfluid.viewer import runner as runner_module
from hybridfluid.viewer.runner import SimRunner

pytestmark = pytest.mark.usefixtures("warm_kernels")

PARTICLES = 1500


def _wait(predicate, what: str, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.01)


def test_a_frame_slower_than_the_window_still_gives_its_true_rate(monkeypatch) -> None:
    """Frames that take longer than the statistics window (a big scene: seconds a frame)
    must not read "0 steps/s, RTF 0.0": the rate is that of the newest frame. The window is
    made shorter than one frame here, as a second is shorter than a big scene's frame."""
    monkeypatch.setattr(runner_module, "STATS_WINDOW_S", 0.002)
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES})
    try:
        runner.start().result(120)
        _wait(lambda: runner.sim.steps > 0, "the first batch")
        steps0, sim0, wall0 = runner.sim.steps, runner.sim.time, time.perf_counter()
        seen = []
        while time.perf_counter() - wall0 < 1.5:
            time.sleep(0.03)  # later than the window after each frame
            seen.append(runner.stats())
        true_rtf = (runner.sim.time - sim0) / (time.perf_counter() - wall0)
        assert runner.sim.steps > steps0 + 3
    finally:
        runner.stop()
    rates = [s["steps_per_s"] for s in seen[3:]]
    rtfs = [s["rtf"] for s in seen[3:]]
    assert min(rates) > 0, f"a status said 0 steps/s while running: {rates}"
    assert min(rtfs) > 0, f"a status said RTF 0 while running: {rtfs}"
    median = sorted(rtfs)[len(rtfs) // 2]
    assert true_rtf / 3 < median < true_rtf * 3, (median, true_rtf)


def test_rates_after_a_pause_do_not_span_it() -> None:
    """A start after a pause measures from the start: the time paused is no part of the
    rate (it read a fraction of the true rate until the window passed)."""
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES})
    try:
        runner.start().result(120)
        _wait(lambda: runner.sim.steps > 2, "the first batches")
        runner.pause().result(30)
        time.sleep(1.5)
        wall0, sim0 = time.perf_counter(), runner.sim.time
        runner.start().result(30)
        _wait(lambda: runner.sim.time > sim0 and runner.stats()["rtf"] > 0, "a rate")
        first = runner.stats()["rtf"]
        true_rtf = (runner.sim.time - sim0) / (time.perf_counter() - wall0)
    finally:
        runner.stop()
    assert first > true_rtf / 3, (first, true_rtf)
