"""The FLIP/APIC volume correction (issue 14, in progress): the cell density against a
brute force of the B-spline weights, a compressed block relaxing to the rest density while
a block at rest stays put, the box's walls kept, the interpolation to particles exact for a
linear field, the same bits on one thread, and a dam break's volume with and without the
correction."""

from __future__ import annotations

import time

import numba
import numpy as np
import pytest

from hybridfluid.solver.flip import mac_grid
from hybridfluid.solver.flip.projection import mark_cells
from hybridfluid.solver.flip.step import substep
from hybridfluid.solver.flip.volume import cell_density, correct_volume, to_particles

RHO0 = 1000.0
GRAVITY = (0.0, -9.81, 0.0)


def _lattice(lo, hi, spacing):
    axes = [np.arange(a + spacing / 2, b - 1e-9, spacing) for a, b in zip(lo, hi, strict=True)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), 0).reshape(3, -1)
    return np.ascontiguousarray(x)


def _density(pos, mass, g):
    rho = np.zeros((g.nx, g.ny, g.nz))
    cell_density(pos, mass, g, rho)
    return rho


def _cells(pos, g):
    cells = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
    mark_cells(pos, g, cells)
    return cells


def _bspline(r):
    """The quadratic B-spline at distance ``r`` (node units), NumPy."""
    r = np.abs(r)
    return np.where(r < 0.5, 0.75 - r**2, np.where(r < 1.5, 0.5 * (1.5 - r) ** 2, 0.0))


def _brute_density(pos, mass, g):
    """The density by every particle's weight at every cell centre, the weights beyond a
    wall taken by the mirror image of the particle in that wall (NumPy; positions clamped a
    millionth of a cell inside the walls, as the kernels clamp)."""
    n = (g.nx, g.ny, g.nz)
    lo = (g.lo_x, g.lo_y, g.lo_z)
    h = (g.hx, g.hy, g.hz)
    per_axis = []
    for a in range(3):
        s = np.clip((pos[a] - lo[a]) / h[a], 1e-6, n[a] - 1e-6)  # cell units
        c = np.arange(n[a]) + 0.5
        # the particle, its mirrors in the low and the high wall
        w = (
            _bspline(c[:, None] - s)
            + _bspline(c[:, None] + s)
            + _bspline(c[:, None] - (2 * n[a] - s))
        )
        per_axis.append(w)
    rho = np.einsum("ip,jp,kp->ijk", *per_axis) * mass / (g.hx * g.hy * g.hz)
    return rho


def test_a_lattice_of_eight_particles_a_cell_has_the_rest_density_inside():
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.3, 0.2], 0.02)
    h3 = g.hx * g.hy * g.hz
    mass = RHO0 * h3 / 8
    pos = _lattice([0.06, 0.06, 0.04], [0.3, 0.24, 0.16], 0.01)
    rho = _density(pos, mass, g)
    # cells whose B-spline support (1.5 cells) lies in the lattice: from 2 cells in
    inner = rho[5:13, 5:10, 4:6]
    np.testing.assert_allclose(inner, 8 * mass / h3, rtol=1e-13)
    np.testing.assert_allclose(rho, _brute_density(pos, mass, g), rtol=1e-12, atol=1e-9)


def test_the_density_matches_the_brute_force_and_keeps_the_mass_at_the_walls(rng):
    g = mac_grid([0.0, -0.1, 0.2], [0.3, 0.2, 0.4], 0.025)
    pos = np.stack(
        [rng.uniform(0.0, 0.3, 3000), rng.uniform(-0.1, 0.2, 3000), rng.uniform(0.2, 0.4, 3000)]
    )
    pos[:, :50] = [[0.0], [-0.1], [0.4]]  # some on the walls and in a corner
    mass = 2e-3
    rho = _density(pos, mass, g)
    np.testing.assert_allclose(rho, _brute_density(pos, mass, g), rtol=1e-12, atol=1e-9)
    # the folded weights keep every particle's whole mass in the box
    assert rho.sum() * g.hx * g.hy * g.hz == pytest.approx(3000 * mass, rel=1e-12)


