"""WCSPH's constant records, declared once: the Numba kernels take them as they are, the
Warp backend copies them into structs generated from the same fields
(:func:`hybridfluid.backends.warp_kernels.struct_of`)."""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["DensityConsts", "ForceConsts", "WallConsts"]


class DensityConsts(NamedTuple):
    """``inv_h2`` = 1/h^2; ``m_poly6`` = particle mass x 315/(64 pi h^3), so that
    m W_poly6(r) = m_poly6 (1 - r^2/h^2)^3."""

    inv_h2: float
    m_poly6: float


class ForceConsts(NamedTuple):
    """Constants of the force loop (all in the state's float type). With s = r/h,
    gradW_spiky = -45/(pi h^6) h^2 (1 - s)^2 x_ij/r and lapW_visc = 45/(pi h^6) h (1 - s)."""

    inv_h2: float
    r_min2: float
    """Added to r^2/h^2 so that a particle's own term divides by no zero (its x_ij is 0)."""
    m_spiky: float
    """particle mass x 45/(pi h^6) x h (the other h of h^2 cancels against
    x_ij/r = x_ij/(h s))."""
    mu_m_visc: float
    """viscosity x particle mass x 45/(pi h^6) x h."""
    gx: float
    gy: float
    gz: float


class WallConsts(NamedTuple):
    """Box walls: low and high corners, contact distance, penalty stiffness and damping."""

    lo_x: float
    lo_y: float
    lo_z: float
    hi_x: float
    hi_y: float
    hi_z: float
    reach: float
    """Contact distance (h/4): closer than this to a wall, the penalty force acts."""
    stiffness: float
    """1/s^2."""
    damping: float
    """1/s."""
    margin: float
    """Positions are clamped to [lo + margin, hi - margin]: no particle ever leaves the box."""
