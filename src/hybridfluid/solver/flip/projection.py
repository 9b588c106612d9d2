"""The FLIP/APIC pressure projection on the MAC grid (issue 14, in progress): cell marking
(obstacle cells kept solid), the discrete divergence, the pressure Poisson system with a
ghost-fluid free surface and its MIC(0)-preconditioned conjugate gradient (Bridson 2015,
"Fluid Simulation for Computer Graphics", ch. 5), and the velocity update.

Cells are air (0), fluid (1) or solid (2); the box's walls and every face of a solid cell
(an obstacle's, :mod:`.solids`) are solid faces: the normal velocity there is 0 (free slip,
static solids). With q = dt p / rho, the projection solves, for every fluid cell c,

    sum over its faces f not solid: (q_c - q_n(f)) / (theta_f h_f^2) = -div(u)_c,

q_n = 0 in air. theta_f = 1 on a face between two fluid cells and, without a level set,
on a fluid-air face too (the free surface on the air cell's centre). With the liquid level
set phi (:mod:`.surface`) the free surface is a *ghost fluid* (Gibou, Fedkiw, Cheng & Kang
2002; Enright, Nguyen, Gibou & Fedkiw 2003; Bridson 2015, 5.2): on the face between a fluid
cell c and an air cell a the pressure is 0 where phi crosses zero, the fraction
theta = phi_c / (phi_c - phi_a) of the way from c to a (phi_c < 0 < phi_a), so the face's
coefficient is 1 / (theta h^2). The matrix is kept as the one without it plus a diagonal,

    A_gf = A + diag(extra),  extra_c = sum over c's air faces of (1/theta - 1) / h^2 >= 0,

(:func:`ghost_fluid_diagonal`; the MIC(0) factor and any other preconditioner take the full
diagonal), and the velocity update on a fluid-air face uses (0 - q_c) / (theta h). theta
is clamped to [:data:`THETA_MIN`, 1]: a surface closer to c than a hundredth of a cell is
put a hundredth of a cell from c (so the coefficient stays below 100 / h^2 and the matrix's
conditioning bounded), one beyond a's centre (phi_a <= 0: a gap between particles marked
air) on a's centre. A fluid cell whose centre is outside the level set (phi_c >= 0: its
particles lie off its centre, nearer the surface) gets theta = THETA_MIN on its air faces:
q_c ~ 0, the surface on its centre.

The matrix is symmetric positive definite on the fluid cells (extra >= 0 only adds to the
diagonal; each connected fluid region touches air or has its constant mode removed by the
preconditioned CG on a consistent right-hand side). Then the gradient of q is subtracted
from every face between two cells that are not solid and not both air: the divergence left
in the fluid cells is the solve's residual.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .mac import PAD, MacGrid

__all__ = [
    "AIR",
    "FLUID",
    "SOLID",
    "THETA_MIN",
    "SolveReport",
    "divergence",
    "ghost_fluid_diagonal",
    "mark_cells",
    "mic0_factor",
    "project",
    "solve_poisson",
]

AIR = 0
FLUID = 1
SOLID = 2

MIC_TAU = 0.97
"""The modified incomplete Cholesky's blend of the dropped fill-in (Bridson 2015, 5.3)."""
MIC_SIGMA = 0.25
"""The safety floor of MIC(0)'s diagonal, as a fraction of the matrix's."""
THETA_MIN = 0.01
"""The ghost fluid's smallest surface fraction (the module docstring)."""


class SolveReport(NamedTuple):
    """What the pressure solve did: iterations, the final residual's max norm (of the
    divergence, 1/s) and whether it reached the tolerance within the iteration cap."""

    iterations: int
    residual: float
    converged: bool


