"""Position Based Fluids (Macklin & Müller 2013): the compiled passes against a NumPy brute
force, constraint convergence, a pool at rest, momentum, determinism, and random slider
changes that must never blow up (a refusal by ParamError is the only accepted failure).

Small particle counts throughout: the whole file runs in well under a minute once the
kernels are compiled.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import hybridfluid as hf
from conftest import binned_backend
from hybridfluid import ParamError
from hybridfluid.kernels import grad_w_spiky, w_poly6
from hybridfluid.params import PARAM_SPECS, FluidParams, spec_dicts
from hybridfluid.scenes import scene_from_dict
from hybridfluid.solver import PBF, SOLVERS, PBFLimits
from hybridfluid.solver.pbf import MAX_MOVE, full_neighbourhood_gradient2
from hybridfluid.solver.pbf import numba as numba_pbf
from hybridfluid.walls import wall_record

G = 9.81


def pool(particles: int = 2500, **params) -> hf.Scene:
    """A 0.3 m wide tank with water 0.15 m deep, at rest: the whole floor covered."""
    return scene_from_dict(
        {
            "name": "pool",
            "particles": particles,
            "domain": {"hi": [0.3, 0.3, 0.3]},
            "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.3, 0.15, 0.3]}],
            "params": {"solver": "pbf", "time_step": 1 / 240, **params},
        }
    )


def blob(velocity=(0.3, 0.0, -0.2), particles: int = 1500, **params) -> hf.Scene:
    """A free sphere of water in the middle of a large box, no gravity: no wall touched."""
    return scene_from_dict(
        {
            "name": "blob",
            "particles": particles,
            "domain": {"hi": [1.0, 1.0, 1.0]},
            "fluid": [
                {"shape": "sphere", "center": [0.5, 0.5, 0.5], "radius": 0.1, "velocity": velocity}
            ],
            "params": {"solver": "pbf", "gravity": [0, 0, 0], "time_step": 1 / 240, **params},
        }
    )


def speeds(sim: hf.Simulation) -> np.ndarray:
    return np.linalg.norm(sim.state.v.astype(np.float64), axis=1)


# --- declarations -------------------------------------------------------------------------


def test_solver_registry_and_param_declarations():
    assert set(SOLVERS) == {"wcsph", "pbf", "accurate", "flip"} and SOLVERS["pbf"] is PBF
    assert PARAM_SPECS["solver"].choices == ("wcsph", "pbf", "accurate", "flip")
    pbf_names = {
        "pbf_iterations",
        "pbf_relaxation",
        "scorr_k",
        "scorr_n",
        "scorr_dq",
        "xsph_c",
        "vorticity_epsilon",
    }
    assert {n for n, s in PARAM_SPECS.items() if s.solver == "pbf"} == pbf_names
    for name in pbf_names:
        assert PARAM_SPECS[name].live and PARAM_SPECS[name].group == "pbf"
    for name in ("eos", "gas_constant", "sound_speed", "clamp_pressure", "viscosity"):
        assert PARAM_SPECS[name].solver == "wcsph,accurate", name
        assert PARAM_SPECS[name].read_by("accurate") and not PARAM_SPECS[name].read_by("pbf")
    for name in ("boundary", "viscosity_model", "artificial_alpha"):
        assert PARAM_SPECS[name].solver == "accurate", name
    for name in ("rest_density", "gravity"):
        assert PARAM_SPECS[name].solver == "", name
        assert all(PARAM_SPECS[name].read_by(s) for s in SOLVERS)
    # the SPH solvers', not FLIP's (its step is flip_time_step, its CFL number flip_cfl)
    for name in ("smoothing_length", "cfl_number", "time_step"):
        assert PARAM_SPECS[name].solver == "wcsph,pbf,accurate", name
    flip_names = {n for n, s in PARAM_SPECS.items() if s.solver == "flip"}
    assert flip_names == {n for n in PARAM_SPECS if n.startswith("flip_")}
    assert all(PARAM_SPECS[n].group == "flip" for n in flip_names)
    assert [n for n in flip_names if not PARAM_SPECS[n].live] == ["flip_cell"]
    for spec in PARAM_SPECS.values():
        assert spec.solver == "" or set(spec.solver.split(",")) <= set(SOLVERS), spec.name
    assert {d["name"]: d["solver"] for d in spec_dicts()}["scorr_k"] == "pbf"


@pytest.mark.parametrize("name", ["dam_break", "double_dam_break", "drop"])
def test_live_scenes_use_pbf_at_a_sixtieth_of_a_second_per_frame(name):
    p = hf.Simulation(hf.load_scene(name, particles=500)).params
    assert p.solver == "pbf"
    assert p.time_step * p.substeps == pytest.approx(1 / 60)


def test_the_deck_keeps_wcsph():
    assert hf.load_scene("deck").params["solver"] == "wcsph"


# --- the compiled passes against a brute force ------------------------------------------------


def _params(h: float, m: float, **kw) -> FluidParams:
    derived = dict(sound_speed=10.0, pointer_radius=4 * h, max_speed=100.0)
    return FluidParams(smoothing_length=h, particle_mass=m, solver="pbf", **derived, **kw)


def test_lambda_and_delta_p_match_a_brute_force(rng):
    # random particles, denser than rest so that most constraints are active, away from
    # the walls (the walls' part is checked by the pool tests)
    n, h, spacing = 700, 0.05, 0.025
    x = rng.uniform(0.3, 0.55, (n, 3))
    params = _params(h, 0.02, scorr_k=0.3, scorr_n=3, scorr_dq=0.2, pbf_relaxation=0.1)
    lo, hi = np.zeros(3), np.full(3, 0.85)
    b, _ = binned_backend(x, np.zeros_like(x), h, lo, hi)
    c = PBF(b, params)._constants(params, lo, hi, spacing)
    pos = b.cur.pos.copy()  # sorted
    walls = wall_record(lo, hi, h, spacing)
    rho, inv_rho, lam, lam_sum = (np.zeros(n) for _ in range(4))
    numba_pbf.pbf_lambda(pos, b.start, b.cell, b.grid, c, walls, rho, inv_rho, lam, lam_sum, True)
    out = np.zeros_like(pos)
    numba_pbf.pbf_delta(pos, lam, b.start, b.cell, b.grid, c, walls, out, pos, pos, 1.0, False)

    m, rho0 = params.particle_mass, params.rest_density
    xs = pos.T
    r_vec = xs[:, None, :] - xs[None, :, :]  # x_i - x_j
    r = np.linalg.norm(r_vec, axis=-1)
    rho_ref = m * w_poly6(r, h).sum(axis=1)
    grad = m / rho0 * grad_w_spiky(r_vec, h)  # (i, j, 3): m/rho0 gradW_ij
    con = np.clip(rho_ref / rho0 - 1.0, 0.0, None)
    s0 = full_neighbourhood_gradient2(params, spacing)
    denom = (grad.sum(axis=1) ** 2).sum(-1) + (grad**2).sum(axis=(1, 2))
    lam_ref = -con / (denom + params.pbf_relaxation * s0)
    w_dq = w_poly6(params.scorr_dq * h, h)
    s_corr = (
        -params.scorr_k
        / (s0 * (1 + params.pbf_relaxation))
        * (w_poly6(r, h) / w_dq) ** params.scorr_n
    )
    coef = lam_ref[:, None] + lam_ref[None, :] + s_corr
    dp_ref = (coef[..., None] * grad).sum(axis=1)
    # no pass moves a particle more than MAX_MOVE h (a few of these crowded ones are capped)
    length = np.linalg.norm(dp_ref, axis=1, keepdims=True)
    dp_ref *= np.minimum(1.0, MAX_MOVE * h / length.clip(1e-300))
    assert 0 < (length > MAX_MOVE * h).sum() < 0.2 * n

    assert con.mean() > 0.05 and (con > 0).mean() > 0.5  # the constraint is really active
    np.testing.assert_allclose(rho, rho_ref, rtol=1e-10)
    np.testing.assert_allclose(lam, lam_ref, rtol=1e-8, atol=1e-9 * np.abs(lam_ref).max())
    np.testing.assert_allclose(out - pos, dp_ref.T, rtol=1e-7, atol=1e-9 * np.abs(dp_ref).max())


def test_vorticity_of_a_rigid_rotation_is_twice_its_rate():
    # v = Omega x (x - c) on a lattice: curl v = 2 Omega. The SPH estimate at h = 2 spacings
    # reads the spiky gradient's first moment over the lattice (0.947, see ARCHITECTURE.md),
    # measured 0.95 x 2 Omega in the interior; XSPH leaves a rigid rotation's interior alone
    # (v_j - v_i averages to 0 over a symmetric neighbourhood).
    h, spacing = 0.04, 0.02
    axis = np.arange(-6, 7) * spacing
    x = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3) + 0.5
    omega = np.array([0.3, -0.5, 2.0])
    v = np.cross(omega, x - 0.5)
    params = _params(h, 1000.0 * spacing**3)
    lo, hi = np.zeros(3), np.ones(3)
    b, _ = binned_backend(x, v, h, lo, hi)
    c = PBF(b, params)._constants(params, lo, hi, spacing)
    n = len(x)
    walls = wall_record(lo, hi, h, spacing)
    rho, inv_rho, lam, lam_sum, rho_out, w_mag = (np.zeros(n) for _ in range(6))
    pos = b.cur.pos
    numba_pbf.pbf_lambda(pos, b.start, b.cell, b.grid, c, walls, rho, inv_rho, lam, lam_sum, True)
    vel_out, w = np.zeros_like(pos), np.zeros_like(pos)
    numba_pbf.pbf_xsph(
        pos,
        b.cur.vel,
        inv_rho,
        b.start,
        b.cell,
        b.grid,
        c,
        0.05,
        walls,
        True,
        vel_out,
        rho_out,
        w,
        w_mag,
    )
    inner = np.linalg.norm(pos.T - 0.5, axis=1) < 6 * spacing - h
    assert inner.sum() > 100
    ratio = w[:, inner] / (2 * omega)[:, None]
    assert np.all(np.abs(ratio - 0.95) < 0.05)
    np.testing.assert_allclose(vel_out[:, inner], b.cur.vel[:, inner], atol=1e-9)
    np.testing.assert_allclose(w_mag[inner], np.linalg.norm(w[:, inner], axis=0))


# --- the solver's behaviour -------------------------------------------------------------------


def test_constraint_converges_with_iterations():
    # one step from the same compressed state (a pool squeezed to 90 % of its height, at
    # rest) with more and more projections: the remaining compression falls each time.
    base = hf.Simulation(pool(3000))
    x0 = base.state.x.copy()
    x0[:, 1] *= 0.9
    errors = {}
    for k in (1, 2, 4, 8):
        sim = hf.Simulation(pool(3000, pbf_iterations=k))
        sim.state.x[:] = x0
        sim.step(1)
        errors[k] = sim.density_error()[0]
    # Measured: 8.5 %, 7.9 %, 6.7 %, 5.1 % (11 % before the step). Jacobi carries a
    # correction about one h per pass, and this pool-wide compression is the slowest mode
    # there is; a local disturbance converges faster
    assert errors[1] > errors[2] > errors[4] > errors[8]
    assert errors[8] < 0.7 * errors[1]


def _nearest(sim: hf.Simulation) -> np.ndarray:
    """Each particle's nearest-neighbour distance, in initial spacings."""
    from scipy.spatial import cKDTree

    x = sim.state.x.astype(np.float64)
    d, _ = cKDTree(x).query(x, k=2)
    return d[:, 1] / sim.spacing


