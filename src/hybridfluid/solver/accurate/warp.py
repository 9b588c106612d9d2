"""The accurate solver's kernels on the Warp backend: the formulas of :mod:`.numba` (Wendland
C2 density over fluid and boundary particles, the boundary particles' pressure and no-slip
velocity of Adami, Hu & Adams 2012, the pressure and viscosity forces of the three models,
symplectic Euler with periodic wrap, the box clamp and the obstacle guards), one thread per
particle (per boundary particle for the boundary stage), float32 throughout, over the
constant records of :mod:`.consts` as Warp structs; and :class:`Stages`, the stages the
solver calls over a :class:`~hybridfluid.backends.warp_backend.WarpBackend`'s buffers.

Neighbour loops: the backend's grid has cells h/2 wide (:data:`~.consts.REACH`) and reaches
h beyond every wall that is not periodic, so a particle scans (2 REACH + 1)^2 rows, each a
slot range of 2 REACH + 1 x-adjacent cells (consecutive slots after the sort). Periodic
axes by the padded grid's numbering: its interior cells tile the box exactly, so the cells
past a periodic face are the far edge's, seen shifted by the box length (a row that wraps
in x is up to three slot ranges); an axis needs 2 REACH + 1 interior cells, which the
solver checks. A candidate outside the support is skipped before its other fields are
loaded: it contributes exactly zero in the Numba loops too.

The boundary particles live on the device, sorted into the backend's grid (a stable radix
sort of their cell keys, each cell in particle order as
:func:`hybridfluid.grid.counting_sort` orders it: the same slots as on Numba) whenever the
grid changes; they are static, so between grid changes nothing of theirs moves.

Where float32 decides differently from the Numba integration (float64 arithmetic on the
float32 state), the same place either way: a periodic wrap that rounds onto the far face
(``x + L`` to ``hi``) goes on to ``lo`` here; a particle exactly at a sphere's centre as
float32 rounds it leaves along +y here (Numba sees it off the float64 centre, unless that
is a float32 number, and leaves along the offset). The
fallback wrap of a particle moved past a whole box length takes C's fmod into [0, L), as
Python's ``%`` gives it there.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ...backends.warp_kernels import Grid, cell_keys, cell_starts, fill, struct_of
from .consts import REACH, VISC_ARTIFICIAL, VISC_LAMINAR, AccurateConsts, Domain, Integration

__all__ = ["Stages"]

wp.set_module_options({"enable_backward": False})

_REACH = wp.constant(REACH)
_ARTIFICIAL = wp.constant(VISC_ARTIFICIAL)
_LAMINAR = wp.constant(VISC_LAMINAR)


def _struct(record: type, **types):
    """The Warp struct of a constant record whose fields are float32 but for ``types`` (an
    int or bool as ``wp.int32``, an array as a vector or a Warp array): the record stays
    declared once, as :func:`~hybridfluid.backends.warp_kernels.struct_of` keeps it."""
    fields = {field: types.get(field, wp.float32) for field in record._fields}
    doc = f"{record.__module__}.{record.__name__} on the device (float32)."
    cls = type(record.__name__, (), {"__annotations__": fields, "__doc__": doc})
    cls.__module__ = __name__
    cls.__qualname__ = record.__name__
    return wp.struct(cls)


_OBSTACLES = wp.array2d(dtype=wp.float32)
ConstsStruct = _struct(
    AccurateConsts, model=wp.int32, eos_tait=wp.int32, clamp=wp.int32, grav=wp.vec3
)
DomainStruct = _struct(
    Domain, lo=wp.vec3, hi=wp.vec3, size=wp.vec3, per=wp.vec3i, boxes=_OBSTACLES, spheres=_OBSTACLES
)
IntegrationStruct = struct_of(Integration, __name__)


# --- the neighbour cells ---------------------------------------------------------------------


@wp.func
def neighbour_axis(i: int, d: int, n: int, per: int, length: float):
    """The neighbour cell along the y or z axis (``i`` + ``d``, padded numbering of ``n``
    cells) and the shift to add to its particles' coordinate; -1 past the grid. Across a
    periodic face: the far edge's cell, shifted by -+ the box length."""
    j = i + d
    if per != 0:
        if j < 1:
            return j + n - 2, -length
        if j > n - 2:
            return j - n + 2, length
    elif j < 0 or j > n - 1:
        return -1, 0.0
    return j, 0.0


