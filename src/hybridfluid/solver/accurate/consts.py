"""The accurate solver's constant records, declared once for both backends: the physics of
one substep, the domain, the integration's wall terms."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "REACH",
    "VISC_ARTIFICIAL",
    "VISC_LAMINAR",
    "VISC_LAPLACIAN",
    "AccurateConsts",
    "Domain",
    "Integration",
]

VISC_ARTIFICIAL = 0
VISC_LAMINAR = 1
VISC_LAPLACIAN = 2

REACH = 2
"""Cells scanned on each side: the grid's cells are h / REACH wide, so the (2 REACH + 1)^3
cells around a particle hold its support with fewer candidates than 27 cells of h (the
scanned volume 15.6 h^3 instead of 27 h^3 for a support of 4.2 h^3). Measured with the
first version of the Numba windows (fluid and boundary slots copied apart; 10k dam break,
1 thread, ms of density / boundary / forces): 4.4 / 3.1 / 8.4 at REACH = 1 against 7.8 /
6.3 / 9.9 at 2, where the copies cost more than the candidates saved; with the merged
column-order rows of today's REACH = 2 is 3.9 / 2.5 / 6.5 (REACH = 1 not measured again).
(Numba's cache does not see a change here: the kernels keep the value they were compiled
with until numba.py changes or the cache is cleared.)"""


class AccurateConsts(NamedTuple):
    """The physics of a substep, float64 (the Numba pair loops take what they need in the
    state's own type: :class:`~.numba.PairConsts`)."""

    h: float
    """Support radius of the Wendland kernel, m."""
    inv_h: float
    h_m: float
    """h / 2: the smoothing length of the viscosity terms."""
    m_w: float
    """particle mass x 21/(2 pi h^3) (the Wendland coefficient)."""
    model: int
    """VISC_ARTIFICIAL, VISC_LAMINAR or VISC_LAPLACIAN."""
    alpha_c: float
    """artificial_alpha x c0."""
    mu: float
    """Dynamic viscosity, Pa s."""
    lap_c: float
    """45/(pi h^5) / (21/(2 pi h^3)): the deck's viscosity Laplacian in units of the
    Wendland coefficient."""
    rho0: float
    eos_tait: bool
    stiffness: float
    """B = rho0 c0^2 / 7 (Tait) or k (ideal)."""
    clamp: bool
    """Clamp negative pressure at 0."""
    grav: np.ndarray
    """Gravity (3,), m/s^2."""


class Domain(NamedTuple):
    """The box (``lo``, ``hi``, ``size`` (3,), m), its periodic axes (``per``, (3,) bool) and
    the obstacles: ``boxes`` (K, 6) lo then hi, ``spheres`` (L, 4) centre then radius."""

    lo: np.ndarray
    hi: np.ndarray
    size: np.ndarray
    per: np.ndarray
    boxes: np.ndarray
    spheres: np.ndarray


class Integration(NamedTuple):
    """The wall terms of the integration: the deck's penalty (within ``reach`` of a wall,
    stiffness ``k_wall`` 1/s^2 and damping ``damp`` 1/s; k_wall = 0 with boundary
    particles), the clamp ``margin`` inside the walls, m, and ``limit2``, max_speed^2."""

    reach: float
    k_wall: float
    damp: float
    margin: float
    limit2: float
