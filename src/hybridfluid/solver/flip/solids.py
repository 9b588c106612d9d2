"""The FLIP/APIC solver's obstacles (issue 14, in progress): static boxes and spheres as
solid cells of the MAC grid, and the particles kept out of them.

- **Solid cells**: a cell is SOLID (:data:`~.projection.SOLID`) when its centre lies
  strictly inside an obstacle. :func:`~.projection.mark_cells` keeps those cells solid, the
  projection gives every face of a solid cell no normal flow (free slip: the tangential
  velocity is left alone; the obstacles do not move, so their normal velocity is 0) and
  leaves solid faces out of the pressure system, as it does the box's walls. The obstacle's
  surface is the cells' staircase, up to half a cell from the true one.
- **Push-out**: after advection a particle may lie inside an obstacle (the staircase, the
  trilinear velocity near it, a large step). :func:`push_out` moves it to the nearest point
  of the obstacle's surface plus a margin, in closed form: radially for a sphere, through
  the nearest face for a box. The obstacles are visited in order, spheres then boxes, and
  the visit repeated while it moved the particle (overlapping obstacles), at most
  :data:`PUSH_PASSES` times. Each particle is its own iteration of a parallel loop and
  writes only itself: the same bits for any thread count. A particle outside every obstacle
  is not touched (the same bits).

Obstacles come as ``boxes`` (K, 6) float64 rows lo_x, lo_y, lo_z, hi_x, hi_y, hi_z and
``spheres`` (K, 4) rows cx, cy, cz, r, the arrays :class:`hybridfluid.solver.base.Geometry`
holds as ``.boxes`` and ``.spheres`` (K may be 0).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .mac import MacGrid
from .projection import AIR, SOLID

__all__ = ["PUSH_PASSES", "mark_solids", "push_out"]

PUSH_PASSES = 4
"""The most visits of all the obstacles per particle in :func:`push_out`."""


@njit(cache=True, nogil=True, inline="always")
def _cells_between(a, b, lo, h, n):
    """The cell indices whose centres may lie in (a, b) along one axis (one more each side,
    against rounding; the exact test is the caller's), clipped to the grid."""
    i0 = int(np.floor((a - lo) / h - 0.5))
    i1 = int(np.ceil((b - lo) / h - 0.5))
    return max(i0, 0), min(i1, n - 1)


@njit(cache=True, nogil=True)
def mark_solids(g: MacGrid, boxes, spheres, solid):
    """``solid`` (nx, ny, nz), int8: SOLID where the cell's centre lies strictly inside a box
    (lo < x < hi on every axis) or a sphere (|x - c| < r), else AIR (0). Each obstacle visits
    only the cells of its bounding box."""
    solid[:] = AIR
    for b in range(boxes.shape[0]):
        i0, i1 = _cells_between(boxes[b, 0], boxes[b, 3], g.lo_x, g.hx, g.nx)
        j0, j1 = _cells_between(boxes[b, 1], boxes[b, 4], g.lo_y, g.hy, g.ny)
        k0, k1 = _cells_between(boxes[b, 2], boxes[b, 5], g.lo_z, g.hz, g.nz)
        for i in range(i0, i1 + 1):
            x = g.lo_x + (i + 0.5) * g.hx
            if not (boxes[b, 0] < x < boxes[b, 3]):
                continue
            for j in range(j0, j1 + 1):
                y = g.lo_y + (j + 0.5) * g.hy
                if not (boxes[b, 1] < y < boxes[b, 4]):
                    continue
                for k in range(k0, k1 + 1):
                    z = g.lo_z + (k + 0.5) * g.hz
                    if boxes[b, 2] < z < boxes[b, 5]:
                        solid[i, j, k] = SOLID
    for s in range(spheres.shape[0]):
        cx, cy, cz, r = spheres[s, 0], spheres[s, 1], spheres[s, 2], spheres[s, 3]
        i0, i1 = _cells_between(cx - r, cx + r, g.lo_x, g.hx, g.nx)
        j0, j1 = _cells_between(cy - r, cy + r, g.lo_y, g.hy, g.ny)
        k0, k1 = _cells_between(cz - r, cz + r, g.lo_z, g.hz, g.nz)
        for i in range(i0, i1 + 1):
            dx = g.lo_x + (i + 0.5) * g.hx - cx
            for j in range(j0, j1 + 1):
                dy = g.lo_y + (j + 0.5) * g.hy - cy
                for k in range(k0, k1 + 1):
                    dz = g.lo_z + (k + 0.5) * g.hz - cz
                    if dx * dx + dy * dy + dz * dz < r * r:
                        solid[i, j, k] = SOLID


@njit(cache=True, nogil=True, inline="always")
def _out_of_sphere(x, y, z, sphere, margin):
    """(x, y, z, moved): the point moved out of ``sphere`` (cx, cy, cz, r) radially to
    r + margin from its centre when strictly inside, else as it is. A point on the centre
    goes up (+y)."""
    cx, cy, cz, r = sphere[0], sphere[1], sphere[2], sphere[3]
    dx, dy, dz = x - cx, y - cy, z - cz
    d2 = dx * dx + dy * dy + dz * dz
    if not d2 < r * r:
        return x, y, z, False
    if d2 == 0.0:
        return x, cy + (r + margin), z, True
    s = (r + margin) / np.sqrt(d2)
    return cx + dx * s, cy + dy * s, cz + dz * s, True


@njit(cache=True, nogil=True, inline="always")
def _out_of_box(x, y, z, box, margin, dlo, dhi):
    """(x, y, z, moved): the point moved out of ``box`` through its nearest face to margin
    beyond it when strictly inside, else as it is. Faces whose pushed point would leave the
    domain (dlo, dhi) are not used unless every face would; ties go to the first face in
    the order -x, +x, -y, +y, -z, +z."""
    p = (x, y, z)
    for a in range(3):
        if not (box[a] < p[a] < box[3 + a]):
            return x, y, z, False
    best = np.inf
    best_any = np.inf
    face = -1
    face_any = 0
    for f in range(6):
        a = f // 2
        if f % 2 == 0:
            depth = p[a] - box[a]
            target = box[a] - margin
        else:
            depth = box[3 + a] - p[a]
            target = box[3 + a] + margin
        if depth < best_any:
            best_any, face_any = depth, f
        if dlo[a] < target < dhi[a] and depth < best:
            best, face = depth, f
    if face < 0:
        face = face_any
    a = face // 2
    target = box[a] - margin if face % 2 == 0 else box[3 + a] + margin
    if a == 0:
        return target, y, z, True
    if a == 1:
        return x, target, z, True
    return x, y, target, True


@njit(cache=True, nogil=True, parallel=True)
def _push_out(pos, boxes, spheres, margin, dlo, dhi):
    """The parallel loop of :func:`push_out`: each particle its own iteration."""
    for q in prange(pos.shape[1]):
        x, y, z = pos[0, q], pos[1, q], pos[2, q]
        moved_any = False
        for _ in range(PUSH_PASSES):
            moved = False
            for s in range(spheres.shape[0]):
                x, y, z, m = _out_of_sphere(x, y, z, spheres[s], margin)
                moved = moved or m
            for b in range(boxes.shape[0]):
                x, y, z, m = _out_of_box(x, y, z, boxes[b], margin, dlo, dhi)
                moved = moved or m
            if not moved:
                break
            moved_any = True
        if moved_any:
            pos[0, q], pos[1, q], pos[2, q] = x, y, z


def push_out(pos, boxes, spheres, margin: float, domain=None) -> None:
    """Move every particle of ``pos`` (3, N) that lies strictly inside an obstacle (``boxes``
    (K, 6), ``spheres`` (K, 4): the module docstring) to ``margin`` (m, >= 0; a small
    fraction of a cell, so that the particle is outside, not on, the surface) beyond the
    nearest point of its surface, in place; to be called after advection. ``domain``: the
    box's (lo, hi), so that a box obstacle on a wall does not push particles through the
    wall (its faces whose pushed point would leave the domain are not used while another
    one is); None for no limit. A sphere pushes radially whatever the walls."""
    margin = float(margin)
    if not margin >= 0.0:
        raise ValueError(f"margin {margin!r} must be >= 0 (m)")
    boxes = np.ascontiguousarray(boxes, dtype=np.float64).reshape(-1, 6)
    spheres = np.ascontiguousarray(spheres, dtype=np.float64).reshape(-1, 4)
    if domain is None:
        dlo, dhi = np.full(3, -np.inf), np.full(3, np.inf)
    else:
        dlo = np.asarray(domain[0], dtype=np.float64).reshape(3)
        dhi = np.asarray(domain[1], dtype=np.float64).reshape(3)
    _push_out(pos, boxes, spheres, margin, dlo, dhi)
