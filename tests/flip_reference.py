"""The FLIP pressure system assembled independently, cell by cell, as a SciPy sparse matrix:
the reference the solvers' tests (MIC(0), multigrid, solids) compare against."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from hybridfluid.solver.flip.projection import FLUID, SOLID


def poisson_matrix(cells, g, extra=None):
    """(A, fluid): A over the fluid cells in C order (``fluid``, their (i, j, k)), with
    -1/h^2 to each fluid neighbour, a diagonal of 1/h^2 per neighbour in the box and not
    solid (air at q = 0), plus the ghost fluid's ``extra`` diagonal when given."""
    fluid = np.argwhere(cells == FLUID)
    index = {tuple(c): n for n, c in enumerate(fluid)}
    rows, cols, vals = [], [], []
    inv = (1 / g.hx**2, 1 / g.hy**2, 1 / g.hz**2)
    for n, c in enumerate(fluid):
        diag = 0.0 if extra is None else extra[tuple(c)]
        for a in range(3):
            for step in (-1, 1):
                nb = list(c)
                nb[a] += step
                if not 0 <= nb[a] < cells.shape[a] or cells[tuple(nb)] == SOLID:
                    continue
                diag += inv[a]
                if cells[tuple(nb)] == FLUID:
                    rows.append(n)
                    cols.append(index[tuple(nb)])
                    vals.append(-inv[a])
        rows.append(n)
        cols.append(n)
        vals.append(diag)
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(fluid),) * 2), fluid
