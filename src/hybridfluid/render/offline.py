"""The offline renderer, :func:`render`: a run's frames drawn by the page, to PNG stills or
an MP4, every option checked before anything is written."""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hybridfluid.io.atomic import write_atomic
from hybridfluid.io.frames import frame_name, read_frame

from .colours import colour_range, normalised_colour
from .movie import write_mp4
from .options import (
    COLOR_MODES,
    DEFAULT_FPS,
    DEFAULT_OPTIONS,
    LOOKS,
    MAX_SIZE,
    MIN_SIZE,
    PROG,
    RenderError,
    RenderOptions,
    check_camera,
    parse_frames,
    xyz,
)
from .page import StillRenderer
from .run_folder import load_run
from .stills import prepare_stills, stills_record


def _progress(total: int, *, quiet: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc=desc, file=sys.stderr, disable=quiet, leave=True)


def render(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    options: RenderOptions = DEFAULT_OPTIONS,
    frames: str | None = None,
    fps: float | None = None,
    overwrite: bool = False,
    quiet: bool = False,
) -> dict[str, Any]:
    """Render the run in ``run_dir`` to ``out``: a ``.mp4`` file or a folder of PNG stills.

    Returns a summary: ``rendered``, ``skipped`` (stills already there), ``seconds`` (drawing
    and writing), ``frames_per_second``, ``camera`` (as used), ``color_range``, ``out``.
    RenderError on bad options or inputs, before anything is written.
    """
    run = load_run(run_dir)
    out = Path(out)
    movie = out.suffix.lower() == ".mp4"
    if not movie and out.suffix and not out.is_dir():
        raise RenderError(f"--out {str(out)!r}: expected a .mp4 file, or a folder for PNG stills")
    if options.look not in LOOKS:
        raise RenderError(f"--look {options.look!r}: expected one of {', '.join(LOOKS)}")
    if options.color_by not in COLOR_MODES:
        raise RenderError(
            f"--color-by {options.color_by!r}: expected one of {', '.join(COLOR_MODES)}"
        )
    for name, size in (("--width", options.width), ("--height", options.height)):
        if not MIN_SIZE <= size <= MAX_SIZE:
            raise RenderError(f"{name} {size}: expected {MIN_SIZE} to {MAX_SIZE} pixels")
        if movie and size % 2:
            raise RenderError(
                f"{name} {size}: an MP4 (H.264, yuv420p) needs even sizes; use {size + 1} or "
                f"{size - 1}"
            )
    if options.color_range is not None:
        lo, hi = options.color_range
        if not hi > lo:
            raise RenderError(f"--color-range {xyz(options.color_range)}: expected LO,HI, LO < HI")
    check_camera(options.camera, run)
    selected = [run.frames[k] for k in parse_frames(frames, len(run.frames))]
    if movie:
        if fps is None:
            fps = run.fps if run.fps is not None else DEFAULT_FPS
        if not (math.isfinite(fps) and 0 < fps <= 1000):
            raise RenderError(f"--fps {fps:g}: expected a frame rate above 0, at most 1000")
        if out.exists() and not overwrite:
            raise RenderError(f"--out {str(out)!r} exists: pass --overwrite to replace it")
        if out.is_dir():
            raise RenderError(f"--out {str(out)!r} is a folder, not an .mp4 file")
    elif fps is not None:
        raise RenderError("--fps: only for an .mp4 --out (stills have no frame rate)")

    note = (lambda _msg: None) if quiet else (lambda msg: print(f"{PROG}: {msg}", file=sys.stderr))
    value_range = options.color_range or colour_range(run, options.color_by)
    if movie:
        todo, skipped = selected, 0
    else:
        kept = prepare_stills(
            out, stills_record(options, run, value_range), overwrite=overwrite, note=note
        )
        todo = [(i, p) for i, p in selected if i not in kept]
        skipped = len(selected) - len(todo)
        if skipped:
            note(f"{skipped} of {len(selected)} PNG(s) already rendered with these options")
    summary: dict[str, Any] = {
        "out": str(out),
        "rendered": 0,
        "skipped": skipped,
        "seconds": 0.0,
        "frames_per_second": None,
        "camera": None,
        "color_range": value_range,
    }
    if not todo:
        return summary

    start = time.perf_counter()
    with StillRenderer(width=options.width, height=options.height) as page:
        used = page.setup(run, color_by=options.color_by, camera=options.camera, look=options.look)
        if used["look"] != options.look:
            raise RuntimeError(f"the page draws {used['look']}, not {options.look}")
        summary["camera"] = {k: used[k] for k in ("eye", "target", "fov")}
        note(
            f"camera: --camera-eye {xyz(used['eye'])} --camera-target {xyz(used['target'])} "
            f"--fov {used['fov']:g}"
        )
        if used["width"] != options.width or used["height"] != options.height:
            raise RuntimeError(
                f"the page's canvas is {used['width']}x{used['height']}, not "
                f"{options.width}x{options.height}"
            )
        start = time.perf_counter()  # the browser's start is not part of the drawing rate
        frames_iter = _drawn(page, todo, options, value_range)
        with _progress(len(todo), quiet=quiet, desc="render") as bar:
            if movie:
                write_mp4(out, frames_iter, options, fps, bar)  # type: ignore[arg-type]
            else:
                for index, png in frames_iter:
                    write_atomic(out / f"{frame_name(index)}.png", png)
                    bar.update(1)
    seconds = time.perf_counter() - start
    summary.update(
        rendered=len(todo),
        seconds=seconds,
        frames_per_second=len(todo) / seconds if seconds > 0 else None,
    )
    return summary


def _drawn(
    page: StillRenderer,
    todo: list[tuple[int, Path]],
    options: RenderOptions,
    value_range: tuple[float, float],
) -> Iterator[tuple[int, bytes]]:
    """(frame index, PNG) for each frame to draw, in order."""
    for index, path in todo:
        frame = read_frame(path)
        yield index, page.draw(frame.x, normalised_colour(frame, options.color_by, value_range))
