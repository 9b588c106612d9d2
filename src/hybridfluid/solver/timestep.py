"""Stable time-step limits of the explicit WCSPH step (a pure function of the parameters
and the current top speed and acceleration)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..params import FluidParams

__all__ = ["StepLimits", "sound_speed", "step_limits", "wall_stiffness"]


def sound_speed(params: FluidParams) -> float:
    """Speed of sound of the equation of state: c0 for 'tait', sqrt(k) for 'ideal'
    (dp/drho = k)."""
    if params.eos == "tait":
        return params.sound_speed
    return math.sqrt(params.gas_constant)


def wall_stiffness(params: FluidParams) -> float:
    """Wall penalty stiffness K = wall_stiffness c^2 / h^2, 1/s^2."""
    c = sound_speed(params)
    return params.wall_stiffness * c * c / (params.smoothing_length**2)


@dataclass(frozen=True)
class StepLimits:
    """The largest stable steps, s, by cause; ``dt`` is the step the solver takes."""

    acoustic: float
    """cfl h / (c + |v|max): a pressure wave crosses at most a fraction of h per step."""
    force: float
    """0.25 sqrt(h / |a|max): no particle moves more than a fraction of h by acceleration."""
    viscous: float
    """cfl h^2 rho0 / (15 mu): explicit diffusion stays stable."""
    wall: float
    """cfl / sqrt(K): the wall spring is resolved."""
    cap: float
    """time_step (the fixed step, or the cap of the CFL step)."""
    dt: float

    def as_dict(self) -> dict[str, float]:
        """The limits by name."""
        return {
            "acoustic": self.acoustic,
            "force": self.force,
            "viscous": self.viscous,
            "wall": self.wall,
        }


def step_limits(params: FluidParams, vmax: float, amax: float) -> StepLimits:
    """The stability limits for the current top speed ``vmax`` and acceleration ``amax``."""
    h = params.smoothing_length
    cfl = params.cfl_number
    c = sound_speed(params)
    acoustic = cfl * h / (c + vmax)
    force = 0.25 * math.sqrt(h / amax) if amax > 0 else math.inf
    nu = params.viscosity / params.rest_density
    viscous = cfl * h * h / (15.0 * nu) if nu > 0 else math.inf
    k_wall = wall_stiffness(params)
    wall = cfl / math.sqrt(k_wall) if k_wall > 0 else math.inf
    if params.time_stepping == "fixed":
        dt = params.time_step
    else:
        dt = min(params.time_step, acoustic, force, viscous, wall)
    return StepLimits(acoustic, force, viscous, wall, params.time_step, dt)
