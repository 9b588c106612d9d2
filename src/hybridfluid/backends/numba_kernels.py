"""The Numba backend's shared kernels: the gather and scatter of the sorted buffers, the
neighbour windows that every method's loops slide along, the equations of state and the
reductions. Each method's own kernels live in its folder (``solver/<method>/numba.py``).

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

import numpy as np
from numba import njit, prange

from ..grid import counting_sort

__all__ = [
    "FASTMATH",
    "N_BLOCKS",
    "WINDOW_CAP",
    "WINDOW_PAD",
    "counting_sort",
    "gather",
    "max_norm2",
    "pressure_ideal",
    "pressure_tait",
    "scatter_back",
    "speed_check",
]

FASTMATH = {"reassoc", "contract", "arcp", "nsz"}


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


@njit(cache=True, nogil=True)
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
    _pad_window(buf, m, far_x)
    return True


@njit(cache=True, nogil=True, inline="always")
def _pad_window(buf, m, far_x):
    """WINDOW_PAD dummies from slot ``m`` on: at x = ``far_x``, zero in every other row
    (every kernel term is exactly 0 there)."""
    zero = buf.dtype.type(0)
    for t in range(m, m + WINDOW_PAD):
        buf[0, t] = far_x
    for a in range(1, buf.shape[0]):
        for t in range(m, m + WINDOW_PAD):
            buf[a, t] = zero


@njit(cache=True, nogil=True)
def _grown(buf, end):
    """A buffer twice as long holding the same first ``end`` slots (the loaded blocks)."""
    out = np.empty((buf.shape[0], 2 * buf.shape[1]), dtype=buf.dtype)
    for a in range(buf.shape[0]):  # loops, not a 2-D slice copy: that compiled for 4 s
        for t in range(end):
            out[a, t] = buf[a, t]
    return out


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


@njit(cache=True, nogil=True, parallel=True)
def max_norm2(vec):
    """max_i |vec_i|^2 of a (3, N) array (NaN-free input assumed; NaN is caught elsewhere)."""
    n = vec.shape[1]
    out = vec.dtype.type(0)
    for i in prange(n):
        out = max(out, vec[0, i] ** 2 + vec[1, i] ** 2 + vec[2, i] ** 2)
    return out


@njit(cache=True, nogil=True, parallel=True)
def speed_check(vel, limit2):
    """(largest |v|^2, number of particles whose speed is non-finite or above the limit)."""
    n = vel.shape[1]
    vmax2 = limit2 - limit2
    bad = 0
    for i in prange(n):
        v2 = vel[0, i] * vel[0, i] + vel[1, i] * vel[1, i] + vel[2, i] * vel[2, i]
        # written so that NaN counts as bad: every comparison with NaN is false
        if not (v2 <= limit2):
            bad += 1
        vmax2 = max(vmax2, v2)
    return vmax2, bad
