"""FLIP/APIC on the Warp backend (``solver/flip/warp.py``) against the Numba backend, on
Warp's CPU device (CUDA where one is present and ``-m gpu`` asks for it).

What is compared, and how closely (the Warp side is float32 throughout, the Numba side
float64 on the float32 state; the pressure solves differ, Jacobi-CG there and multigrid-CG
here, each stopped at the same tolerance):
- each stage alone, both fed the same sorted particles (a jittered dam break with random
  velocities and affine matrices, all float32-exact): the same sort slot for slot; P2G's
  face masses and velocities to 1e-5 of their largest value (a float32 sum of ~200 terms
  a node: ~1e-6); cells exactly, the level set to 1e-5; the projection's divergence left
  on the fluid cells, measured in float64 on Warp's float32 faces, under flip_tolerance
  plus the faces' float32 rounding (|u| / h x 6 ulp: 3e-5 1/s here); extrapolation, G2P,
  RK2 and the push-out on the same (float32) input to 1e-5 of the largest value (1e-6 m
  for positions); the volume correction's density to 1e-5, its moves to 5 % of the largest
  (the two solves stop at 1e-3 in different places);
- whole runs: a 2,000-particle dam break to t = 0.5 s (30 substeps): every particle's
  position to 5e-5 m after 10 substeps and 2e-4 m at the end (measured 5.7e-6 and 2.8e-5:
  float32 rounding and the solves' different stops, grown by the flow), the centre of mass
  to 1e-5 m, the front to 1e-4 m, the mean density (the volume) to 1e-4, every solve
  converged, no particle out of the box, the carried APIC matrices to 5 %; an obstacle
  scene: no particle inside an obstacle; flip_max_iterations caps and counts the solves;
- on the CPU device a run repeats bit for bit and does not depend on how it was batched;
  FLIP's refusals (periodic axes, f64) hold on this backend.
"""

from __future__ import annotations

import numpy as np
import pytest

wp = pytest.importorskip("warp", reason="warp-lang is not installed: pip install warp-lang")

import hybridfluid as hf  # noqa: E402
from hybridfluid.backends import BackendError, cuda_device_present  # noqa: E402
from hybridfluid.backends.warp_backend import WarpBackend  # noqa: E402
from hybridfluid.scenes import SceneError, scene_from_dict  # noqa: E402
from hybridfluid.solver.base import Geometry  # noqa: E402
from hybridfluid.solver.flip import mac_grid  # noqa: E402
from hybridfluid.solver.flip import warp as flip_warp  # noqa: E402
from hybridfluid.solver.flip.advection import (  # noqa: E402
    advect,
    extrapolate,
    fill_ghosts,
    known_faces,
    zero_solid_faces,
)
from hybridfluid.solver.flip.multigrid import solve_poisson_mg  # noqa: E402
from hybridfluid.solver.flip.numba import g2p, p2g_all  # noqa: E402
from hybridfluid.solver.flip.projection import FLUID, mark_cells, project  # noqa: E402
from hybridfluid.solver.flip.solids import mark_solids, push_out  # noqa: E402
from hybridfluid.solver.flip.step import PUSH_MARGIN, Pipeline  # noqa: E402
from hybridfluid.solver.flip.volume import cell_density, correct_volume  # noqa: E402
from hybridfluid.state import ParticleState  # noqa: E402

F32 = np.float32


