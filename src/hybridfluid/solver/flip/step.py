"""One FLIP/APIC substep on the Numba kernels, on float64 arrays in cell order:

    sort by cell -> particle-to-grid -> gravity -> mark cells -> project (MIC(0)-PCG)
    -> extrapolate into air -> ghost nodes -> grid-to-particle -> RK2 advection

The particle-to-grid transfer is the scatter in parallel over slabs of nodes, the three
components together (:func:`~.numba.p2g_all`): measured 8x faster than the parallel gather,
with the same bits (``benchmarks/bench_flip_transfers.py``).

:class:`Pipeline` holds the grid arrays of one MAC grid (allocated once, reused every
substep); :func:`substep` runs one substep on plain arrays in particle order (the tests'
entry). Positions ``pos`` (3, N), velocities ``vel`` (3, N) and APIC's affine matrices
``aff`` (3, 3, N) (row a: component a's affine vector).
"""

from __future__ import annotations

import math
from time import perf_counter
from typing import NamedTuple

import numpy as np

from .advection import advect, extend_all
from .mac import MacGrid
from .multigrid import solve_poisson_mg
from .numba import g2p, p2g_all, sort_by_cell
from .projection import SolveReport, mark_cells, project, solve_poisson
from .solids import mark_solids, push_out
from .surface import liquid_phi
from .volume import cell_density, correct_volume, to_particles

