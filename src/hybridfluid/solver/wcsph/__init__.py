"""Weakly-compressible SPH with the forces of Müller, Charypar & Gross 2003 ("Particle-Based
Fluid Simulation for Interactive Applications", SCA 2003): the deck's model, done right.

One substep is ``bin -> density -> wall density -> pressure -> forces -> wall pressure ->
time_step -> integrate``: poly6 density, spiky pressure gradient, the viscosity Laplacian,
an ideal-gas or Tait equation of state, the walls as fluid (:mod:`hybridfluid.walls`) plus
a penalty, symplectic Euler. ``solver.py``: the solver; ``consts.py``: its records;
``numba.py``, ``warp.py``: its kernels per backend.
"""

from __future__ import annotations

from .solver import WCSPH

__all__ = ["WCSPH"]
