"""Tests of the surface-mesh reconstruction of particle frames (hybridfluid.io.surface)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pysplashsurf", reason="surface meshes need pysplashsurf (the surface extra)")
meshio = pytest.importorskip("meshio")
plyfile = pytest.importorskip("plyfile", reason="the independent PLY reader of these tests")

from hybridfluid.io.surface import (  # noqa: E402  (after the importorskip guards)
    MESH_SUFFIXES,
    MeshSize,
    SurfaceOptions,
    options_for_run,
    reconstruct,
    surface_frame,
    surface_path,
    write_mesh,
)

SPACING = 0.01  # lattice spacing of the test blocks, m
RADIUS = SPACING / 2  # particle radius: half the spacing, as in a Hybrid Fluid run
BALL_R = 0.1  # ball radius, m: 10 spacings, ~4200 particles


def lattice_ball(radius: float, spacing: float) -> np.ndarray:
    """Cubic lattice points (spacing ``spacing``, one at the origin) inside ``radius``."""
    n = math.ceil(radius / spacing) + 1
    g = np.arange(-n, n + 1) * spacing
    points = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return points[np.linalg.norm(points, axis=1) <= radius]


def lattice_box(counts: tuple[int, int, int], spacing: float) -> np.ndarray:
    """A block of counts[0] x counts[1] x counts[2] lattice points from the origin."""
    axes = [np.arange(c) * spacing for c in counts]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def edge_use_counts(triangles: np.ndarray) -> np.ndarray:
    """How many triangles use each undirected edge of the mesh."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    _, counts = np.unique(np.sort(edges, axis=1), axis=0, return_counts=True)
    return counts


def enclosed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Signed volume of a closed mesh (divergence theorem); > 0 for outward normals."""
    a, b, c = (vertices[triangles[:, k]].astype(np.float64) for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@pytest.fixture(scope="module")
def ball_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The mesh of the lattice ball with the default options (float64)."""
    return reconstruct(lattice_ball(BALL_R, SPACING), SurfaceOptions(particle_radius=RADIUS))


# --- geometry ------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("smoothing_iterations", [0, 25])
def test_ball_is_watertight_with_the_ball_volume(dtype, smoothing_iterations):
    x = lattice_ball(BALL_R, SPACING).astype(dtype)
    options = SurfaceOptions(particle_radius=RADIUS, smoothing_iterations=smoothing_iterations)
    vertices, triangles = reconstruct(x, options)

    assert vertices.dtype == dtype and vertices.shape[1] == 3
    assert triangles.dtype == np.int64 and triangles.shape[1] == 3
    assert triangles.shape[0] > 1000
    # Watertight: every edge is shared by exactly two triangles.
    np.testing.assert_array_equal(np.unique(edge_use_counts(triangles)), [2])
    # Every vertex is used, and there are no degenerate triangles.
    assert np.unique(triangles).size == vertices.shape[0]
    assert (np.diff(np.sort(triangles, axis=1), axis=1) > 0).all()

    # The particles fill N s^3 ~ (4/3) pi R^3. Measured: 0.993 (smoothed) and 1.006 (raw) of
    # it; 2 % fails a threshold off by 0.1 (0.957 at 0.7, 1.030 at 0.5) or a radius off by
    # 20 % (0.971 at 1.2 r, 0.978 at 0.8 r). Positive: the triangles face outwards.
    ratio = enclosed_volume(vertices, triangles) / (4.0 / 3.0 * math.pi * BALL_R**3)
    assert ratio == pytest.approx(1.0, abs=0.02)
    # Vertices within one particle radius of the sphere (measured: -0.68 r to +0.43 r).
    distance = np.linalg.norm(vertices.astype(np.float64), axis=1) - BALL_R
    assert np.abs(distance).max() < RADIUS


def test_threshold_moves_the_surface(ball_mesh):
    """Raising the iso-surface threshold pulls the surface in: the option reaches splashsurf."""
    x = lattice_ball(BALL_R, SPACING)
    thin = reconstruct(x, SurfaceOptions(particle_radius=RADIUS, iso_surface_threshold=0.8))
    assert enclosed_volume(*thin) < 0.97 * enclosed_volume(*ball_mesh)


def test_box_block_bounding_box_is_its_extent():
    counts = (20, 10, 15)
    x = lattice_box(counts, SPACING) + np.array([1.0, -0.5, 2.0])
    vertices, triangles = reconstruct(x, SurfaceOptions(particle_radius=RADIUS))
    np.testing.assert_array_equal(np.unique(edge_use_counts(triangles)), [2])
    # The particles fill their lattice cells: the block reaches one radius past the outer
    # particle centres. Measured: 1.01 r (smoothed), 1.15 r (raw).
    np.testing.assert_allclose(vertices.min(axis=0), x.min(axis=0) - RADIUS, atol=0.25 * RADIUS)
    np.testing.assert_allclose(vertices.max(axis=0), x.max(axis=0) + RADIUS, atol=0.25 * RADIUS)


