"""FLIP/APIC on a MAC grid (issue 14), **in progress and not registered as a solver**: what
is here are its stages and one substep on plain arrays, each tested on its own.

The method: particles carry the fluid (velocity and, for APIC, an affine matrix: Jiang,
Schroeder, Selle, Teran & Stomakhin 2015, "The affine particle-in-cell method", ACM TOG
34(4)); a staggered MAC grid solves it (Harlow & Welch 1965; FLIP/PIC blending: Zhu &
Bridson 2005, "Animating sand as a fluid", ACM TOG 24(3)). Built so far:

- ``mac.py``: the MAC grid over the box (cells of a given size, faces per axis, padding);
- ``numba.py``: the counting sort of particles by MAC cell, the APIC particle-to-grid
  transfer as a serial *scatter* or a parallel *gather* (each face node sums its particles
  in slot order either way: the same bits, for any thread count; the scatter measured
  8x faster) and the grid-to-particle transfer (velocity and APIC's affine vectors);
- ``projection.py``: cell marking, the divergence, the pressure Poisson system (free
  surface on the air cells, walls as solid faces) solved by MIC(0)-PCG (Bridson 2015), with
  a report of iterations, residual and convergence, and the velocity update;
- ``advection.py``: velocity extrapolation into air (Jacobi sweeps), the ghost nodes
  around the box, trilinear sampling of the faces and the midpoint-rule (RK2) advection
  with a clamp into the box;
- ``step.py``: one substep on plain arrays, the stages in the solver's order (sort, P2G,
  gravity, marking, projection, extrapolation, ghost nodes, G2P, advection).

Still to build (issue 14): the ghost-fluid free surface, the other pressure solvers to
measure against MIC(0) (multigrid-PCG, a library), obstacles as solid cells, the CFL
limit in cells, the volume correction, the speed (86 ms a substep at 50k today), the
solver class and its registration, the Warp kernels, the validation cases.
"""

from __future__ import annotations

from .mac import PAD, MacGrid, mac_grid
from .solver import FLIP, FlipLimits, PressureSolves, flip_step_limits

__all__ = ["FLIP", "FlipLimits", "PAD", "MacGrid", "PressureSolves", "flip_step_limits", "mac_grid"]