@wp.func
def x_segment(ix: int, seg: int, nx: int, per: int, length: float):
    """Segment ``seg`` (0, 1, 2) of the x-cells ix - REACH .. ix + REACH as (first, last,
    shift): one slot range each; a periodic axis adds the wrapped parts (an empty segment
    has last < first)."""
    a = ix - _REACH
    b = ix + _REACH
    if per == 0:
        if seg == 0:
            return wp.max(a, 0), wp.min(b, nx - 1), 0.0
        return 1, 0, 0.0
    n_int = nx - 2
    if seg == 0:
        if a < 1:
            return a + n_int, n_int, -length
        return 1, 0, 0.0
    if seg == 1:
        return wp.max(a, 1), wp.min(b, n_int), 0.0
    if b > n_int:
        return 1, b - n_int, length
    return 1, 0, 0.0


@wp.func
def wendland(q2: float) -> float:
    """(1 - q)^4 (1 + 4 q) for q^2 < 1 (the Wendland C2 kernel over its coefficient)."""
    q = wp.sqrt(q2)
    t = 1.0 - q
    return t * t * t * t * (1.0 + 4.0 * q)


@wp.func
def wendland_sum(
    acc: float,
    pts: wp.array(dtype=wp.vec3),
    j0: int,
    j1: int,
    x: wp.vec3,
    s: wp.vec3,
    inv_h2: float,
) -> float:
    """``acc`` plus, over slots [j0, j1) of ``pts`` seen shifted by ``s``, the Wendland
    kernel of |x - pts_j - s| / h."""
    for j in range(j0, j1):
        r = x - pts[j] - s
        q2 = wp.dot(r, r) * inv_h2
        if q2 < 1.0:
            acc += wendland(q2)
    return acc


# --- density ---------------------------------------------------------------------------------