def test_settled_pool_stays_at_rest():
    sim = hf.Simulation(pool(2500))
    sim.step(1)
    nb0 = sim.neighbour_count()
    sim.run(1.5)  # the pool settles into its hydrostatic state
    nb1 = sim.neighbour_count()
    v_rms = []
    for _ in range(5):
        sim.run(0.1)
        v_rms.append(np.sqrt((speeds(sim) ** 2).mean()))
    # measured 9.5-13 mm/s (the defaults: 2 projections, relaxation 0.5); a relaxation of
    # 0.1 flips the floor layer against the next every step (70 mm/s), a clumping or
    # energy-pumping solver would grow
    assert max(v_rms) < 0.02
    # no clumping. The lattice relaxes into a disordered packing at the same density, which
    # has more pairs within h (measured 23.6 -> 27.6; a random fill has 33), then holds it;
    # no pair closes in: the nearest neighbour stays at >= 0.8 spacings (measured 0.80; with
    # scorr_k = 0, 0.36, the clumping s_corr is there against)
    nb = sim.neighbour_count()
    assert abs(nb / nb0 - 1) < 0.25 and abs(nb / nb1 - 1) < 0.03
    nearest = _nearest(sim)
    assert nearest.min() > 0.7 and np.percentile(nearest, 1) > 0.75
    mean_err, _ = sim.density_error()
    assert mean_err < 0.015  # measured 1.1 % (15 cm deep, 2 projections of 1/240 s steps)
    # the walls act as fluid: floor-side particles are not pulled into the floor
    x, rho = sim.state.x, sim.state.rho
    h = sim.params.smoothing_length
    floor = x[:, 1] < 0.5 * h
    assert floor.sum() > 50 and np.median(rho[floor]) == pytest.approx(1000.0, rel=0.03)
    assert x[:, 1].min() > 0.499 * sim.spacing  # the contact: half a spacing from the wall
    # the projections' pressure -rho0 sum lambda / dt^2 holds the weight: p at the floor
    # near rho0 g H (measured 0.9; the clamp at the surface and the relaxation soften it)
    H = 0.15
    inner = floor & (np.abs(x[:, 0] - 0.15) < 0.1) & (np.abs(x[:, 2] - 0.15) < 0.1)
    assert np.median(sim.state.p[inner]) == pytest.approx(1000.0 * G * H, rel=0.3)


