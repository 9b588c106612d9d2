"""The time-varying particle state, as a struct of arrays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ParticleState"]


@dataclass(eq=False)
class ParticleState:
    """Particle arrays in stable particle order (particle ``k`` is always row ``k``).

    Positions and velocities are stored component-major, shape (3, N), so each component is
    one contiguous array for the compiled loops; :attr:`x` and :attr:`v` are (N, 3) *views*
    of them, writable, and stay valid across steps (the solver reorders particles by grid
    cell inside a step and writes the result back into these same buffers).
    """

    pos: np.ndarray
    """(3, N) float32/float64, m: positions, component-major."""
    vel: np.ndarray
    """(3, N) float32/float64, m/s: velocities, component-major."""
    rho: np.ndarray
    """(N,) kg/m^3: density from the last step's summation."""
    p: np.ndarray
    """(N,) Pa: pressure from the last step's equation of state."""

    @classmethod
    def from_positions(
        cls, x: np.ndarray, *, dtype: np.dtype, rest_density: float
    ) -> ParticleState:
        """A state at rest at positions ``x`` (N, 3), density rest_density, pressure 0."""
        x = np.asarray(x)
        n = x.shape[0]
        pos = np.ascontiguousarray(x.T, dtype=dtype)
        return cls(
            pos=pos,
            vel=np.zeros((3, n), dtype=dtype),
            rho=np.full(n, rest_density, dtype=dtype),
            p=np.zeros(n, dtype=dtype),
        )

    @property
    def n(self) -> int:
        """Number of particles."""
        return self.pos.shape[1]

    @property
    def dtype(self) -> np.dtype:
        """Floating-point type of every array."""
        return self.pos.dtype

    @property
    def x(self) -> np.ndarray:
        """(N, 3) view of the positions, m."""
        return self.pos.T

    @property
    def v(self) -> np.ndarray:
        """(N, 3) view of the velocities, m/s."""
        return self.vel.T

    def copy(self) -> ParticleState:
        """A deep copy (no buffer shared)."""
        return ParticleState(
            pos=self.pos.copy(), vel=self.vel.copy(), rho=self.rho.copy(), p=self.p.copy()
        )
