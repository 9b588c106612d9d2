"""The accurate weakly-compressible solver: the WCSPH of the validation cases.

One substep is ``bin -> density -> pressure -> boundary -> forces -> time_step ->
integrate``:

- **kernel**: Wendland C2 with support radius h = 3 particle spacings (~110 neighbours), for
  density and pressure gradient alike. Its lattice sums are near their continuum values
  (first moment of the gradient 1.0006 at 3 spacings; the deck's spiky kernel at 2 spacings:
  0.956), which a pressure field balancing gravity needs: with the deck's kernels a settled
  column reads 1.12 rho g H at its floor.
- **density**: summed (not integrated by the continuity equation) over fluid and boundary
  particles, so it is a kernel average of the particles' positions at every step: no drift
  to correct, no density diffusion (delta-SPH) needed for a smooth pressure field (the
  validation's hydrostatic case reports the pressure noise).
- **pressure**: the scene's equation of state (Tait by default; ``eos``), clamped at 0 where
  ``clamp_pressure`` (free-surface particles read low density for want of neighbours).
- **boundary**: ``boundary = 'particles'``: layers of boundary particles beyond the walls
  and inside obstacles (Adami, Hu & Adams 2012): each step their pressure is extrapolated
  from the fluid around them, hydrostatic part included, and their velocity mirrors the
  fluid's (no slip). Chosen over Akinci et al. 2012 because it gives the wall the fluid's
  own pressure field (what the hydrostatic and Poiseuille cases check: Akinci's boundary
  volumes mirror each particle's own pressure and have no no-slip condition) and needs no
  per-particle volume beyond the lattice's. ``boundary = 'walls'``: the deck's wall force
  alone (a penalty within h/4 of a wall), for comparison.
- **viscosity** by ``viscosity_model``: 'artificial' (Monaghan 1992), 'laminar' (Morris,
  Fox & Zhu 1997), 'laplacian' (the deck's).
- **time step**: CFL, on h/2 (the usual smoothing length of Wendland kernels):
  ``cfl (h/2)/(c + |v|max)``, ``0.25 sqrt((h/2)/|a|max)``, ``0.125 (h/2)^2/nu`` for the
  physical viscosities, capped by ``time_step``.
- **integrate**: symplectic Euler; periodic axes wrap; other axes clamp into the box; a
  particle inside an obstacle is put back on its surface (the no-leak guarantee).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ...grid import make_grid
from ...kernels import viscosity_laplacian_coefficient, wendland_coefficient
from ...params import FluidParams, ParamError
from ..base import Geometry, SolverDefaults, stages
from ..timestep import (
    StepLimits,
    Substep,
    SubstepResult,
    explicit_likely_cause,
    limits_from,
    sound_speed,
    wall_stiffness,
)
from .consts import (
    REACH,
    VISC_ARTIFICIAL,
    VISC_LAMINAR,
    VISC_LAPLACIAN,
    AccurateConsts,
    Domain,
    Integration,
)

__all__ = ["Accurate", "accurate_step_limits"]

_VISC = {
    "artificial": VISC_ARTIFICIAL,
    "laminar": VISC_LAMINAR,
    "laplacian": VISC_LAPLACIAN,
}


def accurate_step_limits(params: FluidParams, vmax: float, amax: float) -> StepLimits:
    """The accurate solver's stability limits (on h/2, see the module docstring)."""
    hm = 0.5 * params.smoothing_length
    cfl = params.cfl_number
    c = sound_speed(params)
    acoustic = cfl * hm / (c + vmax)
    force = 0.25 * math.sqrt(hm / amax) if amax > 0 else math.inf
    nu = params.viscosity / params.rest_density
    physical = params.viscosity_model in ("laminar", "laplacian")
    viscous = 0.125 * hm * hm / nu if (physical and nu > 0) else math.inf
    k_wall = wall_stiffness(params) if params.boundary == "walls" else 0.0
    wall = cfl / math.sqrt(k_wall) if k_wall > 0 else math.inf
    return limits_from(params, acoustic, force, viscous, wall)


