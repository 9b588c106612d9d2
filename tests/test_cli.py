"""Tests of the command line (hybridfluid.cli): runs and their output folders, the listings,
user errors, blow-ups and Ctrl-C.

Most tests call ``main([...])`` in-process; two start real processes (the console script and
``python -m hybridfluid``), since exit codes, signals and the installed entry point can only
be checked from outside. Runs use about 2000 particles and a few hundredths of a second.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

import hybridfluid
from conftest import assert_one_error_line
from hybridfluid import Simulation, load_scene
from hybridfluid.cli import main, parse_overrides
from hybridfluid.io import read_frames
from hybridfluid.params import PARAM_SPECS
from hybridfluid.scenes import builtin_scene_names, resolve

# every test here may start a subprocess or a server: the kernels are compiled first
pytestmark = pytest.mark.usefixtures("warm_kernels")

SMALL = ["--set", "particles=2000"]
# A fixed step far above the acoustic limit: dam_break blows up within a few steps. At 200
# frames per second every step ends on a frame time, so the frames of the good steps before
# the blow-up are written (test_blow_up_* checks that there are some). WCSPH pinned: the
# scene's own solver, PBF, is stable at such steps.
UNSTABLE = [
    *("--set", "solver=wcsph", "--set", "time_stepping=fixed", "--set", "time_step=0.005"),
    *("--fps", "200"),
]


def _cli_command() -> list[str]:
    """The installed console script next to this interpreter (else ``python -m``)."""
    script = shutil.which("hybridfluid", path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", "hybridfluid"]


def _manifest(run_dir: Path) -> dict:
    return json.loads((run_dir / "manifest.json").read_text(encoding="utf-8"))


# --- runs ------------------------------------------------------------------------------------


def test_run_end_to_end_console_script(tmp_path: Path) -> None:
    """The installed script writes a complete, re-loadable run folder and a summary."""
    out = tmp_path / "run"
    cmd = [*_cli_command(), "run", "dam_break", *SMALL, "--seconds", "0.1", "--fps", "20"]
    proc = subprocess.run(
        [*cmd, "--out", str(out)], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr

    manifest = _manifest(out)
    assert manifest["status"] == "complete"
    assert manifest["steps"] > 0
    assert manifest["simulated_seconds"] == pytest.approx(0.1)
    assert manifest["frames"] == 3
    assert manifest["precision"] == "f32" and manifest["backend"] == "numba"
    assert manifest["hybridfluid_version"] == hybridfluid.__version__
    assert manifest["particle_steps_per_second"] > 0
    assert manifest["density_error_max_percent"] >= manifest["density_error_mean_percent"] >= 0
    assert manifest["finished_at"] >= manifest["started_at"]
    assert "particles=2000" in manifest["command_line"]

    # scene.toml reruns the same scene: same particle count
    n = manifest["particles"]
    assert Simulation(load_scene(out / "scene.toml")).n == n
    assert "[derived]" in (out / "scene.toml").read_text(encoding="utf-8")

    frames = read_frames(out)
    assert [f.time for f in frames] == pytest.approx([0.0, 0.05, 0.1], abs=1e-9)
    assert all(f.n == n and np.isfinite(f.x).all() for f in frames)
    assert not np.allclose(frames[0].x, frames[-1].x), "the fluid did not move"

    pvd = ET.parse(out / "vtk" / "run.pvd").getroot()
    files = [d.get("file") for d in pvd.iter("DataSet")]
    assert len(files) == 3 and all((out / "vtk" / f).is_file() for f in files)

    for word in ("particles", "steps", "simulated time", "wall time", "particle-steps/s"):
        assert word in proc.stdout
    assert "density error" in proc.stdout and "%" in proc.stdout
    assert str(out) in proc.stdout


def test_run_final_frame_off_grid_and_no_vtk(tmp_path: Path, capsys) -> None:
    """Frames at k/fps plus one at the end when the end is off the grid; --no-vtk."""
    out = tmp_path / "r"
    argv = ["run", "dam_break", *SMALL, "--seconds", "0.05", "--no-vtk", "-q", "--out", str(out)]
    assert main(argv) == 0
    times = [f.time for f in read_frames(out)]
    assert times == pytest.approx([0.0, 1 / 30, 0.05], abs=1e-9)
    assert not (out / "vtk").exists()
    assert _manifest(out)["vtk"] is False


def test_run_steps(tmp_path: Path, capsys) -> None:
    """--steps N runs exactly N substeps; --fps 0 writes the first and the last frame."""
    out = tmp_path / "r"
    argv = ["run", "dam_break", *SMALL, "--steps", "7", "--fps", "0", "-q", "--out", str(out)]
    assert main(argv) == 0
    manifest = _manifest(out)
    assert manifest["steps"] == 7
    assert manifest["requested"] == {"steps": 7}
    frames = read_frames(out)
    assert len(frames) == 2 and frames[0].time == 0.0
    assert frames[1].time == pytest.approx(manifest["simulated_seconds"]) and frames[1].time > 0
    assert "steps             7" in capsys.readouterr().out


def test_run_without_out_writes_nothing(tmp_path: Path, monkeypatch, capsys) -> None:
    """No --out: only the summary, with a hint about --out; the progress bar on stderr."""
    monkeypatch.chdir(tmp_path)
    assert main(["run", "drop", *SMALL, "--seconds", "0.02", "--precision", "f32"]) == 0
    captured = capsys.readouterr()
    assert "hybridfluid run drop: complete" in captured.out
    assert "--out DIR writes frames" in captured.out
    assert "steps/s" in captured.err  # the progress bar
    assert list(tmp_path.iterdir()) == []


def test_run_same_result_with_and_without_out(tmp_path: Path, capsys) -> None:
    """Writing frames does not change the physics (the frame times are landed on anyway)."""
    argv = ["run", "dam_break", *SMALL, "--seconds", "0.05", "-q"]
    assert main(argv) == 0
    plain = capsys.readouterr().out
    assert main([*argv, "--no-vtk", "--out", str(tmp_path / "r")]) == 0
    written = capsys.readouterr().out

    def numbers(summary: str) -> list[str]:
        keep = ("particles", "steps ", "density error")
        return [line for line in summary.splitlines() if line.strip().startswith(keep)]

    assert numbers(plain) == numbers(written)


def test_existing_run_dir_needs_overwrite(tmp_path: Path, capsys) -> None:
    """A folder holding a run is refused (exit 2, one line); --overwrite replaces it."""
    out = tmp_path / "r"
    first = ["run", "dam_break", *SMALL, "--seconds", "0.05", "--no-vtk", "-q", "--out", str(out)]
    assert main(first) == 0
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    capsys.readouterr()

    assert main(first) == 2
    line = assert_one_error_line(capsys.readouterr().err)
    assert "--overwrite" in line and "already holds a run" in line

    second = ["run", "dam_break", *SMALL, "--steps", "3", "--fps", "0", "-q", "--out", str(out)]
    assert main([*second, "--overwrite"]) == 0
    assert len(read_frames(out)) == 2  # the old 3 frames are gone, not continued
    assert _manifest(out)["steps"] == 3
    assert (out / "notes.txt").read_text(encoding="utf-8") == "mine"  # not ours: kept


def test_blow_up_exits_3_and_keeps_finite_frames(tmp_path: Path, capsys) -> None:
    """A blow-up: exit 3, one error line naming it, manifest 'blew up', good frames kept."""
    out = tmp_path / "r"
    argv = ["run", "dam_break", *SMALL, *UNSTABLE, "--seconds", "0.5", "--no-vtk", "-q"]
    assert main([*argv, "--out", str(out)]) == 3
    captured = capsys.readouterr()
    line = assert_one_error_line(captured.err)
    assert "blew up" in line and "time_step" in line
    assert "hybridfluid run dam_break: blew up" in captured.out  # the summary still comes

    manifest = _manifest(out)
    assert manifest["status"] == "blew up"
    assert "blew up" in manifest["error"]
    assert manifest["blow_up"]["step"] > manifest["steps"] > 0
    assert manifest["simulated_seconds"] < 0.5
    frames = read_frames(out)
    assert len(frames) >= 2, "the run blew up before writing frames: the check is vacuous"
    assert len(frames) == manifest["frames"]
    for f in frames:
        assert all(np.isfinite(a).all() for a in (f.x, f.v, f.rho, f.p))
        assert f.time <= manifest["simulated_seconds"] + 1e-12


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_interrupt_stops_cleanly(tmp_path: Path) -> None:
    """SIGINT during a run: exit 130, manifest 'interrupted', every frame whole."""
    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "hybridfluid", "run", "dam_break", "--set", "particles=5000"]
    cmd += ["--seconds", "30", "--no-vtk", "--out", str(out)]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # SIGINT may be ignored in this process (a background job of a script), and an
        # ignored signal stays ignored in children: give the run the default disposition.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 90
        while len(list((out / "frames").glob("frame_*.npz"))) < 2:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, "no frames after 90 s"
            time.sleep(0.05)
        assert _manifest(out)["status"] == "running"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert "interrupted at t =" in stderr
    assert "hybridfluid run dam_break: interrupted" in stdout

    manifest = _manifest(out)
    assert manifest["status"] == "interrupted"
    assert 0 < manifest["simulated_seconds"] < 30
    frames = read_frames(out)
    assert len(frames) == manifest["frames"] >= 2
    assert [f.index for f in frames] == list(range(len(frames)))
    assert all(np.isfinite(f.x).all() for f in frames)
    assert frames[-1].time <= manifest["simulated_seconds"]
    # no temporary file left behind
    assert not [p for p in (out / "frames").iterdir() if p.name.endswith(".tmp")]


# --- user errors -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["run", "no_such_scene"], ["unknown scene 'no_such_scene'", "dam_break"]),
        (["run", "dam_break", "--set", "visocsity=0.1"], ["'visocsity'", "'viscosity'"]),
        (["run", "dam_break", "--set", "cfl_number=5"], ["cfl_number", "[0.01, 1]"]),
        (["run", "dam_break", "--set", "viscosity=thick"], ["viscosity", "expected a number"]),
        (["run", "dam_break", "--set", "particles=2.5"], ["particles", "whole number"]),
        (["run", "dam_break", "--set", "particles=0"], ["particles", "out of range"]),
        (["run", "dam_break", "--set", "eos=steam"], ["eos", "'tait'"]),
        (["run", "dam_break", "--set", "viscosity"], ["KEY=VALUE"]),
        (["run", "dam_break", "--set", "smoothing_length=1"], ["smoothing_length", "spacing"]),
        (["run", "missing/scene.toml"], ["missing/scene.toml", "not found"]),
        (["run", "dam_break", "--seconds", "-1"], ["--seconds"]),
        (["run", "dam_break", "--steps", "0"], ["--steps"]),
        (["run", "dam_break", "--fps", "-5"], ["--fps"]),
        (["run", "dam_break", "--steps", "3", "--seconds", "1"], ["not allowed"]),
        (["run", "dam_break", "--precision", "f16"], ["f16"]),
        (["run", "dam_break", "--bogus"], ["--bogus"]),
        (["run"], ["SCENE"]),
        (["fly"], ["fly"]),
        ([], ["no command"]),
        (["bench", "--sizes", "1000,lots"], ["--sizes"]),
        (["bench", "--scene", "no_such_scene"], ["unknown scene"]),
    ],
)
def test_user_errors_are_one_line(argv: list[str], needles: list[str], capsys) -> None:
    """Each mistake: exit 2, one 'hybridfluid: error:' line naming the problem."""
    assert main(argv) == 2
    captured = capsys.readouterr()
    line = assert_one_error_line(captured.err)
    for needle in needles:
        assert needle in line
    assert captured.out == ""


def test_bad_scene_file_is_a_user_error(tmp_path: Path, capsys) -> None:
    """A broken scene file: exit 2, the message names the file and the key."""
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nwobble = 3\n', encoding="utf-8")
    assert main(["run", str(bad)]) == 2
    line = assert_one_error_line(capsys.readouterr().err)
    assert "bad.toml" in line and "wobble" in line


def test_out_that_is_a_file_is_a_user_error(tmp_path: Path, capsys) -> None:
    """--out naming a file: exit 2, one line, and nothing is written."""
    target = tmp_path / "file"
    target.write_text("x", encoding="utf-8")
    assert main(["run", "dam_break", *SMALL, "--out", str(target)]) == 2
    assert "not a folder" in assert_one_error_line(capsys.readouterr().err)
    assert target.read_text(encoding="utf-8") == "x"


def test_parse_overrides_types() -> None:
    """--set values come out typed and validated; the last of a repeated key wins."""
    got = parse_overrides(
        [
            "particles=1e4",
            "seed = 7",
            "viscosity=0.2",
            "gravity=0,-1.62,0",
            "clamp_pressure=off",
            "eos=ideal",
            "viscosity=0.3",
        ]
    )
    assert got == {
        "particles": 10000,
        "seed": 7,
        "viscosity": 0.3,
        "gravity": (0.0, -1.62, 0.0),
        "clamp_pressure": False,
        "eos": "ideal",
    }
    assert isinstance(got["particles"], int)


# --- listings -----------------------------------------------------------------------------


def test_scenes_lists_builtins_with_counts(capsys) -> None:
    """Each built-in scene on one line with its actual (resolved) particle count."""
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    names = builtin_scene_names()
    assert {"dam_break", "double_dam_break", "drop", "deck"} <= set(names)
    for name in names:
        scene = load_scene(name)
        n = resolve(scene).positions.shape[0]
        lines = [line for line in out.splitlines() if line.split()[:1] == [name]]
        assert len(lines) == 1, out
        assert f"{n:,} particles" in lines[0]
        assert scene.description in lines[0]


def test_params_markdown_has_every_parameter(capsys) -> None:
    """--markdown prints the reference table with a row per parameter."""
    assert main(["params", "--markdown"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("| name |")
    for name in PARAM_SPECS:
        assert f"| `{name}` |" in out


def test_params_text_has_every_parameter(capsys) -> None:
    """The plain listing names every parameter and scene key, with range and help."""
    assert main(["params"]) == 0
    out = capsys.readouterr().out
    for name, spec in PARAM_SPECS.items():
        assert f"  {name} " in out
        assert spec.range_text() in out
    assert "  particles " in out and "  seed " in out
    assert "derived:" in out


def test_version(capsys) -> None:
    """--version names the package version and the engine's dependencies."""
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"hybridfluid {hybridfluid.__version__}")
    assert "numba" in out and "numpy" in out