@njit(cache=True, nogil=True)
def mark_cells(pos, g: MacGrid, cells, solid=None):
    """``cells`` (nx, ny, nz): SOLID where ``solid`` (an (nx, ny, nz) array, nonzero in the
    obstacles' cells: :func:`.solids.mark_solids`) is, FLUID where a particle (``pos``
    (3, N)) lies in a cell that is not solid, else AIR. Without ``solid``, no cell is solid.
    A particle in a solid cell (outside the obstacle, in a cell whose centre is inside)
    marks nothing."""
    if solid is None:
        cells[:] = AIR
    else:
        for i in range(g.nx):
            for j in range(g.ny):
                for k in range(g.nz):
                    cells[i, j, k] = SOLID if solid[i, j, k] != 0 else AIR
    for p in range(pos.shape[1]):
        cx = min(max(int(np.floor((pos[0, p] - g.lo_x) / g.hx)), 0), g.nx - 1)
        cy = min(max(int(np.floor((pos[1, p] - g.lo_y) / g.hy)), 0), g.ny - 1)
        cz = min(max(int(np.floor((pos[2, p] - g.lo_z) / g.hz)), 0), g.nz - 1)
        if cells[cx, cy, cz] != SOLID:
            cells[cx, cy, cz] = FLUID


@njit(cache=True, nogil=True)
def divergence(u, v, w, g: MacGrid, out):
    """``out`` (nx, ny, nz): the discrete divergence of the face velocities (stored arrays,
    ghost nodes included), 1/s."""
    P = PAD
    for i in range(g.nx):
        for j in range(g.ny):
            for k in range(g.nz):
                out[i, j, k] = (
                    (u[P + i + 1, P + j, P + k] - u[P + i, P + j, P + k]) / g.hx
                    + (v[P + i, P + j + 1, P + k] - v[P + i, P + j, P + k]) / g.hy
                    + (w[P + i, P + j, P + k + 1] - w[P + i, P + j, P + k]) / g.hz
                )


@njit(cache=True, nogil=True)
def _solid_walls(u, v, w, g):
    """No flow through the box's walls: the normal velocity on its faces is 0."""
    P = PAD
    u[P, :, :] = 0.0
    u[P + g.nx, :, :] = 0.0
    v[:, P, :] = 0.0
    v[:, P + g.ny, :] = 0.0
    w[:, :, P] = 0.0
    w[:, :, P + g.nz] = 0.0


@njit(cache=True, nogil=True)
def _solid_faces(cells, u, v, w, g):
    """No flow through an obstacle: the normal velocity is 0 on every face with a solid
    cell on either side (the walls' faces are :func:`_solid_walls`')."""
    P = PAD
    nx, ny, nz = g.nx, g.ny, g.nz
    for i in range(1, nx):
        for j in range(ny):
            for k in range(nz):
                if cells[i - 1, j, k] == SOLID or cells[i, j, k] == SOLID:
                    u[P + i, P + j, P + k] = 0.0
    for i in range(nx):
        for j in range(1, ny):
            for k in range(nz):
                if cells[i, j - 1, k] == SOLID or cells[i, j, k] == SOLID:
                    v[P + i, P + j, P + k] = 0.0
    for i in range(nx):
        for j in range(ny):
            for k in range(1, nz):
                if cells[i, j, k - 1] == SOLID or cells[i, j, k] == SOLID:
                    w[P + i, P + j, P + k] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _theta(phi_c, phi_a):
    """The ghost fluid's surface fraction from fluid cell c towards air cell a (the module
    docstring): phi_c / (phi_c - phi_a) when phi_c < 0 < phi_a, clamped below at THETA_MIN;
    THETA_MIN when c's centre is outside the level set (phi_c >= 0), 1 when a's centre is
    inside it (phi_a <= 0)."""
    if phi_c >= 0.0:
        return THETA_MIN
    if phi_a <= 0.0:
        return 1.0
    return max(phi_c / (phi_c - phi_a), THETA_MIN)


