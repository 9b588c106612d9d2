"""``hybridfluid run``: a scene run headless, its frames, scene and manifest written with
``--out``; ``--resume`` continues an interrupted run from its checkpoint."""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any

from ..backends import resolve_backend
from ..params import ParamError
from ..scenes import SceneError, load_scene
from ._common import (
    EXIT_BLEW_UP,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    PROG,
    UserError,
    error,
    set_command,
)
from .flags import (
    add_backend,
    add_fields,
    add_out,
    add_precision,
    add_quiet,
    add_scene,
    add_set,
    parse_overrides,
)
from .resume import read_resume, restore_run
from .run_record import (
    MAX_FPS,
    MAX_SECONDS,
    MAX_STEPS,
    STATUS_BLEW_UP,
    STATUS_COMPLETE,
    STATUS_FAILED,
    STATUS_INTERRUPTED,
    NonFiniteFrameError,
    Outputs,
    RunRecord,
    prepare_out_dir,
    write_manifest,
)

# Aim for this much wall time per call into the engine: short enough that the progress bar
# moves and Ctrl-C is answered quickly, long enough that the per-call overhead (copying the
# state in and out of the solver's sorted buffers) stays negligible.
_CHUNK_SECONDS = 0.2
_MAX_CHUNK_STEPS = 100_000

_EPILOG = """\
frames:
  With --out, a frame is written at t = 0, 1/fps, 2/fps, ... and one more at the end of the
  run (when the end is not on that grid), so the final state is always on disk. --fps 0
  writes the first and the last frame only. With --steps the same rule applies: frames at
  multiples of 1/fps of simulated time, and one at the last step. The simulation lands on
  each frame time exactly (the substep before it is shortened), with or without --out, so
  a run gives the same numbers whether it writes frames or not.

output folder (--out DIR):
  scene.toml     the scene as run (with --set applied), its derived values under [derived];
                 'hybridfluid run DIR/scene.toml' reruns it
  manifest.json  versions, settings, counts, timings, status: running, complete,
                 interrupted, blew up or failed
  frames/        frame_NNNNNN.npz: time, x, v, rho, p (read with hybridfluid.io.read_frames)
  vtk/           frame_NNNNNN.vtu and run.pvd for ParaView (not with --no-vtk)
  --overwrite removes only what a run wrote there (manifest.json lists it under 'outputs'),
  never the scene file being run, nor files of your own

exit codes:
  0 done, 1 writing the output failed, 2 usage error, 3 the simulation blew up,
  130 interrupted (Ctrl-C: the run stops after the current batch of steps; the frames
  written so far stay intact; a second Ctrl-C stops at once)

memory:
  A scene is refused before it is built when the memory it needs (its fluid and boundary
  particles, its grid cells) is over the limit: half the machine's memory, or
  HYBRIDFLUID_MAX_MEMORY_GB (GiB) where that environment variable is set.

checkpoints (--checkpoint-every T, --resume DIR):
  checkpoints/checkpoint.npz holds the state at a frame time; 'hybridfluid run --resume DIR'
  after a Ctrl-C, a kill or a crash drops the frames written after it and goes on to the
  run's requested end, giving the frames an uninterrupted run gives (same backend).

examples:
  hybridfluid run dam_break --seconds 2 --out runs/dam
  hybridfluid run drop --set particles=50000 --set viscosity=0.2 --out runs/drop --fps 60
  hybridfluid run runs/dam/scene.toml --steps 500 --precision f64
"""


@dataclass(frozen=True)
class RunOptions:
    """``hybridfluid run``'s command line, as given (each field is the flag's ``dest``;
    :func:`main` checks them, and fills in a resumed run's from its manifest).

    Attributes:
        scene: SCENE, a built-in name or a scene file; None with ``--resume``.
        seconds, steps: the run's length (at most one; neither: 1 s of simulated time).
        overrides: the ``--set KEY=VALUE`` items (read by :func:`~.flags.parse_overrides`).
        out: the run folder; None: nothing written.
        overwrite: replace the run already in ``out``.
        fps: frames per simulated second (0: the first and the last only).
        backend: ``auto`` or a backend's name.
        precision: ``f32``, ``f64`` or None (the scene's).
        no_vtk: no VTK files beside the frames.
        export, fields: ``--export`` formats and their ``--fields``, comma-separated.
        checkpoint_every: simulated seconds between checkpoints; None: none.
        resume: the run folder to continue.
        quiet: no progress bar.
        argv: the whole command line (for the manifest, and for ``--resume``'s checks).
    """

    scene: str | None
    seconds: float | None
    steps: int | None
    overrides: tuple[str, ...]
    out: str | None
    overwrite: bool
    fps: float
    backend: str
    precision: str | None
    no_vtk: bool
    export: str | None
    fields: str | None
    checkpoint_every: float | None
    resume: str | None
    quiet: bool
    argv: tuple[str, ...]

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: Sequence[str]) -> RunOptions:
        """The options of a parsed command line."""
        return cls(
            scene=args.scene,
            seconds=args.seconds,
            steps=args.steps,
            overrides=tuple(args.overrides),
            out=args.out,
            overwrite=args.overwrite,
            fps=args.fps,
            backend=args.backend,
            precision=args.precision,
            no_vtk=args.no_vtk,
            export=args.export,
            fields=args.fields,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
            quiet=args.quiet,
            argv=tuple(argv),
        )


