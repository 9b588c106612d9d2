"""``hybridfluid run --resume DIR``: the interrupted run's settings read back from its
manifest (each one checked), and the run folder put back where its checkpoint was taken."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from ._common import UserError
from .run_record import MAX_FPS, MAX_SECONDS, MAX_STEPS, STATUS_COMPLETE, RunRecord, now

if TYPE_CHECKING:
    from .run import RunOptions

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


@dataclass(frozen=True)
class Resume:
    """The run that ``--resume`` goes on with.

    Attributes:
        settings: its settings from its manifest, by :class:`~hybridfluid.cli.run.RunOptions`
            field name.
        checkpoint: its checkpoint (:func:`hybridfluid.io.checkpoint.read_checkpoint`).
        manifest: its manifest.json.
    """

    settings: dict[str, Any]
    checkpoint: dict[str, Any]
    manifest: dict[str, Any]


def read_resume(options: RunOptions) -> Resume:
    """The settings and checkpoint of the run in ``options.resume`` (its manifest); refuse
    settings given on the command line as well."""
    from ..io.checkpoint import read_checkpoint

    given = [flag for name, flag in _RESUME_OWN if getattr(options, name) not in (None, (), False)]
    given += [
        f for f in ("--fps", "--no-vtk", "--backend") if any(a.startswith(f) for a in options.argv)
    ]
    if given:
        raise UserError(
            f"--resume continues the run with its own settings: drop {', '.join(given)}"
        )
    run_dir = Path(options.resume)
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
    return Resume(settings, checkpoint, manifest)


def _manifest_settings(manifest: dict[str, Any], path: Path) -> dict[str, Any]:
    """The run's settings from its manifest (by RunOptions field name), each checked: a
    missing key or a wrong type raises :class:`UserError` naming the manifest and the key."""
    from ..backends import BACKENDS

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


def restore_run(sim: Any, out: Path, resume: Resume, record: RunRecord) -> tuple[int, float]:
    """Put ``sim`` and the run folder back where the checkpoint was taken: the state, the
    frames written up to then (later ones are removed: they are written again, identically);
    returns the run loop's start (next frame index, time of the last frame written)."""
    from ..io.frames import FRAMES_DIR, VTK_DIR, frame_files

    checkpoint = resume.checkpoint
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
    manifest = resume.manifest
    record.command_line = manifest["command_line"]
    record.started_at = manifest["started_at"]
    record.resumed = [
        *manifest.get("resumed", []),
        {"at": now(), "from_time": sim.time, "from_step": sim.steps},
    ]
    record.frames = kept
    return checkpoint["next_frame"], sim.time
