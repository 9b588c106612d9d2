"""Solvers: one step as a list of named stages, chosen by name from :data:`SOLVERS`."""

from __future__ import annotations

from .timestep import StepLimits, step_limits
from .wcsph import WCSPH

__all__ = ["SOLVERS", "StepLimits", "WCSPH", "step_limits"]

SOLVERS = {"wcsph": WCSPH}