@njit(cache=True, nogil=True)
def ghost_fluid_diagonal(cells, g: MacGrid, phi, out):
    """``out`` (nx, ny, nz): the ghost fluid's extra diagonal, per fluid cell the sum over
    its faces towards air cells of (1/theta - 1) / h^2 (theta from the level set ``phi`` at
    the cell centres: the module docstring), 1/m^2, >= 0; 0 outside the fluid. Each cell
    writes its own entry from its own faces."""
    nx, ny, nz = g.nx, g.ny, g.nz
    ix2, iy2, iz2 = 1.0 / (g.hx * g.hx), 1.0 / (g.hy * g.hy), 1.0 / (g.hz * g.hz)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                e = 0.0
                if cells[i, j, k] == FLUID:
                    pc = phi[i, j, k]
                    for di, dj, dk, c in (
                        (-1, 0, 0, ix2),
                        (1, 0, 0, ix2),
                        (0, -1, 0, iy2),
                        (0, 1, 0, iy2),
                        (0, 0, -1, iz2),
                        (0, 0, 1, iz2),
                    ):
                        a, b, d = i + di, j + dj, k + dk
                        if 0 <= a < nx and 0 <= b < ny and 0 <= d < nz and cells[a, b, d] == AIR:
                            e += (1.0 / _theta(pc, phi[a, b, d]) - 1.0) * c
                out[i, j, k] = e


@njit(cache=True, nogil=True, inline="always")
def _open(cells, i, j, k, nx, ny, nz):
    """Whether cell (i, j, k) is in the box and not solid (a face towards it is not a wall)."""
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return False
    return cells[i, j, k] != SOLID


@njit(cache=True, nogil=True)
def _apply(cells, g, q, out, extra):
    """out = (A + diag(extra)) q on the fluid cells (A: the SPD matrix of the module
    docstring)."""
    nx, ny, nz = g.nx, g.ny, g.nz
    ix2, iy2, iz2 = 1.0 / (g.hx * g.hx), 1.0 / (g.hy * g.hy), 1.0 / (g.hz * g.hz)
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if cells[i, j, k] != FLUID:
                    out[i, j, k] = 0.0
                    continue
                s = 0.0
                qc = q[i, j, k]
                for di, dj, dk, c in (
                    (-1, 0, 0, ix2),
                    (1, 0, 0, ix2),
                    (0, -1, 0, iy2),
                    (0, 1, 0, iy2),
                    (0, 0, -1, iz2),
                    (0, 0, 1, iz2),
                ):
                    a, b, d = i + di, j + dj, k + dk
                    if _open(cells, a, b, d, nx, ny, nz):
                        qn = q[a, b, d] if cells[a, b, d] == FLUID else 0.0
                        s += c * (qc - qn)
                out[i, j, k] = s + extra[i, j, k] * qc


@njit(cache=True, nogil=True)
def _diag(cells, g, i, j, k):
    nx, ny, nz = g.nx, g.ny, g.nz
    d = 0.0
    for di, dj, dk, c in (
        (-1, 0, 0, 1.0 / (g.hx * g.hx)),
        (1, 0, 0, 1.0 / (g.hx * g.hx)),
        (0, -1, 0, 1.0 / (g.hy * g.hy)),
        (0, 1, 0, 1.0 / (g.hy * g.hy)),
        (0, 0, -1, 1.0 / (g.hz * g.hz)),
        (0, 0, 1, 1.0 / (g.hz * g.hz)),
    ):
        if _open(cells, i + di, j + dj, k + dk, nx, ny, nz):
            d += c
    return d