@wp.kernel
def density(
    pos: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    bpos: wp.array(dtype=wp.vec3),
    bstart: wp.array(dtype=wp.int32),
    dom: DomainStruct,
    c: ConstsStruct,
    rho: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
):
    """rho_i = m sum_j W_wendland(|x_ij|, h) over fluid and boundary neighbours (the own term
    included; boundary particles have the fluid's mass); also 1/rho_i
    (:func:`.numba.density`)."""
    i = wp.tid()
    xi = pos[i]
    ci = cell[i]
    ix = ci % g.nx
    iy = (ci // g.nx) % g.ny
    iz = ci // (g.nx * g.ny)
    inv_h2 = 1.0 / (c.h * c.h)
    acc = wp.float32(0.0)
    for dz in range(-_REACH, _REACH + 1):
        jz, sz = neighbour_axis(iz, dz, g.nz, dom.per[2], dom.size[2])
        if jz < 0:
            continue
        for dy in range(-_REACH, _REACH + 1):
            jy, sy = neighbour_axis(iy, dy, g.ny, dom.per[1], dom.size[1])
            if jy < 0:
                continue
            row = (jz * g.ny + jy) * g.nx
            for seg in range(3):
                x0, x1, sx = x_segment(ix, seg, g.nx, dom.per[0], dom.size[0])
                if x1 < x0:
                    continue
                s = wp.vec3(sx, sy, sz)
                acc = wendland_sum(acc, pos, start[row + x0], start[row + x1 + 1], xi, s, inv_h2)
                acc = wendland_sum(acc, bpos, bstart[row + x0], bstart[row + x1 + 1], xi, s, inv_h2)
    r = c.m_w * acc
    rho[i] = r
    inv_rho[i] = 1.0 / r


# --- boundary particles ----------------------------------------------------------------------


@wp.kernel
def boundary_state(
    bpos: wp.array(dtype=wp.vec3),
    bcell: wp.array(dtype=wp.int32),
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    rho: wp.array(dtype=wp.float32),
    p: wp.array(dtype=wp.float32),
    start: wp.array(dtype=wp.int32),
    g: Grid,
    dom: DomainStruct,
    c: ConstsStruct,
    bp: wp.array(dtype=wp.float32),
    bp_rho2: wp.array(dtype=wp.float32),
    bvel: wp.array(dtype=wp.vec3),
):
    """Each boundary particle's pressure and velocity from the fluid around it (Adami et al.
    2012, eq. 27 and 23, static walls; :func:`.numba.boundary_state`):

        p_b = (sum_f p_f W_bf + g . sum_f rho_f (x_b - x_f) W_bf) / sum_f W_bf,
        v_b = -(sum_f v_f W_bf) / sum_f W_bf,

    its density by the inverse equation of state, kept as p_b / rho_b^2; p = 0, v = 0 with
    no fluid near it."""
    b = wp.tid()
    xb = bpos[b]
    cb = bcell[b]
    ix = cb % g.nx
    iy = (cb // g.nx) % g.ny
    iz = cb // (g.nx * g.ny)
    inv_h2 = 1.0 / (c.h * c.h)
    sw = wp.float32(0.0)
    spw = wp.float32(0.0)
    srw = wp.vec3(0.0)
    svw = wp.vec3(0.0)
    for dz in range(-_REACH, _REACH + 1):
        jz, sz = neighbour_axis(iz, dz, g.nz, dom.per[2], dom.size[2])
        if jz < 0:
            continue
        for dy in range(-_REACH, _REACH + 1):
            jy, sy = neighbour_axis(iy, dy, g.ny, dom.per[1], dom.size[1])
            if jy < 0:
                continue
            row = (jz * g.ny + jy) * g.nx
            for seg in range(3):
                x0, x1, sx = x_segment(ix, seg, g.nx, dom.per[0], dom.size[0])
                if x1 < x0:
                    continue
                s = wp.vec3(sx, sy, sz)
                for j in range(start[row + x0], start[row + x1 + 1]):
                    r = xb - pos[j] - s
                    q2 = wp.dot(r, r) * inv_h2
                    if q2 < 1.0:
                        w = wendland(q2)
                        sw += w
                        spw += p[j] * w
                        srw += (rho[j] * w) * r
                        svw += w * vel[j]
    if sw > 0.0:
        pb = (spw + wp.dot(c.grav, srw)) / sw
        if c.clamp != 0:
            pb = wp.max(pb, 0.0)
        rb = wp.float32(0.0)
        if c.eos_tait != 0:
            ratio = wp.max(1.0 + pb / c.stiffness, 1.0e-6)
            rb = c.rho0 * wp.pow(ratio, 1.0 / 7.0)
        else:
            rb = wp.max(c.rho0 + pb / c.stiffness, 1.0e-6 * c.rho0)
        bp[b] = pb
        bp_rho2[b] = pb / (rb * rb)
        bvel[b] = -svw / sw
    else:
        bp[b] = 0.0
        bp_rho2[b] = 0.0
        bvel[b] = wp.vec3(0.0)


# --- forces ----------------------------------------------------------------------------------


@wp.func
def pair(
    r: wp.vec3,
    r2: float,
    v: wp.vec3,
    pri: float,
    prj: float,
    ir_i: float,
    ir_j: float,
    c: ConstsStruct,
) -> wp.vec3:
    """The acceleration of particle i by neighbour j over m (pressure + viscosity) for
    0 < r^2 < h^2 (the caller's test): r = x_i - x_j, v = v_i - v_j, pri/prj = p/rho^2,
    ir = 1/rho (the terms of :func:`.numba.forces`)."""
    q = wp.sqrt(r2) * c.inv_h
    t = 1.0 - q
    # gradW = f r, f = dW/dr / r = -20 C (1 - q)^3 / h^2 (C left to the caller)
    f = -20.0 * t * t * t * c.inv_h * c.inv_h
    s = -(pri + prj) * f
    vr = wp.dot(v, r)
    eta2 = 0.01 * c.h_m * c.h_m
    if c.model == _ARTIFICIAL:
        if vr < 0.0:
            mu_ij = c.h_m * vr / (r2 + eta2)
            # Pi_ij = -alpha c mu_ij / rho_bar; a_i -= m Pi_ij gradW
            s += c.alpha_c * mu_ij * 2.0 / (1.0 / ir_i + 1.0 / ir_j) * f
        return s * r
    k = wp.float32(0.0)
    if c.model == _LAMINAR:
        # Morris 1997: m (mu_i + mu_j)/(rho_i rho_j) (x_ij . gradW)/(r^2 + eta^2) v_ij
        k = 2.0 * c.mu * ir_i * ir_j * (r2 * f) / (r2 + eta2)
    else:
        # the deck's: mu/rho_i m (v_j - v_i)/rho_j lapW_visc (the kernel with its own scale)
        k = -c.mu * ir_i * ir_j * c.lap_c * (1.0 - q)
    return s * r + k * v


@wp.kernel
def forces(
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    inv_rho: wp.array(dtype=wp.float32),
    p_rho2: wp.array(dtype=wp.float32),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    bpos: wp.array(dtype=wp.vec3),
    bvel: wp.array(dtype=wp.vec3),
    bp_rho2: wp.array(dtype=wp.float32),
    bstart: wp.array(dtype=wp.int32),
    dom: DomainStruct,
    c: ConstsStruct,
    acc: wp.array(dtype=wp.vec3),
):
    """a_i = -sum_j m (p_i/rho_i^2 + p_j/rho_j^2) gradW_ij + viscosity + g over fluid and
    boundary neighbours (a boundary particle: its extrapolated p/rho^2 and mirrored
    velocity, 1/rho0 for its density in the viscous terms; :func:`.numba.forces`)."""
    i = wp.tid()
    xi = pos[i]
    vi = vel[i]
    pri = p_rho2[i]
    iri = inv_rho[i]
    ci = cell[i]
    ix = ci % g.nx
    iy = (ci // g.nx) % g.ny
    iz = ci // (g.nx * g.ny)
    ir_b = 1.0 / c.rho0
    a = wp.vec3(0.0)
    for dz in range(-_REACH, _REACH + 1):
        jz, sz = neighbour_axis(iz, dz, g.nz, dom.per[2], dom.size[2])
        if jz < 0:
            continue
        for dy in range(-_REACH, _REACH + 1):
            jy, sy = neighbour_axis(iy, dy, g.ny, dom.per[1], dom.size[1])
            if jy < 0:
                continue
            row = (jz * g.ny + jy) * g.nx
            for seg in range(3):
                x0, x1, sx = x_segment(ix, seg, g.nx, dom.per[0], dom.size[0])
                if x1 < x0:
                    continue
                s = wp.vec3(sx, sy, sz)
                for j in range(start[row + x0], start[row + x1 + 1]):
                    r = xi - pos[j] - s
                    r2 = wp.dot(r, r)
                    if r2 * c.inv_h * c.inv_h < 1.0 and r2 != 0.0:
                        a += pair(r, r2, vi - vel[j], pri, p_rho2[j], iri, inv_rho[j], c)
                for j in range(bstart[row + x0], bstart[row + x1 + 1]):
                    r = xi - bpos[j] - s
                    r2 = wp.dot(r, r)
                    if r2 * c.inv_h * c.inv_h < 1.0 and r2 != 0.0:
                        a += pair(r, r2, vi - bvel[j], pri, bp_rho2[j], iri, ir_b, c)
    acc[i] = c.m_w * a + c.grav


# --- integration -----------------------------------------------------------------------------


@wp.func
def wall_penalty(xa: float, va: float, lo: float, hi: float, w: IntegrationStruct) -> float:
    """The deck's wall force along one axis (zero outside contact; k_wall = 0 turns it
    off)."""
    a = wp.float32(0.0)
    if w.k_wall > 0.0:
        pen_lo = w.reach - (xa - lo)
        if pen_lo > 0.0:
            a += w.k_wall * pen_lo - w.damp * wp.min(va, 0.0)
        pen_hi = w.reach - (hi - xa)
        if pen_hi > 0.0:
            a += -w.k_wall * pen_hi - w.damp * wp.max(va, 0.0)
    return a


@wp.func
def in_box(x: float, a: int, dom: DomainStruct, margin: float) -> bool:
    """Whether coordinate ``x`` of axis ``a`` lies inside the domain (any x on a periodic
    axis)."""
    return dom.per[a] != 0 or (x >= dom.lo[a] + margin and x <= dom.hi[a] - margin)


@wp.func
def guard_boxes(x: wp.vec3, v: wp.vec3, dom: DomainStruct, margin: float):
    """A particle inside a box obstacle onto the nearest face that opens into the domain,
    without the velocity component into the box (the guard of :func:`.numba.integrate`);
    returns (x, v, times put back)."""
    moved = wp.int32(0)
    for o in range(dom.boxes.shape[0]):
        inside = wp.int32(1)
        for a in range(3):
            if not (x[a] > dom.boxes[o, a] and x[a] < dom.boxes[o, 3 + a]):
                inside = 0
        if inside != 0:
            best = wp.float32(wp.inf)
            axis = wp.int32(-1)
            target = wp.float32(0.0)
            for a in range(3):
                for side in range(2):
                    face = dom.boxes[o, a] - margin
                    if side == 1:
                        face = dom.boxes[o, 3 + a] + margin
                    d = wp.abs(x[a] - face)
                    if d < best and in_box(face, a, dom, margin):
                        best = d
                        axis = a
                        target = face
            if axis >= 0:
                moved += 1
                if target < x[axis]:
                    v[axis] = wp.min(v[axis], 0.0)
                else:
                    v[axis] = wp.max(v[axis], 0.0)
                x[axis] = target
    return x, v, moved


@wp.func
def guard_spheres(x: wp.vec3, v: wp.vec3, dom: DomainStruct, margin: float):
    """A particle inside a sphere obstacle radially out onto it (along the wall where the
    radial way out leaves the domain), without the velocity component into it
    (the guard of :func:`.numba.integrate`); returns (x, v, times put back)."""
    moved = wp.int32(0)
    for o in range(dom.spheres.shape[0]):
        centre = wp.vec3(dom.spheres[o, 0], dom.spheres[o, 1], dom.spheres[o, 2])
        rad = dom.spheres[o, 3]
        dv = x - centre
        d = wp.length(dv)
        if d < rad:
            moved += 1
            if d == 0.0:
                dv = wp.vec3(0.0, 1.0, 0.0)
                d = 1.0
            nv = dv / d
            pt = centre + (rad + margin) * nv
            # the radial way out leaves the domain (a sphere cut by a wall): keep the
            # particle on the wall and go out radially within the wall's plane
            for a in range(3):
                if not in_box(pt[a], a, dom, margin):
                    wall = dom.hi[a] - margin
                    if pt[a] < dom.lo[a] + margin:
                        wall = dom.lo[a] + margin
                    pt[a] = wall
                    nv[a] = 0.0
                    norm = wp.length(nv)
                    if norm == 0.0:  # straight at the wall: any direction in its plane
                        nv = wp.where(a != 0, wp.vec3(1.0, 0.0, 0.0), wp.vec3(0.0, 1.0, 0.0))
                        norm = 1.0
                    nv = nv / norm
                    off = (wall - centre[a]) * (wall - centre[a])
                    r_in = wp.sqrt(wp.max((rad + margin) * (rad + margin) - off, 0.0))
                    for b in range(3):
                        if b != a:
                            pt[b] = centre[b] + r_in * nv[b]
                    break
            x = pt
            vn = wp.dot(v, nv)
            if vn < 0.0:
                v = v - vn * nv
    return x, v, moved


@wp.kernel
def integrate(
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    acc: wp.array(dtype=wp.vec3),
    dt: wp.float32,
    dom: DomainStruct,
    w: IntegrationStruct,
    n: wp.int32,
    vmax2: wp.array(dtype=wp.float32),
    counts: wp.array(dtype=wp.int32),
):
    """Symplectic Euler (v += dt a, x += dt v) with the deck's wall penalty; then periodic
    axes wrap, the other axes clamp into the box, obstacles put back what entered them
    (:func:`.numba.integrate`). Reduces the largest |v|^2 into ``vmax2``, the count of
    particles non-finite or faster than sqrt(limit2) into ``counts[0]`` and the count of
    those the clamp or a guard put back into ``counts[1]`` (tiled: launched by the
    backend's ``reduce``)."""
    blk, lane = wp.tid()
    i = blk * wp.block_dim() + lane
    v2 = wp.float32(0.0)
    bad = wp.int32(0)
    put_back = wp.int32(0)
    if i < n:
        x = pos[i]
        v = vel[i]
        ai = acc[i]
        for a in range(3):
            extra = wp.float32(0.0)
            if dom.per[a] == 0:
                extra = wall_penalty(x[a], v[a], dom.lo[a], dom.hi[a], w)
            v[a] = v[a] + dt * (ai[a] + extra)
            xa = x[a] + dt * v[a]
            lo = dom.lo[a]
            hi = dom.hi[a]
            if dom.per[a] != 0:
                length = hi - lo
                if xa < lo:
                    xa += length
                elif xa >= hi:
                    xa -= length
                if not (xa >= lo and xa < hi):  # moved more than a box length (or NaN)
                    u = wp.mod(xa - lo, length)  # C's fmod, into [0, L) as Python's %
                    if u < 0.0:
                        u += length
                    xa = lo + u
            else:
                if xa < lo + w.margin:
                    xa = lo + w.margin
                    v[a] = wp.max(v[a], 0.0)
                    put_back = 1
                elif xa > hi - w.margin:
                    xa = hi - w.margin
                    v[a] = wp.min(v[a], 0.0)
                    put_back = 1
            x[a] = xa
        x, v, k_box = guard_boxes(x, v, dom, w.margin)
        x, v, k_sphere = guard_spheres(x, v, dom, w.margin)
        if k_box + k_sphere > 0:
            put_back = 1
        pos[i] = x
        vel[i] = v
        v2 = wp.dot(v, v)
        # written so that NaN counts as bad: every comparison with NaN is false
        if not (v2 <= w.limit2):
            bad = 1
    m = wp.tile_max(wp.tile(v2))
    s_bad = wp.tile_sum(wp.tile(bad))
    s_put = wp.tile_sum(wp.tile(put_back))
    if lane == 0:
        wp.atomic_max(vmax2, 0, m[0])
        if s_bad[0] > 0:
            wp.atomic_add(counts, 0, s_bad[0])
        if s_put[0] > 0:
            wp.atomic_add(counts, 1, s_put[0])


# --- the boundary particles on the device ----------------------------------------------------


@wp.kernel
def gather_boundary(
    keys: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=wp.int32),
    src: wp.array(dtype=wp.vec3),
    pos: wp.array(dtype=wp.vec3),
    cell: wp.array(dtype=wp.int32),
):
    """pos[s] = src[the boundary particle in slot s]; also the slot's cell."""
    s = wp.tid()
    pos[s] = src[vals[s]]
    cell[s] = keys[s]


class _BoundaryParticles:
    """Static boundary particles on the device: positions sorted by cell (per grid), their
    cell starts, and the pressure and velocity the fluid gives them each substep (as
    :class:`.numba._BoundaryParticles`)."""

    def __init__(self, positions: np.ndarray, device) -> None:
        m = self.m = positions.shape[0]
        self.device = device

        def z(count, dtype=wp.float32):
            return wp.zeros(count, dtype=dtype, device=device)

        self.src = wp.array(positions, dtype=wp.vec3, device=device)
        self.ids = wp.array(np.arange(m, dtype=np.int32), dtype=wp.int32, device=device)
        # radix sort pairs need room for 2 m
        self.keys = z(2 * m, wp.int32)
        self.vals = z(2 * m, wp.int32)
        self.row_of = z(m, wp.int32)
        self.pos = z(m, wp.vec3)
        self.cell = z(m, wp.int32)
        self.start = z(1, wp.int32)
        self.p = z(m)
        self.p_rho2 = z(m)
        self.vel = z(m, wp.vec3)
        self.grid_key: tuple | None = None

    def sort(self, backend) -> None:
        """Sort into ``backend``'s grid: the cell keys at each particle's id, a stable
        radix sort (each cell in id order), the cells' starts, the positions gathered."""
        g = backend.grid
        m = self.m
        if self.start.shape[0] != g.n_cells + 1:
            self.start = wp.zeros(g.n_cells + 1, dtype=wp.int32, device=self.device)
        launch = backend.launch
        if m:
            launch(
                cell_keys,
                m,
                [self.src, self.ids, backend.grid_struct, self.keys, self.vals, self.row_of],
            )
            bits = max(1, (g.n_cells - 1).bit_length())
            wp.utils.radix_sort_pairs(self.keys, self.vals, m, end_bit=bits)
            launch(gather_boundary, m, [self.keys, self.vals, self.src, self.pos, self.cell])
        launch(cell_starts, self.start.shape[0], [self.keys, m, self.start])


def _record_key(record) -> tuple:
    """A hashable key of a record holding arrays (for the backend's struct cache)."""
    return tuple(
        (v.shape, v.dtype.str, v.tobytes()) if isinstance(v, np.ndarray) else v for v in record
    )


class Stages:
    """The accurate solver's stages over a
    :class:`~hybridfluid.backends.warp_backend.WarpBackend`'s sorted buffers (the binning
    and the equation of state are the backend's own), with the static boundary particles
    (sorted again whenever the backend's grid changes)."""

    def __init__(self, backend, boundary: np.ndarray) -> None:
        self.b = backend
        positions = np.asarray(boundary, dtype=np.float32).reshape(-1, 3)
        self._bnd = _BoundaryParticles(positions, backend.device)
        self._vmax2 = wp.zeros(1, dtype=wp.float32, device=backend.device)
        self._counts = wp.zeros(2, dtype=wp.int32, device=backend.device)

    def _boundary(self) -> _BoundaryParticles:
        bnd, b = self._bnd, self.b
        if bnd.grid_key != b.grid_key:
            bnd.sort(b)
            bnd.grid_key = b.grid_key
        return bnd

    def _consts(self, c: AccurateConsts):
        def build():
            s = ConstsStruct()
            for field, value in zip(c._fields, c, strict=True):
                if isinstance(value, np.ndarray):
                    value = wp.vec3(*map(float, value))
                elif isinstance(value, (bool, int, np.integer, np.bool_)):
                    value = int(value)
                setattr(s, field, value)
            return s

        return self.b.cached("accurate", _record_key(c), build)

    def _domain(self, dom: Domain):
        d = self.b.device

        def obstacles(a: np.ndarray, width: int):
            return wp.array(
                np.asarray(a, dtype=np.float32).reshape(-1, width), dtype=wp.float32, device=d
            )

        def build():
            s = DomainStruct()
            s.lo, s.hi, s.size = (wp.vec3(*map(float, v)) for v in (dom.lo, dom.hi, dom.size))
            s.per = wp.vec3i(*map(int, dom.per))
            s.boxes = obstacles(dom.boxes, 6)
            s.spheres = obstacles(dom.spheres, 4)
            return s

        return self.b.cached("domain", _record_key(dom), build)

    def density(self, dom: Domain, c: AccurateConsts) -> None:
        """Wendland density of the sorted fluid over fluid and boundary neighbours."""
        b = self.b
        bnd = self._boundary()
        b.launch(
            density,
            b.n,
            [
                b.cur.pos,
                b.start,
                b.cell,
                b.grid_struct,
                bnd.pos,
                bnd.start,
                self._domain(dom),
                self._consts(c),
                b.rho,
                b.inv_rho,
            ],
        )

    def boundary(self, dom: Domain, c: AccurateConsts) -> None:
        """The boundary particles' pressure (p/rho^2) and no-slip velocity from the fluid."""
        b = self.b
        bnd = self._boundary()
        b.launch(
            boundary_state,
            bnd.m,
            [
                bnd.pos,
                bnd.cell,
                b.cur.pos,
                b.cur.vel,
                b.rho,
                b.p,
                b.start,
                b.grid_struct,
                self._domain(dom),
                self._consts(c),
                bnd.p,
                bnd.p_rho2,
                bnd.vel,
            ],
        )

    def forces(self, dom: Domain, c: AccurateConsts) -> None:
        """Pressure, viscosity and gravity accelerations into the backend's ``acc``."""
        b = self.b
        bnd = self._boundary()
        cur = b.cur
        b.launch(
            forces,
            b.n,
            [
                cur.pos,
                cur.vel,
                b.inv_rho,
                b.p_rho2,
                b.start,
                b.cell,
                b.grid_struct,
                bnd.pos,
                bnd.vel,
                bnd.p_rho2,
                bnd.start,
                self._domain(dom),
                self._consts(c),
                b.acc,
            ],
        )

    def integrate(self, dt: float, dom: Domain, w: Integration) -> tuple[float, int, int]:
        """Advance by dt (see :func:`integrate`); returns (largest |v|^2, count of bad
        particles, count of particles the clamp or a guard put back)."""
        b = self.b
        s = b.cached("integration", w, lambda: fill(IntegrationStruct, w))
        self._vmax2.zero_()
        self._counts.zero_()
        cur = b.cur
        b.reduce(
            integrate,
            [
                cur.pos,
                cur.vel,
                b.acc,
                b.f(dt),
                self._domain(dom),
                s,
                b.n,
                self._vmax2,
                self._counts,
            ],
        )
        bad, guarded = (int(k) for k in self._counts.numpy())
        return float(self._vmax2.numpy()[0]), bad, guarded
