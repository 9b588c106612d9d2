"""Solvers: one step as a list of named stages, chosen by name from :data:`SOLVERS`."""

from __future__ import annotations

from .accurate import Accurate, Geometry
from .pbf import PBF
from .timestep import PBFLimits, StepLimits, SubstepResult, pbf_step_limits, step_limits
from .wcsph import WCSPH

__all__ = [
    "Accurate",
    "Geometry",
    "PBF",
    "PBFLimits",
    "SOLVERS",
    "StepLimits",
    "SubstepResult",
    "WCSPH",
    "pbf_step_limits",
    "step_limits",
]

SOLVERS = {"wcsph": WCSPH, "pbf": PBF, "accurate": Accurate}
"""Solver classes by the name the ``solver`` parameter takes; each is built as
``cls(backend, params, geometry)`` (a :class:`Geometry` of the scene)."""
