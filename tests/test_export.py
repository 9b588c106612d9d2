"""Tests of the exports (hybridfluid.io.export, ``hybridfluid export``, ``run --export``),
the checkpoints and ``run --resume``.

Exports are read back with independent readers: plyfile for PLY, VTK's own XML reader for
.vtu, NumPy's text reader for CSV. The resume test kills a real run with SIGKILL after its
first checkpoint and checks the resumed run's frames bit for bit against an uninterrupted
run's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid.cli import main
from hybridfluid.io import read_frames
from hybridfluid.io.checkpoint import checkpoint_path, read_checkpoint, write_checkpoint
from hybridfluid.io.export import FIELDS, export_run

pytestmark = pytest.mark.usefixtures("warm_kernels")

SMALL = ["--set", "particles=1500"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A finished small dam-break run: 6 frames."""
    out = tmp_path_factory.mktemp("export") / "run"
    assert (
        main(
            ["run", "dam_break", *SMALL, "--seconds", "0.1", "--fps", "50", "-q"]
            + ["--out", str(out), "--no-vtk"]
        )
        == 0
    )
    return out


def _copy_run(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("export"))
    return dst


def _speed(v: np.ndarray) -> np.ndarray:
    return np.sqrt((v.astype(np.float64) ** 2).sum(axis=1))


# --- the formats, read back independently ------------------------------------------------------


def test_ply_holds_positions_and_fields(run_dir: Path) -> None:
    import plyfile

    result = export_run(run_dir, "ply")
    frames = read_frames(run_dir)
    assert result.written == len(frames) == 6
    f = frames[-1]
    ply = plyfile.PlyData.read(run_dir / "export" / "ply" / "frame_000005.ply")
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    assert names == ["x", "y", "z", "vx", "vy", "vz", "speed", "density", "pressure"]
    assert not ply.text  # binary, as Blender and Houdini read fastest
    for k, axis in enumerate("xyz"):
        np.testing.assert_array_equal(vertex[axis], f.x[:, k])
        np.testing.assert_array_equal(vertex["v" + axis], f.v[:, k])
    np.testing.assert_array_equal(vertex["density"], f.rho)
    np.testing.assert_array_equal(vertex["pressure"], f.p)
    np.testing.assert_allclose(vertex["speed"], _speed(f.v), rtol=1e-6)


def test_vtu_opens_in_vtk_with_the_chosen_fields(run_dir: Path) -> None:
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    export_run(run_dir, "vtk", fields="speed,pressure")
    out = run_dir / "export" / "vtk"
    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(out / "frame_000003.vtu"))
    reader.Update()
    grid = reader.GetOutput()
    f = read_frames(run_dir)[3]
    assert grid.GetNumberOfPoints() == f.n
    data = grid.GetPointData()
    names = sorted(data.GetArrayName(i) for i in range(data.GetNumberOfArrays()))
    assert names == ["pressure", "speed"]
    np.testing.assert_array_equal(vtk_to_numpy(grid.GetPoints().GetData()), f.x)
    np.testing.assert_array_equal(vtk_to_numpy(data.GetArray("pressure")), f.p)
    # the collection lists every frame with its time
    pvd = (out / "run.pvd").read_text(encoding="utf-8")
    times = [float(t) for t in __import__("re").findall(r'timestep="([^"]+)"', pvd)]
    assert times == [fr.time for fr in read_frames(run_dir)]


def test_csv_round_trips_float32(run_dir: Path) -> None:
    export_run(run_dir, "csv", fields=["density"])
    path = run_dir / "export" / "csv" / "frame_000002.csv"
    lines = path.read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("# time = ")
    assert lines[1] == "x,y,z,density"
    table = np.loadtxt(path, delimiter=",", skiprows=2, dtype=np.float64)
    f = read_frames(run_dir)[2]
    assert table.shape == (f.n, 4)
    # %.9g is exact for float32: back to float32 gives the same bits
    np.testing.assert_array_equal(table[:, :3].astype(np.float32), f.x)
    np.testing.assert_array_equal(table[:, 3].astype(np.float32), f.rho)


def test_npz_export(run_dir: Path) -> None:
    export_run(run_dir, "npz", fields="velocity")
    with np.load(run_dir / "export" / "npz" / "frame_000001.npz") as data:
        assert sorted(data.files) == ["time", "velocity", "x"]
        f = read_frames(run_dir)[1]
        np.testing.assert_array_equal(data["velocity"], f.v)
        assert float(data["time"]) == f.time


# --- skipping, re-exporting, interruption -------------------------------------------------------


