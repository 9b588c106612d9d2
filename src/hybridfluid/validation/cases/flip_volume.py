"""FLIP/APIC's volume over 10 s of a 3D dam break onto obstacles: the fluid's volume on
the grid at the end against its start, and no particle outside the tank or inside an
obstacle.
"""

from __future__ import annotations

import numpy as np

from ...solver.flip import mac_grid
from ...solver.flip.volume import cell_density
from ..model import Metric, Panel, Plot, Series
from .base import QUICK_FRACTION, Case, _blow_up_types, _finish_settings, _Stepper
from .obstacle import ObstacleCase, leaks


def grid_volume(x: np.ndarray, lo, hi, cell: float, spacing: float) -> tuple[float, float]:
    """The fluid's volume on a MAC grid of ``cell`` m over the box, m^3, and its gaps:
    each cell counts its volume times min(rho/rho0, 1), the density of the particles
    ``x`` (N, 3) by the transfers' B-splines with a particle's volume ``spacing``^3 (so a
    particle lattice of that spacing is at rest density), so clustered particles (over rest
    density) lose volume; gaps: the volume missing from cells at less than rest density
    that have no neighbour below half of it (the fluid's interior: spreading particles)."""
    g = mac_grid(lo, hi, cell)
    rho = np.zeros((g.nx, g.ny, g.nz))
    pos = np.ascontiguousarray(np.asarray(x, dtype=np.float64).T)
    cell_density(pos, spacing**3, g, rho)  # rho / rho0 with rho0 = 1
    v_cell = g.hx * g.hy * g.hz
    volume = float(np.minimum(rho, 1.0).sum() * v_cell)
    full = np.pad(rho >= 0.5, 1, constant_values=True)  # the walls count as fluid
    interior = full[1:-1, 1:-1, 1:-1].copy()
    for axis in range(3):
        for step in (-1, 1):
            interior &= np.roll(full, step, axis=axis)[1:-1, 1:-1, 1:-1]
    gaps = float(np.clip(1.0 - rho[interior], 0.0, None).sum() * v_cell)
    return volume, gaps


class FlipVolumeCase(Case):
    """FLIP/APIC over 10 s of a 3D dam break onto obstacles: volume and leaks."""

    name = "flip_volume"
    scene_name = "validate_flip_volume"
    title = "FLIP/APIC volume over 10 s of a 3D dam break onto a box and a sphere"
    duration = 10.0
    SAMPLE_DT = 0.05
    VOLUME_TOLERANCE = 1.0  # %
    description = (
        "The tank, column and obstacles of 'obstacle' (4a x 2a x 1.5a, a = 0.05715 m; a box "
        "on the floor and a sphere) run by the FLIP/APIC solver for 10 s: the column "
        "collapses, sloshes and settles. Checked: the fluid's volume on the grid at the "
        "end within 1 % of its start (each cell of the solver's grid counts its volume times "
        "min(rho/rho0, 1): particles that cluster lose volume), the interior's gaps at the "
        "end (cells under rest density inside the fluid: particles that spread) within 1 % "
        "of the volume, and no fluid particle outside the tank or inside an obstacle at any "
        "sample (every 0.05 s)."
    )

    # the obstacle case's tank and column: its characteristic length (the column's height)
    characteristic_length = ObstacleCase.characteristic_length
    length_text = ObstacleCase.length_text

    def list_line(self) -> str:
        return "FLIP/APIC 3D dam break onto obstacles, 10 s: volume within 1 %, no leaks"

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        scene, result, sim, settings = self._start(resolution, overrides, quick, backend)
        p = sim.params
        lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
        cell = p.flip_cell * sim.spacing
        end = self.duration * (QUICK_FRACTION if quick else 1.0)
        samples = np.linspace(0.0, end, int(round(end / self.SAMPLE_DT)) + 1)
        ts, vols, gaps, leaked = [], [], [], []
        stepper = _Stepper(sim, tick)
        try:
            for t in samples:
                stepper.to(float(t))
                x = sim.read_state().x.astype(np.float64)
                v, gap = grid_volume(x, lo, hi, cell, sim.spacing)
                ts.append(sim.time)
                vols.append(v)
                gaps.append(gap)
                leaked.append(leaks(scene, x)[0])
        except _blow_up_types() as exc:
            result.error = str(exc)
        _finish_settings(settings, sim)
        settings.update(
            {
                "flip_transfer": p.flip_transfer,
                "flip_cell (spacings)": p.flip_cell,
                "flip_cfl": p.flip_cfl,
                "flip_pressure_solver": p.flip_pressure_solver,
                "flip_tolerance (1/s)": p.flip_tolerance,
                "flip_volume_correction": p.flip_volume_correction,
            }
        )
        result.settings = settings
        v0 = vols[0] if vols else None
        drift = 100.0 * (np.array(vols) / v0 - 1.0) if v0 else np.array([])
        gap_pct = 100.0 * np.array(gaps) / v0 if v0 else np.array([])
        solves = sim.pressure_solve
        result.metrics += [
            Metric(
                name="fluid volume at the end |V(end) / V(0) - 1|",
                value=float(abs(drift[-1])) if len(drift) else None,
                unit="%",
                tolerance=self.VOLUME_TOLERANCE,
                short="volume",
                definition=f"V = sum over the cells of the solver's grid ({cell:.4g} m) of "
                f"the cell volume x min(rho/rho0, 1), rho from the particles by the "
                f"transfers' B-splines; V(0) = {v0 or 0:.5g} m^3",
                checked=not quick,
            ),
            Metric(
                name="gaps in the fluid's interior at the end / V(0)",
                value=float(gap_pct[-1]) if len(gap_pct) else None,
                unit="%",
                tolerance=self.VOLUME_TOLERANCE,
                short="gaps",
                definition="sum over the cells at >= rho0/2 whose six neighbours are too "
                "(walls count) of max(1 - rho/rho0, 0) x the cell volume",
                checked=not quick,
            ),
            Metric(
                name="leaks: fluid particles inside an obstacle or outside the tank",
                value=float(max(leaked)) if leaked else None,
                tolerance=0.0,
                short="leaks",
                definition=f"the largest count over the {len(ts)} samples",
                checked=not quick,
            ),
            Metric(
                name="fluid volume: largest |V(t) / V(0) - 1| over the run",
                value=float(np.abs(drift).max()) if len(drift) else None,
                unit="%",
                definition="the same V at every sample (the splash spreads the fluid for a while)",
            ),
            Metric(
                name="pressure solves that stopped at flip_max_iterations",
                value=float(solves.unconverged) if solves else None,
                definition=f"of {solves.solves if solves else 0}; the most iterations one "
                f"took: {solves.most_iterations if solves else 0}",
            ),
        ]
        result.tables["volume"] = {
            "t_s": np.array(ts),
            "volume_drift_percent": drift,
            "interior_gaps_percent": gap_pct,
            "leaks": np.array(leaked, dtype=np.float64),
        }
        result.plots.append(
            Plot(
                "volume",
                "The fluid's volume on the grid and the gaps in its interior over the run.",
                [
                    Panel(
                        "volume",
                        "t (s)",
                        "V(t) / V(0) - 1 (%)",
                        [Series("volume", np.array(ts), drift, "line", "C0")],
                        hlines=[
                            (self.VOLUME_TOLERANCE, "tolerance"),
                            (-self.VOLUME_TOLERANCE, ""),
                        ],
                    ),
                    Panel(
                        "interior gaps",
                        "t (s)",
                        "gaps / V(0) (%)",
                        [Series("gaps", np.array(ts), gap_pct, "line", "C1")],
                    ),
                ],
            )
        )
        return result
