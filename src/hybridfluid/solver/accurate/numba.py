"""The accurate solver's kernels (Numba, CPU): Wendland C2 density, boundary particles of
Adami, Hu & Adams 2012, three viscosity models, periodic axes, obstacle guards.

The pair loops are those of WCSPH (:mod:`hybridfluid.backends.numba_kernels` explains and
measures each choice): float32 arithmetic in float32 runs (constants in the state's type,
:class:`PairConsts`), dimensionless kernel variables, branch-free masked inner loops over a
contiguous per-thread *window* of candidates, one long vector loop per particle. What is the
accurate solver's own:

- **cells h/2 wide** (:data:`~.consts.REACH` = 2): the 5 x 5 x 5 cells around a particle
  hold its support (4.2 h^3) in 15.6 h^3 of candidates, where 27 cells of h hold 27 h^3: 27 %
  of the candidates are neighbours instead of 15 %. The grid reaches h beyond every wall
  that is not periodic, so the boundary particles sit in their own cells.
- **fluid and boundary particles in one set of rows** (:func:`merge_cells`, each substep):
  each cell's fluid slots then its boundary slots, in rows x, y, z, vx, vy, vz and two
  per-kernel rows (a boundary particle: its extrapolated p/rho^2, its mirrored velocity,
  rho0 in the viscous terms), so a particle runs one loop over both. The cells are in
  *column order* there (z fastest), so a block's 5 z-cells of each (x, y) column are one
  slot range: 5 copies per block, not 25.
- **the window slides along x**: block k is the 25 cells (k, iy + dy, iz + dz) of the row's
  neighbourhood; the window of x-cell ix is blocks ix - 2 .. ix + 2, so the next cell copies
  one new block, not five.
- **periodic axes are shifts applied in the copy**: a cell across a periodic face is copied
  with its particles' coordinates shifted by the box length, so the loop itself never
  wraps. The grid's interior cells tile the box exactly (``make_grid``), so the cells left
  of the first interior cell are the last ones, seen shifted by -L (and those right of the
  last are the first, shifted by +L); an axis needs at least 2 REACH + 1 interior cells for
  the scanned cells to be distinct (checked by the solver).
- **boundary particles with no fluid within reach skip their window** (:func:`fluid_near`):
  80 % of them in the 10k dam break.

Measured (10k dam break, 1 thread, AVX2 Zen 3, ms per substep of density / boundary /
forces): 8.0 / 6.7 / 29.1 with the plain cell loops in float64 this replaced, 3.9 / 2.5 /
6.5 now. What is left is about half the pair loops and half the copies (windows and
merge), e.g. forces: 3.8 pairs, 1.8 windows, 0.9 merge (before the merge dropped the
boundary cells far from fluid). ``benchmarks/bench_pairs.py`` compares the cost per pair
with WCSPH's: 1.2-1.3x.

Results do not depend on the thread count: a cell's window holds the same blocks in the
same order whichever thread builds it, and each particle's sums run over it in order.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ...backends.numba_kernels import (
    FASTMATH,
    N_BLOCKS,
    WINDOW_CAP,
    WINDOW_PAD,
    _grown,
    _pad_window,
)
from ...grid import GridSpec, counting_sort
from .consts import REACH, VISC_ARTIFICIAL, VISC_LAMINAR, AccurateConsts, Domain, Integration

__all__ = ["PairConsts", "Stages", "boundary_state", "density", "forces", "integrate"]

ROWS = (2 * REACH + 1) ** 2
"""The (dy, dz) rows of a block: the cells of one x-column of a neighbourhood."""
RANGES = 3 * (2 * REACH + 1)
"""A block's slot ranges at most: per dy, the z-cells, cut in up to 3 by a periodic face."""


class PairConsts(NamedTuple):
    """The pair loops' constants in the state's float type (from :class:`AccurateConsts`;
    a float64 constant would turn a float32 loop into a float64 one)."""

    inv_h2: float
    """1/h^2, 1/m^2."""
    r_min2_m2: float
    """1e-12 h^2, m^2: added to r^2, it keeps 1/r finite for the own term (x_ij = 0)."""
    eta2: float
    """0.01 (h/2)^2 / h^2: the viscosity terms' regularisation, in units of h^2."""
    m_w: float
    """m x the Wendland coefficient: rho = m_w sum W."""
    m_f: float
    """20 m_w / h^2: the pressure-gradient factor (grad W = -20 C (1 - q)^3 r / h^2)."""
    k_art: float
    """2 alpha c0 (h/2) / h^2: Monaghan's term in units of the pressure sum's."""
    visc: float
    """The physical viscosities' factor: -2 mu m_f (laminar), -mu m_w lap_c (laplacian)."""
    rho_b: float
    """A boundary particle's value of the window's last row: rho0 for the artificial
    viscosity (it takes rho_j), 1/rho0 for the others (1/rho_j)."""
    gx: float
    gy: float
    gz: float


def pair_consts(c: AccurateConsts, dtype: np.dtype) -> PairConsts:
    """:class:`PairConsts` of ``c`` in ``dtype``."""
    f = np.dtype(dtype).type
    h2 = c.h * c.h
    m_f = 20.0 * c.m_w / h2
    visc = -2.0 * c.mu * m_f if c.model == VISC_LAMINAR else -c.mu * c.m_w * c.lap_c
    return PairConsts(
        inv_h2=f(1.0 / h2),
        r_min2_m2=f(1e-12 * h2),
        eta2=f(0.01 * c.h_m * c.h_m / h2),
        m_w=f(c.m_w),
        m_f=f(m_f),
        k_art=f(2.0 * c.alpha_c * c.h_m / h2),
        visc=f(visc),
        rho_b=f(c.rho0 if c.model == VISC_ARTIFICIAL else 1.0 / c.rho0),
        gx=f(c.grav[0]),
        gy=f(c.grav[1]),
        gz=f(c.grav[2]),
    )


