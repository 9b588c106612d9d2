"""Tests of the run output store (hybridfluid.io): frames, VTK export, atomic writes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

import hybridfluid.io
from hybridfluid.io import (
    FrameWriter,
    atomic_path,
    read_frame,
    read_frames,
    write_atomic,
    write_json,
    write_text,
)

# every test here may start a subprocess or a server: the kernels are compiled first
pytestmark = pytest.mark.usefixtures("warm_kernels")

FIELDS = ("x", "v", "rho", "p")


def random_frame(n: int, dtype: type, seed: int) -> dict[str, np.ndarray]:
    """Particle arrays with values that differ between fields, frames and particles."""
    rng = np.random.default_rng(seed)
    return {
        "x": rng.uniform(-1.0, 2.0, size=(n, 3)).astype(dtype),
        "v": rng.normal(0.0, 3.0, size=(n, 3)).astype(dtype),
        "rho": rng.uniform(990.0, 1010.0, size=n).astype(dtype),
        "p": rng.normal(0.0, 1.0e4, size=n).astype(dtype),
    }


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> content)."""
    return {
        str(path.relative_to(folder)): path.read_bytes()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def parse_pvd(path: Path) -> list[tuple[float, str]]:
    """The (time, file) entries of a ParaView collection, parsed independently of the writer."""
    root = ET.parse(path).getroot()
    assert root.tag == "VTKFile"
    assert root.get("type") == "Collection"
    collection = root.find("Collection")
    assert collection is not None
    return [(float(ds.get("timestep")), ds.get("file")) for ds in collection.findall("DataSet")]


def subprocess_env() -> dict[str, str]:
    """Environment in which a child Python imports this checkout's hybridfluid."""
    src = Path(hybridfluid.io.__file__).resolve().parents[2]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(src), *filter(None, [env.get("PYTHONPATH")])])
    return env


# --- round trip ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_round_trip(tmp_path: Path, dtype: type) -> None:
    times = [0.0, 0.0125, 0.1 + 0.2]  # 0.1 + 0.2 is not 0.3: times must be stored exactly
    written = [random_frame(50, dtype, seed) for seed in range(3)]
    with FrameWriter(tmp_path) as writer:
        indices = [writer.write(t, **arrays) for t, arrays in zip(times, written, strict=True)]
    assert indices == [0, 1, 2]
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [
        "frame_000000.npz",
        "frame_000001.npz",
        "frame_000002.npz",
    ]

    frames = read_frames(tmp_path)
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.time for f in frames] == times
    for frame, arrays in zip(frames, written, strict=True):
        assert frame.n == 50
        for name in FIELDS:
            got = getattr(frame, name)
            assert got.dtype == np.dtype(dtype), name
            np.testing.assert_array_equal(got, arrays[name], err_msg=name)

    single = read_frame(tmp_path / "frames" / "frame_000001.npz")
    assert single.index == 1
    assert single.time == times[1]
    np.testing.assert_array_equal(single.p, written[1]["p"])


def test_npz_keys_and_each_field_own_dtype(tmp_path: Path) -> None:
    arrays = random_frame(7, np.float64, 0)
    arrays["rho"] = arrays["rho"].astype(np.float32)
    with FrameWriter(tmp_path, vtk=False) as writer:
        writer.write(1.5, **arrays)
    with np.load(tmp_path / "frames" / "frame_000000.npz") as data:
        assert sorted(data.files) == sorted(["time", *FIELDS])
        assert float(data["time"]) == 1.5
        assert data["rho"].dtype == np.float32
        assert data["x"].dtype == np.float64
    assert not (tmp_path / "vtk").exists()


