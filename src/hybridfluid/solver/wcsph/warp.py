"""WCSPH's kernels on the Warp backend: the formulas of :mod:`.numba` (density summation,
the Müller 2003 forces, symplectic Euler with the wall penalty), one thread per particle,
over the constant records of :mod:`.consts` (as Warp structs, :func:`struct_of`); and
:class:`Stages`, the stages the solver calls over a
:class:`~hybridfluid.backends.warp_backend.WarpBackend`'s buffers.
"""

from __future__ import annotations

import warp as wp

from ...backends.warp_kernels import Grid, fill, struct_of, wall_density, wall_pressure
from .consts import DensityConsts, ForceConsts, WallConsts

__all__ = ["Stages"]

wp.set_module_options({"enable_backward": False})

DensityStruct = struct_of(DensityConsts, __name__)
ForceStruct = struct_of(ForceConsts, __name__)
WallStruct = struct_of(WallConsts, __name__)


@wp.kernel
def density_summation(
    pos: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    c: DensityStruct,
    rho: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
):
    """rho_i = sum_j m W_poly6(|x_i - x_j|, h), own term included (Müller et al. 2003);
    also 1/rho_i."""
    i = wp.tid()
    xi = pos[i]
    ci = cell[i]
    nxy = g.nx * g.ny
    acc = wp.float32(0.0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            row = ci + dz * nxy + dy * g.nx
            for j in range(start[row - 1], start[row + 2]):
                x_ij = xi - pos[j]
                s2 = wp.dot(x_ij, x_ij) * c.inv_h2
                if s2 < 1.0:
                    q = 1.0 - s2
                    acc += q * q * q
    r = c.m_poly6 * acc
    rho[i] = r
    inv_rho[i] = 1.0 / r


@wp.kernel
def forces(
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    inv_rho: wp.array(dtype=wp.float32),
    p_rho2: wp.array(dtype=wp.float32),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    c: ForceStruct,
    acc: wp.array(dtype=wp.vec3),
):
    """a_i = -sum_j m (p_i/rho_i^2 + p_j/rho_j^2) gradW_spiky_ij (Becker & Teschner 2007)
    + mu/rho_i sum_j m (v_j - v_i)/rho_j lapW_visc_ij + g (Müller et al. 2003); see
    :func:`.numba.forces`."""
    i = wp.tid()
    r_min2_m2 = c.r_min2 / c.inv_h2  # the r^2/h^2 offset in m^2, as the Numba loop has it
    xi = pos[i]
    vi = vel[i]
    pi = p_rho2[i]
    ci = cell[i]
    nxy = g.nx * g.ny
    fp = wp.vec3(0.0)
    fv = wp.vec3(0.0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            row = ci + dz * nxy + dy * g.nx
            for j in range(start[row - 1], start[row + 2]):
                x_ij = xi - pos[j]
                # r^2/h^2 + r_min2: the offset keeps the own term (x_ij = 0) finite
                s2 = (wp.dot(x_ij, x_ij) + r_min2_m2) * c.inv_h2
                if s2 < 1.0:
                    inv_s = 1.0 / wp.sqrt(s2)
                    q = wp.max(1.0 - s2 * inv_s, 0.0)  # 1 - r/h
                    fp += ((pi + p_rho2[j]) * q * q * inv_s) * x_ij
                    fv += (inv_rho[j] * q) * (vel[j] - vi)
    kv = c.mu_m_visc * inv_rho[i]
    acc[i] = c.m_spiky * fp + kv * fv + wp.vec3(c.gx, c.gy, c.gz)


@wp.func
def wall_axis(xa: float, va: float, lo: float, hi: float, w: WallStruct) -> float:
    """Penalty acceleration along one axis from its two walls (zero outside contact)."""
    a = wp.float32(0.0)
    pen_lo = w.reach - (xa - lo)
    if pen_lo > 0.0:
        a += w.stiffness * pen_lo - w.damping * wp.min(va, 0.0)
    pen_hi = w.reach - (hi - xa)
    if pen_hi > 0.0:
        a += -w.stiffness * pen_hi - w.damping * wp.max(va, 0.0)
    return a


@wp.kernel
def integrate(
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    acc: wp.array(dtype=wp.vec3),
    dt: wp.float32,
    w: WallStruct,
    limit2: wp.float32,
    n: wp.int32,
    vmax2: wp.array(dtype=wp.float32),
    bad: wp.array(dtype=wp.int32),
):
    """Symplectic Euler with the wall penalty: v += dt (a + a_wall); x += dt v; clamp into
    the box (a clamped particle loses the velocity component that carried it out). Reduces
    the largest |v|^2 into ``vmax2`` and counts the non-finite or too fast into ``bad``
    (tiled: launched by the backend's ``reduce``)."""
    blk, lane = wp.tid()
    i = blk * wp.block_dim() + lane
    v2 = wp.float32(0.0)
    b = wp.int32(0)
    # the box less the margin, rounded in float32 as the Numba loop rounds it
    clamp_lo = wp.vec3(w.lo_x + w.margin, w.lo_y + w.margin, w.lo_z + w.margin)
    clamp_hi = wp.vec3(w.hi_x - w.margin, w.hi_y - w.margin, w.hi_z - w.margin)
    if i < n:
        x = pos[i]
        v = vel[i]
        a = acc[i]
        v = wp.vec3(
            v[0] + dt * (a[0] + wall_axis(x[0], v[0], w.lo_x, w.hi_x, w)),
            v[1] + dt * (a[1] + wall_axis(x[1], v[1], w.lo_y, w.hi_y, w)),
            v[2] + dt * (a[2] + wall_axis(x[2], v[2], w.lo_z, w.hi_z, w)),
        )
        v2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
        x = x + dt * v
        for ax in range(3):
            if x[ax] < clamp_lo[ax]:
                x[ax] = clamp_lo[ax]
                if v[ax] < 0.0:
                    v[ax] = 0.0
            elif x[ax] > clamp_hi[ax]:
                x[ax] = clamp_hi[ax]
                if v[ax] > 0.0:
                    v[ax] = 0.0
        pos[i] = x
        vel[i] = v
        # written so that NaN counts as bad: every comparison with NaN is false
        if not (v2 <= limit2):
            b = 1
    m = wp.tile_max(wp.tile(v2))
    s = wp.tile_sum(wp.tile(b))
    if lane == 0:
        wp.atomic_max(vmax2, 0, m[0])
        if s[0] > 0:
            wp.atomic_add(bad, 0, s[0])


class Stages:
    """WCSPH's stages over a :class:`~hybridfluid.backends.warp_backend.WarpBackend`'s
    sorted buffers (the binning and the equation of state are the backend's own)."""

    def __init__(self, backend) -> None:
        self.b = backend

    def density(self, c: DensityConsts) -> None:
        """Density summation (and 1/rho) of the sorted particles."""
        b = self.b
        s = b.cached("density", c, lambda: fill(DensityStruct, c))
        b.launch(
            density_summation,
            b.n,
            [b.cur.pos, b.start, b.cell, b.grid_struct, s, b.rho, b.inv_rho],
        )

    def wall_density(self, lo, hi, h: float, rest_density: float, spacing: float) -> None:
        """Add the density of the regions beyond the walls (:mod:`hybridfluid.walls`)."""
        b = self.b
        w = b.walls(lo, hi, h, spacing)
        b.launch(wall_density, b.n, [b.cur.pos, w, float(rest_density), b.rho, b.inv_rho])

    def forces(self, c: ForceConsts) -> None:
        """Pressure, viscosity and gravity accelerations into ``acc``."""
        b = self.b
        s = b.cached("forces", c, lambda: fill(ForceStruct, c))
        cur = b.cur
        b.launch(
            forces,
            b.n,
            [cur.pos, cur.vel, b.inv_rho, b.p_rho2, b.start, b.cell, b.grid_struct, s, b.acc],
        )

    def wall_pressure(self, lo, hi, h: float, rest_density: float, spacing: float) -> None:
        """Add the walls' pressure force, mirrored from each particle's own pressure."""
        b = self.b
        w = b.walls(lo, hi, h, spacing)
        b.launch(wall_pressure, b.n, [b.cur.pos, w, float(rest_density), b.p, b.inv_rho, b.acc])

    def integrate(self, dt: float, w: WallConsts, limit: float) -> tuple[float, int]:
        """Advance by dt with the wall force; returns (largest |v|^2, count of particles
        non-finite or faster than ``limit``)."""
        b = self.b
        s = b.cached("penalty", w, lambda: fill(WallStruct, w))
        cur = b.cur
        return b.reduce_two(
            integrate,
            [cur.pos, cur.vel, b.acc, b.f(dt), s, b.f(limit * limit), b.n],
        )