@pytest.mark.parametrize("layout", ["fortran", "strided"])
def test_memory_layout_does_not_change_the_mesh(layout):
    """Frames load Fortran-ordered; pysplashsurf alone would misread such an array silently."""
    x = lattice_box((12, 8, 6), SPACING) + np.array([0.3, 0.0, 0.0])
    # Fortran order: the layout of a loaded frame; strided: every other row of a bigger array.
    arranged = np.asfortranarray(x) if layout == "fortran" else np.repeat(x, 2, axis=0)[::2]
    assert not arranged.flags.c_contiguous
    options = SurfaceOptions(particle_radius=RADIUS)
    reference, arranged_mesh = reconstruct(x, options), reconstruct(arranged, options)
    assert enclosed_volume(*arranged_mesh) == pytest.approx(enclosed_volume(*reference), rel=1e-6)
    np.testing.assert_allclose(arranged_mesh[0].min(axis=0), reference[0].min(axis=0))
    np.testing.assert_allclose(arranged_mesh[0].max(axis=0), reference[0].max(axis=0))


def test_separate_blobs_give_separate_closed_pieces():
    """Two balls far apart: two closed surfaces, each with half the vertices, none between."""
    ball = lattice_ball(0.05, SPACING)
    x = np.concatenate([ball, ball + [1.0, 0.0, 0.0]])
    vertices, triangles = reconstruct(x, SurfaceOptions(particle_radius=RADIUS))
    np.testing.assert_array_equal(np.unique(edge_use_counts(triangles)), [2])
    left = vertices[:, 0] < 0.5
    assert abs(left.sum() - (~left).sum()) <= 0.02 * vertices.shape[0]
    assert np.abs(vertices[:, 0] - np.where(left, 0.0, 1.0)).max() < 0.05 + RADIUS


# --- files ---------------------------------------------------------------------------------


def test_obj_round_trip_with_meshio(tmp_path, ball_mesh):
    vertices, triangles = ball_mesh
    path = tmp_path / "ball.obj"
    write_mesh(path, vertices, triangles)
    mesh = meshio.read(path)
    assert mesh.points.shape == vertices.shape
    read = mesh.get_cells_type("triangle")
    assert read.shape == triangles.shape
    np.testing.assert_array_equal(read, triangles)
    np.testing.assert_allclose(mesh.points, vertices, rtol=1e-12, atol=0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_ply_round_trip_with_plyfile(tmp_path, ball_mesh, dtype):
    vertices, triangles = ball_mesh[0].astype(dtype), ball_mesh[1]
    path = tmp_path / "ball.PLY"  # the suffix is matched in either case
    write_mesh(path, vertices, triangles)
    ply = plyfile.PlyData.read(str(path))
    assert not ply.text  # binary
    v = ply["vertex"]
    assert v.count == vertices.shape[0]
    faces = np.vstack(ply["face"].data["vertex_indices"])
    assert faces.shape == triangles.shape
    np.testing.assert_array_equal(faces, triangles)
    np.testing.assert_array_equal(np.column_stack([v["x"], v["y"], v["z"]]), vertices)


@pytest.mark.parametrize("suffix", MESH_SUFFIXES)
def test_write_leaves_no_temporary_files(tmp_path, ball_mesh, suffix):
    path = tmp_path / f"ball{suffix}"
    write_mesh(path, *ball_mesh)
    write_mesh(path, *ball_mesh)  # overwriting too
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def test_failed_write_leaves_nothing(tmp_path, ball_mesh):
    vertices, triangles = ball_mesh
    bad = triangles.copy()
    bad[0, 0] = vertices.shape[0]  # one past the last vertex
    with pytest.raises(ValueError, match=r"triangle indices must lie in \[0, "):
        write_mesh(tmp_path / "bad.obj", vertices, bad)
    assert list(tmp_path.iterdir()) == []


def test_bad_suffix_is_refused_with_the_allowed_ones(tmp_path, ball_mesh):
    with pytest.raises(ValueError, match=r"unknown suffix '\.stl'; allowed: \.obj, \.ply"):
        write_mesh(tmp_path / "ball.stl", *ball_mesh)
    with pytest.raises(ValueError, match="allowed: .obj, .ply"):
        surface_path(tmp_path, 0, suffix=".vtk")
    assert list(tmp_path.iterdir()) == []


# --- errors --------------------------------------------------------------------------------


def test_empty_positions_are_refused():
    with pytest.raises(ValueError, match="empty"):
        reconstruct(np.zeros((0, 3)), SurfaceOptions(particle_radius=RADIUS))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_position_is_refused(bad):
    x = lattice_box((4, 4, 4), SPACING)
    x[37, 1] = bad
    with pytest.raises(ValueError, match=r"non-finite .* 1 particle\(s\), first at particle 37"):
        reconstruct(x, SurfaceOptions(particle_radius=RADIUS))


def test_wrong_shape_is_refused():
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        reconstruct(np.zeros((10, 2)), SurfaceOptions(particle_radius=RADIUS))


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("particle_radius", 0.0, r"particle_radius = 0\.0 is out of range: particle_radius > 0"),
        ("particle_radius", math.nan, r"particle_radius = nan is out of range"),
        ("smoothing_length", 0.5, r"smoothing_length = 0\.5 .* 1\.0 <= smoothing_length <= 10"),
        ("cube_size", 0.0, r"cube_size = 0\.0 is out of range: 0\.1 <= cube_size <= 2\.0"),
        ("cube_size", 3.0, r"cube_size = 3\.0 is out of range"),
        ("iso_surface_threshold", 1.0, r"iso_surface_threshold = 1\.0 .* <= 0\.95"),
        ("smoothing_iterations", -1, r"smoothing_iterations = -1 .* 0 <= smoothing_iterations"),
    ],
)
def test_bad_option_value_names_the_option_and_range(name, value, message):
    kwargs = {"particle_radius": RADIUS, name: value}
    with pytest.raises(ValueError, match=message):
        SurfaceOptions(**kwargs)


