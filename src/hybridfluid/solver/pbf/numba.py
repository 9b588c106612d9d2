"""The CPU kernels of Position Based Fluids (Macklin & Müller 2013, "Position Based Fluids",
ACM TOG 32(4)): prediction, the density-constraint projection, and the velocity update.

One substep (driven by :class:`hybridfluid.solver.pbf.PBF` through :class:`Stages`):

    v* = v + dt g;  x* = x + dt v*                                   (:func:`pbf_predict`)
    bin x* once: counting sort + reorder                 (:func:`gather_pbf`, then reused)
    pbf_iterations times, Jacobi:
        rho_i = sum_j m W_poly6(x*_i - x*_j) + rho_wall(x*_i)
        C_i = max(rho_i / rho0 - 1, 0)
        lambda_i = -C_i / (sum_k |grad_k C_i|^2 + eps)                 (:func:`pbf_lambda`)
        delta_p_i = m/rho0 sum_j (lambda_i + lambda_j + s_corr_ij) gradW_spiky_ij
                    + lambda_i grad rho_wall(x*_i) / rho0;  x*_i += delta_p_i, clamped to
                    the box                                            (:func:`pbf_delta`)
    v = (x* - x) / dt; XSPH; optional vorticity confinement; x = x*    (:func:`pbf_xsph`,
                                                                   :func:`pbf_vorticity`)

**Units.** rho is sum m W (kg/m^3), so grad_k C_i carries m/rho0: grad_i C_i =
m/rho0 sum_j gradW_ij + grad rho_wall / rho0, grad_j C_i = -m/rho0 gradW_ij; lambda is in
m^2 and delta_p in m (the paper's formulas with m = 1 omit the mass).

**Clamped constraint.** C_i >= 0 (a unilateral constraint, the usual choice at a free
surface): a particle with fewer neighbours than in the bulk reads low density for want of
them, and an unclamped C_i < 0 would pull it into the fluid (clumping, the tensile
instability). s_corr then adds a short-range repulsion that keeps surface particles apart.

**Walls.** Beyond each wall lies fluid at rest density (:mod:`.numba_walls`): its density is
part of rho_i, so wall-side particles are not pulled into the wall, and its gradient is part
of grad_i C_i: the projection pushes a compressed particle away from the wall (the wall
does not move). Contact is a clamp of the centres half a spacing inside the box (the
particle radius), which is also the guarantee that no particle leaves it.

**Neighbourhood reuse.** x* is binned once per substep and every projection pass re-scans
the same sorted cell windows (:mod:`.numba_kernels`: the per-thread window over a cell's
27-cell neighbourhood, slid along x, padded to multiples of 16), the distances recomputed
from the current x*. The candidates are fixed by the binning (a particle that moved into
range from outside the 27 cells during the iterations is missed, as with a list built once),
the cut-off at h is re-evaluated each pass. Why windows rather than an explicit neighbour
list built once per substep: measured at 20k particles (the dam break at t = 4 s, 2 threads;
167 candidates in the 27 cells and 29 neighbours within h per particle), a lambda pass over
a list of the neighbours (int32 rows, gathered loads) took 0.76 ms against 1.20 ms over the
windows, but building the list took 5.7 ms (a scan of the 27 cells with a branch per
candidate; 4.6 ms branch-free, on a loaded machine where the window pass took 1.6 ms): more
than the 4 or 5 passes of a step that could reuse it save. The windows' vector loop over
every candidate beats a compaction that cannot vectorise.

Jacobi throughout (every pass reads one array and writes another), each particle's sums in
window order: bit-identical results run to run and for any thread count.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ...backends.numba_kernels import (
    FASTMATH,
    N_BLOCKS,
    WINDOW_CAP,
    WINDOW_PAD,
    _grown,
    _slide_window,
)
from ...backends.numba_walls import wall_fraction_gradient
from ...walls import wall_record

__all__ = [
    "Stages",
    "gather_pbf",
    "pbf_delta",
    "pbf_lambda",
    "pbf_predict",
    "pbf_vorticity",
    "pbf_xsph",
]


@njit(cache=True, nogil=True, inline="always")
def _clamp(v, lo, hi):
    return min(max(v, lo), hi)


@njit(cache=True, nogil=True, parallel=True)
def pbf_predict(pos, vel, dt, c, xs):
    """x*_i = x_i + dt (v_i + dt g), clamped into the box (the velocity itself is not
    stored: v = (x* - x) / dt after the projection)."""
    n = pos.shape[1]
    dgx = dt * c.gx
    dgy = dt * c.gy
    dgz = dt * c.gz
    for i in prange(n):
        xs[0, i] = _clamp(pos[0, i] + dt * (vel[0, i] + dgx), c.lo_x, c.hi_x)
        xs[1, i] = _clamp(pos[1, i] + dt * (vel[1, i] + dgy), c.lo_y, c.hi_y)
        xs[2, i] = _clamp(pos[2, i] + dt * (vel[2, i] + dgz), c.lo_z, c.hi_z)


@njit(cache=True, nogil=True, parallel=True)
def gather_pbf(perm, src_pos, src_id, src_xs, c, dst_pos, dst_id, dst_xs):
    """dst[k] = src[perm[k]] for the start-of-step positions, the ids and x*. The start
    positions are clamped into the contact box as x* is: a particle that starts closer to a
    wall than its radius (a stretched initial lattice, a random fill) is moved out without
    the move counting as velocity in v = (x* - x) / dt (measured: 130 m/s over a 6e-6 s
    first step otherwise)."""
    n = perm.shape[0]
    for k in prange(n):
        i = perm[k]
        dst_pos[0, k] = _clamp(src_pos[0, i], c.lo_x, c.hi_x)
        dst_pos[1, k] = _clamp(src_pos[1, i], c.lo_y, c.hi_y)
        dst_pos[2, k] = _clamp(src_pos[2, i], c.lo_z, c.hi_z)
        for a in range(3):
            dst_xs[a, k] = src_xs[a, i]
        dst_id[k] = src_id[i]


# --- the projection --------------------------------------------------------------------------


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _lambda_window(b, w0, w1, xi, yi, zi, r_min2_m2, inv_h2):
    """Over window slots [w0, w1) (rows x, y, z), with s = r/h and t = (1 - s)_+^2 / s:
    (sum (1 - s^2)_+^3, sum t x_ij, sum t y_ij, sum t z_ij, sum t^2 r^2). The last is
    sum |gradW_ij|^2 up to the constant; r^2 rather than the padded s^2 makes the own term
    exactly 0."""
    bx, by, bz = b[0], b[1], b[2]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    sw = zero
    gx = zero
    gy = zero
    gz = zero
    g2 = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        rr = x_ij * x_ij + y_ij * y_ij + z_ij * z_ij
        s2 = (rr + r_min2_m2) * inv_h2
        inv_s = one / np.sqrt(s2)  # float32: rsqrtps + one Newton step (fastmath 'arcp')
        q = max(one - s2 * inv_s, zero)  # 1 - r/h, 0 outside the support
        qp = max(one - s2, zero)
        sw += qp * qp * qp
        t = q * q * inv_s
        gx += t * x_ij
        gy += t * y_ij
        gz += t * z_ij
        g2 += t * t * rr
    return sw, gx, gy, gz, g2


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def pbf_lambda(xs, start, cell, g, c, walls, rho, inv_rho, lam, lam_sum, first):
    """rho_i = sum_j m W_poly6 + rho_wall, C_i = max(rho_i/rho0 - 1, 0) and
    lambda_i = -C_i / (|grad_i C_i|^2 + sum_j |grad_j C_i|^2 + eps) (Macklin & Müller 2013,
    eqs. 1, 9, 11), with grad_i C_i = m/rho0 sum_j gradW_ij + grad rho_wall / rho0 and
    grad_j C_i = -m/rho0 gradW_ij. Writes rho, 1/rho, lambda; adds lambda to ``lam_sum``
    (set on the ``first`` pass of a step): its total over the passes is the pressure."""
    x = xs[0]
    y = xs[1]
    z = xs[2]
    n = x.shape[0]
    nx = g.nx
    nxy = g.nx * g.ny
    one = x.dtype.type(1)
    zero = x.dtype.type(0)
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    r_min2_m2 = c.r_min2 / c.inv_h2
    k2 = c.k_grad * c.k_grad
    n_blocks = N_BLOCKS
    for blk in prange(n_blocks):
        i = blk * n // n_blocks
        i_hi = (blk + 1) * n // n_blocks
        buf = np.empty((3, WINDOW_CAP), dtype=x.dtype)
        boff = np.zeros(nx + 1, dtype=np.int64)
        state = np.full(3, -1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide_window(
                buf, boff, state, ci, nx, nxy, start, x[i] + far, x, y, z, x, y, z, x, x
            ):
                buf = _grown(buf, boff[state[2]])
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                sw, gx, gy, gz, g2 = _lambda_window(
                    buf, w0, w1, x[k], y[k], z[k], r_min2_m2, c.inv_h2
                )
                w, wgx, wgy, wgz = wall_fraction_gradient(xs, k, walls)
                r = c.m_poly6 * sw + c.rho0 * w
                con = max(r * c.inv_rho0 - one, zero)
                # grad_i C_i: the neighbours' part (gradW_ij = -k_grad t x_ij) and the walls'
                cx = wgx - c.k_grad * gx
                cy = wgy - c.k_grad * gy
                cz = wgz - c.k_grad * gz
                lam_k = -con / (cx * cx + cy * cy + cz * cz + k2 * g2 + c.eps)
                rho[k] = r
                inv_rho[k] = one / r
                lam[k] = lam_k
                lam_sum[k] = lam_k if first else lam_sum[k] + lam_k
            i = i_end


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _delta_window(b, w0, w1, xi, yi, zi, li, r_min2_m2, inv_h2, s_corr_k, inv_w_dq, nb):
    """sum_j (lambda_i + lambda_j + s_corr_ij) t x_ij over window slots [w0, w1) (rows x, y,
    z, lambda), t = (1 - s)_+^2 / s, s_corr_ij = -s_corr_k (W_ij / W(dq h))^n."""
    bx, by, bz, bl = b[0], b[1], b[2], b[3]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    n0, n1, n2, n3 = nb
    px = zero
    py = zero
    pz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)
        q = max(one - s2 * inv_s, zero)
        qp = max(one - s2, zero)
        a1 = qp * qp * qp * inv_w_dq  # W(r) / W(dq h)
        a2 = a1 * a1
        a4 = a2 * a2
        an = (a1 if n0 else one) * (a2 if n1 else one) * (a4 if n2 else one)
        an *= (a4 * a4) if n3 else one
        t = (li + bl[j] - s_corr_k * an) * q * q * inv_s
        px += t * x_ij
        py += t * y_ij
        pz += t * z_ij
    return px, py, pz


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def pbf_delta(xs, lam, start, cell, g, c, walls, xs_out, pos_old, vel, inv_dt, last):
    """delta_p_i = m/rho0 sum_j (lambda_i + lambda_j + s_corr_ij) gradW_spiky_ij
    + lambda_i grad rho_wall / rho0 (Macklin & Müller 2013, eqs. 12-14), its length capped
    at ``max_move``; writes x*_i + delta_p_i, clamped into the box, to ``xs_out`` (Jacobi:
    ``xs`` is only read).
    On the ``last`` pass also v_i = (x*_i - x_i) / dt into ``vel``."""
    x = xs[0]
    y = xs[1]
    z = xs[2]
    n = x.shape[0]
    nx = g.nx
    nxy = g.nx * g.ny
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    r_min2_m2 = c.r_min2 / c.inv_h2
    nb = (c.n_bit0 > 0, c.n_bit1 > 0, c.n_bit2 > 0, c.n_bit3 > 0)
    max_move2 = c.max_move * c.max_move
    n_blocks = N_BLOCKS
    for blk in prange(n_blocks):
        i = blk * n // n_blocks
        i_hi = (blk + 1) * n // n_blocks
        buf = np.empty((4, WINDOW_CAP), dtype=x.dtype)
        boff = np.zeros(nx + 1, dtype=np.int64)
        state = np.full(3, -1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide_window(
                buf, boff, state, ci, nx, nxy, start, x[i] + far, x, y, z, lam, x, x, x, x
            ):
                buf = _grown(buf, boff[state[2]])
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                lk = lam[k]
                px, py, pz = _delta_window(
                    buf,
                    w0,
                    w1,
                    x[k],
                    y[k],
                    z[k],
                    lk,
                    r_min2_m2,
                    c.inv_h2,
                    c.s_corr_k,
                    c.inv_w_dq,
                    nb,
                )
                _, wgx, wgy, wgz = wall_fraction_gradient(xs, k, walls)
                dx = lk * wgx - c.k_grad * px
                dy = lk * wgy - c.k_grad * py
                dz = lk * wgz - c.k_grad * pz
                move2 = dx * dx + dy * dy + dz * dz
                if move2 > max_move2:
                    # Jacobi applies every constraint's full correction at once; where many
                    # push one particle the same way (a one-sided, strongly compressed
                    # clump) their sum is far too large: normal flow needs < 0.16 h a pass
                    shrink = c.max_move / np.sqrt(move2)
                    dx *= shrink
                    dy *= shrink
                    dz *= shrink
                nx_k = _clamp(x[k] + dx, c.lo_x, c.hi_x)
                ny_k = _clamp(y[k] + dy, c.lo_y, c.hi_y)
                nz_k = _clamp(z[k] + dz, c.lo_z, c.hi_z)
                xs_out[0, k] = nx_k
                xs_out[1, k] = ny_k
                xs_out[2, k] = nz_k
                if last:
                    vel[0, k] = (nx_k - pos_old[0, k]) * inv_dt
                    vel[1, k] = (ny_k - pos_old[1, k]) * inv_dt
                    vel[2, k] = (nz_k - pos_old[2, k]) * inv_dt
            i = i_end


# --- the velocity update --------------------------------------------------------------------


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _xsph_window(b, w0, w1, xi, yi, zi, vxi, vyi, vzi, iri, inv_h2):
    """Over window slots [w0, w1) (rows x, y, z, vx, vy, vz, -, 1/rho), w = (1 - s^2)_+^3:
    (sum w, sum w (1/rho_i + 1/rho_j) (v_j - v_i))."""
    bx, by, bz, bvx, bvy, bvz, bir = b[0], b[1], b[2], b[3], b[4], b[5], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    sw = zero
    fx = zero
    fy = zero
    fz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        qp = max(one - (x_ij * x_ij + y_ij * y_ij + z_ij * z_ij) * inv_h2, zero)
        w = qp * qp * qp
        sw += w
        sv = w * (iri + bir[j])
        fx += sv * (bvx[j] - vxi)
        fy += sv * (bvy[j] - vyi)
        fz += sv * (bvz[j] - vzi)
    return sw, fx, fy, fz


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _xsph_vort_window(b, w0, w1, xi, yi, zi, vxi, vyi, vzi, iri, r_min2_m2, inv_h2):
    """:func:`_xsph_window`'s sums, and sum (1/rho_j) t ((v_j - v_i) x x_ij),
    t = (1 - s)_+^2 / s: the vorticity up to its constant."""
    bx, by, bz, bvx, bvy, bvz, bir = b[0], b[1], b[2], b[3], b[4], b[5], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    sw = zero
    fx = zero
    fy = zero
    fz = zero
    ox = zero
    oy = zero
    oz = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        rr = x_ij * x_ij + y_ij * y_ij + z_ij * z_ij
        s2 = (rr + r_min2_m2) * inv_h2
        qp = max(one - s2, zero)
        w = qp * qp * qp
        sw += w
        sv = w * (iri + bir[j])
        ux = bvx[j] - vxi
        uy = bvy[j] - vyi
        uz = bvz[j] - vzi
        fx += sv * ux
        fy += sv * uy
        fz += sv * uz
        inv_s = one / np.sqrt(s2)
        q = max(one - s2 * inv_s, zero)
        t = bir[j] * q * q * inv_s
        ox += t * (uy * z_ij - uz * y_ij)
        oy += t * (uz * x_ij - ux * z_ij)
        oz += t * (ux * y_ij - uy * x_ij)
    return sw, fx, fy, fz, ox, oy, oz


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def pbf_xsph(
    xs,
    vel,
    inv_rho,
    start,
    cell,
    g,
    c,
    xsph_c,
    walls,
    vort,
    vel_out,
    rho_out,
    omega,
    omega_mag,
):
    """XSPH viscosity v_i += c sum_j m (1/rho_i + 1/rho_j)/2 (v_j - v_i) W_poly6_ij
    (Schechter & Bridson 2012 as in Macklin & Müller 2013, eq. 17, with the symmetric mean
    of 1/rho: pair terms cancel, so momentum is conserved; 1/rho from the last projection
    pass) into ``vel_out``; the density at the final positions (walls included) into
    ``rho_out``; with ``vort``, the vorticity omega_i = sum_j m/rho_j (v_j - v_i) x
    gradW_spiky_ji (eq. 15) into ``omega`` and |omega_i| into ``omega_mag``."""
    x = xs[0]
    y = xs[1]
    z = xs[2]
    n = x.shape[0]
    nx = g.nx
    nxy = g.nx * g.ny
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    r_min2_m2 = c.r_min2 / c.inv_h2
    half = x.dtype.type(0.5)
    k_x = xsph_c * half * c.m_poly6
    vx = vel[0]
    vy = vel[1]
    vz = vel[2]
    n_blocks = N_BLOCKS
    for blk in prange(n_blocks):
        i = blk * n // n_blocks
        i_hi = (blk + 1) * n // n_blocks
        buf = np.empty((8, WINDOW_CAP), dtype=x.dtype)
        boff = np.zeros(nx + 1, dtype=np.int64)
        state = np.full(3, -1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide_window(
                buf,
                boff,
                state,
                ci,
                nx,
                nxy,
                start,
                x[i] + far,
                x,
                y,
                z,
                vx,
                vy,
                vz,
                inv_rho,
                inv_rho,
            ):
                buf = _grown(buf, boff[state[2]])
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                if vort:
                    sw, fx, fy, fz, ox, oy, oz = _xsph_vort_window(
                        buf,
                        w0,
                        w1,
                        x[k],
                        y[k],
                        z[k],
                        vx[k],
                        vy[k],
                        vz[k],
                        inv_rho[k],
                        r_min2_m2,
                        c.inv_h2,
                    )
                    omega[0, k] = c.m_grad * ox
                    omega[1, k] = c.m_grad * oy
                    omega[2, k] = c.m_grad * oz
                    omega_mag[k] = c.m_grad * np.sqrt(ox * ox + oy * oy + oz * oz)
                else:
                    sw, fx, fy, fz = _xsph_window(
                        buf, w0, w1, x[k], y[k], z[k], vx[k], vy[k], vz[k], inv_rho[k], c.inv_h2
                    )
                vel_out[0, k] = vx[k] + k_x * fx
                vel_out[1, k] = vy[k] + k_x * fy
                vel_out[2, k] = vz[k] + k_x * fz
                w, _, _, _ = wall_fraction_gradient(xs, k, walls)
                rho_out[k] = c.m_poly6 * sw + c.rho0 * w
            i = i_end


@njit(cache=True, nogil=True, fastmath=FASTMATH, error_model="numpy")
def _vort_window(b, w0, w1, xi, yi, zi, oi, r_min2_m2, inv_h2):
    """sum_j (1/rho_j) (|omega_j| - |omega_i|) t x_ij over window slots [w0, w1) (rows x, y,
    z, -, -, -, |omega|, 1/rho): grad |omega| up to its constant (and sign)."""
    bx, by, bz, bo, bir = b[0], b[1], b[2], b[6], b[7]
    zero = bx.dtype.type(0)
    one = bx.dtype.type(1)
    ex = zero
    ey = zero
    ez = zero
    for j in range(np.uint64(w0), np.uint64(w1)):
        x_ij = xi - bx[j]
        y_ij = yi - by[j]
        z_ij = zi - bz[j]
        s2 = (x_ij * x_ij + r_min2_m2 + y_ij * y_ij + z_ij * z_ij) * inv_h2
        inv_s = one / np.sqrt(s2)
        q = max(one - s2 * inv_s, zero)
        t = bir[j] * (bo[j] - oi) * q * q * inv_s
        ex += t * x_ij
        ey += t * y_ij
        ez += t * z_ij
    return ex, ey, ez


@njit(cache=True, nogil=True, parallel=True, fastmath=FASTMATH)
def pbf_vorticity(xs, omega, omega_mag, inv_rho, start, cell, g, c, dt_eps, vel):
    """Vorticity confinement (Macklin & Müller 2013, eq. 16; Fedkiw et al. 2001):
    v_i += dt epsilon (N_i x omega_i), N = eta/|eta|, eta = grad |omega| =
    sum_j m/rho_j (|omega_j| - |omega_i|) gradW_spiky_ij. ``dt_eps`` = dt epsilon."""
    x = xs[0]
    y = xs[1]
    z = xs[2]
    n = x.shape[0]
    nx = g.nx
    nxy = g.nx * g.ny
    far = x.dtype.type(1000) / np.sqrt(c.inv_h2)
    r_min2_m2 = c.r_min2 / c.inv_h2
    zero = x.dtype.type(0)
    n_blocks = N_BLOCKS
    for blk in prange(n_blocks):
        i = blk * n // n_blocks
        i_hi = (blk + 1) * n // n_blocks
        buf = np.empty((8, WINDOW_CAP), dtype=x.dtype)
        boff = np.zeros(nx + 1, dtype=np.int64)
        state = np.full(3, -1, dtype=np.int64)
        while i < i_hi:
            ci = cell[i]
            i_end = min(np.int64(start[ci + 1]), i_hi)
            while not _slide_window(
                buf,
                boff,
                state,
                ci,
                nx,
                nxy,
                start,
                x[i] + far,
                x,
                y,
                z,
                x,
                x,
                x,
                omega_mag,
                inv_rho,
            ):
                buf = _grown(buf, boff[state[2]])
            w0 = boff[ci % nx - 1]
            w1 = w0 + (boff[ci % nx + 2] - w0 + WINDOW_PAD - 1) // WINDOW_PAD * WINDOW_PAD
            for k in range(i, i_end):
                # gradW_ij = -k t x_ij: eta points along -sum, only its direction matters
                ex, ey, ez = _vort_window(
                    buf, w0, w1, x[k], y[k], z[k], omega_mag[k], r_min2_m2, c.inv_h2
                )
                norm = np.sqrt(ex * ex + ey * ey + ez * ez)
                if norm > zero:
                    nx_ = -ex / norm
                    ny_ = -ey / norm
                    nz_ = -ez / norm
                    ox = omega[0, k]
                    oy = omega[1, k]
                    oz = omega[2, k]
                    vel[0, k] += dt_eps * (ny_ * oz - nz_ * oy)
                    vel[1, k] += dt_eps * (nz_ * ox - nx_ * oz)
                    vel[2, k] += dt_eps * (nx_ * oy - ny_ * ox)
            i = i_end


class _Buffers:
    """The work arrays of the PBF step (sorted order): x* and its Jacobi twin, x* in the
    source order (to sort by), lambda and its sum over the passes, the XSPH output, the
    final density, the vorticity."""

    def __init__(self, n: int, dtype: np.dtype) -> None:
        self.xs = np.zeros((3, n), dtype=dtype)
        self.xs2 = np.zeros((3, n), dtype=dtype)
        self.xs_src = np.zeros((3, n), dtype=dtype)
        self.vel2 = np.zeros((3, n), dtype=dtype)
        self.lam = np.zeros(n, dtype=dtype)
        self.lam_sum = np.zeros(n, dtype=dtype)
        self.rho2 = np.zeros(n, dtype=dtype)
        self.omega = np.zeros((3, n), dtype=dtype)
        self.omega_mag = np.zeros(n, dtype=dtype)


class Stages:
    """PBF's stages over a :class:`~hybridfluid.backends.numba_backend.NumbaBackend`'s
    sorted buffers, with the PBF step's own work arrays."""

    def __init__(self, backend) -> None:
        self.b = backend
        self.w = _Buffers(backend.n, backend.dtype)

    def predict_bin(self, dt: float, c, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Predict x* = x + dt (v + dt g) and bin the particles by x* (counting sort, then
        reorder): the start-of-step positions go to ``cur.pos``, x* to the projection's
        buffer. The neighbourhood found here serves every projection pass of the step."""
        b = self.b
        w = self.w
        b.ensure_grid(h, lo, hi)
        src, dst = b.sort_source()
        pbf_predict(src.pos, src.vel, b.f(dt), c, w.xs_src)
        b.sort_by_cell(w.xs_src, src.ids)
        gather_pbf(b.perm, src.pos, src.ids, w.xs_src, c, dst.pos, dst.ids, w.xs)
        b.set_current(dst)

    def project(
        self,
        c,
        iterations: int,
        dt: float,
        lo: np.ndarray,
        hi: np.ndarray,
        h: float,
        spacing: float,
    ) -> None:
        """``iterations`` Jacobi projections of the density constraint on x*; the last also
        writes v = (x* - x) / dt into ``cur.vel``."""
        b = self.b
        w = self.w
        walls = wall_record(lo, hi, h, spacing)
        for it in range(iterations):
            pbf_lambda(
                w.xs,
                b.start,
                b.cell,
                b.grid,
                c,
                walls,
                b.rho,
                b.inv_rho,
                w.lam,
                w.lam_sum,
                it == 0,
            )
            pbf_delta(
                w.xs,
                w.lam,
                b.start,
                b.cell,
                b.grid,
                c,
                walls,
                w.xs2,
                b.cur.pos,
                b.cur.vel,
                b.f(1.0 / dt),
                it == iterations - 1,
            )
            w.xs, w.xs2 = w.xs2, w.xs

    def velocity(
        self,
        c,
        xsph_c: float,
        vorticity_epsilon: float,
        dt: float,
        lo: np.ndarray,
        hi: np.ndarray,
        h: float,
        spacing: float,
    ) -> None:
        """XSPH viscosity and (if epsilon > 0) vorticity confinement on the new velocities;
        the density at the final positions; then x = x*."""
        b = self.b
        w = self.w
        walls = wall_record(lo, hi, h, spacing)
        vort = vorticity_epsilon > 0.0
        pbf_xsph(
            w.xs,
            b.cur.vel,
            b.inv_rho,
            b.start,
            b.cell,
            b.grid,
            c,
            b.f(xsph_c),
            walls,
            vort,
            w.vel2,
            w.rho2,
            w.omega,
            w.omega_mag,
        )
        if vort:
            pbf_vorticity(
                w.xs,
                w.omega,
                w.omega_mag,
                b.inv_rho,
                b.start,
                b.cell,
                b.grid,
                c,
                b.f(dt * vorticity_epsilon),
                w.vel2,
            )
        cur = b.cur
        cur.vel, w.vel2 = w.vel2, cur.vel
        cur.pos, w.xs = w.xs, cur.pos
        b.rho, w.rho2 = w.rho2, b.rho

    def pressure(self, rest_density: float, dt: float) -> None:
        """p_i = -rho0 sum_passes lambda_i / dt^2: the pressure whose force
        -dt^2 grad p / rho would move the particle as the projections did (matching
        delta_p = m/rho0 sum_j (lambda_i + lambda_j) gradW with the WCSPH pressure force)."""
        b = self.b
        np.multiply(self.w.lam_sum, b.f(-rest_density / (dt * dt)), out=b.p)