def close_to_max(a, b, rel: float, what: str = "") -> None:
    """|a - b| <= rel x the largest |a|."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert np.all(np.isfinite(b)), what
    err = float(np.abs(a - b).max())
    scale = float(np.abs(a).max())
    assert scale > 0, what
    assert err <= rel * scale, f"{what}: max difference {err:.3g} vs {rel:g} x {scale:.3g}"


# --- the stages one by one --------------------------------------------------------------------


class Twins:
    """The same sorted particles on both sides: the dam break's column jittered by 0.2
    spacing, random velocities (0.5 m/s) and affine matrices (2 1/s), all float32-exact;
    the Numba side's float64 arrays in cell order (as :class:`~.step.Pipeline` sorts them)
    and the Warp side's :class:`~hybridfluid.solver.flip.warp.Stages` after its sort."""

    def __init__(self, rng, n: int = 2000, boxes=None, spheres=None) -> None:
        sim = hf.Simulation(hf.load_scene("dam_break", particles=n, solver="flip"))
        p = self.params = sim.params
        lo, hi = sim.domain
        self.spacing = sim.spacing
        self.g = mac_grid(lo, hi, p.flip_cell * sim.spacing)
        self.mass = p.rest_density * sim.spacing**3
        x = sim.state.pos.astype(np.float64)
        x = x + rng.normal(0.0, 0.2 * sim.spacing, x.shape)
        x = np.clip(x, lo[:, None] + 1e-3, hi[:, None] - 1e-3).astype(F32)
        v = rng.normal(0.0, 0.5, x.shape).astype(F32)
        aff = rng.normal(0.0, 2.0, (3, 3, x.shape[1])).astype(F32).astype(np.float64)
        self.n = x.shape[1]
        boxes = np.zeros((0, 6)) if boxes is None else np.asarray(boxes, dtype=np.float64)
        spheres = np.zeros((0, 4)) if spheres is None else np.asarray(spheres, dtype=np.float64)
        # Numba: float64 work arrays in cell order
        self.pipe = Pipeline(self.g, boxes, spheres, surface="density")
        pos64 = x.astype(np.float64)
        self.order = self.pipe.order(pos64)
        self.xs = np.ascontiguousarray(pos64[:, self.order])
        self.vs = np.ascontiguousarray(v.astype(np.float64)[:, self.order])
        self.aff = np.ascontiguousarray(aff[:, :, self.order])
        # Warp: the state on the device, sorted by the stages
        st = ParticleState.from_positions(x.T, dtype=F32, rest_density=p.rest_density)
        st.vel[:] = v
        self.wb = WarpBackend(self.n, F32)
        self.wb.begin(self.wb.adopt_state(st))
        geometry = Geometry(np.zeros((0, 3)))
        geometry.boxes, geometry.spheres = boxes, spheres
        self.ws = flip_warp.Stages(self.wb, geometry)
        self.a = self.ws.ensure_grid(self.g)
        src, self.dst = self.wb.sort_source()
        src_aff = self.ws._affine_source(aff)
        self.dst_aff = self.ws._aff[1] if src_aff is self.ws._aff[0] else self.ws._aff[0]
        self.ws.sort(src, self.dst, src_aff, self.dst_aff, True)

    def pos(self) -> np.ndarray:
        """Warp's positions, (3, N) in slot order."""
        return self.dst.pos.numpy().T.astype(np.float64)

    def faces(self, which) -> list[np.ndarray]:
        return [u.numpy().astype(np.float64) for u in which]

    def set_faces(self, faces) -> None:
        """The same face velocities on both sides (float32-exact)."""
        for axis, u in enumerate(faces):
            u[...] = u.astype(F32)
            self.a.faces[axis].assign(u.astype(F32))


def _numba_p2g(t: Twins, dt: float, gravity):
    faces = [np.zeros(t.g.face_shape(a)) for a in range(3)]
    masses = [np.zeros(t.g.face_shape(a)) for a in range(3)]
    p2g_all(t.xs, t.vs, t.aff, t.mass, t.g, *faces, *masses)
    for axis, u in enumerate(faces):
        u += dt * gravity[axis]
    return faces, masses


def test_sort_and_particle_to_grid_match_numba(rng):
    t = Twins(rng)
    # the same slots: each cell in row order (the state's particle order at the start)
    np.testing.assert_array_equal(t.dst.ids.numpy(), t.order)
    np.testing.assert_array_equal(t.pos(), t.xs)
    dt, gravity = 1 / 240, (0.0, -9.81, 0.0)
    faces, masses = _numba_p2g(t, dt, gravity)
    t.ws.particle_to_grid(t.dst.pos, t.dst.vel, t.dst_aff, t.mass, dt, gravity, False)
    for axis in range(3):
        m_w = t.a.mass[axis].numpy()
        close_to_max(masses[axis], m_w, 1e-5, f"mass {axis}")
        assert (masses[axis] > 0).sum() > 300
        np.testing.assert_array_equal(masses[axis] > 0, m_w > 0)  # the same nodes reached
        close_to_max(faces[axis], t.a.faces[axis].numpy(), 1e-5, f"velocity {axis}")
    # the affine term is in play: without it the faces differ by far more than that
    aff0 = t.aff.copy()
    t.aff[...] = 0.0
    plain, _ = _numba_p2g(t, dt, gravity)
    t.aff[...] = aff0
    assert np.abs(plain[0] - faces[0]).max() > 1e-2 * np.abs(faces[0]).max()


