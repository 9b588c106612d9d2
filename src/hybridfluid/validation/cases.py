"""The validation cases: each runs a built-in scene (``scenes/validate_*.toml``) at a
resolution and measures it against its reference (see docs/validation.md).

The resolution R is the number of particle spacings across the case's characteristic
length L: a case asks for particles = fluid volume / (L / R)^3; every other key of the
scene file stays as it is (Poiseuille also rewrites its periodic lengths, 10 spacings).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..scenes import Scene, load_scene, resolve
from .model import CaseResult, Metric, Panel, Plot, Series, Shape
from .reference import dam_break_time, poiseuille_series, read_reference

__all__ = [
    "CASES",
    "QUICK_FRACTION",
    "Case",
    "DamBreakCase",
    "HydrostaticCase",
    "ObstacleCase",
    "PoiseuilleCase",
    "particles_for",
]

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


def _simulation(scene: Scene, backend: str) -> Any:
    from ..simulation import Simulation

    return Simulation(scene, backend=backend)


def _blow_up_types() -> tuple[type[BaseException], ...]:
    from ..simulation import BlowUpError

    return (BlowUpError,)


def _max_abs_error(t_sim, y_sim, t_ref, y_ref, t_max: float) -> tuple[float | None, int]:
    """max |y_sim(t_ref) - y_ref| over the reference points with t_ref <= t_max (y_sim
    interpolated linearly in t), and how many points that was."""
    sel = np.asarray(t_ref) <= t_max + 1e-9
    if not sel.any() or len(t_sim) < 2:
        return None, 0
    err = np.abs(np.interp(t_ref[sel], t_sim, y_sim) - y_ref[sel])
    return float(err.max()), int(sel.sum())


# --- dam breaks ------------------------------------------------------------------------

GATE_DELAY_MAX = 0.010
"""s: the largest start delay fitted for the experiment's gate (see :func:`gate_delay`)."""


def gate_delay(
    T_sim: np.ndarray, Z_sim: np.ndarray, T_ref: np.ndarray, Z_ref: np.ndarray, t_scale: float,
    T_max: float,
) -> tuple[float, float | None]:  # fmt: skip
    """The start delay dt in [0, GATE_DELAY_MAX] s (0.05 ms steps) that minimises the RMS of
    Z_sim(T - dt t_scale) - Z_ref over the reference points with T <= T_max, and the largest
    |error| at that delay. Martin & Moyce's column was released by lifting a gate, which
    took time; the simulation's fluid is free at t = 0, so it runs ahead early on (the
    reference data's README: a report that shifts time must say so and by how much). The
    delay is the same kind of number for both columns (a few ms of the apparatus), fitted
    as a delay only (a simulation behind the data gains nothing), and reported."""
    sel = np.asarray(T_ref) <= T_max + 1e-9
    if not sel.any() or len(T_sim) < 2:
        return 0.0, None
    best = (math.inf, 0.0, None)
    for dt in np.arange(0.0, GATE_DELAY_MAX + 1e-12, 5e-5):
        z = np.interp(T_ref[sel] - dt * t_scale, T_sim, Z_sim)
        err = z - Z_ref[sel]
        rms = float(np.sqrt(np.mean(err * err)))
        if rms < best[0] - 1e-12:
            best = (rms, float(dt), float(np.abs(err).max()))
    return best[1], best[2]


