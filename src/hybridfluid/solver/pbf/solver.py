"""The PBF solver: the sequence of one substep (predict, bin, the Jacobi projections, the
velocity update), its constants, its step limits, refusals and blow-up advice (the method:
:mod:`hybridfluid.solver.pbf`)."""

from __future__ import annotations

import functools
import math

import numpy as np

from ...kernels import lattice_gradient_sum2, poly6_coefficient, spiky_gradient_coefficient
from ...params import FluidParams, ParamError
from ..base import SolverDefaults, stages
from ..timestep import Substep, SubstepResult, landing_step, pbf_step_limits
from .consts import PBFConsts

__all__ = [
    "MAX_MACH",
    "MAX_MOVE",
    "MAX_RELAXATION",
    "MAX_SCORR_AT_SPACING",
    "NULL_STEP",
    "PBF",
    "full_neighbourhood_gradient2",
]

MAX_MOVE = 0.5
"""The most one projection pass may move a particle, in h. Normal flow needs less than a
third of it (measured: <= 0.16 h a pass in the 20k double dam break's collision, <= 0.12 h
in the dam break); in a strongly compressed, one-sided clump (|g| = 124 m/s^2 slamming the
fluid into a corner, relaxation 0.008) the Jacobi sum of the neighbours' corrections moved
particles by up to 9 h a pass and the step ended at 130 m/s."""


MAX_MACH = 1.0
"""PBF's largest Mach number: a Jacobi projection carries a correction about one
neighbourhood (h) per pass, so the fluid behaves as if its sound speed were
pbf_iterations h / dt. A flow near that speed compresses without bound: measured in the
dam break at 1/120 s (h = 0.031 m, free fall across the box ~6 m/s), 1 projection
(Mach 1.6) ran away, 2 (0.8) and more held (see :meth:`PBF.check_scene`)."""
MAX_SCORR_AT_SPACING = 0.05
"""PBF's artificial pressure s_corr at one particle spacing, as the constraint error whose
lambda it equals: above this it is a repulsion between all nearest neighbours rather than
a short-range guard (the defaults: 0.005; scorr_k 0.5, scorr_dq 0.45, scorr_n 5 gave 0.19
and particles at 115 m/s in a dam break)."""

NULL_STEP = 1e-15
"""s: a step shorter than this changes nothing (at the highest max_speed, 1e6 m/s, a
particle would move 1e-9 m, 1e-4 of the smallest spacing); it only advances the time."""
MAX_RELAXATION = 1e20
"""The largest eps / S0 of a shortened step (:meth:`PBF._shortened`): a step 1e-10 of the
scene's time_step; a shorter one corrects as little, and finitely (no division by zero)."""


@functools.lru_cache(maxsize=64)
def _lattice_gradient_sum2(spacing: float, h: float) -> float:
    return lattice_gradient_sum2(spacing, h)


def full_neighbourhood_gradient2(params: FluidParams, spacing: float) -> float:
    """sum_k |grad_k C_i|^2 of an interior particle of the initial lattice, 1/m^2:
    (m/rho0)^2 sum_j |gradW_spiky(x_j)|^2. The scale of the relaxation eps and of s_corr."""
    m_over_rho0 = params.particle_mass / params.rest_density
    return m_over_rho0**2 * _lattice_gradient_sum2(float(spacing), params.smoothing_length)


