"""Compiling the kernels before the first moving frame, with progress that names them.

Numba compiles a kernel the first time it is called with new argument types (a
*dispatcher*: the solver's step runs its kernels lazily), and writes the result to its cache
(``__pycache__`` beside the source, or ``NUMBA_CACHE_DIR``); later runs load it in a second.
On a cold cache the first substep of a scene therefore takes minutes on 2 cores, and nothing
said so. Here:

* :class:`CompileProgress` listens to Numba's ``numba:compile`` events (fired for a real
  compile only, not a cache load) and keeps, per watched thread, which of the project's
  kernels are compiled, which one is compiling now and since when; the runner reports it in
  its ``status`` and ``compile`` events and on the terminal.
* :func:`warm_up` runs what the live loop runs (a push, two substeps, the density error) on
  a small copy of the scene (same solver, precision, box, obstacles and periodic axes:
  the same argument types, so the same compiled kernels), before the real run steps:
  the set the step uses is found by running it, and compile time is never counted as the
  simulation's.
* ``python -m hybridfluid.viewer.warmup [SCENE ...] [--all]`` does it at install time
  (the Makefile's install stamp warms the default scene's solver), printing each kernel
  as it is compiled.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time as _time
from collections.abc import Callable, Sequence
from typing import Any

from ..scenes import Scene, load_scene
from ..simulation import Simulation

__all__ = ["WARM_PARTICLES", "CompileProgress", "warm_up"]

WARM_PARTICLES = 500
"""The size of the small copy of a scene that :func:`warm_up` steps (a few ms a substep:
the time is the compiler's)."""
PROJECT_PREFIX = "hybridfluid."
"""Only this package's kernels are named (Numba compiles its own helpers inside them)."""
SOLVERS = ("pbf", "wcsph", "accurate", "flip")


def _kernel_name(dispatcher: Any) -> str | None:
    """``solver.pbf.numba.pbf_lambda`` -> ``pbf_lambda``; None for Numba's own helpers."""
    func = getattr(dispatcher, "py_func", None)
    module = getattr(func, "__module__", "") or ""
    if not module.startswith(PROJECT_PREFIX):
        return None
    return getattr(func, "__name__", "?")


class CompileProgress:
    """Which of the project's kernels Numba has compiled, and which one it compiles now.

    ``CompileProgress(on_change=None)``; :meth:`watch` a thread (the simulation thread)
    and :meth:`install` the listener (global in Numba: :meth:`uninstall` it when done).
    ``on_change(kind, name, seconds)`` is called in the compiling thread: kind ``"start"``
    (seconds 0) or ``"done"`` (the kernel's compile time, its nested kernels included).
    Thread safety: :meth:`snapshot` may be called from any thread.
    """

    def __init__(self, on_change: Callable[[str, str, float], None] | None = None) -> None:
        self._lock = threading.Lock()
        self._threads: set[int] = set()
        self._stack: list[tuple[str, float]] = []  # kernels being compiled (nested)
        self.done: list[tuple[str, float]] = []
        """(name, seconds) of each kernel compiled, in order."""
        self.first_start: float | None = None
        self.last_end: float | None = None
        """perf_counter when the last compile ended (None before any)."""
        self._on_change = on_change
        self._listener: Any = None

    # --- wiring -------------------------------------------------------------------------

    def watch(self, thread_id: int | None = None) -> None:
        """Count the compiles of this thread (default: the calling one)."""
        with self._lock:
            self._threads.add(threading.get_ident() if thread_id is None else thread_id)

    def install(self) -> None:
        """Register with Numba's event system (idempotent)."""
        if self._listener is not None:
            return
        try:
            from numba.core import event
        except ImportError:  # no numba: nothing compiles
            return
        progress = self

        class _Listener(event.Listener):
            def on_start(self, ev: Any) -> None:
                progress._started(ev.data.get("dispatcher"))

            def on_end(self, ev: Any) -> None:
                progress._ended(ev.data.get("dispatcher"))

        self._listener = _Listener()
        event.register("numba:compile", self._listener)

    def uninstall(self) -> None:
        if self._listener is None:
            return
        from numba.core import event

        event.unregister("numba:compile", self._listener)
        self._listener = None

    # --- the events (compiling thread) -----------------------------------------------------

    def _mine(self) -> bool:
        return threading.get_ident() in self._threads

    def _started(self, dispatcher: Any) -> None:
        name = _kernel_name(dispatcher)
        if name is None or not self._mine():
            return
        now = _time.perf_counter()
        with self._lock:
            if self.first_start is None:
                self.first_start = now
            self._stack.append((name, now))
        if self._on_change is not None:
            self._on_change("start", name, 0.0)

    def _ended(self, dispatcher: Any) -> None:
        name = _kernel_name(dispatcher)
        if name is None or not self._mine():
            return
        now = _time.perf_counter()
        with self._lock:
            began = now
            for i in range(len(self._stack) - 1, -1, -1):
                if self._stack[i][0] == name:
                    began = self._stack.pop(i)[1]
                    break
            seconds = now - began
            self.done.append((name, seconds))
            self.last_end = now
        if self._on_change is not None:
            self._on_change("done", name, seconds)

    # --- reading --------------------------------------------------------------------------

    @property
    def active(self) -> bool:
        """Whether a kernel is being compiled now."""
        return bool(self._stack)

    def snapshot(self) -> dict[str, Any]:
        """``{active, current, current_s, kernels, recent, elapsed_s}``: compiling now or
        not, the kernel in progress (the innermost) and how long it has taken, s, how many
        kernels are compiled, the names of the last few (newest last), and the seconds since
        the first compile (while one is in progress, else 0)."""
        now = _time.perf_counter()
        with self._lock:
            current = self._stack[-1] if self._stack else None
            return {
                "active": current is not None,
                "current": current[0] if current else None,
                "current_s": round(now - current[1], 2) if current else 0.0,
                "kernels": len(self.done),
                "recent": [name for name, _ in self.done[-6:]],
                "elapsed_s": round(now - self.first_start, 1)
                if current and self.first_start
                else 0.0,
            }


def _small_copy(scene: Scene, particles: int) -> Scene:
    return scene.with_overrides(particles=min(int(scene.particles), particles))


def warm_up(
    scene: Scene | str, *, backend: str = "numba", particles: int = WARM_PARTICLES
) -> float:
    """Compile (or load from the cache) the kernels a live run of ``scene`` uses: a push,
    two substeps and the density error on a copy of it with ``particles`` particles.
    Returns the wall time, s. Raises what building or stepping the copy raises (the caller
    decides: the real run compiles what is left at its first step)."""
    t0 = _time.perf_counter()
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    sim = Simulation(_small_copy(scene, particles), backend=backend)
    st = sim.read_state()
    centre = st.x.mean(axis=0)
    lo, hi = sim.domain
    origin = [float(centre[0]), float(hi[1]) + 1.0, float(centre[2])]
    sim.push(origin, [0.0, -1.0, 0.0], [0.1, 0.0, 0.0], sim.params.pointer_radius)
    sim.step(2)
    sim.density_error()
    return _time.perf_counter() - t0


# --- python -m hybridfluid.viewer.warmup ----------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Warm Numba's cache for scenes (default: dam_break, what ``make run`` shows), or every
    solver with ``--all``; print each kernel as it is compiled."""
    parser = argparse.ArgumentParser(
        prog="python -m hybridfluid.viewer.warmup",
        description="Compile the simulation kernels into Numba's cache now, so that the "
        "viewer's first start does not wait for the compiler.",
    )
    parser.add_argument("scenes", nargs="*", default=["dam_break"], help="scenes to warm")
    parser.add_argument(
        "--all", action="store_true", help="every solver (on dam_break), as the tests use them"
    )
    args = parser.parse_args(argv)
    t0 = _time.perf_counter()

    def say(kind: str, name: str, seconds: float) -> None:
        if kind == "done":
            print(
                f"  compiled {name} ({seconds:.1f} s; {_time.perf_counter() - t0:.0f} s in all)",
                flush=True,
            )

    progress = CompileProgress(say)
    progress.watch()
    progress.install()
    jobs: list[tuple[str, Scene]] = [(name, load_scene(name)) for name in args.scenes]
    if args.all:
        jobs += [
            (f"dam_break, {solver}", load_scene("dam_break", solver=solver)) for solver in SOLVERS
        ]
    try:
        for label, scene in jobs:
            before = len(progress.done)
            print(f"hybridfluid: warming the kernels of {label} ...", flush=True)
            seconds = warm_up(scene)
            compiled = len(progress.done) - before
            what = f"{compiled} kernels compiled" if compiled else "all loaded from the cache"
            print(f"  {label}: {what}, {seconds:.1f} s", flush=True)
    finally:
        progress.uninstall()
    total = _time.perf_counter() - t0
    print(f"hybridfluid: kernels ready ({len(progress.done)} compiled) in {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
