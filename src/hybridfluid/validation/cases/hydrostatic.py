"""The hydrostatic tank: a settled column's bottom pressure against the weight per floor
area, and its density error.
"""

from __future__ import annotations

import numpy as np

from ...scenes import Scene
from ..model import Metric, Panel, Plot, Series
from .base import QUICK_FRACTION, Case, _blow_up_types, _finish_settings, _Stepper


class HydrostaticCase(Case):
    """A settled column: bottom pressure against the weight per floor area."""

    name = "hydrostatic"
    scene_name = "validate_hydrostatic"
    title = "Hydrostatic tank: bottom pressure and density after settling"
    SETTLE_TIME = 3.0
    """Seconds the column settles from rest. At 1 s (the first version of this case) it was
    still ringing: at R = 20 the bottom pressure of one sample swung by +-0.5 % between
    samples 0.01 s apart, and float64 arithmetic instead of float32 moved it from 0.77 % to
    1.13 %; the mean of 2.5-3 s held within 0.03 % (standard deviation)."""
    duration = SETTLE_TIME
    AVERAGE_TIME = 0.5
    """The bottom pressure and the gradient are the means of the fits over the last
    AVERAGE_TIME of the settling, one fit every SAMPLE_DT."""
    SAMPLE_DT = 0.01
    PRESSURE_TOLERANCE = 1.0  # %
    DENSITY_TOLERANCE = 1.0  # %
    description = (
        "A closed tank 0.05 x 0.12 x 0.05 m (no periodic axes) filled to H = 0.1 m settles "
        "from rest for 3 s. The bottom pressure p_b, the linear fit of p(y) over the "
        "particles of the central column (|x - 0.025| and |z - 0.025| < 0.0125 m) with y in "
        "[2h, H - 2h], extrapolated to y = 0 and averaged over the last 0.5 s (a fit every "
        "0.01 s), is checked against the weight per floor area W/A = N m g / A; the mean "
        "density error against 1 %. Reference: hydrostatics, p = rho0 g (H0 - y), "
        "H0 = N m / (rho0 A)."
    )

    def characteristic_length(self, scene: Scene) -> float:
        r = scene.regions[0]
        return r.hi[1] - r.lo[1]

    def length_text(self, scene: Scene) -> str:
        return f"H = {self.characteristic_length(scene):.4g} m (the fluid's depth)"

    def list_line(self) -> str:
        return (
            "closed tank at rest: bottom pressure within 1 % of rho g H, mean density error <= 1 %"
        )

    def reference_pressure(
        self, sim, weight_per_area: float, area: float, H: float
    ) -> tuple[float, str]:
        """The bottom pressure the case checks against, Pa, and its definition: the weight
        of the particles per floor area (SPH: the fluid is its particles' mass)."""
        return weight_per_area, (f"W/A = N m g / A = {weight_per_area:.4g} Pa (A = {area:.4g} m^2)")

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        scene, result, sim, settings = self._start(resolution, overrides, quick, backend)
        p = sim.params
        g = float(np.linalg.norm(p.gravity))
        lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
        region = scene.regions[0]
        H = self.characteristic_length(scene)
        area = (region.hi[0] - region.lo[0]) * (region.hi[2] - region.lo[2])
        m, n = p.particle_mass, sim.n
        weight_per_area, reference_text = self.reference_pressure(sim, n * m * g / area, area, H)
        H0 = weight_per_area / (p.rest_density * g)
        end = self.SETTLE_TIME * (QUICK_FRACTION if quick else 1.0)
        h = p.smoothing_length

        def fit(st):
            """(intercept, slope, fitted particles, what was fitted) of p(y) in the
            central column; (None, None, ...) when no fit is possible."""
            x = st.x.astype(np.float64)
            pr = st.p.astype(np.float64)
            y = x[:, 1] - lo[1]
            cx, cz = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2])
            half_x, half_z = 0.25 * (hi[0] - lo[0]), 0.25 * (hi[2] - lo[2])
            central = (np.abs(x[:, 0] - cx) < half_x) & (np.abs(x[:, 2] - cz) < half_z)
            band = central & (y >= 2 * h) & (y <= H - 2 * h)
            text = f"y in [2h, H - 2h] = [{2 * h:.4g}, {H - 2 * h:.4g}] m"
            if np.unique(np.round(y[band] / sim.spacing)).size < 2:
                band = central
                text = (
                    f"every central particle: [2h, H - 2h] holds fewer than two layers at "
                    f"h = {h:.3g} m (R too small for this fit)"
                )
            if np.unique(np.round(y[band] / sim.spacing)).size < 2 or not np.all(np.isfinite(pr)):
                return None, None, central, band, text
            slope, intercept = np.polyfit(y[band], pr[band], 1)
            return intercept, slope, central, band, text

        ts, kes, dens, fits = [], [], [], []
        average_from = end - self.AVERAGE_TIME * (QUICK_FRACTION if quick else 1.0)
        stepper = _Stepper(sim, tick)
        try:
            for t in np.linspace(0.0, end, int(round(end / self.SAMPLE_DT)) + 1):
                stepper.to(float(t))
                st = sim.read_state()
                v = st.v.astype(np.float64)
                ts.append(sim.time)
                kes.append(0.5 * m * float((v * v).sum()) / (n * m * g * H))
                dens.append(100.0 * sim.density_error()[0])
                if t >= average_from - 1e-9:
                    fits.append(fit(st)[:2])
        except _blow_up_types() as exc:
            result.error = str(exc)
        _finish_settings(settings, sim)
        settings["settle time (s)"] = self.SETTLE_TIME
        settings["averaged over (s)"] = self.AVERAGE_TIME
        result.settings = settings

        st = sim.read_state()
        x = st.x.astype(np.float64)
        pr = st.p.astype(np.float64)
        y = x[:, 1] - lo[1]
        last_b, last_slope, central, band, fit_text = fit(st)
        if band is central:
            result.notes.append(f"The pressure fit used {fit_text}.")
        p_b = slope = noise = spread = None
        good = [f for f in fits if f[0] is not None]
        if last_b is not None and good and len(good) == len(fits):
            p_b = float(np.mean([f[0] for f in good]))
            slope = float(np.mean([f[1] for f in good]))
            spread = 100.0 * float(np.std([f[0] for f in good])) / weight_per_area
            resid = pr[band] - (last_b + last_slope * y[band])
            noise = 100.0 * float(np.sqrt(np.mean(resid**2))) / (p.rest_density * g * H0)
        rel = None if p_b is None else 100.0 * abs(p_b - weight_per_area) / weight_per_area
        averaged = (
            f"the mean of {len(fits)} fits over the last {self.AVERAGE_TIME:g} s"
            if self.AVERAGE_TIME > 0
            else "at the end"
        )
        result.metrics += [
            Metric(
                name="bottom pressure |p_b - W/A| / (W/A)",
                value=rel,
                unit="%",
                tolerance=self.PRESSURE_TOLERANCE,
                short="bottom pressure",
                definition=f"p_b: linear fit of p(y) over the central column's particles, "
                f"{fit_text}, at y = 0, {averaged}; {reference_text}",
                checked=not quick,
            ),
            Metric(
                name="mean density error",
                value=dens[-1] if dens else None,
                unit="%",
                tolerance=self.DENSITY_TOLERANCE,
                short="density",
                definition="sim.density_error()[0] at the end: mean of max(rho/rho0 - 1, 0)",
                checked=not quick,
            ),
            Metric(
                name="kinetic energy at the end / (M g H)",
                value=kes[-1] if kes else None,
                definition="sum m v^2 / 2 over N m g H: how far from rest it has settled",
            ),
            Metric(
                name="bottom pressure spread over the average / (W/A)",
                value=spread,
                unit="%",
                definition="standard deviation of the fits' p_b: has it settled?",
            ),
            Metric(
                name="pressure noise: RMS(p - fit) / (rho0 g H0)",
                value=noise,
                unit="%",
                definition="over the fitted particles at the end, about that sample's fit; "
                "H0 = N m / (rho0 A)",
            ),
            Metric(
                name="pressure gradient -dp/dy / (rho0 g)",
                value=None if slope is None else float(-slope / (p.rest_density * g)),
                definition="the fits' mean slope; 1 for hydrostatics at rest density",
            ),
        ]
        result.notes.append(
            f"p_b = {p_b:.5g} Pa, W/A = {weight_per_area:.5g} Pa, rho0 g H = "
            f"{p.rest_density * g * H:.5g} Pa, H0 = {H0:.5g} m."
            if p_b is not None
            else f"No pressure fit (W/A = {weight_per_area:.5g} Pa)."
        )
        result.tables["settling"] = {
            "t_s": np.array(ts),
            "kinetic_energy_over_MgH": np.array(kes),
            "density_error_mean_percent": np.array(dens),
        }
        result.tables["profile"] = {
            "x_m": x[:, 0],
            "y_m": y,
            "z_m": x[:, 2],
            "p_Pa": pr,
            "rho": st.rho.astype(np.float64),
            "central": central.astype(np.float64),
            "fitted": band.astype(np.float64),
        }
        yy = np.linspace(0.0, max(H0, H), 50)
        series = [
            Series("all particles", pr, y, "points", "0.6"),
            Series("central column (fitted)", pr[band], y[band], "points", "C0"),
            Series("rho0 g (H0 - y)", p.rest_density * g * (H0 - yy), yy, "line", "k"),
        ]
        if p_b is not None:
            series.append(Series("fit", p_b + slope * yy, yy, "dashed", "C3"))
        result.plots.append(
            Plot(
                "profile",
                f"Pressure profile at t = {sim.time:.3g} s against hydrostatics, and the "
                "settling kinetic energy.",
                [
                    Panel("pressure profile", "p (Pa)", "y (m)", series),
                    Panel(
                        "settling",
                        "t (s)",
                        "E_kin / (M g H)",
                        [Series("kinetic energy", np.array(ts), np.array(kes), "line", "C0")],
                        logy=True,
                    ),
                ],
            )
        )
        return result


