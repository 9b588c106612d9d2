"""The FLIP/APIC transfers on the Numba backend: particles sorted by MAC cell, the
particle-to-grid transfer as a gather, the grid-to-particle transfer.

Quadratic B-splines (Jiang et al. 2015, sec. 5; Steffen et al. 2008): at a coordinate s in
node units, the three nodes ``base = floor(s - 1/2)``, ``base + 1``, ``base + 2`` get
``(3/2 - f)^2 / 2``, ``3/4 - (f - 1)^2``, ``(f - 1/2)^2 / 2`` with ``f = s - base``: they sum
to one and reproduce linear functions, so sum_i w_ip (x_i - x_p) = 0 and APIC's
D_p = h^2 / 4 per axis.

**Particle to grid, APIC**, per component a (faces normal to a):
m_i = sum_p w_ip m, u_i = sum_p w_ip m (v_pa + c_pa . (x_i - x_p)) / m_i. Written as a
*gather*: every face node loops over the particles of the cells its support reaches (4 x 3
x 3 cells for a node of its own axis' faces), in slot order. No two threads write one node
and each node's sum has one order: the same bits for any thread count, no atomics. The
serial scatter :func:`p2g_scatter` sums each node in the same slot order with the same
arithmetic, so it gives the same bits, and it is faster: one component at 50k particles
8.1 ms against the gather's 70 ms on 2 threads, 32 against 284 ms at 200k (load ~1.3;
``benchmarks/bench_flip_transfers.py``). The gather evaluates every candidate of 36 cells
per node; the scatter, 27 nodes per particle. The substep uses the scatter.

**Grid to particle**: v_pa = sum_i w_ip u_i and c_pa = D^-1 sum_i w_ip u_i (x_i - x_p),
D^-1 = diag(4 / h_b^2) (APIC's affine vector of component a: the row a of C_p).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .mac import PAD, MacGrid

__all__ = ["g2p", "p2g", "p2g_all", "p2g_scatter", "sort_by_cell"]


@njit(cache=True, nogil=True, inline="always")
def _weights(s):
    """(base node, w0, w1, w2): the quadratic B-spline at coordinate ``s`` (node units)."""
    base = int(np.floor(s - 0.5))
    f = s - base
    a = 1.5 - f
    b = f - 1.0
    c = f - 0.5
    return base, 0.5 * a * a, 0.75 - b * b, 0.5 * c * c


@njit(cache=True, nogil=True, inline="always")
def _weight_at(s, node):
    """The B-spline weight of ``node`` at coordinate ``s`` (0 outside its support)."""
    base, w0, w1, w2 = _weights(s)
    d = node - base
    if d == 0:
        return w0
    if d == 1:
        return w1
    if d == 2:
        return w2
    return 0.0 * w0


@njit(cache=True, nogil=True, inline="always")
def _cell(x, lo, h, n):
    return min(max(int(np.floor((x - lo) / h)), 0), n - 1)


@njit(cache=True, nogil=True)
def sort_by_cell(pos, g, order, start):
    """Counting sort of the particles (``pos`` (3, N)) by MAC cell, x fastest: ``order[k]``
    is the particle in slot k (each cell in particle order), ``start[c]:start[c + 1]`` the
    slots of cell c (``start`` has n_cells + 1 entries). Positions outside the box count in
    the nearest cell."""
    n = pos.shape[1]
    cell = np.empty(n, dtype=np.int64)
    start[:] = 0
    for p in range(n):
        cx = _cell(pos[0, p], g.lo_x, g.hx, g.nx)
        cy = _cell(pos[1, p], g.lo_y, g.hy, g.ny)
        cz = _cell(pos[2, p], g.lo_z, g.hz, g.nz)
        c = (cz * g.ny + cy) * g.nx + cx
        cell[p] = c
        start[c + 1] += 1
    for c in range(start.shape[0] - 1):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    for p in range(n):
        c = cell[p]
        order[fill[c]] = p
        fill[c] += 1


@njit(cache=True, nogil=True, inline="always")
def _cells_reached(node, off, n):
    """The cells whose particles can reach face node ``node`` (grid index) along an axis
    where the nodes sit ``off`` cells from the faces (0 on its own axis, 1/2 on the others):
    coordinates s in [node - 3/2, node + 3/2), clamped to the grid (first > last: none)."""
    c_lo = max(int(np.floor(node - 1.5 + off)), 0)
    c_hi = min(int(np.floor(node + 1.5 + off)), n - 1)
    return c_lo, c_hi


@njit(cache=True, nogil=True, parallel=True)
def p2g(axis, pos, vel, aff, mass, start, g: MacGrid, u, m):
    """APIC particle-to-grid of component ``axis`` into ``u`` and ``m`` (the stored face
    arrays, :meth:`MacGrid.face_shape`): ``pos`` (3, N) sorted by cell (:func:`sort_by_cell`,
    ``start`` its cell starts), ``vel`` (N) the component, ``aff`` (3, N) its affine vector
    (zeros: PIC), ``mass`` one particle's mass. Nodes no particle reaches get m = 0, u = 0."""
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    sx, sy, sz = u.shape
    for q in prange(sx * sy * sz):
        i = q // (sy * sz)
        r = q - i * (sy * sz)
        j = r // sz
        k = r - j * sz
        gi, gj, gk = i - PAD, j - PAD, k - PAD
        x_i = g.lo_x + (gi + ox) * g.hx
        y_i = g.lo_y + (gj + oy) * g.hy
        z_i = g.lo_z + (gk + oz) * g.hz
        x_lo, x_hi = _cells_reached(gi, ox, g.nx)
        y_lo, y_hi = _cells_reached(gj, oy, g.ny)
        z_lo, z_hi = _cells_reached(gk, oz, g.nz)
        acc_m = 0.0
        acc_p = 0.0
        if x_lo <= x_hi:
            for cz in range(z_lo, z_hi + 1):
                for cy in range(y_lo, y_hi + 1):
                    row = (cz * g.ny + cy) * g.nx
                    for p in range(start[row + x_lo], start[row + x_hi + 1]):
                        dx = x_i - pos[0, p]
                        dy = y_i - pos[1, p]
                        dz = z_i - pos[2, p]
                        w = (
                            _weight_at((pos[0, p] - g.lo_x) / g.hx - ox, gi)
                            * _weight_at((pos[1, p] - g.lo_y) / g.hy - oy, gj)
                            * _weight_at((pos[2, p] - g.lo_z) / g.hz - oz, gk)
                        )
                        if w != 0.0:
                            wm = w * mass
                            acc_m += wm
                            lin = aff[0, p] * dx + aff[1, p] * dy + aff[2, p] * dz
                            acc_p += wm * (vel[p] + lin)
        m[i, j, k] = acc_m
        u[i, j, k] = acc_p / acc_m if acc_m > 0.0 else 0.0


