"""`Simulation`: parameters + particle state + solver + time, behind a small API that the
command line, the viewer and user scripts all drive."""

from __future__ import annotations

import math
import threading
import time as _time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .backends import make_backend
from .kernels import lattice_kernel_sum
from .params import PARAM_SPECS, FluidParams, ParamError, short_repr, unknown_key_message
from .scenes import Scene, geometry_problem, h_over_spacing_problem, load_scene, resolve
from .solver import Geometry, PBFLimits, StepLimits, Substep, solver_class
from .state import ParticleState

__all__ = ["BlowUpError", "Simulation"]

MAX_PENDING_PUSHES = 64
"""The most pointer pushes that wait for the next step (:meth:`Simulation.push`): a second
of a hovering pointer, the page's 60 pushes a second."""
# The density the particles would have at their initial spacing, over the rest density:
# outside this range the fluid must expand or collapse several-fold to reach rest density
# (a stiff WCSPH fluid explodes; PBF's projections move particles by ~h per pass, at speeds
# h/dt); rest_density and particle_mass must change together.
LATTICE_DENSITY_RATIO = (1.0 / 3.0, 3.0)
# max_speed must leave this much room above the free fall across the box (and twice the top
# speed now): the blow-up detector stops a run that reaches it.
MAX_SPEED_OVER_FREE_FALL = 10.0
FOLLOW_INTERVAL_S = 1.0 / 30.0
"""With a follower (:meth:`Simulation.follow`), a call that steps tells it at least this often
(wall seconds, after the substep in progress)."""


class BlowUpError(RuntimeError):
    """The simulation became unstable: a NaN/inf or a runaway speed. The message names the
    step, the time and the likely cause. The state is left at the last good step."""

    def __init__(self, message: str, *, step: int, time: float, cause: str) -> None:
        super().__init__(message)
        self.step = step
        self.time = time
        self.cause = cause


@dataclass(frozen=True)
class _Push:
    origin: np.ndarray
    direction: np.ndarray
    velocity: np.ndarray
    radius: float
    depth: float


