"""The resolution of a scene: the pure function (:func:`resolve`) from a scene to its
initial particles and concrete parameters, the derived ones (spacing, smoothing length,
mass, sound speed, ...) computed here and never written back into the scene.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..kernels import lattice_kernel_sum
from ..params import PARAM_SPECS, FluidParams
from .build import _fill_region, _fluid_count, boundary_particles
from .memory import _check_memory, estimate_memory
from .model import Resolved, Scene, SceneError, _param_value
from .solver_rules import (
    _check_geometry,
    _check_h_over_spacing,
    density_kernel,
    smoothing_length_per_spacing,
    uses_boundary_particles,
)


def _check_region_speeds(where: str, scene: Scene, max_speed: float, derived: bool) -> None:
    """A region faster than half of max_speed would stop the run as a blow-up at its first
    step (the simulation refuses it, as a max_speed too low): name the region's velocity."""
    for i, r in enumerate(scene.regions):
        speed = math.sqrt(sum(c * c for c in r.velocity))
        if 2.0 * speed > max_speed:
            how = "derived" if derived else "given"
            raise SceneError(
                f"{where}: fluid[{i}].velocity = {list(r.velocity)} ({speed:.4g} m/s) is "
                f"faster than half of max_speed = {max_speed:.4g} m/s ({how}): the run would "
                f"stop as a blow-up; lower the velocity or set max_speed >= {2.0 * speed:.4g}"
            )


def resolve(scene: Scene) -> Resolved:
    """Particles and concrete parameters of a scene: a pure function of the scene.

    Before anything is allocated, the smoothing length is checked against the spacing
    (:data:`H_OVER_SPACING`) and the memory the scene needs against :func:`memory_limit`;
    either raises :class:`SceneError` with the numbers."""
    where = scene.source or f"scene {scene.name!r}"
    volume = sum(r.volume for r in scene.regions)
    if not (math.isfinite(volume) and volume > 0):  # the loader's limits keep it finite
        raise SceneError(f"{where}: the fluid regions' volume is {volume:g} m^3")
    nominal = (volume / scene.particles) ** (1.0 / 3.0)
    counts = [max(1, int(round(scene.particles * r.volume / volume))) for r in scene.regions]
    given = scene.params
    defaults = {name: spec.default for name, spec in PARAM_SPECS.items() if not spec.derived}
    values = {**defaults, **given}
    _check_geometry(scene, values)
    per_spacing = smoothing_length_per_spacing(values["solver"])

    # sizes first: the particles, the smoothing length, the memory; then the arrays
    placed = sum(_fluid_count(r, nominal, c) for r, c in zip(scene.regions, counts, strict=True))
    s_about = (volume / placed) ** (1.0 / 3.0)
    h_about = given.get("smoothing_length", per_spacing * s_about)
    exact = all(r.shape == "box" or r.fill == "random" for r in scene.regions)
    _check_h_over_spacing(where, h_about, s_about, 1.0 if exact else 1.1)
    _check_memory(where, estimate_memory(scene, s_about, h_about, placed))

    rng = np.random.default_rng(scene.seed)
    chunks, vels = [], []
    for r, count in zip(scene.regions, counts, strict=True):
        pts = _fill_region(r, nominal, count, rng)
        chunks.append(pts)
        vels.append(np.broadcast_to(np.array(r.velocity), pts.shape))
    positions = np.concatenate(chunks)
    velocities = np.concatenate(vels).astype(np.float64)
    if len(positions) == 0:
        raise SceneError(f"scene {scene.name!r}: the fluid regions hold no particle")
    # the spacing of the particles actually placed (rounding the lattice counts moves it a
    # little off the nominal one): the fluid's volume per particle, to the 1/3
    s = (volume / len(positions)) ** (1.0 / 3.0)
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    # keep lattice points that sit exactly on a wall inside the box
    positions = np.clip(positions, lo + 1e-6 * s, hi - 1e-6 * s)
    # no fluid inside an obstacle, nor closer than half a spacing to its surface
    keep = np.ones(len(positions), dtype=bool)
    for ob in scene.obstacles:
        keep &= ob.signed_distance(positions) >= 0.5 * s
    positions, velocities = positions[keep], velocities[keep]
    if len(positions) == 0:
        raise SceneError(f"scene {scene.name!r}: the obstacles fill every fluid region")

    derived: dict[str, Any] = {}

    def derive(name: str, value: Any) -> None:
        if name not in given:
            values[name] = value
            derived[name] = value

    g = float(np.linalg.norm(values["gravity"]))
    fluid_top = float(positions[:, 1].max() + 0.5 * s - lo[1])
    derive("smoothing_length", per_spacing * s)
    h = values["smoothing_length"]
    _check_h_over_spacing(where, h, s)
    kernel = density_kernel(values["solver"])
    derive("particle_mass", values["rest_density"] / lattice_kernel_sum(s, h, kernel))
    derive("sound_speed", max(10.0 * math.sqrt(2.0 * g * fluid_top), 1.0))
    derive("pointer_radius", 4.0 * h)
    box_height = float(hi[1] - lo[1])
    derive("max_speed", max(100.0 * math.sqrt(2.0 * g * box_height), 20.0 * values["sound_speed"]))
    _check_region_speeds(where, scene, values["max_speed"], "max_speed" in derived)
    clean = {k: _param_value(k, v) for k, v in values.items()}
    derived_clean = {k: clean[k] for k in derived}
    derived_clean["particle_spacing"] = s
    boundary = (
        boundary_particles(scene, s, h) if uses_boundary_particles(values) else np.zeros((0, 3))
    )
    return Resolved(
        positions=positions,
        velocities=velocities,
        spacing=s,
        params=FluidParams(**clean),
        derived=derived_clean,
        boundary=boundary,
    )
