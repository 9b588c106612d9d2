"""The accurate solver on the Warp backend (``solver/accurate/warp.py``) against the Numba
backend, on Warp's CPU device (CUDA where one is present and ``-m gpu`` asks for it).

What is compared, and how closely (float32 on the Warp side; the two sum each particle's
neighbours in different orders and Numba may compute in float64 on the float32 state, so
they agree to float32 rounding, not bit for bit):
- each stage alone, both fed the same disordered state (a lattice with boundary particles,
  periodic in z, a box and two spheres, one cut by the floor; jittered, random velocities,
  a compressed clump, particles put inside the obstacles and past the faces): the same
  sorted slots for fluid and boundary particles exactly; density to TOL_DENSITY relative;
  the boundary particles' pressure and velocity under both equations of state, clamped
  and not, and the forces of each viscosity model (alone, then with pressure) to TOL_STAGE
  of their largest value; one integration: velocities to TOL_STAGE, positions to 1e-6 m
  (periodic axes by their minimum image), the top speed, and the blow-up and guard counts
  exactly;
- runs: validate_obstacle at 800 particles, every particle after 10 substeps (positions,
  velocities, density, pressure) and at t = 0.1 s (303 substeps, the flow past the sphere:
  positions to 1e-4 m, the guard count to 1), later (t = 0.15 s, 460 substeps, single
  particles diverged by rounding grown in the flow) the centre of mass, the density errors
  and the guard count to 5 %, no particle in an obstacle; the periodic scene of the stage
  tests (20 substeps, then 10 after a live change of h: a new grid, the boundary particles
  sorted again) and a box with the deck's wall force (boundary = 'walls': no boundary
  particles, the wall penalty; 20 substeps) from their lattices; a blow-up (a particle past
  max_speed) detected, the last good state kept;
- the kernels' CUDA code compiled ahead of time for sm_90 (no GPU needed);
- ``--backend auto`` gives the accurate solver warp where a GPU is present (f64: numba).
"""

from __future__ import annotations

import numpy as np
import pytest

wp = pytest.importorskip("warp", reason="warp-lang is not installed: pip install warp-lang")

import hybridfluid as hf  # noqa: E402
from hybridfluid.backends import cuda_device_present, resolve_backend  # noqa: E402
from hybridfluid.backends.numba_backend import NumbaBackend  # noqa: E402
from hybridfluid.backends.warp_backend import WarpBackend  # noqa: E402
from hybridfluid.scenes import scene_from_dict  # noqa: E402
from hybridfluid.solver.accurate import Accurate  # noqa: E402
from hybridfluid.solver.accurate.consts import (  # noqa: E402
    REACH,
    VISC_ARTIFICIAL,
    VISC_LAMINAR,
    VISC_LAPLACIAN,
    Integration,
)
from hybridfluid.state import ParticleState  # noqa: E402
from test_warp_backend import by_id, close_rel, close_to_max  # noqa: E402

F32 = np.float32

TOL_DENSITY = 1e-5
"""Relative, per particle: ~110 float32 terms a sum (measured worst 6.8e-7)."""
TOL_STAGE = 2e-5
"""Of the largest value, near the clump and away from it apart: pressures, the boundary
particles' values, accelerations, velocities (measured worst 4.6e-6, a boundary particle's
velocity, whose weights near the edge of the support lose digits in 1 - q; 2.3e-6 the
others)."""

BOX = {"shape": "box", "lo": [0.13, 0.0, 0.015], "hi": [0.16, 0.03, 0.045]}
SPHERE = {"shape": "sphere", "center": [0.05, 0.04, 0.03], "radius": 0.012}
FLOOR_SPHERE = {"shape": "sphere", "center": [0.18, 0.004, 0.03], "radius": 0.012}
"""Cut by the floor: its guard's way out along the floor is part of what is compared."""


def periodic_scene() -> hf.Scene:
    """A column in a tank periodic in z (0.06 m deep: 2.9 h at 1,500 particles), boundary
    particles at the other walls, a box on the floor and two spheres."""
    return scene_from_dict(
        {
            "name": "periodic_obstacles",
            "particles": 1500,
            "domain": {"hi": [0.2, 0.1, 0.06], "periodic": ["z"]},
            "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.1, 0.08, 0.06]}],
            "obstacle": [BOX, SPHERE, FLOOR_SPHERE],
            "params": {"solver": "accurate"},
        }
    )


