"""One FLIP/APIC substep on the Numba kernels, on float64 arrays in cell order:

    sort by cell -> particle-to-grid -> gravity -> mark cells -> project (MIC(0)-PCG)
    -> extrapolate into air -> ghost nodes -> grid-to-particle -> RK2 advection

The particle-to-grid transfer is the serial scatter, one component a thread: measured 8x
faster than the parallel gather, with the same bits (``benchmarks/bench_flip_transfers.py``).

:class:`Pipeline` holds the grid arrays of one MAC grid (allocated once, reused every
substep); :func:`substep` runs one substep on plain arrays in particle order (the tests'
entry). Positions ``pos`` (3, N), velocities ``vel`` (3, N) and APIC's affine matrices
``aff`` (3, 3, N) (row a: component a's affine vector).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .advection import advect, extrapolate, fill_ghosts, known_faces
from .mac import MacGrid
from .numba import g2p, p2g_all, sort_by_cell
from .projection import SolveReport, mark_cells, project

__all__ = ["EXTRAPOLATION_LAYERS", "Pipeline", "StepOut", "extrapolation_layers", "substep"]

EXTRAPOLATION_LAYERS = 3
"""Face layers the grid velocity is extended into air at a CFL of one cell: the B-spline
stencil (1.5 cells) of a particle in a fluid cell plus the midpoint rule's step of a cell
(:func:`extrapolation_layers` for other CFL numbers)."""


def extrapolation_layers(cfl: float) -> int:
    """The face layers to extend the velocity into air when a particle may cross ``cfl``
    cells in a step: its B-spline stencil's reach (2 faces from a fluid cell) plus the step."""
    return 2 + max(1, math.ceil(cfl))


class StepOut(NamedTuple):
    """What :meth:`Pipeline.run` leaves besides the new positions: the new velocities and
    affine matrices (in the order it was given), q = dt p / rho per cell (m^2/s, 0 outside
    the fluid), the cells' labels and the solve's report."""

    vel: np.ndarray
    aff: np.ndarray
    q: np.ndarray
    cells: np.ndarray
    report: SolveReport


class Pipeline:
    """The grid arrays of one MAC grid ``g`` and the stages over them. ``solid`` (nx, ny,
    nz) int8, or None: cells inside obstacles."""

    def __init__(self, g: MacGrid) -> None:
        self.g = g
        self.faces = [np.zeros(g.face_shape(a)) for a in range(3)]
        self.old = [np.zeros(g.face_shape(a)) for a in range(3)]
        self.masses = [np.zeros(g.face_shape(a)) for a in range(3)]
        self.known = [np.zeros(g.face_shape(a), dtype=np.int8) for a in range(3)]
        self.cells = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
        self.start = np.zeros(g.n_cells + 1, dtype=np.int64)

    def order(self, pos: np.ndarray) -> np.ndarray:
        """The particles' order by cell (a stable counting sort: the same order for the
        same positions)."""
        order = np.zeros(pos.shape[1], dtype=np.int64)
        sort_by_cell(pos, self.g, order, self.start)
        return order

    def run(
        self,
        xs: np.ndarray,
        vs: np.ndarray,
        aff: np.ndarray,
        mass: float,
        dt: float,
        gravity,
        *,
        apic: bool = True,
        blend: float = 1.0,
        tol: float,
        max_iter: int,
        layers: int = EXTRAPOLATION_LAYERS,
    ) -> StepOut:
        """One substep on particles in cell order (``xs`` moved in place; ``aff`` read only
        for APIC: FLIP's particles carry none). ``blend``: FLIP's share of the PIC/FLIP blend."""
        g = self.g
        n = xs.shape[1]
        faces, old, known = self.faces, self.old, self.known
        p2g_all(xs, vs, aff, mass, g, *faces, *self.masses)
        if not apic:
            for u, u_old in zip(faces, old, strict=True):
                u_old[...] = u
        for axis, u in enumerate(faces):
            u += dt * float(gravity[axis])
        cells = self.cells
        mark_cells(xs, g, cells)
        q, report = project(cells, g, *faces, tol=tol, max_iter=max_iter)
        for axis, u in enumerate(faces):
            known_faces(cells, axis, known[axis])
            if not apic:
                mask = known[axis].copy()
                extrapolate(old[axis], mask, layers)
                fill_ghosts(old[axis], axis, g)
            extrapolate(u, known[axis], layers)
            fill_ghosts(u, axis, g)
        v_new = np.zeros((3, n))
        a_new = np.zeros((3, 3, n))
        for axis, u in enumerate(faces):
            g2p(axis, xs, u, g, v_new[axis], a_new[axis])
        if not apic:
            # FLIP: the particle's own velocity plus the grid's change, blended with PIC
            change = np.zeros(n)
            scratch = np.zeros((3, n))
            for axis in range(3):
                diff = faces[axis] - old[axis]
                g2p(axis, xs, diff, g, change, scratch)
                v_new[axis] = blend * (vs[axis] + change) + (1.0 - blend) * v_new[axis]
            a_new[...] = 0.0
        advect(xs, *faces, g, dt)
        return StepOut(v_new, a_new, q, cells, report)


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
    """Advance the particles by ``dt`` with APIC (in place, particle order); returns the
    pressure solve's report."""
    pipe = Pipeline(g)
    order = pipe.order(pos)
    xs = np.ascontiguousarray(pos[:, order])
    out = pipe.run(
        xs,
        np.ascontiguousarray(vel[:, order]),
        np.ascontiguousarray(aff[:, :, order]),
        mass,
        dt,
        gravity,
        tol=tol,
        max_iter=max_iter,
    )
    pos[:, order] = xs
    vel[:, order] = out.vel
    aff[:, :, order] = out.aff
    return out.report

