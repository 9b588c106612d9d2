"""The Numba CPU backend: work buffers and the stages of one step, by name.

Inside a step the particles live in sorted work buffers (sorted by grid cell for memory
locality, re-sorted every substep); :meth:`NumbaBackend.finish` writes them back, in stable
particle order, into the :class:`~hybridfluid.state.ParticleState` the user sees.
"""

from __future__ import annotations

import numpy as np

from ..grid import GridSpec, counting_sort, make_grid
from ..state import ParticleState
from . import numba_accurate, numba_pbf, numba_walls
from . import numba_kernels as k

__all__ = ["NumbaBackend"]


class _Buffers:
    """One set of sorted particle arrays."""

    def __init__(self, n: int, dtype: np.dtype) -> None:
        self.pos = np.zeros((3, n), dtype=dtype)
        self.vel = np.zeros((3, n), dtype=dtype)
        self.ids = np.zeros(n, dtype=np.int64)


class NumbaBackend:
    """Stages ``bin``, ``density``, ``pressure``, ``forces``, ``integrate`` (WCSPH) and
    ``pbf_predict_bin``, ``pbf_project``, ``pbf_velocity``, ``pbf_pressure`` (PBF) on the CPU.

    One instance serves one particle count and precision (the simulation makes a new one on
    reset). Call :meth:`begin` before the substeps of a step and :meth:`finish` after them.
    """

    name = "numba"

    def __init__(self, n: int, dtype: np.dtype) -> None:
        self.n = n
        self.dtype = np.dtype(dtype)
        self._a = _Buffers(n, self.dtype)
        self._b = _Buffers(n, self.dtype)
        self._identity = np.arange(n, dtype=np.int64)
        self.rho = np.zeros(n, dtype=self.dtype)
        self.inv_rho = np.zeros(n, dtype=self.dtype)
        self.p = np.zeros(n, dtype=self.dtype)
        self.p_rho2 = np.zeros(n, dtype=self.dtype)
        self.acc = np.zeros((3, n), dtype=self.dtype)
        self.perm = np.zeros(n, dtype=np.int64)
        self.cell = np.zeros(n, dtype=np.int64)
        self._cell_of = np.zeros(n, dtype=np.int64)
        self._by_id = np.zeros(n, dtype=np.int64)
        self._grid_key: tuple | None = None
        self.grid: GridSpec | None = None
        self.start = np.zeros(1, dtype=np.uint32)
        self._fill = np.zeros(1, dtype=np.uint32)
        self.cur: _Buffers | None = None
        self._state: ParticleState | None = None
        self._pbf: _PBFBuffers | None = None  # allocated by the first PBF step
        self._bnd: _BoundaryParticles | None = None  # set by the accurate solver

    def f(self, value: float) -> np.floating:
        """A scalar in the state's float type (keeps float32 loops in float32)."""
        return self.dtype.type(value)

    # --- the stages ------------------------------------------------------------------------

    def begin(self, state: ParticleState) -> None:
        """Start a step from the user-visible state."""
        self._state = state
        self.cur = None

    def _ensure_grid(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """The grid follows h and the box: rebuilt whenever either changed."""
        key = (float(h), *map(float, lo), *map(float, hi))
        if key != self._grid_key:
            self.grid = make_grid(lo, hi, h)
            self._grid_key = key
            if self.start.shape[0] != self.grid.n_cells + 1:
                self.start = np.zeros(self.grid.n_cells + 1, dtype=np.uint32)
                self._fill = np.zeros(self.grid.n_cells, dtype=np.uint32)

    def _source_and_destination(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, _Buffers]:
        """(positions, velocities, ids) to sort from, and the buffer set to sort into."""
        if self.cur is None:
            return self._state.pos, self._state.vel, self._identity, self._a
        dst = self._b if self.cur is self._a else self._a
        return self.cur.pos, self.cur.vel, self.cur.ids, dst

    def _sort_by_cell(self, pos: np.ndarray, ids: np.ndarray) -> None:
        """Counting-sort rows ``pos`` (particle ids ``ids``) by cell, each cell in id order:
        ``perm``, ``cell`` and ``start`` (see :func:`hybridfluid.grid.counting_sort`)."""
        k.counting_sort(
            pos,
            ids,
            self.grid,
            self.start,
            self.perm,
            self.cell,
            self._cell_of,
            self._fill,
            self._by_id,
        )

    def bin(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Counting-sort the particles into cells of edge >= h and reorder every array by
        cell. The grid follows h and the box: it is rebuilt whenever either changed."""
        self._ensure_grid(h, lo, hi)
        src_pos, src_vel, src_ids, dst = self._source_and_destination()
        self._sort_by_cell(src_pos, src_ids)
        k.gather(self.perm, src_pos, src_vel, src_ids, dst.pos, dst.vel, dst.ids)
        self.cur = dst

    def density(self, c: k.DensityConsts) -> None:
        """Density summation (and 1/rho) of the sorted particles."""
        k.density_summation(
            self.cur.pos, self.start, self.cell, self.grid, c, self.rho, self.inv_rho
        )

    def pressure(self, eos: str, rest_density: float, stiffness: float, clamp: bool) -> None:
        """Pressure from density by the named equation of state; ``stiffness`` is k for
        'ideal' and B = rho0 c0^2 / 7 for 'tait'."""
        fn = {"ideal": k.pressure_ideal, "tait": k.pressure_tait}[eos]
        fn(
            self.rho,
            self.inv_rho,
            self.f(rest_density),
            self.f(stiffness),
            bool(clamp),
            self.p,
            self.p_rho2,
        )

    def forces(self, c: k.ForceConsts) -> None:
        """Pressure, viscosity and gravity accelerations into ``acc``."""
        k.forces(
            self.cur.pos,
            self.cur.vel,
            self.inv_rho,
            self.p_rho2,
            self.start,
            self.cell,
            self.grid,
            c,
            self.acc,
        )

    def wall_density(
        self, lo: np.ndarray, hi: np.ndarray, h: float, rest_density: float, spacing: float
    ) -> None:
        """Add the density of the regions beyond the walls (see :mod:`.numba_walls`)."""
        F, _ = numba_walls.wall_tables(round(spacing / h, 6))
        numba_walls.wall_density(
            self.cur.pos, lo, hi, 1.0 / h, rest_density, F, self.rho, self.inv_rho
        )

    def wall_pressure(
        self, lo: np.ndarray, hi: np.ndarray, h: float, rest_density: float, spacing: float
    ) -> None:
        """Add the walls' pressure force, mirrored from each particle's own pressure."""
        F, G = numba_walls.wall_tables(round(spacing / h, 6))
        numba_walls.wall_pressure_force(
            self.cur.pos, lo, hi, 1.0 / h, rest_density, F, G, self.p, self.inv_rho, self.acc
        )

    def max_speed2(self) -> float:
        """Largest |v|^2 of the current particles."""
        vel = self._state.vel if self.cur is None else self.cur.vel
        return float(k.max_norm2(vel))

    def max_accel2(self) -> float:
        """Largest |a|^2 from the last force stage."""
        return float(k.max_norm2(self.acc))

    def integrate(self, dt: float, w: k.WallConsts, limit: float) -> tuple[float, int]:
        """Advance velocities and positions by dt with the wall force; returns (largest
        |v|^2, count of particles non-finite or faster than ``limit``)."""
        vmax2, bad = k.integrate(
            self.cur.pos, self.cur.vel, self.acc, self.f(dt), w, self.f(limit * limit)
        )
        return float(vmax2), int(bad)

    # --- the accurate solver (see numba_accurate) ---------------------------------------------

    def set_boundary(self, positions: np.ndarray) -> None:
        """The static boundary particles, (M, 3) m (sorted by cell at the next step)."""
        self._bnd = _BoundaryParticles(np.asarray(positions, dtype=self.dtype), self.dtype)

    def _boundary(self) -> _BoundaryParticles:
        """The boundary particles sorted on the current grid (re-sorted when it changed)."""
        bnd = self._bnd
        if bnd.grid_key != self._grid_key:
            bnd.sort(self.grid)
            bnd.grid_key = self._grid_key
        return bnd

    def accurate_density(self, h: float, m_w: float, per: np.ndarray, size: np.ndarray) -> None:
        """Wendland density of the sorted fluid over fluid and boundary neighbours."""
        bnd = self._boundary()
        numba_accurate.density(
            self.cur.pos, self.start, self.cell, bnd.pos, bnd.start, self.grid, per, size,
            float(h), float(m_w), self.rho, self.inv_rho,
        )  # fmt: skip

    def accurate_boundary(
        self, h, grav, eos_tait, rest_density, stiffness, clamp, per, size
    ) -> None:
        """The boundary particles' pressure (p/rho^2) and no-slip velocity from the fluid."""
        bnd = self._boundary()
        numba_accurate.boundary_state(
            bnd.pos, bnd.cell, self.cur.pos, self.cur.vel, self.rho, self.p, self.start,
            self.grid, per, size, float(h), grav, bool(eos_tait), float(rest_density),
            float(stiffness), bool(clamp), bnd.p, bnd.p_rho2, bnd.vel,
        )  # fmt: skip

    def accurate_forces(
        self, h, m_c, model, alpha_c, mu, lap_c, grav, rest_density, per, size
    ) -> None:
        """Pressure, viscosity and gravity accelerations into ``acc``."""
        bnd = self._boundary()
        numba_accurate.forces(
            self.cur.pos, self.cur.vel, self.inv_rho, self.p_rho2, self.start, self.cell,
            bnd.pos, bnd.vel, bnd.p_rho2, float(rest_density), bnd.start, self.grid, per,
            size, float(h), float(m_c), int(model), float(alpha_c), float(mu), float(lap_c),
            grav, self.acc,
        )  # fmt: skip

    def accurate_integrate(
        self, dt, lo, hi, per, reach, k_wall, damp, boxes, spheres, margin, limit
    ) -> tuple[float, int, int]:
        """Advance by dt (see :func:`numba_accurate.integrate`); returns (largest |v|^2,
        count of bad particles, count of particles the clamp or a guard put back)."""
        vmax2, bad, guarded = numba_accurate.integrate(
            self.cur.pos, self.cur.vel, self.acc, float(dt), lo, hi, per, float(reach),
            float(k_wall), float(damp), boxes, spheres, float(margin), float(limit * limit),
        )  # fmt: skip
        return float(vmax2), int(bad), int(guarded)

    # --- Position Based Fluids (see numba_pbf) ------------------------------------------------

    def pbf_predict_bin(self, dt: float, c, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Predict x* = x + dt (v + dt g) and bin the particles by x* (counting sort, then
        reorder): the start-of-step positions go to ``cur.pos``, x* to the projection's
        buffer. The neighbourhood found here serves every projection pass of the step."""
        if self._pbf is None:
            self._pbf = _PBFBuffers(self.n, self.dtype)
        w = self._pbf
        self._ensure_grid(h, lo, hi)
        src_pos, src_vel, src_ids, dst = self._source_and_destination()
        numba_pbf.pbf_predict(src_pos, src_vel, self.f(dt), c, w.xs_src)
        self._sort_by_cell(w.xs_src, src_ids)
        numba_pbf.gather_pbf(self.perm, src_pos, src_ids, w.xs_src, c, dst.pos, dst.ids, w.xs)
        self.cur = dst

    def pbf_project(
        self,
        c,
        iterations: int,
        dt: float,
        lo: np.ndarray,
        hi: np.ndarray,
        h: float,
        spacing: float,
    ) -> None:
        """``iterations`` Jacobi projections of the density constraint on x*; the last also
        writes v = (x* - x) / dt into ``cur.vel``."""
        w = self._pbf
        F, G = numba_walls.wall_tables(round(spacing / h, 6))
        inv_h = 1.0 / h
        for it in range(iterations):
            numba_pbf.pbf_lambda(
                w.xs,
                self.start,
                self.cell,
                self.grid,
                c,
                lo,
                hi,
                inv_h,
                F,
                G,
                self.rho,
                self.inv_rho,
                w.lam,
                w.lam_sum,
                it == 0,
            )
            numba_pbf.pbf_delta(
                w.xs,
                w.lam,
                self.start,
                self.cell,
                self.grid,
                c,
                lo,
                hi,
                inv_h,
                F,
                G,
                w.xs2,
                self.cur.pos,
                self.cur.vel,
                self.f(1.0 / dt),
                it == iterations - 1,
            )
            w.xs, w.xs2 = w.xs2, w.xs

    def pbf_velocity(
        self,
        c,
        xsph_c: float,
        vorticity_epsilon: float,
        dt: float,
        lo: np.ndarray,
        hi: np.ndarray,
        h: float,
        spacing: float,
    ) -> None:
        """XSPH viscosity and (if epsilon > 0) vorticity confinement on the new velocities;
        the density at the final positions; then x = x*."""
        w = self._pbf
        F, G = numba_walls.wall_tables(round(spacing / h, 6))
        vort = vorticity_epsilon > 0.0
        numba_pbf.pbf_xsph(
            w.xs,
            self.cur.vel,
            self.inv_rho,
            self.start,
            self.cell,
            self.grid,
            c,
            self.f(xsph_c),
            lo,
            hi,
            1.0 / h,
            F,
            G,
            vort,
            w.vel2,
            w.rho2,
            w.omega,
            w.omega_mag,
        )
        if vort:
            numba_pbf.pbf_vorticity(
                w.xs,
                w.omega,
                w.omega_mag,
                self.inv_rho,
                self.start,
                self.cell,
                self.grid,
                c,
                self.f(dt * vorticity_epsilon),
                w.vel2,
            )
        cur = self.cur
        cur.vel, w.vel2 = w.vel2, cur.vel
        cur.pos, w.xs = w.xs, cur.pos
        self.rho, w.rho2 = w.rho2, self.rho

    def pbf_pressure(self, rest_density: float, dt: float) -> None:
        """p_i = -rho0 sum_passes lambda_i / dt^2: the pressure whose force
        -dt^2 grad p / rho would move the particle as the projections did (matching
        delta_p = m/rho0 sum_j (lambda_i + lambda_j) gradW with the WCSPH pressure force)."""
        np.multiply(self._pbf.lam_sum, self.f(-rest_density / (dt * dt)), out=self.p)

    def speed_check(self, limit: float) -> tuple[float, int]:
        """(largest |v|^2, count of particles non-finite or faster than ``limit``)."""
        vmax2, bad = numba_pbf.speed_check(self.cur.vel, self.f(limit * limit))
        return float(vmax2), int(bad)

    def finish(self) -> None:
        """Write the sorted arrays back into the state, in stable particle order."""
        st = self._state
        if self.cur is not None:
            k.scatter_back(
                self.cur.ids,
                self.cur.pos,
                self.cur.vel,
                self.rho,
                self.p,
                st.pos,
                st.vel,
                st.rho,
                st.p,
            )
        self.cur = None

    def abandon(self) -> None:
        """Drop the work of the current step (after a blow-up): the state keeps the last
        good values."""
        self.cur = None

    # --- pointer forcing (on the user-visible state, between steps) ---------------------------

    def pointer_hit(self, state: ParticleState, origin, direction, radius: float) -> float:
        """Ray parameter of the nearest particle within radius of the ray (inf if none)."""
        return float(k.pointer_hit(state.pos, origin, direction, self.f(radius)))

    def pointer_push(
        self, state: ParticleState, origin, direction, radius, t_lo, t_hi, velocity
    ) -> int:
        """Set the velocity of the particles near the ray segment; returns their count."""
        return int(
            k.pointer_push(
                state.pos,
                state.vel,
                origin,
                direction,
                self.f(radius),
                self.f(t_lo),
                self.f(t_hi),
                velocity,
            )
        )


class _BoundaryParticles:
    """Static boundary particles: positions sorted by cell (per grid), their cell starts,
    and the pressure and velocity the fluid gives them each substep."""

    def __init__(self, positions: np.ndarray, dtype: np.dtype) -> None:
        self.src = np.ascontiguousarray(positions.T)  # (3, M)
        m = self.src.shape[1]
        self.pos = self.src.copy()
        self.cell = np.zeros(m, dtype=np.int64)
        self.start = np.zeros(1, dtype=np.uint32)
        self.p = np.zeros(m, dtype=dtype)
        self.p_rho2 = np.zeros(m, dtype=dtype)
        self.vel = np.zeros((3, m), dtype=dtype)
        self.grid_key: tuple | None = None

    def sort(self, grid: GridSpec) -> None:
        m = self.src.shape[1]
        self.start = np.zeros(grid.n_cells + 1, dtype=np.uint32)
        perm = np.zeros(m, dtype=np.int64)
        scratch = [np.zeros(m, dtype=np.int64) for _ in range(2)]
        fill = np.zeros(grid.n_cells, dtype=np.uint32)
        ids = np.arange(m, dtype=np.int64)
        counting_sort(
            self.src, ids, grid, self.start, perm, self.cell, scratch[0], fill, scratch[1]
        )
        self.pos = np.ascontiguousarray(self.src[:, perm])


class _PBFBuffers:
    """The work arrays of the PBF step (sorted order): x* and its Jacobi twin, x* in the
    source order (to sort by), lambda and its sum over the passes, the XSPH output, the
    final density, the vorticity."""

    def __init__(self, n: int, dtype: np.dtype) -> None:
        self.xs = np.zeros((3, n), dtype=dtype)
        self.xs2 = np.zeros((3, n), dtype=dtype)
        self.xs_src = np.zeros((3, n), dtype=dtype)
        self.vel2 = np.zeros((3, n), dtype=dtype)
        self.lam = np.zeros(n, dtype=dtype)
        self.lam_sum = np.zeros(n, dtype=dtype)
        self.rho2 = np.zeros(n, dtype=dtype)
        self.omega = np.zeros((3, n), dtype=dtype)
        self.omega_mag = np.zeros(n, dtype=dtype)