def test_cells_level_set_and_projection_match_numba(rng):
    t = Twins(rng)
    dt, gravity = 1 / 240, (0.0, -9.81, 0.0)
    tol, max_iter = t.params.flip_tolerance, t.params.flip_max_iterations
    faces, _ = _numba_p2g(t, dt, gravity)
    t.ws.particle_to_grid(t.dst.pos, t.dst.vel, t.dst_aff, t.mass, dt, gravity, False)
    cells = np.zeros((t.g.nx, t.g.ny, t.g.nz), dtype=np.int8)
    mark_cells(t.xs, t.g, cells, t.pipe.solid)
    rho = np.zeros(cells.shape)
    cell_density(t.xs, t.mass, t.g, rho)
    phi = 0.5 - rho / t.params.rest_density
    t.ws.mark_cells(t.dst.pos)
    t.ws.level_set(t.dst.pos, t.mass, t.params.rest_density)
    np.testing.assert_array_equal(t.a.cells.numpy(), cells)
    assert (cells == FLUID).sum() > 200
    close_to_max(rho, t.a.rho.numpy(), 1e-5, "density")
    assert np.abs(t.a.phi.numpy() - phi).max() < 1e-5
    q_n, rep_n = project(
        cells, t.g, *faces, tol=tol, max_iter=max_iter, phi=phi, solve=solve_poisson_mg
    )
    rep_w = t.ws.project(tol, max_iter)
    print(f"projection: Numba MG-PCG {rep_n}, Warp Jacobi-CG {rep_w}")
    assert rep_n.converged and rep_w.converged and rep_w.residual <= tol
    assert rep_w.iterations > 0
    # the divergence left on the fluid cells, in float64 on Warp's float32 faces
    u, v, w = t.faces(t.a.faces)
    P, g = 2, t.g
    sl = (slice(P, P + g.nx), slice(P, P + g.ny), slice(P, P + g.nz))
    div = (
        (u[P + 1 : P + 1 + g.nx, sl[1], sl[2]] - u[sl]) / g.hx
        + (v[sl[0], P + 1 : P + 1 + g.ny, sl[2]] - v[sl]) / g.hy
        + (w[sl[0], sl[1], P + 1 : P + 1 + g.nz] - w[sl]) / g.hz
    )
    rounding = 6 * np.finfo(F32).eps * max(np.abs(u).max(), np.abs(v).max()) / g.hx
    worst = float(np.abs(div[cells == FLUID]).max())
    print(f"divergence left: {worst:.3g} 1/s (tolerance {tol:g} + rounding {rounding:.2g})")
    assert worst <= tol + rounding
    # the same pressure: both solves leave residuals below tol, so q agrees to A^-1 tol
    q_w = t.a.q3.numpy()
    close_to_max(q_n[cells == FLUID], q_w[cells == FLUID], 2e-3, "q")
    for axis in range(3):
        close_to_max(faces[axis], t.a.faces[axis].numpy(), 2e-3, f"projected velocity {axis}")


