"""``hybridfluid replay SESSION``'s command line: :func:`add_arguments` and :func:`main` (the
run folder, the manifest, the progress bar, the summary); the replay itself is
:func:`hybridfluid.replay.replay`.
"""

from __future__ import annotations

import argparse
import platform
import shlex
import sys
import time as _time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..params import ParamError
from ..scenes import SCENE_SPECS, Scene, SceneError
from ..session import Session, SessionError, read_session
from ..simulation import BlowUpError, Simulation
from .engine import FrameInfo, ReplayResult, replay

PROG = "hybridfluid replay"
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_BLEW_UP = 3
EXIT_INTERRUPTED = 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``hybridfluid replay``."""
    spec = SCENE_SPECS["particles"]
    parser.add_argument(
        "session",
        metavar="SESSION",
        help="a session file the viewer recorded (its Record button; sessions/*.session.jsonl)",
    )
    parser.add_argument(
        "--particles",
        type=int,
        metavar="N",
        help=f"rebuild the scene at about N particles ({spec.low:g}..{spec.high:g}); the "
        "pointer pushes act at the same places and times (default: as recorded, which "
        "reproduces the live run bit for bit)",
    )
    parser.add_argument(
        "--out", metavar="DIR", help="write frames, scene.toml, manifest.json here (a run folder)"
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace the run already in --out DIR"
    )
    parser.add_argument(
        "--export",
        metavar="FORMAT",
        help="after the frames are written, export them (vtk, ply, csv or npz; needs --out)",
    )
    parser.add_argument(
        "--no-vtk", action="store_true", help="write .npz frames only, no VTK files for ParaView"
    )
    parser.add_argument(
        "--partial",
        action="store_true",
        help="replay a session that was cut off (the viewer was killed while recording): "
        "its whole lines",
    )
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bar")


class _UsageError(Exception):
    """A bad argument or input: one line, exit code 2."""


class _NonFiniteFrameError(Exception):
    """The state to write holds NaN/inf values (FrameWriter refused it): a blow-up."""


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _check_args(args: argparse.Namespace) -> str | None:
    """Refuse bad arguments before any work; returns the export format (or None)."""
    spec = SCENE_SPECS["particles"]
    if args.particles is not None and not spec.low <= args.particles <= spec.high:
        raise _UsageError(f"--particles {args.particles}: expected {spec.range_text()}")
    if args.export is None:
        return None
    if args.out is None:
        raise _UsageError("--export needs --out DIR (it exports the frames written there)")
    from ..io.export import parse_formats

    try:
        formats = parse_formats(args.export)
    except ValueError as exc:
        raise _UsageError(f"--export {args.export!r}: {exc}") from None
    if len(formats) != 1:
        raise _UsageError(f"--export {args.export!r}: one format (vtk, ply, csv or npz)")
    return formats[0]


def _prepare_out(out: Path, overwrite: bool) -> None:
    """Create the run folder (:func:`hybridfluid.io.frames.prepare_run_dir`, as ``run
    --out`` does); raises _UsageError."""
    from ..io.frames import prepare_run_dir

    try:
        prepare_run_dir(out, overwrite)
    except ValueError as exc:
        raise _UsageError(str(exc)) from None
    except OSError as exc:
        raise _UsageError(f"--out {str(out)!r}: {exc.strerror or exc}") from None


class _Run:
    """The run folder being written, and the manifest's fields."""

    def __init__(self, session: Session, args: argparse.Namespace, out: Path | None) -> None:
        self.session = session
        self.args = args
        self.out = out
        self.writer: Any = None
        self.started_at = _now()
        self.wall_start = _time.perf_counter()
        self.status = "running"
        self.error: str | None = None
        self.result: ReplayResult | None = None
        self.frames = 0
        self.scenes_written = 0

    def on_frame(self, sim: Simulation, info: FrameInfo) -> None:
        if self.out is None:
            self.frames += 1
            return
        from ..io import FrameWriter, write_text

        if sim.scene is not self._scene_of_last:
            # the scene at the start of the recording, then one file per scene switch
            k = self.scenes_written
            name = "scene.toml" if k == 0 else f"scene_{k}.toml"
            write_text(self.out / name, sim.scene.to_toml(derived=sim.derived))
            self.scenes_written += 1
            self._scene_of_last = sim.scene
        if self.writer is None:
            self.writer = FrameWriter(self.out, vtk=not self.args.no_vtk)
            self.write_manifest()
        st = sim.read_state()
        try:
            self.writer.write(sim.time, st.x, st.v, st.rho, st.p)
        except ValueError as exc:
            raise _NonFiniteFrameError(str(exc)) from None
        self.frames += 1

    _scene_of_last: Scene | None = None

    def manifest(self) -> dict[str, Any]:
        from .. import __version__

        r = self.result
        sim = r.sim if r is not None else None
        h = self.session.header
        return {
            "status": self.status,
            "error": self.error,
            "hybridfluid_version": __version__,
            "python_version": platform.python_version(),
            "platform": platform.platform(),
            "command_line": shlex.join(["hybridfluid", *sys.argv[1:]]),
            "started_at": self.started_at,
            "finished_at": None if self.status == "running" else _now(),
            "session": str(self.session.path.absolute()),
            "session_complete": self.session.complete,
            "session_recorded_by": h["hybridfluid"],
            "session_created": h["created"],
            "scene": self.session.scene.name,
            "backend": h["backend"],
            "precision": h["precision"],
            "live_particles": h["particles"],
            "particles": sim.n if sim is not None else None,
            "exact": r.exact if r is not None else None,
            "verified": r.verified if r is not None else None,
            "warnings": list(r.warnings) if r is not None else [],
            "segments": list(r.segments) if r is not None else [],
            "frames": self.frames,
            "vtk": not self.args.no_vtk,
            "batches": r.batches if r is not None else 0,
            "steps": sim.steps if sim is not None else 0,
            "simulated_seconds": sim.time if sim is not None else 0.0,
            "wall_seconds": _time.perf_counter() - self.wall_start,
            # what --overwrite may remove (hybridfluid.io.frames.prepare_run_dir)
            "outputs": self.outputs(),
        }

    def outputs(self) -> list[str]:
        """The files and folders this replay writes in its run folder."""
        from ..io.export import parse_formats
        from ..io.frames import run_outputs

        exports = tuple(parse_formats(self.args.export)) if self.args.export else ()
        listed = run_outputs(vtk=not self.args.no_vtk, exports=exports)
        return listed + [f"scene_{k}.toml" for k in range(1, self.scenes_written)]

    def write_manifest(self) -> None:
        if self.out is not None:
            from ..io import write_json

            write_json(self.out / "manifest.json", self.manifest())


