"""Attacks on the scene loader, the command line and the run folders (issue 12), each
reproduced as a user would meet it: real files in tmp_path, the real command line through
``main([...])`` or the installed console script. Every mistake must give one
``hybridfluid: error:`` line (no traceback) naming the file, the key and the allowed range,
and exit with code 2; memory a scene would need is estimated and refused before it is
allocated; built-in scene names are never shadowed by the working directory; and
``run --overwrite`` removes only what the earlier run wrote.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import hybridfluid as hf
from conftest import assert_one_error_line
from hybridfluid import scenes
from hybridfluid.cli import main
from hybridfluid.io import read_frames
from hybridfluid.scenes import SceneError, resolve

SMALL = ["--set", "particles=500"]

# A small valid scene; the attacks edit it.
BOX = """\
name = "box"
particles = 500

[domain]
lo = [0.0, 0.0, 0.0]
hi = [0.5, 0.5, 0.5]

[[fluid]]
shape = "box"
lo = [0.0, 0.0, 0.0]
hi = [0.2, 0.2, 0.2]

[params]
viscosity = 0.2
"""


HUGE_SPHERE = '[[obstacle]]\nshape = "sphere"\ncenter = [0.4, 0.4, 0.4]\nradius = 1e300\n'
THIN_BOX = '[[obstacle]]\nshape = "box"\nlo = [0.3, 0.3, 0.3]\nhi = [0.3, 0.3, 0.3000000001]\n'


def _cli_command() -> list[str]:
    """The installed console script next to this interpreter (else ``python -m``)."""
    script = shutil.which("hybridfluid", path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", "hybridfluid"]


def _write(folder: Path, text: str, name: str = "scene.toml") -> Path:
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def _usage_error(argv: list[str], capsys) -> str:
    """Run ``argv``; expect exit 2 and one error line, which is returned."""
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured.err
    return assert_one_error_line(captured.err)


def _limited(gib: float):
    """A preexec_fn capping the child's address space: an attack that allocates gigabytes
    fails there with a MemoryError instead of taking the machine's memory."""
    limit = int(gib * 2**30)
    return lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _run_in_3_gib(path: Path, env: dict[str, str] | None = None) -> str:
    """``hybridfluid run PATH --steps 1`` in a child held to 3 GiB of address space; expect
    exit 2 and one error line, which is returned."""
    proc = subprocess.run(
        [*_cli_command(), "run", str(path), "--steps", "1", "-q"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        preexec_fn=_limited(3),
        env=env,
    )
    line = assert_one_error_line(proc.stderr)
    assert proc.returncode == 2
    return line


# --- 1. memory exhaustion before validation ---------------------------------------------------


def test_huge_smoothing_length_is_refused_before_the_lattice_sum(tmp_path: Path) -> None:
    """smoothing_length = 10 (inside its declared range) in a small scene: the lattice-density
    check built a 691^3 meshgrid (5.3 GB) and died. Now: refused by its ratio to the
    spacing before anything is built (the child has 3 GiB of address space)."""
    path = _write(tmp_path, BOX.replace("viscosity = 0.2", "smoothing_length = 10"))
    line = _run_in_3_gib(path)
    for needle in (str(path), "smoothing_length = 10 m", "x the particle spacing", "1.2 to 5"):
        assert needle in line


def test_big_box_of_boundary_particles_is_estimated_and_refused(tmp_path: Path) -> None:
    """A 20 m box with solver 'accurate' asked for 165 GiB of boundary particles (the whole
    box's lattice was built to keep its outer layers). Now the memory is estimated first and
    refused above the limit (here HYBRIDFLUID_MAX_MEMORY_GB=1), with the estimate."""
    text = BOX.replace("hi = [0.5, 0.5, 0.5]", "hi = [20.0, 20.0, 20.0]").replace(
        "viscosity = 0.2", 'solver = "accurate"'
    )
    path = _write(tmp_path, text)
    line = _run_in_3_gib(path, env={**os.environ, "HYBRIDFLUID_MAX_MEMORY_GB": "1"})
    assert str(path) in line
    for needle in ("needs about", "GiB", "boundary particles", "the limit is 1 GiB"):
        assert needle in line
    assert "HYBRIDFLUID_MAX_MEMORY_GB" in line


def test_a_box_no_machine_holds_is_refused_at_any_limit(monkeypatch) -> None:
    """A 100 km box of boundary particles: refused (in-process, with the default limit of
    the machine) by the estimate, which names the count."""
    monkeypatch.delenv("HYBRIDFLUID_MAX_MEMORY_GB", raising=False)
    scene = hf.load_scene("dam_break", particles=2000, solver="accurate")
    scene = dataclasses.replace(scene, domain_hi=(1e5, 1e5, 1e5))
    with pytest.raises(SceneError, match=r"needs about .* boundary particles.*the limit is"):
        resolve(scene)


def test_the_memory_limit_variable_is_checked(monkeypatch) -> None:
    monkeypatch.setenv("HYBRIDFLUID_MAX_MEMORY_GB", "")  # empty: not set
    assert "half of this machine's" in scenes.memory_limit()[1]
    monkeypatch.setenv("HYBRIDFLUID_MAX_MEMORY_GB", "2.5")
    assert scenes.memory_limit() == (2.5 * 2**30, "set by HYBRIDFLUID_MAX_MEMORY_GB")
    monkeypatch.setenv("HYBRIDFLUID_MAX_MEMORY_GB", "lots")
    with pytest.raises(SceneError, match=r"HYBRIDFLUID_MAX_MEMORY_GB = 'lots'.*number of GiB > 0"):
        resolve(hf.load_scene("dam_break", particles=500))


def test_fluid_particles_count_in_the_estimate(monkeypatch) -> None:
    """A thin box stretches its lattice: 2,000 particles asked for, 270,000 placed; the
    estimate counts the ones placed."""
    monkeypatch.setenv("HYBRIDFLUID_MAX_MEMORY_GB", "0.1")
    scene = hf.load_scene("dam_break", particles=2000)
    region = scene.regions[0].__class__(shape="box", lo=(0.0, 0.0, 0.0), hi=(1.0, 0.5, 1e-5))
    scene = dataclasses.replace(scene, regions=(region,))
    with pytest.raises(SceneError, match=r"needs about .*fluid particles.*limit is 0.1 GiB"):
        resolve(scene)


def test_wall_layers_are_built_without_the_box_interior() -> None:
    """The boundary particles of the walls are the same points, in the same order, as the
    box's full lattice less its interior, but built a slab at a time: the peak memory
    follows the output, not the box's volume."""
    import tracemalloc

    scene = hf.load_scene("dam_break", particles=2000, solver="accurate")
    r = resolve(scene)
    s, h = r.spacing, r.params.smoothing_length
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    full = scenes._lattice_box(lo, hi, s, [int(np.ceil(h / s))] * 3)
    outside = np.any((full < lo) | (full > hi), axis=1)
    np.testing.assert_array_equal(r.boundary, full[outside])

    # a box 200 spacings wide: 8.5 million points (204 MB) in its full lattice, 0.74
    # million (18 MB) in the walls' layers
    big = dataclasses.replace(scene, domain_hi=(200 * s, 200 * s, 200 * s))
    tracemalloc.start()
    try:
        walls = scenes.boundary_particles(big, s, h)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(walls) == 206**3 - 200**3
    assert peak < 2 * walls.nbytes + 32 * 2**20, f"peak {peak / 2**20:.0f} MiB"


# --- 2. one-line errors, exit 2 ---------------------------------------------------------------


def test_deeply_nested_toml_is_one_line(tmp_path: Path, capsys) -> None:
    """``a = [[[[...`` 100,000 deep: tomllib's RecursionError was a traceback."""
    path = _write(tmp_path, "a = " + "[" * 100_000)
    line = _usage_error(["run", str(path)], capsys)
    assert str(path) in line and "nested too deeply" in line


def test_tiny_sphere_radius_is_one_line(tmp_path: Path, capsys) -> None:
    """A sphere region of radius 1e-300: its volume underflowed to 0 (ZeroDivisionError)."""
    text = BOX.replace(
        'shape = "box"\nlo = [0.0, 0.0, 0.0]\nhi = [0.2, 0.2, 0.2]',
        'shape = "sphere"\ncenter = [0.25, 0.25, 0.25]\nradius = 1e-300',
    )
    path = _write(tmp_path, text)
    line = _usage_error(["run", str(path), "--steps", "1"], capsys)
    for needle in (str(path), "fluid[0].radius = 1e-300", "1e-06", "1e+06 m"):
        assert needle in line


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        (("hi = [0.5, 0.5, 0.5]", "hi = [1e300, 0.5, 0.5]"), ["domain.hi", "1e+06"]),
        (("hi = [0.2, 0.2, 0.2]", "hi = [0.2, 0.2, 1e-300]"), ["fluid[0]", "1e-06"]),
        (
            (
                "[params]",
                HUGE_SPHERE + "[params]",
            ),
            ["obstacle[0].radius = 1e+300", "1e+06 m"],
        ),
        (
            (
                "[params]",
                THIN_BOX + "[params]",
            ),
            ["obstacle[0]", "1e-06"],
        ),
        (
            ("hi = [0.2, 0.2, 0.2]", "hi = [0.2, 0.2, 0.2]\nvelocity = [1e300, 0, 0]"),
            ["fluid[0].velocity", "m/s"],
        ),
        (
            ("particles = 500", "particles = 1" + "0" * 400),
            ["particles", "out of range", "characters"],
        ),
    ],
)
def test_absurd_numbers_in_regions_and_obstacles(tmp_path: Path, edit, needles) -> None:
    with pytest.raises(SceneError) as err:
        hf.load_scene(_write(tmp_path, BOX.replace(*edit, 1)))
    message = str(err.value)
    assert "scene.toml" in message
    for needle in needles:
        assert needle in message
    assert len(message) < 400


