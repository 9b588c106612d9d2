"""The FLIP/APIC solver's volume correction and its particle outputs (issue 14, in
progress): the fluid density at cell centres from the particles, a density projection that
moves the particles toward the rest density, and the trilinear interpolation of a
cell-centred field (the density, the pressure) to the particles.

FLIP's known failure is volume drift: the grid velocity is divergence-free but the
particles that sample it cluster, so the fluid occupies fewer cells over time (in a 50k dam
break, 6804 fluid cells fell to 6264 by t = 0.5 s). The correction measures where the
particles are too dense and moves them, by a pressure-like solve on the same cells and
matrix as the projection (after Kugelstadt, Longva, Thuerey & Bender 2019, "Implicit
density projection for volume conserving liquids", IEEE TVCG 27(4); Bridson 2015, "Fluid
Simulation for Computer Graphics", 7.5.3, particle separation by a pressure solve):

- **Density**: rho_c = sum_p m w_cp / V, with w the quadratic B-spline of the transfers
  (:mod:`.numba`) centred on cell c, V the cell's volume. A uniform lattice of 8 particles a
  cell (spacing half a cell) gives 8 m / V exactly: the B-spline's shifts sum to one. At
  the box's walls the weight a particle gives the ghost cell beyond the wall is folded
  back onto its mirror inside the box (the mirrored particle's weight), so a fluid at rest
  against a wall has its interior density in its wall cells too.
- **Correction**: on the fluid cells, solve A s = rho / rho0 - 1 (A: the projection's
  matrix, 1/m^2, s = 0 in air, no flux through the walls and solid cells; s in m^2) and
  move each particle by d = -grad s, the face differences of s interpolated trilinearly as
  the advection samples velocities. Then div d = -(A s) = -(rho / rho0 - 1): to first
  order the displaced particles have the rest density. The ratio is **clamped to be >= 0
  in the cells along the free surface** (a fluid cell with an air neighbour): those are
  only partly filled, and pulling on them would draw the surface into clumps (Kugelstadt
  et al. clamp likewise). **Under-dense interior cells pull back** (the default,
  ``pull_back``): measured in a dam break of 9600 particles over 10 s, pushing apart alone
  ratchets the volume up (every noisy over-dense cell is spread, no under-dense one is
  refilled: +22 % in the particles' volume sum m / rho, the fluid settling 20 % under its
  rest density), pulling back too leaves +0.5 % (-22 % without a correction). Each
  particle's move is limited to ``max_move`` of the smallest cell side (the linearised step
  overshoots in strongly compressed cells; the next substeps finish the job; 0.25, 0.5 and 1
  measured alike) and it is clamped into the box as the advection clamps. A fluid region
  that touches no air cell (a box filled to the lid) makes A singular: pulling back there
  needs a right-hand side of zero mean, which the correction does not enforce; use
  ``pull_back=False`` for such a scene.

Every kernel is deterministic for any thread count: the density is a scatter in particle
order (in parallel over slabs of cells, each adding only to its own: the serial scatter's
bits), the face differences are a serial loop, and the moves and the interpolation to
particles write one particle per iteration.
"""

from __future__ import annotations

import numpy as np
from numba import get_num_threads, njit, prange, uintp

from .advection import _inside, _trilinear, extrapolate, fill_ghosts, known_faces
from .mac import PAD, MacGrid
from .numba import _weights
from .projection import AIR, FLUID, SOLID, SolveReport, solve_poisson

__all__ = ["DISPLACEMENT_LAYERS", "MAX_MOVE", "cell_density", "correct_volume", "to_particles"]

MAX_MOVE = 0.5
"""The default limit of one correction's move per particle, as a fraction of the smallest
cell side."""

DISPLACEMENT_LAYERS = 1
"""Face layers the displacement is extended into air (the trilinear stencil of a particle
in a surface cell reaches the faces of its air neighbours, half a cell away)."""


@njit(cache=True, nogil=True, inline="always")
def _fold(c, n):
    """The cell inside the box that the ghost cell ``c`` mirrors (``c`` itself inside)."""
    if c < 0:
        c = -1 - c
    elif c >= n:
        c = 2 * n - 1 - c
    return min(max(c, 0), n - 1)


