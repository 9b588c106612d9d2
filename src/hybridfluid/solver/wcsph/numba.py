"""WCSPH's kernels on the Numba backend: density summation, the Müller 2003 forces, the
symplectic Euler step with the wall penalty; and :class:`Stages`, the stages the
solver calls over a :class:`~hybridfluid.backends.numba_backend.NumbaBackend`'s buffers.

How the loops are written (struct of arrays, sorted cells, float32 constants, neighbour
windows, branch-free masked inner loops, dimensionless kernel variables, fastmath without
'nnan'/'ninf') is measured and explained in :mod:`hybridfluid.backends.numba_kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ...backends import numba_walls
from ...backends.numba_kernels import (
    FASTMATH,
    N_BLOCKS,
    WINDOW_CAP,
    WINDOW_PAD,
    _grown,
    _slide_window,
)
from ...walls import wall_record
from .consts import DensityConsts, ForceConsts, WallConsts

__all__ = ["Stages", "density_summation", "forces", "integrate"]


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _density_window(b, w0, w1, xi, yi, zi, inv_h2):
    """sum_j (1 - |x_i - x_j|^2 / h^2)_+^3 over window slots [w0, w1); rows of ``b``: x, y, z.
    (The buffer is passed, not row views: views made by the caller for each particle are
    reference-counted on every call, measured at 4 of the kernel's 10 ms at 100k.)"""
    bx, by, bz = b[0], b[1], b[2]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    acc = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        q = max(one - (x_ij * x_ij + y_ij * y_ij + z_ij * z_ij) * inv_h2, zero)
        acc += q * q * q
    return acc


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def density_summation(pos, start, cell, g, c, rho, inv_rho):
    """rho_i = sum_j m W_poly6(|x_i - x_j|, h), the particle's own term included
    (Müller et al. 2003, eq. 3 with the poly6 kernel, eq. 20); also writes 1/rho_i."""
    x = pos[0]
    y = pos[1]
    z = pos[2]
    n = x.shape[0]
    nx = g.nx
    nxy = g.nx * g.ny
    one = x.dtype.type(1)  # not `zero + 1`: an int literal promotes float32 to float64
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    n_blocks = N_BLOCKS
    for blk in prange(n_blocks):
        i = blk * n // n_blocks
        i_hi = (blk + 1) * n // n_blocks
        buf = np.empty((3, WINDOW_CAP), dtype=x.dtype)
        boff = np.zeros(nx + 1, dtype=np.int64)
        state = np.full(3, -1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide_window(
                buf, boff, state, ci, nx, nxy, start, x[i] + far, x, y, z, x, y, z, x, x
            ):
                buf = _grown(buf, boff[state[2]])
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                s = _density_window(buf, w0, w1, x[k], y[k], z[k], c.inv_h2)
                r = c.m_poly6 * s
                rho[k] = r
                inv_rho[k] = one / r
            i = i_end


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _force_window(b, w0, w1, xi, yi, zi, vxi, vyi, vzi, pi, r_min2_m2, inv_h2):
    """The pressure and viscosity sums of one particle over window slots [w0, w1); rows of
    ``b``: x, y, z, vx, vy, vz, p/rho^2, 1/rho. Returns (sum sp x_ij, sum sv (v_j - v_i))."""
    bx, by, bz, bvx, bvy, bvz, bp, bir = b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    fpx = zero
    fpy = zero
    fpz = zero
    fvx = zero
    fvy = zero
    fvz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        # r^2/h^2 + r_min2: the offset keeps the own term (x_ij = 0) finite; added inside the
        # sum it fuses into an FMA, where a max() floor cost a vector op (measured 4 %)
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)  # float32: rsqrtps + one Newton step (fastmath 'arcp')
        q = max(one - s2 * inv_s, zero)  # 1 - r/h, 0 outside the support
        # pressure: -gradW_spiky_ij ~ (1 - r/h)^2 x_ij / (r/h)
        sp = (pi + bp[j]) * q * q * inv_s
        fpx += sp * x_ij
        fpy += sp * y_ij
        fpz += sp * z_ij
        # viscosity: lapW_visc_ij ~ (1 - r/h)
        sv = bir[j] * q
        fvx += sv * (bvx[j] - vxi)
        fvy += sv * (bvy[j] - vyi)
        fvz += sv * (bvz[j] - vzi)
    return fpx, fpy, fpz, fvx, fvy, fvz


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def forces(pos, vel, inv_rho, p_rho2, start, cell, g, c, acc):
    """Acceleration of each particle from pressure, viscosity and gravity:

    a_i = -sum_j m (p_i/rho_i^2 + p_j/rho_j^2) gradW_spiky_ij        (Becker & Teschner 2007)
          + mu/rho_i sum_j m (v_j - v_i)/rho_j lapW_visc_ij + g      (Müller et al. 2003)

    Both sums are antisymmetric in (i, j) once multiplied by m_i, so pair forces cancel and
    momentum is conserved. The pressure term is the symmetric p/rho^2 form rather than the
    deck's m (p_i + p_j)/(2 rho_j): in a resting pool under gravity the latter was measured
    to pump energy in (its velocity RMS grew from 0.1 to 0.6 m/s in 0.3 s, with or without
    walls' help), the p/rho^2 form kept it bounded; it is also the form of the WCSPH paper
    that the Tait equation comes from.
    """
    x = pos[0]
    y = pos[1]
    z = pos[2]
    vx = vel[0]
    vy = vel[1]
    vz = vel[2]
    n = x.shape[0]
    nx = g.nx
    nxy = g.nx * g.ny
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    r_min2_m2 = c.r_min2 / c.inv_h2  # the r^2/h^2 offset, in m^2
    n_blocks = N_BLOCKS
    for blk in prange(n_blocks):
        i = blk * n // n_blocks
        i_hi = (blk + 1) * n // n_blocks
        buf = np.empty((8, WINDOW_CAP), dtype=x.dtype)
        boff = np.zeros(nx + 1, dtype=np.int64)
        state = np.full(3, -1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide_window(
                buf,
                boff,
                state,
                ci,
                nx,
                nxy,
                start,
                x[i] + far,
                x,
                y,
                z,
                vx,
                vy,
                vz,
                p_rho2,
                inv_rho,
            ):
                buf = _grown(buf, boff[state[2]])
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                fpx, fpy, fpz, fvx, fvy, fvz = _force_window(
                    buf,
                    w0,
                    w1,
                    x[k],
                    pos[1, k],
                    pos[2, k],
                    vel[0, k],
                    vel[1, k],
                    vel[2, k],
                    p_rho2[k],
                    r_min2_m2,
                    c.inv_h2,
                )
                kv = c.mu_m_visc * inv_rho[k]
                acc[0, k] = c.m_spiky * fpx + kv * fvx + c.gx
                acc[1, k] = c.m_spiky * fpy + kv * fvy + c.gy
                acc[2, k] = c.m_spiky * fpz + kv * fvz + c.gz
            i = i_end


@njit(cache=True, nogil=True, inline="always")
def _wall_axis(xa, va, lo, hi, w):
    """Penalty acceleration along one axis from its two walls (zero outside contact)."""
    zero = w.reach - w.reach
    a = zero
    pen_lo = w.reach - (xa - lo)
    if pen_lo > zero:
        a += w.stiffness * pen_lo - w.damping * min(va, zero)
    pen_hi = w.reach - (hi - xa)
    if pen_hi > zero:
        a += -w.stiffness * pen_hi - w.damping * max(va, zero)
    return a


@njit(cache=True, nogil=True, inline="always")
def _clamp_axis(pos, vel, a, i, lo, hi):
    """Keep a particle inside [lo, hi] along one axis; a clamped particle loses the velocity
    component that carried it out."""
    xa = pos[a, i]
    if xa < lo:
        pos[a, i] = lo
        if vel[a, i] < 0:
            vel[a, i] = 0
    elif xa > hi:
        pos[a, i] = hi
        if vel[a, i] > 0:
            vel[a, i] = 0


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def integrate(pos, vel, acc, dt, w, limit2):
    """Symplectic Euler with the wall force: v += dt (a + a_wall); x += dt v; then clamp into
    the box. Returns (largest |v|^2, number of particles with a non-finite or too-large
    speed) for the blow-up detector."""
    n = pos.shape[1]
    vmax2 = dt - dt
    bad = 0
    lo_x = w.lo_x + w.margin
    lo_y = w.lo_y + w.margin
    lo_z = w.lo_z + w.margin
    hi_x = w.hi_x - w.margin
    hi_y = w.hi_y - w.margin
    hi_z = w.hi_z - w.margin
    for i in prange(n):
        vx = vel[0, i] + dt * (acc[0, i] + _wall_axis(pos[0, i], vel[0, i], w.lo_x, w.hi_x, w))
        vy = vel[1, i] + dt * (acc[1, i] + _wall_axis(pos[1, i], vel[1, i], w.lo_y, w.hi_y, w))
        vz = vel[2, i] + dt * (acc[2, i] + _wall_axis(pos[2, i], vel[2, i], w.lo_z, w.hi_z, w))
        vel[0, i] = vx
        vel[1, i] = vy
        vel[2, i] = vz
        pos[0, i] += dt * vx
        pos[1, i] += dt * vy
        pos[2, i] += dt * vz
        _clamp_axis(pos, vel, 0, i, lo_x, hi_x)
        _clamp_axis(pos, vel, 1, i, lo_y, hi_y)
        _clamp_axis(pos, vel, 2, i, lo_z, hi_z)
        v2 = vx * vx + vy * vy + vz * vz
        # written so that NaN counts as bad: every comparison with NaN is false
        if not (v2 <= limit2):
            bad += 1
        vmax2 = max(vmax2, v2)
    return vmax2, bad


class Stages:
    """WCSPH's stages over a :class:`~hybridfluid.backends.numba_backend.NumbaBackend`'s
    sorted buffers (the binning and the equation of state are the backend's own)."""

    def __init__(self, backend) -> None:
        self.b = backend

    def density(self, c: DensityConsts) -> None:
        """Density summation (and 1/rho) of the sorted particles."""
        b = self.b
        density_summation(b.cur.pos, b.start, b.cell, b.grid, c, b.rho, b.inv_rho)

    def wall_density(
        self, lo: np.ndarray, hi: np.ndarray, h: float, rest_density: float, spacing: float
    ) -> None:
        """Add the density of the regions beyond the walls (see :mod:`hybridfluid.walls`)."""
        b = self.b
        walls = wall_record(lo, hi, h, spacing)
        numba_walls.wall_density(b.cur.pos, walls, rest_density, b.rho, b.inv_rho)

    def forces(self, c: ForceConsts) -> None:
        """Pressure, viscosity and gravity accelerations into ``acc``."""
        b = self.b
        cur = b.cur
        forces(cur.pos, cur.vel, b.inv_rho, b.p_rho2, b.start, b.cell, b.grid, c, b.acc)

    def wall_pressure(
        self, lo: np.ndarray, hi: np.ndarray, h: float, rest_density: float, spacing: float
    ) -> None:
        """Add the walls' pressure force, mirrored from each particle's own pressure."""
        b = self.b
        walls = wall_record(lo, hi, h, spacing)
        numba_walls.wall_pressure_force(b.cur.pos, walls, rest_density, b.p, b.inv_rho, b.acc)

    def integrate(self, dt: float, w: WallConsts, limit: float) -> tuple[float, int]:
        """Advance velocities and positions by dt with the wall force; returns (largest
        |v|^2, count of particles non-finite or faster than ``limit``)."""
        b = self.b
        vmax2, bad = integrate(b.cur.pos, b.cur.vel, b.acc, b.f(dt), w, b.f(limit * limit))
        return float(vmax2), int(bad)
