"""Time-step limits: of the explicit WCSPH step (a pure function of the parameters and the
current top speed and acceleration) and of the PBF step (time_step, capped so that no
particle moves more than a fraction of h per step)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..params import FluidParams

__all__ = [
    "PBFLimits",
    "StepLimits",
    "Substep",
    "SubstepResult",
    "explicit_likely_cause",
    "landing_step",
    "limits_from",
    "pbf_step_limits",
    "sound_speed",
    "step_limits",
    "wall_stiffness",
]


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
    return limits_from(params, acoustic, force, viscous, wall)


def limits_from(
    params: FluidParams, acoustic: float, force: float, viscous: float, wall: float
) -> StepLimits:
    """The step of a WCSPH-type solver from its limits: time_step when ``time_stepping``
    is 'fixed', else the smallest limit, capped by time_step."""
    if params.time_stepping == "fixed":
        dt = params.time_step
    else:
        dt = min(params.time_step, acoustic, force, viscous, wall)
    return StepLimits(acoustic, force, viscous, wall, params.time_step, dt)


@dataclass(frozen=True)
class PBFLimits:
    """The PBF step's limits, s; ``dt`` is the step the solver takes. Position Based Fluids
    is stable at any step (the constraint is projected, not integrated); these caps keep
    neighbourhoods valid: the neighbours are found once per step at the predicted
    positions, so a particle must not cross more than a fraction of h in one step."""

    cfl: float
    """cfl h / |v|max: at the top speed a particle moves at most cfl_number h."""
    force: float
    """sqrt(cfl h / |g|): from rest, gravity moves a particle at most cfl_number h."""
    cap: float
    """time_step."""
    dt: float

    def as_dict(self) -> dict[str, float]:
        """The limits by name."""
        return {"cfl": self.cfl, "force": self.force}


def pbf_step_limits(params: FluidParams, vmax: float) -> PBFLimits:
    """The PBF step for the current top speed ``vmax``: time_step, capped by the CFL limits."""
    h = params.smoothing_length
    cfl = params.cfl_number
    speed = cfl * h / vmax if vmax > 0 else math.inf
    g = math.sqrt(sum(c * c for c in params.gravity))
    force = math.sqrt(cfl * h / g) if g > 0 else math.inf
    return PBFLimits(speed, force, params.time_step, min(params.time_step, speed, force))


def landing_step(dt: float, max_dt: float) -> float:
    """The step to take with ``max_dt`` left until a requested time: the rest split into
    equal steps of at most ``dt`` (to a relative 1e-9), so no sliver of a step is left for
    the last one. PBF needs this: its v = (x* - x) / dt turns the small position
    correction of a sliver step into a large speed."""
    if not math.isfinite(max_dt) or max_dt <= dt:
        return min(dt, max_dt)
    return max_dt / max(1, math.ceil(max_dt / dt - 1e-9))


@dataclass(frozen=True)
class Substep:
    """What a solver's substep is given besides the parameters: the box (``lo``, ``hi``,
    (3,) m), the top speed before it (``vmax``, m/s), the most it may step (``max_dt``, s:
    the time left until a requested time) and the initial particle spacing (``spacing``,
    m: the walls are summed as a lattice of it)."""

    lo: np.ndarray
    hi: np.ndarray
    vmax: float
    max_dt: float
    spacing: float


@dataclass(frozen=True)
class SubstepResult:
    """What one substep did: its time step and limits, the top speed after it, and how many
    particles went non-finite or past the speed limit (0 unless it blew up)."""

    dt: float
    limits: StepLimits | PBFLimits
    vmax: float
    bad: int


def explicit_likely_cause(
    params: FluidParams, dt: float, limits: StepLimits, recent: list[str]
) -> str:
    """What most likely made an explicit (WCSPH-type) step unstable: the limit the step
    passed (acoustic, viscous, wall), the ``recent`` parameter change (in words), a high
    cfl_number; else the stiffness or the step in general."""
    reasons = []
    cfl = params.cfl_number
    c = sound_speed(params)
    stiff_name = "sound_speed" if params.eos == "tait" else "gas_constant"
    ratios = {
        "acoustic": dt / (limits.acoustic / cfl),
        "viscous": dt / (limits.viscous / cfl),
        "wall": dt / (limits.wall / cfl),
    }
    worst = max(ratios, key=ratios.get)
    if ratios[worst] > 1.0:
        advice = {
            "acoustic": f"time step too large for the fluid's stiffness (c = {c:.3g} m/s): "
            f"lower time_step or {stiff_name}",
            "viscous": "viscosity too high for the time step: lower viscosity or time_step",
            "wall": "wall_stiffness too high for the time step: lower wall_stiffness or time_step",
        }[worst]
        mode = "" if params.time_stepping == "cfl" else ", or use time_stepping = 'cfl'"
        reasons.append(
            f"{advice}{mode} (dt = {dt:.3g} s is {ratios[worst]:.1f} x the {worst} limit)"
        )
    reasons.extend(recent)
    if cfl > 0.6:
        reasons.append(f"cfl_number = {cfl:g} is high: try 0.4 or less")
    if not reasons:
        reasons.append(
            f"{stiff_name} too high or time step too large for this flow: lower cfl_number "
            f"(now {cfl:g}) or time_step"
        )
    return "; ".join(reasons)
