"""The FLIP/APIC solver's extrapolation, ghost nodes and advection (issue 14, in progress):
sampling reproduces linear fields, RK2 moves exactly through a uniform field and to second
order through a rotation, extrapolation fills just its layers and keeps a constant field,
no particle leaves the box, obstacles: the tangential flow continued into them, no normal
flow through their faces."""

from __future__ import annotations

import numpy as np
import pytest

from hybridfluid.solver.flip import PAD, mac_grid
from hybridfluid.solver.flip.advection import (
    advect,
    extrapolate,
    fill_ghosts,
    known_faces,
    sample,
    zero_solid_faces,
)
from hybridfluid.solver.flip.projection import AIR, FLUID, SOLID

G = mac_grid([0.0, 0.0, 0.0], [0.4, 0.3, 0.2], 0.02)


def _faces(axis):
    shape = G.face_shape(axis)
    idx = np.stack(np.meshgrid(*(np.arange(s) for s in shape), indexing="ij"), -1)
    off = np.full(3, 0.5)
    off[axis] = 0.0
    return np.array([G.lo_x, G.lo_y, G.lo_z]) + (idx - PAD + off) * np.array([G.hx, G.hy, G.hz])


def _field(fn):
    return [np.ascontiguousarray(fn(_faces(a))[..., a]) for a in range(3)]


def _inner(rng, n=500):
    return np.ascontiguousarray(rng.uniform([0.05, 0.05, 0.05], [0.35, 0.25, 0.15], (n, 3)).T)


def test_sampling_reproduces_a_linear_field(rng):
    grad = np.array([[0.3, -1.0, 0.2], [0.5, 0.1, -0.4], [-0.2, 0.7, 0.9]])
    u, v, w = _field(lambda x: 0.1 + x @ grad.T)
    pos = _inner(rng)
    out = np.zeros_like(pos)
    sample(pos, u, v, w, G, out)
    np.testing.assert_allclose(out, 0.1 + grad @ pos, atol=1e-12)


def test_rk2_moves_exactly_through_a_uniform_field(rng):
    u, v, w = _field(lambda x: np.broadcast_to([0.5, -0.25, 0.125], x.shape))
    pos = _inner(rng)
    start = pos.copy()
    advect(pos, u, v, w, G, 0.04)
    step = np.broadcast_to(0.04 * np.array([[0.5], [-0.25], [0.125]]), pos.shape)
    np.testing.assert_allclose(pos - start, step, atol=1e-13)


def test_rk2_is_second_order_in_a_rotation(rng):
    # u = omega x (x - c) about z: the radius after one step grows as (omega dt)^3 / 8 ...,
    # the local error of the midpoint rule is O(dt^3): halving dt divides it by ~8
    c = np.array([0.2, 0.15, 0.1])
    om = 2.0

    def rot(x):
        d = x - c
        return np.stack([-om * d[..., 1], om * d[..., 0], 0.0 * d[..., 2]], -1)

    u, v, w = _field(rot)
    pos0 = np.ascontiguousarray((c + np.array([[0.05, 0.0, 0.0]])).T)
    errors = []
    for dt in (0.04, 0.02):
        pos = pos0.copy()
        advect(pos, u, v, w, G, dt)
        angle = om * dt
        exact = c + 0.05 * np.array([np.cos(angle), np.sin(angle), 0.0])
        errors.append(np.linalg.norm(pos[:, 0] - exact))
    assert errors[0] > 0 and 6.0 < errors[0] / errors[1] < 10.0, errors


def test_no_particle_leaves_the_box(rng):
    u, v, w = _field(lambda x: np.broadcast_to([30.0, -30.0, 30.0], x.shape))
    for a, f in enumerate((u, v, w)):
        fill_ghosts(f, a, G)
    pos = _inner(rng)
    advect(pos, u, v, w, G, 0.1)
    hi = np.array([0.4, 0.3, 0.2])
    assert np.all(pos > 0.0) and np.all(pos < hi[:, None])


def test_extrapolation_fills_its_layers_and_keeps_a_constant_field():
    cells = np.full((G.nx, G.ny, G.nz), AIR, dtype=np.int8)
    cells[5:9, 4:8, 3:6] = FLUID
    for axis in range(3):
        known = np.zeros(G.face_shape(axis), dtype=np.int8)
        known_faces(cells, axis, known)
        u = np.where(known == 1, 1.7, 0.0)
        before = int(known.sum())
        extrapolate(u, known, 2)
        assert known.sum() > before
        np.testing.assert_allclose(u[known == 1], 1.7, rtol=1e-15)
        assert np.all(u[known == 0] == 0.0)
        # faces three or more steps from the known region are untouched by two layers
        far = np.zeros_like(known)
        far[PAD : PAD + 2, :, :] = 1
        assert np.all(u[far == 1] == 0.0)


def test_ghosts_copy_the_nearest_inside_face_and_walls_stop_the_normal_flow():
    u, v, w = _field(lambda x: np.broadcast_to([1.0, 2.0, 3.0], x.shape) + x[..., :1])
    for a, f in enumerate((u, v, w)):
        fill_ghosts(f, a, G)
    assert np.all(u[PAD, :, :] == 0.0) and np.all(u[PAD + G.nx, :, :] == 0.0)
    assert np.all(v[:, PAD, :] == 0.0) and np.all(w[:, :, PAD + G.nz] == 0.0)
    np.testing.assert_array_equal(v[0, PAD + 3, PAD + 2], v[PAD, PAD + 3, PAD + 2])
    np.testing.assert_array_equal(w[PAD + 4, PAD + 2, 0], w[PAD + 4, PAD + 2, PAD + 1])