@pytest.mark.parametrize(
    ("name", "value"),
    [("cube_size", "0.5"), ("smoothing_length", True), ("smoothing_iterations", 2.5)],
)
def test_wrongly_typed_option_names_the_option(name, value):
    with pytest.raises(TypeError, match=f"{name} = "):
        SurfaceOptions(**{"particle_radius": RADIUS, name: value})


def test_defaults_are_splashsurfs_recommendation():
    options = SurfaceOptions(particle_radius=1)
    assert options.particle_radius == 1.0 and isinstance(options.particle_radius, float)
    assert (options.smoothing_length, options.cube_size, options.iso_surface_threshold) == (
        2.0,
        0.5,
        0.6,
    )
    assert options.smoothing_iterations == 25
    with pytest.raises(AttributeError):
        options.cube_size = 1.0  # type: ignore[misc]  # frozen


# --- run folders ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_run(tmp_path_factory, warm_kernels) -> Path:
    """A real 1000-particle dam-break run of 0.05 s, written by the CLI."""
    from hybridfluid.cli import main

    run_dir = tmp_path_factory.mktemp("surface_run") / "run"
    argv = ["run", "dam_break", "--set", "particles=1000", "--seconds", "0.05"]
    assert main([*argv, "--out", str(run_dir), "-q"]) == 0
    return run_dir


def test_options_for_run_takes_the_radius_from_the_scene(small_run):
    import tomllib

    derived = tomllib.loads((small_run / "scene.toml").read_text())["derived"]
    options = options_for_run(small_run, cube_size=0.75)
    assert options.particle_radius == pytest.approx(derived["smoothing_length"] / 4, rel=1e-12)
    assert options.particle_radius == pytest.approx(derived["particle_spacing"] / 2, rel=1e-12)
    assert options.cube_size == 0.75
    with pytest.raises(TypeError, match=r"unknown surface option\(s\) \['cube'\]"):
        options_for_run(small_run, cube=0.75)


def test_options_for_run_falls_back_to_the_smoothing_length(tmp_path):
    (tmp_path / "scene.toml").write_text('name = "x"\n[derived]\nsmoothing_length = 0.04\n')
    assert options_for_run(tmp_path).particle_radius == pytest.approx(0.01)


def test_options_for_run_without_a_scene_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="scene.toml"):
        options_for_run(tmp_path)
    (tmp_path / "scene.toml").write_text('name = "x"\n[derived]\nparticle_mass = 1.0\n')
    with pytest.raises(ValueError, match="no \\[derived\\] particle_spacing nor smoothing_length"):
        options_for_run(tmp_path)
    # An explicit radius needs no scene.
    assert options_for_run(tmp_path, particle_radius=0.02).particle_radius == 0.02


def test_surface_frame_of_a_real_run(small_run):
    from hybridfluid.io import read_frames

    frame = read_frames(small_run)[-1]
    options = options_for_run(small_run)
    out = surface_path(small_run, frame.index, suffix=".ply")
    assert out == small_run / "surface" / f"frame_{frame.index:06d}.ply"

    size = surface_frame(small_run / "frames" / f"frame_{frame.index:06d}.npz", out, options)
    assert isinstance(size, MeshSize) and size.triangles > 100
    ply = plyfile.PlyData.read(str(out))
    assert (ply["vertex"].count, ply["face"].count) == (size.vertices, size.triangles)
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]

    vertices, triangles = reconstruct(frame.x, options)
    np.testing.assert_array_equal(np.unique(edge_use_counts(triangles)), [2])
    r = options.particle_radius
    np.testing.assert_array_less(frame.x.min(axis=0) - 1.5 * r, vertices.min(axis=0))
    np.testing.assert_array_less(vertices.max(axis=0), frame.x.max(axis=0) + 1.5 * r)
