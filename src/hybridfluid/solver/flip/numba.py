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
per node; the scatter, 27 nodes per particle. The substep uses the scatter, in parallel
(:func:`p2g_all`): the nodes are cut into slabs of whole cell layers (along the longer of
y and z), one a thread, and each slab scatters every particle that reaches its nodes (a
particle near a slab's edge is visited by both, each writing its own nodes): no two tasks
write one node, each node still sums its particles in slot order, so the bits are the
serial scatter's for any thread count. A slab scatters the three components together
(:func:`_scatter_window3`): each particle's weights along an axis computed once for the
nodes on cell faces and once for those at cell centres, 6 evaluations instead of 9 (the
same values; 50k particles 9.1 -> 7.9 ms on one thread).

**Grid to particle**: v_pa = sum_i w_ip u_i and c_pa = D^-1 sum_i w_ip u_i (x_i - x_p),
D^-1 = diag(4 / h_b^2) (APIC's affine vector of component a: the row a of C_p).
"""

from __future__ import annotations

import numpy as np
from numba import get_num_threads, njit, prange, uintp

from .advection import _into_box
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
def sort_by_cell(pos, ids, g, order, start):
    """Counting sort of the particles (``pos`` (3, N), particle ids ``ids`` (N), a
    permutation of 0..N-1) by MAC cell, x fastest, and within a cell by particle id:
    ``order[k]`` is the row in slot k, ``start[c]:start[c + 1]`` the slots of cell c
    (``start`` has n_cells + 1 entries). Positions outside the box count in the nearest
    cell. The order depends on the positions and ids only, not on the order the rows come
    in (as :func:`hybridfluid.grid.counting_sort`): a substep sorted from the previous
    substep's order and one sorted from the user's state give the same slots, so the
    transfers' sums, and the run to the bit, do not depend on where a call began."""
    n = pos.shape[1]
    cell = np.empty(n, dtype=np.int64)
    by_id = np.empty(n, dtype=np.int64)
    start[:] = 0
    for p in range(n):
        cx = _cell(pos[0, p], g.lo_x, g.hx, g.nx)
        cy = _cell(pos[1, p], g.lo_y, g.hy, g.ny)
        cz = _cell(pos[2, p], g.lo_z, g.hz, g.nz)
        c = (cz * g.ny + cy) * g.nx + cx
        cell[p] = c
        # unsigned indices: Numba leaves out its negative-index test
        start[uintp(c + 1)] += 1
        by_id[uintp(ids[p])] = p
    for c in range(start.shape[0] - 1):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    for j in range(n):
        p = by_id[j]
        c = uintp(cell[p])
        order[uintp(fill[c])] = p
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
                    # unsigned: Numba leaves out its negative-index test (10 % faster)
                    node = u[uintp(bx + a + PAD), uintp(by + b + PAD), uintp(bz + c + PAD)]
                    wu = wx[a] * wyz * node
                    v += wu
                    cx += wu * (x_i - px)
                    cy += wu * (y_i - py)
                    cz += wu * (z_i - pz)
        vel[p] = v
        aff[0, p] = cx * dx2
        aff[1, p] = cy * dy2
        aff[2, p] = cz * dz2


@njit(cache=True, nogil=True, inline="always")
def _scatter_particle(u, m, window, bx, wx, by, wy, bz, wz, ox, oy, oz, vp, a, px, py, pz, mass, g):
    """One particle's 27 contributions to one component (its nodes' offsets ``ox, oy, oz``,
    base nodes and weights ``bx, wx`` ... along each axis, its velocity component ``vp`` and
    affine vector ``a``) added to ``u`` (momentum) and ``m`` (mass) at the nodes inside
    ``window`` (:func:`_scatter_window`); the others skipped, their weights never
    computed."""
    j0, j1, k0, k1 = window[0], window[1], window[2], window[3]
    a0, a1, a2 = a
    # x outermost, z innermost: the stored arrays' order (one contribution per node and
    # particle, so the order within a particle changes no sum)
    jb = by + PAD
    kb = bz + PAD
    if jb >= j0 and jb + 3 <= j1 and kb >= k0 and kb + 3 <= k1:
        # all 27 nodes in the window: the same sums without the tests (17 % faster)
        for i in range(3):
            gi = bx + i
            tx = a0 * (g.lo_x + (gi + ox) * g.hx - px)
            for j in range(3):
                gj = by + j
                txy = tx + a1 * (g.lo_y + (gj + oy) * g.hy - py)
                wxy = wx[i] * wy[j]
                for k in range(3):
                    gk = bz + k
                    lin = txy + a2 * (g.lo_z + (gk + oz) * g.hz - pz)
                    wm = wxy * wz[k] * mass
                    # unsigned indices: no negative-index test (6 % faster)
                    ii, jj, kk = uintp(gi + PAD), uintp(gj + PAD), uintp(gk + PAD)
                    m[ii, jj, kk] += wm
                    u[ii, jj, kk] += wm * (vp + lin)
        return
    for i in range(3):
        gi = bx + i
        tx = a0 * (g.lo_x + (gi + ox) * g.hx - px)
        for j in range(3):
            gj = by + j
            jj = gj + PAD
            if jj < j0 or jj >= j1:
                continue
            # ((a0 dx + a1 dy) + a2 dz) and ((wx wy) wz), as the gather adds them
            txy = tx + a1 * (g.lo_y + (gj + oy) * g.hy - py)
            wxy = wx[i] * wy[j]
            for k in range(3):
                gk = bz + k
                kk = gk + PAD
                if kk < k0 or kk >= k1:
                    continue
                lin = txy + a2 * (g.lo_z + (gk + oz) * g.hz - pz)
                # a zero weight adds +-0: no sum changes, as the gather's skip
                wm = wxy * wz[k] * mass
                ii = uintp(gi + PAD)
                m[ii, uintp(jj), uintp(kk)] += wm
                u[ii, uintp(jj), uintp(kk)] += wm * (vp + lin)


@njit(cache=True, nogil=True, inline="always")
def _window_zero(u, m, window):
    for i in range(u.shape[0]):
        for j in range(window[0], window[1]):
            for k in range(window[2], window[3]):
                u[i, j, k] = 0.0
                m[i, j, k] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _window_divide(u, m, window):
    """The window's momentum over its mass: the velocity (0 where no particle reaches)."""
    for i in range(u.shape[0]):
        for j in range(window[0], window[1]):
            for k in range(window[2], window[3]):
                mi = m[i, j, k]
                u[i, j, k] = u[i, j, k] / mi if mi > 0.0 else 0.0


@njit(cache=True, nogil=True)
def _scatter_window(axis, pos, vel, aff, mass, g: MacGrid, u, m, slots, window):
    """The scatter of component ``axis`` into the stored nodes of ``window`` (j0, j1, k0,
    k1: the nodes [j0, j1) along y and [k0, k1) along z, every x) from the particles of the
    slot ranges ``slots`` (R, 2), in order: ``u`` and ``m`` are set there (0 where no
    particle reaches) and nowhere else. A node outside the window is skipped, its weight
    never computed: every node of the window sums its particles in slot order with the
    arithmetic of the whole-grid scatter, whatever the window, when the ranges hold every
    particle that reaches the window in slot order (:func:`_slab_slots`)."""
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    _window_zero(u, m, window)
    for r in range(slots.shape[0]):
        for p in range(slots[r, 0], slots[r, 1]):
            px, py, pz = pos[0, p], pos[1, p], pos[2, p]
            bx, wx0, wx1, wx2 = _weights((px - g.lo_x) / g.hx - ox)
            by, wy0, wy1, wy2 = _weights((py - g.lo_y) / g.hy - oy)
            bz, wz0, wz1, wz2 = _weights((pz - g.lo_z) / g.hz - oz)
            _scatter_particle(
                u, m, window, bx, (wx0, wx1, wx2), by, (wy0, wy1, wy2), bz, (wz0, wz1, wz2),
                ox, oy, oz, vel[p], (aff[0, p], aff[1, p], aff[2, p]), px, py, pz, mass, g,
            )  # fmt: skip
    _window_divide(u, m, window)


@njit(cache=True, nogil=True)
def _scatter_window3(pos, vel, aff, mass, g: MacGrid, u0, u1, u2, m0, m1, m2, slots, windows):
    """:func:`_scatter_window` of the three components at once (``windows`` (3, 4), one a
    component): each particle's weights along an axis computed once for the nodes on cell
    faces (its own component's) and once for those at cell centres (the others'), the
    values :func:`_scatter_window` computes (t - 0 is t); every node's sum as there: the
    same bits (12 % faster on one thread at 50k)."""
    _window_zero(u0, m0, windows[0])
    _window_zero(u1, m1, windows[1])
    _window_zero(u2, m2, windows[2])
    for r in range(slots.shape[0]):
        for p in range(slots[r, 0], slots[r, 1]):
            px, py, pz = pos[0, p], pos[1, p], pos[2, p]
            tx = (px - g.lo_x) / g.hx
            ty = (py - g.lo_y) / g.hy
            tz = (pz - g.lo_z) / g.hz
            fx, fx0, fx1, fx2 = _weights(tx)
            fy, fy0, fy1, fy2 = _weights(ty)
            fz, fz0, fz1, fz2 = _weights(tz)
            cx, cx0, cx1, cx2 = _weights(tx - 0.5)
            cy, cy0, cy1, cy2 = _weights(ty - 0.5)
            cz, cz0, cz1, cz2 = _weights(tz - 0.5)
            wfx, wfy, wfz = (fx0, fx1, fx2), (fy0, fy1, fy2), (fz0, fz1, fz2)
            wcx, wcy, wcz = (cx0, cx1, cx2), (cy0, cy1, cy2), (cz0, cz1, cz2)
            _scatter_particle(
                u0, m0, windows[0], fx, wfx, cy, wcy, cz, wcz, 0.0, 0.5, 0.5, vel[0, p],
                (aff[0, 0, p], aff[0, 1, p], aff[0, 2, p]), px, py, pz, mass, g,
            )  # fmt: skip
            _scatter_particle(
                u1, m1, windows[1], cx, wcx, fy, wfy, cz, wcz, 0.5, 0.0, 0.5, vel[1, p],
                (aff[1, 0, p], aff[1, 1, p], aff[1, 2, p]), px, py, pz, mass, g,
            )  # fmt: skip
            _scatter_particle(
                u2, m2, windows[2], cx, wcx, cy, wcy, fz, wfz, 0.5, 0.5, 0.0, vel[2, p],
                (aff[2, 0, p], aff[2, 1, p], aff[2, 2, p]), px, py, pz, mass, g,
            )  # fmt: skip
    _window_divide(u0, m0, windows[0])
    _window_divide(u1, m1, windows[1])
    _window_divide(u2, m2, windows[2])


@njit(cache=True, nogil=True)
def p2g_scatter(axis, pos, vel, aff, mass, g: MacGrid, u, m):
    """:func:`p2g` as a serial scatter: each particle, in slot order, adds to its 27 nodes.
    Every node then sums its particles in slot order, as the gather does, with the same
    arithmetic: the same bits (``u`` and ``m`` are overwritten; the momentum is summed in
    ``u``, no scratch array)."""
    slots = np.empty((1, 2), dtype=np.int64)
    slots[0, 0] = 0
    slots[0, 1] = pos.shape[1]
    window = np.array([0, u.shape[1], 0, u.shape[2]], dtype=np.int64)
    _scatter_window(axis, pos, vel, aff, mass, g, u, m, slots, window)


@njit(cache=True, nogil=True, inline="always")
def _slot_cell(pos, p, g):
    """The cell of particle ``p`` as :func:`sort_by_cell` counts it (x fastest)."""
    cx = _cell(pos[0, p], g.lo_x, g.hx, g.nx)
    cy = _cell(pos[1, p], g.lo_y, g.hy, g.ny)
    cz = _cell(pos[2, p], g.lo_z, g.hz, g.nz)
    return (cz * g.ny + cy) * g.nx + cx


@njit(cache=True, nogil=True)
def _first_slot(pos, g, cell):
    """The first slot whose particle's cell is ``cell`` or later (``pos`` in slot order):
    a binary search."""
    lo, hi = 0, pos.shape[1]
    while lo < hi:
        mid = (lo + hi) // 2
        if _slot_cell(pos, mid, g) < cell:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def _slab_slots(pos, g: MacGrid, slabs):
    """The slabs of the parallel scatter: ``slabs`` of whole cell layers along the longer
    of y and z (``axis``, returned), as equal in particles as the layers allow. Returns
    (axis, bounds (S + 1) in cell layers, slots (S, R, 2): the slot ranges of the particles
    that reach each slab's nodes, in slot order)."""
    n = pos.shape[1]
    sa = 1 if g.ny > g.nz else 2
    nl = g.ny if sa == 1 else g.nz
    rows = g.nz if sa == 1 else 1
    # the first slot of every (row, layer): y layers within each z row, or z layers
    first = np.empty((rows, nl + 1), dtype=np.int64)
    for r in range(rows):
        for c in range(nl + 1):
            if sa == 1:
                first[r, c] = _first_slot(pos, g, (r * g.ny + c) * g.nx)
            else:
                first[r, c] = _first_slot(pos, g, c * g.ny * g.nx)
    count = np.zeros(nl, dtype=np.int64)
    for r in range(rows):
        for c in range(nl):
            count[c] += first[r, c + 1] - first[r, c]
    s_n = max(1, min(slabs, nl))
    bounds = np.empty(s_n + 1, dtype=np.int64)
    bounds[0] = 0
    bounds[s_n] = nl
    acc = 0
    c = 0
    for s in range(1, s_n):
        # at least one layer a slab, and enough left for the slabs after it
        while c < nl - (s_n - s) and (c < bounds[s - 1] + 1 or acc * s_n < s * n):
            acc += count[c]
            c += 1
        bounds[s] = c
    slots = np.empty((s_n, rows, 2), dtype=np.int64)
    for s in range(s_n):
        # a particle in layer c reaches the nodes c - 1 .. c + 2 along the axis (those of
        # the cell centres c - 1 .. c + 1); one outside the box counts in the edge layer,
        # and its nodes lie beyond that layer's
        lo = min(max(bounds[s] - 2, 0), nl - 1)
        hi = max(min(bounds[s + 1], nl - 1), 0)
        for r in range(rows):
            slots[s, r, 0] = first[r, lo]
            slots[s, r, 1] = first[r, hi + 1]
    return sa, bounds, slots


def p2g_all(pos, vel, aff, mass, g: MacGrid, u0, u1, u2, m0, m1, m2):
    """:func:`p2g_scatter` of the three components at once, in parallel over slabs of
    nodes (:func:`_slab_slots`, one slab a thread, its three components together): each
    task writes the nodes of its own slab, scattering every particle that reaches them, in
    slot order. So
    every node sums its particles in slot order as the serial scatter does: the same bits
    as three serial calls, for any thread count (the slabs change with it, the sums do
    not). ``pos`` (3, N) sorted by cell (:func:`sort_by_cell`), ``vel`` (3, N), ``aff``
    (3, 3, N) in slot order."""
    _p2g_slabs(pos, vel, aff, mass, g, u0, u1, u2, m0, m1, m2, get_num_threads())


@njit(cache=True, nogil=True, parallel=True)
def _p2g_slabs(pos, vel, aff, mass, g: MacGrid, u0, u1, u2, m0, m1, m2, slabs):
    """:func:`p2g_all` in ``slabs`` slabs (at most)."""
    us = (u0, u1, u2)
    sa, bounds, slots = _slab_slots(pos, g, slabs)
    s_n = bounds.shape[0] - 1
    # windows[s, axis]: slab s of component axis
    windows = np.empty((s_n, 3, 4), dtype=np.int64)
    for s in range(s_n):
        for axis in range(3):
            shape = us[axis].shape
            lo = 0 if s == 0 else PAD + bounds[s]
            hi = shape[sa] if s == s_n - 1 else PAD + bounds[s + 1]
            w = windows[s, axis]
            if sa == 1:
                w[0], w[1], w[2], w[3] = lo, hi, 0, shape[2]
            else:
                w[0], w[1], w[2], w[3] = 0, shape[1], lo, hi
    # one slab a task, its three components together (the weights shared)
    for s in prange(s_n):
        _scatter_window3(pos, vel, aff, mass, g, u0, u1, u2, m0, m1, m2, slots[s], windows[s])


@njit(cache=True, nogil=True, parallel=True)
def _gather(order, pos, vel, ids, affine, apic, g: MacGrid, xs, vs, aff, out_ids):
    """Row k of the float64 work arrays from row ``order[k]`` of the buffers (the state's
    dtype): positions (clamped into the box of ``g``, as the advection leaves them: only a
    state set from outside, or a NaN, can lie beyond), velocities, APIC's affine matrices (0
    unless ``apic``), particle ids."""
    for k in prange(order.shape[0]):
        i = uintp(order[k])  # unsigned: no negative-index test
        xs[0, k] = _into_box(pos[0, i], g.lo_x, g.nx, g.hx)
        xs[1, k] = _into_box(pos[1, i], g.lo_y, g.ny, g.hy)
        xs[2, k] = _into_box(pos[2, i], g.lo_z, g.nz, g.hz)
        for a in range(3):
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
        self._work: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        """The float64 work arrays (positions, velocities, affine matrices in slot order),
        kept between substeps (each substep's are copied out before the next)."""
        self._outs: list = []
        """Two :class:`~hybridfluid.solver.flip.step.StepBuffers` sets, one a substep in
        turn: a substep's outputs (its affine matrices, which the next substep gathers
        from) stay valid through the next substep."""
        self._turn = 0

    def substep(self, params, g: MacGrid, dt: float, affine: np.ndarray, spacing: float):
        """Advance the current particles by ``dt`` on grid ``g`` (``affine``: their APIC
        matrices in the current buffers' order); returns the
        :class:`~hybridfluid.solver.flip.step.StepOut` (the new affine matrices in the new
        order, the solves' reports). Fills the backend's ``p`` (Pa, from the grid) and
        ``rho`` (from the particles on the grid) in the new order."""
        from .step import StepBuffers, extrapolation_layers

        b = self.backend
        if self.pipe is None or self.pipe.g != g:
            geo = self.geometry
            self.pipe = self._pipeline(g, geo.boxes, geo.spheres, surface="density")
        src, dst = b.sort_source()
        order = self.pipe.order(src.pos, src.ids)
        n = len(order)
        if self._work is None or self._work[0].shape[1] != n:
            self._work = (np.empty((3, n)), np.empty((3, n)), np.empty((3, 3, n)))
            self._outs = [StepBuffers.empty(n), StepBuffers.empty(n)]
        xs, vs, aff = self._work
        into = self._outs[self._turn]
        self._turn = 1 - self._turn
        apic = params.flip_transfer == "apic"
        # FLIP's particles carry no affine matrix
        _gather(order, src.pos, src.vel, src.ids, affine, apic, g, xs, vs, aff, dst.ids)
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
            into=into,
        )
        dst.pos[...] = xs
        dst.vel[...] = out.vel
        b.set_current(dst)
        self.ids = dst.ids.copy()
        b.p[...] = out.p
        b.rho[...] = out.rho
        return out