@njit(cache=True, nogil=True)
def _mic0(cells, g, precon, tau, sigma, extra):
    """MIC(0) of A + diag(extra) (Bridson 2015, fig. 5.7; the ghost fluid's extra diagonal
    enters the diagonal, the off-diagonals are A's): precon = 1/sqrt(e) per fluid cell, in
    x-fastest order (i inner) for the triangular solves; ``tau`` blends in the dropped
    fill-in (0: IC(0), L L^T = A on A's pattern; 1: M has A's row sums), ``sigma`` is the
    floor of e as a fraction of the full diagonal."""
    nx, ny, nz = g.nx, g.ny, g.nz
    ax, ay, az = -1.0 / (g.hx * g.hx), -1.0 / (g.hy * g.hy), -1.0 / (g.hz * g.hz)
    precon[:] = 0.0
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                if cells[i, j, k] != FLUID:
                    continue
                diag = _diag(cells, g, i, j, k) + extra[i, j, k]
                e = diag
                # off-diagonals to the fluid neighbours below (-x, -y, -z), each
                # a coupling of ax, ay or az when that neighbour is fluid
                px = precon[i - 1, j, k] if i > 0 and cells[i - 1, j, k] == FLUID else 0.0
                py = precon[i, j - 1, k] if j > 0 and cells[i, j - 1, k] == FLUID else 0.0
                pz = precon[i, j, k - 1] if k > 0 and cells[i, j, k - 1] == FLUID else 0.0
                fy_x = ay if (i > 0 and j + 1 < ny and cells[i - 1, j + 1, k] == FLUID) else 0.0
                fz_x = az if (i > 0 and k + 1 < nz and cells[i - 1, j, k + 1] == FLUID) else 0.0
                fx_y = ax if (j > 0 and i + 1 < nx and cells[i + 1, j - 1, k] == FLUID) else 0.0
                fz_y = az if (j > 0 and k + 1 < nz and cells[i, j - 1, k + 1] == FLUID) else 0.0
                fx_z = ax if (k > 0 and i + 1 < nx and cells[i + 1, j, k - 1] == FLUID) else 0.0
                fy_z = ay if (k > 0 and j + 1 < ny and cells[i, j + 1, k - 1] == FLUID) else 0.0
                e -= (ax * px) ** 2 + (ay * py) ** 2 + (az * pz) ** 2
                e -= tau * (
                    ax * (fy_x + fz_x) * px * px
                    + ay * (fx_y + fz_y) * py * py
                    + az * (fx_z + fy_z) * pz * pz
                )
                if diag == 0.0:
                    # walled in by solid on every side: no equation couples it (its row is
                    # zero); it keeps q = 0
                    precon[i, j, k] = 0.0
                    continue
                if e < sigma * diag:
                    e = diag
                precon[i, j, k] = 1.0 / np.sqrt(e)


@njit(cache=True, nogil=True)
def _precondition(cells, g, precon, r, z, t):
    """z = M^-1 r, M = (the MIC(0) factor) (its transpose): a forward and a backward
    triangular solve over the fluid cells (``t`` scratch)."""
    nx, ny, nz = g.nx, g.ny, g.nz
    ax, ay, az = -1.0 / (g.hx * g.hx), -1.0 / (g.hy * g.hy), -1.0 / (g.hz * g.hz)
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                if cells[i, j, k] != FLUID:
                    t[i, j, k] = 0.0
                    continue
                s = r[i, j, k]
                if i > 0 and cells[i - 1, j, k] == FLUID:
                    s -= ax * precon[i - 1, j, k] * t[i - 1, j, k]
                if j > 0 and cells[i, j - 1, k] == FLUID:
                    s -= ay * precon[i, j - 1, k] * t[i, j - 1, k]
                if k > 0 and cells[i, j, k - 1] == FLUID:
                    s -= az * precon[i, j, k - 1] * t[i, j, k - 1]
                t[i, j, k] = s * precon[i, j, k]
    for k in range(nz - 1, -1, -1):
        for j in range(ny - 1, -1, -1):
            for i in range(nx - 1, -1, -1):
                if cells[i, j, k] != FLUID:
                    z[i, j, k] = 0.0
                    continue
                s = t[i, j, k]
                if i + 1 < nx and cells[i + 1, j, k] == FLUID:
                    s -= ax * precon[i, j, k] * z[i + 1, j, k]
                if j + 1 < ny and cells[i, j + 1, k] == FLUID:
                    s -= ay * precon[i, j, k] * z[i, j + 1, k]
                if k + 1 < nz and cells[i, j, k + 1] == FLUID:
                    s -= az * precon[i, j, k] * z[i, j, k + 1]
                z[i, j, k] = s * precon[i, j, k]


