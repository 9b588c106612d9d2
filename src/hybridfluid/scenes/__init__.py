"""Scenes: declarative TOML files, and the pure function that turns one into particles.

A scene file has top-level keys (``name``, ``description``, ``particles``, ``seed``), a
``[domain]`` table (the box, and its ``periodic`` axes), one or more ``[[fluid]]`` regions,
any number of ``[[obstacle]]`` solids (boxes and spheres) and a ``[params]`` table of
:mod:`hybridfluid.params` values. Unknown keys are errors that name the key. Derived values
(particle spacing, smoothing length, mass, sound speed, ...) are computed by
:func:`resolve` and never written back into the scene; a run records them under
``[derived]``, which the loader accepts and ignores.

A scene name without a path separator and without the ``.toml`` suffix is always a built-in
scene (a file or folder of that name in the working directory does not shadow it: a
:class:`SceneNameWarning` says it exists); anything else is a file path.

Limits that keep a bad scene from exhausting memory or overflowing before it is checked:
coordinates within +-:data:`MAX_COORDINATE` m, lengths of at least :data:`MIN_LENGTH` m,
region speeds up to :data:`MAX_REGION_SPEED` m/s, ``smoothing_length`` within
:data:`H_OVER_SPACING` of the particle spacing (checked before the lattice sums), scene
files up to :data:`MAX_SCENE_FILE_BYTES`; and :func:`resolve` estimates the memory a scene
needs (:func:`estimate_memory`: fluid and boundary particles, grid cells) and refuses one
above :func:`memory_limit` (half the physical memory; the environment variable
``HYBRIDFLUID_MAX_MEMORY_GB`` sets another limit) before it allocates anything.

The package holds one thing a module, and this module names them all:

- :mod:`.model`: :class:`Scene`, :class:`FluidRegion`, :class:`Obstacle`, :class:`Resolved`,
  :data:`SCENE_SPECS`, :class:`SceneError`;
- :mod:`.parse`: a parsed file's tables to a checked scene (:func:`scene_from_dict`) and the
  loader's limits;
- :mod:`.load`: built-in scenes and scene files (:func:`load_scene`,
  :func:`builtin_scene_names`, :class:`SceneNameWarning`);
- :mod:`.build`: the fluid and boundary particles (:func:`boundary_particles`);
- :mod:`.memory`: :func:`estimate_memory` and :func:`memory_limit`;
- :mod:`.solver_rules`: what a scene assumes of its solver (:data:`H_OVER_SPACING`,
  :func:`density_kernel`, the default smoothing length, boundary particles, grids, the
  geometry the accurate solver alone takes);
- :mod:`.resolution`: :func:`resolve`, the scene to particles and concrete parameters.
"""

from __future__ import annotations

# The names of __all__, and (aliased: they were outside it) three that the session, the tests
# and the benchmarks import by name.
from .build import _lattice_box as _lattice_box
from .build import boundary_particles as boundary_particles
from .load import SceneNameWarning, builtin_scene_names, load_scene
from .memory import MEMORY_LIMIT_VARIABLE, MemoryEstimate, estimate_memory, memory_limit
from .model import SCENE_SPECS, FluidRegion, Obstacle, Resolved, Scene, SceneError
from .parse import MAX_COORDINATE, MAX_REGION_SPEED, MIN_LENGTH
from .parse import scene_from_dict as scene_from_dict
from .resolution import resolve
from .solver_rules import (
    H_OVER_SPACING,
    density_kernel,
    geometry_problem,
    h_over_spacing_problem,
)

__all__ = [
    "H_OVER_SPACING",
    "MAX_COORDINATE",
    "MAX_REGION_SPEED",
    "MEMORY_LIMIT_VARIABLE",
    "MIN_LENGTH",
    "SCENE_SPECS",
    "FluidRegion",
    "MemoryEstimate",
    "Obstacle",
    "Resolved",
    "Scene",
    "SceneError",
    "SceneNameWarning",
    "builtin_scene_names",
    "density_kernel",
    "estimate_memory",
    "geometry_problem",
    "h_over_spacing_problem",
    "load_scene",
    "memory_limit",
    "resolve",
]
