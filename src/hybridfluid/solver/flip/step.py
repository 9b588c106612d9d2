"""One FLIP/APIC substep on the Numba backend's kernels, as the solver will run it (issue
14, in progress; the solver class and its registration are still to come):

    sort by cell -> APIC particle-to-grid -> gravity -> mark cells -> project (MIC(0)-PCG)
    -> extrapolate into air -> ghost nodes -> grid-to-particle -> RK2 advection

The particle-to-grid transfer is the serial scatter, one component a thread: measured 8x
faster than the parallel gather, with the same bits (``benchmarks/bench_flip_transfers.py``).

on plain arrays: positions ``pos`` (3, N), velocities ``vel`` (3, N) and APIC's affine
matrices ``aff`` (3, 3, N) (row a: component a's affine vector), all float64, updated in
place in particle order.
"""

from __future__ import annotations

import numpy as np

from .advection import advect, extrapolate, fill_ghosts, known_faces
from .mac import MacGrid
from .numba import g2p, p2g_all, sort_by_cell
from .projection import SolveReport, mark_cells, project

__all__ = ["EXTRAPOLATION_LAYERS", "substep"]

EXTRAPOLATION_LAYERS = 3
"""Face layers the grid velocity is extended into air: the B-spline stencil (1.5 cells) of
a particle in a fluid cell plus the midpoint rule's half step at a CFL of a cell."""


def substep(
    pos: np.ndarray,
    vel: np.ndarray,
    aff: np.ndarray,
    mass: float,
    g: MacGrid,
    dt: float,
    gravity,
    *,
    tol: float,
    max_iter: int,
) -> SolveReport:
    """Advance the particles by ``dt`` (in place); returns the pressure solve's report."""
    n = pos.shape[1]
    order = np.zeros(n, dtype=np.int64)
    start = np.zeros(g.n_cells + 1, dtype=np.int64)
    sort_by_cell(pos, g, order, start)
    xs = np.ascontiguousarray(pos[:, order])
    faces = [np.zeros(g.face_shape(axis)) for axis in range(3)]
    masses = [np.zeros(g.face_shape(axis)) for axis in range(3)]
    vs = np.ascontiguousarray(vel[:, order])
    p2g_all(xs, vs, np.ascontiguousarray(aff[:, :, order]), mass, g, *faces, *masses)
    for axis, u in enumerate(faces):
        u += dt * float(gravity[axis])
    cells = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
    mark_cells(xs, g, cells)
    _, report = project(cells, g, *faces, tol=tol, max_iter=max_iter)
    for axis, u in enumerate(faces):
        known = np.zeros(u.shape, dtype=np.int8)
        known_faces(cells, axis, known)
        extrapolate(u, known, EXTRAPOLATION_LAYERS)
        fill_ghosts(u, axis, g)
    v_new = np.zeros((3, n))
    a_new = np.zeros((3, 3, n))
    for axis, u in enumerate(faces):
        g2p(axis, xs, u, g, v_new[axis], a_new[axis])
    advect(xs, *faces, g, dt)
    pos[:, order] = xs
    vel[:, order] = v_new
    aff[:, :, order] = a_new
    return report