def main(args: argparse.Namespace) -> int:
    """``hybridfluid replay``: returns the exit code (0 done, 1 writing failed, 2 a bad
    argument or session file, 3 the replay blew up, 130 interrupted)."""
    try:
        export = _check_args(args)
        session = read_session(args.session, partial=args.partial)
        out = Path(args.out) if args.out else None
        if out is not None:
            _prepare_out(out, args.overwrite)
    except (_UsageError, SessionError) as exc:
        _error(str(exc))
        return EXIT_USAGE
    for note in session.notes:
        _say(f"partial session: {note}")
    run = _Run(session, args, out)
    bar = _progress_bar(session, args)
    code = EXIT_OK

    def on_batch(sim: Simulation, done: int) -> None:
        if bar is not None:
            bar.set_postfix_str(f"t = {sim.time:.3f} s, {run.frames} frame(s)", refresh=False)
            bar.update(done - bar.n)

    def on_warning(text: str) -> None:
        if bar is not None:
            bar.write(f"{PROG}: warning: {text}", file=sys.stderr)
        else:
            _say(f"warning: {text}")

    try:
        run.result = replay(
            session,
            particles=args.particles,
            on_frame=run.on_frame,
            on_batch=on_batch,
            on_warning=on_warning,
        )
        run.status = "complete"
    except (SceneError, ParamError, ValueError) as exc:
        # a scene the session holds cannot be built (at --particles N, say)
        run.status, run.error, code = "failed", str(exc), EXIT_USAGE
    except BlowUpError as exc:
        run.status, run.error, code = "blew up", str(exc), EXIT_BLEW_UP
    except _NonFiniteFrameError as exc:
        run.status, run.error = "blew up", f"simulation blew up: {exc}"
        code = EXIT_BLEW_UP
    except KeyboardInterrupt:
        run.status, code = "interrupted", EXIT_INTERRUPTED
    except OSError as exc:
        run.status, run.error = "failed", f"writing the output failed: {exc}"
        code = EXIT_FAILED
    finally:
        if bar is not None:
            bar.close()
        if run.writer is not None:
            run.writer.close()
    try:
        run.write_manifest()
    except OSError as exc:
        _error(f"cannot write {out / 'manifest.json'}: {exc}")
        code = code or EXIT_FAILED
    if code == EXIT_OK and export is not None and out is not None:
        from ..io.export import export_run

        try:
            done = export_run(out, export)
            _say(f"exported {done.written} frame(s) as {export}")
        except (OSError, ValueError) as exc:
            _error(f"--export {args.export}: {exc}")
            code = EXIT_FAILED
    print(_summary(run), flush=True)
    if run.error:
        _error(run.error)
    return code


def _progress_bar(session: Session, args: argparse.Namespace) -> Any:
    """A tqdm bar on stderr over the session's batches; None with --quiet."""
    if args.quiet:
        return None
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(
        total=session.batches,
        desc=session.scene.name,
        unit="batch",
        file=sys.stderr,
        mininterval=0.2 if tty else 10.0,
        dynamic_ncols=tty,
        leave=True,
    )


def _summary(run: _Run) -> str:
    r = run.result
    m = run.manifest()
    if r is None:
        check = "-"
    elif not r.exact:
        check = f"replayed at {m['particles']:,} particles (live {m['live_particles']:,}): by time"
    elif r.verified:
        check = "bit for bit: every batch matches the live run"
    else:
        check = "departs from the live run (see the warning)"
    where = (
        f"{run.out} ({run.frames} frame(s))"
        if run.out is not None
        else f"nothing written ({run.frames} frame(s); --out DIR writes them)"
    )
    rows = [
        ("session", str(run.session.path)),
        ("particles", f"{m['particles']:,}" if m["particles"] is not None else "-"),
        ("batches", f"{m['batches']:,}"),
        ("simulated time", f"{m['simulated_seconds']:.4g} s"),
        ("wall time", f"{m['wall_seconds']:.3g} s"),
        ("replay", check),
        ("output", where),
    ]
    head = f"{PROG} {run.session.scene.name}: {run.status}"
    return "\n".join([head, *(f"  {k:<15} {v}" for k, v in rows)])
