"""The accurate solver's kernels (Numba, CPU): Wendland C2 density, boundary particles of
Adami, Hu & Adams 2012, three viscosity models, periodic axes, obstacle guards.

Plain cell loops over the backend's sorted cells (not the sliding windows of
:mod:`hybridfluid.backends.numba_kernels`, which are built for the deck's 2-spacing support
and no wrap-around): this solver is for validation runs, where a larger support (3
spacings, ~110 neighbours), boundary particles and periodic axes matter more than the last
factor of speed. The grid's cells are h/2 wide (:data:`~.consts.REACH`) and it reaches h
beyond every wall that is not periodic, so the boundary particles sit in their own cells.

Periodic axes: the grid's interior cells tile the box exactly (``make_grid``), so the cells
left of the first interior cell are the last ones, seen shifted by -L (and those right of
the last are the first, shifted by +L); an axis needs at least 2 REACH + 1 interior cells
for the scanned cells to be distinct (checked by the solver).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ...backends.numba_kernels import FASTMATH
from ...grid import GridSpec, counting_sort
from .consts import REACH, VISC_ARTIFICIAL, VISC_LAMINAR, AccurateConsts, Domain, Integration

__all__ = ["Stages", "boundary_state", "density", "forces", "integrate"]


@njit(cache=True, nogil=True, inline="always")
def _neighbour_axis(i, d, n, per, length):
    """The neighbour cell along the y or z axis (``i`` + ``d``, padded numbering of ``n``
    cells) and the shift to add to its particles' coordinate; -1 past the grid. Across a
    periodic face: the far edge's cell, shifted by -+ the box length."""
    j = i + d
    if per:
        if j < 1:
            return j + n - 2, -length
        if j > n - 2:
            return j - n + 2, length
    elif j < 0 or j > n - 1:
        return -1, 0.0
    return j, 0.0


@njit(cache=True, nogil=True, inline="always")
def _x_segment(ix, seg, nx, per, length):
    """Segment ``seg`` (0, 1, 2) of the x-cells ix - REACH .. ix + REACH, as (first, last,
    shift): cells of a row are consecutive slots, so a segment is one slot range. Without
    wrap-around there is one segment; a periodic axis adds the wrapped parts (empty segments
    have last < first)."""
    a = ix - REACH
    b = ix + REACH
    if not per:
        if seg == 0:
            return max(a, 0), min(b, nx - 1), 0.0
        return 1, 0, 0.0
    n_int = nx - 2
    if seg == 0:
        if a < 1:
            return a + n_int, n_int, -length
        return 1, 0, 0.0
    if seg == 1:
        return max(a, 1), min(b, n_int), 0.0
    if b > n_int:
        return 1, b - n_int, length
    return 1, 0, 0.0


