"""What ``hybridfluid run`` keeps of a run: the limits it accepts, its record (the manifest's
fields and the closing summary) and the files it writes at each frame."""

from __future__ import annotations

import math
import platform
import shlex
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import __version__
from ._common import PROG, UserError, dist, note

if TYPE_CHECKING:
    from .run import RunOptions

# Statuses written to manifest.json.
STATUS_RUNNING = "running"
STATUS_COMPLETE = "complete"
STATUS_INTERRUPTED = "interrupted"
STATUS_BLEW_UP = "blew up"
STATUS_FAILED = "failed"

# The longest runs and the highest frame rate a run accepts: beyond them a run would not end
# (a frame every 1e-308 s) or its numbers overflow; far past any real use.
MAX_SECONDS = 1e6
MAX_STEPS = 10**12
MAX_FPS = 1e6


class NonFiniteFrameError(Exception):
    """The state to write holds NaN/inf values although the engine did not report it."""

    def __init__(self, sim: Any, message: str) -> None:
        super().__init__(message)
        self.step = sim.steps
        self.time = sim.time


def now() -> str:
    """The current time, ISO 8601 in UTC, to the second."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def _finite(x: float) -> float | None:
    """``x``, or None when it is NaN/inf (JSON has no such numbers)."""
    return x if math.isfinite(x) else None


class RunRecord:
    """What a run reports: the manifest's fields and the summary's numbers."""

    def __init__(self, sim: Any, options: RunOptions) -> None:
        self.sim = sim
        self.options = options
        self.command_line = shlex.join([PROG, *options.argv])
        self.started_at = now()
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
        self.finished_at = now()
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
        from ..io.frames import run_outputs

        sim, options = self.sim, self.options
        mean, peak = sim.density_error()
        sps, psps = self.rates()
        wall = self.wall_seconds if self.finished_at else time.perf_counter() - self.wall_start
        requested = (
            {"steps": options.steps} if options.steps is not None else {"seconds": options.seconds}
        )
        return {
            "status": self.status,
            "error": self.error,
            "blow_up": self.blow_up,
            "hybridfluid_version": __version__,
            "numpy_version": dist("numpy"),
            "numba_version": dist("numba"),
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
            "fps": options.fps,
            "vtk": not options.no_vtk,
            "export": options.export.split(",") if options.export else [],
            "fields": options.fields.split(",") if options.fields else None,
            "checkpoint_every": options.checkpoint_every,
            # what --overwrite may remove (hybridfluid.io.frames.prepare_run_dir)
            "outputs": run_outputs(
                vtk=not options.no_vtk,
                exports=_formats_or_none(options.export),
                checkpoints=options.checkpoint_every is not None,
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
    from ..io.export import parse_formats

    try:
        return tuple(parse_formats(text)) if text else ()
    except ValueError:
        return ()


def prepare_out_dir(out: Path, overwrite: bool, scene_file: Path | None) -> None:
    """Create the output folder (:func:`hybridfluid.io.frames.prepare_run_dir`): one that
    holds a run is refused unless ``overwrite``, and then only the earlier run's files go,
    never ``scene_file`` (the scene being run); a note says which scene files were kept.
    Raises :class:`UserError`."""
    from ..io.frames import prepare_run_dir

    try:
        kept = prepare_run_dir(out, overwrite, inputs=(scene_file,) if scene_file else ())
    except ValueError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"--out {str(out)!r}: {exc.strerror or exc}") from None
    # scene.toml is written again at once, with the scene being run: not "kept"
    kept = [(path, why) for path, why in kept if path != out / "scene.toml"]
    if kept:
        note("--overwrite kept " + ", ".join(f"{path} ({why})" for path, why in kept))


class Outputs:
    """What a run writes at each frame: the frame, its exports, now and then a checkpoint."""

    def __init__(
        self, sim: Any, out: Path, record: RunRecord, writer: Any, options: RunOptions
    ) -> None:
        from ..io.export import Exporter, parse_fields, parse_formats

        self.sim, self.out, self.record, self.writer = sim, out, record, writer
        try:
            formats = parse_formats(options.export) if options.export else ()
            fields = parse_fields(options.fields)
        except ValueError as exc:
            raise UserError(f"--export/--fields: {exc}") from None
        self.exporters = [Exporter(out, fmt, fields) for fmt in formats]
        self.every = options.checkpoint_every
        self.next_checkpoint = sim.time + self.every if self.every else math.inf

    def frame(self, next_frame: int) -> None:
        """Write the current state as a frame (and its exports); ``next_frame`` is the index
        of the next frame time, kept in a checkpoint taken now."""
        from ..io.checkpoint import write_checkpoint
        from ..io.frames import Frame

        sim = self.sim
        st = sim.read_state()
        try:
            index = self.writer.write(sim.time, st.x, st.v, st.rho, st.p)
        except ValueError as exc:
            # A NaN/inf the engine's speed check let through (in density or pressure, say):
            # the writer refused the frame, so it is a blow-up all the same.
            raise NonFiniteFrameError(sim, str(exc)) from None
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


def write_manifest(out: Path, record: RunRecord) -> None:
    """(Re)write ``out/manifest.json`` atomically: a reader never sees half a file."""
    from ..io import write_json

    write_json(out / "manifest.json", record.manifest())