@njit(cache=True, nogil=True)
def _pcg(cells, g, b, q, tol, max_iter, tau, sigma, extra):
    """MIC(0)-PCG for (A + diag(extra)) q = b on the fluid cells; returns (iterations,
    max |residual|)."""
    shape = b.shape
    precon = np.zeros(shape)
    _mic0(cells, g, precon, tau, sigma, extra)
    q[:] = 0.0
    r = b.copy()
    res = np.abs(r).max()
    if res <= tol:
        return 0, res
    z = np.zeros(shape)
    t = np.zeros(shape)
    _precondition(cells, g, precon, r, z, t)
    s = z.copy()
    sigma = (z * r).sum()
    az = np.zeros(shape)
    for it in range(1, max_iter + 1):
        _apply(cells, g, s, az, extra)
        alpha = sigma / (s * az).sum()
        q += alpha * s
        r -= alpha * az
        res = np.abs(r).max()
        if res <= tol:
            return it, res
        _precondition(cells, g, precon, r, z, t)
        sigma_new = (z * r).sum()
        s *= sigma_new / sigma
        s += z
        sigma = sigma_new
    return max_iter, res


@njit(cache=True, nogil=True, inline="always")
def _face_gradient(ca, cb, qa, qb, pa, pb, h, ghost):
    """(q_b - q_a) / h across the face from cell a to the next cell b along an axis (one of
    them fluid, neither solid), q = 0 in air; with ``ghost``, a fluid-air face's distance is
    theta h (theta from the fluid cell towards the air one, the level set's pa, pb)."""
    if ca == FLUID and cb == FLUID:
        return (qb - qa) / h
    if ca == FLUID:
        t = _theta(pa, pb) if ghost else 1.0
        return (0.0 - qa) / (t * h)
    t = _theta(pb, pa) if ghost else 1.0
    return (qb - 0.0) / (t * h)


@njit(cache=True, nogil=True)
def _subtract_gradient(cells, g, q, u, v, w, phi, ghost):
    """u -= grad q on every face between two open cells of which one is fluid (q = 0 in
    air; on a fluid-air face at the ghost fluid's distance theta h when ``ghost``)."""
    P = PAD
    nx, ny, nz = g.nx, g.ny, g.nz
    for i in range(1, nx):
        for j in range(ny):
            for k in range(nz):
                a, b = cells[i - 1, j, k], cells[i, j, k]
                if a != SOLID and b != SOLID and (a == FLUID or b == FLUID):
                    u[P + i, P + j, P + k] -= _face_gradient(
                        a,
                        b,
                        q[i - 1, j, k],
                        q[i, j, k],
                        phi[i - 1, j, k],
                        phi[i, j, k],
                        g.hx,
                        ghost,
                    )
    for i in range(nx):
        for j in range(1, ny):
            for k in range(nz):
                a, b = cells[i, j - 1, k], cells[i, j, k]
                if a != SOLID and b != SOLID and (a == FLUID or b == FLUID):
                    v[P + i, P + j, P + k] -= _face_gradient(
                        a,
                        b,
                        q[i, j - 1, k],
                        q[i, j, k],
                        phi[i, j - 1, k],
                        phi[i, j, k],
                        g.hy,
                        ghost,
                    )
    for i in range(nx):
        for j in range(ny):
            for k in range(1, nz):
                a, b = cells[i, j, k - 1], cells[i, j, k]
                if a != SOLID and b != SOLID and (a == FLUID or b == FLUID):
                    w[P + i, P + j, P + k] -= _face_gradient(
                        a,
                        b,
                        q[i, j, k - 1],
                        q[i, j, k],
                        phi[i, j, k - 1],
                        phi[i, j, k],
                        g.hz,
                        ghost,
                    )


