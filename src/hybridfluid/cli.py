"""The ``hybridfluid`` command line: the live viewer, headless runs, exports and renders of
runs, the scene and parameter references, the engine benchmark, the validation report.

Every command is a function ``_cmd_NAME(args, argv) -> int`` behind :func:`main`, which
turns user mistakes into one ``hybridfluid: error: ...`` line and exit code 2. Exit codes:

* 0: done;
* 1: the run failed writing its output (disk full, folder removed, ...); ``validate``: a
  checked tolerance failed or a case did not finish;
* 2: a user mistake (bad command line, unknown scene, bad ``--set``, bad path);
* 3: the simulation blew up;
* 130: interrupted with Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import platform
import shlex
import signal
import sys
import textwrap
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn

from . import __version__
from .backends import resolve_backend
from .params import (
    PARAM_SPECS,
    ParamError,
    ParamSpec,
    default_text,
    markdown_table,
    parse_value,
    unknown_key_message,
)
from .scenes import (
    MEMORY_LIMIT_VARIABLE,
    SCENE_SPECS,
    SceneError,
    SceneNameWarning,
    builtin_scene_names,
    load_scene,
)

__all__ = ["main"]

PROG = "hybridfluid"

# Exit codes (see the module docstring).
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_BLEW_UP = 3
EXIT_INTERRUPTED = 130

# Statuses written to manifest.json.
STATUS_RUNNING = "running"
STATUS_COMPLETE = "complete"
STATUS_INTERRUPTED = "interrupted"
STATUS_BLEW_UP = "blew up"
STATUS_FAILED = "failed"

# Aim for this much wall time per call into the engine: short enough that the progress bar
# moves and Ctrl-C is answered quickly, long enough that the per-call overhead (copying the
# state in and out of the solver's sorted buffers) stays negligible.
_CHUNK_SECONDS = 0.2
_MAX_CHUNK_STEPS = 100_000

# The longest runs and the highest frame rate a run accepts: beyond them a run would not end
# (a frame every 1e-308 s) or its numbers overflow; far past any real use.
MAX_SECONDS = 1e6
MAX_STEPS = 10**12
MAX_FPS = 1e6
MAX_BENCH_SECONDS = 3600.0


class UserError(Exception):
    """A mistake on the command line or in its inputs: reported as one line, exit code 2."""


# --- argument parsing ------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one ``hybridfluid: error:`` line.

    argparse would print the whole usage block before the message; a single line (with a
    pointer to --help) is easier to read and to grep for in scripts and logs.
    """

    def error(self, message: str) -> NoReturn:
        """Report a usage error on one line and exit with code 2."""
        self.exit(EXIT_USAGE, f"{PROG}: error: {message} (see {self.prog} --help)\n")


def _versions_text() -> str:
    """The package version with those of its engine's dependencies."""
    return (
        f"{PROG} {__version__} (numpy {_dist('numpy')}, numba {_dist('numba')}, "
        f"Python {platform.python_version()})"
    )


def _dist(name: str) -> str:
    """The installed version of a distribution, from its metadata (no import needed)."""
    try:
        return _dist_version(name)
    except PackageNotFoundError:
        return "not installed"


_RUN_EPILOG = """\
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


_EXPORT_EPILOG = """\
formats (RUN_DIR/export/FORMAT/frame_NNNNNN.*):
  vtk   .vtu per frame and run.pvd (the collection, with times) for ParaView
  ply   binary PLY point sets for Blender and Houdini: x, y, z and the fields as vertex
        properties (vx, vy, vz, speed, density, pressure)
  csv   a header row and one particle per row
  npz   NumPy arrays: time, x and the fields
surface meshes (--surface): RUN_DIR/surface/frame_NNNNNN.ply (or .obj), one watertight
  triangle mesh per frame, reconstructed by splashsurf (pysplashsurf)

