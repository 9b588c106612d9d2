"""Solvers, one folder per method (``solver/<method>/``), chosen by name from
:data:`SOLVERS`; :mod:`.base` holds the contract (:class:`~.base.Solver`) and what the
solvers share, :mod:`.timestep` the step limits.

A new solver is its own folder plus one line here (``register(MySolver)``) and its name
among the choices of the ``solver`` parameter in :mod:`hybridfluid.params` (with its help
text); a solver outside the package (a plug-in, a test's) needs only the call to
:func:`register`. See docs/ARCHITECTURE.md, "How to add a solver".
"""

from __future__ import annotations

from ..params import add_choice
from .accurate import Accurate, accurate_step_limits
from .base import Geometry, Solver, SolverDefaults
from .flip import FLIP
from .pbf import PBF
from .timestep import (
    PBFLimits,
    StepLimits,
    Substep,
    SubstepResult,
    pbf_step_limits,
    step_limits,
)
from .wcsph import WCSPH

__all__ = [
    "Accurate",
    "FLIP",
    "Geometry",
    "PBF",
    "PBFLimits",
    "SOLVERS",
    "Solver",
    "SolverDefaults",
    "StepLimits",
    "Substep",
    "SubstepResult",
    "WCSPH",
    "accurate_step_limits",
    "pbf_step_limits",
    "register",
    "solver_class",
    "step_limits",
]

SOLVERS: dict[str, type[Solver]] = {}
"""Solver classes by the name the ``solver`` parameter takes; each is built as
``cls(backend, params, geometry)`` (a :class:`Geometry` of the scene)."""


def register(cls: type[Solver]) -> type[Solver]:
    """Make ``cls`` the solver of ``solver = cls.name`` (and a choice of that parameter);
    returns ``cls`` (usable as a class decorator)."""
    SOLVERS[cls.name] = cls
    add_choice("solver", cls.name)
    return cls


def solver_class(name: str) -> type[Solver]:
    """The solver class registered under ``name`` (the ``solver`` parameter's values are
    validated first, so a KeyError here is a registration bug)."""
    return SOLVERS[name]


register(WCSPH)
register(PBF)
register(Accurate)
register(FLIP)
