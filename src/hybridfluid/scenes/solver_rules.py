"""What a scene asks of its solver, in one place: the smoothing length a scene gets and
the range it must lie in, the kernel the particle mass is summed with, the neighbour grids
and boundary particles the memory estimate counts, and the geometry (obstacles, periodic
axes) only some solvers run. Each answer comes from the solver's class
(:class:`hybridfluid.solver.base.Solver`), none from its name.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..solver import SOLVERS, solver_class
from .model import Scene, SceneError

H_OVER_SPACING = (1.2, 5.0)
"""The smoothing lengths that work, in particle spacings (below, a particle has almost no
neighbours; above, the neighbour count and the cost explode): checked by ``resolve`` before the
lattice sums, whose lattice grows as (h / spacing)^3, and by ``Simulation.set_params`` for a
live change (:func:`h_over_spacing_problem`)."""


def smoothing_length_per_spacing(solver: str) -> float:
    """The smoothing length a scene gets where it sets none, in particle spacings (the
    solver's ``h_over_spacing``: 3 for the accurate solver, 2 for WCSPH and PBF)."""
    return solver_class(solver).h_over_spacing


def h_over_spacing_problem(h: float, s: float, margin: float = 1.0) -> str | None:
    """What is wrong with a smoothing length ``h`` at particle spacing ``s`` (outside
    H_OVER_SPACING, widened by ``margin``), or None: the one check of the loader (before a
    lattice sum of (2 h/s + 1)^3 points is built) and of ``Simulation.set_params``."""
    lo, hi = H_OVER_SPACING
    ratio = h / s
    if lo / margin <= ratio <= hi * margin:
        return None
    return (
        f"smoothing_length = {h:.4g} m is {ratio:.3g} x the particle spacing {s:.4g} m; it "
        f"must be {lo:g} to {hi:g} x the spacing ({lo * s:.4g} to {hi * s:.4g} m)"
    )


def _check_h_over_spacing(where: str, h: float, s: float, margin: float = 1.0) -> None:
    problem = h_over_spacing_problem(h, s, margin)
    if problem is not None:
        raise SceneError(f"{where}: {problem}")


def geometry_problem(scene: Scene, params: dict[str, Any]) -> str | None:
    """What keeps solver ``params["solver"]`` from running the scene's obstacles and
    periodic axes (its class's ``obstacles`` and ``periodic``; obstacles run as boundary
    particles need boundary = 'particles'), or None: the check of the loader and of a live
    solver switch (``Simulation.set_params``)."""
    cls = solver_class(params["solver"])
    name = params["solver"]
    if scene.obstacles and not cls.obstacles:
        able = " or ".join(repr(n) for n, c in SOLVERS.items() if c.obstacles)
        return f"scene {scene.name!r} has obstacles: they need solver = {able}, not {name!r}"
    if any(scene.periodic) and not cls.periodic:
        able = " or ".join(repr(n) for n, c in SOLVERS.items() if c.periodic)
        return f"scene {scene.name!r} has periodic axes: they need solver = {able}, not {name!r}"
    if scene.obstacles and cls.obstacles == "particles" and not uses_boundary_particles(params):
        return (
            f"scene {scene.name!r} has obstacles: solver {name!r} runs them as boundary "
            f"particles, which need boundary = 'particles', not {params['boundary']!r}"
        )
    return None


def _check_geometry(scene: Scene, params: dict[str, Any]) -> None:
    """:func:`geometry_problem` as a SceneError."""
    problem = geometry_problem(scene, params)
    if problem is not None:
        raise SceneError(problem)


def density_kernel(solver: str) -> str:
    """The kernel a solver sums density with, as :func:`~hybridfluid.kernels.lattice_kernel_sum`
    names it: 'wendland' for the accurate solver, 'poly6' (the deck's) for the others."""
    return solver_class(solver).density_kernel


def uses_boundary_particles(params: dict[str, Any]) -> bool:
    """Whether a scene with these parameter values has boundary particles (solver
    'accurate' with boundary 'particles')."""
    return solver_class(params["solver"]).boundary_particles(params)


def grid_cells(solver: str, lo: np.ndarray, hi: np.ndarray, h: float) -> int:
    """The cells of the neighbour grids a solver builds over the box ``lo``..``hi``: for the
    accurate solver cells h/2 wide reaching h beyond the walls, for fluid and boundary
    particles each; for the others one grid of cells h wide."""
    return solver_class(solver).grid_cells(lo, hi, h)
