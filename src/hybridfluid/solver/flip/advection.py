"""The FLIP/APIC solver's grid velocity away from the fluid and the particles' motion
through it (issue 14, in progress): velocity extrapolation into air, the ghost nodes
around the box, trilinear sampling of the MAC faces, and RK2 advection.

- **Extrapolation** (Bridson 2015, 4.5): a face is *known* after the projection when a
  fluid cell touches it; each sweep gives every unknown face with known neighbours (the six
  along the grid axes) their mean and marks it known, ``layers`` times. Sweeps are Jacobi
  (every mean from the faces known before the sweep): the result does not depend on the
  visiting order. Each sweep visits only the band next to the previous sweep's new faces
  as lists of index triples (3 layers of one component at 50k particles: 1.1 -> 0.3 ms, the
  same bits as the full-grid sweeps).
- **Obstacles** (solid cells, :mod:`.solids`): a face between a fluid and a solid cell is
  known (its normal velocity 0, from the projection) and extends into the air like any
  other; the faces inside an obstacle (between two solid cells) are unknown, so they take
  the fluid's velocity next to them: for a face tangential to the obstacle's surface that
  is the fluid's tangential velocity continued into it (free slip for the trilinear
  sampling of a particle in the cell next to the obstacle, which reads a face half a cell
  inside). After the sweeps :func:`zero_solid_faces` puts the normal velocity back to 0 on
  every face between a solid cell and one that is not (the air-side ones, which the sweeps
  filled), so no sampled velocity points into an obstacle through its surface faces.
- **Ghost nodes**: the :data:`~.mac.PAD` layers outside the box copy the nearest face
  inside (a zero gradient: free slip for the tangential components); the normal component
  on the walls stays 0.
- **Advection**: the explicit midpoint rule through the trilinear interpolation of the
  faces, x* = x + dt/2 u(x), x' = x + dt u(x*), then a clamp into the box (a sliver inside
  its walls). Exact for a uniform field, second order in dt.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange, uintp

from .mac import PAD, MacGrid
from .projection import FLUID, SOLID

__all__ = [
    "advect",
    "extend_all",
    "extrapolate",
    "fill_ghosts",
    "known_faces",
    "sample",
    "zero_solid_faces",
]

CLAMP_MARGIN = 1e-6
"""The clamp keeps particles this fraction of a cell inside the walls."""


@njit(cache=True, nogil=True)
def known_faces(cells, axis, known):
    """``known`` (the stored face shape of ``axis``): 1 where a fluid cell touches the
    face, else 0."""
    known[:] = 0
    nx, ny, nz = cells.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if cells[i, j, k] != FLUID:
                    continue
                known[PAD + i, PAD + j, PAD + k] = 1
                if axis == 0:
                    known[PAD + i + 1, PAD + j, PAD + k] = 1
                elif axis == 1:
                    known[PAD + i, PAD + j + 1, PAD + k] = 1
                else:
                    known[PAD + i, PAD + j, PAD + k + 1] = 1


@njit(cache=True, nogil=True)
def extrapolate(u, known, layers):
    """Extend ``u`` from its known faces into the unknown ones, ``layers`` sweeps (in place;
    ``known``, 1 on the known faces and 0 elsewhere, is updated).

    Each sweep is a Jacobi sweep restricted to the band where it changes anything: the
    unknown faces next to the faces the previous sweep made known (the first sweep: next to
    the known ones). Their means are computed from the faces known before the sweep, then
    written: no face reads one written in the same sweep, so the visiting order changes
    nothing, and each mean adds its neighbours in the order of the full-grid sweep."""
    sx, sy, sz = u.shape
    # the front (the faces the last sweep made known) and the band, as index triples: the
    # first front is the known faces, every band distinct faces unknown at the start (one
    # pass marks and lists the known faces)
    cap = sx * sy * sz
    front = np.empty((cap, 3), dtype=np.int32)
    nf = 0
    for i in range(sx):
        for j in range(sy):
            for k in range(sz):
                if known[i, j, k] != 0:
                    known[i, j, k] = 1
                    front[nf, 0], front[nf, 1], front[nf, 2] = i, j, k
                    nf += 1
    if layers <= 0 or nf == 0:
        return
    band = np.empty((cap - nf, 3), dtype=np.int32)
    means = np.empty(cap - nf)
    for _ in range(layers):
        # the band: unknown neighbours of the front, each once (marked -1 while pending)
        nb = 0
        for t in range(nf):
            i, j, k = front[t, 0], front[t, 1], front[t, 2]
            for di, dj, dk in (
                (-1, 0, 0),
                (1, 0, 0),
                (0, -1, 0),
                (0, 1, 0),
                (0, 0, -1),
                (0, 0, 1),
            ):
                a, b, d = i + di, j + dj, k + dk
                # unsigned once checked: Numba leaves out its negative-index test
                if 0 <= a < sx and 0 <= b < sy and 0 <= d < sz:
                    ua, ub, ud = uintp(a), uintp(b), uintp(d)
                    if known[ua, ub, ud] != 0:
                        continue
                    known[ua, ub, ud] = -1
                    band[nb, 0], band[nb, 1], band[nb, 2] = a, b, d
                    nb += 1
        for t in range(nb):
            i, j, k = band[t, 0], band[t, 1], band[t, 2]
            s = 0.0
            c = 0
            for di, dj, dk in (
                (-1, 0, 0),
                (1, 0, 0),
                (0, -1, 0),
                (0, 1, 0),
                (0, 0, -1),
                (0, 0, 1),
            ):
                a, b, d = i + di, j + dj, k + dk
                if 0 <= a < sx and 0 <= b < sy and 0 <= d < sz:
                    ua, ub, ud = uintp(a), uintp(b), uintp(d)
                    if known[ua, ub, ud] == 1:
                        s += u[ua, ub, ud]
                        c += 1
            means[t] = s / c  # c >= 1: a face of the front is known
        for t in range(nb):
            i, j, k = band[t, 0], band[t, 1], band[t, 2]
            u[i, j, k] = means[t]
            known[i, j, k] = 1
        front, band = band, front
        nf = nb
        if nf == 0:
            break


@njit(cache=True, nogil=True)
def zero_solid_faces(cells, axis, u):
    """Set ``u`` (component ``axis``, stored with its ghost nodes) to 0 on every face between
    a solid cell and a cell that is not (the obstacles' surface faces: no flow into a
    static obstacle); faces between two solid cells are left alone (see the module
    docstring). To be called after :func:`extrapolate`, before :func:`fill_ghosts`."""
    nx, ny, nz = cells.shape
    di = 1 if axis == 0 else 0
    dj = 1 if axis == 1 else 0
    dk = 1 if axis == 2 else 0
    for i in range(di, nx):
        for j in range(dj, ny):
            for k in range(dk, nz):
                a = cells[i - di, j - dj, k - dk] == SOLID
                b = cells[i, j, k] == SOLID
                if a != b:
                    u[PAD + i, PAD + j, PAD + k] = 0.0


@njit(cache=True, nogil=True)
def fill_ghosts(u, axis, g: MacGrid):
    """The ghost layers copy the nearest face inside the box; the walls' normal faces
    (component ``axis`` on its own axis' first and last face) are set to 0."""
    n = (g.nx, g.ny, g.nz)
    sx, sy, sz = u.shape
    inner_hi = (
        PAD + n[0] + (1 if axis == 0 else 0) - 1,
        PAD + n[1] + (1 if axis == 1 else 0) - 1,
        PAD + n[2] + (1 if axis == 2 else 0) - 1,
    )
    # every ghost node reads an inner one: the visiting order changes nothing; an inner row
    # (i and j inside) has ghost nodes only at its two ends along z
    khi = inner_hi[2]
    for i in range(sx):
        ci = min(max(i, PAD), inner_hi[0])
        for j in range(sy):
            cj = min(max(j, PAD), inner_hi[1])
            if ci != i or cj != j:
                for k in range(sz):
                    u[i, j, k] = u[ci, cj, min(max(k, PAD), khi)]
            else:
                for k in range(PAD):
                    u[i, j, k] = u[i, j, PAD]
                for k in range(khi + 1, sz):
                    u[i, j, k] = u[i, j, khi]
    if axis == 0:
        u[PAD, :, :] = 0.0
        u[PAD + g.nx, :, :] = 0.0
    elif axis == 1:
        u[:, PAD, :] = 0.0
        u[:, PAD + g.ny, :] = 0.0
    else:
        u[:, :, PAD] = 0.0
        u[:, :, PAD + g.nz] = 0.0


@njit(cache=True, nogil=True, parallel=True)
def extend_all(cells, u, v, w, ku, kv, kw, layers, g: MacGrid, obstacles):
    """The three components' velocity beyond the fluid, one component a task:
    :func:`known_faces` into ``ku, kv, kw``, :func:`extrapolate` ``layers`` sweeps, with
    ``obstacles`` :func:`zero_solid_faces`, then :func:`fill_ghosts`. The components share
    nothing but the read-only ``cells``: the bits of the three serial calls, for any thread
    count."""
    us = (u, v, w)
    ks = (ku, kv, kw)
    for axis in prange(3):
        known_faces(cells, axis, ks[axis])
        extrapolate(us[axis], ks[axis], layers)
        if obstacles:
            zero_solid_faces(cells, axis, us[axis])
        fill_ghosts(us[axis], axis, g)


@njit(cache=True, nogil=True, inline="always")
def _trilinear(u, axis, x, y, z, g):
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    sx = (x - g.lo_x) / g.hx - ox
    sy = (y - g.lo_y) / g.hy - oy
    sz = (z - g.lo_z) / g.hz - oz
    i = int(np.floor(sx))
    j = int(np.floor(sy))
    k = int(np.floor(sz))
    fx, fy, fz = sx - i, sy - j, sz - k
    i += PAD
    j += PAD
    k += PAD
    c00 = u[i, j, k] * (1.0 - fx) + u[i + 1, j, k] * fx
    c10 = u[i, j + 1, k] * (1.0 - fx) + u[i + 1, j + 1, k] * fx
    c01 = u[i, j, k + 1] * (1.0 - fx) + u[i + 1, j, k + 1] * fx
    c11 = u[i, j + 1, k + 1] * (1.0 - fx) + u[i + 1, j + 1, k + 1] * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz


@njit(cache=True, nogil=True, inline="always")
def _velocity(u, v, w, x, y, z, g):
    return _trilinear(u, 0, x, y, z, g), _trilinear(v, 1, x, y, z, g), _trilinear(w, 2, x, y, z, g)


@njit(cache=True, nogil=True, inline="always")
def _inside(x, lo, n, h):
    """``x`` clamped into the box along one axis, CLAMP_MARGIN cells inside its walls (the
    advection's, the volume correction's and, NaN-safe, the transfers' :func:`_into_box`)."""
    m = CLAMP_MARGIN * h
    return min(max(x, lo + m), lo + n * h - m)


@njit(cache=True, nogil=True, inline="always")
def _into_box(x, lo, n, h):
    """:func:`_inside`, a NaN to the low side: the transfers' node indices of a position
    outside the box (a state set from outside, or a NaN) would lie outside the arrays."""
    m = CLAMP_MARGIN * h
    low = lo + m
    if not x >= low:
        return low
    return min(x, lo + n * h - m)


@njit(cache=True, nogil=True, parallel=True)
def sample(pos, u, v, w, g: MacGrid, out):
    """``out`` (3, N): the trilinear face velocity at ``pos`` (3, N), clamped into the box."""
    for p in prange(pos.shape[1]):
        x = _inside(pos[0, p], g.lo_x, g.nx, g.hx)
        y = _inside(pos[1, p], g.lo_y, g.ny, g.hy)
        z = _inside(pos[2, p], g.lo_z, g.nz, g.hz)
        out[0, p], out[1, p], out[2, p] = _velocity(u, v, w, x, y, z, g)


@njit(cache=True, nogil=True, inline="always")
def _flat_strides(u0, u1, u2):
    """The three stored arrays flattened (views: they are C-contiguous) and their (y·z, z)
    strides in elements, (3, 2)."""
    st = np.empty((3, 2), dtype=np.int64)
    st[0, 0], st[0, 1] = u0.shape[1] * u0.shape[2], u0.shape[2]
    st[1, 0], st[1, 1] = u1.shape[1] * u1.shape[2], u1.shape[2]
    st[2, 0], st[2, 1] = u2.shape[1] * u2.shape[2], u2.shape[2]
    return u0.reshape(-1), u1.reshape(-1), u2.reshape(-1), st


@njit(cache=True, nogil=True, parallel=True)
def advect(pos, u, v, w, g: MacGrid, dt):
    """Move ``pos`` (3, N) through the faces' velocity by the midpoint rule, in place, and
    clamp it into the box."""
    uf, vf, wf, st = _flat_strides(u, v, w)
    for p in prange(pos.shape[1]):
        _advect_particle(p, pos, uf, vf, wf, st, g, dt)


@njit(cache=True, nogil=True, inline="always")
def _velocity_flat(uf, vf, wf, st, x, y, z, g):
    """:func:`_velocity` on the flattened arrays (:func:`~.numba._flat_strides`)."""
    return (
        _trilinear_flat(uf, st[0, 0], st[0, 1], 0, x, y, z, g),
        _trilinear_flat(vf, st[1, 0], st[1, 1], 1, x, y, z, g),
        _trilinear_flat(wf, st[2, 0], st[2, 1], 2, x, y, z, g),
    )


@njit(cache=True, nogil=True, inline="always")
def _advect_particle(p, pos, uf, vf, wf, st, g, dt):
    """:func:`advect` of particle ``p``."""
    x = _inside(pos[0, p], g.lo_x, g.nx, g.hx)
    y = _inside(pos[1, p], g.lo_y, g.ny, g.hy)
    z = _inside(pos[2, p], g.lo_z, g.nz, g.hz)
    a, b, c = _velocity_flat(uf, vf, wf, st, x, y, z, g)
    xm = _inside(x + 0.5 * dt * a, g.lo_x, g.nx, g.hx)
    ym = _inside(y + 0.5 * dt * b, g.lo_y, g.ny, g.hy)
    zm = _inside(z + 0.5 * dt * c, g.lo_z, g.nz, g.hz)
    a, b, c = _velocity_flat(uf, vf, wf, st, xm, ym, zm, g)
    pos[0, p] = _inside(x + dt * a, g.lo_x, g.nx, g.hx)
    pos[1, p] = _inside(y + dt * b, g.lo_y, g.ny, g.hy)
    pos[2, p] = _inside(z + dt * c, g.lo_z, g.nz, g.hz)


@njit(cache=True, nogil=True, inline="always")
def _trilinear_flat(uf, syz, zs, axis, x, y, z, g):
    """:func:`_trilinear` on the flattened stored array ``uf`` (strides ``syz``, ``zs``):
    the same arithmetic, one index computation instead of three per node."""
    ox = 0.0 if axis == 0 else 0.5
    oy = 0.0 if axis == 1 else 0.5
    oz = 0.0 if axis == 2 else 0.5
    sx = (x - g.lo_x) / g.hx - ox
    sy = (y - g.lo_y) / g.hy - oy
    sz = (z - g.lo_z) / g.hz - oz
    i = int(np.floor(sx))
    j = int(np.floor(sy))
    k = int(np.floor(sz))
    fx, fy, fz = sx - i, sy - j, sz - k
    # unsigned: Numba leaves out its negative-index test
    q = uintp((i + PAD) * syz + (j + PAD) * zs + (k + PAD))
    dx, dy = uintp(syz), uintp(zs)
    c00 = uf[q] * (1.0 - fx) + uf[q + dx] * fx
    c10 = uf[q + dy] * (1.0 - fx) + uf[q + dx + dy] * fx
    c01 = uf[q + 1] * (1.0 - fx) + uf[q + dx + 1] * fx
    c11 = uf[q + dy + 1] * (1.0 - fx) + uf[q + dx + dy + 1] * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz
