"""The FLIP/APIC pressure Poisson solve (issue 14, in progress): MIC(0)-PCG
(``projection.solve_poisson``), multigrid-PCG (``multigrid.solve_poisson_mg``) and library
solvers (SciPy's CG bare, with a Jacobi and with an incomplete-LU preconditioner (SuperLU's
spilu, drop tolerance 1e-6, fill factor 100: at its defaults CG does not converge); CG
preconditioned by PyAMG's smoothed aggregation and Ruge-Stuben V-cycles, where PyAMG is
installed) on one dam-break-like system.

The system: a fluid block 0.4 x 0.8 in the corner of a 1 x 1 x ``depth`` box, cells sized
for ~8 particles each at the given particle counts (so ~N/8 fluid cells), air above and
beside it, the box's walls solid. The right-hand side is -div u of the face velocities
after one step of gravity (dt = 1/60 s; the walls and the floor stop it: the first
projection of a dam break), or, with ``random``, of random face velocities (1 m/s) - a
divergence everywhere.

Each solver stops when the max norm of b - A q is at most the tolerance (1/s of divergence):
the library CGs check the true residual in their callback (one more sparse product an
iteration, counted in their times). Printed: iterations, the final max |b - A q| (recomputed
with the sparse matrix for every solver), the best of 3 solves after a warm-up (Numba's
compile), setup included (the MIC factor, the hierarchy, the ILU, the AMG hierarchy; the
sparse matrix's assembly not), the library preconditioners' setup alone (the last run's),
and the 1-minute load average beside each row. Every solver here runs on one thread.

Usage: ``python benchmarks/bench_flip_pressure.py [--sizes 50000,200000] [--tols 1e-4,1e-6]
[--rhs gravity,random] [--depth 0.4]``.
"""

# ruff: noqa: E402 (the BLAS thread count is set before NumPy loads)
from __future__ import annotations

import os

# one BLAS thread (before NumPy loads it): the library CGs' vector products otherwise spin
# OpenBLAS threads against the other processes on a loaded machine (measured: 25x slower)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from hybridfluid.bench import parse_sizes
from hybridfluid.solver.flip import PAD, mac_grid
from hybridfluid.solver.flip.multigrid import solve_poisson_mg
from hybridfluid.solver.flip.projection import AIR, FLUID, SOLID, divergence, solve_poisson

try:
    import pyamg
except ImportError:  # the dev extra installs it; the benchmark runs without
    pyamg = None

DT = 1.0 / 60.0
GRAVITY = 9.81
MAX_ITER = 5000
"""The iteration cap of every solver (a row that reaches it did not converge)."""


def dam_break(n_particles: int, depth: float):
    """The grid and cell labels of the dam break with ~n_particles / 8 fluid cells."""
    cell = (0.4 * 0.8 * depth / (n_particles / 8.0)) ** (1.0 / 3.0)
    g = mac_grid([0.0, 0.0, 0.0], [1.0, 1.0, depth], cell)
    idx = np.meshgrid(np.arange(g.nx), np.arange(g.ny), indexing="ij")
    x = (idx[0] + 0.5) * g.hx
    y = (idx[1] + 0.5) * g.hy
    block = (x < 0.4) & (y < 0.8)
    cells = np.where(block[:, :, None], FLUID, AIR).astype(np.int8)
    cells = np.broadcast_to(cells, (g.nx, g.ny, g.nz)).copy()
    return g, cells


def right_hand_side(g, cells, kind: str, rng):
    """b = -div u of the faces after a step of gravity, or of random faces; walls at 0."""
    if kind == "gravity":
        u = np.zeros(g.face_shape(0))
        v = np.full(g.face_shape(1), -DT * GRAVITY)
        w = np.zeros(g.face_shape(2))
    else:
        u, v, w = (rng.normal(0.0, 1.0, g.face_shape(a)) for a in range(3))
    u[PAD, :, :] = u[PAD + g.nx, :, :] = 0.0
    v[:, PAD, :] = v[:, PAD + g.ny, :] = 0.0
    w[:, :, PAD] = w[:, :, PAD + g.nz] = 0.0
    div = np.zeros((g.nx, g.ny, g.nz))
    divergence(u, v, w, g, div)
    return np.where(cells == FLUID, -div, 0.0)


def assemble(g, cells):
    """The system as a CSR matrix over the fluid cells (C order) and their mask."""
    fluid = cells == FLUID
    n = int(fluid.sum())
    index = np.full(cells.shape, -1, dtype=np.int64)
    index[fluid] = np.arange(n)
    lab = np.pad(cells, 1, constant_values=SOLID)
    idp = np.pad(index, 1, constant_values=-1)
    diag = np.zeros(cells.shape)
    rows, cols, vals = [], [], []
    for axis, h in enumerate((g.hx, g.hy, g.hz)):
        for step in (-1, 1):
            sl = [slice(1, -1)] * 3
            sl[axis] = slice(1 + step, lab.shape[axis] - 1 + step)
            nb, nb_index = lab[tuple(sl)], idp[tuple(sl)]
            diag += np.where(fluid & (nb != SOLID), 1.0 / h**2, 0.0)
            both = fluid & (nb == FLUID)
            rows.append(index[both])
            cols.append(nb_index[both])
            vals.append(np.full(int(both.sum()), -1.0 / h**2))
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(diag[fluid])
    a = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    return a, fluid