def add_parser(subparsers: Any) -> None:
    """The ``run`` command and its arguments."""
    parser = subparsers.add_parser(
        "run",
        help="run a scene headless, optionally writing frames",
        description="Run a scene headless and print a summary; with --out, write the frames,\n"
        "the scene and a manifest to a folder.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scene(
        parser,
        help="a built-in scene name (see 'hybridfluid scenes') or a scene file path (.toml); "
        "not with --resume",
    )
    length = parser.add_mutually_exclusive_group()
    length.add_argument(
        "--seconds",
        type=float,
        metavar="T",
        help="simulated time to run, s (default 1)",
    )
    length.add_argument("--steps", type=int, metavar="N", help="number of substeps to run")
    add_set(
        parser,
        help="override a scene key (particles, seed) or any parameter (see 'hybridfluid "
        "params'); repeatable, e.g. --set particles=50000 --set gravity=0,-9.81,0",
    )
    add_out(parser, help="write frames, scene.toml, manifest.json here")
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in --out DIR (its frames, manifest and scene)",
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=30.0,
        metavar="F",
        help="frames per simulated second written with --out (default 30; 0: first and "
        "last frame only)",
    )
    add_backend(
        parser,
        help="compute backend: numba (CPU), warp (NVIDIA Warp: CUDA GPU, else its CPU device, "
        "for tests), auto (default: warp where a CUDA GPU and warp-lang are present, else numba)",
    )
    add_precision(
        parser,
        help="floating-point precision (default: the scene's, f32 unless it says otherwise)",
    )
    parser.add_argument(
        "--no-vtk", action="store_true", help="write .npz frames only, no VTK files for ParaView"
    )
    parser.add_argument(
        "--export",
        metavar="FORMATS",
        help="also export each frame as it is written, into DIR/export/FORMAT/: "
        "vtk, ply, csv or npz, comma-separated (see 'hybridfluid export')",
    )
    add_fields(
        parser,
        help="fields of --export besides the positions: velocity, speed, density, pressure "
        "(comma-separated; default all)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=float,
        metavar="T",
        help="with --out: save a checkpoint at the first frame after every T simulated "
        "seconds (DIR/checkpoints/checkpoint.npz), for --resume",
    )
    parser.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the interrupted run in DIR from its checkpoint, with the run's own "
        "settings (its scene, length, fps, exports): the frames come out as an uninterrupted "
        "run's would, bit for bit",
    )
    add_quiet(parser, help="no progress bar")
    set_command(parser, main, RunOptions.from_args)


def _check(options: RunOptions) -> None:
    """Refuse nonsensical lengths and frame rates before any work."""
    if options.steps is not None and not 1 <= options.steps <= MAX_STEPS:
        steps = str(options.steps)
        steps = steps if len(steps) <= 20 else f"{float(options.steps):.3g}"
        raise UserError(f"--steps {steps}: expected a whole number from 1 to {MAX_STEPS:g}")
    if options.seconds is not None and not (
        math.isfinite(options.seconds) and 0 < options.seconds <= MAX_SECONDS
    ):
        raise UserError(
            f"--seconds {options.seconds:g}: expected a number of seconds > 0, at most "
            f"{MAX_SECONDS:g}"
        )
    if not (math.isfinite(options.fps) and 0 <= options.fps <= MAX_FPS):
        raise UserError(
            f"--fps {options.fps:g}: expected a frame rate from 0 to {MAX_FPS:g} frames per "
            f"simulated second (0: first and last only)"
        )
    every = options.checkpoint_every
    if every is not None and not (math.isfinite(every) and every > 0):
        raise UserError(f"--checkpoint-every {every:g}: expected a number of seconds > 0")
    for flag, value in (("--export", options.export), ("--checkpoint-every", every)):
        if value is not None and not options.out:
            raise UserError(f"{flag} writes into the run folder: give --out DIR too")


