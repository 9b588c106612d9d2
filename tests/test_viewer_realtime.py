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
from test_viewer_browser import wait_until

pytestmark = pytest.mark.usefixtures("warm_kernels")

PARTICLES = 1500


def test_a_frame_slower_than_the_window_still_gives_its_true_rate(monkeypatch) -> None:
    """Frames that take longer than the statistics window (a big scene: seconds a frame)
    must not read "0 steps/s, RTF 0.0": the rate is that of the newest frame. The window is
    made shorter than one frame here, as a second is shorter than a big scene's frame."""
    monkeypatch.setattr(runner_module, "STATS_WINDOW_S", 0.002)
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES})
    try:
        runner.start().result(120)
        wait_until(lambda: runner.sim.steps > 0, "the first batch")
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
        wait_until(lambda: runner.sim.steps > 2, "the first batches")
        runner.pause().result(30)
        time.sleep(1.5)
        wall0, sim0 = time.perf_counter(), runner.sim.time
        runner.start().result(30)
        wait_until(lambda: runner.sim.time > sim0 and runner.stats()["rtf"] > 0, "a rate")
        first = runner.stats()["rtf"]
        true_rtf = (runner.sim.time - sim0) / (time.perf_counter() - wall0)
    finally:
        runner.stop()
    assert first > true_rtf / 3, (first, true_rtf)


def test_fit_measures_predicts_rebuilds_and_verifies(monkeypatch) -> None:
    """The fit's mechanics, made certain by a target no machine reaches: it measures at the
    current count, predicts a lower one (down to the floor), rebuilds the scene with it,
    measures again, keeps the user's live edits, says so in events, and reports honestly
    that the target was not reached."""
    monkeypatch.setattr(runner_module, "FIT_MEASURE_S", 0.4)
    monkeypatch.setattr(runner_module, "FIT_SETTLE_S", 0.1)
    monkeypatch.setattr(runner_module, "FIT_TARGET_RTF", 1e4)
    monkeypatch.setattr(runner_module, "FIT_AIM_RTF", 1e4)
    events: list[dict] = []
    runner = SimRunner("dam_break", overrides={"particles": 3000})
    try:
        import asyncio
        import json

        loop = asyncio.new_event_loop()
        runner.attach(loop, on_event=lambda text: events.append(json.loads(text)))
        runner.start().result(120)
        runner.set_params(viscosity=0.02).result(30)
        result = runner.fit().result(120)
        loop.run_until_complete(asyncio.sleep(0.05))  # deliver the queued events
        loop.close()
        n_now, viscosity = runner.sim.n, runner.sim.params.viscosity
    finally:
        runner.stop()
    assert result["n_from"] >= 2900
    assert result["n_to"] == n_now < result["n_from"]
    assert n_now <= 1.2 * runner_module.FIT_MIN_PARTICLES
    assert result["ok"] is False and "below" in result["message"]
    assert [n for n, _ in result["history"]][0] == result["n_from"]
    assert result["history"][-1][0] == n_now
    assert all(r > 0 for _, r in result["history"])
    assert viscosity == pytest.approx(0.02)  # the live edit survived the rebuild
    phases = [e["phase"] for e in events if e["type"] == "fit"]
    assert phases[0] == "measuring" and "verifying" in phases and phases[-1] == "done"
    assert any(e["type"] == "scene" for e in events)


def test_fit_on_the_real_machine_lands_at_real_time_or_says_so() -> None:
    """With the real target: a count too big for real time is lowered, the new one is
    measured, and the result says what was measured (a loaded machine may miss 1x, but
    then the message says so, and the count went down, not up)."""
    runner = SimRunner("dam_break", overrides={"particles": 20000}, fit_on_start=True)
    try:
        runner.start().result(120)
        fut = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and fut is None:
            fit = runner._fit  # the first-start fit, begun after the warm-up
            if fit is not None:
                fut = fit.future
            time.sleep(0.05)
        assert fut is not None, "no fit began at the start"
        result = fut.result(120)
    finally:
        runner.stop()
    last_n, last_rtf = result["history"][-1]
    assert last_n == result["n_to"]
    assert result["n_to"] <= result["n_from"]  # the first start never raises the count
    if result["rtf_from"] < 1:
        assert result["n_to"] < result["n_from"]
    assert result["ok"] == (last_rtf >= 1)
    assert f"{result['n_to']:,}" in result["message"]


