"""The Numba backend's walls-as-fluid kernels: the density and the pressure force of the
region beyond each wall, read from the tables of :mod:`hybridfluid.walls` (where the model
is explained)."""

from __future__ import annotations

from numba import njit, prange

__all__ = ["wall_density", "wall_fraction_gradient", "wall_pressure_force"]


@njit(cache=True, nogil=True, inline="always")
def _lookup(table, q):
    """Linear interpolation of a table over q in [0, 1]; 0 past q = 1."""
    n = table.shape[0]
    if q >= 1.0:
        return table[n - 1] * 0.0
    u = max(q, 0.0) * (n - 1)
    k = int(u)
    t = u - k
    return table[k] * (1.0 - t) + table[k + 1] * t


@njit(cache=True, nogil=True, inline="always")
def _distances(pos, i, lo, hi):
    return (
        pos[0, i] - lo[0],
        hi[0] - pos[0, i],
        pos[1, i] - lo[1],
        hi[1] - pos[1, i],
        pos[2, i] - lo[2],
        hi[2] - pos[2, i],
    )


@njit(cache=True, nogil=True, inline="always")
def _inside_fractions(F, d, inv_h):
    """1 - F(d_w/h) for the six walls: the part of the kernel each wall leaves inside."""
    return (
        1.0 - _lookup(F, d[0] * inv_h),
        1.0 - _lookup(F, d[1] * inv_h),
        1.0 - _lookup(F, d[2] * inv_h),
        1.0 - _lookup(F, d[3] * inv_h),
        1.0 - _lookup(F, d[4] * inv_h),
        1.0 - _lookup(F, d[5] * inv_h),
    )


@njit(cache=True, nogil=True, parallel=True)
def wall_density(pos, walls, rest_density, rho, inv_rho):
    """rho_i += rho0 (1 - prod_walls (1 - F(d_w/h))); refreshes 1/rho_i.

    One wall adds rho0 F exactly. Where walls meet, summing their F would count the region
    beyond both twice (a particle in a corner read 16 % over rest density); the product is
    exact for a separable kernel and at the corner itself, and close for poly6. ``walls``:
    a :class:`~hybridfluid.walls.WallTables`.
    """
    lo, hi, inv_h, F = walls.lo, walls.hi, walls.inv_h, walls.F
    n = pos.shape[1]
    for i in prange(n):
        d = _distances(pos, i, lo, hi)
        f = _inside_fractions(F, d, inv_h)
        add = 1.0 - f[0] * f[1] * f[2] * f[3] * f[4] * f[5]
        if add > 0.0:
            r = rho[i] + rest_density * add
            rho[i] = r
            inv_rho[i] = 1.0 / r


@njit(cache=True, nogil=True, parallel=True)
def wall_pressure_force(pos, walls, rest_density, p, inv_rho, acc):
    """a_i = -(p_i / rho_i^2) grad rho_wall: along each axis,
    rho0 p_i / rho_i^2 (G(d_lo/h) prod_{w != lo} f_w - G(d_hi/h) prod_{w != hi} f_w) / h,
    f_w = 1 - F(d_w/h)."""
    lo, hi, inv_h, F, G = walls
    n = pos.shape[1]
    for i in prange(n):
        k = rest_density * p[i] * inv_rho[i] * inv_rho[i] * inv_h
        if k != 0.0:
            d = _distances(pos, i, lo, hi)
            f = _inside_fractions(F, d, inv_h)
            for a in range(3):
                others = 1.0
                for w in range(6):
                    if w // 2 != a:
                        others *= f[w]
                lo_term = _lookup(G, d[2 * a] * inv_h) * f[2 * a + 1]
                hi_term = _lookup(G, d[2 * a + 1] * inv_h) * f[2 * a]
                acc[a, i] += k * others * (lo_term - hi_term)


@njit(cache=True, nogil=True, inline="always")
def wall_fraction_gradient(pos, i, walls):
    """(w, dw/dx, dw/dy, dw/dz) at particle i, w = rho_wall / rho0 = 1 - prod_walls f_w
    (:func:`wall_density`) and its gradient in 1/m, along each axis
    -prod_{w off the axis} f_w (G(d_lo/h) f_hi - G(d_hi/h) f_lo) / h
    (the gradient that :func:`wall_pressure_force` weights by p/rho^2). For the PBF density
    constraint: the walls' part of rho_i and of grad_i C_i."""
    lo, hi, inv_h, F, G = walls
    d = _distances(pos, i, lo, hi)
    f = _inside_fractions(F, d, inv_h)
    w = 1.0 - f[0] * f[1] * f[2] * f[3] * f[4] * f[5]
    gx = (
        -f[2]
        * f[3]
        * f[4]
        * f[5]
        * (_lookup(G, d[0] * inv_h) * f[1] - _lookup(G, d[1] * inv_h) * f[0])
    )
    gy = (
        -f[0]
        * f[1]
        * f[4]
        * f[5]
        * (_lookup(G, d[2] * inv_h) * f[3] - _lookup(G, d[3] * inv_h) * f[2])
    )
    gz = (
        -f[0]
        * f[1]
        * f[2]
        * f[3]
        * (_lookup(G, d[4] * inv_h) * f[5] - _lookup(G, d[5] * inv_h) * f[4])
    )
    return w, gx * inv_h, gy * inv_h, gz * inv_h