# --- the window --------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _axis_cell(j, n, per, length):
    """Cell ``j`` of an axis of ``n`` cells (padded numbering) as (cell, shift of its
    particles' coordinate): across a periodic face the far edge's cell, shifted by -+ the
    box length; cell -1 past the grid."""
    zero = length - length
    if per:
        if j < 1:
            return j + n - 2, -length
        if j > n - 2:
            return j - n + 2, length
    elif j < 0 or j > n - 1:
        return -1, zero
    return j, zero


@njit(cache=True, nogil=True)
def _block_rows(ci, g, per, size, rbase, rlen, rsy, rsz):
    """The slot ranges of cell ``ci``'s blocks in the column order of :func:`merge_cells`:
    per dy, the z-cells iz - REACH .. iz + REACH, cut where they cross a periodic face
    (entry e: cells ``rbase[e]`` .. ``rbase[e] + rlen[e] - 1`` of every x-column, shifted by
    ``rsy[e]``, ``rsz[e]``; ``rlen[e]`` = 0: no such range)."""
    nx, ny, nz = g.nx, g.ny, g.nz
    iy = (ci // nx) % ny
    iz = ci // (nx * ny)
    lz = size[2]
    zero = lz - lz
    rlen[:] = 0
    e = 0
    for dy in range(-REACH, REACH + 1):
        jy, sy = _axis_cell(iy + dy, ny, per[1], size[1])
        if jy < 0:
            e += 3
            continue
        a = iz - REACH
        b = iz + REACH
        if not per[2]:
            z0, z1 = max(a, 0), min(b, nz - 1)
            rbase[e], rlen[e], rsy[e], rsz[e] = jy * nz + z0, z1 - z0 + 1, sy, zero
        else:
            n_int = nz - 2
            if a < 1:
                rbase[e], rlen[e], rsy[e], rsz[e] = jy * nz + a + n_int, 1 - a, sy, -lz
            z0, z1 = max(a, 1), min(b, n_int)
            rbase[e + 1], rlen[e + 1], rsy[e + 1], rsz[e + 1] = jy * nz + z0, z1 - z0 + 1, sy, zero
            if b > n_int:
                rbase[e + 2], rlen[e + 2], rsy[e + 2], rsz[e + 2] = jy * nz + 1, b - n_int, sy, lz
        e += 3


@njit(cache=True, nogil=True, parallel=True)
def merge_cells(start, bstart, near, fl, bd, rows, tstart, g):
    """Rows ``rows[r]`` holding each cell's fluid slots then its boundary slots from the
    fluid's ``fl[r]`` (sorted by ``start``) and the boundary's ``bd[r]`` (sorted by
    ``bstart``), the cells in *column order*, z fastest then y then x (``tstart``: their
    starts in that order: position (ix ny + iy) nz + iz). In that order the 5 z-cells of a block's
    (x, y) column are one slot range, so a block is 5 copies where it was 25 in the grid's
    x-fastest order, and 50 with the boundary slots apart (measured: copying was most of
    each kernel's time). Only the boundary slots of cells with ``near[c]`` are taken
    (:func:`fluid_near`): no fluid particle's window reaches the others."""
    nx, ny, nz = g.nx, g.ny, g.nz
    part = np.zeros(nx + 1, dtype=np.int64)
    for ix in prange(nx):  # column order: one x-slab after another
        total = np.int64(0)
        for iy in range(ny):
            for iz in range(nz):
                c = (iz * ny + iy) * nx + ix
                total += np.int64(start[c + 1]) - np.int64(start[c])
                if near[c]:
                    total += np.int64(bstart[c + 1]) - np.int64(bstart[c])
        part[ix + 1] = total
    for ix in range(nx):
        part[ix + 1] += part[ix]
    for ix in prange(nx):
        d = part[ix]
        t = ix * ny * nz
        for iy in range(ny):
            for iz in range(nz):
                c = (iz * ny + iy) * nx + ix
                tstart[t] = d
                t += 1
                f0 = np.int64(start[c])
                nf = np.int64(start[c + 1]) - f0
                b0 = np.int64(bstart[c])
                nb = np.int64(bstart[c + 1]) - b0 if near[c] else 0
                if nf + nb == 0:
                    continue
                for r in range(rows.shape[0]):
                    src = fl[r]
                    bsrc = bd[r]
                    for k in range(nf):
                        rows[r, d + k] = src[f0 + k]
                    for k in range(nb):
                        rows[r, d + nf + k] = bsrc[b0 + k]
                d += nf + nb
    tstart[nx * ny * nz] = part[nx]


@njit(cache=True, nogil=True, inline="always")
def _put8(bf, d, sf, k, s):
    """bf[d : d + 8] = sf[k : k + 8] + s: the eight loads, then the eight stores."""
    u = np.uint64
    v0 = sf[k] + s
    v1 = sf[k + u(1)] + s
    v2 = sf[k + u(2)] + s
    v3 = sf[k + u(3)] + s
    v4 = sf[k + u(4)] + s
    v5 = sf[k + u(5)] + s
    v6 = sf[k + u(6)] + s
    v7 = sf[k + u(7)] + s
    bf[d] = v0
    bf[d + u(1)] = v1
    bf[d + u(2)] = v2
    bf[d + u(3)] = v3
    bf[d + u(4)] = v4
    bf[d + u(5)] = v5
    bf[d + u(6)] = v6
    bf[d + u(7)] = v7


@njit(cache=True, nogil=True, inline="always")
def _copy_slots(bf, cap, rows, m, lo, count, shift, sf, n):
    """Copy slots [lo, lo + count) of the first ``rows`` (3 or 8) rows of ``sf`` (a flat
    view of rows of ``n`` slots) to slots m.. of ``bf`` (a flat view of rows of ``cap``),
    the coordinates shifted by ``shift`` (their periodic shifts); returns the new end. In
    whole chunks of 8 slots where that reads nothing past the arrays (the overshoot is
    overwritten by the next copy or the dummies), each row's eight loads before its eight
    stores, flat 1-D arrays, unsigned indices, the rows written out: only so does LLVM's
    SLP vectoriser make each one vector load and store (a loop over the rows was
    vectorised across chunks instead, which a cell's 1-3 chunks never reach; see also
    :func:`hybridfluid.backends.numba_kernels._append_block`)."""
    u = np.uint64
    mu = u(m)
    count8 = (count + u(7)) & ~u(7)
    if lo + count8 <= n:
        zero = shift[0] - shift[0]
        for t in range(u(0), count8, u(8)):
            d = mu + t
            k = lo + t
            _put8(bf, d, sf, k, shift[0])
            _put8(bf, cap + d, sf, n + k, shift[1])
            _put8(bf, u(2) * cap + d, sf, u(2) * n + k, shift[2])
            if rows == 8:
                _put8(bf, u(3) * cap + d, sf, u(3) * n + k, zero)
                _put8(bf, u(4) * cap + d, sf, u(4) * n + k, zero)
                _put8(bf, u(5) * cap + d, sf, u(5) * n + k, zero)
                _put8(bf, u(6) * cap + d, sf, u(6) * n + k, zero)
                _put8(bf, u(7) * cap + d, sf, u(7) * n + k, zero)
    else:
        for r in range(rows):
            s = shift[r] if r < 3 else shift[0] - shift[0]
            dst = u(r) * cap + mu
            src = u(r) * n + lo
            for t in range(count):
                bf[dst + t] = sf[src + t] + s
    return np.int64(mu + count)


@njit(cache=True, nogil=True)
def _slide(buf, boff, state, rows, ci, g, per, size, start, src, far_x, block_need):
    """Make ``buf[:, boff[ix] : boff[ix + 5]]`` the window of cell ``ci`` (x-cell ix;
    ``boff[k + REACH]`` is where block k starts), followed by WINDOW_PAD dummies: the slots
    of ``src`` (:func:`merge_cells`; ``start`` in column order) in the 125 cells around it.
    Returns False if ``buf`` is too small: the caller grows it (:func:`_grown`) and calls
    again. ``block_need``: room enough for one block, ROWS (largest cell) + RANGES 7 (a
    bound, not each block's count: counting each block first cost as much as copying it).

    ``state`` = [row of the loaded blocks, first loaded block, end block]; ``rows`` =
    (rbase, rlen, rsy, rsz, shift): the loaded row's ranges (:func:`_block_rows`) and
    scratch for a copy's shifts. Blocks still loaded are kept, the missing ones appended;
    when the buffer is full the kept blocks move to its front. Dummies sit at x = ``far_x``
    (1000 h away) with zeros in the other rows: every kernel term is exactly 0 there."""
    rbase, rlen, rsy, rsz, shift = rows
    nx = g.nx
    ix = ci % nx
    row = ci - ix
    k_lo = ix - REACH
    k_hi = ix + REACH + 1
    if row != state[0]:
        _block_rows(ci, g, per, size, rbase, rlen, rsy, rsz)
    if row != state[0] or k_lo > state[2]:  # another row, or past the loaded blocks
        state[0] = row
        state[1] = k_lo
        state[2] = k_lo
        boff[k_lo + REACH] = 0
    xb = state[2]
    if k_hi <= xb:
        return True
    need = (k_hi - xb) * block_need + WINDOW_PAD
    m = boff[xb + REACH]
    if m + need > buf.shape[1]:
        keep0 = boff[k_lo + REACH]
        keep = m - keep0
        if keep + need > buf.shape[1]:
            return False
        for a in range(buf.shape[0]):
            for t in range(keep):  # forward copy: safe within the same buffer
                buf[a, t] = buf[a, keep0 + t]
        for k in range(k_lo, xb + 1):
            boff[k + REACH] -= keep0
        state[1] = k_lo
        m = keep
    nyz = g.ny * g.nz
    n_rows = buf.shape[0]
    cap = np.uint64(buf.shape[1])
    n_src = np.uint64(src.shape[1])
    bf = buf.reshape(buf.size)
    sf = src.reshape(src.size)
    for k in range(xb, k_hi):
        kx, sx = _axis_cell(k, nx, per[0], size[0])
        if kx >= 0:
            shift[0] = sx
            col = kx * nyz
            for e in range(3 * (2 * REACH + 1)):
                if rlen[e] == 0:
                    continue
                t0 = col + rbase[e]
                lo = np.uint64(start[t0])
                count = np.uint64(start[t0 + rlen[e]]) - lo
                if count > 0:
                    shift[1] = rsy[e]
                    shift[2] = rsz[e]
                    m = _copy_slots(bf, cap, n_rows, m, lo, count, shift, sf, n_src)
        boff[k + 1 + REACH] = m
    state[2] = k_hi
    _pad_window(buf, m, far_x)
    return True


@njit(cache=True, nogil=True, inline="always")
def _window(boff, ci, nx):
    """(first, end) slots of cell ``ci``'s window, the end rounded up to WINDOW_PAD."""
    ix = ci % nx
    w0 = boff[ix]
    w1 = w0 + (boff[ix + 2 * REACH + 1] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
    return w0, w1


@njit(cache=True, nogil=True, inline="always")
def _thread_window(rows, dtype):
    """A thread's window buffer (``rows`` rows), its state and its row record (see
    :func:`_slide`)."""
    return (
        np.empty((rows, WINDOW_CAP), dtype=dtype),
        np.full(3, -1, dtype=np.int64),
        (
            np.zeros(RANGES, dtype=np.int64),
            np.zeros(RANGES, dtype=np.int64),
            np.zeros(RANGES, dtype=dtype),
            np.zeros(RANGES, dtype=dtype),
            np.zeros(3, dtype=dtype),
        ),
    )


# --- the pair loops ------------------------------------------------------------------------------


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _wendland_window(b, w0, w1, xi, yi, zi, r_min2_m2, inv_h2):
    """sum_j (1 - q)_+^4 (1 + 4 q), q = |x_i - x_j| / h, over window slots [w0, w1)."""
    bx, by, bz = b[0], b[1], b[2]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    four = bx.dtype.type(4)
    acc = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)  # float32: rsqrtps + one Newton step (fastmath 'arcp')
        q = s2 * inv_s
        t = max(one - q, zero)
        t2 = t * t
        acc += t2 * t2 * (one + four * q)
    return acc


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def density(pos, start, cell, g, src, mstart, need, per, size, c, rho, inv_rho):
    """rho_i = m sum_j W_wendland(|x_ij|, h) over fluid and boundary neighbours (rows x, y,
    z of :func:`merge_cells`, ``src``, ``mstart``; the own term included; boundary particles
    have the fluid's mass); also 1/rho_i. ``size``: the box's lengths in the state's type."""
    x, y, z = pos[0], pos[1], pos[2]
    n = x.shape[0]
    one = x.dtype.type(1)
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    for blk in prange(N_BLOCKS):
        i = blk * n // N_BLOCKS
        i_hi = (blk + 1) * n // N_BLOCKS
        buf, state, rows = _thread_window(3, x.dtype)
        boff = np.zeros(g.nx + 2 * REACH + 1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide(
                buf, boff, state, rows, ci, g, per, size, mstart, src, x[i] + far, need
            ):
                buf = _grown(buf, boff[state[2] + REACH])
            w0, w1 = _window(boff, ci, g.nx)
            for k in range(i, i_end):
                s = _wendland_window(buf, w0, w1, x[k], y[k], z[k], c.r_min2_m2, c.inv_h2)
                r = c.m_w * s
                rho[k] = r
                inv_rho[k] = one / r
            i = i_end


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _boundary_window(b, w0, w1, xb, yb, zb, r_min2_m2, inv_h2):
    """Over window slots [w0, w1) (rows x, y, z, vx, vy, vz, p, rho of fluid particles):
    sum W, sum p W, sum rho W x_bf (3), sum v W (3), W the Wendland kernel without its
    coefficient."""
    bx, by, bz, bvx, bvy, bvz, bp, brho = b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    four = bx.dtype.type(4)
    sw = zero
    spw = zero
    srx = zero
    sry = zero
    srz = zero
    svx = zero
    svy = zero
    svz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xb - bx[j]
        y_ij = yb - by[j]
        z_ij = zb - bz[j]
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)
        q = s2 * inv_s
        t = max(one - q, zero)
        t2 = t * t
        w = t2 * t2 * (one + four * q)
        sw += w
        spw += bp[j] * w
        rw = brho[j] * w
        srx += rw * x_ij
        sry += rw * y_ij
        srz += rw * z_ij
        svx += bvx[j] * w
        svy += bvy[j] * w
        svz += bvz[j] * w
    return sw, spw, srx, sry, srz, svx, svy, svz


@njit(cache=True, nogil=True, parallel=True)
def fluid_near(start, g, per, a, b, near):
    """``near[c]`` = 1 where a fluid particle lies in the 5 x 5 x 5 cells around cell c
    (across periodic faces too), else 0: the max filter of the cells' occupancy, one axis at
    a time (``a``, ``b``: scratch of the grid's size). Most boundary particles have no fluid
    within h (in the 10k dam break 80 %): they skip the window."""
    nx, ny, nz = g.nx, g.ny, g.nz
    for iz in prange(nz):
        for iy in range(ny):
            row = (iz * ny + iy) * nx
            for ix in range(nx):
                hit = 0
                for d in range(-REACH, REACH + 1):
                    jx, _ = _axis_cell(ix + d, nx, per[0], 1.0)
                    if jx >= 0 and start[row + jx + 1] > start[row + jx]:
                        hit = 1
                a[row + ix] = hit
    for iz in prange(nz):
        for iy in range(ny):
            for ix in range(nx):
                hit = 0
                for d in range(-REACH, REACH + 1):
                    jy, _ = _axis_cell(iy + d, ny, per[1], 1.0)
                    if jy >= 0 and a[(iz * ny + jy) * nx + ix] != 0:
                        hit = 1
                b[(iz * ny + iy) * nx + ix] = hit
    for iz in prange(nz):
        for iy in range(ny):
            for ix in range(nx):
                hit = 0
                for d in range(-REACH, REACH + 1):
                    jz, _ = _axis_cell(iz + d, nz, per[2], 1.0)
                    if jz >= 0 and b[(jz * ny + iy) * nx + ix] != 0:
                        hit = 1
                near[(iz * ny + iy) * nx + ix] = hit


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def boundary_state(bnd, src, start, need, near, g, per, size, c, k):
    """Each boundary particle's pressure and velocity from the fluid around it (Adami et al.
    2012, eq. 27 and 23, static walls):

        p_b = (sum_f p_f W_bf + g . sum_f rho_f (x_b - x_f) W_bf) / sum_f W_bf,
        v_b = -(sum_f v_f W_bf) / sum_f W_bf      (no slip: the wall's velocity, 0, mirrored)

    and its density by the inverse equation of state, kept as p_b / rho_b^2 for the
    pressure force (into ``bnd.p``, ``bnd.p_rho2``, ``bnd.vel``). A boundary particle with no
    fluid near it gets p = 0, v = 0. ``src``: the fluid's rows x, y, z, vx, vy, vz, p, rho
    sorted by ``start``; ``near``: :func:`fluid_near`; ``c``: the :class:`PairConsts`; ``k``: the
    :class:`~.consts.AccurateConsts` (the equation of state, float64)."""
    bpos, bcell, bp, bp_rho2, bvel = bnd.pos, bnd.cell, bnd.p, bnd.p_rho2, bnd.vel
    grav, eos_tait, rho0, stiffness, clamp = k.grav, k.eos_tait, k.rho0, k.stiffness, k.clamp
    n = bpos.shape[1]
    far = src.dtype.type(1000) / np.sqrt(c.inv_h2)
    for blk in prange(N_BLOCKS):
        b = blk * n // N_BLOCKS
        b_hi = (blk + 1) * n // N_BLOCKS
        buf, state, rows = _thread_window(8, src.dtype)
        boff = np.zeros(g.nx + 2 * REACH + 1, dtype=np.int64)
        while b < b_hi:
            ci = bcell[b]
            b_end = min(np.int64(bnd.start[ci + 1]), b_hi)
            if near[ci] == 0:
                for j in range(b, b_end):
                    bp[j] = 0.0
                    bp_rho2[j] = 0.0
                    bvel[0, j] = 0.0
                    bvel[1, j] = 0.0
                    bvel[2, j] = 0.0
                b = b_end
                continue
            while not _slide(
                buf, boff, state, rows, ci, g, per, size, start, src, bpos[0, b] + far, need
            ):
                buf = _grown(buf, boff[state[2] + REACH])
            w0, w1 = _window(boff, ci, g.nx)
            for j in range(b, b_end):
                sw, spw, srx, sry, srz, svx, svy, svz = _boundary_window(
                    buf, w0, w1, bpos[0, j], bpos[1, j], bpos[2, j], c.r_min2_m2, c.inv_h2
                )
                if sw > 0.0:
                    inv_sw = 1.0 / np.float64(sw)
                    pb = (spw + grav[0] * srx + grav[1] * sry + grav[2] * srz) * inv_sw
                    if clamp:
                        pb = max(pb, 0.0)
                    if eos_tait:
                        ratio = max(1.0 + pb / stiffness, 1e-6)
                        rb = rho0 * ratio ** (1.0 / 7.0)
                    else:
                        rb = max(rho0 + pb / stiffness, 1e-6 * rho0)
                    bp[j] = pb
                    bp_rho2[j] = pb / (rb * rb)
                    bvel[0, j] = -svx * inv_sw
                    bvel[1, j] = -svy * inv_sw
                    bvel[2, j] = -svz * inv_sw
                else:
                    bp[j] = 0.0
                    bp_rho2[j] = 0.0
                    bvel[0, j] = 0.0
                    bvel[1, j] = 0.0
                    bvel[2, j] = 0.0
            b = b_end


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _artificial_window(b, w0, w1, xi, yi, zi, vxi, vyi, vzi, pri, rhoi, c):
    """sum_j (p_i/rho_i^2 + p_j/rho_j^2 + Pi_ij) (1 - q)^3 x_ij over window slots [w0, w1)
    (rows x, y, z, vx, vy, vz, p/rho^2, rho), Pi_ij Monaghan's artificial viscosity
    -k_art min(v_ij . x_ij, 0) / ((q^2 + eta^2) (rho_i + rho_j)) in the same units."""
    bx, by, bz, bvx, bvy, bvz, bp, brho = b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    r_min2_m2, inv_h2, eta2, k_art = c.r_min2_m2, c.inv_h2, c.eta2, c.k_art
    fx = zero
    fy = zero
    fz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)
        t = max(one - s2 * inv_s, zero)
        vr = (vxi - bvx[j]) * x_ij + (vyi - bvy[j]) * y_ij + (vzi - bvz[j]) * z_ij
        pi = k_art * min(vr, zero) / ((s2 + eta2) * (rhoi + brho[j]))
        s = (pri + bp[j] - pi) * (t * t * t)
        fx += s * x_ij
        fy += s * y_ij
        fz += s * z_ij
    return fx, fy, fz


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _physical_window(b, w0, w1, xi, yi, zi, vxi, vyi, vzi, pri, laminar, c):
    """Over window slots [w0, w1) (rows x, y, z, vx, vy, vz, p/rho^2, 1/rho): the pressure
    sum sum_j (p_i/rho_i^2 + p_j/rho_j^2) (1 - q)^3 x_ij and the viscous sum, Morris et al.
    1997's sum_j (1 - q)^3 q^2 / (q^2 + eta^2) v_ij / rho_j (``laminar``) or the deck's
    sum_j (1 - q) v_ij / rho_j."""
    bx, by, bz, bvx, bvy, bvz, bp, bir = b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    r_min2_m2, inv_h2, eta2 = c.r_min2_m2, c.inv_h2, c.eta2
    fx = zero
    fy = zero
    fz = zero
    gx = zero
    gy = zero
    gz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)
        t = max(one - s2 * inv_s, zero)
        t3 = t * t * t
        s = (pri + bp[j]) * t3
        fx += s * x_ij
        fy += s * y_ij
        fz += s * z_ij
        k = bir[j] * t3 * s2 / (s2 + eta2) if laminar else bir[j] * t
        gx += k * (vxi - bvx[j])
        gy += k * (vyi - bvy[j])
        gz += k * (vzi - bvz[j])
    return fx, fy, fz, gx, gy, gz


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def forces(
    pos, vel, inv_rho, rho, p_rho2, start, cell, g, src, mstart, need, per, size, c, model, acc
):
    """a_i = -sum_j m (p_i/rho_i^2 + p_j/rho_j^2) gradW_ij + viscosity + g over fluid and
    boundary neighbours (rows x, y, z, vx, vy, vz, p/rho^2 and rho (artificial viscosity)
    or 1/rho (the others) of :func:`merge_cells`, ``src``, ``mstart``; a boundary particle:
    its extrapolated p/rho^2, its mirrored velocity, rho0 in the viscous terms). ``c``: the
    :class:`PairConsts`; ``model``: VISC_ARTIFICIAL, VISC_LAMINAR or VISC_LAPLACIAN."""
    x, y, z, vx, vy, vz = pos[0], pos[1], pos[2], vel[0], vel[1], vel[2]
    artificial = model == VISC_ARTIFICIAL
    laminar = model == VISC_LAMINAR
    n = x.shape[0]
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    for blk in prange(N_BLOCKS):
        i = blk * n // N_BLOCKS
        i_hi = (blk + 1) * n // N_BLOCKS
        buf, state, rows = _thread_window(8, x.dtype)
        boff = np.zeros(g.nx + 2 * REACH + 1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide(
                buf, boff, state, rows, ci, g, per, size, mstart, src, x[i] + far, need
            ):
                buf = _grown(buf, boff[state[2] + REACH])
            w0, w1 = _window(boff, ci, g.nx)
            for k in range(i, i_end):
                if artificial:
                    fx, fy, fz = _artificial_window(
                        buf, w0, w1, x[k], y[k], z[k], vx[k], vy[k], vz[k], p_rho2[k], rho[k], c
                    )
                    acc[0, k] = c.m_f * fx + c.gx
                    acc[1, k] = c.m_f * fy + c.gy
                    acc[2, k] = c.m_f * fz + c.gz
                else:
                    fx, fy, fz, gx, gy, gz = _physical_window(
                        buf, w0, w1, x[k], y[k], z[k], vx[k], vy[k], vz[k], p_rho2[k], laminar, c
                    )
                    kv = c.visc * inv_rho[k]
                    acc[0, k] = c.m_f * fx + kv * gx + c.gx
                    acc[1, k] = c.m_f * fy + kv * gy + c.gy
                    acc[2, k] = c.m_f * fz + kv * gz + c.gz
            i = i_end


@njit(cache=True, nogil=True, inline="always")
def _wall_penalty(xa, va, lo, hi, reach, k, damp):
    """The deck's wall force along one axis (zero outside contact; k = 0 turns it off)."""
    a = 0.0
    if k > 0.0:
        pen_lo = reach - (xa - lo)
        if pen_lo > 0.0:
            a += k * pen_lo - damp * min(va, 0.0)
        pen_hi = reach - (hi - xa)
        if pen_hi > 0.0:
            a += -k * pen_hi - damp * max(va, 0.0)
    return a


@njit(cache=True, nogil=True, inline="always")
def _in_box(x, a, lo, hi, per, margin):
    """Whether coordinate ``x`` of axis ``a`` lies inside the domain (any x on a periodic
    axis)."""
    return per[a] or (x >= lo[a] + margin and x <= hi[a] - margin)


@njit(cache=True, nogil=True, inline="always")
def _guard_obstacles(pos, vel, i, boxes, spheres, lo, hi, per, margin):
    """A particle found inside an obstacle is put back on its surface and loses the velocity
    component into it: through the nearest face of a box that opens into the domain (a box
    standing on the floor is not left through its bottom), radially out of a sphere (along
    the wall, if the radial way out leaves the domain). The boundary particles' pressure
    keeps the fluid about half a spacing off the surface; this is the guarantee that nothing
    ever leaks through, at any speed. Returns how many times the particle was put back (0
    when it was outside every obstacle)."""
    moved = 0
    for o in range(boxes.shape[0]):
        inside = True
        for a in range(3):
            if not (pos[a, i] > boxes[o, a] and pos[a, i] < boxes[o, 3 + a]):
                inside = False
        if not inside:
            continue
        best = np.inf
        axis = -1
        target = 0.0
        for a in range(3):
            for side in range(2):
                face = boxes[o, a] - margin if side == 0 else boxes[o, 3 + a] + margin
                d = abs(pos[a, i] - face)
                if d < best and _in_box(face, a, lo, hi, per, margin):
                    best, axis, target = d, a, face
        if axis >= 0:
            moved += 1
            if target < pos[axis, i]:
                vel[axis, i] = min(vel[axis, i], 0.0)
            else:
                vel[axis, i] = max(vel[axis, i], 0.0)
            pos[axis, i] = target
    for o in range(spheres.shape[0]):
        cx, cy, cz, rad = spheres[o, 0], spheres[o, 1], spheres[o, 2], spheres[o, 3]
        dx = pos[0, i] - cx
        dy = pos[1, i] - cy
        dz = pos[2, i] - cz
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        if d >= rad:
            continue
        moved += 1
        if d == 0.0:
            dx, dy, dz, d = 0.0, 1.0, 0.0, 1.0
        nxv, nyv, nzv = dx / d, dy / d, dz / d
        px = cx + (rad + margin) * nxv
        py = cy + (rad + margin) * nyv
        pz = cz + (rad + margin) * nzv
        # the radial way out leaves the domain (a sphere cut by a wall): keep the particle
        # on the wall and go out radially within the wall's plane
        for a in range(3):
            c = (px, py, pz)[a]
            if not _in_box(c, a, lo, hi, per, margin):
                w = lo[a] + margin if c < lo[a] + margin else hi[a] - margin
                if a == 0:
                    px, nxv = w, 0.0
                elif a == 1:
                    py, nyv = w, 0.0
                else:
                    pz, nzv = w, 0.0
                norm = np.sqrt(nxv * nxv + nyv * nyv + nzv * nzv)
                if norm == 0.0:  # straight at the wall: any direction in its plane
                    nxv, nyv, nzv, norm = (1.0, 0.0, 0.0, 1.0) if a != 0 else (0.0, 1.0, 0.0, 1.0)
                nxv, nyv, nzv = nxv / norm, nyv / norm, nzv / norm
                off = (w - (cx, cy, cz)[a]) ** 2
                r_in = np.sqrt(max((rad + margin) ** 2 - off, 0.0))
                if a != 0:
                    px = cx + r_in * nxv
                if a != 1:
                    py = cy + r_in * nyv
                if a != 2:
                    pz = cz + r_in * nzv
                break
        pos[0, i] = px
        pos[1, i] = py
        pos[2, i] = pz
        vn = vel[0, i] * nxv + vel[1, i] * nyv + vel[2, i] * nzv
        if vn < 0.0:
            vel[0, i] -= vn * nxv
            vel[1, i] -= vn * nyv
            vel[2, i] -= vn * nzv
    return moved


@njit(cache=True, nogil=True, parallel=True)
def integrate(pos, vel, acc, dt, dom, w):
    """Symplectic Euler (v += dt a, x += dt v) with the deck's wall penalty (k_wall > 0 only
    for boundary = 'walls'); then periodic axes wrap, the other axes clamp into the box, and
    obstacles put back what entered them. Returns (largest |v|^2, count of particles
    non-finite or faster than sqrt(limit2), count of particles the wall clamp or an obstacle
    guard put back). ``dom``: the :class:`~.consts.Domain`; ``w``: the
    :class:`~.consts.Integration` constants."""
    lo, hi, per, boxes, spheres = dom.lo, dom.hi, dom.per, dom.boxes, dom.spheres
    reach, k_wall, damp, margin, limit2 = w.reach, w.k_wall, w.damp, w.margin, w.limit2
    n = pos.shape[1]
    vmax2 = 0.0
    bad = 0
    guarded = 0
    for i in prange(n):
        put_back = 0
        for a in range(3):
            extra = 0.0
            if not per[a]:
                extra = _wall_penalty(pos[a, i], vel[a, i], lo[a], hi[a], reach, k_wall, damp)
            v = vel[a, i] + dt * (acc[a, i] + extra)
            vel[a, i] = v
            x = pos[a, i] + dt * v
            if per[a]:
                length = hi[a] - lo[a]
                if x < lo[a]:
                    x += length
                elif x >= hi[a]:
                    x -= length
                if not (x >= lo[a] and x < hi[a]):  # moved more than a box length (or NaN)
                    x = lo[a] + (x - lo[a]) % length
            else:
                if x < lo[a] + margin:
                    x = lo[a] + margin
                    vel[a, i] = max(vel[a, i], 0.0)
                    put_back = 1
                elif x > hi[a] - margin:
                    x = hi[a] - margin
                    vel[a, i] = min(vel[a, i], 0.0)
                    put_back = 1
            pos[a, i] = x
        if _guard_obstacles(pos, vel, i, boxes, spheres, lo, hi, per, margin) > 0:
            put_back = 1
        guarded += put_back
        v2 = vel[0, i] ** 2 + vel[1, i] ** 2 + vel[2, i] ** 2
        if not (v2 <= limit2):
            bad += 1
        vmax2 = max(vmax2, v2)
    return vmax2, bad, guarded


class BoundaryView(NamedTuple):
    """The boundary particles sorted on the current grid, as the kernels take them."""

    pos: np.ndarray
    cell: np.ndarray
    start: np.ndarray
    p: np.ndarray
    p_rho2: np.ndarray
    vel: np.ndarray
    visc: np.ndarray
    """The viscous terms' rho_j or 1/rho_j (:attr:`PairConsts.rho_b`) of every one."""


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
        self.visc = np.zeros(m, dtype=dtype)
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

    def view(self) -> BoundaryView:
        return BoundaryView(
            self.pos, self.cell, self.start, self.p, self.p_rho2, self.vel, self.visc
        )


def _block_need(start: np.ndarray) -> int:
    """Room for one block of a window over cells ``start``: ROWS cells of the largest count,
    and each of its ranges' chunk overshoot (7)."""
    return ROWS * int(np.diff(start).max()) + RANGES * 7


class Stages:
    """The accurate solver's stages over a Numba backend's sorted buffers, with the static
    boundary particles (sorted again whenever the backend's grid changes)."""

    def __init__(self, backend, boundary: np.ndarray) -> None:
        self.b = backend
        dtype = backend.dtype
        self._bnd = _BoundaryParticles(np.asarray(boundary, dtype=dtype), dtype)
        total = backend.n + self._bnd.src.shape[1]
        self._rows = np.zeros((8, total), dtype=dtype)
        """Fluid and boundary rows cell by cell (:func:`merge_cells`)."""
        self._fluid = np.zeros((8, backend.n), dtype=dtype)
        """The boundary stage's fluid-only rows."""
        self._mstart = np.zeros(1, dtype=np.uint32)
        self._none = np.zeros(1, dtype=np.uint32)
        """The starts of no boundary particles (for the fluid-only rows)."""
        self._fstart = np.zeros(1, dtype=np.uint32)
        self._near = np.zeros((3, 1), dtype=np.uint8)
        """Scratch and result of :func:`fluid_near`."""
        self._for: tuple = (None, None)
        self._pair: PairConsts | None = None
        self._size: np.ndarray | None = None

    def _boundary(self) -> BoundaryView:
        bnd, b = self._bnd, self.b
        if bnd.grid_key != b.grid_key:
            bnd.sort(b.grid)
            bnd.grid_key = b.grid_key
            self._mstart = np.zeros_like(b.start)
            self._none = np.zeros_like(b.start)
            self._fstart = np.zeros_like(b.start)
            self._near = np.zeros((3, b.grid.n_cells), dtype=np.uint8)
        return bnd.view()

    def _consts(self, dom: Domain, c: AccurateConsts) -> tuple[PairConsts, np.ndarray]:
        """The pair constants and the box lengths in the state's type (made once per
        substep: the solver passes the same records to every stage)."""
        if self._for[0] is not dom or self._for[1] is not c:
            dtype = self.b.dtype
            self._pair = pair_consts(c, dtype)
            self._size = dom.size.astype(dtype)
            self._for = (dom, c)
            visc = self._bnd.visc
            if visc.shape[0] and visc[0] != self._pair.rho_b:
                visc.fill(self._pair.rho_b)
        return self._pair, self._size

    def density(self, dom: Domain, c: AccurateConsts) -> None:
        """Wendland density of the sorted fluid over fluid and boundary neighbours."""
        b = self.b
        pc, size = self._consts(dom, c)
        bnd = self._boundary()
        pos, bpos = b.cur.pos, bnd.pos
        rows = self._rows[:3]
        # 8-tuples as the other stages pass (only the first 3 rows are read): one compile
        fl = (pos[0], pos[1], pos[2]) + (pos[0],) * 5
        bd = (bpos[0], bpos[1], bpos[2]) + (bpos[0],) * 5
        # which cells have fluid within reach, for this substep's three stages (the density
        # stage runs first in every substep; the fluid does not move before the integration)
        near = self._near
        fluid_near(b.start, b.grid, dom.per, near[0], near[1], near[2])
        merge_cells(b.start, bnd.start, near[2], fl, bd, rows, self._mstart, b.grid)
        need = _block_need(self._mstart)
        density(
            pos,
            b.start,
            b.cell,
            b.grid,
            rows,
            self._mstart,
            need,
            dom.per,
            size,
            pc,
            b.rho,
            b.inv_rho,
        )

    def boundary(self, dom: Domain, c: AccurateConsts) -> None:
        """The boundary particles' pressure (p/rho^2) and no-slip velocity from the fluid."""
        b = self.b
        pc, size = self._consts(dom, c)
        bnd = self._boundary()
        pos, vel = b.cur.pos, b.cur.vel
        fl = (pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], b.p, b.rho)
        near = self._near
        merge_cells(b.start, self._none, near[2], fl, fl, self._fluid, self._fstart, b.grid)
        need = _block_need(self._fstart)
        boundary_state(bnd, self._fluid, self._fstart, need, near[2], b.grid, dom.per, size, pc, c)

    def forces(self, dom: Domain, c: AccurateConsts) -> None:
        """Pressure, viscosity and gravity accelerations into the backend's ``acc``."""
        b = self.b
        pc, size = self._consts(dom, c)
        bnd = self._boundary()
        pos, vel, bpos, bvel = b.cur.pos, b.cur.vel, bnd.pos, bnd.vel
        last = b.rho if c.model == VISC_ARTIFICIAL else b.inv_rho
        fl = (pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], b.p_rho2, last)
        bd = (bpos[0], bpos[1], bpos[2], bvel[0], bvel[1], bvel[2], bnd.p_rho2, bnd.visc)
        merge_cells(b.start, bnd.start, self._near[2], fl, bd, self._rows, self._mstart, b.grid)
        forces(
            pos,
            vel,
            b.inv_rho,
            b.rho,
            b.p_rho2,
            b.start,
            b.cell,
            b.grid,
            self._rows,
            self._mstart,
            _block_need(self._mstart),
            dom.per,
            size,
            pc,
            c.model,
            b.acc,
        )

    def integrate(self, dt: float, dom: Domain, w: Integration) -> tuple[float, int, int]:
        """Advance by dt (see :func:`integrate`); returns (largest |v|^2, count of bad
        particles, count of particles the clamp or a guard put back)."""
        b = self.b
        vmax2, bad, guarded = integrate(b.cur.pos, b.cur.vel, b.acc, float(dt), dom, w)
        return float(vmax2), int(bad), int(guarded)