def test_momentum_is_conserved_without_walls(rng):
    sim = hf.Simulation(blob(particles=2000, precision="f64"))
    sim.state.v[:] += rng.normal(0.0, 0.3, sim.state.v.shape)  # something to project
    p0 = sim.state.v.sum(axis=0).copy()
    sim.step(30)
    x = sim.state.x
    lo, hi = sim.domain
    assert np.all(x.min(0) - lo > sim.params.smoothing_length)  # no wall was touched
    assert np.all(hi - x.max(0) > sim.params.smoothing_length)
    np.testing.assert_allclose(sim.state.v.sum(axis=0), p0, atol=1e-9 * sim.n)
    assert speeds(sim).std() < 0.3  # XSPH and the projections did work on the noise


def test_the_same_scene_gives_identical_frames():
    a = hf.Simulation(hf.load_scene("dam_break", particles=2500))
    b = hf.Simulation(hf.load_scene("dam_break", particles=2500))
    for _ in range(3):
        a.step(10)
        b.step(10)
        np.testing.assert_array_equal(a.state.x, b.state.x)
        np.testing.assert_array_equal(a.state.v, b.state.v)
        np.testing.assert_array_equal(a.state.rho, b.state.rho)
    assert a.time == b.time > 0


def test_float32_and_float64_agree_early():
    # 10 steps (0.042 s) into the dam break the precisions differ by rounding only:
    # measured 1.3e-6 m and 2.4e-5 in density (4e-7 m at 0.017 s, WCSPH's 40 steps; later
    # the splashing flow and the clamped constraint amplify it: 1.5e-4 m at 0.17 s)
    a = hf.Simulation(hf.load_scene("dam_break", particles=2500, precision="f32"))
    b = hf.Simulation(hf.load_scene("dam_break", particles=2500, precision="f64"))
    a.step(10)
    b.advance_to(a.time)
    assert b.steps == 10
    assert np.abs(a.state.x - b.state.x).max() < 1e-5
    np.testing.assert_allclose(a.state.rho, b.state.rho, rtol=1e-4)


