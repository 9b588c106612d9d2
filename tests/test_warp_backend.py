"""The Warp backend against the Numba backend, on Warp's CPU device (or CUDA where present).

What is compared, and how closely (float32 throughout; the two backends sum each
particle's neighbours in different orders, so they agree to rounding, not bit for bit):
- each stage alone on a jittered lattice with a compressed clump (walls, caps and s_corr
  all in play): same sorted slots exactly; rho, lambda to 1e-5 relative; accelerations,
  delta_p, velocities to 1e-5 of their largest value;
- a 1,000-particle dam break, both solvers: every particle's position after 10 substeps
  to 1e-6 m (WCSPH; 5e-6 m PBF), and later (WCSPH t = 0.23 s, ~250 substeps; PBF
  t = 0.375 s, 90 steps; single particles have diverged chaotically by then) the centre of
  mass to 1e-4 m (1e-3 m) and the mean and max density error to 2e-4 and 2e-3 (5e-4, 5e-3);
- pointer hits and pushes, blow-up detection and its count, the state copied back only
  when read, and results that do not depend on how the steps were batched (bit for bit).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

wp = pytest.importorskip("warp", reason="warp-lang is not installed: pip install warp-lang")

import hybridfluid as hf  # noqa: E402
from hybridfluid.backends import (  # noqa: E402
    BackendError,
    cuda_device_present,
    make_backend,
    resolve_backend,
)
from hybridfluid.backends.numba_backend import NumbaBackend  # noqa: E402
from hybridfluid.backends.warp_backend import WarpBackend  # noqa: E402
from hybridfluid.solver import PBF, WCSPH  # noqa: E402
from hybridfluid.state import ParticleState  # noqa: E402

F32 = np.float32


def dam(solver: str, n: int = 1000, **overrides) -> hf.Scene:
    return hf.load_scene("dam_break", particles=n, solver=solver, **overrides)


def pair(solver: str, n: int = 1000, **overrides) -> tuple[hf.Simulation, hf.Simulation]:
    scene = dam(solver, n, **overrides)
    return hf.Simulation(scene, backend="numba"), hf.Simulation(scene, backend="warp")


def by_id(values: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Sorted-slot values (N, ...) back in particle order."""
    out = np.empty_like(values)
    out[ids] = values
    return out


# --- the stages one by one --------------------------------------------------------------------