def test_non_utf8_scene_file_under_run_names_the_file(tmp_path: Path, capsys) -> None:
    """Under run the UnicodeDecodeError's text was shown without the file's name."""
    path = tmp_path / "latin1.toml"
    path.write_bytes(BOX.replace("box", "bo\xeete").encode("latin-1"))
    line = _usage_error(["run", str(path)], capsys)
    assert str(path) in line and "UTF-8" in line and "byte 0xee" in line


def test_non_utf8_scene_file_under_view_is_one_line(tmp_path: Path, capsys) -> None:
    """Under view it was a traceback (load_scene outside the error handling)."""
    path = tmp_path / "latin1.toml"
    path.write_bytes(BOX.replace("box", "bo\xeete").encode("latin-1"))
    line = _usage_error(["view", str(path), "--no-browser", "--port", "0"], capsys)
    assert str(path) in line and "UTF-8" in line


def test_a_folder_named_like_a_scene_file_is_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "dir.toml").mkdir()
    line = _usage_error(["run", str(tmp_path / "dir.toml")], capsys)
    assert "dir.toml" in line and "is a folder, not a file" in line


@pytest.mark.parametrize(
    ("flags", "needles"),
    [
        (["--fps", "1e308"], ["--fps 1e+308", "1e+06"]),
        (["--fps", "nan"], ["--fps nan"]),
        (["--seconds", "1e308"], ["--seconds 1e+308", "1e+06"]),
        (["--steps", "1" + "0" * 30], ["--steps", "1e+12"]),
    ],
)
def test_absurd_run_lengths_and_rates(flags, needles, capsys) -> None:
    """--fps 1e308 was a ZeroDivisionError in PBF._shortened (a 1e-308 s landing step)."""
    line = _usage_error(["run", "dam_break", *SMALL, *flags], capsys)
    for needle in needles:
        assert needle in line


