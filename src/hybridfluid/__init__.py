"""Hybrid Fluid: an SPH fluid simulator (Müller et al. 2003 kernels, a uniform grid for
neighbour search, Numba on the CPU).

    >>> import hybridfluid
    >>> sim = hybridfluid.Simulation(hybridfluid.load_scene("dam_break", particles=5000))
    >>> sim.run(0.1)
    >>> sim.state.x.shape  # doctest: +SKIP
    (5070, 3)
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .params import FluidParams, ParamError
from .scenes import Scene, SceneError, builtin_scene_names, load_scene
from .simulation import BlowUpError, Simulation

try:
    __version__ = version("hybridfluid")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "BlowUpError",
    "FluidParams",
    "ParamError",
    "Scene",
    "SceneError",
    "Simulation",
    "__version__",
    "builtin_scene_names",
    "load_scene",
]
