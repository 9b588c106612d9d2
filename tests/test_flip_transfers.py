"""The FLIP/APIC solver's particle-grid transfers (issue 14, in progress) against their
defining properties and a NumPy brute force: the B-spline weights sum to one, APIC carries
an affine velocity field to the grid and back exactly, the particle-to-grid transfer keeps
linear momentum, and the gather's result does not depend on the thread count."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from hybridfluid.solver.flip import PAD, mac_grid
from hybridfluid.solver.flip.numba import g2p, p2g, sort_by_cell

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([0.4, 0.3, 0.2])


def _bspline(s: float) -> dict[int, float]:
    """The quadratic B-spline weights at s, by node: the reference formula."""
    out = {}
    for node in range(int(np.floor(s)) - 2, int(np.floor(s)) + 3):
        r = abs(s - node)
        w = 0.75 - r * r if r < 0.5 else (0.5 * (1.5 - r) ** 2 if r < 1.5 else 0.0)
        if w > 0:
            out[node] = w
    return out


def _particles(rng, n=400):
    x = rng.uniform(LO, HI, (n, 3))
    return np.ascontiguousarray(x.T)


def _sorted(pos, g):
    order = np.zeros(pos.shape[1], dtype=np.int64)
    start = np.zeros(g.n_cells + 1, dtype=np.int64)
    sort_by_cell(pos, np.arange(pos.shape[1]), g, order, start)
    return order, start


def _sorted_particles(rng, n, g):
    """``n`` random particles in the box, in slot order, and their cells' starts."""
    pos = _particles(rng, n)
    order, start = _sorted(pos, g)
    return np.ascontiguousarray(pos[:, order]), start


def _faces(g, axis):
    shape = g.face_shape(axis)
    idx = np.stack(np.meshgrid(*(np.arange(s) for s in shape), indexing="ij"), -1)
    off = np.full(3, 0.5)
    off[axis] = 0.0
    h = np.array([g.hx, g.hy, g.hz])
    return np.array([g.lo_x, g.lo_y, g.lo_z]) + (idx - PAD + off) * h  # (sx, sy, sz, 3)


def test_the_grid_fits_the_box_with_cells_of_about_the_size_asked():
    g = mac_grid(LO, HI, 0.033)
    assert (g.nx, g.ny, g.nz) == (12, 9, 6)
    assert g.hx * g.nx == pytest.approx(0.4) and g.hz * g.nz == pytest.approx(0.2)
    assert g.face_shape(0) == (13 + 2 * PAD, 9 + 2 * PAD, 6 + 2 * PAD)
    np.testing.assert_allclose(g.face_position(1, PAD, PAD, PAD), [g.hx / 2, 0.0, g.hz / 2])
    with pytest.raises(ValueError, match="cell size"):
        mac_grid(LO, HI, 0.0)


