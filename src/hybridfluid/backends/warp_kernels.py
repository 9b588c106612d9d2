"""The Warp backend's shared kernels: binning, the walls as fluid, the equations of state,
the reductions, the pointer; and :func:`struct_of`, the Warp struct of a method's constant
record. The formulas of :mod:`.numba_kernels` and :mod:`.numba_walls`, one thread per
particle; each method's own kernels are in its folder (``solver/<method>/warp.py``).

The same arithmetic as the Numba kernels, in the same precision: float32 for the neighbour
sums, float64 where the Numba loops compute in float64 (the grid's cell index, the Tait
equation of state, the walls' lookup tables, the pointer's ray). Only the order of each
particle's sum over its neighbours differs (the 9 ranges of 3 cells here, sliding windows
there), so the two backends agree to float32 rounding, not bit for bit.

Neighbour loops: the particles are sorted by cell every substep (see
:mod:`.warp_backend`), so the 3 x-adjacent cells of a row are one contiguous slot range
``start[c - 1] : start[c + 2]`` and a particle scans 9 ranges. A candidate outside the
support (85 % of the 27 cells' volume) is skipped before its other fields are loaded: it
contributes exactly zero in the Numba loops, so the sums are the same.

Reductions over particles (top speed, top acceleration, the blow-up count) run as tiles:
each block of ``BLOCK_DIM`` threads reduces its values cooperatively and issues one atomic,
so a million particles do not contend for one address. On Warp's CPU device a block is one
thread (``block_dim`` resolves to 1 there unless ``wp.config.enable_cpu_blocks``).
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

BLOCK_DIM = 256
"""Threads per block of the tiled reductions on CUDA."""

vec6d = wp.types.vector(length=6, dtype=wp.float64)


def struct_of(record: type, module: str):
    """The Warp struct of a constant record (a NamedTuple of floats, such as
    :class:`hybridfluid.solver.wcsph.consts.ForceConsts`): the same fields, float32, so that
    the record is declared once and both backends read it (:func:`fill`). Call it at the
    top level of ``module`` (``__name__``), the module whose kernels take it: Warp builds the
    struct with that module's kernels."""
    fields = {field: wp.float32 for field in record._fields}
    doc = f"{record.__module__}.{record.__name__} on the device (float32)."
    cls = type(record.__name__, (), {"__annotations__": fields, "__doc__": doc})
    cls.__module__ = module
    cls.__qualname__ = record.__name__
    return wp.struct(cls)


def fill(struct, record):
    """A ``struct`` (a class from :func:`struct_of`) holding ``record``'s values."""
    s = struct()
    for field, value in zip(record._fields, record, strict=True):
        setattr(s, field, value)
    return s


@wp.struct
class Grid:
    """The padded cell grid of :func:`hybridfluid.grid.make_grid`."""

    lo: wp.vec3d
    inv_cell: wp.float64
    nx: wp.int32
    ny: wp.int32
    nz: wp.int32


@wp.struct
class Walls:
    """The box walls as fluid (:mod:`.numba_walls`): the box, 1/h and the F, G tables."""

    lo: wp.vec3d
    hi: wp.vec3d
    inv_h: wp.float64
    F: wp.array(dtype=wp.float64)
    G: wp.array(dtype=wp.float64)


# --- binning ---------------------------------------------------------------------------------


@wp.func
def cell_index(x: wp.vec3, g: Grid) -> wp.int32:
    """Padded cell index of a point (:func:`hybridfluid.grid.cell_index`, in float64 as
    there); points outside the box land in the edge cells. The scaled coordinate is clamped
    before the integer conversion, so a runaway or NaN position cannot overflow it."""
    ux = wp.clamp((wp.float64(x[0]) - g.lo[0]) * g.inv_cell, wp.float64(-1.0), wp.float64(g.nx))
    uy = wp.clamp((wp.float64(x[1]) - g.lo[1]) * g.inv_cell, wp.float64(-1.0), wp.float64(g.ny))
    uz = wp.clamp((wp.float64(x[2]) - g.lo[2]) * g.inv_cell, wp.float64(-1.0), wp.float64(g.nz))
    ix = wp.clamp(wp.int32(ux) + 1, 1, g.nx - 2)
    iy = wp.clamp(wp.int32(uy) + 1, 1, g.ny - 2)
    iz = wp.clamp(wp.int32(uz) + 1, 1, g.nz - 2)
    return (iz * g.ny + iy) * g.nx + ix