@njit(cache=True, nogil=True, inline="always")
def _cell_xyz(c, nx, ny):
    return c % nx, (c // nx) % ny, c // (nx * ny)


@njit(cache=True, nogil=True, inline="always", fastmath=FASTMATH)
def _wendland_sum(acc, pts, j0, j1, x, y, z, sx, sy, sz, inv_h2):
    """``acc`` plus, over slots [j0, j1) of ``pts`` (seen shifted by (sx, sy, sz)),
    (1 - q)^4 (1 + 4 q), q = |(x, y, z) - pts_j - s| / h."""
    for j in range(j0, j1):
        rx = x - pts[0, j] - sx
        ry = y - pts[1, j] - sy
        rz = z - pts[2, j] - sz
        q2 = (rx * rx + ry * ry + rz * rz) * inv_h2
        if q2 < 1.0:
            q = np.sqrt(q2)
            t = 1.0 - q
            acc += t * t * t * t * (1.0 + 4.0 * q)
    return acc


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def density(pos, start, cell, g, bnd, dom, c, rho, inv_rho):
    """rho_i = m sum_j W_wendland(|x_ij|, h) over fluid and boundary neighbours ``bnd``
    (:class:`BoundaryParticles`; the own term included; boundary particles have the fluid's
    mass); also 1/rho_i."""
    bpos, bstart = bnd.pos, bnd.start
    per, size = dom.per, dom.size
    h, m_w = c.h, c.m_w
    n = pos.shape[1]
    nx, ny, nz = g.nx, g.ny, g.nz
    inv_h2 = 1.0 / (h * h)
    for i in prange(n):
        xi, yi, zi = pos[0, i], pos[1, i], pos[2, i]
        ix, iy, iz = _cell_xyz(cell[i], nx, ny)
        acc = 0.0
        for dz in range(-REACH, REACH + 1):
            jz, sz = _neighbour_axis(iz, dz, nz, per[2], size[2])
            if jz < 0:
                continue
            for dy in range(-REACH, REACH + 1):
                jy, sy = _neighbour_axis(iy, dy, ny, per[1], size[1])
                if jy < 0:
                    continue
                row = (jz * ny + jy) * nx
                for seg in range(3):
                    x0, x1, sx = _x_segment(ix, seg, nx, per[0], size[0])
                    if x1 < x0:
                        continue
                    j0, j1 = start[row + x0], start[row + x1 + 1]
                    acc = _wendland_sum(acc, pos, j0, j1, xi, yi, zi, sx, sy, sz, inv_h2)
                    j0, j1 = bstart[row + x0], bstart[row + x1 + 1]
                    acc = _wendland_sum(acc, bpos, j0, j1, xi, yi, zi, sx, sy, sz, inv_h2)
        r = m_w * acc
        rho[i] = r
        inv_rho[i] = 1.0 / r


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def boundary_state(bnd, pos, vel, rho, p, start, g, dom, c):
    """Each boundary particle's pressure and velocity from the fluid around it (Adami et al.
    2012, eq. 27 and 23, static walls):

        p_b = (sum_f p_f W_bf + g . sum_f rho_f (x_b - x_f) W_bf) / sum_f W_bf,
        v_b = -(sum_f v_f W_bf) / sum_f W_bf      (no slip: the wall's velocity, 0, mirrored)

    and its density by the inverse equation of state, kept as p_b / rho_b^2 for the
    pressure force (into ``bnd.p``, ``bnd.p_rho2``, ``bnd.vel``). A boundary particle with no
    fluid near it gets p = 0, v = 0."""
    bpos, bcell, bp, bp_rho2, bvel = bnd.pos, bnd.cell, bnd.p, bnd.p_rho2, bnd.vel
    per, size = dom.per, dom.size
    h, grav, eos_tait, rho0 = c.h, c.grav, c.eos_tait, c.rho0
    stiffness, clamp = c.stiffness, c.clamp
    n = bpos.shape[1]
    nx, ny, nz = g.nx, g.ny, g.nz
    inv_h2 = 1.0 / (h * h)
    for b in prange(n):
        xb, yb, zb = bpos[0, b], bpos[1, b], bpos[2, b]
        ix, iy, iz = _cell_xyz(bcell[b], nx, ny)
        sw = 0.0
        spw = 0.0
        srx = 0.0
        sry = 0.0
        srz = 0.0
        svx = 0.0
        svy = 0.0
        svz = 0.0
        for dz in range(-REACH, REACH + 1):
            jz, sz = _neighbour_axis(iz, dz, nz, per[2], size[2])
            if jz < 0:
                continue
            for dy in range(-REACH, REACH + 1):
                jy, sy = _neighbour_axis(iy, dy, ny, per[1], size[1])
                if jy < 0:
                    continue
                row = (jz * ny + jy) * nx
                for seg in range(3):
                    x0, x1, sx = _x_segment(ix, seg, nx, per[0], size[0])
                    if x1 < x0:
                        continue
                    for j in range(start[row + x0], start[row + x1 + 1]):
                        rx = xb - pos[0, j] - sx
                        ry = yb - pos[1, j] - sy
                        rz = zb - pos[2, j] - sz
                        q2 = (rx * rx + ry * ry + rz * rz) * inv_h2
                        if q2 < 1.0:
                            q = np.sqrt(q2)
                            t = 1.0 - q
                            w = t * t * t * t * (1.0 + 4.0 * q)
                            sw += w
                            spw += p[j] * w
                            rw = rho[j] * w
                            srx += rw * rx
                            sry += rw * ry
                            srz += rw * rz
                            svx += vel[0, j] * w
                            svy += vel[1, j] * w
                            svz += vel[2, j] * w
        if sw > 0.0:
            pb = (spw + grav[0] * srx + grav[1] * sry + grav[2] * srz) / sw
            if clamp:
                pb = max(pb, 0.0)
            if eos_tait:
                ratio = max(1.0 + pb / stiffness, 1e-6)
                rb = rho0 * ratio ** (1.0 / 7.0)
            else:
                rb = max(rho0 + pb / stiffness, 1e-6 * rho0)
            bp[b] = pb
            bp_rho2[b] = pb / (rb * rb)
            bvel[0, b] = -svx / sw
            bvel[1, b] = -svy / sw
            bvel[2, b] = -svz / sw
        else:
            bp[b] = 0.0
            bp_rho2[b] = 0.0
            bvel[0, b] = 0.0
            bvel[1, b] = 0.0
            bvel[2, b] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _pair(rx, ry, rz, vx, vy, vz, pri, prj, ir_i, ir_j, c):
    """The acceleration of particle i by neighbour j over m (pressure + viscosity):
    r = x_i - x_j, v = v_i - v_j, pri/prj = p/rho^2, ir = 1/rho; ``c`` the
    :class:`~.consts.AccurateConsts`."""
    inv_h, h_m, model, alpha_c, mu, lap_c = c.inv_h, c.h_m, c.model, c.alpha_c, c.mu, c.lap_c
    r2 = rx * rx + ry * ry + rz * rz
    # most candidates of the 27 cells lie outside the support (~85 %): no sqrt for them
    if r2 * inv_h * inv_h >= 1.0 or r2 == 0.0:
        return 0.0, 0.0, 0.0
    q = np.sqrt(r2) * inv_h
    t = 1.0 - q
    # gradW = dwdr_over_r * r_vec, dW/dr / r = -20 C (1 - q)^3 / h^2 (C left to the caller)
    f = -20.0 * t * t * t * inv_h * inv_h
    s = -(pri + prj) * f
    vr = vx * rx + vy * ry + vz * rz
    eta2 = 0.01 * h_m * h_m
    if model == VISC_ARTIFICIAL:
        if vr < 0.0:
            mu_ij = h_m * vr / (r2 + eta2)
            # Pi_ij = -alpha c mu_ij / rho_bar; a_i -= m Pi_ij gradW
            s += alpha_c * mu_ij * 2.0 / (1.0 / ir_i + 1.0 / ir_j) * f
        return s * rx, s * ry, s * rz
    if model == VISC_LAMINAR:
        # Morris 1997: m (mu_i + mu_j)/(rho_i rho_j) (x_ij . gradW)/(r^2 + eta^2) v_ij
        k = 2.0 * mu * ir_i * ir_j * (r2 * f) / (r2 + eta2)
        return s * rx + k * vx, s * ry + k * vy, s * rz + k * vz
    # the deck's: mu/rho_i m (v_j - v_i)/rho_j lapW_visc (the kernel with its own scale)
    k = -mu * ir_i * ir_j * lap_c * (1.0 - q)
    return s * rx + k * vx, s * ry + k * vy, s * rz + k * vz


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def forces(pos, vel, inv_rho, p_rho2, start, cell, g, bnd, dom, c, acc):
    """a_i = -sum_j m (p_i/rho_i^2 + p_j/rho_j^2) gradW_ij + viscosity + g over fluid and
    boundary neighbours (a boundary particle: its extrapolated p/rho^2 and mirrored velocity,
    1/rho0 for its density in the viscous terms)."""
    bpos, bvel, bp_rho2, bstart = bnd.pos, bnd.vel, bnd.p_rho2, bnd.start
    per, size = dom.per, dom.size
    m_c, grav = c.m_w, c.grav
    n = pos.shape[1]
    nx, ny, nz = g.nx, g.ny, g.nz
    ir_b = 1.0 / c.rho0
    for i in prange(n):
        xi, yi, zi = pos[0, i], pos[1, i], pos[2, i]
        vxi, vyi, vzi = vel[0, i], vel[1, i], vel[2, i]
        pri = p_rho2[i]
        iri = inv_rho[i]
        ix, iy, iz = _cell_xyz(cell[i], nx, ny)
        ax = 0.0
        ay = 0.0
        az = 0.0
        for dz in range(-REACH, REACH + 1):
            jz, sz = _neighbour_axis(iz, dz, nz, per[2], size[2])
            if jz < 0:
                continue
            for dy in range(-REACH, REACH + 1):
                jy, sy = _neighbour_axis(iy, dy, ny, per[1], size[1])
                if jy < 0:
                    continue
                row = (jz * ny + jy) * nx
                for seg in range(3):
                    x0, x1, sx = _x_segment(ix, seg, nx, per[0], size[0])
                    if x1 < x0:
                        continue
                    for j in range(start[row + x0], start[row + x1 + 1]):
                        fx, fy, fz = _pair(
                            xi - pos[0, j] - sx,
                            yi - pos[1, j] - sy,
                            zi - pos[2, j] - sz,
                            vxi - vel[0, j],
                            vyi - vel[1, j],
                            vzi - vel[2, j],
                            pri,
                            p_rho2[j],
                            iri,
                            inv_rho[j],
                            c,
                        )
                        ax += fx
                        ay += fy
                        az += fz
                    for j in range(bstart[row + x0], bstart[row + x1 + 1]):
                        fx, fy, fz = _pair(
                            xi - bpos[0, j] - sx,
                            yi - bpos[1, j] - sy,
                            zi - bpos[2, j] - sz,
                            vxi - bvel[0, j],
                            vyi - bvel[1, j],
                            vzi - bvel[2, j],
                            pri,
                            bp_rho2[j],
                            iri,
                            ir_b,
                            c,
                        )
                        ax += fx
                        ay += fy
                        az += fz
        acc[0, i] = m_c * ax + grav[0]
        acc[1, i] = m_c * ay + grav[1]
        acc[2, i] = m_c * az + grav[2]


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
        return BoundaryView(self.pos, self.cell, self.start, self.p, self.p_rho2, self.vel)


class Stages:
    """The accurate solver's stages over a Numba backend's sorted buffers, with the static
    boundary particles (sorted again whenever the backend's grid changes)."""

    def __init__(self, backend, boundary: np.ndarray) -> None:
        self.b = backend
        self._bnd = _BoundaryParticles(np.asarray(boundary, dtype=backend.dtype), backend.dtype)

    def _boundary(self) -> BoundaryView:
        bnd, b = self._bnd, self.b
        if bnd.grid_key != b.grid_key:
            bnd.sort(b.grid)
            bnd.grid_key = b.grid_key
        return bnd.view()

    def density(self, dom: Domain, c: AccurateConsts) -> None:
        """Wendland density of the sorted fluid over fluid and boundary neighbours."""
        b = self.b
        bnd = self._boundary()
        density(b.cur.pos, b.start, b.cell, b.grid, bnd, dom, c, b.rho, b.inv_rho)

    def boundary(self, dom: Domain, c: AccurateConsts) -> None:
        """The boundary particles' pressure (p/rho^2) and no-slip velocity from the fluid."""
        b = self.b
        boundary_state(self._boundary(), b.cur.pos, b.cur.vel, b.rho, b.p, b.start, b.grid, dom, c)

    def forces(self, dom: Domain, c: AccurateConsts) -> None:
        """Pressure, viscosity and gravity accelerations into the backend's ``acc``."""
        b = self.b
        bnd = self._boundary()
        cur = b.cur
        forces(cur.pos, cur.vel, b.inv_rho, b.p_rho2, b.start, b.cell, b.grid, bnd, dom, c, b.acc)

    def integrate(self, dt: float, dom: Domain, w: Integration) -> tuple[float, int, int]:
        """Advance by dt (see :func:`integrate`); returns (largest |v|^2, count of bad
        particles, count of particles the clamp or a guard put back)."""
        b = self.b
        vmax2, bad, guarded = integrate(b.cur.pos, b.cur.vel, b.acc, float(dt), dom, w)
        return float(vmax2), int(bad), int(guarded)