def test_rerun_skips_done_frames_and_other_fields_redo_them(run_dir: Path, tmp_path) -> None:
    run = _copy_run(run_dir, tmp_path / "run")
    first = export_run(run, "ply", fields="speed")
    assert (first.written, first.skipped) == (6, 0)
    stamp = (run / "export" / "ply" / "frame_000004.ply").stat().st_mtime_ns
    again = export_run(run, "ply", fields="speed")
    assert (again.written, again.skipped) == (0, 6)
    assert (run / "export" / "ply" / "frame_000004.ply").stat().st_mtime_ns == stamp
    other = export_run(run, "ply", fields="density")
    assert (other.written, other.skipped) == (6, 0)


def test_interrupted_export_leaves_whole_files_and_a_rerun_finishes(run_dir: Path, tmp_path):
    import plyfile

    run = _copy_run(run_dir, tmp_path / "run")
    export_run(run, "ply", fields=FIELDS)  # sets the folder up for these fields
    out = run / "export" / "ply"
    for path in out.glob("frame_00000[3-5].ply"):
        path.unlink()
    # frame 4's file cannot be written (a folder in its place): the export stops there
    (out / "frame_000004.ply").mkdir()
    with pytest.raises(OSError):
        export_run(run, "ply")
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert (out / "frame_000003.ply").is_file()
    plyfile.PlyData.read(out / "frame_000003.ply")  # whole
    (out / "frame_000004.ply").rmdir()
    done = export_run(run, "ply")
    assert (done.written, done.skipped) == (2, 4)


def test_export_command_errors_name_the_option(run_dir: Path, tmp_path, capsys) -> None:
    assert main(["export", str(run_dir), "--format", "obj"]) == 2
    assert "unknown export format 'obj'" in capsys.readouterr().err
    assert main(["export", str(run_dir), "--format", "ply", "--fields", "colour"]) == 2
    err = capsys.readouterr().err
    assert "colour" in err and "velocity, speed, density, pressure" in err
    assert main(["export", str(tmp_path), "--format", "ply"]) == 2
    assert "no frames folder" in capsys.readouterr().err
    assert main(["export", str(run_dir)]) == 2
    assert "--format is required" in capsys.readouterr().err


def test_export_command(run_dir: Path, tmp_path, capsys) -> None:
    run = _copy_run(run_dir, tmp_path / "run")
    assert main(["export", str(run), "--format", "csv,npz", "-q"]) == 0
    out = capsys.readouterr().out
    assert "csv: 6 frame(s) written, 0 already done" in out
    assert "npz: 6 frame(s) written" in out
    assert len(list((run / "export" / "csv").glob("frame_*.csv"))) == 6


def test_run_exports_each_frame_as_it_goes(tmp_path: Path) -> None:
    import plyfile

    out = tmp_path / "run"
    argv = ["run", "dam_break", *SMALL, "--seconds", "0.06", "--fps", "50", "-q"]
    assert main([*argv, "--out", str(out), "--export", "ply", "--fields", "pressure"]) == 0
    frames = read_frames(out)
    plys = sorted((out / "export" / "ply").glob("frame_*.ply"))
    assert len(plys) == len(frames) == 4
    vertex = plyfile.PlyData.read(plys[-1])["vertex"]
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "pressure"]
    np.testing.assert_array_equal(vertex["pressure"], frames[-1].p)
    # exported on the fly = exported afterwards: a later export finds nothing to do
    again = export_run(out, "ply", fields="pressure")
    assert again.written == 0


def test_run_export_needs_out(capsys) -> None:
    assert main(["run", "dam_break", *SMALL, "--export", "ply"]) == 2
    assert "--export writes into the run folder" in capsys.readouterr().err


# --- checkpoints and resume ---------------------------------------------------------------------


def test_checkpoint_restore_continues_bit_for_bit_with_a_live_change(tmp_path: Path) -> None:
    scene = hf.load_scene("dam_break", particles=1500)
    a = hf.Simulation(scene)
    a.advance_to(0.2)
    a.set_params(xsph_c=0.12, gravity=(0.0, -9.81, 1.0))
    a.advance_to(0.3)
    ckpt = a.checkpoint()
    assert ckpt["params"] == {"xsph_c": 0.12, "gravity": (0.0, -9.81, 1.0)}
    write_checkpoint(tmp_path, ckpt, frames=0, next_frame=0)  # through the file
    b = hf.Simulation(scene)
    b.restore(read_checkpoint(tmp_path))
    for sim in (a, b):
        # batches that end off frame times: the sort order does not depend on them
        sim.advance_to(0.33, max_steps=3)
        sim.advance_to(0.4)
    np.testing.assert_array_equal(a.state.pos, b.state.pos)
    np.testing.assert_array_equal(a.state.vel, b.state.vel)
    assert (a.time, a.steps) == (b.time, b.steps)
    assert b.params.xsph_c == 0.12