@pytest.mark.usefixtures("warm_kernels")
def test_a_vanishing_landing_step_does_not_divide_by_zero() -> None:
    """The library's own guard under the CLI's: advance_to a time 1e-300 s away."""
    sim = hf.Simulation(hf.load_scene("dam_break", particles=500))
    x0 = sim.state.x.copy()
    sim.advance_to(1e-300)
    assert sim.time == 1e-300 and sim.steps == 1
    assert np.isfinite(sim.state.x).all() and np.allclose(sim.state.x, x0)


def test_particles_as_a_string_is_refused_by_type(tmp_path: Path) -> None:
    with pytest.raises(SceneError) as err:
        hf.load_scene(_write(tmp_path, BOX.replace("particles = 500", 'particles = "3000"')))
    message = str(err.value)
    assert "particles = '3000'" in message and "a whole number, not a string" in message


def test_region_velocity_above_max_speed_names_the_velocity(tmp_path: Path, capsys) -> None:
    """A fast region was refused as 'max_speed = ... is below ...'; the velocity is what the
    user wrote."""
    text = BOX.replace("hi = [0.2, 0.2, 0.2]", "hi = [0.2, 0.2, 0.2]\nvelocity = [3000.0, 0, 0]")
    path = _write(tmp_path, text)
    line = _usage_error(["run", str(path), "--steps", "1"], capsys)
    assert str(path) in line and "fluid[0].velocity = [3000.0, 0.0, 0.0]" in line
    assert "max_speed" in line  # the way out: raise it


def test_duplicate_key_names_the_key_and_the_file(tmp_path: Path, capsys) -> None:
    """tomllib says 'Cannot overwrite a value (at line 15, column 16)': name the key."""
    path = _write(tmp_path, BOX + "viscosity = 0.3\n")
    line = _usage_error(["run", str(path)], capsys)
    assert str(path) in line and "'viscosity'" in line and "line 15" in line
    assert "twice" in line


