"""Recording a live session and replaying it headless (hybridfluid.session, hybridfluid.replay).

A real :class:`SimRunner` (its simulation thread, no browser) is driven through a scripted
session: parameter changes before and after Record, a pointer drag while running, pause and
single steps, a changed substep count. Its state is captured at known steps while paused;
the replay at the same particle count must give the same positions and velocities bit for
bit at those steps, and a replay at more particles must push the fluid at the same place and
time. Broken session files must be refused with the line of the problem.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hybridfluid import load_scene
from hybridfluid import replay as replay_module
from hybridfluid.io import read_frames
from hybridfluid.replay import replay
from hybridfluid.session import (
    SESSION_SUFFIX,
    RecordingError,
    SessionError,
    SessionRecorder,
    read_session,
)
from hybridfluid.simulation import Simulation
from hybridfluid.viewer.runner import SimRunner

pytestmark = pytest.mark.usefixtures("warm_kernels")

PARTICLES = 1500
WAIT_S = 60.0


def wait_until(predicate: Callable[[], Any], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


def capture(runner: SimRunner, into: dict[int, tuple[float, np.ndarray, np.ndarray]]) -> int:
    """The paused runner's state (read from this thread: nothing steps while paused)."""
    assert not runner.running
    sim = runner.sim
    into[sim.steps] = (sim.time, sim.state.x.copy(), sim.state.v.copy())
    return sim.steps


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="hybridfluid replay")
    replay_module.add_arguments(parser)
    return replay_module.main(parser.parse_args(argv))


@pytest.fixture(scope="module", params=["wcsph", "pbf"])
def live(request, tmp_path_factory) -> dict[str, Any]:
    """A scripted live session at PARTICLES particles: the file, the states captured. Both
    solvers: WCSPH's first substep of a call starts from the state's own top speed, so
    there a replay that batched the substeps otherwise would not match bit for bit."""
    folder = tmp_path_factory.mktemp("sessions")
    overrides = {"particles": PARTICLES, "solver": request.param}
    runner = SimRunner("dam_break", overrides=overrides, record_dir=folder)
    captures: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}
    try:
        runner.start().result(WAIT_S)
        wait_until(lambda: runner.sim.steps >= 24, "some steps before Record")
        runner.set_params(viscosity=1.5).result(WAIT_S)  # before Record: in the history
        path = Path(runner.start_recording().result(WAIT_S))
        assert runner.recording_info()["active"] is True
        # a pointer drag across the top of the water column while it runs
        for k in range(8):
            runner.push(
                origin=[0.04 + 0.03 * k, 0.79, 0.2], direction=[0.0, -1.0, 0.0], velocity=[2, 0, 1]
            ).result(WAIT_S)
            steps = runner.sim.steps
            wait_until(lambda s=steps: runner.sim.steps > s, "a batch after the push")
        runner.set_params(xsph_c=0.1, substeps=3).result(WAIT_S)
        steps = runner.sim.steps
        wait_until(lambda: runner.sim.steps >= steps + 9, "batches of 3 substeps")
        runner.pause().result(WAIT_S)
        capture(runner, captures)
        runner.step_once().result(WAIT_S)
        capture(runner, captures)
        runner.push(origin=[0.2, 0.79, 0.1], direction=[0.1, -1.0, 0.0], velocity=[-1, 0, 0])
        runner.step_once().result(WAIT_S)
        capture(runner, captures)
        runner.set_params(substeps=5, pointer_strength=1.5).result(WAIT_S)
        runner.start().result(WAIT_S)
        steps = runner.sim.steps
        wait_until(lambda: runner.sim.steps >= steps + 20, "batches of 5 substeps")
        runner.pause().result(WAIT_S)
        last = capture(runner, captures)
        assert runner.stop_recording().result(WAIT_S) == str(path)
        info = runner.recording_info()
        assert info["active"] is False and info["path"] == str(path) and info["lines"] > 20
    finally:
        runner.stop()
    return {"path": path, "captures": captures, "last": last, "n": runner.sim.n}


# --- the file -------------------------------------------------------------------------------


