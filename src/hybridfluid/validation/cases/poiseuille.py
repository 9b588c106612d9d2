"""Start-up plane Poiseuille flow against the series solution of Morris, Fox & Zhu (1997),
with the laminar viscosity (checked) and the deck's laplacian one (information).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ...scenes import Scene
from ..model import Metric, Panel, Plot, Series
from ..reference import poiseuille_series, read_reference
from .base import (
    QUICK_FRACTION,
    Case,
    _blow_up_types,
    _finish_settings,
    _settings,
    _simulation,
    _Stepper,
    particles_for,
)


class PoiseuilleCase(Case):
    """Start-up plane Poiseuille flow against the series solution."""

    name = "poiseuille"
    scene_name = "validate_poiseuille"
    title = "Start-up Poiseuille flow (Morris, Fox & Zhu 1997): velocity profiles"
    duration = 1.0
    runs = 2
    MODELS = ("laminar", "laplacian")
    """The first is checked, the second is information."""
    TOLERANCE = 5.0  # % of u_max
    PERIODIC_SPACINGS = 10
    CSV = "poiseuille_morris1997_series.csv"
    description = (
        "Fluid at rest between plates y = 0 and y = L = 1 mm (the domain's walls) is driven "
        "from t = 0 by a body force F = 2e-4 m/s^2 along x (nu = 1e-6 m^2/s, rho0 = 1000, "
        "c0 = 0.01 m/s; x and z periodic, 10 spacings long). u_x is averaged in bins of one "
        "spacing in y at t = 0.0225, 0.045, 0.1125, 0.225 and 1 s and compared with the "
        "series solution of Morris, Fox & Zhu (1997) at the bin centres: error = max over "
        "bins and times |u_sim - u_ref| / u_max, u_max = F L^2 / (8 nu) = 2.5e-5 m/s. Run "
        "with viscosity_model = 'laminar' (checked) and 'laplacian' (the deck's viscosity, "
        "information)."
    )

    def characteristic_length(self, scene: Scene) -> float:
        return scene.domain_hi[1] - scene.domain_lo[1]

    def length_text(self, scene: Scene) -> str:
        return f"L = {self.characteristic_length(scene):.4g} m (the plates' gap)"

    def list_line(self) -> str:
        return "start-up Poiseuille flow: velocity profiles within 5 % of u_max of the series"

    def scene(self, resolution, overrides=None):
        """The scene file's gap, its periodic x and z lengths rewritten to 10 spacings."""
        base = self.base_scene(overrides)
        L = self.characteristic_length(base)
        length = self.PERIODIC_SPACINGS * L / resolution
        lo, hi = np.array(base.domain_lo), np.array(base.domain_hi)
        hi[0], hi[2] = lo[0] + length, lo[2] + length
        region = dataclasses.replace(base.regions[0], lo=tuple(lo), hi=tuple(hi))
        scene = dataclasses.replace(
            base, domain_lo=tuple(lo), domain_hi=tuple(hi), regions=(region,)
        )
        return scene.with_overrides(particles=particles_for(scene, L, resolution))

    def scenes(self, resolution):
        return [self.scene(resolution, {"viscosity_model": m}) for m in self.MODELS]

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        ref = read_reference(self.CSV)
        times = [float(c[3:-1]) for c in ref.columns if c.startswith("u_t")]
        end = self.duration * (QUICK_FRACTION if quick else 1.0)
        times = [t for t in times if t <= end + 1e-12]
        out: dict[str, dict[str, Any]] = {}
        result = None
        for k, model in enumerate(self.MODELS):
            scene = self.scene(resolution, {**(overrides or {}), "viscosity_model": model})
            if result is None:
                result = self._result(scene, resolution, quick)
            sim = _simulation(scene, backend)
            settings = _settings(sim, resolution, result.characteristic_length, backend)
            p = sim.params
            F = p.gravity[0]
            nu = p.viscosity / p.rest_density
            L = self.characteristic_length(scene)
            lo = scene.domain_lo[1]
            u_max = F * L * L / (8.0 * nu)
            s = L / resolution
            centres = lo + (np.arange(resolution) + 0.5) * s
            stepper = _Stepper(sim, tick, offset=k * end)
            profiles, errors, done = [], [], []
            error = None
            try:
                for t in times:
                    stepper.to(t)
                    st = sim.read_state()
                    y = st.x[:, 1].astype(np.float64)
                    vx = st.v[:, 0].astype(np.float64)
                    b = np.clip(((y - lo) / s).astype(np.int64), 0, resolution - 1)
                    counts = np.bincount(b, minlength=resolution)
                    u = np.bincount(b, weights=vx, minlength=resolution) / np.maximum(counts, 1)
                    u[counts == 0] = np.nan
                    u_ref = poiseuille_series(centres - lo, t, F=F, L=L, nu=nu)
                    profiles.append(u)
                    errors.append(100.0 * float(np.nanmax(np.abs(u - u_ref))) / u_max)
                    done.append(t)
                stepper.to(end)
            except _blow_up_types() as exc:
                error = f"{model}: {exc}"
            _finish_settings(settings, sim)
            out[model] = {
                "settings": settings,
                "profiles": profiles,
                "errors": errors,
                "times": done,
                "error": error,
                "F": F,
                "nu": nu,
                "L": L,
                "lo": lo,
                "u_max": u_max,
                "centres": centres,
            }
        assert result is not None
        lam, lap = out[self.MODELS[0]], out[self.MODELS[1]]
        result.error = lam["error"] or lap["error"]
        result.settings = {
            **lam["settings"],
            "viscosity_model": "laminar (checked); laplacian rerun (information)",
            "laplacian run: steps": lap["settings"]["steps"],
            "laplacian run: stepping wall time (s)": lap["settings"]["stepping wall time (s)"],
        }
        result.metrics += [
            Metric(
                name="laminar: max |u_sim - u_ref| / u_max",
                value=max(lam["errors"]) if lam["errors"] else None,
                unit="%",
                tolerance=self.TOLERANCE,
                short="laminar profile",
                definition=f"over {len(lam['centres'])} bins of one spacing and t = "
                + ", ".join(f"{t:g}" for t in lam["times"])
                + f" s; u_max = {lam['u_max']:.3g} m/s",
                checked=not quick,
            ),
            Metric(
                name="laplacian (deck's viscosity): max |u_sim - u_ref| / u_max",
                value=max(lap["errors"]) if lap["errors"] else None,
                unit="%",
                definition="the same run with viscosity_model = 'laplacian': its effective "
                "viscosity is not mu, so it is not held to the tolerance",
            ),
        ]
        for model, r in out.items():
            for t, e in zip(r["times"], r["errors"], strict=True):
                result.metrics.append(
                    Metric(name=f"{model}: error at t = {t:g} s", value=e, unit="%", detail=True)
                )
        table: dict[str, np.ndarray] = {"y_m": lam["centres"]}
        for model, r in out.items():
            for t, u in zip(r["times"], r["profiles"], strict=True):
                table[f"u_{model}_t{t:g}s"] = u
        for t in lam["times"]:
            table[f"u_ref_t{t:g}s"] = poiseuille_series(
                lam["centres"] - lam["lo"], t, F=lam["F"], L=lam["L"], nu=lam["nu"]
            )
        result.tables["profiles"] = table
        result.tables["errors"] = {
            "t_s": np.array(lam["times"]),
            "error_laminar_percent": np.array(lam["errors"]),
            "error_laplacian_percent": np.array(
                lap["errors"] + [np.nan] * (len(lam["errors"]) - len(lap["errors"]))
            )[: len(lam["errors"])],
        }
        L, u_max, lo = lam["L"], lam["u_max"], lam["lo"]
        fine = np.linspace(0.0, L, 101)
        series = []
        for k, t in enumerate(times):
            c = f"C{k}"
            u_ref = poiseuille_series(fine, t, F=lam["F"], L=L, nu=lam["nu"])
            series.append(Series(f"series t = {t:g} s", fine / L, u_ref / u_max, "line", c))
            for model, style in zip(self.MODELS, ("markers", "crosses"), strict=True):
                r = out[model]
                if t in r["times"]:
                    u = r["profiles"][r["times"].index(t)]
                    label = model if k == 0 else ""
                    series.append(Series(label, (r["centres"] - lo) / L, u / u_max, style, c))
        result.plots.append(
            Plot(
                "profiles",
                "u_x / u_max across the gap at each output time: series solution (lines), "
                "laminar (circles), laplacian (crosses); and the error at each time.",
                [
                    Panel("velocity profiles", "y / L", "u_x / u_max", series),
                    Panel(
                        "error",
                        "t (s)",
                        "max |u_sim - u_ref| / u_max (%)",
                        [
                            Series(
                                m,
                                np.array(out[m]["times"]),
                                np.array(out[m]["errors"]),
                                "markers" if m == "laminar" else "crosses",
                                f"C{j}",
                            )
                            for j, m in enumerate(self.MODELS)
                        ],
                        hlines=[(self.TOLERANCE, "tolerance")],
                    ),
                ],
            )
        )
        result.notes.append(
            f"x and z are periodic, {self.PERIODIC_SPACINGS} spacings long at every R "
            f"(the scene file holds the R = 20 geometry; other R rewrite the domain)."
        )
        return result
