"""What a solver asks of a backend: the contract every backend meets, as
:class:`typing.Protocol` classes (checked by the tests against both backends).

A backend owns the particles' work buffers during a step and the services every method
shares: the neighbour grid and the counting sort by cell (:meth:`Backend.bin`, or
:meth:`Backend.sort_source` and :meth:`Backend.sort_by_cell` for a method that bins other
positions), the equations of state, the reductions, the write-back, and pointer forcing.
Each method's own kernels live in its folder, one module per backend
(``solver/<method>/numba.py``, ``solver/<method>/warp.py``), as a ``Stages`` class that
takes the backend and launches over its buffers (:func:`hybridfluid.solver.base.stages`).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..grid import GridSpec
from ..state import ParticleState

__all__ = ["Backend", "Buffers", "ResidentBackend"]


class Buffers(Protocol):
    """One set of sorted particle arrays (NumPy on the CPU, Warp arrays on a device)."""

    pos: Any
    vel: Any
    ids: Any


@runtime_checkable
class Backend(Protocol):
    """The services a solver's stages use. One instance serves one particle count and
    precision; a step is :meth:`begin`, the solver's substeps, :meth:`finish` (or
    :meth:`abandon` after a blow-up)."""

    name: str
    """The name :func:`hybridfluid.backends.make_backend` takes; also the module name of
    each method's kernels for it (``solver/<method>/<name>.py``)."""
    n: int
    dtype: np.dtype
    resident: bool
    """Whether the state stays on the backend's device between steps
    (:class:`ResidentBackend`)."""

    # the sorted work arrays of the current step
    cur: Buffers | None
    rho: Any
    inv_rho: Any
    p: Any
    p_rho2: Any
    acc: Any
    # the neighbour grid of the last bin
    grid: GridSpec | None
    grid_key: tuple | None
    """Changes whenever the grid does (a method's static particles re-sort on it)."""
    start: Any
    cell: Any

    def f(self, value: float) -> Any:
        """A scalar in the state's float type."""

    def begin(self, state: ParticleState) -> None:
        """Start a step from the user-visible state."""

    def bin(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Sort the particles into cells of edge >= h (the grid of
        :func:`hybridfluid.grid.make_grid`) and reorder every array by cell into ``cur``."""

    def ensure_grid(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Rebuild the grid if h or the box changed."""

    def sort_source(self) -> tuple[Buffers, Buffers]:
        """(the buffers to sort from, the buffers to sort into): a method that bins other
        positions than ``cur.pos`` (PBF's predicted ones) sorts those with
        :meth:`sort_by_cell` and gathers from the source into the destination itself."""

    def sort_by_cell(self, pos: Any, ids: Any) -> None:
        """Counting sort of ``pos`` (rows of particles ``ids``) by cell, each cell in id
        order: the permutation, ``cell`` and ``start``."""

    def set_current(self, buffers: Buffers) -> None:
        """``buffers`` hold the sorted particles from now on (after a method's own gather)."""

    def pressure(self, eos: str, rest_density: float, stiffness: float, clamp: bool) -> None:
        """p and p/rho^2 from rho by the named equation of state ('ideal': stiffness k,
        'tait': B = rho0 c0^2 / 7)."""

    def max_speed2(self) -> float:
        """Largest |v|^2 of the current particles."""

    def max_accel2(self) -> float:
        """Largest |a|^2 in ``acc``."""

    def speed_check(self, limit: float) -> tuple[float, int]:
        """(largest |v|^2, count of particles non-finite or faster than ``limit``)."""

    def finish(self) -> None:
        """Write the sorted arrays back into the state, in stable particle order."""

    def abandon(self) -> None:
        """Drop the current step's work (after a blow-up): the state keeps the last good
        values."""

    def pointer_hit(self, state: ParticleState, origin, direction, radius: float) -> float:
        """Ray parameter of the nearest particle within radius of the ray (inf if none)."""

    def pointer_push(
        self, state: ParticleState, origin, direction, radius, t_lo, t_hi, velocity
    ) -> int:
        """Set the velocity of the particles near the ray segment; returns their count."""


@runtime_checkable
class ResidentBackend(Backend, Protocol):
    """A backend whose state lives on its device between steps: the simulation asks for
    copies (the Warp backend; see :mod:`hybridfluid.backends.warp_backend`)."""

    def adopt_state(self, state: ParticleState) -> ParticleState:
        """The state to use as the host mirror (pinned memory on CUDA)."""

    def download(self, state: ParticleState) -> None:
        """Refresh the host state if the device moved on since the last copy."""

    def host_changed(self) -> None:
        """The host state may be written: it is the master until the next step."""
