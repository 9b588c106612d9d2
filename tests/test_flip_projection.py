"""The FLIP/APIC pressure projection (issue 14, in progress): the MIC(0)-PCG solve against
a direct sparse solve of the same system, the divergence left below the tolerance, a
resting pool under gravity held by a hydrostatic pressure, the ghost-fluid free surface
(its extra diagonal against a brute force, the solve against a direct one, a pool whose
surface lies between cell centres held by the exact hydrostatic pressure)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from flip_reference import poisson_matrix
from hybridfluid.solver.flip import PAD, mac_grid
from hybridfluid.solver.flip.projection import (
    AIR,
    FLUID,
    SOLID,
    THETA_MIN,
    divergence,
    ghost_fluid_diagonal,
    mark_cells,
    mic0_factor,
    project,
    solve_poisson,
)


def _random_velocities(g, rng):
    return [rng.normal(0.0, 1.0, g.face_shape(a)) for a in range(3)]


def _blob(g):
    """Fluid in a sphere in the box's lower half, plus a slab on the floor; air elsewhere."""
    idx = np.stack(np.meshgrid(np.arange(g.nx), np.arange(g.ny), np.arange(g.nz), indexing="ij"))
    c = (idx + 0.5) / np.array([g.nx, g.ny, g.nz])[:, None, None, None]
    sphere = ((c[0] - 0.5) ** 2 + (c[1] - 0.45) ** 2 + (c[2] - 0.5) ** 2) < 0.3**2
    return np.where(sphere | (c[1] < 0.2), FLUID, AIR).astype(np.int8)


def test_mark_cells_marks_the_cells_holding_particles():
    g = mac_grid([0, 0, 0], [1, 1, 1], 0.25)
    pos = np.array([[0.1, 0.6], [0.1, 0.9], [0.1, 0.3]])
    cells = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
    mark_cells(pos, g, cells)
    assert cells[0, 0, 0] == FLUID and cells[2, 3, 1] == FLUID and cells.sum() == 2 * FLUID


def test_the_solve_matches_a_direct_sparse_solve_and_leaves_no_divergence(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.5, 0.4, 0.3], 0.025)
    cells = _blob(g)
    u, v, w = _random_velocities(g, rng)
    # the walls' faces carry no flow before the right-hand side is taken
    u[PAD, :, :] = u[PAD + g.nx, :, :] = 0.0
    v[:, PAD, :] = v[:, PAD + g.ny, :] = 0.0
    w[:, :, PAD] = w[:, :, PAD + g.nz] = 0.0
    div0 = np.zeros((g.nx, g.ny, g.nz))
    divergence(u, v, w, g, div0)
    q, report = project(cells, g, u, v, w, tol=1e-9, max_iter=500)
    assert report.converged and report.residual <= 1e-9
    assert 0 < report.iterations < 150, report  # MIC(0): far fewer than the 3,840 cells
    a, fluid = poisson_matrix(cells, g)
    q_ref = spla.spsolve(a.tocsc(), -div0[tuple(fluid.T)])
    np.testing.assert_allclose(q[tuple(fluid.T)], q_ref, rtol=1e-6, atol=1e-9 * np.abs(q_ref).max())
    div = np.zeros_like(div0)
    divergence(u, v, w, g, div)
    assert np.abs(div[cells == FLUID]).max() <= 1e-9
    assert np.abs(div0[cells == FLUID]).max() > 10.0  # there was divergence to remove


def test_a_resting_pool_under_gravity_is_held_by_a_hydrostatic_pressure():
    # water 0.2 m deep in a 0.4 m tank: after gravity's dt g on every face the projection
    # must bring the fluid back to rest with q = dt p / rho = dt g (depth below the free
    # surface, which lies on the first air cell's centre)
    g = mac_grid([0.0, 0.0, 0.0], [0.3, 0.4, 0.2], 0.02)
    cells = np.full((g.nx, g.ny, g.nz), AIR, dtype=np.int8)
    depth_cells = 10
    cells[:, :depth_cells, :] = FLUID
    dt, grav = 1e-2, 9.81
    u = np.zeros(g.face_shape(0))
    w = np.zeros(g.face_shape(2))
    v = np.full(g.face_shape(1), -dt * grav)
    q, report = project(cells, g, u, v, w, tol=1e-10, max_iter=500)
    assert report.converged
    P = PAD
    v_fluid = v[P : P + g.nx, P + 1 : P + depth_cells, P : P + g.nz]  # faces inside the pool
    assert np.abs(v_fluid).max() < 1e-8
    y = (np.arange(depth_cells) + 0.5) * g.hy
    surface = (depth_cells + 0.5) * g.hy
    expected = dt * grav * (surface - y)
    np.testing.assert_allclose(q[0, :depth_cells, 0], expected, rtol=1e-7)


