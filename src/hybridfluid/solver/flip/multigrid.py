"""The FLIP/APIC pressure Poisson system solved by multigrid-preconditioned conjugate
gradients (issue 14, in progress), after McAdams, Sifakis & Teran 2010, "A parallel
multigrid Poisson solver for fluids simulation on large grids" (SCA 2010): the same system
and the same report as :func:`.projection.solve_poisson` (MIC(0)-PCG), to measure against
it.

The system, on the fluid cells: A q = b, A's off-diagonal -1/h_a^2 to each FLUID neighbour
along axis a, its diagonal the sum of 1/h_a^2 over the neighbours in the box that are not
SOLID (q = 0 in air) plus an optional ``extra_diag`` >= 0 per cell (the ghost-fluid free
surface's term, Gibou et al. 2002, has this form).

The preconditioner is one V-cycle of a hierarchy of cell grids, each coarsened by 2 per
axis from the one below (a grid of any size: a coarse cell over the box's last odd cell has
one child along that axis, the other lies outside the box, a wall). A coarse cell is FLUID
if any of its 8 children is, else AIR if any is, else SOLID; its operator is the same
system re-discretised with cells twice the size (not the Galerkin product), its
``extra_diag`` the sum of its fluid children's over 8 (the term's volume average). On
each level down: boundary Gauss-Seidel sweeps over the band of fluid cells next to a cell
that is not fluid (McAdams et al.'s boundary smoothing: the coarse grid represents the
boundary worst), red-black Gauss-Seidel over every fluid cell, boundary sweeps again; then
the residual, restricted by the transpose of the trilinear interpolation (over 8). At the
bottom, a dense Cholesky solve. On each level up: the trilinear interpolation of the
correction, then the adjoint of the down-smoother (the same sweeps in reverse order, each
Gauss-Seidel sweep in reverse cell order, black before red), so that the V-cycle is a
symmetric positive definite operator and CG stays valid.

Each level numbers its fluid cells, red ((i + j + k) even) first, then black, each in
x-slowest order, and stores its vectors compact (one value a fluid cell, plus a last one
always 0 that every non-fluid neighbour points to), so the sweeps and products run over the
fluid only. CG stops on max |r| <= ``tol`` as MIC(0)-PCG does, then checks the true residual
b - A q: where rounding has let CG's updated residual drift below it, CG restarts from the
true one, so the report is the true residual of the q returned.

Every kernel is serial Numba (``nogil``): the results are the same bits whatever the thread
count. The sweeps, products and transfers index with unsigned numbers (Numba then leaves
out its negative-index test: 2x faster sweeps). Parallel sweeps (one colour a parallel
loop: the same bits) were measured and left out: on 2 cores no faster at 6,500 fluid cells,
5-10 % at 25,000, and 40-120x slower (medians) while another process held a core (each
V-cycle is ~25 parallel loops, each waiting for a descheduled thread). Measured
(``benchmarks/bench_flip_pressure.py``, a dam break's 6,750 and 24,334 fluid cells, tol
1e-4 and 1e-6, load ~2 on 2 cores): 8-11 iterations against MIC(0)'s 21-35, 3.2-4.6x faster
(2.2-2.9 ms against 7.5-9.3, 8.5-9.9 ms against 38.7-45.8).
"""

from __future__ import annotations

import numpy as np
from numba import njit, uintp
from numba.typed import List

from .mac import MacGrid
from .projection import AIR, FLUID, SOLID, SolveReport

__all__ = ["BOTTOM_CELLS", "mg_precondition", "solve_poisson_mg"]

BOTTOM_CELLS = 64
"""The hierarchy is coarsened until its coarsest grid has at most this many fluid cells
(or is one cell): that grid is solved directly by a dense Cholesky factor."""
BAND = 1
"""The boundary band: fluid cells with a cell that is not fluid (or outside the box) within
this many cells on each axis (a 3 x 3 x 3 neighbourhood for 1)."""
BOUNDARY_SWEEPS = 2
"""Gauss-Seidel sweeps over the boundary band before and after the red-black sweep."""
RB_SWEEPS = 1
"""Red-black Gauss-Seidel sweeps over every fluid cell, each way, on each level."""
PIVOT_FLOOR = 1e-10
"""A bottom Cholesky pivot below this fraction of the matrix's diagonal is dropped (that
unknown set to 0: the constant of a fluid region with no air, a closed container or one
whose air the coarsening has filled)."""