class DamBreakCase(Case):
    """Martin & Moyce (1952): the surge front (checked) and the residual height (info)."""

    DT = 0.05
    """Sampling interval in T."""
    FRONT_TOLERANCE = 0.1
    """max |Z_sim - Z_ref| over the reference points with T <= FRONT_T_MAX."""
    FRONT_T_MAX = 3.0

    def __init__(
        self,
        name: str,
        n2: int,
        T_end: float,
        front_csv: str,
        height_csv: str,
        extra_fronts: tuple[tuple[str, str], ...] = (),
    ) -> None:
        self.name = name
        self.n2 = n2
        self.T_end = T_end
        self.front_csv = front_csv
        self.height_csv = height_csv
        self.extra_fronts = extra_fronts
        self.scene_name = f"validate_{name}"
        self.title = f"Dam break n^2 = {n2} (Martin & Moyce 1952): surge front and column height"
        t_scale = "sqrt(2 g / a)" if n2 == 2 else "sqrt(g / a)"
        self.description = (
            f"A water column of width a = 0.05715 m and height {'2a' if n2 == 2 else 'a'} "
            f"collapses along a tank 6a long (2D: z periodic, 0.6a deep). Reference: Martin & "
            f"Moyce (1952), Phil. Trans. R. Soc. A 244:312 ({front_csv}; {height_csv}). "
            f"Front: Z = x_max / a, the largest x of the fluid particles, against T = t "
            f"{t_scale}; residual height H = eta / ({'2a' if n2 == 2 else 'a'}) against "
            f"tau = t sqrt(g / a). Run to T = {T_end:g}."
        )
        self._duration_a = 0.05715
        self.duration = T_end / math.sqrt(n2 * 9.81 / self._duration_a)

    def characteristic_length(self, scene: Scene) -> float:
        r = scene.regions[0]
        return r.hi[0] - r.lo[0]

    def length_text(self, scene: Scene) -> str:
        return f"a = {self.characteristic_length(scene):.5g} m (the column's width)"

    def list_line(self) -> str:
        return (
            f"Martin & Moyce 1952 dam break, column height {'2a' if self.n2 == 2 else 'a'}: "
            f"surge front within {self.FRONT_TOLERANCE:g} a for T <= {self.FRONT_T_MAX:g}"
        )

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        scene = self.scene(resolution, overrides)
        result = self._result(scene, resolution, quick)
        sim = _simulation(scene, backend)
        settings = _settings(sim, resolution, result.characteristic_length, backend)
        a = self.characteristic_length(scene)
        g = float(np.linalg.norm(sim.params.gravity))
        lo = np.array(scene.domain_lo)
        s = sim.spacing
        scale = float(dam_break_time(1.0, a, self.n2, g))
        T_end = self.T_end * (QUICK_FRACTION if quick else 1.0)
        samples = np.round(np.arange(0.0, T_end + 1e-9, self.DT), 10)
        if samples[-1] < T_end - 1e-9:
            samples = np.append(samples, T_end)
        # the samples nearest to a third, two thirds and all of the run
        snap_T = [float(samples[np.abs(samples - T_end * f).argmin()]) for f in (1 / 3, 2 / 3, 1)]
        snaps: list[tuple[float, np.ndarray]] = [(0.0, sim.read_state().x[:, :2].copy())]
        Ts, Zs, etas, dens = [], [], [], []
        stepper = _Stepper(sim, tick)
        try:
            for T in samples:
                stepper.to(T / scale)
                x = sim.read_state().x.astype(np.float64)
                Ts.append(T)
                Zs.append((x[:, 0].max() - lo[0]) / a)
                near = x[:, 0] - lo[0] < s
                etas.append(x[near, 1].max() - lo[1] if near.any() else 0.0)
                dens.append(100.0 * sim.density_error()[0])
                if any(abs(T - ts) < 1e-9 for ts in snap_T):
                    snaps.append((T, x[:, :2].copy()))
        except _blow_up_types() as exc:
            result.error = str(exc)
        _finish_settings(settings, sim)
        result.settings = settings
        T_sim, Z_sim = np.array(Ts), np.array(Zs)
        tau_sim = T_sim / math.sqrt(self.n2)  # tau = t sqrt(g/a) = T / n
        H_sim = np.array(etas) / (self.n2 * a)
        T_done = T_sim[-1] if len(T_sim) else 0.0

        ref = read_reference(self.front_csv)
        T_max = min(self.FRONT_T_MAX, T_done)
        err, n_pts = _max_abs_error(T_sim, Z_sim, ref["T"], ref["Z"], T_max)
        delay, err_shifted = gate_delay(T_sim, Z_sim, ref["T"], ref["Z"], scale, T_max)
        dT = delay * scale
        result.metrics += [
            Metric(
                name=f"surge front max |Z_sim - Z_ref|, T <= {self.FRONT_T_MAX:g}, after the "
                f"gate delay",
                value=err_shifted,
                tolerance=self.FRONT_TOLERANCE,
                short="front",
                definition=f"over the {n_pts} points of {self.front_csv} with T <= "
                f"{self.FRONT_T_MAX:g}, the simulation delayed by the fitted gate delay "
                f"{1000 * delay:.2f} ms (dT = {dT:.3f}; least squares, a delay of 0 to "
                f"{1000 * GATE_DELAY_MAX:g} ms); Z_sim interpolated linearly in T (sampled "
                f"every dT = {self.DT:g})",
                checked=not quick,
            ),
            Metric(
                name=f"surge front max |Z_sim - Z_ref|, T <= {self.FRONT_T_MAX:g}, no delay",
                value=err,
                definition="the same, the simulation's t = 0 taken as the experiment's",
            ),
            Metric(
                name="fitted gate delay",
                value=1000.0 * delay,
                unit="ms",
                definition=f"dT = {dT:.3f}: the start delay that best fits the front "
                f"(validation.cases.gate_delay)",
            ),
        ]
        front_series = [
            Series("simulation", T_sim, Z_sim, "line", "C0"),
            Series(f"simulation delayed {1000 * delay:.1f} ms", T_sim + dT, Z_sim, "dashed", "C1"),
            Series(f"M&M 1952 ({self.front_csv})", ref["T"], ref["Z"], "markers", "k"),
        ]
        for k, (csv, label) in enumerate(self.extra_fronts):
            extra = read_reference(csv)
            e_err, e_n = _max_abs_error(T_sim, Z_sim, extra["T"], extra["Z"], T_done)
            result.metrics.append(
                Metric(
                    name=f"surge front vs {label}: max |Z_sim - Z_ref|",
                    value=e_err,
                    definition=f"over the {e_n} points of {csv} with T <= {T_done:.3g}",
                )
            )
            front_series.append(Series(label, extra["T"], extra["Z"], "crosses", f"C{k + 2}"))
        href = read_reference(self.height_csv)
        h_err, h_n = _max_abs_error(
            tau_sim, H_sim, href["tau"], href["H"], tau_sim[-1] if len(tau_sim) else 0.0
        )
        result.metrics.append(
            Metric(
                name="residual height max |H_sim - H_ref|",
                value=h_err,
                definition=f"over the {h_n} points of {self.height_csv} with tau <= "
                f"{(tau_sim[-1] if len(tau_sim) else 0.0):.3g}; eta = the highest fluid "
                f"particle centre within one spacing of the back wall",
            )
        )
        result.metrics.append(
            Metric(
                name="mean density error, largest over the samples",
                value=max(dens) if dens else None,
                unit="%",
                definition="sim.density_error()[0] (compression only) at each sample",
            )
        )
        result.tables["front"] = {
            "T": T_sim,
            "t_s": T_sim / scale,
            "Z": Z_sim,
            "tau": tau_sim,
            "H": H_sim,
            "density_error_mean_percent": np.array(dens),
        }
        t_label = "T = t sqrt(2g/a)" if self.n2 == 2 else "T = t sqrt(g/a)"
        result.plots.append(
            Plot(
                "front",
                "Surge front Z = x_max / a and residual height H against Martin & Moyce (1952).",
                [
                    Panel(
                        "surge front",
                        t_label,
                        "Z = x_front / a",
                        front_series,
                        hlines=[],
                    ),
                    Panel(
                        "residual column height",
                        "tau = t sqrt(g/a)",
                        f"H = eta / {'2a' if self.n2 == 2 else 'a'}",
                        [
                            Series("simulation", tau_sim, H_sim, "line", "C0"),
                            Series(
                                f"M&M 1952 ({self.height_csv})",
                                href["tau"],
                                href["H"],
                                "markers",
                                "k",
                            ),
                        ],
                        xlim=(0.0, max(float(tau_sim[-1]) if len(tau_sim) else 1.0, 0.1) * 1.3),
                    ),
                ],
            )
        )
        hi = np.array(scene.domain_hi)
        result.plots.append(
            Plot(
                "snapshots",
                "The fluid particles (x-y, every z) at four times.",
                [
                    Panel(
                        f"T = {T:.2f}",
                        "x (m)",
                        "y (m)",
                        [Series("", p[:, 0], p[:, 1], "points", "C0")],
                        shapes=[Shape("rect", (lo[0], lo[1]), (hi[0], hi[1]))],
                        xlim=(lo[0], hi[0]),
                        ylim=(lo[1], hi[1]),
                        equal_aspect=True,
                    )
                    for T, p in snaps
                ],
                columns=2,
                panel_size=(6.0, 3.0),
            )
        )
        result.notes += [
            f"The front and eta are particle centres: at rest they read half a spacing inside "
            f"the fluid (Z(0) = 1 - 1/(2R) = {1 - 0.5 / resolution:.3f}, H(0) = "
            f"{1 - 0.5 / (self.n2 * resolution):.3f}). The experiment's gate took time to "
            f"lift, so the simulation runs ahead early on: the checked front error is taken "
            f"after delaying the simulation by a fitted start delay ({1000 * delay:.2f} ms "
            f"here, at most {1000 * GATE_DELAY_MAX:g} ms, least squares over T <= "
            f"{self.FRONT_T_MAX:g}); the error without it is reported beside it.",
            f"Sampled every dT = {self.DT:g}; T = n t sqrt(g / a) with n^2 = {self.n2}, i.e. "
            f"t {'sqrt(2 g / a)' if self.n2 == 2 else 'sqrt(g / a)'}; tau = t sqrt(g / a) "
            f"= T / n.",
        ]
        return result


