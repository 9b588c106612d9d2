"""PBF's constant record, declared once: the Numba kernels take it as it is, the Warp
backend copies it into a struct generated from the same fields
(:func:`hybridfluid.backends.warp_kernels.struct_of`)."""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["PBFConsts"]


class PBFConsts(NamedTuple):
    """Constants of the PBF kernels, in the state's float type. With s = r/h,
    m W_poly6 = m_poly6 (1 - s^2)^3 and m/rho0 gradW_spiky_ij = -k_grad (1 - s)^2 x_ij / s."""

    inv_h2: float
    r_min2: float
    """Added to r^2/h^2 so that a particle's own term divides by no zero (its x_ij is 0)."""
    m_poly6: float
    """particle mass x 315/(64 pi h^3), kg/m^3."""
    k_grad: float
    """m/rho0 x 45/(pi h^5), 1/m^2 (x_ij / s carries the remaining metre)."""
    m_grad: float
    """particle mass x 45/(pi h^5): gradients weighted by m/rho_j (vorticity)."""
    rho0: float
    inv_rho0: float
    eps: float
    """Relaxation of lambda, 1/m^2: pbf_relaxation x sum_k |grad_k C|^2 of a full lattice
    neighbourhood."""
    s_corr_k: float
    """scorr_k / (sum_k |grad_k C|^2 of a full neighbourhood + eps), m^2: s_corr in units of
    the lambda of a unit constraint error."""
    max_move: float
    """The most a projection pass may move a particle, m (MAX_MOVE x h)."""
    inv_w_dq: float
    """1 / (1 - scorr_dq^2)^3: W_poly6(r) / W_poly6(dq h) = (1 - s^2)^3 inv_w_dq."""
    n_bit0: float
    """The bits of scorr_n (1 or 0): (W/W_dq)^n = prod_{b set} (W/W_dq)^(2^b), by squarings
    and selects on the bits, which keeps the loop a vector loop (there is no SVML here for a
    vector pow). It is still 40 % of the delta_p pass: 3.15 ms at 20k particles, 2.08 ms
    without s_corr, 3.49 ms with the bits as 0/1 factors (1 thread)."""
    n_bit1: float
    n_bit2: float
    n_bit3: float
    gx: float
    gy: float
    gz: float
    lo_x: float
    lo_y: float
    lo_z: float
    hi_x: float
    hi_y: float
    hi_z: float
    """The box shrunk by the particles' radius, half a spacing: the wall contact."""
