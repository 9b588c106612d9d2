"""Position Based Fluids (Macklin & Müller 2013, "Position Based Fluids", ACM TOG 32(4)):
incompressibility as a density constraint C_i = rho_i/rho0 - 1 projected on the predicted
positions, so the step is not limited by a sound speed.

One substep is ``predict -> bin x* -> pbf_iterations x (lambda -> delta_p) -> velocity
(XSPH, vorticity)``. ``solver.py``: the solver (its refusals, step limits, the shortened
step's relaxation); ``consts.py``: its record; ``numba.py``, ``warp.py``: its kernels per
backend (the formulas are in :mod:`.numba`'s docstring).
"""

from __future__ import annotations

from .solver import (
    MAX_MACH,
    MAX_MOVE,
    MAX_RELAXATION,
    MAX_SCORR_AT_SPACING,
    NULL_STEP,
    PBF,
    full_neighbourhood_gradient2,
)

__all__ = [
    "MAX_MACH",
    "MAX_MOVE",
    "MAX_RELAXATION",
    "MAX_SCORR_AT_SPACING",
    "NULL_STEP",
    "PBF",
    "full_neighbourhood_gradient2",
]
