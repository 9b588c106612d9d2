"""The accurate solver: Wendland kernel, boundary particles, obstacles, periodic axes,
viscosity against an analytic decay, and no leaks. (The validation cases against
experiments are in tests/test_validation.py, marked slow.)"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid.kernels import grad_w_wendland, lattice_kernel_sum, w_wendland
from hybridfluid.params import ParamError
from hybridfluid.scenes import SceneError, builtin_scene_names, resolve, scene_from_dict
from hybridfluid.solver.accurate import numba as numba_accurate
from hybridfluid.solver.accurate.consts import Domain, Integration


def box_scene(
    particles=1000, *, hi=(0.1, 0.1, 0.1), fill_hi=None, obstacles=(), periodic=(), **params
):
    data = {
        "name": "box",
        "particles": particles,
        "domain": {"hi": list(hi), **({"periodic": list(periodic)} if periodic else {})},
        "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": list(fill_hi or hi)}],
        "params": {"solver": "accurate", **params},
    }
    if obstacles:
        data["obstacle"] = list(obstacles)
    return scene_from_dict(data)


# --- the kernel ----------------------------------------------------------------------------


def test_wendland_is_normalised_and_its_gradient_is_its_derivative():
    h = 0.7
    r = np.linspace(0.0, h, 200_001)
    f = 4.0 * np.pi * r * r * w_wendland(r, h)
    assert np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)) == pytest.approx(1.0, rel=1e-8)
    assert w_wendland(np.array([h, 2 * h]), h).tolist() == [0.0, 0.0]
    x = np.array([[0.31, -0.12, 0.2]])
    eps = 1e-6
    num = [
        (w_wendland(np.linalg.norm(x + eps * e), h) - w_wendland(np.linalg.norm(x - eps * e), h))
        / (2 * eps)
        for e in np.eye(3)
    ]
    assert grad_w_wendland(x, h)[0] == pytest.approx(np.array(num).ravel(), rel=1e-6)


def test_wendland_lattice_sums_are_near_their_continuum_values_at_three_spacings():
    # what the accurate solver's hydrostatics rest on: the gradient's first moment over the
    # lattice, -sum_j V x_j dW/dx_j (1 in the continuum), and the density sum
    s, h = 1.0, 3.0
    n = 4
    axis = np.arange(-n, n + 1) * s
    g = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    moment = -(g[:, 0] * grad_w_wendland(g, h)[:, 0]).sum() * s**3
    assert moment == pytest.approx(1.0, abs=1e-3)
    assert lattice_kernel_sum(s, h, "wendland") * s**3 == pytest.approx(1.0, abs=5e-3)


# --- boundary particles and scenes -------------------------------------------------------------


def test_boundary_particles_fill_the_support_beyond_every_wall():
    scene = box_scene(1000)
    r = resolve(scene)
    s, h = r.spacing, r.params.smoothing_length
    assert h == pytest.approx(3 * s)
    b = r.boundary
    lo, hi = np.zeros(3), np.full(3, 0.1)
    outside = np.any((b < lo) | (b > hi), axis=1)
    assert outside.all()  # no boundary particle inside the box
    # layers at s/2, 3s/2, 5s/2 beyond each wall: the full support
    below = np.unique(np.round(b[b[:, 1] < 0, 1] / s, 6))
    assert below.tolist() == pytest.approx([-2.5, -1.5, -0.5])
    depth = np.max(np.maximum(lo - b, b - hi), axis=1)
    assert depth.max() == pytest.approx(2.5 * s)


def test_wall_and_corner_particles_read_rest_density_on_the_initial_lattice():
    sim = hf.Simulation(box_scene(1000, gravity=[0, 0, 0], time_stepping="fixed", time_step=1e-7))
    sim.step(1)
    rho = sim.state.rho.astype(np.float64) / 1000.0
    assert rho.min() == pytest.approx(1.0, abs=0.01)
    assert rho.max() == pytest.approx(1.0, abs=0.01)


def test_the_deck_wall_force_leaves_wall_particles_short_of_neighbours():
    # boundary = "walls" is the deck's wall force alone: the particles next to a wall miss
    # the neighbours beyond it (what the boundary particles supply, previous test)
    def floor_layer_density(boundary):
        sim = hf.Simulation(
            box_scene(
                1000,
                gravity=[0, 0, 0],
                time_stepping="fixed",
                time_step=1e-7,
                boundary=boundary,
            )
        )
        sim.step(1)
        floor = sim.state.x[:, 1] < sim.spacing
        return float(sim.state.rho[floor].mean()) / 1000.0

    assert floor_layer_density("particles") == pytest.approx(1.0, abs=0.01)
    assert floor_layer_density("walls") < 0.9


def test_obstacles_carve_the_fluid_and_carry_boundary_shells():
    obstacles = [
        {"shape": "box", "lo": [0.03, 0.0, 0.03], "hi": [0.06, 0.04, 0.06]},
        {"shape": "sphere", "center": [0.07, 0.07, 0.05], "radius": 0.025},
    ]
    scene = box_scene(4000, obstacles=obstacles)
    r = resolve(scene)
    s = r.spacing
    for ob in scene.obstacles:
        d = ob.signed_distance(r.positions)
        assert d.min() >= 0.5 * s - 1e-9  # no fluid in or touching the obstacle
    box, sphere = scene.obstacles
    inner = r.boundary[np.all((r.boundary > 0) & (r.boundary < 0.1), axis=1)]
    d_box, d_sph = box.signed_distance(inner), sphere.signed_distance(inner)
    on_box, on_sph = np.abs(d_box) < np.abs(d_sph), np.abs(d_sph) <= np.abs(d_box)
    assert d_box[on_box].max() < 0 and d_box[on_box].min() >= -3 * s - 1e-9
    # the sphere's shells: radii R - s/2, R - 3s/2, R - 5s/2, each about 4 pi r^2 / s^2 points
    radii = np.round(-d_sph[on_sph] / s, 6)
    assert sorted(set(radii.tolist())) == pytest.approx([0.5, 1.5, 2.5])
    outer = (radii == 0.5).sum()
    assert outer == pytest.approx(4 * math.pi * (0.025 - 0.5 * s) ** 2 / s**2, rel=0.01)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"obstacle": [{"shape": "cone"}]}, "obstacle[0].shape = 'cone'"),
        ({"obstacle": [{"shape": "box", "lo": [0, 0, 0]}]}, "a box needs hi"),
        ({"obstacle": [{"shape": "sphere", "center": [0, 0, 0], "radius": -1}]}, "radius"),
        ({"obstacle": [{"shape": "box", "lo": [0, 0, 0], "hi": [1, 1, 1], "colour": 1}]}, "colour"),
        ({"obstacle": [{"shape": "box", "lo": [2, 2, 2], "hi": [3, 3, 3]}]}, "outside the domain"),
        ({"domain": {"hi": [1, 1, 1], "periodic": ["w"]}}, "domain.periodic"),
        ({"domain": {"hi": [1, 1, 1], "periodic": "x"}}, "domain.periodic"),
    ],
)
def test_bad_obstacles_and_periodic_axes_are_refused_by_name(change, message):
    data = {
        "name": "bad",
        "domain": {"hi": [1, 1, 1]},
        "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.5, 0.5, 0.5]}],
        "params": {"solver": "accurate"},
        **change,
    }
    with pytest.raises(SceneError, match=message.replace("[", r"\[").replace("(", r"\(")):
        scene_from_dict(data)


def test_obstacles_and_periodic_axes_need_the_accurate_solver():
    ob = [{"shape": "sphere", "center": [0.05, 0.05, 0.05], "radius": 0.01}]
    for solver in ("pbf", "wcsph"):
        with pytest.raises(SceneError, match="need solver = 'accurate'"):
            resolve(box_scene(500, obstacles=ob, solver=solver))
        with pytest.raises(SceneError, match="periodic axes: they need solver"):
            resolve(box_scene(500, periodic=["x"], solver=solver))
    with pytest.raises(SceneError, match="need boundary = 'particles'"):
        resolve(box_scene(500, obstacles=ob, boundary="walls"))


def test_a_periodic_axis_shorter_than_three_supports_is_refused_at_the_start():
    scene = box_scene(200, hi=(0.1, 0.1, 0.02), periodic=["z"])
    with pytest.raises(ParamError, match="periodic axis z is 0.02 m long"):
        hf.Simulation(scene)


def test_a_live_smoothing_length_the_periodic_axes_cannot_hold_is_refused():
    sim = hf.Simulation(box_scene(2000, hi=(0.07, 0.1, 0.1), periodic=["x"]))
    h = sim.params.smoothing_length  # 0.021 m: the 0.07 m axis holds 2.5 h
    with pytest.raises(ParamError, match="periodic axis x is 0.07 m long"):
        sim.set_params(smoothing_length=0.03)
    assert sim.params.smoothing_length == h  # nothing changed
    sim.set_params(smoothing_length=1.1 * h)


# --- dynamics ---------------------------------------------------------------------------------


def periodic_cube(particles, L, **params):
    return scene_from_dict(
        {
            "name": "cube",
            "particles": particles,
            "domain": {"hi": [L, L, L], "periodic": ["x", "y", "z"]},
            "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [L, L, L]}],
            "params": {"solver": "accurate", "gravity": [0, 0, 0], "precision": "f64", **params},
        }
    )


def test_a_periodic_box_keeps_its_momentum_and_its_particles(rng):
    sim = hf.Simulation(periodic_cube(1000, 0.1, sound_speed=2.0, viscosity_model="artificial"))
    v = rng.normal(scale=0.1, size=(sim.n, 3))
    sim.state.v[:] = v
    p0 = sim.state.v.sum(axis=0).copy()
    x0 = sim.state.x.copy()
    sim.run(0.05)
    st = sim.state
    # pair forces cancel, no walls: total momentum to rounding
    assert np.abs(st.v.sum(axis=0) - p0).max() < 1e-9 * sim.n
    assert st.x.min() >= 0.0 and st.x.max() < 0.1
    moved = np.abs(st.x - x0).max(axis=1)
    assert (moved > 0.05).any()  # some particle crossed a face and came back in on the other side


@pytest.mark.parametrize("model", ["artificial", "laminar"])
def test_runs_are_the_same_bits_on_one_thread_and_on_all(model):
    # a cell's window holds the same blocks in the same order whichever thread builds it:
    # the obstacle case (boundary particles, a box, a sphere) and a periodic axis
    import numba

    scene = hf.load_scene("validate_dam_break_n2", particles=3000, viscosity_model=model)
    states = []
    before = numba.get_num_threads()
    try:
        for threads in (1, numba.config.NUMBA_NUM_THREADS):
            numba.set_num_threads(threads)
            for s in (scene, hf.load_scene("validate_obstacle", particles=1500)):
                sim = hf.Simulation(s)
                sim.step(30)
                states.append((sim.state.pos.copy(), sim.state.vel.copy(), sim.state.p.copy()))
    finally:
        numba.set_num_threads(before)
    half = len(states) // 2
    for one, every in zip(states[:half], states[half:], strict=True):
        for a, b in zip(one, every, strict=True):
            assert np.array_equal(a, b)


@pytest.mark.parametrize("model", ["laminar", "laplacian"])
def test_a_shear_wave_decays_at_the_rate_of_its_viscosity(model):
    # u_x = U sin(2 pi y / L) in a periodic box decays as exp(-nu k^2 t) (k = 2 pi / L):
    # an exact solution of the Navier-Stokes equations. The Morris laminar viscosity must
    # give nu within 3 %; the deck's Laplacian viscosity is reported, not promised (its
    # kernel Laplacian is not a consistent estimate): measured below.
    L, mu = 0.01, 0.1
    sim = hf.Simulation(
        periodic_cube(1728, L, viscosity=mu, viscosity_model=model, sound_speed=0.1)
    )
    U = 1e-3
    k = 2 * math.pi / L
    st = sim.state
    st.v[:, 0] = U * np.sin(k * st.x[:, 1])
    nu = mu / 1000.0
    t_end = 0.5 / (nu * k * k)
    sim.advance_to(t_end)
    st = sim.state
    amp = 2.0 * np.mean(st.v[:, 0] * np.sin(k * st.x[:, 1]))
    rate = -math.log(amp / U) / t_end / (nu * k * k)
    if model == "laminar":
        assert rate == pytest.approx(1.0, abs=0.03)
    else:
        assert 0.5 < rate < 2.0  # the right order; its exact value is in the closing note


# --- no leaks ---------------------------------------------------------------------------------


def test_the_guard_puts_a_fast_particle_back_out_of_an_obstacle():
    # particle 0 runs at 80 m/s into a box (x 0.40 -> 0.48 in one 1 ms step), particle 1 at
    # 80 m/s into a sphere (z 0.20 -> 0.28, 0.04 from its centre): both end on the surface
    # they crossed, with no velocity into it
    pos = np.array([[0.40, 0.3], [0.5, 0.3], [0.5, 0.2]])
    vel = np.array([[80.0, 0.0], [0.0, 0.0], [0.0, 80.0]])
    boxes = np.array([[0.45, 0.45, 0.45, 0.55, 0.55, 0.55]])
    spheres = np.array([[0.3, 0.3, 0.32, 0.05]])
    lo, hi = np.zeros(3), np.ones(3)
    dom = Domain(lo, hi, hi - lo, np.zeros(3, np.bool_), boxes, spheres)
    walls = Integration(reach=0.0, k_wall=0.0, damp=0.0, margin=1e-9, limit2=1e12)
    _, bad, guarded = numba_accurate.integrate(pos, vel, np.zeros((3, 2)), 1e-3, dom, walls)
    assert (bad, guarded) == (0, 2)
    assert pos[:, 0] == pytest.approx([0.45, 0.5, 0.5], abs=1e-8)
    assert vel[:, 0].tolist() == [0.0, 0.0, 0.0]
    assert pos[:, 1] == pytest.approx([0.3, 0.3, 0.27], abs=1e-8)
    assert vel[2, 1] == pytest.approx(0.0, abs=1e-12)


def test_the_guard_never_puts_a_particle_out_of_the_domain():
    # a box standing on the floor and a sphere cut by the floor: a particle just inside
    # either, near the floor, must leave through a side (for the sphere: along the floor),
    # not through the floor into the wall
    pos = np.array([[0.45, 0.305], [0.001, 0.002], [0.5, 0.3]])
    vel = np.zeros((3, 2))
    boxes = np.array([[0.4, 0.0, 0.4, 0.6, 0.2, 0.6]])  # on the floor, y 0..0.2
    spheres = np.array([[0.3, 0.02, 0.3, 0.05]])  # centre 2 cm above the floor
    lo, hi = np.zeros(3), np.ones(3)
    dom = Domain(lo, hi, hi - lo, np.zeros(3, np.bool_), boxes, spheres)
    walls = Integration(reach=0.0, k_wall=0.0, damp=0.0, margin=1e-9, limit2=1e12)
    _, bad, guarded = numba_accurate.integrate(pos, vel, np.zeros((3, 2)), 1e-6, dom, walls)
    assert (bad, guarded) == (0, 2)
    assert np.all(pos >= 0.0) and np.all(pos <= 1.0)
    assert pos[0, 0] == pytest.approx(0.4, abs=1e-8)  # out through the nearest side face
    assert pos[1, 0] == pytest.approx(0.001)
    d = np.linalg.norm(pos[:, 1] - spheres[0, :3])
    assert d >= spheres[0, 3] and pos[1, 1] == pytest.approx(1e-9, abs=1e-12)


def _inside_anywhere(scene, x):
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    out = np.any((x < lo) | (x > hi), axis=1)
    for ob in scene.obstacles:
        out |= ob.signed_distance(x) < 0.0
    return int(out.sum())


@pytest.mark.parametrize(
    ("name", "finer"),
    [(name, 1) for name in builtin_scene_names()] + [("validate_obstacle", 4)],
)
def test_no_particle_leaks_from_a_builtin_scene_even_when_thrown_at_speed(name, finer):
    # every built-in scene, at a coarse resolution (the obstacle case also at 4x the
    # particles), with its fluid thrown along +x and down (3 m/s, or a tenth of the scene's
    # max_speed where that is lower: the Poiseuille case's fluid is slow by design): no
    # particle outside the box or inside an obstacle at any output time
    base = hf.load_scene(name)
    n = finer * (800 if base.params.get("solver") == "accurate" else 1500)
    if any(base.periodic):  # the coarsest resolution a periodic axis allows (3 supports)
        sides = zip(base.domain_lo, base.domain_hi, base.periodic, strict=True)
        shortest = min(b - a for a, b, p in sides if p)
        n = max(n, math.ceil(sum(r.volume for r in base.regions) / (shortest / 9.5) ** 3))
    speed = min(3.0, 0.1 * resolve(base).params.max_speed)
    throw = tuple(speed * c for c in (1.0, -0.3, 0.2))
    regions = tuple(dataclasses.replace(r, velocity=throw) for r in base.regions)
    sim = hf.Simulation(dataclasses.replace(base, regions=regions, particles=n))
    for t in np.linspace(0.005, 0.03, 6):
        sim.advance_to(t)
        assert _inside_anywhere(sim.scene, sim.state.x) == 0, f"t = {sim.time:.3f} s"
