"""The accurate weakly-compressible solver, the WCSPH of the validation cases: Wendland C2
(Wendland 1995) at 3 spacings, summed density, boundary particles of Adami, Hu & Adams 2012
("A generalized wall boundary condition for smoothed particle hydrodynamics", J. Comput.
Phys. 231), artificial (Monaghan 1992), laminar (Morris, Fox & Zhu 1997) or the deck's
viscosity, periodic axes, obstacles.

``solver.py``: the solver (the full account of the model is its docstring); ``consts.py``:
its records; ``numba.py`` and ``warp.py``: its kernels on each backend.
"""

from __future__ import annotations

from .solver import Accurate, accurate_step_limits

__all__ = ["Accurate", "accurate_step_limits"]