def test_extrapolation_g2p_and_advection_match_numba(rng):
    t = Twins(rng)
    dt, gravity = 1 / 240, (0.0, -9.81, 0.0)
    faces, _ = _numba_p2g(t, dt, gravity)
    cells = np.zeros((t.g.nx, t.g.ny, t.g.nz), dtype=np.int8)
    mark_cells(t.xs, t.g, cells, t.pipe.solid)
    project(cells, t.g, *faces, tol=1e-4, max_iter=200, solve=solve_poisson_mg)
    t.ws.mark_cells(t.dst.pos)
    t.set_faces(faces)  # the same projected faces on both sides
    layers = 3
    for axis, u in enumerate(faces):
        known = np.zeros(u.shape, dtype=np.int8)
        known_faces(cells, axis, known)
        extrapolate(u, known, layers)
        zero_solid_faces(cells, axis, u)
        fill_ghosts(u, axis, t.g)
    t.ws.extrapolate(layers, True)
    for axis in range(3):
        close_to_max(faces[axis], t.a.faces[axis].numpy(), 1e-6, f"extrapolated {axis}")
    t.set_faces(faces)
    vel = np.zeros((3, t.n))
    aff = np.zeros((3, 3, t.n))
    for axis, u in enumerate(faces):
        g2p(axis, t.xs, u, t.g, vel[axis], aff[axis])
    t.ws.grid_to_particle(t.dst.pos, t.dst.vel, t.dst_aff, True, 1.0)
    close_to_max(vel, t.dst.vel.numpy().T, 1e-5, "G2P velocity")
    aff_w = flip_warp.DeviceAffine(t.dst_aff).numpy()
    close_to_max(aff, aff_w, 1e-5, "G2P affine")
    assert np.abs(aff).max() > 1.0  # 1/s: a sheared field, not a uniform one
    advect(t.xs, *faces, t.g, dt)
    t.ws.advect(t.dst.pos, dt)
    assert np.abs(t.xs - t.pos()).max() < 1e-6  # m
    # FLIP's blend: the particle's own velocity plus the grid's change
    t2 = Twins(np.random.default_rng(3))
    f2, _ = _numba_p2g(t2, 0.0, (0.0, 0.0, 0.0))
    t2.set_faces(f2)
    old = [u.copy() for u in f2]
    for a in t2.a.old:
        a.assign(np.zeros(a.shape, dtype=F32))
    for axis in range(3):
        t2.a.old[axis].assign(old[axis].astype(F32))
        f2[axis] += 0.1 * (axis + 1)  # a uniform change
    t2.set_faces(f2)
    blend = 0.9
    vs = t2.dst.vel.numpy().T.astype(np.float64)
    pic = np.zeros((3, t2.n))
    for axis, u in enumerate(f2):
        g2p(axis, t2.xs, u, t2.g, pic[axis], np.zeros((3, t2.n)))
    want = blend * (vs + 0.1 * np.arange(1, 4)[:, None]) + (1 - blend) * pic
    t2.ws.grid_to_particle(t2.dst.pos, t2.dst.vel, t2.dst_aff, False, blend)
    close_to_max(want, t2.dst.vel.numpy().T, 1e-5, "FLIP blend")
    assert np.all(flip_warp.DeviceAffine(t2.dst_aff).numpy() == 0.0)


def test_volume_correction_and_push_out_match_numba(rng):
    box = [0.5, 0.0, 0.0, 0.6, 0.1, 0.4]
    sphere = [0.15, 0.3, 0.2, 0.06]
    t = Twins(rng, boxes=[box], spheres=[sphere])
    rho0 = t.params.rest_density
    # squeeze the column: an over-dense block for the correction to spread
    xs = t.xs.copy()
    xs[1] *= 0.85
    t.xs[...] = xs.astype(F32)
    t.dst.pos.assign(t.xs.T.astype(F32))
    cells = np.zeros((t.g.nx, t.g.ny, t.g.nz), dtype=np.int8)
    mark_cells(t.xs, t.g, cells, t.pipe.solid)
    rho_n = np.zeros(cells.shape)
    before = t.xs.copy()
    rep_n = correct_volume(
        t.xs, t.mass, rho0, t.g, cells, tol=1e-3, max_iter=500, solve=solve_poisson_mg, rho=rho_n
    )
    rep_w = t.ws.correct_volume(t.dst.pos, t.mass, rho0, 500)
    print(f"volume correction: Numba {rep_n}, Warp {rep_w}")
    assert rep_n.converged and rep_w.converged and rep_w.iterations > 0
    close_to_max(rho_n, t.a.rho.numpy(), 1e-5, "density")
    assert rho_n.max() > 1.1 * rho0
    np.testing.assert_array_equal(t.a.cells.numpy(), cells)
    move_n = t.xs - before
    move_w = t.pos() - before
    assert np.abs(move_n).max() > 0.1 * t.spacing
    close_to_max(move_n, move_w, 0.05, "volume correction's move")
    # push-out: particles put inside both obstacles come out where Numba puts them
    # (off the sphere's centre and the box's mid-planes: there float32 and float64 choose
    # differently between equal directions)
    inside = np.array([[0.52, 0.56, 0.59, 0.13, 0.16], [0.05, 0.02, 0.09, 0.28, 0.33], [0.2] * 5])
    pos = t.xs.copy()
    pos[:, :5] = inside
    t.xs[...] = pos.astype(F32)
    t.dst.pos.assign(t.xs.T.astype(F32))
    g = t.g
    margin = PUSH_MARGIN * min(g.hx, g.hy, g.hz)
    push_out(t.xs, np.array([box]), np.array([sphere]), margin, domain=t.pipe.domain)
    t.ws.push_out(t.dst.pos)
    assert np.abs(t.xs - t.pos()).max() < 1e-6
    x = t.pos()
    assert np.abs(x[:, :5] - inside).min(axis=0).max() > 0  # every one of them moved
    in_box = np.all((box[:3] < x.T) & (box[3:] > x.T), axis=1)
    in_sphere = np.linalg.norm(x.T - sphere[:3], axis=1) < sphere[3]
    assert not in_box.any() and not in_sphere.any()
    # the solid cells: the Numba marking, on the device
    solid = np.zeros(cells.shape, dtype=np.int8)
    mark_solids(g, np.array([box]), np.array([sphere]), solid)
    np.testing.assert_array_equal(t.a.solid.numpy(), solid)


