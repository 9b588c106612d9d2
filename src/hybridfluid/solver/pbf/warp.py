"""The Warp backend's kernels of Position Based Fluids (Macklin & Müller 2013): the formulas
of :mod:`.numba`, one thread per particle, in the same precision (float32 neighbour
sums; float64 where the Numba loops mix in the walls' float64 terms).

x* is binned once per substep and every projection pass scans the same cells (their
candidate slots fixed by the binning, distances recomputed from the current x*), as the
Numba kernels do. Jacobi throughout: each pass reads one array and writes another.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ...backends.warp_kernels import Grid, Walls, fill, struct_of, wall_fraction_gradient
from .consts import PBFConsts

__all__ = ["Stages"]

wp.set_module_options({"enable_backward": False})


PBFStruct = struct_of(PBFConsts, __name__)


@wp.func
def contact_lo(c: PBFStruct) -> wp.vec3:
    """The low corner of the contact box (the box shrunk by half a spacing)."""
    return wp.vec3(c.lo_x, c.lo_y, c.lo_z)


@wp.func
def contact_hi(c: PBFStruct) -> wp.vec3:
    """The high corner of the contact box."""
    return wp.vec3(c.hi_x, c.hi_y, c.hi_z)


@wp.func
def clamp3(x: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> wp.vec3:
    return wp.vec3(
        wp.min(wp.max(x[0], lo[0]), hi[0]),
        wp.min(wp.max(x[1], lo[1]), hi[1]),
        wp.min(wp.max(x[2], lo[2]), hi[2]),
    )


@wp.func
def clamp64(x: wp.float64, lo: wp.float32, hi: wp.float32) -> wp.float64:
    return wp.min(wp.max(x, wp.float64(lo)), wp.float64(hi))


@wp.kernel
def pbf_predict(
    pos: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    dt: wp.float32,
    c: PBFStruct,
    xs: wp.array(dtype=wp.vec3),
):
    """x*_i = x_i + dt (v_i + dt g), clamped into the contact box."""
    i = wp.tid()
    dg = dt * wp.vec3(c.gx, c.gy, c.gz)
    xs[i] = clamp3(pos[i] + dt * (vel[i] + dg), contact_lo(c), contact_hi(c))


@wp.kernel
def gather_pbf(
    keys: wp.array(dtype=wp.int32),
    vals: wp.array(dtype=wp.int32),
    row_of: wp.array(dtype=wp.int32),
    src_pos: wp.array(dtype=wp.vec3),
    src_xs: wp.array(dtype=wp.vec3),
    c: PBFStruct,
    dst_pos: wp.array(dtype=wp.vec3),
    dst_ids: wp.array(dtype=wp.int32),
    dst_xs: wp.array(dtype=wp.vec3),
    cell: wp.array(dtype=wp.int32),
):
    """dst[s] = src[row of slot s] for the start positions (clamped into the contact box,
    :func:`.numba.gather_pbf`), x* and the ids; also the slot's cell."""
    s = wp.tid()
    i = vals[s]
    k = row_of[i]
    dst_pos[s] = clamp3(src_pos[k], contact_lo(c), contact_hi(c))
    dst_xs[s] = src_xs[k]
    dst_ids[s] = i
    cell[s] = keys[s]


