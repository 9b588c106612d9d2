"""The FLIP/APIC solver's liquid level set (issue 14, in progress): a signed distance phi at
the cell centres, negative in the liquid, from which the ghost-fluid free surface
(:func:`~.projection.ghost_fluid_diagonal`) places the surface between cells.

phi is the signed distance to the union of the particles' spheres (Bridson 2015, "Fluid
Simulation for Computer Graphics", 7.4; Enright, Nguyen, Gibou & Fedkiw 2003 use the level
set the same way): phi(x) = min over particles p of |x - x_p| - r. The radius is the
caller's: about the particle spacing s. On a lattice of spacing s (8 particles a cell) and
radius s, the zero lies 0.2 to 0.5 s beyond a flat fill height (half a spacing beyond the
last layer: 0.21 s over the cell centres, 0.5 s over a particle) and a cell centre inside
at -0.13 s (it is sqrt(3)/2 s from its nearest particles); a radius below sqrt(3)/2 s would
open holes between the particles, a larger one pushes the surface out. Zhu & Bridson's
(2005) averaged-particle level set is smoother but not built: the ghost fluid reads phi
only at the cells next to the surface.

Every particle visits the cells whose centres lie within ``radius + cap`` of it, cap =
:data:`PHI_CAP_CELLS` x the largest cell side: O(N x stencil), not O(N x cells). Cells no
particle reaches get cap, so phi = min(the exact value, cap) everywhere, exactly: a cell
holding a particle has phi < 0.87 h and phi is 1-Lipschitz, so it and its six neighbours
(all the ghost fluid reads) lie below cap and are exact. The loop is serial and each update
a ``min``: the result is the same bits for any order of the particles and any thread count.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .mac import MacGrid

__all__ = ["PHI_CAP_CELLS", "liquid_phi"]

PHI_CAP_CELLS = 2.0
"""phi is exact below this many (largest) cell sides and equal to it above."""


@njit(cache=True, nogil=True, inline="always")
def _range(x, reach, lo, h, n):
    """The cell indices whose centres lie within ``reach`` of ``x`` along one axis (one
    more each side, against rounding), clipped to the grid."""
    a = int(np.floor((x - reach - lo) / h - 0.5))
    b = int(np.ceil((x + reach - lo) / h - 0.5))
    return max(a, 0), min(b, n - 1)


@njit(cache=True, nogil=True)
def liquid_phi(pos, g: MacGrid, radius, phi):
    """``phi`` (nx, ny, nz): min(the signed distance at each cell centre to the union of
    spheres of ``radius`` (m) about the particles ``pos`` (3, N), cap), m; negative in the
    liquid. cap = :data:`PHI_CAP_CELLS` x max(hx, hy, hz) (see the module docstring).

    The particle loop keeps each cell's smallest squared distance and the square root is
    taken once a cell at the end: sqrt and the subtraction of the radius are monotone and
    correctly rounded, so this is the min over the particles of |x - x_p| - r, bit for
    bit, without a square root per particle and cell."""
    cap = PHI_CAP_CELLS * max(g.hx, max(g.hy, g.hz))
    reach = radius + cap
    far = reach * reach
    phi[:] = far
    for p in range(pos.shape[1]):
        x, y, z = pos[0, p], pos[1, p], pos[2, p]
        i0, i1 = _range(x, reach, g.lo_x, g.hx, g.nx)
        j0, j1 = _range(y, reach, g.lo_y, g.hy, g.ny)
        k0, k1 = _range(z, reach, g.lo_z, g.hz, g.nz)
        for i in range(i0, i1 + 1):
            dx = g.lo_x + (i + 0.5) * g.hx - x
            dx2 = dx * dx
            for j in range(j0, j1 + 1):
                dy = g.lo_y + (j + 0.5) * g.hy - y
                dxy2 = dx2 + dy * dy
                for k in range(k0, k1 + 1):
                    dz = g.lo_z + (k + 0.5) * g.hz - z
                    d2 = dxy2 + dz * dz
                    if d2 < phi[i, j, k]:
                        phi[i, j, k] = d2
    for i in range(g.nx):
        for j in range(g.ny):
            for k in range(g.nz):
                d2 = phi[i, j, k]
                phi[i, j, k] = cap if d2 >= far else min(np.sqrt(d2) - radius, cap)
