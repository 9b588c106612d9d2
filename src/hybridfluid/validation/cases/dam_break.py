"""The dam breaks against Martin & Moyce (1952): the surge front (checked, after a fitted
gate delay) and the residual column height (information), for columns of height a and 2a.
"""

from __future__ import annotations

import math

import numpy as np

from ...scenes import Scene
from ..model import Metric, Panel, Plot, Series, Shape
from ..reference import dam_break_time, read_reference
from .base import QUICK_FRACTION, Case, _blow_up_types, _finish_settings, _max_abs_error, _Stepper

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
        method: str = "",
    ) -> None:
        self.name = name
        self.method = method
        """The solver in words where it is not the accurate one (the title says it)."""
        self.n2 = n2
        self.T_end = T_end
        self.front_csv = front_csv
        self.height_csv = height_csv
        self.extra_fronts = extra_fronts
        self.scene_name = f"validate_{name}"
        self.title = f"Dam break n^2 = {n2} (Martin & Moyce 1952): surge front and column height"
        if method:
            self.title += f", {method}"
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
        by = f" ({self.method})" if self.method else ""
        return (
            f"Martin & Moyce 1952 dam break, column height {'2a' if self.n2 == 2 else 'a'}"
            f"{by}: surge front within {self.FRONT_TOLERANCE:g} a for T <= {self.FRONT_T_MAX:g}"
        )

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        scene, result, sim, settings = self._start(resolution, overrides, quick, backend)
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
