"""Pointer forcing on the host: which particle a ray meets first, and the push that sets the
velocity of the particles near it. A shared service: the Numba backend runs it on the
state, the Warp backend on the host copy while that copy is the current one."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["pointer_hit", "pointer_push"]


@njit(cache=True, nogil=True, parallel=True)
def pointer_hit(pos, origin, direction, radius):
    """Smallest ray parameter t >= 0 of a particle within ``radius`` of the ray (inf if none)."""
    n = pos.shape[1]
    r2 = radius * radius
    best = np.inf
    for i in prange(n):
        wx = pos[0, i] - origin[0]
        wy = pos[1, i] - origin[1]
        wz = pos[2, i] - origin[2]
        t = wx * direction[0] + wy * direction[1] + wz * direction[2]
        d2 = wx * wx + wy * wy + wz * wz - t * t
        if t >= 0.0 and d2 < r2:
            best = min(best, t)
    return best


@njit(cache=True, nogil=True, parallel=True)
def pointer_push(pos, vel, origin, direction, radius, t_lo, t_hi, velocity):
    """Give every particle within ``radius`` of the ray, at ray parameter t in [t_lo, t_hi],
    the forced velocity. Returns how many were pushed."""
    n = pos.shape[1]
    r2 = radius * radius
    count = 0
    for i in prange(n):
        wx = pos[0, i] - origin[0]
        wy = pos[1, i] - origin[1]
        wz = pos[2, i] - origin[2]
        t = wx * direction[0] + wy * direction[1] + wz * direction[2]
        d2 = wx * wx + wy * wy + wz * wz - t * t
        if t >= t_lo and t <= t_hi and d2 < r2:
            vel[0, i] = velocity[0]
            vel[1, i] = velocity[1]
            vel[2, i] = velocity[2]
            count += 1
    return count
