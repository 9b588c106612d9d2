"""The Warp backend (NVIDIA Warp): the stages of both solvers on a CUDA GPU, or on Warp's
``cpu`` device where there is none (single-threaded there: for tests, not for speed).

**Same formulas as the Numba backend** (:mod:`.warp_kernels`, :mod:`.warp_pbf`: the
kernels, walls, s_corr, XSPH, vorticity, the max_move cap, the contact clamp, the blow-up
count), fed the same constant records the solvers build; float32 only.

**Neighbour search: the grid of :func:`hybridfluid.grid.make_grid`, particles sorted by
cell on the device every substep** (a stable radix sort of cell keys, then each cell's start
by a binary search of the sorted keys). Why not ``wp.HashGrid``: our own grid is the one the
Numba backend uses (same padding, same x-fastest numbering, cell edge >= h), so the 3
x-adjacent cells of a row are one slot range (9 ranges per particle, not 27 cells), every
array is reordered by cell (coherent loads for the neighbour loops, the point of sorting),
and the slots are those of the Numba backend: the keys are written at each particle's id
before the stable sort, so each cell is ordered by particle id, as
:func:`hybridfluid.grid.counting_sort` orders it. Results then depend on the state only,
not on how the calls were batched; only the order of each particle's neighbour sum
differs from Numba's (9 ranges here, sliding windows there): agreement to float32
rounding, not bit for bit.

**Residency.** The particles live on the device between steps, in a device copy of the
state (component-major, particle order) plus sorted work buffers inside a step. The
host :class:`~hybridfluid.state.ParticleState` is a mirror:

- :meth:`download` copies the device state to the host only if a step (or a push) changed
  it since the last copy; :class:`~hybridfluid.simulation.Simulation` calls it whenever it
  reads the state or hands it out (``sim.state``), never after a step by itself;
- :meth:`host_changed` marks the host copy as the master (a state handed out may be
  written; reset and restore write it): the next step's :meth:`begin` uploads it, once;
- pointer hits and pushes act on whichever copy is current (the device state after a step,
  the host one while it is the master), so they never move the state across.

So a script that steps and reads ``sim.state`` every frame pays one copy each way per
frame (the state read back, the handed-out state uploaded); ``sim.read_state()`` (what
frames, the viewer and session digests use) pays the copy back only; a run that steps many
frames between reads pays nothing in between. Write through a ``sim.state`` fetched since
the last step: arrays fetched before it are neither refreshed nor uploaded again.

Copies: on CUDA the host state's arrays are allocated in pinned (page-locked) host memory
(:meth:`adopt_state`, NumPy views of Warp's ``pinned=True`` arrays), so ``wp.copy`` runs
as a DMA at full bus speed in both directions; a download is followed by one
``wp.synchronize_device`` (the host must see the data); an upload is queued on the stream
ahead of the step's kernels without a wait. Arrays the user replaced by pageable ones are
wrapped and copied through the driver's staging (slower, still correct).

Each substep reads back 2 small scalars (the top acceleration for the step size and the
top speed with the blow-up count), as the solvers need them; those are the only stalls.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..grid import GridSpec, make_grid
from ..state import ParticleState
from . import BackendError, numba_walls

__all__ = ["DEVICE_ENV", "WarpBackend", "default_device"]

_FLOAT32_ONLY = "the warp backend runs float32; use precision f32 or backend numba"


def quiet(wp) -> None:
    """No start-up banner, no line per module loaded (a user's own stricter level is kept)."""
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    else:  # before the log levels (warp-lang < 1.12 or so)
        wp.config.quiet = True


def _import_warp():
    try:
        import warp as wp
    except ImportError as exc:  # pragma: no cover - exercised where warp-lang is missing
        raise BackendError("the warp backend needs NVIDIA Warp: pip install warp-lang") from exc
    quiet(wp)
    wp.init()
    return wp


wp = _import_warp()

from . import warp_kernels as wk  # noqa: E402  (needs warp imported and initialised)
from . import warp_pbf as wpbf  # noqa: E402

DEVICE_ENV = "HYBRIDFLUID_WARP_DEVICE"
"""Environment variable naming the Warp device to run on (``cuda:1``, ``cpu``, ...)."""


def default_device() -> str:
    """The device named by ``HYBRIDFLUID_WARP_DEVICE`` if set, else ``"cuda"`` when Warp
    sees a CUDA device, else ``"cpu"``."""
    named = os.environ.get(DEVICE_ENV, "").strip()
    if named:
        return named
    return "cuda" if wp.is_cuda_available() else "cpu"


class _Buffers:
    """One set of sorted particle arrays on the device."""

    def __init__(self, n: int, device) -> None:
        self.pos = wp.zeros(n, dtype=wp.vec3, device=device)
        self.vel = wp.zeros(n, dtype=wp.vec3, device=device)
        self.ids = wp.zeros(n, dtype=wp.int32, device=device)


class _PBFBuffers:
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


class WarpBackend:
    """The stages of WCSPH (``begin, bin, density, wall_density, pressure, forces,
    wall_pressure, max_accel2, integrate, finish, abandon, max_speed2``) and of PBF
    (``pbf_predict_bin, pbf_project, pbf_velocity, pbf_pressure, speed_check``) on a Warp
    device, plus ``pointer_hit``/``pointer_push`` and the residency methods
    (:meth:`adopt_state`, :meth:`download`, :meth:`host_changed`; see the module docstring).

    ``device``: a Warp device name (``"cuda"``, ``"cuda:1"``, ``"cpu"``); default CUDA if
    present, else the CPU device. One instance serves one particle count.
    """

    name = "warp"
    resident = True
    """The state lives on the device between steps (Simulation asks for copies)."""

    def __init__(self, n: int, dtype, device: str | None = None) -> None:
        if np.dtype(dtype) != np.float32:
            raise BackendError(_FLOAT32_ONLY)
        self.n = int(n)
        self.dtype = np.dtype(np.float32)
        self.device = wp.get_device(default_device() if device is None else device)
        self._block = wk.BLOCK_DIM if self.device.is_cuda else 1
        d = self.device
        n = self.n
        # the device copy of the state: component-major, particle order (as ParticleState)
        self._pos_s = wp.zeros((3, n), dtype=wp.float32, device=d)
        self._vel_s = wp.zeros((3, n), dtype=wp.float32, device=d)
        self._rho_s = wp.zeros(n, dtype=wp.float32, device=d)
        self._p_s = wp.zeros(n, dtype=wp.float32, device=d)
        self._a = _Buffers(n, d)
        self._b = _Buffers(n, d)
        self.rho = wp.zeros(n, dtype=wp.float32, device=d)
        self.inv_rho = wp.zeros(n, dtype=wp.float32, device=d)
        self.p = wp.zeros(n, dtype=wp.float32, device=d)
        self.p_rho2 = wp.zeros(n, dtype=wp.float32, device=d)
        self.acc = wp.zeros(n, dtype=wp.vec3, device=d)
        # radix sort pairs need room for 2 n
        self._keys = wp.zeros(2 * n, dtype=wp.int32, device=d)
        self._vals = wp.zeros(2 * n, dtype=wp.int32, device=d)
        self._row_of = wp.zeros(n, dtype=wp.int32, device=d)
        self.cell = wp.zeros(n, dtype=wp.int32, device=d)
        self.start = wp.zeros(1, dtype=wp.int32, device=d)
        self.grid: GridSpec | None = None
        self._grid_key: tuple | None = None
        self._grid_struct = None
        self._key_bits = 1
        self._red_f = wp.zeros(1, dtype=wp.float32, device=d)
        self._red_i = wp.zeros(1, dtype=wp.int32, device=d)
        self._hit = wp.zeros(1, dtype=wp.float64, device=d)
        self._structs: dict = {}
        self._tables: dict = {}
        self.cur: _Buffers | None = None
        self._pbf: _PBFBuffers | None = None
        # residency: at the start the host holds the state and the device nothing
        self._host_master = True
        self._host_stale = False
        self._host_arrays: tuple | None = None
        self._host_numpy: tuple | None = None
        self._pinned: tuple | None = None
        self.transfers = {"upload": 0, "download": 0}
        """How many times the state went host -> device and device -> host."""

    def f(self, value: float) -> np.float32:
        """A scalar in the state's float type (float32)."""
        return np.float32(value)

    # --- residency ---------------------------------------------------------------------------

    def adopt_state(self, state: ParticleState) -> ParticleState:
        """The state to use as the host mirror: on CUDA a copy in pinned host memory (fast,
        asynchronous copies both ways), on the CPU device ``state`` itself."""
        if state.dtype != np.float32:
            raise BackendError(_FLOAT32_ONLY)
        if not self.device.is_cuda:
            return state
        n = state.n
        try:
            arrays = tuple(
                wp.empty(shape, dtype=wp.float32, device="cpu", pinned=True)
                for shape in ((3, n), (3, n), n, n)
            )
        except RuntimeError:  # no page-locked memory to be had: pageable copies still work
            return state
        views = tuple(a.numpy() for a in arrays)  # each view keeps its Warp array alive
        for view, src in zip(views, (state.pos, state.vel, state.rho, state.p), strict=True):
            view[...] = src
        self._pinned = (views, arrays)
        return ParticleState(pos=views[0], vel=views[1], rho=views[2], p=views[3])

    def _host(self, state: ParticleState) -> tuple:
        """Warp arrays over the host state's memory (the pinned ones if adopted)."""
        current = (state.pos, state.vel, state.rho, state.p)
        if self._host_numpy is not None and all(
            a is b for a, b in zip(current, self._host_numpy, strict=True)
        ):
            return self._host_arrays
        shapes = ((3, self.n), (3, self.n), (self.n,), (self.n,))
        wrapped = []
        for k, (a, shape) in enumerate(zip(current, shapes, strict=True)):
            if self._pinned is not None and a is self._pinned[0][k]:
                wrapped.append(self._pinned[1][k])
                continue
            if a.shape != shape or a.dtype != np.float32 or not a.flags.c_contiguous:
                raise ValueError(
                    f"the state's arrays must stay C-contiguous float32 of shape {shape}; "
                    f"got {a.shape} {a.dtype}"
                )
            wrapped.append(wp.array(a, dtype=wp.float32, device="cpu", copy=False))
        self._host_numpy = current
        self._host_arrays = tuple(wrapped)
        return self._host_arrays

    def _upload(self, state: ParticleState) -> None:
        for dst, src in zip(
            (self._pos_s, self._vel_s, self._rho_s, self._p_s), self._host(state), strict=True
        ):
            wp.copy(dst, src)
        self.transfers["upload"] += 1

    def download(self, state: ParticleState) -> None:
        """Refresh the host state from the device if the device has moved on since the
        last copy (a step or a push); otherwise nothing."""
        if not self._host_stale:
            return
        for dst, src in zip(
            self._host(state), (self._pos_s, self._vel_s, self._rho_s, self._p_s), strict=True
        ):
            wp.copy(dst, src)
        wp.synchronize_device(self.device)
        self._host_stale = False
        self.transfers["download"] += 1

    def host_changed(self) -> None:
        """The host state may be (or was) written: it is the master until the next step,
        which uploads it. Call :meth:`download` first: the host must be current."""
        if self._host_stale:
            raise RuntimeError("host_changed() on a stale host state: download() first")
        self._host_master = True

    # --- helpers -------------------------------------------------------------------------------

    def _launch(self, kernel, dim: int, inputs: list) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def _reduce(self, kernel, inputs: list) -> None:
        """A tiled reduction over the n particles (one block per BLOCK_DIM of them)."""
        blocks = max(1, (self.n + self._block - 1) // self._block)
        wp.launch_tiled(
            kernel, dim=[blocks], inputs=inputs, block_dim=self._block, device=self.device
        )

    def _cached(self, kind: str, key, build):
        k = (kind, key)
        s = self._structs.get(k)
        if s is None:
            if len(self._structs) > 64:  # live parameter changes: keep the cache bounded
                self._structs.clear()
            s = self._structs[k] = build()
        return s

    def _walls(self, lo: np.ndarray, hi: np.ndarray, h: float, spacing: float):
        ratio = round(spacing / h, 6)
        key = (tuple(map(float, lo)), tuple(map(float, hi)), float(h), ratio)

        def build():
            tables = self._tables.get(ratio)
            if tables is None:
                F, G = numba_walls.wall_tables(ratio)
                tables = self._tables[ratio] = (
                    wp.array(F, dtype=wp.float64, device=self.device),
                    wp.array(G, dtype=wp.float64, device=self.device),
                )
            w = wk.Walls()
            w.lo = wp.vec3d(*map(float, lo))
            w.hi = wp.vec3d(*map(float, hi))
            w.inv_h = 1.0 / h
            w.F, w.G = tables
            return w

        return self._cached("walls", key, build)

    def _ensure_grid(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """The grid follows h and the box: rebuilt whenever either changed."""
        key = (float(h), *map(float, lo), *map(float, hi))
        if key == self._grid_key:
            return
        g = make_grid(lo, hi, h)
        self.grid = g
        self._grid_key = key
        s = wk.Grid()
        s.lo = wp.vec3d(g.lo_x, g.lo_y, g.lo_z)
        s.inv_cell = g.inv_cell
        s.nx, s.ny, s.nz = g.nx, g.ny, g.nz
        self._grid_struct = s
        self._key_bits = max(1, (g.n_cells - 1).bit_length())
        if self.start.shape[0] != g.n_cells + 1:
            self.start = wp.zeros(g.n_cells + 1, dtype=wp.int32, device=self.device)

    def _source_and_destination(self) -> tuple[_Buffers, _Buffers]:
        """The buffer set to sort from (the state loaded by :meth:`begin`, then the previous
        substep's) and the one to sort into."""
        src = self._a if self.cur is None else self.cur
        return src, (self._b if src is self._a else self._a)

    def _sort(self, pos, ids) -> None:
        """Cell keys of ``pos`` (rows holding particles ``ids``), stable radix sort by key
        (each cell then in particle-id order), the cells' starts."""
        g = self._grid_struct
        n = self.n
        self._launch(wk.cell_keys, n, [pos, ids, g, self._keys, self._vals, self._row_of])
        wp.utils.radix_sort_pairs(self._keys, self._vals, n, end_bit=self._key_bits)
        self._launch(wk.cell_starts, self.start.shape[0], [self._keys, n, self.start])

    def _read_reduction(self) -> tuple[float, int]:
        return float(self._red_f.numpy()[0]), int(self._red_i.numpy()[0])

    # --- the WCSPH stages -----------------------------------------------------------------------

    def begin(self, state: ParticleState) -> None:
        """Start a step: upload the host state if it is the master, load the device state
        into the first work buffers."""
        if self._host_master:
            self._upload(state)
            self._host_master = False
        a = self._a
        self._launch(wk.load_state, self.n, [self._pos_s, self._vel_s, a.pos, a.vel, a.ids])
        self.cur = None

    def bin(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Sort the particles into cells of edge >= h and reorder every array by cell."""
        self._ensure_grid(h, lo, hi)
        src, dst = self._source_and_destination()
        self._sort(src.pos, src.ids)
        self._launch(
            wk.gather,
            self.n,
            [
                self._keys,
                self._vals,
                self._row_of,
                src.pos,
                src.vel,
                dst.pos,
                dst.vel,
                dst.ids,
                self.cell,
            ],
        )
        self.cur = dst

    def density(self, c) -> None:
        """Density summation (and 1/rho) of the sorted particles."""

        def build():
            s = wk.DensityParams()
            s.inv_h2, s.m_poly6 = c.inv_h2, c.m_poly6
            return s

        dp = self._cached("density", c, build)
        self._launch(
            wk.density_summation,
            self.n,
            [self.cur.pos, self.start, self.cell, self._grid_struct, dp, self.rho, self.inv_rho],
        )

    def wall_density(self, lo, hi, h: float, rest_density: float, spacing: float) -> None:
        """Add the density of the regions beyond the walls (:mod:`.numba_walls`)."""
        w = self._walls(lo, hi, h, spacing)
        self._launch(
            wk.wall_density, self.n, [self.cur.pos, w, float(rest_density), self.rho, self.inv_rho]
        )

    def pressure(self, eos: str, rest_density: float, stiffness: float, clamp: bool) -> None:
        """Pressure by the named equation of state (k for 'ideal', B for 'tait')."""
        kernel = {"ideal": wk.pressure_ideal, "tait": wk.pressure_tait}[eos]
        self._launch(
            kernel,
            self.n,
            [
                self.rho,
                self.inv_rho,
                self.f(rest_density),
                self.f(stiffness),
                int(bool(clamp)),
                self.p,
                self.p_rho2,
            ],
        )

    def forces(self, c) -> None:
        """Pressure, viscosity and gravity accelerations into ``acc``."""

        def build():
            s = wk.ForceParams()
            s.inv_h2 = c.inv_h2
            s.r_min2_m2 = np.float32(c.r_min2) / np.float32(c.inv_h2)
            s.m_spiky = c.m_spiky
            s.mu_m_visc = c.mu_m_visc
            s.g = wp.vec3(c.gx, c.gy, c.gz)
            return s

        fp = self._cached("forces", c, build)
        cur = self.cur
        self._launch(
            wk.forces,
            self.n,
            [
                cur.pos,
                cur.vel,
                self.inv_rho,
                self.p_rho2,
                self.start,
                self.cell,
                self._grid_struct,
                fp,
                self.acc,
            ],
        )

    def wall_pressure(self, lo, hi, h: float, rest_density: float, spacing: float) -> None:
        """Add the walls' pressure force, mirrored from each particle's own pressure."""
        w = self._walls(lo, hi, h, spacing)
        self._launch(
            wk.wall_pressure,
            self.n,
            [self.cur.pos, w, float(rest_density), self.p, self.inv_rho, self.acc],
        )

    def max_speed2(self) -> float:
        """Largest |v|^2 of the current particles."""
        vel = (self._a if self.cur is None else self.cur).vel
        self._red_f.zero_()
        self._reduce(wk.max_norm2, [vel, self.n, self._red_f])
        return float(self._red_f.numpy()[0])

    def max_accel2(self) -> float:
        """Largest |a|^2 from the last force stage."""
        self._red_f.zero_()
        self._reduce(wk.max_norm2, [self.acc, self.n, self._red_f])
        return float(self._red_f.numpy()[0])

    def integrate(self, dt: float, w, limit: float) -> tuple[float, int]:
        """Advance by dt with the wall force; returns (largest |v|^2, count of particles
        non-finite or faster than ``limit``)."""

        def build():
            s = wk.PenaltyParams()
            s.lo = wp.vec3(w.lo_x, w.lo_y, w.lo_z)
            s.hi = wp.vec3(w.hi_x, w.hi_y, w.hi_z)
            s.reach, s.stiffness, s.damping = w.reach, w.stiffness, w.damping
            m = np.float32(w.margin)
            s.clamp_lo = wp.vec3(w.lo_x + m, w.lo_y + m, w.lo_z + m)
            s.clamp_hi = wp.vec3(w.hi_x - m, w.hi_y - m, w.hi_z - m)
            return s

        pp = self._cached("penalty", w, build)
        self._red_f.zero_()
        self._red_i.zero_()
        cur = self.cur
        self._reduce(
            wk.integrate,
            [
                cur.pos,
                cur.vel,
                self.acc,
                self.f(dt),
                pp,
                self.f(limit * limit),
                self.n,
                self._red_f,
                self._red_i,
            ],
        )
        return self._read_reduction()

    def finish(self) -> None:
        """Write the sorted arrays back into the device state, in particle order (the host
        copy is refreshed when read: :meth:`download`)."""
        cur = self.cur
        if cur is not None:
            self._launch(
                wk.scatter_back,
                self.n,
                [
                    cur.ids,
                    cur.pos,
                    cur.vel,
                    self.rho,
                    self.p,
                    self._pos_s,
                    self._vel_s,
                    self._rho_s,
                    self._p_s,
                ],
            )
            self._host_stale = True
        self.cur = None

    def abandon(self) -> None:
        """Drop the current step's work (after a blow-up): the device state keeps the last
        good values."""
        self.cur = None

    # --- Position Based Fluids ----------------------------------------------------------------

    def _pbf_params(self, c):
        def build():
            s = wpbf.PBFParams()
            for name in (
                "inv_h2",
                "m_poly6",
                "k_grad",
                "m_grad",
                "rho0",
                "inv_rho0",
                "eps",
                "s_corr_k",
                "max_move",
                "inv_w_dq",
            ):
                setattr(s, name, getattr(c, name))
            s.r_min2_m2 = np.float32(c.r_min2) / np.float32(c.inv_h2)
            s.n_bit0 = int(c.n_bit0 > 0)
            s.n_bit1 = int(c.n_bit1 > 0)
            s.n_bit2 = int(c.n_bit2 > 0)
            s.n_bit3 = int(c.n_bit3 > 0)
            s.g = wp.vec3(c.gx, c.gy, c.gz)
            s.lo = wp.vec3(c.lo_x, c.lo_y, c.lo_z)
            s.hi = wp.vec3(c.hi_x, c.hi_y, c.hi_z)
            return s

        return self._cached("pbf", c, build)

    def pbf_predict_bin(self, dt: float, c, h: float, lo, hi) -> None:
        """Predict x* = x + dt (v + dt g), bin by x*, reorder (start positions to
        ``cur.pos``, x* to the projection's buffer)."""
        if self._pbf is None:
            self._pbf = _PBFBuffers(self.n, self.device)
        w = self._pbf
        pc = self._pbf_params(c)
        self._ensure_grid(h, lo, hi)
        src, dst = self._source_and_destination()
        self._launch(wpbf.pbf_predict, self.n, [src.pos, src.vel, self.f(dt), pc, w.xs_src])
        self._sort(w.xs_src, src.ids)
        self._launch(
            wpbf.gather_pbf,
            self.n,
            [
                self._keys,
                self._vals,
                self._row_of,
                src.pos,
                w.xs_src,
                pc,
                dst.pos,
                dst.ids,
                w.xs,
                self.cell,
            ],
        )
        self.cur = dst

    def pbf_project(self, c, iterations: int, dt: float, lo, hi, h: float, spacing: float) -> None:
        """``iterations`` Jacobi projections of the density constraint on x*; the last also
        writes v = (x* - x) / dt into ``cur.vel``."""
        w = self._pbf
        pc = self._pbf_params(c)
        walls = self._walls(lo, hi, h, spacing)
        g = self._grid_struct
        inv_dt = self.f(1.0 / dt)
        for it in range(iterations):
            self._launch(
                wpbf.pbf_lambda,
                self.n,
                [
                    w.xs,
                    self.start,
                    self.cell,
                    g,
                    pc,
                    walls,
                    int(it == 0),
                    self.rho,
                    self.inv_rho,
                    w.lam,
                    w.lam_sum,
                ],
            )
            self._launch(
                wpbf.pbf_delta,
                self.n,
                [
                    w.xs,
                    w.lam,
                    self.start,
                    self.cell,
                    g,
                    pc,
                    walls,
                    inv_dt,
                    int(it == iterations - 1),
                    w.xs2,
                    self.cur.pos,
                    self.cur.vel,
                ],
            )
            w.xs, w.xs2 = w.xs2, w.xs

    def pbf_velocity(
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
        w = self._pbf
        pc = self._pbf_params(c)
        walls = self._walls(lo, hi, h, spacing)
        g = self._grid_struct
        vort = vorticity_epsilon > 0.0
        k_x = self.f(xsph_c) * np.float32(0.5) * np.float32(c.m_poly6)
        cur = self.cur
        self._launch(
            wpbf.pbf_xsph,
            self.n,
            [
                w.xs,
                cur.vel,
                self.inv_rho,
                self.start,
                self.cell,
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
            self._launch(
                wpbf.pbf_vorticity,
                self.n,
                [
                    w.xs,
                    w.omega,
                    w.omega_mag,
                    self.inv_rho,
                    self.start,
                    self.cell,
                    g,
                    pc,
                    self.f(dt * vorticity_epsilon),
                    w.vel2,
                ],
            )
        cur.vel, w.vel2 = w.vel2, cur.vel
        cur.pos, w.xs = w.xs, cur.pos
        self.rho, w.rho2 = w.rho2, self.rho

    def pbf_pressure(self, rest_density: float, dt: float) -> None:
        """p_i = -rho0 sum_passes lambda_i / dt^2 (see the Numba backend)."""
        k = self.f(-rest_density / (dt * dt))
        self._launch(wpbf.scale, self.n, [self._pbf.lam_sum, k, self.p])

    def speed_check(self, limit: float) -> tuple[float, int]:
        """(largest |v|^2, count of particles non-finite or faster than ``limit``)."""
        self._red_f.zero_()
        self._red_i.zero_()
        self._reduce(
            wk.speed_check, [self.cur.vel, self.f(limit * limit), self.n, self._red_f, self._red_i]
        )
        return self._read_reduction()

    # --- pointer forcing (between steps, on the copy that is current) -------------------------

    def pointer_hit(self, state: ParticleState, origin, direction, radius: float) -> float:
        """Ray parameter of the nearest particle within radius of the ray (inf if none)."""
        if self._host_master:  # the host copy is the current one: no transfer
            from . import numba_kernels

            return float(numba_kernels.pointer_hit(state.pos, origin, direction, self.f(radius)))
        r = self.f(radius)
        self._hit.fill_(math.inf)
        self._launch(
            wk.pointer_hit,
            self.n,
            [
                self._pos_s,
                wp.vec3d(*map(float, origin)),
                wp.vec3d(*map(float, direction)),
                float(r * r),
                self._hit,
            ],
        )
        return float(self._hit.numpy()[0])

    def pointer_push(
        self, state: ParticleState, origin, direction, radius, t_lo, t_hi, velocity
    ) -> int:
        """Set the velocity of the particles near the ray segment; returns their count."""
        if self._host_master:
            from . import numba_kernels

            return int(
                numba_kernels.pointer_push(
                    state.pos,
                    state.vel,
                    origin,
                    direction,
                    self.f(radius),
                    self.f(t_lo),
                    self.f(t_hi),
                    np.asarray(velocity, dtype=np.float64),
                )
            )
        r = self.f(radius)
        self._red_i.zero_()
        self._launch(
            wk.pointer_push,
            self.n,
            [
                self._pos_s,
                self._vel_s,
                wp.vec3d(*map(float, origin)),
                wp.vec3d(*map(float, direction)),
                float(r * r),
                float(self.f(t_lo)),
                float(self.f(t_hi)),
                wp.vec3(*map(float, velocity)),
                self._red_i,
            ],
        )
        count = int(self._red_i.numpy()[0])
        if count:
            self._host_stale = True
        return count