@wp.kernel
def pbf_lambda(
    xs: wp.array(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    c: PBFStruct,
    w: Walls,
    first: wp.int32,
    rho: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
    lam: wp.array(dtype=wp.float32),
    lam_sum: wp.array(dtype=wp.float32),
):
    """rho_i (poly6 + walls), C_i = max(rho_i/rho0 - 1, 0),
    lambda_i = -C_i / (|grad_i C_i|^2 + sum_j |grad_j C_i|^2 + eps) (Macklin & Müller 2013,
    eqs. 1, 9, 11; :func:`.numba.pbf_lambda`); lam_sum = lambda on the ``first`` pass,
    += lambda after."""
    i = wp.tid()
    r_min2_m2 = c.r_min2 / c.inv_h2  # the r^2/h^2 offset in m^2
    xi = xs[i]
    ci = cell[i]
    nxy = g.nx * g.ny
    sw = wp.float32(0.0)
    gs = wp.vec3(0.0)
    g2 = wp.float32(0.0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            row = ci + dz * nxy + dy * g.nx
            for j in range(start[row - 1], start[row + 2]):
                x_ij = xi - xs[j]
                rr = wp.dot(x_ij, x_ij)
                s2 = (rr + r_min2_m2) * c.inv_h2
                if s2 < 1.0:
                    inv_s = 1.0 / wp.sqrt(s2)
                    q = wp.max(1.0 - s2 * inv_s, 0.0)  # 1 - r/h
                    qp = 1.0 - s2
                    sw += qp * qp * qp
                    t = q * q * inv_s
                    gs += t * x_ij
                    g2 += t * t * rr  # r^2, not the padded s^2: the own term is exactly 0
    wg = wall_fraction_gradient(xi, w)
    r = wp.float64(c.m_poly6 * sw) + wp.float64(c.rho0) * wg[0]
    con = wp.max(r * wp.float64(c.inv_rho0) - wp.float64(1.0), wp.float64(0.0))
    # grad_i C_i: the neighbours' part (gradW_ij = -k_grad t x_ij) and the walls'
    cx = wg[1] - wp.float64(c.k_grad * gs[0])
    cy = wg[2] - wp.float64(c.k_grad * gs[1])
    cz = wg[3] - wp.float64(c.k_grad * gs[2])
    k2 = c.k_grad * c.k_grad
    den = cx * cx + cy * cy + cz * cz + wp.float64(k2 * g2) + wp.float64(c.eps)
    lam_i = -con / den
    rho[i] = wp.float32(r)
    inv_rho[i] = wp.float32(wp.float64(1.0) / r)
    lam[i] = wp.float32(lam_i)
    if first != 0:
        lam_sum[i] = wp.float32(lam_i)
    else:
        lam_sum[i] = wp.float32(wp.float64(lam_sum[i]) + lam_i)


@wp.kernel
def pbf_delta(
    xs: wp.array(dtype=wp.vec3),
    lam: wp.array(dtype=wp.float32),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    c: PBFStruct,
    w: Walls,
    inv_dt: wp.float32,
    last: wp.int32,
    xs_out: wp.array(dtype=wp.vec3),
    pos_old: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
):
    """delta_p_i = m/rho0 sum_j (lambda_i + lambda_j + s_corr_ij) gradW_spiky_ij
    + lambda_i grad rho_wall / rho0 (eqs. 12-14; :func:`.numba.pbf_delta`), capped at
    ``max_move``; x*_i + delta_p_i, clamped into the box, to ``xs_out``; on the ``last``
    pass also v_i = (x*_i - x_i) / dt."""
    i = wp.tid()
    r_min2_m2 = c.r_min2 / c.inv_h2  # the r^2/h^2 offset in m^2
    xi = xs[i]
    li = lam[i]
    ci = cell[i]
    nxy = g.nx * g.ny
    ps = wp.vec3(0.0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            row = ci + dz * nxy + dy * g.nx
            for j in range(start[row - 1], start[row + 2]):
                x_ij = xi - xs[j]
                s2 = (wp.dot(x_ij, x_ij) + r_min2_m2) * c.inv_h2
                if s2 < 1.0:
                    inv_s = 1.0 / wp.sqrt(s2)
                    q = wp.max(1.0 - s2 * inv_s, 0.0)
                    qp = 1.0 - s2
                    # s_corr_ij = -s_corr_k (W_ij / W(dq h))^n, the power by the bits of n
                    a1 = qp * qp * qp * c.inv_w_dq
                    a2 = a1 * a1
                    a4 = a2 * a2
                    an = wp.float32(1.0)
                    if c.n_bit0 > 0.0:
                        an = an * a1
                    if c.n_bit1 > 0.0:
                        an = an * a2
                    if c.n_bit2 > 0.0:
                        an = an * a4
                    if c.n_bit3 > 0.0:
                        an = an * (a4 * a4)
                    ps += ((li + lam[j] - c.s_corr_k * an) * q * q * inv_s) * x_ij
    wg = wall_fraction_gradient(xi, w)
    l64 = wp.float64(li)
    dx = l64 * wg[1] - wp.float64(c.k_grad * ps[0])
    dy_ = l64 * wg[2] - wp.float64(c.k_grad * ps[1])
    dz_ = l64 * wg[3] - wp.float64(c.k_grad * ps[2])
    move2 = dx * dx + dy_ * dy_ + dz_ * dz_
    if move2 > wp.float64(c.max_move * c.max_move):
        # Jacobi applies every constraint's full correction at once; where many push one
        # particle the same way (a one-sided, compressed clump) their sum is far too large
        shrink = wp.float64(c.max_move) / wp.sqrt(move2)
        dx = dx * shrink
        dy_ = dy_ * shrink
        dz_ = dz_ * shrink
    nx = clamp64(wp.float64(xi[0]) + dx, c.lo_x, c.hi_x)
    ny = clamp64(wp.float64(xi[1]) + dy_, c.lo_y, c.hi_y)
    nz = clamp64(wp.float64(xi[2]) + dz_, c.lo_z, c.hi_z)
    xs_out[i] = wp.vec3(wp.float32(nx), wp.float32(ny), wp.float32(nz))
    if last != 0:
        x0 = pos_old[i]
        idt = wp.float64(inv_dt)
        vel[i] = wp.vec3(
            wp.float32((nx - wp.float64(x0[0])) * idt),
            wp.float32((ny - wp.float64(x0[1])) * idt),
            wp.float32((nz - wp.float64(x0[2])) * idt),
        )


@wp.kernel
def pbf_xsph(
    xs: wp.array(dtype=wp.vec3),
    vel: wp.array(dtype=wp.vec3),
    inv_rho: wp.array(dtype=wp.float32),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    c: PBFStruct,
    k_x: wp.float32,
    w: Walls,
    vort: wp.int32,
    vel_out: wp.array(dtype=wp.vec3),
    rho_out: wp.array(dtype=wp.float32),
    omega: wp.array(dtype=wp.vec3),
    omega_mag: wp.array(dtype=wp.float32),
):
    """XSPH v_i += c sum_j m (1/rho_i + 1/rho_j)/2 (v_j - v_i) W_poly6_ij (eq. 17 with the
    symmetric mean of 1/rho) into ``vel_out`` (``k_x`` = c m_poly6 / 2); the density at the
    final positions into ``rho_out``; with ``vort``, omega_i = sum_j m/rho_j (v_j - v_i) x
    gradW_spiky_ji (eq. 15) and |omega_i| (:func:`.numba.pbf_xsph`)."""
    i = wp.tid()
    r_min2_m2 = c.r_min2 / c.inv_h2  # the r^2/h^2 offset in m^2
    xi = xs[i]
    vi = vel[i]
    iri = inv_rho[i]
    ci = cell[i]
    nxy = g.nx * g.ny
    sw = wp.float32(0.0)
    fs = wp.vec3(0.0)
    om = wp.vec3(0.0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            row = ci + dz * nxy + dy * g.nx
            for j in range(start[row - 1], start[row + 2]):
                x_ij = xi - xs[j]
                rr = wp.dot(x_ij, x_ij)
                if vort != 0:
                    # the vorticity's loop pads r^2 as the gradient does (the Numba twin)
                    s2 = (rr + r_min2_m2) * c.inv_h2
                    if s2 < 1.0:
                        qp = 1.0 - s2
                        wij = qp * qp * qp
                        sw += wij
                        u = vel[j] - vi
                        irj = inv_rho[j]
                        fs += (wij * (iri + irj)) * u
                        inv_s = 1.0 / wp.sqrt(s2)
                        q = wp.max(1.0 - s2 * inv_s, 0.0)
                        om += (irj * q * q * inv_s) * wp.cross(u, x_ij)
                else:
                    s2 = rr * c.inv_h2
                    if s2 < 1.0:
                        qp = 1.0 - s2
                        wij = qp * qp * qp
                        sw += wij
                        fs += (wij * (iri + inv_rho[j])) * (vel[j] - vi)
    if vort != 0:
        omega[i] = c.m_grad * om
        omega_mag[i] = c.m_grad * wp.sqrt(wp.dot(om, om))
    vel_out[i] = vi + k_x * fs
    wg = wall_fraction_gradient(xi, w)
    rho_out[i] = wp.float32(wp.float64(c.m_poly6 * sw) + wp.float64(c.rho0) * wg[0])


@wp.kernel
def pbf_vorticity(
    xs: wp.array(dtype=wp.vec3),
    omega: wp.array(dtype=wp.vec3),
    omega_mag: wp.array(dtype=wp.float32),
    inv_rho: wp.array(dtype=wp.float32),
    start: wp.array(dtype=wp.int32),
    cell: wp.array(dtype=wp.int32),
    g: Grid,
    c: PBFStruct,
    dt_eps: wp.float32,
    vel: wp.array(dtype=wp.vec3),
):
    """Vorticity confinement (eq. 16; Fedkiw et al. 2001): v_i += dt epsilon (N_i x omega_i),
    N = eta/|eta|, eta = grad |omega| (:func:`.numba.pbf_vorticity`)."""
    i = wp.tid()
    r_min2_m2 = c.r_min2 / c.inv_h2  # the r^2/h^2 offset in m^2
    xi = xs[i]
    oi = omega_mag[i]
    ci = cell[i]
    nxy = g.nx * g.ny
    e = wp.vec3(0.0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            row = ci + dz * nxy + dy * g.nx
            for j in range(start[row - 1], start[row + 2]):
                x_ij = xi - xs[j]
                s2 = (wp.dot(x_ij, x_ij) + r_min2_m2) * c.inv_h2
                if s2 < 1.0:
                    inv_s = 1.0 / wp.sqrt(s2)
                    q = wp.max(1.0 - s2 * inv_s, 0.0)
                    e += (inv_rho[j] * (omega_mag[j] - oi) * q * q * inv_s) * x_ij
    norm = wp.sqrt(wp.dot(e, e))
    if norm > 0.0:
        # gradW_ij = -k t x_ij: eta points along -e, only its direction matters
        nv = -e / norm
        vel[i] = vel[i] + dt_eps * wp.cross(nv, omega[i])


@wp.kernel
def scale(src: wp.array(dtype=wp.float32), k: wp.float32, dst: wp.array(dtype=wp.float32)):
    """dst = k src (the PBF pressure from the summed lambdas)."""
    i = wp.tid()
    dst[i] = src[i] * k


class _Buffers:
    """The PBF step's work arrays (sorted order): x* and its Jacobi twin, x* in the source
    order (to sort by), lambda and its sum over the passes, the XSPH output, the final
    density, the vorticity."""

    def __init__(self, n: int, device) -> None:
        def z(dtype):
            return wp.zeros(n, dtype=dtype, device=device)

        self.xs = z(wp.vec3)
        self.xs2 = z(wp.vec3)
        self.xs_src = z(wp.vec3)
        self.vel2 = z(wp.vec3)
        self.lam = z(wp.float32)
        self.lam_sum = z(wp.float32)
        self.rho2 = z(wp.float32)
        self.omega = z(wp.vec3)
        self.omega_mag = z(wp.float32)


class Stages:
    """PBF's stages over a :class:`~hybridfluid.backends.warp_backend.WarpBackend`'s sorted
    buffers, with the PBF step's own work arrays."""

    def __init__(self, backend) -> None:
        self.b = backend
        self.w = _Buffers(backend.n, backend.device)

    def predict_bin(self, dt: float, c, h: float, lo, hi) -> None:
        """Predict x* = x + dt (v + dt g), bin by x*, reorder (start positions to
        ``cur.pos``, x* to the projection's buffer)."""
        b = self.b
        w = self.w
        pc = b.cached("pbf", c, lambda: fill(PBFStruct, c))
        b.ensure_grid(h, lo, hi)
        src, dst = b.sort_source()
        b.launch(pbf_predict, b.n, [src.pos, src.vel, b.f(dt), pc, w.xs_src])
        b.sort_by_cell(w.xs_src, src.ids)
        b.launch(
            gather_pbf,
            b.n,
            [
                b.keys,
                b.vals,
                b.row_of,
                src.pos,
                w.xs_src,
                pc,
                dst.pos,
                dst.ids,
                w.xs,
                b.cell,
            ],
        )
        b.set_current(dst)

    def project(self, c, iterations: int, dt: float, lo, hi, h: float, spacing: float) -> None:
        """``iterations`` Jacobi projections of the density constraint on x*; the last also
        writes v = (x* - x) / dt into ``cur.vel``."""
        b = self.b
        w = self.w
        pc = b.cached("pbf", c, lambda: fill(PBFStruct, c))
        walls = b.walls(lo, hi, h, spacing)
        g = b.grid_struct
        inv_dt = b.f(1.0 / dt)
        for it in range(iterations):
            b.launch(
                pbf_lambda,
                b.n,
                [
                    w.xs,
                    b.start,
                    b.cell,
                    g,
                    pc,
                    walls,
                    int(it == 0),
                    b.rho,
                    b.inv_rho,
                    w.lam,
                    w.lam_sum,
                ],
            )
            b.launch(
                pbf_delta,
                b.n,
                [
                    w.xs,
                    w.lam,
                    b.start,
                    b.cell,
                    g,
                    pc,
                    walls,
                    inv_dt,
                    int(it == iterations - 1),
                    w.xs2,
                    b.cur.pos,
                    b.cur.vel,
                ],
            )
            w.xs, w.xs2 = w.xs2, w.xs

    def velocity(
        self,
        c,
        xsph_c: float,
        vorticity_epsilon: float,
        dt: float,
        lo,
        hi,
        h: float,
        spacing: float,
    ) -> None:
        """XSPH and (if epsilon > 0) vorticity confinement on the new velocities; the
        density at the final positions; then x = x*."""
        b = self.b
        w = self.w
        pc = b.cached("pbf", c, lambda: fill(PBFStruct, c))
        walls = b.walls(lo, hi, h, spacing)
        g = b.grid_struct
        vort = vorticity_epsilon > 0.0
        k_x = b.f(xsph_c) * np.float32(0.5) * np.float32(c.m_poly6)
        cur = b.cur
        b.launch(
            pbf_xsph,
            b.n,
            [
                w.xs,
                cur.vel,
                b.inv_rho,
                b.start,
                b.cell,
                g,
                pc,
                k_x,
                walls,
                int(vort),
                w.vel2,
                w.rho2,
                w.omega,
                w.omega_mag,
            ],
        )
        if vort:
            b.launch(
                pbf_vorticity,
                b.n,
                [
                    w.xs,
                    w.omega,
                    w.omega_mag,
                    b.inv_rho,
                    b.start,
                    b.cell,
                    g,
                    pc,
                    b.f(dt * vorticity_epsilon),
                    w.vel2,
                ],
            )
        cur.vel, w.vel2 = w.vel2, cur.vel
        cur.pos, w.xs = w.xs, cur.pos
        b.rho, w.rho2 = w.rho2, b.rho

    def pressure(self, rest_density: float, dt: float) -> None:
        """p_i = -rho0 sum_passes lambda_i / dt^2 (see the Numba backend)."""
        b = self.b
        k = b.f(-rest_density / (dt * dt))
        b.launch(scale, b.n, [self.w.lam_sum, k, b.p])
