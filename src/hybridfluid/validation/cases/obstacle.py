"""A 3D dam break onto a box and a sphere: no fluid particle leaks into an obstacle or out
of the tank, the density error and the energy stay within their tolerances.
"""

from __future__ import annotations

import numpy as np

from ...scenes import Scene
from ..model import Metric, Panel, Plot, Series, Shape
from .base import QUICK_FRACTION, Case, _blow_up_types, _finish_settings, _Stepper


def leaks(scene: Scene, x: np.ndarray) -> tuple[int, np.ndarray]:
    """How many of the fluid particles ``x`` (N, 3) are inside an obstacle of ``scene``
    (``Obstacle.signed_distance < 0``) or outside its tank along an axis that is not
    periodic, and each particle's signed distance to the nearest obstacle (inf without
    obstacles)."""
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    closed = ~np.array(scene.periodic)
    sd = np.full(len(x), np.inf)
    for ob in scene.obstacles:
        sd = np.minimum(sd, ob.signed_distance(x))
    out_box = np.any(((x < lo) | (x > hi)) & closed, axis=1)
    return int(np.count_nonzero((sd < 0.0) | out_box)), sd


class ObstacleCase(Case):
    """A 3D dam break onto obstacles: no leaks, density, energy."""

    name = "obstacle"
    scene_name = "validate_obstacle"
    title = "3D dam break onto a box and a sphere: leaks, density error, energy"
    duration = 0.5
    FRAME_DT = 0.01
    DENSITY_TOLERANCE = 1.0  # %
    ENERGY_TOLERANCE = 1.0  # % of the initial potential energy
    description = (
        "A closed tank 4a x 2a x 1.5a (a = 0.05715 m); a column x in [0, a], y in [0, 2a] "
        "over the whole depth collapses onto a box on the floor (x 2.2a-2.6a, y 0-0.6a, "
        "z 0.45a-1.05a) and a sphere (centre 1.6a, 0.35a, 0.75a, radius 0.25a); 0.5 s. "
        "Checked every 0.01 s: no fluid particle inside an obstacle or outside the tank, "
        "the mean density error <= 1 %, and E_kin + E_pot never above its initial value "
        "by more than 1 % of the initial potential energy above the floor."
    )

    def characteristic_length(self, scene: Scene) -> float:
        # the column's height 2a: the 3D case's cost grows as R^3, and its checks are
        # guarantees (no leaks, density, energy) rather than a curve to resolve; at R = 20
        # it has 3,000 particles (R = 20 across its width a: 24,000, four minutes)
        r = scene.regions[0]
        return r.hi[1] - r.lo[1]

    def length_text(self, scene: Scene) -> str:
        return f"2a = {self.characteristic_length(scene):.5g} m (the column's height)"

    def list_line(self) -> str:
        return "3D dam break onto a box and a sphere: no leaks, density <= 1 %, energy"

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        scene, result, sim, settings = self._start(resolution, overrides, quick, backend)
        p = sim.params
        gvec = np.array(p.gravity, dtype=np.float64)
        m = p.particle_mass
        lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
        end = self.duration * (QUICK_FRACTION if quick else 1.0)
        frames = np.linspace(0.0, end, int(round(end / self.FRAME_DT)) + 1)
        snap_t = [float(frames[np.abs(frames - end * f).argmin()]) for f in (0.3, 0.6, 1.0)]
        snaps = []
        ts, leaked, min_d, dens, e_tot = [], [], [], [], []
        e_pot0 = None
        stepper = _Stepper(sim, tick)
        try:
            for t in frames:
                stepper.to(float(t))
                st = sim.read_state()
                x = st.x.astype(np.float64)
                v = st.v.astype(np.float64)
                count, sd = leaks(scene, x)
                ts.append(sim.time)
                leaked.append(count)
                min_d.append(float(sd.min()) / sim.spacing)
                # the density of the initial lattice is the solver's business until the
                # first step has summed it: measure from the first step on
                dens.append(100.0 * sim.density_error()[0] if sim.steps else np.nan)
                e_kin = 0.5 * m * float((v * v).sum())
                e_pot = -m * float(((x - lo) @ gvec).sum())
                if e_pot0 is None:
                    e_pot0, e0 = e_pot, e_kin + e_pot
                e_tot.append(e_kin + e_pot)
                if any(abs(t - s) < 1e-9 for s in snap_t):
                    snaps.append((sim.time, x[:, :2].copy()))
        except _blow_up_types() as exc:
            result.error = str(exc)
        _finish_settings(settings, sim)
        result.settings = settings
        ts_a = np.array(ts)
        energy = (np.array(e_tot) - e0) / e_pot0 * 100.0 if e_pot0 else np.array([])
        dens_a = np.array(dens)
        result.metrics += [
            Metric(
                name="leaks: fluid particles inside an obstacle or outside the tank",
                value=float(max(leaked)) if leaked else None,
                tolerance=0.0,
                short="leaks",
                definition=f"the largest count over the {len(ts)} frames (every "
                f"{self.FRAME_DT:g} s); inside: Obstacle.signed_distance < 0",
                checked=not quick,
            ),
            Metric(
                name="mean density error, largest over the frames",
                value=float(np.nanmax(dens_a)) if np.isfinite(dens_a).any() else None,
                unit="%",
                tolerance=self.DENSITY_TOLERANCE,
                short="density",
                definition="sim.density_error()[0] at every frame after the first step",
                checked=not quick,
            ),
            Metric(
                name="energy gain max (E(t) - E(0)) / E_pot(0)",
                value=float(energy.max()) if len(energy) else None,
                unit="%",
                tolerance=self.ENERGY_TOLERANCE,
                short="energy gain",
                definition="E = sum m v^2 / 2 + sum m |g| (y - floor); E_pot(0) the initial "
                "potential energy above the floor",
                checked=not quick,
            ),
            Metric(
                name="energy at the end (E - E(0)) / E_pot(0)",
                value=float(energy[-1]) if len(energy) else None,
                unit="%",
                definition="negative: dissipated (viscosity, boundary friction)",
            ),
            Metric(
                name="closest approach to an obstacle / spacing",
                value=float(min(min_d)) if min_d else None,
                definition="the smallest signed distance of any fluid particle to an "
                "obstacle over the run, over the initial spacing",
            ),
            Metric(
                name="guard put-backs per particle-step",
                value=(sim.guarded / max(sim.steps * sim.n, 1))
                if sim.guarded is not None
                else None,
                definition=f"{sim.guarded} times in {sim.steps} steps of {sim.n} particles the "
                "wall clamp or an obstacle guard put a particle back that the boundary "
                "particles' pressure had let reach a wall or enter an obstacle "
                "(Simulation.guarded): the leaks are 0 by the guard, this is how often it acted",
            ),
        ]
        result.tables["frames"] = {
            "t_s": ts_a,
            "leaks": np.array(leaked, dtype=np.float64),
            "min_distance_over_spacing": np.array(min_d),
            "density_error_mean_percent": dens_a,
            "energy_change_over_Epot0_percent": energy,
        }
        shapes = [Shape("rect", (lo[0], lo[1]), (hi[0], hi[1]))]
        for ob in scene.obstacles:
            if ob.shape == "box":
                shapes.append(Shape("rect", (ob.lo[0], ob.lo[1]), (ob.hi[0], ob.hi[1])))
            else:
                shapes.append(Shape("circle", (ob.center[0], ob.center[1]), radius=ob.radius))
        result.plots.append(
            Plot(
                "snapshots",
                "The fluid particles projected on x-y (every z), the obstacles outlined (fluid "
                "beside them in z shows through the outlines).",
                [
                    Panel(
                        f"t = {t:.3g} s",
                        "x (m)",
                        "y (m)",
                        [Series("", q[:, 0], q[:, 1], "points", "C0")],
                        shapes=shapes,
                        xlim=(lo[0], hi[0]),
                        ylim=(lo[1], hi[1]),
                        equal_aspect=True,
                    )
                    for t, q in snaps
                ],
                panel_size=(5.2, 3.2),
            )
        )
        result.plots.append(
            Plot(
                "series",
                "Leaks, mean density error and energy change at every frame.",
                [
                    Panel(
                        "leaks",
                        "t (s)",
                        "particles",
                        [Series("leaks", ts_a, np.array(leaked, float), "line", "C3")],
                    ),
                    Panel(
                        "density error",
                        "t (s)",
                        "mean compression (%)",
                        [Series("density error", ts_a, dens_a, "line", "C0")],
                        hlines=[(self.DENSITY_TOLERANCE, "tolerance")],
                    ),
                    Panel(
                        "energy",
                        "t (s)",
                        "(E - E0) / E_pot0 (%)",
                        [Series("E_kin + E_pot", ts_a[: len(energy)], energy, "line", "C2")],
                        hlines=[(self.ENERGY_TOLERANCE, "tolerance")],
                    ),
                ],
            )
        )
        return result