def test_restore_refuses_another_particle_count() -> None:
    a = hf.Simulation(hf.load_scene("dam_break", particles=1500))
    b = hf.Simulation(hf.load_scene("dam_break", particles=1000))
    with pytest.raises(ValueError, match="not the same scene"):
        b.restore(a.checkpoint())


def _cli() -> list[str]:
    return [sys.executable, "-m", "hybridfluid"]


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_resume_after_a_kill_gives_the_uninterrupted_frames(tmp_path: Path) -> None:
    # Every run in its own process, each loading the kernels from Numba's cache (written by
    # warm_kernels): the process that compiles a kernel runs it from the JIT's own code,
    # and its density output can differ in the last bit from the cached code's (measured:
    # x and v equal, rho differing by 1 ulp in 68 of 1,496 particles after one step).
    argv = ["run", "dam_break", *SMALL, "--seconds", "1.5", "--fps", "20", "-q"]
    whole = tmp_path / "whole"
    subprocess.run([*_cli(), *argv, "--out", str(whole)], check=True, timeout=300)

    cut = tmp_path / "cut"
    cmd = [*_cli(), *argv, "--out", str(cut), "--checkpoint-every", "0.3", "--export", "ply"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        # killed once a checkpoint exists and frames after it were written
        while time.monotonic() < deadline and proc.poll() is None:
            if checkpoint_path(cut).exists() and (cut / "frames" / "frame_000013.npz").exists():
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the run ended before it could be killed: make it longer"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    manifest = json.loads((cut / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["status"] == "running"  # as a crash leaves it
    n_before = len(read_frames(cut))
    assert n_before < 31

    subprocess.run([*_cli(), "run", "--resume", str(cut), "-q"], check=True, timeout=300)
    a, b = read_frames(whole), read_frames(cut)
    assert len(a) == len(b) == 31
    for fa, fb in zip(a, b, strict=True):
        assert fa.time == fb.time
        for name in ("x", "v", "rho", "p"):
            np.testing.assert_array_equal(
                getattr(fa, name), getattr(fb, name), err_msg=f"{name} of frame {fa.index}"
            )
    manifest = json.loads((cut / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["status"] == "complete" and manifest["frames"] == 31
    assert manifest["resumed"][0]["from_time"] >= 0.3
    assert len(list((cut / "export" / "ply").glob("frame_*.ply"))) == 31
    assert len(list((cut / "vtk").glob("frame_*.vtu"))) == 31


def test_resume_refusals(run_dir: Path, tmp_path: Path, capsys) -> None:
    assert main(["run", "--resume", str(run_dir)]) == 2
    assert "that run is complete" in capsys.readouterr().err
    assert main(["run", "--resume", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["run", "--resume", str(run_dir), "--set", "particles=10"]) == 2
    assert "drop --set" in capsys.readouterr().err
    unfinished = _copy_run(run_dir, tmp_path / "unfinished")
    manifest = json.loads((unfinished / "manifest.json").read_text(encoding="utf-8"))
    manifest["status"] = "interrupted"
    (unfinished / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    assert main(["run", "--resume", str(unfinished)]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["run"]) == 2
    assert "no SCENE given" in capsys.readouterr().err
    assert main(["run", "dam_break", "--checkpoint-every", "0"]) == 2
    assert "--checkpoint-every 0" in capsys.readouterr().err


# --- surface meshes ---------------------------------------------------------------------------


def test_export_surface_writes_a_mesh_per_frame_and_skips_done(run_dir, tmp_path, capsys):
    import meshio

    run = _copy_run(run_dir, tmp_path / "run")
    argv = ["export", str(run), "--surface", "--surface-cube-size", "0.75", "-q"]
    assert main(argv) == 0
    assert "surface: 6 frame(s) written, 0 already done" in capsys.readouterr().out
    meshes = sorted((run / "surface").glob("frame_*.ply"))
    assert len(meshes) == 6
    mesh = meshio.read(meshes[-1])
    f = read_frames(run)[-1]
    tri = mesh.cells_dict["triangle"]
    assert len(tri) > 100
    # the mesh wraps the particles: its box is theirs, give or take a particle
    spacing = float(np.diff(np.unique(read_frames(run)[0].x[:, 0]))[0])
    np.testing.assert_allclose(mesh.points.min(axis=0), f.x.min(axis=0), atol=1.5 * spacing)
    np.testing.assert_allclose(mesh.points.max(axis=0), f.x.max(axis=0), atol=1.5 * spacing)
    assert main(argv) == 0
    assert "surface: 0 frame(s) written, 6 already done" in capsys.readouterr().out
    assert main([*argv, "--surface-threshold", "0.7"]) == 0
    assert "surface: 6 frame(s) written" in capsys.readouterr().out
    assert main([*argv, "--surface-threshold", "2"]) == 2
    assert "iso_surface_threshold" in capsys.readouterr().err
