"""The staggered MAC grid of the FLIP/APIC solver: cells over the box, and one grid of
face nodes per velocity component.

Cells: ``n[a]`` per axis of size ``h[a]`` (the box's length over the count, so the walls lie
on faces; a cell is within a few per cent of the requested size in a box whose sides are
several cells long). Component ``a`` lives on the faces normal to axis ``a``: ``n[a] + 1``
nodes along ``a`` (at ``lo[a] + i h[a]``), ``n[b]`` along the others (at cell centres,
``lo[b] + (j + 1/2) h[b]``). Every face grid is stored with :data:`PAD` ghost nodes each
side on every axis, so that the 3 x 3 x 3 quadratic B-spline stencil of any particle inside
the box lies in the array (boundary conditions set the ghost values).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["PAD", "MacGrid", "mac_grid"]

PAD = 2
"""Ghost face nodes each side: a particle at s = 0 (on a wall face) reaches node -1, one
half a cell inside a wall's cell centre reaches -2 on the other axes."""


class MacGrid(NamedTuple):
    """Cells ``nx, ny, nz`` of size ``hx, hy, hz`` from the corner ``lo_x, lo_y, lo_z``
    (floats and ints, so the Numba kernels take it as it is)."""

    lo_x: float
    lo_y: float
    lo_z: float
    hx: float
    hy: float
    hz: float
    nx: int
    ny: int
    nz: int

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny * self.nz

    def face_shape(self, axis: int) -> tuple[int, int, int]:
        """The stored shape (x, y, z, ghost nodes included) of component ``axis``."""
        n = [self.nx, self.ny, self.nz]
        n[axis] += 1
        return tuple(c + 2 * PAD for c in n)

    def face_position(self, axis: int, i: int, j: int, k: int) -> np.ndarray:
        """The position of stored node (i, j, k) of component ``axis``, m."""
        idx = np.array([i, j, k], dtype=np.float64) - PAD
        off = np.full(3, 0.5)
        off[axis] = 0.0
        lo = np.array([self.lo_x, self.lo_y, self.lo_z])
        h = np.array([self.hx, self.hy, self.hz])
        return lo + (idx + off) * h


def mac_grid(lo, hi, cell: float) -> MacGrid:
    """The MAC grid over the box ``lo``..``hi`` with cells of about ``cell`` m (at least one
    per axis; ``ValueError`` for a cell that is not a length > 0 or a box not larger than
    zero)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    size = hi - lo
    if not (math.isfinite(cell) and cell > 0):
        raise ValueError(f"cell size {cell!r} must be a length > 0 (m)")
    if not np.all(size > 0):
        raise ValueError(f"the box {lo.tolist()} .. {hi.tolist()} must have a positive size")
    n = np.maximum(1, np.round(size / cell)).astype(np.int64)
    h = size / n
    return MacGrid(*map(float, lo), *map(float, h), *map(int, n))
