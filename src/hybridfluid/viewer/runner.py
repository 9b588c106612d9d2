"""`SimRunner`: one :class:`~hybridfluid.Simulation` stepped in its own thread, at its own
pace, publishing latest-wins frames for the viewer's server.

The simulation never waits for clients, and a client never waits for a long batch. Its
thread loops::

    apply the queued commands (set_params, push, reset, load_scene, ...)   <- the application point
    if running (or a Step is under way): one batch of up to params.substeps
        substeps, then publish a frame                                      <- one batch
    else: sleep on a condition variable until a command arrives (no busy wait)

**A batch ends early** (``Simulation.step(n, stop=...)``), after the substep in progress,
when a command other than a push arrives, or when it has run for :data:`BATCH_BUDGET_S` of
wall time: so a command is applied within one substep of its arrival, and frames keep coming
at least every budget whatever ``substeps`` and ``pbf_iterations`` are (a scene file may ask
for 1000 substeps a frame; the panel offers fewer, :attr:`ParamSpec.live_high`). Pushes do
not end a batch at once (a hovering mouse sends 60 a second): they wait for the batch's end,
which comes after the substep in progress once the batch has run a display frame
(:data:`PUSH_BATCH_S`), and the batch that applies them is that long too, so that the frame
showing a push follows it by about two substeps; at most
:data:`~hybridfluid.simulation.MAX_PENDING_PUSHES` of them wait:
a newer one drops the oldest still queued (its Future resolves to False), so a flood of
pushes costs a bounded queue, while a swipe's pushes within one batch all act. A Step is
``params.substeps`` substeps in batches of the same kind; a start, pause, reset, scene load
or another Step in the meantime ends it.

**The application point.** Commands take effect only there (:meth:`SimRunner._apply_commands`),
between two batches, on the state the last batch left: the simulation's step count and time
at that moment are where the command took effect (a push acts at the start of the next
batch, :meth:`Simulation.push`). Every command that changes the simulation, and every batch
(the substeps it took, the step and time it ended on, a digest of the state), is logged with
that stamp by a :class:`~hybridfluid.session.SessionRecorder`: kept in a temporary history
since the last reset or scene load, and written to a session file while recording
(:meth:`SimRunner.start_recording`). ``hybridfluid replay`` calls the Simulation API in the
same sequence (a batch cut short after k substeps is ``step(k)``), so that it reproduces the
live run bit for bit.

Publishing encodes the state once per colour mode that some client uses (always at least
:data:`DEFAULT_COLOUR_MODE`, so that a client gets a frame the moment it connects) with
:func:`~hybridfluid.viewer.protocol.encode_frame`, and keeps only the newest frame of each
mode, with a sequence number: a slow client skips frames instead of queueing them.

Every command runs in the simulation thread, between two batches of substeps, so that it
never races a step and the asyncio side never blocks on the simulation's lock; the methods
return a :class:`concurrent.futures.Future` (await it with :func:`asyncio.wrap_future`, or
call ``.result()``) that holds the command's result or its exception (a
:class:`~hybridfluid.ParamError` for a bad parameter, say).

The asyncio side is told about new frames and events with ``loop.call_soon_threadsafe``
(see :meth:`SimRunner.attach`); events are protocol JSON text (``params``, ``scene``,
``blowup``, ``recording``, ``error``).
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import logging
import math
import threading
import time as _time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ..params import ParamError
from ..scenes import Scene, SceneError, load_scene, resolve
from ..session import RecordingError, SessionRecorder, scene_fields, state_digest
from ..simulation import MAX_PENDING_PUSHES, BlowUpError, Simulation
from . import protocol
from .warmup import CompileProgress, warm_up

__all__ = ["DEFAULT_COLOUR_MODE", "DEFAULT_RECORD_DIR", "RunnerStoppedError", "SimRunner"]

log = logging.getLogger(__name__)

DEFAULT_COLOUR_MODE = "speed"
"""The colour mode of a client that has not sent a ``view`` message; always encoded."""

DEFAULT_RECORD_DIR = Path("sessions")
"""Where session files go unless the runner is given another folder (relative: to the
working directory when recording starts)."""

STATS_WINDOW_S = 1.0
"""The rates (steps/s, frames/s, real-time factor) are measured over this much wall time."""

BATCH_BUDGET_S = 0.05
"""The wall time a batch of substeps may run before it ends early (after the substep in
progress) and publishes its frame: frames at up to 20 a second whatever the settings (fewer
where one substep takes longer). Where 4 substeps fit in it (a 20k PBF substep took 7 ms on
2 cores in issue 4's measurements) the built-in scenes' batches are whole; where they do
not (23 ms on 2026-12-18) they are cut to 2 or 3. ``benchmarks/bench_viewer.py --budgets
0.05,inf`` measures what it costs: there, 14-15 frames/s against 6-10 with no budget, push
latency 82-110 ms against 110-176 ms (medians), steps/s within the machine's noise."""

PUSH_BATCH_S = 1.0 / 60.0
"""A push's batches are cut to one display frame's wall time: a push queued behind a batch
ends it after the substep in progress once the batch has run this long, and the batch that
applies a push ends (and publishes the frame that shows it) after the first substep that
reaches it. So a push shows after the substep in progress and one more, not after the rest
of a 50 ms batch and another whole batch. A hovering mouse (60 pushes a second) makes the
batches about a display frame long: more frames encoded where a substep is short.
Measured with ``benchmarks/bench_viewer.py --sizes 50000`` (push latency, medians, load ~1):
126 -> 72 ms for FLIP, 112 -> 63-76 ms for PBF."""

FIT_TARGET_RTF = 1.0
"""Fitting the particle count to the machine (:meth:`SimRunner.fit`) looks for a count
that runs at least this fast (simulated seconds per wall second)."""
FIT_AIM_RTF = 1.3
"""The real-time factor a new count is predicted to reach: room above the target for the
machine's noise (other programs, the browser drawing on the same cores)."""
FIT_SETTLE_S = 0.4
"""Wall time skipped after a fit starts or rebuilds the scene, before measuring (the first
batches of a new state run colder)."""
FIT_MEASURE_S = 2.0
"""Wall time each fit measurement runs, in the live loop (encoding and publishing frames
count: the viewer's own costs are part of real time)."""
FIT_EXPONENT = 4.0 / 3.0
"""The cost of a simulated second grows as N**FIT_EXPONENT: N per substep, and a finer
spacing (the same volume of fluid) takes shorter CFL steps, N**(1/3) more of them."""
FIT_MIN_PARTICLES = 1000
"""A fit never goes below this count (below it the scenes are barely fluid)."""
FIT_MAX_GROWTH = 4.0
"""A fit may raise the count to at most this many times the scene's own."""
FIT_START_CUT = 4.0
"""The fit at the first start lowers the count by at most this factor."""
FIT_TRIES = 2
"""The most counts a fit tries after the first measurement (predict, rebuild, verify)."""
FIT_KEEP_BAND = 0.1
"""A predicted count within this fraction of the current one is not worth a rebuild."""

WARN_AFTER_S = 2.0
"""A broken set-up is warned about once its trouble has lasted this much wall time ..."""
WARN_MIN_FRAMES = 8
"""... over at least this many published frames: never for one spike (FLIP's density
reads ~120 % for a frame at a wall impact with its default settings)."""
DENSITY_WARN_MEAN = 0.10
"""The mean compression error (a fraction) above which the fluid is being squeezed: the
built-in scenes run at well under 2 % (PBF ~0.2-1 %); a fixed 0.01 s step in ``deck`` swings
to 20 %."""
LIMIT_WARN_RATIO = 1.05
"""A step above its smallest stability limit by this factor is out of its stable range
(only a fixed step can be: an adaptive one is that limit)."""

_Entry = tuple[Callable[[], Any], concurrent.futures.Future]


class _Fit:
    """A fit to the machine under way (simulation thread only): measure at the current
    count, predict, rebuild, verify."""

    def __init__(self, future: concurrent.futures.Future, *, grow: bool, why: str) -> None:
        self.future = future
        self.grow = grow  # may raise the count (the button) or only lower it (the first start)
        self.why = why
        self.phase = "measuring"
        self.began = _time.perf_counter()
        self.mark: tuple[float, float] | None = None  # (wall, sim time) when measuring began
        self.n_from = 0
        self.rtf_from: float | None = None
        self.tries = 0
        self.predicted: int | None = None
        self.history: list[tuple[int, float]] = []  # (particles, measured rtf)


class RunnerStoppedError(RuntimeError):
    """A command was sent to a runner that has stopped (or stopped before running it)."""


def _finite(x: float) -> float | None:
    """``x``, or None where it is NaN/inf (JSON has no such numbers)."""
    return x if math.isfinite(x) else None


def scene_info(sim: Simulation) -> dict[str, Any]:
    """The ``scene`` object of the ``welcome`` and ``scene`` events
    (:func:`protocol.scene_info <hybridfluid.viewer.protocol.scene_info>`)."""
    lo, hi = sim.domain
    scene = sim.scene
    return protocol.scene_info(
        name=scene.name,
        description=scene.description,
        particles=scene.particles,
        n=sim.n,
        lo=lo,
        hi=hi,
        spacing=sim.spacing,
        obstacles=scene.obstacles,
        periodic=scene.periodic,
    )


class SimRunner:
    """Steps a simulation in a worker thread and publishes latest-wins frames.

    ``SimRunner(scene, *, overrides=None, backend="numba", record_dir="sessions")``:
    ``scene`` is a :class:`~hybridfluid.scenes.Scene`, a built-in scene name or a scene file
    path; ``overrides`` (scene keys and parameters, as ``--set`` gives them) are applied to it
    and to every scene loaded later with :meth:`load_scene`. The simulation is built here, so
    a bad scene or override raises (SceneError, ParamError, ValueError) before any thread
    starts. Session files (:meth:`start_recording`) go to ``record_dir``.

    The thread starts with the first command: ``runner.start()`` runs the simulation (the
    viewer does this, so that the page shows water moving when it opens), ``runner.pause()``
    starts it paused. It publishes the initial state first. :meth:`stop` ends it.

    Thread safety: every public method may be called from any thread. The commands
    (:meth:`start`, :meth:`pause`, :meth:`step_once`, :meth:`reset`, :meth:`set_params`,
    :meth:`push`, :meth:`load_scene`, :meth:`start_recording`, :meth:`stop_recording`) return
    a Future resolved by the simulation thread.
    """

    def __init__(
        self,
        scene: Scene | str | Path | Simulation,
        *,
        overrides: dict[str, Any] | None = None,
        backend: str = "numba",
        record_dir: str | Path = DEFAULT_RECORD_DIR,
        warm: bool = True,
        say: Callable[[str], None] | None = None,
        fit_on_start: bool = False,
    ) -> None:
        self._overrides = dict(overrides or {})
        self._warm = warm
        self._say = say
        self._backend = backend
        if isinstance(scene, Simulation):
            # one built elsewhere (the notebook's, viewer/notebook.py): taken as it is
            self._backend = scene.backend_name
            self.sim = scene
        else:
            if not isinstance(scene, Scene):
                scene = load_scene(scene, **self._overrides)
            elif self._overrides:
                scene = scene.with_overrides(**self._overrides)
            self.sim = Simulation(scene, backend=backend)
        """The simulation; replaced by :meth:`load_scene`. Read it freely while paused;
        while running, only the simulation thread should touch its state arrays."""

        self._cond = threading.Condition()
        self._commands: collections.deque[_Entry] = collections.deque()
        # the pushes in _commands, oldest first (at most MAX_PENDING_PUSHES)
        self._queued_pushes: collections.deque[_Entry] = collections.deque()
        self._interrupt = False  # a command other than a push is queued: end the batch
        self._running = False
        self._stopping = False
        # a Step under way: substeps still to take, and the Future that step_once returned
        self._step_left = 0
        self._step_done: concurrent.futures.Future | None = None
        self._thread: threading.Thread | None = None

        # published frames: colour mode -> (seq, bytes); guarded by _frames_lock
        self._frames_lock = threading.Lock()
        self._frames: dict[str, tuple[int, bytes]] = {}
        self._modes: frozenset[str] = frozenset({DEFAULT_COLOUR_MODE})
        self._seq = 0

        # statistics: running totals and (wall, steps, sim_seconds, frames) samples
        self._stats_lock = threading.Lock()
        self._total_steps = 0
        self._batch_started: float | None = None  # perf_counter at the start of a batch
        self._total_sim_seconds = 0.0
        self._total_frames = 0
        self._samples: collections.deque[tuple[float, int, float, int]] = collections.deque()
        self._density_error = (0.0, 0.0)
        self._info = self._describe()

        # the kernels' compile progress (simulation thread's compiles only)
        self._compile = CompileProgress(self._on_compile)
        self._warming = False  # the warm-up before the first step is under way
        self._compile_told = 0  # kernels compiled when the terminal was last told
        self._fit: _Fit | None = None
        # the newest push while running: (origin, direction, velocity, radius, until)
        self._active_push: tuple[Any, Any, Any, float, float] | None = None
        self._pushes_waiting = 0  # pushes queued while paused, for the next step
        # broken set-ups: kind -> [since (wall), frames, message, warned]
        self._trouble: dict[str, list[Any]] = {}
        self._fit_on_start = fit_on_start
        self._live_edits: dict[str, Any] = {}  # set_params since the last reset/scene load

        # the session log (simulation thread only; recording_info() reads two attributes)
        self._recorder = SessionRecorder(record_dir)
        self._recorder.new_run(self.sim)

        # the asyncio side
        self._loop: Any = None
        self._on_frame: Callable[[int], None] | None = None
        self._on_event: Callable[[str], None] | None = None
        self._frame_note_pending = False

    # --- wiring ------------------------------------------------------------------------------

    def attach(
        self,
        loop: Any,
        *,
        on_frame: Callable[[int], None] | None = None,
        on_event: Callable[[str], None] | None = None,
    ) -> None:
        """Have ``on_frame(seq)`` (after new frames are published) and ``on_event(text)``
        (a protocol event as JSON text) called in ``loop`` (an asyncio loop), through
        ``loop.call_soon_threadsafe``. Frame notes are coalesced: at most one is pending
        at a time, and the callee reads the newest frame with :meth:`latest`."""
        self._loop, self._on_frame, self._on_event = loop, on_frame, on_event

    def set_colour_modes(self, modes: Iterable[str]) -> None:
        """The colour modes clients use now (each one is encoded at every publish). A mode
        without a frame yet gets one from the current state at once, running or not."""
        wanted = frozenset(modes) | {DEFAULT_COLOUR_MODE}
        unknown = wanted - set(protocol.COLOUR_MODES)
        if unknown:
            raise ValueError(f"unknown colour mode(s) {sorted(unknown)}: {protocol.COLOUR_MODES}")
        self._modes = wanted
        with self._frames_lock:
            missing = wanted - set(self._frames)
        if missing and self._thread is not None:
            self._submit(self._encode_missing)

    def latest(self, mode: str = DEFAULT_COLOUR_MODE) -> tuple[int, bytes] | None:
        """The newest frame of a colour mode as (seq, bytes); None before the first."""
        with self._frames_lock:
            return self._frames.get(mode)

    # --- life cycle ---------------------------------------------------------------------------

    def stop(self, *, timeout: float | None = 30.0) -> bool:
        """Stop the thread after its current batch of substeps and join it; commands still
        queued fail with :class:`RunnerStoppedError`. Returns whether the thread ended
        within ``timeout`` (a first step that compiles the kernels cannot be cut short; the
        thread is a daemon, so it never keeps the process alive)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        thread = self._thread
        if thread is None or thread is threading.current_thread():
            return True
        thread.join(timeout)
        return not thread.is_alive()

    @property
    def running(self) -> bool:
        """Whether the simulation is stepping (not paused)."""
        return self._running

    @property
    def alive(self) -> bool:
        """Whether the simulation thread is there (started and not yet ended)."""
        thread = self._thread
        return thread is not None and thread.is_alive()

    # --- commands (each returns a Future resolved by the simulation thread) -----------------

    def start(self) -> concurrent.futures.Future:
        """Run: step continuously (starting the thread if this is the first command)."""
        return self._submit(self._do_play)

    def pause(self) -> concurrent.futures.Future:
        """Stop stepping after the current batch; once resolved, no further step is taken."""
        return self._submit(self._do_pause)

    def step_once(self) -> concurrent.futures.Future:
        """Pause (if running) and advance one frame's worth (``substeps``), in batches that
        publish their frames. Resolves to True once every substep is taken, False when a
        blow-up, a start, pause, reset, scene load or another Step ended it first."""
        return self._submit_finished_later(self._do_step_once)

    def reset(self) -> concurrent.futures.Future:
        """Back to the scene's initial state and parameters (the command line's ``--set``
        included: they are part of the scene); publishes it and emits a ``scene`` event."""
        return self._submit(self._do_reset)

    def set_params(self, **params: Any) -> concurrent.futures.Future:
        """Change live parameters (:meth:`Simulation.set_params`: a bad one raises
        ParamError and changes nothing); emits a ``params`` event. Resolves to the
        parameters now in force."""
        return self._submit(lambda: self._do_set_params(params))

    def push(
        self, *, origin, direction, velocity, duration: float = 0.0
    ) -> concurrent.futures.Future:
        """Pointer forcing along a ray: at the next step the particles within
        ``pointer_radius`` of the ray (near where it meets the fluid) get ``velocity``
        x ``pointer_strength``. Resolves to whether the ray meets the fluid (False also when
        it was dropped: more than MAX_PENDING_PUSHES pushes queued behind a batch).

        ``duration``: the wall time the mouse took for this motion, s. While running, the
        newest push acts again at the start of every batch until that long after it was
        applied (and at least once): when a substep takes longer than a display frame,
        every substep of the motion is pushed, not only the first batch's. Paused, pushes
        wait for Start or Step (at most MAX_PENDING_PUSHES; ``status.pushes_waiting``)."""
        return self._submit(
            lambda: self._do_push(origin, direction, velocity, duration),
            interrupts=False,
            bounded=True,
        )

    def load_scene(
        self,
        name: str | Path,
        *,
        particles: int | None = None,
        params: dict[str, Any] | None = None,
    ) -> concurrent.futures.Future:
        """Replace the simulation by a new scene (built in the simulation thread, with the
        command line's overrides; ``particles`` and ``params`` (parameter values) replace
        theirs when given). A bad scene raises and keeps the old one. Publishes the new
        state, emits a ``scene`` event."""
        return self._submit(lambda: self._do_load_scene(name, particles, params))

    def fit(self) -> concurrent.futures.Future:
        """Fit the particle count to this machine: run (starting if paused), measure the
        real-time factor for :data:`FIT_MEASURE_S` in the live loop, predict the count that
        reaches :data:`FIT_AIM_RTF` (cost ~ N**:data:`FIT_EXPONENT`), rebuild the scene
        with it (the live parameters set since the last reset are kept), measure again, and
        try once more if it is still below :data:`FIT_TARGET_RTF`. ``fit`` events tell each
        phase. Resolves to the result: ``{n_from, n_to, rtf_from, rtf_to, ok, message}``;
        a pause, Step, reset or scene load in the meantime ends it (``ok`` False)."""
        return self._submit_finished_later(
            lambda done: self._begin_fit(done, grow=True, why="button")
        )

    def _submit_finished_later(
        self, begin: Callable[[concurrent.futures.Future], None]
    ) -> concurrent.futures.Future:
        """A command that the simulation thread begins (``begin(done)``) and finishes later,
        over batches, by resolving ``done`` (a Step, a fit); returns ``done``, which also
        holds the exception when the command is refused before it begins (a stopped
        runner)."""
        done: concurrent.futures.Future = concurrent.futures.Future()
        done.set_running_or_notify_cancel()

        def refused(fut: concurrent.futures.Future) -> None:
            exc = fut.exception()
            if exc is not None and not done.done():
                done.set_exception(exc)

        self._submit(lambda: begin(done)).add_done_callback(refused)
        return done

    def start_recording(self) -> concurrent.futures.Future:
        """Start writing a session file (in ``record_dir``, named after the scene and the
        time): the run since its last reset or scene load, then every command and batch as
        it happens. Resolves to the file's path (str); emits a ``recording`` event. Raises
        :class:`~hybridfluid.session.RecordingError` (already recording, a folder that
        cannot be written)."""
        return self._submit(self._do_start_recording)

    def stop_recording(self) -> concurrent.futures.Future:
        """Finish the session file (``record stop``, flushed to disk); resolves to its path;
        emits a ``recording`` event. RecordingError when not recording."""
        return self._submit(self._do_stop_recording)

    # --- queries ---------------------------------------------------------------------------

    def recording_info(self) -> dict[str, Any]:
        """``{"active": bool, "path": str | None, "lines": int}``: the file being written, or
        the last one finished (None before the first)."""
        rec = self._recorder
        path = rec.path if rec.path is not None else rec.last_path
        return {
            "active": rec.active,
            "path": None if path is None else str(path),
            "lines": rec.lines,
        }

    @property
    def info(self) -> dict[str, Any]:
        """``{"scene": scene_info, "params": {...}}`` as of the last command: one object
        until a change replaces it with another (read it, never modify it; the server keys
        its cached ``welcome`` on its identity)."""
        return self._info

    def describe(self) -> dict[str, Any]:
        """``{"scene": scene_info, "params": {...}, "running": bool}`` as of the last
        command: what the ``welcome`` and ``scene`` events carry."""
        info = dict(self._info)
        info["running"] = self._running
        return info

    def stats(self) -> dict[str, Any]:
        """The ``status`` event's numbers (without ``clients``).

        Rates over the last :data:`STATS_WINDOW_S` of wall time or so. A sample
        (t, steps, simulated seconds, frames), running totals, is taken at each publish
        (and at a start); with s_0 the newest sample at least the window old (else the
        oldest), but never s_k itself, and s_k the newest,
        ``steps_per_s = (steps_k - steps_0) / (t_k - t_0)``, ``frames_per_s`` alike,
        and ``rtf = (sim_k - sim_0) / (t_k - t_0)``: simulated seconds per wall second
        (1 = real time). Between publishes, not up to now: a scene that takes longer than
        the window per frame gets the rate of its newest frame. Paused, the rates are 0.
        ``density_error`` is the mean compression error max(rho/rho0 - 1, 0) (a fraction,
        0.01 = 1 %), ``density_error_max`` its maximum, both as of the last publish.
        ``batch_s``: how long the batch of substeps in progress has run, s (0 between
        batches), not counting the kernel compiles in it (from the end of the last).
        ``compile``: :meth:`CompileProgress.snapshot
        <hybridfluid.viewer.warmup.CompileProgress.snapshot>` (``active``, ``current``,
        ``current_s``, ``kernels``, ``recent``) and ``warming`` (the warm-up before the
        first step is under way).
        """
        now = _time.perf_counter()
        started = self._batch_started
        compiling = self._compile.snapshot()
        compiled_at = self._compile.last_end
        if started is not None and compiled_at is not None and compiled_at > started:
            started = compiled_at  # the batch's compile time is not its substeps' time
        with self._stats_lock:
            self._prune(now)
            first = self._samples[0] if self._samples else None
            last = self._samples[-1] if self._samples else None
            mean_err, max_err = self._density_error
        sps = fps = rtf = 0.0
        if self._running and first is not None and last is not None and last[0] > first[0]:
            span = last[0] - first[0]
            sps = (last[1] - first[1]) / span
            rtf = (last[2] - first[2]) / span
            fps = (last[3] - first[3]) / span
        sim = self.sim
        return {
            "running": self._running,
            "time": _finite(sim.time),
            "steps": sim.steps,
            "steps_per_s": sps,
            "frames_per_s": fps,
            "rtf": rtf,
            "density_error": _finite(mean_err),
            "density_error_max": _finite(max_err),
            "n": sim.n,
            "batch_s": 0.0 if started is None else max(0.0, now - started),
            "compile": {**compiling, "warming": self._warming},
            "pushes_waiting": self._pushes_waiting,
            "warnings": self.warnings(),
        }

    # --- the simulation thread ---------------------------------------------------------------

    def _submit(
        self, fn: Callable[[], Any], *, interrupts: bool = True, bounded: bool = False
    ) -> concurrent.futures.Future:
        """Queue a command for the simulation thread. ``interrupts``: end the batch in
        progress after its current substep. ``bounded`` (pushes): at most
        MAX_PENDING_PUSHES such commands stay queued; a newer one drops the oldest, whose
        Future resolves to False (it touched nothing)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        dropped: _Entry | None = None
        with self._cond:
            if self._stopping:
                fut.set_exception(RunnerStoppedError("the simulation runner has stopped"))
                return fut
            entry = (fn, fut)
            if bounded:
                self._queued_pushes.append(entry)
                if len(self._queued_pushes) > MAX_PENDING_PUSHES:
                    dropped = self._queued_pushes.popleft()
                    self._commands.remove(dropped)
            self._commands.append(entry)
            if interrupts:
                self._interrupt = True
            self._cond.notify_all()
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._main, name="hybridfluid-sim", daemon=True
                )
                self._thread.start()
        if dropped is not None and dropped[1].set_running_or_notify_cancel():
            dropped[1].set_result(False)
        return fut

    def _main(self) -> None:
        self._compile.watch()
        self._compile.install()
        try:
            self._publish()
            warm = self._warm  # after the first commands: a start resolves at once
            while True:
                with self._cond:
                    while not (
                        self._stopping or self._commands or self._running or self._step_left
                    ):
                        self._cond.wait()
                    if self._stopping:
                        break
                    commands = list(self._commands)
                    pushed = bool(self._queued_pushes)
                    self._commands.clear()
                    self._queued_pushes.clear()
                    self._interrupt = False
                self._apply_commands(commands)
                if warm:
                    warm = False
                    self._warm_up()
                    if self._fit_on_start and self._running and self._fit is None:
                        self._begin_fit(None, grow=False, why="start")
                if self._running or self._step_left:
                    # (a push just applied by its command is not applied twice)
                    pushed = pushed or self._reapply_push()
                    self._pushes_waiting = 0  # this batch applies them
                else:
                    self._active_push = None
                if self._running:
                    self._advance(self.sim.params.substeps, pushed=pushed)
                    if self._fit is not None:
                        self._fit_tick()
                elif self._step_left:
                    taken, ok = self._advance(self._step_left, pushed=pushed)
                    self._step_left = self._step_left - taken if ok else 0
                    if not self._step_left:
                        self._end_step(ok)
        finally:
            self._compile.uninstall()
            with self._cond:
                self._stopping = True
                left = list(self._commands)
                self._commands.clear()
                self._queued_pushes.clear()
            self._recorder.close(self.sim)  # a recording in progress ends with its stop line
            stopped = RunnerStoppedError("the simulation runner has stopped")
            for _, fut in left:
                if fut.set_running_or_notify_cancel():
                    fut.set_exception(stopped)
            step = self._step_done
            self._step_left, self._step_done = 0, None
            if step is not None and not step.done():
                step.set_exception(stopped)

    # --- compiling the kernels -------------------------------------------------------------

    def _warm_up(self) -> None:
        """Compile (or load from Numba's cache) the kernels of the live loop before the first
        step (:func:`~hybridfluid.viewer.warmup.warm_up` on a small copy of the scene), each
        reported as it is done; the rates and the first batch then count no compile time.
        A copy that cannot be built or stepped is skipped: the first step compiles instead
        (and is reported the same way)."""
        self._warming = True
        t0 = _time.perf_counter()
        before = len(self._compile.done)
        try:
            warm_up(self.sim.scene, backend=self._backend)
        except Exception as exc:  # noqa: BLE001 - the real step compiles what is left
            log.info("viewer: warm-up on a small copy skipped: %r", exc)
        finally:
            self._warming = False
        seconds = _time.perf_counter() - t0
        compiled = len(self._compile.done) - before
        if compiled:
            self._tell(f"  kernels ready: {compiled} compiled in {seconds:.0f} s (cached now)")
        self._emit(
            protocol.event(
                "compile",
                phase="ready",
                kernel=None,
                seconds=round(seconds, 2),
                kernels=len(self._compile.done),
                done=[name for name, _ in self._compile.done],
            )
        )

    def _on_compile(self, kind: str, name: str, seconds: float) -> None:
        """A kernel's compile started or ended (simulation thread): tell the page, and the
        terminal when it ended."""
        done = self._compile.done
        if kind == "start" and not self._compile_told and len(done) == 0:
            self._tell(
                "hybridfluid view: compiling the simulation kernels (the first run only: "
                "Numba caches them) ..."
            )
        if kind == "done":
            self._compile_told = len(done)
            self._tell(f"  compiled {name} ({seconds:.1f} s) [{len(done)} kernels]")
        self._emit(
            protocol.event(
                "compile",
                phase=f"kernel_{kind}",
                kernel=name,
                seconds=round(seconds, 2),
                kernels=len(done),
                done=None,
            )
        )

    def _tell(self, line: str) -> None:
        if self._say is not None:
            # a closed terminal: the page still shows it
            with contextlib.suppress(OSError, ValueError):
                self._say(line)

    # --- fitting the particle count to the machine ----------------------------------------

    def _begin_fit(self, future: concurrent.futures.Future | None, *, grow: bool, why: str) -> None:
        self._end_fit(False, "another fit started")
        self._end_step(False)
        if not self._running:
            self._restart_rates()
            self._running = True
            self._log("control", action="start")
        fit = self._fit = _Fit(future or concurrent.futures.Future(), grow=grow, why=why)
        fit.n_from = self.sim.n
        self._emit_fit("measuring")

    def _fit_tick(self) -> None:
        """After a batch while a fit is under way: measure, and act when a measurement is
        complete (simulation thread)."""
        fit = self._fit
        if fit is None:
            return
        now = _time.perf_counter()
        compiled_at = self._compile.last_end or 0.0
        if fit.mark is None or compiled_at > fit.mark[0]:
            # settle first; a compile in the window (a new solver's kernels) restarts it
            if now - max(fit.began, compiled_at) >= FIT_SETTLE_S:
                fit.mark = (now, self.sim.time)
            return
        wall = now - fit.mark[0]
        if wall < FIT_MEASURE_S:
            return
        rtf = (self.sim.time - fit.mark[1]) / wall
        n = self.sim.n
        fit.history.append((n, rtf))
        if fit.rtf_from is None:
            fit.rtf_from = rtf
        if rtf >= FIT_TARGET_RTF and (not fit.grow or fit.tries > 0):
            self._end_fit(True, None)
            return
        want = self._fit_count(rtf)
        if not fit.grow:
            # the first start: never up, and at most FIT_START_CUT down (a loaded moment
            # must not leave a newcomer with a handful of beads; the button goes further)
            want = min(n, max(want, self._round_count(fit.n_from / FIT_START_CUT)))
        if abs(want - n) <= FIT_KEEP_BAND * n or fit.tries >= FIT_TRIES:
            self._end_fit(rtf >= FIT_TARGET_RTF, None)
            return
        fit.tries += 1
        fit.predicted = want
        try:
            self._rebuild(want)
        except (SceneError, ParamError, ValueError) as exc:
            self._end_fit(False, f"cannot rebuild with {want:,} particles: {exc}")
            return
        fit.phase, fit.began, fit.mark = "verifying", _time.perf_counter(), None
        self._emit_fit("verifying")

    def _fit_count(self, rtf: float) -> int:
        """The count predicted to run at FIT_AIM_RTF, from the one measured at ``rtf``."""
        n = self.sim.n
        if not rtf > 0:
            return FIT_MIN_PARTICLES
        want = n * (rtf / FIT_AIM_RTF) ** (1.0 / FIT_EXPONENT)
        top = min(protocol.MAX_PARTICLES, FIT_MAX_GROWTH * self.sim.scene.particles)
        return self._round_count(max(FIT_MIN_PARTICLES, min(top, want)))

    @staticmethod
    def _round_count(want: float) -> int:
        """A round count: 2 significant digits."""
        digits = 10 ** max(0, int(math.log10(max(want, 1.0))) - 1)
        return int(round(want / digits) * digits)

    def _rebuild(self, particles: int) -> None:
        """The current scene again with ``particles`` (the live edits kept), logged as a
        scene load then a set_params, as the replay repeats them."""
        scene = self.sim.scene.with_overrides(particles=particles)
        sim = Simulation(scene, backend=self._backend)
        own = getattr(self, "_own_scene", None)
        if own is not None:
            self._own_scene = own.with_overrides(particles=particles)
            self._own_params = resolve(self._own_scene).params
        edits = dict(self._live_edits)
        if edits:
            try:
                sim.set_params(**edits)
            except ParamError as exc:  # refused at the new spacing: the scene's own stay
                log.info("viewer: fit dropped the live edits %s: %s", edits, exc)
                edits = {}
        stamp = (self.sim.steps, self.sim.time)
        self.sim = sim
        self._log("scene", stamp=stamp, **scene_fields(sim))
        self._recorder.new_run(sim)
        if edits:
            self._log("set_params", params={k: getattr(sim.params, k) for k in edits})
        self._live_edits = edits
        self._after_new_state()

    def _end_fit(self, ok: bool, problem: str | None) -> None:
        fit, self._fit = self._fit, None
        if fit is None:
            return
        n_to = self.sim.n
        # measured at the count it leaves (not when a pause cut the verification short)
        rtf_to = next((r for n, r in reversed(fit.history) if n == n_to), None)
        if problem is not None:
            message = f"fit to this machine stopped: {problem}"
        elif fit.n_from == n_to:
            message = (
                f"{n_to:,} particles run at {rtf_to:.2g}× real time here: kept"
                if rtf_to is not None
                else f"{n_to:,} particles: kept"
            )
        elif rtf_to is None:
            message = f"{fit.n_from:,} particles ran at {fit.rtf_from:.2g}× real time; now {n_to:,}"
        else:
            message = (
                f"{fit.n_from:,} particles ran at {fit.rtf_from:.2g}× real time; "
                f"{n_to:,} run at {rtf_to:.2g}× (measured)"
            )
            if not ok:
                message += f", still below {FIT_TARGET_RTF:g}× (this machine is too slow "
                message += "for this scene in real time, or busy)"
        result = {
            "n_from": fit.n_from,
            "n_to": n_to,
            "rtf_from": fit.rtf_from,
            "rtf_to": rtf_to,
            "ok": bool(ok),
            "message": message,
            "why": fit.why,
            "history": [[n, round(r, 4)] for n, r in fit.history],
        }
        self._emit(protocol.event("fit", phase="done" if problem is None else "stopped", **result))
        self._tell(f"hybridfluid view: {message}")
        if not fit.future.done():
            fit.future.set_result(result)

    def _emit_fit(self, phase: str) -> None:
        fit = self._fit
        if fit is None:
            return
        self._emit(
            protocol.event(
                "fit",
                phase=phase,
                n=self.sim.n,
                n_from=fit.n_from,
                rtf_from=fit.rtf_from,
                measure_s=FIT_MEASURE_S,
                why=fit.why,
            )
        )

    def _end_step(self, completed: bool) -> None:
        """The Step under way is over (all its substeps taken, or ended by another
        command or a blow-up): resolve its Future."""
        step = self._step_done
        self._step_left, self._step_done = 0, None
        if step is not None and not step.done():
            step.set_result(completed)

    def _apply_commands(self, commands: list[_Entry]) -> None:
        """The application point: run the queued commands, in order, between two batches.
        Nothing steps meanwhile, so each one takes effect at ``sim.steps`` / ``sim.time`` as
        they are now, the stamp it is logged with (see the module docstring)."""
        for fn, fut in commands:
            self._run_command(fn, fut)

    def _log(self, kind: str, *, stamp: tuple[int, float] | None = None, **fields: Any) -> None:
        """Log one line of the session (stamped with the simulation's step and time, or
        ``stamp``); a recording whose file fails is stopped and the clients told so."""
        try:
            self._recorder.log(kind, self.sim, stamp=stamp, **fields)
        except RecordingError as exc:
            log.warning("%s", exc)
            self._emit(protocol.error_event(str(exc)))
            self._emit_recording(error=str(exc))

    def _emit_recording(self, *, error: str | None = None) -> None:
        sim = self.sim
        self._emit(
            protocol.event(
                "recording",
                **self.recording_info(),
                time=_finite(sim.time),
                steps=sim.steps,
                error=error,
            )
        )

    def _run_command(self, fn: Callable[[], Any], fut: concurrent.futures.Future) -> None:
        if not fut.set_running_or_notify_cancel():
            return
        try:
            result = fn()
        except (ParamError, SceneError, ValueError, BlowUpError) as exc:
            fut.set_exception(exc)
        except Exception as exc:  # a bug: keep the thread alive, report it to the caller
            log.exception("viewer command failed")
            fut.set_exception(exc)
        else:
            fut.set_result(result)

    def _advance(self, substeps: int, *, pushed: bool = False) -> tuple[int, bool]:
        """One batch of at most ``substeps`` substeps, ended early after the substep in
        progress when a command (not a push) is queued or :data:`BATCH_BUDGET_S` is spent,
        or once it has run :data:`PUSH_BATCH_S` with a push queued, or ``pushed`` (the
        batch applies a push); then publish. On a blow-up pause and emit the event.
        Returns (substeps taken, success)."""
        sim = self.sim
        t0 = sim.time
        stamp = (sim.steps, sim.time)
        started = self._batch_started = _time.perf_counter()
        deadline = started + (PUSH_BATCH_S if pushed else BATCH_BUDGET_S)
        push_deadline = started + PUSH_BATCH_S

        def stop() -> bool:
            now = _time.perf_counter()
            return (
                self._interrupt
                or self._stopping
                or now >= deadline
                or (bool(self._queued_pushes) and now >= push_deadline)
            )

        try:
            taken = sim.step(substeps, stop=stop)
        except BlowUpError as exc:
            # the state stays at the batch's start (Simulation drops the call's work); the
            # replay's step(substeps) blows up at the same substep
            self._log_batch(stamp, substeps, "blew_up")
            self._blow_up(str(exc), cause=exc.cause, step=exc.step, time=exc.time)
            self._end_fit(False, "the simulation blew up")
            return 0, False
        except Exception as exc:  # a bug in the engine: pause rather than spin on it
            log.exception("simulation step failed")
            self._log_batch(stamp, substeps, "failed")
            self._running = False
            self._emit(protocol.error_event(f"internal error while stepping: {exc!r}"))
            return 0, False
        finally:
            self._batch_started = None
        self._log_batch(stamp, taken, "ok")
        with self._stats_lock:
            self._total_steps += taken
            self._total_sim_seconds += sim.time - t0
        return taken, self._publish()

    def _log_batch(self, stamp: tuple[int, float], substeps: int, outcome: str) -> None:
        sim = self.sim
        self._log(
            "batch",
            stamp=stamp,
            n=substeps,
            end_step=sim.steps,
            end_t=sim.time,
            outcome=outcome,
            digest=state_digest(sim.read_state()) if outcome == "ok" else None,
        )

    def _blow_up(self, message: str, *, cause: str, step: int, time: float) -> None:
        self._running = False
        self._emit(
            protocol.event(
                "blowup", message=message, cause=cause, step=step, time=_finite(float(time))
            )
        )

    def _publish(self) -> bool:
        """Encode the current state for every colour mode in use and make it the newest
        frame; a state with NaN/inf in it is never published (it counts as a blow-up)."""
        sim = self.sim
        st = sim.read_state()
        if not all(np.isfinite(a).all() for a in (st.pos, st.vel, st.rho, st.p)):
            self._blow_up(
                f"simulation blew up at step {sim.steps}, t = {sim.time:.4g} s: the state "
                f"holds NaN/inf values",
                cause="non-finite values in the particle state",
                step=sim.steps,
                time=sim.time,
            )
            return False
        with self._frames_lock:
            self._seq += 1
            seq = self._seq
        frames = {mode: (seq, self._encode(mode, seq)) for mode in self._modes}
        mean_err, max_err = sim.density_error()
        with self._frames_lock:
            self._frames = frames
        now = _time.perf_counter()
        with self._stats_lock:
            self._total_frames += 1
            self._density_error = (mean_err, max_err)
            self._samples.append(
                (now, self._total_steps, self._total_sim_seconds, self._total_frames)
            )
            self._prune(now)
        self._note_frame()
        if self._running or self._step_left:
            try:
                self._check_health(now)
            except Exception:  # a bug in a diagnostic must not stop the simulation
                log.exception("viewer: the set-up check failed")
        return True

    # --- broken set-ups ----------------------------------------------------------------

    def _check_health(self, now: float) -> None:
        """After a publish: the density error and the stability limits; one that stays out
        of bounds for WARN_AFTER_S over WARN_MIN_FRAMES frames gets a ``warning`` event
        saying which parameter to change (and a ``cleared`` one when it is back)."""
        found = self._problems()
        for kind in list(self._trouble):
            if kind not in found:
                since, frames, message, warned = self._trouble.pop(kind)
                if warned:
                    self._emit(protocol.event("warning", problem=kind, active=False, message=None))
        for kind, message in found.items():
            entry = self._trouble.setdefault(kind, [now, 0, message, False])
            entry[1] += 1
            entry[2] = message
            if not entry[3] and now - entry[0] >= WARN_AFTER_S and entry[1] >= WARN_MIN_FRAMES:
                entry[3] = True
                self._tell(f"hybridfluid view: WARNING: {message}")
                self._emit(protocol.event("warning", problem=kind, active=True, message=message))

    def _problems(self) -> dict[str, str]:
        """What is out of bounds now: {kind: the message, with the parameter to change}."""
        sim = self.sim
        p = sim.params
        out: dict[str, str] = {}
        limits = sim.last_limits
        if limits is not None:
            named = {k: v for k, v in limits.as_dict().items() if math.isfinite(v) and v > 0}
            if named:
                name, limit = min(named.items(), key=lambda kv: kv[1])
                if limits.dt > LIMIT_WARN_RATIO * limit:
                    fixed = getattr(p, "time_stepping", None) == "fixed"
                    fix = (
                        "set time_stepping to 'cfl' (it is 'fixed'), or time_step "
                        f"below {limit:.2g} s"
                        if fixed
                        else f"lower time_step below {limit:.2g} s"
                    )
                    out["stability"] = (
                        f"the time step {limits.dt:.3g} s is {limits.dt / limit:.1f}x the "
                        f"{name} stability limit ({limit:.2g} s): {fix}"
                    )
        mean, worst = self._density_error
        if math.isfinite(mean) and mean > DENSITY_WARN_MEAN:
            out["density"] = (
                f"the fluid is being compressed: density error {100 * mean:.0f} % on "
                f"average (max {100 * worst:.0f} %); {self._density_advice()}"
            )
        return out

    def _density_advice(self) -> str:
        p = self.sim.params
        solver = p.solver
        if solver == "pbf":
            return f"raise pbf_iterations (now {p.pbf_iterations}) or lower time_step"
        if solver == "flip":
            return (
                f"lower flip_cfl (now {p.flip_cfl:g}) or raise flip_max_iterations "
                f"(now {p.flip_max_iterations})"
            )
        if p.time_stepping == "fixed":
            return "set time_stepping to 'cfl', or lower time_step"
        return f"raise sound_speed (now {p.sound_speed:g} m/s) or lower cfl_number"

    def warnings(self) -> list[dict[str, str]]:
        """The warnings in force: [{problem, message}] (problem: density or stability)."""
        return [{"problem": k, "message": e[2]} for k, e in list(self._trouble.items()) if e[3]]

    def _encode(self, mode: str, seq: int) -> bytes:
        sim = self.sim
        st = sim.read_state()
        lo, hi = sim.domain
        colour = protocol.colour_scalar(mode, st.v, st.rho, st.p)
        return protocol.encode_frame(
            seq=seq, time=sim.time, x=st.x, lo=lo, hi=hi, colour=colour, colour_mode=mode
        )

    def _encode_missing(self) -> None:
        """Frames of the current state for modes that have none yet (same seq)."""
        with self._frames_lock:
            missing = self._modes - set(self._frames)
            seq = self._seq
        if not missing:
            return
        new = {mode: (seq, self._encode(mode, seq)) for mode in missing}
        with self._frames_lock:
            if self._seq == seq:  # else a newer publish already holds every mode
                self._frames = {**self._frames, **new}
        self._note_frame()

    def _prune(self, now: float) -> None:
        """Drop the samples before the newest one that is at least the window old, but
        keep the newest two whatever their age: a frame that takes longer than the window
        still gives the rate over its own interval (one sample alone gives no rate, and the
        status line read "0 steps/s, RTF 0.0" whenever a frame took over a second)."""
        samples = self._samples
        while len(samples) >= 3 and samples[1][0] <= now - STATS_WINDOW_S:
            samples.popleft()

    def _restart_rates(self) -> None:
        """Rates start afresh from now (a start, a new state): the time spent paused, or on
        another state, is no part of them. The first sample is now, so the first batch
        gives a rate."""
        now = _time.perf_counter()
        with self._stats_lock:
            self._samples.clear()
            self._samples.append(
                (now, self._total_steps, self._total_sim_seconds, self._total_frames)
            )

    def _describe(self) -> dict[str, Any]:
        sim = self.sim
        # the scene's own start values (what the panel's "scene defaults" restores): a scene
        # loaded with the page's values (its Reset keeps them) starts from those, not its own
        own_params = getattr(self, "_own_params", None) or sim.scene_params
        return {
            "scene": scene_info(sim),
            "params": sim.params.to_dict(),
            "scene_params": own_params.to_dict(),
            # what a plain reset restores (the scene as loaded, the page's kept values in it)
            "start_params": sim.scene_params.to_dict(),
        }

    # --- the commands' bodies (simulation thread) ---------------------------------------

    def _do_play(self) -> None:
        self._end_step(False)
        if not self._running:
            self._restart_rates()
        self._running = True
        self._log("control", action="start")

    def _do_pause(self) -> None:
        self._active_push = None
        self._end_fit(False, "paused")
        self._end_step(False)
        self._running = False
        self._log("control", action="pause")

    def _do_step_once(self, done: concurrent.futures.Future) -> None:
        self._end_fit(False, "a Step")
        self._end_step(False)
        self._running = False
        self._log("control", action="step")
        self._step_left, self._step_done = self.sim.params.substeps, done

    def _do_reset(self) -> None:
        self._end_fit(False, "a reset")
        self._live_edits = {}
        self._end_step(False)
        stamp = (self.sim.steps, self.sim.time)
        self.sim.reset()
        self._log("reset", stamp=stamp)
        self._recorder.new_run(self.sim)
        self._after_new_state()

    def _clear_trouble(self) -> None:
        """Another state or other parameters: the watch starts again (a warning in force
        is withdrawn, and comes back if the trouble does)."""
        for kind, entry in self._trouble.items():
            if entry[3]:
                self._emit(protocol.event("warning", problem=kind, active=False, message=None))
        self._trouble = {}

    def _do_set_params(self, params: dict[str, Any]) -> Any:
        old = self.sim.params.to_dict()
        new = self.sim.set_params(**params)
        now = new.to_dict()
        self._info = self._describe()
        changed = [name for name in params if now[name] != old[name]]
        self._live_edits.update(params)
        self._clear_trouble()
        self._log("set_params", params={name: getattr(new, name) for name in params})
        self._emit(protocol.event("params", params=now, changed=changed))
        return new

    def _do_push(self, origin, direction, velocity, duration: float = 0.0) -> bool:
        params = self.sim.params
        # as the engine receives them, and as the session logs them (float64 3-vectors)
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        direction = np.asarray(direction, dtype=np.float64).reshape(3)
        vel = np.asarray(velocity, dtype=np.float64).reshape(3) * params.pointer_strength
        radius = float(params.pointer_radius)
        hit = self._queue_push(origin, direction, vel, radius)
        if self._running or self._step_left:
            # acts again at every batch until the time the mouse took to move has passed
            self._active_push = (origin, direction, vel, radius, _time.perf_counter() + duration)
        else:
            # paused: it waits (at most MAX_PENDING_PUSHES) for Start or Step, and the
            # page says how many wait (status pushes_waiting)
            self._pushes_waiting = min(MAX_PENDING_PUSHES, self._pushes_waiting + 1)
        return hit

    def _reapply_push(self) -> bool:
        """The newest push again, at the start of this batch, while the time its mouse
        motion took is not over (a slow frame is one substep a batch: each gets the push,
        not only the first); logged like any push, so the replay repeats it."""
        active = self._active_push
        if active is None:
            return False
        origin, direction, vel, radius, until = active
        if _time.perf_counter() >= until:
            self._active_push = None
            return False
        self._queue_push(origin, direction, vel, radius)
        return True

    def _queue_push(self, origin, direction, vel, radius: float) -> bool:
        hit = self.sim.push(origin, direction, vel, radius)
        self._log(
            "push",
            origin=origin.tolist(),
            direction=direction.tolist(),
            velocity=vel.tolist(),
            radius=radius,
            depth=None,  # Simulation.push's default: 2 x radius
        )
        return hit

    def _do_load_scene(
        self, name: str | Path, particles: int | None, params: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        overrides = dict(self._overrides) | (params or {})
        if particles is not None:
            overrides["particles"] = particles
        scene = load_scene(name, **overrides)
        own = None
        if params:
            own = load_scene(name, **{k: v for k, v in overrides.items() if k not in params})
        self._end_fit(False, "another scene was loaded")
        self._live_edits = {}
        self._end_step(False)
        stamp = (self.sim.steps, self.sim.time)
        self.sim = Simulation(scene, backend=self._backend)
        self._own_scene = own
        self._own_params = None if own is None else resolve(own).params
        self._log("scene", stamp=stamp, **scene_fields(self.sim))
        self._recorder.new_run(self.sim)
        self._after_new_state()
        return self._info["scene"]

    def _do_start_recording(self) -> str:
        path = self._recorder.start(self.sim)
        self._emit_recording()
        return str(path)

    def _do_stop_recording(self) -> str:
        path = self._recorder.stop(self.sim)
        self._emit_recording()
        return str(path)

    def _after_new_state(self) -> None:
        self._active_push = None
        self._clear_trouble()
        self._pushes_waiting = 0
        self._restart_rates()  # the old rates belong to another state
        self._info = self._describe()
        self._emit(protocol.event("scene", **self.describe()))
        self._publish()

    # --- notifying the asyncio side ------------------------------------------------------

    def _emit(self, text: str) -> None:
        loop, callback = self._loop, self._on_event
        if loop is not None and callback is not None:
            self._call_soon(loop, callback, text)

    def _note_frame(self) -> None:
        loop, callback = self._loop, self._on_frame
        if loop is None or callback is None or self._frame_note_pending:
            return
        self._frame_note_pending = True

        def deliver() -> None:
            self._frame_note_pending = False
            with self._frames_lock:
                seq = self._seq
            callback(seq)

        if not self._call_soon(loop, deliver):
            self._frame_note_pending = False

    @staticmethod
    def _call_soon(loop: Any, fn: Callable[..., None], *args: Any) -> bool:
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop is closed: nobody is listening any more
            return False
        return True
