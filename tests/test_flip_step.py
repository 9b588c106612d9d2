"""One FLIP/APIC substep end to end (issue 14, in progress): a blob in free fall falls as
the closed form says, a resting pool stays at rest, the result is the same bit for bit on
one thread."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from hybridfluid.solver.flip import mac_grid
from hybridfluid.solver.flip.step import substep

GRAVITY = (0.0, -9.81, 0.0)


def _lattice(lo, hi, spacing):
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi, strict=True)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), 0).reshape(3, -1)
    return np.ascontiguousarray(x)


def test_a_blob_in_free_fall_falls_as_the_closed_form_says():
    # a cube of fluid in air, far from the walls: the projection leaves a uniform velocity
    # alone, so after n steps v = n g dt and x = x0 + g dt^2 n (n + 1) / 2 (the velocity is
    # updated before the particles move through it)
    g = mac_grid([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.05)
    pos = _lattice([0.4, 0.6, 0.4], [0.6, 0.8, 0.6], 0.025)
    x0 = pos.copy()
    vel = np.zeros_like(pos)
    aff = np.zeros((3, 3, pos.shape[1]))
    n, dt = 10, 0.01
    for _ in range(n):
        report = substep(pos, vel, aff, 0.015, g, dt, GRAVITY, tol=1e-9, max_iter=200)
        assert report.converged
    np.testing.assert_allclose(vel[1], -9.81 * n * dt, rtol=1e-9)
    np.testing.assert_allclose(vel[[0, 2]], 0.0, atol=1e-9)
    np.testing.assert_allclose(pos[1] - x0[1], -9.81 * dt * dt * n * (n + 1) / 2, rtol=1e-8)
    np.testing.assert_allclose(aff, 0.0, atol=1e-7)


def test_a_resting_pool_stays_at_rest():
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.2], 0.02)
    pos = _lattice([0.0, 0.0, 0.0], [0.4, 0.16, 0.2], 0.01)  # 8 particles a cell
    x0 = pos.copy()
    vel = np.zeros_like(pos)
    aff = np.zeros((3, 3, pos.shape[1]))
    for _ in range(30):
        report = substep(pos, vel, aff, 1e-3, g, 1 / 120, GRAVITY, tol=1e-8, max_iter=300)
        assert report.converged
    rms = float(np.sqrt((vel**2).sum(axis=0).mean()))
    moved = float(np.abs(pos - x0).max())
    print(
        f"resting pool, {pos.shape[1]} particles, 30 steps of 1/120 s: "
        f"velocity RMS {1e3 * rms:.3g} mm/s, largest displacement {1e3 * moved:.3g} mm"
    )
    # measured: 7e-12 m/s and 7e-12 m (the surface on a cell face: hydrostatic to rounding)
    assert rms < 1e-6 and moved < 1e-6


def test_a_substep_is_the_same_bit_for_bit_on_one_thread():
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.2], 0.02)
    rng = np.random.default_rng(7)
    pos0 = _lattice([0.0, 0.0, 0.0], [0.2, 0.3, 0.2], 0.01)
    vel0 = rng.normal(0.0, 0.3, pos0.shape)
    out = []
    threads = numba.get_num_threads()
    try:
        for t in (threads, 1):
            numba.set_num_threads(t)
            pos, vel = pos0.copy(), vel0.copy()
            aff = np.zeros((3, 3, pos.shape[1]))
            for _ in range(3):
                substep(pos, vel, aff, 1e-3, g, 1 / 120, GRAVITY, tol=1e-8, max_iter=300)
            out.append((pos, vel, aff))
    finally:
        numba.set_num_threads(threads)
    for a, b in zip(out[0], out[1], strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("bad", [{"tol": 1e-14, "max_iter": 2}])
def test_a_substep_reports_a_solve_that_did_not_converge(bad):
    g = mac_grid([0.0, 0.0, 0.0], [0.4, 0.4, 0.2], 0.02)
    pos = _lattice([0.0, 0.0, 0.0], [0.4, 0.2, 0.2], 0.01)
    vel = np.zeros_like(pos)
    vel[0] = np.sin(40 * pos[1])
    aff = np.zeros((3, 3, pos.shape[1]))
    report = substep(pos, vel, aff, 1e-3, g, 1 / 120, GRAVITY, **bad)
    assert not report.converged and report.iterations == 2
