"""The FLIP/APIC solver's obstacles (issue 14, in progress): the solid cells against a
NumPy brute force, the marking that keeps them solid, a flow past a box obstacle left with
no flow through the obstacle's faces and no divergence, and the push-out of particles
against the closed forms (outside ones untouched, the same bits on one thread)."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import scipy.sparse.linalg as spla

from flip_reference import poisson_matrix
from hybridfluid.solver.flip import PAD, mac_grid
from hybridfluid.solver.flip.projection import AIR, FLUID, SOLID, divergence, mark_cells, project
from hybridfluid.solver.flip.solids import mark_solids, push_out


def _centres(g):
    idx = np.stack(np.meshgrid(np.arange(g.nx), np.arange(g.ny), np.arange(g.nz), indexing="ij"))
    lo = np.array([g.lo_x, g.lo_y, g.lo_z])[:, None, None, None]
    h = np.array([g.hx, g.hy, g.hz])[:, None, None, None]
    return lo + (idx + 0.5) * h


def _brute_solids(g, boxes, spheres):
    x = _centres(g)
    inside = np.zeros((g.nx, g.ny, g.nz), dtype=bool)
    for b in boxes:
        inside |= np.all((b[:3, None, None, None] < x) & (x < b[3:, None, None, None]), axis=0)
    for s in spheres:
        d = x - s[:3, None, None, None]
        inside |= d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < s[3] * s[3]
    return np.where(inside, SOLID, AIR).astype(np.int8)


def test_mark_solids_matches_a_brute_force_over_every_cell(rng):
    g = mac_grid([-0.1, 0.05, 0.0], [0.5, 0.45, 0.3], 0.021)
    lo = rng.uniform([-0.2, 0.0, -0.1], [0.4, 0.4, 0.25], (6, 3))
    boxes = np.concatenate([lo, lo + rng.uniform(0.01, 0.2, (6, 3))], axis=1)
    spheres = np.concatenate(
        [rng.uniform([-0.1, 0.0, 0.0], [0.5, 0.45, 0.3], (5, 3)), rng.uniform(0.01, 0.12, (5, 1))],
        axis=1,
    )
    solid = np.full((g.nx, g.ny, g.nz), 7, dtype=np.int8)
    mark_solids(g, boxes, spheres, solid)
    ref = _brute_solids(g, boxes, spheres)
    np.testing.assert_array_equal(solid, ref)
    assert 50 < (solid == SOLID).sum() < solid.size - 50
    # no obstacles: no solid cell
    mark_solids(g, np.zeros((0, 6)), np.zeros((0, 4)), solid)
    assert np.all(solid == AIR)


def test_mark_cells_keeps_the_solid_cells_solid():
    g = mac_grid([0, 0, 0], [1, 1, 1], 0.25)
    pos = np.array([[0.1, 0.6, 0.9], [0.1, 0.9, 0.9], [0.1, 0.3, 0.9]])
    solid = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
    solid[3, 3, 3] = SOLID  # the third particle's cell
    solid[1, 1, 1] = SOLID  # an empty one
    cells = np.full_like(solid, 9)
    mark_cells(pos, g, cells, solid)
    assert cells[0, 0, 0] == FLUID and cells[2, 3, 1] == FLUID
    assert cells[3, 3, 3] == SOLID and cells[1, 1, 1] == SOLID
    assert (cells == AIR).sum() == cells.size - 4
    old = np.full_like(solid, 9)
    mark_cells(pos, g, old)  # the call without obstacles: three fluid cells, no solid one
    assert (old == FLUID).sum() == 3 and (old == SOLID).sum() == 0


def test_a_flow_past_a_box_obstacle_has_no_flow_through_its_faces_and_no_divergence(rng):
    # a uniform stream plus noise in a tank with a box and a sphere in it, air on top: after
    # the projection no face of a solid cell carries flow and the fluid is divergence-free,
    # with the pressure of a direct solve of the same system
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.2, 0.2], 0.02)
    boxes = np.array([[0.13, 0.0, 0.06, 0.21, 0.11, 0.14]])  # on the floor: 3 x 5 x 4 cells
    spheres = np.array([[0.3, 0.08, 0.1, 0.045]])
    solid = np.zeros((g.nx, g.ny, g.nz), dtype=np.int8)
    mark_solids(g, boxes, spheres, solid)
    axes = [np.arange(0.005, 0.4, 0.01), np.arange(0.005, 0.16, 0.01), np.arange(0.005, 0.2, 0.01)]
    pos = np.ascontiguousarray(np.stack(np.meshgrid(*axes, indexing="ij"), 0).reshape(3, -1))
    cells = np.zeros_like(solid)
    mark_cells(pos, g, cells, solid)
    np.testing.assert_array_equal(cells == SOLID, _brute_solids(g, boxes, spheres) == SOLID)
    assert np.all(cells[7:10, :5, 3:7] == SOLID) and (cells == SOLID).sum() > 60 + 20
    u = 1.0 + 0.1 * rng.normal(size=g.face_shape(0))
    v = 0.1 * rng.normal(size=g.face_shape(1))
    w = 0.1 * rng.normal(size=g.face_shape(2))
    q, report = project(cells, g, u, v, w, tol=1e-9, max_iter=500)
    assert report.converged
    P = PAD
    s = cells == SOLID
    touch_u = np.zeros((g.nx + 1, g.ny, g.nz), dtype=bool)
    touch_u[1:] |= s
    touch_u[:-1] |= s
    touch_v = np.zeros((g.nx, g.ny + 1, g.nz), dtype=bool)
    touch_v[:, 1:] |= s
    touch_v[:, :-1] |= s
    touch_w = np.zeros((g.nx, g.ny, g.nz + 1), dtype=bool)
    touch_w[:, :, 1:] |= s
    touch_w[:, :, :-1] |= s
    inner_u = u[P : P + g.nx + 1, P : P + g.ny, P : P + g.nz]
    inner_v = v[P : P + g.nx, P : P + g.ny + 1, P : P + g.nz]
    inner_w = w[P : P + g.nx, P : P + g.ny, P : P + g.nz + 1]
    assert np.all(inner_u[touch_u] == 0.0)
    assert np.all(inner_v[touch_v] == 0.0)
    assert np.all(inner_w[touch_w] == 0.0)
    # free slip: the faces along the obstacle (over the box's top, between fluid cells)
    # keep a flow; only the normal faces are stopped
    assert np.abs(inner_u[8:10, 5, 3:7]).mean() > 0.05
    div = np.zeros((g.nx, g.ny, g.nz))
    divergence(u, v, w, g, div)
    assert np.abs(div[cells == FLUID]).max() <= 1e-9
    # the system the solve used, assembled independently from the walls of the obstacles
    u0 = 1.0 + 0.1 * np.random.default_rng(1).normal(size=g.face_shape(0))
    v0, w0 = np.zeros(g.face_shape(1)), np.zeros(g.face_shape(2))
    u1, v1, w1 = u0.copy(), v0.copy(), w0.copy()
    q, report = project(cells, g, u1, v1, w1, tol=1e-10, max_iter=500)
    u0[P, :, :] = u0[P + g.nx, :, :] = 0.0
    u0[P : P + g.nx + 1, P : P + g.ny, P : P + g.nz][touch_u] = 0.0
    div0 = np.zeros_like(div)
    divergence(u0, v0, w0, g, div0)
    a, fluid = poisson_matrix(cells, g)
    q_ref = spla.spsolve(a.tocsc(), -div0[tuple(fluid.T)])
    np.testing.assert_allclose(q[tuple(fluid.T)], q_ref, rtol=1e-6, atol=1e-9 * np.abs(q_ref).max())
    assert np.abs(div0[cells == FLUID]).max() > 10.0  # the obstacle's faces made divergence


def test_push_out_puts_particles_inside_a_sphere_on_its_surface_plus_the_margin(rng):
    c, r, margin = np.array([0.3, 0.2, 0.25]), 0.1, 1e-4
    pos = np.ascontiguousarray(rng.uniform(c - 0.15, c + 0.15, (2000, 3)).T)
    pos[:, 0] = c  # one on the centre
    before = pos.copy()
    push_out(pos, np.zeros((0, 6)), np.array([[*c, r]]), margin)
    d0 = np.linalg.norm(before - c[:, None], axis=0)
    inside = d0 < r
    assert 200 < inside.sum() < 1500
    np.testing.assert_array_equal(pos[:, ~inside], before[:, ~inside])
    d = np.linalg.norm(pos - c[:, None], axis=0)
    np.testing.assert_allclose(d[inside], r + margin, rtol=1e-13)
    # radially: the same direction from the centre
    moved = inside.copy()
    moved[0] = False
    dirs0 = (before - c[:, None])[:, moved] / d0[moved]
    dirs = (pos - c[:, None])[:, moved] / d[moved]
    np.testing.assert_allclose(dirs, dirs0, atol=1e-12)
    np.testing.assert_allclose(pos[:, 0], c + [0.0, r + margin, 0.0], rtol=1e-15)


def test_push_out_puts_particles_inside_a_box_on_its_nearest_face_plus_the_margin(rng):
    box = np.array([0.1, 0.2, 0.15, 0.3, 0.35, 0.4])
    margin = 1e-4
    pos = np.ascontiguousarray(rng.uniform(box[:3] - 0.05, box[3:] + 0.05, (3000, 3)).T)
    before = pos.copy()
    push_out(pos, box[None, :], np.zeros((0, 4)), margin)
    inside = np.all((box[:3, None] < before) & (before < box[3:, None]), axis=0)
    assert 500 < inside.sum() < 2500
    np.testing.assert_array_equal(pos[:, ~inside], before[:, ~inside])
    x = before[:, inside]
    # depths to the faces -x, +x, -y, +y, -z, +z; the nearest (the first of equals) wins
    depth = np.stack([x[0] - box[0], box[3] - x[0], x[1] - box[1], box[4] - x[1],
                      x[2] - box[2], box[5] - x[2]])  # fmt: skip
    face = depth.argmin(axis=0)
    expected = x.copy()
    axis = face // 2
    cols = np.arange(x.shape[1])
    expected[axis, cols] = np.where(face % 2 == 0, box[axis] - margin, box[3 + axis] + margin)
    np.testing.assert_array_equal(pos[:, inside], expected)


def test_push_out_does_not_push_particles_through_a_wall_the_box_stands_on():
    # a box on the floor (y = 0): a particle near its bottom leaves through the nearest
    # other face, not through the floor; without the domain it goes through the floor
    box = np.array([[0.1, 0.0, 0.1, 0.3, 0.2, 0.3]])
    pos = np.array([[0.15], [0.01], [0.2]])
    free = pos.copy()
    push_out(free, box, np.zeros((0, 4)), 1e-4)
    assert free[1, 0] == pytest.approx(-1e-4)
    push_out(pos, box, np.zeros((0, 4)), 1e-4, domain=([0.0, 0.0, 0.0], [0.4, 0.4, 0.4]))
    np.testing.assert_array_equal(pos[:, 0], [0.1 - 1e-4, 0.01, 0.2])


def test_push_out_leaves_overlapping_obstacles_and_is_the_same_bits_on_one_thread(rng):
    boxes = np.array([[0.1, 0.1, 0.1, 0.3, 0.3, 0.3], [0.25, 0.1, 0.1, 0.45, 0.2, 0.3]])
    spheres = np.array([[0.3, 0.3, 0.2, 0.08], [0.6, 0.6, 0.6, 0.1]])
    pos0 = np.ascontiguousarray(rng.uniform(0.0, 0.7, (3, 20000)))
    out = []
    threads = numba.get_num_threads()
    try:
        for t in (threads, 1):
            numba.set_num_threads(t)
            pos = pos0.copy()
            push_out(pos, boxes, spheres, 1e-4)
            out.append(pos)
    finally:
        numba.set_num_threads(threads)
    assert np.array_equal(out[0], out[1])
    pos = out[0]
    for b in boxes:
        assert not np.any(np.all((b[:3, None] < pos) & (pos < b[3:, None]), axis=0))
    for s in spheres:
        assert np.all(np.linalg.norm(pos - s[:3, None], axis=0) >= s[3])
    assert not np.array_equal(pos, pos0)


def test_push_out_refuses_a_negative_margin():
    with pytest.raises(ValueError, match="margin"):
        push_out(np.zeros((3, 1)), np.zeros((0, 6)), np.zeros((0, 4)), -1e-3)