def test_limits_and_diagnostics():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=2000))
    sim.step(1)
    lim = sim.last_limits
    assert isinstance(lim, PBFLimits) and lim.dt == pytest.approx(1 / 240)
    assert set(lim.as_dict()) == {"cfl", "force"}
    sim.state.v[:] = [10.0, 0.0, 0.0]  # fast: the CFL cap takes over
    sim.step(1)
    h, cfl = sim.params.smoothing_length, sim.params.cfl_number
    assert sim.last_limits.dt == pytest.approx(cfl * h / 10.0, rel=1e-6)
    mean, worst = sim.density_error()
    assert 0 <= mean <= worst < 0.2


def test_run_lands_on_the_time_in_equal_steps():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=1500))
    sim.run(0.0123)  # 1/240 s steps: three of 0.0041 s, not two and a sliver
    assert sim.time == pytest.approx(0.0123, abs=1e-12) and sim.steps == 3
    assert sim.last_limits.dt == pytest.approx(1 / 240)


# --- random slider changes -----------------------------------------------------------------


def _live_names() -> list[str]:
    """Every live parameter the PBF solver reads: its own and the shared ones."""
    return sorted(n for n, s in PARAM_SPECS.items() if s.live and s.solver in ("", "pbf"))


def _draw(spec, rng: np.random.Generator):
    """A value over the declared range: log-uniform where the spec says log, else uniform."""
    if spec.kind == "choice":
        return str(rng.choice(spec.choices))
    if spec.kind == "bool":
        return bool(rng.integers(2))
    if spec.kind == "int":
        return int(rng.integers(int(spec.low), int(spec.high) + 1))
    if spec.log:
        value = math.exp(rng.uniform(math.log(spec.low), math.log(spec.high)))
    else:
        value = rng.uniform(spec.low, spec.high)
    if spec.kind == "vec3":
        return [float(rng.uniform(spec.low, spec.high)) for _ in range(3)]
    return float(value)