def min_image(d: np.ndarray, sim: hf.Simulation) -> np.ndarray:
    """Differences of positions (N, 3), the periodic axes' by their minimum image (a
    particle wrapped onto a face may sit on the opposite one on the other backend)."""
    lo, hi = sim.domain
    length = hi - lo
    return np.where(sim.scene.periodic, d - length * np.round(d / length), d)


DT = 1e-4
"""s: the stage tests' integration step."""

INSIDE = [
    (0.132, 0.01, 0.03),  # the box, near its low-x face
    (0.148, 0.015, 0.03),  # the box, out through its high-x face
    (0.159, 0.029, 0.044),  # the box, near its top corner
    (0.05, 0.04, 0.034),  # the sphere
    (0.055, 0.037, 0.03),
    (0.182, 0.0005, 0.03),  # the floor's sphere: the radial way out is through the floor
]
"""Points inside the obstacles, none equidistant from two faces (a tie would go either way
at float32 rounding)."""


def close_apart(a: np.ndarray, b: np.ndarray, near: np.ndarray, rel: float) -> None:
    """:func:`close_to_max` near the clump and away from it, each to its own largest value
    (the clump's pressures are 1e5 times the others')."""
    assert near.any() and (~near).any()
    close_to_max(a[near], b[near], rel)
    close_to_max(a[~near], b[~near], rel)


