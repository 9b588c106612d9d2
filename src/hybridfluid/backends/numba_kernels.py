"""The CPU backend's kernels: each stage of the step as a Numba kernel.

All kernels are ``cache=True`` (compiled once per precision, then loaded from disk),
``nogil=True`` (the viewer steps the simulation in a thread) and, where the work is per
particle, ``parallel=True``. Constants travel as NamedTuple records of the state's own float
type, so one cached compile serves every particle count.

Why the loops look as they do (measured on the project's 2-core AVX-512 machines, 100k
particles, float32; "1 thread" = NUMBA_NUM_THREADS=1):
- struct of arrays (one contiguous array per component) lets the inner loops vectorise
  (2.3x over (N, 3));
- particles are sorted by cell every step, so neighbours are near in memory (2.8x over
  random order);
- no Python int literal meets a float32 value: ``zero + 1`` is float64 in Numba, and it
  had silently turned the float32 force loop into a 4-wide float64 loop with a division;
  constants are ``dtype.type(1)`` (forces 43 -> 30 ms, density 11.8 -> 9.3 ms, 1 thread);
- loop indices are unsigned (``start`` is uint32, window offsets uint64): Numba then emits
  no negative-index wraparound and LLVM vectorises the loop;
- the candidates of a cell are copied into a contiguous per-thread window (see "neighbour
  windows" below): one long vector loop per particle instead of 9 short ones (forces
  30 -> 14 ms, density 9.3 -> 5.5 ms, 1 thread);
- the inner loops are branch-free (masked by ``max(1 - r/h, 0)``), so they vectorise; in
  float32, 1/sqrt becomes rsqrtps plus one Newton step ('arcp'), no sqrt and no division;
- the kernel variables are dimensionless (r^2/h^2, 1 - r/h): in metres, (h^2 - r^2)^3 near the
  edge of the support underflows float32 into denormals, which are ~100x slower;
- ``fastmath`` allows reassociation (needed to vectorise the sums) but NOT 'nnan'/'ninf':
  the blow-up detector must still see NaN and inf;
- tried and dropped: 512-bit vectors (forcing them gained ~5 %, presumably one 512-bit FMA
  unit; LLVM's default for this CPU is 256-bit), positions pre-scaled by 1/h (7 % faster,
  but rounding the scaled positions before the subtraction lost precision: 1e-4 relative
  error in the summed forces), viscosity as sum sv v_j - v_i sum sv (no gain), x-cells of
  h/2 (the window shrinks 17 % but the per-cell overhead ate the gain), a parallel cell
  index pass in the counting sort (slower: one more parallel region for ~1 ms of work).

Results do not depend on the thread count: each particle's sums run over the same window
in the same order whichever thread computes them.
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
    """Added to r^2/h^2 so that a particle's own term divides by no zero (its x_ij is 0)."""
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
"""Loop length multiple: LLVM vectorises the force loop 8 lanes x 2 interleaved (AVX2
registers), so a multiple of 16 never enters its remainder (the density loop runs 8 x 4 with a
4-lane epilogue; padding to 32 for it was slower: more dummies, 5.3 -> 5.9 ms)."""
WINDOW_CAP = 1024
"""Initial window buffer length (8 x 1024 float32 = 32 KiB, within L1), grown when a cell's
neighbourhood needs more."""
N_BLOCKS = 64
"""Equal particle blocks per kernel call: prange splits them statically, so every thread
count up to 64 that divides 64 gets the same number of particles."""


@njit(cache=True, nogil=True, inline="always")
def _load8(src, k):
    """src[k : k + 8] as a tuple. ``k`` is uint64 and so is every offset: ``k + 2 * one``
    would be int64 (an int literal times uint64 is int64 in Numba), which brings back the
    wraparound code and keeps the SLP vectoriser from merging the loads (measured: the force
    kernel 16.9 -> 13.9 ms at 100k, 1 thread, when the offsets became uint64)."""
    u = np.uint64
    return (
        src[k],
        src[k + u(1)],
        src[k + u(2)],
        src[k + u(3)],
        src[k + u(4)],
        src[k + u(5)],
        src[k + u(6)],
        src[k + u(7)],
    )


@njit(cache=True, nogil=True, inline="always")
def _store8(dst, k, v):
    """dst[k : k + 8] = v (``k`` uint64, see :func:`_load8`)."""
    u = np.uint64
    dst[k] = v[0]
    dst[k + u(1)] = v[1]
    dst[k + u(2)] = v[2]
    dst[k + u(3)] = v[3]
    dst[k + u(4)] = v[4]
    dst[k + u(5)] = v[5]
    dst[k + u(6)] = v[6]
    dst[k + u(7)] = v[7]