class Accurate(SolverDefaults):
    """The accurate WCSPH solver (Numba or Warp kernels)."""

    name = "accurate"
    backends = ("numba", "warp")
    density_kernel = "wendland"
    h_over_spacing = 3.0
    obstacles = "particles"
    periodic = True

    def __init__(self, backend, params: FluidParams | None = None, geometry=None) -> None:
        self.geometry = geometry or Geometry(np.zeros((0, 3)))
        self.stages = stages(Accurate, backend, self.geometry.boundary)
        self.backend = backend
        self.guarded = 0
        """Particle-steps in which the wall clamp or an obstacle guard put a particle back
        (the boundary particles' pressure did not hold it), since the start."""
        self._domain_key: tuple | None = None
        self._domain: Domain | None = None
        if params is not None:
            self.check_params(params)

    @classmethod
    def boundary_particles(cls, params: dict[str, Any]) -> bool:
        """Boundary particles beyond the walls and in the obstacles: with boundary =
        'particles'."""
        return params["boundary"] == "particles"

    @classmethod
    def grid_cells(cls, lo: np.ndarray, hi: np.ndarray, h: float) -> int:
        """Cells h/2 wide reaching h beyond the walls, for fluid and boundary particles
        each."""
        return 2 * make_grid(lo - h, hi + h, 0.5 * h).n_cells

    def check_params(self, params: FluidParams) -> None:
        """Refuse (ParamError) a smoothing length the periodic axes cannot hold: at the
        start, and before a live change takes effect."""
        if self.geometry.domain is None:
            return
        lo, hi = (np.asarray(v, dtype=np.float64) for v in self.geometry.domain)
        h = params.smoothing_length
        g_lo, g_hi = self._grid_box(lo, hi, h)
        _check_periodic(make_grid(g_lo, g_hi, h / REACH), self.geometry.periodic, hi - lo, h)

    def likely_cause(self, params: FluidParams, dt: float, limits, recent: list[str]) -> str:
        """The limit the step passed, or the recent change (see
        :func:`~hybridfluid.solver.timestep.explicit_likely_cause`)."""
        return explicit_likely_cause(params, dt, limits, recent)

    def _grid_box(self, lo: np.ndarray, hi: np.ndarray, h: float):
        """The box the neighbour grid covers: h beyond each wall that is not periodic, so
        the boundary particles there lie in their own cells."""
        pad = h * (~self.geometry.periodic)
        return np.asarray(lo, dtype=np.float64) - pad, np.asarray(hi, dtype=np.float64) + pad

    def _domain_of(self, lo: np.ndarray, hi: np.ndarray) -> Domain:
        key = (tuple(lo), tuple(hi))
        if key != self._domain_key:
            geo = self.geometry
            lo = np.asarray(lo, dtype=np.float64)
            hi = np.asarray(hi, dtype=np.float64)
            self._domain = Domain(lo, hi, hi - lo, geo.periodic, geo.boxes, geo.spheres)
            self._domain_key = key
        return self._domain

    def _constants(self, params: FluidParams) -> AccurateConsts:
        h = params.smoothing_length
        c_w = wendland_coefficient(h)
        tait = params.eos == "tait"
        rho0 = params.rest_density
        return AccurateConsts(
            h=float(h),
            inv_h=1.0 / float(h),
            h_m=0.5 * float(h),
            m_w=float(params.particle_mass * c_w),
            model=int(_VISC[params.viscosity_model]),
            alpha_c=float(params.artificial_alpha * sound_speed(params)),
            mu=float(params.viscosity),
            lap_c=float(viscosity_laplacian_coefficient(h) * h / c_w),
            rho0=float(rho0),
            eos_tait=bool(tait),
            stiffness=float(rho0 * params.sound_speed**2 / 7.0 if tait else params.gas_constant),
            clamp=bool(params.clamp_pressure),
            grav=np.array(params.gravity, dtype=np.float64),
        )

    def substep(self, params: FluidParams, at: Substep) -> SubstepResult:
        """One substep (bin, density, pressure, boundary, forces, the step, integrate)."""
        lo, hi, vmax, max_dt = at.lo, at.hi, at.vmax, at.max_dt
        b, st = self.backend, self.stages
        h = params.smoothing_length
        dom = self._domain_of(lo, hi)
        c = self._constants(params)
        g_lo, g_hi = self._grid_box(lo, hi, h)
        b.bin(h / REACH, g_lo, g_hi)
        _check_periodic(b.grid, dom.per, dom.size, h)
        st.density(dom, c)
        b.pressure(params.eos, c.rho0, c.stiffness, params.clamp_pressure)
        st.boundary(dom, c)
        st.forces(dom, c)
        limits = accurate_step_limits(params, vmax, math.sqrt(b.max_accel2()))
        dt = min(limits.dt, max_dt)
        k_wall = wall_stiffness(params) if params.boundary == "walls" else 0.0
        reach = 0.25 * h
        w = Integration(
            reach=float(reach),
            k_wall=float(k_wall),
            damp=float(2.0 * params.wall_damping * math.sqrt(k_wall)),
            margin=float(1e-4 * reach),
            limit2=float(params.max_speed * params.max_speed),
        )
        vmax2, bad, guarded = st.integrate(dt, dom, w)
        self.guarded += guarded
        return SubstepResult(dt=dt, limits=limits, vmax=math.sqrt(vmax2), bad=bad)

    @staticmethod
    def describe(params: FluidParams) -> str:
        """One line on the model in use."""
        visc = params.viscosity_model
        strength = (
            f"alpha = {params.artificial_alpha:g}"
            if visc == "artificial"
            else f"mu = {params.viscosity:g} Pa s"
        )
        return (
            f"accurate WCSPH, {params.eos} EOS (c = {sound_speed(params):.3g} m/s), Wendland "
            f"h = {params.smoothing_length:.4g} m, {visc} viscosity ({strength}), boundary "
            f"{params.boundary}"
        )


def _check_periodic(grid, per: np.ndarray, size: np.ndarray, h: float) -> None:
    """A periodic axis needs 2 REACH + 1 interior cells (of h / REACH): else the scanned
    cells would repeat one (a particle would meet a neighbour twice)."""
    dims = (grid.nx, grid.ny, grid.nz)
    cells = 2 * REACH + 1
    for a in range(3):
        if per[a] and dims[a] - 2 < cells:
            axis = "xyz"[a]
            least = cells / REACH
            raise ParamError(
                f"the periodic axis {axis} is {size[a]:.4g} m long: it must be at least "
                f"{least:g} smoothing lengths ({least * h:.4g} m); lengthen the domain, or "
                f"raise the particle count (smoothing_length is 3 x the spacing)"
            )
