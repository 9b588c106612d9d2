"""Level 3-4: the step against physics (hydrostatics); the reference cases live in the
validation suite and are marked slow."""

from __future__ import annotations

import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid.scenes import scene_from_dict

G = 9.81


def column(particles: int, **params) -> hf.Scene:
    """A 0.2 x 0.3 x 0.2 m column of water at rest in a 0.2 x 0.5 x 0.2 m tank."""
    return scene_from_dict(
        {
            "name": "column",
            "particles": particles,
            "domain": {"hi": [0.2, 0.5, 0.2]},
            "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.2, 0.3, 0.2]}],
            "params": {"solver": "wcsph", "eos": "tait", **params},
        }
    )


def test_hydrostatic_column_settles_to_rho_g_h():
    # The column starts at rest density everywhere (no pressure) and falls into its
    # hydrostatic state, ringing acoustically; a high viscosity damps the ringing within a
    # second. Then the pressure, averaged over 0.2 s against the ringing that is left, must
    # follow p = rho0 g (H - y), H the height of the fluid's volume over the base: its slope
    # and its value at the floor within 15 % of rho0 g and rho0 g H. Measured: 1.13 and 1.12
    # (the same after 2.4 s, so settled). The excess is the deck's model at h = 2 x spacing:
    # the spiky gradient's first moment over the lattice is 0.947, not 1, so the pressure
    # gradient must be 1/0.947 = 1.056 x larger to hold the weight; the surface and wall
    # layers' truncated kernels add the rest. (The accurate solver is a separate issue.)
    sim = hf.Simulation(column(3000, viscosity=10.0))
    sim.run(1.0)
    h = sim.params.smoothing_length
    x_all, p_all = [], []
    for _ in range(10):
        sim.run(0.02)
        x_all.append(sim.state.x.copy())
        p_all.append(sim.state.p.astype(np.float64).copy())
    x, p = np.concatenate(x_all), np.concatenate(p_all)
    speed = np.linalg.norm(sim.state.v, axis=1)
    assert np.sqrt((speed**2).mean()) < 0.05  # settled: 5 cm/s of ringing at most

    H = sim.n * sim.params.particle_mass / (1000.0 * 0.2 * 0.2)
    inner = (x[:, 0] > h) & (x[:, 0] < 0.2 - h) & (x[:, 2] > h) & (x[:, 2] < 0.2 - h)
    inner &= x[:, 1] < H - 2 * h  # below the surface layer, whose pressure is clamped
    slope, p_floor = np.polyfit(x[inner, 1], p[inner], 1)
    assert -slope == pytest.approx(1000.0 * G, rel=0.15)
    assert p_floor == pytest.approx(1000.0 * G * H, rel=0.15)
    mean_err, _ = sim.density_error()
    assert mean_err < 0.01


def test_a_column_falls_freely_before_the_floor():
    # a blob of fluid dropped from rest falls at g: y_c(t) = y_c(0) - g t^2 / 2
    scene = scene_from_dict(
        {
            "name": "blob",
            "particles": 1500,
            "domain": {"hi": [0.4, 1.0, 0.4]},
            "fluid": [{"shape": "sphere", "center": [0.2, 0.8, 0.2], "radius": 0.08}],
        }
    )
    sim = hf.Simulation(scene.with_overrides(precision="f64"))
    y0 = sim.state.x[:, 1].mean()
    sim.run(0.2)
    assert sim.state.x[:, 1].mean() == pytest.approx(y0 - 0.5 * G * 0.2**2, abs=1e-3)
    assert sim.state.v[:, 1].mean() == pytest.approx(-G * 0.2, rel=1e-3)


def _deck_after_change(**live) -> hf.Simulation:
    sim = hf.Simulation(hf.load_scene("deck", particles=4000))
    sim.run(1.5)  # the random particles fall and gather at the bottom
    sim.set_params(**live)
    sim.run(1.0)
    return sim


def _height(sim: hf.Simulation) -> float:
    return float(sim.state.x[:, 1].mean())


def _kinetic(sim: hf.Simulation) -> float:
    return float(0.5 * (sim.state.v.astype(np.float64) ** 2).sum(axis=1).mean())


def test_deck_scene_shows_the_decks_effects():
    # The deck: a higher rest density makes a denser fluid (same mass, smaller volume), a
    # lower one a lighter fluid; a higher gas constant resists compression (density nearer
    # rho0) and turns bouncier; a higher viscosity slows the flow. Measured at 8,000
    # particles: mean height 0.141 m at rest; 0.079 (rho0 x2), 0.225 (rho0 / 2); median
    # density 1103 -> 995 (k x10) or 1420 (k / 4); kinetic energy 0.011 -> 0.0026 (mu x10).
    base = _deck_after_change()
    rho0 = base.params.rest_density
    dense = _deck_after_change(rest_density=2 * rho0)
    light = _deck_after_change(rest_density=rho0 / 2)
    assert _height(dense) < 0.75 * _height(base) < 0.75 * _height(light)
    stiff = _deck_after_change(gas_constant=10 * base.params.gas_constant)
    soft = _deck_after_change(gas_constant=base.params.gas_constant / 4)
    excess = {k: np.median(s.state.rho) / rho0 - 1 for k, s in [("stiff", stiff), ("soft", soft)]}
    excess["base"] = np.median(base.state.rho) / rho0 - 1
    assert excess["stiff"] < 0.5 * excess["base"] < 0.5 * excess["soft"]
    assert _kinetic(stiff) > 2 * _kinetic(base)
    thick = _deck_after_change(viscosity=10 * base.params.viscosity)
    assert _kinetic(thick) < 0.5 * _kinetic(base)
