"""The Warp backend (NVIDIA Warp): the shared services of :class:`~.base.Backend` on a CUDA
GPU, or on Warp's ``cpu`` device where there is none (single-threaded there: for tests, not
for speed); each method's kernels for it are in ``solver/<method>/warp.py``.

**Same formulas as the Numba backend** (:mod:`.warp_kernels` and the methods' ``warp.py``:
the kernels, walls, s_corr, XSPH, vorticity, the max_move cap, the contact clamp, the
blow-up count), fed the same constant records the solvers build (as Warp structs of the
same fields, :func:`.warp_kernels.struct_of`); float32 only.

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
from ..pointer import hit_on_host, push_on_host
from ..state import ParticleState
from ..walls import wall_tables
from . import BackendError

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


class WarpBackend:
    """The :class:`~.base.ResidentBackend` services on a Warp device: the buffers, the
    binning, the equations of state, the reductions, ``launch``/``reduce``/``cached``/
    ``walls`` for the methods' stages, ``pointer_hit``/``pointer_push`` and the residency
    methods (:meth:`adopt_state`, :meth:`download`, :meth:`host_changed`; see the module
    docstring).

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
        self.keys = wp.zeros(2 * n, dtype=wp.int32, device=d)
        self.vals = wp.zeros(2 * n, dtype=wp.int32, device=d)
        self.row_of = wp.zeros(n, dtype=wp.int32, device=d)
        self.cell = wp.zeros(n, dtype=wp.int32, device=d)
        self.start = wp.zeros(1, dtype=wp.int32, device=d)
        self.grid: GridSpec | None = None
        self.grid_key: tuple | None = None
        self.grid_struct = None
        self._key_bits = 1
        self._red_f = wp.zeros(1, dtype=wp.float32, device=d)
        self._red_i = wp.zeros(1, dtype=wp.int32, device=d)
        self._hit = wp.zeros(1, dtype=wp.float64, device=d)
        self._structs: dict = {}
        self._tables: dict = {}
        self.cur: _Buffers | None = None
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

    def launch(self, kernel, dim: int, inputs: list) -> None:
        """Launch ``kernel`` over ``dim`` threads on the backend's device."""
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device)

    def reduce(self, kernel, inputs: list) -> None:
        """A tiled reduction over the n particles (one block per BLOCK_DIM of them)."""
        blocks = max(1, (self.n + self._block - 1) // self._block)
        wp.launch_tiled(
            kernel, dim=[blocks], inputs=inputs, block_dim=self._block, device=self.device
        )

    def cached(self, kind: str, key, build):
        """The struct ``build()`` made for ``(kind, key)`` (a constant record, say), made
        once: the structs follow the parameters, which change only live."""
        k = (kind, key)
        s = self._structs.get(k)
        if s is None:
            if len(self._structs) > 64:  # live parameter changes: keep the cache bounded
                self._structs.clear()
            s = self._structs[k] = build()
        return s

    def walls(self, lo: np.ndarray, hi: np.ndarray, h: float, spacing: float):
        """The :class:`.warp_kernels.Walls` struct of this box, h and spacing (the
        tables of :func:`hybridfluid.walls.wall_tables` on the device)."""
        ratio = round(spacing / h, 6)
        key = (tuple(map(float, lo)), tuple(map(float, hi)), float(h), ratio)

        def build():
            tables = self._tables.get(ratio)
            if tables is None:
                F, G = wall_tables(ratio)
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

        return self.cached("walls", key, build)

    def ensure_grid(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """The grid follows h and the box: rebuilt whenever either changed."""
        key = (float(h), *map(float, lo), *map(float, hi))
        if key == self.grid_key:
            return
        g = make_grid(lo, hi, h)
        self.grid = g
        self.grid_key = key
        s = wk.Grid()
        s.lo = wp.vec3d(g.lo_x, g.lo_y, g.lo_z)
        s.inv_cell = g.inv_cell
        s.nx, s.ny, s.nz = g.nx, g.ny, g.nz
        self.grid_struct = s
        self._key_bits = max(1, (g.n_cells - 1).bit_length())
        if self.start.shape[0] != g.n_cells + 1:
            self.start = wp.zeros(g.n_cells + 1, dtype=wp.int32, device=self.device)

    def sort_source(self) -> tuple[_Buffers, _Buffers]:
        """The buffer set to sort from (the state loaded by :meth:`begin`, then the previous
        substep's) and the one to sort into."""
        src = self._a if self.cur is None else self.cur
        return src, (self._b if src is self._a else self._a)

    def sort_by_cell(self, pos, ids) -> None:
        """Cell keys of ``pos`` (rows holding particles ``ids``), stable radix sort by key
        (each cell then in particle-id order), the cells' starts."""
        g = self.grid_struct
        n = self.n
        self.launch(wk.cell_keys, n, [pos, ids, g, self.keys, self.vals, self.row_of])
        wp.utils.radix_sort_pairs(self.keys, self.vals, n, end_bit=self._key_bits)
        self.launch(wk.cell_starts, self.start.shape[0], [self.keys, n, self.start])

    def reduce_two(self, kernel, inputs: list) -> tuple[float, int]:
        """A tiled reduction of a float maximum and an int count (the top |v|^2 and the
        blow-up count): ``kernel`` takes ``inputs`` then the two outputs."""
        self._red_f.zero_()
        self._red_i.zero_()
        self.reduce(kernel, [*inputs, self._red_f, self._red_i])
        return float(self._red_f.numpy()[0]), int(self._red_i.numpy()[0])

    def set_current(self, buffers: _Buffers) -> None:
        """``buffers`` hold the sorted particles from now on (after a method's own gather)."""
        self.cur = buffers

    # --- the shared stages ----------------------------------------------------------------------

    def begin(self, state: ParticleState) -> None:
        """Start a step: upload the host state if it is the master, load the device state
        into the first work buffers."""
        if self._host_master:
            self._upload(state)
            self._host_master = False
        a = self._a
        self.launch(wk.load_state, self.n, [self._pos_s, self._vel_s, a.pos, a.vel, a.ids])
        self.cur = None

    def bin(self, h: float, lo: np.ndarray, hi: np.ndarray) -> None:
        """Sort the particles into cells of edge >= h and reorder every array by cell."""
        self.ensure_grid(h, lo, hi)
        src, dst = self.sort_source()
        self.sort_by_cell(src.pos, src.ids)
        self.launch(
            wk.gather,
            self.n,
            [
                self.keys,
                self.vals,
                self.row_of,
                src.pos,
                src.vel,
                dst.pos,
                dst.vel,
                dst.ids,
                self.cell,
            ],
        )
        self.cur = dst

    def pressure(self, eos: str, rest_density: float, stiffness: float, clamp: bool) -> None:
        """Pressure by the named equation of state (k for 'ideal', B for 'tait')."""
        kernel = {"ideal": wk.pressure_ideal, "tait": wk.pressure_tait}[eos]
        self.launch(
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

    def max_speed2(self) -> float:
        """Largest |v|^2 of the current particles."""
        vel = (self._a if self.cur is None else self.cur).vel
        self._red_f.zero_()
        self.reduce(wk.max_norm2, [vel, self.n, self._red_f])
        return float(self._red_f.numpy()[0])

    def max_accel2(self) -> float:
        """Largest |a|^2 from the last force stage."""
        self._red_f.zero_()
        self.reduce(wk.max_norm2, [self.acc, self.n, self._red_f])
        return float(self._red_f.numpy()[0])

    def finish(self) -> None:
        """Write the sorted arrays back into the device state, in particle order (the host
        copy is refreshed when read: :meth:`download`)."""
        cur = self.cur
        if cur is not None:
            self.launch(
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

    def speed_check(self, limit: float) -> tuple[float, int]:
        """(largest |v|^2, count of particles non-finite or faster than ``limit``)."""
        return self.reduce_two(wk.speed_check, [self.cur.vel, self.f(limit * limit), self.n])

    # --- pointer forcing (between steps, on the copy that is current) -------------------------

    def pointer_hit(self, state: ParticleState, origin, direction, radius: float) -> float:
        """Ray parameter of the nearest particle within radius of the ray (inf if none)."""
        if self._host_master:  # the host copy is the current one: no transfer
            return hit_on_host(state, origin, direction, radius, self.f)
        r = self.f(radius)
        self._hit.fill_(math.inf)
        self.launch(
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
            return push_on_host(state, origin, direction, radius, t_lo, t_hi, velocity, self.f)
        r = self.f(radius)
        self._red_i.zero_()
        self.launch(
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
