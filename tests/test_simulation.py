"""Level 3: invariants of the whole step, and the Simulation API."""

from __future__ import annotations

import math

import numpy as np
import pytest

import hybridfluid as hf
from conftest import binned_backend
from hybridfluid import ParamError
from hybridfluid.kernels import poly6_coefficient, spiky_gradient_coefficient
from hybridfluid.kernels import viscosity_laplacian_coefficient as visc_coef
from hybridfluid.solver.wcsph import consts as nk
from hybridfluid.solver.wcsph.numba import Stages as WCSPHStages


def small(name="dam_break", n=3000, **kw):
    return hf.Simulation(hf.load_scene(name, particles=n, **kw))


def test_pair_forces_sum_to_zero_without_walls(rng):
    # sum_i m a_i = 0 for pressure + viscosity (no gravity, no walls): momentum conserved
    n, h, m, mu = 800, 0.04, 0.003, 0.5
    x = rng.uniform(0.1, 0.4, (n, 3))
    v = rng.normal(0, 1.0, (n, 3))
    b, _ = binned_backend(x, v, h, (0, 0, 0), (0.5, 0.5, 0.5))
    WCSPHStages(b).density(
        nk.DensityConsts(inv_h2=1 / h**2, m_poly6=m * poly6_coefficient(h) * h**6)
    )
    b.pressure("ideal", 1000.0, 50.0, False)
    c = nk.ForceConsts(
        inv_h2=1 / h**2,
        r_min2=1e-12,
        m_spiky=m * spiky_gradient_coefficient(h) * h,
        mu_m_visc=mu * m * visc_coef(h) * h,
        gx=0.0,
        gy=0.0,
        gz=0.0,
    )
    WCSPHStages(b).forces(c)
    total = (m * b.acc).sum(axis=1)
    scale = (m * np.abs(b.acc)).sum()
    assert scale > 0
    assert np.all(np.abs(total) < 1e-12 * scale)


def test_momentum_conserved_by_the_step_away_from_walls():
    # a blob of fluid flying through a big empty box with no gravity: no wall is touched
    import dataclasses

    scene = hf.load_scene("drop", particles=2000, gravity=[0, 0, 0], precision="f64")
    blob = [r for r in scene.regions if r.shape == "sphere"]
    blob = [dataclasses.replace(blob[0], velocity=(0.3, 0.0, -0.2))]
    scene = dataclasses.replace(scene, regions=tuple(blob))
    sim = hf.Simulation(scene)
    p0 = sim.state.v.sum(axis=0).copy()
    sim.step(60)
    x = sim.state.x
    lo, hi = sim.domain
    assert np.all(x.min(0) - lo > sim.params.smoothing_length)  # really away from walls
    assert np.all(hi - x.max(0) > sim.params.smoothing_length)
    np.testing.assert_allclose(sim.state.v.sum(axis=0), p0, atol=1e-9 * sim.n)


def test_no_particle_leaves_the_box_under_violent_motion(rng):
    sim = small(n=3000, gravity=[30.0, -60.0, 20.0])
    lo, hi = sim.domain
    for k in range(40):
        if k % 5 == 0:  # shove everything hard, in random directions, at the walls
            sim.state.v[:] = rng.normal(0, 15.0, sim.state.v.shape)
        sim.step(5)
        x = sim.state.x
        assert np.all(x >= lo) and np.all(x <= hi)
        assert np.all(np.isfinite(x))


def test_the_same_scene_twice_gives_identical_frames():
    a, b = small(n=2500), small(n=2500)
    for _ in range(3):
        a.step(15)
        b.step(15)
        np.testing.assert_array_equal(a.state.x, b.state.x)
        np.testing.assert_array_equal(a.state.rho, b.state.rho)
    assert a.time == b.time


