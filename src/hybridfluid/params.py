"""Every tunable of the simulation, declared once.

Each field of :class:`FluidParams` carries a :class:`ParamSpec` (unit, range, group, live
flag, help text). That one declaration drives validation (:func:`validate_value`), the
command line's ``--set key=value`` (:func:`parse_value`), the docs table
(:func:`markdown_table`) and the viewer's sliders (:func:`spec_dicts`).

A field whose spec has ``derived`` set has no fixed default: when a scene leaves it out it
is computed from the scene (see :mod:`hybridfluid.scenes`), never written back into the
scene file.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "FluidParams",
    "add_choice",
    "ParamError",
    "ParamSpec",
    "PARAM_SPECS",
    "default_text",
    "markdown_table",
    "as_number",
    "parse_value",
    "short_repr",
    "spec_dicts",
    "unknown_key_message",
    "validate_value",
]


class ParamError(ValueError):
    """A parameter value or name that cannot be accepted; the message names key and range."""


@dataclass(frozen=True)
class ParamSpec:
    """The declaration of one parameter.

    ``kind`` is one of ``"float"``, ``"int"``, ``"bool"``, ``"choice"``, ``"vec3"``.
    ``low``/``high`` bound numbers (each component of a vec3); ``choices`` lists the names a
    choice accepts. ``live`` parameters may change while the simulation runs
    (:meth:`hybridfluid.Simulation.set_params`); the others need a reset.
    """

    name: str
    kind: str
    unit: str
    group: str
    live: bool
    help: str
    default: Any = None
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    derived: str = ""
    log: bool = False  # a slider on a log scale suits ranges over several decades
    solver: str = ""
    """The solvers that read this parameter, comma-separated ('wcsph', 'pbf',
    'wcsph,accurate'); "" when every solver does. The viewer's panel shows only the
    parameters of the solver in use."""
    live_high: float | None = None
    """The top of the live range, where it is below ``high``: what the viewer's panel and
    its ``set_params`` message accept (``validate_value(..., live=True)``). The costly end
    of the range (1000 substeps a frame, 50 PBF iterations) belongs in a scene file, not on
    a slider that a live loop must serve at frame rate."""

    def read_by(self, solver: str) -> bool:
        """Whether ``solver`` reads this parameter."""
        return not self.solver or solver in self.solver.split(",")

    def top(self, *, live: bool = False) -> float | None:
        """The upper bound: ``live_high`` for a live change where one is declared."""
        return self.live_high if live and self.live_high is not None else self.high

    def range_text(self, *, live: bool = False) -> str:
        """The allowed values in words, for error messages and docs (``live``: the live
        range, :attr:`live_high`)."""
        if self.kind == "choice":
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind == "bool":
            return "true or false"
        lo = "-inf" if self.low is None else f"{self.low:g}"
        high = self.top(live=live)
        hi = "inf" if high is None else f"{high:g}"
        each = "each component " if self.kind == "vec3" else ""
        return f"{each}in [{lo}, {hi}]"


def _param(
    default: Any = None,
    *,
    kind: str = "float",
    unit: str = "",
    group: str,
    live: bool,
    help: str,
    low: float | None = None,
    high: float | None = None,
    choices: tuple[str, ...] = (),
    derived: str = "",
    log: bool = False,
    solver: str = "",
    live_high: float | None = None,
) -> Any:
    spec = dict(
        kind=kind,
        unit=unit,
        group=group,
        live=live,
        help=help,
        default=default,
        low=low,
        high=high,
        choices=choices,
        derived=derived,
        log=log,
        solver=solver,
        live_high=live_high,
    )
    if derived:
        # No default: a derived value is always computed from the scene and passed in.
        return field(metadata={"spec": spec})
    return field(default=default, metadata={"spec": spec})


@dataclass(frozen=True, kw_only=True)
class FluidParams:
    """The resolved parameters of one simulation (SI units). Frozen: change with
    :meth:`replace`, which validates."""

    # --- solver -------------------------------------------------------------------------
    solver: str = _param(
        "wcsph",
        kind="choice",
        choices=("wcsph", "pbf", "accurate", "flip"),
        group="solver",
        live=True,
        help="Which method computes the fluid. 'wcsph', weakly-compressible SPH (Müller et al. "
        "2003 forces, an equation of state, explicit steps limited by the sound speed: ~1e-4 s at "
        "water stiffness); 'pbf', Position Based Fluids (Macklin & Müller 2013: the density "
        "constraint solved by pbf_iterations Jacobi projections per step, stable at 1/60 to 1/240 "
        "s steps); 'accurate', the WCSPH of the validation cases (Wendland C2 kernel, boundary "
        "particles of Adami et al. 2012 for walls and obstacles, viscosity_model, periodic axes; "
        "see docs/validation.md); 'flip', the particle-grid hybrid (FLIP/APIC on a staggered MAC "
        "grid: no neighbour search, an incompressible pressure solve, steps of about a cell; the "
        "flip_* parameters). The built-in live scenes use 'pbf', the deck's scene 'wcsph'. Live, "
        "'pbf', 'wcsph' and 'flip' switch on the same particles (positions and velocities kept; "
        "APIC's affine matrices start at zero); 'accurate' sums another kernel at another "
        "smoothing length and needs a reset.",
    )
    boundary: str = _param(
        "particles",
        kind="choice",
        choices=("particles", "walls"),
        group="walls",
        live=False,
        solver="accurate",
        help="How the accurate solver's walls act: 'particles', layers of boundary particles "
        "beyond the walls and inside obstacles whose pressure is extrapolated from the fluid "
        "(Adami, Hu & Adams 2012; no-slip); 'walls', the deck's wall force alone (a penalty "
        "within h/4 of a wall, wall_stiffness and wall_damping; no obstacles).",
    )
    viscosity_model: str = _param(
        "artificial",
        kind="choice",
        choices=("artificial", "laminar", "laplacian"),
        group="fluid",
        live=True,
        solver="accurate",
        help="The accurate solver's viscosity: 'artificial' (Monaghan 1992, strength "
        "artificial_alpha, acting only between approaching particles: damps noise, keeps "
        "water's low viscosity in the bulk), 'laminar' (Morris, Fox & Zhu 1997: a physical "
        "viscosity of mu = viscosity, second-order accurate), 'laplacian' (the deck's "
        "mu sum_j m_j (v_j - v_i)/rho_j lapW_visc).",
    )
    artificial_alpha: float = _param(
        0.02,
        low=0.0,
        high=1.0,
        group="fluid",
        live=True,
        solver="accurate",
        help="How thick the accurate solver's fluid is with viscosity_model 'artificial': a "
        "friction only between particles that approach each other, which damps noise and "
        "leaves the bulk as runny as water. 0.01 to 0.1 is usual for water; higher: thicker. "
        "Formula: Pi_ij = -alpha (h/2) c mu_ij / rho_ij for approaching pairs, an effective "
        "kinematic viscosity of about alpha (h/2) c / 8 (Monaghan 1992).",
    )
    eos: str = _param(
        "tait",
        kind="choice",
        choices=("ideal", "tait"),
        group="fluid",
        live=True,
        solver="wcsph,accurate",
        help="How pressure answers compression. 'ideal': in proportion to the extra density, "
        "stiffness gas_constant (the deck's); 'tait': steeply, stiffness from sound_speed "
        "(Becker & Teschner 2007). Formulas: ideal p = k (rho - rho0); tait p = B ((rho/rho0)^7 "
        "- 1), B = rho0 c0^2 / 7.",
    )
    rest_density: float = _param(
        1000.0,
        unit="kg/m^3",
        low=1.0,
        high=1e5,
        group="fluid",
        live=True,
        log=True,
        help="The fluid's density at rest, rho0 (water 1000, honey 1420). The viewer's panel "
        "scales particle_mass with it, so the fluid keeps its volume and gets heavier; alone, "
        "a change (a scene file's) squeezes or spreads the particles, and is refused beyond "
        "3x the density that particle_mass packs at the particle spacing.",
    )
    gas_constant: float = _param(
        20.0,
        unit="m^2/s^2",
        low=0.01,
        high=1e6,
        group="fluid",
        live=True,
        log=True,
        solver="wcsph,accurate",
        help="How strongly the 'ideal' equation of state resists compression (its stiffness "
        "k): higher gives a more rigid fluid and needs a smaller time step.",
    )
    sound_speed: float = _param(
        unit="m/s",
        low=0.01,
        high=1e4,
        group="fluid",
        live=True,
        log=True,
        derived="10 sqrt(2 g H), H the initial height of the fluid's top above the floor",
        solver="wcsph,accurate",
        help="Speed of sound c0 of the 'tait' equation of state; ten times the top flow "
        "speed keeps density errors near 1 %.",
    )
    clamp_pressure: bool = _param(
        True,
        kind="bool",
        group="fluid",
        live=True,
        solver="wcsph,accurate",
        help="Clamp negative pressure to 0. On (the default), free-surface and wall particles, "
        "which read low density for want of neighbours, are not pulled together (tensile "
        "instability); off, the fluid is cohesive, as in the deck.",
    )
    viscosity: float = _param(
        2.0,
        unit="Pa s",
        low=0.0,
        high=1e4,
        group="fluid",
        live=True,
        log=True,  # from 0: the panel's slider starts at 0, then 1e-6 of the top upwards
        solver="wcsph,accurate",
        help="How thick the fluid is: its dynamic viscosity (water 0.001 Pa s, honey about "
        "10). Higher: a thicker, slower fluid. At the viewer's resolutions WCSPH needs about "
        "2 Pa s, the default, to damp its acoustic noise (a resting pool at 0.5 Pa s grew "
        "unstable); finer resolutions need less. Read by wcsph, and by accurate with "
        "viscosity_model 'laplacian' or 'laminar'. Formula: the force mu sum_j m_j (v_j - "
        "v_i)/rho_j lapW_ij.",
    )
    smoothing_length: float = _param(
        unit="m",
        low=1e-4,
        high=10.0,
        group="fluid",
        live=True,
        log=True,
        solver="wcsph,pbf,accurate",
        derived="2 x particle spacing (about 30 neighbours); 3 x for solver 'accurate' "
        "(Wendland C2, about 110)",
        help="Kernel support radius h: particles closer than h interact. It must be 1.2 to 5 "
        "x the particle spacing (checked when the scene loads, and at a live change).",
    )
    particle_mass: float = _param(
        unit="kg",
        low=1e-12,
        high=1e6,
        group="fluid",
        live=True,
        log=True,
        derived="rest_density / (kernel sum of an interior lattice particle: poly6, or "
        "Wendland C2 for solver 'accurate')",
        help="Mass of each particle. The derived value gives rest density in the "
        "interior of the initial lattice.",
    )
    gravity: tuple[float, float, float] = _param(
        (0.0, -9.81, 0.0),
        kind="vec3",
        unit="m/s^2",
        low=-100.0,
        high=100.0,
        group="forces",
        live=True,
        help="Gravity's acceleration, one number per axis; y is up (-9.81 m/s^2 on Earth). "
        "Tilt it to slosh the fluid sideways, 0 to let it float.",
    )
    # --- Position Based Fluids (Macklin & Müller 2013) ----------------------------------
    pbf_iterations: int = _param(
        2,
        kind="int",
        low=1,
        high=50,
        live_high=10,
        group="pbf",
        live=True,
        solver="pbf",
        help="Jacobi projections of the density constraint per step. More: a stiffer, less "
        "compressible fluid (the density error falls), at the cost of two neighbour passes "
        "each. Measured in the settled 20k dam break at 1/240 s steps: 1.1 % mean "
        "compression with 2, 0.9 % with 3 (relaxation 1); 1 is too soft (2.9 %). Live (the "
        "viewer's panel) up to 10; a scene file may ask for up to 50.",
    )
    pbf_relaxation: float = _param(
        0.5,
        low=1e-3,
        high=10.0,
        group="pbf",
        live=True,
        log=True,
        solver="pbf",
        help="Softens PBF's density projection: lower is stiffer and jumpier, higher softer with "
        "more compression. The relaxation eps of lambda_i = -C_i / (sum_k |grad_k C_i|^2 + eps), "
        "as a fraction of sum_k |grad_k C_i|^2 of a full neighbourhood (an interior lattice "
        "particle), so the same value works at any resolution and mass. It damps the Jacobi "
        "projection, which overshoots where many constraints push together (each particle moves "
        "for its own constraint and for each neighbour's): at 0.1 the floor layer of a resting "
        "pool flipped against the layer above every step (7 cm/s of jitter), at 0.5 it rests (1 "
        "cm/s). It acts as a compliance: steps shorter than the scene's time_step use eps "
        "(time_step / dt)^2, a spring of fixed stiffness, so a shortened step gives no velocity "
        "kick.",
    )
    scorr_k: float = _param(
        0.1,
        low=0.0,
        high=1.0,
        group="pbf",
        live=True,
        solver="pbf",
        help="Keeps PBF's particles from clumping at free surfaces, where the density "
        "constraint lets them drift together: the strength k of an artificial pressure "
        "s_corr = -k (W(r)/W(scorr_dq h))^n added to lambda_i + lambda_j. In units of the lambda "
        "of a unit constraint error in a full neighbourhood (-1 / (sum_k |grad_k C|^2 + "
        "eps)), so scale-free.",
    )
    scorr_n: int = _param(
        4,
        kind="int",
        low=1,
        high=8,
        group="pbf",
        live=True,
        solver="pbf",
        help="How short-ranged the anti-clumping pressure is (the exponent n of s_corr): "
        "higher acts only between the closest particles.",
    )
    scorr_dq: float = _param(
        0.2,
        low=0.0,
        high=0.5,
        group="pbf",
        live=True,
        solver="pbf",
        help="The distance, as a fraction of h, at which the anti-clumping pressure has its "
        "full strength: s_corr = -k at r = scorr_dq h (the paper suggests 0.1 to 0.3).",
    )
    xsph_c: float = _param(
        0.05,
        low=0.0,
        high=0.5,
        group="pbf",
        live=True,
        solver="pbf",
        help="How thick PBF's fluid is: each step blends a particle's velocity towards its "
        "neighbours' by this share (coherent motion, damped noise; XSPH, no unit). 0.05: "
        "water-like; 0.5: honey-like. Formula: v_i += c sum_j m (1/rho_i + 1/rho_j)/2 (v_j - "
        "v_i) W_ij.",
    )
    vorticity_epsilon: float = _param(
        0.0,
        unit="m/s",
        low=0.0,
        high=0.2,
        group="pbf",
        live=True,
        solver="pbf",
        help="Puts back the swirl that PBF's projections and XSPH damp (vorticity "
        "confinement). 0 (the default): off. It adds energy: keep it small. Formula: a_i = "
        "epsilon (N x omega_i), N = grad|omega| / |grad|omega||.",
    )
    # --- FLIP/APIC (Jiang et al. 2015; Zhu & Bridson 2005) -----------------------------
    flip_transfer: str = _param(
        "apic",
        kind="choice",
        choices=("apic", "flip"),
        group="flip",
        live=True,
        solver="flip",
        help="How the particles and the MAC grid exchange velocity. 'apic' (the default): "
        "the affine particle-in-cell transfer of Jiang et al. 2015, each particle carrying an "
        "affine velocity matrix as well: no numerical noise, little dissipation, angular "
        "momentum kept by the transfers. 'flip': the particle keeps its own velocity and "
        "takes the grid's change (Zhu & Bridson 2005), blended with the grid's velocity "
        "(PIC) by flip_blend: livelier splashes, some noise.",
    )
    flip_blend: float = _param(
        0.95,
        low=0.0,
        high=1.0,
        group="flip",
        live=True,
        solver="flip",
        help="How lively the FLIP transfer is (flip_transfer 'flip'): the share of FLIP in "
        "the PIC/FLIP blend. 1: pure FLIP (lively, noisy), 0: pure PIC (the grid's "
        "averaging makes it thick, viscous); Zhu & Bridson suggest 0.95. Formula: v = blend "
        "(v_p + grid change) + (1 - blend) grid velocity.",
    )
    flip_cell: float = _param(
        2.0,
        low=1.0,
        high=4.0,
        group="flip",
        live=False,
        solver="flip",
        help="The MAC grid's cell size in initial particle spacings: 2 (the default) puts 8 "
        "particles in a cell. Larger: a coarser, faster, smoother flow with more particles "
        "per cell. Set in the scene and reset.",
    )
    flip_cfl: float = _param(
        2.0,
        low=0.05,
        high=5.0,
        group="flip",
        live=True,
        solver="flip",
        help="The FLIP step's CFL number in cells: dt <= flip_cfl cell / |v|max (and "
        "flip_time_step, and sqrt(flip_cfl cell / |g|) from rest), so no particle crosses more "
        "than that many cells in a step (the velocity is extrapolated 2 + ceil(flip_cfl) "
        "faces into air, far enough for it). Measured on the 50k dam break against steps of "
        "1/240 s: the front 1-2 % (under a cell) ahead at 2, the default, 2.5 % at 3. Longer "
        "steps pile particles up where the surge hits a wall: the largest density error "
        "over the 20k dam break's impact 123 % at 2, 52 % at 1, 30 % with 1/240 s steps "
        "(the mean 4 %, as PBF's; the volume correction spreads them in a few steps).",
    )
    flip_time_step: float = _param(
        1.0 / 60.0,
        unit="s",
        low=1e-5,
        high=0.1,
        group="flip",
        live=True,
        log=True,
        solver="flip",
        help="The longest FLIP step, s (the SPH solvers' is time_step): the step is this, "
        "shortened where flip_cfl cells / |v|max is shorter. The pressure solve is implicit, "
        "so nothing else bounds it; the default is one displayed frame at 60 frames/s.",
    )
    flip_tolerance: float = _param(
        1e-4,
        unit="1/s",
        low=1e-8,
        high=1.0,
        group="flip",
        live=True,
        log=True,
        solver="flip",
        help="The pressure solve stops when no fluid cell's divergence exceeds this, 1/s (the "
        "volume a cell gains in a step is dt times it). A solve that reaches "
        "flip_max_iterations first is counted and reported (Simulation.pressure_solve).",
    )
    flip_pressure_solver: str = _param(
        "multigrid",
        kind="choice",
        choices=("multigrid", "mic0"),
        group="flip",
        live=True,
        solver="flip",
        help="The preconditioner of the pressure solve's conjugate gradient: 'multigrid' (the "
        "default: a V-cycle after McAdams, Sifakis & Teran 2010) or 'mic0' (modified "
        "incomplete Cholesky, Bridson 2015). Measured on the dam break at 1e-4 1/s "
        "(benchmarks/bench_flip_pressure.py): 8 iterations and 2.2 ms against 21 and 7.5 ms "
        "at 50k particles, 9 and 8.5 ms against 29 and 38.7 ms at 200k.",
    )
    flip_volume_correction: bool = _param(
        True,
        kind="bool",
        group="flip",
        live=True,
        solver="flip",
        help="Keep the fluid's volume: after each step, move the particles toward the rest "
        "density by a second, pressure-like solve on the grid (after Kugelstadt et al. 2019). "
        "Off: FLIP's particles drift together and the fluid loses volume (measured in a 9,600 "
        "particle dam break: -22 % over 10 s off, +0.5 % on).",
    )
    flip_max_iterations: int = _param(
        500,
        kind="int",
        low=1,
        high=100000,
        live_high=2000,
        group="flip",
        live=True,
        log=True,
        solver="flip",
        help="The most conjugate-gradient iterations of one pressure solve (and of the "
        "volume correction's). Live (the viewer's panel) up to 2000; a scene file may ask for "
        "up to 100000.",
    )
    # --- walls ---------------------------------------------------------------------------
    wall_stiffness: float = _param(
        0.5,
        low=0.0,
        high=10.0,
        group="walls",
        live=True,
        solver="wcsph,accurate",
        help="Wall penalty stiffness as a multiple of the fluid's own c^2/h^2: a particle "
        "closer than h/4 to a wall is pushed back with wall_stiffness c^2/h^2 (h/4 - d).",
    )
    wall_damping: float = _param(
        0.5,
        low=0.0,
        high=4.0,
        group="walls",
        live=True,
        solver="wcsph,accurate",
        help="Damping of the wall contact as a fraction of critical damping.",
    )
    # --- pointer -------------------------------------------------------------------------
    pointer_radius: float = _param(
        unit="m",
        low=1e-4,
        high=10.0,
        group="pointer",
        live=True,
        log=True,
        derived="4 x smoothing length",
        help="How far the mouse's push reaches: particles within this distance of the "
        "pointer's ray are moved with it.",
    )
    pointer_strength: float = _param(
        1.0,
        low=0.0,
        high=20.0,
        group="pointer",
        live=True,
        help="How hard the mouse pushes: the fluid's speed per unit of the pointer's speed "
        "(1: the fluid follows the pointer; 0: no push).",
    )
    # --- time stepping ------------------------------------------------------------------
    time_stepping: str = _param(
        "cfl",
        kind="choice",
        choices=("cfl", "fixed"),
        group="time",
        live=True,
        solver="wcsph,accurate",
        help="How WCSPH picks its step: 'cfl', the largest stable step each step (at most "
        "time_step); 'fixed', always time_step. (PBF always takes time_step, capped by the "
        "CFL limit.)",
    )
    time_step: float = _param(
        2e-3,
        unit="s",
        low=1e-7,
        high=0.1,
        group="time",
        live=True,
        log=True,
        solver="wcsph,pbf,accurate",
        help="WCSPH: the fixed step, or the upper bound of the CFL step. PBF: the step, "
        "shortened only where cfl_number h / |v|max is shorter. (FLIP's is flip_time_step.)",
    )
    cfl_number: float = _param(
        0.4,
        low=0.01,
        high=1.0,
        group="time",
        live=True,
        solver="wcsph,pbf,accurate",
        help="Courant number. WCSPH: dt = cfl_number h / (c + |v|max), with force and "
        "viscosity limits alongside. PBF: dt <= cfl_number h / |v|max (no particle moves "
        "more than that fraction of h in a step, so fast splashes do not tunnel) and "
        "dt <= sqrt(cfl_number h / |g|).",
    )
    substeps: int = _param(
        4,
        kind="int",
        low=1,
        high=1000,
        live_high=16,
        group="time",
        live=True,
        log=True,
        help="Simulation steps per displayed frame in the viewer (the built-in PBF scenes: "
        "4 steps of 1/240 s, 1/60 s of simulated time per frame). A batch that runs longer "
        "than 50 ms of wall time ends early and shows its frame. Live (the viewer's panel) "
        "up to 16; a scene file may ask for up to 1000.",
    )
    max_speed: float = _param(
        unit="m/s",
        low=1e-3,
        high=1e6,
        group="time",
        live=True,
        log=True,
        derived="max(100 sqrt(2 g L), 20 c), L the box height",
        help="A particle faster than this stops the run as a blow-up.",
    )
    precision: str = _param(
        "f32",
        kind="choice",
        choices=("f32", "f64"),
        group="numerics",
        live=False,
        help="Floating-point precision of the particle arrays.",
    )

    def replace(self, **changes: Any) -> FluidParams:
        """A copy with ``changes`` applied, each validated; raises :class:`ParamError`."""
        clean = {name: validate_value(name, value) for name, value in changes.items()}
        return dataclasses.replace(self, **clean)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (vectors as lists) keyed by parameter name."""
        out = dataclasses.asdict(self)
        out["gravity"] = list(self.gravity)
        return out


