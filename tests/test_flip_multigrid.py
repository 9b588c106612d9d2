"""The FLIP/APIC pressure solve by multigrid-preconditioned CG (issue 14, in progress):
the same solution as MIC(0)-PCG (``projection.solve_poisson``) on a pool with a free
surface, a domain with solid cells inside and the ghost fluid's extra diagonal, the report's
residual recomputed here with NumPy, an exhausted iteration cap reported, a symmetric
positive definite V-cycle, grids of any size against a direct solve, and far fewer
iterations than MIC(0) on a larger grid."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from flip_reference import poisson_matrix
from hybridfluid.solver.flip import mac_grid
from hybridfluid.solver.flip.multigrid import mg_precondition, solve_poisson_mg
from hybridfluid.solver.flip.projection import (
    AIR,
    FLUID,
    SOLID,
    ghost_fluid_diagonal,
    solve_poisson,
)


def _pool(g, depth: float):
    """Fluid below the height ``depth`` (a fraction of the box), air above."""
    cells = np.full((g.nx, g.ny, g.nz), AIR, dtype=np.int8)
    cells[:, : int(round(depth * g.ny)), :] = FLUID
    return cells


def _rhs(cells, rng):
    return np.where(cells == FLUID, rng.normal(0.0, 1.0, cells.shape), 0.0)


def _residual_numpy(cells, g, q, b, extra=None):
    """b - (A + diag(extra)) q on the fluid cells, with NumPy slices of arrays padded by a
    solid cell each side (independent of the module's kernels)."""
    lab = np.pad(cells, 1, constant_values=SOLID)
    qp = np.pad(np.where(cells == FLUID, q, 0.0), 1)
    core = (slice(1, -1),) * 3
    aq = np.zeros(cells.shape) if extra is None else extra * q
    for axis, h in enumerate((g.hx, g.hy, g.hz)):
        for step in (-1, 1):
            nb = list(core)
            nb[axis] = slice(1 + step, lab.shape[axis] - 1 + step)
            nb = tuple(nb)
            open_ = lab[nb] != SOLID
            aq += np.where(open_, (q - np.where(lab[nb] == FLUID, qp[nb], 0.0)) / h**2, 0.0)
    return np.where(cells == FLUID, b - aq, 0.0)


def _compare(cells, g, b, extra=None, tol=1e-9):
    q_mic, r_mic = solve_poisson(cells, g, b, tol=tol, max_iter=2000, extra_diag=extra)
    q_mg, r_mg = solve_poisson_mg(cells, g, b, tol=tol, max_iter=200, extra_diag=extra)
    assert r_mic.converged and r_mg.converged, (r_mic, r_mg)
    assert r_mg.residual <= tol
    np.testing.assert_allclose(q_mg, q_mic, rtol=0, atol=1e-6 * np.abs(q_mic).max())
    assert np.all(q_mg[cells != FLUID] == 0.0)
    return r_mic, r_mg


def test_it_matches_mic0_on_a_pool_with_a_free_surface(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.6, 0.5, 0.3], 0.02)
    cells = _pool(g, 0.55)
    r_mic, r_mg = _compare(cells, g, _rhs(cells, rng))
    print(f"pool {g.nx}x{g.ny}x{g.nz}: MIC(0) {r_mic.iterations}, MG {r_mg.iterations} iterations")
    assert r_mg.iterations < r_mic.iterations


def test_it_matches_mic0_with_solid_cells_inside_an_odd_sized_grid(rng):
    # 37 x 29 x 23 cells: every level has an odd axis somewhere; two obstacles, one through
    # the surface, one from wall to wall
    g = mac_grid([0.0, 0.0, 0.0], [0.37, 0.29, 0.23], 0.01)
    cells = _pool(g, 0.5)
    cells[10:14, 3:20, 5:9] = SOLID
    cells[25:30, :, 12:14] = SOLID
    _compare(cells, g, _rhs(cells, rng))


def test_it_matches_mic0_with_the_ghost_fluids_extra_diagonal(rng):
    # a tilted plane surface: theta from about 0.05 to 1 along it, so the extra diagonal
    # runs from 0 to about 20 / h^2
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.2], 0.02)
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in (g.nx, g.ny, g.nz)), indexing="ij"))
    y = (idx[1] + 0.5) * g.hy
    x = (idx[0] + 0.5) * g.hx
    phi = y - (0.17 + 0.1 * x)
    cells = np.where(phi < 0.0, FLUID, AIR).astype(np.int8)
    extra = np.zeros(cells.shape)
    ghost_fluid_diagonal(cells, g, phi, extra)
    assert extra.max() > 10 / g.hy**2 and extra.min() == 0.0
    _compare(cells, g, _rhs(cells, rng), extra)
    # and against a direct solve of the matrix with the extra diagonal assembled by hand
    b = _rhs(cells, rng)
    q, report = solve_poisson_mg(cells, g, b, tol=1e-10, max_iter=200, extra_diag=extra)
    a, fluid = poisson_matrix(cells, g, extra)
    q_ref = spla.spsolve(a.tocsc(), b[tuple(fluid.T)])
    np.testing.assert_allclose(q[tuple(fluid.T)], q_ref, rtol=0, atol=1e-7 * np.abs(q_ref).max())