def test_compile_progress_names_each_kernel_as_numba_compiles_it() -> None:
    """A real Numba compile (a fresh kernel, so no cache) in a watched thread is reported
    by name with its time, in order, while one in another thread or one of Numba's own
    helpers is not."""
    import threading

    import numba

    from hybridfluid.viewer.warmup import CompileProgress

    def probe_kernel(a):  # a kernel of "the project": named after its module
        s = 0.0
        for x in a:
            s += x * x
        return s

    probe_kernel.__module__ = "hybridfluid.tests_probe"
    kernel = numba.njit(cache=False)(probe_kernel)
    seen: list[tuple[str, str]] = []
    progress = CompileProgress(lambda kind, name, seconds: seen.append((kind, name)))
    progress.watch()
    progress.install()
    try:
        import numpy as np

        other = threading.Thread(target=lambda: kernel(np.ones(3, dtype=np.int32)))
        other.start()
        other.join()  # another thread's compile: not counted
        assert progress.snapshot()["kernels"] == 0
        assert kernel(np.ones(4)) == 4.0
    finally:
        progress.uninstall()
    assert seen == [("start", "probe_kernel"), ("done", "probe_kernel")]
    snap = progress.snapshot()
    assert snap["kernels"] == 1 and snap["recent"] == ["probe_kernel"] and not snap["active"]
    assert progress.done[0][1] > 0


def test_the_runner_warms_up_before_its_first_step_and_says_when_ready() -> None:
    """The runner's warm-up runs before the first step and ends with a 'ready' compile
    event naming what it compiled (nothing on a warm cache), and the start resolves at
    once (the server prints the URL meanwhile)."""
    import asyncio
    import json

    events: list[dict] = []
    loop = asyncio.new_event_loop()
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES})
    runner.attach(loop, on_event=lambda text: events.append(json.loads(text)))
    try:
        runner.start().result(120)
        wait_until(lambda: runner.sim.steps > 0, "the first batch")
        loop.run_until_complete(asyncio.sleep(0.05))
        status = runner.stats()
    finally:
        runner.stop()
        loop.close()
    ready = [e for e in events if e["type"] == "compile" and e["phase"] == "ready"]
    assert len(ready) == 1 and isinstance(ready[0]["done"], list)
    assert status["compile"]["warming"] is False and status["compile"]["active"] is False


RAY = {"origin": [0.15, 0.79, 0.2], "direction": [0.0, -1.0, 0.0], "velocity": [1.0, 0.0, 0.0]}


def test_a_push_acts_over_the_time_the_mouse_moved_and_waits_while_paused() -> None:
    """A push stands for the mouse's motion over ``duration``: it acts again at every batch
    until that long after it was applied (a slow frame's substeps all get it, not only the
    first); one with no duration acts once. Paused, pushes wait for the next step, and the
    status says how many."""
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES})
    applied: list[int] = []
    real = runner._queue_push

    def counting(*args, **kwargs):
        applied.append(runner.sim.steps)
        return real(*args, **kwargs)

    runner._queue_push = counting  # type: ignore[method-assign]
    try:
        runner.start().result(120)
        wait_until(lambda: runner.sim.steps > 2, "the first batches")
        runner.push(**RAY).result(30)
        time.sleep(0.6)
        assert len(applied) == 1
        applied.clear()
        runner.push(**RAY, duration=0.5).result(30)
        time.sleep(0.9)
        # applied at the start of several batches (each at another step), then no more
        assert len(applied) >= 3, applied
        assert len(set(applied)) == len(applied)
        settled = len(applied)
        time.sleep(0.3)
        assert len(applied) == settled
        runner.pause().result(30)
        assert runner.stats()["pushes_waiting"] == 0
        runner.push(**RAY, duration=0.5).result(30)
        runner.push(**RAY, duration=0.5).result(30)
        assert runner.stats()["pushes_waiting"] == 2
        steps = runner.sim.steps
        runner.step_once().result(60)
        assert runner.stats()["pushes_waiting"] == 0 and runner.sim.steps > steps
    finally:
        runner.stop()