examples:
  hybridfluid export runs/dam --format ply
  hybridfluid export runs/dam --format vtk,csv --fields speed,pressure
  hybridfluid export runs/dam --surface --surface-cube-size 0.75
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    from .backends import BACKENDS  # light: the backends themselves are imported lazily

    parser = _Parser(
        prog=PROG,
        description="Hybrid Fluid: an SPH fluid simulator. Run a scene headless, list the "
        "scenes and parameters, or benchmark the engine.",
        epilog="Run 'hybridfluid COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=_versions_text())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    run = sub.add_parser(
        "run",
        help="run a scene headless, optionally writing frames",
        description="Run a scene headless and print a summary; with --out, write the frames,\n"
        "the scene and a manifest to a folder.",
        epilog=_RUN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    run.add_argument(
        "scene",
        metavar="SCENE",
        nargs="?",
        help="a built-in scene name (see 'hybridfluid scenes') or a scene file path (.toml); "
        "not with --resume",
    )
    length = run.add_mutually_exclusive_group()
    length.add_argument(
        "--seconds",
        type=float,
        metavar="T",
        help="simulated time to run, s (default 1)",
    )
    length.add_argument("--steps", type=int, metavar="N", help="number of substeps to run")
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a scene key (particles, seed) or any parameter (see 'hybridfluid "
        "params'); repeatable, e.g. --set particles=50000 --set gravity=0,-9.81,0",
    )
    run.add_argument("--out", metavar="DIR", help="write frames, scene.toml, manifest.json here")
    run.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in --out DIR (its frames, manifest and scene)",
    )
    run.add_argument(
        "--fps",
        type=float,
        default=30.0,
        metavar="F",
        help="frames per simulated second written with --out (default 30; 0: first and "
        "last frame only)",
    )
    run.add_argument(
        "--backend",
        choices=("auto", *BACKENDS),
        default="auto",
        help="compute backend: numba (CPU), warp (NVIDIA Warp: CUDA GPU, else its CPU device, "
        "for tests), auto (default: warp where a CUDA GPU and warp-lang are present, else numba)",
    )
    run.add_argument(
        "--precision",
        choices=("f32", "f64"),
        help="floating-point precision (default: the scene's, f32 unless it says otherwise)",
    )
    run.add_argument(
        "--no-vtk", action="store_true", help="write .npz frames only, no VTK files for ParaView"
    )
    run.add_argument(
        "--export",
        metavar="FORMATS",
        help="also export each frame as it is written, into DIR/export/FORMAT/: "
        "vtk, ply, csv or npz, comma-separated (see 'hybridfluid export')",
    )
    run.add_argument(
        "--fields",
        metavar="LIST",
        help="fields of --export besides the positions: velocity, speed, density, pressure "
        "(comma-separated; default all)",
    )
    run.add_argument(
        "--checkpoint-every",
        type=float,
        metavar="T",
        help="with --out: save a checkpoint at the first frame after every T simulated "
        "seconds (DIR/checkpoints/checkpoint.npz), for --resume",
    )
    run.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the interrupted run in DIR from its checkpoint, with the run's own "
        "settings (its scene, length, fps, exports): the frames come out as an uninterrupted "
        "run's would, bit for bit",
    )
    run.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)

    export = sub.add_parser(
        "export",
        help="export a run's frames for ParaView, Blender, Houdini, spreadsheets",
        description="Export the frames of a run folder (written by 'hybridfluid run --out')\n"
        "into RUN_DIR/export/FORMAT/, one file per frame. Frames already exported with the\n"
        "same fields are skipped, so an interrupted export can simply be run again.",
        epilog=_EXPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    export.add_argument("run_dir", metavar="RUN_DIR", help="a run folder")
    export.add_argument(
        "--format",
        dest="formats",
        metavar="FORMATS",
        help="vtk, ply, csv or npz; comma-separated for several (e.g. ply,vtk)",
    )
    export.add_argument(
        "--fields",
        metavar="LIST",
        help="per-particle fields besides the positions: velocity, speed, density, pressure "
        "(comma-separated; default all)",
    )
    surf = export.add_argument_group(
        "surface meshes (splashsurf)",
        "--surface reconstructs each frame's fluid surface into RUN_DIR/surface/, so the "
        "run renders as water, not dots. Lengths are in particle radii (half the run's "
        "particle spacing); the defaults are splashsurf's recommended settings.",
    )
    surf.add_argument("--surface", action="store_true", help="write surface meshes")
    surf.add_argument(
        "--surface-format",
        choices=("ply", "obj"),
        default="ply",
        help="mesh file format (default ply: binary, ~70x faster to write than obj)",
    )
    surf.add_argument(
        "--surface-smoothing-length",
        type=float,
        default=2.0,
        metavar="L",
        help="kernel smoothing length, radii (default 2.0: the simulation's own kernel "
        "support; higher: blobbier, fine splashes merged)",
    )
    surf.add_argument(
        "--surface-cube-size",
        type=float,
        default=0.5,
        metavar="C",
        help="marching-cubes cell, radii (default 0.5; 0.75 is ~5x faster and coarser)",
    )
    surf.add_argument(
        "--surface-threshold",
        type=float,
        default=0.6,
        metavar="T",
        help="iso-surface threshold (default 0.6; higher: a thinner fluid)",
    )
    surf.add_argument(
        "--surface-smoothing-iterations",
        type=int,
        default=25,
        metavar="N",
        help="mesh smoothing iterations (default 25; 0: off)",
    )
    export.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    export.set_defaults(func=_cmd_export)

    from . import render  # light: Playwright and imageio are imported when a render starts

    render_cmd = sub.add_parser(
        "render", help="render a run folder to an MP4 movie or PNG stills, with the viewer's look"
    )
    render.add_arguments(render_cmd)
    render_cmd.set_defaults(func=_cmd_render)

    scenes = sub.add_parser(
        "scenes",
        help="list the built-in scenes",
        description="List the built-in scenes with their particle counts and descriptions.",
    )
    scenes.set_defaults(func=_cmd_scenes)

    params = sub.add_parser(
        "params",
        help="list every parameter (name, unit, default, range, help)",
        description="List every parameter that a scene's [params] table or --set accepts.",
    )
    params.add_argument(
        "--markdown", action="store_true", help="print the reference as a Markdown table"
    )
    params.set_defaults(func=_cmd_params)

    bench = sub.add_parser(
        "bench",
        help="benchmark the engine at several particle counts",
        description="Time the engine (particle-steps per second) at several particle counts.",
    )
    bench.add_argument(
        "--sizes",
        default="10000,50000,100000",
        metavar="N,N,...",
        help="particle counts, comma-separated (default 10000,50000,100000)",
    )
    bench.add_argument(
        "--seconds",
        type=float,
        default=3.0,
        metavar="S",
        help="wall-clock seconds to time each size (default 3)",
    )
    bench.add_argument(
        "--precision", choices=("f32", "f64"), default="f32", help="precision (default f32)"
    )
    bench.add_argument("--scene", default="dam_break", help="scene to time (default dam_break)")
    bench.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a parameter of the scene, e.g. --set solver=wcsph (the sizes set the "
        "particle count)",
    )
    bench.add_argument("--quiet", "-q", action="store_true", help="no status lines on stderr")
    bench.set_defaults(func=_cmd_bench)

    view = sub.add_parser(
        "view",
        help="watch and steer a scene live in the browser",
        description="Run a scene live and serve the viewer page (HTTP and WebSocket on one\n"
        "port). Prints the URL, with its access token, and opens it in the browser. The\n"
        "simulation runs on as the page watches; several tabs may watch it at once.",
        epilog="Ctrl-C stops the server (exit code 0: stopping is how a viewer ends).\n\n"
        "examples:\n"
        "  hybridfluid view\n"
        "  hybridfluid view drop --set particles=50000 --port 9000\n"
        "  hybridfluid view --no-browser   # open the printed URL yourself",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    view.add_argument(
        "scene",
        metavar="SCENE",
        nargs="?",
        default="dam_break",
        help="a built-in scene name or a scene file path (default dam_break)",
    )
    view.add_argument(
        "--port",
        type=int,
        default=8765,
        metavar="P",
        help="port to serve on (default 8765; when taken, the next free one up to P+20; "
        "0: any free port)",
    )
    view.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="H",
        help="address to listen on (default 127.0.0.1, this machine only; another one makes "
        "the viewer reachable from the network, still behind its token)",
    )
    view.add_argument(
        "--no-browser", action="store_true", help="print the URL but do not open a browser"
    )
    view.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override a scene key or parameter, as for 'run' (kept when the page loads "
        "another scene); repeatable",
    )
    view.add_argument(
        "--backend",
        choices=("auto", *BACKENDS),
        default="auto",
        help="compute backend, as for 'run' (default auto: warp on a CUDA GPU, else numba)",
    )
    view.add_argument(
        "--record-dir",
        default="sessions",
        metavar="DIR",
        help="where the page's Record button writes sessions (default ./sessions); replay "
        "one with 'hybridfluid replay FILE'",
    )
    view.set_defaults(func=_cmd_view)

    from .validation import CASES, DEFAULT_RESOLUTION  # light: no engine, no matplotlib

    validate = sub.add_parser(
        "validate",
        help="run the validation cases and write a report (Markdown, HTML, PNG plots)",
        description="Run validation cases (the simulator against published data and exact\n"
        "solutions) and write a report: report.md and report.html (the same content), with\n"
        "PNG plots of simulation against reference, results.json, and per case the simulated\n"
        "series as CSV. Each case is a built-in scene (validate_NAME: 'hybridfluid view\n"
        "validate_hydrostatic' shows it). See docs/validation.md.",
        epilog="cases:\n"
        + "".join(f"  {name:<13} {case.list_line()}\n" for name, case in CASES.items())
        + "\nexit codes:\n  0 every checked tolerance passed, 1 one failed (or a case did "
        "not finish), 2 usage error, 130 interrupted\n\nexamples:\n"
        "  hybridfluid validate\n"
        "  hybridfluid validate hydrostatic poiseuille --resolution 12 --out /tmp/val\n"
        "  hybridfluid validate --quick --resolution 8   # a smoke test: no tolerance checked\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    validate.add_argument(
        "cases",
        metavar="CASE",
        nargs="*",
        help="cases to run (default all): " + ", ".join(CASES),
    )
    validate.add_argument(
        "--resolution",
        type=int,
        default=DEFAULT_RESOLUTION,
        metavar="R",
        help=f"particle spacings across each case's characteristic length (default "
        f"{DEFAULT_RESOLUTION}, where the tolerances are promised; 4 or more)",
    )
    validate.add_argument(
        "--out",
        default="validation-report",
        metavar="DIR",
        help="report folder (default validation-report; created, files there overwritten)",
    )
    validate.add_argument("--list", action="store_true", help="list the cases and exit")
    validate.add_argument(
        "--quick",
        action="store_true",
        help="run each case to 20%% of its duration and check no tolerance (a smoke test; "
        "the report says so)",
    )
    validate.add_argument("--quiet", "-q", action="store_true", help="no progress bars")
    validate.set_defaults(func=_cmd_validate)

    from . import replay  # light: the engine is imported when a replay starts

    replay_cmd = sub.add_parser(
        "replay",
        help="re-run a session recorded in the viewer, headless, at any resolution",
        description="Re-run a session the viewer recorded (its Record button): the scene and\n"
        "every parameter change, pointer push, pause, step and reset, at the simulation\n"
        "steps where the live run applied them. At the recorded particle count the replay\n"
        "reproduces the live run bit for bit (checked batch by batch against digests kept in\n"
        "the session); with --particles N the scene is rebuilt at N particles and the\n"
        "pushes act at the same places and simulated times.",
        epilog="examples:\n"
        "  hybridfluid replay sessions/dam_break-20261215-051200.session.jsonl --out runs/live\n"
        "  hybridfluid replay SESSION --particles 200000 --out runs/hi --export ply",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    replay.add_arguments(replay_cmd)
    replay_cmd.set_defaults(func=_cmd_replay)
    return parser


# --- main ------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already reported
        return _exit_code(exc.code)
    if args.command is None:
        _error(
            "no command given: choose one of view, run, export, render, replay, validate, "
            "scenes, params, bench (see hybridfluid --help)"
        )
        return EXIT_USAGE
    try:
        with _notes_on_one_line():
            return args.func(args, argv)
    except (UserError, SceneError, ParamError) as exc:
        # SceneError and ParamError are the library's own user-facing errors: their messages
        # name the key and the allowed values, so they are shown as they are.
        _error(str(exc))
        return EXIT_USAGE
    except MemoryError:
        # The scene loader refuses scenes over the memory limit before building them; this
        # is what is left (a limit set above the machine's memory, say).
        _error(
            f"out of memory: this machine cannot hold the scene; lower particles or the "
            f"domain's size ({MEMORY_LIMIT_VARIABLE} sets the limit scenes are checked "
            f"against)"
        )
        return EXIT_USAGE
    except KeyboardInterrupt:
        # Ctrl-C outside a run's loop (while loading, compiling, listing): nothing to save.
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # `hybridfluid params | head`: the reader left; stop quietly, and point stdout at
        # /dev/null so that the interpreter's final flush does not complain either.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK


@contextlib.contextmanager
def _notes_on_one_line():
    """Show the library's notes to the user (a SceneNameWarning: a built-in scene name that
    is also a file here) as one ``hybridfluid: note:`` line each; other warnings as usual."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, SceneNameWarning):
            _note(str(message))
        else:
            previous(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def _note(message: str) -> None:
    """One note line on stderr."""
    print(f"{PROG}: note: {' '.join(message.split())}", file=sys.stderr, flush=True)


def _exit_code(code: Any) -> int:
    """The integer exit code of a SystemExit's ``code``."""
    if code is None:
        return EXIT_OK
    return code if isinstance(code, int) else EXIT_USAGE


def _error(message: str) -> None:
    """Print one error line to stderr (newlines in a library message are folded)."""
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)


# --- run ------------------------------------------------------------------------------------


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` items as typed, validated values (the last one of a key wins).

    Scene keys (``particles``, ``seed``) are whole numbers (``1e5`` is accepted); parameters
    are parsed by :func:`hybridfluid.params.parse_value`. Raises :class:`UserError`.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(
                f"--set {item!r}: expected KEY=VALUE, e.g. --set particles=50000 or "
                f"--set viscosity=0.2"
            )
        if key in SCENE_SPECS:
            out[key] = _parse_scene_key(key, text)
        elif key in PARAM_SPECS:
            try:
                out[key] = parse_value(key, text)
            except ParamError as exc:
                raise UserError(f"--set {exc}") from None
        else:
            known = [*SCENE_SPECS, *PARAM_SPECS]
            raise UserError("--set: " + unknown_key_message(key, known, "scene key or parameter"))
    return out


def _parse_scene_key(key: str, text: str) -> int:
    """A whole-number scene key, range-checked against its spec."""
    spec = SCENE_SPECS[key]
    try:
        number = float(text)
    except ValueError:
        number = math.nan
    if not (math.isfinite(number) and number.is_integer()):
        shown = text.strip() if len(text.strip()) <= 40 else text.strip()[:37] + "..."
        raise UserError(f"--set {key} = {shown!r}: expected a whole number, {spec.range_text()}")
    value = int(number)
    if not spec.low <= value <= spec.high:
        raise UserError(f"--set {key} = {value} is out of range: {spec.range_text()}")
    return value


def _check_run_args(args: argparse.Namespace) -> None:
    """Refuse nonsensical lengths and frame rates before any work."""
    if args.steps is not None and not 1 <= args.steps <= MAX_STEPS:
        steps = str(args.steps) if len(str(args.steps)) <= 20 else f"{float(args.steps):.3g}"
        raise UserError(f"--steps {steps}: expected a whole number from 1 to {MAX_STEPS:g}")
    if args.seconds is not None and not (
        math.isfinite(args.seconds) and 0 < args.seconds <= MAX_SECONDS
    ):
        raise UserError(
            f"--seconds {args.seconds:g}: expected a number of seconds > 0, at most {MAX_SECONDS:g}"
        )
    if not (math.isfinite(args.fps) and 0 <= args.fps <= MAX_FPS):
        raise UserError(
            f"--fps {args.fps:g}: expected a frame rate from 0 to {MAX_FPS:g} frames per "
            f"simulated second (0: first and last only)"
        )
    every = args.checkpoint_every
    if every is not None and not (math.isfinite(every) and every > 0):
        raise UserError(f"--checkpoint-every {every:g}: expected a number of seconds > 0")
    for flag, value in (("--export", args.export), ("--checkpoint-every", every)):
        if value is not None and not args.out:
            raise UserError(f"{flag} writes into the run folder: give --out DIR too")


def _prepare_out_dir(out: Path, overwrite: bool, scene_file: Path | None) -> None:
    """Create the output folder (:func:`hybridfluid.io.frames.prepare_run_dir`): one that
    holds a run is refused unless ``overwrite``, and then only the earlier run's files go,
    never ``scene_file`` (the scene being run); a note says which scene files were kept.
    Raises :class:`UserError`."""
    from .io.frames import prepare_run_dir

    try:
        kept = prepare_run_dir(out, overwrite, inputs=(scene_file,) if scene_file else ())
    except ValueError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"--out {str(out)!r}: {exc.strerror or exc}") from None
    # scene.toml is written again at once, with the scene being run: not "kept"
    kept = [(path, why) for path, why in kept if path != out / "scene.toml"]
    if kept:
        _note("--overwrite kept " + ", ".join(f"{path} ({why})" for path, why in kept))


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


class _NonFiniteFrameError(Exception):
    """The state to write holds NaN/inf values although the engine did not report it."""

    def __init__(self, sim: Any, message: str) -> None:
        super().__init__(message)
        self.step = sim.steps
        self.time = sim.time


def _now() -> str:
    """The current time, ISO 8601 in UTC, to the second."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def _finite(x: float) -> float | None:
    """``x``, or None when it is NaN/inf (JSON has no such numbers)."""
    return x if math.isfinite(x) else None


class _RunRecord:
    """What a run reports: the manifest's fields and the summary's numbers."""

    def __init__(self, sim: Any, args: argparse.Namespace, argv: Sequence[str]) -> None:
        self.sim = sim
        self.args = args
        self.command_line = shlex.join([PROG, *argv])
        self.started_at = _now()
        self.finished_at: str | None = None
        self.status = STATUS_RUNNING
        self.error: str | None = None
        self.blow_up: dict[str, Any] | None = None
        self.frames = 0
        self.resumed: list[dict[str, Any]] = []
        """One entry per --resume: when, and from which simulated time and step."""
        self.wall_start = time.perf_counter()
        self.wall_seconds = 0.0
        # Engine counters after the first step, which includes compiling the kernels (seconds
        # on a cold cache): the rates leave it out, so that they measure the engine.
        self.warm: tuple[int, float] | None = None

    def finish(self, status: str, error: str | None = None) -> None:
        """Record the end of the run."""
        self.status = status
        self.error = error
        self.finished_at = _now()
        self.wall_seconds = time.perf_counter() - self.wall_start

    def mark_warm(self) -> None:
        """Note the engine's counters once the first step (with the compiling) is done."""
        if self.warm is None and self.sim.steps > 0:
            self.warm = (self.sim.steps, self.sim.wall_seconds)

    def rates(self) -> tuple[float, float]:
        """(steps/s, particle-steps/s) over the time spent stepping (not writing frames),
        after the first step where there are more."""
        sim = self.sim
        steps, wall = sim.steps, sim.wall_seconds
        if self.warm is not None and steps > self.warm[0] and wall > self.warm[1]:
            steps, wall = steps - self.warm[0], wall - self.warm[1]
        if wall <= 0:
            return 0.0, 0.0
        sps = steps / wall
        return sps, sps * sim.n

    def manifest(self) -> dict[str, Any]:
        """The manifest.json contents."""
        from .io.frames import run_outputs

        sim, args = self.sim, self.args
        mean, peak = sim.density_error()
        sps, psps = self.rates()
        wall = self.wall_seconds if self.finished_at else time.perf_counter() - self.wall_start
        requested = {"steps": args.steps} if args.steps is not None else {"seconds": args.seconds}
        return {
            "status": self.status,
            "error": self.error,
            "blow_up": self.blow_up,
            "hybridfluid_version": __version__,
            "numpy_version": _dist("numpy"),
            "numba_version": _dist("numba"),
            "python_version": platform.python_version(),
            "platform": platform.platform(),
            "command_line": self.command_line,
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "scene": sim.scene.name,
            "scene_source": sim.scene.source,
            "backend": sim.backend_name,
            "precision": sim.params.precision,
            "particles": sim.n,
            "requested": requested,
            "fps": args.fps,
            "vtk": not args.no_vtk,
            "export": args.export.split(",") if args.export else [],
            "fields": args.fields.split(",") if args.fields else None,
            "checkpoint_every": args.checkpoint_every,
            # what --overwrite may remove (hybridfluid.io.frames.prepare_run_dir)
            "outputs": run_outputs(
                vtk=not args.no_vtk,
                exports=_formats_or_none(args.export),
                checkpoints=args.checkpoint_every is not None,
            ),
            "resumed": self.resumed,
            "frames": self.frames,
            "steps": sim.steps,
            "simulated_seconds": sim.time,
            "wall_seconds": wall,
            "step_wall_seconds": sim.wall_seconds,
            # both leave out the first step, which includes compiling the kernels
            "steps_per_second": sps,
            "particle_steps_per_second": psps,
            "density_error_mean_percent": _finite(100.0 * mean),
            "density_error_max_percent": _finite(100.0 * peak),
        }

    def summary(self, out: Path | None) -> str:
        """The closing summary printed on stdout."""
        sim = self.sim
        mean, peak = sim.density_error()
        _, psps = self.rates()
        if out is None:
            where = "nothing written (--out DIR writes frames, scene.toml and manifest.json)"
        else:
            where = f"{out} ({self.frames} frame(s))"
        rows = [
            ("particles", f"{sim.n:,}"),
            ("backend", sim.backend_name),
            ("steps", f"{sim.steps:,}"),
            ("simulated time", f"{sim.time:.4g} s"),
            ("wall time", f"{self.wall_seconds:.3g} s (stepping {sim.wall_seconds:.3g} s)"),
            ("particle-steps/s", f"{psps:.3g} (first step left out: it may compile)"),
            ("density error", f"mean {100 * mean:.3g} %, max {100 * peak:.3g} %"),
            ("output", where),
        ]
        head = f"{PROG} run {sim.scene.name}: {self.status}"
        return "\n".join([head, *(f"  {k:<17} {v}" for k, v in rows)])


def _formats_or_none(text: str | None) -> tuple[str, ...]:
    """The --export formats, as the exporters name their folders (none if unreadable: the
    run refuses them before it writes a frame)."""
    from .io.export import parse_formats

    try:
        return tuple(parse_formats(text)) if text else ()
    except ValueError:
        return ()


def _frame_times(fps: float) -> Callable[[int], float]:
    """Time of frame ``k`` (k = 0, 1, ...): k / fps, computed afresh to avoid drift."""
    if fps == 0:
        return lambda k: 0.0 if k == 0 else math.inf
    return lambda k: k / fps


def _cmd_run(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid run``."""
    from .simulation import BlowUpError, Simulation

    resume = None
    if args.resume is not None:
        resume = _resume_settings(args, argv)
        scene_source: str = str(Path(args.resume) / "scene.toml")
        overrides: dict[str, Any] = {}
    else:
        if args.scene is None:
            raise UserError(
                "no SCENE given: name a built-in scene (see 'hybridfluid scenes') or a scene "
                "file, or continue a run with --resume DIR"
            )
        _check_run_args(args)
        scene_source, overrides = args.scene, parse_overrides(args.overrides)
    try:
        scene = load_scene(scene_source, **overrides)
        precision = args.precision or scene.params.get("precision")
        backend = resolve_backend(
            args.backend, precision=precision, solver=scene.params.get("solver")
        )
        sim = Simulation(scene, backend=backend, precision=args.precision)
    except (SceneError, ParamError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if args.seconds is None and args.steps is None:
        args.seconds = 1.0

    out = Path(args.out) if args.out else None
    record = _RunRecord(sim, args, argv)
    outputs = None
    start = None
    if out is not None:
        from .io import FrameWriter, write_text

        try:
            if resume is None:
                scene_file = None if scene.source.startswith("builtin:") else Path(scene.source)
                _prepare_out_dir(out, args.overwrite, scene_file)
                write_text(out / "scene.toml", sim.scene.to_toml(derived=sim.derived))
            else:
                start = _restore_run(sim, out, resume, record)
            _write_manifest(out, record)
            outputs = _Outputs(sim, out, record, FrameWriter(out, vtk=not args.no_vtk), args)
        except OSError as exc:
            raise UserError(f"--out {str(out)!r}: {exc.strerror or exc}") from None

    code = EXIT_OK
    bar = _progress_bar(sim, args)
    try:
        with _StopRequest() as stop:
            _run_loop(sim, args, outputs, record, bar, stop, start)
        record.finish(STATUS_COMPLETE)
    except BlowUpError as exc:
        record.blow_up = {"step": exc.step, "time": exc.time, "cause": exc.cause}
        record.finish(STATUS_BLEW_UP, str(exc))
        code = EXIT_BLEW_UP
    except _NonFiniteFrameError as exc:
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
                _write_manifest(out, record)
        raise
    finally:
        if bar is not None:
            bar.close()
        if outputs is not None:
            outputs.close()

    if out is not None:
        try:
            _write_manifest(out, record)
        except OSError as exc:
            _error(f"cannot write {out / 'manifest.json'}: {exc}")
            code = code or EXIT_FAILED
    print(record.summary(out), flush=True)
    if code in (EXIT_BLEW_UP, EXIT_FAILED):
        _error(record.error or "")
    elif code == EXIT_INTERRUPTED:
        again = (
            f"; 'hybridfluid run --resume {out}' continues it"
            if out is not None and args.checkpoint_every
            else ""
        )
        print(
            f"{PROG}: interrupted at t = {sim.time:.4g} s (step {sim.steps}); "
            f"{record.frames} frame(s) written{again}",
            file=sys.stderr,
        )
    return code


# What a resumed run takes from its manifest rather than from the command line.
_RESUME_OWN = (
    ("scene", "SCENE"),
    ("overrides", "--set"),
    ("seconds", "--seconds"),
    ("steps", "--steps"),
    ("out", "--out"),
    ("overwrite", "--overwrite"),
    ("precision", "--precision"),
    ("export", "--export"),
    ("fields", "--fields"),
    ("checkpoint_every", "--checkpoint-every"),
)


def _resume_settings(args: argparse.Namespace, argv: Sequence[str]) -> dict[str, Any]:
    """Fill ``args`` with the settings of the run in ``args.resume`` (its manifest) and
    return its checkpoint; refuse settings given on the command line as well."""
    from .io.checkpoint import read_checkpoint

    given = [flag for name, flag in _RESUME_OWN if getattr(args, name) not in (None, [], False)]
    given += [f for f in ("--fps", "--no-vtk", "--backend") if any(a.startswith(f) for a in argv)]
    if given:
        raise UserError(
            f"--resume continues the run with its own settings: drop {', '.join(given)}"
        )
    run_dir = Path(args.resume)
    path = run_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(
            f"--resume {str(run_dir)!r}: no manifest.json there: not a run folder"
        ) from None
    except OSError as exc:
        raise UserError(f"--resume: {path} cannot be read: {exc.strerror or exc}") from None
    except RecursionError:
        raise UserError(f"--resume: {path} is unreadable: JSON nested too deeply") from None
    except ValueError as exc:
        raise UserError(f"--resume: {path} is unreadable: {exc}") from None
    if not isinstance(manifest, dict):
        raise UserError(f"--resume: {path} is not a run's manifest (expected a JSON object)")
    settings = _manifest_settings(manifest, path)
    if manifest.get("status") == STATUS_COMPLETE:
        raise UserError(f"--resume {str(run_dir)!r}: that run is complete; nothing to resume")
    try:
        checkpoint = read_checkpoint(run_dir)
    except (FileNotFoundError, ValueError) as exc:
        raise UserError(f"--resume {str(run_dir)!r}: {exc}") from None
    for name, value in settings.items():
        setattr(args, name, value)
    args.out = str(run_dir)
    args.resumed_manifest = manifest
    return checkpoint


def _manifest_settings(manifest: dict[str, Any], path: Path) -> dict[str, Any]:
    """The run's settings from its manifest (``args`` names), each checked: a missing key or
    a wrong type raises :class:`UserError` naming the manifest and the key."""
    from .backends import BACKENDS

    def bad(key: str, expected: str) -> NoReturn:
        if key not in manifest:
            raise UserError(
                f"--resume: {path}: {key!r} is missing (expected {expected}); the run cannot "
                f"be resumed"
            )
        raise UserError(f"--resume: {path}: {key!r} = {_shown(manifest[key])}: expected {expected}")

    def number(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

    def strings(x: Any) -> bool:
        return isinstance(x, list) and all(isinstance(s, str) for s in x)

    requested = manifest.get("requested")
    length = 'a table {"seconds": T} or {"steps": N}'
    if not isinstance(requested, dict) or len(requested) != 1:
        bad("requested", length)
    seconds, steps = requested.get("seconds"), requested.get("steps")
    if seconds is not None and not (number(seconds) and 0 < seconds <= MAX_SECONDS):
        bad("requested", f"{length}, T from 0 to {MAX_SECONDS:g} s")
    if steps is not None and not (
        isinstance(steps, int) and not isinstance(steps, bool) and 1 <= steps <= MAX_STEPS
    ):
        bad("requested", f"{length}, N from 1 to {MAX_STEPS:g}")
    if seconds is None and steps is None:
        bad("requested", length)
    fps = manifest.get("fps")
    if not (number(fps) and 0 <= fps <= MAX_FPS):
        bad("fps", f"a frame rate from 0 to {MAX_FPS:g}")
    if not isinstance(manifest.get("vtk"), bool):
        bad("vtk", "true or false")
    if manifest.get("backend") not in BACKENDS:
        bad("backend", " or ".join(repr(b) for b in BACKENDS))
    if manifest.get("precision") not in ("f32", "f64"):
        bad("precision", "'f32' or 'f64'")
    if manifest.get("export") is not None and not strings(manifest["export"]):
        bad("export", "a list of formats")
    if manifest.get("fields") is not None and not strings(manifest["fields"]):
        bad("fields", "a list of fields")
    every = manifest.get("checkpoint_every")
    if every is not None and not (number(every) and every > 0):
        bad("checkpoint_every", "a number of seconds > 0")
    for key in ("command_line", "started_at"):
        if not isinstance(manifest.get(key), str):
            bad(key, "a string")
    resumed = manifest.get("resumed", [])
    if not (isinstance(resumed, list) and all(isinstance(r, dict) for r in resumed)):
        bad("resumed", "a list of tables")
    return {
        "seconds": seconds,
        "steps": steps,
        "fps": fps,
        "no_vtk": not manifest["vtk"],
        "backend": manifest["backend"],
        "precision": manifest["precision"],
        "export": ",".join(manifest.get("export") or []) or None,
        "fields": ",".join(manifest["fields"]) if manifest.get("fields") is not None else None,
        "checkpoint_every": every,
    }


def _shown(value: Any) -> str:
    """A manifest value in a message, as JSON (repr where it has none), cut short."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError, RecursionError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _restore_run(sim: Any, out: Path, checkpoint: dict[str, Any], record: _RunRecord) -> tuple:
    """Put ``sim`` and the run folder back where ``checkpoint`` was taken: the state, the
    frames written up to then (later ones are removed: they are written again, identically);
    returns the run loop's start (next frame index, time of the last frame written)."""
    from .io.frames import FRAMES_DIR, VTK_DIR, frame_files

    try:
        sim.restore(checkpoint)
    except ValueError as exc:
        raise UserError(f"--resume {str(out)!r}: {exc}") from None
    kept = checkpoint["frames"]
    for index, path in frame_files(out):
        if index >= kept:
            path.unlink()
            (out / VTK_DIR / path.with_suffix(".vtu").name).unlink(missing_ok=True)
    if not (out / FRAMES_DIR / f"frame_{kept - 1:06d}.npz").is_file():
        raise UserError(
            f"--resume {str(out)!r}: frame {kept - 1}, written with the checkpoint, is missing"
        )
    manifest = record.args.resumed_manifest
    record.command_line = manifest["command_line"]
    record.started_at = manifest["started_at"]
    record.resumed = [
        *manifest.get("resumed", []),
        {"at": _now(), "from_time": sim.time, "from_step": sim.steps},
    ]
    record.frames = kept
    return checkpoint["next_frame"], sim.time


class _Outputs:
    """What a run writes at each frame: the frame, its exports, now and then a checkpoint."""

    def __init__(
        self, sim: Any, out: Path, record: _RunRecord, writer: Any, args: argparse.Namespace
    ) -> None:
        from .io.export import Exporter, parse_fields, parse_formats

        self.sim, self.out, self.record, self.writer = sim, out, record, writer
        try:
            formats = parse_formats(args.export) if args.export else ()
            fields = parse_fields(args.fields)
        except ValueError as exc:
            raise UserError(f"--export/--fields: {exc}") from None
        self.exporters = [Exporter(out, fmt, fields) for fmt in formats]
        self.every = args.checkpoint_every
        self.next_checkpoint = sim.time + self.every if self.every else math.inf

    def frame(self, next_frame: int) -> None:
        """Write the current state as a frame (and its exports); ``next_frame`` is the index
        of the next frame time, kept in a checkpoint taken now."""
        from .io.checkpoint import write_checkpoint
        from .io.frames import Frame

        sim = self.sim
        st = sim.read_state()
        try:
            index = self.writer.write(sim.time, st.x, st.v, st.rho, st.p)
        except ValueError as exc:
            # A NaN/inf the engine's speed check let through (in density or pressure, say):
            # the writer refused the frame, so it is a blow-up all the same.
            raise _NonFiniteFrameError(sim, str(exc)) from None
        self.record.frames += 1
        if self.exporters:
            frame = Frame(index, sim.time, st.x, st.v, st.rho, st.p)
            for exporter in self.exporters:
                exporter.write(frame)
        if sim.time >= self.next_checkpoint - 1e-12:
            write_checkpoint(
                self.out, sim.checkpoint(), frames=self.record.frames, next_frame=next_frame
            )
            self.next_checkpoint = sim.time + self.every

    def close(self) -> None:
        """Finish the exports (ParaView's collection) and the frame writer."""
        for exporter in self.exporters:
            exporter.close()
        self.writer.close()


def _write_manifest(out: Path, record: _RunRecord) -> None:
    """(Re)write ``out/manifest.json`` atomically: a reader never sees half a file."""
    from .io import write_json

    write_json(out / "manifest.json", record.manifest())


def _run_loop(
    sim: Any,
    args: argparse.Namespace,
    outputs: _Outputs | None,
    record: _RunRecord,
    bar: Any,
    stop: _StopRequest,
    start: tuple[int, float] | None = None,
) -> None:
    """Step the simulation to the end of the run, writing frames on the way (from frame time
    ``start[0]`` with the last frame written at ``start[1]``, when resuming; else from t = 0,
    which is written first).

    The engine is called in batches of about :data:`_CHUNK_SECONDS` of wall time, each
    ending early on the next frame time, so that the progress bar moves and a stop request
    is honoured promptly. Raises BlowUpError, _NonFiniteFrameError, _StopRequestedError or
    OSError.
    """
    frame_time = _frame_times(args.fps)
    end_time = args.seconds if args.steps is None else math.inf
    end_steps = args.steps if args.steps is not None else math.inf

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
                _update_bar(bar, sim, record, args)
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


def _progress_bar(sim: Any, args: argparse.Namespace) -> Any:
    """A tqdm bar on stderr over simulated time (or steps, with --steps); None if --quiet."""
    if args.quiet:
        return None
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    if args.steps is not None:
        total, fmt = args.steps, "{desc} step {n}/{total} |{bar}| {elapsed}<{remaining}{postfix}"
    else:
        total = args.seconds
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


def _update_bar(bar: Any, sim: Any, record: _RunRecord, args: argparse.Namespace) -> None:
    """Move the bar to the simulation's progress and show its rates."""
    sps, psps = record.rates()
    bar.set_postfix_str(
        f"{sim.steps} steps, {sps:.0f} steps/s, {psps:.3g} particle-steps/s", refresh=False
    )
    position = sim.steps if args.steps is not None else min(sim.time, args.seconds)
    bar.update(position - bar.n)


# --- export ------------------------------------------------------------------------------


def _cmd_export(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid export``."""
    from .io.export import export_run, parse_fields, parse_formats
    from .io.frames import frame_files

    if args.formats is None and not args.surface:
        raise UserError(
            "--format is required: vtk, ply, csv or npz (comma-separated); or --surface"
        )
    try:
        formats = parse_formats(args.formats) if args.formats else ()
        fields = parse_fields(args.fields)
    except ValueError as exc:
        raise UserError(f"--format/--fields: {exc}") from None
    run_dir = Path(args.run_dir)
    try:
        n_frames = len(frame_files(run_dir))
    except FileNotFoundError as exc:
        raise UserError(f"RUN_DIR {str(run_dir)!r}: {exc}") from None
    if n_frames == 0:
        raise UserError(f"RUN_DIR {str(run_dir)!r} has no finished frames to export")
    jobs: list[tuple[str, Callable[..., Any]]] = [
        (fmt, functools.partial(export_run, run_dir, fmt, fields=fields)) for fmt in formats
    ]
    if args.surface:
        jobs.append(("surface", _surface_job(args, run_dir)))
    for name, job in jobs:
        bar = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=n_frames, desc=f"export {name}", unit="frame", file=sys.stderr)
        try:
            result = job(on_frame=None if bar is None else functools.partial(_bar_to, bar))
        finally:
            if bar is not None:
                bar.close()
        print(
            f"{name}: {result.written} frame(s) written, {result.skipped} already done -> "
            f"{result.out_dir}",
            flush=True,
        )
    return EXIT_OK


def _surface_job(args: argparse.Namespace, run_dir: Path) -> Callable[..., Any]:
    """The surface export of ``hybridfluid export --surface``, its options checked first."""
    from .io.export import export_surfaces

    try:
        from .io.surface import options_for_run

        options = options_for_run(
            run_dir,
            smoothing_length=args.surface_smoothing_length,
            cube_size=args.surface_cube_size,
            iso_surface_threshold=args.surface_threshold,
            smoothing_iterations=args.surface_smoothing_iterations,
        )
    except (ValueError, TypeError, FileNotFoundError) as exc:
        raise UserError(f"--surface: {exc}") from None
    return functools.partial(export_surfaces, run_dir, options, suffix="." + args.surface_format)


def _cmd_replay(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid replay`` (the command lives in :mod:`hybridfluid.replay`)."""
    from . import replay

    return replay.main(args)


def _cmd_render(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid render`` (the command lives in :mod:`hybridfluid.render`)."""
    from . import render

    return render.main(args)


def _bar_to(bar: Any, done: int, total: int) -> None:
    """Move a tqdm bar to ``done`` (of ``total``)."""
    bar.update(done - bar.n)


# --- scenes, params, bench -----------------------------------------------------------------


def _cmd_scenes(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid scenes``: each built-in scene with its particle count."""
    from .scenes import resolve

    rows = []
    for name in builtin_scene_names():
        scene = load_scene(name)
        n = resolve(scene).positions.shape[0]
        rows.append((name, f"{n:,}", scene.description))
    width = max(len(r[0]) for r in rows)
    print("Built-in scenes (run one with 'hybridfluid run NAME'; --set particles=N to resize):")
    for name, n, description in rows:
        print(f"  {name:<{width}}  {n:>7} particles  {description}")
    return EXIT_OK


def _cmd_params(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid params``: the parameter reference, as text or Markdown."""
    if args.markdown:
        sys.stdout.write(markdown_table())
        return EXIT_OK
    wrap = textwrap.TextWrapper(width=96, initial_indent=" " * 6, subsequent_indent=" " * 6)
    print("Scene keys and parameters, set in a scene file or with --set KEY=VALUE.")
    print("live: can change while the simulation runs (the viewer's sliders); reset: cannot.")
    groups: dict[str, list[ParamSpec]] = {"scene": list(SCENE_SPECS.values())}
    for spec in PARAM_SPECS.values():
        groups.setdefault(spec.group, []).append(spec)
    for group, specs in groups.items():
        print(f"\n[{group}]")
        for spec in specs:
            unit = f" ({spec.unit})" if spec.unit else ""
            live = "live" if spec.live else "reset"
            print(f"  {spec.name}{unit}  default {default_text(spec)}; {spec.range_text()}; {live}")
            print(wrap.fill(spec.help))
    return EXIT_OK


def _parse_sizes(text: str) -> tuple[int, ...]:
    """``--sizes``: particle counts (``10000,50000`` or ``10k,50k``); raises
    :class:`UserError`."""
    from .bench import parse_sizes

    try:
        return parse_sizes(text)
    except ValueError as exc:
        raise UserError(f"--sizes {exc}") from None


def _say(line: str) -> None:
    """A status line on stderr (stdout is kept for the results)."""
    print(line, file=sys.stderr, flush=True)


def _cmd_bench(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid bench``: the engine benchmark table."""
    sizes = _parse_sizes(args.sizes)
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= MAX_BENCH_SECONDS):
        raise UserError(
            f"--seconds {args.seconds:g}: expected a number of seconds > 0, at most "
            f"{MAX_BENCH_SECONDS:g}"
        )
    overrides = parse_overrides(args.overrides)
    if "particles" in overrides:
        raise UserError("--set particles: the benchmark's --sizes set the particle counts")
    try:  # a bad name or value fails here, not after the benchmark module loads
        load_scene(args.scene, **overrides)
    except (SceneError, ParamError) as exc:
        raise UserError(str(exc)) from None
    # Imported here: the benchmark module pulls in more than the other commands need.
    from .bench import format_table, run_engine_bench

    if not args.quiet:
        counts = ", ".join(f"{n:,}" for n in sizes)
        _say(
            f"benchmarking {args.scene} ({args.precision}"
            + "".join(f", {k}={v}" for k, v in overrides.items())
            + f") at {counts} particles, "
            f"about {args.seconds:g} s each..."
        )
    try:
        rows = run_engine_bench(
            sizes,
            scene=args.scene,
            precision=args.precision,
            seconds=args.seconds,
            overrides=overrides,
            progress=None if args.quiet else _say,
        )
    except (SceneError, ParamError) as exc:
        raise UserError(str(exc)) from None
    print(format_table(rows))
    return EXIT_OK


def _cmd_validate(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid validate``: run validation cases, write the report; exit 1 if a
    checked tolerance failed."""
    from .validation import CASES, check_names, check_resolution, run_validation

    if args.list:
        width = max(len(name) for name in CASES)
        print("Validation cases (run them with 'hybridfluid validate [CASE ...]'):")
        for name, case in CASES.items():
            print(f"  {name:<{width}}  {case.list_line()}")
        return EXIT_OK
    try:
        names = check_names(args.cases)
    except ValueError as exc:
        raise UserError(f"CASE: {exc}") from None
    try:
        check_resolution(args.resolution)
    except ValueError as exc:
        raise UserError(f"--{exc}") from None
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {str(out)!r}: {exc.strerror or exc}") from None
    from .validation import ResolutionError

    try:
        results = run_validation(
            names,
            args.resolution,
            out,
            progress=not args.quiet,
            quick=args.quick,
            on_result=lambda r: print(r.summary_line(), flush=True),
        )
    except ResolutionError as exc:
        raise UserError(f"--resolution: {exc}") from None
    print(f"report: {out / 'report.md'} (and report.html, results.json)", flush=True)
    failed = [r for r in results if r.passed is False]
    if failed:
        for r in failed:
            what = r.error or ", ".join(
                f"{m.name} = {m.value_text()} (tolerance {m.tolerance_text()})"
                for m in r.checked
                if m.passed is False
            )
            _error(f"validation failed: {r.name}: {what}")
        return EXIT_FAILED
    return EXIT_OK


def _cmd_view(args: argparse.Namespace, argv: Sequence[str]) -> int:
    """``hybridfluid view``: serve the live viewer until Ctrl-C (then exit 0)."""
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: expected a port number from 1 to 65535 (0: any)")
    overrides = parse_overrides(args.overrides)
    # Imported here: aiohttp loads only when the viewer runs.
    from .viewer import server

    # the first scene's solver picks the backend with "auto" (accurate: numba only); a bad
    # scene is refused here as the server would refuse it
    solver = load_scene(args.scene, **overrides).params.get("solver")
    try:
        server.serve(
            args.scene,
            host=args.host,
            port=args.port,
            open_browser=not args.no_browser,
            overrides=overrides,
            record_dir=args.record_dir,
            backend=resolve_backend(
                args.backend, precision=overrides.get("precision"), solver=solver
            ),
        )
    except server.ViewerError as exc:  # no free port, an address it cannot bind, ...
        raise UserError(str(exc)) from None
    return EXIT_OK