# --- whole runs -----------------------------------------------------------------------------


def dam(n: int = 2000, **overrides) -> hf.Scene:
    return hf.load_scene("dam_break", particles=n, solver="flip", **overrides)


def test_dam_break_agrees_with_numba():
    scene = dam()
    a = hf.Simulation(scene, backend="numba")
    b = hf.Simulation(scene, backend="warp")
    for sim in (a, b):
        sim.step(10)
    early = float(np.abs(a.state.x - b.state.x).max())
    for sim in (a, b):
        sim.advance_to(0.5)
    xa, xb = a.read_state().x.astype(np.float64), b.read_state().x.astype(np.float64)
    lo, hi = b.domain
    late = float(np.abs(xa - xb).max())
    com = float(np.abs(xa.mean(0) - xb.mean(0)).max())
    front = abs(xa[:, 0].max() - xb[:, 0].max())
    rho_a, rho_b = float(a.state.rho.mean()), float(b.state.rho.mean())
    solves = b.pressure_solve
    print(
        f"FLIP dam break, {b.n} particles, Warp CPU vs Numba: 10 substeps max |dx| "
        f"{early:.3g} m; t = 0.5 s ({b.steps} vs {a.steps} substeps): max |dx| {late:.3g} m, "
        f"centre of mass {com:.3g} m, front {front:.3g} m, mean density {rho_b:.2f} vs "
        f"{rho_a:.2f}; Warp solves: most iterations {solves.most_iterations}, last "
        f"{solves.last}, volume {solves.last_volume}"
    )
    # measured: 5.7e-6 m after 10 substeps, 2.8e-5 m at 0.5 s; the centre of mass 8e-7 m,
    # the front 4e-7 m, the mean density 4e-4 kg/m^3 apart. The bounds are ~7x those: what
    # float32 rounding (1e-7 m a coordinate, 1e-6 of a face velocity) and the two solves'
    # different stops within flip_tolerance (velocity ~ tol h = 7e-6 m/s) grow to in 30
    # substeps; a real disagreement (a wrong face, a missed wall) moves particles by mm
    assert early < 5e-5
    assert late < 2e-4
    assert com < 1e-5 and front < 1e-4
    assert abs(rho_b - rho_a) < 1e-4 * rho_a
    assert a.steps == b.steps
    assert solves.solves == b.steps and solves.unconverged == 0
    assert solves.volume_unconverged == 0
    assert np.all(xb >= lo) and np.all(xb <= hi)
    assert xb[:, 0].max() > 1.2  # the front has crossed most of the tank (1.6 m)
    aff_a = a.checkpoint()["solver"]["affine"]
    aff_b = b.checkpoint()["solver"]["affine"]  # carried, by particle, on the host
    assert np.abs(aff_b).max() > 1.0
    close_to_max(aff_a, aff_b, 0.05, "APIC matrices")


def test_flip_max_iterations_is_honoured_and_counted():
    sim = hf.Simulation(dam(1000), backend="warp")
    sim.set_params(flip_max_iterations=2, flip_tolerance=1e-8)
    sim.step(3)
    ps = sim.pressure_solve
    assert ps.solves == 3 and ps.unconverged == 3 and not ps.last.converged
    assert ps.last.iterations == 2 and ps.last.residual > 1e-8
    assert ps.volume_unconverged == 3 and ps.last_volume.iterations == 2


def test_no_particle_enters_an_obstacle():
    data = {
        "name": "flip_obstacles",
        "particles": 2000,
        "domain": {"hi": [0.6, 0.4, 0.2]},
        "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.2, 0.35, 0.2]}],
        "obstacle": [
            {"shape": "box", "lo": [0.3, 0.0, 0.0], "hi": [0.36, 0.06, 0.2]},
            {"shape": "sphere", "center": [0.45, 0.12, 0.1], "radius": 0.05},
        ],
        "params": {"solver": "flip", "time_step": 1 / 240},
    }
    sim = hf.Simulation(scene_from_dict(data), backend="warp")
    inside = 0
    for _ in range(15):
        sim.step(4)
        x = sim.read_state().x.astype(np.float64)
        in_box = np.all((x > [0.3, 0.0, 0.0]) & (x < [0.36, 0.06, 0.2]), axis=1)
        in_sphere = np.linalg.norm(x - [0.45, 0.12, 0.1], axis=1) < 0.05
        inside += int(in_box.sum() + in_sphere.sum())
    assert inside == 0
    assert sim.read_state().x[:, 0].max() > 0.3  # the surge reached the obstacles
    assert sim.pressure_solve.unconverged == 0


