"""The ballistic solver: bin (the backend keeps the particles sorted, as for any method),
then the fall; its step is the scene's time_step."""

from __future__ import annotations

import math

from hybridfluid.params import FluidParams
from hybridfluid.solver.base import SolverDefaults, stages
from hybridfluid.solver.timestep import PBFLimits, Substep, SubstepResult, landing_step

from .consts import BallisticConsts

__all__ = ["Ballistic"]


class Ballistic(SolverDefaults):
    """Gravity and the walls, nothing else."""

    name = "ballistic"
    backends = ("numba",)
    h_over_spacing = 2.5  # not the WCSPH/PBF default: the tests see that scenes ask the class

    def __init__(self, backend, params: FluidParams | None = None, geometry=None) -> None:
        self.backend = backend
        self.stages = stages(Ballistic, backend)

    def substep(self, params: FluidParams, at: Substep) -> SubstepResult:
        f = self.backend.f
        lo, hi = at.lo, at.hi
        dt = landing_step(params.time_step, at.max_dt)
        c = BallisticConsts(
            *(f(g) for g in params.gravity),
            *(f(v) for v in lo),
            *(f(v) for v in hi),
            f(params.max_speed**2),
        )
        self.backend.bin(params.smoothing_length, lo, hi)
        vmax2, bad = self.stages.fall(dt, c)
        limits = PBFLimits(math.inf, math.inf, params.time_step, dt)
        return SubstepResult(dt=dt, limits=limits, vmax=math.sqrt(vmax2), bad=bad)

    def likely_cause(self, params, dt, limits, recent) -> str:
        return "; ".join([*recent, "a ballistic particle passed max_speed"])

    @staticmethod
    def describe(params: FluidParams) -> str:
        return f"ballistic, dt = {params.time_step:.3g} s"