def _extra(cells, extra_diag):
    """The extra diagonal as a float64 array of the cells' shape, 0 outside the fluid (zeros
    for None); ``ValueError`` for another shape, or a value on a fluid cell that is negative
    or not finite (the matrix would not be SPD)."""
    if extra_diag is None:
        return np.zeros(cells.shape)
    extra = np.asarray(extra_diag, dtype=np.float64)
    if extra.shape != cells.shape:
        raise ValueError(f"extra_diag has shape {extra.shape}, the cells {cells.shape}")
    fluid = cells == FLUID
    if not np.all(np.isfinite(extra[fluid]) & (extra[fluid] >= 0.0)):
        raise ValueError("extra_diag must be finite and >= 0 on the fluid cells")
    return np.where(fluid, extra, 0.0)


def mic0_factor(
    cells, g: MacGrid, tau: float = MIC_TAU, sigma: float = MIC_SIGMA, *, extra_diag=None
):
    """The MIC(0) preconditioner's 1/sqrt(e) per cell (0 outside the fluid) of
    A + diag(``extra_diag``), for tests and diagnostics."""
    precon = np.zeros(cells.shape)
    _mic0(cells, g, precon, float(tau), float(sigma), _extra(cells, extra_diag))
    return precon


def solve_poisson(cells, g: MacGrid, b, *, tol: float, max_iter: int, extra_diag=None):
    """Solve (A + diag(``extra_diag``)) q = ``b`` (A: the module docstring's matrix, 1/m^2,
    on the fluid cells; ``extra_diag`` (nx, ny, nz), >= 0, read on the fluid cells: the
    ghost fluid's :func:`ghost_fluid_diagonal`, None for none; b (nx, ny, nz), read on the
    fluid cells only) by MIC(0)-PCG. Returns (q, SolveReport); ``tol``: the largest
    residual left, in b's units."""
    b = np.where(cells == FLUID, b, 0.0)
    q = np.zeros_like(b)
    extra = _extra(cells, extra_diag)
    iterations, residual = _pcg(
        cells, g, b, q, float(tol), int(max_iter), MIC_TAU, MIC_SIGMA, extra
    )
    return q, SolveReport(int(iterations), float(residual), bool(residual <= tol))


def project(cells, g: MacGrid, u, v, w, *, tol: float, max_iter: int, phi=None, solve=None):
    """Make the face velocities divergence-free in the fluid cells (in place): the walls and
    every face of a solid cell get no normal flow, then the MIC(0)-PCG solve of the module
    docstring's system and the gradient update. ``phi`` (nx, ny, nz): the liquid level set
    at the cell centres (:func:`.surface.liquid_phi`), for the ghost-fluid free surface;
    None puts the surface on the air cells' centres. Returns (q, :class:`SolveReport`);
    q = dt p / rho per cell (0 outside the fluid). ``tol``: the largest divergence left,
    1/s. ``solve``: the linear solver, called as :func:`solve_poisson` (the default) is;
    :func:`.multigrid.solve_poisson_mg` is the other."""
    _solid_walls(u, v, w, g)
    _solid_faces(cells, u, v, w, g)
    div = np.zeros((g.nx, g.ny, g.nz))
    divergence(u, v, w, g, div)
    if phi is None:
        phi_arr = np.zeros(cells.shape)
        extra = None
    else:
        phi_arr = np.ascontiguousarray(phi, dtype=np.float64)
        if phi_arr.shape != cells.shape:
            raise ValueError(f"phi has shape {phi_arr.shape}, the cells {cells.shape}")
        extra = np.zeros(cells.shape)
        ghost_fluid_diagonal(cells, g, phi_arr, extra)
    solve = solve_poisson if solve is None else solve
    q, report = solve(cells, g, -div, tol=tol, max_iter=max_iter, extra_diag=extra)
    _subtract_gradient(cells, g, q, u, v, w, phi_arr, phi is not None)
    return q, report
