"""What the simulation asks of a solver, and the pieces every solver shares.

A solver is a class in its own folder, ``solver/<method>/`` (the method's paper named in
the folder's docstring): its checks and refusals, its step limits and blow-up advice, the
sequence of its stages; its constants declared once (``consts.py``, records both backends
take); its kernels per backend (``numba.py``, ``warp.py``, each a ``Stages`` class over the
backend's buffers, loaded by :func:`stages`). :class:`Solver` is the contract;
:func:`hybridfluid.solver.register` makes a class one of the ``solver`` parameter's
choices. Nothing outside the folder branches on a solver's name: the simulation, the
scenes and the exports ask the class (:attr:`Solver.h_over_spacing`,
:attr:`Solver.density_kernel`, :meth:`Solver.check_scene`, ...).
"""

from __future__ import annotations

import importlib
from typing import Any, ClassVar, Protocol

import numpy as np

from ..grid import make_grid
from ..params import FluidParams, ParamError
from .timestep import PBFLimits, StepLimits, Substep, SubstepResult

__all__ = ["Geometry", "Solver", "stages"]


class Geometry:
    """What a solver may need of the scene beyond the parameters: boundary particles (M, 3),
    obstacles (from the scene) and periodic axes (only a solver whose
    :attr:`Solver.obstacles` and :attr:`Solver.periodic` say so reads them; the others have
    only the box's walls)."""

    def __init__(
        self,
        boundary: np.ndarray,
        obstacles=(),
        periodic=(False, False, False),
        domain: tuple | None = None,
    ):
        self.domain = domain
        """(lo, hi) of the box, to check the periodic axes' length at the start."""
        self.boundary = np.asarray(boundary, dtype=np.float64).reshape(-1, 3)
        boxes = [list(o.lo) + list(o.hi) for o in obstacles if o.shape == "box"]
        spheres = [list(o.center) + [o.radius] for o in obstacles if o.shape == "sphere"]
        self.boxes = np.array(boxes, dtype=np.float64).reshape(-1, 6)
        self.spheres = np.array(spheres, dtype=np.float64).reshape(-1, 4)
        self.periodic = np.array(periodic, dtype=np.bool_)


class Solver(Protocol):
    """The contract of a solver class: what :class:`~hybridfluid.Simulation`, the scenes and
    the exports ask of it. Built as ``cls(backend, params, geometry)`` at every reset."""

    name: ClassVar[str]
    """The value of the ``solver`` parameter that selects it."""
    backends: ClassVar[tuple[str, ...]]
    """The backends it has kernels for (``solver/<method>/<backend>.py``)."""
    density_kernel: ClassVar[str]
    """The kernel it sums density with, as :func:`hybridfluid.kernels.lattice_kernel_sum`
    names it ('poly6', 'wendland'): the scenes check the lattice's density with it."""
    h_over_spacing: ClassVar[float]
    """The smoothing length a scene gets when it gives none, in particle spacings."""
    obstacles: ClassVar[str]
    """How it runs a scene's obstacles: '' (it does not: such scenes are refused),
    'particles' (as boundary particles: the scene must have boundary = 'particles') or
    'cells' (as solid cells of its grid)."""
    periodic: ClassVar[bool]
    """Whether it runs periodic axes."""
    guarded: int | None
    """Particle-steps in which a guard put a particle back since the start (None: the
    solver has no such count)."""
    pressure_solve: Any
    """What its pressure solves did since the start (a record with the last solve's
    iterations and residual and the count that did not converge), or None for a solver
    without a linear solve."""

    def substep(self, params: FluidParams, at: Substep) -> SubstepResult:
        """One substep between the backend's begin and finish (``at``: the box, the top
        speed before it, the most it may step, the initial spacing)."""

    def check_params(self, params: FluidParams) -> None:
        """Refuse (ParamError) parameters this instance cannot run, before a live change
        takes effect."""

    def end_step(self, kept: bool) -> None:
        """After the substeps of one call: ``kept`` when the backend wrote them back into
        the state, False when it dropped them (a blow-up): per-particle state of the solver's
        own must follow the same choice."""

    def carried(self) -> dict[str, np.ndarray]:
        """The per-particle arrays it carries between calls besides positions and
        velocities (APIC's affine matrices), in particle order, by name: a checkpoint saves
        them. Empty for a solver that carries none."""

    def carry(self, arrays: dict[str, np.ndarray]) -> None:
        """Take back :meth:`carried`'s arrays (a restored checkpoint; names it lacks keep
        their reset value)."""

    def likely_cause(
        self, params: FluidParams, dt: float, limits: StepLimits | PBFLimits, recent: list[str]
    ) -> str:
        """What most likely made a step blow up, in words; ``recent`` is the last parameter
        change, in words (or empty)."""

    @classmethod
    def check_scene(cls, params: FluidParams, spacing: float, v_fall: float) -> None:
        """Refuse (ParamError) a combination of parameters this method cannot run at this
        particle spacing, ``v_fall`` being the free fall across the box (at the start and
        before every live change; the checks common to all solvers are the simulation's)."""

    @classmethod
    def boundary_particles(cls, params: dict[str, Any]) -> bool:
        """Whether the scene must build boundary particles for it (scene values)."""

    @classmethod
    def grid_cells(cls, lo: np.ndarray, hi: np.ndarray, h: float) -> int:
        """The neighbour-grid cells it allocates for this box (the memory estimate)."""

    @staticmethod
    def describe(params: FluidParams) -> str:
        """One line on the model in use."""


class SolverDefaults:
    """The defaults of the :class:`Solver` contract a method without boundary particles,
    obstacles or its own refusals inherits (a base class, so that each solver states only
    what is its own)."""

    backends: ClassVar[tuple[str, ...]] = ("numba", "warp")
    density_kernel: ClassVar[str] = "poly6"
    h_over_spacing: ClassVar[float] = 2.0
    obstacles: ClassVar[str] = ""
    periodic: ClassVar[bool] = False
    guarded: int | None = None
    pressure_solve: Any = None

    def check_params(self, params: FluidParams) -> None:
        """Nothing to refuse beyond :meth:`check_scene`."""

    def end_step(self, kept: bool) -> None:
        """Nothing of its own to keep or drop."""

    def carried(self) -> dict[str, np.ndarray]:
        """Nothing carried besides positions and velocities."""
        return {}

    def carry(self, arrays: dict[str, np.ndarray]) -> None:
        """Nothing to take back."""

    @classmethod
    def check_scene(cls, params: FluidParams, spacing: float, v_fall: float) -> None:
        """Nothing to refuse beyond the simulation's common checks."""

    @classmethod
    def boundary_particles(cls, params: dict[str, Any]) -> bool:
        """No boundary particles."""
        return False

    @classmethod
    def grid_cells(cls, lo: np.ndarray, hi: np.ndarray, h: float) -> int:
        """One grid of cells h wide over the box."""
        return make_grid(lo, hi, h).n_cells


def stages(solver: type, backend, *args: Any):
    """The ``Stages`` of ``solver``'s kernels for ``backend`` (from
    ``solver/<method>/<backend.name>.py``, imported only now: a backend's heavy dependencies
    load only when it is used), built as ``Stages(backend, *args)``."""
    if backend.name not in solver.backends:
        names = " or ".join(solver.backends)
        raise ParamError(
            f"solver {solver.name!r} runs on the {names} backend, not {backend.name!r}: use "
            f"--backend {solver.backends[0]}"
        )
    package = solver.__module__.rpartition(".")[0]
    return importlib.import_module(f"{package}.{backend.name}").Stages(backend, *args)
