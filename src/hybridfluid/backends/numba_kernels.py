"""The CPU backend's kernels: each stage of the step as a Numba kernel.

All kernels are ``cache=True`` (compiled once per precision, then loaded from disk),
``nogil=True`` (the viewer steps the simulation in a thread) and, where the work is per
particle, ``parallel=True``. Constants travel as NamedTuple records of the state's own float
type, so one cached compile serves every particle count and no float32 loop is promoted to
float64 by a Python literal.

Why the loops look as they do (measured on the project's 2-core machines):
- struct of arrays (one contiguous array per component) lets the inner loops vectorise;
- particles are sorted by cell every step, so neighbours are near in memory;
- ``start`` is uint32: the inner loop index is then unsigned, Numba emits no negative-index
  wraparound and LLVM vectorises the loop;
- the inner loops are branch-free (masked by ``max(h - r, 0)``), so they vectorise;
- the kernel variables are dimensionless (r^2/h^2, 1 - r/h): in metres, (h^2 - r^2)^3 near the
  edge of the support underflows float32 into denormals, which are ~100x slower;
- ``fastmath`` allows reassociation (needed to vectorise the sums) but NOT 'nnan'/'ninf':
  the blow-up detector must still see NaN and inf.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..grid import counting_sort

__all__ = [
    "DensityConsts",
    "ForceConsts",
    "WallConsts",
    "density_summation",
    "forces",
    "gather",
    "integrate",
    "max_norm2",
    "pointer_push",
    "pointer_hit",
    "pressure_ideal",
    "pressure_tait",
    "scatter_back",
    "counting_sort",
]

FASTMATH = {"reassoc", "contract", "arcp", "nsz"}


class DensityConsts(NamedTuple):
    """``inv_h2`` = 1/h^2; ``m_poly6`` = particle mass x 315/(64 pi h^3), so that
    m W_poly6(r) = m_poly6 (1 - r^2/h^2)^3."""

    inv_h2: float
    m_poly6: float


class ForceConsts(NamedTuple):
    """Constants of the force loop (all in the state's float type). With s = r/h,
    gradW_spiky = -45/(pi h^6) h^2 (1 - s)^2 x_ij/r and lapW_visc = 45/(pi h^6) h (1 - s)."""

    inv_h2: float
    r_min2: float
    """Floor of r^2/h^2 so that a particle's own term divides by no zero (its x_ij is 0)."""
    m_spiky: float
    """particle mass x 45/(pi h^6) x h (the other h of h^2 cancels against
    x_ij/r = x_ij/(h s))."""
    mu_m_visc: float
    """viscosity x particle mass x 45/(pi h^6) x h."""
    gx: float
    gy: float
    gz: float


class WallConsts(NamedTuple):
    """Box walls: low and high corners, contact distance, penalty stiffness and damping."""

    lo_x: float
    lo_y: float
    lo_z: float
    hi_x: float
    hi_y: float
    hi_z: float
    reach: float
    """Contact distance (h/4): closer than this to a wall, the penalty force acts."""
    stiffness: float
    """1/s^2."""
    damping: float
    """1/s."""
    margin: float
    """Positions are clamped to [lo + margin, hi - margin]: no particle ever leaves the box."""


@njit(cache=True, nogil=True, parallel=True)
def gather(perm, src_pos, src_vel, src_id, dst_pos, dst_vel, dst_id):
    """dst[k] = src[perm[k]] for positions, velocities and particle ids."""
    n = perm.shape[0]
    for k in prange(n):
        i = perm[k]
        for a in range(3):
            dst_pos[a, k] = src_pos[a, i]
            dst_vel[a, k] = src_vel[a, i]
        dst_id[k] = src_id[i]


@njit(cache=True, nogil=True, parallel=True)
def scatter_back(ids, pos, vel, rho, p, out_pos, out_vel, out_rho, out_p):
    """out[ids[k]] = in[k]: return sorted arrays to stable particle order."""
    n = ids.shape[0]
    for k in prange(n):
        i = ids[k]
        for a in range(3):
            out_pos[a, i] = pos[a, k]
            out_vel[a, i] = vel[a, k]
        out_rho[i] = rho[k]
        out_p[i] = p[k]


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
    zero = c.inv_h2 - c.inv_h2
    one = zero + 1
    for i in prange(n):
        xi = x[i]
        yi = y[i]
        zi = z[i]
        ci = cell[i]
        acc = zero
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                row = ci + dz * nxy + dy * nx
                for j in range(start[row - 1], start[row + 2]):
                    x_ij = xi - x[j]
                    y_ij = yi - y[j]
                    z_ij = zi - z[j]
                    q = max(one - (x_ij * x_ij + y_ij * y_ij + z_ij * z_ij) * c.inv_h2, zero)
                    acc += q * q * q
        r = c.m_poly6 * acc
        rho[i] = r
        inv_rho[i] = one / r


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def pressure_ideal(rho, inv_rho, rest_density, k, clamp, p, p_rho2):
    """p = k (rho - rho0), the deck's ideal-gas equation of state; optionally clamped at 0.
    Also writes p / rho^2, the form the pressure force uses."""
    zero = k - k
    for i in prange(rho.shape[0]):
        val = k * (rho[i] - rest_density)
        val = max(val, zero) if clamp else val
        p[i] = val
        p_rho2[i] = val * inv_rho[i] * inv_rho[i]


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def pressure_tait(rho, inv_rho, rest_density, B, clamp, p, p_rho2):
    """p = B ((rho/rho0)^7 - 1), B = rho0 c0^2 / 7 (Tait; Becker & Teschner 2007).
    Also writes p / rho^2, the form the pressure force uses."""
    zero = B - B
    one = zero + 1
    inv = one / rest_density
    for i in prange(rho.shape[0]):
        r = rho[i] * inv
        r2 = r * r
        r7 = r2 * r2 * r2 * r
        val = B * (r7 - one)
        val = max(val, zero) if clamp else val
        p[i] = val
        p_rho2[i] = val * inv_rho[i] * inv_rho[i]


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
    zero = c.inv_h2 - c.inv_h2
    one = zero + 1
    for i in prange(n):
        xi = x[i]
        yi = y[i]
        zi = z[i]
        vxi = vx[i]
        vyi = vy[i]
        vzi = vz[i]
        pi = p_rho2[i]
        ci = cell[i]
        fpx = zero
        fpy = zero
        fpz = zero
        fvx = zero
        fvy = zero
        fvz = zero
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                row = ci + dz * nxy + dy * nx
                for j in range(start[row - 1], start[row + 2]):
                    x_ij = xi - x[j]
                    y_ij = yi - y[j]
                    z_ij = zi - z[j]
                    s2 = max((x_ij * x_ij + y_ij * y_ij + z_ij * z_ij) * c.inv_h2, c.r_min2)
                    inv_s = one / np.sqrt(s2)
                    q = max(one - s2 * inv_s, zero)  # 1 - r/h, 0 outside the support
                    inv_rho_j = inv_rho[j]
                    # pressure: -gradW_spiky_ij ~ (1 - r/h)^2 x_ij / (r/h)
                    sp = (pi + p_rho2[j]) * q * q * inv_s
                    fpx += sp * x_ij
                    fpy += sp * y_ij
                    fpz += sp * z_ij
                    # viscosity: lapW_visc_ij ~ (1 - r/h)
                    sv = inv_rho_j * q
                    fvx += sv * (vx[j] - vxi)
                    fvy += sv * (vy[j] - vyi)
                    fvz += sv * (vz[j] - vzi)
        kp = c.m_spiky
        kv = c.mu_m_visc * inv_rho[i]
        acc[0, i] = kp * fpx + kv * fvx + c.gx
        acc[1, i] = kp * fpy + kv * fvy + c.gy
        acc[2, i] = kp * fpz + kv * fvz + c.gz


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


@njit(cache=True, nogil=True, parallel=True)
def max_norm2(vec):
    """max_i |vec_i|^2 of a (3, N) array (NaN-free input assumed; NaN is caught elsewhere)."""
    n = vec.shape[1]
    out = vec.dtype.type(0)
    for i in prange(n):
        out = max(out, vec[0, i] ** 2 + vec[1, i] ** 2 + vec[2, i] ** 2)
    return out


@njit(cache=True, nogil=True, parallel=True)
def pointer_hit(pos, origin, direction, radius):
    """Smallest ray parameter t >= 0 of a particle within ``radius`` of the ray (inf if none)."""
    n = pos.shape[1]
    r2 = radius * radius
    best = np.inf
    for i in prange(n):
        wx = pos[0, i] - origin[0]
        wy = pos[1, i] - origin[1]
        wz = pos[2, i] - origin[2]
        t = wx * direction[0] + wy * direction[1] + wz * direction[2]
        d2 = wx * wx + wy * wy + wz * wz - t * t
        if t >= 0.0 and d2 < r2:
            best = min(best, t)
    return best


@njit(cache=True, nogil=True, parallel=True)
def pointer_push(pos, vel, origin, direction, radius, t_lo, t_hi, velocity):
    """Give every particle within ``radius`` of the ray, at ray parameter t in [t_lo, t_hi],
    the forced velocity. Returns how many were pushed."""
    n = pos.shape[1]
    r2 = radius * radius
    count = 0
    for i in prange(n):
        wx = pos[0, i] - origin[0]
        wy = pos[1, i] - origin[1]
        wz = pos[2, i] - origin[2]
        t = wx * direction[0] + wy * direction[1] + wz * direction[2]
        d2 = wx * wx + wy * wy + wz * wz - t * t
        if t >= t_lo and t <= t_hi and d2 < r2:
            vel[0, i] = velocity[0]
            vel[1, i] = velocity[1]
            vel[2, i] = velocity[2]
            count += 1
    return count