PARAM_SPECS: dict[str, ParamSpec] = {
    f.name: ParamSpec(name=f.name, **f.metadata["spec"]) for f in dataclasses.fields(FluidParams)
}


def add_choice(name: str, value: str) -> None:
    """Accept ``value`` for the choice parameter ``name`` from now on (a solver registered
    by :func:`hybridfluid.solver.register` becomes a choice of ``solver``)."""
    spec = PARAM_SPECS[name]
    if value not in spec.choices:
        PARAM_SPECS[name] = dataclasses.replace(spec, choices=(*spec.choices, value))


def unknown_key_message(key: str, known: list[str] | tuple[str, ...], where: str) -> str:
    """An 'unknown key' message with the closest known names suggested."""
    close = difflib.get_close_matches(key, known, n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    return f"unknown {where} {key!r}.{hint} Known: {', '.join(sorted(known))}."


def _spec(name: str) -> ParamSpec:
    try:
        return PARAM_SPECS[name]
    except KeyError:
        raise ParamError(unknown_key_message(name, list(PARAM_SPECS), "parameter")) from None


def short_repr(value: Any) -> str:
    """``repr(value)``, cut short: an error message never echoes a 4,000-digit number."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:40]}... ({len(text)} characters)"


def as_number(value: Any) -> float | None:
    """A JSON or TOML number as a float, an integer beyond the largest float (~1.8e308) as
    +-inf (``float()`` raises OverflowError there); None for anything else, booleans
    included. The one reading of a number that the scene loader, the parameters and the
    viewer's protocol all use before their range checks."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _number(spec: ParamSpec, value: Any, shown: Any, *, live: bool = False) -> float:
    x = as_number(value)
    if x is None:
        raise ParamError(
            f"{spec.name} = {short_repr(shown)}: expected a number ({spec.unit or 'no unit'}), "
            f"{spec.range_text(live=live)}"
        )
    high = spec.top(live=live)
    if (
        not math.isfinite(x)
        or (spec.low is not None and x < spec.low)
        or (high is not None and x > high)
    ):
        unit = f" {spec.unit}" if spec.unit else ""
        more = (
            f" live (the scene file takes up to {spec.high:g})"
            if live and spec.live_high is not None
            else ""
        )
        raise ParamError(
            f"{spec.name} = {short_repr(shown)} is out of range: "
            f"{spec.range_text(live=live)}{unit}{more}"
        )
    return x


def validate_value(name: str, value: Any, *, live: bool = False) -> Any:
    """The value, checked and coerced to the parameter's kind; raises :class:`ParamError`
    naming the key, the value and the allowed range. ``live``: a change from the viewer's
    panel, held to the live range (:attr:`ParamSpec.live_high`)."""
    spec = _spec(name)
    if spec.kind == "float":
        return _number(spec, value, value, live=live)
    if spec.kind == "int":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(
                f"{name} = {short_repr(value)}: expected a whole number, "
                f"{spec.range_text(live=live)}"
            )
        return int(_number(spec, value, value, live=live))
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise ParamError(f"{name} = {short_repr(value)}: expected true or false")
        return value
    if spec.kind == "choice":
        if value not in spec.choices:
            raise ParamError(f"{name} = {short_repr(value)}: expected {spec.range_text()}")
        return value
    if spec.kind == "vec3":
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise ParamError(f"{name} = {short_repr(value)}: expected three numbers [x, y, z]")
        return tuple(_number(spec, c, value, live=live) for c in value)
    raise AssertionError(f"unhandled parameter kind {spec.kind!r}")  # a declaration bug


def parse_value(name: str, text: str) -> Any:
    """Parse ``text`` (as typed after ``--set name=``) into a validated value."""
    spec = _spec(name)
    text = text.strip()
    value: Any
    if spec.kind in ("float", "int"):
        try:
            value = float(text)
        except ValueError:
            raise ParamError(f"{name} = {text!r}: expected a number, {spec.range_text()}") from None
    elif spec.kind == "bool":
        low = text.lower()
        if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
            raise ParamError(f"{name} = {text!r}: expected true or false")
        value = low in ("true", "1", "yes", "on")
    elif spec.kind == "vec3":
        parts = text.strip("[]()").replace(",", " ").split()
        try:
            value = [float(p) for p in parts]
        except ValueError:
            raise ParamError(f"{name} = {text!r}: expected three numbers like 0,-9.81,0") from None
    else:
        value = text
    return validate_value(name, value)


def spec_dicts() -> list[dict[str, Any]]:
    """Every declaration as a JSON-ready dict (for the viewer's panel); ``solver`` names the
    solver a parameter belongs to ("" for all), so the panel can show only those in use."""
    out = []
    for spec in PARAM_SPECS.values():
        d = dataclasses.asdict(spec)
        d["choices"] = list(spec.choices)
        if isinstance(d["default"], tuple):
            d["default"] = list(d["default"])
        out.append(d)
    return out


def default_text(spec: ParamSpec) -> str:
    """The default in words: the value, or how it is derived."""
    if spec.derived:
        return f"derived: {spec.derived}"
    if spec.kind == "bool":
        return "true" if spec.default else "false"
    if spec.kind == "choice":
        return repr(spec.default)
    if spec.kind == "vec3":
        return "[" + ", ".join(f"{c:g}" for c in spec.default) + "]"
    return f"{spec.default:g}"


def _live_text(spec: ParamSpec) -> str:
    return "" if spec.live_high is None else f" (live: up to {spec.live_high:g})"


def markdown_table() -> str:
    """The parameter reference as a Markdown table (docs/parameters.md is made from it)."""
    rows = [
        "| name | group | solver | unit | default | allowed | live | help |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in PARAM_SPECS.values():
        rows.append(
            f"| `{s.name}` | {s.group} | {s.solver or 'all'} | {s.unit or '-'} | "
            f"{default_text(s)} | {s.range_text()}{_live_text(s)} | "
            f"{'yes' if s.live else 'no'} | {s.help} |"
        )
    return "\n".join(rows) + "\n"