def test_session_file_holds_the_scene_and_every_change_stamped(live) -> None:
    path: Path = live["path"]
    assert path.name.startswith("dam_break-") and path.name.endswith(SESSION_SUFFIX)
    lines = path.read_text().splitlines()
    header = json.loads(lines[0])
    assert header["format"] == "hybridfluid-session" and header["version"] == 1
    assert header["particles"] == live["n"] and header["backend"] == "numba"
    assert header["precision"] == "f32"
    assert "[derived]" in header["scene"] and "particle_mass" in header["scene"]
    session = read_session(path)
    kinds = [r.kind for r in session.records]
    start = kinds.index("record")
    # the history before Record: batches and the viscosity change, from step 0
    assert session.records[0].step == 0
    assert "set_params" in kinds[:start] and "push" not in kinds[:start]
    after = session.records[start:]
    assert [r.kind for r in after].count("push") == 9
    assert [r.fields["action"] for r in after if r.kind == "control"] == [
        "pause",
        "step",
        "step",
        "start",
        "pause",
    ]
    assert kinds[-1] == "record" and session.complete
    # every batch's size is the substeps in force, or fewer where a command (the
    # set_params, the pause) or the wall-time budget ended it early; a push is stamped
    # where it took effect
    sizes = {r.fields["n"] for r in after if r.kind == "batch"}
    assert {4, 3, 5} <= sizes <= {1, 2, 3, 4, 5}
    push = next(r for r in after if r.kind == "push")
    assert push.fields["radius"] > 0 and push.fields["depth"] is None
    assert push.fields["velocity"] == [2.0, 0.0, 1.0]  # x pointer_strength 1
    last_push = [r for r in after if r.kind == "push"][-1]
    assert last_push.fields["velocity"] == [-1.0, 0.0, 0.0]


# --- replay at the same count: bit for bit ----------------------------------------------------


def test_replay_reproduces_the_live_states_bit_for_bit(live) -> None:
    seen: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}

    def on_frame(sim: Simulation, info) -> None:
        if sim.steps in live["captures"]:
            seen[sim.steps] = (sim.time, sim.state.x.copy(), sim.state.v.copy())

    result = replay(live["path"], on_frame=on_frame)
    assert result.exact and result.verified is True, result.warnings
    assert not result.warnings
    assert sorted(seen) == sorted(live["captures"])
    for steps, (t, x, v) in live["captures"].items():
        rt, rx, rv = seen[steps]
        assert rt == t, steps
        assert rx.dtype == x.dtype and rx.tobytes() == x.tobytes(), f"positions at step {steps}"
        assert rv.tobytes() == v.tobytes(), f"velocities at step {steps}"
    assert result.sim.steps == live["last"]


def test_replay_detects_a_departure_from_the_live_run(live, tmp_path: Path) -> None:
    # the same session with one push weakened: the replay must notice at the next batch
    lines = live["path"].read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if '"kind": "push"' in line)
    rec = json.loads(lines[k])
    rec["velocity"] = [1.9, 0.0, 1.0]
    lines[k] = json.dumps(rec)
    edited = tmp_path / "edited.session.jsonl"
    edited.write_text("\n".join(lines) + "\n")
    result = replay(edited)
    assert result.verified is False
    assert len(result.warnings) == 1 and f"line {k + 2}" in result.warnings[0]
    # PBF keeps its step, so the state differs; WCSPH's step follows the speed: the time too
    warning = result.warnings[0]
    assert "positions or velocities differ" in warning or "the batch ended at" in warning