def test_read_frames_without_frames_folder(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_run"
    with pytest.raises(FileNotFoundError, match="no_such_run"):
        read_frames(missing)
    (tmp_path / "empty_run" / "frames").mkdir(parents=True)
    assert read_frames(tmp_path / "empty_run") == []


def test_read_frame_rejects_other_names(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not a frame file"):
        read_frame(tmp_path / "something.npz")


# --- refusing non-finite data ---------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("frames_before", [0, 2])
def test_non_finite_refused(tmp_path: Path, field: str, bad: float, frames_before: int) -> None:
    writer = FrameWriter(tmp_path)
    for i in range(frames_before):
        writer.write(0.1 * i, **random_frame(20, np.float64, i))
    before = snapshot(tmp_path)

    arrays = random_frame(20, np.float64, 99)
    arrays[field][13, ...] = bad
    with pytest.raises(ValueError, match=rf"{field} has non-finite values.*particle 13"):
        writer.write(0.5, **arrays)

    # No frame, no .vtu, no temporary file, and the collection byte-for-byte unchanged.
    assert snapshot(tmp_path) == before
    # The refused frame did not use up its number.
    assert writer.write(0.5, **random_frame(20, np.float64, 100)) == frames_before
    assert [f.index for f in read_frames(tmp_path)] == list(range(frames_before + 1))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_time_refused(tmp_path: Path, bad: float) -> None:
    writer = FrameWriter(tmp_path)
    writer.write(0.0, **random_frame(5, np.float32, 0))
    before = snapshot(tmp_path)
    with pytest.raises(ValueError, match="time"):
        writer.write(bad, **random_frame(5, np.float32, 1))
    assert snapshot(tmp_path) == before


def test_bad_shapes_and_dtypes_refused(tmp_path: Path) -> None:
    writer = FrameWriter(tmp_path, vtk=False)
    good = random_frame(10, np.float64, 0)
    with pytest.raises(ValueError, match=r"v has 9 particles"):
        writer.write(0.0, **{**good, "v": good["v"][:9]})
    with pytest.raises(ValueError, match=r"x must have shape \(N, 3\)"):
        writer.write(0.0, **{**good, "x": good["x"][:, :2]})
    with pytest.raises(ValueError, match=r"rho must have shape \(N,\)"):
        writer.write(0.0, **{**good, "rho": good["rho"][:, None]})
    with pytest.raises(TypeError, match="p must be float32 or float64"):
        writer.write(0.0, **{**good, "p": np.zeros(10, dtype=np.int64)})
    assert snapshot(tmp_path) == {}
    writer.close()
    with pytest.raises(RuntimeError, match="closed"):
        writer.write(0.0, **good)


# --- crashes --------------------------------------------------------------------------------


def test_leftover_tmp_files_ignored(tmp_path: Path) -> None:
    written = [random_frame(10, np.float32, seed) for seed in range(2)]
    with FrameWriter(tmp_path) as writer:
        for i, arrays in enumerate(written):
            writer.write(float(i), **arrays)
    # What a writer killed mid-write leaves: a half-written temporary file of the next frame
    # (here a truncated copy of a real frame file) and one that is still empty.
    frames_dir = tmp_path / "frames"
    whole = (frames_dir / "frame_000001.npz").read_bytes()
    (frames_dir / ".frame_000002.npz.0badf00d.tmp").write_bytes(whole[: len(whole) // 2])
    (frames_dir / ".frame_000002.npz.12345678.tmp").write_bytes(b"")
    (tmp_path / "vtk" / ".frame_000002.vtu.0badf00d.tmp").write_bytes(b"<VTKFile")

    frames = read_frames(tmp_path)
    assert [f.index for f in frames] == [0, 1]
    np.testing.assert_array_equal(frames[1].x, written[1]["x"])

    # A writer reopened on the folder clears the leftovers and carries on at frame 2.
    with FrameWriter(tmp_path) as writer:
        assert writer.next_index == 2
        assert not [p for p in tmp_path.rglob("*.tmp")]
        assert writer.write(2.0, **random_frame(10, np.float32, 2)) == 2


KILL_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from hybridfluid.io import FrameWriter

    n = int(sys.argv[2])
    writer = FrameWriter(sys.argv[1])
    i = 0
    while True:
        # Values that follow from the frame number alone, so the parent can check them.
        x = np.arange(3 * n, dtype=np.float64).reshape(n, 3) + i
        rho = np.full(n, 1000.0 + i, dtype=np.float32)
        writer.write(0.25 * i, x, -x, rho, rho - 1000.0)
        print(i, flush=True)
        i += 1
    """
)


def expected_killed_frame(index: int, n: int) -> dict[str, np.ndarray]:
    """The arrays KILL_SCRIPT writes as frame ``index``."""
    x = np.arange(3 * n, dtype=np.float64).reshape(n, 3) + index
    rho = np.full(n, 1000.0 + index, dtype=np.float32)
    return {"x": x, "v": -x, "rho": rho, "p": rho - 1000.0}


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL (POSIX)")
@pytest.mark.parametrize("delay", [0.0, 0.004, 0.013])
def test_killed_writer_leaves_whole_files(tmp_path: Path, delay: float) -> None:
    meshio = pytest.importorskip("meshio")
    n = 20_000  # large enough that a kill often lands in the middle of a write
    run_dir = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(run_dir), str(n)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=subprocess_env(),
    )
    # A child that hangs without printing must not hang the test suite.
    watchdog = threading.Timer(60.0, proc.kill)
    watchdog.start()
    try:
        reported = []
        while len(reported) < 4:
            line = proc.stdout.readline()
            if not line:
                pytest.fail(f"writer subprocess ended early: {proc.stderr.read()}")
            reported.append(int(line))
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        watchdog.cancel()
        proc.kill()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL

    # Every finished frame reads back whole, numbered without gaps.
    frames = read_frames(run_dir)
    count = len(frames)
    assert count >= 4
    assert [f.index for f in frames] == list(range(count))
    for frame in frames:
        assert frame.time == 0.25 * frame.index
        for name, want in expected_killed_frame(frame.index, n).items():
            np.testing.assert_array_equal(getattr(frame, name), want, err_msg=name)

    # Every .vtu under its final name is whole; at most one (the frame being written when the
    # kill came) is past the last finished frame.
    vtk_dir = run_dir / "vtk"
    vtu_names = sorted(p.name for p in vtk_dir.glob("frame_*.vtu"))
    assert vtu_names[:count] == [f"frame_{i:06d}.vtu" for i in range(count)]
    assert len(vtu_names) in (count, count + 1)
    for name in vtu_names:
        mesh = meshio.read(vtk_dir / name)
        assert mesh.points.shape == (n, 3), name
        index = int(name[len("frame_") : -len(".vtu")])
        np.testing.assert_array_equal(mesh.point_data["density"], 1000.0 + index)

    # The collection parses and lists existing .vtu files only, with the right times; at most
    # the last finished frame may be missing from it (killed before its update).
    entries = parse_pvd(vtk_dir / "run.pvd")
    assert len(entries) in (count - 1, count)
    for i, (t, file) in enumerate(entries):
        assert file == f"frame_{i:06d}.vtu"
        assert (vtk_dir / file).is_file()
        assert t == 0.25 * i

    # Resuming continues after the last finished frame and repairs the collection.
    with FrameWriter(run_dir) as writer:
        assert writer.next_index == count
        assert writer.write(99.0, **expected_killed_frame(count, n)) == count
    entries = parse_pvd(vtk_dir / "run.pvd")
    assert [file for _, file in entries] == [f"frame_{i:06d}.vtu" for i in range(count + 1)]
    assert [t for t, _ in entries] == [0.25 * i for i in range(count)] + [99.0]
    assert not list(run_dir.rglob("*.tmp"))


# --- VTK output -----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_vtu_read_by_vtk(tmp_path: Path, dtype: type) -> None:
    vtk = pytest.importorskip("vtk")
    numpy_support = pytest.importorskip("vtkmodules.util.numpy_support")
    n = 123
    times = [0.0, 0.02, 0.04]
    written = [random_frame(n, dtype, seed) for seed in range(3)]
    with FrameWriter(tmp_path) as writer:
        for t, arrays in zip(times, written, strict=True):
            writer.write(t, **arrays)

    for i, arrays in enumerate(written):
        reader = vtk.vtkXMLUnstructuredGridReader()
        reader.SetFileName(str(tmp_path / "vtk" / f"frame_{i:06d}.vtu"))
        reader.Update()
        grid = reader.GetOutput()
        assert grid.GetNumberOfPoints() == n
        assert grid.GetNumberOfCells() == n
        cell_types = {grid.GetCellType(c) for c in range(grid.GetNumberOfCells())}
        assert cell_types == {vtk.VTK_VERTEX}
        points = numpy_support.vtk_to_numpy(grid.GetPoints().GetData())
        np.testing.assert_array_equal(points, arrays["x"])
        point_data = grid.GetPointData()
        for vtk_name, field in [("velocity", "v"), ("density", "rho"), ("pressure", "p")]:
            array = point_data.GetArray(vtk_name)
            assert array is not None, vtk_name
            got = numpy_support.vtk_to_numpy(array)
            assert got.dtype == np.dtype(dtype), vtk_name
            np.testing.assert_array_equal(got, arrays[field], err_msg=vtk_name)

    pvd = tmp_path / "vtk" / "run.pvd"
    root = ET.parse(pvd).getroot()
    assert (root.get("type"), root.get("version"), root.get("byte_order")) == (
        "Collection",
        "0.1",
        "LittleEndian",
    )
    datasets = root.find("Collection").findall("DataSet")
    assert [float(ds.get("timestep")) for ds in datasets] == times
    assert [ds.get("file") for ds in datasets] == [f"frame_{i:06d}.vtu" for i in range(3)]
    assert all(ds.get("part") == "0" and ds.get("group") == "" for ds in datasets)


def test_reopen_continues_numbering(tmp_path: Path) -> None:
    first = [random_frame(8, np.float64, seed) for seed in range(2)]
    with FrameWriter(tmp_path) as writer:
        for i, arrays in enumerate(first):
            writer.write(0.5 * i, **arrays)
    with FrameWriter(tmp_path) as writer:
        assert writer.next_index == 2
        assert writer.write(1.0, **random_frame(8, np.float64, 2)) == 2
        assert writer.write(1.5, **random_frame(8, np.float64, 3)) == 3

    entries = parse_pvd(tmp_path / "vtk" / "run.pvd")
    assert entries == [(0.5 * i, f"frame_{i:06d}.vtu") for i in range(4)]
    frames = read_frames(tmp_path)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    # The old frames are untouched by the reopening.
    for frame, arrays in zip(frames[:2], first, strict=True):
        np.testing.assert_array_equal(frame.x, arrays["x"])


def test_reopen_after_vtk_off_lists_only_frames_with_vtu(tmp_path: Path) -> None:
    with FrameWriter(tmp_path, vtk=False) as writer:
        writer.write(0.0, **random_frame(4, np.float32, 0))
    with FrameWriter(tmp_path, vtk=True) as writer:
        assert writer.write(0.1, **random_frame(4, np.float32, 1)) == 1
    assert parse_pvd(tmp_path / "vtk" / "run.pvd") == [(0.1, "frame_000001.vtu")]


def test_reopen_drops_unfinished_vtu(tmp_path: Path) -> None:
    with FrameWriter(tmp_path) as writer:
        writer.write(0.0, **random_frame(4, np.float32, 0))
    # A writer killed between the .vtu and the .npz of frame 1 leaves an unlisted .vtu.
    vtu = tmp_path / "vtk" / "frame_000000.vtu"
    orphan = tmp_path / "vtk" / "frame_000001.vtu"
    orphan.write_bytes(vtu.read_bytes())
    writer = FrameWriter(tmp_path)
    assert writer.next_index == 1
    assert not orphan.exists()
    assert parse_pvd(writer.pvd_path) == [(0.0, "frame_000000.vtu")]


def test_import_does_not_load_meshio(tmp_path: Path) -> None:
    code = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        import hybridfluid.io
        loaded_on_import = "meshio" in sys.modules
        w = hybridfluid.io.FrameWriter({str(tmp_path)!r}, vtk=False)
        x = np.zeros((2, 3))
        w.write(0.0, x, x, np.ones(2), np.zeros(2))
        print(loaded_on_import, "meshio" in sys.modules)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        check=True,
        timeout=60,
    )
    assert out.stdout.split() == ["False", "False"]


# --- atomic writes --------------------------------------------------------------------------


def test_atomic_path_replaces_on_success(tmp_path: Path) -> None:
    target = tmp_path / "summary.txt"
    target.write_text("old")
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path
        assert tmp.name.startswith(".") and tmp.name.endswith(".tmp")
        assert tmp.exists()
        tmp.write_text("new")
        # Until the block ends, the final name still holds the old content.
        assert target.read_text() == "old"
    assert target.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.txt"]


def test_atomic_path_cleans_up_on_error(tmp_path: Path) -> None:
    target = tmp_path / "summary.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.txt"]


def test_write_atomic_text_and_bytes(tmp_path: Path) -> None:
    write_atomic(tmp_path / "a.bin", b"\x00\x01")
    write_atomic(tmp_path / "b.txt", "héllo")
    write_text(tmp_path / "c.txt", "wörld")
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01"
    assert (tmp_path / "b.txt").read_bytes() == "héllo".encode()
    assert (tmp_path / "c.txt").read_text(encoding="utf-8") == "wörld"
    with pytest.raises(TypeError):
        write_atomic(tmp_path / "d", 3)  # type: ignore[arg-type]
    assert not (tmp_path / "d").exists()
    assert not list(tmp_path.glob("*.tmp"))


def test_write_json(tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    write_json(path, {"b": np.float32(0.5), "a": [1, 2], "c": np.arange(2)})
    text = path.read_text()
    assert (
        text == '{\n  "a": [\n    1,\n    2\n  ],\n  "b": 0.5,\n  "c": [\n    0,\n    1\n  ]\n}\n'
    )
    assert json.loads(text) == {"a": [1, 2], "b": 0.5, "c": [0, 1]}
    with pytest.raises(ValueError):
        write_json(path, {"x": float("nan")})
    assert json.loads(path.read_text())["b"] == 0.5  # the old file survives the refusal
    assert not list(tmp_path.glob("*.tmp"))