@njit(cache=True, nogil=True, inline="always")
def _label(cells, i, j, k):
    """Cell (i, j, k)'s label, SOLID outside the box (the walls)."""
    nx, ny, nz = cells.shape
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return SOLID
    return cells[i, j, k]


@njit(cache=True, nogil=True)
def _coarsen(cells, extra, coarse, coarse_extra):
    """``coarse``: the labels of the grid coarsened by 2 (FLUID if any child is, else AIR if
    any is, else SOLID; a child outside the box counts as none), ``coarse_extra`` the sum of
    the fluid children's ``extra`` over 8. One pass over the fine cells in their order: each
    coarse cell sums its children in (i, j, k) order."""
    nx, ny, nz = cells.shape
    # 1: some fluid child, 2: some air child (none: solid)
    seen = np.zeros(coarse.shape, dtype=np.int8)
    coarse_extra[:] = 0.0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = cells[i, j, k]
                ci, cj, ck = i >> 1, j >> 1, k >> 1
                if c == FLUID:
                    seen[ci, cj, ck] |= 1
                    coarse_extra[ci, cj, ck] += extra[i, j, k]
                elif c == AIR:
                    seen[ci, cj, ck] |= 2
    cx, cy, cz = coarse.shape
    for ci in range(cx):
        for cj in range(cy):
            for ck in range(cz):
                f = seen[ci, cj, ck]
                if f & 1:
                    coarse[ci, cj, ck] = FLUID
                    coarse_extra[ci, cj, ck] /= 8.0
                else:
                    coarse[ci, cj, ck] = AIR if f & 2 else SOLID


@njit(cache=True, nogil=True)
def _or_into(out, a):
    """out |= a (same sizes; a plain index loop, which LLVM vectorises)."""
    for m in range(out.size):
        out[m] |= a[m]


@njit(cache=True, nogil=True)
def _dilate(a, width, stride, span, n):
    """``a`` (flat) OR-dilated by ``width`` along the axis of ``stride`` (``n`` cells along
    it, ``span`` = n * stride the flat length of one run of it), the cells within
    ``width`` of its ends set (outside the box counts as not fluid). Whole shifted ranges
    of the flat array: what a shift wraps in at a run's end lands only on the cells that
    are then set."""
    out = a.copy()
    size = a.size
    for d in range(1, min(width, n) + 1):
        off = d * stride
        _or_into(out[: size - off], a[off:])
        _or_into(out[off:], a[: size - off])
    edge = min(width, n) * stride
    for base in range(0, size, span):
        for t in range(edge):
            out[base + t] = 1
            out[base + span - 1 - t] = 1
    return out


@njit(cache=True, nogil=True)
def _near_boundary(cells, width):
    """Per cell, whether a cell that is not fluid, or outside the box, lies within
    ``width`` cells on each axis (a dilation of the non-fluid cells, one axis at a time)."""
    nx, ny, nz = cells.shape
    flat = cells.ravel()
    a = np.empty(flat.size, dtype=np.uint8)
    for m in range(flat.size):
        a[m] = flat[m] != FLUID
    a = _dilate(a, width, 1, nz, nz)
    a = _dilate(a, width, nz, ny * nz, ny)
    a = _dilate(a, width, ny * nz, nx * ny * nz, nx)
    return a.reshape((nx, ny, nz))


@njit(cache=True, nogil=True)
def _numbering(cells):
    """The fluid cells' numbers (nx, ny, nz) int32, -1 off the fluid: the red cells ((i + j +
    k) even) first, then the black ones, each in x-slowest order; returns (numbers, fluid
    count, red count)."""
    nx, ny, nz = cells.shape
    index = np.full((nx, ny, nz), -1, dtype=np.int32)
    n_red = 0
    n = 0
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if cells[i, j, k] == FLUID:
                    n += 1
                    n_red += (i + j + k + 1) & 1
    r = 0
    kb = n_red
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if cells[i, j, k] == FLUID:
                    if (i + j + k) & 1 == 0:
                        index[i, j, k] = r
                        r += 1
                    else:
                        index[i, j, k] = kb
                        kb += 1
    return index, n, n_red


@njit(cache=True, nogil=True, inline="always")
def _number(index, i, j, k, dummy):
    """Cell (i, j, k)'s number, ``dummy`` where it is not fluid or lies outside the box."""
    nx, ny, nz = index.shape
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return dummy
    c = index[i, j, k]
    return dummy if c < 0 else c