def test_the_reported_residual_is_the_true_one(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.37, 0.29, 0.23], 0.01)
    cells = _pool(g, 0.6)
    cells[5:9, 2:6, 3:20] = SOLID
    b = _rhs(cells, rng)
    extra = np.where(cells == FLUID, rng.uniform(0.0, 1e4, cells.shape), 0.0)
    for tol in (1e-4, 1e-8):
        q, report = solve_poisson_mg(cells, g, b, tol=tol, max_iter=200, extra_diag=extra)
        true = np.abs(_residual_numpy(cells, g, q, b, extra)).max()
        assert report.converged and true <= tol, (report, true)
        assert report.residual == pytest.approx(true, rel=1e-6, abs=1e-14)
    assert np.abs(_residual_numpy(cells, g, np.zeros_like(b), b, extra)).max() > 1.0


def test_a_tolerance_below_the_arithmetics_reach_is_not_reported_reached(rng):
    # with b ~ 1e3 the true residual stops near 1e-11 while CG's updated one keeps falling:
    # the report must say so, not take the updated residual's word for it
    g = mac_grid([0.0, 0.0, 0.0], [0.37, 0.29, 0.23], 0.01)
    cells = _pool(g, 0.6)
    b = 1e3 * _rhs(cells, rng)
    q, report = solve_poisson_mg(cells, g, b, tol=1e-12, max_iter=60)
    true = np.abs(_residual_numpy(cells, g, q, b)).max()
    assert not report.converged and report.iterations == 60 and true > 1e-12
    assert report.residual == pytest.approx(true, rel=0.5)  # the same up to rounding


def test_a_solve_that_runs_out_of_iterations_says_so(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.3, 0.2], 0.02)
    cells = _pool(g, 0.5)
    b = _rhs(cells, rng)
    q, report = solve_poisson_mg(cells, g, b, tol=1e-14, max_iter=2)
    assert not report.converged and report.iterations == 2
    true = np.abs(_residual_numpy(cells, g, q, b)).max()
    assert report.residual == pytest.approx(true, rel=1e-9) and true > 1e-14
    _, none = solve_poisson_mg(cells, g, b, tol=1e-6, max_iter=0)
    assert none == (0, pytest.approx(np.abs(b).max()), False)


def test_the_v_cycle_is_symmetric_positive_definite():
    # CG needs M^-1 symmetric positive definite: assembled column by column on a small grid
    # with a solid block and an odd axis (3 levels)
    g = mac_grid([0.0, 0.0, 0.0], [0.13, 0.11, 0.09], 0.01)
    cells = _pool(g, 0.64)
    cells[5:8, 2:5, 3:6] = SOLID
    fluid = np.argwhere(cells == FLUID)
    m = np.zeros((len(fluid), len(fluid)))
    for c, ijk in enumerate(fluid):
        r = np.zeros(cells.shape)
        r[tuple(ijk)] = 1.0
        z, levels = mg_precondition(cells, g, r)
        m[:, c] = z[tuple(fluid.T)]
    assert levels >= 3
    np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-12 * np.abs(m).max())
    eig = np.linalg.eigvalsh(0.5 * (m + m.T))
    assert eig.min() > 1e-6 * eig.max()


@pytest.mark.parametrize("dims", [(1, 1, 1), (2, 1, 1), (3, 2, 1), (5, 1, 7), (9, 6, 5)])
def test_grids_of_any_size_against_a_direct_solve(rng, dims):
    g = mac_grid([0.0, 0.0, 0.0], 0.1 * np.array(dims), 0.1)
    cells = np.full(dims, FLUID, dtype=np.int8)
    cells.flat[-1] = AIR
    if dims == (9, 6, 5):
        cells[3, 2:4, 1:3] = SOLID
    b = _rhs(cells, rng)
    q, report = solve_poisson_mg(cells, g, b, tol=1e-10, max_iter=100)
    assert report.converged
    if (cells == FLUID).any():
        a, fluid = poisson_matrix(cells, g)
        q_ref = spla.spsolve(a.tocsc(), b[tuple(fluid.T)])
        np.testing.assert_allclose(q[tuple(fluid.T)], q_ref, rtol=1e-8, atol=1e-12)


def test_a_closed_box_full_of_fluid_and_a_cell_shut_in_by_solid(rng):
    # no air: the matrix is singular, q is known up to a constant (b sums to 0); a fluid
    # cell walled in by solid has no equation (b 0 there) and keeps q = 0
    g = mac_grid([0.0, 0.0, 0.0], [0.3, 0.2, 0.25], 0.01)
    cells = np.full((g.nx, g.ny, g.nz), FLUID, dtype=np.int8)
    cells[10:13, 5:8, 5:8] = SOLID
    cells[11, 6, 6] = FLUID
    region = cells == FLUID
    region[11, 6, 6] = False
    b = np.where(region, rng.normal(0.0, 1.0, cells.shape), 0.0)
    b[region] -= b[region].mean()
    q, report = solve_poisson_mg(cells, g, b, tol=1e-8, max_iter=200)
    assert report.converged and q[11, 6, 6] == 0.0
    assert np.abs(_residual_numpy(cells, g, q, b)).max() <= 1e-8