def _abuse(changes: int, seed: int) -> dict[str, int]:
    """``changes`` random slider changes, 3 substeps after each. A ParamError is a refusal;
    a blow-up, a NaN, a particle outside the box or a runaway speed fails the test."""
    rng = np.random.default_rng(seed)
    sim = hf.Simulation(hf.load_scene("dam_break", particles=1200))
    lo, hi = sim.domain
    diag = float(np.linalg.norm(hi - lo))
    names = _live_names()
    g_max = G
    counts = {"accepted": 0, "refused": 0}
    for _ in range(changes):
        name = str(rng.choice(names))
        value = _draw(PARAM_SPECS[name], rng)
        try:
            sim.set_params(**{name: value})
        except ParamError:
            counts["refused"] += 1
        else:
            counts["accepted"] += 1
        g_max = max(g_max, float(np.linalg.norm(sim.params.gravity)))
        sim.step(3)  # a BlowUpError here fails the test
        x, v = sim.state.x, sim.state.v
        assert (
            np.all(np.isfinite(x)) and np.all(np.isfinite(v)) and np.all(np.isfinite(sim.state.rho))
        )
        assert np.all(x >= lo) and np.all(x <= hi)
        # no explosion: nothing faster than 6 x the free fall across the box under the
        # strongest gravity set so far. Measured: up to 4.9 x, when rest_density dropped so
        # that the particles were 2.7 x too dense, with 42 projections a step (the fluid
        # expands as fast as its projections allow); 2.6 x otherwise, over 20 x 100 changes.
        # A blow-up grows until max_speed, which set_params keeps >= 10 x that speed.
        bound = 6.0 * math.sqrt(2.0 * g_max * diag)
        assert speeds(sim).max() < bound, (name, value, sim.params)
    return counts


def test_random_slider_changes_never_blow_up():
    counts = _abuse(100, seed=1)
    assert counts["accepted"] > 30


@pytest.mark.slow
def test_random_slider_changes_never_blow_up_long():
    counts = _abuse(1000, seed=2)
    assert counts["accepted"] > 300


def test_an_unworkable_combination_is_refused_with_a_reason():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=1500))
    before = sim.params
    with pytest.raises(ParamError, match="rest_density.*change rest_density and particle_mass"):
        sim.set_params(rest_density=20 * before.rest_density)
    with pytest.raises(ParamError, match="pbf_iterations = 1 .*Mach"):
        sim.set_params(pbf_iterations=1, time_step=1 / 60)
    with pytest.raises(ParamError, match="s_corr at one particle spacing"):
        sim.set_params(scorr_k=1.0, scorr_dq=0.5, scorr_n=2)
    with pytest.raises(ParamError, match="max_speed = 1 m/s is below"):
        sim.set_params(max_speed=1.0)
    assert sim.params is before
    sim.set_params(pbf_iterations=4, time_step=1 / 60)  # enough projections for the step


def test_a_pbf_step_does_not_touch_the_wcsph_params():
    # the viewer may still send a WCSPH-only value: accepted, stored, unused by PBF
    a = hf.Simulation(hf.load_scene("dam_break", particles=1500))
    b = hf.Simulation(hf.load_scene("dam_break", particles=1500))
    b.set_params(viscosity=50.0, sound_speed=1.0)
    a.step(5)
    b.step(5)
    np.testing.assert_array_equal(a.state.x, b.state.x)