@njit(cache=True, nogil=True)
def _level(cells, index, n, ix2, iy2, iz2, extra, band_width):
    """One level's operator on its fluid cells, numbered by :func:`_numbering` (vectors
    hold n + 1 values: the last, the *dummy*, is always 0, and stands for every neighbour
    that is not fluid): the 6 neighbours' numbers (n, 6: -x, +x, -y, +y, -z, +z), A's
    diagonal and its inverse (0 where the diagonal is: a fluid cell shut in by solid, left
    at q = 0), the cells' (i, j, k) (n, 3), and the numbers, in order, of the boundary band
    (fluid cells with a cell not fluid, or outside the box, within ``band_width``)."""
    nx, ny, nz = cells.shape
    near = _near_boundary(cells, band_width)
    nbr = np.empty((n, 6), dtype=np.int32)
    diag = np.zeros(n)
    idiag = np.zeros(n)
    at = np.empty((n, 3), dtype=np.int32)
    in_band = np.zeros(n, dtype=np.bool_)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = index[i, j, k]
                if c < 0:
                    continue
                d = extra[i, j, k]
                d += ix2 * (
                    (_label(cells, i - 1, j, k) != SOLID) + (_label(cells, i + 1, j, k) != SOLID)
                )
                d += iy2 * (
                    (_label(cells, i, j - 1, k) != SOLID) + (_label(cells, i, j + 1, k) != SOLID)
                )
                d += iz2 * (
                    (_label(cells, i, j, k - 1) != SOLID) + (_label(cells, i, j, k + 1) != SOLID)
                )
                diag[c] = d
                idiag[c] = 1.0 / d if d > 0.0 else 0.0
                nbr[c, 0] = _number(index, i - 1, j, k, n)
                nbr[c, 1] = _number(index, i + 1, j, k, n)
                nbr[c, 2] = _number(index, i, j - 1, k, n)
                nbr[c, 3] = _number(index, i, j + 1, k, n)
                nbr[c, 4] = _number(index, i, j, k - 1, n)
                nbr[c, 5] = _number(index, i, j, k + 1, n)
                at[c, 0] = i
                at[c, 1] = j
                at[c, 2] = k
                in_band[c] = near[i, j, k] != 0
    band = np.flatnonzero(in_band).astype(np.int32)
    return nbr, diag, idiag, at, band


@njit(cache=True, nogil=True)
def _parents(at, coarse_index, n_coarse):
    """The trilinear interpolation's 8 coarse cells (n, 8) of each fine cell (``at`` its (i,
    j, k)): slot 4a + 2b + c takes along x the parent i // 2 (a = 0, weight 3/4) or the
    parent's neighbour on i's side (a = 1, weight 1/4), likewise y with b and z with c; the
    coarse dummy ``n_coarse`` where that cell is not fluid or lies outside the box."""
    n = at.shape[0]
    par = np.empty((n, 8), dtype=np.int32)
    for c in range(n):
        i, j, k = at[c, 0], at[c, 1], at[c, 2]
        pi, pj, pk = i // 2, j // 2, k // 2
        oi = pi - 1 if i % 2 == 0 else pi + 1
        oj = pj - 1 if j % 2 == 0 else pj + 1
        ok = pk - 1 if k % 2 == 0 else pk + 1
        for a in range(2):
            x = pi if a == 0 else oi
            for b in range(2):
                y = pj if b == 0 else oj
                for d in range(2):
                    z = pk if d == 0 else ok
                    par[c, 4 * a + 2 * b + d] = _number(coarse_index, x, y, z, n_coarse)
    return par


_W = (
    27.0 / 64.0,
    9.0 / 64.0,
    9.0 / 64.0,
    3.0 / 64.0,
    9.0 / 64.0,
    3.0 / 64.0,
    3.0 / 64.0,
    1.0 / 64.0,
)
"""The trilinear weights of :func:`_parents`' 8 slots (products of 3/4 and 1/4)."""