def test_counting_sort_groups_particles_by_cell_in_particle_order(rng):
    g = mac_grid(LO, HI, 0.05)
    pos = _particles(rng)
    order, start = _sorted(pos, g)
    assert sorted(order.tolist()) == list(range(pos.shape[1]))
    cell = lambda p: (  # noqa: E731
        (int(pos[2, p] / g.hz) * g.ny + int(pos[1, p] / g.hy)) * g.nx + int(pos[0, p] / g.hx)
    )
    for c in range(g.n_cells):
        members = order[start[c] : start[c + 1]].tolist()
        assert all(cell(p) == c for p in members) and members == sorted(members)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_p2g_matches_a_brute_force_of_the_formula(rng, axis):
    g = mac_grid(LO, HI, 0.05)
    pos, start = _sorted_particles(rng, 150, g)
    vel = rng.normal(0, 1, pos.shape[1])
    aff = rng.normal(0, 3, (3, pos.shape[1]))
    mass = 0.7
    u = np.zeros(g.face_shape(axis))
    m = np.zeros_like(u)
    p2g(axis, pos, vel, aff, mass, start, g, u, m)

    nodes = _faces(g, axis)
    off = np.full(3, 0.5)
    off[axis] = 0.0
    h = np.array([g.hx, g.hy, g.hz])
    m_ref = np.zeros_like(m)
    mu_ref = np.zeros_like(u)
    for p in range(pos.shape[1]):
        s = (pos[:, p] - LO) / h - off
        ws = [_bspline(float(c)) for c in s]
        for i, wi in ws[0].items():
            for j, wj in ws[1].items():
                for k, wk in ws[2].items():
                    q = (i + PAD, j + PAD, k + PAD)
                    w = wi * wj * wk * mass
                    m_ref[q] += w
                    mu_ref[q] += w * (vel[p] + aff[:, p] @ (nodes[q] - pos[:, p]))
    assert (m_ref > 0).sum() > 100
    np.testing.assert_allclose(m, m_ref, rtol=1e-12, atol=1e-14)
    u_ref = np.divide(mu_ref, m_ref, out=np.zeros_like(mu_ref), where=m_ref > 0)
    np.testing.assert_allclose(u, u_ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_weights_sum_to_one_and_reproduce_linear_fields(rng, axis):
    # g2p of u = 1 is sum_i w_ip = 1, and sum_i w_ip (x_i - x_p) = 0, for particles anywhere
    # in the box, on its walls too
    g = mac_grid(LO, HI, 0.04)
    pos = _particles(rng)
    pos[:, :3] = np.array([LO, HI, [0.0, 0.3, 0.1]]).T  # corners and a wall
    u = np.ones(g.face_shape(axis))
    vel = np.zeros(pos.shape[1])
    aff = np.zeros((3, pos.shape[1]))
    g2p(axis, pos, u, g, vel, aff)
    np.testing.assert_allclose(vel, 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(aff, 0.0, rtol=0, atol=1e-10)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_apic_carries_an_affine_field_to_the_particles_and_back_exactly(rng, axis):
    # the defining property of APIC (Jiang et al. 2015): u(x) = u0 + G x on the grid gives
    # every particle v = u(x_p) and c = G, and those particles give back u(x_i) at every
    # node they reach
    g = mac_grid(LO, HI, 0.05)
    pos, start = _sorted_particles(rng, 3000, g)
    u0, grad = 0.3, np.array([1.5, -2.0, 0.7])
    field = u0 + _faces(g, axis) @ grad
    vel = np.zeros(pos.shape[1])
    aff = np.zeros((3, pos.shape[1]))
    g2p(axis, pos, field, g, vel, aff)
    np.testing.assert_allclose(vel, u0 + pos.T @ grad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(aff, np.broadcast_to(grad[:, None], aff.shape), atol=1e-9)
    u = np.zeros_like(field)
    m = np.zeros_like(field)
    p2g(axis, pos, vel, aff, 0.01, start, g, u, m)
    reached = m > 0
    assert reached.sum() > 0.5 * reached.size
    np.testing.assert_allclose(u[reached], field[reached], rtol=0, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_p2g_keeps_linear_momentum(rng, axis):
    # sum_i m_i u_i = sum_p m (v_p + c_p . sum_i w_ip (x_i - x_p)) = sum_p m v_p
    g = mac_grid(LO, HI, 0.05)
    pos, start = _sorted_particles(rng, 2000, g)
    vel = rng.normal(0, 1, pos.shape[1])
    aff = rng.normal(0, 5, (3, pos.shape[1]))
    u = np.zeros(g.face_shape(axis))
    m = np.zeros_like(u)
    p2g(axis, pos, vel, aff, 0.02, start, g, u, m)
    assert (m * u).sum() == pytest.approx(0.02 * vel.sum(), rel=1e-11, abs=1e-12)
    assert m.sum() == pytest.approx(0.02 * pos.shape[1], rel=1e-12)


def test_the_gather_is_the_same_bit_for_bit_on_one_thread(rng):
    g = mac_grid(LO, HI, 0.03)
    pos, start = _sorted_particles(rng, 5000, g)
    vel = rng.normal(0, 1, pos.shape[1])
    aff = rng.normal(0, 5, (3, pos.shape[1]))
    results = []
    threads = numba.get_num_threads()
    try:
        for t in (threads, 1):
            numba.set_num_threads(t)
            u = np.zeros(g.face_shape(0))
            m = np.zeros_like(u)
            p2g(0, pos, vel, aff, 0.02, start, g, u, m)
            results.append((u, m))
    finally:
        numba.set_num_threads(threads)
    assert np.array_equal(results[0][0], results[1][0])
    assert np.array_equal(results[0][1], results[1][1])


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_the_serial_scatter_gives_the_gathers_bits(rng, axis):
    # both sum each node's particles in slot order with the same arithmetic
    from hybridfluid.solver.flip.numba import p2g_scatter

    g = mac_grid(LO, HI, 0.03)
    pos, start = _sorted_particles(rng, 4000, g)
    vel = rng.normal(0, 1, pos.shape[1])
    aff = rng.normal(0, 5, (3, pos.shape[1]))
    u, m = np.zeros(g.face_shape(axis)), np.zeros(g.face_shape(axis))
    p2g(axis, pos, vel, aff, 0.02, start, g, u, m)
    u2, m2 = np.full_like(u, np.nan), np.full_like(m, np.nan)
    p2g_scatter(axis, pos, vel, aff, 0.02, g, u2, m2)
    assert np.array_equal(m, m2) and np.array_equal(u, u2)


def test_the_three_components_at_once_give_the_same_bits(rng):
    from hybridfluid.solver.flip.numba import p2g_all, p2g_scatter

    g = mac_grid(LO, HI, 0.03)
    pos, _ = _sorted_particles(rng, 3000, g)
    vel = rng.normal(0, 1, (3, pos.shape[1]))
    aff = rng.normal(0, 5, (3, 3, pos.shape[1]))
    us = [np.zeros(g.face_shape(a)) for a in range(3)]
    ms = [np.zeros(g.face_shape(a)) for a in range(3)]
    p2g_all(pos, vel, aff, 0.02, g, *us, *ms)
    for a in range(3):
        u, m = np.zeros(g.face_shape(a)), np.zeros(g.face_shape(a))
        p2g_scatter(
            a, pos, np.ascontiguousarray(vel[a]), np.ascontiguousarray(aff[a]), 0.02, g, u, m
        )
        assert np.array_equal(u, us[a]) and np.array_equal(m, ms[a])


@pytest.mark.parametrize("hi", [(0.4, 0.3, 0.2), (0.3, 0.12, 0.4)])
@pytest.mark.parametrize("slabs", [1, 2, 3, 5, 40])
def test_the_slabs_of_the_parallel_scatter_change_no_bit(rng, hi, slabs):
    # every slab scatters each particle that reaches its nodes, in slot order: the nodes
    # sum in the serial scatter's order for any slab count (y slabs, then z slabs; most of
    # the particles in a corner, so some slabs are empty and others crowded; some on the
    # walls and a little outside the box, where the edge cells count them)
    from hybridfluid.solver.flip.numba import _p2g_slabs, p2g_scatter

    g = mac_grid(LO, hi, 0.03)
    x = rng.uniform(LO, hi, (3000, 3))
    x[:2000] *= 0.3
    x[2000:2100, 1] = hi[1]
    x[2100:2200, 2] = 0.0
    x[2200:2300] += rng.uniform(-0.4, 0.4, (100, 3)) * 0.03
    x[2300:2400] = rng.uniform(np.array(hi) - 0.01, np.array(hi) + 0.01, (100, 3))
    pos = np.ascontiguousarray(x.T)
    order, _ = _sorted(pos, g)
    pos = np.ascontiguousarray(pos[:, order])
    vel = rng.normal(0, 1, (3, pos.shape[1]))
    aff = rng.normal(0, 5, (3, 3, pos.shape[1]))
    us = [np.full(g.face_shape(a), np.nan) for a in range(3)]
    ms = [np.full(g.face_shape(a), np.nan) for a in range(3)]
    _p2g_slabs(pos, vel, aff, 0.02, g, *us, *ms, slabs)
    for a in range(3):
        u, m = np.zeros(g.face_shape(a)), np.zeros(g.face_shape(a))
        p2g_scatter(
            a, pos, np.ascontiguousarray(vel[a]), np.ascontiguousarray(aff[a]), 0.02, g, u, m
        )
        assert np.array_equal(u, us[a]) and np.array_equal(m, ms[a])
        assert m.sum() == pytest.approx(0.02 * pos.shape[1], rel=1e-12)
