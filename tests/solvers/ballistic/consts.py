"""The ballistic solver's constant record (float in the state's type)."""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["BallisticConsts"]


class BallisticConsts(NamedTuple):
    """Gravity, the box the particles are clamped into, and max_speed^2."""

    gx: float
    gy: float
    gz: float
    lo_x: float
    lo_y: float
    lo_z: float
    hi_x: float
    hi_y: float
    hi_z: float
    limit2: float