__all__ = [
    "EXTRAPOLATION_LAYERS",
    "Pipeline",
    "StepBuffers",
    "StepOut",
    "extrapolation_layers",
    "substep",
]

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
    the fluid), the cells' labels, the pressure solve's report and the volume correction's
    (None when it is off); with ``outputs``, the density (kg/m^3, from the particles on the
    grid: with the volume correction, the density it corrected, before its move) and the
    pressure (Pa, the grid's) at the new positions, else None."""

    vel: np.ndarray
    aff: np.ndarray
    q: np.ndarray
    cells: np.ndarray
    report: SolveReport
    volume: SolveReport | None = None
    rho: np.ndarray | None = None
    p: np.ndarray | None = None


class StepBuffers(NamedTuple):
    """Arrays for :meth:`Pipeline.run` to write the particles' outputs into instead of new
    ones (their contents overwritten; the :class:`StepOut` it returns holds them): the
    velocities ``vel`` (3, N) and affine matrices ``aff`` (3, 3, N), the density ``rho`` and
    pressure ``p`` (N, written with ``outputs``). A caller that keeps one run's outputs
    while the next runs passes another set (the Numba stages alternate two): a run never
    reads them, so the same set over again is safe too once its outputs are copied out."""

    vel: np.ndarray
    aff: np.ndarray
    rho: np.ndarray
    p: np.ndarray

    @classmethod
    def empty(cls, n: int) -> StepBuffers:
        """A set for ``n`` particles (float64, uninitialised)."""
        return cls(np.empty((3, n)), np.empty((3, 3, n)), np.empty(n), np.empty(n))


VOLUME_TOLERANCE = 1e-3
"""The volume correction's solve stops when no fluid cell's density ratio rho / rho0 - 1
is off by more than this after the move (to first order)."""

PUSH_MARGIN = 1e-3
"""A particle pushed out of an obstacle lands this fraction of a cell outside its surface."""


SURFACES = ("cells", "density", "spheres")
"""Where the pressure's free surface lies (:class:`Pipeline`'s ``surface``): 'cells', on
the air cells' centres (no ghost fluid); 'density', the ghost fluid's level set 1/2 -
rho / rho0 from the particles' density on the grid (the surface where a cell is half
full; the solver's); 'spheres', the level set of the union of the particles' spheres of
``radius`` (:func:`~.surface.liquid_phi`). Measured in the closed tank of the
flip_hydrostatic case (R = 20, fill height a whole number of cells): the bottom pressure
2.3e-6 % off rho0 g H with 'density', 3.3 % with 'spheres' (radius one spacing: the
distance to spheres is not linear between cell centres, so the interpolated surface sat
0.6 spacing low); a resting pool of 8,000 particles settles to 0.0074 mm/s RMS in 1 s with
'density', 0.5 with 'spheres'."""


class Pipeline:
    """The grid arrays of one MAC grid ``g`` and the stages over them. ``boxes`` (K, 6) and
    ``spheres`` (K, 4): the obstacles (as :class:`~hybridfluid.solver.base.Geometry` holds
    them), solid cells where their centres lie inside, free slip on their faces; particles
    that advection carries into one are put back just outside it. ``surface``: where the
    free surface lies (:data:`SURFACES`; 'density' needs ``rho0`` at :meth:`run`),
    ``radius`` the particles' radius of the 'spheres' surface."""

    def __init__(
        self,
        g: MacGrid,
        boxes: np.ndarray | None = None,
        spheres: np.ndarray | None = None,
        *,
        surface: str = "cells",
        radius: float = 0.0,
    ) -> None:
        if surface not in SURFACES:
            raise ValueError(f"surface {surface!r} is not one of {', '.join(SURFACES)}")
        if surface == "spheres" and not radius > 0:
            raise ValueError(f"the 'spheres' surface needs a particle radius > 0, not {radius}")
        self.surface = surface
        self.g = g
        self.boxes = np.zeros((0, 6)) if boxes is None else np.asarray(boxes, dtype=np.float64)
        self.spheres = (
            np.zeros((0, 4)) if spheres is None else np.asarray(spheres, dtype=np.float64)
        )
        self.radius = float(radius)
        self.solid = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
        mark_solids(g, self.boxes, self.spheres, self.solid)
        self.has_obstacles = bool(len(self.boxes) or len(self.spheres))
        self.domain = (
            np.array([g.lo_x, g.lo_y, g.lo_z]),
            np.array([g.lo_x + g.nx * g.hx, g.lo_y + g.ny * g.hy, g.lo_z + g.nz * g.hz]),
        )
        self.phi = np.zeros((g.nx, g.ny, g.nz))
        self.times: dict[str, float] = {}
        """Wall seconds spent in each stage since the pipeline was built (the benchmarks'
        shares of a step)."""
        self.faces = [np.zeros(g.face_shape(a)) for a in range(3)]
        self.old = [np.zeros(g.face_shape(a)) for a in range(3)]
        self.masses = [np.zeros(g.face_shape(a)) for a in range(3)]
        self.known = [np.zeros(g.face_shape(a), dtype=np.int8) for a in range(3)]
        self.known_old = [np.zeros(g.face_shape(a), dtype=np.int8) for a in range(3)]
        self.cells = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
        self.start = np.zeros(g.n_cells + 1, dtype=np.int64)

    def order(self, pos: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """The rows' order by cell, within a cell by particle id (``ids``: the rows'
        particle ids; None: row i is particle i): the same order for the same particles in
        whatever order the rows come."""
        n = pos.shape[1]
        order = np.zeros(n, dtype=np.int64)
        sort_by_cell(pos, np.arange(n) if ids is None else ids, self.g, order, self.start)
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
        rho0: float | None = None,
        volume: bool = False,
        outputs: bool = False,
        pressure_solver: str = "mic0",
        into: StepBuffers | None = None,
    ) -> StepOut:
        """One substep on particles in cell order (``xs`` moved in place; ``aff`` read only
        for APIC: FLIP's particles carry none). ``blend``: FLIP's share of the PIC/FLIP
        blend. ``volume``: correct the particles' positions toward the rest density
        ``rho0`` after the advection (:func:`~.volume.correct_volume`, particles of
        ``mass``); ``outputs``: the density and pressure at the particles;
        ``pressure_solver``: 'multigrid' (:func:`~.multigrid.solve_poisson_mg`) or 'mic0'
        (:func:`~.projection.solve_poisson`); ``into``: the arrays for the outputs
        (:class:`StepBuffers`; None: new ones)."""
        g = self.g
        n = xs.shape[1]
        faces, old, known = self.faces, self.old, self.known
        t = perf_counter()
        p2g_all(xs, vs, aff, mass, g, *faces, *self.masses)
        if not apic:
            for u, u_old in zip(faces, old, strict=True):
                u_old[...] = u
        for axis, u in enumerate(faces):
            u += dt * float(gravity[axis])
        t = self._lap("particle to grid", t)
        cells = self.cells
        mark_cells(xs, g, cells, self.solid)
        phi = None
        if self.surface == "density":
            # the surface where the particles' density on the grid is half the rest density
            cell_density(xs, mass, g, self.phi)
            self.phi *= -1.0 / rho0
            self.phi += 0.5
            phi = self.phi
        elif self.surface == "spheres":
            liquid_phi(xs, g, self.radius, self.phi)
            phi = self.phi
        t = self._lap("cells and surface", t)
        solve = solve_poisson_mg if pressure_solver == "multigrid" else solve_poisson
        q, report = project(cells, g, *faces, tol=tol, max_iter=max_iter, phi=phi, solve=solve)
        t = self._lap("pressure projection", t)
        # the three components in parallel (extend_all); FLIP's old grid the same way
        if not apic:
            extend_all(cells, *old, *self.known_old, layers, g, self.has_obstacles)
        extend_all(cells, *faces, *known, layers, g, self.has_obstacles)
        t = self._lap("extrapolation", t)
        # g2p writes every entry (FLIP's affine matrices are zeroed below)
        bufs = StepBuffers.empty(n) if into is None else into
        v_new, a_new = bufs.vel, bufs.aff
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
        t = self._lap("grid to particle", t)
        advect(xs, *faces, g, dt)
        t = self._lap("advection", t)
        volume_report = None
        rho_c = None
        if volume:
            mark_cells(xs, g, cells, self.solid)
            rho_c = np.zeros(cells.shape)
            volume_report = correct_volume(
                xs, mass, rho0, g, cells, tol=VOLUME_TOLERANCE, max_iter=max_iter, solve=solve,
                rho=rho_c,
            )  # fmt: skip
        t = self._lap("volume correction", t)
        if self.has_obstacles:
            margin = PUSH_MARGIN * min(g.hx, g.hy, g.hz)
            push_out(xs, self.boxes, self.spheres, margin, domain=self.domain)
        t = self._lap("obstacles", t)
        rho_p = p_p = None
        if outputs:
            if rho_c is None:
                rho_c = np.zeros(cells.shape)
                cell_density(xs, mass, g, rho_c)
            rho_p, p_p = bufs.rho, bufs.p
            to_particles(rho_c, g, xs, rho_p)
            to_particles(q * (rho0 / dt), g, xs, p_p, 0.5)
        self._lap("outputs", t)
        return StepOut(v_new, a_new, q, cells, report, volume_report, rho_p, p_p)

    def _lap(self, stage: str, since: float) -> float:
        """Add the time since ``since`` to ``stage`` in :attr:`times`; returns now."""
        now = perf_counter()
        self.times[stage] = self.times.get(stage, 0.0) + (now - since)
        return now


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
