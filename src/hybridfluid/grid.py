"""Uniform cell grid for neighbour search, built by counting sort every step.

The box ``[lo, hi]`` is cut into cells of edge ``>= h``, so every neighbour of a particle lies
in its own cell or one of the 26 around it. The grid carries one empty cell of padding on each
side, so the 27-cell scan needs no bounds checks. Cells are numbered x-fastest: the three
x-adjacent cells of a row are consecutive, and after the particles are sorted by cell their
particles form ONE contiguous index range ``start[c - 1] : start[c + 2]``, scanned as a single
loop (9 ranges per particle instead of 27).

The brute-force twin that the grid is checked against lives in the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = ["GridSpec", "counting_sort", "make_grid", "neighbour_pairs"]

# Past this many cells the cell edge grows (still >= h, so results stay exact): a tiny h in a
# large box would otherwise allocate more cells than memory holds.
MAX_CELLS = 1 << 26


class GridSpec(NamedTuple):
    """Geometry of the padded grid. Interior cells have indices 1..n-2 along each axis."""

    lo_x: float
    lo_y: float
    lo_z: float
    inv_cell: float
    """1 / cell edge, 1/m."""
    nx: int
    ny: int
    nz: int

    @property
    def n_cells(self) -> int:
        """Number of cells, padding included."""
        return self.nx * self.ny * self.nz


def make_grid(lo: np.ndarray, hi: np.ndarray, h: float) -> GridSpec:
    """The grid for the box ``[lo, hi]`` and support radius ``h``: cell edge ``>= h``."""
    size = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    if not (h > 0.0) or not np.all(size > 0.0):
        raise ValueError(f"grid needs h > 0 and a box of positive size (h={h}, size={size})")
    cell = float(h)
    while True:
        counts = [max(1, int(math.floor(s / cell))) for s in size]
        # >= h (a box smaller than h is one cell), and the cells fill the box exactly
        edge = max(cell, *(s / c for s, c in zip(size, counts, strict=True)))
        dims = [c + 2 for c in counts]
        if dims[0] * dims[1] * dims[2] <= MAX_CELLS:
            break
        cell *= 1.25
    return GridSpec(float(lo[0]), float(lo[1]), float(lo[2]), 1.0 / edge, dims[0], dims[1], dims[2])


@njit(cache=True, nogil=True, inline="always")
def cell_index(x, y, z, g):
    """Padded cell index of a point; points outside the box land in the edge cells."""
    ix = min(max(int((x - g.lo_x) * g.inv_cell) + 1, 1), g.nx - 2)
    iy = min(max(int((y - g.lo_y) * g.inv_cell) + 1, 1), g.ny - 2)
    iz = min(max(int((z - g.lo_z) * g.inv_cell) + 1, 1), g.nz - 2)
    return (iz * g.ny + iy) * g.nx + ix


@njit(cache=True, nogil=True)
def counting_sort(pos, ids, g, start, perm, cell_sorted, cell_of, fill, by_id):
    """Sort particle indices by cell, and within a cell by particle id.

    ``ids[i]`` is the particle id (0..N-1) of row i of ``pos``. Writes ``perm`` (sorted slot
    -> row), ``cell_sorted`` (the cell of each slot) and ``start`` (uint32, length n_cells +
    1: particles of cell c are slots start[c]:start[c+1]). ``cell_of``, ``by_id`` (length N)
    and ``fill`` (length n_cells) are scratch.

    The order depends on the positions and ids only, not on the order the rows come in: a
    step sorted from the previous step's order and one sorted from the user's state give the
    same slots, so the sums over neighbours (and the results, to the bit) do not depend on
    where the calls into the engine began (checkpoints, replays, the run loop's batches).
    """
    n = pos.shape[1]
    n_cells = g.nx * g.ny * g.nz
    start[:] = 0
    for i in range(n):
        c = cell_index(pos[0, i], pos[1, i], pos[2, i], g)
        cell_of[i] = c
        start[c + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
        fill[c] = start[c]
    for i in range(n):
        by_id[ids[i]] = i
    for j in range(n):
        i = by_id[j]
        c = cell_of[i]
        k = fill[c]
        perm[k] = i
        cell_sorted[k] = c
        fill[c] = k + 1


@njit(cache=True, nogil=True)
def neighbour_pairs(pos, g, start, cell_sorted, h2):
    """All ordered pairs (i, j), i != j, of sorted slots with |x_i - x_j|^2 < h2.

    A diagnostic for the tests and the benchmark's neighbour count (the solver's loops scan
    the same ranges inline).
    """
    n = pos.shape[1]
    out_i = []
    out_j = []
    nx = g.nx
    nxy = g.nx * g.ny
    for i in range(n):
        c = cell_sorted[i]
        for dz in range(-1, 2):
            for dy in range(-1, 2):
                row = c + dz * nxy + dy * nx
                for j in range(start[row - 1], start[row + 2]):
                    if j == i:
                        continue
                    dx = pos[0, i] - pos[0, j]
                    dyy = pos[1, i] - pos[1, j]
                    dzz = pos[2, i] - pos[2, j]
                    if dx * dx + dyy * dyy + dzz * dzz < h2:
                        out_i.append(i)
                        out_j.append(j)
    return np.array(out_i, dtype=np.int64), np.array(out_j, dtype=np.int64)