PARALLEL_MIN = 16384
"""Particles from which the density and the move run on the thread pool (below, its start
costs more than the work: the move of 9600 particles ran 4x faster serial on this 2-core
machine under load, 2.1 against 8.4 ms)."""


def cell_density(pos, mass, g: MacGrid, out) -> None:
    """``out`` (nx, ny, nz): the fluid density at the cell centres, kg/m^3, from the
    particles at ``pos`` (3, N) of ``mass`` kg each: sum_p m w_cp / V by the transfers'
    quadratic B-spline, the weight beyond a wall folded onto its mirror cell (the module
    docstring). Positions outside the box count as clamped into it. A scatter in particle
    order, in parallel over slabs of whole cell layers along x (as equal in particles as
    the layers allow, one a thread): every slab reads all the particles and adds only to
    its own cells, so each cell sums its particles in particle order, with the serial
    scatter's arithmetic: the same bits for any thread count."""
    slabs = get_num_threads() if pos.shape[1] >= PARALLEL_MIN else 1
    _density_slabs(pos, float(mass), g, out, slabs)


@njit(cache=True, nogil=True)
def _density_window(pos, mass, g: MacGrid, out, i0, i1):
    """:func:`cell_density` on the cells ``i0 <= i < i1`` (along x) only."""
    out[i0:i1] = 0.0
    mv = mass / (g.hx * g.hy * g.hz)
    for p in range(pos.shape[1]):
        x = _inside(pos[0, p], g.lo_x, g.nx, g.hx)
        bx, wx0, wx1, wx2 = _weights((x - g.lo_x) / g.hx - 0.5)
        # inside the box bx >= -1 and bx + 2 <= nx: the folded cells lie in bx .. bx + 2
        if bx + 2 < i0 or bx >= i1:
            continue
        y = _inside(pos[1, p], g.lo_y, g.ny, g.hy)
        z = _inside(pos[2, p], g.lo_z, g.nz, g.hz)
        by, wy0, wy1, wy2 = _weights((y - g.lo_y) / g.hy - 0.5)
        bz, wz0, wz1, wz2 = _weights((z - g.lo_z) / g.hz - 0.5)
        wx = (wx0, wx1, wx2)
        wy = (wy0, wy1, wy2)
        wz = (wz0, wz1, wz2)
        if bx >= i0 and bx + 3 <= i1 and by >= 0 and by + 3 <= g.ny:
            # no fold along x and y, all nodes in the slab: the same sums without the tests
            for c in range(3):
                k = _fold(bz + c, g.nz)
                for b in range(3):
                    wyz = wy[b] * wz[c] * mv
                    for a in range(3):
                        out[bx + a, by + b, k] += wx[a] * wyz
            continue
        ia = (_fold(bx, g.nx), _fold(bx + 1, g.nx), _fold(bx + 2, g.nx))
        for c in range(3):
            k = _fold(bz + c, g.nz)
            for b in range(3):
                j = _fold(by + b, g.ny)
                wyz = wy[b] * wz[c] * mv
                for a in range(3):
                    i = ia[a]
                    if i0 <= i < i1:
                        out[i, j, k] += wx[a] * wyz


@njit(cache=True, nogil=True)
def _x_slabs(pos, g: MacGrid, s_n):
    """The bounds (s_n + 1, in cell layers along x) of ``s_n`` slabs as equal in particles
    as whole layers allow, at least one layer each (serial: in the parallel kernel the
    histogram's zeros would be a parallel loop of their own)."""
    n = pos.shape[1]
    count = np.zeros(g.nx, dtype=np.int64)
    for p in range(n):
        x = _inside(pos[0, p], g.lo_x, g.nx, g.hx)
        count[min(max(int(np.floor((x - g.lo_x) / g.hx)), 0), g.nx - 1)] += 1
    bounds = np.empty(s_n + 1, dtype=np.int64)
    bounds[0] = 0
    bounds[s_n] = g.nx
    acc = 0
    c = 0
    for s in range(1, s_n):
        # at least one layer a slab, and enough left for the slabs after it
        while c < g.nx - (s_n - s) and (c < bounds[s - 1] + 1 or acc * s_n < s * n):
            acc += count[c]
            c += 1
        bounds[s] = c
    return bounds