@pytest.mark.parametrize("layers", [1, 3])
def test_extrapolation_is_independent_of_the_visiting_order(layers):
    # Jacobi sweeps: mirrored inputs give mirrored outputs
    cells = np.full((G.nx, G.ny, G.nz), AIR, dtype=np.int8)
    cells[6:10, 5:7, 4:6] = FLUID
    known = np.zeros(G.face_shape(1), dtype=np.int8)
    known_faces(cells, 1, known)
    rng = np.random.default_rng(3)
    u = np.where(known == 1, rng.normal(size=known.shape), 0.0)
    a, ka = u.copy(), known.copy()
    extrapolate(a, ka, layers)
    b, kb = np.ascontiguousarray(u[::-1]), np.ascontiguousarray(known[::-1])
    extrapolate(b, kb, layers)
    np.testing.assert_array_equal(a, b[::-1])


def test_extrapolation_continues_the_tangential_flow_into_an_obstacle_and_stops_the_normal():
    # fluid over a solid floor (rows 0-3), air above row 8 with a solid block in it: the u
    # faces inside the floor (between two solid cells, tangential to its top) take the
    # fluid's 1.7 (free slip for the sampling next to it); the faces between a solid cell
    # and a cell that is not end 0, the air-side ones (the block's) which the sweeps filled
    cells = np.full((G.nx, G.ny, G.nz), AIR, dtype=np.int8)
    cells[:, :4, :] = SOLID
    cells[:, 4:8, :] = FLUID
    cells[3:6, 9:11, 2:5] = SOLID
    P = PAD
    for axis, value in ((0, 1.7), (1, 0.5)):
        known = np.zeros(G.face_shape(axis), dtype=np.int8)
        known_faces(cells, axis, known)
        u = np.where(known == 1, value, 0.0)
        if axis == 1:
            u[:, P + 4, :] = 0.0  # the floor's top faces: no flow (the projection's)
        extrapolate(u, known, 3)
        before = u.copy()
        zero_solid_faces(cells, axis, u)
        inner = u[P : P + G.nx + (axis == 0), P : P + G.ny + (axis == 1), P : P + G.nz]
        if axis == 0:
            b = before[P : P + G.nx + 1, P : P + G.ny, P : P + G.nz]
            sides = np.zeros(inner.shape, dtype=bool)
            sides[[3, 6], 9:11, 2:5] = True  # the block's x sides: stopped, filled before
            assert np.all(inner[sides] == 0.0) and np.all(b[sides] == 1.7)
            np.testing.assert_array_equal(inner[~sides], b[~sides])
            np.testing.assert_allclose(inner[1:-1, 1:4, :], 1.7, rtol=1e-15)
            assert np.all(inner[1:-1, 0, :] == 0.0)  # beyond three layers
        else:
            assert np.all(inner[:, 4, :] == 0.0)
            block = inner[3:6, 9, 2:5], inner[3:6, 11, 2:5]  # the block's bottom and top
            assert np.all(block[0] == 0.0) and np.all(block[1] == 0.0)
            b = before[P : P + G.nx, P : P + G.ny + 1, P : P + G.nz]
            assert np.all(b[3:6, 9, 2:5] == 0.5) and np.all(b[3:6, 11, 2:5] == 0.5)
            np.testing.assert_array_equal(inner[3:6, 10, 2:5], b[3:6, 10, 2:5])  # inside


def _jacobi(u, known, layers):
    """The reference extrapolation: full-grid Jacobi sweeps in NumPy, each mean adding the
    neighbours in the order -x, +x, -y, +y, -z, +z."""
    u, known = u.copy(), known.astype(bool)
    for _ in range(layers):
        s = np.zeros(u.shape)
        c = np.zeros(u.shape, dtype=np.int64)
        for axis in range(3):
            for side in (-1, 1):
                nb_u = np.zeros(u.shape)
                nb_k = np.zeros(u.shape, dtype=bool)
                src = [slice(None)] * 3
                dst = [slice(None)] * 3
                # the neighbour at +side along axis
                src[axis] = slice(1, None) if side == 1 else slice(None, -1)
                dst[axis] = slice(None, -1) if side == 1 else slice(1, None)
                nb_u[tuple(dst)] = u[tuple(src)]
                nb_k[tuple(dst)] = known[tuple(src)]
                s = np.where(nb_k, s + nb_u, s)
                c += nb_k
        new = ~known & (c > 0)
        u = np.where(new, s / np.maximum(c, 1), u)
        known = known | new
    return u, known.astype(np.int8)


@pytest.mark.parametrize("layers", [1, 2, 3, 6])
def test_the_banded_extrapolation_gives_the_full_grid_sweeps_bits(rng, layers):
    # two blobs and an obstacle's hole, random values: the band's sweeps against the
    # full-grid reference, bit for bit, the known faces too
    cells = np.full((G.nx, G.ny, G.nz), AIR, dtype=np.int8)
    cells[2:9, 1:7, 1:6] = FLUID
    cells[4:6, 3:5, 2:4] = SOLID
    cells[14:17, 10:14, 0:3] = FLUID
    for axis in range(3):
        known = np.zeros(G.face_shape(axis), dtype=np.int8)
        known_faces(cells, axis, known)
        u = np.where(known == 1, rng.normal(size=known.shape), 0.0)
        ref_u, ref_k = _jacobi(u, known, layers)
        extrapolate(u, known, layers)
        assert u.tobytes() == ref_u.tobytes() and np.array_equal(known, ref_k)
