"""The validation cases: each runs a built-in scene (``scenes/validate_*.toml``) at a
resolution and measures it against its reference (see docs/validation.md).

The resolution R is the number of particle spacings across the case's characteristic
length L: a case asks for particles = fluid volume / (L / R)^3; every other key of the
scene file stays as it is (Poiseuille also rewrites its periodic lengths, 10 spacings).

The shared machinery is in :mod:`.base`, each case in a module of its own: :mod:`.dam_break`,
:mod:`.hydrostatic`, :mod:`.poiseuille`, :mod:`.obstacle`. The ``flip_*`` cases run the
dam breaks and the tank with the FLIP/APIC solver (scenes ``validate_flip_*.toml``).
"""

from __future__ import annotations

from .base import QUICK_FRACTION, Case, particles_for
from .dam_break import GATE_DELAY_MAX as GATE_DELAY_MAX  # outside __all__, as before
from .dam_break import DamBreakCase
from .dam_break import gate_delay as gate_delay  # outside __all__, as before
from .flip_convergence import FlipConvergenceCase
from .flip_volume import FlipVolumeCase
from .hydrostatic import FlipHydrostaticCase, HydrostaticCase
from .obstacle import ObstacleCase
from .poiseuille import PoiseuilleCase

__all__ = [
    "CASES",
    "QUICK_FRACTION",
    "Case",
    "DamBreakCase",
    "FlipConvergenceCase",
    "FlipHydrostaticCase",
    "FlipVolumeCase",
    "HydrostaticCase",
    "ObstacleCase",
    "PoiseuilleCase",
    "particles_for",
]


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
        DamBreakCase(
            "flip_dam_break_n2",
            2,
            3.3,
            "martin_moyce_1952_n2_front_table2.csv",
            "martin_moyce_1952_n2_height_table6.csv",
            (("martin_moyce_1952_n2_front_fig3_a2.25in_pysph.csv", "M&M 1952 Fig. 3 a = 2.25 in"),),
            method="FLIP/APIC",
        ),
        DamBreakCase(
            "flip_dam_break_n1",
            1,
            3.2,
            "martin_moyce_1952_n1_front.csv",
            "martin_moyce_1952_n1_height.csv",
            method="FLIP/APIC",
        ),
        FlipHydrostaticCase(),
        FlipVolumeCase(),
    )
}
CASES["flip_convergence"] = FlipConvergenceCase(CASES["flip_dam_break_n2"])
"""The validation cases by name, in the order `hybridfluid validate` runs them."""