def test_help(capsys) -> None:
    """--help of the top level and of run exit 0 and document the commands."""
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("run", "scenes", "params", "bench"):
        assert command in out
    assert main(["run", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--set KEY=VALUE" in out and "exit codes" in out


def test_bench_prints_the_engine_table(capsys) -> None:
    """bench runs the real benchmark (one small size, briefly) with its --set applied."""
    argv = ["bench", "--sizes", "1000", "--seconds", "0.2", "--set", "solver=wcsph"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "solver=wcsph" in captured.err  # the status line names the override
    rows = [line.split() for line in captured.out.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) == 1, captured.out
    assert abs(int(rows[0][0].replace(",", "")) - 1000) < 300  # the particle count


def test_bench_refuses_a_particle_override(capsys) -> None:
    assert main(["bench", "--set", "particles=5000"]) == 2
    assert "--sizes" in capsys.readouterr().err


def test_python_dash_m_version() -> None:
    """``python -m hybridfluid`` is the same command line."""
    proc = subprocess.run(
        [sys.executable, "-m", "hybridfluid", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("hybridfluid ")


def test_non_finite_state_is_a_blow_up(tmp_path: Path, monkeypatch, capsys) -> None:
    """A NaN that the engine's speed check misses (here planted in the density) is refused
    by the frame writer and reported as a blow-up; the frames before it stay."""
    original = Simulation.advance_to

    def poisoned(self, t, **kwargs):
        original(self, t, **kwargs)
        if self.time > 0.02:
            self.state.rho[0] = np.nan

    monkeypatch.setattr(Simulation, "advance_to", poisoned)
    out = tmp_path / "r"
    argv = ["run", "dam_break", *SMALL, "--seconds", "0.1", "--fps", "100", "-q", "--no-vtk"]
    assert main([*argv, "--out", str(out)]) == 3
    line = assert_one_error_line(capsys.readouterr().err)
    assert "blew up" in line and "non-finite" in line
    manifest = _manifest(out)
    assert manifest["status"] == "blew up"
    frames = read_frames(out)
    assert len(frames) == manifest["frames"] == 3  # t = 0, 0.01, 0.02
    assert all(np.isfinite(f.rho).all() for f in frames)


def test_internal_error_shows_traceback_and_marks_manifest(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    """A bug inside the run is not disguised as a user error; the manifest says 'failed'."""

    def broken(self, t, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(Simulation, "advance_to", broken)
    out = tmp_path / "r"
    with pytest.raises(RuntimeError, match="boom"):
        main(["run", "dam_break", *SMALL, "-q", "--no-vtk", "--out", str(out)])
    manifest = _manifest(out)
    assert manifest["status"] == "failed" and "boom" in manifest["error"]


def test_run_says_when_its_first_step_is_slow(monkeypatch, capsys) -> None:
    """A first step that outlasts COMPILE_NOTE_S (on a first run: the kernels compiling)
    gets one line above the progress bar; a run whose first step is quick gets none."""
    import hybridfluid.cli.run as cli_run

    assert main(["run", "dam_break", "--steps", "2", "--set", "particles=1000"]) == 0
    assert "compiling" not in capsys.readouterr().err  # warm kernels, 3 s default
    monkeypatch.setattr(cli_run, "COMPILE_NOTE_S", 0.005)
    assert main(["run", "dam_break", "--steps", "2", "--set", "particles=100000"]) == 0
    assert capsys.readouterr().err.count("compiling the simulation kernels") == 1