@njit(cache=True, nogil=True, inline="always")
def _append_block(buf, m, cb, nx, nxy, start, x, y, z, vx, vy, vz, p_rho2, inv_rho):
    """Copy the 9 cells ``cb + dz nxy + dy nx`` (the block of x-cell ``cb``) to
    ``buf[:, m:]``: x, y, z; if ``buf`` has 4 rows also vx (the PBF projection passes its
    lambda there); if 8 rows vx, vy, vz, p/rho^2, 1/rho. Returns the new end.

    Cells are copied in whole chunks of 8 slots (the overshoot is overwritten by the next
    cell or the dummies), except where that would read past the particle arrays. A chunk's
    eight loads come before its eight stores: Numba cannot tell LLVM that buf and the
    sources do not overlap, and only in this order may the SLP vectoriser merge them into
    one vector load and store (an element loop stayed scalar). All rows go through ONE chunk
    loop: a cell holds ~8 particles, and a loop per row spent more on loop overhead than on
    copying (measured +2.2 ms of the force kernel at 100k). Indices are uint64: no
    negative-index wraparound code.
    """
    n = np.uint64(x.shape[0])
    seven = np.uint64(7)
    mu = np.uint64(m)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            cc = cb + dz * nxy + dy * nx
            lo = np.uint64(start[cc])
            count = np.uint64(start[cc + 1]) - lo
            count8 = (count + seven) & ~seven
            if lo + count8 <= n:
                for t in range(np.uint64(0), count8, np.uint64(8)):
                    d = mu + t
                    k = lo + t
                    _store8(buf[0], d, _load8(x, k))
                    _store8(buf[1], d, _load8(y, k))
                    _store8(buf[2], d, _load8(z, k))
                    if buf.shape[0] >= 4:
                        _store8(buf[3], d, _load8(vx, k))
                    if buf.shape[0] == 8:
                        _store8(buf[4], d, _load8(vy, k))
                        _store8(buf[5], d, _load8(vz, k))
                        _store8(buf[6], d, _load8(p_rho2, k))
                        _store8(buf[7], d, _load8(inv_rho, k))
            else:
                for t in range(count):
                    k = lo + t
                    buf[0, mu + t] = x[k]
                    buf[1, mu + t] = y[k]
                    buf[2, mu + t] = z[k]
                    if buf.shape[0] >= 4:
                        buf[3, mu + t] = vx[k]
                    if buf.shape[0] == 8:
                        buf[4, mu + t] = vy[k]
                        buf[5, mu + t] = vz[k]
                        buf[6, mu + t] = p_rho2[k]
                        buf[7, mu + t] = inv_rho[k]
            mu += count
    return np.int64(mu)


@njit(cache=True, nogil=True, inline="always")
def _slide_window(
    buf, boff, state, ci, nx, nxy, start, far_x, x, y, z, vx, vy, vz, p_rho2, inv_rho
):
    """Make ``buf[:, boff[ix - 1] : boff[ix + 2]]`` the window of cell ``ci`` (x-cell ix),
    followed by WINDOW_PAD dummies (rows: see :func:`_append_block`). Returns False if
    ``buf`` is too small: the caller grows it (:func:`_grown`) and calls again.

    ``state`` = [row of the loaded blocks, first loaded block, end block]; ``boff[k]`` is
    where block k starts. Blocks still loaded are kept; the missing ones are appended. When
    the buffer is full the kept blocks move to its front. Dummies sit at x = ``far_x``
    (1000 h away) with zero p, 1/rho and velocity: every kernel term is exactly 0 there.
    (It returns a flag, not the buffer: a returned and re-bound array is reference-counted
    on every call, once per cell.)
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
        return True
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
        if keep + need > buf.shape[1]:
            return False
        for a in range(buf.shape[0]):
            for t in range(keep):  # forward copy: safe within the same buffer
                buf[a, t] = buf[a, keep0 + t]
        for k in range(k_lo, xb + 1):
            boff[k] -= keep0
        state[1] = k_lo
        m = keep
    for k in range(xb, k_hi):
        m = _append_block(buf, m, row + k, nx, nxy, start, x, y, z, vx, vy, vz, p_rho2, inv_rho)
        boff[k + 1] = m
    state[2] = k_hi
    zero = buf.dtype.type(0)
    for t in range(m, m + WINDOW_PAD):
        buf[0, t] = far_x
    for a in range(1, buf.shape[0]):
        for t in range(m, m + WINDOW_PAD):
            buf[a, t] = zero
    return True


@njit(cache=True, nogil=True)
def _grown(buf, boff, state):
    """A buffer twice as long holding the same loaded blocks."""
    out = np.empty((buf.shape[0], 2 * buf.shape[1]), dtype=buf.dtype)
    out[:, : boff[state[2]]] = buf[:, : boff[state[2]]]
    return out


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
                buf = _grown(buf, boff, state)
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                s = _density_window(buf, w0, w1, x[k], y[k], z[k], c.inv_h2)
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
    # float64 on purpose (the only such loop; it costs nothing next to the neighbour loops):
    # in float32, (rho/rho0)^7 - 1 loses ~4e-5 of its value at 1 % compression to rounding
    one = np.float64(1)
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
                buf = _grown(buf, boff, state)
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
