"""SPH smoothing kernels of Müller, Charypar & Gross 2003 ("Particle-Based Fluid Simulation
for Interactive Applications", SCA 2003), with their 3D normalisation, and the Wendland C2
kernel (Wendland 1995; Dehnen & Aly 2012) of the accurate solver.

``h`` is the support radius: every kernel is zero for ``r >= h``. These NumPy versions are the
reference that the tests check (normalisation, sign, support) and that the compiled backends
must agree with; the backends inline the same formulas using the coefficients below.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "lattice_gradient_sum2",
    "lattice_kernel_sum",
    "lap_w_viscosity",
    "poly6_coefficient",
    "spiky_gradient_coefficient",
    "viscosity_laplacian_coefficient",
    "w_poly6",
    "grad_w_spiky",
    "w_spiky",
    "w_viscosity",
    "w_wendland",
    "grad_w_wendland",
    "wendland_coefficient",
]


def poly6_coefficient(h: float) -> float:
    """``315 / (64 pi h^9)``: W_poly6(r) = coefficient * (h^2 - r^2)^3."""
    return 315.0 / (64.0 * math.pi * h**9)


def spiky_gradient_coefficient(h: float) -> float:
    """``45 / (pi h^6)``: gradW_spiky(r) = -coefficient * (h - r)^2 * r_vec / |r|."""
    return 45.0 / (math.pi * h**6)


def viscosity_laplacian_coefficient(h: float) -> float:
    """``45 / (pi h^6)``: lapW_visc(r) = coefficient * (h - r) = 45/(pi h^5) (1 - r/h)."""
    return 45.0 / (math.pi * h**6)


def w_poly6(r: np.ndarray | float, h: float) -> np.ndarray:
    """W_poly6(r, h) = 315/(64 pi h^9) (h^2 - r^2)^3 for r < h, else 0. Fed with the distance
    r (the deck's code fed it r^2 and squared it again)."""
    r = np.asarray(r, dtype=np.float64)
    q = np.clip(h * h - r * r, 0.0, None)
    return poly6_coefficient(h) * q**3


def w_spiky(r: np.ndarray | float, h: float) -> np.ndarray:
    """W_spiky(r, h) = 15/(pi h^6) (h - r)^3 for r < h: the kernel whose gradient is used for
    pressure (it does not vanish at r = 0, so close particles keep repelling)."""
    r = np.asarray(r, dtype=np.float64)
    return 15.0 / (math.pi * h**6) * np.clip(h - r, 0.0, None) ** 3


def grad_w_spiky(r_vec: np.ndarray, h: float) -> np.ndarray:
    """gradW_spiky(r_vec, h) = -45/(pi h^6) (h - r)^2 r_vec/|r| for 0 < r < h, else 0.
    ``r_vec`` has shape (..., 3); it points from the neighbour j to the particle i."""
    r_vec = np.asarray(r_vec, dtype=np.float64)
    r = np.linalg.norm(r_vec, axis=-1, keepdims=True)
    safe = np.where(r > 0.0, r, 1.0)
    mag = -spiky_gradient_coefficient(h) * np.clip(h - r, 0.0, None) ** 2
    return np.where(r > 0.0, mag * r_vec / safe, 0.0)


def w_viscosity(r: np.ndarray | float, h: float) -> np.ndarray:
    """W_visc(r, h) = 15/(2 pi h^3) (-r^3/(2h^3) + r^2/h^2 + h/(2r) - 1) for 0 < r < h,
    the kernel whose Laplacian is positive everywhere (Müller 2003, eq. 21)."""
    r = np.asarray(r, dtype=np.float64)
    safe = np.where(r > 0.0, r, h)
    val = (
        15.0
        / (2.0 * math.pi * h**3)
        * (-(safe**3) / (2 * h**3) + safe**2 / h**2 + h / (2 * safe) - 1.0)
    )
    return np.where((r > 0.0) & (r < h), val, 0.0)


def lap_w_viscosity(r: np.ndarray | float, h: float) -> np.ndarray:
    """lapW_visc(r, h) = 45/(pi h^6) (h - r) for r < h, else 0."""
    r = np.asarray(r, dtype=np.float64)
    return viscosity_laplacian_coefficient(h) * np.clip(h - r, 0.0, None)


def wendland_coefficient(h: float) -> float:
    """``21 / (2 pi h^3)``: W_wendland(r) = coefficient * (1 - q)^4 (1 + 4 q), q = r/h."""
    return 21.0 / (2.0 * math.pi * h**3)


def w_wendland(r: np.ndarray | float, h: float) -> np.ndarray:
    """The Wendland C2 kernel with support radius h: 21/(2 pi h^3) (1 - q)^4 (1 + 4 q) for
    q = r/h < 1, else 0. Smooth (C2) at the origin, unlike the spiky kernel's cusp, so its
    lattice sums are close to their continuum values: at h = 3 spacings the first moment of
    its gradient over a cubic lattice is 1.0006 (the spiky kernel's at 2 spacings: 0.956),
    which is what a pressure force balancing gravity needs."""
    q = np.asarray(r, dtype=np.float64) / h
    t = np.clip(1.0 - q, 0.0, None)
    return wendland_coefficient(h) * t**4 * (1.0 + 4.0 * q)


def grad_w_wendland(r_vec: np.ndarray, h: float) -> np.ndarray:
    """gradW_wendland(r_vec, h) = -20 C q (1 - q)^3 / h * r_vec/|r| (C = 21/(2 pi h^3)),
    i.e. -20 C (1 - q)^3 r_vec / h^2; ``r_vec`` (..., 3) points from j to i."""
    r_vec = np.asarray(r_vec, dtype=np.float64)
    q = np.linalg.norm(r_vec, axis=-1, keepdims=True) / h
    t = np.clip(1.0 - q, 0.0, None)
    return -20.0 * wendland_coefficient(h) * t**3 * r_vec / (h * h)


def lattice_kernel_sum(spacing: float, h: float, kernel: str = "poly6") -> float:
    """sum_j W(|x_j|, h) over a cubic lattice of the given spacing, the origin included, for
    ``kernel`` 'poly6' (the deck's solvers) or 'wendland' (the accurate solver): the density
    of an interior lattice particle of unit mass. Dividing the rest density by it gives the
    particle mass that starts the lattice at rest density."""
    n = int(math.ceil(h / spacing))
    axis = np.arange(-n, n + 1, dtype=np.float64) * spacing
    gx, gy, gz = np.meshgrid(axis, axis, axis, indexing="ij")
    r = np.sqrt(gx * gx + gy * gy + gz * gz)
    w = {"poly6": w_poly6, "wendland": w_wendland}[kernel]
    return float(w(r, h).sum())


def lattice_gradient_sum2(spacing: float, h: float) -> float:
    """sum_j |gradW_spiky(x_j, h)|^2 over a cubic lattice of the given spacing, the origin
    left out (its gradient is 0): times (m/rho0)^2 it is sum_k |grad_k C_i|^2 of the PBF
    density constraint of an interior lattice particle (the own term, |sum_j gradW|^2,
    vanishes by symmetry), the scale that makes the PBF relaxation and s_corr scale-free."""
    n = int(math.ceil(h / spacing))
    axis = np.arange(-n, n + 1, dtype=np.float64) * spacing
    gx, gy, gz = np.meshgrid(axis, axis, axis, indexing="ij")
    r_vec = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    return float((grad_w_spiky(r_vec, h) ** 2).sum())