def test_float32_and_float64_agree():
    # Early in a dam break (40 steps, ~0.015 s) the two precisions differ only by rounding:
    # positions within 1e-5 m (the spacing is 2e-2 m), densities within 1e-4 relative.
    # WCSPH pinned: these are its steps (PBF's 40 steps are 0.17 s; see test_pbf.py)
    a = small(n=2500, precision="f32", solver="wcsph")
    b = small(n=2500, precision="f64", solver="wcsph")
    assert a.state.x.dtype == np.float32 and b.state.x.dtype == np.float64
    a.step(40)
    b.advance_to(a.time)
    assert abs(a.time - b.time) < 1e-12
    assert np.abs(a.state.x - b.state.x).max() < 1e-5
    np.testing.assert_allclose(a.state.rho, b.state.rho, rtol=1e-4)


def test_state_views_stay_valid_and_writable():
    sim = small(n=1500)
    x = sim.state.x
    assert x.shape == (sim.n, 3) and sim.state.v.shape == (sim.n, 3)
    assert sim.state.rho.shape == (sim.n,) and sim.state.p.shape == (sim.n,)
    before = x.copy()
    sim.step(20)
    assert x is not None and not np.array_equal(x, before)  # the same view now shows step 20
    np.testing.assert_array_equal(x, sim.state.x)
    sim.state.v[:] = 0.0  # writes reach the simulation
    sim.step(1)
    assert np.abs(sim.state.v).max() < 0.5


def test_run_lands_on_the_time_exactly():
    sim = small(n=1500)
    sim.run(0.0123)
    assert sim.time == pytest.approx(0.0123, abs=1e-12)
    sim.run(0.01)
    assert sim.time == pytest.approx(0.0223, abs=1e-12)


def test_set_params_validates_and_changes_nothing_on_error():
    sim = small(n=1500)
    before = sim.params
    with pytest.raises(ParamError, match=r"viscosity.*out of range"):
        sim.set_params(viscosity=-1.0, gas_constant=30.0)
    assert sim.params is before
    with pytest.raises(ParamError, match="unknown parameter 'viscocity'"):
        sim.set_params(viscocity=1.0)
    with pytest.raises(ParamError, match="precision cannot change while"):
        sim.set_params(precision="f64")
    with pytest.raises(ParamError, match="smoothing_length.*spacing"):
        sim.set_params(smoothing_length=sim.spacing * 0.5)
    assert sim.params is before


def test_set_params_takes_effect_at_the_next_step():
    # WCSPH pinned: viscosity is its parameter (PBF's is xsph_c)
    a, b = small(n=2000, solver="wcsph"), small(n=2000, solver="wcsph")
    a.step(10)
    b.step(10)
    b.set_params(viscosity=5.0)
    a.step(10)
    b.step(10)
    assert not np.array_equal(a.state.v, b.state.v)
    # the thicker fluid moves less
    assert np.abs(b.state.v).mean() < np.abs(a.state.v).mean()


def test_push_moves_particles_near_the_ray_and_not_far_ones():
    sim = small(n=4000)
    sim.step(2)
    v0 = sim.state.v.copy()
    x = sim.state.x.copy()
    origin, direction = np.array([0.15, 2.0, 0.2]), np.array([0.0, -1.0, 0.0])
    radius = 0.05
    assert sim.push(origin, direction, [0.0, 0.0, 3.0], radius) is True
    sim.step(1)
    dv = np.linalg.norm(sim.state.v - v0, axis=1)
    d_axis = np.hypot(x[:, 0] - 0.15, x[:, 2] - 0.2)
    near = (d_axis < 0.8 * radius) & (x[:, 1] > x[:, 1].max() - radius)
    far = d_axis > 4 * radius
    assert near.sum() > 3
    assert np.median(sim.state.v[near, 2]) > 2.0
    assert np.abs(dv[far]).max() < 0.2


def test_push_that_misses_touches_nothing():
    sim = small(n=1500)
    sim.step(1)
    v0 = sim.state.v.copy()
    assert sim.push([1.5, 0.7, 0.2], [0, 1, 0], [5, 5, 5], 0.02) is False
    sim.step(1)
    assert np.abs(sim.state.v - v0).max() < 0.1


