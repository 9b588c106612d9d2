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
from typing import NamedTuple

import numpy as np

from .kernels import lattice_kernel_sum, poly6_coefficient, w_poly6

__all__ = ["WALL_TABLE_SIZE", "WallTables", "wall_record", "wall_tables"]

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


class WallTables(NamedTuple):
    """The box walls as fluid, as the kernels take them: the box (``lo``, ``hi``, (3,) m),
    1/h, and the tables F, G of :func:`wall_tables`."""

    lo: np.ndarray
    hi: np.ndarray
    inv_h: float
    F: np.ndarray
    G: np.ndarray


def wall_record(lo: np.ndarray, hi: np.ndarray, h: float, spacing: float) -> WallTables:
    """The :class:`WallTables` of a box for particles of ``spacing`` and smoothing length h
    (the tables for spacing / h rounded to 6 digits, cached)."""
    F, G = wall_tables(round(spacing / h, 6))
    return WallTables(lo, hi, 1.0 / h, F, G)