def test_a_solve_that_runs_out_of_iterations_says_so(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.5, 0.4, 0.3], 0.025)
    cells = _blob(g)
    u, v, w = _random_velocities(g, rng)
    _, report = project(cells, g, u, v, w, tol=1e-12, max_iter=3)
    assert not report.converged and report.iterations == 3 and report.residual > 1e-12


@pytest.mark.parametrize("cell", [0.05, 0.025])
def test_mic0_keeps_the_iterations_low_as_the_grid_refines(rng, cell):
    # a report, and a bound: CG without a preconditioner needs O(n) iterations for this
    # Poisson problem; MIC(0) O(n^(1/3)) in practice
    g = mac_grid([0.0, 0.0, 0.0], [0.5, 0.4, 0.3], cell)
    cells = _blob(g)
    u, v, w = _random_velocities(g, rng)
    _, report = project(cells, g, u, v, w, tol=1e-8, max_iter=1000)
    fluid = int((cells == FLUID).sum())
    print(f"cell {cell}: {fluid} fluid cells, {report.iterations} iterations")
    assert report.converged and report.iterations < 4 * fluid ** (1 / 3) + 20


def _factor(precon, cells, g, extra=None):
    """L = F E^-1 + E (Bridson 2015, 5.3) as a dense matrix over the fluid cells, in the
    factor's x-fastest order: F the strict lower triangle of A, E = diag(1 / precon)."""
    a, fluid = poisson_matrix(cells, g, extra)
    order = np.lexsort((fluid[:, 0], fluid[:, 1], fluid[:, 2]))  # k, then j, then i
    a = a.toarray()[np.ix_(order, order)]
    e = 1.0 / precon[tuple(fluid[order].T)]
    lower = np.tril(a, -1)
    return lower / e[None, :] + np.diag(e), a


def test_the_incomplete_cholesky_factor_matches_the_matrix_on_its_pattern():
    # tau = 0 is IC(0): L L^T equals A wherever A is nonzero; tau = 1 (full MIC) keeps A's
    # row sums instead (sigma 0: no safeguard)
    g = mac_grid([0.0, 0.0, 0.0], [0.3, 0.25, 0.2], 0.05)
    cells = _blob(g)
    lo, a = _factor(mic0_factor(cells, g, tau=0.0, sigma=0.0), cells, g)
    m = lo @ lo.T
    pattern = a != 0
    np.testing.assert_allclose(m[pattern], a[pattern], rtol=1e-12)
    assert np.abs(m[~pattern]).max() > 0  # the dropped fill-in is really dropped
    lo, a = _factor(mic0_factor(cells, g, tau=1.0, sigma=0.0), cells, g)
    np.testing.assert_allclose((lo @ lo.T).sum(axis=1), a.sum(axis=1), rtol=1e-10, atol=1e-8)


def test_the_incomplete_cholesky_factor_takes_the_ghost_fluids_full_diagonal(rng):
    # with an extra diagonal (the ghost fluid's), IC(0) matches A + diag(extra) on its
    # pattern: the diagonal the factor used is the full one
    g = mac_grid([0.0, 0.0, 0.0], [0.3, 0.25, 0.2], 0.05)
    cells = _blob(g)
    extra = np.where(cells == FLUID, rng.uniform(0.0, 3000.0, cells.shape), 0.0)
    precon = mic0_factor(cells, g, tau=0.0, sigma=0.0, extra_diag=extra)
    lo, a = _factor(precon, cells, g, extra)
    pattern = a != 0
    np.testing.assert_allclose((lo @ lo.T)[pattern], a[pattern], rtol=1e-12)
    lo0, _ = _factor(mic0_factor(cells, g, tau=0.0, sigma=0.0), cells, g)
    assert np.abs(np.diag(lo) - np.diag(lo0)).max() > 1.0  # the extra term changed it


def _ghost_fluid_brute(cells, g, phi):
    """The ghost fluid's extra diagonal by NumPy, from the definition."""
    extra = np.zeros(cells.shape)
    inv = (1 / g.hx**2, 1 / g.hy**2, 1 / g.hz**2)
    dims = (g.nx, g.ny, g.nz)
    for c in np.argwhere(cells == FLUID):
        for a in range(3):
            for step in (-1, 1):
                nb = c.copy()
                nb[a] += step
                if not 0 <= nb[a] < dims[a] or cells[tuple(nb)] != AIR:
                    continue
                pc, pa = phi[tuple(c)], phi[tuple(nb)]
                if pc >= 0:
                    theta = THETA_MIN
                elif pa <= 0:
                    theta = 1.0
                else:
                    theta = max(pc / (pc - pa), THETA_MIN)
                extra[tuple(c)] += (1 / theta - 1) * inv[a]
    return extra