def test_a_compressed_block_relaxes_toward_the_rest_density():
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.4], 0.02)
    mass = RHO0 * 0.01**3
    pos = _lattice([0.1, 0.1, 0.1], [0.3, 0.3, 0.3], 0.01)
    pos = 0.2 + 0.8 * (pos - 0.2)  # 0.8 x the spacing about the box's centre
    before = _density(pos, mass, g).max() / RHO0
    iterations = []
    for _ in range(20):
        report = correct_volume(pos, mass, RHO0, g, _cells(pos, g), tol=1e-4, max_iter=300)
        assert report.converged
        iterations.append(report.iterations)
    after = _density(pos, mass, g).max() / RHO0
    print(
        f"compressed block, {pos.shape[1]} particles at 0.8 x the spacing: max rho/rho0 "
        f"{before:.4f} -> {after:.5f} after 20 corrections (iterations {iterations})"
    )
    # measured: 1.9531 -> 1.0001 (1.63, 1.20, 1.10 after the first three)
    assert before > 1.9 and after < 1.01


@pytest.mark.parametrize("corner", [(0.0, 0.0, 0.0), (0.1, 0.12, 0.08)])
def test_a_block_at_the_rest_density_does_not_move(corner):
    # on the walls (their cells get the folded mirror weights) and floating in the box
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.3], 0.02)
    mass = RHO0 * 0.01**3
    lo = np.array(corner)
    pos = _lattice(lo, lo + [0.16, 0.2, 0.12], 0.01)
    x0 = pos.copy()
    for _ in range(3):
        report = correct_volume(pos, mass, RHO0, g, _cells(pos, g), tol=1e-6, max_iter=300)
        assert report.converged
    moved = float(np.abs(pos - x0).max())
    assert moved < 1e-9


def test_the_correction_keeps_the_particles_in_the_box():
    # a block squeezed to half its spacing in a corner, moves allowed up to 5 cells
    g = mac_grid([-0.1, 0.0, 0.0], [0.2, 0.3, 0.2], 0.02)
    mass = RHO0 * 0.01**3
    pos = _lattice([-0.1, 0.0, 0.0], [0.1, 0.2, 0.2], 0.01)
    pos = np.array([[-0.1], [0.0], [0.0]]) + 0.5 * (pos - np.array([[-0.1], [0.0], [0.0]]))
    x0 = pos.copy()
    for _ in range(5):
        correct_volume(pos, mass, RHO0, g, _cells(pos, g), tol=1e-4, max_iter=300, max_move=5.0)
        assert np.all(pos >= np.array([[-0.1], [0.0], [0.0]]))
        assert np.all(pos <= np.array([[0.2], [0.3], [0.2]]))
    assert np.abs(pos - x0).max() > 0.02  # it did move them


def test_a_move_is_limited_to_max_move_of_a_cell():
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.4], 0.02)
    mass = RHO0 * 0.01**3
    pos = _lattice([0.1, 0.1, 0.1], [0.3, 0.3, 0.3], 0.01)
    pos = 0.2 + 0.5 * (pos - 0.2)
    x0 = pos.copy()
    correct_volume(pos, mass, RHO0, g, _cells(pos, g), tol=1e-4, max_iter=300, max_move=0.1)
    step = np.sqrt(((pos - x0) ** 2).sum(axis=0))
    assert step.max() <= 0.1 * 0.02 * (1 + 1e-12) and step.max() > 0.09 * 0.02


def test_to_particles_reproduces_a_linear_field_and_holds_the_edges(rng):
    g = mac_grid([0.0, -0.2, 0.1], [0.5, 0.2, 0.4], 0.025)
    h = np.array([g.hx, g.hy, g.hz])
    lo = np.array([g.lo_x, g.lo_y, g.lo_z])
    n = np.array([g.nx, g.ny, g.nz])
    centres = [lo[a] + (np.arange(n[a]) + 0.5) * h[a] for a in range(3)]
    x, y, z = np.meshgrid(*centres, indexing="ij")
    coef = (1.5, -2.0, 3.0, 0.25)
    field = coef[0] * x + coef[1] * y + coef[2] * z + coef[3]
    pos = rng.uniform(lo + h / 2, lo + (n - 0.5) * h, (1000, 3)).T.copy()
    out = np.zeros(pos.shape[1])
    to_particles(field, g, pos, out)
    exact = coef[0] * pos[0] + coef[1] * pos[1] + coef[2] * pos[2] + coef[3]
    np.testing.assert_allclose(out, exact, rtol=0, atol=1e-13)
    # between the outermost centres and the walls (and beyond) the edge values hold
    edge = np.array([[0.0, 0.5, 0.7], [0.0, 0.0, 0.0], [0.25, 0.25, 0.25]])
    out = np.zeros(3)
    to_particles(field, g, edge, out)
    cx = np.clip(edge[0], centres[0][0], centres[0][-1])
    cy = np.clip(edge[1], centres[1][0], centres[1][-1])
    np.testing.assert_allclose(out, coef[0] * cx + coef[1] * cy + coef[2] * 0.25 + coef[3])
    # with edge 0.5 (the pressure's) the line continues out to the walls, and holds beyond
    walls = rng.uniform(lo, lo + n * h, (1000, 3)).T.copy()
    out = np.zeros(walls.shape[1])
    to_particles(field, g, walls, out, 0.5)
    exact = coef[0] * walls[0] + coef[1] * walls[1] + coef[2] * walls[2] + coef[3]
    np.testing.assert_allclose(out, exact, rtol=0, atol=1e-13)
    to_particles(field, g, edge, np.zeros(3), 0.5)  # beyond the walls: clamped, no error


