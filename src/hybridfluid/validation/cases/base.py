"""What the validation cases share: the :class:`Case` they derive from, the particle count
of a resolution, the stepper that moves the progress bar, the settings a report lists and
the largest error against a reference series.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ...scenes import Scene, load_scene, resolve
from ..model import CaseResult

QUICK_FRACTION = 0.2
"""A --quick run simulates this fraction of each case's duration (tolerances unchecked)."""

Tick = Callable[[float], None]
"""Told the simulated time done so far in the case (for the progress bar)."""

# Aim for this much wall time per call into the engine (as `hybridfluid run`): the bar moves.
_CHUNK_SECONDS = 0.2


def particles_for(scene: Scene, length: float, resolution: int) -> int:
    """The particle count that puts ``resolution`` spacings across ``length``: the fluid
    volume over (length / resolution)^3."""
    volume = sum(r.volume for r in scene.regions)
    return max(1, int(round(volume / (length / resolution) ** 3)))


class _Stepper:
    """Advances a simulation to given times in batches of about 0.2 s of wall time,
    telling ``tick`` the case's simulated time (``offset`` + the simulation's) after each."""

    def __init__(self, sim: Any, tick: Tick | None, offset: float = 0.0) -> None:
        self.sim, self.tick, self.offset = sim, tick, offset
        self.chunk = 1  # the first batch may compile the kernels: one step

    def to(self, t: float) -> None:
        sim = self.sim
        while sim.time < t:
            steps0, wall0 = sim.steps, time.perf_counter()
            sim.advance_to(t, max_steps=self.chunk)
            done, took = sim.steps - steps0, time.perf_counter() - wall0
            if done and took > 0:
                self.chunk = max(1, min(100_000, int(done / took * _CHUNK_SECONDS)))
            if self.tick is not None:
                self.tick(self.offset + sim.time)


def _settings(sim: Any, resolution: int, length_text: str, backend: str) -> dict[str, Any]:
    """The settings a reader needs to judge a case: resolution, counts, the solver's
    parameters that matter."""
    p = sim.params
    n_boundary = resolve(sim.scene).boundary.shape[0]
    out: dict[str, Any] = {
        "scene": sim.scene.source,
        "resolution R": resolution,
        "characteristic length": length_text,
        "fluid particles": sim.n,
        "boundary particles": n_boundary,
        "spacing (m)": sim.spacing,
        "backend": backend,
        "precision": p.precision,
        "solver": p.solver,
    }
    if p.solver == "flip":
        out.update(
            {
                "flip_transfer": p.flip_transfer,
                "flip_cell (spacings)": p.flip_cell,
                "rest_density (kg/m^3)": p.rest_density,
                "gravity (m/s^2)": list(p.gravity),
                "flip_cfl (cells)": p.flip_cfl,
                "flip_time_step (s)": p.flip_time_step,
                "flip_tolerance (1/s)": p.flip_tolerance,
                "flip_pressure_solver": p.flip_pressure_solver,
                "flip_volume_correction": p.flip_volume_correction,
            }
        )
        if p.flip_transfer == "flip":
            out["flip_blend"] = p.flip_blend
        return out
    out |= {
        "boundary": p.boundary,
        "smoothing_length h (m)": p.smoothing_length,
        "h / spacing": p.smoothing_length / sim.spacing,
        "particle_mass (kg)": p.particle_mass,
        "rest_density (kg/m^3)": p.rest_density,
        "eos": p.eos,
        "sound_speed (m/s)": p.sound_speed,
        "clamp_pressure": p.clamp_pressure,
        "viscosity_model": p.viscosity_model,
    }
    if p.viscosity_model == "artificial":
        out["artificial_alpha"] = p.artificial_alpha
    else:
        out["viscosity (Pa s)"] = p.viscosity
    out.update(
        {
            "gravity (m/s^2)": list(p.gravity),
            "time_stepping": p.time_stepping,
            "cfl_number": p.cfl_number,
            "time_step (s)": p.time_step,
        }
    )
    return out