@njit(cache=True, nogil=True, inline="always")
def _coupled(nbr, ix2, iy2, iz2, u, c):
    """Cell c's off-diagonal part of A applied to u, negated: the sum over the fluid
    neighbours of 1/h_a^2 times their u (the dummy's u is 0). ``c`` and the neighbours'
    numbers index as unsigned (``uintp``), here and in the kernels below: Numba then leaves
    out its test for a negative index, which made the sweeps 2x slower (the numbers are
    never negative)."""
    return (
        ix2 * (u[uintp(nbr[c, 0])] + u[uintp(nbr[c, 1])])
        + iy2 * (u[uintp(nbr[c, 2])] + u[uintp(nbr[c, 3])])
        + iz2 * (u[uintp(nbr[c, 4])] + u[uintp(nbr[c, 5])])
    )


@njit(cache=True, nogil=True)
def _apply(nbr, diag, ix2, iy2, iz2, q, out):
    """out = A q on the fluid cells."""
    for m in range(diag.size):
        c = uintp(m)
        out[c] = diag[c] * q[c] - _coupled(nbr, ix2, iy2, iz2, q, c)


@njit(cache=True, nogil=True)
def _residual(nbr, diag, ix2, iy2, iz2, q, b, r):
    """r = b - A q on the fluid cells."""
    for m in range(diag.size):
        c = uintp(m)
        r[c] = b[c] - diag[c] * q[c] + _coupled(nbr, ix2, iy2, iz2, q, c)


@njit(cache=True, nogil=True)
def _sweep_range(nbr, idiag, ix2, iy2, iz2, u, b, lo, hi, forward):
    """Gauss-Seidel over the cells numbered lo .. hi - 1 (one colour: the order among them
    is immaterial, a cell couples only to the other colour's)."""
    for m in range(lo, hi):
        c = uintp(m if forward else hi - 1 - (m - lo))
        u[c] = (b[c] + _coupled(nbr, ix2, iy2, iz2, u, c)) * idiag[c]


@njit(cache=True, nogil=True)
def _sweep_band(nbr, idiag, ix2, iy2, iz2, u, b, band, forward):
    """Gauss-Seidel over the boundary band's cells in their order, or in reverse for
    ``forward`` False (the adjoint sweep)."""
    n = band.size
    for m in range(n):
        c = uintp(band[uintp(m if forward else n - 1 - m)])
        u[c] = (b[c] + _coupled(nbr, ix2, iy2, iz2, u, c)) * idiag[c]


@njit(cache=True, nogil=True)
def _restrict(par, r, rc):
    """rc = P^T r / 8 (P: :func:`_prolong_add`'s interpolation; each coarse cell's weights
    sum to 1), summed in the fine cells' order."""
    rc[:] = 0.0
    for m in range(par.shape[0]):
        c = uintp(m)
        v = r[c] * 0.125
        for s in range(8):
            rc[uintp(par[c, s])] += _W[s] * v
    rc[rc.size - 1] = 0.0


@njit(cache=True, nogil=True)
def _prolong_add(par, uc, u):
    """u += P uc: the trilinear interpolation of the coarse cell centres' values (the
    dummy's 0: no fluid there) to the fine cell centres."""
    for m in range(par.shape[0]):
        c = uintp(m)
        s = 0.0
        for t in range(8):
            s += _W[t] * uc[uintp(par[c, t])]
        u[c] += s


@njit(cache=True, nogil=True)
def _bottom_factor(nbr, diag, ix2, iy2, iz2):
    """The coarsest grid's matrix as a dense lower Cholesky factor (n, n); a pivot below
    :data:`PIVOT_FLOOR` of its diagonal is dropped (its column of the factor 0: that unknown
    is solved as 0)."""
    n = diag.size
    a = np.zeros((n, n))
    w = (ix2, ix2, iy2, iy2, iz2, iz2)
    for c in range(n):
        a[c, c] = diag[c]
        for t in range(6):
            o = nbr[c, t]
            if o < n:
                a[c, o] = -w[t]
    lo = np.zeros((n, n))
    for c in range(n):
        s = a[c, c]
        for p in range(c):
            s -= lo[c, p] * lo[c, p]
        if s <= PIVOT_FLOOR * a[c, c] or s <= 0.0:
            continue  # dropped: column c of the factor stays 0
        piv = np.sqrt(s)
        lo[c, c] = piv
        for r in range(c + 1, n):
            t = a[r, c]
            for p in range(c):
                t -= lo[r, p] * lo[c, p]
            lo[r, c] = t / piv
    return lo