# --- hydrostatic tank --------------------------------------------------------------------


class HydrostaticCase(Case):
    """A settled column: bottom pressure against the weight per floor area."""

    name = "hydrostatic"
    scene_name = "validate_hydrostatic"
    title = "Hydrostatic tank: bottom pressure and density after settling"
    SETTLE_TIME = 1.0
    """Seconds the column settles from rest before it is measured."""
    duration = SETTLE_TIME
    SAMPLE_DT = 0.01
    PRESSURE_TOLERANCE = 1.0  # %
    DENSITY_TOLERANCE = 1.0  # %
    description = (
        "A closed tank 0.05 x 0.12 x 0.05 m (no periodic axes) filled to H = 0.1 m settles "
        "from rest for 1 s. The bottom pressure p_b, the linear fit of p(y) over the "
        "particles of the central column (|x - 0.025| and |z - 0.025| < 0.0125 m) with y in "
        "[2h, H - 2h], extrapolated to y = 0, is checked against the weight per floor area "
        "W/A = N m g / A; the mean density error against 1 %. Reference: hydrostatics, "
        "p = rho0 g (H0 - y), H0 = N m / (rho0 A)."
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

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        scene = self.scene(resolution, overrides)
        result = self._result(scene, resolution, quick)
        sim = _simulation(scene, backend)
        settings = _settings(sim, resolution, result.characteristic_length, backend)
        p = sim.params
        g = float(np.linalg.norm(p.gravity))
        lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
        region = scene.regions[0]
        H = self.characteristic_length(scene)
        area = (region.hi[0] - region.lo[0]) * (region.hi[2] - region.lo[2])
        m, n = p.particle_mass, sim.n
        weight_per_area = n * m * g / area
        H0 = n * m / (p.rest_density * area)
        end = self.SETTLE_TIME * (QUICK_FRACTION if quick else 1.0)
        ts, kes, dens = [], [], []
        stepper = _Stepper(sim, tick)
        try:
            for t in np.linspace(0.0, end, int(round(end / self.SAMPLE_DT)) + 1):
                stepper.to(float(t))
                v = sim.read_state().v.astype(np.float64)
                ts.append(sim.time)
                kes.append(0.5 * m * float((v * v).sum()) / (n * m * g * H))
                dens.append(100.0 * sim.density_error()[0])
        except _blow_up_types() as exc:
            result.error = str(exc)
        _finish_settings(settings, sim)
        settings["settle time (s)"] = self.SETTLE_TIME
        result.settings = settings

        st = sim.read_state()
        x = st.x.astype(np.float64)
        pr = st.p.astype(np.float64)
        y = x[:, 1] - lo[1]
        cx, cz = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2])
        half_x, half_z = 0.25 * (hi[0] - lo[0]), 0.25 * (hi[2] - lo[2])
        central = (np.abs(x[:, 0] - cx) < half_x) & (np.abs(x[:, 2] - cz) < half_z)
        h = p.smoothing_length
        band = central & (y >= 2 * h) & (y <= H - 2 * h)
        fit_text = f"y in [2h, H - 2h] = [{2 * h:.4g}, {H - 2 * h:.4g}] m"
        if np.unique(np.round(y[band] / sim.spacing)).size < 2:
            band = central
            fit_text = (
                f"every central particle: [2h, H - 2h] holds fewer than two layers at h = "
                f"{h:.3g} m (R too small for this fit)"
            )
            result.notes.append(f"The pressure fit used {fit_text}.")
        p_b = slope = noise = None
        if np.unique(np.round(y[band] / sim.spacing)).size >= 2 and np.all(np.isfinite(pr)):
            slope, p_b = np.polyfit(y[band], pr[band], 1)
            resid = pr[band] - (p_b + slope * y[band])
            noise = 100.0 * float(np.sqrt(np.mean(resid**2))) / (p.rest_density * g * H0)
        rel = None if p_b is None else 100.0 * abs(p_b - weight_per_area) / weight_per_area
        result.metrics += [
            Metric(
                name="bottom pressure |p_b - W/A| / (W/A)",
                value=rel,
                unit="%",
                tolerance=self.PRESSURE_TOLERANCE,
                short="bottom pressure",
                definition=f"p_b: linear fit of p(y) over the central column's particles, "
                f"{fit_text}, at y = 0; W/A = N m g / A = {weight_per_area:.4g} Pa "
                f"(A = {area:.4g} m^2)",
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
                name="pressure noise: RMS(p - fit) / (rho0 g H0)",
                value=noise,
                unit="%",
                definition="over the fitted particles; H0 = N m / (rho0 A)",
            ),
            Metric(
                name="pressure gradient -dp/dy / (rho0 g)",
                value=None if slope is None else float(-slope / (p.rest_density * g)),
                definition="the fit's slope; 1 for hydrostatics at rest density",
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


# --- Poiseuille --------------------------------------------------------------------------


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


# --- obstacles ---------------------------------------------------------------------------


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
        scene = self.scene(resolution, overrides)
        result = self._result(scene, resolution, quick)
        sim = _simulation(scene, backend)
        settings = _settings(sim, resolution, result.characteristic_length, backend)
        p = sim.params
        gvec = np.array(p.gravity, dtype=np.float64)
        m = p.particle_mass
        lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
        closed = ~np.array(scene.periodic)
        end = self.duration * (QUICK_FRACTION if quick else 1.0)
        frames = np.linspace(0.0, end, int(round(end / self.FRAME_DT)) + 1)
        snap_t = [float(frames[np.abs(frames - end * f).argmin()]) for f in (0.3, 0.6, 1.0)]
        snaps = []
        ts, leaks, min_d, dens, e_tot = [], [], [], [], []
        e_pot0 = None
        stepper = _Stepper(sim, tick)
        try:
            for t in frames:
                stepper.to(float(t))
                st = sim.read_state()
                x = st.x.astype(np.float64)
                v = st.v.astype(np.float64)
                sd = np.full(len(x), np.inf)
                for ob in scene.obstacles:
                    sd = np.minimum(sd, ob.signed_distance(x))
                out_box = np.any(((x < lo) | (x > hi)) & closed, axis=1)
                ts.append(sim.time)
                leaks.append(int(np.count_nonzero((sd < 0.0) | out_box)))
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
                value=float(max(leaks)) if leaks else None,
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
            "leaks": np.array(leaks, dtype=np.float64),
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
                        [Series("leaks", ts_a, np.array(leaks, float), "line", "C3")],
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


CASES: dict[str, Case] = {
    c.name: c
    for c in (
        DamBreakCase(
            "dam_break_n2",
            2,
            3.3,
            "martin_moyce_1952_n2_front_table2.csv",
            "martin_moyce_1952_n2_height_table6.csv",
            (("martin_moyce_1952_n2_front_fig3_a2.25in_pysph.csv", "M&M 1952 Fig. 3 a = 2.25 in"),),
        ),
        DamBreakCase(
            "dam_break_n1",
            1,
            3.2,
            "martin_moyce_1952_n1_front.csv",
            "martin_moyce_1952_n1_height.csv",
        ),
        HydrostaticCase(),
        PoiseuilleCase(),
        ObstacleCase(),
    )
}
"""The validation cases by name, in the order `hybridfluid validate` runs them."""