def _sphere_phi(g, centre, radius):
    idx = np.stack(np.meshgrid(np.arange(g.nx), np.arange(g.ny), np.arange(g.nz), indexing="ij"))
    h = np.array([g.hx, g.hy, g.hz])[:, None, None, None]
    x = (idx + 0.5) * h
    c = np.asarray(centre, dtype=np.float64)[:, None, None, None]
    return np.sqrt(((x - c) ** 2).sum(axis=0)) - radius


def test_the_ghost_fluid_diagonal_matches_a_brute_force():
    g = mac_grid([0.0, 0.0, 0.0], [0.5, 0.4, 0.3], 0.025)
    phi = _sphere_phi(g, [0.26, 0.19, 0.14], 0.11)
    cells = np.where(phi < 0.0, FLUID, AIR).astype(np.int8)
    cells[0, :, :] = SOLID  # a solid slab: its faces are not air faces
    cells[cells.shape[0] // 2, 0, 0] = FLUID  # a fluid cell with phi > 0: theta = THETA_MIN
    extra = np.zeros(cells.shape)
    ghost_fluid_diagonal(cells, g, phi, extra)
    ref = _ghost_fluid_brute(cells, g, phi)
    np.testing.assert_allclose(extra, ref, rtol=1e-13, atol=0.0)
    assert np.all(extra >= 0.0) and np.all(extra[cells != FLUID] == 0.0)
    assert (extra > 0).sum() > 50  # the sphere's surface cells
    # the lone fluid cell outside the level set: theta = THETA_MIN on its four air faces
    # (the other two are the box's walls)
    lone = extra[cells.shape[0] // 2, 0, 0]
    expected = (1 / THETA_MIN - 1) * (2 / g.hx**2 + 1 / g.hy**2 + 1 / g.hz**2)
    assert lone == pytest.approx(expected, rel=1e-12)


def test_the_ghost_fluid_solve_matches_a_direct_solve_stays_spd_and_leaves_no_divergence(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.3, 0.25, 0.2], 0.025)
    phi = _sphere_phi(g, [0.15, 0.12, 0.1], 0.085)
    cells = np.where(phi < 0.0, FLUID, AIR).astype(np.int8)
    u, v, w = _random_velocities(g, rng)
    u[PAD, :, :] = u[PAD + g.nx, :, :] = 0.0
    v[:, PAD, :] = v[:, PAD + g.ny, :] = 0.0
    w[:, :, PAD] = w[:, :, PAD + g.nz] = 0.0
    div0 = np.zeros((g.nx, g.ny, g.nz))
    divergence(u, v, w, g, div0)
    extra = np.zeros(cells.shape)
    ghost_fluid_diagonal(cells, g, phi, extra)
    a, fluid = poisson_matrix(cells, g, extra)
    dense = a.toarray()
    np.testing.assert_allclose(dense, dense.T, rtol=0, atol=0)
    eig = np.linalg.eigvalsh(dense)
    assert eig.min() > 0.0  # SPD with the extra diagonal
    q, report = project(cells, g, u, v, w, tol=1e-9, max_iter=500, phi=phi)
    print(
        f"ghost fluid, {len(fluid)} fluid cells: {report.iterations} iterations, "
        f"eigenvalues {eig.min():.3g} .. {eig.max():.3g} 1/m^2"
    )
    assert report.converged and report.residual <= 1e-9
    q_ref = spla.spsolve(a.tocsc(), -div0[tuple(fluid.T)])
    np.testing.assert_allclose(q[tuple(fluid.T)], q_ref, rtol=1e-6, atol=1e-9 * np.abs(q_ref).max())
    div = np.zeros_like(div0)
    divergence(u, v, w, g, div)
    assert np.abs(div[cells == FLUID]).max() <= 1e-9
    assert np.abs(div0[cells == FLUID]).max() > 10.0


def _pool(g, depth, dt, grav, phi):
    """A pool of the given depth (m), at rest after gravity's dt g: the projection with the
    level set ``phi`` (None: the surface on the first air cell's centre). Returns (q in the
    pool's column, the largest |v| on the pool's faces, the report)."""
    y = (np.arange(g.ny) + 0.5) * g.hy
    cells = np.broadcast_to(np.where(y < depth, FLUID, AIR)[None, :, None], (g.nx, g.ny, g.nz))
    cells = np.ascontiguousarray(cells, dtype=np.int8)
    u = np.zeros(g.face_shape(0))
    w = np.zeros(g.face_shape(2))
    v = np.full(g.face_shape(1), -dt * grav)
    q, report = project(cells, g, u, v, w, tol=1e-10, max_iter=500, phi=phi)
    n = int((y < depth).sum())
    v_pool = v[PAD : PAD + g.nx, PAD : PAD + n + 1, PAD : PAD + g.nz]  # the surface face too
    return q[:, :n, :], np.abs(v_pool).max(), report


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.7, 0.95])
def test_a_pool_with_its_surface_between_cell_centres_gets_the_exact_hydrostatic_pressure(
    fraction,
):
    # the surface at y = H, a fraction of the way through a cell: the ghost fluid puts q = 0
    # at the level set's zero, so q = dt g (H - y) exactly (the hydrostatic pressure is
    # linear); without it the surface sits on the first air cell's centre, off by up to a
    # cell. phi = y - H, the fluid cells those with phi < 0.
    g = mac_grid([0.0, 0.0, 0.0], [0.3, 0.4, 0.2], 0.02)
    dt, grav = 1e-2, 9.81
    depth = (10 + fraction) * g.hy
    y = (np.arange(g.ny) + 0.5) * g.hy
    phi = np.ascontiguousarray(np.broadcast_to((y - depth)[None, :, None], (g.nx, g.ny, g.nz)))
    errors = {}
    for name, level_set in (("ghost fluid", phi), ("air-cell surface", None)):
        q, v_max, report = _pool(g, depth, dt, grav, level_set)
        assert report.converged and v_max < 1e-8, (name, v_max)
        expected = dt * grav * (depth - y[: q.shape[1]])
        # the error as a shift of the surface, in cells
        errors[name] = float(np.abs(q - expected[None, :, None]).max() / (dt * grav * g.hy))
    print(
        f"surface {fraction} into a cell: hydrostatic error {errors['ghost fluid']:.2g} cells "
        f"(ghost fluid) against {errors['air-cell surface']:.2g} (surface on the air cell)"
    )
    assert errors["ghost fluid"] < 1e-8
    # without it: the first air cell's centre is 1/2 - f (f < 1/2) or 3/2 - f above H
    off = 0.5 - fraction if fraction < 0.5 else 1.5 - fraction
    assert errors["air-cell surface"] == pytest.approx(off, rel=1e-8)