class Twins:
    """The accurate solver on a Numba and a Warp backend, on the same disordered state of
    :func:`periodic_scene`: the lattice jittered by 0.25 spacing, random velocities
    (0.5 m/s), 24 particles crowded into a clump (density far above rest), particles at rest
    inside the obstacles (:data:`INSIDE`), 4 just short of the periodic faces moving across
    them and 2 moving 1.5 box lengths along the periodic axis in a step."""

    def __init__(self, rng: np.random.Generator) -> None:
        sim = self.sim = hf.Simulation(periodic_scene(), backend="numba")
        p = self.params = sim.params
        self.lo, self.hi = sim.domain
        self.obstacles = sim.scene.obstacles
        self.h = p.smoothing_length
        s = sim.spacing
        x = sim.state.x.astype(np.float64)
        x = x + rng.normal(0.0, 0.25 * s, x.shape)
        self.clump = x[100].copy()
        x[:24] = self.clump + rng.normal(0.0, 0.1 * s, (24, 3))
        x = np.clip(x, self.lo + 1e-3, self.hi - 1e-3)
        v = rng.normal(0.0, 0.5, x.shape)
        self.inside = np.arange(200, 200 + len(INSIDE))
        x[self.inside] = INSIDE
        v[self.inside] = 0.0
        away = np.flatnonzero(np.linalg.norm(x - self.clump, axis=1) > 4.0 * self.h)
        self.faces = away[away >= 300][:6]
        lo_z, hi_z = self.lo[2], self.hi[2]
        x[self.faces, 2] = [lo_z + 1e-4, lo_z + 2e-4, hi_z - 1e-4, hi_z - 2e-4, 0.01, 0.05]
        # 1e-3 m across a face in a 1e-4 s step (dt a is ~1 m/s here); the last two 1.5 box
        # lengths in one step (the wrap's fallback)
        jump = 1.5 * (hi_z - lo_z) / DT
        v[self.faces, 2] = [-10.0, -10.0, 10.0, 10.0, -jump, jump]
        st = ParticleState.from_positions(x, dtype=F32, rest_density=p.rest_density)
        st.vel[:] = v.T
        self.n = st.n
        self.nb = NumbaBackend(self.n, F32)
        self.wb = WarpBackend(self.n, F32)
        self.st_n = st
        self.st_w = self.wb.adopt_state(st.copy())
        self.nb.begin(self.st_n)
        self.wb.begin(self.st_w)
        self.solver = Accurate(self.nb, p, sim._geometry)
        self.sn = self.solver.stages  # the method's kernels on each backend
        self.sw = Accurate(self.wb, p, sim._geometry).stages
        self.dom = self.solver._domain_of(self.lo, self.hi)
        self.c = self.solver._constants(p)
        self.bin()

    def near_clump(self, x: np.ndarray) -> np.ndarray:
        """Which of the points (M, 3) lie within 2 h of the clump."""
        return np.linalg.norm(x - self.clump, axis=1) < 2.0 * self.h

    def bin(self) -> None:
        g_lo, g_hi = self.solver._grid_box(self.lo, self.hi, self.h)
        for b in (self.nb, self.wb):
            b.bin(self.h / REACH, g_lo, g_hi)

    def ids(self) -> tuple[np.ndarray, np.ndarray]:
        return self.nb.cur.ids, self.wb.cur.ids.numpy()

    def vec(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A sorted vec3 array of both, (N, 3) in particle order."""
        ids_n, ids_w = self.ids()
        a = getattr(self.nb.cur, name) if name in ("pos", "vel") else getattr(self.nb, name)
        b = getattr(self.wb.cur, name) if name in ("pos", "vel") else getattr(self.wb, name)
        return by_id(a.T.copy(), ids_n), by_id(b.numpy(), ids_w)

    def scalar(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A sorted scalar array of the backends, in particle order."""
        ids_n, ids_w = self.ids()
        a, b = getattr(self.nb, name), getattr(self.wb, name)
        return by_id(a.copy(), ids_n), by_id(b.numpy(), ids_w)

    def boundary(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """An array of the boundary particles of both, in their (shared) sorted order;
        (M, 3) for vectors."""
        a = getattr(self.sn._bnd, name)
        return (a.T if a.ndim == 2 else a), getattr(self.sw._bnd, name).numpy()

    def both(self, stage: str, *args):
        """The stage on each backend: the two results."""
        return [getattr(st, stage)(*args) for st in (self.sn, self.sw)]

    def pressure(self, eos: str, stiffness: float, clamp: bool) -> None:
        for b in (self.nb, self.wb):
            b.pressure(eos, self.c.rho0, stiffness, clamp)


def test_density_and_the_boundary_particles_match_numba(rng):
    t = Twins(rng)
    p, c, dom = t.params, t.c, t.dom
    np.testing.assert_array_equal(*t.ids())  # the same sort, slot for slot
    t.both("density", dom, c)
    # the boundary particles sorted into the same slots of the same cells
    pos_n, pos_w = t.boundary("pos")
    assert pos_n.shape[0] > t.n  # walls, the box and the spheres: more than the fluid
    np.testing.assert_array_equal(pos_n, pos_w)
    np.testing.assert_array_equal(t.sn._bnd.start, t.sw._bnd.start.numpy())
    rho_n, rho_w = t.scalar("rho")
    close_rel(rho_n, rho_w, TOL_DENSITY)
    close_rel(*t.scalar("inv_rho"), TOL_DENSITY)
    rho0 = p.rest_density
    assert rho_n.max() > 3 * rho0  # the clump: strong compression covered
    # the periodic axis is in play: the particles at its faces see those across them (they
    # would read ~0.6 rho0 without)
    x = t.vec("pos")[1]
    assert np.median(rho_w[x[:, 2] < 0.1 * t.h]) > 0.95 * rho0
    tait = rho0 * p.sound_speed**2 / 7.0
    near = t.near_clump(t.vec("pos")[0])
    near_b = t.near_clump(pos_n)
    for eos, stiffness, clamp in (
        ("tait", tait, True),
        ("tait", tait, False),
        ("ideal", p.gas_constant, False),
    ):
        t.pressure(eos, stiffness, clamp)
        p_n, p_w = t.scalar("p")
        assert (p_n < 0).any() != clamp
        close_apart(p_n, p_w, near, TOL_STAGE)
        cb = c._replace(eos_tait=eos == "tait", stiffness=float(stiffness), clamp=clamp)
        t.both("boundary", dom, cb)
        bp_n, bp_w = t.boundary("p")
        assert (bp_n != 0).sum() > 500  # extrapolated from the fluid
        close_apart(bp_n, bp_w, near_b, TOL_STAGE)
        close_apart(*t.boundary("p_rho2"), near_b, TOL_STAGE)
        bv_n, bv_w = t.boundary("vel")
        assert np.abs(bv_n).max() > 0.1  # m/s: mirrored from the fluid
        close_apart(bv_n, bv_w, near_b, TOL_STAGE)
    # no fluid near: p = 0, v = 0 on both
    far = (bp_n == 0.0) & np.all(bv_n == 0.0, axis=1)
    assert far.sum() > 100
    assert np.all(bp_w[far] == 0.0) and np.all(bv_w[far] == 0.0)


@pytest.mark.parametrize("model", [VISC_ARTIFICIAL, VISC_LAMINAR, VISC_LAPLACIAN])
def test_forces_of_each_viscosity_model_match_numba(rng, model):
    t = Twins(rng)
    p, dom = t.params, t.dom
    c = t.c._replace(model=model, mu=0.05, alpha_c=0.1 * p.sound_speed)
    t.both("density", dom, c)
    # viscosity alone (no pressure, no gravity: the clump's pressure would dwarf it)
    c0 = c._replace(grav=np.zeros(3))
    t.pressure("ideal", 0.0, False)
    t.both("boundary", dom, c0)
    t.both("forces", dom, c0)
    near = t.near_clump(t.vec("pos")[0])
    acc_n, acc_w = t.vec("acc")
    assert np.abs(acc_n[~near]).max() > 1.0  # m/s^2: there is something to compare
    close_apart(acc_n, acc_w, near, TOL_STAGE)
    # then with pressure and gravity
    t.pressure("tait", c.stiffness, False)
    t.both("boundary", dom, c)
    t.both("forces", dom, c)
    acc_n, acc_w = t.vec("acc")
    g = np.asarray(p.gravity)
    close_apart(acc_n - g, acc_w - g, near, TOL_STAGE)
    assert t.wb.max_accel2() == pytest.approx(t.nb.max_accel2(), rel=TOL_STAGE)


def test_integration_matches_numba_with_its_guards_and_counts(rng):
    t = Twins(rng)
    dom, c, p = t.dom, t.c, t.params
    t.both("density", dom, c)
    t.pressure("tait", c.stiffness, c.clamp)
    t.both("boundary", dom, c)
    t.both("forces", dom, c)
    reach = 0.25 * t.h
    w = Integration(reach=reach, k_wall=0.0, damp=0.0, margin=1e-4 * reach, limit2=p.max_speed**2)
    (v2n, bad_n, put_n), (v2w, bad_w, put_w) = t.both("integrate", DT, dom, w)
    assert bad_w == bad_n > 0  # the clump's particles shoot off past max_speed: counted alike
    assert put_w == put_n >= len(INSIDE)  # the guards and the clamp: the same particles
    assert v2w == pytest.approx(v2n, rel=TOL_STAGE)
    close_apart(*t.vec("vel"), t.near_clump(t.vec("pos")[0]), TOL_STAGE)
    xn, xw = t.vec("pos")
    assert np.abs(min_image(xn - xw, t.sim)).max() < 1e-6  # m
    assert np.all(xw >= t.lo) and np.all(xw <= t.hi) and np.all(xw[:, 2] < t.hi[2])
    for ob in t.obstacles:  # what was inside is out, on its surface
        assert ob.signed_distance(xw).min() > -1e-6
    crossed = xw[t.faces, 2]
    np.testing.assert_array_equal(crossed[:4] > t.hi[2] - 0.01, [True, True, False, False])
    assert crossed[4:] == pytest.approx([0.04, 0.02], abs=1e-3)  # 1.5 L on: L/2 across
    # a second substep sorts from the first one's order: still the same slots
    t.bin()
    np.testing.assert_array_equal(*t.ids())


def test_blow_up_counts_match_numba(rng):
    t = Twins(rng)
    k = t.faces[:3]  # away from the clump
    t.st_n.vel[...] = 0.0
    t.st_n.vel[:, k[0]] = np.nan
    t.st_n.vel[:, k[1]] = [0.0, 0.0, 2.0 * t.params.max_speed]  # along the periodic axis
    t.st_n.vel[2, k[2]] = np.inf  # wraps to NaN (a wall would clamp it and stop it)
    t.st_w.vel[...] = t.st_n.vel
    t.wb.host_changed()
    for b, st in ((t.nb, t.st_n), (t.wb, t.st_w)):
        b.begin(st)
    t.bin()
    t.nb.acc[...] = 0.0
    t.wb.acc.zero_()
    w = Integration(reach=0.0, k_wall=0.0, damp=0.0, margin=1e-9, limit2=t.params.max_speed**2)
    counts = [res[1] for res in t.both("integrate", 1e-6, t.dom, w)]
    assert counts == [3, 3]


# --- whole runs --------------------------------------------------------------------------------


def pressure_tol(sim: hf.Simulation) -> float:
    """Pa: the density's tolerance through the equation of state's slope, c0^2."""
    return sim.params.sound_speed**2 * TOL_DENSITY * sim.params.rest_density


def test_the_obstacle_case_agrees_with_numba():
    # measured (Warp CPU device vs Numba): after 10 substeps 1.5e-8 m, 3.9e-6 m/s, 6e-4
    # kg/m^3, 0.15 Pa; at t = 0.1 s (303 substeps) 1.2e-5 m, both 37 particle-steps
    # guarded; at 0.15 s the centre of mass 1.8e-6 m, density errors 6e-8 (mean) and 2e-4
    # (max) apart, guarded 115 and 112
    scene = hf.load_scene("validate_obstacle", particles=800)
    a, b = hf.Simulation(scene, backend="numba"), hf.Simulation(scene, backend="warp")
    assert b.n == a.n > 700
    for sim in (a, b):
        sim.step(10)
    assert b.time == pytest.approx(a.time, rel=1e-6)  # dt follows the top acceleration
    assert np.abs(a.state.x - b.state.x).max() < 1e-6  # m
    assert np.abs(a.state.v - b.state.v).max() < 1e-4  # m/s
    assert np.abs(a.state.rho - b.state.rho).max() < TOL_DENSITY * a.params.rest_density
    assert np.abs(a.state.p - b.state.p).max() < pressure_tol(a)
    for sim in (a, b):
        sim.advance_to(0.1)  # s: the flow has met the sphere
    assert np.abs(a.state.x - b.state.x).max() < 1e-4
    assert a.guarded > 10 and abs(a.guarded - b.guarded) <= 1
    for sim in (a, b):
        sim.advance_to(0.15)  # s: and the box; single particles have diverged
    assert b.time == a.time == 0.15
    com_a, com_b = a.state.x.mean(axis=0), b.state.x.mean(axis=0)
    assert np.abs(com_a - com_b).max() < 2e-5
    (mean_a, max_a), (mean_b, max_b) = a.density_error(), b.density_error()
    assert abs(mean_a - mean_b) < 1e-4 and abs(max_a - max_b) < 2e-3
    assert abs(a.guarded - b.guarded) <= 0.05 * a.guarded
    for ob in scene.obstacles:
        assert ob.signed_distance(b.state.x).min() >= 0.0  # no leak on Warp either


def test_the_periodic_scene_runs_as_on_numba():
    # measured: 2.2e-8 m, 5e-6 m/s, 8e-4 kg/m^3 after 20 substeps; 10 more after a live
    # change of h (a new grid: the boundary particles sorted again): 6.7e-8 m, 4.6e-6 m/s,
    # 1.5e-3 kg/m^3
    a, b = (hf.Simulation(periodic_scene(), backend=name) for name in ("numba", "warp"))
    h = a.params.smoothing_length
    cells = []
    for h_scale, steps in ((1.0, 20), (1.1, 10)):
        for sim in (a, b):
            sim.set_params(smoothing_length=h_scale * h)
            sim.step(steps)
        cells.append(b._solver.stages._bnd.start.shape[0])
        assert b.time == pytest.approx(a.time, rel=1e-6)
        assert np.abs(min_image(a.state.x - b.state.x, a)).max() < 1e-6
        assert np.abs(a.state.v - b.state.v).max() < 1e-4
        assert np.abs(a.state.rho - b.state.rho).max() < TOL_DENSITY * a.params.rest_density
        assert np.abs(a.state.p - b.state.p).max() < pressure_tol(a)
        assert b.guarded == a.guarded
    assert cells[1] < cells[0]  # the coarser grid


def test_the_deck_walls_run_as_on_numba():
    # boundary = "walls": no boundary particles, the wall penalty in the integration
    # (measured: 1.5e-8 m, 3.1e-6 m/s, 8.5e-4 kg/m^3 after 20 substeps)
    scene = scene_from_dict(
        {
            "name": "walls",
            "particles": 800,
            "domain": {"hi": [0.1, 0.1, 0.05]},
            "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.04, 0.08, 0.05]}],
            "params": {"solver": "accurate", "boundary": "walls", "viscosity_model": "laminar"},
        }
    )
    a, b = (hf.Simulation(scene, backend=name) for name in ("numba", "warp"))
    assert a._geometry.boundary.shape[0] == 0
    for sim in (a, b):
        sim.step(20)
    assert b.time == pytest.approx(a.time, rel=1e-6)
    assert np.abs(a.state.x - b.state.x).max() < 1e-6
    assert np.abs(a.state.v - b.state.v).max() < 1e-4
    assert np.abs(a.state.rho - b.state.rho).max() < TOL_DENSITY * a.params.rest_density
    assert b.guarded == a.guarded


def test_blow_up_is_detected_and_leaves_the_last_good_state():
    # the clamp and the guards keep even a fixed step 28 times the acoustic limit bounded
    # (validate_obstacle at 0.01 s: no blow-up in 1 s, measured; its max_speed may not go
    # below 23 m/s), so a particle is thrown past max_speed along the periodic axis
    sim = hf.Simulation(periodic_scene(), backend="warp")
    sim.step(3)
    sim.state.v[500] = [0.0, 0.0, 1.5 * sim.params.max_speed]
    before = sim.checkpoint()
    with pytest.raises(hf.BlowUpError) as err:
        sim.step(2)
    assert "blew up at step 4" in str(err.value)
    assert sim.time == before["time"] < err.value.time
    np.testing.assert_array_equal(sim.state.pos, before["pos"])
    np.testing.assert_array_equal(sim.state.vel, before["vel"])


def test_auto_gives_the_accurate_solver_the_gpu(monkeypatch):
    """No GPU here: the driver probe answers as on a GPU machine."""
    import hybridfluid.backends as backends

    backends.cuda_device_present.cache_clear()
    monkeypatch.setattr(backends, "cuda_device_present", lambda: True)
    assert resolve_backend("auto", solver="accurate") == "warp"
    assert resolve_backend("auto", precision="f32", solver="accurate") == "warp"
    assert resolve_backend("auto", precision="f64", solver="accurate") == "numba"


def test_kernels_compile_for_the_h100(tmp_path):
    """The CUDA code of the accurate solver's kernels, compiled ahead of time for sm_90 by
    Warp's NVRTC (no GPU needed)."""
    from hybridfluid.solver.accurate import warp as warp_accurate

    try:
        from warp._src.context import runtime

        archs = set(runtime.nvrtc_supported_archs or ())
    except (ImportError, AttributeError):
        archs = set()
    if 90 not in archs:
        pytest.skip("this Warp build cannot compile CUDA code without a driver (no NVRTC)")
    paths = wp.compile_aot_module(warp_accurate, arch=90, module_dir=tmp_path)
    assert paths and all(p.exists() and p.stat().st_size > 10_000 for p in paths)


@pytest.mark.gpu
@pytest.mark.skipif(not cuda_device_present(), reason="needs a CUDA GPU")
def test_on_cuda_the_same_checks_pass(monkeypatch, rng):
    """The checks above on the CUDA device: ``pytest -m gpu tests/test_accurate_warp.py``."""
    monkeypatch.setenv("HYBRIDFLUID_WARP_DEVICE", "cuda")
    assert WarpBackend(10, F32).device.is_cuda
    test_density_and_the_boundary_particles_match_numba(rng)
    for model in (VISC_ARTIFICIAL, VISC_LAMINAR, VISC_LAPLACIAN):
        test_forces_of_each_viscosity_model_match_numba(rng, model)
    test_integration_matches_numba_with_its_guards_and_counts(rng)
    test_blow_up_counts_match_numba(rng)
    test_the_obstacle_case_agrees_with_numba()
    test_the_periodic_scene_runs_as_on_numba()
    test_the_deck_walls_run_as_on_numba()
    test_blow_up_is_detected_and_leaves_the_last_good_state()
