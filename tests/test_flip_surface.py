"""The FLIP/APIC solver's liquid level set (issue 14, in progress): the union of the
particles' spheres against a brute force over every particle and cell, the same bits for
any order of the particles, the closed-form values on a lattice, and a pool built from
particles whose ghost-fluid pressure puts the surface where the level set does."""

from __future__ import annotations

import numpy as np
import pytest

from hybridfluid.solver.flip import PAD, mac_grid
from hybridfluid.solver.flip.projection import FLUID, mark_cells, project
from hybridfluid.solver.flip.surface import PHI_CAP_CELLS, liquid_phi


def _centres(g):
    idx = np.stack(np.meshgrid(np.arange(g.nx), np.arange(g.ny), np.arange(g.nz), indexing="ij"))
    lo = np.array([g.lo_x, g.lo_y, g.lo_z])[:, None, None, None]
    h = np.array([g.hx, g.hy, g.hz])[:, None, None, None]
    return lo + (idx + 0.5) * h


def _brute_phi(pos, g, radius):
    """min over every particle of |x - x_p| - r at every cell centre, capped: O(N cells)."""
    x = _centres(g).reshape(3, -1)
    d = np.sqrt(((x[:, :, None] - pos[:, None, :]) ** 2).sum(axis=0)).min(axis=1) - radius
    cap = PHI_CAP_CELLS * max(g.hx, g.hy, g.hz)
    return np.minimum(d, cap).reshape(g.nx, g.ny, g.nz)


def _lattice(lo, hi, spacing):
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi, strict=True)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), 0).reshape(3, -1)
    return np.ascontiguousarray(x)


def test_the_level_set_matches_a_brute_force_over_every_particle_and_cell(rng):
    g = mac_grid([-0.1, 0.0, 0.05], [0.3, 0.25, 0.35], 0.02)
    pos = np.ascontiguousarray(rng.uniform([0.0, 0.02, 0.1], [0.15, 0.12, 0.2], (400, 3)).T)
    radius = 0.008
    phi = np.zeros((g.nx, g.ny, g.nz))
    liquid_phi(pos, g, radius, phi)
    ref = _brute_phi(pos, g, radius)
    np.testing.assert_allclose(phi, ref, rtol=1e-13, atol=1e-15)
    cap = PHI_CAP_CELLS * max(g.hx, g.hy, g.hz)
    # both signs and the cap are there: the test sees the inside, the band and far away
    assert (phi < 0).sum() > 50 and (phi == cap).sum() > 100
    assert ((phi > 0) & (phi < cap)).sum() > 100


def test_the_level_set_is_the_same_bits_for_any_order_of_the_particles(rng):
    g = mac_grid([0.0, 0.0, 0.0], [0.2, 0.2, 0.2], 0.02)
    pos = np.ascontiguousarray(rng.uniform(0.03, 0.17, (3, 2000)))
    a = np.zeros((g.nx, g.ny, g.nz))
    b = np.zeros_like(a)
    liquid_phi(pos, g, 0.01, a)
    liquid_phi(np.ascontiguousarray(pos[:, rng.permutation(pos.shape[1])]), g, 0.01, b)
    assert np.array_equal(a, b)


def test_the_level_set_of_a_lattice_has_its_closed_form_values():
    # 8 particles a cell (spacing s = h/2) filling the box's lower half, radius s: a cell
    # centre inside lies sqrt(3)/2 s from its 8 nearest particles; the first cell above the
    # top layer (half a spacing below the fill height) sqrt(1.5^2 + 0.5) s from its 4
    g = mac_grid([0.0, 0.0, 0.0], [0.2, 0.2, 0.2], 0.02)
    s = g.hx / 2
    depth = 5 * g.hy
    pos = _lattice([0.0, 0.0, 0.0], [0.2, depth, 0.2], s)
    phi = np.zeros((g.nx, g.ny, g.nz))
    liquid_phi(pos, g, s, phi)
    np.testing.assert_allclose(phi[:, :5, :], (np.sqrt(3) / 2 - 1) * s, rtol=1e-12)
    np.testing.assert_allclose(phi[:, 5, :], (np.sqrt(2.75) - 1) * s, rtol=1e-12)
    np.testing.assert_allclose(phi[:, 6, :], (np.sqrt(3.5**2 + 0.5) - 1) * s, rtol=1e-12)
    cap = PHI_CAP_CELLS * g.hx
    assert np.all(phi[:, 7:, :] == cap)  # beyond the cap: (sqrt(5.5^2 + 0.5) - 1) s > 2 h


def test_a_pool_of_particles_with_the_ghost_fluid_has_its_surface_near_the_level_sets():
    # particles (8 a cell) fill a tank to H, half way through a cell: the top cell holds
    # one layer below its centre. With phi from the particles (radius: the spacing s) the
    # ghost fluid puts q = 0 at the linear zero of phi between that cell's centre, on H
    # (phi = (sqrt(3)/2 - 1) s), and the next (phi = (sqrt(2.5^2 + 0.5) - 1) s): theta =
    # 0.077 of a cell above H, against a whole cell without it (the surface on the air
    # cell's centre). The union of spheres itself crosses zero 0.1 to 0.25 cells above H.
    g = mac_grid([0.0, 0.0, 0.0], [0.2, 0.3, 0.2], 0.02)
    s = g.hy / 2
    depth = 6.5 * g.hy
    pos = _lattice([0.0, 0.0, 0.0], [0.2, depth, 0.2], s)
    cells = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
    mark_cells(pos, g, cells)
    phi = np.zeros((g.nx, g.ny, g.nz))
    liquid_phi(pos, g, s, phi)
    assert np.all(phi[cells == FLUID] < 0)
    dt, grav = 1e-2, 9.81
    y = (np.arange(g.ny) + 0.5) * g.hy
    n = 7
    assert np.all(cells[:, :n, :] == FLUID) and not np.any(cells[:, n:, :] == FLUID)
    shift = {}
    for name, level_set in (("ghost fluid", phi), ("air-cell surface", None)):
        u = np.zeros(g.face_shape(0))
        w = np.zeros(g.face_shape(2))
        v = np.full(g.face_shape(1), -dt * grav)
        q, report = project(cells, g, u, v, w, tol=1e-10, max_iter=500, phi=level_set)
        assert report.converged
        assert np.abs(v[PAD : PAD + g.nx, PAD : PAD + n + 1, PAD : PAD + g.nz]).max() < 1e-8
        # q = dt g (surface - y): the surface's height above H, in cells, from every cell
        surface = q[:, :n, :] / (dt * grav) + y[None, :n, None]
        assert np.ptp(surface) < 1e-9  # linear in depth
        shift[name] = float((surface.mean() - depth) / g.hy)
    print(
        f"pool of particles, surface half way through a cell: the pressure's surface "
        f"{shift['ghost fluid']:.3f} cells above the fill height with the ghost fluid, "
        f"{shift['air-cell surface']:.3f} without"
    )
    pc, pa = np.sqrt(3) / 2 - 1, np.sqrt(6.75) - 1
    assert shift["ghost fluid"] == pytest.approx(pc / (pc - pa), rel=1e-8)
    assert shift["air-cell surface"] == pytest.approx(1.0, rel=1e-8)