def test_the_results_are_the_same_bit_for_bit_on_one_thread(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.2], 0.02)
    mass = RHO0 * 0.01**3
    pos0 = _lattice([0.0, 0.0, 0.0], [0.2, 0.3, 0.2], 0.01)
    pos0 = np.clip(pos0 + rng.normal(0.0, 0.003, pos0.shape), 0.0, 0.2)
    out = []
    threads = numba.get_num_threads()
    try:
        for t in (threads, 1):
            numba.set_num_threads(t)
            pos = pos0.copy()
            for _ in range(3):
                correct_volume(pos, mass, RHO0, g, _cells(pos, g), tol=1e-6, max_iter=300)
            rho = _density(pos, mass, g)
            at = np.zeros(pos.shape[1])
            to_particles(rho, g, pos, at)
            out.append((pos, rho, at))
    finally:
        numba.set_num_threads(threads)
    for a, b in zip(out[0], out[1], strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize(
    "bad", [{"rho0": 0.0}, {"rho0": float("nan")}, {"mass": -1.0}, {"max_move": -0.1}]
)
def test_the_correction_refuses_bad_arguments(bad):
    g = mac_grid([0.0, 0.0, 0.0], [0.1, 0.1, 0.1], 0.02)
    pos = _lattice([0.0, 0.0, 0.0], [0.05, 0.05, 0.05], 0.01)
    kw = {"mass": 1e-3, "rho0": RHO0, "max_move": 0.5} | bad
    with pytest.raises(ValueError):
        correct_volume(
            pos, kw["mass"], kw["rho0"], g, _cells(pos, g), tol=1e-4, max_iter=10,
            max_move=kw["max_move"],
        )  # fmt: skip


def _volumes(pos, mass, g):
    """Two volume proxies, in cells: the cells at half the rest density or more, and the
    particles' volume sum m / rho (the density interpolated to each particle)."""
    rho = _density(pos, mass, g)
    at = np.zeros(pos.shape[1])
    to_particles(rho, g, pos, at)
    return np.array([(rho >= 0.5 * RHO0).sum(), (mass / at).sum() / (g.hx * g.hy * g.hz)])


@pytest.mark.parametrize(
    "seconds",
    [2, pytest.param(10, marks=pytest.mark.slow, id="10s")],
)
def test_the_correction_holds_a_dam_breaks_volume(seconds):
    # 9600 particles, 8 a cell, a column 0.25 x 0.5 m in a 1 x 0.6 x 0.15 m box; 1/240 s
    # substeps (step.substep, then the correction on the new positions)
    spacing = 0.0125
    g = mac_grid([0.0, 0.0, 0.0], [1.0, 0.6, 0.15], 2 * spacing)
    mass = RHO0 * spacing**3
    pos0 = _lattice([0.0, 0.0, 0.0], [0.25, 0.5, 0.15], spacing)
    dt = 1 / 240
    steps = 240 * seconds
    drift = {}
    for corrected in (False, True):
        pos = pos0.copy()
        vel = np.zeros_like(pos)
        aff = np.zeros((3, 3, pos.shape[1]))
        v0 = _volumes(pos, mass, g)
        iterations, elapsed = [], 0.0
        for _ in range(steps):
            report = substep(pos, vel, aff, mass, g, dt, GRAVITY, tol=1e-6, max_iter=500)
            assert report.converged
            if corrected:
                t0 = time.perf_counter()
                fix = correct_volume(pos, mass, RHO0, g, _cells(pos, g), tol=1e-4, max_iter=200)
                elapsed += time.perf_counter() - t0
                assert fix.converged
                iterations.append(fix.iterations)
        peak = _density(pos, mass, g).max() / RHO0
        drift[corrected] = 100 * (_volumes(pos, mass, g) - v0) / v0
        extra = (
            f", {np.mean(iterations):.1f} iterations a correction (at most {max(iterations)}), "
            f"{1e3 * elapsed / steps:.1f} ms a call"
            if corrected
            else ""
        )
        print(
            f"dam break, {pos.shape[1]} particles, {seconds} s, "
            f"{'with' if corrected else 'without'} the correction: volume drift "
            f"{drift[corrected][0]:+.2f} % (cells >= rho0/2), {drift[corrected][1]:+.2f} % "
            f"(sum m / rho), max rho/rho0 {peak:.2f}{extra}"
        )
    # measured at 2 s: without -17.0 % (cells) and -13.7 % (sum m / rho), with -0.25 % and
    # +0.83 %; at 10 s: without -21.3 % and -22.1 %, with -4.2 % and +0.51 % (the cell count
    # moves by whole cells along the settled pool's surface, 240 of them a layer, so it
    # swings by a few per cent: -0.1 to -4.7 % between 3 and 10 s)
    assert drift[False][0] < -10 and drift[False][1] < -10
    cells_bound = 3 if seconds <= 2 else 6
    assert abs(drift[True][0]) < cells_bound and abs(drift[True][1]) < 1.5


@pytest.mark.parametrize("slabs", [2, 3, 7, 100])
def test_the_densitys_slabs_and_the_parallel_move_change_no_bit(rng, slabs):
    # each slab adds only to its own cells, every particle in particle order: the serial
    # scatter's bits for any slab count (most particles at one end, some on the walls and
    # corners, where the weights fold); the parallel move is the serial one's
    from hybridfluid.solver.flip.volume import _density_slabs, _move, _move_parallel

    g = mac_grid([0.0, -0.1, 0.2], [0.3, 0.2, 0.4], 0.025)
    pos = np.stack(
        [rng.uniform(0.0, 0.3, 4000), rng.uniform(-0.1, 0.2, 4000), rng.uniform(0.2, 0.4, 4000)]
    )
    pos[0, :3000] *= 0.2
    pos[:, :50] = [[0.0], [-0.1], [0.4]]
    pos[:, 50:100] = [[0.3], [0.2], [0.2]]
    serial, sliced = np.zeros((g.nx, g.ny, g.nz)), np.full((g.nx, g.ny, g.nz), np.nan)
    _density_slabs(pos, 2e-3, g, serial, 1)
    _density_slabs(pos, 2e-3, g, sliced, slabs)
    assert serial.tobytes() == sliced.tobytes()
    np.testing.assert_allclose(serial, _brute_density(pos, 2e-3, g), rtol=1e-12, atol=1e-9)
    faces = [rng.normal(0, 0.01, g.face_shape(a)) for a in range(3)]
    a, b = pos.copy(), pos.copy()
    _move(a, *faces, g, 0.01)
    _move_parallel(b, *faces, g, 0.01)
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_the_one_layer_extension_is_the_extrapolations_one_sweep_bit_for_bit(rng, axis):
    # the displacement's extension into air: one Jacobi sweep as extrapolate makes it (means
    # of the known neighbours in its order), after the ghost nodes are filled the same
    # array, for fluid cells on the walls, in the corners and in scattered single cells
    from hybridfluid.solver.flip.advection import extrapolate, fill_ghosts, known_faces
    from hybridfluid.solver.flip.volume import _extend_one_layer

    g = mac_grid([0.0, 0.0, 0.0], [0.5, 0.3, 0.2], 0.025)
    cells = np.where(rng.random((g.nx, g.ny, g.nz)) < 0.1, 1, 0).astype(np.int8)
    cells[:4, :5, :] = 1  # a block in the corner
    cells[-1, -1, -1] = 1
    cells[5:7, 2:4, 2:4] = 2  # solid
    u = rng.normal(0.0, 1.0, g.face_shape(axis))
    known = np.zeros(u.shape, dtype=np.int8)
    known_faces(cells, axis, known)
    a, b = u.copy(), u.copy()
    extrapolate(a, known.copy(), 1)
    _extend_one_layer(b, known.copy())
    assert not np.array_equal(a, u)  # it extends something
    assert a[1:-1, 1:-1, 1:-1].tobytes() == b[1:-1, 1:-1, 1:-1].tobytes()
    fill_ghosts(a, axis, g)
    fill_ghosts(b, axis, g)
    assert a.tobytes() == b.tobytes()