class PBF(SolverDefaults):
    """The Position Based Fluids solver over one backend."""

    name = "pbf"

    def __init__(self, backend, params: FluidParams, geometry=None) -> None:
        # geometry: the solvers' common signature; PBF's walls are the box's (scenes with
        # obstacles or periodic axes are refused before it)
        self.backend = backend
        self.stages = stages(PBF, backend)
        self.reference_dt = params.time_step
        """The time step the relaxation is a compliance of (the scene's time_step): a
        shorter step, shortened by the CFL cap, a landing or a lower time_step set live,
        corrects with eps (reference_dt / dt)^2."""
        self._consts_key: tuple | None = None
        self._consts: PBFConsts | None = None

    def _constants(
        self, params: FluidParams, lo: np.ndarray, hi: np.ndarray, spacing: float
    ) -> PBFConsts:
        key = (params, tuple(lo), tuple(hi), spacing)
        if key == self._consts_key:
            return self._consts
        f = self.backend.f
        h = params.smoothing_length
        m = params.particle_mass
        rho0 = params.rest_density
        s0 = full_neighbourhood_gradient2(params, spacing)
        n = params.scorr_n
        # Contact with the walls at the particles' radius (Macklin & Müller 2013, sec. 5):
        # centres stay half a spacing inside, where the lattice starts them and the walls'
        # lattice-summed density is exact. (At the wall plane itself the walls' density
        # barely changes once the fluid above moves down with the particle: the floor layer
        # of a pool sank onto the plane, reading 1.03 rho0.)
        margin = 0.5 * spacing
        gx, gy, gz = params.gravity
        self._consts = PBFConsts(
            inv_h2=f(1.0 / (h * h)),
            r_min2=f(1e-12),
            m_poly6=f(m * poly6_coefficient(h) * h**6),
            k_grad=f(m / rho0 * spiky_gradient_coefficient(h) * h),
            m_grad=f(m * spiky_gradient_coefficient(h) * h),
            rho0=f(rho0),
            inv_rho0=f(1.0 / rho0),
            eps=f(params.pbf_relaxation * s0),
            # s_corr in units of the lambda of a unit constraint error: -1 / (S0 + eps)
            s_corr_k=f(params.scorr_k / (s0 * (1.0 + params.pbf_relaxation))),
            max_move=f(MAX_MOVE * h),
            inv_w_dq=f(1.0 / (1.0 - params.scorr_dq**2) ** 3),
            n_bit0=f(n & 1),
            n_bit1=f((n >> 1) & 1),
            n_bit2=f((n >> 2) & 1),
            n_bit3=f((n >> 3) & 1),
            gx=f(gx),
            gy=f(gy),
            gz=f(gz),
            lo_x=f(lo[0] + margin),
            lo_y=f(lo[1] + margin),
            lo_z=f(lo[2] + margin),
            hi_x=f(hi[0] - margin),
            hi_y=f(hi[1] - margin),
            hi_z=f(hi[2] - margin),
        )
        self._consts_key = key
        return self._consts

    def substep(self, params: FluidParams, at: Substep) -> SubstepResult:
        """One substep; ``vmax`` is the top speed before it, ``max_dt`` the time left until
        a requested time (split into equal steps: :func:`~.timestep.landing_step`),
        ``spacing`` the initial particle spacing (walls and the relaxation's scale)."""
        lo, hi, spacing, vmax, max_dt = at.lo, at.hi, at.spacing, at.vmax, at.max_dt
        b, st = self.backend, self.stages
        limits = pbf_step_limits(params, vmax)
        dt = landing_step(limits.dt, max_dt)
        if dt < NULL_STEP:
            # a landing on a time this close (frame times 1e-308 s apart, say) moves no
            # particle measurably, and its 1/dt^2 (the pressure) overflows: nothing moves
            return SubstepResult(dt=dt, limits=limits, vmax=vmax, bad=0)
        c = self._constants(params, lo, hi, spacing)
        if dt < self.reference_dt:
            c = self._shortened(c, params, dt, spacing)
        h = params.smoothing_length
        st.predict_bin(dt, c, h, lo, hi)
        st.project(c, params.pbf_iterations, dt, lo, hi, h, spacing)
        st.velocity(c, params.xsph_c, params.vorticity_epsilon, dt, lo, hi, h, spacing)
        st.pressure(params.rest_density, dt)
        vmax2, bad = b.speed_check(params.max_speed)
        return SubstepResult(dt=dt, limits=limits, vmax=math.sqrt(vmax2), bad=bad)

    def _shortened(self, c: PBFConsts, params: FluidParams, dt: float, spacing: float) -> PBFConsts:
        """The constants of a step shorter than the reference (shortened by the CFL cap, by a
        landing, or by a lower time_step set live): the relaxation raised so that the step's
        K passes remove g = g0 (dt / reference_dt)^2 of the constraint error, g0 = 1 -
        (r / (1 + r))^K being what a reference step removes (r = pbf_relaxation, one mode of
        a full neighbourhood). Then the fluid responds to a compression C with the same
        acceleration, ~ g0 C / reference_dt^2, whatever the step: a spring of fixed
        stiffness, as XPBD's compliance (Macklin, Müller & Chentanez 2016).

        Why: with eps fixed, the same correction over a shorter step is a larger speed.
        Measured: after the CFL cap shortened the steps of a dam break the speeds ran away
        within 10 steps; a live time_step of 1e-5 s turned the compression left by 1/240 s
        steps into 650 m/s; eps scaled by (reference_dt / dt)^2 alone (a spring whose
        stiffness grows with K / r) released 2 % of compression at 20 m/s with 16 passes at
        r = 0.003. s_corr, in units of lambda, follows."""
        r = params.pbf_relaxation
        k = params.pbf_iterations
        g0 = 1.0 - (r / (1.0 + r)) ** k
        g = g0 * (dt / self.reference_dt) ** 2
        per_pass = -math.expm1(math.log1p(-g) / k)  # 1 - (1 - g)^(1/K), also for tiny g
        # eps / S0; a step so short that g underflows (a landing 1e-308 s away) corrects
        # nothing: the relaxation is capped where the correction is already negligible
        rel = 1.0 / per_pass - 1.0 if per_pass > 1.0 / MAX_RELAXATION else MAX_RELAXATION
        s0 = full_neighbourhood_gradient2(params, spacing)
        f = self.backend.f
        return c._replace(eps=f(rel * s0), s_corr_k=f(params.scorr_k / (s0 * (1.0 + rel))))

    @classmethod
    def check_scene(cls, params: FluidParams, spacing: float, v_fall: float) -> None:
        """Refuse an s_corr that repels all neighbours (:data:`MAX_SCORR_AT_SPACING`) and
        projections too few for the fall across the box (:data:`MAX_MACH`)."""
        h = params.smoothing_length
        w_dq = (1.0 - params.scorr_dq**2) ** 3
        w_s = max(1.0 - (spacing / h) ** 2, 0.0) ** 3
        s_corr = params.scorr_k * (w_s / w_dq) ** params.scorr_n
        if s_corr > MAX_SCORR_AT_SPACING:
            raise ParamError(
                f"scorr_k = {params.scorr_k:g}, scorr_n = {params.scorr_n}, scorr_dq = "
                f"{params.scorr_dq:g}: the artificial pressure s_corr at one particle spacing "
                f"is the lambda of a {100 * s_corr:.3g} % constraint error (at most "
                f"{100 * MAX_SCORR_AT_SPACING:g} %): a repulsion between all neighbours, "
                f"not a guard against clumping; lower scorr_k or scorr_dq, or raise scorr_n"
            )
        limits = pbf_step_limits(params, 0.0)
        c_eff = params.pbf_iterations * h / limits.dt
        mach = v_fall / c_eff
        if mach > MAX_MACH:
            need = math.ceil(v_fall * limits.dt / (MAX_MACH * h))
            dt_max = MAX_MACH * params.pbf_iterations * h / v_fall
            raise ParamError(
                f"pbf_iterations = {params.pbf_iterations} at time_step = "
                f"{params.time_step:.3g} s (dt = {limits.dt:.3g} s) cannot hold this fluid: the "
                f"projections carry corrections at {c_eff:.3g} m/s (pbf_iterations x h / dt), "
                f"the free fall across the box under gravity {list(params.gravity)} reaches "
                f"{v_fall:.3g} m/s (Mach {mach:.2f} > {MAX_MACH:g}); use pbf_iterations >= "
                f"{need} or time_step <= {dt_max:.3g} s, or lower gravity"
            )

    def likely_cause(self, params: FluidParams, dt: float, limits, recent: list[str]) -> str:
        """The projection has no sound speed to outrun: a recent parameter change, or a
        particle pushed past max_speed."""
        reasons = list(recent)
        reasons.append(
            f"a particle was moved faster than max_speed = {params.max_speed:.3g} m/s in one "
            f"step (dt = {dt:.3g} s): lower time_step or cfl_number (now "
            f"{params.cfl_number:g}), raise pbf_relaxation (now {params.pbf_relaxation:g}) or "
            f"max_speed"
        )
        return "; ".join(reasons)

    @staticmethod
    def describe(params: FluidParams) -> str:
        """One line on the model in use."""
        return (
            f"PBF, {params.pbf_iterations} iterations, dt <= {params.time_step:.3g} s, "
            f"h = {params.smoothing_length:.4g} m, XSPH c = {params.xsph_c:g}"
        )