def test_runs_repeat_bit_for_bit_and_batching_changes_nothing():
    """On Warp's CPU device the atomics run in slot order (one thread): the same bits run
    to run; a call's end (the state and the affine matrices to the host and back, float32
    to float64 and back: exact) changes nothing either. Not so on CUDA (the module
    docstring)."""
    scene = dam(800, flip_transfer="apic")
    out = []
    for calls in ((6,), (6,), (2, 3, 1)):
        sim = hf.Simulation(scene, backend="warp")
        for n in calls:
            sim.step(n)
        st = sim.read_state()
        out.append(
            (st.pos.copy(), st.vel.copy(), st.p.copy(), sim.checkpoint()["solver"]["affine"])
        )
    for other in out[1:]:
        for x, y in zip(out[0], other, strict=True):
            assert x.tobytes() == y.tobytes()


def test_flip_transfer_runs_on_warp_as_on_numba():
    scene = dam(1000, flip_transfer="flip", flip_blend=0.95)
    a = hf.Simulation(scene, backend="numba")
    b = hf.Simulation(scene, backend="warp")
    for sim in (a, b):
        sim.step(10)
    assert np.abs(a.state.x - b.state.x).max() < 1e-4
    close_to_max(a.state.v, b.state.v, 1e-3, "FLIP velocities")
    assert np.all(b.checkpoint()["solver"]["affine"] == 0.0)


# --- refusals -------------------------------------------------------------------------------


def test_bad_input_is_refused_on_warp():
    periodic = {
        "name": "flip_periodic",
        "particles": 500,
        "domain": {"hi": [0.4, 0.4, 0.2], "periodic": ["z"]},
        "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.2, 0.2, 0.2]}],
        "params": {"solver": "flip"},
    }
    with pytest.raises(SceneError, match="has periodic axes: they need solver = "):
        hf.Simulation(scene_from_dict(periodic), backend="warp")
    with pytest.raises(BackendError, match="runs float32; use precision f32 or backend numba"):
        hf.Simulation(dam(500), backend="warp", precision="f64")
    sim = hf.Simulation(dam(500), backend="warp")
    stages = sim._solver.stages
    assert isinstance(stages, flip_warp.Stages)
    with pytest.raises(ValueError, match=r"affine has shape \(3, 3, 10\), not \(3, 3, "):
        stages._affine_source(np.zeros((3, 3, 10)))


# --- CUDA -----------------------------------------------------------------------------------


@pytest.mark.gpu
@pytest.mark.skipif(not cuda_device_present(), reason="needs a CUDA GPU")
def test_on_cuda_the_same_checks_pass(monkeypatch, rng):
    """The checks above on the CUDA device, but bit-for-bit repetition (atomics):
    ``pytest -m gpu tests/test_flip_warp.py``."""
    monkeypatch.setenv("HYBRIDFLUID_WARP_DEVICE", "cuda")
    assert WarpBackend(10, F32).device.is_cuda
    test_sort_and_particle_to_grid_match_numba(rng)
    test_cells_level_set_and_projection_match_numba(rng)
    test_extrapolation_g2p_and_advection_match_numba(rng)
    test_volume_correction_and_push_out_match_numba(rng)
    test_dam_break_agrees_with_numba()
    test_no_particle_enters_an_obstacle()
    test_flip_transfer_runs_on_warp_as_on_numba()


def test_kernels_compile_for_the_h100(tmp_path):
    """The CUDA code of every kernel, compiled ahead of time for sm_90 by Warp's NVRTC (no
    GPU needed): a kernel that only the CPU device compiles is caught here."""
    try:
        from warp._src.context import runtime

        archs = set(runtime.nvrtc_supported_archs or ())
    except (ImportError, AttributeError):
        archs = set()
    if 90 not in archs:
        pytest.skip("this Warp build cannot compile CUDA code without a driver (no NVRTC)")
    paths = wp.compile_aot_module(flip_warp, arch=90, module_dir=tmp_path)
    assert paths and all(p.exists() and p.stat().st_size > 10_000 for p in paths)