@njit(cache=True, nogil=True, parallel=True)
def _density_slabs(pos, mass, g: MacGrid, out, slabs):
    """:func:`cell_density` in ``slabs`` slabs along x (at most one a cell layer)."""
    s_n = max(1, min(slabs, g.nx))
    if s_n == 1:
        _density_window(pos, mass, g, out, 0, g.nx)
        return
    bounds = _x_slabs(pos, g, s_n)
    for s in prange(s_n):
        _density_window(pos, mass, g, out, bounds[s], bounds[s + 1])


@njit(cache=True, nogil=True, parallel=True)
def to_particles(field, g: MacGrid, pos, out, edge=0.0):
    """``out`` (N): the cell-centred ``field`` (nx, ny, nz) interpolated trilinearly to the
    particles at ``pos`` (3, N). Between the outermost cell centres and the walls (half a
    cell) ``edge`` = 0 holds the edge values (the density of :func:`cell_density`, folded at
    the walls), 0.5 continues the last two cells' line out to the walls (the pressure p =
    rho q / dt of the projection's q: a hydrostatic pressure rises linearly to the floor).
    Exact for a linear field (out to the walls with ``edge`` 0.5); one particle an
    iteration."""
    nx, ny, nz = field.shape
    for p in prange(pos.shape[1]):
        sx = min(max((pos[0, p] - g.lo_x) / g.hx - 0.5, -edge), nx - 1.0 + edge)
        sy = min(max((pos[1, p] - g.lo_y) / g.hy - 0.5, -edge), ny - 1.0 + edge)
        sz = min(max((pos[2, p] - g.lo_z) / g.hz - 0.5, -edge), nz - 1.0 + edge)
        i = max(min(int(np.floor(sx)), nx - 2), 0)
        j = max(min(int(np.floor(sy)), ny - 2), 0)
        k = max(min(int(np.floor(sz)), nz - 2), 0)
        fx, fy, fz = sx - i, sy - j, sz - k
        i1, j1, k1 = min(i + 1, nx - 1), min(j + 1, ny - 1), min(k + 1, nz - 1)
        c00 = field[i, j, k] * (1.0 - fx) + field[i1, j, k] * fx
        c10 = field[i, j1, k] * (1.0 - fx) + field[i1, j1, k] * fx
        c01 = field[i, j, k1] * (1.0 - fx) + field[i1, j, k1] * fx
        c11 = field[i, j1, k1] * (1.0 - fx) + field[i1, j1, k1] * fx
        c0 = c00 * (1.0 - fy) + c10 * fy
        c1 = c01 * (1.0 - fy) + c11 * fy
        out[p] = c0 * (1.0 - fz) + c1 * fz


@njit(cache=True, nogil=True)
def _interior(cells, i, j, k):
    """Whether fluid cell (i, j, k) has no air neighbour (walls and solids count as closed)."""
    nx, ny, nz = cells.shape
    for di, dj, dk in ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)):
        a, b, c = i + di, j + dj, k + dk
        if 0 <= a < nx and 0 <= b < ny and 0 <= c < nz and cells[a, b, c] == AIR:
            return False
    return True


@njit(cache=True, nogil=True)
def _excess(rho, rho0, cells, pull_back, out):
    """``out``: rho / rho0 - 1 on the fluid cells, clamped to >= 0 in the cells next to air
    and, unless ``pull_back``, in the interior ones too; 0 outside the fluid."""
    nx, ny, nz = rho.shape
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                e = 0.0
                if cells[i, j, k] == FLUID:
                    e = rho[i, j, k] / rho0 - 1.0
                    # the neighbours only where they decide
                    if not (e > 0.0 or (pull_back and _interior(cells, i, j, k))):
                        e = 0.0
                out[i, j, k] = e


@njit(cache=True, nogil=True, inline="always")
def _face(cells, s, a, b):
    """Whether the face between cells ``a`` and ``b`` (index triples) is open and touches
    fluid, and s on each side (0 outside the fluid)."""
    ca = cells[a[0], a[1], a[2]]
    cb = cells[b[0], b[1], b[2]]
    ok = ca != SOLID and cb != SOLID and (ca == FLUID or cb == FLUID)
    sa = s[a[0], a[1], a[2]] if ca == FLUID else 0.0
    sb = s[b[0], b[1], b[2]] if cb == FLUID else 0.0
    return ok, sa, sb


