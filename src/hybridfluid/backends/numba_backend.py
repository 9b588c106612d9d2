"""The Numba CPU backend: the work buffers of a step and the services every method shares
(:class:`~.base.Backend`); each method's kernels for it are in ``solver/<method>/numba.py``.

Inside a step the particles live in sorted work buffers (sorted by grid cell for memory
locality, re-sorted every substep); :meth:`NumbaBackend.finish` writes them back, in stable
particle order, into the :class:`~hybridfluid.state.ParticleState` the user sees.
"""

from __future__ import annotations

import numpy as np

from ..grid import GridSpec, make_grid
from ..pointer import hit_on_host, push_on_host
from ..state import ParticleState
from . import numba_kernels as k

__all__ = ["NumbaBackend"]


class _Buffers:
    """One set of sorted particle arrays."""

    def __init__(self, n: int, dtype: np.dtype) -> None:
        self.pos = np.zeros((3, n), dtype=dtype)
        self.vel = np.zeros((3, n), dtype=dtype)
        self.ids = np.zeros(n, dtype=np.int64)


class _StateView:
    """The state at the start of a step, seen as a buffer set (in particle order)."""

    def __init__(self, pos: np.ndarray, vel: np.ndarray, ids: np.ndarray) -> None:
        self.pos, self.vel, self.ids = pos, vel, ids


class NumbaBackend:
    """The :class:`~.base.Backend` services on the CPU: the sorted buffers, the binning, the
    equations of state, the reductions, the write-back, pointer forcing.

    One instance serves one particle count and precision (the simulation makes a new one on
    reset). Call :meth:`begin` before the substeps of a step and :meth:`finish` after them.
    """

    name = "numba"
    resident = False

    def __init__(self, n: int, dtype: np.dtype) -> None:
        self.n = n
        self.dtype = np.dtype(dtype)
        self._a = _Buffers(n, self.dtype)
        self._b = _Buffers(n, self.dtype)
        self._identity = np.arange(n, dtype=np.int64)
        self.rho = np.zeros(n, dtype=self.dtype)
        self.inv_rho = np.zeros(n, dtype=self.dtype)
        self.p = np.zeros(n, dtype=self.dtype)
        self.p_rho2 = np.zeros(n, dtype=self.dtype)
        self.acc = np.zeros((3, n), dtype=self.dtype)
        self.perm = np.zeros(n, dtype=np.int64)
        self.cell = np.zeros(n, dtype=np.int64)
        self._cell_of = np.zeros(n, dtype=np.int64)
        self._by_id = np.zeros(n, dtype=np.int64)
        self.grid_key: tuple | None = None
        self.grid: GridSpec | None = None
        self.start = np.zeros(1, dtype=np.uint32)
        self._fill = np.zeros(1, dtype=np.uint32)
        self.cur: _Buffers | None = None
        self._state: ParticleState | None = None
        self._start: _StateView | None = None

    def f(self, value: float) -> np.floating:
        """A scalar in the state's float type (keeps float32 loops in float32)."""
        return self.dtype.type(value)

    # --- the stages ------------------------------------------------------------------------

    def begin(self, state: ParticleState) -> None:
        """Start a step from the user-visible state."""
        self._state = state
        self._start = _StateView(state.pos, state.vel, self._identity)
        self.cur = None

    def ensure_grid(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """The grid follows h and the box: rebuilt whenever either changed."""
        key = (float(h), *map(float, lo), *map(float, hi))
        if key != self.grid_key:
            self.grid = make_grid(lo, hi, h)
            self.grid_key = key
            if self.start.shape[0] != self.grid.n_cells + 1:
                self.start = np.zeros(self.grid.n_cells + 1, dtype=np.uint32)
                self._fill = np.zeros(self.grid.n_cells, dtype=np.uint32)

    def sort_source(self) -> tuple[_Buffers, _Buffers]:
        """The buffer set to sort from (the state at the step's start, then the previous
        substep's sorted buffers) and the one to sort into."""
        if self.cur is None:
            return self._start, self._a
        return self.cur, (self._b if self.cur is self._a else self._a)

    def set_current(self, buffers: _Buffers) -> None:
        """``buffers`` hold the sorted particles from now on (after a method's own gather)."""
        self.cur = buffers

    def sort_by_cell(self, pos: np.ndarray, ids: np.ndarray) -> None:
        """Counting-sort rows ``pos`` (particle ids ``ids``) by cell, each cell in id order:
        ``perm``, ``cell`` and ``start`` (see :func:`hybridfluid.grid.counting_sort`)."""
        k.counting_sort(
            pos,
            ids,
            self.grid,
            self.start,
            self.perm,
            self.cell,
            self._cell_of,
            self._fill,
            self._by_id,
        )

    def bin(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Counting-sort the particles into cells of edge >= h and reorder every array by
        cell. The grid follows h and the box: it is rebuilt whenever either changed."""
        self.ensure_grid(h, lo, hi)
        src, dst = self.sort_source()
        self.sort_by_cell(src.pos, src.ids)
        k.gather(self.perm, src.pos, src.vel, src.ids, dst.pos, dst.vel, dst.ids)
        self.cur = dst

    def pressure(self, eos: str, rest_density: float, stiffness: float, clamp: bool) -> None:
        """Pressure from density by the named equation of state; ``stiffness`` is k for
        'ideal' and B = rho0 c0^2 / 7 for 'tait'."""
        fn = {"ideal": k.pressure_ideal, "tait": k.pressure_tait}[eos]
        fn(
            self.rho,
            self.inv_rho,
            self.f(rest_density),
            self.f(stiffness),
            bool(clamp),
            self.p,
            self.p_rho2,
        )

    def max_speed2(self) -> float:
        """Largest |v|^2 of the current particles."""
        vel = self._state.vel if self.cur is None else self.cur.vel
        return float(k.max_norm2(vel))

    def max_accel2(self) -> float:
        """Largest |a|^2 from the last force stage."""
        return float(k.max_norm2(self.acc))

    def speed_check(self, limit: float) -> tuple[float, int]:
        """(largest |v|^2, count of particles non-finite or faster than ``limit``)."""
        vmax2, bad = k.speed_check(self.cur.vel, self.f(limit * limit))
        return float(vmax2), int(bad)

    def finish(self) -> None:
        """Write the sorted arrays back into the state, in stable particle order."""
        st = self._state
        if self.cur is not None:
            k.scatter_back(
                self.cur.ids,
                self.cur.pos,
                self.cur.vel,
                self.rho,
                self.p,
                st.pos,
                st.vel,
                st.rho,
                st.p,
            )
        self.cur = None

    def abandon(self) -> None:
        """Drop the work of the current step (after a blow-up): the state keeps the last
        good values."""
        self.cur = None

    # --- pointer forcing (on the user-visible state, between steps) ---------------------------

    def pointer_hit(self, state: ParticleState, origin, direction, radius: float) -> float:
        """Ray parameter of the nearest particle within radius of the ray (inf if none)."""
        return hit_on_host(state, origin, direction, radius, self.f)

    def pointer_push(
        self, state: ParticleState, origin, direction, radius, t_lo, t_hi, velocity
    ) -> int:
        """Set the velocity of the particles near the ray segment; returns their count."""
        return push_on_host(state, origin, direction, radius, t_lo, t_hi, velocity, self.f)
