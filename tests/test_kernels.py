"""Level 1: kernel properties, and the compiled loops against the NumPy reference kernels."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from conftest import binned_backend
from hybridfluid import kernels as K  # noqa: N812 (K for kernel, as in the papers)
from hybridfluid.solver.wcsph import consts as nk
from hybridfluid.solver.wcsph.numba import Stages as WCSPHStages

H = 0.1
SCALAR_KERNELS = [K.w_poly6, K.w_spiky, K.w_viscosity]


@pytest.mark.parametrize("w", SCALAR_KERNELS, ids=lambda f: f.__name__)
@pytest.mark.parametrize("h", [0.01, 0.1, 2.0])
def test_kernel_integrates_to_one(w, h):
    # integral over the support of W(r) 4 pi r^2 dr == 1 (the 3D normalisation)
    val, _ = integrate.quad(lambda r: float(w(r, h)) * 4 * math.pi * r * r, 0.0, h, limit=200)
    assert val == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize("w", SCALAR_KERNELS, ids=lambda f: f.__name__)
def test_compact_support_and_positive_inside(w):
    r = np.linspace(0.0, 3 * H, 301)
    vals = w(r, H)
    assert np.all(vals[r >= H] == 0.0)
    inside = (r > 0) & (r < H * 0.999)
    assert np.all(vals[inside] > 0.0)


def test_poly6_is_fed_the_distance_not_its_square():
    r = 0.5 * H
    assert K.w_poly6(r, H) == pytest.approx(K.poly6_coefficient(H) * (H * H - r * r) ** 3)


def test_spiky_gradient_matches_finite_difference_and_points_inward():
    rng = np.random.default_rng(0)
    for _ in range(20):
        r_vec = rng.uniform(-H, H, 3) * 0.55
        grad = K.grad_w_spiky(r_vec, H)
        eps = 1e-7
        fd = np.array(
            [
                (
                    K.w_spiky(np.linalg.norm(r_vec + eps * e), H)
                    - K.w_spiky(np.linalg.norm(r_vec - eps * e), H)
                )
                / (2 * eps)
                for e in np.eye(3)
            ]
        )
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-3)
        # the kernel falls off with distance: its gradient points back towards the centre
        assert np.dot(grad, r_vec) < 0


def test_spiky_gradient_is_antisymmetric_and_zero_outside():
    rng = np.random.default_rng(1)
    r_vec = rng.uniform(-H, H, (50, 3)) * 0.5
    np.testing.assert_array_equal(K.grad_w_spiky(-r_vec, H), -K.grad_w_spiky(r_vec, H))
    far = np.array([[H, 0, 0], [0, 2 * H, 0], [H, H, H]])
    assert np.all(K.grad_w_spiky(far, H) == 0.0)
    assert np.all(K.grad_w_spiky(np.zeros((1, 3)), H) == 0.0)


def test_viscosity_laplacian_matches_the_kernel():
    # radial Laplacian: W'' + 2 W' / r, by central differences
    for r in np.linspace(0.1 * H, 0.9 * H, 9):
        e = 1e-5 * H
        w0, wp, wm = (float(K.w_viscosity(x, H)) for x in (r, r + e, r - e))
        lap = (wp - 2 * w0 + wm) / e**2 + 2 / r * (wp - wm) / (2 * e)
        assert float(K.lap_w_viscosity(r, H)) == pytest.approx(lap, rel=1e-4)
        assert float(K.lap_w_viscosity(r, H)) > 0


def test_lattice_kernel_sum_approximates_number_density():
    s = 0.01
    total = K.lattice_kernel_sum(s, 2 * s)
    assert total * s**3 == pytest.approx(1.0, rel=0.05)


def _random_fluid(rng, n=600, box=0.2, h=0.03):
    x = rng.uniform(0.02, box - 0.02, (n, 3))
    v = rng.normal(0, 0.5, (n, 3))
    return x, v, h, [0, 0, 0], [box, box, box]


def test_compiled_density_equals_reference_kernel(rng):
    x, v, h, lo, hi = _random_fluid(rng)
    m = 0.002
    b, _ = binned_backend(x, v, h, lo, hi)
    WCSPHStages(b).density(
        nk.DensityConsts(inv_h2=1 / h**2, m_poly6=m * K.poly6_coefficient(h) * h**6)
    )
    xs = b.cur.pos.T
    r = np.linalg.norm(xs[:, None] - xs[None, :], axis=-1)
    ref = m * K.w_poly6(r, h).sum(axis=1)
    np.testing.assert_allclose(b.rho, ref, rtol=1e-10)
    np.testing.assert_allclose(b.inv_rho, 1 / ref, rtol=1e-10)


def test_compiled_forces_equal_reference_formula(rng):
    x, v, h, lo, hi = _random_fluid(rng)
    m, mu, g = 0.002, 0.3, (0.0, -9.81, 0.5)
    b, _ = binned_backend(x, v, h, lo, hi)
    WCSPHStages(b).density(
        nk.DensityConsts(inv_h2=1 / h**2, m_poly6=m * K.poly6_coefficient(h) * h**6)
    )
    b.pressure("tait", float(b.rho.mean()), 5000.0, False)  # pressures of both signs
    c = nk.ForceConsts(
        inv_h2=1 / h**2,
        r_min2=1e-12,
        m_spiky=m * K.spiky_gradient_coefficient(h) * h,
        mu_m_visc=mu * m * K.viscosity_laplacian_coefficient(h) * h,
        gx=g[0],
        gy=g[1],
        gz=g[2],
    )
    WCSPHStages(b).forces(c)
    xs, vs, rho, p = b.cur.pos.T, b.cur.vel.T, b.rho, b.p
    x_ij = xs[:, None, :] - xs[None, :, :]
    grad = K.grad_w_spiky(x_ij, h)
    lap = K.lap_w_viscosity(np.linalg.norm(x_ij, axis=-1), h)
    a_p = -(m * (p[:, None] / rho[:, None] ** 2 + p[None, :] / rho[None, :] ** 2))[..., None] * grad
    f_v = mu * (m / rho[None, :] * lap)[..., None] * (vs[None, :, :] - vs[:, None, :])
    ref = a_p.sum(1) + f_v.sum(1) / rho[:, None] + np.array(g)
    np.testing.assert_allclose(b.acc.T, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
