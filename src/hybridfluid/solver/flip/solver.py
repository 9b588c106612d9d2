"""The FLIP/APIC solver: its parameters' checks, its step limits, the carried affine
matrices, the pressure solves' record and the sequence of one substep over the backend's
buffers (the method: :mod:`hybridfluid.solver.flip`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...params import FluidParams, ParamError
from ..base import Geometry, SolverDefaults, stages
from ..timestep import Substep, SubstepResult, landing_step
from .mac import MacGrid, mac_grid
from .projection import SolveReport

__all__ = ["FLIP", "FlipLimits", "PressureSolves", "flip_step_limits"]


@dataclass(frozen=True)
class FlipLimits:
    """The FLIP step's limits, s; ``dt`` is the step the solver takes. The pressure solve is
    implicit (no sound speed to resolve): the step is bounded by how far a particle moves,
    in cells, since the grid velocity is extrapolated only a few cells into air."""

    cfl: float
    """flip_cfl cell / |v|max: at the top speed a particle crosses at most flip_cfl cells."""
    force: float
    """sqrt(flip_cfl cell / |g|): from rest, gravity moves a particle at most that far."""
    cap: float
    """flip_time_step."""
    dt: float

    def as_dict(self) -> dict[str, float]:
        """The limits by name."""
        return {"cfl": self.cfl, "force": self.force}


def flip_step_limits(params: FluidParams, vmax: float, cell: float) -> FlipLimits:
    """The FLIP step for the top speed ``vmax`` on cells ``cell`` m wide (the smallest
    side): flip_time_step, capped by the CFL limits."""
    cfl = params.flip_cfl
    speed = cfl * cell / vmax if vmax > 0 else math.inf
    g = math.sqrt(sum(c * c for c in params.gravity))
    force = math.sqrt(cfl * cell / g) if g > 0 else math.inf
    cap = params.flip_time_step
    return FlipLimits(speed, force, cap, min(cap, speed, force))


@dataclass
class PressureSolves:
    """What the pressure solves did since the reset: the last one's report, how many ran,
    how many stopped at flip_max_iterations before the tolerance, and the most iterations
    one took."""

    last: SolveReport | None = None
    solves: int = 0
    unconverged: int = 0
    most_iterations: int = 0
    last_volume: SolveReport | None = None
    """The last volume correction's solve (None while the correction is off)."""
    volume_unconverged: int = 0
    """Volume corrections whose solve stopped at flip_max_iterations."""

    def add(self, report: SolveReport, volume: SolveReport | None = None) -> None:
        """Count one substep's pressure solve and its volume correction's."""
        self.last = report
        self.solves += 1
        self.unconverged += not report.converged
        self.most_iterations = max(self.most_iterations, report.iterations)
        if volume is not None:
            self.last_volume = volume
            self.volume_unconverged += not volume.converged


class FLIP(SolverDefaults):
    """The FLIP/APIC solver over one backend (Numba: ``solver/flip/numba.py``; Warp:
    ``solver/flip/warp.py``)."""

    name = "flip"
    backends = ("numba", "warp")
    obstacles = "cells"

    def __init__(self, backend, params: FluidParams, geometry: Geometry | None = None) -> None:
        self.backend = backend
        self.geometry = geometry or Geometry(np.zeros((0, 3)))
        self.stages = stages(FLIP, backend, self.geometry)
        n = backend.n
        self._affine = np.zeros((3, 3, n))
        """APIC's affine matrices by particle (row a: component a's affine vector), as of
        the last kept call."""
        self._work: np.ndarray | None = None
        """The affine matrices of the backend's current buffers, in their order."""
        self.cell = params.flip_cell
        """The cell size in initial spacings (fixed at the reset, as the grid)."""
        self._grid_key: tuple | None = None
        self._grid: MacGrid | None = None
        self.pressure_solve = PressureSolves()

    def grid(self, lo: np.ndarray, hi: np.ndarray, spacing: float) -> MacGrid:
        """The MAC grid over the box, cells ``flip_cell`` spacings wide."""
        key = (tuple(lo), tuple(hi), spacing)
        if key != self._grid_key:
            self._grid = mac_grid(lo, hi, self.cell * spacing)
            self._grid_key = key
        return self._grid

    def substep(self, params: FluidParams, at: Substep) -> SubstepResult:
        """One substep: the step from the limits, then the grid stages on the backend's
        buffers (see :mod:`hybridfluid.solver.flip.step`)."""
        g = self.grid(at.lo, at.hi, at.spacing)
        limits = flip_step_limits(params, at.vmax, min(g.hx, g.hy, g.hz))
        dt = landing_step(limits.dt, at.max_dt)
        first = self.backend.cur is None
        affine = self._affine if first else self._work
        out = self.stages.substep(params, g, dt, affine, at.spacing)
        self._work = out.aff
        self.pressure_solve.add(out.report, out.volume)
        vmax2, bad = self.backend.speed_check(params.max_speed)
        return SubstepResult(dt=dt, limits=limits, vmax=math.sqrt(vmax2), bad=bad)

    def end_step(self, kept: bool) -> None:
        """Keep the affine matrices of a kept call (by particle), drop a dropped one's."""
        if kept and self._work is not None:
            self._affine[:, :, self.stages.ids] = self._work
        self._work = None

    def carried(self) -> dict[str, np.ndarray]:
        """APIC's affine matrices, (3, 3, N) by particle."""
        return {"affine": self._affine}

    def carry(self, arrays: dict[str, np.ndarray]) -> None:
        """Take back the affine matrices of a checkpoint (shape checked)."""
        if "affine" in arrays:
            a = np.asarray(arrays["affine"], dtype=np.float64)
            if a.shape != self._affine.shape:
                raise ValueError(
                    f"the checkpoint's affine matrices have shape {a.shape}; this simulation "
                    f"needs {self._affine.shape}"
                )
            self._affine[...] = a

    def check_params(self, params: FluidParams) -> None:
        """flip_cell fixes the grid at the reset: a change to it waits for one."""
        if params.flip_cell != self.cell:
            raise ParamError(
                f"flip_cell cannot change while the simulation runs (the grid is built at "
                f"the reset with {self.cell:g} spacings); set it in the scene and reset"
            )

    def likely_cause(self, params: FluidParams, dt: float, limits, recent: list[str]) -> str:
        """The pressure solve is implicit: a solve that did not converge, a recent change,
        or a particle pushed past max_speed."""
        reasons = list(recent)
        last = self.pressure_solve.last
        if last is not None and not last.converged:
            reasons.append(
                f"the last pressure solve stopped at {last.iterations} iterations with a "
                f"divergence of {last.residual:.3g} 1/s above flip_tolerance = "
                f"{params.flip_tolerance:g}: raise flip_max_iterations (now "
                f"{params.flip_max_iterations})"
            )
        reasons.append(
            f"a particle was moved faster than max_speed = {params.max_speed:.3g} m/s in one "
            f"step (dt = {dt:.3g} s): lower flip_time_step or flip_cfl (now {params.flip_cfl:g}), "
            f"or raise max_speed"
        )
        return "; ".join(reasons)

    @staticmethod
    def describe(params: FluidParams) -> str:
        """One line on the model in use."""
        transfer = (
            "APIC" if params.flip_transfer == "apic" else (f"FLIP (blend {params.flip_blend:g})")
        )
        return (
            f"FLIP/APIC hybrid, {transfer} transfer, cells of {params.flip_cell:g} spacings, "
            f"dt <= {params.flip_time_step:.3g} s (CFL {params.flip_cfl:g} cells), pressure "
            f"tolerance {params.flip_tolerance:g} 1/s"
        )
