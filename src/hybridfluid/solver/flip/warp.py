"""FLIP/APIC on the Warp backend: the stages of :class:`~.step.Pipeline` as Warp kernels over
a :class:`~hybridfluid.backends.warp_backend.WarpBackend`'s device buffers, in float32 (the
formulas of :mod:`.numba`, :mod:`.projection`, :mod:`.advection`, :mod:`.volume` and
:mod:`.solids`; their constants are imported from there, declared once).

One substep (:meth:`Stages.substep`), every array on the device:

    sort by MAC cell -> particle-to-grid (APIC) -> gravity -> mark cells -> level set
    1/2 - rho/rho0 -> ghost-fluid Poisson matrix (warp.sparse BSR) -> CG (warp.optim) ->
    u -= grad q -> extrapolate into air -> ghost nodes -> grid-to-particle -> RK2 advection
    -> volume correction (a second solve) -> obstacle push-out -> rho, p at the particles

- **Sort**: a stable radix sort of MAC-cell keys written at the particles' ids, so each
  cell is in particle-id order and the slots depend on the state only (not on how the
  substeps were batched into calls).
- **Particle to grid** (and the density on the grid) is a scatter with
  ``wp.atomic_add``: each particle adds its 27 weighted masses and momenta per component.
  On a CUDA device the atomics' order varies, so the float32 sums (and so a run) are **not
  bit-identical run to run on a GPU** (Warp's ``DeterministicMode.RUN_TO_RUN`` module
  option would make them so, at a cost not measured here: no GPU). On Warp's CPU device
  a kernel runs its threads in order on one core: a run repeats bit for bit there, and
  for any batching of its substeps into calls (tested). The Numba backend's scatter sums
  each node in slot order in float64: the two agree to float32 rounding, not bit for bit.
- **The pressure solve** is ``warp.optim.linear.cg`` with Warp's Jacobi preconditioner
  (``preconditioner(A, "diag")``) over a ``warp.sparse`` BSR matrix of 1 x 1 blocks with
  one row per cell: the ghost-fluid matrix of :mod:`.projection` on the fluid cells, the
  identity on the others (their right-hand side is 0, so they stay at 0 and the CG
  iterates on the fluid cells only). Its topology (7 entries a row) is built once per grid
  with a triplet map; each solve only rewrites the values. The tolerance is the Numba
  solver's: the largest residual on a fluid cell (``flip_tolerance``, 1/s), measured on
  the true residual b - A q. The CG's own test is on the (recursively updated) residual's
  L2 norm, stopped at ``flip_tolerance``: the L2 norm bounds the largest entry from above,
  so the test is stricter than the Numba solver's (more iterations, never a looser
  solve); the true residual is then measured, and should the recursive one have drifted
  below it the CG goes on from its last iterate. The iterations are capped at
  ``flip_max_iterations`` in all. The report is a
  :class:`~.projection.SolveReport`. Jacobi needs more iterations than the Numba backend's
  multigrid preconditioner; each is a few bandwidth-bound kernels.
- **APIC's matrices** stay on the device between substeps (two buffers, swapped as the
  particle buffers are): :class:`DeviceAffine` hands them to the solver and converts to
  the host's (3, 3, N) float64 array only when the solver stores them (``end_step``,
  once per call; the call's first substep uploads them back); :attr:`Stages.ids`
  downloads the new order's particle ids likewise.

Measured on Warp's CPU device (one thread; 2-core machine at load ~1.8), 20,280-particle
dam break: 210 ms a substep against the Numba backend's 11.6 ms, the pressure solve 109 ms
(75 Jacobi-CG iterations against multigrid's 8) and the volume correction 77 ms (48
against 4) of it; P2G 4.3 ms, extrapolation 11.7 ms. float32 is enough for the solve at
these sizes: the true residual's largest entry ends at 1e-5 to 8e-5 1/s for
flip_tolerance 1e-4 (a float32 floor would show as solves stopping at
flip_max_iterations, which the report counts). No GPU figures yet.
"""

from __future__ import annotations

from time import perf_counter
from typing import NamedTuple

import numpy as np
import warp as wp
import warp.optim.linear as wl
import warp.sparse as wsp

from .advection import CLAMP_MARGIN
from .mac import PAD, MacGrid
from .projection import AIR, FLUID, SOLID, THETA_MIN, SolveReport
from .solids import PUSH_PASSES, mark_solids
from .step import PUSH_MARGIN, VOLUME_TOLERANCE, extrapolation_layers
from .volume import DISPLACEMENT_LAYERS, MAX_MOVE

__all__ = ["DeviceAffine", "Stages", "WarpStepOut"]

wp.set_module_options({"enable_backward": False})

_PAD = wp.constant(PAD)
_AIR = wp.constant(AIR)
_FLUID = wp.constant(FLUID)
_SOLID = wp.constant(SOLID)
_THETA_MIN = wp.constant(wp.float32(THETA_MIN))
_PUSH_PASSES = wp.constant(PUSH_PASSES)


@wp.struct
class Mac:
    """The MAC grid of :class:`~.mac.MacGrid` in float32: the corner, the cell sides, the
    cell counts, and the box less the advection's clamp margin (rounded inwards from the
    float64 values, so that a clamped particle is inside the float64 box too)."""

    lo: wp.vec3
    h: wp.vec3
    n: wp.vec3i
    clo: wp.vec3
    chi: wp.vec3


def _mac_struct(g: MacGrid) -> Mac:
    s = Mac()
    lo = np.array([g.lo_x, g.lo_y, g.lo_z])
    h = np.array([g.hx, g.hy, g.hz])
    n = np.array([g.nx, g.ny, g.nz])
    hi = lo + n * h
    margin = CLAMP_MARGIN * h
    clo = (lo + margin).astype(np.float32)
    chi = (hi - margin).astype(np.float32)
    clo = np.where(clo < lo + margin, np.nextafter(clo, np.float32(np.inf)), clo)
    chi = np.where(chi > hi - margin, np.nextafter(chi, np.float32(-np.inf)), chi)
    s.lo = wp.vec3(*lo.astype(np.float32))
    s.h = wp.vec3(*h.astype(np.float32))
    s.n = wp.vec3i(*map(int, n))
    s.clo = wp.vec3(*clo.astype(np.float32))
    s.chi = wp.vec3(*chi.astype(np.float32))
    return s


# --- grid helpers ----------------------------------------------------------------------------


@wp.func
def face_offset(axis: int) -> wp.vec3:
    """Where component ``axis``'s nodes sit in a cell, in cells: 0 along its own axis, 1/2
    along the others."""
    if axis == 0:
        return wp.vec3(0.0, 0.5, 0.5)
    if axis == 1:
        return wp.vec3(0.5, 0.0, 0.5)
    return wp.vec3(0.5, 0.5, 0.0)


@wp.func
def unit(axis: int) -> wp.vec3i:
    if axis == 0:
        return wp.vec3i(1, 0, 0)
    if axis == 1:
        return wp.vec3i(0, 1, 0)
    return wp.vec3i(0, 0, 1)


