"""The ballistic solver's kernel on the Numba backend, and its ``Stages``."""

from __future__ import annotations

from numba import njit, prange

from .consts import BallisticConsts

__all__ = ["Stages", "fall"]


@njit(cache=True, nogil=True, parallel=True)
def fall(pos, vel, dt, c):
    """v += dt g; x += dt v, clamped into the box (the velocity into a wall is dropped).
    Returns (largest |v|^2, count of particles non-finite or faster than the limit)."""
    n = pos.shape[1]
    g = (c.gx, c.gy, c.gz)
    lo = (c.lo_x, c.lo_y, c.lo_z)
    hi = (c.hi_x, c.hi_y, c.hi_z)
    vmax2 = c.limit2 - c.limit2
    bad = 0
    for i in prange(n):
        for a in range(3):
            v = vel[a, i] + dt * g[a]
            x = pos[a, i] + dt * v
            if x < lo[a]:
                x = lo[a]
                v = max(v, 0.0)
            elif x > hi[a]:
                x = hi[a]
                v = min(v, 0.0)
            pos[a, i] = x
            vel[a, i] = v
        v2 = vel[0, i] ** 2 + vel[1, i] ** 2 + vel[2, i] ** 2
        if not (v2 <= c.limit2):
            bad += 1
        vmax2 = max(vmax2, v2)
    return vmax2, bad


class Stages:
    """The ballistic step over a Numba backend's sorted buffers."""

    def __init__(self, backend) -> None:
        self.b = backend

    def fall(self, dt: float, c: BallisticConsts) -> tuple[float, int]:
        b = self.b
        vmax2, bad = fall(b.cur.pos, b.cur.vel, b.f(dt), c)
        return float(vmax2), int(bad)