@njit(cache=True, nogil=True, parallel=True)
def g2p(axis, pos, u, g: MacGrid, vel, aff):
    """Grid-to-particle of component ``axis`` from the stored face array ``u``: ``vel`` (N)
    the interpolated component, ``aff`` (3, N) APIC's affine vector D^-1 sum w u (x_i - x_p)."""
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    dx2 = 4.0 / (g.hx * g.hx)
    dy2 = 4.0 / (g.hy * g.hy)
    dz2 = 4.0 / (g.hz * g.hz)
    for p in prange(pos.shape[1]):
        px, py, pz = pos[0, p], pos[1, p], pos[2, p]
        bx, wx0, wx1, wx2 = _weights((px - g.lo_x) / g.hx - ox)
        by, wy0, wy1, wy2 = _weights((py - g.lo_y) / g.hy - oy)
        bz, wz0, wz1, wz2 = _weights((pz - g.lo_z) / g.hz - oz)
        wx = (wx0, wx1, wx2)
        wy = (wy0, wy1, wy2)
        wz = (wz0, wz1, wz2)
        v = 0.0
        cx = 0.0
        cy = 0.0
        cz = 0.0
        for c in range(3):
            z_i = g.lo_z + (bz + c + oz) * g.hz
            for b in range(3):
                y_i = g.lo_y + (by + b + oy) * g.hy
                wyz = wy[b] * wz[c]
                for a in range(3):
                    x_i = g.lo_x + (bx + a + ox) * g.hx
                    wu = wx[a] * wyz * u[bx + a + PAD, by + b + PAD, bz + c + PAD]
                    v += wu
                    cx += wu * (x_i - px)
                    cy += wu * (y_i - py)
                    cz += wu * (z_i - pz)
        vel[p] = v
        aff[0, p] = cx * dx2
        aff[1, p] = cy * dy2
        aff[2, p] = cz * dz2