@wp.func
def direction(s: int) -> wp.vec3i:
    """The six neighbours in the order -x, +x, -y, +y, -z, +z."""
    d = unit(s // 2)
    if s % 2 == 0:
        return -d
    return d


@wp.func
def node_base(s: float, size: int) -> int:
    """The first of the 3 B-spline nodes at coordinate ``s`` (node units): floor(s - 1/2),
    kept inside the stored array (whose PAD ghost nodes hold any particle in the box)."""
    return wp.clamp(wp.int32(wp.floor(s - 0.5)), -_PAD, size - _PAD - 3)


@wp.func
def bspline(s: float, base: int) -> wp.vec3:
    """The quadratic B-spline's weights of nodes base, base + 1, base + 2 (:mod:`.numba`)."""
    f = s - wp.float32(base)
    a = 1.5 - f
    b = f - 1.0
    c = f - 0.5
    return wp.vec3(0.5 * a * a, 0.75 - b * b, 0.5 * c * c)


@wp.func
def inside_box(x: wp.vec3, g: Mac) -> wp.vec3:
    """``x`` clamped into the box less the clamp margin (:func:`.advection._inside`)."""
    return wp.vec3(
        wp.clamp(x[0], g.clo[0], g.chi[0]),
        wp.clamp(x[1], g.clo[1], g.chi[1]),
        wp.clamp(x[2], g.clo[2], g.chi[2]),
    )


@wp.func
def cell_of(x: wp.vec3, g: Mac) -> wp.vec3i:
    """The cell of a point (outside the box: the nearest cell)."""
    return wp.vec3i(
        wp.clamp(wp.int32(wp.floor((x[0] - g.lo[0]) / g.h[0])), 0, g.n[0] - 1),
        wp.clamp(wp.int32(wp.floor((x[1] - g.lo[1]) / g.h[1])), 0, g.n[1] - 1),
        wp.clamp(wp.int32(wp.floor((x[2] - g.lo[2]) / g.h[2])), 0, g.n[2] - 1),
    )


@wp.func
def in_cells(c: wp.vec3i, g: Mac) -> bool:
    return (
        c[0] >= 0 and c[1] >= 0 and c[2] >= 0 and c[0] < g.n[0] and c[1] < g.n[1] and c[2] < g.n[2]
    )


@wp.func
def is_open(cells: wp.array3d(dtype=wp.int32), c: wp.vec3i, g: Mac) -> bool:
    """In the box and not solid (a face towards it is not a wall)."""
    if not in_cells(c, g):
        return False
    return cells[c[0], c[1], c[2]] != _SOLID


@wp.func
def theta(phi_c: float, phi_a: float) -> float:
    """The ghost fluid's surface fraction from fluid cell c towards air cell a
    (:func:`.projection._theta`)."""
    if phi_c >= 0.0:
        return _THETA_MIN
    if phi_a <= 0.0:
        return 1.0
    return wp.max(phi_c / (phi_c - phi_a), _THETA_MIN)


@wp.func
def trilinear(u: wp.array3d(dtype=wp.float32), axis: int, x: wp.vec3, g: Mac) -> float:
    """The trilinear interpolation of the stored face array ``u`` at ``x`` (in the box)."""
    off = face_offset(axis)
    sx = (x[0] - g.lo[0]) / g.h[0] - off[0]
    sy = (x[1] - g.lo[1]) / g.h[1] - off[1]
    sz = (x[2] - g.lo[2]) / g.h[2] - off[2]
    i = wp.int32(wp.floor(sx))
    j = wp.int32(wp.floor(sy))
    k = wp.int32(wp.floor(sz))
    fx = sx - wp.float32(i)
    fy = sy - wp.float32(j)
    fz = sz - wp.float32(k)
    i += _PAD
    j += _PAD
    k += _PAD
    c00 = u[i, j, k] * (1.0 - fx) + u[i + 1, j, k] * fx
    c10 = u[i, j + 1, k] * (1.0 - fx) + u[i + 1, j + 1, k] * fx
    c01 = u[i, j, k + 1] * (1.0 - fx) + u[i + 1, j, k + 1] * fx
    c11 = u[i, j + 1, k + 1] * (1.0 - fx) + u[i + 1, j + 1, k + 1] * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    return c0 * (1.0 - fz) + c1 * fz


@wp.func
def velocity(
    u: wp.array3d(dtype=wp.float32),
    v: wp.array3d(dtype=wp.float32),
    w: wp.array3d(dtype=wp.float32),
    x: wp.vec3,
    g: Mac,
) -> wp.vec3:
    return wp.vec3(trilinear(u, 0, x, g), trilinear(v, 1, x, g), trilinear(w, 2, x, g))


# --- sort ------------------------------------------------------------------------------------


@wp.kernel
def mac_keys(
    pos: wp.array(dtype=wp.vec3),
    ids: wp.array(dtype=wp.int32),
    g: Mac,
    keys: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
):
    """Each particle's MAC cell (x fastest, as :func:`.numba.sort_by_cell` numbers them),
    written at the particle's id: the stable sort that follows orders each cell by
    particle id whatever order the rows are in, so the slots (and every sum over them)
    depend on the state only, not on how the substeps were batched into calls."""
    k = wp.tid()
    i = ids[k]
    c = cell_of(pos[k], g)
    keys[i] = (c[2] * g.n[1] + c[1]) * g.n[0] + c[0]
    vals[i] = i
    row_of[i] = k


@wp.kernel
def gather_particles(
    vals: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
    src_pos: wp.array(dtype=wp.vec3),
    src_vel: wp.array(dtype=wp.vec3),
    src_ids: wp.array(dtype=wp.int32),
    src_aff: wp.array(dtype=wp.mat33),
    apic: int,
    dst_pos: wp.array(dtype=wp.vec3),
    dst_vel: wp.array(dtype=wp.vec3),
    dst_ids: wp.array(dtype=wp.int32),
    dst_aff: wp.array(dtype=wp.mat33),
):
    """Slot s of the new buffers from the old row of particle vals[s] (FLIP's particles
    carry no affine matrix: zeros unless ``apic``)."""
    s = wp.tid()
    i = vals[s]
    k = row_of[i]
    dst_pos[s] = src_pos[k]
    dst_vel[s] = src_vel[k]
    dst_ids[s] = i
    if apic != 0:
        dst_aff[s] = src_aff[k]
    else:
        dst_aff[s] = wp.mat33(0.0)


# --- particle to grid ------------------------------------------------------------------------


@wp.func
def scatter_component(
    x: wp.vec3,
    va: float,
    ca: wp.vec3,
    mass: float,
    axis: int,
    g: Mac,
    u: wp.array3d(dtype=wp.float32),
    m: wp.array3d(dtype=wp.float32),
):
    """Add one particle's w m and w m (v_a + c_a . (x_i - x_p)) to component ``axis``'s 27
    nodes (APIC, Jiang et al. 2015)."""
    off = face_offset(axis)
    sx = (x[0] - g.lo[0]) / g.h[0] - off[0]
    sy = (x[1] - g.lo[1]) / g.h[1] - off[1]
    sz = (x[2] - g.lo[2]) / g.h[2] - off[2]
    bx = node_base(sx, u.shape[0])
    by = node_base(sy, u.shape[1])
    bz = node_base(sz, u.shape[2])
    wx = bspline(sx, bx)
    wy = bspline(sy, by)
    wz = bspline(sz, bz)
    for a in range(3):
        tx = ca[0] * (g.lo[0] + (wp.float32(bx + a) + off[0]) * g.h[0] - x[0])
        for b in range(3):
            txy = tx + ca[1] * (g.lo[1] + (wp.float32(by + b) + off[1]) * g.h[1] - x[1])
            wxy = wx[a] * wy[b]
            for c in range(3):
                lin = txy + ca[2] * (g.lo[2] + (wp.float32(bz + c) + off[2]) * g.h[2] - x[2])
                wm = wxy * wz[c] * mass
                i = bx + a + _PAD
                j = by + b + _PAD
                k = bz + c + _PAD
                wp.atomic_add(m, i, j, k, wm)
                wp.atomic_add(u, i, j, k, wm * (va + lin))


@wp.kernel
def particle_to_grid(
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    aff: wp.array(dtype=wp.mat33),
    mass: float,
    g: Mac,
    u0: wp.array3d(dtype=wp.float32),
    u1: wp.array3d(dtype=wp.float32),
    u2: wp.array3d(dtype=wp.float32),
    m0: wp.array3d(dtype=wp.float32),
    m1: wp.array3d(dtype=wp.float32),
    m2: wp.array3d(dtype=wp.float32),
):
    """The APIC scatter of one particle into the three components' momenta and masses."""
    p = wp.tid()
    x = pos[p]
    v = vel[p]
    c = aff[p]
    scatter_component(x, v[0], c[0], mass, 0, g, u0, m0)
    scatter_component(x, v[1], c[1], mass, 1, g, u1, m1)
    scatter_component(x, v[2], c[2], mass, 2, g, u2, m2)


@wp.kernel
def face_velocity(
    u: wp.array3d(dtype=wp.float32),
    m: wp.array3d(dtype=wp.float32),
    dt_g: float,
    keep_old: int,
    old: wp.array3d(dtype=wp.float32),
):
    """u = momentum / mass (0 where no particle reaches), kept in ``old`` for FLIP's
    change, then gravity: u += dt g_a on every node."""
    i, j, k = wp.tid()
    mi = m[i, j, k]
    v = wp.float32(0.0)
    if mi > 0.0:
        v = u[i, j, k] / mi
    if keep_old != 0:
        old[i, j, k] = v
    u[i, j, k] = v + dt_g


# --- cells and the level set -----------------------------------------------------------------


@wp.kernel
def reset_cells(solid: wp.array3d(dtype=wp.int32), cells: wp.array3d(dtype=wp.int32)):
    i, j, k = wp.tid()
    if solid[i, j, k] != 0:
        cells[i, j, k] = _SOLID
    else:
        cells[i, j, k] = _AIR


@wp.kernel
def mark_fluid(pos: wp.array(dtype=wp.vec3), g: Mac, cells: wp.array3d(dtype=wp.int32)):
    """FLUID where a particle lies in a cell that is not solid (every writer writes the
    same value)."""
    c = cell_of(pos[wp.tid()], g)
    if cells[c[0], c[1], c[2]] != _SOLID:
        cells[c[0], c[1], c[2]] = _FLUID


@wp.func
def fold(c: int, n: int) -> int:
    """The cell inside the box that the ghost cell ``c`` mirrors (:func:`.volume._fold`)."""
    r = c
    if r < 0:
        r = -1 - r
    elif r >= n:
        r = 2 * n - 1 - r
    return wp.clamp(r, 0, n - 1)


@wp.kernel
def cell_density(
    pos: wp.array(dtype=wp.vec3), mv: float, g: Mac, rho: wp.array3d(dtype=wp.float32)
):
    """rho_c += m w_cp / V, the B-spline centred on the cells, the weight beyond a wall
    folded onto its mirror cell (:func:`.volume.cell_density`)."""
    x = inside_box(pos[wp.tid()], g)
    sx = (x[0] - g.lo[0]) / g.h[0] - 0.5
    sy = (x[1] - g.lo[1]) / g.h[1] - 0.5
    sz = (x[2] - g.lo[2]) / g.h[2] - 0.5
    bx = wp.int32(wp.floor(sx - 0.5))
    by = wp.int32(wp.floor(sy - 0.5))
    bz = wp.int32(wp.floor(sz - 0.5))
    wx = bspline(sx, bx)
    wy = bspline(sy, by)
    wz = bspline(sz, bz)
    for c in range(3):
        k = fold(bz + c, g.n[2])
        for b in range(3):
            j = fold(by + b, g.n[1])
            wyz = wy[b] * wz[c] * mv
            for a in range(3):
                wp.atomic_add(rho, fold(bx + a, g.n[0]), j, k, wx[a] * wyz)


@wp.kernel
def level_set(
    rho: wp.array3d(dtype=wp.float32), inv_rho0: float, phi: wp.array3d(dtype=wp.float32)
):
    """phi = 1/2 - rho / rho0: the surface where a cell is half full."""
    i, j, k = wp.tid()
    phi[i, j, k] = rho[i, j, k] * (-inv_rho0) + 0.5


# --- the pressure projection -----------------------------------------------------------------


@wp.kernel
def no_flow_faces(
    u: wp.array3d(dtype=wp.float32), cells: wp.array3d(dtype=wp.int32), axis: int, g: Mac
):
    """No normal flow on the walls (their whole planes, ghost rows included) and on every
    interior face with a solid cell on either side (:func:`.projection._solid_walls`,
    :func:`.projection._solid_faces`)."""
    fi, fj, fk = wp.tid()
    f = wp.vec3i(fi - _PAD, fj - _PAD, fk - _PAD)
    na = g.n[axis]
    if f[axis] == 0 or f[axis] == na:
        u[fi, fj, fk] = 0.0
        return
    if f[axis] < 0 or f[axis] > na:
        return
    hi = f
    lo = f - unit(axis)
    if not (in_cells(hi, g) and in_cells(lo, g)):
        return
    if cells[lo[0], lo[1], lo[2]] == _SOLID or cells[hi[0], hi[1], hi[2]] == _SOLID:
        u[fi, fj, fk] = 0.0


@wp.kernel
def divergence_rhs(
    u: wp.array3d(dtype=wp.float32),
    v: wp.array3d(dtype=wp.float32),
    w: wp.array3d(dtype=wp.float32),
    cells: wp.array3d(dtype=wp.int32),
    g: Mac,
    b: wp.array3d(dtype=wp.float32),
):
    """b = -div u on the fluid cells, 0 elsewhere."""
    i, j, k = wp.tid()
    d = wp.float32(0.0)
    if cells[i, j, k] == _FLUID:
        P = _PAD
        d = -(
            (u[P + i + 1, P + j, P + k] - u[P + i, P + j, P + k]) / g.h[0]
            + (v[P + i, P + j + 1, P + k] - v[P + i, P + j, P + k]) / g.h[1]
            + (w[P + i, P + j, P + k + 1] - w[P + i, P + j, P + k]) / g.h[2]
        )
    b[i, j, k] = d


@wp.kernel
def poisson_topology(g: Mac, rows: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32)):
    """7 triplets a cell (row r = its C-order index): the diagonal, then the six
    neighbours (-x, +x, -y, +y, -z, +z); a neighbour outside the box repeats the diagonal
    (with the value 0: duplicates are summed)."""
    i, j, k = wp.tid()
    r = (i * g.n[1] + j) * g.n[2] + k
    rows[7 * r] = r
    cols[7 * r] = r
    for s in range(6):
        c = wp.vec3i(i, j, k) + direction(s)
        col = r
        if in_cells(c, g):
            col = (c[0] * g.n[1] + c[1]) * g.n[2] + c[2]
        rows[7 * r + 1 + s] = r
        cols[7 * r + 1 + s] = col