def test_replay_command_writes_a_run_folder(live, tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    assert cli([str(live["path"]), "--out", str(out), "--no-vtk", "--quiet"]) == 0
    frames = read_frames(out)
    session = read_session(live["path"])
    start = next(i for i, r in enumerate(session.records) if r.kind == "record")
    batches = [r for r in session.records[start:] if r.kind == "batch"]
    assert len(frames) == 1 + len(batches)  # the state at Record, then one per batch
    assert [f.time for f in frames[1:]] == [r.fields["end_t"] for r in batches]
    t, x, v = live["captures"][live["last"]]
    assert frames[-1].time == t
    assert frames[-1].x.tobytes() == x.tobytes() and frames[-1].v.tobytes() == v.tobytes()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["verified"] is True
    assert manifest["frames"] == len(frames) and manifest["particles"] == live["n"]
    assert (out / "scene.toml").read_text().startswith("# Hybrid Fluid scene 'dam_break'")
    assert "bit for bit" in capsys.readouterr().out
    # a second replay into the same folder is refused unless --overwrite
    assert cli([str(live["path"]), "--out", str(out), "--quiet"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    # the manifest lists what the replay wrote: --overwrite removes that, not the user's files
    assert manifest["outputs"] == ["manifest.json", "scene.toml", "frames/"]
    notes = out / "scene_notes.toml"
    notes.write_text("# mine\n")
    (out / "frames" / "README.txt").write_text("mine too\n")
    assert cli([str(live["path"]), "--out", str(out), "--no-vtk", "--quiet", "--overwrite"]) == 0
    assert notes.read_text() == "# mine\n" and (out / "frames" / "README.txt").exists()
    assert len(read_frames(out)) == len(frames)


def test_replay_command_exports_after_the_frames(live, tmp_path: Path) -> None:
    pytest.importorskip("hybridfluid.io.export")
    out = tmp_path / "run"
    args = [str(live["path"]), "--out", str(out), "--no-vtk", "--quiet", "--export", "npz"]
    assert cli(args) == 0
    exported = sorted((out / "export" / "npz").glob("frame_*.npz"))
    assert len(exported) == len(read_frames(out)) > 1


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--export", "npz"], "--export needs --out DIR"),
        (["--particles", "0"], "--particles 0: expected"),
        (["--out", "{tmp}/x", "--export", "gif"], "choose from"),
    ],
)
def test_replay_command_refuses_bad_arguments(live, argv, needle, tmp_path, capsys) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert cli([str(live["path"]), "--quiet", *argv]) == 2
    assert needle in capsys.readouterr().err


# --- replay at more particles: same place, same time ------------------------------------------


def test_replay_at_more_particles_pushes_at_the_same_place_and_time(tmp_path: Path) -> None:
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES}, record_dir=tmp_path)
    radius = 0.06
    origin, direction = [0.15, 0.79, 0.2], [0.0, -1.0, 0.0]
    try:
        runner.pause().result(WAIT_S)  # at rest, t = 0
        runner.set_params(pointer_radius=radius, pointer_strength=2.0).result(WAIT_S)
        path = runner.start_recording().result(WAIT_S)
        runner.push(origin=origin, direction=direction, velocity=[1.5, 0.0, 0.0]).result(WAIT_S)
        runner.step_once().result(WAIT_S)
        runner.step_once().result(WAIT_S)
        live_time = runner.sim.time
        runner.stop_recording().result(WAIT_S)
    finally:
        runner.stop()

    frames: list[tuple[float, np.ndarray, np.ndarray]] = []
    result = replay(
        path,
        particles=4 * PARTICLES,
        on_frame=lambda sim, info: frames.append(
            (sim.time, sim.state.x.copy(), sim.state.v.copy())
        ),
    )
    assert not result.exact and result.verified is None
    n = result.sim.n
    assert abs(n - 4 * PARTICLES) < 0.2 * 4 * PARTICLES
    session = read_session(path)
    live_times = [0.0] + [r.fields["end_t"] for r in session.records if r.kind == "batch"]
    assert [f[0] for f in frames] == live_times and frames[-1][0] == live_time
    # after the first batch: the particles under the ray move along x, the rest do not
    _, x, vel = frames[1]
    d = np.hypot(x[:, 0] - origin[0], x[:, 2] - origin[2])  # distance to the (vertical) ray
    near = (d < 0.5 * radius) & (x[:, 1] > 0.5)
    far = d > 3 * radius
    assert near.sum() >= 8 and far.sum() > 1000  # more particles than live under the ray
    assert np.median(vel[near, 0]) > 2.0  # 1.5 m/s x pointer_strength 2
    assert np.max(np.linalg.norm(vel[far], axis=1)) < 0.5
    # before the push acted (frame 0, t = 0) nothing moved
    assert np.all(frames[0][2] == 0)


def test_spacing_tied_parameters_keep_their_ratio_to_the_spacing(tmp_path: Path) -> None:
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES}, record_dir=tmp_path)
    try:
        runner.pause().result(WAIT_S)
        path = runner.start_recording().result(WAIT_S)
        h_live = 2.5 * runner.sim.spacing
        runner.set_params(smoothing_length=h_live).result(WAIT_S)
        runner.step_once().result(WAIT_S)
        runner.stop_recording().result(WAIT_S)
    finally:
        runner.stop()
    result = replay(path, particles=4 * PARTICLES)
    sim = result.sim
    assert sim.params.smoothing_length == pytest.approx(2.5 * sim.spacing, rel=1e-12)
    assert not result.warnings