def test_duplicate_table_names_the_table(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match=r"scene.toml.*\[params\].*twice"):
        hf.load_scene(_write(tmp_path, BOX + "[params]\nseed = 1\n"))


# --- 2. --resume on a broken manifest ---------------------------------------------------------


@pytest.fixture
def interrupted_run(tmp_path: Path, warm_kernels: None) -> Path:
    """A run folder with a checkpoint, its manifest marked interrupted."""
    out = tmp_path / "run"
    argv = ["run", "dam_break", *SMALL, "--seconds", "0.05", "--checkpoint-every", "0.02"]
    assert main([*argv, "-q", "--no-vtk", "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    manifest["status"] = "interrupted"
    (out / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    return out


def _edit_manifest(out: Path, edit) -> None:
    path = out / "manifest.json"
    manifest = json.loads(path.read_text(encoding="utf-8"))
    edit(manifest)
    path.write_text(json.dumps(manifest), encoding="utf-8")


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        (lambda m: m.pop("requested"), ["'requested'", "missing"]),
        (lambda m: m.update(requested=[1]), ["'requested'", "seconds"]),
        (lambda m: m.update(requested={"seconds": "1"}), ["'requested'", "seconds"]),
        (lambda m: m.update(fps="fast"), ["'fps'", "fast"]),
        (lambda m: m.update(vtk="yes"), ["'vtk'", "true or false"]),
        (lambda m: m.update(backend=3), ["'backend'"]),
        (lambda m: m.update(export="ply"), ["'export'"]),
        (lambda m: m.update(resumed={}), ["'resumed'"]),
        (lambda m: m.update(command_line=None), ["'command_line'"]),
    ],
)
def test_resume_on_a_broken_manifest_is_one_line(
    interrupted_run: Path, edit, needles, capsys
) -> None:
    """A manifest that lacks 'requested' or has wrong types: KeyError/TypeError, exit 1."""
    _edit_manifest(interrupted_run, edit)
    capsys.readouterr()
    line = _usage_error(["run", "--resume", str(interrupted_run), "-q"], capsys)
    assert str(interrupted_run / "manifest.json") in line
    for needle in needles:
        assert needle in line


def test_resume_on_a_deeply_nested_manifest_is_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "manifest.json").write_text("[" * 100_000, encoding="utf-8")
    line = _usage_error(["run", "--resume", str(tmp_path)], capsys)
    assert "manifest.json" in line and "nested too deeply" in line


# --- 3. built-in names are not read from the working directory --------------------------------


@pytest.mark.usefixtures("warm_kernels")
def test_a_folder_named_like_a_builtin_scene_does_not_break_run(tmp_path, monkeypatch, capsys):
    """``mkdir drop; hybridfluid run drop`` said "scene file 'drop' not found"."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "drop").mkdir()
    assert main(["run", "drop", *SMALL, "--steps", "1", "-q"]) == 0
    captured = capsys.readouterr()
    assert "hybridfluid run drop: complete" in captured.out
    notes = [line for line in captured.err.splitlines() if "drop" in line]
    assert notes == ["hybridfluid: note: ./drop (a folder) exists; 'drop' is the built-in scene"]


def test_a_file_named_like_a_builtin_scene_does_not_replace_it(tmp_path, monkeypatch):
    """A file ``dam_break`` in the working directory replaced the built-in scene (in the
    viewer too: it calls load_scene)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "dam_break").write_text(BOX, encoding="utf-8")
    with pytest.warns(
        scenes.SceneNameWarning, match=r"\./dam_break exists; 'dam_break' is the built-in"
    ):
        scene = hf.load_scene("dam_break")
    assert scene.source == "builtin:dam_break" and scene.name == "dam_break"
    # the file, asked for as a path
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert hf.load_scene("./dam_break").name == "box"


