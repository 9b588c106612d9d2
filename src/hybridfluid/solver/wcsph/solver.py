"""The WCSPH solver: the sequence of one substep, its constants, its step limits and its
blow-up advice (the method: :mod:`hybridfluid.solver.wcsph`)."""

from __future__ import annotations

import math

import numpy as np

from ...kernels import (
    poly6_coefficient,
    spiky_gradient_coefficient,
    viscosity_laplacian_coefficient,
)
from ...params import FluidParams
from ..base import SolverDefaults, stages
from ..timestep import (
    Substep,
    SubstepResult,
    explicit_likely_cause,
    sound_speed,
    step_limits,
    wall_stiffness,
)
from . import consts as k

__all__ = ["SubstepResult", "WCSPH"]


class WCSPH(SolverDefaults):
    """The weakly-compressible solver over one backend."""

    name = "wcsph"

    def __init__(self, backend, params: FluidParams | None = None, geometry=None) -> None:
        # params, geometry: the solvers' common signature; WCSPH needs neither (its walls
        # are the box's; scenes with obstacles or periodic axes are refused before it)
        self.backend = backend
        self.stages = stages(WCSPH, backend)
        self._consts_key: tuple | None = None
        self._consts: tuple | None = None

    def _constants(self, params: FluidParams, lo: np.ndarray, hi: np.ndarray):
        key = (params, tuple(lo), tuple(hi))
        if key == self._consts_key:
            return self._consts
        f = self.backend.f
        h = params.smoothing_length
        m = params.particle_mass
        dens = k.DensityConsts(inv_h2=f(1.0 / (h * h)), m_poly6=f(m * poly6_coefficient(h) * h**6))
        gx, gy, gz = params.gravity
        force = k.ForceConsts(
            inv_h2=f(1.0 / (h * h)),
            r_min2=f(1e-12),
            m_spiky=f(m * spiky_gradient_coefficient(h) * h),
            mu_m_visc=f(params.viscosity * m * viscosity_laplacian_coefficient(h) * h),
            gx=f(gx),
            gy=f(gy),
            gz=f(gz),
        )
        k_wall = wall_stiffness(params)
        reach = 0.25 * h
        walls = k.WallConsts(
            lo_x=f(lo[0]),
            lo_y=f(lo[1]),
            lo_z=f(lo[2]),
            hi_x=f(hi[0]),
            hi_y=f(hi[1]),
            hi_z=f(hi[2]),
            reach=f(reach),
            stiffness=f(k_wall),
            damping=f(2.0 * params.wall_damping * math.sqrt(k_wall)),
            # a sliver inside the walls: float rounding of lo + margin stays in the box
            margin=f(1e-4 * reach),
        )
        if params.eos == "tait":
            stiffness = params.rest_density * params.sound_speed**2 / 7.0
        else:
            stiffness = params.gas_constant
        self._consts = (dens, force, walls, stiffness)
        self._consts_key = key
        return self._consts

    def substep(self, params: FluidParams, at: Substep) -> SubstepResult:
        """One substep (bin, density, walls, pressure, forces, the step, integrate)."""
        lo, hi, spacing, vmax, max_dt = at.lo, at.hi, at.spacing, at.vmax, at.max_dt
        b, st = self.backend, self.stages
        dens, force, walls, stiffness = self._constants(params, lo, hi)
        b.bin(params.smoothing_length, lo, hi)
        h, rho0 = params.smoothing_length, params.rest_density
        st.density(dens)
        st.wall_density(lo, hi, h, rho0, spacing)
        b.pressure(params.eos, rho0, stiffness, params.clamp_pressure)
        st.forces(force)
        st.wall_pressure(lo, hi, h, rho0, spacing)
        limits = step_limits(params, vmax, math.sqrt(b.max_accel2()))
        dt = min(limits.dt, max_dt)
        vmax2, bad = st.integrate(dt, walls, params.max_speed)
        return SubstepResult(dt=dt, limits=limits, vmax=math.sqrt(vmax2), bad=bad)

    def likely_cause(self, params: FluidParams, dt: float, limits, recent: list[str]) -> str:
        """The limit the step passed, or the recent change (see
        :func:`~hybridfluid.solver.timestep.explicit_likely_cause`)."""
        return explicit_likely_cause(params, dt, limits, recent)

    @staticmethod
    def describe(params: FluidParams) -> str:
        """One line on the model in use."""
        return (
            f"WCSPH, {params.eos} EOS (c = {sound_speed(params):.3g} m/s), "
            f"h = {params.smoothing_length:.4g} m, mu = {params.viscosity:g} Pa s"
        )