class FlipHydrostaticCase(HydrostaticCase):
    """The hydrostatic tank run by the FLIP/APIC solver: the grid's pressure against
    rho0 g H."""

    name = "flip_hydrostatic"
    scene_name = "validate_flip_hydrostatic"
    SETTLE_TIME = 1.0
    """FLIP's incompressible column does not ring: measured at the end of 1 s."""
    duration = SETTLE_TIME
    AVERAGE_TIME = 0.0
    title = "Hydrostatic tank, FLIP/APIC: bottom pressure from the grid after settling"
    description = (
        "The tank of 'hydrostatic' (0.05 x 0.12 x 0.05 m, filled to H = 0.1 m, 1 s of "
        "settling) run by the FLIP/APIC solver. The bottom pressure p_b (the grid's pressure "
        "interpolated to the particles, a linear fit of p(y) over the central column with y "
        "in [2h, H - 2h], extrapolated to y = 0) is checked against rho0 g H: FLIP's fluid is "
        "incompressible at rho0, filling the tank to the fill height H. The density error is "
        "checked against 1 % as for SPH (the density from the particles on the grid)."
    )

    def list_line(self) -> str:
        return "closed tank at rest (FLIP/APIC): bottom pressure within 1 % of rho0 g H"

    def reference_pressure(
        self, sim, weight_per_area: float, area: float, H: float
    ) -> tuple[float, str]:
        """rho0 g H, H the fill height."""
        p = sim.params
        g = float(np.linalg.norm(p.gravity))
        value = p.rest_density * g * H
        return value, f"rho0 g H = {value:.4g} Pa (H = {H:.4g} m, the fill height)"