def test_an_unknown_bare_name_lists_the_builtins_even_when_a_file_has_it(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").write_text(BOX, encoding="utf-8")
    line = _usage_error(["run", "mine"], capsys)
    assert "unknown scene 'mine'" in line and "dam_break" in line and "./mine" in line
    line = _usage_error(["run", "dam_brake"], capsys)
    assert "Did you mean 'dam_break'" in line


# --- 4. run --overwrite deletes only what the earlier run wrote --------------------------------


@pytest.mark.usefixtures("warm_kernels")
def test_overwrite_keeps_the_input_scene_in_the_run_folder(tmp_path: Path, capsys) -> None:
    """``run runs/x/scene_wave.toml --out runs/x --overwrite`` deleted the scene being run
    (every scene*.toml in the folder went)."""
    out = tmp_path / "x"
    assert main(["run", "dam_break", *SMALL, "--steps", "2", "-q", "--out", str(out)]) == 0
    mine = _write(out, BOX, "scene_wave.toml")
    notes = _write(out, "# my notes\n", "scene_notes.toml")
    capsys.readouterr()
    argv = ["run", str(mine), "--steps", "2", "-q", "--out", str(out), "--overwrite"]
    assert main(argv) == 0
    assert mine.read_text(encoding="utf-8") == BOX
    assert notes.read_text(encoding="utf-8") == "# my notes\n"
    assert json.loads((out / "manifest.json").read_text(encoding="utf-8"))["scene"] == "box"
    assert len(read_frames(out)) == 2


@pytest.mark.usefixtures("warm_kernels")
def test_the_manifest_lists_what_the_run_wrote(tmp_path: Path, capsys) -> None:
    out = tmp_path / "x"
    argv = ["run", "dam_break", *SMALL, "--steps", "2", "-q", "--out", str(out)]
    assert main([*argv, "--export", "ply", "--checkpoint-every", "0.001"]) == 0
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["outputs"] == [
        "manifest.json",
        "scene.toml",
        "frames/",
        "vtk/",
        "export/ply/",
        "checkpoints/",
    ]
    (out / "frames" / "mine.txt").write_text("x", encoding="utf-8")
    assert main([*argv, "--no-vtk", "--overwrite"]) == 0
    assert not (out / "vtk").exists() and not (out / "export").exists()
    assert not (out / "checkpoints").exists()
    assert (out / "frames" / "mine.txt").exists()
    assert len(read_frames(out)) == 2


@pytest.mark.usefixtures("warm_kernels")
def test_overwrite_of_an_older_run_folder_keeps_scene_files_and_says_so(tmp_path, capsys):
    """A manifest without 'outputs' (an older version, or a replay): the known outputs go,
    the scene files that are not the run's own stay, and a note says which."""
    out = tmp_path / "x"
    assert main(["run", "dam_break", *SMALL, "--steps", "2", "-q", "--out", str(out)]) == 0
    _edit_manifest(out, lambda m: m.pop("outputs", None))
    (out / "scene_1.toml").write_text(BOX, encoding="utf-8")  # a replay's scene switch
    mine = _write(out, BOX, "scene_wave.toml")
    capsys.readouterr()
    argv = ["run", str(mine), "--steps", "2", "-q", "--out", str(out), "--overwrite"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert mine.exists() and not (out / "scene_1.toml").exists()
    assert err.strip() == (f"hybridfluid: note: --overwrite kept {mine} (this run's input scene)")


@pytest.mark.usefixtures("warm_kernels")
@pytest.mark.parametrize("text", [b"a = " + b"[" * 100_000, b"name = '\xee'\n"])
def test_export_surface_of_a_broken_scene_toml_is_one_line(tmp_path: Path, text, capsys) -> None:
    """export --surface reads the run's scene.toml for its spacing: nested too deeply, it
    was a RecursionError traceback."""
    out = tmp_path / "run"
    assert main(["run", "dam_break", *SMALL, "--steps", "1", "-q", "--out", str(out)]) == 0
    (out / "scene.toml").write_bytes(text)
    capsys.readouterr()
    line = _usage_error(["export", str(out), "--surface", "-q"], capsys)
    assert str(out / "scene.toml") in line


@pytest.mark.usefixtures("warm_kernels")
def test_export_over_a_broken_export_record_exports_again(tmp_path: Path, capsys) -> None:
    """export.json nested too deeply (its record of the fields) was a RecursionError; now
    it is unreadable, so the frames are exported again."""
    out = tmp_path / "run"
    assert main(["run", "dam_break", *SMALL, "--steps", "1", "-q", "--out", str(out)]) == 0
    assert main(["export", str(out), "--format", "csv", "-q"]) == 0
    (out / "export" / "csv" / "export.json").write_text("[" * 100_000, encoding="utf-8")
    capsys.readouterr()
    assert main(["export", str(out), "--format", "csv", "-q"]) == 0
    assert "csv: 2 frame(s) written, 0 already done" in capsys.readouterr().out


def test_resume_from_a_checkpoint_without_its_frame_count_is_one_line(
    interrupted_run: Path, capsys
) -> None:
    """A checkpoint whose meta lacks 'frames' was a KeyError traceback in the resume."""
    path = interrupted_run / "checkpoints" / "checkpoint.npz"
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["frames"]
    arrays["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    capsys.readouterr()
    line = _usage_error(["run", "--resume", str(interrupted_run), "-q"], capsys)
    assert str(path) in line and "'frames'" in line
