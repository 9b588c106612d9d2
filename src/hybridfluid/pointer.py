"""Pointer forcing on the host: which particle a ray meets first, and the push that sets the
velocity of the particles near it. A shared service: the Numba backend runs it on the
state, the Warp backend on the host copy while that copy is the current one."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["hit_on_host", "pointer_hit", "pointer_push", "push_on_host"]


@njit(cache=True, nogil=True, inline="always")
def _ray(pos, i, origin, direction):
    """(t, d^2): particle i's parameter along the ray and its squared distance from it."""
    wx = pos[0, i] - origin[0]
    wy = pos[1, i] - origin[1]
    wz = pos[2, i] - origin[2]
    t = wx * direction[0] + wy * direction[1] + wz * direction[2]
    return t, wx * wx + wy * wy + wz * wz - t * t


@njit(cache=True, nogil=True, parallel=True)
def pointer_hit(pos, origin, direction, radius):
    """Smallest ray parameter t >= 0 of a particle within ``radius`` of the ray (inf if none)."""
    n = pos.shape[1]
    r2 = radius * radius
    best = np.inf
    for i in prange(n):
        t, d2 = _ray(pos, i, origin, direction)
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
        t, d2 = _ray(pos, i, origin, direction)
        if t >= t_lo and t <= t_hi and d2 < r2:
            vel[0, i] = velocity[0]
            vel[1, i] = velocity[1]
            vel[2, i] = velocity[2]
            count += 1
    return count


def hit_on_host(state, origin, direction, radius: float, f) -> float:
    """:func:`pointer_hit` on a :class:`~hybridfluid.state.ParticleState` (``f``: the
    backend's float type, which the radius takes)."""
    return float(pointer_hit(state.pos, origin, direction, f(radius)))


def push_on_host(state, origin, direction, radius, t_lo, t_hi, velocity, f) -> int:
    """:func:`pointer_push` on a :class:`~hybridfluid.state.ParticleState` (the radius and
    the segment in the backend's float type ``f``)."""
    return int(
        pointer_push(
            state.pos,
            state.vel,
            origin,
            direction,
            f(radius),
            f(t_lo),
            f(t_hi),
            np.asarray(velocity, dtype=np.float64),
        )
    )
