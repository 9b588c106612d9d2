"""The memory a scene needs once it runs (:func:`estimate_memory`) and the most it may need
(:func:`memory_limit`): a scene above the limit is refused before anything is allocated.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ..params import PARAM_SPECS, short_repr
from .build import _boundary_count
from .model import Scene, SceneError
from .solver_rules import grid_cells, uses_boundary_particles

MEMORY_LIMIT_VARIABLE = "HYBRIDFLUID_MAX_MEMORY_GB"
"""The environment variable that sets the memory limit of a scene, GiB."""
MEMORY_FRACTION = 0.5
"""The default memory limit: this fraction of the machine's physical memory (the rest for
the system, the browser of the viewer, the frames being written)."""
DEFAULT_MEMORY_LIMIT_GB = 8.0
"""The limit where the physical memory cannot be read (no os.sysconf)."""
# Bytes a particle or a grid cell takes once a simulation runs (measured, with margin: 250
# to 460 B per fluid particle for the numba backend in f32 and f64, PBF's extra buffers
# included; boundary particles keep position, velocity, pressure, cell and sort scratch).
FLUID_PARTICLE_BYTES = 512
BOUNDARY_PARTICLE_BYTES = 256
CELL_BYTES = 16


@dataclass(frozen=True)
class MemoryEstimate:
    """The memory a scene needs once it runs, by part (counts, and bytes in all)."""

    fluid: int
    """Fluid particles placed."""
    boundary: int
    """Boundary particles (solver 'accurate' with boundary 'particles'; else 0)."""
    cells: int
    """Cells of the neighbour grids."""

    @property
    def bytes(self) -> int:
        """The estimate, bytes."""
        return (
            self.fluid * FLUID_PARTICLE_BYTES
            + self.boundary * BOUNDARY_PARTICLE_BYTES
            + self.cells * CELL_BYTES
        )

    def parts_text(self) -> str:
        """'2,000 fluid particles, 28.5 million boundary particles, 67.1 million grid cells'."""
        parts = [f"{_count_text(self.fluid)} fluid particles"]
        if self.boundary:
            parts.append(f"{_count_text(self.boundary)} boundary particles")
        parts.append(f"{_count_text(self.cells)} grid cells")
        return ", ".join(parts)


def _count_text(n: int) -> str:
    if n < 10**6:
        return f"{n:,}"
    if n < 10**12:
        return f"{n / 1e6:.3g} million" if n < 10**9 else f"{n / 1e9:.3g} billion"
    return f"{float(n):.3g}"


def estimate_memory(scene: Scene, spacing: float, h: float, fluid: int) -> MemoryEstimate:
    """The memory ``scene`` needs at particle spacing ``spacing`` and smoothing length
    ``h`` with ``fluid`` particles placed: its particles and the cells of its neighbour
    grid (for the accurate solver: cells h/2 wide reaching h beyond the walls, for fluid and
    boundary particles each), each at the bytes it takes in a running simulation."""
    params = {**{k: s.default for k, s in PARAM_SPECS.items() if not s.derived}, **scene.params}
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    cells = grid_cells(params["solver"], lo, hi, h)
    boundary = _boundary_count(scene, spacing, h) if uses_boundary_particles(params) else 0
    return MemoryEstimate(fluid=fluid, boundary=boundary, cells=cells)


def memory_limit() -> tuple[float, str]:
    """The most memory a scene may need, bytes, and where the limit comes from: the
    environment variable HYBRIDFLUID_MAX_MEMORY_GB (GiB), else half the physical memory."""
    text = os.environ.get(MEMORY_LIMIT_VARIABLE, "").strip()
    if text:  # set and not empty
        try:
            gib = float(text)
        except ValueError:
            gib = math.nan
        if not (math.isfinite(gib) and gib > 0):
            raise SceneError(
                f"{MEMORY_LIMIT_VARIABLE} = {short_repr(text)}: expected a number of GiB > 0 (the "
                f"most memory a scene may need)"
            )
        return gib * 2**30, f"set by {MEMORY_LIMIT_VARIABLE}"
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        physical = -1
    if physical <= 0:
        return (
            DEFAULT_MEMORY_LIMIT_GB * 2**30,
            f"the default; set {MEMORY_LIMIT_VARIABLE} to change it",
        )
    return MEMORY_FRACTION * physical, (
        f"half of this machine's {physical / 2**30:.3g} GiB; set {MEMORY_LIMIT_VARIABLE} to "
        f"change it"
    )


def _check_memory(where: str, estimate: MemoryEstimate) -> None:
    limit, why = memory_limit()
    if estimate.bytes > limit:
        raise SceneError(
            f"{where}: this scene needs about {estimate.bytes / 2**30:.3g} GiB of memory "
            f"({estimate.parts_text()}); the limit is {limit / 2**30:.3g} GiB ({why}). "
            f"Fewer particles, a smaller domain or a larger smoothing length need less"
        )