def test_a_broken_set_up_is_warned_about_after_seconds_naming_the_parameter() -> None:
    """``deck`` with a fixed 0.01 s step (its water turned to gas, density error up to
    780 %, with no word): after a couple of seconds out of bounds, a warning names the
    parameter to change; changing it withdraws the warning. Nothing is said at once."""
    import asyncio
    import json

    events: list[dict] = []
    loop = asyncio.new_event_loop()
    runner = SimRunner(
        "deck", overrides={"particles": 3000, "time_stepping": "fixed", "time_step": 0.01}
    )
    runner.attach(loop, on_event=lambda text: events.append(json.loads(text)))
    try:
        runner.start().result(120)
        wait_until(lambda: runner.sim.steps > 0, "the first batch")
        assert runner.stats()["warnings"] == []  # not for the first frames
        warned = wait_until(lambda: runner.stats()["warnings"], "the warning", timeout=90)
        runner.set_params(time_stepping="cfl").result(30)
        time.sleep(0.5)
        after = runner.stats()["warnings"]
        loop.run_until_complete(asyncio.sleep(0.05))
    finally:
        runner.stop()
        loop.close()
    problems = {w["problem"] for w in warned}
    assert "stability" in problems, warned
    message = next(w["message"] for w in warned if w["problem"] == "stability")
    assert "time_stepping" in message and "'cfl'" in message and "0.01" in message
    assert after == []
    sent = [e for e in events if e["type"] == "warning"]
    assert sent[0]["active"] is True and any(e["active"] is False for e in sent)


def test_a_session_through_a_fit_and_held_pushes_replays_bit_for_bit(monkeypatch, tmp_path) -> None:
    """The fit's rebuild (a scene line, then the live edits it keeps) and a push acting
    over its motion's time (a push line at each batch) are logged as the replay repeats
    them: the replay ends on the live run's state, bit for bit."""
    from hybridfluid.replay import replay

    monkeypatch.setattr(runner_module, "FIT_MEASURE_S", 0.4)
    monkeypatch.setattr(runner_module, "FIT_SETTLE_S", 0.1)
    monkeypatch.setattr(runner_module, "FIT_TARGET_RTF", 1e4)
    monkeypatch.setattr(runner_module, "FIT_AIM_RTF", 1e4)
    runner = SimRunner("dam_break", overrides={"particles": 3000}, record_dir=tmp_path)
    try:
        runner.start().result(120)
        path = runner.start_recording().result(30)
        runner.set_params(viscosity=0.02).result(30)
        runner.push(**RAY, duration=0.3).result(30)
        result = runner.fit().result(120)
        runner.push(**RAY, duration=0.3).result(30)
        time.sleep(0.4)
        runner.pause().result(30)
        steps, t, x = runner.sim.steps, runner.sim.time, runner.sim.state.x.copy()
        runner.stop_recording().result(30)
    finally:
        runner.stop()
    assert result["n_to"] < result["n_from"]
    out = replay(path)
    assert out.exact and out.verified is True, out.warnings
    assert (out.sim.steps, out.sim.time, out.sim.n) == (steps, t, result["n_to"])
    assert out.sim.state.x.tobytes() == x.tobytes()


@pytest.mark.parametrize(
    ("module", "given", "seen"),
    [
        ("hybridfluid.viewer", None, "PASSIVE"),
        ("hybridfluid.viewer", "ACTIVE", "ACTIVE"),
        ("hybridfluid", None, "unset"),
    ],
)
def test_the_viewer_lets_waiting_openmp_threads_sleep(module, given, seen):
    # set when the viewer loads, before Numba starts its threads (measured in
    # hybridfluid/viewer/__init__.py: spinning threads halved the speed beside a busy core);
    # a headless run keeps OpenMP's default, and the user's own choice is kept
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    code = f"import os, {module}; print(os.environ.get('OMP_WAIT_POLICY', 'unset'))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == seen
