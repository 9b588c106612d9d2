"""The FLIP/APIC dam break at two grid resolutions: how far its surge front moves when the
resolution doubles (reported, not checked), beside each run's error against Martin &
Moyce (1952).
"""

from __future__ import annotations

import numpy as np

from ...scenes import Scene
from ..model import Metric, Panel, Plot, Series
from ..reference import read_reference
from .base import QUICK_FRACTION, Case, Tick
from .dam_break import DamBreakCase


class FlipConvergenceCase(Case):
    """A dam-break case run at R and 2R: the front's change with the resolution."""

    runs = 2

    def __init__(self, front: DamBreakCase) -> None:
        self.front = front
        self.name = "flip_convergence"
        self.scene_name = front.scene_name
        self.duration = front.duration
        self.title = (
            f"FLIP/APIC dam break n^2 = {front.n2} at R and 2R: convergence of the surge front"
        )
        self.description = (
            f"The case {front.name!r} run at the resolution R and at 2R (8 x the particles, "
            f"cells half as wide). Reported: the largest change of the surge front Z = "
            f"x_max / a between the two over T <= {front.FRONT_T_MAX:g}, and each run's "
            f"error against Martin & Moyce (1952) after its fitted gate delay. Information "
            f"only: nothing is checked (the front's own case holds the tolerance)."
        )

    def characteristic_length(self, scene: Scene) -> float:
        return self.front.characteristic_length(scene)

    def length_text(self, scene: Scene) -> str:
        return self.front.length_text(scene)

    def list_line(self) -> str:
        return (
            f"FLIP/APIC dam break n^2 = {self.front.n2} at R and 2R: the front's change (reported)"
        )

    def scenes(self, resolution: int) -> list[Scene]:
        return [self.front.scene(resolution), self.front.scene(2 * resolution)]

    def run(self, resolution, *, quick=False, backend="numba", tick=None, overrides=None):
        runs = []
        for k, r in enumerate((resolution, 2 * resolution)):
            offset = k * self.duration * (QUICK_FRACTION if quick else 1.0)
            shifted = _shifted(tick, offset)
            runs.append(
                self.front.run(r, quick=quick, backend=backend, tick=shifted, overrides=overrides)
            )
        coarse, fine = runs
        scene = self.front.scene(resolution, overrides)
        result = self._result(scene, resolution, quick)
        result.error = coarse.error or fine.error
        # the coarse run's settings as they are (the report's resolution table reads them),
        # the fine run's under its R
        result.settings = {
            "case run twice": self.front.name,
            **coarse.settings,
            **{f"R = {2 * resolution}: {k}": v for k, v in fine.settings.items()},
        }
        t_max = self.front.FRONT_T_MAX
        Tc, Zc = coarse.tables["front"]["T"], coarse.tables["front"]["Z"]
        Tf, Zf = fine.tables["front"]["T"], fine.tables["front"]["Z"]
        common = Tc[(Tc <= t_max + 1e-9) & (Tc <= Tf[-1] + 1e-9)] if len(Tf) else Tc[:0]
        change = (
            float(np.abs(np.interp(common, Tc, Zc) - np.interp(common, Tf, Zf)).max())
            if len(common)
            else None
        )
        checked_name = coarse.checked[0].name if coarse.checked else None

        def front_error(r):
            return next((m.value for m in r.metrics if m.name == checked_name), None)

        result.metrics += [
            Metric(
                name=f"largest change of the front Z between R = {resolution} and "
                f"{2 * resolution}, T <= {t_max:g}",
                value=change,
                short="front change",
                definition="max over the coarse run's samples of |Z_R(T) - Z_2R(T)| (the "
                "fine run interpolated linearly in T)",
            ),
            Metric(
                name=f"front error against M&M at R = {resolution} (after the gate delay)",
                value=front_error(coarse),
                definition=f"the case {self.front.name!r}'s checked metric at R = {resolution}",
            ),
            Metric(
                name=f"front error against M&M at R = {2 * resolution} (after the gate delay)",
                value=front_error(fine),
                definition=f"the same at R = {2 * resolution}",
            ),
        ]
        result.tables["fronts"] = {
            "T": common,
            f"Z_R{resolution}": np.interp(common, Tc, Zc),
            f"Z_R{2 * resolution}": np.interp(common, Tf, Zf) if len(Tf) else common * np.nan,
        }
        ref = read_reference(self.front.front_csv)
        result.plots.append(
            Plot(
                "fronts",
                "The surge front at the two resolutions against Martin & Moyce (1952).",
                [
                    Panel(
                        "surge front",
                        "T",
                        "Z = x_front / a",
                        [
                            Series(f"R = {resolution}", Tc, Zc, "line", "C0"),
                            Series(f"R = {2 * resolution}", Tf, Zf, "dashed", "C1"),
                            Series("M&M 1952", ref["T"], ref["Z"], "markers", "k"),
                        ],
                    )
                ],
            )
        )
        result.notes.append(
            "A front that moves less as R doubles has converged; one that converges away from "
            "the data is the model's (FLIP here is inviscid with free-slip walls), not the "
            "resolution's."
        )
        return result


def _shifted(tick: Tick | None, offset: float) -> Tick | None:
    """``tick`` told the case's time: the second run's times follow the first's."""
    if tick is None:
        return None
    return lambda t: tick(offset + t)