def test_scene_switch_and_reset_while_recording(tmp_path: Path) -> None:
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES}, record_dir=tmp_path)
    try:
        runner.pause().result(WAIT_S)
        path = runner.start_recording().result(WAIT_S)
        runner.step_once().result(WAIT_S)
        runner.load_scene("drop", particles=800).result(WAIT_S)
        runner.step_once().result(WAIT_S)
        runner.step_once().result(WAIT_S)
        drop = (runner.sim.state.x.copy(), runner.sim.steps)
        runner.reset().result(WAIT_S)
        runner.step_once().result(WAIT_S)
        runner.stop_recording().result(WAIT_S)
    finally:
        runner.stop()
    kept: list[tuple[str, int, np.ndarray]] = []

    def on_frame(sim: Simulation, info) -> None:
        kept.append((sim.scene.name, sim.steps, sim.state.x.copy()))

    result = replay(path, on_frame=on_frame)
    assert result.verified is True
    # Record, batch, scene switch, 2 batches, reset, batch: a frame after each, as live
    assert [(name, steps) for name, steps, _ in kept] == [
        ("dam_break", 0),
        ("dam_break", 4),
        ("drop", 0),
        ("drop", 4),
        ("drop", 8),
        ("drop", 0),
        ("drop", 4),
    ]
    assert kept[4][2].tobytes() == drop[0].tobytes() and kept[4][1] == drop[1]
    assert [s["scene"] for s in result.segments] == ["dam_break", "drop"]
    # the run folder has the scene of each segment; at more particles, both are rebuilt
    out = tmp_path / "run"
    assert cli([str(path), "--out", str(out), "--no-vtk", "--quiet", "--particles", "3000"]) == 0
    assert "dam_break" in (out / "scene.toml").read_text()
    assert "drop" in (out / "scene_1.toml").read_text()
    frames = read_frames(out)
    assert len(frames) == 7 and frames[2].n != frames[1].n
    assert abs(frames[-1].n - 3000) < 600


# --- recording: shutdown, folders, the history's limit -------------------------------------------


def test_stopping_the_runner_finishes_the_recording(tmp_path: Path) -> None:
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES}, record_dir=tmp_path)
    runner.start().result(WAIT_S)
    path = Path(runner.start_recording().result(WAIT_S))
    with pytest.raises(RecordingError, match="already recording to"):
        runner.start_recording().result(WAIT_S)
    wait_until(lambda: runner.sim.steps >= 8, "a few batches")
    assert runner.stop()
    session = read_session(path)  # whole: it ends with its record stop line
    assert session.complete and session.records[-1].kind == "record"