@njit(cache=True, nogil=True)
def _bottom_solve(lo, b, u):
    """u = (L L^T)^+ b on the coarsest grid, the dropped unknowns 0."""
    n = lo.shape[0]
    y = np.zeros(n)
    for m in range(n):
        if lo[m, m] == 0.0:
            continue
        s = b[m]
        for p in range(m):
            s -= lo[m, p] * y[p]
        y[m] = s / lo[m, m]
    for m in range(n - 1, -1, -1):
        if lo[m, m] == 0.0:
            u[m] = 0.0
            continue
        s = y[m]
        for p in range(m + 1, n):
            s -= lo[p, m] * u[p]
        u[m] = s / lo[m, m]


@njit(cache=True, nogil=True)
def _hierarchy(cells, hx, hy, hz, extra, bottom_cells, band_width):
    """The levels, finest first, coarsened from ``cells`` until at most ``bottom_cells``
    fluid cells are left (or one cell): (inv, n_red, nbr, diag, idiag, band, parents, at0,
    lo): inv (levels, 3) the 1/h^2, n_red (levels,) the red cells' count, then typed lists
    by level of :func:`_level`'s arrays and of :func:`_parents` (one fewer), the finest
    level's (i, j, k) and the coarsest level's Cholesky factor."""
    inv = np.zeros((64, 3))
    n_red = np.zeros(64, dtype=np.int64)
    nl = List()
    dl = List()
    il = List()
    bl = List()
    pl = List()
    c = cells
    e = extra
    h = np.array([hx, hy, hz])
    index, n, nr = _numbering(c)
    levels = 0
    at0 = np.empty((0, 3), dtype=np.int32)
    while True:
        nx, ny, nz = c.shape
        for a in range(3):
            inv[levels, a] = 1.0 / (h[a] * h[a])
        n_red[levels] = nr
        nbr, diag, idiag, at, band = _level(
            c, index, n, inv[levels, 0], inv[levels, 1], inv[levels, 2], e, band_width
        )
        if levels == 0:
            at0 = at
        nl.append(nbr)
        dl.append(diag)
        il.append(idiag)
        bl.append(band)
        levels += 1
        if n <= bottom_cells or (nx == 1 and ny == 1 and nz == 1) or levels == 64:
            break
        coarse = np.zeros(((nx + 1) // 2, (ny + 1) // 2, (nz + 1) // 2), dtype=np.int8)
        ce = np.zeros(coarse.shape)
        _coarsen(c, e, coarse, ce)
        c = coarse
        e = ce
        h = 2.0 * h
        index, n, nr = _numbering(c)
        pl.append(_parents(at, index, n))
    last = levels - 1
    lo = _bottom_factor(nl[last], dl[last], inv[last, 0], inv[last, 1], inv[last, 2])
    return inv[:levels].copy(), n_red[:levels].copy(), nl, dl, il, bl, pl, at0, lo


@njit(cache=True, nogil=True)
def _smooth(nbr, idiag, ix2, iy2, iz2, u, b, n_red, band, down, bsweeps, rbsweeps):
    """One level's smoother: going ``down``, boundary sweeps, red-black sweeps (red first)
    and boundary sweeps again; going up, its adjoint (the same in reverse order, each
    boundary sweep backwards, black first)."""
    n = idiag.size
    for _ in range(bsweeps):
        _sweep_band(nbr, idiag, ix2, iy2, iz2, u, b, band, down)
    for _ in range(rbsweeps):
        if down:
            _sweep_range(nbr, idiag, ix2, iy2, iz2, u, b, 0, n_red, True)
            _sweep_range(nbr, idiag, ix2, iy2, iz2, u, b, n_red, n, True)
        else:
            _sweep_range(nbr, idiag, ix2, iy2, iz2, u, b, n_red, n, False)
            _sweep_range(nbr, idiag, ix2, iy2, iz2, u, b, 0, n_red, False)
    for _ in range(bsweeps):
        _sweep_band(nbr, idiag, ix2, iy2, iz2, u, b, band, down)


@njit(cache=True, nogil=True)
def _vcycle(hier, ul, rhs, res, bsweeps, rbsweeps):
    """ul[0] = M^-1 rhs[0]: one V-cycle from a zero guess (``ul``, ``rhs``, ``res``: each
    level's correction, right-hand side and residual). The up-smoother is the adjoint of
    the down-smoother and the restriction P^T / 8, so M is symmetric positive definite."""
    inv, n_red, nl, dl, il, bl, pl, at0, lo = hier
    levels = inv.shape[0]
    for lv in range(levels - 1):
        u = ul[lv]
        u[:] = 0.0
        ix2, iy2, iz2 = inv[lv, 0], inv[lv, 1], inv[lv, 2]
        _smooth(
            nl[lv], il[lv], ix2, iy2, iz2, u, rhs[lv], n_red[lv], bl[lv], True, bsweeps, rbsweeps
        )
        _residual(nl[lv], dl[lv], ix2, iy2, iz2, u, rhs[lv], res[lv])
        _restrict(pl[lv], res[lv], rhs[lv + 1])
    _bottom_solve(lo, rhs[levels - 1], ul[levels - 1])
    for lv in range(levels - 2, -1, -1):
        u = ul[lv]
        ix2, iy2, iz2 = inv[lv, 0], inv[lv, 1], inv[lv, 2]
        _prolong_add(pl[lv], ul[lv + 1], u)
        _smooth(
            nl[lv], il[lv], ix2, iy2, iz2, u, rhs[lv], n_red[lv], bl[lv], False, bsweeps, rbsweeps
        )


@njit(cache=True, nogil=True)
def _dot(a, b, n):
    """The serial sum of a * b over the first n values (one order, whatever the thread
    count)."""
    s = 0.0
    for m in range(n):
        c = uintp(m)
        s += a[c] * b[c]
    return s


@njit(cache=True, nogil=True)
def _max_abs(a, n):
    """max |a| over the first n values."""
    s = 0.0
    for m in range(n):
        v = abs(a[uintp(m)])
        if v > s:
            s = v
    return s


@njit(cache=True, nogil=True)
def _mgpcg(
    cells, hx, hy, hz, extra, b3, q3, tol, max_iter, bottom_cells, band_width, bsweeps, rbsweeps
):
    """Multigrid-PCG for A q3 = b3 on the fluid cells, q3 from 0; returns (iterations, max
    |b - A q|, levels). When CG's updated residual reaches ``tol`` the true one is computed:
    if that has not, CG restarts from it (the report is always the true residual)."""
    hier = _hierarchy(cells, hx, hy, hz, extra, bottom_cells, band_width)
    inv, n_red, nl, dl, il, bl, pl, at, lo = hier
    levels = inv.shape[0]
    ul = List()
    rhs = List()
    res = List()
    for lv in range(levels):
        ul.append(np.zeros(dl[lv].size + 1))
        rhs.append(np.zeros(dl[lv].size + 1))
        res.append(np.zeros(dl[lv].size + 1))
    nbr, diag = nl[0], dl[0]
    ix2, iy2, iz2 = inv[0, 0], inv[0, 1], inv[0, 2]
    n = diag.size
    b = np.zeros(n + 1)
    for c in range(n):
        b[c] = b3[at[c, 0], at[c, 1], at[c, 2]]
    q = np.zeros(n + 1)
    r = b.copy()
    z = ul[0]
    s = np.zeros(n + 1)
    az = np.zeros(n + 1)
    rmax = _max_abs(r, n)
    it = 0
    restart = True
    sigma = 0.0
    while rmax > tol and it < max_iter:
        if restart:
            rhs[0][:] = r
            _vcycle(hier, ul, rhs, res, bsweeps, rbsweeps)
            s[:] = z
            sigma = _dot(z, r, n)
            restart = False
        it += 1
        _apply(nbr, diag, ix2, iy2, iz2, s, az)
        alpha = sigma / _dot(s, az, n)
        for m in range(n):
            c = uintp(m)
            q[c] += alpha * s[c]
            r[c] -= alpha * az[c]
        rmax = _max_abs(r, n)
        if rmax <= tol:
            _residual(nbr, diag, ix2, iy2, iz2, q, b, r)
            rmax = _max_abs(r, n)
            restart = True
            continue
        rhs[0][:] = r
        _vcycle(hier, ul, rhs, res, bsweeps, rbsweeps)
        sigma_new = _dot(z, r, n)
        beta = sigma_new / sigma
        for m in range(n):
            c = uintp(m)
            s[c] = z[c] + beta * s[c]
        sigma = sigma_new
    if not restart:
        _residual(nbr, diag, ix2, iy2, iz2, q, b, r)
        rmax = _max_abs(r, n)
    q3[:] = 0.0
    for c in range(n):
        q3[at[c, 0], at[c, 1], at[c, 2]] = q[c]
    return it, rmax, levels


@njit(cache=True, nogil=True)
def _valid_extra(cells, extra):
    """Whether ``extra`` is finite and >= 0 on every fluid cell."""
    for i in range(cells.shape[0]):
        for j in range(cells.shape[1]):
            for k in range(cells.shape[2]):
                if cells[i, j, k] == FLUID:
                    e = extra[i, j, k]
                    if not (np.isfinite(e) and e >= 0.0):
                        return False
    return True


def _checked(cells, g: MacGrid, b, extra_diag):
    """The arguments as the kernels take them: labels int8, b and extra_diag float64
    (zeros for None; the kernels read both on the fluid cells only); ``ValueError`` for
    another shape or an ``extra_diag`` that is negative or not finite on a fluid cell."""
    shape = (g.nx, g.ny, g.nz)
    cells = np.ascontiguousarray(cells, dtype=np.int8)
    b = np.asarray(b, dtype=np.float64)
    if cells.shape != shape or b.shape != shape:
        raise ValueError(f"cells {cells.shape} and b {b.shape} must be the grid's {shape}")
    if extra_diag is None:
        return cells, b, np.zeros(shape)
    extra = np.asarray(extra_diag, dtype=np.float64)
    if extra.shape != shape:
        raise ValueError(f"extra_diag {extra.shape} must be the grid's {shape}")
    if not _valid_extra(cells, extra):
        raise ValueError("extra_diag must be finite and >= 0 on the fluid cells")
    return cells, b, extra


def solve_poisson_mg(cells, g: MacGrid, b, *, tol: float, max_iter: int, extra_diag=None):
    """Solve A q = ``b`` (the module docstring's matrix, 1/m^2, on the fluid cells; ``b``
    (nx, ny, nz), read on the fluid cells only; ``extra_diag`` (nx, ny, nz) >= 0 added to
    A's diagonal on the fluid cells, none by default) by multigrid-preconditioned CG.
    Returns (q, :class:`.projection.SolveReport`), q 0 outside the fluid; ``tol``: the
    largest residual max |b - A q| left, in b's units, as for
    :func:`.projection.solve_poisson`, but the report's residual is the true one of the q
    returned (recomputed, not CG's updated one). ``ValueError`` for arrays of another shape
    or an ``extra_diag`` that is negative or not finite."""
    cells, b, extra = _checked(cells, g, b, extra_diag)
    q = np.zeros(b.shape)
    iterations, residual, _ = _mgpcg(
        cells,
        g.hx,
        g.hy,
        g.hz,
        extra,
        b,
        q,
        float(tol),
        int(max_iter),
        BOTTOM_CELLS,
        BAND,
        BOUNDARY_SWEEPS,
        RB_SWEEPS,
    )
    return q, SolveReport(int(iterations), float(residual), bool(residual <= tol))


@njit(cache=True, nogil=True)
def _precondition(cells, hx, hy, hz, extra, r3, bottom_cells, band_width, bsweeps, rbsweeps):
    """z = M^-1 r3 (one V-cycle) on the fluid cells, as an (nx, ny, nz) array, and the
    number of levels."""
    hier = _hierarchy(cells, hx, hy, hz, extra, bottom_cells, band_width)
    inv, n_red, nl, dl, il, bl, pl, at, lo = hier
    ul = List()
    rhs = List()
    res = List()
    for lv in range(inv.shape[0]):
        ul.append(np.zeros(dl[lv].size + 1))
        rhs.append(np.zeros(dl[lv].size + 1))
        res.append(np.zeros(dl[lv].size + 1))
    for c in range(at.shape[0]):
        rhs[0][c] = r3[at[c, 0], at[c, 1], at[c, 2]]
    _vcycle(hier, ul, rhs, res, bsweeps, rbsweeps)
    z3 = np.zeros(r3.shape)
    for c in range(at.shape[0]):
        z3[at[c, 0], at[c, 1], at[c, 2]] = ul[0][c]
    return z3, inv.shape[0]


def mg_precondition(cells, g: MacGrid, r, extra_diag=None):
    """The preconditioner applied once, M^-1 ``r`` (one V-cycle from 0; (nx, ny, nz), 0 off
    the fluid), and the hierarchy's number of levels: for tests and diagnostics."""
    cells, r, extra = _checked(cells, g, r, extra_diag)
    z, levels = _precondition(
        cells, g.hx, g.hy, g.hz, extra, r, BOTTOM_CELLS, BAND, BOUNDARY_SWEEPS, RB_SWEEPS
    )
    return z, int(levels)
