"""FLIP/APIC on a MAC grid: the particle-grid hybrid (``solver = "flip"``).

The method: particles carry the fluid (velocity and, for APIC, an affine matrix: Jiang,
Schroeder, Selle, Teran & Stomakhin 2015, "The affine particle-in-cell method", ACM TOG
34(4)); a staggered MAC grid solves it (Harlow & Welch 1965; FLIP/PIC blending: Zhu &
Bridson 2005, "Animating sand as a fluid", ACM TOG 24(3)). Each substep transfers the
particles' velocity to the grid, adds gravity, makes it divergence-free with the free
surface between cells (ghost fluid: Gibou, Fedkiw, Cheng & Kang 2002; Enright, Nguyen,
Gibou & Fedkiw 2003) by a multigrid-preconditioned conjugate gradient (McAdams, Sifakis &
Teran 2010), extends it into air, transfers it back and moves the particles through it
(RK2), then moves them toward the rest density against FLIP's volume drift (after
Kugelstadt, Longva, Thuerey & Bender 2019).

- ``solver.py``: the solver class (:class:`FLIP`), its step limits in cells, the carried
  affine matrices, the pressure solves' record;
- ``numba.py``: the transfers (the counting sort by cell, APIC's particle-to-grid as a
  serial scatter or a parallel gather, the same bits; grid-to-particle) and the ``Stages``
  over the Numba backend's buffers;
- ``step.py``: :class:`~.step.Pipeline`, one substep's stages on float64 arrays, timed;
- ``mac.py``: the MAC grid over the box;
- ``projection.py``: cell marking, the ghost fluid, the Poisson system, MIC(0)-PCG and the
  velocity update; ``multigrid.py``: the multigrid-preconditioned CG (the default);
- ``advection.py``: extrapolation into air, ghost nodes, trilinear sampling, RK2;
- ``volume.py``: the density on the grid, the volume correction, fields to particles;
- ``solids.py``: obstacles as solid cells and the push out of them;
- ``surface.py``: the union-of-spheres level set (measured against the density surface the
  solver uses: see :data:`~.step.SURFACES`).

- ``warp.py``: the Warp backend's kernels of the whole substep (float32; P2G by atomics, the
  pressure solve by ``warp.optim.linear.cg`` with a Jacobi preconditioner on a
  ``warp.sparse`` matrix), checked against the Numba stages on Warp's CPU device
  (``tests/test_flip_warp.py``).

Not built: periodic axes, viscosity (the fluid is inviscid; walls are free-slip).
"""

from __future__ import annotations

from .mac import PAD, MacGrid, mac_grid
from .solver import FLIP, FlipLimits, PressureSolves, flip_step_limits

__all__ = ["FLIP", "FlipLimits", "PAD", "MacGrid", "PressureSolves", "flip_step_limits", "mac_grid"]
