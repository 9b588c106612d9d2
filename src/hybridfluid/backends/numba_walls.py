"""The box walls seen as fluid: density and pressure contributions of the half-space beyond
each wall.

Without them, a particle near a wall misses the neighbours the wall cuts off: it reads low
density, gets no pressure (or, unclamped, a pull towards the wall), and the fluid sags
into the walls — a hydrostatic column never settles. Treating the region beyond a wall as
fluid at rest density whose pressure mirrors the particle's own (the usual mirror
assumption, here integrated over the half-space, as in semi-analytical wall boundaries):

    rho_wall(d) = rho0 F(d/h),  F(q) = int_{beyond the plane} W_poly6 dV   (0 <= F <= 1/2)
    a_wall(d)   = -(p_i / rho_i^2) grad rho_wall = rho0 p_i / rho_i^2 G(d/h) / h  n_inward,
    G(q) = -dF/dq,

d being the distance to the wall (for one wall; where walls meet, see :func:`wall_density`),
F and G summed over a lattice (see :func:`wall_tables`). The force is minus the gradient of
the wall's density contribution, weighted by p/rho^2 (the variational form): a particle
gains no energy by moving along the wall's pressure field and back. (A G built from the
spiky kernel, not the poly6 of the density, is not such a gradient; it was measured to pump
energy into a resting pool.) F and G are tabulated once per spacing (dimensionless functions
of q = d/h) and read with linear interpolation.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit, prange

from ..kernels import lattice_kernel_sum, poly6_coefficient, w_poly6

__all__ = [
    "WALL_TABLE_SIZE",
    "wall_fraction_gradient",
    "wall_tables",
    "wall_density",
    "wall_pressure_force",
]

WALL_TABLE_SIZE = 257


@functools.lru_cache(maxsize=16)
def wall_tables(spacing_over_h: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) sampled at q = d/h = 0, 1/(n-1), ..., 1 for particles of the given spacing.

    The region beyond a wall is summed as a lattice of the particles' own spacing (layers
    at s/2, 3s/2, ... beyond the wall), not integrated as a continuum: a wall-side particle
    of the initial lattice then reads exactly the density of an interior one. (The continuum
    integral read 2.7 % over rest density there, which the stiff Tait equation turns into a
    pressure of several rho g H, and the fluid jumped off the walls at the start.)
    """
    s = float(spacing_over_h)
    n = int(math.ceil(1.0 / s)) + 1
    lateral = np.arange(-n, n + 1) * s
    gi, gj = np.meshgrid(lateral, lateral, indexing="ij")
    rho2 = (gi * gi + gj * gj).ravel()
    layers = (np.arange(n + 1) + 0.5) * s
    q = np.linspace(0.0, 1.0, WALL_TABLE_SIZE)
    depth = q[:, None, None] + layers[None, :, None]  # distance from particle to each layer
    r = np.sqrt(depth * depth + rho2[None, None, :])
    w = w_poly6(r, 1.0)
    # d/dd W(r) = W'(r) depth / r with W_poly6' = -6 C r (1 - r^2)^2, h = 1
    dw = -6.0 * poly6_coefficient(1.0) * np.clip(1.0 - r * r, 0.0, None) ** 2 * depth
    norm = lattice_kernel_sum(s, 1.0)
    F = w.sum(axis=(1, 2)) / norm
    G = -dw.sum(axis=(1, 2)) / norm
    return F, G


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
def wall_density(pos, lo, hi, inv_h, rest_density, F, rho, inv_rho):
    """rho_i += rho0 (1 - prod_walls (1 - F(d_w/h))); refreshes 1/rho_i.

    One wall adds rho0 F exactly. Where walls meet, summing their F would count the region
    beyond both twice (a particle in a corner read 16 % over rest density); the product is
    exact for a separable kernel and at the corner itself, and close for poly6.
    """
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
def wall_pressure_force(pos, lo, hi, inv_h, rest_density, F, G, p, inv_rho, acc):
    """a_i = -(p_i / rho_i^2) grad rho_wall: along each axis,
    rho0 p_i / rho_i^2 (G(d_lo/h) prod_{w != lo} f_w - G(d_hi/h) prod_{w != hi} f_w) / h,
    f_w = 1 - F(d_w/h)."""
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
def wall_fraction_gradient(pos, i, lo, hi, inv_h, F, G):
    """(w, dw/dx, dw/dy, dw/dz) at particle i, w = rho_wall / rho0 = 1 - prod_walls f_w
    (:func:`wall_density`) and its gradient in 1/m, along each axis
    -prod_{w off the axis} f_w (G(d_lo/h) f_hi - G(d_hi/h) f_lo) / h
    (the gradient that :func:`wall_pressure_force` weights by p/rho^2). For the PBF density
    constraint: the walls' part of rho_i and of grad_i C_i."""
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