@wp.kernel
def load_state(
    pos_s: wp.array2d(dtype=wp.float32),
    vel_s: wp.array2d(dtype=wp.float32),
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    ids: wp.array(dtype=wp.int32),
):
    """The device state (component-major, particle order) into a work buffer set."""
    k = wp.tid()
    pos[k] = wp.vec3(pos_s[0, k], pos_s[1, k], pos_s[2, k])
    vel[k] = wp.vec3(vel_s[0, k], vel_s[1, k], vel_s[2, k])
    ids[k] = k


@wp.kernel
def cell_keys(
    pos: wp.array(dtype=wp.vec3),
    ids: wp.array(dtype=wp.int32),
    g: Grid,
    keys: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
):
    """Row k holds particle ids[k]: its cell key goes to position ids[k], so that the stable
    sort that follows orders each cell by particle id whatever order the rows are in (as
    :func:`hybridfluid.grid.counting_sort`: the same slots as the Numba backend)."""
    k = wp.tid()
    i = ids[k]
    keys[i] = cell_index(pos[k], g)
    vals[i] = i
    row_of[i] = k


@wp.kernel
def cell_starts(keys: wp.array(dtype=wp.int32), n: wp.int32, start: wp.array(dtype=wp.int32)):
    """start[c] = the number of particles in cells below c (binary search of the sorted
    keys): the particles of cell c are slots start[c] : start[c + 1]."""
    c = wp.tid()
    lo = wp.int32(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < c:
            lo = mid + 1
        else:
            hi = mid
    start[c] = lo


@wp.kernel
def gather(
    keys: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
    src_pos: wp.array(dtype=wp.vec3),
    src_vel: wp.array(dtype=wp.vec3),
    dst_pos: wp.array(dtype=wp.vec3),
    dst_vel: wp.array(dtype=wp.vec3),
    dst_ids: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
):
    """dst[s] = src[row of the particle in slot s]; also the slot's particle id and cell."""
    s = wp.tid()
    i = vals[s]
    k = row_of[i]
    dst_pos[s] = src_pos[k]
    dst_vel[s] = src_vel[k]
    dst_ids[s] = i
    cell[s] = keys[s]


@wp.kernel
def scatter_back(
    ids: wp.array(dtype=wp.int32),
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    rho: wp.array(dtype=wp.float32),
    p: wp.array(dtype=wp.float32),
    pos_s: wp.array2d(dtype=wp.float32),
    vel_s: wp.array2d(dtype=wp.float32),
    rho_s: wp.array(dtype=wp.float32),
    p_s: wp.array(dtype=wp.float32),
):
    """out[ids[k]] = in[k]: the sorted arrays back to the device state, in particle order."""
    k = wp.tid()
    i = ids[k]
    x = pos[k]
    v = vel[k]
    for a in range(3):
        pos_s[a, i] = x[a]
        vel_s[a, i] = v[a]
    rho_s[i] = rho[k]
    p_s[i] = p[k]


# --- walls as fluid (numba_walls) ------------------------------------------------------------


@wp.func
def lookup(table: wp.array(dtype=wp.float64), q: wp.float64) -> wp.float64:
    """Linear interpolation of a table over q in [0, 1]; 0 past q = 1 (and for NaN)."""
    one = wp.float64(1.0)
    if not (q < one):
        return wp.float64(0.0)
    u = wp.max(q, wp.float64(0.0)) * wp.float64(table.shape[0] - 1)
    k = wp.int32(u)
    t = u - wp.float64(k)
    return table[k] * (one - t) + table[k + 1] * t


@wp.func
def wall_distances(x: wp.vec3, w: Walls) -> vec6d:
    """Distances to the six walls: lo_x, hi_x, lo_y, hi_y, lo_z, hi_z."""
    px = wp.float64(x[0])
    py = wp.float64(x[1])
    pz = wp.float64(x[2])
    return vec6d(px - w.lo[0], w.hi[0] - px, py - w.lo[1], w.hi[1] - py, pz - w.lo[2], w.hi[2] - pz)


@wp.func
def inside_fractions(d: vec6d, w: Walls) -> vec6d:
    """1 - F(d_w/h) for the six walls: the part of the kernel each wall leaves inside."""
    one = wp.float64(1.0)
    return vec6d(
        one - lookup(w.F, d[0] * w.inv_h),
        one - lookup(w.F, d[1] * w.inv_h),
        one - lookup(w.F, d[2] * w.inv_h),
        one - lookup(w.F, d[3] * w.inv_h),
        one - lookup(w.F, d[4] * w.inv_h),
        one - lookup(w.F, d[5] * w.inv_h),
    )


@wp.func
def wall_fraction_gradient(x: wp.vec3, w: Walls) -> wp.vec4d:
    """(w, dw/dx, dw/dy, dw/dz), w = rho_wall / rho0 = 1 - prod f_w
    (:func:`.numba_walls.wall_fraction_gradient`)."""
    d = wall_distances(x, w)
    f = inside_fractions(d, w)
    wf = wp.float64(1.0) - f[0] * f[1] * f[2] * f[3] * f[4] * f[5]
    gx = (
        -f[2]
        * f[3]
        * f[4]
        * f[5]
        * (lookup(w.G, d[0] * w.inv_h) * f[1] - lookup(w.G, d[1] * w.inv_h) * f[0])
    )
    gy = (
        -f[0]
        * f[1]
        * f[4]
        * f[5]
        * (lookup(w.G, d[2] * w.inv_h) * f[3] - lookup(w.G, d[3] * w.inv_h) * f[2])
    )
    gz = (
        -f[0]
        * f[1]
        * f[2]
        * f[3]
        * (lookup(w.G, d[4] * w.inv_h) * f[5] - lookup(w.G, d[5] * w.inv_h) * f[4])
    )
    return wp.vec4d(wf, gx * w.inv_h, gy * w.inv_h, gz * w.inv_h)


@wp.kernel
def wall_density(
    pos: wp.array(dtype=wp.vec3),
    w: Walls,
    rest_density: wp.float64,
    rho: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
):
    """rho_i += rho0 (1 - prod_walls (1 - F(d_w/h))); refreshes 1/rho_i
    (:func:`.numba_walls.wall_density`)."""
    i = wp.tid()
    f = inside_fractions(wall_distances(pos[i], w), w)
    add = wp.float64(1.0) - f[0] * f[1] * f[2] * f[3] * f[4] * f[5]
    if add > wp.float64(0.0):
        r = wp.float64(rho[i]) + rest_density * add
        rho[i] = wp.float32(r)
        inv_rho[i] = wp.float32(wp.float64(1.0) / r)


@wp.kernel
def wall_pressure(
    pos: wp.array(dtype=wp.vec3),
    w: Walls,
    rest_density: wp.float64,
    p: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
    acc: wp.array(dtype=wp.vec3),
):
    """a_i += -(p_i / rho_i^2) grad rho_wall (:func:`.numba_walls.wall_pressure_force`)."""
    i = wp.tid()
    ir = wp.float64(inv_rho[i])
    k = rest_density * wp.float64(p[i]) * ir * ir * w.inv_h
    if k != wp.float64(0.0):
        d = wall_distances(pos[i], w)
        f = inside_fractions(d, w)
        a = acc[i]
        for ax in range(3):
            others = wp.float64(1.0)
            for wi in range(6):
                if wi // 2 != ax:
                    others *= f[wi]
            lo_term = lookup(w.G, d[2 * ax] * w.inv_h) * f[2 * ax + 1]
            hi_term = lookup(w.G, d[2 * ax + 1] * w.inv_h) * f[2 * ax]
            a[ax] = wp.float32(wp.float64(a[ax]) + k * others * (lo_term - hi_term))
        acc[i] = a


# --- equations of state ------------------------------------------------------------------


@wp.kernel
def pressure_ideal(
    rho: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
    rest_density: wp.float32,
    k: wp.float32,
    clamp: wp.int32,
    p: wp.array(dtype=wp.float32),
    p_rho2: wp.array(dtype=wp.float32),
):
    """p = k (rho - rho0), optionally clamped at 0; also p / rho^2."""
    i = wp.tid()
    val = k * (rho[i] - rest_density)
    if clamp != 0:
        val = wp.max(val, 0.0)
    p[i] = val
    p_rho2[i] = val * inv_rho[i] * inv_rho[i]


@wp.kernel
def pressure_tait(
    rho: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
    rest_density: wp.float32,
    B: wp.float32,
    clamp: wp.int32,
    p: wp.array(dtype=wp.float32),
    p_rho2: wp.array(dtype=wp.float32),
):
    """p = B ((rho/rho0)^7 - 1) (Tait; Becker & Teschner 2007), in float64 as the Numba
    loop (float32 loses ~4e-5 of the value at 1 % compression); also p / rho^2."""
    i = wp.tid()
    one = wp.float64(1.0)
    r = wp.float64(rho[i]) * (one / wp.float64(rest_density))
    r2 = r * r
    r7 = r2 * r2 * r2 * r
    val = wp.float64(B) * (r7 - one)
    if clamp != 0:
        val = wp.max(val, wp.float64(0.0))
    ir = wp.float64(inv_rho[i])
    p[i] = wp.float32(val)
    p_rho2[i] = wp.float32(val * ir * ir)


@wp.kernel
def max_norm2(vec: wp.array(dtype=wp.vec3), n: wp.int32, out: wp.array(dtype=wp.float32)):
    """out[0] = max(out[0], max_i |vec_i|^2) (tiled)."""
    blk, lane = wp.tid()
    i = blk * wp.block_dim() + lane
    v2 = wp.float32(0.0)
    if i < n:
        v2 = wp.length_sq(vec[i])
    m = wp.tile_max(wp.tile(v2))
    if lane == 0:
        wp.atomic_max(out, 0, m[0])


@wp.kernel
def speed_check(
    vel: wp.array(dtype=wp.vec3),
    limit2: wp.float32,
    n: wp.int32,
    vmax2: wp.array(dtype=wp.float32),
    bad: wp.array(dtype=wp.int32),
):
    """The largest |v|^2 and the count of non-finite or too-fast particles (tiled)."""
    blk, lane = wp.tid()
    i = blk * wp.block_dim() + lane
    v2 = wp.float32(0.0)
    b = wp.int32(0)
    if i < n:
        v = vel[i]
        v2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        if not (v2 <= limit2):
            b = 1
    m = wp.tile_max(wp.tile(v2))
    s = wp.tile_sum(wp.tile(b))
    if lane == 0:
        wp.atomic_max(vmax2, 0, m[0])
        if s[0] > 0:
            wp.atomic_add(bad, 0, s[0])


# --- pointer forcing (on the device state, particle order) -----------------------------------


@wp.kernel
def pointer_hit(
    pos_s: wp.array2d(dtype=wp.float32),
    origin: wp.vec3d,
    direction: wp.vec3d,
    r2: wp.float64,
    best: wp.array(dtype=wp.float64),
):
    """best[0] = min(best[0], smallest ray parameter t >= 0 of a particle within sqrt(r2)
    of the ray), in float64 as :func:`.numba_kernels.pointer_hit`."""
    i = wp.tid()
    wx = wp.float64(pos_s[0, i]) - origin[0]
    wy = wp.float64(pos_s[1, i]) - origin[1]
    wz = wp.float64(pos_s[2, i]) - origin[2]
    t = wx * direction[0] + wy * direction[1] + wz * direction[2]
    d2 = wx * wx + wy * wy + wz * wz - t * t
    if t >= wp.float64(0.0) and d2 < r2:
        wp.atomic_min(best, 0, t)


@wp.kernel
def pointer_push(
    pos_s: wp.array2d(dtype=wp.float32),
    vel_s: wp.array2d(dtype=wp.float32),
    origin: wp.vec3d,
    direction: wp.vec3d,
    r2: wp.float64,
    t_lo: wp.float64,
    t_hi: wp.float64,
    velocity: wp.vec3,
    count: wp.array(dtype=wp.int32),
):
    """The forced velocity for every particle within sqrt(r2) of the ray at t in
    [t_lo, t_hi] (:func:`.numba_kernels.pointer_push`); counts them."""
    i = wp.tid()
    wx = wp.float64(pos_s[0, i]) - origin[0]
    wy = wp.float64(pos_s[1, i]) - origin[1]
    wz = wp.float64(pos_s[2, i]) - origin[2]
    t = wx * direction[0] + wy * direction[1] + wz * direction[2]
    d2 = wx * wx + wy * wy + wz * wz - t * t
    if t >= t_lo and t <= t_hi and d2 < r2:
        vel_s[0, i] = velocity[0]
        vel_s[1, i] = velocity[1]
        vel_s[2, i] = velocity[2]
        wp.atomic_add(count, 0, 1)
