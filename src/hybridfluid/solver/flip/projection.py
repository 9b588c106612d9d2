"""The FLIP/APIC pressure projection on the MAC grid (issue 14, in progress): cell marking,
the discrete divergence, the pressure Poisson system and its MIC(0)-preconditioned
conjugate gradient (Bridson 2015, "Fluid Simulation for Computer Graphics", ch. 5), and
the velocity update.

Cells are air (0), fluid (1) or solid (2); the box's walls are solid faces (the normal
velocity there is 0: free slip). With q = dt p / rho, the projection solves, for every
fluid cell c,

    sum over its faces f not solid: (q_c - q_n(f)) / h_f^2 = -div(u)_c,

q_n = 0 in air (the free surface on the air cell: a ghost-fluid free surface with the
surface between cells, Enright/Gibou, is still to come), then subtracts the gradient of q
from every face between two cells that are not solid and not both air. The matrix is
symmetric positive definite on the fluid cells (each connected fluid region touches air or
has its constant mode removed by the preconditioned CG on a consistent right-hand side).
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
    "SolveReport",
    "divergence",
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


class SolveReport(NamedTuple):
    """What the pressure solve did: iterations, the final residual's max norm (of the
    divergence, 1/s) and whether it reached the tolerance within the iteration cap."""

    iterations: int
    residual: float
    converged: bool


@njit(cache=True, nogil=True)
def mark_cells(pos, g: MacGrid, cells):
    """``cells`` (nx, ny, nz): FLUID where a particle (``pos`` (3, N)) lies, else AIR."""
    cells[:] = AIR
    for p in range(pos.shape[1]):
        cx = min(max(int(np.floor((pos[0, p] - g.lo_x) / g.hx)), 0), g.nx - 1)
        cy = min(max(int(np.floor((pos[1, p] - g.lo_y) / g.hy)), 0), g.ny - 1)
        cz = min(max(int(np.floor((pos[2, p] - g.lo_z) / g.hz)), 0), g.nz - 1)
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


@njit(cache=True, nogil=True, inline="always")
def _open(cells, i, j, k, nx, ny, nz):
    """Whether cell (i, j, k) is in the box and not solid (a face towards it is not a wall)."""
    if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
        return False
    return cells[i, j, k] != SOLID


@njit(cache=True, nogil=True)
def _apply(cells, g, q, out):
    """out = A q on the fluid cells (A: the SPD matrix of the module docstring)."""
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
                out[i, j, k] = s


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
def _mic0(cells, g, precon, tau, sigma):
    """MIC(0) of A (Bridson 2015, fig. 5.7): precon = 1/sqrt(e) per fluid cell, in x-fastest
    order (i inner) for the triangular solves; ``tau`` blends in the dropped fill-in (0:
    IC(0), L L^T = A on A's pattern; 1: M has A's row sums), ``sigma`` is the floor of e as
    a fraction of A's diagonal."""
    nx, ny, nz = g.nx, g.ny, g.nz
    ax, ay, az = -1.0 / (g.hx * g.hx), -1.0 / (g.hy * g.hy), -1.0 / (g.hz * g.hz)
    precon[:] = 0.0
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                if cells[i, j, k] != FLUID:
                    continue
                diag = _diag(cells, g, i, j, k)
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
def _pcg(cells, g, b, q, tol, max_iter, tau, sigma):
    """MIC(0)-PCG for A q = b on the fluid cells; returns (iterations, max |residual|)."""
    shape = b.shape
    precon = np.zeros(shape)
    _mic0(cells, g, precon, tau, sigma)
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
        _apply(cells, g, s, az)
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


@njit(cache=True, nogil=True)
def _subtract_gradient(cells, g, q, u, v, w):
    """u -= grad q on every face between two open cells of which one is fluid (q = 0 in
    air)."""
    P = PAD
    nx, ny, nz = g.nx, g.ny, g.nz
    for i in range(1, nx):
        for j in range(ny):
            for k in range(nz):
                a, b = cells[i - 1, j, k], cells[i, j, k]
                if a != SOLID and b != SOLID and (a == FLUID or b == FLUID):
                    qa = q[i - 1, j, k] if a == FLUID else 0.0
                    qb = q[i, j, k] if b == FLUID else 0.0
                    u[P + i, P + j, P + k] -= (qb - qa) / g.hx
    for i in range(nx):
        for j in range(1, ny):
            for k in range(nz):
                a, b = cells[i, j - 1, k], cells[i, j, k]
                if a != SOLID and b != SOLID and (a == FLUID or b == FLUID):
                    qa = q[i, j - 1, k] if a == FLUID else 0.0
                    qb = q[i, j, k] if b == FLUID else 0.0
                    v[P + i, P + j, P + k] -= (qb - qa) / g.hy
    for i in range(nx):
        for j in range(ny):
            for k in range(1, nz):
                a, b = cells[i, j, k - 1], cells[i, j, k]
                if a != SOLID and b != SOLID and (a == FLUID or b == FLUID):
                    qa = q[i, j, k - 1] if a == FLUID else 0.0
                    qb = q[i, j, k] if b == FLUID else 0.0
                    w[P + i, P + j, P + k] -= (qb - qa) / g.hz


def mic0_factor(cells, g: MacGrid, tau: float = MIC_TAU, sigma: float = MIC_SIGMA):
    """The MIC(0) preconditioner's 1/sqrt(e) per cell (0 outside the fluid), for tests and
    diagnostics."""
    precon = np.zeros(cells.shape)
    _mic0(cells, g, precon, float(tau), float(sigma))
    return precon


def solve_poisson(cells, g: MacGrid, b, *, tol: float, max_iter: int):
    """Solve A q = ``b`` (A: the module docstring's matrix, 1/m^2, on the fluid cells; b
    (nx, ny, nz), read on the fluid cells only) by MIC(0)-PCG. Returns (q, SolveReport);
    ``tol``: the largest residual left, in b's units."""
    b = np.where(cells == FLUID, b, 0.0)
    q = np.zeros_like(b)
    iterations, residual = _pcg(cells, g, b, q, float(tol), int(max_iter), MIC_TAU, MIC_SIGMA)
    return q, SolveReport(int(iterations), float(residual), bool(residual <= tol))


def project(cells, g: MacGrid, u, v, w, *, tol: float, max_iter: int):
    """Make the face velocities divergence-free in the fluid cells (in place): walls get no
    normal flow, then the MIC(0)-PCG solve of the module docstring's system and the
    gradient update. Returns (q, :class:`SolveReport`); q = dt p / rho per cell (0 outside
    the fluid). ``tol``: the largest divergence left, 1/s."""
    _solid_walls(u, v, w, g)
    div = np.zeros((g.nx, g.ny, g.nz))
    divergence(u, v, w, g, div)
    q, report = solve_poisson(cells, g, -div, tol=tol, max_iter=max_iter)
    _subtract_gradient(cells, g, q, u, v, w)
    return q, report