def _finish_settings(settings: dict[str, Any], sim: Any) -> None:
    settings["simulated time (s)"] = sim.time
    settings["steps"] = sim.steps
    settings["stepping wall time (s)"] = round(sim.wall_seconds, 2)
    if sim.wall_seconds > 0:
        settings["particle-steps/s"] = f"{sim.steps * sim.n / sim.wall_seconds:.3g}"


class Case:
    """A validation case: a built-in scene, a characteristic length, a duration."""

    name: str = ""
    title: str = ""
    scene_name: str = ""
    description: str = ""
    duration: float = 0.0
    """Simulated seconds of one run at full length."""
    runs: int = 1
    """Simulations the case runs (each ``duration`` long)."""

    def characteristic_length(self, scene: Scene) -> float:
        raise NotImplementedError

    def length_text(self, scene: Scene) -> str:
        raise NotImplementedError

    def base_scene(self, overrides: dict[str, Any] | None = None) -> Scene:
        """The case's scene file, with ``overrides`` (particles is the resolution's)."""
        return load_scene(self.scene_name, **(overrides or {}))

    def scene(self, resolution: int, overrides: dict[str, Any] | None = None) -> Scene:
        """The scene at ``resolution``: its particle count set from R."""
        scene = self.base_scene(overrides)
        n = particles_for(scene, self.characteristic_length(scene), resolution)
        return scene.with_overrides(particles=n)

    def scenes(self, resolution: int) -> list[Scene]:
        """Every scene the case runs at ``resolution``."""
        return [self.scene(resolution)]

    def check(self, resolution: int, backend: str = "numba") -> None:
        """Build the case's simulations at ``resolution`` without stepping them: raises
        ParamError or SceneError when the solver refuses one (a periodic axis too short for
        the kernel at a coarse R, say)."""
        for scene in self.scenes(resolution):
            _simulation(scene, backend)

    def total_time(self, quick: bool) -> float:
        """Simulated seconds the progress bar counts."""
        return self.runs * self.duration * (QUICK_FRACTION if quick else 1.0)

    def list_line(self) -> str:
        return self.title

    def run(
        self,
        resolution: int,
        *,
        quick: bool = False,
        backend: str = "numba",
        tick: Tick | None = None,
        overrides: dict[str, Any] | None = None,
    ) -> CaseResult:
        raise NotImplementedError

    def _result(self, scene: Scene, resolution: int, quick: bool) -> CaseResult:
        return CaseResult(
            name=self.name,
            title=self.title,
            description=self.description,
            resolution=resolution,
            characteristic_length=self.length_text(scene),
            quick=quick,
        )

    def _start(
        self, resolution: int, overrides: dict[str, Any] | None, quick: bool, backend: str
    ) -> tuple[Scene, CaseResult, Any, dict[str, Any]]:
        """How a case of one simulation begins: its scene at ``resolution``, the empty
        result, the simulation and the settings the report lists."""
        scene = self.scene(resolution, overrides)
        result = self._result(scene, resolution, quick)
        sim = _simulation(scene, backend)
        return scene, result, sim, _settings(sim, resolution, result.characteristic_length, backend)


def _simulation(scene: Scene, backend: str) -> Any:
    from ...simulation import Simulation

    return Simulation(scene, backend=backend)


def _blow_up_types() -> tuple[type[BaseException], ...]:
    from ...simulation import BlowUpError

    return (BlowUpError,)


def _max_abs_error(t_sim, y_sim, t_ref, y_ref, t_max: float) -> tuple[float | None, int]:
    """max |y_sim(t_ref) - y_ref| over the reference points with t_ref <= t_max (y_sim
    interpolated linearly in t), and how many points that was."""
    sel = np.asarray(t_ref) <= t_max + 1e-9
    if not sel.any() or len(t_sim) < 2:
        return None, 0
    err = np.abs(np.interp(t_ref[sel], t_sim, y_sim) - y_ref[sel])
    return float(err.max()), int(sel.sum())
