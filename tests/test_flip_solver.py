"""The FLIP/APIC solver as users meet it (``solver = "flip"`` in a scene, through
:class:`hybridfluid.Simulation`): physics against closed forms, the determinism contract
(run to run, thread count, batching, checkpoints), the carried affine matrices, bad
parameters refused by name."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid.params import ParamError
from hybridfluid.scenes import scene_from_dict


def flip_scene(particles=4000, *, hi=(0.4, 0.4, 0.2), fill_lo=(0, 0, 0), fill_hi=None, **params):
    data = {
        "name": "flip_box",
        "particles": particles,
        "domain": {"hi": list(hi)},
        "fluid": [{"shape": "box", "lo": list(fill_lo), "hi": list(fill_hi or hi)}],
        "params": {"solver": "flip", "flip_time_step": 1 / 240, **params},
    }
    return scene_from_dict(data)


# --- physics ---------------------------------------------------------------------------------


def test_a_blob_in_free_fall_falls_as_the_closed_form_says():
    # a cube of fluid far from the walls: the projection leaves a uniform velocity alone,
    # so after n steps v = n g dt (f32 state: to its rounding). The step is flip_time_step:
    # the SPH solvers' time_step is not FLIP's
    scene = flip_scene(
        1000,
        hi=(1.0, 1.0, 1.0),
        fill_lo=(0.4, 0.6, 0.4),
        fill_hi=(0.6, 0.8, 0.6),
        precision="f64",
        time_step=1e-3,
    )
    sim = hf.Simulation(scene)
    dt = sim.params.flip_time_step
    assert dt == 1 / 240
    sim.step(20)
    n = sim.steps
    assert sim.time == pytest.approx(n * dt)
    v = sim.state.v
    np.testing.assert_allclose(v[:, 1], -9.81 * sim.time, rtol=1e-9)
    np.testing.assert_allclose(v[:, [0, 2]], 0.0, atol=1e-9)
    assert sim.pressure_solve.unconverged == 0


def test_a_resting_pool_stays_at_rest_and_carries_hydrostatic_pressure():
    # a pool filling the bottom 40 % of the box: at rest, p at depth d = rho g d (from the
    # grid, interpolated to the particles). The ghost-fluid surface sits at the particles'
    # level set, a fraction of a spacing above the top layer: the pool settles from that
    # start in about a second (measured: 9 mm/s RMS after 30 steps, 0.5 after 240)
    sim = hf.Simulation(flip_scene(8000, fill_hi=(0.4, 0.16, 0.2)))
    sim.step(240)
    st = sim.read_state()
    rms = float(np.sqrt((st.vel.astype(np.float64) ** 2).sum(axis=0).mean()))
    print(f"resting pool, {sim.n} particles, 240 steps: velocity RMS {1e3 * rms:.3g} mm/s")
    assert rms < 2e-3
    y = st.x[:, 1].astype(np.float64)
    rho, g = sim.params.rest_density, 9.81
    surface = 0.16
    deep = y < 0.08
    err = np.abs(st.p[deep] - rho * g * (surface - y[deep])) / (rho * g * surface)
    print(f"hydrostatic pressure, deep half: largest error {100 * err.max():.2f} % of rho g H")
    assert err.max() < 0.015  # measured 0.75 %: the level-set surface 1.2 mm (0.1 spacing) low


def test_the_dam_break_stays_in_the_box_and_its_solves_converge():
    scene = hf.load_scene("dam_break", particles=3000, solver="flip")
    sim = hf.Simulation(scene)
    sim.advance_to(0.5)
    x = sim.read_state().x
    lo, hi = sim.domain
    assert np.all(x >= lo) and np.all(x <= hi)
    assert sim.pressure_solve.solves == sim.steps and sim.pressure_solve.unconverged == 0
    # the front has left the column (0.3 m wide at the start)
    assert x[:, 0].max() > 0.8


def test_no_particle_enters_an_obstacle_and_the_flow_goes_around_it():
    data = {
        "name": "flip_obstacles",
        "particles": 6000,
        "domain": {"hi": [0.6, 0.4, 0.2]},
        "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.2, 0.35, 0.2]}],
        "obstacle": [
            {"shape": "box", "lo": [0.3, 0.0, 0.0], "hi": [0.36, 0.06, 0.2]},
            {"shape": "sphere", "center": [0.45, 0.12, 0.1], "radius": 0.05},
        ],
        "params": {"solver": "flip", "flip_time_step": 1 / 240},
    }
    sim = hf.Simulation(scene_from_dict(data))
    # PBF has no obstacles: a live switch to it is refused as the scene loader refuses it
    with pytest.raises(ParamError, match="switch live to 'pbf'.*has obstacles: they need"):
        sim.set_params(solver="pbf")
    assert sim.params.solver == "flip"
    inside = 0
    for _ in range(30):
        sim.step(4)
        x = sim.read_state().x.astype(np.float64)
        in_box = np.all((x > [0.3, 0.0, 0.0]) & (x < [0.36, 0.06, 0.2]), axis=1)
        in_sphere = np.linalg.norm(x - [0.45, 0.12, 0.1], axis=1) < 0.05
        inside += int(in_box.sum() + in_sphere.sum())
    assert inside == 0
    # the surge reached past the obstacles
    assert sim.read_state().x[:, 0].max() > 0.5


def test_a_pointer_push_moves_the_fluid():
    sim = hf.Simulation(flip_scene(4000, fill_hi=(0.4, 0.16, 0.2)))
    sim.step(2)
    assert sim.push([0.2, 0.3, 0.1], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], 0.05)
    sim.step(1)
    assert sim.read_state().vel[0].max() > 0.3


# --- determinism -----------------------------------------------------------------------------


def _run(scene, calls, threads=None):
    before = numba.get_num_threads()
    try:
        if threads is not None:
            numba.set_num_threads(threads)
        sim = hf.Simulation(scene)
        for n in calls:
            sim.step(n)
        st = sim.read_state()
        return st.pos.copy(), st.vel.copy(), st.p.copy(), sim.checkpoint()["solver"]["affine"]
    finally:
        numba.set_num_threads(before)


def _same(a, b):
    for x, y in zip(a, b, strict=True):
        assert x.tobytes() == y.tobytes()


@pytest.mark.parametrize("transfer", ["apic", "flip"])
def test_runs_are_the_same_bit_for_bit_for_any_thread_count_and_batching(transfer):
    scene = hf.load_scene("dam_break", particles=2000, solver="flip", flip_transfer=transfer)
    ref = _run(scene, [12])
    _same(ref, _run(scene, [12]))
    _same(ref, _run(scene, [12], threads=1))
    _same(ref, _run(scene, [5, 7]))
    if transfer == "apic":
        assert np.abs(ref[3]).max() > 0  # the affine matrices are carried
    else:
        assert np.abs(ref[3]).max() == 0  # FLIP's particles carry none


def test_a_restored_checkpoint_continues_bit_for_bit_affine_matrices_included():
    scene = hf.load_scene("dam_break", particles=2000, solver="flip")
    a = hf.Simulation(scene)
    a.step(6)
    cp = a.checkpoint()
    assert cp["solver"]["affine"].shape == (3, 3, a.n)
    a.step(6)
    b = hf.Simulation(scene)
    b.restore(cp)
    b.step(6)
    assert a.read_state().pos.tobytes() == b.read_state().pos.tobytes()
    # without the affine matrices the run differs: they are state
    c = hf.Simulation(scene)
    c.restore({**cp, "solver": {}})
    c.step(6)
    assert a.read_state().pos.tobytes() != c.read_state().pos.tobytes()


def test_a_dropped_call_drops_its_affine_matrices_too():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=1000, solver="flip"))
    sim.step(3)
    kept = sim.checkpoint()["solver"]["affine"].copy()
    solver = sim._solver
    solver.substep(sim.params, hf.solver.Substep(*sim.domain, 1.0, math.inf, sim.spacing))
    solver.end_step(False)
    assert solver.carried()["affine"].tobytes() == kept.tobytes()


# --- parameters ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("flip_blend", 1.5, "flip_blend"),
        ("flip_transfer", "pic", "flip_transfer"),
        ("flip_tolerance", 0.0, "flip_tolerance"),
        ("flip_cfl", 6.0, "flip_cfl"),
        ("flip_time_step", 0.5, "flip_time_step"),
        ("flip_max_iterations", 0, "flip_max_iterations"),
    ],
)
def test_bad_flip_parameters_are_refused_by_name(key, value, message):
    sim = hf.Simulation(flip_scene(500))
    with pytest.raises(ParamError, match=message):
        sim.set_params(**{key: value})
    with pytest.raises(hf.SceneError, match=message):
        hf.load_scene("dam_break", solver="flip", **{key: value})


def test_the_cell_size_is_fixed_at_the_reset_and_the_live_ones_take_effect():
    sim = hf.Simulation(flip_scene(500))
    with pytest.raises(ParamError, match="flip_cell cannot change while the simulation runs"):
        sim.set_params(flip_cell=3.0)
    sim.set_params(flip_transfer="flip", flip_blend=0.5, flip_cfl=0.5, flip_tolerance=1e-5)
    sim.step(2)
    assert sim.params.flip_transfer == "flip" and sim.last_limits.dt <= 1 / 240


def test_particles_put_outside_the_box_come_back_into_it_and_the_run_goes_on():
    # a state set from outside (the user's arrays, a checkpoint): the grid's node indices of
    # a position beyond the box would lie outside its arrays, so the gather clamps it
    sim = hf.Simulation(hf.load_scene("dam_break", particles=2000, solver="flip"))
    sim.step(1)
    sim.state.x[0] = [-0.5, -0.3, 5.0]
    sim.state.x[1] = [3.0, 2.0, -1.0]
    sim.step(3)
    st = sim.read_state()
    lo, hi = sim.domain
    assert np.all((st.x >= lo) & (st.x <= hi))
    assert np.all(np.isfinite(st.x)) and np.all(np.isfinite(st.v))
    np.testing.assert_allclose(st.x[0, [0, 1]], lo[[0, 1]], atol=0.05)  # a corner, each
    np.testing.assert_allclose(st.x[1, [0, 1]], hi[[0, 1]], atol=0.05)


def test_a_solve_that_runs_out_of_iterations_is_counted():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=2000, solver="flip"))
    sim.set_params(flip_max_iterations=2, flip_tolerance=1e-8)
    sim.step(3)
    ps = sim.pressure_solve
    assert ps.solves == 3 and ps.unconverged == 3 and not ps.last.converged
    assert ps.last.iterations == 2 and ps.last.residual > 1e-8


# --- live switching --------------------------------------------------------------------------


def test_switching_solvers_live_keeps_the_particles_and_their_momentum():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=2000))
    assert sim.params.solver == "pbf"
    sim.step(8)
    for name in ("flip", "wcsph", "pbf", "flip"):
        before = sim.checkpoint()
        sim.set_params(solver=name)
        after = sim.read_state()
        # the switch itself moves nothing: the same positions and velocities, bit for bit
        assert after.pos.tobytes() == before["pos"].tobytes()
        assert after.vel.tobytes() == before["vel"].tobytes()
        assert sim.params.solver == name and sim.time == before["time"]
        sim.step(4)
        x = sim.read_state().x
        assert np.all(np.isfinite(x)) and np.all(x >= sim.domain[0]) and np.all(x <= sim.domain[1])
    assert sim.pressure_solve is not None and sim.pressure_solve.solves == 4
    # a reset goes back to the scene's solver
    sim.reset()
    assert sim.params.solver == "pbf" and sim.pressure_solve is None


def test_a_switch_to_the_accurate_solver_is_refused_with_the_way_out():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=500))
    with pytest.raises(ParamError, match="cannot switch live from 'pbf' to 'accurate'.*reset"):
        sim.set_params(solver="accurate")
    assert sim.params.solver == "pbf"
    sim.step(1)


def test_a_live_switch_is_replayed_from_a_checkpoint():
    scene = hf.load_scene("dam_break", particles=1500)
    a = hf.Simulation(scene)
    a.step(4)
    a.set_params(solver="flip")
    a.step(4)
    cp = a.checkpoint()
    assert cp["params"]["solver"] == "flip"
    a.step(4)
    b = hf.Simulation(scene)
    b.restore(cp)
    b.step(4)
    assert b.params.solver == "flip"
    assert a.read_state().pos.tobytes() == b.read_state().pos.tobytes()


def test_a_checkpoint_file_carries_the_affine_matrices(tmp_path):
    # run --resume's file (io/checkpoint.py) holds them as solver_affine
    from hybridfluid.io.checkpoint import read_checkpoint, write_checkpoint

    scene = hf.load_scene("dam_break", particles=1500, solver="flip")
    a = hf.Simulation(scene)
    a.step(5)
    write_checkpoint(tmp_path, a.checkpoint(), frames=1, next_frame=1)
    a.step(5)
    cp = read_checkpoint(tmp_path)
    assert cp["solver"]["affine"].shape == (3, 3, a.n)
    b = hf.Simulation(scene)
    b.restore(cp)
    b.step(5)
    assert a.read_state().pos.tobytes() == b.read_state().pos.tobytes()