@njit(cache=True, nogil=True)
def p2g_scatter(axis, pos, vel, aff, mass, g: MacGrid, u, m):
    """:func:`p2g` as a serial scatter: each particle, in slot order, adds to its 27 nodes.
    Every node then sums its particles in slot order, as the gather does, with the same
    arithmetic: the same bits, with no parallelism (for the measurement the issue asks;
    ``u`` and ``m`` are overwritten)."""
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    mu = np.zeros_like(u)
    m[:] = 0.0
    for p in range(pos.shape[1]):
        sx = (pos[0, p] - g.lo_x) / g.hx - ox
        sy = (pos[1, p] - g.lo_y) / g.hy - oy
        sz = (pos[2, p] - g.lo_z) / g.hz - oz
        bx, wx0, wx1, wx2 = _weights(sx)
        by, wy0, wy1, wy2 = _weights(sy)
        bz, wz0, wz1, wz2 = _weights(sz)
        wx = (wx0, wx1, wx2)
        wy = (wy0, wy1, wy2)
        wz = (wz0, wz1, wz2)
        for c in range(3):
            gk = bz + c
            z_i = g.lo_z + (gk + oz) * g.hz
            for b in range(3):
                gj = by + b
                y_i = g.lo_y + (gj + oy) * g.hy
                for a in range(3):
                    gi = bx + a
                    x_i = g.lo_x + (gi + ox) * g.hx
                    # the weights _weight_at gives the gather for these nodes
                    w = wx[a] * wy[b] * wz[c]
                    if w != 0.0:
                        dx = x_i - pos[0, p]
                        dy = y_i - pos[1, p]
                        dz = z_i - pos[2, p]
                        wm = w * mass
                        lin = aff[0, p] * dx + aff[1, p] * dy + aff[2, p] * dz
                        m[gi + PAD, gj + PAD, gk + PAD] += wm
                        mu[gi + PAD, gj + PAD, gk + PAD] += wm * (vel[p] + lin)
    for i in range(u.shape[0]):
        for j in range(u.shape[1]):
            for k in range(u.shape[2]):
                u[i, j, k] = mu[i, j, k] / m[i, j, k] if m[i, j, k] > 0.0 else 0.0


@njit(cache=True, nogil=True, parallel=True)
def p2g_all(pos, vel, aff, mass, g: MacGrid, u0, u1, u2, m0, m1, m2):
    """:func:`p2g_scatter` of the three components at once, one component a thread (they
    write different arrays: the same bits as three calls). ``vel`` (3, N), ``aff`` (3, 3, N)
    in slot order."""
    us = (u0, u1, u2)
    ms = (m0, m1, m2)
    for axis in prange(3):
        p2g_scatter(axis, pos, vel[axis], aff[axis], mass, g, us[axis], ms[axis])


@njit(cache=True, nogil=True, parallel=True)
def _gather(order, pos, vel, ids, affine, apic, xs, vs, aff, out_ids):
    """Row k of the float64 work arrays from row ``order[k]`` of the buffers (the state's
    dtype): positions, velocities, APIC's affine matrices (0 unless ``apic``), particle
    ids."""
    for k in prange(order.shape[0]):
        i = order[k]
        for a in range(3):
            xs[a, k] = pos[a, i]
            vs[a, k] = vel[a, i]
            for c in range(3):
                aff[a, c, k] = affine[a, c, i] if apic else 0.0
        out_ids[k] = ids[i]


class Stages:
    """The FLIP/APIC substep over the Numba backend's sorted buffers: the particles of the
    current buffers (the state at a call's first substep) are sorted by MAC cell, moved by
    one :class:`~hybridfluid.solver.flip.step.Pipeline` run in float64, and written into
    the other buffer set in the state's dtype, which becomes current. ``ids`` are the
    particle ids of the current buffers' rows."""

    def __init__(self, backend, geometry) -> None:
        # step.py imports this module's kernels: its Pipeline is imported when used
        from .step import Pipeline

        self._pipeline = Pipeline
        self.backend = backend
        self.geometry = geometry
        self.pipe = None
        self.ids = np.zeros(0, dtype=np.int64)

    def substep(self, params, g: MacGrid, dt: float, affine: np.ndarray, spacing: float):
        """Advance the current particles by ``dt`` on grid ``g`` (``affine``: their APIC
        matrices in the current buffers' order); returns the
        :class:`~hybridfluid.solver.flip.step.StepOut` (the new affine matrices in the new
        order, the solves' reports). Fills the backend's ``p`` (Pa, from the grid) and
        ``rho`` (from the particles on the grid) in the new order."""
        from .step import extrapolation_layers

        b = self.backend
        if self.pipe is None or self.pipe.g != g:
            geo = self.geometry
            self.pipe = self._pipeline(g, geo.boxes, geo.spheres, surface="density")
        src, dst = b.sort_source()
        order = self.pipe.order(src.pos)
        n = len(order)
        xs, vs, aff = np.empty((3, n)), np.empty((3, n)), np.empty((3, 3, n))
        apic = params.flip_transfer == "apic"
        # FLIP's particles carry no affine matrix
        _gather(order, src.pos, src.vel, src.ids, affine, apic, xs, vs, aff, dst.ids)
        rho0 = params.rest_density
        out = self.pipe.run(
            xs,
            vs,
            aff,
            rho0 * spacing**3,
            dt,
            params.gravity,
            apic=apic,
            blend=params.flip_blend,
            tol=params.flip_tolerance,
            max_iter=params.flip_max_iterations,
            layers=extrapolation_layers(params.flip_cfl),
            rho0=rho0,
            volume=params.flip_volume_correction,
            outputs=True,
            pressure_solver=params.flip_pressure_solver,
        )
        dst.pos[...] = xs
        dst.vel[...] = out.vel
        b.set_current(dst)
        self.ids = dst.ids.copy()
        b.p[...] = out.p
        b.rho[...] = out.rho
        return out