def test_recording_errors_are_clear(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    runner = SimRunner("dam_break", overrides={"particles": PARTICLES}, record_dir=blocker / "s")
    try:
        with pytest.raises(RecordingError, match="cannot create the session folder"):
            runner.start_recording().result(WAIT_S)
        with pytest.raises(RecordingError, match="not recording"):
            runner.stop_recording().result(WAIT_S)
        runner.step_once().result(WAIT_S)  # the simulation goes on
        assert runner.sim.steps > 0
    finally:
        runner.stop()


def test_a_history_over_its_limit_asks_for_a_reset(tmp_path: Path) -> None:
    sim = Simulation(load_scene("dam_break", particles=PARTICLES))
    recorder = SessionRecorder(tmp_path, history_limit=2000)
    recorder.new_run(sim)
    for _ in range(40):
        recorder.log("control", sim, action="pause")
    with pytest.raises(RecordingError, match="press Reset"):
        recorder.start(sim)
    recorder.new_run(sim)  # a reset: the run starts again, its history is empty
    path = recorder.start(sim)
    recorder.stop(sim)
    assert read_session(path).complete
    recorder.close(sim)


# --- broken session files -------------------------------------------------------------------------


def _edit_line(kind: str, change: Callable[[dict], None]) -> Callable[[list[str]], int]:
    """An edit of the first line of ``kind``; returns its line number (1-based)."""

    def edit(lines: list[str]) -> int:
        k = next(i for i, line in enumerate(lines) if f'"kind": "{kind}"' in line)
        rec = json.loads(lines[k])
        change(rec)
        lines[k] = json.dumps(rec)
        return k + 1

    return edit


def _garble(lines: list[str]) -> int:
    lines[4] = lines[4][: len(lines[4]) // 2]
    return 5


def _second_header(lines: list[str]) -> int:
    lines.insert(3, lines[0])
    return 4


def _first_line_not_header(lines: list[str]) -> int:
    del lines[0]
    return 1


def _line_after_stop(lines: list[str]) -> int:
    lines.append(lines[-2])
    return len(lines)


BROKEN = {
    "garbled JSON": (_garble, "not valid JSON"),
    "no header": (_first_line_not_header, "expected the header"),
    "second header": (_second_header, "a second header"),
    "newer version": (
        _edit_line("header", lambda r: r.update(version=99)),
        "written by a newer hybridfluid",
    ),
    "bad scene": (
        _edit_line("header", lambda r: r.update(scene=r["scene"].replace("[domain]", "[dom]"))),
        "header: scene:",
    ),
    "scene nested too deeply": (
        _edit_line("header", lambda r: r.update(scene="a = " + "[" * 5000)),
        "header: scene: not valid TOML: nested too deeply",
    ),
    "unknown kind": (_edit_line("batch", lambda r: r.update(kind="teleport")), "unknown kind"),
    "bad radius": (
        _edit_line("push", lambda r: r.update(radius=-1)),
        "push: radius = -1: expected a number > 0",
    ),
    "missing field": (_edit_line("push", lambda r: r.pop("origin")), "push: origin is missing"),
    "unknown field": (
        _edit_line("batch", lambda r: r.update(colour="red")),
        "batch: unknown field(s) colour",
    ),
    "bad parameter": (
        _edit_line("set_params", lambda r: r.update(params={"viscosity": "thick"})),
        "set_params: params:",
    ),
    "stamp out of order": (
        _edit_line("set_params", lambda r: r.update(step=r["step"] + 1)),
        "does not follow the lines before it",
    ),
    "line after stop": (_line_after_stop, "a line after 'record stop'"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_broken_session_is_refused_with_its_line(live, case, tmp_path: Path, capsys) -> None:
    edit, needle = BROKEN[case]
    lines = live["path"].read_text().splitlines()
    number = edit(lines)
    bad = tmp_path / "bad.session.jsonl"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError) as info:
        read_session(bad)
    message = str(info.value)
    assert f"line {number}:" in message and needle in message, message
    # the command says the same, in one line, exit code 2
    assert cli([str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"line {number}:" in err and err.count("\n") == 1


def test_cut_off_session_needs_partial_and_replays_its_whole_lines(live, tmp_path: Path) -> None:
    text = live["path"].read_text()
    lines = text.splitlines()
    cut = tmp_path / "cut.session.jsonl"
    cut.write_text(text[: len(text) - len(lines[-1]) // 2 - 1])  # inside the stop line
    with pytest.raises(SessionError, match=f"line {len(lines)}: the line is cut off"):
        read_session(cut)
    session = read_session(cut, partial=True)
    assert not session.complete and len(session.records) == len(lines) - 2
    # without the stop line at all: also refused, also replayable with partial
    no_stop = tmp_path / "no_stop.session.jsonl"
    no_stop.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(SessionError, match="without its 'record stop' line"):
        read_session(no_stop)
    seen: list[int] = []
    result = replay(read_session(no_stop, partial=True), on_frame=lambda s, i: seen.append(s.steps))
    assert result.verified is True and seen[-1] == live["last"]


@pytest.mark.parametrize("content", [b"", b"\xff\xfe\n", b"[1, 2]\n"])
def test_not_a_session_is_refused_at_line_one(content, tmp_path: Path) -> None:
    bad = tmp_path / "x.session.jsonl"
    bad.write_bytes(content)
    with pytest.raises(SessionError, match="line 1:"):
        read_session(bad)


def test_missing_session_file_is_a_clear_error(tmp_path: Path, capsys) -> None:
    assert cli([str(tmp_path / "nope.session.jsonl")]) == 2
    assert "not found" in capsys.readouterr().err