class Simulation:
    """An SPH simulation of one scene.

    ``Simulation(scene, backend="numba", precision=None)``: ``scene`` is a
    :class:`~hybridfluid.scenes.Scene`, or a built-in scene name or file path (loaded with
    :func:`hybridfluid.load_scene`). ``precision`` ('f32' or 'f64') overrides the scene's.

    Thread safety: :meth:`step`, :meth:`run`, :meth:`set_params`, :meth:`push` and
    :meth:`reset` may be called from different threads (the viewer steps in a worker
    thread); each takes the simulation's lock, and the compiled kernels release the GIL.
    """

    def __init__(
        self, scene: Scene | str | Path, backend: str = "numba", *, precision: str | None = None
    ) -> None:
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        if precision is not None:
            scene = scene.with_overrides(precision=precision)
        self.scene = scene
        self.backend_name = backend
        self._lock = threading.RLock()
        self._followers: list[Callable[[Simulation], None]] = []
        self._resolved = resolve(scene)
        self.spacing = self._resolved.spacing
        """Initial particle spacing, m."""
        self._box_diagonal = float(np.linalg.norm(np.subtract(scene.domain_hi, scene.domain_lo)))
        vmax = float(np.sqrt((self._resolved.velocities**2).sum(axis=1).max()))
        _check_combination(self._resolved.params, self.spacing, self._box_diagonal, vmax)
        self._initial_params = self._resolved.params
        self._reset()

    # --- read-only views ---------------------------------------------------------------------

    @property
    def params(self) -> FluidParams:
        """The parameters in force (frozen; change them with :meth:`set_params`)."""
        return self._params

    @property
    def scene_params(self) -> FluidParams:
        """The parameters the scene starts with (what :meth:`reset` goes back to)."""
        return self._initial_params

    @property
    def state(self) -> ParticleState:
        """The particles: ``state.x`` (N,3), ``state.v`` (N,3), ``state.rho``, ``state.p``;
        NumPy views, in stable particle order, valid across steps. (With a device-resident
        backend, ``warp``, the arrays are refreshed when this property is read, and what is
        written through them is uploaded at the next step: read ``sim.state`` again after
        stepping.)"""
        with self._lock:
            return self._host_state(writable=True)

    def read_state(self) -> ParticleState:
        """:attr:`state` for reading only (frames, the viewer, digests): the same arrays,
        but a device-resident backend does not upload them again at the next step, so a
        frame costs one device-to-host copy and no copy back. Do not write through it."""
        with self._lock:
            return self._host_state(writable=False)

    def _host_state(self, *, writable: bool) -> ParticleState:
        """The particles on the host, current. A device-resident backend keeps the state
        on its device between steps and copies it back only when it is read (here);
        ``writable`` (handed out, or about to be written) makes the host copy the master
        until the next step, which uploads it."""
        b = self._backend
        if b.resident:
            b.download(self._state)
            if writable:
                b.host_changed()
        return self._state

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return self._time

    @property
    def steps(self) -> int:
        """Substeps taken since the last reset."""
        return self._steps

    @property
    def n(self) -> int:
        """Number of particles."""
        return self._state.n

    @property
    def domain(self) -> tuple[np.ndarray, np.ndarray]:
        """The box: (low corner, high corner), m."""
        return self._lo.copy(), self._hi.copy()

    @property
    def guarded(self) -> int | None:
        """Accurate solver: how many times since the reset the wall clamp or an obstacle
        guard put a particle back, the boundary particles' pressure having let it reach a
        wall or enter an obstacle (a count of particle-steps; the guarantee behind "no
        leaks"). None for the other solvers."""
        return self._solver.guarded

    @property
    def pressure_solve(self):
        """FLIP: what the pressure solves did since the reset (a
        :class:`~hybridfluid.solver.flip.solver.PressureSolves`: the last solve's
        iterations and residual, the count that stopped at flip_max_iterations). None for
        the SPH solvers, which have no linear solve."""
        return self._solver.pressure_solve

    @property
    def derived(self) -> dict[str, Any]:
        """The parameter values derived from the scene (not set by it), and the spacing."""
        return dict(self._resolved.derived)

    @property
    def last_limits(self) -> StepLimits | PBFLimits | None:
        """Stability limits of the last substep (None before the first): a
        :class:`~hybridfluid.solver.StepLimits` (WCSPH) or
        :class:`~hybridfluid.solver.PBFLimits` (PBF); both have ``dt`` and ``as_dict()``."""
        return self._limits

    # --- control -------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the scene's initial state, time 0; parameters back to the scene's."""
        with self._lock:
            self._reset()
        self._tell_followers()

    def _reset(self) -> None:
        with self._lock:
            self._params = self._initial_params
            dtype = np.float32 if self._params.precision == "f32" else np.float64
            r = self._resolved
            self._state = ParticleState.from_positions(
                r.positions, dtype=dtype, rest_density=self._params.rest_density
            )
            self._state.vel[:] = r.velocities.T
            self._lo = np.array(self.scene.domain_lo, dtype=np.float64)
            self._hi = np.array(self.scene.domain_hi, dtype=np.float64)
            self._backend = make_backend(self.backend_name, self._state.n, dtype)
            if self._backend.resident:  # its host mirror (pinned on CUDA)
                self._state = self._backend.adopt_state(self._state)
            self._geometry = Geometry(
                r.boundary, self.scene.obstacles, self.scene.periodic, domain=(self._lo, self._hi)
            )
            cls = solver_class(self._params.solver)
            self._solver = cls(self._backend, self._params, self._geometry)
            self._time = 0.0
            self._steps = 0
            self._limits: StepLimits | PBFLimits | None = None
            self._pushes: list[_Push] = []
            self._changes: list[tuple[float, str, Any, Any]] = []
            self.wall_seconds = 0.0
            """Wall-clock time spent stepping since the reset, s."""

    def checkpoint(self) -> dict[str, Any]:
        """Everything the next steps depend on, as plain values and array copies: time, step
        count, the particle arrays (``pos``, ``vel``, ``rho``, ``p``, component-major, in the
        state's dtype), the live parameters that differ from the scene's (``params``) and
        the per-particle arrays the solver carries between calls (``solver``, by name: APIC's
        affine matrices; empty for the SPH solvers). :meth:`restore` on a simulation of the
        same scene continues bit for bit as this one would (the solvers keep nothing else
        between calls)."""
        with self._lock:
            if self._pushes:
                raise RuntimeError("checkpoint with pointer pushes pending: step first")
            st = self._host_state(writable=False)
            changed = {
                name: getattr(self._params, name)
                for name in PARAM_SPECS
                if getattr(self._params, name) != getattr(self._initial_params, name)
            }
            return {
                "time": self._time,
                "steps": self._steps,
                "pos": st.pos.copy(),
                "vel": st.vel.copy(),
                "rho": st.rho.copy(),
                "p": st.p.copy(),
                "params": changed,
                "solver": {name: a.copy() for name, a in self._solver.carried().items()},
            }

    def restore(self, checkpoint: dict[str, Any]) -> None:
        """Continue from a :meth:`checkpoint` of a simulation of the same scene, particle
        count and precision (``ValueError`` naming the mismatch otherwise)."""
        n, dtype = self._state.n, self._state.dtype
        pos = np.asarray(checkpoint["pos"])
        if pos.shape != (3, n) or pos.dtype != dtype:
            raise ValueError(
                f"the checkpoint holds {pos.shape[1] if pos.ndim == 2 else '?'} particles in "
                f"{pos.dtype}; this simulation has {n} in {dtype}: not the same scene"
            )
        with self._lock:
            self._reset()
            if checkpoint["params"]:
                self.set_params(**checkpoint["params"])
            st = self._host_state(writable=True)
            for name in ("pos", "vel", "rho", "p"):
                getattr(st, name)[...] = checkpoint[name]
            self._solver.carry(checkpoint.get("solver", {}))
            self._time = float(checkpoint["time"])
            self._steps = int(checkpoint["steps"])
        self._tell_followers()

    def set_params(self, **live: Any) -> FluidParams:
        """Change live parameters; they take effect at the next step. Each value is
        validated first: a bad name or value raises :class:`ParamError` and changes nothing.
        Returns the parameters now in force."""
        for name in live:
            if name not in PARAM_SPECS:
                raise ParamError(unknown_key_message(name, list(PARAM_SPECS), "parameter"))
            if not PARAM_SPECS[name].live:
                raise ParamError(
                    f"{name} cannot change while the simulation runs; set it in the scene "
                    f"(e.g. --set {name}=...) and reset"
                )
        with self._lock:
            try:
                new = self._params.replace(**live)
                vel = self._host_state(writable=False).vel.astype(np.float64)
                vmax = float(np.sqrt((vel * vel).sum(axis=0).max()))
                _check_combination(new, self.spacing, self._box_diagonal, vmax)
                if new.solver != self._params.solver:
                    solver = self._switched_solver(new)
                else:
                    self._solver.check_params(new)
                    solver = self._solver
            except ParamError as exc:
                # a refusal names what was changed first, whatever check it came from (the
                # combination checks speak of the other parameters they weigh it against)
                text = str(exc)
                if any(text.startswith(name) for name in live):
                    raise
                changed = ", ".join(
                    f"{name} = {short_repr(list(v) if isinstance(v, tuple) else v)}"
                    for name, v in live.items()
                )
                raise ParamError(f"{changed}: refused: {text}") from None
            self._solver = solver
            for name in live:
                old = getattr(self._params, name)
                if getattr(new, name) != old:
                    self._changes.append((self._time, name, old, getattr(new, name)))
            del self._changes[:-20]
            self._params = new
            return new

    def _switched_solver(self, params: FluidParams):
        """The solver ``params.solver`` on the same particles (a live switch), or ParamError
        naming why it needs a reset: the scene's smoothing length, particle mass and
        boundary particles were derived for the solver it started with, so only a solver
        that sums density with the same kernel at the same h / spacing, and needs the same
        boundary particles and geometry, takes over the particles as they are."""
        old, new = solver_class(self._params.solver), solver_class(params.solver)
        reset = (
            f"set solver = {params.solver!r} in the scene (--set solver={params.solver}) and reset"
        )
        if (new.density_kernel, new.h_over_spacing) != (old.density_kernel, old.h_over_spacing):
            raise ParamError(
                f"solver cannot switch live from {old.name!r} to {new.name!r}: the scene's "
                f"smoothing length and particle mass were derived for {old.name!r} "
                f"({old.density_kernel} kernel, h = {old.h_over_spacing:g} spacings; "
                f"{new.name!r} sums {new.density_kernel} at {new.h_over_spacing:g}); {reset}"
            )
        values = {**self.scene.params, "solver": params.solver}
        if new.boundary_particles(values) != old.boundary_particles(self.scene.params):
            raise ParamError(
                f"solver cannot switch live from {old.name!r} to {new.name!r}: they differ "
                f"in boundary particles; {reset}"
            )
        problem = geometry_problem(self.scene, values)
        if problem is not None:
            raise ParamError(f"solver cannot switch live to {new.name!r}: {problem}")
        solver = new(self._backend, params, self._geometry)
        solver.check_params(params)
        return solver

    def push(
        self,
        ray_origin,
        ray_dir,
        velocity,
        radius: float | None = None,
        *,
        depth: float | None = None,
    ) -> bool:
        """Pointer forcing: at the next step, particles within ``radius`` (m; default
        ``pointer_radius``) of the ray get the forced ``velocity`` (m/s, 3-vector).

        The ray starts at ``ray_origin`` along ``ray_dir``; only the stretch from where the
        ray first meets the fluid to ``depth`` beyond it (default 2 x radius) is affected,
        so the push acts where the pointer touches the fluid, not through the whole body;
        ``depth=math.inf`` takes the whole ray. Returns whether the ray meets the fluid now
        (False: the push will touch nothing). At most :data:`MAX_PENDING_PUSHES` pushes wait
        for the next step; a newer one drops the oldest (a pointer held over a paused
        simulation sends 60 a second).
        """
        origin = np.asarray(ray_origin, dtype=np.float64).reshape(3)
        direction = np.asarray(ray_dir, dtype=np.float64).reshape(3)
        vel = np.asarray(velocity, dtype=np.float64).reshape(3)
        norm = float(np.linalg.norm(direction))
        if not (norm > 0 and math.isfinite(norm)):
            raise ValueError(f"ray_dir {direction.tolist()} must be a finite non-zero vector")
        if not (np.all(np.isfinite(origin)) and np.all(np.isfinite(vel))):
            raise ValueError("ray_origin and velocity must be finite")
        radius = self._params.pointer_radius if radius is None else float(radius)
        if not radius > 0:
            raise ValueError(f"radius {radius} must be > 0 (m)")
        depth = 2.0 * radius if depth is None else float(depth)
        with self._lock:
            self._pushes.append(_Push(origin, direction / norm, vel, radius, depth))
            del self._pushes[:-MAX_PENDING_PUSHES]
            return self.pointer_hit(origin, direction, radius) < math.inf

    def pointer_hit(self, ray_origin, ray_dir, radius: float | None = None) -> float:
        """Distance along the (normalised) ray to the first particle within ``radius`` of
        it; ``math.inf`` when the ray misses the fluid. The viewer's marker sits there."""
        origin = np.asarray(ray_origin, dtype=np.float64).reshape(3)
        direction = np.asarray(ray_dir, dtype=np.float64).reshape(3)
        direction = direction / np.linalg.norm(direction)
        radius = self._params.pointer_radius if radius is None else float(radius)
        return self._backend.pointer_hit(self._state, origin, direction, radius)

    def step(self, n: int = 1, *, stop: Callable[[], bool] | None = None) -> int:
        """Advance ``n`` substeps; returns how many were taken. Raises :class:`BlowUpError`
        (state left at the last good step before this call; with a follower, before the
        batch that blew up) if the simulation becomes unstable.

        ``stop()``, when given, is asked after each substep and ends the call early when it
        says True (the viewer's runner ends a batch so when a command arrives or its time
        budget is spent). A call cut short after ``k`` substeps is, bit for bit, ``step(k)``:
        ``replay`` repeats it as that."""
        return self._advance_followed(int(n), math.inf, stop)

    def run(self, seconds: float, *, on_step: Callable[[Simulation], None] | None = None) -> None:
        """Advance by ``seconds`` of simulated time, landing on it exactly (the last substep
        is shortened). ``on_step(sim)`` is called after each batch of substeps."""
        end = self._time + float(seconds)
        while self._time < end:
            self._advance_followed(64, end, None)
            if on_step is not None:
                on_step(self)

    def advance_to(self, t: float, *, max_steps: int = 1 << 62) -> None:
        """Advance until simulated time ``t`` (or ``max_steps`` substeps)."""
        self._advance_followed(max_steps, float(t), None)

    # --- followers (a view that shows the state while another thread steps) ----------------

    def follow(self, fn: Callable[[Simulation], None]) -> Callable[[], None]:
        """Have ``fn(sim)`` called after every batch of substeps, whichever thread steps, at
        least every :data:`FOLLOW_INTERVAL_S` of wall time while a call steps (a call that
        steps for longer is taken as batches, which by the batching contract changes no
        bit), and after :meth:`reset` and :meth:`restore`. ``fn`` runs in the stepping
        thread, between substeps, with nothing in flight: it may read the state (a view
        encodes a frame), and must be quick. Returns a function that ends the following.
        (The notebook viewer, ``hybridfluid.viewer.show(sim)``, follows so.)"""
        with self._lock:
            self._followers.append(fn)

        def unfollow() -> None:
            with self._lock:
                if fn in self._followers:
                    self._followers.remove(fn)

        return unfollow

    def _tell_followers(self) -> None:
        for fn in list(self._followers):
            fn(self)

    def _advance_followed(self, n_steps: int, until: float, stop: Callable[[], bool] | None) -> int:
        """:meth:`_advance`, in batches of at most :data:`FOLLOW_INTERVAL_S` wall seconds
        with the followers told after each, when there are any."""
        if not self._followers:
            return self._advance(n_steps=n_steps, until=until, stop=stop)
        done = 0
        asked = False  # the caller's stop() ended the call
        deadline = 0.0

        def cut() -> bool:
            nonlocal asked
            if stop is not None and stop():
                asked = True
                return True
            return _time.perf_counter() >= deadline

        while True:
            deadline = _time.perf_counter() + FOLLOW_INTERVAL_S
            taken = self._advance(n_steps=n_steps - done, until=until, stop=cut)
            done += taken
            self._tell_followers()
            if asked or taken == 0 or done >= n_steps or self._time >= until:
                return done

    def _advance(
        self, *, n_steps: int, until: float, stop: Callable[[], bool] | None = None
    ) -> int:
        with self._lock:
            params = self._params
            lo, hi = self._lo, self._hi
            b = self._backend
            t0 = _time.perf_counter()
            self._apply_pushes()
            b.begin(self._state)
            start_time, start_steps = self._time, self._steps
            time = start_time
            # from the state itself: the user or a push may have changed velocities
            vmax = math.sqrt(b.max_speed2())
            done = 0
            kept = True
            try:
                while done < n_steps and time < until:
                    # the last substep lands on `until` exactly
                    at = Substep(lo, hi, vmax, until - time, self.spacing)
                    res = self._solver.substep(params, at)
                    if res.bad:
                        # drop the whole call's work: the state stays at its start, the last
                        # state known to be good, and time and step count with it
                        b.abandon()
                        kept = False
                        self._time, self._steps = start_time, start_steps
                        raise self._blow_up(res, self._steps + done + 1, time + res.dt)
                    time += res.dt
                    if until - time < 1e-12 * max(1.0, until):
                        time = until
                    done += 1
                    vmax = res.vmax
                    self._limits = res.limits
                    # kept current at every substep, so that an interruption (Ctrl-C)
                    # leaves time and step count matching the state written back below
                    self._time, self._steps = time, start_steps + done
                    if stop is not None and stop():
                        break
            finally:
                b.finish()
                self._solver.end_step(kept)
                self.wall_seconds += _time.perf_counter() - t0
            return done

    def _apply_pushes(self) -> None:
        for push in self._pushes:
            t_hit = self._backend.pointer_hit(self._state, push.origin, push.direction, push.radius)
            if t_hit < math.inf:
                self._backend.pointer_push(
                    self._state,
                    push.origin,
                    push.direction,
                    push.radius,
                    t_hit - push.radius,
                    t_hit + push.depth,
                    push.velocity,
                )
        self._pushes.clear()

    # --- diagnostics ---------------------------------------------------------------------

    def density_error(self) -> tuple[float, float]:
        """Compression error (mean, max) of max(rho/rho0 - 1, 0) over the particles, as a
        fraction (0.01 = 1 %). Only compression counts: particles at a free surface have
        fewer neighbours and read low density without any error in the flow."""
        with self._lock:
            rho = self._host_state(writable=False).rho.astype(np.float64)
        ratio = rho / self._params.rest_density - 1.0
        err = np.clip(ratio, 0.0, None)
        return float(err.mean()), float(err.max())

    def neighbour_count(self) -> float:
        """Mean number of neighbours (within h, self excluded) of the current particles."""
        from .grid import counting_sort, make_grid, neighbour_pairs

        g = make_grid(self._lo, self._hi, self._params.smoothing_length)
        n = self.n
        start = np.zeros(g.n_cells + 1, dtype=np.uint32)
        perm, cell, tmp, by_id = (np.zeros(n, dtype=np.int64) for _ in range(4))
        ids = np.arange(n, dtype=np.int64)
        fill = np.zeros(g.n_cells, np.uint32)
        with self._lock:
            pos = self._host_state(writable=False).pos
        counting_sort(pos, ids, g, start, perm, cell, tmp, fill, by_id)
        pos = np.ascontiguousarray(pos[:, perm])
        pi, _ = neighbour_pairs(pos, g, start, cell, self._params.smoothing_length**2)
        return len(pi) / n

    def _blow_up(self, res, step: int, time: float) -> BlowUpError:
        recent = _recent_change(self._changes, time)
        cause = self._solver.likely_cause(self._params, res.dt, self._limits or res.limits, recent)
        kind = "a particle's speed became NaN/inf or passed max_speed"
        msg = (
            f"simulation blew up at step {step}, t = {time:.4g} s ({res.bad} particle(s): "
            f"{kind} = {self._params.max_speed:.3g} m/s). Likely cause: {cause}. "
            f"The state is left at t = {self._time:.4g} s, the last good step."
        )
        return BlowUpError(msg, step=step, time=time, cause=cause)