@pytest.mark.parametrize("bad", [-1.0, np.nan, np.inf])
def test_an_extra_diagonal_that_would_break_the_spd_matrix_is_refused(bad):
    g = mac_grid([0.0, 0.0, 0.0], [0.2, 0.2, 0.2], 0.05)
    cells = np.full((g.nx, g.ny, g.nz), FLUID, dtype=np.int8)
    extra = np.zeros(cells.shape)
    extra[1, 2, 3] = bad
    with pytest.raises(ValueError, match="extra_diag"):
        solve_poisson(cells, g, np.ones(cells.shape), tol=1e-8, max_iter=10, extra_diag=extra)
    with pytest.raises(ValueError, match="shape"):
        solve_poisson(cells, g, np.ones(cells.shape), tol=1e-8, max_iter=10, extra_diag=extra[1:])


@pytest.mark.parametrize("solver", ["mic0", "multigrid"])
def test_a_fluid_cell_walled_in_by_solid_keeps_q_zero_and_the_rest_solves(rng, solver):
    # a lone fluid cell with solid on all six sides has no equation (a zero row); MIC(0)
    # once divided by its zero diagonal (ZeroDivisionError)
    from hybridfluid.solver.flip.multigrid import solve_poisson_mg

    solve = {"mic0": solve_poisson, "multigrid": solve_poisson_mg}[solver]
    g = mac_grid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.1)
    cells = np.full((g.nx, g.ny, g.nz), AIR, dtype=np.int8)
    cells[:, :4, :] = FLUID
    cells[6:9, 6:9, 6:9] = SOLID
    cells[7, 7, 7] = FLUID
    b = rng.normal(size=cells.shape)
    b[7, 7, 7] = 0.0
    q, report = solve(cells, g, b, tol=1e-8, max_iter=500)
    assert report.converged and q[7, 7, 7] == 0.0
    A, _ = poisson_matrix(cells, g)  # rows: the fluid cells in C order
    flat = np.flatnonzero(cells.ravel() == FLUID)
    keep = flat != np.ravel_multi_index((7, 7, 7), cells.shape)
    ref = spla.spsolve(A[keep][:, keep].tocsc(), b.ravel()[flat[keep]])
    err = np.abs(q.ravel()[flat[keep]] - ref).max()
    assert err <= 1e-7 * np.abs(ref).max()