def test_blow_up_is_detected_named_and_leaves_the_last_good_state():
    # WCSPH pinned: a fixed step past its acoustic limit blows up (PBF is stable there)
    sim = small(n=2000, solver="wcsph", time_stepping="fixed", time_step=0.004)
    with pytest.raises(hf.BlowUpError) as err:
        for _ in range(200):
            sim.step(5)
    msg = str(err.value)
    assert "blew up at step" in msg and "t = " in msg and "time step too large" in msg
    assert err.value.step > 0 and err.value.time > 0
    assert np.all(np.isfinite(sim.state.x)) and np.all(np.isfinite(sim.state.v))
    assert sim.time < err.value.time


def test_blow_up_names_a_recent_parameter_change():
    sim = small(n=2000, solver="wcsph", time_stepping="fixed", time_step=2e-4)
    sim.step(20)
    sim.set_params(sound_speed=2000.0)
    with pytest.raises(hf.BlowUpError, match="sound_speed changed from"):
        for _ in range(100):
            sim.step(5)


def test_reset_restores_the_initial_state():
    sim = small(n=1500)
    x0 = sim.state.x.copy()
    sim.set_params(viscosity=2.0)
    sim.step(30)
    sim.reset()
    assert sim.time == 0 and sim.steps == 0 and sim.params.viscosity == 2.0
    np.testing.assert_array_equal(sim.state.x, x0)


def test_density_error_and_neighbours_at_the_start():
    sim = small(n=6000)
    sim.step(1)
    mean, worst = sim.density_error()
    assert 0 <= mean < 0.01 and worst < 0.05
    # h = 2 x spacing: 26 in a perfect lattice, 33 in a random fill, fewer at the surfaces
    assert 20 < sim.neighbour_count() < 35


def test_cfl_step_follows_the_sound_speed():
    sim = small(n=1500, solver="wcsph")  # WCSPH pinned: its step follows the sound speed
    sim.step(1)
    dt1 = sim.last_limits.dt
    sim.set_params(sound_speed=4 * sim.params.sound_speed)
    sim.step(1)
    assert sim.last_limits.dt == pytest.approx(dt1 / 4, rel=0.1)
    assert math.isfinite(sim.last_limits.acoustic)


def test_a_follower_sees_every_batch_and_changes_no_bit(monkeypatch):
    """sim.follow (the notebook viewer's hook): a call that steps is taken in batches, the
    follower told after each, in the stepping thread; by the batching contract the bits are
    those of a run without a follower."""
    plain = small("dam_break", n=2000, solver="pbf")
    plain.step(6)
    plain.advance_to(0.05)
    followed = small("dam_break", n=2000, solver="pbf")
    monkeypatch.setattr(hf.simulation, "FOLLOW_INTERVAL_S", 0.0)  # a batch per substep
    seen = []
    unfollow = followed.follow(lambda sim: seen.append((sim.steps, sim.time)))
    assert followed.step(6) == 6
    assert [s for s, _ in seen] == [1, 2, 3, 4, 5, 6]
    followed.advance_to(0.05)
    assert followed.time == 0.05 == plain.time
    assert followed.steps == plain.steps and seen[-1] == (followed.steps, 0.05)
    np.testing.assert_array_equal(followed.state.x, plain.state.x)
    np.testing.assert_array_equal(followed.state.v, plain.state.v)
    # a stop() of the caller still ends the call where it says
    calls = []
    assert followed.step(5, stop=lambda: calls.append(1) or len(calls) == 2) == 2
    # reset and restore tell the follower; unfollow ends it
    seen.clear()
    cp = followed.checkpoint()
    followed.reset()
    followed.restore(cp)
    assert seen == [(0, 0.0), (cp["steps"], cp["time"])]
    unfollow()
    followed.step(2)
    assert len(seen) == 2


def test_a_refusal_names_the_parameter_that_was_changed():
    """A combination check speaks of the parameters it weighs the change against (here PBF's
    iterations and step): the refusal still starts with what the caller changed, gravity."""
    sim = small("dam_break", n=2000, solver="pbf", pbf_iterations=1, time_step=1 / 120)
    with pytest.raises(hf.ParamError) as refused:
        sim.set_params(gravity=[0, -40, 0])
    text = str(refused.value)
    assert text.startswith("gravity = [0, -40, 0]: refused: pbf_iterations = 1"), text
    assert "or lower gravity" in text
    assert sim.params.gravity == (0.0, -9.81, 0.0)