def test_the_same_bits_for_any_thread_count(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.37, 0.29, 0.23], 0.01)
    cells = _pool(g, 0.5)
    b = _rhs(cells, rng)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        q1, r1 = solve_poisson_mg(cells, g, b, tol=1e-8, max_iter=100)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        q2, r2 = solve_poisson_mg(cells, g, b, tol=1e-8, max_iter=100)
    finally:
        numba.set_num_threads(before)
    assert r1 == r2 and q1.tobytes() == q2.tobytes()


def test_bad_arguments_are_refused():
    g = mac_grid([0.0, 0.0, 0.0], [0.2, 0.2, 0.2], 0.05)
    cells = np.full((g.nx, g.ny, g.nz), FLUID, dtype=np.int8)
    b = np.zeros(cells.shape)
    with pytest.raises(ValueError, match="extra_diag"):
        solve_poisson_mg(cells, g, b, tol=1e-6, max_iter=10, extra_diag=-np.ones(cells.shape))
    with pytest.raises(ValueError, match="extra_diag"):
        solve_poisson_mg(cells, g, b, tol=1e-6, max_iter=10, extra_diag=np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="grid"):
        solve_poisson_mg(cells[:-1], g, b, tol=1e-6, max_iter=10)


def test_far_fewer_iterations_than_mic0_on_a_larger_grid(rng):
    # a dam break's first projection (gravity on every face, the walls and the floor
    # stopping it) on a 64 x 64 x 24 grid: MIC(0)'s count grows with the grid, the V-cycle's
    # hardly at all
    from hybridfluid.solver.flip import PAD
    from hybridfluid.solver.flip.projection import divergence

    g = mac_grid([0.0, 0.0, 0.0], [1.0, 1.0, 0.375], 1.0 / 64)
    cells = np.full((g.nx, g.ny, g.nz), AIR, dtype=np.int8)
    cells[: int(0.4 * g.nx), : int(0.8 * g.ny), :] = FLUID
    u = np.zeros(g.face_shape(0))
    w = np.zeros(g.face_shape(2))
    v = np.full(g.face_shape(1), -9.81 / 60)
    v[:, PAD, :] = v[:, PAD + g.ny, :] = 0.0
    v += rng.normal(0.0, 0.01, v.shape)  # a little noise: not one smooth mode only
    div = np.zeros(cells.shape)
    divergence(u, v, w, g, div)
    b = -div
    _, mic = solve_poisson(cells, g, b, tol=1e-6, max_iter=2000)
    _, mg = solve_poisson_mg(cells, g, b, tol=1e-6, max_iter=200)
    fluid = int((cells == FLUID).sum())
    print(f"{fluid} fluid cells: MIC(0)-PCG {mic.iterations}, MG-PCG {mg.iterations} iterations")
    assert mic.converged and mg.converged
    assert 3 * mg.iterations <= mic.iterations, (mic, mg)


def _band_numpy(cells, width):
    """Whether a cell that is not fluid, or outside the box, lies within ``width`` cells on
    each axis: every shift of the labels padded with solid, NumPy."""
    n = cells.shape
    pad = np.pad(cells != FLUID, width, constant_values=True)
    near = np.zeros(n, dtype=bool)
    for a in range(2 * width + 1):
        for b in range(2 * width + 1):
            for c in range(2 * width + 1):
                near |= pad[a : a + n[0], b : b + n[1], c : c + n[2]]
    return near


@pytest.mark.parametrize("dims", [(9, 7, 5), (2, 3, 1), (16, 1, 4)])
@pytest.mark.parametrize("width", [1, 2])
def test_the_boundary_band_and_the_coarsening_against_numpy(rng, dims, width):
    # the kernels' shifted ranges of the flat labels (the band) and one pass over the fine
    # cells (the coarse labels, the extra diagonal's sums in the children's order)
    from hybridfluid.solver.flip.multigrid import _coarsen, _near_boundary

    cells = rng.choice(np.array([AIR, FLUID, FLUID, FLUID, SOLID], dtype=np.int8), dims)
    assert np.array_equal(_near_boundary(cells, width) != 0, _band_numpy(cells, width))
    extra = rng.random(dims)
    coarse_shape = tuple((d + 1) // 2 for d in dims)
    coarse = np.full(coarse_shape, -1, dtype=np.int8)
    coarse_extra = np.full(coarse_shape, np.nan)
    _coarsen(cells, extra, coarse, coarse_extra)
    for ci in np.ndindex(coarse_shape):
        kids = tuple(slice(2 * c, 2 * c + 2) for c in ci)
        labels = cells[kids].ravel()
        expect = FLUID if FLUID in labels else AIR if AIR in labels else SOLID
        assert coarse[ci] == expect
        e = 0.0
        for lab, x in zip(labels, extra[kids].ravel(), strict=True):
            e += x if lab == FLUID else 0.0
        assert coarse_extra[ci] == (e / 8.0 if expect == FLUID else 0.0)