@wp.kernel
def poisson_values(
    cells: wp.array3d(dtype=wp.int32),
    phi: wp.array3d(dtype=wp.float32),
    g: Mac,
    ghost: int,
    values: wp.array(dtype=wp.float32),
):
    """The values of :func:`poisson_topology`'s triplets: on a fluid cell, 1/h_a^2 per open
    neighbour on the diagonal plus the ghost fluid's (1/theta - 1)/h_a^2 per air neighbour
    (with ``ghost``), -1/h_a^2 per fluid neighbour (:mod:`.projection`); the identity on
    the other cells."""
    i, j, k = wp.tid()
    r = (i * g.n[1] + j) * g.n[2] + k
    if cells[i, j, k] != _FLUID:
        values[7 * r] = 1.0
        for s in range(6):
            values[7 * r + 1 + s] = 0.0
        return
    pc = phi[i, j, k]
    diag = wp.float32(0.0)
    extra = wp.float32(0.0)
    for s in range(6):
        ha = g.h[s // 2]
        coef = 1.0 / (ha * ha)
        c = wp.vec3i(i, j, k) + direction(s)
        value = wp.float32(0.0)
        if is_open(cells, c, g):
            diag += coef
            kind = cells[c[0], c[1], c[2]]
            if kind == _FLUID:
                value = -coef
            elif ghost != 0 and kind == _AIR:
                extra += (1.0 / theta(pc, phi[c[0], c[1], c[2]]) - 1.0) * coef
        values[7 * r + 1 + s] = value
    values[7 * r] = diag + extra


@wp.kernel
def fluid_max_abs(
    r: wp.array3d(dtype=wp.float32),
    cells: wp.array3d(dtype=wp.int32),
    out: wp.array(dtype=wp.float32),
):
    """out[0] = max |r| over the fluid cells (a NaN counts as the largest float)."""
    i, j, k = wp.tid()
    if cells[i, j, k] == _FLUID:
        a = wp.abs(r[i, j, k])
        if not (a <= 3.0e38):
            a = 3.4e38
        wp.atomic_max(out, 0, a)


@wp.func
def face_gradient(
    ca: int, cb: int, qa: float, qb: float, pa: float, pb: float, h: float, ghost: int
) -> float:
    """(q_b - q_a) / h across the face from cell a to b, q = 0 in air, a fluid-air face at
    the ghost fluid's theta h (:func:`.projection._face_gradient`)."""
    if ca == _FLUID and cb == _FLUID:
        return (qb - qa) / h
    if ca == _FLUID:
        t = wp.float32(1.0)
        if ghost != 0:
            t = theta(pa, pb)
        return (0.0 - qa) / (t * h)
    t = wp.float32(1.0)
    if ghost != 0:
        t = theta(pb, pa)
    return (qb - 0.0) / (t * h)


@wp.kernel
def subtract_gradient(
    u: wp.array3d(dtype=wp.float32),
    cells: wp.array3d(dtype=wp.int32),
    q: wp.array3d(dtype=wp.float32),
    phi: wp.array3d(dtype=wp.float32),
    axis: int,
    g: Mac,
    ghost: int,
):
    """u -= grad q on every interior face between two open cells of which one is fluid."""
    fi, fj, fk = wp.tid()
    hi = wp.vec3i(fi - _PAD, fj - _PAD, fk - _PAD)
    lo = hi - unit(axis)
    if not (in_cells(hi, g) and in_cells(lo, g)):
        return
    ca = cells[lo[0], lo[1], lo[2]]
    cb = cells[hi[0], hi[1], hi[2]]
    if ca != _SOLID and cb != _SOLID and (ca == _FLUID or cb == _FLUID):
        u[fi, fj, fk] = u[fi, fj, fk] - face_gradient(
            ca,
            cb,
            q[lo[0], lo[1], lo[2]],
            q[hi[0], hi[1], hi[2]],
            phi[lo[0], lo[1], lo[2]],
            phi[hi[0], hi[1], hi[2]],
            g.h[axis],
            ghost,
        )


# --- extrapolation and ghost nodes -----------------------------------------------------------


@wp.kernel
def known_faces(
    cells: wp.array3d(dtype=wp.int32), axis: int, g: Mac, known: wp.array3d(dtype=wp.int32)
):
    """1 where a fluid cell touches the face (:func:`.advection.known_faces`), else 0."""
    fi, fj, fk = wp.tid()
    hi = wp.vec3i(fi - _PAD, fj - _PAD, fk - _PAD)
    lo = hi - unit(axis)
    kn = 0
    # nested tests: Warp evaluates both operands of `and`, so a guard must not share its
    # expression with the load it guards
    if in_cells(hi, g):  # noqa: SIM102
        if cells[hi[0], hi[1], hi[2]] == _FLUID:
            kn = 1
    if in_cells(lo, g):  # noqa: SIM102
        if cells[lo[0], lo[1], lo[2]] == _FLUID:
            kn = 1
    known[fi, fj, fk] = kn


@wp.kernel
def extrapolation_sweep(
    u_in: wp.array3d(dtype=wp.float32),
    k_in: wp.array3d(dtype=wp.int32),
    u_out: wp.array3d(dtype=wp.float32),
    k_out: wp.array3d(dtype=wp.int32),
):
    """One Jacobi sweep (:func:`.advection.extrapolate`): an unknown face with known
    neighbours (of the six along the axes) takes their mean and becomes known."""
    i, j, k = wp.tid()
    if k_in[i, j, k] != 0:
        u_out[i, j, k] = u_in[i, j, k]
        k_out[i, j, k] = 1
        return
    s = wp.float32(0.0)
    c = wp.int32(0)
    for t in range(6):
        n = wp.vec3i(i, j, k) + direction(t)
        inside = n[0] >= 0 and n[1] >= 0 and n[2] >= 0
        inside = inside and n[0] < u_in.shape[0] and n[1] < u_in.shape[1]
        if inside and n[2] < u_in.shape[2]:  # noqa: SIM102 (the guard apart: see known_faces)
            if k_in[n[0], n[1], n[2]] != 0:
                s += u_in[n[0], n[1], n[2]]
                c += 1
    if c > 0:
        u_out[i, j, k] = s / wp.float32(c)
        k_out[i, j, k] = 1
    else:
        u_out[i, j, k] = u_in[i, j, k]
        k_out[i, j, k] = 0


@wp.kernel
def zero_solid_faces(
    u: wp.array3d(dtype=wp.float32), cells: wp.array3d(dtype=wp.int32), axis: int, g: Mac
):
    """0 on every interior face between a solid cell and one that is not
    (:func:`.advection.zero_solid_faces`)."""
    fi, fj, fk = wp.tid()
    hi = wp.vec3i(fi - _PAD, fj - _PAD, fk - _PAD)
    lo = hi - unit(axis)
    if not (in_cells(hi, g) and in_cells(lo, g)):
        return
    a = cells[lo[0], lo[1], lo[2]] == _SOLID
    b = cells[hi[0], hi[1], hi[2]] == _SOLID
    if a != b:
        u[fi, fj, fk] = 0.0


@wp.kernel
def fill_ghosts(u: wp.array3d(dtype=wp.float32), axis: int, g: Mac):
    """A ghost node copies the nearest node inside the box (reads inside nodes only,
    writes ghost nodes only: no race)."""
    fi, fj, fk = wp.tid()
    e = unit(axis)
    ci = wp.clamp(fi, _PAD, _PAD + g.n[0] + e[0] - 1)
    cj = wp.clamp(fj, _PAD, _PAD + g.n[1] + e[1] - 1)
    ck = wp.clamp(fk, _PAD, _PAD + g.n[2] + e[2] - 1)
    if ci != fi or cj != fj or ck != fk:
        u[fi, fj, fk] = u[ci, cj, ck]


@wp.kernel
def zero_walls(u: wp.array3d(dtype=wp.float32), axis: int, g: Mac):
    """The walls' normal faces (the whole planes) to 0, after :func:`fill_ghosts`."""
    fi, fj, fk = wp.tid()
    f = wp.vec3i(fi, fj, fk)
    if f[axis] == _PAD or f[axis] == _PAD + g.n[axis]:
        u[fi, fj, fk] = 0.0


# --- grid to particle, advection -------------------------------------------------------------


@wp.func
def gather_component(x: wp.vec3, axis: int, g: Mac, u: wp.array3d(dtype=wp.float32)) -> wp.vec4:
    """(v_a, sum w u (x_i - x_p) / (h^2/4) per axis): the component and its APIC affine
    vector at ``x`` (:func:`.numba.g2p`)."""
    off = face_offset(axis)
    sx = (x[0] - g.lo[0]) / g.h[0] - off[0]
    sy = (x[1] - g.lo[1]) / g.h[1] - off[1]
    sz = (x[2] - g.lo[2]) / g.h[2] - off[2]
    bx = node_base(sx, u.shape[0])
    by = node_base(sy, u.shape[1])
    bz = node_base(sz, u.shape[2])
    wx = bspline(sx, bx)
    wy = bspline(sy, by)
    wz = bspline(sz, bz)
    v = wp.float32(0.0)
    cx = wp.float32(0.0)
    cy = wp.float32(0.0)
    cz = wp.float32(0.0)
    for c in range(3):
        dz = g.lo[2] + (wp.float32(bz + c) + off[2]) * g.h[2] - x[2]
        for b in range(3):
            dy = g.lo[1] + (wp.float32(by + b) + off[1]) * g.h[1] - x[1]
            wyz = wy[b] * wz[c]
            for a in range(3):
                dx = g.lo[0] + (wp.float32(bx + a) + off[0]) * g.h[0] - x[0]
                wu = wx[a] * wyz * u[bx + a + _PAD, by + b + _PAD, bz + c + _PAD]
                v += wu
                cx += wu * dx
                cy += wu * dy
                cz += wu * dz
    return wp.vec4(
        v,
        cx * (4.0 / (g.h[0] * g.h[0])),
        cy * (4.0 / (g.h[1] * g.h[1])),
        cz * (4.0 / (g.h[2] * g.h[2])),
    )


@wp.func
def gather_change(
    x: wp.vec3,
    axis: int,
    g: Mac,
    u: wp.array3d(dtype=wp.float32),
    old: wp.array3d(dtype=wp.float32),
) -> float:
    """FLIP's change of component ``axis`` at ``x``: sum w (u - u_old)."""
    off = face_offset(axis)
    sx = (x[0] - g.lo[0]) / g.h[0] - off[0]
    sy = (x[1] - g.lo[1]) / g.h[1] - off[1]
    sz = (x[2] - g.lo[2]) / g.h[2] - off[2]
    bx = node_base(sx, u.shape[0])
    by = node_base(sy, u.shape[1])
    bz = node_base(sz, u.shape[2])
    wx = bspline(sx, bx)
    wy = bspline(sy, by)
    wz = bspline(sz, bz)
    d = wp.float32(0.0)
    for c in range(3):
        for b in range(3):
            wyz = wy[b] * wz[c]
            for a in range(3):
                i = bx + a + _PAD
                j = by + b + _PAD
                k = bz + c + _PAD
                d += wx[a] * wyz * (u[i, j, k] - old[i, j, k])
    return d


@wp.kernel
def grid_to_particle_apic(
    pos: wp.array(dtype=wp.vec3),
    g: Mac,
    u0: wp.array3d(dtype=wp.float32),
    u1: wp.array3d(dtype=wp.float32),
    u2: wp.array3d(dtype=wp.float32),
    vel: wp.array(dtype=wp.vec3),
    aff: wp.array(dtype=wp.mat33),
):
    """APIC: v_p = sum w u, c_p = D^-1 sum w u (x_i - x_p), per component."""
    p = wp.tid()
    x = pos[p]
    a = gather_component(x, 0, g, u0)
    b = gather_component(x, 1, g, u1)
    c = gather_component(x, 2, g, u2)
    vel[p] = wp.vec3(a[0], b[0], c[0])
    aff[p] = wp.mat33(a[1], a[2], a[3], b[1], b[2], b[3], c[1], c[2], c[3])


@wp.kernel
def grid_to_particle_flip(
    pos: wp.array(dtype=wp.vec3),
    g: Mac,
    u0: wp.array3d(dtype=wp.float32),
    u1: wp.array3d(dtype=wp.float32),
    u2: wp.array3d(dtype=wp.float32),
    o0: wp.array3d(dtype=wp.float32),
    o1: wp.array3d(dtype=wp.float32),
    o2: wp.array3d(dtype=wp.float32),
    blend: float,
    vel: wp.array(dtype=wp.vec3),
    aff: wp.array(dtype=wp.mat33),
):
    """FLIP: v = blend (v_p + grid change) + (1 - blend) v_pic (Zhu & Bridson 2005); no
    affine matrix. ``vel`` is read and written per particle."""
    p = wp.tid()
    x = pos[p]
    v = vel[p]
    pic = wp.vec3(
        gather_component(x, 0, g, u0)[0],
        gather_component(x, 1, g, u1)[0],
        gather_component(x, 2, g, u2)[0],
    )
    change = wp.vec3(
        gather_change(x, 0, g, u0, o0),
        gather_change(x, 1, g, u1, o1),
        gather_change(x, 2, g, u2, o2),
    )
    vel[p] = blend * (v + change) + (1.0 - blend) * pic
    aff[p] = wp.mat33(0.0)


@wp.kernel
def advect(
    pos: wp.array(dtype=wp.vec3),
    g: Mac,
    u: wp.array3d(dtype=wp.float32),
    v: wp.array3d(dtype=wp.float32),
    w: wp.array3d(dtype=wp.float32),
    dt: float,
):
    """The midpoint rule through the trilinear face velocity, clamped into the box
    (:func:`.advection.advect`)."""
    p = wp.tid()
    x = inside_box(pos[p], g)
    k1 = velocity(u, v, w, x, g)
    xm = inside_box(x + (0.5 * dt) * k1, g)
    k2 = velocity(u, v, w, xm, g)
    pos[p] = inside_box(x + dt * k2, g)


# --- the volume correction -------------------------------------------------------------------


@wp.kernel
def density_excess(
    rho: wp.array3d(dtype=wp.float32),
    inv_rho0: float,
    cells: wp.array3d(dtype=wp.int32),
    pull_back: int,
    g: Mac,
    b: wp.array3d(dtype=wp.float32),
):
    """rho / rho0 - 1 on the fluid cells, clamped to >= 0 next to air and, unless
    ``pull_back``, everywhere (:func:`.volume._excess`); 0 outside the fluid."""
    i, j, k = wp.tid()
    e = wp.float32(0.0)
    if cells[i, j, k] == _FLUID:
        e = rho[i, j, k] * inv_rho0 - 1.0
        if not (e > 0.0):
            interior = pull_back != 0
            for s in range(6):
                c = wp.vec3i(i, j, k) + direction(s)
                if in_cells(c, g):  # noqa: SIM102 (the guard apart: see known_faces)
                    if cells[c[0], c[1], c[2]] == _AIR:
                        interior = False
            if not interior:
                e = 0.0
    b[i, j, k] = e


@wp.kernel
def displacement_faces(
    cells: wp.array3d(dtype=wp.int32),
    s: wp.array3d(dtype=wp.float32),
    axis: int,
    g: Mac,
    d: wp.array3d(dtype=wp.float32),
):
    """d = -grad s on every interior face between two open cells of which one is fluid
    (s = 0 outside the fluid), 0 elsewhere (:func:`.volume._displacement_faces`)."""
    fi, fj, fk = wp.tid()
    hi = wp.vec3i(fi - _PAD, fj - _PAD, fk - _PAD)
    lo = hi - unit(axis)
    value = wp.float32(0.0)
    if in_cells(hi, g) and in_cells(lo, g):
        ca = cells[lo[0], lo[1], lo[2]]
        cb = cells[hi[0], hi[1], hi[2]]
        if ca != _SOLID and cb != _SOLID and (ca == _FLUID or cb == _FLUID):
            sa = wp.float32(0.0)
            sb = wp.float32(0.0)
            if ca == _FLUID:
                sa = s[lo[0], lo[1], lo[2]]
            if cb == _FLUID:
                sb = s[hi[0], hi[1], hi[2]]
            value = -(sb - sa) / g.h[axis]
    d[fi, fj, fk] = value


@wp.kernel
def move_particles(
    pos: wp.array(dtype=wp.vec3),
    g: Mac,
    du: wp.array3d(dtype=wp.float32),
    dv: wp.array3d(dtype=wp.float32),
    dw: wp.array3d(dtype=wp.float32),
    limit: float,
):
    """Each particle moved by the interpolated displacement, at most ``limit`` m, then
    clamped into the box (:func:`.volume._move_one`)."""
    p = wp.tid()
    x = inside_box(pos[p], g)
    d = velocity(du, dv, dw, x, g)
    n = wp.length(d)
    f = wp.float32(1.0)
    if n > limit:
        f = limit / n
    pos[p] = inside_box(x + f * d, g)


# --- obstacles -------------------------------------------------------------------------------


@wp.func
def out_of_sphere(x: wp.vec3, sphere: wp.vec4, margin: float) -> wp.vec4:
    """(x', moved): out of the sphere radially to r + margin when strictly inside
    (:func:`.solids._out_of_sphere`); a point on the centre goes up (+y)."""
    c = wp.vec3(sphere[0], sphere[1], sphere[2])
    r = sphere[3]
    d = x - c
    d2 = wp.dot(d, d)
    if not (d2 < r * r):
        return wp.vec4(x[0], x[1], x[2], 0.0)
    if d2 == 0.0:
        return wp.vec4(x[0], c[1] + (r + margin), x[2], 1.0)
    y = c + ((r + margin) / wp.sqrt(d2)) * d
    return wp.vec4(y[0], y[1], y[2], 1.0)


@wp.func
def out_of_box(
    x: wp.vec3, lo: wp.vec3, hi: wp.vec3, margin: float, dlo: wp.vec3, dhi: wp.vec3
) -> wp.vec4:
    """(x', moved): out of the box through its nearest face to margin beyond it when
    strictly inside, faces whose pushed point would leave the domain used only if every
    face would; ties to the first of -x, +x, -y, +y, -z, +z (:func:`.solids._out_of_box`)."""
    for a in range(3):
        if not (lo[a] < x[a] and x[a] < hi[a]):
            return wp.vec4(x[0], x[1], x[2], 0.0)
    best = wp.float32(3.4e38)
    best_any = wp.float32(3.4e38)
    face = wp.int32(-1)
    face_any = wp.int32(0)
    for f in range(6):
        a = f // 2
        depth = x[a] - lo[a]
        target = lo[a] - margin
        if f % 2 == 1:
            depth = hi[a] - x[a]
            target = hi[a] + margin
        if depth < best_any:
            best_any = depth
            face_any = f
        if dlo[a] < target and target < dhi[a] and depth < best:
            best = depth
            face = f
    if face < 0:
        face = face_any
    a = face // 2
    target = lo[a] - margin
    if face % 2 == 1:
        target = hi[a] + margin
    if a == 0:
        return wp.vec4(target, x[1], x[2], 1.0)
    if a == 1:
        return wp.vec4(x[0], target, x[2], 1.0)
    return wp.vec4(x[0], x[1], target, 1.0)


@wp.kernel
def push_out(
    pos: wp.array(dtype=wp.vec3),
    boxes: wp.array2d(dtype=wp.float32),
    spheres: wp.array(dtype=wp.vec4),
    margin: float,
    dlo: wp.vec3,
    dhi: wp.vec3,
):
    """A particle strictly inside an obstacle to ``margin`` beyond its surface, spheres
    then boxes, repeated while it moved, at most PUSH_PASSES times (:func:`.solids.push_out`)."""
    p = wp.tid()
    x = pos[p]
    for _ in range(_PUSH_PASSES):
        moved = wp.bool(False)
        for s in range(spheres.shape[0]):
            y = out_of_sphere(x, spheres[s], margin)
            if y[3] != 0.0:
                moved = True
                x = wp.vec3(y[0], y[1], y[2])
        for b in range(boxes.shape[0]):
            lo = wp.vec3(boxes[b, 0], boxes[b, 1], boxes[b, 2])
            hi = wp.vec3(boxes[b, 3], boxes[b, 4], boxes[b, 5])
            y = out_of_box(x, lo, hi, margin, dlo, dhi)
            if y[3] != 0.0:
                moved = True
                x = wp.vec3(y[0], y[1], y[2])
        if not moved:
            break
    pos[p] = x


# --- fields to particles ---------------------------------------------------------------------


@wp.kernel
def to_particles(
    field: wp.array3d(dtype=wp.float32),
    g: Mac,
    pos: wp.array(dtype=wp.vec3),
    edge: float,
    scale: float,
    out: wp.array(dtype=wp.float32),
):
    """out = scale x the cell-centred ``field`` interpolated trilinearly at the particle;
    ``edge`` 0 holds the edge values to the walls, 0.5 continues the last two cells' line
    (:func:`.volume.to_particles`)."""
    p = wp.tid()
    x = pos[p]
    nx = field.shape[0]
    ny = field.shape[1]
    nz = field.shape[2]
    sx = wp.clamp((x[0] - g.lo[0]) / g.h[0] - 0.5, -edge, wp.float32(nx) - 1.0 + edge)
    sy = wp.clamp((x[1] - g.lo[1]) / g.h[1] - 0.5, -edge, wp.float32(ny) - 1.0 + edge)
    sz = wp.clamp((x[2] - g.lo[2]) / g.h[2] - 0.5, -edge, wp.float32(nz) - 1.0 + edge)
    i = wp.max(wp.min(wp.int32(wp.floor(sx)), nx - 2), 0)
    j = wp.max(wp.min(wp.int32(wp.floor(sy)), ny - 2), 0)
    k = wp.max(wp.min(wp.int32(wp.floor(sz)), nz - 2), 0)
    fx = sx - wp.float32(i)
    fy = sy - wp.float32(j)
    fz = sz - wp.float32(k)
    i1 = wp.min(i + 1, nx - 1)
    j1 = wp.min(j + 1, ny - 1)
    k1 = wp.min(k + 1, nz - 1)
    c00 = field[i, j, k] * (1.0 - fx) + field[i1, j, k] * fx
    c10 = field[i, j1, k] * (1.0 - fx) + field[i1, j1, k] * fx
    c01 = field[i, j, k1] * (1.0 - fx) + field[i1, j, k1] * fx
    c11 = field[i, j1, k1] * (1.0 - fx) + field[i1, j1, k1] * fx
    c0 = c00 * (1.0 - fy) + c10 * fy
    c1 = c01 * (1.0 - fy) + c11 * fy
    out[p] = (c0 * (1.0 - fz) + c1 * fz) * scale


# --- the host side ---------------------------------------------------------------------------


class DeviceAffine:
    """APIC's matrices of the current buffers, on the device (one ``wp.mat33`` a particle,
    row a: component a's affine vector). ``numpy()`` (and ``np.asarray``) gives the host's
    (3, 3, N) float64 layout that :class:`~.solver.FLIP` stores; :class:`Stages` reads the
    device array back directly when the solver hands it in at the next substep."""

    def __init__(self, array) -> None:
        self.array = array

    @property
    def shape(self) -> tuple[int, int, int]:
        return (3, 3, self.array.shape[0])

    def numpy(self) -> np.ndarray:
        return np.ascontiguousarray(self.array.numpy().transpose(1, 2, 0), dtype=np.float64)

    def __array__(self, dtype=None, copy=None):
        a = self.numpy()
        return a if dtype is None else a.astype(dtype)


class WarpStepOut(NamedTuple):
    """What :meth:`Stages.substep` leaves, as :class:`~.step.StepOut` does: ``vel`` the new
    velocities and ``aff`` the new APIC matrices (device arrays in the new buffers' order;
    ``aff`` as :class:`DeviceAffine`), ``q`` = dt p / rho per cell (nx, ny, nz) and
    ``cells`` the labels (device arrays), the pressure solve's report and the volume
    correction's (None when it is off)."""

    vel: object
    aff: DeviceAffine
    q: object
    cells: object
    report: SolveReport
    volume: SolveReport | None = None


class _GridArrays:
    """The device arrays of one MAC grid: face velocities, masses, scratch, cells, the
    level set, the Poisson matrix (its topology and triplet map) and the solve vectors."""

    def __init__(self, g: MacGrid, geometry, device) -> None:
        d = device
        self.g = g
        self.mac = _mac_struct(g)
        self.shape = (g.nx, g.ny, g.nz)
        nc = g.n_cells

        def faces(dtype=wp.float32):
            return [wp.zeros(g.face_shape(a), dtype=dtype, device=d) for a in range(3)]

        self.faces = faces()
        self.old = faces()
        self.mass = faces()
        self.scratch = faces()
        self.known = faces(wp.int32)
        self.known_scratch = faces(wp.int32)
        solid = np.zeros(self.shape, dtype=np.int8)
        mark_solids(g, geometry.boxes, geometry.spheres, solid)
        self.solid = wp.array(solid.astype(np.int32), dtype=wp.int32, device=d)
        self.cells = wp.zeros(self.shape, dtype=wp.int32, device=d)
        self.rho = wp.zeros(self.shape, dtype=wp.float32, device=d)
        self.phi = wp.zeros(self.shape, dtype=wp.float32, device=d)
        # the solve's vectors are flat (CG's); the kernels see them as (nx, ny, nz) views
        self.b = wp.zeros(nc, dtype=wp.float32, device=d)
        self.q = wp.zeros(nc, dtype=wp.float32, device=d)
        self.s = wp.zeros(nc, dtype=wp.float32, device=d)
        self.r = wp.zeros(nc, dtype=wp.float32, device=d)
        self.b3 = self.b.reshape(self.shape)
        self.q3 = self.q.reshape(self.shape)
        self.s3 = self.s.reshape(self.shape)
        self.r3 = self.r.reshape(self.shape)
        rows = wp.zeros(7 * nc, dtype=wp.int32, device=d)
        cols = wp.zeros(7 * nc, dtype=wp.int32, device=d)
        wp.launch(poisson_topology, dim=self.shape, inputs=[self.mac, rows, cols], device=d)
        self.values = wp.zeros(7 * nc, dtype=wp.float32, device=d)
        self.matrix = wsp.bsr_zeros(nc, nc, block_type=wp.float32, device=d)
        self.map = wsp.bsr_set_from_triplets(
            self.matrix, rows, cols, self.values, prune_numerical_zeros=False, build_mapping=True
        )
        self.red = wp.zeros(1, dtype=wp.float32, device=d)
        self.has_obstacles = bool(len(geometry.boxes) or len(geometry.spheres))
        self.boxes = wp.array(
            np.asarray(geometry.boxes, dtype=np.float32).reshape(-1, 6), dtype=wp.float32, device=d
        )
        self.spheres = wp.array(
            np.asarray(geometry.spheres, dtype=np.float32).reshape(-1, 4), dtype=wp.vec4, device=d
        )
        lo = np.array([g.lo_x, g.lo_y, g.lo_z])
        hi = lo + np.array([g.nx, g.ny, g.nz]) * np.array([g.hx, g.hy, g.hz])
        self.domain = (wp.vec3(*lo.astype(np.float32)), wp.vec3(*hi.astype(np.float32)))


class Stages:
    """The FLIP/APIC substep over a :class:`~hybridfluid.backends.warp_backend.WarpBackend`'s
    buffers: the particles of the current buffers are sorted by MAC cell into the other
    set (with their APIC matrices), moved by the stages below on the device, and that set
    becomes current. Each stage is a method over the grid's device arrays (the tests call
    them one by one); :meth:`substep` runs them in :class:`~.step.Pipeline`'s order.
    ``times``: wall seconds by stage (the device synchronised at each stage's end only
    while ``timing`` is set)."""

    def __init__(self, backend, geometry) -> None:
        self.backend = backend
        self.geometry = geometry
        self.device = backend.device
        n = backend.n
        d = self.device
        self.arrays: _GridArrays | None = None
        self._aff = [wp.zeros(n, dtype=wp.mat33, device=d) for _ in range(2)]
        self._keys = wp.zeros(2 * n, dtype=wp.int32, device=d)
        self._vals = wp.zeros(2 * n, dtype=wp.int32, device=d)
        self._row_of = wp.zeros(n, dtype=wp.int32, device=d)
        self._ids = None
        self.times: dict[str, float] = {}
        self.timing = False
        # CG's host-side convergence test every iteration on the CPU (free there), every
        # 10 on CUDA (each test is a read back)
        self.check_every = 10 if d.is_cuda else 1

    @property
    def ids(self) -> np.ndarray:
        """The particle ids of the last substep's rows (host, int64)."""
        if self._ids is None:
            return np.zeros(0, dtype=np.int64)
        return self._ids.numpy().astype(np.int64)

    def _launch(self, kernel, dim, inputs) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def _lap(self, stage: str, since: float) -> float:
        if self.timing:
            wp.synchronize_device(self.device)
        now = perf_counter()
        self.times[stage] = self.times.get(stage, 0.0) + (now - since)
        return now

    def ensure_grid(self, g: MacGrid) -> _GridArrays:
        """The device arrays of grid ``g`` (built when the grid changed)."""
        if self.arrays is None or self.arrays.g != g:
            self.arrays = _GridArrays(g, self.geometry, self.device)
        return self.arrays

    # --- the stages ----------------------------------------------------------------------------

    def sort(self, src, dst, src_aff, dst_aff, apic: bool) -> None:
        """The rows of ``src`` (and their matrices ``src_aff``) into ``dst`` by MAC cell, a
        stable radix sort of keys written at the particles' ids: each cell in particle-id
        order (:func:`mac_keys`; the Numba backend's counting sort keeps each cell in row
        order instead: the same slots when the rows are in id order, at a call's first
        substep)."""
        a = self.arrays
        n = self.backend.n
        self._launch(mac_keys, n, [src.pos, src.ids, a.mac, self._keys, self._vals, self._row_of])
        bits = max(1, (a.g.n_cells - 1).bit_length())
        wp.utils.radix_sort_pairs(self._keys, self._vals, n, end_bit=bits)
        self._launch(
            gather_particles,
            n,
            [
                self._vals,
                self._row_of,
                src.pos,
                src.vel,
                src.ids,
                src_aff,
                int(apic),
                dst.pos,
                dst.vel,
                dst.ids,
                dst_aff,
            ],
        )

    def particle_to_grid(self, pos, vel, aff, mass: float, dt: float, gravity, keep_old: bool):
        """APIC's scatter of momenta and masses to the faces, the velocity (momentum over
        mass; kept in ``old`` when ``keep_old``, for FLIP's change), then gravity."""
        a = self.arrays
        for arr in (*a.faces, *a.mass):
            arr.zero_()
        self._launch(
            particle_to_grid, self.backend.n, [pos, vel, aff, float(mass), a.mac, *a.faces, *a.mass]
        )
        for axis in range(3):
            u = a.faces[axis]
            self._launch(
                face_velocity,
                u.shape,
                [u, a.mass[axis], float(dt * float(gravity[axis])), int(keep_old), a.old[axis]],
            )

    def mark_cells(self, pos) -> None:
        """SOLID in the obstacles' cells, FLUID where a particle lies, else AIR."""
        a = self.arrays
        self._launch(reset_cells, a.shape, [a.solid, a.cells])
        self._launch(mark_fluid, self.backend.n, [pos, a.mac, a.cells])

    def density(self, pos, mass: float) -> None:
        """The particles' density at the cell centres into ``rho`` (kg/m^3)."""
        a = self.arrays
        g = a.g
        a.rho.zero_()
        self._launch(
            cell_density, self.backend.n, [pos, float(mass / (g.hx * g.hy * g.hz)), a.mac, a.rho]
        )

    def level_set(self, pos, mass: float, rho0: float) -> None:
        """phi = 1/2 - rho / rho0 from the particles' density on the grid."""
        a = self.arrays
        self.density(pos, mass)
        self._launch(level_set, a.shape, [a.rho, float(1.0 / rho0), a.phi])

    def _max_abs(self, r3) -> float:
        a = self.arrays
        a.red.zero_()
        self._launch(fluid_max_abs, a.shape, [r3, a.cells, a.red])
        return float(a.red.numpy()[0])

    def solve(self, ghost: bool, b, x, tol: float, max_iter: int) -> SolveReport:
        """(A + ghost fluid's diagonal if ``ghost``) x = b on the fluid cells of ``cells``
        (identity elsewhere) by Jacobi-preconditioned CG, to a largest true residual of
        ``tol`` on the fluid cells, at most ``max_iter`` iterations (the module docstring)."""
        a = self.arrays
        self._launch(poisson_values, a.shape, [a.cells, a.phi, a.mac, int(ghost), a.values])
        wsp.bsr_set_from_mapped_values(a.matrix, a.map, a.values)
        x.zero_()
        b3 = b.reshape(a.shape)
        res = self._max_abs(b3)
        if res <= tol:
            return SolveReport(0, res, True)
        jacobi = wl.preconditioner(a.matrix, "diag")
        done = 0
        while done < max_iter:
            # tol=0: Warp's relative tolerance (on by default) off; the L2 norm's bound
            it, _, _ = wl.cg(
                a.matrix,
                b,
                x,
                tol=0.0,
                atol=float(tol),
                maxiter=max_iter - done,
                M=jacobi,
                check_every=self.check_every,
            )
            done += int(it)
            wp.copy(a.r, b)
            wsp.bsr_mv(a.matrix, x, a.r, alpha=-1.0, beta=1.0)
            res = self._max_abs(a.r3)
            # the recursive residual may have drifted below the true one: go on from x
            if res <= tol or int(it) == 0:
                break
        return SolveReport(int(done), float(res), bool(res <= tol))

    def project(self, tol: float, max_iter: int) -> SolveReport:
        """Make the faces divergence-free on the fluid cells (no flow through walls and
        solids, the ghost-fluid free surface from ``phi``): q into ``q``, u -= grad q."""
        a = self.arrays
        for axis, u in enumerate(a.faces):
            self._launch(no_flow_faces, u.shape, [u, a.cells, axis, a.mac])
        self._launch(divergence_rhs, a.shape, [*a.faces, a.cells, a.mac, a.b3])
        report = self.solve(True, a.b, a.q, tol, max_iter)
        for axis, u in enumerate(a.faces):
            self._launch(subtract_gradient, u.shape, [u, a.cells, a.q3, a.phi, axis, a.mac, 1])
        return report

    def _extend(self, which: list, axis: int, layers: int, solid_faces: bool) -> None:
        """``which[axis]`` extrapolated ``layers`` Jacobi sweeps from the faces the fluid
        touches, the obstacles' surface faces stopped (``solid_faces``), the ghost nodes
        filled; the result stays in ``which[axis]`` (swapped with the scratch array)."""
        a = self.arrays
        u = which[axis]
        shape = u.shape
        known, k_scratch, scratch = a.known[axis], a.known_scratch[axis], a.scratch[axis]
        self._launch(known_faces, shape, [a.cells, axis, a.mac, known])
        for _ in range(layers):
            self._launch(extrapolation_sweep, shape, [u, known, scratch, k_scratch])
            u, scratch = scratch, u
            known, k_scratch = k_scratch, known
        which[axis], a.scratch[axis] = u, scratch
        a.known[axis], a.known_scratch[axis] = known, k_scratch
        if solid_faces:
            self._launch(zero_solid_faces, shape, [u, a.cells, axis, a.mac])
        self._launch(fill_ghosts, shape, [u, axis, a.mac])
        self._launch(zero_walls, shape, [u, axis, a.mac])

    def extrapolate(self, layers: int, apic: bool) -> None:
        """The velocity (and FLIP's old velocity) into air, ``layers`` face layers."""
        a = self.arrays
        for axis in range(3):
            if not apic:
                self._extend(a.old, axis, layers, a.has_obstacles)
            self._extend(a.faces, axis, layers, a.has_obstacles)

    def grid_to_particle(self, pos, vel, aff, apic: bool, blend: float) -> None:
        """APIC's velocity and matrix at each particle (``vel`` and ``aff`` overwritten), or
        FLIP's blend (``vel`` read as the particle's own velocity, ``aff`` zeroed)."""
        a = self.arrays
        if apic:
            self._launch(grid_to_particle_apic, self.backend.n, [pos, a.mac, *a.faces, vel, aff])
        else:
            self._launch(
                grid_to_particle_flip,
                self.backend.n,
                [pos, a.mac, *a.faces, *a.old, float(blend), vel, aff],
            )

    def advect(self, pos, dt: float) -> None:
        """RK2 through the face velocity, clamped into the box."""
        a = self.arrays
        self._launch(advect, self.backend.n, [pos, a.mac, *a.faces, float(dt)])

    def correct_volume(self, pos, mass: float, rho0: float, max_iter: int) -> SolveReport:
        """:func:`.volume.correct_volume` (pull back on, the move capped at MAX_MOVE of the
        smallest cell side): the cells re-marked, their density into ``rho``, the solve of
        A s = rho / rho0 - 1, each particle moved by -grad s."""
        a = self.arrays
        g = a.g
        self.mark_cells(pos)
        self.density(pos, mass)
        self._launch(density_excess, a.shape, [a.rho, float(1.0 / rho0), a.cells, 1, a.mac, a.b3])
        report = self.solve(False, a.b, a.s, VOLUME_TOLERANCE, max_iter)
        if report.iterations == 0:
            return report
        d = a.old  # the displacement faces (FLIP's old velocity is no longer needed)
        for axis in range(3):
            self._launch(displacement_faces, d[axis].shape, [a.cells, a.s3, axis, a.mac, d[axis]])
            self._extend(d, axis, DISPLACEMENT_LAYERS, False)
        limit = MAX_MOVE * min(g.hx, g.hy, g.hz)
        self._launch(move_particles, self.backend.n, [pos, a.mac, *d, float(limit)])
        return report

    def push_out(self, pos) -> None:
        """Particles inside an obstacle put back just outside it."""
        a = self.arrays
        if not a.has_obstacles:
            return
        g = a.g
        margin = PUSH_MARGIN * min(g.hx, g.hy, g.hz)
        self._launch(push_out, self.backend.n, [pos, a.boxes, a.spheres, float(margin), *a.domain])

    def outputs(self, pos, rho0: float, dt: float, have_density: bool, mass: float) -> None:
        """The backend's ``rho`` (the density on the grid: the one the volume correction
        saw when ``have_density``, else at ``pos``) and ``p`` (rho0 q / dt, continued
        linearly to the walls) at the particles."""
        a = self.arrays
        b = self.backend
        if not have_density:
            self.density(pos, mass)
        self._launch(to_particles, b.n, [a.rho, a.mac, pos, 0.0, 1.0, b.rho])
        self._launch(to_particles, b.n, [a.q3, a.mac, pos, 0.5, float(rho0 / dt), b.p])

    # --- one substep ---------------------------------------------------------------------------

    def _affine_source(self, affine):
        """The device array holding ``affine`` (the solver's host array uploaded, or the
        last substep's device matrices as they are)."""
        if isinstance(affine, DeviceAffine) and any(affine.array is m for m in self._aff):
            return affine.array
        host = np.asarray(affine, dtype=np.float64)
        if host.shape != (3, 3, self.backend.n):
            raise ValueError(f"affine has shape {host.shape}, not (3, 3, {self.backend.n})")
        dev = self._aff[0]
        dev.assign(np.ascontiguousarray(host.transpose(2, 0, 1), dtype=np.float32))
        return dev

    def substep(self, params, g: MacGrid, dt: float, affine, spacing: float) -> WarpStepOut:
        """Advance the current particles by ``dt`` on grid ``g`` (``affine``: their APIC
        matrices in the current buffers' order, host (3, 3, N) or the last substep's
        :class:`DeviceAffine`); fills the backend's ``p`` and ``rho`` in the new order."""
        b = self.backend
        a = self.ensure_grid(g)
        t = perf_counter()
        src, dst = b.sort_source()
        src_aff = self._affine_source(affine)
        dst_aff = self._aff[1] if src_aff is self._aff[0] else self._aff[0]
        apic = params.flip_transfer == "apic"
        self.sort(src, dst, src_aff, dst_aff, apic)
        t = self._lap("sort", t)
        rho0 = float(params.rest_density)
        mass = rho0 * spacing**3
        self.particle_to_grid(dst.pos, dst.vel, dst_aff, mass, dt, params.gravity, not apic)
        t = self._lap("particle to grid", t)
        self.mark_cells(dst.pos)
        self.level_set(dst.pos, mass, rho0)
        t = self._lap("cells and surface", t)
        report = self.project(params.flip_tolerance, params.flip_max_iterations)
        t = self._lap("pressure projection", t)
        self.extrapolate(extrapolation_layers(params.flip_cfl), apic)
        t = self._lap("extrapolation", t)
        self.grid_to_particle(dst.pos, dst.vel, dst_aff, apic, params.flip_blend)
        t = self._lap("grid to particle", t)
        self.advect(dst.pos, dt)
        t = self._lap("advection", t)
        volume = None
        if params.flip_volume_correction:
            volume = self.correct_volume(dst.pos, mass, rho0, params.flip_max_iterations)
        t = self._lap("volume correction", t)
        self.push_out(dst.pos)
        t = self._lap("obstacles", t)
        self.outputs(dst.pos, rho0, dt, volume is not None, mass)
        self._lap("outputs", t)
        b.set_current(dst)
        self._ids = dst.ids
        return WarpStepOut(dst.vel, DeviceAffine(dst_aff), a.q3, a.cells, report, volume)