@njit(cache=True, nogil=True)
def _displacement_faces(cells, g: MacGrid, s, du, dv, dw):
    """``du, dv, dw`` (the stored face arrays): -grad s on every face between two open
    cells of which one is fluid, 0 elsewhere (the walls' faces and the solid ones
    included)."""
    P = PAD
    nx, ny, nz = g.nx, g.ny, g.nz
    du[:] = 0.0
    dv[:] = 0.0
    dw[:] = 0.0
    # the faces of the fluid cells only (a face between two fluid cells is set twice, to
    # the same value)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if cells[i, j, k] != FLUID:
                    continue
                if i > 0:
                    ok, sa, sb = _face(cells, s, (i - 1, j, k), (i, j, k))
                    if ok:
                        du[P + i, P + j, P + k] = -(sb - sa) / g.hx
                if i + 1 < nx:
                    ok, sa, sb = _face(cells, s, (i, j, k), (i + 1, j, k))
                    if ok:
                        du[P + i + 1, P + j, P + k] = -(sb - sa) / g.hx
                if j > 0:
                    ok, sa, sb = _face(cells, s, (i, j - 1, k), (i, j, k))
                    if ok:
                        dv[P + i, P + j, P + k] = -(sb - sa) / g.hy
                if j + 1 < ny:
                    ok, sa, sb = _face(cells, s, (i, j, k), (i, j + 1, k))
                    if ok:
                        dv[P + i, P + j + 1, P + k] = -(sb - sa) / g.hy
                if k > 0:
                    ok, sa, sb = _face(cells, s, (i, j, k - 1), (i, j, k))
                    if ok:
                        dw[P + i, P + j, P + k] = -(sb - sa) / g.hz
                if k + 1 < nz:
                    ok, sa, sb = _face(cells, s, (i, j, k), (i, j, k + 1))
                    if ok:
                        dw[P + i, P + j, P + k + 1] = -(sb - sa) / g.hz


@njit(cache=True, nogil=True)
def _extend_one_layer(u, known):
    """``u`` extended one face layer from its known faces (``known`` 1, else 0): each
    unknown face next to a known one gets the mean of its known neighbours, added in the
    order -x, +x, -y, +y, -z, +z (:func:`~.advection.extrapolate`'s one sweep: the same
    bits, without its lists of the front and the band). Only the known faces are read and
    only the unknown written, so one pass in place is a Jacobi sweep. The outermost stored
    layer is left alone: ghost nodes, which :func:`~.advection.fill_ghosts` sets after."""
    sx, sy, sz = u.shape
    uf = u.ravel()
    kf = known.ravel()
    # flat unsigned indices (Numba then leaves out its negative-index tests)
    offsets = (uintp(sy * sz), uintp(sz), uintp(1))
    # the rows along z with a known face: a row is visited only where it or a row beside it
    # has one (most of the grid is far from the fluid)
    rows = np.zeros((sx, sy), dtype=np.bool_)
    for i in range(sx):
        for j in range(sy):
            base = (i * sy + j) * sz
            for k in range(sz):
                if kf[base + k] != 0:
                    rows[i, j] = True
                    break
    for i in range(1, sx - 1):
        for j in range(1, sy - 1):
            if not (
                rows[i, j] or rows[i - 1, j] or rows[i + 1, j] or rows[i, j - 1] or rows[i, j + 1]
            ):
                continue
            for k in range(1, sz - 1):
                q = uintp((i * sy + j) * sz + k)
                if kf[q] != 0:
                    continue
                s = 0.0
                c = 0
                for off in offsets:
                    if kf[q - off] != 0:
                        s += uf[q - off]
                        c += 1
                    if kf[q + off] != 0:
                        s += uf[q + off]
                        c += 1
                if c > 0:
                    uf[q] = s / c