class Twins:
    """A Numba and a Warp backend on the same disordered state: the dam break's lattice
    jittered by 0.25 spacing, random velocities, and 24 particles crowded into a clump
    (density far above rest: large pressures, lambdas past the move cap)."""

    def __init__(self, solver: str, rng: np.random.Generator) -> None:
        sim = hf.Simulation(dam(solver), backend="numba")
        self.params = sim.params
        self.lo, self.hi = sim.domain
        self.spacing = sim.spacing
        self.h = sim.params.smoothing_length
        x = sim.state.x.astype(np.float64)
        x = x + rng.normal(0.0, 0.25 * self.spacing, x.shape)
        x[:24] = x[100] + rng.normal(0.0, 0.1 * self.spacing, (24, 3))
        x = np.clip(x, self.lo + 1e-3, self.hi - 1e-3)
        v = rng.normal(0.0, 0.5, x.shape)
        st = ParticleState.from_positions(x, dtype=F32, rest_density=self.params.rest_density)
        st.vel[:] = v.T
        self.n = st.n
        self.nb = NumbaBackend(self.n, F32)
        self.wb = WarpBackend(self.n, F32)
        self.st_n = st
        self.st_w = self.wb.adopt_state(st.copy())
        self.nb.begin(self.st_n)
        self.wb.begin(self.st_w)
        cls = {"wcsph": WCSPH, "pbf": PBF}[solver]
        self.sn = cls(self.nb, self.params).stages  # the method's kernels on each backend
        self.sw = cls(self.wb, self.params).stages

    def ids(self) -> tuple[np.ndarray, np.ndarray]:
        return self.nb.cur.ids, self.wb.cur.ids.numpy()

    def vec(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A sorted vec3 array of both, (N, 3) in particle order."""
        ids_n, ids_w = self.ids()
        a = getattr(self.nb.cur, name) if name in ("pos", "vel") else getattr(self.nb, name)
        b = getattr(self.wb.cur, name) if name in ("pos", "vel") else getattr(self.wb, name)
        return by_id(a.T.copy(), ids_n), by_id(b.numpy(), ids_w)

    def scalar(self, a: np.ndarray, b) -> tuple[np.ndarray, np.ndarray]:
        ids_n, ids_w = self.ids()
        return by_id(a.copy(), ids_n), by_id(b.numpy(), ids_w)


def close_rel(a: np.ndarray, b: np.ndarray, rel: float) -> None:
    """|a - b| <= rel |a| elementwise (plus rel x 1e-3 of the largest |a| for values that
    cancel to near zero)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert np.all(np.isfinite(b))
    tol = rel * (np.abs(a) + 1e-3 * np.abs(a).max())
    worst = float((np.abs(a - b) / tol).max())
    assert worst <= 1.0, f"differs by {worst:.3g} x the tolerance"


def close_to_max(a: np.ndarray, b: np.ndarray, rel: float) -> None:
    """|a - b| <= rel x the largest |a|."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert np.all(np.isfinite(b))
    err = float(np.abs(a - b).max())
    scale = float(np.abs(a).max())
    assert err <= rel * scale, f"max difference {err:.3g} vs {rel:g} x {scale:.3g}"


def close_lambda(a: np.ndarray, b: np.ndarray, floor: float) -> None:
    """|a - b| <= 1e-5 |a| + floor elementwise."""
    err = np.abs(a.astype(np.float64) - b) / (1e-5 * np.abs(a) + floor)
    assert err.max() <= 1.0, f"differs by {err.max():.3g} x the tolerance"


def test_wcsph_stages_match_numba(rng):
    t = Twins("wcsph", rng)
    p, lo, hi, h = t.params, t.lo, t.hi, t.h
    dens, force, walls, stiffness = WCSPH(t.nb)._constants(p, lo, hi)
    for b in (t.nb, t.wb):
        b.bin(h, lo, hi)
    ids_n, ids_w = t.ids()
    np.testing.assert_array_equal(ids_n, ids_w)  # the same sort, slot for slot
    for st in (t.sn, t.sw):
        st.density(dens)
    close_rel(*t.scalar(t.nb.rho, t.wb.rho), 1e-5)
    rho = t.scalar(t.nb.rho, t.wb.rho)[0]
    assert rho.max() > 3 * p.rest_density  # the clump: the test covers strong compression
    for st in (t.sn, t.sw):
        st.wall_density(lo, hi, h, p.rest_density, t.spacing)
    close_rel(*t.scalar(t.nb.rho, t.wb.rho), 1e-5)
    close_rel(*t.scalar(t.nb.inv_rho, t.wb.inv_rho), 1e-5)
    for eos, clamp in (("ideal", True), ("tait", False)):
        k = stiffness if eos == "tait" else p.gas_constant
        for b in (t.nb, t.wb):
            b.pressure(eos, p.rest_density, k, clamp)
        close_to_max(*t.scalar(t.nb.p, t.wb.p), 1e-5)
        close_to_max(*t.scalar(t.nb.p_rho2, t.wb.p_rho2), 1e-5)
    # viscosity alone (no pressure; the clump's pressure forces would dwarf it), then all
    for k in (0.0, stiffness):
        for b, st in ((t.nb, t.sn), (t.wb, t.sw)):
            b.pressure("ideal" if k == 0.0 else "tait", p.rest_density, k, False)
            st.forces(force)
        acc_n, acc_w = t.vec("acc")
        g = np.asarray(p.gravity)
        assert np.abs(acc_n - g).max() > 1.0  # m/s^2: there is something to compare
        close_to_max(acc_n - g, acc_w - g, 1e-5)
    for st in (t.sn, t.sw):
        st.wall_pressure(lo, hi, h, p.rest_density, t.spacing)
    close_to_max(*t.vec("acc"), 1e-5)
    a2n, a2w = t.nb.max_accel2(), t.wb.max_accel2()
    assert a2w == pytest.approx(a2n, rel=1e-5)
    dt = 1e-5
    (v2n, bad_n), (v2w, bad_w) = (st.integrate(dt, walls, p.max_speed) for st in (t.sn, t.sw))
    assert bad_w == bad_n > 0  # the clump's particles shoot off past max_speed: counted alike
    assert v2w == pytest.approx(v2n, rel=1e-5)
    close_to_max(*t.vec("vel"), 1e-5)
    xn, xw = t.vec("pos")
    assert np.abs(xn - xw).max() < 1e-6  # m
    # a second substep sorts from the first one's order: still the same slots
    for b in (t.nb, t.wb):
        b.bin(h, lo, hi)
    np.testing.assert_array_equal(*t.ids())
    for b in (t.nb, t.wb):
        b.finish()
    t.wb.download(t.st_w)
    assert np.abs(t.st_n.pos - t.st_w.pos).max() < 1e-6
    close_to_max(t.st_n.vel, t.st_w.vel, 1e-5)


def test_pbf_stages_match_numba(rng):
    t = Twins("pbf", rng)
    p, lo, hi, h, sp = t.params, t.lo, t.hi, t.h, t.spacing
    c = PBF(t.nb, p)._constants(p, lo, hi, sp)
    dt = p.time_step
    for st in (t.sn, t.sw):
        st.predict_bin(dt, c, h, lo, hi)
    np.testing.assert_array_equal(*t.ids())
    close_to_max(*t.vec("pos"), 1e-7)
    for st in (t.sn, t.sw):
        st.project(c, 1, dt, lo, hi, h, sp)
    close_rel(*t.scalar(t.nb.rho, t.wb.rho), 1e-5)
    lam_n, lam_w = t.scalar(t.sn.w.lam, t.sw.w.lam)
    assert (lam_n < 0).sum() > 50  # many compressed particles
    # lambda ~ -C_i / S with C_i = rho_i/rho0 - 1: where C_i is small its float32 rounding
    # (rho to 1e-7) dominates, so the tolerance is 1e-5 of lambda plus the lambda of a
    # 3e-7 constraint error (measured worst: a C of 5e-4 off by 1.2e-7)
    rho_n = t.scalar(t.nb.rho, t.wb.rho)[0]
    con = np.maximum(rho_n / p.rest_density - 1.0, 0.0)
    unit = np.median(np.abs(lam_n[con > 1e-3]) / con[con > 1e-3])  # lambda per unit C
    close_lambda(lam_n, lam_w, 3e-7 * unit)
    # the clump's corrections hit the max_move cap: the cap is part of what is compared
    xs_n, xs_w = t.scalar(t.sn.w.xs.T, t.sw.w.xs)
    x0_n = t.vec("pos")[0]
    moved = np.linalg.norm(xs_n - x0_n, axis=1)
    assert moved.max() > 0.45 * h
    assert np.abs(xs_n - xs_w).max() < 1e-6  # m
    close_to_max(*t.vec("vel"), 1e-5)  # v = (x* - x) / dt
    for st in (t.sn, t.sw):
        st.project(c, 3, dt, lo, hi, h, sp)
    close_lambda(*t.scalar(t.sn.w.lam_sum, t.sw.w.lam_sum), 3 * 3e-7 * unit)
    close_to_max(*t.vec("vel"), 1e-5)
    for eps in (0.0, 0.05):  # XSPH alone, then with vorticity confinement
        for st in (t.sn, t.sw):
            st.velocity(c, 0.02, eps, dt, lo, hi, h, sp)
        close_to_max(*t.vec("vel"), 1e-5)
        close_rel(*t.scalar(t.nb.rho, t.wb.rho), 1e-5)
        if eps:
            close_to_max(*t.scalar(t.sn.w.omega.T, t.sw.w.omega), 1e-4)
    for st in (t.sn, t.sw):
        st.pressure(p.rest_density, dt)
    close_to_max(*t.scalar(t.nb.p, t.wb.p), 1e-4)
    (v2n, bad_n), (v2w, bad_w) = (b.speed_check(p.max_speed) for b in (t.nb, t.wb))
    assert bad_n == bad_w == 0
    assert v2w == pytest.approx(v2n, rel=1e-5)


def test_blow_up_counts_match_numba(rng):
    t = Twins("wcsph", rng)
    t.st_n.vel[:, 5] = np.nan
    t.st_n.vel[:, 7] = [0.0, 2.0 * t.params.max_speed, 0.0]
    t.st_n.vel[0, 9] = np.inf
    t.st_w.vel[...] = t.st_n.vel
    t.wb.host_changed()
    t.nb.begin(t.st_n)
    t.wb.begin(t.st_w)
    for b in (t.nb, t.wb):
        b.bin(t.h, t.lo, t.hi)
    assert t.nb.speed_check(t.params.max_speed)[1] == 3
    assert t.wb.speed_check(t.params.max_speed)[1] == 3
    walls = WCSPH(t.nb)._constants(t.params, t.lo, t.hi)[2]
    t.nb.acc[...] = 0.0
    t.wb.acc.zero_()
    counts = [st.integrate(1e-5, walls, t.params.max_speed)[1] for st in (t.sn, t.sw)]
    assert counts == [3, 3]


# --- whole runs --------------------------------------------------------------------------------


DAM_CASES = [
    # measured (Warp CPU device vs Numba): after 10 substeps 9e-8 m, 1.4e-5 m/s (WCSPH),
    # 5e-7 m, 2e-5 m/s (PBF); later: centre of mass 5e-6 m, density errors equal to 1e-4
    # (WCSPH, t = 0.23 s), 6e-5 m and 1e-3 (PBF, t = 0.375 s)
    ("wcsph", 1e-6, 2e-4, 0.23, 1e-4, (2e-4, 2e-3)),
    ("pbf", 5e-6, 5e-4, 0.375, 1e-3, (5e-4, 5e-3)),
]


@pytest.mark.parametrize(("solver", "x_tol", "v_tol", "later", "com_tol", "err_tol"), DAM_CASES)
def test_dam_break_agrees_with_numba(solver, x_tol, v_tol, later, com_tol, err_tol):
    a, b = pair(solver)
    assert b.n == a.n > 900
    a.step(10)
    b.step(10)
    assert b.time == pytest.approx(a.time, rel=1e-6)  # WCSPH: dt follows the top acceleration
    assert np.abs(a.state.x - b.state.x).max() < x_tol
    assert np.abs(a.state.v - b.state.v).max() < v_tol
    assert np.abs(a.state.rho - b.state.rho).max() < 1e-4 * a.params.rest_density
    a.advance_to(later)  # (s) both land on it exactly
    b.advance_to(later)
    assert b.time == a.time == later
    com_a, com_b = a.state.x.mean(axis=0), b.state.x.mean(axis=0)
    assert np.abs(com_a - com_b).max() < com_tol
    assert np.abs(com_a - a._resolved.positions.mean(axis=0)).max() > 10 * com_tol  # it moved
    (mean_a, max_a), (mean_b, max_b) = a.density_error(), b.density_error()
    assert abs(mean_a - mean_b) < err_tol[0]
    assert abs(max_a - max_b) < err_tol[1]
    assert np.all(np.isfinite(b.state.x))


def test_batching_does_not_change_the_result():
    a = hf.Simulation(dam("pbf", 800), backend="warp")
    b = hf.Simulation(dam("pbf", 800), backend="warp")
    a.step(8)
    b.step(3)
    _ = b.state.x  # a read in between: copied back, then uploaded again
    b.step(5)
    np.testing.assert_array_equal(a.state.pos, b.state.pos)
    np.testing.assert_array_equal(a.state.vel, b.state.vel)
    ck = a.checkpoint()
    a.step(4)
    c = hf.Simulation(dam("pbf", 800), backend="warp")
    c.restore(ck)
    c.step(4)
    np.testing.assert_array_equal(a.state.pos, c.state.pos)
    np.testing.assert_array_equal(a.state.rho, c.state.rho)


# --- residency -----------------------------------------------------------------------------------


def test_state_is_copied_back_only_when_read():
    sim = hf.Simulation(dam("pbf", 800), backend="warp")
    t = sim._backend.transfers
    assert t == {"upload": 0, "download": 0}
    sim.step(3)
    assert t == {"upload": 1, "download": 0}  # the initial state, once
    sim.step(3)
    _ = sim.time, sim.steps, sim.n, sim.params, sim.domain
    assert t == {"upload": 1, "download": 0}  # nothing moves between steps
    x = sim.state.x.copy()
    assert t == {"upload": 1, "download": 1}
    _ = sim.state
    assert t == {"upload": 1, "download": 1}  # not again while the host is current
    sim.step(2)
    assert t == {"upload": 2, "download": 1}  # the handed-out state may have been written
    assert np.abs(sim.state.x - x).max() > 0
    assert t == {"upload": 2, "download": 2}
    sim.step(1)
    sim.density_error()
    sim.neighbour_count()
    sim.checkpoint()
    assert t == {"upload": 3, "download": 3}
    sim.step(1)
    assert t == {"upload": 3, "download": 3}  # read-only access uploads nothing
    frame = sim.read_state()  # what frames, the viewer and digests use
    assert t == {"upload": 3, "download": 4}
    sim.step(1)
    assert t == {"upload": 3, "download": 4}  # a frame costs one copy back, none up
    x_before = frame.x.copy()
    assert np.abs(sim.read_state().x - x_before).max() > 0  # refreshed after the step
    assert t == {"upload": 3, "download": 5}


def test_writes_through_the_state_reach_the_device():
    a, b = pair("wcsph", 800)
    for sim in (a, b):
        sim.step(4)
        st = sim.state
        st.v[:] = 0.0
        st.x[:, 1] += 0.01
        sim.step(3)
    assert np.abs(a.state.x - b.state.x).max() < 1e-6
    assert np.abs(a.state.v - b.state.v).max() < 2e-4


def test_f64_is_refused_with_the_way_out():
    with pytest.raises(BackendError, match="runs float32; use precision f32 or backend numba"):
        hf.Simulation(dam("pbf", 500), backend="warp", precision="f64")
    with pytest.raises(ValueError, match="float32"):
        make_backend("warp", 10, np.float64)


def test_without_warp_the_backend_says_how_to_install_it(monkeypatch):
    import hybridfluid.backends as backends

    monkeypatch.setattr(backends, "warp_installed", lambda: False)
    with pytest.raises(BackendError, match="pip install warp-lang"):
        make_backend("warp", 10, np.float32)
    assert resolve_backend("auto") == "numba"


def test_backend_names_resolve():
    assert resolve_backend("numba") == "numba"
    assert resolve_backend("warp") == "warp"
    assert resolve_backend("auto") == ("warp" if cuda_device_present() else "numba")
    with pytest.raises(ValueError, match="unknown backend 'cuda'"):
        resolve_backend("cuda")


def test_auto_takes_the_gpu_for_f32_and_numba_for_f64(monkeypatch):
    """No GPU here: the driver probe answers as on a GPU machine."""
    import hybridfluid.backends as backends

    backends.cuda_device_present.cache_clear()
    monkeypatch.setattr(backends, "cuda_device_present", lambda: True)
    assert resolve_backend("auto") == "warp"
    assert resolve_backend("auto", precision="f32") == "warp"
    assert resolve_backend("auto", precision="f64") == "numba"  # warp runs float32 only
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("taichi", 10, np.float32)


# --- pointer forcing and blow-ups ---------------------------------------------------------------


def test_pointer_push_on_the_device_matches_numba(rng):
    t = Twins("pbf", rng)
    t.wb.finish()  # begun, nothing stepped: the device state is current, the host too
    origin = np.array([0.15, 1.2, 0.2])
    direction = np.array([0.0, -1.0, 0.0])
    radius = 0.05
    before = dict(t.wb.transfers)
    host_vel = t.st_w.vel.copy()
    hit_w = t.wb.pointer_hit(t.st_w, origin, direction, radius)
    hit_n = t.nb.pointer_hit(t.st_n, origin, direction, radius)
    assert math.isfinite(hit_n) and hit_w == pytest.approx(hit_n, rel=1e-12)  # both float64
    vel = np.array([0.0, 0.0, 3.0])
    k_w = t.wb.pointer_push(t.st_w, origin, direction, radius, hit_w - radius, hit_w + 0.1, vel)
    k_n = t.nb.pointer_push(t.st_n, origin, direction, radius, hit_n - radius, hit_n + 0.1, vel)
    assert k_w == k_n > 5
    assert t.wb.transfers == before  # acted on the device copy: nothing copied
    assert t.wb.pointer_hit(t.st_w, origin, -direction, radius) == math.inf
    np.testing.assert_array_equal(t.st_w.vel, host_vel)  # the host copy: not yet refreshed
    t.wb.download(t.st_w)
    assert t.wb.transfers["download"] == before["download"] + 1
    np.testing.assert_array_equal(t.st_w.vel, t.st_n.vel)


@pytest.mark.parametrize("read_first", [False, True])
def test_simulation_push_agrees_with_numba(read_first):
    a, b = pair("pbf", 1000)
    origin, direction, vel = [0.15, 1.2, 0.2], [0.0, -1.0, 0.0], [0.0, 0.0, 3.0]
    for sim in (a, b):
        sim.step(2)
        if read_first:  # the host copy is the master: the push acts there
            _ = sim.state
        assert sim.push(origin, direction, vel, 0.05) is True
    assert b.pointer_hit(origin, direction, 0.05) == pytest.approx(
        a.pointer_hit(origin, direction, 0.05), abs=1e-6
    )
    a.step(1)
    b.step(1)
    pushed_a = a.state.v[:, 2] > 1.0
    pushed_b = b.state.v[:, 2] > 1.0
    assert pushed_a.sum() > 5
    np.testing.assert_array_equal(pushed_a, pushed_b)
    assert np.abs(a.state.v - b.state.v).max() < 1e-3


def test_blow_up_is_detected_and_leaves_the_last_good_state():
    # WCSPH pinned: a fixed step past its acoustic limit blows up (PBF is stable there)
    sim = hf.Simulation(dam("wcsph", 1500, time_stepping="fixed", time_step=0.004), backend="warp")
    last = None
    with pytest.raises(hf.BlowUpError) as err:
        for _ in range(200):
            last = sim.checkpoint()
            sim.step(5)
    assert "blew up at step" in str(err.value) and "time step too large" in str(err.value)
    assert last is not None and sim.time == last["time"] < err.value.time
    np.testing.assert_array_equal(sim.state.pos, last["pos"])
    np.testing.assert_array_equal(sim.state.vel, last["vel"])
    assert np.all(np.isfinite(sim.state.x))


@pytest.mark.gpu
@pytest.mark.skipif(not cuda_device_present(), reason="needs a CUDA GPU")
def test_on_cuda_the_same_checks_pass(monkeypatch, rng):
    """The checks above, on the CUDA device (they run on the default device, the CPU one
    where there is no GPU): ``pytest -m gpu tests/test_warp_backend.py``."""
    monkeypatch.setenv("HYBRIDFLUID_WARP_DEVICE", "cuda")
    assert WarpBackend(10, F32).device.is_cuda
    test_wcsph_stages_match_numba(rng)
    test_pbf_stages_match_numba(rng)
    test_blow_up_counts_match_numba(rng)
    test_pointer_push_on_the_device_matches_numba(rng)
    for case in DAM_CASES:
        test_dam_break_agrees_with_numba(*case)
    test_batching_does_not_change_the_result()
    test_state_is_copied_back_only_when_read()
    test_writes_through_the_state_reach_the_device()
    test_blow_up_is_detected_and_leaves_the_last_good_state()


def test_kernels_compile_for_the_h100(tmp_path):
    """The CUDA code of every kernel, compiled ahead of time for sm_90 by Warp's NVRTC (no
    GPU needed): a kernel that only the CPU device compiles is caught here, on any CI."""
    from hybridfluid.backends import warp_kernels
    from hybridfluid.solver.pbf import warp as warp_pbf
    from hybridfluid.solver.wcsph import warp as warp_wcsph

    try:
        from warp._src.context import runtime  # Warp's own record of what NVRTC targets

        archs = set(runtime.nvrtc_supported_archs or ())
    except (ImportError, AttributeError):
        archs = set()
    if 90 not in archs:
        pytest.skip("this Warp build cannot compile CUDA code without a driver (no NVRTC)")
    for module in (warp_kernels, warp_wcsph, warp_pbf):
        paths = wp.compile_aot_module(module, arch=90, module_dir=tmp_path)
        assert paths and all(p.exists() and p.stat().st_size > 10_000 for p in paths)