def _check_combination(
    params: FluidParams, spacing: float, box_diagonal: float, vmax: float = 0.0
) -> None:
    """Refuse parameter combinations that cannot give a working fluid (raises ParamError
    with the reason and the way out); ``vmax`` is the top speed now."""
    h = params.smoothing_length
    problem = h_over_spacing_problem(h, spacing)
    if problem is not None:
        raise ParamError(problem)
    solver = solver_class(params.solver)
    # the lattice's density
    fit = params.particle_mass * lattice_kernel_sum(spacing, h, solver.density_kernel)
    packed = fit / params.rest_density
    lo, hi = LATTICE_DENSITY_RATIO
    if not lo <= packed <= hi:
        raise ParamError(
            f"rest_density = {params.rest_density:.4g} kg/m^3 with particle_mass = "
            f"{params.particle_mass:.4g} kg and smoothing_length = {h:.4g} m: the particles "
            f"at their spacing would be {packed:.3g} x the rest density; it must be {lo:g} to "
            f"{hi:g} x (rest_density {fit / hi:.4g} to {fit / lo:.4g} kg/m^3 for this mass), "
            f"or the fluid would have to expand or collapse several-fold; change "
            f"rest_density and particle_mass together"
        )
    g = math.sqrt(sum(c * c for c in params.gravity))
    v_fall = math.sqrt(2.0 * g * box_diagonal)
    floor = max(MAX_SPEED_OVER_FREE_FALL * v_fall, 2.0 * vmax)
    if params.max_speed < floor:
        raise ParamError(
            f"max_speed = {params.max_speed:.4g} m/s is below {floor:.4g} m/s: "
            f"{MAX_SPEED_OVER_FREE_FALL:g} x the free fall across the box under gravity "
            f"{list(params.gravity)} ({v_fall:.3g} m/s) and twice the top speed now "
            f"({vmax:.3g} m/s); the run would stop as a blow-up. Raise max_speed (or lower "
            f"gravity)"
        )
    solver.check_scene(params, spacing, v_fall)


def _recent_change(changes: list[tuple[float, str, Any, Any]], time: float) -> list[str]:
    """The last parameter change within 0.5 s before ``time``, in words (or nothing)."""
    recent = [ch for ch in changes if time - ch[0] < 0.5]
    if not recent:
        return []
    t, name, old, new = recent[-1]
    return [f"{name} changed from {old!r} to {new!r} at t = {t:.3g} s"]
