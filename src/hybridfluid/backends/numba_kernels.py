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


# --- neighbour windows -------------------------------------------------------------------------
#
# The neighbours of a particle in cell (ix, iy, iz) lie in the 27 cells around it: for each
# of the 9 (dy, dz) rows the three x-adjacent cells form one contiguous slot range, but the 9
# ranges are ~22 slots each, too short for a vector loop (LLVM's 8 x 2 = 16-wide loop body
# left most of each range to its scalar remainder). So each thread copies the candidates
# into a private, contiguous *window* buffer and every particle of the cell runs ONE long
# loop over it, rounded up to a multiple of WINDOW_PAD over dummy candidates that contribute
# exactly zero. Measured at 100k particles, 1 thread: forces 30 -> 17.5 ms.
#
# The window is built from *blocks*: block k is the 9 cells (k, iy + dy, iz + dz), and the
# window of cell ix is blocks ix - 1, ix, ix + 1, stored in that order. Cells are visited in
# slot order (x fastest), so the next cell's window is this one's minus its first block plus
# one new block: the buffer slides along the row and each cell copies one block, not three
# (measured: the copy 6.2 -> 2.5 ms, forces 17.5 -> 14 ms at 100k, 1 thread).

WINDOW_PAD = 16
"""Loop length multiple: LLVM vectorises the window loop 8 lanes x 2 interleaved (AVX2
registers), so a multiple of 16 never enters the scalar remainder."""
WINDOW_CAP = 1024
"""Initial window buffer length (8 x 1024 float32 = 32 KiB, within L1), grown when a cell's
neighbourhood needs more."""
N_BLOCKS = 64
"""Equal particle blocks per kernel call: prange splits them statically, so every thread
count up to 64 that divides 64 gets the same number of particles."""


@njit(cache=True, nogil=True, inline="always")
def _copy_chunks(dst, d, src, s, count):
    """dst[d : d + count] = src[s : s + count] for ``count`` a multiple of 8 (indices uint64).

    All eight loads of a chunk come before its eight stores: Numba cannot tell LLVM that
    dst and src do not overlap, and only in this order may LLVM's SLP vectoriser merge them
    into one vector load and one store (an element-wise loop stayed scalar; the window
    fill ran 2.2x faster). Unsigned indices: no negative-index wraparound code.
    """
    one = np.uint64(1)
    for t in range(np.uint64(0), count, np.uint64(8)):
        k = s + t
        a0, a1, a2, a3 = src[k], src[k + one], src[k + 2 * one], src[k + 3 * one]
        a4, a5, a6, a7 = src[k + 4 * one], src[k + 5 * one], src[k + 6 * one], src[k + 7 * one]
        k = d + t
        dst[k], dst[k + one], dst[k + 2 * one], dst[k + 3 * one] = a0, a1, a2, a3
        dst[k + 4 * one], dst[k + 5 * one], dst[k + 6 * one], dst[k + 7 * one] = a4, a5, a6, a7


@njit(cache=True, nogil=True, inline="always")
def _append_block(buf, m, cb, nx, nxy, start, src):
    """Copy the 9 cells ``cb + dz nxy + dy nx`` (the block of x-cell ``cb``) of every array
    in ``src`` to ``buf[:, m:]``; returns the new end. Whole chunks of 8 are copied (the
    overshoot is overwritten by the next cell or the dummies), except at the very end of
    the particle arrays, which cannot be over-read."""
    n = np.uint64(src[0].shape[0])
    seven = np.uint64(7)
    mu = np.uint64(m)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            cc = cb + dz * nxy + dy * nx
            lo = np.uint64(start[cc])
            count = np.uint64(start[cc + 1]) - lo
            count8 = (count + seven) & ~seven
            if lo + count8 <= n:
                for a in range(len(src)):
                    _copy_chunks(buf[a], mu, src[a], lo, count8)
            else:
                for a in range(len(src)):
                    for t in range(count):
                        buf[a, mu + t] = src[a][lo + t]
            mu += count
    return np.int64(mu)


@njit(cache=True, nogil=True, inline="always")
def _slide_window(buf, boff, state, ci, nx, nxy, start, src, far_x):
    """Make ``buf[:, boff[ix - 1] : boff[ix + 2]]`` the window of cell ``ci`` (x-cell ix),
    followed by WINDOW_PAD dummies; returns the buffer (a new one if it had to grow).

    ``state`` = [row of the loaded blocks, first loaded block, end block]; ``boff[k]`` is
    where block k starts. Blocks still loaded are kept; the missing ones are appended. When
    the buffer is full the kept blocks move to its front. Dummies sit at x = ``far_x``
    (1000 h away) with zero p, 1/rho and velocity: every kernel term is exactly 0 there.
    """
    ix = ci % nx
    row = ci - ix
    k_lo = ix - 1
    k_hi = ix + 2
    if row != state[0] or k_lo > state[2]:  # another row, or past the loaded blocks: restart
        state[0] = row
        state[1] = k_lo
        state[2] = k_lo
        boff[k_lo] = 0
    xb = state[2]
    if k_hi <= xb:
        return buf
    need = WINDOW_PAD
    for k in range(xb, k_hi):
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                cc = row + k + dz * nxy + dy * nx
                need += np.int64(start[cc + 1]) - np.int64(start[cc]) + 7
    m = boff[xb]
    if m + need > buf.shape[1]:
        keep0 = boff[k_lo]
        keep = m - keep0
        out = buf
        if keep + need > buf.shape[1]:
            out = np.empty((buf.shape[0], 2 * (keep + need)), dtype=buf.dtype)
        for a in range(buf.shape[0]):
            for t in range(keep):  # forward copy: safe within the same buffer
                out[a, t] = buf[a, keep0 + t]
        for k in range(k_lo, xb + 1):
            boff[k] -= keep0
        state[1] = k_lo
        buf = out
        m = keep
    for k in range(xb, k_hi):
        m = _append_block(buf, m, row + k, nx, nxy, start, src)
        boff[k + 1] = m
    state[2] = k_hi
    zero = buf.dtype.type(0)
    for t in range(m, m + WINDOW_PAD):
        buf[0, t] = far_x
        for a in range(1, buf.shape[0]):
            buf[a, t] = zero
    return buf


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _density_window(bx, by, bz, w0, w1, xi, yi, zi, inv_h2):
    """sum_j (1 - |x_i - x_j|^2 / h^2)_+^3 over window slots [w0, w1)."""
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
    n = x.shape[0]
    src = (pos[0], pos[1], pos[2])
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
            buf = _slide_window(buf, boff, state, ci, nx, nxy, start, src, x[i] + far)
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                s = _density_window(
                    buf[0], buf[1], buf[2], w0, w1, x[k], pos[1, k], pos[2, k], c.inv_h2
                )
                r = c.m_poly6 * s
                rho[k] = r
                inv_rho[k] = one / r
            i = i_end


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
    n = x.shape[0]
    src = (pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], p_rho2, inv_rho)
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
            buf = _slide_window(buf, boff, state, ci, nx, nxy, start, src, x[i] + far)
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