class _ReachedError(Exception):
    """Raised by the library CG's callback when the true residual reaches the tolerance."""


def library_cg(a, b, tol, make_precon):
    """SciPy's CG with the preconditioner ``make_precon(a)`` builds (None: none), stopped on
    max |b - A x| <= tol; returns (x, iterations, setup seconds)."""
    t = time.perf_counter()
    m = make_precon(a) if make_precon is not None else None
    setup = time.perf_counter() - t
    state = {"it": 0, "x": None}

    def check(x):
        state["it"] += 1
        if np.abs(b - a @ x).max() <= tol:
            state["x"] = x.copy()
            raise _ReachedError

    try:
        x, _ = spla.cg(a, b, rtol=0.0, atol=0.0, maxiter=MAX_ITER, M=m, callback=check)
    except _ReachedError:
        x = state["x"]
    return x, state["it"], setup


def _jacobi(a):
    d = 1.0 / a.diagonal()
    return spla.LinearOperator(a.shape, matvec=lambda r: d * r)


def _ilu(a):
    # SuperLU's ILU at its defaults (drop_tol 1e-4, fill_factor 10) is too poor here (M^-1 A
    # x is 80% off x at 50k: CG does not converge in 5,000 iterations); with these it is a
    # nearly complete LU (~50 times A's nonzeros)
    ilu = spla.spilu(a.tocsc(), drop_tol=1e-6, fill_factor=100)
    return spla.LinearOperator(a.shape, matvec=ilu.solve)


def _sa(a):
    return pyamg.smoothed_aggregation_solver(a, symmetry="symmetric").aspreconditioner()


def _rs(a):
    return pyamg.ruge_stuben_solver(a).aspreconditioner()


def solvers(g, cells, a, fluid):
    """(name, solve(b3, bvec, tol) -> (q vector, iterations, setup seconds or None))."""

    def ours(fn):
        def solve(b3, bvec, tol):
            q, report = fn(cells, g, b3, tol=tol, max_iter=MAX_ITER)
            return q[fluid], report.iterations, None

        return solve

    def library(make):
        def solve(b3, bvec, tol):
            return library_cg(a, bvec, tol, make)

        return solve

    out = [
        ("MIC(0)-PCG (projection)", ours(solve_poisson)),
        ("MG-PCG (multigrid)", ours(solve_poisson_mg)),
        ("scipy cg, none", library(None)),
        ("scipy cg, Jacobi", library(_jacobi)),
        ("scipy cg, spilu 1e-6/100", library(_ilu)),
    ]
    if pyamg is not None:
        out.append(("scipy cg, pyamg SA V", library(_sa)))
        out.append(("scipy cg, pyamg RS V", library(_rs)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="50000,200000")
    ap.add_argument("--tols", default="1e-4,1e-6")
    ap.add_argument("--rhs", default="gravity,random")
    ap.add_argument("--depth", type=float, default=0.4)
    args = ap.parse_args()
    tols = [float(t) for t in args.tols.split(",")]
    rng = np.random.default_rng(0)
    print(f"pyamg {pyamg.__version__ if pyamg else 'not installed'}; {os.cpu_count()} CPUs")
    for n in parse_sizes(args.sizes):
        g, cells = dam_break(n, args.depth)
        a, fluid = assemble(g, cells)
        print(
            f"\n{n} particles: {g.nx} x {g.ny} x {g.nz} cells of {g.hx * 1e3:.1f} mm, "
            f"{a.shape[0]} fluid"
        )
        for kind in args.rhs.split(","):
            b3 = right_hand_side(g, cells, kind, rng)
            bvec = b3[fluid]
            print(f"  rhs {kind}: max |b| {np.abs(bvec).max():.3g} 1/s")
            print(
                f"    {'solver':<26}{'tol':>7}{'iters':>7}{'max|b-Aq|':>11}"
                f"{'ms/solve':>10}{'setup ms':>10}{'load':>6}"
            )
            for name, solve in solvers(g, cells, a, fluid):
                for tol in tols:
                    solve(b3, bvec, tol)  # the warm-up: Numba's compile or cache load
                    best = np.inf
                    for _ in range(3):
                        t = time.perf_counter()
                        q, iterations, setup = solve(b3, bvec, tol)
                        best = min(best, time.perf_counter() - t)
                    res = np.abs(bvec - a @ q).max()
                    load = os.getloadavg()[0]
                    setup_ms = "" if setup is None else f"{1e3 * setup:.1f}"
                    print(
                        f"    {name:<26}{tol:>7.0e}{iterations:>7}{res:>11.2e}"
                        f"{1e3 * best:>10.1f}{setup_ms:>10}{load:>6.2f}"
                    )


if __name__ == "__main__":
    main()