@njit(cache=True, nogil=True, inline="always")
def _move_one(pos, p, du, dv, dw, g: MacGrid, limit):
    x = _inside(pos[0, p], g.lo_x, g.nx, g.hx)
    y = _inside(pos[1, p], g.lo_y, g.ny, g.hy)
    z = _inside(pos[2, p], g.lo_z, g.nz, g.hz)
    dx = _trilinear(du, 0, x, y, z, g)
    dy = _trilinear(dv, 1, x, y, z, g)
    dz = _trilinear(dw, 2, x, y, z, g)
    d = np.sqrt(dx * dx + dy * dy + dz * dz)
    f = limit / d if d > limit else 1.0
    pos[0, p] = _inside(x + f * dx, g.lo_x, g.nx, g.hx)
    pos[1, p] = _inside(y + f * dy, g.lo_y, g.ny, g.hy)
    pos[2, p] = _inside(z + f * dz, g.lo_z, g.nz, g.hz)


@njit(cache=True, nogil=True)
def _move(pos, du, dv, dw, g: MacGrid, limit):
    """Move each particle by the displacement faces ``du, dv, dw`` interpolated at it,
    scaled down to at most ``limit`` m, then clamp it into the box. Serial, for fewer than
    :data:`PARALLEL_MIN` particles (:func:`_move_parallel` above: the same bits, one
    particle an iteration)."""
    for p in range(pos.shape[1]):
        _move_one(pos, p, du, dv, dw, g, limit)


@njit(cache=True, nogil=True, parallel=True)
def _move_parallel(pos, du, dv, dw, g: MacGrid, limit):
    """:func:`_move` on the thread pool."""
    for p in prange(pos.shape[1]):
        _move_one(pos, p, du, dv, dw, g, limit)


def correct_volume(
    pos: np.ndarray,
    mass: float,
    rho0: float,
    g: MacGrid,
    cells: np.ndarray,
    *,
    tol: float,
    max_iter: int,
    max_move: float = MAX_MOVE,
    pull_back: bool = True,
    solve=None,
    rho: np.ndarray | None = None,
) -> SolveReport:
    """Move the particles toward the rest density (in place on ``pos`` (3, N), float64) by
    the density projection of the module docstring: the density of ``mass`` kg particles
    against ``rho0`` kg/m^3, the solve of A s = rho / rho0 - 1 on the fluid cells of
    ``cells`` (the marking of ``pos``, :func:`~.projection.mark_cells`, with any solid
    cells; the ratio clamped to >= 0 in the cells next to air, and in every cell unless
    ``pull_back``), each particle moved by -grad s, at most ``max_move`` of the smallest
    cell side, and clamped into the box. Returns the solve's :class:`SolveReport`; ``tol``:
    the largest residual left, in density ratio (dimensionless). A fluid at its rest
    density everywhere (to within ``tol``) does not move: the solve stops at iteration 0.
    ``solve``: the linear solver, called as :func:`~.projection.solve_poisson` (the
    default) is; ``rho`` (nx, ny, nz), when given, receives the cells' density before the
    move."""
    if not (rho0 > 0 and mass > 0):
        raise ValueError(f"rest density {rho0!r} and particle mass {mass!r} must be > 0")
    if not max_move >= 0:
        raise ValueError(f"max_move {max_move!r} must be a fraction of a cell >= 0")
    shape = (g.nx, g.ny, g.nz)
    rho = np.empty(shape) if rho is None else rho
    cell_density(pos, float(mass), g, rho)
    b = np.empty(shape)  # every cell written by _excess
    _excess(rho, float(rho0), cells, bool(pull_back), b)
    solve = solve_poisson if solve is None else solve
    s, report = solve(cells, g, b, tol=tol, max_iter=max_iter)
    if report.iterations == 0:
        return report
    faces = [np.empty(g.face_shape(axis)) for axis in range(3)]
    _displacement_faces(cells, g, s, *faces)
    for axis, d in enumerate(faces):
        known = np.empty(d.shape, dtype=np.int8)
        known_faces(cells, axis, known)
        if DISPLACEMENT_LAYERS == 1:
            _extend_one_layer(d, known)  # extrapolate's one layer, measured 4x faster
        else:
            extrapolate(d, known, DISPLACEMENT_LAYERS)
        fill_ghosts(d, axis, g)
    move = _move_parallel if pos.shape[1] >= PARALLEL_MIN else _move
    move(pos, *faces, g, float(max_move) * min(g.hx, g.hy, g.hz))
    return report