class _StopRequest:
    """Turns the first Ctrl-C into a request to stop at the next batch boundary.

    A KeyboardInterrupt raised in the middle of a substep would leave the particle arrays
    half updated and the simulated time behind them; the run loop instead checks
    :attr:`requested` between calls into the engine, so it stops on a whole step. A second
    Ctrl-C raises KeyboardInterrupt at once, for when a batch takes too long. Only the main
    thread may install signal handlers: elsewhere this does nothing (Ctrl-C then arrives as a
    plain KeyboardInterrupt, which the run loop also handles).
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None
        self._installed = False

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> _StopRequest:
        # An ignored SIGINT stays ignored: shells ignore it for background jobs ('&' in a
        # script) so that a Ctrl-C meant for the foreground does not stop them.
        if (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN
        ):
            self._previous = signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False


class _StopRequestedError(Exception):
    """Raised inside the run loop when a stop was requested."""


def _frame_times(fps: float) -> Callable[[int], float]:
    """Time of frame ``k`` (k = 0, 1, ...): k / fps, computed afresh to avoid drift."""
    if fps == 0:
        return lambda k: 0.0 if k == 0 else math.inf
    return lambda k: k / fps


def main(options: RunOptions) -> int:
    """``hybridfluid run``."""
    from ..simulation import BlowUpError, Simulation

    resume = None
    if options.resume is not None:
        resume = read_resume(options)
        options = replace(options, **resume.settings, out=str(Path(options.resume)))
        scene_source: str = str(Path(options.resume) / "scene.toml")
        overrides: dict[str, Any] = {}
    else:
        if options.scene is None:
            raise UserError(
                "no SCENE given: name a built-in scene (see 'hybridfluid scenes') or a scene "
                "file, or continue a run with --resume DIR"
            )
        _check(options)
        scene_source, overrides = options.scene, parse_overrides(options.overrides)
    try:
        scene = load_scene(scene_source, **overrides)
        precision = options.precision or scene.params.get("precision")
        backend = resolve_backend(
            options.backend, precision=precision, solver=scene.params.get("solver")
        )
        sim = Simulation(scene, backend=backend, precision=options.precision)
    except (SceneError, ParamError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if options.seconds is None and options.steps is None:
        options = replace(options, seconds=1.0)

    out = Path(options.out) if options.out else None
    record = RunRecord(sim, options)
    outputs = None
    start = None
    if out is not None:
        from ..io import FrameWriter, write_text

        try:
            if resume is None:
                scene_file = None if scene.source.startswith("builtin:") else Path(scene.source)
                prepare_out_dir(out, options.overwrite, scene_file)
                write_text(out / "scene.toml", sim.scene.to_toml(derived=sim.derived))
            else:
                start = restore_run(sim, out, resume, record)
            write_manifest(out, record)
            outputs = Outputs(sim, out, record, FrameWriter(out, vtk=not options.no_vtk), options)
        except OSError as exc:
            raise UserError(f"--out {str(out)!r}: {exc.strerror or exc}") from None

    code = EXIT_OK
    bar = _progress_bar(sim, options)
    try:
        with _StopRequest() as stop:
            _run_loop(sim, options, outputs, record, bar, stop, start)
        record.finish(STATUS_COMPLETE)
    except BlowUpError as exc:
        record.blow_up = {"step": exc.step, "time": exc.time, "cause": exc.cause}
        record.finish(STATUS_BLEW_UP, str(exc))
        code = EXIT_BLEW_UP
    except NonFiniteFrameError as exc:
        record.blow_up = {"step": exc.step, "time": exc.time, "cause": "non-finite values"}
        record.finish(STATUS_BLEW_UP, f"simulation blew up: {exc}")
        code = EXIT_BLEW_UP
    except (_StopRequestedError, KeyboardInterrupt):
        record.finish(STATUS_INTERRUPTED)
        code = EXIT_INTERRUPTED
    except OSError as exc:
        # Writing a frame failed (disk full, folder gone): keep what is there, say why.
        record.finish(STATUS_FAILED, f"writing the output failed: {exc}")
        code = EXIT_FAILED
    except Exception as exc:
        # A bug: leave a manifest that says so rather than "running", then show the traceback.
        record.finish(STATUS_FAILED, f"internal error: {exc!r}")
        if out is not None:
            with contextlib.suppress(Exception):
                write_manifest(out, record)
        raise
    finally:
        if bar is not None:
            bar.close()
        if outputs is not None:
            outputs.close()

    if out is not None:
        try:
            write_manifest(out, record)
        except OSError as exc:
            error(f"cannot write {out / 'manifest.json'}: {exc}")
            code = code or EXIT_FAILED
    print(record.summary(out), flush=True)
    if code in (EXIT_BLEW_UP, EXIT_FAILED):
        error(record.error or "")
    elif code == EXIT_INTERRUPTED:
        again = (
            f"; 'hybridfluid run --resume {out}' continues it"
            if out is not None and options.checkpoint_every
            else ""
        )
        print(
            f"{PROG}: interrupted at t = {sim.time:.4g} s (step {sim.steps}); "
            f"{record.frames} frame(s) written{again}",
            file=sys.stderr,
        )
    return code


def _run_loop(
    sim: Any,
    options: RunOptions,
    outputs: Outputs | None,
    record: RunRecord,
    bar: Any,
    stop: _StopRequest,
    start: tuple[int, float] | None = None,
) -> None:
    """Step the simulation to the end of the run, writing frames on the way (from frame time
    ``start[0]`` with the last frame written at ``start[1]``, when resuming; else from t = 0,
    which is written first).

    The engine is called in batches of about :data:`_CHUNK_SECONDS` of wall time, each
    ending early on the next frame time, so that the progress bar moves and a stop request
    is honoured promptly. Raises BlowUpError, NonFiniteFrameError, _StopRequestedError or
    OSError.
    """
    frame_time = _frame_times(options.fps)
    end_time = options.seconds if options.steps is None else math.inf
    end_steps = options.steps if options.steps is not None else math.inf

    def write_frame(next_k: int) -> None:
        nonlocal last_written
        if outputs is not None:
            outputs.frame(next_k)
        last_written = sim.time

    if start is None:
        last_written = -math.inf  # time of the last frame written
        write_frame(1)
        k = 1  # index of the next frame on the 1/fps grid
    else:
        k, last_written = start
    chunk = 1  # the first batch may include compiling the kernels: keep it to one step
    # a first step still running after a few seconds is compiling: say so (once)
    note = None
    if bar is not None:
        note = threading.Timer(
            COMPILE_NOTE_S, bar.write, args=(COMPILE_NOTE,), kwargs={"file": sys.stderr}
        )
        note.daemon = True
        note.start()
    try:
        while sim.time < end_time and sim.steps < end_steps:
            target = min(frame_time(k), end_time)
            max_steps = int(min(chunk, end_steps - sim.steps))
            steps0, wall0 = sim.steps, time.perf_counter()
            sim.advance_to(target, max_steps=max_steps)
            done, took = sim.steps - steps0, time.perf_counter() - wall0
            if note is not None:
                note.cancel()
                note = None
            record.mark_warm()
            if done and took > 0:
                chunk = max(1, min(_MAX_CHUNK_STEPS, int(done / took * _CHUNK_SECONDS)))
            if sim.time >= frame_time(k):
                k += 1
                # several grid times can fall inside one shortened step only if fps is huge;
                # skip any the simulation has already passed
                while frame_time(k) <= sim.time:
                    k += 1
                write_frame(k)
            if bar is not None:
                _update_bar(bar, sim, record, options)
            if stop.requested:
                raise _StopRequestedError
    finally:
        if note is not None:  # the first step failed or was interrupted
            note.cancel()
    if sim.time > last_written:
        write_frame(k)  # the final state, when it is not on the 1/fps grid


COMPILE_NOTE_S = 3.0
"""A first step still running after this long, s, is taken to be compiling the kernels."""
COMPILE_NOTE = (
    "compiling the simulation kernels (the first run only: about 2-3 minutes on 2 cores; "
    "later runs load them from Numba's cache in a second)..."
)


def _progress_bar(sim: Any, options: RunOptions) -> Any:
    """A tqdm bar on stderr over simulated time (or steps, with --steps); None if --quiet."""
    if options.quiet:
        return None
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    if options.steps is not None:
        total, fmt = options.steps, "{desc} step {n}/{total} |{bar}| {elapsed}<{remaining}{postfix}"
    else:
        total = options.seconds
        fmt = "{desc} t = {n:.3f}/{total:.3f} s |{bar}| {elapsed}<{remaining}{postfix}"
    return tqdm(
        total=total,
        desc=sim.scene.name,
        bar_format=fmt,
        file=sys.stderr,
        # On a terminal the bar redraws in place; into a log file every redraw is kept, so
        # redraw rarely there.
        mininterval=0.2 if tty else 10.0,
        dynamic_ncols=tty,
        leave=True,
    )


def _update_bar(bar: Any, sim: Any, record: RunRecord, options: RunOptions) -> None:
    """Move the bar to the simulation's progress and show its rates."""
    sps, psps = record.rates()
    bar.set_postfix_str(
        f"{sim.steps} steps, {sps:.0f} steps/s, {psps:.3g} particle-steps/s", refresh=False
    )
    position = sim.steps if options.steps is not None else min(sim.time, options.seconds)
    bar.update(position - bar.n)
